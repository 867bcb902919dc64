import os

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pipelines import geometry as g
from pipelines import io
from pipelines.errors import FileFormatError

from conftest import random_transform


def test_tum_round_trip(tmp_path, rng):
    Ts = np.array([random_transform(rng) for _ in range(7)])
    t = np.cumsum(rng.uniform(0.001, 0.1, 7)) + 1.7e9
    io.write_tum(tmp_path / "p.tum", t, Ts, comment="tool: drill\nunits: m")
    traj = io.read_tum(tmp_path / "p.tum")
    assert np.array_equal(traj.times, t)
    assert np.allclose(traj.T, Ts, atol=1e-14)
    assert (tmp_path / "p.tum").read_text().startswith("# tool: drill\n# units: m\n")


def test_real_tracker_recording(shared_data):
    # the file's stamps are index × 0.01 s from 0: by the stamp-0 rule its first pose is "not visible"
    traj = io.read_tum(shared_data / "pivot_sksurgery" / "poses.tum")
    assert len(traj) == 56 and traj.n_hidden == 1 and not traj.skipped and traj.visible.all()
    assert np.allclose(np.diff(traj.times), 0.01) and traj.times[0] == 0.01
    kept = io.read_tum(shared_data / "pivot_sksurgery" / "poses.tum", keep_hidden=True)
    assert len(kept) == 57 and kept.visible.tolist() == [False] + [True] * 56
    assert np.array_equal(kept.T[0], np.eye(4)) and np.array_equal(kept.T[1:], traj.T)
    # a pointer pivoting ~0.4 m from a tracker ~2 m away: positions in metres
    assert 1.5 < np.median(np.linalg.norm(traj.T[:, :3, 3], axis=1)) < 3.0


@pytest.mark.parametrize("line, message", [
    ("0.1 1 2 3 0 0 0", "expected 8 columns"),
    ("0.1 1 2 abc 0 0 0 1", "tz: expected a number, got 'abc'"),
    ("0.1 1 2 3 0 0 nan 1", "qz: expected a finite number"),
    ("0.1 1 2 3 0 0 0 2", "not a unit quaternion"),
])
def test_tum_bad_lines_name_file_and_line(tmp_path, line, message):
    p = tmp_path / "bad.tum"
    p.write_text("# comment\n0.05 0 0 0 0 0 0 1\n" + line + "\n0.2 0 0 0 0 0 0 1\n")
    with pytest.raises(FileFormatError) as e:
        io.read_tum(p)
    assert str(e.value).startswith(f"{p}:3: ") and message in str(e.value)
    lenient = io.read_tum(p, skip_invalid=True)
    assert len(lenient) == 2 and [ln for ln, _ in lenient.skipped] == [3]
    assert message in lenient.skipped[0][1]


def test_tum_empty_and_missing(tmp_path):
    (tmp_path / "e.tum").write_text("# nothing\n")
    with pytest.raises(FileFormatError, match="no valid pose"):
        io.read_tum(tmp_path / "e.tum")
    with pytest.raises(FileFormatError, match="No such file"):
        io.read_tum(tmp_path / "missing.tum")


def test_point_pairs_round_trip_and_units(tmp_path, rng):
    pairs = io.PointPairs(rng.normal(size=(9, 3)), rng.normal(size=(9, 3)), np.repeat(["a", "b", "c"], 3))
    io.write_point_pairs(tmp_path / "p.csv", pairs)
    back = io.read_point_pairs(tmp_path / "p.csv")
    assert np.array_equal(back.src, pairs.src) and np.array_equal(back.dst, pairs.dst)
    assert list(back.group) == list(pairs.group)
    (tmp_path / "mm.csv").write_text("# units: mm\ndst_x,dst_y,dst_z,src_x,src_y,src_z\n1,2,3,4,5,6\n")
    mm = io.read_point_pairs(tmp_path / "mm.csv")          # columns in any order, mm → m
    assert np.allclose(mm.src, [[0.004, 0.005, 0.006]]) and np.allclose(mm.dst, [[0.001, 0.002, 0.003]])
    assert mm.group is None


@pytest.mark.parametrize("text, line, message", [
    ("src_x,src_y,src_z,dst_x,dst_y\n1,2,3,4,5\n", 1, "missing column(s) dst_z"),
    ("src_x,src_y,src_z,dst_x,dst_y,dst_z\n1,2,3,4,5,6\n1,2,x,4,5,6\n", 3, "src_z: expected a number, got 'x'"),
    ("src_x,src_y,src_z,dst_x,dst_y,dst_z\n1,2,3,4,nan,6\n", 2, "dst_y: expected a finite number"),
    ("src_x,src_y,src_z,dst_x,dst_y,dst_z,group\n1,2,3,4,5,6,a\n1,2,3,4,5,6\n", 3, "expected 7 fields"),
    ("# units: inch\nsrc_x,src_y,src_z,dst_x,dst_y,dst_z\n", 1, "units: expected one of"),
    ("src_x,src_y,src_z,dst_x,dst_y,dst_z,group\n1,2,3,4,5,6,\n", 2, "group: expected a label"),
])
def test_point_pairs_errors(tmp_path, text, line, message):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(FileFormatError) as e:
        io.read_point_pairs(p)
    assert str(e.value).startswith(f"{p}:{line}: ") and message in str(e.value)
    assert e.value.line == line


