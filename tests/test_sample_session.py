"""The synthetic rig session (pipelines.samples.rig_session): deterministic, and its ground
truth agrees with its data (images, bags, TUM files) to the noise it claims."""

import os

import numpy as np
import pytest
import yaml

from pipelines import geometry as g
from pipelines.io import read_points, read_transform_yaml, read_tum

from conftest import REPO

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")   # before anything imports OpenGL
cv2 = pytest.importorskip("cv2")
pytest.importorskip("rosbags")
pytest.importorskip("pyrender")
pytest.importorskip("trimesh")

SEQUENCES = ("calibration", "handeye", "pivot_pointer", "pivot_drill", "digitization", "drilling", "surface")
TOOLS = ("Pointer", "Drill", "Phantom", "Microscope")


def load_script():
    from pipelines.samples import rig_session
    return rig_session


@pytest.fixture(scope="module")
def mss():
    return load_script()


@pytest.fixture(scope="module")
def session(mss, tmp_path_factory):
    """A quick session (generated once for the module) and its ground truth."""
    out = mss.generate(tmp_path_factory.mktemp("sample") / "session", quick=True, progress=False)
    return out, yaml.safe_load((out / "ground_truth.yaml").read_text())


def board_corners(K, dist, T_cam_board, board):
    return cv2.projectPoints(board.object_points(), cv2.Rodrigues(T_cam_board[:3, :3])[0], T_cam_board[:3, 3], K,
                             dist)[0].reshape(-1, 2)


def detect(gray):
    ok, c = cv2.findChessboardCorners(gray, (9, 6))
    assert ok, "chessboard not found"
    c = cv2.cornerSubPix(gray, c, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4))
    return c.reshape(-1, 2)


def same_order(found, truth):
    """Detected corners in the order of ``truth`` (OpenCV may report the grid reversed)."""
    return found if np.linalg.norm(found[0] - truth[0]) < np.linalg.norm(found[0] - truth[-1]) else found[::-1]


def test_generation_is_deterministic(mss, session, tmp_path, capsys):
    out, _ = session
    assert mss.main(["--out", str(tmp_path / "again"), "--quick", "--no-progress"]) == 0
    printed = capsys.readouterr().out.split()
    assert printed[0] == str(tmp_path / "again")
    assert printed[-1] == mss.content_hash(out) == mss.content_hash(tmp_path / "again")
    assert not (tmp_path / "again.partial").exists()
    for rel in ("ground_truth.yaml", "board.yaml", "meshes/drill.stl", "meshes/phantom.stl", "meshes/pointer.stl",
                "cad/drill_marker_to_mesh.yaml", "cad/drill_keypoints.yaml", "cad/phantom_landmarks.csv",
                *(f"{s}.bag" for s in SEQUENCES), "calibration/frames.csv", "drilling/right/000000.png",
                "digitization/landmarks.csv", "digitization/surface.csv",
                "ground_truth/drilling_left_drill.tum", "ground_truth/drilling_tracker_Drill.tum",
                "surface/left/000001.png", "surface/Microscope.tum", "ground_truth/surface_depth_left.npy"):
        assert (out / rel).is_file(), rel
    # another seed changes the data
    assert mss.generator_hash(8) != mss.generator_hash(7)


def test_calibration_corners_match_ground_truth(session):
    from pipelines.camera.board import read_board_yaml
    from pipelines.video.sources import read_frames_csv
    out, gt = session
    board = read_board_yaml(out / "board.yaml")
    files, times = read_frames_csv(out / "calibration" / "frames.csv")
    T_right_left = g.invert_transform(np.array(gt["T_left_right"]))
    left = read_tum(out / "ground_truth" / "calibration_left_board.tum")
    assert np.array_equal(left.times, times)
    assert np.allclose(left.T, np.array(gt["sequences"]["calibration"]["T_left_board"]), atol=1e-12)
    for k in (0, len(files) - 1):
        for cam, T in (("left", left.T[k]), ("right", T_right_left @ left.T[k])):
            c = gt["cameras"][cam]
            truth = board_corners(np.array(c["K"]), np.array(c["dist"]), T, board)
            gray = cv2.imread(str(files[k]).replace("/left/", f"/{cam}/"), cv2.IMREAD_GRAYSCALE)
            err = np.linalg.norm(same_order(detect(gray), truth) - truth, axis=1)
            assert err.max() < 0.3, (cam, k, err.max())
    # the stations tilt the board by 15–50° from facing the left camera (board z = camera z when facing)
    tilt = np.degrees(np.arccos(np.clip(left.T[:, 2, 2], -1.0, 1.0)))
    assert tilt.min() >= 15.0 - 1e-9 and tilt.max() <= 50.0 + 1e-9, tilt


