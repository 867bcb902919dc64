"""Paired point-set registration: find T with dst ≈ T(src).

Every function takes ``src`` and ``dst`` (N, 3) in metres and optional per-point ``weights``
(N,), and returns a :class:`RegistrationResult` whose ``matrix`` is ``T_dst_src``.
Degenerate input raises :class:`RegistrationError` saying why.
"""

from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..errors import RegistrationError
from ..io import TransformRecord

#: relative singular value below which a point set counts as collinear / coplanar: a condition
#: number above 1e6 means the spread across the thinnest direction is below what the input's
#: precision resolves (9 decimals over a few centimetres is already 1e-7 relative)
DEGENERACY_TOL = 1e-6
#: coordinates beyond this (metres) are refused as physically absurd (a unit slip, or garbage)
MAX_COORDINATE_M = geometry.MAX_ABS_COORDINATE_M


@dataclass
class AffineDecomposition:
    """Affine 3×3 block M, described two ways.

    ``rotation``: nearest rotation to M (polar decomposition), used for projection to rigid.
    ``scales`` and ``shear`` (xy, xz, yz): from M = Q·diag(scales)·S with S unit upper
    triangular (QR; Spencer Thomas, "Decomposing a matrix into simple transformations",
    Graphics Gems II, 1991). ``principal_scales``: singular values of M, largest first.
    """

    rotation: np.ndarray
    scales: np.ndarray
    shear: np.ndarray
    principal_scales: np.ndarray


@dataclass
class RegistrationResult:
    """Result of a point registration.

    matrix: T_dst_src (4×4); method; transform_type ('rigid', 'similarity', 'affine');
    residuals: dst − T(src) per point (N, 3) in metres; distances: their norms (N,);
    fre_rms: weighted RMS of distances (m); weights (N,); scale (similarity, else 1);
    decomposition (affine only); condition: condition number of the centred source points.
    """

    matrix: np.ndarray
    method: str
    transform_type: str
    residuals: np.ndarray
    weights: np.ndarray
    src_centroid: np.ndarray
    dst_centroid: np.ndarray
    condition: float
    scale: float = 1.0
    decomposition: AffineDecomposition = None
    distances: np.ndarray = field(init=False)
    fre_rms: float = field(init=False)

    def __post_init__(self):
        self.distances = np.linalg.norm(self.residuals, axis=1)
        self.fre_rms = float(np.sqrt(np.sum(self.weights * self.distances ** 2) / np.sum(self.weights)))

    @property
    def n_points(self):
        return len(self.residuals)

    def apply(self, points):
        """Map points (..., 3) from the source frame to the destination frame."""
        return geometry.transform_points(self.matrix, points)

    def to_rigid(self):
        """Project to the nearest rigid transform: M → its nearest rotation R, and the
        translation that keeps the weighted source centroid on the destination centroid."""
        R = geometry.nearest_rotation(self.matrix[:3, :3])
        return geometry.make_transform(R, self.dst_centroid - R @ self.src_centroid)

    def to_record(self, parent="dst", child="src"):
        extra = {}
        if self.decomposition is not None:
            d = self.decomposition
            extra["decomposition"] = {"scales": d.scales.tolist(), "shear_xy_xz_yz": d.shear.tolist(),
                                      "principal_scales": d.principal_scales.tolist()}
        if self.transform_type == "similarity":
            extra["scale"] = self.scale
        return TransformRecord(
            matrix=self.matrix, parent=parent, child=child, method=self.method, n_samples=self.n_points,
            transform_type=self.transform_type,
            residuals={"fre_rms_m": self.fre_rms, "fre_max_m": float(self.distances.max()),
                       "fre_mean_m": float(self.distances.mean())},
            extra=extra)


