"""The packager's parallel pipeline (pipelines.dataset.writer): label worker processes (masks and
depth through shared memory), image chunks compressed in threads and stored with
write_direct_chunk, a worker that dies, parts of a session (package_part) and rectified frames
(package --rectify)."""

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from pipelines import geometry as g
from pipelines.dataset import FrameDataset, package_session, verify_dataset
from pipelines.dataset.writer import _fletcher_ok, _verify_chunks, package_part
from pipelines.errors import DatasetError
from pipelines.samples.synthetic_dataset import sphere_labels, write_synthetic_session

from conftest import REPO
from test_dataset_writer import assert_same_contents

SIZE = (160, 120)


@pytest.fixture(scope="module")
def session_path(tmp_path_factory):
    return write_synthetic_session(tmp_path_factory.mktemp("sess"), n_frames=9, size=SIZE, stereo=True,
                                   untracked=(4,))


@pytest.fixture(scope="module")
def reference(session_path, tmp_path_factory):
    """Everything in this process (workers=1), checkpoints every 2 frames."""
    return package_session(session_path, tmp_path_factory.mktemp("ref") / "train.h5", labels=sphere_labels,
                           workers=1, checkpoint_frames=2, progress=False).path


def shared_memory_segments():
    return {p.name for p in Path("/dev/shm").glob("psm_*")}


def test_two_workers_write_the_same_file_as_one_process(session_path, reference, tmp_path):
    before = shared_memory_segments()
    r = package_session(session_path, tmp_path / "w2.h5", labels=sphere_labels, workers=2, checkpoint_frames=2,
                        progress=False)
    assert r.frames_written == 18
    assert_same_contents(reference, r.path)
    assert verify_dataset(r.path).ok
    assert not shared_memory_segments() - before              # the frame slots are freed


def test_direct_chunks_read_back_as_the_plain_h5py_writes_do(reference, tmp_path):
    """Every image chunk was compressed in Python (shuffle, deflate, Fletcher-32) and stored with
    write_direct_chunk: HDF5 reads it back bit-identical to the same array written through h5py
    with the same filters, its checksum is the one HDF5 computes, and resume's verification finds
    nothing wrong."""
    plain = tmp_path / "plain.h5"
    with h5py.File(reference, "r") as f, h5py.File(plain, "w") as out:
        for key in f["cameras"]:
            for name in ("rgb", "depth", "mask"):
                ds = f["cameras"][key][name]
                assert ds.compression == "gzip" and ds.fletcher32
                copy = out.create_dataset(f"{key}/{name}", shape=ds.shape, dtype=ds.dtype, chunks=ds.chunks,
                                          compression="gzip", compression_opts=ds.compression_opts,
                                          shuffle=ds.shuffle, fletcher32=True)
                data = ds[()]
                for i in range(ds.shape[0]):
                    copy[i] = data[i]                              # the plain way: HDF5 filters it
                for i in range(ds.shape[0]):
                    mask, ours = ds.id.read_direct_chunk((i,) + (0,) * (ds.ndim - 1))
                    _, theirs = copy.id.read_direct_chunk((i,) + (0,) * (ds.ndim - 1))
                    assert mask == 0 and _fletcher_ok(ours) and _fletcher_ok(theirs)
                    assert zlib.decompress(ours[:-4]) == zlib.decompress(theirs[:-4])   # same shuffled bytes
                    assert np.array_equal(ds[i], copy[i])
        done = {k: int(gr.attrs["frames_done"]) for k, gr in f["cameras"].items()}
        assert _verify_chunks(f, reference, done) == {}


CRASH_HELPER = '''
import os, signal
from pipelines.samples.synthetic_dataset import sphere_labels


class Labels:
    """sphere_labels that kill their worker process (or raise an input error) at one frame of the
    session (found by its image file, since workers get every n-th frame)."""
    labels_source = "sphere"

    def __init__(self, camera, frame, how):
        self.camera, self.frame, self.how = camera, frame, how

    def __call__(self, session, key):
        for k, i, fl in sphere_labels(session, key):
            if k == self.camera and os.path.basename(session.cameras[k].files[i]) == f"f{self.frame:04d}.png":
                if self.how == "kill":
                    os.kill(os.getpid(), signal.SIGKILL)
                if self.how == "block":
                    signal.pause()
                from pipelines.errors import FileFormatError
                raise FileFormatError(session.cameras[k].files[i], None, "unreadable image (test)")
            yield k, i, fl
'''


