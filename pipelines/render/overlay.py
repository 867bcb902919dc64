"""Overlay previews: the rendered mask contours (one colour per object) and keypoints drawn
on the real frame, so that a person can check the alignment of labels and images at a glance."""

from pathlib import Path

import numpy as np

from ..errors import RenderError
from ..io.image import write_png

#: BGR colours of objects 0, 1, 2, … (cycled): matplotlib's tab10
PALETTE_BGR = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
               (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]


def object_color(k):
    """BGR colour of the object with index ``k`` in the session's id order."""
    return PALETTE_BGR[k % len(PALETTE_BGR)]


def draw_overlay(image, labels, thickness=1):
    """The frame ``image`` (H, W) or (H, W, 3) uint8 with the labels drawn on a copy.

    Each object's visible-mask outline (``cv2.findContours`` of ``mask == id``, all contours,
    holes included) in its colour; each keypoint as a 4 px circle, filled when visible,
    hollow when hidden; the object names with their visible fractions in the top-left corner.
    Returns the (H, W, 3) uint8 BGR overlay.
    """
    import cv2
    img = np.asarray(image)
    if img.shape[:2] != (labels.height, labels.width):
        raise RenderError(f"frame {labels.frame} of camera {labels.camera}: image is "
                          f"{img.shape[1]}×{img.shape[0]} px, the camera is {labels.width}×{labels.height}")
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img[..., :3].copy()
    if out.dtype != np.uint8:
        out = cv2.normalize(out, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    for k, oid in enumerate(labels.ids):
        if labels.px_visib[k] == 0:
            continue
        x, y, w, h = labels.bbox_visib[k]
        sub = (labels.mask[y:y + h, x:x + w] == oid).astype(np.uint8)
        contours, _ = cv2.findContours(sub, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE, offset=(int(x), int(y)))
        cv2.drawContours(out, contours, -1, object_color(k), thickness, cv2.LINE_8)
    for i, k in enumerate(labels.keypoint_object):
        if np.all(np.isfinite(labels.keypoints[i])):
            c = tuple(int(round(v)) for v in labels.keypoints[i])
            cv2.circle(out, c, 4, object_color(k), -1 if labels.keypoint_visible[i] else 1, cv2.LINE_AA)
    for k, name in enumerate(labels.objects):
        text = f"{name} {labels.visib_fract[k]:.2f}" if labels.present[k] else f"{name} absent"
        cv2.putText(out, text, (8, 20 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, object_color(k), 1, cv2.LINE_AA)
    return out


def read_frame(path):
    """A frame image as uint8 BGR (H, W, 3); a missing or unreadable file raises FileFormatError
    naming it (:func:`pipelines.io.image.read_image`)."""
    from ..io.image import read_image
    return read_image(path, "bgr")


class VideoSink:
    """An MJPG AVI written frame by frame with ``cv2.VideoWriter`` (opened at the first frame)."""

    def __init__(self, path, fps=10.0):
        self.path, self.fps, self.writer = Path(path), float(fps), None

    def write(self, frame):
        import cv2
        if self.writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"MJPG"), self.fps,
                                          (frame.shape[1], frame.shape[0]))
            if not self.writer.isOpened():
                raise RenderError(f"{self.path}: cv2.VideoWriter cannot write MJPG here")
        self.writer.write(frame)

    def close(self):
        if self.writer is not None:
            self.writer.release()
            self.writer = None


def write_overlays(session, out_dir, every=10, camera_key=None, backend="pyrender", video=False,
                   fps=10.0, progress=True):
    """Render every ``every``-th frame and write its overlay preview.

    session: Session or path of session.yaml; out_dir: folder; writes
    ``out_dir/<camera>/<frame index, 6 digits>.png`` and, with ``video``, ``out_dir/<camera>.avi``
    (MJPG, ``fps`` frames per second). Frame images are read ahead in a thread while the
    labels render; PNGs are encoded and written in threads. Returns the list of PNG paths.
    """
    from concurrent.futures import ThreadPoolExecutor

    from .labels import _as_session, render_session
    if not isinstance(every, int) or every < 1:
        raise RenderError(f"every: expected a positive integer, got {every!r}")
    session = _as_session(session)
    out_dir = Path(out_dir)
    written, pending, sinks = [], [], {}
    with ThreadPoolExecutor(max_workers=2) as pool:
        reads = {}

        def want(key, i):
            return i % every == 0 and i < len(session.cameras[key])

        try:
            for key, i, labels in render_session(session, camera_key, backend, roi=True, progress=progress):
                if want(key, i + every):        # read the next overlay frame while this one renders
                    reads[key, i + every] = pool.submit(read_frame, session.cameras[key].files[i + every])
                if not want(key, i):
                    continue
                fut = reads.pop((key, i), None) or pool.submit(read_frame, session.cameras[key].files[i])
                ov = draw_overlay(fut.result(), labels)
                path = out_dir / key / f"{i:06d}.png"
                pending.append(pool.submit(write_png, path, ov))
                written.append(path)
                if video:
                    sinks.setdefault(key, VideoSink(out_dir / f"{key}.avi", fps)).write(ov)
        finally:
            for s in sinks.values():
                s.close()
        for f in pending:
            f.result()
    return written
