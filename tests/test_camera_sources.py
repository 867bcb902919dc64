"""Where calibration images come from: folder pairing rules, stamp pairing, and ROS bags."""

import numpy as np
import pytest
from hypothesis import given, strategies as st

from pipelines.camera import synthetic as sy
from pipelines.camera.board import Board
from pipelines.camera.calibrate import calibrate_camera, calibrate_stereo
from pipelines.camera.sources import list_images, pair_stereo_folders, resolve_views
from pipelines.sync.streams import match_stamps
from pipelines.errors import CameraError

cv2 = pytest.importorskip("cv2")
pytest.importorskip("rosbags")

from test_bag import CIMG, IMG, compressed_image, raw_image, write_bag  # noqa: E402

K = np.array([[800.0, 0, 325.0], [0, 805.0, 236.0], [0, 0, 1]])
DIST = np.array([-0.15, 0.05, 0.0005, -0.0005, 0.0])
SIZE = (640, 480)
CHESS = Board("chessboard", 9, 6, 0.01)


def _touch(folder, names):
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        (folder / n).write_bytes(b"")
    return folder


def test_folder_pairing_rule(tmp_path):
    left = _touch(tmp_path / "L", ["left1.png", "left2.png", "left10.png", "notes.txt", "left3.png"])
    right = _touch(tmp_path / "R", ["right10.png", "right2.png", "right1.png", "right4.png"])
    pairs = pair_stereo_folders(left, right)
    assert [v.name for v in pairs.left] == ["left1.png", "left2.png", "left10.png"]   # natural order
    assert [v.name for v in pairs.right] == ["right1.png", "right2.png", "right10.png"]
    assert pairs.unmatched_left == ["left3.png"] and pairs.unmatched_right == ["right4.png"]
    # one folder holding both sides; names without a side word pair by stem
    both = _touch(tmp_path / "both", ["cam_LEFT_007.jpg", "cam_right_007.jpg", "cam_left_008.jpg"])
    pairs = pair_stereo_folders(both, both)
    assert [(a.name, b.name) for a, b in zip(pairs.left, pairs.right)] == [("cam_LEFT_007.jpg", "cam_right_007.jpg")]
    assert pairs.unmatched_left == ["cam_left_008.jpg"]
    plain_l = _touch(tmp_path / "pl", ["000001.png", "000002.png"])
    plain_r = _touch(tmp_path / "pr", ["000002.png", "000003.png"])
    pairs = pair_stereo_folders(plain_l, plain_r)
    assert [v.name for v in pairs.left] == ["000002.png"] and pairs.unmatched_right == ["000003.png"]
    with pytest.raises(CameraError, match="share no name key"):
        pair_stereo_folders(_touch(tmp_path / "a", ["left_x.png"]), _touch(tmp_path / "b", ["right_y.png"]))
    with pytest.raises(CameraError, match="no image files"):
        list_images(_touch(tmp_path / "empty", ["readme.md"]))
    with pytest.raises(CameraError, match="not a folder"):
        resolve_views(tmp_path / "missing")


@given(tl=st.lists(st.floats(0, 10), min_size=0, max_size=12),
       tr=st.lists(st.floats(0, 10), min_size=0, max_size=12), max_dt=st.floats(0.0, 0.5))
def test_match_stamps_is_one_to_one_and_within_tolerance(tl, tr, max_dt):
    pairs = match_stamps(tl, tr, max_dt)
    assert len(set(pairs[:, 0])) == len(pairs) == len(set(pairs[:, 1]))
    for i, j in pairs:
        assert abs(tl[i] - tr[j]) <= max_dt
    # maximal: no unpaired left and right stamps are within max_dt of each other
    free_l = set(range(len(tl))) - set(pairs[:, 0])
    free_r = set(range(len(tr))) - set(pairs[:, 1])
    assert not any(abs(tl[i] - tr[j]) <= max_dt for i in free_l for j in free_r)


@pytest.fixture(scope="module")
def stereo_images():
    rng = np.random.default_rng(21)
    rig = sy.stereo_rig(K, DIST, baseline=0.03, image_size=SIZE, convergence_deg=3.0)
    poses = sy.random_board_poses(CHESS, rig, 10, rng, distance=(0.14, 0.24), centre_range=(0.1, 0.9),
                                  min_tilt_deg=10, max_tilt_deg=50)
    return sy.render_views(CHESS, rig, poses, rng=rng, blur_px=0.8, noise_sigma=2.0)


def test_calibrate_from_a_bag(stereo_images, tmp_path):
    """Left as raw mono8 Image, right as JPEG CompressedImage 1 ms later; one extra left frame
    without a partner."""
    left, right = stereo_images
    t0 = 1_700_000_000.0
    msgs = []
    for i, (a, b) in enumerate(zip(left, right)):
        msgs.append(("/microscope/left/image_raw", IMG, raw_image(t0 + 0.1 * i, a, "mono8")))
        msgs.append(("/microscope/right/image_raw/compressed", CIMG, compressed_image(t0 + 0.1 * i + 0.001, b, "jpeg")))
    msgs.append(("/microscope/left/image_raw", IMG, raw_image(t0 + 5.0, left[0], "mono8")))
    path = write_bag(tmp_path / "calib.bag", msgs)

    mono = calibrate_camera(path, CHESS, topic="/microscope/left/image_raw", progress=False)
    same = calibrate_camera(left + [left[0]], CHESS, progress=False)
    assert np.array_equal(mono.calibration.camera.K, same.calibration.camera.K)   # same pixels, same result
    assert mono.detections.detections[0].stamp == t0
    with pytest.raises(CameraError, match="2 image topics"):
        calibrate_camera(path, CHESS, progress=False)

    with pytest.warns(UserWarning, match="1 left image\\(s\\) without a partner"):
        res = calibrate_stereo(path, None, CHESS, left_topic="/microscope/left/image_raw",
                               right_topic="/microscope/right/image_raw/compressed", out_dir=tmp_path / "out",
                               progress=False)
    assert len(res.stereo.pair_names) == 10 and len(res.unmatched_left) == 1 and not res.unmatched_right
    assert abs(res.stereo.baseline / 0.03 - 1) < 0.005
    assert abs(res.stereo.right.K[0, 0] / 800 - 1) < 0.005 and res.right.rms < 0.3   # through JPEG
    assert res.stereo.rectified_dy_px.mean() < 0.1
    with pytest.raises(CameraError, match="no /microscope/left/image_raw / /microscope/right/image_raw/compressed"):
        calibrate_stereo(path, None, CHESS, left_topic="/microscope/left/image_raw",
                         right_topic="/microscope/right/image_raw/compressed", max_dt=1e-4, progress=False)