@pytest.fixture
def crash_labels(tmp_path, monkeypatch):
    (tmp_path / "crashhelper.py").write_text(CRASH_HELPER)
    monkeypatch.syspath_prepend(str(tmp_path))
    from crashhelper import Labels
    return Labels


def test_a_worker_that_dies_is_one_error_and_resume_finishes_the_file(session_path, reference, tmp_path,
                                                                      crash_labels):
    out = tmp_path / "train.h5"
    with pytest.raises(DatasetError) as e:
        package_session(session_path, out, labels=crash_labels("right", 5, "kill"), workers=2, checkpoint_frames=2,
                        progress=False)
    msg = str(e.value)
    assert "\n" not in msg and "label worker" in msg and "was killed by signal SIGKILL" in msg
    assert "--resume" in msg and str(out) + ".partial" in msg
    # the frames it sent before it died (right 1 and 3: frame i goes to worker i mod 2) may not have
    # left its queue: the error names the first missing one, never one after the frame it died on
    missing = int(msg.split("while labelling camera right frame ")[1].split(";")[0])
    assert 1 <= missing <= 5
    assert not out.exists()
    with h5py.File(out.with_name("train.h5.partial"), "r") as f:
        assert not f.attrs["complete"] and f["cameras/left"].attrs["frames_done"] == 9
        assert f["cameras/right"].attrs["frames_done"] == missing          # every frame before that one
    sphere = crash_labels("none", -1, "none")
    r = package_session(session_path, out, labels=sphere, workers=2, resume=True, checkpoint_frames=2,
                        progress=False)
    assert r.resumed_from == {"left": 9, "right": missing} and r.frames_written == 9 - missing
    assert_same_contents(reference, out, skip_attrs=("created_utc", "labels_source"))


def test_an_input_error_in_a_worker_leaves_nothing(session_path, tmp_path, crash_labels):
    from pipelines.errors import FileFormatError
    out = tmp_path / "train.h5"
    with pytest.raises(FileFormatError, match=r"f0003\.png: unreadable image \(test\)"):
        package_session(session_path, out, labels=crash_labels("left", 3, "error"), workers=2, progress=False)
    assert not list(tmp_path.glob("train.h5*"))


KILL_PARENT = '''
import multiprocessing, sys
from crashhelper import Labels
from pipelines.dataset import package_session

def progress(done, total):
    print(" ".join(str(p.pid) for p in multiprocessing.active_children()), flush=True)

package_session(sys.argv[1], sys.argv[2], labels=Labels("left", 6, "block"), workers=2, checkpoint_frames=2,
                progress=progress)
'''


def test_workers_exit_when_the_packager_is_killed(session_path, tmp_path, crash_labels):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)])}
    child = subprocess.Popen([sys.executable, "-c", KILL_PARENT, str(session_path), str(tmp_path / "t.h5")],
                             env=env, stdout=subprocess.PIPE, text=True)
    lines = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x.strip()) for x in child.stdout] + [lines.put(None)],
                     daemon=True).start()
    pids = lines.get(timeout=120)
    assert pids, "the packager exited early"
    pids = [int(p) for p in pids.split()]
    assert len(pids) >= 2
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=60)
    deadline = time.monotonic() + 10
    alive = pids
    while alive and time.monotonic() < deadline:
        alive = [p for p in alive if Path(f"/proc/{p}").exists() and "zombie" not in _state(p)]
        time.sleep(0.1)
    assert not alive, f"worker processes {alive} outlived the packager"
    assert not (tmp_path / "t.h5").exists()


