"""Run-time filtering of a constraint's choice over time: the mode of the recent top-1 picks.

The selector picks each frame afresh. Where it is right in most frames but not all, the error
it sends jumps to another pair of features in the frames between, and a visual servo that
reads those jumps as motion of the task learns a wrong Jacobian. :class:`VoteFilter` sends
instead the choice the selector made *most often lately*, followed from frame to frame while
other picks come and go:

- every choice seen lately is a *hypothesis*: its nodes' pixels and its votes;
- each frame, every hypothesis moves with the image (``flow``; not with ``follow=False``, for
  the choices of a target that stands still before a fixed camera), its votes decay by ``decay``,
  and the frame's top-1 pick adds one vote to the hypothesis it matches (each node within
  ``radius`` pixels) or starts a new one. The matched hypothesis's pixels become the pick's
  (so following does not drift), or with ``smooth`` > 0 the blend
  ``smooth * followed + (1 - smooth) * pick``: the same choice is a different keypoint of the
  same part from frame to frame (within ``radius``), and the blend averages those jumps out
  of the error while the flow carries the hypothesis along with the motion, so it lags
  nothing that the flow follows;
- the output is the hypothesis with the most votes; the current one stays until another has
  strictly more (no flipping between equals);
- with ``turn`` > 0 (a line's filter: a hammer's tool line) the line sent is the output turned
  about its midpoint to the blend of its own direction and the direction of the line sent the
  frame before, followed into this frame by the flow, ``turn`` the latter's share
  (:func:`blend_direction`): an exponential smoothing of the direction. A wrong tool line is
  mostly a diagonal across the head's side from a corner of its face, off the axis one way or
  the other from one stretch of frames to the next, and the mode sends each one whole.

A pick made every frame holds ``1 / (1 - decay)`` votes in the steady state: with ``decay``
0.8, a new choice takes over from such a one after it has been picked three or four frames
running, while single-frame picks never do. Nothing here knows about images or torch: ``flow`` maps pixels
of the previous frame to this one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: previous-frame pixels (M, 2) -> this frame's (M, 2), NaN where they cannot be followed
Flow = Callable[[np.ndarray], np.ndarray]

MIN_VOTES = 0.05  # a hypothesis decayed below this is forgotten


@dataclass
class Hypothesis:
    xy: np.ndarray  # (k, 2) pixels of the choice's nodes, in graph-node order
    votes: float


class VoteFilter:
    """The temporal mode of one constraint's picks on one camera (see the module doc).

    Shapes: picks and outputs (k, 2) pixels in graph-node order, k fixed per filter.
    """

    def __init__(self, decay: float, radius: float, max_hypotheses: int = 8,
                 follow: bool = True, smooth: float = 0.0, turn: float = 0.0) -> None:
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"decay must be in [0, 1), got {decay}")
        if not 0.0 <= smooth < 1.0:
            raise ValueError(f"smooth must be in [0, 1), got {smooth}")
        if radius <= 0:
            raise ValueError(f"radius must be > 0, got {radius}")
        self.decay = float(decay)
        self.radius = float(radius)
        self.max_hypotheses = int(max_hypotheses)
        self.follow = follow  # False: the choices stand still between frames (a fixed target)
        self.smooth = float(smooth)  # the followed pixels' share in a matched hypothesis's new ones
        if not 0.0 <= turn < 1.0:
            raise ValueError(f"turn must be in [0, 1), got {turn}")
        self.turn = float(turn)  # a line's output: the kept share of its followed direction
        self._turned: np.ndarray | None = None  # the line sent last (turn > 0), followed
        self.hypotheses: list[Hypothesis] = []
        self._current: Hypothesis | None = None

    def reset(self) -> None:
        self.hypotheses = []
        self._current = None
        self._turned = None

    @property
    def current(self) -> np.ndarray | None:
        """The choice sent last (k, 2), None when there is none."""
        return None if self._current is None else self._current.xy.copy()

    def update(self, pick: np.ndarray | None, flow: Flow | None,
               hold: bool = False) -> np.ndarray | None:
        """One frame: ``pick`` (k, 2) the selector's top-1 (None: it found none), ``flow`` from
        the previous frame to this one (None: the frames are not related, start afresh).
        ``hold``: this frame's pick is not to be believed (the target is covered by the tool),
        so the votes stay as they are and the pick adds none. Returns the filtered choice
        (k, 2), None when there is none."""
        if flow is None:
            self.reset()
        elif hold:
            return self.current
        elif self.hypotheses and self.follow:
            self._follow(flow)
        for h in self.hypotheses:
            h.votes *= self.decay
        if pick is not None and np.isfinite(pick).all():
            pick = np.asarray(pick, np.float64)
            match = self._match(pick)
            if match is None:
                match = Hypothesis(pick.copy(), 0.0)
                self.hypotheses.append(match)
            match.xy = self.smooth * match.xy + (1.0 - self.smooth) * pick
            match.votes += 1.0
        self.hypotheses = [h for h in self.hypotheses if h.votes >= MIN_VOTES]
        self.hypotheses.sort(key=lambda h: -h.votes)
        del self.hypotheses[self.max_hypotheses:]
        if not self.hypotheses:
            # nothing sent this frame, so the next line has no previous one to turn towards
            self._current = None
            self._turned = None
            return None
        best = self.hypotheses[0]
        if self._current is None or not any(h is self._current for h in self.hypotheses) \
                or best.votes > self._current.votes:
            self._current = best
        out = self._current.xy.copy()
        if self.turn > 0 and out.shape == (2, 2):
            if self._turned is not None:
                out = blend_direction(out, self._turned, self.turn)
            self._turned = out.copy()
        return out

    def _follow(self, flow: Flow) -> None:
        if self._turned is not None:  # the sent line moves with the image as the choices do
            turned = np.asarray(flow(self._turned), np.float64)
            self._turned = turned if np.isfinite(turned).all() else None
        k = self.hypotheses[0].xy.shape[0]
        moved = np.asarray(flow(np.concatenate([h.xy for h in self.hypotheses])), np.float64)
        kept = []
        for i, h in enumerate(self.hypotheses):
            xy = moved[i * k:(i + 1) * k]
            if np.isfinite(xy).all():  # a choice with a node lost from view is forgotten
                h.xy = xy
                kept.append(h)
        self.hypotheses = kept

    def _match(self, pick: np.ndarray) -> Hypothesis | None:
        best, best_d = None, self.radius
        for h in self.hypotheses:
            d = float(np.linalg.norm(h.xy - pick, axis=1).max())
            if d <= best_d:
                best, best_d = h, d
        return best


def _doubled(d: np.ndarray) -> np.ndarray:
    """(cos 2t, sin 2t) of a direction d (2,) without trigonometry; zero for a null one."""
    n2 = float(d @ d)
    if n2 < 1e-12:
        return np.zeros(2)
    return np.array([d[0] * d[0] - d[1] * d[1], 2.0 * d[0] * d[1]]) / n2


def _turned_to(xy: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``xy`` (2, 2) turned about its midpoint to the direction whose doubled angle is along
    ``m`` (2,), length and sense kept; unchanged for a null ``m`` or a line under a pixel."""
    d = xy[1] - xy[0]
    half = 0.5 * float(np.linalg.norm(d))
    if half < 0.5 or float(m @ m) < 1e-18:
        return xy.copy()
    t = 0.5 * np.arctan2(m[1], m[0])
    u = np.array([np.cos(t), np.sin(t)])
    if float(u @ d) < 0:
        u = -u
    mid = 0.5 * (xy[0] + xy[1])
    return np.stack([mid - half * u, mid + half * u])


