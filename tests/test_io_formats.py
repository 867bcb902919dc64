"""pipelines.io as one formats layer: every reader refuses bad input with one FileFormatError naming
the file and the line or key; every writer/reader pair round-trips; atomic_write honours the
umask and turns a full disk into one error with no file left."""

import errno
import os

import numpy as np
import pytest
import yaml

from pipelines import geometry as g
from pipelines import io
from pipelines.errors import FileFormatError
from pipelines.io import spec as sp

from conftest import random_transform

POSE = "0.1 0.2 0.3 0 0 0 1"


def tum_text(*stamps, pose=POSE):
    return "".join(f"{t} {pose}\n" for t in stamps)


def raises_at(fn, path, line, *fragments):
    """Call fn and check it raises FileFormatError ``path:line: ...`` holding every fragment."""
    with pytest.raises(FileFormatError) as e:
        fn()
    text = str(e.value)
    where = f"{path}:{line}: " if line is not None else f"{path}: "
    assert text.startswith(where), text
    assert "\n" not in text
    for f in fragments:
        assert f in text, text
    return e.value


# --------------------------------------------------------------------------- TUM and the stamp-0 rule
def test_stamp_zero_lines_are_hidden_whatever_their_pose(tmp_path):
    p = tmp_path / "drill.tum"
    p.write_text("# bridge recording\n0 0 0 0 0 0 0 0\n1.0 " + POSE + "\n0 nan 0 0 0 0 0 0\n1.1 " + POSE + "\n")
    traj = io.read_tum(p)
    assert traj.times.tolist() == [1.0, 1.1] and traj.n_hidden == 2 and traj.visible.all()
    kept = io.read_tum(p, keep_hidden=True)
    assert kept.times.tolist() == [0.0, 1.0, 0.0, 1.1] and kept.visible.tolist() == [False, True, False, True]
    assert np.array_equal(kept.T[0], np.eye(4)) and np.array_equal(kept.visible_only().T, traj.T)
    assert io.visible_mask([0.0, 2.0, -1.0]).tolist() == [False, True, True]


@pytest.mark.parametrize("stamps, line, message", [
    ((1.0, 1.2, 1.1), 3, "stamp 1.1 is before the stamp 1.2 of line 2"),
    ((1.0, 1.1, 1.1), 3, "stamp 1.1 repeats the stamp 1.1 of line 2"),
    ((1.0, 0, 1.1, 1.05), 4, "is before the stamp 1.1 of line 3"),      # a hidden line between does not count
])
def test_tum_stamps_must_increase(tmp_path, stamps, line, message):
    p = tmp_path / "t.tum"
    p.write_text(tum_text(*stamps))
    raises_at(lambda: io.read_tum(p), p, line, message, "strictly increasing")
    raises_at(lambda: io.read_tum(p, skip_invalid=True), p, line, message)   # order is not a line defect


@pytest.mark.parametrize("line, message", [
    ("1.5 1e7 0 0 0 0 0 1", "beyond 10000 m"),
    ("1.5 0 -2e300 0 0 0 0 1", "beyond"),
    ("1.5 0 0 inf 0 0 0 1", "expected a finite number"),
    ("nan " + POSE, "t: expected a finite number"),
])
def test_tum_refuses_absurd_numbers(tmp_path, line, message):
    p = tmp_path / "t.tum"
    p.write_text(tum_text(1.0) + line + "\n" + tum_text(2.0))
    raises_at(lambda: io.read_tum(p), p, 2, message)


def test_tum_round_trip_and_the_writer_refuses_what_the_reader_would(tmp_path, rng):
    T = np.array([random_transform(rng) for _ in range(4)])
    io.write_tum(tmp_path / "a.tum", [-1.0, 0.5, 1.5, 2.0], T)
    back = io.read_tum(tmp_path / "a.tum")
    assert back.times.tolist() == [-1.0, 0.5, 1.5, 2.0] and np.allclose(back.T, T, atol=1e-14)
    eye = np.stack([np.eye(4)] * 4)
    for times, what in (([1.0, 2.0, 2.0, 3.0], "does not come after"), ([1.0, 3.0, 2.0, 4.0], "does not come after"),
                        ([1.0, np.nan, 2.0, 3.0], "not finite"), ([0.0, 1.0, 2.0, 3.0], "pose 0 has time 0")):
        raises_at(lambda: io.write_tum(tmp_path / "b.tum", times, eye), tmp_path / "b.tum", None, what)
    far = np.stack([np.eye(4)] * 2)
    far[1, 0, 3] = 2e6
    raises_at(lambda: io.write_tum(tmp_path / "b.tum", [1.0, 2.0], far), tmp_path / "b.tum", None, "beyond")
    assert not (tmp_path / "b.tum").exists()


