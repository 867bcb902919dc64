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
from ..io import atomic_write
from ..io.spec import AnyOf, Bool, Choice, Integer, Key, ListOf, Mapping, Number, SpecError, String, load_yaml, spec_error

BOARD_TYPES = ("chessboard", "charuco")
DETECTORS = ("classic", "sb")
#: length units a board YAML may declare, in metres
LENGTH_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6}
_SUBPIX = Key(AnyOf(Choice("auto"), Integer(minimum=1), pick=lambda v: 1 if isinstance(v, int) else 0), default="auto")
_LENGTH = Number(minimum=0.0)
#: the declarative spec of a board YAML, per board type (module docstring)
BOARD_SPECS = {
    "chessboard": Mapping({"type": Key(Choice(*BOARD_TYPES), required=True),
                           "inner_corners": Key(ListOf(Integer(minimum=2), 2, 2, what="[cols, rows] integers"),
                                                required=True),
                           "square_size": Key(_LENGTH, required=True), "units": Key(Choice(*LENGTH_UNITS), required=True),
                           "detector": Key(Choice(*DETECTORS), default="classic"), "subpix_window": _SUBPIX},
                          what="a mapping with type: chessboard or charuco (a board)"),
    "charuco": Mapping({"type": Key(Choice(*BOARD_TYPES), required=True),
                        "squares": Key(ListOf(Integer(minimum=3), 2, 2, what="[cols, rows] integers"), required=True),
                        "square_size": Key(_LENGTH, required=True), "marker_size": Key(_LENGTH, required=True),
                        "units": Key(Choice(*LENGTH_UNITS), required=True),
                        "dictionary": Key(String(what="a cv2.aruco dictionary name such as DICT_5X5_100",
                                                 nonempty=True), required=True),
                        "legacy_pattern": Key(Bool(), default=False), "subpix_window": _SUBPIX},
                       what="a mapping with type: chessboard or charuco (a board)"),
}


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
    """Read a board YAML (keys in the module docstring, checked against :data:`BOARD_SPECS`)
    into a :class:`Board`, lengths in metres. Raises FileFormatError (file, line, key) for a
    missing, unknown or ill-typed key and for an impossible board (e.g. markers larger than
    squares)."""
    doc, lines = load_yaml(path, f"a board (type: one of {BOARD_TYPES})", with_lines=True)
    if not isinstance(doc, dict):
        raise FileFormatError(path, None, f"expected a mapping with type: one of {BOARD_TYPES}")
    try:
        kind = Choice(*BOARD_TYPES).check(doc.get("type"), "type")
        doc = BOARD_SPECS[kind].check(doc)
    except SpecError as e:
        raise spec_error(path, e, lines) from None
    grid = doc["inner_corners" if kind == "chessboard" else "squares"]
    scale = LENGTH_UNITS[doc["units"]]
    try:
        return Board(kind=kind, cols=grid[0], rows=grid[1], square_size=doc["square_size"] * scale,
                     marker_size=doc.get("marker_size", 0.0) * scale, dictionary=doc.get("dictionary", ""),
                     legacy_pattern=doc.get("legacy_pattern", False), detector=doc.get("detector", "classic"),
                     subpix_window=doc["subpix_window"])
    except CameraError as e:
        raise FileFormatError(path, None, str(e)) from None


def write_board_yaml(path, board, units="mm"):
    """Write a :class:`Board` as a board YAML with lengths in ``units``."""
    if units not in LENGTH_UNITS:
        raise CameraError(f"board units must be one of {list(LENGTH_UNITS)}, got {units!r}")
    return atomic_write(path, yaml.safe_dump(board.to_dict(units), sort_keys=False, default_flow_style=None))

