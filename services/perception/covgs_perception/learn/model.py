"""The inference API: a trained task model that selects constraints on camera images.

::

    model = load_model("hammering.pt")
    blocks = model.select({"cam0": rgb0, "cam1": rgb1}, top_p=1)   # list[ConstraintBlock]

One block per camera per constraint, camera-major (cameras in sorted order, constraints in
task-file order), like :meth:`covgs_shared.task.TaskSpec.truth_blocks`. ``pixels`` are the
top-1 instance's features in graph-node order (lines listed down the image), ``error`` its psi,
``scores`` the top-p selection probabilities. A camera image with too few features for any
instance gives a block whose error and pixels are NaN and whose scores are empty.

A model with ``use_motion`` keeps each camera's previous image: give the images' ``stamp``
(seconds) to :meth:`TaskModel.select` so that the features' speeds are right at any frame
rate; without one, calls are taken as :data:`~covgs_perception.learn.features.MOTION_DT`
apart. A stamp that goes back, or one more than ``MOTION_MAX_GAP`` after the previous image,
starts the camera afresh (every feature still), as does :meth:`TaskModel.reset_motion`.

With ``ModelConfig.stick > 0`` the previous frame's choice is followed too: the features are
tracked back into the camera's previous image, the ones that were the last choice's nodes
(within ``stick_radius``) form that instance again, its tool part and its target part join
their roles' candidate parts, and every candidate gets ``stick`` logits per role whose part
it shares with it. A new instance then wins only when it scores that much better: the
selection stops flipping between near-ties (ConAcc), while a choice that cannot be followed
(lost, occluded) is made afresh. The tool's part holds only once it has moved
``stick_moved`` pixels from where it was chosen: a choice made while the arm stands still (a
trial's first frames) rests on appearance alone.

With ``ModelConfig.vote > 0`` (default 0.8) what a block carries is not this frame's top-1 but
the choice picked most often over the last frames (:mod:`covgs_perception.learn.temporal`),
followed into this frame by the motion of the features around it.
"""

from __future__ import annotations

import dataclasses
import pickle
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import torch
from covgs_shared import geometry
from covgs_shared.messages import ConstraintBlock
from covgs_shared.task import ConstraintSpec, TaskSpec

from covgs_perception.learn import blobs, edges, graphs, stereo
from covgs_perception.learn.features import (
    MOTION_DT,
    FeatureExtractor,
    Features,
    desc_bits,
    line_image,
    motion_feature,
    positions_before,
)
from covgs_perception.learn.nn import EnsembleFunction, PruneSizes, TaskFunction
from covgs_perception.learn.stereo import CameraModel
from covgs_perception.learn.temporal import VoteFilter, feature_flow

FORMAT = "covgs-task-model/1"
MOTION_MAX_GAP = 1.0  # seconds: an older previous image says nothing about the motion now


