#!/usr/bin/env python3
"""Training-set loader throughput: FrameDataset against plain h5py, random frames, every field.

Data: a synthetic session (pipelines.samples.synthetic_dataset: textured 640×480 frames, two
objects, sphere labels) of 100 frames, packaged with gzip (the default), lzf and blosc-lz4.

Readers, each given the same random frame order (every field: rgb, depth, mask, time,
source_index and the 11 per-object datasets of both objects):

* **plain h5py** (the baseline), as a user who read the layout would write it: the file is
  opened once, the small per-frame datasets (time, source_index, poses, boxes, counts, ...) are
  read into numpy once, and each item slices the three image datasets and indexes those arrays;
* plain h5py **per-item reads**: the same, but every dataset (small ones too) is read through
  h5py for every item (``ds[i]`` × 26), for reference: what the earlier baseline did;
* **FrameDataset** with ``mask_dtype="uint16"`` (the stored type: the same work as the
  baseline), and with the default ``int64`` masks (adds the conversion torch users need).

The readers take turns (a different order each round) and each figure is the median of
``--repeat`` rounds. Prints Markdown: frames/s and FrameDataset's overhead over the baseline
(time per frame, %). Target: overhead ≤ 10 % (uint16).
"""

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from pipelines.dataset import FrameDataset, layout, package_session
from pipelines.samples.synthetic_dataset import sphere_labels, write_synthetic_session

N_FRAMES = 100
SIZE = (640, 480)
COMPRESSIONS = ("gzip", "lzf", "blosc-lz4")


def make_files(root):
    """{compression: packaged .h5 path} of one synthetic session."""
    session = write_synthetic_session(root / "session", n_frames=N_FRAMES, size=SIZE, untracked=(2 * N_FRAMES // 5,))
    return {c: package_session(session, root / f"{c}.h5", compression=c, labels=sphere_labels, progress=False).path
            for c in COMPRESSIONS}


class PlainH5:
    """The baseline: one open file, the small per-frame arrays in memory, images sliced per item."""

    def __init__(self, path, camera="left"):
        self.f = h5py.File(path, "r")
        g = self.f["cameras"][camera]
        self.images = {k: g[k] for k in layout.IMAGE_DATASETS}
        self.small = {k: g[k][()] for k in layout.FRAME_DATASETS if k not in layout.IMAGE_DATASETS}
        self.objects = {o: {k: g["objects"][o][k][()] for k in layout.OBJECT_DATASETS} for o in g["objects"]}

    def __getitem__(self, i):
        item = {k: ds[i] for k, ds in self.images.items()}
        item.update({k: a[i] for k, a in self.small.items()})
        item["objects"] = {o: {k: a[i] for k, a in d.items()} for o, d in self.objects.items()}
        return item

    def close(self):
        self.f.close()


class PerItemH5:
    """For reference: every dataset read through h5py for every item."""

    def __init__(self, path, camera="left"):
        self.f = h5py.File(path, "r")
        g = self.f["cameras"][camera]
        self.frame = {k: g[k] for k in layout.FRAME_DATASETS}
        self.objects = {o: {k: g["objects"][o][k] for k in layout.OBJECT_DATASETS} for o in g["objects"]}

    def __getitem__(self, i):
        item = {k: ds[i] for k, ds in self.frame.items()}
        item["objects"] = {o: {k: ds[i] for k, ds in d.items()} for o, d in self.objects.items()}
        return item

    def close(self):
        self.f.close()


def seconds(reader, order):
    t0 = time.perf_counter()
    for i in order:
        reader[int(i)]
    return time.perf_counter() - t0


def bench_file(path, n_reads, repeat, seed):
    """{reader name: [seconds per round]} for one file, the readers taking turns."""
    readers = {"plain": PlainH5(path), "per_item": PerItemH5(path),
               "ds_uint16": FrameDataset(path, "left", mask_dtype="uint16"), "ds_int64": FrameDataset(path, "left")}
    a, b = readers["plain"][3], readers["ds_uint16"][3]          # warm up; and the readers agree
    assert np.array_equal(a["mask"], b["mask"]) and np.array_equal(a["objects"]["drill"]["T_cam_obj"],
                                                                   b["objects"]["drill"]["T_cam_obj"], equal_nan=True)
    for r in readers.values():
        r[0]
    rng = np.random.default_rng(seed)
    times = {k: [] for k in readers}
    names = list(readers)
    for rnd in range(repeat):
        order = rng.integers(0, N_FRAMES, n_reads)
        for k in names[rnd % len(names):] + names[:rnd % len(names)]:
            times[k].append(seconds(readers[k], order))
    for r in readers.values():
        r.close()
    return times


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="rounds; each figure is the median (default 5)")
    ap.add_argument("--reads", type=int, default=100, help="random frames per round (default 100)")
    args = ap.parse_args(argv)
    import hdf5plugin  # noqa: F401  (the plain readers of the blosc file need it; FrameDataset imports it itself)
    load = os.getloadavg()
    print(f"# loader throughput ({N_FRAMES} frames {SIZE[0]}×{SIZE[1]}, {args.reads} random frames per round, "
          f"median of {args.repeat} rounds; python {platform.python_version()}, h5py {h5py.__version__}, "
          f"HDF5 {h5py.version.hdf5_version}, {os.cpu_count()} CPUs, load {load[0]:.1f})\n")
    with tempfile.TemporaryDirectory(prefix="ambfpp-bench-loader-") as tmp:
        t0 = time.perf_counter()
        files = make_files(Path(tmp))
        print(f"(files made in {time.perf_counter() - t0:.1f} s)\n")
        print("| file | plain h5py frames/s | FrameDataset uint16 frames/s | overhead | FrameDataset int64 masks "
              "frames/s | overhead | h5py per-item reads frames/s |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        worst = 0.0
        for k, (c, path) in enumerate(files.items()):
            t = {name: statistics.median(v) for name, v in bench_file(path, args.reads, args.repeat, 7 + k).items()}
            fps = {name: args.reads / s for name, s in t.items()}
            over = {name: 100 * (t[name] / t["plain"] - 1) for name in ("ds_uint16", "ds_int64")}
            worst = max(worst, over["ds_uint16"])
            print(f"| {c} | {fps['plain']:.0f} | {fps['ds_uint16']:.0f} | {over['ds_uint16']:+.1f} % | "
                  f"{fps['ds_int64']:.0f} | {over['ds_int64']:+.1f} % | {fps['per_item']:.0f} |")
    print(f"\nTarget: overhead ≤ 10 % (uint16, the same work as the baseline): "
          f"{'met' if worst <= 10 else 'NOT met'} (worst {worst:+.1f} %). The int64 column adds the mask "
          f"conversion a torch loss needs; per-item reads show what reading 26 small datasets per item costs. "
          f"Load average at the end: {os.getloadavg()[0]:.1f}.")


if __name__ == "__main__":
    main()
