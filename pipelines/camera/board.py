"""Calibration boards: their definition (a small YAML file) and their geometry.

Board YAML keys (one mapping; lengths in ``units``)::

    type: chessboard        # chessboard | charuco
    inner_corners: [9, 6]   # chessboard only: inner corners across (x, cols) and down (y, rows)
    squares: [7, 5]         # charuco only: squares across (x) and down (y)
    square_size: 2.5        # side of one square
    marker_size: 1.8        # charuco only: side of an ArUco marker (< square_size)
    units: mm               # m | cm | mm | um  (converted to metres on reading)
    dictionary: DICT_5X5_100   # charuco only: a cv2.aruco predefined dictionary name
    legacy_pattern: false   # charuco only: layout of OpenCV < 4.6 / calib.io for an even row count
    detector: classic       # chessboard only: classic (findChessboardCorners + cornerSubPix) | sb
    subpix_window: auto     # cornerSubPix half window w in pixels (window (2w+1)²): auto
                            #   (default) adapts it per corner to the corner spacing seen in the
                            #   image (up to 11); an integer fixes it (11 = OpenCV's samples).
                            #   For ChArUco an integer caps the marker-clear window (detect.py)

Board frame (metres, z = 0 on the board, z pointing away from a camera that reads the board):

* chessboard: origin at the first inner corner OpenCV reports, x along the corner rows
  (``cols`` corners), y down; corner ``i`` sits at ``((i % cols)·s, (i // cols)·s, 0)``;
  the printed pattern has ``cols + 1`` by ``rows + 1`` squares and spans
  ``[-s, cols·s] × [-s, rows·s]``.
* ChArUco: OpenCV's CharucoBoard frame, origin at the outer top-left corner of the pattern;
  inner corner id ``i`` (``(cols − 1) × (rows − 1)`` of them) sits at
  ``((i % (cols − 1) + 1)·s, (i // (cols − 1) + 1)·s, 0)``; the pattern spans
  ``[0, cols·s] × [0, rows·s]``.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from ..errors import CameraError, FileFormatError
from ..io import atomic_write, read_yaml_mapping

BOARD_TYPES = ("chessboard", "charuco")
DETECTORS = ("classic", "sb")
#: length units a board YAML may declare, in metres
LENGTH_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6}
_KEYS = {"chessboard": {"type", "inner_corners", "square_size", "units", "detector", "subpix_window"},
         "charuco": {"type", "squares", "square_size", "marker_size", "units", "dictionary", "legacy_pattern",
                     "subpix_window"}}


@dataclass(frozen=True)
class Board:
    """A planar calibration board (see the module docstring for the frame).

    kind: 'chessboard' or 'charuco'. cols, rows: inner corners (chessboard) or squares
    (charuco) across and down. square_size, marker_size: metres. dictionary: ArUco dictionary
    name (charuco). detector: chessboard corner detector. subpix_window: cornerSubPix half
    window in pixels, or 'auto' (see :mod:`pipelines.camera.detect`).
    """

    kind: str
    cols: int
    rows: int
    square_size: float
    marker_size: float = 0.0
    dictionary: str = ""
    legacy_pattern: bool = False
    detector: str = "classic"
    subpix_window: object = "auto"

    def __post_init__(self):
        problems = []
        if self.kind not in BOARD_TYPES:
            problems.append(f"type must be one of {BOARD_TYPES}, got {self.kind!r}")
        least = 2 if self.kind == "chessboard" else 3
        if not (int(self.cols) >= least and int(self.rows) >= least):
            what = "inner corners" if self.kind == "chessboard" else "squares"
            problems.append(f"{what} must be at least {least}×{least}, got {self.cols}×{self.rows}")
        if not (np.isfinite(self.square_size) and self.square_size > 0):
            problems.append(f"square_size must be positive, got {self.square_size}")
        if self.kind == "charuco":
            if not (0 < self.marker_size < self.square_size):
                problems.append(f"marker_size must be in (0, square_size = {self.square_size:g}), got {self.marker_size:g}")
            if not self.dictionary.startswith("DICT_"):
                problems.append(f"dictionary must be a cv2.aruco name such as DICT_5X5_100, got {self.dictionary!r}")
        if self.detector not in DETECTORS:
            problems.append(f"detector must be one of {DETECTORS}, got {self.detector!r}")
        if self.subpix_window != "auto" and not (isinstance(self.subpix_window, int) and self.subpix_window >= 1):
            problems.append(f"subpix_window must be 'auto' or an integer ≥ 1 (pixels), got {self.subpix_window!r}")
        if problems:
            raise CameraError("board: " + "; ".join(problems))

    @property
    def max_subpix_window(self):
        """Largest cornerSubPix half window (px): the fixed window, or 11 for 'auto'."""
        return 11 if self.subpix_window == "auto" else int(self.subpix_window)

    @property
    def corner_grid(self):
        """(across, down): the inner-corner grid."""
        if self.kind == "chessboard":
            return (int(self.cols), int(self.rows))
        return (int(self.cols) - 1, int(self.rows) - 1)

    @property
    def n_corners(self):
        """Number of inner corners (the points a full view gives)."""
        a, b = self.corner_grid
        return a * b

    @property
    def fixed_point_index(self):
        """Index of the top-right inner corner, the point cv2.calibrateCameraRO is told to fix
        (with the first and the last corner) in target-geometry optimisation (Strobl and
        Hirzinger, ICCV Workshops 2011)."""
        return self.corner_grid[0] - 1

    def object_points(self):
        """Inner corners in the board frame, (n_corners, 3) metres, in corner-id order."""
        a, b = self.corner_grid
        i = np.arange(a * b)
        offset = 0.0 if self.kind == "chessboard" else 1.0
        pts = np.zeros((a * b, 3))
        pts[:, 0] = (i % a + offset) * self.square_size
        pts[:, 1] = (i // a + offset) * self.square_size
        return pts

    def pattern_extent(self):
        """(x0, y0, x1, y1): the printed pattern's outer rectangle in the board frame, metres."""
        s = self.square_size
        if self.kind == "chessboard":
            return (-s, -s, self.cols * s, self.rows * s)
        return (0.0, 0.0, self.cols * s, self.rows * s)

    def cv2_charuco_board(self):
        """The equivalent ``cv2.aruco.CharucoBoard`` (ChArUco boards only)."""
        import cv2
        if self.kind != "charuco":
            raise CameraError(f"board: a {self.kind} has no ChArUco board")
        dict_id = getattr(cv2.aruco, self.dictionary, None)
        if dict_id is None:
            raise CameraError(f"board: unknown ArUco dictionary {self.dictionary!r} "
                              f"(expected a cv2.aruco name such as DICT_5X5_100)")
        dictionary = cv2.aruco.getPredefinedDictionary(dict_id)
        n_markers = (self.cols * self.rows) // 2
        if n_markers > dictionary.bytesList.shape[0]:
            raise CameraError(f"board: {self.cols}×{self.rows} squares need {n_markers} markers, "
                              f"{self.dictionary} has {dictionary.bytesList.shape[0]}")
        board = cv2.aruco.CharucoBoard((int(self.cols), int(self.rows)), float(self.square_size),
                                       float(self.marker_size), dictionary)
        board.setLegacyPattern(bool(self.legacy_pattern))
        return board

    def to_dict(self, units="m"):
        """The board as a board-YAML mapping, lengths in ``units``."""
        scale = LENGTH_UNITS[units]
        doc = {"type": self.kind}
        if self.kind == "chessboard":
            doc.update(inner_corners=[int(self.cols), int(self.rows)], square_size=self.square_size / scale,
                       units=units, detector=self.detector, subpix_window=self.subpix_window)
        else:
            doc.update(squares=[int(self.cols), int(self.rows)], square_size=self.square_size / scale,
                       marker_size=self.marker_size / scale, units=units, dictionary=self.dictionary,
                       legacy_pattern=bool(self.legacy_pattern), subpix_window=self.subpix_window)
        return doc