def test_transform_yaml_round_trip(tmp_path, rng):
    T = random_transform(rng)
    cov = np.diag(rng.uniform(1e-8, 1e-6, 6))
    rec = io.TransformRecord(T, "tracker", "drill", "rigid", 42, residuals={"fre_rms_m": 1e-4}, covariance=cov,
                             extra={"note": "x"})
    io.write_transform_yaml(tmp_path / "t.yaml", rec)
    back = io.read_transform_yaml(tmp_path / "t.yaml")
    assert np.allclose(back.matrix, T, atol=1e-15) and np.array_equal(back.covariance, cov)
    assert (back.parent, back.child, back.method, back.n_samples) == ("tracker", "drill", "rigid", 42)
    assert back.residuals == {"fre_rms_m": 1e-4} and back.extra == {"note": "x"}
    A = T.copy()
    A[:3, :3] *= [1.01, 0.99, 1.0]                     # affine: not a rotation, still stored exactly
    io.write_transform_yaml(tmp_path / "a.yaml", io.TransformRecord(A, transform_type="affine"))
    assert np.array_equal(io.read_transform_yaml(tmp_path / "a.yaml").matrix, A)


def test_transform_yaml_mm_and_errors(tmp_path):
    p = tmp_path / "mm.yaml"
    p.write_text("units: mm\nmatrix: [[1,0,0,10],[0,1,0,20],[0,0,1,30],[0,0,0,1]]\ntranslation: [10, 20, 30]\n")
    assert np.allclose(io.read_transform_yaml(p).matrix[:3, 3], [0.01, 0.02, 0.03])
    cases = {
        "translation: [1, 2, 3]\n": "missing key 'matrix'",
        "matrix: [[1,0,0],[0,1,0]]\n": "matrix: expected shape (4, 4)",
        "matrix: [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n": "not orthonormal",
        "matrix: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\nquaternion_xyzw: [0, 0, 1, 0]\n": "disagrees",
        "matrix: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\ntranslation: [0, 0, 1]\n": "translation disagrees",
        "matrix: [[1,0,0,0],[0,1,0,0],\n  - oops\n": "not valid YAML",
        "matrix: [[1,0,0,a],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n": "expected numbers",
    }
    for text, message in cases.items():
        p.write_text(text)
        with pytest.raises(FileFormatError) as e:
            io.read_transform_yaml(p)
        assert str(e.value).startswith(str(p)) and message in str(e.value), (text, str(e.value))


def test_atomic_write_keeps_old_file_on_failure(tmp_path, monkeypatch):
    p = tmp_path / "out.txt"
    io.atomic_write(p, "old")

    def fail(src, dst):
        raise OSError("disk full")
    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(FileFormatError, match=f"^{p}: cannot write: disk full"):
        io.atomic_write(p, "new")
    monkeypatch.undo()
    assert p.read_text() == "old" and sorted(x.name for x in tmp_path.iterdir()) == ["out.txt"]


def test_write_tum_rejects_bad_rotation(tmp_path):
    T = np.eye(4)
    T[:3, :3] *= 1.5
    with pytest.raises(Exception, match="not orthonormal"):
        io.write_tum(tmp_path / "x.tum", [1.0], T[None])
    assert not (tmp_path / "x.tum").exists()


def test_read_points_units_and_errors(tmp_path):
    p = tmp_path / "points.csv"
    p.write_text("# digitised with the pointer\n# units: mm\nlabel,x,y,z\na,1.5,-2,300\nb,0,0.25,1e3\n")
    assert np.allclose(io.read_points(p), [[1.5e-3, -2e-3, 0.3], [0, 0.25e-3, 1.0]])
    p.write_text("x,y,z\n0.1,0.2,0.3\n")
    assert np.allclose(io.read_points(p), [[0.1, 0.2, 0.3]])
    bad = {"x,y,z\n0.1,0.2,0.3\n0.1,oops,0.3\n": ("points.csv:3", "y: expected a number"),
           "x,y\n0.1,0.2\n": ("points.csv:1", "missing column"),
           "x,y,z\n0.1,0.2\n": ("points.csv:2", "expected 3 fields"),
           "# units: inch\nx,y,z\n": ("points.csv:1", "units"),
           "x,y,z\n": ("points.csv", "no data rows"),
           "x,y,z\n0,0,nan\n": ("points.csv:2", "finite")}
    for text, (where, what) in bad.items():
        p.write_text(text)
        with pytest.raises(FileFormatError, match=what) as e:
            io.read_points(p)
        assert where in str(e.value)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-2.0, 2.0, allow_nan=False)] * 3), min_size=1, max_size=20))
def test_read_points_round_trip_in_mm(tmp_path_factory, rows):
    P = np.array(rows)
    path = tmp_path_factory.mktemp("pts") / "p.csv"
    body = "".join(f"{float(x)!r},{float(y)!r},{float(z)!r}\n" for x, y, z in P * 1e3)
    path.write_text("# units: mm\nx,y,z\n" + body)
    assert np.allclose(io.read_points(path), P, rtol=1e-12, atol=1e-15)


# --------------------------------------------------------------------------- registration
