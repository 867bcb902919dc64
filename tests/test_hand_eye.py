"""Hand-eye calibration (AX = XB, AX = ZB): exact recovery, agreement with OpenCV on the same data,
covariance against Monte Carlo spread, outliers, degenerate motion, files."""

import numpy as np
import pytest
from hypothesis import given, strategies as st

from pipelines import geometry as g
from pipelines.calibration import hand_eye as he
from pipelines.errors import CalibrationError
from pipelines.io import read_transform_yaml, write_transform_yaml, write_tum

from conftest import random_transform

cv2 = pytest.importorskip("cv2")

AXXB = {"chou-kamel": he.hand_eye_chou_kamel, "daniilidis": he.hand_eye_daniilidis, "robust": he.hand_eye_robust}
AXZB = {"shah": he.robot_world_hand_eye_shah, "refined": he.robot_world_hand_eye}
ALL = {**AXXB, **AXZB}


def hand_built_rig(seed, n=8):
    """Ground truth without synthetic_rig: random X, Z and hand poses; T_cam_target = X⁻¹ H⁻¹ Z."""
    rng = np.random.default_rng(seed)
    X, Z = random_transform(rng, 0.2), random_transform(rng, 1.0)
    H = np.array([random_transform(rng, 0.5) for _ in range(n)])
    E = g.invert_transform(X) @ g.invert_transform(H) @ Z
    return H, E, X, Z


def cv_split(T):
    return [np.ascontiguousarray(M[:3, :3]) for M in T], [np.ascontiguousarray(M[:3, 3:4]) for M in T]


def error(T_est, T_true):
    dt, dr = g.pose_error(T_est, T_true)
    return max(float(dt), float(dr))


# --------------------------------------------------------------------------- noise-free recovery
@given(st.integers(0, 10_000), st.sampled_from(sorted(ALL)))
def test_every_method_recovers_x_and_z_exactly(seed, method):
    H, E, X, Z = hand_built_rig(seed)
    res = ALL[method](H, E)
    assert error(res.X, X) < 1e-6 and error(res.Z, Z) < 1e-6
    assert res.rotation_rms_deg < 1e-6 and res.translation_rms_mm < 1e-6
    assert res.inliers.all() and res.n_poses == len(H)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_synthetic_rig_is_consistent(seed):
    rig = he.synthetic_rig(10, seed=seed)
    chain = rig.T_base_hand @ rig.X @ rig.T_cam_target
    assert np.abs(chain - rig.Z).max() < 1e-12
    for fn in ALL.values():
        assert error(fn(rig.T_base_hand, rig.T_cam_target).X, rig.X) < 1e-6


# --------------------------------------------------------------------------- OpenCV on the same data
@pytest.mark.parametrize("seed", [3, 4])
@pytest.mark.parametrize("cv_method", ["CALIB_HAND_EYE_PARK", "CALIB_HAND_EYE_DANIILIDIS"])
def test_opencv_calibrate_hand_eye_agrees_noise_free(seed, cv_method):
    """gripper2base = T_base_hand, target2cam = T_cam_target, cam2gripper = X: the conventions."""
    H, E, X, _ = hand_built_rig(seed, 10)
    R, t = cv2.calibrateHandEye(*cv_split(H), *cv_split(E), method=getattr(cv2, cv_method))
    X_cv = g.make_transform(g.nearest_rotation(R), t.reshape(3))
    assert error(X_cv, X) < 1e-6
    for fn in AXXB.values():
        assert error(fn(H, E).X, X_cv) < 1e-6
    assert error(he.opencv_hand_eye(H, E, cv_method.split("_")[-1].lower()).X, X_cv) < 1e-12


