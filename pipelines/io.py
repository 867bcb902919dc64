"""Readers and writers of the toolkit's plain file formats (see README, "File formats").

* TUM pose files: ``t tx ty tz qx qy qz qw`` per line, seconds, metres, ``#`` comments.
* Paired 3-D points: CSV with header ``src_x,src_y,src_z,dst_x,dst_y,dst_z[,group]``, metres
  unless a leading comment line says ``# units: mm``.
* Transform YAML: ``parent``, ``child``, ``matrix`` (4×4 row-major), ``translation``,
  ``quaternion_xyzw``, ``units``, ``method``, ``n_samples``, residual figures, optional 6×6
  ``covariance``.

A malformed file raises :class:`FileFormatError` naming the file, the line and what was
expected. Every writer writes a temporary file beside the target and renames it into place,
so an interrupted write never leaves half a file.
"""

import csv
import io as _io
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from . import geometry
from .errors import FileFormatError, GeometryError

UNIT_SCALE = {"m": 1.0, "mm": 1e-3}


# --------------------------------------------------------------------------- atomic writes
def atomic_write(path, data):
    """Write ``data`` (str or bytes) to ``path`` through a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = "wb" if isinstance(data, bytes) else "w"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _read_lines(path):
    try:
        return Path(path).read_text().splitlines()
    except UnicodeDecodeError as e:
        raise FileFormatError(path, None, f"not a text file ({e.reason})") from None
    except OSError as e:
        raise FileFormatError(path, None, e.strerror or str(e)) from None


def _parse_float(path, lineno, text, what):
    try:
        value = float(text)
    except ValueError:
        raise FileFormatError(path, lineno, f"{what}: expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise FileFormatError(path, lineno, f"{what}: expected a finite number, got {text!r}")
    return value


# --------------------------------------------------------------------------- TUM poses
TUM_COLUMNS = ("t", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


@dataclass
class PoseTrajectory:
    """Timestamped poses: ``times`` (N,) seconds, ``T`` (N, 4, 4) metres.

    ``skipped`` lists (line number, reason) of lines left out by a lenient read.
    """

    times: np.ndarray
    T: np.ndarray
    skipped: list = field(default_factory=list)

    def __len__(self):
        return len(self.times)


def read_tum(path, skip_invalid=False):
    """Read a TUM pose file into a :class:`PoseTrajectory`.

    Strict by default: the first malformed line raises FileFormatError (file, line, what was
    expected). With ``skip_invalid=True`` lines that are not valid poses (wrong column count,
    text, NaN, non-unit quaternion) are left out and reported in ``skipped``; the result must
    still hold at least one pose.
    """
    times, poses, skipped = [], [], []
    for lineno, raw in enumerate(_read_lines(path), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        try:
            fields = line.replace(",", " ").split()
            if len(fields) != 8:
                raise FileFormatError(path, lineno, f"expected 8 columns ({' '.join(TUM_COLUMNS)}), got {len(fields)}")
            values = [_parse_float(path, lineno, f, c) for f, c in zip(fields, TUM_COLUMNS)]
            try:
                T = geometry.pose_to_transform(values[1:4], values[4:8])
            except GeometryError as e:
                raise FileFormatError(path, lineno, str(e)) from None
        except FileFormatError as e:
            if not skip_invalid:
                raise
            skipped.append((lineno, str(e).split(": ", 1)[1]))
            continue
        times.append(values[0])
        poses.append(T)
    if not poses:
        raise FileFormatError(path, None, "no valid pose lines (expected 't tx ty tz qx qy qz qw')")
    return PoseTrajectory(np.array(times), np.array(poses), skipped)


def write_tum(path, times, T, comment=None):
    """Write poses (N, 4, 4) with timestamps (N,) as a TUM file; ``comment`` goes in '#' lines."""
    times = np.asarray(times, dtype=np.float64)
    t, q = geometry.transform_to_pose(np.asarray(T).reshape(-1, 4, 4))
    if times.shape != (len(t),):
        raise ValueError(f"write_tum: {len(times)} times for {len(t)} poses")
    out = _io.StringIO()
    for c in (comment or "").splitlines():
        out.write(f"# {c}\n")
    out.write("# " + " ".join(TUM_COLUMNS) + "  (s, m, quaternion xyzw)\n")
    for ti, pi, qi in zip(times, t, q):
        out.write(" ".join(repr(float(v)) for v in (ti, *pi, *qi)) + "\n")
    return atomic_write(path, out.getvalue())


# --------------------------------------------------------------------------- paired points
PAIR_COLUMNS = ("src_x", "src_y", "src_z", "dst_x", "dst_y", "dst_z")


@dataclass
class PointPairs:
    """Paired points in metres: ``src`` (N, 3), ``dst`` (N, 3), ``group`` (N,) labels or None."""

    src: np.ndarray
    dst: np.ndarray
    group: np.ndarray = None

    def __len__(self):
        return len(self.src)


def read_point_pairs(path):
    """Read a paired-point CSV (header ``src_x,src_y,src_z,dst_x,dst_y,dst_z[,group]``).

    Lines starting with '#' are comments; a comment ``# units: mm`` (or ``m``) before the header
    declares the unit, metres by default; points are returned in metres. Groups are kept as
    strings in order of appearance.
    """
    lines = _read_lines(path)
    units = "m"
    body = []
    for lineno, raw in enumerate(lines, 1):
        s = raw.strip()
        if s.startswith("#"):
            key, _, value = s[1:].partition(":")
            if key.strip().lower() == "units":
                units = value.strip()
                if units not in UNIT_SCALE:
                    raise FileFormatError(path, lineno, f"units: expected one of {sorted(UNIT_SCALE)}, got {units!r}")
            continue
        if s:
            body.append((lineno, raw))
    if not body:
        raise FileFormatError(path, None, f"empty: expected a header {','.join(PAIR_COLUMNS)}[,group]")
    head_line, head = body[0]
    header = [h.strip() for h in next(csv.reader([head]))]
    missing = [c for c in PAIR_COLUMNS if c not in header]
    if missing:
        raise FileFormatError(path, head_line, f"header is missing column(s) {', '.join(missing)} "
                              f"(expected {','.join(PAIR_COLUMNS)}[,group], got {','.join(header)})")
    cols = [header.index(c) for c in PAIR_COLUMNS]
    gcol = header.index("group") if "group" in header else None
    values, groups = [], []
    for lineno, raw in body[1:]:
        row = next(csv.reader([raw]))
        if len(row) != len(header):
            raise FileFormatError(path, lineno, f"expected {len(header)} fields ({','.join(header)}), got {len(row)}")
        values.append([_parse_float(path, lineno, row[c].strip(), PAIR_COLUMNS[k]) for k, c in enumerate(cols)])
        if gcol is not None:
            g = row[gcol].strip()
            if not g:
                raise FileFormatError(path, lineno, "group: expected a label, got an empty field")
            groups.append(g)
    if not values:
        raise FileFormatError(path, None, "no data rows after the header")
    v = np.array(values) * UNIT_SCALE[units]
    return PointPairs(v[:, :3], v[:, 3:], np.array(groups) if gcol is not None else None)


def write_point_pairs(path, pairs):
    """Write :class:`PointPairs` as CSV in metres (with a ``group`` column if it has groups)."""
    out = _io.StringIO()
    out.write("# units: m\n")
    w = csv.writer(out, lineterminator="\n")
    w.writerow(PAIR_COLUMNS + (("group",) if pairs.group is not None else ()))
    for i in range(len(pairs)):
        row = [repr(float(v)) for v in (*pairs.src[i], *pairs.dst[i])]
        w.writerow(row + ([str(pairs.group[i])] if pairs.group is not None else []))
    return atomic_write(path, out.getvalue())


# --------------------------------------------------------------------------- transform YAML
TRANSFORM_TYPES = ("rigid", "similarity", "affine")


@dataclass
class TransformRecord:
    """A transform with where it came from, as stored in a transform YAML.

    ``matrix`` is ``T_parent_child`` (4×4, metres). For ``transform_type`` 'similarity' or
    'affine' the 3×3 block is not a rotation; ``quaternion_xyzw`` then gives its nearest
    rotation. ``residuals`` holds named figures (e.g. ``fre_rms_m``); ``covariance`` is 6×6
    (translation then rotation, m and rad) or None; ``extra`` keeps any other keys.
    """

    matrix: np.ndarray
    parent: str = "parent"
    child: str = "child"
    method: str = ""
    n_samples: int = 0
    transform_type: str = "rigid"
    residuals: dict = field(default_factory=dict)
    covariance: np.ndarray = None
    extra: dict = field(default_factory=dict)


def _plain(x):
    """numpy scalars/arrays to plain Python for YAML."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def write_transform_yaml(path, record):
    """Write a :class:`TransformRecord` as transform YAML (metres)."""
    M = np.asarray(record.matrix, dtype=np.float64)
    if record.transform_type == "rigid":
        M = geometry.check_transform(M)
    q = geometry.matrix_to_quat(geometry.nearest_rotation(M[:3, :3]))
    doc = {
        "parent": record.parent,
        "child": record.child,
        "transform_type": record.transform_type,
        "units": "m",
        "matrix": M.tolist(),
        "translation": M[:3, 3].tolist(),
        "quaternion_xyzw": q.tolist(),
        "method": record.method,
        "n_samples": int(record.n_samples),
        "residuals": _plain(record.residuals),
    }
    if record.covariance is not None:
        doc["covariance"] = np.asarray(record.covariance, dtype=np.float64).reshape(6, 6).tolist()
    doc.update(_plain(record.extra))
    return atomic_write(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120))


