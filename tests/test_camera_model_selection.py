"""Intrinsics the data determine: the radial terms chosen by held-out error, honest σ of the
principal point (and a warning when the views do not fix it), the detector chosen by held-out
error, and the command-line switches behind them."""

import json

import numpy as np
import pytest
import yaml

from pipelines.camera import synthetic as sy
from pipelines.camera.board import Board
from pipelines.camera.calibrate import (CalibrationOptions, calibrate_camera, calibrate_mono, calibrate_stereo,
                                        calibrate_stereo_pair, select_simplest)
from pipelines.camera.detect import Detection, DetectionSet
from pipelines.errors import CameraError
from pipelines.io import read_camera_yaml, read_stereo_yaml

cv2 = pytest.importorskip("cv2")

K640 = np.array([[800.0, 0, 325.0], [0, 805.0, 236.0], [0, 0, 1]])
DIST640 = np.array([-0.15, 0.05, 0.0005, -0.0005, 0.0])
CHESS = Board("chessboard", 9, 6, 0.01)
POSES640 = dict(distance=(0.14, 0.24), centre_range=(0.1, 0.9), min_tilt_deg=10, max_tilt_deg=50)


# --------------------------------------------------------------------------- the narrow-field microscope
@pytest.fixture(scope="module")
def microscope(tmp_path_factory):
    """15 rendered pairs of the narrow-field stereo microscope (fx 2400 px, 24.5 mm baseline,
    true k3 = 0), seed 1, calibrated with the default options."""
    case = sy.narrow_field_microscope(seed=1)
    out = tmp_path_factory.mktemp("microscope")
    return case, calibrate_stereo(case.left, case.right, case.board, out_dir=out, progress=False), out


def test_narrow_field_microscope_gets_intrinsics_the_views_determine(microscope):
    case, res, _ = microscope
    e = sy.stereo_calibration_errors(res, case.rig)
    assert abs(e["baseline_error_pct"]) < 0.1 and e["rectified_dy_mean_px"] < 0.05
    for side in ("left", "right"):
        c = e[side]
        assert abs(c["fx_error_pct"]) < 0.05 and abs(c["fy_error_pct"]) < 0.05
        for err, sigma in zip(c["pp_error_px"], c["pp_sigma_px"]):
            assert abs(err) < 2.0 and abs(err) < 2 * sigma and 0.4 < sigma < 1.5
        # k2 (0.02–0.03) and k3 move a corner at r ≤ 0.3 by well under the noise: k1 alone
        assert c["k_coefficients"] == 1 and abs(c["k3"]) <= 1.0
    for cal in (res.left, res.right):
        rms = {c["k"]: c["held_out_rms_px"] for c in cal.model_selection["candidates"]}
        assert rms[0] > 3 * rms[1] and rms[2] > 0.99 * rms[1] and rms[3] > 0.99 * rms[1]
        last = {c["k"]: c["last_term"] for c in cal.model_selection["candidates"] if c["k"]}
        assert abs(last[3]["value"]) < 2 * last[3]["sigma"]           # k3 = 0 within its σ: undetermined
        assert not cal.warnings
    # plain OpenCV's model (all three radial terms) on the same corners: k3 wanders off to ±2
    plain = [calibrate_mono(d, CalibrationOptions(k_coefficients=3)).camera.dist[4]
             for d in (res.detections_left, res.detections_right)]
    assert min(abs(k3) for k3 in plain) > 1.5
    # stereo refinement frees only the terms the cameras estimate
    refined = calibrate_stereo_pair(res.detections_left, res.detections_right, res.left, res.right,
                                    CalibrationOptions(refine_intrinsics=True))
    for cam in (refined.left, refined.right):
        assert cam.dist[1] == cam.dist[4] == 0.0 and cam.dist[0] != 0.0
    assert abs(refined.baseline / case.rig.baseline - 1) < 0.001


