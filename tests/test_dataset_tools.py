"""Dataset tools: dataset_info, verify_dataset (good files, damaged chunks, wrong contents, missing
shards) and export_bop (BOP-scenewise keys, millimetres, depth_scale, masks)."""

import json
import shutil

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
    text = dataset_info(packaged["gzip"])
    for s in ("AMBF++ training set", "compression: gzip (level 4, shuffle, fletcher32); readable by plain h5py",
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
    assert set(cam["0"]) == {"cam_K", "depth_scale"} and cam["0"]["depth_scale"] == 0.1
    assert np.array_equal(np.reshape(cam["0"]["cam_K"], (3, 3)), ds.camera_info["K"])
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
