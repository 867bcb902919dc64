"""Boards, the synthetic renderer and board detection against known geometry."""

import numpy as np
import pytest

from pipelines import geometry
from pipelines.camera import synthetic as sy
from pipelines.camera.board import Board, read_board_yaml, write_board_yaml
from pipelines.camera.detect import detect_charuco, detect_chessboard, subpix_windows
from pipelines.errors import CameraError, FileFormatError

cv2 = pytest.importorskip("cv2")

K = np.array([[800.0, 0, 325.0], [0, 805.0, 236.0], [0, 0, 1]])
DIST = np.array([-0.15, 0.05, 0.0005, -0.0005, 0.0])
SIZE = (640, 480)
CHESS = Board("chessboard", 9, 6, 0.01)
CHARUCO = Board("charuco", 8, 6, 0.012, 0.009, "DICT_5X5_100")


def test_board_yaml_round_trip_in_mm(tmp_path):
    for board in (Board("chessboard", 9, 6, 0.0025, subpix_window=7),
                  Board("charuco", 11, 8, 0.003, 0.0022, "DICT_4X4_100", legacy_pattern=True)):
        p = write_board_yaml(tmp_path / f"{board.kind}.yaml", board, units="mm")
        assert "units: mm" in p.read_text()
        back = read_board_yaml(p)
        assert back.kind == board.kind and (back.cols, back.rows) == (board.cols, board.rows)
        assert back.square_size == pytest.approx(board.square_size, rel=1e-12)
        assert back.marker_size == pytest.approx(board.marker_size, rel=1e-12)
        assert (back.dictionary, back.legacy_pattern, back.subpix_window) == (board.dictionary, board.legacy_pattern,
                                                                              board.subpix_window)


@pytest.mark.parametrize("text, message", [
    ("type: chessboard\ninner_corners: [9, 6]\nsquare_size: 2\nunits: inch\n", "units: expected one of"),
    ("type: chessboard\ninner_corners: [9]\nsquare_size: 2\nunits: mm\n", "inner_corners: expected \\[cols, rows\\]"),
    ("type: chessboard\ninner_corners: [9, 6]\nsquare_size: 2\nunits: mm\nmarker_size: 1\n", "marker_size: unknown key \\(expected one of type, inner_corners"),
    ("type: charuco\nsquares: [5, 4]\nsquare_size: 2\nmarker_size: 2.5\nunits: mm\ndictionary: DICT_4X4_50\n", "marker_size must be in"),
    ("type: charuco\nsquares: [5, 4]\nsquare_size: 2\nunits: mm\n", "missing key 'marker_size'"),
    ("type: circles\n", "type: expected one of"),
    ("type: chessboard\ninner_corners: [9, 1]\nsquare_size: 2\nunits: mm\n", "b.yaml:2: inner_corners\\[1\\]: must be >= 2"),
    ("type: chessboard\ninner_corners: [9, 6]\nsquare_size: .nan\nunits: mm\n", "square_size: expected a finite number"),
    ("type: chessboard\ninner_corners: [9, 6]\nsquare_size: 2\nunits: mm\nsubpix_window: 0\n", "subpix_window: must be >= 1"),
    ("- just a list\n", "expected a mapping with type"),
    ("type: chessboard\ninner_corners: [9, 6]\nsquare_size: -1\nunits: mm\n", "square_size: must be > 0, got -1"),
])
def test_board_yaml_errors_say_what_is_wrong(tmp_path, text, message):
    (tmp_path / "b.yaml").write_text(text)
    with pytest.raises(FileFormatError, match=message):
        read_board_yaml(tmp_path / "b.yaml")


def test_unknown_dictionary_and_too_few_markers():
    with pytest.raises(CameraError, match="unknown ArUco dictionary 'DICT_9X9_1'"):
        Board("charuco", 5, 4, 0.01, 0.007, "DICT_9X9_1").cv2_charuco_board()
    with pytest.raises(CameraError, match="need 60 markers, DICT_4X4_50 has 50"):
        Board("charuco", 12, 10, 0.01, 0.007, "DICT_4X4_50").cv2_charuco_board()


