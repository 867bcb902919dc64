"""Packager: a recorded session and its labels into one HDF5 training set.

The layout (groups, datasets, attributes, units, conventions) is documented in
:mod:`pipelines.dataset.layout` and stored in every file's ``layout`` attribute.

How a file is written, so that an interrupted run never looks finished and can be resumed:

* every file is written as ``<name>.partial`` in the target folder and renamed into place
  (after an fsync) only when all its frames are in; a process killed at any moment leaves at
  most the ``.partial`` file;
* each camera group's ``frames_done`` attribute counts the rows on disk. Every
  ``checkpoint_frames`` frames the small per-frame datasets are written, ``frames_done``
  updated and the file flushed; HDF5's metadata cache is told not to evict between flushes,
  image chunks are written once and the small datasets have fixed-size (uncompressed) chunks
  rewritten in place, so what a flush put on disk stays valid until the next one (a cost:
  HDF5's metadata cache then keeps every chunk's index entry, about 170 bytes per image
  chunk, 0.5 kB per frame, until the file is closed: use shards for sessions of 100k frames);
* ``resume=True`` reopens the ``.partial`` file, checks that it was made from the same
  session (``Session.hash``), labels source, compression and sharding, verifies the Fletcher-32
  checksum of every chunk it keeps (raw chunk bytes, no decompression) and continues after
  ``frames_done``; a chunk that fails its checksum moves the restart back to its first frame, so
  the damaged frames are written again (``PackageResult.repaired``); complete shards are kept
  when every chunk passes, else written again;
* chunks are written as the frames come (no chunk cache: ``rdcc_nbytes=0``), so a checkpoint's
  flush writes metadata only, and a write that fails does so in a frame's write, before the
  metadata of the last checkpoint is touched;
* a write that fails (disk full, quota, file too large, I/O error) stops the run with one
  :class:`DatasetError` naming the file: nothing more reaches the ``.partial`` file (HDF5's file
  descriptor is pointed at ``/dev/null`` before the file is closed, so the state of the last
  checkpoint stays on disk and ``--resume`` can continue once there is room) and no final file is
  made;
* an output path that is a directory is refused before anything is read or rendered;
* the inputs are checked before the ``.partial`` file is made: a labels source with a ``check``
  method (``check(session, camera_keys)``, as :class:`pipelines.render.SessionLabels` has) checks
  the frame images (exist, readable header, 8 bits, the camera's size, not cut short) and reads
  the meshes; an input error found later (an image that does not decode, labels that stop)
  removes the ``.partial`` file this run made (a ``.partial`` resumed from an earlier run is
  kept), so a bad input leaves nothing at the output path, while an interrupted run (Ctrl-C,
  kill -9) leaves its ``.partial`` for ``resume``;
* labels (rendering) run in a background thread and frame images are decoded by two more,
  a few frames ahead of the HDF5 writes (OpenCV and HDF5 release the GIL while they decode,
  compress and write).
"""

import contextlib
import dataclasses
import datetime
import errno
import itertools
import json
import math
import os
import queue
import re
import sys
import threading
import time
from collections import deque
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from .. import __version__
from ..errors import AmbfppError, DatasetError
from . import layout as L

#: frames between two checkpoints (flush + frames_done update)
CHECKPOINT_FRAMES = 16
#: frames the label and image threads may run ahead of the writer
PREFETCH_FRAMES = 4
#: threads decoding frame images (OpenCV releases the GIL while it decodes)
IMAGE_THREADS = 2
#: root attributes that must agree for a .partial file or a shard to be resumed / kept
RESUME_KEYS = ("schema_version", "session_hash", "labels_source", "compression", "shard_frames", "shard_index")


@dataclass
class PackageResult:
    """What package_session wrote: ``path`` (the file to open: the single file or the master),
    ``shards`` (shard paths, empty for one file), ``n_frames`` {camera: N}, ``compression``,
    ``bytes`` on disk (all files), ``seconds`` of this run, ``frames_written`` in this run,
    ``resumed_from`` {camera: frames already on disk when the run started} and ``repaired``
    {file name: [(camera, first frame written again), ...]} for kept files whose chunks failed
    their Fletcher-32 checksum on resume."""

    path: Path
    shards: list
    n_frames: dict
    compression: str
    bytes: int
    seconds: float
    frames_written: int
    resumed_from: dict = field(default_factory=dict)
    repaired: dict = field(default_factory=dict)

    @property
    def frames_per_s(self):
        return self.frames_written / self.seconds if self.seconds > 0 else float("nan")

    def summary(self):
        """One line for the CLI."""
        cams = ", ".join(f"{k} {n}" for k, n in self.n_frames.items())
        shards = f" in {len(self.shards)} shards + master" if self.shards else ""
        resumed = sum(self.resumed_from.values())
        if resumed and not self.frames_written:
            resumed = ", already complete"
        else:
            resumed = f", resumed after {resumed} frames" if resumed else ""
        repaired = "; ".join(f"{name}: {', '.join(f'{cam} from frame {row}' for cam, row in items)}"
                             for name, items in self.repaired.items())
        repaired = f"; checksum failures on resume, written again: {repaired}" if repaired else ""
        return (f"{self.path}: {sum(self.n_frames.values())} frames ({cams}){shards}, {self.bytes / 1e6:.1f} MB, "
                f"{self.compression}; {self.frames_written} frames in {self.seconds:.1f} s "
                f"({self.frames_per_s:.1f} frames/s){resumed}{repaired}")


@dataclass
class _Target:
    """One file to write: final and partial paths, frame ranges {camera: (first, end)}."""

    final: Path
    ranges: dict
    shard_index: int = -1
    shard_count: int = 0

    @property
    def partial(self):
        return self.final.with_name(self.final.name + ".partial")


