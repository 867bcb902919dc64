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


def _read_length_table(path, columns, label_column=None):
    """Read a CSV of lengths: '#' comments, an optional ``# units: mm|m`` comment before the
    header, a header naming at least ``columns`` (any order, other columns ignored), and
    rows of numbers. Returns (values (N, len(columns)) in metres, labels list or None); the
    labels are the ``label_column`` strings when the header has that column."""
    units, body = "m", []
    for lineno, raw in enumerate(_read_lines(path), 1):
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
    expected = ",".join(columns) + (f"[,{label_column}]" if label_column else "")
    if not body:
        raise FileFormatError(path, None, f"empty: expected a header {expected}")
    head_line, head = body[0]
    header = [h.strip() for h in next(csv.reader([head]))]
    missing = [c for c in columns if c not in header]
    if missing:
        raise FileFormatError(path, head_line, f"header is missing column(s) {', '.join(missing)} "
                              f"(expected {expected}, got {','.join(header)})")
    cols = [header.index(c) for c in columns]
    lcol = header.index(label_column) if label_column in header else None
    values, labels = [], []
    for lineno, raw in body[1:]:
        row = next(csv.reader([raw]))
        if len(row) != len(header):
            raise FileFormatError(path, lineno, f"expected {len(header)} fields ({','.join(header)}), got {len(row)}")
        values.append([_parse_float(path, lineno, row[c].strip(), columns[k]) for k, c in enumerate(cols)])
        if lcol is not None:
            label = row[lcol].strip()
            if not label:
                raise FileFormatError(path, lineno, f"{label_column}: expected a label, got an empty field")
            labels.append(label)
    if not values:
        raise FileFormatError(path, None, "no data rows after the header")
    return np.array(values) * UNIT_SCALE[units], (labels if lcol is not None else None)


def read_point_pairs(path):
    """Read a paired-point CSV (header ``src_x,src_y,src_z,dst_x,dst_y,dst_z[,group]``).

    Lines starting with '#' are comments; a comment ``# units: mm`` (or ``m``) before the header
    declares the unit, metres by default; points are returned in metres. Groups are kept as
    strings in order of appearance.
    """
    v, groups = _read_length_table(path, PAIR_COLUMNS, "group")
    return PointPairs(v[:, :3], v[:, 3:], np.array(groups) if groups is not None else None)


POINT_COLUMNS = ("x", "y", "z")


def read_points(path):
    """Read a points CSV (header ``x,y,z``, other columns ignored) into an (N, 3) array in
    metres; ``# units: mm`` before the header declares millimetres."""
    return _read_length_table(path, POINT_COLUMNS)[0]


def write_points(path, P, comment=None):
    """Write points (N, 3) metres as a CSV with header ``x,y,z`` (``# units: m``), which
    :func:`read_points` reads; ``comment`` goes in '#' lines first."""
    P = np.asarray(P, dtype=np.float64).reshape(-1, 3)
    out = _io.StringIO()
    for c in (comment or "").splitlines():
        out.write(f"# {c}\n")
    out.write("# units: m\n")
    w = csv.writer(out, lineterminator="\n")
    w.writerow(POINT_COLUMNS)
    w.writerows([repr(float(v)) for v in row] for row in P)
    return atomic_write(path, out.getvalue())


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
    import yaml
    return atomic_write(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120))


def read_yaml_mapping(path, what):
    """Load a YAML file that must hold one mapping; ``what`` says what the mapping should
    contain, for the error. Unreadable files, invalid YAML (with its line) and non-mappings
    raise FileFormatError naming the file."""
    import yaml
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except OSError as e:
        raise FileFormatError(path, None, e.strerror or str(e)) from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        raise FileFormatError(path, mark.line + 1 if mark else None, f"not valid YAML ({getattr(e, 'problem', e)})") from None
    if not isinstance(doc, dict):
        raise FileFormatError(path, None, f"expected a mapping with {what}")
    return doc


def read_transform_yaml(path):
    """Read a transform YAML into a :class:`TransformRecord` (translations in metres).

    ``matrix`` is required; if ``translation``/``quaternion_xyzw`` are present they must agree
    with it. ``units: mm`` files are converted to metres.
    """
    doc = read_yaml_mapping(path, "keys parent, child, matrix, ...")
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


# --------------------------------------------------------------------------- camera YAML
#: ROS distortion model names and their coefficient counts (image_geometry / camera_calibration)
DISTORTION_MODELS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}
#: the keys of a ROS camera_calibration YAML, in the order ROS writes them
CAMERA_YAML_KEYS = ("image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
                    "distortion_coefficients", "rectification_matrix", "projection_matrix")


@dataclass
class CameraModel:
    """A pinhole camera as ROS ``sensor_msgs/CameraInfo`` describes it (OpenCV conventions).

    K (3, 3): intrinsic matrix, pixels (pixel centres at integer coordinates).
    dist (n,): distortion coefficients in OpenCV order (plumb_bob: k1 k2 p1 p2 k3;
    rational_polynomial: k1 k2 p1 p2 k3 k4 k5 k6). width, height: image size in pixels.
    R (3, 3): rectification rotation (identity for a mono camera). P (3, 4): projection matrix
    of the rectified image (``[K | 0]`` for a mono camera; for the right camera of a stereo pair
    ``P[0, 3] = −fx' · baseline``, baseline in the units of the calibration board).
    ``None`` for R or P means identity and ``[K | 0]``.
    """

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    name: str = "camera"
    distortion_model: str = "plumb_bob"
    R: np.ndarray = None
    P: np.ndarray = None

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).ravel()
        self.width, self.height = int(self.width), int(self.height)
        self.R = np.eye(3) if self.R is None else np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.P = (np.hstack([self.K, np.zeros((3, 1))]) if self.P is None
                  else np.asarray(self.P, dtype=np.float64).reshape(3, 4))

    @property
    def image_size(self):
        """(width, height) in pixels, the order OpenCV takes."""
        return (self.width, self.height)


