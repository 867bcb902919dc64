"""Point-cloud files (pipelines.io.cloud): PLY, PCD and NPY read into metres, written back; clouds
written by other tools (open3d, trimesh) read as those tools read them; bad files refused with
one FileFormatError naming the file."""

import numpy as np
import pytest

import open3d as o3d

from pipelines.errors import FileFormatError
from pipelines.io import PointCloudData, read_cloud, write_cloud

RNG = np.random.default_rng(11)
POINTS = RNG.uniform(-0.05, 0.05, (200, 3)) + [0, 0, 0.25]
CONF = RNG.uniform(0, 1, 200)
COLORS = RNG.integers(0, 256, (200, 3)).astype(np.uint8)


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".npy"])
def test_round_trip(tmp_path, suffix):
    path = tmp_path / f"c{suffix}"
    colors = None if suffix == ".npy" else COLORS
    write_cloud(path, POINTS, CONF, colors)
    c = read_cloud(path)
    assert isinstance(c, PointCloudData) and len(c) == 200 and c.n_dropped == 0
    assert c.points.dtype == np.float64 and c.points.shape == (200, 3)
    tol = 1e-7 if suffix == ".pcd" else 0.0                   # PCD stores float32 x y z
    np.testing.assert_allclose(c.points, POINTS, rtol=0, atol=tol)
    np.testing.assert_allclose(c.confidence, CONF, rtol=1e-6)
    if colors is not None:
        np.testing.assert_array_equal(c.colors, COLORS)
    else:
        assert c.colors is None
    write_cloud(path, POINTS)                                  # no extras
    c = read_cloud(path)
    assert c.confidence is None and c.colors is None


@pytest.mark.parametrize("suffix,ascii_", [(".ply", True), (".ply", False), (".pcd", True), (".pcd", False)])
def test_open3d_written_clouds_read_as_open3d_reads_them(tmp_path, suffix, ascii_):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(POINTS))
    pc.colors = o3d.utility.Vector3dVector(COLORS / 255.0)
    pc.estimate_normals()                                       # extra properties to skip
    path = tmp_path / f"o3d{suffix}"
    assert o3d.io.write_point_cloud(str(path), pc, write_ascii=ascii_)
    back = o3d.io.read_point_cloud(str(path))
    c = read_cloud(path)
    np.testing.assert_array_equal(c.points, np.asarray(back.points))
    np.testing.assert_array_equal(c.colors, np.round(np.asarray(back.colors) * 255).astype(np.uint8))
    np.testing.assert_allclose(c.points, POINTS, atol=1e-6 if ascii_ or suffix == ".pcd" else 0)


def test_our_files_read_by_open3d(tmp_path):
    for suffix in (".ply", ".pcd"):
        write_cloud(tmp_path / f"w{suffix}", POINTS, colors=COLORS)
        back = o3d.io.read_point_cloud(str(tmp_path / f"w{suffix}"))
        np.testing.assert_allclose(np.asarray(back.points), POINTS, atol=1e-7)
        np.testing.assert_allclose(np.asarray(back.colors) * 255, COLORS, atol=1e-6)


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_trimesh_exported_mesh_ply_gives_its_vertices(tmp_path, encoding):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.02)
    path = tmp_path / f"tm_{encoding}.ply"
    path.write_bytes(mesh.export(file_type="ply", encoding=encoding))
    c = read_cloud(path)                                        # the faces element is skipped
    loaded = trimesh.load(path, process=False)
    # binary: the same float32 values; ascii: trimesh rounds the text to the declared float32,
    # read_cloud keeps every digit written
    np.testing.assert_allclose(c.points, np.asarray(loaded.vertices, dtype=np.float64), rtol=0,
                               atol=0 if encoding == "binary" else 2e-9)
    assert len(c) == len(mesh.vertices)


def _ply_header(fmt, elements, comments=()):
    lines = ["ply", f"format {fmt} 1.0", *[f"comment {c}" for c in comments]]
    for name, count, props in elements:
        lines.append(f"element {name} {count}")
        lines += [f"property {p}" for p in props]
    return ("\n".join(lines + ["end_header"]) + "\n").encode()