def test_bag_tracker_samples_equal_tum_and_truth(session):
    from pipelines.bag import read_poses
    out, gt = session
    rec = gt["tracker_noise"]
    for seq in SEQUENCES:
        tools = gt["sequences"][seq]["tools"]
        for tool in TOOLS:
            poses = read_poses(out / f"{seq}.bag", f"/atracsys/{tool}/measured_cp")
            entry = tools[tool]
            assert poses.n_hidden == entry["n_hidden"] and poses.n_messages == entry["n_samples"]
            if entry["state"] == "absent":
                assert len(poses) == 0
                continue
            assert entry["state"] != "moving" or entry["hidden_intervals"], (seq, tool)
            assert poses.frame_id == "tracker"
            tum = read_tum(out / entry["measured"])
            assert np.array_equal(tum.times, poses.times)
            assert np.abs(tum.T - poses.T).max() < 1e-12
            truth = read_tum(out / entry["truth"])
            i = np.searchsorted(truth.times, poses.times)
            assert np.array_equal(truth.times[i], poses.times)
            d = g.pose_delta(poses.T, truth.T[i])
            # the noise is what ground_truth.yaml says (per axis, within the spread of the estimate)
            assert np.std(d[:, :3]) == pytest.approx(rec["translation_sigma_m_per_axis"], rel=0.15)
            assert np.std(d[:, 3:]) == pytest.approx(rec["rotation_sigma_rad_per_axis"], rel=0.15)


def test_hidden_samples_are_stamp_zero_with_the_last_pose(session):
    from rosbags.rosbag1 import Reader
    from rosbags.typesys import Stores, get_typestore
    out, gt = session
    ts = get_typestore(Stores.ROS1_NOETIC)
    with Reader(out / "drilling.bag") as reader:
        conns = [c for c in reader.connections if c.topic == "/atracsys/Drill/measured_cp"]
        msgs = [ts.deserialize_ros1(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]
    stamps = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs])
    pos = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in msgs])
    hidden = stamps == 0
    assert hidden.sum() == gt["sequences"]["drilling"]["tools"]["Drill"]["n_hidden"] > 0
    first = np.flatnonzero(hidden & (np.arange(len(msgs)) > 0) & ~np.roll(hidden, 1))[0]
    assert np.array_equal(pos[first], pos[first - 1])
    assert [m.header.seq for m in msgs] == list(range(len(msgs)))
    # the planned intervals hold only hidden samples
    for t0, t1 in gt["sequences"]["drilling"]["tools"]["Drill"]["hidden_intervals"]:
        truth = read_tum(out / "ground_truth" / "drilling_tracker_Drill.tum")
        inside = (truth.times >= t0) & (truth.times <= t1)
        assert inside.sum() >= 2 and hidden[inside].all()


def test_pointer_pivot_fixed_point_within_noise(session):
    from pipelines.calibration.pivot import pivot_calibration
    out, gt = session
    tum = read_tum(out / "pivot_pointer" / "Pointer.tum")
    tip = np.array(gt["pointer_tip"])
    pivot = np.array(gt["sequences"]["pivot_pointer"]["pivot_point_tracker"])
    r = np.linalg.norm(g.transform_points(tum.T, np.broadcast_to(tip, (len(tum), 3))) - pivot, axis=1)
    # tip error ≈ σt ⊕ σr·|tip| per axis: 0.03 mm ⊕ 0.04 mm, about 0.09 mm RMS in 3-D
    sigma = np.hypot(gt["tracker_noise"]["translation_sigma_m_per_axis"],
                     gt["tracker_noise"]["rotation_sigma_rad_per_axis"] * np.linalg.norm(tip))
    assert np.sqrt(np.mean(r ** 2)) == pytest.approx(np.sqrt(3) * sigma, rel=0.2)
    fit = pivot_calibration(tum.T)
    assert np.linalg.norm(fit.tip_offset - tip) < 1e-4 and np.linalg.norm(fit.pivot_point - pivot) < 1e-4


