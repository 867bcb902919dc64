"""Hand-eye calibration, AX = XB and AX = ZB: the algorithms (numpy, scipy and ``geometry`` only).

The data are N synchronous pose pairs, metres:

* ``T_base_hand[i]`` (N, 4, 4): the hand (robot flange, or the tracked marker on a camera) in
  the base (robot base, or the optical tracker);
* ``T_cam_target[i]`` (N, 4, 4): the target as seen by the eye (a board seen by a camera, or,
  for a tracker + robot rig, the tracker seen from the marker: the inverse of T_tracker_marker).

The target is fixed in the base and the eye is fixed on the hand, so every pose closes the chain
``T_base_hand[i] @ X @ T_cam_target[i] = Z`` with two constants, ``X = T_hand_cam`` (the
hand-eye transform) and ``Z = T_base_target``. Relative motions (AX = XB): for poses i, j,
``A = T_base_hand[i]⁻¹ T_base_hand[j]`` and ``B = T_cam_target[i] T_cam_target[j]⁻¹`` satisfy
``A X = X B``.

**Where the residual lives.** A residual means something only in the frame of what was measured.
A camera measures the board in its own frame (``measured='cam_target'``: the residual compares
T_cam_target with ``X⁻¹ H⁻¹ Z``); a tracker measures the marker in its frame
(``measured='target_cam'``: T_target_cam = T_tracker_marker against ``Z⁻¹ H X``). Written in the
wrong frame, the translation residual of a marker 1.3 m from the tracker is the tracker origin
seen from the marker, and the tracker's rotation noise, times the 1.3 m lever arm, shows up as
translation noise. :func:`pose_residuals` gives the residual in either frame, as
``pose_delta(measured, predicted)`` = [δt m, δφ rad] (geometry's perturbation).
``measured='auto'`` chooses the frame in which the data fit better: the Gaussian likelihood with
one σ per part, whose ratio between the two frames is the ratio of the products of the
translation and rotation residual scales (the change of frame is a linear map of determinant 1 on
the residuals, so the two likelihoods compare directly; the rotation part is the same in both).

**The default, :func:`hand_eye_ml`**: maximum likelihood over X and Z on the absolute poses (the
AX = ZB form) with that noise model: hand poses exact, each measured pose perturbed by
``δᵢ ~ N(0, diag(σ_t² I₃, σ_rot² I₃))``, σ_t and σ_rot estimated from the residuals (fit,
estimate, refit; robust scale estimates), and a robust loss on each pose's Mahalanobis distance
(Huber by default, Cauchy for gross outliers) that down-weights poses instead of dropping them. It starts from the best of the closed forms below and of
closed-form fits to random subsets (a least-median start that outliers cannot pull away).

Closed forms (starts, and methods of their own): Tsai–Lenz, Park–Martin, Chou–Kamel and
Daniilidis on the relative motions (AX = XB; Z is then fitted to X: chordal mean rotation and mean
translation of H_i X E_i), Shah on the absolute poses (AX = ZB).

Every result reports its residual over **all** poses in the measured frame: RMS, median and
maximum of the translation (mm) and rotation (°) parts; :func:`hand_eye_ml` also reports the
weights the robust loss gave and the poses it down-weighted. Degenerate motion raises
:class:`CalibrationError`: fewer than 3 poses, relative rotations all below
:data:`MIN_ROTATION_DEG` (near-pure translations), or rotation axes all within
:data:`MIN_AXIS_ANGLE_DEG` of one line (rotation about a single axis).
"""

from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..errors import CalibrationError

#: fewest poses accepted
MIN_POSES = 3
#: below this largest relative rotation (degrees) the motion counts as pure translation
MIN_ROTATION_DEG = 2.0
#: below this largest angle between relative rotation axes (degrees) all rotations share one axis
MIN_AXIS_ANGLE_DEG = 5.0
#: relative motions formed from all pose pairs, at most this many (a seeded random subset beyond)
MAX_MOTIONS = 2000
#: the frames a measured pose can be given in (module docstring)
MEASURED = ("cam_target", "target_cam")
#: robust losses of :func:`hand_eye_ml` on a pose's Mahalanobis distance d
LOSSES = ("huber", "cauchy", "linear")
#: Huber threshold on d: √(χ²₆ 0.99 quantile), so 1 % of the poses of a Gaussian data set are
#: down-weighted, and those only a little
HUBER_C = 4.1002
#: Cauchy scale on d (weight ½ at d = c); about 2.6× the typical d of a Gaussian 6-vector
CAUCHY_C = 6.0
#: poses whose weight falls below this are reported as down-weighted
DOWNWEIGHT_REPORT = 0.5
#: random pose subsets (and their size) solved in closed form for the least-median start
N_SUBSETS, SUBSET_SIZE = 100, 6
#: a variant of the input (eye or hand inverted) whose product of median residuals is this many times
#: smaller is named
ORIENTATION_FACTOR = 4.0


