"""Many sessions on Dask (pipelines.dataset.distributed): a real LocalCluster of worker processes
writes one shard per task, each session gets a VDS master that reads as one training set and
passes verify; a worker killed mid-shard has its task re-run and the set comes out complete."""

import dataclasses
import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipelines.dataset import FrameDataset, package_session, verify_dataset
from pipelines.dataset.distributed import package_shard, package_sessions, plan_tasks
from pipelines.errors import DatasetError
from pipelines.samples.synthetic_dataset import sphere_labels, write_synthetic_session
from pipelines.session import read_session

distributed = pytest.importorskip("distributed")

SIZE = (160, 120)


class DieOnce:
    """A labels source that kills its worker process (``os._exit``) after two frames the first
    time any worker runs it (the marker file is made with O_EXCL, so exactly once), after writing
    in the marker the ``.partial`` files then in ``out_dir``; later runs are sphere_labels."""

    labels_source = "sphere-die-once"

    def __init__(self, marker, out_dir):
        self.marker, self.out_dir = str(marker), str(out_dir)

    def __call__(self, session, key):
        try:
            fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            yield from sphere_labels(session, key)
            return
        for n, item in enumerate(sphere_labels(session, key)):
            if n == 2:
                partials = sorted(p.name for p in Path(self.out_dir).glob("*.partial"))
                os.write(fd, json.dumps({"pid": os.getpid(), "partials": partials}).encode())
                os.fsync(fd)
                os._exit(1)
            yield item


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as c:
        yield c


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """Two sessions named alike in folders named alike: stereo 10 frames, mono 7 frames."""
    root = tmp_path_factory.mktemp("sessions")
    a = write_synthetic_session(root / "x" / "sess", n_frames=10, size=SIZE, stereo=True, untracked=(3,))
    b = write_synthetic_session(root / "y" / "sess", n_frames=7, size=SIZE, seed=1)
    return [a, b]


@pytest.fixture(scope="module")
def references(sessions, tmp_path_factory):
    """Each session packaged into one file by package_session, for comparison."""
    out = tmp_path_factory.mktemp("ref")
    return [package_session(s, out / f"{i}.h5", labels=sphere_labels, progress=False).path
            for i, s in enumerate(sessions)]


def assert_same_frames(master, reference):
    with h5py.File(reference, "r") as f:
        cameras = list(f["cameras"])
    for cam in cameras:
        a, b = FrameDataset(master, camera=cam, mask_dtype="uint16"), FrameDataset(reference, camera=cam,
                                                                                  mask_dtype="uint16")
        assert len(a) == len(b)
        for i in range(len(a)):
            x, y = a[i], b[i]
            for k in ("rgb", "depth", "mask", "time", "source_index"):
                assert np.array_equal(x[k], y[k]), (cam, i, k)
            for o in y["objects"]:
                for k, v in y["objects"][o].items():
                    assert np.array_equal(x["objects"][o][k], v, equal_nan=True), (cam, i, o, k)


def test_two_sessions_shards_and_masters(cluster, sessions, references, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "sess-left-00001.h5.partial").write_bytes(b"left by a dead worker")   # overwritten, never used
    calls = []
    r = package_sessions(sessions, out, labels=sphere_labels, scheduler=cluster, frames_per_task=4,
                         progress=lambda done, total: calls.append((done, total)))
    assert [s.path.name for s in r.sessions] == ["sess.h5", "sess-2.h5"]
    assert r.tasks == 3 + 3 + 2 and calls[-1] == (8, 8) and len(calls) == 8
    assert r.workers == 2 and r.frames_written == 27
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["sess.h5", "sess-2.h5"] + [f"sess-{c}-{i:05d}.h5" for c in ("left", "right") for i in range(3)]
        + [f"sess-2-left-{i:05d}.h5" for i in range(2)])                    # no .partial left
    for res, ref in zip(r.sessions, references):
        rep = verify_dataset(res.path)
        assert rep.ok, str(rep)
        assert_same_frames(res.path, ref)
    with h5py.File(out / "sess.h5", "r") as f:
        assert json.loads(f.attrs["shards"]) == [p.name for p in r.sessions[0].shards]
        assert f["cameras/right/rgb"].is_virtual and f.attrs["complete"]
    with h5py.File(out / "sess-right-00002.h5", "r") as f:                 # a shard reads on its own
        assert json.loads(f.attrs["cameras"]) == ["right"] and list(f["cameras"]) == ["right"]
        assert list(f["cameras/right/source_index"][()]) == [8, 9]

    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*-0000*.h5")}
    again = package_sessions(sessions, out, labels=sphere_labels, scheduler=cluster, frames_per_task=4,
                             resume=True, progress=False)
    assert again.frames_written == 0                                       # complete shards are kept
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*-0000*.h5")} == before
    assert all(verify_dataset(s.path).ok for s in again.sessions)


def test_killed_worker_task_is_rerun(cluster, sessions, references, tmp_path):
    out, marker = tmp_path / "out", tmp_path / "died"
    r = package_sessions(sessions[:1], out, labels=DieOnce(marker, out), scheduler=cluster, frames_per_task=5,
                         progress=False)
    died = json.loads(marker.read_text())                                  # a worker died mid-shard...
    assert len(died["partials"]) >= 1 and all(p.startswith("sess-") for p in died["partials"])
    with pytest.raises(ProcessLookupError):
        os.kill(died["pid"], 0)                                            # that worker process is gone
    assert not list(out.glob("*.partial"))                                 # ...its half shard was replaced
    rep = verify_dataset(r.sessions[0].path)
    assert rep.ok and rep.n_frames == {"left": 10, "right": 10}, str(rep)
    assert_same_frames(r.sessions[0].path, references[0])


