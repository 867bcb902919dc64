"""``ambfpp plugin camera-adf``: the AMBF camera (an ADF YAML block) that matches a calibrated
camera, and what AMBF's camera cannot reproduce.

AMBF (ambf-2.0, ``adf_loader_1_0``) reads a camera from these keys: ``name``, ``namespace``,
``location`` {x, y, z}, ``look at`` {x, y, z} (a *point* the camera looks at, in the parent's
frame), ``up`` {x, y, z}, ``clipping plane`` {near, far}, ``field view angle`` (the *vertical*
field of view, radians; chai3d hands it to gluPerspective with the image's aspect ratio),
``publish image``, ``publish image interval``, ``publish image resolution`` {width, height},
``publish depth``, ``publish depth interval``, ``publish depth resolution`` and ``parent``.

Camera axes. AMBF builds the camera frame from those vectors the way chai3d's
``cCamera::set`` / ``afCamera::setView`` do: x = (location − look at) normalised (x points
*backwards*, away from the scene), y = up × x (image right), z = x × y (image up). OpenCV's
camera looks along +z with x right and y down, so

    x_ambf = −z_cv,   y_ambf = x_cv,   z_ambf = −y_cv,     R_cv_ambf = [[0, 1, 0], [0, 0, −1], [−1, 0, 0]]

(:data:`R_CV_AMBF`, columns = AMBF axes in OpenCV camera coordinates; the plugin node applies the
same rotation, ``ambf_plugin.chain.T_OPENCV_AMBFCAM``, to cameras); an AMBF camera pose
(``CameraCmd.pose``, ``CameraState.pose``) is ``T_parent_ambfcam = T_parent_cvcam @ R_CV_AMBF``
(:func:`ambf_camera_pose`). The ADF gets ``location`` = the optical centre, ``look at`` = a point
on the optical axis in front of the camera, ``up`` = −y_cv.

AMBF renders an ideal pinhole with square pixels and the principal point at the image centre; a
calibrated camera that differs (principal point off centre, fx ≠ fy, skew, lens distortion) is
reported by :func:`camera_adf` in ``warnings``, with the size of the effect in pixels.
"""

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipelines import geometry
from pipelines.errors import PluginError

from .chain import T_OPENCV_AMBFCAM

#: AMBF camera axes (x back, y right, z up) as columns in OpenCV camera axes (x right, y down, z
#: forward): the rotation of :data:`ambf_plugin.chain.T_OPENCV_AMBFCAM`, which the node applies
R_CV_AMBF = T_OPENCV_AMBFCAM[:3, :3]
#: principal point further than this from the image centre (px) is reported
PRINCIPAL_POINT_TOL_PX = 1.0
#: fx ≠ fy is reported when it moves the image edge by more than this (px)
ASPECT_TOL_PX = 1.0
#: skew K[0, 1] larger than this (px) is reported
SKEW_TOL_PX = 1e-6


def ambf_camera_pose(T_parent_cv):
    """AMBF camera pose (4×4, parent frame, metres) of a camera whose OpenCV pose is ``T_parent_cv``."""
    T = geometry.check_transform(T_parent_cv, name="T_parent_camera").copy()
    T[..., :3, :3] = T[..., :3, :3] @ R_CV_AMBF
    return T


def opencv_camera_pose(T_parent_ambf):
    """Inverse of :func:`ambf_camera_pose`: the OpenCV camera pose of an AMBF camera pose."""
    T = geometry.check_transform(T_parent_ambf, name="T_parent_ambf_camera").copy()
    T[..., :3, :3] = T[..., :3, :3] @ R_CV_AMBF.T
    return T


@dataclass
class CameraAdf:
    """An AMBF camera matching a calibrated camera.

    block: the ADF camera block (dict, AMBF's key names); fov_rad: vertical field of view;
    T_parent_camera: the AMBF camera pose it encodes (4×4, metres); distortion_px: the largest
    displacement the lens distortion causes at the image corners and edge midpoints (px, 0 for
    none); warnings: what AMBF's pinhole
    camera cannot express (one sentence each); text: a complete ADF file (YAML) holding the block,
    the warnings as comments.
    """

    block: dict
    fov_rad: float
    T_parent_camera: np.ndarray
    distortion_px: float = 0.0
    warnings: list = field(default_factory=list)
    text: str = ""


