"""The robot file: what the ROS 2 bridge answers on ``covgs/<robot>/describe``.

::

    joints:                         # in the order covgs uses (JointState, JointCommand)
      - {name: shoulder_pan_joint, lower: -3.14, upper: 3.14, max_velocity: 0.5}
    joint_state_rate_hz: 125        # what the ROS driver publishes
    command_ttl_max: 0.5            # seconds; longer command ttls are cut to this
    command_joints: [...]           # optional: the velocity controller's joint order
    cameras:
      - name: front                 # the covgs camera name
        calibration: front.yaml     # OpenCV calibration file, relative to this file
        rate_hz: 30
        T_world_cam: [[1,0,0,0], [0,1,0,0], [0,0,1,0], [0,0,0,1]]   # optional
      - {name: wrist, width: 640, height: 480, K: [[...], [...], [...]], dist: [k1, k2, p1, p2, k3]}

Intrinsics, from a file or inline, are in OpenCV's and ROS's convention (pixel centres at
integer coordinates); the bridge converts them to covgs' pixel-corner convention.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from covgs_camera_bridge.calibration import Calibration, load_calibration, opencv_to_covgs_K
from covgs_shared.keys import check_chunk
from covgs_shared.messages import CameraInfo, RobotDescription


class RobotFileError(ValueError):
    pass


@dataclass
class CameraSpec:
    name: str
    calibration: Calibration
    rate_hz: float
    T_world_cam: np.ndarray | None

    def info(self) -> CameraInfo:
        c = self.calibration
        return CameraInfo(name=self.name, width=c.width, height=c.height,
                          K=opencv_to_covgs_K(c.K), dist=c.dist, T_world_cam=self.T_world_cam,
                          rate_hz=self.rate_hz)


@dataclass
class RobotSpec:
    joint_names: list[str]
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray
    joint_state_rate_hz: float
    command_ttl_max: float
    command_joints: list[str]
    cameras: dict[str, CameraSpec]

    def description(self, robot: str) -> RobotDescription:
        return RobotDescription(
            robot=robot, joint_names=list(self.joint_names), lower=self.lower, upper=self.upper,
            max_velocity=self.max_velocity, cameras=[c.info() for c in self.cameras.values()],
            joint_state_rate_hz=self.joint_state_rate_hz, command_ttl_max=self.command_ttl_max,
            clock="realtime")


def _num(obj: dict[str, Any], key: str, where: str) -> float:
    if key not in obj:
        raise RobotFileError(f"{where}: missing {key!r}")
    try:
        return float(obj[key])
    except (TypeError, ValueError) as e:
        raise RobotFileError(f"{where}: {key} must be a number") from e


def _camera(raw: dict[str, Any], base: Path) -> CameraSpec:
    name = str(raw.get("name", ""))
    where = f"camera {name!r}"
    try:
        check_chunk(name, "camera")
    except ValueError as e:
        raise RobotFileError(str(e)) from e
    if "calibration" in raw:
        calib = load_calibration(base / str(raw["calibration"]))
    else:
        try:
            K = np.asarray(raw["K"], dtype=np.float64)
            dist = np.asarray(raw.get("dist", np.zeros(5)), dtype=np.float64).reshape(-1)
            calib = Calibration(K=K, dist=dist, width=int(raw["width"]),
                                height=int(raw["height"]))
        except (KeyError, TypeError, ValueError) as e:
            raise RobotFileError(f"{where}: needs calibration, or width, height and K") from e
        if K.shape != (3, 3):
            raise RobotFileError(f"{where}: K must be 3x3")
    T = raw.get("T_world_cam")
    T_arr = None if T is None else np.asarray(T, dtype=np.float64)
    if T_arr is not None and T_arr.shape != (4, 4):
        raise RobotFileError(f"{where}: T_world_cam must be 4x4")
    return CameraSpec(name=name, calibration=calib, rate_hz=float(raw.get("rate_hz", 0.0)),
                      T_world_cam=T_arr)


def load_robot_file(path: str | Path) -> RobotSpec:
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise RobotFileError(f"cannot read robot file {path}: {e}") from e
    if not isinstance(raw, dict) or not isinstance(raw.get("joints"), list) or not raw["joints"]:
        raise RobotFileError(f"{path}: needs a non-empty 'joints' list")
    names, lower, upper, vmax = [], [], [], []
    for i, j in enumerate(raw["joints"]):
        if not isinstance(j, dict) or not j.get("name"):
            raise RobotFileError(f"{path}: joint {i} needs a name")
        where = f"{path}: joint {j['name']!r}"
        names.append(str(j["name"]))
        lower.append(_num(j, "lower", where))
        upper.append(_num(j, "upper", where))
        vmax.append(_num(j, "max_velocity", where))
        if lower[-1] > upper[-1] or vmax[-1] <= 0:
            raise RobotFileError(f"{where}: needs lower <= upper and max_velocity > 0")
    if len(set(names)) != len(names):
        raise RobotFileError(f"{path}: duplicate joint names")
    command_joints = [str(n) for n in raw.get("command_joints") or names]
    unknown = set(command_joints) - set(names)
    if unknown or len(set(command_joints)) != len(command_joints):
        raise RobotFileError(f"{path}: command_joints must be distinct joints of 'joints' "
                             f"(unknown: {sorted(unknown)})")
    cameras: dict[str, CameraSpec] = {}
    for c in raw.get("cameras") or []:
        if not isinstance(c, dict):
            raise RobotFileError(f"{path}: each camera is a map")
        cam = _camera(c, path.parent)
        if cam.name in cameras:
            raise RobotFileError(f"{path}: camera {cam.name!r} twice")
        cameras[cam.name] = cam
    return RobotSpec(
        joint_names=names, lower=np.array(lower), upper=np.array(upper),
        max_velocity=np.array(vmax),
        joint_state_rate_hz=_num(raw, "joint_state_rate_hz", str(path)),
        command_ttl_max=float(raw.get("command_ttl_max", 0.5)),
        command_joints=command_joints, cameras=cameras)