def _prepare(src, dst, weights, min_points, method):
    """Check inputs; return float arrays, weights and the weighted centroids."""
    try:
        a = np.asarray(src, dtype=np.float64)
        b = np.asarray(dst, dtype=np.float64)
    except (TypeError, ValueError):
        raise RegistrationError(f"{method}: points must be numeric (N, 3) arrays") from None
    if a.ndim != 2 or a.shape[1] != 3 or b.ndim != 2 or b.shape[1] != 3:
        raise RegistrationError(f"{method}: points must be (N, 3) arrays, got src {a.shape} and dst {b.shape}")
    if a.shape != b.shape:
        raise RegistrationError(f"{method}: src and dst differ in length ({len(a)} vs {len(b)} points)")
    if a.size and not (np.abs(a).max() <= MAX_COORDINATE_M and np.abs(b).max() <= MAX_COORDINATE_M):  # NaN fails
        _refuse_coordinates(a, b, method)
    if weights is None:
        w = np.ones(len(a))
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (len(a),) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise RegistrationError(f"{method}: weights must be {len(a)} finite non-negative numbers")
    n_used = int(np.count_nonzero(w))
    if n_used < min_points:
        raise RegistrationError(f"{method}: needs at least {min_points} points with non-zero weight, got {n_used}")
    ca = w @ a / w.sum()
    cb = w @ b / w.sum()
    return a, b, w, ca, cb


def _refuse_coordinates(a, b, method):
    """Raise for the points of ``a`` or ``b`` that are not finite or beyond MAX_COORDINATE_M."""
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        rows = np.flatnonzero(~(np.isfinite(a).all(1) & np.isfinite(b).all(1)))
        raise RegistrationError(f"{method}: NaN or infinity in point(s) {rows[:10].tolist()}")
    big = np.flatnonzero((np.abs(a) > MAX_COORDINATE_M).any(1) | (np.abs(b) > MAX_COORDINATE_M).any(1))
    raise RegistrationError(f"{method}: coordinates beyond {MAX_COORDINATE_M:g} m in point(s) {big[:10].tolist()}; "
                            "the points are in metres (a file in mm says so with '# units: mm')")


def _spread(centred, w):
    """Singular values of the weighted centred points, largest first."""
    return np.linalg.svd(np.sqrt(w)[:, None] * centred, compute_uv=False)


def _check_rank(centred, w, need, method, which):
    """Raise unless the centred points span ``need`` dimensions; return their condition number."""
    s = _spread(centred, w)
    s0 = float(s[0])
    rank = sum(float(v) > DEGENERACY_TOL * s0 for v in s) if s0 > 0 else 0
    if rank < need:
        shape = ("all at one location", "collinear", "coplanar")[rank]
        cond = s[0] / s[need - 1] if s[need - 1] > 0 else float("inf")
        raise RegistrationError(f"{method}: {which} points are {shape}: condition number {cond:.3g} > "
                                f"{1 / DEGENERACY_TOL:.0e}, so the transform is not determined "
                                f"(singular values {np.array2string(s, precision=3)})")
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def _result(M, t, a, b, w, ca, cb, method, ttype, cond, **kw):
    T = np.eye(4)
    T[:3, :3] = M
    T[:3, 3] = t
    return RegistrationResult(matrix=T, method=method, transform_type=ttype, residuals=b - (a @ M.T + t),
                              weights=w, src_centroid=ca, dst_centroid=cb, condition=cond, **kw)


def register_affine(src, dst, weights=None):
    """Least-squares affine map (12 parameters), Cashbaugh and Kitts.

    Minimises Σ wᵢ ‖b̃ᵢ − T ãᵢ‖² over homogeneous points ã = [a; 1], whose normal equations give
    T = (Σ wᵢ b̃ᵢ ãᵢᵀ)(Σ wᵢ ãᵢ ãᵢᵀ)⁻¹. Solved without forming them: centring at the weighted
    centroids separates the translation (t = b̄ − M ā) and M comes from an SVD least-squares
    solve on the centred, weighted points, which squares no condition number.
    Needs ≥ 4 points, not coplanar. Returns transform_type 'affine' with its decomposition.
    Reference: Cashbaugh and Kitts, "Automatic calculation of a transformation matrix between
    two frames", IEEE Access 6, 2018.
    """
    a, b, w, ca, cb = _prepare(src, dst, weights, 4, "affine")
    ac = a - ca
    cond = _check_rank(ac, w, 3, "affine", "source")
    sw = np.sqrt(w)[:, None]
    X, *_ = np.linalg.lstsq(sw * ac, sw * (b - cb), rcond=None)
    M = X.T
    return _result(M, cb - M @ ca, a, b, w, ca, cb, "affine", "affine", cond, decomposition=decompose_affine(M))