def _model_warnings(K, dist, width, height, dist_px):
    """What a pinhole with square pixels and a centred principal point gets wrong about K/dist."""
    out = []
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    # the image centre in OpenCV pixel coordinates (pixel centres at integers)
    dx, dy = cx - (width - 1) / 2.0, cy - (height - 1) / 2.0
    if max(abs(dx), abs(dy)) > PRINCIPAL_POINT_TOL_PX:
        out.append(f"principal point ({cx:.2f}, {cy:.2f}) px is ({dx:+.2f}, {dy:+.2f}) px from the image centre "
                   f"({(width - 1) / 2:.1f}, {(height - 1) / 2:.1f}); AMBF's frustum is centred, so the render is "
                   f"shifted by that much: crop/shift the real image or render larger and crop")
    edge_px = abs(fx / fy - 1.0) * width / 2.0
    if edge_px > ASPECT_TOL_PX:
        out.append(f"fx/fy = {fx / fy:.5f} (non-square pixels): AMBF renders square pixels with fy, so horizontal "
                   f"positions are off by up to {edge_px:.1f} px at the image edge; resample the real image "
                   f"horizontally by fy/fx")
    if abs(s) > SKEW_TOL_PX:
        out.append(f"skew K[0,1] = {s:.4g} px: AMBF's camera has no skew; positions are off by up to "
                   f"{abs(s) * height / fy / 2:.1f} px at the top and bottom edges")
    if np.any(dist != 0.0):
        coeffs = ", ".join(f"{c:.4g}" for c in dist)
        out.append(f"lens distortion [{coeffs}] moves points by up to {dist_px:.1f} px (image corners): AMBF "
                   f"renders an undistorted pinhole, so compare with undistorted/rectified images "
                   f"(cv2.undistort, or the stereo pair's rectified images with --rectified) or warp the render")
    return out


def _max_distortion_px(K, dist, width, height):
    """Largest displacement (px) that ``dist`` causes at the image corners and edge midpoints."""
    if not np.any(dist != 0.0):
        return 0.0
    import cv2
    u = np.array([0.0, (width - 1) / 2.0, width - 1.0])
    v = np.array([0.0, (height - 1) / 2.0, height - 1.0])
    px = np.array([(a, b) for a in u for b in v], dtype=np.float64).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(px, K, dist, P=K).reshape(-1, 2)
    return float(np.max(np.linalg.norm(ideal - px.reshape(-1, 2), axis=1)))


def _xyz(v):
    return {"x": float(v[0]) + 0.0, "y": float(v[1]) + 0.0, "z": float(v[2]) + 0.0}   # + 0.0: no "-0.0"


def camera_adf(model, name=None, near=0.01, far=10.0, parent=None, T_parent_camera=None,
               rectified=False, publish_image=True, publish_depth=False, look_at_distance=1.0, namespace="cameras/",
               source=None):
    """The AMBF camera block that matches a calibrated camera.

    model: :class:`pipelines.io.CameraModel` (K, dist, width, height, R, P; OpenCV conventions).
    name: AMBF camera name (topics ``/ambf/env/cameras/<name>/...``); None: the model's name (the
    camera YAML's ``camera_name``). near, far: clipping planes
    (m, 0 < near < far). parent: AMBF body the camera is attached to (its pose is then relative to
    that body), or None for the world. T_parent_camera: OpenCV camera pose in the parent (4×4,
    metres; None = identity, e.g. when the plugin drives the camera). rectified: describe the
    rectified camera of a stereo pair (intrinsics from P, no distortion, frame rotated by R).
    publish_image / publish_depth: AMBF's publish flags (depth at the same resolution).
    look_at_distance: distance (m) of the ``look at`` point along the optical axis.
    source: label for the comment line (e.g. the camera file).

    The vertical field of view is 2·atan(h / (2 fy)) and the published resolution is the calibrated
    image size, so a point on the optical axis and the vertical scale match exactly; what AMBF
    cannot reproduce is listed in ``warnings``. Returns :class:`CameraAdf`. Raises PluginError on
    bad clipping planes, an empty name or a non-positive look-at distance.
    """
    name = model.name if name is None else name
    if name is None or not str(name).strip():
        raise PluginError("camera-adf: the camera name is empty (give --name, or set camera_name in the camera YAML)")
    if not (np.isfinite(near) and np.isfinite(far) and 0 < near < far):
        raise PluginError(f"camera-adf: clipping planes need 0 < near < far (m), got near={near}, far={far}")
    if not (np.isfinite(look_at_distance) and look_at_distance > 0):
        raise PluginError(f"camera-adf: look_at_distance must be > 0 m, got {look_at_distance}")
    T_cv = np.eye(4) if T_parent_camera is None else geometry.check_transform(T_parent_camera, name="T_parent_camera")
    if rectified:
        K, dist = model.P[:3, :3].copy(), np.zeros(0)
        T_cv = T_cv @ geometry.make_transform(model.R.T)    # p_cam = R^T p_rect
    else:
        K, dist = model.K, model.dist
    width, height = model.width, model.height
    fov = 2.0 * math.atan(height / (2.0 * K[1, 1]))
    T_ambf = ambf_camera_pose(T_cv)
    location = T_cv[:3, 3]
    block = {
        "namespace": namespace,
        "name": str(name),
        "location": _xyz(location),
        "look at": _xyz(location + look_at_distance * T_cv[:3, 2]),
        "up": _xyz(-T_cv[:3, 1]),
        "clipping plane": {"near": float(near), "far": float(far)},
        "field view angle": fov,
        "publish image": bool(publish_image),
        "publish image interval": 1,
        "publish image resolution": {"width": width, "height": height},
        "publish depth": bool(publish_depth),
        "publish depth interval": 1,
        "publish depth resolution": {"width": width, "height": height},
    }
    if parent:
        block["parent"] = str(parent)
    dist_px = _max_distortion_px(K, dist, width, height)
    adf = CameraAdf(block, fov, T_ambf, dist_px, _model_warnings(K, dist, width, height, dist_px))
    adf.text = _adf_text(adf, source or model.name)
    return adf


