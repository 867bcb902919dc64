import numpy as np
import pytest

from pipelines import geometry as g
from pipelines.calibration.pivot import (METHODS, pivot_calibration, read_pivot_poses, rotation_spread_deg)
from pipelines.errors import CalibrationError
from pipelines.io import read_transform_yaml, write_transform_yaml

TIP = np.array([0.012, -0.021, 0.152])       # tool frame, m
PIVOT = np.array([0.10, -0.20, 1.50])        # tracker frame, m


def pivot_poses(rng, n, max_deg=30.0, tip=TIP, pivot=PIVOT):
    """n poses pivoting about `pivot` with the tip at `tip`: rotations within max_deg of a base."""
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.radians(rng.uniform(0.3, 1.0, n) * max_deg)
    R = g.so3_exp(axes * angles[:, None]) @ g.so3_exp([0.3, -0.2, 2.0])
    return g.make_transform(R, pivot - np.einsum("nij,j->ni", R, tip))


def add_noise(rng, T, sigma_t=0.0, sigma_r=0.0):
    out = T.copy()
    out[:, :3, 3] += rng.normal(0.0, sigma_t, (len(T), 3))
    out[:, :3, :3] = g.so3_exp(rng.normal(0.0, sigma_r, (len(T), 3))) @ T[:, :3, :3]
    return out


# --------------------------------------------------------------------------- real data
@pytest.fixture
def real_poses(shared_data):
    path = shared_data / "pivot_sksurgery" / "poses.tum"
    if not path.is_file():
        pytest.skip(f"real pivot recording {path} is absent")
    poses = read_pivot_poses(path)
    assert len(poses.T) == 57 and poses.n_skipped == 0
    return poses


def test_real_algebraic_matches_scikit_surgery(real_poses):
    res = pivot_calibration(real_poses.T, "algebraic")
    assert np.abs(res.tip_offset * 1e3 - [-14.4732, 394.6344, -7.4066]).max() < 1e-3
    assert np.abs(res.pivot_point * 1e3 - [-804.7418, -85.4745, -2112.1312]).max() < 1e-3
    assert abs(res.rms_coord * 1e3 - 1.7607) < 1e-4
    assert abs(res.rms_distance * 1e3 - 3.050) < 1e-3
    assert np.isclose(res.rms_distance, np.sqrt(3) * res.rms_coord)
    assert res.n_inliers == res.n_poses == 57
    assert 20 < res.rotation_spread_deg < 40
    # the recording is noisy: the worst pose is about 12 mm off
    assert 11e-3 < res.max_distance < 13e-3


def test_real_sphere_matches_scikit_surgery(real_poses):
    res = pivot_calibration(real_poses.T, "sphere")
    # scikit-surgerycalibration fits the same geometric sphere (‖t_i − c‖ − r) to the translations
    assert np.abs(res.tip_offset * 1e3 - [-16.793, 382.777, -7.257]).max() < 1e-3
    assert abs(res.rms_coord * 1e3 - 2.3456) < 1e-4


def test_real_ransac_finds_a_better_inlier_set(real_poses):
    res = pivot_calibration(real_poses.T, "ransac", threshold_mm=4.0, seed=0)
    again = pivot_calibration(real_poses.T, "ransac", threshold_mm=4.0, seed=0)
    assert np.array_equal(res.inliers, again.inliers) and np.array_equal(res.tip_offset, again.tip_offset)
    # scikit-surgery (defaults, seed 0): 46 inliers, residual 1.0903 mm. We keep more poses ...
    assert res.n_inliers >= 46
    assert res.max_distance < 4e-3 <= res.distances[~res.inliers].min()
    assert res.rms_coord < pivot_calibration(real_poses.T).rms_coord
    # ... and the 46 best of them fit better than their 46
    best46 = np.argsort(res.distances)[:46]
    assert pivot_calibration(real_poses.T[best46]).rms_coord * 1e3 < 1.0903


def test_read_pivot_poses_counts_skipped_lines(tmp_path, real_poses, shared_data):
    lines = (shared_data / "pivot_sksurgery" / "poses.tum").read_text().splitlines()
    lines.insert(5, "0.5 1 2 3 nan 0 0 1")
    lines.insert(9, "garbage")
    path = tmp_path / "with_bad_lines.tum"
    path.write_text("\n".join(lines) + "\n")
    poses = read_pivot_poses(path)
    assert poses.n_skipped == 2 and [ln for ln, _ in poses.skipped] == [6, 10]
    assert np.array_equal(poses.T, real_poses.T)


