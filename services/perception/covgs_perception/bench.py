"""``covgs bench perception``: image-to-error latency and rates of the live perception service.

Starts, as real processes on a private router (free loopback port, own key root): the sim
service (realtime clock, its two cameras at ``--width x --height``, ``--camera-rate``), the
controller when it is installed (so the machine carries the whole loop: images, errors,
commands), and ``covgs perception`` with a model (``--model``, or an untrained model of the
default architecture, which costs per frame what a trained one costs). It subscribes to the
images and to the error stream and, over ``--seconds`` after a warm-up, reports:

- latency, as the service reports it (``latency``: image stamp to publication; the sim stamps
  an image when it starts rendering it, so this includes rendering and transport), median / p99
- the same cross-checked on the bench's clock: error receipt minus image stamp, and error
  receipt minus the bench's receipt of the frame's first image (no stamps involved)
- the sustained error rate, the complete image sets per second, per-camera image rate, and the
  frame sets the service skipped (``dropped``: it works on the newest set) and ``incomplete``

Printed as a table; ``--json OUT`` writes everything with the machine's load averages.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from importlib.util import find_spec
from pathlib import Path
from typing import Any

import numpy as np
from covgs_shared.bus import SessionArgs, alive, open_session, query, wait_alive
from covgs_shared.messages import GeometricError, Image, RobotDescription, Status
from covgs_shared.procs import free_port
from covgs_shared.wire import WireError, decode_as


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "covgs_shared.cli", *args]


def _untrained_model(path: Path, task: str) -> str:
    """An untrained model of the architecture and run-time sizes that training writes by
    default (``TrainConfig().model_config()``: 800 keypoints on a grid): selection costs what
    it costs with a trained model."""
    from covgs_shared.task import load_task

    from covgs_perception.learn.model import TaskModel, build_functions, new_info
    from covgs_perception.learn.train import TrainConfig

    spec = load_task(task)
    cfg = TrainConfig().model_config()
    TaskModel(spec, cfg, build_functions(spec, cfg), new_info({"untrained": True})).save(path)
    return str(path)


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def _ms(values: list[float]) -> dict[str, float]:
    v = [1000.0 * x for x in values]
    return {"median": _pct(v, 50), "p99": _pct(v, 99), "max": max(v) if v else float("nan"),
            "n": float(len(v))}


class Recorder:
    """What the bench sees on the bus: image arrivals, errors, the perception Status."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.first_image: dict[int, float] = {}  # frame id -> receipt of its first image
        self.cams: dict[int, set[str]] = {}
        self.complete: list[float] = []  # receipt times of complete sets
        self.images: dict[str, list[float]] = {}
        self.errors: list[tuple[float, GeometricError]] = []
        self.status: dict[str, Status] = {}
        self.n_cameras = 0

    def on_image(self, sample: Any) -> None:
        now = time.time()
        try:
            img = decode_as(Image, sample.payload.to_bytes())
        except WireError:
            return
        with self.lock:
            self.images.setdefault(img.camera, []).append(now)
            self.first_image.setdefault(img.frame_id, now)
            s = self.cams.setdefault(img.frame_id, set())
            s.add(img.camera)
            if self.n_cameras and len(s) == self.n_cameras:
                self.complete.append(now)
                del self.cams[img.frame_id]

    def on_error(self, sample: Any) -> None:
        now = time.time()
        try:
            msg = decode_as(GeometricError, sample.payload.to_bytes())
        except WireError:
            return
        with self.lock:
            self.errors.append((now, msg))

    def on_status(self, sample: Any) -> None:
        try:
            st = decode_as(Status, sample.payload.to_bytes())
        except WireError:
            return
        with self.lock:
            self.status[st.instance] = st

    def counters(self, instance: str) -> dict[str, float]:
        with self.lock:
            st = self.status.get(instance)
            return dict(st.counters) if st else {}