def _scalar(v):
    """A YAML scalar: strings plain where YAML reads them back unchanged, else double-quoted (a JSON
    string is valid YAML); floats at full precision."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        import yaml
        plain = re.fullmatch(r"[A-Za-z_/][A-Za-z0-9_ ./-]*", v) and not v.endswith(" ")
        return v if plain and yaml.safe_load(v) == v else json.dumps(v)
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _value_text(v):
    """A block value in AMBF's own layout: flow maps for vectors, plain scalars otherwise."""
    if isinstance(v, dict):
        return "{" + ", ".join(f"{kk}: {_scalar(vv)}" for kk, vv in v.items()) + "}"
    return _scalar(v)


def _block_lines(block, indent="  "):
    return [f"{_scalar(block['name'])}:"] + [f"{indent}{k}: {_value_text(v)}" for k, v in block.items()]


def _header_lines(adf, source):
    b = adf.block
    lines = [f"# AMBF camera {b['name']!r} matching the calibrated camera {source} (ambfpp plugin camera-adf)",
             f"# vertical field of view {adf.fov_rad:.6f} rad ({math.degrees(adf.fov_rad):.3f} deg), "
             f"{b['publish image resolution']['width']}x{b['publish image resolution']['height']} px"]
    return lines + [f"# WARNING: {w}" for w in adf.warnings]


def _adf_text(adf, source, others=()):
    """A complete ADF file holding one camera (and ``others``, (CameraAdf, source) pairs), in AMBF's
    own layout (flow maps for vectors)."""
    cams = [(adf, source), *others]
    lines = []
    for a, src in cams:
        lines += _header_lines(a, src)
    lines += ["# AMBF camera axes: x back (away from 'look at'), y image right, z image up; "
              "OpenCV camera = AMBF camera @ [[0,0,-1],[1,0,0],[0,-1,0]]",
              "bodies: []", "joints: []", f"cameras: [{', '.join(_scalar(a.block['name']) for a, _ in cams)}]",
              "namespace: /ambf/env/"]
    for a, _ in cams:
        lines += [""] + _block_lines(a.block)
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- stereo
def is_stereo_yaml(path) -> bool:
    """True for a stereo calibration YAML (:func:`pipelines.io.read_stereo_yaml`: top-level ``P1``
    and ``P2``, no ``camera_matrix``), False for a ROS camera_calibration YAML."""
    text = Path(path).read_text(errors="replace")
    return (re.search(r"(?m)^P1\s*:", text) is not None and re.search(r"(?m)^P2\s*:", text) is not None
            and re.search(r"(?m)^camera_matrix\s*:", text) is None)


