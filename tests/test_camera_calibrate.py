"""Mono and stereo calibration on synthetic views of a known camera / stereo rig."""

import json
import warnings
from dataclasses import replace

import numpy as np
import pytest

from pipelines import geometry
from pipelines.camera import synthetic as sy
from pipelines.camera.board import Board
from pipelines.camera.calibrate import (CalibrationOptions, calibrate_camera, calibrate_mono, calibrate_stereo,
                                        calibrate_stereo_pair, extrinsic_covariance)
from pipelines.camera.detect import CameraWarning, Detection, DetectionSet, detect_views
from pipelines.camera.report import read_stereo_yaml
from pipelines.camera.sources import views_from_arrays
from pipelines.errors import CameraError
from pipelines.io import read_camera_yaml, read_transform_yaml
from pipelines.registration.points import register_similarity

cv2 = pytest.importorskip("cv2")

FX, FY, CX, CY = 800.0, 805.0, 325.0, 236.0
K = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
DIST = np.array([-0.15, 0.05, 0.0005, -0.0005, 0.0])
SIZE = (640, 480)
BASELINE = 0.03
CHESS = Board("chessboard", 9, 6, 0.01)
CHARUCO = Board("charuco", 8, 6, 0.012, 0.009, "DICT_5X5_100")
POSES = dict(distance=(0.14, 0.24), centre_range=(0.1, 0.9), min_tilt_deg=10, max_tilt_deg=50)
RENDER = dict(blur_px=0.8, noise_sigma=2.0)
#: OpenCV's defaults (all of k1, k2, k3 estimated, flags 0); our default chooses the radial terms
OPENCV = CalibrationOptions(k_coefficients=3)


@pytest.fixture(scope="module")
def rig():
    return sy.stereo_rig(K, DIST, baseline=BASELINE, image_size=SIZE, convergence_deg=3.0)


@pytest.fixture(scope="module")
def scene(rig):
    """16 stereo views of a 9×6 chessboard (blur 0.8 px, noise σ 2), seeded."""
    rng = np.random.default_rng(0)
    poses = sy.random_board_poses(CHESS, rig, 16, rng, **POSES)
    left, right = sy.render_views(CHESS, rig, poses, rng=rng, **RENDER)
    return poses, left, right


