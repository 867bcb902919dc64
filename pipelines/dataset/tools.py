"""Tools for training sets: a summary (:func:`dataset_info`), an integrity check that reads every
chunk (:func:`verify_dataset`) and an export to the BOP layout (:func:`export_bop`).

BOP (Hodaň et al., "BOP: Benchmark for 6D Object Pose Estimation", ECCV 2018; format as in
bop_toolkit's docs/bop_datasets_format.md, BOP-scenewise), what :func:`export_bop` writes:

* ``camera.json`` (``camera_<key>.json`` for several cameras): cx, cy, fx, fy, width, height,
  depth_scale;
* ``models/obj_{obj_id:06d}.ply`` (ASCII PLY: x y z in mm, nx ny nz, triangles; bop_toolkit
  ``inout.load_ply`` reads it) and ``models/models_info.json`` (per obj_id: diameter, min_x,
  min_y, min_z, size_x, size_y, size_z, mm), when the meshes are given (session or files);
* per scene ``<split>/<scene_id:06d>/``: ``scene_camera.json`` (``cam_K`` row-major,
  ``depth_scale``: depth PNG × depth_scale = mm, and for a stereo file ``cam_R_w2c`` row-major
  / ``cam_t_w2c`` mm with the world = the left camera), ``scene_gt.json`` (``obj_id`` = mask
  id, ``cam_R_m2c`` row-major, ``cam_t_m2c`` in mm), ``scene_gt_info.json`` (``bbox_obj``,
  ``bbox_visib`` x, y, w, h; ``px_count_all``, ``px_count_valid``, ``px_count_visib``,
  ``visib_fract``), ``rgb/{im_id:06d}.png|jpg``, ``depth/{im_id:06d}.png`` (uint16) and
  ``mask_visib/{im_id:06d}_{gt_id:06d}.png`` (gt_id: the entry's index in scene_gt.json).

Not written: ``mask/`` (full silhouettes: the training set holds the visible masks only),
``scene_gt_coco.json``, ``view_level``, ``models_eval/``, ``dataset_info.md`` and the test
target lists (train data; nothing here to evaluate against), the models' symmetries (unknown
from a mesh alone). ``px_count_all`` / ``bbox_obj`` count the silhouette inside the image
(BOP's calc_gt_info also counts the part outside it); ``px_count_valid`` = ``px_count_all``.
"""

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from ..errors import DatasetError
from . import layout as L
from .loader import TrainingSetError, h5_errors, one_line, open_training_set, structure_problems

#: tolerances of verify_dataset
ROTATION_TOL = 1e-6
QUATERNION_NORM_TOL = 1e-6
#: frames listed in a verify message
SHOW_FRAMES = 5


def _text(v):
    return v.decode() if isinstance(v, bytes) else str(v)


def _mb(n):
    return f"{n / 1e6:.1f} MB"


# --------------------------------------------------------------------------- sizes
def _sources(ds, folder):
    """(file path, dataset name) of the sources of a virtual dataset."""
    return [(folder / s.file_name, s.dset_name) for s in ds.virtual_sources()]


def _storage_bytes(ds, folder):
    """Bytes a dataset takes on disk (a virtual dataset: the sum over its sources)."""
    if not ds.is_virtual:
        return ds.id.get_storage_size()
    total = 0
    for fname, dname in _sources(ds, folder):
        with h5py.File(fname, "r") as f:
            total += f[dname].id.get_storage_size()
    return total


def _files_of(f, path):
    """The files of a training set: [path] or [master, shards...]."""
    path = Path(path)
    shards = L.root_attrs_json(f.attrs, "shards") if "shards" in f.attrs else []
    return [path] + [path.parent / s for s in shards]


def _frame_datasets(g):
    """(relative name, dataset) of every per-frame dataset of a camera group, in layout order."""
    out = [(name, g[name]) for name in L.FRAME_DATASETS if name in g]
    for oname in g["objects"]:
        og = g["objects"][oname]
        out += [(f"objects/{oname}/{name}", og[name]) for name in L.OBJECT_DATASETS if name in og]
    return out


# --------------------------------------------------------------------------- info
def dataset_info(path):
    """A text summary of a training set: files and sizes, schema and creator, the source session,
    compression (and whether readers need hdf5plugin), units and conventions, objects ↔ mask
    ids, stereo, and per camera the frame count, intrinsics, per-object presence and every
    dataset's shape, dtype, chunks and size on disk."""
    path = Path(path)
    with open_training_set(path) as f, h5_errors(path):
        a = f.attrs
        comp = L.root_attrs_json(a, "compression")
        files = _files_of(f, path)
        sizes = [p.stat().st_size if p.exists() else 0 for p in files]
        need = "readers must `import hdf5plugin`" if a.get("requires_hdf5plugin") else "readable by plain h5py"
        opts = ", ".join(f"{k} {v}" for k, v in comp.get("options", {}).items())
        lines = [f"{path}: AMBF++ training set (schema {_text(a['schema'])} v{int(a['schema_version'])}), "
                 f"written by {_text(a['creator'])} {_text(a['creator_version'])} at {_text(a['created_utc'])}"
                 + ("" if a.get("complete") else "  [INCOMPLETE]"),
                 f"session: {_text(a['session_name'])} (hash {_text(a['session_hash'])[:16]}…), "
                 f"labels: {_text(a['labels_source'])}",
                 f"compression: {comp['name']} ({opts or 'no options'}{', shuffle' if comp.get('shuffle') else ''}"
                 f"{', fletcher32' if comp.get('fletcher32') else ''}); {need}"]
        if len(files) > 1:
            lines.append(f"files: master + {len(files) - 1} shards of {int(a['shard_frames'])} frames, "
                         f"{_mb(sum(sizes))} in all")
        else:
            lines.append(f"file size: {_mb(sizes[0])}")
        lines.append("units: " + ", ".join(f"{k} {v}" for k, v in L.root_attrs_json(a, "units").items()))
        lines.append("conventions:")
        lines += [f"  {k}: {v}" for k, v in L.root_attrs_json(a, "conventions").items()]
        lines.append("objects (mask id): " + ", ".join(f"{n} {i}" for n, i in L.root_attrs_json(a, "objects").items()))
        if "stereo" in f:
            st = f["stereo"]
            lines.append(f"stereo: {_text(st.attrs.get('left_camera', ''))} → {_text(st.attrs.get('right_camera', ''))}, "
                         f"baseline {float(st['baseline_m'][()]) * 1e3:.2f} mm (T_right_left, R, T in /stereo)")
        for key, g in f["cameras"].items():
            K = g.attrs["K"]
            W, H = (int(v) for v in g.attrs["image_size"])
            n = g["time"].shape[0]
            kind = "rectified" if g.attrs["rectified"] else f"raw, {_text(g.attrs['distortion_model'])} distortion"
            t = g["time"][()]
            span = f", {t[0]:.3f}…{t[-1]:.3f} s" if n else ""
            lines.append(f"camera {key}: {n} frames, {W}×{H} px ({kind}), fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} "
                         f"cx {K[0, 2]:.2f} cy {K[1, 2]:.2f}{span}")
            for oname, og in g["objects"].items():
                present = og["present"][()]
                seen = og["visib_fract"][()] > 0
                kps = json.loads(_text(og.attrs["keypoint_names"]))
                lines.append(f"  {oname} (id {int(og.attrs['id'])}): pose in {int(present.sum())}/{n} frames, "
                             f"visible in {int(seen.sum())}, keypoints {', '.join(kps) or 'none'}")
            lines.append(f"  {'dataset':14s} {'shape':20s} {'dtype':8s} {'chunks':18s} {'on disk':>10s} {'ratio':>7s}")
            for name in L.FRAME_DATASETS:
                ds = g[name]
                stored = _storage_bytes(ds, path.parent)
                chunks = "virtual" if ds.is_virtual else str(ds.chunks)
                ratio = f"{ds.size * ds.dtype.itemsize / stored:.2f}" if stored else "-"
                lines.append(f"  {name:14s} {str(ds.shape):20s} {str(ds.dtype):8s} {chunks:18s} {_mb(stored):>10s} {ratio:>7s}")
            for oname, og in g["objects"].items():
                stored = sum(_storage_bytes(og[k], path.parent) for k in L.OBJECT_DATASETS)
                lines.append(f"  objects/{oname}: {len(L.OBJECT_DATASETS)} datasets ({', '.join(L.OBJECT_DATASETS)}), "
                             f"{n} rows, {stored / 1e3:.1f} kB")
    return "\n".join(lines)


