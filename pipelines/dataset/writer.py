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
* labels and frame images come from label worker processes (``workers`` > 1: frame i of a range
  goes to worker i mod n, started with multiprocessing's spawn method; each re-creates the labels
  source from its pickle, renders its frames in order with one renderer per camera, decodes (and
  rectifies) their images and puts mask, depth and rgb into preallocated shared-memory frame slots,
  WORKER_SLOTS per worker; the rest of the labels comes through a queue), or from this process
  (``workers`` 1, or a labels source that does not pickle: the labels in a background thread, frame
  images decoded by two more). Either way they run a few frames ahead of the writer;
* image chunks are compressed in a thread pool and stored with ``write_direct_chunk``
  (:class:`_ChunkCodec`: HDF5's own shuffle + deflate + Fletcher-32 pipeline of the dataset,
  applied with numpy and ISA-L's or zlib's deflate, which release the GIL), up to IN_FLIGHT_FRAMES frames at a time and
  rows in any order; a checkpoint waits for every queued chunk first, so ``frames_done`` only
  counts rows whose chunks are on disk. The chunks read back through HDF5 exactly as HDF5's own
  writes do (tested), checksums included, so ``--resume``'s verification applies unchanged;
  datasets with other filters (lzf, blosc, zstd) are written by HDF5 from the same threads (one
  at a time: h5py holds one lock). After a failed chunk write no other write is tried;
* a label worker that dies (killed, a crash in the renderer) stops the run with one DatasetError
  naming it and the frame; the ``.partial`` file keeps its last checkpoint for ``--resume`` and
  no final file is made. Workers ignore SIGINT (Ctrl-C stops the run in this process, which ends
  them) and exit when this process dies (kill -9);
* parts (``cameras``, ``frames``; :func:`package_part`) and rectified frames (``rectify``;
  :func:`rectified_session`) are written by the same protocol; the root attributes ``part`` and
  ``rectification`` record them and are compared on resume.