def test_pivot_and_hand_eye_use_the_one_stamp_zero_rule(tmp_path, rng):
    from pipelines.calibration.pivot import read_pivot_poses
    from pipelines.sync.streams import pair_poses_by_time, read_tracker_tum
    T = np.array([random_transform(rng) for _ in range(6)])
    stamps = [1.0, 0.0, 1.02, 1.03, 0.0, 1.05]          # the bridge's hidden samples keep a valid last pose
    p = tmp_path / "tool.tum"
    p.write_text("".join(f"{t} " + " ".join(repr(float(v)) for v in np.concatenate(g.transform_to_pose(Ti)))
                         + "\n" for t, Ti in zip(stamps, T)))
    visible = np.array(stamps) != 0
    pivot = read_pivot_poses(p)
    assert np.allclose(pivot.T, T[visible], atol=1e-12) and len(pivot.T) == 4
    tr = read_tracker_tum(p)
    pairing = pair_poses_by_time(tr.times, tr.T, tr.times, tr.T, 1e-3)
    assert len(pairing) == 4 and pairing.invisible_a == 2
    assert np.allclose(pairing.T_a, pivot.T, atol=1e-12)


# --------------------------------------------------------------------------- text files: binary, directory, encoding
READERS = {
    "tum": io.read_tum, "points": io.read_points, "pairs": io.read_point_pairs, "transform": io.read_transform_yaml,
    "camera": io.read_camera_yaml, "stereo": io.read_stereo_yaml, "frames": io.read_frames_csv,
    "frame_times": io.read_frame_times, "session": io.read_session,
    "yaml": lambda p: io.read_yaml_mapping(p, "anything"),
}


@pytest.mark.parametrize("name", sorted(READERS))
def test_every_reader_refuses_binary_files_and_directories(tmp_path, name):
    read = READERS[name]
    binary = tmp_path / "x.bin"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    raises_at(lambda: read(binary), binary, None, "binary file")
    folder = tmp_path / "folder.txt"
    folder.mkdir()
    if name == "session":                       # a folder means its session.yaml
        raises_at(lambda: read(folder), folder / "session.yaml", None, "No such file")
    else:
        raises_at(lambda: read(folder), folder, None, "is a directory")
    latin = tmp_path / "latin.txt"
    latin.write_bytes(b"# ok\n# caf\xe9\n")
    raises_at(lambda: read(latin), latin, 2, "not UTF-8")


def test_yaml_nesting_limit_duplicates_and_lines(tmp_path):
    p = tmp_path / "deep.yaml"
    p.write_text("a: " + "[" * 20000 + "]" * 20000 + "\n")
    raises_at(lambda: io.read_yaml_mapping(p, "x"), p, 1, f"nested more than {sp.MAX_DEPTH} levels deep")
    p.write_text("a:\n" + "".join("  " * (i + 1) + f"k{i}:\n" for i in range(40)) + "  " * 41 + "v: 1\n")
    raises_at(lambda: io.read_transform_yaml(p), p, 33, "nested more than")
    p.write_text("%YAML:1.0\n---\nmatrix: !!opencv-matrix {rows: 4, cols: 4, dt: d, data: [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, "
                 "0.5, 0, 0, 0, 1]}\n")                     # cv2.FileStorage's header and matrix tag
    assert io.read_transform_yaml(p).matrix[2, 3] == 0.5
    p.write_text("matrix: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\nunits: m\nunits: mm\n")
    raises_at(lambda: io.read_transform_yaml(p), p, 3, "units: key given twice (first on line 2)")
    p.write_text("parent: a\nmatrix: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\nunits: inch\n")
    raises_at(lambda: io.read_transform_yaml(p), p, 3, "units: expected one of")


