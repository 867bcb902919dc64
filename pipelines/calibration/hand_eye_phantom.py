"""The microscope's hand-eye transform without a sweep: from the phantom seen by both the
tracker and the camera.

The tracker gives the rig marker's pose T_tracker_rig (a still microscope: its samples
averaged, :func:`static_pose`) and the phantom's pose T_tracker_phantom (pointer digitisation +
``register phantom``; or, with a marker fixed to the phantom, T_tracker_phantommarker averaged
· T_phantommarker_phantom from ``register phantom`` on points digitised in the marker's
frame); the camera gives T_cam_phantom (``register surface`` on a stereo cloud). Then

    X = T_rig_cam = T_tracker_rig⁻¹ · T_tracker_phantom · T_cam_phantom⁻¹

and its first-order covariance, with each link's share, is the chain analysis of
:mod:`pipelines.calibration.chain` (Barfoot and Furgale 2014). Beside a hand-eye X from a
sweep, :func:`compare_hand_eye` gives the difference (mm, degrees) and its Mahalanobis distance
under the two covariances summed (the two estimates share no data, so they are independent).

Metres and radians; covariances in the :mod:`pipelines.geometry` perturbation convention
(δ = [δt, δφ], parent frame, left). The workflow (files in, YAML out) is
:mod:`pipelines.calibration.hand_eye_phantom_files`.
"""

from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..errors import CalibrationError, GeometryError
from ..io import TransformRecord
from .chain import ChainAnalysis, ChainLink, analyze_chain

#: a "static" marker whose samples lie farther than this from their mean pose moved (or was bumped):
#: well above an optical tracker's noise (≈ 0.03–0.1 mm, 0.01–0.05° per sample), well below a touch
STATIC_MAX_TRANSLATION_M = 0.5e-3
STATIC_MAX_ROTATION_RAD = np.deg2rad(0.2)
#: fewest visible samples a static pose is averaged from (its covariance is their scatter / N)
MIN_STATIC_SAMPLES = 10


@dataclass
class StaticPose:
    """The mean of a still marker's samples: ``T`` (4×4), ``covariance`` (6×6, of the mean:
    the samples' scatter / N), ``n_samples`` used, ``n_hidden`` hidden (stamp-0) samples left
    out, ``spread_translation_m`` and ``spread_rotation_rad`` (largest deviation of a sample from
    the mean), ``window`` (t0, t1) or None."""

    T: np.ndarray
    covariance: np.ndarray
    n_samples: int
    n_hidden: int
    spread_translation_m: float
    spread_rotation_rad: float
    window: tuple = None

    def summary(self, name="marker"):
        return (f"{name}: mean of {self.n_samples} samples (spread {self.spread_translation_m * 1e3:.3f} mm, "
                f"{np.degrees(self.spread_rotation_rad):.3f}°; σ of the mean "
                f"{np.sqrt(np.trace(self.covariance[:3, :3])) * 1e3:.4f} mm, "
                f"{np.degrees(np.sqrt(np.trace(self.covariance[3:, 3:]))):.4f}°)"
                + (f", {self.n_hidden} hidden samples left out" if self.n_hidden else ""))


def static_pose(times, T, window=None, n_hidden=0, max_translation_m=STATIC_MAX_TRANSLATION_M,
                max_rotation_rad=STATIC_MAX_ROTATION_RAD, name="marker") -> StaticPose:
    """Average the samples of a marker that stood still.

    times: (N,) s; T: (N, 4, 4) its poses; samples stamped 0 (hidden, the stamp-0 rule of
    :mod:`pipelines.io.tum`) are never used; window: (t0, t1) s, the samples used (None: all);
    n_hidden: hidden samples already left out by the reader (reported). The mean is
    :func:`pipelines.geometry.mean_pose` (mean translation, quaternion mean rotation,
    Markley et al. 2007); its covariance is the samples' scatter Σ δᵢδᵢᵀ/(N − 1) / N with
    δᵢ = pose_delta(Tᵢ, T_mean) (independent samples; a tracker's noise is correlated over
    time and its bias is not in it, so this is a lower bound). Raises CalibrationError naming
    ``name`` when fewer than MIN_STATIC_SAMPLES visible samples remain, or when a sample lies
    more than ``max_translation_m`` / ``max_rotation_rad`` from the mean (the marker moved).
    """
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    try:
        T = geometry.check_transform(np.asarray(T, dtype=np.float64), name=f"{name} poses").reshape(-1, 4, 4)
    except GeometryError as e:
        raise CalibrationError(str(e)) from None
    if len(t) != len(T):
        raise CalibrationError(f"{name}: {len(t)} stamps for {len(T)} poses")
    visible = t != 0.0
    n_hidden = int(n_hidden) + int(np.count_nonzero(~visible))
    keep = visible.copy()
    if window is not None:
        t0, t1 = (float(w) for w in window)
        if not t0 < t1:
            raise CalibrationError(f"{name}: the window must run forward, got {t0:.6f} … {t1:.6f} s")
        keep &= (t >= t0) & (t <= t1)
    n = int(keep.sum())
    if n < MIN_STATIC_SAMPLES:
        where = f" in the window {window[0]:.3f} … {window[1]:.3f} s" if window is not None else ""
        raise CalibrationError(f"{name}: only {n} visible samples{where} ({n_hidden} hidden, stamp 0); need at least "
                               f"{MIN_STATIC_SAMPLES} of a still marker")
    T_mean, dt, dr = geometry.mean_pose(T[keep])
    if dt > max_translation_m or dr > max_rotation_rad:
        raise CalibrationError(
            f"{name}: the marker moved: its samples lie up to {dt * 1e3:.3f} mm and {np.degrees(dr):.3f}° from their "
            f"mean (a still marker stays within {max_translation_m * 1e3:g} mm and {np.degrees(max_rotation_rad):g}°); "
            "use a window where it stood still (--window T0 T1)")
    d = geometry.pose_delta(T[keep], T_mean)
    cov = (d.T @ d) / (n - 1) / n
    return StaticPose(T=T_mean, covariance=0.5 * (cov + cov.T), n_samples=n, n_hidden=n_hidden,
                      spread_translation_m=dt, spread_rotation_rad=dr,
                      window=None if window is None else (float(window[0]), float(window[1])))


