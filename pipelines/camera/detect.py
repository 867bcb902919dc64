"""Board detection in calibration images.

* Chessboard, ``detector: classic`` (default): ``cv2.findChessboardCorners`` (adaptive
  threshold + normalisation, OpenCV's default flags) then ``cv2.cornerSubPix`` with criteria
  (EPS + COUNT, 30, 0.001) — what OpenCV's calibration samples do. The half window ``w``: with
  ``subpix_window: auto`` (default) each corner gets ``w = ⌊0.3 d⌋`` clamped to [2, 11], ``d``
  its distance (px) to the nearest grid neighbour in the image; an integer fixes ``w`` for
  every corner (OpenCV's samples use 11). A window that reaches towards the neighbouring
  corners pulls the corner off (measured on OpenCV's 640×480 stereo sample: left RMS 0.409 px
  with w = 11, 0.183 px with the best fixed w = 7, 0.177 px with auto), and on steep synthetic
  views a fixed 11 misplaces corners by several pixels where squares shrink to a few pixels.
* Chessboard, ``detector: sb``: ``cv2.findChessboardCornersSB`` with CALIB_CB_ACCURACY and
  NORMALIZE_IMAGE (Duda and Frese, "Accurate detection and localization of checkerboard
  corners for calibration", BMVC 2018): localises corners without a window to tune and copes
  with blur and noise; it needs the full board to be seen, like the classic detector. It may
  report the corners in the reverse order of the classic detector (the board frame turned by
  180°). Measured on rendered 640×480 views (10–16 views, held-out reprojection RMS): sharp
  views (blur σ 0.8 px, noise 2 grey levels) classic 0.027 px, SB 0.083 px; blurred ones
  (σ 3 px, noise 8) classic 0.22 px, SB 0.076 px. It is also slower (about 0.15 s per
  640×480 view, 0.5 s per 1280×1024 view, against a few ms). ``CalibrationOptions.detector``
  overrides the board's choice, and ``auto`` runs both and keeps the one with the lower
  held-out error (:func:`pipelines.camera.calibrate.select_detector`).
* ChArUco: ``cv2.aruco.CharucoDetector(board).detectBoard(image)``, ``board.matchImagePoints``
  for the object points, and a second ``cornerSubPix`` pass in a window clear of the markers
  (:func:`detect_charuco`); partial views are kept when they show at least
  :data:`MIN_CHARUCO_CORNERS` corners on at least three rows and three columns.

:func:`detect_views` runs detection in a thread pool (``workers``, 2 by default): OpenCV
releases the GIL inside its calls, so threads use both cores without copying images between
processes. A view that cannot be read, has another size than the first readable view, or does
not show the board gives a :class:`CameraWarning` (and its reason in ``Detection.warning``),
never an exception.
"""

import warnings
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CameraError, FileFormatError
from ..io import atomic_write

#: fewest ChArUco corners a view must show to be used
MIN_CHARUCO_CORNERS = 6
#: cornerSubPix termination criteria (type EPS + COUNT, max iterations, epsilon px)
SUBPIX_CRITERIA = (3, 30, 0.001)


class CameraWarning(UserWarning):
    """A calibration view that is left out (unreadable, other size, board not found) or a
    stereo pair that did not match."""


@dataclass
class Detection:
    """The board in one view.

    name: the view's name. image_size: (width, height) px or None when unreadable.
    corners (n, 2) px, ids (n,) corner ids (see :class:`Board`), object_points (n, 3) metres
    in the board frame; all None when the board was not found. warning: why the view is not
    used, or None. stamp: header time (bag input) or None.
    """

    name: str
    image_size: tuple = None
    corners: np.ndarray = None
    ids: np.ndarray = None
    object_points: np.ndarray = None
    warning: str = None
    stamp: float = None

    @property
    def found(self):
        return self.corners is not None and self.warning is None

    @property
    def n_corners(self):
        return 0 if self.corners is None else len(self.corners)


@dataclass
class DetectionSet:
    """Detections of a sequence of views, in input order, for one camera.

    image_size: (width, height) of the views (the first readable one sets it).
    warnings: "name: reason" for every view left out.
    """

    board: object
    detections: list
    image_size: tuple
    overlay_dir: Path = None
    warnings: list = field(default_factory=list)

    @property
    def found(self):
        """The detections that found the board."""
        return [d for d in self.detections if d.found]

    def __len__(self):
        return len(self.detections)