def test_yaml_billion_laughs_and_recursive_aliases_are_refused_quickly(tmp_path):
    import time
    p = tmp_path / "laughs.yaml"
    rows = ["a: &a ['lol', 'lol', 'lol', 'lol', 'lol', 'lol', 'lol', 'lol', 'lol']"]
    rows += [f"{c}: &{c} [{', '.join(['*' + chr(ord(c) - 1)] * 9)}]" for c in "bcdefghi"]
    p.write_text("\n".join(rows) + "\n")
    start = time.monotonic()
    raises_at(lambda: io.read_yaml_mapping(p, "x"), p, 7, f"YAML aliases expand to more than {sp.MAX_EXPANDED_NODES} "
              "nodes (a 'billion laughs' file?)")
    raises_at(lambda: io.read_transform_yaml(p), p, 7, "billion laughs")
    assert time.monotonic() - start < 5
    for text in ("a: &a [*a]\n", "m: &m {b: [1, *m]}\n"):
        p.write_text(text)
        raises_at(lambda: io.read_yaml_mapping(p, "x"), p, 1, "recursive alias")
    p.write_text("".join(f"l{i}: &l{i} [{'*l%d' % (i - 1) if i else 1}]\n" for i in range(40)))
    raises_at(lambda: io.read_yaml_mapping(p, "x"), p, sp.MAX_DEPTH + 1, "aliases nest more than")
    p.write_text("base: &b {x: 1}\nother:\n  <<: *b\n  y: 2\nboth: [*b, *b]\n")   # ordinary aliases still load
    assert io.read_yaml_mapping(p, "x") == {"base": {"x": 1}, "other": {"x": 1, "y": 2}, "both": [{"x": 1}] * 2}


