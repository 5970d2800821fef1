"""How much of the demonstrations the agreed answer labels, and how much of it is right.

Training never reads the simulator's truth (:mod:`covgs_perception.learn.mining` works from
pixels and frame order); this report does, to measure the labels the order steps are trained
towards. Per hammer, over the training frames of :func:`~covgs_perception.learn.train.training_pool`
(the first ``train_until`` of each video) and per kind of label:

* ``frames``: the share of frames with at least one such label;
* ``per_frame``: labels per labelled frame;
* ``right``: the share of labels that pass the judge of issue 4 in that frame
  (:mod:`covgs_shared.judge`): a point within the projected radius of ``hammer.face_center``
  (PP tool) or ``nail.top`` (PP target) plus the margin; a line within the tube of
  ``hammer.head_axis`` or ``nail.axis`` and within 10 degrees of it; a lone line end
  (``tool_line_nodes``) within the tube of ``hammer.head_axis``.

``covgs eval labels --dataset DIR... [--config C] [--set KEY=VALUE]`` prints the table and
writes it as JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from covgs_shared.judge import in_tube, line_ok, point_ok

from covgs_perception.learn import data
from covgs_perception.learn.train import TrainConfig, training_pool

KINDS = ("pp_tool", "pp_target", "ll_tool", "ll_tool_nodes", "ll_target")


def label_quality(config: TrainConfig, datasets: list[str | Path]) -> dict[str, Any]:
    """``{"hammers": {hammer: {"frames": n, kind: {"frames", "per_frame", "right"}}}}`` over
    the demonstration datasets' training frames (module doc). Prepares them as training
    would (the cache is shared with it)."""
    opened = [data.open_dataset(d) for d in datasets]
    videos: list[data.PreparedVideo] = []
    truths: list[list[Any]] = []
    Ks: list[np.ndarray] = []
    for i, od in enumerate(opened):
        K = {c.name: np.asarray(c.K, np.float64) for c in od.ds.cameras}
        per_episode: dict[int, list[Any]] = {}
        for v in data.prepare_dataset(od, i, config.prep_config(), config.cache_dir):
            if v.episode not in per_episode:  # the truths alone when the dataset can
                read = getattr(od.ds, "truths", None)
                per_episode[v.episode] = (list(read(v.episode)) if callable(read) else
                                          [f.truth for f in od.ds.frames(v.episode)])
            videos.append(v)
            truths.append(per_episode[v.episode])
            Ks.append(K[v.camera])
    if not videos:
        raise ValueError("no demonstration videos in the datasets")
    pool = training_pool(config, videos)
    count: dict[str, dict[str, list[float]]] = {}
    for ref in pool.refs:
        v = videos[ref.video]
        lab = pool.labels(ref)
        if lab is None:
            continue
        tr, K, cam = truths[ref.video][int(v.frame[ref.t])], Ks[ref.video], v.camera
        xy = v.xy[ref.t].astype(np.float64)
        c = count.setdefault(v.hammer, {k: [0, 0, 0] for k in ("frames", *KINDS)})
        c["frames"][0] += 1
        oks = {
            "pp_tool": [point_ok(xy[i], tr, cam, K, "hammer.face_center") for i in lab.tool],
            "pp_target": [point_ok(xy[i], tr, cam, K, "nail.top") for i in lab.target],
            "ll_tool": [line_ok(xy[i], xy[j], tr, cam, K, "hammer.head_axis")
                        for i, j in lab.tool_lines],
            "ll_tool_nodes": list(in_tube(xy[lab.tool_line_nodes], tr, cam, K,
                                          "hammer.head_axis")),
            "ll_target": [line_ok(xy[i], xy[j], tr, cam, K, "nail.axis")
                          for i, j in lab.target_lines],
        }
        for k, ok in oks.items():
            if ok:
                c[k][0] += 1
                c[k][1] += len(ok)
                c[k][2] += int(np.sum(ok))
    out: dict[str, Any] = {}
    for h, c in sorted(count.items()):
        n = c["frames"][0]
        out[h] = {"frames": int(n)}
        for k in KINDS:
            f, m, r = c[k]
            out[h][k] = {"frames": f / n if n else float("nan"),
                         "per_frame": m / f if f else float("nan"),
                         "right": r / m if m else float("nan")}
    return {"hammers": out}


def table(report: dict[str, Any]) -> str:
    rows = ["| hammer | frames | " + " | ".join(KINDS) + " |",
            "|---|---|" + "---|" * len(KINDS)]
    for h, r in report["hammers"].items():
        cells = [f"{100 * r[k]['frames']:.1f}% x {r[k]['per_frame']:.1f}, "
                 f"{100 * r[k]['right']:.1f}% right" for k in KINDS]
        rows.append(f"| {h} | {r['frames']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def labels_main(argv: list[str] | None = None, prog: str = "covgs eval labels") -> int:
    from covgs_perception.learn.cli import config_from_args

    ap = argparse.ArgumentParser(
        prog=prog, description="the demonstrations' labels against the simulator's truth: "
        "the share of training frames labelled, labels per labelled frame, the share right")
    ap.add_argument("--dataset", nargs="+", required=True, help="demonstration dataset folders")
    ap.add_argument("--config", help="JSON file of TrainConfig fields")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override one TrainConfig field (repeatable)")
    ap.add_argument("--cache-dir", help="where prepared features are cached")
    ap.add_argument("--json", help="also write the report here")
    a = ap.parse_args(argv)
    a.task = a.seed = a.steps = None
    try:
        cfg = config_from_args(a)
        report = label_quality(cfg, list(a.dataset))
    except (ValueError, OSError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    print(table(report))
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1))
    return 0