"""

import contextlib
import copy
import dataclasses
import datetime
import errno
import itertools
import json
import math
import os
import pickle
import queue
import re
import signal
import sys
import threading
import time
import warnings
import zlib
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
#: frames whose image chunks may be compressed / written at once (bounds memory: ~3 MB a 640×480 frame)
IN_FLIGHT_FRAMES = 8
#: frames of a run per label worker process when ``workers`` is left to its default (a worker's start-up,
#: 1.5–2.5 s of imports, GL context and camera set-up per camera, costs more than it saves on fewer frames)
MIN_FRAMES_PER_WORKER = 100
#: shared-memory frame slots per label worker (how far a worker may run ahead of the writer)
WORKER_SLOTS = 4
#: root attributes that must agree for a .partial file or a shard to be resumed / kept
RESUME_KEYS = ("schema_version", "session_hash", "labels_source", "compression", "shard_frames", "shard_index",
               "part", "rectification")
#: RESUME_KEYS that files written before they existed lack ("" = a whole session, raw frames)
_NEWER_KEYS = ("part", "rectification")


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


def _root_meta(session, compression, labels_source, shard_frames, part="", rectification=""):
    """Root attributes of a file of ``session`` (the cameras it holds); ``part``: "" for every frame
    of those cameras, else JSON {"cameras", "frames"} (:func:`package_part`); ``rectification``: ""
    for frames stored as recorded, else the JSON of :func:`rectified_session`."""
    return {"schema": L.SCHEMA, "schema_version": L.SCHEMA_VERSION, "creator": "ambfpp",
            "creator_version": __version__, "session_name": session.name, "session_hash": session.hash,
            "labels_source": labels_source, "units": json.dumps(L.UNITS),
            "conventions": json.dumps(L.CONVENTIONS),
            "objects": json.dumps({n: o.id for n, o in session.objects.items()}),
            "cameras": json.dumps(list(session.cameras)), "compression": _compression_attr(compression),
            "requires_hdf5plugin": bool(L.COMPRESSIONS[compression]["requires"]),
            "shard_frames": int(shard_frames or 0), "part": part, "rectification": rectification,
            "layout": L.__doc__}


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
            a, b = ranges.get(cam, (0, 0))             # a part file may hold some cameras only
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
    if img.ndim == 2 or img.shape[2] == 1:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)      # 0.1 ms; a reversed-channel numpy copy takes 1–2 ms


def _sub_session(session, key, first, end, step=1):
    """The session restricted to camera ``key``, frames first, first + step, … < end (for resume,
    shards, parts and the label workers, which take every ``step``-th frame)."""
    c = session.cameras[key]
    sl = slice(first, end, step)
    cam = dataclasses.replace(c, files=c.files[sl], times=c.times[sl], poses={o: p[sl] for o, p in c.poses.items()})
    return dataclasses.replace(session, cameras={key: cam})


# --------------------------------------------------------------------------- rectification
class _Rectifier:
    """Rectifies the frames of one camera: ``cv2.initUndistortRectifyMap(K, dist, R, P)`` (the maps
    made on first use, in the process that reads the frames) and ``cv2.remap`` with bilinear
    interpolation, black outside the recorded image. Picklable (the maps are not pickled)."""

    def __init__(self, K, dist, R, P, width, height):
        self.K, self.dist, self.R, self.P = (np.array(a, dtype=np.float64) for a in (K, dist, R, P))
        self.size = (int(width), int(height))
        self._maps = None

    def __getstate__(self):
        return {**self.__dict__, "_maps": None}

    def __call__(self, rgb):
        """The rectified RGB uint8 (H, W, 3) image of the recorded ``rgb``."""
        import cv2
        if self._maps is None:
            self._maps = cv2.initUndistortRectifyMap(self.K, self.dist, self.R, self.P, self.size, cv2.CV_16SC2)
        return cv2.remap(rgb, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _read_stereo(session, rectify):
    """(stereo dict, name for messages) of the ``rectify`` argument of package_session."""
    if rectify is True:
        if not session.stereo:
            raise DatasetError(f"session {session.name}: rectify=True needs the session's stereo calibration "
                               "(session.yaml key stereo); give the stereo YAML instead")
        return session.stereo, "the session's stereo YAML"
    if isinstance(rectify, dict):
        return rectify, "the stereo calibration given"
    if isinstance(rectify, (str, os.PathLike)):
        from ..io import read_stereo_yaml
        return read_stereo_yaml(rectify), str(rectify)
    raise DatasetError(f"rectify: expected a stereo YAML path, a stereo dict or True, got {type(rectify).__name__}")


def rectified_session(session, rectify):
    """The session as the packager stores it with ``rectify``: every camera rectified with the
    stereo calibration (a stereo YAML path, its dict from :func:`pipelines.io.read_stereo_yaml`,
    or True for the session's own ``stereo``).

    Each camera is the calibration's ``left_camera`` (R1, P1) or ``right_camera`` (R2, P2), found
    by camera key or by the camera YAML's name. Its model keeps K and the distortion of the
    recorded frames, takes R and P from the calibration and is marked rectified, so the labels
    are rendered for the rectified camera (:func:`pipelines.render.camera_plan` with
    ``rectified=True``: K = P[:, :3], no distortion, poses rotated by R: T_rect_obj = [R|0] T_cam_obj).
    The stereo relation becomes that of the rectified frames: R_rect = R2 R R1ᵀ (identity up to
    rounding), T_rect = R2 T, T_right_left likewise.

    Returns (session, {camera key: rectifier of its frames}, the JSON recorded in the root attribute
    ``rectification``). Raises DatasetError for a camera that is not in the pair, already rectified
    frames or an image size that differs from the calibration's.
    """
    st, where = _read_stereo(session, rectify)
    for k in ("R1", "R2", "P1", "P2", "R", "T"):
        if k not in st:
            raise DatasetError(f"{where}: no {k}; expected a stereo YAML of `ambfpp calibrate stereo`")
    names = {"left": str(st.get("left_camera", "left")), "right": str(st.get("right_camera", "right"))}
    size = (st.get("image_width"), st.get("image_height"))
    cams, rect = {}, {}
    for key, cam in session.cameras.items():
        side = next((s for s, n in names.items() if n == key), None) or \
            next((s for s, n in names.items() if n == cam.model.name), None)
        if side is None:
            raise DatasetError(f"{where}: camera {key} (camera YAML name {cam.model.name!r}) is neither its "
                               f"left_camera {names['left']!r} nor its right_camera {names['right']!r}")
        if cam.rectified:
            raise DatasetError(f"session {session.name}: camera {key} frames are already rectified "
                               "(session.yaml rectified: true); package them without rectify")
        m = cam.model
        if size != (None, None) and (int(size[0]), int(size[1])) != (m.width, m.height):
            raise DatasetError(f"{where}: image size {int(size[0])}×{int(size[1])}, camera {key} has "
                               f"{m.width}×{m.height} frames")
        R, P = (np.asarray(st[k + ("1" if side == "left" else "2")], dtype=np.float64) for k in ("R", "P"))
        model = dataclasses.replace(m, R=R, P=P)
        cams[key] = dataclasses.replace(cam, model=model, rectified=True)
        rect[key] = _Rectifier(m.K, m.dist, R, P, m.width, m.height)
    R1, R2 = (np.asarray(st[k], dtype=np.float64) for k in ("R1", "R2"))
    Rr = R2 @ np.asarray(st["R"], dtype=np.float64) @ R1.T
    Tr = R2 @ np.asarray(st["T"], dtype=np.float64).reshape(3)
    T_rl = np.eye(4)
    T_rl[:3, :3], T_rl[:3, 3] = Rr, Tr
    stereo = {"R": Rr, "T": Tr, "T_right_left": T_rl, "baseline_m": float(np.linalg.norm(Tr)),
              "left_camera": names["left"], "right_camera": names["right"]}
    info = json.dumps({"source": Path(str(where)).name if isinstance(rectify, (str, os.PathLike)) else where,
                       "left_camera": names["left"], "right_camera": names["right"],
                       **{k: np.asarray(st[k], dtype=np.float64).tolist() for k in ("R1", "P1", "R2", "P2")},
                       "images": "cv2.initUndistortRectifyMap(K, distortion, R, P) + cv2.remap, bilinear, black "
                                 "outside the recorded frame",
                       "labels": "rendered for the rectified camera: K = P[:, :3], no distortion, T_cam_obj "
                                 "rotated by R"})
    return dataclasses.replace(session, cameras=cams, stereo=stereo), rect, info


# --------------------------------------------------------------------------- frame sources
def _read_frame(path, width, height, rectifier=None):
    """The frame image as stored: :func:`read_rgb`, rectified when ``rectifier`` is given."""
    rgb = read_rgb(path, width, height)
    return rgb if rectifier is None else rectifier(rgb)


class _LocalFrames:
    """Frames and labels made in this process: the labels source in a background thread, frame
    images decoded (and rectified) by IMAGE_THREADS threads, a few frames ahead of the writer."""

    workers = 1

    def __init__(self, labels_fn, rectifiers=None):
        self.labels_fn, self.rectifiers = labels_fn, rectifiers or {}

    def frames(self, session, key, start, end):
        """Yields ((camera key, frame index relative to ``start``, FrameLabels), rgb) for frames
        [start, end) of camera ``key``, in order; stops early when the labels do."""
        cam = session.cameras[key]
        sub = _sub_session(session, key, start, end)
        rect = self.rectifiers.get(key)
        images = _ordered_map(lambda p: _read_frame(p, cam.model.width, cam.model.height, rect), cam.files[start:end])
        with closing(_prefetch(self.labels_fn(sub, key))) as lab, closing(images) as img:
            yield from zip(lab, img)

    def close(self):
        pass


def _portable_error(e):
    """An exception as it can cross a process boundary: (module, class name, message, __dict__).
    Pickling an exception calls its class with ``args``, which fails for classes whose
    constructor takes other arguments (FileFormatError); this keeps the class and the message."""
    try:
        state = pickle.loads(pickle.dumps(vars(e)))
    except Exception:
        state = {}
    return type(e).__module__, type(e).__qualname__, str(e), state


def _rebuild_error(portable):
    """The exception of :func:`_portable_error`: the same class (when it can be imported) and message."""
    module, name, message, state = portable
    cls = None
    try:
        import importlib
        cls = importlib.import_module(module)
        for part in name.split("."):
            cls = getattr(cls, part)
    except Exception:
        cls = None
    if not (isinstance(cls, type) and issubclass(cls, BaseException)):
        return DatasetError(f"label worker: {name}: {message}")
    e = cls.__new__(cls)
    BaseException.__init__(e, message)
    e.__dict__.update(state)
    return e


def _watch_parent(parent_pid):
    """Exit this (worker) process when its parent is gone (killed with SIGKILL: nothing else tells us)."""
    while True:
        if os.getppid() != parent_pid:
            os._exit(1)
        time.sleep(0.25)


def _frame_layout(height, width):
    """(bytes per frame, {name: (offset, dtype, shape)}) of a shared-memory frame slot: depth,
    mask, rgb, each aligned to its item size."""
    n = height * width
    parts = {"depth": (0, np.float32, (height, width)), "mask": (4 * n, np.uint16, (height, width)),
             "rgb": (6 * n, np.uint8, (height, width, 3))}
    return 9 * n, parts


def _slot_views(buf, slot, frame_bytes, parts):
    base = slot * frame_bytes
    return {k: np.ndarray(shape, dtype, buffer=buf, offset=base + off) for k, (off, dtype, shape) in parts.items()}


def _worker_main(parent_pid, tasks, results, free):
    """A label worker process: re-creates the labels source from its pickle, then for each task
    (camera, every N-th frame of a range) renders the labels, decodes (and rectifies) the frame
    images and puts mask, depth and rgb into the task's shared-memory slots (``free`` counts the
    slots the writer has emptied), the rest of each FrameLabels on ``results``. SIGINT is left to
    the parent, which ends the workers; a worker whose parent dies exits."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("LP_NUM_THREADS", "1")          # one GL rasteriser thread: the workers fill the cores
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True, name="ambfpp-parent").start()
    from multiprocessing import shared_memory
    labels = None
    while True:
        msg = tasks.get()
        if msg is None:
            return
        if msg[0] == "labels":
            try:
                labels = pickle.loads(msg[1])
            except BaseException as e:
                results.put(("error", 0, _portable_error(DatasetError(
                    f"the labels source cannot be re-created in a worker process ({type(e).__name__}: "
                    f"{_one_line(e)}); use workers=1 (--workers 1)"))))
            continue
        _, tid, sub, key, shm_name, n_slots, rect = msg
        shm = None
        try:
            shm = shared_memory.SharedMemory(name=shm_name)   # the writer owns (and unlinks) it
            cam = sub.cameras[key]
            H, W = cam.model.height, cam.model.width
            frame_bytes, parts = _frame_layout(H, W)
            images = _ordered_map(lambda p: _read_frame(p, W, H, rect), cam.files, workers=1)
            n = 0
            with closing(iter(labels(sub, key))) as lab, closing(images) as img:
                for (lkey, idx, fl), rgb in zip(lab, img):
                    while not free.acquire(timeout=1.0):
                        pass
                    slot = n % n_slots
                    views = _slot_views(shm.buf, slot, frame_bytes, parts)
                    meta = copy.copy(fl)
                    inline = {}
                    for name, a in (("mask", fl.mask), ("depth", fl.depth), ("rgb", rgb)):
                        a = np.asarray(a)
                        if a.shape == views[name].shape and a.dtype == views[name].dtype:
                            views[name][...] = a
                        else:                              # the writer names what is wrong with it
                            inline[name] = a
                    del views
                    meta.mask = meta.depth = None
                    results.put(("frame", tid, lkey, idx, slot, meta, inline))
                    n += 1
            results.put(("end", tid, n))
        except BaseException as e:
            results.put(("error", tid, _portable_error(e)))
        finally:
            if shm is not None:
                shm.close()


