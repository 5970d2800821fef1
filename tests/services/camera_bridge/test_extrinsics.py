"""``covgs camera-extrinsics``: a camera's pose from a chessboard, on boards rendered here by
casting each pixel's ray onto the board's plane (so the truth is known exactly)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from covgs_camera_bridge.calibration import Calibration, load_calibration, save_calibration
from covgs_camera_bridge.extrinsics import (
    board_points,
    find_corners,
    main,
    pose_from_corners,
    pose_from_vector,
)

W, H = 320, 240
K_CV = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])
PATTERN, SQUARE = (9, 6), 0.02


def render_board(T_cam_board: np.ndarray, K: np.ndarray = K_CV, pattern: tuple[int, int] = PATTERN,
                 square: float = SQUARE, ss: int = 3) -> np.ndarray:
    """A grey scene with the board: (cols + 1) x (rows + 1) squares around the inner corners
    and a white margin of one square, ``ss`` x ``ss`` rays a pixel (OpenCV pixel centres)."""
    cols, rows = pattern
    offsets = (np.arange(ss) + 0.5) / ss - 0.5
    v, u = np.mgrid[0:H, 0:W]
    U = np.broadcast_to(u[..., None, None] + offsets[None, None, None, :], (H, W, ss, ss))
    V = np.broadcast_to(v[..., None, None] + offsets[None, None, :, None], (H, W, ss, ss))
    rays = np.linalg.inv(K) @ np.stack([U.ravel(), V.ravel(), np.ones(U.size)])
    R, t = T_cam_board[:3, :3], T_cam_board[:3, 3]
    depth = (R[:, 2] @ t) / (R[:, 2] @ rays)
    b = R.T @ (rays * depth - t[:, None]) / square
    on_board = (b[0] >= -1) & (b[0] < cols) & (b[1] >= -1) & (b[1] < rows)
    on_margin = (b[0] >= -2) & (b[0] < cols + 1) & (b[1] >= -2) & (b[1] < rows + 1)
    black = on_board & ((np.floor(b[0]) + np.floor(b[1])) % 2 == 0)
    value = np.where(black, 0.0, np.where(on_margin & (depth > 0), 255.0, 90.0))
    grey = value.reshape(H, W, ss, ss).mean(axis=(2, 3)).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


def centred(T_cam_centre: np.ndarray) -> np.ndarray:
    """The board pose whose pattern centre is at ``T_cam_centre``."""
    shift = np.eye(4)
    shift[:2, 3] = [-(PATTERN[0] - 1) * SQUARE / 2, -(PATTERN[1] - 1) * SQUARE / 2]
    return T_cam_centre @ shift


def pose_errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation degrees) between two poses."""
    dt = 1000.0 * float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))
    cos = (np.trace(T[:3, :3].T @ T_true[:3, :3]) - 1.0) / 2.0
    return dt, float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def write_calibration(path: Path) -> Path:
    return save_calibration(Calibration(K=K_CV, dist=np.zeros(5), width=W, height=H), path)


@pytest.mark.parametrize("turn", [0.0, 0.5 * np.pi, np.pi, -2.5])
def test_the_board_pose_is_found_whichever_way_round_the_board_is(turn: float) -> None:
    T_true = centred(pose_from_vector([0.01, -0.02, 0.45, 0.4, -0.3, 0.0])
                     @ pose_from_vector([0, 0, 0, 0, 0, turn]))
    corners = find_corners(render_board(T_true), PATTERN)
    assert corners is not None and corners.shape == (54, 2)
    cal = Calibration(K=K_CV, dist=np.zeros(5), width=W, height=H)
    fit = pose_from_corners(corners, cal, PATTERN, SQUARE)
    dt, dR = pose_errors(fit.T_cam_board, T_true)
    # an even-by-odd board has one first corner, so a half turn is not a solution
    assert dt < 1.0 and dR < 0.3, (dt, dR)
    assert fit.rms_px < 0.3


def test_boards_that_look_the_same_turned_half_round_are_refused() -> None:
    assert board_points((9, 6), 0.02).shape == (54, 3)
    np.testing.assert_allclose(board_points((9, 6), 0.02)[10], [0.02, 0.02, 0.0])
    for pattern in [(7, 5), (8, 6)]:
        with pytest.raises(ValueError, match="ambiguous"):
            board_points(pattern, 0.02)
    with pytest.raises(ValueError, match="positive"):
        board_points((9, 6), 0.0)