def test_narrow_field_choice_is_reported(microscope):
    _, res, out = microscope
    text = res.summary()
    assert "left: radial terms k1 -0.05" in text and "k_coefficients = 1: the lowest held-out error" in text
    assert "mono σ cx 0.9" in text and "warning" not in text
    report = json.loads((out / "report.json").read_text())
    cam = report["cameras"][0]
    assert cam["k_coefficients"] == 1 and cam["model_selection"]["chosen"] == 1
    assert [c["k"] for c in cam["model_selection"]["candidates"]] == [0, 1, 2, 3]
    assert len(cam["model_selection"]["candidates"][3]["held_out_mse_px2"]) == 15
    assert cam["principal_point_sigma_px"] == pytest.approx(list(res.left.principal_point_sigma))
    assert report["options"]["k_coefficients"] == "auto" and report["detector_selection"] is None
    md = (out / "report.md").read_text()
    assert "| k | held-out RMS (px) |" in md and "k3 = -2.5" in md
    doc = read_stereo_yaml(out / "stereo.yaml")          # an OpenCV-readable file (!!opencv-matrix)
    assert doc["intrinsics"]["right"]["k_coefficients"] == 1
    assert doc["intrinsics"]["left"]["principal_point_sigma_px"] == pytest.approx(list(res.left.principal_point_sigma))
    assert read_camera_yaml(out / "left.yaml").dist[[1, 4]].tolist() == [0.0, 0.0]


# --------------------------------------------------------------------------- σ of the principal point
def test_views_that_do_not_fix_the_principal_point_say_so():
    """A 9×6 board of 3 mm squares fills a tenth of the microscope's field: the views leave the
    principal point to ±9 px. Our σ (board poses marginalised) matches the scatter of 60
    repeated calibrations (σ = 0.05 px corner noise); OpenCV 5.1's stdDeviationsIntrinsics put
    σ(cx) well under it, and the calibration warns."""
    board = Board("chessboard", 9, 6, 0.003)
    cam = sy.SyntheticCamera(sy.MICROSCOPE_K[0], sy.MICROSCOPE_DIST[0], sy.MICROSCOPE_IMAGE_SIZE)
    rng = np.random.default_rng(2)
    poses = sy.random_board_poses(board, cam, 12, rng, distance=(0.22, 0.28), min_tilt_deg=15, max_tilt_deg=45,
                                  centre_range=(0.3, 0.7))
    clean = [sy.project_corners(board, cam, T) for T in poses]
    options = CalibrationOptions(k_coefficients=1)
    est, ours, theirs, warned = [], [], [], []
    for trial in range(60):
        dets = [Detection(f"v{i:02d}", cam.image_size, p + rng.normal(0, 0.05, p.shape), np.arange(board.n_corners),
                          board.object_points()) for i, p in enumerate(clean)]
        cal = calibrate_mono(DetectionSet(board, dets, cam.image_size), options)
        est.append([cal.camera.K[0, 0], cal.camera.K[0, 2], cal.camera.K[1, 2]])
        ours.append([cal.std_intrinsics[k] for k in ("fx", "cx", "cy")])
        theirs.append(cal.std_intrinsics_opencv["cx"])
        warned.append(cal.warnings)
    scatter = np.std(est, axis=0, ddof=1)
    ratio = np.mean(ours, axis=0) / scatter
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio
    assert scatter[1] > 5 and np.mean(theirs) < 0.5 * scatter[1]
    assert all(len(w) == 1 and "do not fix the principal point" in w[0] and "σ(cx) = " in w[0] for w in warned)


