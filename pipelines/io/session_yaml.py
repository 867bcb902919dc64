"""session.yaml: a recorded session, as the label renderer and the packager read it — cameras
with their frames, the objects with their meshes, and each object's pose in each camera per frame.

Layout (paths relative to the file's folder)::

    name: drilling_01                  # free text, stored in the training set
    cameras:
      left:                            # camera key: used in file and dataset names
        camera: calib/left.yaml        # camera YAML (ROS camera_calibration)
        frames: left/frames.csv        # file,frame_time (as `ambfpp video deinterlace` writes)
        rectified: false               # optional: frames are rectified (use P, no distortion)
      right: {camera: calib/right.yaml, frames: right/frames.csv}
    stereo: calib/stereo.yaml          # optional, the stereo YAML of `ambfpp calibrate stereo`
    objects:
      drill:                           # object name: used in file and dataset names
        mesh: meshes/drill.stl         # STL / PLY / OBJ
        units: mm                      # units of the mesh file: m or mm (default m)
        id: 1                          # mask id, 1…65535 (0 is background); unique
        keypoints: {tip: [0, 0, 0.125]}   # optional, in the mesh frame, metres
      phantom: {mesh: meshes/phantom.ply, units: mm, id: 2}
    poses:                             # per camera, per object: TUM of T_cam_obj at the frame times
      left: {drill: poses/left_drill.tum, phantom: poses/left_phantom.tum}
      right: {drill: poses/right_drill.tum, phantom: poses/right_phantom.tum}

Camera keys and object names become file and folder names (masks, dataset groups), so they must
be plain names (letters, digits, ``_``, ``.``, ``-``; never a path, never ``..``). A frame's pose
is the TUM line whose time equals the frame time (within :data:`TIME_TOLERANCE_S`: ``sync pair``
and ``session build`` write poses at the frame times); a frame with no pose for an object has
that object absent. Errors name the file, the key and its line.
"""

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from .base import MAX_ABS_COORDINATE_M, UNIT_SCALE, atomic_write, plain
from .camera_yaml import read_camera_yaml
from .frames import read_frames_csv
from .spec import (Array, Bool, Choice, Integer, Key, MapOf, Mapping, Name, SpecError, String, load_yaml,
                   resolve_file, spec_error)
from .stereo_yaml import read_stereo_yaml
from .tum import poses_at_times, read_tum

#: a pose matches a frame when their times differ by at most this (s)
TIME_TOLERANCE_S = 1e-6
_FILE = String(what="a file path", nonempty=True)
CAMERA_SPEC = Mapping({"camera": Key(_FILE, required=True), "frames": Key(_FILE, required=True),
                       "rectified": Key(Bool(), default=False)}, what="a mapping with camera, frames")
OBJECT_SPEC = Mapping({"mesh": Key(_FILE, required=True), "units": Key(Choice(*UNIT_SCALE), default="m"),
                       "id": Key(Integer(1, 65535), required=True, what="the mask id, 1…65535"),
                       "keypoints": Key(MapOf(Array((3,), limit=MAX_ABS_COORDINATE_M), key=String(what="a keypoint name",
                                                                                                   nonempty=True),
                                              what="a mapping name → [x, y, z] in metres"), default={})},
                      what="a mapping with mesh, units, id")
#: the declarative spec of session.yaml (names, types, ranges); file existence and cross-references
#: (unique ids, poses of known cameras and objects) are checked by :func:`read_session_yaml`
SESSION_SPEC = Mapping({
    "name": String(what="a session name"),
    "cameras": Key(MapOf(CAMERA_SPEC, key=Name("camera key"), min_size=1, what="a mapping camera key → camera"),
                   required=True, what="camera key → camera, frames"),
    "stereo": String(what="a file path"),
    "objects": Key(MapOf(OBJECT_SPEC, key=Name("object name"), min_size=1, what="a mapping object name → object"),
                   required=True, what="object name → mesh, units, id"),
    "poses": Key(MapOf(MapOf(_FILE, key=Name("object name"), what="a mapping object name → TUM file"),
                       key=Name("camera key"), min_size=1, what="a mapping camera key → poses"),
                 required=True, what="camera key → object name → TUM file"),
}, what="a session (keys cameras, objects, poses)")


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


def _cross_check(doc):
    """Unique ids; poses only for known cameras and objects. Raises SpecError."""
    ids = {}
    for name, od in doc["objects"].items():
        if od["id"] in ids:
            raise SpecError(f"objects.{name}.id", f"expected a unique integer 1…65535, got {od['id']} "
                                                  f"(already the id of objects.{ids[od['id']]})")
        ids[od["id"]] = name
    for key in doc["poses"]:
        if key not in doc["cameras"]:
            raise SpecError(f"poses.{key}", f"unknown camera (expected one of {', '.join(doc['cameras'])})")
    for key in doc["cameras"]:
        if key not in doc["poses"]:
            raise SpecError(f"poses.{key}", "missing: expected a mapping object → TUM file for this camera")
        for name in doc["poses"][key]:
            if name not in doc["objects"]:
                raise SpecError(f"poses.{key}.{name}", f"unknown object (expected one of {', '.join(doc['objects'])})")


def read_session_yaml(path):
    """Read and check the mapping of a session.yaml (layout in the module docstring) without
    opening the files it names. Returns (checked document, {key path: line}). Raises
    FileFormatError naming the file, the key and its line."""
    doc, lines = load_yaml(path, "a session (keys cameras, objects, poses)", with_lines=True)
    try:
        doc = SESSION_SPEC.check(doc)
        _cross_check(doc)
    except SpecError as e:
        raise spec_error(path, e, lines) from None
    return doc, lines


