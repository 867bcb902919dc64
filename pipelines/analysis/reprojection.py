"""Hand-eye evaluation by reprojection: the board corners, carried through the calibrated
chain, against where the camera saw them.

For frame i the chain gives the board in the camera frame::

    T_cam_board_i = X⁻¹ · T_tracker_marker_i⁻¹ · T_tracker_board

with X = T_marker_cam (the hand-eye result: the camera in the frame of the marker on the
camera body), T_tracker_marker_i the marker pose paired with the frame (``sync pair``), and
T_tracker_board the board's pose in the tracker frame (a tracked board, or a board registered
once). The corners are projected with the camera model (``cv2.projectPoints``, OpenCV axes)
and compared with the detected corners. An error of e px at a corner of depth Z is
e · Z / f millimetres in the board's plane (f = the mean of fx and fy): the size of the error
on the object.
"""

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import geometry
from ..errors import AnalysisError, FileFormatError


@dataclass
class ReprojectionResult:
    """Reprojection errors of one X over a sequence of frames.

    label: what X is (e.g. its file name). names: frame names. per_frame_px, per_frame_mm (F,):
    RMS corner error of each frame (NaN for frames with no detection or pose). errors_px,
    errors_mm: per-corner error magnitudes of all used frames, concatenated. predicted,
    detected: per frame (n_i, 2) px arrays or None.
    """

    label: str
    names: list
    per_frame_px: np.ndarray
    per_frame_mm: np.ndarray
    errors_px: np.ndarray
    errors_mm: np.ndarray
    predicted: list = field(repr=False)
    detected: list = field(repr=False)

    @property
    def n_frames(self):
        return int(np.isfinite(self.per_frame_px).sum())

    def stats(self):
        """RMS, median and 95th percentile of the corner errors, in px and mm."""
        out = {"frames": self.n_frames, "corners": int(self.errors_px.size)}
        for unit, e in (("px", self.errors_px), ("mm", self.errors_mm)):
            out[f"rms_{unit}"] = float(np.sqrt(np.mean(e ** 2)))
            out[f"median_{unit}"] = float(np.median(e))
            out[f"p95_{unit}"] = float(np.percentile(e, 95))
        return out


def project_points(camera, T_cam_obj, points_obj):
    """Pixel positions (n, 2) of points (n, 3) of an object at pose T_cam_obj, through a
    :class:`pipelines.io.CameraModel` (K and distortion), and their depths (n,) in metres."""
    import cv2
    T = geometry.check_transform(T_cam_obj, name="T_cam_obj")
    p = np.asarray(points_obj, dtype=np.float64).reshape(-1, 3)
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    px, _ = cv2.projectPoints(p, rvec, T[:3, 3], camera.K, camera.dist)
    return px.reshape(-1, 2), geometry.transform_points(T, p)[:, 2]


def reprojection_errors(camera, T_marker_cam, T_tracker_board, T_tracker_marker, detections, label="X"):
    """Reproject the board corners through the chain (module docstring) on every frame.

    camera: :class:`pipelines.io.CameraModel`. T_marker_cam: X (4, 4). T_tracker_board (4, 4).
    T_tracker_marker: (F, 4, 4) marker pose per frame, NaN where there is none.
    detections: F :class:`pipelines.camera.detect.Detection` (or None) with corners (n, 2) px
    and object_points (n, 3) in the board frame. Returns a :class:`ReprojectionResult`.
    Raises AnalysisError when no frame has both a pose and a detection, or a board falls
    behind the camera.
    """
    X_inv = geometry.invert_transform(geometry.check_transform(T_marker_cam, name="T_marker_cam"))
    T_tb = geometry.check_transform(T_tracker_board, name="T_tracker_board")
    poses = np.asarray(T_tracker_marker, dtype=np.float64).reshape(-1, 4, 4)
    if len(poses) != len(detections):
        raise AnalysisError(f"{len(poses)} poses for {len(detections)} frames")
    f = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    names, frame_px, frame_mm, all_px, all_mm, predicted, detected = [], [], [], [], [], [], []
    for P, det in zip(poses, detections):
        names.append(getattr(det, "name", ""))
        if det is None or not det.found or not np.all(np.isfinite(P)):
            frame_px.append(np.nan)
            frame_mm.append(np.nan)
            predicted.append(None)
            detected.append(None)
            continue
        T_cam_board = X_inv @ geometry.invert_transform(geometry.check_transform(P, name="T_tracker_marker")) @ T_tb
        pred, depth = project_points(camera, T_cam_board, det.object_points)
        if np.any(depth <= 0):
            raise AnalysisError(f"frame {det.name}: the chain puts the board behind the camera (check X and the "
                                "target pose)")
        e_px = np.linalg.norm(det.corners - pred, axis=1)
        e_mm = e_px * depth / f * 1e3
        frame_px.append(float(np.sqrt(np.mean(e_px ** 2))))
        frame_mm.append(float(np.sqrt(np.mean(e_mm ** 2))))
        all_px.append(e_px)
        all_mm.append(e_mm)
        predicted.append(pred)
        detected.append(det.corners)
    if not all_px:
        raise AnalysisError("no frame has both a paired pose and a detected board")
    return ReprojectionResult(label, names, np.array(frame_px), np.array(frame_mm), np.concatenate(all_px),
                              np.concatenate(all_mm), predicted, detected)


def evaluate_reprojection(camera_yaml, board_yaml, x_yamls, target_yaml, poses_tum, frames_csv, out_dir,
                          n_overlays=6, progress=True):
    """``ambfpp analyze reprojection``: read the files, detect the board once on every frame,
    evaluate each X, and write ``reprojection.md``, ``reprojection.json``, ``per_frame.csv``,
    ``reprojection.png`` (RMS px per frame, one line per X) and up to ``n_overlays`` overlay
    images (detected corners green, each X's reprojection in its own colour).
    Returns the list of :class:`ReprojectionResult`, one per X, in the order given."""
    from ..camera.board import read_board_yaml
    from ..camera.detect import detect_views
    from ..camera.sources import View
    from ..io import poses_at_times, read_camera_yaml, read_frames_csv, read_transform_yaml, read_tum
    from .reprojection_report import write_reprojection_report

    camera = read_camera_yaml(camera_yaml)
    board = read_board_yaml(board_yaml)
    T_tb = read_transform_yaml(target_yaml).matrix
    files, times, lines = read_frames_csv(frames_csv, with_lines=True)
    traj = read_tum(poses_tum)
    views = [View(name=p.name, path=p) for p in files]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dets = detect_views(views, board, progress=progress, desc="detect").detections
    for f, line, det in zip(files, lines, dets):
        if det.image_size is None:                    # a frame named in the CSV that cannot be read
            hint = " (a Windows path? use / as the separator)" if "\\" in str(f) else ""
            why = det.warning[len("unreadable ("):-1] if det.warning.startswith("unreadable (") else det.warning
            raise FileFormatError(frames_csv, line, f"frame image cannot be read: {why}{hint}; every frame listed "
                                  "must be a readable image")
    for w in caught:                                  # the other warnings (board not found, ...) as they were
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    poses = poses_at_times(times, traj.times, traj.T)
    results = [reprojection_errors(camera, read_transform_yaml(x).matrix, T_tb, poses, dets, label=Path(x).name)
               for x in x_yamls]
    write_reprojection_report(results, files, out_dir, n_overlays=n_overlays)
    return results
