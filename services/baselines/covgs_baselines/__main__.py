"""``covgs baseline``: the trajectory replay and behaviour cloning baselines (Table III).

    covgs baseline record-trajectory --hammer A --out traj_A.json
    covgs baseline replay --trajectory traj_A.json [--kp 4] [session flags]
    covgs baseline replay --trajectory 'trajs/traj_{hammer}.json' --hammer B [session flags]
    covgs baseline bc-train --dataset DIR [DIR...] --out bc.pt [--epochs 20] [--val DIR...]
    covgs baseline bc --model bc.pt [session flags]

``replay`` and ``bc`` are drop-in replacements for the ``covgs controller`` process (same
token, same ControllerState stream; ``--errors`` and ``--instance`` accepted like the
controller's); the trial runner starts them per trial with ``covgs eval trials --method
replay|bc --method-arg=...``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from covgs_shared.bus import SessionArgs, add_session_args
from covgs_shared.procs import StopSignal

if TYPE_CHECKING:
    from covgs_baselines.service import BaselineService

SUBCOMMANDS = {
    "record-trajectory": "record one scripted robot trajectory (nominal grasp) for replay",
    "replay": "run trajectory replay as the controller process",
    "bc-train": "train the behaviour-cloning CNN on scripted robot demonstrations",
    "bc": "run behaviour cloning as the controller process",
}


def _usage(prog: str) -> str:
    w = max(map(len, SUBCOMMANDS))
    return "\n".join([f"usage: {prog} NAME [ARGS...]", "", "names:"]
                     + [f"  {n:<{w}}  {h}" for n, h in SUBCOMMANDS.items()])


def _common_controller_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kp", type=float, default=4.0, help="P gain of the joint tracking law (1/s)")
    p.add_argument("--ttl", type=float, default=0.25, help="time-to-live of every command (s)")
    p.add_argument("--instance", default=None, help="instance id in the liveliness token (default random)")
    p.add_argument("--errors", default=None,
                   help="ignored: accepted so that a controller command line works unchanged")
    p.add_argument("--describe-timeout", type=float, default=3.0, help="wait for the robot description (s)")
    p.add_argument("-v", "--verbose", action="store_true")
    add_session_args(p)


def _in_order(values: np.ndarray | None, names: list[str], want: list[str]) -> np.ndarray | None:
    from covgs_baselines.tracking import reorder

    if values is None:
        return None
    return reorder(np.asarray(values), names, want)


def _to_js_order(v: np.ndarray, names: list[str], js_names: list[str]) -> np.ndarray:
    if not names or list(names) == list(js_names):
        return v
    out = np.zeros(len(js_names))
    index = {n: i for i, n in enumerate(js_names)}
    for n, x in zip(names, v, strict=True):
        out[index[n]] = x
    return out


def _tracking_law(desc: Any, names: list[str], kp: float) -> Any:
    """The joint tracking law with the robot's speed and joint limits, in the policy's joint order."""
    from covgs_baselines.tracking import TrackingLaw

    dn = list(desc.joint_names) if desc else []
    known = desc is not None and bool(names)
    return TrackingLaw(kp=kp,
                       max_velocity=_in_order(desc.max_velocity, dn, names) if known else None,
                       lower=_in_order(desc.lower, dn, names) if known else None,
                       upper=_in_order(desc.upper, dn, names) if known else None)


def _in_policy_order(names: list[str], box: dict[str, Any],
                     step: Callable[[Any, Any, np.ndarray], Any]) -> Callable[[Any, bool], Any]:
    """Wrap ``step(policy, frame, q)`` so it sees joints in its own order (``names``) and its
    velocities go back in the order of the robot's joint states; a restart resets the policy."""
    from covgs_baselines.tracking import reorder

    def policy(f: Any, restart: bool) -> Any:
        pol = box["policy"]
        if restart:
            pol.reset()
        js_names = list(f.joints.names)
        q = reorder(f.joints.positions, js_names, names) if names else f.joints.positions
        d = step(pol, f, q)
        d.qdot = _to_js_order(d.qdot, names, js_names)
        return d

    return policy


def _serve(factory: Callable[[], BaselineService]) -> int:
    svc = factory()
    stop = threading.Event()
    StopSignal(stop.set)
    svc.start()
    try:
        while not stop.wait(0.2):
            pass
    finally:
        svc.close()
    return 0


# ---------------------------------------------------------------------------- replay


def replay_main(argv: list[str], prog: str) -> int:
    p = argparse.ArgumentParser(prog=prog, description="Trajectory replay as the controller process.",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--trajectory", required=True,
                   help="trajectory file (record-trajectory); '{hammer}' in it is replaced by --hammer")
    p.add_argument("--hammer", default=None, help="fills '{hammer}' in --trajectory")
    p.add_argument("--tolerance", type=float, default=2e-3, help="CONVERGED within this of the end (rad)")
    p.add_argument("--settle-frames", type=int, default=3, help="frames at the end before CONVERGED")
    p.add_argument("--settle-timeout", type=float, default=5.0, help="FAULT this long after the end (s)")
    p.add_argument("--period", type=float, default=0.1, help="control period assumed until measured (s)")
    _common_controller_args(p)
    ns = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if ns.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    from covgs_baselines.service import BaselineService
    from covgs_baselines.tracking import ReplayPolicy, Trajectory

    path = str(ns.trajectory)
    if "{hammer}" in path:
        if not ns.hammer:
            print(f"{prog}: --trajectory {path} needs --hammer", file=sys.stderr)
            return 2
        path = path.replace("{hammer}", ns.hammer)
    try:
        traj = Trajectory.load(path)
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    names = list(traj.joint_names)
    box: dict[str, ReplayPolicy] = {}

    def factory() -> BaselineService:
        policy = _in_policy_order(names, box, lambda rp, f, q: rp.step(f.stamp, q))
        svc = BaselineService(SessionArgs.from_namespace(ns), "replay", policy, need_pixels=False,
                              instance=ns.instance, ttl=ns.ttl, describe_timeout=ns.describe_timeout)
        law = _tracking_law(svc.desc, names, ns.kp)
        box["policy"] = ReplayPolicy(traj, law, period=ns.period, tolerance=ns.tolerance,
                                     settle_frames=ns.settle_frames, settle_timeout=ns.settle_timeout)
        return svc

    return _serve(factory)


