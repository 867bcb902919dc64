#!/usr/bin/env python3
"""Training-set packager and loader speed, on realistic frames.

Data: a synthetic session (pipelines.samples.synthetic_dataset) of 100 frames of 640×480: RGB PNGs with
the statistics of a camera image (blurred texture, shading, σ = 2 sensor noise), and labels
of two objects (smooth sphere depth, object masks, occlusions, an untracked frame), made once
and replayed from memory so the figures are the packager's, not the label renderer's.

(b) package_session throughput (frames/s and MB/s of raw rgb + depth + mask, PNG decoding
included) and file size for gzip (the default), lzf, blosc-lz4, zstd and none, beside a plain
h5py write of the same arrays (already decoded, in memory) with gzip level 4 and one frame per
chunk, timed in the same run. Target: the fast option ≥ 3× the plain gzip-4 throughput at
≤ 1.3× its size.
(The loader's speed is bench/loader.py.)

(d) real-time factor: labelling (pyrender) + packaging a 30 fps 640×480 stereo session end to end
with the default compression, ``workers=1`` and every core (``workers=None`` picks the cores, at
most one worker per MIN_FRAMES_PER_WORKER frames, so it is also given as ``workers=<cores>``),
beside a baseline in the same run: the loop a user would write by hand (render_session, read each
frame, h5py writes with gzip level 4 and one frame per chunk, one thread; what ``package`` did
before). The session is the drilling sequence of the sample session
(:mod:`pipelines.samples.rig_session`, cached; 60 frames per camera, 2 s, objects covering 40–52 %
of the frame) with its ground-truth poses, as it is (2 s) and looped to 10 s (``--loops``).
Frames/s counts labelled frames (both cameras); real-time factor = labelled frames/s ÷ recorded
frames/s (60 for a 30 fps stereo pair); ≥ 1 is faster than the recording. The figures include
every start-up (GL contexts, camera set-up, worker processes; the process's caches are emptied
before each run, only the imports are warm; the levels of detail are read from their store, except
in the "first run" row, which measures them as the first run on a new mesh does). Target: ≥ 1 (≥ 60
labelled frames/s) on 2 cores.

Prints Markdown. Each figure is the best of ``--repeat`` runs (default 2); (d) runs baseline and
packager variants interleaved, repeat by repeat.
"""

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from pipelines.dataset import layout, package_session
from pipelines.samples.synthetic_dataset import sphere_labels, write_synthetic_session
from pipelines.dataset.writer import read_rgb
from pipelines.session import read_session

N_FRAMES = 100
SIZE = (640, 480)
COMPRESSIONS = ("gzip", "lzf", "blosc-lz4", "zstd", "none")
N_READS = 100


