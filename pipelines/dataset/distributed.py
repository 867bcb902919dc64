"""Many sessions on Dask: sessions and frame ranges split into tasks, one HDF5 shard per task,
joined per session by a virtual-dataset (HDF5 VDS) master that reads as one training set.

How a run goes (:func:`package_sessions`):

* the client (this process) reads every session (YAML, calibrations, frame lists, poses: no
  frame images, no meshes) and cuts each camera's frames into ranges of ``frames_per_task``;
  each range is one task that writes one shard ``<stem>-<camera>-<index>.h5`` in the output
  folder. What travels to a worker is the task's arguments only: the session path, its hash,
  the camera, the frame range, the shard path, the compression name and the labels source
  (a small picklable object). Frames and meshes never travel: each worker reads them from
  disk, so session folders and the output folder must be on storage every worker sees at the
  same path (and the ambfpp package, with the labels backend, installed on every worker);
* a task re-reads the session on its worker and checks its hash (the client and the worker must
  see the same files), then writes its shard with :func:`pipelines.dataset.writer.package_part`
  in the worker process (inputs checked first through the labels source's ``check``: the frame
  images of its range, the meshes; ``<shard>.partial``, fsync, renamed into place when complete).
  A task is idempotent: a ``.partial`` left by a worker that died is deleted and the shard
  written again from the start, never continued or used. Dask re-runs the task of a worker that dies (up to
  the scheduler's ``distributed.scheduler.allowed-failures``, default 3) and one that raises
  (``retries``);
* when every shard of a session is in, the client writes the session's master ``<stem>.h5``
  (a VDS over the shards, with the writer's master writer: the file ``package --shard-frames``
  makes, here over per-camera shards), so a master only ever names complete, renamed shards. A
  session whose tasks fail gets no master; the other sessions are finished and one
  :class:`DatasetError` then names the failures.

``resume=True`` keeps shards already complete from an earlier run (same session hash, labels
source, compression and split; every chunk through its Fletcher-32 checksum) instead of writing
them again.
"""

import os
import re
import sys
import time
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import AmbfppError, DatasetError
from . import layout as L
from . import writer as W

#: frames of one camera per task (one shard): 10 s of a 30 fps camera
FRAMES_PER_TASK = 300
#: times Dask re-runs a task that raised (a worker that dies is re-run by the scheduler's
#: ``allowed-failures`` rule instead)
RETRIES = 2


@dataclass(frozen=True)
class ShardTask:
    """One task: camera ``camera`` of the session at ``session`` (a session.yaml path, absolute)
    with hash ``session_hash``, frames [first, end), written to the shard ``shard`` (absolute
    path); ``index`` / ``count``: the shard's place among that camera's shards."""

    session: str
    session_hash: str
    camera: str
    first: int
    end: int
    shard: str
    index: int
    count: int


@dataclass
class ShardResult:
    """What one task did: ``shard`` path, ``camera``, ``frames`` in it, ``frames_written`` in this
    run (0 when a complete shard was kept), ``bytes`` on disk, ``seconds`` on the worker,
    ``worker`` (the worker's address, '' outside Dask)."""

    shard: str
    camera: str
    frames: int
    frames_written: int
    bytes: int
    seconds: float
    worker: str = ""


@dataclass
class SessionsResult:
    """What :func:`package_sessions` wrote: ``sessions`` (a :class:`pipelines.dataset.writer.
    PackageResult` per session, ``path`` its master, ``seconds`` the sum of its tasks' seconds on
    the workers), ``tasks`` (count), ``workers`` (count when
    the run ended), ``dashboard`` (the Dask dashboard address, '' when none), ``seconds`` (wall
    clock, start-up included) and ``shard_results`` (a :class:`ShardResult` per task)."""

    sessions: list
    tasks: int
    workers: int
    dashboard: str
    seconds: float
    shard_results: list = field(default_factory=list)

    @property
    def frames_written(self):
        return sum(r.frames_written for r in self.sessions)

    def summary(self):
        """Lines for the CLI: one per session, then the total."""
        lines = [r.summary() for r in self.sessions]
        fps = self.frames_written / self.seconds if self.seconds > 0 else float("nan")
        lines.append(f"{len(self.sessions)} sessions, {self.tasks} tasks on {self.workers} Dask workers: "
                     f"{self.frames_written} frames in {self.seconds:.1f} s ({fps:.1f} frames/s)")
        return "\n".join(lines)


