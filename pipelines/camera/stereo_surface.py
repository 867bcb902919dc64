"""A surface from a calibrated stereo pair: rectification, semi-global matching, a left–right
consistency check, and 3-D points with a confidence in the left camera's own frame.

Method, step by step (one pair; a static sequence below):

1. **Rectification** (:class:`Rectification`): the stereo calibration's R1, R2, P1, P2, Q
   (``cv2.stereoRectify``, as ``ambfpp calibrate stereo`` writes them) and each camera's K and
   distortion give the two remap tables (``cv2.initUndistortRectifyMap``); images are remapped
   with bicubic interpolation, so epipolar lines become image rows. By default the rectified
   canvas is widened and each camera's principal point moved so that all of both images is kept
   (:func:`rectification_from_calibration`, ``canvas="full"``); Q follows.
2. **Disparity range**: from a depth range (``min_depth_m``, ``max_depth_m``) through Q,
   ``d(Z) = (Q₂₃ / Z − Q₃₃) / Q₃₂`` with a 5 % margin (the rectified frame is rotated from the
   left camera's by R1, so its z differs a little off axis); without one, from a coarse pass
   (the same matcher on the images reduced 4×, the 0.5–99.5 % range of its valid disparities,
   a margin of 8 px or 5 %). ``numDisparities`` is rounded up to a multiple of 16.
3. **Matching**: OpenCV's semi-global block matching (``cv2.StereoSGBM``, Hirschmüller,
   "Stereo processing by semiglobal matching and mutual information", IEEE TPAMI 30(2), 2008;
   OpenCV's variant matches blocks with the Birchfield–Tomasi cost and interpolates the cost
   minimum to 1/16 px), ``MODE_SGBM_3WAY`` by default (``"hh"``: the full 8-path version),
   smoothness penalties P1 = 8·cn·b², P2 = 32·cn·b² (OpenCV's recommendation; cn = 1, gray),
   ``uniquenessRatio`` 10. Both images are padded on the left by the largest disparity so
   that OpenCV's matcher does not drop the first ``minDisparity + numDisparities`` columns. A
   pixel whose block reaches outside the original image (the black margin of the rectified one),
   whose match falls outside the right image, or whose block is flat (grey-level σ below
   ``min_texture``, 1) gets no disparity: SGBM fills such areas from their borders.
4. **Left–right check**: the right view's disparity is SGBM on the horizontally flipped,
   swapped pair, flipped back; a left pixel is kept when ``|d_L(x) − d_R(x − d_L(x))| ≤
   lr_max_diff_px`` (1 px). It removes mismatches: on a synthetic scene with a 25 mm step
   (tests/test_stereo_surface.py) the points it removes have a median depth error of 8 mm, the
   ones it keeps 0.15 mm. Pixels hidden from the right camera mostly get no disparity from
   SGBM's uniqueness test already (1 % of them end in the cloud); what neither catches is the
   "fattening" of a foreground edge by a few pixels onto the background beside it.
5. **Speckle filter**: ``cv2.filterSpeckles`` removes connected regions of fewer than
   ``speckle_window_px`` pixels whose disparities differ by at most ``speckle_range_px`` from a
   neighbour (isolated blobs of wrong matches).
6. **Sub-pixel refinement** (``refine``, on by default): SGBM's parabola through three
   integer costs is biased towards whole pixels ("pixel locking", up to ±0.18 px here, which is
   ±0.25 mm of depth at 0.25 m); the disparities are refined by Lucas–Kanade on the rectified
   rows (Lucas and Kanade, "An iterative image registration technique with an application to
   stereo vision", IJCAI 1981): both images are first normalised locally (minus a Gaussian
   mean, divided by the local standard deviation, σ = 4 px, so gain and vignetting differences
   between the cameras drop out); then, ``refine_iterations`` times, the right image and its
   x-gradient g are sampled (bicubic) at x − d, and every pixel takes the Gauss–Newton solution
   of its ``refine_window_px`` square window with one disparity for the window, to first order
   ``d ← (Σ g² d − Σ g (I_L − I_R(x − d))) / Σ g²`` (steps clipped to ±0.5 px). A pixel whose
   refined disparity moves more than 1 px from SGBM's is dropped (it did not converge), and so is
   one whose refined window matches poorly: zero-mean normalised cross-correlation below
   ``min_zncc`` (0.5; image noise matched against noise scores about 0.2, the sample phantom
   0.96 in the median and above 0.78 for 99 % of its pixels). This removes the depths SGBM
   invents on flat, noisy areas. On the sample view the refinement lowers the median depth
   error from 0.16 to 0.067 mm (bench/stereo_surface.py).
7. **Points**: every pixel (u, v) of the ORIGINAL (distorted) left image, inside the ROI,
   is mapped to the rectified image (``cv2.undistortPoints`` with R1, P1, iterated to 1e-10);
   the disparity there is the bilinear interpolation of its four neighbours, used only when all
   four are valid and within ``speckle_range_px`` of each other (no interpolation across a
   depth edge); ``[x y d 1] Q`` gives the point in the rectified left frame
   (``cv2.reprojectImageTo3D``'s formula), and ``R1ᵀ`` turns it into the left camera's own
   OpenCV frame. Each point therefore lies on the ray of its pixel: ``cv2.projectPoints`` with
   the left camera's K and distortion gives back (u, v).

Confidence of a point (in [0, 1], the product of the factors, each 1 when perfect):

* left–right agreement ``1 − |d_L − d_R| / lr_max_diff_px``;
* precision: ``1 / (1 + (σ_d / precision_px)²)`` with σ_d the refinement's standard deviation
  of the disparity (the Gauss–Newton ``sqrt(mean r² / Σ g²)`` of the window, px) and
  ``precision_px`` 0.05 px (about 0.07 mm of depth at 0.25 m on the sample microscope), so 0.5
  means "σ_d = 0.05 px". On the sample view σ_d's median (0.044 px) matches the median
  disparity error (0.048 px), and the quarter of the points with the largest σ_d has about
  twice the error of the quarter with the smallest. Without refinement the factor is the
  texture ``σ² / (σ² + σ₀²)``, σ the grey-level standard deviation in the matching block and
  σ₀ = ``texture_sigma0`` (4 grey levels): a flat patch matches by the smoothness term alone;
* over a static sequence of F frames: the fraction of frames where the pixel was valid, and
  ``1 / (1 + (s / spread_px)²)`` with s the disparities' spread (1.4826 · median absolute
  deviation) and ``spread_px`` 0.25 px.

A static sequence (``combine``): ``"median"`` (default) matches every pair and takes, per
pixel, the median of the frames' valid disparities (valid when at least half the frames are);
``"mean_image"`` averages the rectified images first (noise σ/√F) and matches once. On the
sample stereo view (4 frames, 0.2–0.3 m, ``bench/stereo_surface.py``) the two are within
0.002 mm of each other (the median of the matched frames lower by 0.001–0.002 mm in the
median error); the mean image matches once and so takes about a third of the time.

Inputs are numpy arrays (images uint8 gray or BGR; lengths in metres); OpenCV is imported
inside the functions that need it. Errors caused by the input raise
:class:`pipelines.errors.CameraError`.
"""