# --------------------------------------------------------------------------- verify
@dataclass
class Problem:
    """One finding of verify_dataset: file, dataset path, frame (first frame concerned, or None)
    and what is wrong."""

    file: str
    dataset: str
    frame: object
    message: str

    def __str__(self):
        where = f" frame {self.frame}" if self.frame is not None else ""
        return f"{self.file}:{self.dataset}{where}: {self.message}"


@dataclass
class VerifyReport:
    """Result of verify_dataset: ``ok``, ``problems`` (list of :class:`Problem`), ``files``
    checked, ``n_frames`` {camera: N}, ``chunks_read`` and ``bytes_read`` (decompressed)."""

    path: Path
    problems: list = field(default_factory=list)
    files: list = field(default_factory=list)
    n_frames: dict = field(default_factory=dict)
    chunks_read: int = 0
    bytes_read: int = 0
    #: {camera: (smallest depth > 0, largest depth)} in metres over the frames read (inf, 0 when
    #: no pixel has a surface)
    depth_range: dict = field(default_factory=dict)

    @property
    def ok(self):
        return not self.problems

    def error_line(self):
        """One line for a broken file ('' when ok): the file, how many problems and the first
        (file, dataset, frame, what), e.g. for the CLI's stderr while the full list goes to stdout."""
        if self.ok:
            return ""
        p = self.problems[0]
        where = p.dataset if p.file == self.path.name else f"shard {p.file}:{p.dataset}"
        frame = f" frame {p.frame}" if p.frame is not None else ""
        more = f" (and {len(self.problems) - 1} more problem(s))" if len(self.problems) > 1 else ""
        return f"{self.path}: {where}{frame}: {p.message}{more}"

    def _depth(self, key, lo, hi):
        a, b = self.depth_range.get(key, (math.inf, 0.0))
        self.depth_range[key] = (min(a, lo), max(b, hi))

    def add(self, file, dataset, frame, message):
        self.problems.append(Problem(str(file), dataset, frame, message))

    def __str__(self):
        head = (f"{self.path}: {'OK' if self.ok else f'BROKEN ({len(self.problems)} problem(s))'} — "
                f"{len(self.files)} file(s), frames {', '.join(f'{k} {n}' for k, n in self.n_frames.items())}, "
                f"{self.chunks_read} chunks read ({_mb(self.bytes_read)})")
        return "\n".join([head] + [f"  {p}" for p in self.problems])


def _bad_frames(report, file, dataset, first, bad, message):
    """Add one problem for the frames where ``bad`` (N,) is True (nothing when none is)."""
    idx = np.flatnonzero(bad)
    if idx.size:
        shown = ", ".join(str(first + i) for i in idx[:SHOW_FRAMES]) + (" …" if idx.size > SHOW_FRAMES else "")
        report.add(file, dataset, int(first + idx[0]), f"{message} in {idx.size} frame(s): {shown}")


def _read_chunked(report, file, ds, name, first):
    """Read a small per-frame dataset chunk by chunk; None (and a problem per bad chunk) when
    a chunk does not read."""
    n = ds.shape[0]
    step = ds.chunks[0] if ds.chunks else max(n, 1)
    out, ok = np.empty(ds.shape, ds.dtype), True
    for a in range(0, n, step):
        b = min(a + step, n)
        try:
            out[a:b] = ds[a:b]
        except (OSError, RuntimeError) as e:
            report.add(file, name, first + a, f"chunk of frames {first + a}–{first + b - 1} does not read ({e})")
            ok = False
        report.chunks_read += 1
        report.bytes_read += out[a:b].nbytes
    return out if ok else None


def _check_shapes(report, file, g, key, n):
    W, H = (int(v) for v in g.attrs["image_size"])
    for name, ds in _frame_datasets(g):
        spec = L.FRAME_DATASETS.get(name) or L.OBJECT_DATASETS[name.rsplit("/", 1)[1]]
        nk = len(json.loads(_text(g[name].parent.attrs.get("keypoint_names", "[]")))) if "/" in name else 0
        want = (n,) + L.dataset_shape(spec[1], H, W, nk)
        if ds.shape != want or ds.dtype != np.dtype(spec[0]):
            report.add(file, f"/cameras/{key}/{name}", None,
                       f"expected {np.dtype(spec[0])} {want}, found {ds.dtype} {ds.shape}")


