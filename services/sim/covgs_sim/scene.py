"""The simulated work cell, in-process: PyBullet (DIRECT mode), no bus.

World frame: z up, metres; the robot base sits at the origin on the table top (z = 0), the
nail block stands in front of it (default x = 0.6). The arm is moved kinematically (joint
positions integrated from clamped velocities), so a trial is exactly reproducible and costs
no physics time; the hammer is rigidly attached to the flange through the trial's grasp.

Frames and names:
- ``T_world_tool``: the hammer's URDF root link frame (handle along +z, head axis along +y).
- ``T_world_target``: the nail's root link frame (block bottom centre, z up).
- ``T_flange_tool``: fixed during a trial, from the grasp (see :func:`T_tool_flange`).
- ``T_world_cam``: OpenCV camera frame (x right, y down, z forward), camera-to-world.

Rendering: PyBullet's tiny CPU renderer costs per covered pixel, so each camera can be drawn
by its own worker process that mirrors the scene from a small snapshot (poses and joint
values); images come back through shared memory without a copy.
"""

from __future__ import annotations

import contextlib
import math
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing import shared_memory
from multiprocessing.connection import Connection, Listener
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pybullet as p
import pybullet_data
from covgs_shared.messages import CameraInfo, Truth

from covgs_sim import ASSETS
from covgs_sim.cameras import (
    CameraRig,
    gl_projection_matrix,
    gl_view_matrix,
    load_cameras,
    project,
)
from covgs_sim.hammers import HammerSpec, NailSpec, ObjectSpec, load_hammer, load_nail

PROPS = ASSETS / "props"

#: KUKA LBR iiwa 14 R820 axis speed limits (datasheet, deg/s).
IIWA_MAX_VELOCITY = np.radians([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])
#: Distance from the flange to the handle axis along the approach direction (palm + fingers).
GRIP_DEPTH = 0.075
# Human mode: the arm stands in its work cell, leaning away from the nail, as the paper's
# robot-camera-demonstrator setup has it. Its base and lower links are in view, so the
# demonstrations show the robot as still background (a learner that never saw it takes
# the black base for a hammer head on the robot's videos).
PARK_Q = np.array([2.6, 0.3, 0.0, -1.6, 0.0, 1.0, 0.0])
_FAR_AWAY = (0.0, 0.0, -50.0)  # beyond every far plane: hidden bodies cost the renderer nothing


# ---------------------------------------------------------------------------- geometry