def test_transform_yaml_refuses_absurd_translations(tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text("units: mm\nmatrix: [[1, 0, 0, 2e9], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n")
    raises_at(lambda: io.read_transform_yaml(p), p, 2, "matrix: translation 2e+06 m is beyond")
    M = np.eye(4)
    M[2, 3] = np.inf
    raises_at(lambda: io.write_transform_yaml(p, io.TransformRecord(M)), p, None, "not finite")


# --------------------------------------------------------------------------- the declarative spec
SPEC = sp.Mapping({
    "rate_hz": sp.Key(sp.Number(minimum=0), default=50.0),
    "n": sp.Integer(1, 10),
    "mode": sp.Choice("a", "b"),
    "objects": sp.Key(sp.MapOf(sp.Mapping({"id": sp.Key(sp.Integer(1, 65535), required=True),
                                           "tip": sp.Array((3,), limit=1e6)}), min_size=1), required=True),
})


@pytest.mark.parametrize("text, line, message", [
    ("objects: {a: {id: 1}}\nrate: 3\n", 2, "rate: unknown key (expected one of rate_hz, n, mode, objects)"),
    ("objects: {a: {id: 1}}\nrate_hz: -1\n", 2, "rate_hz: must be > 0, got -1"),
    ("objects: {a: {id: 1}}\nrate_hz: .nan\n", 2, "rate_hz: expected a finite number"),
    ("objects: {a: {id: 1}}\nrate_hz: abc\n", 2, "rate_hz: expected a number, got str 'abc'"),
    ("objects: {a: {id: 1}}\nn: true\n", 2, "n: expected an integer 1…10, got bool True"),
    ("objects: {a: {id: 1}}\nn: 11\n", 2, "n: must be <= 10, got 11"),
    ("objects: {a: {id: 1}}\nmode: c\n", 2, "mode: expected one of a, b, got str 'c'"),
    ("rate_hz: 3\n", None, "missing key 'objects'"),
    ("objects: {}\n", 1, "objects: expected a non-empty mapping"),
    ("objects:\n  a: {tip: [0, 0, 1]}\n", 2, "objects.a: missing key 'id'"),
    ("objects:\n  a:\n    id: 1\n    tip: [0, 0, 1e9]\n", 4, "objects.a.tip: |value| 1e+09 is beyond"),
    ("objects:\n  a:\n    id: 1\n    tip: [0, 1]\n", 4, "objects.a.tip: expected shape (3,), got (2,)"),
    ("objects:\n  ../up: {id: 1}\n", 2, "objects.../up: expected a plain name"),
    ("objects:\n  /abs: {id: 1}\n", 2, "objects./abs: expected a plain name"),
    ("- a\n- b\n", None, "expected a mapping, got list"),
])
def test_spec_errors_name_file_line_key_and_expectation(tmp_path, text, line, message):
    p = tmp_path / "s.yaml"
    p.write_text(text)
    raises_at(lambda: sp.read_spec(p, SPEC, "a test"), p, line, message)


def test_spec_fills_defaults_and_converts():
    doc = sp.check({"objects": {"a": {"id": 3, "tip": [0, 0, 1]}}}, SPEC)
    assert doc["rate_hz"] == 50.0 and doc["objects"]["a"]["id"] == 3
    assert isinstance(doc["objects"]["a"]["tip"], np.ndarray) and "n" not in doc


@pytest.mark.parametrize("name, ok", [("left", True), ("cam_1.b-2", True), ("..", False), (".", False),
                                      ("a/b", False), ("/abs", False), ("a b", False), ("", False), (3, False)])
def test_plain_names(name, ok):
    assert io.is_plain_name(name) == ok


# --------------------------------------------------------------------------- points
def test_points_refuse_absurd_and_round_trip(tmp_path, rng):
    p = tmp_path / "p.csv"
    p.write_text("# units: mm\nx,y,z\n1,2,3\n4,5,2e9\n")
    raises_at(lambda: io.read_points(p), p, 4, "beyond 10000 m")
    P = rng.normal(size=(6, 3))
    io.write_points(p, P, comment="digitised")
    assert np.array_equal(io.read_points(p), P)
    P[2, 1] = np.nan
    raises_at(lambda: io.write_points(tmp_path / "q.csv", P), tmp_path / "q.csv", None, "not finite")
    assert not (tmp_path / "q.csv").exists()


# --------------------------------------------------------------------------- camera YAML
def _camera(dist, model="plumb_bob"):
    return io.CameraModel(K=[[500, 0, 320], [0, 500, 240], [0, 0, 1]], dist=dist, width=640, height=480, name="c",
                          distortion_model=model)


@pytest.mark.parametrize("n", [4, 5, 8])
def test_plumb_bob_takes_4_5_or_8_coefficients_as_ros_does(tmp_path, n):
    cam = _camera(np.linspace(-0.1, 0.1, n))
    back = io.read_camera_yaml(io.write_camera_yaml(tmp_path / "c.yaml", cam))
    assert np.array_equal(back.dist, cam.dist) and back.distortion_model == "plumb_bob"


def test_equidistant_is_refused_never_treated_as_pinhole(tmp_path):
    with pytest.raises(FileFormatError, match="equidistant \\(fisheye\\) distortion is not supported"):
        io.write_camera_yaml(tmp_path / "f.yaml", _camera(np.zeros(4), "equidistant"))
    assert not (tmp_path / "f.yaml").exists()
    io.write_camera_yaml(tmp_path / "f.yaml", _camera(np.zeros(4)))
    p = tmp_path / "f.yaml"
    p.write_text(p.read_text().replace("distortion_model: plumb_bob", "distortion_model: equidistant"))
    line = p.read_text().splitlines().index("distortion_model: equidistant") + 1
    raises_at(lambda: io.read_camera_yaml(p), p, line, "distortion_model: equidistant (fisheye)", "not supported")


def test_camera_yaml_refuses_a_rational_model_with_5_coefficients_and_text_sizes(tmp_path):
    p = io.write_camera_yaml(tmp_path / "c.yaml", _camera(np.zeros(5)))
    p.write_text(p.read_text().replace("image_width: 640", "image_width: '640'"))
    raises_at(lambda: io.read_camera_yaml(p), p, 1, "image_width: expected an integer")
    with pytest.raises(FileFormatError, match="rational_polynomial has 8 coefficients, got 5"):
        io.write_camera_yaml(tmp_path / "r.yaml", _camera(np.zeros(5), "rational_polynomial"))


# --------------------------------------------------------------------------- frames CSV
def test_frames_csv_round_trip_and_order(tmp_path):
    files = [tmp_path / "f" / f"{i:03d}.png" for i in range(4)]
    times = np.array([0.0, 1 / 60, 2 / 60, 0.1])
    p = io.write_frames_csv(tmp_path / "frames.csv", files, times, extra={"field": ["top", "bottom"] * 2})
    assert p.read_text().splitlines()[:2] == ["file,frame_time,field", f"f/000.png,0.0,top"]
    back_files, back_times = io.read_frames_csv(p)
    assert back_files == files and np.array_equal(back_times, times)
    assert np.array_equal(io.read_frame_times(p).times, times)
    raises_at(lambda: io.write_frames_csv(tmp_path / "bad.csv", files[:2], [1.0, 1.0]), tmp_path / "bad.csv", None,
              "frame times must increase")
    assert not (tmp_path / "bad.csv").exists()


@pytest.mark.parametrize("body, line, message", [
    ("a.png,1.0\nb.png,0.5\n", 3, "frame_time 0.5 is before the time 1.0 of line 2"),
    ("a.png,1.0\nb.png,1.0\n", 3, "frame_time 1.0 repeats"),
    ("a.png,1.0\nb.png,nan\n", 3, "frame_time: expected a finite number"),
    ("a.png,1.0\n,2.0\n", 3, "file: expected an image path"),
])
def test_frames_csv_errors(tmp_path, body, line, message):
    p = tmp_path / "frames.csv"
    p.write_text("file,frame_time\n" + body)
    raises_at(lambda: io.read_frames_csv(p), p, line, message)


def test_frame_times_csv_must_increase(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("frame_time\n1.0\n2.0\n1.5\n")
    raises_at(lambda: io.read_frame_times(p), p, 4, "is before the time 2.0 of line 3")
    for text, line in (("frame_time\n1.0\n2.0\n2.0\n", 4), ("1.0\n1.0\n", 2),
                       ("file,frame_time\na.png,1.0\nb.png,1.0\n", 3)):     # a repeated time: strictly increasing
        p.write_text(text)
        raises_at(lambda: io.read_frame_times(p), p, line, "repeats the time 1.0" if line != 4 else "repeats the time 2.0",
                  "must increase strictly")


def test_frames_csv_lines_come_with_the_frames(tmp_path):
    p = tmp_path / "frames.csv"
    p.write_text("# made by hand\nfile,frame_time\n\na.png,1.0\n# skip\nb.png,2.0\n")
    files, times, lines = io.read_frames_csv(p, with_lines=True)
    assert [f.name for f in files] == ["a.png", "b.png"] and list(times) == [1.0, 2.0] and lines == [4, 6]


# --------------------------------------------------------------------------- stereo YAML
def _stereo_doc(rng):
    R = g.so3_exp(rng.normal(0, 0.1, 3))
    T = np.array([-0.12, 0.001, 0.002])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, T
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    return {"image_width": 640, "image_height": 480, "left_camera": "narrow_stereo/left", "right_camera": "right",
            "units": "m", "R": R, "T": T, "T_right_left": M, "E": g.skew(T) @ R, "F": np.eye(3),
            "baseline_m": float(np.linalg.norm(T)), "R1": np.eye(3), "R2": R, "P1": np.hstack([K, np.zeros((3, 1))]),
            "P2": np.hstack([K, [[-96.0], [0], [0]]]), "Q": np.eye(4), "rms_px": 0.41, "n_pairs": 13,
            "intrinsics": {"narrow_stereo/left": {"k_coefficients": 2, "tangential": True,
                                                  "k_coefficients_reason": 'held-out: k = 2 "best", OpenCV\'s ≥ 0.4 px',
                                                  "principal_point_sigma_px": [0.5, float("nan")]}}}


def test_stereo_yaml_round_trip_and_opencv_filestorage_reads_it(tmp_path, rng):
    cv2 = pytest.importorskip("cv2")
    doc = _stereo_doc(rng)
    p = io.write_stereo_yaml(tmp_path / "stereo.yaml", doc)
    back = io.read_stereo_yaml(p)
    for key, shape in io.STEREO_YAML_MATRICES.items():
        assert back[key].shape == shape and np.array_equal(back[key], np.asarray(doc[key]).reshape(shape)), key
    assert back["baseline_m"] == doc["baseline_m"] and back["left_camera"] == "narrow_stereo/left"
    reason = back["intrinsics"]["narrow_stereo/left"]["k_coefficients_reason"]
    assert reason == doc["intrinsics"]["narrow_stereo/left"]["k_coefficients_reason"]
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    try:
        assert np.array_equal(fs.getNode("R").mat(), doc["R"]) and np.array_equal(fs.getNode("P2").mat(), doc["P2"])
        assert np.array_equal(fs.getNode("T").mat().ravel(), doc["T"])
        assert fs.getNode("baseline_m").real() == doc["baseline_m"] and fs.getNode("n_pairs").real() == 13
        assert fs.getNode("left_camera").string() == "narrow_stereo/left"
        left = fs.getNode("intrinsics").getNode("narrow_stereo/left")
        assert left.getNode("k_coefficients_reason").string() == reason
    finally:
        fs.release()


def test_stereo_yaml_reads_the_plain_layout_and_files_written_by_opencv(tmp_path, rng):
    cv2 = pytest.importorskip("cv2")
    doc = _stereo_doc(rng)
    plain = {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v) for k, v in doc.items() if k != "intrinsics"}
    (tmp_path / "old.yaml").write_text(yaml.safe_dump(plain, sort_keys=False))
    assert np.array_equal(io.read_stereo_yaml(tmp_path / "old.yaml")["Q"], doc["Q"])
    fs = cv2.FileStorage(str(tmp_path / "cv.yaml"), cv2.FILE_STORAGE_WRITE)
    for k in ("image_width", "image_height", "n_pairs"):
        fs.write(k, int(doc[k]))
    fs.write("baseline_m", doc["baseline_m"])
    for k in io.STEREO_YAML_MATRICES:
        fs.write(k, np.asarray(doc[k], dtype=np.float64).reshape(-1, 1) if k == "T" else np.asarray(doc[k]))
    fs.release()
    assert (tmp_path / "cv.yaml").read_text().startswith("%YAML")
    back = io.read_stereo_yaml(tmp_path / "cv.yaml")
    assert np.allclose(back["R"], doc["R"], rtol=0, atol=1e-15) and back["T"].shape == (3,)
    plain["T"] = [0.1, 0.2]
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(plain, sort_keys=False))
    line = (tmp_path / "bad.yaml").read_text().splitlines().index("T:") + 1
    raises_at(lambda: io.read_stereo_yaml(tmp_path / "bad.yaml"), tmp_path / "bad.yaml", line,
              "T: expected a finite 3 matrix")


