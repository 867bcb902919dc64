"""Mono and stereo calibration of a camera (a surgical stereo microscope) from board views.

Mono (:func:`calibrate_mono`): Zhang's method as OpenCV implements it (``cv2.calibrateCamera``:
closed-form initialisation from the board homographies, then Levenberg–Marquardt on the
reprojection error; Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11),
2000), with options:

* ``fix_principal_point``: (cx, cy) stays at the image centre (CALIB_FIX_PRINCIPAL_POINT);
* ``fix_aspect``: fx / fy stays ``aspect_ratio`` (1 by default; CALIB_FIX_ASPECT_RATIO);
* ``model``: ``plumb_bob`` (k1 k2 p1 p2 k3) or ``rational`` (k1 k2 p1 p2 k3 k4 k5 k6,
  CALIB_RATIONAL_MODEL; ROS ``rational_polynomial``);
* ``k_coefficients``: how many radial coefficients are estimated (as ROS camera_calibration's
  ``--k-coefficients``): ``n`` in 0…3 (plumb_bob) or 0…6 (rational) estimates k1…kn and holds
  the others at 0 (CALIB_FIX_K1…K6); ``"auto"`` (default) chooses ``n`` by leave-views-out
  cross-validation (:func:`select_k_coefficients`, below);
* ``tangential``: False holds p1 = p2 = 0 (CALIB_ZERO_TANGENT_DIST);
* ``optimize_target``: the board's corner positions are estimated too, apart from three
  fixed points (``cv2.calibrateCameraRO``, the object-releasing method of Strobl and Hirzinger,
  "More accurate pinhole camera calibration with imperfect planar target", ICCV Workshops
  2011); it needs full views of the board;
* ``reject_k``: views whose RMS reprojection error exceeds ``reject_k`` × the median view
  RMS are dropped and the camera recalibrated, until no view exceeds the bound (or
  ``max_rejection_rounds``, or dropping would leave fewer than ``min_views``).

With ``k_coefficients=3`` and the other options at their defaults (no fixing, plumb_bob,
tangential terms, no target optimisation, no rejection) the result is exactly plain
``cv2.calibrateCamera`` with flags 0 on the same detections.

Choosing the radial terms (``k_coefficients="auto"``). A narrow field of view (a microscope:
fx ≈ 2400 px on a 1280 px sensor) reaches only r = ‖x‖ ≲ 0.3 in normalised coordinates,
where k3 r⁶ is tiny and nearly collinear with k1 r² and k2 r⁴: a free k3 takes values like
±20 that trade off against k2 and the principal point without lowering the error. The
candidates n = 0…3 (0…6 rational) are each fitted ``cv_folds`` times (default 10; views
assigned round-robin, so up to 10 views this is leave-one-view-out) on the views outside the
fold; every held-out view then gets its board pose by PnP (IPPE + Levenberg–Marquardt) with
the fitted intrinsics, and its mean squared reprojection error ``e_v`` (px²) is recorded.
The held-out RMS of a candidate is ``sqrt(mean_v e_v)``. The chosen ``n`` is the smallest
whose held-out error is not meaningfully worse than the best candidate's: with the paired
differences ``d_v = e_v(n) − e_v(best)`` over the views, ``mean(d) ≤ max(SE(d),
cv_min_gain · mean_v e_v(best))`` (SE: standard error of the mean; ``cv_min_gain`` 0.01: an
extra term must cut the held-out mean squared error by more than one standard error and by
more than 1 %). This is the one-standard-error rule of cross-validation (Hastie, Tibshirani
and Friedman, *The Elements of Statistical Learning*, 2nd ed., §7.10), applied to the paired
differences. With fewer than ``min_views + 1`` views there is no fold to hold out and
``n`` = 2 (ROS camera_calibration's default) is used, with that reason.

Uncertainty of the intrinsics (:func:`intrinsic_covariance`). ``std_intrinsics`` are the
standard deviations of Gauss–Newton on the reprojection error with the board poses
marginalised (Schur complement), σ² = Σ‖r‖² / (m − p − 6N), on the free parameters
(fixed ones 0; with ``optimize_target`` conditional on the refined board). OpenCV's own
``stdDeviationsIntrinsics`` (kept as ``std_intrinsics_opencv``) agree with them to 0.1 %
where the problem is well conditioned, but can be far too small where it is not: on the
narrow-field microscope with a board of 3 mm squares, 60 repeated calibrations scatter cx by
8.9 px, these σ say 8.6 px and OpenCV's 0.6 px (0.01 px in one draw). When σ(cx) or σ(cy) exceeds
``min(PP_SIGMA_WARN_PX, PP_SIGMA_WARN_FRACTION × image width / height)`` (2 px, 0.5 % of the
image) the calibration says that the views do not fix the principal point: 2 px is about 1 %
of the disparity of a stereo microscope at its working distance (so about 1 % of depth), and
0.5 % of a small image is as much as the principal point's typical offset from the centre is
known without calibrating. More strongly tilted views, views that fill more of the field, or
``fix_principal_point`` are the remedies.

Stereo (:func:`calibrate_stereo_pair`): ``cv2.stereoCalibrate`` from the mono intrinsics
(CALIB_FIX_INTRINSIC; ``refine_intrinsics`` lets it refine them jointly, with the mono
options' constraints and the larger of the two cameras' radial coefficient counts), on the
corners both cameras see, with the same view rejection on the per-pair RMS; then
``cv2.stereoRectify`` (CALIB_ZERO_DISPARITY, ``rectify_alpha``). Figures:

* epipolar error before rectification: for each corner seen in both images, the mean of the
  distance of the right point to the epipolar line ``F x_left`` and of the left point to
  ``Fᵀ x_right``, on undistorted pixel coordinates (``cv2.undistortPoints`` with ``P = K``);
* after rectification: ``|y_left − y_right|`` of the rectified corners (R1/P1, R2/P2);
* the 6×6 covariance of ``T_left_right`` (toolkit perturbation [δt, δφ] in the left camera
  frame) by Gauss–Newton on the stereo reprojection error with the board poses marginalised
  (Schur complement), conditional on the intrinsics (:func:`extrinsic_covariance`).

Detector (``detector``, chessboards): ``None`` uses the board YAML's, ``classic`` or ``sb``
override it, and ``auto`` (:func:`calibrate_camera`, :func:`calibrate_stereo`) detects with
both and keeps the one whose calibration has the lower held-out error on the views both
detectors found (mean over the two cameras for stereo).

Lengths are in the board's units converted to metres (:class:`Board`), so ``T`` and the
baseline are metres. ``R, T`` follow OpenCV: ``p_right = R p_left + T``, i.e.
``T_right_left = [R | T]``.
"""

import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from .. import geometry
from ..errors import CameraError
from ..io import CameraModel

#: calibration models: option name → (ROS distortion_model, number of coefficients)
MODELS = {"plumb_bob": ("plumb_bob", 5), "rational": ("rational_polynomial", 8)}
#: radial coefficients of each model, and the index of k1, k2, … in OpenCV's coefficient order
RADIAL_INDEX = {"plumb_bob": (0, 1, 4), "rational": (0, 1, 4, 5, 6, 7)}
#: fewest views a calibration accepts (Zhang 2000: three views of a plane fix the five intrinsics)
MIN_VIEWS = 3
#: fewest corners a stereo pair must share
MIN_STEREO_POINTS = 6
#: radial coefficient count used by ``k_coefficients="auto"`` when there are too few views to
#: cross-validate (ROS camera_calibration's default)
FALLBACK_K_COEFFICIENTS = 2
#: principal point not fixed by the data: σ(cx) or σ(cy) above min(this many px, this fraction
#: of the image width / height) (see the module docstring)
PP_SIGMA_WARN_PX = 2.0
PP_SIGMA_WARN_FRACTION = 0.005
DETECTOR_OPTIONS = (None, "classic", "sb", "auto")
#: two views with the same corners, each within this many px of the other's, show the board in
#: the same pose (a copied image, or a still board filmed twice): the repeat adds no constraint
DUPLICATE_VIEW_PX = 1.0
#: board planes whose normals are closer than this count as one orientation: parallel boards
#: give Zhang's closed form no new constraint on the intrinsics
ORIENTATION_TOLERANCE_DEG = 2.0
#: fewest distinct board orientations a calibration needs (Zhang 2000: three non-parallel views)
MIN_ORIENTATIONS = 3
#: termination of the cross-validation fits (COUNT + EPS, iterations, relative step): they start
#: at the all-views fit; 1e-7 moves the intrinsics by < 1e-6 px against OpenCV's default
CV_CRITERIA = (3, 50, 1e-7)
_INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")