def test_failed_task_names_the_file_and_spares_other_sessions(cluster, sessions, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(Path(sessions[1]).parent, bad)
    (bad / "left" / "f0005.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match=r"1 of 2 sessions not packaged .*f0005\.png: unreadable image") as e:
        package_sessions([sessions[0], bad], out, labels=sphere_labels, scheduler=cluster.scheduler_address,
                         frames_per_task=4, retries=0, progress=False)
    assert "\n" not in str(e.value)
    assert verify_dataset(out / "sess.h5").ok                              # the good session is finished
    assert not (out / "bad.h5").exists() and not list(out.glob("*.partial"))


def test_local_cluster_started_here(sessions, references, tmp_path, capsys):
    r = package_sessions(sessions[1:], tmp_path, labels=sphere_labels, n_workers=1, frames_per_task=100)
    assert r.workers == 1 and r.tasks == 1
    assert "Dask dashboard: " in capsys.readouterr().err
    assert verify_dataset(r.sessions[0].path).ok
    assert_same_frames(r.sessions[0].path, references[1])


def test_plan_tasks_cover_every_frame_once(sessions, tmp_path):
    s = read_session(sessions[0])
    tasks = plan_tasks(s, sessions[0], tmp_path, "sess", 3)
    for key in s.cameras:
        ranges = [(t.first, t.end) for t in tasks if t.camera == key]
        assert ranges == [(0, 3), (3, 6), (6, 9), (9, 10)]
        assert {t.count for t in tasks if t.camera == key} == {4}


def test_worker_refuses_a_session_that_changed(sessions, tmp_path):
    task = plan_tasks(read_session(sessions[1]), sessions[1], tmp_path, "sess", 10)[0]
    with pytest.raises(DatasetError, match="differs from the one the run was planned with"):
        package_shard(dataclasses.replace(task, session_hash="0" * 64), "gzip", sphere_labels)
    assert not list(tmp_path.iterdir())


def test_bad_arguments_refused_before_any_work(sessions, tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    cases = [
        (dict(sessions=sessions, out_dir=tmp_path, labels=sphere_labels, frames_per_task=0), "frames_per_task"),
        (dict(sessions=sessions, out_dir=f, labels=sphere_labels), "is a file"),
        (dict(sessions=[sessions[0], Path(sessions[0]).parent], out_dir=tmp_path, labels=sphere_labels),
         "given twice"),
        (dict(sessions=sessions, out_dir=tmp_path, labels=None), "no labels source"),
        (dict(sessions=sessions, out_dir=tmp_path, labels=sphere_labels, compression="brotli"), "unknown compression"),
        (dict(sessions=[], out_dir=tmp_path, labels=sphere_labels), "no session"),
        (dict(sessions=[read_session(sessions[0])], out_dir=tmp_path, labels=sphere_labels),
         "expected session.yaml paths"),
        (dict(sessions=sessions, out_dir=tmp_path, labels=sphere_labels, scheduler=42), "scheduler: expected"),
        (dict(sessions=sessions, out_dir=tmp_path, labels=sphere_labels, scheduler="tcp://a:1", n_workers=2),
         "n_workers is for the LocalCluster"),
    ]
    for kwargs, match in cases:
        with pytest.raises(DatasetError, match=match):
            package_sessions(progress=False, **kwargs)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_rectified_sessions_match_package_session(cluster, sessions, tmp_path):
    ref = package_session(sessions[0], tmp_path / "ref.h5", labels=sphere_labels, rectify=True, progress=False).path
    r = package_sessions(sessions[:1], tmp_path / "out", labels=sphere_labels, scheduler=cluster, frames_per_task=6,
                         rectify=True, progress=False)
    master = r.sessions[0].path
    assert verify_dataset(master).ok
    assert_same_frames(master, ref)
    with h5py.File(master, "r") as m, h5py.File(ref, "r") as f:
        assert m.attrs["rectification"] == f.attrs["rectification"] != ""
        for key in ("left", "right"):
            for a in ("K", "P", "R", "rectified"):
                assert np.array_equal(m["cameras"][key].attrs[a], f["cameras"][key].attrs[a]), (key, a)
        assert np.array_equal(m["stereo/T_right_left"][()], f["stereo/T_right_left"][()])


def test_cli_packages_several_sessions_on_a_scheduler(cluster, sessions, tmp_path):
    """`ambfpp package A B -o DIR --scheduler ADDRESS` writes a verified master per session;
    --shard-frames is refused on Dask with one line."""
    from pipelines.cli import main
    out = tmp_path / "out"
    rc = main(["package", str(sessions[0]), str(sessions[1]), "-o", str(out), "--scheduler",
               cluster.scheduler_address, "--backend", "raycast", "--frames-per-task", "4", "--no-progress"])
    assert rc in (0, None)
    masters = [out / "sess.h5", out / "sess-2.h5"]
    for m in masters:
        assert verify_dataset(m).ok, verify_dataset(m)
    assert len(FrameDataset(masters[0], camera="left")) == 10
    assert main(["package", str(sessions[0]), str(sessions[1]), "-o", str(tmp_path / "o2"), "--shard-frames", "3",
                 "--scheduler", cluster.scheduler_address]) == 2
    assert not (tmp_path / "o2").exists()
