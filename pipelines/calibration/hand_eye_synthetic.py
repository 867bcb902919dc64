"""Synthetic hand-eye rigs with ground truth, for tests and benchmarks (numpy and ``geometry``).

* :func:`synthetic_rig`: a camera on a hand viewing a fixed board (eye noise in the camera frame);
* :func:`tracker_rig`: built like a robot + optical tracker rig (a marker on the end effector seen
  from 1.0–1.4 m, one rotation axis barely used, noise on the robot and on the tracker's
  T_tracker_marker in the tracker frame).
"""

from dataclasses import dataclass

import numpy as np

from .. import geometry


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _corrupt(T, rng, k):
    """Gross errors for k poses: a rotation of 5–30° about a random axis, a shift of 20–100 mm."""
    bad = np.concatenate([_unit(rng.normal(size=(k, 3))) * rng.uniform(0.02, 0.1, (k, 1)),
                          _unit(rng.normal(size=(k, 3))) * np.radians(rng.uniform(5, 30, (k, 1)))], 1)
    return geometry.perturb(T, bad)


@dataclass
class SyntheticRig:
    """A simulated hand-eye data set with ground truth (see :func:`synthetic_rig`).

    T_base_hand, T_cam_target (N, 4, 4) as measured; T_cam_target_true (N, 4, 4); X = T_hand_cam,
    Z = T_base_target (truth); outliers (N,) bool: poses whose eye pose was corrupted. measured:
    the frame the eye noise was applied in ('cam_target' or 'target_cam'); noise_cov (6×6): its
    covariance of [δt m, δφ rad] (the true noise model).
    """

    T_base_hand: np.ndarray
    T_cam_target: np.ndarray
    T_cam_target_true: np.ndarray
    X: np.ndarray
    Z: np.ndarray
    outliers: np.ndarray
    measured: str = "cam_target"
    noise_cov: np.ndarray = None


def synthetic_rig(n_poses: int = 15, sigma_rot_rad: float = 0.0, sigma_t_m: float = 0.0, outlier_fraction: float = 0.0,
                  seed: int = 0, noise_seed: int = None, distance_m: float = 0.5, tilt_deg: float = 35.0) -> SyntheticRig:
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
    unit = _unit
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
        E[outliers] = _corrupt(E[outliers], rng, k)
    return SyntheticRig(T_base_hand=H, T_cam_target=E, T_cam_target_true=E_true, X=X, Z=Z, outliers=outliers,
                        noise_cov=geometry.pose_covariance(sigma_t_m, sigma_rot_rad))


def tracker_rig(n_poses: int = 300, sigma_t_m: float = 0.1e-3, sigma_rot_rad: float = np.radians(0.05),
                robot_sigma_t_m: float = 0.05e-3, robot_sigma_rot_rad: float = np.radians(0.01),
                outlier_fraction: float = 0.0, seed: int = 0, noise_seed: int = None, distance_m: float = None,
                workspace_m: float = 0.05, tilt_deg: tuple = (25.0, 20.0, 2.0)) -> SyntheticRig:
    """Simulate a robot + optical tracker hand-eye rig (the layout of a real one).

    Geometry (from ``seed``): X = T_EE_marker with a random rotation and an 8–12 cm offset; the
    end effector moves in a cube of ± ``workspace_m`` about a nominal pose, rotating uniformly up
    to ``tilt_deg`` = (x, y, z) degrees about its nominal axes (the last barely); the tracker
    looks at the marker from ``distance_m`` (default: drawn in 1.0–1.4 m), so Z = T_base_tracker.
    Noise (from ``noise_seed``, default seed + 1): the measured T_tracker_marker is the truth
    perturbed in the tracker frame (geometry.perturb) by σ_t (m) and σ_rot (rad) per axis; the
    robot's T_base_EE by robot_sigma_t_m and robot_sigma_rot_rad per axis (base frame).
    Outliers: round(outlier_fraction · N) tracker poses get a gross error (5–30°, 20–100 mm).
    Returns a :class:`SyntheticRig` with T_base_hand = T_base_EE, T_cam_target = T_marker_tracker
    (the inverse of what the tracker measured), measured 'target_cam' and the tracker noise_cov.
    """
    g = np.random.default_rng(seed)
    rng = np.random.default_rng(seed + 1 if noise_seed is None else noise_seed)
    X = geometry.make_transform(geometry.so3_exp(_unit(g.normal(size=3)) * g.uniform(0.3, 2.5)),
                                _unit(g.normal(size=3)) * g.uniform(0.08, 0.12))
    nominal = geometry.make_transform(geometry.so3_exp(g.normal(0, 0.3, 3)), [0.75, -0.05, 0.55])
    tilt = np.radians(np.asarray(tilt_deg, dtype=np.float64))
    R_ee = geometry.so3_exp(g.uniform(-1, 1, (n_poses, 3)) * tilt)
    H_true = nominal @ geometry.make_transform(R_ee, g.uniform(-workspace_m, workspace_m, (n_poses, 3)))
    marker = (nominal @ X)[:3, 3]
    dist = g.uniform(1.0, 1.4) if distance_m is None else float(distance_m)
    view = _unit(np.array([g.normal(), g.normal(), abs(g.normal()) + 0.5]))      # marker → tracker, upwards
    z_axis = -view                                                              # the tracker looks at the marker
    x_axis = _unit(np.cross(z_axis, g.normal(size=3)))
    Z = geometry.make_transform(np.stack([x_axis, np.cross(z_axis, x_axis), z_axis], -1), marker + dist * view)
    M_true = geometry.invert_transform(Z) @ H_true @ X                          # T_tracker_marker
    M = geometry.perturb(M_true, np.concatenate([rng.normal(0, sigma_t_m, (n_poses, 3)),
                                                 rng.normal(0, sigma_rot_rad, (n_poses, 3))], 1))
    H = geometry.perturb(H_true, np.concatenate([rng.normal(0, robot_sigma_t_m, (n_poses, 3)),
                                                 rng.normal(0, robot_sigma_rot_rad, (n_poses, 3))], 1))
    outliers = np.zeros(n_poses, bool)
    k = int(round(outlier_fraction * n_poses))
    if k:
        outliers[rng.choice(n_poses, k, replace=False)] = True
        M[outliers] = _corrupt(M[outliers], rng, k)
    return SyntheticRig(T_base_hand=H, T_cam_target=geometry.invert_transform(M),
                        T_cam_target_true=geometry.invert_transform(M_true), X=X, Z=Z, outliers=outliers,
                        measured="target_cam", noise_cov=geometry.pose_covariance(sigma_t_m, sigma_rot_rad))