def read_transform_yaml(path):
    """Read a transform YAML into a :class:`TransformRecord` (translations in metres).

    ``matrix`` is required; if ``translation``/``quaternion_xyzw`` are present they must agree
    with it. ``units: mm`` files are converted to metres.
    """
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except OSError as e:
        raise FileFormatError(path, None, e.strerror or str(e)) from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        raise FileFormatError(path, mark.line + 1 if mark else None, f"not valid YAML ({getattr(e, 'problem', e)})") from None
    if not isinstance(doc, dict):
        raise FileFormatError(path, None, "expected a mapping with keys parent, child, matrix, ...")
    units = doc.get("units", "m")
    if units not in UNIT_SCALE:
        raise FileFormatError(path, None, f"units: expected one of {sorted(UNIT_SCALE)}, got {units!r}")
    ttype = doc.get("transform_type", "rigid")
    if ttype not in TRANSFORM_TYPES:
        raise FileFormatError(path, None, f"transform_type: expected one of {TRANSFORM_TYPES}, got {ttype!r}")
    M = _yaml_matrix(path, doc, "matrix", (4, 4), required=True)
    M[:3, 3] *= UNIT_SCALE[units]
    try:
        if ttype == "rigid":
            M = geometry.check_transform(M, name="matrix")
        elif np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise GeometryError("matrix: last row must be [0, 0, 0, 1]")
    except GeometryError as e:
        raise FileFormatError(path, None, str(e)) from None
    if "translation" in doc:
        t = _yaml_matrix(path, doc, "translation", (3,)) * UNIT_SCALE[units]
        if np.abs(t - M[:3, 3]).max() > 1e-9 + 1e-9 * np.abs(t).max():
            raise FileFormatError(path, None, "translation disagrees with the last column of matrix")
    if "quaternion_xyzw" in doc:
        try:
            R = geometry.quat_to_matrix(_yaml_matrix(path, doc, "quaternion_xyzw", (4,)))
        except GeometryError as e:
            raise FileFormatError(path, None, str(e)) from None
        if geometry.rotation_angle(R.T @ geometry.nearest_rotation(M[:3, :3])) > 1e-6:
            raise FileFormatError(path, None, "quaternion_xyzw disagrees with the rotation of matrix")
    cov = _yaml_matrix(path, doc, "covariance", (6, 6)) if doc.get("covariance") is not None else None
    known = {"parent", "child", "transform_type", "units", "matrix", "translation", "quaternion_xyzw",
             "method", "n_samples", "residuals", "covariance"}
    return TransformRecord(
        matrix=M, parent=str(doc.get("parent", "parent")), child=str(doc.get("child", "child")),
        method=str(doc.get("method", "")), n_samples=int(doc.get("n_samples", 0) or 0), transform_type=ttype,
        residuals=dict(doc.get("residuals") or {}), covariance=cov,
        extra={k: v for k, v in doc.items() if k not in known})


def _yaml_matrix(path, doc, key, shape, required=False):
    if key not in doc:
        if required:
            raise FileFormatError(path, None, f"missing key '{key}' (expected a {'×'.join(map(str, shape))} list)")
        return None
    try:
        a = np.array(doc[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise FileFormatError(path, None, f"{key}: expected numbers in a {'×'.join(map(str, shape))} list") from None
    if a.size == int(np.prod(shape)):
        a = a.reshape(shape)
    if a.shape != shape:
        raise FileFormatError(path, None, f"{key}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise FileFormatError(path, None, f"{key}: contains NaN or infinity")
    return a
