"""``covgs bench sim``: how fast the sim service publishes, measured on the bus.

Starts a router on a free loopback port and the sim service (realtime clock) as real
processes, subscribes to its streams and counts complete image sets (every camera of one
frame_id) and joint states per second. Runs: the default two 640x480 cameras at the default
10 Hz, the same unthrottled, then unthrottled at decreasing resolutions to find the largest
that reaches 30 Hz.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
import uuid
from typing import Any

from covgs_shared.bus import SessionArgs, open_session, wait_alive
from covgs_shared.messages import Image
from covgs_shared.procs import free_port, stop
from covgs_shared.wire import decode_as

RESOLUTIONS = [(640, 480), (480, 360), (400, 300), (320, 240), (240, 180), (160, 120)]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "covgs_shared.cli", *args]


def measure(session_args: SessionArgs, env: dict[str, str], width: int, height: int, rate: float,
            seconds: float, cameras: str | None, workers: int | None) -> dict[str, float]:
    flags = ["--clock", "realtime", "--width", str(width), "--height", str(height),
             "--camera-rate", str(rate)]
    if cameras:
        flags += ["--cameras", cameras]
    if workers is not None:
        flags += ["--workers", str(workers)]
    proc = subprocess.Popen(_cli("sim", *flags, *session_args.to_argv()), env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    session = open_session(session_args)
    keys = session_args.keys()
    lock = threading.Lock()
    sets: dict[int, set[str]] = {}
    complete: list[float] = []
    joints: list[float] = []
    n_cams = [0]

    def on_image(sample: Any) -> None:
        img = decode_as(Image, sample.payload.to_bytes())
        with lock:
            s = sets.setdefault(img.frame_id, set())
            s.add(img.camera)
            if n_cams[0] and len(s) == n_cams[0]:
                complete.append(time.monotonic())
                del sets[img.frame_id]

    def on_joint(sample: Any) -> None:
        with lock:
            joints.append(time.monotonic())

    subs = [session.declare_subscriber(keys.images(), on_image),
            session.declare_subscriber(keys.joint_state, on_joint)]
    try:
        if not wait_alive(session, keys, "sim", timeout=90):
            raise RuntimeError("the sim service did not come up")
        from covgs_shared.bus import query
        from covgs_shared.messages import RobotDescription

        desc = query(session, keys.describe, RobotDescription, timeout=10)
        n_cams[0] = len(desc[0].cameras) if desc else 2
        time.sleep(1.0)  # warm-up: the first frames include the static layer's render
        t0 = time.monotonic()
        time.sleep(seconds)
        t1 = time.monotonic()
        with lock:
            n_img = sum(1 for t in complete if t0 <= t < t1)
            n_js = sum(1 for t in joints if t0 <= t < t1)
        return {"image_sets_hz": n_img / (t1 - t0), "joint_state_hz": n_js / (t1 - t0),
                "cameras": float(n_cams[0])}
    finally:
        for s in subs:
            s.undeclare()
        session.close()
        stop(proc)


def main(argv: list[str] | None = None, prog: str = "covgs bench sim") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0, help="measurement window per run")
    ap.add_argument("--cameras", default=None, help="camera file (default: the shipped stereo pair)")
    ap.add_argument("--workers", type=int, default=None, help="render processes of the sim")
    ap.add_argument("--quick", action="store_true", help="only the 640x480 runs")
    ns = ap.parse_args(argv)
    port = free_port()
    root = f"bench{uuid.uuid4().hex[:6]}"
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(_cli("router", "--listen", endpoint, "--no-multicast-scouting", "--root", root),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    args = SessionArgs(mode="client", connect=[endpoint], no_multicast_scouting=True, root=root)
    env = {**os.environ, "COVGS_ROOT": root}
    try:
        load = os.getloadavg()[0]
        print(f"machine: {os.cpu_count()} cores, load average {load:.1f} at start")
        r = measure(args, env, 640, 480, 10.0, ns.seconds, ns.cameras, ns.workers)
        print(f"640x480 x{int(r['cameras'])} at --camera-rate 10: {r['image_sets_hz']:.1f} image sets/s, "
              f"joint state {r['joint_state_hz']:.0f} Hz")
        best = None
        for w, h in RESOLUTIONS[:1] if ns.quick else RESOLUTIONS:
            r = measure(args, env, w, h, 1000.0, ns.seconds, ns.cameras, ns.workers)
            print(f"{w}x{h} x{int(r['cameras'])} unthrottled: {r['image_sets_hz']:.1f} image sets/s, "
                  f"joint state {r['joint_state_hz']:.0f} Hz")
            if best is None and r["image_sets_hz"] >= 30.0:
                best = (w, h)
                break
        if not ns.quick:
            print(f"largest resolution reaching 30 Hz: {f'{best[0]}x{best[1]}' if best else 'none tried'}")
        print(f"machine load average now {os.getloadavg()[0]:.1f} (shared machines inflate these times)")
    finally:
        router.terminate()
        router.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
