import numpy as np
import pytest

from pipelines import geometry as g
from pipelines.calibration.pivot import (METHODS, PLAUSIBLE_RMS_DISTANCE_MM, chi3_quantile, pivot_calibration,
                                         read_pivot_poses, rotation_spread_deg)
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
def real_poses(sksurgery_tum):
    poses = read_pivot_poses(sksurgery_tum)          # stamps from 1 s: see conftest.shifted_tum_copy
    assert len(poses.T) == 57 and poses.n_skipped == 0
    return poses


def test_real_algebraic_matches_scikit_surgery(real_poses):
    res = pivot_calibration(real_poses.T, "algebraic")
    assert np.abs(res.tip_offset * 1e3 - [-14.4732, 394.6344, -7.4066]).max() < 1e-3
    assert np.abs(res.pivot_point * 1e3 - [-804.7418, -85.4745, -2112.1312]).max() < 1e-3
    assert abs(res.rms_coord_all * 1e3 - 1.7607) < 1e-4
    assert abs(res.rms_distance_all * 1e3 - 3.050) < 1e-3
    assert np.isclose(res.rms_distance_all, np.sqrt(3) * res.rms_coord_all)
    assert res.n_inliers == res.n_poses == 57 and res.rms_coord_inliers == res.rms_coord_all
    assert 20 < res.rotation_spread_deg < 40
    # the recording is noisy: the worst pose is about 12 mm off
    assert 11e-3 < res.max_distance_all < 13e-3
    assert res.warnings == []                     # noisy, but a pivoting motion


def test_real_sphere_matches_scikit_surgery(real_poses):
    res = pivot_calibration(real_poses.T, "sphere")
    # scikit-surgerycalibration fits the same geometric sphere (‖t_i − c‖ − r) to the translations
    assert np.abs(res.tip_offset * 1e3 - [-16.793, 382.777, -7.257]).max() < 1e-3
    assert abs(res.rms_coord_all * 1e3 - 2.3456) < 1e-4


def test_real_ransac_finds_a_better_inlier_set(real_poses):
    res = pivot_calibration(real_poses.T, "ransac", threshold_mm=4.0, seed=0)
    again = pivot_calibration(real_poses.T, "ransac", threshold_mm=4.0, seed=0)
    assert np.array_equal(res.inliers, again.inliers) and np.array_equal(res.tip_offset, again.tip_offset)
    # scikit-surgery (defaults, seed 0): 46 inliers, residual 1.0903 mm. We keep more poses ...
    assert res.n_inliers >= 46
    assert res.max_distance_inliers < 4e-3 <= res.distances[~res.inliers].min()
    assert res.rms_coord_inliers < pivot_calibration(real_poses.T, "algebraic").rms_coord_all
    # ... and the 46 best of them fit better than their 46
    best46 = np.argsort(res.distances)[:46]
    assert pivot_calibration(real_poses.T[best46], "algebraic").rms_coord_all * 1e3 < 1.0903


def test_read_pivot_poses_counts_skipped_lines(tmp_path, real_poses, sksurgery_tum):
    lines = sksurgery_tum.read_text().splitlines()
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
    assert res.rms_coord_all < 1e-9 and res.n_inliers == len(T)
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
    for method in ("ransac", "robust"):
        with pytest.raises(CalibrationError, match="threshold must be a positive distance"):
            pivot_calibration(T, method, threshold_mm=-1)
    with pytest.raises(CalibrationError, match="no model with at least 4 inliers"):
        pivot_calibration(add_noise(np.random.default_rng(1), T, 5e-3), "ransac", threshold_mm=0.01)