# --------------------------------------------------------------------------- compression
def compression_kwargs(name, itemsize):
    """h5py ``create_dataset`` keyword arguments of a compression name of
    :data:`pipelines.dataset.layout.COMPRESSIONS` for image data of ``itemsize`` bytes
    (shuffle only for multi-byte types), with the Fletcher-32 checksum. Raises DatasetError for
    an unknown name or when hdf5plugin is needed and missing."""
    if name not in L.COMPRESSIONS:
        raise DatasetError(f"unknown compression {name!r}; expected one of {', '.join(L.COMPRESSIONS)}")
    spec = L.COMPRESSIONS[name]
    kw = {"fletcher32": True}
    opts = spec["options"]
    if spec["requires"]:
        try:
            import hdf5plugin
        except ImportError:
            raise DatasetError(f"compression {name} needs the hdf5plugin package (pip install hdf5plugin)") from None
    if spec["filter"] == "gzip":
        kw.update(compression="gzip", compression_opts=opts["level"])
    elif spec["filter"] == "lzf":
        kw.update(compression="lzf")
    elif spec["filter"] == "blosc":
        kw.update(hdf5plugin.Blosc(cname=opts["cname"], clevel=opts["clevel"], shuffle=hdf5plugin.Blosc.SHUFFLE))
    elif spec["filter"] == "zstd":
        kw.update(hdf5plugin.Zstd(clevel=opts["clevel"]))
    if spec["shuffle"] and itemsize > 1:
        kw["shuffle"] = True
    return kw


def _compression_attr(name):
    spec = L.COMPRESSIONS[name]
    return json.dumps({"name": name, "filter": spec["filter"], "options": spec["options"],
                       "shuffle": spec["shuffle"], "fletcher32": True, "requires": spec["requires"]})


# --------------------------------------------------------------------------- layout
def _camera_intrinsics(cam):
    """K, distortion of the stored image (the renderer's rule: rectified → P[:, :3], zeros)."""
    m = cam.model
    if cam.rectified:
        return m.P[:, :3].copy(), np.zeros(5), "plumb_bob"
    return m.K.copy(), m.dist.copy(), m.distortion_model


def _root_meta(session, compression, labels_source, shard_frames):
    return {"schema": L.SCHEMA, "schema_version": L.SCHEMA_VERSION, "creator": "ambfpp",
            "creator_version": __version__, "session_name": session.name, "session_hash": session.hash,
            "labels_source": labels_source, "units": json.dumps(L.UNITS),
            "conventions": json.dumps(L.CONVENTIONS),
            "objects": json.dumps({n: o.id for n, o in session.objects.items()}),
            "cameras": json.dumps(list(session.cameras)), "compression": _compression_attr(compression),
            "requires_hdf5plugin": bool(L.COMPRESSIONS[compression]["requires"]),
            "shard_frames": int(shard_frames or 0), "layout": L.__doc__}


def _write_skeleton(f, session, meta, ranges, make_dataset, extra_attrs):
    """Groups, attributes and the small non-per-frame datasets of one file; every per-frame
    dataset is made by ``make_dataset(group, name, dtype, tail, fill, image, n, first)``."""
    for k, v in {**meta, **extra_attrs, "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(),
                 "complete": False}.items():
        f.attrs[k] = v
    cams = f.create_group("cameras")
    for key, cam in session.cameras.items():
        first, end = ranges[key]
        n = end - first
        K, dist, dist_model = _camera_intrinsics(cam)
        g = cams.create_group(key)
        g.attrs.update({"K": K, "distortion": dist, "distortion_model": dist_model, "P": cam.model.P,
                        "R": cam.model.R, "image_size": np.array([cam.model.width, cam.model.height]),
                        "rectified": bool(cam.rectified), "n_frames": n, "first_frame": first, "frames_done": 0})
        H, W = cam.model.height, cam.model.width
        for name, (dtype, tail, fill, units, meaning) in L.FRAME_DATASETS.items():
            ds = make_dataset(g, name, dtype, L.dataset_shape(tail, H, W), fill, name in L.IMAGE_DATASETS, n, first)
            ds.attrs.update({"units": units, "description": meaning})
        objs = g.create_group("objects")
        for oname, obj in session.objects.items():
            og = objs.create_group(oname)
            kp_names = list(obj.keypoints)
            og.attrs.update({"id": obj.id, "keypoint_names": json.dumps(kp_names),
                             "keypoints_obj_m": np.array([obj.keypoints[k] for k in kp_names]).reshape(-1, 3),
                             "mesh_file": obj.mesh.name, "mesh_scale": obj.scale})
            for name, (dtype, tail, fill, units, meaning) in L.OBJECT_DATASETS.items():
                ds = make_dataset(og, name, dtype, L.dataset_shape(tail, n_keypoints=len(kp_names)), fill, False, n, first)
                ds.attrs.update({"units": units, "description": meaning})
                if name.startswith("keypoints"):
                    ds.attrs["keypoint_names"] = json.dumps(kp_names)
    if session.stereo:
        st = f.create_group("stereo")
        for key in ("T_right_left", "R", "T"):
            _compact_dataset(st, key, session.stereo[key])
        _compact_dataset(st, "baseline_m", float(session.stereo["baseline_m"]))
        st.attrs.update({"left_camera": str(session.stereo.get("left_camera", "")),
                         "right_camera": str(session.stereo.get("right_camera", "")), "units": "m"})


