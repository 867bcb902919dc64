"""Pivot calibration: the tip of a tracked pointer from poses taken while it pivots about a
fixed point.

Input: poses ``T_tracker_tool`` (N, 4, 4), metres. While the tip rests in a divot, every pose
maps the same tool-frame point (the tip offset ``p_tip``) to the same tracker-frame point (the
pivot ``p_pivot``)::

    R_i p_tip + t_i = p_pivot        for every pose i

Three estimators (Yaniv, "Which pivot calibration?", SPIE Medical Imaging 2015):

* ``algebraic`` — one-step linear least squares over x = [p_tip; p_pivot] (6,):
  stack ``[R_i  −I] x = −t_i`` (3N × 6) and solve it (Yaniv §2.1.2).
* ``sphere`` — the tool origins t_i lie on a sphere about the pivot: fit the sphere
  geometrically (centre = pivot), then ``p_tip = mean_i R_iᵀ (p_pivot − t_i)`` (Yaniv §2.1.1).
* ``ransac`` — seeded RANSAC (Fischler and Bolles, CACM 24(6), 1981) over minimal samples of
  poses with the algebraic solver, inliers by per-pose distance, then algebraic least squares
  on the inliers.

Figures every result reports (metres), on the poses the final fit used (all poses, or the
RANSAC inliers): the per-pose distance ``d_i = ‖R_i p_tip + t_i − p_pivot‖``;
``rms_coord`` = sqrt(Σ d_i² / (3 n)), the RMS over all 3n coordinates (the "residual error"
scikit-surgerycalibration reports for each of its methods); ``rms_distance`` =
sqrt(Σ d_i² / n) = √3 · rms_coord; ``mean_distance`` and ``max_distance``.

Validation (raises :class:`CalibrationError`): fewer than :data:`MIN_POSES` = 4 poses (three
poses already fix the 6 unknowns algebraically; the fourth leaves 3N − 6 = 6 degrees of freedom
to estimate the noise) — 5 for the sphere method (4 non-coplanar origins fix the sphere, one more
estimates the noise) — NaN/inf, shapes other than (N, 4, 4), non-rigid matrices, a rotation
spread below ``min_spread_deg`` (default 15°) and rotations about a single axis (rank < 6).
The rotation spread is the largest angle between any pose's rotation and the mean rotation
(chordal quaternion mean, :func:`pipelines.geometry.average_quaternions`); a pivoting motion of
± 20° gives a spread of about 20°.
"""

from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..errors import CalibrationError, GeometryError
from ..io import TransformRecord, read_tum

METHODS = ("algebraic", "sphere", "ransac")
#: fewest poses accepted (see the module docstring)
MIN_POSES = 4
#: RANSAC inlier threshold on the per-pose distance, mm (scikit-surgerycalibration's default)
DEFAULT_THRESHOLD_MM = 4.0
#: relative singular value of the algebraic system below which it counts as rank-deficient
RANK_TOL = 1e-6