import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..errors import CameraError
from ..io import CameraModel

#: matcher modes: option name → OpenCV constant name
MODES = {"3way": "StereoSGBM_MODE_SGBM_3WAY", "hh": "StereoSGBM_MODE_HH", "sgbm": "StereoSGBM_MODE_SGBM"}
#: ways of combining a static sequence
COMBINE = ("median", "mean_image")
#: factor of the coarse pass (images reduced this many times per side)
COARSE_SCALE = 4
#: margin of a disparity range from depths (relative) and of the coarse pass (px, relative)
DEPTH_RANGE_MARGIN = 0.05
COARSE_MARGIN_PX = 8
#: fewest valid pixels (fraction of the ROI) a result must have before it is returned
MIN_VALID_FRACTION = 1e-3
#: σ (px) of the local contrast normalisation before the sub-pixel refinement
NORMALISE_SIGMA_PX = 4.0
#: standard deviation of a median over that of a mean of normal samples (sqrt(pi / 2))
MEDIAN_EFFICIENCY = 1.2533
#: OpenCV's disparity scale (16ths of a pixel)
DISP_SCALE = 16


@dataclass
class StereoSurfaceOptions:
    """Settings of :func:`reconstruct_surface` (meaning in the module docstring).

    min_depth_m, max_depth_m: the depth range (m) the disparity search covers; both or neither
    (None: a coarse pass finds it). block_size: SGBM block side (odd, 3…21 px). mode: ``3way``,
    ``hh`` or ``sgbm``. uniqueness_ratio: SGBM's margin (%) by which the best cost must beat the
    second best. min_texture: smallest grey-level standard deviation of a matching block (flat
    patches get no depth). lr_max_diff_px: left–right tolerance (px); None turns the check off.
    speckle_window_px, speckle_range_px: ``cv2.filterSpeckles`` size (px, 0 = off) and
    disparity step (px). roi: (x0, y0, x1, y1) pixels of the original left image, x0 ≤ u < x1,
    y0 ≤ v < y1 (None: the whole image). combine: ``median`` or ``mean_image``. refine,
    refine_window_px (odd, 3…31), refine_iterations (1…50): the Lucas–Kanade sub-pixel step;
    min_zncc: with refinement, the smallest zero-mean normalised cross-correlation of the refined
    window (in −1…1) a pixel keeps.
    precision_px, texture_sigma0, spread_px: scales of the confidence factors.
    """

    min_depth_m: float = None
    max_depth_m: float = None
    block_size: int = 5
    mode: str = "3way"
    uniqueness_ratio: int = 10
    min_texture: float = 1.0
    lr_max_diff_px: float = 1.0
    speckle_window_px: int = 100
    speckle_range_px: float = 1.0
    roi: tuple = None
    combine: str = "median"
    refine: bool = True
    refine_window_px: int = 11
    refine_iterations: int = 5
    min_zncc: float = 0.5
    precision_px: float = 0.05
    texture_sigma0: float = 4.0
    spread_px: float = 0.25

    def __post_init__(self):
        problems = []
        if (self.min_depth_m is None) != (self.max_depth_m is None):
            problems.append("give both min_depth_m and max_depth_m, or neither")
        elif self.min_depth_m is not None and not (0 < self.min_depth_m < self.max_depth_m < 1e4):
            problems.append(f"depth range must satisfy 0 < min < max, got {self.min_depth_m}…{self.max_depth_m} m")
        if not (isinstance(self.block_size, (int, np.integer)) and 3 <= self.block_size <= 21 and self.block_size % 2):
            problems.append(f"block_size must be an odd integer in 3…21, got {self.block_size!r}")
        if self.mode not in MODES:
            problems.append(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not self.min_texture >= 0:
            problems.append(f"min_texture must be ≥ 0 grey levels, got {self.min_texture}")
        if not 0 <= self.uniqueness_ratio <= 100:
            problems.append(f"uniqueness_ratio must be in 0…100 %, got {self.uniqueness_ratio}")
        if self.lr_max_diff_px is not None and not self.lr_max_diff_px > 0:
            problems.append(f"lr_max_diff_px must be > 0 px (or None), got {self.lr_max_diff_px}")
        if self.speckle_window_px < 0 or not self.speckle_range_px > 0:
            problems.append("speckle_window_px must be ≥ 0 and speckle_range_px > 0")
        if self.combine not in COMBINE:
            problems.append(f"combine must be one of {', '.join(COMBINE)}, got {self.combine!r}")
        if not (isinstance(self.refine_window_px, (int, np.integer)) and 3 <= self.refine_window_px <= 31
                and self.refine_window_px % 2):
            problems.append(f"refine_window_px must be an odd integer in 3…31, got {self.refine_window_px!r}")
        if not (isinstance(self.refine_iterations, (int, np.integer)) and 1 <= self.refine_iterations <= 50):
            problems.append(f"refine_iterations must be an integer in 1…50, got {self.refine_iterations!r}")
        if not -1 <= self.min_zncc <= 1:
            problems.append(f"min_zncc must be in -1…1, got {self.min_zncc}")
        if not (self.precision_px > 0 and self.texture_sigma0 > 0 and self.spread_px > 0):
            problems.append("precision_px, texture_sigma0 and spread_px must be > 0")
        if problems:
            raise CameraError("stereo surface options: " + "; ".join(problems))


# --------------------------------------------------------------------------- rectification
@dataclass
class Rectification:
    """The rectification of a calibrated stereo pair (see :func:`rectification_from_calibration`).

    left, right: the cameras (K, distortion, size of the original images); R1, R2 (3, 3): rotations
    from each camera's frame into its rectified frame; P1, P2 (3, 4): rectified projection
    matrices; Q (4, 4): disparity-to-depth matrix; size: (width, height) of the rectified
    images (the calibration's image size). The remap tables are made on first use.
    """

    left: CameraModel
    right: CameraModel
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    size: tuple
    _maps: dict = field(default_factory=dict, repr=False)
    _left_grid: np.ndarray = field(default=None, repr=False)

    def maps(self, side: str):
        """(map_x, map_y) float32 remap tables of ``side`` (``left`` or ``right``)."""
        import cv2
        if side not in self._maps:
            cam, R, P = (self.left, self.R1, self.P1) if side == "left" else (self.right, self.R2, self.P2)
            self._maps[side] = cv2.initUndistortRectifyMap(cam.K, cam.dist, R, P[:, :3], tuple(self.size), cv2.CV_32FC1)
        return self._maps[side]

    def valid_mask(self, side: str) -> np.ndarray:
        """(H, W) bool: the rectified pixels of ``side`` that come from inside its original image."""
        import cv2
        key = f"mask_{side}"
        if key not in self._maps:
            W, H = (self.left if side == "left" else self.right).image_size
            self._maps[key] = self.rectify(np.full((H, W), 255, np.uint8), side, interpolation=cv2.INTER_LINEAR) == 255
        return self._maps[key]

    def rectify(self, image: np.ndarray, side: str, interpolation: int = None) -> np.ndarray:
        """The image of ``side`` remapped into the rectified frame (bicubic unless ``interpolation``
        says otherwise, black outside)."""
        import cv2
        mx, my = self.maps(side)
        return cv2.remap(image, mx, my, cv2.INTER_CUBIC if interpolation is None else interpolation,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def left_pixels_rectified(self) -> np.ndarray:
        """(H, W, 2) float64: where each pixel (u, v) of the original left image lies in the rectified
        left image (``cv2.undistortPoints`` with R1, P1, iterated to convergence)."""
        if self._left_grid is None:
            W, H = self.left.image_size
            u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
            self._left_grid = original_to_rectified(self, np.column_stack([u.ravel(), v.ravel()])).reshape(H, W, 2)
        return self._left_grid

    def disparity_for_depth(self, z_m):
        """Disparity (px) of a point at rectified depth ``z_m`` (m): ``(Q₂₃ / Z − Q₃₃) / Q₃₂``."""
        Q = self.Q
        return (Q[2, 3] / np.asarray(z_m, dtype=np.float64) - Q[3, 3]) / Q[3, 2]


def _edge_pixels(size, n=64):
    W, H = size
    t = np.linspace(0.0, 1.0, n)
    return np.concatenate([np.column_stack([t * (W - 1), 0 * t]), np.column_stack([t * (W - 1), 0 * t + H - 1]),
                           np.column_stack([0 * t, t * (H - 1)]), np.column_stack([0 * t + W - 1, t * (H - 1)])])


def q_matrix(P1: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """The disparity-to-depth matrix of two horizontally rectified projections (``cv2.stereoRectify``'s
    Q): ``[[1, 0, 0, −cx1], [0, 1, 0, −cy], [0, 0, 0, f], [0, 0, −1/Tx, (cx1 − cx2)/Tx]]`` with
    Tx = P2[0, 3] / f."""
    f, cx1, cy, cx2 = P1[0, 0], P1[0, 2], P1[1, 2], P2[0, 2]
    Tx = P2[0, 3] / P2[0, 0]
    return np.array([[1.0, 0, 0, -cx1], [0, 1.0, 0, -cy], [0, 0, 0, f], [0, 0, -1.0 / Tx, (cx1 - cx2) / Tx]])


def rectification_from_calibration(stereo: dict, left: CameraModel, right: CameraModel,
                                   canvas: str = "full") -> Rectification:
    """The :class:`Rectification` of a stereo calibration.

    stereo: a stereo YAML as :func:`pipelines.io.read_stereo_yaml` returns it (R1, R2, P1, P2, Q,
    image_width, image_height); left, right: the two cameras' intrinsics (their ROS YAMLs).
    canvas: ``"calibration"`` uses P1, P2, Q and the image size as they are; ``"full"`` (default)
    keeps their rotations and focal length but moves each principal point (cx separately per
    camera, cy together) and sizes the rectified images so that all of each original image is
    kept: with ``CALIB_ZERO_DISPARITY`` and toed-in cameras the calibration's rectified left image
    loses a band of the original's right side (about 14 % of the columns on the sample
    microscope), and the disparities of the working distance become small. The canvas grows by at
    most 2× per side. The cameras' image sizes must be the calibration's and P1, P2 a horizontal
    rectification (shared f and rows, P2[0, 3] ≠ 0); else CameraError.
    """
    import cv2
    if canvas not in ("full", "calibration"):
        raise CameraError(f"canvas must be 'full' or 'calibration', got {canvas!r}")
    size = (int(stereo["image_width"]), int(stereo["image_height"]))
    for cam, side in ((left, "left"), (right, "right")):
        if cam.image_size != size:
            raise CameraError(f"{side} camera {cam.name!r} is {cam.width}×{cam.height} px, the stereo calibration "
                              f"{size[0]}×{size[1]} px: the intrinsics and the stereo YAML must belong together")
    P1, P2, Q = (np.array(stereo[k], dtype=np.float64) for k in ("P1", "P2", "Q"))
    R1, R2 = (np.asarray(stereo[k], dtype=np.float64) for k in ("R1", "R2"))
    if abs(P2[0, 3]) < 1e-12 or abs(P2[1, 3]) > 1e-6 * abs(P2[0, 3]) or abs(Q[3, 2]) < 1e-12:
        raise CameraError("stereo calibration: P2 and Q are not a horizontal rectification (P2[0, 3] = −f·baseline "
                          "≠ 0, P2[1, 3] = 0); vertical stereo is not supported")
    if abs(P1[0, 0] - P2[0, 0]) > 1e-6 * P1[0, 0] or abs(P1[1, 2] - P2[1, 2]) > 1e-6 * P1[1, 1]:
        raise CameraError("stereo calibration: P1 and P2 must share the focal length and the principal row")
    if canvas == "full":
        boxes = []
        for cam, R, P in ((left, R1, P1), (right, R2, P2)):
            r = cv2.undistortPoints(_edge_pixels(size).reshape(-1, 1, 2), cam.K, cam.dist, R=R, P=P).reshape(-1, 2)
            boxes.append((r.min(axis=0), r.max(axis=0)))
        y0 = min(b[0][1] for b in boxes)
        y1 = max(b[1][1] for b in boxes)
        width = max(b[1][0] - b[0][0] for b in boxes)
        new_size = (int(min(np.ceil(width) + 1, 2 * size[0])), int(min(np.ceil(y1 - y0) + 1, 2 * size[1])))
        for P, (lo, _) in ((P1, boxes[0]), (P2, boxes[1])):
            P[0, 2] -= np.floor(lo[0])
            P[0, 3] -= np.floor(lo[0]) * P[2, 3]
            P[1, 2] -= np.floor(y0)
        size = new_size
        Q = q_matrix(P1, P2)
    return Rectification(left=left, right=right, R1=R1, R2=R2, P1=P1, P2=P2, Q=Q, size=size)


def original_to_rectified(rect: Rectification, pixels: np.ndarray) -> np.ndarray:
    """(N, 2) pixels (u, v) of the original left image → (N, 2) rectified left coordinates
    (``cv2.undistortPoints`` with R1, P1, 100 iterations or 1e-10 px)."""
    import cv2
    pts = np.ascontiguousarray(np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2))
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    return cv2.undistortPoints(pts, rect.left.K, rect.left.dist, R=rect.R1, P=rect.P1, criteria=crit).reshape(-1, 2)


def reproject(x: np.ndarray, y: np.ndarray, d: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Points (N, 3) in the rectified left frame from rectified coordinates x, y (px) and
    disparities d (px): ``[X Y Z W]ᵀ = Q [x y d 1]ᵀ``, divided by W (the formula of
    ``cv2.reprojectImageTo3D``, here at any sub-pixel position)."""
    h = np.stack([np.ravel(x), np.ravel(y), np.ravel(d), np.ones(np.size(d))], axis=1) @ np.asarray(Q).T
    return h[:, :3] / h[:, 3:4]


# --------------------------------------------------------------------------- matching
@dataclass
class Disparity:
    """Disparity of one rectified pair (rectified left grid).

    disparity (H, W) float32 px, NaN where invalid (after the checks); raw (H, W) float32 px:
    SGBM's left disparity before the left–right check and the speckle filter (NaN where SGBM
    gave none); lr_diff (H, W) float32: ``|d_L − d_R|`` px (NaN where not checked);
    lr_rejected (H, W) bool: valid in ``raw`` but removed by the left–right check; sigma (H, W)
    float32: the refinement's standard deviation of each disparity (px, :func:`refine_disparity`;
    NaN without refinement); zncc (H, W) float32: the refined window's zero-mean normalised
    cross-correlation (NaN without refinement).
    """

    disparity: np.ndarray
    raw: np.ndarray
    lr_diff: np.ndarray
    lr_rejected: np.ndarray
    sigma: np.ndarray = None
    zncc: np.ndarray = None

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: pixels with a disparity."""
        return np.isfinite(self.disparity)


def _gray(image):
    import cv2
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise CameraError(f"stereo images must be 8-bit, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        raise CameraError(f"expected a gray or colour image, got shape {img.shape}")
    return img


def sgbm_matcher(min_disparity: int, num_disparities: int, block_size: int = 5, mode: str = "3way",
                 uniqueness_ratio: int = 10, channels: int = 1):
    """A ``cv2.StereoSGBM`` with P1 = 8·cn·b², P2 = 32·cn·b² (OpenCV's recommendation), no internal
    left–right check or speckle filter (:func:`match_pair` does both), preFilterCap 63."""
    import cv2
    b = int(block_size)
    return cv2.StereoSGBM_create(minDisparity=int(min_disparity), numDisparities=int(num_disparities), blockSize=b,
                                 P1=8 * channels * b * b, P2=32 * channels * b * b, disp12MaxDiff=-1,
                                 uniquenessRatio=int(uniqueness_ratio), speckleWindowSize=0, speckleRange=0,
                                 preFilterCap=63, mode=getattr(cv2, MODES[mode]))


def _sgbm_padded(matcher, left, right, min_d, num_d):
    """SGBM's int16 disparity (16ths) of a pair, the images padded so that every column is matched
    (OpenCV leaves x < minD + numD and x ≥ W + min(minD, 0) unmatched)."""
    import cv2
    pl, pr = max(min_d + num_d, 0), max(-min_d, 0)
    L = cv2.copyMakeBorder(left, 0, 0, pl, pr, cv2.BORDER_CONSTANT, value=0)
    R = cv2.copyMakeBorder(right, 0, 0, pl, pr, cv2.BORDER_CONSTANT, value=0)
    d = matcher.compute(L, R)
    return d[:, pl:pl + left.shape[1]]


def _matches(keep, disparity):
    """The kept pixels (rows, cols), the right-image column each matches (x − d, rounded) and
    whether that column lies inside the image."""
    rows, cols = np.nonzero(keep)
    xr = np.rint(cols - disparity[rows, cols]).astype(np.int64)
    return rows, cols, xr, (xr >= 0) & (xr < keep.shape[1])


def match_pair(left: np.ndarray, right: np.ndarray, min_disparity: int, num_disparities: int,
               options: StereoSurfaceOptions = None, left_mask: np.ndarray = None,
               right_mask: np.ndarray = None) -> Disparity:
    """Disparity of a rectified pair (steps 3–6 of the module docstring).

    left, right: rectified images (H, W) of the same size, uint8 gray or BGR; min_disparity,
    num_disparities: SGBM's search range (px; num a positive multiple of 16); left_mask,
    right_mask: (H, W) bool, the rectified pixels that come from inside the original images
    (:meth:`Rectification.valid_mask`; None: all). A left pixel is kept only when its matching
    block lies inside ``left_mask``, its match inside ``right_mask``, and the block's grey-level
    standard deviation is at least ``options.min_texture`` (SGBM fills flat areas from their
    borders). Returns :class:`Disparity`. Follows Hirschmüller (2008) as OpenCV implements it.
    """
    import cv2
    options = options or StereoSurfaceOptions()
    L, R = _gray(left), _gray(right)
    if L.shape != R.shape:
        raise CameraError(f"rectified images differ in size: {L.shape} and {R.shape}")
    if num_disparities <= 0 or num_disparities % 16:
        raise CameraError(f"num_disparities must be a positive multiple of 16, got {num_disparities}")
    m = sgbm_matcher(min_disparity, num_disparities, options.block_size, options.mode, options.uniqueness_ratio)
    invalid = (min_disparity - 1) * DISP_SCALE
    dl16 = _sgbm_padded(m, L, R, min_disparity, num_disparities)
    raw_ok = dl16 > invalid
    raw = np.where(raw_ok, dl16.astype(np.float32) / DISP_SCALE, np.float32(np.nan))
    keep = raw_ok & (_texture_sigma(L, options.block_size) >= options.min_texture)
    if left_mask is not None or right_mask is not None:
        k = np.ones((options.block_size + 2, options.block_size + 2), np.uint8)
        inner = [None if mk is None else cv2.erode(mk.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT,
                                                   borderValue=0) > 0 for mk in (left_mask, right_mask)]
        if inner[0] is not None:
            keep &= inner[0]
        if inner[1] is not None:
            rows, cols, xr, ok = _matches(keep, raw)
            ok[ok] = inner[1][rows[ok], xr[ok]]
            keep[rows[~ok], cols[~ok]] = False
    lr_diff = np.full(L.shape, np.nan, np.float32)
    lr_rejected = np.zeros(L.shape, bool)
    if options.lr_max_diff_px is not None:
        dr16 = _sgbm_padded(m, np.ascontiguousarray(R[:, ::-1]), np.ascontiguousarray(L[:, ::-1]),
                            min_disparity, num_disparities)[:, ::-1]
        dr = np.where(dr16 > invalid, dr16.astype(np.float32) / DISP_SCALE, np.float32(np.nan))
        rows, cols, xr, inside = _matches(keep, raw)
        diff = np.full(rows.size, np.inf, np.float32)
        diff[inside] = np.abs(raw[rows[inside], cols[inside]] - dr[rows[inside], xr[inside]])
        diff[~np.isfinite(diff)] = np.inf
        lr_diff[rows, cols] = np.where(np.isfinite(diff), diff, np.nan)
        keep[rows, cols] = diff <= options.lr_max_diff_px
        lr_rejected[rows, cols] = ~keep[rows, cols]
    d16 = np.where(keep, dl16, np.int16(invalid)).astype(np.int16)
    if options.speckle_window_px > 0:
        cv2.filterSpeckles(d16, invalid, int(options.speckle_window_px), int(round(options.speckle_range_px * DISP_SCALE)))
    disp = np.where(d16 > invalid, d16.astype(np.float32) / DISP_SCALE, np.float32(np.nan))
    sigma = zncc = np.full(L.shape, np.nan, np.float32)
    if options.refine:
        disp, sigma, zncc = refine_disparity(L, R, disp, options.refine_window_px, options.refine_iterations)
        with np.errstate(invalid="ignore"):
            poor = ~(zncc >= options.min_zncc)
        disp[poor], sigma[poor] = np.nan, np.nan
    return Disparity(disparity=disp, raw=raw, lr_diff=lr_diff, lr_rejected=lr_rejected, sigma=sigma, zncc=zncc)


def normalise_contrast(image: np.ndarray, sigma_px: float = NORMALISE_SIGMA_PX) -> np.ndarray:
    """(H, W) float32: the image minus its Gaussian-weighted local mean, divided by the local standard
    deviation (+1 grey level), both with σ = ``sigma_px``: local gain and offset drop out."""
    import cv2
    g = np.asarray(image, dtype=np.float32)
    h = g - cv2.GaussianBlur(g, (0, 0), sigma_px)
    return h / (np.sqrt(cv2.GaussianBlur(h * h, (0, 0), sigma_px)) + 1.0)


def refine_disparity(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, window_px: int = 11,
                     iterations: int = 5):
    """Sub-pixel refinement of a rectified left disparity map by Lucas–Kanade along the rows (step 6
    of the module docstring; Lucas and Kanade, IJCAI 1981).

    left, right: rectified gray images (H, W); disparity: (H, W) px, NaN where invalid (the
    starting values, e.g. SGBM's); window_px: side of the square window (odd); iterations: Gauss–
    Newton steps. Returns (disparity, sigma, zncc), each (H, W) float32: the disparity px, NaN
    where the input is invalid or where the refined value moved more than 1 px from the start; the
    Gauss–Newton standard deviation of each value, ``σ_d = sqrt(mean r² / Σ g²)`` px (the window's
    mean squared residual over its gradient energy, in the normalised images); the window's
    zero-mean normalised cross-correlation after the refinement.
    """
    import cv2
    Ln, Rn = normalise_contrast(left), normalise_contrast(right)
    gR = cv2.Sobel(Rn, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)          # central difference
    H, W = Ln.shape
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    valid = np.isfinite(disparity)
    d0 = np.where(valid, disparity, 0.0).astype(np.float32)
    d, w = d0.copy(), valid.astype(np.float32)
    k = (int(window_px), int(window_px))

    def box(a):
        return cv2.boxFilter(a, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)

    def sample(d):
        mx = xs - d
        return (cv2.remap(Rn, mx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0),
                cv2.remap(gR, mx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0))

    for _ in range(int(iterations)):
        Rw, Gw = sample(d)
        g2 = Gw * Gw * w
        dn = (box(g2 * d) - box(Gw * (Ln - Rw) * w)) / np.maximum(box(g2), 1e-6)
        d = np.where(valid, np.clip(dn, d - 0.5, d + 0.5), 0.0).astype(np.float32)
    Rw, Gw = sample(d)
    n = np.maximum(box(w), 1.0)
    den = box(Gw * Gw * w)
    sigma = np.sqrt(np.maximum(box((Ln - Rw) ** 2 * w), 0.0) / n / np.maximum(den, 1e-9))
    mL, mR = box(Ln * w) / n, box(Rw * w) / n
    cov = box(Ln * Rw * w) / n - mL * mR
    vL, vR = np.maximum(box(Ln * Ln * w) / n - mL ** 2, 0.0), np.maximum(box(Rw * Rw * w) / n - mR ** 2, 0.0)
    zncc = cov / np.sqrt(np.maximum(vL * vR, 1e-12))
    ok = valid & (np.abs(d - d0) <= 1.0) & (den > 1e-3)
    nan = np.float32(np.nan)
    return (np.where(ok, d, nan).astype(np.float32), np.where(ok, sigma, nan).astype(np.float32),
            np.where(ok, zncc, nan).astype(np.float32))


def disparity_range(rect: Rectification, left_rect: np.ndarray = None, right_rect: np.ndarray = None,
                    options: StereoSurfaceOptions = None, roi_rect: tuple = None, masks: tuple = None):
    """SGBM's (minDisparity, numDisparities) for a pair (step 2 of the module docstring): from the
    options' depth range, or from a coarse pass on ``left_rect`` / ``right_rect`` (rectified images,
    needed only then) inside ``roi_rect`` (x0, y0, x1, y1 rectified pixels or None), with the
    rectified images' valid masks ``masks`` (left, right; see :func:`match_pair`) when given. Raises
    CameraError when the coarse pass finds no disparity."""
    import cv2
    options = options or StereoSurfaceOptions()
    if options.min_depth_m is not None:
        d_hi = float(rect.disparity_for_depth(options.min_depth_m * (1 - DEPTH_RANGE_MARGIN)))
        d_lo = float(rect.disparity_for_depth(options.max_depth_m * (1 + DEPTH_RANGE_MARGIN)))
        if d_hi > 4 * rect.size[0]:
            raise CameraError(f"min depth {options.min_depth_m * 1e3:.1f} mm needs disparities up to {d_hi:.0f} px, more "
                              f"than 4 image widths: raise --min-depth-mm")
    else:
        L, R = _gray(left_rect), _gray(right_rect)
        for _ in range(int(np.log2(COARSE_SCALE))):
            L, R = cv2.pyrDown(L), cv2.pyrDown(R)
        d_inf = float(-rect.Q[3, 3] / rect.Q[3, 2]) / COARSE_SCALE     # disparity at infinite depth
        lo = int(np.floor(d_inf)) - 2
        num = 16 * int(np.ceil((L.shape[1] / 2 + 4) / 16))
        small = (None, None)
        if masks is not None:
            small = tuple(cv2.resize(mk.astype(np.float32), (L.shape[1], L.shape[0]), interpolation=cv2.INTER_AREA) > 0.999
                          for mk in masks)
        coarse = match_pair(L, R, lo, num, StereoSurfaceOptions(block_size=5, speckle_window_px=20, refine=False), *small)
        d = coarse.disparity
        if roi_rect is not None:
            x0, y0, x1, y1 = (int(round(c / COARSE_SCALE)) for c in roi_rect)
            d = d[max(y0, 0):max(y1, 1), max(x0, 0):max(x1, 1)]
        d = d[np.isfinite(d)]
        if d.size < max(20, MIN_VALID_FRACTION * L.size):
            raise CameraError("the coarse pass (images reduced 4×) found no disparity: the views may not overlap or "
                              "lack texture; give the depth range (--min-depth-mm, --max-depth-mm)")
        d_lo, d_hi = (np.percentile(d, [0.5, 99.5]) * COARSE_SCALE).tolist()
        margin = max(COARSE_MARGIN_PX, DEPTH_RANGE_MARGIN * (d_hi - d_lo))
        d_lo, d_hi = d_lo - margin, d_hi + margin
    lo = int(np.floor(d_lo))
    num = 16 * max(1, int(np.ceil((np.ceil(d_hi) - lo + 1) / 16)))
    return lo, num


# --------------------------------------------------------------------------- points
@dataclass
class StereoSurface:
    """A reconstructed surface (:func:`reconstruct_surface`).

    points (N, 3) m in the left camera's OpenCV frame; confidence (N,) in [0, 1]; pixels (N, 2)
    (u, v) of the original left image (integers); colors (N, 3) uint8 RGB of those pixels;
    disparity (Hr, Wr) float32 rectified left disparity (px, NaN invalid), valid its mask;
    lr_rejected (Hr, Wr) pixels the left–right check removed (in any frame); image_size (W, H) of
    the original images; roi (x0, y0, x1, y1) used; min_disparity, num_disparities: the search
    range; n_frames; frames_valid (Hr, Wr) how many frames gave each pixel; spread (Hr, Wr) px
    disparity spread over the frames (0 for one frame); sigma_px (N,): the refinement's standard
    deviation of each point's disparity (px; over F frames divided by √(valid frames) and
    multiplied by 1.2533, the median's efficiency), sigma_m (N,): the same as a distance along the
    pixel's ray (m), both NaN without refinement; seconds: wall time; coarse: whether the range
    came from the coarse pass.
    """

    points: np.ndarray
    confidence: np.ndarray
    pixels: np.ndarray
    colors: np.ndarray
    disparity: np.ndarray
    valid: np.ndarray
    lr_rejected: np.ndarray
    image_size: tuple
    roi: tuple
    min_disparity: int
    num_disparities: int
    n_frames: int
    frames_valid: np.ndarray
    spread: np.ndarray
    sigma_px: np.ndarray = None
    sigma_m: np.ndarray = None
    seconds: float = 0.0
    coarse: bool = False

    def __len__(self):
        return len(self.points)

    @property
    def valid_fraction(self) -> float:
        """Points kept / pixels of the ROI."""
        x0, y0, x1, y1 = self.roi
        return len(self.points) / max(1, (x1 - x0) * (y1 - y0))

    def depth_map(self) -> np.ndarray:
        """(H, W) float32 z-depth (m) in the original left image, 0 where there is no point."""
        return depth_map(self.points, self.pixels, self.image_size)

    def summary(self) -> str:
        z = self.points[:, 2] * 1e3
        return (f"{len(self)} points ({100 * self.valid_fraction:.1f} % of the ROI valid), depth {z.min():.1f}…"
                f"{z.max():.1f} mm (median {np.median(z):.1f}), median confidence {np.median(self.confidence):.2f}, "
                f"{self.n_frames} frame(s), disparities {self.min_disparity}…{self.min_disparity + self.num_disparities} "
                f"px{' (coarse pass)' if self.coarse else ''}, {self.seconds:.2f} s")


def depth_map(points: np.ndarray, pixels: np.ndarray, image_size: tuple) -> np.ndarray:
    """(H, W) float32 z-depth map (m, 0 where no point) from points (N, 3) of the left camera
    frame and their integer pixels (N, 2) (u, v) of an image of ``image_size`` (W, H)."""
    W, H = image_size
    out = np.zeros((H, W), np.float32)
    uv = np.rint(np.asarray(pixels)).astype(np.int64)
    out[uv[:, 1], uv[:, 0]] = np.asarray(points)[:, 2]
    return out


def sample_disparity(disparity: np.ndarray, xy: np.ndarray, max_step_px: float = 1.0):
    """Bilinear interpolation of a disparity map (NaN = invalid) at (N, 2) sub-pixel positions:
    (N,) values, NaN where a neighbour is invalid or outside, or where the four neighbours differ
    by more than ``max_step_px`` (a depth edge)."""
    H, W = disparity.shape
    x, y = xy[:, 0], xy[:, 1]
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < W) & (y0 + 1 < H)
    out = np.full(len(xy), np.nan)
    i = np.flatnonzero(inside)
    xi, yi = x0[i], y0[i]
    fx, fy = x[i] - xi, y[i] - yi
    q = np.stack([disparity[yi, xi], disparity[yi, xi + 1], disparity[yi + 1, xi], disparity[yi + 1, xi + 1]]).astype(np.float64)
    with np.errstate(invalid="ignore"):
        ok = np.all(np.isfinite(q), axis=0) & (q.max(axis=0) - q.min(axis=0) <= max_step_px)
    v = (q[0] * (1 - fx) * (1 - fy) + q[1] * fx * (1 - fy) + q[2] * (1 - fx) * fy + q[3] * fx * fy)
    out[i[ok]] = v[ok]
    return out


def _nearest(a, xy):
    H, W = a.shape
    x = np.clip(np.rint(xy[:, 0]).astype(np.int64), 0, W - 1)
    y = np.clip(np.rint(xy[:, 1]).astype(np.int64), 0, H - 1)
    return a[y, x]


def _texture_sigma(gray, block_size):
    import cv2
    g = gray.astype(np.float64)
    k = (int(block_size), int(block_size))
    m = cv2.boxFilter(g, -1, k)
    return np.sqrt(np.maximum(cv2.boxFilter(g * g, -1, k) - m * m, 0.0)).astype(np.float32)


def check_roi(roi, image_size: tuple) -> tuple:
    """The ROI (x0, y0, x1, y1) as ints inside an image of ``image_size`` (W, H), or the whole image
    for None; CameraError for one outside the image or empty."""
    W, H = image_size
    if roi is None:
        return (0, 0, W, H)
    try:
        x0, y0, x1, y1 = (float(c) for c in roi)
    except (TypeError, ValueError):
        raise CameraError(f"ROI must be four numbers x0 y0 x1 y1, got {roi!r}") from None
    if not all(float(c).is_integer() for c in (x0, y0, x1, y1)):
        raise CameraError(f"ROI must be whole pixels, got {roi!r}")
    x0, y0, x1, y1 = int(x0), int(y0), int(x1), int(y1)
    if not (0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H):
        raise CameraError(f"ROI {x0} {y0} {x1} {y1} is not inside the {W}×{H} px left image (need 0 ≤ x0 < x1 ≤ {W}, "
                          f"0 ≤ y0 < y1 ≤ {H})")
    return (x0, y0, x1, y1)


def _check_frames(rect, lefts, rights):
    if len(lefts) == 0:
        raise CameraError("no stereo frames given")
    if len(lefts) != len(rights):
        raise CameraError(f"{len(lefts)} left and {len(rights)} right images: a static sequence needs pairs")
    W, H = rect.left.image_size
    for side, imgs in (("left", lefts), ("right", rights)):
        for i, img in enumerate(imgs):
            shape = np.shape(img)
            if len(shape) < 2 or tuple(shape[:2]) != (H, W):
                raise CameraError(f"{side} image {i} is {shape[1] if len(shape) > 1 else '?'}×{shape[0]} px, the "
                                  f"calibration {W}×{H} px")


def points_from_disparity(rect: Rectification, disparity: np.ndarray, roi: tuple = None, max_step_px: float = 1.0):
    """3-D points of the original left pixels from a rectified left disparity map (step 7 of the
    module docstring).

    disparity: (Hr, Wr) px, NaN invalid; roi: (x0, y0, x1, y1) original left pixels or None.
    Returns (points (N, 3) m in the left camera frame, pixels (N, 2) (u, v), rectified (N, 2)
    positions, d (N,) interpolated disparities px).
    """
    x0, y0, x1, y1 = check_roi(roi, rect.left.image_size)
    grid = rect.left_pixels_rectified()[y0:y1, x0:x1].reshape(-1, 2)
    u, v = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
    pix = np.column_stack([u.ravel(), v.ravel()])
    d = sample_disparity(disparity, grid, max_step_px)
    ok = np.isfinite(d)
    p_rect = reproject(grid[ok, 0], grid[ok, 1], d[ok], rect.Q)
    pts = p_rect @ rect.R1                          # R1ᵀ p for each row: rectified → left camera frame
    front = pts[:, 2] > 0
    ok_idx = np.flatnonzero(ok)[front]
    return pts[front], pix[ok_idx], grid[ok_idx], d[ok_idx]


def _roi_rectified(rect, roi):
    x0, y0, x1, y1 = roi
    edge = np.array([[x, y0] for x in np.linspace(x0, x1 - 1, 16)] + [[x, y1 - 1] for x in np.linspace(x0, x1 - 1, 16)]
                    + [[x0, y] for y in np.linspace(y0, y1 - 1, 16)] + [[x1 - 1, y] for y in np.linspace(y0, y1 - 1, 16)])
    r = original_to_rectified(rect, edge)
    return (r[:, 0].min(), r[:, 1].min(), r[:, 0].max() + 1, r[:, 1].max() + 1)


def reconstruct_surface(rect: Rectification, lefts, rights, options: StereoSurfaceOptions = None,
                        progress=None) -> StereoSurface:
    """The surface seen by a calibrated stereo pair, as points in the left camera frame.

    rect: :class:`Rectification`; lefts, rights: sequences of F ≥ 1 original (distorted) images of
    the calibration's size (uint8 gray or BGR), pair i = (lefts[i], rights[i]), one static scene;
    options: :class:`StereoSurfaceOptions`; progress: an optional callable called once per frame
    matched. Method and confidence in the module docstring. Returns :class:`StereoSurface`;
    raises CameraError for mismatched inputs, a ROI outside the image, or no valid disparity.
    """
    t0 = time.perf_counter()
    options = options or StereoSurfaceOptions()
    lefts, rights = list(lefts), list(rights)
    _check_frames(rect, lefts, rights)
    roi = check_roi(options.roi, rect.left.image_size)
    rl = [_gray(rect.rectify(_gray(img), "left")) for img in lefts]
    rr = [_gray(rect.rectify(_gray(img), "right")) for img in rights]
    roi_r = _roi_rectified(rect, roi)
    if options.combine == "mean_image" and len(rl) > 1:
        rl = [np.clip(np.rint(np.mean(rl, axis=0)), 0, 255).astype(np.uint8)]
        rr = [np.clip(np.rint(np.mean(rr, axis=0)), 0, 255).astype(np.uint8)]
    coarse = options.min_depth_m is None
    masks = rect.valid_mask("left"), rect.valid_mask("right")
    lo, num = disparity_range(rect, rl[0], rr[0], options, roi_r, masks)
    results = []
    for L, R in zip(rl, rr):
        results.append(match_pair(L, R, lo, num, options, *masks))
        if progress is not None:
            progress()
    stack = np.stack([r.disparity for r in results])
    n_valid = np.sum(np.isfinite(stack), axis=0)
    F = len(results)
    if F == 1:
        disp, spread = stack[0], np.zeros_like(stack[0])
    else:
        with np.errstate(all="ignore"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                med = np.nanmedian(stack, axis=0)
                spread = (1.4826 * np.nanmedian(np.abs(stack - med), axis=0)).astype(np.float32)
        disp = np.where(n_valid * 2 >= F, med, np.nan).astype(np.float32)
        spread = np.where(np.isfinite(disp), spread, np.nan).astype(np.float32)
    lr_rej = np.any([r.lr_rejected for r in results], axis=0)
    pts, pix, grid, d = points_from_disparity(rect, disp, roi, options.speckle_range_px)
    x0, y0, x1, y1 = roi
    if len(pts) < max(1, MIN_VALID_FRACTION * (x1 - x0) * (y1 - y0)):
        raise CameraError(f"no valid disparity: {len(pts)} of {(x1 - x0) * (y1 - y0)} ROI pixels got a depth "
                          f"(disparities searched {lo}…{lo + num} px); check that the images are the calibrated "
                          "pair (left, right in that order), overlap and show texture, and the depth range")
    # confidence factors (module docstring)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)         # pixels no frame checked: NaN, then 0
        lr_mean = np.nanmean(np.stack([r.lr_diff for r in results]), axis=0)
    lr = np.nan_to_num(_nearest(lr_mean, grid), nan=0.0)          # over the frames that checked the pixel
    c_lr = np.clip(1.0 - lr / options.lr_max_diff_px, 0.0, 1.0) if options.lr_max_diff_px else np.ones(len(pts))
    nv = np.maximum(_nearest(n_valid, grid), 1)
    if options.refine:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            var = np.nanmean(np.stack([np.where(np.isfinite(r.disparity), r.sigma, np.nan) for r in results]) ** 2, axis=0)
        sd = np.sqrt(_nearest(var, grid)) * (1.0 if F == 1 else MEDIAN_EFFICIENCY / np.sqrt(nv))
        sd = np.where(np.isfinite(sd), sd, 10 * options.precision_px)
        c_prec = 1.0 / (1.0 + (sd / options.precision_px) ** 2)
        step = np.linalg.norm(reproject(grid[:, 0], grid[:, 1], d + sd, rect.Q) @ rect.R1 - pts, axis=1)
    else:
        sig = _nearest(_texture_sigma(rl[0] if F == 1 else np.mean(rl, axis=0), options.block_size), grid)
        c_prec = sig ** 2 / (sig ** 2 + options.texture_sigma0 ** 2)
        sd = step = np.full(len(pts), np.nan)
    c_frames = nv / F
    s = np.nan_to_num(_nearest(spread, grid), nan=0.0)
    c_spread = 1.0 / (1.0 + (s / options.spread_px) ** 2)
    conf = np.clip(c_lr * c_prec * c_frames * c_spread, 0.0, 1.0)
    img0 = np.asarray(lefts[0])
    u, v = pix[:, 0].astype(np.int64), pix[:, 1].astype(np.int64)
    if img0.ndim == 2:
        colors = np.repeat(img0[v, u][:, None], 3, axis=1)
    else:
        colors = img0[v, u][:, 2::-1] if img0.shape[2] >= 3 else np.repeat(img0[v, u, :1], 3, axis=1)
    return StereoSurface(points=pts, confidence=conf, pixels=pix, colors=np.ascontiguousarray(colors, dtype=np.uint8),
                         disparity=disp, valid=np.isfinite(disp), lr_rejected=lr_rej, image_size=rect.left.image_size,
                         roi=roi, min_disparity=lo, num_disparities=num, n_frames=len(lefts),
                         frames_valid=n_valid.astype(np.int32), spread=spread, sigma_px=sd.astype(np.float64),
                         sigma_m=step.astype(np.float64), seconds=time.perf_counter() - t0, coarse=coarse)


def preview_image(left: np.ndarray, surface: StereoSurface, alpha: float = 0.6) -> np.ndarray:
    """(H, W, 3) uint8 BGR: the left image (gray) with the valid depths coloured (turbo colour map,
    near = red… far = blue, over the 2–98 % depth range) and the ROI outlined."""
    import cv2
    base = cv2.cvtColor(_gray(left), cv2.COLOR_GRAY2BGR)
    z = surface.depth_map()
    ok = z > 0
    if ok.any():
        lo, hi = np.percentile(z[ok], [2, 98])
        t = np.clip((hi - z) / max(hi - lo, 1e-9), 0, 1)
        col = cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
        base[ok] = (alpha * col[ok] + (1 - alpha) * base[ok]).astype(np.uint8)
    x0, y0, x1, y1 = surface.roi
    cv2.rectangle(base, (x0, y0), (x1 - 1, y1 - 1), (255, 255, 255), 1)
    return base
