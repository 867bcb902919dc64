"""Hand-eye calibration: AX = XB (hand-eye) and AX = ZB (robot-world / tracker-camera).

The data are N synchronous pose pairs, metres:

* ``T_base_hand[i]`` (N, 4, 4): the hand (robot flange, or the tracked marker on a camera) in
  the base (robot base, or the optical tracker);
* ``T_cam_target[i]`` (N, 4, 4): the calibration target as seen by the eye (camera).

The target is fixed in the base and the eye is fixed on the hand, so every pose closes the chain
``T_base_hand[i] @ X @ T_cam_target[i] = Z`` with the two constants

* ``X = T_hand_cam`` — the hand-eye transform (what :func:`hand_eye_chou_kamel`,
  :func:`hand_eye_daniilidis` and :func:`hand_eye_robust` return),
* ``Z = T_base_target`` — where the target is (a by-product there; an unknown of its own in
  :func:`robot_world_hand_eye` and :func:`robot_world_hand_eye_shah`).

Relative motions (AX = XB): for poses i, j, ``A = T_base_hand[i]⁻¹ T_base_hand[j]`` (hand motion,
hand frame) and ``B = T_cam_target[i] T_cam_target[j]⁻¹`` (eye motion, camera frame) satisfy
``A X = X B``.

OpenCV, same data: ``cv2.calibrateHandEye(R_gripper2base, t_gripper2base, R_target2cam,
t_target2cam)`` takes gripper2base = T_base_hand and target2cam = T_cam_target and returns
cam2gripper = X. ``cv2.calibrateRobotWorldHandEye(R_world2cam, t_world2cam, R_base2gripper,
t_base2gripper)`` takes world2cam = T_cam_target (OpenCV's "world" is our target),
base2gripper = T_base_hand⁻¹, and returns base2world = Z⁻¹ and gripper2cam = X⁻¹
(translations shaped (3, 1)). :func:`opencv_hand_eye` and :func:`opencv_robot_world_hand_eye`
do this mapping.

Noise model of the refinement (:func:`refine_hand_eye_poses`, used by :func:`hand_eye_robust`
and :func:`robot_world_hand_eye`): the hand poses are exact and each eye pose is the truth
perturbed in the toolkit's convention, ``T_cam_target[i] = perturb(T_true, δᵢ)`` with
``δᵢ = [δt, δφ]``, ``δt ~ N(0, σ_t² I₃)`` (m, camera frame) and ``δφ ~ N(0, σ_rot² I₃)`` (rad),
independent between poses. The refinement is then maximum likelihood: it minimises over X and Z
``Σᵢ ‖δtᵢ‖²/ρ² + ‖δφᵢ‖²`` with ``δᵢ = pose_delta(T_cam_target[i], X⁻¹ T_base_hand[i]⁻¹ Z)`` and
the noise ratio ``ρ = σ_t/σ_rot`` (m/rad). ρ is a parameter, or (default) estimated from the
residuals. Residuals are per pose, hence independent, so ``Cov = (JᵀJ)⁻¹ σ̂²`` with
``σ̂² = ‖r‖²/(6n − 12)`` (12 unknowns) is honest; a refinement over pose *pairs* would not be
(each pose enters many pairs).

Every result reports the same residual figures: the RMS (over the inlier poses) of the rotation
and translation parts of ``δᵢ`` above, with Z fitted to X where the method gives none.
Degenerate motion raises :class:`CalibrationError`: fewer than 3 poses, relative rotations all
below :data:`MIN_ROTATION_DEG` (near-pure translations), or rotation axes all within
:data:`MIN_AXIS_ANGLE_DEG` of one line (rotation about a single axis).
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import geometry
from ..errors import CalibrationError
from ..io import TransformRecord
from ..sync.streams import match_stamps

#: fewest poses accepted
MIN_POSES = 3
#: below this largest relative rotation (degrees) the motion counts as pure translation
MIN_ROTATION_DEG = 2.0
#: below this largest angle between relative rotation axes (degrees) all rotations share one axis
MIN_AXIS_ANGLE_DEG = 5.0
#: relative motions formed from all pose pairs, at most this many (a seeded random subset beyond)
MAX_MOTIONS = 2000
#: initial noise ratio σ_t/σ_rot, m/rad (1 mm per 0.23°), before it is estimated from residuals
DEFAULT_NOISE_RATIO = 0.25
#: fewest poses from which the noise ratio is estimated (else the given or default ratio stays)
MIN_POSES_RATIO_ESTIMATE = 5
#: range the estimated noise ratio is clamped to (m/rad)
NOISE_RATIO_RANGE = (1e-5, 10.0)
#: poses whose whitened squared residual exceeds this χ²₆ quantile are outliers (robust pipeline);
#: 0.9999 (5.3 σ): a clean pose of a 20-pose set is dropped in about 0.2 % of calibrations
OUTLIER_CHI2_QUANTILE = 0.9999
#: quantile of the squared motion residuals minimised by the robust pipeline's sampling stage
LQS_QUANTILE = 0.3
#: a motion is an inlier of the sampling stage if its squared residual is within this factor of
#: that quantile (about 5.5× the residual magnitude)
MOTION_INLIER_FACTOR = 30.0

HAND_EYE_METHODS = ("robust", "chou-kamel", "daniilidis", "opencv-tsai", "opencv-park", "opencv-horaud",
                    "opencv-andreff", "opencv-daniilidis")
ROBOT_WORLD_METHODS = ("refined", "shah", "opencv-shah", "opencv-li")


# --------------------------------------------------------------------------- results
@dataclass
class HandEyeResult:
    """Result of a hand-eye calibration.

    X (4×4): T_hand_cam. Z (4×4): T_base_target (estimated jointly, or fitted to X).
    method: name. n_poses: poses given. n_motions: relative motions the solver used (0 for the
    pose-based AX = ZB methods). inliers (n_poses,) bool: poses the final estimate used.
    motion_inliers: (n_motions_formed,) bool over :attr:`motions` (robust pipeline) or None.
    rotation_rms_deg, translation_rms_mm: RMS over the inlier poses of the eye-pose residual
    (module docstring). covariance (6×6) of X in the geometry.perturb convention
    ([δt m, δφ rad], parent = hand frame) or None; covariance_z likewise for Z (parent = base);
    covariance_joint (12×12) over [δX, δZ]. sigma_rot_rad, sigma_t_m: noise estimated from the
    residuals (refined methods). noise_ratio: σ_t/σ_rot used (m/rad). settings: parameters.
    """

    X: np.ndarray
    Z: np.ndarray
    method: str
    n_poses: int
    n_motions: int
    inliers: np.ndarray
    rotation_rms_deg: float
    translation_rms_mm: float
    covariance: np.ndarray = None
    covariance_z: np.ndarray = None
    covariance_joint: np.ndarray = None
    sigma_rot_rad: float = None
    sigma_t_m: float = None
    noise_ratio: float = None
    motion_inliers: np.ndarray = None
    settings: dict = field(default_factory=dict)

    @property
    def n_inliers(self):
        return int(np.count_nonzero(self.inliers))

    def _record(self, matrix, cov, parent, child, which):
        extra = {"n_poses": self.n_poses, "n_motions": self.n_motions, "n_inliers": self.n_inliers,
                 "outlier_indices": np.flatnonzero(~self.inliers), "estimated": which,
                 "chain": "T_base_hand[i] @ X @ T_cam_target[i] = Z; X = T_hand_cam, Z = T_base_target"}
        if self.sigma_rot_rad is not None:
            extra["noise_model"] = ("eye poses perturbed (translation then rotation, camera frame, isotropic); "
                                    "covariance = (J^T J)^-1 sigma^2, sigma^2 = |r|^2 / (6n - 12)")
            extra["noise_sigma_rot_deg"] = float(np.degrees(self.sigma_rot_rad))
            extra["noise_sigma_t_mm"] = float(self.sigma_t_m * 1e3)
            extra["noise_ratio_m_per_rad"] = float(self.noise_ratio)
        if self.settings:
            extra["settings"] = self.settings
        return TransformRecord(
            matrix=matrix, parent=parent, child=child, method=f"hand_eye_{self.method}", n_samples=self.n_inliers,
            transform_type="rigid",
            residuals={"rotation_rms_deg": self.rotation_rms_deg, "translation_rms_mm": self.translation_rms_mm},
            covariance=cov, extra=extra)

    def to_record(self, parent="hand", child="cam"):
        """X = T_hand_cam as a :class:`TransformRecord` (with its 6×6 covariance if any)."""
        return self._record(self.X, self.covariance, parent, child, "X")

    def z_record(self, parent="base", child="target"):
        """Z = T_base_target as a :class:`TransformRecord` (with its 6×6 covariance if any)."""
        return self._record(self.Z, self.covariance_z, parent, child, "Z")

    def summary(self):
        """A few lines for a person (mm, degrees)."""
        t, q = geometry.transform_to_pose(self.X)
        lines = [f"hand-eye ({self.method}): {self.n_inliers} of {self.n_poses} poses used"
                 + (f", {self.n_motions} motions" if self.n_motions else ""),
                 "X = T_hand_cam: translation (" + ", ".join(f"{v * 1e3:.3f}" for v in t) + ") mm, "
                 "quaternion xyzw (" + ", ".join(f"{v:.6f}" for v in q) + ")"]
        if self.covariance is not None:
            sd = np.sqrt(np.diag(self.covariance))
            lines.append("  1σ: translation (" + ", ".join(f"{v * 1e3:.3f}" for v in sd[:3]) + ") mm, rotation ("
                         + ", ".join(f"{np.degrees(v):.4f}" for v in sd[3:]) + ")°")
        tz = self.Z[:3, 3]
        lines.append("Z = T_base_target: translation (" + ", ".join(f"{v * 1e3:.3f}" for v in tz) + ") mm")
        lines.append(f"eye-pose residual RMS: rotation {self.rotation_rms_deg:.4f}°, "
                     f"translation {self.translation_rms_mm:.4f} mm")
        if self.sigma_rot_rad is not None:
            lines.append(f"noise estimate: σ_rot {np.degrees(self.sigma_rot_rad):.4f}°, "
                         f"σ_t {self.sigma_t_m * 1e3:.4f} mm")
        if self.n_inliers < self.n_poses:
            lines.append(f"outlier poses: {np.flatnonzero(~self.inliers).tolist()}")
        return "\n".join(lines)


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


def relative_motions(T_base_hand, T_cam_target, max_motions=MAX_MOTIONS, seed=0):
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


def check_motion(motions, method="hand-eye"):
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
def _fit_z(H, E, X, mask=None):
    """Z = T_base_target fitted to X: chordal mean rotation and mean translation of H_i X E_i."""
    Zi = H @ X @ E
    if mask is not None:
        Zi = Zi[mask]
    q = geometry.average_quaternions(geometry.matrix_to_quat(Zi[:, :3, :3]))
    return geometry.make_transform(geometry.quat_to_matrix(q), Zi[:, :3, 3].mean(axis=0))


def _eye_residuals(H, E, X, Z):
    """Eye-pose residuals (..., n, 6): pose_delta(T_cam_target_i, X⁻¹ H_i⁻¹ Z) = [δt m, δφ rad].
    X, Z may carry a leading batch axis (..., 4, 4)."""
    pred = geometry.invert_transform(X)[..., None, :, :] @ geometry.invert_transform(H) @ Z[..., None, :, :]
    dR = E[:, :3, :3] @ np.swapaxes(pred[..., :3, :3], -1, -2)
    phi = geometry.so3_log(dR) if dR.ndim == 3 else geometry.so3_log(dR.reshape(-1, 3, 3)).reshape(dR.shape[:-1])
    return np.concatenate([E[:, :3, 3] - pred[..., :3, 3], phi], axis=-1)


def _result(H, E, X, method, n_motions, Z=None, inliers=None, **kw):
    inliers = np.ones(len(H), bool) if inliers is None else inliers
    Z = _fit_z(H, E, X, inliers) if Z is None else Z
    r = _eye_residuals(H[inliers], E[inliers], X, Z)
    return HandEyeResult(
        X=X, Z=Z, method=method, n_poses=len(H), n_motions=int(n_motions), inliers=inliers,
        rotation_rms_deg=float(np.degrees(np.sqrt(np.mean(np.sum(r[:, 3:] ** 2, axis=1))))),
        translation_rms_mm=float(1e3 * np.sqrt(np.mean(np.sum(r[:, :3] ** 2, axis=1)))), **kw)


def _translation_lstsq(motions, R_X):
    """t_X from (R_A − I) t_X = R_X t_B − t_A, stacked over motions, linear least squares."""
    M = (motions.A[:, :3, :3] - np.eye(3)).reshape(-1, 3)
    rhs = (np.einsum("ij,mj->mi", R_X, motions.B[:, :3, 3]) - motions.A[:, :3, 3]).reshape(-1)
    return np.linalg.lstsq(M, rhs, rcond=None)[0]


def hand_eye_chou_kamel(T_base_hand, T_cam_target, max_motions=MAX_MOTIONS, seed=0):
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
    qa, qb = _quat_wxyz(motions.A[:, :3, :3]), _quat_wxyz(motions.B[:, :3, :3])
    right_b = _left_wxyz(qb)
    right_b[:, 1:, 1:] -= 2.0 * geometry.skew(qb[:, 1:])       # R(q) = L(q) with the cross term negated
    system = (_left_wxyz(qa) - right_b).reshape(-1, 4)
    q = np.linalg.svd(system, full_matrices=False)[2][-1]
    R_X = geometry.quat_to_matrix(q[[1, 2, 3, 0]] / np.linalg.norm(q))
    X = geometry.make_transform(R_X, _translation_lstsq(motions, R_X))
    return _result(H, E, X, "chou-kamel", len(motions))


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


def hand_eye_daniilidis(T_base_hand, T_cam_target, max_motions=MAX_MOTIONS, seed=0):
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
    X = _daniilidis_solve(_daniilidis_system(motions.A, motions.B))
    return _result(H, E, X, "daniilidis", len(motions))


def robot_world_hand_eye_shah(T_base_hand, T_cam_target):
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
    RH, RE = H[:, :3, :3], E[:, :3, :3]
    K = np.einsum("nji,nkl->nikjl", RE, RH).reshape(len(H), 9, 9)           # (R_Eᵀ ⊗ R_H)
    system = np.concatenate([K, np.broadcast_to(-np.eye(9), K.shape)], axis=2).reshape(-1, 18)
    v = np.linalg.svd(system, full_matrices=False)[2][-1]
    Rx, Rz = v[:9].reshape(3, 3, order="F"), v[9:].reshape(3, 3, order="F")
    det = np.linalg.det(Rx)
    scale = np.sign(det) * abs(det) ** (-1.0 / 3.0)
    Rx, Rz = geometry.nearest_rotation(scale * Rx), geometry.nearest_rotation(scale * Rz)
    M = np.concatenate([RH, np.broadcast_to(-np.eye(3), RH.shape)], axis=2).reshape(-1, 6)
    rhs = (-np.einsum("nij,jk,nk->ni", RH, Rx, E[:, :3, 3]) - H[:, :3, 3]).reshape(-1)
    sol = np.linalg.lstsq(M, rhs, rcond=None)[0]
    X, Z = geometry.make_transform(Rx, sol[:3]), geometry.make_transform(Rz, sol[3:])
    return _result(H, E, X, "shah", 0, Z=Z)


# --------------------------------------------------------------------------- refinement
@dataclass
class PoseRefinement:
    """Result of :func:`refine_hand_eye_poses`.

    X, Z (4×4); covariance (12×12) over [δX, δZ] in the perturb convention; residuals (n, 6)
    unweighted [δt m, δφ rad] per pose; sigma_rot_rad, sigma_t_m: noise estimates
    (σ̂_rot² = ‖r_w‖²/(6n − 12) on the whitened residuals, σ̂_t = ρ σ̂_rot); noise_ratio ρ (m/rad);
    rounds: weighting rounds; nfev: residual evaluations of the last round.
    """

    X: np.ndarray
    Z: np.ndarray
    covariance: np.ndarray
    residuals: np.ndarray
    sigma_rot_rad: float
    sigma_t_m: float
    noise_ratio: float
    rounds: int
    nfev: int


def _perturbed(X0, Z0, P):
    return geometry.perturb(X0, P[..., :6]), geometry.perturb(Z0, P[..., 6:])


def _weighted(H, E, X, Z, ratio):
    r = _eye_residuals(H, E, X, Z)
    return np.concatenate([r[..., :3] / ratio, r[..., 3:]], axis=-1).reshape(r.shape[:-2] + (-1,))


def _jacobian(H, E, X0, Z0, p, ratio, step=1e-6):
    """Central-difference Jacobian (6n × 12) of the whitened residuals at parameters p."""
    P = p + step * np.concatenate([np.eye(12), -np.eye(12)])
    r = _weighted(H, E, *_perturbed(X0, Z0, P), ratio)
    return ((r[:12] - r[12:]) / (2 * step)).T


def refine_hand_eye_poses(T_base_hand, T_cam_target, X0, Z0, noise_ratio=None, max_rounds=6):
    """Joint maximum-likelihood refinement of X = T_hand_cam and Z = T_base_target on the
    absolute poses, with covariance.

    Inputs: T_base_hand, T_cam_target (n, 4, 4), metres, n >= 3; initial X0, Z0 (4×4).
    Minimises Σᵢ ‖δtᵢ‖²/ρ² + ‖δφᵢ‖² with δᵢ = pose_delta(T_cam_target[i], X⁻¹ T_base_hand[i]⁻¹ Z)
    (noise model: module docstring) over the perturbations [δX, δZ] (12,) of geometry.perturb,
    by Levenberg–Marquardt (scipy.optimize.least_squares). noise_ratio ρ = σ_t/σ_rot (m/rad):
    fixed if given; if None it starts at :data:`DEFAULT_NOISE_RATIO` and, with n >=
    :data:`MIN_POSES_RATIO_ESTIMATE`, is re-estimated as ρ = σ̂_t/σ̂_rot from the two residual parts
    (σ̂² = Σ‖part‖²/(3n − 6) each) and the fit repeated until ρ changes < 1 %.
    Covariance: (JᵀJ)⁻¹ σ̂² with J the Jacobian at the solution (central differences, about the
    solution) and σ̂² = ‖r_w‖²/(6n − 12); residuals are per pose and independent.
    Returns a :class:`PoseRefinement`. Raises CalibrationError if JᵀJ is singular.
    """
    from scipy.optimize import least_squares
    H, E = _check_poses(T_base_hand, T_cam_target, "refinement")
    X, Z = geometry.check_transform(X0, name="X0"), geometry.check_transform(Z0, name="Z0")
    n = len(H)
    estimate = noise_ratio is None and n >= MIN_POSES_RATIO_ESTIMATE
    ratio = DEFAULT_NOISE_RATIO if noise_ratio is None else float(noise_ratio)
    if not ratio > 0:
        raise CalibrationError(f"refinement: noise_ratio must be > 0 m/rad, got {noise_ratio}")
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        Xs, Zs = X, Z
        sol = least_squares(lambda p: _weighted(H, E, *_perturbed(Xs, Zs, p), ratio), np.zeros(12),
                            jac=lambda p: _jacobian(H, E, Xs, Zs, p, ratio), method="lm", xtol=1e-14, ftol=1e-14)
        X, Z = _perturbed(Xs, Zs, sol.x)
        if not estimate:
            break
        r = _eye_residuals(H, E, X, Z)
        s_t, s_r = (np.sqrt(np.sum(r[:, k:k + 3] ** 2) / (3 * n - 6)) for k in (0, 3))
        new = float(np.clip(s_t / max(s_r, 1e-300), *NOISE_RATIO_RANGE))
        done = abs(new - ratio) <= 0.01 * ratio
        ratio = new
        if done:
            break
    J = _jacobian(H, E, X, Z, np.zeros(12), ratio)
    JtJ = J.T @ J
    if np.linalg.cond(JtJ) > 1e14:
        raise CalibrationError(f"refinement: the poses do not determine X and Z (condition of JᵀJ "
                               f"{np.linalg.cond(JtJ):.3g}); the motion is degenerate")
    rw = _weighted(H, E, X, Z, ratio)
    s2 = float(rw @ rw) / (6 * n - 12) if n > 2 else 0.0
    return PoseRefinement(X=X, Z=Z, covariance=np.linalg.inv(JtJ) * s2, residuals=_eye_residuals(H, E, X, Z),
                          sigma_rot_rad=float(np.sqrt(s2)), sigma_t_m=float(ratio * np.sqrt(s2)),
                          noise_ratio=ratio, rounds=rounds, nfev=int(sol.nfev))


def _refined_result(H, E, ref, method, n_motions, inliers=None, **kw):
    inliers = np.ones(len(H), bool) if inliers is None else inliers
    return _result(H, E, ref.X, method, n_motions, Z=ref.Z, inliers=inliers, covariance=ref.covariance[:6, :6],
                   covariance_z=ref.covariance[6:, 6:], covariance_joint=ref.covariance,
                   sigma_rot_rad=ref.sigma_rot_rad, sigma_t_m=ref.sigma_t_m, noise_ratio=ref.noise_ratio, **kw)


def robot_world_hand_eye(T_base_hand, T_cam_target, noise_ratio=None):
    """AX = ZB: X = T_hand_cam and Z = T_base_target, closed form then maximum likelihood.

    Inputs: T_base_hand, T_cam_target (N, 4, 4), metres, N >= 3, with
    T_base_hand[i] @ X @ T_cam_target[i] = Z (OpenCV mapping: module docstring). Start:
    :func:`robot_world_hand_eye_shah`; then :func:`refine_hand_eye_poses` (noise_ratio as there).
    Returns a :class:`HandEyeResult` with X, Z, their 6×6 covariances and the 12×12 joint one.
    No outlier rejection (use :func:`hand_eye_robust` for that; it solves the same chain).
    References: Shah 2013 (start); Dornaika and Horaud, "Simultaneous robot-world and hand-eye
    calibration", IEEE TRA 14(4), 1998 (joint nonlinear refinement).
    """
    start = robot_world_hand_eye_shah(T_base_hand, T_cam_target)
    H, E = _check_poses(T_base_hand, T_cam_target, "robot-world")
    ref = refine_hand_eye_poses(H, E, start.X, start.Z, noise_ratio)
    return _refined_result(H, E, ref, "refined", 0, settings={"noise_ratio": noise_ratio, "start": "shah"})


# --------------------------------------------------------------------------- robust pipeline
def _motion_residuals(motions, X):
    """Rotation (rad) and translation (m) residuals of A X − X B for candidates X (K, 4, 4)
    over motions (M): arrays (K, M)."""
    RA, tA, RB, tB = motions.A[:, :3, :3], motions.A[:, :3, 3], motions.B[:, :3, :3], motions.B[:, :3, 3]
    RX, tX = X[:, :3, :3], X[:, :3, 3]
    m, k = len(RA), len(RX)
    left = np.matmul(RA.reshape(3 * m, 3), RX).reshape(k, m, 3, 3)                     # R_A R_X
    right = np.matmul(RX, RB.transpose(1, 0, 2).reshape(3, 3 * m)).reshape(k, 3, m, 3).transpose(0, 2, 1, 3)
    chord = np.linalg.norm((left - right).reshape(k, m, 9), axis=-1)                    # ‖R_A R_X − R_X R_B‖_F
    rot = 2.0 * np.arcsin(np.clip(chord / np.sqrt(8.0), 0.0, 1.0))                      # = 2√2 sin(θ/2)
    trans = (tX @ RA.reshape(3 * m, 3).T).reshape(k, m, 3) + tA - np.swapaxes(RX @ tB.T, 1, 2) - tX[:, None, :]
    return rot, np.linalg.norm(trans, axis=-1)


def _robust_scale(e):
    return 1.4826 * float(np.median(e))


def _pose_test_statistic(H, E, ref, mask, robust):
    """Per-pose outlier statistic d²ᵢ = wᵢᵀ Sᵢ⁻¹ wᵢ / σ̂² (≈ χ²₆ for a pose that fits), all poses.

    wᵢ (6,): whitened residual [δt/ρ, δφ] at the refined X, Z; Jᵢ (6 × 12) its Jacobian; P = (JᵀJ)⁻¹
    over the fitted poses. Sᵢ = I − Jᵢ P Jᵢᵀ for a fitted pose (its residual is shrunk by its
    leverage) and I + Jᵢ P Jᵢᵀ for a left-out one (prediction error adds the estimate's). σ̂²: the
    refinement's estimate, or with ``robust`` the median of wᵢᵀ Sᵢ⁻¹ wᵢ over the fitted poses
    divided by the χ²₆ median (an outlier in the fitted set cannot inflate it).
    """
    from scipy.stats import chi2
    n, ratio = len(H), ref.noise_ratio
    w = _weighted(H, E, ref.X, ref.Z, ratio).reshape(n, 6)
    J = _jacobian(H, E, ref.X, ref.Z, np.zeros(12), ratio).reshape(n, 6, 12)
    Jf = J[mask].reshape(-1, 12)
    G = J @ np.linalg.inv(Jf.T @ Jf) @ np.swapaxes(J, 1, 2)
    S = np.eye(6) + np.where(mask, -1.0, 1.0)[:, None, None] * G + 1e-9 * np.eye(6)
    q = np.einsum("ni,ni->n", w, np.linalg.solve(S, w[..., None])[..., 0])
    s2 = np.median(q[mask]) / chi2.ppf(0.5, 6) if robust else ref.sigma_rot_rad ** 2
    return q / max(s2, 1e-30)


def hand_eye_robust(T_base_hand, T_cam_target, noise_ratio=None, screw_tol=None, max_motions=MAX_MOTIONS,
                    n_hypotheses=300, seed=0, min_motion_angle_deg=MIN_ROTATION_DEG,
                    outlier_quantile=OUTLIER_CHI2_QUANTILE):
    """Robust hand-eye X = T_hand_cam, in the manner of Furrer et al. (ETH hand_eye_calibration),
    with covariance.

    Inputs: T_base_hand, T_cam_target (N, 4, 4), metres, N >= 3, paired; a fraction of the pairs
    may be wrong (outliers). Steps:

    1. relative motions from all pose pairs (at most ``max_motions``, seeded subset); motions
       rotating by less than ``min_motion_angle_deg`` on either side have no defined screw axis
       and are left to the pose stage;
    2. screw-consistency filter: a motion is kept if |θ_A − θ_B| and |d_A − d_B| (rotation angle,
       translation along the screw axis) are within ``screw_tol`` = (rad, m); by default each
       tolerance is 4 robust σ (1.4826 · median) of its own differences over the motions;
    3. sampling (seeded): ``n_hypotheses`` minimal sets of two consistent motions with axes
       ≥ :data:`MIN_AXIS_ANGLE_DEG` apart, each solved by Daniilidis' dual-quaternion method; the
       hypothesis with the least :data:`LQS_QUANTILE` quantile of e = r_rot² + (r_t/ρ_m)² over the
       consistent motions wins (least quantile of squares, Rousseeuw 1984; ρ_m = the ratio of the
       two screw tolerances); it is re-solved (Daniilidis) on the better half of its inlier motions,
       twice (local optimisation), and the inlier motions are those with e within
       :data:`MOTION_INLIER_FACTOR` times that quantile (generous: motion residuals are
       heteroscedastic, their spread grows with the motion); a pose is an inlier if at least half
       its consistent motions are;
    4. refinement on the absolute poses (:func:`refine_hand_eye_poses`, the module's noise model,
       ``noise_ratio`` as there) and pose-level outlier rejection: a pose is an outlier if its
       whitened squared residual ‖δt/σ̂_t‖² + ‖δφ/σ̂_rot‖² exceeds
       the χ²₆ quantile ``outlier_quantile`` (σ̂ from the median in the first round, then the
       refinement's estimate over the current inliers, with the leverage of each pose taken into
       account); refit until the inlier set is stable under the second.

    Returns a :class:`HandEyeResult` with covariance (6×6, perturb convention), inliers over poses
    and motion_inliers over the formed motions. Raises CalibrationError on degenerate motion or
    when too few consistent motions / inlier poses remain.
    References: Furrer, Fehr, Novkovic, Sommer, Gilitschenski, Siegwart, "Evaluation of combined
    time-offset estimation and hand-eye calibration on robotic datasets", Field and Service
    Robotics, 2017; Daniilidis 1999 (minimal solver); Fischler and Bolles, CACM 24(6), 1981.
    """
    from scipy.stats import chi2
    method = "robust"
    H, E, motions = _prepare(T_base_hand, T_cam_target, method, max_motions, seed)
    rng = np.random.default_rng(seed)
    n = len(H)
    # 2. screw-consistency filter
    usable = np.minimum(motions.angle_a, motions.angle_b) >= np.radians(min_motion_angle_deg)
    e_angle = np.abs(motions.angle_a - motions.angle_b)
    e_pitch = np.abs(motions.pitch_a - motions.pitch_b)
    if screw_tol is None:
        tol_angle = max(4 * _robust_scale(e_angle[usable]), 1e-9) if usable.any() else 0.0
        tol_pitch = max(4 * _robust_scale(e_pitch[usable]), 1e-9) if usable.any() else 0.0
    else:
        tol_angle, tol_pitch = map(float, screw_tol)
    consistent = np.flatnonzero(usable & (e_angle <= tol_angle) & (e_pitch <= tol_pitch))
    if len(consistent) < 2:
        raise CalibrationError(
            f"{method}: only {len(consistent)} of {len(motions)} relative motions pass the screw-consistency filter "
            f"(|Δθ| ≤ {np.degrees(tol_angle):.3g}°, |Δd| ≤ {tol_pitch * 1e3:.3g} mm, rotation ≥ "
            f"{min_motion_angle_deg:g}°); need at least 2")
    sub = Motions(motions.A[consistent], motions.B[consistent], motions.i[consistent], motions.j[consistent])
    # 3. minimal sets with the dual-quaternion solver, least-quantile-of-squares choice
    ratio_m = tol_pitch / tol_angle if tol_angle > 0 and tol_pitch > 0 else DEFAULT_NOISE_RATIO
    ratio_m = float(np.clip(ratio_m, *NOISE_RATIO_RANGE))
    pairs = rng.integers(0, len(sub), size=(4 * n_hypotheses, 2))
    cos_axes = np.abs(np.einsum("ki,ki->k", sub.axis_a[pairs[:, 0]], sub.axis_a[pairs[:, 1]]))
    pairs = pairs[(pairs[:, 0] != pairs[:, 1]) & (cos_axes < np.cos(np.radians(MIN_AXIS_ANGLE_DEG)))][:n_hypotheses]
    if len(pairs) == 0:
        raise CalibrationError(f"{method}: the {len(sub)} consistent motions all rotate about one axis")
    S = _daniilidis_system(sub.A[pairs], sub.B[pairs])
    candidates = _daniilidis_solve(S)
    score_idx = rng.choice(len(sub), min(len(sub), 500), replace=False)
    rot, trans = _motion_residuals(Motions(sub.A[score_idx], sub.B[score_idx], sub.i[score_idx], sub.j[score_idx]),
                                   candidates)
    scores = np.quantile(rot ** 2 + (trans / ratio_m) ** 2, LQS_QUANTILE, axis=1)
    X0 = candidates[np.nanargmin(scores)]
    for _ in range(2):              # local optimisation: re-solve on the motions that fit best, rescore
        rot, trans = _motion_residuals(sub, X0[None])
        e = rot[0] ** 2 + (trans[0] / ratio_m) ** 2
        good = e <= MOTION_INLIER_FACTOR * max(np.quantile(e, LQS_QUANTILE), 1e-30)
        best = good & (e <= np.quantile(e, 0.5))
        if best.sum() >= 2:
            X0 = _daniilidis_solve(_daniilidis_system(sub.A[best], sub.B[best]))
    motion_inliers = np.zeros(len(motions), bool)
    motion_inliers[consistent[good]] = True
    count = np.bincount(sub.i, minlength=n) + np.bincount(sub.j, minlength=n)
    votes = np.bincount(sub.i[good], minlength=n) + np.bincount(sub.j[good], minlength=n)
    mask = (count > 0) & (votes >= 0.5 * count)
    if mask.sum() < MIN_POSES:
        raise CalibrationError(f"{method}: only {mask.sum()} poses agree with the best motion hypothesis; "
                               f"need at least {MIN_POSES}")
    # 4. refinement on absolute poses with pose-level outlier rejection
    X, Z = X0, _fit_z(H, E, X0, mask)
    bound = chi2.ppf(outlier_quantile, 6)
    seen = []
    for round_ in range(10):
        ref = refine_hand_eye_poses(H[mask], E[mask], X, Z, noise_ratio)
        X, Z = ref.X, ref.Z
        d2 = _pose_test_statistic(H, E, ref, mask, robust=round_ == 0)
        new = d2 <= bound
        if new.sum() < MIN_POSES:
            raise CalibrationError(f"{method}: only {new.sum()} poses are inliers after refinement; "
                                   f"need at least {MIN_POSES}")
        if round_ > 0 and (np.array_equal(new, mask) or any(np.array_equal(new, s) for s in seen)):
            break                   # stable under the efficient σ̂ (or cycling)
        if round_ > 0:
            seen.append(mask)
        mask = new
    else:
        ref = refine_hand_eye_poses(H[mask], E[mask], X, Z, noise_ratio)
    settings = {"noise_ratio": noise_ratio, "screw_tol_deg_mm": [float(np.degrees(tol_angle)), tol_pitch * 1e3],
                "max_motions": max_motions, "n_hypotheses": int(len(pairs)), "seed": seed,
                "outlier_quantile": outlier_quantile,
                "n_consistent_motions": int(len(consistent))}
    return _refined_result(H, E, ref, method, int(good.sum()), inliers=mask, motion_inliers=motion_inliers,
                           settings=settings)


# --------------------------------------------------------------------------- OpenCV, same data
_CV_HAND_EYE = {"tsai": "CALIB_HAND_EYE_TSAI", "park": "CALIB_HAND_EYE_PARK", "horaud": "CALIB_HAND_EYE_HORAUD",
                "andreff": "CALIB_HAND_EYE_ANDREFF", "daniilidis": "CALIB_HAND_EYE_DANIILIDIS"}
_CV_ROBOT_WORLD = {"shah": "CALIB_ROBOT_WORLD_HAND_EYE_SHAH", "li": "CALIB_ROBOT_WORLD_HAND_EYE_LI"}


def _cv_split(T):
    return [np.ascontiguousarray(M[:3, :3]) for M in T], [np.ascontiguousarray(M[:3, 3:4]) for M in T]


def opencv_hand_eye(T_base_hand, T_cam_target, method="park"):
    """X = T_hand_cam from OpenCV's ``cv2.calibrateHandEye`` on the same data.

    gripper2base = T_base_hand, target2cam = T_cam_target, cam2gripper = X. method: one of
    tsai, park, horaud, andreff, daniilidis. Returns a :class:`HandEyeResult` (no covariance).
    """
    import cv2
    if method not in _CV_HAND_EYE:
        raise CalibrationError(f"opencv hand-eye: method must be one of {', '.join(_CV_HAND_EYE)}, got {method!r}")
    H, E, motions = _prepare(T_base_hand, T_cam_target, f"opencv-{method}")
    R, t = cv2.calibrateHandEye(*_cv_split(H), *_cv_split(E), method=getattr(cv2, _CV_HAND_EYE[method]))
    X = geometry.make_transform(geometry.nearest_rotation(R), np.asarray(t).reshape(3))
    return _result(H, E, X, f"opencv-{method}", len(motions))


def opencv_robot_world_hand_eye(T_base_hand, T_cam_target, method="shah"):
    """X = T_hand_cam and Z = T_base_target from OpenCV's ``cv2.calibrateRobotWorldHandEye``.

    world2cam = T_cam_target, base2gripper = T_base_hand⁻¹; base2world = Z⁻¹, gripper2cam = X⁻¹.
    method: shah or li. Returns a :class:`HandEyeResult` (no covariance).
    """
    import cv2
    if method not in _CV_ROBOT_WORLD:
        raise CalibrationError(f"opencv robot-world: method must be one of {', '.join(_CV_ROBOT_WORLD)}, "
                               f"got {method!r}")
    H, E, _ = _prepare(T_base_hand, T_cam_target, f"opencv-{method}")
    R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
        *_cv_split(E), *_cv_split(geometry.invert_transform(H)), method=getattr(cv2, _CV_ROBOT_WORLD[method]))
    Zinv = geometry.make_transform(geometry.nearest_rotation(R_bw), np.asarray(t_bw).reshape(3))
    Xinv = geometry.make_transform(geometry.nearest_rotation(R_gc), np.asarray(t_gc).reshape(3))
    return _result(H, E, geometry.invert_transform(Xinv), f"opencv-{method}", 0, Z=geometry.invert_transform(Zinv))


# --------------------------------------------------------------------------- synthetic rigs
@dataclass
class SyntheticRig:
    """A simulated hand-eye data set with ground truth (see :func:`synthetic_rig`).

    T_base_hand, T_cam_target (N, 4, 4) as measured; T_cam_target_true (N, 4, 4); X = T_hand_cam,
    Z = T_base_target (truth); outliers (N,) bool: poses whose eye pose was corrupted.
    """

    T_base_hand: np.ndarray
    T_cam_target: np.ndarray
    T_cam_target_true: np.ndarray
    X: np.ndarray
    Z: np.ndarray
    outliers: np.ndarray


def synthetic_rig(n_poses=15, sigma_rot_rad=0.0, sigma_t_m=0.0, outlier_fraction=0.0, seed=0, noise_seed=None,
                  distance_m=0.5, tilt_deg=35.0):
    """Simulate a hand-eye rig: a camera on a hand viewing a fixed target.

    Geometry (from ``seed``): X = T_hand_cam with a random rotation and a 5–15 cm offset; Z =
    T_base_target 0.8 m from the base. Camera i looks at the target from ``distance_m`` (± 20 %),
    its optical axis tilted up to ``tilt_deg`` from the target normal, with a random roll about
    it; T_base_hand = T_base_cam X⁻¹ and T_cam_target = T_base_cam⁻¹ Z.
    Noise (from ``noise_seed``, default seed + 1): the module's model, eye poses perturbed by
    δ = [δt, δφ] with isotropic σ_t (m) and σ_rot (rad). Outliers: round(outlier_fraction · N)
    poses (chosen with the noise seed) get an extra corruption of their eye pose, a rotation of
    5–30° about a random axis and a shift of 20–100 mm in a random direction.
    Returns a :class:`SyntheticRig`.
    """
    g = np.random.default_rng(seed)
    rng = np.random.default_rng(seed + 1 if noise_seed is None else noise_seed)
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)          # noqa: E731
    X = geometry.make_transform(geometry.so3_exp(unit(g.normal(size=3)) * g.uniform(0.3, 2.5)),
                                unit(g.normal(size=3)) * g.uniform(0.05, 0.15))
    Z = geometry.make_transform(geometry.so3_exp(g.normal(0, 0.3, 3)), [0.8, 0.1, -0.1])
    tilt = np.radians(tilt_deg) * np.sqrt(g.uniform(0, 1, n_poses))
    azim = g.uniform(-np.pi, np.pi, n_poses)
    view = np.stack([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim), np.cos(tilt)], -1)
    pos_target = view * (distance_m * g.uniform(0.8, 1.2, n_poses))[:, None]   # camera in the target frame
    z_cam = -unit(pos_target)
    x0 = unit(np.cross(z_cam, g.normal(size=(n_poses, 3))))
    R_target_cam = np.stack([x0, np.cross(z_cam, x0), z_cam], axis=-1)
    T_base_cam = Z @ geometry.make_transform(R_target_cam, pos_target)
    H = T_base_cam @ geometry.invert_transform(X)
    E_true = geometry.invert_transform(T_base_cam) @ Z
    delta = np.concatenate([rng.normal(0, sigma_t_m, (n_poses, 3)), rng.normal(0, sigma_rot_rad, (n_poses, 3))], 1)
    E = geometry.perturb(E_true, delta)
    outliers = np.zeros(n_poses, bool)
    k = int(round(outlier_fraction * n_poses))
    if k:
        outliers[rng.choice(n_poses, k, replace=False)] = True
        bad = np.concatenate([unit(rng.normal(size=(k, 3))) * rng.uniform(0.02, 0.1, (k, 1)),
                              unit(rng.normal(size=(k, 3))) * np.radians(rng.uniform(5, 30, (k, 1)))], 1)
        E[outliers] = geometry.perturb(E[outliers], bad)
    return SyntheticRig(T_base_hand=H, T_cam_target=E, T_cam_target_true=E_true, X=X, Z=Z, outliers=outliers)


# --------------------------------------------------------------------------- pairing by time
@dataclass
class PosePairing:
    """Two pose streams paired by nearest timestamp (see :func:`pair_poses_by_time`).

    T_a, T_b (K, 4, 4); times_a, times_b (K,) seconds; index_a, index_b (K,) indices into the
    inputs; dt (K,) = times_b − times_a. unmatched_a, unmatched_b: visible poses of each stream
    left without a partner; invisible_a, invisible_b: poses dropped for a zero timestamp
    (tracker "not visible").
    """

    T_a: np.ndarray
    T_b: np.ndarray
    times_a: np.ndarray
    times_b: np.ndarray
    index_a: np.ndarray
    index_b: np.ndarray
    dt: np.ndarray
    unmatched_a: int
    unmatched_b: int
    invisible_a: int
    invisible_b: int

    def __len__(self):
        return len(self.index_a)


def _check_stream(times, T, name):
    t = np.asarray(times, dtype=np.float64)
    if t.ndim != 1 or not np.all(np.isfinite(t)):
        raise CalibrationError(f"pairing: {name} times must be a finite 1-D array, got shape {t.shape}")
    T = geometry.check_transform(T, name=f"pairing: {name} poses")
    if T.shape != (len(t), 4, 4):
        raise CalibrationError(f"pairing: {len(t)} {name} times but poses of shape {T.shape}")
    return t, T


def _smallest_gap(ta, tb):
    """Smallest |ta[i] − tb[j]| over all pairs (seconds)."""
    sb = np.sort(tb)
    k = np.clip(np.searchsorted(sb, ta), 1, len(sb) - 1) if len(sb) > 1 else np.zeros(len(ta), int)
    return float(np.min(np.minimum(np.abs(sb[k] - ta), np.abs(sb[np.maximum(k - 1, 0)] - ta))))


def pair_poses_by_time(times_a, T_a, times_b, T_b, tolerance_s):
    """Pair two timestamped pose streams by nearest timestamp within ``tolerance_s`` seconds.

    times_a (Na,), T_a (Na, 4, 4), times_b (Nb,), T_b (Nb, 4, 4). Poses stamped 0 are
    "not visible" and dropped. Pairs are matched one to one by
    :func:`pipelines.sync.streams.match_stamps` (within tolerance_s, closest first). Pairs come
    out in the order of stream a. Returns a :class:`PosePairing` with the unmatched counts of both
    sides. Raises CalibrationError if nothing pairs (reports the smallest gap seen).
    """
    ta, Ta = _check_stream(times_a, T_a, "a")
    tb, Tb = _check_stream(times_b, T_b, "b")
    if not tolerance_s > 0:
        raise CalibrationError(f"pairing: tolerance_s must be > 0, got {tolerance_s}")
    va, vb = np.flatnonzero(ta != 0), np.flatnonzero(tb != 0)
    if len(va) == 0 or len(vb) == 0:
        raise CalibrationError(f"pairing: no visible poses (nonzero stamps): {len(va)} in a, {len(vb)} in b")
    pairs = match_stamps(ta[va], tb[vb], tolerance_s)
    if len(pairs) == 0:
        raise CalibrationError(f"pairing: no pose pairs within {tolerance_s:g} s; the smallest time gap is "
                               f"{_smallest_gap(ta[va], tb[vb]):.6g} s (are the clocks offset?)")
    ia, ib = va[pairs[:, 0]], vb[pairs[:, 1]]
    return PosePairing(T_a=Ta[ia], T_b=Tb[ib], times_a=ta[ia], times_b=tb[ib], index_a=ia, index_b=ib,
                       dt=tb[ib] - ta[ia], unmatched_a=int(len(va) - len(ia)), unmatched_b=int(len(vb) - len(ib)),
                       invisible_a=int(len(ta) - len(va)), invisible_b=int(len(tb) - len(vb)))


# --------------------------------------------------------------------------- files (the CLI's function)
@dataclass
class HandEyeRun:
    """What :func:`calibrate_hand_eye_files` did: pairing, result, files written."""

    pairing: PosePairing
    result: HandEyeResult
    model: str
    written: list

    def summary(self):
        """The lines the CLI prints."""
        p = self.pairing
        lines = [f"paired {len(p)} poses within ±{np.abs(p.dt).max() * 1e3:.3f} ms (max |Δt|); unmatched: "
                 f"{p.unmatched_a} hand, {p.unmatched_b} eye; not visible (stamp 0): {p.invisible_a} hand, "
                 f"{p.invisible_b} eye", self.result.summary()]
        lines += [f"wrote {w}" for w in self.written]
        return "\n".join(lines)


def solve_hand_eye(T_base_hand, T_cam_target, method="robust", model="axxb", seed=0):
    """Dispatch by name: model 'axxb' (methods :data:`HAND_EYE_METHODS`) or 'axzb'
    (:data:`ROBOT_WORLD_METHODS`). Returns a :class:`HandEyeResult`."""
    if model == "axxb":
        table = {"robust": lambda H, E: hand_eye_robust(H, E, seed=seed),
                 "chou-kamel": hand_eye_chou_kamel, "daniilidis": hand_eye_daniilidis}
        table.update({f"opencv-{m}": (lambda H, E, m=m: opencv_hand_eye(H, E, m)) for m in _CV_HAND_EYE})
    elif model == "axzb":
        table = {"refined": robot_world_hand_eye, "shah": robot_world_hand_eye_shah}
        table.update({f"opencv-{m}": (lambda H, E, m=m: opencv_robot_world_hand_eye(H, E, m)) for m in _CV_ROBOT_WORLD})
    else:
        raise CalibrationError(f"hand-eye: model must be 'axxb' or 'axzb', got {model!r}")
    if method not in table:
        raise CalibrationError(f"hand-eye ({model}): method must be one of {', '.join(table)}, got {method!r}")
    return table[method](T_base_hand, T_cam_target)


def calibrate_hand_eye_files(hand_path, eye_path, out_path, method=None, model="axxb", tolerance_s=0.005,
                             z_out_path=None, invert_eye=False, frames=("hand", "cam"), z_frames=("base", "target"),
                             seed=0):
    """Hand-eye calibration from two TUM files; writes X (and for AX = ZB, Z) as transform YAML.

    hand_path: TUM poses T_base_hand (hand in base). eye_path: TUM poses T_cam_target (target in
    camera), or T_target_cam with ``invert_eye=True`` (ETH hand_eye_calibration's poses_W_E).
    Pairs them with :func:`pair_poses_by_time` (tolerance_s seconds), solves with
    :func:`solve_hand_eye` (method default 'robust' for model 'axxb', 'refined' for 'axzb'), writes
    X = T_hand_cam to ``out_path`` (frames = (parent, child)) and, for 'axzb', Z = T_base_target
    to ``z_out_path`` (default: out_path with '_Z' before the suffix; z_frames = (parent, child)).
    Returns a :class:`HandEyeRun`; print its summary().
    """
    from ..io import write_transform_yaml
    from ..sync.streams import read_tracker_tum
    hand, eye = read_tracker_tum(hand_path), read_tracker_tum(eye_path)
    T_eye = geometry.invert_transform(eye.T) if invert_eye else eye.T
    pairing = pair_poses_by_time(hand.times, hand.T, eye.times, T_eye, tolerance_s)
    method = method or ("robust" if model == "axxb" else "refined")
    result = solve_hand_eye(pairing.T_a, pairing.T_b, method, model, seed)
    written = [write_transform_yaml(out_path, result.to_record(*frames))]
    if model == "axzb":
        out_path = Path(out_path)
        z_out_path = z_out_path or out_path.with_name(out_path.stem + "_Z" + out_path.suffix)
        written.append(write_transform_yaml(z_out_path, result.z_record(*z_frames)))
    return HandEyeRun(pairing=pairing, result=result, model=model, written=written)