# --------------------------------------------------------------------------- record
@pytest.mark.parametrize("method", ["algebraic", "ransac", "robust"])
def test_record_round_trip_keeps_tip_and_covariance(tmp_path, method):
    rng = np.random.default_rng(4)
    T = add_noise(rng, pivot_poses(rng, 25), 0.3e-3)
    T[3, :3, 3] += 0.02
    res = pivot_calibration(T, method, threshold_mm=None if method == "robust" else 2.0)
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
    if method == "robust":             # σ̂ from 25 poses is rough: a clean pose or two beyond k·σ̂ may go too
        assert 3 in rec.extra["outlier_indices"] and len(rec.extra["outlier_indices"]) <= 3
    else:
        assert rec.extra["outlier_indices"] == ([] if method == "algebraic" else [3])
    # every residual figure is named for the poses it covers
    assert set(rec.residuals) == {f"{s}_{f}_m" for s in ("inliers", "all_poses")
                                  for f in ("rms_coord", "rms_distance", "mean_distance", "max_distance")}
    assert np.isclose(rec.residuals["inliers_rms_coord_m"], res.rms_coord_inliers)
    assert np.isclose(rec.residuals["inliers_rms_distance_m"], res.rms_distance_inliers)
    assert np.isclose(rec.residuals["all_poses_rms_coord_m"], res.rms_coord_all)
    assert np.isclose(rec.residuals["all_poses_max_distance_m"], np.abs(res.distances).max())
    if method != "algebraic":          # the 20 mm outlier is in the all-poses figures only
        assert rec.residuals["inliers_max_distance_m"] < 2e-3 < 19e-3 < rec.residuals["all_poses_max_distance_m"]
    # one 20 mm slip in 25 poses puts the RMS distance over all poses above 5 mm: the record says so
    assert rec.extra["warnings"] == res.warnings and len(res.warnings) == 1
    assert res.rms_distance_all > PLAUSIBLE_RMS_DISTANCE_MM * 1e-3 and "implausible" in res.warnings[0]
    text = res.summary()
    assert "1σ" in text and f"{res.n_inliers} of 25 poses" in text
    assert f"residual over the {res.n_inliers} inliers" in text and "residual over all 25 poses" in text


# --------------------------------------------------------------------------- robust (no threshold)
def test_chi3_quantile_matches_scipy():
    from scipy.stats import chi
    for q in (0.005, 0.25, 0.495, 0.5, 0.975, 0.99, 0.999):
        assert chi3_quantile(q) == pytest.approx(chi.ppf(q, 3), rel=1e-12)
    with pytest.raises(CalibrationError, match="quantile must lie in"):
        chi3_quantile(1.0)


def outlier_case(seed, n=300, sigma=0.1e-3, fraction=0.1, displacement=3e-3):
    """n pivoting poses, isotropic translation noise σ per axis; a fraction of them displaced by 3 mm in a
    random direction (a tip that slipped). Returns (T, clean mask)."""
    rng = np.random.default_rng(seed)
    T = add_noise(rng, pivot_poses(rng, n), sigma)
    bad = rng.choice(n, int(round(fraction * n)), replace=False)
    u = rng.normal(size=(len(bad), 3))
    T[bad, :3, 3] += displacement * u / np.linalg.norm(u, axis=1, keepdims=True)
    clean = np.ones(n, bool)
    clean[bad] = False
    return T, clean