def subpix_windows(corners, grid, max_window=11, factor=0.3):
    """Per-corner cornerSubPix half windows (n,) px for a full chessboard detection.

    corners (n, 2) px in grid order (``grid`` = (across, down)); each window is
    ``⌊factor · d⌋`` clamped to [2, ``max_window``], d the distance to the nearest grid
    neighbour (see the module docstring for the measurements behind ``factor`` = 0.3).
    """
    a, b = grid
    p = np.asarray(corners, dtype=np.float64).reshape(b, a, 2)
    d = np.full((b, a), np.inf)
    dx = np.linalg.norm(np.diff(p, axis=1), axis=2)
    dy = np.linalg.norm(np.diff(p, axis=0), axis=2)
    d[:, :-1] = np.minimum(d[:, :-1], dx)
    d[:, 1:] = np.minimum(d[:, 1:], dx)
    d[:-1] = np.minimum(d[:-1], dy)
    d[1:] = np.minimum(d[1:], dy)
    return np.clip(np.floor(factor * d.ravel()), 2, max_window).astype(int)


def refine_corners(gray, corners, windows):
    """``cv2.cornerSubPix`` of corners (n, 2) px with a half window per corner (n,) px (one
    call per distinct window). Returns refined corners (n, 2) float64."""
    import cv2
    pts = np.asarray(corners, dtype=np.float32).reshape(-1, 2)
    out = pts.copy()
    windows = np.broadcast_to(np.asarray(windows, dtype=int), (len(pts),))
    for w in np.unique(windows):
        m = windows == w
        out[m] = cv2.cornerSubPix(gray, pts[m].reshape(-1, 1, 2).copy(), (int(w), int(w)), (-1, -1),
                                  SUBPIX_CRITERIA).reshape(-1, 2)
    return out.astype(np.float64)


def detect_chessboard(gray, board):
    """Chessboard inner corners in an 8-bit gray image (H, W).

    Returns corners (n_corners, 2) px float64 in OpenCV's order, or None when the full board is
    not found. Detector and window from ``board`` (see the module docstring).
    """
    import cv2
    size = board.corner_grid
    if board.detector == "sb":
        found, corners = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE)
        return corners.reshape(-1, 2).astype(np.float64) if found else None
    found, corners = cv2.findChessboardCorners(gray, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    corners = corners.reshape(-1, 2)
    windows = (subpix_windows(corners, size, board.max_subpix_window) if board.subpix_window == "auto"
               else int(board.subpix_window))
    return refine_corners(gray, corners, windows)


def detect_charuco(gray, board):
    """ChArUco corners in an 8-bit gray image (H, W), partial views allowed.

    ``CharucoDetector.detectBoard`` finds the markers and interpolates the corners; each corner
    is then refined again with ``cornerSubPix`` in a window that stays clear of the markers: its
    half window is the corner's smallest marker gap ``(square − marker)/2`` in the image
    (through the view's homography), less one pixel, clamped to [2, ``subpix_window``]. (OpenCV's
    own refinement stops at 0.1 px and its windows can reach a marker edge: on blurred synthetic
    views this second pass halves the corner error.) Returns (corners (n, 2) px, ids (n,),
    object points (n, 3) m from ``board.matchImagePoints``), or None when fewer than
    :data:`MIN_CHARUCO_CORNERS` corners are found or they lie on fewer than three corner rows or
    three corner columns (nearly collinear corners give a degenerate homography, which spoils
    the closed-form initialisation of the whole calibration).
    """
    import cv2
    cv_board = board.cv2_charuco_board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(cv_board).detectBoard(gray)
    if corners is None or ids is None or len(ids) < MIN_CHARUCO_CORNERS:
        return None
    grid = board.corner_grid[0]
    if len(np.unique(ids % grid)) < 3 or len(np.unique(ids // grid)) < 3:
        return None
    obj, img = cv_board.matchImagePoints(corners, ids)
    obj, img = obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)
    H, _ = cv2.findHomography(obj[:, :2], img)
    if H is not None:
        gap = 0.5 * (board.square_size - board.marker_size)
        probes = obj[:, None, :2] + gap * np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])
        pp = cv2.perspectiveTransform(probes.reshape(-1, 1, 2), H).reshape(len(obj), 4, 2)
        gap_px = np.linalg.norm(pp - img[:, None, :], axis=2).min(axis=1)
        img = refine_corners(gray, img, np.clip(np.ceil(gap_px) - 1, 2, board.max_subpix_window).astype(int))
    return img.astype(np.float64), ids.ravel().astype(int), obj


