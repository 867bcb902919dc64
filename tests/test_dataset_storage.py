"""Storage faults of the packager (issue 12): a failed write (disk full, file too large) is one
line naming the file, with no final file and no crash; ``--resume`` checks the Fletcher-32
checksum of every chunk it keeps and writes damaged frames again; an output path that is a
directory is refused before anything is rendered."""

import errno
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipelines.cli import main
from pipelines.dataset import package_session, verify_dataset
from pipelines.dataset import writer
from pipelines.dataset.writer import _fletcher_ok, fletcher32
from pipelines.errors import DatasetError
from pipelines.samples.synthetic_dataset import sphere_labels, write_synthetic_session

from conftest import REPO
from test_dataset_writer import assert_same_contents

SIZE = (160, 120)


@pytest.fixture(scope="module")
def session_path(tmp_path_factory):
    return write_synthetic_session(tmp_path_factory.mktemp("sess"), n_frames=12, size=SIZE, stereo=True,
                                   untracked=(3,))


@pytest.fixture(scope="module")
def reference(session_path, tmp_path_factory):
    """The file an uninterrupted run writes (checkpoints every 2 frames, as the runs below)."""
    return package_session(session_path, tmp_path_factory.mktemp("ref") / "train.h5", labels=sphere_labels,
                           checkpoint_frames=2, progress=False).path


class Stop(Exception):
    """Raised by the labels source to interrupt a run."""


def labels_stopping_at(camera, frame):
    """sphere_labels that raise Stop when they reach (camera, frame) of the session (found by its
    image file, since shards get a slice of the session), under sphere_labels' name (resume
    compares it)."""
    def labels(session, key):
        for k, i, fl in sphere_labels(session, key):
            if k == camera and Path(session.cameras[k].files[i]).name == f"f{frame:04d}.png":
                raise Stop()
            yield k, i, fl
    labels.labels_source = f"{sphere_labels.__module__}.{sphere_labels.__qualname__}"
    return labels


def interrupted(session_path, out, camera="left", frame=7, **kw):
    """Run until (camera, frame) and return the .partial path (the frames before it are kept)."""
    with pytest.raises(Stop):
        package_session(session_path, out, labels=labels_stopping_at(camera, frame), checkpoint_frames=2,
                        progress=False, **kw)
    partial = out.with_name(out.name + ".partial")
    assert not out.exists() and (partial.exists() or kw.get("shard_frames"))
    return partial


