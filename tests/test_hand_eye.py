"""Hand-eye calibration (AX = XB, AX = ZB): exact recovery, agreement with OpenCV on the same data,
the maximum-likelihood fit against theory (covariance, noise estimates, the lever arm), outliers,
input the wrong way round, degenerate motion, real data, files."""

import numpy as np
import pytest
from hypothesis import given, strategies as st

from pipelines import geometry as g
from pipelines.calibration import hand_eye as he
from pipelines.calibration import hand_eye_files as hf
from pipelines.calibration.hand_eye_opencv import opencv_hand_eye, opencv_robot_world_hand_eye
from pipelines.calibration.hand_eye_synthetic import synthetic_rig, tracker_rig
from pipelines.errors import CalibrationError, SyncError
from pipelines.io import read_transform_yaml, read_tum, write_transform_yaml, write_tum
from pipelines.sync.streams import pair_poses_by_time

from conftest import random_transform

cv2 = pytest.importorskip("cv2")

AXXB = {"tsai": he.hand_eye_tsai, "park": he.hand_eye_park, "chou-kamel": he.hand_eye_chou_kamel,
        "daniilidis": he.hand_eye_daniilidis}
AXZB = {"shah": he.robot_world_hand_eye_shah, "ml": he.hand_eye_ml}
ALL = {**AXXB, **AXZB}


def hand_built_rig(seed, n=8):
    """Ground truth without the synthetic module: random X, Z and hand poses; T_cam_target = X⁻¹ H⁻¹ Z."""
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


def x_errors(results, rigs):
    """(translation mm, rotation °) errors of X, one row per rig."""
    return np.array([(1e3 * a, np.degrees(b)) for a, b in (g.pose_error(r.X, rig.X) for r, rig in zip(results, rigs))])


def rms(e):
    return np.sqrt(np.mean(np.square(e), axis=0))


# --------------------------------------------------------------------------- noise-free recovery
@given(st.integers(0, 10_000), st.sampled_from(sorted(ALL)))
def test_every_method_recovers_x_and_z_exactly(seed, method):
    H, E, X, Z = hand_built_rig(seed)
    res = ALL[method](H, E)
    assert error(res.X, X) < 1e-6 and error(res.Z, Z) < 1e-6
    assert res.rotation_rms_deg < 1e-6 and res.translation_rms_mm < 1e-6
    assert res.residuals.shape == (len(H), 6) and res.n_poses == len(H)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_synthetic_rigs_are_consistent(seed):
    for rig in (synthetic_rig(10, seed=seed),
                tracker_rig(30, 0, 0, 0, 0, seed=seed)):
        chain = rig.T_base_hand @ rig.X @ rig.T_cam_target
        assert np.abs(chain - rig.Z).max() < 1e-12
        for fn in ALL.values():
            assert error(fn(rig.T_base_hand, rig.T_cam_target).X, rig.X) < 1e-6
    d = np.linalg.norm(g.invert_transform(rig.T_cam_target)[:, :3, 3], axis=1)
    assert 0.9 < d.min() and d.max() < 1.5                 # the marker 1.0–1.4 m from the tracker


# --------------------------------------------------------------------------- OpenCV on the same data
@pytest.mark.parametrize("seed", [3, 4])
@pytest.mark.parametrize("cv_method", ["CALIB_HAND_EYE_PARK", "CALIB_HAND_EYE_DANIILIDIS", "CALIB_HAND_EYE_TSAI"])
def test_opencv_calibrate_hand_eye_agrees_noise_free(seed, cv_method):
    """gripper2base = T_base_hand, target2cam = T_cam_target, cam2gripper = X: the conventions."""
    H, E, X, _ = hand_built_rig(seed, 10)
    R, t = cv2.calibrateHandEye(*cv_split(H), *cv_split(E), method=getattr(cv2, cv_method))
    X_cv = g.make_transform(g.nearest_rotation(R), t.reshape(3))
    assert error(X_cv, X) < 1e-6
    for fn in AXXB.values():
        assert error(fn(H, E).X, X_cv) < 1e-6
    assert error(opencv_hand_eye(H, E, cv_method.split("_")[-1].lower()).X, X_cv) < 1e-12