def _check_poses(report, file, base, first, present, T, q, t):
    from ..geometry import quat_to_matrix
    finite = np.isfinite(T).all(axis=(1, 2))
    _bad_frames(report, file, base + "T_cam_obj", first, present & ~finite, "NaN or infinite pose of a present object")
    _bad_frames(report, file, base + "T_cam_obj", first, ~present & ~np.isnan(T).all(axis=(1, 2)),
                "pose values where the object is absent (expected NaN)")
    ok = present & finite
    if ok.any():
        R = T[ok, :3, :3]
        err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
        bad = np.zeros(len(T), bool)
        bad[ok] = (err > ROTATION_TOL) | (np.linalg.det(R) <= 0) | (np.abs(T[ok, 3] - [0, 0, 0, 1]).max(axis=1) > 0)
        _bad_frames(report, file, base + "T_cam_obj", first, bad, "not a rigid transform")
    qn = np.linalg.norm(q, axis=1)
    bad_q = present & ~(np.abs(qn - 1) <= QUATERNION_NORM_TOL)
    _bad_frames(report, file, base + "quaternion_xyzw", first, bad_q, f"quaternion norm off 1 by > {QUATERNION_NORM_TOL:g}")
    good = ok & ~bad_q
    if good.any():
        dR = np.abs(quat_to_matrix(q[good]) - T[good, :3, :3]).max(axis=(1, 2))
        bad = np.zeros(len(T), bool)
        bad[good] = dR > 1e-6
        _bad_frames(report, file, base + "quaternion_xyzw", first, bad, "quaternion does not match T_cam_obj")
    bad_t = present & ~(np.abs(t - T[:, :3, 3]) <= 1e-12).all(axis=1)
    _bad_frames(report, file, base + "translation_m", first, bad_t, "translation_m differs from T_cam_obj")


def _check_boxes(report, file, base, first, present, small, W, H):
    for name in ("bbox", "bbox_obj"):
        b = small[name]
        none = (b == -1).all(axis=1)
        inside = (b[:, 0] >= 0) & (b[:, 1] >= 0) & (b[:, 2] > 0) & (b[:, 3] > 0) & \
                 (b[:, 0] + b[:, 2] <= W) & (b[:, 1] + b[:, 3] <= H)
        _bad_frames(report, file, base + name, first, ~(none | inside), f"box outside the {W}×{H} image")
    vf = small["visib_fract"]
    _bad_frames(report, file, base + "visib_fract", first, ~((vf >= 0) & (vf <= 1)), "visib_fract outside [0, 1]")
    pv, pa = small["px_count_visib"].astype(np.int64), small["px_count_all"].astype(np.int64)
    expect = np.where(pa > 0, pv / np.maximum(pa, 1), 0.0)
    _bad_frames(report, file, base + "visib_fract", first, np.abs(vf - expect) > 1e-5,
                "visib_fract differs from px_count_visib / px_count_all")
    _bad_frames(report, file, base + "bbox", first, (pv > 0) == (small["bbox"] == -1).all(axis=1),
                "bbox does not agree with px_count_visib (box iff visible pixels)")
    _bad_frames(report, file, base + "px_count_visib", first, ~present & (pv > 0), "visible pixels of an absent object")
    kp = small["keypoints_px"]
    if kp.size:
        _bad_frames(report, file, base + "keypoints_px", first, ~present & ~np.isnan(kp).all(axis=(1, 2)),
                    "keypoints of an absent object (expected NaN)")
        _bad_frames(report, file, base + "keypoints_px", first, np.isinf(kp).any(axis=(1, 2)), "infinite keypoint")


def _verify_camera(report, file, f, key, ids):
    g = f["cameras"][key]
    first = int(g.attrs.get("first_frame", 0))
    n = g["time"].shape[0]
    W, H = (int(v) for v in g.attrs["image_size"])
    if int(g.attrs.get("frames_done", -1)) != n:
        report.add(file, f"/cameras/{key}", None, f"frames_done {int(g.attrs.get('frames_done', -1))} of {n} frames")
    if not np.isfinite(g.attrs["K"]).all():
        report.add(file, f"/cameras/{key}", None, "K is not finite")
    _check_shapes(report, file, g, key, n)
    small = {}
    for name, ds in _frame_datasets(g):
        if name in L.IMAGE_DATASETS or 0 in ds.shape[1:]:
            small[name] = None if name in L.IMAGE_DATASETS else np.zeros(ds.shape, ds.dtype)
            continue
        small[name] = _read_chunked(report, file, ds, f"/cameras/{key}/{name}", first)
    t = small.get("time")
    if t is not None:
        _bad_frames(report, file, f"/cameras/{key}/time", first, ~np.isfinite(t), "time not finite")
        _bad_frames(report, file, f"/cameras/{key}/time", first, np.r_[False, np.diff(t) < 0], "time goes backwards")
    objects = list(g["objects"])
    present = {}
    for oname in objects:
        base = f"/cameras/{key}/objects/{oname}/"
        part = {k: small.get(f"objects/{oname}/{k}") for k in L.OBJECT_DATASETS}
        if any(v is None for v in part.values()):
            continue
        present[oname] = part["present"]
        _check_poses(report, file, base, first, part["present"], part["T_cam_obj"], part["quaternion_xyzw"],
                     part["translation_m"])
        _check_boxes(report, file, base, first, part["present"], part, W, H)
    id_of = {o: int(g["objects"][o].attrs["id"]) for o in objects}
    declared = np.zeros(65536, bool)
    declared[[0, *ids]] = True
    depth_bad, mask_bad, count_bad = (np.zeros(n, bool) for _ in range(3))
    report._depth(key, math.inf, 0.0)
    absent_seen = {o: np.zeros(n, bool) for o in present}
    for i in range(n):
        frame = {}
        for name in L.IMAGE_DATASETS:
            try:
                frame[name] = g[name][i]
            except (OSError, RuntimeError) as e:
                report.add(file, f"/cameras/{key}/{name}", first + i, f"chunk does not read ({e})")
                continue
            report.chunks_read += 1
            report.bytes_read += frame[name].nbytes
        if "depth" in frame:
            d = frame["depth"]
            depth_bad[i] = not (np.isfinite(d).all() and (d >= 0).all())
            surface = d[np.isfinite(d) & (d > 0)]
            if surface.size:
                report._depth(key, float(surface.min()), float(surface.max()))
        if "mask" in frame:
            counts = np.bincount(frame["mask"].ravel(), minlength=65536)
            mask_bad[i] = bool((counts[~declared] > 0).any())
            for o, p in present.items():
                c = counts[id_of[o]]
                absent_seen[o][i] = c > 0 and not p[i]
                pv = small[f"objects/{o}/px_count_visib"]
                count_bad[i] |= pv is not None and c != pv[i]
    _bad_frames(report, file, f"/cameras/{key}/depth", first, depth_bad, "NaN, infinite or negative depth")
    _bad_frames(report, file, f"/cameras/{key}/mask", first, mask_bad, f"mask ids outside the declared {sorted(ids)}")
    _bad_frames(report, file, f"/cameras/{key}/mask", first, count_bad, "mask pixel counts differ from px_count_visib")
    for o, bad in absent_seen.items():
        _bad_frames(report, file, f"/cameras/{key}/mask", first, bad, f"mask shows {o}, which is absent")
    return n