# --------------------------------------------------------------------------- synthetic
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_free_poses_recover_tip_and_pivot(method, seed):
    rng = np.random.default_rng(seed)
    tip = rng.uniform(-0.05, 0.05, 3) + [0, 0, 0.15]
    pivot = rng.uniform(-1, 1, 3)
    T = pivot_poses(rng, 8 + 4 * seed, tip=tip, pivot=pivot)
    res = pivot_calibration(T, method, threshold_mm=1.0, seed=seed)
    assert np.abs(res.tip_offset - tip).max() < 1e-6
    assert np.abs(res.pivot_point - pivot).max() < 1e-6
    assert res.rms_coord < 1e-9 and res.n_inliers == len(T)
    assert res.method == method


def _spread_of_estimates(method, sigma_t, sigma_r, n_trials=200, n_poses=40):
    rng = np.random.default_rng(11)
    T = pivot_poses(rng, n_poses)
    tips, covs = [], []
    for _ in range(n_trials):
        res = pivot_calibration(add_noise(rng, T, sigma_t, sigma_r), method)
        tips.append(res.tip_offset)
        covs.append(res.covariance)
    return T, np.array(tips), np.mean(covs, axis=0)


def test_algebraic_covariance_matches_the_spread_of_estimates():
    sigma = 0.3e-3
    T, tips, cov = _spread_of_estimates("algebraic", sigma, 0.0)
    empirical = np.cov(tips.T)
    assert abs(np.trace(empirical) / np.trace(cov[:3, :3]) - 1) < 0.15
    # and the reported covariance is the theoretical σ²(AᵀA)⁻¹ for translation noise
    A = np.concatenate([T[:, :3, :3], np.broadcast_to(-np.eye(3), (len(T), 3, 3))], axis=2).reshape(-1, 6)
    theory = sigma ** 2 * np.linalg.inv(A.T @ A)
    assert abs(np.trace(cov) / np.trace(theory) - 1) < 0.05
    assert np.abs(tips.mean(axis=0) - TIP).max() < 3 * np.sqrt(np.diag(cov[:3, :3]).max() / len(tips))


def test_sphere_covariance_matches_the_spread_of_estimates():
    # translation noise moves the sphere; rotation noise only the per-pose tips
    _, tips, cov = _spread_of_estimates("sphere", 0.3e-3, 2e-3)
    assert abs(np.trace(np.cov(tips.T)) / np.trace(cov[:3, :3]) - 1) < 0.15