# ---------------------------------------------------------------------------- behaviour cloning


def bc_main(argv: list[str], prog: str) -> int:
    p = argparse.ArgumentParser(prog=prog, description="Behaviour cloning as the controller process.",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--model", required=True, help="model file written by bc-train")
    p.add_argument("--reach-tol", type=float, default=0.01, help="arm within this of the target (rad)")
    p.add_argument("--steady-tol", type=float, default=0.005, help="target moving less than this (rad/frame)")
    p.add_argument("--steady-frames", type=int, default=5, help="frames reached and steady before CONVERGED")
    p.add_argument("--max-frames", type=int, default=200, help="FAULT after this many frames")
    p.add_argument("--smoothing", type=float, default=0.3, help="weight of the previous target in [0, 1)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    _common_controller_args(p)
    ns = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if ns.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    from covgs_baselines.bc import BCPredictor
    from covgs_baselines.service import BaselineService
    from covgs_baselines.tracking import TargetPolicy

    try:
        model = BCPredictor.load(ns.model, threads=ns.threads)
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    names = list(model.joint_names)
    box: dict[str, TargetPolicy] = {}

    def factory() -> BaselineService:
        policy = _in_policy_order(names, box, lambda tp, f, q: tp.step(q, model.predict(f.images)))
        svc = BaselineService(SessionArgs.from_namespace(ns), "bc", policy, need_pixels=True,
                              cameras=model.cameras, instance=ns.instance, ttl=ns.ttl,
                              describe_timeout=ns.describe_timeout)
        law = _tracking_law(svc.desc, names, ns.kp)
        box["policy"] = TargetPolicy(law, reach_tol=ns.reach_tol, steady_tol=ns.steady_tol,
                                     steady_frames=ns.steady_frames, max_frames=ns.max_frames,
                                     smoothing=ns.smoothing)
        return svc

    try:
        return _serve(factory)
    except ValueError as e:  # the model's cameras are not the robot's
        print(f"{prog}: {e}", file=sys.stderr)
        return 2


def bc_train_main(argv: list[str], prog: str) -> int:
    from covgs_baselines.bc import BCConfig

    d = BCConfig()
    p = argparse.ArgumentParser(prog=prog, description="Train the behaviour-cloning CNN.",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--dataset", nargs="+", required=True, help="datasets of scripted robot demos")
    p.add_argument("--val", nargs="*", default=[], help="datasets held out for validation metrics")
    p.add_argument("--out", required=True, help="model file to write")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--horizon", type=int, default=d.horizon,
                   help="target: joint values this many frames ahead (<0: the episode's goal)")
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--cameras", default="", help="comma-separated camera names (default: all)")
    p.add_argument("--stride", type=int, default=d.stride, help="use every n-th frame")
    p.add_argument("--batch", type=int, default=d.batch)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=d.threads)
    ns = p.parse_args(argv)
    import time

    from covgs_baselines import bc

    cfg = BCConfig(width=ns.width, height=ns.height, horizon=ns.horizon, stride=ns.stride, epochs=ns.epochs,
                   batch=ns.batch, lr=ns.lr, seed=ns.seed, threads=ns.threads,
                   cameras=[c for c in ns.cameras.split(",") if c])

    def log(s: str) -> None:
        print(s, flush=True)

    t0 = time.perf_counter()
    try:
        samples = bc.load_samples(ns.dataset, cfg, log)
        cfg.cameras = samples.cameras
        val = bc.load_samples(ns.val, cfg, log) if ns.val else None
    except Exception as e:  # unreadable datasets: a message, not a traceback
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    t_load = time.perf_counter() - t0
    log(f"{len(samples)} training frames from {len(samples.hammers)} episodes "
        f"({', '.join(sorted(set(samples.hammers)))}), cameras {samples.cameras}, loaded in {t_load:.0f} s")
    net, metrics, mean, std = bc.train(samples, cfg, val, log)
    metrics["load_wall_s"] = t_load
    out = bc.save_model(ns.out, net, cfg, mean, std, samples.joint_names, samples.cameras, metrics,
                        [str(Path(x).resolve()) for x in ns.dataset])
    summary = {k: metrics[k] for k in ("train", "val") if k in metrics}
    log(f"wrote {out}: {json.dumps(summary)}")
    return 0


# ---------------------------------------------------------------------------- dispatch


def main(argv: list[str] | None = None, prog: str = "covgs baseline") -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(prog))
        return 0
    name, rest = argv[0], argv[1:]
    sub = f"{prog} {name}"
    if name == "record-trajectory":
        from covgs_baselines.record import main as record_main

        return record_main(rest, sub)
    if name == "replay":
        return replay_main(rest, sub)
    if name == "bc":
        return bc_main(rest, sub)
    if name == "bc-train":
        return bc_train_main(rest, sub)
    print(f"{prog}: unknown name {name!r}\n\n{_usage(prog)}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
