"""A recorded session, as the label renderer and the packager read it: cameras with their
frames, the objects with their meshes, and each object's pose in each camera per frame.

``session.yaml`` (paths relative to its folder)::

    name: drilling_01                  # free text, stored in the training set
    cameras:
      left:                            # camera key: used in file and dataset names
        camera: calib/left.yaml        # camera YAML (ROS camera_calibration)
        frames: left/frames.csv        # file,frame_time (as `ambfpp video deinterlace` writes)
        rectified: false               # optional: frames are rectified (use P, no distortion)
      right: {camera: calib/right.yaml, frames: right/frames.csv}
    stereo: calib/stereo.yaml          # optional, the stereo YAML of `ambfpp calibrate stereo`
    objects:
      drill:
        mesh: meshes/drill.stl         # STL / PLY / OBJ
        units: mm                      # units of the mesh file: m or mm
        id: 1                          # mask id, 1…65535 (0 is background); unique
        keypoints: {tip: [0, 0, 0.125]}   # optional, in the mesh frame, metres
      phantom: {mesh: meshes/phantom.ply, units: mm, id: 2}
    poses:                             # per camera, per object: TUM of T_cam_obj at the frame times
      left: {drill: poses/left_drill.tum, phantom: poses/left_phantom.tum}
      right: {drill: poses/right_drill.tum, phantom: poses/right_phantom.tum}

A frame's pose is the TUM line whose time equals the frame time (within 1 µs: ``sync pair``
writes poses at the frame times); a frame with no pose for an object has that object absent.
Errors name the file and the key.
"""

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import FileFormatError
from .io import UNIT_SCALE, read_camera_yaml, read_tum, read_yaml_mapping

TOP_KEYS = {"name", "cameras", "stereo", "objects", "poses"}
CAMERA_KEYS = {"camera", "frames", "rectified"}
OBJECT_KEYS = {"mesh", "units", "id", "keypoints"}
#: a pose matches a frame when their times differ by at most this (s)
TIME_TOLERANCE_S = 1e-6


@dataclass
class SessionObject:
    """An object: name, mesh path, mesh units scale to metres, mask id, keypoints (name → (3,) m)."""

    name: str
    mesh: Path
    scale: float
    id: int
    keypoints: dict = field(default_factory=dict)


@dataclass
class SessionCamera:
    """A camera: key, :class:`pipelines.io.CameraModel`, frame files and times (F,), whether
    the frames are rectified, and per object the poses T_cam_obj (F, 4, 4), NaN where absent."""

    key: str
    model: object
    files: list
    times: np.ndarray
    rectified: bool
    poses: dict

    def __len__(self):
        return len(self.files)


@dataclass
class Session:
    """A whole session: ``name``, ``cameras`` (key → :class:`SessionCamera`), ``objects`` (name →
    :class:`SessionObject`, in id order), the stereo YAML dict or None, the folder and a hash."""

    name: str
    root: Path
    cameras: dict
    objects: dict
    stereo: dict = None
    hash: str = ""


def _path(path, root, where, value):
    if not isinstance(value, str) or not value:
        raise FileFormatError(path, None, f"{where}: expected a file path, got {value!r}")
    p = (root / value).resolve()
    if not p.exists():
        raise FileFormatError(path, None, f"{where}: no such file '{value}'")
    return p


def _unknown(path, doc, allowed, where):
    if not isinstance(doc, dict):
        raise FileFormatError(path, None, f"{where}: expected a mapping, got {type(doc).__name__}")
    extra = sorted(set(doc) - allowed)
    if extra:
        raise FileFormatError(path, None, f"{where}: unknown key(s) {', '.join(extra)} "
                              f"(expected {', '.join(sorted(allowed))})")


def _file_hash(h, p):
    h.update(str(p.name).encode())
    h.update(p.read_bytes())


