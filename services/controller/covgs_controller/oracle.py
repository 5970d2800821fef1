"""The oracle error source: the task's GeometricError computed from the simulator's ground truth.

It stands where perception stands (same message, own key), for testing the controller and as a
baseline: subscribes ``covgs/<robot>/sim/truth`` (Truth), publishes
``covgs/<robot>/oracle/error`` (GeometricError, ``source="oracle"``, ``image_seq`` =
``truth.frame_id``, ``image_stamp`` = ``truth.stamp``) and holds the token
``covgs/alive/oracle/<id>``. The error is ``load_task(task).truth_blocks(truth)``: the exact
psi of the projected keypoints, optionally with Gaussian pixel noise (``--noise-px``) and
wrong picks (``--outliers``: that share of the blocks, drawn anew each frame, take pixels up to
``--outlier-px`` away from the true ones) to stand in for a detector.

Run: ``python -m covgs_controller.oracle [--task hammering] [--cameras left,right] <session flags>``
or ``covgs controller --oracle-service ...``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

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


class OracleService:
    def __init__(self, args: SessionArgs, task: str = "hammering", cameras: list[str] | None = None,
                 noise_px: float = 0.0, seed: int | None = None, instance: str | None = None,
                 outliers: float = 0.0, outlier_px: float = 150.0) -> None:
        self.task = load_task(task)
        self.cameras = cameras
        self.noise_px = noise_px
        self.outliers = outliers
        self.outlier_px = outlier_px
        self.rng = np.random.default_rng(seed)
        self.node = Node("oracle", args, instance=instance)
        self.keys = self.node.keys
        self.pub = self.node.publisher(self.keys.oracle_error, GeometricError, express=True)
        self.node.subscribe(self.keys.sim_truth, Truth, self._on_truth)

    def _on_truth(self, truth: Truth, key: str) -> None:
        t0 = time.monotonic()
        msg = oracle_error(self.task, truth, self.cameras, self.noise_px, self.rng,
                           self.outliers, self.outlier_px)
        msg.latency = time.monotonic() - t0
        self.pub.put(msg)

    def start(self) -> None:
        self.node.ready(f"task={self.task.name} noise_px={self.noise_px:g} "
                        f"outliers={self.outliers:g}")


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
    add_session_args(p)
    ns = p.parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cams = [c for c in ns.cameras.split(",") if c] or None
    if not 0.0 <= ns.outliers <= 1.0:
        p.error(f"--outliers must be in [0, 1], got {ns.outliers}")
    svc = OracleService(SessionArgs.from_namespace(ns), ns.task, cams, ns.noise_px, ns.seed,
                        outliers=ns.outliers, outlier_px=ns.outlier_px)
    svc.start()
    run_forever(svc.node)
    return 0


if __name__ == "__main__":
    sys.exit(main())
