"""Packager (pipelines.dataset.writer): round trips, layout attributes, compressions, shards with a
VDS master, atomic writes and resume after SIGKILL."""

import json
import os
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path

import h5py
import numpy as np
import pytest

import pipelines
from pipelines import geometry
from pipelines.dataset import FrameDataset, layout, package_session, verify_dataset
from pipelines.samples.synthetic_dataset import sphere_labels, write_synthetic_session
from pipelines.dataset.writer import read_rgb
from pipelines.errors import DatasetError
from pipelines.session import read_session

REPO = Path(__file__).resolve().parents[1]
SIZE = (320, 240)


@pytest.fixture(scope="module")
def session_path(tmp_path_factory):
    return write_synthetic_session(tmp_path_factory.mktemp("sess"), n_frames=10, size=SIZE, stereo=True,
                                   untracked=(3, 9))


@pytest.fixture(scope="module")
def packaged(session_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "train.h5"
    return package_session(session_path, out, labels=sphere_labels, progress=False)


def all_datasets(path):
    """{dataset path: array} of every dataset (VDS read through) and {object path: attrs}."""
    data, attrs = {}, {}
    with h5py.File(path, "r") as f:
        import hdf5plugin  # noqa: F401
        f.visititems(lambda name, obj: data.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        def grab(name, obj):
            attrs[name] = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in obj.attrs.items()}
        grab("/", f)
        f.visititems(grab)
    return data, attrs


def assert_same_contents(a, b, skip_attrs=("created_utc",)):
    da, aa = all_datasets(a)
    db, ab = all_datasets(b)
    assert sorted(da) == sorted(db)
    for k in da:
        assert da[k].dtype == db[k].dtype and np.array_equal(da[k], db[k], equal_nan=da[k].dtype.kind == "f"), k
    assert sorted(aa) == sorted(ab)
    for k in aa:
        x = {n: v for n, v in aa[k].items() if n not in skip_attrs}
        y = {n: v for n, v in ab[k].items() if n not in skip_attrs}
        assert x.keys() == y.keys(), k
        for n in x:
            u, v = np.asarray(x[n]), np.asarray(y[n])
            assert np.array_equal(u, v, equal_nan=u.dtype.kind == "f"), (k, n)


def test_round_trip_synthetic_labels(session_path, packaged):
    session = read_session(session_path)
    for key, cam in session.cameras.items():
        ds = FrameDataset(packaged.path, camera=key)
        assert len(ds) == len(cam) == 10
        for (k, i, fl), path in zip(sphere_labels(session, key), cam.files):
            item = ds[i]
            assert np.array_equal(item["rgb"], read_rgb(path, *SIZE))
            assert np.array_equal(item["depth"], fl.depth) and np.array_equal(item["mask"], fl.mask)
            assert item["time"] == cam.times[i] and item["source_index"] == i
            for j, name in enumerate(fl.objects):
                o = item["objects"][name]
                assert bool(o["present"]) == bool(fl.present[j]) == np.isfinite(cam.poses[name][i]).all()
                if fl.present[j]:
                    assert np.array_equal(o["T_cam_obj"], cam.poses[name][i])          # exact, float64
                    assert np.allclose(o["quaternion_xyzw"], geometry.matrix_to_quat(cam.poses[name][i, :3, :3]),
                                       atol=1e-15)
                    assert o["quaternion_xyzw"][3] >= 0
                    assert np.array_equal(o["translation_m"], cam.poses[name][i, :3, 3])
                else:
                    assert np.isnan(o["T_cam_obj"]).all() and np.isnan(o["keypoints_px"]).all()
                    assert (o["bbox"] == -1).all() and o["visib_fract"] == 0
                assert o["visib_fract"] == np.float32(fl.visib_fract[j])
                assert np.array_equal(o["bbox"], fl.bbox_visib[j]) and np.array_equal(o["bbox_obj"], fl.bbox_obj[j])
                assert o["px_count_visib"] == fl.px_visib[j] and o["px_count_all"] == fl.px_all[j]
            kp = item["objects"]["drill"]["keypoints_px"]
            assert kp.shape == (1, 2)
            assert np.array_equal(kp, fl.keypoints[:1].astype(np.float32), equal_nan=True)
            assert item["objects"]["phantom"]["keypoints_px"].shape == (0, 2)
    assert verify_dataset(packaged.path).ok


def test_file_attributes_document_the_layout(session_path, packaged):
    session = read_session(session_path)
    with h5py.File(packaged.path, "r") as f:
        a = f.attrs
        assert a["schema"] == layout.SCHEMA and a["schema_version"] == layout.SCHEMA_VERSION
        assert a["creator_version"] == pipelines.__version__ and a["session_hash"] == session.hash
        assert json.loads(a["units"]) == {"length": "m", "time": "s", "depth": "m", "pixel": "px", "angle": "rad"}
        conv = json.loads(a["conventions"])
        assert "xyzw" in conv["quaternion_order"] and "OpenCV" in conv["camera_axes"]
        assert conv["rgb_channel_order"] == "RGB" and "p_cam = T_cam_obj @ p_obj" in conv["T_cam_obj"]
        assert json.loads(a["objects"]) == {"drill": 1, "phantom": 2}
        assert json.loads(a["compression"])["name"] == "gzip" and not a["requires_hdf5plugin"]
        assert a["layout"] == layout.__doc__ and "/cameras/<key>/" in a["layout"] and bool(a["complete"])
        g = f["cameras/left"]
        cam = session.cameras["left"].model
        assert np.array_equal(g.attrs["K"], cam.K) and np.array_equal(g.attrs["distortion"], cam.dist)
        assert np.array_equal(g.attrs["P"], cam.P) and list(g.attrs["image_size"]) == [SIZE[0], SIZE[1]]
        assert g.attrs["distortion_model"] == "plumb_bob" and not g.attrs["rectified"]
        for name, shape, dtype in (("rgb", (10, 240, 320, 3), np.uint8), ("depth", (10, 240, 320), np.float32),
                                   ("mask", (10, 240, 320), np.uint16)):
            ds = g[name]
            assert ds.shape == shape and ds.dtype == dtype and ds.chunks == (1,) + shape[1:]
            assert ds.compression == "gzip" and ds.compression_opts == 1 and ds.fletcher32
            assert ds.shuffle == (np.dtype(dtype).itemsize > 1)
        og = g["objects/drill"]
        assert og.attrs["id"] == 1 and json.loads(og.attrs["keypoint_names"]) == ["tip"]
        assert np.allclose(og.attrs["keypoints_obj_m"], [[0, 0, 0.115]])
        assert og["T_cam_obj"].shape == (10, 4, 4) and og["bbox"].dtype == np.int32
        assert og["keypoints_px"].dtype == np.float32 and og["present"].dtype == bool
        st = f["stereo"]
        assert np.array_equal(st["T_right_left"][()], session.stereo["T_right_left"])
        assert st["baseline_m"][()] == pytest.approx(0.06) and st.attrs["right_camera"] == "right"


@pytest.mark.parametrize("compression", ["gzip", "lzf", "blosc-lz4", "zstd", "none"])
def test_every_compression_round_trips(compression, session_path, packaged, tmp_path):
    r = package_session(session_path, tmp_path / "c.h5", compression=compression, labels=sphere_labels, progress=False)
    assert_same_contents(packaged.path, r.path, skip_attrs=("created_utc", "compression", "requires_hdf5plugin"))
    with h5py.File(r.path, "r") as f:
        assert json.loads(f.attrs["compression"])["name"] == compression
        assert bool(f.attrs["requires_hdf5plugin"]) == (compression in ("blosc-lz4", "zstd"))
        plist = f["cameras/left/depth"].id.get_create_plist()
        filters = [plist.get_filter(i)[0] for i in range(plist.get_nfilters())]
    expect = {"gzip": [2, 1, 3], "lzf": [2, 32000, 3], "blosc-lz4": [32001, 3], "zstd": [2, 32015, 3], "none": [3]}
    assert filters == expect[compression]           # shuffle 2, deflate 1, fletcher32 3, lzf, blosc, zstd


def test_shards_with_vds_master_read_as_one_file(session_path, packaged, tmp_path):
    r = package_session(session_path, tmp_path / "sharded.h5", shard_frames=4, compression="lzf",
                        labels=sphere_labels, progress=False)
    assert [p.name for p in r.shards] == ["sharded-00000.h5", "sharded-00001.h5", "sharded-00002.h5"]
    assert_same_contents(packaged.path, r.path, skip_attrs=("created_utc", "compression", "shards", "shard_frames"))
    with h5py.File(r.path, "r") as f:
        assert f["cameras/left/rgb"].is_virtual and f["cameras/right/objects/drill/T_cam_obj"].is_virtual
        assert json.loads(f.attrs["shards"]) == [p.name for p in r.shards] and f.attrs["shard_frames"] == 4
    with h5py.File(r.shards[2], "r") as f:         # a shard reads on its own: frames 8, 9
        g = f["cameras/left"]
        assert g.attrs["first_frame"] == 8 and list(g["source_index"][()]) == [8, 9]
        assert f.attrs["shard_index"] == 2 and f.attrs["shard_count"] == 3
    cwd = os.getcwd()
    try:                                            # shards are found beside the master, not in the cwd
        os.chdir(REPO)
        a, b = FrameDataset(packaged.path, "right")[9], FrameDataset(r.path, "right")[9]
    finally:
        os.chdir(cwd)
    assert np.array_equal(a["rgb"], b["rgb"]) and np.array_equal(a["objects"]["drill"]["bbox"], b["objects"]["drill"]["bbox"])
    assert verify_dataset(r.path).ok


KILL_HELPER = '''
import os, threading
from pipelines.samples.synthetic_dataset import sphere_labels

def labels(session, key):
    block_at = int(os.environ.get("AMBFPP_BLOCK_AT", "-1"))
    for k, i, fl in sphere_labels(session, key):
        if key == "left" and i == block_at:
            threading.Event().wait()        # never comes back: the parent kills this process
        yield k, i, fl
'''

KILL_CHILD = '''
import sys
from killhelper import labels
from pipelines.dataset import package_session
package_session(sys.argv[1], sys.argv[2], labels=labels, checkpoint_frames=2,
                progress=lambda done, total: print(done, flush=True))
'''


def test_sigkill_leaves_no_final_file_and_resume_gives_the_same_file(session_path, tmp_path, monkeypatch):
    (tmp_path / "killhelper.py").write_text(KILL_HELPER)
    monkeypatch.syspath_prepend(str(tmp_path))
    from killhelper import labels
    ref = package_session(session_path, tmp_path / "ref" / "train.h5", labels=labels, checkpoint_frames=2, progress=False)

    out = tmp_path / "run" / "train.h5"
    env = {**os.environ, "AMBFPP_BLOCK_AT": "6", "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)])}
    child = subprocess.Popen([sys.executable, "-c", KILL_CHILD, str(session_path), str(out)], env=env,
                             stdout=subprocess.PIPE, text=True)
    lines = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x.strip()) for x in child.stdout] + [lines.put(None)], daemon=True).start()
    seen = []
    while "4" not in seen:                         # checkpoint after frame 4; frames 4 and 5 are on their way
        seen.append(lines.get(timeout=120))
        assert seen[-1] is not None, f"packager exited early: {seen}"
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=60)
    assert child.returncode == -signal.SIGKILL
    assert not out.exists()                        # nothing that looks complete at the final path
    partial = out.with_name(out.name + ".partial")
    with h5py.File(partial, "r") as f:
        assert not f.attrs["complete"] and f["cameras/left"].attrs["frames_done"] == 4

    r = package_session(session_path, out, labels=labels, resume=True, checkpoint_frames=2, progress=False)
    assert r.resumed_from == {"left": 4, "right": 0} and r.frames_written == 16
    assert out.exists() and not partial.exists()
    assert_same_contents(ref.path, out)
    assert verify_dataset(out).ok
    again = package_session(session_path, out, labels=labels, resume=True, progress=False)
    assert again.frames_written == 0 and again.resumed_from == {"left": 10, "right": 10}


