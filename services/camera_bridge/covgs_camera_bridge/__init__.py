"""The camera bridge: an OpenCV ``VideoCapture`` source on the covgs bus. See README.md."""

from covgs_camera_bridge.calibration import Calibration, load_calibration, opencv_to_covgs_K

__all__ = ["Calibration", "load_calibration", "opencv_to_covgs_K"]