@dataclass
class HandEyeComparison:
    """X from this route against another X (both T_rig_cam): translation difference (m) and
    rotation angle (rad); ``delta`` (6,) = pose_delta(X_route, X_other); ``mahalanobis``
    √(δᵀ (Σ_route + Σ_other)⁻¹ δ) (Σ_other taken as 0 when not given); ``with_other_covariance``."""

    translation_m: float
    rotation_rad: float
    delta: np.ndarray
    mahalanobis: float
    with_other_covariance: bool

    def summary(self, name="hand-eye X"):
        cov = "both covariances" if self.with_other_covariance else "this route's covariance only"
        return (f"difference to the {name}: {self.translation_m * 1e3:.3f} mm, {np.degrees(self.rotation_rad):.4f}°; "
                f"Mahalanobis distance {self.mahalanobis:.2f} ({cov}, 6 degrees of freedom)")


def compare_hand_eye(X, cov_X, X_other, cov_other=None) -> HandEyeComparison:
    """Compare two estimates of the same T_rig_cam (4×4) with their covariances (6×6 each,
    ``cov_other`` may be None). Returns a :class:`HandEyeComparison`."""
    try:
        X = geometry.check_transform(X, name="X")
        X_other = geometry.check_transform(X_other, name="the other X")
        S = geometry.check_covariance(cov_X, name="covariance of X")
        if cov_other is not None:
            S = S + geometry.check_covariance(cov_other, name="covariance of the other X")
    except GeometryError as e:
        raise CalibrationError(str(e)) from None
    delta = geometry.pose_delta(X, X_other)
    dt, dr = geometry.pose_error(X, X_other)
    maha = float(np.sqrt(max(delta @ np.linalg.pinv(S) @ delta, 0.0)))
    return HandEyeComparison(float(dt), float(dr), delta, maha, cov_other is not None)