def test_resume_refuses_a_partial_file_of_another_session(session_path, tmp_path):
    other = write_synthetic_session(tmp_path / "other", n_frames=4, size=SIZE)
    out = tmp_path / "t.h5"
    r = package_session(other, out, labels=sphere_labels, progress=False)
    os.replace(r.path, out.with_name("t.h5.partial"))         # a finished file posing as a partial one
    with pytest.raises(DatasetError, match="session_hash"):
        package_session(session_path, out, labels=sphere_labels, resume=True, progress=False)
    assert not out.exists()


def test_bad_arguments_and_labels_are_named(session_path, tmp_path):
    with pytest.raises(DatasetError, match="unknown compression 'bzip2'"):
        package_session(session_path, tmp_path / "x.h5", compression="bzip2", labels=sphere_labels)
    with pytest.raises(DatasetError, match="shard_frames"):
        package_session(session_path, tmp_path / "x.h5", shard_frames=0, labels=sphere_labels)

    def swapped(session, key):                      # object order differs from the session's
        for k, i, fl in sphere_labels(session, key):
            fl.objects = fl.objects[::-1]
            yield k, i, fl
    with pytest.raises(DatasetError, match="camera left frame 0: labels list objects"):
        package_session(session_path, tmp_path / "y.h5", labels=swapped, progress=False)

    def short(session, key):
        for k, i, fl in sphere_labels(session, key):
            if i < 3:
                yield k, i, fl
    with pytest.raises(DatasetError, match="stopped after frame 2"):
        package_session(session_path, tmp_path / "z.h5", labels=short, progress=False)
    assert not (tmp_path / "y.h5").exists() and not (tmp_path / "z.h5").exists()
    # an input error (labels that stop, a bad frame) leaves nothing at the output path
    assert not (tmp_path / "z.h5.partial").exists() and not (tmp_path / "y.h5.partial").exists()