def pose_matrix(pos: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    """4x4 from a PyBullet position and (x, y, z, w) quaternion."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(p.getMatrixFromQuaternion(quat_xyzw), dtype=np.float64).reshape(3, 3)
    T[:3, 3] = pos
    return T


def matrix_pose(T: np.ndarray) -> tuple[list[float], list[float]]:
    """PyBullet position and (x, y, z, w) quaternion of a 4x4 rigid transform."""
    return [float(v) for v in T[:3, 3]], _quat_from_R(T[:3, :3])


def _quat_from_R(R: np.ndarray) -> list[float]:
    # Shepperd's method: stable for every rotation, unlike the trace-only formula.
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    n = math.sqrt(sum(c * c for c in q))
    return [float(c / n) for c in q]


def rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """3x3 rotation by ``angle`` (rad) about the unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.asarray(np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K)


def rotvec_of(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) of a 3x3 rotation."""
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    angle = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    if math.pi - angle < 1e-6:
        # near 180 degrees the antisymmetric part vanishes: take the axis from R + I
        B = (R + np.eye(3)) / 2
        axis = B[:, int(np.argmax(np.diag(B)))]
        return np.asarray(axis / np.linalg.norm(axis) * angle)
    return np.asarray(w * angle / (2 * math.sin(angle)))


def inv_T(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


# ---------------------------------------------------------------------------- grasps


@dataclass(frozen=True)
class Grasp:
    """Where the gripper holds the handle: ``offset`` metres from the hammer file's
    ``grasp.from`` towards ``grasp.to``, and ``roll_deg`` about the handle axis."""

    offset: float
    roll_deg: float

    @staticmethod
    def random(spec: HammerSpec, rng: np.random.Generator) -> Grasp:
        g = spec.grasp
        assert g is not None
        length = float(np.linalg.norm(g.end - g.start))
        return Grasp(float(rng.uniform(0.0, length)), float(rng.uniform(*g.roll_deg)))

    @staticmethod
    def nominal(spec: HammerSpec) -> Grasp:
        g = spec.grasp
        assert g is not None
        return Grasp(float(np.linalg.norm(g.end - g.start)) / 2, float(np.mean(g.roll_deg)))

    def check(self, spec: HammerSpec) -> None:
        g = spec.grasp
        assert g is not None
        length = float(np.linalg.norm(g.end - g.start))
        if not (-1e-9 <= self.offset <= length + 1e-9):
            raise ValueError(f"grasp offset {self.offset} outside [0, {length:.3f}] of {spec.name}")
        if not (g.roll_deg[0] - 1e-9 <= self.roll_deg <= g.roll_deg[1] + 1e-9):
            raise ValueError(f"grasp roll {self.roll_deg} outside {g.roll_deg} of {spec.name}")


def _approach_ref(spec: HammerSpec) -> tuple[np.ndarray, np.ndarray]:
    """(handle axis, approach at roll 0) in the root frame.

    At roll 0 the hand approaches along the striking direction (the head axis made
    perpendicular to the handle), as a person holds a hammer: forearm behind the face.
    """
    assert spec.grasp is not None
    a = spec.grasp.axis
    head = spec.keypoints.get("head_axis")
    if head is not None and head.start is not None and head.end is not None:
        d = head.end - head.start
    else:
        d = np.array([0.0, 1.0, 0.0])
    d = d - (d @ a) * a
    if np.linalg.norm(d) < 1e-6:  # head axis along the handle: any perpendicular will do
        d = np.cross(a, [1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.cross(a, [0.0, 1.0, 0.0])
    return a, d / np.linalg.norm(d)


def T_tool_grip(spec: HammerSpec, grasp: Grasp) -> np.ndarray:
    """The grip frame in the hammer root frame.

    Conventions: origin on the handle axis at the grasp point; x along the handle (towards
    ``grasp.to``), z the approach direction (from the hand towards the handle), y = z x x.
    """
    assert spec.grasp is not None
    a, d0 = _approach_ref(spec)
    z = rot_axis(a, math.radians(grasp.roll_deg)) @ d0
    y = np.cross(z, a)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = a, y, z
    T[:3, 3] = spec.grasp.start + grasp.offset * a
    return T


def T_tool_flange(spec: HammerSpec, grasp: Grasp) -> np.ndarray:
    """The robot flange frame in the hammer root frame: GRIP_DEPTH behind the grip point,
    flange z = approach direction, flange x along the handle."""
    T = T_tool_grip(spec, grasp).copy()
    T[:3, 3] -= GRIP_DEPTH * T[:3, 2]
    return T


def goal_tool_pose(hammer: HammerSpec, nail: NailSpec, T_world_target: np.ndarray,
                   yaw: float) -> np.ndarray:
    """T_world_tool with the face on the nail top and the head axis along the nail axis
    (face towards the nail), the handle horizontal and pointing at angle ``yaw`` (rad) about
    the nail axis from the direction 'back towards the robot base'."""
    face = hammer.keypoint("face_center")
    head = hammer.keypoint("head_axis")
    top = nail.keypoint("top")
    axis = nail.keypoint("axis")
    assert face.at is not None and head.start is not None and head.end is not None
    assert top.at is not None and axis.start is not None and axis.end is not None
    assert hammer.grasp is not None
    R_t = T_world_target[:3, :3]
    n = R_t @ (axis.end - axis.start)
    n /= np.linalg.norm(n)
    top_w = R_t @ top.at + T_world_target[:3, 3]
    # root-frame basis: e1 head direction (back -> face), e2 handle axis made perpendicular
    e1 = (head.end - head.start) / np.linalg.norm(head.end - head.start)
    g = hammer.grasp.axis
    e2 = g - (g @ e1) * e1
    e2 /= np.linalg.norm(e2)
    E_root = np.stack([e1, e2, np.cross(e1, e2)], axis=1)
    # world basis: face into the nail, handle axis pointing away from the robot at yaw 0,
    # so that the handle (which extends towards -axis) comes back towards the base
    E1 = -n
    base_dir = top_w[:2] / max(np.linalg.norm(top_w[:2]), 1e-9)
    ang = math.atan2(base_dir[1], base_dir[0]) + yaw
    h = np.array([math.cos(ang), math.sin(ang), 0.0])
    E2 = h - (h @ E1) * E1
    E2 /= np.linalg.norm(E2)
    E_world = np.stack([E1, E2, np.cross(E1, E2)], axis=1)
    T = np.eye(4)
    T[:3, :3] = E_world @ E_root.T
    T[:3, 3] = top_w - T[:3, :3] @ face.at
    return T


# ---------------------------------------------------------------------------- the scene


@dataclass(frozen=True)
class _Part:
    """A rigid visual attached to a frame (flange or grip) with a fixed offset."""

    role: str
    body: int
    T_frame_part: np.ndarray


_GROUPS = ("robot", "gripper", "hand", "hammer", "nail", "props")

#: RGB skin tones of a bare-handed demonstrator, light to dark
SKIN_TONES = ((0.96, 0.80, 0.69), (0.86, 0.64, 0.52), (0.78, 0.58, 0.42), (0.62, 0.44, 0.30),
              (0.45, 0.30, 0.20), (0.30, 0.20, 0.14))
GLOVE_SHARE = 0.35  # of the episodes, the demonstrator wears work gloves of any colour
_LOOK_STREAM = 0x100C  # the episode seed's own random stream for the look (see reset)


def demonstrator_look(rng: np.random.Generator) -> dict[str, tuple[float, float, float, float]]:
    """Colours (RGBA) of the demonstrator's hand parts for one episode.

    A bare hand of one of :data:`SKIN_TONES` or, in :data:`GLOVE_SHARE` of the episodes, a
    glove of any hue and brightness; the sleeve of any colour. For studies of what the learner
    ties to the demonstrator's look (the robot's gripper takes the hand's place at run time);
    on the validation videos it made no difference beyond seed noise (see the README).
    """
    if rng.random() < GLOVE_SHARE:
        hand = _hsv_rgb(rng.random(), rng.uniform(0.0, 0.9), rng.uniform(0.15, 0.95))
    else:
        r, g, b = np.clip(np.asarray(SKIN_TONES[int(rng.integers(len(SKIN_TONES)))])
                          * rng.uniform(0.92, 1.08), 0.0, 1.0)
        hand = float(r), float(g), float(b)
    sleeve = _hsv_rgb(rng.random(), rng.uniform(0.0, 0.85), rng.uniform(0.12, 0.9))
    return {"hand.fist": (*hand, 1.0), "hand.thumb": (*hand, 1.0), "hand.forearm": (*sleeve, 1.0)}


def _hsv_rgb(h: float, s: float, v: float) -> tuple[float, float, float]:
    import colorsys

    r, g, b = colorsys.hsv_to_rgb(h, s, v)
    return float(r), float(g), float(b)


class Scene:
    """A hammering work cell. See the module docstring for frames.

    ``cameras``: a :class:`CameraRig`, a camera file path, or ``None`` for the default stereo
    pair. ``render_size``: (width, height) overriding every camera's resolution (K scales).
    ``render_workers``: processes that render in parallel (0: render in this process).
    ``vary_demonstrator``: every :meth:`reset` dresses the demonstrator's hand anew
    (:func:`demonstrator_look`, from the reset's seed); ``False`` (default) keeps one bare hand
    and sleeve.
    """

    def __init__(self, cameras: CameraRig | str | Path | None = None,
                 hammer: str | Path | HammerSpec = "A", seed: int = 0,
                 render_size: tuple[int, int] | None = None, nail: str | Path | None = None,
                 render_workers: int = 0, vary_demonstrator: bool = False,
                 self_mask: bool = False) -> None:
        rig = cameras if isinstance(cameras, CameraRig) else load_cameras(cameras)
        if render_size is not None:
            rig = rig.resized(int(render_size[0]), int(render_size[1]))
        self.rig = rig
        self._ctor = {"nail": str(nail) if nail is not None else None}
        self.client = p.connect(p.DIRECT)
        self._c = {"physicsClientId": self.client}
        self.nail_spec: NailSpec = load_nail(nail)
        self.hammer_spec: HammerSpec = hammer if isinstance(hammer, ObjectSpec) else load_hammer(hammer)
        self.time = 0.0
        self.frame_id = 0
        self.episode = 0  # resets so far; the first is made here, so trials count from 1
        self.mode = "robot"
        self._poses: dict[str, tuple[list[float], list[float]]] = {}
        self._roles: dict[str, int] = {}
        self._textures: dict[str, int] = {}
        self._hidden: set[str] = set()
        self._static_cache: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
        self._colours: dict[str, tuple[float, ...]] = {}  # role -> RGBA set after building
        self.vary_demonstrator = bool(vary_demonstrator)
        # render the robot's own pixels with each image (self_masks()): what a robot's self
        # filter knows from its model and calibration, for perception to look past its body
        self.self_mask = bool(self_mask)
        self._masks: dict[str, np.ndarray] = {}
        self._build()
        self.joint_names = [p.getJointInfo(self.robot, j, **self._c)[1].decode() for j in self._joints]
        self.lower = np.array([p.getJointInfo(self.robot, j, **self._c)[8] for j in self._joints])
        self.upper = np.array([p.getJointInfo(self.robot, j, **self._c)[9] for j in self._joints])
        self.max_velocity = IIWA_MAX_VELOCITY.copy()
        self._q = np.zeros(7)
        self._qdot = np.zeros(7)
        self.grasp = Grasp.nominal(self.hammer_spec)
        self._T_flange_tool = inv_T(T_tool_flange(self.hammer_spec, self.grasp))
        self._T_world_tool = np.eye(4)
        self.home_q = self._compute_home()
        self._cam_mats = {c.name: (gl_view_matrix(np.asarray(c.T_world_cam)),
                                   gl_projection_matrix(np.asarray(c.K), c.width, c.height,
                                                        rig.near, rig.far))
                          for c in rig.cameras}
        self._pool: RenderPool | None = None
        self.reset(seed)
        if render_workers > 0:
            self._pool = RenderPool(self, render_workers)

    # ------------------------------------------------------------------ construction

    def _texture(self, path: Path) -> int:
        key = str(path)
        if key not in self._textures:
            self._textures[key] = p.loadTexture(key, **self._c)
        return self._textures[key]

    def _mesh_body(self, role: str, obj: Path, texture: Path | None,
                   rgba: Sequence[float] = (1, 1, 1, 1), scale: float = 1.0) -> int:
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(obj), meshScale=[scale] * 3,
                                  rgbaColor=list(rgba), **self._c)
        body = p.createMultiBody(0, baseVisualShapeIndex=vis, **self._c)
        if texture is not None:
            p.changeVisualShape(body, -1, textureUniqueId=self._texture(texture), **self._c)
        self._roles[role] = body
        return body

    def _box_body(self, role: str, half: Sequence[float], rgba: Sequence[float]) -> int:
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=list(half), rgbaColor=list(rgba), **self._c)
        body = p.createMultiBody(0, baseVisualShapeIndex=vis, **self._c)
        self._roles[role] = body
        return body

    def _cyl_body(self, role: str, radius: float, length: float, rgba: Sequence[float]) -> int:
        vis = p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=length,
                                  rgbaColor=list(rgba), **self._c)
        body = p.createMultiBody(0, baseVisualShapeIndex=vis, **self._c)
        self._roles[role] = body
        return body

    def _load_object_urdf(self, spec: ObjectSpec) -> int:
        body = p.loadURDF(str(spec.urdf), useFixedBase=True, **self._c)
        _apply_urdf_textures(self, body, spec.urdf)
        return body

    def _build(self) -> None:
        c = self._c
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), **c)
        table = self._mesh_body("table", PROPS / "table.obj", PROPS / "table.png")
        self._set_pose("table", [0.45, 0.0, -0.02], [0, 0, 0, 1])
        del table
        self.robot = p.loadURDF("kuka_iiwa/model.urdf", useFixedBase=True, **c)
        self._roles["robot"] = self.robot
        self._joints = [j for j in range(p.getNumJoints(self.robot, **c))
                        if p.getJointInfo(self.robot, j, **c)[2] == p.JOINT_REVOLUTE]
        assert len(self._joints) == 7, "expected a 7-DOF arm"
        self._flange_link = self._joints[-1]
        self._robot_base = p.getBasePositionAndOrientation(self.robot, **c)
        self._poses["robot"] = ([float(v) for v in self._robot_base[0]],
                                [float(v) for v in self._robot_base[1]])
        # gripper: a palm and two fingers straddling the handle (flange frame, z = approach)
        dark, steel = (0.15, 0.15, 0.17, 1.0), (0.55, 0.56, 0.6, 1.0)
        self._gripper = [
            _Part("gripper.palm", self._box_body("gripper.palm", [0.045, 0.03, 0.012], dark),
                  _T([0, 0, 0.012])),
            _Part("gripper.finger0", self._box_body("gripper.finger0", [0.012, 0.006, 0.036], steel),
                  _T([0, 0.026, 0.06])),
            _Part("gripper.finger1", self._box_body("gripper.finger1", [0.012, 0.006, 0.036], steel),
                  _T([0, -0.026, 0.06])),
        ]
        # the demonstrator's hand: a fist around the handle and a forearm behind it (grip frame)
        skin, sleeve = (0.86, 0.64, 0.52, 1.0), (0.25, 0.32, 0.45, 1.0)
        self._hand = [
            _Part("hand.fist", self._box_body("hand.fist", [0.045, 0.03, 0.038], skin), _T([0, 0, -0.008])),
            _Part("hand.thumb", self._box_body("hand.thumb", [0.022, 0.012, 0.014], skin),
                  _T([0.035, 0.03, -0.01])),
            _Part("hand.forearm", self._cyl_body("hand.forearm", 0.032, 0.24, sleeve), _forearm()),
        ]
        self.nail = self._load_object_urdf(self.nail_spec)
        self._roles["nail"] = self.nail
        yaw = math.radians(self.nail_spec.place_yaw_deg)
        self.T_world_target = np.eye(4)
        self.T_world_target[:3, :3] = rot_axis(np.array([0.0, 0.0, 1.0]), yaw)
        self.T_world_target[:3, 3] = self.nail_spec.place_xyz
        self._set_pose("nail", *matrix_pose(self.T_world_target))
        self.hammer = self._load_object_urdf(self.hammer_spec)
        self._roles["hammer"] = self.hammer
        self._sphere_radius = {"hammer": _urdf_radius(self.hammer_spec.urdf),
                               "gripper.palm": 0.06, "gripper.finger0": 0.04, "gripper.finger1": 0.04,
                               "hand.fist": 0.065, "hand.thumb": 0.03, "hand.forearm": 0.125}
        props = [("prop.box_a", "box_a.obj", "print.png", 0.035),
                 ("prop.box_b", "box_b.obj", "blobs.png", 0.055),
                 ("prop.can", "can.obj", "stripes.png", 0.06),
                 ("prop.slab", "slab.obj", "checker.png", 0.01)]
        self._props: list[tuple[str, float, float]] = []  # (role, height of centre, footprint radius)
        for role, obj, tex, zc in props:
            self._mesh_body(role, PROPS / obj, PROPS / tex)
            self._props.append((role, zc, 0.09))
        duck_vis = p.createVisualShape(p.GEOM_MESH, fileName="duck.obj", meshScale=[0.06] * 3, **c)
        self._roles["prop.duck"] = p.createMultiBody(0, baseVisualShapeIndex=duck_vis, **c)
        duck_tex = self._texture(Path(pybullet_data.getDataPath()) / "duckCM.png")
        p.changeVisualShape(self._roles["prop.duck"], -1, textureUniqueId=duck_tex, **c)
        self._props.append(("prop.duck", 0.0, 0.07))
        # every body gets a recorded pose, so that hiding, parking and mirroring reach it
        for role in self._roles:
            self._poses.setdefault(role, ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]))

    def _compute_home(self) -> np.ndarray:
        """A start posture with the hammer in view: the nominal grasp's goal, raised 0.15 m."""
        rest = np.array([0.0, 0.6, 0.0, -1.3, 0.0, 1.2, 0.0])
        saved_q = self._q.copy()
        self._q = rest
        _, err, yaw = self.goal_ik(home=rest)
        self._q = saved_q
        T = self.goal_pose(yaw)
        T[:3, 3] += np.array([0.0, 0.0, 0.15])
        q, err = self._ik(T @ inv_T(self._T_flange_tool), [rest])
        return q if err < 1e-3 else rest

    # ------------------------------------------------------------------ state

    def _set_pose(self, role: str, pos: Sequence[float], quat: Sequence[float]) -> None:
        self._poses[role] = ([float(v) for v in pos], [float(v) for v in quat])
        if role.split(".")[0] in self._hidden or role in self._hidden:
            pos = _FAR_AWAY
        p.resetBasePositionAndOrientation(self._roles[role], pos, quat, **self._c)

    def _set_hidden(self, group: str, hidden: bool) -> None:
        if hidden:
            self._hidden.add(group)
        else:
            self._hidden.discard(group)
        for role, (pos, quat) in list(self._poses.items()):
            if role == group or role.startswith(group + "."):
                self._set_pose(role, pos, quat)

    def _set_q(self, q: np.ndarray) -> None:
        self._q = np.asarray(q, dtype=np.float64).copy()
        for j, v in zip(self._joints, self._q, strict=True):
            p.resetJointState(self.robot, j, float(v), **self._c)

    def _flange_pose(self) -> np.ndarray:
        st = p.getLinkState(self.robot, self._flange_link, computeForwardKinematics=True, **self._c)
        return pose_matrix(st[4], st[5])

    def _update_attached(self) -> None:
        if self.mode != "robot":
            return
        T_world_flange = self._place_gripper()
        self._T_world_tool = T_world_flange @ self._T_flange_tool
        self._set_pose("hammer", *matrix_pose(self._T_world_tool))

    def _place_gripper(self) -> np.ndarray:
        """Gripper parts onto the flange; returns T_world_flange."""
        T_world_flange = self._flange_pose()
        for part in self._gripper:
            self._set_pose(part.role, *matrix_pose(T_world_flange @ part.T_frame_part))
        return T_world_flange

    def _place_hand(self) -> None:
        T_world_grip = self._T_world_tool @ T_tool_grip(self.hammer_spec, self.grasp)
        for part in self._hand:
            self._set_pose(part.role, *matrix_pose(T_world_grip @ part.T_frame_part))

    def _layout_props(self, rng: np.random.Generator) -> None:
        top = self.T_world_target[:3, 3]
        placed: list[np.ndarray] = []
        for role, zc, r in self._props:
            for _ in range(200):
                xy = np.array([rng.uniform(0.3, 1.0), rng.uniform(-0.5, 0.5)])
                if np.linalg.norm(xy - top[:2]) < 0.17 or np.linalg.norm(xy) < 0.3:
                    continue
                if all(np.linalg.norm(xy - q) > r + 0.08 for q in placed):
                    break
            placed.append(xy)
            yaw = rng.uniform(-math.pi, math.pi)
            if role == "prop.duck":  # the duck mesh is y-up
                quat = p.getQuaternionFromEuler([math.pi / 2, 0, yaw])
            else:
                quat = p.getQuaternionFromEuler([0, 0, yaw])
            self._set_pose(role, [float(xy[0]), float(xy[1]), zc], quat)

    # ------------------------------------------------------------------ public API

    def reset(self, seed: int | None = None, grasp: Grasp | None = None,
              q0: np.ndarray | None = None) -> None:
        """Start a trial: a new grasp (random from the hammer file unless given), props laid
        out from ``seed``, the arm at ``q0`` (default: :attr:`home_q`)."""
        self.seed = int(seed) if seed is not None else int(getattr(self, "seed", 0)) + 1
        self.episode += 1
        rng = np.random.default_rng(self.seed)
        if grasp is None:
            grasp = Grasp.random(self.hammer_spec, rng)
        grasp.check(self.hammer_spec)
        self.grasp = grasp
        self._T_flange_tool = inv_T(T_tool_flange(self.hammer_spec, grasp))
        self._layout_props(rng)
        if self.vary_demonstrator:
            # a stream of its own: the grasp, props and motion of a seed stay what they were
            for role, rgba in demonstrator_look(np.random.default_rng([self.seed, _LOOK_STREAM])).items():
                self.set_colour(role, rgba)
        q = self.home_q if q0 is None else np.asarray(q0, dtype=np.float64).reshape(-1)
        if q.shape != (7,):
            raise ValueError(f"q0 must have 7 values, got {q.shape}")
        self._set_q(np.clip(q, self.lower, self.upper))
        self._qdot = np.zeros(7)
        self.set_mode(self.mode)
        self._update_attached()

    def set_hammer(self, hammer: str | Path | HammerSpec) -> None:
        """Swap the hammer (takes effect for the current grasp's next :meth:`reset`)."""
        spec = hammer if isinstance(hammer, ObjectSpec) else load_hammer(hammer)
        if spec.source == self.hammer_spec.source and spec.source is not None:
            return
        p.removeBody(self.hammer, **self._c)
        self.hammer_spec = spec
        self.hammer = self._load_object_urdf(spec)
        self._roles["hammer"] = self.hammer
        self._sphere_radius["hammer"] = _urdf_radius(spec.urdf)
        self.grasp = Grasp.nominal(spec)
        self._T_flange_tool = inv_T(T_tool_flange(spec, self.grasp))
        self.home_q = self._compute_home()
        self._set_q(self._q)
        self.set_mode(self.mode)
        self._update_attached()

    def set_mode(self, mode: str) -> None:
        """``robot``: the arm holds the hammer. ``human``: the arm stands still at
        :data:`PARK_Q` (empty gripper), a hand holds the hammer, and :meth:`set_tool_pose`
        moves it. Going back to ``robot`` leaves the arm where it is (see :meth:`reset`)."""
        if mode not in ("robot", "human"):
            raise ValueError("mode is robot or human")
        self.mode = mode
        self._set_hidden("hand", mode == "robot")
        if mode == "robot":
            self._update_attached()
        else:
            self._set_q(np.clip(PARK_Q, self.lower, self.upper))
            self._place_gripper()
            self._place_hand()

    def set_tool_pose(self, T_world_tool: np.ndarray) -> None:
        """Human mode: put the hammer (and the hand holding it at :attr:`grasp`) at a pose."""
        if self.mode != "human":
            raise RuntimeError("set_tool_pose needs human mode (the arm holds the hammer)")
        self._T_world_tool = np.asarray(T_world_tool, dtype=np.float64).copy()
        self._set_pose("hammer", *matrix_pose(self._T_world_tool))
        self._place_hand()

    def set_colour(self, role: str, rgba: Sequence[float]) -> None:
        """Recolour a body (``hand.fist``, ...: see :meth:`body_ids`); render workers follow."""
        if role not in self._roles:
            raise ValueError(f"unknown body {role!r}; known: {sorted(self._roles)}")
        if len(rgba) != 4:
            raise ValueError(f"rgba needs 4 values, got {len(rgba)}")
        p.changeVisualShape(self._roles[role], -1, rgbaColor=[float(v) for v in rgba], **self._c)
        self._colours[role] = tuple(float(v) for v in rgba)

    def colours(self) -> dict[str, tuple[float, ...]]:
        """The bodies recoloured since the scene was built: role -> RGBA."""
        return dict(self._colours)

    def set_grasp(self, grasp: Grasp) -> None:
        grasp.check(self.hammer_spec)
        self.grasp = grasp
        self._T_flange_tool = inv_T(T_tool_flange(self.hammer_spec, grasp))
        if self.mode == "robot":
            self._update_attached()
        else:
            self._place_hand()

    def q(self) -> np.ndarray:
        return self._q.copy()

    def qdot(self) -> np.ndarray:
        """The joint velocities actually applied in the last :meth:`step` (after clamping)."""
        return self._qdot.copy()

    def clamp_velocity(self, qdot: np.ndarray) -> np.ndarray:
        """Scale the whole vector down so that no joint exceeds its speed limit.

        Scaling (rather than clipping each joint) keeps the commanded direction in joint
        space, which is what a visual servo's Jacobian step assumes. Non-finite -> zero.
        """
        v = np.asarray(qdot, dtype=np.float64).reshape(-1)
        if v.shape != (7,):
            raise ValueError(f"qdot must have 7 values, got {v.shape}")
        if not np.all(np.isfinite(v)):
            return np.zeros(7)
        ratio = float(np.max(np.abs(v) / self.max_velocity))
        return v / ratio if ratio > 1.0 else v.copy()

    def step(self, qdot: np.ndarray, dt: float) -> None:
        """Advance ``dt`` seconds at joint velocity ``qdot`` (clamped to speed limits; joints
        stop at their position limits)."""
        if dt < 0:
            raise ValueError("dt must be >= 0")
        v = self.clamp_velocity(qdot)
        q_new = np.clip(self._q + v * dt, self.lower, self.upper)
        self._qdot = (q_new - self._q) / dt if dt > 0 else np.zeros(7)
        self._set_q(q_new)
        self.time += dt
        self.frame_id += 1
        if self.mode == "robot":
            self._update_attached()

    def set_q(self, q: np.ndarray) -> None:
        """Teleport the arm (scripted motions); clipped to the joint limits."""
        self._set_q(np.clip(np.asarray(q, dtype=np.float64).reshape(7), self.lower, self.upper))
        self._update_attached()

    @property
    def T_world_tool(self) -> np.ndarray:
        return self._T_world_tool.copy()

    def camera_infos(self) -> list[CameraInfo]:
        return [CameraInfo(name=c.name, width=c.width, height=c.height, K=np.array(c.K),
                           dist=np.zeros(5), T_world_cam=np.array(c.T_world_cam), rate_hz=c.rate_hz)
                for c in self.rig.cameras]

    def truth(self) -> Truth:
        """Every keypoint in the world and in every camera, and the tool/target poses."""
        world: dict[str, np.ndarray] = {}
        radii: dict[str, float] = {}
        for obj, spec, T in (("hammer", self.hammer_spec, self._T_world_tool),
                             ("nail", self.nail_spec, self.T_world_target)):
            for kp in spec.keypoints.values():
                radii[f"{obj}.{kp.name}"] = kp.radius
                for suffix, pt in kp.points().items():
                    world[f"{obj}.{kp.name}{suffix}"] = T[:3, :3] @ pt + T[:3, 3]
        names = list(world)
        pts = np.stack([world[n] for n in names])
        px = {}
        for c in self.rig.cameras:
            uvz = project(np.asarray(c.K), np.asarray(c.T_world_cam), pts)
            px[c.name] = {n: uvz[i].copy() for i, n in enumerate(names)}
        return Truth(points_world=world, points_px=px, radii=radii,
                     T_world_tool=self._T_world_tool.copy(), T_world_target=self.T_world_target.copy(),
                     hammer=self.hammer_spec.name, frame_id=self.frame_id, stamp=self.time,
                     episode=self.episode)

    # ------------------------------------------------------------------ rendering

    def _draw(self, cam: CameraInfo, flags: int, roi: tuple[int, int, int, int] | None = None
              ) -> tuple[np.ndarray, np.ndarray, Any]:
        """One tiny-renderer draw of the whole image, or of the pixel rectangle ``roi`` with
        the same pixel grid (the principal point moves by the rectangle's corner)."""
        view, proj = self._cam_mats[cam.name]
        w, h = cam.width, cam.height
        if roi is not None and roi != (0, 0, w, h):
            x0, y0, x1, y1 = roi
            K = np.array(cam.K, dtype=np.float64)
            K[0, 2] -= x0
            K[1, 2] -= y0
            w, h = x1 - x0, y1 - y0
            proj = gl_projection_matrix(K, w, h, self.rig.near, self.rig.far)
        _, _, rgba, depth, seg = p.getCameraImage(
            w, h, view, proj, renderer=p.ER_TINY_RENDERER, flags=flags,
            shadow=0, lightDirection=[0.5, 0.3, 1.0], lightAmbientCoeff=0.55,
            lightDiffuseCoeff=0.5, lightSpecularCoeff=0.08, **self._c)
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)
        depth = np.asarray(depth, dtype=np.float32).reshape(h, w)
        return rgba, depth, seg

    def _static_roles(self) -> list[str]:
        still = ("table", "nail", "robot") if self.mode == "human" else ("table", "nail")
        return [r for r in self._roles if r in still or r.startswith("prop.")
                or (self.mode == "human" and r.startswith("gripper."))]

    def _robot_ids(self) -> list[int]:
        return [b for r, b in self._roles.items() if r == "robot" or r.startswith("gripper.")]

    def _render_camera(self, cam: CameraInfo, flags: int, out: np.ndarray | None = None,
                       mask_out: np.ndarray | None = None) -> Any:
        """RGB of one camera, into ``out`` when given; with ``mask_out`` (H, W) bool also
        which pixels show the robot's own body (arm and gripper; never the tool it holds), as
        seen in robot mode (in human mode the parked arm is part of the still scene and the
        mask stays empty).

        The tiny renderer's cost grows with the pixels it covers, and the table covers most
        of the picture. So the still part of the scene (table, nail, props) is drawn once per
        layout and cached with its depth; each frame draws only the moving bodies and keeps
        whichever is nearer per pixel, which is what one full draw would produce (no shadows).
        """
        if flags != p.ER_NO_SEGMENTATION_MASK:
            rgba, depth, seg = self._draw(cam, flags)
            return cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB), depth, seg
        static = self._static_roles()
        key = repr([self._poses.get(r) for r in static]
                   + ([self._q.tolist()] if "robot" in static else []))
        cached = self._static_cache.get(cam.name)
        if cached is None or cached[0] != key:
            moving = [r for r in self._roles if r not in static and r in self._poses]
            self._park(moving)
            s_rgba, s_depth, _ = self._draw(cam, flags)
            self._unpark(moving)
            cached = (key, cv2.cvtColor(s_rgba, cv2.COLOR_RGBA2RGB), s_depth)
            self._static_cache[cam.name] = cached
        _, s_rgb, s_depth = cached
        if out is None:
            rgb = s_rgb.copy()
        else:
            np.copyto(out, s_rgb)
            rgb = out
        if mask_out is not None:
            mask_out[:] = False
        roi = self._moving_roi(cam)
        if roi is None:
            return rgb, None, None  # nothing moving in view
        x0, y0, x1, y1 = roi
        self._park(static)
        # the object segmentation costs the tiny renderer nothing measurable (29 vs 28-31 ms)
        d_rgba, d_depth, seg = self._draw(cam, 0 if mask_out is not None else flags, roi)
        self._unpark(static)
        near = d_depth < s_depth[y0:y1, x0:x1]
        rgb[y0:y1, x0:x1][near] = d_rgba[..., :3][near]
        if mask_out is not None and self.mode == "robot":
            body = np.asarray(seg, np.int64).reshape(near.shape)
            mask_out[y0:y1, x0:x1] = near & np.isin(body, self._robot_ids())
        return rgb, None, None

    def _moving_roi(self, cam: CameraInfo) -> tuple[int, int, int, int] | None:
        """The pixel rectangle (x0, y0, x1, y1) that holds every visible moving body, from
        bounding spheres; the whole image when one reaches behind the near plane."""
        K, T = np.asarray(cam.K), np.asarray(cam.T_world_cam)
        R, t = T[:3, :3], T[:3, 3]
        lo = np.array([np.inf, np.inf])
        hi = -lo
        for centre, radius in self._moving_spheres():
            c_cam = R.T @ (centre - t)
            if c_cam[2] - radius <= self.rig.near:
                if np.linalg.norm(c_cam) - radius > self.rig.far:
                    continue
                return 0, 0, cam.width, cam.height
            uv = (K @ c_cam)[:2] / c_cam[2]
            r_px = max(K[0, 0], K[1, 1]) * radius / (c_cam[2] - radius)
            lo = np.minimum(lo, uv - r_px)
            hi = np.maximum(hi, uv + r_px)
        if not np.all(np.isfinite(lo)):
            return None
        x0, y0 = (max(0, int(math.floor(v)) - 2) for v in lo)
        x1 = min(cam.width, int(math.ceil(hi[0])) + 2)
        y1 = min(cam.height, int(math.ceil(hi[1])) + 2)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, y0, x1, y1

    def _moving_spheres(self) -> list[tuple[np.ndarray, float]]:
        out = []
        arm_moves = self.mode == "robot" and "robot" not in self._hidden
        for role, radius in self._sphere_radius.items():
            group = role.split(".")[0]
            if group in self._hidden or role not in self._poses or (group == "gripper" and not arm_moves):
                continue
            out.append((np.asarray(self._poses[role][0]), radius))
        if arm_moves:
            for link in range(-1, p.getNumJoints(self.robot, **self._c)):
                a, b = (np.asarray(v) for v in p.getAABB(self.robot, link, **self._c))
                out.append(((a + b) / 2, float(np.linalg.norm(b - a)) / 2 + 0.01))
        return out

    def _park(self, roles: list[str]) -> None:
        for r in roles:
            p.resetBasePositionAndOrientation(self._roles[r], _FAR_AWAY, [0, 0, 0, 1], **self._c)

    def _unpark(self, roles: list[str]) -> None:
        for r in roles:
            pos, quat = self._poses[r]
            self._set_pose(r, pos, quat)

    def render(self) -> dict[str, np.ndarray]:
        """Camera name -> HxWx3 uint8 RGB of the current state (fresh arrays)."""
        if self._pool is not None:
            return {k: v.copy() for k, v in self._pool.render(self.snapshot()).items()}
        out = {}
        for c in self.rig.cameras:
            mask = None
            if self.self_mask:  # _render_camera clears it
                mask = self._masks.setdefault(c.name, np.zeros((c.height, c.width), bool))
            out[c.name] = self._render_camera(c, p.ER_NO_SEGMENTATION_MASK, mask_out=mask)[0]
        return out

    def self_masks(self) -> dict[str, np.ndarray]:
        """Camera name -> (H, W) bool: the robot's own pixels in the last rendered images
        (:meth:`render`, :meth:`render_views`, :meth:`render_collect`); empty unless the
        scene was made with ``self_mask``. Views that the next render overwrites."""
        if self._pool is not None:
            return self._pool.masks
        return self._masks

    def render_views(self) -> dict[str, np.ndarray]:
        """Like :meth:`render` but the arrays are views of buffers that the next render
        overwrites: for a caller that publishes or encodes them at once (no copy)."""
        if self._pool is not None:
            return self._pool.render(self.snapshot())
        return self.render()

    def render_start(self) -> None:
        """Start rendering the current state in the workers (see :meth:`render_collect`)."""
        if self._pool is None:
            self._pending = self.render()
        else:
            self._pool.submit(self.snapshot())

    def render_collect(self) -> dict[str, np.ndarray]:
        if self._pool is None:
            return self._pending
        return self._pool.collect()

    @property
    def render_busy(self) -> bool:
        return self._pool is not None and self._pool.busy

    def render_masks(self) -> dict[str, np.ndarray]:
        """Camera -> HxW int32 segmentation: ``body + ((link + 1) << 24)``, -1 for nothing.
        Rendered in this process (tests and evaluation, not the hot path)."""
        out = {}
        flags = p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX
        for c in self.rig.cameras:
            _, _, seg = self._render_camera(c, flags)
            out[c.name] = np.asarray(seg, dtype=np.int32).reshape(c.height, c.width)
        return out

    def body_ids(self) -> dict[str, int]:
        """Role -> PyBullet body id (``hammer``, ``nail``, ``robot``, ``hand.fist``...)."""
        return dict(self._roles)

    def link_index(self, body: int, link_name: str) -> int:
        """Index of a link by its URDF name (-1 for the root link)."""
        for j in range(p.getNumJoints(body, **self._c)):
            if p.getJointInfo(body, j, **self._c)[12].decode() == link_name:
                return j
        base = p.getBodyInfo(body, **self._c)[0].decode()
        if base == link_name:
            return -1
        raise KeyError(link_name)

    # ------------------------------------------------------------------ mirroring

    def snapshot(self) -> dict[str, Any]:
        """What a mirror scene needs to draw the same picture (small, picklable)."""
        return {"poses": dict(self._poses), "hidden": sorted(self._hidden), "q": self._q.tolist(),
                "hammer": str(self.hammer_spec.source), "mode": self.mode,
                "colours": dict(self._colours)}

    def apply_snapshot(self, snap: dict[str, Any]) -> None:
        if snap["hammer"] != str(self.hammer_spec.source):
            self.set_hammer(Path(snap["hammer"]).parent)
        self._hidden = set(snap["hidden"])
        self.mode = snap["mode"]
        self._set_q(np.asarray(snap["q"]))
        for role, rgba in snap.get("colours", {}).items():
            if self._colours.get(role) != tuple(rgba):
                self.set_colour(role, rgba)
        for role, (pos, quat) in snap["poses"].items():
            self._set_pose(role, pos, quat)

    # ------------------------------------------------------------------ inverse kinematics

    def _fk_flange(self, q: np.ndarray) -> np.ndarray:
        for j, v in zip(self._joints, q, strict=True):
            p.resetJointState(self.robot, j, float(v), **self._c)
        return self._flange_pose()

    def _ik(self, T_world_flange: np.ndarray, seeds: Sequence[np.ndarray],
            iters: int = 150) -> tuple[np.ndarray, float]:
        """Damped least squares on a numerical Jacobian, within the joint limits.

        Returns (q, error) with error = position error (m) + 0.1 * angle error (rad). The
        robot's joint state is restored afterwards.
        """
        saved = self._q.copy()
        best_q, best_err = np.asarray(seeds[0], dtype=np.float64), float("inf")
        margin = 1e-3
        lo, hi = self.lower + margin, self.upper - margin
        try:
            for seed in seeds:
                q = np.clip(np.asarray(seed, dtype=np.float64), lo, hi)
                lam = 0.05
                for _ in range(iters):
                    T = self._fk_flange(q)
                    e = np.concatenate([T_world_flange[:3, 3] - T[:3, 3],
                                        rotvec_of(T_world_flange[:3, :3] @ T[:3, :3].T)])
                    err = float(np.linalg.norm(e[:3]) + 0.1 * np.linalg.norm(e[3:]))
                    if err < best_err:
                        best_q, best_err = q.copy(), err
                    if err < 1e-5:
                        break
                    J = np.zeros((6, 7))
                    h = 1e-5
                    for k in range(7):
                        dq = q.copy()
                        dq[k] += h
                        Tk = self._fk_flange(dq)
                        J[:3, k] = (Tk[:3, 3] - T[:3, 3]) / h
                        J[3:, k] = rotvec_of(Tk[:3, :3] @ T[:3, :3].T) / h
                    step = J.T @ np.linalg.solve(J @ J.T + lam**2 * np.eye(6), e)
                    n = np.linalg.norm(step)
                    if n > 0.3:
                        step *= 0.3 / n
                    q = np.clip(q + step, lo, hi)
                if best_err < 1e-4:
                    break
        finally:
            self._fk_flange(saved)
        return best_q, best_err

    def goal_pose(self, yaw: float = 0.0) -> np.ndarray:
        """T_world_tool at the goal for handle direction ``yaw`` (see :func:`goal_tool_pose`)."""
        return goal_tool_pose(self.hammer_spec, self.nail_spec, self.T_world_target, yaw)

    def goal_q(self, tol: float = 1e-3) -> np.ndarray:
        """Joint values that put the hammer at the goal for the current grasp (by IK).

        The yaw of the handle about the nail axis is free; the smallest yaw from 'handle
        towards the base' that the arm reaches wins. Raises RuntimeError if none does.
        """
        q, err, _ = self.goal_ik(tol)
        if err > tol:
            raise RuntimeError(f"goal unreachable for hammer {self.hammer_spec.name} grasp "
                               f"{self.grasp} (IK error {err:.4f})")
        return q

    def goal_ik(self, tol: float = 1e-3, home: np.ndarray | None = None
                ) -> tuple[np.ndarray, float, float]:
        """(q, IK error, yaw) of the best goal posture found (see :meth:`goal_q`)."""
        seeds = [self.home_q if home is None else home, self._q,
                 np.array([0.0, 0.8, 0.0, -1.2, 0.0, 1.1, 0.0])]
        best: tuple[np.ndarray, float, float] | None = None
        for yaw_deg in (0, 20, -20, 40, -40, 60, -60, 90, -90):
            yaw = math.radians(yaw_deg)
            T_flange = self.goal_pose(yaw) @ inv_T(self._T_flange_tool)
            q, err = self._ik(T_flange, seeds)
            if best is None or err < best[1]:
                best = (q, err, yaw)
            if err <= tol:
                return q, err, yaw
        assert best is not None
        return best

    # ------------------------------------------------------------------ life cycle

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None
        if self.client >= 0:
            with contextlib.suppress(p.error):
                p.disconnect(**self._c)
            self.client = -1

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()