def test_robust_default_matches_the_inlier_only_fit_with_10_percent_outliers():
    """Acceptance (issue 11): with default options the tip error is at most 1.5× that of least squares on
    the true inliers; RANSAC's default 4 mm threshold keeps the 3 mm outliers."""
    err, ref_err, ransac_err = [], [], []
    for seed in range(5):
        T, clean = outlier_case(seed)
        res = pivot_calibration(T)
        assert res.method == "robust" and not res.settings["threshold_given"]
        assert not (res.inliers & ~clean).any()                 # every outlier rejected ...
        assert res.inliers[clean].mean() > 0.95                  # ... and hardly a clean pose lost
        assert res.settings["sigma_scale_m"] == pytest.approx(0.1e-3, rel=0.15)
        ref = pivot_calibration(T[clean], "algebraic")
        err.append(np.linalg.norm(res.tip_offset - TIP))
        ref_err.append(np.linalg.norm(ref.tip_offset - TIP))
        ransac_err.append(np.linalg.norm(pivot_calibration(T, "ransac").tip_offset - TIP))
        assert err[-1] <= 1.5 * ref_err[-1]
    rms = lambda e: np.sqrt(np.mean(np.square(e)))              # noqa: E731
    assert rms(err) <= 1.1 * rms(ref_err)
    assert rms(ransac_err) > 3 * rms(ref_err)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_robust_keeps_clean_gaussian_poses(seed):
    rng = np.random.default_rng(100 + seed)
    sigma = 0.2e-3
    T = add_noise(rng, pivot_poses(rng, 1000), sigma)
    res = pivot_calibration(T)
    assert res.n_inliers >= 0.95 * res.n_poses                  # 2.5 % expected outside k·σ
    assert res.settings["sigma_scale_m"] == pytest.approx(sigma, rel=0.1)
    assert res.settings["threshold_m"] == pytest.approx(chi3_quantile(0.975) * res.settings["sigma_scale_m"])
    assert res.settings["converged"] and res.warnings == []
    assert np.linalg.norm(res.tip_offset - pivot_calibration(T, "algebraic").tip_offset) < 0.5 * np.sqrt(
        np.trace(res.tip_covariance))


def test_robust_covariance_matches_the_spread_of_estimates():
    # the truncation at k·σ̂ must not shrink the reported covariance
    _, tips, cov = _spread_of_estimates("robust", 0.3e-3, 0.0)
    assert abs(np.trace(np.cov(tips.T)) / np.trace(cov[:3, :3]) - 1) < 0.15


def test_robust_threshold_override_and_quantile():
    T, clean = outlier_case(7, n=80)
    res = pivot_calibration(T, threshold_mm=2.0)
    assert res.settings["threshold_given"] and res.settings["threshold_m"] == 2e-3
    assert np.array_equal(res.inliers, res.distances < 2e-3) and np.array_equal(res.inliers, clean)
    tight = pivot_calibration(T, inlier_quantile=0.9)
    assert tight.settings["k"] == pytest.approx(chi3_quantile(0.9)) and tight.n_inliers < res.n_inliers
    with pytest.raises(CalibrationError, match="only 0 of 80 poses within the given 0.001 mm"):
        pivot_calibration(T, threshold_mm=1e-3)
    with pytest.raises(CalibrationError, match="inlier quantile must lie in"):
        pivot_calibration(T, inlier_quantile=1.5)


def test_robust_on_real_sksurgery_poses(real_poses):
    res = pivot_calibration(real_poses.T)
    again = pivot_calibration(real_poses.T)
    assert np.array_equal(res.inliers, again.inliers) and np.array_equal(res.tip_offset, again.tip_offset)
    # scikit-surgery's RANSAC (4 mm, seed 0): 1.0903 mm over 46 inliers. Ours, without a threshold: 1.0302 mm
    # over 47 (issue 11: ≤ 1.09 mm), and its best 46 fit better than theirs.
    assert res.n_inliers == 47 and res.rms_coord_inliers <= 1.09e-3
    best46 = np.argsort(res.distances)[:46]
    assert pivot_calibration(real_poses.T[best46], "algebraic").rms_coord_all < 1.0903e-3
    # the all-poses figure is named and larger; the 12 mm pose is an outlier
    assert res.rms_coord_all > 1.6e-3 and res.max_distance_all > 12e-3 > 4e-3 > res.max_distance_inliers
    assert 2e-3 < res.settings["threshold_m"] < 5e-3 and res.warnings == []


def test_robust_on_real_atracsys_poses(shared_data):
    path = shared_data / "pivot_lcsr_20230824" / "pivot.tum"
    if not path.is_file():
        pytest.skip(f"real pivot recording {path} is absent")
    T = read_pivot_poses(path).T
    lsq = pivot_calibration(T, "algebraic")
    assert abs(lsq.rms_coord_all * 1e3 - 0.2203) < 1e-4               # the data README's least squares
    res = pivot_calibration(T)
    # clearly below least squares without being told a threshold, keeping over 90 % of the poses
    assert res.rms_coord_inliers < 0.19e-3 and res.n_inliers > 850
    assert res.rms_coord_all >= lsq.rms_coord_all                    # LSQ minimises the all-poses figure
    assert res.settings["threshold_m"] < 1e-3 and res.warnings == []


