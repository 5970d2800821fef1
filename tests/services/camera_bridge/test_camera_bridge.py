"""Camera bridge: calibration files, the capture/publish pipeline, and the CLI over real Zenoh.

Every video and calibration file is written here with OpenCV itself."""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from covgs_camera_bridge.__main__ import main as camera_main
from covgs_camera_bridge.calibration import CalibrationError, load_calibration, save_calibration
from covgs_camera_bridge.pipeline import Pipeline, PipelineConfig
from covgs_shared.bus import alive, open_session
from covgs_shared.messages import Image
from covgs_shared.wire import decode_as

from tests.conftest import RouterHandle, covgs_cmd, wait_until

W, H = 64, 48
K_CV = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])
DIST = np.array([[-0.3, 0.08, 0.0, 0.0, 0.0]])


#: a camera 1.2 m up and 0.5 m back, looking down at 30 degrees (camera-frame points to world)
T_WORLD_CAM = np.array([[1.0, 0.0, 0.0, 0.1],
                        [0.0, -np.sin(np.pi / 6), np.cos(np.pi / 6), -0.5],
                        [0.0, -np.cos(np.pi / 6), -np.sin(np.pi / 6), 1.2],
                        [0.0, 0.0, 0.0, 1.0]])


def write_calibration(path: Path, K: np.ndarray = K_CV, dist: np.ndarray = DIST,
                      size: tuple[int, int] = (W, H), T_world_cam: np.ndarray | None = None
                      ) -> Path:
    """What cv2.calibrateCamera's sample program stores (and ``T_world_cam`` when given, as
    ``covgs camera-extrinsics`` adds it)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("calibration_time", "test")
    fs.write("image_width", size[0])
    fs.write("image_height", size[1])
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", dist)
    fs.write("avg_reprojection_error", 0.2)
    if T_world_cam is not None:
        fs.write("T_world_cam", T_world_cam)
    fs.release()
    return path


def frame_bgr(i: int) -> np.ndarray:
    """Top half: a grey level that encodes the frame index; bottom half: blue (BGR)."""
    img = np.zeros((H, W, 3), np.uint8)
    img[: H // 2] = 20 + 20 * (i % 10)
    img[H // 2 :] = (255, 0, 0)
    cv2.line(img, (0, 0), (W - 1, H - 1), (0, 255, 0), 2)  # something undistortion moves
    return img


def write_video(path: Path, n: int = 10, fps: float = 30.0) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    assert w.isOpened()
    for i in range(n):
        w.write(frame_bgr(i))
    w.release()
    return path


def index_of(rgb: np.ndarray) -> int:
    # the red channel's median: the green diagonal line is neither red nor the majority
    return round((float(np.median(rgb[: H // 2 - 4, :, 0])) - 20) / 20)


def run_pipeline(cfg: PipelineConfig, until, sink_delay: float = 0.0):  # type: ignore[no-untyped-def]
    got: list[Image] = []

    def sink(img: Image) -> None:
        got.append(img)
        if sink_delay:
            time.sleep(sink_delay)

    p = Pipeline(cfg, sink)
    p.start()
    try:
        wait_until(lambda: until(p, got), timeout=15, what="pipeline output")
    finally:
        p.stop()
    return p, got


# ---------------------------------------------------------------------------- calibration


def test_calibration_file_is_read_and_converted_to_pixel_corners(tmp_path: Path) -> None:
    cal = load_calibration(write_calibration(tmp_path / "c.yaml"))
    assert (cal.width, cal.height) == (W, H)
    np.testing.assert_allclose(cal.K, K_CV)
    np.testing.assert_allclose(cal.dist, DIST.reshape(-1))
    half = cal.for_size(W // 2, H // 2)
    # half the resolution: focal lengths halve, and the centre of a 64 px image stays central
    assert half.K[0, 0] == pytest.approx(30.0)
    assert half.K[0, 2] + 0.5 == pytest.approx((K_CV[0, 2] + 0.5) / 2)
    with pytest.raises(CalibrationError, match="aspect"):
        cal.for_size(W, W)


def test_a_camera_pose_in_the_calibration_file_is_kept_through_scaling_and_saving(
        tmp_path: Path) -> None:
    cal = load_calibration(write_calibration(tmp_path / "c.yaml", T_world_cam=T_WORLD_CAM))
    assert cal.T_world_cam is not None
    np.testing.assert_allclose(cal.T_world_cam, T_WORLD_CAM)
    # another resolution or undistortion changes the pixels, never where the camera is
    np.testing.assert_allclose(cal.for_size(W // 2, H // 2).T_world_cam, T_WORLD_CAM)
    np.testing.assert_allclose(cal.undistorted()[0].T_world_cam, T_WORLD_CAM)
    again = load_calibration(save_calibration(cal, tmp_path / "saved.yaml", note="x"))
    np.testing.assert_allclose(again.T_world_cam, T_WORLD_CAM)
    np.testing.assert_allclose(again.K, cal.K)
    np.testing.assert_allclose(again.dist, cal.dist)
    assert load_calibration(write_calibration(tmp_path / "none.yaml")).T_world_cam is None


@pytest.mark.parametrize("broken", ["missing", "no_matrix", "bad_dist", "scaled_pose",
                                    "projective_pose", "reflected_pose", "pose_not_4x4"])
def test_bad_calibration_files_are_refused(tmp_path: Path, broken: str) -> None:
    path = tmp_path / "c.yaml"
    bad_pose = T_WORLD_CAM.copy()
    if broken == "no_matrix":
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", W)
        fs.release()
    elif broken == "bad_dist":
        write_calibration(path, dist=np.zeros((1, 3)))
    elif broken == "scaled_pose":
        bad_pose[:3, :3] *= 1.01
        write_calibration(path, T_world_cam=bad_pose)
    elif broken == "projective_pose":
        bad_pose[3, 0] = 0.1
        write_calibration(path, T_world_cam=bad_pose)
    elif broken == "reflected_pose":
        bad_pose[:3, 0] *= -1.0
        write_calibration(path, T_world_cam=bad_pose)
    elif broken == "pose_not_4x4":
        write_calibration(path, T_world_cam=T_WORLD_CAM[:3])
    with pytest.raises(CalibrationError, match="T_world_cam" if "pose" in broken else None):
        load_calibration(path)


def test_cli_refuses_a_bad_calibration_before_touching_the_bus(tmp_path: Path) -> None:
    rc = camera_main(["--source", "0", "--camera", "c", "--calibration",
                      str(tmp_path / "nope.yaml"), "--connect", "tcp/127.0.0.1:1"])
    assert rc == 2


# ---------------------------------------------------------------------------- pipeline


def test_undistort_publishes_the_undistorted_image_and_its_pinhole_K(tmp_path: Path) -> None:
    video = write_video(tmp_path / "v.avi", n=3)
    cal = load_calibration(write_calibration(tmp_path / "c.yaml"))
    cfg = PipelineConfig(source=str(video), camera="cam", calibration=cal, undistort=True)
    p, got = run_pipeline(cfg, lambda p, got: p.finished.is_set())
    assert got, "nothing published"
    ok, raw = cv2.VideoCapture(str(video)).read()
    assert ok
    new_K, _ = cv2.getOptimalNewCameraMatrix(K_CV, DIST, (W, H), 0.0, (W, H))
    expected = cv2.undistort(raw, K_CV, DIST, None, new_K)[..., ::-1]
    img = got[0]
    assert img.frame_id == 0 and img.encoding == "rgb8" and img.camera == "cam"
    assert np.abs(img.data.astype(int) - expected.astype(int)).mean() < 2.0
    assert np.abs(img.data.astype(int) - raw[..., ::-1].astype(int)).mean() > 5.0
    np.testing.assert_allclose(img.K[:2, :2], new_K[:2, :2])
    np.testing.assert_allclose(img.K[:2, 2], new_K[:2, 2] + 0.5)
    assert p.published_calibration is not None
    assert not np.any(p.published_calibration.dist)
    assert img.dist is None  # undistorted: nil on the bus


def test_jpeg_frames_decode_to_the_source_colours(tmp_path: Path) -> None:
    video = write_video(tmp_path / "v.avi", n=3)
    cal = load_calibration(write_calibration(tmp_path / "c.yaml"))
    cfg = PipelineConfig(source=str(video), camera="cam", calibration=cal, jpeg=True)
    _, got = run_pipeline(cfg, lambda p, got: p.finished.is_set())
    img = got[0]
    assert img.encoding == "jpeg" and img.data.ndim == 1
    rgb = img.rgb()
    assert rgb.shape == (H, W, 3)
    blue = rgb[H - 8 :, 8:-8].reshape(-1, 3).mean(axis=0)
    assert blue[2] > 200 and blue[0] < 50  # blue stays blue: BGR was converted once, not twice
    np.testing.assert_allclose(img.K, K_CV + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    # a raw frame tells its consumers how it is distorted
    assert img.dist is not None
    np.testing.assert_allclose(img.dist, DIST.reshape(-1))


def test_a_slow_consumer_gets_the_newest_frame_not_a_backlog(tmp_path: Path) -> None:
    video = write_video(tmp_path / "v.avi", n=60)
    cal = load_calibration(write_calibration(tmp_path / "c.yaml"))
    cfg = PipelineConfig(source=str(video), camera="cam", calibration=cal, rate=200.0)
    p, got = run_pipeline(cfg, lambda p, got: p.finished.is_set(), sink_delay=0.05)
    ids = [img.frame_id for img in got]
    assert p.captured == 60
    assert p.slot.dropped > 0 and len(ids) < 30
    assert ids == sorted(set(ids))
    assert ids[-1] == 59  # the last frame of the file is what the slow consumer ends on
    assert index_of(got[-1].data) == 59 % 10


def test_loop_restarts_the_file_and_keeps_counting(tmp_path: Path) -> None:
    video = write_video(tmp_path / "v.avi", n=10)
    cal = load_calibration(write_calibration(tmp_path / "c.yaml"))
    cfg = PipelineConfig(source=str(video), camera="cam", calibration=cal, rate=100.0,
                         loop=True)
    p, got = run_pipeline(cfg, lambda p, got: got and got[-1].frame_id >= 25)
    assert not p.finished.is_set() or p.error is None
    late = [img for img in got if img.frame_id >= 10]
    assert late
    for img in late:
        assert index_of(img.data) == img.frame_id % 10


# ---------------------------------------------------------------------------- over the bus


def test_cli_publishes_frames_with_intrinsics_and_liveliness(router: RouterHandle,
                                                            tmp_path: Path) -> None:
    video = write_video(tmp_path / "v.avi", n=10)
    calib = write_calibration(tmp_path / "c.yaml", T_world_cam=T_WORLD_CAM)
    args = router.args("rig")
    keys = args.keys()
    session = open_session(args)
    got: list[Image] = []
    lock = threading.Lock()

    def on_image(sample) -> None:  # type: ignore[no-untyped-def]
        with lock:
            got.append(decode_as(Image, sample.payload.to_bytes()))

    sub = session.declare_subscriber(keys.image("front"), on_image)
    proc = subprocess.Popen(
        covgs_cmd("camera-bridge", "--source", str(video), "--camera", "front",
                  "--calibration", str(calib), "--rate", "50", "--loop", "--instance", "t1",
                  *args.to_argv()),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        wait_until(lambda: len(got) >= 15, timeout=20, what="15 frames")
        wait_until(lambda: ("camera_bridge", "t1") in alive(session, keys, "camera_bridge"),
                   timeout=5, what="liveliness token")
        with lock:
            frames = list(got)
        last = frames[-1]
        assert (last.camera, last.width, last.height, last.encoding) == ("front", W, H, "rgb8")
        np.testing.assert_allclose(last.K, K_CV + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
        assert last.data[H - 4, W // 2, 2] > 200  # blue, in RGB order
        # the calibrated pose and the lens reach perception with every frame
        np.testing.assert_allclose(last.T_world_cam, T_WORLD_CAM)
        np.testing.assert_allclose(last.dist, DIST.reshape(-1))
        assert [f.seq for f in frames] == sorted({f.seq for f in frames})
        assert all(b.stamp >= a.stamp for a, b in zip(frames, frames[1:], strict=False))
        assert max(f.frame_id for f in frames) >= 10  # looped past the end of the file
        assert abs(time.time() - last.stamp) < 2.0
    finally:
        proc.terminate()
        out = proc.communicate(timeout=10)[0].decode()
        sub.undeclare()
    assert proc.returncode == 0, out
    wait_until(lambda: not alive(session, keys, "camera_bridge"), timeout=5,
               what="token withdrawn")
    session.close()