@dataclass
class ModelConfig:
    """Architecture and run-time pruning of a task model (part of TrainConfig)."""

    hidden: int = 32
    z_dim: int = 16
    mp_steps: int = 2
    patch_size: int = 16
    context: int = 0  # a node input: the context patch, the square this many times the patch's
    # width around the keypoint at 1 / context resolution (0: none; FeatureExtractor)
    context_pool: int = 1  # the node encoder averages the context patch over this many pixels
    # square before its CNN (nn.NodeEncoder)
    use_desc: bool = True
    use_coords: bool = True
    run_keypoints: int = 200
    run_nodes: int = 24
    run_line_nodes: int = 48  # top nodes per line role: a pair of them makes a line, and the
    # head's two ends are rarely both among the top 24 (LL validation: 24% -> 28% of frames)
    run_lines: int = 32
    # graphs encoded per constraint, those of the best part-score sums (None: every pairing of
    # the pruned parts, up to 32 x 32). Validation Acc was identical in every cell with 128,
    # and within 1.6 points even with 64 or 32: the encoder's cost is per instance
    run_instances: int | None = 128
    min_line_length: float = 12.0
    # run time: the tool's lines at least this long (pixels; 0: min_line_length). The nail's
    # line is two corners some 26 px apart, so the length that keeps the head's short
    # diagonals out (their direction is the pixels' noise) cannot apply to both roles. With
    # 24 on session 44's default: LL Acc C 49.6 -> 53.8%, D 70.7 -> 77.7%, A and B within
    # 0.5 points; not measured in the trials (README)
    tool_min_line_length: float = 0.0
    grid: tuple[int, int] | None = None  # ORB quota per tile (columns, rows); None: global
    fine_grid: bool = False  # and one corner per tile of the grid halved (FeatureExtractor)
    use_motion: bool = False  # a node input: how fast the feature moves (needs image history)
    line_pixels: bool = False  # the line scorer reads the image along each line (nn.LineScorer)
    # run time: the previous frame's choice, followed into this frame, gets this many logits
    # per role (tool part, target part) on top of its score; 0 selects every frame afresh.
    # Off by default: 2 raised ConAcc on the validation videos, but with it the end-to-end
    # lockstep trial's error did not fall (tests/e2e; not understood yet)
    stick: float = 0.0
    stick_radius: float = 6.0  # px in a 640 x 480 view: "the same feature as before"
    stick_moved: float = 3.0  # px in a 640 x 480 view the tool's part must have moved from
    # where it was chosen before it holds (the target's holds at once: it does not move)
    # run time: send the most frequent recent choice, not this frame's (temporal.VoteFilter):
    # the share of its votes a past pick keeps per frame, in [0, 1); 0 sends every frame's own.
    # 0.8 raised ConAcc in every cell of the evaluation at the same Acc (perception README)
    vote: float = 0.8
    vote_radius: float = 8.0  # px in a 640 x 480 view: a pick within it is the same choice
    # run time, in [0, 1): a voted choice's pixels are this share the followed ones and the
    # rest the new pick's (temporal.VoteFilter ``smooth``): the same choice is another keypoint
    # of the same part from frame to frame, and near the goal those jumps are most of the
    # error. 0: each frame's pick as it is
    vote_smooth: float = 0.0
    # run time, in [0, 1) (with vote and target_vote on): a tool line's voted choice is turned
    # about its midpoint to the blend of its direction and that of the line sent the frame
    # before, followed into this frame by the features' motion, with this share the latter's
    # (temporal.blend_direction): a smoothing of the direction over time. Why: the wrong tool
    # lines are mostly diagonals across the head's side, off the axis one way or the other
    # from frame to frame, and the mode of the votes sends one of them whole. On since
    # session 34 (Table III's grasps on one model: 5 -> 10 of 40; perception README). 0: off
    vote_turn: float = 0.8
    # run time, > 0: the tool's part and the target's part of the picks are voted on each on
    # their own, the target's with this share kept per frame and its choices held where they
    # were picked (a target stands still before a fixed camera); 0: the whole instance is one
    # vote, followed by the features' motion. Slow (0.95: a choice held for long gives way after 14
    # frames of another) because a target that the hammer covers at the nail is lost for a
    # while and found again: in learned trials the target's part near the nail was right more
    # often than with 0.8 (README, session 14)
    target_vote: float = 0.95
    # run time, > 0 (with target_vote on): while the tool's voted part is within this many px
    # (640 x 480 view) of the target's, the target's votes are held: the frames in which the
    # hammer covers the nail are the ones whose target picks are wrong (session 14), and the
    # choice made before it came near stands. 0: off. A model file made before it existed
    # gets this default. With 40 the validation videos' Acc rose in 5 of 6 cells (B's LL
    # 79.7 -> 84.8%, C's 42.1 -> 49.4%) and the target's part near the nail in learned trials
    # was right more often (README, session 15)
    target_hold: float = 40.0
    # run time, >= 0 (with target_hold on): the hold waits until the tool's voted part has been
    # at least this many times target_hold from the target's choice in the episode, i.e. until
    # the hammer has come near. A tool choice that starts out wrong on the nail would
    # otherwise hold the target's first, unsettled choice from the third frame on, far from
    # the nail (6 of D's 10 Table III trials in session 15). 0: hold at once.
    target_hold_arm: float = 0.0
    # run time, > 0: no features on the robot's own body where the source sends its self mask
    # (Image.self_mask): the demonstrations show a hand, never the robot, and the scorer took
    # the robot's grey flange and orange links for a head (hammer A, C: half and a third of the
    # wrong tool choices on an evaluation video lay on the robot). 0: the mask is ignored
    self_mask: float = 1.0
    # run time, >= 0: each line-to-line tool line is scored down by this many logits times
    # min((d / couple_radius)^2, 9), d the distance (px, 640 x 480 view) from this frame's
    # point-to-point tool pick to the line's segment. Why: the tool lines the training labels
    # lie along the goal axis within label_axis_len_px of the goal point at a
    # demonstration's end, where the tool point sits on that goal point; the tool is rigid,
    # so the right tool line lies near the right tool point in every frame (on the head, by
    # the face), and the ones far from it lie on the robot, the handle or the background.
    # Needs a point-to-point constraint before the line's in the task. With stereo on, LL Acc
    # on the evaluation videos A 5.0 -> 17.9, C 36.3 -> 52.7% (B -1.6, D -0.7 points), the
    # line right more often in the trials (perception README, session 27). 0: off
    couple: float = 1.0
    couple_radius: float = 32.0  # px, 640 x 480 view; capped at three times it (about a head)
    # run time, > 0 with two calibrated views (select_views; the service, from the images' K
    # and T_world_cam): each constraint's picks in the two images are chosen together, the
    # pair of the best scores whose points lie on each other's epipolar lines, with this
    # sigma (px, 640 x 480 view) of a point's epipolar distance (learn.stereo). The right
    # point-to-point instance is among a view's top 16 in 77-100% of the evaluation frames
    # and its top-1 in 37-84%; a right pair's points are 3-5 px from each other's lines, a
    # wrong pair's 18-45 px. On the evaluation videos PP Acc rose in 3 of 4 cells by 6-8
    # points (perception README, session 26). 0: each view on its own
    stereo: float = 5.0
    stereo_line: float = 0.0  # the same for a line's endpoints (silhouette corners: looser)
    stereo_top: int = 16  # the candidates of each view the pair is chosen among
    # run time, >= 0: the chosen line-to-line tool line's direction refined to the image's
    # edges within this many px (640 x 480 view) of it (learn.edges): a wrong top-1 tool
    # line is mostly a short segment near the face whose corners do not lie along the head,
    # and the head's long edges pass right by it. It turns about its midpoint to the edges'
    # dominant orientation within line_snap_window degrees of its own, unless that lies
    # within line_snap_keep of it. The target's line is left alone (the nail's head rim pulls
    # an edge fit off its axis, session 26). With 15, LL Acc on the evaluation videos rose in
    # every cell (A 17.9 -> 28.4, B 73.4 -> 78.2, C 52.7 -> 63.2, D 66.8 -> 73.6%) and the
    # trials did not (Table III 7 -> 5 of 40; perception README, session 28). 0: off
    line_snap: float = 0.0
    line_snap_window: float = 45.0
    line_snap_keep: float = 5.0
    # run time, >= 0: the chosen line-to-line target line turned about its midpoint to the
    # mean orientation of the image's edges within this many px (640 x 480 view) of it and
    # within target_snap_window degrees of its own (learn.edges.mean_edge_direction). Why:
    # the nail is short in the image (26 px) and its line's keypoints are ORB corners of its
    # head's rim and its shaft's side, so the line sent leans 4-6 degrees off the nail's axis
    # in a view, held for a whole trial, and the controller makes the head parallel to it
    # (session 35: near the nail B's tool line was 0.6-3 degrees off in the worse view, the
    # target's 6, the head 6-10 degrees off in 3D). The mean, not session 28's histogram peak:
    # a thin shaft's staircase fills 1-degree bins unevenly. Worked out once per target
    # choice, in the image it was first sent in: the hammer may lie over the nail later. On
    # since session 35 (40 paired trials of B, C and D: the median final angle 9.5 -> 7.0
    # degrees, B's 7.3 -> 1.4; successes 13 -> 14; perception README). 0: off
    target_snap: float = 3.0
    target_snap_window: float = 20.0
    # run time, >= 0: the chosen point-to-point target point moved to the centre of the
    # strongest blob within this many px (640 x 480 view) of it (learn.blobs.blob_centre).
    # Why: its keypoint is an ORB corner of the nail head's rim, 4.6 px off the top in one
    # view and 7.5 px the other way in the other, so the point the face is driven to lies
    # 15 mm from the nail's top in 3-D, most of B's 20 mm face radius (session 36: on the
    # evaluation videos within 3 px of the top in 4-15% of frames, with 8 px in 88-99%).
    # Worked out once per target choice, like target_snap. 0: off
    target_centre: float = 0.0


