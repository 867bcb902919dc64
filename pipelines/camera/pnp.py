"""The board's pose in the camera from one image (PnP): the video-derived pose stream that
time alignment (``sync estimate``) and hand-eye calibration (the ``eye`` poses) take.

For each view the detected corners and their board coordinates go to ``cv2.solvePnP`` with
IPPE (Collins and Bartoli, "Infinitesimal plane-based pose estimation", IJCV 109, 2014: the
closed form for planar targets), then ``cv2.solvePnPRefineLM`` minimises the reprojection
error. Output poses are ``T_cam_board`` (metres, OpenCV camera axes).
"""

from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..errors import CameraError, GeometryError, VideoError
from ..io.tum import visible_mask

#: fewest corners a pose is computed from
MIN_CORNERS = 6


def board_pose(corners_px, object_points, camera):
    """Pose ``T_cam_board`` (4, 4) of a planar board from n ≥ 6 corners (n, 2) px and their
    board coordinates (n, 3) metres, through a :class:`pipelines.io.CameraModel`.
    Returns (T_cam_board, RMS reprojection error in px)."""
    import cv2
    img = np.asarray(corners_px, dtype=np.float64).reshape(-1, 1, 2)
    obj = np.asarray(object_points, dtype=np.float64).reshape(-1, 1, 3)
    if len(img) < MIN_CORNERS or len(obj) != len(img):
        raise CameraError(f"PnP needs at least {MIN_CORNERS} corners with board coordinates, got {len(img)}")
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            raise CameraError("PnP found no pose")
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rvec, tvec)
        if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            raise CameraError("PnP gave a non-finite pose (check the camera's intrinsics and distortion)")
        proj, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.dist)
    except cv2.error as e:
        raise CameraError(f"PnP failed: {str(e).strip().splitlines()[-1]}") from None
    rms = float(np.sqrt(np.mean(np.sum((proj - img).reshape(-1, 2) ** 2, axis=1))))
    return geometry.make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel()), rms


@dataclass
class BoardPoses:
    """Board poses of a frame sequence: times (M,), T_cam_board (M, 4, 4), rms_px (M,), the
    frame names used, and the frames left out with why."""

    times: np.ndarray
    T_cam_board: np.ndarray
    rms_px: np.ndarray
    names: list
    skipped: list = field(default_factory=list)

    def summary(self):
        n = len(self.times)
        line = (f"{n} of {n + len(self.skipped)} frames gave a board pose; reprojection RMS median "
                f"{np.median(self.rms_px):.3f} px, max {np.max(self.rms_px):.3f} px" if n else "no board pose")
        return "\n".join([line] + [f"  skipped {name}: {why}" for name, why in self.skipped[:20]])


def board_poses(views, times, board, camera, progress=True):
    """Detect the board in every view (:func:`pipelines.camera.detect.detect_views`) and compute
    its pose (:func:`board_pose`). views: :class:`pipelines.camera.sources.View` list; times:
    (F,) seconds. Frames without a finite time or a finite pose, or at time 0 (which a TUM file
    reads as "not visible"), are skipped with the reason, never written. Returns :class:`BoardPoses`; raises CameraError when no frame gives a pose."""
    from .detect import detect_views
    dets = detect_views(views, board, progress=progress, desc="board poses").detections
    keep_t, keep_T, rms, names, skipped = [], [], [], [], []
    for t, det in zip(times, dets):
        if not det.found:
            skipped.append((det.name, det.warning or "board not found"))
            continue
        if not np.isfinite(t):
            skipped.append((det.name, f"frame time {t!r} is not a finite number"))
            continue
        if not visible_mask(t):
            skipped.append((det.name, "frame time 0 s: a TUM pose stamped 0 means 'not visible' (stamp-0 rule)"))
            continue
        try:
            T, e = board_pose(det.corners, det.object_points, camera)
        except (CameraError, GeometryError) as err:
            skipped.append((det.name, str(err) if str(err).startswith("PnP") else f"PnP: {err}"))
            continue
        if not (np.all(np.isfinite(T)) and np.isfinite(e)):
            skipped.append((det.name, "PnP gave a non-finite pose"))
            continue
        keep_t.append(t)
        keep_T.append(T)
        rms.append(e)
        names.append(det.name)
    if not keep_t:
        first = f" (first: {skipped[0][0]}: {skipped[0][1]})" if skipped else ""
        raise CameraError(f"no board pose in any of {len(dets)} frames{first}")
    return BoardPoses(np.array(keep_t), np.array(keep_T), np.array(rms), names, skipped)


def board_poses_files(source, camera_yaml, board_yaml, out_tum, fps=30.0, progress=True, start=None):
    """``ambfpp video board-poses``: frames from a frames CSV (``file,frame_time``) or an image
    folder (times from :func:`pipelines.video.sources.frame_clock`: ``start + index / fps``, the
    first image at ``start``, default one frame period), the camera and board YAMLs; writes the poses T_cam_board as a
    TUM file at the frame times. Returns :class:`BoardPoses`."""
    from pathlib import Path

    from ..io import read_camera_yaml, write_tum
    from ..video.sources import frame_clock, read_frames_csv
    from .board import read_board_yaml
    from .sources import View, list_images
    source = Path(source)
    if source.is_dir():
        files = list_images(source)
        try:
            times = frame_clock(np.arange(len(files)), fps, start)
        except VideoError as e:
            raise CameraError(f"board poses: {e}") from None
    else:
        files, times = read_frames_csv(source)
    poses = board_poses([View(name=p.name, path=p) for p in files], times, read_board_yaml(board_yaml),
                        read_camera_yaml(camera_yaml), progress=progress)
    write_tum(out_tum, poses.times, poses.T_cam_board, comment=f"T_cam_board by PnP from {source}")
    return poses