class _Worker:
    """One label worker process and its queues."""

    def __init__(self, ctx):
        self.tasks, self.results, self.free = ctx.Queue(), ctx.Queue(), ctx.Semaphore(0)
        self.proc = ctx.Process(target=_worker_main, args=(os.getpid(), self.tasks, self.results, self.free),
                                daemon=True, name="ambfpp-label-worker")
        self.proc.start()
        self.shm = None

    def died(self):
        """How the process ended ('' while it runs)."""
        code = self.proc.exitcode
        if code is None:
            return ""
        if code < 0:
            try:
                return f"was killed by signal {signal.Signals(-code).name}"
            except ValueError:
                return f"was killed by signal {-code}"
        return f"exited with code {code}"


@contextlib.contextmanager
def _main_not_rerun():
    """Start spawned processes without running the main script again in them: multiprocessing's
    spawn runs it (as ``__mp_main__``) when ``__main__`` has a file or a module spec, and a script
    that calls package_session without an ``if __name__ == "__main__"`` guard would then package
    again in every worker. The workers need nothing from it (a labels source defined there is
    not sent to them, see :meth:`_WorkerFrames.set_labels`)."""
    main = sys.modules.get("__main__")
    if main is None:
        yield
        return
    saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if k in main.__dict__}
    main.__dict__.pop("__file__", None)
    main.__spec__ = None
    try:
        yield
    finally:
        main.__dict__.pop("__spec__", None)
        main.__dict__.update(saved)