# --------------------------------------------------------------------------- results
@dataclass
class HandEyeResult:
    """Result of a hand-eye calibration.

    X (4×4): T_hand_cam. Z (4×4): T_base_target (estimated jointly, or fitted to X). method: name.
    n_poses: poses given. n_motions: relative motions used (0 for methods on absolute poses).
    measured: the frame of the residuals ('cam_target' or 'target_cam', module docstring).
    residuals (n_poses, 6): [δt m, δφ rad] of every pose in that frame. weights (n_poses,): the
    robust loss's weights (1 = full weight), or None for closed forms. covariance (6×6) of X in the
    geometry.perturb convention ([δt m, δφ rad], parent = hand frame) or None; covariance_z likewise
    for Z (parent = base); covariance_joint (12×12) over [δX, δZ]. sigma_t_m, sigma_rot_rad: the noise
    per axis of the measured pose, estimated from the residuals or as given. settings: parameters.
    """

    X: np.ndarray
    Z: np.ndarray
    method: str
    n_poses: int
    n_motions: int
    measured: str
    residuals: np.ndarray
    weights: np.ndarray = None
    covariance: np.ndarray = None
    covariance_z: np.ndarray = None
    covariance_joint: np.ndarray = None
    sigma_t_m: float = None
    sigma_rot_rad: float = None
    settings: dict = field(default_factory=dict)

    @property
    def translation_mm(self):
        """(n_poses,) translation residual of each pose, mm."""
        return 1e3 * np.linalg.norm(self.residuals[:, :3], axis=1)

    @property
    def rotation_deg(self):
        """(n_poses,) rotation residual of each pose, degrees."""
        return np.degrees(np.linalg.norm(self.residuals[:, 3:], axis=1))

    @property
    def translation_rms_mm(self):
        return float(np.sqrt(np.mean(self.translation_mm ** 2)))

    @property
    def rotation_rms_deg(self):
        return float(np.sqrt(np.mean(self.rotation_deg ** 2)))

    @property
    def downweighted(self):
        """Indices of the poses whose weight is below :data:`DOWNWEIGHT_REPORT`."""
        if self.weights is None:
            return np.zeros(0, int)
        return np.flatnonzero(self.weights < DOWNWEIGHT_REPORT)

    def figures(self):
        """Residual over all poses, in the measured frame: RMS, median, max (mm and degrees)."""
        t, r = self.translation_mm, self.rotation_deg
        return {"frame": self.measured, "n_poses": self.n_poses,
                "translation_rms_mm": float(np.sqrt(np.mean(t ** 2))), "translation_median_mm": float(np.median(t)),
                "translation_max_mm": float(t.max()), "rotation_rms_deg": float(np.sqrt(np.mean(r ** 2))),
                "rotation_median_deg": float(np.median(r)), "rotation_max_deg": float(r.max())}

    def summary(self):
        """A few lines for a person (mm, degrees)."""
        t, q = geometry.transform_to_pose(self.X)
        lines = [f"hand-eye ({self.method}): {self.n_poses} poses"
                 + (f", {self.n_motions} motions" if self.n_motions else ""),
                 "X = T_hand_cam: translation (" + ", ".join(f"{v * 1e3:.3f}" for v in t) + ") mm, "
                 "quaternion xyzw (" + ", ".join(f"{v:.6f}" for v in q) + ")"]
        if self.covariance is not None:
            sd = np.sqrt(np.diag(self.covariance))
            lines.append("  1σ: translation (" + ", ".join(f"{v * 1e3:.3f}" for v in sd[:3]) + ") mm, rotation ("
                         + ", ".join(f"{np.degrees(v):.4f}" for v in sd[3:]) + ")°")
        lines.append("Z = T_base_target: translation (" + ", ".join(f"{v * 1e3:.3f}" for v in self.Z[:3, 3]) + ") mm")
        f = self.figures()
        lines.append(f"residual over all {self.n_poses} poses ({_FRAME_WORDS[self.measured]}): translation RMS "
                     f"{f['translation_rms_mm']:.4f} mm, median {f['translation_median_mm']:.4f}, max "
                     f"{f['translation_max_mm']:.4f}; rotation RMS {f['rotation_rms_deg']:.4f}°, median "
                     f"{f['rotation_median_deg']:.4f}, max {f['rotation_max_deg']:.4f}")
        if self.sigma_t_m is not None:
            lines.append(f"noise per axis: σ_t {self.sigma_t_m * 1e3:.4f} mm, σ_rot {np.degrees(self.sigma_rot_rad):.4f}°")
        if self.weights is not None:
            low = self.downweighted
            lines.append(f"down-weighted (weight < {DOWNWEIGHT_REPORT:g}): {len(low)} poses"
                         + (f": {_list(low)}" if len(low) else "") + f"; smallest weight {self.weights.min():.3f}")
        return "\n".join(lines)


_FRAME_WORDS = {"cam_target": "measured pose T_cam_target", "target_cam": "measured pose T_target_cam"}


def _list(idx, limit=30):
    s = ", ".join(str(int(i)) for i in idx[:limit])
    return s + (f", … ({len(idx) - limit} more)" if len(idx) > limit else "")


@dataclass
class Motions:
    """Relative motions between pose pairs (i, j), i < j.

    A (M, 4, 4) = T_base_hand[i]⁻¹ T_base_hand[j]; B (M, 4, 4) = T_cam_target[i] T_cam_target[j]⁻¹,
    so that A X = X B. i, j (M,) pose indices. angle_a, angle_b (M,) rotation angles (rad);
    axis_a, axis_b (M, 3) unit rotation axes; pitch_a, pitch_b (M,) translation along the axis
    (m): the screw invariants, equal for A and B when the pair is consistent.
    """

    A: np.ndarray
    B: np.ndarray
    i: np.ndarray
    j: np.ndarray
    angle_a: np.ndarray = field(init=False)
    angle_b: np.ndarray = field(init=False)
    axis_a: np.ndarray = field(init=False)
    axis_b: np.ndarray = field(init=False)
    pitch_a: np.ndarray = field(init=False)
    pitch_b: np.ndarray = field(init=False)

    def __post_init__(self):
        self.angle_a, self.axis_a, self.pitch_a = _screw(self.A)
        self.angle_b, self.axis_b, self.pitch_b = _screw(self.B)

    def __len__(self):
        return len(self.i)


def _screw(T):
    phi = geometry.so3_log(T[:, :3, :3])
    angle = np.linalg.norm(phi, axis=1)
    axis = phi / np.where(angle > 0, angle, 1.0)[:, None]
    return angle, axis, np.einsum("mi,mi->m", T[:, :3, 3], axis)


# --------------------------------------------------------------------------- inputs and checks
def _check_poses(T_base_hand, T_cam_target, method):
    H = geometry.check_transform(T_base_hand, name=f"{method}: T_base_hand")
    E = geometry.check_transform(T_cam_target, name=f"{method}: T_cam_target")
    if H.ndim != 3 or E.ndim != 3:
        raise CalibrationError(f"{method}: poses must be (N, 4, 4) stacks, got {H.shape} and {E.shape}")
    if len(H) != len(E):
        raise CalibrationError(f"{method}: {len(H)} hand poses but {len(E)} eye poses; they must be paired")
    if len(H) < MIN_POSES:
        raise CalibrationError(f"{method}: needs at least {MIN_POSES} poses, got {len(H)}")
    return H, E


