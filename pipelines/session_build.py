"""Build a session (``session.yaml`` + per-frame T_cam_obj) from tracker recordings and the
calibration results: the step between ``sync pair`` and ``render`` / ``package``.

For a frame stamped t (video clock) every tracked pose is taken at the tracker time
t + offset_s (``sync estimate``'s sign; slerp between the two neighbouring visible samples,
:func:`pipelines.sync.pair_frames`), and each object's pose in each camera is::

    T_cam_obj = (T_tracker_rigmarker · X · T_rig_cam)⁻¹ · T_tracker_objmarker · T_objmarker_obj

with X = T_rigmarker_rig the hand-eye result (``calibrate hand-eye``), T_rig_cam the camera's
pose in the rig's reference camera (identity for it; ``T_left_right.yaml`` of ``calibrate
stereo`` for the right one) and T_objmarker_obj the object's registration (``register
phantom``) or its CAD transform. An object may instead be fixed in the tracker frame
(``fixed: T_tracker_obj.yaml``). A frame where the rig marker or an object's marker cannot be
interpolated (hidden, a gap, outside the recording) has no pose for that object: the renderer
leaves it out of that frame.

Spec YAML (paths relative to its folder)::

    name: drilling_01
    offset_s: -0.0237                 # tracker time = frame time + offset_s (sync estimate)
    max_gap_s: 0.05                   # optional: largest tracker gap bridged (default 2.5 samples)
    rig:
      marker: tracker/Microscope.tum  # T_tracker_rigmarker (TUM, tracker clock; stamp 0 = hidden)
      hand_eye: calib/X.yaml          # X = T_rigmarker_rig (transform YAML)
      static: false                   # optional: the rig stood still: use its mean pose in every frame
    cameras:
      left:  {camera: calib/left.yaml, frames: video/left/frames.csv}
      right: {camera: calib/right.yaml, frames: video/right/frames.csv, T_rig_camera: calib/T_left_right.yaml}
    stereo: calib/stereo.yaml         # optional, copied into session.yaml
    objects:
      drill:
        mesh: meshes/drill.stl
        units: mm
        id: 1
        keypoints: {tip: [0, 0, 0.1]} # optional, metres, mesh frame
        marker: tracker/Drill.tum     # T_tracker_objmarker
        marker_to_object: cad/drill_marker_to_mesh.yaml   # T_objmarker_obj
      phantom: {mesh: ..., units: mm, id: 2, marker: tracker/Phantom.tum, marker_to_object: reg/T.yaml}
      table: {mesh: ..., id: 3, fixed: calib/T_tracker_table.yaml}

Camera keys and object names become file names (``poses/<camera>_<object>.tum``) and, through
session.yaml, mask folders and dataset groups: they must be plain names (letters, digits, ``_``,
``.``, ``-``; never a path). The spec is checked declaratively (:data:`BUILD_SPEC`, with
:mod:`pipelines.io.spec`) before anything is read or written.

``static: true`` is for a microscope on a stand: averaging its N marker samples divides the
tracker's rotation noise, which a 250 mm working distance turns into the largest translation
error at the objects, by √N (``analyze chain`` shows the shares).
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import geometry
from .errors import SyncError
from .io import UNIT_SCALE, read_camera_yaml, read_transform_yaml, visible_mask, write_session_yaml, write_tum
from .io.base import MAX_ABS_COORDINATE_M
from .io.spec import (Array, Bool, Choice, Integer, Key, MapOf, Mapping, Name, Number, SpecError, String, load_yaml,
                      resolve_file, spec_error)

_FILE = String(what="a file path", nonempty=True)
RIG_SPEC = Mapping({"marker": Key(_FILE, required=True, what="the rig marker's TUM"),
                    "hand_eye": Key(_FILE, required=True, what="the hand-eye transform YAML"),
                    "static": Key(Bool(), default=False)})
CAMERA_SPEC = Mapping({"camera": Key(_FILE, required=True), "frames": Key(_FILE, required=True),
                       "T_rig_camera": _FILE, "rectified": Key(Bool(), default=False)})
OBJECT_SPEC = Mapping({"mesh": Key(_FILE, required=True), "units": Key(Choice(*UNIT_SCALE), default="m"),
                       "id": Key(Integer(1, 65535), required=True, what="the mask id, 1…65535"),
                       "keypoints": Key(MapOf(Array((3,), limit=MAX_ABS_COORDINATE_M),
                                              key=String(what="a keypoint name", nonempty=True),
                                              what="a mapping name → [x, y, z] in metres"), default={}),
                       "marker": _FILE, "marker_to_object": _FILE, "fixed": _FILE})
#: the declarative spec of a session build spec (module docstring)
BUILD_SPEC = Mapping({"name": String(what="a session name"),
                      "offset_s": Key(Number(), required=True, what="tracker time = frame time + offset_s"),
                      "max_gap_s": Number(minimum=0.0),
                      "rig": Key(RIG_SPEC, required=True),
                      "cameras": Key(MapOf(CAMERA_SPEC, key=Name("camera key"), min_size=1,
                                           what="a mapping camera key → camera"), required=True),
                      "stereo": _FILE,
                      "objects": Key(MapOf(OBJECT_SPEC, key=Name("object name"), min_size=1,
                                           what="a mapping object name → object"), required=True)},
                     what="a session build spec")


@dataclass
class BuiltSession:
    """What :func:`build_session` wrote: ``path`` of session.yaml, per (camera, object) the
    number of frames with a pose (``counts``) out of ``n_frames`` per camera, the rig's static
    spread (max deviation from its mean, m and rad; None unless ``static``)."""

    path: Path
    counts: dict
    n_frames: dict
    static_spread: tuple = None
    notes: list = field(default_factory=list)

    def summary(self):
        lines = [f"session: {self.path}"]
        for (cam, obj), n in self.counts.items():
            lines.append(f"  {cam}/{obj}: {n} of {self.n_frames[cam]} frames with a pose")
        if self.static_spread is not None:
            lines.append(f"  static rig: mean marker pose used (samples within {self.static_spread[0] * 1e3:.3f} mm, "
                         f"{np.degrees(self.static_spread[1]):.3f}° of it)")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def _poses_at(track_path, frame_times, offset_s, max_gap_s, frames_path):
    """(ok (F,) bool, T (F, 4, 4) NaN where not ok) of a tracker TUM at frame times + offset.
    Raises SyncError naming the TUM when it pairs with no frame at all."""
    from .sync import pair_frames
    from .sync.streams import read_tracker_tum
    tr = read_tracker_tum(track_path)
    paired = pair_frames(frame_times, tr.times, tr.T, offset_s, max_gap_s=max_gap_s, name=str(track_path))
    if not paired.ok.any():
        vis = tr.times[tr.visible]
        raise SyncError(f"{track_path}: never pairs with a frame of {frames_path} (marker visible "
                        f"{vis[0]:.3f}…{vis[-1]:.3f} s; frame times + offset_s {frame_times[0] + offset_s:.3f}…"
                        f"{frame_times[-1] + offset_s:.3f} s; {paired.summary()}): check offset_s and that both "
                        "share a clock")
    out = np.full((len(frame_times), 4, 4), np.nan)
    out[paired.ok] = paired.T
    return paired.ok, out


def read_build_spec(spec_path):
    """Read and check a session build spec (:data:`BUILD_SPEC`; exactly one of ``marker`` and
    ``fixed`` per object; unique ids; every file present). Returns (checked spec, file) where
    ``file(key)`` is the resolved path a key names. Raises FileFormatError naming the spec file,
    the key and its line."""
    doc, lines = load_yaml(spec_path, "a session build spec", with_lines=True)
    try:
        doc = BUILD_SPEC.check(doc)
        ids = {}
        for name, od in doc["objects"].items():
            if ("marker" in od) == ("fixed" in od):
                raise SpecError(f"objects.{name}", "give either 'marker' (+ 'marker_to_object') or 'fixed'")
            if od["id"] in ids:
                raise SpecError(f"objects.{name}.id", f"expected a unique integer 1…65535, got {od['id']} "
                                                      f"(already the id of objects.{ids[od['id']]})")
            ids[od["id"]] = name
    except SpecError as e:
        raise spec_error(spec_path, e, lines) from None

    def file(key):
        node = doc
        for k in key.split("."):
            node = node[k]
        try:
            return resolve_file(spec_path, key, node)
        except SpecError as e:
            raise spec_error(spec_path, e, lines) from None
    return doc, file


def build_session(spec_path, out_dir):
    """Write ``out_dir/session.yaml`` and ``out_dir/poses/<camera>_<object>.tum`` from a spec
    (format in the module docstring). Returns :class:`BuiltSession`. Raises FileFormatError
    naming the spec file and key on a bad spec, and the underlying file's error on a bad input.
    """
    from .sync.streams import read_frame_times, read_tracker_tum
    spec_path = Path(spec_path)
    doc, file = read_build_spec(spec_path)
    offset, max_gap, rig, cams, objs = doc["offset_s"], doc.get("max_gap_s"), doc["rig"], doc["cameras"], doc["objects"]
    rig_track = file("rig.marker")
    X = read_transform_yaml(file("rig.hand_eye")).matrix
    out = Path(out_dir)
    static_spread, notes = None, []
    T_rig_static = None
    if rig["static"]:
        tr = read_tracker_tum(rig_track)
        vis = tr.visible
        if not vis.any():
            raise SyncError(f"{rig_track}: the rig marker is never visible (all {len(vis)} samples are stamped 0 = "
                            "hidden); rig.static needs at least one pose")
        T_rig_static, dt, dr = geometry.mean_pose(tr.T[vis])
        static_spread = (dt, dr)
        if dt > 1e-3 or dr > np.radians(0.5):
            notes.append(f"rig.static: the marker moved by up to {dt * 1e3:.2f} mm / {np.degrees(dr):.2f}° — "
                         "is it really static?")
    obj_links = {}
    for name, od in objs.items():
        where = f"objects.{name}"
        if "fixed" in od:
            obj_links[name] = (None, read_transform_yaml(file(f"{where}.fixed")).matrix)
        else:
            M = np.eye(4) if od.get("marker_to_object") is None else \
                read_transform_yaml(file(f"{where}.marker_to_object")).matrix
            obj_links[name] = (file(f"{where}.marker"), M)
    session = {"name": doc.get("name", spec_path.stem), "cameras": {}, "objects": {}, "poses": {}}
    if doc.get("stereo"):
        session["stereo"] = str(file("stereo"))
    for name, od in objs.items():
        entry = {"mesh": str(file(f"objects.{name}.mesh")), "units": od["units"], "id": od["id"]}
        if od["keypoints"]:
            entry["keypoints"] = od["keypoints"]
        session["objects"][name] = entry
    counts, n_frames, tracks = {}, {}, []
    for cam, cd in cams.items():
        where = f"cameras.{cam}"
        cam_yaml = file(f"{where}.camera")
        read_camera_yaml(cam_yaml)                                   # fail here, not in render
        frames_csv = file(f"{where}.frames")
        T_rig_cam = (np.eye(4) if cd.get("T_rig_camera") is None else
                     read_transform_yaml(file(f"{where}.T_rig_camera")).matrix)
        times = read_frame_times(frames_csv).times
        n_frames[cam] = len(times)
        if T_rig_static is not None:
            ok_rig, T_rig = np.ones(len(times), bool), np.broadcast_to(T_rig_static, (len(times), 4, 4))
        else:
            ok_rig, T_rig = _poses_at(rig_track, times, offset, max_gap, frames_csv)
        T_cam_tracker = np.full((len(times), 4, 4), np.nan)
        T_cam_tracker[ok_rig] = geometry.invert_transform(T_rig[ok_rig] @ X @ T_rig_cam)
        session["cameras"][cam] = {"camera": str(cam_yaml), "frames": str(frames_csv), "rectified": cd["rectified"]}
        for name, (track, M) in obj_links.items():
            if track is None:
                ok, T_obj = ok_rig, np.broadcast_to(M, (len(times), 4, 4))
            else:
                ok_o, T_marker = _poses_at(track, times, offset, max_gap, frames_csv)
                ok = ok_rig & ok_o
                T_obj = T_marker @ M
            if not visible_mask(times[ok]).all():
                raise SyncError(f"{frames_csv}: a frame at time 0 s would be written as a TUM pose stamped 0, which "
                                "means 'not visible'; give the frames times other than 0 (e.g. video deinterlace "
                                "--start-time)")
            tracks.append((cam, name, times[ok], T_cam_tracker[ok] @ T_obj[ok], frames_csv.name))
            counts[(cam, name)] = int(ok.sum())
    # everything is read and computed: only now is anything written
    for cam, name, t, T, frames_name in tracks:
        path = write_tum(out / "poses" / f"{cam}_{name}.tum", t, T,
                         comment=f"T_{cam}_{name} at the frame times of {frames_name} (ambfpp session build)")
        session["poses"].setdefault(cam, {})[name] = str(path.resolve())
    path = write_session_yaml(out / "session.yaml", session)
    return BuiltSession(path, counts, n_frames, static_spread, notes)
