"""Label files on disk (``ambfpp render SESSION --out DIR``).

Layout, per camera ``<cam>`` (frame index ``i`` as 6 digits, e.g. ``000042``)::

    DIR/<cam>/mask/<i>.png      uint16 PNG, instance mask: object id per pixel, 0 = background
    DIR/<cam>/depth/<i>.tiff    float32 single-channel TIFF (LZW, floating-point predictor),
                                camera-frame z in metres, 0 where no object; cv2.imread(path,
                                cv2.IMREAD_UNCHANGED), tifffile or PIL read it
    DIR/<cam>/labels.json       everything else, below
    DIR/<cam>/overlay/<i>.png   with --overlays N: every N-th frame, contours on the real frame

``labels.json``: ``format`` ("ambfpp-labels-1"), ``session`` (name), ``session_hash``,
``camera``, ``backend``, ``rectified``, ``image_size`` [W, H], ``K`` (3×3) and ``dist`` of the
labelled image (pixels; OpenCV order), ``units`` {"translation": "m", "depth": "m"},
``objects`` [{name, id, keypoints: [names]}], and ``frames``: one entry per frame with
``frame``, ``time`` (s), ``image`` (the frame file, relative to the session folder), ``mask``
and ``depth`` (relative to the camera folder), ``objects`` (one per object, in id order:
``name``, ``id``, ``present``, ``T_cam_obj`` (4×4 row-major, metres, the pose in the labelled
image's camera frame; null when absent), ``px_visib``, ``px_all``, ``visib_fract``,
``bbox_visib`` and ``bbox_obj`` ([x, y, w, h] px, −1s when empty)) and ``keypoints``
(``name`` "object.keypoint", ``uv`` [u, v] px or null, ``z`` m or null, ``visible``).
"""

import json
import os
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import RenderError
from .labels import LOD_TOLERANCE_PX

LABELS_FORMAT = "ambfpp-labels-1"
#: frames whose files may be waiting in the writer threads at once
MAX_PENDING = 8