def _T(xyz: Sequence[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = xyz
    return T


def _urdf_radius(urdf: Path, fallback: float = 0.4) -> float:
    """Radius about the root link origin of a sphere holding every visual of a URDF: the
    vertices of its OBJ meshes placed by their origins (``fallback`` for anything else)."""
    import xml.etree.ElementTree as ET

    r = 0.0
    for vis in ET.parse(urdf).getroot().iter("visual"):
        mesh = vis.find("geometry/mesh")
        if mesh is None or not str(mesh.get("filename", "")).endswith(".obj"):
            return fallback
        origin = vis.find("origin")
        attrs = origin.attrib if origin is not None else {}
        xyz = np.array([float(v) for v in attrs.get("xyz", "0 0 0").split()])
        rpy = [float(v) for v in attrs.get("rpy", "0 0 0").split()]
        scale = np.array([float(v) for v in str(mesh.get("scale", "1 1 1")).split()])
        R = np.asarray(p.getMatrixFromQuaternion(p.getQuaternionFromEuler(rpy))).reshape(3, 3)
        verts = [[float(x) for x in line.split()[1:4]]
                 for line in (urdf.parent / str(mesh.get("filename"))).read_text().splitlines()
                 if line.startswith("v ")]
        if verts:
            V = (np.asarray(verts) * scale) @ R.T + xyz
            r = max(r, float(np.max(np.linalg.norm(V, axis=1))))
    return r + 0.005


def _forearm(lean_deg: float = 40.0, centre: float = 0.16) -> np.ndarray:
    """The forearm in the grip frame: behind the fist (-z), leaning towards the handle's butt
    (-x) as a person's does, so that it does not hang over the hammer head."""
    a = math.radians(lean_deg)
    T = np.eye(4)
    T[:3, :3] = rot_axis(np.array([0.0, 1.0, 0.0]), a)
    T[:3, 3] = centre * np.array([-math.sin(a), 0.0, -math.cos(a)])
    return T


def _apply_urdf_textures(scene: Scene, body: int, urdf: Path) -> None:
    """Apply ``<texture filename=...>`` of each link's first textured visual.

    PyBullet's URDF loader does not hand these to the tiny renderer, so they are loaded and
    attached here (one texture per link: the renderer's limit).
    """
    import xml.etree.ElementTree as ET

    root = ET.parse(urdf).getroot()
    names = {p.getBodyInfo(body, **scene._c)[0].decode(): -1}
    for j in range(p.getNumJoints(body, **scene._c)):
        names[p.getJointInfo(body, j, **scene._c)[12].decode()] = j
    for link in root.findall("link"):
        tex = link.find("visual/material/texture")
        if tex is None or link.get("name") not in names:
            continue
        path = (urdf.parent / str(tex.get("filename"))).resolve()
        p.changeVisualShape(body, names[str(link.get("name"))], textureUniqueId=scene._texture(path),
                            rgbaColor=[1, 1, 1, 1], **scene._c)


# ---------------------------------------------------------------------------- render workers


def worker_main(address: str, authkey_hex: str) -> None:
    """Entry of a render worker process (``python -m covgs_sim.scene ADDRESS KEY``)."""
    from multiprocessing.connection import Client

    conn = Client(address, authkey=bytes.fromhex(authkey_hex))
    ctor, cams, shm_names, mask_names = conn.recv()
    scene = Scene(cameras=ctor["rig"], hammer=ctor["hammer"], nail=ctor["nail"], render_workers=0,
                  vary_demonstrator=False)  # the parent's snapshots carry its colours
    # the parent owns the segments: keep this process's tracker from unlinking them at exit
    shms = {n: _attach_untracked(s) for n, s in shm_names.items()}
    mask_shms = {n: _attach_untracked(s) for n, s in mask_names.items() if n in cams}
    bufs = {c.name: np.ndarray((c.height, c.width, 3), np.uint8, buffer=shms[c.name].buf)
            for c in scene.rig.cameras if c.name in cams}
    masks = {c.name: np.ndarray((c.height, c.width), np.bool_, buffer=mask_shms[c.name].buf)
             for c in scene.rig.cameras if c.name in mask_shms}
    by_name = {c.name: c for c in scene.rig.cameras}
    conn.send("ready")
    try:
        while True:
            msg = conn.recv()
            if msg is None:
                break
            scene.apply_snapshot(msg)
            for name in cams:
                scene._render_camera(by_name[name], p.ER_NO_SEGMENTATION_MASK, out=bufs[name],
                                     mask_out=masks.get(name))
            conn.send("done")
    except (EOFError, OSError, KeyboardInterrupt):
        pass
    finally:
        del bufs, masks
        for s in [*shms.values(), *mask_shms.values()]:
            s.close()
        scene.close()


def _attach_untracked(name: str) -> shared_memory.SharedMemory:
    from multiprocessing import resource_tracker

    if sys.version_info >= (3, 13):
        return shared_memory.SharedMemory(name=name, track=False)  # type: ignore[call-arg,unused-ignore]
    shm = shared_memory.SharedMemory(name=name)
    # Python < 3.13 registers attached segments too; the creator alone must unlink
    with contextlib.suppress(Exception):
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    return shm


class RenderPool:
    """Worker processes that each draw some of the cameras into shared memory."""

    def __init__(self, scene: Scene, workers: int) -> None:
        cams = scene.rig.cameras
        workers = max(1, min(workers, len(cams)))
        self._shm = {c.name: shared_memory.SharedMemory(create=True, size=c.width * c.height * 3)
                     for c in cams}
        self.views = {c.name: np.ndarray((c.height, c.width, 3), np.uint8, buffer=self._shm[c.name].buf)
                      for c in cams}
        self._mask_shm = ({c.name: shared_memory.SharedMemory(create=True, size=c.width * c.height)
                           for c in cams} if scene.self_mask else {})
        self.masks = {c.name: np.ndarray((c.height, c.width), np.bool_,
                                         buffer=self._mask_shm[c.name].buf)
                      for c in cams if c.name in self._mask_shm}
        # Workers are plain child processes of this interpreter (not multiprocessing's spawn,
        # which re-imports the caller's main script, nor fork, unsafe with zenoh's threads).
        authkey = secrets.token_bytes(16)
        self._tmp = tempfile.mkdtemp(prefix="covgs-render-")
        address = os.path.join(self._tmp, "sock")
        listener = Listener(address, family="AF_UNIX", authkey=authkey)
        ctor = {"rig": scene.rig, "hammer": str(scene.hammer_spec.source), "nail": scene._ctor["nail"]}
        self._conns: list[Connection] = []
        self._procs: list[subprocess.Popen[bytes]] = []
        names = {c.name: self._shm[c.name].name for c in cams}
        mask_names = {n: m.name for n, m in self._mask_shm.items()}
        try:
            for w in range(workers):
                mine = [c.name for i, c in enumerate(cams) if i % workers == w]
                proc = subprocess.Popen([sys.executable, "-m", "covgs_sim.scene", address, authkey.hex()])
                self._procs.append(proc)
                conn = _accept(listener, proc, timeout=60.0)
                conn.send((ctor, mine, names, mask_names))
                self._conns.append(conn)
            for conn in self._conns:
                if not conn.poll(120) or conn.recv() != "ready":
                    raise RuntimeError("a render worker did not start")
        except BaseException:
            listener.close()
            self.close()
            raise
        listener.close()
        self.busy = False

    def submit(self, snap: dict[str, Any]) -> None:
        if self.busy:
            raise RuntimeError("a render is already in flight")
        for conn in self._conns:
            conn.send(snap)
        self.busy = True

    def poll(self) -> bool:
        return all(conn.poll() for conn in self._conns)

    def collect(self) -> dict[str, np.ndarray]:
        for conn in self._conns:
            if not conn.poll(60):
                raise RuntimeError("a render worker stopped answering")
            conn.recv()
        self.busy = False
        return self.views

    def render(self, snap: dict[str, Any]) -> dict[str, np.ndarray]:
        self.submit(snap)
        return self.collect()

    def close(self) -> None:
        for conn in self._conns:
            with contextlib.suppress(OSError, BrokenPipeError):
                conn.send(None)
        for proc in self._procs:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        shutil.rmtree(getattr(self, "_tmp", ""), ignore_errors=True)
        self._conns, self._procs = [], []
        self.views = {}
        self.masks = {}
        # the views must go before the segments can close
        import gc

        gc.collect()
        for s in [*self._shm.values(), *getattr(self, "_mask_shm", {}).values()]:
            s.close()
            with contextlib.suppress(FileNotFoundError):
                s.unlink()
        self._shm, self._mask_shm = {}, {}


def _accept(listener: Listener, proc: subprocess.Popen[bytes], timeout: float) -> Connection:
    """Accept the worker's connection, failing if the process dies first."""
    import threading

    box: list[Connection] = []
    th = threading.Thread(target=lambda: box.append(listener.accept()), daemon=True)
    th.start()
    deadline = time.monotonic() + timeout
    while th.is_alive():
        th.join(0.05)
        if proc.poll() is not None and not box:
            raise RuntimeError(f"render worker exited with {proc.returncode}")
        if time.monotonic() > deadline:
            raise RuntimeError("render worker did not connect")
    return box[0]


if __name__ == "__main__":
    worker_main(sys.argv[1], sys.argv[2])