def _check_camera_model(model):
    """Problems of a CameraModel as a list of messages (empty when it is valid)."""
    problems = []
    n = DISTORTION_MODELS.get(model.distortion_model)
    if n is None:
        problems.append(f"distortion_model: expected one of {sorted(DISTORTION_MODELS)}, got {model.distortion_model!r}")
    elif model.dist.size != n:
        problems.append(f"distortion_coefficients: {model.distortion_model} has {n} coefficients, got {model.dist.size}")
    K = model.K
    if not (K[0, 0] > 0 and K[1, 1] > 0) or np.abs(K[2] - [0, 0, 1]).max() > 1e-12 or K[1, 0] != 0:
        problems.append(f"camera_matrix: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
    if model.width <= 0 or model.height <= 0:
        problems.append(f"image size must be positive, got {model.width}×{model.height}")
    for name, a in (("camera_matrix", K), ("distortion_coefficients", model.dist),
                    ("rectification_matrix", model.R), ("projection_matrix", model.P)):
        if not np.all(np.isfinite(a)):
            problems.append(f"{name}: contains NaN or infinity")
    try:
        geometry.check_rotation(model.R, tol=1e-6, name="rectification_matrix")
    except GeometryError as e:
        problems.append(str(e))
    return problems


def write_camera_yaml(path, model):
    """Write a :class:`CameraModel` as a ROS camera_calibration YAML (the file
    ``camera_calibration`` writes and ``camera_info_manager`` reads): ``image_width``,
    ``image_height``, ``camera_name``, ``camera_matrix``, ``distortion_model``,
    ``distortion_coefficients``, ``rectification_matrix``, ``projection_matrix``, each matrix
    as ``{rows, cols, data}`` with ``data`` row-major. Raises FileFormatError for a model
    that would not read back (wrong coefficient count, non-rotation R, NaN)."""
    problems = _check_camera_model(model)
    if problems:
        raise FileFormatError(path, None, "cannot write camera YAML: " + "; ".join(problems))

    def mat(a, rows, cols):
        return {"rows": rows, "cols": cols, "data": [float(v) for v in np.asarray(a).ravel()]}

    doc = {"image_width": model.width, "image_height": model.height, "camera_name": str(model.name),
           "camera_matrix": mat(model.K, 3, 3), "distortion_model": model.distortion_model,
           "distortion_coefficients": mat(model.dist, 1, model.dist.size),
           "rectification_matrix": mat(model.R, 3, 3), "projection_matrix": mat(model.P, 3, 4)}
    import yaml
    return atomic_write(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120))


def _camera_yaml_matrix(path, doc, key, shape):
    node = doc.get(key)
    if not isinstance(node, dict) or not {"rows", "cols", "data"} <= set(node):
        raise FileFormatError(path, None, f"{key}: expected a mapping with rows, cols, data, got {node!r:.80}")
    try:
        rows, cols = int(node["rows"]), int(node["cols"])
        data = np.array(node["data"], dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise FileFormatError(path, None, f"{key}: rows, cols must be integers and data numbers") from None
    want_rows, want_cols = shape
    if rows != want_rows or (want_cols is not None and cols != want_cols):
        raise FileFormatError(path, None, f"{key}: expected {want_rows}×{want_cols or 'n'}, got {rows}×{cols}")
    if data.size != rows * cols:
        raise FileFormatError(path, None, f"{key}: rows × cols = {rows * cols} but data has {data.size} values")
    return data.reshape(rows, cols)


def read_camera_yaml(path):
    """Read a ROS camera_calibration YAML into a :class:`CameraModel` (see
    :func:`write_camera_yaml` for the keys). Every key is required; matrix shapes, the
    coefficient count of the distortion model, the form of K and the rotation R are checked,
    and a problem raises FileFormatError naming the key."""
    doc = read_yaml_mapping(path, f"keys {', '.join(CAMERA_YAML_KEYS)}")
    missing = [k for k in CAMERA_YAML_KEYS if k not in doc]
    if missing:
        raise FileFormatError(path, None, f"missing key(s) {', '.join(missing)} of a ROS camera_calibration YAML")
    try:
        width, height = int(doc["image_width"]), int(doc["image_height"])
    except (TypeError, ValueError):
        raise FileFormatError(path, None, "image_width, image_height: expected integers") from None
    model = CameraModel(
        K=_camera_yaml_matrix(path, doc, "camera_matrix", (3, 3)),
        dist=_camera_yaml_matrix(path, doc, "distortion_coefficients", (1, None)).ravel(),
        width=width, height=height, name=str(doc["camera_name"]), distortion_model=str(doc["distortion_model"]),
        R=_camera_yaml_matrix(path, doc, "rectification_matrix", (3, 3)),
        P=_camera_yaml_matrix(path, doc, "projection_matrix", (3, 4)))
    problems = _check_camera_model(model)
    if problems:
        raise FileFormatError(path, None, "; ".join(problems))
    return model