@pytest.fixture(scope="module")
def stereo(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("stereo")
    return calibrate_stereo(scene[1], scene[2], CHESS, out_dir=out, progress=False), out


def _check_intrinsics(cal, K_cal):
    assert abs(K_cal[0, 0] / FX - 1) < 0.005 and abs(K_cal[1, 1] / FY - 1) < 0.005
    for key, true, got in (("cx", CX, K_cal[0, 2]), ("cy", CY, K_cal[1, 2])):
        assert abs(got - true) < 1.0
        assert abs(got - true) < 4 * cal.std_intrinsics[key]   # and within OpenCV's own σ
    assert cal.rms < 0.3


def test_stereo_calibration_recovers_the_rig(stereo, rig):
    res, _ = stereo
    st = res.stereo
    for cal, cam in ((res.left, st.left), (res.right, st.right)):
        assert cal.used.all() and len(cal.view_names) == 16
        _check_intrinsics(cal, cam.K)
    assert abs(st.baseline / BASELINE - 1) < 0.005
    dR = st.R @ rig.T_right_left[:3, :3].T
    assert np.degrees(geometry.rotation_angle(dR)) < 0.05
    assert st.rectified_dy_px.mean() < 0.1 and st.epipolar_px.mean() < 0.1
    assert st.rms < 0.3 and st.used.all() and not st.rejected and not st.flipped
    # rectified right projection: P2[0, 3] = −f' · baseline
    assert -st.P2[0, 3] / st.P2[0, 0] == pytest.approx(st.baseline, rel=1e-9)
    assert abs(st.Q[3, 2]) * st.baseline == pytest.approx(1.0, rel=1e-9)   # Q: disparity → depth


def test_stereo_files_read_back(stereo):
    res, out = stereo
    st = res.stereo
    left, right = read_camera_yaml(out / "left.yaml"), read_camera_yaml(out / "right.yaml")
    assert np.allclose(left.K, st.left.K, rtol=1e-15) and np.allclose(right.P, st.P2, rtol=1e-15)
    assert np.allclose(left.R, st.R1, rtol=1e-15) and right.name == "right"
    doc = read_stereo_yaml(out / "stereo.yaml")
    assert doc["baseline_m"] == pytest.approx(st.baseline, rel=1e-15) and doc["units"] == "m"
    assert np.allclose(doc["T_right_left"], st.T_right_left) and np.allclose(doc["F"], st.F)
    rec = read_transform_yaml(out / "T_left_right.yaml")
    assert (rec.parent, rec.child, rec.n_samples) == ("left", "right", 16)
    assert np.allclose(rec.matrix, st.T_left_right, atol=1e-12)
    assert np.allclose(rec.covariance, st.covariance) and np.all(np.linalg.eigvalsh(rec.covariance) > 0)
    assert rec.residuals["rectified_dy_mean_px"] == pytest.approx(st.rectified_dy_px.mean())
    report = json.loads((out / "report.json").read_text())
    assert report["stereo"]["baseline_m"] == pytest.approx(st.baseline)
    assert [v["rms_px"] for v in report["cameras"][0]["views"]] == pytest.approx(res.left.per_view_rms.tolist())
    assert "| before rectification" in (out / "report.md").read_text()
    assert (out / "per_view_errors.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(list((out / "overlays" / "left").glob("*.jpg"))) == 16
    assert "stereo: 16/16 pairs" in res.summary()


def test_plain_opencv_on_the_same_detections_is_no_better(stereo):
    res, _ = stereo
    det = res.detections_left
    obj = [d.object_points.astype(np.float32) for d in det.found]
    img = [d.corners.astype(np.float32) for d in det.found]
    rms_cv, K_cv, dist_cv, _, _ = cv2.calibrateCamera(obj, img, SIZE, None, None)
    ours = calibrate_mono(det, OPENCV)
    assert ours.rms == pytest.approx(rms_cv, rel=1e-6)          # OpenCV's options = plain OpenCV
    assert np.allclose(ours.camera.K, K_cv, rtol=1e-6) and np.allclose(ours.camera.dist, dist_cv.ravel(), rtol=1e-5)
    assert ours.model_selection is None and ours.k_coefficients == 3
    for options in (CalibrationOptions(model="rational", k_coefficients=6), CalibrationOptions(k_coefficients=3, reject_k=2.0)):
        assert calibrate_mono(det, options).rms <= rms_cv + 1e-9
    # the default chooses k1, k2 (the truth has k3 = 0): a fit as good as OpenCV's to 1 %, and
    # our σ agree with OpenCV's here, where the problem is well conditioned
    auto = res.left
    assert auto.k_coefficients == 2 and auto.camera.dist[4] == 0.0 and auto.rms < 1.01 * rms_cv
    assert auto.std_intrinsics["k3"] == 0.0 and auto.std_intrinsics_opencv["k3"] == 0.0
    for key in ("fx", "fy", "cx", "cy", "k1", "k2"):
        assert auto.std_intrinsics[key] == pytest.approx(auto.std_intrinsics_opencv[key], rel=1e-3)


def test_view_rejection_drops_views_taken_at_another_zoom(scene):
    """Two views taken at another zoom setting of the microscope (focal length 4 % longer,
    radial distortion doubled): they stand out, rejection drops them and the camera comes back."""
    poses, left, _ = scene
    rng = np.random.default_rng(5)
    zoomed = sy.SyntheticCamera(K * [[1.04], [1.04], [1]], DIST * [2, 2, 1, 1, 1], SIZE)
    extra = sy.render_views(CHESS, zoomed, poses[:2], rng=rng, **RENDER)[0]
    views = views_from_arrays(left[:12] + extra)
    det = detect_views(views, CHESS, progress=False)
    plain = calibrate_mono(det, OPENCV)
    rejected = calibrate_mono(det, CalibrationOptions(reject_k=3.0))       # radial terms chosen on all 14 views
    assert sorted(r["name"] for r in rejected.rejected) == ["view012", "view013"]
    assert rejected.rms < 0.05 < plain.rms
    assert abs(rejected.camera.K[0, 0] / FX - 1) < 0.0007 < 0.0015 < abs(plain.camera.K[0, 0] / FX - 1)
    assert rejected.used.sum() == 12 and rejected.rounds[0]["n_views"] == 14 and rejected.rounds[-1]["n_views"] == 12
    assert np.all(rejected.per_view_rms[~rejected.used] > 3 * np.median(rejected.per_view_rms[rejected.used]))


def test_fixed_principal_point_aspect_ratio_and_rational_model(stereo):
    res, _ = stereo
    det = res.detections_left
    base = res.left
    fixed = calibrate_mono(det, CalibrationOptions(fix_principal_point=True, fix_aspect=True, k_coefficients=2))
    assert fixed.camera.K[0, 2] == (SIZE[0] - 1) / 2 and fixed.camera.K[1, 2] == (SIZE[1] - 1) / 2
    assert fixed.camera.K[0, 0] == pytest.approx(fixed.camera.K[1, 1], rel=1e-12)
    assert fixed.rms > base.rms                       # the true camera has fx ≠ fy and cx, cy off-centre
    assert fixed.std_intrinsics["cx"] == fixed.std_intrinsics["cy"] == 0.0 and not fixed.warnings
    assert fixed.std_intrinsics["fx"] == pytest.approx(fixed.std_intrinsics["fy"], rel=1e-12)
    assert fixed.std_intrinsics["fy"] == pytest.approx(fixed.std_intrinsics_opencv["fy"], rel=1e-3)   # OpenCV: σ fx 0
    ratio = calibrate_mono(det, CalibrationOptions(fix_aspect=True, aspect_ratio=FX / FY, k_coefficients=2))
    assert ratio.camera.K[0, 0] / ratio.camera.K[1, 1] == pytest.approx(FX / FY, rel=1e-12)
    assert abs(ratio.camera.K[0, 0] / FX - 1) < 0.005
    assert ratio.std_intrinsics["fx"] / ratio.std_intrinsics["fy"] == pytest.approx(FX / FY, rel=1e-3)
    rational = calibrate_mono(det, CalibrationOptions(model="rational", k_coefficients=6))
    assert rational.camera.dist.shape == (8,) and rational.camera.distortion_model == "rational_polynomial"
    assert rational.rms <= base.rms
    assert set(rational.std_intrinsics) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"}


def _point_detections(board, obj_true, cams_poses, rng, sigma):
    """DetectionSet of projected true points (no rendering) with Gaussian pixel noise."""
    dets = []
    for i, (cam, T) in enumerate(cams_poses):
        rvec = cv2.Rodrigues(T[:3, :3])[0]
        px = cv2.projectPoints(obj_true, rvec, T[:3, 3], cam.K, cam.dist)[0].reshape(-1, 2)
        dets.append(Detection(f"v{i:02d}", SIZE, px + rng.normal(0, sigma, px.shape), np.arange(board.n_corners),
                              board.object_points()))
    return DetectionSet(board, dets, SIZE)


def test_target_optimisation_recovers_a_deformed_board(rig):
    """A board printed 0.4 % too wide and bowed by 0.3 mm: calibrateCameraRO fits the real
    shape (up to the similarity its three fixed points leave), plain calibration cannot."""
    rng = np.random.default_rng(11)
    nominal = CHESS.object_points()
    c = nominal[:, :2] - nominal[:, :2].mean(axis=0)
    true = nominal.copy()
    true[:, 0] *= 1.004
    true[:, 2] = 3e-4 * (1 - np.sum(c ** 2, axis=1) / np.max(np.sum(c ** 2, axis=1)))
    poses = sy.random_board_poses(CHESS, rig.left, 12, rng, **POSES)
    det = _point_detections(CHESS, true, [(rig.left, T) for T in poses], rng, 0.05)
    plain = calibrate_mono(det, OPENCV)
    ro = calibrate_mono(det, CalibrationOptions(optimize_target=True, k_coefficients=3))
    assert ro.rms < np.sqrt(2) * 0.05 < 0.1 < plain.rms      # RO reaches the noise floor √2 σ
    assert abs(ro.camera.K[0, 0] / FX - 1) < abs(plain.camera.K[0, 0] / FX - 1)
    fit = register_similarity(ro.object_points, true)
    assert fit.fre_rms < 2e-5                         # shape right to 20 µm (the bow is 300 µm)
    assert register_similarity(nominal, true).fre_rms > 5 * fit.fre_rms


def test_charuco_calibrates_with_40_percent_of_the_board_hidden(rig, tmp_path):
    rng = np.random.default_rng(2)
    poses = sy.random_board_poses(CHARUCO, rig.left, 14, rng, **POSES)
    images = sy.render_views(CHARUCO, rig.left, poses, rng=rng, occlusion=(0.0, 0.0, 0.4, 1.0), **RENDER)[0]
    res = calibrate_camera(images, CHARUCO, out_dir=tmp_path, name="microscope_left", progress=False)
    cal = res.calibration
    found = res.detections.found
    assert len(found) >= 12
    assert len(list((tmp_path / "overlays" / "microscope_left").glob("*.jpg"))) == len(found)
    written = read_camera_yaml(tmp_path / "microscope_left.yaml")
    assert np.array_equal(written.K, cal.camera.K) and np.array_equal(written.P[:, :3], cal.camera.K)
    assert np.array_equal(written.R, np.eye(3)) and not written.P[:, 3].any()
    assert all(d.n_corners <= 0.6 * CHARUCO.n_corners for d in found)
    assert abs(cal.camera.K[0, 0] / FX - 1) < 0.005 and abs(cal.camera.K[1, 1] / FY - 1) < 0.005
    for key, true in (("cx", CX), ("cy", CY)):
        got = cal.camera.K[0 if key == "cx" else 1, 2]
        assert abs(got - true) < 4 * cal.std_intrinsics[key] + 0.5
    assert cal.rms < 0.3
    with pytest.warns(CameraWarning, match="optimize_target uses the 0 views"), pytest.raises(CameraError, match="need at least 3"):
        calibrate_mono(res.detections, CalibrationOptions(optimize_target=True))


def test_extrinsic_covariance_matches_monte_carlo(rig):
    """Predicted covariance of T_left_right against the scatter of cv2.stereoCalibrate over
    150 noise draws (σ = 0.1 px, intrinsics known)."""
    rng = np.random.default_rng(4)
    poses = sy.random_board_poses(CHESS, rig, 8, rng, **POSES)
    obj = CHESS.object_points()
    clean = [[sy.project_corners(CHESS, cam, T) for T in poses] for cam in rig.cameras]
    T_lr_true = geometry.invert_transform(rig.T_right_left)
    deltas, predicted = [], None
    from pipelines.io import CameraModel
    cams = [CameraModel(K=c.K, dist=c.dist, width=SIZE[0], height=SIZE[1]) for c in rig.cameras]
    for trial in range(150):
        noisy = [[p + rng.normal(0, 0.1, p.shape) for p in side] for side in clean]
        out = cv2.stereoCalibrateExtended([obj.astype(np.float32)] * len(poses),
                                          [p.astype(np.float32) for p in noisy[0]], [p.astype(np.float32) for p in noisy[1]],
                                          K, DIST, K, DIST, SIZE, None, None, flags=cv2.CALIB_FIX_INTRINSIC)
        T_lr = geometry.invert_transform(geometry.make_transform(out[5], np.ravel(out[6])))
        deltas.append(geometry.pose_delta(T_lr, T_lr_true))
        if trial == 0:
            boards = [geometry.make_transform(cv2.Rodrigues(r)[0], np.ravel(t)) for r, t in zip(out[9], out[10])]
            predicted, sigma = extrinsic_covariance([obj] * len(poses), noisy[0], noisy[1], cams[0], cams[1], T_lr, boards)
    emp = np.cov(np.array(deltas).T)
    ratio = np.sqrt(np.diag(predicted) / np.diag(emp))
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio
    assert sigma == pytest.approx(0.1, rel=0.1)


def test_reversed_chessboard_order_in_one_camera_is_repaired(stereo):
    res, _ = stereo
    det_r = res.detections_right
    bad = list(det_r.detections)
    bad[3] = replace(bad[3], corners=bad[3].corners[::-1].copy())
    st = calibrate_stereo_pair(res.detections_left, replace(det_r, detections=bad), res.left, res.right)
    assert st.flipped == [res.stereo.pair_names[3]]
    assert st.baseline == pytest.approx(res.stereo.baseline, rel=1e-9)


# --------------------------------------------------------------------------- bad input
def _write_pngs(folder, images, prefix):
    folder.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(images, 1):
        assert cv2.imwrite(str(folder / f"{prefix}{i:02d}.png"), img)
    return folder


def test_unreadable_image_is_a_warning_not_a_crash(scene, tmp_path):
    folder = _write_pngs(tmp_path / "imgs", scene[1][:5], "left")
    (folder / "left06.png").write_text("not an image")
    with pytest.warns(CameraWarning, match="left06.png: unreadable"):
        res = calibrate_camera(folder, CHESS, out_dir=tmp_path / "out", progress=False)
    assert len(res.calibration.view_names) == 5 and res.detections.detections[5].warning.startswith("unreadable")
    assert "left06.png: unreadable" in (tmp_path / "out" / "report.md").read_text()


def test_board_missing_everywhere_and_too_few_views_are_clear_errors(scene, tmp_path):
    # the board half out of the picture: a chessboard detector needs all of it
    off = [sy.render_board_view(CHESS, K, DIST, geometry.make_transform(np.eye(3), [x, -0.03, 0.25]), SIZE,
                                blur_px=0.8) for x in (0.06, 0.08, 0.1, 0.12)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CameraWarning)
        with pytest.raises(CameraError, match="is not found in any of the 4 views \\(board not found\\)"):
            calibrate_camera(off, CHESS, progress=False)
        with pytest.raises(CameraError, match="board found in 2: 2 usable view\\(s\\), need at least 3"):
            calibrate_camera(scene[1][:2] + off[:2], CHESS, progress=False)
        with pytest.raises(CameraError, match="paired by index"):
            calibrate_stereo(scene[1][:4], scene[2][:3], CHESS, progress=False)


def test_unmatched_left_and_right_images_are_reported(scene, tmp_path):
    left = _write_pngs(tmp_path / "L", scene[1][:6], "left")
    right = _write_pngs(tmp_path / "R", scene[2][:6], "right")
    (left / "left06.png").unlink()                              # 5 left, 6 right
    (right / "right02.png").rename(right / "right09.png")      # no left09
    with pytest.warns(CameraWarning) as record:
        res = calibrate_stereo(left, right, CHESS, out_dir=tmp_path / "out", progress=False)
    assert [str(w.message) for w in record] == ["1 left image(s) without a partner: left02.png",
                                                "2 right image(s) without a partner: right06.png, right09.png"]
    assert res.unmatched_left == ["left02.png"] and res.unmatched_right == ["right06.png", "right09.png"]
    assert len(res.stereo.pair_names) == 4 and res.stereo.pair_names[0] == "left01.png + right01.png"
    assert "unmatched right (2): right06.png, right09.png" in res.summary()
    assert json.loads((tmp_path / "out" / "report.json").read_text())["unmatched"]["left"] == ["left02.png"]


def test_copies_of_one_view_are_refused_as_degenerate_and_leave_nothing(scene, tmp_path):
    rng = np.random.default_rng(5)
    one = scene[1][0]
    copies = [np.clip(one.astype(int) + rng.integers(-1, 2, one.shape), 0, 255).astype(np.uint8) for _ in range(6)]
    folder = _write_pngs(tmp_path / "same", copies, "left")           # near-identical: a still board filmed 6 times
    out = tmp_path / "out"
    with pytest.raises(CameraError) as e:
        calibrate_camera(folder, CHESS, options=CalibrationOptions(k_coefficients=2), out_dir=out, progress=False)
    msg = str(e.value)
    assert "degenerate views: the 6 views show the board in only 1 distinct pose(s)" in msg, msg
    assert "left02.png = left01.png" in msg and "left06.png = left01.png" in msg and "\n" not in msg
    assert not out.exists()                                           # no overlays, no report


def test_repeated_views_among_distinct_ones_are_left_out_with_a_warning(scene, tmp_path):
    views = list(scene[1][:5]) + [scene[1][1], scene[1][3]]
    folder = _write_pngs(tmp_path / "imgs", views, "left")
    with pytest.warns(CameraWarning, match=r"2 view\(s\) repeat an earlier view .* left06\.png = left02\.png, "
                                           r"left07\.png = left04\.png"):
        res = calibrate_camera(folder, CHESS, options=CalibrationOptions(k_coefficients=2), progress=False)
    assert res.calibration.view_names == [f"left{i:02d}.png" for i in range(1, 6)]


def test_parallel_boards_are_refused_as_degenerate(tmp_path):
    R = geometry.so3_exp([0.35, 0.2, 0.1])                   # one orientation, five positions
    views = [sy.render_board_view(CHESS, K, DIST, geometry.make_transform(R, t), SIZE, blur_px=0.8)
             for t in ([-0.05, -0.03, 0.22], [-0.03, -0.02, 0.25], [-0.06, -0.01, 0.2], [-0.04, -0.035, 0.24])]
    other = sy.render_board_view(CHESS, K, DIST, geometry.make_transform(geometry.so3_exp([-0.3, 0.1, 0]),
                                                                          [-0.04, -0.03, 0.22]), SIZE, blur_px=0.8)
    for images, n in ((views, 1), (views + [other], 2)):
        with pytest.raises(CameraError, match=f"degenerate views: the board lies in only {n} orientation\\(s\\) over "
                                              f"the {len(images)} views used"):
            calibrate_camera(images, CHESS, options=CalibrationOptions(k_coefficients=2), progress=False)


def test_step_applies_to_folders_and_must_be_at_least_one(scene, tmp_path):
    folder = _write_pngs(tmp_path / "imgs", scene[1][:8], "left")
    res = calibrate_camera(folder, CHESS, options=CalibrationOptions(k_coefficients=2), step=2, progress=False)
    assert res.calibration.view_names == ["left01.png", "left03.png", "left05.png", "left07.png"]
    assert "4/4 images" in res.summary()
    with pytest.raises(CameraError, match="step 4: every 4th image leaves 2 image\\(s\\), a calibration needs at least 3"):
        calibrate_camera(folder, CHESS, step=4, out_dir=tmp_path / "o4", progress=False)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(CameraError, match="step: expected a whole number ≥ 1"):
            calibrate_camera(folder, CHESS, step=bad, out_dir=tmp_path / "o0", progress=False)
        with pytest.raises(CameraError, match="step: expected a whole number ≥ 1"):
            calibrate_stereo(folder, folder, CHESS, step=bad, out_dir=tmp_path / "o0", progress=False)
    assert not (tmp_path / "o4").exists() and not (tmp_path / "o0").exists()


def test_overlays_only_after_success_and_camera_names_are_plain(scene, tmp_path):
    folder = _write_pngs(tmp_path / "imgs", scene[1][:5], "left")
    res = calibrate_camera(folder, CHESS, options=CalibrationOptions(k_coefficients=2), out_dir=tmp_path / "ok",
                           progress=False)
    overlays = sorted(p.name for p in (tmp_path / "ok" / "overlays" / "camera").iterdir())
    assert overlays == [f"left{i:02d}.jpg" for i in range(1, 6)]
    assert res.detections.overlay_dir == tmp_path / "ok" / "overlays" / "camera"
    with pytest.raises(CameraError, match="usable view"):                    # refused after detection
        calibrate_camera(folder.glob("left0[12].png"), CHESS, out_dir=tmp_path / "few", progress=False)
    assert not (tmp_path / "few").exists()
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    for name in ("../../escape", str(tmp_path / "abs"), "a/b", "..", ""):
        with pytest.raises(CameraError, match="camera name: expected a plain name"):
            calibrate_camera(folder, CHESS, out_dir=tmp_path / "named", name=name, progress=False)
        with pytest.raises(CameraError, match="camera name: expected a plain name"):
            calibrate_stereo(folder, folder, CHESS, out_dir=tmp_path / "named", names=("left", name), progress=False)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before   # nothing written anywhere


def test_stereo_refused_after_both_monos_leaves_no_overlays(scene, tmp_path):
    left = _write_pngs(tmp_path / "L", scene[1][:5], "left")
    right = _write_pngs(tmp_path / "R", [cv2.resize(img, (800, 600)) for img in scene[2][:5]], "right")
    with pytest.raises(CameraError, match="stereoRectify needs one image size"):
        calibrate_stereo(left, right, CHESS, options=CalibrationOptions(k_coefficients=2), out_dir=tmp_path / "out",
                         progress=False)
    assert not (tmp_path / "out").exists()