def decompose_affine(M):
    """Describe a 3×3 affine block: see :class:`AffineDecomposition`."""
    M = np.asarray(M, dtype=np.float64)
    Q, U = np.linalg.qr(M)
    signs = np.sign(np.diag(U))
    signs[signs == 0] = 1.0
    U = signs[:, None] * U
    scales = np.diag(U).copy()
    if np.linalg.det(M) < 0:
        scales[0] = -scales[0]
    S = U / np.diag(U)[:, None]
    return AffineDecomposition(rotation=geometry.nearest_rotation(M), scales=scales,
                               shear=np.array([S[0, 1], S[0, 2], S[1, 2]]),
                               principal_scales=np.linalg.svd(M, compute_uv=False))


def _centred_pair(a, b, w, ca, cb, method):
    """Both point sets centred, each checked to span a plane at least (else the rotation is not
    determined); returns (a − ā, b − b̄, condition number of the centred source)."""
    ac, bc = a - ca, b - cb
    cond = _check_rank(ac, w, 2, method, "source")
    _check_rank(bc, w, 2, method, "destination")
    return ac, bc, cond


def _cross_covariance(ac, bc, w):
    """H = Σ wᵢ (aᵢ − ā)(bᵢ − b̄)ᵀ from the centred points."""
    return (ac * w[:, None]).T @ bc


def register_rigid(src, dst, weights=None):
    """Least-squares rigid transform by SVD (Arun/Kabsch) with the reflection guard.

    H = Σ wᵢ (aᵢ − ā)(bᵢ − b̄)ᵀ = U S Vᵀ; R = V diag(1, 1, det(V Uᵀ)) Uᵀ; t = b̄ − R ā.
    Needs ≥ 3 non-collinear points.
    References: Arun, Huang, Blostein, IEEE PAMI 9(5), 1987; Umeyama, IEEE PAMI 13(4), 1991
    (the determinant correction).
    """
    a, b, w, ca, cb = _prepare(src, dst, weights, 3, "rigid")
    ac, bc, cond = _centred_pair(a, b, w, ca, cb, "rigid")
    U, _, Vt = np.linalg.svd(_cross_covariance(ac, bc, w))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return _result(R, cb - R @ ca, a, b, w, ca, cb, "rigid", "rigid", cond)


def register_rigid_horn(src, dst, weights=None):
    """Least-squares rigid transform by Horn's closed form with unit quaternions.

    From H = Σ wᵢ (aᵢ − ā)(bᵢ − b̄)ᵀ builds the symmetric 4×4 matrix N; the rotation is the unit
    quaternion (w, x, y, z) of N's largest eigenvalue; t = b̄ − R ā. Agrees with
    :func:`register_rigid`. Needs ≥ 3 non-collinear points.
    Reference: Horn, "Closed-form solution of absolute orientation using unit quaternions",
    JOSA A 4(4), 1987.
    """
    a, b, w, ca, cb = _prepare(src, dst, weights, 3, "horn")
    ac, bc, cond = _centred_pair(a, b, w, ca, cb, "horn")
    S = _cross_covariance(ac, bc, w)
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = S
    N = np.array([
        [xx + yy + zz, yz - zy, zx - xz, xy - yx],
        [yz - zy, xx - yy - zz, xy + yx, zx + xz],
        [zx - xz, xy + yx, -xx + yy - zz, yz + zy],
        [xy - yx, zx + xz, yz + zy, -xx - yy + zz]])
    _, vecs = np.linalg.eigh(N)
    q_wxyz = vecs[:, -1]
    R = geometry.quat_to_matrix(np.r_[q_wxyz[1:], q_wxyz[0]])
    return _result(R, cb - R @ ca, a, b, w, ca, cb, "horn", "rigid", cond)