def relative_motions(T_base_hand: np.ndarray, T_cam_target: np.ndarray, max_motions: int = MAX_MOTIONS,
                     seed: int = 0) -> "Motions":
    """Relative motions (A, B) from all pose pairs i < j, or a seeded random subset of
    ``max_motions`` of them when there are more. Inputs (N, 4, 4); returns :class:`Motions`.
    """
    H, E = np.asarray(T_base_hand, dtype=np.float64), np.asarray(T_cam_target, dtype=np.float64)
    i, j = np.triu_indices(len(H), 1)
    if max_motions is not None and len(i) > max_motions:
        keep = np.sort(np.random.default_rng(seed).choice(len(i), max_motions, replace=False))
        i, j = i[keep], j[keep]
    A = geometry.invert_transform(H[i]) @ H[j]
    B = E[i] @ geometry.invert_transform(E[j])
    return Motions(A, B, i, j)


def _largest_axis_angle(axes):
    """Largest angle (rad) between two rotation axes taken as lines, over at most 400 of them."""
    if len(axes) > 400:
        axes = axes[np.linspace(0, len(axes) - 1, 400).astype(int)]
    c = np.clip(np.abs(axes @ axes.T), 0.0, 1.0)
    return float(np.arccos(c.min()))


def check_motion(motions: "Motions", method: str = "hand-eye") -> float:
    """Raise CalibrationError if the hand's relative motions cannot determine X.

    Near-pure translations: every relative rotation angle below :data:`MIN_ROTATION_DEG`
    (the largest seen is reported). Single axis: the rotation axes of the motions that rotate by
    at least that much all lie within :data:`MIN_AXIS_ANGLE_DEG` of each other (the largest
    angle between two axes is reported); the translation along that axis is then unobservable.
    Returns the largest angle between axes (degrees).
    """
    largest = float(np.degrees(motions.angle_a.max())) if len(motions) else 0.0
    if largest < MIN_ROTATION_DEG:
        raise CalibrationError(
            f"{method}: near-pure translations: the largest relative rotation is {largest:.3f}° < "
            f"{MIN_ROTATION_DEG:g}°; X's rotation is not determined (rotate the hand between poses)")
    rotating = motions.angle_a >= np.radians(MIN_ROTATION_DEG)
    spread = np.degrees(_largest_axis_angle(motions.axis_a[rotating]))
    if spread < MIN_AXIS_ANGLE_DEG:
        raise CalibrationError(
            f"{method}: all relative rotations are about a single axis: the largest angle between rotation "
            f"axes is {spread:.3f}° < {MIN_AXIS_ANGLE_DEG:g}°; the translation along it is not determined "
            f"(rotate about at least two different axes)")
    return spread


def _prepare(T_base_hand, T_cam_target, method, max_motions=MAX_MOTIONS, seed=0):
    H, E = _check_poses(T_base_hand, T_cam_target, method)
    motions = relative_motions(H, E, max_motions, seed)
    check_motion(motions, method)
    return H, E, motions


# --------------------------------------------------------------------------- quaternion algebra
# Linear maps of the Hamilton product in scalar-first (wxyz) order: p ⊗ q = L(p) q = R(q) p.
# The hand-eye equations are written with them; conversions go through pipelines.geometry.
def _quat_wxyz(R):
    return geometry.matrix_to_quat(R)[..., [3, 0, 1, 2]]


def _left_wxyz(p):
    w, v = p[..., 0], p[..., 1:]
    out = np.empty(p.shape[:-1] + (4, 4))
    out[..., 0, 0] = w
    out[..., 0, 1:] = -v
    out[..., 1:, 0] = v
    out[..., 1:, 1:] = w[..., None, None] * np.eye(3) + geometry.skew(v)
    return out


def _conj_wxyz(q):
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _dual_quat(T):
    """Unit dual quaternion (real, dual) wxyz of transforms (..., 4, 4), real part with w >= 0:
    real = q(R), dual = ½ (0, t) ⊗ real."""
    real = _quat_wxyz(T[..., :3, :3])
    pure_t = np.concatenate([np.zeros(T.shape[:-2] + (1,)), T[..., :3, 3]], axis=-1)
    return real, 0.5 * np.einsum("...ij,...j->...i", _left_wxyz(pure_t), real)


def _transform_from_dual(real, dual):
    """Transforms (..., 4, 4) from dual quaternions wxyz (real part normalised here)."""
    n = np.linalg.norm(real, axis=-1, keepdims=True)
    real, dual = real / n, dual / n
    t = 2.0 * np.einsum("...ij,...j->...i", _left_wxyz(dual), _conj_wxyz(real))[..., 1:]
    R = geometry.quat_to_matrix(real[..., [1, 2, 3, 0]])
    return geometry.make_transform(R, t)


# --------------------------------------------------------------------------- closed forms
def _translation_lstsq(motions, R_X):
    """t_X from (R_A − I) t_X = R_X t_B − t_A, stacked over motions, linear least squares."""
    M = (motions.A[:, :3, :3] - np.eye(3)).reshape(-1, 3)
    rhs = (np.einsum("ij,mj->mi", R_X, motions.B[:, :3, 3]) - motions.A[:, :3, 3]).reshape(-1)
    return np.linalg.lstsq(M, rhs, rcond=None)[0]


def hand_eye_chou_kamel(T_base_hand: np.ndarray, T_cam_target: np.ndarray, max_motions: int = MAX_MOTIONS,
                        seed: int = 0) -> "HandEyeResult":
    """Hand-eye X = T_hand_cam by the quaternion method of Chou and Kamel.

    Inputs: T_base_hand, T_cam_target (N, 4, 4), metres, N >= 3, paired. Relative motions from all
    pose pairs (at most ``max_motions``, seeded subset beyond). Rotation: q_A ⊗ q_X = q_X ⊗ q_B,
    i.e. (L(q_A) − R(q_B)) q_X = 0 stacked (4M × 4), q_X = the right singular vector of the
    smallest singular value (quaternions with w >= 0 so the scalar parts agree). Translation:
    (R_A − I) t_X = R_X t_B − t_A, linear least squares (3M × 3).
    Returns a :class:`HandEyeResult` (no covariance). Raises CalibrationError on degenerate motion.
    Reference: Chou and Kamel, "Finding the position and orientation of a sensor on a robot
    manipulator using quaternions", IJRR 10(3), 1991.
    """
    H, E, motions = _prepare(T_base_hand, T_cam_target, "chou-kamel", max_motions, seed)
    return closed_form_result(H, E, _chou_kamel_x(motions), "chou-kamel", len(motions))