def test_ransac_survives_outliers_that_break_algebraic():
    rng = np.random.default_rng(5)
    n, sigma = 40, 0.2e-3
    T = add_noise(rng, pivot_poses(rng, n), sigma)
    bad = rng.choice(n, size=n // 5, replace=False)
    direction = rng.normal(size=(len(bad), 3))
    T[bad, :3, 3] += direction / np.linalg.norm(direction, axis=1, keepdims=True) * rng.uniform(5e-3, 20e-3, (len(bad), 1))
    clean = np.ones(n, bool)
    clean[bad] = False

    plain = pivot_calibration(T, "algebraic")
    robust = pivot_calibration(T, "ransac", threshold_mm=2.0, seed=3)
    reference = pivot_calibration(T[clean], "algebraic")
    assert np.linalg.norm(plain.tip_offset - TIP) > 1.5e-3
    assert np.array_equal(robust.inliers, clean)
    assert np.allclose(robust.tip_offset, reference.tip_offset, atol=1e-12)
    assert np.allclose(robust.covariance, reference.covariance, atol=1e-15)
    assert np.linalg.norm(robust.tip_offset - TIP) < 4 * np.sqrt(np.trace(robust.tip_covariance))
    assert robust.settings["seed"] == 3 and robust.settings["threshold_m"] == 2e-3


# --------------------------------------------------------------------------- validation
def test_rotation_spread_is_the_largest_angle_from_the_mean():
    R = g.so3_exp(np.array([[0, 0, 0], [np.radians(20), 0, 0], [-np.radians(20), 0, 0]]))
    assert np.isclose(rotation_spread_deg(R), 20.0)
    assert np.isclose(rotation_spread_deg(R @ g.so3_exp([0.4, 1.0, -2.0])), 20.0)


def test_too_little_rotation_raises_with_the_spread():
    T = pivot_poses(np.random.default_rng(2), 30, max_deg=8.0)
    spread = rotation_spread_deg(T[:, :3, :3])
    assert 4 < spread < 15
    for method in METHODS:
        with pytest.raises(CalibrationError, match=f"rotation spread {spread:.1f}° < 15°"):
            pivot_calibration(T, method)
    res = pivot_calibration(T, min_spread_deg=4.0)
    assert np.isclose(res.rotation_spread_deg, spread) and np.abs(res.tip_offset - TIP).max() < 1e-6


def test_rotation_about_one_axis_is_rank_deficient():
    angles = np.radians(np.linspace(-40, 40, 12))
    R = g.so3_exp(angles[:, None] * [0.0, 0.6, 0.8])
    T = g.make_transform(R, PIVOT - np.einsum("nij,j->ni", R, TIP))
    with pytest.raises(CalibrationError, match="single axis"):
        pivot_calibration(T)


def test_too_few_poses():
    T = pivot_poses(np.random.default_rng(0), 4)
    with pytest.raises(CalibrationError, match="at least 4 poses, got 3"):
        pivot_calibration(T[:3])
    with pytest.raises(CalibrationError, match="at least 5 poses"):
        pivot_calibration(T, "sphere")
    assert np.abs(pivot_calibration(T).tip_offset - TIP).max() < 1e-9


def test_bad_input_is_named():
    T = pivot_poses(np.random.default_rng(0), 10)
    nan = T.copy()
    nan[7, 1, 3] = np.nan
    with pytest.raises(CalibrationError, match=r"NaN or infinity in pose\(s\) \[7\]"):
        pivot_calibration(nan)
    with pytest.raises(CalibrationError, match=r"shape \(N, 4, 4\), got \(10, 3, 4\)"):
        pivot_calibration(T[:, :3, :])
    sheared = T.copy()
    sheared[4, 0, 1] += 0.1
    with pytest.raises(CalibrationError, match=r"T_tracker_tool\[4\] rotation: not orthonormal"):
        pivot_calibration(sheared)
    with pytest.raises(CalibrationError, match="method must be one of"):
        pivot_calibration(T, "lsq")
    with pytest.raises(CalibrationError, match="threshold must be a positive distance"):
        pivot_calibration(T, "ransac", threshold_mm=-1)
    with pytest.raises(CalibrationError, match="no model with at least 4 inliers"):
        pivot_calibration(add_noise(np.random.default_rng(1), T, 5e-3), "ransac", threshold_mm=0.01)


# --------------------------------------------------------------------------- record
@pytest.mark.parametrize("method", ["algebraic", "ransac"])
def test_record_round_trip_keeps_tip_and_covariance(tmp_path, method):
    rng = np.random.default_rng(4)
    T = add_noise(rng, pivot_poses(rng, 25), 0.3e-3)
    T[3, :3, 3] += 0.02
    res = pivot_calibration(T, method, threshold_mm=2.0)
    write_transform_yaml(tmp_path / "tip.yaml", res.to_record("pointer", skipped_lines=3))
    rec = read_transform_yaml(tmp_path / "tip.yaml")
    assert (rec.parent, rec.child, rec.method) == ("pointer", "tip", f"pivot_{method}")
    assert np.allclose(rec.matrix[:3, :3], np.eye(3)) and np.allclose(rec.matrix[:3, 3], res.tip_offset, atol=1e-15)
    assert np.allclose(rec.covariance[:3, :3], res.tip_covariance, rtol=1e-12, atol=0)
    assert not rec.covariance[3:].any() and not rec.covariance[:, 3:].any()
    assert rec.extra["rotation_estimated"] is False
    assert np.allclose(rec.extra["pivot_point_tracker_m"], res.pivot_point)
    assert np.allclose(rec.extra["pivot_covariance_tracker_m2"], res.pivot_covariance)
    assert rec.extra["skipped_lines"] == 3 and rec.n_samples == res.n_inliers
    assert rec.extra["outlier_indices"] == ([3] if method == "ransac" else [])
    assert np.isclose(rec.residuals["rms_coord_m"], res.rms_coord)
    assert np.isclose(rec.residuals["rms_distance_m"], res.rms_distance)
    assert "1σ" in res.summary() and f"{res.n_inliers} of 25 poses" in res.summary()
