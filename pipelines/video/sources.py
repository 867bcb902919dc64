"""Frames from an image folder, a video file OpenCV can read, or a ROS 1 bag image topic.

Every source yields :class:`Frame` objects in time order: index, time (s), image (numpy,
H×W or H×W×3 BGR, as OpenCV reads it) and a name usable as a file stem.
"""

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from .deinterlace import VideoError


@dataclass
class Frame:
    """One video frame: index in the source, time (s), image, a file-stem name, and the
    source's nominal frame rate (Hz)."""

    index: int
    time: float
    image: np.ndarray
    name: str
    fps: float


def iter_frames(source, topic=None, fps=None, warn=print):
    """Yield the frames of ``source``.

    source: a folder of images (times = index / fps), a video file (times = index / its frame
    rate), or a ``.bag`` file with ``topic`` (times from the message headers). ``fps``
    overrides the rate (default: the video's own, else 30 Hz). Unreadable images are skipped
    with a warning.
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
            yield Frame(i, i / rate, img, p.stem, rate)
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
                yield Frame(i, i / rate, img, f"frame{i:06d}", rate)
                i += 1
        finally:
            cap.release()
        if i == 0:
            raise VideoError(f"{source}: no frames could be decoded")
    else:
        raise VideoError(f"{source}: no such file or folder")


def read_frames_csv(path):
    """Frames CSV with columns ``file`` (image path, relative to the CSV's folder) and
    ``frame_time`` (s), as ``ambfpp video deinterlace`` writes it. Returns (paths, times)."""
    path = Path(path)
    try:
        text = path.read_text().splitlines()
    except OSError as e:
        raise FileFormatError(path, None, e.strerror or str(e)) from None
    rows = [(i, line) for i, line in enumerate(text, 1) if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise FileFormatError(path, None, "empty: expected a header with file,frame_time")
    header = [h.strip() for h in next(csv.reader([rows[0][1]]))]
    for col in ("file", "frame_time"):
        if col not in header:
            raise FileFormatError(path, rows[0][0], f"header is missing column {col} (got {','.join(header)})")
    files, times = [], []
    for lineno, line in rows[1:]:
        r = next(csv.reader([line]))
        if len(r) != len(header):
            raise FileFormatError(path, lineno, f"expected {len(header)} fields, got {len(r)}")
        try:
            times.append(float(r[header.index("frame_time")]))
        except ValueError:
            raise FileFormatError(path, lineno, f"frame_time: expected a number, got {r[header.index('frame_time')]!r}") from None
        files.append(path.parent / r[header.index("file")].strip())
    return files, np.array(times)
