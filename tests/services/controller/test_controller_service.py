"""The controller service between real processes: router, fake plant (tests/.../fake_plant.py)
and ``covgs controller``. No fixed sleeps: every wait is on an observed event."""

from __future__ import annotations

import time

import numpy as np
import pytest
from covgs_shared.messages import EmergencyStop
from uvs_testlib import start_controller, start_plant

from tests.conftest import covgs_cmd, wait_until


@pytest.mark.parametrize("kind", ["linear", "nonlinear"])
def test_lockstep_converges_with_one_command_per_frame(router, procs, watch, tmp_path, kind):
    start_plant(procs, router, tmp_path, "--clock", "lockstep", "--map", kind, "--source", "oracle")
    start_controller(procs, router, tmp_path, watch, "--errors", "oracle")
    start = watch.plant_stats()
    assert start["frames"] == 0 and start["error_norm"] > 0.1
    watch.ctl("kick")  # the plant's first frame; from then on each command earns one frame
    wait_until(lambda: watch.phase() == "CONVERGED", timeout=40, what=f"CONVERGED ({procs.log('controller')[-800:]})")
    phases = {s.phase for s in watch.states}
    assert {"EXPLORE", "SERVO", "CONVERGED"} <= phases
    st = watch.plant_stats()
    assert st["doubles"] == 0, st
    # every frame but possibly the newest one has been answered by exactly one command
    assert st["frames"] - 1 <= st["commands"] <= st["frames"], st
    assert st["error_norm"] < 0.004 * 1.5
    assert st["frames"] < 300
    s = watch.last_state()
    assert s is not None and np.isfinite(s.condition) and s.condition >= 1.0


def _a_new_episode_explores(watch) -> None:
    """Reset the fake plant to a new target and see the controller explore it."""
    seen = len(watch.states)
    watch.ctl("new_episode")
    wait_until(lambda: watch.plant_stats()["error_norm"] > 0.1, timeout=5, what="the new target")
    watch.ctl("kick")
    wait_until(lambda: any(s.phase == "EXPLORE" for s in watch.states[seen:]), timeout=10,
               what="a new exploration")


def test_a_new_episode_starts_over(router, procs, watch, tmp_path):
    """A sim reset (the errors' episode changes, frame numbers go on): a new grasp maps the
    joints to the errors differently, so the controller explores again and converges anew."""
    start_plant(procs, router, tmp_path, "--clock", "lockstep", "--source", "oracle")
    start_controller(procs, router, tmp_path, watch, "--errors", "oracle")
    watch.ctl("kick")
    wait_until(lambda: watch.phase() == "CONVERGED", timeout=40, what="CONVERGED")
    _a_new_episode_explores(watch)
    wait_until(lambda: watch.phase() == "CONVERGED", timeout=40, what="CONVERGED again")
    assert watch.plant_stats()["error_norm"] < 0.004 * 1.5
    c = wait_until(lambda: (k := watch.counters()).get("episodes") and k, timeout=10,
                   what="the episodes counter")
    assert c["episodes"] == 1


def test_a_spent_budget_is_published_as_settled_and_a_new_episode_starts_over(router, procs,
                                                                               watch, tmp_path):
    """``--budget``: the controller stops short of the tolerance on purpose, and says so on the
    wire (SETTLED, not CONVERGED), commanding zero until the next episode."""
    start_plant(procs, router, tmp_path, "--clock", "lockstep", "--source", "oracle")
    start_controller(procs, router, tmp_path, watch, "--errors", "oracle", "--budget", "6")

    def kicked() -> bool:  # a lockstep frame is sent once: again until the controller has it
        watch.ctl("kick")
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            if watch.phase() not in (None, "IDLE"):
                return True
            time.sleep(0.05)
        return False

    wait_until(kicked, timeout=20, what="the controller's first frame")
    wait_until(lambda: watch.phase() == "SETTLED", timeout=40,
               what=f"SETTLED ({procs.log('controller')[-800:]})")
    s = watch.last_state()
    # 6 s of the plant's stamps (0.05 s a frame, from 0): explored by frame 65, then servoing,
    # then back to where the servo frames' median error was least, the parallel constraint's
    # sine left out of it by default (--best-weights parallel=0)
    assert s is not None and s.detail.startswith("settled: budget"), s
    assert "back to where the median |w * E| was least" in s.detail, s
    assert "CONVERGED" not in {x.phase for x in watch.states}
    assert watch.plant_stats()["error_norm"] > 0.004  # short of the tolerance
    cmd = watch.last_command()
    assert cmd is not None and not np.any(cmd.velocities)
    _a_new_episode_explores(watch)