def _overlay(gray, det, board):
    """BGR image of the view with the detected corners drawn."""
    import cv2
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    pts = det.corners.astype(np.float32).reshape(-1, 1, 2)
    if board.kind == "chessboard":
        cv2.drawChessboardCorners(img, board.corner_grid, pts, True)
    else:
        cv2.aruco.drawDetectedCornersCharuco(img, pts, det.ids.reshape(-1, 1).astype(np.int32), (0, 255, 0))
    cv2.putText(img, f"{det.name}: {det.n_corners}/{board.n_corners}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                (0, 0, 255), 1, cv2.LINE_AA)
    return img


def overlay_filename(name):
    """File name of a view's overlay image: its name with unsafe characters replaced, ``.jpg``."""
    safe = "".join(c if c.isalnum() or c in "-_.@" else "_" for c in Path(name).stem if c)
    return f"{safe or 'view'}.jpg"


def _detect_one(view, board, overlay_dir):
    """Detect the board in one view; never raises for a per-view problem."""
    import cv2
    try:
        gray = view.load_gray()
    except (CameraError, FileFormatError) as e:
        return Detection(view.name, warning=f"unreadable ({e})", stamp=view.stamp)
    size = (gray.shape[1], gray.shape[0])
    try:
        if board.kind == "chessboard":
            corners = detect_chessboard(gray, board)
            found = None if corners is None else (corners, np.arange(board.n_corners), board.object_points())
        else:
            found = detect_charuco(gray, board)
    except cv2.error as e:
        return Detection(view.name, size, warning=f"detection failed ({str(e).strip().splitlines()[-1]})", stamp=view.stamp)
    if found is None:
        why = ("board not found" if board.kind == "chessboard" else
               f"board not found (fewer than {MIN_CHARUCO_CORNERS} ChArUco corners on 3 rows and 3 columns)")
        return Detection(view.name, size, warning=why, stamp=view.stamp)
    det = Detection(view.name, size, corners=found[0], ids=found[1], object_points=found[2], stamp=view.stamp)
    if overlay_dir is not None:
        ok, buf = cv2.imencode(".jpg", _overlay(gray, det, board), [cv2.IMWRITE_JPEG_QUALITY, 90])
        if ok:
            atomic_write(Path(overlay_dir) / overlay_filename(view.name), buf.tobytes())
    return det


def detect_views(views, board, workers=2, overlay_dir=None, progress=True, desc="detect"):
    """Detect ``board`` in every view, ``workers`` threads at a time, with a tqdm progress bar.

    views: sequence of :class:`pipelines.camera.sources.View`. overlay_dir: folder for one JPEG
    per found view with the corners drawn (None: no overlays). Returns a :class:`DetectionSet`
    in input order; each left-out view is warned about (:class:`CameraWarning`). Raises
    CameraError when no view can be read at all.
    """
    from tqdm import tqdm
    views = list(views)
    if not views:
        raise CameraError("no images to detect the board in")
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise CameraError(f"view names must be unique; repeated: {', '.join(dup[:5])}")
    if int(workers) < 1:
        raise CameraError(f"workers must be ≥ 1, got {workers}")
    results = [None] * len(views)
    with ThreadPoolExecutor(max_workers=int(workers)) as pool, \
            tqdm(total=len(views), desc=desc, unit="img", disable=not progress, leave=False) as bar:
        futures = {pool.submit(_detect_one, v, board, overlay_dir): i for i, v in enumerate(views)}
        for fut in as_completed(futures):
            results[futures[fut]] = fut.result()
            bar.update(1)
    sizes = [d.image_size for d in results if d.image_size is not None]
    if not sizes:
        raise CameraError(f"none of the {len(views)} images could be read (first: {results[0].warning})")
    size = sizes[0]
    for d in results:
        if d.image_size is not None and d.image_size != size and d.warning is None:
            d.warning = f"image size {d.image_size[0]}×{d.image_size[1]} differs from {size[0]}×{size[1]}"
            d.corners = d.ids = d.object_points = None
            if overlay_dir is not None:
                (Path(overlay_dir) / overlay_filename(d.name)).unlink(missing_ok=True)
    messages = [f"{d.name}: {d.warning}" for d in results if d.warning]
    for m in messages:
        warnings.warn(m, CameraWarning, stacklevel=2)
    return DetectionSet(board=board, detections=results, image_size=size,
                        overlay_dir=Path(overlay_dir) if overlay_dir is not None else None, warnings=messages)