class _WorkerFrames:
    """Frames and labels made by ``n`` worker processes (:func:`_worker_main`, started with
    multiprocessing's spawn method, so nothing of this process's threads or GL state is inherited):
    frame i of a range goes to worker i mod n, which renders its frames in order with one
    renderer per camera; mask, depth and rgb come back through shared memory (WORKER_SLOTS
    preallocated frame slots per worker), the rest of the labels through a queue. A worker that
    dies is one DatasetError (``keep_partial``: the .partial file keeps its last checkpoint)."""

    def __init__(self, n, rectifiers=None):
        import multiprocessing
        self.n, self.rectifiers = n, rectifiers or {}
        self.workers = n
        self._ctx = multiprocessing.get_context("spawn")
        self._pool = []
        self._labels = None
        self._tid = 0
        self._start()

    def _start(self):
        with _main_not_rerun():
            self._pool = [_Worker(self._ctx) for _ in range(self.n)]
        self.broken = False
        if self._labels is not None:
            for w in self._pool:
                w.tasks.put(("labels", self._labels))

    def set_labels(self, labels):
        """Send the labels source (pickled here: a source that does not pickle raises TypeError,
        pickle.PicklingError or AttributeError) to every worker."""
        data = pickle.dumps(labels)
        if b"__main__" in data:
            raise TypeError("it is defined in the script being run (__main__), which the workers do not import")
        self._labels = data
        for w in self._pool:
            w.tasks.put(("labels", self._labels))

    def _get(self, k, key, frame):
        w = self._pool[k]
        while True:
            try:
                return w.results.get(timeout=0.5)
            except queue.Empty:
                how = w.died()
                if how:
                    try:
                        return w.results.get(timeout=0.5)
                    except queue.Empty:
                        pass
                    e = DatasetError(f"label worker {k + 1} of {self.n} (pid {w.proc.pid}) {how} while labelling "
                                     f"camera {key} frame {frame}; no training set was made")
                    e.keep_partial = True
                    raise e from None

    def frames(self, session, key, start, end):
        """As :meth:`_LocalFrames.frames`."""
        from multiprocessing import shared_memory
        if self.broken:
            self.close()
            self._start()
        cam = session.cameras[key]
        H, W = cam.model.height, cam.model.width
        frame_bytes, parts = _frame_layout(H, W)
        n = min(self.n, end - start)
        self._tid += 1
        tid, clean = self._tid, False
        self.broken = True                              # until every worker has said "end"
        try:
            for k in range(n):
                w = self._pool[k]
                w.shm = shared_memory.SharedMemory(create=True, size=max(1, WORKER_SLOTS * frame_bytes))
                for _ in range(WORKER_SLOTS):
                    w.free.release()
                w.tasks.put(("task", tid, _sub_session(session, key, start + k, end, n), key, w.shm.name,
                             WORKER_SLOTS, self.rectifiers.get(key)))
            stopped = False
            for j in range(end - start):
                k = j % n
                msg = self._get(k, key, start + j)
                if msg[0] == "error":
                    raise _rebuild_error(msg[2])
                if msg[0] == "end":                    # the labels stopped early: the writer says so
                    stopped = True
                    break
                _, _, lkey, idx, slot, meta, inline = msg
                views = _slot_views(self._pool[k].shm.buf, slot, frame_bytes, parts)
                arrays = {name: inline[name] if name in inline else v.copy() for name, v in views.items()}
                del views
                self._pool[k].free.release()
                meta.mask, meta.depth = arrays["mask"], arrays["depth"]
                yield (lkey, k + n * idx if isinstance(idx, (int, np.integer)) else idx, meta), arrays["rgb"]
            if not stopped:
                for k in range(n):
                    msg = self._get(k, key, end)
                    if msg[0] == "error":
                        raise _rebuild_error(msg[2])
                    if msg[0] != "end":
                        break                          # more labels than frames: ignored, as zip() does
                else:
                    clean = True
        finally:
            self.broken = not clean
            for w in self._pool[:n]:
                self._release(w)

    @staticmethod
    def _release(w):
        if w.shm is not None:
            try:
                w.shm.close()
                w.shm.unlink()
            except (OSError, BufferError):
                pass
            w.shm = None
        while w.free.acquire(block=False):              # slots of this task not taken
            pass

    def close(self):
        """Stop the workers (ask, then terminate the ones that do not stop) and free the memory."""
        for w in self._pool:
            if not self.broken and w.proc.is_alive():
                try:
                    w.tasks.put(None)
                except (OSError, ValueError):
                    pass
        for w in self._pool:
            if self.broken:
                w.proc.terminate()
            w.proc.join(timeout=5.0)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join(timeout=5.0)
            self._release(w)
            for q in (w.tasks, w.results):
                q.close()
                q.cancel_join_thread()
        self._pool = []


def _worker_count(workers, frames):
    """Label worker processes for a run of ``frames`` frames: ``workers`` when given (≥ 1), else
    one per core this process may use (os.sched_getaffinity) but one, which this process takes
    (it compresses and writes), and at most one per MIN_FRAMES_PER_WORKER frames. 1 means no
    worker process: on 2 cores everything runs in this one (its label, image and compression
    threads already fill both cores, and a worker's start-up costs more than it gives:
    ``bench/dataset.py`` part (d))."""
    if workers is not None:
        return workers
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:                              # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    n = min(cores - 1, frames // MIN_FRAMES_PER_WORKER)
    return n if n >= 2 else 1