# --------------------------------------------------------------------------- planning
def _stems(sessions):
    """Output file stems, one per session: the session folder's name (characters other than
    letters, digits, '.', '_' and '-' become '_'), with ``-2``, ``-3``… for repeats, in order."""
    out = []
    for s in sessions:
        base = re.sub(r"[^A-Za-z0-9._-]", "_", Path(s.root).resolve().name) or "session"
        stem, n = base, 1
        while stem in out:
            n += 1
            stem = f"{base}-{n}"
        out.append(stem)
    return out


def plan_tasks(session, yaml_path, out_dir, stem, frames_per_task) -> list:
    """The :class:`ShardTask` list of one session: per camera, its frames cut into ranges of
    ``frames_per_task`` (the last one shorter), shard ``out_dir/<stem>-<camera>-<i:05d>.h5``."""
    tasks = []
    for key, cam in session.cameras.items():
        n = len(cam)
        count = -(-n // frames_per_task)
        for i in range(count):
            a, b = i * frames_per_task, min((i + 1) * frames_per_task, n)
            tasks.append(ShardTask(str(yaml_path), session.hash, key, a, b,
                                   str(Path(out_dir) / f"{stem}-{key}-{i:05d}.h5"), i, count))
    return tasks


def _shard_target(task):
    """The shard of ``task`` as the writer's master writer takes it (file, {camera: (first, end)})."""
    return W._Target(Path(task.shard), {task.camera: (task.first, task.end)})


# --------------------------------------------------------------------------- on a worker
_SESSIONS = {}


def _worker_session(task):
    """The task's session, read on this worker (cached per process by path and hash). Raises
    DatasetError when the files at that path are not those the client read."""
    key = (task.session, task.session_hash)
    if key not in _SESSIONS:
        from ..io import read_session
        s = read_session(task.session)
        if s.hash != task.session_hash:
            raise DatasetError(f"{task.session}: the session on this worker differs from the one the run was "
                               f"planned with (hash {s.hash[:12]}…, expected {task.session_hash[:12]}…): the session "
                               "changed, or this worker sees other files at that path (session folders must be on "
                               "shared storage)")
        if len(_SESSIONS) >= 8:
            _SESSIONS.pop(next(iter(_SESSIONS)))
        _SESSIONS[key] = s
    return _SESSIONS[key]


def _worker_name():
    try:
        from distributed import get_worker
        return get_worker().address
    except (ImportError, ValueError):
        return ""


def package_shard(task: ShardTask, compression: str, labels, rectify=None, resume: bool = False) -> ShardResult:
    """Write one shard (the body of a Dask task; runs anywhere the session and the output folder
    are) with :func:`pipelines.dataset.writer.package_part`: frames [task.first, task.end) of
    camera task.camera, in this process (``workers=1``: the Dask workers are the parallelism).
    task: a :class:`ShardTask`. compression, labels, rectify: as for
    :func:`pipelines.dataset.writer.package_session`. resume: keep the shard when it is already
    complete from an earlier run with the same settings and every chunk passes its checksum.
    Idempotent: a leftover ``.partial`` (a worker killed in this task) is deleted first and the
    shard written again whole; it is never continued. Returns a :class:`ShardResult`; raises
    DatasetError for bad inputs (frame images, meshes, labels) or a failed write, with nothing
    left at the shard's path."""
    t0 = time.perf_counter()
    session = _worker_session(task)
    shard = Path(task.shard)
    partial = shard.with_name(shard.name + ".partial")
    try:
        partial.unlink()
    except FileNotFoundError:
        pass
    except OSError as e:
        raise DatasetError(f"{partial}: cannot remove the partial shard of an earlier try ({W._one_line(e)})") from None
    res = W.package_part(session, shard, task.camera, task.first, task.end, compression=compression, labels=labels,
                         workers=1, rectify=rectify, resume=resume, progress=False)
    return ShardResult(task.shard, task.camera, task.end - task.first, res.frames_written, res.bytes,
                       time.perf_counter() - t0, _worker_name())


# --------------------------------------------------------------------------- the run
def _cores():
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:                       # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _distributed():
    """The dask.distributed module, or DatasetError when it is not installed."""
    try:
        import distributed
    except ImportError:
        raise DatasetError("package on Dask needs dask.distributed (pip install 'ambfpp[data]')") from None
    return distributed


def _client(scheduler, n_workers):
    """(dask.distributed Client, whether it was made here, cluster started here or None) for
    ``scheduler``: None starts a LocalCluster of ``n_workers`` (None: the cores) worker processes
    of one thread each; a string is a scheduler address (``tcp://host:8786``); a Client is used as
    it is; a cluster object (LocalCluster, dask-jobqueue's SLURMCluster, dask-kubernetes'
    KubeCluster…) is connected to."""
    _check_scheduler(scheduler, n_workers)
    Client, LocalCluster = _distributed().Client, _distributed().LocalCluster
    if scheduler is None:
        n = _cores() if n_workers is None else n_workers
        # one GL rasteriser thread per worker: the workers already fill the cores
        env = {"LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1")}
        with warnings.catch_warnings():      # the address it falls back to is printed with the dashboard's
            warnings.filterwarnings("ignore", message=r"(?s)Port \d+ is already in use")
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, env=env)
        try:
            return Client(cluster), True, cluster
        except BaseException:
            cluster.close()
            raise
    if isinstance(scheduler, Client):
        return scheduler, False, None
    try:
        return Client(scheduler, timeout="30s"), True, None
    except OSError as e:
        raise DatasetError(f"scheduler {scheduler}: cannot connect ({W._one_line(e)})") from None