def test_drill_pivot_and_cad_agree(session):
    out, gt = session
    cad = read_transform_yaml(out / "cad" / "drill_marker_to_mesh.yaml")
    assert (cad.parent, cad.child) == ("drill_marker", "drill")
    assert np.allclose(cad.matrix, np.array(gt["T_drillmarker_drill"]), atol=1e-12)
    tip_mesh = yaml.safe_load((out / "cad" / "drill_keypoints.yaml").read_text())["tip"]
    tip = g.transform_points(cad.matrix, tip_mesh)
    assert np.allclose(tip, gt["drill_tip_marker"], atol=1e-12)
    tum = read_tum(out / "pivot_drill" / "Drill.tum")
    pts = g.transform_points(tum.T, np.broadcast_to(tip, (len(tum), 3)))
    assert np.linalg.norm(pts - gt["sequences"]["pivot_drill"]["pivot_point_tracker"], axis=1).max() < 4e-4


def test_frame_stamp_plus_offset_is_the_true_pose_time(session):
    out, gt = session
    frames = read_tum(out / "ground_truth" / "drilling_left_drill.tum")
    drill = read_tum(out / "ground_truth" / "drilling_tracker_Drill.tum")
    mscope = read_tum(out / "ground_truth" / "drilling_tracker_Microscope.tum")
    X, T_dm_d = np.array(gt["X_microscope_marker_left"]), np.array(gt["T_drillmarker_drill"])
    errors = {}
    for offset in (gt["offset_s"], 0.0):
        t = frames.times + offset
        pred = g.invert_transform(g.interpolate_poses(mscope.times, mscope.T, t) @ X) \
            @ g.interpolate_poses(drill.times, drill.T, t) @ T_dm_d
        errors[offset] = g.pose_error(pred, frames.T)[0].max()
    assert errors[gt["offset_s"]] < 2e-5          # 100 Hz interpolation of a smooth motion
    assert errors[0.0] > 2e-4                     # without the offset: the drill is elsewhere
    from pipelines.video.sources import read_frames_csv
    _, times = read_frames_csv(out / "drilling" / "frames.csv")
    assert np.array_equal(times, frames.times)


def test_bag_images_equal_folders_and_pair_stamps(session):
    from pipelines.bag import iter_images
    from pipelines.video.sources import read_frames_csv
    out, gt = session
    for seq in ("calibration", "handeye", "drilling"):
        files, times = read_frames_csv(out / seq / "frames.csv")
        assert len(files) == gt["sequences"][seq]["frames"]["count"]
        for cam in ("left", "right"):
            msgs = list(iter_images(out / f"{seq}.bag", f"/microscope/{cam}/image_raw/compressed"))
            assert np.array_equal([m.t for m in msgs], times)
            assert {m.encoding for m in msgs} == {"png"} and {m.frame_id for m in msgs} == {f"microscope_{cam}"}
            for m, f in zip(msgs[:2], files):
                img = cv2.imread(str(f).replace("/left/", f"/{cam}/"), cv2.IMREAD_UNCHANGED)
                assert img.shape == (480, 640, 3) and np.array_equal(m.image, img)