def _read_object(path, root, name, od, ids, h):
    """One ``objects.<name>`` entry (ids: the ids taken so far; h: the session hash to extend)."""
    where = f"objects.{name}"
    if not isinstance(od, dict):
        raise FileFormatError(path, None, f"{where}: expected a mapping with mesh, units, id")
    _unknown(path, od, OBJECT_KEYS, where)
    mesh = _path(path, root, f"{where}.mesh", od.get("mesh"))
    units = od.get("units", "m")
    if units not in UNIT_SCALE:
        raise FileFormatError(path, None, f"{where}.units: expected one of {sorted(UNIT_SCALE)}, got {units!r}")
    oid = od.get("id")
    if not isinstance(oid, int) or isinstance(oid, bool) or not 1 <= oid <= 65535 or oid in ids:
        raise FileFormatError(path, None, f"{where}.id: expected a unique integer 1…65535, got {oid!r}")
    kps = {}
    for kname, v in (od.get("keypoints") or {}).items():
        a = np.asarray(v, dtype=np.float64) if isinstance(v, (list, tuple)) else np.array([])
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise FileFormatError(path, None, f"{where}.keypoints.{kname}: expected [x, y, z] in metres")
        kps[str(kname)] = a
    _file_hash(h, mesh)
    return SessionObject(name, mesh, UNIT_SCALE[units], oid, kps)


def _read_camera(path, root, key, cd, pose_doc, objects, h):
    """One ``cameras.<key>`` entry with its ``poses.<key>`` mapping (h: the session hash to extend)."""
    from .sync.streams import poses_at_frames
    from .video.sources import read_frames_csv
    where = f"cameras.{key}"
    if not isinstance(cd, dict):
        raise FileFormatError(path, None, f"{where}: expected a mapping with camera, frames")
    _unknown(path, cd, CAMERA_KEYS, where)
    cam_file = _path(path, root, f"{where}.camera", cd.get("camera"))
    frames_file = _path(path, root, f"{where}.frames", cd.get("frames"))
    model = read_camera_yaml(cam_file)
    files, times = read_frames_csv(frames_file)
    _file_hash(h, cam_file)
    _file_hash(h, frames_file)
    if not isinstance(pose_doc, dict):
        raise FileFormatError(path, None, f"poses.{key}: expected a mapping object → TUM file")
    _unknown(path, pose_doc, set(objects), f"poses.{key}")
    poses = {}
    for name in objects:
        if name in pose_doc:
            tum = _path(path, root, f"poses.{key}.{name}", pose_doc[name])
            _file_hash(h, tum)
            traj = read_tum(tum)
            poses[name] = poses_at_frames(times, traj.times, traj.T, TIME_TOLERANCE_S)
        else:
            poses[name] = np.full((len(times), 4, 4), np.nan)
    return SessionCamera(key, model, files, times, bool(cd.get("rectified", False)), poses)


def read_session(path):
    """Read and check ``session.yaml`` (format in the module docstring); returns a :class:`Session`.
    Frame images are not opened here; the hash covers the YAML, calibrations, meshes, frame
    lists and poses (not the images)."""
    path = Path(path)
    if path.is_dir():
        path = path / "session.yaml"
    root = path.parent
    doc = read_yaml_mapping(path, "keys cameras, objects, poses")
    _unknown(path, doc, TOP_KEYS, "session")
    for key in ("cameras", "objects", "poses"):
        if not isinstance(doc.get(key), dict) or not doc[key]:
            raise FileFormatError(path, None, f"{key}: expected a non-empty mapping")
    h = hashlib.sha256(path.read_bytes())
    objects, ids = {}, set()
    for name, od in doc["objects"].items():
        obj = _read_object(path, root, str(name), od, ids, h)
        ids.add(obj.id)
        objects[obj.name] = obj
    objects = dict(sorted(objects.items(), key=lambda kv: kv[1].id))
    cameras = {str(key): _read_camera(path, root, str(key), cd, doc["poses"].get(key), objects, h)
               for key, cd in doc["cameras"].items()}
    _unknown(path, doc["poses"], set(cameras), "poses")
    stereo = None
    if doc.get("stereo"):
        from .camera.report import read_stereo_yaml
        sp = _path(path, root, "stereo", doc["stereo"])
        _file_hash(h, sp)
        stereo = read_stereo_yaml(sp)
    return Session(str(doc.get("name", root.name)), root, cameras, objects, stereo, h.hexdigest())