def _chou_kamel_x(motions):
    qa, qb = _quat_wxyz(motions.A[:, :3, :3]), _quat_wxyz(motions.B[:, :3, :3])
    right_b = _left_wxyz(qb)
    right_b[:, 1:, 1:] -= 2.0 * geometry.skew(qb[:, 1:])       # R(q) = L(q) with the cross term negated
    system = (_left_wxyz(qa) - right_b).reshape(-1, 4)
    q = np.linalg.svd(system, full_matrices=False)[2][-1]
    R_X = geometry.quat_to_matrix(q[[1, 2, 3, 0]] / np.linalg.norm(q))
    return geometry.make_transform(R_X, _translation_lstsq(motions, R_X))


def _daniilidis_system(A, B):
    """Daniilidis' 6 × 8 rows per motion, stacked (..., 6M, 8), unknown [q; q'] (wxyz each):
    [[a − b, [a + b]×, 0, 0], [a' − b', [a' + b']×, a − b, [a + b]×]] with a, a', b, b' the vector
    parts of the real and dual quaternions of A and B."""
    (ar, ad), (br, bd) = _dual_quat(A), _dual_quat(B)
    S = np.zeros(A.shape[:-2] + (6, 8))
    S[..., :3, 0] = ar[..., 1:] - br[..., 1:]
    S[..., :3, 1:4] = geometry.skew(ar[..., 1:] + br[..., 1:])
    S[..., 3:, 0] = ad[..., 1:] - bd[..., 1:]
    S[..., 3:, 1:4] = geometry.skew(ad[..., 1:] + bd[..., 1:])
    S[..., 3:, 4:] = S[..., :3, :4]
    return S.reshape(S.shape[:-3] + (-1, 8))


def _daniilidis_solve(S):
    """X (..., 4, 4) from stacked systems S (..., 6M, 8): the two right singular vectors v7, v8 of
    the smallest singular values span the solutions; q = λ₁ v7 + λ₂ v8 with the unit constraint
    qᵀq = 1 and the dual constraint qᵀq' = 0 (a quadratic in λ₁ : λ₂, solved as a 2 × 2
    eigenproblem; with noise and no real root, its closest approximation)."""
    V = np.linalg.svd(S, full_matrices=False)[2]
    v7, v8 = V[..., -2, :], V[..., -1, :]
    u1, w1, u2, w2 = v7[..., :4], v7[..., 4:], v8[..., :4], v8[..., 4:]
    dot = lambda a, b: np.sum(a * b, axis=-1)                                   # noqa: E731
    Q1 = np.stack([np.stack([dot(u1, u1), dot(u1, u2)], -1), np.stack([dot(u1, u2), dot(u2, u2)], -1)], -2)
    off = 0.5 * (dot(u1, w2) + dot(u2, w1))
    Q2 = np.stack([np.stack([dot(u1, w1), off], -1), np.stack([off, dot(u2, w2)], -1)], -2)
    mu, W = np.linalg.eigh(Q2)
    indefinite = (mu[..., 0] < 0) & (mu[..., 1] > 0)
    a = np.sqrt(np.clip(mu[..., 1], 0, None))
    b = np.sqrt(np.clip(-mu[..., 0], 0, None))
    nearest = np.argmin(np.abs(mu), axis=-1)
    cands = []
    for sign in (1.0, -1.0):
        y = np.stack([a, sign * b], -1) / np.maximum(np.hypot(a, b), 1e-300)[..., None]
        y = np.where(indefinite[..., None], y, np.stack([nearest == 0, nearest == 1], -1).astype(float))
        cands.append(np.einsum("...ij,...j->...i", W, y))
    norms = [np.einsum("...i,...ij,...j->...", y, Q1, y) for y in cands]
    y = np.where((norms[0] >= norms[1])[..., None], cands[0], cands[1])
    y = y / np.sqrt(np.maximum(np.maximum(norms[0], norms[1]), 1e-300))[..., None]
    q = y[..., :1] * v7 + y[..., 1:] * v8
    return _transform_from_dual(q[..., :4], q[..., 4:])


def hand_eye_daniilidis(T_base_hand: np.ndarray, T_cam_target: np.ndarray, max_motions: int = MAX_MOTIONS,
                        seed: int = 0) -> "HandEyeResult":
    """Hand-eye X = T_hand_cam by Daniilidis' dual-quaternion method (rotation and translation
    at once).

    Inputs: T_base_hand, T_cam_target (N, 4, 4), metres, N >= 3, paired. Relative motions from all
    pose pairs (at most ``max_motions``). Each motion gives 6 linear equations in the dual
    quaternion [q; q'] of X; the 6M × 8 stack is solved by SVD and the quadratic for the
    combination of the two null-space vectors (see :func:`_daniilidis_solve`).
    Returns a :class:`HandEyeResult` (no covariance). Raises CalibrationError on degenerate motion.
    Reference: Daniilidis, "Hand-eye calibration using dual quaternions", IJRR 18(3), 1999.
    """
    H, E, motions = _prepare(T_base_hand, T_cam_target, "daniilidis", max_motions, seed)
    return closed_form_result(H, E, _daniilidis_x(motions), "daniilidis", len(motions))


def _daniilidis_x(motions):
    return _daniilidis_solve(_daniilidis_system(motions.A, motions.B))


