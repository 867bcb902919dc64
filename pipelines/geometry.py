"""The conventions of AMBF++, written once.

* A transform is a 4×4 float64 array ``T_a_b`` with ``p_a = T_a_b @ p_b``: the pose of
  frame b expressed in frame a. ``T_a_c = T_a_b @ T_b_c``. Translations in metres.
* Quaternions are ``[x, y, z, w]`` (Hamilton, as ROS and scipy), returned with ``w >= 0``.
  A name says ``wxyz`` where a formula needs the scalar first.
* Rotation angles are radians.
* Uncertainty of a pose uses one perturbation, everywhere: ``δ = [δt, δφ]`` (6,), translation
  first (metres) then rotation (radians), both in the parent frame, applied on the left and
  decoupled: ``perturb(T, δ) = (exp([δφ]×) R, t + δt)``. A 6×6 pose covariance is Cov(δ) in
  that order. :func:`pose_delta` is its inverse.

Every public function that takes a rotation, quaternion or transform from outside checks it
(``check_rotation``, ``check_quaternion``, ``check_transform``): NaN, wrong shape, a reflection,
or a deviation beyond the tolerance raises :class:`GeometryError` with what is wrong; a
deviation within the tolerance is repaired (re-orthonormalised or normalised).
Functions accept a single item or a stack (leading batch axes) unless stated otherwise.
"""

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import GeometryError

#: max |RᵀR − I| accepted (and repaired) by check_rotation
ROTATION_TOL = 1e-4
#: max | ‖q‖ − 1 | accepted (and normalised) by check_quaternion
QUATERNION_TOL = 1e-3
#: largest |coordinate| (metres) the toolkit accepts anywhere, from a file or an array: a tracker,
#: a robot or an operating room is never 10 km across, so a larger value is a unit slip or garbage
MAX_ABS_COORDINATE_M = 1e4


def _array(x, shape_tail, name):
    a = np.asarray(x, dtype=np.float64)
    if a.shape[a.ndim - len(shape_tail):] != shape_tail or a.ndim < len(shape_tail):
        raise GeometryError(f"{name}: expected shape (..., {', '.join(map(str, shape_tail))}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise GeometryError(f"{name}: contains NaN or infinity")
    return a


def nearest_rotation(M):
    """Nearest rotation matrix to ``M`` in the Frobenius norm (SVD polar decomposition).

    ``M = U S Vᵀ`` gives ``R = U diag(1, 1, det(U Vᵀ)) Vᵀ``: the determinant fix keeps R a
    proper rotation when M holds a reflection. Input (..., 3, 3); output (..., 3, 3).
    Reference: Higham, "Computing the polar decomposition", 1986.
    """
    M = _array(M, (3, 3), "matrix")
    U, _, Vt = np.linalg.svd(M)
    d = np.where(np.linalg.det(U @ Vt) < 0, -1.0, 1.0)
    D = np.zeros(M.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return U @ D @ Vt


def check_rotation(R, tol=ROTATION_TOL, name="rotation"):
    """Validate a rotation matrix (..., 3, 3) and return it re-orthonormalised.

    Raises GeometryError on NaN, wrong shape, det < 0, or max|RᵀR − I| > ``tol``.
    """
    R = _array(R, (3, 3), name)
    dev = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-1, -2))
    if np.any(dev > tol):
        raise GeometryError(f"{name}: not orthonormal (max |RᵀR − I| = {dev.max():.3g} > {tol:g})")
    if np.any(np.linalg.det(R) < 0):
        raise GeometryError(f"{name}: determinant is negative (a reflection, not a rotation)")
    return nearest_rotation(R)


def check_quaternion(q, tol=QUATERNION_TOL, name="quaternion_xyzw"):
    """Validate quaternions [x, y, z, w] (..., 4) and return them normalised.

    Raises GeometryError on NaN, wrong shape or | ‖q‖ − 1 | > ``tol``.
    """
    q = _array(q, (4,), name)
    n = np.linalg.norm(q, axis=-1)
    if np.any(np.abs(n - 1.0) > tol):
        bad = n.flat[np.argmax(np.abs(n - 1.0))]
        raise GeometryError(f"{name}: not a unit quaternion (norm {bad:.6g}, tolerance {tol:g})")
    return q / n[..., None]