def test_an_interrupted_run_keeps_its_partial_file_and_resumes(session_path, tmp_path):
    def interrupted(session, key):                  # Ctrl-C after 3 frames: not an input error
        for k, i, fl in sphere_labels(session, key):
            if i == 3:
                raise KeyboardInterrupt
            yield k, i, fl
    interrupted.labels_source = "sphere"
    sphere = lambda session, key: sphere_labels(session, key)      # noqa: E731
    sphere.labels_source = "sphere"
    out = tmp_path / "i.h5"
    with pytest.raises(KeyboardInterrupt):
        package_session(session_path, out, labels=interrupted, progress=False, checkpoint_frames=1)
    assert not out.exists() and out.with_name("i.h5.partial").exists()
    with h5py.File(out.with_name("i.h5.partial"), "r") as f:
        assert int(f["cameras/left"].attrs["frames_done"]) == 3
    r = package_session(session_path, out, labels=sphere, resume=True, progress=False)
    assert r.resumed_from["left"] == 3 and verify_dataset(r.path).ok


def test_real_renderer_round_trip(tmp_path):
    from session_support import make_toy_session

    from pipelines.render import render_session, session_labels
    path, gt = make_toy_session(tmp_path / "toy", n_frames=3)
    session = read_session(path)
    r = package_session(session, tmp_path / "toy.h5", labels=session_labels("raycast"), progress=False)
    ds = FrameDataset(r.path, "left")
    for key, i, fl in render_session(session, backend="raycast", progress=False):
        item = ds[i]
        assert np.array_equal(item["mask"], fl.mask) and np.array_equal(item["depth"], fl.depth)
        assert (item["mask"] == 1).sum() == fl.px_visib[0]
        assert (fl.px_visib[0] > 0) == gt["drill_tracked"][i]            # untracked in the last frame
        for j, name in enumerate(fl.objects):
            o = item["objects"][name]
            assert np.array_equal(o["T_cam_obj"], fl.T_cam_obj[j], equal_nan=True)
            assert np.array_equal(o["bbox"], fl.bbox_visib[j]) and o["visib_fract"] == np.float32(fl.visib_fract[j])
        assert np.array_equal(item["objects"]["drill"]["keypoints_px"], fl.keypoints.astype(np.float32), equal_nan=True)
        if gt["drill_tracked"][i]:
            assert np.allclose(item["objects"]["drill"]["T_cam_obj"], gt["T_cam_drill"][i], atol=1e-9)  # via TUM text
    with h5py.File(r.path, "r") as f:
        assert f.attrs["labels_source"] == "raycast"
    assert verify_dataset(r.path).ok