def robot_world_hand_eye_shah(T_base_hand: np.ndarray, T_cam_target: np.ndarray) -> "HandEyeResult":
    """Closed-form AX = ZB: X = T_hand_cam and Z = T_base_target by Shah's Kronecker method.

    Inputs: T_base_hand, T_cam_target (N, 4, 4), metres, N >= 3, with
    T_base_hand[i] @ X @ T_cam_target[i] = Z. Rotation: R_Hᵢ R_X R_Eᵢ = R_Z, i.e.
    (R_Eᵢᵀ ⊗ R_Hᵢ) vec(R_X) − vec(R_Z) = 0 (column-major vec), stacked 9N × 18; the null vector
    gives both up to scale, fixed by det(R_X) = 1, then each is projected onto SO(3).
    Translation: R_Hᵢ t_X − t_Z = −R_Hᵢ R_X t_Eᵢ − t_Hᵢ, linear least squares (3N × 6).
    Returns a :class:`HandEyeResult` with X and Z (no covariance).
    Reference: Shah, "Solving the robot-world/hand-eye calibration problem using the Kronecker
    product", ASME J. Mechanisms Robotics 5(3), 2013.
    """
    H, E, _ = _prepare(T_base_hand, T_cam_target, "shah")
    X, Z = _shah(H, E)
    return closed_form_result(H, E, X, "shah", 0, Z=Z)


def _shah(H, E):
    """Shah's closed form on validated poses (..., n, 4, 4), batched over leading axes: (X, Z)."""
    RH, RE = H[..., :3, :3], E[..., :3, :3]
    n = H.shape[-3]
    K = np.einsum("...nji,...nkl->...nikjl", RE, RH).reshape(H.shape[:-3] + (n, 9, 9))      # (R_Eᵀ ⊗ R_H)
    system = np.concatenate([K, np.broadcast_to(-np.eye(9), K.shape)], axis=-1).reshape(H.shape[:-3] + (-1, 18))
    v = np.linalg.svd(system, full_matrices=False)[2][..., -1, :]
    Rx = np.swapaxes(v[..., :9].reshape(v.shape[:-1] + (3, 3)), -1, -2)                   # column-major vec
    Rz = np.swapaxes(v[..., 9:].reshape(v.shape[:-1] + (3, 3)), -1, -2)
    det = np.linalg.det(Rx)
    scale = (np.sign(det) * np.abs(det) ** (-1.0 / 3.0))[..., None, None]
    Rx, Rz = geometry.nearest_rotation(scale * Rx), geometry.nearest_rotation(scale * Rz)
    M = np.concatenate([RH, np.broadcast_to(-np.eye(3), RH.shape)], axis=-1).reshape(H.shape[:-3] + (-1, 6))
    rhs = (-np.einsum("...nij,...jk,...nk->...ni", RH, Rx, E[..., :3, 3]) - H[..., :3, 3]).reshape(H.shape[:-3] + (-1,))
    Mt = np.swapaxes(M, -1, -2)
    sol = np.linalg.solve(Mt @ M, (Mt @ rhs[..., None]))[..., 0]
    return geometry.make_transform(Rx, sol[..., :3]), geometry.make_transform(Rz, sol[..., 3:])


def _rotation_logs(motions):
    return geometry.so3_log(motions.A[:, :3, :3]), geometry.so3_log(motions.B[:, :3, :3])


def hand_eye_park(T_base_hand: np.ndarray, T_cam_target: np.ndarray, max_motions: int = MAX_MOTIONS,
                  seed: int = 0) -> "HandEyeResult":
    """Hand-eye X = T_hand_cam by the method of Park and Martin.

    Inputs as :func:`hand_eye_chou_kamel`. Rotation: the rotation vectors of each motion obey
    α_A = R_X α_B, so R_X is the rotation closest to Σ α_A α_Bᵀ (orthogonal Procrustes, which is
    Park's (MᵀM)^(-1/2) Mᵀ with a determinant fix). Translation: (R_A − I) t_X = R_X t_B − t_A, least
    squares. Returns a :class:`HandEyeResult` (no covariance).
    Reference: Park and Martin, "Robot sensor calibration: solving AX = XB on the Euclidean
    group", IEEE TRA 10(5), 1994.
    """
    H, E, motions = _prepare(T_base_hand, T_cam_target, "park", max_motions, seed)
    return closed_form_result(H, E, _park_x(motions), "park", len(motions))


def _park_x(motions):
    a, b = _rotation_logs(motions)
    R_X = geometry.nearest_rotation(a.T @ b)
    return geometry.make_transform(R_X, _translation_lstsq(motions, R_X))


def hand_eye_tsai(T_base_hand: np.ndarray, T_cam_target: np.ndarray, max_motions: int = MAX_MOTIONS,
                  seed: int = 0) -> "HandEyeResult":
    """Hand-eye X = T_hand_cam by the method of Tsai and Lenz.

    Inputs as :func:`hand_eye_chou_kamel`. With the modified rotation vectors P = 2 sin(θ/2) n of
    A and B, [P_A + P_B]× P' = P_B − P_A (least squares over the motions), P_X = 2 P' / √(1 + ‖P'‖²)
    and R_X from P_X; translation as :func:`hand_eye_park`. Returns a :class:`HandEyeResult`.
    Reference: Tsai and Lenz, "A new technique for fully autonomous and efficient 3D robotics
    hand/eye calibration", IEEE TRA 5(3), 1989.
    """
    H, E, motions = _prepare(T_base_hand, T_cam_target, "tsai", max_motions, seed)
    return closed_form_result(H, E, _tsai_x(motions), "tsai", len(motions))


def _tsai_x(motions):
    pa, pb = (2.0 * np.sin(0.5 * ang)[:, None] * ax for ang, ax in ((motions.angle_a, motions.axis_a),
                                                                     (motions.angle_b, motions.axis_b)))
    p1 = np.linalg.lstsq(geometry.skew(pa + pb).reshape(-1, 3), (pb - pa).reshape(-1), rcond=None)[0]
    p = 2.0 * p1 / np.sqrt(1.0 + p1 @ p1)
    s = p @ p
    R_X = (1 - 0.5 * s) * np.eye(3) + 0.5 * (np.outer(p, p) + np.sqrt(max(4 - s, 0.0)) * geometry.skew(p))
    R_X = geometry.nearest_rotation(R_X)
    return geometry.make_transform(R_X, _translation_lstsq(motions, R_X))


