"""The oracle error source: the task's GeometricError computed from the simulator's ground truth.

It stands where perception stands (same message, own key), for testing the controller and as a
baseline: subscribes ``covgs/<robot>/sim/truth`` (Truth), publishes
``covgs/<robot>/oracle/error`` (GeometricError, ``source="oracle"``, ``image_seq`` =
``truth.frame_id``, ``image_stamp`` = ``truth.stamp``) and holds the token
``covgs/alive/oracle/<id>``. The error is ``load_task(task).truth_blocks(truth)``: the exact
psi of the projected keypoints, optionally with Gaussian pixel noise (``--noise-px``) and
wrong picks (``--outliers``: that share of the blocks, drawn anew each frame, take pixels up to
``--outlier-px`` away from the true ones) to stand in for a detector.

With ``--learned KINDS`` it is an ablation of the learned system: it also subscribes
``covgs/<robot>/perception/error`` and answers each learned error, once the Truth of its frame
is in, with the truth's blocks except those of the constraint kinds ``KINDS``, which stay the
learned ones (:func:`mixed_error`; ``source="oracle+learned"``). So the trials can tell which
constraint's selection keeps the learned system from the goal (``covgs eval trials --errors
perception --truth-for KINDS``), paced by perception as the learned system is.

Run: ``python -m covgs_controller.oracle [--task hammering] [--cameras left,right] <session flags>``
or ``covgs controller --oracle-service ...``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Collection
from typing import Any

import numpy as np
from covgs_shared.bus import Node, SessionArgs, add_session_args, run_forever
from covgs_shared.messages import ConstraintBlock, GeometricError, Truth
from covgs_shared.task import TaskSpec, load_task

log = logging.getLogger("covgs.oracle")


def oracle_error(task: TaskSpec, truth: Truth, cameras: list[str] | None = None,
                 noise_px: float = 0.0, rng: np.random.Generator | None = None,
                 outliers: float = 0.0, outlier_px: float = 150.0) -> GeometricError:
    """The GeometricError of one Truth frame (pure). With ``noise_px`` each selected pixel gets
    N(0, noise_px^2) noise before psi is evaluated; with ``outliers`` each block is, with that
    probability, a wrong pick: its pixels move by U(-outlier_px, outlier_px) each."""
    if not 0.0 <= outliers <= 1.0:
        raise ValueError(f"outliers must be in [0, 1], got {outliers}")
    blocks = task.truth_blocks(truth, cameras)
    if noise_px > 0 or outliers > 0:
        rng = rng or np.random.default_rng()
        noisy = []
        # truth_blocks lists, per camera, one block per constraint in task order
        for i, b in enumerate(blocks):
            spec = task.constraints[i % len(task.constraints)]
            px = b.pixels + (rng.normal(0.0, noise_px, b.pixels.shape) if noise_px > 0 else 0.0)
            if outliers > 0 and rng.random() < outliers:
                px = px + rng.uniform(-outlier_px, outlier_px, px.shape)
            noisy.append(ConstraintBlock(name=b.name, kind=b.kind, camera=b.camera,
                                         error=spec.error(px), pixels=px, scores=b.scores))
        blocks = noisy
    return GeometricError(task=task.name, error=GeometricError.stack(blocks), blocks=blocks,
                          image_seq=truth.frame_id, image_stamp=truth.stamp, source="oracle",
                          episode=truth.episode)


def mixed_error(task: TaskSpec, truth: Truth, learned: GeometricError,
                learned_kinds: Collection[str]) -> GeometricError:
    """The oracle's error of ``truth``'s frame with the blocks of the constraint kinds
    ``learned_kinds`` taken from ``learned``, the learned error of the same frame (pure).

    Blocks keep the oracle's order (camera-major, constraints in task order) over the cameras
    of ``learned``; the stamp, latency and model are the learned error's, since the controller
    then sees the learned system's timing. Raises ValueError when the two describe other
    frames, or when ``learned`` lacks a block of a learned kind."""
    if learned.image_seq != truth.frame_id:
        raise ValueError(f"the learned error is of frame {learned.image_seq}, the truth of "
                         f"frame {truth.frame_id}")
    cams = list(dict.fromkeys(b.camera for b in learned.blocks))
    own = {(b.camera, b.name): b for b in learned.blocks}
    blocks = []
    for b in task.truth_blocks(truth, cams):
        if b.kind in learned_kinds:
            if (b.camera, b.name) not in own:
                raise ValueError(f"the learned error has no block {b.name!r} of camera "
                                 f"{b.camera!r}")
            b = own[(b.camera, b.name)]
        blocks.append(b)
    msg = GeometricError(task=task.name, error=GeometricError.stack(blocks), blocks=blocks,
                         image_seq=truth.frame_id, image_stamp=learned.image_stamp,
                         source="oracle+learned", model=learned.model, episode=truth.episode)
    msg.latency = learned.latency
    return msg


def check_mixed_kinds(task: TaskSpec, kinds: Collection[str]) -> None:
    """Raises ValueError unless ``kinds`` are constraint kinds of ``task``, some but not all
    of them: either side of a mix, the learned kinds (``--learned``) or the truth's
    (``covgs eval trials --truth-for``)."""
    have = [c.kind for c in task.constraints]
    bad = [k for k in kinds if k not in have]
    if bad:
        raise ValueError(f"{', '.join(bad)}: not a constraint kind of task {task.name!r} "
                         f"(its kinds: {', '.join(have)})")
    if not kinds or set(have) <= set(kinds):
        raise ValueError(f"the kinds must be some of the task's, not none or all "
                         f"({', '.join(have)}): that is the oracle, or perception")


class FramePairs:
    """Pairs learned errors with the Truth of their frame (``image_seq == frame_id``),
    whichever arrives first; holds the newest ``keep`` unpaired of each, drops older ones."""

    def __init__(self, keep: int = 64) -> None:
        self.keep = keep
        self._truths: dict[int, Truth] = {}
        self._learned: dict[int, GeometricError] = {}
        self._lock = threading.Lock()
        self.dropped = 0

    def add_truth(self, truth: Truth) -> tuple[Truth, GeometricError] | None:
        with self._lock:
            learned = self._learned.pop(truth.frame_id, None)
            if learned is None:
                self._hold(self._truths, truth.frame_id, truth)
                return None
            return truth, learned

    def add_learned(self, learned: GeometricError) -> tuple[Truth, GeometricError] | None:
        with self._lock:
            truth = self._truths.pop(learned.image_seq, None)
            if truth is None:
                self._hold(self._learned, learned.image_seq, learned)
                return None
            return truth, learned

    def _hold(self, store: dict[int, Any], key: int, value: Any) -> None:
        store[key] = value
        for k in sorted(store)[:-self.keep]:
            del store[k]
            self.dropped += 1


class OracleService:
    def __init__(self, args: SessionArgs, task: str = "hammering", cameras: list[str] | None = None,
                 noise_px: float = 0.0, seed: int | None = None, instance: str | None = None,
                 outliers: float = 0.0, outlier_px: float = 150.0,
                 learned_kinds: Collection[str] = ()) -> None:
        self.task = load_task(task)
        self.learned_kinds = list(learned_kinds)
        if self.learned_kinds:
            check_mixed_kinds(self.task, self.learned_kinds)
        self.pairs = FramePairs()
        self.cameras = cameras
        self.noise_px = noise_px
        self.outliers = outliers
        self.outlier_px = outlier_px
        self.rng = np.random.default_rng(seed)
        self.node = Node("oracle", args, instance=instance)
        self.keys = self.node.keys
        self.pub = self.node.publisher(self.keys.oracle_error, GeometricError, express=True)
        self.node.subscribe(self.keys.sim_truth, Truth, self._on_truth)
        if self.learned_kinds:
            self.node.subscribe(self.keys.perception_error, GeometricError, self._on_learned)

    def _on_truth(self, truth: Truth, key: str) -> None:
        if self.learned_kinds:
            self._publish_mixed(self.pairs.add_truth(truth))
            return
        t0 = time.monotonic()
        msg = oracle_error(self.task, truth, self.cameras, self.noise_px, self.rng,
                           self.outliers, self.outlier_px)
        msg.latency = time.monotonic() - t0
        self.pub.put(msg)

    def _on_learned(self, learned: GeometricError, key: str) -> None:
        self.node.counters.inc("learned_errors")
        self._publish_mixed(self.pairs.add_learned(learned))

    def _publish_mixed(self, pair: tuple[Truth, GeometricError] | None) -> None:
        self.node.counters.set("unpaired_dropped", self.pairs.dropped)
        if pair is None:
            return
        try:
            msg = mixed_error(self.task, *pair, self.learned_kinds)
        except ValueError as e:  # a learned error without a block: counted, never a crash
            self.node.counters.inc("mixed_errors_failed")
            log.warning("frame %d: %s", pair[0].frame_id, e)
            return
        self.pub.put(msg)
        self.node.counters.inc("mixed_published")

    def start(self) -> None:
        learned = f" learned={','.join(self.learned_kinds)}" if self.learned_kinds else ""
        self.node.ready(f"task={self.task.name} noise_px={self.noise_px:g} "
                        f"outliers={self.outliers:g}{learned}")


def main(argv: list[str] | None = None, prog: str = "python -m covgs_controller.oracle") -> int:
    p = argparse.ArgumentParser(prog=prog, description="GeometricError from simulator ground truth.")
    p.add_argument("--task", default="hammering", help="task name or YAML file (default hammering)")
    p.add_argument("--cameras", default="", help="comma-separated cameras to use (default: all)")
    p.add_argument("--noise-px", type=float, default=0.0, help="Gaussian pixel noise, std in px")
    p.add_argument("--outliers", type=float, default=0.0,
                   help="share of the blocks that are wrong picks, drawn anew each frame")
    p.add_argument("--outlier-px", type=float, default=150.0,
                   help="how far (px, each coordinate, uniform) a wrong pick's pixels are off")
    p.add_argument("--seed", type=int, default=None, help="seed of the noise")
    p.add_argument("--learned", default="",
                   help="comma-separated constraint kinds whose blocks come from perception's "
                        "errors, the rest from the truth (an ablation; answers each learned error)")
    add_session_args(p)
    ns = p.parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cams = [c for c in ns.cameras.split(",") if c] or None
    if not 0.0 <= ns.outliers <= 1.0:
        p.error(f"--outliers must be in [0, 1], got {ns.outliers}")
    learned = [k.strip() for k in ns.learned.split(",") if k.strip()]
    if learned:
        try:
            check_mixed_kinds(load_task(ns.task), learned)
        except ValueError as e:
            p.error(f"--learned: {e}")
    svc = OracleService(SessionArgs.from_namespace(ns), ns.task, cams, ns.noise_px, ns.seed,
                        outliers=ns.outliers, outlier_px=ns.outlier_px, learned_kinds=learned)
    svc.start()
    run_forever(svc.node)
    return 0


if __name__ == "__main__":
    sys.exit(main())