@dataclass
class CalibrationOptions:
    """Options of mono and stereo calibration (see the module docstring). ``k_coefficients=3``
    with the other defaults gives plain OpenCV (flags 0, CALIB_FIX_INTRINSIC for stereo,
    stereoRectify's alpha −1); the default ``"auto"`` chooses the radial terms by
    cross-validation. ``detector``: None (the board's), ``classic``, ``sb`` or ``auto``."""

    fix_principal_point: bool = False
    fix_aspect: bool = False
    aspect_ratio: float = 1.0
    model: str = "plumb_bob"
    k_coefficients: object = "auto"
    tangential: bool = True
    optimize_target: bool = False
    reject_k: float = None
    max_rejection_rounds: int = 10
    min_views: int = MIN_VIEWS
    refine_intrinsics: bool = False
    rectify_alpha: float = -1.0
    detector: str = None
    cv_folds: int = 10
    cv_min_gain: float = 0.01

    def __post_init__(self):
        problems = []
        if self.model not in MODELS:
            problems.append(f"model must be one of {list(MODELS)}, got {self.model!r}")
        else:
            n = self.n_radial
            k = self.k_coefficients
            if k != "auto" and not (isinstance(k, (int, np.integer)) and not isinstance(k, bool) and 0 <= k <= n):
                problems.append(f"k_coefficients must be 'auto' or an integer 0…{n} for {self.model}, got {k!r}")
        if not (np.isfinite(self.aspect_ratio) and self.aspect_ratio > 0):
            problems.append(f"aspect_ratio must be positive, got {self.aspect_ratio}")
        if self.reject_k is not None and not (np.isfinite(self.reject_k) and self.reject_k > 1):
            problems.append(f"reject_k must be > 1 (a multiple of the median view RMS), got {self.reject_k}")
        if int(self.min_views) < MIN_VIEWS:
            problems.append(f"min_views must be ≥ {MIN_VIEWS}, got {self.min_views}")
        if not (self.rectify_alpha == -1 or 0 <= self.rectify_alpha <= 1):
            problems.append(f"rectify_alpha must be -1 (OpenCV's default) or in [0, 1], got {self.rectify_alpha}")
        if self.detector not in DETECTOR_OPTIONS:
            problems.append(f"detector must be one of {list(DETECTOR_OPTIONS)}, got {self.detector!r}")
        if not (isinstance(self.cv_folds, (int, np.integer)) and self.cv_folds >= 2):
            problems.append(f"cv_folds must be an integer ≥ 2, got {self.cv_folds!r}")
        if not (np.isfinite(self.cv_min_gain) and 0 <= self.cv_min_gain < 1):
            problems.append(f"cv_min_gain must be in [0, 1), got {self.cv_min_gain}")
        if problems:
            raise CameraError("calibration options: " + "; ".join(problems))

    @property
    def n_radial(self):
        """Number of radial coefficients the model has (3 plumb_bob, 6 rational)."""
        return len(RADIAL_INDEX[self.model])

    def calibration_flags(self, k_coefficients=None):
        """OpenCV calibration flags of these options with ``k_coefficients`` (default: the
        option's, which must then be an integer) radial coefficients estimated."""
        import cv2
        k = self.k_coefficients if k_coefficients is None else k_coefficients
        if k == "auto":
            raise CameraError("calibration flags: k_coefficients is 'auto'; give the chosen count")
        f = 0
        if self.fix_principal_point:
            f |= cv2.CALIB_FIX_PRINCIPAL_POINT
        if self.fix_aspect:
            f |= cv2.CALIB_FIX_ASPECT_RATIO
        if self.model == "rational":
            f |= cv2.CALIB_RATIONAL_MODEL
        if not self.tangential:
            f |= cv2.CALIB_ZERO_TANGENT_DIST
        fix = (cv2.CALIB_FIX_K1, cv2.CALIB_FIX_K2, cv2.CALIB_FIX_K3, cv2.CALIB_FIX_K4, cv2.CALIB_FIX_K5,
               cv2.CALIB_FIX_K6)
        for i in range(int(k), self.n_radial):
            f |= fix[i]
        return f

    @property
    def flags(self):
        """OpenCV calibration flags of these options (``k_coefficients`` must be an integer)."""
        return self.calibration_flags()

    def free_intrinsics(self, k_coefficients):
        """Mask (4 + n_dist,) bool over (fx, fy, cx, cy, dist…) of the parameters the
        calibration estimates with ``k_coefficients`` radial terms (fx counts as free with
        ``fix_aspect``: fx = aspect · fy moves with fy)."""
        n_dist = MODELS[self.model][1]
        free = np.zeros(4 + n_dist, dtype=bool)
        free[:2] = True
        free[2:4] = not self.fix_principal_point
        free[4 + np.array(RADIAL_INDEX[self.model][:int(k_coefficients)], dtype=int)] = True
        free[4 + 2:4 + 4] = self.tangential
        return free


@dataclass
class MonoCalibration:
    """Result of :func:`calibrate_mono`.

    camera: :class:`CameraModel` (R = I, P = [K | 0]). rms: overall RMS reprojection error (px)
    of the views used. view_names (N,): the views that showed the board; used (N,) bool: kept
    after rejection; per_view_rms (N,) px with the final model (a rejected view is re-posed with
    solvePnP); T_cam_board (N, 4, 4). rejected: one dict per rejected view (name, rms_px,
    threshold_px, round). rounds: one dict per calibration round (n_views, rms_px,
    median_view_rms_px). std_intrinsics: standard deviations (fx, fy, cx, cy px, k1… unitless)
    from :func:`intrinsic_covariance` (0 for fixed parameters); std_intrinsics_opencv: OpenCV's
    stdDeviationsIntrinsics of the same fit; covariance_intrinsics (4 + n_dist, 4 + n_dist) in
    that order. k_coefficients: radial coefficients estimated (the chosen count with "auto").
    model_selection: the cross-validation behind it (:func:`select_k_coefficients`) or None.
    warnings: calibration warnings (principal point not fixed by the data). object_points: the
    refined board corners (n, 3) m with ``optimize_target``, else None. n_points: corners used.
    image_points, view_object_points, view_ids: per view (N) the corners (n_i, 2) px, their
    board points (n_i, 3) m and ids, for later use (hand-eye, …).
    """

    camera: CameraModel
    rms: float
    view_names: list
    used: np.ndarray
    per_view_rms: np.ndarray
    T_cam_board: np.ndarray
    rejected: list
    rounds: list
    std_intrinsics: dict
    object_points: np.ndarray
    n_points: int
    options: CalibrationOptions
    image_points: list = field(default_factory=list, repr=False)
    view_object_points: list = field(default_factory=list, repr=False)
    view_ids: list = field(default_factory=list, repr=False)
    k_coefficients: int = None
    model_selection: dict = None
    std_intrinsics_opencv: dict = None
    covariance_intrinsics: np.ndarray = field(default=None, repr=False)
    warnings: list = field(default_factory=list)

    @property
    def principal_point_sigma(self):
        """(σ cx, σ cy) px."""
        return self.std_intrinsics["cx"], self.std_intrinsics["cy"]


@dataclass
class StereoCalibration:
    """Result of :func:`calibrate_stereo_pair`.

    left, right: :class:`CameraModel` with the stereoCalibrate intrinsics and the rectification
    R1/P1, R2/P2. R (3, 3), T (3,) m: ``p_right = R p_left + T``; E, F (3, 3); baseline (m);
    R1, R2 (3, 3), P1, P2 (3, 4), Q (4, 4) from stereoRectify. rms: stereo RMS (px).
    pair_names (M,): "left + right" names of the pairs with a common board; used (M,) bool;
    per_pair_rms (M, 2) px (left, right) from stereoCalibrate for the used pairs (NaN for
    rejected ones). rejected, rounds: as in :class:`MonoCalibration`. epipolar_px,
    rectified_dy_px: per-corner errors of the used pairs (see the module docstring);
    epipolar_pair_px, rectified_dy_pair_px (M,): their means per pair (NaN where unused).
    covariance (6, 6): of T_left_right ([δt, δφ], left frame); sigma_px: the noise σ behind it.
    flipped: names of pairs whose right chessboard ordering was reversed to match the left.
    """

    left: CameraModel
    right: CameraModel
    R: np.ndarray
    T: np.ndarray
    E: np.ndarray
    F: np.ndarray
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    rms: float
    pair_names: list
    used: np.ndarray
    per_pair_rms: np.ndarray
    rejected: list
    rounds: list
    epipolar_px: np.ndarray
    rectified_dy_px: np.ndarray
    epipolar_pair_px: np.ndarray
    rectified_dy_pair_px: np.ndarray
    covariance: np.ndarray
    sigma_px: float
    n_points: int
    flipped: list
    options: CalibrationOptions

    @property
    def baseline(self):
        return float(np.linalg.norm(self.T))

    @property
    def T_right_left(self):
        return geometry.make_transform(self.R, self.T)

    @property
    def T_left_right(self):
        return geometry.invert_transform(self.T_right_left)


# --------------------------------------------------------------------------- helpers
def _pose(rvec, tvec):
    import cv2
    return geometry.make_transform(cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))[0],
                                   np.asarray(tvec, dtype=np.float64).reshape(3))


def _project(obj, T, K, dist):
    import cv2
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    return cv2.projectPoints(np.asarray(obj, dtype=np.float64), rvec, T[:3, 3], K, dist)[0].reshape(-1, 2)


def reprojection_rms(object_points, image_points, K, dist, T_cam_board):
    """RMS (px) over the points of one view of the distance between ``image_points`` (n, 2)
    and the projection of ``object_points`` (n, 3) m under pose ``T_cam_board`` and (K, dist).
    (OpenCV's per-view error: sqrt(Σ‖e‖² / n).)"""
    e = _project(object_points, T_cam_board, K, dist) - np.asarray(image_points, dtype=np.float64)
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


def views_to_reject(per_view_rms, k):
    """Mask (N,) of views whose RMS exceeds ``k`` × the median of ``per_view_rms`` (N,), and
    that bound (px)."""
    e = np.asarray(per_view_rms, dtype=np.float64)
    bound = float(k * np.median(e))
    return e > bound, bound