def stereo_camera_adfs(stereo, names=None, T_parent_left=None, source="stereo.yaml", **kwargs) -> list:
    """The two AMBF cameras of a calibrated stereo pair: its *rectified* cameras, which are ideal
    pinholes AMBF reproduces exactly (intrinsics from P1 / P2, no distortion).

    stereo: a stereo YAML as :func:`pipelines.io.read_stereo_yaml` returns it (R1, R2, P1, P2,
    T_right_left, image_width, image_height, baseline_m in metres; optional left_camera /
    right_camera names). names: (left, right) AMBF camera names (default the file's
    left_camera / right_camera). T_parent_left: OpenCV pose (4×4, m) of the physical left camera
    in the parent (None: identity); the right camera sits at ``T_parent_left · T_left_right``, so
    the two blocks are ``baseline_m`` apart (rectified frames: ``p_rect = R1 p_left``, ``R2 p_right``).
    kwargs: as :func:`camera_adf` (near, far, parent, publish_depth, ...). Returns [left, right]
    :class:`CameraAdf`. Raises PluginError when a name is missing.
    """
    from pipelines.io import CameraModel
    names = list(names) if names else [stereo.get("left_camera"), stereo.get("right_camera")]
    for n, key in zip(names, ("left_camera", "right_camera")):
        if not n or not str(n).strip():
            raise PluginError(f"camera-adf: {source}: {key}: no camera name in the stereo YAML (give --names LEFT RIGHT)")
    if str(names[0]) == str(names[1]):
        raise PluginError(f"camera-adf: {source}: the two cameras need different names, got {names[0]!r} twice")
    T_left = np.eye(4) if T_parent_left is None else geometry.check_transform(T_parent_left, name="T_parent_camera")
    T_right = T_left @ geometry.invert_transform(geometry.check_transform(stereo["T_right_left"], name="T_right_left"))
    w, h = int(stereo["image_width"]), int(stereo["image_height"])
    out = []
    for name, R, P, T in ((names[0], stereo["R1"], stereo["P1"], T_left), (names[1], stereo["R2"], stereo["P2"], T_right)):
        model = CameraModel(K=np.asarray(P)[:3, :3], dist=np.zeros(5), width=w, height=h, name=str(name), R=R, P=P)
        out.append(camera_adf(model, name=str(name), T_parent_camera=T, rectified=True, source=source, **kwargs))
    return out


# --------------------------------------------------------------------------- updating an ADF in place
#: keys --into always rewrites in an existing camera block (what the calibration says)
CALIBRATED_KEYS = ("field view angle", "publish image resolution", "publish depth resolution")
#: keys --into rewrites only when asked (--pose: the pose; --near/--far; --parent)
POSE_KEYS = ("location", "look at", "up")
_TOP_KEY = re.compile(r"""^(?:"((?:[^"\\]|\\.)*)"|'([^']*)'|([^\s#'"][^:#]*?))\s*:(?:\s|$)""")


def _top_level_key(line):
    """The key of a top-level (column 0) mapping line, else None."""
    if not line or line[0] in " \t#-":
        return None
    m = _TOP_KEY.match(line)
    if not m:
        return None
    if m.group(1) is not None:
        return json.loads(f'"{m.group(1)}"')
    return m.group(2) if m.group(2) is not None else m.group(3).rstrip()


def _split_comment(rest):
    """(value text, trailing comment including its leading spaces) of what follows ``key:``."""
    m = re.search(r"\s+#.*$", rest)
    return (rest[:m.start()], rest[m.start():]) if m else (rest, "")


def _edit_block(lines, start, end, updates, where):
    """Rewrite keys of the camera block lines[start+1:end] in place; returns the new lines of the block
    (header included). updates: {key: value}; a key not in the block is appended to it."""
    body = lines[start + 1:end]
    indent = next((ln[:len(ln) - len(ln.lstrip())] for ln in body if ln.strip() and not ln.lstrip().startswith("#")),
                  None)
    if indent is None or not indent:
        raise PluginError(f"camera-adf: {where}: the block is not an indented mapping; cannot update it in place")
    out, i, done = [lines[start]], 0, set()
    key_re = re.compile(rf"^{re.escape(indent)}([^\s#][^:#]*?)\s*:(.*)$")
    while i < len(body):
        ln = body[i]
        m = key_re.match(ln)
        if m and m.group(1) in updates and m.group(1) not in done:
            key = m.group(1)
            value, comment = _split_comment(m.group(2))
            out.append(f"{indent}{key}: {_value_text(updates[key])}{comment}")
            done.add(key)
            i += 1
            if not value.strip():              # a block-style value: drop its more-indented lines
                while i < len(body) and body[i].strip() and len(body[i]) - len(body[i].lstrip()) > len(indent):
                    i += 1
            continue
        out.append(ln)
        i += 1
    # keys the block did not have: after its last content line
    last = max((k for k, ln in enumerate(out) if ln.strip() and not ln.lstrip().startswith("#")), default=0)
    extra = [f"{indent}{k}: {_value_text(v)}" for k, v in updates.items() if k not in done]
    return out[:last + 1] + extra + out[last + 1:]