def test_lockstep_waits_for_a_slow_error_source_without_holding(router, procs, watch, tmp_path):
    """Errors 0.5 s after their frame, over the 0.3 s deadline: a lockstep plant does not move
    meanwhile, so the controller keeps stepping (no HOLD, one command per frame)."""
    start_plant(procs, router, tmp_path, "--clock", "lockstep", "--source", "oracle",
                "--error-delay", "0.5")
    start_controller(procs, router, tmp_path, watch, "--errors", "oracle", "--deadline", "0.3")
    watch.ctl("kick")
    wait_until(lambda: watch.plant_stats()["commands"] >= 8, timeout=30, what="8 commands")
    assert not any(s.phase == "HOLD" for s in watch.states)
    st = watch.plant_stats()
    assert st["doubles"] == 0 and st["frames"] - 1 <= st["commands"] <= st["frames"], st
    assert watch.counters().get("holds", 0) == 0


def test_deadline_hold_zeroes_and_resumes(router, procs, watch, tmp_path):
    start_plant(procs, router, tmp_path, "--clock", "realtime", "--rate", "20", "--source", "perception")
    start_controller(procs, router, tmp_path, watch, "--errors", "perception", "--deadline", "0.3")
    wait_until(lambda: watch.phase() == "EXPLORE" and _moving(watch), timeout=20, what="moving in EXPLORE")
    watch.ctl("pause")
    t0 = time.monotonic()
    wait_until(lambda: watch.phase() == "HOLD", timeout=5, what="HOLD after the errors stop")
    held_after = time.monotonic() - t0
    state = watch.last_state()
    assert state is not None and "deadline" in state.detail
    assert 0.25 <= held_after < 2.0, held_after
    last = watch.last_command()
    assert last is not None and not np.any(last.velocities), "HOLD must command zero"
    wait_until(lambda: not watch.plant_stats()["moving"], timeout=3, what="the plant at rest")
    n = watch.n_commands()
    watch.ctl("resume")
    wait_until(lambda: watch.phase() in ("EXPLORE", "SERVO", "CONVERGED"), timeout=5, what="resume")
    wait_until(lambda: watch.n_commands() > n + 3, timeout=5, what="commands after resuming")


def test_liveliness_loss_holds_before_any_deadline(router, procs, watch, tmp_path):
    start_plant(procs, router, tmp_path, "--clock", "realtime", "--rate", "20", "--source", "perception")
    start_controller(procs, router, tmp_path, watch, "--errors", "perception", "--deadline", "30")
    wait_until(lambda: watch.phase() in ("EXPLORE", "SERVO") and _moving(watch), timeout=20, what="moving")
    watch.ctl("drop_token")  # errors keep flowing: only the token says perception is gone
    t0 = time.monotonic()
    wait_until(lambda: watch.phase() == "HOLD", timeout=5, what="HOLD on token loss")
    assert time.monotonic() - t0 < 3.0
    state = watch.last_state()
    assert state is not None and "liveliness" in state.detail
    wait_until(lambda: not np.any(watch.last_command().velocities), timeout=2, what="zero command")
    wait_until(lambda: not watch.plant_stats()["moving"], timeout=3, what="the plant at rest")
    # still held while errors arrive without a token
    n = watch.n_commands()
    wait_until(lambda: watch.n_commands() > n + 5, timeout=5, what="commands answering errors")
    with watch.lock:
        assert all(not np.any(c.velocities) for c in watch.commands[n:])
    watch.ctl("raise_token")
    wait_until(lambda: watch.phase() in ("EXPLORE", "SERVO", "CONVERGED"), timeout=5, what="resume")