# --------------------------------------------------------------------------- meshes
def test_mesh_reader_refuses_directories_and_absurd_coordinates(tmp_path):
    pytest.importorskip("open3d")
    from pipelines.io.mesh import load_mesh
    (tmp_path / "m.stl").mkdir()
    raises_at(lambda: load_mesh(tmp_path / "m.stl"), tmp_path / "m.stl", None, "is a directory")
    ply = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
           "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n{} 0 0\n0 1 0\n3 0 1 2\n")
    (tmp_path / "far.ply").write_text(ply.format("2e9"))
    raises_at(lambda: load_mesh(tmp_path / "far.ply", units="mm"), tmp_path / "far.ply", None, "beyond 10000 m")
    (tmp_path / "ok.ply").write_text(ply.format("1"))
    mesh = load_mesh(tmp_path / "ok.ply", units="mm")
    assert np.allclose(np.asarray(mesh.vertices).max(axis=0), [1e-3, 1e-3, 0])


# --------------------------------------------------------------------------- session.yaml
def _session_doc(root):
    from session_support import make_toy_session
    path, _ = make_toy_session(root, n_frames=3)
    return path, yaml.safe_load(path.read_text())


def test_session_yaml_writer_and_reader_round_trip(tmp_path):
    path, doc = _session_doc(tmp_path)
    first = io.read_session(path)
    absolute = dict(doc, cameras={"left": dict(doc["cameras"]["left"], camera=str(tmp_path / "calib" / "left.yaml"))})
    io.write_session_yaml(path, absolute)                   # absolute paths are written relative to the file
    assert yaml.safe_load(path.read_text())["cameras"]["left"]["camera"] == "calib/left.yaml"
    again = io.read_session(path)
    assert list(again.objects) == list(first.objects) and np.array_equal(again.cameras["left"].times,
                                                                         first.cameras["left"].times)
    for name in first.objects:
        assert np.array_equal(again.cameras["left"].poses[name], first.cameras["left"].poses[name], equal_nan=True)
    assert again.objects["drill"].keypoints["tip"].tolist() == first.objects["drill"].keypoints["tip"].tolist()