class Procs:
    def __init__(self, log_dir: Path, env: dict[str, str]) -> None:
        self.log_dir, self.env = log_dir, env
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, argv: list[str], extra_env: dict[str, str] | None = None) -> None:
        out = open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115 - the child keeps it
        self.procs[name] = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                                            env={**self.env, **(extra_env or {})},
                                            start_new_session=True)
        out.close()

    def running(self, name: str) -> bool:
        p = self.procs.get(name)
        return p is not None and p.poll() is None

    def tail(self, name: str, n: int = 15) -> str:
        path = self.log_dir / f"{name}.log"
        lines = path.read_text(errors="replace").splitlines() if path.exists() else []
        return "\n".join(lines[-n:])

    def stop_all(self) -> None:
        for p in reversed(list(self.procs.values())):
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def run(ns: argparse.Namespace) -> dict[str, Any]:
    root = f"bench{uuid.uuid4().hex[:6]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = SessionArgs(mode="client", connect=[endpoint], no_multicast_scouting=True, root=root)
    keys = args.keys()
    session_argv = args.to_argv()
    work = Path(tempfile.mkdtemp(prefix="covgs-bench-perception-"))
    procs = Procs(work, {**os.environ, "COVGS_ROOT": root})
    load_start = os.getloadavg()
    procs.start("router", _cli("router", "--listen", endpoint, "--no-multicast-scouting",
                               "--root", root))
    rec = Recorder()
    session = open_session(args, timeout=30)
    subs = [session.declare_subscriber(keys.images(), rec.on_image),
            session.declare_subscriber(keys.perception_error, rec.on_error),
            session.declare_subscriber(f"{root}/status/perception/*", rec.on_status)]
    instance = f"bench{uuid.uuid4().hex[:6]}"
    result: dict[str, Any] = {}
    try:
        procs.start("sim", _cli("sim", "--clock", "realtime", "--camera-rate", str(ns.rate),
                                "--width", str(ns.width), "--height", str(ns.height),
                                *session_argv))
        if ns.model:
            model, model_note = ns.model, ns.model
        else:
            model = _untrained_model(work / "model.pt", ns.task)
            model_note = "untrained, default architecture (the cost of a trained one)"
        if not wait_alive(session, keys, "sim", timeout=120):
            raise RuntimeError(f"the sim did not come up:\n{procs.tail('sim')}")
        desc = query(session, keys.describe, RobotDescription, timeout=10)
        cameras = [c.name for c in desc[0].cameras] if desc else []
        with rec.lock:
            rec.n_cameras = len(cameras) or 2
        controller = "not installed"
        if not ns.no_controller and find_spec("covgs_controller") is not None:
            procs.start("controller", _cli("controller", "--errors", "perception", *session_argv))
            controller = "started"
        elif ns.no_controller:
            controller = "off (--no-controller)"
        perception_argv = ["perception", "--model", model, "--task", ns.task,
                           "--threads", str(ns.threads), *session_argv]
        for setting in ns.settings:
            perception_argv += ["--set", setting]
        if cameras:
            perception_argv[1:1] = ["--cameras", ",".join(cameras)]
        procs.start("perception", _cli(*perception_argv), {"COVGS_INSTANCE": instance})

        def perception_up() -> bool:
            return ("perception", instance) in alive(session, keys, "perception", timeout=0.5)

        deadline = time.monotonic() + 120
        while not perception_up():
            if not procs.running("perception") or time.monotonic() > deadline:
                raise RuntimeError(f"perception did not come up:\n{procs.tail('perception')}")
            time.sleep(0.2)
        deadline = time.monotonic() + 60
        while not rec.errors:
            if not procs.running("perception") or time.monotonic() > deadline:
                raise RuntimeError(f"no error published:\n{procs.tail('perception')}")
            time.sleep(0.1)
        time.sleep(ns.warmup)  # past the first frames (model warm-up, the sim's first renders)
        c0 = rec.counters(instance)
        t0 = time.time()
        time.sleep(ns.seconds)
        t1 = time.time()
        time.sleep(1.5)  # the next Status, and errors of images received before t1
        c1 = rec.counters(instance)
        with rec.lock:
            errs = [(t, m) for t, m in rec.errors if t0 <= t < t1]
            first = dict(rec.first_image)
            complete = [t for t in rec.complete if t0 <= t < t1]
            per_cam = {c: sum(1 for t in ts if t0 <= t < t1) / (t1 - t0)
                       for c, ts in rec.images.items()}
        span = t1 - t0
        reported = [m.latency for _, m in errs]
        from_stamp = [t - m.image_stamp for t, m in errs]
        from_receipt = [t - first[m.image_seq] for t, m in errs if m.image_seq in first]

        def delta(name: str) -> float:
            return c1.get(name, 0.0) - c0.get(name, 0.0)

        sets = len(complete)
        result = {
            "config": {"seconds": ns.seconds, "width": ns.width, "height": ns.height,
                       "rate": ns.rate, "threads": ns.threads, "task": ns.task,
                       "model": model_note, "cameras": cameras, "controller": controller,
                       "warmup": ns.warmup, "settings": list(ns.settings)},
            "latency_ms": _ms(reported),
            "latency_from_stamp_ms": _ms(from_stamp),
            "latency_from_image_receipt_ms": _ms(from_receipt),
            "error_rate_hz": len(errs) / span,
            "image_sets_hz": sets / span,
            "images_hz": per_cam,
            "dropped": delta("dropped"),
            "incomplete": delta("incomplete"),
            "dropped_per_s": delta("dropped") / span,
            "errors_per_image_set": (len(errs) / sets) if sets else float("nan"),
            "process_errors": delta("process_errors"),
            "counters_end": c1,
            "controller_running_at_end": procs.running("controller") if controller == "started"
            else None,
            "machine": {"cores": os.cpu_count(), "load_start": load_start,
                        "load_end": os.getloadavg()},
            "logs": str(work),
        }
    finally:
        for s in subs:
            s.undeclare()
        session.close()
        procs.stop_all()
    return result


