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


def camera_adf(model, name="microscope_left", near=0.01, far=10.0, parent=None, T_parent_camera=None,
               rectified=False, publish_image=True, publish_depth=False, look_at_distance=1.0, namespace="cameras/",
               source=None):
    """The AMBF camera block that matches a calibrated camera.

    model: :class:`pipelines.io.CameraModel` (K, dist, width, height, R, P; OpenCV conventions).
    name: AMBF camera name (topics ``/ambf/env/cameras/<name>/...``). near, far: clipping planes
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
    if not str(name).strip():
        raise PluginError("camera-adf: the camera name is empty")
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


def _adf_text(adf, source):
    """A complete ADF file holding one camera, in AMBF's own layout (flow maps for vectors)."""
    b = adf.block
    key = b["name"]
    lines = [f"# AMBF camera {key!r} matching the calibrated camera {source} (ambfpp plugin camera-adf)",
             f"# vertical field of view {adf.fov_rad:.6f} rad ({math.degrees(adf.fov_rad):.3f} deg), "
             f"{b['publish image resolution']['width']}x{b['publish image resolution']['height']} px",
             "# AMBF camera axes: x back (away from 'look at'), y image right, z image up; "
             "OpenCV camera = AMBF camera @ [[0,0,-1],[1,0,0],[0,-1,0]]"]
    lines += [f"# WARNING: {w}" for w in adf.warnings]
    lines += ["bodies: []", "joints: []", f"cameras: [{_scalar(key)}]", "namespace: /ambf/env/", "",
              f"{_scalar(key)}:"]
    for k, v in b.items():
        if isinstance(v, dict):
            v = "{" + ", ".join(f"{kk}: {_scalar(vv)}" for kk, vv in v.items()) + "}"
        else:
            v = _scalar(v)
        lines.append(f"  {k}: {v}")
    return "\n".join(lines) + "\n"


def camera_adf_files(camera_yaml, out_path=None, name="microscope_left", near=0.01, far=10.0, parent=None,
                     pose=None, rectified=False, publish_depth=False):
    """Read a calibrated camera (ROS camera_calibration YAML) and write the matching AMBF camera ADF.

    camera_yaml: camera file (:func:`pipelines.io.read_camera_yaml`). out_path: ADF YAML to write
    (None: write nothing). pose: transform YAML (:func:`pipelines.io.read_transform_yaml`, rigid)
    with the OpenCV camera pose in the parent, ``T_parent_camera`` (e.g. the hand-eye result when
    the parent is the tracked microscope body); None = identity. Other arguments as
    :func:`camera_adf`.

    Returns the text to print: the ADF itself when ``out_path`` is None, otherwise a summary line;
    the warnings follow either way.
    """
    from pipelines.io import atomic_write, read_camera_yaml, read_transform_yaml
    model = read_camera_yaml(camera_yaml)
    T = None
    if pose is not None:
        rec = read_transform_yaml(pose)
        if rec.transform_type != "rigid":
            raise PluginError(f"camera-adf: {pose}: the camera pose must be rigid, got a {rec.transform_type} transform")
        T = rec.matrix
    adf = camera_adf(model, name=name, near=near, far=far, parent=parent, T_parent_camera=T, rectified=rectified,
                     publish_depth=publish_depth, source=Path(camera_yaml).name)
    if out_path is None:
        return adf.text.rstrip("\n")
    atomic_write(out_path, adf.text)
    res = adf.block["publish image resolution"]
    lines = [f"wrote {out_path}: AMBF camera {adf.block['name']!r}, {res['width']}x{res['height']} px, vertical field "
             f"of view {adf.fov_rad:.6f} rad ({math.degrees(adf.fov_rad):.3f} deg)"
             + (f", parent {parent}" if parent else "")]
    lines += [f"warning: {w}" for w in adf.warnings]
    return "\n".join(lines)