# --------------------------------------------------------------------------- residuals where the measurement lives
def _check_measured(measured, auto=False):
    allowed = MEASURED + (("auto",) if auto else ())
    if measured not in allowed:
        raise CalibrationError(f"hand-eye: measured must be one of {', '.join(allowed)}, got {measured!r}")


def pose_residuals(T_base_hand: np.ndarray, T_cam_target: np.ndarray, X: np.ndarray, Z: np.ndarray,
                   measured: str = "cam_target") -> np.ndarray:
    """Residual of every pose in the frame of what was measured (module docstring).

    T_base_hand, T_cam_target (n, 4, 4); X, Z (4×4) or stacks (K, 4, 4) of candidates.
    measured 'cam_target': pose_delta(T_cam_target[i], X⁻¹ H_i⁻¹ Z); 'target_cam':
    pose_delta(T_cam_target[i]⁻¹, Z⁻¹ H_i X). Returns (n, 6) or (K, n, 6): [δt m, δφ rad].
    """
    _check_measured(measured)
    H, E = np.asarray(T_base_hand, dtype=np.float64), np.asarray(T_cam_target, dtype=np.float64)
    X, Z = np.asarray(X, dtype=np.float64), np.asarray(Z, dtype=np.float64)
    if measured == "cam_target":
        meas = E
        pred = geometry.invert_transform(X)[..., None, :, :] @ geometry.invert_transform(H) @ Z[..., None, :, :]
    else:
        meas = geometry.invert_transform(E)
        pred = geometry.invert_transform(Z)[..., None, :, :] @ H @ X[..., None, :, :]
    return _delta(meas, pred)


def _delta(meas, pred):
    """pose_delta(meas, pred) for stacks of products of valid transforms: the rotation log skips
    geometry's per-matrix validation (an SVD each), which would dominate the fit's time."""
    from scipy.spatial.transform import Rotation
    dR = meas[..., :3, :3] @ np.swapaxes(pred[..., :3, :3], -1, -2)
    phi = Rotation.from_matrix(dR.reshape(-1, 3, 3)).as_rotvec().reshape(dR.shape[:-1])
    return np.concatenate([meas[..., :3, 3] - pred[..., :3, 3], phi], axis=-1)


def closed_form_result(H: np.ndarray, E: np.ndarray, X: np.ndarray, method: str, n_motions: int,
                       Z: np.ndarray = None, measured: str = "cam_target") -> HandEyeResult:
    """A :class:`HandEyeResult` for a closed-form X (and Z, else fitted to X by :func:`fit_z`),
    with residuals in the ``measured`` frame. H, E (n, 4, 4) as the module's chain."""
    Z = fit_z(H, E, X) if Z is None else Z
    return HandEyeResult(X=X, Z=Z, method=method, n_poses=len(H), n_motions=int(n_motions), measured=measured,
                         residuals=pose_residuals(H, E, X, Z, measured))


def with_measured(result: HandEyeResult, T_base_hand: np.ndarray, T_cam_target: np.ndarray,
                  measured: str) -> HandEyeResult:
    """The same X and Z with residuals recomputed in another measured frame (for comparisons)."""
    if result.measured == measured:
        return result
    from dataclasses import replace
    return replace(result, measured=measured, residuals=pose_residuals(T_base_hand, T_cam_target, result.X,
                                                                       result.Z, measured))


def better_frame(T_base_hand: np.ndarray, T_cam_target: np.ndarray, X: np.ndarray, Z: np.ndarray) -> str:
    """The measured frame ('cam_target' or 'target_cam') in which X and Z fit the poses better
    (smaller :func:`_log_scale`; the Gaussian likelihood with one σ per part)."""
    return min(MEASURED, key=lambda f: float(_log_scale(pose_residuals(T_base_hand, T_cam_target, X, Z, f))))


def _log_scale(r):
    """Robust fit score of residuals (..., n, 6): log of the product of the median translation and
    median rotation residual (the Gaussian log-likelihood with one σ per part, up to constants)."""
    t = np.median(np.linalg.norm(r[..., :3], axis=-1), axis=-1)
    a = np.median(np.linalg.norm(r[..., 3:], axis=-1), axis=-1)
    return np.log(np.maximum(t, 1e-15)) + np.log(np.maximum(a, 1e-15))