def _frame_source(pool, labels, labels_fn, rectifiers, explicit):
    """The frame source of a run: the started worker ``pool`` (:class:`_WorkerFrames`, or None)
    once the labels source is sent to it, else :class:`_LocalFrames`. A labels source that does
    not pickle (a local function, say) cannot run in worker processes: it runs here, with a
    warning when workers were asked for (``explicit``)."""
    if pool is not None:
        try:
            pool.set_labels(labels)
            return pool
        except Exception as e:
            pool.close()
            if explicit:
                warnings.warn(f"the labels source {labels!r} cannot be pickled ({type(e).__name__}: {_one_line(e)}), "
                              "so it cannot run in worker processes: labelling in this process",
                              RuntimeWarning, stacklevel=3)
    return _LocalFrames(labels_fn, rectifiers)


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


# --------------------------------------------------------------------------- image chunks
def _deflate_function():
    """The deflate encoder of the chunk threads: ``(bytes, level) -> zlib stream``. ISA-L's
    (python-isal, levels 0–3) when it is installed, for gzip levels ≤ 3: an order of magnitude
    faster than zlib's level 1 on 640×480 frames at about the same size (``bench/dataset.py``
    part (e)). Either writes a standard zlib stream,
    so every HDF5 reader inflates it through the ordinary deflate filter; zlib (the level as HDF5
    would use it) otherwise."""
    try:
        from isal import isal_zlib
    except ImportError:
        return zlib.compress
    return lambda data, level: (isal_zlib.compress(data, level) if level <= isal_zlib.ISAL_BEST_COMPRESSION
                                else zlib.compress(data, level))


_deflate = _deflate_function()


class _ChunkCodec:
    """HDF5's filter pipeline of a dataset, applied here so that chunks can be compressed in
    threads (zlib releases the GIL; HDF5 inside h5py runs under one lock) and stored with
    ``write_direct_chunk``: byte shuffle (filter 2, element size cd_values[0]), deflate (filter 1,
    level cd_values[0]: :func:`_deflate_function`, a standard zlib stream) and Fletcher-32 (filter 3:
    :func:`fletcher32` of the filtered bytes, appended little endian), in the dataset's order.
    The chunk then reads back through HDF5 as if HDF5 had written it. ``of(ds)`` is None for a
    pipeline with another filter (lzf, blosc, zstd): HDF5 writes those chunks itself."""

    SUPPORTED = (h5py.h5z.FILTER_SHUFFLE, h5py.h5z.FILTER_DEFLATE, h5py.h5z.FILTER_FLETCHER32)

    def __init__(self, filters):
        self.filters = filters                          # [(filter id, cd_values)]

    @classmethod
    def of(cls, ds):
        dcpl = ds.id.get_create_plist()
        filters = [dcpl.get_filter(i)[::2] for i in range(dcpl.get_nfilters())]
        if any(fid not in cls.SUPPORTED for fid, _ in filters):
            return None
        return cls(filters)

    def encode(self, a):
        """(filter mask, bytes) of the chunk holding array ``a`` (C order, the dataset's dtype)."""
        buf = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
        for fid, cd in self.filters:
            if fid == h5py.h5z.FILTER_SHUFFLE and cd and cd[0] > 1 and buf.size % cd[0] == 0:
                buf = np.ascontiguousarray(buf.reshape(-1, cd[0]).T).reshape(-1)
            elif fid == h5py.h5z.FILTER_DEFLATE:
                buf = np.frombuffer(_deflate(buf, cd[0] if cd else 6), np.uint8)
            elif fid == h5py.h5z.FILTER_FLETCHER32:
                tail = np.frombuffer(fletcher32(buf).to_bytes(4, "little"), np.uint8)
                buf = np.concatenate([buf, tail])
        return 0, buf


def _write_chunk(dsid, offset, data, filter_mask):
    """Store one filtered chunk (``h5py.h5d.DatasetID.write_direct_chunk``); one function, so that
    tests can make it fail as a full disk does."""
    dsid.write_direct_chunk(offset, data, filter_mask)


class _ImageSink:
    """Writes the image chunks of a file from a thread pool: each chunk is compressed
    (:class:`_ChunkCodec`, or by HDF5 for other filters) and written as soon as it is ready,
    rows in any order, at most IN_FLIGHT_FRAMES frames at a time; :meth:`collect` hands the rows
    whose chunks are all on disk, in order, to ``on_row``. After a failed write no other write
    is tried (one lock: check, then write) and the first error is raised."""

    def __init__(self, pool, on_row):
        self.pool, self.on_row = pool, on_row
        self.pending = deque()                          # (row, [futures])
        self.lock = threading.Lock()
        self.failed = None

    def _write(self, ds, codec, row, a):
        if self.failed is not None:
            return
        chunk = codec.encode(a) if codec is not None else None
        with self.lock:
            if self.failed is not None:
                return
            try:
                if chunk is None:
                    ds[row] = a
                else:
                    _write_chunk(ds.id, (row,) + (0,) * a.ndim, chunk[1], chunk[0])
            except BaseException as e:
                self.failed = e
                raise

    def submit(self, row, writes):
        """Queue frame ``row``: ``writes`` [(dataset, codec or None, array)]."""
        self.pending.append((row, [self.pool.submit(self._write, ds, codec, row, a) for ds, codec, a in writes]))
        self.collect(IN_FLIGHT_FRAMES)

    def collect(self, keep=0):
        """Pass the rows done, in order, to ``on_row``; wait until at most ``keep`` rows are pending."""
        while self.pending:
            row, futures = self.pending[0]
            if len(self.pending) <= keep and not all(f.done() for f in futures):
                return
            for f in futures:
                f.result()
            if self.failed is not None:
                raise self.failed
            self.pending.popleft()
            self.on_row(row)

    def close(self):
        """Wait for the writes under way (none starts after this) and drop what is pending."""
        from concurrent.futures import wait
        if self.failed is None:
            self.failed = _Closed()
        wait([f for _, fs in self.pending for f in fs])
        self.pending.clear()