def _std_dict(std, n_dist):
    s = np.asarray(std, dtype=np.float64).ravel()
    return {name: float(s[i]) for i, name in enumerate(_INTRINSIC_NAMES[:4 + n_dist])}


def repeated_views(detections, tol_px=DUPLICATE_VIEW_PX):
    """Views that repeat an earlier one: the same corner ids, every corner within ``tol_px`` px.

    detections: sequence of found :class:`pipelines.camera.detect.Detection`. Returns
    {index of the repeat: index of the first view it repeats}."""
    groups = {}
    for i, d in enumerate(detections):
        groups.setdefault(tuple(np.asarray(d.ids).ravel().tolist()), []).append(i)
    repeats = {}
    for members in groups.values():
        if len(members) < 2:
            continue
        C = np.array([np.asarray(detections[i].corners, dtype=np.float64).reshape(-1, 2) for i in members])
        firsts = []                                   # positions (in members) of the views kept
        for k in range(len(members)):
            if firsts:
                d = np.abs(C[firsts] - C[k]).max(axis=(1, 2))
                j = int(np.argmin(d))
                if d[j] <= tol_px:
                    repeats[members[k]] = members[firsts[j]]
                    continue
            firsts.append(k)
    return repeats


def orientation_groups(T_cam_board, tol_deg=ORIENTATION_TOLERANCE_DEG):
    """Group board poses (N, 4, 4) by the direction of the board's normal (its z axis in the
    camera frame): greedily, a view joins the first group whose first view's normal is within
    ``tol_deg`` degrees (either sign). Returns a list of groups (lists of indices)."""
    normals = np.asarray(T_cam_board, dtype=np.float64)[:, :3, 2]
    cos_tol = np.cos(np.deg2rad(tol_deg))
    groups = []
    for i, n in enumerate(normals):
        for g in groups:
            if abs(float(normals[g[0]] @ n)) >= cos_tol:
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def _names_list(names, limit=6):
    names = list(names)
    return ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")


def _drop_repeated_views(found, name):
    """``found`` without the views that repeat an earlier one (warned about); CameraError when
    fewer than :data:`MIN_VIEWS` distinct views remain (identical views fix nothing)."""
    repeats = repeated_views(found)
    if not repeats:
        return found
    kept = [d for i, d in enumerate(found) if i not in repeats]
    pairs = [f"{found[i].name} = {found[j].name}" for i, j in sorted(repeats.items())]
    if len(kept) < MIN_VIEWS:
        raise CameraError(f"{name}: degenerate views: the {len(found)} views show the board in only {len(kept)} "
                          f"distinct pose(s) ({_names_list(pairs)}: corners within {DUPLICATE_VIEW_PX:g} px); "
                          f"identical views give no constraint on the intrinsics: take at least {MIN_ORIENTATIONS} "
                          "views with the board at different orientations")
    from .detect import CameraWarning
    warnings.warn(f"{name}: {len(repeats)} view(s) repeat an earlier view (corners within {DUPLICATE_VIEW_PX:g} px) "
                  f"and are left out: {_names_list(pairs)}", CameraWarning, stacklevel=3)
    return kept


def _check_orientations(poses, names, name):
    """CameraError when the boards of the views used lie in fewer than :data:`MIN_ORIENTATIONS`
    non-parallel planes (Zhang's degenerate configuration: the focal length is not fixed)."""
    groups = orientation_groups(poses)
    if len(groups) >= MIN_ORIENTATIONS:
        return
    listing = "; ".join(_names_list(names[i] for i in g) for g in groups)
    raise CameraError(f"{name}: degenerate views: the board lies in only {len(groups)} orientation(s) over the "
                      f"{len(names)} views used (parallel within {ORIENTATION_TOLERANCE_DEG:g}°: {listing}); "
                      f"parallel boards give no constraint on the focal length: tilt the board differently in at "
                      f"least {MIN_ORIENTATIONS} views")


def _check_min_views(n, options, what):
    if n < options.min_views:
        raise CameraError(f"{what}: {n} usable view(s), need at least {options.min_views}")


def _board_pose_pnp(obj, img, K, dist):
    """Board pose (4, 4) from corners by PnP: IPPE for a plane (z = 0), else iterative, then
    Levenberg–Marquardt. Raises CameraError when no pose is found."""
    import cv2
    o = np.asarray(obj, dtype=np.float64).reshape(-1, 1, 3)
    p = np.asarray(img, dtype=np.float64).reshape(-1, 1, 2)
    planar = not np.any(o[:, 0, 2])
    try:
        ok, rvec, tvec = cv2.solvePnP(o, p, K, dist, flags=cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            raise CameraError("PnP found no board pose")
        rvec, tvec = cv2.solvePnPRefineLM(o, p, K, dist, rvec, tvec)
    except cv2.error as e:
        raise CameraError(f"PnP failed: {str(e).strip().splitlines()[-1]}") from None
    return _pose(rvec, tvec)


# --------------------------------------------------------------------------- mono
def _calibrate_once(obj, img, image_size, options, fixed_point, k_coefficients=None, guess=None):
    """One OpenCV calibration of the given views with ``k_coefficients`` radial terms (default:
    the option's); returns (rms, K, dist, poses, OpenCV std dict, obj_refined). ``guess``:
    (K, dist) to start from (CALIB_USE_INTRINSIC_GUESS) with the termination criteria
    :data:`CV_CRITERIA` and no standard deviations (std dict empty): cross-validation folds start
    from the fit on all views, which saves the closed-form initialisation and most iterations."""
    import cv2
    w, h = image_size
    n_dist = MODELS[options.model][1]
    flags = options.calibration_flags(k_coefficients)
    if guess is None:
        K0 = np.array([[options.aspect_ratio, 0, (w - 1) / 2], [0, 1.0, (h - 1) / 2], [0, 0, 1]])
        d0 = np.zeros(n_dist)
    else:
        K0, d0 = np.array(guess[0], dtype=np.float64), np.array(guess[1], dtype=np.float64).ravel()
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    obj32 = [np.asarray(o, dtype=np.float32) for o in obj]
    img32 = [np.asarray(p, dtype=np.float32).reshape(-1, 1, 2) for p in img]
    try:
        if guess is not None:
            new_obj, std = None, {}
            if fixed_point is not None:
                rms, K, dist, rvecs, tvecs, new_obj = cv2.calibrateCameraRO(
                    obj32, img32, image_size, fixed_point, K0, d0, flags=flags, criteria=CV_CRITERIA)
            else:
                rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj32, img32, image_size, K0, d0, flags=flags,
                                                                 criteria=CV_CRITERIA)
        elif fixed_point is not None:
            rms, K, dist, rvecs, tvecs, new_obj, std, _, _, _ = cv2.calibrateCameraROExtended(
                obj32, img32, image_size, fixed_point, K0, d0, flags=flags)
            std = _std_dict(std, n_dist)
        else:
            rms, K, dist, rvecs, tvecs, std, _, _ = cv2.calibrateCameraExtended(
                obj32, img32, image_size, K0, d0, flags=flags)
            new_obj, std = None, _std_dict(std, n_dist)
    except cv2.error as e:
        raise CameraError(f"OpenCV calibration failed on {len(obj)} views: {str(e).strip().splitlines()[-1]}") from None
    if new_obj is not None:
        new_obj = np.asarray(new_obj, dtype=np.float64).reshape(-1, 3)
    poses = np.array([_pose(r, t) for r, t in zip(rvecs, tvecs)])
    return float(rms), K, np.asarray(dist, dtype=np.float64).ravel()[:n_dist], poses, std, new_obj


def intrinsic_covariance(object_points, image_points, K, dist, T_cam_board, free, aspect_fixed=False):
    """Covariance of the intrinsics of a calibration and the noise σ (px) behind it.

    object_points, image_points, T_cam_board: per view (n_i, 3) m, (n_i, 2) px, (4, 4); K (3, 3),
    dist (n_dist,): the fitted camera. free (4 + n_dist,) bool over (fx, fy, cx, cy, dist…):
    the estimated parameters; ``aspect_fixed``: fx / fy was held (one focal parameter).
    Gauss–Newton on the reprojection residuals with the analytic Jacobians of
    ``cv2.projectPoints``; the board poses (6 per view) are marginalised with the Schur
    complement, ``Cov = σ² (Σ_v J_iᵀJ_i − J_iᵀJ_p (J_pᵀJ_p)⁻¹ J_pᵀJ_i)⁻¹``, σ² = Σ‖r‖² /
    (m − p − 6N) (Hartley and Zisserman, *Multiple View Geometry*, 2nd ed., §A6.3), inverted
    after scaling to unit diagonal. Returns (covariance (4 + n_dist, 4 + n_dist) with zero rows
    and columns for fixed parameters, σ px); NaN where the normal matrix is singular.
    """
    import cv2
    K = np.asarray(K, dtype=np.float64)
    dist = np.asarray(dist, dtype=np.float64).ravel()
    free = np.asarray(free, dtype=bool).copy()
    n_all = 4 + dist.size
    idx = np.flatnonzero(free)
    if aspect_fixed:                       # fy carries the focal length, fx = a · fy follows
        idx = idx[idx != 0]
    H = np.zeros((len(idx), len(idx)))
    ssr, m = 0.0, 0
    a = K[0, 0] / K[1, 1]
    for o, p, T in zip(object_points, image_points, T_cam_board):
        rvec = cv2.Rodrigues(np.asarray(T[:3, :3], dtype=np.float64))[0]
        proj, J = cv2.projectPoints(np.asarray(o, dtype=np.float64).reshape(-1, 3), rvec, T[:3, 3], K, dist)
        r = (proj.reshape(-1, 2) - np.asarray(p, dtype=np.float64).reshape(-1, 2)).ravel()
        J_pose, J_int = J[:, :6], J[:, 6:6 + n_all].copy()
        if aspect_fixed:
            J_int[:, 1] += a * J_int[:, 0]
        J_int = J_int[:, idx]
        H_pi = J_pose.T @ J_int
        H += J_int.T @ J_int - H_pi.T @ np.linalg.solve(J_pose.T @ J_pose, H_pi)
        ssr += float(r @ r)
        m += r.size
    dof = m - len(idx) - 6 * len(object_points)
    sigma2 = ssr / dof if dof > 0 else float("nan")
    cov = np.zeros((n_all, n_all))
    d = np.sqrt(np.diag(H))
    try:
        if not np.all(d > 0):
            raise np.linalg.LinAlgError
        C = sigma2 * np.linalg.inv(H / np.outer(d, d)) / np.outer(d, d)
    except np.linalg.LinAlgError:
        C = np.full((len(idx), len(idx)), np.nan)
    cov[np.ix_(idx, idx)] = C
    if aspect_fixed:
        cov[0, :] = a * cov[1, :]
        cov[:, 0] = a * cov[:, 1]
    return cov, float(np.sqrt(sigma2))


