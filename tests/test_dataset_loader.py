"""Loader (pipelines.dataset.FrameDataset): a venv with only numpy + h5py, lazy per-process opening,
pickling, worker processes (spawn and fork), field selection and transforms."""

import json
import multiprocessing
import os
import pickle
import subprocess
import sys
import venv
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipelines.dataset import FRAME_FIELDS, OBJECT_FIELDS, FrameDataset, package_session
from pipelines.samples.synthetic_dataset import sphere_labels, write_synthetic_session
from pipelines.errors import DatasetError

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("open3d", "cv2", "pyrender", "scipy", "yaml", "matplotlib", "tqdm", "hdf5plugin", "OpenGL", "trimesh")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("loader")
    session = write_synthetic_session(root / "sess", n_frames=8, size=(160, 120), untracked=(5,))
    gz = package_session(session, root / "gz.h5", labels=sphere_labels, progress=False).path
    bl = package_session(session, root / "blosc.h5", compression="blosc-lz4", labels=sphere_labels, progress=False).path
    return {"gzip": gz, "blosc": bl}


@pytest.fixture(scope="session")
def bare_python(tmp_path_factory):
    """A venv (no system site-packages, no pip) whose only third-party packages are numpy and
    h5py, linked from this environment: built in well under a second and offline. (pip install
    numpy h5py into a fresh venv took 8.8 s here, with network.)"""
    import h5py as _h5py
    env = tmp_path_factory.mktemp("bare") / "venv"
    venv.EnvBuilder(with_pip=False, system_site_packages=False, symlinks=True).create(env)
    py = env / "bin" / "python"
    site = Path(subprocess.check_output([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                        text=True).strip())
    source = Path(np.__file__).parents[1]
    assert Path(_h5py.__file__).parents[1] == source
    for name in ("numpy", "numpy.libs", "h5py", "h5py.libs"):
        if (source / name).exists():
            (site / name).symlink_to(source / name)
    return py


BARE_SCRIPT = """
import importlib, json, sys
import pipelines.dataset as D
ds = D.FrameDataset(sys.argv[1], "left")
item = ds[6]
batch = D.loader.collate([ds[i] for i in (0, 6)])
loaded = sorted(m for m in %r if m in sys.modules)
missing = []
for m in ("cv2", "scipy", "yaml", "open3d", "hdf5plugin"):
    try:
        importlib.import_module(m)
    except ImportError:
        missing.append(m)
try:
    D.FrameDataset(sys.argv[2], "left")[0]
    blosc = "read"
except D.loader.DatasetError as e:
    blosc = str(e)
print(json.dumps({"loaded": loaded, "missing": missing, "n": len(ds), "blosc": blosc,
                  "rgb": int(item["rgb"].astype("int64").sum()), "depth": float(item["depth"].sum()),
                  "T": item["objects"]["drill"]["T_cam_obj"].tolist(), "bbox": item["objects"]["phantom"]["bbox"].tolist(),
                  "batch": list(batch["mask"].shape), "mask": str(item["mask"].dtype)}))
""" % (HEAVY,)


def test_loader_runs_with_only_numpy_and_h5py(bare_python, files):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    out = subprocess.run([bare_python, "-c", BARE_SCRIPT, str(files["gzip"]), str(files["blosc"])], env={**env, "PYTHONPATH": str(REPO)},
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert r["missing"] == ["cv2", "scipy", "yaml", "open3d", "hdf5plugin"]     # the venv really is bare
    assert r["loaded"] == []                                                 # and the loader pulled none in
    item = FrameDataset(files["gzip"], "left")[6]
    assert r["n"] == 8 and r["rgb"] == int(item["rgb"].astype(np.int64).sum())
    assert r["depth"] == float(item["depth"].sum())
    assert np.array_equal(r["T"], item["objects"]["drill"]["T_cam_obj"])
    assert r["bbox"] == item["objects"]["phantom"]["bbox"].tolist()
    assert r["batch"] == [2, 120, 160] and r["mask"] == "int64"
    assert "blosc-lz4" in r["blosc"] and "pip install hdf5plugin" in r["blosc"]


def test_hdf5plugin_is_imported_only_for_files_that_need_it(files):
    script = ("import sys, pipelines.dataset as D\n"
              "D.FrameDataset(sys.argv[1], 'left')[0]\n"
              "a = 'hdf5plugin' in sys.modules\n"
              "x = D.FrameDataset(sys.argv[2], 'left')[2]['depth']\n"
              "print(a, 'hdf5plugin' in sys.modules, float(x.sum()))\n")
    out = subprocess.run([sys.executable, "-c", script, str(files["gzip"]), str(files["blosc"])],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr
    before, after, s = out.stdout.split()
    assert (before, after) == ("False", "True")
    assert float(s) == float(FrameDataset(files["gzip"], "left")[2]["depth"].sum())


def assert_items_equal(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if k == "objects":
            for name in a[k]:
                assert_items_equal(a[k][name], b[k][name])
        else:
            assert np.array_equal(a[k], b[k], equal_nan=np.asarray(a[k]).dtype.kind == "f"), k


def test_pickling_keeps_the_path_not_the_handle(files):
    ds = FrameDataset(files["gzip"], "left")
    first = ds[0]
    assert ds._file is not None
    with pytest.raises(TypeError):
        pickle.dumps(ds._file)                  # an h5py handle does not pickle ...
    blob = pickle.dumps(ds)                     # ... so the dataset leaves it out
    assert len(blob) < 20_000 and b"h5py._hl" not in blob
    copy = pickle.loads(blob)
    assert copy._file is None and "_images" not in copy.__dict__
    assert_items_equal(copy[0], first)
    assert_items_equal(copy[-1], ds[7])


@pytest.mark.parametrize("method", ["spawn", "fork"])
def test_worker_processes_read_the_same_frames(files, method):
    ds = FrameDataset(files["blosc"], "left")
    if method == "fork":
        ds[0]                                   # opened in the parent: each child must reopen
    with ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context(method)) as ex:
        items = list(ex.map(ds.__getitem__, range(len(ds))))
    if method == "spawn":
        assert ds._file is None                 # only the workers opened the file
    local = FrameDataset(files["blosc"], "left")
    for i, item in enumerate(items):
        assert_items_equal(item, local[i])
    assert items[5]["objects"]["drill"]["present"] == np.False_
    assert np.isnan(items[5]["objects"]["drill"]["T_cam_obj"]).all()


def test_fields_transform_and_errors(files, tmp_path):
    ds = FrameDataset(files["gzip"], camera="left", fields=("rgb", "time", "T_cam_obj", "visib_fract"),
                      transform=lambda it: {**it, "rgb": it["rgb"].mean(axis=2)})
    item = ds[1]
    assert set(item) == {"rgb", "time", "objects"} and item["rgb"].shape == (120, 160)
    assert set(item["objects"]) == {"drill", "phantom"}
    assert set(item["objects"]["drill"]) == {"T_cam_obj", "visib_fract"}
    full = FrameDataset(files["gzip"], "left")[1]
    assert set(full) == set(FRAME_FIELDS) | {"objects"} and set(full["objects"]["drill"]) == set(OBJECT_FIELDS)
    assert np.array_equal(item["rgb"], full["rgb"].mean(axis=2)) and item["time"] == full["time"]
    assert full["rgb"].dtype == np.uint8 and full["depth"].dtype == np.float32 and full["mask"].dtype == np.int64
    assert ds.object_ids == {"drill": 1, "phantom": 2} and ds.keypoint_names == {"drill": ["tip"], "phantom": []}
    with h5py.File(files["gzip"], "r") as f:
        assert np.array_equal(ds.camera_info["K"], f["cameras/left"].attrs["K"])
    assert ds.attrs["objects"] == {"drill": 1, "phantom": 2} and ds.attrs["schema_version"] == 1
    rows = FrameDataset(files["gzip"], "left", fields=("rgb",))[2]
    assert set(rows) == {"rgb"}
    both = FrameDataset(files["gzip"], "left", fields=["mask", "objects"])[1]       # "objects": every object field
    assert set(both) == {"mask", "objects"} and set(both["objects"]["phantom"]) == set(OBJECT_FIELDS)
    with pytest.raises(DatasetError, match="unknown field.*'rgbd'"):
        FrameDataset(files["gzip"], fields=("rgbd",))
    with pytest.raises(DatasetError, match="no camera 'right'.*cameras: left"):
        FrameDataset(files["gzip"], camera="right")
    with pytest.raises(IndexError):
        ds[8]
    with h5py.File(tmp_path / "plain.h5", "w") as f:
        f["cameras/left/time"] = np.zeros(3)
    with pytest.raises(DatasetError, match="not an AMBF\\+\\+ training set"):
        FrameDataset(tmp_path / "plain.h5")
    with pytest.raises(DatasetError, match="cannot open as HDF5"):
        FrameDataset(REPO / "pyproject.toml")


# --------------------------------------------------------------------------- mask dtype, stereo pairs, batching
from pipelines.dataset.loader import StereoPairDataset, collate  # noqa: E402


@pytest.fixture(scope="module")
def stereo_file(tmp_path_factory):
    root = tmp_path_factory.mktemp("stereo")
    session = write_synthetic_session(root / "sess", n_frames=5, size=(96, 72), stereo=True, untracked=(2,))
    return package_session(session, root / "st.h5", labels=sphere_labels, progress=False).path


def test_mask_dtype_is_selectable_and_the_file_keeps_uint16(files):
    stored = h5py.File(files["gzip"], "r")["cameras/left/mask"]
    assert stored.dtype == np.uint16
    raw = stored[3]
    for dt in (None, "uint16", np.int32, "uint8"):
        ds = FrameDataset(files["gzip"], "left", fields=("mask",), **({} if dt is None else {"mask_dtype": dt}))
        m = ds[3]["mask"]
        assert m.dtype == np.dtype(dt or "int64") and ds.mask_dtype == m.dtype
        assert np.array_equal(m, raw) and raw.max() > 0
    with pytest.raises(DatasetError, match="mask_dtype: expected an integer numpy dtype.*float32"):
        FrameDataset(files["gzip"], "left", mask_dtype="float32")
    with pytest.raises(DatasetError, match="mask_dtype: expected an integer numpy dtype.*'mask'"):
        FrameDataset(files["gzip"], "left", mask_dtype="mask")
    with h5py.File(files["gzip"], "r") as f:
        assert json.loads(f.attrs["objects"]) == {"drill": 1, "phantom": 2}


def test_mask_dtype_too_small_for_the_ids_is_refused(tmp_path):
    import yaml
    session = write_synthetic_session(tmp_path / "sess", n_frames=2, size=(64, 48))
    doc = yaml.safe_load(session.read_text())
    doc["objects"]["phantom"]["id"] = 300
    session.write_text(yaml.safe_dump(doc))
    path = package_session(session, tmp_path / "ids.h5", labels=sphere_labels, progress=False).path
    with pytest.raises(DatasetError, match="mask_dtype uint8 cannot hold mask id 300"):
        FrameDataset(path, "left", mask_dtype="uint8")
    ds = FrameDataset(path, "left", mask_dtype="int16")
    assert ds.object_ids["phantom"] == 300 and 300 in np.unique(ds[0]["mask"]) and ds[0]["mask"].dtype == np.int16


def test_stereo_pairs_hold_both_cameras_and_the_extrinsics(stereo_file):
    pairs = StereoPairDataset(stereo_file)
    assert len(pairs) == 5 and pairs.cameras == ("left", "right")
    left, right = FrameDataset(stereo_file, "left"), FrameDataset(stereo_file, "right")
    with h5py.File(stereo_file, "r") as f:
        T_rl = f["stereo/T_right_left"][()]
    for i in (0, 2, -1):
        p = pairs[i]
        assert set(p) == {"left", "right", "stereo"}
        assert_items_equal(p["left"], left[i])
        assert_items_equal(p["right"], right[i])
        assert p["left"]["time"] == p["right"]["time"]
        assert np.array_equal(p["stereo"]["T_right_left"], T_rl) and p["stereo"]["baseline_m"] == pytest.approx(0.06)
        assert np.allclose(p["stereo"]["R"] @ np.zeros(3) + p["stereo"]["T"], T_rl[:3, 3])
    # the labels agree with the extrinsics: T_right_obj = T_right_left @ T_left_obj
    p = pairs[1]
    for name in ("drill", "phantom"):
        assert np.allclose(T_rl @ p["left"]["objects"][name]["T_cam_obj"], p["right"]["objects"][name]["T_cam_obj"],
                           atol=1e-9)
    swapped = StereoPairDataset(stereo_file, left="right", right="left", fields=["rgb"], mask_dtype="uint16")
    assert_items_equal(swapped[3]["left"], {"rgb": right[3]["rgb"]})
    times = StereoPairDataset(stereo_file, fields=["time"], transform=lambda p: p["right"]["time"] - p["left"]["time"])
    assert [times[i] for i in range(5)] == [0.0] * 5
    copy = pickle.loads(pickle.dumps(pairs))
    assert_items_equal(copy[4]["right"], right[4])
    with pytest.raises(DatasetError, match="same camera 'left'"):
        StereoPairDataset(stereo_file, left="left", right="left")
    with pytest.raises(DatasetError, match="no camera 'middle'"):
        StereoPairDataset(stereo_file, right="middle")


def test_stereo_pairs_refuse_unpaired_frames(stereo_file, tmp_path):
    import shutil
    bad = tmp_path / "unpaired.h5"
    shutil.copy(stereo_file, bad)
    with h5py.File(bad, "r+") as f:
        f["cameras/right/time"][3] += 0.004
    with pytest.raises(DatasetError, match="frame 3 of 'left'.*4.000 ms apart.*time_tolerance 1 ms"):
        StereoPairDataset(bad)
    assert len(StereoPairDataset(bad, time_tolerance=0.01)) == 5
    with pytest.raises(DatasetError, match="no camera 'right'"):
        StereoPairDataset(files_left_only(tmp_path))


def files_left_only(tmp_path):
    session = write_synthetic_session(tmp_path / "mono", n_frames=2, size=(64, 48))
    return package_session(session, tmp_path / "mono.h5", labels=sphere_labels, progress=False).path


def test_numpy_batching(stereo_file):
    ds = FrameDataset(stereo_file, "left")
    items = [ds[i] for i in (4, 0, 2)]
    b = collate(items)
    assert b["rgb"].shape == (3, 72, 96, 3) and b["rgb"].dtype == np.uint8
    assert b["mask"].shape == (3, 72, 96) and b["mask"].dtype == np.int64 and b["time"].shape == (3,)
    assert b["objects"]["drill"]["T_cam_obj"].shape == (3, 4, 4)
    assert b["objects"]["phantom"]["keypoints_px"].shape == (3, 0, 2)
    assert b["objects"]["drill"]["present"].tolist() == [True, True, False]
    for k, item in enumerate(items):
        assert np.array_equal(b["depth"][k], item["depth"]) and b["time"][k] == item["time"]
    pb = collate([StereoPairDataset(stereo_file)[i] for i in range(2)])
    assert pb["right"]["rgb"].shape == (2, 72, 96, 3) and pb["stereo"]["T_right_left"].shape == (2, 4, 4)
    with pytest.raises(DatasetError, match="no items"):
        collate([])
    with pytest.raises(DatasetError, match="rgb: shapes differ"):
        collate([items[0], {**items[1], "rgb": items[1]["rgb"][:10]}])
    with pytest.raises(DatasetError, match="items differ at objects/drill"):
        collate([items[0], {**items[1], "objects": {**items[1]["objects"], "drill": {}}}])


def test_torch_dataloader(stereo_file):
    torch = pytest.importorskip("torch")
    ds = FrameDataset(stereo_file, "left")
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2, shuffle=False)
    batches = list(loader)
    assert [len(b["time"]) for b in batches] == [2, 2, 1]
    b = batches[0]
    assert b["mask"].dtype == torch.int64 and tuple(b["rgb"].shape) == (2, 72, 96, 3)
    assert torch.nn.functional.cross_entropy(torch.zeros(2, 3, 72, 96), b["mask"].clamp(max=2)).item() > 0
    assert np.array_equal(b["depth"][1].numpy(), ds[1]["depth"])
    assert b["objects"]["drill"]["T_cam_obj"].shape == (2, 4, 4) and b["objects"]["drill"]["present"].dtype == torch.bool
    pairs = torch.utils.data.DataLoader(StereoPairDataset(stereo_file), batch_size=5, num_workers=2)
    pb = next(iter(pairs))
    assert tuple(pb["right"]["mask"].shape) == (5, 72, 96) and tuple(pb["stereo"]["T_right_left"].shape) == (5, 4, 4)
