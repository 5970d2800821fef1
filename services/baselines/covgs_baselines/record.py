"""``covgs baseline record-trajectory``: one scripted robot trajectory per hammer, for replay.

The in-process simulator (no bus, no rendering): reset with the hammer's *nominal* grasp, the
arm at the sim's home posture (where every trial starts), then the same scripted reach as
``covgs demos record --robot`` (:func:`covgs_sim.motion.robot_scripted_demo`: to a pre-goal
above the nail, then down onto it, then a short hold). The file is JSON
(:class:`covgs_baselines.tracking.Trajectory`): joint names, times from 0, joint values, and
meta (hammer, grasp, start, goal, the face-to-nail error of the recorded end point).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from covgs_baselines.tracking import Trajectory


def record_trajectory(hammer: str, duration: float = 5.0, fps: float = 20.0, hold: int = 10,
                      seed: int = 0) -> Trajectory:
    from covgs_controller.metrics import trial_errors
    from covgs_sim.motion import robot_scripted_demo
    from covgs_sim.scene import Grasp, Scene

    scene = Scene(hammer=hammer, seed=seed)
    try:
        grasp = Grasp.nominal(scene.hammer_spec)
        scene.reset(seed, grasp=grasp)
        vmax = scene.max_velocity
        n_move = max(4, int(round(duration * fps)))
        for _ in range(10):  # lengthen until the speed limits hold with margin
            states = robot_scripted_demo(scene, n_move + hold, fps, hold=hold)
            q = np.asarray(states)
            peak = np.max(np.abs(np.diff(q, axis=0)) * fps, axis=0)
            if np.all(peak <= 0.5 * vmax):
                break
            n_move = int(math.ceil(n_move * 1.5))
        t = np.arange(q.shape[0]) / fps
        scene.set_q(q[-1])
        err = trial_errors(scene.truth())
        meta = {"hammer": scene.hammer_spec.name, "hammer_file": str(scene.hammer_spec.source),
                "grasp": {"offset": grasp.offset, "roll_deg": grasp.roll_deg}, "seed": seed,
                "fps": fps, "hold_frames": hold, "start_q": q[0].tolist(), "goal_q": q[-1].tolist(),
                "home_q": scene.home_q.tolist(), "generator": "covgs_sim.motion.robot_scripted_demo",
                "end_error": err.as_dict()}
        return Trajectory(t=t, q=q, joint_names=list(scene.joint_names), meta=meta)
    finally:
        scene.close()


def main(argv: list[str], prog: str = "covgs baseline record-trajectory") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hammer", required=True, help="hammer name (A..D) or path to a hammer.yaml")
    ap.add_argument("--out", required=True, help="trajectory file to write (JSON)")
    ap.add_argument("--duration", type=float, default=5.0, help="seconds of motion before the hold")
    ap.add_argument("--fps", type=float, default=20.0, help="samples per second")
    ap.add_argument("--hold", type=int, default=10, help="samples held at the goal")
    ap.add_argument("--seed", type=int, default=0, help="scene seed (props only; the grasp is nominal)")
    ns = ap.parse_args(argv)
    try:
        traj = record_trajectory(ns.hammer, ns.duration, ns.fps, ns.hold, ns.seed)
    except (RuntimeError, ValueError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    path = traj.save(Path(ns.out))
    end = traj.meta["end_error"]
    print(f"{path}: hammer {traj.meta['hammer']}, {len(traj.t)} samples, {traj.duration:.2f} s; "
          f"recorded end: face {1e3 * end['distance_m']:.1f} mm from the nail, "
          f"axis {end['angle_deg']:.1f} deg")
    return 0
