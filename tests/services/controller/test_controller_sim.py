"""The controller with the real simulator: the command time-to-live stops the arm when the
controller dies (SIGKILL: no goodbye, no zero command)."""

from __future__ import annotations

import signal
import sys
import time

import numpy as np
import pytest
from uvs_testlib import start_controller

from tests.conftest import covgs_cmd, wait_until

pytest.importorskip("covgs_sim.service")


def test_ttl_stops_the_sim_arm_when_the_controller_is_killed(router, procs, watch, tmp_path):
    from covgs_sim.cameras import CAMERAS_DIR

    args = router.args()
    env = router.env()
    procs.start("sim", covgs_cmd("sim", "--clock", "realtime", "--cameras", str(CAMERAS_DIR / "mono.yaml"),
                                 "--width", "160", "--height", "120", "--camera-rate", "10",
                                 "--joint-rate", "100", *args.to_argv()), tmp_path, env=env)
    procs.start("oracle", [sys.executable, "-m", "covgs_controller.oracle", *args.to_argv()], tmp_path, env=env)
    wait_until(lambda: watch.alive("sim"), timeout=60, what=f"sim ({procs.log('sim')[-1500:]})")
    wait_until(lambda: watch.alive("oracle"), timeout=30, what=f"oracle ({procs.log('oracle')[-1500:]})")
    ttl = 0.25
    start_controller(procs, router, tmp_path, watch, "--errors", "oracle", "--ttl", str(ttl))

    def arm_moving() -> bool:
        with watch.lock:
            return bool(watch.joint_states) and float(np.max(np.abs(watch.joint_states[-1].velocities))) > 0.02

    wait_until(arm_moving, timeout=30, what="the controller moving the sim arm")
    assert watch.last_command().ttl == pytest.approx(ttl)
    procs.kill("controller", signal.SIGKILL)
    t_kill = time.monotonic()

    def stopped_at() -> float | None:
        with watch.lock:
            for js, t in zip(watch.joint_states, watch.js_times, strict=True):
                if t > t_kill and not np.any(js.velocities):
                    return t
        return None

    t_stop = wait_until(stopped_at, timeout=5, what="the arm stopping after the controller died")
    assert t_stop - t_kill < ttl + 0.3, f"stopped {t_stop - t_kill:.3f} s after the kill"
    # and it stays put: no joint moves over the next 20 joint states
    with watch.lock:
        n = len(watch.joint_states)
    wait_until(lambda: len(watch.joint_states) > n + 20, timeout=5, what="more joint states")
    with watch.lock:
        later = [js.positions for js, t in zip(watch.joint_states, watch.js_times, strict=True) if t > t_stop]
    assert np.max(np.abs(np.asarray(later) - later[0])) < 1e-9