def test_estop_latches_until_cleared(router, procs, watch, tmp_path):
    start_plant(procs, router, tmp_path, "--clock", "realtime", "--rate", "20", "--source", "oracle")
    start_controller(procs, router, tmp_path, watch, "--errors", "oracle")
    wait_until(lambda: watch.phase() in ("EXPLORE", "SERVO") and _moving(watch), timeout=20, what="moving")
    watch.session.put(watch.keys.estop, EmergencyStop(engaged=True, reason="test").encode())
    wait_until(lambda: watch.phase() == "HOLD", timeout=5, what="HOLD on e-stop")
    assert "estop" in watch.last_state().detail
    n = watch.n_commands()
    wait_until(lambda: watch.n_commands() > n + 10, timeout=5, what="ten more fresh errors")
    with watch.lock:
        assert all(not np.any(c.velocities) for c in watch.commands[n:]), "e-stop must latch"
        assert watch.states[-1].phase == "HOLD"
    watch.session.put(watch.keys.estop, EmergencyStop(engaged=False).encode())
    wait_until(lambda: watch.phase() in ("EXPLORE", "SERVO", "CONVERGED"), timeout=5, what="resume")
    wait_until(lambda: _moving(watch), timeout=5, what="moving again")


def test_cli_help_lists_the_flags():
    import subprocess

    out = subprocess.run(covgs_cmd("controller", "--help"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for flag in ("--errors", "--gain", "--tolerance", "--deadline", "--ttl", "--joints",
                 "--probe-delta", "--broyden-alpha", "--connect"):
        assert flag in out.stdout


def test_the_flags_make_the_options_the_service_runs_with():
    from covgs_controller.__main__ import build_options, build_parser
    from covgs_controller.service import ControllerOptions

    parse = build_parser("t").parse_args
    opts = build_options(parse(["--best-weights", "parallel=1", "--budget", "29"]))
    assert opts.best_weights == {"parallel": 1.0} and opts.uvs.budget == 29.0
    # the default leaves the lines' sines out of the merit, as the options' own default does
    assert build_options(parse([])).best_weights == {"parallel": 0.0}
    assert ControllerOptions().best_weights == {"parallel": 0.0}
    with pytest.raises(SystemExit):  # argparse names the flag and its bad value
        parse(["--best-weights", "parallel=-1"])
    with pytest.raises(ValueError, match="best_window must be >= 1"):
        build_options(parse(["--best-window", "0"]))
    rls = build_options(parse(["--rls-forget", "0.95", "--rls-prior", "0.02"])).uvs
    assert (rls.rls_forget, rls.rls_prior) == (0.95, 0.02)
    assert build_options(parse([])).uvs.rls_forget == 0.0  # Broyden unless asked
    with pytest.raises(ValueError, match="rls_forget"):
        build_options(parse(["--rls-forget", "1.5"]))
    probes = build_options(parse(["--probe-frames", "3", "--max-explorations", "8"])).uvs
    assert (probes.probe_frames, probes.max_explorations) == (3, 8)
    assert build_options(parse([])).uvs.probe_frames == 1  # session 38's default
    assert build_options(parse([])).uvs.probe_order == "joint"
    assert build_options(parse(["--probe-order", "sweep"])).uvs.probe_order == "sweep"
    with pytest.raises(ValueError, match="max_explorations must be >= 1"):
        build_options(parse(["--max-explorations", "0"]))


def _moving(watch) -> bool:
    last = watch.last_command()
    return last is not None and bool(np.any(last.velocities))
