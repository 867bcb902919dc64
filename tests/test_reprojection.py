"""Hand-eye evaluation by reprojection: theory on exact detections, then the files and CLI on
rendered frames."""

import cv2
import numpy as np
import pytest

from pipelines import geometry as g
from pipelines.analysis.reprojection import evaluate_reprojection, project_points, reprojection_errors
from pipelines.camera.board import Board, write_board_yaml
from pipelines.camera.detect import Detection
from pipelines.camera.synthetic import SyntheticCamera, random_board_poses, render_board_view
from pipelines.cli import main
from pipelines.errors import AnalysisError
from pipelines.io import CameraModel, TransformRecord, write_camera_yaml, write_transform_yaml, write_tum

BOARD = Board("chessboard", 9, 6, 0.01)
K = np.array([[1100.0, 0, 320.0], [0, 1100.0, 240.0], [0, 0, 1]])
DIST = np.array([-0.12, 0.05, 0.0005, -0.0003, 0.0])
CAMERA = CameraModel(K, DIST, 640, 480)
X_TRUE = g.make_transform(g.so3_exp([0.1, -0.3, 1.2]), [0.03, -0.01, 0.12])        # T_marker_cam
T_TRACKER_BOARD = g.make_transform(g.so3_exp([2.9, 0.1, -0.2]), [0.1, 0.05, 1.6])


def rig(n, seed):
    """(T_tracker_marker (n, 4, 4), T_cam_board (n, 4, 4)) for n views the camera sees whole."""
    rng = np.random.default_rng(seed)
    T_cb = random_board_poses(BOARD, SyntheticCamera(K, DIST, (640, 480)), n, rng, distance=(0.2, 0.35))
    T_tm = T_TRACKER_BOARD @ g.invert_transform(T_cb) @ g.invert_transform(X_TRUE)
    return T_tm, T_cb


def exact_detections(T_cb, sigma_px, seed):
    rng = np.random.default_rng(seed)
    obj = BOARD.object_points()
    dets = []
    for i, T in enumerate(T_cb):
        px, _ = project_points(CAMERA, T, obj)
        dets.append(Detection(f"f{i}", (640, 480), px + rng.normal(0, sigma_px, px.shape), np.arange(len(obj)), obj))
    return dets


def test_true_x_gives_the_corner_noise():
    T_tm, T_cb = rig(20, seed=1)
    sigma = 0.25
    res = reprojection_errors(CAMERA, X_TRUE, T_TRACKER_BOARD, T_tm, exact_detections(T_cb, sigma, 2))
    # 2-D isotropic noise: RMS of the error magnitude is σ√2
    assert res.stats()["rms_px"] == pytest.approx(sigma * np.sqrt(2), rel=0.05)
    depth = np.array([g.transform_points(T, BOARD.object_points())[:, 2].mean() for T in T_cb])
    assert np.allclose(res.per_frame_mm / res.per_frame_px, depth / 1100.0 * 1e3, rtol=0.05)


def test_perturbed_x_grows_as_the_projected_perturbation():
    T_tm, T_cb = rig(20, seed=3)
    sigma = 0.2
    dets = exact_detections(T_cb, sigma, 4)
    delta = np.array([0.0008, -0.0005, 0.0003, np.deg2rad(0.15), 0.0, np.deg2rad(-0.1)])
    X_bad = g.perturb(X_TRUE, delta)
    res = reprojection_errors(CAMERA, X_bad, T_TRACKER_BOARD, T_tm, dets)
    shift2 = []
    for P, T in zip(T_tm, T_cb):
        T_bad = g.invert_transform(X_bad) @ g.invert_transform(P) @ T_TRACKER_BOARD
        a, _ = project_points(CAMERA, T, BOARD.object_points())
        b, _ = project_points(CAMERA, T_bad, BOARD.object_points())
        shift2.append(np.sum((a - b) ** 2, axis=1))
    predicted = np.sqrt(2 * sigma ** 2 + np.mean(np.concatenate(shift2)))
    assert res.stats()["rms_px"] == pytest.approx(predicted, rel=0.05)
    assert res.stats()["rms_px"] > 3 * sigma * np.sqrt(2)


def test_missing_frames_and_bad_chain():
    T_tm, T_cb = rig(4, seed=5)
    dets = exact_detections(T_cb, 0.1, 6)
    T_tm[1] = np.nan                        # no pose paired with this frame
    dets[2] = Detection("f2", (640, 480))   # board not found
    res = reprojection_errors(CAMERA, X_TRUE, T_TRACKER_BOARD, T_tm, dets)
    assert res.n_frames == 2 and np.isnan(res.per_frame_px[[1, 2]]).all()
    flipped = X_TRUE @ g.make_transform(g.so3_exp([np.pi, 0, 0]))
    with pytest.raises(AnalysisError, match="behind the camera"):
        reprojection_errors(CAMERA, flipped, T_TRACKER_BOARD, T_tm, dets)
    with pytest.raises(AnalysisError, match="no frame"):
        reprojection_errors(CAMERA, X_TRUE, T_TRACKER_BOARD, np.full((4, 4, 4), np.nan), dets)


