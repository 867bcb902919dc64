"""Camera side of the rig: calibration boards, board detection, mono and stereo calibration of
a (surgical) stereo microscope, synthetic board images, and the files they write.

* :mod:`.board` — board definition (board YAML) and geometry;
* :mod:`.sources` — images from folders, arrays or ROS 1 bags; stereo pairing rules;
* :mod:`.detect` — chessboard / ChArUco detection, in parallel, with overlays;
* :mod:`.calibrate` — :func:`calibrate_camera`, :func:`calibrate_stereo` (the CLI's entry
  points) on top of :func:`calibrate_mono` and :func:`calibrate_stereo_pair`;
* :mod:`.synthetic` — rendered views of a board seen by a known camera or stereo rig;
* :mod:`.report` — stereo YAML, Markdown/JSON report, per-view error plot.

OpenCV is imported inside the functions that use it, so importing this package stays light.
"""

from .board import Board, read_board_yaml, write_board_yaml
from .calibrate import (CalibrationOptions, calibrate_camera, calibrate_mono, calibrate_stereo,
                        calibrate_stereo_pair)
from .detect import CameraWarning, detect_views

__all__ = ["Board", "read_board_yaml", "write_board_yaml", "CalibrationOptions", "calibrate_camera",
           "calibrate_mono", "calibrate_stereo", "calibrate_stereo_pair", "CameraWarning", "detect_views"]
