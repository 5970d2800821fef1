"""The in-process scene: projections land on the rendered pixels, commands are clamped, and
the same seed gives the same frames."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pybullet as p
import pytest
from covgs_sim.cameras import load_cameras, look_at, project
from covgs_sim.scene import PARK_Q, SKIN_TONES, Grasp, Scene, demonstrator_look


@pytest.fixture(scope="module")
def scene() -> Iterator[Scene]:
    s = Scene(hammer="A", seed=3)
    yield s
    s.close()


def _hammer_pixels(scene: Scene, masks: dict[str, np.ndarray], link: str | None = None) -> dict[str, np.ndarray]:
    body = scene.body_ids()["hammer"]
    out = {}
    for cam, m in masks.items():
        obj = m & ((1 << 24) - 1)
        sel = obj == body
        if link is not None:
            sel &= ((m >> 24) - 1) == scene.link_index(body, link)
        out[cam] = sel
    return out


@pytest.mark.parametrize("pose", ["goal", "home", "human"])
def test_keypoint_projection_lands_on_rendered_hammer(scene: Scene, pose: str) -> None:
    scene.set_mode("robot")
    scene.reset(3)
    if pose == "goal":
        scene.set_q(scene.goal_q())
    elif pose == "human":
        scene.set_mode("human")
        T = scene.goal_pose(0.4)
        T[:3, 3] += [0.0, 0.05, 0.15]
        scene.set_tool_pose(T)
    truth = scene.truth()
    masks = scene.render_masks()
    head = _hammer_pixels(scene, masks, "head")
    # the middle of the head axis is inside the head: its pixel must be head (nothing in front)
    mid = 0.5 * (truth.points_world["hammer.head_axis.from"] + truth.points_world["hammer.head_axis.to"])
    for cam in scene.rig.cameras:
        u, v, z = project(np.asarray(cam.K), np.asarray(cam.T_world_cam), mid)
        assert z > 0
        assert head[cam.name][int(v), int(u)], f"{pose}: head-axis midpoint off the head in {cam.name}"
        # the face centre lies on the head's surface: head pixels within its radius
        u, v, z = truth.points_px[cam.name]["hammer.face_center"]
        r_px = truth.radii["hammer.face_center"] * cam.K[0, 0] / z
        ys, xs = np.nonzero(head[cam.name])
        assert np.min(np.hypot(xs + 0.5 - u, ys + 0.5 - v)) < r_px
    scene.set_mode("robot")


def test_human_mode_shows_the_parked_arm_as_still_background(scene: Scene) -> None:
    """Demonstrations see the robot standing in its cell (as on the robot's own videos), still
    while the hand moves the hammer, and with no hammer in its gripper."""
    scene.reset(3)
    scene.set_mode("human")
    np.testing.assert_allclose(scene.q(), np.clip(PARK_Q, scene.lower, scene.upper))
    robot = scene.body_ids()["robot"]
    shots = []
    for dz in (0.10, 0.20):
        T = scene.goal_pose(0.3)
        T[:3, 3] += [0.0, 0.0, dz]
        scene.set_tool_pose(T)
        shots.append(scene.render_masks())
    ids = scene.body_ids()
    held = [ids[r] for r in ids if r == "hammer" or r.startswith("hand.")]
    for cam in shots[0]:
        obj0, obj1 = ((m[cam] & ((1 << 24) - 1)) for m in shots)
        arm0, arm1 = obj0 == robot, obj1 == robot
        assert arm0.sum() > 2000, f"the arm's base should be in view of {cam}"
        free = ~(np.isin(obj0, held) | np.isin(obj1, held))  # where the held hammer occludes nothing
        np.testing.assert_array_equal(arm0[free], arm1[free])
    T_world_flange = scene._fk_flange(scene.q())
    assert np.linalg.norm(T_world_flange[:3, 3] - scene.T_world_tool[:3, 3]) > 0.3
    scene.set_mode("robot")


def test_projection_is_pixel_exact(scene: Scene) -> None:
    """A small sphere at a known world point: its mask centroid is its projection."""
    scene.reset(3)
    scene.set_mode("human")  # the arm parked, the hammer out of view: nothing in front of the sphere
    T_away = np.eye(4)
    T_away[:3, 3] = [0.0, 0.0, 5.0]
    scene.set_tool_pose(T_away)
    centre = np.array([0.62, 0.04, 0.25])
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.01, rgbaColor=[1, 0, 0, 1], physicsClientId=scene.client)
    body = p.createMultiBody(0, baseVisualShapeIndex=vis, basePosition=centre.tolist(),
                             physicsClientId=scene.client)
    try:
        masks = scene.render_masks()
        for cam in scene.rig.cameras:
            sel = (masks[cam.name] & ((1 << 24) - 1)) == body
            assert sel.sum() > 50
            ys, xs = np.nonzero(sel)
            u, v, z = project(np.asarray(cam.K), np.asarray(cam.T_world_cam), centre)
            # pixel (col, row) has its centre at (col + 0.5, row + 0.5)
            assert abs(xs.mean() + 0.5 - u) < 0.25 and abs(ys.mean() + 0.5 - v) < 0.25, cam.name
            depth = (np.asarray(cam.T_world_cam)[:3, :3].T @ (centre - np.asarray(cam.T_world_cam)[:3, 3]))[2]
            assert z == pytest.approx(depth)
    finally:
        p.removeBody(body, physicsClientId=scene.client)
        scene.set_mode("robot")


def test_truth_names_and_frames(scene: Scene) -> None:
    scene.reset(3)
    t = scene.truth()
    assert set(t.points_world) == {"hammer.face_center", "hammer.head_axis.from", "hammer.head_axis.to",
                                   "nail.top", "nail.axis.from", "nail.axis.to"}
    assert set(t.radii) == {"hammer.face_center", "hammer.head_axis", "nail.top", "nail.axis"}
    assert set(t.points_px) == {"left", "right"}
    assert t.hammer == "A"
    np.testing.assert_allclose(t.T_world_tool @ np.r_[scene.hammer_spec.keypoint("face_center").at, 1.0],
                               np.r_[t.points_world["hammer.face_center"], 1.0])


def test_velocity_clamp_and_joint_limits(scene: Scene) -> None:
    scene.reset(3)
    q0 = scene.q()
    cmd = np.array([50.0, -20.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    scene.step(cmd, 0.01)
    qd = (scene.q() - q0) / 0.01
    assert np.all(np.abs(qd) <= scene.max_velocity + 1e-9)
    assert np.max(np.abs(qd) / scene.max_velocity) == pytest.approx(1.0)
    # scaled, not clipped per joint: the direction in joint space is kept
    np.testing.assert_allclose(qd / np.linalg.norm(qd), cmd / np.linalg.norm(cmd), atol=1e-9)
    # position limits: a long push stops exactly at the limit
    scene.step(np.r_[0, 0, 0, scene.max_velocity[3], 0, 0, 0], 100.0)
    assert scene.q()[3] == pytest.approx(scene.upper[3])
    q1 = scene.q()
    scene.step(np.full(7, np.nan), 0.1)  # garbage is no motion
    np.testing.assert_array_equal(scene.q(), q1)


def test_random_grasp_within_range_and_seeded(scene: Scene) -> None:
    g = scene.hammer_spec.grasp
    assert g is not None
    length = float(np.linalg.norm(g.end - g.start))
    grasps = []
    for seed in range(6):
        scene.reset(seed)
        assert 0 <= scene.grasp.offset <= length and g.roll_deg[0] <= scene.grasp.roll_deg <= g.roll_deg[1]
        grasps.append(scene.grasp)
    assert len(set(grasps)) == 6
    scene.reset(2)
    assert scene.grasp == grasps[2]
    with pytest.raises(ValueError):
        scene.reset(0, grasp=Grasp(length + 0.05, 0.0))


def test_same_seed_same_frames_with_render_workers() -> None:
    """Two scenes, one rendering in worker processes: same seed and steps, identical pixels."""
    a = Scene(hammer="C", seed=11, render_size=(160, 120))
    b = Scene(hammer="C", seed=11, render_size=(160, 120), render_workers=2)
    try:
        rng = np.random.default_rng(0)
        for _ in range(4):
            qd = rng.normal(0, 0.4, 7)
            a.step(qd, 0.1)
            b.step(qd, 0.1)
            ia, ib = a.render(), b.render()
            for k in ia:
                np.testing.assert_array_equal(ia[k], ib[k])
            assert a.truth().encode() == b.truth().encode()
        c = Scene(hammer="C", seed=12, render_size=(160, 120))
        assert c.grasp != a.grasp
        c.close()
    finally:
        a.close()
        b.close()


def test_demonstrator_look_is_a_skin_tone_or_a_glove_and_any_sleeve() -> None:
    looks = [demonstrator_look(np.random.default_rng(i)) for i in range(300)]
    for look in looks:
        assert set(look) == {"hand.fist", "hand.thumb", "hand.forearm"}
        assert look["hand.fist"] == look["hand.thumb"]
        assert all(0.0 <= v <= 1.0 for c in look.values() for v in c)
        assert all(c[3] == 1.0 for c in look.values())

    def bare(rgb: np.ndarray) -> bool:  # a skin tone, brightened or darkened by at most 8%
        ratios = [rgb / np.asarray(t) for t in SKIN_TONES]
        return any(np.ptp(r) < 1e-9 and 0.92 <= r[0] <= 1.08 for r in ratios)

    n_bare = sum(bare(np.asarray(lk["hand.fist"][:3])) for lk in looks)
    assert 0.5 < n_bare / len(looks) < 0.8, n_bare  # GLOVE_SHARE of them wear gloves
    sleeves = np.asarray([lk["hand.forearm"][:3] for lk in looks])
    assert sleeves.std(0).min() > 0.15  # every channel varies


def test_each_reset_dresses_the_demonstrator_and_the_workers_draw_it() -> None:
    """The look follows the reset's seed, leaves the seed's grasp and props alone, and the
    render workers draw the same pixels as the scene itself."""
    a = Scene(hammer="B", seed=5, render_size=(160, 120), vary_demonstrator=True)
    b = Scene(hammer="B", seed=5, render_size=(160, 120), render_workers=1, vary_demonstrator=True)
    plain = Scene(hammer="B", seed=5, render_size=(160, 120))
    try:
        assert plain.colours() == {}
        fists = []
        for seed in (5, 6, 5):
            for s in (a, b, plain):
                s.reset(seed)
                s.set_mode("human")
                T = s.goal_pose(0.2)
                T[:3, 3] += [0.0, 0.0, 0.12]
                s.set_tool_pose(T)
            assert a.grasp == plain.grasp
            assert a.snapshot()["poses"] == plain.snapshot()["poses"]
            ia, ib, ip = a.render(), b.render(), plain.render()
            for k in ia:
                np.testing.assert_array_equal(ia[k], ib[k])
            fist = a.body_ids()["hand.fist"]
            seen = [k for k, m in a.render_masks().items() if ((m & ((1 << 24) - 1)) == fist).sum() > 20]
            assert seen, "the fist should be in view"
            cam = seen[0]
            mask = (a.render_masks()[cam] & ((1 << 24) - 1)) == fist
            fists.append(ia[cam][mask].mean(0))
            if a.colours()["hand.fist"] != (0.86, 0.64, 0.52, 1.0):
                assert np.abs(ia[cam][mask].mean(0) - ip[cam][mask].mean(0)).max() > 2.0
        assert np.abs(fists[0] - fists[1]).max() > 2.0, "seeds 5 and 6 should dress the hand apart"
        np.testing.assert_allclose(fists[0], fists[2])
        assert a.colours() == demonstrator_look(np.random.default_rng([5, 0x100C]))
    finally:
        a.close()
        b.close()
        plain.close()


def test_camera_files() -> None:
    mono = load_cameras("mono")
    assert mono.names == ["front"]
    s = Scene(cameras="mono", hammer="B", render_size=(320, 240))
    try:
        img = s.render()
        assert set(img) == {"front"} and img["front"].shape == (240, 320, 3)
        K = s.camera_infos()[0].K
        assert K[0, 0] == pytest.approx(mono.cameras[0].K[0, 0] / 2)
        # the hammer head and the nail top are in view
        t = s.truth()
        for n in ("hammer.face_center", "nail.top"):
            u, v, z = t.points_px["front"][n]
            assert 0 < u < 320 and 0 < v < 240 and z > 0
    finally:
        s.close()
    T = look_at([1, 0, 0], [0, 0, 0])
    np.testing.assert_allclose(T[:3, 2], [-1, 0, 0])  # optical axis towards the target
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1])  # image down is world down


def test_render_depends_on_state_not_history() -> None:
    """A scene that moved the arm and switched to the hand renders like a fresh one in the
    same state (the cached still layer must not keep anything that moves)."""
    a = Scene(hammer="A", seed=1, render_size=(320, 240))
    b = Scene(hammer="A", seed=1, render_size=(320, 240))
    try:
        a.set_q(a.goal_q())
        a.render()
        for _ in range(3):
            a.step(np.full(7, 0.2), 0.1)
            a.render()
        for s in (a, b):
            s.set_mode("human")
            s.set_tool_pose(a.goal_pose(0.2))
        ia, ib = a.render(), b.render()
        for k in ia:
            np.testing.assert_array_equal(ia[k], ib[k])
        # and the composited frame matches one full draw (to the last rounding of an edge)
        full = b._render_camera(b.rig.cameras[0], p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX)[0]
        diff = np.abs(full.astype(int) - ib["left"]).max(axis=2)
        assert (diff > 2).sum() == 0 and (diff > 0).sum() < 50
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("workers", [0, 2])
def test_the_self_mask_is_the_robots_own_pixels(workers: int) -> None:
    """The mask drawn with each image is exactly the arm's and gripper's pixels of a full
    segmentation render, in the workers too, and never the hammer the gripper holds."""
    s = Scene(hammer="A", seed=3, render_size=(160, 120), render_workers=workers, self_mask=True)
    try:
        robot = [b for r, b in s.body_ids().items() if r == "robot" or r.startswith("gripper.")]
        for qd in (np.zeros(7), np.full(7, 0.3)):
            s.step(qd, 0.1)
            s.render_views()
            got = {k: v.copy() for k, v in s.self_masks().items()}
            seg = s.render_masks()
            hammer = _hammer_pixels(s, seg)
            for cam, m in seg.items():
                want = np.isin(m & ((1 << 24) - 1), robot) & (m >= 0)
                assert want.sum() > 100, cam  # the arm is in view
                np.testing.assert_array_equal(got[cam], want)
                assert hammer[cam].any() and not (got[cam] & hammer[cam]).any()
    finally:
        s.close()


def test_no_self_mask_unless_asked(scene: Scene) -> None:
    scene.render()
    assert scene.self_masks() == {}