def test_files_and_cli_compare_two_x(tmp_path, capsys):
    T_tm, T_cb = rig(6, seed=7)
    rng = np.random.default_rng(8)
    frames = tmp_path / "frames"
    frames.mkdir()
    rows = ["file,frame_time"]
    times = 100.0 + np.arange(6) / 30
    for i, T in enumerate(T_cb):
        img = render_board_view(BOARD, K, DIST, T, (640, 480), blur_px=0.7, noise_sigma=1.0, rng=rng)
        cv2.imwrite(str(frames / f"f{i}.png"), img)
        rows.append(f"frames/f{i}.png,{float(times[i])!r}")
    (tmp_path / "frames.csv").write_text("\n".join(rows) + "\n")
    keep = np.arange(6) != 4                # frame 4 was not paired
    write_tum(tmp_path / "paired.tum", times[keep], T_tm[keep])
    write_camera_yaml(tmp_path / "camera.yaml", CAMERA)
    write_board_yaml(tmp_path / "board.yaml", BOARD)
    write_transform_yaml(tmp_path / "T_tracker_board.yaml", TransformRecord(T_TRACKER_BOARD, "tracker", "board"))
    write_transform_yaml(tmp_path / "X_true.yaml", TransformRecord(X_TRUE, "marker", "cam"))
    write_transform_yaml(tmp_path / "X_off.yaml", TransformRecord(g.perturb(X_TRUE, [0.001, 0, 0, 0, 0.002, 0]),
                                                                  "marker", "cam"))
    args = ["--camera", tmp_path / "camera.yaml", "--board", tmp_path / "board.yaml", "--target",
            tmp_path / "T_tracker_board.yaml", "--poses", tmp_path / "paired.tum", "--frames", tmp_path / "frames.csv"]
    assert main(["analyze", "reprojection", str(tmp_path / "X_true.yaml"), str(tmp_path / "X_off.yaml"),
                 *map(str, args), "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "| X_true.yaml | 5 |" in out and "| X_off.yaml | 5 |" in out
    true, off = evaluate_reprojection(*[tmp_path / n for n in ("camera.yaml", "board.yaml")],
                                      [tmp_path / "X_true.yaml", tmp_path / "X_off.yaml"],
                                      tmp_path / "T_tracker_board.yaml", tmp_path / "paired.tum",
                                      tmp_path / "frames.csv", tmp_path / "out2", progress=False)
    assert true.stats()["rms_px"] < 0.15 and off.stats()["rms_px"] > 5 * true.stats()["rms_px"]
    for name in ("reprojection.md", "reprojection.json", "per_frame.csv", "reprojection.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    assert len(list((tmp_path / "out" / "overlays").glob("*.png"))) == 5
    (tmp_path / "frames.csv").write_text("name,frame_time\nf0.png,1.0\n")
    assert main(["analyze", "reprojection", str(tmp_path / "X_true.yaml"), *map(str, args),
                 "--out", str(tmp_path / "bad")]) == 2
    assert "missing column file" in capsys.readouterr().err


def test_board_poses_by_pnp(tmp_path, capsys):
    from pipelines.camera.pnp import board_pose
    from pipelines.io import read_tum
    T_tm, T_cb = rig(5, seed=11)
    rng = np.random.default_rng(12)
    (tmp_path / "f").mkdir()
    for i, T in enumerate(T_cb):
        cv2.imwrite(str(tmp_path / "f" / f"{i:02d}.png"),
                    render_board_view(BOARD, K, DIST, T, (640, 480), blur_px=0.7, noise_sigma=1.0, rng=rng))
    cv2.imwrite(str(tmp_path / "f" / "05.png"), np.full((480, 640), 128, np.uint8))      # no board
    write_camera_yaml(tmp_path / "camera.yaml", CAMERA)
    write_board_yaml(tmp_path / "board.yaml", BOARD)
    assert main(["video", "board-poses", str(tmp_path / "f"), "--camera", str(tmp_path / "camera.yaml"), "--board",
                 str(tmp_path / "board.yaml"), "--fps", "10", "-o", str(tmp_path / "video.tum")]) == 0
    out, err = capsys.readouterr()
    assert "warning: 05.png: board not found" in err
    # a folder's first image is at one frame period, never at 0 s (the TUM "not visible" stamp): none lost
    assert "5 of 6 frames" in out and "skipped 05.png" in out and "00.png" not in out
    traj = read_tum(tmp_path / "video.tum")
    assert np.allclose(traj.times, np.arange(1, 6) / 10)
    dt, dr = g.pose_error(traj.T, T_cb)
    assert dt.max() < 2e-4 and np.rad2deg(dr).max() < 0.1
    assert main(["video", "board-poses", str(tmp_path / "f"), "--camera", str(tmp_path / "camera.yaml"), "--board",
                 str(tmp_path / "board.yaml"), "--fps", "10", "--start-time", "100", "-o", str(tmp_path / "v2.tum")]) == 0
    assert np.allclose(read_tum(tmp_path / "v2.tum").times, 100 + np.arange(5) / 10)
    with pytest.raises(Exception, match="at least 6 corners"):
        board_pose(np.zeros((4, 2)), np.zeros((4, 3)), CAMERA)


@pytest.mark.parametrize("bad, fragment", [
    ("frames/none.png", "no such image file"),                 # missing
    ("/etc/passwd", "not a readable image"),                    # outside the folder, not an image
    ("../../x.png", "no such image file"),
    ("frames\\f1.png", "a Windows path? use / as the separator"),
    ("corrupt", "not a readable image"),                        # the file is there but damaged
    ("empty", "not a readable image"),                          # 0 bytes
])
def test_a_listed_frame_that_cannot_be_read_is_an_input_error(tmp_path, capsys, bad, fragment):
    T_tm, T_cb = rig(4, seed=21)
    rng = np.random.default_rng(22)
    (tmp_path / "frames").mkdir()
    times = 10.0 + np.arange(4) / 30
    for i, T in enumerate(T_cb):
        cv2.imwrite(str(tmp_path / "frames" / f"f{i}.png"),
                    render_board_view(BOARD, K, DIST, T, (640, 480), blur_px=0.7, noise_sigma=1.0, rng=rng))
    names = [f"frames/f{i}.png" for i in range(4)]
    if bad == "corrupt":
        (tmp_path / "frames" / "f1.png").write_bytes((tmp_path / "frames" / "f1.png").read_bytes()[:200])
    elif bad == "empty":
        (tmp_path / "frames" / "f1.png").write_bytes(b"")
    else:
        names[1] = bad
    (tmp_path / "frames.csv").write_text("file,frame_time\n" + "".join(f"{n},{float(t)!r}\n" for n, t in zip(names, times)))
    write_tum(tmp_path / "paired.tum", times, T_tm)
    write_camera_yaml(tmp_path / "camera.yaml", CAMERA)
    write_board_yaml(tmp_path / "board.yaml", BOARD)
    write_transform_yaml(tmp_path / "T_tb.yaml", TransformRecord(T_TRACKER_BOARD, "tracker", "board"))
    write_transform_yaml(tmp_path / "X.yaml", TransformRecord(X_TRUE, "marker", "cam"))
    out = tmp_path / "out"
    assert main(["analyze", "reprojection", str(tmp_path / "X.yaml"), "--camera", str(tmp_path / "camera.yaml"),
                 "--board", str(tmp_path / "board.yaml"), "--target", str(tmp_path / "T_tb.yaml"), "--poses",
                 str(tmp_path / "paired.tum"), "--frames", str(tmp_path / "frames.csv"), "--out", str(out)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip() and not ln.startswith("detect:")]
    assert len(err) == 1, err                   # (the progress bar aside) one line, no warning before it
    assert f"{tmp_path / 'frames.csv'}:3: frame image cannot be read" in err[0] and fragment in err[0], err
    assert not out.exists()


def test_board_poses_name_the_frame_when_pnp_fails(tmp_path, capsys):
    from pipelines.camera.pnp import board_poses
    from pipelines.camera.sources import View
    from pipelines.errors import CameraError
    _, T_cb = rig(2, seed=31)
    rng = np.random.default_rng(32)
    views = [View(name=f"f{i}.png", image=render_board_view(BOARD, K, DIST, T, (640, 480), rng=rng))
             for i, T in enumerate(T_cb)]
    absurd = CameraModel(K, np.array([1e300, 0, 0, 0, 0.0]), 640, 480)     # in memory: no reader refused it
    with pytest.raises(CameraError, match=r"no board pose in any of 2 frames \(first: f0\.png: PnP gave a non-finite "
                                          r"pose"):
        board_poses(views, [1.0, 2.0], BOARD, absurd, progress=False)
    # from a file, the camera YAML reader refuses it first, naming the file and the key
    for i, v in enumerate(views):
        cv2.imwrite(str(tmp_path / f"{i:02d}.png"), v.image)
    write_board_yaml(tmp_path / "board.yaml", BOARD)
    write_camera_yaml(tmp_path / "camera.yaml", CAMERA)
    text = (tmp_path / "camera.yaml").read_text()
    (tmp_path / "camera.yaml").write_text(text.replace("data: [-0.12,", "data: [1.0e+300,", 1))
    assert main(["video", "board-poses", str(tmp_path), "--camera", str(tmp_path / "camera.yaml"), "--board",
                 str(tmp_path / "board.yaml"), "-o", str(tmp_path / "v.tum")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "camera.yaml:" in err[0] and "distortion_coefficients: k1 = 1e+300 is absurd" in err[0], err
    assert not (tmp_path / "v.tum").exists()
