"""Evaluation of selection against ground truth: Acc, ConAcc, baselines, the report.

A frame's top-1 selection is *correct* by :func:`covgs_shared.judge.correct` (the test of
issue 4). Acc of a video is the share of correct frames; ConAcc the lag-1 autocorrelation of the norm of
the selected constraint's error over the video (:func:`conacc`). A video here is one camera
of one episode (selection is per camera). *Acc, all views* is the share of an episode's
frames whose selection is correct in every camera at once: the test the trials' judge
applies to each error frame (``covgs eval trials``, "selection right"), so it is the figure
that carries over to Table III; with two views right in a share p each, independently, it
would be p^2. On two calibrated views a point-to-point choice's points are also triangulated
(:func:`~covgs_perception.learn.stereo.triangulate`) and compared with the truth's 3-D
points, per frame, as medians in mm: ``miss_tool_mm`` and ``miss_target_mm`` (each pick's
distance to its truth point) and ``miss_meet_mm``::

    |(X_tool - P_tool) - (X_target - P_target)|

the distance between the truth points when the picks coincide (where the servo drives
them), the floor a trial's final distance would sit on if the same features were held. A
right choice (within the regions) can still miss by most of the face's radius, and two
misses can cancel. Methods: ``covgs`` (the model), ``random`` (a
uniformly random instance of the frame) and ``hand_tracking`` (the right features picked on
the first frame from the truth, then tracked with pyramidal Lucas-Kanade; never re-picked).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from covgs_shared.judge import MARGIN_PX, correct, truth_px
from covgs_shared.messages import Truth
from covgs_shared.task import ConstraintSpec

from covgs_perception.learn import data, graphs
from covgs_perception.learn.features import Features
from covgs_perception.learn.model import Selection, TaskModel, ensemble, load_model, parse_settings
from covgs_perception.learn.stereo import CameraModel, triangulate

METHODS = ("covgs", "random", "hand_tracking")


def conacc(x: Sequence[float]) -> float:
    """Lag-1 autocorrelation ``sum (x_t - m)(x_{t+1} - m) / sum (x_t - m)^2`` (NaN-free part);
    1.0 for a constant series (perfectly consistent), NaN for fewer than 3 values."""
    a = np.asarray([v for v in x if np.isfinite(v)], np.float64)
    if len(a) < 3:
        return float("nan")
    d = a - a.mean()
    den = float((d * d).sum())
    if den < 1e-12:
        return 1.0
    return float((d[:-1] * d[1:]).sum() / den)


# --------------------------------------------------------------------------- selectors

def random_selection(spec: ConstraintSpec, feats: Features, rng: np.random.Generator,
                     min_line_length: float) -> np.ndarray:
    """A uniformly random instance of the frame, (k, 2) pixels (NaN when there is none).
    Drawn part by part (never enumerating the N^4 instances)."""
    n = len(feats)
    k = graphs.structure(spec.kind).n_nodes
    if n < k:
        return np.full((k, 2), np.nan)
    for _ in range(200):
        idx = rng.choice(n, k, replace=False)
        px = feats.xy[idx].astype(np.float64)
        lines_ok = all(np.linalg.norm(px[g[0]] - px[g[1]]) >= min_line_length
                       for g in graphs.structure(spec.kind).groups if len(g) == 2)
        if lines_ok:
            return graphs.orient_lines(px, spec.kind)
    return np.full((k, 2), np.nan)


class HandTracker:
    """The hand-tracking baseline for one constraint on one video."""

    def __init__(self, spec: ConstraintSpec) -> None:
        self.spec = spec
        self.pts: np.ndarray | None = None
        self.prev: np.ndarray | None = None

    def step(self, image: np.ndarray, feats: Features, truth: Truth, cam: str) -> np.ndarray:
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if self.pts is None:
            # pick by hand: for each node the nearest keypoint to its truth point when it is
            # close enough to count, else the truth pixel itself (a person would click there)
            picks = []
            for key in self.spec.node_keys():
                p = truth_px(truth, cam, key)[:2]
                if len(feats):
                    d = np.linalg.norm(feats.xy - p, axis=1)
                    i = int(np.argmin(d))
                    picks.append(feats.xy[i] if d[i] <= MARGIN_PX else p)
                else:
                    picks.append(p)
            self.pts = np.array(picks, np.float32)
        else:
            assert self.prev is not None
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(
                self.prev, gray, self.pts.reshape(-1, 1, 2), None, winSize=(21, 21), maxLevel=3)
            ok = st[:, 0] == 1
            self.pts = np.where(ok[:, None], nxt[:, 0], self.pts).astype(np.float32)
        self.prev = gray
        return graphs.orient_lines(self.pts.astype(np.float64), self.spec.kind)


# --------------------------------------------------------------------------- evaluation

@dataclass
class VideoResult:
    method: str
    hammer: str
    constraint: str
    video: str  # "<dataset>#<episode>/<camera>"
    correct: list[bool] = field(default_factory=list)
    norms: list[float] = field(default_factory=list)
    z0: list[float] = field(default_factory=list)
    # per frame of a two-view episode, on its first camera's record of a point-to-point
    # constraint: the 3-D misses (tool, target, meet) in mm (module doc)
    miss: list[tuple[float, float, float]] = field(default_factory=list)


def evaluate_selection(model: TaskModel, videos: list[Any], seed: int = 0,
                       max_frames: int | None = None, log: Any = None,
                       keep_frames: bool = True, by_dataset: bool = False) -> dict[str, Any]:
    """Run the three methods over every (episode, camera) of the datasets ``videos``.

    Returns {"results": [...records...], "videos": [...], "examples": {...}} where examples hold,
    per hammer, one frame with the covgs selections (for the report's pictures).
    """
    rng = np.random.default_rng(seed)
    per_video: list[VideoResult] = []
    examples: dict[str, Any] = {}
    names = []
    for src in videos:
        od = data.open_dataset(src)
        Ks = {c.name: np.asarray(c.K, np.float64) for c in od.ds.cameras}
        calib = {c.name: CameraModel(Ks[c.name], np.asarray(c.T_world_cam, np.float64))
                 for c in od.ds.cameras if c.T_world_cam is not None}
        pair = _stereo_pair(sorted(Ks), calib)
        for ep in od.ds.episodes:
            hammer = str(ep.hammer)
            cams = sorted(Ks)
            res = {(m, cam, c.kind): VideoResult(m, hammer, c.kind, f"{od.name}#{ep.index}/{cam}")
                   for m in METHODS for cam in cams for c in model.task.constraints}
            trackers = {(cam, i): HandTracker(c) for cam in cams
                        for i, c in enumerate(model.task.constraints)}
            n_ep = int(ep.length)
            model.reset_motion()
            for fi, fr in enumerate(od.ds.frames(int(ep.index))):
                if max_frames is not None and fi >= max_frames:
                    break
                # the robot's own pixels, where the videos keep them (perception's input live
                # too: Image.self_mask)
                views = {cam: model.features(np.asarray(fr.images[cam]), cam,
                                             fi / float(od.ds.fps),
                                             getattr(fr, "self_masks", {}).get(cam))
                         for cam in cams}
                chosen = model.select_views(views, calib)  # each view alone unless `stereo`
                frame_px: dict[tuple[str, int], dict[str, np.ndarray]] = {}
                for cam in cams:
                    img, feats = np.asarray(fr.images[cam]), views[cam]
                    sels: list[Selection] = chosen[cam]
                    for i, (c, s) in enumerate(zip(model.task.constraints, sels, strict=True)):
                        picks = {
                            "covgs": s.pixels[0] if len(s.inst) else np.full((s.inst.shape[1], 2),
                                                                              np.nan),
                            "random": random_selection(c, feats, rng, model.cfg.min_line_length),
                            "hand_tracking": trackers[(cam, i)].step(img, feats, fr.truth, cam),
                        }
                        for m, px in picks.items():
                            frame_px.setdefault((m, i), {})[cam] = px
                            r = res[(m, cam, c.kind)]
                            r.correct.append(correct(c, px, fr.truth, cam, Ks[cam]))
                            r.norms.append(float(np.linalg.norm(c.error(px)))
                                           if np.isfinite(px).all() else float("nan"))
                        r = res[("covgs", cam, c.kind)]
                        r.z0.append(float(s.z[0, 0]) if len(s.inst) else float("nan"))
                    if (keep_frames and hammer not in examples and cam == cams[0]
                            and fi == min(n_ep // 2, (max_frames or n_ep) - 1)):
                        examples[hammer] = {"image": img, "selections": [
                            (c.kind, s.pixels[0] if len(s.inst) else None,
                             bool(res[("covgs", cam, c.kind)].correct[-1]))
                            for c, s in zip(model.task.constraints, sels, strict=True)]}
                if pair is not None:
                    for (m, i), by_cam in frame_px.items():
                        c = model.task.constraints[i]
                        if c.kind == "point_to_point":
                            res[(m, cams[0], c.kind)].miss.append(point_misses_mm(
                                c, *pair, by_cam[cams[0]], by_cam[cams[1]], fr.truth))
            per_video += list(res.values())
            names.append(f"{od.name}#{ep.index}")
            if log:
                log(f"evaluated {od.name} episode {ep.index} ({hammer})")
    return {"results": summarise(per_video, by_dataset), "videos": names, "examples": examples,
            "per_video": per_video}


def _stereo_pair(cams: list[str], calib: dict[str, CameraModel]
                 ) -> tuple[CameraModel, CameraModel] | None:
    """The two views to triangulate from, or None: not two calibrated cameras, or two at one
    place (no baseline, as the synthetic test datasets have)."""
    if len(cams) != 2 or not all(c in calib for c in cams):
        return None
    left, right = calib[cams[0]], calib[cams[1]]
    baseline = np.linalg.norm(np.asarray(left.T_world_cam)[:3, 3]
                              - np.asarray(right.T_world_cam)[:3, 3])
    return (left, right) if baseline > 1e-6 else None


def point_misses_mm(spec: ConstraintSpec, left: CameraModel, right: CameraModel,
                    px_left: np.ndarray, px_right: np.ndarray, truth: Truth
                    ) -> tuple[float, float, float]:
    """A point-to-point choice's 3-D misses (tool, target, meet) in mm (the module doc).

    Shapes: px_left, px_right (2, 2) the (tool, target) pixels of each view; NaN pixels give
    NaN misses."""
    X = triangulate(left, right, np.asarray(px_left, np.float64)[:2],
                    np.asarray(px_right, np.float64)[:2])
    P = np.stack([np.asarray(truth.points_world[spec.tool], np.float64),
                  np.asarray(truth.points_world[spec.target], np.float64)])
    d = X - P
    return (float(1e3 * np.linalg.norm(d[0])), float(1e3 * np.linalg.norm(d[1])),
            float(1e3 * np.linalg.norm(d[0] - d[1])))


def all_views_acc(views: list[VideoResult]) -> list[float]:
    """Per episode, the share of its frames correct in every camera at once.

    ``views``: one method's, hammer's and constraint's results, one per (episode, camera);
    the cameras of an episode are matched by their ``video`` name less the camera.

    Shapes: each ``correct`` of an episode's cameras has that episode's frame count.
    """
    episodes: dict[str, list[list[bool]]] = {}
    for r in views:
        episodes.setdefault(r.video.rsplit("/", 1)[0], []).append(r.correct)
    out = []
    for name, cams in sorted(episodes.items()):
        if len({len(c) for c in cams}) != 1:
            raise ValueError(f"episode {name}: its cameras were judged on "
                             f"{sorted(len(c) for c in cams)} frames, not one count")
        if cams[0]:
            out.append(float(np.mean(np.all(np.asarray(cams, bool), axis=0))))
    return out


def dataset_of(video: str) -> str:
    """The dataset's name in a ``VideoResult.video`` ("<dataset>#<episode>/<camera>")."""
    return video.split("#", 1)[0]


def summarise(per_video: list[VideoResult], by_dataset: bool = False) -> list[dict[str, Any]]:
    """One record per (method, hammer, constraint), over every dataset given, or with
    ``by_dataset`` per dataset too (a record's ``dataset``); ``datasets`` lists those pooled."""
    groups: dict[tuple[str, str, str, str], list[VideoResult]] = {}
    for r in per_video:
        ds = dataset_of(r.video) if by_dataset else ""
        groups.setdefault((r.method, r.hammer, r.constraint, ds), []).append(r)
    out = []
    for (m, h, c, ds), rs in sorted(groups.items()):
        accs = [float(np.mean(r.correct)) for r in rs if r.correct]
        joint = all_views_acc(rs)
        cons = [conacc(r.norms) for r in rs if r.norms]
        cons = [x for x in cons if np.isfinite(x)]
        miss = np.array([x for r in rs for x in r.miss], np.float64).reshape(-1, 3)
        extra: dict[str, float] = {}
        if np.isfinite(miss).all(axis=1).any():
            med = np.nanmedian(miss, axis=0)
            extra = {"miss_tool_mm": float(med[0]), "miss_target_mm": float(med[1]),
                     "miss_meet_mm": float(med[2])}
        out.append({
            "method": m, "hammer": h, "constraint": c,
            "acc": float(np.mean(accs)) if accs else float("nan"),
            "acc_std": float(np.std(accs)) if accs else float("nan"),
            "acc_all_views": float(np.mean(joint)) if joint else float("nan"),
            "acc_all_views_std": float(np.std(joint)) if joint else float("nan"),
            "conacc": float(np.mean(cons)) if cons else float("nan"),
            "conacc_std": float(np.std(cons)) if cons else float("nan"),
            "frames": int(sum(len(r.correct) for r in rs)), "videos": len(rs),
            "datasets": sorted({dataset_of(r.video) for r in rs}),
            **({"dataset": ds} if by_dataset else {}), **extra,
        })
    return out


# --------------------------------------------------------------------------- report

PAPER = {("A", "point_to_point"): 1.0, ("A", "line_to_line"): 0.954,
         ("B", "point_to_point"): 0.884, ("B", "line_to_line"): 0.862,
         ("C", "point_to_point"): 0.972, ("C", "line_to_line"): 0.986,
         ("D", "point_to_point"): 0.911, ("D", "line_to_line"): 0.867}


def report_table(results: list[dict[str, Any]]) -> str:
    rows = ["| hammer | constraint | method | Acc | Acc, all views | ConAcc | frames | paper Acc "
            "| 3-D miss: tool / target / meet |",
            "|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(results, key=lambda r: (r["hammer"], r.get("dataset", ""),
                                            r["constraint"], r["method"])):
        paper = PAPER.get((r["hammer"], r["constraint"]))
        hammer = f"{r['hammer']} ({r['dataset']})" if "dataset" in r else r["hammer"]
        rows.append(
            f"| {hammer} | {r['constraint']} | {r['method']} | "
            f"{100 * r['acc']:.1f}% ± {100 * r['acc_std']:.1f} | {_all_views(r)} | "
            f"{r['conacc']:.2f} ± {r['conacc_std']:.2f} | {r['frames']} | "
            f"{'' if paper is None or r['method'] != 'covgs' else f'{100 * paper:.1f}%'} | "
            f"{_misses(r)} |")
    return "\n".join(rows)