def _check_scheduler(scheduler, n_workers):
    """DatasetError for a ``scheduler`` / ``n_workers`` pair :func:`_client` cannot use."""
    if scheduler is None:
        if n_workers is not None and (not isinstance(n_workers, int) or isinstance(n_workers, bool) or n_workers < 1):
            raise DatasetError(f"n_workers must be a positive integer or None, got {n_workers!r}")
        return
    if n_workers is not None:
        raise DatasetError("n_workers is for the LocalCluster started when no scheduler is given; "
                           "size an existing cluster where it is made")
    if not (isinstance(scheduler, (str, _distributed().Client)) or hasattr(scheduler, "scheduler_address")):
        raise DatasetError(f"scheduler: expected None, an address such as tcp://host:8786, a Client or a cluster, "
                           f"got {type(scheduler).__name__}")


def _check_arguments(sessions, out_dir, frames_per_task, compression, labels):
    if isinstance(sessions, (str, bytes, os.PathLike)):
        sessions = [sessions]
    sessions = list(sessions)
    if not sessions:
        raise DatasetError("sessions: no session given")
    if not isinstance(frames_per_task, int) or isinstance(frames_per_task, bool) or frames_per_task < 1:
        raise DatasetError(f"frames_per_task must be a positive integer, got {frames_per_task!r}")
    if labels is None:
        raise DatasetError("labels: no labels source given (e.g. pipelines.render.session_labels('pyrender'))")
    W._labels_function(labels)
    W.compression_kwargs(compression, 1)            # unknown name, or hdf5plugin missing
    out = Path(out_dir).resolve()
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out_dir}: is a file; the output must name a folder (one master per session goes there)")
    return sessions, out


