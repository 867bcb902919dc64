"""Pivot calibration: the tip of a tracked pointer from poses taken while it pivots about a
fixed point.

Input: poses ``T_tracker_tool`` (N, 4, 4), metres. While the tip rests in a divot, every pose
maps the same tool-frame point (the tip offset ``p_tip``) to the same tracker-frame point (the
pivot ``p_pivot``)::

    R_i p_tip + t_i = p_pivot        for every pose i

Four estimators:

* ``robust`` (the default) — needs no threshold. A least-median-of-squares start (Rousseeuw,
  JASA 79(388), 1984) over minimal samples of 3 poses, then reweighted least squares with an
  inlier scale estimated from the data: the per-pose distances of inliers are ``σ·χ₃`` (3-D
  norms of isotropic Gaussian errors with σ per coordinate, chi with 3 degrees of freedom),
  σ̂ comes from the median of the inlier distances (consistent for the χ₃ law truncated at the
  threshold), the inliers are the poses within ``k·σ̂`` with ``k² = χ²₃ quantile`` (default
  0.975, k = 3.06: the cut-off of Rousseeuw and van Zomeren for robust distances, JASA 85(411),
  1990), and fit, scale and set are iterated until the set is stable. See
  :func:`_pivot_robust`. A given ``threshold_mm`` overrides ``k·σ̂``.
* ``algebraic`` — one-step linear least squares over x = [p_tip; p_pivot] (6,):
  stack ``[R_i  −I] x = −t_i`` (3N × 6) and solve it (Yaniv, "Which pivot calibration?",
  SPIE Medical Imaging 2015, §2.1.2).
* ``sphere`` — the tool origins t_i lie on a sphere about the pivot: fit the sphere
  geometrically (centre = pivot), then ``p_tip = mean_i R_iᵀ (p_pivot − t_i)`` (Yaniv §2.1.1).
* ``ransac`` — seeded RANSAC (Fischler and Bolles, CACM 24(6), 1981) over minimal samples of
  poses with the algebraic solver, inliers by per-pose distance within a fixed threshold
  (default 4 mm, as scikit-surgerycalibration), then algebraic least squares on the inliers.

Figures every result reports (metres), each computed twice and named for its set: over the
**inliers** (the poses the final fit used: all poses for 'algebraic' and 'sphere') and over
**all poses** (outliers included). With the per-pose distance ``d_i = ‖R_i p_tip + t_i − p_pivot‖``:
``rms_coord`` = sqrt(Σ d_i² / (3 n)), the RMS over all 3n coordinates (the "residual error"
scikit-surgerycalibration reports for each of its methods); ``rms_distance`` =
sqrt(Σ d_i² / n) = √3 · rms_coord; ``mean_distance`` and ``max_distance``.

Plausibility: a result whose RMS distance over all poses exceeds
:data:`PLAUSIBLE_RMS_DISTANCE_MM` (5 mm) does not come from a tool pivoting about a fixed point
(or the tip slipped); it carries a warning that says so (``PivotResult.warnings``, the record's
``extra['warnings']``, the summary). So does a robust or RANSAC fit that keeps fewer than half
of the poses.

Validation (raises :class:`CalibrationError`): fewer than :data:`MIN_POSES` = 4 poses (three
poses already fix the 6 unknowns algebraically; the fourth leaves 3N − 6 = 6 degrees of freedom
to estimate the noise) — 5 for the sphere method (4 non-coplanar origins fix the sphere, one more
estimates the noise) — NaN/inf, shapes other than (N, 4, 4), non-rigid matrices, a rotation
spread below ``min_spread_deg`` (default 15°) and rotations about a single axis (rank < 6).
The rotation spread is the largest angle between any pose's rotation and the mean rotation
(chordal quaternion mean, :func:`pipelines.geometry.average_quaternions`); a pivoting motion of
± 20° gives a spread of about 20°.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..errors import CalibrationError, GeometryError

METHODS = ("robust", "algebraic", "sphere", "ransac")
#: the method of :func:`pivot_calibration` and of ``ambfpp calibrate pivot`` unless told otherwise
DEFAULT_METHOD = "robust"
#: fewest poses accepted (see the module docstring)
MIN_POSES = 4
#: RANSAC inlier threshold on the per-pose distance, mm (scikit-surgerycalibration's default)
DEFAULT_THRESHOLD_MM = 4.0
#: robust method: inliers lie within k·σ̂ with k² the χ²₃ quantile of this probability
DEFAULT_INLIER_QUANTILE = 0.975
#: robust method: smallest noise σ it estimates, m (noise-free poses would give a zero threshold)
MIN_SIGMA_M = 1e-7
#: RMS per-pose distance over all poses (mm) above which the poses do not look like a pivoting motion
PLAUSIBLE_RMS_DISTANCE_MM = 5.0
#: relative singular value of the algebraic system below which it counts as rank-deficient
RANK_TOL = 1e-6


def _stats(d):
    """(rms_coord, rms_distance, mean_distance, max_distance) of per-pose distances d (m)."""
    return (float(np.sqrt(np.sum(d ** 2) / (3 * d.size))), float(np.sqrt(np.mean(d ** 2))), float(d.mean()),
            float(d.max()))


@dataclass
class PivotResult:
    """Result of :func:`pivot_calibration` (all lengths in metres).

    tip_offset (3,): the tip in the tool frame. pivot_point (3,): the pivot in the tracker frame.
    method: one of :data:`METHODS`. distances (N,): per-pose distance
    ‖R_i p_tip + t_i − p_pivot‖ for every input pose, outliers included. inliers (N,) bool:
    the poses the final fit used (all True for 'algebraic' and 'sphere').
    Residual figures, each named for the poses it covers (see the module docstring):
    ``rms_coord_inliers``, ``rms_distance_inliers``, ``mean_distance_inliers``,
    ``max_distance_inliers`` over the inliers; ``rms_coord_all``, ``rms_distance_all``,
    ``mean_distance_all``, ``max_distance_all`` over all N poses.
    covariance (6, 6): over [p_tip; p_pivot] in m². sigma: the estimated noise σ per coordinate
    (m) behind it. rotation_spread_deg: largest angle between an inlier pose's rotation and their
    mean rotation. condition: condition number of the algebraic system over the inliers.
    settings: the method's parameters (threshold, seed, iterations, estimated scale).
    warnings: sentences about a result that looks implausible (see the module docstring).
    """

    tip_offset: np.ndarray
    pivot_point: np.ndarray
    method: str
    distances: np.ndarray
    inliers: np.ndarray
    covariance: np.ndarray
    sigma: float
    rotation_spread_deg: float
    condition: float
    settings: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    rms_coord_inliers: float = field(init=False)
    rms_distance_inliers: float = field(init=False)
    mean_distance_inliers: float = field(init=False)
    max_distance_inliers: float = field(init=False)
    rms_coord_all: float = field(init=False)
    rms_distance_all: float = field(init=False)
    mean_distance_all: float = field(init=False)
    max_distance_all: float = field(init=False)

    def __post_init__(self):
        (self.rms_coord_inliers, self.rms_distance_inliers, self.mean_distance_inliers,
         self.max_distance_inliers) = _stats(self.distances[self.inliers])
        (self.rms_coord_all, self.rms_distance_all, self.mean_distance_all,
         self.max_distance_all) = _stats(self.distances)

    @property
    def n_poses(self):
        return int(self.distances.size)

    @property
    def n_inliers(self):
        return int(np.count_nonzero(self.inliers))

    @property
    def tip_covariance(self):
        """3×3 covariance of the tip offset (tool frame), m²."""
        return self.covariance[:3, :3]

    @property
    def pivot_covariance(self):
        """3×3 covariance of the pivot point (tracker frame), m²."""
        return self.covariance[3:, 3:]

    def residuals(self):
        """The residual figures (m) as the record stores them: ``inliers_*`` over the poses the fit
        used, ``all_poses_*`` over every input pose."""
        return {"inliers_rms_coord_m": self.rms_coord_inliers, "inliers_rms_distance_m": self.rms_distance_inliers,
                "inliers_mean_distance_m": self.mean_distance_inliers,
                "inliers_max_distance_m": self.max_distance_inliers,
                "all_poses_rms_coord_m": self.rms_coord_all, "all_poses_rms_distance_m": self.rms_distance_all,
                "all_poses_mean_distance_m": self.mean_distance_all, "all_poses_max_distance_m": self.max_distance_all}

    def to_record(self, tool_frame="tool", tip_frame="tip", skipped_lines=0):
        """The tip as a transform record ``T_tool_tip`` (identity rotation, tip translation).

        Only the translation is estimated: the covariance holds the tip's 3×3 covariance in its
        translation block and zeros in the rotation block (``extra['rotation_estimated']`` is
        False). Residuals: :meth:`residuals` (``rms_coord`` = RMS over 3n coordinates, n the
        inliers or all poses as the key says). ``skipped_lines``: lines the pose reader left out,
        kept for the record. ``extra['warnings']``: :attr:`warnings`.
        """
        from ..io import TransformRecord
        cov = np.zeros((6, 6))
        cov[:3, :3] = self.tip_covariance
        outliers = np.flatnonzero(~self.inliers)
        extra = {
            "rotation_estimated": False,
            "covariance_note": "translation block: tip covariance (m^2); the rotation is not estimated "
                               "(identity), so its block is zero",
            "residuals_note": f"inliers_*: over the {self.n_inliers} inlier poses the fit used; all_poses_*: over "
                              f"all {self.n_poses} poses; rms_coord = RMS over 3n coordinates, rms_distance = RMS "
                              "of the per-pose distances",
            "pivot_point_tracker_m": self.pivot_point,
            "pivot_covariance_tracker_m2": self.pivot_covariance,
            "tip_pivot_covariance_m2": self.covariance,
            "noise_sigma_m": self.sigma,
            "rotation_spread_deg": self.rotation_spread_deg,
            "condition": self.condition,
            "n_poses": self.n_poses,
            "n_inliers": self.n_inliers,
            "outlier_indices": outliers,
            "skipped_lines": int(skipped_lines),
            "warnings": list(self.warnings),
        }
        if self.settings:
            extra["settings"] = self.settings
        return TransformRecord(
            matrix=geometry.make_transform(None, self.tip_offset), parent=tool_frame, child=tip_frame,
            method=f"pivot_{self.method}", n_samples=self.n_inliers, transform_type="rigid",
            residuals=self.residuals(), covariance=cov, extra=extra)

    def summary(self):
        """A few lines for a person, in millimetres."""
        mm = 1e3
        tip_sd = np.sqrt(np.diag(self.tip_covariance)) * mm
        piv_sd = np.sqrt(np.diag(self.pivot_covariance)) * mm
        lines = [
            f"pivot calibration ({self.method}): {self.n_inliers} of {self.n_poses} poses used (inliers), "
            f"rotation spread {self.rotation_spread_deg:.1f}°",
            "tip offset (tool frame):     " + _fmt_mm(self.tip_offset) + "  ± " + _fmt_mm(tip_sd / mm) + " (1σ)",
            "pivot point (tracker frame): " + _fmt_mm(self.pivot_point) + "  ± " + _fmt_mm(piv_sd / mm) + " (1σ)",
            f"residual over the {self.n_inliers} inliers: RMS per coordinate {self.rms_coord_inliers * mm:.4f} mm, "
            f"RMS distance {self.rms_distance_inliers * mm:.4f} mm, mean {self.mean_distance_inliers * mm:.4f} mm, "
            f"max {self.max_distance_inliers * mm:.4f} mm",
            f"residual over all {self.n_poses} poses: RMS per coordinate {self.rms_coord_all * mm:.4f} mm, "
            f"RMS distance {self.rms_distance_all * mm:.4f} mm, mean {self.mean_distance_all * mm:.4f} mm, "
            f"max {self.max_distance_all * mm:.4f} mm",
        ]
        thr = self.settings.get("threshold_m")
        if self.method == "robust":
            src = "given" if self.settings.get("threshold_given") else (
                f"{self.settings['k']:.2f}·σ̂, σ̂ = {self.settings['sigma_scale_m'] * mm:.4f} mm per coordinate "
                f"from the data, χ²₃ quantile {self.settings['inlier_quantile']:g}")
            lines.append(f"inlier threshold {thr * mm:.4f} mm ({src})")
        elif thr is not None:
            lines.append(f"inlier threshold {thr * mm:.4f} mm (fixed)")
        if self.n_inliers < self.n_poses:
            lines.append(f"outliers: {self.n_poses - self.n_inliers} poses, largest distance "
                         f"{self.max_distance_all * mm:.3f} mm")
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _fmt_mm(v):
    return "(" + ", ".join(f"{x * 1e3:.4f}" for x in v) + ") mm"


@dataclass
class PivotPoses:
    """Poses read by :func:`read_pivot_poses`: ``T`` (N, 4, 4) T_tracker_tool in metres, ``times`` (N,)
    seconds, ``skipped`` a list of (line number, reason) of the lines left out, ``n_hidden`` the
    lines stamped 0 (tool not visible), left out too."""

    T: np.ndarray
    times: np.ndarray
    skipped: list
    n_hidden: int = 0

    @property
    def n_skipped(self):
        return len(self.skipped)


def read_pivot_poses(path):
    """Read pivot poses from a TUM file (``t tx ty tz qx qy qz qw``, metres), leniently.

    Lines that are not valid poses are left out and reported (``read_tum(skip_invalid=True)``);
    lines stamped 0 are "tool not visible" (the toolkit's one stamp-0 rule, :mod:`pipelines.io.tum`)
    and are left out and counted. Returns :class:`PivotPoses`; raises FileFormatError when no line
    holds a pose.
    """
    from ..io import read_tum
    traj = read_tum(path, skip_invalid=True)
    return PivotPoses(T=traj.T, times=traj.times, skipped=list(traj.skipped), n_hidden=int(traj.n_hidden))


# --------------------------------------------------------------------------- validation
def _check_poses(T_tracker_tool):
    """Return (R (N,3,3), t (N,3)) of validated rigid poses, or raise CalibrationError."""
    try:
        T = np.asarray(T_tracker_tool, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError("pivot calibration: poses must be a numeric (N, 4, 4) array") from None
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise CalibrationError(f"pivot calibration: expected poses of shape (N, 4, 4), got {T.shape}")
    if len(T) < MIN_POSES:
        raise CalibrationError(f"pivot calibration needs at least {MIN_POSES} poses, got {len(T)}")
    bad = np.flatnonzero(~np.isfinite(T).all(axis=(1, 2)))
    if bad.size:
        raise CalibrationError(f"pivot calibration: NaN or infinity in pose(s) {bad[:10].tolist()}")
    try:
        T = geometry.check_transform(T, name="T_tracker_tool")
    except GeometryError:
        for i, Ti in enumerate(T):
            try:
                geometry.check_transform(Ti, name=f"T_tracker_tool[{i}]")
            except GeometryError as e:
                raise CalibrationError(f"pivot calibration: {e}") from None
        raise
    return T[:, :3, :3], T[:, :3, 3]


def rotation_spread_deg(R):
    """Largest angle (degrees) between any rotation of R (N, 3, 3) and their mean rotation
    (the chordal quaternion mean of Markley et al. 2007)."""
    R = geometry.check_rotation(R)
    mean = geometry.quat_to_matrix(geometry.average_quaternions(geometry.matrix_to_quat(R)))
    return float(np.degrees(geometry.rotation_angle(mean.T @ R).max()))


def _check_spread(R, min_spread_deg, what="poses"):
    spread = rotation_spread_deg(R)
    if spread < min_spread_deg:
        raise CalibrationError(
            f"pivot calibration: rotation spread {spread:.1f}° < {min_spread_deg:g}° over {len(R)} {what} "
            "(largest angle from the mean rotation); pivot the tool further about the tip")
    return spread


# --------------------------------------------------------------------------- algebraic core
@dataclass
class _Lsq:
    x: np.ndarray          # (6,) [tip; pivot]
    covariance: np.ndarray  # (6, 6)
    sigma: float
    condition: float


def _algebraic_system(R, t):
    """A (3N, 6) = rows [R_i  −I] and b (3N,) = −t_i."""
    n = len(R)
    A = np.concatenate([R, np.broadcast_to(-np.eye(3), (n, 3, 3))], axis=2).reshape(3 * n, 6)
    return A, -t.reshape(3 * n)


def _solve_algebraic(R, t, raise_on_rank=True):
    """Least squares of the stacked pivot equations; None if rank-deficient and not raising."""
    A, b = _algebraic_system(R, t)
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    if s[-1] < RANK_TOL * s[0]:
        if not raise_on_rank:
            return None
        raise CalibrationError(
            f"pivot calibration: the pivot equations are rank-deficient (smallest/largest singular value "
            f"{s[-1] / s[0]:.2e}); the rotations turn about a single axis, so the tip along it is not determined")
    x = Vt.T @ ((U.T @ b) / s)
    r = A @ x - b
    dof = A.shape[0] - 6
    sigma2 = float(r @ r / dof) if dof > 0 else 0.0
    cov = (Vt.T / s ** 2) @ Vt * sigma2
    return _Lsq(x=x, covariance=cov, sigma=float(np.sqrt(sigma2)), condition=float(s[0] / s[-1]))


def _distances(R, t, tip, pivot):
    return np.linalg.norm(np.einsum("nij,j->ni", R, tip) + t - pivot, axis=1)


def _pivot_algebraic(R, t, spread):
    """Algebraic one-step pivot calibration (Yaniv 2015, §2.1.2) on validated poses.

    R (N, 3, 3), t (N, 3) metres. Solves ``[R_i −I] [p_tip; p_pivot] = −t_i`` by SVD least squares.
    Covariance σ²(AᵀA)⁻¹ with σ² = ‖A x − b‖² / (3N − 6): exact for independent, equal-variance
    noise on the translations. Returns a :class:`PivotResult`.
    """
    sol = _solve_algebraic(R, t)
    return _result(R, t, sol, "algebraic", np.ones(len(R), bool), spread)


def _result(R, t, sol, method, inliers, spread, settings=None):
    tip, pivot = sol.x[:3], sol.x[3:]
    return PivotResult(tip_offset=tip.copy(), pivot_point=pivot.copy(), method=method,
                       distances=_distances(R, t, tip, pivot), inliers=inliers, covariance=sol.covariance,
                       sigma=sol.sigma, rotation_spread_deg=spread, condition=sol.condition,
                       settings=settings or {})


# --------------------------------------------------------------------------- sphere fit
def _fit_sphere(points):
    """Geometric least-squares sphere through points (N, 3): returns (centre, radius, J, residuals).

    Start: the linear (Kåsa) fit ‖p − m‖² = 2 c·(p − m) + k on centred points; then Gauss-Newton
    / Levenberg-Marquardt on the distances r_i = ‖p_i − c‖ − ρ (scipy least_squares, analytic
    Jacobian). J (N, 4) is the Jacobian of the residuals w.r.t. [c, ρ] at the solution.
    """
    from scipy.optimize import least_squares

    m = points.mean(axis=0)
    q = points - m
    M = np.column_stack([2 * q, np.ones(len(q))])
    s = np.linalg.svd(M, compute_uv=False)
    if s[-1] < 1e-9 * s[0]:
        raise CalibrationError("pivot calibration (sphere): the tool origins are coplanar; no unique sphere")
    sol = np.linalg.lstsq(M, np.sum(q ** 2, axis=1), rcond=None)[0]
    c0 = sol[:3]
    rho0 = np.sqrt(max(sol[3] + c0 @ c0, 0.0))

    def residuals(p):
        return np.linalg.norm(q - p[:3], axis=1) - p[3]

    def jac(p):
        d = q - p[:3]
        u = d / np.linalg.norm(d, axis=1, keepdims=True)
        return np.column_stack([-u, -np.ones(len(q))])

    fit = least_squares(residuals, np.r_[c0, rho0], jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return fit.x[:3] + m, float(fit.x[3]), jac(fit.x), residuals(fit.x)


def _pivot_sphere(R, t, spread):
    """Sphere-fitting pivot calibration (Yaniv 2015, §2.1.1) on validated poses.

    R (N, 3, 3), t (N, 3) metres. The pivot is the centre of the geometric least-squares sphere
    through the tool origins t_i (distances ‖t_i − c‖ − ρ, as scikit-surgerycalibration's
    ``fit_sphere_least_squares``); the tip is ``mean_i R_iᵀ (p_pivot − t_i)``.

    Covariance: the method's own first-order propagation (not the algebraic covariance), for two
    independent noise sources.
    (1) Translation noise, independent and isotropic, σ² per coordinate, on the tool origins
    t_i; σ² is estimated from the sphere residuals, Σ r_i² / (N − 4). The sphere parameters move
    by dθ = −(JᵀJ)⁻¹ J_jᵀ u_jᵀ dt_j (Gauss-Newton linearisation, u_j the unit vector from the
    centre to t_j) and the tip by dp = M dc − R_jᵀ dt_j / N with M = mean R_iᵀ; this part is
    σ² Σ_j G_j G_jᵀ with G_j = ∂[p; c]/∂t_j (6 × 3).
    (2) Rotation noise, which leaves the sphere (fitted to translations only) untouched and moves
    only the per-pose tips v_i = R_iᵀ (c − t_i): its part of the tip covariance is
    (S_v − σ² I)₊ / N, with S_v the sample covariance of the v_i and (·)₊ clipping negative
    eigenvalues (the scatter that translation noise does not explain).
    """
    n = len(t)
    if n < MIN_POSES + 1:
        raise CalibrationError(f"pivot calibration (sphere) needs at least {MIN_POSES + 1} poses (4 fix the sphere, "
                               f"one more estimates the noise), got {n}")
    centre, _, J, res = _fit_sphere(t)
    sigma2 = float(res @ res / (n - 4))
    u = -J[:, :3]                                            # (N, 3) unit vectors centre → t_i
    H = np.linalg.inv(J.T @ J)                                # (4, 4)
    dtheta = -np.einsum("ab,nb,nj->naj", H, J, u)             # (N, 4, 3): ∂θ/∂t_n
    dc = dtheta[:, :3, :]                                     # (N, 3, 3)
    Mbar = np.mean(np.swapaxes(R, 1, 2), axis=0)
    dp = np.einsum("ij,njk->nik", Mbar, dc) - np.swapaxes(R, 1, 2) / n
    G = np.concatenate([dp, dc], axis=1)                      # (N, 6, 3)
    cov = sigma2 * np.einsum("nik,njk->ij", G, G)
    v = np.einsum("nji,nj->ni", R, centre - t)
    w, V = np.linalg.eigh(np.cov(v.T) - sigma2 * np.eye(3))
    cov[:3, :3] += (V * np.clip(w, 0.0, None)) @ V.T / n
    A, _ = _algebraic_system(R, t)
    s = np.linalg.svd(A, compute_uv=False)
    sol = _Lsq(x=np.r_[v.mean(axis=0), centre], covariance=cov, sigma=float(np.sqrt(sigma2)), condition=float(s[0] / s[-1]))
    return _result(R, t, sol, "sphere", np.ones(n, bool), spread)


# --------------------------------------------------------------------------- RANSAC
def _pivot_ransac(R, t, threshold_m, seed=0, n_iterations=200, sample_size=3, min_spread_deg=15.0,
                  max_refits=20):
    """RANSAC pivot calibration (Fischler and Bolles 1981) on validated poses.

    R (N, 3, 3), t (N, 3) metres; threshold_m: inlier threshold on the per-pose distance
    ‖R_i p_tip + t_i − p_pivot‖ (m). ``n_iterations`` minimal samples of ``sample_size`` poses
    (3 is the minimum: two poses leave the system at rank 5) are drawn with
    ``numpy.random.default_rng(seed)``; each is solved algebraically (rank-deficient samples are
    skipped) and scored by its inlier count, ties broken by the smaller sum of squared inlier
    distances. The best set is then refined: algebraic least squares on the inliers,
    re-classify all poses with that fit, repeat until the set is stable (at most ``max_refits``).
    The reported covariance is the algebraic one on the final inliers.
    """
    n = len(R)
    if not (np.isfinite(threshold_m) and threshold_m > 0):
        raise CalibrationError(f"pivot calibration (ransac): threshold must be a positive distance, got {threshold_m!r} m")
    if not 3 <= sample_size <= n:
        raise CalibrationError(f"pivot calibration (ransac): sample_size must be in [3, {n}], got {sample_size}")
    if n_iterations < 1:
        raise CalibrationError(f"pivot calibration (ransac): n_iterations must be >= 1, got {n_iterations}")
    rng = np.random.default_rng(seed)
    best, best_score = None, (-1, 0.0)
    for _ in range(n_iterations):
        idx = rng.choice(n, size=sample_size, replace=False)
        sol = _solve_algebraic(R[idx], t[idx], raise_on_rank=False)
        if sol is None:
            continue
        d = _distances(R, t, sol.x[:3], sol.x[3:])
        inl = d < threshold_m
        score = (int(inl.sum()), -float(np.sum(d[inl] ** 2)))
        if score > best_score:
            best, best_score = inl, score
    if best is None or best.sum() < MIN_POSES:
        found = 0 if best is None else int(best.sum())
        raise CalibrationError(
            f"pivot calibration (ransac): no model with at least {MIN_POSES} inliers within {threshold_m * 1e3:g} mm "
            f"(best had {found} of {n}) after {n_iterations} samples; raise the threshold")
    inliers = best
    for _ in range(max_refits):
        sol = _solve_algebraic(R[inliers], t[inliers])
        new = _distances(R, t, sol.x[:3], sol.x[3:]) < threshold_m
        if np.array_equal(new, inliers) or new.sum() < MIN_POSES:
            break
        inliers = new
    sol = _solve_algebraic(R[inliers], t[inliers])
    spread = _check_spread(R[inliers], min_spread_deg, "inlier poses")
    settings = {"threshold_m": float(threshold_m), "seed": int(seed), "n_iterations": int(n_iterations),
                "sample_size": int(sample_size)}
    return _result(R, t, sol, "ransac", inliers, spread, settings)


# --------------------------------------------------------------------------- robust (no threshold)
def _chi2_3_cdf(x):
    """CDF of χ² with 3 degrees of freedom at x ≥ 0 (closed form)."""
    return math.erf(math.sqrt(x / 2)) - math.sqrt(2 * x / math.pi) * math.exp(-x / 2)


def _chi2_5_cdf(x):
    """CDF of χ² with 5 degrees of freedom: F₅(x) = F₃(x) − (x/2)^{3/2} e^{−x/2} / Γ(5/2)."""
    return _chi2_3_cdf(x) - (x / 2) ** 1.5 * math.exp(-x / 2) / (0.75 * math.sqrt(math.pi))


def chi3_quantile(q):
    """The q-quantile of the chi distribution with 3 degrees of freedom, √(χ²₃⁻¹(q)), for 0 < q < 1:
    the per-pose distance that a fraction q of poses stays within, in units of the noise σ per
    coordinate (0.5 → 1.538, 0.99 → 3.368). Bisection on the closed-form CDF (no scipy.stats)."""
    if not 0.0 < q < 1.0:
        raise CalibrationError(f"pivot calibration: a quantile must lie in (0, 1), got {q!r}")
    lo, hi = 0.0, 1.0
    while _chi2_3_cdf(hi) < q:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _chi2_3_cdf(mid) < q:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    return math.sqrt(0.5 * (lo + hi))


def _minimal_sample_fits(R, t, n_samples, rng):
    """Algebraic fits of ``n_samples`` random 3-pose subsets, batched: (x (M, 6), ok (M,) bool)."""
    n = len(R)
    idx = rng.integers(0, n, (n_samples, 3))
    while True:                                      # redraw the samples that repeat a pose
        dup = (idx[:, 0] == idx[:, 1]) | (idx[:, 0] == idx[:, 2]) | (idx[:, 1] == idx[:, 2])
        if not dup.any():
            break
        idx[dup] = rng.integers(0, n, (int(dup.sum()), 3))
    A, b = _algebraic_system(R, t)
    rows = (3 * idx[:, :, None] + np.arange(3)).reshape(n_samples, 9)
    U, s, Vt = np.linalg.svd(A[rows], full_matrices=False)           # (M, 9, 6), (M, 6), (M, 6, 6)
    ok = s[:, -1] >= RANK_TOL * s[:, 0]
    s = np.where(ok[:, None], s, 1.0)
    x = np.einsum("mji,mj->mi", Vt, np.einsum("mji,mj->mi", U, b[rows]) / s)
    return x, ok


def _lmeds_start(R, t, n_samples, rng):
    """Least median of squares over minimal samples (Rousseeuw 1984): the per-pose distances (N,) of
    the 3-pose fit with the smallest median distance. Raises if every sample is rank-deficient."""
    x, ok = _minimal_sample_fits(R, t, n_samples, rng)
    if not ok.any():
        raise CalibrationError("pivot calibration (robust): every minimal sample of 3 poses is rank-deficient; "
                               "the rotations turn about a single axis")
    x = x[ok]
    n = len(R)
    med = np.empty(len(x))
    chunk = max(1, 200_000 // n)
    for i in range(0, len(x), chunk):
        xs = x[i:i + chunk]
        e = np.einsum("nij,mj->mni", R, xs[:, :3]) + t[None] - xs[:, None, 3:]
        med[i:i + chunk] = np.median(np.linalg.norm(e, axis=2), axis=1)
    best = x[int(np.argmin(med))]
    return _distances(R, t, best[:3], best[3:])


def _robust_scale(d_inliers, quantile=None, threshold=None):
    """σ per coordinate from the distances (m) of inliers that were kept because they lay below a
    threshold: the median of σ·χ₃ truncated at T sits where F₃((med/σ)²) = F₃((T/σ)²) / 2.

    With the threshold at the χ₃ ``quantile`` point (T = k σ, the estimated case) that is closed-form,
    σ = med / chi3_quantile(quantile / 2); with a given ``threshold`` (m) σ is found by bisection (no
    solution when med ≥ 2^{-1/3} T, inliers spread up to the threshold: then the untruncated
    med / chi3_quantile(0.5)). Times √(3m / (3m − 6)): the fit's 6 parameters shrink the residuals.
    """
    m = d_inliers.size
    med = float(np.median(d_inliers))
    dof = math.sqrt(3 * m / max(3 * m - 6, 1))
    if threshold is None:
        return med / chi3_quantile(quantile / 2) * dof
    if med <= 0.0:
        return 0.0
    if med >= 2 ** (-1 / 3) * threshold:
        return med / chi3_quantile(0.5) * dof

    def excess(sigma):                      # decreasing in σ: > 0 below the solution
        return _chi2_3_cdf((med / sigma) ** 2) - 0.5 * _chi2_3_cdf((threshold / sigma) ** 2)

    lo, hi = med / 10.0, med
    while excess(hi) > 0:
        hi *= 2.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi) * dof


def _pivot_robust(R, t, threshold_m=None, quantile=DEFAULT_INLIER_QUANTILE, seed=0, n_samples=200,
                  min_spread_deg=15.0, max_iterations=50):
    """Pivot calibration that estimates its own inlier threshold, on validated poses.

    R (N, 3, 3), t (N, 3) metres. Model: inlier poses have isotropic Gaussian errors, σ per
    coordinate, so their per-pose distances d_i = ‖R_i p_tip + t_i − p_pivot‖ follow σ·χ₃ (chi with 3
    degrees of freedom: median 1.538 σ, not the 0.674 σ of a 1-D |Gaussian|); outliers are any
    poses beyond ``k·σ`` with ``k = chi3_quantile(quantile)`` (3.06 for the default 0.975: 2.5 % of
    clean poses fall outside; 3.37 for 0.99).

    1. Start: least median of squares (Rousseeuw, "Least median of squares regression", JASA 1984)
       over ``n_samples`` random 3-pose samples (``numpy.random.default_rng(seed)``), each solved
       algebraically; the sample whose fit has the smallest median distance over all poses wins
       (breakdown point 50 %). σ₀ = (1 + 5/(N − 3)) · median d / 1.538 (Rousseeuw's small-sample
       factor).
    2. Iterate: inliers = poses with d_i < k·σ̂ (or < ``threshold_m`` if given), algebraic least squares
       on them, new distances, new σ̂ = median of the inlier distances / chi3_quantile(quantile / 2)
       · √(3m / (3m − 6)) (the median of σ·χ₃ truncated at its ``quantile`` point, corrected for the
       6 fitted parameters; robust to the shape of the tail; with a given threshold the same median
       condition solved for σ, :func:`_robust_scale`), until the inlier set repeats
       (``settings['converged']`` says whether it was a fixed point rather than a cycle) or
       ``max_iterations``. σ̂ never drops below :data:`MIN_SIGMA_M`.

    Covariance: σ²(AᵀA)⁻¹ over the final inliers with σ² = Σ d_i² / ((3m − 6) κ), κ = F₅(c²)/F₃(c²)
    the second moment of a χ²₃ variable truncated at c = threshold/σ̂ (E[χ²₃; χ²₃ < c²] = 3 F₅(c²)),
    so that the truncation does not shrink it, times F₃F₅/B² with B = F₃ − c f_χ₃(c)/3 (the sandwich
    of hard rejection: choosing the inliers by their residuals adds variance; 1.08 at c = 3.06). Returns a :class:`PivotResult` with ``settings``:
    threshold_m, threshold_given, k, inlier_quantile, sigma_scale_m (σ̂), seed, n_samples,
    iterations, converged.
    """
    n = len(R)
    if threshold_m is not None and not (np.isfinite(threshold_m) and threshold_m > 0):
        raise CalibrationError(
            f"pivot calibration (robust): threshold must be a positive distance, got {threshold_m!r} m")
    if not 0.0 < quantile < 1.0:
        raise CalibrationError(f"pivot calibration (robust): inlier quantile must lie in (0, 1), got {quantile!r}")
    if n_samples < 1:
        raise CalibrationError(f"pivot calibration (robust): n_samples must be >= 1, got {n_samples}")
    k = chi3_quantile(quantile)
    d = _lmeds_start(R, t, n_samples, np.random.default_rng(seed))
    sigma = max((1 + 5 / (n - 3)) * float(np.median(d)) / chi3_quantile(0.5), MIN_SIGMA_M)

    def select(d, sigma):
        inl = d < (threshold_m if threshold_m is not None else k * sigma)
        if inl.sum() < MIN_POSES:
            what = (f"within the given {threshold_m * 1e3:g} mm" if threshold_m is not None
                    else f"within {k:.2f}·σ̂ = {k * sigma * 1e3:.4g} mm")
            raise CalibrationError(f"pivot calibration (robust): only {int(inl.sum())} of {n} poses {what}; "
                                   f"need at least {MIN_POSES}" + ("; raise the threshold" if threshold_m else ""))
        return inl

    def fit(inl):
        sol = _solve_algebraic(R[inl], t[inl])
        d = _distances(R, t, sol.x[:3], sol.x[3:])
        return sol, d, max(_robust_scale(d[inl], quantile, threshold_m), MIN_SIGMA_M)

    inliers = select(d, sigma)
    sol, d, sigma = fit(inliers)
    seen, converged, iterations = {inliers.tobytes()}, False, 1
    while iterations < max_iterations:
        new = select(d, sigma)
        if np.array_equal(new, inliers):
            converged = True
            break
        if new.tobytes() in seen:                    # a cycle: keep the last fit
            break
        seen.add(new.tobytes())
        inliers = new
        sol, d, sigma = fit(inliers)
        iterations += 1
    threshold = threshold_m if threshold_m is not None else k * sigma
    c2 = (threshold / sigma) ** 2
    f3, f5 = (_chi2_3_cdf(c2), _chi2_5_cdf(c2)) if c2 < 400 else (1.0, 1.0)
    kappa = f5 / f3
    m = int(inliers.sum())
    dof = 3 * m - 6
    sigma2 = float(np.sum(d[inliers] ** 2) / (dof * kappa)) if dof > 0 else 0.0
    # hard rejection: the sandwich (Huber 1964) of ψ(e) = e·1{‖e‖ < cσ} for e ~ N(0, σ² I₃) gives the
    # variance F₅/B² with B = F₃ − c f_χ₃(c)/3 (the boundary term), against the 1/F₃ of σ²(AᵀA)⁻¹ on the
    # inliers: the selection by residual adds F₃F₅/B² (1.08 at the default c = 3.06)
    c = math.sqrt(c2)
    boundary = math.sqrt(2 / math.pi) * c ** 3 * math.exp(-0.5 * c2) / 3 if c2 < 400 else 0.0
    inflation = f3 * f5 / (f3 - boundary) ** 2
    A, _ = _algebraic_system(R[inliers], t[inliers])
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    sol = _Lsq(x=sol.x, covariance=(Vt.T / s ** 2) @ Vt * sigma2 * inflation, sigma=math.sqrt(sigma2),
               condition=sol.condition)
    spread = _check_spread(R[inliers], min_spread_deg, "inlier poses")
    settings = {"threshold_m": float(threshold), "threshold_given": threshold_m is not None, "k": float(k),
                "inlier_quantile": float(quantile), "sigma_scale_m": float(sigma), "seed": int(seed),
                "n_samples": int(n_samples), "iterations": int(iterations), "converged": bool(converged)}
    return _result(R, t, sol, "robust", inliers, spread, settings)


def _plausibility_warnings(res):
    """Sentences about a result that does not look like a pivoting motion (see the module docstring)."""
    out = []
    if res.rms_distance_all * 1e3 > PLAUSIBLE_RMS_DISTANCE_MM:
        out.append(f"RMS distance over all {res.n_poses} poses is {res.rms_distance_all * 1e3:.1f} mm "
                   f"(> {PLAUSIBLE_RMS_DISTANCE_MM:g} mm): implausible for a tool pivoting about a fixed point; "
                   "are these poses a pivot recording, and did the tip stay in the divot?")
    if res.n_inliers < 0.5 * res.n_poses:
        out.append(f"only {res.n_inliers} of {res.n_poses} poses ({100 * res.n_inliers / res.n_poses:.0f} %) are "
                   "inliers: most of the recording does not fit one pivot point")
    return out


# --------------------------------------------------------------------------- entry point
def pivot_calibration(T_tracker_tool, method=DEFAULT_METHOD, threshold_mm=None, seed=0, n_iterations=200,
                      min_spread_deg=15.0, inlier_quantile=DEFAULT_INLIER_QUANTILE):
    """Pivot calibration of a tracked pointer.

    T_tracker_tool: (N, 4, 4) poses of the tool in the tracker frame, metres, N >= 4, taken while
    the tip rests in a fixed divot. method: 'robust' (default: outliers rejected with a threshold
    estimated from the data, :func:`_pivot_robust`), 'algebraic' (one-step least squares),
    'sphere' (sphere fit to the tool origins) or 'ransac' (fixed threshold). threshold_mm: inlier
    threshold on the per-pose distance, millimetres — for 'robust' an override of the estimated
    k·σ̂, for 'ransac' its threshold (default 4 mm, as scikit-surgerycalibration); ignored by the
    other methods. seed, n_iterations: the random minimal samples of 'robust' and 'ransac'.
    inlier_quantile: 'robust' only, the χ²₃ probability that sets k (default 0.975).
    min_spread_deg: smallest accepted rotation spread (largest angle from the mean rotation).
    Returns a :class:`PivotResult` (tip in the tool frame, pivot in the tracker frame, metres,
    with residuals over the inliers and over all poses, a 6×6 covariance over [tip; pivot] and
    plausibility warnings). Raises CalibrationError on invalid input, too few poses, too little
    rotation or degenerate motion.
    References: Yaniv, "Which pivot calibration?", Proc. SPIE 9415, 2015; Rousseeuw, JASA 79, 1984.
    """
    if method not in METHODS:
        raise CalibrationError(f"pivot calibration: method must be one of {', '.join(METHODS)}, got {method!r}")
    R, t = _check_poses(T_tracker_tool)
    spread = _check_spread(R, min_spread_deg)
    if method == "robust":
        res = _pivot_robust(R, t, None if threshold_mm is None else float(threshold_mm) * 1e-3,
                            quantile=inlier_quantile, seed=seed, n_samples=n_iterations, min_spread_deg=min_spread_deg)
    elif method == "ransac":
        threshold_mm = DEFAULT_THRESHOLD_MM if threshold_mm is None else float(threshold_mm)
        res = _pivot_ransac(R, t, threshold_mm * 1e-3, seed=seed, n_iterations=n_iterations,
                            min_spread_deg=min_spread_deg)
    else:
        res = (_pivot_algebraic if method == "algebraic" else _pivot_sphere)(R, t, spread)
    res.warnings.extend(_plausibility_warnings(res))
    return res