def principal_point_warning(std, image_size, name="camera"):
    """A warning line when σ(cx) or σ(cy) (``std`` dict, px) exceeds min(PP_SIGMA_WARN_PX,
    PP_SIGMA_WARN_FRACTION × width / height) (rule in the module docstring), else None."""
    w, h = image_size
    bad = []
    for key, size in (("cx", w), ("cy", h)):
        limit = min(PP_SIGMA_WARN_PX, PP_SIGMA_WARN_FRACTION * size)
        s = std.get(key, 0.0)
        if not np.isfinite(s) or s > limit:
            bad.append(f"σ({key}) = {s:.2f} px > {limit:.2f} px")
    if not bad:
        return None
    return (f"{name}: the views do not fix the principal point ({', '.join(bad)}); tilt the board more, "
            "fill more of the field, or use --fix-principal-point")


def held_out_errors(obj, img, image_size, options, k_coefficients, fixed_point=None, folds=None, guess=None,
                    workers=2):
    """Held-out mean squared reprojection error per view (N,) px² (method in the module docstring).

    obj, img: per view (n_i, 3) m and (n_i, 2) px. The views are split round-robin into
    ``folds`` (default ``options.cv_folds``, at most N) folds; each fold's views are held out
    of a calibration with ``k_coefficients`` radial terms on the others (started from ``guess``
    = (K, dist) when given) and posed by PnP with its intrinsics; the folds run on ``workers``
    threads (OpenCV releases the GIL). A view whose fold fails to calibrate, or that PnP cannot
    pose, gets inf. Raises CameraError when N − ⌈N / folds⌉ < ``options.min_views``.
    """
    from concurrent.futures import ThreadPoolExecutor
    n = len(obj)
    folds = min(int(options.cv_folds if folds is None else folds), n)
    if folds < 2 or n - int(np.ceil(n / folds)) < options.min_views:
        raise CameraError(f"cross-validation: {n} views leave fewer than {options.min_views} to fit on")
    fold = np.arange(n) % folds

    def run(f):
        train, test = np.flatnonzero(fold != f), np.flatnonzero(fold == f)
        out = {int(i): np.inf for i in test}
        try:
            _, K, dist, _, _, new_obj = _calibrate_once([obj[i] for i in train], [img[i] for i in train], image_size,
                                                        options, fixed_point, k_coefficients, guess)
        except CameraError:
            return out
        for i in test:
            o = new_obj if new_obj is not None else obj[i]
            try:
                T = _board_pose_pnp(o, img[i], K, dist)
            except CameraError:
                continue
            e = _project(o, T, K, dist) - np.asarray(img[i], dtype=np.float64).reshape(-1, 2)
            out[int(i)] = float(np.mean(np.sum(e ** 2, axis=1)))
        return out

    mse = np.full(n, np.inf)
    with ThreadPoolExecutor(max_workers=max(1, int(workers))) as pool:
        for out in pool.map(run, range(folds)):
            for i, v in out.items():
                mse[i] = v
    return mse


def select_simplest(errors, min_gain=0.01):
    """Index of the simplest candidate whose held-out error is not meaningfully worse than the best.

    errors (C, N): held-out mean squared errors per candidate (simplest first) and view.
    Candidate c qualifies when the mean of ``d = errors[c] − errors[best]`` is at most
    max(SE(d), ``min_gain`` × mean(errors[best])), SE the standard error of the mean over the
    N views (one-standard-error rule on paired differences; module docstring). Candidates
    with a non-finite error never qualify. Returns (index, mean_diff (C,), se (C,)).
    Raises CameraError when no candidate has finite errors.
    """
    e = np.asarray(errors, dtype=np.float64)
    means = np.where(np.all(np.isfinite(e), axis=1), e.mean(axis=1), np.inf)
    if not np.isfinite(means).any():
        raise CameraError("cross-validation: every candidate failed on some held-out view")
    best = int(np.argmin(means))
    n = e.shape[1]
    d = e - e[best]
    mean_d = np.where(np.isfinite(means), d.mean(axis=1), np.inf)
    se = np.array([np.std(row, ddof=1) / np.sqrt(n) if np.all(np.isfinite(row)) and n > 1 else np.inf for row in d])
    bound = np.maximum(se, min_gain * means[best])
    ok = np.flatnonzero(np.isfinite(means) & (mean_d <= bound))
    return int(ok[0]), mean_d, se


def select_k_coefficients(obj, img, image_size, options, fixed_point=None, candidates=None, view_names=None,
                          workers=2):
    """Choose the number of radial coefficients by leave-views-out cross-validation.

    obj, img: per view (n_i, 3) m and (n_i, 2) px; candidates: counts to compare (default
    0 … ``options.n_radial``). Each candidate is fitted on all views (its RMS, and its highest
    radial coefficient with σ) and cross-validated (:func:`held_out_errors`); the choice is
    :func:`select_simplest`. Returns a dict: ``chosen`` (count), ``reason`` (one line),
    ``method``, ``folds``, ``view_names``, and ``candidates``: per count ``k``, ``fit_rms_px``,
    ``held_out_rms_px``, ``mean_diff_px2`` and ``se_px2`` (paired difference to the best and its
    standard error), ``last_term`` (name, value, σ), ``held_out_mse_px2`` (N,). With too few
    views to hold any out, ``chosen`` is :data:`FALLBACK_K_COEFFICIENTS` (or the largest
    candidate below it) and ``candidates`` is empty. ``workers``: threads for the folds.
    """
    n_radial = options.n_radial
    cands = list(range(n_radial + 1)) if candidates is None else sorted(int(c) for c in candidates)
    n = len(obj)
    folds = min(int(options.cv_folds), n)
    doc = {"method": "leave-views-out cross-validation, held-out views posed by PnP", "folds": folds,
           "min_gain": options.cv_min_gain, "view_names": list(view_names) if view_names is not None else None,
           "candidates": []}
    if folds < 2 or n - int(np.ceil(n / folds)) < options.min_views:
        k = max([c for c in cands if c <= FALLBACK_K_COEFFICIENTS] or [cands[0]])
        doc.update(chosen=k, folds=0, reason=f"{n} views are too few to cross-validate (need {options.min_views + 1}); "
                                            f"k_coefficients = {k}")
        return doc
    names = [_INTRINSIC_NAMES[4 + i] for i in RADIAL_INDEX[options.model]]
    errors, rows = [], []
    for k in cands:
        row, guess = {"k": k}, None
        try:
            rms, K, dist, poses, _, new_obj = _calibrate_once(obj, img, image_size, options, fixed_point, k)
            row["fit_rms_px"], guess = rms, (K, dist)
            if k > 0:
                view_obj = [new_obj if new_obj is not None else o for o in obj]
                cov, _ = intrinsic_covariance(view_obj, img, K, dist, poses, options.free_intrinsics(k),
                                              options.fix_aspect)
                j = RADIAL_INDEX[options.model][k - 1]
                row["last_term"] = {"name": names[k - 1], "value": float(dist[j]), "sigma": float(np.sqrt(cov[4 + j, 4 + j]))}
        except CameraError:
            row["fit_rms_px"] = float("inf")
        mse = held_out_errors(obj, img, image_size, options, k, fixed_point, folds, guess, workers)
        row["held_out_rms_px"] = float(np.sqrt(mse.mean())) if np.all(np.isfinite(mse)) else float("inf")
        row["held_out_mse_px2"] = mse.tolist()
        errors.append(mse)
        rows.append(row)
    chosen, mean_d, se = select_simplest(errors, options.cv_min_gain)
    best = int(np.argmin([np.mean(e) if np.all(np.isfinite(e)) else np.inf for e in errors]))
    for row, md, s in zip(rows, mean_d, se):
        row["mean_diff_px2"], row["se_px2"] = float(md), float(s)
    k, kb = cands[chosen], cands[best]
    listing = ", ".join(f"k{r['k']} {r['held_out_rms_px']:.4f}" for r in rows)
    if chosen == best:
        why = "the lowest held-out error"
    else:
        why = (f"held-out error within max(1 SE, {100 * options.cv_min_gain:g} %) of the best (k = {kb}: "
               f"+{mean_d[chosen]:.2g} px² ± {se[chosen]:.2g})")
    doc.update(chosen=k, best=kb, candidates=rows,
               reason=f"k_coefficients = {k}: {why}; held-out RMS px {listing} ({folds}-fold)")
    return doc