def test_a_session_document_copied_elsewhere_names_the_same_files(tmp_path):
    """read_session_doc makes every file path absolute (the files exist), and the copy written in
    another folder reads back as the same session (paths relative to the new file)."""
    path, _ = _session_doc(tmp_path / "src")
    doc = io.read_session_doc(path.parent)
    files = [doc["cameras"]["left"]["camera"], doc["cameras"]["left"]["frames"], *doc["poses"]["left"].values(),
             *(o["mesh"] for o in doc["objects"].values())]
    assert all(os.path.isabs(f) and os.path.exists(f) for f in files)
    copy = io.write_session_yaml(tmp_path / "elsewhere" / "deeper" / "session.yaml", doc)
    assert yaml.safe_load(open(copy))["cameras"]["left"]["camera"].startswith("../../src/")
    a, b = io.read_session(path), io.read_session(copy)
    assert a.cameras["left"].files == b.cameras["left"].files and a.objects["drill"].mesh == b.objects["drill"].mesh
    assert np.array_equal(a.cameras["left"].poses["drill"], b.cameras["left"].poses["drill"], equal_nan=True)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["cameras"].update({"../escape": d["cameras"]["left"]}), "cameras.../escape: expected a plain camera key"),
    (lambda d: d["objects"].update({"a/b": dict(d["objects"]["drill"], id=9)}), "objects.a/b: expected a plain object name"),
    (lambda d: d["poses"]["left"].update({"..": "x.tum"}), "poses.left...: expected a plain object name"),
    (lambda d: d["objects"]["phantom"].update(id=1), "objects.phantom.id: expected a unique integer"),
])
def test_session_names_that_would_be_paths_are_refused_on_write_and_read(tmp_path, edit, message):
    path, doc = _session_doc(tmp_path)
    edit(doc)
    before = path.read_text()
    raises_at(lambda: io.write_session_yaml(path, doc), path, None, "cannot write", message)
    assert path.read_text() == before
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(FileFormatError) as e:
        io.read_session(path)
    assert str(e.value).startswith(f"{path}:") and message in str(e.value)


