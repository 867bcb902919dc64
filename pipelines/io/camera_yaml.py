"""Camera intrinsics: the ROS camera_calibration YAML (what ``camera_calibration`` writes and
``camera_info_manager`` reads), so ``camera_info`` publishers take the file as it is.

Keys, in ROS's order: ``image_width``, ``image_height`` (pixels), ``camera_name``,
``camera_matrix`` (3×3), ``distortion_model``, ``distortion_coefficients`` (1×n),
``rectification_matrix`` (3×3), ``projection_matrix`` (3×4); each matrix a ``{rows, cols,
data}`` mapping with ``data`` row-major.

Distortion models (:data:`DISTORTION_MODELS`): ``plumb_bob`` with 4, 5 or 8 coefficients (as
ROS's image_geometry and OpenCV accept: k1 k2 p1 p2 [k3 [k4 k5 k6]]) and
``rational_polynomial`` with 8 (k1 k2 p1 p2 k3 k4 k5 k6). ``equidistant`` (fisheye) is refused
with its own message: the toolkit projects with OpenCV's pinhole model (``cv2.projectPoints``),
and applying those formulas to fisheye coefficients would silently give wrong pixels.
"""

from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..errors import FileFormatError, GeometryError
from .base import atomic_write
from .spec import load_yaml

#: ROS distortion model names this toolkit projects with → the coefficient counts accepted
DISTORTION_MODELS = {"plumb_bob": (4, 5, 8), "rational_polynomial": (8,)}
#: ROS distortion models that exist but are refused (model → why)
REFUSED_MODELS = {"equidistant": "equidistant (fisheye) distortion is not supported: the toolkit projects with "
                                 "OpenCV's pinhole model, which would apply the wrong distortion; calibrate with "
                                 "plumb_bob or rational_polynomial, or give rectified images"}
#: the keys of a ROS camera_calibration YAML, in the order ROS writes them
#: OpenCV's order of the distortion coefficients (plumb_bob: the first 4 or 5, rational: all 8)
DISTORTION_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
#: largest |distortion coefficient| accepted: calibrated lenses (plumb_bob and rational alike)
#: stay below about 1e3; beyond 1e6 the projection overflows or means nothing
MAX_DISTORTION_COEFFICIENT = 1e6
CAMERA_YAML_KEYS = ("image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
                    "distortion_coefficients", "rectification_matrix", "projection_matrix")
#: largest image side accepted (pixels)
MAX_IMAGE_SIDE = 100_000