def check_transform(T, tol=ROTATION_TOL, name="transform"):
    """Validate a rigid transform (..., 4, 4) and return it with its rotation re-orthonormalised.

    Raises GeometryError on NaN, wrong shape, a last row other than [0, 0, 0, 1], or a rotation
    block that fails :func:`check_rotation`.
    """
    T = _array(T, (4, 4), name)
    if T.size and np.abs(T[..., 3, :] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise GeometryError(f"{name}: last row must be [0, 0, 0, 1], got {T[..., 3, :].reshape(-1, 4)[0]}")
    out = T.copy()
    out[..., :3, :3] = check_rotation(T[..., :3, :3], tol, name + " rotation")
    return out


#: tolerance of check_covariance for symmetry and the smallest eigenvalue, relative to the largest entry
COVARIANCE_TOL = 1e-9


def check_covariance(C, size=6, tol=COVARIANCE_TOL, name="covariance"):
    """Validate a covariance matrix (size × size) and return it symmetrised.

    Raises GeometryError on a wrong shape, NaN or infinity, an asymmetry or a negative
    eigenvalue beyond ``tol`` times its largest |entry| (not positive semi-definite).
    """
    try:
        C = np.asarray(C, dtype=np.float64)
    except (TypeError, ValueError):
        raise GeometryError(f"{name}: expected a numeric {size}×{size} array") from None
    if C.shape != (size, size):
        raise GeometryError(f"{name}: expected shape ({size}, {size}), got {C.shape}")
    if not np.all(np.isfinite(C)):
        raise GeometryError(f"{name}: contains NaN or infinity")
    scale = max(np.abs(C).max(), 1e-300)
    asym = np.abs(C - C.T).max()
    if asym > tol * scale:
        raise GeometryError(f"{name}: not symmetric (max |C − Cᵀ| = {asym:.3g})")
    C = 0.5 * (C + C.T)
    w = np.linalg.eigvalsh(C)[0]
    if w < -tol * scale:
        raise GeometryError(f"{name}: not positive semi-definite (eigenvalue {w:.3g})")
    return C


def pose_covariance(sigma_translation_m, sigma_rotation_rad):
    """Diagonal pose covariance (6, 6) — translation then rotation, m² and rad² — from per-axis
    standard deviations (scalars, or (3,) each)."""
    st = np.broadcast_to(np.asarray(sigma_translation_m, dtype=np.float64), (3,))
    sr = np.broadcast_to(np.asarray(sigma_rotation_rad, dtype=np.float64), (3,))
    return np.diag(np.concatenate([st, sr]) ** 2)


class PoseSigmas:
    """Mixin for a result with a 6×6 pose ``covariance`` (translation then rotation, m and rad):
    the per-axis standard deviations."""

    @property
    def std_translation_m(self):
        """Per-axis σ (3,) of the translation, m."""
        return np.sqrt(np.clip(np.diag(self.covariance)[:3], 0, None))

    @property
    def std_rotation_rad(self):
        """Per-axis σ (3,) of the rotation, rad."""
        return np.sqrt(np.clip(np.diag(self.covariance)[3:], 0, None))


def make_transform(R=None, t=None):
    """Build 4×4 transforms from rotations (..., 3, 3) and translations (..., 3) in metres.

    Either may be omitted (identity / zero). Batch shapes broadcast.
    """
    R = np.eye(3) if R is None else check_rotation(R)
    t = np.zeros(3) if t is None else _array(t, (3,), "translation")
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T):
    """Inverse of rigid transforms (..., 4, 4): ``T_b_a`` from ``T_a_b`` (Rᵀ, −Rᵀt)."""
    T = _array(T, (4, 4), "transform")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros(T.shape)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def compose(*transforms):
    """Compose transforms left to right: ``compose(T_a_b, T_b_c) == T_a_c``."""
    if not transforms:
        return np.eye(4)
    out = _array(transforms[0], (4, 4), "transform 0")
    for i, T in enumerate(transforms[1:], 1):
        out = out @ _array(T, (4, 4), f"transform {i}")
    return out


