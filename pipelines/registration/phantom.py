"""Phantom registration: points digitised on a phantom's surface with a tracked pointer,
fitted to a mesh of that phantom.

The result is ``T_tracker_phantom`` (``p_tracker = T_tracker_phantom @ p_mesh``), found by
point-to-plane ICP (open3d's legacy ``registration_icp``: the tracker points are the source,
a dense sample of the mesh surface with its triangle normals is the target) from one of three
starts: an initial transform, a few landmark pairs (mesh point ↔ tracker point, fitted with
:func:`pipelines.registration.register_rigid`), or, with neither, many starts spread over
SO(3) with the centroids aligned, keeping the one whose points lie closest to the surface.
Each ICP ends with a few Gauss–Newton steps against the exact triangles (open3d
``RaycastingScene`` closest points), which also give the distances, inliers and covariance.
:func:`register_phantom_files` is ``ambfpp register phantom``.

Inputs and outputs are metres. open3d is imported inside the functions that need it.

Points CSV (:func:`pipelines.io.read_points`): header ``x,y,z`` (other columns ignored), one point per
line, metres unless a comment line ``# units: mm`` comes before the header; ``#`` lines are
comments.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import geometry
from ..errors import RegistrationError
from ..io import TransformRecord, read_points
from ..io.mesh import MESH_SUFFIXES, load_mesh  # noqa: F401  (the mesh reader lives in pipelines.io)
from .points import register_rigid

#: two solutions closer than this (m, rad) count as the same pose
AGREE_TRANSLATION_M = 1e-3
AGREE_ROTATION_RAD = np.deg2rad(1.0)


# --------------------------------------------------------------------------- files
def tip_points_from_poses(T_tracker_tool, tip_tool):
    """Pointer tip positions in the tracker frame: ``p_i = T_tracker_tool[i] @ tip_tool``.

    T_tracker_tool: (N, 4, 4) (or one (4, 4)) tool poses, metres; tip_tool: (3,) the tip in the
    tool frame (the pivot calibration's tip offset), metres. Returns (N, 3) metres.
    """
    T = geometry.check_transform(np.asarray(T_tracker_tool, dtype=np.float64), name="T_tracker_tool").reshape(-1, 4, 4)
    tip = np.asarray(tip_tool, dtype=np.float64)
    if tip.shape != (3,) or not np.all(np.isfinite(tip)):
        raise RegistrationError(f"tip_tool must be 3 finite numbers (metres), got {np.array2string(tip)}")
    return geometry.transform_points(T, tip)


# --------------------------------------------------------------------------- the model
@dataclass
class SurfaceSample:
    """Points drawn uniformly by area on a mesh: ``points`` (N, 3) m, ``normals`` (N, 3) unit
    triangle normals, ``triangles`` (N,) the triangle index of each point."""

    points: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray


def sample_surface(mesh, n, seed=0):
    """Draw ``n`` points uniformly by area on a triangle mesh (open3d legacy), reproducibly.

    Picks triangles with probability ∝ area, then barycentric coordinates (1 − √u, √u(1 − v),
    √u v), which are uniform on a triangle (Osada, Funkhouser, Chazelle, Dobkin, "Shape
    distributions", ACM TOG 21(4), 2002, eq. 1). Returns a :class:`SurfaceSample`.
    """
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    if len(F) == 0 or n < 1:
        raise RegistrationError(f"sample_surface: need a mesh with triangles and n >= 1, "
                                f"got {len(F)} triangles, n = {n}")
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    if area.sum() <= 0:
        raise RegistrationError("sample_surface: mesh has zero area")
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(F), size=n, p=area / area.sum())
    su = np.sqrt(rng.random(n))[:, None]
    v = rng.random(n)[:, None]
    points = (1 - su) * a[tri] + su * (1 - v) * b[tri] + su * v * c[tri]
    normals = cross[tri] / np.maximum(2 * area[tri], np.finfo(float).tiny)[:, None]
    return SurfaceSample(points, normals, tri)


@dataclass
class PhantomModel:
    """A mesh made ready for registration (build once with :func:`prepare_phantom`, reuse).

    mesh: open3d legacy TriangleMesh (m); target and coarse: dense and sparse
    :class:`SurfaceSample` used as ICP targets (the coarse one for the wide first stages,
    where open3d's per-call k-d tree build dominates); scene: open3d RaycastingScene for exact
    point-to-triangle distances; centroid (3,) of the surface (m); diagonal: bounding-box
    diagonal (m); coarse_spacing: mean spacing of the coarse sample, √(area / n) (m).
    """

    mesh: object
    target: SurfaceSample
    coarse: SurfaceSample
    scene: object
    centroid: np.ndarray
    diagonal: float
    coarse_spacing: float


def prepare_phantom(mesh, n_target=10000, n_coarse=3000, seed=0):
    """Build a :class:`PhantomModel` from an open3d legacy TriangleMesh (metres) or a mesh path
    (read with :func:`load_mesh` in metres). n_target, n_coarse: surface samples of the fine
    and coarse ICP targets (the fine one only needs to be dense enough for convergence: the
    last step fits the exact triangles)."""
    import open3d as o3d

    if isinstance(mesh, PhantomModel):
        return mesh
    if isinstance(mesh, (str, Path)):
        mesh = load_mesh(mesh)
    if not isinstance(mesh, o3d.geometry.TriangleMesh):
        raise RegistrationError("mesh must be an open3d TriangleMesh, a PhantomModel or a path, "
                                f"got {type(mesh).__name__}")
    V = np.asarray(mesh.vertices)
    if len(mesh.triangles) == 0 or not np.all(np.isfinite(V)):
        raise RegistrationError(f"mesh must have triangles and finite vertices ({len(mesh.triangles)} triangles)")
    target = sample_surface(mesh, n_target, seed)
    coarse = sample_surface(mesh, n_coarse, seed + 1)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return PhantomModel(mesh, target, coarse, scene, target.points.mean(axis=0),
                        float(np.linalg.norm(V.max(axis=0) - V.min(axis=0))),
                        float(np.sqrt(mesh.get_surface_area() / n_coarse)))


@dataclass
class _SurfaceFit:
    """Exact distances of points (mesh frame) to the mesh: closest points and triangle normals
    (N, 3), signed distances along the normal minus the tip radius (N,); usable (N,) bool: the
    closest triangle faces the viewpoint (all True without one)."""

    closest: np.ndarray
    normals: np.ndarray
    residuals: np.ndarray
    usable: np.ndarray


def _surface_fit(model, points_mesh, tip_radius, viewpoint_mesh=None, min_cos_incidence=0.0):
    """The :class:`_SurfaceFit` of points (mesh frame). With ``viewpoint_mesh`` (3,), a point is
    usable only where its closest triangle's normal is within arccos(min_cos_incidence) of the
    direction to the viewpoint: a camera sees no back faces, and a face seen at a grazing angle
    is where background beside it (a drape along a wall) would pass for the surface."""
    import open3d as o3d

    q = model.scene.compute_closest_points(o3d.core.Tensor(points_mesh.astype(np.float32)))
    closest = q["points"].numpy().astype(np.float64)
    normals = q["primitive_normals"].numpy().astype(np.float64)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    diff = points_mesh - closest
    dist = np.linalg.norm(diff, axis=1)
    side = np.where(np.einsum("ij,ij->i", diff, normals) < 0, -1.0, 1.0)
    usable = np.ones(len(dist), dtype=bool)
    if viewpoint_mesh is not None:
        to_view = viewpoint_mesh - closest
        cos = np.einsum("ij,ij->i", to_view, normals) / np.maximum(np.linalg.norm(to_view, axis=1), 1e-12)
        usable = cos >= min_cos_incidence
    return _SurfaceFit(closest, normals, side * dist - tip_radius, usable)


# --------------------------------------------------------------------------- registration
@dataclass
class PhantomResult:
    """Result of :func:`register_phantom`.

    T_tracker_phantom: 4×4, p_tracker = T @ p_mesh. distances: (N,) point-to-surface distances
    (m, unsigned, after subtracting the tip radius); signed_distances (N,) (+ outside, for a
    consistently oriented mesh); inliers: (N,) bool, distance ≤ inlier_threshold_m;
    rms_m: RMS of all distances; rms_inliers_m: RMS over inliers; inlier_fraction;
    sigma_m: noise along the normal estimated from the inlier residuals (√(Σr²/(n − 6)));
    covariance: 6×6 Cov([δt, δφ]) of T_tracker_phantom in the toolkit's convention
    (tracker frame, left), Gauss–Newton estimate σ² (JᵀJ)⁻¹ from the inliers;
    condition: condition number of the point-to-plane Jacobian with rotation scaled by the
    points' RMS radius (large = some motion barely changes the fit: sliding or spinning);
    start: 'initial', 'landmarks' or 'global'; n_starts: starts tried; n_agree: starts that
    ended within 1 mm / 1° of the best; runner_up_inlier_fraction: inlier fraction of the best
    start that ended elsewhere (None if all agreed; close to inlier_fraction = the shape, or
    the part of it the points cover, is ambiguous: e.g. a near-symmetric phantom turned 180°);
    landmark_rms_m: RMS of ‖T p_mesh − p_tracker‖ over the landmarks, if any.
    """

    T_tracker_phantom: np.ndarray
    distances: np.ndarray
    signed_distances: np.ndarray
    inliers: np.ndarray
    inlier_threshold_m: float
    sigma_m: float
    covariance: np.ndarray
    condition: float
    start: str
    n_starts: int
    n_agree: int
    runner_up_inlier_fraction: float = None
    landmark_rms_m: float = None
    tip_radius_m: float = 0.0
    rms_m: float = field(init=False)
    rms_inliers_m: float = field(init=False)
    inlier_fraction: float = field(init=False)

    def __post_init__(self):
        self.rms_m = float(np.sqrt(np.mean(self.distances ** 2)))
        inl = self.distances[self.inliers]
        self.rms_inliers_m = float(np.sqrt(np.mean(inl ** 2))) if len(inl) else float("nan")
        self.inlier_fraction = float(np.mean(self.inliers))

    @property
    def n_points(self):
        return len(self.distances)

    def summary(self):
        """One line for a person: RMS distance, inliers, starts agreed (mm, %)."""
        line = (f"phantom registration ({self.start} start): RMS distance {self.rms_m * 1e3:.3f} mm, "
                f"max {self.distances.max() * 1e3:.3f} mm, {self.inlier_fraction:.1%} of {self.n_points} points "
                f"within {self.inlier_threshold_m * 1e3:.2f} mm, {self.n_agree} of {self.n_starts} starts agreed")
        if self.landmark_rms_m is not None:
            line += f", landmark RMS {self.landmark_rms_m * 1e3:.2f} mm"
        return line + ambiguity_warning(self.runner_up_inlier_fraction, self.inlier_fraction, "the points",
                                        "the shape (or the part digitised) is ambiguous, give landmarks")

    def to_record(self, parent="tracker", child="phantom"):
        """A :class:`TransformRecord` for :func:`pipelines.io.write_transform_yaml`."""
        residuals = {"rms_m": self.rms_m, "rms_inliers_m": self.rms_inliers_m,
                     "max_m": float(self.distances.max()), "inlier_fraction": self.inlier_fraction,
                     "inlier_threshold_m": self.inlier_threshold_m, "sigma_m": self.sigma_m}
        if self.landmark_rms_m is not None:
            residuals["landmark_rms_m"] = self.landmark_rms_m
        extra = {"start": self.start, "n_starts": self.n_starts, "n_agree": self.n_agree,
                 "condition": self.condition, "tip_radius_m": self.tip_radius_m}
        if self.runner_up_inlier_fraction is not None:
            extra["runner_up_inlier_fraction"] = self.runner_up_inlier_fraction
        return TransformRecord(matrix=self.T_tracker_phantom, parent=parent, child=child,
                               method="phantom-point-to-plane-icp", n_samples=self.n_points, transform_type="rigid",
                               residuals=residuals, covariance=self.covariance, extra=extra)


def ambiguity_warning(runner_up, inlier_fraction, points, advice):
    """'' or a summary-line WARNING when another start's pose (inlier fraction ``runner_up``) fits
    nearly as many of ``points`` (words, e.g. 'the points') as the one kept (≥ 90 %)."""
    if runner_up is None or runner_up <= 0.9 * inlier_fraction:
        return ""
    return f"; WARNING: another pose fits {runner_up:.1%} of {points}: {advice}"


def so3_starts(n):
    """``n`` rotations (n, 3, 3) spread evenly over SO(3) (super-Fibonacci spiral).

    Reference: Alexa, "Super-Fibonacci spirals: fast, low-discrepancy sampling of SO(3)",
    CVPR 2022 (Algorithm 1, φ = √2, ψ the real root of ψ⁴ = ψ + 4).
    """
    phi, psi = np.sqrt(2.0), 1.533751168755204288118041
    s = np.arange(n) + 0.5
    r, R = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    alpha, beta = 2 * np.pi * s / phi, 2 * np.pi * s / psi
    q = np.stack([r * np.sin(alpha), r * np.cos(alpha), R * np.sin(beta), R * np.cos(beta)], axis=1)
    return geometry.quat_to_matrix(q)


def point_array(points, who: str) -> np.ndarray:
    """``points`` as a float64 (N, 3) array, or RegistrationError starting with ``who``."""
    try:
        P = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise RegistrationError(f"{who}: points must be a numeric (N, 3) array") from None
    if P.ndim != 2 or P.shape[1] != 3:
        raise RegistrationError(f"{who}: points must be an (N, 3) array, got shape {P.shape}")
    return P


def _check_points(points, model, tip_radius, max_span_ratio=1.5):
    P = point_array(points, "phantom")
    if len(P) < 6:
        raise RegistrationError(f"phantom: needs at least 6 surface points (one per degree of freedom), got {len(P)}")
    bad = np.flatnonzero(~np.isfinite(P).all(axis=1))
    if len(bad):
        raise RegistrationError(f"phantom: NaN or infinity in point(s) {bad[:10].tolist()}")
    span = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0)))
    if max_span_ratio is not None and span > max_span_ratio * (model.diagonal + 2 * tip_radius):
        raise RegistrationError(f"phantom: the points span {span * 1e3:.1f} mm but the mesh only "
                                f"{model.diagonal * 1e3:.1f} mm (bounding-box diagonals): wrong units, wrong mesh, "
                                "or points not on the phantom")
    return P


def _initial_poses(P, model, T_init, landmarks, n_starts):
    """Starts as T_mesh_tracker (K, 4, 4), the start kind and, with landmarks, (src, dst)."""
    if T_init is not None and landmarks is not None:
        raise RegistrationError("phantom: give either T_init or landmarks, not both")
    if T_init is not None:
        T = geometry.check_transform(T_init, name="T_init")
        return geometry.invert_transform(T)[None], "initial", None
    if landmarks is not None:
        try:
            src, dst = (landmarks.src, landmarks.dst) if hasattr(landmarks, "src") else landmarks
        except (TypeError, ValueError):
            raise RegistrationError("phantom: landmarks must be PointPairs or a pair "
                                    "(mesh points, tracker points)") from None
        fit = register_rigid(src, dst)
        pairs = (np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64))
        return geometry.invert_transform(fit.matrix)[None], "landmarks", pairs
    if n_starts < 1:
        raise RegistrationError(f"phantom: n_starts must be >= 1, got {n_starts}")
    R = so3_starts(n_starts)
    return geometry.make_transform(R, model.centroid - R @ P.mean(axis=0)), "global", None


def default_schedule(model, inlier_threshold):
    """Max correspondence distances (m) of the coarse-to-fine ICP: 30 %, 10 % and 4 % of the
    mesh diagonal, then 4 and 2 inlier thresholds."""
    d = model.diagonal
    return tuple(sorted({0.3 * d, 0.1 * d, 0.04 * d, 4 * inlier_threshold, 2 * inlier_threshold}, reverse=True))


def _target_cloud(sample, tip_radius):
    """open3d point cloud with normals of a surface sample, offset outward by the tip radius."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sample.points + tip_radius * sample.normals))
    cloud.normals = o3d.utility.Vector3dVector(sample.normals)
    return cloud


def _icp(source, targets, T_mesh_tracker, max_iterations):
    """Point-to-plane ICP (open3d legacy) through (max distance, target cloud) stages; returns T."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    est = reg.TransformationEstimationPointToPlane()
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=max_iterations)
    T = np.array(T_mesh_tracker)
    for d, target in targets:
        T = np.array(reg.registration_icp(source, target, d, T, est, crit).transformation)
    return T


def _refine_exact(model, P, T_mesh_tracker, tip_radius, max_distance, iterations=3, view=None):
    """Gauss–Newton point-to-plane steps against the exact triangles (closest points from the
    RaycastingScene), over points within ``max_distance``; removes the bias of fitting to a
    finite surface sample. Linearises y' = c + (I + [ω]×)(y − c) + v about the centroid c of
    the mapped points y; ``view``: None or (viewpoint in the points' frame, min cos incidence),
    see :func:`_surface_fit`. Returns (T_mesh_tracker, the final _SurfaceFit)."""
    T = np.array(T_mesh_tracker)

    def surface_fit(T, y):
        where = (geometry.transform_points(T, view[0]), view[1]) if view is not None else ()
        return _surface_fit(model, y, tip_radius, *where)

    for _ in range(iterations):
        y = geometry.transform_points(T, P)
        fit = surface_fit(T, y)
        use = (np.abs(fit.residuals) <= max_distance) & fit.usable
        if use.sum() < 6:
            return T, fit
        c = y[use].mean(axis=0)
        n = fit.normals[use]
        J = np.hstack([n, np.cross(y[use] - c, n)])
        step, *_ = np.linalg.lstsq(J, -fit.residuals[use], rcond=None)
        dR = geometry.so3_exp(step[3:])
        dT = geometry.make_transform(dR, c + step[:3] - dR @ c)
        T = dT @ T
        if np.linalg.norm(step[:3]) < 1e-9 and np.linalg.norm(step[3:]) < 1e-9:
            break
    return T, surface_fit(T, geometry.transform_points(T, P))


def _pose_covariance(P, fit, T_mesh_tracker, inliers, sandwich=False):
    """σ̂², Cov([δt, δφ]) of T_tracker_phantom and the scaled Jacobian's condition number.

    Residual rᵢ = signed distance − r_tip ≈ nᵢ·(pᵢ − xᵢ) − r_tip, with xᵢ, nᵢ the closest
    surface point and its triangle normal in the tracker frame. Perturbing T_tracker_phantom
    by δ = [δt, δφ] (left, decoupled) moves xᵢ by δt + δφ × (xᵢ − t), so
    ∂rᵢ/∂δ = −[nᵢᵀ, ((xᵢ − t) × nᵢ)ᵀ]. Gauss–Newton: Cov = σ̂² (JᵀJ)⁻¹ with
    σ̂² = Σrᵢ²/(n − 6) (independent noise along the normal, correspondences taken as exact;
    see Censi, "An accurate closed-form estimate of ICP's covariance", ICRA 2007, for the
    term this leaves out). With ``sandwich`` the noise may differ from point to point (a camera's
    error lies along its rays, so a face seen obliquely has less of it along its normal):
    Cov = (JᵀJ)⁻¹ (Σ rᵢ² JᵢᵀJᵢ) (JᵀJ)⁻¹ · n/(n − 6) (White, "A heteroskedasticity-consistent
    covariance matrix estimator", Econometrica 48(4), 1980, HC1).
    """
    T_tp = geometry.invert_transform(T_mesh_tracker)
    R, t = T_tp[:3, :3], T_tp[:3, 3]
    x = fit.closest[inliers] @ R.T + t
    n = fit.normals[inliers] @ R.T
    r = fit.residuals[inliers]
    J = np.hstack([n, np.cross(x - t, n)])
    centre = P[inliers].mean(axis=0)
    radius = np.sqrt(np.mean(np.sum((P[inliers] - centre) ** 2, axis=1)))
    Jc = np.hstack([n, np.cross(x - centre, n) / radius])
    s = np.linalg.svd(Jc, compute_uv=False)
    condition = float(s[0] / s[-1]) if s[-1] > 0 else float("inf")
    sigma2 = float(r @ r / (len(r) - 6))
    JtJ_inv = np.linalg.pinv(J.T @ J)
    if sandwich:
        meat = np.einsum("i,ij,ik->jk", r ** 2, J, J) * len(r) / (len(r) - 6)
        return sigma2, JtJ_inv @ meat @ JtJ_inv, condition
    return sigma2, sigma2 * JtJ_inv, condition


def register_phantom(points_tracker, mesh, landmarks=None, T_init=None, n_starts=64, inlier_threshold=1e-3,
                     min_inlier_fraction=0.5, tip_radius=0.0, schedule=None, max_iterations=30,
                     max_condition=1e3, max_span_ratio=1.5, viewpoint=None, max_incidence=np.deg2rad(75.0),
                     covariance="gauss-newton"):
    """Register surface points digitised in the tracker frame to a phantom mesh.

    points_tracker: (N, 3) m, N ≥ 6, points on the phantom's surface (e.g. from
    :func:`tip_points_from_poses`). mesh: open3d legacy TriangleMesh in metres, a mesh path
    (metres) or a :class:`PhantomModel` (prepared once, for repeated calls).
    Start: ``T_init`` (4×4 guess of T_tracker_phantom); or ``landmarks``, a
    :class:`pipelines.io.PointPairs` or a pair (src, dst) of (M, 3) arrays, M ≥ 3, with src in
    mesh coordinates and dst in the tracker frame (m), fitted by :func:`register_rigid`;
    or neither: ``n_starts`` rotations over SO(3) (:func:`so3_starts`) with the points'
    centroid on the surface centroid, each refined, the best kept (least truncated squared
    distance, min(dᵢ, inlier_threshold)²).
    Refinement: point-to-plane ICP (Chen and Medioni, "Object modelling by registration of
    multiple range images", IVC 10(3), 1992; open3d legacy ``registration_icp``) with the
    tracker points as source and the dense surface sample as target, through ``schedule``
    (max correspondence distances, m; default :func:`default_schedule`), then up to three
    Gauss–Newton point-to-plane steps against the exact triangles, so the result does not
    depend on the sample density. Distances, inliers and covariance use the exact triangles.
    tip_radius: ball-tip radius (m); the points are then that far outside the surface.
    Returns a :class:`PhantomResult`. Raises :class:`RegistrationError` for too few points,
    NaN, points spanning more than ``max_span_ratio`` × the mesh's diagonal (None: no limit, for
    clouds that also hold background), fewer than ``min_inlier_fraction`` of points
    within ``inlier_threshold`` of the surface after ICP, or a pose the points do not fix
    (Jacobian condition number above ``max_condition``: e.g. points on one flat face).
    viewpoint: (3,) the sensor's origin in the points' frame (a camera cloud: zeros), or None;
    with it, a point counts (in the fit, the inliers and the score) only where its closest
    triangle faces the viewpoint within ``max_incidence`` (rad): see :func:`_surface_fit`.
    covariance: 'gauss-newton' (one noise level for all points) or 'sandwich' (per-point noise
    from the residuals): see :func:`_pose_covariance`.
    """
    import open3d as o3d

    model = prepare_phantom(mesh)
    tip_radius = float(tip_radius)
    if not (np.isfinite(tip_radius) and tip_radius >= 0 and inlier_threshold > 0):
        raise RegistrationError(f"phantom: need tip_radius >= 0 and inlier_threshold > 0, "
                                f"got {tip_radius}, {inlier_threshold}")
    P = _check_points(points_tracker, model, tip_radius, max_span_ratio)
    starts, start_kind, lm = _initial_poses(P, model, T_init, landmarks, n_starts)
    schedule = tuple(schedule) if schedule is not None else default_schedule(model, inlier_threshold)

    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    fine, coarse = _target_cloud(model.target, tip_radius), _target_cloud(model.coarse, tip_radius)
    stages = [(d, coarse if d >= 1.5 * model.coarse_spacing else fine) for d in schedule]
    view = None if viewpoint is None else (np.asarray(viewpoint, dtype=np.float64).reshape(3), np.cos(max_incidence))
    finals, fits, scores = [], [], []
    for T0 in starts:
        T, fit = _refine_exact(model, P, _icp(source, stages, T0, max_iterations), tip_radius, schedule[-1], view=view)
        finals.append(T)
        fits.append(fit)
        scores.append(np.mean(np.where(fit.usable, np.minimum(np.abs(fit.residuals), inlier_threshold),
                                       inlier_threshold) ** 2))
    best = int(np.argmin(scores))
    T_mt, fit = finals[best], fits[best]
    T_tp_all = geometry.invert_transform(np.array(finals))
    dt, dr = geometry.pose_error(T_tp_all, T_tp_all[best])
    agree = (dt <= AGREE_TRANSLATION_M) & (dr <= AGREE_ROTATION_RAD)
    runner_up = None
    if not agree.all():
        other = np.flatnonzero(~agree)[np.argmin(np.array(scores)[~agree])]
        runner_up = float(np.mean((np.abs(fits[other].residuals) <= inlier_threshold) & fits[other].usable))

    distances = np.abs(fit.residuals)
    inliers = (distances <= inlier_threshold) & fit.usable
    if inliers.mean() < min_inlier_fraction:
        raise RegistrationError(
            f"phantom: only {inliers.mean():.0%} of {len(P)} points lie within {inlier_threshold * 1e3:.2f} mm of the "
            f"surface after ICP (RMS {np.sqrt(np.mean(distances ** 2)) * 1e3:.2f} mm; need {min_inlier_fraction:.0%}): "
            "points not on this phantom, wrong units, or a start too far from the truth")
    if inliers.sum() < 7:
        raise RegistrationError(f"phantom: only {inliers.sum()} inliers; need at least 7 to fit 6 degrees of freedom")
    if covariance not in ("gauss-newton", "sandwich"):
        raise RegistrationError(f"phantom: covariance must be 'gauss-newton' or 'sandwich', got {covariance!r}")
    sigma2, cov, condition = _pose_covariance(P, fit, T_mt, inliers, sandwich=covariance == "sandwich")
    if condition > max_condition:
        raise RegistrationError(
            f"phantom: the points do not fix the pose (Jacobian condition number {condition:.3g} > "
            f"{max_condition:.3g}): "
            "they may lie on a flat, spherical or cylindrical patch; digitise points spread over curved features")
    T_tp = geometry.check_transform(T_tp_all[best])
    lm_rms = None
    if lm is not None:
        lm_rms = float(np.sqrt(np.mean(np.sum((geometry.transform_points(T_tp, lm[0]) - lm[1]) ** 2, axis=1))))
    return PhantomResult(T_tracker_phantom=T_tp, distances=distances, signed_distances=fit.residuals + tip_radius,
                         inliers=inliers, inlier_threshold_m=float(inlier_threshold), sigma_m=float(np.sqrt(sigma2)),
                         covariance=cov, condition=condition, start=start_kind, n_starts=len(starts),
                         n_agree=int(agree.sum()), runner_up_inlier_fraction=runner_up, landmark_rms_m=lm_rms,
                         tip_radius_m=tip_radius)


def register_phantom_files(points_path, mesh_path, landmarks_path=None, mesh_units="m", out_path=None, **options):
    """``ambfpp register phantom``: read the files, run :func:`register_phantom`, write the YAML.

    points_path: points CSV (:func:`pipelines.io.read_points`; in the tracker frame, or the frame its
    ``# frame:`` comment names, e.g. a reference marker's: the YAML's parent); mesh_path: mesh file read
    by :func:`load_mesh` with ``mesh_units``; landmarks_path: optional paired-point CSV
    (:func:`pipelines.io.read_point_pairs`) with src = mesh coordinates and dst = tracker
    coordinates, both in the file's declared units; out_path: where to write the transform YAML
    (the points' frame, default ``tracker``, → ``phantom``), or None. ``options`` go to :func:`register_phantom`.
    Returns the :class:`PhantomResult`.
    """
    from ..io import read_point_pairs, read_points_frame, write_transform_yaml

    points = read_points(points_path)
    mesh = load_mesh(mesh_path, units=mesh_units)
    landmarks = read_point_pairs(landmarks_path) if landmarks_path is not None else None
    result = register_phantom(points, mesh, landmarks=landmarks, **options)
    if out_path is not None:
        write_transform_yaml(out_path, result.to_record(read_points_frame(points_path) or "tracker", "phantom"))
    return result
