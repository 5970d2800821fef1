"""``covgs camera-bridge``: publish an OpenCV video source as covgs Images. See README.md."""

from __future__ import annotations

import argparse
import logging
import sys
import threading

from covgs_shared.bus import Node, SessionArgs, add_session_args
from covgs_shared.keys import check_chunk
from covgs_shared.messages import Image
from covgs_shared.procs import StopSignal

from covgs_camera_bridge.calibration import CalibrationError, load_calibration
from covgs_camera_bridge.pipeline import Pipeline, PipelineConfig

log = logging.getLogger("covgs.camera_bridge")


def main(argv: list[str], prog: str = "covgs camera-bridge") -> int:
    p = argparse.ArgumentParser(prog=prog, description="Publish frames from an OpenCV "
                                "VideoCapture source on covgs/<robot>/camera/<NAME>/image.")
    p.add_argument("--source", required=True,
                   help="device index (0), video file, or stream URL (rtsp://, http://...)")
    p.add_argument("--camera", required=True, help="camera name in the keys")
    p.add_argument("--calibration", required=True,
                   help="OpenCV calibration YAML (camera_matrix, distortion_coefficients, "
                        "image_width, image_height)")
    p.add_argument("--undistort", action="store_true",
                   help="undistort frames; K becomes the pinhole K of the undistorted image")
    p.add_argument("--rate", type=float, default=0.0,
                   help="frames/s: playback rate of a file (default: its own), or a cap on a "
                        "live source (default: as delivered)")
    p.add_argument("--loop", action="store_true", help="restart a video file at its end")
    p.add_argument("--jpeg", action="store_true", help="publish jpeg instead of rgb8")
    p.add_argument("--jpeg-quality", type=int, default=90)
    p.add_argument("--instance", default=None, help="liveliness instance id (default: random)")
    add_session_args(p)
    ns = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        check_chunk(ns.camera, "camera")
        calib = load_calibration(ns.calibration)
    except (ValueError, CalibrationError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    cfg = PipelineConfig(source=ns.source, camera=ns.camera, calibration=calib,
                         undistort=ns.undistort, jpeg=ns.jpeg, jpeg_quality=ns.jpeg_quality,
                         rate=ns.rate, loop=ns.loop)
    node = Node("camera_bridge", SessionArgs.from_namespace(ns), instance=ns.instance)
    pub = node.publisher(node.keys.image(ns.camera), Image)
    first = threading.Event()

    def sink(img: Image) -> None:
        pub.put(img)
        first.set()

    pipeline = Pipeline(cfg, sink)
    try:
        pipeline.open()
    except OSError as e:
        node.close()
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    stop = threading.Event()
    StopSignal(stop.set)
    pipeline.start()
    try:
        while not stop.wait(0.2):
            if first.is_set() and node.state != "ready":
                # the token goes up with the first frame: a bridge without frames is not live
                node.ready(f"{ns.source} -> {pub.key}")
            node.counters.set("captured", pipeline.captured)
            node.counters.set("published", pipeline.published)
            node.counters.set("dropped", pipeline.slot.dropped)
            if pipeline.finished.is_set():
                break
    finally:
        pipeline.stop()
        node.close()
    if pipeline.error:
        print(f"{prog}: {pipeline.error}", file=sys.stderr)
        return 1
    log.info("published %d of %d frames", pipeline.published, pipeline.captured)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
