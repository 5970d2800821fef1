"""``covgs demos``: render demonstration and evaluation videos into a dataset.

    covgs demos record --hammer A --episodes 10 --out DIR                  # human demonstrations
    covgs demos record --robot --random-motion --hammer A --episodes 5 --out DIR   # evaluation
    covgs demos record --robot --hammer A --episodes 3 --out DIR           # scripted robot reach
    covgs demos info DIR
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from covgs_shared.dataset import Dataset, DatasetError, DatasetWriter

from covgs_sim.motion import human_demo, robot_random_motion, robot_scripted_demo
from covgs_sim.scene import Scene

DEFAULT_FPS = 20  # the paper's videos: 3 to 8 s, 60 to 180 frames


def default_workers(n_cameras: int) -> int:
    return max(0, min(n_cameras, os.cpu_count() or 1)) if n_cameras > 1 else 0


def record(out: str | Path, hammer: str, episodes: int, robot: bool = False,
           random_motion: bool = False, cameras: str | None = None, seed: int = 0,
           fps: int = DEFAULT_FPS, frames: tuple[int, int] = (60, 180),
           render_size: tuple[int, int] | None = None, workers: int | None = None,
           nail: str | None = None, log: bool = True, vary_demonstrator: bool = True) -> Path:
    """Record ``episodes`` episodes into a new dataset at ``out``; returns its path.

    ``vary_demonstrator``: each human episode's demonstrator has a look of its own
    (:func:`covgs_sim.scene.demonstrator_look`); the sim's README says what it changed."""
    if random_motion and not robot:
        raise ValueError("--random-motion needs --robot")
    if frames[0] < 20 or frames[1] < frames[0]:
        raise ValueError("frames must be (min, max) with min >= 20")
    from covgs_sim.cameras import load_cameras

    rig = load_cameras(cameras)
    n_workers = default_workers(len(rig.cameras)) if workers is None else workers
    scene = Scene(cameras=rig, hammer=hammer, seed=seed, render_size=render_size, nail=nail,
                  render_workers=n_workers, vary_demonstrator=vary_demonstrator, self_mask=robot)
    kind = "robot" if robot else "human"
    motion = "random" if random_motion else ("scripted" if robot else "human")
    info = {"joint_names": scene.joint_names, "task": "hammering", "robot_type": "kuka_iiwa",
            "generator": "covgs_sim.demos", "kind": kind, "motion": motion, "seed": seed,
            "vary_demonstrator": vary_demonstrator,
            "hammer_file": str(scene.hammer_spec.source),
            "cameras_file": str(rig.source) if rig.source else None}
    t_start = time.perf_counter()
    try:
        # the robot's videos keep its self masks, for the selection's evaluation to use them
        # as perception does live
        with DatasetWriter(out, fps, scene.camera_infos(), info, self_masks=robot) as writer:
            for ep in range(episodes):
                ep_seed, states = episode_motion(scene, seed, ep, robot, random_motion, frames, fps)
                n = len(states)
                _record_episode(scene, writer, states, robot, fps)
                meta = {"hammer": scene.hammer_spec.name, "kind": kind, "motion": motion,
                        "seed": ep_seed, "grasp": {"offset": scene.grasp.offset,
                                                   "roll_deg": scene.grasp.roll_deg},
                        "split": scene.hammer_spec.split, "radii": scene.truth().radii}
                if not robot and vary_demonstrator:
                    meta["look"] = {r: list(c) for r, c in scene.colours().items()}
                writer.end_episode(meta)
                if log:
                    print(f"episode {ep}: {n} frames ({time.perf_counter() - t_start:.1f} s so far)",
                          file=sys.stderr)
    finally:
        scene.close()
    if log:
        print(f"recorded {episodes} episodes to {out} in {time.perf_counter() - t_start:.1f} s",
              file=sys.stderr)
    return Path(out)


