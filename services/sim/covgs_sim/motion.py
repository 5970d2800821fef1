"""Trajectories: the 'human' hammer motions of demonstrations and the robot's random motions.

Human motion model: a minimum-jerk reach (quintic segments with zero velocity and acceleration
at the ends) from a random start through a via-point above the nail to the goal, with a
randomly warped time course (speed varies along the path), physiological tremor (a few
sinusoids at 6-11 Hz, about a millimetre) that fades out, and a still hold at the goal.
"""

from __future__ import annotations

import math

import numpy as np

from covgs_sim.scene import Scene, rot_axis, rotvec_of


def quintic(p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray, T: float,
            t: np.ndarray) -> np.ndarray:
    """Quintic Hermite from (p0, v0, a=0) to (p1, v1, a=0) over T. Shapes: p (d,), t (n,) -> (n, d).

    With v0 = v1 = 0 this is the minimum-jerk profile.
    """
    s = np.clip(t / T, 0.0, 1.0)[:, None]
    h00 = 1 - 10 * s**3 + 15 * s**4 - 6 * s**5
    h10 = s - 6 * s**3 + 8 * s**4 - 3 * s**5
    h01 = 10 * s**3 - 15 * s**4 + 6 * s**5
    h11 = -4 * s**3 + 7 * s**4 - 3 * s**5
    return np.asarray(h00 * p0 + h10 * T * v0 + h01 * p1 + h11 * T * v1)


def min_jerk_scalar(t: np.ndarray, T: float) -> np.ndarray:
    s = np.clip(t / T, 0.0, 1.0)
    return np.asarray(10 * s**3 - 15 * s**4 + 6 * s**5)


def _slerp(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    w = rotvec_of(R1 @ R0.T)
    n = np.linalg.norm(w)
    if n < 1e-12:
        return R0.copy()
    return np.asarray(rot_axis(w / n, n * s) @ R0)


def _random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    return rot_axis(axis / np.linalg.norm(axis), math.radians(rng.uniform(0.3, 1.0) * max_deg))


def _visible(scene: Scene, T_world_tool: np.ndarray, margin: float = 25.0) -> bool:
    """Every hammer keypoint in front of every camera and inside the image by ``margin`` px."""
    from covgs_sim.cameras import project

    pts = []
    for kp in scene.hammer_spec.keypoints.values():
        pts += [T_world_tool[:3, :3] @ q + T_world_tool[:3, 3] for q in kp.points().values()]
    P = np.stack(pts)
    for c in scene.rig.cameras:
        uvz = project(np.asarray(c.K), np.asarray(c.T_world_cam), P)
        if np.any(uvz[:, 2] <= 0.1) or np.any(uvz[:, 0] < margin) or np.any(uvz[:, 1] < margin):
            return False
        if np.any(uvz[:, 0] > c.width - margin) or np.any(uvz[:, 1] > c.height - margin):
            return False
    return True


def human_demo(scene: Scene, rng: np.random.Generator, n_frames: int, fps: float,
               hold_frames: int | None = None) -> list[np.ndarray]:
    """T_world_tool (4x4) of each frame of a human demonstration; the last frames are the goal."""
    hold = int(hold_frames if hold_frames is not None else rng.integers(8, 16))
    move = n_frames - hold
    if move < 10:
        raise ValueError("too few frames for a motion")
    T_goal = scene.goal_pose(math.radians(rng.uniform(-50, 50)))
    pg, Rg = T_goal[:3, 3], T_goal[:3, :3]
    for _ in range(50):
        p0 = pg + np.array([rng.uniform(-0.2, 0.12), rng.uniform(-0.22, 0.22), rng.uniform(0.14, 0.28)])
        R0 = _random_rotation(rng, 55.0) @ Rg
        T0 = np.eye(4)
        T0[:3, :3], T0[:3, 3] = R0, p0
        if _visible(scene, T0):
            break
    pv = pg + np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(0.05, 0.11)])
    Rv = _random_rotation(rng, 10.0) @ _slerp(R0, Rg, 0.8)
    dur = move / fps
    frac = rng.uniform(0.5, 0.72)
    T1, T2 = dur * frac, dur * (1 - frac)
    vv = 0.5 * ((pv - p0) / T1 + (pg - pv) / T2) * rng.uniform(0.4, 0.8)
    vv[2] = min(vv[2], 0.0)  # never rise again after the via-point
    # warped time: speed varies smoothly, the end points stay put, time never runs backwards
    t = np.arange(move) / fps
    f = rng.uniform(0.3, 0.8) / dur
    amp = rng.uniform(0.2, 0.6) / (2 * math.pi * f)
    tw = t + amp * np.sin(2 * math.pi * f * t) * np.sin(math.pi * t / dur) ** 2
    tw = np.clip(tw, 0, dur)
    tw = np.maximum.accumulate(tw)
    pos = np.where((tw < T1)[:, None], quintic(p0, np.zeros(3), pv, vv, T1, tw),
                   quintic(pv, vv, pg, np.zeros(3), T2, tw - T1))
    s1, s2 = min_jerk_scalar(tw, T1), min_jerk_scalar(tw - T1, T2)
    # tremor: fades to nothing over the last fifth of the motion
    env = np.clip((dur - t) / (0.2 * dur), 0, 1)[:, None]
    trem = np.zeros((move, 3))
    rtrem = np.zeros((move, 3))
    for _ in range(3):
        fr = rng.uniform(6.0, 11.0)
        ph = rng.uniform(0, 2 * math.pi, 3)
        trem += rng.uniform(0.0003, 0.0008) * np.sin(2 * math.pi * fr * t[:, None] + ph)
        rtrem += math.radians(rng.uniform(0.1, 0.3)) * np.sin(2 * math.pi * fr * t[:, None] + ph[::-1])
    out = []
    for i in range(move):
        R = _slerp(R0, Rv, float(s1[i])) if tw[i] < T1 else _slerp(Rv, Rg, float(s2[i]))
        w = rtrem[i] * env[i]
        n = float(np.linalg.norm(w))
        if n > 0:
            R = rot_axis(w / n, n) @ R
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = pos[i] + trem[i] * env[i]
        out.append(T)
    out += [T_goal.copy() for _ in range(hold)]
    return out


