"""Training of a task model: CoVGS-IL (Algorithm 1 of the paper).

Cycle of ``n1 + n2`` steps, repeated until ``steps``:

1. ``n1`` steps of the frame-order objective (VGS-IL, :func:`objectives.order_loss`, with the
   consistency term) on the model ``theta``;
2. copy ``theta`` to the clone ``theta_sim``; ``n2`` steps of the similarity objective across
   objects (:func:`objectives.similarity_loss`) on the clone;
3. momentum blend ``theta <- beta * theta + (1 - beta) * theta_sim``.

Each step also trains the part scorers on their own: the same order objective on the
distribution ``softmax(part scores)`` over the step's candidates, so that the scores the
run-time pruning ranks by are good without the graph encoder's help.

Candidates in training are the pruned instances plus random exploration nodes and lines, so
that instances the current scorers rank low are still seen (and the N^4 enumeration never
happens). Deterministic for a seed: every random draw comes from one numpy generator whose
state the checkpoints keep.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from covgs_shared.task import ConstraintSpec, TaskSpec, load_task

from covgs_perception.learn import data, graphs, mining, objectives
from covgs_perception.learn.features import desc_bits, motion_feature
from covgs_perception.learn.model import (
    ModelConfig,
    TaskModel,
    build_functions,
    ensemble,
    line_image_tensor,
    load_model,
    new_info,
)
from covgs_perception.learn.nn import Candidates, PruneSizes, TaskFunction, combine_parts


class TrainingStopped(Exception):
    """Raised by :func:`train` when ``callbacks.should_stop()`` said so (checkpoint saved)."""


@dataclass
class TrainCallbacks:
    on_progress: Callable[[int, int], None] | None = None
    on_metric: Callable[[str, float, int], None] | None = None
    on_log: Callable[[str], None] | None = None
    should_stop: Callable[[], bool] | None = None


@dataclass
class TrainResult:
    model_path: Path
    metrics: dict[str, float]
    steps: int
    seconds: float
    curves_path: Path | None = None


GRID_QUOTA = 4  # keypoints per ORB tile at least (TrainConfig.grid_for)
TARGETS = ("agreement", "per_frame")
LINE_NODE_MODES = ("off", "unlined", "always")  # TrainConfig.label_line_nodes
LR_SCHEDULES = ("constant", "cosine")  # TrainConfig.lr_schedule
WEIGHT_AVERAGES = ("off", "uniform", "ema")  # TrainConfig.weight_average


@dataclass
class TrainConfig:
    """Everything a training run depends on (stored in the model file)."""

    task: str = "hammering"
    seed: int = 0
    steps: int = 600  # optimisation steps in all, order and similarity steps together
    n1: int = 20  # order steps per cycle
    n2: int = 5  # similarity steps per cycle (on the clone)
    beta: float = 0.9  # momentum blend theta <- beta theta + (1 - beta) theta_sim
    alpha: float = 0.997  # demonstrator's confidence
    tau: float = 0.05  # temperature of the orderness comparison
    lr: float = 2e-3
    sim_lr: float = 1e-3
    lr_schedule: str = "constant"  # "cosine": both learning rates fall along half a cosine to
    # lr_final of their value at the last step (lr_factor); "constant": as given throughout.
    # Cosine fit the training labels better (LL top-1 positive 0.60 -> 0.70) and lost on the
    # validation videos in both seed pairs: mean LL 47.6 -> 41.3% and 50.2 -> 36.1% (README)
    lr_final: float = 0.05
    weight_average: str = "off"  # the model written is the average of its weights over the
    # steps from average_from on (average_weights): "uniform" their mean (stochastic weight
    # averaging), "ema" an exponential moving average with average_decay; "off": the last
    # step's. The training itself is the same either way, so a run compares with its own.
    # "uniform" from 0.5, validation against the same runs' last weights, seeds 0+1 and 2+3:
    # A's LL 20.5 -> 8.4% and 23.9 -> 4.2%, mean LL 52.5 -> 47.3% and 50.6 -> 43.3%, PP
    # within 1 point (README)
    average_from: float = 0.5  # share of the steps after which the average starts
    average_decay: float = 0.98  # "ema": the weight of the average so far at each step
    weight_decay: float = 1e-5
    batch_frames: int = 8  # order steps: frames per step (pairs of neighbours)
    sim_batch_frames: int = 8  # similarity steps: frames per step, across objects
    max_keypoints: int = 800  # per training frame
    patch_size: int = 16
    context: int = 3  # a node input: the 48 px square around each feature at 1 / 3 resolution
    # (ModelConfig.context; 0: off): where the handle is tells the striking end of a head from
    # the other. Validation, seeds 0+1: PP 53.3 -> 62.5%, LL 36.0 -> 36.6% (README)
    context_pool: int = 2  # ModelConfig.context_pool: its CNN sees it at 1 / 6 resolution
    frame_stride: int = 4  # every 4th frame: 5 per second of a 20 fps demonstration
    track_delta: int = 2
    hidden: int = 32
    z_dim: int = 16
    mp_steps: int = 2
    use_desc: bool = True
    use_coords: bool = True
    train_nodes: int = 12
    explore_nodes: int = 12
    train_lines: int = 12
    explore_lines: int = 12
    run_keypoints: int = 800
    run_nodes: int = 24
    run_line_nodes: int = 48  # ModelConfig.run_line_nodes
    run_lines: int = 32
    run_instances: int = 128  # ModelConfig.run_instances
    min_line_length: float = 12.0
    target_temp: float = 0.1  # T of the selection's free energy (objectives.order_loss)
    goal_margin: float = 1.0  # end errors under this many error scales count as met
    lambda_goal: float = 1.0
    lambda_rest: float = 0.5
    lambda_cons: float = 0.1
    lambda_part: float = 1.0
    lambda_var: float = 1.0
    lambda_move: float = 1.0  # the tool's features move in a demonstration
    mine: int = 24  # order steps: candidates added per frame from the demonstration's signals
    train_until: float = 0.8  # order steps use frames in this first share of each video
    grad_clip: float = 5.0
    clip_each: bool = True  # clip each constraint's gradient norm on its own (train._clip).
    # Validation, two seed pairs with the label_* defaults below: LL 27.4 -> 36.0% and 30.3
    # -> 27.8%, PP 54.8 -> 53.3% and 55.4 -> 54.4%
    targets: str = "agreement"  # what the order steps' cross-entropy is trained towards:
    # "agreement" the answer the demonstrations agree on (learn.mining), "per_frame" the
    # softmax of each frame's own instance costs (objectives.order_loss)
    lambda_node: float = 1.0  # agreement: the node and line scorers' own cross-entropy
    pos_per_role: int = 8  # agreement: positive parts per role added to a frame's candidates
    train_keypoints: int = 640  # agreement: features of a frame per order step, every
    # labelled one and a random rest (0: all, about 1000). With the context patch, all of them
    # took 16.6 min from an empty cache; 640 take 1.35x less per member, validation seeds 0+1
    # PP 62.5 -> 60.7%, LL 36.6 -> 37.4% (a subset of 320 varied more with the seed)
    prep_workers: int = 2  # processes that prepare dataset folders (1: in this process)
    ensemble: int = 4  # members trained with seeds seed, seed + 1, ...; the model is their
    # mean (EnsembleFunction): runs differ much from seed to seed, their mean less. Four
    # against two, Table III's grasps: 5 and 4 successes of 40 (sessions 19, 20) against 1,
    # the trial frames' LL choice right on B 57 -> 70-76%. Since session 20 they train in
    # 12.4 min from an empty cache on 2 cores and select at 23-38 frames per second
    # (median 30) at N = 200 with ORB (README)
    ensemble_workers: int = 2  # processes that train the members (one thread each)
    label_min_speed: float = 1.0  # agreement: tool labels only where the tool moves this
    # fast (px per 0.1 s in 640 x 480, MiningConfig.tool_min_speed; 0: at any speed). The
    # PP tool labels were 84% right at any speed, 99% with 1.0 (README)
    label_spread_px: float = 8.0  # agreement: PP tool labels also on the features this near
    # a labelled one that move with it (MiningConfig.tool_spread_px, given for 640 x 480; 0:
    # off). On the demonstrations' truth: 1.5-3.3x as many of the face's features labelled,
    # 95-99% of them right (README)
    label_axis_len_px: float = 60.0  # agreement: how far up the goal axis the LL tool labels
    # reach (MiningConfig.axis_len_px, given for 640 x 480): about a head's length. With 120,
    # A's tool-line labels were 36% right and C's 62%; with 60, 96% and 93% (README)
    label_outline: bool = True  # agreement: the goal axis from the tool's outline at the end
    # of each demonstration (MiningConfig.outline; needs line_pixels' line images, else and
    # with False: from pairs of tracked corners). With 4 demonstrations a hammer the corners'
    # axis came out up to 38 degrees off, the outline's within 1.3 (session 42, README)
    tool_frame_share: float = 0.0  # agreement: this share of each order step's frame pairs is
    # drawn from the frames with a tool label of any kind (PP tool, LL tool line or its
    # unpaired ends), an object picked uniformly first (_draw_refs); the rest uniformly from all
    # frames. Hammer A's tool is labelled in a third of its frames, its tool line in 4%
    # (README); 0: every pair uniformly from all frames. With 0.5, validation, seeds 0+1 and
    # 2+3: mean PP 74.9 -> 70.4% and 71.5 -> 70.9%, LL 52.5 -> 52.7% and 50.6 -> 47.2%, A's LL
    # 20.5 -> 27.7% and 23.9 -> 8.5%: no gain beyond the seed noise (README)
    label_line_nodes: str = "always"  # agreement: the tool's features that end on the goal
    # axis, unpaired (FrameLabels.tool_line_nodes), as more positives of the line role's node
    # scorer: "off", "unlined" (in frames without a tool-line label) or "always". On the
    # demonstrations' truth, frames with them A 35% (3.8% with a line label), C 73% (43%),
    # 82% and 97% of them on the head. Validation, two seed pairs against "off": A's LL
    # 9.6 -> 24.6% and 1.6 -> 9.7%, mean LL over A-C 47.9 -> 47.6% and 39.8 -> 50.2% (README)
    label_ignore_px: float = 0.0  # agreement: the unlabelled features within this of a PP
    # tool label that move with it (MiningConfig.tool_ignore_px, given for 640 x 480) are left
    # out of the tool's cross-entropy, not counted as its negatives; 0: off. With 12 (session
    # 46, one training): PP Acc A 43.5 -> 52.4%, C 77.2 -> 82.9%, D 75.9 -> 81.4%, B 87.8 ->
    # 86.9%, but Table III 13 -> 7 of 40 through the line, which it does not touch (README)
    mining_scale: float | None = None  # agreement: the mining's pixel lengths (given for
    # 640 x 480) times this; None: from the image size (the simulator's view at any resolution)
    orb_grid: list[int] | None = field(default_factory=lambda: [16, 12])  # [columns, rows]:
    # an ORB keypoint quota per image tile (None: the strongest corners of the whole image)
    use_motion: bool = True  # a node input: how fast the feature moves (demonstrations: the
    # flow to t + track_delta; at run time: back to the camera's previous image)
    line_pixels: bool = True  # the line scorer also reads the image along each line
    # (nn.LineScorer; the demonstrations' kept frames then keep a half-size copy each). The
    # selected LL tool line was right in 13% of validation frames without, 21% with (README)
    augment_patches: bool = False  # training: each patch turned by a random multiple of 90
    # degrees and mirrored at random (the demonstrations show the hammer in fewer orientations
    # than the robot's videos do). Validation, seeds 0+1: PP 51.7 -> 48.4%, LL 28.1 -> 29.8%
    # (A's PP up 8 points, B's and C's down 9): not a win, so off
    orb_fine: bool = True  # and the best corner of each half-size tile (FeatureExtractor.fine):
    # a nail-axis line then exists among the features of 96-100% of robot frames, 24-52% without
    checkpoint_every: int = 100
    threads: int = 1  # torch threads: 2 threads on 2 shared busy cores run 10x slower
    cache_dir: str | None = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise ValueError(f"TrainConfig.{name} {what} (got {getattr(self, name)!r})")

        for name in ("steps", "n1", "batch_frames", "sim_batch_frames", "max_keypoints",
                     "frame_stride", "track_delta", "hidden", "z_dim", "mp_steps",
                     "train_nodes", "train_lines", "run_keypoints", "run_nodes", "run_line_nodes",
                     "run_lines", "run_instances", "checkpoint_every", "threads"):
            need(isinstance(getattr(self, name), int) and getattr(self, name) >= 1, name,
                 "must be an integer >= 1")
        for name in ("n2", "explore_nodes", "explore_lines", "seed", "mine"):
            need(isinstance(getattr(self, name), int) and getattr(self, name) >= 0, name,
                 "must be an integer >= 0")
        need(0.0 < self.beta < 1.0, "beta", "must be in (0, 1)")
        need(0.5 <= self.alpha <= 1.0, "alpha", "must be in [0.5, 1]")
        for name in ("tau", "lr", "sim_lr", "grad_clip", "min_line_length", "target_temp"):
            need(getattr(self, name) > 0, name, "must be positive")
        for name in ("weight_decay", "goal_margin", "lambda_goal", "lambda_rest", "lambda_cons",
                     "lambda_part", "lambda_var"):
            need(getattr(self, name) >= 0, name, "must be >= 0")
        need(self.patch_size >= 4 and self.patch_size % 2 == 0, "patch_size",
             "must be even and >= 4")
        need(isinstance(self.context, int) and (self.context == 0 or self.context >= 2),
             "context", "must be 0 (off) or an integer scale >= 2")
        need(isinstance(self.context_pool, int) and self.context_pool >= 1
             and self.patch_size % self.context_pool == 0, "context_pool",
             "must be an integer >= 1 that divides patch_size")
        need(self.batch_frames % 2 == 0, "batch_frames", "must be even (pairs of neighbours)")
        need(self.run_keypoints >= self.run_nodes, "run_keypoints", "must be >= run_nodes")
        need(isinstance(self.task, str) and bool(self.task), "task", "must name a task")
        need(self.orb_grid is None or (len(self.orb_grid) == 2 and min(self.orb_grid) >= 1),
             "orb_grid", "must be None or [columns, rows] of positive integers")
        need(0.0 < self.train_until <= 1.0, "train_until", "must be in (0, 1]")
        need(self.lambda_move >= 0, "lambda_move", "must be >= 0")
        need(self.targets in TARGETS, "targets", f"must be one of {', '.join(TARGETS)}")
        need(self.lambda_node >= 0, "lambda_node", "must be >= 0")
        need(isinstance(self.ensemble, int) and self.ensemble >= 1, "ensemble",
             "must be an integer >= 1")
        need(isinstance(self.ensemble_workers, int) and self.ensemble_workers >= 1,
             "ensemble_workers", "must be an integer >= 1")
        need(isinstance(self.prep_workers, int) and self.prep_workers >= 1, "prep_workers",
             "must be an integer >= 1")
        need(self.label_min_speed >= 0, "label_min_speed", "must be >= 0")
        need(0.0 <= self.tool_frame_share <= 1.0, "tool_frame_share", "must be in [0, 1]")
        need(self.label_spread_px >= 0, "label_spread_px", "must be >= 0")
        need(self.label_ignore_px >= 0, "label_ignore_px", "must be >= 0")
        need(self.label_axis_len_px > 0, "label_axis_len_px", "must be positive")
        need(self.lr_schedule in LR_SCHEDULES, "lr_schedule", f"must be one of {LR_SCHEDULES}")
        need(0.0 <= self.lr_final <= 1.0, "lr_final", "must be in [0, 1]")
        need(self.weight_average in WEIGHT_AVERAGES, "weight_average",
             f"must be one of {', '.join(WEIGHT_AVERAGES)}")
        need(0.0 <= self.average_from < 1.0, "average_from", "must be in [0, 1)")
        need(0.0 < self.average_decay < 1.0, "average_decay", "must be in (0, 1)")
        need(self.label_line_nodes in LINE_NODE_MODES, "label_line_nodes",
             f"must be one of {', '.join(LINE_NODE_MODES)}")
        need(self.mining_scale is None or self.mining_scale > 0, "mining_scale",
             "must be None or positive")
        need(isinstance(self.pos_per_role, int) and self.pos_per_role >= 1, "pos_per_role",
             "must be an integer >= 1")
        need(isinstance(self.train_keypoints, int) and self.train_keypoints >= 0,
             "train_keypoints", "must be an integer >= 0")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown TrainConfig keys: {', '.join(unknown)}")
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def model_config(self) -> ModelConfig:
        return ModelConfig(
            hidden=self.hidden, z_dim=self.z_dim, mp_steps=self.mp_steps,
            patch_size=self.patch_size, use_desc=self.use_desc, use_coords=self.use_coords,
            run_keypoints=self.run_keypoints, run_nodes=self.run_nodes,
            run_line_nodes=self.run_line_nodes, run_lines=self.run_lines,
            run_instances=self.run_instances, min_line_length=self.min_line_length,
            grid=self.grid_for(self.run_keypoints), fine_grid=self.orb_fine,
            use_motion=self.use_motion, line_pixels=self.line_pixels, context=self.context,
            context_pool=self.context_pool)

    def prep_config(self) -> data.PrepConfig:
        return data.PrepConfig(self.max_keypoints, self.patch_size, self.frame_stride,
                               self.track_delta, self.grid_for(self.max_keypoints), self.orb_fine,
                               line_images=self.line_pixels, context=self.context)

    def grid_for(self, n: int) -> tuple[int, int] | None:
        """``orb_grid`` coarsened so that every tile keeps at least ``GRID_QUOTA`` of ``n``
        keypoints (a tile's quota of one or two would take a small object's second corner
        from it): [16, 12] stays 16 x 12 at 800 keypoints, 12 x 9 at 400, 4 x 3 at 48."""
        if not self.orb_grid:
            return None
        gx, gy = int(self.orb_grid[0]), int(self.orb_grid[1])
        f = min(1.0, float(np.sqrt(n / (GRID_QUOTA * gx * gy))))
        return max(1, round(gx * f)), max(1, round(gy * f))


# --------------------------------------------------------------------------- batches

@dataclass
class _FrameRef:
    video: int
    t: int


@dataclass
class _Pool:
    """Every usable training frame, and which videos show which object."""

    videos: list[data.PreparedVideo]
    refs: list[_FrameRef] = field(default_factory=list)
    by_object: dict[str, list[int]] = field(default_factory=dict)
    until: float = 1.0  # frames in this first share of each video (the end is still: no order)
    goals: dict[str, mining.Goal] = field(default_factory=dict)  # agreement targets only
    min_line_length: float = 12.0
    mining_cfg: mining.MiningConfig = field(default_factory=mining.MiningConfig)
    line_nodes: str = "always"  # which tool_line_nodes to keep (TrainConfig.label_line_nodes)
    _labels: dict[tuple[int, int], mining.FrameLabels] = field(default_factory=dict)
    _tool_refs: dict[str, np.ndarray] | None = None

    def labels(self, ref: _FrameRef) -> mining.FrameLabels | None:
        v = self.videos[ref.video]
        goal = self.goals.get(v.camera)
        if goal is None:
            return None
        key = (ref.video, ref.t)
        if key not in self._labels:
            lab = mining.frame_labels(v, ref.t, goal, self.min_line_length, self.mining_cfg)
            if self.line_nodes == "off" or (self.line_nodes == "unlined" and len(lab.tool_lines)):
                lab = dataclasses.replace(lab, tool_line_nodes=np.zeros(0, np.int64))
            self._labels[key] = lab
        return self._labels[key]

    def tool_refs(self) -> dict[str, np.ndarray]:
        """Per object, the indices into ``refs`` of the frames with a tool label of any kind
        (objects without any are left out). Labels every frame once, on the first call."""
        if self._tool_refs is None:
            out: dict[str, list[int]] = {}
            for i, ref in enumerate(self.refs):
                lab = self.labels(ref)
                if lab is not None and (len(lab.tool) or len(lab.tool_lines)
                                        or len(lab.tool_line_nodes)):
                    out.setdefault(self.videos[ref.video].hammer, []).append(i)
            self._tool_refs = {k: np.asarray(v) for k, v in sorted(out.items())}
        return self._tool_refs

    def __post_init__(self) -> None:
        for vi, v in enumerate(self.videos):
            for t in range(v.n_frames - 1):  # a frame with a next kept frame for consistency
                if t and v.frame[t] > self.until * v.length:
                    break
                if v.count[t] >= 4 and v.count[t + 1] >= 4:
                    self.by_object.setdefault(v.hammer, []).append(len(self.refs))
                    self.refs.append(_FrameRef(vi, t))
        if not self.refs:
            raise ValueError("no usable training frames (every frame has fewer than 4 features)")


def training_pool(config: TrainConfig, videos: list[data.PreparedVideo]) -> _Pool:
    """The training frames of prepared demonstration videos and, with ``targets="agreement"``,
    what the demonstrations agree on (the mining's lengths scaled to the images)."""
    goals: dict[str, mining.Goal] = {}
    mcfg_px = mining.MiningConfig()
    if config.targets == "agreement":
        f = (config.mining_scale if config.mining_scale is not None
             else mining.scale_for(videos[0].size))
        mcfg_px = dataclasses.replace(
            mining.MiningConfig(tool_spread_px=config.label_spread_px,
                                tool_ignore_px=config.label_ignore_px,
                                axis_len_px=config.label_axis_len_px,
                                outline=config.label_outline).scaled(f),
            tool_min_speed=config.label_min_speed)
        goals = mining.find_goals(videos, mcfg_px)
    return _Pool(videos, until=config.train_until, goals=goals,
                 min_line_length=config.min_line_length, mining_cfg=mcfg_px,
                 line_nodes=config.label_line_nodes)


def _frame_inputs(v: data.PreparedVideo, t: int, keep: np.ndarray | None = None
                  ) -> dict[str, Any]:
    """The model's inputs of kept frame ``t`` (all its features, or those of ``keep``)."""
    c = int(v.count[t])
    idx = np.arange(c) if keep is None else keep
    xy = v.xy[t, idx]
    w, h = v.size
    coords = (xy / np.array([w, h], np.float32) * 2.0 - 1.0).astype(np.float32)
    disp = np.linalg.norm(v.xy_next[t, idx] - xy, axis=1)
    motion = motion_feature(np.where(v.ok_next[t, idx], disp, np.nan), v.dt_next, v.size)
    return {
        "patches": torch.from_numpy(np.ascontiguousarray(v.patches[t, idx])),
        "bits": torch.from_numpy(desc_bits(v.desc[t, idx])),
        "coords": torch.from_numpy(coords), "motion": torch.from_numpy(motion),
        "xy": xy.astype(np.float64),
        "xy_next": v.xy_next[t, idx].astype(np.float64), "ok_next": v.ok_next[t, idx],
        "xy_final": v.xy_final[t, idx].astype(np.float64), "ok_final": v.ok_final[t, idx],
        "size": v.size,
        "image": None if v.line_images is None else line_image_tensor(v.line_images[t]),
    }


def augment_patches(patches: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """Each patch (N, P, P, 3) under a random one of the 8 symmetries of the square."""
    k = rng.integers(0, 4, len(patches))
    flip = rng.random(len(patches)) < 0.5
    out = patches.clone()
    for turns in range(4):
        for mirrored in (False, True):
            sel = np.nonzero((k == turns) & (flip == mirrored))[0]
            if not len(sel) or (turns == 0 and not mirrored):
                continue
            x = torch.rot90(patches[torch.as_tensor(sel)], turns, dims=(1, 2))
            out[torch.as_tensor(sel)] = torch.flip(x, dims=(2,)) if mirrored else x
    return out


def _subsample(v: data.PreparedVideo, t: int, labels: mining.FrameLabels | None, n: int,
               rng: np.random.Generator) -> tuple[np.ndarray | None, mining.FrameLabels | None]:
    """A random ``n`` of the frame's features, every labelled one among them, and the labels
    in the subset's indices; (None, labels) when the frame has at most ``n`` features. Each
    step then costs a fraction of the full frame, and sees its negatives in turn."""
    c = int(v.count[t])
    if n <= 0 or c <= n:
        return None, labels
    must = np.zeros(c, bool)
    if labels is not None:
        for a in (labels.tool, labels.target, labels.tool_lines, labels.target_lines,
                  labels.tool_line_nodes):
            must[np.asarray(a, np.int64).reshape(-1)] = True
    rest = np.where(~must)[0]
    extra = rng.choice(rest, max(0, min(len(rest), n - int(must.sum()))), replace=False)
    keep = np.sort(np.concatenate([np.where(must)[0], extra])).astype(np.int64)
    if labels is None:
        return keep, None
    where = np.full(c, -1, np.int64)
    where[keep] = np.arange(len(keep))
    ignore = where[labels.tool_ignore]  # need not be kept: -1 where left out
    return keep, mining.FrameLabels(where[labels.tool], where[labels.target],
                                    np.sort(where[labels.tool_lines], axis=1),
                                    np.sort(where[labels.target_lines], axis=1),
                                    where[labels.tool_line_nodes], ignore[ignore >= 0])


def mine_instances(spec: ConstraintSpec, struct: Any, fr: dict[str, Any], k: int,
                   rng: np.random.Generator, w: objectives.OrderWeights, goal_margin: float,
                   min_line_length: float, n_tool: int = 96, n_sample: int = 4000
                   ) -> np.ndarray:
    """The ``k`` instances of a frame with the lowest training cost among a sample drawn from
    the demonstration's tracks alone (no ground truth): tool nodes among the features that
    move most until the end, target nodes among the tracked ones. So that the cross-entropy
    target of :func:`objectives.order_loss` sees the right instance even while the part
    scorers still prune it away. -> (<=k, n_nodes) feature indices."""
    xy, xyf, okf = fr["xy"], fr["xy_final"], fr["ok_final"]
    n = len(xy)
    nk = struct.n_nodes
    if k <= 0 or n < nk:
        return np.zeros((0, nk), np.int64)
    move = np.where(okf, np.linalg.norm(xyf - xy, axis=1), -1.0)
    sm = 0.02 * float(np.hypot(*fr["size"]))
    movers = np.argsort(-move, kind="stable")[:n_tool]
    movers = movers[move[movers] >= 0.5 * sm]
    tracked = np.where(okf)[0]
    if len(tracked) < 2 or len(movers) < 1:
        return np.zeros((0, nk), np.int64)
    tool_g, target_g = struct.groups
    if nk == 2:  # point to point: every mover with every tracked feature
        ga, gb = np.meshgrid(movers, tracked, indexing="ij")
        inst = np.stack([ga.reshape(-1), gb.reshape(-1)], 1).astype(np.int64)
    else:
        inst = np.stack([rng.choice(movers if i in tool_g else tracked, n_sample)
                         for i in range(nk)], 1).astype(np.int64)
    distinct = np.ones(len(inst), bool)
    for a in range(nk):
        for b in range(a + 1, nk):
            distinct &= inst[:, a] != inst[:, b]
    for g in struct.groups:
        if len(g) == 2:
            distinct &= np.linalg.norm(xy[inst[:, g[0]]] - xy[inst[:, g[1]]], axis=1) \
                >= min_line_length
    inst = inst[distinct]
    for g in struct.groups:  # a line's endpoints in index order, as the pruning builds them
        if len(g) == 2:
            inst[:, list(g)] = np.sort(inst[:, list(g)], axis=1)
    inst = np.unique(inst, axis=0)
    if not len(inst):
        return inst
    sig = objectives.instance_signals(spec, target_g, inst, xy, fr["xy_next"], fr["ok_next"],
                                      xyf, okf, fr["size"], goal_margin)
    cost = objectives.instance_cost(sig, w).numpy()
    return inst[np.argsort(cost, kind="stable")[:k]]


def _multi_positive_ce(scores: torch.Tensor, positive: np.ndarray,
                       ignore: np.ndarray | None = None) -> torch.Tensor | None:
    """``-log sum_{i in P} softmax(scores)_i``: the selection puts its mass on any of the
    positives (the demonstration marks a few features of one physical point). The entries of
    ``ignore`` that are not positive are left out of the softmax (neither positives nor
    negatives). None without positives. (K,), (K,) bool, (K,) bool -> ()."""
    if not positive.any() or len(scores) < 2:
        return None
    pos = torch.as_tensor(positive)
    if ignore is not None and ignore.any():
        keep = torch.as_tensor(positive | ~ignore)
        return torch.logsumexp(scores[keep], 0) - torch.logsumexp(scores[pos], 0)
    return torch.logsumexp(scores, 0) - torch.logsumexp(scores[pos], 0)


def _role_parts(struct: Any, labels: mining.FrameLabels) -> list[np.ndarray]:
    """The positive parts of each role: (m, 1) nodes or (L, 2) lines."""
    out = []
    for r, g in enumerate(struct.groups):
        if len(g) == 1:
            out.append((labels.tool if r == 0 else labels.target)[:, None])
        else:
            out.append(labels.tool_lines if r == 0 else labels.target_lines)
    return out


def _is_positive(inst: np.ndarray, struct: Any, parts: list[np.ndarray]) -> np.ndarray:
    """Which instances (K, k) have a positive part in every role that has positives."""
    ok = np.ones(len(inst), bool)
    for g, pos in zip(struct.groups, parts, strict=True):
        if not len(pos):
            continue
        mine = inst[:, list(g)]
        if len(g) == 2:
            mine = np.sort(mine, axis=1)
        ok &= (mine[:, None, :] == pos[None, :, :]).all(-1).any(-1)
    return ok


def _with_positives(fn: TaskFunction, h0: torch.Tensor, coords: torch.Tensor, ns: torch.Tensor,
                    cand: Candidates, parts: list[np.ndarray], k: int,
                    rng: np.random.Generator, image: torch.Tensor | None = None) -> Candidates:
    """The candidates plus instances built from up to ``k`` positive parts per role (a role
    without positives contributes its candidates' parts), so the cross-entropy always has the
    demonstration's answer to put mass on, even while the pruning still misses it."""
    role_parts = []
    for g, pos in zip(fn.struct.groups, parts, strict=True):
        if len(pos):
            role_parts.append(pos[rng.permutation(len(pos))[:k]])
        else:
            own = cand.inst[:, list(g)]
            if len(g) == 2:
                own = np.sort(own, axis=1)
            own = np.unique(own, axis=0)
            role_parts.append(own[rng.permutation(len(own))[:k]])
    if any(len(p) == 0 for p in role_parts):
        return cand
    if len(fn.struct.groups[0]) == 1:
        extra, _ = combine_parts(role_parts[0], role_parts[1])
    else:
        extra, _ = graphs.line_pairs(role_parts[0], role_parts[1])
    return fn.with_instances(h0, coords, ns, cand, extra, image)


def _part_losses(fn: TaskFunction, h0: torch.Tensor, coords: torch.Tensor, ns: torch.Tensor,
                 xy: np.ndarray, cand: Candidates, parts: list[np.ndarray],
                 image: torch.Tensor | None = None, line_nodes: np.ndarray | None = None,
                 tool_ignore: np.ndarray | None = None) -> list[torch.Tensor]:
    """The node scorer over every feature of the frame, and the line scorer over the frame's
    candidate and positive lines, each towards the demonstration's parts. ``line_nodes``
    (m,) are more positives of the tool's line role's node scorer (the features that end on
    the goal axis, unpaired; which frames have them is ``TrainConfig.label_line_nodes``).
    ``tool_ignore`` (m,) are left out of a point tool role's cross-entropy."""
    losses = []
    for r, (g, pos) in enumerate(zip(fn.struct.groups, parts, strict=True)):
        more = line_nodes if r == 0 and len(g) == 2 else None
        if not len(pos) and (more is None or not len(more)):
            continue
        node_pos = np.zeros(len(xy), bool)
        node_pos[np.unique(pos)] = True
        if more is not None:
            node_pos[more] = True
        ignore = None
        if r == 0 and len(g) == 1 and tool_ignore is not None and len(tool_ignore):
            ignore = np.zeros(len(xy), bool)
            ignore[tool_ignore] = True
        ce = _multi_positive_ce(ns[:, r], node_pos, ignore)
        if ce is not None:
            losses.append(ce)
        if len(g) == 2 and len(pos):
            assert fn.line_head is not None
            lines = np.unique(np.concatenate([np.sort(cand.inst[:, list(g)], axis=1), pos]),
                              axis=0)
            ls = fn.line_head(h0, coords, ns, torch.as_tensor(lines), image)[:, r]
            ce = _multi_positive_ce(ls, (lines[:, None, :] == pos[None]).all(-1).any(-1))
            if ce is not None:
                losses.append(ce)
    return losses


def _run_frame(fn: TaskFunction, spec: ConstraintSpec, fr: dict[str, Any], sizes: PruneSizes,
               rng: np.random.Generator, w: objectives.OrderWeights, with_signals: bool = True,
               goal_margin: float = 1.0, mine: int = 0,
               labels: mining.FrameLabels | None = None, pos_per_role: int = 8
               ) -> dict[str, Any] | None:
    h0, ns = fn.node_inputs(fr["patches"], fr["bits"], fr["coords"], fr["motion"])
    cand = fn.candidates(h0, fr["coords"], ns, fr["xy"], sizes, rng, image=fr["image"])
    if labels is not None:
        return _agreement_frame(fn, fr, h0, ns, cand, labels, rng, pos_per_role)
    if with_signals and mine > 0:
        extra = mine_instances(spec, fn.struct, fr, mine, rng, w, goal_margin,
                               sizes.min_line_length)
        cand = fn.with_instances(h0, fr["coords"], ns, cand, extra, fr["image"])
    if len(cand.inst) < 2:
        return None
    b, z = fn.score(h0, fr["coords"], cand)
    out: dict[str, Any] = {"b": b, "z": z, "zbar": objectives.expected_embedding(b, z)}
    if with_signals:
        sig = objectives.instance_signals(
            spec, fn.struct.groups[1], cand.inst, fr["xy"], fr["xy_next"], fr["ok_next"],
            fr["xy_final"], fr["ok_final"], fr["size"], goal_margin)
        if not objectives.informative(sig, w.tau):
            return None
        out["full"] = objectives.order_loss(b, sig, w)
        out["part"] = objectives.order_loss(cand.part, sig, w)
        top = int(torch.argmax(b))
        out["top_goal"] = float(sig.goal[top])
    return out


def _agreement_frame(fn: TaskFunction, fr: dict[str, Any], h0: torch.Tensor, ns: torch.Tensor,
                     cand: Candidates, labels: mining.FrameLabels, rng: np.random.Generator,
                     k: int) -> dict[str, Any] | None:
    """One frame's order terms with the demonstrations' agreed answer as the target."""
    parts = _role_parts(fn.struct, labels)
    if not any(len(p) for p in parts):
        return None
    cand = _with_positives(fn, h0, fr["coords"], ns, cand, parts, k, rng, fr["image"])
    if len(cand.inst) < 2:
        return None
    b, z = fn.score(h0, fr["coords"], cand)
    positive = _is_positive(cand.inst, fn.struct, parts)
    ignore = None
    g0 = fn.struct.groups[0]
    if len(g0) == 1 and len(labels.tool_ignore):  # a point tool next to the labelled ones
        ignore = np.isin(cand.inst[:, g0[0]], labels.tool_ignore)
    full = _multi_positive_ce(b, positive, ignore)
    part = _multi_positive_ce(cand.part, positive, ignore)
    if full is None or part is None:
        return None
    node = _part_losses(fn, h0, fr["coords"], ns, fr["xy"], cand, parts, fr["image"],
                        labels.tool_line_nodes, labels.tool_ignore)
    top = int(torch.argmax(b))
    return {"b": b, "z": z, "zbar": objectives.expected_embedding(b, z),
            "full": {"total": full}, "part": {"total": part},
            "node": torch.stack(node).mean() if node else None,
            "top_positive": float(positive[top]),
            "both_sides": all(len(p) for p in parts)}


# --------------------------------------------------------------------------- the run

#: TrainConfig fields that do not change what a run computes (a checkpoint resumes across them)
_NOT_IDENTITY = ("cache_dir", "prep_workers", "ensemble_workers", "threads")


def lr_factor(config: TrainConfig, step: int) -> float:
    """The share of the configured learning rates that step ``step`` (0-based) uses.

    ``cosine``: ``lr_final + (1 - lr_final) (1 + cos(pi s / (S - 1))) / 2`` for step s of S,
    1 at the first step and ``lr_final`` at the last; a function of the step alone, so a
    resumed run continues on the same curve.
    """
    if config.lr_schedule == "constant" or config.steps < 2:
        return 1.0
    x = min(max(step, 0), config.steps - 1) / (config.steps - 1)
    return config.lr_final + (1.0 - config.lr_final) * 0.5 * (1.0 + math.cos(math.pi * x))


def average_weights(config: TrainConfig, fns: torch.nn.Module
                    ) -> torch.optim.swa_utils.AveragedModel | None:
    """The running average of ``fns``'s weights that ``weight_average`` asks for (None: off).

    ``uniform``: after n updates, ``theta_bar = (1 / n) sum_i theta_i`` (Izmailov et al.,
    2018); ``ema``: ``theta_bar <- d theta_bar + (1 - d) theta`` with ``d = average_decay``,
    starting from the first update's weights. :func:`train` updates it after every step from
    ``int(average_from * steps)`` on. The functions hold no batch statistics, so the average
    needs no pass over the data afterwards.
    """
    swa = torch.optim.swa_utils
    if config.weight_average == "off":
        return None
    if config.weight_average == "ema":
        return swa.AveragedModel(fns, multi_avg_fn=swa.get_ema_multi_avg_fn(config.average_decay))
    return swa.AveragedModel(fns)


def _identity(config: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in _NOT_IDENTITY}


def _log(cb: TrainCallbacks | None, line: str) -> None:
    if cb and cb.on_log:
        cb.on_log(line)


def _blend(model: torch.nn.Module, sim: torch.nn.Module, beta: float) -> None:
    with torch.no_grad():
        for p, q in zip(model.parameters(), sim.parameters(), strict=True):
            p.mul_(beta).add_(q, alpha=1.0 - beta)


def train(config: TrainConfig, datasets: list[Any], out: str | Path,
          callbacks: TrainCallbacks | None = None, checkpoint: str | Path | None = None,
          resume: bool = False) -> TrainResult:
    """Train the task's functions on demonstration datasets and write the model to ``out``.

    ``datasets`` are dataset folders (or open dataset objects). With ``checkpoint`` the state
    is saved there every ``checkpoint_every`` steps and when stopped; ``resume=True`` continues
    from it (same result as an uninterrupted run).
    """
    config.validate()
    if config.ensemble > 1:
        return _train_ensemble(config, datasets, Path(out), callbacks, checkpoint, resume)
    t_start = time.monotonic()
    out = Path(out)
    cb = callbacks
    torch.set_num_threads(config.threads)
    task: TaskSpec = load_task(config.task)
    opened = [data.open_dataset(d) for d in datasets]
    if not opened:
        raise ValueError("train needs at least one dataset")
    _prepare_in_parallel(datasets, config, cb)
    videos: list[data.PreparedVideo] = []
    for i, od in enumerate(opened):
        videos += data.prepare_dataset(od, i, config.prep_config(), config.cache_dir,
                                       log=(cb.on_log if cb else None))
    pool = training_pool(config, videos)
    for cam, g in pool.goals.items():
        _log(cb, f"demonstrations agree on camera {cam}: goal point "
                 f"({g.point[0]:.1f}, {g.point[1]:.1f}) px, axis direction "
                 f"({g.direction[0]:.3f}, {g.direction[1]:.3f})")
    n_obj = len(pool.by_object)
    data_seconds = time.monotonic() - t_start
    _log(cb, f"{len(pool.refs)} training frames from {len(videos)} videos, "
             f"objects {sorted(pool.by_object)}; data ready in {data_seconds:.1f}s")

    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    mcfg = config.model_config()
    fns = build_functions(task, mcfg)
    sim_fns = copy.deepcopy(fns)
    opt = torch.optim.Adam(fns.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    opt_sim = torch.optim.Adam(sim_fns.parameters(), lr=config.sim_lr)
    avg = average_weights(config, fns)
    avg_from = int(config.average_from * config.steps)
    sizes = PruneSizes(nodes=config.train_nodes, lines=config.train_lines,
                       min_line_length=config.min_line_length,
                       explore_nodes=config.explore_nodes, explore_lines=config.explore_lines)
    ow = objectives.OrderWeights(config.alpha, config.tau, config.lambda_goal, config.lambda_rest,
                                 config.target_temp, config.lambda_move)
    history: dict[str, list[tuple[int, float]]] = {}
    step0 = 0
    ckpt = Path(checkpoint) if checkpoint is not None else None
    if resume and ckpt is not None and ckpt.exists():
        st = torch.load(ckpt, map_location="cpu", weights_only=False)
        if _identity(st["config"]) != _identity(config.to_dict()):
            raise ValueError(f"checkpoint {ckpt} was written with another configuration")
        fns.load_state_dict(st["fns"])
        sim_fns.load_state_dict(st["sim_fns"])
        opt.load_state_dict(st["opt"])
        opt_sim.load_state_dict(st["opt_sim"])
        if avg is not None:
            avg.load_state_dict(st["avg"])
        rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        history = st["history"]
        step0 = int(st["step"])
        _log(cb, f"resumed from {ckpt} at step {step0}")

    def save_ckpt(step: int) -> None:
        if ckpt is None:
            return
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        tmp = ckpt.with_suffix(ckpt.suffix + ".tmp")
        torch.save({"config": config.to_dict(), "fns": fns.state_dict(),
                    "sim_fns": sim_fns.state_dict(), "opt": opt.state_dict(),
                    "opt_sim": opt_sim.state_dict(),
                    "avg": None if avg is None else avg.state_dict(),
                    "rng": rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state(), "history": history, "step": step}, tmp)
        tmp.replace(ckpt)

    def metric(key: str, value: float, step: int) -> None:
        history.setdefault(key, []).append((step, float(value)))
        if cb and cb.on_metric:
            cb.on_metric(key, float(value), step)

    cycle = config.n1 + config.n2
    for step in range(step0, config.steps):
        if cb and cb.should_stop and cb.should_stop():
            save_ckpt(step)
            raise TrainingStopped(f"stopped at step {step}")
        f = lr_factor(config, step)
        for o, base in ((opt, config.lr), (opt_sim, config.sim_lr)):
            for group in o.param_groups:
                group["lr"] = base * f
        pos = step % cycle
        if pos < config.n1 or n_obj < 2:
            terms = _order_step(fns, task, pool, config, sizes, ow, rng, opt)
        else:
            if pos == config.n1:
                sim_fns.load_state_dict(fns.state_dict())
            terms = _sim_step(sim_fns, task, pool, config, sizes, ow, rng, opt_sim)
            if pos == cycle - 1:
                _blend(fns, sim_fns, config.beta)
        if avg is not None and step >= avg_from:
            avg.update_parameters(fns)
        for k, v in terms.items():
            metric(k, v, step)
        if cb and cb.on_progress:
            cb.on_progress(step + 1, config.steps)
        if (step + 1) % config.checkpoint_every == 0:
            save_ckpt(step + 1)

    metrics = _final_metrics(history)
    metrics["train_seconds"] = time.monotonic() - t_start
    metrics["data_seconds"] = data_seconds  # of train_seconds: preparation or cache, mining
    info = new_info({"config": config.to_dict(), "datasets": [o.hash for o in opened],
                     "dataset_names": [o.name for o in opened], "metrics": metrics,
                     "objects": sorted(pool.by_object)})
    final = fns if avg is None else avg.module
    model = TaskModel(task, mcfg, final, info)
    model.save(out)
    curves = _write_curves(history, out)
    if ckpt is not None:
        save_ckpt(config.steps)
    _log(cb, f"wrote {out} in {metrics['train_seconds']:.0f}s")
    return TrainResult(out, metrics, config.steps, metrics["train_seconds"], curves)


# --------------------------------------------------------------------------- ensembles

def _member_out(out: Path, i: int) -> Path:
    return out.with_name(f"{out.stem}.member{i}{out.suffix}")


def _train_member(config: dict[str, Any], datasets: list[str], out: str, checkpoint: str | None,
                  resume: bool, member: int, events: Any, stop: Any) -> dict[str, float]:
    """One member's run in its own process; its progress goes to the parent as events."""
    import cv2

    cv2.setNumThreads(1)

    def put(kind: str, *payload: Any) -> None:
        events.put((member, kind, payload))

    cb = TrainCallbacks(on_progress=lambda s, t: put("progress", s, t),
                        on_metric=lambda k, v, s: put("metric", k, v, s),
                        on_log=lambda line: put("log", line), should_stop=stop.is_set)
    res = train(TrainConfig.from_dict(config), datasets, out, cb, checkpoint, resume)
    return res.metrics


def _train_ensemble(config: TrainConfig, datasets: list[Any], out: Path,
                    cb: TrainCallbacks | None, checkpoint: str | Path | None, resume: bool
                    ) -> TrainResult:
    """``config.ensemble`` members in ``ensemble_workers`` processes, each a full run with its
    own seed (and checkpoint, so that a stopped ensemble resumes member by member), then one
    model file of their mean. Progress is the members' mean step; the metrics and the loss
    curves are the first member's, the final metrics also each member's."""
    import multiprocessing
    import queue
    from concurrent.futures import ProcessPoolExecutor

    t_start = time.monotonic()
    paths = [str(d) for d in datasets if isinstance(d, str | Path)]
    # the members share one preparation: the run's cache, else the default one that a single
    # run uses too (a temporary one prepared the 30 demonstrations anew every run, 2 min)
    cache = config.cache_dir or str(data.cache_root(None))
    _prepare_in_parallel(paths, dataclasses.replace(config, cache_dir=cache), cb)
    prep_seconds = time.monotonic() - t_start
    base = dataclasses.replace(config, ensemble=1, cache_dir=cache, prep_workers=1)
    m = config.ensemble
    ctx = multiprocessing.get_context("spawn")
    done = [0] * m

    def member_ckpt(i: int) -> str | None:
        return None if checkpoint is None else str(_member_out(Path(checkpoint), i))

    if checkpoint is not None:
        # the ensemble's own checkpoint names its members' (a job runner that resumes a job
        # when its checkpoint file exists then resumes the members)
        Path(checkpoint).parent.mkdir(parents=True, exist_ok=True)
        torch.save({"config": config.to_dict(),
                    "members": [member_ckpt(i) for i in range(m)]}, checkpoint)

    def progress(i: int, step: int) -> None:
        done[i] = step
        if cb and cb.on_progress:  # the members' mean step, of config.steps
            cb.on_progress(sum(done) // m, config.steps)

    if len(paths) != len(datasets) or config.ensemble_workers < 2:
        # in this process, one member after the other (open dataset objects cannot be
        # handed to other processes)
        member_metrics = []
        for i in range(m):
            mcb = TrainCallbacks(
                on_progress=functools.partial(_member_progress, progress, i),
                on_metric=cb.on_metric if cb and i == 0 else None,
                on_log=functools.partial(_member_log, cb, i),
                should_stop=cb.should_stop if cb else None)
            member_metrics.append(train(dataclasses.replace(base, seed=config.seed + i),
                                        datasets, _member_out(out, i), mcb, member_ckpt(i),
                                        resume).metrics)
            progress(i, config.steps)  # (a member resumed when already done reports none)
        return _merge_members(config, out, member_metrics, cb, t_start, prep_seconds)
    with ctx.Manager() as mgr, ProcessPoolExecutor(min(m, config.ensemble_workers),
                                                   mp_context=ctx) as ex:
        events, stop = mgr.Queue(), mgr.Event()
        futs = [ex.submit(_train_member, dataclasses.replace(base, seed=config.seed + i)
                          .to_dict(), paths, str(_member_out(out, i)), member_ckpt(i),
                          resume, i, events, stop)
                for i in range(m)]
        while True:
            finished = all(f.done() for f in futs)
            if cb and cb.should_stop and cb.should_stop():
                stop.set()
            try:
                while True:
                    i, kind, payload = events.get_nowait()
                    if kind == "progress":
                        progress(i, payload[0])
                    elif kind == "metric" and i == 0 and cb and cb.on_metric:
                        cb.on_metric(*payload)
                    elif kind == "log":
                        _member_log(cb, i, payload[0])
            except queue.Empty:
                pass
            if finished:
                break
            time.sleep(0.2)
        stopped = [f for f in futs if isinstance(f.exception(), TrainingStopped)]
        if stopped:
            raise TrainingStopped(f"stopped ({len(stopped)} of {m} members)")
        member_metrics = [f.result() for f in futs]
        for i in range(m):  # a member resumed when already done reports no progress
            progress(i, config.steps)
    return _merge_members(config, out, member_metrics, cb, t_start, prep_seconds)


def _member_progress(progress: Callable[[int, int], None], i: int, step: int, total: int
                     ) -> None:
    progress(i, step)


def _member_log(cb: TrainCallbacks | None, i: int, line: str) -> None:
    _log(cb, f"[member {i}] {line}")


def _merge_members(config: TrainConfig, out: Path, member_metrics: list[dict[str, float]],
                   cb: TrainCallbacks | None, t_start: float, prep_seconds: float
                   ) -> TrainResult:
    """The members' files -> one ensemble model file at ``out`` (the members' removed).
    ``prep_seconds``: the shared preparation's part of the run, before the members started."""
    m = len(member_metrics)
    members = [load_model(_member_out(out, i)) for i in range(m)]
    model = ensemble(members)
    metrics = dict(member_metrics[0])
    for i, mm in enumerate(member_metrics):
        metrics.update({f"member{i}/{k}": v for k, v in mm.items() if not k.startswith("member")})
    metrics["train_seconds"] = time.monotonic() - t_start
    metrics["prep_seconds"] = prep_seconds
    model.info = new_info({"config": config.to_dict(), "datasets": members[0].info["datasets"],
                           "dataset_names": members[0].info["dataset_names"],
                           "metrics": metrics, "objects": members[0].info["objects"],
                           "members": [mb.info["model_id"] for mb in members]})
    model.save(out)
    curves = None
    for suffix in (".curves.json", ".curves.png"):
        first = _member_out(out, 0).with_suffix(suffix)
        if first.exists():
            first.replace(out.with_suffix(suffix))
            curves = out.with_suffix(suffix) if suffix == ".curves.png" else curves
    for i in range(m):
        for f in (_member_out(out, i), *(_member_out(out, i).with_suffix(x)
                                         for x in (".curves.json", ".curves.png"))):
            f.unlink(missing_ok=True)
    _log(cb, f"wrote the ensemble of {m} to {out} in {metrics['train_seconds']:.0f}s")
    return TrainResult(out, metrics, config.steps, metrics["train_seconds"], curves)


def _prepare_one(path: str, cfg: data.PrepConfig, cache_dir: str | None,
                 episodes: list[int]) -> str:
    import cv2

    cv2.setNumThreads(1)
    data.prepare_dataset(data.open_dataset(path), 0, cfg, cache_dir, episodes=episodes)
    return f"{path} episode{'s' if len(episodes) > 1 else ''} {', '.join(map(str, episodes))}"


def _prepare_in_parallel(datasets: list[Any], config: TrainConfig,
                         cb: TrainCallbacks | None) -> None:
    """Fill the preparation cache of dataset folders in ``prep_workers`` processes, episode
    by episode, longest first (the preparation is per video and CPU-bound; per dataset, the
    last one ran alone on one core for a third of the time; the training reads the cache)."""
    paths = [str(d) for d in datasets if isinstance(d, str | Path)]
    if config.prep_workers < 2 or not paths:
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    cfg = config.prep_config()
    jobs = []
    for p in paths:
        od = data.open_dataset(p)
        jobs += [(int(ep.length), p, int(ep.index)) for ep in od.ds.episodes
                 if not data.is_prepared(od, int(ep.index), cfg, config.cache_dir)]
    if len(jobs) < 2:
        return
    jobs.sort(key=lambda j: (-j[0], j[1], j[2]))
    workers = min(config.prep_workers, len(jobs))
    _log(cb, f"preparing {len(jobs)} episodes of {len(paths)} datasets in {workers} processes")
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as ex:
        for done in ex.map(_prepare_one, [j[1] for j in jobs], [cfg] * len(jobs),
                           [config.cache_dir] * len(jobs), [[j[2]] for j in jobs]):
            _log(cb, f"prepared {done}")


def _draw_refs(pool: _Pool, config: TrainConfig, rng: np.random.Generator) -> np.ndarray:
    """An order step's frame pairs: indices into ``pool.refs``, ``batch_frames // 2`` of them.

    ``round(tool_frame_share * n)`` of the n come from :meth:`_Pool.tool_refs`, each from an
    object drawn uniformly: the frames that teach the tool's side, as often for a hammer
    whose features are rarely tracked to the end as for one whose are. With a share of 0 the
    draws are those of a plain uniform batch (the same random stream as before the option).
    """
    n = config.batch_frames // 2
    k = round(config.tool_frame_share * n) if config.targets == "agreement" else 0
    tool = pool.tool_refs() if k else {}
    if not tool:
        k = 0
    refs = rng.choice(len(pool.refs), n - k, replace=len(pool.refs) < n - k)
    objects = list(tool)
    extra = [int(rng.choice(tool[objects[int(rng.integers(len(objects)))]])) for _ in range(k)]
    return np.concatenate([refs, np.asarray(extra, dtype=refs.dtype)])


def _order_step(fns: torch.nn.ModuleList, task: TaskSpec, pool: _Pool, config: TrainConfig,
                sizes: PruneSizes, ow: objectives.OrderWeights, rng: np.random.Generator,
                opt: torch.optim.Optimizer) -> dict[str, float]:
    fns.train()
    refs = _draw_refs(pool, config, rng)
    loss = torch.zeros(())
    acc: dict[str, list[float]] = {}
    for ri in refs:
        ref = pool.refs[int(ri)]
        v = pool.videos[ref.video]
        pair, labs = [], []
        for t in (ref.t, ref.t + 1):
            lab = pool.labels(_FrameRef(ref.video, t)) if config.targets == "agreement" else None
            keep, lab = _subsample(v, t, lab, config.train_keypoints if lab is not None else 0,
                                   rng)
            inputs = _frame_inputs(v, t, keep)
            if config.augment_patches:
                inputs["patches"] = augment_patches(inputs["patches"], rng)
            # every constraint's encoder reads the frame's patches: converted once
            inputs["patches"] = cast(TaskFunction, fns[0]).prepare_patches(inputs["patches"])
            pair.append(inputs)
            labs.append(lab)
        for c, fn in zip(task.constraints, fns, strict=True):
            outs = [_run_frame(fn, c, fr, sizes, rng, ow, True, config.goal_margin, config.mine,
                               lab, config.pos_per_role)
                    for fr, lab in zip(pair, labs, strict=True)]
            for o in outs:
                if o is None:
                    continue
                loss = loss + o["full"]["total"] + config.lambda_part * o["part"]["total"]
                if "top_positive" in o:
                    if o["node"] is not None:
                        loss = loss + config.lambda_node * o["node"]
                    acc.setdefault(f"{c.kind}/ce", []).append(float(o["full"]["total"].detach()))
                    if o["both_sides"]:
                        acc.setdefault(f"{c.kind}/top1_positive", []).append(o["top_positive"])
                    continue
                for k in ("order", "goal", "rest", "expected"):
                    acc.setdefault(f"{c.kind}/{k}", []).append(float(o["full"][k].detach()))
                acc.setdefault(f"{c.kind}/part_goal", []).append(float(o["part"]["goal"].detach()))
                acc.setdefault(f"{c.kind}/top1_goal", []).append(o["top_goal"])
            if outs[0] is not None and outs[1] is not None:
                cons = objectives.consistency_loss(outs[0]["zbar"], outs[1]["zbar"])
                loss = loss + config.lambda_cons * cons
                acc.setdefault(f"{c.kind}/cons", []).append(float(cons.detach()))
    loss = loss / config.batch_frames
    if loss.requires_grad:  # else every frame of the batch was uninformative
        opt.zero_grad()
        loss.backward()
        _clip(fns, config)
        opt.step()
    out = {f"loss/{k}": float(np.mean(v)) for k, v in acc.items()}
    out["loss/order_total"] = float(loss.detach())
    return out


def _clip(fns: torch.nn.ModuleList, config: TrainConfig) -> None:
    """Gradient norm clipping, of each constraint's function on its own with
    ``clip_each``: the functions share no parameters, and one norm over all of them lets a
    large gradient of one constraint shrink the other's step."""
    if config.clip_each:
        for fn in fns:
            torch.nn.utils.clip_grad_norm_(fn.parameters(), config.grad_clip)
    else:
        torch.nn.utils.clip_grad_norm_(fns.parameters(), config.grad_clip)


def _sim_step(fns: torch.nn.ModuleList, task: TaskSpec, pool: _Pool, config: TrainConfig,
              sizes: PruneSizes, ow: objectives.OrderWeights, rng: np.random.Generator,
              opt: torch.optim.Optimizer) -> dict[str, float]:
    fns.train()
    objs = sorted(pool.by_object)
    picks = []
    for i in range(config.sim_batch_frames):  # round robin over objects: every pair crosses
        lst = pool.by_object[objs[i % len(objs)]]
        picks.append(lst[int(rng.integers(len(lst)))])
    frames = [(pool.refs[p], pool.videos[pool.refs[p].video]) for p in picks]
    loss = torch.zeros(())
    acc: dict[str, list[float]] = {}
    for c, fn in zip(task.constraints, fns, strict=True):
        zbars, names, zs = [], [], []
        for ref, v in frames:
            keep, _ = _subsample(v, ref.t, None, config.train_keypoints, rng)
            inputs = _frame_inputs(v, ref.t, keep)
            if config.augment_patches:
                inputs["patches"] = augment_patches(inputs["patches"], rng)
            o = _run_frame(fn, c, inputs, sizes, rng, ow,
                           with_signals=False)
            if o is None:
                continue
            zbars.append(o["zbar"])
            names.append(v.hammer)
            zs.append(o["z"][rng.choice(len(o["z"]), min(64, len(o["z"])), replace=False)])
        if len(zbars) < 2:
            continue
        s = objectives.similarity_loss(torch.stack(zbars), names, torch.cat(zs), config.lambda_var)
        loss = loss + s["total"]
        acc.setdefault(f"{c.kind}/sim", []).append(float(s["sim"].detach()))
        acc.setdefault(f"{c.kind}/var", []).append(float(s["var"].detach()))
    if loss.requires_grad:
        opt.zero_grad()
        loss.backward()
        _clip(fns, config)
        opt.step()
    return {f"loss/{k}": float(np.mean(v)) for k, v in acc.items()}


def _final_metrics(history: dict[str, list[tuple[int, float]]]) -> dict[str, float]:
    """The mean of each curve over its last tenth."""
    out = {}
    for k, pts in history.items():
        vals = [v for _, v in pts]
        n = max(1, len(vals) // 10)
        out[k] = float(np.mean(vals[-n:]))
    return out


def _write_curves(history: dict[str, list[tuple[int, float]]], out: Path) -> Path | None:
    js = out.with_suffix(".curves.json")
    js.write_text(json.dumps(history))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    keys = sorted(history)
    fig, axes = plt.subplots(len(keys), 1, figsize=(7, 1.6 * len(keys)), sharex=True)
    for ax, k in zip(np.atleast_1d(axes), keys, strict=True):
        s, v = zip(*history[k], strict=True)
        v_arr = np.array(v)
        w = max(1, len(v_arr) // 50)
        ax.plot(s, v_arr, lw=0.5, alpha=0.4)
        if len(v_arr) > w:
            ax.plot(s[w - 1:], np.convolve(v_arr, np.ones(w) / w, mode="valid"), lw=1.2)
        ax.set_ylabel(k.replace("loss/", ""), fontsize=7)
    np.atleast_1d(axes)[-1].set_xlabel("step")
    fig.tight_layout()
    png = out.with_suffix(".curves.png")
    fig.savefig(png, dpi=80)
    plt.close(fig)
    return png