@pytest.mark.parametrize("cv_method", ["SHAH", "LI"])
def test_opencv_robot_world_hand_eye_agrees_noise_free(cv_method):
    """world2cam = T_cam_target, base2gripper = T_base_hand⁻¹; base2world = Z⁻¹, gripper2cam = X⁻¹."""
    H, E, X, Z = hand_built_rig(5, 10)
    Rbw, tbw, Rgc, tgc = cv2.calibrateRobotWorldHandEye(
        *cv_split(E), *cv_split(g.invert_transform(H)), method=getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{cv_method}"))
    Z_cv = g.invert_transform(g.make_transform(g.nearest_rotation(Rbw), tbw.reshape(3)))
    X_cv = g.invert_transform(g.make_transform(g.nearest_rotation(Rgc), tgc.reshape(3)))
    assert error(X_cv, X) < 1e-6 and error(Z_cv, Z) < 1e-6
    wrapped = opencv_robot_world_hand_eye(H, E, cv_method.lower())
    assert error(wrapped.X, X_cv) < 1e-12 and error(wrapped.Z, Z_cv) < 1e-12


@pytest.mark.parametrize("seed", [0, 1])
def test_same_algebra_as_opencv_on_noisy_data(seed):
    """Where the algebra is the same, noisy data must give the same answer: Daniilidis = OpenCV's
    DANIILIDIS (all pairs of 12 poses); the rotations of Park and Chou–Kamel are those of PARK and
    HORAUD; Shah's rotations are SHAH's."""
    rig = synthetic_rig(12, np.radians(0.3), 1e-3, seed=seed)
    H, E = rig.T_base_hand, rig.T_cam_target
    assert error(he.hand_eye_daniilidis(H, E).X, opencv_hand_eye(H, E, "daniilidis").X) < 1e-9
    rot = lambda a, b: float(g.rotation_angle(a[:3, :3].T @ b[:3, :3]))                # noqa: E731
    for ours, cv in ((he.hand_eye_park, "park"), (he.hand_eye_chou_kamel, "horaud")):
        assert rot(ours(H, E).X, opencv_hand_eye(H, E, cv).X) < 1e-9, cv
    ours, theirs = he.robot_world_hand_eye_shah(H, E), opencv_robot_world_hand_eye(H, E, "shah")
    assert rot(ours.X, theirs.X) < 1e-9 and rot(ours.Z, theirs.Z) < 1e-9
    assert error(ours.X, rig.X) > 1e-5                     # the data really are noisy


# --------------------------------------------------------------------------- maximum likelihood against theory
def test_ml_covariance_matches_monte_carlo_spread():
    """100 noise draws on one tracker rig: the empirical covariance of X (perturb convention) matches
    the mean reported one within 20 % in the trace of each block; mean NEES 6 ± 20 %; no bias."""
    deltas, covs = [], []
    for k in range(100):
        rig = tracker_rig(30, 0.2e-3, np.radians(0.1), 0, 0, seed=7, noise_seed=100 + k)
        res = he.hand_eye_ml(rig.T_base_hand, rig.T_cam_target, measured="target_cam")
        deltas.append(g.pose_delta(res.X, rig.X))
        covs.append(res.covariance)
    d, C = np.array(deltas), np.array(covs)
    emp, rep = d.T @ d / len(d), C.mean(axis=0)
    assert np.trace(emp[:3, :3]) / np.trace(rep[:3, :3]) == pytest.approx(1.0, abs=0.2)
    assert np.trace(emp[3:, 3:]) / np.trace(rep[3:, 3:]) == pytest.approx(1.0, abs=0.2)
    nees = np.mean([x @ np.linalg.solve(c, x) for x, c in zip(d, C)])
    assert nees / 6 == pytest.approx(1.0, abs=0.2)
    assert np.abs(d.mean(axis=0)).max() < 3 * np.sqrt(np.diag(emp)).max() / np.sqrt(len(d))


def test_ml_estimates_the_noise_and_chooses_the_measured_frame():
    rig = tracker_rig(300, 0.1e-3, np.radians(0.05), 0, 0, seed=11)
    res = he.hand_eye_ml(rig.T_base_hand, rig.T_cam_target)
    assert res.measured == "target_cam"
    assert res.sigma_t_m == pytest.approx(0.1e-3, rel=0.15)
    assert res.sigma_rot_rad == pytest.approx(np.radians(0.05), rel=0.15)
    cam = synthetic_rig(60, np.radians(0.3), 0.8e-3, seed=11)
    res = he.hand_eye_ml(cam.T_base_hand, cam.T_cam_target)
    assert res.measured == "cam_target"
    assert res.sigma_t_m == pytest.approx(0.8e-3, rel=0.2) and res.sigma_rot_rad == pytest.approx(np.radians(0.3),
                                                                                                 rel=0.2)
    told = he.hand_eye_ml(cam.T_base_hand, cam.T_cam_target, noise=(0.8e-3, np.radians(0.3)))
    assert told.settings["noise"] == "given" and told.sigma_t_m is None
    assert error(told.X, res.X) < 5e-4


def test_residual_in_the_measured_frame_beats_the_lever_arm_frame():
    """A marker 1.0–1.4 m from the tracker: fitting T_marker_tracker (the wrong frame) treats the
    tracker's rotation noise times the lever arm as translation noise and loses accuracy; the
    right frame is within 10 % of the fit told the true noise model, and better than OpenCV's best."""
    rigs = [tracker_rig(100, 0.1e-3, np.radians(0.1), seed=20 + k, noise_seed=40 + k) for k in range(8)]
    right = x_errors([he.hand_eye_ml(r.T_base_hand, r.T_cam_target) for r in rigs], rigs)
    wrong = x_errors([he.hand_eye_ml(r.T_base_hand, r.T_cam_target, measured="cam_target") for r in rigs], rigs)
    told = x_errors([he.hand_eye_ml(r.T_base_hand, r.T_cam_target, measured="target_cam", noise=r.noise_cov)
                     for r in rigs], rigs)
    park = x_errors([opencv_hand_eye(r.T_base_hand, r.T_cam_target, "park") for r in rigs], rigs)
    assert rms(right)[0] < 0.8 * rms(wrong)[0]
    assert np.all(rms(right) <= 1.1 * rms(told))
    assert np.all(rms(right) <= rms(park))


# --------------------------------------------------------------------------- outliers
@pytest.mark.parametrize("loss, factor", [("cauchy", 1.5), ("huber", 4.0)])
def test_ml_survives_20_percent_outlier_poses(loss, factor):
    """Gross errors (5–30°, 20–100 mm) in 20 % of the poses: the robust loss down-weights them (and
    no clean pose), and X stays close to the outlier-free fit; Chou–Kamel breaks."""
    clean, dirty, ck_clean, ck_dirty = [], [], [], []
    for k in range(6):
        a = tracker_rig(100, seed=k, noise_seed=50 + k)
        b = tracker_rig(100, outlier_fraction=0.2, seed=k, noise_seed=50 + k)
        ra = he.hand_eye_ml(a.T_base_hand, a.T_cam_target, loss=loss)
        rb = he.hand_eye_ml(b.T_base_hand, b.T_cam_target, loss=loss)
        assert set(rb.downweighted.tolist()) == set(np.flatnonzero(b.outliers).tolist())
        assert len(ra.downweighted) <= 3
        clean.append(g.pose_error(ra.X, a.X))
        dirty.append(g.pose_error(rb.X, b.X))
        ck_clean.append(g.pose_error(he.hand_eye_chou_kamel(a.T_base_hand, a.T_cam_target).X, a.X))
        ck_dirty.append(g.pose_error(he.hand_eye_chou_kamel(b.T_base_hand, b.T_cam_target).X, b.X))
    assert np.all(rms(dirty) <= factor * rms(clean))
    assert np.all(rms(ck_dirty) > 10 * rms(ck_clean))


def test_residuals_are_reported_over_all_poses():
    rig = tracker_rig(100, outlier_fraction=0.1, seed=3)
    res = he.hand_eye_ml(rig.T_base_hand, rig.T_cam_target, loss="cauchy")
    f = res.figures()
    t = 1e3 * np.linalg.norm(he.pose_residuals(rig.T_base_hand, rig.T_cam_target, res.X, res.Z, "target_cam")[:, :3],
                             axis=1)
    assert f["n_poses"] == 100 and f["translation_rms_mm"] == pytest.approx(np.sqrt(np.mean(t ** 2)))
    assert f["translation_max_mm"] == pytest.approx(t.max()) and f["translation_max_mm"] > 15   # outliers count
    assert "down-weighted (weight < 0.5): 10 poses" in res.summary()


# --------------------------------------------------------------------------- input the wrong way round
def test_wrong_way_round_input_is_named():
    rig = tracker_rig(60, seed=5)
    H, E = rig.T_base_hand, rig.T_cam_target
    assert he.check_input_orientation(H, E).message is None
    c = he.check_input_orientation(H, g.invert_transform(E))          # the tracker's T_tracker_marker as given
    assert c.better == "eye poses inverted" and c.message.index("--invert-eye") < c.message.find("--invert-hand")
    c = he.check_input_orientation(g.invert_transform(H), E)
    assert "--invert-hand" in c.message
    # files in each other's place fit exactly as well (X' = Z⁻¹): no fit can tell, and none is claimed
    assert he.check_input_orientation(E, H).message is None
    cam = synthetic_rig(15, np.radians(0.05), 0.1e-3, seed=2)
    assert he.check_input_orientation(cam.T_base_hand, cam.T_cam_target).message is None
    assert "--invert-eye" in he.check_input_orientation(cam.T_base_hand, g.invert_transform(cam.T_cam_target)).message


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
    fn = ALL.get(method, lambda H, E: opencv_hand_eye(H, E, "park"))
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
        he.hand_eye_ml(H, E[:5])
    with pytest.raises(CalibrationError, match="method must be one of"):
        hf.solve_hand_eye(H, E, "nope")
    with pytest.raises(CalibrationError, match="model must be"):
        hf.solve_hand_eye(H, E, "ml", "axyb")
    with pytest.raises(CalibrationError, match="loss must be one of"):
        he.hand_eye_ml(H, E, loss="l1")
    with pytest.raises(CalibrationError, match="measured must be one of"):
        he.hand_eye_ml(H, E, measured="tracker")
    with pytest.raises(CalibrationError, match="not positive definite"):
        he.hand_eye_ml(H, E, noise=-np.eye(6))
    bad = H.copy()
    bad[0, :3, :3] *= 2
    with pytest.raises(Exception, match="not orthonormal"):
        he.hand_eye_daniilidis(bad, E)


# --------------------------------------------------------------------------- real data
def marker_residual_mm(A, M, X):
    """The marker residual of ../shared/data/README.md, written out independently: Z̄ = mean of
    A_i X M_i⁻¹ (chordal mean rotation, mean translation); RMS of ‖(Z̄⁻¹ A_i X).t − M_i.t‖."""
    from scipy.spatial.transform import Rotation
    Zi = A @ X @ np.linalg.inv(M)
    Zbar = np.eye(4)
    Zbar[:3, :3] = Rotation.from_matrix(Zi[:, :3, :3]).mean().as_matrix()
    Zbar[:3, 3] = Zi[:, :3, 3].mean(axis=0)
    pred = np.linalg.inv(Zbar) @ A @ X
    return 1e3 * np.sqrt(np.mean(np.sum((pred[:, :3, 3] - M[:, :3, 3]) ** 2, axis=1)))


def test_real_robot_tracker_set_beats_opencv(shared_data):
    d = shared_data / "handeye_lcsr_20230828"
    A, M = read_tum(d / "hand.tum").T, read_tum(d / "tracker_marker.tum").T
    res = he.hand_eye_ml(A, g.invert_transform(M))
    ours = marker_residual_mm(A, M, res.X)
    best_cv = min(marker_residual_mm(A, M, opencv_hand_eye(A, g.invert_transform(M), m).X)
                  for m in ("tsai", "park", "horaud"))
    assert res.measured == "target_cam" and res.n_poses == 501
    assert ours <= 1.92 and ours < best_cv
    assert res.figures()["translation_rms_mm"] == pytest.approx(ours, abs=0.01)     # own Z ≈ the mean Z
    # given the wrong way round, the check says so
    assert "--invert-eye" in he.check_input_orientation(A, M).message


# --------------------------------------------------------------------------- records and files
def test_record_round_trip(tmp_path):
    rig = synthetic_rig(12, np.radians(0.1), 0.2e-3, seed=8)
    res = he.hand_eye_ml(rig.T_base_hand, rig.T_cam_target)
    for rec, path in ((hf.hand_eye_record(res, "X"), tmp_path / "X.yaml"),
                      (hf.hand_eye_record(res, "Z", "base", "target"), tmp_path / "Z.yaml")):
        write_transform_yaml(path, rec)
        back = read_transform_yaml(path)
        assert np.abs(back.matrix - rec.matrix).max() < 1e-12
        assert np.abs(back.covariance - rec.covariance).max() < 1e-20
        assert (back.parent, back.child, back.method, back.n_samples) == (rec.parent, rec.child, rec.method, 12)
        assert back.residuals["rotation_rms_deg"] == pytest.approx(res.rotation_rms_deg)
        assert back.extra["residual_frame"] == res.measured and "over all 12 poses" in back.extra["residual_note"]
    assert read_transform_yaml(tmp_path / "X.yaml").parent == "hand"
    assert read_transform_yaml(tmp_path / "Z.yaml").child == "target"
    plain = hf.hand_eye_record(he.hand_eye_chou_kamel(rig.T_base_hand, rig.T_cam_target), "X", "flange", "camera")
    write_transform_yaml(tmp_path / "ck.yaml", plain)
    assert read_transform_yaml(tmp_path / "ck.yaml").covariance is None


def test_pair_poses_by_time():
    rng = np.random.default_rng(0)
    T = np.array([random_transform(rng) for _ in range(12)])
    ta = np.arange(12) * 0.01 + 100.0
    ta[3] = 0.0                                       # hand not visible
    tb = np.concatenate([ta[[0, 1, 2, 4, 5, 6, 7]] + 0.001, [ta[8] + 0.0045, ta[9] - 0.0015, ta[9] + 0.0012]])
    Tb = T[[0, 1, 2, 4, 5, 6, 7, 8, 9, 9]]
    p = pair_poses_by_time(ta, T, tb, Tb, 0.002)
    assert p.index_a.tolist() == [0, 1, 2, 4, 5, 6, 7, 9]
    assert p.index_b.tolist() == [0, 1, 2, 3, 4, 5, 6, 9]     # the closer of the two candidates for pose 9
    assert (p.unmatched_a, p.unmatched_b, p.invisible_a, p.invisible_b) == (3, 2, 1, 0)
    assert np.all(np.abs(p.dt) <= 0.002) and np.array_equal(p.T_a, p.T_b)
    with pytest.raises(SyncError, match=r"smallest time gap is 9\.891 s"):
        pair_poses_by_time(ta, T, tb + 10.0, Tb, 0.002)
    two = pair_poses_by_time([1.0, 1.0015], T[:2], [1.001], T[:1], 0.002)     # both want the same b
    assert two.index_a.tolist() == [1] and two.unmatched_a == 1


@given(st.integers(0, 10_000), st.floats(1e-4, 0.05))
def test_pairing_is_one_to_one_within_tolerance(seed, tol):
    rng = np.random.default_rng(seed)
    ta, tb = np.sort(rng.uniform(1, 2, 30)), np.sort(rng.uniform(1, 2, 40))
    I = np.broadcast_to(np.eye(4), (30, 4, 4))
    p = pair_poses_by_time(ta, I, tb, np.broadcast_to(np.eye(4), (40, 4, 4)), tol) \
        if np.abs(ta[:, None] - tb[None]).min() <= tol else None
    if p is None:
        return
    assert len(set(p.index_b.tolist())) == len(p) == len(set(p.index_a.tolist()))
    assert np.all(np.abs(p.dt) <= tol)
    assert p.unmatched_a + len(p) == 30 and p.unmatched_b + len(p) == 40


@pytest.mark.parametrize("model", ["axxb", "axzb"])
def test_calibrate_hand_eye_files(tmp_path, model):
    rig = tracker_rig(40, seed=9)
    t = 10.0 + np.arange(40) * 0.5
    write_tum(tmp_path / "hand.tum", t, rig.T_base_hand)
    write_tum(tmp_path / "eye.tum", t + 0.002, g.invert_transform(rig.T_cam_target))     # as T_tracker_marker
    run = hf.calibrate_hand_eye_files(tmp_path / "hand.tum", tmp_path / "eye.tum", tmp_path / "X.yaml", model=model,
                                      tolerance_s=0.005, invert_eye=True, compare=model == "axxb")
    assert len(run.pairing) == 40 and not run.notes
    X = read_transform_yaml(tmp_path / "X.yaml")
    assert error(X.matrix, rig.X) < 1e-3 and X.covariance is not None and X.method == "hand_eye_ml"
    assert X.extra["residual_frame"] == "target_cam"
    text = run.summary()
    assert "paired 40 poses" in text and "wrote" in text
    if model == "axzb":
        assert error(read_transform_yaml(tmp_path / "X_Z.yaml").matrix, rig.Z) < 2e-3
    else:
        methods = set(X.extra["comparison"])
        assert {"ml", "park", "opencv-tsai", "opencv-andreff", "opencv-shah", "opencv-li", "shah"} <= methods
        assert "| opencv-park |" in text
    # the same files without --invert-eye: a warning that names the flag, in the summary and the YAML
    run = hf.calibrate_hand_eye_files(tmp_path / "hand.tum", tmp_path / "eye.tum", tmp_path / "W.yaml")
    assert "--invert-eye" in run.summary()
    assert "--invert-eye" in read_transform_yaml(tmp_path / "W.yaml").extra["warnings"][0]
