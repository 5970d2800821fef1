"""A camera's pose from one image of a chessboard at a known place: ``covgs camera-extrinsics``.

Perception chooses the two views' picks together when it knows where the cameras are
(``T_world_cam`` on the images; perception README, "The two views together"). The simulator
knows; a real rig learns it here: put a chessboard where the cameras see it, take a frame
from each camera, and run this once per camera with the same board pose. The result is the
calibration file with ``T_world_cam`` added, which ``covgs camera-bridge --calibration`` then
publishes with every frame.

Only the cameras' poses relative to each other matter to perception, so the board may define
the world (the default, ``--board-pose 0,0,0,0,0,0``). Give the board's pose in the robot's
base frame instead when other consumers want that world.

Convention:
- The board frame: origin at the first inner corner OpenCV reports, x along the pattern's
  rows (``cols`` corners), y along its columns, z into the board (right-handed). Inner corner
  (i, j), i < cols, j < rows, is at (i s, j s, 0) for the square size s in metres.
- ``T_world_cam`` = ``T_world_board @ inv(T_cam_board)``: camera-frame points to the world,
  OpenCV camera frame (x right, y down, z forward).
- The board must have one odd and one even count of inner corners (9x6, say). Any other
  board looks the same after a half turn, OpenCV numbers it from either end, and two cameras
  could put its origin at opposite corners; :func:`board_points` refuses it. ``--show`` draws
  the axes found.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from covgs_camera_bridge.calibration import (
    Calibration,
    CalibrationError,
    load_calibration,
    save_calibration,
)
from covgs_camera_bridge.pipeline import parse_source


def board_points(pattern: tuple[int, int], square_m: float) -> np.ndarray:
    """The inner corners in the board frame, in OpenCV's detection order (row by row).

    Shapes: -> (cols * rows, 3), metres.
    """
    cols, rows = pattern
    if cols < 2 or rows < 2 or not square_m > 0:
        raise ValueError(f"a board needs at least 2x2 inner corners and a positive square, "
                         f"got {cols}x{rows} and {square_m}")
    if (cols + rows) % 2 == 0:
        raise ValueError(f"a {cols}x{rows} board looks the same turned half round, so its "
                         "origin is ambiguous: use one with an odd and an even count of inner "
                         "corners (9x6)")
    jj, ii = np.mgrid[0:rows, 0:cols]
    return np.stack([ii.ravel() * square_m, jj.ravel() * square_m,
                     np.zeros(cols * rows)], axis=1).astype(np.float64)


def find_corners(bgr: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    """The board's inner corners to sub-pixel precision, OpenCV pixel convention (centres at
    integers), or None when the whole pattern is not found.

    Shapes: (H, W, 3) or (H, W) uint8 -> (cols * rows, 2).
    """
    gray = bgr if bgr.ndim == 2 else cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
    if not found or corners is None:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), criteria)
    return np.asarray(corners, np.float64).reshape(-1, 2)


@dataclass(frozen=True)
class BoardPose:
    """What one image of the board gives: the board in the camera frame and how well it fits."""

    T_cam_board: np.ndarray  # (4, 4)
    rms_px: float  # reprojection error of the corners, pixels
    corners_px: np.ndarray  # (n, 2), OpenCV pixel convention


def pose_from_corners(corners_px: np.ndarray, calib: Calibration, pattern: tuple[int, int],
                      square_m: float) -> BoardPose:
    """``T_cam_board`` from detected corners by PnP, refined by Levenberg-Marquardt.

    ``calib`` must be for the image's size (:meth:`Calibration.for_size`); its K and the
    corners share OpenCV's pixel convention, so neither is shifted here.

    Shapes: corners_px (cols * rows, 2) -> T_cam_board (4, 4).
    """
    obj = board_points(pattern, square_m)
    img = np.asarray(corners_px, np.float64).reshape(-1, 2)
    if img.shape[0] != obj.shape[0]:
        raise ValueError(f"{img.shape[0]} corners for a {pattern[0]}x{pattern[1]} board")
    ok, rvec, tvec = cv2.solvePnP(obj, img, calib.K, calib.dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError("no pose fits the corners")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, calib.K, calib.dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, calib.K, calib.dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3)
    return BoardPose(T_cam_board=T, rms_px=rms, corners_px=img)


def pose_from_vector(values: list[float]) -> np.ndarray:
    """``x, y, z, rx, ry, rz`` (metres; a rotation vector in radians) -> a 4x4 rigid transform."""
    if len(values) != 6:
        raise ValueError(f"a pose is 6 numbers x,y,z,rx,ry,rz; got {len(values)}")
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(values[3:], np.float64).reshape(3, 1))[0]
    T[:3, 3] = values[:3]
    return T


def T_world_cam_from_board(T_world_board: np.ndarray, T_cam_board: np.ndarray) -> np.ndarray:
    """The camera's pose from the board's in the world and in the camera.

    Shapes: (4, 4), (4, 4) -> (4, 4).
    """
    return np.asarray(T_world_board, np.float64) @ np.linalg.inv(T_cam_board)


def _grab(source: str, pattern: tuple[int, int], frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The first of ``frames`` frames of a video source in which the board is found."""
    cap = cv2.VideoCapture(parse_source(source))
    if not cap.isOpened():
        raise OSError(f"cannot open video source {source!r}")
    try:
        for _ in range(frames):
            ok, bgr = cap.read()
            if not ok:
                break
            corners = find_corners(bgr, pattern)
            if corners is not None:
                return bgr, corners
    finally:
        cap.release()
    raise LookupError(f"no {pattern[0]}x{pattern[1]} board in {frames} frames of {source!r}")