class _Closed(Exception):
    """Marks an image sink closed: queued writes are dropped."""


class _CameraWriter:
    """Writes the rows of one camera group: images at once, the small per-frame datasets
    buffered and written at each checkpoint."""

    def __init__(self, f, g, session, key, first, end, pool=None, on_row=None):
        self.f, self.g, self.key, self.first = f, g, key, first
        self.n = end - first
        self.done = self.flushed = self.queued = int(g.attrs["frames_done"])
        self.on_row = on_row
        cam = session.cameras[key]
        self.K, _, _ = _camera_intrinsics(cam)
        self.size = (cam.model.height, cam.model.width)
        self.names = list(session.objects)
        self.images = {k: g[k] for k in L.IMAGE_DATASETS}
        self.codecs = {k: _ChunkCodec.of(ds) for k, ds in self.images.items()}
        self.sink = _ImageSink(pool, self._row_done) if pool is not None else None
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
        self.queued = row + 1
        images = {"rgb": np.asarray(rgb), "depth": depth, "mask": labels.mask}
        if self.sink is None:
            for name, a in images.items():
                self.images[name][row] = a
            self._row_done(row)
        else:
            self.sink.submit(row, [(self.images[k], self.codecs[k], a) for k, a in images.items()])

    def _row_done(self, row):
        self.done = row + 1
        if self.on_row is not None:
            self.on_row()

    def close(self):
        """Wait for the image writes under way; nothing more is written (after a failed write)."""
        if self.sink is not None:
            self.sink.close()

    def checkpoint(self):
        """Wait for the image chunks queued, write the buffered rows since the last checkpoint, set
        frames_done, flush."""
        if self.sink is not None:
            self.sink.collect(0)
        if self.done == self.flushed:
            return
        sl = slice(self.flushed, self.done)
        for path, buf in self.buffers.items():
            self.small[path][sl] = buf[sl]
        self.g.attrs["frames_done"] = self.done
        self.f.flush()
        self.flushed = self.done


# --------------------------------------------------------------------------- targets
def _targets(out, session, shard_frames, ranges=None):
    """The files of a run: one (``out``) holding ``ranges`` {camera: (first, end)} (default: every
    frame of every camera), or shards of ``shard_frames`` frames."""
    if ranges is None:
        ranges = {k: (0, len(c)) for k, c in session.cameras.items()}
    if not shard_frames:
        return [_Target(out, dict(ranges))]
    counts = {k: len(c) for k, c in session.cameras.items()}
    count = math.ceil(max(counts.values()) / shard_frames)
    return [_Target(out.with_name(f"{out.stem}-{i:05d}{out.suffix}"),
                    {k: (min(i * shard_frames, n), min((i + 1) * shard_frames, n)) for k, n in counts.items()},
                    i, count) for i in range(count)]


def _part_ranges(session, cameras, frames):
    """(session of the cameras asked for, {camera: (first, end)}, JSON of the root attribute
    ``part`` or "") of package_session's ``cameras`` and ``frames`` arguments."""
    if cameras is None and frames is None:
        return session, {k: (0, len(c)) for k, c in session.cameras.items()}, ""
    keys = list(session.cameras)
    if cameras is not None:
        if isinstance(cameras, str):
            cameras = [cameras]
        unknown = [c for c in cameras if c not in session.cameras]
        if unknown or not cameras:
            raise DatasetError(f"cameras: {'no camera ' + repr(unknown[0]) if unknown else 'none given'} in session "
                               f"{session.name} (cameras: {', '.join(session.cameras)})")
        keys = [k for k in session.cameras if k in cameras]
    first, end = 0, None
    if frames is not None:
        try:
            first, end = frames
        except (TypeError, ValueError):
            raise DatasetError(f"frames: expected (first, end), got {frames!r}") from None
        ok = isinstance(first, (int, np.integer)) and first >= 0 and (
            end is None or (isinstance(end, (int, np.integer)) and end > first))
        if not ok:
            raise DatasetError(f"frames: expected integers 0 <= first < end (end None: to the last frame), "
                               f"got {frames!r}")
    ranges = {}
    for k in keys:
        n = len(session.cameras[k])
        if first >= n:
            raise DatasetError(f"frames: first frame {first} is past the last frame of camera {k} ({n} frames)")
        ranges[k] = (int(first), n if end is None else min(int(end), n))
    part = json.dumps({"cameras": keys, "frames": [int(first), None if end is None else int(end)]})
    return dataclasses.replace(session, cameras={k: session.cameras[k] for k in keys}), ranges, part


def _attr_value(v):
    return v.decode() if isinstance(v, bytes) else v


def _matches(f, meta, target):
    """Why an existing file cannot be continued / kept for this run ('' when it can)."""
    want = {**meta, "shard_index": target.shard_index}
    for key in RESUME_KEYS:
        default = "" if key in _NEWER_KEYS else None
        have, run = _attr_value(f.attrs.get(key, default)), want.get(key, default)
        if have != run and not (isinstance(have, np.generic) and have.item() == run):
            return f"{key} is {have!r} in the file, {run!r} for this run"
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
#: words per block of fletcher32's float64 sums: every partial sum stays an integer below 2**53
_FLETCHER_BLOCK = 4096


