"""Interlaced video: detection by a comb metric, deinterlacing by line interpolation of one
field, and field splitting.

An interlaced frame holds two fields exposed half a frame period apart: the *top* field is
the even lines (0, 2, 4, …), the *bottom* field the odd lines. When the scene moves between
the two exposures, neighbouring lines (which belong to different fields) disagree far more
than lines two apart (same field): the "comb".
"""

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import uniform_filter1d

from ..errors import VideoError  # noqa: F401  (re-exported: pipelines.video.deinterlace.VideoError)

#: comb ratio above which a frame is called interlaced (progressive frames stay well below 1)
COMB_THRESHOLD = 1.5


def _gray(frame):
    f = np.asarray(frame)
    if f.ndim == 3:
        f = f.mean(axis=2)
    if f.ndim != 2 or f.shape[0] < 8:
        raise VideoError(f"expected an image of at least 8 lines, got shape {np.asarray(frame).shape}")
    return f.astype(np.float64)


def comb_ratio(frame):
    """Comb metric of one frame (H×W or H×W×C): the ratio of frame-line to field-line
    vertical detail.

    numerator:   mean |I[y] − (I[y−1] + I[y+1]) / 2|  (neighbours are from the other field)
    denominator: mean |I[y] − (I[y−2] + I[y+2]) / 2|  (neighbours are from the same field)

    Each line is first smoothed horizontally over 5 pixels, which lowers sensor noise (white
    noise alone gives a ratio of 1) but keeps the comb, a vertical pattern. For a progressive
    image the second difference over one line is smaller than over two (ratio ≈ 0.25–0.8);
    motion between the fields makes the one-line difference jump (ratio well above 1). A frame
    with no vertical detail at all returns 0.
    """
    g = _gray(frame)
    g = uniform_filter1d(g, 5, axis=1)
    frame_lines = np.abs(g[2:-2] - 0.5 * (g[1:-3] + g[3:-1])).mean()
    field_lines = np.abs(g[2:-2] - 0.5 * (g[:-4] + g[4:])).mean()
    return float(frame_lines / field_lines) if field_lines > 1e-12 else 0.0


@dataclass
class InterlaceReport:
    """Per-frame comb ratios and verdicts, and the overall verdict.

    The sequence is called interlaced when at least ``min_fraction`` of its frames are; frames
    without motion between fields look progressive even in interlaced video.
    """

    ratios: np.ndarray
    interlaced: np.ndarray
    overall: bool
    threshold: float
    min_fraction: float

    @property
    def fraction(self):
        return float(self.interlaced.mean()) if len(self.interlaced) else 0.0


def _verdict(ratios, threshold, min_fraction):
    if ratios.size == 0:
        raise VideoError("no frames to analyse")
    flags = ratios > threshold
    return InterlaceReport(ratios, flags, bool(flags.mean() >= min_fraction), threshold, min_fraction)


def detect_interlacing(frames, threshold=COMB_THRESHOLD, min_fraction=0.2):
    """Comb ratio (:func:`comb_ratio`) and verdict for each frame of an iterable of images."""
    return _verdict(np.array([comb_ratio(f) for f in frames], dtype=np.float64), threshold, min_fraction)


def deinterlace(frame, keep="top"):
    """Keep one field and rebuild the other field's lines by linear interpolation between the
    kept lines above and below (the first/last line is copied from its one kept neighbour).

    frame: H×W or H×W×C array of any dtype; keep: 'top' (even lines) or 'bottom' (odd lines).
    Returns an array of the same shape and dtype showing the scene at that field's time.
    """
    if keep not in ("top", "bottom"):
        raise VideoError(f"keep must be 'top' or 'bottom', got {keep!r}")
    f = np.asarray(frame)
    if f.ndim not in (2, 3) or f.shape[0] < 2:
        raise VideoError(f"expected an H×W or H×W×C image, got shape {f.shape}")
    out = f.astype(np.float64)
    h = f.shape[0]
    first = 0 if keep == "top" else 1
    rebuild = np.arange(1 - first, h, 2)
    above = np.clip(rebuild - 1, first, None)
    below = rebuild + 1
    below = np.where(below < h, below, rebuild - 1)
    above = np.where(rebuild - 1 >= 0, above, below)
    out[rebuild] = 0.5 * (out[above] + out[below])
    if np.issubdtype(f.dtype, np.integer):
        info = np.iinfo(f.dtype)
        return np.clip(np.rint(out), info.min, info.max).astype(f.dtype)
    return out.astype(f.dtype)


def split_fields(frame, frame_time, frame_period, top_first=True):
    """The two fields of an interlaced frame as two full-height frames at their own times.

    Returns [(time, image), (time + frame_period / 2, image)]: the first-exposed field
    (top if ``top_first``) at ``frame_time``, the other half a frame later, each rebuilt to
    full height by :func:`deinterlace`.
    """
    order = ("top", "bottom") if top_first else ("bottom", "top")
    return [(frame_time + k * frame_period / 2.0, deinterlace(frame, keep)) for k, keep in enumerate(order)]