def _pattern(text: str) -> tuple[int, int]:
    cols, sep, rows = text.lower().partition("x")
    if not sep:
        raise argparse.ArgumentTypeError(f"--board wants COLSxROWS inner corners, got {text!r}")
    try:
        return int(cols), int(rows)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--board wants COLSxROWS, got {text!r}") from e


def main(argv: list[str], prog: str = "covgs camera-extrinsics") -> int:
    p = argparse.ArgumentParser(prog=prog, description="A camera's T_world_cam from one image "
                                "of a chessboard; writes the calibration file with it added.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", help="a still image straight from the camera (raw: the "
                     "calibration's distortion is applied)")
    src.add_argument("--source", help="a device index, video file or stream URL: its first "
                     "frame with the whole board is used")
    p.add_argument("--frames", type=int, default=100, help="frames of --source to search")
    p.add_argument("--calibration", required=True, help="the camera's OpenCV calibration YAML")
    p.add_argument("--board", required=True, type=_pattern, metavar="COLSxROWS",
                   help="inner corners of the chessboard, e.g. 9x6")
    p.add_argument("--square", required=True, type=float, help="square size, metres")
    p.add_argument("--board-pose", default="0,0,0,0,0,0", metavar="X,Y,Z,RX,RY,RZ",
                   help="the board in the world: metres and a rotation vector in radians "
                        "(default: the board is the world)")
    p.add_argument("--max-rms", type=float, default=1.0,
                   help="refuse a fit whose corners reproject worse than this, pixels")
    p.add_argument("--out", required=True, help="where to write the calibration with the pose")
    p.add_argument("--show", default=None, help="also write the image with the axes drawn")
    ns = p.parse_args(argv)
    try:
        calib = load_calibration(ns.calibration)
        T_world_board = pose_from_vector([float(v) for v in ns.board_pose.split(",")])
        board_points(ns.board, ns.square)
    except (ValueError, CalibrationError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    try:
        if ns.image is not None:
            bgr = cv2.imread(ns.image, cv2.IMREAD_COLOR)
            if bgr is None:
                raise OSError(f"cannot read image {ns.image!r}")
            corners = find_corners(bgr, ns.board)
            if corners is None:
                raise LookupError(f"no {ns.board[0]}x{ns.board[1]} board in {ns.image}")
        else:
            bgr, corners = _grab(ns.source, ns.board, ns.frames)
        h, w = bgr.shape[:2]
        sized = calib.for_size(w, h)
        fit = pose_from_corners(corners, sized, ns.board, ns.square)
    except (OSError, LookupError, ValueError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    if fit.rms_px > ns.max_rms:
        print(f"{prog}: the corners reproject {fit.rms_px:.2f} px off (--max-rms "
              f"{ns.max_rms}): a blurred frame, a bent board or a wrong calibration",
              file=sys.stderr)
        return 1
    T_world_cam = T_world_cam_from_board(T_world_board, fit.T_cam_board)
    save_calibration(replace(calib, T_world_cam=T_world_cam), ns.out,
                     extrinsics_rms_px=fit.rms_px)
    if ns.show:
        drawn = bgr.copy()
        cv2.drawChessboardCorners(drawn, ns.board, fit.corners_px.astype(np.float32)
                                  .reshape(-1, 1, 2), True)
        rvec = cv2.Rodrigues(fit.T_cam_board[:3, :3])[0]
        cv2.drawFrameAxes(drawn, sized.K, sized.dist, rvec, fit.T_cam_board[:3, 3],
                          3 * ns.square)
        cv2.imwrite(ns.show, drawn)
    dist_m = float(np.linalg.norm(fit.T_cam_board[:3, 3]))
    print(f"board {dist_m:.3f} m from the camera, corners reproject {fit.rms_px:.3f} px")
    print("T_world_cam =")
    print(np.array2string(T_world_cam, precision=5, suppress_small=True))
    print(f"written to {Path(ns.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