def test_object_points_follow_opencv():
    obj = CHESS.object_points()
    assert obj.shape == (54, 3) and np.allclose(obj[1] - obj[0], [0.01, 0, 0]) and np.allclose(obj[9], [0, 0.01, 0])
    assert CHESS.fixed_point_index == 8 and np.allclose(obj[8], [0.08, 0, 0])
    cv_board = CHARUCO.cv2_charuco_board()
    assert np.allclose(CHARUCO.object_points(), cv_board.getChessboardCorners(), atol=1e-7)
    assert CHARUCO.n_corners == 35 and CHARUCO.pattern_extent() == (0.0, 0.0, 8 * 0.012, 6 * 0.012)


def _truth_and_image(board, T, cam, **kw):
    img = sy.render_board_view(board, cam.K, cam.dist, T, cam.image_size, **kw)
    return sy.project_corners(board, cam, T), img


@pytest.mark.parametrize("board, rms_max", [(CHESS, 0.06), (CHARUCO, 0.15)])
def test_detected_corners_land_on_projected_corners(board, rms_max):
    """The renderer and the detector agree with cv2.projectPoints: sub-pixel corner errors with
    distortion, blur 0.8 px and noise σ = 2 grey levels, and no bias."""
    rng = np.random.default_rng(7)
    cam = sy.SyntheticCamera(K, DIST, SIZE)
    poses = sy.random_board_poses(board, cam, 8, rng, distance=(0.18, 0.3), centre_range=(0.15, 0.85))
    tex = sy.board_texture(board)
    errs = []
    for T in poses:
        truth, img = _truth_and_image(board, T, cam, blur_px=0.8, noise_sigma=2.0, rng=rng, texture=tex)
        if board.kind == "chessboard":
            c = detect_chessboard(img, board)
            assert c is not None
            if np.abs(c - truth).max() > 3:         # a chessboard's order may be reversed
                c = c[::-1]
            errs.append(c - truth)
        else:
            c, ids, obj = detect_charuco(img, board)
            assert np.allclose(obj, board.object_points()[ids], atol=1e-7)   # matchImagePoints = our ids
            errs.append(c - truth[ids])
    e = np.vstack(errs)
    assert np.sqrt(np.mean(np.sum(e ** 2, axis=1))) < rms_max
    assert np.all(np.abs(e.mean(axis=0)) < 0.02)


def test_homography_path_equals_distortion_path():
    """Without distortion the view is one warpPerspective; with a negligible distortion it goes
    through the ray map and remap: the two images agree."""
    T = geometry.make_transform(geometry.so3_exp([0.3, -0.2, 0.1]), [-0.04, -0.03, 0.3])
    a = sy.render_board_view(CHESS, K, None, T, SIZE)
    b = sy.render_board_view(CHESS, K, [1e-12, 0, 0, 0, 0], T, SIZE)
    diff = np.abs(a.astype(int) - b.astype(int))
    assert diff.max() <= 1 and diff.mean() < 0.05
    assert a.min() < 40 and a.max() > 220          # the board is in the picture


def test_noise_blur_and_seed():
    T = geometry.make_transform(np.eye(3), [-0.04, -0.025, 0.3])
    kw = dict(blur_px=1.0, noise_sigma=3.0)
    a = sy.render_board_view(CHESS, K, DIST, T, SIZE, rng=np.random.default_rng(1), **kw)
    b = sy.render_board_view(CHESS, K, DIST, T, SIZE, rng=np.random.default_rng(1), **kw)
    c = sy.render_board_view(CHESS, K, DIST, T, SIZE, rng=np.random.default_rng(2), **kw)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    corner = a[:60, :60].astype(float)              # flat background: only the noise varies
    assert corner.std() == pytest.approx(3.0, rel=0.15)
    assert corner.mean() == pytest.approx(120.0, abs=0.5)
    with pytest.raises(CameraError, match="needs a seeded rng"):
        sy.render_board_view(CHESS, K, DIST, T, SIZE, noise_sigma=1.0)
    with pytest.raises(CameraError, match="behind the camera"):
        sy.render_board_view(CHESS, K, DIST, geometry.make_transform(np.eye(3), [0, 0, -0.1]), SIZE)


