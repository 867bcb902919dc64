"""End-to-end accuracy of a training set: its 6-DoF labels and masks against ground truth.

Everything a calibration chain gets wrong ends up in the labels, so they are judged where a
trainer sees them: the packaged HDF5. For one camera and object, over the frames where both the
label and the truth exist:

* translation error ‖t_label − t_true‖ (mm) and rotation error, the angle of
  R_labelᵀ R_true (°) — median and 95th percentile;
* keypoint error (e.g. the drill tip): ‖T_label p − T_true p‖ (mm), p in the mesh frame;
* mask IoU: the packaged mask of the object against the mask rendered with the same renderer
  and meshes from the true poses through the true camera (what the real frame shows; or the
  calibrated camera, which judges the poses alone), over frames where either mask has pixels;
  median and 5th percentile.

The truth is a TUM file of T_cam_obj at the frame times (video clock), as the sample session's
``ground_truth/`` folder holds it.
"""

import os
from dataclasses import dataclass

import numpy as np

from ..errors import AnalysisError


@dataclass
class LabelAccuracy:
    """Per-frame errors of one object's labels (frames where label and truth exist):
    ``times`` (M,) s, ``translation_mm`` (M,), ``rotation_deg`` (M,), ``keypoint_mm`` (M,) (NaN
    without a keypoint), ``iou`` (M,) (NaN where neither mask has pixels or masks were not
    compared), and ``n_frames`` of the camera, ``n_compared``."""

    camera: str
    object: str
    keypoint: str
    times: np.ndarray
    translation_mm: np.ndarray
    rotation_deg: np.ndarray
    keypoint_mm: np.ndarray
    iou: np.ndarray
    n_frames: int

    @property
    def n_compared(self):
        return len(self.times)

    def stats(self):
        """{figure: value}: median and p95 of translation, rotation and keypoint errors, median
        and p5 of IoU (NaN where nothing was measured)."""
        def pct(a, q):
            a = a[np.isfinite(a)]
            return float(np.percentile(a, q)) if a.size else float("nan")
        return {"translation_median_mm": pct(self.translation_mm, 50), "translation_p95_mm": pct(self.translation_mm, 95),
                "rotation_median_deg": pct(self.rotation_deg, 50), "rotation_p95_deg": pct(self.rotation_deg, 95),
                "keypoint_median_mm": pct(self.keypoint_mm, 50), "keypoint_p95_mm": pct(self.keypoint_mm, 95),
                "iou_median": pct(self.iou, 50), "iou_p5": pct(self.iou, 5)}


def pose_errors(T_est, T_true, point=None):
    """Translation (m) and rotation (rad) errors (:func:`pipelines.geometry.pose_error`) between
    two stacks of rigid transforms (N, 4, 4) and, for a point (3,) in the object frame, its
    displacement (m); None without a point."""
    from .. import geometry
    dt, dr = geometry.pose_error(T_est, T_true)
    if point is None:
        return dt, dr, None
    p = np.append(np.asarray(point, float), 1.0)
    return dt, dr, np.linalg.norm((np.asarray(T_est) @ p - np.asarray(T_true) @ p)[:, :3], axis=1)


def evaluate_labels(h5_path, truth, session, camera="left", objects=None, compare_masks=True, backend="pyrender",
                    progress=False, truth_camera=None):
    """Compare a training set's labels with ground truth.

    h5_path: the packaged HDF5 (read with :class:`pipelines.dataset.FrameDataset`). truth:
    {object name: (times (F,) s, T_cam_obj (F, 4, 4))} for ``camera``, at its frame times (within
    1 µs). session: the session (path or :class:`pipelines.session.Session`) the set was made
    from, for the meshes and the camera model. objects: names to judge (default: all in
    ``truth``). compare_masks: render masks from the true poses and compute IoU. truth_camera:
    the true camera (:class:`pipelines.io.CameraModel` or camera YAML) for those masks — what the
    real frame shows; default the session's calibrated camera, which then only judges the poses.
    Returns {object: :class:`LabelAccuracy`}.
    """
    from ..dataset.loader import FrameDataset
    from ..render.labels import LabelRenderer, _as_session, camera_plan
    from ..session import TIME_TOLERANCE_S
    ses = _as_session(session)
    names = list(truth) if objects is None else list(objects)
    ds = FrameDataset(h5_path, camera=camera, fields=("time", "mask", "present", "T_cam_obj"))
    n = len(ds)
    times = np.array([ds[i]["time"] for i in range(n)]) if n else np.zeros(0)
    all_names = list(ses.objects)
    for name in names:
        if name not in all_names:
            raise AnalysisError(f"evaluate_labels: object {name!r} is not in the session (objects: {', '.join(all_names)})")
    T_true_all = np.full((n, len(all_names), 4, 4), np.nan)
    for name in names:
        t_true, T_true = truth[name]
        t_true = np.asarray(t_true, float)
        j = np.searchsorted(t_true, times)
        for i, t in enumerate(times):
            for jj in (j[i] - 1, j[i]):
                if 0 <= jj < len(t_true) and abs(t_true[jj] - t) <= TIME_TOLERANCE_S:
                    T_true_all[i, all_names.index(name)] = T_true[jj]
    renderer = plan = None
    if compare_masks:
        renderer = LabelRenderer.from_session(ses, backend=backend)
        cam = ses.cameras[camera]
        model = cam.model
        if truth_camera is not None:
            from ..io import read_camera_yaml
            model = read_camera_yaml(truth_camera) if isinstance(truth_camera, (str, os.PathLike)) else truth_camera
        plan = camera_plan(model, rectified=cam.rectified)
    per = {name: {"t": [], "dt": [], "dr": [], "dk": [], "iou": []} for name in names}
    kps = {name: next(iter(ses.objects[name].keypoints.items()), (None, None)) for name in names}
    try:
        it = range(n)
        if progress:
            from tqdm import tqdm
            it = tqdm(it, desc=f"evaluate {camera}", unit="frame")
        for i in it:
            item = ds[i]
            have_truth = np.all(np.isfinite(T_true_all[i]), axis=(1, 2))
            gt = renderer.render(plan, T_true_all[i]) if renderer is not None and have_truth.any() else None
            for name in names:
                k = all_names.index(name)
                o = item["objects"][name]
                if not (o["present"] and have_truth[k]):
                    continue
                kp_name, kp = kps[name]
                dt, dr, dk = pose_errors(o["T_cam_obj"][None], T_true_all[i, k][None], kp)
                rec = per[name]
                rec["t"].append(times[i])
                rec["dt"].append(dt[0] * 1e3)
                rec["dr"].append(np.degrees(dr[0]))
                rec["dk"].append(dk[0] * 1e3 if dk is not None else np.nan)
                iou = np.nan
                if gt is not None:
                    oid = ses.objects[name].id
                    a, b = item["mask"] == oid, gt.mask == oid
                    union = np.count_nonzero(a | b)
                    iou = np.count_nonzero(a & b) / union if union else np.nan
                rec["iou"].append(iou)
    finally:
        if renderer is not None:
            renderer.close()
    return {name: LabelAccuracy(camera, name, kps[name][0] or "", np.array(r["t"]), np.array(r["dt"]),
                                np.array(r["dr"]), np.array(r["dk"]), np.array(r["iou"]), n)
            for name, r in per.items()}