def test_handeye_frames_comb_and_deinterlace_to_the_first_field(session):
    from pipelines.camera.board import read_board_yaml
    from pipelines.video.deinterlace import COMB_THRESHOLD, comb_ratio, deinterlace
    from pipelines.video.sources import read_frames_csv
    out, gt = session
    board = read_board_yaml(out / "board.yaml")
    files, _ = read_frames_csv(out / "handeye" / "frames.csv")
    truth = read_tum(out / "ground_truth" / "handeye_left_board.tum")
    fields = read_tum(out / "ground_truth" / "handeye_left_board_fields.tum")
    assert np.allclose(fields.T[0::2], truth.T) and np.allclose(fields.times[1::2] - fields.times[0::2], 1 / 60, atol=1e-6)
    c = gt["cameras"]["left"]
    images = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    ratios = [comb_ratio(img) for img in images]
    k = int(np.argmax(ratios))
    img = images[k]
    assert ratios[k] > COMB_THRESHOLD
    still = cv2.imread(str(out / "calibration" / "left" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    assert comb_ratio(still) < 1.0
    expected = board_corners(np.array(c["K"]), np.array(c["dist"]), truth.T[k], board)
    err = np.linalg.norm(same_order(detect(deinterlace(img, "top")), expected) - expected, axis=1)
    assert np.median(err) < 0.25 and err.max() < 0.8


def mesh_height(o3d, mesh):
    """height(p (N, 3) m) → (N,) m: the top of ``mesh`` (trimesh, mm) under each (x, y), by a ray
    cast straight down (float32: about 1e-6 m)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((mesh.vertices * 1e-3).astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))

    def height(p):
        rays = np.hstack([p[:, :2], np.full((len(p), 1), 0.1), np.tile([0.0, 0.0, -1.0], (len(p), 1))])
        return 0.1 - scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    return height


def measured_tips(out, gt):
    """(times (N,), tips (N, 3) m in the phantom marker frame) of the measured digitisation
    (Pointer and Phantom TUMs, samples visible in both), with the true pointer tip."""
    pointer, phantom = read_tum(out / "digitization" / "Pointer.tum"), read_tum(out / "digitization" / "Phantom.tum")
    both, ip, jp = np.intersect1d(pointer.times, phantom.times, return_indices=True)
    tips = g.transform_points(g.invert_transform(phantom.T[jp]) @ pointer.T[ip],
                              np.broadcast_to(gt["pointer_tip"], (len(both), 3)))
    return both, tips


def true_tip_table(out):
    """(t (N,), tips (N, 3) m phantom frame, phase (N,) str) of ground_truth/digitization_tip_phantom.csv."""
    import csv
    lines = [ln for ln in (out / "ground_truth" / "digitization_tip_phantom.csv").read_text().splitlines()
             if not ln.startswith("#")]
    rows = list(csv.DictReader(lines))
    return (np.array([float(r["t"]) for r in rows]), np.array([[float(r[c]) for c in "xyz"] for r in rows]),
            np.array([r["phase"] for r in rows]))


def test_digitized_tips_lie_on_the_phantom(session):
    """Inside surface.csv's span the measured tips scatter about the mesh; the true tips are on it
    there and while resting on a landmark, and above it (never on it) in between."""
    o3d = pytest.importorskip("open3d")
    import trimesh

    from pipelines.registration.digitize import read_windows
    out, gt = session
    mesh = trimesh.load(out / "meshes" / "phantom.stl")
    assert mesh.is_watertight
    height = mesh_height(o3d, mesh)
    [(_, t0, t1)] = read_windows(out / "digitization" / "surface.csv")
    seq = gt["sequences"]["digitization"]
    assert [t0, t1] == seq["surface_span"] and t1 == seq["tracker_end"]
    rests = [v["rest"] for v in gt["digitization_landmarks"].values()]
    assert rests[-1][1] < t0                              # the landmark touches come first, apart
    times, tips_pm = measured_tips(out, gt)
    T_p_pm = g.invert_transform(np.array(gt["T_phantommarker_phantom"]))
    on = (times >= t0) & (times <= t1)
    assert on.sum() >= 250
    tips = g.transform_points(T_p_pm, tips_pm[on])
    gap = tips[:, 2] - height(tips)
    assert np.abs(np.mean(gap)) < 2e-5 and np.sqrt(np.mean(gap ** 2)) < 8e-5
    t, true_tips, phase = true_tip_table(out)
    resting = np.any([(t >= a) & (t <= b) for a, b in rests], axis=0)
    surface = (t >= t0) & (t <= t1)
    assert np.array_equal(phase == "surface", surface)
    assert np.array_equal(np.isin(phase, list(gt["digitization_landmarks"])), resting)
    clearance = true_tips[:, 2] - height(true_tips)
    assert np.abs(clearance[resting | surface]).max() < 2e-6          # float32 ray casting
    transit = ~(resting | surface)
    assert transit.sum() > 300 and clearance[transit].min() > 1e-4 and clearance[transit].max() > 5e-3


def test_landmark_windows_hold_resting_samples(session):
    """landmarks.csv: one window per landmark of cad/phantom_landmarks.csv, in its order, inside the
    rest; every sample in it has the true tip on the landmark (the pointer turning a little), and
    the mean measured tip over it is within 0.05 mm of the true landmark (phantom marker frame)."""
    import csv

    from pipelines.registration.digitize import read_windows
    out, gt = session
    lms = gt["digitization_landmarks"]
    wins = read_windows(out / "digitization" / "landmarks.csv")
    cad = out / "cad" / "phantom_landmarks.csv"
    names = [r["name"] for r in csv.DictReader(ln for ln in cad.read_text().splitlines() if not ln.startswith("#"))]
    assert [w[0] for w in wins] == names == list(lms) and len(names) == 6
    T_pm_p = np.array(gt["T_phantommarker_phantom"])
    assert np.allclose(g.transform_points(T_pm_p, read_points(cad)), [lms[n]["tip_phantom_marker"] for n in names],
                       atol=1e-12)
    pointer = read_tum(out / "ground_truth" / "digitization_tracker_Pointer.tum")
    phantom = read_tum(out / "ground_truth" / "digitization_tracker_Phantom.tum")
    assert np.array_equal(pointer.times, phantom.times)
    true_pm = g.transform_points(g.invert_transform(phantom.T) @ pointer.T,
                                 np.broadcast_to(gt["pointer_tip"], (len(pointer), 3)))
    times, tips = measured_tips(out, gt)
    for name, t0, t1 in wins:
        truth = np.array(lms[name]["tip_phantom_marker"])
        rest = lms[name]["rest"]
        assert [t0, t1] == lms[name]["window"] and rest[0] < t0 < t1 < rest[1]
        inside = (pointer.times >= t0) & (pointer.times <= t1)
        assert inside.sum() >= 29
        assert np.linalg.norm(true_pm[inside] - truth, axis=1).max() < 1e-9, name
        R = pointer.T[inside, :3, :3]
        turn = np.degrees(np.linalg.norm(g.so3_log(R[0].T @ R[-1])))
        assert 0.3 < turn < 5.0, (name, turn)
        m = (times >= t0) & (times <= t1)
        assert m.sum() == lms[name]["n_paired_in_window"] >= 15
        assert np.linalg.norm(tips[m].mean(axis=0) - truth) < 5e-5, name
    # just outside a rest the tip has left the landmark
    for name in names:
        a, b = lms[name]["rest"]
        near = ((pointer.times > b) & (pointer.times < b + 0.05)) | ((pointer.times < a) & (pointer.times > a - 0.05))
        assert np.linalg.norm(true_pm[near] - np.array(lms[name]["tip_phantom_marker"]), axis=1).min() > 1e-5


def test_drilling_images_put_the_drill_where_the_truth_says(mss, session):
    """The renderer's drill coverage (on black, unlit) against 4×4 rays per pixel cast at the
    same distorted field-pixel positions through the STL: centroids within 0.1 px."""
    o3d = pytest.importorskip("open3d")
    import pyrender
    import trimesh

    from pipelines.camera.synthetic import _sample_rays
    scene_mod, imaging, _ = mss._helpers()
    out, _ = session
    grid = scene_mod.phantom_grid()
    rng = np.random.default_rng(0)
    renderer = imaging.DrillingRenderer(imaging.phantom_parts(grid), imaging.drill_parts(scene_mod.drill_profile_mm(), 64),
                                        imaging.bone_texture(rng), imaging.drape_texture(rng), scene_mod.CAMERAS)
    mesh = trimesh.load(out / "meshes" / "drill.stl")
    rays_scene = o3d.t.geometry.RaycastingScene()
    rays_scene.add_triangles(o3d.core.Tensor((mesh.vertices * 1e-3).astype(np.float32)),
                             o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    T = read_tum(out / "ground_truth" / "drilling_left_drill.tum").T[1]
    cam = scene_mod.LEFT
    try:
        for p in renderer.drill.mesh.primitives:
            p.material.baseColorFactor = np.ones(4)
        for parity in (0, 1):
            renderer.render_field("left", parity, np.eye(4), T, np.eye(4), np.eye(4), only={"drill"})
            rgb = renderer.renderer.render(renderer.scene, flags=pyrender.RenderFlags.FLAT)[0]
            view = renderer.views["left", parity]
            cover = cv2.remap(rgb[..., 0].astype(np.float32) / 255, view["map_x"], view["map_y"], cv2.INTER_LINEAR)
            Kf = scene_mod.field_camera_matrix(cam.K, parity)
            n = _sample_rays(Kf.tobytes(), cam.dist.tobytes(), (640, 240), 4).reshape(-1, 2).astype(np.float64)
            d = np.column_stack([n, np.ones(len(n))]) @ T[:3, :3]
            rays = np.hstack([np.broadcast_to(-T[:3, :3].T @ T[:3, 3], d.shape), d]).astype(np.float32)
            hit = np.isfinite(rays_scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()).astype(np.float32)
            exact = cv2.resize(hit.reshape(960, 2560), (640, 240), interpolation=cv2.INTER_AREA)
            tip = cv2.projectPoints(g.transform_points(T, [0.0, 0.0, 0.15])[None], np.zeros(3), np.zeros(3), Kf,
                                    cam.dist)[0].ravel().astype(int)
            roi = (slice(tip[1] - 12, tip[1] + 12), slice(tip[0] - 25, tip[0] + 25))   # around the bur
            v, u = np.mgrid[roi]
            a, b = cover[roi], exact[roi]
            assert a.sum() == pytest.approx(b.sum(), rel=0.02)
            shift = [(a * u).sum() / a.sum() - (b * u).sum() / b.sum(), (a * v).sum() / a.sum() - (b * v).sum() / b.sum()]
            assert np.abs(shift).max() < 0.1, shift
    finally:
        renderer.close()


def test_ensure_sample_session_regenerates_only_when_stale(mss, tmp_path, monkeypatch):
    calls = []

    def fake_generate(out_dir, seed=7, quick=False, progress=True):
        calls.append((out_dir, seed, quick))
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / mss.HASH_FILE).write_text(mss.generator_hash(seed) + "\n")
        return out_dir

    monkeypatch.setattr(mss, "generate", fake_generate)
    cache = tmp_path / "cache" / "sample_session"
    assert mss.ensure_sample_session(cache) == cache and len(calls) == 1 and calls[0][2] is False
    assert mss.ensure_sample_session(cache) == cache and len(calls) == 1
    (cache / mss.HASH_FILE).write_text("stale\n")
    mss.ensure_sample_session(cache)
    assert len(calls) == 2


def test_generate_replaces_an_old_folder_atomically(mss, tmp_path, monkeypatch):
    out = tmp_path / "s"
    out.mkdir()
    (out / "old.txt").write_text("old")
    (tmp_path / "s.partial").mkdir()                # left over from an interrupted run
    monkeypatch.setattr(mss, "_build", lambda d, seed, quick, progress: (d / "new.txt").write_text("new"))
    assert mss.generate(out) == out
    assert sorted(p.name for p in out.iterdir()) == ["new.txt"]
    assert not (tmp_path / "s.partial").exists() and not (tmp_path / "s.old").exists()

    def broken(d, seed, quick, progress):
        (d / "half.txt").write_text("x")
        raise RuntimeError("boom")

    monkeypatch.setattr(mss, "_build", broken)
    with pytest.raises(RuntimeError):
        mss.generate(out)
    assert sorted(p.name for p in out.iterdir()) == ["new.txt"] and not (tmp_path / "s.partial").exists()


def test_the_checkout_script_runs_the_packaged_generator():
    import subprocess
    import sys
    p = subprocess.run([sys.executable, str(REPO / "datasets" / "make_sample_session.py"), "--help"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "--quick" in p.stdout and "synthetic rig session" in p.stdout


def test_the_cache_folder_follows_the_environment(mss, tmp_path, monkeypatch):
    monkeypatch.setenv("AMBFPP_CACHE", str(tmp_path / "c"))
    assert mss.cache_root() == tmp_path / "c"
    monkeypatch.delenv("AMBFPP_CACHE")
    assert mss.cache_root() == REPO / "datasets" / ".cache"          # a checkout
    monkeypatch.setattr(mss, "_ROOT", tmp_path / "site-packages")    # an installed package
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert mss.cache_root() == tmp_path / "xdg" / "ambfpp"


def test_the_surface_view_depth_lies_on_the_phantom_and_matches_the_images(session):
    """Every phantom pixel of the still view's depth, back-projected through the true (distorted)
    left camera, lies on the phantom mesh at T_left_phantom; the right camera's depth agrees through
    T_left_right; render_stereo_view at 250 mm gives the same depth; the images differ by noise only."""
    import open3d as o3d
    from pipelines.io import read_camera_yaml
    from pipelines.registration.phantom import load_mesh
    from pipelines.samples.surface_view import render_stereo_view
    out, gt = session
    seq = gt["sequences"]["surface"]
    assert seq["frames"]["count"] == 2 and len(list((out / "surface" / "left").glob("*.png"))) == 2
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(load_mesh(out / "meshes" / "phantom.stl", units="mm")))
    points = {}
    for cam in ("left", "right"):
        z = np.load(out / seq[f"depth_{cam}"])
        mask = cv2.imread(str(out / seq[f"phantom_mask_{cam}"]), cv2.IMREAD_GRAYSCALE) > 0
        assert 0.2 < mask.mean() < 0.6 and np.all(z[mask] > 0.2)
        m = read_camera_yaml(out / "ground_truth" / f"{cam}.yaml")
        v, u = np.nonzero(mask)
        pick = np.random.default_rng(0).choice(len(u), 3000, replace=False)
        uv = np.column_stack([u[pick], v[pick]]).astype(np.float64)
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), m.K, m.dist).reshape(-1, 2)
        zz = z[v[pick], u[pick]].astype(np.float64)
        P_cam = np.column_stack([xy * zz[:, None], zz])
        P_mesh = g.transform_points(g.invert_transform(np.array(seq[f"T_{cam}_phantom"])), P_cam)
        d = scene.compute_distance(o3d.core.Tensor(P_mesh.astype(np.float32))).numpy()
        assert np.median(d) < 2e-5 and np.percentile(d, 99) < 1e-4       # float32 depth at 0.25 m: ~15 nm steps
        points[cam] = P_cam
    # the left camera's phantom points, seen by the right camera, have the right depth map's depth
    m = read_camera_yaml(out / "ground_truth" / "right.yaml")
    P_r = g.transform_points(g.invert_transform(np.array(gt["T_left_right"])), points["left"])
    uv = np.rint(cv2.projectPoints(P_r, np.zeros(3), np.zeros(3), m.K, m.dist)[0].reshape(-1, 2)).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < m.width) & (uv[:, 1] >= 0) & (uv[:, 1] < m.height)
    z_r = np.load(out / seq["depth_right"])[uv[inside, 1], uv[inside, 0]]
    assert inside.mean() > 0.9 and np.median(np.abs(z_r - P_r[inside, 2])) < 1e-4
    view = render_stereo_view(0.25, noise=False)
    assert np.array_equal(view.depth_left, np.load(out / seq["depth_left"]))
    img = cv2.imread(str(out / "surface" / "left" / "000000.png")).astype(np.float64)
    assert np.abs(img - view.left[0]).mean() < 1.5                         # σ = 1 grey-level noise