#: the rotation a method returns must be resolved by its own decomposition to this many radians:
#: the orthonormal-matrix method works on MᵀM, whose condition number is the square of M's (the
#: fourth power of the point set's), and the dual-quaternion one on uncentred moments, whose
#: rounding grows with the distance of the points from the origin; each raises rather than
#: returning a rotation that rounding alone may have moved by more than this
ROUNDING_TOL_RAD = 1e-8
#: the orthonormal-matrix method uses R = M (MᵀM)^(-1/2) while λ₃/λ₁ of MᵀM is above this (there
#: 1/√λ₃ is resolved to about ε·λ₁/λ₃ ≤ 2e-12), the rank-2 form below it
ORTHONORMAL_FULL_RANK = 1e-4


def _refuse_unresolved(error_rad, method, what):
    """Raise when the estimated rounding error of a method's rotation exceeds ROUNDING_TOL_RAD."""
    if not error_rad <= ROUNDING_TOL_RAD:                                 # NaN fails too
        amount = f"~{error_rad:.1e} rad" if error_rad < 1 else "any angle"
        raise RegistrationError(f"{method}: {what}, so rounding alone may move the rotation by {amount} "
                                f"(more than {ROUNDING_TOL_RAD:.0e} rad); the SVD method ('rigid') resolves this set")


def _cross(u, v):
    """u × v of two 3-vectors (np.cross costs ~20 µs a call, a third of a small fit)."""
    return np.array([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])


def register_rigid_orthonormal(src, dst, weights=None):
    """Least-squares rigid transform by orthonormal matrices (Horn, Hilden and Negahdaripour).

    M = Σ wᵢ (bᵢ − b̄)(aᵢ − ā)ᵀ; MᵀM = Σ λₖ vₖvₖᵀ (λ₁ ≥ λ₂ ≥ λ₃, eigenvectors of the symmetric
    3×3); S = (MᵀM)^(1/2). Rank 3 and det M > 0: R = M S⁻¹ = M Σ vₖvₖᵀ / √λₖ, the orthonormal
    factor of M (its polar decomposition). det M < 0 (a mirror fits better, noisy or mirrored
    data): the nearest rotation flips the weakest direction, R = M (S⁻¹ − 2 v₃v₃ᵀ / √λ₃).
    Rank 2 (coplanar points, or λ₃/λ₁ < ORTHONORMAL_FULL_RANK where 1/√λ₃ would amplify
    rounding): R = M S⁺ ± X/√|tr X|, S⁺ = Σₖ₌₁,₂ vₖvₖᵀ / √λₖ, the paper's correction term for
    the direction M does not see, sign chosen for det R = +1. With X = [(MS⁺)(MS⁺)ᵀ − I] v₃v₃ᵀ
    = −(u₃·v₃) u₃v₃ᵀ that term is ±u₃v₃ᵀ; it is formed here as u₃v₃ᵀ with u₃ = u₁ × u₂,
    uₖ = M vₖ / √λₖ, and v₃ = v₁ × v₂ (right-handed, so det R = +1 by construction), which
    avoids dividing by u₃·v₃ (zero when the rotation turns the plane's normal by 90°).
    t = b̄ − R ā.
    Needs ≥ 3 non-collinear points; raises when MᵀM's condition number λ₁/λ₂ (the square of
    M's) leaves the rotation unresolved (see ROUNDING_TOL_RAD): elongated sets that the SVD
    method still registers.
    Reference: Horn, Hilden and Negahdaripour, "Closed-form solution of absolute orientation
    using orthonormal matrices", JOSA A 5(7), 1988; compared in Lorusso, Eggert and Fisher,
    "A comparison of four algorithms for estimating 3-D rigid transformations", BMVC 1995.
    """
    method = "orthonormal"
    a, b, w, ca, cb = _prepare(src, dst, weights, 3, method)
    ac, bc, cond = _centred_pair(a, b, w, ca, cb, method)
    M = _cross_covariance(ac, bc, w).T
    lam, V = np.linalg.eigh(M.T @ M)
    lam, V = np.clip(lam[::-1], 0.0, None), V[:, ::-1]
    cond_mtm = lam[0] / lam[1] if lam[1] > 0 else np.inf
    _refuse_unresolved(np.finfo(float).eps * cond_mtm, method, f"MᵀM has condition number λ₁/λ₂ = {cond_mtm:.3g}")
    if lam[2] > ORTHONORMAL_FULL_RANK * lam[0]:
        sign = 1.0 if np.linalg.det(M) > 0 else -1.0
        R = M @ (V * (np.array([1.0, 1.0, sign]) / np.sqrt(lam))) @ V.T
    else:
        U = M @ V[:, :2] / np.sqrt(lam[:2])
        R = U @ V[:, :2].T + np.outer(_cross(U[:, 0], U[:, 1]), _cross(V[:, 0], V[:, 1]))
    return _result(R, cb - R @ ca, a, b, w, ca, cb, method, "rigid", cond)


