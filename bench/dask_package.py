#!/usr/bin/env python3
"""Many sessions on Dask: packaging two sessions on 1 Dask worker against 2 Dask workers.

Data: two synthetic stereo sessions (pipelines.samples.synthetic_dataset) of ``--frames`` frames
of ``--size`` per camera, textured PNG frames; labels rendered by ``--labels``: ``pyrender`` (the
label renderer ``ambfpp package`` uses, pyrender on OSMesa; default) or ``sphere`` (numpy
spheres, no GL). Each session is cut into tasks of ``--frames-per-task`` frames per camera
(one shard each) plus a VDS master (pipelines.dataset.distributed.package_sessions).

Two LocalClusters (worker processes, one thread each, LP_NUM_THREADS=1 as package_sessions
starts them) are started once, one with 1 worker and one with 2. Each is timed two ways:

* ``shared``: the workers may run on every core (what a LocalCluster here does; a single task's
  process already overlaps rendering, image decoding and chunk compression on several threads);
* ``1 core each``: worker i is pinned to core i (every thread of its process), as a batch system
  gives each one-core worker its own core: the per-worker scaling a cluster of such workers has.

Runs alternate (shared 1, shared 2, pinned 1, pinned 2, ...) ``--repeat`` times, each into a
fresh output folder; the last masters are checked with verify_dataset. Printed: the seconds of
each run, medians, frames/s and the speed-up (median 1 worker / median 2 workers) per mode, and
the cluster start-up time (not in the runs). Target: ≥ 1.8× on 2 cores.
"""

import argparse
import logging
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path


def _warm_up(labels):
    """Import what a task needs (run on every worker before the timed runs)."""
    import cv2, h5py  # noqa: F401,E401
    import pipelines.dataset.distributed  # noqa: F401
    import pipelines.render  # noqa: F401   (not pyrender: the backend picks OSMesa before OpenGL is imported)


def _set_affinity(cpus):
    """Pin every thread of this process to ``cpus`` (threads started later inherit it)."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
        except OSError:                 # a thread that ended meanwhile
            pass


def _pin(client, pinned):
    """Worker i on core i (pinned) or on every core of this process."""
    cores = sorted(os.sched_getaffinity(0))
    for i, addr in enumerate(sorted(client.scheduler_info()["workers"])):
        client.run(_set_affinity, {cores[i % len(cores)]} if pinned else set(cores), workers=[addr])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=40, help="frames per camera and session (default 40)")
    ap.add_argument("--size", default="640x480", help="frame size WxH (default 640x480)")
    ap.add_argument("--frames-per-task", type=int, default=20, help="frames of one camera per task (default 20)")
    ap.add_argument("--labels", choices=["pyrender", "sphere"], default="pyrender")
    ap.add_argument("--compression", default="gzip")
    ap.add_argument("--repeat", type=int, default=3, help="runs per cluster and mode (default 3)")
    args = ap.parse_args()
    W, H = (int(v) for v in args.size.lower().split("x"))
    load = os.getloadavg()[0]

    import distributed
    logging.getLogger("distributed").setLevel(logging.ERROR)

    from pipelines.dataset import verify_dataset
    from pipelines.dataset.distributed import package_sessions
    from pipelines.samples.synthetic_dataset import sphere_labels, write_synthetic_session

    if args.labels == "pyrender":
        from pipelines.render import session_labels
        labels = session_labels("pyrender")
    else:
        labels = sphere_labels
    modes = ("shared", "1 core each")
    tmp = Path(tempfile.mkdtemp(prefix="ambfpp-dask-bench-"))
    try:
        sessions = [write_synthetic_session(tmp / f"session{i}", n_frames=args.frames, size=(W, H), stereo=True,
                                            seed=i, untracked=(args.frames // 3,)) for i in range(2)]
        t0 = time.perf_counter()
        env = {"LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1")}   # as package_sessions' LocalCluster
        clusters = {n: distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                                dashboard_address=":0", env=env, silence_logs=logging.ERROR)
                    for n in (1, 2)}
        clients = {n: distributed.Client(c) for n, c in clusters.items()}
        for client in clients.values():              # imports done before the timed runs
            client.run(_warm_up, args.labels)
        startup = time.perf_counter() - t0
        times = {(m, n): [] for m in modes for n in (1, 2)}
        last = {}
        try:
            for rep in range(args.repeat):
                for mode in modes:
                    for n, client in clients.items():
                        _pin(client, mode != "shared")
                        out = tmp / f"out-{n}-{rep}-{modes.index(mode)}"
                        t = time.perf_counter()
                        res = package_sessions(sessions, out, labels=labels, scheduler=client,
                                               frames_per_task=args.frames_per_task, compression=args.compression,
                                               progress=False)
                        times[mode, n].append(time.perf_counter() - t)
                        if n in last:
                            shutil.rmtree(last[n])
                        last[n] = out
                        print(f"run {rep + 1}, {mode}, {n} worker(s): {times[mode, n][-1]:.2f} s ({res.tasks} tasks, "
                              f"{res.frames_written} frames)", flush=True)
            for out in last.values():
                for m in sorted(out.glob("session?.h5")):
                    report = verify_dataset(m)
                    if not report.ok:
                        raise SystemExit(f"verify failed: {report.error_line()}")
        finally:
            for client in clients.values():
                client.close()
            for c in clusters.values():
                c.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    frames = 2 * 2 * args.frames
    print()
    print(f"Packaging two stereo sessions ({args.frames} frames of {W}×{H} per camera, {frames} frames in all), "
          f"labels {args.labels}, {args.compression}, tasks of {args.frames_per_task} frames; "
          f"{len(os.sched_getaffinity(0))} cores, Python {platform.python_version()}, load average at start "
          f"{load:.2f}, at end {os.getloadavg()[0]:.2f}; cluster start-up and imports {startup:.1f} s (not counted):")
    print()
    print("| workers on | Dask workers | runs (s) | median (s) | frames/s | speed-up |")
    print("|---|---:|---|---:|---:|---:|")
    ratio = {}
    for mode in modes:
        m1 = statistics.median(times[mode, 1])
        for n in (1, 2):
            m = statistics.median(times[mode, n])
            print(f"| {mode} | {n} | {', '.join(f'{t:.2f}' for t in times[mode, n])} | {m:.2f} | {frames / m:.1f} "
                  f"| {m1 / m:.2f}× |")
        ratio[mode] = m1 / statistics.median(times[mode, 2])
    print()
    print(f"speed-up 2 workers / 1 worker: {ratio['shared']:.2f}× on shared cores, {ratio['1 core each']:.2f}× with "
          f"one core per worker (target ≥ 1.8×); every master verified")


if __name__ == "__main__":
    main()
