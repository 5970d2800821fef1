"""Message types of the covgs bus. Field lists here are the contract; ``shared/README.md``
documents the same for clients in other languages.

Conventions:
- ``stamp``: float seconds (wall clock for real devices, simulated time in lockstep sims).
- ``seq``: per-publisher counter, starts at 0, increments by one per message.
- Pixel coordinates ``(u, v)``: u to the right, v down, origin at the top-left pixel's corner.
- ``T_world_cam``: 4x4 homogeneous transform taking camera-frame points to the world frame
  (OpenCV camera frame: x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from covgs_shared.wire import Message, register

ENCODINGS = ("rgb8", "bgr8", "mono8", "jpeg")


def pack_mask(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> ``numpy.packbits`` of it, row-major: what ``Image.self_mask`` holds."""
    return np.packbits(np.asarray(mask, bool).reshape(-1))


def unpack_mask(bits: np.ndarray | bytes, width: int, height: int) -> np.ndarray:
    """The inverse of :func:`pack_mask`: (height, width) bool."""
    raw = np.frombuffer(bits, np.uint8) if isinstance(bits, bytes) else np.asarray(bits, np.uint8)
    return np.unpackbits(raw, count=width * height).reshape(height, width).astype(bool)


def _f64(a: Any, shape: tuple[int, ...] | None = None, name: str = "") -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