def calibrate_mono(detections, options=None, name="camera", cross_validate=False, workers=2):
    """Calibrate one camera from its board detections (method and options in the module docstring).

    detections: :class:`pipelines.camera.detect.DetectionSet`. With ``k_coefficients="auto"``
    the radial terms are chosen by :func:`select_k_coefficients` on all views that show the
    board (before any rejection); ``cross_validate`` computes the held-out errors of a fixed
    count too (for comparing detectors); ``workers``: threads for its folds. Returns
    :class:`MonoCalibration`.
    Raises CameraError when no view shows the board, when fewer than ``options.min_views``
    views do, and (``optimize_target``) when fewer than that many views show the whole board.
    """
    options = options or CalibrationOptions()
    board = detections.board
    found = detections.found
    if not found:
        reasons = sorted({d.warning for d in detections.detections if d.warning})
        raise CameraError(f"{name}: the {board.kind} ({board.corner_grid[0]}×{board.corner_grid[1]} corners) "
                          f"is not found in any of the {len(detections)} views ({'; '.join(reasons)})")
    fixed_point = None
    if options.optimize_target:
        full = [d for d in found if d.n_corners == board.n_corners]
        if len(full) < len(found):
            from .detect import CameraWarning
            warnings.warn(f"{name}: optimize_target uses the {len(full)} views that show the whole board; "
                          f"{len(found) - len(full)} partial views left out", CameraWarning, stacklevel=2)
        found = full
        fixed_point = board.fixed_point_index
    _check_min_views(len(found), options, f"{name}: {len(detections)} images, board found in {len(found)}")
    found = _drop_repeated_views(found, name)
    _check_min_views(len(found), options, f"{name}: {len(detections)} images, {len(found)} distinct views of the board")
    obj = [d.object_points for d in found]
    img = [d.corners for d in found]
    selection = None
    k_coef = options.k_coefficients
    if k_coef == "auto" or cross_validate:
        selection = select_k_coefficients(obj, img, detections.image_size, options, fixed_point,
                                          candidates=None if k_coef == "auto" else [k_coef],
                                          view_names=[d.name for d in found], workers=workers)
        if k_coef != "auto":
            selection["reason"] = f"k_coefficients = {k_coef}: fixed by option"
        k_coef = selection["chosen"]
    used = np.ones(len(found), dtype=bool)
    rejected, rounds = [], []
    while True:
        idx = np.flatnonzero(used)
        rms, K, dist, poses, std_cv, new_obj = _calibrate_once([obj[i] for i in idx], [img[i] for i in idx],
                                                               detections.image_size, options, fixed_point, k_coef)
        view_obj = [new_obj if new_obj is not None else obj[i] for i in idx]
        errs = np.array([reprojection_rms(o, img[i], K, dist, T) for o, i, T in zip(view_obj, idx, poses)])
        rounds.append({"n_views": int(len(idx)), "rms_px": rms, "median_view_rms_px": float(np.median(errs))})
        if options.reject_k is None or len(rounds) > options.max_rejection_rounds:
            break
        bad, bound = views_to_reject(errs, options.reject_k)
        if not bad.any():
            break
        if len(idx) - bad.sum() < options.min_views:
            rounds[-1]["note"] = f"stopped: rejecting {int(bad.sum())} more would leave < {options.min_views} views"
            break
        for i, e in zip(idx[bad], errs[bad]):
            rejected.append({"name": found[i].name, "rms_px": float(e), "threshold_px": bound, "round": len(rounds)})
        used[idx[bad]] = False
    _check_orientations(poses, [found[i].name for i in idx], name)
    cov, _ = intrinsic_covariance(view_obj, [img[i] for i in idx], K, dist, poses, options.free_intrinsics(k_coef),
                                  options.fix_aspect)
    std = _std_dict(np.sqrt(np.diag(cov)), dist.size)
    # final per-view figures for every view, rejected ones re-posed with the final model
    import cv2
    T_all = np.zeros((len(found), 4, 4))
    T_all[used] = poses
    per_view = np.zeros(len(found))
    per_view[used] = errs
    ref_obj = new_obj
    for i in np.flatnonzero(~used):
        o = ref_obj if ref_obj is not None else obj[i]
        _, rvec, tvec = cv2.solvePnP(np.asarray(o, dtype=np.float64), img[i], K, dist)
        T_all[i] = _pose(rvec, tvec)
        per_view[i] = reprojection_rms(o, img[i], K, dist, T_all[i])
    camera = CameraModel(K=K, dist=dist, width=detections.image_size[0], height=detections.image_size[1],
                         name=name, distortion_model=MODELS[options.model][0])
    warn = principal_point_warning(std, detections.image_size, name) if not options.fix_principal_point else None
    return MonoCalibration(camera=camera, rms=rms, view_names=[d.name for d in found], used=used,
                           per_view_rms=per_view, T_cam_board=T_all, rejected=rejected, rounds=rounds,
                           std_intrinsics=std, object_points=new_obj,
                           n_points=int(sum(len(img[i]) for i in np.flatnonzero(used))), options=options,
                           image_points=img, view_object_points=obj, view_ids=[d.ids for d in found],
                           k_coefficients=int(k_coef), model_selection=selection, std_intrinsics_opencv=std_cv,
                           covariance_intrinsics=cov, warnings=[warn] if warn else [])


# --------------------------------------------------------------------------- stereo
def _common_corners(det_left, det_right):
    """(object points, left px, right px) of the corner ids both detections hold."""
    _, il, ir = np.intersect1d(det_left.ids, det_right.ids, return_indices=True)
    return det_left.object_points[il], det_left.corners[il], det_right.corners[ir]


def align_chessboard_orderings(obj, img_left, img_right, K_left, dist_left, K_right, dist_right):
    """Make the chessboard corner order agree between the cameras of each pair.

    A chessboard's corners can be reported in reverse order (the board turned by 180° in its
    plane) by one camera and not by the other. For each pair the board pose is solved in both
    cameras (solvePnP) and the relative rotation R_right_left compared with the one most pairs
    agree on; a pair more than 90° away whose reversed right ordering agrees is reversed.
    Returns (img_right with reversed entries, indices of the reversed pairs).
    """
    import cv2

    def rel(o, a, b):
        _, rl, tl = cv2.solvePnP(o, a, K_left, dist_left)
        _, rr, tr = cv2.solvePnP(o, b, K_right, dist_right)
        return _pose(rr, tr) @ geometry.invert_transform(_pose(rl, tl))

    Rs = np.array([rel(o, a, b)[:3, :3] for o, a, b in zip(obj, img_left, img_right)])
    ang = np.degrees(geometry.rotation_angle(Rs[:, None] @ np.swapaxes(Rs[None], -1, -2)))
    ref = Rs[np.argmax((ang < 20).sum(axis=1))]
    out, flipped = list(img_right), []
    for i, R in enumerate(Rs):
        if np.degrees(geometry.rotation_angle(R @ ref.T)) > 90:
            R_rev = rel(obj[i], img_left[i], img_right[i][::-1])[:3, :3]
            if np.degrees(geometry.rotation_angle(R_rev @ ref.T)) < 20:
                out[i] = img_right[i][::-1].copy()
                flipped.append(i)
    return out, flipped


def stereo_epipolar_errors(img_left, img_right, left, right, F, R1, R2, P1, P2):
    """Per-corner epipolar errors of matched corners (lists of (n_i, 2) px arrays).

    Returns (before (Σn,), after (Σn,)) px: before rectification, the mean of the distances of
    each undistorted point to the epipolar line of its partner (via F, both directions);
    after, ``|y_left − y_right|`` of the rectified points. ``left``/``right``: CameraModel with
    the intrinsics used.
    """
    import cv2
    xl = np.vstack(img_left).reshape(-1, 1, 2).astype(np.float64)
    xr = np.vstack(img_right).reshape(-1, 1, 2).astype(np.float64)
    ul = cv2.undistortPoints(xl, left.K, left.dist, P=left.K).reshape(-1, 2)
    ur = cv2.undistortPoints(xr, right.K, right.dist, P=right.K).reshape(-1, 2)
    hl, hr = np.column_stack([ul, np.ones(len(ul))]), np.column_stack([ur, np.ones(len(ur))])
    line_r = hl @ F.T          # epipolar lines in the right image, F x_left
    line_l = hr @ F            # in the left image, Fᵀ x_right
    d_r = np.abs(np.sum(line_r * hr, axis=1)) / np.hypot(line_r[:, 0], line_r[:, 1])
    d_l = np.abs(np.sum(line_l * hl, axis=1)) / np.hypot(line_l[:, 0], line_l[:, 1])
    rl = cv2.undistortPoints(xl, left.K, left.dist, R=R1, P=P1).reshape(-1, 2)
    rr = cv2.undistortPoints(xr, right.K, right.dist, R=R2, P=P2).reshape(-1, 2)
    return 0.5 * (d_l + d_r), np.abs(rl[:, 1] - rr[:, 1])