def _verify_root(report, file, f):
    a = f.attrs
    for key in ("schema", "schema_version", "creator", "creator_version", "session_hash", "units", "conventions",
                "objects", "cameras", "compression", "layout", "complete"):
        if key not in a:
            report.add(file, "/", None, f"root attribute {key} missing")
    if not a.get("complete", False):
        report.add(file, "/", None, "the file is not complete (complete = False: an unfinished write)")
    try:
        objects = L.root_attrs_json(a, "objects")
        cameras = L.root_attrs_json(a, "cameras")
    except (KeyError, ValueError) as e:
        report.add(file, "/", None, f"objects / cameras attributes do not decode ({e})")
        return [], []
    if not isinstance(objects, dict) or not isinstance(cameras, list):
        report.add(file, "/", None, "objects / cameras attributes: expected a JSON object and a JSON list")
        return [], []
    ids = list(objects.values())
    if len(set(ids)) != len(ids) or not all(isinstance(i, int) and 1 <= i <= 65535 for i in ids):
        report.add(file, "/", None, f"object ids must be unique integers 1…65535, got {objects}")
    broken = set()
    for where, what in structure_problems(f):      # missing groups, datasets, attributes
        report.add(file, where, None, what)
        parts = where.strip("/").split("/")
        broken.update(cameras if len(parts) < 2 else [parts[1]])
    return [c for c in cameras if c not in broken], [i for i in ids if isinstance(i, int) and 1 <= i <= 65535]


def _verify_camera_safely(report, file, f, key, ids):
    """_verify_camera, with what h5py raises on the way (an attribute that does not decode, a
    damaged object header) reported as a problem of the camera instead of raised."""
    try:
        return _verify_camera(report, file, f, key, ids)
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as e:
        report.add(file, f"/cameras/{key}", None, f"does not read ({one_line(e)})")
        return f["cameras"][key]["time"].shape[0] if "time" in f["cameras"][key] else 0


def _verify_master(report, path, f, cameras):
    """A master: every per-frame dataset is virtual, its sources exist and cover all frames."""
    for key in cameras:
        g = f["cameras"][key]
        n = g["time"].shape[0]
        for name, ds in _frame_datasets(g):
            full = f"/cameras/{key}/{name}"
            if 0 in ds.shape[1:]:
                continue
            if not ds.is_virtual:
                report.add(path.name, full, None, "a master's per-frame dataset should be virtual")
                continue
            covered = np.zeros(n, bool)
            for vs in ds.virtual_sources():
                src = path.parent / vs.file_name
                lo, hi = vs.vspace.get_select_bounds()
                if not src.exists():
                    report.add(path.name, full, int(lo[0]), f"source shard {vs.file_name} is missing")
                    continue
                covered[lo[0]:hi[0] + 1] = True
            _bad_frames(report, path.name, full, 0, ~covered, "no shard provides these frames")


def verify_dataset(path):
    """Check a training set (and its shards) end to end; returns a :class:`VerifyReport`.

    Checks: root attributes (schema, units, conventions, object ids unique in 1…65535,
    complete); per camera every per-frame dataset has N rows and the layout's dtype and shape;
    every chunk of every dataset is read (the Fletcher-32 checksum catches damaged bytes: the
    problem names the dataset and the frame); depth finite and ≥ 0; mask ids ⊂ declared ids,
    mask pixel counts = px_count_visib, no pixels of an absent object; poses rigid (|RᵀR − I| ≤
    1e-6, det > 0, last row 0 0 0 1) and NaN when absent; quaternion norms within 1e-6 of 1 and
    matching T_cam_obj; translation_m = T_cam_obj[:3, 3]; boxes inside the image or −1;
    visib_fract in [0, 1] and = px_count_visib / px_count_all; time finite and non-decreasing.
    A master is checked for virtual datasets whose shards exist and cover every frame, and each
    shard is verified as a file. Missing groups, datasets and attributes are problems too
    (that camera's contents are then not checked). A file that does not open as a training set
    (missing, a directory, not HDF5, foreign schema) raises DatasetError: there is nothing to
    check. The report also gives each camera's depth range (``depth_range``).
    """
    path = Path(path)
    report = VerifyReport(path)
    with open_training_set(path, check=False) as f, h5_errors(path):
        report.files.append(path)
        cameras, ids = _verify_root(report, path.name, f)
        shards = L.root_attrs_json(f.attrs, "shards") if "shards" in f.attrs else []
        if shards:
            _verify_master(report, path, f, cameras)
            for key in cameras:
                report.n_frames[key] = f["cameras"][key]["time"].shape[0]
        else:
            for key in cameras:
                report.n_frames[key] = _verify_camera_safely(report, path.name, f, key, ids)
    for name in shards:
        sp = path.parent / name
        if not sp.exists():
            continue                         # reported by _verify_master
        try:
            sf = open_training_set(sp, check=False)
        except DatasetError as e:
            report.add(name, "/", None, str(e))
            continue
        with sf:
            report.files.append(sp)
            try:
                s_cameras, s_ids = _verify_root(report, name, sf)
            except (OSError, RuntimeError, KeyError, ValueError, TypeError) as e:
                report.add(name, "/", None, f"does not read ({one_line(e)})")
                continue
            for key in s_cameras:
                _verify_camera_safely(report, name, sf, key, ids)
    return report


# --------------------------------------------------------------------------- BOP export
@dataclass
class BopExport:
    """Result of export_bop: ``out_dir``, ``scenes`` {camera: scene folder}, ``n_images``,
    ``n_instances`` (ground-truth entries), ``models`` {obj_id: PLY path} (empty when no meshes
    were given), ``undistorted`` (bool), ``warnings`` (e.g. distorted images, no models)."""

    out_dir: Path
    scenes: dict
    n_images: int
    n_instances: int
    warnings: list = field(default_factory=list)
    models: dict = field(default_factory=dict)
    undistorted: bool = False

    def summary(self):
        models = f", {len(self.models)} models" if self.models else ", no models"
        lines = [f"{self.out_dir}: BOP scenes {', '.join(f'{k} → {p.name}' for k, p in self.scenes.items())}, "
                 f"{self.n_images} images{' (undistorted)' if self.undistorted else ''}, "
                 f"{self.n_instances} object instances{models}"]
        return "\n".join(lines + [f"warning: {w}" for w in self.warnings])


def _json_dump(path, doc):
    """JSON with one line per top-level key (image id), as bop_toolkit writes it."""
    from ..io import atomic_write
    body = ",\n".join(f"  {json.dumps(str(k))}: {json.dumps(v)}" for k, v in doc.items())
    atomic_write(path, "{\n" + body + "\n}\n")


