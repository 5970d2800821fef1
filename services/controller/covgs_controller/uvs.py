"""Uncalibrated visual servoing: the maths of the controller, pure numpy (no zenoh).

The plant is an unknown map from the controlled joints ``q`` (n,) to the normalised task
error ``E(q)`` (m,) (see :mod:`covgs_controller.scaling`). Nothing is calibrated: the
controller estimates the image Jacobian ``J = dE/dq`` (m, n) from its own motions.

1. Exploration (phase EXPLORE). Hold still for a few frames to measure the noise level
   ``sigma = ||1.4826 MAD(E)||`` (:func:`robust_sigma`); then visit the 2n probe points
   ``q0 +- d e_j`` (clipped to the joint limits), stand at each for ``probe_frames`` frames,
   and take J from their median errors over the *measured* joint positions.
   ``probe_order="joint"`` (the default) goes q0 -> +d -> -d -> q0 joint by joint, each column
   the central difference of its pair less what the joints probed before moved meanwhile::

       J[:, j] = (E+ - E- - sum_{k != j} J[:, k] (q+_k - q-_k)) / (q+_j - q-_j)

   ``"sweep"`` visits the points in the order +0, +1, -0, +2, -1, ..., -(n-1), a move of d
   from each to the next with the joints moving at once (two frames a joint instead of four),
   and fits ``E_i = c + J (q_i - q0)`` over them by least squares (:func:`fit_probes`; for
   points exactly at ``q0 +- d e_j`` the same central differences). A joint whose change of
   the error across its two probes is below ``k * sqrt(2) * sigma`` is noise: it is probed
   again with ``d`` doubled (up to a cap). A joint that never moves the error measurably
   keeps a zero column.
2. Broyden rank-1 update on every frame (phase SERVO), with the secant of the last motion,
   after the innovation gate: a component of E further than
   ``gate_abs + gate_rel |J dq| + 3 sigma`` from the prediction ``E_prev + J dq`` is an outlier
   (a selection that jumped for a frame) and the prediction stands in for it, for at most
   ``gate_frames - 1`` frames in a row (a lasting jump is believed). The bound is never under
   ``gate_k`` robust standard deviations (1.4826 median |r|) of the last ``gate_window``
   innovations ``r = E - E_pred``, so a source that jitters in every frame is gated only for
   jumps beyond its jitter. When a held component is measured again (the jump lasted and is
   believed), its row makes no secant on that frame (``secant_skips_jumps``): the difference
   between the last stand-in and the measurement is the jump, a new selection, and
   ``|jump| / |dq|`` is no slope::

       J <- J + alpha * (dE - J dq) dq^T / (dq^T dq),   alpha in (0, 1]

   With ``alpha = 1`` the new J maps ``dq`` exactly to ``dE``. An update that makes ``cond(J)``
   exceed the limit is rolled back (the last well-conditioned J is kept); the condition is
   taken over the task's rank r, the singular values that exploration found above ``rcond`` of
   the largest (stereo pixel errors of one 3-D point span fewer dimensions than they have
   components). Several roll-backs in a row, an error growing for several frames in a row, or
   one that fell by less than ``stall_drop`` over ``stall_frames`` frames (the medians of the
   window's first and last quarters) trigger a new exploration. When ``||E||`` is then over
   ``backtrack`` times the least ``||E||`` servoing reached in the episode, the arm first goes
   back to the joints where that was and explores there: the steps that made it worse (a wrong
   selection that lasted, which led the arm astray) are undone, as in a line search. Optionally
   (``settle_share``) it stays there instead, SETTLED, when |E| is still over ``backtrack``
   times that least with the arm back where it was: the selection changed, not the arm.
3. Control law, a velocity command over the free joints f::

       q_dot_f = -lambda * J_f^#(E) + (I - J_f^+ J_f) * k_null * z(q)

   ``J^#`` is the damped least-squares inverse ``V diag(s / (s^2 + mu^2)) U^T`` with the
   damping ``mu^2 = (1 - (s_min / s0)^2) mu_max^2`` switched on only when the smallest kept
   singular value ``s_min`` falls below ``s0`` (Nakamura and Hanafusa 1986): the exact
   pseudo-inverse away from singularities, bounded speed near them; singular values under
   ``rcond * s_max`` are dropped. Where joints are redundant (n > rank) the second term moves
   the arm in the estimated null space away from its joint limits (``z = -grad H``, H a cost
   that is zero in the middle of each joint's range and grows in the outer ``limit_zone``;
   Liegeois 1977). Optionally (``trust_ref`` > 0) E is first scaled component-wise by
   :func:`trust_gains`, down for a component that followed J's predictions badly of late.
   Joint clamping: a joint whose next step would cross its limit is taken out
   of f and the rest re-solved. The result is scaled down as a whole (direction kept) to the
   per-joint speed limits and a maximum joint step per control period, then clipped so that
   no joint leaves its limits.
4. CONVERGED when ``||E|| < tolerance`` for ``converge_frames`` frames in a row; back to SERVO
   when it exceeds ``hysteresis * tolerance``. SETTLED (the options below) is the controller
   stopping short of the tolerance on purpose: commands zero until the next episode.

Options, off by default (the README has what they did in the learned trials): a noise
deadband (``deadband_k``: each component shrunk towards zero by k robust standard deviations
of its recent innovations, :func:`shrink`, for the law, the progress tests and convergence),
smaller probes for the re-probes (``reprobe_delta``), and no re-probe for a stall or a growth
once |E| is under a share of where the episode began (``quiet_share``; with ``quiet_stop``
such a stall settles, SETTLED, instead), and progress tests (stall, growth, backtrack) that
read the budget's weighted merit ``|w * E|`` instead of |E| (``progress_merit``), and the
secants by recursive least squares with forgetting instead of Broyden's update
(``rls_forget``, :func:`rls_update`).

5. Optionally (``budget``, seconds of the episode's observation stamps) the episode ends by
   going back to the joints ``q*`` where the error, smoothed, was least, and staying there
   (SETTLED, commands zero until the next episode; CONVERGED stays CONVERGED)::

       q* = q_{k - W/2},  k = argmin_k median(||w * E_{k-W+1}||, ..., ||w * E_k||)

   over windows of W = ``best_window`` consecutive servo frames, the measured errors (not the
   gate's stand-ins), each component weighted by the caller's ``merit_weights`` w (all 1 by
   default; the service gives them per constraint form). A learned error never reaches the
   tolerance; this returns the best iterate, as a line search does, instead of wherever the
   time limit finds the arm.

The controller is driven by observations, never by a clock: :meth:`UVSController.step` takes
one (error, joints, stamp) sample and returns one velocity command, so a lockstep plant gets
exactly one command per frame.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Generator
from dataclasses import dataclass

import numpy as np

#: (normalised error (m,), controlled joint positions (n,))
Obs = tuple[np.ndarray, np.ndarray]

PHASE_IDLE = "IDLE"
PHASE_EXPLORE = "EXPLORE"
PHASE_SERVO = "SERVO"
PHASE_CONVERGED = "CONVERGED"
PHASE_SETTLED = "SETTLED"
PHASE_FAULT = "FAULT"

PROBE_ORDERS = ("sweep", "joint")


# ---------------------------------------------------------------------------- Jacobians


def numerical_jacobian(f: Callable[[np.ndarray], np.ndarray], q: np.ndarray,
                       delta: float = 1e-4) -> np.ndarray:
    """Central-difference Jacobian ``J[:, j] = (f(q + d e_j) - f(q - d e_j)) / (2 d)``.

    Shapes: f (n,) -> (m,), q (n,) -> J (m, n).
    """
    q = np.asarray(q, dtype=np.float64)
    cols = []
    for j in range(q.shape[0]):
        step = np.zeros_like(q)
        step[j] = delta
        cols.append((np.asarray(f(q + step)) - np.asarray(f(q - step))) / (2.0 * delta))
    return np.stack(cols, axis=1)


def broyden_update(J: np.ndarray, dq: np.ndarray, de: np.ndarray, alpha: float = 1.0) -> np.ndarray:
    """Broyden's rank-1 secant update ``J + alpha (dE - J dq) dq^T / (dq^T dq)``.

    With ``alpha = 1`` the result satisfies the secant condition ``J' dq = dE`` and changes J
    only along ``dq`` (the least change in Frobenius norm that does).

    Shapes: J (m, n), dq (n,), de (m,) -> (m, n).
    """
    dq = np.asarray(dq, dtype=np.float64)
    de = np.asarray(de, dtype=np.float64)
    denom = float(dq @ dq)
    if denom <= 0.0:
        return np.array(J, dtype=np.float64)
    return J + alpha * np.outer(de - J @ dq, dq) / denom


def rls_update(J: np.ndarray, P: np.ndarray, dq: np.ndarray, de: np.ndarray, forget: float,
               p_max: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """One step of recursive least squares with exponential forgetting, for every row of J.

    J is the least-squares fit of the secants seen so far, each weighted by ``forget^age``,
    and of a prior (the probed J, with the information ``P^-1`` it was started with)::

        k  = P dq / (forget + dq^T P dq)
        J <- J + (dE - J dq) k^T
        P <- (P - k dq^T P) / forget

    Unlike Broyden's update (:func:`broyden_update`), which makes the newest secant hold
    exactly, a secant counts by how much it adds to what is known along its ``dq``: a noisy
    error's frame-to-frame jitter is averaged over the last ``1 / (1 - forget)`` frames or so
    instead of being taken for a slope. The clip keeps the information along every direction
    at least ``1 / p_max`` (the prior's, :attr:`UVSConfig.rls_prior`): servo steps move along
    few directions, and forgetting alone would grow P without bound along the others, until
    one step there is believed whole again.

    Shapes: J (m, n), P (n, n) symmetric positive definite, dq (n,), de (m,) -> (J, P).
    """
    if not 0.0 < forget <= 1.0:
        raise ValueError(f"forget must be in (0, 1], got {forget}")
    dq = np.asarray(dq, dtype=np.float64)
    de = np.asarray(de, dtype=np.float64)
    if J.shape != (de.shape[0], dq.shape[0]) or P.shape != (dq.shape[0], dq.shape[0]):
        raise ValueError(f"shapes: J {J.shape}, P {P.shape}, dq {dq.shape}, de {de.shape}")
    Pd = P @ dq
    k = Pd / (forget + float(dq @ Pd))
    J_new = J + np.outer(de - J @ dq, k)
    P_new = (P - np.outer(k, Pd)) / forget
    P_new = 0.5 * (P_new + P_new.T)
    if math.isfinite(p_max):
        w, V = np.linalg.eigh(P_new)
        if float(w[-1]) > p_max:
            P_new = (V * np.minimum(w, p_max)) @ V.T
    return J_new, P_new


def fit_probes(E: np.ndarray, dQ: np.ndarray) -> np.ndarray:
    """The Jacobian of probe measurements by least squares: ``E_i = c + J dQ_i``.

    ``dQ_i = q_i - q0`` are the measured joint offsets of probe point i from where the
    exploration began, ``E_i`` its errors; the offset c (the error at q0, with the plant's
    curvature) is fitted too and dropped. For points exactly at ``q0 +- d e_j`` the fit is the
    central difference ``(E+ - E-) / 2d`` of each joint's pair.

    Shapes: E (p, m), dQ (p, n) with p >= n + 1 -> J (m, n).
    """
    E = np.asarray(E, dtype=np.float64)
    dQ = np.asarray(dQ, dtype=np.float64)
    if E.ndim != 2 or dQ.ndim != 2 or E.shape[0] != dQ.shape[0]:
        raise ValueError(f"shapes: E {E.shape}, dQ {dQ.shape}")
    A = np.hstack([np.ones((dQ.shape[0], 1)), dQ])
    coef, *_ = np.linalg.lstsq(A, E, rcond=None)
    return np.ascontiguousarray(coef[1:].T)


def condition_number(J: np.ndarray, rank: int | None = None) -> float:
    """``s_1 / s_r``: over the first ``rank`` singular values (default all min(m, n) of them);
    inf when that many are not there.

    A task may have fewer dimensions than error components (four stereo pixel errors of one
    3-D point span three), so its Jacobian's last singular values are zero by nature; ``rank``
    says how many the task has. Shapes: J (m, n) -> scalar.
    """
    if J.size == 0:
        return math.inf
    s = np.linalg.svd(J, compute_uv=False)
    r = s.shape[0] if rank is None else max(1, min(int(rank), s.shape[0]))
    if not np.all(np.isfinite(s)) or s[r - 1] <= s[0] * np.finfo(np.float64).eps:
        return math.inf
    return float(s[0] / s[r - 1])


def robust_sigma(samples: np.ndarray) -> float:
    """The noise level ``||1.4826 MAD||`` of repeated observations of one error: the norm of
    each component's scaled median absolute deviation, which a minority of outliers (a
    selection that jumped for a frame) leaves alone, unlike the standard deviation. 0 for
    fewer than two samples. Shapes: samples (k, m) -> scalar."""
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        return 0.0
    mad = np.median(np.abs(x - np.median(x, axis=0)), axis=0)
    return float(np.linalg.norm(1.4826 * mad))


def trust_gains(innovations: np.ndarray, ref: float) -> np.ndarray:
    """Per-component gain factors ``g_i = 1 / (1 + (s_i / ref)^2)`` from how well the error
    followed the Jacobian's predictions: ``s_i`` is the RMS of component i's recent
    innovations ``|E - E_pred|``.

    A component that moves as J predicts (an oracle error, a selection that holds) keeps
    ``g ~ 1``; one whose selection keeps jumping to other features has large innovations and
    is driven gently, so that the arm, which integrates ``-g E`` over the frames, averages its
    jumps out instead of following each one (and dragging the components it couples to with
    them). RMS, not the median: a selection that holds for four frames and jumps on the fifth
    has a median innovation of nearly zero. All ones for ``ref <= 0`` or fewer than five
    frames. Shapes: innovations (k, m) -> (m,).
    """
    r = np.asarray(innovations, dtype=np.float64)
    if r.ndim != 2:
        raise ValueError(f"innovations must be (k, m), got shape {r.shape}")
    if ref <= 0 or r.shape[0] < 5:
        return np.ones(r.shape[1])
    s = np.sqrt(np.mean(r * r, axis=0))
    return 1.0 / (1.0 + (s / ref) ** 2)


def task_rank(J: np.ndarray, rcond: float) -> int:
    """How many singular values of J exceed ``rcond * s_max``. Shapes: J (m, n) -> int."""
    s = np.linalg.svd(J, compute_uv=False)
    return int(np.sum(s > rcond * s[0])) if s.size and s[0] > 0 else 0


def dls_pinv(J: np.ndarray, sigma0: float = 0.02, mu_max: float = 0.02,
             rcond: float = 0.0) -> np.ndarray:
    """Damped least-squares inverse ``V diag(s / (s^2 + mu^2)) U^T``.

    ``mu^2 = (1 - (s_min/sigma0)^2) mu_max^2`` when ``s_min < sigma0``, else 0 (plain
    pseudo-inverse). Singular values under ``rcond * s_max`` are dropped first: they are
    directions the task does not have (four stereo pixel errors of one 3-D point span only
    three dimensions), where an estimated J holds nothing but estimation error.

    Shapes: J (m, n) -> (n, m).
    """
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    keep = s > rcond * (s[0] if s.size else 0.0)
    kept = s[keep]
    s_min = float(kept[-1]) if kept.size else 0.0
    mu2 = 0.0 if s_min >= sigma0 else (1.0 - (s_min / sigma0) ** 2) * mu_max**2
    denom = s**2 + mu2
    inv = np.divide(s, denom, out=np.zeros_like(s), where=keep & (denom > 0))
    return (Vt.T * inv) @ U.T


def null_space_projector(J: np.ndarray, rcond: float = 1e-6) -> np.ndarray:
    """``I - J^+ J``: joint motions that leave the (estimated) error unchanged to first order
    (singular values under ``rcond * s_max`` count as zero). Shapes: J (m, n) -> (n, n).
    """
    n = J.shape[1]
    return np.eye(n) - np.linalg.pinv(J, rcond=max(rcond, 1e-12)) @ J


def joint_limit_repulsion(q: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                          zone: float = 0.15) -> np.ndarray:
    """``z = -grad H`` of the joint-limit cost
    ``H = sum_j w_j/2 [ (1 - d_lo/w_j)_+^2 + (1 - d_hi/w_j)_+^2 ]``, with ``d_lo = q - lower``,
    ``d_hi = upper - q`` and ``w_j = zone * (upper_j - lower_j)``.

    Zero in the middle of the range (no needless motion), rising linearly to 1 (towards the
    inside) at a limit; 0 for joints without finite limits. Shapes: (n,) -> (n,), in [-1, 1].
    """
    finite = np.isfinite(lower) & np.isfinite(upper) & (upper > lower)
    lo = np.where(finite, lower, -1.0)
    hi = np.where(finite, upper, 1.0)
    w = zone * (hi - lo)
    push_up = np.clip(1.0 - (q - lo) / w, 0.0, 1.0)
    push_down = np.clip(1.0 - (hi - q) / w, 0.0, 1.0)
    return np.where(finite, push_up - push_down, 0.0)


def control_velocity(J: np.ndarray, e: np.ndarray, gain: float, *, sigma0: float = 0.02,
                     mu_max: float = 0.02, rcond: float = 0.0, q: np.ndarray | None = None,
                     lower: np.ndarray | None = None, upper: np.ndarray | None = None,
                     null_gain: float = 0.0, dt: float = 0.1, margin: float = 0.0,
                     zone: float = 0.15) -> np.ndarray:
    """``q_dot = -gain * J_f^#(E) + (I - J_f^+ J_f) null_gain * z(q)`` (rad/s) over the free joints.

    Joint clamping: a joint whose next step ``q + q_dot dt`` would cross its limit (minus
    ``margin``) in the direction it is driven is taken out (its column dropped, its speed
    zero) and the rest re-solved, so that the other joints make up for it. Clipping it
    afterwards instead would bend the step away from the direction that lowers the error, and
    the arm would stall against the limit. ``z`` is :func:`joint_limit_repulsion`, acting in
    the (estimated) null space, so redundant joints (n > rank J) keep away from their limits.

    Shapes: J (m, n), e (m,), q/lower/upper (n,) -> (n,).
    """
    n = J.shape[1]
    limits = q is not None and lower is not None and upper is not None
    free = np.ones(n, dtype=bool)
    qdot = np.zeros(n)
    for _ in range(n):
        Jf = J[:, free]
        qdot = np.zeros(n)
        qdot[free] = -gain * (dls_pinv(Jf, sigma0, mu_max, rcond) @ e)
        if not limits:
            break
        assert q is not None and lower is not None and upper is not None
        if null_gain > 0.0:
            z = null_gain * joint_limit_repulsion(q, lower, upper, zone)[free]
            qdot[free] += null_space_projector(Jf, max(rcond, 1e-6)) @ z
        nxt = q + qdot * dt
        blocked = free & (((nxt < lower + margin) & (qdot < 0)) | ((nxt > upper - margin) & (qdot > 0)))
        if not blocked.any() or blocked.sum() == free.sum():
            break
        free &= ~blocked
    return qdot


def limit_velocity(qdot: np.ndarray, *, vmax: np.ndarray, dt: float, max_step: float,
                   q: np.ndarray | None = None, lower: np.ndarray | None = None,
                   upper: np.ndarray | None = None, margin: float = 0.0) -> np.ndarray:
    """Scale ``qdot`` down as a whole so that ``|qdot_j| <= vmax_j`` and ``|qdot_j| dt <=
    max_step``, then clip each joint so that ``q + qdot dt`` stays inside the limits (minus
    ``margin``); a joint already outside may only move back in.

    Scaling rather than clipping keeps the direction, which is what the error decrease
    relies on. Shapes: (n,) -> (n,).
    """
    qdot = np.where(np.isfinite(qdot), qdot, 0.0)
    peak = np.abs(qdot)
    scale = 1.0
    with np.errstate(divide="ignore"):
        ratios = np.where(peak > 0, vmax / np.maximum(peak, 1e-300), np.inf)
    scale = min(scale, float(np.min(ratios)) if ratios.size else 1.0)
    top = float(np.max(peak)) if peak.size else 0.0
    if top * dt > max_step > 0:
        scale = min(scale, max_step / (top * dt))
    qdot = qdot * scale
    if q is not None and lower is not None and upper is not None and dt > 0:
        lo = np.minimum((lower + margin - q) / dt, 0.0)
        hi = np.maximum((upper - margin - q) / dt, 0.0)
        qdot = np.clip(qdot, lo, hi)
    return qdot


# ---------------------------------------------------------------------------- controller


@dataclass
class UVSConfig:
    """Parameters of :class:`UVSController` (errors normalised, angles in rad, times in s)."""

    gain: float = 1.0  # lambda of q_dot = -lambda J^+ E, in 1/s
    tolerance: float = 0.004  # on ||E||; 2 px at f = 500 px
    converge_frames: int = 5
    hysteresis: float = 2.0
    probe_delta: float = 0.1  # rad
    # rad, the probes of a re-probe (an episode's later explorations); 0: probe_delta. A
    # learned trial spends some 60% of its frames exploring, and each exploration swings the
    # face some 40 mm each way from where the servo had brought it (README)
    reprobe_delta: float = 0.0
    probe_max_scale: float = 4.0  # a rejected probe doubles d up to this factor
    probe_retries: int = 2
    probe_gain: float = 0.8  # fraction of the remaining distance commanded per period
    probe_reach: float = 0.25  # a probe target counts as reached within this fraction of d
    move_max_frames: int = 12
    noise_frames: int = 3
    # "joint": joint by joint, q0 -> +d -> -d -> q0; "sweep": the 2n probe points in one pass,
    # each a move of d from the last (+0, +1, -0, +2, -1, ...), J their least-squares fit.
    # The sweep explores in 18 frames instead of 31, and the learned trials lost by it (21 of
    # 60 paired against 26, the saved frames spent on re-probes; controller README), so the
    # joint order stays
    probe_order: str = "joint"
    # frames held at each probe point; their median is its error. 3 makes a probe robust to
    # a selection that jumps for a frame; a learned selection of still images does not, and
    # the holds took 42 of each exploration's 58 frames: 1 gave 18 -> 26 of 60 paired learned
    # trials (README)
    probe_frames: int = 1
    noise_factor: float = 3.0
    noise_floor: float = 1e-6
    broyden_alpha: float = 1.0
    # the secants by recursive least squares with this forgetting factor instead of Broyden's
    # rank-1 update (rls_update): each frame's secant is weighed against what the probes and
    # the recent frames say, not believed whole. A learned line's sine jitters by 0.05-0.1 a
    # frame while a servo step of 0.02 rad moves it by about as much (README). 0: Broyden
    rls_forget: float = 0.0
    # rad^2: how much the probed J counts, as the squared length of one secant it is worth
    # (P = I / rls_prior after each exploration)
    rls_prior: float = 0.01
    broyden_min_step: float = 1e-3  # rad; smaller motions carry more noise than slope
    cond_max: float = 5e4
    max_rollbacks: int = 3
    diverge_factor: float = 2.0  # a re-probe when |E| grew diverge_frames frames in a row
    diverge_frames: int = 5  # to over diverge_factor times its best: J no longer fits
    stall_frames: int = 40  # a re-probe when |E| fell less than stall_drop over this many frames
    # (the medians of the window's first and last quarters)
    stall_drop: float = 0.1
    max_explorations: int = 4
    # a re-probe where |E| is over backtrack times the least |E| of the episode first moves the
    # arm back to where that was (the step that made it worse is undone, as a line search
    # would), so the new Jacobian is measured where the error and the selection were good; 0: off
    backtrack: float = 2.0
    # a backtrack that finds |E| still over backtrack times the least once back at the joints
    # where it was least has seen the error change with the arm where it was: the selection
    # changed, not the task. With settle_share > 0 the arm then stays there (SETTLED, held
    # until the next episode) instead of exploring the new selection, provided the least was
    # under settle_share times the episode's first |E| (progress under the old selection).
    # 0: off (README: the learned trials)
    settle_share: float = 0.0
    # no re-probe for a stall or a growth while |E| (the median of the last stall_frames / 4
    # frames) is under quiet_share times the episode's first |E|: there the error has come
    # down to what a learned selection's jitter leaves (a right choice may sit anywhere on the
    # face and the nail's top), and a re-probe swings the face some 40 mm off the nail. 0: off
    quiet_share: float = 0.0
    # with quiet_share on: a stall in the quiet zone settles instead (SETTLED, commands zero
    # until the next episode). A learned error that has come down to a share of where it began
    # and no longer falls is at what its jitter leaves; servoing it on moved the face off the
    # nail as often as onto it (README). A real tolerance for an error whose floor is unknown
    quiet_stop: bool = False
    # an episode budget in seconds of observation stamps (frames x period without them): once
    # spent, the arm goes back to the joints where the median |w * E| (step's merit_weights)
    # of best_window consecutive servo frames was least, and settles there (SETTLED, commands
    # zero until the next episode). A learned error never reaches the tolerance, so without a
    # budget a trial ends wherever its time limit finds the arm, often in a re-probe's swing;
    # the best iterate is what a line search would return. 0: off
    budget: float = 0.0
    best_window: int = 9
    # the progress tests (stall, growth, the least |E| and the backtrack to it) read the
    # merit |w * E| of step's merit_weights instead of |E|. A learned line's sine, 3 times the
    # point's share of |E| at a re-probe, moved 4 times as much before it (README)
    progress_merit: bool = False
    # a return is done when every joint is within finish_reach (rad) of its target, or after
    # finish_frames frames
    finish_reach: float = 0.005
    finish_frames: int = 40
    # innovation gate: a component further than gate_abs + gate_rel |J dq| (+ the noise) from
    # what J predicts is an outlier (a selection that jumped) and the prediction stands in for
    # it, until it has been out gate_frames frames in a row (then the jump is real); 0: off
    gate_abs: float = 0.03
    gate_rel: float = 0.5
    gate_frames: int = 4
    # and never tighter than gate_k robust standard deviations of the recent innovations: a
    # source whose every frame jitters (a selection right, but on another corner of the face)
    # is not gated for its jitter, only for jumps beyond it
    gate_k: float = 3.0
    gate_window: int = 20
    # per-component trust (trust_gains): q_dot = -lambda J^#(g * E), g_i = 1 / (1 + (s_i /
    # trust_ref)^2) with s_i the RMS of the last gate_window innovations; the progress tests
    # (stall, growth, the least |E|) then read |g * E|. 0: off (g = 1). 0.1 was no better in
    # the learned trials (README), so it is off
    trust_ref: float = 0.0
    # a row held by the gate and then measured again makes no secant on that frame (the jump
    # believed is a new selection). Learned trials, seed 900: mean distance 108 -> 70 mm; the
    # oracle's trials are the same to the step (README)
    secant_skips_jumps: bool = True
    # noise deadband (deadband_k > 0): the law, the progress tests and the convergence test read
    # each component shrunk towards zero by deadband_k robust standard deviations (1.4826
    # median |r|) of its last gate_window innovations, sign(e) max(|e| - k s, 0). A learned
    # line-to-line error sits at 0.1-0.2 with the hammer within 3 degrees of the nail and
    # jumps by as much from frame to frame; servoing it moved the arm off the nail and its stall
    # re-probed there (README). What is within the noise is as good as this error gets: it
    # moves nothing, and when every component is within it the controller converges. 0: off
    deadband_k: float = 0.0
    sigma0: float = 0.02
    mu_max: float = 0.02
    max_step: float = 0.1  # rad per control period, any joint
    rcond: float = 0.01  # singular values under rcond * s_max are not part of the task
    null_gain: float = 0.5  # rad/s of joint-limit avoidance at a limit
    limit_zone: float = 0.15  # fraction of a joint's range, at each end, where avoidance acts
    limit_margin: float = 0.02  # rad
    period: float = 0.1  # control period assumed until the stamps say otherwise
    max_velocity: float = 1.0  # rad/s, when the robot does not say

    def __post_init__(self) -> None:
        if not 0 < self.broyden_alpha <= 1:
            raise ValueError(f"broyden_alpha must be in (0, 1], got {self.broyden_alpha}")
        if not 0 <= self.rls_forget <= 1:
            raise ValueError(f"rls_forget must be in [0, 1] (0: Broyden), got {self.rls_forget}")
        if self.rls_prior <= 0:
            raise ValueError(f"rls_prior must be > 0, got {self.rls_prior}")
        if self.reprobe_delta < 0:
            raise ValueError(f"reprobe_delta must be >= 0, got {self.reprobe_delta}")
        if self.probe_order not in PROBE_ORDERS:
            raise ValueError(f"probe_order must be one of {PROBE_ORDERS}, got {self.probe_order!r}")
        for name in ("probe_frames", "noise_frames", "gate_window", "best_window",
                     "finish_frames", "max_explorations"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("gate_frames", "gate_abs", "gate_rel", "gate_k", "backtrack", "trust_ref",
                     "settle_share", "quiet_share", "deadband_k", "budget", "finish_reach"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


class PeriodEstimator:
    """The control period from observation stamps: median of the recent positive gaps.

    Gaps over ``max_gap`` (a hold, a reset) are ignored so they do not slow the arm later.
    """

    def __init__(self, default: float, window: int = 9, max_gap: float = 1.0) -> None:
        self.default = default
        self.max_gap = max_gap
        self._gaps: deque[float] = deque(maxlen=window)
        self._last: float | None = None

    def update(self, t: float) -> float:
        if self._last is not None:
            gap = t - self._last
            if 0.0 < gap <= self.max_gap:
                self._gaps.append(gap)
        self._last = t
        return self.value

    @property
    def value(self) -> float:
        return float(np.median(self._gaps)) if self._gaps else self.default


class ExplorationFailed(RuntimeError):
    pass


class Settled(Exception):
    """An exploration that ends where it began: back at the least |E| (``settle_share``)."""


class UVSController:
    """Exploration, Broyden and the control law as one observation-driven state machine.

    Phases: IDLE (nothing seen yet), EXPLORE, SERVO, CONVERGED, SETTLED, FAULT. Holding (stale errors,
    lost perception, e-stop) is the service's business: it simply does not call :meth:`step`
    and commands zero; the last (q, E) pair stays a valid secant for when it resumes, since the
    arm does not move while held.

    Shapes: n controlled joints; errors (m,) fixed after the first observation.
    """

    def __init__(self, n_joints: int, config: UVSConfig | None = None,
                 lower: np.ndarray | None = None, upper: np.ndarray | None = None,
                 max_velocity: np.ndarray | None = None) -> None:
        self.n = int(n_joints)
        self.cfg = config or UVSConfig()
        self.lower = _vec(lower, self.n, -np.inf)
        self.upper = _vec(upper, self.n, np.inf)
        self.vmax = _vec(max_velocity, self.n, self.cfg.max_velocity)
        self.stats = {"probes": 0, "probes_rejected": 0, "rollbacks": 0, "explorations": 0,
                      "broyden_updates": 0, "steps": 0, "gated": 0, "backtracks": 0}
        self.reset()

    # -- state
    def reset(self) -> None:
        """Forget everything (a new episode: the grasp or the plant may have changed)."""
        self.phase = PHASE_IDLE
        self.detail = ""
        self.J: np.ndarray | None = None
        self._J_good: np.ndarray | None = None
        self._P: np.ndarray | None = None  # rls_forget: the secants' inverse information
        self._P_good: np.ndarray | None = None
        self.rank: int | None = None  # of the task, from the explored J
        self.m: int | None = None
        self.noise = 0.0
        self.error_norm = math.nan
        self._prev: Obs | None = None
        self._out = np.zeros(0, dtype=np.int64)  # frames in a row each component was gated
        self._innovations: deque[np.ndarray] = deque(maxlen=max(self.cfg.gate_window, 1))
        self._explorer: Generator[np.ndarray, Obs, tuple[np.ndarray, Obs]] | None = None
        self._period = PeriodEstimator(self.cfg.period)
        self._under = 0
        self._rollbacks = 0
        self._best = math.inf
        self._recent: deque[float] = deque(maxlen=self.cfg.stall_frames)
        self._growing = 0
        self._explorations = 0
        self._least = math.inf  # the least gated |E| of the episode (servoing), and where
        self._q_least: np.ndarray | None = None
        self.gains = np.ones(0)  # the last servo step's trust_gains (m,)
        self._jumped = np.zeros(0, dtype=bool)  # measured now after being held: no secant
        self._norm_w = math.inf  # |g * E| of the last servo step, ungated (backtrack test)
        # |E| where the episode began, the median of its first still frames (settle_share,
        # quiet_share)
        self._first_norm = math.nan
        # settled (budget, quiet_stop, settle_share; or converged when the budget was spent):
        # commands zero until reset
        self._settled = False
        # the budget: the episode's clock, and the least median |E| over best_window
        # consecutive servo frames with the joints at the window's middle frame
        self._t0: float | None = None
        self._frames = 0
        self._window: deque[tuple[float, np.ndarray]] = deque(maxlen=self.cfg.best_window)
        self._best_median = math.inf
        self._q_best_median: np.ndarray | None = None
        self._finisher: Generator[np.ndarray, Obs, Obs] | None = None  # the return
        self._merit_w: np.ndarray | None = None  # step's merit_weights, None: all 1

    @property
    def condition(self) -> float:
        """cond(J) over the task's rank (see :func:`condition_number`)."""
        return condition_number(self.J, self.rank) if self.J is not None else math.nan

    @property
    def least(self) -> tuple[float, np.ndarray | None]:
        """The least (gated) |E| servoing reached in this episode, and the joints it was at."""
        return self._least, None if self._q_least is None else self._q_least.copy()

    @property
    def best_median(self) -> tuple[float, np.ndarray | None]:
        """The least median |E| over ``best_window`` consecutive servo frames, and the joints
        at that window's middle frame (where :attr:`UVSConfig.budget` returns)."""
        q = None if self._q_best_median is None else self._q_best_median.copy()
        return self._best_median, q

    @property
    def period(self) -> float:
        return self._period.value

    # -- the one entry point
    def step(self, e: np.ndarray, q: np.ndarray, t: float | None = None,
             merit_weights: np.ndarray | None = None) -> np.ndarray:
        """One observation in, one velocity command (rad/s, (n,)) out.

        ``merit_weights`` (m,), >= 0: how much each component of ``e`` counts in the
        budget's merit, the median ``|w * E|`` whose least the return goes back to (see
        :attr:`UVSConfig.budget`); None: all 1. The law and the gate read ``e`` as it is,
        and so do the progress tests unless :attr:`UVSConfig.progress_merit`."""
        e = np.asarray(e, dtype=np.float64).reshape(-1)
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape[0] != self.n:
            raise ValueError(f"expected {self.n} joint positions, got {q.shape[0]}")
        if merit_weights is not None:
            w = np.asarray(merit_weights, dtype=np.float64).reshape(-1)
            if w.shape != e.shape or not np.all(w >= 0):
                raise ValueError(f"merit_weights must be {e.shape[0]} values >= 0, got "
                                 f"{w.shape[0]}: {w}")
            # all zero would make every window equally good: the plain norm instead
            self._merit_w = None if not np.any(w > 0) or np.all(w == 1.0) else w
        else:
            self._merit_w = None
        if t is not None:
            self._period.update(float(t))
        self.stats["steps"] += 1
        self.error_norm = float(np.linalg.norm(e))
        if self.phase == PHASE_FAULT or self._settled:
            return np.zeros(self.n)
        self._frames += 1
        clock = float(t) if t is not None else self._frames * self.cfg.period
        # the earliest, not the first: a source whose clock starts at 0 sends a first stamp
        # that reads as "none" (GeometricError.image_stamp 0), and the service's stand-in,
        # the arrival time, is on another clock, far ahead of the frames after it
        if self._t0 is None or clock < self._t0:
            self._t0 = clock
        if self._finisher is not None:
            return self._limit(self._finish_step((e, q)), q)
        if self.cfg.budget > 0 and clock - self._t0 >= self.cfg.budget:
            spent = f"budget of {self.cfg.budget:g} s spent ({clock - self._t0:.3g} s)"
            return self._limit(self._start_finish((e, q), spent), q)
        if self.m is not None and e.shape[0] != self.m:
            self._prev = None
            self.J = self._J_good = None
            self.rank = None
            self.phase = PHASE_IDLE
            self.detail = f"error size changed {self.m} -> {e.shape[0]}"
        self.m = e.shape[0]
        if self.phase == PHASE_IDLE:
            qdot = self._start_explore((e, q), self.detail or "initial Jacobian")
        elif self.phase == PHASE_EXPLORE:
            qdot = self._explore_step((e, q))
        else:
            qdot = self._servo_step(e, q)
        return self._limit(qdot, q)

    # -- the budget
    def _start_finish(self, obs: Obs, why: str) -> np.ndarray:
        if self.phase == PHASE_CONVERGED:  # within the tolerance: there is no better place
            return self._settle(f"settled: {why}, converged", PHASE_CONVERGED)
        if self._q_best_median is None:  # no servo window yet: nothing to go back to
            return self._settle(f"settled: {why}, before {self.cfg.best_window} servo frames")
        self._explorer = None
        merit = "|E|" if self._merit_w is None else "|w * E|"
        self.detail = (f"{why}: back to where the median {merit} was least "
                       f"({self._best_median:.3g})")
        self._finisher = self._move_to(self._q_best_median, obs, reach=self.cfg.finish_reach,
                                       frames=self.cfg.finish_frames)
        return self._finish_step(None)

    def _finish_step(self, obs: Obs | None) -> np.ndarray:
        """The return's next command (``obs`` None: its first, from the observation it began
        with); settles once there."""
        assert self._finisher is not None
        try:
            return next(self._finisher) if obs is None else self._finisher.send(obs)
        except StopIteration:
            self._finisher = None
            return self._settle(f"settled: {self.detail}")

    def _track_best_median(self, norm: float, q: np.ndarray) -> None:
        self._window.append((norm, q.copy()))
        if len(self._window) < self.cfg.best_window:
            return
        median = float(np.median([n for n, _ in self._window]))
        if median < self._best_median:
            self._best_median = median
            self._q_best_median = self._window[len(self._window) // 2][1].copy()

    # -- exploration
    def _start_explore(self, obs: Obs, why: str) -> np.ndarray:
        self._window.clear()  # the window spans consecutive servo frames only
        if self._explorations >= self.cfg.max_explorations:
            gave_up = f"gave up after {self._explorations} explorations ({why})"
            if self.cfg.budget > 0 and self._q_best_median is not None:
                # an episode with a budget ends at its best iterate either way
                return self._start_finish(obs, gave_up)
            return self._fault(gave_up)
        self._explorations += 1
        self.stats["explorations"] += 1
        self.phase = PHASE_EXPLORE
        self.detail = why
        start = None
        if (self.cfg.backtrack > 0 and self._q_least is not None
                and self._norm_w > self.cfg.backtrack * self._least):
            start = self._q_least
            self.detail = f"{why}; back to where |E| was {self._least:.3g}"
            self.stats["backtracks"] += 1
        delta = (self.cfg.reprobe_delta if self._explorations > 1 and self.cfg.reprobe_delta > 0
                 else self.cfg.probe_delta)
        self._explorer = self._explore(obs, start, delta)
        return next(self._explorer)

    def _explore_step(self, obs: Obs) -> np.ndarray:
        assert self._explorer is not None
        try:
            return self._explorer.send(obs)
        except StopIteration as stop:
            J, last = stop.value
        except ExplorationFailed as exc:
            return self._fault(str(exc))
        except Settled as settled:
            return self._settle(str(settled))
        self.J = J
        self._J_good = J.copy()
        if self.cfg.rls_forget > 0:
            self._P = np.eye(self.n) / self.cfg.rls_prior
            self._P_good = self._P.copy()
        self.rank = task_rank(J, self.cfg.rcond)
        self._prev = None
        self._rollbacks = 0
        self._best = math.inf
        self._recent.clear()
        self._innovations.clear()  # they measured the old J as much as the error
        self._growing = 0
        self._under = 0
        self.phase = PHASE_SERVO
        self.detail = (f"explored: rank {self.rank}, cond {self.condition:.3g}, "
                       f"noise {self.noise:.2g}")
        return self._servo_step(*last)

    def _explore(self, obs: Obs, start: np.ndarray | None = None, base: float | None = None
                 ) -> Generator[np.ndarray, Obs, tuple[np.ndarray, Obs]]:
        cfg = self.cfg
        base = cfg.probe_delta if base is None else base
        if start is not None:
            obs = yield from self._move_to(start, obs, base)
        e, q = obs
        q0 = q.copy()
        samples = [e]
        for _ in range(max(cfg.noise_frames, 1) - 1):
            e, q = yield np.zeros(self.n)
            samples.append(e)
        obs = (e, q)
        still = float(np.linalg.norm(self._progress_w(np.median(np.stack(samples), axis=0))))
        if math.isnan(self._first_norm):
            self._first_norm = still
        if (start is not None and cfg.settle_share > 0 and still > cfg.backtrack * self._least
                and self._least < cfg.settle_share * self._first_norm):
            raise Settled(f"settled where |E| was least ({self._least:.3g}); there it is "
                          f"{still:.3g} now: the selection changed, not the arm")
        self.noise = max(robust_sigma(np.stack(samples)), cfg.noise_floor)
        threshold = cfg.noise_factor * math.sqrt(2.0) * self.noise
        if cfg.probe_order == "sweep":
            J, useful, obs = yield from self._probe_sweep(obs, q0, base, threshold)
        else:
            J, useful, obs = yield from self._probe_joints(obs, q0, base, threshold)
        if useful == 0:
            raise ExplorationFailed("no joint changes the error above the noise level")
        return J, obs

    def _probe_joints(self, obs: Obs, q0: np.ndarray, base: float, threshold: float
                      ) -> Generator[np.ndarray, Obs, tuple[np.ndarray, int, Obs]]:
        """``probe_order="joint"``: joint by joint, q0 -> +d -> -d -> q0; each column is the
        central difference of its two probe points."""
        cfg = self.cfg
        e = obs[0]
        J = np.zeros((e.shape[0], self.n))
        useful = 0
        for j in range(self.n):
            delta = base
            for _ in range(cfg.probe_retries + 1):
                self.stats["probes"] += 1
                lo = max(q0[j] - delta, self.lower[j] + cfg.limit_margin)
                hi = min(q0[j] + delta, self.upper[j] - cfg.limit_margin)
                target = q0.copy()
                target[j] = hi
                obs = yield from self._move_to(target, obs, delta)
                obs = e_plus, q_plus = yield from self._hold(obs)
                target[j] = lo
                obs = yield from self._move_to(target, obs, delta)
                obs = e_minus, q_minus = yield from self._hold(obs)
                dq = q_plus - q_minus
                span = float(dq[j])
                # joints probed earlier may not sit exactly at q0 (reach tolerance): take their
                # share out with the columns already known; unprobed joints have not moved
                dq[j] = 0.0
                de = e_plus - e_minus - J @ dq
                if abs(span) >= 0.25 * delta and float(np.linalg.norm(de)) > threshold:
                    J[:, j] = de / span
                    useful += 1
                    break
                self.stats["probes_rejected"] += 1
                delta = min(2.0 * delta, base * cfg.probe_max_scale)
            obs = yield from self._move_to(q0, obs, base)
        return J, useful, obs

    def _probe_sweep(self, obs: Obs, q0: np.ndarray, base: float, threshold: float
                     ) -> Generator[np.ndarray, Obs, tuple[np.ndarray, int, Obs]]:
        """``probe_order="sweep"``: the 2n probe points ``q0 +- d e_j`` in the order +0, +1,
        -0, +2, -1, ..., -(n-1), then back to q0. Consecutive points differ by at most d in
        any joint, and the joints move at once, so each takes the frames of one move of d
        (the joint order's +d -> -d is a move of 2d, and its returns to q0 a move more).

        J is then the least-squares fit over every probe point ``i`` measured::

            E_i = c + J (q_i - q0)

        which for points exactly at ``q0 +- d e_j`` is the central difference of each joint's
        pair, and takes out what the other joints' reach residuals moved. A joint whose column
        changes the error across its probes (``|J[:, j]| span_j``) by no more than the noise
        threshold is probed again, alone, with d doubled (the joint order's retry).
        """
        cfg = self.cfg
        deltas = np.full(self.n, base)
        pending = list(range(self.n))
        done = np.zeros(self.n, dtype=bool)
        E_pts: list[np.ndarray] = []
        Q_pts: list[np.ndarray] = []
        J = np.zeros((obs[0].shape[0], self.n))
        for _ in range(cfg.probe_retries + 1):
            order = [(pending[0], 1.0)]
            for a, b in zip(pending[1:], pending[:-1], strict=True):
                order += [(a, 1.0), (b, -1.0)]
            order.append((pending[-1], -1.0))
            reached: dict[int, list[float]] = {j: [] for j in pending}
            for j, sign in order:
                if sign > 0:
                    self.stats["probes"] += 1
                target = q0.copy()
                target[j] = (min(q0[j] + deltas[j], self.upper[j] - cfg.limit_margin) if sign > 0
                             else max(q0[j] - deltas[j], self.lower[j] + cfg.limit_margin))
                obs = yield from self._move_to(target, obs, float(deltas[j]))
                obs = e_i, q_i = yield from self._hold(obs)
                E_pts.append(e_i)
                Q_pts.append(q_i)
                reached[j].append(float(q_i[j]))
            J = fit_probes(np.stack(E_pts), np.stack(Q_pts) - q0)
            retry = []
            for j in pending:
                span = abs(reached[j][0] - reached[j][1])
                if span >= 0.25 * deltas[j] and float(np.linalg.norm(J[:, j])) * span > threshold:
                    done[j] = True
                else:
                    self.stats["probes_rejected"] += 1
                    retry.append(j)
                    deltas[j] = min(2.0 * deltas[j], base * cfg.probe_max_scale)
            pending = retry
            if not pending:
                break
        J[:, ~done] = 0.0  # never above the noise: a zero column, as in the joint order
        obs = yield from self._move_to(q0, obs, base)
        return J, int(done.sum()), obs

    def _move_to(self, target: np.ndarray, obs: Obs, delta: float = 0.0, *,
                 reach: float | None = None, frames: int | None = None
                 ) -> Generator[np.ndarray, Obs, Obs]:
        """Drive all controlled joints to ``target``; returns the first observation there
        (within ``reach``, by default ``probe_reach`` of the probe size ``delta``), or the last
        after ``frames`` (default ``move_max_frames``)."""
        if reach is None:
            reach = max(self.cfg.probe_reach * delta, 1e-3)
        for _ in range(self.cfg.move_max_frames if frames is None else frames):
            gap = target - obs[1]
            if float(np.max(np.abs(gap))) <= reach:
                return obs
            obs = yield self.cfg.probe_gain * gap / self.period
        return obs

    def _hold(self, obs: Obs) -> Generator[np.ndarray, Obs, Obs]:
        """Stand still for ``probe_frames`` frames in all: (the component-wise median of their
        errors, the mean of their joint positions). One frame whose selection jumped does not
        make a Jacobian column."""
        es, qs = [obs[0]], [obs[1]]
        for _ in range(max(self.cfg.probe_frames, 1) - 1):
            e, q = yield np.zeros(self.n)
            es.append(e)
            qs.append(q)
        return np.median(np.stack(es), axis=0), np.mean(np.stack(qs), axis=0)

    def _gate(self, e: np.ndarray, q: np.ndarray) -> np.ndarray:
        """``e`` with its outlying components replaced by J's prediction from the last frame
        (see :attr:`UVSConfig.gate_abs`); counts them in ``stats["gated"]``. Records the
        innovation ``|e - E_pred|`` (for the gate's spread and :attr:`UVSConfig.trust_ref`)."""
        cfg = self.cfg
        if self._prev is None or self.J is None:
            self._out = np.zeros(e.shape[0], dtype=np.int64)
            self._jumped = np.zeros(e.shape[0], dtype=bool)
            return e
        step = self.J @ (q - self._prev[1])
        pred = self._prev[0] + step
        innovation = np.abs(e - pred)
        if self._innovations and self._innovations[-1].shape != innovation.shape:
            self._innovations.clear()
        past = np.stack(self._innovations) if len(self._innovations) >= 5 else None
        self._innovations.append(innovation)
        bound = cfg.gate_abs + cfg.gate_rel * np.abs(step) + cfg.noise_factor * self.noise
        if past is not None:
            # |r| of zero-mean noise has median 0.6745 sigma: 1.4826 median |r| is sigma
            bound = np.maximum(bound, cfg.gate_k * 1.4826 * np.median(past, axis=0))
        out = innovation > bound
        if cfg.gate_frames <= 0:
            self._out = np.zeros(e.shape[0], dtype=np.int64)
            self._jumped = np.zeros(e.shape[0], dtype=bool)
            return e
        if self._out.shape != out.shape:
            self._out = np.zeros(e.shape[0], dtype=np.int64)
        was_held = (self._out > 0) & (self._out < cfg.gate_frames)
        self._out = np.where(out, self._out + 1, 0)
        held = out & (self._out < cfg.gate_frames)
        # measured now, a stand-in before: the difference holds whatever jump was held back
        self._jumped = was_held & ~held
        self.stats["gated"] += int(held.any())
        return np.where(held, pred, e)

    # -- servoing
    def _servo_step(self, e: np.ndarray, q: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        assert self.J is not None and self._J_good is not None
        raw_norm = self.error_norm
        raw = e
        # what was measured, not the gate's stand-ins
        merit = raw_norm if self._merit_w is None else float(np.linalg.norm(self._merit_w * e))
        self._track_best_median(merit, q)
        e = self._gate(e, q)
        band = self._deadband(e.shape[0])  # zeros without the deadband
        if self._prev is not None:
            dq = q - self._prev[1]
            de = e - self._prev[0]
            if cfg.secant_skips_jumps and self._jumped.shape == de.shape:
                # a jump believed after gate_frames is a new selection, not a slope: a row
                # whose last value was the gate's stand-in makes no secant (a held row has
                # the prediction's zero residual anyway)
                de = np.where(self._jumped, self.J @ dq, de)
            if cfg.deadband_k > 0:
                # a row whose predicted change is within its noise band measures the noise,
                # not the slope: near the goal the steps are small and such secants wreck J
                de = np.where(np.abs(self.J @ dq) < band, self.J @ dq, de)
            if float(np.linalg.norm(dq)) > cfg.broyden_min_step:
                if cfg.rls_forget > 0:
                    assert self._P is not None
                    J_new, self._P = rls_update(self.J, self._P, dq, de, cfg.rls_forget,
                                                1.0 / cfg.rls_prior)
                else:
                    J_new = broyden_update(self.J, dq, de, cfg.broyden_alpha)
                c_new = condition_number(J_new, self.rank)
                if c_new > cfg.cond_max and c_new > condition_number(self._J_good, self.rank):
                    self.stats["rollbacks"] += 1
                    self._rollbacks += 1
                    self.J = self._J_good.copy()
                    if self._P_good is not None:
                        self._P = self._P_good.copy()
                    if self._rollbacks > cfg.max_rollbacks:
                        return self._start_explore((e, q), f"re-probe: cond {c_new:.3g}")
                else:
                    self.stats["broyden_updates"] += 1
                    self.J = J_new
                    self._J_good = J_new.copy()
                    if self._P is not None:
                        self._P_good = self._P.copy()
                    self._rollbacks = 0
        self._prev = (e, q)

        self.gains = (trust_gains(np.stack(self._innovations), cfg.trust_ref)
                      if self._innovations else np.ones(e.shape[0]))
        ew = shrink(self.gains * e, band)  # what the law drives and the progress tests judge
        norm = float(np.linalg.norm(self._progress_w(ew)))
        # ungated, for the backtrack
        self._norm_w = float(np.linalg.norm(self._progress_w(shrink(self.gains * raw, band))))
        if cfg.deadband_k > 0:
            raw_norm = float(np.linalg.norm(shrink(raw, band)))
        self._best = min(self._best, norm)
        if norm < self._least:
            self._least, self._q_least = norm, q.copy()
        last = self._recent[-1] if self._recent else math.inf
        self._growing = self._growing + 1 if norm > last else 0
        self._recent.append(norm)
        stalled = self._stalled()
        # with the deadband, a converged error is one within the noise: flat is what it does
        # there, and its least is about zero, so neither a stall nor growth over twice the
        # least says that J no longer fits; it goes back to SERVO (hysteresis) first
        probing_allowed = cfg.deadband_k <= 0 or self.phase != PHASE_CONVERGED
        # and an error within a band's width of the noise is as far as this error goes: its
        # stall is no sign of a wrong J, nor is its growth from a least of about zero
        near_noise = cfg.deadband_k > 0 and norm <= float(np.linalg.norm(self._progress_w(band)))
        quiet = self._quiet()
        if quiet and stalled and cfg.quiet_stop and norm > cfg.tolerance:
            return self._settle(f"settled: |E| {self._quarter_median(newest=True):.3g} under "
                                f"{cfg.quiet_share:g} of where the episode began "
                                f"({self._first_norm:.3g}), and no longer falling")
        if norm > cfg.tolerance and probing_allowed and not near_noise and not quiet:
            if self._growing >= cfg.diverge_frames and norm > cfg.diverge_factor * self._best:
                return self._start_explore((e, q), f"re-probe: error grew to {norm:.3g}")
            if stalled:
                return self._start_explore((e, q), f"re-probe: stalled at {norm:.3g}")

        # the phase follows what was measured, never a prediction standing in for it
        self._under = self._under + 1 if raw_norm < cfg.tolerance else 0
        if self.phase != PHASE_CONVERGED and self._under >= cfg.converge_frames:
            self.phase = PHASE_CONVERGED
            self.detail = f"|E| < {cfg.tolerance:g} for {self._under} frames"
        elif self.phase == PHASE_CONVERGED and raw_norm > cfg.hysteresis * cfg.tolerance:
            self.phase = PHASE_SERVO
            self.detail = f"left tolerance: |E| {raw_norm:.3g}"
            if cfg.deadband_k > 0:  # the progress tests start afresh from here
                self._recent.clear()
                self._growing = 0
                self._best = norm
        elif self.phase not in (PHASE_SERVO, PHASE_CONVERGED):
            self.phase = PHASE_SERVO
        return control_velocity(self.J, ew, cfg.gain, sigma0=cfg.sigma0, mu_max=cfg.mu_max,
                                rcond=cfg.rcond, q=q, lower=self.lower, upper=self.upper,
                                null_gain=cfg.null_gain, dt=self.period,
                                margin=cfg.limit_margin, zone=cfg.limit_zone)

    def _progress_w(self, e: np.ndarray) -> np.ndarray:
        """``e`` as the progress tests read it: weighted by the merit's weights with
        ``progress_merit``, as it is without."""
        if not self.cfg.progress_merit or self._merit_w is None:
            return e
        return self._merit_w * e

    def _deadband(self, m: int) -> np.ndarray:
        """Per component (m,): ``deadband_k`` robust standard deviations of the recent
        innovations; zeros while fewer than 5 are known (just after an exploration) or off."""
        if self.cfg.deadband_k <= 0 or len(self._innovations) < 5 \
                or self._innovations[-1].shape[0] != m:
            return np.zeros(m)
        return self.cfg.deadband_k * 1.4826 * np.median(np.stack(self._innovations), axis=0)

    def _quiet(self) -> bool:
        """Is |E| down to under ``quiet_share`` of where the episode began (the median of the
        last ``stall_frames / 4`` frames, so one frame that dips does not make it so)?"""
        cfg = self.cfg
        if cfg.quiet_share <= 0 or not self._recent or math.isnan(self._first_norm):
            return False
        return self._quarter_median(newest=True) < cfg.quiet_share * self._first_norm

    def _quarter_median(self, newest: bool) -> float:
        """The median |E| of the newest (or oldest) ``stall_frames / 4`` frames of the window."""
        k = max(1, self.cfg.stall_frames // 4)
        window = list(self._recent)
        return float(np.median(window[-k:] if newest else window[:k]))

    def _stalled(self) -> bool:
        """Did |E| fall by less than ``stall_drop`` over the last ``stall_frames`` frames? The
        median of the window's newest quarter against that of its oldest quarter: with one
        frame at each end, a learned error, which jitters by half its size from frame to frame,
        looks stalled now and then even while it falls."""
        cfg = self.cfg
        if len(self._recent) < cfg.stall_frames:
            return False
        return self._quarter_median(newest=True) > (1.0 - cfg.stall_drop) * self._quarter_median(newest=False)

    def _settle(self, why: str, phase: str = PHASE_SETTLED) -> np.ndarray:
        """Stop here (SETTLED: short of the tolerance; CONVERGED: within it): commands zero
        until the next episode."""
        self.phase = phase
        self.detail = why
        self._settled = True
        self._explorer = None
        return np.zeros(self.n)

    def _fault(self, why: str) -> np.ndarray:
        self.phase = PHASE_FAULT
        self.detail = why
        self._explorer = None
        return np.zeros(self.n)

    def _limit(self, qdot: np.ndarray, q: np.ndarray) -> np.ndarray:
        return limit_velocity(qdot, vmax=self.vmax, dt=self.period, max_step=self.cfg.max_step,
                              q=q, lower=self.lower, upper=self.upper,
                              margin=self.cfg.limit_margin)


def shrink(e: np.ndarray, band: np.ndarray) -> np.ndarray:
    """Soft threshold: each component moved towards zero by its ``band``, none past it.

    Shapes: e, band (m,); band >= 0."""
    return np.sign(e) * np.maximum(np.abs(e) - band, 0.0)


def _vec(v: np.ndarray | None, n: int, fill: float) -> np.ndarray:
    if v is None:
        return np.full(n, fill, dtype=np.float64)
    out = np.asarray(v, dtype=np.float64).reshape(-1)
    if out.shape[0] != n:
        raise ValueError(f"expected {n} values, got {out.shape[0]}")
    return out