def test_session_build_refuses_a_camera_key_that_is_a_path(tmp_path):
    from pipelines.session_build import build_session
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"offset_s": 0.0, "rig": {"marker": "m.tum", "hand_eye": "x.yaml"},
                                    "cameras": {"../../outside": {"camera": "c.yaml", "frames": "f.csv"}},
                                    "objects": {"drill": {"mesh": "d.stl", "id": 1, "fixed": "t.yaml"}}}))
    raises_at(lambda: build_session(spec, tmp_path / "out"), spec, 2, "cameras.../../outside: expected a plain camera key")
    spec.write_text(spec.read_text().replace("../../outside", "left").replace("offset_s: 0.0", "offset_s: abc"))
    raises_at(lambda: build_session(spec, tmp_path / "out"), spec, 10, "offset_s: expected a number, got str 'abc'")
    assert not (tmp_path / "out").exists() and not (tmp_path.parent / "outside").exists()


# --------------------------------------------------------------------------- atomic_write
@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_write_honours_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        p = io.atomic_write(tmp_path / "out.txt", "x")
        q = io.write_tum(tmp_path / "p.tum", [1.0], np.eye(4)[None])
    finally:
        os.umask(old)
    assert os.stat(p).st_mode & 0o777 == mode and os.stat(q).st_mode & 0o777 == mode


