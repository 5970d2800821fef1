"""Joint-space tracking for the baselines: the P law, the recorded trajectory, two policies.

Pure: numpy only, no zenoh, no torch. A *policy* turns one fresh frame (its stamp and joint
values, plus whatever it reads from the images) into one :class:`Decision`: the joint
velocities to command for the next period and the phase to report.

Tracking law (``TrackingLaw.command``)::

    q_dot = q_dot_ff + kp (q_ref - q),   then scaled down as a whole to the speed limits

With a plant that integrates the command for one period ``dt`` the tracking error obeys
``e' = (1 - kp dt) e``: it converges for ``0 < kp dt < 2`` and is dead-beat at ``kp = 1/dt``.
Scaling the whole vector (not clipping per joint) keeps the direction in joint space.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

TRAJECTORY_FORMAT = "covgs.JointTrajectory/1"

PHASE_IDLE, PHASE_SERVO, PHASE_CONVERGED, PHASE_FAULT = "IDLE", "SERVO", "CONVERGED", "FAULT"


def scale_to_limits(v: np.ndarray, vmax: np.ndarray | None) -> np.ndarray:
    """Scale ``v`` down as a whole so that no joint exceeds ``vmax``; non-finite -> zero."""
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(v)):
        return np.zeros_like(v)
    if vmax is None:
        return v.copy()
    ratio = float(np.max(np.abs(v) / np.asarray(vmax, dtype=np.float64)))
    return v / ratio if ratio > 1.0 else v.copy()


@dataclass
class TrackingLaw:
    """``q_dot = ff + kp (q_ref - q)``, scaled to ``max_velocity`` (rad/s, per joint)."""

    kp: float = 4.0
    max_velocity: np.ndarray | None = None
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    limit_margin: float = 0.01  # rad: targets are kept this far inside the joint limits

    def __post_init__(self) -> None:
        if not self.kp > 0:
            raise ValueError("kp must be positive")
        for name in ("max_velocity", "lower", "upper"):
            v = getattr(self, name)
            if v is not None:
                setattr(self, name, np.asarray(v, dtype=np.float64).reshape(-1))

    def clamp_target(self, q_ref: np.ndarray) -> np.ndarray:
        q_ref = np.asarray(q_ref, dtype=np.float64)
        if self.lower is not None:
            q_ref = np.maximum(q_ref, self.lower + self.limit_margin)
        if self.upper is not None:
            q_ref = np.minimum(q_ref, self.upper - self.limit_margin)
        return q_ref

    def command(self, q: np.ndarray, q_ref: np.ndarray, qdot_ff: np.ndarray | None = None) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        v = self.kp * (self.clamp_target(q_ref) - q)
        if qdot_ff is not None:
            v = v + np.asarray(qdot_ff, dtype=np.float64)
        return scale_to_limits(v, self.max_velocity)


# ---------------------------------------------------------------------------- trajectories


@dataclass
class Trajectory:
    """Joint values ``q`` (n, d) at times ``t`` (n,) from 0, linearly interpolated between."""

    t: np.ndarray
    q: np.ndarray
    joint_names: list[str]
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        self.q = np.asarray(self.q, dtype=np.float64)
        if self.q.ndim != 2 or self.q.shape[0] != self.t.shape[0] or self.t.shape[0] < 2:
            raise ValueError(f"trajectory needs t (n,) and q (n, d) with n >= 2, got {self.t.shape} "
                             f"and {self.q.shape}")
        if self.joint_names and len(self.joint_names) != self.q.shape[1]:
            raise ValueError("joint_names and q differ in width")
        if np.any(np.diff(self.t) <= 0) or abs(self.t[0]) > 1e-9:
            raise ValueError("t must start at 0 and increase")
        if not np.all(np.isfinite(self.q)):
            raise ValueError("q must be finite")

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @property
    def end(self) -> np.ndarray:
        return np.asarray(self.q[-1].copy())

    def at(self, tau: float) -> np.ndarray:
        """q at time ``tau`` (clamped to [0, duration])."""
        tau = float(np.clip(tau, 0.0, self.duration))
        return np.array([np.interp(tau, self.t, self.q[:, j]) for j in range(self.q.shape[1])])

    def peak_velocity(self) -> np.ndarray:
        return np.asarray(np.max(np.abs(np.diff(self.q, axis=0) / np.diff(self.t)[:, None]), axis=0))

    def to_json(self) -> dict[str, Any]:
        return {"format": TRAJECTORY_FORMAT, "joint_names": list(self.joint_names),
                "t": self.t.tolist(), "q": self.q.tolist(), "meta": self.meta}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Trajectory:
        if d.get("format") != TRAJECTORY_FORMAT:
            raise ValueError(f"not a {TRAJECTORY_FORMAT} file (format {d.get('format')!r})")
        return cls(t=np.asarray(d["t"]), q=np.asarray(d["q"]), joint_names=list(d["joint_names"]),
                   meta=dict(d.get("meta", {})))

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(self.to_json(), indent=1))
        return p

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        try:
            return cls.from_json(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError, KeyError) as e:
            raise ValueError(f"cannot read trajectory {path}: {e}") from e


def reorder(q: np.ndarray, names: list[str], want: list[str]) -> np.ndarray:
    """Values of ``q`` (in the order ``names``) in the order ``want``; KeyError when missing."""
    if not names or list(names) == list(want):
        return np.asarray(q, dtype=np.float64)
    index = {n: i for i, n in enumerate(names)}
    missing = [n for n in want if n not in index]
    if missing:
        raise KeyError(f"joints {missing} missing from {names}")
    return np.asarray([q[index[n]] for n in want], dtype=np.float64)


# ---------------------------------------------------------------------------- policies


@dataclass
class Decision:
    qdot: np.ndarray
    phase: str
    detail: str = ""
    error_norm: float = math.nan  # |q_ref - q| (rad)
    target: np.ndarray | None = None


class PeriodEstimate:
    """The control period from successive frame stamps (median of recent differences)."""

    def __init__(self, initial: float) -> None:
        self.initial = float(initial)
        self._last: float | None = None
        self._d: list[float] = []

    def reset(self) -> None:
        self._last = None
        self._d = []

    def update(self, stamp: float) -> float:
        if self._last is not None and stamp > self._last:
            self._d = (self._d + [stamp - self._last])[-15:]
        self._last = stamp
        return self.value

    @property
    def value(self) -> float:
        return float(np.median(self._d)) if self._d else self.initial


class ReplayPolicy:
    """Replay a recorded trajectory in joint space, timed from the first frame's stamp.

    SERVO while the trajectory runs; CONVERGED once its end has passed and the arm has stayed
    within ``tolerance`` (rad, every joint) of the last point for ``settle_frames`` frames;
    FAULT if that has not happened ``settle_timeout`` seconds after the end. The grasp is not
    looked at: with another grasp the same joint values put the hammer elsewhere.
    """

    def __init__(self, traj: Trajectory, law: TrackingLaw, period: float = 0.1,
                 tolerance: float = 2e-3, settle_frames: int = 3, settle_timeout: float = 5.0) -> None:
        self.traj = traj
        self.law = law
        self.tolerance = float(tolerance)
        self.settle_frames = int(settle_frames)
        self.settle_timeout = float(settle_timeout)
        self.period = PeriodEstimate(period)
        self.reset()

    def reset(self) -> None:
        self.t0: float | None = None
        self.frames = 0
        self._settled = 0
        self.period.reset()

    def step(self, stamp: float, q: np.ndarray) -> Decision:
        if self.t0 is None:
            self.t0 = float(stamp)
        dt = self.period.update(float(stamp))
        tau = float(stamp) - self.t0
        self.frames += 1
        q = np.asarray(q, dtype=np.float64)
        q_ref = self.traj.at(tau)
        ff = (self.traj.at(tau + dt) - q_ref) / dt
        qdot = self.law.command(q, q_ref, ff)
        err = float(np.max(np.abs(self.law.clamp_target(q_ref) - q)))
        end = tau >= self.traj.duration - 1e-9
        if end and float(np.max(np.abs(self.law.clamp_target(self.traj.end) - q))) <= self.tolerance:
            self._settled += 1
        else:
            self._settled = 0
        if self._settled >= self.settle_frames:
            return Decision(qdot, PHASE_CONVERGED, f"end of trajectory reached at t={tau:.2f} s",
                            err, q_ref)
        if end and tau > self.traj.duration + self.settle_timeout:
            return Decision(np.zeros_like(q), PHASE_FAULT,
                            f"end not reached {self.settle_timeout:.1f} s after the trajectory "
                            f"(|e|max {err:.4f} rad)", err, q_ref)
        return Decision(qdot, PHASE_SERVO, f"t={tau:.2f}/{self.traj.duration:.2f} s", err, q_ref)


class TargetPolicy:
    """Drive towards a joint target predicted anew each frame (behaviour cloning).

    The target is an exponential average of the predictions (``smoothing`` in [0, 1): the
    weight of the previous target). CONVERGED when, for ``steady_frames`` frames in a row, the
    arm is within ``reach_tol`` of the target and the target moved less than ``steady_tol``
    (rad, every joint); FAULT after ``max_frames`` frames without that.
    """

    def __init__(self, law: TrackingLaw, reach_tol: float = 0.01, steady_tol: float = 0.005,
                 steady_frames: int = 5, max_frames: int = 200, smoothing: float = 0.3) -> None:
        if not 0.0 <= smoothing < 1.0:
            raise ValueError("smoothing must be in [0, 1)")
        self.law = law
        self.reach_tol = float(reach_tol)
        self.steady_tol = float(steady_tol)
        self.steady_frames = int(steady_frames)
        self.max_frames = int(max_frames)
        self.smoothing = float(smoothing)
        self.reset()

    def reset(self) -> None:
        self.target: np.ndarray | None = None
        self.frames = 0
        self._steady = 0

    def step(self, q: np.ndarray, prediction: np.ndarray) -> Decision:
        q = np.asarray(q, dtype=np.float64)
        pred = self.law.clamp_target(np.asarray(prediction, dtype=np.float64))
        if not np.all(np.isfinite(pred)):
            return Decision(np.zeros_like(q), PHASE_FAULT, "non-finite prediction")
        prev = self.target
        self.target = pred if prev is None else self.smoothing * prev + (1 - self.smoothing) * pred
        self.frames += 1
        moved = math.inf if prev is None else float(np.max(np.abs(self.target - prev)))
        err = float(np.max(np.abs(self.target - q)))
        self._steady = self._steady + 1 if (err <= self.reach_tol and moved <= self.steady_tol) else 0
        qdot = self.law.command(q, self.target)
        if self._steady >= self.steady_frames:
            return Decision(qdot, PHASE_CONVERGED, f"target reached and steady for {self._steady} frames",
                            err, self.target.copy())
        if self.frames >= self.max_frames:
            return Decision(np.zeros_like(q), PHASE_FAULT,
                            f"no steady target after {self.frames} frames (|e|max {err:.4f} rad)",
                            err, self.target.copy())
        return Decision(qdot, PHASE_SERVO, f"|e|max {err:.4f} rad, target moved {moved:.4f} rad",
                        err, self.target.copy())