def _state(pid):
    try:
        return Path(f"/proc/{pid}/status").read_text().split("State:")[1].split("\n")[0].lower()
    except (OSError, IndexError):
        return "zombie"


def test_a_part_is_one_complete_file_of_those_rows(session_path, reference, tmp_path):
    r = package_part(session_path, tmp_path / "part.h5", "right", 3, 7, labels=sphere_labels, workers=2)
    assert r.n_frames == {"right": 4} and r.frames_written == 4
    with h5py.File(r.path, "r") as f, h5py.File(reference, "r") as ref:
        assert json.loads(f.attrs["part"]) == {"cameras": ["right"], "frames": [3, 7]}
        assert json.loads(f.attrs["cameras"]) == ["right"] and bool(f.attrs["complete"])
        assert list(f["cameras"]) == ["right"]
        gr = f["cameras/right"]
        assert gr.attrs["first_frame"] == 3 and gr.attrs["n_frames"] == 4 and gr.attrs["frames_done"] == 4
        for name in ("rgb", "depth", "mask", "time", "source_index", "objects/drill/T_cam_obj",
                     "objects/drill/keypoints_px"):
            assert np.array_equal(gr[name][()], ref["cameras/right"][name][3:7], equal_nan=True), name
    assert verify_dataset(r.path).ok
    whole = package_part(session_path, tmp_path / "tail.h5", ["left", "right"], 6, None, labels=sphere_labels,
                         workers=1)
    assert whole.n_frames == {"left": 3, "right": 3}
    with pytest.raises(DatasetError, match="first frame 9 is past the last frame of camera left"):
        package_part(session_path, tmp_path / "x.h5", "left", 9, 12, labels=sphere_labels)
    with pytest.raises(DatasetError, match="no camera 'middle'"):
        package_part(session_path, tmp_path / "x.h5", "middle", 0, 2, labels=sphere_labels)
    with pytest.raises(DatasetError, match="workers must be a positive integer"):
        package_session(session_path, tmp_path / "x.h5", labels=sphere_labels, workers=0)


# --------------------------------------------------------------------------- rectified frames
def write_stereo_toy(root, n=3):
    """A distorted stereo pair looking at the toy drill and phantom (tests/session_support), whose
    frame images are the raw labels themselves (grey levels per object), and its rectification
    (cv2.stereoRectify) as a stereo YAML. Returns (session.yaml, stereo.yaml)."""
    import open3d as o3d
    import session_support as ss

    from pipelines.io import CameraModel, write_camera_yaml, write_frames_csv, write_stereo_yaml, write_tum
    from pipelines.render import render_session
    W, H = 320, 240
    root = Path(root)
    for d in ("meshes", "left", "right"):
        (root / d).mkdir(parents=True, exist_ok=True)
    o3d.io.write_triangle_mesh(str(root / "meshes" / "drill.stl"), ss.drill_mesh_mm())
    o3d.io.write_triangle_mesh(str(root / "meshes" / "phantom.ply"), ss.phantom_mesh_mm())
    K = {"left": np.array([[410.0, 0, 158.3], [0, 405.0, 122.1], [0, 0, 1]]),
         "right": np.array([[402.0, 0, 163.9], [0, 399.0, 117.4], [0, 0, 1]])}
    dist = {"left": np.array([-0.08, 0.02, 0.001, -0.0005, 0.0]), "right": np.array([-0.06, 0.015, -0.0008, 0.0004, 0.0])}
    T_right_left = g.make_transform(g.so3_exp([0.01, -0.06, 0.02]), [-0.06, 0.002, 0.001])
    T_ph, T_dr = ss.poses(n)
    times = 1000.0 + np.arange(n) / 30.0
    doc = {"name": "stereo_toy", "cameras": {}, "poses": {},
           "objects": {"drill": {"mesh": "meshes/drill.stl", "units": "mm", "id": 1,
                                 "keypoints": {"tip": [0.0, 0.0, ss.TIP_MM / 1e3]}},
                       "phantom": {"mesh": "meshes/phantom.ply", "units": "mm", "id": 2}}}
    cams = {k: CameraModel(K[k], dist[k], W, H, name=k) for k in ("left", "right")}
    for key, T in (("left", np.eye(4)), ("right", T_right_left)):
        write_camera_yaml(root / f"{key}.yaml", cams[key])
        write_frames_csv(root / key / "frames.csv", [f"f{i:04d}.png" for i in range(n)], times)
        write_tum(root / f"{key}_drill.tum", times, T @ T_dr)
        write_tum(root / f"{key}_phantom.tum", times, T @ T_ph)
        doc["cameras"][key] = {"camera": f"{key}.yaml", "frames": f"{key}/frames.csv"}
        doc["poses"][key] = {"drill": f"{key}_drill.tum", "phantom": f"{key}_phantom.tum"}
    from pipelines.io import write_session_yaml
    path = write_session_yaml(root / "session.yaml", doc)
    for key, i, fl in render_session(path, backend="raycast", progress=False):
        grey = np.where(fl.mask == 1, 200, np.where(fl.mask == 2, 110, 20)).astype(np.uint8)
        cv2.imwrite(str(root / key / f"f{i:04d}.png"), np.repeat(grey[:, :, None], 3, axis=2))
    from pipelines.camera.calibrate import stereo_doc_from_cameras
    stereo = write_stereo_yaml(root / "stereo.yaml", stereo_doc_from_cameras(cams["left"], cams["right"], T_right_left,
                                                                             alpha=0))
    return path, stereo