def episode_motion(scene: Scene, seed: int, episode: int, robot: bool, random_motion: bool,
                   frames: tuple[int, int], fps: int) -> tuple[int, list[np.ndarray]]:
    """Episode ``episode`` of a recording with ``seed``: the scene reset for it and its states
    (joint positions for the robot, tool poses for a human demonstration), with the
    episode's seed. What :func:`record` draws, and what a replay of it must draw."""
    ep_seed = seed * 100003 + episode
    rng = np.random.default_rng(ep_seed)
    scene.set_mode("robot")
    scene.reset(ep_seed)
    n = int(rng.integers(frames[0], frames[1] + 1))
    if robot:
        return ep_seed, (robot_random_motion(scene, rng, n, fps) if random_motion
                         else robot_scripted_demo(scene, n, fps))
    scene.set_mode("human")
    return ep_seed, human_demo(scene, rng, n, fps)


def _record_episode(scene: Scene, writer: DatasetWriter, states: list[np.ndarray], robot: bool,
                    fps: float) -> None:
    """Render and write each state, encoding frame k while the workers render frame k+1."""

    def apply(i: int) -> None:
        if robot:
            scene.set_q(states[i])
        else:
            scene.set_tool_pose(states[i])
        scene.time = i / fps
        scene.frame_id = i

    apply(0)
    truth = scene.truth()
    joints = scene.q() if robot else None
    scene.render_start()
    for i in range(len(states)):
        views = scene.render_collect()
        images = {k: v.copy() for k, v in views.items()}
        masks = {k: v.copy() for k, v in scene.self_masks().items()}  # before the next render
        cur_truth, cur_joints = truth, joints
        if i + 1 < len(states):
            apply(i + 1)
            truth = scene.truth()
            joints = scene.q() if robot else None
            scene.render_start()
        writer.add_frame(images, cur_truth, cur_joints, masks or None)


def _info(path: str) -> int:
    try:
        ds = Dataset(path)
    except DatasetError as e:
        print(e, file=sys.stderr)
        return 1
    print(f"{path}: {len(ds.episodes)} episodes, {ds.total_frames} frames at {ds.fps} fps, "
          f"cameras {[c.name for c in ds.cameras]}")
    for ep in ds.episodes:
        print(f"  {ep.index:3d}  {ep.kind:5s}  hammer {ep.hammer}  {ep.length} frames  "
              f"({ep.length / ds.fps:.1f} s)")
    return 0


def main(argv: list[str] | None = None, prog: str = "covgs demos") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="render episodes into a new dataset folder")
    r.add_argument("--hammer", default="A", help="shipped hammer name (A..D) or path to a hammer.yaml")
    r.add_argument("--nail", default=None, help="path to a nail.yaml (default: the shipped nail)")
    r.add_argument("--episodes", type=int, default=10)
    r.add_argument("--out", required=True, help="dataset folder to create (must be empty or absent)")
    r.add_argument("--robot", action="store_true", help="the robot holds the hammer (default: a hand)")
    r.add_argument("--random-motion", action="store_true",
                   help="with --robot: random motions, some near the goal (evaluation videos)")
    r.add_argument("--cameras", default=None, help="camera file (default: the shipped stereo pair)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--fps", type=int, default=DEFAULT_FPS)
    r.add_argument("--min-frames", type=int, default=60)
    r.add_argument("--max-frames", type=int, default=180)
    r.add_argument("--width", type=int, default=None)
    r.add_argument("--height", type=int, default=None)
    r.add_argument("--workers", type=int, default=None,
                   help="render processes (default: one per camera, at most the CPU count)")
    r.add_argument("--vary-demonstrator", action=argparse.BooleanOptionalAction, default=True,
                   help="human demonstrations: each episode's demonstrator has a skin tone or "
                   "gloves and a sleeve of its own (--no-vary-demonstrator: one bare hand and "
                   "sleeve throughout)")
    i = sub.add_parser("info", help="summarise a dataset")
    i.add_argument("path")
    args = ap.parse_args(argv)
    if args.cmd == "info":
        return _info(args.path)
    size = None
    if args.width or args.height:
        from covgs_sim.cameras import load_cameras

        c0 = load_cameras(args.cameras).resized(args.width, args.height).cameras[0]
        size = (c0.width, c0.height)
    try:
        record(args.out, args.hammer, args.episodes, robot=args.robot,
               random_motion=args.random_motion, cameras=args.cameras, seed=args.seed, fps=args.fps,
               frames=(args.min_frames, args.max_frames), render_size=size, workers=args.workers,
               nail=args.nail, vary_demonstrator=args.vary_demonstrator)
    except (ValueError, RuntimeError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

