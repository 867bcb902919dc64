"""Fusion of each frame's refined pose with what its neighbours in time predict for it.

A refined pose is exact only along the directions its image measured; along the others (a
surface of revolution's roll about its axis, a thin tool's tilt in depth) it is about as noisy as
the chain's pose. The object moves smoothly over a few frames, so the neighbouring frames predict
each frame's pose, and where the prediction is better than the frame's own posterior it is the
better estimate. Arrays in and out; poses T_cam_obj (m), covariances in the
:mod:`pipelines.geometry` perturbation ([δt, δφ], camera axes, decoupled).
"""

import numpy as np

from .. import geometry

#: half-width (frames) of the neighbourhood that predicts a frame
TIME_WINDOW = 4
#: per-axis σ of the object's motion about a quadratic in time over the window (mm, °): how far a
#: hand-held tool may leave constant acceleration within ±4 frames at 30 fps
MOTION_SIGMA_MM = 0.05
MOTION_SIGMA_DEG = 0.05


def motion_covariance(sigma_mm: float = MOTION_SIGMA_MM, sigma_deg: float = MOTION_SIGMA_DEG) -> np.ndarray:
    """Diagonal (6, 6) covariance (m², rad²) of the motion model's error from per-axis σ in mm and °."""
    return geometry.pose_covariance(sigma_mm * 1e-3, np.radians(sigma_deg))


def smooth_in_time(frames: np.ndarray, T: np.ndarray, cov: np.ndarray, window: int = TIME_WINDOW,
                   motion_cov: np.ndarray = None, times: np.ndarray = None):
    """Fuse each pose with the prediction of its neighbours in time, direction by direction in
    proportion to how well each is known.

    frames (F,) increasing frame indices; T (F, 4, 4) poses T_cam_obj (m); cov (F, 6, 6) their
    covariances (:mod:`pipelines.geometry` perturbation); window: half-width in frames;
    motion_cov (6, 6): covariance of the true motion about a quadratic in time over the window
    (default :func:`motion_covariance`); times (F,): the frames' times (s), the abscissa of the
    fit (a dropped frame or an uneven rate then bends nothing); None: the frame indices. Returns
    (T', cov') of the same shapes.

    Method: per frame i, the differences δ_j = pose_delta(T_j, T_i) of the other frames present
    within ±window frames (at least 4, on both sides) are fitted by a quadratic in time (a
    Savitzky–Golay fit of degree 2, which a motion of constant acceleration passes unchanged); its
    value at the frame, x_p = Σ h_j δ_j, predicts the pose with covariance C_p = Σ h_j² C_j + Q
    (independent per-frame errors; Q = motion_cov). The prediction and the frame's own pose
    (δ = 0, covariance C_i) are combined as two independent Gaussian measurements:
    K = C_i (C_i + C_p)⁻¹, T_i' = T_i ⊕ K x_p, C_i' = C_i − K C_i. Where the image measured a
    direction well (C_i ≪ Q) the frame keeps its own value; where only the chain's prior held it
    (C_i ≫ C_p) the prediction takes over: for ±4 frames its variance is 0.34 of the neighbours'
    (Σh² = 708 / 2064) and the fused one about 0.26 of the frame's. A frame without neighbours on
    both sides is left as it is.
    """
    T = np.asarray(T, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    Q = motion_covariance() if motion_cov is None else np.asarray(motion_cov, dtype=np.float64)
    T_out, C_out = T.copy(), cov.copy()
    pos = {int(f): n for n, f in enumerate(frames)}
    t = np.asarray(frames if times is None else times, dtype=np.float64)
    for n, f in enumerate(frames):
        js = [pos[int(f) + k] for k in range(-window, window + 1) if k and int(f) + k in pos]
        m = t[js] - t[n]
        if len(js) < 4 or m.min() > 0 or m.max() < 0:
            continue
        m = m / np.abs(m).max()                                # the fit's weights do not depend on the scale
        A = np.column_stack([np.ones_like(m), m, m * m])
        h = np.linalg.solve(A.T @ A, A.T)[0]                   # the fit's value at offset 0
        x_p = h @ geometry.pose_delta(T[js], T[n])
        C_p = np.einsum("j,jab->ab", h * h, cov[js]) + Q
        K = cov[n] @ np.linalg.inv(cov[n] + C_p)
        T_out[n] = geometry.perturb(T[n], K @ x_p)
        C = cov[n] - K @ cov[n]
        C_out[n] = 0.5 * (C + C.T)
    return T_out, C_out