def encode_mask_png(mask):
    """PNG bytes of a (H, W) uint16 instance mask."""
    import cv2
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(mask, np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RenderError("cv2.imencode could not write the mask PNG")
    return buf.tobytes()


def encode_depth_tiff(depth):
    """TIFF bytes of a (H, W) float32 depth map in metres (LZW, floating-point predictor)."""
    import cv2
    params = [cv2.IMWRITE_TIFF_COMPRESSION, 5, cv2.IMWRITE_TIFF_PREDICTOR, 3]
    ok, buf = cv2.imencode(".tiff", np.ascontiguousarray(depth, np.float32), params)
    if not ok:
        raise RenderError("cv2.imencode could not write the depth TIFF")
    return buf.tobytes()


def _num(x):
    x = float(x)
    return x if np.isfinite(x) else None


def frame_record(labels, image=None, mask_file=None, depth_file=None):
    """The ``labels.json`` entry of one :class:`FrameLabels` (see the module docstring)."""
    objs = []
    for k, name in enumerate(labels.objects):
        objs.append({"name": name, "id": int(labels.ids[k]), "present": bool(labels.present[k]),
                     "T_cam_obj": labels.T_cam_obj[k].tolist() if labels.present[k] else None,
                     "px_visib": int(labels.px_visib[k]), "px_all": int(labels.px_all[k]),
                     "visib_fract": float(labels.visib_fract[k]),
                     "bbox_visib": [int(v) for v in labels.bbox_visib[k]],
                     "bbox_obj": [int(v) for v in labels.bbox_obj[k]]})
    kps = []
    for i, name in enumerate(labels.keypoint_names):
        uv = labels.keypoints[i]
        kps.append({"name": name, "uv": [float(uv[0]), float(uv[1])] if np.all(np.isfinite(uv)) else None,
                    "z": _num(labels.keypoint_depth[i]), "visible": bool(labels.keypoint_visible[i])})
    return {"frame": labels.frame, "time": labels.time, "image": image, "mask": mask_file, "depth": depth_file,
            "objects": objs, "keypoints": kps}


@dataclass
class CameraSummary:
    """What was written for one camera: frames, per object the frames where it is visible and
    the median visible fraction over those frames, the labels.json path."""

    key: str
    n_frames: int = 0
    visible_frames: dict = field(default_factory=dict)
    median_visib: dict = field(default_factory=dict)
    labels_json: Path = None
    n_overlays: int = 0


@dataclass
class RenderSummary:
    """Result of :func:`render_to_folder`: out_dir, backend, per-camera summaries, seconds."""

    out_dir: Path
    backend: str
    cameras: dict
    seconds: float

    def lines(self):
        """Human-readable lines, as ``ambfpp render`` prints them."""
        n = sum(c.n_frames for c in self.cameras.values())
        out = [f"rendered {n} frames ({len(self.cameras)} camera(s), backend {self.backend}) in "
               f"{self.seconds:.1f} s ({1e3 * self.seconds / max(n, 1):.0f} ms/frame) -> {self.out_dir}"]
        for c in self.cameras.values():
            objs = ", ".join(f"{o} visible in {c.visible_frames[o]} (median visib {c.median_visib[o]:.2f})"
                             if c.visible_frames[o] else f"{o} never visible" for o in c.visible_frames)
            extra = f", {c.n_overlays} overlays" if c.n_overlays else ""
            out.append(f"  {c.key}: {c.n_frames} frames{extra}; {objs}; labels {c.labels_json}")
        return out


def render_to_folder(session, out_dir, backend="pyrender", camera_key=None, overlays=0, roi=True, progress=True,
                     lod_tolerance_px=LOD_TOLERANCE_PX):
    """Render a session's labels and write them under ``out_dir`` (layout in the module docstring).

    session: Session or path of session.yaml (or its folder); backend: 'pyrender' | 'raycast';
    camera_key: one camera or None for all; overlays: N > 0 also writes an overlay PNG of every
    N-th frame (frames 0, N, 2N, …; their images are read ahead in a thread); roi: see
    :func:`pipelines.render.render_session`; lod_tolerance_px: levels of detail (0: full
    meshes; see :class:`pipelines.render.LabelRenderer`). Mask, depth and overlay files are encoded and
    written in two threads while the next frames render. The frame images and meshes are checked
    first (:func:`pipelines.render.check_inputs`: the same check as ``ambfpp package``), so a bad
    input raises before anything is written. Returns :class:`RenderSummary`.
    """
    from concurrent.futures import ThreadPoolExecutor

    from ..io import atomic_write
    from .labels import _as_session, check_inputs, render_session
    from .overlay import draw_overlay, read_frame
    if not isinstance(overlays, int) or overlays < 0:
        raise RenderError(f"overlays: expected an integer ≥ 0, got {overlays!r}")
    t0 = time.perf_counter()
    session = _as_session(session)
    meshes = check_inputs(session, camera_key)     # frame images and meshes, before anything is written
    out_dir = Path(out_dir)
    cams, records, visib, intrinsics = {}, {}, {}, {}
    pending = deque()

    def flush(limit):
        while len(pending) > limit:
            pending.popleft().result()

    def write(path, make):
        pending.append(pool.submit(lambda: atomic_write(path, make())))

    def overlay_png(image_future, labels):
        import cv2
        return cv2.imencode(".png", draw_overlay(image_future.result(), labels))[1].tobytes()

    with ThreadPoolExecutor(max_workers=2) as pool, ThreadPoolExecutor(max_workers=1) as reader:
        reads = {}                               # frame images read ahead, in their own thread
        for key, i, labels in render_session(session, camera_key, backend, roi, progress, meshes=meshes,
                                                   lod_tolerance_px=lod_tolerance_px):
            cam = session.cameras[key]
            if key not in cams:
                cams[key] = CameraSummary(key)
                intrinsics[key] = (labels.K, labels.dist)
                records[key] = []
                visib[key] = {o: [] for o in session.objects}
            c = cams[key]
            stem = f"{i:06d}"
            d = out_dir / key
            write(d / "mask" / f"{stem}.png", lambda m=labels.mask: encode_mask_png(m))
            write(d / "depth" / f"{stem}.tiff", lambda z=labels.depth: encode_depth_tiff(z))
            if overlays and i % overlays == 0:
                fut = reads.pop((key, i), None) or reader.submit(read_frame, cam.files[i])
                if i + overlays < len(cam):      # read the next overlay frame while the next ones render
                    reads[key, i + overlays] = reader.submit(read_frame, cam.files[i + overlays])
                write(d / "overlay" / f"{stem}.png", lambda f=fut, lab=labels: overlay_png(f, lab))
                c.n_overlays += 1
            image = os.path.relpath(cam.files[i], session.root)
            records[key].append(frame_record(labels, image, f"mask/{stem}.png", f"depth/{stem}.tiff"))
            for k, o in enumerate(labels.objects):
                if labels.px_visib[k] > 0:
                    visib[key][o].append(labels.visib_fract[k])
            c.n_frames += 1
            flush(3 * MAX_PENDING)          # three files at most per frame
        flush(0)
    for key, c in cams.items():
        cam = session.cameras[key]
        K, dist = intrinsics[key]
        doc = {"format": LABELS_FORMAT, "session": session.name, "session_hash": session.hash, "camera": key,
               "backend": backend, "rectified": bool(cam.rectified), "image_size": [cam.model.width, cam.model.height],
               "K": np.asarray(K).tolist(), "dist": np.asarray(dist).tolist(),
               "units": {"translation": "m", "depth": "m"},
               "objects": [{"name": o.name, "id": o.id, "keypoints": list(o.keypoints)}
                           for o in session.objects.values()],
               "frames": records[key]}
        c.labels_json = atomic_write(out_dir / key / "labels.json", json.dumps(doc, indent=1) + "\n")
        c.visible_frames = {o: len(v) for o, v in visib[key].items()}
        c.median_visib = {o: float(np.median(v)) if v else 0.0 for o, v in visib[key].items()}
    return RenderSummary(out_dir, backend, cams, time.perf_counter() - t0)
