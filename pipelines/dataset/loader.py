"""Reading side of the training sets (layout in :mod:`pipelines.dataset.layout`).

Imports only numpy and h5py (and ``hdf5plugin``, lazily, when a file says it needs it), so a
training machine without OpenGL, open3d, OpenCV, scipy or PyYAML can load the data:

    >>> from pipelines.dataset.loader import FrameDataset, StereoPairDataset, collate
    >>> ds = FrameDataset("train.h5", camera="left")
    >>> item = ds[0]          # {"rgb": (H, W, 3) uint8, "depth", "mask" (H, W) int64, "time", ...,
    ...                       #  "objects": {"drill": {"T_cam_obj": (4, 4), ...}, ...}}
    >>> batch = collate([ds[i] for i in (0, 1, 2)])   # the same dict, arrays stacked: (3, H, W, 3) ...
    >>> pairs = StereoPairDataset("train.h5", left="left", right="right")
    >>> pair = pairs[0]       # {"left": item of camera left, "right": item of camera right,
    ...                       #  "stereo": {"T_right_left", "R", "T", "baseline_m"}} (when the file has /stereo)

Masks are stored as uint16 on disk; items carry them as ``mask_dtype`` (default int64, what
PyTorch losses and ``torch.as_tensor`` take; pass ``mask_dtype="uint16"`` to keep the stored type).

The file is opened lazily, once per process (keyed by ``os.getpid()``), so the datasets can be
handed to ``multiprocessing`` workers or a PyTorch ``DataLoader`` with ``num_workers > 0``:
pickling keeps the path and the options, never the h5py handle. Items hold numpy arrays and
numpy scalars only, nested in dicts, so torch's default collate batches them as they are, and
:func:`collate` does the same with numpy alone.
"""

import contextlib
import json
import operator
import os
from pathlib import Path

import h5py
import numpy as np

from ..errors import DatasetError, FileFormatError
from .layout import FRAME_DATASETS, IMAGE_DATASETS, OBJECT_DATASETS, SCHEMA, SCHEMA_VERSION, root_attrs_json

FRAME_FIELDS = tuple(FRAME_DATASETS)
OBJECT_FIELDS = tuple(OBJECT_DATASETS)
#: shorthand in ``fields``: every object field (the item key they arrive under)
OBJECTS_FIELD = "objects"
#: the mask dtype of items unless told otherwise (the file stores uint16)
DEFAULT_MASK_DTYPE = "int64"


#: root attributes every training set carries (the writer sets them before the first frame)
REQUIRED_ROOT_ATTRS = ("units", "conventions", "objects", "cameras", "compression")
JSON_ROOT_ATTRS = REQUIRED_ROOT_ATTRS
#: attributes every camera group carries
CAMERA_ATTRS = ("K", "distortion", "distortion_model", "image_size", "rectified")
#: attributes every object group carries
OBJECT_ATTRS = ("id", "keypoint_names")


class TrainingSetError(FileFormatError, DatasetError):
    """A training set file that does not follow its layout or does not read (a missing dataset, a
    damaged chunk, a missing or unreadable shard): a :class:`FileFormatError` naming the .h5 file
    (and the dataset), and a :class:`DatasetError`."""

    def __init__(self, path, message):
        super().__init__(path, None, message)


def one_line(e):
    """An exception's message on one line (h5py's messages hold newlines)."""
    return " ".join(str(e).split())


@contextlib.contextmanager
def h5_errors(path, what="read"):
    """Turn the errors h5py raises while reading ``path`` (OSError for a damaged chunk or a
    truncated shard, KeyError for a missing object, RuntimeError) into one-line
    :class:`TrainingSetError` naming the file; errors of ours pass unchanged."""
    try:
        yield
    except DatasetError:
        raise
    except KeyError as e:
        raise TrainingSetError(path, f"does not follow the training-set layout ({one_line(e.args[0] if e.args else e)})") from None
    except (OSError, RuntimeError, ValueError, TypeError) as e:
        raise TrainingSetError(path, f"cannot {what} ({one_line(e)})") from None


def _is_group(node):
    return isinstance(node, h5py.Group)


def _is_dataset(node):
    return isinstance(node, h5py.Dataset)