@dataclass
class CameraModel:
    """A pinhole camera as ROS ``sensor_msgs/CameraInfo`` describes it (OpenCV conventions).

    K (3, 3): intrinsic matrix, pixels (pixel centres at integer coordinates).
    dist (n,): distortion coefficients in OpenCV order (plumb_bob: k1 k2 p1 p2 [k3 [k4 k5 k6]];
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


def _counts(n):
    return " or ".join(map(str, n)) if len(n) < 3 else ", ".join(map(str, n[:-1])) + f" or {n[-1]}"


def check_camera_model(model):
    """Problems of a :class:`CameraModel` as a list of messages (empty when it is valid)."""
    problems = []
    if model.distortion_model in REFUSED_MODELS:
        problems.append(f"distortion_model: {REFUSED_MODELS[model.distortion_model]}")
    elif model.distortion_model not in DISTORTION_MODELS:
        problems.append(f"distortion_model: expected one of {', '.join(DISTORTION_MODELS)}, "
                        f"got {model.distortion_model!r}")
    elif model.dist.size not in DISTORTION_MODELS[model.distortion_model]:
        n = DISTORTION_MODELS[model.distortion_model]
        problems.append(f"distortion_coefficients: {model.distortion_model} has {_counts(n)} coefficients, "
                        f"got {model.dist.size}")
    K = model.K
    if (not (K[0, 0] > 0 and K[1, 1] > 0) or not np.all(np.isfinite(K))
            or np.abs(K[2] - [0, 0, 1]).max() > 1e-12 or K[1, 0] != 0):
        problems.append(f"camera_matrix: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
    if not (0 < model.width <= MAX_IMAGE_SIDE and 0 < model.height <= MAX_IMAGE_SIDE):
        problems.append(f"image size must be positive and at most {MAX_IMAGE_SIDE} px, got {model.width}×{model.height}")
    for name, a in (("camera_matrix", K), ("distortion_coefficients", model.dist),
                    ("rectification_matrix", model.R), ("projection_matrix", model.P)):
        if not np.all(np.isfinite(a)):
            problems.append(f"{name}: contains NaN or infinity")
    big = np.flatnonzero(np.isfinite(model.dist) & (np.abs(model.dist) > MAX_DISTORTION_COEFFICIENT))
    if big.size:
        i = int(big[0])
        label = DISTORTION_NAMES[i] if i < len(DISTORTION_NAMES) else f"coefficient {i + 1}"
        problems.append(f"distortion_coefficients: {label} = {model.dist[i]:.6g} is absurd: expected |coefficient| ≤ "
                        f"{MAX_DISTORTION_COEFFICIENT:g} (real lenses stay well below 1e3)")
    try:
        geometry.check_rotation(model.R, tol=1e-6, name="rectification_matrix")
    except GeometryError as e:
        problems.append(str(e))
    return problems


def write_camera_yaml(path, model):
    """Write a :class:`CameraModel` as a ROS camera_calibration YAML (keys in the module
    docstring, flow lists as ROS writes them). Raises FileFormatError for a model that would
    not read back (wrong coefficient count, a refused model, non-rotation R, NaN); nothing is
    written then."""
    import yaml
    problems = check_camera_model(model)
    if problems:
        raise FileFormatError(path, None, "cannot write camera YAML: " + "; ".join(problems))

    def mat(a, rows, cols):
        return {"rows": rows, "cols": cols, "data": [float(v) for v in np.asarray(a).ravel()]}

    doc = {"image_width": model.width, "image_height": model.height, "camera_name": str(model.name),
           "camera_matrix": mat(model.K, 3, 3), "distortion_model": model.distortion_model,
           "distortion_coefficients": mat(model.dist, 1, model.dist.size),
           "rectification_matrix": mat(model.R, 3, 3), "projection_matrix": mat(model.P, 3, 4)}
    return atomic_write(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120))


def _matrix(path, doc, key, shape, line):
    node = doc.get(key)
    if not isinstance(node, dict) or not {"rows", "cols", "data"} <= set(node):
        raise FileFormatError(path, line, f"{key}: expected a mapping with rows, cols, data, got {node!r:.80}")
    try:
        rows, cols = int(node["rows"]), int(node["cols"])
        if isinstance(node["data"], (str, bytes, dict)):
            raise TypeError
        data = np.array(node["data"], dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise FileFormatError(path, line, f"{key}: rows, cols must be integers and data numbers") from None
    want_rows, want_cols = shape
    if rows != want_rows or (want_cols is not None and cols != want_cols):
        raise FileFormatError(path, line, f"{key}: expected {want_rows}×{want_cols or 'n'}, got {rows}×{cols}")
    if data.size != rows * cols:
        raise FileFormatError(path, line, f"{key}: rows × cols = {rows * cols} but data has {data.size} values")
    return data.reshape(rows, cols)


def read_camera_yaml(path):
    """Read a ROS camera_calibration YAML into a :class:`CameraModel` (keys in the module
    docstring). Every key is required; matrix shapes, the distortion model and its coefficient
    count, the form of K and the rotation R are checked, and a problem raises FileFormatError
    naming the file, the key and its line."""
    doc, lines = load_yaml(path, f"a ROS camera_calibration YAML (keys {', '.join(CAMERA_YAML_KEYS)})",
                           with_lines=True)
    if not isinstance(doc, dict):
        raise FileFormatError(path, None, f"expected a mapping with keys {', '.join(CAMERA_YAML_KEYS)}")
    missing = [k for k in CAMERA_YAML_KEYS if k not in doc]
    if missing:
        raise FileFormatError(path, None, f"missing key(s) {', '.join(missing)} of a ROS camera_calibration YAML")
    size = []
    for key in ("image_width", "image_height"):
        v = doc[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise FileFormatError(path, lines.get(key), f"{key}: expected an integer number of pixels, got {v!r:.40}")
        size.append(v)
    model_name = doc["distortion_model"]
    if not isinstance(model_name, str):
        raise FileFormatError(path, lines.get("distortion_model"),
                              f"distortion_model: expected one of {', '.join(DISTORTION_MODELS)}, got {model_name!r:.40}")
    if model_name in REFUSED_MODELS:
        raise FileFormatError(path, lines.get("distortion_model"), f"distortion_model: {REFUSED_MODELS[model_name]}")
    model = CameraModel(
        K=_matrix(path, doc, "camera_matrix", (3, 3), lines.get("camera_matrix")),
        dist=_matrix(path, doc, "distortion_coefficients", (1, None), lines.get("distortion_coefficients")).ravel(),
        width=size[0], height=size[1], name=str(doc["camera_name"]), distortion_model=model_name,
        R=_matrix(path, doc, "rectification_matrix", (3, 3), lines.get("rectification_matrix")),
        P=_matrix(path, doc, "projection_matrix", (3, 4), lines.get("projection_matrix")))
    problems = check_camera_model(model)
    if problems:
        key = problems[0].split(":", 1)[0]
        raise FileFormatError(path, lines.get(key), "; ".join(problems))
    return model