def _set_cameras_list(lines, names, where):
    """Add ``names`` to the top-level ``cameras`` list (flow or block style); returns the new lines."""
    idx = next((k for k, ln in enumerate(lines) if _top_level_key(ln) == "cameras"), None)
    if idx is None:
        first = next((k for k, ln in enumerate(lines) if _top_level_key(ln) is not None), len(lines))
        return lines[:first] + [f"cameras: [{', '.join(_scalar(n) for n in names)}]"] + lines[first:]
    value, comment = _split_comment(lines[idx].split(":", 1)[1])
    value = value.strip()
    if value.startswith("["):
        import yaml
        have = yaml.safe_load(value) or []
        new = list(have) + [n for n in names if n not in have]
        lines[idx] = f"cameras: [{', '.join(_scalar(str(n)) for n in new)}]{comment}"
        return lines
    if value:
        raise PluginError(f"camera-adf: {where}: 'cameras' is neither a flow list nor a block list")
    k = idx + 1                                # the list's lines: items, comments, blanks until the next key
    while k < len(lines) and _top_level_key(lines[k]) is None and not lines[k].startswith("#"):
        k += 1
    items = [j for j in range(idx + 1, k) if lines[j].lstrip().startswith("- ")]
    if not items:
        raise PluginError(f"camera-adf: {where}: 'cameras' is empty in block style; write it as cameras: []")
    first = lines[items[0]]
    item_indent = first[:len(first) - len(first.lstrip())]
    import yaml
    have = yaml.safe_load("\n".join(lines[idx:k])).get("cameras") or []
    last_item = items[-1]
    add = [f"{item_indent}- {_scalar(n)}" for n in names if n not in have]
    return lines[:last_item + 1] + add + lines[last_item + 1:]