def table(r: dict[str, Any]) -> str:
    c = r["config"]
    rows = [
        ("setup", f"{len(c['cameras'])} cameras {c['width']}x{c['height']} at --camera-rate "
                  f"{c['rate']:g}; controller {c['controller']}; torch threads {c['threads']}"),
        ("model", c["model"] + (f" ({', '.join(c['settings'])})" if c.get("settings") else "")),
    ]
    for key, label in (("latency_ms", "latency (service's `latency`)"),
                       ("latency_from_stamp_ms", "latency (receipt - image stamp)"),
                       ("latency_from_image_receipt_ms", "latency (receipt - image receipt)")):
        v = r[key]
        rows.append((label, f"median {v['median']:.0f} ms, p99 {v['p99']:.0f} ms, "
                            f"max {v['max']:.0f} ms (n={int(v['n'])})"))
    imgs = ", ".join(f"{k} {v:.1f}" for k, v in sorted(r["images_hz"].items()))
    rows += [
        ("error rate", f"{r['error_rate_hz']:.2f} Hz ({r['errors_per_image_set']:.2f} per image set)"),
        ("image sets", f"{r['image_sets_hz']:.2f} Hz (images/s: {imgs})"),
        ("dropped (newest set wins)", f"{r['dropped']:.0f} ({r['dropped_per_s']:.2f}/s); "
                                      f"incomplete {r['incomplete']:.0f}"),
        ("machine", f"{r['machine']['cores']} cores, load {r['machine']['load_start'][0]:.1f} at "
                    f"start, {r['machine']['load_end'][0]:.1f} at end"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def main(argv: list[str] | None = None, prog: str = "covgs bench perception") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="measurement window")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds after the first error")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--rate", type=float, default=10.0, help="the sim's --camera-rate")
    ap.add_argument("--model", default=None, help="model file (default: an untrained one)")
    ap.add_argument("--task", default="hammering")
    ap.add_argument("--threads", type=int, default=1, help="the service's --threads")
    ap.add_argument("--no-controller", action="store_true", help="do not start the controller")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                    help="a run-time setting of the model, passed to the service (repeatable): "
                         "--set stereo=0")
    ap.add_argument("--json", dest="json_out", default=None, metavar="OUT", help="write the figures here")
    ns = ap.parse_args(argv)
    try:
        r = run(ns)
    except RuntimeError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    print(table(r))
    if ns.json_out:
        Path(ns.json_out).write_text(json.dumps(r, indent=2, default=float) + "\n")
        print(f"figures written to {ns.json_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