def structure_problems(f):
    """[(object path, what is wrong)] of the groups, datasets and attributes the layout
    (:mod:`pipelines.dataset.layout`) requires and that an open training set ``f`` lacks:
    ``/cameras`` and a group per camera of the root attribute ``cameras``, their attributes,
    every per-frame dataset and the ``objects`` groups with theirs. Shapes and contents are
    :func:`pipelines.dataset.verify_dataset`'s."""
    out = []
    try:
        cameras = root_attrs_json(f.attrs, "cameras")
    except (KeyError, ValueError, TypeError):
        return [("/", "root attribute cameras missing or not JSON")]
    if not isinstance(cameras, list) or not all(isinstance(c, str) for c in cameras):
        return [("/", f"root attribute cameras: expected a JSON list of camera names, got {cameras!r}")]
    if not _is_group(f.get("cameras")):
        return [("/cameras", "group missing (expected one group per camera)")]
    for key in cameras:
        base = f"/cameras/{key}"
        g = f["cameras"].get(key)
        if not _is_group(g):
            out.append((base, "camera group missing"))
            continue
        missing = [a for a in CAMERA_ATTRS if a not in g.attrs]
        if missing:
            out.append((base, f"attribute(s) {', '.join(missing)} missing"))
        for name in FRAME_DATASETS:
            if not _is_dataset(g.get(name)):
                out.append((f"{base}/{name}", "dataset missing"))
        objects = g.get("objects")
        if not _is_group(objects):
            out.append((f"{base}/objects", "group missing (expected one group per object)"))
            continue
        for oname in objects:
            og = objects[oname]
            if not _is_group(og):
                out.append((f"{base}/objects/{oname}", "expected a group"))
                continue
            missing = [a for a in OBJECT_ATTRS if a not in og.attrs]
            if missing:
                out.append((f"{base}/objects/{oname}", f"attribute(s) {', '.join(missing)} missing"))
            else:
                try:
                    kp = json.loads(_text(og.attrs["keypoint_names"]))
                    int(og.attrs["id"])
                    if not isinstance(kp, list):
                        raise ValueError("not a list")
                except (ValueError, TypeError) as e:
                    out.append((f"{base}/objects/{oname}", f"attributes id / keypoint_names do not decode ({e})"))
            for name in OBJECT_DATASETS:
                if not _is_dataset(og.get(name)):
                    out.append((f"{base}/objects/{oname}/{name}", "dataset missing"))
    return out


def shard_problems(f, path):
    """[(shard file name, what is wrong)] of a master file's shards (none for a single file):
    each must exist beside the master and open as HDF5 (HDF5 reads the frames of a missing
    shard as fill values, and fails on a truncated one only when they are read)."""
    if "shards" not in f.attrs:
        return []
    folder = os.path.dirname(os.path.abspath(os.fspath(path)))
    out = []
    for name in root_attrs_json(f.attrs, "shards"):
        sp = os.path.join(folder, str(name))
        if not os.path.isfile(sp):
            out.append((name, "missing"))
            continue
        try:
            h5py.File(sp, "r").close()
        except (OSError, ValueError) as e:
            out.append((name, f"does not open as HDF5 ({one_line(e)})"))
    return out


def _open_h5(path, mode):
    p = os.fspath(path)
    if mode == "r":
        if os.path.isdir(p):
            raise TrainingSetError(path, "is a directory, expected an HDF5 training set (.h5)")
        if not os.path.exists(p):
            raise TrainingSetError(path, "no such file")
    try:
        return h5py.File(path, mode)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: cannot open as HDF5 ({one_line(e)})") from None


def open_training_set(path, mode="r", check=True):
    """Open a training set with h5py after checking that it is one (root attribute ``schema``)
    of a version this code reads; imports ``hdf5plugin`` first when the file's
    ``requires_hdf5plugin`` attribute is set. Returns the open ``h5py.File``; raises
    DatasetError for a missing, foreign or too new file, one without the root attributes every
    training set carries (:data:`REQUIRED_ROOT_ATTRS`, JSON), or a missing hdf5plugin.
    check: also require the groups, datasets and attributes of the layout
    (:func:`structure_problems`) and, for a master, every shard beside it, readable
    (:func:`shard_problems`); the first fault raises :class:`TrainingSetError` naming the file and
    the dataset (or the shard). One line in every case."""
    f = _open_h5(path, mode)
    try:
        schema = f.attrs.get("schema")
        if isinstance(schema, bytes):
            schema = schema.decode()
        if schema != SCHEMA:
            raise DatasetError(f"{path}: not an AMBF++ training set (root attribute schema = {schema!r}, "
                               f"expected {SCHEMA!r})")
        version = int(f.attrs.get("schema_version", -1))
        if not 1 <= version <= SCHEMA_VERSION:
            raise DatasetError(f"{path}: schema_version {version} is not one this version reads "
                               f"(1…{SCHEMA_VERSION}); update ambfpp")
        missing = [k for k in REQUIRED_ROOT_ATTRS if k not in f.attrs]
        if missing:
            raise DatasetError(f"{path}: root attribute(s) {', '.join(missing)} missing: not a complete AMBF++ "
                               "training set (an unfinished or foreign write)")
        for key in JSON_ROOT_ATTRS:
            try:
                root_attrs_json(f.attrs, key)
            except (ValueError, TypeError) as e:
                raise DatasetError(f"{path}: root attribute {key!r} is not valid JSON ({e})") from None
        if bool(f.attrs.get("requires_hdf5plugin", False)):
            name = root_attrs_json(f.attrs, "compression").get("name")
            try:
                import hdf5plugin  # noqa: F401  (registers the blosc / zstd filters)
            except ImportError:
                raise DatasetError(f"{path}: compressed with {name}, which needs the hdf5plugin package "
                                   "(pip install hdf5plugin)") from None
        if check:
            with h5_errors(path):
                problems = structure_problems(f)
                if problems:
                    where, what = problems[0]
                    more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
                    raise TrainingSetError(path, f"{where}: {what}{more}")
                shards = shard_problems(f, path)
                missing = [s for s, why in shards if why == "missing"]
                if missing:
                    raise DatasetError(f"{path}: shard file(s) {', '.join(missing)} missing (expected beside it)")
                if shards:
                    name, why = shards[0]
                    raise TrainingSetError(Path(path).parent / name, f"shard of {path}: {why}")
    except BaseException:
        f.close()
        raise
    return f