def test_rectified_frames_line_up_and_their_labels_match_the_images(tmp_path):
    from pipelines.io import read_stereo_yaml
    from pipelines.render import session_labels
    session_path, stereo_path = write_stereo_toy(tmp_path / "toy")
    st = read_stereo_yaml(stereo_path)
    r = package_session(session_path, tmp_path / "rect.h5", labels=session_labels("raycast"), rectify=stereo_path,
                        workers=1, progress=False)
    with h5py.File(r.path, "r") as f:
        info = json.loads(f.attrs["rectification"])
        assert info["source"] == "stereo.yaml" and np.allclose(info["P2"], st["P2"])
        for key, n in (("left", "1"), ("right", "2")):
            a = f["cameras"][key].attrs
            assert bool(a["rectified"]) and np.array_equal(a["K"], st["P" + n][:, :3])
            assert not np.any(a["distortion"]) and np.array_equal(a["R"], st["R" + n])
        assert np.allclose(f["stereo/R"][()], np.eye(3), atol=1e-9)           # rectified frames: only a baseline
    left, right = FrameDataset(r.path, "left"), FrameDataset(r.path, "right")
    checked = 0
    for i in range(len(left)):
        a, b = left[i], right[i]
        tip_l, tip_r = a["objects"]["drill"]["keypoints_px"][0], b["objects"]["drill"]["keypoints_px"][0]
        assert abs(tip_l[1] - tip_r[1]) < 0.5 and tip_l[0] - tip_r[0] > 5       # same row, disparity > 0
        for item in (a, b):
            for oid, level in ((1, 200), (2, 110)):
                seen = np.abs(item["rgb"][:, :, 0].astype(int) - level) < 30
                lab = item["mask"] == oid
                if lab.sum() < 200:                                   # the drill leaves the right view
                    continue
                iou = (seen & lab).sum() / (seen | lab).sum()
                assert iou > 0.88, (i, oid, iou)                     # 1-px edges of a 14-px wide drill differ
                checked += 1
    assert checked >= 10
    raw = package_session(session_path, tmp_path / "raw.h5", labels=session_labels("raycast"), workers=1,
                          progress=False)
    with h5py.File(raw.path, "r") as f:                          # the raw file says so too
        assert f.attrs["rectification"] == "" and not f["cameras/left"].attrs["rectified"]
    with pytest.raises(DatasetError, match="cannot resume: rectification"):
        os.replace(raw.path, tmp_path / "rect2.h5.partial")
        package_session(session_path, tmp_path / "rect2.h5", labels=session_labels("raycast"), rectify=stereo_path,
                        resume=True, workers=1, progress=False)
