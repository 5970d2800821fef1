"""One filled-in example of every registered message type, for round-trip tests."""

from __future__ import annotations

import dataclasses

import numpy as np
from covgs_shared import messages as m
from covgs_shared.wire import Message


def samples() -> list[Message]:
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.5, -0.2, 1.0]
    cam = m.CameraInfo(name="left", width=640, height=480, K=K, T_world_cam=T, rate_hz=10.0)
    out: list[Message] = [
        m.Image(camera="left", width=8, height=4, encoding="rgb8",
                data=rng.integers(0, 255, (4, 8, 3), dtype=np.uint8), K=K, T_world_cam=T,
                frame_id=7, stamp=12.5, seq=3),
        m.Image(camera="mono", width=8, height=4, encoding="mono8",
                data=rng.integers(0, 255, (4, 8), dtype=np.uint8), K=K, stamp=1.0),
        m.JointState(names=[f"j{i}" for i in range(7)], positions=rng.normal(size=7),
                     velocities=rng.normal(size=7), stamp=2.0),
        m.JointCommand(velocities=rng.normal(size=7), ttl=0.25, names=[], source="controller"),
        m.GeometricError(
            task="hammering", error=rng.normal(size=3), image_seq=11, image_stamp=3.0,
            latency=0.02, source="learned", model="abc",
            blocks=[
                m.ConstraintBlock(name="point_to_point", kind="point_to_point", camera="left",
                                  error=rng.normal(size=2), pixels=rng.normal(size=(2, 2)),
                                  scores=np.array([0.9, 0.05])),
                m.ConstraintBlock(name="line_to_line", kind="line_to_line", camera="left",
                                  error=rng.normal(size=1), pixels=rng.normal(size=(4, 2)),
                                  scores=np.array([0.7])),
            ],
        ),
        m.Status(service="sim", instance="a1", state="ready", detail="ok",
                 counters={"malformed": 2.0, "pub.Image": 10.0}),
        m.Truth(points_world={"hammer.face_center": rng.normal(size=3)},
                points_px={"left": {"hammer.face_center": rng.normal(size=3)}},
                radii={"hammer.face_center": 0.014}, T_world_tool=T, T_world_target=np.eye(4),
                hammer="A", frame_id=4),
        m.ControllerState(phase="SERVO", error_norm=1.5, condition=12.0, detail="", error_seq=3),
        m.EmergencyStop(engaged=True, reason="test"),
        m.JobStatus(job_id="j1", status="RUNNING", message="", task="hammering", step=3, total=10),
        m.RobotDescription(robot="sim", joint_names=["j0", "j1"], lower=np.array([-1.0, -2.0]),
                           upper=np.array([1.0, 2.0]), max_velocity=np.array([1.0, 1.0]),
                           cameras=[cam], joint_state_rate_hz=100.0),
    ]
    covered = {type(x) for x in out}
    missing = [t.__name__ for t in m.message_types() if t not in covered]
    assert not missing, f"add samples for {missing}"
    return out


def assert_same(a: object, b: object, path: str = "") -> None:
    """Deep equality for messages holding numpy arrays."""
    assert type(a) is type(b), f"{path}: {type(a).__name__} != {type(b).__name__}"
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray)
        assert a.dtype == b.dtype and a.shape == b.shape, f"{path}: {a.dtype}{a.shape} != {b.dtype}{b.shape}"
        np.testing.assert_array_equal(a, b, err_msg=path)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{path}: keys differ"
        for k in a:
            assert_same(a[k], b[k], f"{path}[{k}]")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{path}: lengths differ"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"