def read_board_yaml(path):
    """Read a board YAML (keys in the module docstring) into a :class:`Board`, lengths in
    metres. Raises FileFormatError for a missing, unknown or ill-typed key and for an
    impossible board (e.g. markers larger than squares)."""
    doc = read_yaml_mapping(path, f"type: one of {BOARD_TYPES}")
    if doc.get("type") not in BOARD_TYPES:
        raise FileFormatError(path, None, f"type: expected one of {BOARD_TYPES}, got {doc.get('type')!r}")
    kind = doc["type"]
    unknown = set(doc) - _KEYS[kind]
    if unknown:
        raise FileFormatError(path, None, f"unknown key(s) for a {kind}: {', '.join(sorted(unknown))} "
                              f"(expected {', '.join(sorted(_KEYS[kind]))})")
    grid_key = "inner_corners" if kind == "chessboard" else "squares"
    required = {grid_key, "square_size", "units"} | ({"marker_size", "dictionary"} if kind == "charuco" else set())
    missing = required - set(doc)
    if missing:
        raise FileFormatError(path, None, f"missing key(s) {', '.join(sorted(missing))} for a {kind}")
    units = doc["units"]
    if units not in LENGTH_UNITS:
        raise FileFormatError(path, None, f"units: expected one of {list(LENGTH_UNITS)}, got {units!r}")
    grid = doc[grid_key]
    if not (isinstance(grid, list) and len(grid) == 2 and all(isinstance(v, int) for v in grid)):
        raise FileFormatError(path, None, f"{grid_key}: expected [cols, rows] integers, got {grid!r}")
    try:
        scale = LENGTH_UNITS[units]
        return Board(kind=kind, cols=grid[0], rows=grid[1], square_size=float(doc["square_size"]) * scale,
                     marker_size=float(doc.get("marker_size", 0.0)) * scale, dictionary=str(doc.get("dictionary", "")),
                     legacy_pattern=bool(doc.get("legacy_pattern", False)),
                     detector=str(doc.get("detector", "classic")), subpix_window=doc.get("subpix_window", "auto"))
    except (TypeError, ValueError) as e:
        raise FileFormatError(path, None, f"expected numbers for square_size/marker_size ({e})") from None
    except CameraError as e:
        raise FileFormatError(path, None, str(e)) from None


def write_board_yaml(path, board, units="mm"):
    """Write a :class:`Board` as a board YAML with lengths in ``units``."""
    if units not in LENGTH_UNITS:
        raise CameraError(f"board units must be one of {list(LENGTH_UNITS)}, got {units!r}")
    return atomic_write(path, yaml.safe_dump(board.to_dict(units), sort_keys=False, default_flow_style=None))

