"""OpenCV's stereo sample (13 real 640×480 pairs, 9×6 chessboard) against the figures plain
OpenCV 5.1 gives on it (shared/data/README.md), and what our options change."""

from pathlib import Path

import numpy as np
import pytest

from pipelines.camera.board import Board
from pipelines.camera.calibrate import CalibrationOptions, calibrate_stereo

cv2 = pytest.importorskip("cv2")

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "stereo_opencv"
# the square size is not documented: 1.0 makes lengths come out in squares
OPENCV_WINDOW = Board("chessboard", 9, 6, 1.0, subpix_window=11)   # cornerSubPix as OpenCV's samples
DEFAULT = Board("chessboard", 9, 6, 1.0)                            # our default: adaptive window


@pytest.fixture(scope="module")
def folders():
    if not (DATA / "left").is_dir() or not (DATA / "right").is_dir():
        pytest.skip(f"OpenCV's stereo sample is absent ({DATA.resolve()})")
    return DATA / "left", DATA / "right"


#: OpenCV's defaults: all three radial coefficients (flags 0); our default chooses them
OPENCV_OPTIONS = CalibrationOptions(k_coefficients=3)


@pytest.fixture(scope="module")
def opencv_like(folders):
    return calibrate_stereo(*folders, OPENCV_WINDOW, OPENCV_OPTIONS, progress=False)


def test_opencv_options_give_plain_opencvs_figures(opencv_like):
    res = opencv_like
    left, right, st = res.stereo.left.K, res.stereo.right.K, res.stereo
    assert len(st.pair_names) == 13 and st.used.all() and not res.unmatched_left and not res.unmatched_right
    assert res.left.rms == pytest.approx(0.4087, abs=5e-5)
    assert [left[0, 0], left[1, 1], left[0, 2], left[1, 2]] == pytest.approx([536.07, 536.02, 342.37, 235.54], abs=0.005)
    assert res.right.rms == pytest.approx(0.4586, abs=5e-5)
    assert [right[0, 0], right[1, 1], right[0, 2], right[1, 2]] == pytest.approx([542.35, 541.62, 328.32, 246.95],
                                                                                  abs=0.005)
    assert st.rms == pytest.approx(0.4478, abs=5e-5)
    assert st.baseline == pytest.approx(3.345, abs=5e-4)
    assert st.rectified_dy_px.mean() == pytest.approx(0.146, abs=1e-3)     # we get 0.1455
    assert st.rectified_dy_px.std() == pytest.approx(0.237, abs=1e-3)
    per_pair_max = {n: d.max() for n, d in zip(st.pair_names, np.split(st.rectified_dy_px, np.cumsum([54] * 12)))}
    assert per_pair_max["left05.jpg + right05.jpg"] == pytest.approx(3.8, abs=0.05)
    assert per_pair_max["left02.jpg + right02.jpg"] == pytest.approx(2.7, abs=0.05)
    assert sorted(per_pair_max.values())[-3] < 0.9
    # before rectification, distance to the epipolar lines of F on undistorted corners: the same size
    assert st.epipolar_px.mean() == pytest.approx(st.rectified_dy_px.mean(), rel=0.02)


def test_same_detections_in_plain_opencv(opencv_like):
    """Our detections handed to cv2.calibrateCamera / stereoCalibrate directly: identical."""
    res = opencv_like
    obj = [d.object_points.astype(np.float32) for d in res.detections_left.found]
    for det, cal in ((res.detections_left, res.left), (res.detections_right, res.right)):
        rms, K, dist, _, _ = cv2.calibrateCamera(obj, [d.corners.astype(np.float32) for d in det.found], (640, 480),
                                                 None, None)
        assert cal.rms == pytest.approx(rms, rel=1e-9) and np.allclose(cal.camera.K, K, rtol=1e-9)


def test_view_rejection_on_real_views(folders, opencv_like):
    """With OpenCV's fixed 11 px window, rejection at 2 × median drops the steep views whose
    corners the window drags (left02 and right02 above all) and halves the RMS."""
    res = calibrate_stereo(*folders, OPENCV_WINDOW, CalibrationOptions(k_coefficients=3, reject_k=2.0), progress=False)
    rejected_left = {r["name"] for r in res.left.rejected}
    rejected_right = {r["name"] for r in res.right.rejected}
    assert rejected_left == {"left02.jpg", "left13.jpg"}
    assert rejected_right == {"right01.jpg", "right02.jpg", "right05.jpg", "right13.jpg"}
    assert res.left.rms < 0.21 < 0.4 < opencv_like.left.rms
    assert res.stereo.rectified_dy_px.max() < 0.9 < 3.7 < opencv_like.stereo.rectified_dy_px.max()
    assert len(res.stereo.pair_names) == 9          # pairs both mono calibrations kept
    assert res.stereo.baseline == pytest.approx(3.336, abs=2e-3)


def test_adaptive_window_needs_no_rejection(folders):
    """Our default window (0.3 × corner spacing) on the same images: lower RMS than the best
    rejection above, with all 13 pairs, and rejection finds nothing to drop."""
    res = calibrate_stereo(*folders, DEFAULT, CalibrationOptions(reject_k=2.0), progress=False)
    assert not res.left.rejected and not res.right.rejected and not res.stereo.rejected
    assert res.left.rms < 0.18 and res.right.rms < 0.19 and res.stereo.rms < 0.2
    assert res.stereo.rectified_dy_px.max() < 0.7 and res.stereo.rectified_dy_px.mean() < 0.11


def test_default_options_choose_two_radial_terms_and_keep_rectification(folders):
    """The default k_coefficients='auto' on the real pairs: cross-validation finds no held-out
    gain in k3 for either camera (k1 alone or no radial term is clearly worse), and the
    rectified |Δy| stays at what all three terms give (0.108 px)."""
    res = calibrate_stereo(*folders, DEFAULT, progress=False)
    st = res.stereo
    assert st.rectified_dy_px.mean() <= 0.11 and st.used.all()
    for cal in (res.left, res.right):
        sel = cal.model_selection
        rms = {c["k"]: c["held_out_rms_px"] for c in sel["candidates"]}
        assert cal.k_coefficients == sel["chosen"] == 2 and cal.camera.dist[4] == 0.0
        assert sorted(rms) == [0, 1, 2, 3] and sel["folds"] == 10
        assert rms[0] > 5 * rms[2] and rms[1] > 1.05 * rms[2] and abs(rms[3] / rms[2] - 1) < 0.01
        assert f"k_coefficients = 2" in sel["reason"] and not cal.warnings
        assert 0.3 < cal.std_intrinsics["cx"] < 0.6 and cal.std_intrinsics["k3"] == 0.0
    plain = calibrate_stereo(*folders, DEFAULT, OPENCV_OPTIONS, progress=False).stereo
    assert st.rectified_dy_px.mean() == pytest.approx(plain.rectified_dy_px.mean(), abs=0.002)
    assert "k_coefficients = 2" in res.summary()