def flip_byte(path, dataset, row, where=0.5):
    """Flip one byte inside the stored chunk of ``dataset`` that holds ``row`` (raw file bytes)."""
    with h5py.File(path, "r") as f:
        ds = f[dataset]
        info = ds.id.get_chunk_info_by_coord((row // ds.chunks[0] * ds.chunks[0],) + (0,) * (ds.ndim - 1))
    at = info.byte_offset + int((info.size - 4) * where)
    with open(path, "r+b") as fh:
        fh.seek(at)
        b = fh.read(1)
        fh.seek(at)
        fh.write(bytes([b[0] ^ 0x5A]))


# --------------------------------------------------------------------------- checksums
def test_fletcher32_is_the_checksum_hdf5_stores(tmp_path):
    rng = np.random.default_rng(0)
    with h5py.File(tmp_path / "c.h5", "w") as f:
        for i, (shape, dtype) in enumerate([((7, 33), np.uint8), ((5, 1001), np.uint16), ((3, 720), np.float64)]):
            a = rng.integers(0, 255, shape).astype(dtype) if dtype != np.float64 else rng.normal(size=shape)
            f.create_dataset(f"plain{i}", data=a, chunks=(1, shape[1]), fletcher32=True)
            f.create_dataset(f"gzip{i}", data=a, chunks=(2, shape[1]), fletcher32=True, compression="gzip",
                             shuffle=True)
        f.create_dataset("zeros", data=np.zeros((2, 50), np.uint8), chunks=(1, 50), fletcher32=True)
        f.create_dataset("ones", data=np.full((2, 4000), 255, np.uint8), chunks=(1, 4000), fletcher32=True)
    checked, odd = 0, 0
    with h5py.File(tmp_path / "c.h5", "r") as f:
        for name in f:
            ds = f[name]
            for k in range(ds.id.get_num_chunks()):
                info = ds.id.get_chunk_info(k)
                _, raw = ds.id.read_direct_chunk(info.chunk_offset)
                assert _fletcher_ok(raw), (name, k)
                damaged = bytearray(raw)
                damaged[len(raw) // 3] ^= 0x01
                assert not _fletcher_ok(bytes(damaged)), (name, k)
                checked += 1
                odd += (len(raw) - 4) % 2
    assert checked > 20 and odd > 0                     # odd lengths (gzip) are covered too
    assert fletcher32(b"") == 0 and fletcher32(bytes(10)) == 0
    assert fletcher32(b"\x01\x02") == (0x0102 << 16) | 0x0102


def test_the_stereo_datasets_are_compact_and_keep_their_shapes(reference):
    """Compact layout: their data go out with the metadata at a flush (no raw write to fail on close)."""
    with h5py.File(reference, "r") as f:
        shapes = {k: f["stereo"][k].shape for k in f["stereo"]}
        layouts = {k: f["stereo"][k].id.get_create_plist().get_layout() for k in f["stereo"]}
        assert float(f["stereo/baseline_m"][()]) > 0
    assert shapes == {"R": (3, 3), "T": (3,), "T_right_left": (4, 4), "baseline_m": ()}
    assert set(layouts.values()) == {h5py.h5d.COMPACT}


# --------------------------------------------------------------------------- resume
def test_resume_rewrites_a_kept_image_chunk_that_fails_its_checksum(session_path, reference, tmp_path):
    out = tmp_path / "train.h5"
    partial = interrupted(session_path, out)
    with h5py.File(partial, "r") as f:
        assert f["cameras/left"].attrs["frames_done"] == 7
    flip_byte(partial, "cameras/left/rgb", 3)
    r = package_session(session_path, out, labels=sphere_labels, resume=True, checkpoint_frames=2, progress=False)
    assert r.repaired == {"train.h5": [("left", 3)]}
    assert r.resumed_from == {"left": 3, "right": 0} and r.frames_written == 9 + 12
    assert "checksum failures on resume, written again: train.h5: left from frame 3" in r.summary()
    assert_same_contents(reference, out)
    assert verify_dataset(out).ok


def test_resume_rewinds_to_a_damaged_small_dataset_chunk(session_path, reference, tmp_path):
    out = tmp_path / "train.h5"
    partial = interrupted(session_path, out, camera="right", frame=9)
    with h5py.File(partial, "r") as f:
        assert f["cameras/left"].attrs["frames_done"] == 12 and f["cameras/right"].attrs["frames_done"] == 9
        step = f["cameras/right/objects/drill/T_cam_obj"].chunks[0]
    flip_byte(partial, "cameras/right/objects/drill/T_cam_obj", 0, where=0.2)
    r = package_session(session_path, out, labels=sphere_labels, resume=True, checkpoint_frames=2, progress=False)
    assert r.repaired == {"train.h5": [("right", 0)]} and step == 12      # one chunk holds every row
    assert r.resumed_from == {"left": 12, "right": 0}
    assert_same_contents(reference, out)


def test_a_clean_partial_resumes_without_repairs(session_path, reference, tmp_path):
    out = tmp_path / "train.h5"
    interrupted(session_path, out)
    r = package_session(session_path, out, labels=sphere_labels, resume=True, checkpoint_frames=2, progress=False)
    assert r.repaired == {} and r.resumed_from == {"left": 7, "right": 0}
    assert_same_contents(reference, out)


def test_resume_writes_again_a_complete_shard_that_fails_its_checksum(session_path, tmp_path):
    ref = package_session(session_path, tmp_path / "ref" / "s.h5", shard_frames=4, labels=sphere_labels,
                          progress=False)
    out = tmp_path / "run" / "s.h5"
    interrupted(session_path, out, camera="left", frame=9, shard_frames=4)     # in shard 2, after its frame 8
    assert (out.parent / "s-00001.h5").exists() and (out.parent / "s-00002.h5.partial").exists()
    flip_byte(out.parent / "s-00001.h5", "cameras/right/depth", 1)            # frame 5 of the session
    r = package_session(session_path, out, shard_frames=4, labels=sphere_labels, resume=True, progress=False)
    assert r.repaired == {"s-00001.h5": [("left", 4), ("right", 4)]}          # the shard is written again
    assert r.resumed_from == {"left": 4 + 1, "right": 4} and r.frames_written == 8 + 3 + 4
    for a, b in zip(ref.shards, r.shards):
        assert_same_contents(a, b)
    assert verify_dataset(out).ok


def test_resume_refuses_a_partial_file_that_does_not_open(session_path, tmp_path):
    out = tmp_path / "train.h5"
    partial = interrupted(session_path, out)
    with open(partial, "r+b") as fh:                 # the superblock is gone
        fh.write(bytes(64))
    with pytest.raises(DatasetError, match=r"train\.h5\.partial: cannot resume.*run without resume"):
        package_session(session_path, out, labels=sphere_labels, resume=True, progress=False)
    assert not out.exists()


# --------------------------------------------------------------------------- disk full
def fail_writes_after(monkeypatch, n_writes, code=errno.ENOSPC):
    """Make h5py dataset writes and the packager's direct chunk writes (image chunks compressed in
    its threads) raise OSError(code) from the (n_writes + 1)-th on, as a full disk does."""
    calls = []
    real_setitem, real_chunk = h5py.Dataset.__setitem__, writer._write_chunk

    def count(name):
        calls.append(name)
        if len(calls) > n_writes:
            raise OSError(code, f"Can't synchronously write data (file write failed: errno = {code}, "
                                f"error message = '{os.strerror(code)}')")

    def setitem(self, key, value):
        count(self.name)
        return real_setitem(self, key, value)

    def write_chunk(dsid, offset, data, mask):
        count(h5py.h5i.get_name(dsid).decode())
        return real_chunk(dsid, offset, data, mask)
    monkeypatch.setattr(h5py.Dataset, "__setitem__", setitem)
    monkeypatch.setattr(writer, "_write_chunk", write_chunk)
    return calls


def test_disk_full_is_one_error_naming_the_file_and_resume_finishes_it(session_path, reference, tmp_path,
                                                                       monkeypatch):
    out = tmp_path / "train.h5"
    partial = out.with_name("train.h5.partial")
    calls = fail_writes_after(monkeypatch, 40)       # frame 0 … some way into the left camera
    with pytest.raises(DatasetError) as e:
        package_session(session_path, out, labels=sphere_labels, checkpoint_frames=2, progress=False)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{out}.partial: cannot write (No space left on device)")
    assert "--resume" in msg and len(calls) == 41     # no write was tried after the failed one
    assert not out.exists()
    with h5py.File(partial, "r") as f, h5py.File(reference, "r") as ref:
        kept = int(f["cameras/left"].attrs["frames_done"])
        for name in ("rgb", "depth", "mask", "time", "objects/drill/T_cam_obj"):   # the kept frames are intact
            assert np.array_equal(f["cameras/left"][name][:kept], ref["cameras/left"][name][:kept], equal_nan=True)
    assert 0 < kept < 12
    monkeypatch.undo()
    r = package_session(session_path, out, labels=sphere_labels, resume=True, checkpoint_frames=2, progress=False)
    assert r.resumed_from["left"] == kept and r.repaired == {}
    assert_same_contents(reference, out)


def test_disk_full_at_the_start_leaves_nothing(session_path, tmp_path, monkeypatch):
    out = tmp_path / "train.h5"

    def no_room(*a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(h5py.Group, "create_group", no_room)
    with pytest.raises(DatasetError, match=r"train\.h5\.partial: cannot write \(No space left on device\).*"
                                           "nothing was kept"):
        package_session(session_path, out, labels=sphere_labels, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_disk_full_through_the_cli_is_one_line_and_exit_2(session_path, tmp_path, monkeypatch, capsys):
    out = tmp_path / "train.h5"
    fail_writes_after(monkeypatch, 25)
    rc = main(["package", str(session_path), "-o", str(out), "--backend", "raycast", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith(f"ambfpp: error: {out}.partial: cannot write (No space left on device)")
    assert not out.exists()


FSIZE_CHILD = '''
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)      # writes past the limit fail with EFBIG instead
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
from pipelines.cli import main
sys.exit(main(["package", sys.argv[2], "-o", sys.argv[3], "--backend", "raycast", "--no-progress",
               "--compression", "none"]))
'''


@pytest.fixture(scope="module")
def reference_raw(session_path, tmp_path_factory):
    """The uncompressed file of an uninterrupted CLI run (raycast labels)."""
    out = tmp_path_factory.mktemp("raw") / "train.h5"
    assert main(["package", str(session_path), "-o", str(out), "--backend", "raycast", "--no-progress",
                 "--compression", "none"]) == 0
    return out


@pytest.mark.parametrize("limit", [2_000, 60_000, 150_000, 700_000, 1_200_000])
def test_a_real_failed_write_exits_2_with_one_line_and_no_crash(session_path, reference_raw, tmp_path, limit):
    """HDF5 itself hits the file size limit (RLIMIT_FSIZE: the kernel refuses the write, as a full
    disk does) at the skeleton, at the first frames, later on: exit 2, one line, no traceback, no
    segfault, no final file. When the line says --resume, the partial file resumes into the file an
    uninterrupted run makes; otherwise nothing is left."""
    out = tmp_path / "train.h5"
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYOPENGL_PLATFORM": "osmesa"}
    p = subprocess.run([sys.executable, "-c", FSIZE_CHILD, str(limit), str(session_path), str(out)],
                       capture_output=True, text=True, env=env, timeout=300)
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2, p.stderr[-3000:]
    assert len(err) == 1 and "Traceback" not in p.stderr, p.stderr[-3000:]
    assert err[0].startswith(f"ambfpp: error: {out}.partial: cannot write (File too large)")
    assert not out.exists()
    partial = out.with_name("train.h5.partial")
    if "--resume" in err[0]:
        assert main(["package", str(session_path), "-o", str(out), "--backend", "raycast", "--no-progress",
                     "--compression", "none", "--resume"]) == 0
        assert_same_contents(reference_raw, out)
    else:
        assert "nothing was kept" in err[0] and not partial.exists()


# --------------------------------------------------------------------------- output path
def test_an_output_directory_is_refused_before_anything_is_rendered(session_path, tmp_path, capsys):
    calls = []

    def labels(session, key):
        calls.append(key)
        return sphere_labels(session, key)
    target = tmp_path / "out_dir"
    target.mkdir()
    with pytest.raises(DatasetError, match=r"out_dir: is a directory; the output must name the HDF5 file"):
        package_session(session_path, target, labels=labels, progress=False)
    assert calls == [] and sorted(p.name for p in tmp_path.iterdir()) == ["out_dir"]
    # the CLI refuses it before it even reads the session (here: a session that does not exist)
    assert main(["package", str(tmp_path / "no_such_session.yaml"), "-o", str(target), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "out_dir: is a directory" in err[0]
    assert not (tmp_path / "out_dir.partial").exists()


def test_labels_must_be_a_labels_source(session_path, tmp_path):
    with pytest.raises(DatasetError, match=r"session_labels\('pyrender'\)"):
        package_session(session_path, tmp_path / "x.h5", labels="pyrender", progress=False)
    with pytest.raises(DatasetError, match="no labels source"):
        package_session(session_path, tmp_path / "x.h5", progress=False)
    assert list(tmp_path.iterdir()) == []