def _text(value):
    return value.decode() if isinstance(value, bytes) else str(value)


def _fields(fields):
    """The tuple of per-frame and per-object field names ``fields`` asks for (None: all;
    ``"objects"``: every object field); DatasetError naming the unknown ones."""
    if fields is None:
        return FRAME_FIELDS + OBJECT_FIELDS
    if isinstance(fields, str):
        fields = (fields,)
    out = []
    for name in fields:
        for f in (OBJECT_FIELDS if name == OBJECTS_FIELD else (name,)):
            if f not in out:
                out.append(f)
    unknown = [f for f in out if f not in FRAME_FIELDS and f not in OBJECT_FIELDS]
    if unknown:
        raise DatasetError(f"unknown field(s) {', '.join(map(repr, unknown))}; expected some of "
                           f"{', '.join(FRAME_FIELDS + OBJECT_FIELDS)} or {OBJECTS_FIELD!r} (every object field)")
    return tuple(out)


def _mask_dtype(path, mask_dtype, largest_id):
    """np.dtype of ``mask_dtype``: an integer type that holds every mask id of the file (up to
    ``largest_id``); DatasetError otherwise."""
    try:
        dt = np.dtype(mask_dtype)
    except TypeError:
        raise DatasetError(f"mask_dtype: expected an integer numpy dtype (e.g. 'int64', 'uint16'), "
                           f"got {mask_dtype!r}") from None
    if dt.kind not in "iu":
        raise DatasetError(f"mask_dtype: expected an integer numpy dtype (e.g. 'int64', 'uint16'), got {dt}")
    if np.iinfo(dt).max < largest_id:
        raise DatasetError(f"{path}: mask_dtype {dt} cannot hold mask id {largest_id} (max {np.iinfo(dt).max})")
    return dt