def _read_sessions(paths):
    """[(session.yaml path, Session)], each path absolute; refuses a session given twice or with a
    camera without frames."""
    from ..io import read_session
    out, seen = [], {}
    for p in paths:
        if not isinstance(p, (str, os.PathLike)):
            raise DatasetError(f"sessions: expected session.yaml paths or their folders (the workers read them), "
                               f"got {type(p).__name__}")
        yaml = Path(p).resolve()
        if yaml.is_dir():
            yaml = yaml / "session.yaml"
        if yaml in seen:
            raise DatasetError(f"{p}: session given twice (also as {seen[yaml]})")
        seen[yaml] = p
        s = read_session(yaml)
        empty = [k for k, c in s.cameras.items() if len(c) == 0]
        if empty:
            raise DatasetError(f"{yaml}: camera(s) {', '.join(empty)} have no frames")
        out.append((yaml, s))
    return out


def _task_error(task, e):
    """One line for a task that failed for good."""
    from distributed import KilledWorker
    if isinstance(e, KilledWorker):
        return (f"{task.session} camera {task.camera} frames {task.first}-{task.end - 1}: the task's workers died "
                f"too many times (distributed.scheduler.allowed-failures): {W._one_line(e)}")
    return W._one_line(e) if isinstance(e, AmbfppError) else f"{task.shard}: {type(e).__name__}: {W._one_line(e)}"


def package_sessions(sessions, out_dir, labels, scheduler=None, n_workers=None, frames_per_task=FRAMES_PER_TASK,
                     compression=L.DEFAULT_COMPRESSION, rectify=None, resume=False, retries=RETRIES,
                     progress=True) -> SessionsResult:
    """Package many sessions on a Dask cluster: one task per camera and range of
    ``frames_per_task`` frames, each writing one HDF5 shard, and one virtual-dataset master per
    session that reads as one training set (``FrameDataset(master)``, ``ambfpp dataset verify``).

    sessions: session.yaml paths or their folders. out_dir: the output folder (made if missing):
    ``<stem>.h5`` (master) and ``<stem>-<camera>-<i:05d>.h5`` (shards) per session, the stem being
    the session folder's name (``-2``, ``-3``… for repeats). labels: the labels source, as for
    :func:`pipelines.dataset.writer.package_session` (e.g. ``pipelines.render.session_labels
    ('pyrender')``); it is pickled to every task, so it must be picklable, and its backend
    installed on every worker. scheduler: None starts a ``LocalCluster`` here (``n_workers``
    processes, default the cores, one thread each); a scheduler address ``tcp://host:8786``; a
    ``distributed.Client``; or a cluster object (``dask_jobqueue.SLURMCluster``…). Session folders
    and ``out_dir`` must be seen by every worker at the same path. compression: a name of
    :data:`pipelines.dataset.layout.COMPRESSIONS`. rectify: None for frames as recorded, True to
    store every session rectified with its own stereo calibration, or one stereo YAML path for all
    (:func:`pipelines.dataset.writer.rectified_session`). resume: keep shards complete from an
    earlier run. retries: Dask re-runs of a task that raised (a dead worker's task is re-run anyway).
    progress: True for the Dask dashboard address and a tqdm bar of tasks on stderr, False for
    nothing, or a callable ``(tasks_done, tasks_total)``.
    Returns a :class:`SessionsResult`. Raises DatasetError (one line) for bad arguments or
    sessions, before anything is submitted; when tasks fail for good, after the other sessions'
    masters are written, naming the failed sessions and the first error.
    """
    t0 = time.perf_counter()
    paths, out = _check_arguments(sessions, out_dir, frames_per_task, compression, labels)
    _check_scheduler(scheduler, n_workers)
    if not isinstance(retries, int) or isinstance(retries, bool) or retries < 0:
        raise DatasetError(f"retries must be a non-negative integer, got {retries!r}")
    read = _read_sessions(paths)
    _, labels_source = W._labels_function(labels)
    if isinstance(rectify, (str, os.PathLike)):
        rectify = str(Path(rectify).resolve())        # the workers' cwd is not ours
    stored = [_stored_session(s, rectify) for _, s in read]     # checks rectify before anything runs
    stems = _stems([s for _, s in read])
    plans = [plan_tasks(s, yaml, out, stem, frames_per_task) for (yaml, s), stem in zip(read, stems)]
    masters = [out / f"{stem}.h5" for stem in stems]
    names = [p.name for p in masters] + [Path(t.shard).name for plan in plans for t in plan]
    clash = sorted(n for n, k in Counter(names).items() if k > 1)
    if clash:
        raise DatasetError(f"{out}: two outputs of this run would be named {clash[0]} (a session folder named like "
                           "another session's shard); rename one of the session folders")
    W._refuse_directories([p for m in masters for p in (m, m.with_name(m.name + ".partial"))])
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DatasetError(f"{out}: cannot make the output folder ({e.strerror or W._one_line(e)})") from None

    client, owned, cluster = _client(scheduler, n_workers)
    try:
        dashboard = client.dashboard_link or ""
        if progress is True:
            print(f"Dask dashboard: {dashboard or 'none'} ({len(client.scheduler_info()['workers'])} workers)",
                  file=sys.stderr, flush=True)
        results, errors, n_workers_end = _run_tasks(client, plans, compression, labels, rectify, resume, retries,
                                                    progress)
    finally:
        if owned:
            client.close()
        if cluster is not None:
            cluster.close()

    done = []
    for (session, rectification), plan, master in zip(stored, plans, masters):
        if any(t in errors for t in plan):
            continue
        meta = W._root_meta(session, compression, labels_source, frames_per_task, "", rectification)
        W._write_master(master, session, meta, [_shard_target(t) for t in plan])
        shards = [Path(t.shard) for t in plan]
        part = [results[t] for t in plan]
        done.append(W.PackageResult(master, shards, {k: len(c) for k, c in session.cameras.items()}, compression,
                                    master.stat().st_size + sum(r.bytes for r in part),
                                    sum(r.seconds for r in part), sum(r.frames_written for r in part)))
    if errors:
        failed = [str(yaml) for (yaml, _), plan in zip(read, plans) if any(t in errors for t in plan)]
        first = next(iter(errors.values()))
        raise DatasetError(f"{len(failed)} of {len(read)} sessions not packaged ({', '.join(failed)}; the others' "
                           f"masters are written): {first}")
    return SessionsResult(done, sum(len(p) for p in plans), n_workers_end, dashboard, time.perf_counter() - t0,
                          [results[t] for plan in plans for t in plan])