def extrinsic_covariance(obj, img_left, img_right, left, right, T_left_right, T_left_board):
    """Covariance (6, 6) of the stereo extrinsic ``T_left_right`` and the noise σ (px).

    Gauss–Newton on the stereo reprojection residuals r_i (left and right corners of every
    pair i) with parameters [δ_e, δ_1 … δ_N]: δ_e perturbs T_left_right, δ_i the board pose
    T_left_board_i (toolkit convention [δt, δφ], parent frame). Jacobians by central
    differences; the board poses are marginalised with the Schur complement,
    ``Cov = σ² (H_ee − Σ_i H_ei H_ii⁻¹ H_ie)⁻¹`` with σ² = Σ‖r‖² / (m − 6 − 6N) (Hartley and
    Zisserman, *Multiple View Geometry*, 2nd ed., §A6.3, sparse Levenberg–Marquardt).
    Intrinsics are held at their values (the covariance is conditional on them).
    """
    def residuals(i, T_lr, T_lb):
        rl = _project(obj[i], T_lb, left.K, left.dist) - img_left[i]
        rr = _project(obj[i], geometry.invert_transform(T_lr) @ T_lb, right.K, right.dist) - img_right[i]
        return np.concatenate([rl.ravel(), rr.ravel()])

    def jac(f, T, step_t):
        cols = []
        for k in range(6):
            d = np.zeros(6)
            d[k] = step_t if k < 3 else 1e-6
            cols.append((f(geometry.perturb(T, d)) - f(geometry.perturb(T, -d))) / (2 * d[k]))
        return np.column_stack(cols)

    n = len(obj)
    H_ee = np.zeros((6, 6))
    ssr, m = 0.0, 0
    step_e = 1e-6 * max(np.linalg.norm(T_left_right[:3, 3]), 1e-6)
    for i in range(n):
        step_b = 1e-6 * max(np.linalg.norm(T_left_board[i][:3, 3]), 1e-6)
        r = residuals(i, T_left_right, T_left_board[i])
        J_e = jac(lambda T: residuals(i, T, T_left_board[i]), T_left_right, step_e)
        J_i = jac(lambda T: residuals(i, T_left_right, T), T_left_board[i], step_b)
        H_ei = J_e.T @ J_i
        H_ee += J_e.T @ J_e - H_ei @ np.linalg.solve(J_i.T @ J_i, H_ei.T)
        ssr += float(r @ r)
        m += r.size
    dof = m - 6 - 6 * n
    sigma2 = ssr / dof if dof > 0 else float("nan")
    return sigma2 * np.linalg.inv(H_ee), float(np.sqrt(sigma2))