class FrameDataset:
    """Map-style dataset of one camera's frames in a training set.

    path: the .h5 file (a single file or a sharded set's master). camera: camera key
    (``/cameras/<camera>``). fields: names to load, from FRAME_FIELDS (rgb, depth, mask, time,
    source_index) and OBJECT_FIELDS (present, T_cam_obj, quaternion_xyzw, translation_m,
    visib_fract, px_count_visib, px_count_all, bbox, bbox_obj, keypoints_px,
    keypoints_visible), the latter for every object; ``"objects"`` stands for every object
    field; None loads all. transform: a callable applied to each item before it is returned.
    mask_dtype: integer numpy dtype of ``item["mask"]`` (default int64; the file stores uint16,
    pass "uint16" to keep it; a type too small for the file's mask ids is refused).

    ``ds[i]`` returns a dict of numpy values: the frame fields, and ``"objects"`` →
    {object name → {field → array}} (shapes and units in :mod:`pipelines.dataset.layout`).
    The small per-frame datasets are read into memory once per process; images are read
    frame by frame. Attributes: ``camera``, ``object_ids`` {name: mask id},
    ``keypoint_names`` {name: [names]}, ``camera_info`` (K, P, R, distortion,
    distortion_model, image_size, rectified), ``attrs`` (root attributes, JSON decoded),
    ``mask_dtype``, ``times`` (N,) frame times (s).
    """

    def __init__(self, path, camera="left", fields=None, transform=None, mask_dtype=DEFAULT_MASK_DTYPE):
        self.path = os.fspath(path)
        self.camera = str(camera)
        self.fields = _fields(fields)
        if transform is not None and not callable(transform):
            raise DatasetError(f"transform must be callable, got {type(transform).__name__}")
        self.transform = transform
        self._file = self._pid = None
        with open_training_set(self.path) as f, h5_errors(self.path):
            # open_training_set checks the layout and that every shard is there (HDF5 would read
            # a missing shard as fill values)
            cameras = list(f["cameras"]) if "cameras" in f else []
            if self.camera not in cameras:
                raise DatasetError(f"{self.path}: no camera {self.camera!r} (cameras: {', '.join(cameras) or 'none'})")
            g = f["cameras"][self.camera]
            self.times = g["time"][()]
            self._n = int(self.times.shape[0])
            self.attrs = {k: self._attr(f.attrs, k) for k in f.attrs}
            self.camera_info = {k: self._attr(g.attrs, k) for k in
                                ("K", "P", "R", "distortion", "distortion_model", "image_size", "rectified")
                                if k in g.attrs}
            objects = g["objects"]
            self.object_ids = {name: int(objects[name].attrs["id"]) for name in
                               sorted(objects, key=lambda n: int(objects[n].attrs["id"]))}
            self.keypoint_names = {name: list(self._attr(objects[name].attrs, "keypoint_names"))
                                   for name in self.object_ids}
        self.mask_dtype = _mask_dtype(self.path, mask_dtype, max(self.object_ids.values(), default=0))

    @staticmethod
    def _attr(attrs, key):
        value = attrs[key]
        if isinstance(value, (bytes, str)):
            text = _text(value)
            if text[:1] in "[{":
                try:
                    return json.loads(text)
                except ValueError:
                    return text
            return text
        return value

    def __len__(self):
        return self._n

    # ------------------------------------------------------------------ per-process handle
    def _open(self):
        """Open the file in this process (once) and read the small per-frame datasets."""
        f = open_training_set(self.path, check=False)          # checked in __init__
        g = f["cameras"][self.camera]
        frame = [k for k in self.fields if k in FRAME_DATASETS]
        obj = [k for k in self.fields if k in OBJECT_DATASETS]
        self._images = {k: g[k] for k in frame if k in IMAGE_DATASETS}
        self._small = {k: g[k][()] for k in frame if k not in IMAGE_DATASETS}
        self._objects = {name: {k: g["objects"][name][k][()] for k in obj} for name in self.object_ids}
        self._file, self._pid = f, os.getpid()

    def _ensure_open(self):
        if self._file is None or self._pid != os.getpid():
            self._open()

    def close(self):
        """Close this process's file handle (it reopens on the next item)."""
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = self._pid = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __getstate__(self):
        state = self.__dict__.copy()
        for key in ("_file", "_pid", "_images", "_small", "_objects"):
            state.pop(key, None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._file = self._pid = None

    # ------------------------------------------------------------------ items
    def _index(self, index):
        try:
            i = operator.index(index)
        except TypeError:
            raise TypeError(f"{type(self).__name__} indices must be integers, got {type(index).__name__}") from None
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(f"frame {index} out of range for {self._n} frames")
        return i

    def __getitem__(self, index):
        i = self._index(index)
        self._ensure_open()
        item = {k: ds[i] for k, ds in self._images.items()}
        if "mask" in item and item["mask"].dtype != self.mask_dtype:
            item["mask"] = item["mask"].astype(self.mask_dtype)
        item.update({k: a[i].copy() for k, a in self._small.items()})
        if self._objects and next(iter(self._objects.values())):
            item["objects"] = {name: {k: a[i].copy() for k, a in fields.items()}
                               for name, fields in self._objects.items()}
        return self.transform(item) if self.transform is not None else item

    def __repr__(self):
        return (f"FrameDataset({self.path!r}, camera={self.camera!r}, {self._n} frames, "
                f"objects={list(self.object_ids)})")


#: largest |t_left - t_right| (s) StereoPairDataset accepts between frames of the same index
STEREO_TIME_TOLERANCE_S = 1e-3


class StereoPairDataset:
    """Map-style dataset of stereo pairs: item ``i`` holds frame ``i`` of both cameras.

    path: the .h5 file. left, right: camera keys (None: the file's ``/stereo`` attributes
    ``left_camera`` / ``right_camera``, else "left" / "right"). fields, mask_dtype: as
    :class:`FrameDataset`, for both cameras. transform: a callable applied to each pair item.
    time_tolerance: largest |time_left − time_right| (s) of a pair (default 1 ms); the two
    cameras must have the same frame count and frame times within it (DatasetError naming the
    first frame that is not), None skips the time check.

    ``ds[i]`` returns ``{"left": item, "right": item}`` (each a :class:`FrameDataset` item, under
    the keys "left" and "right" whatever the camera keys are) and, when the file has ``/stereo``,
    ``"stereo"``: {"T_right_left" (4, 4), "R" (3, 3), "T" (3,) (p_right = R p_left + T, m),
    "baseline_m"} (float64; the same for every item, so a batch repeats it). Attributes:
    ``left``, ``right`` (the two :class:`FrameDataset`), ``cameras`` (the two keys),
    ``stereo`` (the same dict, or None).
    """

    def __init__(self, path, left=None, right=None, fields=None, transform=None, mask_dtype=DEFAULT_MASK_DTYPE,
                 time_tolerance=STEREO_TIME_TOLERANCE_S):
        path = os.fspath(path)
        if transform is not None and not callable(transform):
            raise DatasetError(f"transform must be callable, got {type(transform).__name__}")
        with open_training_set(path) as f, h5_errors(path):
            st = f.get("stereo")
            self.stereo = None
            if isinstance(st, h5py.Group):
                self.stereo = {k: np.asarray(st[k][()], np.float64) for k in ("T_right_left", "R", "T", "baseline_m")
                               if k in st}
                left = left if left is not None else (_text(st.attrs.get("left_camera", "")) or None)
                right = right if right is not None else (_text(st.attrs.get("right_camera", "")) or None)
        left, right = left if left is not None else "left", right if right is not None else "right"
        if left == right:
            raise DatasetError(f"{path}: left and right are the same camera {left!r}")
        self.left = FrameDataset(path, left, fields, None, mask_dtype)
        self.right = FrameDataset(path, right, fields, None, mask_dtype)
        self.cameras = (self.left.camera, self.right.camera)
        self.path, self.transform = path, transform
        nl, nr = len(self.left), len(self.right)
        if nl != nr:
            raise DatasetError(f"{path}: cameras {left!r} and {right!r} have {nl} and {nr} frames; a stereo pair "
                               "dataset needs the same frames in both")
        if time_tolerance is not None:
            dt = np.abs(self.left.times - self.right.times)
            bad = np.flatnonzero(~(dt <= float(time_tolerance)))
            if bad.size:
                i = int(bad[0])
                raise DatasetError(f"{path}: frame {i} of {left!r} (t = {self.left.times[i]:.6f} s) and of {right!r} "
                                   f"(t = {self.right.times[i]:.6f} s) are {dt[i] * 1e3:.3f} ms apart, more than "
                                   f"time_tolerance {float(time_tolerance) * 1e3:g} ms ({bad.size} such frame(s))")

    def __len__(self):
        return len(self.left)

    def __getitem__(self, index):
        i = self.left._index(index)
        item = {"left": self.left[i], "right": self.right[i]}
        if self.stereo is not None:
            item["stereo"] = {k: v.copy() for k, v in self.stereo.items()}
        return self.transform(item) if self.transform is not None else item

    def close(self):
        """Close this process's file handles (they reopen on the next item)."""
        self.left.close()
        self.right.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        return (f"StereoPairDataset({self.path!r}, left={self.cameras[0]!r}, right={self.cameras[1]!r}, "
                f"{len(self)} pairs, stereo={'yes' if self.stereo is not None else 'no'})")


def collate(items):
    """Batch items of :class:`FrameDataset` / :class:`StereoPairDataset` with numpy alone (what
    torch's default collate does, without torch): a list of equally structured dicts → one dict
    with every leaf stacked along a new first axis (arrays (B, ...), scalars (B,)). DatasetError
    for an empty list or items whose keys or shapes differ."""
    items = list(items)
    if not items:
        raise DatasetError("collate: no items to batch")

    def merge(values, where):
        first = values[0]
        if isinstance(first, dict):
            keys = list(first)
            for v in values[1:]:
                if not isinstance(v, dict) or list(v) != keys:
                    raise DatasetError(f"collate: items differ at {where or 'the top level'} "
                                       f"(keys {keys} and {list(v) if isinstance(v, dict) else type(v).__name__})")
            return {k: merge([v[k] for v in values], f"{where}/{k}" if where else k) for k in keys}
        arrays = [np.asarray(v) for v in values]
        if any(a.shape != arrays[0].shape for a in arrays):
            raise DatasetError(f"collate: {where}: shapes differ ({sorted({a.shape for a in arrays})})")
        return np.stack(arrays)
    return merge(items, "")
