"""Transform YAML: one transform with where it came from.

Keys: ``parent``, ``child``, ``transform_type`` (rigid | similarity | affine), ``units`` (m | mm,
of the translation), ``matrix`` (4×4 row-major, ``T_parent_child``), ``translation``,
``quaternion_xyzw`` (must agree with ``matrix`` when given), ``method``, ``n_samples``,
``residuals`` (named figures), optional 6×6 ``covariance`` (translation then rotation, m and
rad); any other key is kept in :attr:`TransformRecord.extra`. Translations must be within 1e4 m (10 km).
"""

from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..errors import FileFormatError, GeometryError
from .base import MAX_ABS_COORDINATE_M, UNIT_SCALE, atomic_write, plain
from .spec import load_yaml

TRANSFORM_TYPES = ("rigid", "similarity", "affine")
_KNOWN = ("parent", "child", "transform_type", "units", "matrix", "translation", "quaternion_xyzw", "method",
          "n_samples", "residuals", "covariance")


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


def write_transform_yaml(path, record):
    """Write a :class:`TransformRecord` as transform YAML (metres). A rigid record must hold a
    rigid matrix (GeometryError otherwise); a non-finite or absurd translation (> 1e4 m) raises
    FileFormatError and nothing is written."""
    import yaml
    M = np.asarray(record.matrix, dtype=np.float64)
    if M.shape != (4, 4):
        raise FileFormatError(path, None, f"cannot write: matrix must be 4×4, got shape {M.shape}")
    if not np.all(np.isfinite(M)) or np.abs(M[:3, 3]).max() > MAX_ABS_COORDINATE_M:
        raise FileFormatError(path, None, f"cannot write: the matrix is not finite or its translation is beyond "
                                          f"{MAX_ABS_COORDINATE_M:g} m")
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
        "residuals": plain(record.residuals),
    }
    if record.covariance is not None:
        cov = np.asarray(record.covariance, dtype=np.float64).reshape(6, 6)
        if not np.all(np.isfinite(cov)):
            raise FileFormatError(path, None, "cannot write: covariance contains NaN or infinity")
        doc["covariance"] = cov.tolist()
    doc.update(plain(record.extra))
    return atomic_write(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120))


def yaml_matrix(path, doc, key, shape, required=False, lines=None):
    """``doc[key]`` as a finite float64 array of ``shape`` (a flat list of the right size is
    reshaped); None when absent and not ``required``. Raises FileFormatError naming the key."""
    line = (lines or {}).get(key)
    if key not in doc:
        if required:
            raise FileFormatError(path, None, f"missing key '{key}' (expected a {'×'.join(map(str, shape))} list)")
        return None
    try:
        a = np.array(doc[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise FileFormatError(path, line, f"{key}: expected numbers in a {'×'.join(map(str, shape))} list") from None
    if a.size == int(np.prod(shape)):
        a = a.reshape(shape)
    if a.shape != shape:
        raise FileFormatError(path, line, f"{key}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise FileFormatError(path, line, f"{key}: contains NaN or infinity")
    return a


def read_transform_yaml(path):
    """Read a transform YAML into a :class:`TransformRecord` (translations in metres).

    ``matrix`` is required; if ``translation``/``quaternion_xyzw`` are present they must agree
    with it. ``units: mm`` files are converted to metres. Problems raise FileFormatError naming
    the file, the key and (where known) its line.
    """
    doc, lines = load_yaml(path, "a transform (keys parent, child, matrix, ...)", with_lines=True)
    if not isinstance(doc, dict):
        raise FileFormatError(path, None, "expected a mapping with keys parent, child, matrix, ...")
    units = doc.get("units", "m")
    if not isinstance(units, str) or units not in UNIT_SCALE:
        raise FileFormatError(path, lines.get("units"), f"units: expected one of {sorted(UNIT_SCALE)}, got {units!r}")
    ttype = doc.get("transform_type", "rigid")
    if not isinstance(ttype, str) or ttype not in TRANSFORM_TYPES:
        raise FileFormatError(path, lines.get("transform_type"),
                              f"transform_type: expected one of {TRANSFORM_TYPES}, got {ttype!r}")
    M = yaml_matrix(path, doc, "matrix", (4, 4), required=True, lines=lines)
    M[:3, 3] *= UNIT_SCALE[units]
    mline = lines.get("matrix")
    if np.abs(M[:3, 3]).max() > MAX_ABS_COORDINATE_M:
        raise FileFormatError(path, mline, f"matrix: translation {np.abs(M[:3, 3]).max():.6g} m is beyond "
                                           f"{MAX_ABS_COORDINATE_M:g} m (physically impossible; wrong units?)")
    try:
        if ttype == "rigid":
            M = geometry.check_transform(M, name="matrix")
        elif np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise GeometryError("matrix: last row must be [0, 0, 0, 1]")
    except GeometryError as e:
        raise FileFormatError(path, mline, str(e)) from None
    if "translation" in doc:
        t = yaml_matrix(path, doc, "translation", (3,), lines=lines) * UNIT_SCALE[units]
        if np.abs(t - M[:3, 3]).max() > 1e-9 + 1e-9 * np.abs(t).max():
            raise FileFormatError(path, lines.get("translation"), "translation disagrees with the last column of matrix")
    if "quaternion_xyzw" in doc:
        qline = lines.get("quaternion_xyzw")
        try:
            R = geometry.quat_to_matrix(yaml_matrix(path, doc, "quaternion_xyzw", (4,), lines=lines))
        except GeometryError as e:
            raise FileFormatError(path, qline, str(e)) from None
        if geometry.rotation_angle(R.T @ geometry.nearest_rotation(M[:3, :3])) > 1e-6:
            raise FileFormatError(path, qline, "quaternion_xyzw disagrees with the rotation of matrix")
    cov = yaml_matrix(path, doc, "covariance", (6, 6), lines=lines) if doc.get("covariance") is not None else None
    if cov is not None:
        try:
            cov = geometry.check_covariance(cov)
        except GeometryError as e:
            raise FileFormatError(path, lines.get("covariance"), str(e)) from None
    try:
        n_samples = int(doc.get("n_samples", 0) or 0)
    except (TypeError, ValueError):
        raise FileFormatError(path, lines.get("n_samples"),
                              f"n_samples: expected an integer, got {doc.get('n_samples')!r}") from None
    residuals = doc.get("residuals") or {}
    if not isinstance(residuals, dict):
        raise FileFormatError(path, lines.get("residuals"), f"residuals: expected a mapping, got {residuals!r:.60}")
    return TransformRecord(
        matrix=M, parent=str(doc.get("parent", "parent")), child=str(doc.get("child", "child")),
        method=str(doc.get("method", "")), n_samples=n_samples, transform_type=ttype,
        residuals=dict(residuals), covariance=cov,
        extra={k: v for k, v in doc.items() if k not in _KNOWN})
