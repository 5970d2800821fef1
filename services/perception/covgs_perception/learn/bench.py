"""Benchmarks: selection frames per second against N keypoints, and full training time.

``covgs bench selection``: PP and LL selection together on one 640x480 image for
N = 50, 100, 200, 400 keypoints, and the growth exponent ``a`` of ``cost ~ N^a`` (a least
squares fit of log time on log N). Timed twice: the selection from features on (node
encoders, pruning, graph encoders), and with the ORB extraction. Also timed: the model's own
run-time extraction (``run_keypoints`` with its ORB grid, what perception does to each camera
image before it selects among at most ``run_nodes`` of them). Without ``--model`` the model
is an untrained one of the default training configuration (its architecture, line pixels and
ensemble size: what a trained default model costs). Each figure is the median of the repeats.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from covgs_shared.task import load_task

from covgs_perception.learn.features import FeatureExtractor, Features, line_image
from covgs_perception.learn.model import TaskModel, build_functions, load_model, parse_settings


def clutter_image(width: int = 640, height: int = 480, seed: int = 0) -> np.ndarray:
    """A textured image with plenty of corners (when no dataset frame is given)."""
    rng = np.random.default_rng(seed)
    img = np.full((height, width, 3), 110, np.uint8)
    for _ in range(400):
        c = tuple(int(x) for x in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        s = int(rng.integers(3, 25))
        cv2.rectangle(img, (x, y), (x + s, y + int(rng.integers(3, 25))), c, -1)
    return img


def growth_exponent(ns: list[float], times: list[float]) -> float | None:
    """The slope of log time over log N; None with fewer than two distinct N (no slope)."""
    if len(set(ns)) < 2:
        return None
    return float(np.polyfit(np.log(ns), np.log(times), 1)[0])


def _median_time(fn: Any, repeats: int) -> float:
    """The median of ``repeats`` timed calls (s): a shared machine's hiccups do not move it."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench_selection(model: TaskModel, image: np.ndarray, ns: list[int], repeats: int
                    ) -> dict[str, Any]:
    rows = []
    for n in ns:
        base = FeatureExtractor(n, model.cfg.patch_size, fast_threshold=5, oversample=2.0,
                                context=model.cfg.context)

        def ext(img: np.ndarray, base: FeatureExtractor = base) -> Features:
            feats = base(img)
            if model.cfg.line_pixels:
                feats.line_image = line_image(img)
            return feats

        feats = ext(image)
        model.select_features(feats)  # warm-up
        t_sel = _median_time(lambda f=feats: model.select_features(f), repeats)
        t_all = _median_time(lambda: model.select_features(ext(image)), repeats)
        rows.append({"n": n, "n_found": len(feats), "select_ms": 1e3 * t_sel,
                     "fps": 1.0 / t_sel, "with_orb_ms": 1e3 * t_all, "fps_with_orb": 1.0 / t_all})
    found = [float(r["n_found"]) for r in rows]
    run_ext = model.new_extractor()
    run_feats = run_ext(image)
    extraction = {"keypoints": len(run_feats), "run_keypoints": run_ext.max_keypoints,
                  "extract_ms": 1e3 * _median_time(lambda: run_ext(image), repeats)}
    return {"rows": rows, "run_time_extraction": extraction,
            "exponent": growth_exponent(found, [r["select_ms"] for r in rows]),
            "exponent_with_orb": growth_exponent(found, [r["with_orb_ms"] for r in rows])}


def main(argv: list[str] | None = None, prog: str = "covgs bench selection") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="a model file (default: an untrained model of the default "
                    "training configuration, same cost)")
    ap.add_argument("--members", type=int, default=None,
                    help="ensemble members of the untrained model (default: TrainConfig's)")
    ap.add_argument("--task", default="hammering")
    ap.add_argument("--image", help="an image file to select on (default: synthetic clutter)")
    ap.add_argument("--n", type=int, nargs="+", default=[50, 100, 200, 400])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a run-time setting of the model (repeat; see covgs eval selection)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    if a.model:
        model = load_model(a.model)
    else:
        from covgs_perception.learn.train import TrainConfig

        task = load_task(a.task)
        defaults = TrainConfig(task=a.task)
        cfg = defaults.model_config()
        members = defaults.ensemble if a.members is None else a.members
        if members < 1:
            print(f"{prog}: --members must be >= 1", file=sys.stderr)
            return 2
        model = TaskModel(task, cfg, build_functions(task, cfg, members))
    try:
        model.set_run_time(**parse_settings(a.set))
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    if a.image:
        bgr = cv2.imread(a.image)
        if bgr is None:
            print(f"{prog}: cannot read {a.image}", file=sys.stderr)
            return 2
        image = np.ascontiguousarray(bgr[..., ::-1])
    else:
        image = clutter_image()
    res = bench_selection(model, image, a.n, a.repeats)
    print(f"{'N':>5} {'found':>5} {'select ms':>10} {'fps':>7} {'+ORB ms':>9} {'fps':>7}")
    for r in res["rows"]:
        print(f"{r['n']:5d} {r['n_found']:5d} {r['select_ms']:10.2f} {r['fps']:7.1f} "
              f"{r['with_orb_ms']:9.2f} {r['fps_with_orb']:7.1f}")
    ex = res["run_time_extraction"]
    print(f"the model's run-time extraction: {ex['extract_ms']:.2f} ms an image "
          f"({ex['keypoints']} keypoints: run_keypoints {ex['run_keypoints']} over the ORB "
          "grid, and the fine tiles' extras)")
    if res["exponent"] is None:
        print(f"growth exponent: needs two or more --n; threads {a.threads}")
    else:
        print(f"growth exponent: {res['exponent']:.2f} (selection), "
              f"{res['exponent_with_orb']:.2f} (with ORB); threads {a.threads}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2))
    return 0


def training_breakdown(metrics: dict[str, float]) -> str:
    """Where a training's time went, from its metrics: the shared preparation and each
    ensemble member's run (its own data loading included), or a single run's data and steps."""
    members = sorted((int(k.split("/")[0][6:]), v) for k, v in metrics.items()
                     if k.startswith("member") and k.endswith("/train_seconds"))
    if members:
        prep = metrics.get("prep_seconds")
        head = f"preparation {prep:.0f} s; " if prep is not None else ""
        return head + "members " + ", ".join(f"{i}: {v:.0f} s" for i, v in members)
    data_s = metrics.get("data_seconds")
    if data_s is None:
        return "(no breakdown in this model's metrics)"
    return f"data {data_s:.0f} s, steps {metrics['train_seconds'] - data_s:.0f} s"


def training_main(argv: list[str] | None = None, prog: str = "covgs bench training") -> int:
    """Time a full training run (data preparation included unless cached)."""
    from covgs_perception.learn.cli import add_train_args, run_training

    ap = argparse.ArgumentParser(prog=prog, description="time a full CoVGS-IL training run")
    add_train_args(ap)
    ap.add_argument("--out", help="model file (default: a temporary one)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(a.out) if a.out else Path(tmp) / "bench_model.pt"
        t0 = time.monotonic()
        res = run_training(a, out, prog)
        if res is None:
            return 1
        total = time.monotonic() - t0
    print(f"training: {total:.1f}s wall ({total / 60:.1f} min) for {res.steps} steps on "
          f"{len(a.dataset)} datasets; target < 900 s")
    print(f"  {training_breakdown(res.metrics)}")
    return 0