def _compact_dataset(group, name, value):
    """A small float64 dataset (array or scalar) in the compact layout: its data live in the
    object header (metadata), so nothing reaches the file before the next flush. (A contiguous
    dataset's data are written when it is closed, and a close that fails to write leaves HDF5
    unusable.) h5py's create_dataset makes scalars contiguous whatever it is told: hence the
    low-level calls."""
    a = np.array(value, dtype=np.float64)          # a contiguous copy; a scalar stays 0-d
    space = h5py.h5s.create_simple(a.shape) if a.shape else h5py.h5s.create(h5py.h5s.SCALAR)
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_layout(h5py.h5d.COMPACT)
    dsid = h5py.h5d.create(group.id, name.encode(), h5py.h5t.NATIVE_DOUBLE, space, dcpl=dcpl)
    dsid.write(h5py.h5s.ALL, h5py.h5s.ALL, a)


def _real_dataset_maker(compression):
    """make_dataset for a file that holds the data: images chunked one frame per chunk and
    compressed; the small datasets in fixed-size uncompressed chunks; all with Fletcher-32."""
    def make(group, name, dtype, tail, fill, image, n, first):
        dtype = np.dtype(dtype)
        if 0 in tail:                      # no keypoints: nothing to chunk
            return group.create_dataset(name, shape=(n,) + tail, dtype=dtype)
        if image:
            kw = compression_kwargs(compression, dtype.itemsize)
            chunks = (1,) + tail
        else:
            kw = {"fletcher32": True}
            chunks = (max(1, min(n, L.SMALL_CHUNK_FRAMES)),) + tail
        return group.create_dataset(name, shape=(n,) + tail, dtype=dtype, chunks=chunks, maxshape=(None,) + tail,
                                    fillvalue=np.array(fill).astype(dtype), **kw)
    return make


def _virtual_dataset_maker(shards):
    """make_dataset for a master file: each per-frame dataset is a VDS over the shards
    ``[(file name, {camera: (first, end)}), ...]`` (relative names: shards sit beside it)."""
    def make(group, name, dtype, tail, fill, image, n, first):
        cam = group.name.split("/")[2]
        dtype = np.dtype(dtype)
        if 0 in tail:
            return group.create_dataset(name, shape=(n,) + tail, dtype=dtype)
        lay = h5py.VirtualLayout(shape=(n,) + tail, dtype=dtype, maxshape=(n,) + tail)
        for fname, ranges in shards:
            a, b = ranges[cam]
            if b > a:
                lay[a:b] = h5py.VirtualSource(fname, group.name + "/" + name, shape=(b - a,) + tail)
        return group.create_virtual_dataset(name, lay, fillvalue=np.array(fill).astype(dtype))
    return make


def _hold_metadata(f):
    """Keep HDF5's dirty metadata in memory until the next flush (no evictions), so that the file
    on disk is the state of the last flush whatever happens after it."""
    cfg = f.id.get_mdc_config()
    cfg.incr_mode = 0            # H5C_incr__off
    cfg.flash_incr_mode = 0      # H5C_flash_incr__off
    cfg.decr_mode = 0            # H5C_decr__off
    cfg.evictions_enabled = False
    f.id.set_mdc_config(cfg)


# --------------------------------------------------------------------------- frames in
def _prefetch(iterable, depth=PREFETCH_FRAMES):
    """Iterate ``iterable`` in a daemon thread, up to ``depth`` items ahead; exceptions of the
    iterable are raised in the consumer. Closing the generator stops the thread."""
    q = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item):
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run():
        it = iter(iterable)
        try:
            for item in it:
                if not put(("item", item)):
                    return
            put(("end", None))
        except BaseException as e:        # handed to the consumer
            put(("error", e))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    thread = threading.Thread(target=run, daemon=True, name="ambfpp-prefetch")
    thread.start()
    try:
        while True:
            kind, value = q.get()
            if kind == "end":
                return
            if kind == "error":
                raise value
            yield value
    finally:
        stop.set()
        thread.join(timeout=5.0)


