"""``covgs baseline replay`` and ``covgs baseline bc`` between real processes: router, a fake
lockstep plant (fake_lockstep.py) and the baseline process. No fixed sleeps."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from covgs_shared.bus import alive, open_session
from covgs_shared.messages import ControllerState, JointCommand
from covgs_shared.wire import decode_as

from tests.conftest import covgs_cmd, wait_until

HERE = Path(__file__).resolve().parent
Q0 = np.array([0.1, -0.2, 0.0, 0.3, 0.0, -0.1, 0.2])


class Bus:
    """A test-side session: controller states and commands seen, plant control and stats."""

    def __init__(self, router) -> None:
        self.args = router.args()
        self.keys = self.args.keys()
        self.s = open_session(self.args)
        self.lock = threading.Lock()
        self.states: list[ControllerState] = []
        self.commands: list[JointCommand] = []
        self._subs = [
            self.s.declare_subscriber(self.keys.controller_state, lambda x: self._add(self.states, ControllerState, x)),
            self.s.declare_subscriber(self.keys.cmd_joint_velocity, lambda x: self._add(self.commands, JointCommand, x)),
        ]

    def _add(self, box: list, cls, sample) -> None:  # type: ignore[no-untyped-def]
        with self.lock:
            box.append(decode_as(cls, sample.payload.to_bytes()))

    def ctl(self, word: str) -> None:
        self.s.put(f"{self.keys.root}/fakeplant/ctl", word.encode())

    def stats(self) -> dict:
        for r in self.s.get(f"{self.keys.root}/fakeplant/stats", timeout=3.0):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
        raise AssertionError("no stats from the plant")

    def final(self, since_seq: int = 0) -> ControllerState | None:
        with self.lock:
            for st in self.states:
                if st.phase in ("CONVERGED", "FAULT") and st.error_seq >= since_seq:
                    return st
        return None

    def phases(self) -> set[str]:
        with self.lock:
            return {st.phase for st in self.states}

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.s.close()


@pytest.fixture
def bus(router):
    b = Bus(router)
    yield b
    b.close()


@pytest.fixture
def procs():
    ps: list[subprocess.Popen] = []
    yield ps
    for p in ps:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _start(procs, router, tmp_path, name: str, argv: list[str]) -> subprocess.Popen:
    log = (tmp_path / f"{name}.log").open("wb")
    p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=router.env())
    procs.append(p)
    return p


def _log(tmp_path, name: str) -> str:
    f = tmp_path / f"{name}.log"
    return f.read_text(errors="replace")[-1500:] if f.exists() else ""


def _start_plant(procs, router, tmp_path, bus) -> None:
    _start(procs, router, tmp_path, "plant",
           [sys.executable, str(HERE / "fake_lockstep.py"), "--q0", ",".join(map(str, Q0)),
            *router.args().to_argv()])
    wait_until(lambda: alive(bus.s, bus.keys, "fakeplant", timeout=0.5), timeout=20, what="the plant")


def _wait_token(bus, tmp_path, instance: str, proc: subprocess.Popen, name: str) -> None:
    def up() -> bool:
        assert proc.poll() is None, _log(tmp_path, name)
        return ("controller", instance) in alive(bus.s, bus.keys, "controller", timeout=0.5)

    wait_until(up, timeout=40, what=f"the controller token of {name}")


def test_replay_follows_the_trajectory_one_command_per_frame_and_restarts_on_reset(router, bus, procs, tmp_path):
    from covgs_baselines.tracking import Trajectory

    t = np.arange(0, 2.01, 0.05)
    s = (t / 2.0)[:, None]
    q_end = Q0 + np.linspace(0.3, -0.3, 7)
    traj = Trajectory(t=t, q=Q0 + s * (q_end - Q0), joint_names=[f"j{i}" for i in range(7)])
    traj.save(tmp_path / "traj_X.json")
    _start_plant(procs, router, tmp_path, bus)
    p = _start(procs, router, tmp_path, "replay",
               covgs_cmd("baseline", "replay", "--trajectory", str(tmp_path / "traj_{hammer}.json"),
                         "--hammer", "X", "--instance", "rp1", "--errors", "oracle",
                         *router.args().to_argv()))
    _wait_token(bus, tmp_path, "rp1", p, "replay")
    bus.ctl("kick")
    wait_until(lambda: bus.final(0), timeout=30, what=f"CONVERGED ({_log(tmp_path, 'replay')})")
    st = bus.final(0)
    assert st is not None and st.phase == "CONVERGED", st
    assert "SERVO" in bus.phases()
    stats = bus.stats()
    assert np.max(np.abs(np.array(stats["q"]) - q_end)) < 3e-3, stats
    assert stats["doubles"] == 0 and stats["frames"] - 1 <= stats["commands"] <= stats["frames"], stats
    assert 20 <= st.error_seq <= 30, st  # 2 s of trajectory at 0.1 s, plus settling
    with bus.lock:
        assert all(0 < c.ttl <= 0.25 and c.source == "rp1" for c in bus.commands)
    # a reset (same stamp, arm back at the start) is a new trial: the replay starts over
    with bus.lock:
        bus.states.clear()
    bus.ctl("reset")
    wait_until(lambda: bus.stats()["frames"] > stats["frames"] + 5 and bus.final(stats["frames"] + 5),
               timeout=30, what="CONVERGED after the reset")
    st2 = bus.final(stats["frames"] + 5)
    assert st2 is not None and st2.phase == "CONVERGED" and "SERVO" in bus.phases()
    reset_frame = min(x.error_seq for x in bus.states if x.phase == "SERVO")
    assert 20 <= st2.error_seq - reset_frame <= 30, (st2, reset_frame)
    stats = bus.stats()
    assert np.max(np.abs(np.array(stats["q"]) - q_end)) < 3e-3 and stats["doubles"] == 0, stats


def test_bc_drives_to_the_predicted_target_and_converges(router, bus, procs, tmp_path):
    import torch
    from covgs_baselines.bc import BCConfig, make_net, save_model

    # a model that predicts one fixed target whatever the image: the process is under test here
    target = Q0 + np.array([0.25, -0.2, 0.15, -0.1, 0.2, 0.1, -0.15])
    cfg = BCConfig(width=16, height=12, cameras=["left", "right"], hidden=8, channels=(4, 4, 4, 4))
    net = make_net(cfg, 6, 7)
    with torch.no_grad():
        net.head[-1].weight.zero_()
        net.head[-1].bias.zero_()
    model = save_model(tmp_path / "bc.pt", net.eval(), cfg, target.astype(np.float32), np.ones(7, np.float32),
                       [f"j{i}" for i in range(7)], ["left", "right"], {"note": "constant"})
    _start_plant(procs, router, tmp_path, bus)
    p = _start(procs, router, tmp_path, "bc",
               covgs_cmd("baseline", "bc", "--model", str(model), "--instance", "bc1",
                         *router.args().to_argv()))
    _wait_token(bus, tmp_path, "bc1", p, "bc")
    bus.ctl("kick")
    wait_until(lambda: bus.final(0), timeout=30, what=f"CONVERGED ({_log(tmp_path, 'bc')})")
    st = bus.final(0)
    assert st is not None and st.phase == "CONVERGED", (st, _log(tmp_path, "bc"))
    assert "SERVO" in bus.phases()
    stats = bus.stats()
    assert np.max(np.abs(np.array(stats["q"]) - target)) < 0.01, stats
    assert stats["doubles"] == 0 and stats["frames"] - 1 <= stats["commands"] <= stats["frames"], stats
    assert st.error_seq < 60, st


def test_frame_assembler_completes_sets_per_frame_id():
    from covgs_baselines.service import FrameAssembler
    from covgs_shared.messages import Image

    K = np.eye(3)

    def img(cam: str, fid: int) -> Image:
        return Image(camera=cam, width=4, height=3, encoding="rgb8", data=np.full((3, 4, 3), fid, np.uint8),
                     K=K, frame_id=fid, stamp=1.0 + fid)

    a = FrameAssembler(["left", "right"], keep_pixels=True)
    assert a.add(img("left", 0)) is None
    assert a.add(img("top", 0)) is None  # not a camera of the set
    fid, stamp, ims = a.add(img("right", 0))
    assert fid == 0 and stamp == 1.0 and sorted(ims) == ["left", "right"] and ims["left"][0, 0, 0] == 0
    assert a.add(img("left", 1)) is None
    assert a.add(img("left", 2)) is None
    assert a.add(img("right", 2))[0] == 2
    assert a.add(img("right", 1)) is None  # older than a completed set: dropped
    blind = FrameAssembler(None, keep_pixels=False)
    fid, _, ims = blind.add(img("left", 5))
    assert fid == 5 and ims["left"].size == 0