def test_poses_that_are_not_a_pivoting_motion_get_a_warning():
    rng = np.random.default_rng(3)
    T = np.stack([np.eye(4)] * 60)
    T[:, :3, :3] = g.so3_exp(rng.normal(0, 1.0, (60, 3)))
    T[:, :3, 3] = rng.uniform(-0.2, 0.2, (60, 3))
    with pytest.raises(CalibrationError, match="no model with at least 4 inliers within 4 mm"):
        pivot_calibration(T, "ransac")
    for method in ("robust", "algebraic", "sphere"):
        res = pivot_calibration(T, method)
        assert res.rms_distance_all * 1e3 > PLAUSIBLE_RMS_DISTANCE_MM
        assert any("implausible for a tool pivoting" in w for w in res.warnings)
        assert "warning: RMS distance over all 60 poses" in res.summary()
        assert res.to_record().extra["warnings"] == res.warnings


# --------------------------------------------------------------------------- command line
def test_cli_default_is_robust_and_names_both_residuals(real_poses, sksurgery_tum, tmp_path):
    from test_cli import run
    tum = sksurgery_tum
    p = run("calibrate", "pivot", tum, "-o", tmp_path / "tip.yaml")
    assert "pivot calibration (robust): 47 of 57 poses used (inliers)" in p.stdout
    ref = pivot_calibration(real_poses.T)
    assert f"residual over the 47 inliers: RMS per coordinate {ref.rms_coord_inliers * 1e3:.4f} mm" in p.stdout
    assert f"residual over all 57 poses: RMS per coordinate {ref.rms_coord_all * 1e3:.4f} mm" in p.stdout
    assert "σ̂" in p.stdout and "warning" not in p.stdout + p.stderr
    rec = read_transform_yaml(tmp_path / "tip.yaml")
    assert rec.method == "pivot_robust" and rec.n_samples == 47 and np.allclose(rec.matrix[:3, 3], ref.tip_offset)
    assert np.isclose(rec.residuals["inliers_rms_coord_m"], ref.rms_coord_inliers)
    assert np.isclose(rec.residuals["all_poses_rms_coord_m"], ref.rms_coord_all)
    assert rec.extra["settings"]["threshold_given"] is False and rec.extra["warnings"] == []
    # --threshold-mm overrides the estimate, --inlier-quantile sets k
    p = run("calibrate", "pivot", tum, "--threshold-mm", "4", "-o", tmp_path / "tip4.yaml")
    assert "inlier threshold 4.0000 mm (given)" in p.stdout
    p = run("calibrate", "pivot", tum, "--inlier-quantile", "0.9", "-o", tmp_path / "tip9.yaml")
    assert read_transform_yaml(tmp_path / "tip9.yaml").extra["settings"]["inlier_quantile"] == 0.9


def test_cli_warns_about_poses_that_are_not_a_pivoting_motion(tmp_path):
    from test_cli import run
    rng = np.random.default_rng(8)
    T = np.stack([np.eye(4)] * 50)
    T[:, :3, :3] = g.so3_exp(rng.normal(0, 1.0, (50, 3)))
    T[:, :3, 3] = rng.uniform(-0.3, 0.3, (50, 3))
    from pipelines.io import write_tum
    write_tum(tmp_path / "random.tum", 1.0 + np.arange(50) * 0.01, T)      # stamp 0 would mean "not visible"
    p = run("calibrate", "pivot", tmp_path / "random.tum", "-o", tmp_path / "tip.yaml")
    assert f"warning: {tmp_path / 'random.tum'}: RMS distance over all 50 poses" in p.stderr
    assert "implausible for a tool pivoting about a fixed point" in p.stderr
    assert "warning: RMS distance over all 50 poses" in p.stdout
    assert any("implausible" in w for w in read_transform_yaml(tmp_path / "tip.yaml").extra["warnings"])
