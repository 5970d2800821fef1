"""What the demonstrations say about the task, read from pixels and frame order alone.

VGS-IL's frame-order objective asks, per frame, which instance's error the demonstrated
motion decreases towards zero. Frame by frame that is ambiguous: a demonstration brings every
point of the hammer close to *some* static point of the background at the end (the sand right
beside the head is as near to the head's side as the nail top is to its face). What is not
ambiguous is the agreement *across* demonstrations: the demonstrator always ends at the same
target, with different hammers and from different starts, so the static point that the
frame-order objective ranks near the top in the demonstrations of every object is the target.
This module computes that agreement once per camera (the demonstrations of one camera share
its view of the scene), then the per-frame answer the objective's cross-entropy is trained
towards (:func:`frame_labels`).

Definitions (one camera; ``t`` a kept frame, ``T`` the video's last frame; pixel lengths
(:class:`MiningConfig`) chosen for 640 x 480 images):

* mover: a feature tracked to ``T`` that moves at least ``move_px`` on the way (the tool);
* static: a feature that moves less than ``static_px`` from ``t`` to ``t + Delta`` (the
  target's points are still while the demonstrator works, and the nail top is occluded by the
  face at the end, so "still until ``T``" would lose it);
* a PP pair (mover m, static s) scores ``log(1 + |y_m(T) - y_s(t)| / 3) - 0.3 log(1 + |y_m(t) -
  y_s(t)| / 3)``: the demonstration ends with the two together, having started apart;
* goal point ``g``: the location most often among the targets of the ``top_pairs`` best pairs
  of a frame, counted per demonstration (once each) and taken as the minimum over objects (the
  target must agree for every hammer);
* goal direction ``u``: the direction of the tool's outline near ``g`` in each video's last
  frame, the tool's pixels being those changed since its first (:func:`outline_votes`; the
  head ends with its long sides parallel to the target's axis), once per demonstration, the
  geometric mean over objects. Without line images (or with ``outline`` off): the direction
  of lines through pairs of movers' final positions that pass by ``g``, voted by the frames of
  the final approach (``axis_from`` to ``axis_until`` of each video). That vote hangs on the
  few corners tracked to the end: with 4 demonstrations a hammer it came out up to 38 degrees
  off, the outline within 1.3 on the same 28 views (session 42).

Convention: ``u`` points from the target towards the tool side (up the hammer's head); the
target line lies along ``-u`` from ``g``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from covgs_perception.learn.data import PreparedVideo
from covgs_perception.learn.features import MOTION_DT


@dataclass
class MiningConfig:
    move_px: float = 15.0  # a mover travels at least this far until the end
    static_px: float = 0.7  # a static feature moves less than this over t -> t + Delta
    top_pairs: int = 5  # pairs of a frame whose targets vote for the goal point
    vote_until: float = 0.6  # frames in this first share of a video vote for the goal point
    axis_from: float = 0.6  # frames in this share of a video vote for the axis direction:
    axis_until: float = 0.9  # the final approach, whose short tracks stay on the hammer (long
    # ones from the start drift onto the hand and the background; the direction was 13 deg off)
    cell_px: int = 2  # vote grid cell
    goal_px: float = 5.0  # target features within this of g
    tool_px: float = 15.0  # the tool feature ends at most this far from g
    tool_slack_px: float = 3.0  # tool features ending within the best one's distance + this
    axis_px: float = 10.0  # a line's feature within this of the goal axis (head edges: radius)
    target_axis_px: float = 4.0  # the target's line is thin (the nail)
    parallel_deg: float = 5.0  # a tool line ends within this of the axis direction
    axis_len_px: float = 120.0  # how far along the axis the tool side reaches
    target_len_px: float = 40.0  # how far along -u the target side reaches
    rigid_px: float = 60.0  # movers ending this near g carry the tool's motion
    rigid_match_px: float = 6.0  # features this near g mapped back into frame t are the tool's
    angle_bins: int = 90  # over 180 degrees
    outline: bool = True  # the goal direction from the tool's outline at the end (when the
    # videos carry their line images; else, or with False, from pairs of movers)
    outline_change: float = 30.0  # a pixel whose colour changed this much (of 255, in some
    # channel) from the first frame to the last lies on the tool
    outline_px: float = 60.0  # the outline within this of g votes: about a head's length
    # (further, the handle's sides outweigh the head's)
    target_parallel: bool = True  # target lines within parallel_deg of the axis as well (near
    # it is not enough: a 12 px line with both ends within 4 px of it can be 33 deg off)
    tool_min_speed: float = 0.0  # tool labels only on features moving at least this fast
    # (px per MOTION_DT in a 640 x 480 view, as the motion input sees it; 0: every speed)
    tool_spread_px: float = 0.0  # PP tool labels also on the features this near a labelled
    # one that move with it (within tool_spread_motion_px over t -> t + Delta); 0: off. The
    # face shows several features, and only those tracked to the end are labelled; the rest
    # would be negatives of the same physical point (hammer B: 13% of its face labelled)
    tool_spread_motion_px: float = 2.0
    tool_ignore_px: float = 0.0  # the features this near a PP tool label that move with it
    # and are not labelled are left out of the tool's cross-entropy (FrameLabels.tool_ignore)
    # instead of counting as its negatives; 0: every unlabelled feature is a negative

    def __post_init__(self) -> None:
        for name in ("move_px", "static_px", "goal_px", "tool_px", "axis_px", "axis_len_px",
                     "target_len_px", "vote_until", "outline_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MiningConfig.{name} must be positive")
        if not 0.0 <= self.axis_from < self.axis_until <= 1.0:
            raise ValueError("MiningConfig needs 0 <= axis_from < axis_until <= 1")
        for name in ("tool_min_speed", "tool_spread_px", "tool_spread_motion_px",
                     "tool_ignore_px"):
            if getattr(self, name) < 0:
                raise ValueError(f"MiningConfig.{name} must be >= 0")
        if not self.outline_change > 0:
            raise ValueError("MiningConfig.outline_change must be positive")
        if self.top_pairs < 1 or self.cell_px < 1 or self.angle_bins < 8:
            raise ValueError("MiningConfig.top_pairs, cell_px >= 1 and angle_bins >= 8")

    def scaled(self, f: float) -> MiningConfig:
        """The pixel lengths times ``f`` (an image of another resolution of the same view),
        none under 4 px or its own value: keypoints are not located better than that."""
        if abs(f - 1.0) < 1e-9:
            return self
        px: dict[str, Any] = {k: max(getattr(self, k) * f, min(getattr(self, k), 4.0)) for k in PIXEL_FIELDS}
        return dataclasses.replace(self, cell_px=max(1, round(self.cell_px * f)), **px)


PIXEL_FIELDS = ("move_px", "goal_px", "tool_px", "tool_slack_px", "axis_px", "target_axis_px",
                "axis_len_px", "target_len_px", "rigid_px", "rigid_match_px", "tool_spread_px",
                "tool_spread_motion_px", "outline_px", "tool_ignore_px")


def scale_for(size: tuple[int, int]) -> float:
    """The factor from the 640 x 480 that :class:`MiningConfig`'s lengths are given for to an
    image of ``size`` of the same camera view (by the diagonal)."""
    return float(np.hypot(*size)) / 800.0


@dataclass
class Goal:
    """Where the demonstrations of one camera end. point (2,) pixels, direction (2,) unit."""

    point: np.ndarray
    direction: np.ndarray
    votes: dict[str, float] = field(default_factory=dict)


@dataclass
class FrameLabels:
    """The demonstration's answer for one frame: feature indices.

    ``tool_line_nodes`` are the tool's features that end on the goal axis, paired or not:
    the candidates for the ends of the tool's line. A line label needs two of them that end
    parallel to the axis, and a head with few trackable corners (hammer A) rarely has two;
    on their own they still tell the line role's node scorer where the head is.

    ``tool_ignore`` are the unlabelled features near a PP tool label that move with it
    (``MiningConfig.tool_ignore_px``): most lie on the same physical point or next to it, so
    they are neither the tool's positives nor its negatives.

    Shapes: tool, target, tool_line_nodes, tool_ignore (m,) int; tool_lines, target_lines
    (L, 2) int, sorted within a row.
    """

    tool: np.ndarray
    target: np.ndarray
    tool_lines: np.ndarray
    target_lines: np.ndarray
    tool_line_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    tool_ignore: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def _movers_static(v: PreparedVideo, t: int, cfg: MiningConfig) -> tuple[np.ndarray, np.ndarray]:
    n = int(v.count[t])
    xy = v.xy[t, :n]
    mv = np.linalg.norm(v.xy_final[t, :n] - xy, axis=1)
    movers = np.where(v.ok_final[t, :n] & (mv >= cfg.move_px))[0]
    still = np.linalg.norm(v.xy_next[t, :n] - xy, axis=1)
    static = np.where(v.ok_next[t, :n] & (still < cfg.static_px) & (mv < cfg.move_px))[0]
    return movers, static


Split = tuple[int, np.ndarray, np.ndarray]  # a voting frame t, its movers, its static features


def _vote_splits(v: PreparedVideo, cfg: MiningConfig, start: float = 0.0,
                 until: float | None = None) -> list[Split]:
    """(t, movers, static) of the frames that vote: those in the share [start, until) of the
    video (default: the first ``vote_until``), at least one."""
    n = v.n_frames
    t0 = min(int(start * n), n - 1)
    t1 = max(t0 + 1, int((cfg.vote_until if until is None else until) * n))
    return [(t, *_movers_static(v, t, cfg)) for t in range(t0, min(t1, n))]


def _smallest(values: np.ndarray, k: int) -> np.ndarray:
    """``np.argsort(values, kind="stable")[:k]``: the k smallest, ties to the lower index,
    from a partition (the full sort of a frame's mover-static pairs took most of the
    goal search)."""
    if k >= len(values):
        return np.argsort(values, kind="stable")
    if k <= 0:
        return np.zeros(0, np.int64)
    idx = np.flatnonzero(values <= np.partition(values, k - 1)[k - 1])  # in index order
    return idx[np.argsort(values[idx], kind="stable")][:k]


def find_goals(videos: list[PreparedVideo], cfg: MiningConfig | None = None) -> dict[str, Goal]:
    """The goal point and direction per camera (see the module doc)."""
    cfg = cfg or MiningConfig()
    goals: dict[str, Goal] = {}
    for cam in sorted({v.camera for v in videos}):
        vs = [v for v in videos if v.camera == cam]
        splits = [(v, _vote_splits(v, cfg)) for v in vs]  # computed once: every vote reads it
        w, h = vs[0].size
        gw, gh = w // cfg.cell_px + 1, h // cfg.cell_px + 1
        objects = sorted({v.hammer for v in vs})
        per_obj = {o: np.zeros((gh, gw), np.float32) for o in objects}
        for v, sp in splits:
            seen = np.zeros((gh, gw), np.uint8)
            for t, movers, static in sp:
                if not len(movers) or not len(static):
                    continue
                xy, xf = v.xy[t], v.xy_final[t]
                d0 = np.linalg.norm(xy[movers][:, None] - xy[static][None], axis=-1)
                dT = np.linalg.norm(xf[movers][:, None] - xy[static][None], axis=-1)
                cost = np.log1p(dT / 3.0) - 0.3 * np.log1p(d0 / 3.0)
                best = _smallest(cost.ravel(), cfg.top_pairs)
                p = xy[static[best % len(static)]]
                c = np.clip((p / cfg.cell_px).astype(int), 0, [gw - 1, gh - 1])
                seen[c[:, 1], c[:, 0]] = 1
            per_obj[v.hammer] += cv2.dilate(seen, np.ones((3, 3), np.uint8))
        stack = np.stack([per_obj[o] for o in objects])
        score = stack.min(0) + 0.01 * stack.sum(0)
        iy, ix = np.unravel_index(int(np.argmax(score)), score.shape)
        g0 = (np.array([ix, iy], np.float64) + 0.5) * cfg.cell_px
        g = _refine_point(splits, g0, cfg)
        late = [(v, _vote_splits(v, cfg, cfg.axis_from, cfg.axis_until)) for v in vs]
        if not all(any(len(mv) >= 2 for v, sp in late if v.hammer == o for _, mv, _ in sp)
                   for o in objects):
            late = splits  # demonstrations whose motion ends early: no final approach to read
        u = _outline_direction(vs, g, cfg, objects) if cfg.outline else None
        if u is None:
            u = _direction(late, g, cfg, objects)
        goals[cam] = Goal(g, _towards_tool(late, g, u, cfg),
                          {o: float(per_obj[o][iy, ix]) for o in objects})
    return goals


def _refine_point(splits: list[tuple[PreparedVideo, list[Split]]], g0: np.ndarray,
                  cfg: MiningConfig) -> np.ndarray:
    """The median of the static features near the voted cell (the cell is coarse)."""
    pts = []
    for v, sp in splits:
        for t, _, static in sp:
            p = v.xy[t][static]
            pts.append(p[np.linalg.norm(p - g0, axis=1) <= cfg.goal_px])
    allp = np.concatenate(pts) if pts else np.zeros((0, 2))
    return np.median(allp, axis=0) if len(allp) else g0


def _direction(splits: list[tuple[PreparedVideo, list[Split]]], g: np.ndarray,
               cfg: MiningConfig, objects: list[str]) -> np.ndarray:
    """The direction of lines through pairs of movers' final positions that pass by ``g``:
    both silhouette edges of the head end parallel to the target's axis, whatever the yaw
    (an angle from ``g`` to single points would be biased by the head's radius)."""
    bins = cfg.angle_bins
    per_obj = {o: np.zeros(bins) for o in objects}
    for v, sp in splits:
        seen = np.zeros(bins)
        for t, movers, _ in sp:
            p = v.xy_final[t][movers]
            p = p[np.linalg.norm(p - g, axis=1) < cfg.axis_len_px]
            if len(p) < 2:
                continue
            a, b = np.triu_indices(len(p), 1)
            d = p[b] - p[a]
            ln = np.linalg.norm(d, axis=1)
            keep = ln >= 12.0
            d, pa = d[keep] / ln[keep, None], p[a][keep]
            normal = np.stack([-d[:, 1], d[:, 0]], 1)
            near = np.abs(((g - pa) * normal).sum(1)) <= cfg.tool_px
            ang = np.mod(np.arctan2(d[near, 1], d[near, 0]), np.pi)
            np.add.at(seen, (ang / np.pi * bins).astype(np.int64) % bins, 1.0)
        seen = seen + 0.5 * (np.roll(seen, 1) + np.roll(seen, -1))
        per_obj[v.hammer] += seen / max(float(seen.sum()), 1.0)  # each demo counts once
    stack = np.stack([per_obj[o] / max(1, sum(v.hammer == o for v, _ in splits))
                      for o in objects])
    return _peak_direction(_agreement(stack), refine=False)


def _agreement(stack: np.ndarray) -> np.ndarray:
    """Every object's demonstrations must agree: the geometric mean of the objects' vote
    histograms. (objects, bins) -> (bins,)."""
    return np.exp(np.log(stack + 1e-6).mean(0))


def _peak_direction(score: np.ndarray, refine: bool) -> np.ndarray:
    """The unit direction of a histogram's peak bin (bins over 180 degrees), with
    ``refine`` moved between bins to the vertex of the parabola through it and its
    neighbours."""
    bins = len(score)
    i = int(np.argmax(score))
    shift = 0.0
    if refine:
        left, mid, right = score[(i - 1) % bins], score[i], score[(i + 1) % bins]
        curve = left - 2.0 * mid + right
        shift = 0.5 * (left - right) / curve if curve < 0 else 0.0
    angle = (i + 0.5 + shift) / bins * np.pi
    return np.array([np.cos(angle), np.sin(angle)])


def _towards_tool(splits: list[tuple[PreparedVideo, list[Split]]], g: np.ndarray,
                  u: np.ndarray, cfg: MiningConfig) -> np.ndarray:
    """``u`` or ``-u``: the one towards the side of ``g`` where the movers end."""
    side = []
    for v, sp in splits:
        for t, movers, _ in sp:
            s, off = _along(v.xy_final[t][movers], g, u)
            side.append(s[(off <= cfg.tool_px) & (np.abs(s) < cfg.axis_len_px)])
    sa = np.concatenate(side) if side else np.zeros(0)
    return -u if len(sa) and float(np.median(sa)) < 0 else u


OUTLINE_SIGMA_PX = 3.0  # outline_votes' structure tensor window (pixels of its images)


def outline_votes(first: np.ndarray, last: np.ndarray, g: np.ndarray, radius: float,
                  change: float, bins: int) -> np.ndarray | None:
    """The directions of the tool's outline near the goal, as a histogram.

    The tool's pixels are those whose colour changed by ``change`` or more in some channel
    from ``first`` (before the tool came) to ``last`` (the tool at the goal), cleaned of
    single pixels. Each pixel of their outline within ``radius`` of ``g`` votes for its
    tangent's direction (from the structure tensor of the blurred mask over
    :data:`OUTLINE_SIGMA_PX`), weighted by the outline's strength there. A head ends with
    its long sides parallel to the target's axis, whatever its texture and however few of
    its corners are tracked; the handle's sides lie across them and mostly outside
    ``radius``.

    Convention: bin ``i`` holds directions in ``[i, i + 1) * pi / bins`` of ``atan2(dy, dx)``
    in image pixels (y down), mod pi. None when no outline lies within ``radius``.

    Shapes:
        first, last (H, W, 3) uint8, g (2,) pixels of these images -> (bins,), sum 1
    """
    if first.shape != last.shape or first.ndim != 3:
        raise ValueError(f"first and last must be two (H, W, 3) images, got {first.shape} "
                         f"and {last.shape}")
    diff = np.abs(last.astype(np.int16) - first.astype(np.int16)).max(axis=-1)
    mask = (diff >= change).astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    mask = cv2.morphologyEx(cv2.morphologyEx(mask, cv2.MORPH_OPEN, k), cv2.MORPH_CLOSE, k)
    soft = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.0)
    gx = cv2.Sobel(soft, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(soft, cv2.CV_32F, 0, 1, ksize=3)
    h, w = mask.shape
    yy, xx = np.mgrid[0:h, 0:w]
    weight = np.hypot(gx, gy) * (np.hypot(xx - g[0], yy - g[1]) < radius)
    if not weight.sum() > 0:
        return None
    # the gradient's direction from the structure tensor over a few pixels: a pixel's own
    # gradient follows the staircase of an oblique edge (a 10 degree side voted 0-20)
    jxx, jyy, jxy = (cv2.GaussianBlur(a, (0, 0), OUTLINE_SIGMA_PX)
                     for a in (gx * gx, gy * gy, gx * gy))
    normal = 0.5 * np.arctan2(2.0 * jxy, jxx - jyy)
    tangent = np.mod(normal + np.pi / 2, np.pi)  # the outline runs across its gradient
    idx = (tangent / np.pi * bins).astype(np.int64) % bins
    votes = np.bincount(idx.ravel(), weights=weight.ravel(), minlength=bins)
    votes = votes + 0.5 * (np.roll(votes, 1) + np.roll(votes, -1))
    return votes / votes.sum()


def _outline_direction(videos: list[PreparedVideo], g: np.ndarray, cfg: MiningConfig,
                       objects: list[str]) -> np.ndarray | None:
    """The goal direction from the tool's outline at the end of each demonstration
    (:func:`outline_votes` of its first and last kept frames' line images), each demonstration
    once, the geometric mean over objects, its peak refined between bins; None when a video
    has no line images or an object's demonstrations show no outline near ``g``."""
    per_obj: dict[str, list[np.ndarray]] = {o: [] for o in objects}
    for v in videos:
        if v.line_images is None or len(v.line_images) < 2:
            return None
        s = v.line_images.shape[2] / v.size[0]  # video pixels -> line-image pixels
        votes = outline_votes(v.line_images[0], v.line_images[-1], g * s,
                              cfg.outline_px * s, cfg.outline_change, cfg.angle_bins)
        if votes is not None:
            per_obj[v.hammer].append(votes)
    if any(not per_obj[o] for o in objects):
        return None
    return _peak_direction(_agreement(np.stack([np.mean(per_obj[o], axis=0) for o in objects])),
                           refine=True)


def _along(p: np.ndarray, g: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position along ``u`` from ``g`` and distance from the axis, of points p (m, 2)."""
    d = p - g
    s = d @ u
    off = np.abs(d @ np.array([-u[1], u[0]]))
    return s, off


def _pairs(idx: np.ndarray, xy: np.ndarray, min_len: float) -> np.ndarray:
    if len(idx) < 2:
        return np.zeros((0, 2), np.int64)
    a, b = np.triu_indices(len(idx), 1)
    rows = np.stack([idx[a], idx[b]], 1)
    rows = rows[np.linalg.norm(xy[rows[:, 0]] - xy[rows[:, 1]], axis=1) >= min_len]
    return np.sort(rows, axis=1).astype(np.int64)


def _tool_by_rigid_motion(v: PreparedVideo, t: int, movers: np.ndarray, g: np.ndarray,
                          cfg: MiningConfig) -> np.ndarray:
    """The tool's features at ``g``'s place in frame ``t`` when none of them is tracked to the
    end itself (the face is the part that meets the target, and is often lost there): the
    movers that end near ``g`` carry the tool's motion t -> T, a similarity transform fitted
    to them (RANSAC) maps ``g`` back into frame ``t``, and the features there are the tool's."""
    n = int(v.count[t])
    xy, xf = v.xy[t, :n], v.xy_final[t, :n]
    near = movers[np.linalg.norm(xf[movers] - g, axis=1) <= cfg.rigid_px]
    if len(near) < 3:
        return np.zeros(0, np.int64)
    M, inl = cv2.estimateAffinePartial2D(xy[near].astype(np.float32), xf[near].astype(np.float32),
                                         method=cv2.RANSAC, ransacReprojThreshold=3.0)
    if M is None or int(inl.sum()) < 3:
        return np.zeros(0, np.int64)
    A, b = M[:, :2].astype(np.float64), M[:, 2].astype(np.float64)
    try:
        p = np.linalg.solve(A, g - b)
    except np.linalg.LinAlgError:
        return np.zeros(0, np.int64)
    moved = np.linalg.norm(xf - xy, axis=1) >= cfg.move_px  # tracked or not: on the tool
    d = np.linalg.norm(xy - p, axis=1)
    return np.where((d <= cfg.rigid_match_px) & (moved | ~v.ok_final[t, :n]))[0].astype(np.int64)


def _speed(v: PreparedVideo, t: int) -> np.ndarray:
    """The features' speed in frame ``t`` in the motion input's units (px per MOTION_DT in a
    640 x 480 view), 0 where the track to the next frame is lost. -> (count,)."""
    n = int(v.count[t])
    d = np.linalg.norm(v.xy_next[t, :n] - v.xy[t, :n], axis=1)
    d = np.where(v.ok_next[t, :n], d, 0.0)
    return d * (MOTION_DT / v.dt_next) / scale_for(v.size)


def _spread(v: PreparedVideo, t: int, tool: np.ndarray, cfg: MiningConfig,
            radius: float | None = None) -> np.ndarray:
    """``tool`` and the features of frame ``t`` within ``radius`` (default
    ``tool_spread_px``) of one of them whose motion to ``t + Delta`` is within
    ``tool_spread_motion_px`` of that one's (the same rigid part; a feature whose track to
    the next frame is lost does not join). -> sorted indices."""
    n = int(v.count[t])
    xy = v.xy[t, :n].astype(np.float64)
    disp = np.where(v.ok_next[t, :n, None], v.xy_next[t, :n] - v.xy[t, :n], np.nan)
    r = cfg.tool_spread_px if radius is None else radius
    near = np.linalg.norm(xy[:, None] - xy[tool][None], axis=-1) <= r
    with np.errstate(invalid="ignore"):
        along = np.linalg.norm(disp[:, None] - disp[tool][None], axis=-1) \
            <= cfg.tool_spread_motion_px
    joined = (near & along).any(axis=1)
    joined[tool] = True
    return np.where(joined)[0].astype(np.int64)


def frame_labels(v: PreparedVideo, t: int, goal: Goal, min_line_length: float,
                 cfg: MiningConfig | None = None) -> FrameLabels:
    """The features of frame ``t`` that the demonstration says are the task's (module doc):
    PP target = static features at ``g``; PP tool = the movers that end nearest ``g``; LL tool
    = pairs of movers that end on the goal axis on the tool side, parallel to it (the movers
    themselves: ``tool_line_nodes``); LL target =
    pairs of static features on the axis on the target side (the first one at ``g``), parallel
    to it (``target_parallel``). With ``tool_min_speed`` the tool's features (PP and LL) are
    only those moving at least that fast in frame ``t``: the demonstrations' still moments
    gave a sixth of the PP tool labels, and most of its wrong ones."""
    cfg = cfg or MiningConfig()
    movers, static = _movers_static(v, t, cfg)
    xy, xf = v.xy[t], v.xy_final[t]
    g, u = goal.point, goal.direction
    target = static[np.linalg.norm(xy[static] - g, axis=1) <= cfg.goal_px]
    tool = np.zeros(0, np.int64)
    if len(movers):
        dT = np.linalg.norm(xf[movers] - g, axis=1)
        best = float(dT.min())
        if best <= cfg.tool_px:
            tool = movers[dT <= best + cfg.tool_slack_px]
    if not len(tool):
        tool = _tool_by_rigid_motion(v, t, movers, g, cfg)
    s, off = _along(xf[movers], g, u) if len(movers) else (np.zeros(0), np.zeros(0))
    on_tool = movers[(off <= cfg.axis_px) & (s >= -cfg.axis_px) & (s <= cfg.axis_len_px)]
    s2, off2 = _along(xy[static], g, u) if len(static) else (np.zeros(0), np.zeros(0))
    on_target = static[(off2 <= cfg.target_axis_px) & (s2 <= cfg.goal_px)
                       & (s2 >= -cfg.target_len_px)]
    if cfg.tool_min_speed > 0:
        fast = _speed(v, t) >= cfg.tool_min_speed
        tool, on_tool = tool[fast[tool]], on_tool[fast[on_tool]]
    if cfg.tool_spread_px > 0 and len(tool):
        tool = _spread(v, t, tool, cfg)
    ignore = np.zeros(0, np.int64)
    if cfg.tool_ignore_px > 0 and len(tool):
        ignore = np.setdiff1d(_spread(v, t, tool, cfg, cfg.tool_ignore_px), tool)
    tl = _pairs(on_tool, xf, min_line_length)
    if len(tl):  # the line itself ends parallel to the axis, not just its two points near it
        d = xf[tl[:, 1]] - xf[tl[:, 0]]
        cos = np.abs(d @ u) / np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        tl = tl[cos >= np.cos(np.radians(cfg.parallel_deg))]
    gl = _pairs(on_target, xy, min_line_length)
    if len(gl) and len(target):  # the target line starts at the goal point (the nail's top)
        gl = gl[np.isin(gl, target).any(axis=1)]
    if len(gl) and cfg.target_parallel:  # and runs along the axis, not just near it
        d = xy[gl[:, 1]] - xy[gl[:, 0]]
        cos = np.abs(d @ u) / np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        gl = gl[cos >= np.cos(np.radians(cfg.parallel_deg))]
    return FrameLabels(np.sort(tool).astype(np.int64), np.sort(target).astype(np.int64),
                       tl, gl, np.sort(on_tool).astype(np.int64), ignore.astype(np.int64))
