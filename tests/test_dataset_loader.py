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
                  "T": item["objects"]["drill"]["T_cam_obj"].tolist(), "bbox": item["objects"]["phantom"]["bbox"].tolist()}))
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
    assert full["rgb"].dtype == np.uint8 and full["depth"].dtype == np.float32 and full["mask"].dtype == np.uint16
    assert ds.object_ids == {"drill": 1, "phantom": 2} and ds.keypoint_names == {"drill": ["tip"], "phantom": []}
    with h5py.File(files["gzip"], "r") as f:
        assert np.array_equal(ds.camera_info["K"], f["cameras/left"].attrs["K"])
    assert ds.attrs["objects"] == {"drill": 1, "phantom": 2} and ds.attrs["schema_version"] == 1
    rows = FrameDataset(files["gzip"], "left", fields=("rgb",))[2]
    assert set(rows) == {"rgb"}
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