def _depth_units(depth, depth_scale):
    """Depth (m, float) in depth-PNG units of ``depth_scale`` mm, float64, before rounding."""
    return np.asarray(depth, np.float64) * 1e3 / float(depth_scale)


def _check_depth_scale(path, key, depth_range, depth_scale):
    """DatasetError when the depths of camera ``key`` (``(smallest > 0, largest)`` in metres)
    do not survive a uint16 PNG at ``depth_scale`` mm: the largest above 65535 units
    (overflow), or the smallest surface rounding to 0 = no surface (underflow)."""
    lo, hi = depth_range
    if hi > 0 and not np.round(_depth_units(hi, depth_scale)) <= 65535:
        raise DatasetError(f"{path}: camera {key}: depth up to {hi:.3f} m does not fit a uint16 PNG at depth_scale "
                           f"{depth_scale:g} mm (max {65535 * depth_scale / 1e3:.4g} m); pass a larger depth_scale (--depth-scale)")
    if math.isfinite(lo) and not np.round(_depth_units(lo, depth_scale)) >= 1:
        raise DatasetError(f"{path}: camera {key}: depth down to {lo:.4g} m rounds to 0 (no surface) in a uint16 PNG "
                           f"at depth_scale {depth_scale:g} mm; pass a smaller depth_scale (--depth-scale ≤ {lo * 1e3 / 0.5:.4g})")


def _imwrite(path, image, params=()):
    import cv2
    try:
        ok = cv2.imwrite(str(path), image, list(params))
    except cv2.error as e:
        raise DatasetError(f"{path}: cannot write ({one_line(e)})") from None
    if not ok:
        raise DatasetError(f"{path}: cannot write (disk full or not writable?)")