def transform_points(T, p):
    """Apply transforms (..., 4, 4) to points (..., 3): ``R p + t``. Works for affine T too."""
    T = _array(T, (4, 4), "transform")
    p = _array(p, (3,), "points")
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


def quat_to_matrix(q_xyzw):
    """Rotation matrices (..., 3, 3) from unit quaternions [x, y, z, w] (..., 4), checked first."""
    q = check_quaternion(q_xyzw)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R):
    """Unit quaternions [x, y, z, w] with w >= 0 (..., 4) from rotation matrices (..., 3, 3)."""
    R = check_rotation(R)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(R.shape[:-2] + (4,))
    return np.where(q[..., 3:4] < 0, -q, q)


def pose_to_transform(t, q_xyzw):
    """4×4 transforms from translations (..., 3) in metres and quaternions [x, y, z, w] (..., 4)."""
    return make_transform(quat_to_matrix(q_xyzw), t)


def transform_to_pose(T):
    """(translation (..., 3), quaternion xyzw (..., 4)) of rigid transforms (..., 4, 4)."""
    T = check_transform(T)
    return T[..., :3, 3].copy(), matrix_to_quat(T[..., :3, :3])


def rotation_angle(R):
    """Rotation angle in radians, in [0, π], of rotation matrices (..., 3, 3).

    Uses atan2(‖axis·sinθ‖, cosθ), accurate near 0 and near π, unlike arccos of the trace.
    """
    R = _array(R, (3, 3), "rotation")
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    s = 0.5 * np.linalg.norm(
        np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1), axis=-1)
    return np.arctan2(s, c)


def pose_error(T_a, T_b):
    """Translation distance (m) and rotation angle (rad) between poses (..., 4, 4).

    Both poses are of the same frame in the same parent: the translation error is
    ‖t_a − t_b‖ and the rotation error is the angle of R_aᵀ R_b.
    """
    T_a = _array(T_a, (4, 4), "T_a")
    T_b = _array(T_b, (4, 4), "T_b")
    dt = np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1)
    dR = np.swapaxes(T_a[..., :3, :3], -1, -2) @ T_b[..., :3, :3]
    return dt, rotation_angle(dR)


def average_quaternions(q_xyzw, weights=None):
    """Weighted average rotation of quaternions [x, y, z, w] (N, 4); returns (4,), w >= 0.

    The eigenvector of the largest eigenvalue of M = Σ wᵢ qᵢ qᵢᵀ: the rotation that maximises
    the weighted sum of squared cosines of the half angles. Insensitive to the sign of each qᵢ.
    Reference: Markley, Cheng, Crassidis, Oshman, "Averaging Quaternions", JGCD 30(4), 2007.
    """
    q = check_quaternion(np.atleast_2d(q_xyzw))
    if q.ndim != 2 or len(q) == 0:
        raise GeometryError("average_quaternions: expected a non-empty (N, 4) array")
    w = np.ones(len(q)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(q),) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise GeometryError("average_quaternions: weights must be N finite non-negative numbers, not all zero")
    M = np.einsum("n,ni,nj->ij", w, q, q)
    _, vecs = np.linalg.eigh(M)
    avg = vecs[:, -1]
    return avg if avg[3] >= 0 else -avg


def mean_pose(T):
    """Mean of rigid transforms (N, 4, 4): arithmetic mean translation and the quaternion mean
    rotation (:func:`average_quaternions`, Markley et al. 2007). Returns (T_mean (4, 4), max
    translation deviation m, max rotation deviation rad)."""
    T = np.asarray(T, dtype=np.float64)
    t, q = transform_to_pose(T)
    T_mean = pose_to_transform(t.mean(axis=0), average_quaternions(q))
    dt, dr = pose_error(T, T_mean)
    return T_mean, float(dt.max()), float(dr.max())