def fit_z(H: np.ndarray, E: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Z = T_base_target fitted to X: chordal mean rotation and mean translation of H_i X E_i."""
    Zi = H @ X @ E
    q = geometry.average_quaternions(geometry.matrix_to_quat(Zi[:, :3, :3]))
    return geometry.make_transform(geometry.quat_to_matrix(q), Zi[:, :3, 3].mean(axis=0))


# --------------------------------------------------------------------------- maximum likelihood
def _subset_starts(H, E, rng, n_subsets=N_SUBSETS, size=SUBSET_SIZE):
    """Shah's closed form on random pose subsets: (K, 4, 4) X and Z candidates (none when there are
    fewer than twice ``size`` poses; non-finite solutions of degenerate subsets are dropped)."""
    n = len(H)
    if n < 2 * size:
        return np.zeros((0, 4, 4)), np.zeros((0, 4, 4))
    idx = np.argsort(rng.random((n_subsets, n)), axis=1)[:, :size]
    try:
        Xs, Zs = _shah(H[idx], E[idx])
    except (np.linalg.LinAlgError, FloatingPointError):
        return np.zeros((0, 4, 4)), np.zeros((0, 4, 4))
    ok = np.isfinite(Xs).all(axis=(1, 2)) & np.isfinite(Zs).all(axis=(1, 2))
    return Xs[ok], Zs[ok]


def _starts(H, E, motions, seed):
    """Candidate (X, Z) pairs: every closed form on all poses, plus subset fits. Returns
    (names, Xs (K,4,4), Zs (K,4,4))."""
    names, Xs, Zs = [], [], []
    for name, fn in (("tsai", _tsai_x), ("park", _park_x), ("chou-kamel", _chou_kamel_x),
                     ("daniilidis", _daniilidis_x)):
        X = fn(motions)
        if np.all(np.isfinite(X)):
            names.append(name)
            Xs.append(X)
            Zs.append(fit_z(H, E, X))
    X, Z = _shah(H, E)
    names.append("shah")
    Xs.append(X)
    Zs.append(Z)
    sx, sz = _subset_starts(H, E, np.random.default_rng(seed))
    names += [f"subset {k}" for k in range(len(sx))]
    return names, np.concatenate([np.array(Xs), sx]), np.concatenate([np.array(Zs), sz])


def _given_whitening(noise):
    """Whitening: given noise (σ_t m, σ_rot rad) or a 6×6 covariance → (6, 6) inverse square root."""
    if noise is None:
        return None
    a = np.asarray(noise, dtype=np.float64)
    if a.shape == (2,):
        if not np.all(a > 0) or not np.all(np.isfinite(a)):
            raise CalibrationError(f"hand-eye ml: noise (sigma_t_m, sigma_rot_rad) must be positive, got {noise}")
        return np.diag(1.0 / np.repeat(a, 3))
    if a.shape != (6, 6) or not np.all(np.isfinite(a)):
        raise CalibrationError(f"hand-eye ml: noise must be (sigma_t_m, sigma_rot_rad) or a 6×6 covariance, "
                               f"got shape {a.shape}")
    try:
        return np.linalg.inv(np.linalg.cholesky(0.5 * (a + a.T)))
    except np.linalg.LinAlgError:
        raise CalibrationError("hand-eye ml: the given 6×6 noise covariance is not positive definite") from None


def _weights(d, loss):
    if loss == "huber":
        return np.where(d <= HUBER_C, 1.0, HUBER_C / np.maximum(d, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + (d / CAUCHY_C) ** 2)
    return np.ones_like(d)


def _robust_sigmas(r):
    """σ_t, σ_rot per axis from the medians of the residual norms (n, 6) (χ₃ medians), which a
    minority of gross outliers cannot inflate."""
    c = 1.5382                                  # √(χ²₃ median)
    return tuple(float(np.median(np.linalg.norm(r[:, k:k + 3], axis=1)) / c) for k in (0, 3))


def _whitening(s_t, s_r):
    return np.diag(1.0 / np.maximum(np.repeat([s_t, s_r], 3), 1e-15))


def hand_eye_ml(T_base_hand: np.ndarray, T_cam_target: np.ndarray, measured: str = "auto", loss: str = "huber",
                noise=None, seed: int = 0, max_rounds: int = 30) -> HandEyeResult:
    """Hand-eye X = T_hand_cam and Z = T_base_target by maximum likelihood with a sensor noise model.

    Inputs: T_base_hand, T_cam_target (N, 4, 4), metres, N >= 3, with T_base_hand[i] X
    T_cam_target[i] = Z. measured: the frame of what the eye sensor measured, 'cam_target' (a camera
    seeing a board), 'target_cam' (a tracker seeing a marker: T_tracker_marker) or 'auto' (the
    frame where the start fits better; module docstring). loss: 'huber' (default, threshold
    :data:`HUBER_C`), 'cauchy' (:data:`CAUCHY_C`) or 'linear', on each pose's Mahalanobis distance
    dᵢ = ‖W rᵢ‖. noise: None (σ_t and σ_rot per axis estimated from the residuals), a pair
    (σ_t m, σ_rot rad), or a 6×6 covariance of [δt, δφ] (the fit "told the true noise model").

    Steps: starts from every closed form and from Shah's closed form on :data:`N_SUBSETS` random
    subsets of :data:`SUBSET_SIZE` poses (seeded); the start with the smallest robust score
    (:func:`_log_scale`, medians: outliers cannot win it) is refined by iteratively reweighted
    Levenberg–Marquardt: minimise Σ wᵢ ‖W rᵢ(X, Z)‖² over the perturbations [δX, δZ] (12) with
    W = diag(1/σ_t, 1/σ_rot), then re-estimate σ_t and σ_rot from the medians of the residual norms
    (:func:`_robust_sigmas`; a weighted mean square would let gross outliers inflate σ round after
    round) and the weights wᵢ = ψ(dᵢ)/dᵢ, until the parameters and weights settle.
    Covariance: (Jᵀ diag(w) J)⁻¹ with J the whitened Jacobian at the solution (central
    differences).
    Returns a :class:`HandEyeResult` with residuals of all poses, weights, σ's and covariances.
    Raises CalibrationError on degenerate motion or a singular fit.
    References: Dornaika and Horaud, "Simultaneous robot-world and hand-eye calibration", IEEE TRA
    14(4), 1998 (joint refinement); Strobl and Hirzinger, "Optimal hand-eye calibration", IROS 2006
    (weighting rotation and translation errors by their noise); Huber, "Robust estimation of a
    location parameter", Ann. Math. Stat. 35(1), 1964.
    """
    from scipy.optimize import least_squares
    _check_measured(measured, auto=True)
    if loss not in LOSSES:
        raise CalibrationError(f"hand-eye ml: loss must be one of {', '.join(LOSSES)}, got {loss!r}")
    H, E, motions = _prepare(T_base_hand, T_cam_target, "ml")
    W_given = _given_whitening(noise)
    names, Xs, Zs = _starts(H, E, motions, seed)
    frames = MEASURED if measured == "auto" else (measured,)
    scores = {f: _log_scale(pose_residuals(H, E, Xs, Zs, f)) for f in frames}
    measured = min(frames, key=lambda f: np.nanmin(scores[f]))
    k = int(np.nanargmin(scores[measured]))
    X, Z, start = Xs[k], Zs[k], names[k]

    def residuals(P):                      # P (..., 12): perturbations [δX, δZ] of the current X, Z
        return pose_residuals(H, E, geometry.perturb(X, P[..., :6]), geometry.perturb(Z, P[..., 6:]), measured)

    def whitened(P, Wm, w):                # (..., 6n): W rᵢ √wᵢ stacked
        return ((residuals(P) @ Wm.T) * np.sqrt(w)[:, None]).reshape(P.shape[:-1] + (-1,))

    def jacobian(P, Wm, w):                # (6n, 12), central differences
        rr = whitened(P + steps, Wm, w)
        return ((rr[:12] - rr[12:]) / (2 * step)).T

    step = 1e-6
    steps = step * np.concatenate([np.eye(12), -np.eye(12)])
    r = residuals(np.zeros(12))
    Wm = W_given if W_given is not None else _whitening(*_robust_sigmas(r))
    w = _weights(np.linalg.norm(r @ Wm.T, axis=1), loss)
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        if W_given is None:
            Wm = _whitening(*_robust_sigmas(r))
        sol = least_squares(whitened, np.zeros(12), jac=jacobian, args=(Wm, w), method="lm", xtol=1e-12,
                            ftol=1e-12)
        X, Z = geometry.perturb(X, sol.x[:6]), geometry.perturb(Z, sol.x[6:])
        r = residuals(np.zeros(12))
        w_new = _weights(np.linalg.norm(r @ Wm.T, axis=1), loss)
        settled = np.abs(sol.x).max() < 1e-9 and np.abs(w_new - w).max() < 1e-4
        w = w_new
        if settled and (W_given is not None or rounds > 1):
            break
    if W_given is None:
        s_t, s_r = _robust_sigmas(r)
        Wm = _whitening(s_t, s_r)
    else:
        s_t = s_r = None
    J = jacobian(np.zeros(12), Wm, w)
    JtJ = J.T @ J
    if not np.all(np.isfinite(JtJ)) or np.linalg.cond(JtJ) > 1e14:
        raise CalibrationError(f"hand-eye ml: the poses do not determine X and Z (condition of JᵀJ "
                               f"{np.linalg.cond(JtJ):.3g}); the motion is degenerate")
    cov = np.linalg.inv(JtJ)
    settings = {"measured": measured, "loss": loss, "start": start, "rounds": rounds, "seed": seed,
                "noise": "estimated" if noise is None else "given", "n_starts": len(names)}
    return HandEyeResult(X=X, Z=Z, method="ml", n_poses=len(H), n_motions=0, measured=measured, residuals=r,
                         weights=w, covariance=cov[:6, :6], covariance_z=cov[6:, 6:], covariance_joint=cov,
                         sigma_t_m=s_t, sigma_rot_rad=s_r, settings=settings)


# --------------------------------------------------------------------------- input the wrong way round
@dataclass
class OrientationCheck:
    """Result of :func:`check_input_orientation`. scores: variant → robust fit score (log of the
    product of the median translation (m) and rotation (rad) residuals, lower is better);
    figures: variant → (median translation mm, median rotation °); better: the variant that fits
    :data:`ORIENTATION_FACTOR` times better than the poses as given, or None; message: a line
    naming the flag(s) to use, or None."""

    scores: dict
    figures: dict
    better: str = None
    message: str = None


_VARIANT_FLAGS = {"eye poses inverted": "if the eye file holds the inverse transform, pass --invert-eye",
                  "hand poses inverted": "if the hand file holds the inverse transform, pass --invert-hand",
                  "hand and eye poses inverted": "if both files hold inverse transforms, pass --invert-hand --invert-eye"}


def check_input_orientation(T_base_hand: np.ndarray, T_cam_target: np.ndarray, seed: int = 0) -> "OrientationCheck":
    """Would the data fit far better with the eye poses, the hand poses, or both inverted?

    Each variant is solved in closed form (Park–Martin, Z fitted to X) and scored by the product
    of its median translation and rotation residuals in the better of the two measured frames.
    A variant whose product is :data:`ORIENTATION_FACTOR` times smaller than that of the poses as
    given is named, with the flag that applies it. Variants whose motion is degenerate are skipped.
    Two readings can never be told apart by the fit, as the chain H X E = Z holds for both: the
    hand and eye files in each other's place (then X' = Z⁻¹, Z' = X⁻¹), and both files inverted
    (X' = Z, Z' = X); the message says so when such a twin fits as well.
    Returns an :class:`OrientationCheck`.
    """
    H, E = _check_poses(T_base_hand, T_cam_target, "orientation check")
    inv = geometry.invert_transform
    variants = {"as given": (H, E), "eye poses inverted": (H, inv(E)), "hand poses inverted": (inv(H), E),
                "hand and eye poses inverted": (inv(H), inv(E))}
    scores, figures = {}, {}
    for name, (h, e) in variants.items():
        try:
            res = hand_eye_park(h, e, max_motions=500, seed=seed)
        except CalibrationError:
            continue
        best = None
        for f in MEASURED:
            r = pose_residuals(h, e, res.X, res.Z, f)
            s = float(_log_scale(r))
            if best is None or s < best[0]:
                best = (s, 1e3 * np.median(np.linalg.norm(r[:, :3], axis=1)),
                        np.degrees(np.median(np.linalg.norm(r[:, 3:], axis=1))))
        scores[name], figures[name] = best[0], best[1:]
    out = OrientationCheck(scores=scores, figures=figures)
    if "as given" not in scores:
        return out
    bound = scores["as given"] - np.log(ORIENTATION_FACTOR)
    fits = sorted((v for v in scores if v != "as given" and scores[v] < bound), key=scores.get)
    if not fits:
        return out
    # variants that fit about equally well (within a factor 2) are named in the order of the usual
    # slips, a tracker's T_tracker_marker given as recorded first
    near = [v for v in fits if scores[v] < scores[fits[0]] + np.log(2.0)]
    fits = sorted(near, key=list(_VARIANT_FLAGS).index) + [v for v in fits if v not in near]
    (t0, r0), (t1, r1) = figures["as given"], figures[fits[0]]
    out.better = fits[0]
    out.message = (f"the poses look the wrong way round: with the {fits[0]} the median residual is {t1:.3g} mm / "
                   f"{r1:.3g}° instead of {t0:.3g} mm / {r0:.3g}°; {_VARIANT_FLAGS[fits[0]]}")
    others = [f"{_VARIANT_FLAGS[v]} ({figures[v][0]:.3g} mm / {figures[v][1]:.3g}°)" for v in fits[1:]]
    if others:
        out.message += ("; also fitting: " + "; ".join(others) + " (only one reading is right: inverting both hand "
                        "and eye poses of a correct set fits as well, with X and Z exchanged)")
    return out