def test_disk_full_is_one_line_naming_the_path_and_leaves_no_file(tmp_path, monkeypatch):
    real_fdopen = os.fdopen

    class Full:
        def __init__(self, f):
            self.f = f

        def write(self, data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    monkeypatch.setattr(os, "fdopen", lambda fd, mode: Full(real_fdopen(fd, mode)))
    target = tmp_path / "poses.tum"
    e = raises_at(lambda: io.write_tum(target, [1.0], np.eye(4)[None]), target, None,
                  "cannot write: No space left on device (disk full); nothing was written")
    assert e.path == str(target)
    monkeypatch.undo()
    assert list(tmp_path.iterdir()) == []

    io.atomic_write(target, "old")

    def replace_full(src, dst):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(os, "replace", replace_full)
    raises_at(lambda: io.atomic_write(target, "new"), target, None, "disk full")
    monkeypatch.undo()
    assert [x.name for x in tmp_path.iterdir()] == ["poses.tum"] and target.read_text() == "old"


def test_atomic_write_refuses_a_directory_in_the_way(tmp_path):
    (tmp_path / "out.yaml").mkdir()
    raises_at(lambda: io.atomic_write(tmp_path / "out.yaml", "x"), tmp_path / "out.yaml", None, "is a directory")


# --------------------------------------------------------------------------- bags: ROS 2, .db3, damage
def _ros2_pose_bag(folder, stamps):
    pytest.importorskip("rosbags")
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_HUMBLE)
    P = ts.types
    with Writer(folder, version=9) as w:
        c = w.add_connection("/atracsys/Drill/measured_cp", "geometry_msgs/msg/PoseStamped", typestore=ts)
        for i, t in enumerate(stamps):
            sec = int(t)
            h = P["std_msgs/msg/Header"](stamp=P["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9))),
                                         frame_id="tracker")
            pose = P["geometry_msgs/msg/Pose"](position=P["geometry_msgs/msg/Point"](x=t, y=0.0, z=1.0),
                                               orientation=P["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
            msg = P["geometry_msgs/msg/PoseStamped"](header=h, pose=pose)
            w.write(c, int((20.0 + 0.01 * i) * 1e9), ts.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))
    return folder


def test_ros2_bags_read_as_a_folder_or_through_their_db3(tmp_path):
    from pipelines.io import bag
    folder = _ros2_pose_bag(tmp_path / "rec", [10.0, 0.0, 10.02, 10.01])
    seq = bag.read_poses(folder, "/atracsys/Drill/measured_cp")
    assert seq.times.tolist() == [10.0, 10.02, 10.01] and seq.n_hidden == 1 and seq.frame_id == "tracker"
    db3 = next(folder.glob("*.db3"))
    assert bag.bag_topics(db3) == bag.bag_topics(folder)
    out = bag.export_poses(db3, tmp_path / "tum")            # out of stamp order in the bag: sorted, and said
    tum = io.read_tum(tmp_path / "tum" / "Drill.tum")
    assert tum.times.tolist() == [10.0, 10.01, 10.02] and np.allclose(tum.T[:, 0, 3], [10.0, 10.01, 10.02])
    assert "1 out of stamp order, sorted" in out.summary()
    lone = tmp_path / "lone.db3"
    lone.write_bytes(db3.read_bytes())
    raises_at(lambda: bag.bag_topics(lone), lone, None, "without its metadata.yaml")
    (tmp_path / "empty").mkdir()
    raises_at(lambda: bag.bag_topics(tmp_path / "empty"), tmp_path / "empty", None, "not a ROS 2 bag")


def test_a_bag_damaged_in_the_middle_is_one_line(tmp_path):
    pytest.importorskip("rosbags")
    from test_bag import IMG, raw_image, write_bag
    from pipelines.io import bag
    p = write_bag(tmp_path / "ok.bag", [("/img", IMG, raw_image(1.0 + i, np.full((40, 40), i, np.uint8), "mono8"))
                                        for i in range(50)])
    data = bytearray(p.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 300] = b"\xff" * 300
    bad = tmp_path / "bad.bag"
    bad.write_bytes(bytes(data))
    raises_at(lambda: bag.read_images(bad, "/img"), bad, None, "damaged bag: /img message", "cannot be read")
    cut = tmp_path / "cut.bag"
    cut.write_bytes(p.read_bytes()[:middle])
    raises_at(lambda: bag.bag_topics(cut), cut, None, "not a readable ROS 1 bag")


# --------------------------------------------------------------------------- images
def test_image_files_read_as_8_bit_in_the_colour_asked_for(tmp_path):
    """read_image: a 16-bit gray PNG keeps its high byte, a BGRA PNG drops alpha, "bgr" / "gray" convert as
    cv2.cvtColor does, and a missing, empty, non-image, float or wrongly sized file names itself."""
    import cv2
    from pipelines.io.image import read_image
    rng = np.random.default_rng(4)
    g16 = rng.integers(0, 65535, (12, 16), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "g16.png"), g16)
    assert np.array_equal(read_image(tmp_path / "g16.png"), (g16 >> 8).astype(np.uint8))
    bgra = rng.integers(0, 255, (12, 16, 4), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "bgra.png"), bgra)
    assert np.array_equal(read_image(tmp_path / "bgra.png", "bgr"), bgra[:, :, :3])
    assert np.array_equal(read_image(tmp_path / "bgra.png", "gray"), cv2.cvtColor(bgra[:, :, :3], cv2.COLOR_BGR2GRAY))
    assert read_image(tmp_path / "g16.png", "bgr").shape == (12, 16, 3)
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "text.png").write_text("hello")
    cv2.imwrite(str(tmp_path / "float.tiff"), np.zeros((4, 4), np.float32))
    for name, message in (("none.png", "no such image file"), ("empty.png", "not a readable image"),
                          ("text.png", "not a readable image"), ("float.tiff", "expected an 8- or 16-bit")):
        with pytest.raises(FileFormatError, match=message) as e:
            read_image(tmp_path / name)
        assert name in str(e.value)
    with pytest.raises(FileFormatError, match="image is 16×12 px, expected 640×480 px"):
        read_image(tmp_path / "bgra.png", size=(640, 480))