def fletcher32(data) -> int:
    """HDF5's Fletcher-32 checksum (``H5_checksum_fletcher32``) of the bytes ``data``: 16-bit
    big-endian words w_0…w_{n−1} (an odd last byte is the high byte of a last word), sum1 = Σ w_i
    and sum2 = Σ (n − i)·w_i, both modulo 65535, with 65535 standing for a non-zero multiple of
    65535 (HDF5 folds the carries that way); the result is ``sum2 << 16 | sum1``.
    Vectorised: per block of _FLETCHER_BLOCK words, S_j = Σ w and T_j = Σ (B − k)·w_{jB+k} by one
    float64 matrix-vector product (exact: every value is an integer below 2**53), then sum2 =
    Σ_j T_j + (n − (j+1)·B)·S_j in int64 (a few ms a megabyte less than an int64 loop)."""
    b = np.frombuffer(data, np.uint8)
    if b.size % 2:
        b = np.concatenate([b, np.zeros(1, np.uint8)])
    n = b.size // 2
    if n == 0:
        return 0
    B = _FLETCHER_BLOCK
    nb = -(-n // B)
    w = np.zeros(nb * B, np.float64)
    w[:n] = b.view(">u2")
    w = w.reshape(nb, B)
    S = w.sum(axis=1).astype(np.int64)
    T = (w @ np.arange(B, 0, -1, dtype=np.float64)).astype(np.int64)
    total = int(S.sum())
    if total == 0:
        return 0
    after = n - (np.arange(1, nb + 1, dtype=np.int64) * B)      # words after each block (< 0: the padding)
    acc = int((T % 65535 + (after % 65535) * (S % 65535) % 65535).sum() % 65535)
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


def _encode_threads():
    """Threads compressing image chunks: the cores this process may use (at least 2)."""
    try:
        return max(2, len(os.sched_getaffinity(0)))
    except AttributeError:                              # pragma: no cover - not Linux
        return max(2, os.cpu_count() or 1)


def _fill(f, target, session, source, prog, checkpoint_frames, resumed):
    """Write every remaining frame of ``target`` into the open file ``f``: frames and labels from
    ``source`` (:class:`_LocalFrames` or :class:`_WorkerFrames`), image chunks compressed and
    written by a thread pool (:class:`_ImageSink`), a checkpoint every ``checkpoint_frames``."""
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(max_workers=_encode_threads(), thread_name_prefix="ambfpp-chunk") as pool:
        for key, (first, end) in target.ranges.items():
            g = f["cameras"][key]
            w = _CameraWriter(f, g, session, key, first, end, pool, prog.frame)
            resumed[key] = resumed.get(key, 0) + w.done
            prog.skip(w.done)
            if w.done >= w.n:
                continue
            start = first + w.done
            cam = session.cameras[key]
            try:
                with closing(source.frames(session, key, start, end)) as frames:
                    for (lkey, idx, labels), rgb in frames:
                        row = w.queued
                        if lkey != key or idx != row - (start - first):
                            raise DatasetError(f"labels out of order: expected camera {key} frame "
                                               f"{start - first + row}, got camera {lkey} frame {idx}")
                        with _writing():
                            w.write(row, rgb, labels, float(cam.times[first + row]))
                        if w.queued - w.flushed >= checkpoint_frames:
                            with _writing():
                                w.checkpoint()
                            prog.checkpoint()
                with _writing():
                    w.checkpoint()
            except _WriteError:
                w.close()
                raise                   # nothing more is written to a file whose writes fail
            except BaseException:
                try:
                    with _writing():
                        w.checkpoint()  # keep what is done, for --resume
                except Exception:       # keep the original error
                    pass
                w.close()
                raise
            w.close()
            if w.done < w.n:
                raise DatasetError(f"labels for camera {key} stopped after frame {first + w.done - 1} "
                                   f"of {first + w.n - 1}")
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


def _write_target(target, session, meta, compression, labels_fn, prog, checkpoint_frames, resume, resumed, repaired,
                  source=None):
    """Write (or resume) one file of the run and rename it into place. A failed write (OSError)
    becomes one DatasetError naming the partial file (see :func:`_storage_error`). source: where
    frames and labels come from (default: ``labels_fn`` in this process, :class:`_LocalFrames`)."""
    if source is None:
        source = _LocalFrames(labels_fn)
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
        _fill(f, target, session, source, prog, checkpoint_frames, resumed)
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
        if getattr(e, "keep_partial", False):
            # a label worker died: like an interruption, the last checkpoint is kept for --resume
            left = ("the frames of its last checkpoint are kept in " + str(target.partial) + ": run again with "
                    "--resume" if target.partial.exists() else "nothing was kept: run again")
            raise DatasetError(f"{e}; {left}") from None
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
                    labels=None, progress=True, checkpoint_frames=CHECKPOINT_FRAMES, workers=None, cameras=None,
                    frames=None, rectify=None) -> PackageResult:
    """Package a session (frames + labels) into an HDF5 training set.

    session_path: session.yaml, its folder, or a :class:`pipelines.io.Session`.
    out_path: the .h5 file to write (with shards: the master; shards are ``<stem>-00000.h5``…
    beside it); an existing directory is refused at once. compression: one of gzip (default:
    level 1 with shuffle), lzf, blosc-lz4, zstd, none (see :mod:`pipelines.dataset.layout`).
    shard_frames: frames per shard, None for one file. resume: continue an interrupted run from its
    ``.partial`` file (and keep complete shards), after checking the Fletcher-32 checksum of every
    chunk it keeps.
    labels: the labels source, a callable ``(session, camera_key) -> iterable of (camera_key,
    frame_index, FrameLabels)`` (frame indices relative to the session it is given), e.g.
    ``pipelines.render.session_labels("pyrender")`` (what ``ambfpp package`` passes); its
    ``check(session, camera_keys)`` method, when it has one, is called before anything is
    written (it raises for bad frame images or meshes); its
    ``labels_source`` attribute, when it has one, is the name recorded in the file (else its
    module and qualified name). progress: True for a tqdm bar on stderr, False for none, or a
    callable ``(frames_done, frames_total)`` called after each checkpoint. checkpoint_frames:
    frames between flushes.
    workers: label worker processes (None: one per core but one, at most one per
    MIN_FRAMES_PER_WORKER frames of the run, so none on 2 cores; 1: everything in this process,
    with label, image and compression threads). Workers re-create the labels source from its
    pickle; one that does not pickle (a local function, or one defined in the script being run)
    runs in this process.
    cameras: camera keys to package (None: all); frames: (first, end) frame range of each of them
    (end None or past a camera's last frame: to its end). With either, the file is one complete
    part of the session, recorded in the root attribute ``part`` (see :func:`package_part`).
    rectify: store rectified frames, labelled for the rectified cameras: a stereo YAML path, its
    dict, or True for the session's own stereo calibration (:func:`rectified_session`); recorded
    in the root attribute ``rectification`` and the cameras' ``rectified``, K, R, P.
    Returns a :class:`PackageResult`. Raises DatasetError for bad arguments, a partial file that
    cannot be resumed, a label worker that dies (the .partial keeps its last checkpoint), or a
    failed write (disk full: one line naming the file, no final file).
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
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise DatasetError(f"workers must be a positive integer or None (the cores), got {workers!r}")
    if shard_frames and (cameras is not None or frames is not None):
        raise DatasetError("shard_frames cannot be combined with cameras or frames: a part is one file "
                           "(pipelines.dataset.distributed joins parts with a virtual-dataset master)")
    if isinstance(session_path, (str, bytes, os.PathLike)):
        from ..io import read_session
        session = read_session(session_path)
    else:
        session = session_path
    session, ranges, part = _part_ranges(session, cameras, frames)
    empty = [k for k, (a, b) in ranges.items() if b <= a]
    if empty:
        raise DatasetError(f"session {session.name}: camera(s) {', '.join(empty)} have no frames")
    rectifiers, rectification = {}, ""
    if rectify is not None and rectify is not False:
        session, rectifiers, rectification = rectified_session(session, rectify)
    meta = _root_meta(session, compression, labels_source, shard_frames, part, rectification)
    targets = _targets(out, session, shard_frames, ranges)
    _refuse_directories([p for t in targets for p in (t.final, t.partial)])
    total = sum(b - a for a, b in ranges.values())
    n_workers = _worker_count(workers, total)
    pool = _WorkerFrames(n_workers, rectifiers) if n_workers > 1 else None   # starts while the inputs are checked
    try:
        check = getattr(labels, "check", None)
        if callable(check):          # the labels source checks its inputs (frame images, meshes) first
            check(dataclasses.replace(session, cameras={k: _sub_session(session, k, a, b).cameras[k]
                                                        for k, (a, b) in ranges.items()}) if part else session,
                  list(session.cameras))
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise DatasetError(f"{out.parent}: cannot make the output folder ({e.strerror or _one_line(e)})") from None
        source, pool = _frame_source(pool, labels, labels_fn, rectifiers, workers is not None), None
        resumed, repaired = {}, {}
        prog = _Progress(total, progress, f"package {session.name}")
        try:
            for target in targets:
                if resume and not target.partial.exists():
                    complete, bad = _complete_file(target, meta)
                    if complete:
                        for key, (a, b) in target.ranges.items():
                            resumed[key] = resumed.get(key, 0) + (b - a)
                            prog.skip(b - a)
                        continue
                    if bad:              # a kept shard that fails its checksums is written again, whole
                        repaired[target.final.name] = sorted((key, a) for key, (a, b) in target.ranges.items())
                _write_target(target, session, meta, compression, labels_fn, prog, checkpoint_frames, resume,
                              resumed, repaired, source)
        finally:
            prog.close()
            source.close()
    finally:
        if pool is not None:
            pool.close()
    shards = []
    if shard_frames:
        shards = [t.final for t in targets]
        _write_master(out, session, meta, targets)
    size = sum(p.stat().st_size for p in [out, *shards])
    return PackageResult(out, shards, {k: b - a for k, (a, b) in ranges.items()}, compression, size,
                         time.perf_counter() - t0, prog.written, resumed, repaired)


def package_part(session, out_path, camera, first=0, end=None, compression=L.DEFAULT_COMPRESSION, labels=None,
                 workers=None, rectify=None, resume=False, progress=False,
                 checkpoint_frames=CHECKPOINT_FRAMES) -> PackageResult:
    """Package frames [first, end) of one camera (or of several: ``camera`` a list of keys) of a
    session into one complete HDF5 file, the unit that :mod:`pipelines.dataset.distributed`
    packages per task and joins with a virtual-dataset master (``_write_master``).

    session: session.yaml, its folder or a :class:`pipelines.io.Session`; out_path: the .h5 file;
    camera: a camera key or a list of them; first, end: the frame range (end None, or past the
    camera's last frame: to its end); compression, labels, workers, rectify, resume, progress,
    checkpoint_frames: as for :func:`package_session`. The file has the layout of a whole-session
    file with only these cameras and rows: each camera group's ``first_frame`` is ``first`` and
    ``n_frames`` its row count; the root attribute ``part`` is JSON {"cameras": [keys], "frames":
    [first, end]} (end as asked; null for "to the end") and ``cameras`` lists the part's cameras.
    Returns a :class:`PackageResult` (``n_frames`` of the part); raises DatasetError as
    package_session does, and for a first frame past a camera's last frame.
    """
    return package_session(session, out_path, compression=compression, resume=resume, labels=labels,
                           progress=progress, checkpoint_frames=checkpoint_frames, workers=workers,
                           cameras=[camera] if isinstance(camera, str) else camera, frames=(first, end),
                           rectify=rectify)