# --------------------------------------------------------------------------- the selection rule and options
def test_one_standard_error_rule_on_paired_differences():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.01, 0.05, 20)                          # per-view held-out MSE px²
    # k0 clearly worse, k1 the best, k2 0.5 % better than k1 everywhere: below the 1 % floor
    errors = [1.5 * base, base, 0.995 * base]
    k, mean_d, se = select_simplest(errors)
    assert k == 1 and mean_d[2] == 0.0 and mean_d[1] > 0
    # a 3 % gain in every view is meaningful; a 3 % mean gain buried in ±50 % per-view scatter is not
    assert select_simplest([base, 0.97 * base])[0] == 1
    flat = np.full(20, 0.02)
    scattered = flat * (0.97 + 0.5 * (-1.0) ** np.arange(20))
    k, mean_d, se = select_simplest([flat, scattered])
    assert k == 0 and 0 < mean_d[0] < se[0] and se[0] == pytest.approx(0.02 * 0.5 / np.sqrt(19), rel=1e-9)
    # a candidate that failed on a view never qualifies, and all failing is an error
    assert select_simplest([np.where(np.arange(20) == 3, np.inf, 0.5 * base), base])[0] == 1
    with pytest.raises(CameraError, match="every candidate failed"):
        select_simplest([np.full(5, np.inf)])


def test_k_coefficients_and_tangential_become_opencv_flags():
    assert CalibrationOptions(k_coefficients=3).flags == 0                      # plain OpenCV
    assert CalibrationOptions(k_coefficients=1).flags == cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
    assert CalibrationOptions(k_coefficients=0, tangential=False).flags == (
        cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST)
    assert CalibrationOptions(model="rational", k_coefficients=6).flags == cv2.CALIB_RATIONAL_MODEL
    assert CalibrationOptions(model="rational", k_coefficients=4).flags == (
        cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_FIX_K5 | cv2.CALIB_FIX_K6)
    for bad, message in ((dict(k_coefficients=4), "k_coefficients must be 'auto' or an integer 0…3 for plumb_bob"),
                         (dict(k_coefficients=True), "k_coefficients must be"),
                         (dict(model="rational", k_coefficients=7), "integer 0…6 for rational"),
                         (dict(detector="fast"), "detector must be one of"),
                         (dict(cv_folds=1), "cv_folds must be an integer ≥ 2")):
        with pytest.raises(CameraError, match=message):
            CalibrationOptions(**bad)
    with pytest.raises(CameraError, match="k_coefficients is 'auto'"):
        CalibrationOptions().flags


def _projected(board, camera, poses, rng, sigma=0.05):
    dets = [Detection(f"v{i:02d}", camera.image_size, sy.project_corners(board, camera, T)
                      + rng.normal(0, sigma, (board.n_corners, 2)), np.arange(board.n_corners), board.object_points())
            for i, T in enumerate(poses)]
    return DetectionSet(board, dets, camera.image_size)


def test_held_fixed_terms_stay_zero_and_too_few_views_fall_back_to_two():
    rng = np.random.default_rng(3)
    cam = sy.SyntheticCamera(K640, DIST640, (640, 480))
    det = _projected(CHESS, cam, sy.random_board_poses(CHESS, cam, 8, rng, **POSES640), rng)
    one = calibrate_mono(det, CalibrationOptions(k_coefficients=1, tangential=False))
    assert one.camera.dist[0] != 0 and not one.camera.dist[1:].any() and one.k_coefficients == 1
    assert [one.std_intrinsics[k] for k in ("k2", "p1", "p2", "k3")] == [0.0] * 4 and one.std_intrinsics["k1"] > 0
    auto = calibrate_mono(det)                                   # 8 views: leave-one-out over 8 folds
    rms = {c["k"]: c["held_out_rms_px"] for c in auto.model_selection["candidates"]}
    assert auto.model_selection["folds"] == 8 and rms[0] > 4 * rms[1]
    # the true k2 = 0.05 is within 1σ (0.04) of 0 for these 8 views: k1 alone
    assert auto.k_coefficients == 1 and auto.camera.dist[[1, 4]].tolist() == [0.0, 0.0]
    few = calibrate_mono(DetectionSet(CHESS, det.detections[:3], det.image_size))
    assert few.k_coefficients == 2 and few.model_selection["candidates"] == []
    assert "3 views are too few to cross-validate" in few.model_selection["reason"]