def blend_direction(xy: np.ndarray, before: np.ndarray, keep: float) -> np.ndarray:
    """The line ``xy`` (2, 2) turned about its midpoint to the blend of its direction and
    the direction of ``before`` (2, 2), with ``keep`` the share of the latter, its length and
    sense kept.

    .. math::
        \\bar\\theta = \\tfrac12 \\operatorname{atan2}\\big(k \\sin 2\\theta_b + (1 - k) \\sin
        2\\theta_x,\\; k \\cos 2\\theta_b + (1 - k) \\cos 2\\theta_x\\big)

    Doubled angles make the blend independent of the order a line's points are listed in.
    Unchanged when either line is shorter than a pixel or the two are perpendicular with
    ``keep`` one half (no mean direction).

    Shapes: xy, before (2, 2) -> (2, 2).
    """
    xy = np.asarray(xy, np.float64)
    before = np.asarray(before, np.float64)
    if xy.shape != (2, 2) or before.shape != (2, 2):
        raise ValueError(f"blend_direction needs two lines (2, 2), got {xy.shape}, "
                         f"{before.shape}")
    db = before[1] - before[0]
    if float(db @ db) < 1.0:
        return xy.copy()
    return _turned_to(xy, keep * _doubled(db) + (1.0 - keep) * _doubled(xy[1] - xy[0]))


def feature_flow(xy: np.ndarray, xy_before: np.ndarray, radius: float) -> Flow:
    """A :data:`Flow` from a frame's features: a pixel moves by the median displacement of the
    features that were within ``radius`` of it in the previous frame (NaN when none was).

    Features move with the surface they lie on, so a point between corners of the hammer
    moves with the hammer. Shapes: xy, xy_before (N, 2) (NaN rows: lost tracks).
    """
    xy = np.asarray(xy, np.float64)
    before = np.asarray(xy_before, np.float64)
    ok = np.isfinite(before).all(axis=1) & np.isfinite(xy).all(axis=1)
    xy, before = xy[ok], before[ok]
    shift = xy - before

    def flow(points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, np.float64).reshape(-1, 2)
        out = np.full_like(pts, np.nan)
        if not len(before):
            return out
        d = np.linalg.norm(pts[:, None, :] - before[None, :, :], axis=-1)  # (M, N)
        for i in range(len(pts)):
            near = d[i] <= radius
            if near.any():
                out[i] = pts[i] + np.median(shift[near], axis=0)
        return out

    return flow