def test_two_cameras_get_the_poses_they_have_in_the_world(tmp_path: Path) -> None:
    """The use it exists for: one board, seen by both cameras, placed at a known pose."""
    T_world_board = pose_from_vector([0.5, 0.1, 0.02, 0.0, 0.0, 0.3])
    board_pose = "0.5,0.1,0.02,0,0,0.3"
    # two cameras 0.3 m apart, both looking at the board from about 0.5 m
    T_cam_board = {"left": centred(pose_from_vector([0.03, 0.0, 0.5, 0.3, 0.25, 0.0])),
                   "right": centred(pose_from_vector([-0.04, 0.01, 0.48, 0.25, -0.35, 0.1]))}
    calib = write_calibration(tmp_path / "calib.yaml")
    got = {}
    for cam, T in T_cam_board.items():
        image = tmp_path / f"{cam}.png"
        cv2.imwrite(str(image), render_board(T))
        out = tmp_path / f"{cam}.yaml"
        rc = main(["--image", str(image), "--calibration", str(calib), "--board", "9x6",
                   "--square", str(SQUARE), "--board-pose", board_pose, "--out", str(out),
                   "--show", str(tmp_path / f"{cam}_axes.png")])
        assert rc == 0
        loaded = load_calibration(out)
        assert loaded.T_world_cam is not None
        np.testing.assert_allclose(loaded.K, K_CV)
        got[cam] = loaded.T_world_cam
        dt, dR = pose_errors(loaded.T_world_cam, T_world_board @ np.linalg.inv(T))
        assert dt < 2.0 and dR < 0.3, (cam, dt, dR)
        assert cv2.imread(str(tmp_path / f"{cam}_axes.png")) is not None
    # what stereo needs: the right camera as seen from the left one
    T_left_right = np.linalg.inv(got["left"]) @ got["right"]
    T_true = T_cam_board["left"] @ np.linalg.inv(T_cam_board["right"])
    dt, dR = pose_errors(T_left_right, T_true)
    assert dt < 3.0 and dR < 0.5, (dt, dR)  # both cameras' errors


def test_the_cli_names_what_went_wrong_and_writes_nothing(tmp_path: Path) -> None:
    calib = write_calibration(tmp_path / "calib.yaml")
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((H, W, 3), 90, np.uint8))
    board = tmp_path / "board.png"
    cv2.imwrite(str(board), render_board(centred(pose_from_vector([0, 0, 0.45, 0.3, 0, 0]))))
    out = tmp_path / "out.yaml"
    base = ["--calibration", str(calib), "--square", "0.02", "--out", str(out)]
    assert main(["--image", str(blank), "--board", "9x6", *base]) == 1  # no board in it
    assert main(["--image", str(board), "--board", "9x6", "--max-rms", "1e-6", *base]) == 1
    assert main(["--image", str(board), "--board", "8x6", *base]) == 2  # ambiguous board
    assert main(["--image", str(board), "--board", "9x6", "--board-pose", "1,2,3", *base]) == 2
    assert main(["--image", str(tmp_path / "none.png"), "--board", "9x6", *base]) == 1
    assert not out.exists()
    with pytest.raises(SystemExit):
        main(["--image", str(board), "--board", "nine", *base])
    assert main(["--image", str(board), "--board", "9x6", *base]) == 0
    assert load_calibration(out).T_world_cam is not None


def test_a_video_source_is_searched_for_its_first_frame_with_the_board(tmp_path: Path) -> None:
    video = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (W, H))
    assert writer.isOpened()
    T_true = centred(pose_from_vector([0.0, 0.0, 0.45, 0.35, 0.2, 0.0]))
    for i in range(4):
        writer.write(render_board(T_true) if i >= 2 else np.full((H, W, 3), 90, np.uint8))
    writer.release()
    calib = write_calibration(tmp_path / "calib.yaml")
    out = tmp_path / "out.yaml"
    args = ["--source", str(video), "--calibration", str(calib), "--board", "9x6",
            "--square", str(SQUARE), "--out", str(out)]
    assert main([*args, "--frames", "2"]) == 1  # the board only appears in the third frame
    assert main(args) == 0
    T_world_cam = load_calibration(out).T_world_cam
    assert T_world_cam is not None
    # the board is the world by default; jpeg frames cost some precision
    dt, dR = pose_errors(T_world_cam, np.linalg.inv(T_true))
    assert dt < 3.0 and dR < 0.5, (dt, dR)