def update_adf_text(text, adfs, where="ADF", set_pose=False, set_clipping=False, set_parent=False) -> str:
    """An ADF (YAML text) with the blocks of ``adfs`` (:class:`CameraAdf`) updated or added; every
    other line — comments, other blocks, key order — is kept as it was.

    An existing block (the top-level key equal to the camera name) gets :data:`CALIBRATED_KEYS`
    from the calibration, and :data:`POSE_KEYS` / ``clipping plane`` / ``parent`` only when
    ``set_pose`` / ``set_clipping`` / ``set_parent``; its other keys (``publish image``, ``monitor``,
    ...) stay. A missing block is appended whole and its name added to ``cameras``. The result is
    parsed back and checked: the other top-level keys hold what they held, and each camera block
    the values written. Raises PluginError (naming ``where``) when the file cannot be edited so.
    """
    import yaml
    try:
        before = yaml.safe_load(text) or {}
    except yaml.YAMLError as e:
        raise PluginError(f"camera-adf: {where}: not YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(before, dict):
        raise PluginError(f"camera-adf: {where}: expected an ADF mapping, got {type(before).__name__}")
    lines = text.splitlines()
    expected = {}
    added = []
    for adf in adfs:
        name = adf.block["name"]
        starts = [k for k, ln in enumerate(lines) if _top_level_key(ln) == name]
        if not starts:
            added.append(adf)
            expected[name] = dict(adf.block)
            continue
        if not isinstance(before.get(name), dict):
            raise PluginError(f"camera-adf: {where}: {name}: expected a camera mapping")
        start = starts[0]
        end = next((k for k in range(start + 1, len(lines)) if _top_level_key(lines[k]) is not None), len(lines))
        while end - 1 > start and (not lines[end - 1].strip() or lines[end - 1].startswith("#")):
            end -= 1                           # blank lines and column-0 comments belong to the next block
        keys = list(CALIBRATED_KEYS) + (list(POSE_KEYS) if set_pose else []) \
            + (["clipping plane"] if set_clipping else []) + (["parent"] if set_parent and "parent" in adf.block else [])
        updates = {k: adf.block[k] for k in keys if k in adf.block}
        lines[start:end] = _edit_block(lines, start, end, updates, f"{where}: {name}")
        expected[name] = dict(before[name], **updates)
    if added:
        lines = _set_cameras_list(lines, [a.block["name"] for a in added], where)
        for adf in added:
            lines += [""] + _block_lines(adf.block)
    out = "\n".join(lines) + "\n"
    after = yaml.safe_load(out)
    for k, v in before.items():
        if k != "cameras" and k not in expected and after.get(k) != v:
            raise PluginError(f"camera-adf: {where}: updating would change {k!r}; nothing written")
    for name, block in expected.items():
        if after.get(name) != block:
            raise PluginError(f"camera-adf: {where}: {name}: the block could not be updated in place; nothing written")
    cams = after.get("cameras") or []
    if not all(n in cams for n in expected):
        raise PluginError(f"camera-adf: {where}: cameras: could not add {sorted(set(expected) - set(cams))}")
    return out


def camera_adf_files(camera_yaml, out_path=None, name=None, near=None, far=None, parent=None,
                     pose=None, rectified=False, publish_depth=False, into=None, names=None) -> str:
    """Read a calibrated camera — a ROS camera_calibration YAML, or a stereo YAML (both cameras) —
    and write or update the matching AMBF camera ADF.

    camera_yaml: camera file (:func:`pipelines.io.read_camera_yaml`) or stereo file
    (:func:`pipelines.io.read_stereo_yaml`, told apart by :func:`is_stereo_yaml`). out_path: a new
    ADF YAML to write (None: write nothing). into: an existing ADF (e.g. the world file) whose
    camera block(s) are updated in place, or added (:func:`update_adf_text`; atomic). name: AMBF
    camera name (None: the YAML's ``camera_name``); names: (left, right) for a stereo YAML (None:
    its ``left_camera`` / ``right_camera``). pose: transform YAML
    (:func:`pipelines.io.read_transform_yaml`, rigid) with the OpenCV camera pose in the parent,
    ``T_parent_camera`` (the left camera's for a stereo YAML); None = identity (and, with
    ``into``, the block's pose is left as it is). near, far: clipping planes in m (None: 0.01 and
    10; with ``into`` None leaves the block's). Other arguments as :func:`camera_adf`.

    Returns the text to print: the ADF itself when neither ``out_path`` nor ``into`` is given,
    otherwise summary lines; the warnings follow either way.
    """
    from pipelines.io import atomic_write, read_camera_yaml, read_stereo_yaml, read_transform_yaml
    T = None
    if pose is not None:
        rec = read_transform_yaml(pose)
        if rec.transform_type != "rigid":
            raise PluginError(f"camera-adf: {pose}: the camera pose must be rigid, got a {rec.transform_type} transform")
        T = rec.matrix
    opts = dict(near=0.01 if near is None else near, far=10.0 if far is None else far, parent=parent,
                publish_depth=publish_depth)
    source = Path(camera_yaml).name
    if is_stereo_yaml(camera_yaml):
        stereo = read_stereo_yaml(camera_yaml)
        adfs = stereo_camera_adfs(stereo, names=names, T_parent_left=T, source=source, **opts)
        baseline = f", baseline {float(stereo['baseline_m']):.6g} m"
    else:
        model = read_camera_yaml(camera_yaml)
        adfs = [camera_adf(model, name=name, T_parent_camera=T, rectified=rectified, source=source, **opts)]
        baseline = ""
    text = _adf_text(adfs[0], source, [(a, source) for a in adfs[1:]])
    lines = []
    if out_path is not None:
        atomic_write(out_path, text)
        lines.append(f"wrote {out_path}")
    if into is not None:
        from pipelines.io import load_yaml, read_text
        load_yaml(into, "an AMBF ADF (YAML)")          # binary, nested, duplicate keys, alias bombs: one line
        updated = update_adf_text(read_text(into, "an AMBF ADF (YAML)"), adfs, where=str(into),
                                  set_pose=pose is not None, set_clipping=near is not None or far is not None,
                                  set_parent=parent is not None)
        atomic_write(into, updated)
        lines.append(f"updated {into}")
    if not lines:
        return text.rstrip("\n")
    res = adfs[0].block["publish image resolution"]
    cams = " and ".join(repr(a.block["name"]) for a in adfs)
    lines[-1] += (f": AMBF camera{'s' if len(adfs) > 1 else ''} {cams}, {res['width']}x{res['height']} px, vertical "
                  f"field of view {adfs[0].fov_rad:.6f} rad ({math.degrees(adfs[0].fov_rad):.3f} deg)" + baseline
                  + (f", parent {parent}" if parent else ""))
    lines += [f"warning: {a.block['name']}: {w}" if len(adfs) > 1 else f"warning: {w}" for a in adfs for w in a.warnings]
    return "\n".join(lines)
