"""Bad input, command by command: exit 2, one line that names the file (or the argument), no
traceback, and nothing at the output path. One case at least for each class of fault: non-finite
or absurd numbers, unsorted or duplicate stamps, names that are paths, binary and deeply nested
files, directories where files are expected, degenerate geometry, foreign or incomplete files."""

import numpy as np
import pytest

from test_cli import run

GOOD_POSE = "0 0 0 1"           # qx qy qz qw
SPEC_HEAD = "name: t\noffset_s: 0.0\nrig: {marker: r.tum, hand_eye: X.yaml}\n"


def tum(rows):
    return "".join(f"{t!r} {x} {y} {z} {GOOD_POSE}\n" for t, x, y, z in rows)


def pivot_rows(n=30, seed=0):
    """A pivoting motion (tip 0.1 m along z) as TUM text."""
    from pipelines import geometry as g
    rng = np.random.default_rng(seed)
    R = g.so3_exp(rng.uniform(-0.5, 0.5, (n, 3)))
    t = -np.einsum("nij,j->ni", R, [0, 0, 0.1])
    q = g.matrix_to_quat(R)
    return "".join(f"{1 + 0.01 * i:.2f} {' '.join(f'{v:.9f}' for v in t[i])} {' '.join(f'{v:.9f}' for v in q[i])}\n"
                   for i in range(n))


def swap_lines(text, i, j):
    lines = text.splitlines(keepends=True)
    lines[i], lines[j] = lines[j], lines[i]
    return "".join(lines)


def repeat_stamp(text, i):
    lines = text.splitlines(keepends=True)
    lines[i] = lines[i - 1].split()[0] + " " + lines[i].split(" ", 1)[1]
    return "".join(lines)


def collinear_pairs():
    line = np.outer(np.linspace(0, 0.037, 10), [0.6, 0.8, 0.0]) + [0.1, 0.2, 0.3]
    rows = ["src_x,src_y,src_z,dst_x,dst_y,dst_z"] + [",".join(f"{v:.9f}" for v in (*p, *(p + 0.01))) for p in line]
    return "\n".join(rows) + "\n"


def pairs_with(value):
    rng = np.random.default_rng(1)
    p = rng.uniform(-0.05, 0.05, (8, 3))
    rows = ["src_x,src_y,src_z,dst_x,dst_y,dst_z"] + [",".join(str(v) for v in (*a, *(a + 0.01))) for a in p]
    rows[4] = rows[4].rsplit(",", 1)[0] + f",{value}"
    return "\n".join(rows) + "\n"


def deep_yaml(depth=5000):
    return "a: " + "[" * depth + "]" * depth + "\n"


def only_schema_h5(path):
    import h5py
    with h5py.File(path, "w") as f:
        f.attrs["schema"] = "ambfpp.training_set"
        f.attrs["schema_version"] = 1


def toy_session(mutate):
    """A callable that writes the 3-frame toy session (tests/session_support.py) beside ``path``
    (its session.yaml) and then breaks it with ``mutate(root)``."""
    def make(path):
        from session_support import make_toy_session
        make_toy_session(path.parent, n_frames=3)
        mutate(path.parent)
    return make


def _edit(path, fn):
    path.write_text(fn(path.read_text()))


def _swap_poses(root):
    p = root / "poses" / "left_phantom.tum"
    lines = p.read_text().splitlines(keepends=True)
    body = [i for i, ln in enumerate(lines) if not ln.startswith("#")]
    lines[body[0]], lines[body[1]] = lines[body[1]], lines[body[0]]
    p.write_text("".join(lines))