def _misses(r: dict[str, Any]) -> str:
    if "miss_meet_mm" not in r:  # a line, one view, or a file written before the field
        return ""
    return f"{r['miss_tool_mm']:.1f} / {r['miss_target_mm']:.1f} / {r['miss_meet_mm']:.1f} mm"


def _all_views(r: dict[str, Any]) -> str:
    # a record of a file written before the field existed has none
    if "acc_all_views" not in r:
        return ""
    return f"{100 * r['acc_all_views']:.1f}% ± {100 * r['acc_all_views_std']:.1f}"


def write_report(ev: dict[str, Any], json_path: Path, model_info: dict[str, Any]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stem = json_path.with_suffix("")
    lines = [f"# Selection evaluation ({model_info.get('model_id', '?')})", "",
             report_table(ev["results"]), ""]
    for hammer, ex in sorted(ev["examples"].items()):
        img = ex["image"][..., ::-1].copy()
        for kind, px, ok in ex["selections"]:
            if px is None:
                continue
            col = (0, 200, 0) if ok else (0, 0, 255)
            pts = [tuple(int(round(v)) for v in p) for p in px]
            if kind == "point_to_point":
                for p in pts:
                    cv2.circle(img, p, 5, col, 2)
                cv2.line(img, pts[0], pts[1], col, 1)
            else:
                for a, b in ((0, 1), (2, 3)) if len(pts) == 4 else ((1, 2),):
                    cv2.line(img, pts[a], pts[b], (255, 200, 0) if ok else (0, 0, 255), 2)
                    cv2.circle(img, pts[a], 3, col, -1)
                    cv2.circle(img, pts[b], 3, col, -1)
        pic = Path(f"{stem}_hammer_{hammer}.png")
        cv2.imwrite(str(pic), img)
        lines.append(f"![selection on hammer {hammer}]({pic.name})")
    # figure 9: the first component of z of the point-to-point selection over 16 time steps
    per = [r for r in ev["per_video"] if r.method == "covgs" and r.constraint == "point_to_point"]
    hammers = sorted({r.hammer for r in per})
    if hammers:
        grid = np.full((len(hammers), 16), np.nan)
        for i, h in enumerate(hammers):
            r = next(r for r in per if r.hammer == h)
            z = np.asarray(r.z0)
            if len(z):
                grid[i] = z[np.linspace(0, len(z) - 1, 16).astype(int)]
        fig, ax = plt.subplots(figsize=(7, 0.6 * len(hammers) + 1))
        im = ax.imshow(grid, aspect="auto", cmap="viridis")
        ax.set_yticks(range(len(hammers)), hammers)
        ax.set_xlabel("time step")
        ax.set_title("z[0] of the selected point-to-point graph")
        fig.colorbar(im)
        fig.tight_layout()
        hp = Path(f"{stem}_z_heatmap.png")
        fig.savefig(hp, dpi=90)
        plt.close(fig)
        lines.append(f"![z heat map]({hp.name})")
    rp = Path(f"{stem}.md")
    rp.write_text("\n".join(lines) + "\n")
    return rp


def selection_main(argv: list[str] | None = None, prog: str = "covgs eval selection") -> int:
    ap = argparse.ArgumentParser(prog=prog, description="Acc / ConAcc of constraint selection "
                                 "on robot videos, against a random selector and hand tracking")
    ap.add_argument("--model", required=True, nargs="+",
                    help="model file; several: their ensemble (the mean of their scores)")
    ap.add_argument("--videos", nargs="+", required=True, help="dataset folders")
    ap.add_argument("--json", required=True, help="output JSON (the report is written beside)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--stick", type=float, default=None,
                    help="logits for following the previous frame's choice (default: the "
                    "model's; 0 selects every frame afresh)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a run-time setting of the model (repeat): run_nodes, run_line_nodes, "
                    "run_lines, run_instances, stick... (see ModelConfig)")
    ap.add_argument("--by-dataset", action="store_true",
                    help="a row per dataset and hammer (default: a hammer's videos pooled, "
                    "whichever dataset they come from)")
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    try:
        model = ensemble([load_model(p) for p in a.model])
    except (OSError, ValueError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    try:
        settings = parse_settings(a.set)
        if a.stick is not None:
            settings["stick"] = str(a.stick)
        model.set_run_time(**settings)
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    try:
        ev = evaluate_selection(model, list(a.videos), a.seed, a.max_frames,
                                log=lambda s: print(s, file=sys.stderr),
                                by_dataset=a.by_dataset)
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    out = Path(a.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"results": ev["results"], "videos": ev["videos"],
                               "model": model.info.get("model_id"),
                               "model_path": " ".join(a.model)}, indent=2))
    rp = write_report(ev, out, model.info)
    print(report_table(ev["results"]))
    print(f"wrote {out} and {rp}")
    return 0