def test_occlusion_hides_the_chosen_part_of_a_charuco_board():
    T = geometry.make_transform(geometry.so3_exp([0.2, 0.1, 0.0]), [-0.048, -0.036, 0.25])
    img = sy.render_board_view(CHARUCO, K, DIST, T, SIZE, occlusion=(0.0, 0.0, 0.4, 1.0))
    c, ids, obj = detect_charuco(img, CHARUCO)
    width = CHARUCO.pattern_extent()[2]
    assert obj[:, 0].min() > 0.4 * width - 1e-9          # no corner from the hidden 40 %
    assert 6 <= len(ids) <= 0.6 * CHARUCO.n_corners
    full = detect_charuco(sy.render_board_view(CHARUCO, K, DIST, T, SIZE), CHARUCO)
    assert len(full[1]) == CHARUCO.n_corners


def test_random_poses_keep_the_board_in_every_camera():
    rng = np.random.default_rng(3)
    rig = sy.stereo_rig(K, DIST, baseline=0.03, image_size=SIZE, convergence_deg=3.0)
    poses = sy.random_board_poses(CHESS, rig, 10, rng, distance=(0.16, 0.26), min_tilt_deg=20, max_tilt_deg=40)
    for cam in rig.cameras:
        for T in poses:
            p = sy.project_corners(CHESS, cam, T)
            assert p.min() >= 12 and p[:, 0].max() <= SIZE[0] - 13 and p[:, 1].max() <= SIZE[1] - 13
    tilts = np.degrees(np.arccos(poses[:, 2, 2]))     # angle between the board normal and the optical axis
    assert tilts.min() >= 20 - 1e-9 and tilts.max() <= 40 + 1e-9
    with pytest.raises(CameraError, match="keep the board in view"):
        sy.random_board_poses(CHESS, rig, 3, rng, distance=(0.02, 0.03), max_tries=50)


def test_stereo_rig_geometry():
    rig = sy.stereo_rig(K, DIST, baseline=0.025, convergence_deg=4.0)
    T_left_right = geometry.invert_transform(rig.T_right_left)
    assert rig.baseline == pytest.approx(0.025) and np.allclose(T_left_right[:3, 3], [0.025, 0, 0])
    assert np.degrees(geometry.rotation_angle(T_left_right[:3, :3])) == pytest.approx(4.0)
    assert T_left_right[0, 2] < 0          # the right camera looks towards the left one (toe-in)
    with pytest.raises(CameraError, match="baseline must be positive"):
        sy.stereo_rig(K, DIST, baseline=0.0)


def test_subpix_windows_shrink_with_the_corner_spacing():
    grid = np.stack(np.meshgrid(np.arange(4) * 40.0, np.arange(3) * 10.0), axis=-1).reshape(-1, 2)
    w = subpix_windows(grid, (4, 3))
    assert np.all(w == 3)                   # 0.3 × 10 px rows
    assert np.all(subpix_windows(grid * 5, (4, 3)) == 11)   # capped at 11


def test_parallel_detection_keeps_order_and_warns_per_view(tmp_path):
    from pipelines.camera.detect import CameraWarning, detect_views
    from pipelines.camera.sources import View
    rng = np.random.default_rng(9)
    cam = sy.SyntheticCamera(K, DIST, SIZE)
    poses = sy.random_board_poses(CHARUCO, cam, 5, rng, distance=(0.2, 0.3))
    images = sy.render_views(CHARUCO, cam, poses, rng=rng, noise_sigma=1.0)[0]
    views = [View(f"v{i}", image=img) for i, img in enumerate(images)]
    views.insert(2, View("small", image=images[0][::2, ::2].copy()))
    views.append(View("gone", path=tmp_path / "gone.png"))
    with pytest.warns(CameraWarning) as record:
        two = detect_views(views, CHARUCO, workers=2, overlay_dir=tmp_path / "ov", progress=False)
    assert [str(w.message) for w in record] == ["small: image size 320×240 differs from 640×480",
                                               f"gone: unreadable ({tmp_path / 'gone.png'}: no such image file)"]
    with pytest.warns(CameraWarning):
        one = detect_views(views, CHARUCO, workers=1, progress=False)
    assert [d.name for d in two.detections] == [v.name for v in views]
    for a, b in zip(one.detections, two.detections):
        assert a.found == b.found and (not a.found or np.array_equal(a.corners, b.corners))
    assert len(two.found) == 5 and two.image_size == SIZE
    assert sorted(p.name for p in (tmp_path / "ov").glob("*.jpg")) == [f"v{i}.jpg" for i in range(5)]
    with pytest.raises(CameraError, match="view names must be unique"):
        detect_views([views[0], views[0]], CHARUCO, progress=False)