# (id, files: name -> text | bytes | callable(path), argv (files by name, OUT = the output path), expected text)
CASES = [
    ("points-collinear", {"p.csv": collinear_pairs()}, ["register", "points", "p.csv", "--method", "rigid", "-o", "OUT"],
     "condition number"),
    ("points-1e300", {"p.csv": pairs_with("1e300")}, ["register", "points", "p.csv", "-o", "OUT"], "beyond"),
    ("points-nan", {"p.csv": pairs_with("nan")}, ["register", "points", "p.csv", "-o", "OUT"], "p.csv"),
    ("points-binary", {"p.csv": bytes(range(256)) * 4}, ["register", "points", "p.csv", "-o", "OUT"], "p.csv"),
    ("points-directory", {"p.csv/x": "x"}, ["register", "points", "p.csv", "-o", "OUT"], "p.csv"),
    ("pivot-binary", {"t.tum": b"\x00\xff\xfe" * 100}, ["calibrate", "pivot", "t.tum", "-o", "OUT"], "t.tum"),
    ("pivot-empty", {"t.tum": ""}, ["calibrate", "pivot", "t.tum", "-o", "OUT"], "t.tum"),
    ("pivot-translation-only", {"t.tum": tum([(1 + 0.01 * i, 0.001 * i, 0, 0) for i in range(20)])},
     ["calibrate", "pivot", "t.tum", "-o", "OUT"], "rotation spread"),
    ("pivot-threshold-nan", {"t.tum": pivot_rows()}, ["calibrate", "pivot", "t.tum", "--threshold-mm", "nan",
                                                      "-o", "OUT"], "--threshold-mm"),
    ("hand-eye-tolerance-negative", {"h.tum": pivot_rows(), "e.tum": pivot_rows()},
     ["calibrate", "hand-eye", "h.tum", "e.tum", "--tolerance-s", "-1", "-o", "OUT"], "--tolerance-s"),
    ("hand-eye-directory", {"h.tum/x": "x", "e.tum": pivot_rows()},
     ["calibrate", "hand-eye", "h.tum", "e.tum", "-o", "OUT"], "h.tum"),
    ("deinterlace-fps-nan", {"v": None}, ["video", "deinterlace", "v", "--fps", "nan", "--out", "OUT"], "--fps"),
    ("deinterlace-fps-negative", {"v": None}, ["video", "deinterlace", "v", "--fps", "-5", "--out", "OUT"], "--fps"),
    ("board-poses-fps-inf", {"v": None}, ["video", "board-poses", "v", "--camera", "c.yaml", "--board", "b.yaml",
                                          "--fps", "inf", "-o", "OUT"], "--fps"),
    ("chain-deep-yaml", {"c.yaml": deep_yaml()}, ["analyze", "chain", "c.yaml"], "c.yaml"),
    ("chain-binary", {"c.yaml": b"\x89PNG\r\n\x1a\n" + bytes(200)}, ["analyze", "chain", "c.yaml"], "c.yaml"),
    ("dataset-info-only-schema", {"d.h5": only_schema_h5}, ["dataset", "info", "d.h5"], "d.h5"),
    ("dataset-export-only-schema", {"d.h5": only_schema_h5}, ["dataset", "export-bop", "d.h5", "--out", "OUT"], "d.h5"),
    ("dataset-info-not-hdf5", {"d.h5": "not hdf5\n"}, ["dataset", "info", "d.h5"], "d.h5"),
    ("hand-eye-unsorted-stamps", {"h.tum": pivot_rows(), "e.tum": swap_lines(pivot_rows(), 5, 6)},
     ["calibrate", "hand-eye", "h.tum", "e.tum", "-o", "OUT"], "e.tum"),
    ("hand-eye-repeated-stamp", {"h.tum": pivot_rows(), "e.tum": repeat_stamp(pivot_rows(), 7)},
     ["calibrate", "hand-eye", "h.tum", "e.tum", "-o", "OUT"], "e.tum"),
    ("sync-pair-unsorted-frames", {"t.tum": pivot_rows(), "f.csv": "frame_index,frame_time\n0,1.05\n1,1.02\n2,1.08\n"},
     ["sync", "pair", "t.tum", "f.csv", "--offset-s", "0", "-o", "OUT", "--index", "OUT2"], "f.csv"),
    ("sync-pair-nan-offset", {"t.tum": pivot_rows(), "f.csv": "frame_index,frame_time\n0,1.05\n"},
     ["sync", "pair", "t.tum", "f.csv", "--offset-s", "nan", "-o", "OUT", "--index", "OUT2"], "--offset-s"),
    ("bag-export-not-a-bag", {"b.bag": b"#ROSBAG V2.0\n" + bytes(range(256)) * 8},
     ["bag", "export", "b.bag", "--out", "OUT"], "b.bag"),
    ("bag-export-db3-alone", {"b.db3": b"SQLite format 3\x00" + bytes(100)},
     ["bag", "export", "b.db3", "--out", "OUT"], "b.db3"),
    ("session-build-name-is-a-path", {"spec.yaml": "name: t\ncameras:\n  ../escape:\n    camera: c.yaml\n"
                                                   "    frames: f.csv\n"},
     ["session", "build", "spec.yaml", "--out", "OUT"], "spec.yaml"),
    ("render-camera-key-absolute", {"s/session.yaml": "name: t\ncameras:\n  /some/abs/path:\n    camera: c.yaml\n"
                                                      "    frames: f.csv\n"},
     ["render", "s/session.yaml", "--out", "OUT"], "session.yaml"),
    ("chain-duplicate-key", {"c.yaml": "links: []\nlinks: []\n"}, ["analyze", "chain", "c.yaml"], "c.yaml"),
    ("session-build-max-gap-text", {"spec.yaml": SPEC_HEAD + "max_gap_s: abc\ncameras:\n  left: {camera: c.yaml, "
                                                 "frames: f.csv}\n"},
     ["session", "build", "spec.yaml", "--out", "OUT"], "max_gap_s"),
    ("session-build-keypoints-list", {"spec.yaml": SPEC_HEAD + "cameras:\n  left: {camera: c.yaml, frames: f.csv}\n"
                                                   "objects:\n  drill: {id: 1, marker: d.tum, mesh: m.ply, "
                                                   "marker_to_object: M.yaml, keypoints: [0, 0, 0.1]}\n"},
     ["session", "build", "spec.yaml", "--out", "OUT"], "keypoints"),
    # outputs that are inputs, or each other; out-of-range options (by their flag); errors of an
    # algorithm (degenerate geometry, too few poses) led by the input file they come from
    ("points-output-is-input", {"p.csv": pairs_with("0.1")}, ["register", "points", "p.csv", "-o", "p.csv"],
     "is also an input"),
    ("hand-eye-z-output-is-output", {"h.tum": pivot_rows(), "e.tum": pivot_rows()},
     ["calibrate", "hand-eye", "h.tum", "e.tum", "--model", "axzb", "-o", "OUT", "--z-output", "OUT"], "the same path"),
    ("deinterlace-out-is-source", {"v/a.png": b""}, ["video", "deinterlace", "v", "--out", "v"], "is also an input"),
    ("pivot-seed-negative", {"t.tum": pivot_rows()}, ["calibrate", "pivot", "t.tum", "--seed", "-1", "-o", "OUT"],
     "--seed"),
    ("chain-samples-huge", {"c.yaml": "units: m\n"}, ["analyze", "chain", "c.yaml", "--samples", "1000000000000"],
     "--samples"),
    ("chain-target-1e300", {"c.yaml": "units: m\n"}, ["analyze", "chain", "c.yaml", "--target", "1e300", "0", "0"],
     "--target"),
    ("phantom-n-starts-zero", {"p.csv": "x,y,z\n0,0,0\n", "m.ply": "x"},
     ["register", "phantom", "p.csv", "m.ply", "--n-starts", "0", "-o", "OUT"], "--n-starts"),
    ("export-bop-split-is-a-path", {"d.h5": only_schema_h5},
     ["dataset", "export-bop", "d.h5", "--split", "../escape", "--out", "OUT"], "--split"),
    ("camera-name-is-a-path", {"imgs/a.png": b""}, ["calibrate", "camera", "imgs", "--board", "b.yaml", "--name",
                                                     "/abs/cam", "--out", "OUT"], "--name"),
    ("pivot-too-few-poses", {"t.tum": pivot_rows(3)}, ["calibrate", "pivot", "t.tum", "-o", "OUT"], "t.tum: "),
    ("points-collinear-names-the-file", {"p.csv": collinear_pairs()},
     ["register", "points", "p.csv", "--method", "rigid", "-o", "OUT"], "p.csv: rigid"),
    ("package-unsorted-pose-tum", {"s/session.yaml": toy_session(_swap_poses)},
     ["package", "s/session.yaml", "-o", "OUT", "--backend", "raycast", "--no-progress"], "left_phantom.tum"),
    ("package-nan-frame-time", {"s/session.yaml": toy_session(
        lambda r: _edit(r / "left" / "frames.csv", lambda t: t.replace(",1000.0\n", ",nan\n")))},
     ["package", "s/session.yaml", "-o", "OUT", "--backend", "raycast", "--no-progress"], "frames.csv"),
    ("render-object-name-dotdot", {"s/session.yaml": toy_session(
        lambda r: _edit(r / "session.yaml", lambda t: t.replace("  drill:", "  ../drill:", 1)))},
     ["render", "s/session.yaml", "--out", "OUT", "--backend", "raycast"], "session.yaml"),
    ("render-mesh-garbage", {"s/session.yaml": toy_session(
        lambda r: (r / "meshes" / "drill.stl").write_bytes(b"solid \x00\xff" + bytes(range(256)) * 3))},
     ["render", "s/session.yaml", "--out", "OUT", "--backend", "raycast"], "drill.stl"),
]


def _materialise(tmp_path, files):
    for name, content in files.items():
        path = tmp_path / name
        if content is None:
            path.mkdir(parents=True, exist_ok=True)
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        if callable(content):
            content(path)
        elif isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_gives_one_line_exit_2_and_no_output(tmp_path, case):
    _, files, argv, expected = case
    _materialise(tmp_path, files)
    out = tmp_path / "out_result"
    outs = {"OUT": str(out), "OUT2": str(tmp_path / "out_result2")}
    args = [outs[a] if a in outs else (str(tmp_path / a) if (tmp_path / a).exists() or a in files else a)
            for a in argv]
    p = run(*args, ok=False)
    assert p.returncode == 2, (p.returncode, p.stdout[-500:], p.stderr[-2000:])
    assert "Traceback" not in p.stderr + p.stdout
    lines = [line for line in p.stderr.strip().splitlines() if line.strip()]
    assert lines and expected in lines[-1], p.stderr
    if "usage:" not in p.stderr:            # our own error (not argparse's usage + error): exactly one line
        assert len(lines) == 1, p.stderr
    assert not out.exists() and not list(tmp_path.glob("out_result*"))
