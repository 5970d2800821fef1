"""``covgs train``: train a task model locally on demonstration datasets."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from covgs_perception.learn.train import TrainCallbacks, TrainConfig, TrainingStopped, TrainResult, train


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def config_from_args(a: argparse.Namespace) -> TrainConfig:
    d: dict[str, Any] = {}
    if a.config:
        d.update(json.loads(Path(a.config).read_text()))
    for item in a.set or []:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        k, v = item.split("=", 1)
        d[k.strip()] = _parse_value(v)
    for k in ("task", "seed", "steps"):
        v = getattr(a, k)
        if v is not None:
            d[k] = v
    if a.cache_dir:
        d["cache_dir"] = a.cache_dir
    return TrainConfig.from_dict(d)


def add_train_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--dataset", nargs="+", required=True, help="demonstration dataset folders")
    ap.add_argument("--task", default=None, help="task name or task YAML (default hammering)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--config", help="JSON file of TrainConfig fields")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override one TrainConfig field (repeatable)")
    ap.add_argument("--cache-dir", help="where prepared features are cached")
    ap.add_argument("--checkpoint", help="checkpoint file (default MODEL.ckpt)")
    ap.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")


def run_training(a: argparse.Namespace, out: Path, prog: str) -> TrainResult | None:
    try:
        cfg = config_from_args(a)
    except (ValueError, OSError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None
    bar: Any = None
    if not a.quiet:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, desc="train", unit="step", file=sys.stderr)
    last: dict[str, float] = {}

    def progress(step: int, total: int) -> None:
        if bar is not None:
            bar.n = step
            if step % 10 == 0 or step == total:
                keys = ("loss/point_to_point/expected", "loss/line_to_line/expected")
                bar.set_postfix({k.split("/")[1][:5]: f"{last[k]:.3f}" for k in keys if k in last})
            bar.refresh()

    def log(line: str) -> None:
        if bar is not None:
            bar.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr)

    def on_metric(k: str, v: float, step: int) -> None:
        last[k] = v

    ckpt = Path(a.checkpoint) if a.checkpoint else out.with_suffix(".ckpt")
    try:
        res = train(cfg, list(a.dataset), out, TrainCallbacks(progress, on_metric, log),
                    checkpoint=ckpt, resume=a.resume)
    except TrainingStopped as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None
    finally:
        if bar is not None:
            bar.close()
    return res


def train_main(argv: list[str] | None = None, prog: str = "covgs train") -> int:
    ap = argparse.ArgumentParser(prog=prog, description="train a CoVGS-IL task model locally")
    add_train_args(ap)
    ap.add_argument("--out", required=True, help="model file to write")
    a = ap.parse_args(argv)
    res = run_training(a, Path(a.out), prog)
    if res is None:
        return 1
    print(f"model {res.model_path} ({res.seconds:.0f}s, {res.steps} steps); "
          f"curves {res.curves_path}")
    for k, v in sorted(res.metrics.items()):
        print(f"  {k:40s} {v:.4f}")
    return 0
