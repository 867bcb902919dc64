"""Dataset tools: dataset_info, verify_dataset (good files, damaged chunks, wrong contents, missing
shards) and export_bop (BOP-scenewise keys, millimetres, depth_scale, masks)."""

import json
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from pipelines.dataset import FrameDataset, dataset_info, export_bop, package_session, verify_dataset
from pipelines.samples.synthetic_dataset import sphere_labels, write_synthetic_session
from pipelines.errors import DatasetError


@pytest.fixture(scope="module")
def session_path(tmp_path_factory):
    return write_synthetic_session(tmp_path_factory.mktemp("sess"), n_frames=6, size=(200, 150), stereo=True,
                                   untracked=(3,))


@pytest.fixture(scope="module")
def packaged(session_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    return {c: package_session(session_path, out / f"{c}.h5", compression=c, labels=sphere_labels, progress=False).path
            for c in ("gzip", "none")}


def corrupt_chunk(path, dataset, frame):
    """Flip bytes in the middle of the chunk holding ``frame`` of ``dataset``."""
    with h5py.File(path, "r") as f:
        ds = f[dataset]
        info = ds.id.get_chunk_info_by_coord((frame,) + (0,) * (ds.ndim - 1))
    assert info.byte_offset is not None and info.size > 32
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset + info.size // 2)
        data = bytearray(fh.read(16))
        fh.seek(info.byte_offset + info.size // 2)
        fh.write(bytes(b ^ 0x5A for b in data))


def test_verify_passes_good_files(packaged, session_path, tmp_path):
    for path in packaged.values():
        r = verify_dataset(path)
        assert r.ok, str(r)
        assert r.n_frames == {"left": 6, "right": 6} and r.chunks_read >= 2 * 3 * 6
        assert "OK" in str(r)
    sharded = package_session(session_path, tmp_path / "s.h5", shard_frames=4, labels=sphere_labels, progress=False)
    r = verify_dataset(sharded.path)
    assert r.ok and len(r.files) == 3


@pytest.mark.parametrize("compression", ["gzip", "none"])
@pytest.mark.parametrize("dataset,frame,expect_frame", [("/cameras/left/depth", 2, 2), ("/cameras/right/rgb", 5, 5),
                                                        ("/cameras/right/objects/drill/T_cam_obj", 0, 0)])
def test_verify_names_a_damaged_chunk(packaged, tmp_path, compression, dataset, frame, expect_frame):
    bad = tmp_path / "bad.h5"
    shutil.copy(packaged[compression], bad)
    corrupt_chunk(bad, dataset, frame)
    r = verify_dataset(bad)
    assert not r.ok
    hits = [p for p in r.problems if p.dataset == dataset]
    assert hits and hits[0].frame == expect_frame and "does not read" in hits[0].message, str(r)
    assert all(p.dataset == dataset for p in r.problems), str(r)      # nothing else is blamed
    assert f"{dataset} frame {expect_frame}" in str(r)


def test_verify_names_wrong_contents(packaged, tmp_path):
    bad = tmp_path / "edited.h5"
    shutil.copy(packaged["gzip"], bad)
    with h5py.File(bad, "r+") as f:                   # valid chunks, wrong values
        m = f["cameras/left/mask"][1]
        m[0, 0] = 7                                   # a background pixel: no declared id's count changes
        f["cameras/left/mask"][1] = m
        m = f["cameras/left/mask"][2]
        m[0, 0] = 1                                   # one drill pixel more than px_count_visib says
        f["cameras/left/mask"][2] = m
        q = f["cameras/left/objects/phantom/quaternion_xyzw"]
        q[4] = 2 * q[4]
        f["cameras/right/objects/drill/T_cam_obj"][3] = np.eye(4)      # drill untracked in frame 3
        d = f["cameras/right/depth"][0]
        d[5, 5] = np.nan
        f["cameras/right/depth"][0] = d
    r = verify_dataset(bad)
    found = {(p.dataset, p.frame): p.message for p in r.problems}
    assert "mask ids outside the declared [1, 2]" in found[("/cameras/left/mask", 1)]
    assert "quaternion norm" in found[("/cameras/left/objects/phantom/quaternion_xyzw", 4)]
    assert "where the object is absent" in found[("/cameras/right/objects/drill/T_cam_obj", 3)]
    assert "NaN" in found[("/cameras/right/depth", 0)]
    assert "pixel counts differ from px_count_visib" in found[("/cameras/left/mask", 2)]
    assert len(r.problems) == 5, str(r)


def test_verify_names_a_damaged_or_missing_shard_and_an_unfinished_file(session_path, tmp_path):
    r = package_session(session_path, tmp_path / "s.h5", shard_frames=2, labels=sphere_labels, progress=False)
    corrupt_chunk(r.shards[2], "/cameras/right/mask", 1)                   # frame 4 + 1 of the set
    rep = verify_dataset(r.path)
    assert [(p.file, p.dataset, p.frame) for p in rep.problems] == [("s-00002.h5", "/cameras/right/mask", 5)], str(rep)
    r.shards[1].unlink()
    rep = verify_dataset(r.path)
    assert any(p.dataset == "/cameras/left/rgb" and p.frame == 2 and "s-00001.h5 is missing" in p.message
               for p in rep.problems), str(rep)
    with pytest.raises(DatasetError, match="shard file\\(s\\) s-00001.h5 missing"):
        FrameDataset(r.path, "left")
    part = tmp_path / "p.h5"
    shutil.copy(r.shards[0], part)
    with h5py.File(part, "r+") as f:
        f.attrs["complete"] = False
    assert any("not complete" in p.message for p in verify_dataset(part).problems)


def test_dataset_info_summarises_the_file(packaged, session_path, tmp_path):
    from pipelines.dataset import layout
    text = dataset_info(packaged["gzip"])
    level = layout.COMPRESSIONS["gzip"]["options"]["level"]
    for s in ("AMBF++ training set", f"compression: gzip (level {level}, shuffle, fletcher32); readable by plain h5py",
              "objects (mask id): drill 1, phantom 2", "camera left: 6 frames, 200×150 px",
              "drill (id 1): pose in 5/6 frames", "baseline 60.00 mm", "quaternion_order: xyzw", "units: length m, time s",
              "rgb            (6, 150, 200, 3)"):
        assert s in text, s
    bl = package_session(session_path, tmp_path / "b.h5", shard_frames=4, compression="blosc-lz4",
                         labels=sphere_labels, progress=False)
    text = dataset_info(bl.path)
    assert "readers must `import hdf5plugin`" in text and "master + 2 shards of 4 frames" in text
    assert "virtual" in text


def test_export_bop_layout_units_and_masks(packaged, tmp_path):
    out = tmp_path / "bop"
    res = export_bop(packaged["gzip"], out)
    assert set(res.scenes) == {"left", "right"} and res.n_images == 12 and res.n_instances == 2 * 6 + 2 * 5
    assert any("distorted" in w for w in res.warnings)
    ds = FrameDataset(packaged["gzip"], "left")
    scene = out / "train" / "000001"
    assert res.scenes["left"] == scene and res.scenes["right"].name == "000002"
    assert (out / "camera_left.json").exists() and (out / "camera_right.json").exists()
    cam = json.loads((scene / "scene_camera.json").read_text())
    gt = json.loads((scene / "scene_gt.json").read_text())
    info = json.loads((scene / "scene_gt_info.json").read_text())
    assert sorted(cam, key=int) == [str(i) for i in range(6)] and gt.keys() == info.keys() == cam.keys()
    assert set(cam["0"]) == {"cam_K", "depth_scale", "cam_R_w2c", "cam_t_w2c"} and cam["0"]["depth_scale"] == 0.1
    assert np.array_equal(np.reshape(cam["0"]["cam_K"], (3, 3)), ds.camera_info["K"])
    # stereo: the world is the left camera; the right scene's w2c is T_right_left (t in mm)
    assert np.array_equal(np.reshape(cam["0"]["cam_R_w2c"], (3, 3)), np.eye(3)) and cam["0"]["cam_t_w2c"] == [0, 0, 0]
    cam_r = json.loads((res.scenes["right"] / "scene_camera.json").read_text())["3"]
    with h5py.File(packaged["gzip"], "r") as f:
        T_rl = f["stereo/T_right_left"][()]
    assert np.allclose(np.reshape(cam_r["cam_R_w2c"], (3, 3)), T_rl[:3, :3])
    assert np.allclose(cam_r["cam_t_w2c"], T_rl[:3, 3] * 1e3)
    assert not (out / "models").exists() and any("no models/" in w for w in res.warnings)
    for i in range(6):
        item = ds[i]
        present = [n for n in ("drill", "phantom") if item["objects"][n]["present"]]
        assert [g["obj_id"] for g in gt[str(i)]] == [ds.object_ids[n] for n in present]
        for gt_id, (g, inf, name) in enumerate(zip(gt[str(i)], info[str(i)], present)):
            o = item["objects"][name]
            assert set(g) == {"cam_R_m2c", "cam_t_m2c", "obj_id"}
            assert set(inf) == {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract"}
            assert np.allclose(g["cam_t_m2c"], o["T_cam_obj"][:3, 3] * 1000.0)          # millimetres
            assert np.array_equal(np.reshape(g["cam_R_m2c"], (3, 3)), o["T_cam_obj"][:3, :3])
            assert inf["bbox_visib"] == o["bbox"].tolist() and inf["px_count_visib"] == o["px_count_visib"]
            assert inf["visib_fract"] == pytest.approx(o["visib_fract"])
            mask = cv2.imread(str(scene / "mask_visib" / f"{i:06d}_{gt_id:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert mask.dtype == np.uint8 and np.array_equal(mask > 0, item["mask"] == ds.object_ids[name])
            assert (mask > 0).sum() == inf["px_count_visib"]
        depth = cv2.imread(str(scene / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        mm = depth * cam[str(i)]["depth_scale"]
        assert np.abs(mm - item["depth"] * 1000.0).max() <= 0.05 + 1e-3 and (depth > 0).sum() > 100
        assert np.array_equal((depth > 0), item["depth"] > 0)
        rgb = cv2.imread(str(scene / "rgb" / f"{i:06d}.png"))
        assert np.array_equal(rgb[:, :, ::-1], item["rgb"])
    single = export_bop(packaged["gzip"], tmp_path / "one", camera_key="left", image_format="jpg")
    assert list(single.scenes) == ["left"] and (tmp_path / "one" / "camera.json").exists()
    assert (tmp_path / "one" / "train" / "000001" / "rgb" / "000000.jpg").exists()
    cj = json.loads((tmp_path / "one" / "camera.json").read_text())
    assert set(cj) == {"cx", "cy", "depth_scale", "fx", "fy", "height", "width"} and cj["width"] == 200
    with pytest.raises(DatasetError, match="does not fit a uint16 PNG"):
        export_bop(packaged["gzip"], tmp_path / "x", depth_scale=0.001)
    with pytest.raises(DatasetError, match="no camera 'middle'"):
        export_bop(packaged["gzip"], tmp_path / "x", camera_key="middle")


# --------------------------------------------------------------------------- bad inputs (fuzz faults)
from pipelines.errors import FileFormatError  # noqa: E402


def _edited(src, dst, edit):
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        edit(f)
    return dst


def _set(name, fn):
    def edit(f):
        a = f[name][()]
        f[name][...] = fn(a)
    return edit


def _nan_first(a):
    a = a.astype(np.float64) if a.dtype.kind != "f" else a.copy()
    a[0] = np.nan
    return a


BROKEN = {
    "T-nan": (_set("cameras/left/objects/phantom/T_cam_obj", _nan_first), "/cameras/left/objects/phantom/T_cam_obj"),
    "depth-nan": (_set("cameras/left/depth", _nan_first), "/cameras/left/depth"),
    "time-nan": (_set("cameras/left/time", _nan_first), "/cameras/left/time"),
    "quat-zero": (_set("cameras/left/objects/phantom/quaternion_xyzw", lambda q: np.where(np.arange(len(q))[:, None] == 0,
                                                                                          0.0, q)),
                  "/cameras/left/objects/phantom/quaternion_xyzw"),
    "T-scaled": (_set("cameras/left/objects/phantom/T_cam_obj",
                      lambda T: np.concatenate([T[:1] * np.diag([2, 2, 2, 1.0]), T[1:]])),
                 "/cameras/left/objects/phantom/T_cam_obj"),
    "rgb-shape": (lambda f: (f["cameras/left"].__delitem__("rgb"),
                             f["cameras/left"].create_dataset("rgb", data=np.zeros((6, 10, 10, 3), np.uint8))),
                  "/cameras/left/rgb"),
    "incomplete": (lambda f: f.attrs.__setitem__("complete", False), "/"),
    "K-nan": (lambda f: f["cameras/left"].attrs.__setitem__("K", np.full((3, 3), np.nan)), "/cameras/left"),
    "mask-undeclared": (_set("cameras/left/mask", lambda m: np.where(np.arange(len(m))[:, None, None] == 0, 9, m)),
                        "/cameras/left/mask"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_export_refuses_what_verify_refuses(packaged, tmp_path, case):
    edit, dataset = BROKEN[case]
    bad = _edited(packaged["gzip"], tmp_path / "bad.h5", edit)
    rep = verify_dataset(bad)
    assert not rep.ok and rep.problems[0].dataset == dataset, str(rep)
    assert rep.error_line().startswith(f"{bad}: {dataset}") and "\n" not in rep.error_line()
    out = tmp_path / "bop"
    with pytest.raises(DatasetError) as e:
        export_bop(bad, out)
    msg = str(e.value)
    assert str(bad) in msg and dataset in msg and "\n" not in msg
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad.h5"]


def test_export_refuses_a_master_with_a_missing_shard(session_path, tmp_path):
    r = package_session(session_path, tmp_path / "s.h5", shard_frames=4, labels=sphere_labels, progress=False)
    r.shards[1].unlink()
    with pytest.raises(DatasetError, match="shard file\\(s\\) s-00001.h5 missing"):
        export_bop(r.path, tmp_path / "bop")
    assert not (tmp_path / "bop").exists()


def test_export_depth_scale_must_keep_the_depths(packaged, tmp_path):
    out = tmp_path / "bop"
    with pytest.raises(DatasetError, match="does not fit a uint16 PNG at depth_scale 1e-300"):
        export_bop(packaged["gzip"], out, depth_scale=1e-300)
    with pytest.raises(DatasetError, match="rounds to 0 \\(no surface\\)"):
        export_bop(packaged["gzip"], out, depth_scale=1e300)
    for bad in (0, -1, float("nan"), float("inf"), "x"):
        with pytest.raises(DatasetError, match="depth_scale"):
            export_bop(packaged["gzip"], out, depth_scale=bad)
    assert not out.exists() and not list(tmp_path.iterdir())
    res = export_bop(packaged["gzip"], out, camera_key="left", depth_scale=1.0)        # 1 mm: fine
    depth = cv2.imread(str(res.scenes["left"] / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert depth.max() > 100


@pytest.mark.parametrize("split", ["../../escape", "/tmp/ambfpp_abs_escape_bop", "", ".", "..", "a/b"])
def test_export_split_must_be_a_plain_name(packaged, tmp_path, split):
    work = tmp_path / "w" / "x"
    work.mkdir(parents=True)
    with pytest.raises(DatasetError, match="split: expected a plain folder name"):
        export_bop(packaged["gzip"], work / "bop", split=split)
    assert not list(tmp_path.rglob("*.json")) and not list((tmp_path / "w" / "x").iterdir())
    assert not Path("/tmp/ambfpp_abs_escape_bop").exists()


@pytest.mark.parametrize("missing", ["cameras/left/rgb", "cameras/left/mask", "cameras/left/objects",
                                     "cameras/left/time", "cameras"])
def test_a_missing_dataset_is_named_in_one_line(packaged, tmp_path, missing):
    bad = _edited(packaged["gzip"], tmp_path / "bad.h5", lambda f: f.__delitem__(missing))
    want = "/" + missing
    for fn in (dataset_info, lambda p: export_bop(p, tmp_path / "bop")):
        with pytest.raises(FileFormatError) as e:
            fn(bad)
        assert isinstance(e.value, DatasetError)
        assert str(e.value).startswith(f"{bad}: {want}") and "missing" in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "bop").exists()
    rep = verify_dataset(bad)                         # verify lists it as a finding, no traceback
    assert not rep.ok and any(p.dataset == want and "missing" in p.message for p in rep.problems), str(rep)
    with pytest.raises(FileFormatError, match=want):
        FrameDataset(bad, "left")


def test_unreadable_files_raise_one_line_naming_the_file(session_path, tmp_path):
    folder = tmp_path / "d.h5"
    folder.mkdir()
    for fn in (dataset_info, verify_dataset, lambda p: export_bop(p, tmp_path / "bop")):
        with pytest.raises(DatasetError) as e:
            fn(folder)
        assert str(e.value) == f"{folder}: is a directory, expected an HDF5 training set (.h5)"
        with pytest.raises(DatasetError, match="no such file"):
            fn(tmp_path / "missing.h5")
        (tmp_path / "text.h5").write_text("not hdf5\n")
        with pytest.raises(DatasetError) as e:
            fn(tmp_path / "text.h5")
        assert str(e.value).startswith(f"{tmp_path / 'text.h5'}: cannot open as HDF5") and "\n" not in str(e.value)
    r = package_session(session_path, tmp_path / "s.h5", shard_frames=4, labels=sphere_labels, progress=False)
    data = r.shards[1].read_bytes()
    r.shards[1].write_bytes(data[:3000])               # a truncated shard
    for fn in (dataset_info, lambda p: export_bop(p, tmp_path / "bop")):
        with pytest.raises(FileFormatError) as e:
            fn(r.path)
        assert str(e.value).startswith(f"{r.shards[1]}: shard of {r.path}: does not open as HDF5")
        assert "\n" not in str(e.value)
    rep = verify_dataset(r.path)
    assert not rep.ok and rep.problems[0].file == "s-00001.h5"
    assert not (tmp_path / "bop").exists()


def test_a_damaged_chunk_leaves_no_export_and_an_earlier_export_intact(packaged, tmp_path):
    out = tmp_path / "bop"
    first = export_bop(packaged["gzip"], out, camera_key="left")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    bad = tmp_path / "bad.h5"
    shutil.copy(packaged["gzip"], bad)
    corrupt_chunk(bad, "/cameras/left/rgb", 3)
    for target in (tmp_path / "new", out):
        with pytest.raises(DatasetError) as e:
            export_bop(bad, target, camera_key="left")
        assert f"{bad}: /cameras/left/rgb frame 3" in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "new").exists()
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before     # untouched, no staging left
    assert sorted(p.name for p in out.iterdir()) == ["ambfpp_export.json", "camera.json", "train"]
    # a new export into the folder replaces that scene whole and keeps the other splits
    export_bop(packaged["gzip"], out, camera_key="left", split="test")
    again = export_bop(packaged["gzip"], out, camera_key="left", image_format="jpg")
    scene = again.scenes["left"]
    assert scene == first.scenes["left"] and not list((scene / "rgb").glob("*.png"))
    assert len(list((scene / "rgb").glob("*.jpg"))) == 6 and (out / "test" / "000001" / "scene_gt.json").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_the_export_writes_nothing_when_a_chunk_fails_after_verify(packaged, tmp_path, monkeypatch):
    from pipelines.dataset import tools
    real = tools._export_camera

    def failing(f, key, scene_dir, *a):
        real(f, key, scene_dir, *a)
        raise OSError(5, "Input/output error")      # a read error half-way (h5py raises OSError)
    monkeypatch.setattr(tools, "_export_camera", failing)
    with pytest.raises(FileFormatError) as e:
        export_bop(packaged["gzip"], tmp_path / "a" / "bop")
    assert str(e.value).startswith(f"{packaged['gzip']}: cannot read") and "\n" not in str(e.value)
    assert not (tmp_path / "a").exists()


# --------------------------------------------------------------------------- BOP models and undistortion
from pipelines.dataset.tools import model_diameter, model_info  # noqa: E402
from pipelines.render import session_labels  # noqa: E402


def test_model_diameter_is_the_largest_vertex_distance(rng=np.random.default_rng(3)):
    for P in (rng.normal(size=(300, 3)) * [30, 10, 5],                          # hull path
              np.column_stack([rng.uniform(-1, 1, (50, 2)), np.zeros(50)]),       # flat: Qhull refuses
              np.array([[0.0, 0, 0], [3, 4, 0]])):
        brute = np.sqrt(((P[:, None] - P[None]) ** 2).sum(axis=2)).max()
        assert model_diameter(P) == pytest.approx(brute, rel=1e-12)
    info = model_info(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10.0]]) + [1, -2, 3])
    assert info == pytest.approx({"diameter": 10 * 2 ** 0.5, "min_x": 1, "min_y": -2, "min_z": 3,
                                  "size_x": 10, "size_y": 10, "size_z": 10})


def _read_ply_header(path):
    lines = []
    with open(path, "rb") as fh:
        while (line := fh.readline().decode().strip()) != "end_header":
            lines.append(line)
    return lines


def test_export_bop_models_in_mm(packaged, session_path, tmp_path):
    import trimesh
    from pipelines.io.mesh import load_mesh
    out = tmp_path / "bop"
    res = export_bop(packaged["gzip"], out, camera_key="left", session=session_path)
    assert sorted(res.models) == [1, 2] and not any("models" in w for w in res.warnings)
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert sorted(info) == ["1", "2"]
    for oid, name in ((1, "drill"), (2, "phantom")):
        ply = out / "models" / f"obj_{oid:06d}.ply"
        assert res.models[oid] == ply
        head = _read_ply_header(ply)
        # the element and property forms bop_toolkit's inout.load_ply parses (types float / uchar / int)
        assert head[:2] == ["ply", "format ascii 1.0"]
        assert [h for h in head if h.startswith(("element", "property"))] == [
            "element vertex 4", "property float x", "property float y", "property float z", "property float nx",
            "property float ny", "property float nz", "element face 4", "property list uchar int vertex_indices"]
        mesh = trimesh.load(ply, process=False)                      # an independent reader
        src = load_mesh(Path(session_path).parent / "meshes" / f"{name}.ply", "mm")
        assert np.allclose(mesh.vertices, np.asarray(src.vertices) * 1e3, atol=1e-6)     # mm, as rendered
        assert np.array_equal(mesh.faces, np.asarray(src.triangles))
        assert np.allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1, atol=1e-5)
        V = np.asarray(mesh.vertices)
        assert info[str(oid)]["diameter"] == pytest.approx(np.sqrt(((V[:, None] - V[None]) ** 2).sum(2)).max(), rel=1e-6)
        assert info[str(oid)]["size_x"] == pytest.approx(np.ptp(V[:, 0]), rel=1e-6)
        assert info[str(oid)]["min_z"] == pytest.approx(V[:, 2].min(), abs=1e-6)
    meta = json.loads((out / "ambfpp_export.json").read_text())
    assert meta["models"] == {"1": "models/obj_000001.ply", "2": "models/obj_000002.ply"}
    # exporting into the folder again replaces models/ whole (a stale model goes) and leaves no staging
    (out / "models" / "obj_000009.ply").write_text("stale")
    export_bop(packaged["gzip"], out, camera_key="right", session=session_path)
    assert sorted(p.name for p in (out / "models").iterdir()) == ["models_info.json", "obj_000001.ply", "obj_000002.ply"]
    assert not [p for p in out.iterdir() if p.name.startswith(".")] and (out / "train" / "000002").is_dir()
    # the same from mesh files (units: the file's mesh_scale, mm here)
    meshes = {n: Path(session_path).parent / "meshes" / f"{n}.ply" for n in ("drill", "phantom")}
    again = export_bop(packaged["gzip"], tmp_path / "b2", camera_key="left", meshes=meshes)
    assert (tmp_path / "b2" / "models" / "obj_000002.ply").read_bytes() == (out / "models" / "obj_000002.ply").read_bytes()
    with pytest.raises(DatasetError, match="no mesh for phantom"):
        export_bop(packaged["gzip"], tmp_path / "b3", meshes={"drill": meshes["drill"]})
    with pytest.raises(DatasetError, match="no object.*tool"):
        export_bop(packaged["gzip"], tmp_path / "b3", meshes={**meshes, "tool": meshes["drill"]})
    assert not (tmp_path / "b3").exists()


def test_export_bop_refuses_a_session_that_does_not_match(packaged, session_path, tmp_path):
    import yaml
    other = tmp_path / "other"
    shutil.copytree(Path(session_path).parent, other)
    doc = yaml.safe_load((other / "session.yaml").read_text())
    doc["objects"]["phantom"]["id"] = 7
    (other / "session.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(DatasetError, match="object phantom has id 7, the training set .* 2"):
        export_bop(packaged["gzip"], tmp_path / "bop", session=other / "session.yaml")
    doc["objects"]["phantom"]["id"] = 2
    doc["objects"]["phantom"]["units"] = "m"
    (other / "session.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(DatasetError, match="phantom's mesh scale is 1.0, the training set's 0.001"):
        export_bop(packaged["gzip"], tmp_path / "bop", session=other)
    assert not (tmp_path / "bop").exists()


def _distorted_session(root, dist):
    """A 320×240 session whose objects (60 mm tetrahedra) sit off the optical axis, where lens
    distortion moves them by several pixels, with distortion coefficients ``dist``."""
    from pipelines.io import CameraModel, read_tum, write_camera_yaml, write_tum
    path = write_synthetic_session(root, n_frames=3, size=(320, 240), untracked=())
    tetra = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n" \
            "element face 4\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n60 0 0\n0 60 0\n0 0 60\n" \
            "3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"
    for name, shift in (("drill", [0.05, 0.05, 0.0]), ("phantom", [-0.10, -0.06, 0.0])):
        (root / "meshes" / f"{name}.ply").write_text(tetra)
        tr = read_tum(root / "poses" / f"left_{name}.tum")
        T = tr.T.copy()
        T[:, :3, 3] += shift
        write_tum(root / "poses" / f"left_{name}.tum", tr.times, T)
    K = np.array([[400.0, 0, 161.3], [0, 400.0, 118.4], [0, 0, 1]])
    write_camera_yaml(root / "calib" / "left.yaml", CameraModel(K, dist, 320, 240, name="left"))
    return path


def _centroid(m):
    ys, xs = np.nonzero(m)
    return np.array([xs.mean(), ys.mean()])


def test_export_bop_undistort_matches_a_pinhole_render(tmp_path):
    labels = session_labels("raycast")
    raw = package_session(_distorted_session(tmp_path / "raw", [-0.35, 0.12, 0.001, -0.001, 0.0]), tmp_path / "raw.h5",
                          labels=labels, progress=False).path
    pin = package_session(_distorted_session(tmp_path / "pin", [0.0] * 5), tmp_path / "pin.h5", labels=labels,
                          progress=False).path
    res = export_bop(raw, tmp_path / "und", undistort=True, session=tmp_path / "raw")
    plain = export_bop(raw, tmp_path / "dist")
    assert res.undistorted and not any("distorted" in w for w in res.warnings) and any("distorted" in w for w in plain.warnings)
    scene, dscene = res.scenes["left"], plain.scenes["left"]
    cam = json.loads((scene / "scene_camera.json").read_text())["0"]
    truth = FrameDataset(pin, "left")
    assert np.array_equal(np.reshape(cam["cam_K"], (3, 3)), truth.camera_info["K"])
    info = json.loads((scene / "scene_gt_info.json").read_text())
    moved = []
    for i in range(3):
        item = truth[i]
        depth = cv2.imread(str(scene / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED) * cam["depth_scale"]
        for gt_id, name in enumerate(("drill", "phantom")):
            o, inf = item["objects"][name], info[str(i)][gt_id]
            want = item["mask"] == truth.object_ids[name]
            got = cv2.imread(str(scene / "mask_visib" / f"{i:06d}_{gt_id:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            raw_m = cv2.imread(str(dscene / "mask_visib" / f"{i:06d}_{gt_id:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            assert want.sum() > 300
            assert (want & got).sum() / (want | got).sum() >= 0.9
            assert np.abs(_centroid(got) - _centroid(want)).max() <= 0.3
            moved.append(np.abs(_centroid(raw_m) - _centroid(want)).max())
            both = want & got
            assert np.median(np.abs(depth[both] - item["depth"][both] * 1e3)) <= 0.5            # mm
            assert inf["px_count_visib"] == got.sum() and inf["bbox_visib"][:2] == [int(np.nonzero(got)[1].min()),
                                                                                   int(np.nonzero(got)[0].min())]
            assert inf["px_count_all"] == pytest.approx(int(o["px_count_all"]), rel=0.05)
            assert np.abs(np.array(inf["bbox_obj"]) - o["bbox_obj"]).max() <= 2
            assert inf["visib_fract"] == pytest.approx(float(o["visib_fract"]), abs=0.05)
    assert max(moved) > 3 and np.median(moved) > 1       # without undistort: where the distorted camera saw them
    meta = json.loads((tmp_path / "und" / "ambfpp_export.json").read_text())
    assert meta["undistorted"] == ["left"] and any("estimated" in n for n in meta["notes"])


def test_export_bop_cli_models_and_undistort(packaged, session_path, tmp_path, capsys):
    from pipelines.cli import main
    out = tmp_path / "bop"
    assert main(["dataset", "export-bop", str(packaged["gzip"]), "--out", str(out), "--camera", "left",
                 "--session", str(session_path), "--undistort"]) == 0
    text = capsys.readouterr().out
    assert "2 models" in text and "(undistorted)" in text
    assert (out / "models" / "obj_000001.ply").exists() and (out / "models" / "models_info.json").exists()
    assert main(["dataset", "export-bop", str(packaged["gzip"]), "--out", str(tmp_path / "b2"),
                 "--mesh", "drill"]) == 2
    assert "--mesh: expected NAME=FILE" in capsys.readouterr().err
    assert main(["dataset", "export-bop", str(packaged["gzip"]), "--out", str(tmp_path / "b2"),
                 "--mesh", f"drill={Path(session_path).parent / 'meshes' / 'drill.ply'}"]) == 2
    assert "no mesh for phantom" in capsys.readouterr().err
