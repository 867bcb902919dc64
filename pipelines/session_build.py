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

``static: true`` is for a microscope on a stand: averaging its N marker samples divides the
tracker's rotation noise, which a 250 mm working distance turns into the largest translation
error at the objects, by √N (``analyze chain`` shows the shares).
"""

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from . import geometry
from .errors import FileFormatError
from .io import atomic_write, read_camera_yaml, read_transform_yaml, read_yaml_mapping, write_tum
from .session import _path, _unknown

TOP_KEYS = {"name", "offset_s", "max_gap_s", "rig", "cameras", "stereo", "objects"}
RIG_KEYS = {"marker", "hand_eye", "static"}
CAMERA_KEYS = {"camera", "frames", "T_rig_camera", "rectified"}
OBJECT_KEYS = {"mesh", "units", "id", "keypoints", "marker", "marker_to_object", "fixed"}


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


def _need(spec_path, doc, key, where):
    if key not in doc:
        raise FileFormatError(spec_path, None, f"{where}: missing key '{key}'")
    return doc[key]


def mean_pose(T):
    """Mean of rigid transforms (N, 4, 4): arithmetic mean translation and the quaternion mean
    rotation (:func:`pipelines.geometry.average_quaternions`, Markley et al. 2007). Returns
    (T_mean (4, 4), max translation deviation m, max rotation deviation rad)."""
    T = np.asarray(T, dtype=np.float64)
    t, q = geometry.transform_to_pose(T)
    T_mean = geometry.pose_to_transform(t.mean(axis=0), geometry.average_quaternions(q))
    dt, dr = geometry.pose_error(T, T_mean)
    return T_mean, float(dt.max()), float(dr.max())


def _poses_at(track_path, frame_times, offset_s, max_gap_s):
    """(ok (F,) bool, T (F, 4, 4) NaN where not ok) of a tracker TUM at frame times + offset."""
    from .sync import pair_frames
    from .sync.streams import read_tracker_tum
    tr = read_tracker_tum(track_path)
    paired = pair_frames(frame_times, tr.times, tr.T, offset_s, max_gap_s=max_gap_s)
    out = np.full((len(frame_times), 4, 4), np.nan)
    out[paired.ok] = paired.T
    return paired.ok, out


def build_session(spec_path, out_dir):
    """Write ``out_dir/session.yaml`` and ``out_dir/poses/<camera>_<object>.tum`` from a spec
    (format in the module docstring). Returns :class:`BuiltSession`. Raises FileFormatError
    naming the spec file and key on a bad spec, and the underlying file's error on a bad input.
    """
    from .sync.streams import read_frame_times, read_tracker_tum
    spec_path = Path(spec_path)
    root = spec_path.parent
    doc = read_yaml_mapping(spec_path, "a session spec")
    _unknown(spec_path, doc, TOP_KEYS, "spec")
    offset = _need(spec_path, doc, "offset_s", "spec")
    if not isinstance(offset, (int, float)) or isinstance(offset, bool) or not np.isfinite(offset):
        raise FileFormatError(spec_path, None, f"offset_s: expected a number of seconds, got {offset!r}")
    max_gap = doc.get("max_gap_s")
    rig = _need(spec_path, doc, "rig", "spec")
    _unknown(spec_path, rig, RIG_KEYS, "rig")
    rig_track = _path(spec_path, root, "rig.marker", _need(spec_path, rig, "marker", "rig"))
    X = read_transform_yaml(_path(spec_path, root, "rig.hand_eye", _need(spec_path, rig, "hand_eye", "rig"))).matrix
    cams = _need(spec_path, doc, "cameras", "spec")
    objs = _need(spec_path, doc, "objects", "spec")
    if not isinstance(cams, dict) or not cams or not isinstance(objs, dict) or not objs:
        raise FileFormatError(spec_path, None, "cameras and objects: expected non-empty mappings")
    out = Path(out_dir)
    rel = (lambda p: os.path.relpath(p, out.resolve()))
    static_spread, notes = None, []
    T_rig_static = None
    if rig.get("static", False):
        tr = read_tracker_tum(rig_track)
        vis = tr.times != 0
        T_rig_static, dt, dr = mean_pose(tr.T[vis])
        static_spread = (dt, dr)
        if dt > 1e-3 or dr > np.radians(0.5):
            notes.append(f"rig.static: the marker moved by up to {dt * 1e3:.2f} mm / {np.degrees(dr):.2f}° — "
                         "is it really static?")
    obj_links = {}
    for name, od in objs.items():
        where = f"objects.{name}"
        _unknown(spec_path, od, OBJECT_KEYS, where)
        if ("marker" in od) == ("fixed" in od):
            raise FileFormatError(spec_path, None, f"{where}: give either 'marker' (+ 'marker_to_object') or 'fixed'")
        if "fixed" in od:
            obj_links[name] = (None, read_transform_yaml(_path(spec_path, root, f"{where}.fixed", od["fixed"])).matrix)
        else:
            m2o = od.get("marker_to_object")
            M = np.eye(4) if m2o is None else read_transform_yaml(_path(spec_path, root, f"{where}.marker_to_object", m2o)).matrix
            obj_links[name] = (_path(spec_path, root, f"{where}.marker", od["marker"]), M)
    session = {"name": str(doc.get("name", spec_path.stem)), "cameras": {}, "objects": {}, "poses": {}}
    if doc.get("stereo"):
        session["stereo"] = rel(_path(spec_path, root, "stereo", doc["stereo"]))
    for name, od in objs.items():
        entry = {"mesh": rel(_path(spec_path, root, f"objects.{name}.mesh", _need(spec_path, od, "mesh", f"objects.{name}"))),
                 "units": od.get("units", "m"), "id": _need(spec_path, od, "id", f"objects.{name}")}
        if od.get("keypoints"):
            entry["keypoints"] = od["keypoints"]
        session["objects"][name] = entry
    counts, n_frames = {}, {}
    for cam, cd in cams.items():
        where = f"cameras.{cam}"
        _unknown(spec_path, cd, CAMERA_KEYS, where)
        cam_yaml = _path(spec_path, root, f"{where}.camera", _need(spec_path, cd, "camera", where))
        read_camera_yaml(cam_yaml)                                   # fail here, not in render
        frames_csv = _path(spec_path, root, f"{where}.frames", _need(spec_path, cd, "frames", where))
        T_rig_cam = (np.eye(4) if cd.get("T_rig_camera") is None else
                     read_transform_yaml(_path(spec_path, root, f"{where}.T_rig_camera", cd["T_rig_camera"])).matrix)
        times = read_frame_times(frames_csv).times
        n_frames[cam] = len(times)
        if T_rig_static is not None:
            ok_rig, T_rig = np.ones(len(times), bool), np.broadcast_to(T_rig_static, (len(times), 4, 4))
        else:
            ok_rig, T_rig = _poses_at(rig_track, times, offset, max_gap)
        T_cam_tracker = np.full((len(times), 4, 4), np.nan)
        T_cam_tracker[ok_rig] = geometry.invert_transform(T_rig[ok_rig] @ X @ T_rig_cam)
        session["cameras"][cam] = {"camera": rel(cam_yaml), "frames": rel(frames_csv),
                                   "rectified": bool(cd.get("rectified", False))}
        session["poses"][cam] = {}
        for name, (track, M) in obj_links.items():
            if track is None:
                ok, T_obj = ok_rig, np.broadcast_to(M, (len(times), 4, 4))
            else:
                ok_o, T_marker = _poses_at(track, times, offset, max_gap)
                ok = ok_rig & ok_o
                T_obj = T_marker @ M
            T = T_cam_tracker[ok] @ T_obj[ok]
            path = write_tum(out / "poses" / f"{cam}_{name}.tum", times[ok], T,
                             comment=f"T_{cam}_{name} at the frame times of {frames_csv.name} (ambfpp session build)")
            session["poses"][cam][name] = rel(path)
            counts[(cam, name)] = int(ok.sum())
    path = atomic_write(out / "session.yaml", yaml.safe_dump(session, sort_keys=False))
    return BuiltSession(path, counts, n_frames, static_spread, notes)