def stereo_doc_from_cameras(left: CameraModel, right: CameraModel, T_right_left: np.ndarray, alpha: float = -1.0) -> dict:
    """The stereo YAML document (:mod:`pipelines.io.stereo_yaml`) of two known cameras and their
    extrinsics, as ``calibrate stereo`` writes one for a calibration: R, T of T_right_left (m),
    E = [T]ₓ R, F = K_r⁻ᵀ E K_l⁻¹, rectification by ``cv2.stereoRectify`` (CALIB_ZERO_DISPARITY,
    ``alpha``), rms 0 and no pairs. For synthetic rigs and ground truth, where nothing was
    calibrated."""
    import cv2
    T_rl = geometry.check_transform(T_right_left, name="T_right_left")
    R, t = T_rl[:3, :3].copy(), T_rl[:3, 3].copy()
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(left.K, left.dist, right.K, right.dist, (left.width, left.height), R,
                                                t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
    E = geometry.skew(t) @ R
    return {"image_width": left.width, "image_height": left.height, "left_camera": left.name,
            "right_camera": right.name, "units": "m", "R": R, "T": t, "T_right_left": T_rl, "E": E,
            "F": np.linalg.inv(right.K).T @ E @ np.linalg.inv(left.K), "baseline_m": float(np.linalg.norm(t)),
            "R1": R1, "R2": R2, "P1": P1, "P2": P2, "Q": Q, "rms_px": 0.0, "n_pairs": 0}


def calibrate_stereo_pair(det_left, det_right, mono_left, mono_right, options=None):
    """Stereo calibration of two calibrated cameras from paired detections.

    det_left, det_right: :class:`DetectionSet` of the same pairs (entry i of both is pair i);
    mono_left, mono_right: their :class:`MonoCalibration`. Pairs where both cameras found the
    board, that both mono calibrations kept, and that share at least :data:`MIN_STEREO_POINTS`
    corners are used. Method in the module docstring. Returns :class:`StereoCalibration`;
    raises CameraError when fewer than ``options.min_views`` pairs remain.
    """
    import cv2
    options = options or CalibrationOptions()
    if len(det_left) != len(det_right):
        raise CameraError(f"{len(det_left)} left and {len(det_right)} right detections: pairs must align")
    if det_left.image_size != det_right.image_size:
        raise CameraError(f"left images are {det_left.image_size}, right images {det_right.image_size}: "
                          "stereoRectify needs one image size")
    kept_l = {n for n, u in zip(mono_left.view_names, mono_left.used) if u}
    kept_r = {n for n, u in zip(mono_right.view_names, mono_right.used) if u}
    names, obj, img_l, img_r = [], [], [], []
    for dl, dr in zip(det_left.detections, det_right.detections):
        if not (dl.found and dr.found and dl.name in kept_l and dr.name in kept_r):
            continue
        o, a, b = _common_corners(dl, dr)
        if len(o) >= MIN_STEREO_POINTS:
            names.append(f"{dl.name} + {dr.name}")
            obj.append(o)
            img_l.append(a)
            img_r.append(b)
    _check_min_views(len(names), options, f"stereo: {len(det_left)} pairs, board found in both images of {len(names)}")
    cam_l, cam_r = mono_left.camera, mono_right.camera
    flipped = []
    if det_left.board.kind == "chessboard":
        img_r, flipped_idx = align_chessboard_orderings(obj, img_l, img_r, cam_l.K, cam_l.dist, cam_r.K, cam_r.dist)
        flipped = [names[i] for i in flipped_idx]
    if options.optimize_target and mono_left.object_points is not None:
        obj = [mono_left.object_points if len(o) == len(mono_left.object_points) else o for o in obj]
    # the model flag must be passed even with fixed intrinsics: without CALIB_RATIONAL_MODEL
    # stereoCalibrate drops k4..k6 of an 8-coefficient model
    # with refined intrinsics, the radial terms of the camera that estimates more are freed in both
    k_coef = max(m.k_coefficients if m.k_coefficients is not None else options.k_coefficients
                 for m in (mono_left, mono_right))
    flags = (options.calibration_flags(k_coef)
             | (cv2.CALIB_USE_INTRINSIC_GUESS if options.refine_intrinsics else cv2.CALIB_FIX_INTRINSIC))
    used = np.ones(len(names), dtype=bool)
    rejected, rounds = [], []
    while True:
        idx = np.flatnonzero(used)
        try:
            rms, K1, D1, K2, D2, R, T, E, F, rvecs, tvecs, per_view = cv2.stereoCalibrateExtended(
                [np.asarray(obj[i], np.float32) for i in idx], [np.asarray(img_l[i], np.float32) for i in idx],
                [np.asarray(img_r[i], np.float32) for i in idx], cam_l.K, cam_l.dist, cam_r.K, cam_r.dist,
                det_left.image_size, None, None, flags=flags)
        except cv2.error as e:
            raise CameraError(f"cv2.stereoCalibrate failed on {len(idx)} pairs: {str(e).strip().splitlines()[-1]}") from None
        per_view = np.asarray(per_view).reshape(-1, 2)
        pair_rms = np.sqrt(np.mean(per_view ** 2, axis=1))
        rounds.append({"n_views": int(len(idx)), "rms_px": float(rms), "median_view_rms_px": float(np.median(pair_rms))})
        if options.reject_k is None or len(rounds) > options.max_rejection_rounds:
            break
        bad, bound = views_to_reject(pair_rms, options.reject_k)
        if not bad.any():
            break
        if len(idx) - bad.sum() < options.min_views:
            rounds[-1]["note"] = f"stopped: rejecting {int(bad.sum())} more would leave < {options.min_views} pairs"
            break
        for i, e in zip(idx[bad], pair_rms[bad]):
            rejected.append({"name": names[i], "rms_px": float(e), "threshold_px": bound, "round": len(rounds)})
        used[idx[bad]] = False
    n_dist = cam_l.dist.size
    left = replace(cam_l, K=K1, dist=np.asarray(D1).ravel()[:n_dist])
    right = replace(cam_r, K=K2, dist=np.asarray(D2).ravel()[:n_dist])
    T = np.asarray(T, dtype=np.float64).ravel()
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(left.K, left.dist, right.K, right.dist, det_left.image_size, R, T.reshape(3, 1),
                                                flags=cv2.CALIB_ZERO_DISPARITY, alpha=options.rectify_alpha)
    left = replace(left, R=R1, P=P1)
    right = replace(right, R=R2, P=P2)
    idx = np.flatnonzero(used)
    epi, dy = stereo_epipolar_errors([img_l[i] for i in idx], [img_r[i] for i in idx], left, right, F, R1, R2, P1, P2)
    counts = np.array([len(img_l[i]) for i in idx])
    splits = np.cumsum(counts)[:-1]
    epi_pair = np.full(len(names), np.nan)
    dy_pair = np.full(len(names), np.nan)
    epi_pair[idx] = [e.mean() for e in np.split(epi, splits)]
    dy_pair[idx] = [e.mean() for e in np.split(dy, splits)]
    per_pair = np.full((len(names), 2), np.nan)
    per_pair[idx] = per_view
    T_right_left = geometry.make_transform(geometry.nearest_rotation(R), T)
    T_left_board = [_pose(r, t) for r, t in zip(rvecs, tvecs)]
    cov, sigma = extrinsic_covariance([obj[i] for i in idx], [img_l[i] for i in idx], [img_r[i] for i in idx],
                                      left, right, geometry.invert_transform(T_right_left), T_left_board)
    return StereoCalibration(left=left, right=right, R=np.asarray(R), T=T, E=np.asarray(E), F=np.asarray(F), R1=R1,
                             R2=R2, P1=P1, P2=P2, Q=Q, rms=float(rms), pair_names=names, used=used,
                             per_pair_rms=per_pair, rejected=rejected, rounds=rounds, epipolar_px=epi,
                             rectified_dy_px=dy, epipolar_pair_px=epi_pair, rectified_dy_pair_px=dy_pair,
                             covariance=cov, sigma_px=sigma, n_points=int(counts.sum()), flipped=flipped,
                             options=options)


# --------------------------------------------------------------------------- detector choice
def _detector_boards(board, options):
    """The boards to detect with for ``options.detector`` (one, or classic and sb for "auto")."""
    det = options.detector
    if det is None:
        return [board]
    if board.kind != "chessboard":
        if det == "auto":
            return [board]
        raise CameraError(f"detector {det!r} applies to chessboards; a {board.kind} board has its own detector "
                          "(leave detector unset or 'auto')")
    if det == "auto":
        return [replace(board, detector="classic"), replace(board, detector="sb")]
    return [replace(board, detector=det)]


def _chosen_held_out(cal):
    """{view name: held-out MSE px²} of a calibration's chosen radial model."""
    sel = cal.model_selection or {}
    for c in sel.get("candidates", []):
        if c["k"] == sel.get("chosen"):
            return dict(zip(sel["view_names"], c["held_out_mse_px2"]))
    return {}


def select_detector(runs):
    """Choose between detectors by the held-out error of their calibrations.

    runs: list of (detector name, list of :class:`MonoCalibration` (one per camera, made with
    cross-validation) or None, error message or None). For each camera the views that every
    successful detector found are compared: a detector's score is the mean over the cameras
    of the mean held-out MSE (its chosen radial model) over those views. The lowest score wins,
    the first listed on a tie. Returns a dict: ``chosen``, ``reason``, ``candidates`` (per
    detector: ``detector``, ``n_found`` per camera, ``k_coefficients`` per camera,
    ``held_out_rms_px`` on the common views, or ``error``), ``n_common_views`` per camera.
    Raises CameraError when no detector gave a calibration.
    """
    ok = [(d, cals) for d, cals, err in runs if cals is not None]
    if not ok:
        raise CameraError("no detector gave a calibration: " + "; ".join(f"{d}: {err}" for d, _, err in runs))
    n_cams = len(ok[0][1])
    tables = [[_chosen_held_out(c) for c in cals] for _, cals in ok]
    common = []
    for j in range(n_cams):
        names = set.intersection(*(set(t[j]) for t in tables))
        common.append(sorted(names) if names else None)
    rows, scores = [], []
    for (d, cals), t in zip(ok, tables):
        per_cam = []
        for j in range(n_cams):
            names = common[j] if common[j] is not None else list(t[j])
            per_cam.append(float(np.mean([t[j][n] for n in names])) if names else np.inf)
        score = float(np.mean(per_cam))
        scores.append(score if np.isfinite(score) else np.inf)
        rows.append({"detector": d, "n_found": [len(c.view_names) for c in cals],
                     "k_coefficients": [c.k_coefficients for c in cals],
                     "held_out_rms_px": [float(np.sqrt(v)) for v in per_cam]})
    best = int(np.argmin(scores))
    rows += [{"detector": d, "error": err} for d, cals, err in runs if cals is None]
    listing = "; ".join(f"{r['detector']} " + (", ".join(f"{v:.4f}" for v in r["held_out_rms_px"]) if "error" not in r
                                              else f"failed ({r['error']})") for r in rows)
    n_common = [len(c) if c is not None else 0 for c in common]
    return {"chosen": ok[best][0], "candidates": rows, "n_common_views": n_common,
            "reason": f"detector {ok[best][0]}: the lower held-out RMS on the {'/'.join(map(str, n_common))} views "
                      f"both found (px, per camera: {listing})"}


def _detect_and_calibrate(views_per_camera, board, options, out_dir, names, workers, progress):
    """Detect and calibrate each camera with each candidate detector; returns (chosen boards' detections,
    monos, detector_selection or None)."""
    from pathlib import Path
    from .detect import detect_views
    boards = _detector_boards(board, options)
    auto = len(boards) > 1
    runs, found = [], []
    for b in boards:
        dets, monos, err = [], [], None
        for name, views in zip(names, views_per_camera):
            overlay = None
            if out_dir is not None:
                overlay = Path(out_dir) / "overlays" / name / (b.detector if auto else "")
            dets.append(detect_views(views, b, workers=workers, overlay_dir=overlay, progress=progress,
                                     desc=f"detect {name}" + (f" ({b.detector})" if auto else "")))
            if err is None:
                try:
                    monos.append(calibrate_mono(dets[-1], options, name=name, cross_validate=auto, workers=workers))
                except CameraError as e:
                    if not auto:
                        raise
                    err = str(e)
        runs.append((b.detector, None if err else monos, err))
        found.append((dets, monos))
    if not auto:
        return found[0][0], found[0][1], None
    choice = select_detector(runs)
    k = [b.detector for b in boards].index(choice["chosen"])
    return found[k][0], found[k][1], choice


# --------------------------------------------------------------------------- from images to files
@dataclass
class CameraCalibrationResult:
    """What :func:`calibrate_camera` found and wrote: ``calibration`` (:class:`MonoCalibration`),
    ``detections`` (:class:`DetectionSet`), ``files`` (name → path), ``detector_selection``
    (:func:`select_detector`'s dict with ``detector="auto"``, else None)."""

    calibration: MonoCalibration
    detections: object
    files: dict
    detector_selection: dict = None

    def summary(self):
        """Lines for the command line."""
        return "\n".join(_mono_summary(self.calibration, self.detections)
                         + ([f"  {self.detector_selection['reason']}"] if self.detector_selection else [])
                         + [f"  warning: {w}" for w in self.detections.warnings + self.calibration.warnings]
                         + [f"wrote {p}" for p in self.files.values()])


@dataclass
class StereoCalibrationResult:
    """What :func:`calibrate_stereo` found and wrote: ``left``/``right`` (:class:`MonoCalibration`),
    ``stereo`` (:class:`StereoCalibration`), their detections, the unmatched image names,
    ``files`` (name → path) and ``detector_selection`` (as in :class:`CameraCalibrationResult`)."""

    left: MonoCalibration
    right: MonoCalibration
    stereo: StereoCalibration
    detections_left: object
    detections_right: object
    unmatched_left: list
    unmatched_right: list
    files: dict
    detector_selection: dict = None

    def summary(self):
        """Lines for the command line."""
        st = self.stereo
        lines = (_mono_summary(self.left, self.detections_left, st.left, st.options.refine_intrinsics)
                 + _mono_summary(self.right, self.detections_right, st.right, st.options.refine_intrinsics)
                 + ([f"  {self.detector_selection['reason']}"] if self.detector_selection else [])
                 + [f"stereo: {int(st.used.sum())}/{len(st.pair_names)} pairs, RMS {st.rms:.4f} px, baseline "
                    f"{st.baseline * 1e3:.4f} mm (σ {np.sqrt(np.trace(st.covariance[:3, :3])) * 1e3:.4f} mm); epipolar "
                    f"{st.epipolar_px.mean():.4f} ± {st.epipolar_px.std():.4f} px before rectification, |Δy| "
                    f"{st.rectified_dy_px.mean():.4f} ± {st.rectified_dy_px.std():.4f} px after"])
        for side, names in (("left", self.unmatched_left), ("right", self.unmatched_right)):
            if names:
                lines.append(f"  unmatched {side} ({len(names)}): {', '.join(names[:10])}{' …' if len(names) > 10 else ''}")
        lines += [f"  warning: {w}" for w in self.detections_left.warnings + self.detections_right.warnings
                  + self.left.warnings + self.right.warnings]
        lines += [f"  rejected pair {r['name']} (RMS {r['rms_px']:.3f} px)" for r in st.rejected]
        return "\n".join(lines + [f"wrote {p}" for p in self.files.values()])


def _mono_summary(cal, det, camera=None, refined=False):
    """Two lines: the camera's figures (principal point with its σ) and why its radial terms."""
    K = (camera or cal.camera).K
    sx, sy = cal.principal_point_sigma
    rej = f", rejected {', '.join(r['name'] for r in cal.rejected)}" if cal.rejected else ""
    first = (f"{cal.camera.name}: board in {len(cal.view_names)}/{len(det)} images, {int(cal.used.sum())} used{rej}; "
             f"mono RMS {cal.rms:.4f} px; {'stereo-refined ' if refined else ''}"
             f"fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} (mono σ cx {sx:.2f} cy {sy:.2f} px)")
    sel = cal.model_selection
    why = sel["reason"] if sel else f"k_coefficients = {cal.k_coefficients}: fixed by option"
    k = cal.k_coefficients
    terms = ", ".join(f"{n} {cal.camera.dist[j]:.4g}" for n, j in
                      zip(("k1", "k2", "k3", "k4", "k5", "k6"), RADIAL_INDEX[cal.options.model][:k])) or "none"
    return [first, f"  {cal.camera.name}: radial terms {terms}; {why}"]


def _check_camera_names(names):
    """Camera names become file names (``{name}.yaml``, ``overlays/{name}/``): each must be a
    plain name (:func:`pipelines.io.base.is_plain_name`), never a path."""
    from ..io.base import is_plain_name
    for n in names:
        if not is_plain_name(n):
            raise CameraError(f"camera name: expected a plain name (letters, digits, '_', '.', '-'; not a path, "
                              f"not '.' or '..'), got {n!r}")


def _check_step_left_enough(step, n, options, what="image"):
    """CameraError when taking every ``step``-th image left fewer than ``options.min_views``."""
    if step > 1 and n < options.min_views:
        raise CameraError(f"step {step}: every {step}th {what} leaves {n} {what}(s), a calibration needs at least "
                          f"{options.min_views} (use a smaller --step)")


class _OverlayStaging:
    """Overlay images are drawn during detection, before anyone knows whether the calibration
    will succeed: they go to a temporary folder (``folder``, None when ``out_dir`` is None) and
    :meth:`publish` moves them to ``out_dir/overlays`` once everything else is written; on a
    failure the temporary folder is removed and ``out_dir`` gets no overlays."""

    def __init__(self, out_dir):
        self.out_dir = out_dir
        self.folder = None

    def __enter__(self):
        import tempfile
        if self.out_dir is not None:
            self.folder = tempfile.mkdtemp(prefix="ambfpp-overlays-")
        return self

    def publish(self, detection_sets):
        import os
        import shutil
        from pathlib import Path
        src, dst = Path(self.folder) / "overlays", Path(self.out_dir) / "overlays"
        for f in sorted(src.rglob("*")) if src.is_dir() else []:
            if f.is_file():
                target = dst / f.relative_to(src)
                target.parent.mkdir(parents=True, exist_ok=True)
                try:
                    os.replace(f, target)
                except OSError:                       # another file system: copy
                    shutil.copyfile(f, target)
        for d in detection_sets:
            if d.overlay_dir is not None:
                d.overlay_dir = dst / Path(d.overlay_dir).relative_to(src)

    def __exit__(self, *exc):
        import shutil
        if self.folder is not None:
            shutil.rmtree(self.folder, ignore_errors=True)
        return False


def _board(board):
    from .board import Board, read_board_yaml
    return board if isinstance(board, Board) else read_board_yaml(board)


def calibrate_camera(images, board, options=None, out_dir=None, topic=None, name="camera", workers=2,
                     progress=True, step=1):
    """Calibrate one camera from images of a board and write the results.

    images: a folder of images, a ROS 1 ``.bag`` (with ``topic``, or its only image topic),
    image paths, or arrays. board: a :class:`Board` or a board YAML path. options:
    :class:`CalibrationOptions` (``detector="auto"``: detect with both chessboard detectors and
    keep the one :func:`select_detector` prefers). out_dir: where to write ``{name}.yaml``
    (ROS camera_calibration: R = I, P = [K | 0]), ``report.md``, ``report.json``,
    ``per_view_errors.png`` and ``overlays/{name}/*.jpg`` (``overlays/{name}/{detector}/`` with
    ``detector="auto"``); None writes nothing, and overlays are moved into ``out_dir`` only once
    everything else is written (a refused calibration leaves none). name: a plain name (it
    becomes a file name). step: use every step-th image (folder, list or bag message), a whole
    number ≥ 1. Views that repeat an earlier one are left out with a warning; too few distinct
    views, or boards in fewer than :data:`MIN_ORIENTATIONS` orientations, raise CameraError.
    Returns :class:`CameraCalibrationResult`.
    """
    from pathlib import Path
    from ..io import write_camera_yaml
    from .report import write_calibration_report
    from .sources import check_step, resolve_views
    _check_camera_names([name])
    check_step(step)
    board = _board(board)
    options = options or CalibrationOptions()
    views = resolve_views(images, topic=topic, step=step)
    _check_step_left_enough(step, len(views), options)
    with _OverlayStaging(out_dir) as staging:
        dets, cals, choice = _detect_and_calibrate([views], board, options, staging.folder, [name], workers, progress)
        det, cal = dets[0], cals[0]
        files = {}
        if out_dir is not None:
            out = Path(out_dir)
            files["camera_yaml"] = write_camera_yaml(out / f"{name}.yaml", cal.camera)
            files.update(write_calibration_report(out, [cal], [det], board=det.board, options=options,
                                                  warnings=det.warnings + cal.warnings, detector_selection=choice))
            staging.publish(dets)
    return CameraCalibrationResult(calibration=cal, detections=det, files=files, detector_selection=choice)


def calibrate_stereo(left, right=None, board=None, options=None, out_dir=None, left_topic=None, right_topic=None,
                     names=("left", "right"), max_dt=0.005, workers=2, progress=True, step=1):
    """Calibrate a stereo camera (mono each, then stereo and rectification) and write the results.

    left, right: two folders (pairs matched by name, see :mod:`pipelines.camera.sources`), or
    ``left`` a ROS 1 ``.bag`` with ``left_topic``/``right_topic`` (pairs matched by header stamp
    within ``max_dt`` s) and ``right`` None, or two equal-length sequences of arrays/paths.
    board: :class:`Board` or board YAML path. options: :class:`CalibrationOptions`
    (``detector="auto"``: one detector for both cameras, by the mean of their held-out errors).
    out_dir: where to write ``{left}.yaml`` and ``{right}.yaml`` (ROS camera_calibration with
    R1/P1 and R2/P2), ``stereo.yaml``, ``T_{left}_{right}.yaml`` (transform YAML of the right
    camera in the left frame, with its covariance), ``report.md``, ``report.json``,
    ``per_view_errors.png`` and overlays; None writes nothing. Unmatched images are warned
    about and listed in the report. Returns :class:`StereoCalibrationResult`.
    """
    from .detect import CameraWarning
    from .sources import check_step, resolve_stereo_views
    if board is None:
        raise CameraError("calibrate_stereo: a board (Board or board YAML) is required")
    names = tuple(names)
    _check_camera_names(names)
    if len(names) != 2 or names[0] == names[1]:
        raise CameraError(f"calibrate_stereo: names must be two different camera names, got {names!r}")
    check_step(step)
    board = _board(board)
    options = options or CalibrationOptions()
    pairs = resolve_stereo_views(left, right, left_topic=left_topic, right_topic=right_topic, max_dt=max_dt, step=step)
    _check_step_left_enough(step, len(pairs), options, "pair")
    for side, unmatched in (("left", pairs.unmatched_left), ("right", pairs.unmatched_right)):
        if unmatched:
            warnings.warn(f"{len(unmatched)} {side} image(s) without a partner: {', '.join(unmatched[:10])}",
                          CameraWarning, stacklevel=2)
    with _OverlayStaging(out_dir) as staging:
        return _calibrate_stereo_files(pairs, board, options, out_dir, staging, names, workers, progress)


def _calibrate_stereo_files(pairs, board, options, out_dir, staging, names, workers, progress):
    """The part of :func:`calibrate_stereo` after the views are known: detect, calibrate, write."""
    from pathlib import Path
    from ..io import TransformRecord, write_camera_yaml, write_transform_yaml
    from .report import write_calibration_report, write_stereo_yaml
    dets, monos, choice = _detect_and_calibrate([pairs.left, pairs.right], board, options, staging.folder,
                                                list(names), workers, progress)
    st = calibrate_stereo_pair(dets[0], dets[1], monos[0], monos[1], options)
    files = {}
    if out_dir is not None:
        out = Path(out_dir)
        files["left_yaml"] = write_camera_yaml(out / f"{names[0]}.yaml", st.left)
        files["right_yaml"] = write_camera_yaml(out / f"{names[1]}.yaml", st.right)
        files["stereo_yaml"] = write_stereo_yaml(out / "stereo.yaml", st, monos)
        record = TransformRecord(
            matrix=st.T_left_right, parent=names[0], child=names[1],
            method="cv2.stereoCalibrate " + ("(intrinsics refined)" if options.refine_intrinsics else "(CALIB_FIX_INTRINSIC)"),
            n_samples=int(st.used.sum()), covariance=st.covariance,
            residuals={"stereo_rms_px": st.rms, "epipolar_mean_px": float(st.epipolar_px.mean()),
                       "epipolar_std_px": float(st.epipolar_px.std()), "rectified_dy_mean_px": float(st.rectified_dy_px.mean()),
                       "rectified_dy_std_px": float(st.rectified_dy_px.std()), "sigma_px": st.sigma_px},
            extra={"baseline_m": st.baseline, "n_points": st.n_points,
                   "covariance_note": "conditional on the intrinsics; board poses marginalised"})
        files["extrinsics_yaml"] = write_transform_yaml(out / f"T_{names[0]}_{names[1]}.yaml", record)
        files.update(write_calibration_report(
            out, monos, dets, stereo=st, unmatched={"left": pairs.unmatched_left, "right": pairs.unmatched_right},
            board=dets[0].board, options=options,
            warnings=dets[0].warnings + dets[1].warnings + monos[0].warnings + monos[1].warnings,
            detector_selection=choice))
        staging.publish(dets)
    return StereoCalibrationResult(left=monos[0], right=monos[1], stereo=st, detections_left=dets[0],
                                   detections_right=dets[1], unmatched_left=pairs.unmatched_left,
                                   unmatched_right=pairs.unmatched_right, files=files, detector_selection=choice)
