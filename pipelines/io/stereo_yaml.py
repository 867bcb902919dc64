"""Stereo YAML: the result of a stereo calibration (``ambfpp calibrate stereo``).

Keys (lengths in metres)::

    image_width, image_height     # pixels
    left_camera, right_camera     # camera names (their own ROS YAMLs hold the intrinsics)
    units: m
    R: 3×3, T: 3                  # p_right = R p_left + T (cv2.stereoCalibrate)
    T_right_left: 4×4             # the same as one transform
    E: 3×3, F: 3×3                # essential and fundamental matrices (F on undistorted pixels)
    baseline_m                    # ‖T‖
    R1, R2: 3×3, P1, P2: 3×4, Q: 4×4   # cv2.stereoRectify (CALIB_ZERO_DISPARITY)
    rms_px, n_pairs
    intrinsics:                   # optional, per camera name: how its mono calibration was made
      left: {k_coefficients, tangential, k_coefficients_reason, principal_point_sigma_px: [σ cx, σ cy]}

The file is written so that both YAML 1.1 readers (PyYAML) and OpenCV's ``cv2.FileStorage``
read it: a ``%YAML 1.1`` first line (FileStorage needs a directive), matrices as
``!!opencv-matrix`` nodes (``fs.getNode("R").mat()`` gives the 3×3 array; T is a 3×1 matrix),
strings double-quoted, nested mappings in block style, a scalar that is not finite as
``.nan`` / ``.inf`` (the matrices must be finite). :func:`read_stereo_yaml` reads these
files, files written by ``cv2.FileStorage`` itself (``%YAML:1.0``) and the older plain-YAML
layout with matrices as nested lists.
"""

import json
import math
import re

import numpy as np

from ..errors import FileFormatError
from .base import atomic_write
from .spec import load_yaml

#: matrix keys and their shapes
STEREO_YAML_MATRICES = {"R": (3, 3), "T": (3,), "T_right_left": (4, 4), "E": (3, 3), "F": (3, 3), "R1": (3, 3),
                        "R2": (3, 3), "P1": (3, 4), "P2": (3, 4), "Q": (4, 4)}
#: keys a stereo YAML must hold
STEREO_YAML_REQUIRED = (*STEREO_YAML_MATRICES, "image_width", "image_height", "baseline_m")
_PLAIN_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_./-]*")


def _scalar(path, key, v):
    if v is None:
        return "null"
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if math.isnan(v):
            return ".nan"                              # YAML's and OpenCV's spelling
        if math.isinf(v):
            return ".inf" if v > 0 else "-.inf"
        return repr(float(v))
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    raise FileFormatError(path, None, f"cannot write stereo YAML: {key} has type {type(v).__name__}")


def _matrix(path, key, a):
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1:
        a = a.reshape(-1, 1)
    if a.ndim != 2 or not np.all(np.isfinite(a)):
        raise FileFormatError(path, None, f"cannot write stereo YAML: {key} must be a finite matrix, got shape {a.shape}")
    data = ", ".join(repr(float(v)) for v in a.ravel())
    return f"!!opencv-matrix {{rows: {a.shape[0]}, cols: {a.shape[1]}, dt: d, data: [{data}]}}"


def _emit(path, key, value, indent, out):
    pad = "  " * indent
    name = key.rpartition(".")[2]
    label = name if _PLAIN_KEY.fullmatch(name) else json.dumps(name, ensure_ascii=False)
    if isinstance(value, dict):
        out.append(f"{pad}{label}:")
        for k, v in value.items():
            _emit(path, f"{key}.{k}", v, indent + 1, out)
    elif isinstance(value, np.ndarray):
        out.append(f"{pad}{label}: {_matrix(path, key, value)}")
    elif isinstance(value, (list, tuple)):
        if any(isinstance(v, (dict, list, tuple, np.ndarray)) for v in value):
            raise FileFormatError(path, None, f"cannot write stereo YAML: {key} must be a flat list")
        out.append(f"{pad}{label}: [{', '.join(_scalar(path, key, v) for v in value)}]")
    else:
        out.append(f"{pad}{label}: {_scalar(path, key, value)}")


def write_stereo_yaml(path, doc):
    """Write a stereo YAML (format in the module docstring) from ``doc``: a mapping with at
    least :data:`STEREO_YAML_REQUIRED`; matrix keys (:data:`STEREO_YAML_MATRICES`) are arrays
    of their shape, other values numbers, strings, booleans, flat lists or mappings of those.
    Raises FileFormatError (nothing written) on a missing key, a wrong shape or a non-finite
    value. Returns the path."""
    missing = [k for k in STEREO_YAML_REQUIRED if k not in doc]
    if missing:
        raise FileFormatError(path, None, f"cannot write stereo YAML: missing key(s) {', '.join(missing)}")
    out = ["%YAML 1.1", "---"]
    for key, value in doc.items():
        if key in STEREO_YAML_MATRICES:
            a = np.asarray(value, dtype=np.float64)
            shape = STEREO_YAML_MATRICES[key]
            if a.size != int(np.prod(shape)):
                raise FileFormatError(path, None, f"cannot write stereo YAML: {key} must be "
                                                  f"{'×'.join(map(str, shape))}, got shape {a.shape}")
            value = a.reshape(shape)
        _emit(path, key, value, 0, out)
    return atomic_write(path, "\n".join(out) + "\n")


def read_stereo_yaml(path):
    """Read a stereo YAML: a dict with the matrices as numpy arrays of the shapes of
    :data:`STEREO_YAML_MATRICES` (finite) and the other values as they are. Raises
    FileFormatError naming a missing or ill-shaped key (and its line)."""
    doc, lines = load_yaml(path, "a stereo calibration (keys R, T, P1, P2, ...)", with_lines=True)
    if not isinstance(doc, dict):
        raise FileFormatError(path, None, "expected a mapping with the keys of a stereo YAML")
    missing = [k for k in STEREO_YAML_REQUIRED if k not in doc]
    if missing:
        raise FileFormatError(path, None, f"missing key(s) {', '.join(missing)} of a stereo YAML")
    out = dict(doc)
    for key, shape in STEREO_YAML_MATRICES.items():
        try:
            if isinstance(doc[key], (str, bytes, dict)):
                raise TypeError
            a = np.array(doc[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise FileFormatError(path, lines.get(key), f"{key}: expected numbers") from None
        if a.size == int(np.prod(shape)) and a.ndim == 2 and 1 in a.shape and len(shape) == 1:
            a = a.reshape(shape)                      # T written as a 3×1 opencv-matrix
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise FileFormatError(path, lines.get(key),
                                  f"{key}: expected a finite {'×'.join(map(str, shape))} matrix, got {a.shape}")
        out[key] = a
    for key in ("image_width", "image_height"):
        v = doc[key]
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise FileFormatError(path, lines.get(key), f"{key}: expected a positive integer, got {v!r:.40}")
    b = doc["baseline_m"]
    if isinstance(b, bool) or not isinstance(b, (int, float)) or not math.isfinite(b) or b < 0:
        raise FileFormatError(path, lines.get("baseline_m"), f"baseline_m: expected a finite length ≥ 0, got {b!r:.40}")
    return out