@pytest.mark.parametrize("cv_method", ["SHAH", "LI"])
def test_opencv_robot_world_hand_eye_agrees_noise_free(cv_method):
    """world2cam = T_cam_target, base2gripper = T_base_hand⁻¹; base2world = Z⁻¹, gripper2cam = X⁻¹."""
    H, E, X, Z = hand_built_rig(5, 10)
    Rbw, tbw, Rgc, tgc = cv2.calibrateRobotWorldHandEye(
        *cv_split(E), *cv_split(g.invert_transform(H)), method=getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{cv_method}"))
    Z_cv = g.invert_transform(g.make_transform(g.nearest_rotation(Rbw), tbw.reshape(3)))
    X_cv = g.invert_transform(g.make_transform(g.nearest_rotation(Rgc), tgc.reshape(3)))
    assert error(X_cv, X) < 1e-6 and error(Z_cv, Z) < 1e-6
    for fn in AXZB.values():
        res = fn(H, E)
        assert error(res.X, X_cv) < 1e-6 and error(res.Z, Z_cv) < 1e-6
    wrapped = he.opencv_robot_world_hand_eye(H, E, cv_method.lower())
    assert error(wrapped.X, X_cv) < 1e-12 and error(wrapped.Z, Z_cv) < 1e-12


@pytest.mark.parametrize("seed", [0, 1])
def test_same_algebra_as_opencv_on_noisy_data(seed):
    """Where the algebra is the same, noisy data must give the same answer: our Daniilidis is
    OpenCV's DANIILIDIS (all pairs), our Chou–Kamel rotation is OpenCV's HORAUD rotation (the same
    quaternion least squares), our Shah rotations are OpenCV's SHAH rotations."""
    rig = he.synthetic_rig(12, np.radians(0.3), 1e-3, seed=seed)
    H, E = rig.T_base_hand, rig.T_cam_target
    assert error(he.hand_eye_daniilidis(H, E).X, he.opencv_hand_eye(H, E, "daniilidis").X) < 1e-9
    rot = lambda a, b: float(g.rotation_angle(a[:3, :3].T @ b[:3, :3]))                # noqa: E731
    assert rot(he.hand_eye_chou_kamel(H, E).X, he.opencv_hand_eye(H, E, "horaud").X) < 1e-9
    ours, theirs = he.robot_world_hand_eye_shah(H, E), he.opencv_robot_world_hand_eye(H, E, "shah")
    assert rot(ours.X, theirs.X) < 1e-9 and rot(ours.Z, theirs.Z) < 1e-9
    assert error(ours.X, rig.X) > 1e-5                     # the data really are noisy


# --------------------------------------------------------------------------- covariance
def test_robust_covariance_matches_monte_carlo_spread():
    """200 noise draws on one rig: the empirical covariance of X (perturb convention) matches the
    mean reported covariance within 15 % in the trace of each block, and the mean NEES is 6 ± 15 %."""
    sr, st_ = np.radians(0.2), 0.5e-3
    deltas, covs = [], []
    for k in range(200):
        rig = he.synthetic_rig(20, sr, st_, seed=7, noise_seed=100 + k)
        res = he.hand_eye_robust(rig.T_base_hand, rig.T_cam_target)
        deltas.append(g.pose_delta(res.X, rig.X))
        covs.append(res.covariance)
    d, C = np.array(deltas), np.array(covs)
    emp, rep = d.T @ d / len(d), C.mean(axis=0)
    assert np.trace(emp[:3, :3]) / np.trace(rep[:3, :3]) == pytest.approx(1.0, abs=0.15)
    assert np.trace(emp[3:, 3:]) / np.trace(rep[3:, 3:]) == pytest.approx(1.0, abs=0.15)
    nees = np.mean([x @ np.linalg.solve(c, x) for x, c in zip(d, C)])
    assert nees / 6 == pytest.approx(1.0, abs=0.15)
    assert np.abs(d.mean(axis=0)).max() < 3 * np.sqrt(np.diag(emp)).max() / np.sqrt(len(d))   # no bias


def test_noise_levels_and_ratio_are_estimated():
    rig = he.synthetic_rig(60, np.radians(0.3), 0.8e-3, seed=11)
    res = he.robot_world_hand_eye(rig.T_base_hand, rig.T_cam_target)
    assert res.sigma_rot_rad == pytest.approx(np.radians(0.3), rel=0.15)
    assert res.sigma_t_m == pytest.approx(0.8e-3, rel=0.15)
    assert res.noise_ratio == pytest.approx(0.8e-3 / np.radians(0.3), rel=0.2)
    fixed = he.robot_world_hand_eye(rig.T_base_hand, rig.T_cam_target, noise_ratio=0.01)
    assert fixed.noise_ratio == 0.01


# --------------------------------------------------------------------------- outliers
def test_robust_pipeline_survives_20_percent_outlier_poses():
    sr, st_ = np.radians(0.2), 0.5e-3
    clean, dirty, ck_clean, ck_dirty = [], [], [], []
    for k in range(8):
        a = he.synthetic_rig(20, sr, st_, 0.0, seed=200 + k, noise_seed=300 + k)
        b = he.synthetic_rig(20, sr, st_, 0.2, seed=200 + k, noise_seed=300 + k)
        assert np.array_equal(a.T_cam_target[~b.outliers], b.T_cam_target[~b.outliers])
        ra, rb = he.hand_eye_robust(a.T_base_hand, a.T_cam_target), he.hand_eye_robust(b.T_base_hand, b.T_cam_target)
        assert np.array_equal(rb.inliers, ~b.outliers)
        clean.append(g.pose_error(ra.X, a.X))
        dirty.append(g.pose_error(rb.X, b.X))
        ck_clean.append(g.pose_error(he.hand_eye_chou_kamel(a.T_base_hand, a.T_cam_target).X, a.X))
        ck_dirty.append(g.pose_error(he.hand_eye_chou_kamel(b.T_base_hand, b.T_cam_target).X, b.X))
    rms = lambda e: np.sqrt(np.mean(np.square(e), axis=0))                              # noqa: E731
    assert np.all(rms(dirty) <= 2 * rms(clean))
    assert np.all(rms(ck_dirty) > 10 * rms(ck_clean))          # Chou–Kamel breaks


def test_screw_filter_drops_motions_of_corrupted_poses():
    rig = he.synthetic_rig(15, np.radians(0.1), 0.2e-3, 0.2, seed=3)
    res = he.hand_eye_robust(rig.T_base_hand, rig.T_cam_target)
    m = he.relative_motions(rig.T_base_hand, rig.T_cam_target)
    touches_outlier = rig.outliers[m.i] | rig.outliers[m.j]
    assert not np.any(res.motion_inliers & touches_outlier)
    assert res.motion_inliers[~touches_outlier].mean() > 0.8


# --------------------------------------------------------------------------- degenerate motion
def single_axis_rig():
    rng = np.random.default_rng(4)
    X, Z = random_transform(rng, 0.2), random_transform(rng, 1.0)
    H = g.make_transform(g.so3_exp(np.outer(rng.uniform(-1, 1, 8), [0, 0, 1])), rng.uniform(-0.3, 0.3, (8, 3)))
    return H, g.invert_transform(X) @ g.invert_transform(H) @ Z


def translation_rig():
    rng = np.random.default_rng(5)
    X, Z = random_transform(rng, 0.2), random_transform(rng, 1.0)
    H = g.make_transform(g.so3_exp(rng.normal(0, np.radians(0.3), (8, 3))), rng.uniform(-0.3, 0.3, (8, 3)))
    return H, g.invert_transform(X) @ g.invert_transform(H) @ Z


@pytest.mark.parametrize("method", sorted(ALL) + ["opencv-park"])
def test_degenerate_motion_raises_with_its_reason(method):
    fn = ALL.get(method, lambda H, E: he.opencv_hand_eye(H, E, "park"))
    H, E, _, _ = hand_built_rig(0, 2)
    with pytest.raises(CalibrationError, match=r"at least 3 poses, got 2"):
        fn(H, E)
    with pytest.raises(CalibrationError, match=r"single axis: the largest angle between rotation axes is [\d.]+° < 5°"):
        fn(*single_axis_rig())
    with pytest.raises(CalibrationError, match=r"near-pure translations:.* largest relative rotation is [\d.]+° < 2°"):
        fn(*translation_rig())


def test_invalid_inputs_raise():
    H, E, _, _ = hand_built_rig(0, 6)
    with pytest.raises(CalibrationError, match="6 hand poses but 5 eye poses"):
        he.hand_eye_robust(H, E[:5])
    with pytest.raises(CalibrationError, match="method must be one of"):
        he.solve_hand_eye(H, E, "nope")
    with pytest.raises(CalibrationError, match="model must be"):
        he.solve_hand_eye(H, E, "robust", "axyb")
    bad = H.copy()
    bad[0, :3, :3] *= 2
    with pytest.raises(Exception, match="not orthonormal"):
        he.hand_eye_daniilidis(bad, E)


# --------------------------------------------------------------------------- records and files
def test_record_round_trip(tmp_path):
    rig = he.synthetic_rig(12, np.radians(0.1), 0.2e-3, seed=8)
    res = he.hand_eye_robust(rig.T_base_hand, rig.T_cam_target)
    for rec, path in ((res.to_record(), tmp_path / "X.yaml"), (res.z_record(), tmp_path / "Z.yaml")):
        write_transform_yaml(path, rec)
        back = read_transform_yaml(path)
        assert np.abs(back.matrix - rec.matrix).max() < 1e-12
        assert np.abs(back.covariance - rec.covariance).max() < 1e-20
        assert (back.parent, back.child, back.method, back.n_samples) == (rec.parent, rec.child, rec.method, 12)
        assert back.residuals["rotation_rms_deg"] == pytest.approx(res.rotation_rms_deg)
    assert read_transform_yaml(tmp_path / "X.yaml").parent == "hand"
    assert read_transform_yaml(tmp_path / "Z.yaml").child == "target"
    plain = he.hand_eye_chou_kamel(rig.T_base_hand, rig.T_cam_target).to_record(parent="flange", child="camera")
    write_transform_yaml(tmp_path / "ck.yaml", plain)
    assert read_transform_yaml(tmp_path / "ck.yaml").covariance is None


def test_pair_poses_by_time():
    rng = np.random.default_rng(0)
    T = np.array([random_transform(rng) for _ in range(12)])
    ta = np.arange(12) * 0.01 + 100.0
    ta[3] = 0.0                                       # hand not visible
    tb = np.concatenate([ta[[0, 1, 2, 4, 5, 6, 7]] + 0.001, [ta[8] + 0.0045, ta[9] - 0.0015, ta[9] + 0.0012]])
    Tb = T[[0, 1, 2, 4, 5, 6, 7, 8, 9, 9]]
    p = he.pair_poses_by_time(ta, T, tb, Tb, 0.002)
    assert p.index_a.tolist() == [0, 1, 2, 4, 5, 6, 7, 9]
    assert p.index_b.tolist() == [0, 1, 2, 3, 4, 5, 6, 9]     # the closer of the two candidates for pose 9
    assert (p.unmatched_a, p.unmatched_b, p.invisible_a, p.invisible_b) == (3, 2, 1, 0)
    assert np.all(np.abs(p.dt) <= 0.002) and np.array_equal(p.T_a, p.T_b)
    with pytest.raises(CalibrationError, match=r"smallest time gap is 9\.891 s"):
        he.pair_poses_by_time(ta, T, tb + 10.0, Tb, 0.002)
    two = he.pair_poses_by_time([1.0, 1.0015], T[:2], [1.001], T[:1], 0.002)     # both want the same b
    assert two.index_a.tolist() == [1] and two.unmatched_a == 1


@given(st.integers(0, 10_000), st.floats(1e-4, 0.05))
def test_pairing_is_one_to_one_within_tolerance(seed, tol):
    rng = np.random.default_rng(seed)
    ta, tb = np.sort(rng.uniform(1, 2, 30)), np.sort(rng.uniform(1, 2, 40))
    I = np.broadcast_to(np.eye(4), (30, 4, 4))
    p = he.pair_poses_by_time(ta, I, tb, np.broadcast_to(np.eye(4), (40, 4, 4)), tol) \
        if np.abs(ta[:, None] - tb[None]).min() <= tol else None
    if p is None:
        return
    assert len(set(p.index_b.tolist())) == len(p) == len(set(p.index_a.tolist()))
    assert np.all(np.abs(p.dt) <= tol)
    assert p.unmatched_a + len(p) == 30 and p.unmatched_b + len(p) == 40


@pytest.mark.parametrize("model", ["axxb", "axzb"])
def test_calibrate_hand_eye_files(tmp_path, model):
    rig = he.synthetic_rig(15, np.radians(0.05), 0.1e-3, seed=9)
    t = 10.0 + np.arange(15) * 0.5
    write_tum(tmp_path / "hand.tum", t, rig.T_base_hand)
    write_tum(tmp_path / "eye.tum", t + 0.002, g.invert_transform(rig.T_cam_target))     # as T_target_cam
    run = he.calibrate_hand_eye_files(tmp_path / "hand.tum", tmp_path / "eye.tum", tmp_path / "X.yaml", model=model,
                                      tolerance_s=0.005, invert_eye=True)
    assert len(run.pairing) == 15
    X = read_transform_yaml(tmp_path / "X.yaml")
    assert error(X.matrix, rig.X) < 2e-3 and X.covariance is not None
    text = run.summary()
    assert "paired 15 poses" in text and "wrote" in text
    if model == "axzb":
        assert error(read_transform_yaml(tmp_path / "X_Z.yaml").matrix, rig.Z) < 2e-3
        assert X.method == "hand_eye_refined"
    else:
        assert X.method == "hand_eye_robust"