def test_big_endian_ply_with_faces_before_the_vertices_and_quality(tmp_path):
    P = POINTS[:5]
    faces = [(3, 0, 1, 2), (4, 0, 1, 2, 3)]                     # lists of different lengths
    head = _ply_header("binary_big_endian", [("face", 2, ["list uchar int vertex_indices"]),
                                             ("vertex", 5, ["float x", "float y", "float z", "float quality"])])
    body = b"".join(np.array([f[0]], ">u1").tobytes() + np.array(f[1:], ">i4").tobytes() for f in faces)
    rec = np.zeros(5, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("q", ">f4")])
    rec["x"], rec["y"], rec["z"], rec["q"] = P[:, 0], P[:, 1], P[:, 2], [1, 2, 3, 4, 5]
    path = tmp_path / "be.ply"
    path.write_bytes(head + body + rec.tobytes())
    c = read_cloud(path)
    np.testing.assert_array_equal(c.points, P.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(c.confidence, [1, 2, 3, 4, 5])


def test_ascii_ply_in_millimetres_with_nan_rows_and_a_scalar_field(tmp_path):
    head = _ply_header("ascii", [("vertex", 4, ["double x", "double y", "double z", "float scalar_Confidence"]),
                                 ("face", 1, ["list uchar int vertex_indices"])], comments=["units mm"])
    body = "1 2 250 0.5\nnan nan nan 0\n3 4 251 0.25\n-1 0 249.5 1\n3 0 1 2\n"
    path = tmp_path / "mm.ply"
    path.write_bytes(head + body.encode())
    c = read_cloud(path)                                        # the file's 'comment units mm'
    assert c.n_dropped == 1 and len(c) == 3
    np.testing.assert_allclose(c.points, [[1e-3, 2e-3, 0.25], [3e-3, 4e-3, 0.251], [-1e-3, 0, 0.2495]])
    np.testing.assert_allclose(c.confidence, [0.5, 0.25, 1.0])
    assert len(read_cloud(path, units="mm")) == 3
    with pytest.raises(FileFormatError, match="declares units 'mm' but 'm'"):
        read_cloud(path, units="m")


def test_organized_pcl_pcd_with_nan_and_packed_float_rgb(tmp_path):
    """PCL writes an organized cloud as a W×H grid with NaN for invalid pixels, and rgb as a
    float holding the packed bytes."""
    W, H = 4, 2
    P = np.full((W * H, 3), np.nan, dtype=np.float32)
    P[:5] = POINTS[:5]
    rgb = ((COLORS[:8, 0].astype(np.uint32) << 16) | (COLORS[:8, 1].astype(np.uint32) << 8) | COLORS[:8, 2])
    rec = np.zeros(W * H, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
    rec["x"], rec["y"], rec["z"] = P[:, 0], P[:, 1], P[:, 2]
    rec["rgb"] = rgb.view(np.float32)
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {W}\n"
            f"HEIGHT {H}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {W * H}\nDATA binary\n").encode()
    path = tmp_path / "org.pcd"
    path.write_bytes(head + rec.tobytes())
    c = read_cloud(path)
    assert len(c) == 5 and c.n_dropped == 3
    np.testing.assert_array_equal(c.points, P[:5].astype(np.float64))
    np.testing.assert_array_equal(c.colors, COLORS[:5])


def test_npy_with_confidence_column_and_units(tmp_path):
    path = tmp_path / "c.npy"
    np.save(path, np.column_stack([POINTS * 1e3, CONF]))
    c = read_cloud(path, units="mm")
    np.testing.assert_allclose(c.points, POINTS, rtol=1e-15)
    np.testing.assert_array_equal(c.confidence, CONF)


def _write(path, data):
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


def test_bad_files_are_refused_with_the_file_named(tmp_path):
    good = _ply_header("binary_little_endian", [("vertex", 10, ["float x", "float y", "float z"])])
    cases = [
        (tmp_path / "missing.ply", None, "missing.ply"),
        (_write(tmp_path / "empty.ply", b""), None, "empty file"),
        (_write(tmp_path / "notply.ply", "plyx\nformat ascii 1.0\nend_header\n"), None, "must start with a line 'ply'"),
        (_write(tmp_path / "noend.ply", "ply\nformat ascii 1.0\nelement vertex 1\n"), None, "no 'end_header'"),
        (_write(tmp_path / "kw.ply", "ply\nformat ascii 1.0\nbogus 3\nend_header\n"), None, "unknown keyword 'bogus'"),
        (_write(tmp_path / "fmt.ply", "ply\nformat binary_middle_endian 1.0\nend_header\n"), None, "format"),
        (_write(tmp_path / "novert.ply", "ply\nformat ascii 1.0\nelement face 0\nend_header\n"), None,
         "no 'element vertex'"),
        (_write(tmp_path / "noz.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                                      "end_header\n1 2\n"), None, "no property z"),
        (_write(tmp_path / "trunc.ply", good + np.zeros(29, "<f4").tobytes()), None, "truncated"),
        (_write(tmp_path / "rows.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                       "property float z\nend_header\n1 2 3\n4 5 6\n"), None, "truncated"),
        (_write(tmp_path / "tok.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                                      "property float z\nend_header\n1 two 3\n"), None, "expected a number, got 'two'"),
        (_write(tmp_path / "far.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                                      "property float z\nend_header\n1 2 30000\n"), None, "wrong units"),
        (_write(tmp_path / "nofields.pcd", "VERSION 0.7\nSIZE 4\nDATA ascii\n"), None, "no FIELDS"),
        (_write(tmp_path / "nodata.pcd", "VERSION 0.7\nFIELDS x y z\n"), None, "no 'DATA' line"),
        (_write(tmp_path / "trunc.pcd", "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS 5\nDATA binary\n"
                                        + "\0" * 12), None, "truncated"),
        (_write(tmp_path / "size.pcd", "FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n"), None,
         "SIZE has 2 entries for 3 FIELDS"),
        (_write(tmp_path / "mode.pcd", "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA zip\n"), None,
         "DATA 'zip'"),
        (tmp_path / "c.xyz", None, "unknown point-cloud type"),
    ]
    for path, units, message in cases:
        with pytest.raises(FileFormatError, match=message) as e:
            read_cloud(path, units=units)
        assert path.name in str(e.value)


def test_compressed_pcd_is_refused_clearly(tmp_path):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(POINTS))
    path = tmp_path / "comp.pcd"
    o3d.io.write_point_cloud(str(path), pc, compressed=True)
    with pytest.raises(FileFormatError, match="binary_compressed.*not supported") as e:
        read_cloud(path)
    assert "comp.pcd:" in str(e.value)                          # with the line of DATA


def test_bad_npy_files(tmp_path):
    np.save(tmp_path / "shape.npy", np.zeros((4, 5)))
    np.save(tmp_path / "flat.npy", np.zeros(9))
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.save(tmp_path / "str.npy", np.array([["a", "b", "c"]]))
    (tmp_path / "junk.npy").write_bytes(b"\x93NUMPY garbage")
    for name, message in (("shape", r"shape \(4, 5\)"), ("flat", r"shape \(9,\)"), ("obj", "numeric NPY"),
                          ("str", "numeric array"), ("junk", "NPY")):
        with pytest.raises(FileFormatError, match=message):
            read_cloud(tmp_path / f"{name}.npy")


def test_write_refuses_what_it_cannot_store(tmp_path):
    with pytest.raises(FileFormatError, match="not finite"):
        write_cloud(tmp_path / "n.ply", np.array([[0, 0, np.nan]]))
    with pytest.raises(FileFormatError, match=r"expected \(N, 3\)"):
        write_cloud(tmp_path / "s.ply", np.zeros((3, 2)))
    with pytest.raises(FileFormatError, match="cannot write colours to NPY"):
        write_cloud(tmp_path / "c.npy", POINTS, colors=COLORS)
    with pytest.raises(FileFormatError, match="expected 200 finite values"):
        write_cloud(tmp_path / "k.ply", POINTS, confidence=CONF[:10])
    with pytest.raises(FileFormatError, match="integers 0..255"):
        write_cloud(tmp_path / "k.ply", POINTS, colors=COLORS * 1.5)
    assert not list(tmp_path.iterdir())                        # nothing written
