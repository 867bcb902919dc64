"""Surface registration: a point cloud in a camera's frame (a stereo reconstruction, a depth
network's output, a scanner's cloud) fitted to the phantom's mesh, giving ``T_cam_phantom``
(``p_cam = T_cam_phantom @ p_mesh``).

The fit itself is :func:`pipelines.registration.phantom.register_phantom` (robust point-to-plane
ICP, multi-start over SO(3), Gauss–Newton on the exact triangles, covariance and condition
check); this module makes a camera cloud fit for it:

* **Voxel downsampling** to one point per ``voxel_m`` cube (the most confident point of the
  voxel, else the one nearest the voxel's mean: a real measured point, not an average, which
  would sit inside a curved surface). A stereo matcher's errors are correlated over its block
  (SGBM: a few pixels, ≈ 1 mm on the surface at 250 mm from a 1800 px microscope), so only
  points about that far apart are roughly independent; the covariance from the residuals
  assumes independent points and is only honest at that spacing (denser points
  would shrink it by the square root of the points per block, without the pose getting any
  better). Then at most ``max_points`` are kept, chosen by numpy ``default_rng(seed)``.
* **Trimming**: points off the mesh (the drape, the table, instruments) are outliers; the
  inliers are the points within ``inlier_threshold`` of the surface after the fit whose
  nearest face faces the camera (within ``max_incidence_deg``: a camera sees no back faces,
  and next to a wall seen at a grazing angle the drape is indistinguishable from the wall), and
  at least ``min_overlap`` of the cloud must be inliers. The fit and its covariance (the
  sandwich estimate, as the noise differs from point to point) use the inliers only.
* **Initialisation**: ``T_init`` (a guess of T_cam_phantom), ``landmarks`` (mesh ↔ camera
  point pairs), or a multi-start search (``n_starts`` rotations) on a sparse copy of the cloud
  (``search_voxel_m``), its best pose then refined on the full cloud.
* **Refusals** (:class:`pipelines.errors.RegistrationError`, never a silent pose): an empty
  cloud, too few points, a flat (or line-like) cloud, a cloud whose extent is ~1000× (or
  1/1000) the mesh's (wrong units), too little overlap after the search (naming the fraction
  and the RMS), a pose the inliers do not fix (condition number).

:func:`register_surface_files` is ``ambfpp register surface``.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import geometry
from ..errors import RegistrationError
from ..io import TransformRecord
from .phantom import (PhantomResult, ambiguity_warning, default_schedule, point_array, prepare_phantom,
                      register_phantom)

#: fewest points (after downsampling) a cloud must keep
MIN_POINTS = 30
#: a cloud whose smallest principal spread is below this fraction of the middle one is flat
FLAT_RATIO = 0.01
#: the widest ICP correspondence distance from T_init or landmarks, as a fraction of the mesh's
#: diagonal (wider would let the background pull a good start away)
INIT_REACH = 0.05
#: a cloud spanning more than this many times the mesh's diagonal (or less than its inverse) has wrong units
UNITS_RATIO = 30.0


@dataclass
class SurfaceResult(geometry.PoseSigmas):
    """Result of :func:`register_surface`.

    T_cam_phantom: 4×4, p_cam = T @ p_mesh. covariance: 6×6 Cov([δt, δφ]) of T_cam_phantom
    (camera frame, the geometry.perturb convention; the sandwich estimate over the inliers, see
    the module docstring on the voxel spacing). inlier_fraction: share of the used points within
    inlier_threshold_m of the surface; rms_m: RMS distance of the inliers (m); sigma_m: noise
    along the normal estimated from them; n_points: points used (after voxel downsampling and
    the cap); n_input: finite points given; voxel_m; condition: the fit's Jacobian condition
    number; start: 'initial', 'landmarks' or 'global'; n_starts, n_agree: starts of the search
    and how many ended at the best pose (within 1 mm / 1°); runner_up_inlier_fraction: the best
    pose found elsewhere by the search (None if all agreed); fit: the full
    :class:`pipelines.registration.phantom.PhantomResult` of the final refinement (per-point
    distances of the used points).
    """

    T_cam_phantom: np.ndarray
    covariance: np.ndarray
    inlier_fraction: float
    rms_m: float
    sigma_m: float
    n_points: int
    n_input: int
    voxel_m: float
    inlier_threshold_m: float
    condition: float
    start: str
    n_starts: int
    n_agree: int
    runner_up_inlier_fraction: float
    fit: PhantomResult

    def summary(self):
        """One line for a person (mm, degrees, %)."""
        line = (f"surface registration ({self.start} start): {self.n_points} of {self.n_input} points used "
                f"({self.voxel_m * 1e3:g} mm voxels), {self.inlier_fraction:.1%} within "
                f"{self.inlier_threshold_m * 1e3:.2f} mm of the mesh, inlier RMS {self.rms_m * 1e3:.3f} mm, "
                f"σ translation {np.sqrt(np.sum(self.std_translation_m ** 2)) * 1e3:.3f} mm, "
                f"rotation {np.degrees(np.sqrt(np.sum(self.std_rotation_rad ** 2))):.4f}°")
        if self.start == "global":
            line += f", {self.n_agree} of {self.n_starts} starts agreed"
        return line + ambiguity_warning(self.runner_up_inlier_fraction, self.inlier_fraction, "the search points",
                                        "the visible part of the shape is ambiguous, give --init or --landmarks")

    def to_record(self, parent="camera", child="phantom"):
        """A :class:`TransformRecord` (rigid, with the covariance) for
        :func:`pipelines.io.write_transform_yaml`."""
        residuals = {"rms_inliers_m": self.rms_m, "inlier_fraction": self.inlier_fraction,
                     "inlier_threshold_m": self.inlier_threshold_m, "sigma_m": self.sigma_m}
        extra = {"start": self.start, "n_starts": self.n_starts, "n_agree": self.n_agree,
                 "condition": self.condition, "n_input_points": self.n_input, "voxel_m": self.voxel_m,
                 "covariance_note": "sandwich estimate (J^T J)^-1 (sum r_i^2 J_i^T J_i) (J^T J)^-1 over the inliers, "
                                    "points one voxel apart taken as independent (geometry.perturb convention, "
                                    "camera frame)"}
        if self.runner_up_inlier_fraction is not None:
            extra["runner_up_inlier_fraction"] = self.runner_up_inlier_fraction
        return TransformRecord(matrix=self.T_cam_phantom, parent=parent, child=child,
                               method="surface-point-to-plane-icp", n_samples=self.n_points, transform_type="rigid",
                               residuals=residuals, covariance=self.covariance, extra=extra)


# --------------------------------------------------------------------------- the cloud
def voxel_downsample(points, voxel_m, confidence=None):
    """Indices (sorted) of one point per occupied ``voxel_m`` cube: the most confident one (ties
    and no confidence: the one nearest the voxel's mean). points (N, 3) m; confidence (N,) or
    None (higher = better). Deterministic."""
    P = np.asarray(points, dtype=np.float64)
    cells = np.floor((P - P.min(axis=0)) / voxel_m).astype(np.int64)
    dims = cells.max(axis=0) + 1
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    means = np.stack([np.bincount(inv, P[:, k], len(counts)) for k in range(3)], axis=1) / counts[:, None]
    dist = np.sum((P - means[inv]) ** 2, axis=1)
    conf = np.zeros(len(P)) if confidence is None else -np.asarray(confidence, dtype=np.float64)
    order = np.lexsort((dist, conf, inv))            # by voxel, then confidence (desc), then distance
    first = np.r_[True, inv[order][1:] != inv[order][:-1]]
    return np.sort(order[first])


def _principal_spreads(P):
    """Standard deviations (3,) of the points along their principal axes, largest first."""
    return np.sqrt(np.clip(np.linalg.eigvalsh(np.cov((P - P.mean(axis=0)).T))[::-1], 0, None))


def _robust_diagonal(P):
    """Bounding-box diagonal of the central 96 % of the points along each axis (m): a few stray
    points (a stereo matcher's mismatches) do not set it."""
    lo, hi = np.percentile(P, [2, 98], axis=0)
    return float(np.linalg.norm(hi - lo))


def _check_cloud(points, confidence):
    P = point_array(points, "surface")
    if len(P) == 0:
        raise RegistrationError("surface: the cloud is empty (no points)")
    ok = np.all(np.isfinite(P), axis=1)
    if confidence is not None:
        confidence = np.asarray(confidence, dtype=np.float64).reshape(-1)
        if len(confidence) != len(P):
            raise RegistrationError(f"surface: {len(confidence)} confidences for {len(P)} points")
        ok &= np.isfinite(confidence)
        confidence = confidence[ok]
    if not ok.any():
        raise RegistrationError(f"surface: the cloud is empty: all {len(P)} points have NaN or infinite coordinates")
    return P[ok], confidence


def _check_units(P, model):
    """Refuse a cloud whose extent says wrong units."""
    span, diag = _robust_diagonal(P), model.diagonal
    if span > UNITS_RATIO * diag or span < diag / UNITS_RATIO:
        raise RegistrationError(
            f"surface: the cloud spans {span:.4g} m but the mesh {diag:.4g} m ({span / diag:.3g}×): wrong units? "
            "(a cloud in mm read as m is 1000× too large: --cloud-units mm; check --mesh-units too)")


def _check_shape(P):
    """Refuse a cloud that is flat or a line."""
    s = _principal_spreads(P)
    if s[2] < FLAT_RATIO * s[1] or s[1] < FLAT_RATIO * s[0]:
        what = "a line" if s[1] < FLAT_RATIO * s[0] else "flat"
        raise RegistrationError(
            f"surface: the cloud is {what} (principal spreads {s[0] * 1e3:.3g}, {s[1] * 1e3:.3g}, "
            f"{s[2] * 1e3:.3g} mm): "
            "a plane fixes only 3 of 6 degrees of freedom (it can slide and turn in itself); the cloud must "
            "cover curved or stepped parts of the phantom")


def downsample_cloud(P, voxel_m, max_points, confidence=None, seed=0):
    """Indices (sorted) of the points :func:`register_surface` fits: one per ``voxel_m`` cube
    (:func:`voxel_downsample`), then at most ``max_points`` of those (numpy default_rng(seed))."""
    idx = voxel_downsample(P, voxel_m, confidence)
    if len(idx) > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_points, replace=False))
    return idx