def _stored_session(session, rectify):
    """(the session as its files store it, the ``rectification`` attribute): rectified or not."""
    if rectify is None or rectify is False:
        return session, ""
    rectified, _, rectification = W.rectified_session(session, rectify)
    return rectified, rectification


def _run_tasks(client, plans, compression, labels, rectify, resume, retries, progress):
    """Submit every task (longest first), wait for them with a progress bar; returns
    ({task: ShardResult}, {task: error line}, workers at the end)."""
    from distributed import as_completed
    from tqdm import tqdm
    tasks = sorted((t for plan in plans for t in plan), key=lambda t: t.first - t.end)
    # pure=False: a re-run of the same arguments is a new task (the files may have changed)
    futures = {client.submit(package_shard, t, compression, labels, rectify, resume, retries=retries,
                             pure=False, key=f"shard-{Path(t.shard).stem}-{os.urandom(4).hex()}"): t for t in tasks}
    results, errors = {}, {}
    bar = tqdm(total=len(tasks), disable=progress is not True, unit="task", file=sys.stderr, desc="package")
    try:
        for fut in as_completed(futures):
            task = futures[fut]
            if fut.status == "finished":
                results[task] = fut.result()
            elif fut.status == "cancelled":
                errors[task] = f"{task.shard}: the task was cancelled (the scheduler or the client went away)"
            else:
                errors[task] = _task_error(task, fut.exception())
            bar.update(1)
            if callable(progress):
                progress(len(results) + len(errors), len(tasks))
    except BaseException:
        client.cancel(list(futures))
        raise
    finally:
        bar.close()
    return results, errors, len(client.scheduler_info()["workers"])