@register
@dataclass(kw_only=True)
class Image(Message):
    """A camera frame. ``data`` is HxWx3 (rgb8/bgr8), HxW (mono8) or 1-D bytes (jpeg)."""

    SCHEMA = "covgs.Image/1"
    camera: str
    width: int
    height: int
    encoding: str
    data: np.ndarray
    K: np.ndarray  # 3x3 intrinsics, pixels
    T_world_cam: np.ndarray | None = None  # 4x4, when known
    frame_id: int = 0  # the source's frame number (sim step, capture index)
    dist: np.ndarray | None = None  # OpenCV distortion coefficients, when the image is raw
    # the source's episode (a sim reset starts a new one): what a consumer keeps from earlier
    # frames (tracks, votes, a Jacobian) says nothing about a frame of another episode
    episode: int = 0
    # the robot's own body in this image, when the source knows it (a self filter: the
    # simulator's renderer, or a real robot's model and calibration): np.packbits of the
    # (height, width) bool mask, row-major, True on the arm and gripper, never on a held tool
    self_mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {ENCODINGS}, got {self.encoding!r}")
        if self.self_mask is not None:
            self.self_mask = np.asarray(self.self_mask, np.uint8).reshape(-1)
            n_bytes = (self.width * self.height + 7) // 8
            if self.self_mask.shape[0] != n_bytes:
                raise ValueError(f"self_mask must hold {n_bytes} bytes (packed bits of "
                                 f"{self.height}x{self.width}), got {self.self_mask.shape[0]}")
        self.K = _f64(self.K, (3, 3), "K")
        if self.T_world_cam is not None:
            self.T_world_cam = _f64(self.T_world_cam, (4, 4), "T_world_cam")
        if self.encoding != "jpeg":
            channels = 1 if self.encoding == "mono8" else 3
            want = (self.height, self.width) if channels == 1 else (self.height, self.width, 3)
            if tuple(self.data.shape) != want:
                raise ValueError(f"data shape {self.data.shape} != {want} for {self.encoding}")

    pack_mask = staticmethod(pack_mask)

    def self_mask_array(self) -> np.ndarray | None:
        """The robot's own pixels as an (H, W) bool array, or None when not sent."""
        if self.self_mask is None:
            return None
        return unpack_mask(self.self_mask, self.width, self.height)

    def rgb(self) -> np.ndarray:
        """The pixels as an HxWx3 uint8 RGB array (decoding jpeg when needed)."""
        import cv2

        if self.encoding == "rgb8":
            return self.data
        if self.encoding == "bgr8":
            return self.data[..., ::-1]
        if self.encoding == "mono8":
            return np.repeat(self.data[..., None], 3, axis=2)
        bgr = cv2.imdecode(np.asarray(self.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError("jpeg payload does not decode")
        return bgr[..., ::-1]


@register
@dataclass(kw_only=True)
class JointState(Message):
    SCHEMA = "covgs.JointState/1"
    names: list[str]
    positions: np.ndarray
    velocities: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.names)
        self.positions = _f64(self.positions, (n,), "positions")
        self.velocities = _f64(self.velocities, (n,), "velocities")


@register
@dataclass(kw_only=True)
class JointCommand(Message):
    """Joint velocities (rad/s) valid for ``ttl`` seconds after ``stamp``; expired means zero.

    ``names`` may be empty, meaning all joints in the order of the robot's JointState.
    """

    SCHEMA = "covgs.JointCommand/1"
    velocities: np.ndarray
    ttl: float
    names: list[str] = field(default_factory=list)
    source: str = ""

    def __post_init__(self) -> None:
        self.velocities = _f64(self.velocities).reshape(-1)
        if self.names and len(self.names) != self.velocities.shape[0]:
            raise ValueError("names and velocities differ in length")
        if not self.ttl > 0:
            raise ValueError("ttl must be positive")


CONSTRAINT_KINDS = ("point_to_point", "point_to_line", "line_to_line")
KIND_ABBREV = {"point_to_point": "PP", "point_to_line": "PL", "line_to_line": "LL"}  # tables, logs


@dataclass(kw_only=True)
class ConstraintBlock:
    """One constraint's share of a GeometricError.

    ``pixels`` is (k, 2) of the selected features' (u, v) in graph-node order (PP: tool, target;
    PL: point, line a, line b; LL: tool line a, b, target line a, b). ``scores`` is (p,) of the
    top-p instances' selection probabilities, best first.
    """

    name: str
    kind: str
    camera: str
    error: np.ndarray
    pixels: np.ndarray
    scores: np.ndarray

    def __post_init__(self) -> None:
        if self.kind not in CONSTRAINT_KINDS:
            raise ValueError(f"kind must be one of {CONSTRAINT_KINDS}, got {self.kind!r}")
        self.error = _f64(self.error).reshape(-1)
        self.pixels = _f64(self.pixels).reshape(-1, 2)
        self.scores = _f64(self.scores).reshape(-1)


@register
@dataclass(kw_only=True)
class GeometricError(Message):
    """The task error E_t: ``error`` is the concatenation of every block's ``error``."""

    SCHEMA = "covgs.GeometricError/1"
    task: str
    error: np.ndarray
    blocks: list[ConstraintBlock]
    image_seq: int
    image_stamp: float = 0.0
    latency: float = 0.0  # seconds from the image stamp to publication
    source: str = ""  # "learned" | "oracle" | ...
    model: str = ""  # model id when learned
    episode: int = 0  # the images' episode (see Image.episode)

    def __post_init__(self) -> None:
        self.error = _f64(self.error).reshape(-1)

    @staticmethod
    def stack(blocks: list[ConstraintBlock]) -> np.ndarray:
        if not blocks:
            return np.zeros(0)
        return np.concatenate([b.error for b in blocks])


@register
@dataclass(kw_only=True)
class Status(Message):
    """A service's health: ``state`` is free text such as ``ready``, ``running``, ``error``."""

    SCHEMA = "covgs.Status/1"
    service: str
    instance: str
    state: str
    detail: str = ""
    counters: dict[str, float] = field(default_factory=dict)


@register
@dataclass(kw_only=True)
class Truth(Message):
    """Ground truth from the simulator. For evaluation only: nothing that acts may read it.

    ``points_world``: name (``hammer.face_center``, ``hammer.head_axis.from``...) -> (3,) metres.
    ``points_px``: camera -> name -> (3,) of (u, v, depth in metres along the optical axis).
    ``radii``: name -> metres (the region that counts as that keypoint).
    """

    SCHEMA = "covgs.Truth/1"
    points_world: dict[str, np.ndarray]
    points_px: dict[str, dict[str, np.ndarray]]
    radii: dict[str, float] = field(default_factory=dict)
    T_world_tool: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_world_target: np.ndarray = field(default_factory=lambda: np.eye(4))
    hammer: str = ""
    frame_id: int = 0
    episode: int = 0  # the scene's reset count (see Image.episode)


#: SETTLED: the controller stopped short of its tolerance at its best iterate (a spent budget,
#: a quiet stall) and commands zero until the next episode; CONVERGED is within the tolerance
CONTROLLER_PHASES = ("IDLE", "EXPLORE", "SERVO", "CONVERGED", "SETTLED", "HOLD", "FAULT")


@register
@dataclass(kw_only=True)
class ControllerState(Message):
    SCHEMA = "covgs.ControllerState/1"
    phase: str
    error_norm: float = float("nan")
    condition: float = float("nan")
    detail: str = ""
    error_seq: int = -1

    def __post_init__(self) -> None:
        if self.phase not in CONTROLLER_PHASES:
            raise ValueError(f"phase must be one of {CONTROLLER_PHASES}")


@register
@dataclass(kw_only=True)
class EmergencyStop(Message):
    """Latching e-stop: ``engaged=True`` stops the arm until a message with False clears it."""

    SCHEMA = "covgs.EmergencyStop/1"
    engaged: bool
    reason: str = ""


JOB_STATES = ("PENDING", "RUNNING", "SUCCEEDED", "FAILED", "STOPPED")


@register
@dataclass(kw_only=True)
class JobStatus(Message):
    SCHEMA = "covgs.JobStatus/1"
    job_id: str
    status: str
    message: str = ""
    task: str = ""
    step: int = 0
    total: int = 0
    artifact: str = ""  # path or URL of the model when SUCCEEDED

    def __post_init__(self) -> None:
        if self.status not in JOB_STATES:
            raise ValueError(f"status must be one of {JOB_STATES}")


@dataclass(kw_only=True)
class CameraInfo:
    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    T_world_cam: np.ndarray | None = None
    rate_hz: float = 0.0


@register
@dataclass(kw_only=True)
class RobotDescription(Message):
    """Answer of ``covgs/<robot>/describe``: what a robot bridge offers."""

    SCHEMA = "covgs.RobotDescription/1"
    robot: str
    joint_names: list[str]
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray
    cameras: list[CameraInfo]
    joint_state_rate_hz: float = 0.0
    command_ttl_max: float = 1.0
    clock: str = "realtime"  # realtime | lockstep


def message_types() -> list[type[Message]]:
    return [
        c
        for c in globals().values()
        if isinstance(c, type) and issubclass(c, Message) and c is not Message
    ]