def slerp_quaternions(q0_xyzw, q1_xyzw, u):
    """Spherical linear interpolation from q0 (u = 0) to q1 (u = 1) along the shorter arc.

    q0, q1: (..., 4) xyzw; u: scalar or (...,) fraction. Returns (..., 4), w >= 0.
    Reference: Shoemake, "Animating rotation with quaternion curves", SIGGRAPH 1985.
    """
    q0 = check_quaternion(q0_xyzw)
    q1 = check_quaternion(q1_xyzw)
    u = np.asarray(u, dtype=np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    small = theta < 1e-8
    sin_t = np.where(small, 1.0, np.sin(theta))
    a = np.where(small, 1.0 - u, np.sin((1.0 - u) * theta) / sin_t)
    b = np.where(small, u, np.sin(u * theta) / sin_t)
    q = a * q0 + b * q1
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def interpolate_poses(times, T, query_times):
    """Poses at ``query_times`` from a timestamped trajectory, by slerp and linear translation.

    times: (N,) strictly increasing seconds; T: (N, 4, 4) rigid; query_times: (M,) within
    [times[0], times[-1]] (a query outside raises GeometryError: no extrapolation).
    Returns (M, 4, 4).
    """
    t = np.asarray(times, dtype=np.float64)
    T = check_transform(T)
    tq = np.atleast_1d(np.asarray(query_times, dtype=np.float64))
    if t.ndim != 1 or len(t) < 2 or T.shape != (len(t), 4, 4):
        raise GeometryError(f"interpolate_poses: need N >= 2 times and (N, 4, 4) poses, got {t.shape} and {T.shape}")
    if not np.all(np.diff(t) > 0):
        raise GeometryError("interpolate_poses: times must be strictly increasing")
    if not np.all(np.isfinite(tq)) or tq.min() < t[0] or tq.max() > t[-1]:
        raise GeometryError(
            f"interpolate_poses: query times must lie in [{t[0]:.6f}, {t[-1]:.6f}] s, got [{tq.min():.6f}, {tq.max():.6f}]")
    i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
    u = (tq - t[i]) / (t[i + 1] - t[i])
    q = matrix_to_quat(T[:, :3, :3])
    trans = (1.0 - u)[:, None] * T[i, :3, 3] + u[:, None] * T[i + 1, :3, 3]
    return make_transform(quat_to_matrix(slerp_quaternions(q[i], q[i + 1], u)), trans)


def skew(v):
    """The 3×3 cross-product matrix [v]× of vectors (..., 3): [v]× w = v × w."""
    v = _array(v, (3,), "vector")
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def so3_exp(phi):
    """Rotation matrices (..., 3, 3) from rotation vectors (..., 3) (axis × angle, radians)."""
    phi = _array(phi, (3,), "rotation vector")
    return Rotation.from_rotvec(phi.reshape(-1, 3)).as_matrix().reshape(phi.shape[:-1] + (3, 3))


def so3_log(R):
    """Rotation vectors (..., 3) (axis × angle, angle in [0, π]) of rotation matrices (..., 3, 3)."""
    R = check_rotation(R)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def perturb(T, delta):
    """Apply the toolkit's pose perturbation δ = [δt, δφ] (..., 6) to T (..., 4, 4):
    R' = exp([δφ]×) R, t' = t + δt (parent frame, left, decoupled)."""
    T = _array(T, (4, 4), "transform")
    delta = _array(delta, (6,), "perturbation")
    out = np.array(np.broadcast_to(T, np.broadcast_shapes(T.shape, delta.shape[:-1] + (4, 4))))
    out[..., :3, :3] = so3_exp(delta[..., 3:]) @ T[..., :3, :3]
    out[..., :3, 3] = T[..., :3, 3] + delta[..., :3]
    return out


def pose_delta(T_a, T_b):
    """The perturbation δ (..., 6) with ``perturb(T_b, δ) == T_a``: [t_a − t_b, log(R_a R_bᵀ)]."""
    T_a = _array(T_a, (4, 4), "T_a")
    T_b = _array(T_b, (4, 4), "T_b")
    dR = T_a[..., :3, :3] @ np.swapaxes(T_b[..., :3, :3], -1, -2)
    return np.concatenate([T_a[..., :3, 3] - T_b[..., :3, 3], so3_log(dR)], axis=-1)