#: ModelConfig fields that only steer the selection at run time (members may differ in them)
RUN_TIME = ("run_keypoints", "run_nodes", "run_line_nodes", "run_lines", "run_instances",
            "min_line_length", "tool_min_line_length", "stick", "stick_radius", "stick_moved",
            "vote", "vote_radius",
            "vote_smooth", "vote_turn", "target_vote", "target_hold", "target_hold_arm",
            "self_mask", "couple", "couple_radius", "stereo", "stereo_line", "stereo_top",
            "line_snap", "line_snap_window", "line_snap_keep", "target_snap",
            "target_snap_window", "target_centre")


def run_time_config(cfg: ModelConfig, **values: Any) -> ModelConfig:
    """A copy of ``cfg`` with fields of :data:`RUN_TIME` changed; values may be strings (from
    a command line). Raises ValueError naming the bad field; ``cfg`` is left as it was."""
    new = dataclasses.replace(cfg)
    for key, value in values.items():
        if key not in RUN_TIME:
            raise ValueError(f"{key!r} is not a run-time setting; those are {list(RUN_TIME)}")
        if key == "run_instances" and value in (None, "none", "None"):
            new.run_instances = None
            continue
        kind = type(getattr(ModelConfig(), key))  # run_instances' default is an int too
        try:
            v = kind(value)
        except (TypeError, ValueError):
            raise ValueError(f"{key} must be a number, got {value!r}") from None
        if v < 0 or (kind is int and v < 1):
            raise ValueError(f"{key} must be {'>= 0' if kind is float else '>= 1'}, got {value!r}")
        if key in ("vote", "target_vote") and v >= 1:
            raise ValueError(f"{key} must be < 1 (the share of its votes a pick keeps), "
                             f"got {value!r}")
        if key in ("vote_smooth", "vote_turn") and v >= 1:
            raise ValueError(f"{key} must be < 1 (the followed share), got {value!r}")
        if key in ("vote_radius", "couple_radius") and v <= 0:
            raise ValueError(f"{key} must be > 0, got {value!r}")
        if key in ("line_snap_window", "target_snap_window") and not 0 < v < 90:
            raise ValueError(f"{key} must be in (0, 90) degrees, got {value!r}")
        setattr(new, key, v)
    return new