def joint_path(q_from: np.ndarray, q_to: np.ndarray, vmax: np.ndarray, fps: float,
               min_time: float = 0.5) -> list[np.ndarray]:
    """Minimum-jerk joint motion that respects the speed limits (peak = 1.875 x mean speed)."""
    T = max(min_time, float(np.max(1.875 * np.abs(q_to - q_from) / vmax)))
    n = max(2, int(math.ceil(T * fps)))
    t = np.arange(1, n + 1) / fps
    s = min_jerk_scalar(t, n / fps)[:, None]
    return list(q_from + s * (q_to - q_from))


def _tool_clear(scene: Scene, q: np.ndarray) -> bool:
    """The hammer above the table (and the nail block) and in view at joint values q."""
    saved = scene.q()
    scene.set_q(q)
    T = scene.T_world_tool
    pts = [T[:3, :3] @ x + T[:3, 3] for kp in scene.hammer_spec.keypoints.values()
           for x in kp.points().values()]
    ok = min(pt[2] for pt in pts) > 0.09 and _visible(scene, T, margin=10.0)
    scene.set_q(saved)
    return ok


def robot_random_motion(scene: Scene, rng: np.random.Generator, n_frames: int, fps: float,
                        near_goal_share: float = 0.4) -> list[np.ndarray]:
    """Joint values of each frame: random waypoints, some near the goal posture."""
    q_goal = scene.goal_q()
    q = scene.q()
    frames: list[np.ndarray] = [q.copy()]
    while len(frames) < n_frames:
        for _ in range(30):
            if rng.random() < near_goal_share:
                target = q_goal + rng.normal(0, 0.06, 7)
            else:
                target = scene.home_q + rng.uniform(-0.45, 0.45, 7)
            target = np.clip(target, scene.lower + 0.05, scene.upper - 0.05)
            if _tool_clear(scene, target):
                break
        else:
            target = scene.home_q.copy()
        frames += joint_path(q, target, scene.max_velocity * 0.5, fps)
        hold = int(rng.integers(0, 6))
        frames += [target.copy()] * hold
        q = target
    return frames[:n_frames]


def robot_scripted_demo(scene: Scene, n_frames: int, fps: float, hold: int = 10) -> list[np.ndarray]:
    """Joint values of a scripted robot reach: to a pre-goal above the nail, then down."""
    q_goal = scene.goal_q()
    q0 = scene.q()
    move = max(2, n_frames - hold)
    first = move * 2 // 3
    T_pre = scene.T_world_tool
    saved = scene.q()
    scene.set_q(q_goal)
    T_pre = scene.T_world_tool
    scene.set_q(saved)
    T_pre[2, 3] += 0.08
    from covgs_sim.scene import inv_T

    q_pre, err = scene._ik(T_pre @ inv_T(scene._T_flange_tool), [q_goal])
    if err > 1e-3:
        q_pre = 0.5 * (q0 + q_goal)
    t1 = np.arange(1, first + 1) / fps
    t2 = np.arange(1, move - first + 1) / fps
    a = q0 + min_jerk_scalar(t1, first / fps)[:, None] * (q_pre - q0)
    b = q_pre + min_jerk_scalar(t2, (move - first) / fps)[:, None] * (q_goal - q_pre)
    out = [q0.copy()] + list(a) + list(b)
    out += [q_goal.copy()] * (n_frames - len(out))
    return out[:n_frames]
