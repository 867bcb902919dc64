"""Frames from an image folder, a video file OpenCV can read, or a ROS 1 bag image topic.

Every source yields :class:`Frame` objects in time order: index, time (s), image (numpy,
H×W or H×W×3 BGR, as OpenCV reads it) and a name usable as a file stem.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import VideoError
from ..io.frames import read_frames_csv  # noqa: F401  (the frames CSV reader lives in pipelines.io)


@dataclass
class Frame:
    """One video frame: index in the source, time (s), image, a file-stem name, and the
    source's nominal frame rate (Hz)."""

    index: int
    time: float
    image: np.ndarray
    name: str
    fps: float
    path: Path = None

    def label(self):
        """The frame for messages: its image file when it has one, else its name."""
        return str(self.path) if self.path is not None else self.name


def frame_clock(index, fps, start=None):
    """Times (s) of frames ``index`` (int or array) of a source without a clock of its own (an
    image folder, a video file): ``start + index / fps``, the first frame at ``start``. The default
    start is one frame period (1 / fps), never 0: a pose written at time 0 would read back as "not
    visible" (the TUM stamp-0 rule, :mod:`pipelines.io.tum`), so frame 0 would lose its pose.
    Raises VideoError for a start or fps that is not finite and > 0."""
    if not (np.isfinite(fps) and fps > 0):
        raise VideoError(f"fps must be a finite number > 0, got {fps!r}")
    start = 1.0 / fps if start is None else float(start)
    if not (np.isfinite(start) and start > 0):
        raise VideoError(f"start time must be a finite number > 0 s, got {start!r}")
    return start + np.asarray(index) / float(fps)


def iter_frames(source, topic=None, fps=None, warn=print, start=None):
    """Yield the frames of ``source``.

    source: a folder of images or a video file (times from :func:`frame_clock`: ``start + index /
    fps``, start default one frame period), or a ``.bag`` file with ``topic`` (times from the
    message headers). ``fps`` overrides the rate (default: the video's own, else 30 Hz).
    Unreadable images are skipped with a warning.
    """
    import cv2
    source = Path(source)
    if source.is_dir():
        from ..camera.sources import list_images
        rate = fps or 30.0
        for i, p in enumerate(list_images(source)):
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                warn(f"warning: {p}: unreadable image, skipped")
                continue
            yield Frame(i, float(frame_clock(i, rate, start)), img, p.stem, rate, path=p)
    elif source.suffix == ".bag":
        if not topic:
            raise VideoError(f"{source}: a bag needs --topic (the image topic to read)")
        from ..bag import iter_images
        for i, m in enumerate(iter_images(source, topic)):
            yield Frame(i, float(m.t), m.image, f"frame{i:06d}", fps or 30.0)
    elif source.is_file():
        cap = cv2.VideoCapture(str(source))
        if not cap.isOpened():
            raise VideoError(f"{source}: OpenCV cannot open this video")
        rate = fps or cap.get(cv2.CAP_PROP_FPS) or 30.0
        i = 0
        try:
            while True:
                ok, img = cap.read()
                if not ok:
                    break
                yield Frame(i, float(frame_clock(i, rate, start)), img, f"frame{i:06d}", rate)
                i += 1
        finally:
            cap.release()
        if i == 0:
            raise VideoError(f"{source}: no frames could be decoded")
    else:
        raise VideoError(f"{source}: no such file or folder")
