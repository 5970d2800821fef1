"""The UVS maths without a bus: Jacobian estimation, Broyden, the control law and the phases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from covgs_controller.uvs import (
    PeriodEstimator,
    UVSConfig,
    UVSController,
    broyden_update,
    condition_number,
    control_velocity,
    dls_pinv,
    fit_probes,
    joint_limit_repulsion,
    limit_velocity,
    null_space_projector,
    numerical_jacobian,
    rls_update,
    robust_sigma,
    shrink,
    task_rank,
    trust_gains,
)

#: probe frames for the plants below whose error is noisy at rest too (a camera's sensor noise,
#: unlike a learned selection of still images): there a probe's error is the median of 3
#: frames, ``--probe-frames 3``, the setting for such a source (the default is 1; README)
NOISY_AT_REST = 3


def smooth_map(q: np.ndarray) -> np.ndarray:
    """A smooth nonlinear R^4 -> R^3 map with a known Jacobian."""
    return np.array([
        math.sin(q[0]) + 0.5 * math.sin(q[0] + q[1]),
        math.cos(q[0]) * q[2] + q[3] ** 2,
        math.exp(0.3 * q[1]) - q[2] * q[3],
    ])


def smooth_jacobian(q: np.ndarray) -> np.ndarray:
    c01 = 0.5 * math.cos(q[0] + q[1])
    return np.array([
        [math.cos(q[0]) + c01, c01, 0.0, 0.0],
        [-math.sin(q[0]) * q[2], 0.0, math.cos(q[0]), 2 * q[3]],
        [0.0, 0.3 * math.exp(0.3 * q[1]), -q[3], -q[2]],
    ])


def run(ctrl: UVSController, f, q: np.ndarray, dt: float = 0.1, frames: int = 800,
        noise: float = 0.0, rng: np.random.Generator | None = None, stop_on=("CONVERGED",)):
    """Close the loop on a kinematic plant: q <- q + q_dot dt. Returns (q, frames used)."""
    rng = rng or np.random.default_rng(0)
    for k in range(frames):
        e = f(q) + (rng.normal(0.0, noise, f(q).shape) if noise else 0.0)
        qdot = ctrl.step(e, q, k * dt)
        if ctrl.phase in stop_on:
            return q, k
        q = q + qdot * dt
    return q, frames


def test_numerical_jacobian_matches_the_analytic_one():
    q = np.array([0.3, -0.4, 0.8, 0.5])
    J = numerical_jacobian(smooth_map, q, 1e-5)
    assert J.shape == (3, 4)
    np.testing.assert_allclose(J, smooth_jacobian(q), atol=1e-8)


def test_exploration_estimates_the_jacobian_by_central_differences():
    q0 = np.array([0.3, -0.4, 0.8, 0.5])
    ctrl = UVSController(4, UVSConfig(probe_delta=0.05))
    q = q0.copy()
    for k in range(200):
        qdot = ctrl.step(smooth_map(q), q, k * 0.1)
        if ctrl.phase != "EXPLORE":
            break
        q = q + qdot * 0.1
    assert ctrl.phase == "SERVO" and ctrl.J is not None
    assert ctrl.stats["probes"] == 4 and ctrl.stats["probes_rejected"] == 0
    # the probes are central differences of +-0.05 rad: O(d^2) from the true Jacobian
    J_true = smooth_jacobian(q0)
    assert np.max(np.abs(ctrl.J - J_true)) < 0.02, (ctrl.J, J_true)
    J_num = numerical_jacobian(smooth_map, q0, 1e-5)
    assert np.max(np.abs(ctrl.J - J_num)) < 0.02
    assert np.allclose(q, q0, atol=0.03), "exploration returns to where it started"


def test_fit_probes_is_the_central_difference_and_takes_out_the_other_joints_residuals():
    # exact points q0 +- d e_j: (E+ - E-) / 2d per column, whatever the offset and curvature
    J_true = np.array([[1.0, -2.0], [0.5, 3.0]])
    dQ = np.array([[0.1, 0.0], [0.0, 0.1], [-0.1, 0.0], [0.0, -0.1]])
    E = 0.7 + dQ @ J_true.T + 0.4 * (dQ ** 2).sum(axis=1, keepdims=True)  # a bowl: no slope
    np.testing.assert_allclose(fit_probes(E, dQ), J_true, atol=1e-12)
    # joint 1 still 0.02 off on its way back when joint 0's minus point is read: a central
    # difference of joint 0's pair alone would be (E[2] - E[0]) / 0.2 = J[:, 0] - 0.1 J[:, 1]
    dQ[2] = [-0.1, 0.02]
    E = 0.7 + dQ @ J_true.T
    np.testing.assert_allclose(fit_probes(E, dQ), J_true, atol=1e-12)
    with pytest.raises(ValueError, match="shapes"):
        fit_probes(E[:3], dQ)


def _explored_frames(order: str, f, q0: np.ndarray) -> tuple[UVSController, int]:
    ctrl = UVSController(q0.shape[0], UVSConfig(probe_delta=0.05, probe_order=order))
    q = q0.copy()
    for k in range(200):
        qdot = ctrl.step(f(q), q, k * 0.1)
        if ctrl.phase != "EXPLORE":
            return ctrl, k
        q = q + qdot * 0.1
    raise AssertionError("still exploring")


def test_the_sweep_measures_the_joint_orders_jacobian_in_about_half_the_frames():
    q0 = np.array([0.3, -0.4, 0.8, 0.5])
    sweep, sweep_frames = _explored_frames("sweep", smooth_map, q0)
    joint, joint_frames = _explored_frames("joint", smooth_map, q0)
    assert sweep.J is not None and joint.J is not None
    assert sweep.stats["probes"] == 4 and sweep.stats["probes_rejected"] == 0
    np.testing.assert_allclose(sweep.J, smooth_jacobian(q0), atol=0.02)  # O(d^2), as the joints'
    np.testing.assert_allclose(sweep.J, joint.J, atol=0.01)
    # the 2n points a move of d apart and one back to q0, after the noise frames: 2 + 8 + 1
    n = q0.shape[0]
    assert sweep_frames <= UVSConfig().noise_frames + 2 * n + 1 < joint_frames, (sweep_frames, joint_frames)


def test_the_sweep_moves_each_joint_once_by_d_either_way_and_ends_where_it_began():
    A = np.random.default_rng(4).normal(0.0, 0.5, (3, 5))
    ctrl = UVSController(5, UVSConfig(probe_delta=0.1, probe_order="sweep"))
    q0 = np.zeros(5)
    q, most_off = q0.copy(), np.zeros(5)
    for k in range(100):
        qdot = ctrl.step(A @ q, q, k * 0.1)
        if ctrl.phase != "EXPLORE":
            break
        q = q + qdot * 0.1
        most_off = np.maximum(most_off, np.abs(q - q0))
    assert ctrl.phase == "SERVO" and ctrl.J is not None
    np.testing.assert_allclose(ctrl.J, A, atol=1e-9)  # a linear plant: exact
    assert np.all(most_off <= 0.1 + 1e-9) and np.all(most_off >= 0.075)  # every joint, d at most
    assert np.max(np.abs(q - q0)) <= 0.025  # back where it began, within the reach


@pytest.mark.parametrize("order", ["sweep", "joint"])
def test_either_order_repeats_a_probe_lost_in_the_noise_and_zeroes_a_joint_that_stays_there(order):
    A = np.array([[1.0, 0.05, 0.0, 0.004], [0.0, 0.05, 1.0, 0.004]])
    ctrl = UVSController(4, UVSConfig(probe_delta=0.1, noise_frames=8, probe_retries=4,
                                      probe_max_scale=16.0, probe_frames=NOISY_AT_REST,
                                      probe_order=order))
    explore(ctrl, A, 0.005)
    assert ctrl.phase == "SERVO" and ctrl.J is not None
    assert ctrl.stats["probes"] == 3 + ctrl.stats["probes_rejected"]  # three joints got through
    assert ctrl.stats["probes_rejected"] >= 5 + 1  # joint 3 all five times, joint 1 at least once
    np.testing.assert_allclose(ctrl.J[:, 1], A[:, 1], atol=0.025)
    np.testing.assert_array_equal(ctrl.J[:, 3], 0.0)


def explore(ctrl: UVSController, A: np.ndarray, noise: float, seed: int = 3) -> None:
    rng = np.random.default_rng(seed)
    q = np.zeros(A.shape[1])
    for k in range(400):
        qdot = ctrl.step(A @ q + rng.normal(0.0, noise, A.shape[0]), q, k * 0.1)
        if ctrl.phase != "EXPLORE":
            return
        q = q + qdot * 0.1


def test_a_probe_lost_in_the_noise_is_repeated_with_a_larger_motion():
    # joint 1 moves the error by 0.05 per rad: a +-0.1 rad probe is within the noise
    A = np.array([[1.0, 0.05, 0.0], [0.0, 0.05, 1.0]])
    noise = 0.005
    ctrl = UVSController(3, UVSConfig(probe_delta=0.1, noise_frames=8, probe_retries=4,
                                      probe_max_scale=16.0))
    explore(ctrl, A, noise)
    assert ctrl.phase == "SERVO"
    assert ctrl.stats["probes_rejected"] >= 1
    assert ctrl.stats["probes"] == 3 + ctrl.stats["probes_rejected"]  # every joint got through
    assert 0.3 * noise < ctrl.noise < 3 * noise * math.sqrt(2)
    assert ctrl.J is not None
    np.testing.assert_allclose(ctrl.J[:, 1], A[:, 1], atol=0.025)
    np.testing.assert_allclose(ctrl.J, A, atol=0.12)


def test_a_joint_that_never_rises_above_the_noise_keeps_a_zero_column():
    A = np.array([[1.0, 0.004, 0.0], [0.0, 0.004, 1.0]])
    ctrl = UVSController(3, UVSConfig(probe_delta=0.1, noise_frames=8, probe_retries=2))
    explore(ctrl, A, 0.01)
    assert ctrl.phase == "SERVO"
    assert ctrl.stats["probes_rejected"] == 3  # 1 + 2 retries of joint 1
    assert ctrl.J is not None
    np.testing.assert_array_equal(ctrl.J[:, 1], 0.0)
    np.testing.assert_allclose(ctrl.J[:, [0, 2]], A[:, [0, 2]], atol=0.2)


def test_exploration_fails_when_no_joint_moves_the_error():
    ctrl = UVSController(2, UVSConfig(probe_retries=1))
    _, _ = run(ctrl, lambda q: np.array([0.3, 0.2]), np.zeros(2), stop_on=("FAULT",), frames=200)
    assert ctrl.phase == "FAULT" and "noise" in ctrl.detail
    assert not np.any(ctrl.step(np.array([0.3, 0.2]), np.zeros(2), 100.0)), "FAULT commands zero"


def test_broyden_update_satisfies_the_secant_condition():
    rng = np.random.default_rng(1)
    J = rng.normal(size=(3, 5))
    dq, de = rng.normal(size=5), rng.normal(size=3)
    J1 = broyden_update(J, dq, de, alpha=1.0)
    np.testing.assert_allclose(J1 @ dq, de, atol=1e-12)
    # only the dq direction changes
    w = rng.normal(size=5)
    w -= (w @ dq) / (dq @ dq) * dq
    np.testing.assert_allclose(J1 @ w, J @ w, atol=1e-12)
    half = broyden_update(J, dq, de, alpha=0.5)
    np.testing.assert_allclose(half @ dq, 0.5 * (J @ dq + de), atol=1e-12)
    np.testing.assert_array_equal(broyden_update(J, np.zeros(5), de), J)


def test_broyden_converges_on_a_linear_plant():
    rng = np.random.default_rng(2)
    A = rng.normal(0.0, 0.5, (6, 7))
    q_star = rng.uniform(-0.3, 0.3, 7)
    ctrl = UVSController(7, UVSConfig())
    q, k = run(ctrl, lambda q: A @ (q - q_star), q_star + rng.uniform(-0.3, 0.3, 7))
    assert ctrl.phase == "CONVERGED", ctrl.detail
    assert np.linalg.norm(A @ (q - q_star)) < UVSConfig().tolerance
    assert ctrl.stats["explorations"] == 1 and ctrl.stats["broyden_updates"] > 10
    assert k < 200


def test_broyden_converges_on_a_nonlinear_plant_far_from_the_probe_point():
    q_goal = np.array([0.9, -0.6, 0.4, 0.2])

    def f(q: np.ndarray) -> np.ndarray:
        return smooth_map(q) - smooth_map(q_goal)

    q0 = np.array([0.2, 0.1, 0.9, 0.6])
    ctrl = UVSController(4, UVSConfig(tolerance=1e-3))
    q, _ = run(ctrl, f, q0)
    assert ctrl.phase == "CONVERGED", ctrl.detail
    assert np.linalg.norm(f(q)) < 1e-3
    # far from where it was probed: the Jacobian had to be tracked by Broyden
    assert np.max(np.abs(smooth_jacobian(q) - smooth_jacobian(q0))) > 0.1
    assert ctrl.stats["broyden_updates"] > 5


def test_broyden_alpha_below_one_still_converges():
    rng = np.random.default_rng(5)
    A = rng.normal(0.0, 0.5, (3, 7))
    ctrl = UVSController(7, UVSConfig(broyden_alpha=0.3))
    q, _ = run(ctrl, lambda q: A @ q - np.array([0.1, -0.2, 0.05]), np.zeros(7))
    assert ctrl.phase == "CONVERGED"


def test_rls_without_forgetting_is_the_least_squares_fit_of_the_prior_and_the_secants():
    rng = np.random.default_rng(7)
    J0 = rng.normal(size=(3, 4))
    prior = 0.01  # rad^2: the prior counts as sqrt(0.01) = 0.1 rad of secant along each axis
    dqs, des = rng.normal(0.0, 0.05, (12, 4)), rng.normal(size=(12, 3))
    J, P = J0.copy(), np.eye(4) / prior
    for dq, de in zip(dqs, des, strict=True):
        J, P = rls_update(J, P, dq, de, forget=1.0)
    # argmin_J sum |J dq_i - de_i|^2 + prior |J - J0|^2, row by row, by hand
    X = np.vstack([dqs, math.sqrt(prior) * np.eye(4)])
    Y = np.vstack([des, math.sqrt(prior) * J0.T])
    want = np.linalg.lstsq(X, Y, rcond=None)[0].T
    np.testing.assert_allclose(J, want, atol=1e-9)
    np.testing.assert_allclose(P, np.linalg.inv(X.T @ X), atol=1e-6)


def test_rls_averages_the_jitter_that_broyden_takes_for_a_slope():
    rng = np.random.default_rng(8)
    A = rng.normal(0.0, 1.0, (2, 3))
    J_rls, P = A + rng.normal(0.0, 0.3, A.shape), np.eye(3) / 0.01
    J_broyden = J_rls.copy()
    for _ in range(200):
        dq = rng.normal(0.0, 0.02, 3)  # servo-sized steps, a learned line's jitter
        de = A @ dq + rng.normal(0.0, 0.02, 2)
        J_rls, P = rls_update(J_rls, P, dq, de, forget=0.95, p_max=100.0)
        J_broyden = broyden_update(J_broyden, dq, de)
    assert np.linalg.norm(J_rls - A) < 0.3 * np.linalg.norm(J_broyden - A)
    assert np.linalg.norm(J_rls - A) < 0.5


def test_rls_forgets_along_the_directions_it_moved_in_and_never_below_the_prior_elsewhere():
    J, P = np.zeros((1, 2)), np.eye(2) / 0.01
    for _ in range(500):  # steps along the first joint only
        J, P = rls_update(J, P, np.array([0.2, 0.0]), np.array([0.4]), forget=0.9, p_max=100.0)
    np.testing.assert_allclose(J, [[2.0, 0.0]], atol=1e-9)  # the slope, and nothing made up
    assert np.all(np.linalg.eigvalsh(P) <= 100.0 + 1e-9)  # no wind-up along the second
    # along the first, what the last ten frames or so say (0.4 rad^2 of secants), not more
    assert 2.0 < P[0, 0] < 3.0
    with pytest.raises(ValueError, match="forget"):
        rls_update(J, P, np.ones(2), np.ones(1), forget=0.0)
    with pytest.raises(ValueError, match="shapes"):
        rls_update(J, P, np.ones(3), np.ones(1), forget=0.9)


def _jittery_line_run(cfg: UVSConfig, seed: int) -> float:
    """A nonlinear plant (6 errors, 7 joints) whose last two components jitter by N(0, 0.06)
    in every frame once the arm moves (a learned line's sine), the others by N(0, 0.01),
    for a 29-s episode with its budget. -> the true |E| where the budget returned the arm."""
    rng = np.random.default_rng(seed)
    A = rng.normal(0.0, 0.5, (6, 7))
    A[4:] *= 2.0
    B = rng.normal(0.0, 0.5, (6, 7))

    def f(q: np.ndarray) -> np.ndarray:
        return A @ q + 0.3 * np.sin(B @ q)

    ctrl = UVSController(7, cfg)
    q = rng.uniform(-1.0, 1.0, 7)
    q *= 1.5 / np.linalg.norm(A @ q)
    for k in range(290):
        noise = np.zeros(6)
        if k >= cfg.noise_frames:
            noise[:4] = rng.normal(0.0, 0.01, 4)
            noise[4:] = rng.normal(0.0, 0.06, 2)
        q = q + ctrl.step(f(q) + noise, q, k * 0.1) * 0.1
    assert ctrl.phase == "SETTLED"
    return float(np.linalg.norm(f(q)))


def test_rls_secants_bring_a_jittery_plant_nearer_than_broyden():
    broyden = [_jittery_line_run(UVSConfig(budget=28.5), s) for s in range(6)]
    rls = [_jittery_line_run(UVSConfig(budget=28.5, rls_forget=0.95), s) for s in range(6)]
    assert np.median(rls) < 0.3 * np.median(broyden), (rls, broyden)


def test_rls_converges_on_a_clean_nonlinear_plant_far_from_the_probe_point():
    q_goal = np.array([0.9, -0.6, 0.4, 0.2])

    def f(q: np.ndarray) -> np.ndarray:
        return smooth_map(q) - smooth_map(q_goal)

    ctrl = UVSController(4, UVSConfig(tolerance=1e-3, rls_forget=0.9))
    q, _ = run(ctrl, f, np.array([0.2, 0.1, 0.9, 0.6]))
    assert ctrl.phase == "CONVERGED", ctrl.detail
    assert np.linalg.norm(f(q)) < 1e-3


def test_converged_needs_several_frames_and_has_hysteresis():
    cfg = UVSConfig(converge_frames=4, tolerance=0.01)
    ctrl = UVSController(2, cfg)
    f = lambda q: np.array([q[0] - 0.05, q[1] + 0.02])  # noqa: E731
    q, _ = run(ctrl, f, np.zeros(2))
    assert ctrl.phase == "CONVERGED"
    # an error just over tolerance is not enough to leave CONVERGED; over hysteresis is
    ctrl.step(np.array([0.015, 0.0]), q, 1000.0)
    assert ctrl.phase == "CONVERGED"
    ctrl.step(np.array([0.05, 0.0]), q, 1000.1)
    assert ctrl.phase == "SERVO"


def test_ill_conditioned_update_is_rolled_back_then_reprobed():
    cfg = UVSConfig(cond_max=50.0, max_rollbacks=2)
    ctrl = UVSController(2, cfg)
    A = np.eye(2)
    q, _ = run(ctrl, lambda q: A @ q - 0.5, np.zeros(2), stop_on=("SERVO",))
    J_good = ctrl.J.copy()
    e = A @ q - 0.5
    ctrl.step(e, q, 100.0)
    for i in range(3):
        # joint 1 moved but the error did not: the secant update zeroes its column (singular J)
        q = q + np.array([0.0, 0.05])
        ctrl.step(e, q, 100.1 + 0.1 * i)
        if ctrl.phase == "EXPLORE":
            break
        np.testing.assert_array_equal(ctrl.J, J_good)
    assert ctrl.stats["rollbacks"] == 3
    assert ctrl.phase == "EXPLORE" and "cond" in ctrl.detail


def test_dls_is_the_pseudo_inverse_away_from_singularities_and_bounded_near_them():
    rng = np.random.default_rng(4)
    J = rng.normal(size=(3, 5))
    np.testing.assert_allclose(dls_pinv(J, sigma0=1e-3, mu_max=0.1), np.linalg.pinv(J), atol=1e-10)
    J_sing = np.array([[1.0, 0.0], [0.0, 1e-6]])
    plain = np.linalg.pinv(J_sing) @ np.array([0.0, 1.0])
    damped = dls_pinv(J_sing, sigma0=0.05, mu_max=0.05) @ np.array([0.0, 1.0])
    assert np.linalg.norm(plain) > 1e5 and np.linalg.norm(damped) < 1e-2
    # rcond drops directions the task does not have at all
    cut = dls_pinv(np.array([[1.0, 0.0], [0.0, 1e-3]]), sigma0=1e-4, rcond=0.01)
    np.testing.assert_allclose(cut, [[1.0, 0.0], [0.0, 0.0]])
    assert condition_number(np.diag([2.0, 0.5])) == pytest.approx(4.0)
    assert condition_number(np.array([[1.0, 1.0], [1.0, 1.0]])) == math.inf


def test_condition_over_the_task_rank_ignores_dimensions_the_task_lacks():
    # three error components that only span two dimensions (like stereo pixels of one point)
    J = np.array([[1.0, 0.0, 0.0], [0.0, 0.5, 0.0], [1.0, 0.5, 1e-9]])
    assert task_rank(J, rcond=0.01) == 2
    assert condition_number(J) > 1e8
    assert condition_number(J, rank=2) < 10
    ctrl = UVSController(3)
    f = lambda q: np.array([q[0] - 0.2, 0.5 * q[1], q[0] - 0.2 + 0.5 * q[1]])  # noqa: E731
    run(ctrl, f, np.zeros(3))
    assert ctrl.phase == "CONVERGED" and ctrl.rank == 2 and ctrl.condition < 10


def test_velocity_limits_scale_the_whole_step_and_keep_its_direction():
    qdot = np.array([3.0, -1.0, 0.5])
    out = limit_velocity(qdot, vmax=np.array([1.0, 1.0, 1.0]), dt=0.1, max_step=1.0)
    np.testing.assert_allclose(out, qdot / 3.0)
    out = limit_velocity(qdot, vmax=np.full(3, 10.0), dt=0.1, max_step=0.05)
    assert np.max(np.abs(out)) * 0.1 == pytest.approx(0.05)
    np.testing.assert_allclose(out / np.linalg.norm(out), qdot / np.linalg.norm(qdot))
    # no step leaves the limits; a joint outside may only come back
    out = limit_velocity(np.array([1.0, -1.0]), vmax=np.full(2, 5.0), dt=0.1, max_step=1.0,
                         q=np.array([0.95, -1.2]), lower=np.full(2, -1.0), upper=np.full(2, 1.0))
    assert 0.95 + out[0] * 0.1 <= 1.0 + 1e-12 and out[1] == 0.0
    assert not np.any(limit_velocity(np.array([np.nan, 1.0]), vmax=np.ones(2), dt=0.1, max_step=1.0)[:1])


def test_null_space_motion_leaves_the_error_alone_and_moves_away_from_limits():
    J = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # joints 0 and 1 are redundant
    N = null_space_projector(J)
    np.testing.assert_allclose(J @ N, 0.0, atol=1e-12)
    lower, upper = np.full(3, -1.0), np.full(3, 1.0)
    q = np.array([0.95, -0.95, 0.0])
    z = joint_limit_repulsion(q, lower, upper)
    assert z[0] < 0 < z[1] and z[2] == 0.0
    qdot = control_velocity(J, np.zeros(2), gain=1.0, q=q, lower=lower, upper=upper, null_gain=0.5)
    assert qdot[0] < 0 < qdot[1], "the redundant pair slides away from both limits"
    np.testing.assert_allclose(J @ qdot, 0.0, atol=1e-12)


def test_joint_clamping_lets_the_other_joints_take_over():
    J = np.array([[1.0, 0.5]])
    lower, upper = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    q = np.array([0.999, 0.0])  # joint 0 at its upper limit, the error asks for +q0
    qdot = control_velocity(J, np.array([-0.2]), gain=1.0, q=q, lower=lower, upper=upper,
                            dt=0.1, margin=0.0)
    assert qdot[0] == 0.0 and qdot[1] > 0
    np.testing.assert_allclose(J @ qdot, 0.2)


def test_redundant_plant_keeps_off_its_joint_limits_while_converging():
    rng = np.random.default_rng(6)
    A = rng.normal(0.0, 0.5, (3, 7))
    lower, upper = np.full(7, -1.0), np.full(7, 1.0)
    q0 = np.array([0.93, 0.0, -0.93, 0.0, 0.0, 0.0, 0.0])
    b = A @ np.full(7, 0.1)
    ctrl = UVSController(7, UVSConfig(null_gain=1.0), lower=lower, upper=upper)
    q, _ = run(ctrl, lambda q: A @ q - b, q0)
    assert ctrl.phase == "CONVERGED"
    assert np.all(q <= upper) and np.all(q >= lower)
    # both started in the avoidance zone (15% of the range at each end); both left it
    assert abs(q[0]) < 0.9 and abs(q[2]) < 0.9, q


def test_period_estimate_follows_the_stamps_and_ignores_gaps():
    est = PeriodEstimator(default=0.5)
    assert est.value == 0.5
    for t in [0.0, 0.1, 0.2, 0.3, 5.0, 5.1, 5.2]:
        est.update(t)
    assert est.value == pytest.approx(0.1)


def test_error_size_change_restarts_exploration():
    ctrl = UVSController(2)
    run(ctrl, lambda q: q - 0.1, np.zeros(2), stop_on=("SERVO",))
    ctrl.step(np.zeros(3), np.zeros(2), 50.0)
    assert ctrl.phase == "EXPLORE" and "size" in ctrl.detail


# ---------------------------------------------------------------------------- outliers
# A learned selector is right in most frames, not all: in the others the error jumps to what
# another pair of features says. These tests feed the controller such jumps.


def test_robust_sigma_ignores_a_minority_of_outliers():
    rng = np.random.default_rng(0)
    x = 0.01 * rng.normal(size=(9, 4))
    x[3] = 5.0
    assert robust_sigma(x) < 0.05
    assert np.linalg.norm(np.std(x, axis=0)) > 1.0  # what the standard deviation makes of it
    assert robust_sigma(x[:1]) == 0.0


def _explored(cfg: UVSConfig, A: np.ndarray, jump_every: int) -> UVSController:
    """Explore the linear plant ``A q`` where every ``jump_every``-th frame's error is off."""
    ctrl = UVSController(A.shape[1], cfg)
    q = np.zeros(A.shape[1])
    for k in range(400):
        e = A @ q + (3.0 if k % jump_every == jump_every - 1 else 0.0)
        qdot = ctrl.step(e, q, k * 0.1)
        if ctrl.phase != "EXPLORE":
            break
        q = q + qdot * 0.1
    assert ctrl.phase == "SERVO" and ctrl.J is not None
    return ctrl


def test_a_frame_that_jumps_while_probing_does_not_make_a_jacobian_column():
    A = np.random.default_rng(6).normal(0.0, 0.5, (4, 3))
    ctrl = _explored(UVSConfig(probe_frames=3), A, jump_every=5)
    assert ctrl.J is not None
    np.testing.assert_allclose(ctrl.J, A, atol=0.05)
    # one frame per probe point (the default): the jumps make columns of their own
    single = _explored(UVSConfig(probe_frames=1), A, jump_every=5)
    assert single.J is not None and np.max(np.abs(single.J - A)) > 1.0


def _spiky_run(cfg: UVSConfig, rate: float, seed: int = 2) -> tuple[UVSController, float, int]:
    """The 6 x 7 linear plant of the Broyden test, with a share ``rate`` of its frames'
    errors replaced by random values. -> (controller, true |E| at the end, frames)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(0.0, 0.5, (6, 7))
    q_star = rng.uniform(-0.3, 0.3, 7)
    q = q_star + rng.uniform(-0.3, 0.3, 7)
    ctrl = UVSController(7, cfg)
    spikes = np.random.default_rng(seed + 100)
    for k in range(600):
        e = A @ (q - q_star)
        if spikes.random() < rate:
            e = spikes.uniform(-0.5, 0.5, 6)
        qdot = ctrl.step(e, q, k * 0.1)
        if ctrl.phase == "CONVERGED":
            break
        q = q + qdot * 0.1
    return ctrl, float(np.linalg.norm(A @ (q - q_star))), k


def test_servo_converges_through_frames_whose_error_jumped():
    ctrl, true_norm, frames = _spiky_run(UVSConfig(probe_frames=3), rate=0.1)
    assert ctrl.phase == "CONVERGED", ctrl.detail
    assert true_norm < 2 * UVSConfig().tolerance
    assert ctrl.stats["gated"] > 0 and frames < 400
    # without the gate and the probe median, the same jumps keep it from converging
    plain, plain_norm, _ = _spiky_run(UVSConfig(gate_frames=0, probe_frames=1), rate=0.1)
    assert plain.phase != "CONVERGED" and plain_norm > 10 * true_norm


def test_a_lasting_change_of_the_error_is_followed_after_gate_frames():
    A = np.eye(2)
    goal = np.array([0.1, -0.1])
    cfg = UVSConfig(gate_frames=3)
    ctrl = UVSController(2, cfg)
    q, _ = run(ctrl, lambda q: A @ (q - goal), np.zeros(2))
    assert ctrl.phase == "CONVERGED"
    goal = goal + np.array([0.2, 0.0])  # the target moved: a jump that stays
    gated0 = ctrl.stats["gated"]
    q, k = run(ctrl, lambda q: A @ (q - goal), q, stop_on=())
    assert ctrl.stats["gated"] - gated0 == cfg.gate_frames - 1  # held, then believed
    np.testing.assert_allclose(q, goal, atol=2 * cfg.tolerance)


def _jittery_gated_share(gate_k: float) -> float:
    """The share of servo frames gated on a linear plant whose every frame jitters by
    N(0, 0.04) per component (above gate_abs) once the arm has started to move: a selection
    that is right, but on another corner of the face each frame (still images at rest give
    the same selection, so exploration measures no noise)."""
    rng = np.random.default_rng(7)
    A = rng.normal(0.0, 0.5, (4, 7))
    ctrl = UVSController(7, UVSConfig(gate_k=gate_k))
    q = rng.uniform(-0.3, 0.3, 7)
    servo = 0
    for k in range(300):
        jitter = rng.normal(0.0, 0.04, 4) if k >= UVSConfig().noise_frames else 0.0
        qdot = ctrl.step(A @ q + jitter, q, k * 0.1)
        servo += ctrl.phase in ("SERVO", "CONVERGED")
        q = q + qdot * 0.1
    return ctrl.stats["gated"] / max(servo, 1)


def test_jitter_in_every_frame_widens_the_gate_instead_of_being_gated():
    # (most of the frames gated are the first few after an exploration, before there are
    # innovations to measure the jitter by)
    assert _jittery_gated_share(UVSConfig().gate_k) < 0.2
    assert _jittery_gated_share(0.0) > 0.35  # a fixed bound would hold most frames back


def test_the_config_refuses_settings_that_cannot_work_naming_the_field():
    for bad, name in ((dict(broyden_alpha=0.0), "broyden_alpha"), (dict(probe_frames=0), "probe_frames"),
                      (dict(gate_frames=-1), "gate_frames"), (dict(gate_rel=-0.5), "gate_rel"),
                      (dict(budget=-1.0), "budget"), (dict(best_window=0), "best_window"),
                      (dict(rls_forget=1.5), "rls_forget"), (dict(rls_prior=0.0), "rls_prior"),
                      (dict(probe_order="random"), "probe_order")):
        with pytest.raises(ValueError, match=name):
            UVSConfig(**bad)
    assert UVSConfig(gate_frames=0, probe_frames=1).gate_frames == 0  # the gate off is fine



def _astray_run(cfg: UVSConfig) -> tuple[UVSController, np.ndarray, np.ndarray]:
    """Servo until |E| < 0.1, then a selection gone wrong: from there the error follows another
    map (rotated by 150 degrees, three times as steep, jittering), so the arm is led astray
    until the controller re-probes. Returns (controller, where |E| was least when it re-probed, the joints
    at the exploration's first still frame: where its probes are centred)."""
    A = np.diag([1.0, 0.5])
    goal = np.array([0.3, -0.2])
    th = math.radians(150.0)
    wrong_map = 3.0 * A @ np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    ctrl = UVSController(2, cfg)
    q = np.zeros(2)
    astray_from: tuple[np.ndarray, np.ndarray] | None = None
    q_least = None
    for k in range(600):
        true = A @ (q - goal)
        if astray_from is None and q_least is None and ctrl.phase == "SERVO" \
                and float(np.linalg.norm(true)) < 0.1:
            astray_from = (q.copy(), true.copy())
        # (the wrong pick jitters too: a sawtooth of 0.12, so that it stalls)
        e = true if astray_from is None else \
            astray_from[1] + wrong_map @ (q - astray_from[0]) + 0.02 * (k % 7)
        qdot = ctrl.step(e, q, 0.1 * k)
        if astray_from is not None and ctrl.phase == "EXPLORE":
            astray_from = None  # the selection recovers
            q_least = ctrl.least[1]
        elif q_least is not None and not np.any(qdot):
            return ctrl, q_least, q.copy()
        q = q + 0.1 * qdot
    raise AssertionError("no re-probe")


def test_a_reprobe_where_the_error_grew_starts_back_where_it_was_least():
    # (the sawtooth's drops are held and then believed; without their secants J learns the
    # wrong map too slowly to lead the arm astray, so they stay in here)
    # (and its wrong pick's sawtooth runs on while the arm stands: probes of 3 frames)
    ctrl, q_least, q_probed = _astray_run(UVSConfig(secant_skips_jumps=False,
                                                    probe_frames=NOISY_AT_REST))
    assert ctrl.stats["backtracks"] == 1 and "back to where" in ctrl.detail
    assert np.max(np.abs(q_probed - q_least)) <= UVSConfig().probe_reach * UVSConfig().probe_delta
    off, q_least_off, q_probed_off = _astray_run(UVSConfig(backtrack=0.0, secant_skips_jumps=False,
                                                           probe_frames=NOISY_AT_REST))
    assert off.stats["backtracks"] == 0
    assert np.max(np.abs(q_probed_off - q_least_off)) > 0.1  # probed from where it went astray


def _switched_run(cfg: UVSConfig, frames: int = 400) -> tuple[UVSController, np.ndarray | None,
                                                            np.ndarray]:
    """Servo until |E| < 0.1, then a selection gone wrong for good: features of the background,
    whose error the arm does not move (0.3 in each component, jittering), so it stalls.
    Returns (controller, where |E| was least when the selection changed, the joints at the
    end)."""
    A = np.diag([1.0, 0.5])
    goal = np.array([0.3, -0.2])
    ctrl = UVSController(2, cfg)
    q = np.zeros(2)
    q_least = None
    for k in range(frames):
        true = A @ (q - goal)
        if q_least is None and ctrl.phase == "SERVO" and float(np.linalg.norm(true)) < 0.1:
            q_least = ctrl.least[1]
        e = true if q_least is None else np.full(2, 0.3) + 0.02 * (k % 7)
        q = q + 0.1 * ctrl.step(e, q, 0.1 * k)
    return ctrl, q_least, q


def test_a_backtrack_that_finds_the_error_changed_where_it_was_least_settles_there():
    reach = UVSConfig().probe_reach * UVSConfig().probe_delta
    ctrl, q_least, q_end = _switched_run(UVSConfig(settle_share=0.5))
    assert q_least is not None
    assert ctrl.phase == "SETTLED" and "selection changed" in ctrl.detail
    assert ctrl.stats["backtracks"] == 1 and ctrl.stats["explorations"] == 2
    # it went back to where the error was least, stays there and commands nothing more
    assert np.max(np.abs(q_end - ctrl.least[1])) <= reach
    assert float(np.linalg.norm(np.diag([1.0, 0.5]) @ (q_end - [0.3, -0.2]))) < 0.1
    assert not np.any(ctrl.step(np.ones(2), q_end, 100.0)) and ctrl.phase == "SETTLED"
    ctrl.reset()  # a new episode explores again
    ctrl.step(np.ones(2), q_end, 0.0)
    assert ctrl.phase == "EXPLORE"
    # off (the default), it explores the new selection there (which no joint moves: FAULT)
    off, _, _ = _switched_run(UVSConfig())
    assert off.phase == "FAULT" and off.stats["backtracks"] == 1
    # and so it does where too little progress was made under the old selection
    far, _, _ = _switched_run(UVSConfig(settle_share=0.01))
    assert far.phase == "FAULT" and far.stats["backtracks"] == 1


def test_a_jittery_error_that_falls_is_not_taken_for_a_stall():
    """A learned error jitters by about half its size from frame to frame. One frame at each
    end of the stall window would often call a falling error stalled; the window's quarter
    medians do not, and they still see a real stall."""
    rng = np.random.default_rng(5)
    ctrl = UVSController(2, UVSConfig())
    falling = 0.5 * np.exp(-np.arange(200) / 50.0) * rng.uniform(0.5, 1.5, 200)  # -55% in 40
    ctrl._recent.extend(falling[:39])
    calls = 0
    for x in falling[39:]:
        ctrl._recent.append(float(x))
        calls += ctrl._stalled()
    assert calls == 0
    endpoints = sum(b > 0.9 * a for a, b in zip(falling[:-39], falling[39:], strict=True))
    assert endpoints >= 5  # what the ends of the window alone would have said (8)
    ctrl._recent.clear()
    ctrl._recent.extend((0.3 * rng.uniform(0.5, 1.5, 40)).tolist())  # flat: a stall
    assert ctrl._stalled()


def _jump_while_moving(cfg: UVSConfig) -> tuple[UVSController, float, float, int]:
    """A linear plant whose third component jumps by 0.3 for good while the arm is moving (the
    selection moved to another feature). -> (controller, |J - A| just before, 8 frames after,
    the frame it converged at)."""
    rng = np.random.default_rng(1)
    A = rng.normal(0.0, 0.5, (3, 7))
    q = rng.uniform(-0.3, 0.3, 7)
    ctrl = UVSController(7, cfg)
    off = np.zeros(3)
    before = after = math.nan
    k0 = -1
    for k in range(400):
        if k0 < 0 and ctrl.phase == "SERVO" and ctrl.stats["broyden_updates"] >= 2:
            off, before, k0 = np.array([0.0, 0.0, 0.3]), float(np.linalg.norm(ctrl.J - A)), k
        qdot = ctrl.step(A @ q + off, q, 0.1 * k)
        q = q + 0.1 * qdot
        if k0 >= 0 and k == k0 + 8:
            after = float(np.linalg.norm(ctrl.J - A))
        if ctrl.phase == "CONVERGED":
            return ctrl, before, after, k
    raise AssertionError(f"no convergence: {ctrl.detail}")


def test_a_believed_jump_makes_no_secant():
    # the jump is believed after gate_frames (the error is followed), but the secant across it,
    # |jump| / |dq|, is a new selection, not the slope: J stays what it was
    ctrl, before, after, frames = _jump_while_moving(UVSConfig(secant_skips_jumps=True))
    assert before < 1e-6 and after < 1e-6
    plain, before, after, plain_frames = _jump_while_moving(UVSConfig(secant_skips_jumps=False))
    assert before < 1e-6 and after > 1.0  # the jump's secant wrecked J (Broyden mends it
    assert frames <= plain_frames  # in time: here 108 against 114 frames to converge)


def test_trust_gains_follow_the_rms_of_the_innovations():
    r = np.zeros((20, 3))
    r[:, 1] = 0.1  # as large as ref: half the gain
    r[::5, 2] = 0.5  # a selection that holds four frames and jumps on the fifth
    g = trust_gains(r, ref=0.1)
    np.testing.assert_allclose(g[:2], [1.0, 0.5])
    assert g[2] < 0.25  # its median innovation is 0, its RMS is not
    np.testing.assert_array_equal(trust_gains(r, ref=0.0), np.ones(3))
    np.testing.assert_array_equal(trust_gains(r[:4], ref=0.1), np.ones(3))  # too few frames


def test_trust_drives_a_jumping_component_gently():
    rng = np.random.default_rng(2)
    A = rng.normal(0.0, 0.5, (3, 7))
    q = rng.uniform(-0.3, 0.3, 7)
    ctrl = UVSController(7, UVSConfig(trust_ref=0.1))
    gains = []
    for k in range(200):
        e = A @ q
        if k > 3 and (k // 3) % 2:
            e[2] += 0.4  # the third component's selection jumps every three frames
        qdot = ctrl.step(e, q, 0.1 * k)
        if ctrl.phase == "SERVO":
            gains.append(ctrl.gains.copy())
        q = q + 0.1 * qdot
    g = np.median(np.stack(gains[10:]), axis=0)
    assert g[0] > 0.9 and g[1] > 0.9 and g[2] < 0.3, g


def test_shrink_moves_each_component_towards_zero_by_its_band_and_never_past_it():
    got = shrink(np.array([0.3, -0.05, -0.3, 0.0]), np.array([0.1, 0.1, 0.5, 0.0]))
    np.testing.assert_allclose(got, [0.2, 0.0, 0.0, 0.0])


def _noisy_goal_run(deadband_k: float, seed: int) -> tuple[int | None, int, float]:
    """A linear plant whose error, once the arm moves, has N(0, 0.003) on three components and
    0.1 + N(0, 0.08) on the fourth: a learned line-to-line error near the goal, biased and
    jumping by as much as its size from frame to frame. -> (the first CONVERGED frame or None,
    explorations, the three quiet components' true |A q| at the end)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(0.0, 0.5, (4, 7))
    ctrl = UVSController(7, UVSConfig(deadband_k=deadband_k))
    q = rng.uniform(-0.3, 0.3, 7)
    first = None
    for k in range(400):
        qdot = ctrl.step(A @ q + _goal_noise(rng, k >= UVSConfig().noise_frames), q, k * 0.1)
        if first is None and ctrl.phase == "CONVERGED":
            first = k
        q = q + qdot * 0.1
    return first, ctrl.stats["explorations"], float(np.linalg.norm((A @ q)[:3]))


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_the_deadband_converges_where_noise_keeps_the_plain_controller_probing(seed):
    plain_first, plain_explorations, _ = _noisy_goal_run(0.0, seed)
    first, explorations, quiet = _noisy_goal_run(2.0, seed)
    assert plain_first is None and plain_explorations >= 3  # re-probing at the floor, for ever
    assert first is not None and explorations < plain_explorations
    assert quiet < 0.02  # and what can be servoed was: ten times its noise before the start


def _max_swing(ctrl: UVSController, A: np.ndarray, q: np.ndarray) -> tuple[float, np.ndarray]:
    """Run one exploration from ``q``: (the largest joint excursion from ``q``, the end q)."""
    q0 = q.copy()
    swing = 0.0
    for k in range(200):
        qdot = ctrl.step(A @ q + np.array([0.3, 0.0, 0.0]), q, 0.1 * k)
        if ctrl.phase != "EXPLORE":
            return swing, q
        q = q + qdot * 0.1
        swing = max(swing, float(np.max(np.abs(q - q0))))
    return swing, q


def test_a_reprobe_swings_the_joints_by_reprobe_delta_the_first_exploration_by_probe_delta():
    A = np.random.default_rng(4).normal(0.0, 0.5, (3, 4))
    ctrl = UVSController(4, UVSConfig(probe_delta=0.1, reprobe_delta=0.02, backtrack=0.0))
    first, q = _max_swing(ctrl, A, np.zeros(4))
    assert ctrl.phase == "SERVO"
    ctrl._start_explore((A @ q, q), "re-probe: the test's")
    second, _ = _max_swing(ctrl, A, q)
    # a probe counts as reached within probe_reach (a quarter) of its d
    assert 0.075 <= first <= 0.105 and 0.015 <= second <= 0.021, (first, second)


def _goal_noise(rng: np.random.Generator, moving: bool) -> np.ndarray:
    """The error noise of :func:`_noisy_goal_run`'s plant (4,): none while still images at rest
    give the same selection, then N(0, 0.003) on three components and 0.1 + N(0, 0.08) on the
    fourth."""
    noise = np.zeros(4)
    if moving:
        noise[:3] = rng.normal(0.0, 0.003, 3)
        noise[3] = 0.1 + rng.normal(0.0, 0.08)
    return noise


def _reprobes_near_the_goal(quiet_share: float, seed: int) -> tuple[int, int]:
    """The biased, jumping plant of :func:`_noisy_goal_run`, started at |E| = 1. -> (the
    re-probes that started while |E| (the median of the last stall_frames / 4 frames) was
    under 0.3 of where it began, all re-probes)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(0.0, 0.5, (4, 7))
    cfg = UVSConfig(quiet_share=quiet_share, probe_frames=NOISY_AT_REST)
    ctrl = UVSController(7, cfg)
    q = rng.uniform(-1.0, 1.0, 7)
    q /= np.linalg.norm(A @ q)
    norms: list[float] = []
    near = 0
    for k in range(400):
        e = A @ q + _goal_noise(rng, k >= cfg.noise_frames)
        before = ctrl.phase
        qdot = ctrl.step(e, q, k * 0.1)
        if before == "SERVO" and ctrl.phase == "EXPLORE":
            near += float(np.median(norms[-cfg.stall_frames // 4:])) < 0.3 * ctrl._first_norm
        if ctrl.phase == "SERVO":
            norms.append(float(np.linalg.norm(e)))
        q = q + qdot * 0.1
    return near, ctrl.stats["explorations"] - 1


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_no_reprobe_once_the_error_is_down_to_a_share_of_where_it_began(seed):
    plain_near, plain_all = _reprobes_near_the_goal(0.0, seed)
    near, every = _reprobes_near_the_goal(0.3, seed)
    assert plain_near >= 1  # the plain controller re-probes at the noise floor
    assert near == 0 and every < plain_all


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_a_stall_in_the_quiet_zone_settles_with_quiet_stop(seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(0.0, 0.5, (4, 7))
    ctrl = UVSController(7, UVSConfig(quiet_share=0.3, quiet_stop=True,
                                      probe_frames=NOISY_AT_REST))
    q = rng.uniform(-1.0, 1.0, 7)
    q /= np.linalg.norm(A @ q)
    for k in range(400):
        noise = _goal_noise(rng, k >= ctrl.cfg.noise_frames)  # the plant of _noisy_goal_run
        q = q + ctrl.step(A @ q + noise, q, k * 0.1) * 0.1
        if ctrl.phase in ("CONVERGED", "SETTLED"):
            break
    # short of the tolerance: SETTLED, not CONVERGED
    assert ctrl.phase == "SETTLED" and ctrl.detail.startswith("settled"), ctrl.detail
    assert ctrl.stats["explorations"] == 1  # no re-probe on the way down
    assert float(np.linalg.norm((A @ q)[:3])) < 0.1  # a tenth of where it began
    held = q.copy()
    for k in range(400, 420):  # and it stays settled: no command until the next episode
        assert not np.any(ctrl.step(A @ q + np.array([0.0, 0.0, 0.0, 0.3]), q, k * 0.1))
    np.testing.assert_array_equal(q, held)


def test_an_error_still_falling_in_the_quiet_zone_is_not_settled():
    A = np.random.default_rng(5).normal(0.0, 0.5, (4, 7))
    ctrl = UVSController(7, UVSConfig(quiet_share=0.3, quiet_stop=True))
    q = np.random.default_rng(6).uniform(-1.0, 1.0, 7)
    for k in range(300):
        q = q + ctrl.step(A @ q, q, k * 0.1) * 0.1
        if ctrl.phase in ("CONVERGED", "SETTLED"):
            break
    # a clean plant converges by the tolerance, not by settling above it
    assert ctrl.phase == "CONVERGED" and ctrl.detail.startswith("|E| <"), ctrl.detail
    assert float(np.linalg.norm(A @ q)) < UVSConfig().tolerance


def _budget_run(budget: float, seed: int) -> tuple[UVSController, list[float], np.ndarray]:
    """:func:`_noisy_goal_run`'s biased, jumping plant from |E| = 1 for 40 s. -> (controller,
    the three quiet components' true |A q| after each frame, the last q)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(0.0, 0.5, (4, 7))
    ctrl = UVSController(7, UVSConfig(budget=budget, probe_frames=NOISY_AT_REST))
    q = rng.uniform(-1.0, 1.0, 7)
    q /= np.linalg.norm(A @ q)
    truths = []
    for k in range(400):
        q = q + ctrl.step(A @ q + _goal_noise(rng, k >= ctrl.cfg.noise_frames), q, k * 0.1) * 0.1
        truths.append(float(np.linalg.norm((A @ q)[:3])))
    return ctrl, truths, q


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_a_spent_budget_goes_back_to_where_the_smoothed_error_was_least_and_stays(seed):
    plain, plain_truths, _ = _budget_run(0.0, seed)
    ctrl, truths, q = _budget_run(30.0, seed)
    assert plain.phase != "CONVERGED"  # the plain controller is still probing at 40 s
    assert ctrl.phase == "SETTLED" and ctrl.detail.startswith("settled: budget"), ctrl.detail
    _, q_best = ctrl.best_median
    assert q_best is not None
    assert float(np.max(np.abs(q - q_best))) <= ctrl.cfg.finish_reach
    assert max(truths[-80:]) == min(truths[-80:])  # still from 32 s on
    # where the smoothed error was least, the face is on the goal; the plain arm swings off it
    assert truths[-1] < 0.05 and truths[-1] < 0.5 * max(plain_truths[-100:])


def test_a_budget_spent_within_the_tolerance_settles_where_it_is():
    A = np.random.default_rng(5).normal(0.0, 0.5, (4, 7))
    ctrl = UVSController(7, UVSConfig(budget=20.0))
    q = np.random.default_rng(6).uniform(-1.0, 1.0, 7)
    converged_at = None
    for k in range(300):
        q = q + ctrl.step(A @ q, q, k * 0.1) * 0.1
        if converged_at is None and ctrl.phase == "CONVERGED":
            converged_at = q.copy()
    assert converged_at is not None
    assert ctrl.detail.startswith("settled: budget") and ctrl.detail.endswith("converged")
    assert ctrl.phase == "CONVERGED"  # within the tolerance it is not merely settled
    assert float(np.linalg.norm(A @ q)) < UVSConfig().tolerance


def test_with_a_budget_running_out_of_explorations_ends_at_the_best_iterate_not_a_fault():
    rng = np.random.default_rng(11)
    A = rng.normal(0.0, 0.5, (4, 7))
    ctrl = UVSController(7, UVSConfig(budget=1000.0, max_explorations=1))
    q = rng.uniform(-1.0, 1.0, 7)
    q /= np.linalg.norm(A @ q)
    for k in range(400):
        q = q + ctrl.step(A @ q + _goal_noise(rng, k >= ctrl.cfg.noise_frames), q, k * 0.1) * 0.1
        if ctrl.phase in ("CONVERGED", "SETTLED", "FAULT"):
            break
    assert ctrl.phase == "SETTLED" and "gave up after 1 explorations" in ctrl.detail, ctrl.detail
    q_best = ctrl.best_median[1]
    assert q_best is not None and float(np.max(np.abs(q - q_best))) <= ctrl.cfg.finish_reach


def test_the_budget_counts_from_the_earliest_stamp_when_the_first_reads_as_none():
    """A plant whose clock starts at 0: the service stands the arrival time in for the first
    frame's stamp (0 reads as none), on another clock, far ahead of the frames after it."""
    A = np.random.default_rng(5).normal(0.0, 0.5, (4, 7))
    ctrl = UVSController(7, UVSConfig(budget=2.0))
    q = np.random.default_rng(6).uniform(-1.0, 1.0, 7)
    for k in range(100):
        t = 1.7e9 if k == 0 else 0.05 * k
        q = q + ctrl.step(A @ q, q, t) * 0.05
        if ctrl.phase == "SETTLED":
            break
    assert ctrl.phase == "SETTLED" and ctrl.detail.startswith("settled: budget of 2 s"), ctrl.detail
    assert k == 41  # 2 s after the second frame (0.05 s)


def _dip_run(weights: np.ndarray | None, seed: int) -> tuple[UVSController, float]:
    """A clean plant of three components and a fourth, a learned line's sine, stuck at 1 but
    at 0 for twelve servo frames early on (a selection that fitted by chance, the arm still
    far off). 30 s of budget. -> (controller, the three components' true |A q| at the end)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(0.0, 0.5, (3, 7))
    ctrl = UVSController(7, UVSConfig(budget=30.0))
    q = rng.uniform(-1.0, 1.0, 7)
    q /= np.linalg.norm(A @ q)
    servo = 0
    for k in range(400):
        e = np.concatenate([A @ q, [0.0 if 5 <= servo < 17 else 1.0]])
        q = q + ctrl.step(e, q, k * 0.1, weights) * 0.1
        servo += ctrl.phase == "SERVO"
    return ctrl, float(np.linalg.norm(A @ q))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_merit_weights_send_the_return_to_where_the_weighted_components_were_least(seed):
    plain, plain_truth = _dip_run(None, seed)
    ctrl, truth = _dip_run(np.array([1.0, 1.0, 1.0, 0.0]), seed)
    # by |E| the dip wins, a quarter of the way from the start; by the first three, the goal
    # (the budget's return, or the same return once the stuck component's stalls have used
    # up the explorations)
    assert plain.detail.startswith("settled") and "median |E| was least" in plain.detail
    assert plain_truth > 0.2
    assert ctrl.phase == "SETTLED" and "median |w * E| was least" in ctrl.detail, ctrl.detail
    assert truth < 0.02
    assert ctrl.best_median[0] < 0.01  # the merit itself: the fourth component left out


def test_merit_weights_are_checked_and_all_zero_counts_as_none():
    ctrl = UVSController(2, UVSConfig())
    with pytest.raises(ValueError, match="merit_weights must be 3 values >= 0"):
        ctrl.step(np.zeros(3), np.zeros(2), 0.0, np.ones(2))
    with pytest.raises(ValueError, match="merit_weights"):
        ctrl.step(np.zeros(3), np.zeros(2), 0.0, np.array([1.0, -1.0, 1.0]))
    zero, zero_truth = _dip_run(np.zeros(4), 1)
    plain, plain_truth = _dip_run(None, 1)
    assert zero_truth == plain_truth and zero.best_median[0] == plain.best_median[0]
    assert "median |E| was least" in zero.detail


def _drifting_line_reprobes(progress_merit: bool, seed: int) -> list[str]:
    """Three clean components and a fourth, a learned line's sine, that drifts off by 0.05 a
    servo frame and snaps back every 12, whatever the arm does; the merit leaves it out.
    -> why each exploration after the first began."""
    rng = np.random.default_rng(seed)
    A = rng.normal(0.0, 0.5, (3, 7))
    ctrl = UVSController(7, UVSConfig(progress_merit=progress_merit))
    q = rng.uniform(-1.0, 1.0, 7)
    q /= np.linalg.norm(A @ q)
    whys, servo = [], 0
    for k in range(300):
        before = ctrl.phase
        e = np.concatenate([A @ q + rng.normal(0.0, 0.001, 3), [0.05 * (servo % 12)]])
        q = q + ctrl.step(e, q, k * 0.1, np.array([1.0, 1.0, 1.0, 0.0])) * 0.1
        servo += ctrl.phase == "SERVO"
        if ctrl.phase == "EXPLORE" and before not in ("IDLE", "EXPLORE"):
            whys.append(ctrl.detail)
    return whys


@pytest.mark.parametrize("seed", [1, 3, 5])
def test_with_progress_merit_a_drifting_left_out_component_makes_no_growth_reprobe(seed):
    plain = _drifting_line_reprobes(False, seed)
    assert sum("error grew" in w for w in plain) >= 2, plain
    weighted = _drifting_line_reprobes(True, seed)
    assert not any("error grew" in w for w in weighted), weighted