def parse_settings(items: list[str]) -> dict[str, str]:
    """``KEY=VALUE`` strings (command-line ``--set``) -> {key: value} for
    :meth:`TaskModel.set_run_time`. Raises ValueError on an item without ``=``."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set wants KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


@dataclass
class _Pick:
    """The last choice of one constraint on one camera: where its nodes are (k, 2) pixels,
    where they were when it was chosen (k, 2) and the farthest each has been from there (k,).
    (The net distance, not the path: a still feature's jitter does not add up to motion.)"""

    xy: np.ndarray
    origin: np.ndarray
    moved: np.ndarray


@dataclass
class Selection:
    """The top-p instances of one constraint on one camera image.

    Shapes: inst (p, k) feature indices; pixels (p, k, 2); probs (p,); z (p, d);
    error (p, dim); n_candidates the number of instances scored.
    """

    constraint: ConstraintSpec
    camera: str
    inst: np.ndarray
    pixels: np.ndarray
    probs: np.ndarray
    z: np.ndarray
    error: np.ndarray
    n_candidates: int

    def block(self) -> ConstraintBlock:
        c = self.constraint
        k = graphs.structure(c.kind).n_nodes
        if len(self.inst) == 0:
            return ConstraintBlock(name=c.name, kind=c.kind, camera=self.camera,
                                   error=np.full(c.dim, np.nan), pixels=np.full((k, 2), np.nan),
                                   scores=np.zeros(0))
        return ConstraintBlock(name=c.name, kind=c.kind, camera=self.camera, error=self.error[0],
                               pixels=self.pixels[0], scores=self.probs)


@dataclass
class _View:
    """One camera's image as the scorers take it, and the choices made on it so far."""

    feats: Features
    camera: str
    images: Any  # the patches as the node encoders take them (prepare_patches)
    bits: torch.Tensor
    coords: torch.Tensor
    motion: torch.Tensor
    image: torch.Tensor | None  # the line scorer's image (line_pixels)
    out: list[Selection] = field(default_factory=list)
    picks: list[_Pick | None] = field(default_factory=list)
    tool_point: np.ndarray | None = None  # (2,) this view's point-to-point tool pick


@dataclass
class _Ranked:
    """One constraint's candidates in one view. inst (n, k); probs (n,); z (n, d)."""

    inst: np.ndarray
    probs: torch.Tensor
    z: torch.Tensor
    followed: tuple[np.ndarray, _Pick] | None
    n_candidates: int


def build_functions(task: TaskSpec, cfg: ModelConfig, members: int = 1) -> torch.nn.ModuleList:
    """One task function per constraint (an :class:`EnsembleFunction` of ``members``)."""
    def one(kind: str) -> TaskFunction:
        return TaskFunction(kind, cfg.hidden, cfg.z_dim, cfg.mp_steps, cfg.use_desc,
                            cfg.use_coords, cfg.use_motion, cfg.line_pixels, cfg.context > 0,
                            cfg.context_pool)

    if members < 1:
        raise ValueError("members must be >= 1")
    return torch.nn.ModuleList([
        one(c.kind) if members == 1 else EnsembleFunction([one(c.kind) for _ in range(members)])
        for c in task.constraints
    ])


def ensemble(models: list[TaskModel]) -> TaskModel:
    """The mean of models of one task and architecture (trained with other seeds or data),
    with the first one's run-time settings. A single model is returned as it is."""
    if len(models) == 1:
        return models[0]
    first = models[0]
    arch = {k: v for k, v in vars(first.cfg).items() if k not in RUN_TIME}
    for m in models[1:]:
        if m.task != first.task or {k: v for k, v in vars(m.cfg).items()
                                    if k not in RUN_TIME} != arch:
            raise ValueError("an ensemble needs models of one task and architecture")
    fns = torch.nn.ModuleList([
        EnsembleFunction([f for m in models for f in _members(m._fns[i])])
        for i in range(len(first.task.constraints))])
    info = new_info({"members": [m.info.get("model_id") for m in models],
                     "metrics": first.info.get("metrics", {})})
    if "config" in first.info:
        info["config"] = first.info["config"]  # the first part's, as the metrics
    for key in ("datasets", "dataset_names", "objects"):  # what the parts learned from
        seen = list(dict.fromkeys(x for m in models for x in m.info.get(key, [])))
        if seen:
            info[key] = seen
    return TaskModel(first.task, dataclasses.replace(first.cfg), fns, info)


def _members(fn: TaskFunction) -> list[TaskFunction]:
    return list(fn.member_functions()) if isinstance(fn, EnsembleFunction) else [fn]


def line_image_tensor(small: np.ndarray) -> torch.Tensor:
    """A :func:`~covgs_perception.learn.features.line_image` as the network reads it:
    (h, w, 3) uint8 -> (3, h, w) float32 in [-0.5, 0.5] (the patches' scaling)."""
    # a prepared video's images are mapped read-only (data.npz_member), which torch refuses
    # to wrap without a warning: copied then, as a strided one is
    small = np.require(small, requirements=["C", "W"])
    return torch.from_numpy(small).permute(2, 0, 1).float() / 255.0 - 0.5


def feature_tensors(feats: Features
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    return (torch.from_numpy(feats.patches), torch.from_numpy(desc_bits(feats.desc)),
            torch.from_numpy(feats.coords()), torch.from_numpy(feats.motion_or_zero()))


class TaskModel:
    """A task's functions T_k, one per constraint, with their feature extractor."""

    def __init__(self, task: TaskSpec, cfg: ModelConfig, functions: torch.nn.ModuleList,
                 info: dict[str, Any] | None = None) -> None:
        self.task = task
        self.cfg = cfg
        self.functions = functions.eval()
        self._fns: list[TaskFunction] = [cast(TaskFunction, f) for f in functions]
        self.info: dict[str, Any] = dict(info or {})
        self._pool: ThreadPoolExecutor | None = None
        self._configure()

    def _configure(self) -> None:
        cfg = self.cfg
        self.extractor = self.new_extractor()
        self._extractors: dict[str, FeatureExtractor] = {"": self.extractor}
        self.sizes = PruneSizes(nodes=cfg.run_nodes, line_nodes=cfg.run_line_nodes,
                                lines=cfg.run_lines, min_line_length=cfg.min_line_length,
                                tool_min_line_length=cfg.tool_min_line_length,
                                instances=cfg.run_instances)
        self._previous: dict[str, tuple[float | None, np.ndarray]] = {}
        self._picks: dict[str, list[_Pick | None]] = {}  # camera -> last choice per constraint
        # (camera, constraint) or, voting by part, (camera, constraint, part) -> filter
        self._votes: dict[tuple[str, int] | tuple[str, int, int], VoteFilter] = {}
        # the target filters whose tool has been far from them this episode (target_hold_arm)
        self._hold_armed: set[tuple[str, int] | tuple[str, int, int]] = set()
        self._F: tuple[Any, np.ndarray] | None = None  # (the cameras, F_right_left)
        # (camera, constraint) -> (the target part as chosen, as refined) (target_snap for a
        # line, target_centre for a point)
        self._target_snaps: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}

    def set_run_time(self, **values: Any) -> None:
        """Change fields of :data:`RUN_TIME` (the pruning sizes, ``stick``...) of a loaded model
        (:func:`run_time_config`); the image history starts afresh."""
        self.cfg = run_time_config(self.cfg, **values)
        self._configure()

    def new_extractor(self) -> FeatureExtractor:
        """The feature extractor of this model's run time (``run_keypoints``, its ORB grid)."""
        cfg = self.cfg
        return FeatureExtractor(cfg.run_keypoints, cfg.patch_size,
                                grid=tuple(cfg.grid) if cfg.grid else None, fine=cfg.fine_grid,
                                context=cfg.context)

    @property
    def keeps_history(self) -> bool:
        return self.cfg.use_motion or self.cfg.stick > 0 or self.cfg.vote > 0

    def features(self, image: np.ndarray, camera: str = "", stamp: float | None = None,
                 self_mask: np.ndarray | None = None) -> Features:
        """The image's features; with image history (``use_motion`` or ``stick``) also where
        they were in the camera's previous image (which this call then replaces) and, with
        ``use_motion``, how fast they move. ``self_mask`` (H, W) bool: the robot's own pixels,
        where no feature is taken (with ``self_mask`` on; the demonstrations show no robot,
        and the trained scorer mistook its grey flange and orange links for a hammer's head)."""
        if camera not in self._extractors:  # one each: the cameras run in parallel threads
            self._extractors[camera] = self.new_extractor()
        feats = self._extractors[camera](
            image, self_mask if self.cfg.self_mask > 0 else None)
        if self.cfg.line_pixels:
            feats.line_image = line_image(np.asarray(image))
        gray = None
        if self.cfg.line_snap > 0 or self.cfg.target_snap > 0 or self.cfg.target_centre > 0:
            gray = feats.gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
        if not self.keeps_history:
            return feats
        if gray is None:
            gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
        prev = self._previous.get(camera)
        self._previous[camera] = (stamp, gray)
        if self.cfg.use_motion:
            feats.motion = np.zeros(len(feats), np.float32)
        dt = (MOTION_DT if prev is None or stamp is None or prev[0] is None
              else stamp - prev[0])
        if prev is None or prev[1].shape != gray.shape or not 0 < dt <= MOTION_MAX_GAP:
            self._picks.pop(camera, None)  # the previous choice says nothing about this image
            return feats
        feats.xy_before = positions_before(prev[1], gray, feats.xy)
        if self.cfg.use_motion:
            disp = np.linalg.norm(feats.xy_before - feats.xy, axis=1)
            feats.motion = motion_feature(disp, dt, feats.size)
        return feats

    def reset_motion(self) -> None:
        """Forget every camera's previous image and choices (a new video or trial)."""
        self._previous.clear()
        self._picks.clear()
        self._votes.clear()
        self._hold_armed.clear()
        self._target_snaps.clear()

    def _followed(self, feats: Features, camera: str, index: int, kind: str
                  ) -> tuple[np.ndarray, _Pick] | None:
        """The previous choice of constraint ``index`` on ``camera`` in this image: for each of
        its nodes the feature whose position before lies nearest to it, within
        ``stick_radius``, and the follow-up :class:`_Pick` (in the same node order); None
        when a node has none (the choice is lost), or when there is no previous choice.
        -> (k,) feature indices (a line's endpoints in index order), its pick."""
        picks = self._picks.get(camera)
        pick = None if picks is None else picks[index]
        if self.cfg.stick <= 0 or pick is None or feats.xy_before is None or not len(feats):
            return None
        before = np.where(np.isfinite(feats.xy_before), feats.xy_before, np.inf)
        d = np.linalg.norm(before[None, :, :] - pick.xy[:, None, :], axis=-1)  # (k, N)
        nearest = d.argmin(axis=1)
        radius = self.cfg.stick_radius * _px_scale(feats)
        if (d[np.arange(len(nearest)), nearest] > radius).any() \
                or len(set(nearest.tolist())) < len(nearest):
            return None
        xy = feats.xy[nearest].astype(np.float32)
        moved = np.maximum(pick.moved, np.linalg.norm(xy - pick.origin, axis=-1))
        now = _Pick(xy, pick.origin.copy(), moved.astype(np.float32))
        inst = nearest.astype(np.int64)
        for g in graphs.structure(kind).groups:
            if len(g) == 2:  # a line's endpoints in index order, its pick's nodes with them
                idx = np.asarray(g)[np.argsort(inst[list(g)], kind="stable")]
                inst[list(g)] = inst[idx]
                for a in (now.xy, now.origin, now.moved):
                    a[list(g)] = a[idx]
        return inst, now

    def _voted(self, feats: Features, camera: str, index: int, pick: np.ndarray | None,
               groups: tuple[tuple[int, ...], ...]) -> np.ndarray | None:
        """With ``vote`` on: this frame's top-1 ``pick`` (k, 2) of constraint ``index`` into the
        camera's :class:`~covgs_perception.learn.temporal.VoteFilter`, its output (k, 2) out
        (followed between frames by the features' own motion, within twice ``vote_radius``).
        With ``target_vote`` on, each of the ``groups`` (the tool's part, the target's part) has
        a filter of its own. None with ``vote`` off, or when a part has no choice."""
        if self.cfg.vote <= 0:
            return None
        radius = self.cfg.vote_radius * _px_scale(feats)
        flow = None if feats.xy_before is None else feature_flow(feats.xy, feats.xy_before,
                                                                  2.0 * radius)
        k = sum(len(g) for g in groups)
        # (key, nodes, decay, followed by the flow): the whole instance, or each part
        parts: list[tuple[tuple[str, int] | tuple[str, int, int], list[int], float, bool]] = (
            [((camera, index), list(range(k)), self.cfg.vote, True)]
            if self.cfg.target_vote <= 0 else
            # a target's choices stand still: the flow around it, once the tool is near, is the
            # tool's motion, and following it would drag the target's choice along with the tool
            [((camera, index, 0), list(groups[0]), self.cfg.vote, True),
             ((camera, index, 1), list(groups[1]), self.cfg.target_vote, False)])
        out = np.full((k, 2), np.nan)
        tool: np.ndarray | None = None
        for key, nodes, decay, follow in parts:
            vf = self._votes.get(key)
            if vf is None:
                tool_line = len(key) == 3 and key[2] == 0 and len(nodes) == 2
                vf = self._votes[key] = VoteFilter(
                    decay, radius, follow=follow, smooth=self.cfg.vote_smooth,
                    turn=self.cfg.vote_turn if tool_line else 0.0)
            hold = False
            if flow is None:
                self._hold_armed.discard(key)
            if len(key) == 3 and key[2] == 1 and self.cfg.target_hold > 0:
                held = vf.current
                if tool is not None and held is not None:
                    gap = float(np.linalg.norm(tool[:, None, :] - held[None, :, :], axis=-1).min())
                    near = self.cfg.target_hold * _px_scale(feats)
                    if gap >= self.cfg.target_hold_arm * near:
                        self._hold_armed.add(key)
                    hold = gap < near and key in self._hold_armed
            # each sees each frame
            part = vf.update(None if pick is None else pick[nodes], flow, hold=hold)
            if len(key) == 3 and key[2] == 0:
                tool = part
            if part is not None:
                out[nodes] = part
        return out if np.isfinite(out).all() else None

    @torch.inference_mode()
    def select_features(self, feats: Features, camera: str = "", top_p: int = 1,
                        exhaustive: bool = False, sizes: PruneSizes | None = None
                        ) -> list[Selection]:
        """Selection on already extracted features: one :class:`Selection` per constraint."""
        v = self._view(feats, camera)
        for ci in range(len(self.task.constraints)):
            self._choose(v, ci, self._rank(v, ci, exhaustive, sizes), top_p)
        self._keep(v)
        return v.out

    def select_views(self, feats: dict[str, Features], cameras: dict[str, CameraModel],
                     top_p: int = 1) -> dict[str, list[Selection]]:
        """Selection on two calibrated views at once: with ``stereo`` (points) or
        ``stereo_line`` (lines) on, each constraint's picks in the two images are the pair
        most likely by both views' scores and their epipolar distance
        (:mod:`covgs_perception.learn.stereo`); with both off, or fewer or more than two
        views, or a view without its camera model, each view on its own
        (:meth:`select_features`). -> camera -> one Selection per constraint."""
        cams = sorted(feats)
        F = self._stereo_geometry(cams, cameras)
        if F is None:
            return {cam: self.select_features(feats[cam], cam, top_p) for cam in cams}
        views = [self._view(feats[cam], cam) for cam in cams]
        for ci in range(len(self.task.constraints)):
            if self._pool is None:
                ranked = [self._rank(v, ci) for v in views]
            else:  # the scorers in parallel as the features were (select_with_z)
                ranked = list(self._pool.map(lambda v, ci=ci: self._rank(v, ci), views))
            firsts = self._stereo_pick(views, ranked, ci, F, [cameras[c] for c in cams])
            for v, r, first in zip(views, ranked, firsts, strict=True):
                self._choose(v, ci, r, top_p, first)
        for v in views:
            self._keep(v)
        return {v.camera: v.out for v in views}

    # -- the stages of a selection: a view's inputs, a constraint's ranking, its choice
    def _view(self, feats: Features, camera: str) -> _View:
        patches, bits, coords, motion = feature_tensors(feats)
        image = None
        if self.cfg.line_pixels:
            if feats.line_image is None:
                raise ValueError("this model's line scorer reads the image: use features() "
                                 "(or set Features.line_image)")
            image = line_image_tensor(feats.line_image)
        # one architecture for every constraint (build_functions): one conversion of the patches
        images = self._fns[0].prepare_patches(patches) if len(self._fns) else patches
        return _View(feats, camera, images, bits, coords, motion, image)

    @torch.inference_mode()  # its own: it may run in a pool's thread
    def _rank(self, v: _View, ci: int, exhaustive: bool = False,
              sizes: PruneSizes | None = None) -> _Ranked | None:
        """Constraint ``ci``'s candidates in view ``v`` and their selection probabilities;
        None when the image has no instance."""
        c, fn, feats = self.task.constraints[ci], self._fns[ci], v.feats
        h0, ns = fn.node_inputs(v.images, v.bits, v.coords, v.motion)
        followed = self._followed(feats, v.camera, ci, c.kind)
        follow = None if followed is None else followed[0]
        if exhaustive:
            cand = fn.exhaustive(h0, v.coords, ns, feats.xy, self.cfg.min_line_length, v.image,
                                 self.cfg.tool_min_line_length)
            if follow is not None:
                cand = fn.with_instances(h0, v.coords, ns, cand, follow[None], v.image)
        else:
            cand = fn.candidates(h0, v.coords, ns, feats.xy, sizes or self.sizes, keep=follow,
                                 image=v.image)
        b, z = fn.score(h0, v.coords, cand)
        if len(b) == 0:
            return None
        groups = fn.struct.groups
        if followed is not None:
            follow, pick = followed
            shared = graphs.shared_roles(cand.inst, follow, groups).astype(np.float32)
            # the tool's part (role 0) holds only once it has been seen to move
            if pick.moved[list(groups[0])].max() < self.cfg.stick_moved * _px_scale(feats):
                shared[:, 0] = 0.0
            b = b + self.cfg.stick * torch.from_numpy(shared.sum(axis=1))
        if self.cfg.couple > 0 and c.kind == "line_to_line" and v.tool_point is not None:
            tool_xy = feats.xy[cand.inst[:, list(groups[0])]]
            gap = geometry.point_to_segment_distance(v.tool_point, tool_xy[:, 0], tool_xy[:, 1])
            radius = self.cfg.couple_radius * _px_scale(feats)
            penalty = np.minimum((gap / radius) ** 2, 9.0)
            b = b - self.cfg.couple * torch.from_numpy(penalty.astype(np.float32))
        return _Ranked(cand.inst, torch.softmax(b, dim=0), z, followed, len(b))

    def _choose(self, v: _View, ci: int, r: _Ranked | None, top_p: int,
                first: int | None = None) -> None:
        """Constraint ``ci``'s choice in view ``v``: its top ``top_p`` candidates (with
        ``first``, that candidate first), voted over time; appended to the view."""
        c, fn, feats = self.task.constraints[ci], self._fns[ci], v.feats
        groups = fn.struct.groups
        if r is None:
            self._voted(feats, v.camera, ci, None, groups)
            k, d = fn.struct.n_nodes, self.cfg.z_dim
            v.out.append(Selection(c, v.camera, np.zeros((0, k), np.int64), np.zeros((0, k, 2)),
                                   np.zeros(0), np.zeros((0, d)), np.zeros((0, c.dim)), 0))
            v.picks.append(None)
            return
        top = torch.topk(r.probs, min(top_p, len(r.probs))).indices.numpy()
        if first is not None and first != top[0]:
            top = np.concatenate([[first], top[top != first]])[:len(top)]
        inst = r.inst[top]
        px = graphs.orient_lines(feats.xy[inst], c.kind)
        voted = self._voted(feats, v.camera, ci, px[0], groups)
        if voted is not None:
            px = px.copy()
            px[0] = voted
        if self.cfg.line_snap > 0 and c.kind == "line_to_line" and feats.gray is not None:
            tool = list(groups[0])
            px = px.copy()
            px[0, tool[0]], px[0, tool[1]] = edges.snap_line(
                feats.gray, px[0, tool[0]], px[0, tool[1]],
                self.cfg.line_snap * _px_scale(feats), self.cfg.line_snap_window,
                self.cfg.line_snap_keep)
            px = graphs.orient_lines(px, c.kind)  # a turned line may now point up the image
        refine = {"line_to_line": self.cfg.target_snap,
                  "point_to_point": self.cfg.target_centre}.get(c.kind, 0.0)
        if refine > 0 and feats.gray is not None:
            target = list(groups[1])
            px = px.copy()
            px[0, target] = self._target_refined(feats.gray, _px_scale(feats), v.camera, ci,
                                                 px[0, target])
            px = graphs.orient_lines(px, c.kind)  # a turned line may now point up the image
        if c.kind == "point_to_point" and v.tool_point is None:
            v.tool_point = px[0, groups[0][0]]
        v.out.append(Selection(c, v.camera, inst, px, r.probs[top].numpy().astype(np.float64),
                               r.z[top].numpy(), c.error(px), r.n_candidates))
        v.picks.append(_next_pick(feats.xy[inst[0]], inst[0], r.followed, groups))

    def _target_refined(self, gray: np.ndarray, px_scale: float, camera: str, index: int,
                        part: np.ndarray) -> np.ndarray:
        """Constraint ``index``'s target ``part`` refined to the image: a line's ends (2, 2)
        turned to the edges around it (``target_snap``), a point (1, 2) moved to its blob's
        centre (``target_centre``); from the image in which this choice was first sent: a
        target stands still, and in later frames the hammer may lie over it. -> its shape."""
        key = (camera, index)
        was = self._target_snaps.get(key)
        if was is not None and was[0].shape == part.shape and np.allclose(was[0], part,
                                                                           atol=0.5):
            return was[1]
        if len(part) == 1:
            out = blobs.blob_centre(gray, part[0], self.cfg.target_centre * px_scale,
                                    [s * px_scale for s in blobs.SIGMAS_PX])[None]
        else:
            a, b = edges.snap_line(gray, part[0], part[1], self.cfg.target_snap * px_scale,
                                   self.cfg.target_snap_window, 0.0, mean=True)
            out = np.stack([a, b])
        self._target_snaps[key] = (np.array(part, np.float64), out)
        return out

    def _keep(self, v: _View) -> None:
        if self.keeps_history:
            self._picks[v.camera] = v.picks

    # -- stereo
    def _stereo_geometry(self, cams: list[str], cameras: dict[str, CameraModel]
                         ) -> np.ndarray | None:
        """F_right_left of the two views (sorted names: the first is "left"), or None when
        the stereo choice is off or cannot be made."""
        if (self.cfg.stereo <= 0 and self.cfg.stereo_line <= 0) or len(cams) != 2 \
                or any(c not in cameras for c in cams):
            return None
        key = tuple((c, cameras[c].K.tobytes(), cameras[c].T_world_cam.tobytes()) for c in cams)
        if self._F is None or self._F[0] != key:
            self._F = (key, stereo.fundamental(cameras[cams[0]], cameras[cams[1]]))
        return self._F[1]

    def _stereo_pick(self, views: list[_View], ranked: list[_Ranked | None], ci: int,
                     F: np.ndarray, cams: list[CameraModel]) -> list[int | None]:
        """The candidates of the two views chosen together (indices into their rankings);
        None each when a view has none or no primitive of the constraint takes part."""
        if any(r is None for r in ranked):
            return [None, None]
        c, groups = self.task.constraints[ci], self._fns[ci].struct.groups
        scale = _px_scale(views[0].feats)
        sigmas = [scale * (self.cfg.stereo if len(g) == 1 else self.cfg.stereo_line)
                  for g in groups]
        if not any(s > 0 for s in sigmas):
            return [None, None]
        tops, pxs, probs = [], [], []
        for v, r, cam in zip(views, ranked, cams, strict=True):
            assert r is not None
            top = torch.topk(r.probs, min(self.cfg.stereo_top, len(r.probs))).indices.numpy()
            tops.append(top)
            pxs.append(stereo.undistort(cam, graphs.orient_lines(v.feats.xy[r.inst[top]],
                                                                 c.kind)))
            probs.append(r.probs[top].numpy())
        D = stereo.pair_distance(F, pxs[0], pxs[1], groups, sigmas)
        i, j = stereo.joint_pick(probs[0], probs[1], D)
        return [int(tops[0][i]), int(tops[1][j])]

    def select_with_z(self, images: dict[str, np.ndarray], top_p: int = 1,
                      stamp: float | None = None,
                      self_masks: dict[str, np.ndarray] | None = None,
                      cameras: dict[str, CameraModel] | None = None) -> list[Selection]:
        """Selections (with the top instances' embeddings z) per camera, camera-major.
        ``self_masks``: camera -> (H, W) bool, the robot's own pixels (:meth:`features`).
        ``cameras``: camera -> its calibration, for the two views' joint choice
        (``stereo``; :meth:`select_views`)."""
        masks = self_masks or {}
        cams = sorted(images)
        if cameras and self._stereo_geometry(cams, cameras) is not None:
            feats = dict(zip(cams, self._camera_pool(len(cams)).map(
                lambda cam: self.features(np.asarray(images[cam]), cam, stamp, masks.get(cam)),
                cams), strict=True))
            chosen = self.select_views(feats, cameras, top_p)
            return [s for cam in cams for s in chosen[cam]]

        def one(cam: str) -> list[Selection]:
            return self.select_features(
                self.features(np.asarray(images[cam]), cam, stamp, masks.get(cam)), cam, top_p)

        if len(cams) < 2:
            return [s for cam in cams for s in one(cam)]
        return [s for sel in self._camera_pool(len(cams)).map(one, cams) for s in sel]

    def _camera_pool(self, n: int) -> ThreadPoolExecutor:
        """The threads the cameras run in: OpenCV and torch release the GIL, and each camera
        has its own extractor and history (about 1.6x faster for two cameras on 2 cores)."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix="covgs-camera")
        return self._pool

    def select(self, images: dict[str, np.ndarray], top_p: int = 1,
               stamp: float | None = None,
               self_masks: dict[str, np.ndarray] | None = None,
               cameras: dict[str, CameraModel] | None = None) -> list[ConstraintBlock]:
        """One :class:`ConstraintBlock` per camera per constraint (see the module doc)."""
        return [s.block() for s in self.select_with_z(images, top_p, stamp, self_masks, cameras)]

    @property
    def n_members(self) -> int:
        """Ensemble members per constraint (1: a single model)."""
        return len(_members(self._fns[0])) if self._fns else 0

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        constraints = [[c.form, c.tool, c.target] for c in self.task.constraints]
        members = self.n_members
        blob = {"format": FORMAT, "task": self.task.name, "constraints": constraints,
                "model_config": vars(self.cfg), "members": members,
                "state": self.functions.state_dict(), "info": self.info}
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save(blob, tmp)
        tmp.replace(path)
        return path


def _next_pick(xy: np.ndarray, inst: np.ndarray, followed: tuple[np.ndarray, _Pick] | None,
               groups: tuple[tuple[int, ...], ...]) -> _Pick:
    """The pick of the chosen instance ``inst`` (k,) at ``xy`` (k, 2): a role's part that is
    the followed one keeps its origin and motion, a new part starts from here."""
    xy = np.asarray(xy, np.float32)
    pick = _Pick(xy, xy.copy(), np.zeros(len(xy), np.float32))
    if followed is not None:
        follow, before = followed
        for g in groups:
            if (inst[list(g)] == follow[list(g)]).all():
                pick.origin[list(g)] = before.origin[list(g)]
                pick.moved[list(g)] = before.moved[list(g)]
    return pick


def _px_scale(feats: Features) -> float:
    """Pixels of this image per pixel of a 640 x 480 view of the scene."""
    return float(np.hypot(*feats.size)) / 800.0


def new_info(extra: dict[str, Any] | None = None) -> dict[str, Any]:
    return {"model_id": uuid.uuid4().hex[:12], "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            **(extra or {})}


def load_model(path: str | Path) -> TaskModel:
    """A model file written by :func:`covgs_perception.learn.train.train`."""
    try:
        blob = torch.load(Path(path), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, EOFError, RuntimeError) as e:  # not a torch file at all
        raise ValueError(f"{path} is not a covgs task model (torch.load: "
                         f"{type(e).__name__})") from e
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ValueError(f"{path} is not a covgs task model ({FORMAT})")
    cfg = ModelConfig(**blob["model_config"])
    task = TaskSpec(str(blob["task"]), tuple(ConstraintSpec(*c) for c in blob["constraints"]))
    fns = build_functions(task, cfg, int(blob.get("members", 1)))
    fns.load_state_dict(blob["state"])
    return TaskModel(task, cfg, fns, blob.get("info", {}))