def make_data(root):
    """(session, {frame time: FrameLabels}, decoded arrays {rgb, depth, mask} for the baseline)."""
    path = write_synthetic_session(root / "session", n_frames=N_FRAMES, size=SIZE, untracked=(2 * N_FRAMES // 5,))
    session = read_session(path)
    cam = session.cameras["left"]
    labels = {float(cam.times[i]): fl for _, i, fl in sphere_labels(session, "left")}
    arrays = {"rgb": np.stack([read_rgb(p, *SIZE) for p in cam.files]),
              "depth": np.stack([labels[float(t)].depth for t in cam.times]),
              "mask": np.stack([labels[float(t)].mask for t in cam.times])}
    return session, labels, arrays


def replay(labels):
    """A labels callable for package_session that hands out the stored labels."""
    def fn(session, key):
        for i, t in enumerate(session.cameras[key].times):
            yield key, i, labels[float(t)]
    return fn


def plain_gzip4(path, arrays):
    """h5py, gzip level 4, one frame per chunk, frames written one by one; returns seconds."""
    t0 = time.perf_counter()
    with h5py.File(path, "w") as f:
        ds = {k: f.create_dataset(k, shape=a.shape, dtype=a.dtype, chunks=(1,) + a.shape[1:], compression="gzip",
                                  compression_opts=4) for k, a in arrays.items()}
        for i in range(N_FRAMES):
            for k, a in arrays.items():
                ds[k][i] = a[i]
    return time.perf_counter() - t0


def bench_packager(root, session, labels, arrays, repeat):
    raw_mb = sum(a.nbytes for a in arrays.values()) / 1e6
    rows = []
    base = min(plain_gzip4(root / "plain.h5", arrays) for _ in range(repeat))
    base_size = (root / "plain.h5").stat().st_size
    rows.append(("plain h5py gzip-4 (arrays in memory)", base, base_size))
    for c in COMPRESSIONS:
        best = None
        for _ in range(repeat):
            r = package_session(session, root / f"{c}.h5", compression=c, labels=replay(labels), progress=False)
            best = r if best is None or r.seconds < best.seconds else best
        rows.append((f"package_session {c}", best.seconds, best.bytes))
    print(f"## (b) packager: {N_FRAMES} frames of {SIZE[0]}×{SIZE[1]} (rgb + depth + mask = {raw_mb:.0f} MB raw)\n")
    print("| writer | frames/s | MB/s (raw) | file MB | × plain throughput | × plain size |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, sec, size in rows:
        print(f"| {name} | {N_FRAMES / sec:.1f} | {raw_mb / sec:.0f} | {size / 1e6:.1f} | {base / sec:.2f} | "
              f"{size / base_size:.2f} |")
    fast = {name: (base / sec, size / base_size) for name, sec, size in rows if "blosc" in name or "zstd" in name}
    print("\nTarget (fast option ≥ 3× throughput at ≤ 1.3× size): " + "; ".join(
        f"{n.split()[-1]} {t:.1f}×, {s:.2f}× size: {'met' if t >= 3 and s <= 1.3 else 'NOT met'}"
        for n, (t, s) in fast.items()))
    print()


# --------------------------------------------------------------------------- (e) deflate encoders
def bench_deflate(arrays, n=30):
    """ms per frame (one core) and compressed size of rgb + depth + mask with the deflate encoders
    the packager can use for its gzip chunks (byte shuffle first for depth and mask, as the file
    declares): zlib level 4 (the old default), zlib level 1, ISA-L level 1 (the default's encoder
    when python-isal is installed). Every stream is inflated again and compared."""
    import zlib
    from pipelines.dataset.writer import _deflate
    encoders = {"zlib level 4": lambda b: zlib.compress(b, 4), "zlib level 1": lambda b: zlib.compress(b, 1),
                "packager's encoder, level 1": lambda b: _deflate(b, 1)}
    frames = []
    for i in range(min(n, len(arrays["rgb"]))):
        frames.append([np.ascontiguousarray(arrays[k][i]).view(np.uint8).reshape(-1, arrays[k].itemsize).T.tobytes()
                       for k in ("rgb", "depth", "mask")])
    raw = sum(len(b) for f in frames for b in f)
    print(f"## (e) deflate encoders: rgb + depth + mask of {len(frames)} synthetic 640×480 frames, one core\n")
    print("| encoder | ms per frame | compressed / raw |")
    print("|---|---:|---:|")
    for name, enc in encoders.items():
        t0 = time.perf_counter()
        out = [enc(b) for f in frames for b in f]
        ms = (time.perf_counter() - t0) / len(frames) * 1e3
        assert [zlib.decompress(o) for o in out] == [b for f in frames for b in f]
        print(f"| {name} | {ms:.1f} | {sum(map(len, out)) / raw:.3f} |")
    print()


# --------------------------------------------------------------------------- (d) real-time factor
FPS = 30


def sample_stereo_session(root, loops=1, noise=False):
    """session.yaml over the sample session's drilling sequence (both cameras, ground-truth
    T_cam_obj), its 60 frames played ``loops`` times at 30 fps (frame files repeat, times go on).
    noise: perturb every T_cam_obj by a tracker-like error (0.03 mm per axis, 0.015° per axis,
    seeded), as poses measured through a tracker are: no object then keeps its pose from one frame
    to the next, so the renderer can reuse nothing. Returns its path."""
    from pipelines.io import read_tum, write_frames_csv, write_session_yaml, write_tum
    from pipelines.io.frames import read_frames_csv
    from pipelines.io.tum import poses_at_times
    from pipelines.samples import rig_session
    src = rig_session.ensure_sample_session(progress=False)
    root.mkdir(parents=True, exist_ok=True)
    files, times = read_frames_csv(src / "drilling" / "frames.csv")
    n = len(files)
    new_times = times[0] + np.arange(n * loops) / FPS
    doc = {"name": f"drilling_x{loops}", "cameras": {}, "poses": {},
           "objects": {"drill": {"mesh": str(src / "meshes" / "drill.stl"), "units": "mm", "id": 1,
                                 "keypoints": {"tip": [0.0, 0.0, 0.15]}},
                       "phantom": {"mesh": str(src / "meshes" / "phantom.stl"), "units": "mm", "id": 2}}}
    for cam in ("left", "right"):
        cam_files = [str(src / "drilling" / cam / Path(f).name) for f in files] * loops
        write_frames_csv(root / f"{cam}_frames.csv", cam_files, new_times)
        doc["cameras"][cam] = {"camera": str(src / "ground_truth" / f"{cam}.yaml"), "frames": f"{cam}_frames.csv"}
        doc["poses"][cam] = {}
        for obj in ("drill", "phantom"):
            traj = read_tum(src / "ground_truth" / f"drilling_{cam}_{obj}.tum")
            T = np.tile(poses_at_times(times, traj.times, traj.T, 1e-6), (loops, 1, 1))
            if noise:
                from scipy.spatial.transform import Rotation
                rng = np.random.default_rng(len(cam) * 7 + len(obj))
                dT = np.tile(np.eye(4), (len(T), 1, 1))
                dT[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, np.radians(0.015), (len(T), 3))).as_matrix()
                dT[:, :3, 3] = rng.normal(0, 3e-5, (len(T), 3))
                T = T @ dT
            keep = np.isfinite(T).all(axis=(1, 2))
            write_tum(root / f"{cam}_{obj}.tum", new_times[keep], T[keep])
            doc["poses"][cam][obj] = f"{cam}_{obj}.tum"
    return write_session_yaml(root / "session.yaml", doc)


def baseline_by_hand(session, path):
    """The loop a user would write: render_session, read each frame, h5py gzip-4 writes of rgb,
    depth and mask (one frame per chunk), one thread. Returns seconds."""
    from pipelines.render import render_session
    t0 = time.perf_counter()
    with h5py.File(path, "w") as f:
        for key, cam in session.cameras.items():
            g = f.create_group(key)
            H, W, n = cam.model.height, cam.model.width, len(cam)
            ds = {name: g.create_dataset(name, shape=(n,) + shape, dtype=dtype, chunks=(1,) + shape,
                                         compression="gzip", compression_opts=4)
                  for name, shape, dtype in (("rgb", (H, W, 3), np.uint8), ("depth", (H, W), np.float32),
                                             ("mask", (H, W), np.uint16))}
            for k, i, fl in render_session(session, key, progress=False):
                ds["rgb"][i] = read_rgb(cam.files[i], W, H)
                ds["depth"][i] = fl.depth
                ds["mask"][i] = fl.mask
    return time.perf_counter() - t0


def bench_realtime(root, repeat, loops):
    from pipelines.dataset.writer import _worker_count
    from pipelines.render import labels as render_labels
    from pipelines.render import session_labels
    cores = len(os.sched_getaffinity(0))
    print(f"## (d) real-time factor: label + package a 30 fps 640×480 stereo session ({cores} cores, "
          f"default compression {layout.DEFAULT_COMPRESSION}: {layout.COMPRESSIONS[layout.DEFAULT_COMPRESSION]['options']})\n")
    print("| session | run | seconds | labelled frames/s | real-time factor | × baseline |")
    print("|---|---|---:|---:|---:|---:|")
    for n_loops, noise in [(n, False) for n in sorted({1, loops})] + [(loops, True)]:
        session = read_session(sample_stereo_session(root / f"rt{n_loops}{'n' * noise}", n_loops, noise))
        frames = sum(len(c) for c in session.cameras.values())
        runs = {"baseline: render_session + h5py gzip-4 by hand": None, "package workers=1": 1,
                "package workers=1, first run (empty level-of-detail store)": "first",
                f"package workers=None ({_worker_count(None, frames)} here)": "default",
                f"package workers={cores}": cores}
        best = {}
        for _ in range(repeat):
            for name, w in runs.items():
                render_labels.forget_setup()         # no camera plan or level of detail kept from a run before
                store = os.environ.get("AMBFPP_CACHE")
                if w == "first":                     # the levels of detail measured, as in a first run
                    os.environ["AMBFPP_CACHE"] = tempfile.mkdtemp(dir=root)
                if w is None:
                    sec = baseline_by_hand(session, root / "by_hand.h5")
                elif w == "first":
                    sec = package_session(session, root / "rt.h5", labels=session_labels("pyrender"), progress=False,
                                          workers=1).seconds
                else:
                    r = package_session(session, root / "rt.h5", labels=session_labels("pyrender"), progress=False,
                                        workers=None if w == "default" else w)
                    sec = r.seconds
                if store is None:
                    os.environ.pop("AMBFPP_CACHE", None)
                else:
                    os.environ["AMBFPP_CACHE"] = store
                best[name] = min(best.get(name, sec), sec)
        base = best[next(iter(runs))]
        recorded = frames / (len(next(iter(session.cameras.values()))) / FPS)
        for name, sec in best.items():
            fps = frames / sec
            poses = "tracker-noisy poses" if noise else "ground-truth poses"
            print(f"| {frames // 2} frames × 2 cameras ({frames / recorded:.0f} s), {poses} | {name} | {sec:.2f} | {fps:.1f} | "
                  f"{fps / recorded:.2f} | {base / sec:.2f} |")
    print("\nTarget: real-time factor ≥ 1 (≥ 60 labelled frames/s) on 2 cores.\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2, help="runs per figure, the best is shown")
    ap.add_argument("--loops", type=int, default=5, help="(d): the longer session plays the 2 s sequence N times")
    ap.add_argument("--only", choices=["packager", "deflate", "realtime"], action="append",
                    help="run only these parts (repeatable; default all)")
    args = ap.parse_args(argv)
    parts = set(args.only or ("packager", "deflate", "realtime"))
    print(f"# training sets: packager and loader (python {platform.python_version()}, h5py {h5py.__version__}, "
          f"HDF5 {h5py.version.hdf5_version}, {os.cpu_count()} CPUs)\n")
    with tempfile.TemporaryDirectory(prefix="ambfpp-bench-dataset-") as tmp:
        root = Path(tmp)
        if parts & {"packager", "deflate"}:
            t0 = time.perf_counter()
            session, labels, arrays = make_data(root)
            print(f"(data made in {time.perf_counter() - t0:.1f} s)\n")
            if "packager" in parts:
                bench_packager(root, session, labels, arrays, args.repeat)
            if "deflate" in parts:
                bench_deflate(arrays)
        if "realtime" in parts:
            bench_realtime(root, args.repeat, args.loops)


if __name__ == "__main__":
    main()