# --------------------------------------------------------------------------- registration
def _no_overlap(n, fraction, rms_all, rms_inliers, threshold, start, min_overlap):
    within = f", of those within {rms_inliers * 1e3:.3f} mm" if np.isfinite(rms_inliers) else ""
    return RegistrationError(
        f"surface: only {fraction:.1%} of the {n} cloud points lie within {threshold * 1e3:.2f} mm of the mesh after "
        f"the {start} start (RMS distance of all points {rms_all * 1e3:.2f} mm{within}); need {min_overlap:.0%}: the "
        "cloud does not show this phantom, is far from it (a wrong --init), or holds mostly background (crop it, or "
        "lower --min-overlap)")


def _refine(P, model, T0, start, schedule, min_overlap, options):
    """:func:`register_phantom` from T0 through ``schedule``; when too few points are near the
    mesh for it to fit at all, the overlap error with the figures at T0."""
    import open3d as o3d

    try:
        return register_phantom(P, model, T_init=T0, schedule=schedule, **options)
    except RegistrationError:
        y = geometry.transform_points(geometry.invert_transform(T0), P).astype(np.float32)
        d = model.scene.compute_distance(o3d.core.Tensor(y)).numpy().astype(np.float64)
        near = d <= options["inlier_threshold"]
        if near.sum() >= MIN_POINTS:
            raise
        rms_near = float(np.sqrt(np.mean(d[near] ** 2))) if near.any() else float("nan")
        raise _no_overlap(len(P), float(near.mean()), float(np.sqrt(np.mean(d ** 2))), rms_near,
                          options["inlier_threshold"], start, min_overlap) from None


