"""What the robot's self mask does to the learned selection, on the evaluation videos' motions.

The comparison wants the very frames of the evaluation videos with and without the mask,
and videos recorded before the masks were kept have none, so this command draws the same
episodes again: ``covgs demos record --robot --random-motion --hammer H --seed S`` episode
``e`` is :func:`covgs_sim.demos.episode_motion`'s, which :func:`evaluate_self_mask` replays
in an in-process simulator (the ``covgs_sim`` package, which ``covgs demo`` needs too), with
no video compression between. Every frame is selected
twice by the same model, once with the robot's own pixels excluded from the features
(:attr:`ModelConfig.self_mask` on, the pixels of :meth:`covgs_sim.scene.Scene.self_masks`) and
once without; per constraint it reports the share of frames whose top-1 choice is right
(``acc``, the judge of :mod:`covgs_shared.judge`), the tool's part right (``tool``), the
target's (``target``), and the share of frames whose tool part is wrong *and* lies on the
robot (``tool_on_robot``); and the mean share of a frame's features that lie on the robot
(``features_on_robot``).

``covgs eval self-mask --model M --hammers A,B,C,D --episodes 2 --json OUT``
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from covgs_shared.judge import correct_parts

from covgs_perception.learn.model import TaskModel, load_model, parse_settings

#: the seeds of the evaluation videos that ``covgs demo --preset full`` records
EVAL_SEEDS = {"A": 7000, "B": 7100, "C": 7200, "D": 7300}
MODES = ("plain", "masked")
#: the tool's part of an instance: its first nodes
TOOL_NODES = {"point_to_point": 1, "point_to_line": 1, "line_to_line": 2}


def _on(mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Whether each of the points ``xy`` (n, 2) lies on the mask's pixels. -> (n,) bool."""
    h, w = mask.shape
    ij = np.clip(np.round(np.asarray(xy, np.float64)).astype(np.int64), 0, [w - 1, h - 1])
    return np.asarray(mask[ij[:, 1], ij[:, 0]], bool).reshape(-1)


def evaluate_self_mask(models: dict[str, TaskModel], hammer: str, seed: int, episodes: int,
                       fps: int = 20, frames: tuple[int, int] = (60, 180),
                       log: Any = None) -> dict[str, Any]:
    """``models``: mode (``plain``, ``masked``) -> a model whose ``self_mask`` setting matches
    (two instances: each keeps its own image history). -> ``{mode: {kind: counts}}``."""
    from covgs_sim.demos import episode_motion
    from covgs_sim.scene import Scene

    scene = Scene(hammer=hammer, seed=seed, self_mask=True)
    Ks = {c.name: np.asarray(c.K, np.float64) for c in scene.camera_infos()}
    counts: dict[str, dict[str, np.ndarray]] = {m: {} for m in models}
    try:
        for ep in range(episodes):
            _, states = episode_motion(scene, seed, ep, True, True, frames, fps)
            n = len(states)
            for m in models.values():
                m.reset_motion()
            for i, q in enumerate(states):
                scene.set_q(q)
                scene.time, scene.frame_id = i / fps, i
                images = scene.render()
                masks = {k: v.copy() for k, v in scene.self_masks().items()}
                truth = scene.truth()
                for cam, img in images.items():
                    for mode, model in models.items():
                        feats = model.features(img, cam, i / fps, masks[cam])
                        share = counts[mode].setdefault("features", np.zeros(5))
                        on = _on(masks[cam], feats.xy)
                        share[:2] += [1, float(on.mean()) if len(on) else 0.0]
                        for c, s in zip(model.task.constraints, model.select_features(feats, cam),
                                        strict=True):
                            row = counts[mode].setdefault(c.kind, np.zeros(5))
                            row[0] += 1
                            if not len(s.inst):
                                continue
                            px = s.pixels[0]
                            tool_ok, target_ok = correct_parts(c, px, truth, cam, Ks[cam])
                            on_robot = bool(_on(masks[cam], px[:TOOL_NODES[c.kind]]).any())
                            row[1:] += [tool_ok and target_ok, tool_ok, target_ok,
                                        (not tool_ok) and on_robot]
            if log:
                log(f"hammer {hammer} episode {ep} ({n} frames)")
    finally:
        scene.close()
    out: dict[str, Any] = {}
    for mode, per in counts.items():
        feats = per.pop("features", np.ones(5))
        out[mode] = {kind: {"frames": int(r[0]), "acc": r[1] / r[0], "tool": r[2] / r[0],
                            "target": r[3] / r[0], "tool_on_robot": r[4] / r[0]}
                     for kind, r in per.items() if r[0]}
        out[mode]["features_on_robot"] = float(feats[1] / max(feats[0], 1))
    return out


def table(report: dict[str, Any]) -> str:
    rows = ["| hammer | constraint | frames | Acc plain -> masked | tool right | "
            "wrong tool on the robot |", "|---|---|---|---|---|---|"]
    for h, r in report["hammers"].items():
        for kind in [k for k in r["plain"] if k != "features_on_robot"]:
            a, b = r["plain"][kind], r["masked"][kind]
            rows.append(f"| {h} | {kind} | {a['frames']} | {100 * a['acc']:.1f} -> "
                        f"{100 * b['acc']:.1f}% | {100 * a['tool']:.1f} -> {100 * b['tool']:.1f}% "
                        f"| {100 * a['tool_on_robot']:.1f} -> {100 * b['tool_on_robot']:.1f}% |")
    rows.append("")
    rows += [f"features on the robot, {h}: {100 * r['plain']['features_on_robot']:.1f}% -> "
             f"{100 * r['masked']['features_on_robot']:.1f}%" for h, r in report["hammers"].items()]
    return "\n".join(rows)


def main(argv: list[str] | None = None, prog: str = "covgs eval self-mask") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="a model file")
    ap.add_argument("--hammers", default="A,B,C,D")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per hammer (the first ones)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a run-time setting of the model (repeat; see covgs eval selection)")
    ap.add_argument("--json", help="write the figures here")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    hammers = [h.strip() for h in a.hammers.split(",") if h.strip()]
    unknown = [h for h in hammers if h not in EVAL_SEEDS]
    if unknown or a.episodes < 1:
        print(f"{prog}: --hammers from {sorted(EVAL_SEEDS)}, --episodes >= 1", file=sys.stderr)
        return 2
    try:
        settings = parse_settings(a.set)
        models = {}
        for mode in MODES:
            m = load_model(a.model)
            m.set_run_time(**{**settings, "self_mask": "1" if mode == "masked" else "0"})
            models[mode] = m
    except (OSError, ValueError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    report: dict[str, Any] = {"model": a.model, "settings": settings, "episodes": a.episodes,
                              "hammers": {}}
    for h in hammers:
        report["hammers"][h] = evaluate_self_mask(models, h, EVAL_SEEDS[h], a.episodes,
                                                  log=lambda s: print(s, file=sys.stderr))
    print(table(report))
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1))
    return 0