@dataclass
class PivotResult:
    """Result of :func:`pivot_calibration` (all lengths in metres).

    tip_offset (3,): the tip in the tool frame. pivot_point (3,): the pivot in the tracker frame.
    method: 'algebraic', 'sphere' or 'ransac'. distances (N,): per-pose distance
    ‖R_i p_tip + t_i − p_pivot‖ for every input pose, outliers included. inliers (N,) bool:
    the poses the final fit used (all True except for RANSAC). rms_coord, rms_distance,
    mean_distance, max_distance: over the inliers (see the module docstring).
    covariance (6, 6): over [p_tip; p_pivot] in m². sigma: the estimated noise σ (m) behind it.
    rotation_spread_deg: largest angle between an inlier pose's rotation and their mean rotation.
    condition: condition number of the algebraic system over the inliers.
    settings: the method's parameters (threshold, seed, iterations for RANSAC).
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
    rms_coord: float = field(init=False)
    rms_distance: float = field(init=False)
    mean_distance: float = field(init=False)
    max_distance: float = field(init=False)

    def __post_init__(self):
        d = self.distances[self.inliers]
        self.rms_coord = float(np.sqrt(np.sum(d ** 2) / (3 * d.size)))
        self.rms_distance = float(np.sqrt(np.mean(d ** 2)))
        self.mean_distance = float(d.mean())
        self.max_distance = float(d.max())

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

    def to_record(self, tool_frame="tool", tip_frame="tip", skipped_lines=0):
        """The tip as a transform record ``T_tool_tip`` (identity rotation, tip translation).

        Only the translation is estimated: the covariance holds the tip's 3×3 covariance in its
        translation block and zeros in the rotation block (``extra['rotation_estimated']`` is
        False). ``skipped_lines``: lines the pose reader left out, kept for the record.
        """
        cov = np.zeros((6, 6))
        cov[:3, :3] = self.tip_covariance
        outliers = np.flatnonzero(~self.inliers)
        extra = {
            "rotation_estimated": False,
            "covariance_note": "translation block: tip covariance (m^2); the rotation is not estimated "
                               "(identity), so its block is zero",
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
        }
        if self.settings:
            extra["settings"] = self.settings
        return TransformRecord(
            matrix=geometry.make_transform(None, self.tip_offset), parent=tool_frame, child=tip_frame,
            method=f"pivot_{self.method}", n_samples=self.n_inliers, transform_type="rigid",
            residuals={"rms_coord_m": self.rms_coord, "rms_distance_m": self.rms_distance,
                       "mean_distance_m": self.mean_distance, "max_distance_m": self.max_distance,
                       "max_distance_all_poses_m": float(self.distances.max())},
            covariance=cov, extra=extra)

    def summary(self):
        """A few lines for a person, in millimetres."""
        mm = 1e3
        tip_sd = np.sqrt(np.diag(self.tip_covariance)) * mm
        piv_sd = np.sqrt(np.diag(self.pivot_covariance)) * mm
        lines = [
            f"pivot calibration ({self.method}): {self.n_inliers} of {self.n_poses} poses used, "
            f"rotation spread {self.rotation_spread_deg:.1f}°",
            "tip offset (tool frame):     " + _fmt_mm(self.tip_offset) + "  ± " + _fmt_mm(tip_sd / mm) + " (1σ)",
            "pivot point (tracker frame): " + _fmt_mm(self.pivot_point) + "  ± " + _fmt_mm(piv_sd / mm) + " (1σ)",
            f"residual: RMS over 3N coordinates {self.rms_coord * mm:.4f} mm, RMS distance "
            f"{self.rms_distance * mm:.4f} mm, mean {self.mean_distance * mm:.4f} mm, max {self.max_distance * mm:.4f} mm",
        ]
        if self.n_inliers < self.n_poses:
            lines.append(f"outliers: {self.n_poses - self.n_inliers} poses, largest distance "
                         f"{self.distances.max() * mm:.3f} mm")
        return "\n".join(lines)


def _fmt_mm(v):
    return "(" + ", ".join(f"{x * 1e3:.4f}" for x in v) + ") mm"


@dataclass
class PivotPoses:
    """Poses read by :func:`read_pivot_poses`: ``T`` (N, 4, 4) T_tracker_tool in metres, ``times`` (N,)
    seconds, ``skipped`` a list of (line number, reason) of the lines left out."""

    T: np.ndarray
    times: np.ndarray
    skipped: list

    @property
    def n_skipped(self):
        return len(self.skipped)


def read_pivot_poses(path):
    """Read pivot poses from a TUM file (``t tx ty tz qx qy qz qw``, metres), leniently.

    Lines that are not valid poses are left out and reported (``read_tum(skip_invalid=True)``).
    Poses are kept whatever their timestamp (a recording may start at t = 0).
    Returns :class:`PivotPoses`; raises FileFormatError when no line holds a pose.
    """
    traj = read_tum(path, skip_invalid=True)
    return PivotPoses(T=traj.T, times=traj.times, skipped=list(traj.skipped))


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


# --------------------------------------------------------------------------- entry point
def pivot_calibration(T_tracker_tool, method="algebraic", threshold_mm=None, seed=0, n_iterations=200,
                      min_spread_deg=15.0):
    """Pivot calibration of a tracked pointer.

    T_tracker_tool: (N, 4, 4) poses of the tool in the tracker frame, metres, N >= 4, taken while
    the tip rests in a fixed divot. method: 'algebraic' (one-step least squares), 'sphere'
    (sphere fit to the tool origins) or 'ransac' (robust; uses threshold_mm, the inlier
    threshold on the per-pose distance in millimetres, default 4 mm as scikit-surgerycalibration,
    seed and n_iterations; ignored by the other methods). min_spread_deg:
    smallest accepted rotation spread (largest angle from the mean rotation).
    Returns a :class:`PivotResult` (tip in the tool frame, pivot in the tracker frame, metres,
    with residuals and a 6×6 covariance over [tip; pivot]). Raises CalibrationError on invalid
    input, too few poses, too little rotation or degenerate motion.
    Reference: Yaniv, "Which pivot calibration?", Proc. SPIE 9415, 2015.
    """
    if method not in METHODS:
        raise CalibrationError(f"pivot calibration: method must be one of {', '.join(METHODS)}, got {method!r}")
    R, t = _check_poses(T_tracker_tool)
    spread = _check_spread(R, min_spread_deg)
    if method == "ransac":
        threshold_mm = DEFAULT_THRESHOLD_MM if threshold_mm is None else float(threshold_mm)
        return _pivot_ransac(R, t, threshold_mm * 1e-3, seed=seed, n_iterations=n_iterations,
                             min_spread_deg=min_spread_deg)
    return (_pivot_algebraic if method == "algebraic" else _pivot_sphere)(R, t, spread)