def read_session_doc(path) -> dict:
    """The checked mapping of a session.yaml (or of the session.yaml in folder ``path``) with every
    file it names — cameras' ``camera`` and ``frames``, objects' ``mesh``, ``poses``, ``stereo`` —
    made absolute against the file's folder: a copy to edit and write elsewhere with
    :func:`write_session_yaml` (which makes them relative to the new file)."""
    path = Path(path)
    if path.is_dir():
        path = path / "session.yaml"
    doc, _ = read_session_yaml(path)
    root = path.parent.resolve()

    def absolute(p):
        return p if os.path.isabs(p) else os.fspath((root / p).resolve())
    out = dict(doc)
    out["cameras"] = {k: {**c, "camera": absolute(c["camera"]), "frames": absolute(c["frames"])}
                      for k, c in doc["cameras"].items()}
    out["objects"] = {n: {**o, "mesh": absolute(o["mesh"])} for n, o in doc["objects"].items()}
    out["poses"] = {k: {n: absolute(p) for n, p in v.items()} for k, v in doc.get("poses", {}).items()}
    if doc.get("stereo"):
        out["stereo"] = absolute(doc["stereo"])
    return out


def _file_hash(h, p):
    h.update(str(p.name).encode())
    h.update(p.read_bytes())


def read_session(path):
    """Read and check ``session.yaml`` (or the folder holding it); returns a :class:`Session`.

    Every file named is opened and checked with its own reader (camera YAML, frames CSV, TUM,
    stereo YAML); mesh files are checked to exist (they are read by the renderer). Frame images
    are not opened here. The hash covers the YAML, calibrations, meshes, frame lists and poses
    (not the images). Raises FileFormatError naming the file and the key.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "session.yaml"
    root = path.parent
    doc, lines = read_session_yaml(path)

    def file(key, value):
        try:
            return resolve_file(path, key, value, root)
        except SpecError as e:
            raise spec_error(path, e, lines) from None

    h = hashlib.sha256(path.read_bytes())
    objects = {}
    for name, od in doc["objects"].items():
        mesh = file(f"objects.{name}.mesh", od["mesh"])
        kps = {str(k): v for k, v in od["keypoints"].items()}
        _file_hash(h, mesh)
        objects[name] = SessionObject(name, mesh, UNIT_SCALE[od["units"]], od["id"], kps)
    objects = dict(sorted(objects.items(), key=lambda kv: kv[1].id))
    cameras = {}
    for key, cd in doc["cameras"].items():
        cam_file = file(f"cameras.{key}.camera", cd["camera"])
        frames_file = file(f"cameras.{key}.frames", cd["frames"])
        model = read_camera_yaml(cam_file)
        files, times = read_frames_csv(frames_file)
        _file_hash(h, cam_file)
        _file_hash(h, frames_file)
        pose_doc, poses = doc["poses"][key], {}
        for name in objects:
            if name in pose_doc:
                tum = file(f"poses.{key}.{name}", pose_doc[name])
                _file_hash(h, tum)
                traj = read_tum(tum)
                poses[name] = poses_at_times(times, traj.times, traj.T, TIME_TOLERANCE_S)
            else:
                poses[name] = np.full((len(times), 4, 4), np.nan)
        cameras[key] = SessionCamera(key, model, files, times, cd["rectified"], poses)
    stereo = None
    if doc.get("stereo"):
        sp = file("stereo", doc["stereo"])
        _file_hash(h, sp)
        stereo = read_stereo_yaml(sp)
    return Session(str(doc.get("name", root.name)), root, cameras, objects, stereo, h.hexdigest())


def write_session_yaml(path, doc):
    """Write a session.yaml from ``doc``, a mapping in the layout of the module docstring (file
    paths as strings relative to ``path``'s folder, or absolute paths, which are written
    relative to it). The mapping is checked with the reader's spec first (plain names, unique
    ids, poses of known cameras and objects): what is written reads back. Raises
    FileFormatError naming ``path`` and the key (nothing written). Returns the path."""
    import yaml
    path = Path(path)
    base = path.parent.resolve()

    def rel(p):
        return os.path.relpath(p, base) if os.path.isabs(str(p)) else str(p)

    doc = plain(dict(doc))
    try:
        checked = SESSION_SPEC.check(doc)
        _cross_check(checked)
    except SpecError as e:
        raise FileFormatError(path, None, f"cannot write: {e}") from None
    out = {}
    if "name" in doc:
        out["name"] = doc["name"]
    out["cameras"] = {k: {"camera": rel(c["camera"]), "frames": rel(c["frames"]),
                          "rectified": bool(c.get("rectified", False))} for k, c in doc["cameras"].items()}
    out["objects"] = {}
    for name, o in doc["objects"].items():
        entry = {"mesh": rel(o["mesh"]), "units": o.get("units", "m"), "id": int(o["id"])}
        if o.get("keypoints"):
            entry["keypoints"] = {str(k): [float(x) for x in v] for k, v in o["keypoints"].items()}
        out["objects"][name] = entry
    out["poses"] = {k: {n: rel(p) for n, p in v.items()} for k, v in doc["poses"].items()}
    if doc.get("stereo"):
        out["stereo"] = rel(doc["stereo"])
    return atomic_write(path, yaml.safe_dump(out, sort_keys=False))