@dataclass
class HandEyeFromPhantom(geometry.PoseSigmas):
    """Result of :func:`hand_eye_from_phantom`: ``X`` = T_rig_cam (4×4), ``covariance`` (6×6,
    first order, rig frame), ``analysis`` (the :class:`pipelines.calibration.chain.ChainAnalysis`,
    with the links, their shares and the Monte-Carlo check), ``comparison`` (a
    :class:`HandEyeComparison` or None), ``frames`` (parent, child)."""

    X: np.ndarray
    covariance: np.ndarray
    analysis: ChainAnalysis
    comparison: HandEyeComparison = None
    frames: tuple = ("rig", "camera")

    def lines(self):
        """The report for a person: X, its σ, the link shares, the comparison."""
        a = self.analysis
        t, q = geometry.transform_to_pose(self.X)
        out = [f"X = T_{self.frames[0]}_{self.frames[1]} (point-cloud route): translation "
               f"{' '.join(f'{v * 1e3:.3f}' for v in t)} mm, quaternion xyzw {' '.join(f'{v:.6f}' for v in q)}",
               f"  σ translation {' / '.join(f'{v * 1e3:.4f}' for v in self.std_translation_m)} mm "
               f"(RSS {np.sqrt(np.sum(self.std_translation_m ** 2)) * 1e3:.4f} mm), rotation "
               f"{' / '.join(f'{np.degrees(v):.4f}' for v in self.std_rotation_rad)}° "
               f"(RSS {np.degrees(np.sqrt(np.sum(self.std_rotation_rad ** 2))):.4f}°)",
               f"  at the target ({' '.join(f'{v * 1e3:.1f}' for v in a.target_m)} mm in {self.frames[1]}): "
               f"σ RSS {np.sqrt(np.trace(a.target_covariance)) * 1e3:.4f} mm"]
        for c in a.contributions:
            out.append(f"  share of {c.name}: translation at the target {c.share_translation:.1%}, "
                       f"rotation {c.share_rotation:.1%}")
        if a.monte_carlo is not None:
            out.append(f"  Monte-Carlo check ({a.monte_carlo.n_samples} samples): empirical / first-order trace ratio "
                       f"{a.monte_carlo.target_trace_ratio:.3f} (target), {a.monte_carlo.rotation_trace_ratio:.3f} "
                       "(rotation)")
        if self.comparison is not None:
            out.append("  " + self.comparison.summary())
        return out

    def to_record(self):
        """The transform YAML record (rigid, with the covariance, shares and comparison)."""
        rec = self.analysis.to_record()
        extra = dict(rec.extra)
        extra["route"] = "X = T_tracker_rig^-1 T_tracker_phantom T_cam_phantom^-1"
        extra["link_names"] = [c.name for c in self.analysis.contributions]
        if self.comparison is not None:
            c = self.comparison
            extra["comparison"] = {"translation_m": c.translation_m, "rotation_rad": c.rotation_rad,
                                   "delta": c.delta, "mahalanobis": c.mahalanobis,
                                   "with_other_covariance": c.with_other_covariance}
        residuals = dict(rec.residuals)
        residuals["std_translation_rss_m"] = float(np.sqrt(np.sum(self.std_translation_m ** 2)))
        return TransformRecord(matrix=self.X, parent=self.frames[0], child=self.frames[1],
                               method="hand-eye-from-phantom", n_samples=len(self.analysis.links),
                               transform_type="rigid", residuals=residuals, covariance=self.covariance, extra=extra)


def hand_eye_from_phantom(T_tracker_rig, cov_rig, T_tracker_phantom, cov_phantom, T_cam_phantom, cov_surface, *,
                          T_marker_phantom=None, cov_marker_phantom=None, X_compare=None, cov_compare=None,
                          target=None, frames=("rig", "camera"), n_samples=2000, seed=0) -> HandEyeFromPhantom:
    """X = T_rig_cam = T_tracker_rig⁻¹ · T_tracker_phantom · T_cam_phantom⁻¹ with its
    first-order covariance and each link's share.

    Each transform is 4×4 (m) with a 6×6 covariance of the stored transform (geometry.perturb
    convention). With ``T_marker_phantom`` (and its covariance), T_tracker_phantom /
    cov_phantom are the phantom marker's pose T_tracker_phantommarker and the phantom is
    T_tracker_phantommarker · T_phantommarker_phantom (four links). X_compare, cov_compare: a
    hand-eye X (T_rig_cam) to compare with (:func:`compare_hand_eye`; cov None allowed).
    target: (3,) point in the camera frame for the translation shares (default: the phantom's
    origin, T_cam_phantom's translation: where the route's error matters); frames: (rig name,
    camera name) for the record; n_samples, seed: the chain's Monte-Carlo check (0: none).
    Method: :func:`pipelines.calibration.chain.analyze_chain` (first-order compounding, Barfoot and
    Furgale, IEEE T-RO 30(3), 2014). Returns a :class:`HandEyeFromPhantom`; bad transforms or
    covariances raise CalibrationError naming the link.
    """
    links = [ChainLink(T_tracker_rig, cov_rig, name="rig marker", inverse=True, parent="tracker", child=frames[0])]
    if T_marker_phantom is None:
        links.append(ChainLink(T_tracker_phantom, cov_phantom, name="phantom", parent="tracker", child="phantom"))
    else:
        if cov_marker_phantom is None:
            raise CalibrationError("link 'phantom registration': T_marker_phantom needs its covariance")
        links += [ChainLink(T_tracker_phantom, cov_phantom, name="phantom marker", parent="tracker",
                            child="phantom_marker"),
                  ChainLink(T_marker_phantom, cov_marker_phantom, name="phantom registration", parent="phantom_marker",
                            child="phantom")]
    links.append(ChainLink(T_cam_phantom, cov_surface, name="surface registration", inverse=True, parent=frames[1],
                           child="phantom"))
    if target is None:
        target = links[-1].matrix[:3, 3]
    analysis = analyze_chain(links, target=target, n_samples=n_samples, seed=seed)
    comparison = None
    if X_compare is not None:
        comparison = compare_hand_eye(analysis.matrix, analysis.covariance, X_compare, cov_compare)
    return HandEyeFromPhantom(X=analysis.matrix, covariance=analysis.covariance, analysis=analysis,
                              comparison=comparison, frames=tuple(frames))
