"""The joint-space tracking law and the two policies, against a simulated integrator (no bus)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from covgs_baselines.tracking import (
    PHASE_CONVERGED,
    PHASE_FAULT,
    PHASE_SERVO,
    ReplayPolicy,
    TargetPolicy,
    TrackingLaw,
    Trajectory,
    reorder,
    scale_to_limits,
)

DT = 0.1
VMAX = np.radians([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])


def integrate(q: np.ndarray, qdot: np.ndarray, vmax: np.ndarray = VMAX) -> np.ndarray:
    """A lockstep plant: the command (scaled to the speed limits) held for one period."""
    return q + scale_to_limits(qdot, vmax) * DT


def test_p_law_converges_on_an_integrator_and_respects_speed_limits():
    law = TrackingLaw(kp=4.0, max_velocity=VMAX)
    rng = np.random.default_rng(0)
    q, target = rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7)
    errs = []
    for _ in range(80):
        v = law.command(q, target)
        assert np.all(np.abs(v) <= VMAX + 1e-12)
        q = integrate(q, v)
        errs.append(float(np.max(np.abs(target - q))))
    assert errs[-1] < 1e-6
    # once off the speed limit, the error shrinks by (1 - kp dt) per period
    tail = [e for e in errs if 1e-3 < e < 0.05]
    ratios = np.array(tail[1:]) / np.array(tail[:-1])
    assert np.allclose(ratios, 1 - 4.0 * DT, atol=1e-6)


def test_scaling_keeps_the_direction_and_zeroes_non_finite():
    v = np.array([10.0, 1.0, 0, 0, 0, 0, 0])
    s = scale_to_limits(v, VMAX)
    assert np.isclose(np.max(np.abs(s) / VMAX), 1.0) and np.isclose(s[1] / s[0], 0.1)
    assert not np.any(scale_to_limits(np.array([np.nan] + [0.0] * 6), VMAX))


def test_targets_are_kept_inside_the_joint_limits():
    law = TrackingLaw(kp=1.0 / DT, lower=-np.ones(7), upper=np.ones(7), limit_margin=0.01)
    q = np.zeros(7)
    for _ in range(40):
        q = integrate(q, law.command(q, np.full(7, 3.0)))
    assert np.allclose(q, 0.99)


def _traj() -> Trajectory:
    t = np.arange(0, 3.01, 0.05)
    s = (10 * (t / 3) ** 3 - 15 * (t / 3) ** 4 + 6 * (t / 3) ** 5)[:, None]
    q0, q1 = np.zeros(7), np.linspace(-0.3, 0.4, 7)
    return Trajectory(t=t, q=q0 + s * (q1 - q0), joint_names=[f"j{i}" for i in range(7)], meta={"hammer": "A"})


def test_replay_tracks_the_trajectory_and_converges_at_its_end():
    traj = _traj()
    pol = ReplayPolicy(traj, TrackingLaw(kp=4.0, max_velocity=VMAX), period=DT)
    q = np.full(7, 0.05)  # off the start: the P term pulls it onto the trajectory
    stamp, phases, track = 1.0, [], []
    for _ in range(100):
        d = pol.step(stamp, q)
        phases.append(d.phase)
        if d.phase == PHASE_CONVERGED:
            break
        q = integrate(q, d.qdot)
        stamp += DT
        track.append(float(np.max(np.abs(traj.at(stamp - 1.0) - q))))
    assert phases[-1] == PHASE_CONVERGED and set(phases[:-3]) == {PHASE_SERVO}
    assert np.max(np.abs(q - traj.end)) < 2e-3
    # with feedforward the tracking error after the initial pull-in is tiny
    assert max(track[10:]) < 5e-3
    assert 30 <= len(phases) <= 40, len(phases)


def test_replay_faults_when_the_end_cannot_be_reached():
    traj = _traj()
    pol = ReplayPolicy(traj, TrackingLaw(kp=4.0), period=DT, settle_timeout=1.0)
    q, stamp = np.zeros(7), 0.0
    phases = []
    for _ in range(60):
        d = pol.step(stamp, q)  # the arm never moves (a blocked joint)
        phases.append(d.phase)
        stamp += DT
        if d.phase == PHASE_FAULT:
            break
    assert phases[-1] == PHASE_FAULT and len(phases) == pytest.approx(42, abs=2)


def test_trajectory_round_trip_and_interpolation(tmp_path):
    traj = _traj()
    back = Trajectory.load(traj.save(tmp_path / "t.json"))
    assert back.joint_names == traj.joint_names and back.meta == {"hammer": "A"}
    assert np.allclose(back.q, traj.q) and np.allclose(back.at(1.234), traj.at(1.234))
    assert np.allclose(traj.at(-1), traj.q[0]) and np.allclose(traj.at(99), traj.end)
    with pytest.raises(ValueError):
        Trajectory(t=[0.0, 0.0], q=np.zeros((2, 7)), joint_names=[])
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError):
        Trajectory.load(tmp_path / "bad.json")


def test_reorder_by_name():
    assert np.allclose(reorder(np.array([1.0, 2.0, 3.0]), ["a", "b", "c"], ["c", "a", "b"]), [3, 1, 2])
    with pytest.raises(KeyError):
        reorder(np.zeros(2), ["a", "b"], ["a", "z"])


def test_target_policy_converges_on_a_noisy_prediction():
    rng = np.random.default_rng(3)
    goal = rng.uniform(-0.5, 0.5, 7)
    pol = TargetPolicy(TrackingLaw(kp=4.0, max_velocity=VMAX), reach_tol=0.01, steady_tol=0.005,
                       steady_frames=5, smoothing=0.3)
    q = np.zeros(7)
    for _ in range(200):
        d = pol.step(q, goal + rng.normal(0, 0.001, 7))
        if d.phase == PHASE_CONVERGED:
            break
        assert d.phase == PHASE_SERVO
        q = integrate(q, d.qdot)
    assert d.phase == PHASE_CONVERGED and pol.frames < 60
    assert np.max(np.abs(q - goal)) < 0.012


def test_target_policy_faults_on_a_wandering_prediction():
    pol = TargetPolicy(TrackingLaw(kp=4.0), max_frames=30)
    q = np.zeros(7)
    for k in range(30):
        d = pol.step(q, np.full(7, 0.2 * math.sin(k)))
        q = integrate(q, d.qdot)
    assert d.phase == PHASE_FAULT and not np.any(d.qdot)
    assert pol.step(q, np.full(7, np.nan)).phase == PHASE_FAULT