# --------------------------------------------------------------------------- the detector
def test_detector_auto_keeps_the_one_with_the_lower_held_out_error(tmp_path):
    """Strongly blurred, noisy views (σ 3 px, 8 grey levels): the SB detector's corners give a
    lower held-out error, and they are the closer ones to the true corners."""
    rng = np.random.default_rng(0)
    cam = sy.SyntheticCamera(K640, DIST640, (640, 480))
    poses = sy.random_board_poses(CHESS, cam, 10, rng, **POSES640)
    images = sy.render_views(CHESS, cam, poses, rng=rng, blur_px=3.0, noise_sigma=8.0)[0]
    res = calibrate_camera(images, CHESS, CalibrationOptions(detector="auto"), out_dir=tmp_path, progress=False)
    sel = res.detector_selection
    assert sel["chosen"] == "sb" and res.detections.board.detector == "sb"
    rms = {c["detector"]: c["held_out_rms_px"][0] for c in sel["candidates"]}
    assert rms["sb"] < 0.6 * rms["classic"] and sel["n_common_views"] == [10]
    classic = calibrate_camera(images, CHESS, CalibrationOptions(detector="classic"), progress=False)

    def corner_rms(det):                        # SB may report the corners in the reverse order
        return np.sqrt(np.mean([min(np.mean(np.sum((d.corners - t) ** 2, axis=1)),
                                    np.mean(np.sum((d.corners[::-1] - t) ** 2, axis=1)))
                                for d, t in zip(det.detections, (sy.project_corners(CHESS, cam, T) for T in poses))]))
    assert corner_rms(res.detections) < 0.5 * corner_rms(classic.detections)
    assert res.calibration.std_intrinsics["fx"] < 0.5 * classic.calibration.std_intrinsics["fx"]
    assert "detector sb: the lower held-out RMS" in res.summary()
    assert len(list((tmp_path / "overlays" / "camera" / "sb").glob("*.jpg"))) == 10
    assert len(list((tmp_path / "overlays" / "camera" / "classic").glob("*.jpg"))) == 10
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["detector_selection"]["chosen"] == "sb" and report["board"]["detector"] == "sb"
    charuco = Board("charuco", 8, 6, 0.012, 0.009, "DICT_5X5_100")
    with pytest.raises(CameraError, match="applies to chessboards"):
        calibrate_camera(images[:3], charuco, CalibrationOptions(detector="sb"), progress=False)


# --------------------------------------------------------------------------- the command line
def test_command_line_switches(tmp_path, capsys):
    from pipelines.camera.board import write_board_yaml
    from pipelines.cli import main
    rng = np.random.default_rng(4)
    cam = sy.SyntheticCamera(K640, DIST640, (640, 480))
    images = sy.render_views(CHESS, cam, sy.random_board_poses(CHESS, cam, 6, rng, **POSES640), rng=rng,
                             blur_px=0.8, noise_sigma=2.0)[0]
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i, img in enumerate(images):
        assert cv2.imwrite(str(folder / f"v{i:02d}.png"), img)
    write_board_yaml(tmp_path / "board.yaml", CHESS)
    rc = main(["calibrate", "camera", str(folder), "--board", str(tmp_path / "board.yaml"), "--k-coefficients", "1",
               "--no-tangential", "--detector", "classic", "--out", str(tmp_path / "out")])
    assert rc == 0 and "k_coefficients = 1: fixed by option" in capsys.readouterr().out
    dist = read_camera_yaml(tmp_path / "out" / "camera.yaml").dist
    assert dist[0] != 0 and not dist[1:].any()
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["cameras"][0]["k_coefficients"] == 1 and report["cameras"][0]["tangential"] is False
    assert report["options"]["detector"] == "classic"
    rc = main(["calibrate", "camera", str(folder), "--board", str(tmp_path / "board.yaml"), "--model", "plumb_bob",
               "--k-coefficients", "5", "--out", str(tmp_path / "bad")])
    assert rc == 2 and "k_coefficients must be 'auto' or an integer 0…3 for plumb_bob" in capsys.readouterr().err