# ---- object models (models/obj_XXXXXX.ply in mm, models_info.json)
def model_diameter(points):
    """Largest distance between two of ``points`` (n, 3), in their units: the BOP model
    ``diameter`` (bop_toolkit misc.calc_pts_diameter, exact). The farthest pair lies on the
    convex hull, so only hull vertices are compared (scipy's Qhull; all points when the hull is
    degenerate, e.g. a flat mesh), in blocks to bound memory."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    if len(P) < 2:
        return 0.0
    try:
        from scipy.spatial import ConvexHull, QhullError
        try:
            P = P[ConvexHull(P).vertices]
        except (QhullError, ValueError):
            pass                                  # coplanar / collinear: compare every point
    except ImportError:
        pass
    best, block = 0.0, max(1, 4_000_000 // len(P))
    for a in range(0, len(P), block):
        d = ((P[a:a + block, None, :] - P[None, :, :]) ** 2).sum(axis=2)
        best = max(best, float(d.max()))
    return math.sqrt(best)


def model_info(vertices_mm):
    """The models_info.json entry of a model (vertices (n, 3) in mm): ``diameter`` (largest
    vertex distance), ``min_x``, ``min_y``, ``min_z`` (corner of the axis-aligned 3-D box) and
    ``size_x``, ``size_y``, ``size_z`` (its extent), all mm, as bop_toolkit's
    scripts/calc_model_info.py computes them."""
    V = np.asarray(vertices_mm, np.float64)
    lo, size = V.min(axis=0), V.max(axis=0) - V.min(axis=0)
    return {"diameter": model_diameter(V), "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(size[0]), "size_y": float(size[1]), "size_z": float(size[2])}


def write_ply_mm(path, vertices_mm, normals, faces, comments=()):
    """Write a triangle mesh as an ASCII PLY the BOP toolkit reads (bop_toolkit inout.load_ply):
    ``element vertex`` with float x y z (mm, 6 decimals) and nx ny nz (unit normals), ``element
    face`` with ``property list uchar int vertex_indices``; ``comments`` become header comment
    lines. Written to a temporary file and renamed into place (pipelines.io.atomic_write)."""
    from ..io import atomic_write
    V = np.asarray(vertices_mm, np.float64).reshape(-1, 3)
    N = np.asarray(normals, np.float64).reshape(-1, 3)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(N) != len(V):
        raise DatasetError(f"{path}: {len(N)} normals for {len(V)} vertices")
    head = ["ply", "format ascii 1.0"] + [f"comment {c}" for c in comments] + [
        f"element vertex {len(V)}", "property float x", "property float y", "property float z",
        "property float nx", "property float ny", "property float nz",
        f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    vert = "\n".join(" ".join(f"{x:.6f}" for x in row[:3]) + " " + " ".join(f"{x:.6f}" for x in row[3:])
                     for row in np.hstack([V, N]))
    face = "\n".join(f"3 {a} {b} {c}" for a, b, c in F)
    atomic_write(path, "\n".join(head) + "\n" + vert + ("\n" if len(V) else "") + face + ("\n" if len(F) else ""))
    return Path(path)


def _units_of(scale, where):
    from ..io import UNIT_SCALE
    units = next((u for u, s in UNIT_SCALE.items() if abs(s - float(scale)) <= 1e-12 * max(s, 1.0)), None)
    if units is None:
        raise DatasetError(f"{where}: mesh_scale {scale} is none of the known units ({', '.join(UNIT_SCALE)})")
    return units


def _mesh_sources(path, f, session, meshes, warnings):
    """{object name: (mesh file, units)} of the file's objects, from ``session`` (session.yaml or
    its folder, or a :class:`pipelines.io.session_yaml.Session`) or ``meshes`` {name: file}
    (units from the file's ``mesh_scale``); {} when neither is given. The training set records
    each object's mesh file name and scale, not the mesh: a session whose objects, ids, mesh
    file names or scales differ from the file's is refused; one whose hash differs (changed
    since packaging) adds a warning."""
    if session is None and meshes is None:
        return {}
    if session is not None and meshes is not None:
        raise DatasetError("pass the session or the meshes, not both")
    objects = L.root_attrs_json(f.attrs, "objects")
    first = f["cameras"][L.root_attrs_json(f.attrs, "cameras")[0]]["objects"]
    recorded = {n: (_text(first[n].attrs.get("mesh_file", "")), float(first[n].attrs.get("mesh_scale", 1.0)))
                for n in objects}
    out = {}
    if meshes is not None:
        unknown = sorted(set(meshes) - set(objects))
        missing = sorted(set(objects) - set(meshes))
        if unknown or missing:
            raise DatasetError(f"{path}: meshes: " + "; ".join(
                ([f"no object(s) {', '.join(unknown)} in the file"] if unknown else [])
                + ([f"no mesh for {', '.join(missing)}"] if missing else []))
                + f" (objects: {', '.join(objects)})")
        for name, mesh in meshes.items():
            out[name] = (Path(mesh), _units_of(recorded[name][1], f"{path}: object {name}"))
        return out
    from ..io.session_yaml import Session, read_session
    s = session if isinstance(session, Session) else read_session(session)
    where = f"session {s.folder if hasattr(s, 'folder') else session}"
    for name, oid in objects.items():
        obj = s.objects.get(name)
        if obj is None:
            raise DatasetError(f"{where}: no object {name!r}, which the training set {path} has "
                               f"(session objects: {', '.join(s.objects) or 'none'})")
        mesh_file, scale = recorded[name]
        if int(obj.id) != int(oid):
            raise DatasetError(f"{where}: object {name} has id {obj.id}, the training set {path} {oid}")
        if mesh_file and Path(obj.mesh).name != mesh_file:
            raise DatasetError(f"{where}: object {name}'s mesh is {Path(obj.mesh).name}, the training set {path} "
                               f"was made with {mesh_file}")
        if abs(float(obj.scale) - scale) > 1e-12:
            raise DatasetError(f"{where}: object {name}'s mesh scale is {obj.scale}, the training set's {scale}")
        out[name] = (Path(obj.mesh), _units_of(obj.scale, f"{where}: object {name}"))
    if getattr(s, "hash", "") and s.hash != _text(f.attrs.get("session_hash", "")):
        warnings.append(f"the session's hash differs from the training set's (changed since packaging?); models "
                        f"are its current meshes")
    return out


def _write_models(models_dir, sources, objects):
    """models/obj_{id:06d}.ply (mm) and models/models_info.json for every object; returns
    {obj_id: PLY path}. Meshes are read as the renderer reads them (pipelines.io.mesh.load_mesh:
    duplicated vertices merged, degenerate triangles removed, vertex normals computed)."""
    from ..io.mesh import load_mesh
    info, written = {}, {}
    for name, (mesh_path, units) in sources.items():
        oid = int(objects[name])
        m = load_mesh(mesh_path, units)
        V = np.asarray(m.vertices) * 1e3
        N = np.asarray(m.vertex_normals)
        ply = models_dir / f"obj_{oid:06d}.ply"
        write_ply_mm(ply, V, N, np.asarray(m.triangles), comments=(f"ambfpp object {name}", "units mm",
                                                                   f"source {Path(mesh_path).name}"))
        info[oid] = model_info(V)
        written[oid] = ply
    _json_dump(models_dir / "models_info.json", {k: info[k] for k in sorted(info)})
    return written


# ---- undistortion (--undistort)
def _undistort_maps(K, dist, W, H):
    """(map_x, map_y) float32 (H, W) for cv2.remap: for each pixel of the pinhole image with the
    same K (no distortion), the pixel of the distorted image it comes from (what cv2.undistort
    uses, newCameraMatrix = K)."""
    import cv2
    return cv2.initUndistortRectifyMap(K, np.asarray(dist, np.float64), None, K, (W, H), cv2.CV_32FC1)


def _undistort_px(points, K, dist):
    """Distorted pixels (n, 2) → pixels of the pinhole image with the same K."""
    import cv2
    pts = np.asarray(points, np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(pts, K, np.asarray(dist, np.float64), P=K).reshape(-1, 2)


def _area_scale(uv, K, dist):
    """Pixel area of the pinhole image per pixel of the distorted image near distorted pixel
    ``uv`` (|det| of the Jacobian of the undistortion, by central differences of ±0.5 px)."""
    d = np.array([[0.5, 0], [-0.5, 0], [0, 0.5], [0, -0.5]]) + uv
    p = _undistort_px(d, K, dist)
    J = np.column_stack([p[0] - p[1], p[2] - p[3]])
    return abs(float(np.linalg.det(J)))


def _undistort_box(box, K, dist, W, H):
    """x, y, w, h box of the distorted image → the box (clipped to the W×H image) that holds
    the undistorted image of its region: the box of its undistorted outline (pixel edges,
    16 samples a side). -1s stay -1s."""
    x, y, w, h = (int(v) for v in box)
    if w <= 0 or h <= 0:
        return [-1, -1, -1, -1]
    s = np.linspace(0.0, 1.0, 17)
    x0, x1, y0, y1 = x - 0.5, x + w - 0.5, y - 0.5, y + h - 0.5
    outline = np.concatenate([np.column_stack([x0 + s * (x1 - x0), np.full_like(s, y0)]),
                              np.column_stack([x0 + s * (x1 - x0), np.full_like(s, y1)]),
                              np.column_stack([np.full_like(s, x0), y0 + s * (y1 - y0)]),
                              np.column_stack([np.full_like(s, x1), y0 + s * (y1 - y0)])])
    p = _undistort_px(outline, K, dist)
    # the pixels whose centres lie inside the outline's extent
    u0, v0 = max(0, int(np.ceil(p[:, 0].min() - 1e-6))), max(0, int(np.ceil(p[:, 1].min() - 1e-6)))
    u1, v1 = min(W - 1, int(np.floor(p[:, 0].max() + 1e-6))), min(H - 1, int(np.floor(p[:, 1].max() + 1e-6)))
    if u1 < u0 or v1 < v0:
        return [-1, -1, -1, -1]
    return [u0, v0, u1 - u0 + 1, v1 - v0 + 1]


def _mask_box(m):
    """x, y, w, h of the True pixels of a boolean image, -1s when none."""
    ys, xs = np.nonzero(m)
    if not len(xs):
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


# ---- scenes
def _world_pose(f, key):
    """(cam_R_w2c row-major, cam_t_w2c mm) of camera ``key`` with the world = the stereo left
    camera (p_cam = R p_world + t), or None when the file has no /stereo naming this camera."""
    st = f.get("stereo")
    if not isinstance(st, h5py.Group) or "T_right_left" not in st:
        return None
    if key == _text(st.attrs.get("left_camera", "")):
        T = np.eye(4)
    elif key == _text(st.attrs.get("right_camera", "")):
        T = np.asarray(st["T_right_left"][()], np.float64)
    else:
        return None
    return T[:3, :3].ravel().tolist(), (T[:3, 3] * 1e3).tolist()


def _export_camera(f, key, scene_dir, image_format, depth_scale, objects, undistort):
    """Write one camera's frames as a BOP scene (rgb/, depth/, mask_visib/, scene_camera.json,
    scene_gt.json, scene_gt_info.json); returns (images, instances, camera.json dict).
    undistort (the camera has distortion): images, depth and masks are remapped to the pinhole
    camera with the same K (rgb bilinear as cv2.undistort, depth and mask nearest neighbour);
    see export_bop for what that does to scene_gt_info."""
    import cv2
    g = f["cameras"][key]
    n = g["time"].shape[0]
    W, H = (int(v) for v in g.attrs["image_size"])
    for sub in ("rgb", "depth", "mask_visib"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    K = np.asarray(g.attrs["K"], float)
    dist = np.asarray(g.attrs["distortion"], float)
    maps = _undistort_maps(K, dist, W, H) if undistort else None
    world = _world_pose(f, key)
    small = {o: {k: g["objects"][o][k][()] for k in ("present", "T_cam_obj", "bbox", "bbox_obj", "px_count_all",
                                                        "px_count_visib", "visib_fract")} for o in objects}
    scene_camera, scene_gt, scene_gt_info = {}, {}, {}
    n_inst = 0
    ext = ".jpg" if image_format == "jpg" else ".png"
    for i in range(n):
        rgb, depth, mask = g["rgb"][i], g["depth"][i], g["mask"][i]
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        if maps is not None:
            rgb = cv2.remap(rgb, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            depth = cv2.remap(depth, *maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
            mask = cv2.remap(mask, *maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        _imwrite(scene_dir / "rgb" / f"{i:06d}{ext}", np.ascontiguousarray(rgb[:, :, ::-1]),
                 [cv2.IMWRITE_JPEG_QUALITY, 95] if ext == ".jpg" else [])
        d = np.round(_depth_units(depth, depth_scale))
        if not d.max(initial=0) <= 65535:          # checked on the whole file before: a guard
            raise DatasetError(f"camera {key} frame {i}: depth up to {depth.max():.3f} m does not fit a uint16 PNG at "
                               f"depth_scale {depth_scale} mm; pass a larger depth_scale (--depth-scale)")
        _imwrite(scene_dir / "depth" / f"{i:06d}.png", d.astype(np.uint16))
        cam = {"cam_K": K.ravel().tolist(), "depth_scale": float(depth_scale)}
        if world is not None:
            cam["cam_R_w2c"], cam["cam_t_w2c"] = world
        scene_camera[str(i)] = cam
        gts, infos = [], []
        for oname, oid in objects.items():
            s = small[oname]
            if not s["present"][i]:
                continue
            T = s["T_cam_obj"][i]
            gts.append({"cam_R_m2c": T[:3, :3].ravel().tolist(), "cam_t_m2c": (T[:3, 3] * 1e3).tolist(), "obj_id": int(oid)})
            visible = mask == oid
            if maps is None:
                info = {"bbox_obj": s["bbox_obj"][i].tolist(), "bbox_visib": s["bbox"][i].tolist(),
                        "px_count_all": int(s["px_count_all"][i]), "px_count_visib": int(s["px_count_visib"][i]),
                        "visib_fract": float(s["visib_fract"][i])}
            else:
                box = s["bbox_obj"][i]
                n_all = 0
                if int(s["px_count_all"][i]) > 0 and box[2] > 0:
                    centre = [box[0] + (box[2] - 1) / 2, box[1] + (box[3] - 1) / 2]
                    n_all = int(round(int(s["px_count_all"][i]) * _area_scale(centre, K, dist)))
                n_vis = int(visible.sum())
                n_all = max(n_all, n_vis)
                info = {"bbox_obj": _undistort_box(box, K, dist, W, H), "bbox_visib": _mask_box(visible),
                        "px_count_all": n_all, "px_count_visib": n_vis,
                        "visib_fract": float(n_vis / n_all) if n_all else 0.0}
            info["px_count_valid"] = info["px_count_all"]
            infos.append({k: info[k] for k in ("bbox_obj", "bbox_visib", "px_count_all", "px_count_valid",
                                               "px_count_visib", "visib_fract")})
            _imwrite(scene_dir / "mask_visib" / f"{i:06d}_{len(gts) - 1:06d}.png",
                     np.where(visible, 255, 0).astype(np.uint8))
        scene_gt[str(i)], scene_gt_info[str(i)] = gts, infos
        n_inst += len(gts)
    _json_dump(scene_dir / "scene_camera.json", scene_camera)
    _json_dump(scene_dir / "scene_gt.json", scene_gt)
    _json_dump(scene_dir / "scene_gt_info.json", scene_gt_info)
    cam_json = {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": float(depth_scale), "fx": K[0, 0], "fy": K[1, 1],
                "height": H, "width": W}
    return n, n_inst, cam_json


def _stage(out_dir):
    """(staging folder, folders made on the way): a new hidden folder beside ``out_dir`` (inside
    it when it exists already), where the export is written before it is moved into place."""
    made, p = [], out_dir if out_dir.is_dir() else out_dir.parent
    while not p.exists():
        made.append(p)
        p = p.parent
    try:
        for d in reversed(made):
            d.mkdir()
        where = out_dir if out_dir.is_dir() else out_dir.parent
        return Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.export-", dir=where)), made
    except OSError as e:
        for d in made:
            try:
                d.rmdir()
            except OSError:
                pass
        raise DatasetError(f"{out_dir}: cannot make the output folder ({e.strerror or one_line(e)})") from None


def _publish(stage, out_dir, split):
    """Move the staged export into ``out_dir``: the whole folder when ``out_dir`` is new; else the
    top-level JSON files, ``models/`` (when this export wrote one; it replaces the old one whole)
    and each scene folder of ``split`` (a scene folder already there, from an earlier export, is
    replaced whole; other splits and scenes stay)."""
    if not out_dir.exists():
        os.rename(stage, out_dir)
        return
    (out_dir / split).mkdir(exist_ok=True)
    moves = [(scene, out_dir / split / scene.name)
             for scene in (sorted((stage / split).iterdir()) if (stage / split).is_dir() else [])]
    if (stage / "models").is_dir():
        moves.append((stage / "models", out_dir / "models"))
    for src, target in moves:
        if target.exists():
            os.rename(target, stage / f".old-{target.parent.name}-{target.name}")
        os.rename(src, target)
    for item in sorted(stage.iterdir()):
        if item.is_file():
            os.replace(item, out_dir / item.name)
    shutil.rmtree(stage)


def export_bop(path, out_dir, camera_key=None, split="train", image_format="png", depth_scale=0.1, session=None,
               meshes=None, undistort=False):
    """Export a training set to the BOP-scenewise layout (see the module docstring).

    path: the .h5 file; out_dir: the BOP dataset folder; camera_key: one camera, or None for
    all (scene ids 1, 2, … in the file's camera order; scene folders ``out_dir/<split>/
    <scene_id:06d>``); split: a plain folder name (no path); image_format: "png" or "jpg";
    depth_scale: mm per depth PNG unit (0.1 mm → up to 6.5 m; refused when the file's depths
    would overflow 65535 units or its nearest surface round to 0). Object ids are the mask ids;
    translations in mm; only objects with a pose in a frame are listed for it;
    ``px_count_valid`` = ``px_count_all`` (every pixel of a rendered silhouette has rendered
    depth). With a stereo file, scene_camera.json also has ``cam_R_w2c`` / ``cam_t_w2c`` (mm)
    with the world = the left camera. Writes ``camera.json`` (one camera) or
    ``camera_<key>.json``, and ``ambfpp_export.json`` (source, cameras ↔ scene ids, object
    names ↔ ids, what was approximated). Returns a :class:`BopExport`.

    Models: the training set records each object's mesh file name and scale, not the mesh, so
    ``session`` (the session.yaml or its folder the file was packaged from, or a Session) or
    ``meshes`` ({object name: mesh file}, in the units the file recorded) gives them; then
    ``models/obj_{id:06d}.ply`` (ASCII PLY, mm, vertex normals, as the renderer read the mesh)
    and ``models/models_info.json`` (diameter, min_x/y/z, size_x/y/z in mm) are written.
    Without either, no models/ folder is written and a warning says so. A session whose
    objects, ids, mesh file names or scales differ from the file's is refused.

    undistort: the HDF5 holds what the camera saw (distorted images, labels rendered for the
    distorted camera). With undistort=True every image is remapped to the pinhole camera with
    the same K (``cam_K``; rgb bilinear as cv2.undistort, the masks and depth nearest
    neighbour: depth is the camera-frame z of the same ray, so its values stay exact); the
    labels are not re-rendered. scene_gt_info is then recomputed from the remapped mask for
    ``bbox_visib`` and ``px_count_visib`` (exact for the remapped mask); ``px_count_all`` is
    the stored count times the undistortion's pixel-area scale at the object's box centre,
    ``bbox_obj`` the box of the undistorted outline of the stored box (holds the silhouette,
    may be a pixel or two loose) and ``visib_fract`` their ratio: estimates, said so in
    ambfpp_export.json. Pixels that no distorted pixel reaches are black, depth 0, mask 0. A
    camera without distortion (e.g. rectified) is exported as it is.

    The file is checked first with :func:`verify_dataset` (the export refuses what verify
    refuses: one DatasetError naming the file and the first problem's dataset), and the export
    is written into a hidden folder beside ``out_dir`` and moved into place at the end, so a
    failure leaves ``out_dir`` as it was (no half-written folder)."""
    from ..io import is_plain_name
    if image_format not in ("png", "jpg"):
        raise DatasetError(f"image_format must be png or jpg, got {image_format!r}")
    if not is_plain_name(split):
        raise DatasetError(f"split: expected a plain folder name (letters, digits, '_', '.', '-'; not a path, "
                           f"not '.' or '..'), got {split!r}")
    try:
        depth_scale = float(depth_scale)
    except (TypeError, ValueError):
        raise DatasetError(f"depth_scale must be a number of mm > 0, got {depth_scale!r}") from None
    if not (math.isfinite(depth_scale) and depth_scale > 0):
        raise DatasetError(f"depth_scale must be a finite number of mm > 0, got {depth_scale!r}")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise DatasetError(f"{out_dir}: exists and is not a folder; the output is the BOP dataset folder")
    warnings = []
    with open_training_set(path) as f, h5_errors(path):
        cameras = L.root_attrs_json(f.attrs, "cameras")
        if camera_key is not None and camera_key not in cameras:
            raise DatasetError(f"{path}: no camera {camera_key!r} (cameras: {', '.join(cameras)})")
        sources = _mesh_sources(path, f, session, meshes, warnings)
    report = verify_dataset(path)                # the export refuses what verify refuses
    if not report.ok:
        raise DatasetError(f"not exported: {report.error_line()}; see `ambfpp dataset verify {path}`")
    keys = cameras if camera_key is None else [camera_key]
    for key in keys:
        _check_depth_scale(path, key, report.depth_range.get(key, (math.inf, 0.0)), depth_scale)
    if not sources:
        warnings.append("no models/ written: the training set records mesh names, not meshes; pass the session "
                        "(--session) or the meshes (--mesh NAME=FILE)")
    stage, made = _stage(out_dir)
    try:
        with open_training_set(path) as f, h5_errors(path):
            objects = L.root_attrs_json(f.attrs, "objects")
            models = _write_models(stage / "models", sources, objects) if sources else {}
            scenes, n_img, n_inst, undistorted = {}, 0, 0, []
            for key in keys:
                scene = Path(split) / f"{cameras.index(key) + 1:06d}"
                g = f["cameras"][key]
                distorted = bool(np.any(np.asarray(g.attrs["distortion"]) != 0))
                if distorted and not undistort:
                    warnings.append(f"camera {key}: the images are distorted ({_text(g.attrs['distortion_model'])} "
                                    f"{np.asarray(g.attrs['distortion']).round(6).tolist()}); BOP assumes a pinhole "
                                    "camera (pass undistort / --undistort)")
                if distorted and undistort:
                    undistorted.append(key)
                ni, nk, cam_json = _export_camera(f, key, stage / scene, image_format, depth_scale, objects,
                                                  distorted and undistort)
                _json_dump(stage / ("camera.json" if len(keys) == 1 else f"camera_{key}.json"), cam_json)
                scenes[key], n_img, n_inst = out_dir / scene, n_img + ni, n_inst + nk
            notes = ["px_count_valid = px_count_all (rendered depth)",
                     "px_count_all and bbox_obj count the silhouette inside the image only (BOP's calc_gt_info "
                     "also counts the part outside it)",
                     "no mask/ folder: the training set holds the visible masks (mask_visib/), not each object's "
                     "full silhouette"]
            if undistorted:
                notes.append(f"undistorted cameras {', '.join(undistorted)}: images remapped to the pinhole camera "
                             "with the same K (rgb bilinear, depth and masks nearest); bbox_visib and px_count_visib "
                             "from the remapped masks; px_count_all, bbox_obj and visib_fract estimated")
            _json_dump(stage / "ambfpp_export.json",
                       {"source": str(Path(path).resolve()), "session_hash": _text(f.attrs["session_hash"]),
                        "split": split, "scenes": {k: int(p.name) for k, p in scenes.items()}, "objects": objects,
                        "models": {str(k): f"models/{p.name}" for k, p in models.items()},
                        "mesh_sources": {n: str(Path(m).resolve()) for n, (m, _) in sources.items()},
                        "undistorted": undistorted,
                        "units": {"cam_t_m2c": "mm", "cam_t_w2c": "mm", "models": "mm",
                                  "depth": f"PNG value × {depth_scale} = mm"},
                        "notes": notes, "warnings": warnings})
        try:
            _publish(stage, out_dir, split)
        except OSError as e:
            raise DatasetError(f"{out_dir}: cannot move the export into place ({e.strerror or one_line(e)})") from None
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        for d in made:
            try:
                d.rmdir()
            except OSError:
                pass
        raise
    return BopExport(out_dir, scenes, n_img, n_inst, warnings,
                     {k: out_dir / "models" / p.name for k, p in models.items()}, bool(undistorted))