def register_surface(points_cam, mesh, T_init=None, landmarks=None, voxel_m=1e-3, max_points=20000, min_overlap=0.3,
                     inlier_threshold=1e-3, n_starts=32, seed=0, *, confidence=None, search_voxel_m=4e-3,
                     search_points=600, max_incidence_deg=75.0, max_condition=1e3) -> SurfaceResult:
    """Register a camera-frame point cloud to a phantom mesh: T_cam_phantom with its covariance.

    points_cam: (N, 3) m in the camera frame (non-finite rows are left out); mesh: open3d legacy
    TriangleMesh (m), a mesh path (m) or a prepared :class:`pipelines.registration.phantom.PhantomModel`.
    T_init: 4×4 guess of T_cam_phantom, within a few mm and degrees (ICP reaches
    INIT_REACH × the mesh diagonal from it); landmarks: :class:`pipelines.io.PointPairs` (src =
    mesh, dst = camera, m, ≥ 3); neither: multi-start search. voxel_m: downsampling cube (m, see
    the module docstring); max_points: cap after it; min_overlap: least share of the used points
    that must lie within ``inlier_threshold`` (m) of the surface; n_starts: rotations of the
    search (:func:`pipelines.registration.phantom.so3_starts`), run on the cloud downsampled to
    ``search_voxel_m`` and at most ``search_points`` points; seed: numpy default_rng seed of
    the caps. confidence: (N,) per point (higher is better) or None: picks the point kept in
    each voxel. max_incidence_deg: a point counts only where the mesh faces the camera (the
    frame's origin) within this angle (no back faces; no grazing walls, beside which a drape
    passes for the surface). max_condition: see :func:`register_phantom`.

    Method: the search is :func:`register_phantom` (centroids aligned, point-to-plane ICP from each
    rotation, the least truncated squared distance kept); the refinement is
    :func:`register_phantom` from that pose (or from T_init / the landmarks' fit, first through
    INIT_REACH × diagonal and 4 × inlier_threshold) on the full downsampled cloud with the
    correspondence distances 4, 2 and 1 × inlier_threshold, so its last Gauss–Newton steps on
    the exact triangles (Chen and Medioni 1992 point-to-plane) use only points within
    inlier_threshold on faces that face the camera: the trimming of the drape and of everything
    else off the mesh. The covariance is the sandwich estimate over those points (the noise of a
    camera cloud differs from point to point). Returns a :class:`SurfaceResult`; raises
    RegistrationError (see the module docstring).
    """
    if not (voxel_m > 0 and search_voxel_m > 0 and inlier_threshold > 0 and 0 < min_overlap <= 1):
        raise RegistrationError(f"surface: need voxel_m, search_voxel_m, inlier_threshold > 0 and min_overlap in "
                                f"(0, 1], got {voxel_m}, {search_voxel_m}, {inlier_threshold}, {min_overlap}")
    if T_init is not None and landmarks is not None:
        raise RegistrationError("surface: give either T_init or landmarks, not both")
    if int(max_points) < MIN_POINTS or int(search_points) < MIN_POINTS:
        raise RegistrationError(f"surface: max_points and search_points must be >= {MIN_POINTS}, "
                                f"got {max_points}, {search_points}")
    model = prepare_phantom(mesh)
    P_all, conf = _check_cloud(points_cam, confidence)
    _check_units(P_all, model)
    P = P_all[downsample_cloud(P_all, voxel_m, int(max_points), conf, seed)]
    if len(P) < MIN_POINTS:
        raise RegistrationError(f"surface: only {len(P)} points after {voxel_m * 1e3:g} mm voxel downsampling "
                                f"({len(P_all)} given); need at least {MIN_POINTS} spread over the phantom")
    _check_shape(P)
    common = dict(inlier_threshold=inlier_threshold, min_inlier_fraction=0.0, max_condition=np.inf,
                  max_span_ratio=None, viewpoint=np.zeros(3), max_incidence=np.deg2rad(max_incidence_deg),
                  covariance="sandwich")
    n_agree, runner_up = 1, None
    if T_init is None and landmarks is None:
        Q = P[downsample_cloud(P, max(search_voxel_m, voxel_m), int(search_points), seed=seed)]
        if len(Q) < MIN_POINTS:
            Q = P
        search = register_phantom(Q, model, n_starts=int(n_starts),
                                  schedule=default_schedule(model, 2 * inlier_threshold), **common)
        T_start, start, n_tried = search.T_tracker_phantom, "global", search.n_starts
        n_agree, runner_up = search.n_agree, search.runner_up_inlier_fraction
        fit = _refine(P, model, T_start, "global", (4 * inlier_threshold, 2 * inlier_threshold, inlier_threshold),
                      min_overlap, common)
    else:
        start = "landmarks" if T_init is None else "initial"
        if T_init is None:
            fit = register_phantom(P, model, landmarks=landmarks, schedule=(INIT_REACH * model.diagonal,
                                                                            4 * inlier_threshold), **common)
            T_init = fit.T_tracker_phantom
        else:
            T_init = _refine(P, model, T_init, start, (INIT_REACH * model.diagonal, 4 * inlier_threshold),
                             min_overlap, common).T_tracker_phantom
        n_tried = 1
        fit = _refine(P, model, T_init, start, (4 * inlier_threshold, 2 * inlier_threshold, inlier_threshold),
                      min_overlap, common)
    if fit.inlier_fraction < min_overlap:
        raise _no_overlap(len(P), fit.inlier_fraction, fit.rms_m, fit.rms_inliers_m, inlier_threshold, start,
                          min_overlap)
    if fit.inliers.sum() < MIN_POINTS:
        raise RegistrationError(f"surface: only {int(fit.inliers.sum())} points on the mesh; need {MIN_POINTS}")
    if not fit.condition <= max_condition:
        raise RegistrationError(
            f"surface: the points on the mesh do not fix the pose (Jacobian condition number {fit.condition:.3g} > "
            f"{max_condition:.3g}): they may cover only a flat, spherical or cylindrical part of it")
    return SurfaceResult(T_cam_phantom=fit.T_tracker_phantom, covariance=fit.covariance,
                         inlier_fraction=fit.inlier_fraction, rms_m=fit.rms_inliers_m, sigma_m=fit.sigma_m,
                         n_points=len(P), n_input=len(P_all), voxel_m=float(voxel_m),
                         inlier_threshold_m=float(inlier_threshold), condition=fit.condition, start=start,
                         n_starts=n_tried, n_agree=n_agree, runner_up_inlier_fraction=runner_up, fit=fit)


