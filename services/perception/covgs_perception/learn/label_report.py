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

Every label rests on what the demonstrations of a camera were found to agree on
(:func:`~covgs_perception.learn.mining.find_goals`), so the report also measures that
(``goals``, per camera): the mined goal point's distance from the projected ``nail.top``
(``point_off_px``) and the mined axis direction's angle from the projected ``nail.axis``
(``direction_off_deg``, unsigned, 0-90). The line labels only take lines within
``MiningConfig.parallel_deg`` (5 degrees) of the mined axis, so an axis a few degrees off
loses most of them and labels the wrong ones.

The labels rest on the features' flow tracks to the video's end (``xy_final``), so the
report also measures the tracks (``tracks``): of the features within the projected region
of ``hammer.face_center`` in a training frame, the share tracked to the end
(``face_tracked``), the share of those that end within that region at the last frame
(``face_end_right``), and the median offset of their ends from it along the head, towards
its back (``face_end_along_px``, pixels; positive: the track lagged behind the face). A track
on a plain head lags along its edges when the head moves along them, as it does on the way
down to the nail (the aperture problem of Lucas-Kanade): such a face feature ends up the
head, too far from the goal point to be labelled as the tool's.

``covgs eval labels --dataset DIR... [--config C] [--set KEY=VALUE]`` prints the tables and
writes them as JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from covgs_shared.judge import in_tube, line_ok, point_ok, truth_px

from covgs_perception.learn import data
from covgs_perception.learn.train import TrainConfig, training_pool

KINDS = ("pp_tool", "pp_target", "ll_tool", "ll_tool_nodes", "ll_target")


def label_quality(config: TrainConfig, datasets: list[str | Path]) -> dict[str, Any]:
    """``{"hammers": {hammer: {"frames": n, kind: {"frames", "per_frame", "right"}}},
    "tracks": {hammer: {"face_features", "face_tracked", "face_end_right",
    "face_end_along_px"}}}`` over the demonstration datasets' training frames (module doc).
    Prepares them as training would (the cache is shared with it)."""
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
    first: dict[str, tuple[Any, np.ndarray]] = {}  # camera -> its first frame's truth, K
    for i, v in enumerate(videos):
        first.setdefault(v.camera, (truths[i][int(v.frame[0])], Ks[i]))
    goals = {cam: _goal_against_truth(g, *first[cam], cam)
             for cam, g in sorted(pool.goals.items())}
    count: dict[str, dict[str, list[float]]] = {}
    faces: dict[str, list[tuple[bool, bool, float]]] = {}
    for ref in pool.refs:
        v = videos[ref.video]
        tr, K, cam = truths[ref.video][int(v.frame[ref.t])], Ks[ref.video], v.camera
        faces.setdefault(v.hammer, []).extend(
            _face_tracks(v, ref.t, tr, truths[ref.video][int(v.frame[-1])], K))
        lab = pool.labels(ref)
        if lab is None:
            continue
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
    return {"hammers": out, "tracks": {h: _track_summary(f) for h, f in sorted(faces.items())},
            "goals": goals}


def axis_off_deg(u: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """The unsigned angle (degrees, 0-90) between the direction ``u`` and the line through
    the image points ``a`` and ``b``, either way round. Shapes: u, a, b (2,)."""
    d = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    u = np.asarray(u, np.float64)
    c = abs(float(u @ d)) / max(float(np.linalg.norm(u) * np.linalg.norm(d)), 1e-12)
    return float(np.degrees(np.arccos(min(1.0, c))))


def _goal_against_truth(goal: Any, truth: Any, K: np.ndarray, cam: str) -> dict[str, Any]:
    """The mined goal of camera ``cam`` against the nail's projection in one of its frames
    (the nail stands still before a fixed camera)."""
    top = truth_px(truth, cam, "nail.top")[:2]
    a, b = (truth_px(truth, cam, f"nail.axis.{k}")[:2] for k in ("from", "to"))
    return {"point_px": [float(x) for x in goal.point],
            "direction": [float(x) for x in goal.direction],
            "point_off_px": float(np.linalg.norm(np.asarray(goal.point) - top)),
            "direction_off_deg": axis_off_deg(goal.direction, a, b)}


def _face_tracks(v: data.PreparedVideo, t: int, truth: Any, truth_end: Any, K: np.ndarray
                 ) -> list[tuple[bool, bool, float]]:
    """(tracked to the end, ends on the face, offset of the end along the head) of each
    feature of frame ``t`` on the face (module doc)."""
    n = int(v.count[t])
    xy, cam = v.xy[t, :n].astype(np.float64), v.camera
    on = [i for i in range(n) if point_ok(xy[i], truth, cam, K, "hammer.face_center")]
    face_end = truth_px(truth_end, cam, "hammer.face_center")[:2]
    ends = [truth_px(truth_end, cam, f"hammer.head_axis.{k}")[:2] - face_end
            for k in ("from", "to")]
    back = max(ends, key=lambda d: float(np.linalg.norm(d)))  # the axis' end away from the face
    up = back / max(float(np.linalg.norm(back)), 1e-9)
    out = []
    for i in on:
        end = v.xy_final[t, i].astype(np.float64)
        tracked = bool(v.ok_final[t, i])
        out.append((tracked, tracked and point_ok(end, truth_end, cam, K, "hammer.face_center"),
                    float((end - face_end) @ up) if tracked else float("nan")))
    return out


def _track_summary(faces: list[tuple[bool, bool, float]]) -> dict[str, float]:
    a = np.array(faces, np.float64).reshape(-1, 3)
    tracked = a[:, 0] > 0
    return {"face_features": int(len(a)),
            "face_tracked": float(tracked.mean()) if len(a) else float("nan"),
            "face_end_right": float(a[tracked, 1].mean()) if tracked.any() else float("nan"),
            "face_end_along_px": float(np.median(a[tracked, 2])) if tracked.any()
            else float("nan")}


def table(report: dict[str, Any]) -> str:
    rows = ["| hammer | frames | " + " | ".join(KINDS) + " |",
            "|---|---|" + "---|" * len(KINDS)]
    for h, r in report["hammers"].items():
        cells = [f"{100 * r[k]['frames']:.1f}% x {r[k]['per_frame']:.1f}, "
                 f"{100 * r[k]['right']:.1f}% right" for k in KINDS]
        rows.append(f"| {h} | {r['frames']} | " + " | ".join(cells) + " |")
    rows += ["", "| hammer | face features | tracked to the end | of those, ending on the face "
             "| median end offset up the head |", "|---|---|---|---|---|"]
    for h, t in report.get("tracks", {}).items():
        rows.append(f"| {h} | {t['face_features']} | {100 * t['face_tracked']:.1f}% | "
                    f"{100 * t['face_end_right']:.1f}% | {t['face_end_along_px']:.1f} px |")
    if report.get("goals"):
        rows += ["", "| camera | mined goal point | off the nail top | mined axis "
                 "| off the nail's axis |", "|---|---|---|---|---|"]
        for cam, g in report["goals"].items():
            (px, py), (ux, uy) = g["point_px"], g["direction"]
            rows.append(f"| {cam} | ({px:.1f}, {py:.1f}) px | {g['point_off_px']:.1f} px | "
                        f"({ux:.3f}, {uy:.3f}) | {g['direction_off_deg']:.1f} deg |")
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