@dataclass
class DeinterlaceRun:
    """What :func:`deinterlace_video` did: the interlace report, the frames written
    (path, time, source index, field) and the folder."""

    report: InterlaceReport
    written: list
    out_dir: object


def deinterlace_video(source, out_dir, keep="top", split=False, detect_only=False, topic=None, fps=None,
                      start=None, top_first=True, threshold=COMB_THRESHOLD, min_fraction=0.2, progress=True, warn=print):
    """Detect interlacing in ``source`` (image folder, video file or bag topic; see
    :func:`pipelines.video.sources.iter_frames`; ``fps`` and ``start``, the time of the first frame,
    set the clock of a folder or video file) and write deinterlaced frames.

    Writes ``out_dir/interlace.csv`` (index, name, time, comb_ratio, interlaced) and, unless
    ``detect_only``, PNG frames in ``out_dir/frames/`` with ``out_dir/frames.csv`` (file, frame_time,
    source index, field): one frame per input frame keeping the ``keep`` field, or, with
    ``split``, two per input frame at the field times (:func:`split_fields`; the field period
    is half the source's frame period). Returns a :class:`DeinterlaceRun`.
    """
    from pathlib import Path

    out = Path(out_dir)
    existed = {d: d.exists() for d in (out, out / "frames", out / "interlace.csv", out / "frames.csv")}
    rows, written = [], []
    try:
        return _deinterlace_frames(source, out, rows, written, keep, split, detect_only, topic, fps, start, top_first,
                                   threshold, min_fraction, progress, warn)
    except BaseException:                       # a refused input leaves nothing behind
        for path, *_ in written:
            Path(path).unlink(missing_ok=True)
        for f in (out / "interlace.csv", out / "frames.csv"):
            if not existed[f]:
                f.unlink(missing_ok=True)
        for d in (out / "frames", out):
            if not existed[d] and d.is_dir() and not any(d.iterdir()):
                d.rmdir()
        raise


def _check_frame_size(fr, first):
    """VideoError when frame ``fr`` differs in size or channels from the ``first`` frame."""
    shape, want = fr.image.shape, first.image.shape
    if shape != want:
        def size(sh):
            return f"{sh[1]}×{sh[0]} px" + (f", {sh[2]} channels" if len(sh) > 2 else ", 1 channel")
        raise VideoError(f"{fr.label()}: frame {fr.index} is {size(shape)}, but the first frame ({first.label()}) is "
                         f"{size(want)}: every frame of a video must have one size")


def _deinterlace_frames(source, out, rows, written, keep, split, detect_only, topic, fps, start, top_first, threshold,
                        min_fraction, progress, warn):
    """The body of :func:`deinterlace_video`; ``rows`` and ``written`` are filled as it goes."""
    import csv
    import io as _io

    import cv2
    from tqdm import tqdm

    from ..io import atomic_write
    from .sources import iter_frames

    fields = ("top", "bottom") if top_first else ("bottom", "top")
    first = None
    for fr in tqdm(iter_frames(source, topic=topic, fps=fps, warn=warn, start=start), desc="deinterlace", unit="frame",
                   disable=not progress):
        first = first or fr
        _check_frame_size(fr, first)
        ratio = comb_ratio(fr.image)
        rows.append((fr.index, fr.name, fr.time, ratio, ratio > threshold))
        if detect_only:
            continue
        if split:
            outputs = [(t, img, f) for (t, img), f in zip(split_fields(fr.image, fr.time, 1.0 / fr.fps, top_first),
                                                          fields)]
        else:
            outputs = [(fr.time, deinterlace(fr.image, keep), keep)]
        for t, img, field in outputs:
            ok, png = cv2.imencode(".png", img)
            if not ok:
                raise VideoError(f"frame {fr.index}: could not encode PNG")
            path = out / "frames" / f"{fr.name}_{field}.png"
            atomic_write(path, png.tobytes())
            written.append((path, t, fr.index, field))
    if not rows:
        raise VideoError(f"{source}: no readable frames")
    report = _verdict(np.array([r[3] for r in rows]), threshold, min_fraction)
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["index", "name", "time", "comb_ratio", "interlaced"])
    w.writerows([(i, n, repr(t), f"{r:.6f}", int(flag)) for i, n, t, r, flag in rows])
    atomic_write(out / "interlace.csv", buf.getvalue())
    if written:
        from ..io.frames import write_frames_csv
        write_frames_csv(out / "frames.csv", [w[0].relative_to(out) for w in written], [w[1] for w in written],
                         extra={"source_index": [w[2] for w in written], "field": [w[3] for w in written]})
    return DeinterlaceRun(report, written, out)