def _quat_matrices(v):
    """Walker's Q(v) and W(v) for v = (x, y, z, w): Q(v) q = v * q and W(v) q = q * v."""
    x, y, z, s = v
    Q = np.array([[s, -z, y, x], [z, s, -x, y], [-y, x, s, z], [-x, -y, -z, s]])
    W = np.array([[s, z, -y, x], [-z, s, x, y], [y, -x, s, z], [-x, -y, -z, s]])
    return Q, W


#: Q(eⱼ)ᵀ W(eₖ) for the pure unit quaternions e₁, e₂, e₃: Σ wᵢ Q(b̂ᵢ)ᵀ W(âᵢ) is bilinear in
#: (bᵢ, aᵢ), so it is Σⱼₖ (Σ wᵢ bᵢⱼ aᵢₖ) Q(eⱼ)ᵀ W(eₖ), formed from one 3×3 moment at any N
_QW_BASIS = np.array([[_quat_matrices(np.r_[ej, 0.0])[0].T @ _quat_matrices(np.r_[ek, 0.0])[1]
                       for ek in np.eye(3)] for ej in np.eye(3)]).reshape(9, 16)


def register_rigid_dual_quaternion(src, dst, weights=None):
    """Least-squares rigid transform by dual quaternions (Walker, Shao and Volz).

    The transform is the unit dual quaternion q̂ = r + εs: r the rotation's unit quaternion,
    s = ½ t̂ ∗ r, with rᵀr = 1 and sᵀr = 0. Points are the pure quaternions âᵢ = (aᵢ/2, 0),
    b̂ᵢ = (bᵢ/2, 0), uncentred. The error Σ wᵢ ‖bᵢ − R aᵢ − t‖² / 4 = rᵀC₁r + sᵀC₂s + sᵀC₃r + const
    with C₁ = −2 Σ wᵢ Q(b̂ᵢ)ᵀW(âᵢ), C₂ = (Σ wᵢ) I, C₃ = 2 Σ wᵢ (W(âᵢ) − Q(b̂ᵢ)) (Q, W: the
    left and right quaternion-product matrices). Eliminating s leaves the 4×4 eigenproblem
    A = ½ [C₃ᵀ(C₂ + C₂ᵀ)⁻¹C₃ − C₁ − C₁ᵀ]: r is the eigenvector of A's largest eigenvalue, then
    the dual part s = −(C₂ + C₂ᵀ)⁻¹C₃ r and the translation t̂ = 2 W(r)ᵀ s (vector part).
    Rotation and translation come from one eigenproblem, with no centring: rounding grows with
    the points' distance from the origin against their spread, and the method raises when the
    eigengap of A no longer resolves the rotation (see ROUNDING_TOL_RAD). Needs ≥ 3
    non-collinear points (coplanar sets are fine).
    Reference: Walker, Shao and Volz, "Estimating 3-D location parameters using dual number
    quaternions", CVGIP: Image Understanding 54(3), 1991; compared in Lorusso, Eggert and
    Fisher, BMVC 1995.
    """
    method = "dual-quaternion"
    a, b, w, ca, cb = _prepare(src, dst, weights, 3, method)
    _, _, cond = _centred_pair(a, b, w, ca, cb, method)
    W_sum = w.sum()
    C1 = -0.5 * (((b * w[:, None]).T @ a).ravel() @ _QW_BASIS).reshape(4, 4)
    Qb, _ = _quat_matrices(np.append(w @ b, 0.0))
    _, Wa = _quat_matrices(np.append(w @ a, 0.0))
    C3 = Wa - Qb                                                    # 2 Σ wᵢ (W(âᵢ) − Q(b̂ᵢ)), âᵢ = (aᵢ/2, 0)
    C3tC3 = C3.T @ C3 / (4.0 * W_sum)
    mu, vecs = np.linalg.eigh(C3tC3 - 0.5 * (C1 + C1.T))
    size = np.linalg.norm(C1) + np.linalg.norm(C3tC3)
    gap = mu[-1] - mu[-2]
    _refuse_unresolved(np.finfo(float).eps * size / gap if gap > 0 else np.inf, method,
                       f"A's eigengap is {gap / size if size > 0 else 0:.3g} of the moments it is formed from")
    r = vecs[:, -1]
    s = -C3 @ r / (2.0 * W_sum)
    Qr, Wr = _quat_matrices(r)
    R = (Wr.T @ Qr)[:3, :3]                                         # r ∗ p̂ ∗ r̄ = W(r)ᵀ Q(r) p̂
    t = 2.0 * (Wr.T @ s)[:3]
    return _result(R, t, a, b, w, ca, cb, method, "rigid", cond)