def register_surface_files(cloud_path, mesh_path, out_path=None, mesh_units="m", init_path=None, landmarks_path=None,
                           cloud_units=None, parent="camera", child="phantom", **options) -> SurfaceResult:
    """``ambfpp register surface``: read the cloud (:func:`pipelines.io.read_cloud`: PLY, PCD,
    NPY in ``cloud_units``, default the file's declaration or m) and the mesh
    (:func:`pipelines.io.mesh.load_mesh` in ``mesh_units``), run :func:`register_surface` from
    the transform YAML ``init_path`` (T_cam_phantom) or the paired-point CSV ``landmarks_path``
    (src = mesh, dst = camera) or a search, write the transform YAML ``parent`` → ``child`` to
    ``out_path`` (if given). ``options`` go to :func:`register_surface`. Returns the result.
    """
    from ..errors import AmbfppError
    from ..io import read_cloud, read_point_pairs, read_transform_yaml, write_transform_yaml
    from ..io.mesh import load_mesh

    if init_path is not None and landmarks_path is not None:
        raise AmbfppError("register surface: give --init or --landmarks, not both")
    cloud = read_cloud(cloud_path, units=cloud_units)
    mesh = load_mesh(mesh_path, units=mesh_units)
    T_init = landmarks = None
    if init_path is not None:
        rec = read_transform_yaml(init_path)
        if rec.transform_type != "rigid":
            raise AmbfppError(f"{init_path}: --init must be a rigid transform (T_cam_phantom), got "
                              f"{rec.transform_type!r}")
        T_init = rec.matrix
    if landmarks_path is not None:
        landmarks = read_point_pairs(landmarks_path)
    try:
        result = register_surface(cloud.points, mesh, T_init=T_init, landmarks=landmarks,
                                  confidence=cloud.confidence, **options)
    except RegistrationError as e:
        dropped = f" ({cloud.n_dropped} rows with NaN left out)" if cloud.n_dropped else ""
        raise RegistrationError(f"{Path(cloud_path)}{dropped}: {e}") from None
    if out_path is not None:
        write_transform_yaml(out_path, result.to_record(parent, child))
    return result