def _ordered_map(fn, items, workers=IMAGE_THREADS, depth=PREFETCH_FRAMES):
    """``map(fn, items)`` on ``workers`` threads, in order, at most ``depth`` items ahead;
    closing the generator drops the items not started."""
    from concurrent.futures import ThreadPoolExecutor
    it = iter(items)
    ex = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ambfpp-read")
    try:
        pending = deque(ex.submit(fn, x) for x in itertools.islice(it, depth))
        while pending:
            result = pending.popleft().result()
            for x in itertools.islice(it, 1):
                pending.append(ex.submit(fn, x))
            yield result
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def read_rgb(path, width, height):
    """A frame image as RGB uint8 (H, W, 3): OpenCV reads BGR(A) or grey, converted here.
    Raises DatasetError for a missing or unreadable file, a non-8-bit image or the wrong size.
    The bytes are read here and decoded from memory, so OpenCV prints no warning of its own
    on stderr for a file it cannot open."""
    import cv2
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"{path}: {'is a directory, expected a frame image' if p.is_dir() else 'no such frame image'}")
    try:
        data = np.fromfile(str(p), np.uint8)
    except OSError as e:
        raise DatasetError(f"{path}: cannot read the frame image ({e.strerror or e})") from None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise DatasetError(f"{path}: unreadable image")
    if img.dtype != np.uint8:
        raise DatasetError(f"{path}: expected an 8-bit image, got {img.dtype}")
    if img.shape[:2] != (height, width):
        raise DatasetError(f"{path}: image is {img.shape[1]}×{img.shape[0]}, the camera model says {width}×{height}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    return np.ascontiguousarray(img[:, :, 2::-1])


def _sub_session(session, key, first, end):
    """The session restricted to camera ``key``, frames [first, end) (for resume and shards)."""
    c = session.cameras[key]
    cam = dataclasses.replace(c, files=c.files[first:end], times=c.times[first:end],
                              poses={o: p[first:end] for o, p in c.poses.items()})
    return dataclasses.replace(session, cameras={key: cam})


def _labels_function(labels):
    """(function(session, camera_key) -> iterable of (camera_key, frame_index, FrameLabels),
    name recorded in the file) from the ``labels`` argument of package_session: the callable's
    ``labels_source`` attribute when it has one, else its module and qualified name."""
    if isinstance(labels, str):
        raise DatasetError(f"labels: expected a labels source, got the name {labels!r}: the packager does not render "
                           f"by itself; pass pipelines.render.session_labels({labels!r})")
    if callable(labels):
        name = getattr(labels, "labels_source", None)
        if not isinstance(name, str) or not name:
            name = f"{getattr(labels, '__module__', '')}.{getattr(labels, '__qualname__', type(labels).__name__)}"
        return labels, name
    raise DatasetError(f"labels: expected a labels source (a callable such as pipelines.render.session_labels"
                       f"('pyrender')), got {type(labels).__name__}")


class _CameraWriter:
    """Writes the rows of one camera group: images at once, the small per-frame datasets
    buffered and written at each checkpoint."""

    def __init__(self, f, g, session, key, first, end):
        self.f, self.g, self.key, self.first = f, g, key, first
        self.n = end - first
        self.done = self.flushed = int(g.attrs["frames_done"])
        cam = session.cameras[key]
        self.K, _, _ = _camera_intrinsics(cam)
        self.size = (cam.model.height, cam.model.width)
        self.names = list(session.objects)
        self.images = {k: g[k] for k in L.IMAGE_DATASETS}
        self.buffers, self.small = {}, {}
        for path in ("time", "source_index", *(f"objects/{o}/{k}" for o in self.names for k in L.OBJECT_DATASETS)):
            # kept open until the file closes: a dataset closed after a write flushes its chunk
            # cache then, and a write failing inside that close leaves HDF5 unusable
            self.small[path] = g[path]
            self.buffers[path] = _rows_on_disk(self.small[path], self.done)
        self.kp_index = None                # per object: indices into labels.keypoints, from the first frame
        self.kp_names = {o: list(session.objects[o].keypoints) for o in self.names}

    def _keypoint_index(self, labels):
        names = list(getattr(labels, "keypoint_names", ()))
        out = {}
        for j, oname in enumerate(self.names):
            want = [f"{oname}.{k}" for k in self.kp_names[oname]]
            missing = [w for w in want if w not in names]
            if missing:
                raise DatasetError(f"camera {self.key}: labels have no keypoint(s) {', '.join(missing)} "
                                   f"(labels give {', '.join(names) or 'none'})")
            out[oname] = np.array([names.index(w) for w in want], dtype=np.int64)
        return out

    def _check(self, labels, row):
        where = f"camera {self.key} frame {self.first + row}"
        if tuple(labels.objects) != tuple(self.names):
            raise DatasetError(f"{where}: labels list objects {list(labels.objects)}, the session {self.names}")
        for name, dtype in (("mask", np.uint16), ("depth", np.float32)):
            a = getattr(labels, name)
            if a.shape != self.size or a.dtype != dtype:
                raise DatasetError(f"{where}: labels.{name} is {a.dtype} {a.shape}, expected {np.dtype(dtype)} {self.size}")
        if self.kp_index is None and not np.allclose(labels.K, self.K, rtol=0, atol=1e-9):
            raise DatasetError(f"{where}: labels were made with K {np.asarray(labels.K).tolist()}, "
                               f"the file stores {self.K.tolist()}")

    def write(self, row, rgb, labels, frame_time):
        """Write frame ``row`` (0-based in this file) from its RGB image and FrameLabels."""
        from ..geometry import matrix_to_quat
        self._check(labels, row)
        if self.kp_index is None:
            self.kp_index = self._keypoint_index(labels)
        depth = labels.depth
        if not np.isfinite(depth).all():
            depth = np.where(np.isfinite(depth), depth, np.float32(0))
        self.images["rgb"][row] = rgb
        self.images["depth"][row] = depth
        self.images["mask"][row] = labels.mask
        b = self.buffers
        b["time"][row] = frame_time
        b["source_index"][row] = self.first + row
        present = np.asarray(labels.present, dtype=bool)
        T = np.where(present[:, None, None], np.asarray(labels.T_cam_obj, dtype=np.float64), np.nan)
        q = np.full((len(present), 4), np.nan)
        if present.any():
            q[present] = matrix_to_quat(T[present, :3, :3])
        for j, oname in enumerate(self.names):
            p = f"objects/{oname}/"
            kp = self.kp_index[oname]
            b[p + "present"][row] = present[j]
            b[p + "T_cam_obj"][row] = T[j]
            b[p + "quaternion_xyzw"][row] = q[j]
            b[p + "translation_m"][row] = T[j, :3, 3]
            b[p + "visib_fract"][row] = labels.visib_fract[j]
            b[p + "px_count_visib"][row] = labels.px_visib[j]
            b[p + "px_count_all"][row] = labels.px_all[j]
            b[p + "bbox"][row] = labels.bbox_visib[j]
            b[p + "bbox_obj"][row] = labels.bbox_obj[j]
            b[p + "keypoints_px"][row] = np.asarray(labels.keypoints)[kp]
            b[p + "keypoints_visible"][row] = np.asarray(labels.keypoint_visible)[kp]
        self.done = row + 1

    def checkpoint(self):
        """Write the buffered rows since the last checkpoint, set frames_done, flush."""
        if self.done == self.flushed:
            return
        sl = slice(self.flushed, self.done)
        for path, buf in self.buffers.items():
            self.small[path][sl] = buf[sl]
        self.g.attrs["frames_done"] = self.done
        self.f.flush()
        self.flushed = self.done


# --------------------------------------------------------------------------- targets
def _targets(out, session, shard_frames):
    counts = {k: len(c) for k, c in session.cameras.items()}
    if not shard_frames:
        return [_Target(out, {k: (0, n) for k, n in counts.items()})]
    count = math.ceil(max(counts.values()) / shard_frames)
    return [_Target(out.with_name(f"{out.stem}-{i:05d}{out.suffix}"),
                    {k: (min(i * shard_frames, n), min((i + 1) * shard_frames, n)) for k, n in counts.items()},
                    i, count) for i in range(count)]


def _attr_value(v):
    return v.decode() if isinstance(v, bytes) else v


def _matches(f, meta, target):
    """Why an existing file cannot be continued / kept for this run ('' when it can)."""
    want = {**meta, "shard_index": target.shard_index}
    for key in RESUME_KEYS:
        have = _attr_value(f.attrs.get(key))
        if have != want[key] and not (isinstance(have, np.generic) and have.item() == want[key]):
            return f"{key} is {have!r} in the file, {want[key]!r} for this run"
    return ""


def _chunked_datasets(g):
    """(relative name, dataset) of the chunked per-frame datasets of a camera group."""
    names = list(L.FRAME_DATASETS) + [f"objects/{o}/{k}" for o in g["objects"] for k in L.OBJECT_DATASETS]
    return [(n, g[n]) for n in names if g[n].chunks is not None]


def _rows_on_disk(ds, done):
    """A copy of dataset ``ds`` in memory with its first ``done`` rows read from the file and the
    others at the fill value (rows past ``done`` may sit in chunks that are to be written again)."""
    buf = np.full(ds.shape, ds.fillvalue, dtype=ds.dtype)
    if done:
        buf[:done] = ds[:done]
    return buf


def _first_missing_row(ds, done):
    """The first row < done whose chunk is not allocated in the file, or None."""
    step = ds.chunks[0]
    zeros = (0,) * (ds.ndim - 1)
    for row in range(0, done, step):
        if ds.id.get_chunk_info_by_coord((row,) + zeros).byte_offset is None:
            return row
    return None


# --------------------------------------------------------------------------- checksums
def fletcher32(data) -> int:
    """HDF5's Fletcher-32 checksum (``H5_checksum_fletcher32``) of the bytes ``data``: 16-bit
    big-endian words (an odd last byte is the high byte of a last word), both sums modulo 65535,
    with 65535 standing for a non-zero multiple of 65535 (HDF5 folds the carries that way); the
    result is ``sum2 << 16 | sum1``. Vectorised: no loop over the words."""
    b = np.frombuffer(data, np.uint8)
    if b.size % 2:
        b = np.concatenate([b, np.zeros(1, np.uint8)])
    w = b.view(">u2").astype(np.int64)
    total = int(w.sum())
    if total == 0:
        return 0
    n = w.size
    acc = 0                              # Σ (n − i)·w_i mod 65535, in blocks that never overflow int64
    for a in range(0, n, 1 << 20):
        k = np.arange(a, min(a + (1 << 20), n), dtype=np.int64)
        acc = (acc + int(((n - k) % 65535 * w[a:a + k.size]).sum() % 65535)) % 65535
    return ((acc or 65535) << 16) | (total % 65535 or 65535)


def _fletcher_ok(raw) -> bool:
    """Whether a raw chunk (filtered bytes + the 4-byte checksum HDF5's Fletcher-32 filter appends,
    little endian) passes the check HDF5 makes on reading it (the byte-swapped form of files older
    than HDF5 1.6.3 counts too)."""
    if len(raw) < 4:
        return False
    stored = int.from_bytes(raw[-4:], "little")
    c = fletcher32(raw[:-4]).to_bytes(4, "little")
    return stored in (int.from_bytes(c, "little"), int.from_bytes(bytes([c[1], c[0], c[3], c[2]]), "little"))


def _chunks(ds):
    """(first row, byte offset, size, filter mask) of every allocated chunk of ``ds``, by row."""
    out = []
    if hasattr(ds.id, "chunk_iter"):
        ds.id.chunk_iter(lambda i: out.append((i.chunk_offset[0], i.byte_offset, i.size, i.filter_mask)))
    else:                                                   # pragma: no cover - older h5py
        for k in range(ds.id.get_num_chunks()):
            i = ds.id.get_chunk_info(k)
            out.append((i.chunk_offset[0], i.byte_offset, i.size, i.filter_mask))
    return sorted(out)


def _bad_chunk_rows(ds, raw_file, rows_below=None):
    """First rows of the chunks of ``ds`` (those starting below ``rows_below``; all when None) that
    fail their Fletcher-32 checksum. The raw bytes are read from ``raw_file`` (the HDF5 file opened
    in binary) and checked without decompressing; a dataset whose pipeline does not end with the
    Fletcher-32 filter is read through HDF5 instead, which checks it on the way."""
    dcpl = ds.id.get_create_plist()
    filters = [dcpl.get_filter(i)[0] for i in range(dcpl.get_nfilters())]
    step = ds.chunks[0]
    bad = []
    for row, offset, size, mask in _chunks(ds):
        if rows_below is not None and row >= rows_below:
            continue
        if filters and filters[-1] == h5py.h5z.FILTER_FLETCHER32 and not mask & (1 << (len(filters) - 1)):
            raw_file.seek(offset)
            ok = _fletcher_ok(raw_file.read(size))
        else:
            try:
                ds[row:min(row + step, ds.shape[0])]
                ok = True
            except OSError:
                ok = False
        if not ok:
            bad.append(row)
    return bad


def _verify_chunks(f, path, done):
    """{camera: frames to keep}: for each camera group of the open file ``f`` (at ``path``) that
    has a chunk failing its Fletcher-32 checksum, the first row of the first bad chunk below
    ``done[camera]`` (the rows from there are written again), or ``done[camera]`` itself when the
    only bad chunks are small-dataset chunks past it (they are mended: later checkpoints would
    read them back). Image chunks past ``done`` are not read: they are written whole again."""
    rewind = {}
    with open(path, "rb") as raw:
        for key, g in f["cameras"].items():
            d = done[key]
            first, mend = d, False
            for name, ds in _chunked_datasets(g):
                small = name not in L.IMAGE_DATASETS
                for row in _bad_chunk_rows(ds, raw, None if small else d):
                    if row < d:
                        first = min(first, row)
                    else:
                        mend = True
            if first < d or mend:
                rewind[key] = first
    return rewind


def _rewind(g, row):
    """Set camera group ``g`` back to ``row`` frames done: every chunk of its small datasets that
    holds rows ≥ ``row`` is written whole again (rows below ``row`` from the file, the rest at the
    fill value), so a damaged chunk there is replaced instead of read back; image chunks past
    ``row`` are written whole again as the frames come."""
    for name, ds in _chunked_datasets(g):
        if name in L.IMAGE_DATASETS:
            continue
        step = ds.chunks[0]
        start = row // step * step
        keep = ds[start:row] if row > start else None
        for a in range(start, ds.shape[0], step):
            b = min(a + step, ds.shape[0])
            block = np.full((b - a,) + ds.shape[1:], ds.fillvalue, dtype=ds.dtype)
            if a == start and keep is not None:
                block[:row - start] = keep
            ds[a:b] = block
        ds.flush()                      # write the chunk cache now, not when ``ds`` is closed
    g.attrs["frames_done"] = row


def _open_partial(target, meta):
    """Reopen a .partial file to resume it: same run settings, every counted chunk allocated, and
    every kept chunk through its Fletcher-32 checksum (a camera with a bad one restarts at that
    chunk's first frame). Returns (open file, {camera: frame written again from}); raises
    DatasetError when the file cannot be resumed."""
    try:
        f = h5py.File(target.partial, "r+", rdcc_nbytes=0)
    except OSError as e:
        raise DatasetError(f"{target.partial}: cannot resume, the partial file does not open ({_one_line(e)}); "
                           "run without resume to start again") from None
    try:
        why = _matches(f, meta, target)
        if why:
            raise DatasetError(f"{target.partial}: cannot resume: {why}; run without resume to start again")
        done = {}
        for key, g in f["cameras"].items():
            done[key] = int(g.attrs["frames_done"])
            for name, ds in _chunked_datasets(g):
                row = _first_missing_row(ds, done[key])
                if row is not None:
                    raise DatasetError(f"{target.partial}: cannot resume: {key}/{name} frame {row} is counted as "
                                       "written but has no data; run without resume to start again")
        rewind = _verify_chunks(f, target.partial, done)
        for key, row in rewind.items():
            _rewind(f["cameras"][key], row)
        if rewind:
            f.flush()
        rewind = {key: row for key, row in rewind.items() if row < done[key]}
    except DatasetError:
        f.close()
        raise
    except (OSError, KeyError, ValueError, TypeError) as e:
        f.close()
        raise DatasetError(f"{target.partial}: cannot resume, the partial file is damaged ({_one_line(e)}); "
                           "run without resume to start again") from None
    first = {key: target.ranges[key][0] for key in rewind}
    return f, {key: first[key] + row for key, row in rewind.items()}


def _complete_file(target, meta):
    """(complete, bad) for the target's final file: complete when it exists, is marked complete,
    was made by the same run settings and every chunk passes its Fletcher-32 checksum; bad lists
    (camera, first frame) of the chunks that failed (the file is then written again)."""
    if not target.final.exists():
        return False, []
    try:
        with h5py.File(target.final, "r") as f:
            if not bool(f.attrs.get("complete", False)) or _matches(f, meta, target):
                return False, []
            done = {key: int(g.attrs["frames_done"]) for key, g in f["cameras"].items()}
            bad = _verify_chunks(f, target.final, done)
    except (OSError, KeyError, ValueError, TypeError):
        return False, []
    return not bad, [(key, target.ranges[key][0] + row) for key, row in bad.items()]


def _finish(f, path, final):
    """Mark complete, flush, close, fsync and rename ``path`` to ``final``."""
    f.attrs["complete"] = True
    f.flush()
    f.close()
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(path, final)


# --------------------------------------------------------------------------- storage faults
def _one_line(e):
    """An exception's message on one line (h5py's messages hold newlines)."""
    return " ".join(str(e).split())


def _errno_of(e):
    """The errno of an OSError from a failed write (h5py gives it in the message), or None."""
    if getattr(e, "errno", None):
        return e.errno
    m = re.search(r"errno = (\d+)", str(e))
    return int(m.group(1)) if m else None


def _abandon(f):
    """Close the h5py file ``f`` after a failed write without HDF5 writing anything more to it:
    its file descriptor is first pointed at /dev/null, so the file on disk keeps the state of the
    last checkpoint (what ``--resume`` continues from) and HDF5's closing flush cannot fail again
    (a failed close leaves HDF5 in a state that crashes the interpreter later). Errors on the way
    are dropped: the write error is the one reported."""
    try:
        fd = f.id.get_vfd_handle()
        null = os.open(os.devnull, os.O_RDWR)
        try:
            os.dup2(null, fd)
        finally:
            os.close(null)
    except Exception:
        pass
    try:
        f.close()
    except Exception:
        pass


def _resumable(path):
    """Whether the partial file at ``path`` still opens as the state of a checkpoint (a write that
    failed inside a flush can leave the superblock pointing past the end of the file): it opens,
    is not complete, and every chunk counted as written is allocated."""
    try:
        with h5py.File(path, "r") as f:
            if bool(f.attrs.get("complete", True)):
                return False
            for g in f["cameras"].values():
                done = int(g.attrs["frames_done"])
                if any(_first_missing_row(ds, done) is not None for _, ds in _chunked_datasets(g)):
                    return False
        return True
    except Exception:
        return False


def _storage_error(e, path, kept, left=None):
    """The DatasetError of a failed write to ``path``: one line with the file, the reason and what
    is left (``kept``: whether the partial file holds the frames of its last checkpoint; ``left``:
    another account of it, after the hint)."""
    code = _errno_of(e)
    reason = os.strerror(code) if code else _one_line(e)
    if code == errno.ENOSPC:
        hint = "free some space"
    elif code == errno.EDQUOT:
        hint = "raise the quota or free some space"
    elif code == errno.EFBIG:
        hint = "use --shard-frames for smaller files"
    else:
        hint = "check the disk"
    if left is not None:
        left = hint + " and " + left
    elif kept:
        left = "the frames of its last checkpoint are kept there: " + hint + " and run again with --resume"
    else:
        left = "nothing was kept: " + hint + " and run again"
    return DatasetError(f"{path}: cannot write ({reason}); no training set was made, {left}")


class _Progress:
    """Frames done (on disk or written this run) with a tqdm bar and an optional callback."""

    def __init__(self, total, progress, desc):
        from tqdm import tqdm
        self.total, self.done, self.written = total, 0, 0
        self.callback = progress if callable(progress) else None
        self.bar = tqdm(total=total, disable=progress is not True, unit="frame", file=sys.stderr, desc=desc)

    def skip(self, n):
        """Frames found already on disk."""
        self.done += n
        self.bar.update(n)

    def frame(self):
        self.done += 1
        self.written += 1
        self.bar.update(1)

    def checkpoint(self):
        if self.callback is not None:
            self.callback(self.done, self.total)

    def close(self):
        self.bar.close()


def _fill(f, target, session, labels_fn, prog, checkpoint_frames, resumed):
    """Write every remaining frame of ``target`` into the open file ``f``."""
    for key, (first, end) in target.ranges.items():
        g = f["cameras"][key]
        w = _CameraWriter(f, g, session, key, first, end)
        resumed[key] = resumed.get(key, 0) + w.done
        prog.skip(w.done)
        if w.done >= w.n:
            continue
        start = first + w.done
        sub = _sub_session(session, key, start, end)
        cam = session.cameras[key]
        images = _ordered_map(lambda p: read_rgb(p, cam.model.width, cam.model.height), cam.files[start:end])
        try:
            with closing(_prefetch(labels_fn(sub, key))) as lab, closing(images) as img:
                for (lkey, idx, labels), rgb in zip(lab, img):
                    row = w.done
                    if lkey != key or idx != row - (start - first):
                        raise DatasetError(f"labels out of order: expected camera {key} frame {start - first + row}, "
                                           f"got camera {lkey} frame {idx}")
                    with _writing():
                        w.write(row, rgb, labels, float(cam.times[first + row]))
                    prog.frame()
                    if w.done - w.flushed >= checkpoint_frames:
                        with _writing():
                            w.checkpoint()
                        prog.checkpoint()
        except _WriteError:
            raise                       # nothing more is written to a file whose writes fail
        except BaseException:
            try:
                w.checkpoint()          # keep what is done, for --resume
            except Exception:           # keep the original error
                pass
            raise
        with _writing():
            w.checkpoint()
        if w.done < w.n:
            raise DatasetError(f"labels for camera {key} stopped after frame {first + w.done - 1} of {first + w.n - 1}")
        prog.checkpoint()


class _WriteError(Exception):
    """An error of a write to the file being made: an OSError, or the RuntimeError h5py raises
    for a failed flush (wrapped, so that an OSError of the labels source or of the frame images
    is not taken for a failed write)."""

    def __init__(self, error):
        super().__init__(str(error))
        self.error = error


@contextlib.contextmanager
def _writing():
    """Turn an OSError or RuntimeError of the HDF5 writes inside the block into a _WriteError."""
    try:
        yield
    except (OSError, RuntimeError) as e:
        raise _WriteError(e) from None


def _refuse_directories(paths):
    """DatasetError when one of ``paths`` (files to write) is an existing directory."""
    for p in paths:
        if p.is_dir():
            raise DatasetError(f"{p}: is a directory; the output must name the HDF5 file to write "
                               f"(e.g. {p / 'train.h5'})")


def _write_target(target, session, meta, compression, labels_fn, prog, checkpoint_frames, resume, resumed, repaired):
    """Write (or resume) one file of the run and rename it into place. A failed write (OSError)
    becomes one DatasetError naming the partial file (see :func:`_storage_error`)."""
    f, kept, created = None, False, False
    try:
        if resume and target.partial.exists():
            f, rewound = _open_partial(target, meta)
            kept = True
            if rewound:
                repaired[target.final.name] = sorted(rewound.items())
        else:
            with _writing():
                if target.partial.exists():
                    target.partial.unlink()
                created = True
                f = h5py.File(target.partial, "w", rdcc_nbytes=0)
                _hold_metadata(f)          # nothing reaches the disk before the flush (no torn skeleton)
                extra = ({"shard_index": target.shard_index, "shard_count": target.shard_count}
                         if target.shard_count else {"shard_index": -1})
                _write_skeleton(f, session, meta, target.ranges, _real_dataset_maker(compression), extra)
                f.flush()
            kept = True
        _hold_metadata(f)
        _fill(f, target, session, labels_fn, prog, checkpoint_frames, resumed)
        with _writing():
            _finish(f, target.partial, target.final)
    except _WriteError as e:
        if f is not None:
            _abandon(f)
        kept = kept and _resumable(target.partial)
        if not kept and target.partial.exists():
            target.partial.unlink()
        raise _storage_error(e.error, target.partial, kept) from None
    except BaseException as e:
        if f is not None:
            try:
                f.close()
            except Exception:             # closing flushes: it can fail for want of space too
                _abandon(f)
        if created and isinstance(e, AmbfppError):
            # an input error (a frame image, a mesh, the labels): a .partial this run made is
            # removed, nothing is left at the output path; an interruption (Ctrl-C, kill) keeps it
            # for --resume, and a .partial resumed from an earlier run is kept as it is
            try:
                target.partial.unlink()
            except FileNotFoundError:
                pass
        raise


def _write_master(out, session, meta, targets):
    """The virtual-dataset master file over the shards ``targets``, renamed into place."""
    master = _Target(out, {k: (0, len(c)) for k, c in session.cameras.items()})
    f = None
    try:
        with _writing():
            f = h5py.File(master.partial, "w")
            _hold_metadata(f)
            _write_skeleton(f, session, meta, master.ranges,
                            _virtual_dataset_maker([(t.final.name, t.ranges) for t in targets]),
                            {"shard_index": -1, "shards": json.dumps([t.final.name for t in targets])})
            for key, c in session.cameras.items():
                f["cameras"][key].attrs["frames_done"] = len(c)
            _finish(f, master.partial, master.final)
    except _WriteError as e:
        if f is not None:
            _abandon(f)
        if master.partial.exists():
            master.partial.unlink()
        raise _storage_error(e.error, master.partial, False,
                             "run again with --resume (the complete shards are kept)") from None


def package_session(session_path, out_path, compression=L.DEFAULT_COMPRESSION, shard_frames=None, resume=False,
                    labels=None, progress=True, checkpoint_frames=CHECKPOINT_FRAMES) -> PackageResult:
    """Package a session (frames + labels) into an HDF5 training set.

    session_path: session.yaml, its folder, or a :class:`pipelines.io.Session`.
    out_path: the .h5 file to write (with shards: the master; shards are ``<stem>-00000.h5``…
    beside it); an existing directory is refused at once. compression: one of gzip (default),
    lzf, blosc-lz4, zstd, none (see :mod:`pipelines.dataset.layout`). shard_frames: frames per
    shard, None for one file. resume: continue an interrupted run from its ``.partial`` file (and
    keep complete shards), after checking the Fletcher-32 checksum of every chunk it keeps.
    labels: the labels source, a callable ``(session, camera_key) -> iterable of (camera_key,
    frame_index, FrameLabels)`` (frame indices relative to the session it is given), e.g.
    ``pipelines.render.session_labels("pyrender")`` (what ``ambfpp package`` passes); its
    ``check(session, camera_keys)`` method, when it has one, is called before anything is
    written (it raises for bad frame images or meshes); its
    ``labels_source`` attribute, when it has one, is the name recorded in the file (else its
    module and qualified name). progress: True for a tqdm bar on stderr, False for none, or a
    callable ``(frames_done, frames_total)`` called after each checkpoint. checkpoint_frames:
    frames between flushes.
    Returns a :class:`PackageResult`. Raises DatasetError for bad arguments, a partial file that
    cannot be resumed, or a failed write (disk full: one line naming the file, no final file).
    Layout and write protocol: module docstrings.
    """
    t0 = time.perf_counter()
    out = Path(out_path)
    _refuse_directories([out, out.with_name(out.name + ".partial")])
    if labels is None:
        raise DatasetError("labels: no labels source given (e.g. pipelines.render.session_labels('pyrender'))")
    labels_fn, labels_source = _labels_function(labels)
    if compression not in L.COMPRESSIONS:
        raise DatasetError(f"unknown compression {compression!r}; expected one of {', '.join(L.COMPRESSIONS)}")
    compression_kwargs(compression, 1)                  # fails early when hdf5plugin is missing
    if shard_frames is not None and (not isinstance(shard_frames, int) or shard_frames < 1):
        raise DatasetError(f"shard_frames must be a positive integer or None, got {shard_frames!r}")
    if not isinstance(checkpoint_frames, int) or checkpoint_frames < 1:
        raise DatasetError(f"checkpoint_frames must be a positive integer, got {checkpoint_frames!r}")
    if isinstance(session_path, (str, bytes, os.PathLike)):
        from ..io import read_session
        session = read_session(session_path)
    else:
        session = session_path
    empty = [k for k, c in session.cameras.items() if len(c) == 0]
    if empty:
        raise DatasetError(f"session {session.name}: camera(s) {', '.join(empty)} have no frames")
    meta = _root_meta(session, compression, labels_source, shard_frames)
    targets = _targets(out, session, shard_frames)
    _refuse_directories([p for t in targets for p in (t.final, t.partial)])
    check = getattr(labels, "check", None)
    if callable(check):              # the labels source checks its inputs (frame images, meshes) first
        check(session, list(session.cameras))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DatasetError(f"{out.parent}: cannot make the output folder ({e.strerror or _one_line(e)})") from None
    total = sum(len(c) for c in session.cameras.values())
    prog = _Progress(total, progress, f"package {session.name}")
    resumed, repaired = {}, {}
    try:
        for target in targets:
            if resume and not target.partial.exists():
                complete, bad = _complete_file(target, meta)
                if complete:
                    for key, (a, b) in target.ranges.items():
                        resumed[key] = resumed.get(key, 0) + (b - a)
                        prog.skip(b - a)
                    continue
                if bad:                  # a kept shard that fails its checksums is written again, whole
                    repaired[target.final.name] = sorted((key, a) for key, (a, b) in target.ranges.items())
            _write_target(target, session, meta, compression, labels_fn, prog, checkpoint_frames, resume, resumed,
                          repaired)
    finally:
        prog.close()
    shards = []
    if shard_frames:
        shards = [t.final for t in targets]
        _write_master(out, session, meta, targets)
    size = sum(p.stat().st_size for p in [out, *shards])
    return PackageResult(out, shards, {k: len(c) for k, c in session.cameras.items()}, compression, size,
                         time.perf_counter() - t0, prog.written, resumed, repaired)