def register_similarity(src, dst, weights=None):
    """Least-squares similarity transform (rotation, translation, isotropic scale), Umeyama.

    Σ = H / Σw = U D Vᵀ (H as in :func:`register_rigid`, transposed); S = diag(1, 1, ±1) so
    that det(R) = +1; R = V S Uᵀ; c = tr(D S) / σ²ₐ with σ²ₐ the weighted variance of the
    source; t = b̄ − c R ā. The matrix holds c·R. Needs ≥ 3 non-collinear points.
    Reference: Umeyama, "Least-squares estimation of transformation parameters between two
    point patterns", IEEE PAMI 13(4), 1991.
    """
    a, b, w, ca, cb = _prepare(src, dst, weights, 3, "similarity")
    ac, bc, cond = _centred_pair(a, b, w, ca, cb, "similarity")
    H = _cross_covariance(ac, bc, w) / w.sum()
    U, D, Vt = np.linalg.svd(H)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ S @ U.T
    var_a = np.sum(w * np.sum(ac ** 2, axis=1)) / w.sum()
    c = float(np.trace(np.diag(D) @ S) / var_a)
    return _result(c * R, cb - c * R @ ca, a, b, w, ca, cb, "similarity", "similarity", cond, scale=c)


#: method name → (function, degrees of freedom p used by the FRE prediction)
METHODS = {
    "affine": (register_affine, 12),
    "rigid": (register_rigid, 6),
    "horn": (register_rigid_horn, 6),
    "orthonormal": (register_rigid_orthonormal, 6),
    "dual-quaternion": (register_rigid_dual_quaternion, 6),
    "similarity": (register_similarity, 7),
}


def register_points(src, dst, method="rigid", weights=None):
    """Register with the named method: one of :data:`METHODS` ('affine', 'rigid' (SVD), 'horn' (unit
    quaternions), 'orthonormal', 'dual-quaternion', 'similarity')."""
    if method not in METHODS:
        raise RegistrationError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    return METHODS[method][0](src, dst, weights)
