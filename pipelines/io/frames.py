"""Frame lists: which image is which video frame, and when it was taken.

* Frames CSV (:func:`read_frames_csv`, :func:`write_frames_csv`): header with at least ``file``
  (image path, relative to the CSV's folder) and ``frame_time`` (seconds), as ``ambfpp video
  deinterlace`` writes it (other columns, e.g. ``source_index,field``, are kept out of the way).
* Frame times CSV (:func:`read_frame_times`): either a header naming a ``frame_time`` column
  and optionally ``frame_index`` (integers) — a frames CSV or the frame index CSV of ``sync
  pair`` read this way — or no header and one time per line.

``#`` lines are comments. Frame times must be finite and strictly increasing (a frame list out
of order would pair poses with the wrong frames); a problem raises FileFormatError naming the
file, the line and what was expected.
"""

import csv
import io as _io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from .base import atomic_write, content_lines

FRAMES_COLUMNS = ("file", "frame_time")


def _fields(text):
    return [c.strip() for c in next(csv.reader([text]))]


def _check_order(path, lineno, t, last):
    if last is not None and not t > last[0]:
        raise FileFormatError(path, lineno, f"frame_time {t!r} {'repeats' if t == last[0] else 'is before'} the time "
                              f"{last[0]!r} of line {last[1]}: frame times must increase strictly "
                              "(sort the rows by frame_time)")


def read_frames_csv(path, with_lines=False):
    """Read a frames CSV (see the module docstring). Returns (paths (list of Path, resolved
    against the CSV's folder), times (F,) seconds) and, with ``with_lines``, also the line
    number of each frame (list of int), for messages about a frame."""
    path = Path(path)
    rows = content_lines(path, "a frames CSV (file,frame_time)")
    if not rows:
        raise FileFormatError(path, None, "empty: expected a header with file,frame_time")
    header = _fields(rows[0][1])
    for col in FRAMES_COLUMNS:
        if col not in header:
            raise FileFormatError(path, rows[0][0], f"header is missing column {col} (got {','.join(header)})")
    fcol, tcol = header.index("file"), header.index("frame_time")
    files, times, lines, last = [], [], [], None
    for lineno, line in rows[1:]:
        r = _fields(line)
        if len(r) != len(header):
            raise FileFormatError(path, lineno, f"expected {len(header)} fields, got {len(r)}")
        try:
            t = float(r[tcol])
        except ValueError:
            raise FileFormatError(path, lineno, f"frame_time: expected a number, got {r[tcol]!r}") from None
        if not np.isfinite(t):
            raise FileFormatError(path, lineno, f"frame_time: expected a finite number, got {r[tcol]!r}")
        if not r[fcol]:
            raise FileFormatError(path, lineno, "file: expected an image path, got an empty field")
        _check_order(path, lineno, t, last)
        last = (t, lineno)
        files.append(path.parent / r[fcol])
        times.append(t)
        lines.append(lineno)
    if not files:
        raise FileFormatError(path, None, "no frames after the header")
    return (files, np.array(times), lines) if with_lines else (files, np.array(times))


def write_frames_csv(path, files, times, extra=None):
    """Write a frames CSV that :func:`read_frames_csv` reads back: ``file,frame_time`` and then
    the ``extra`` columns (name → (F,) values), one row per frame.

    files: (F,) image paths, written relative to the CSV's folder (POSIX separators) when they
    lie under it, else as given; times: (F,) seconds, finite and strictly increasing (else
    FileFormatError, nothing written). Returns the path.
    """
    path = Path(path)
    times = np.asarray(times, dtype=np.float64).ravel()
    if len(files) != len(times):
        raise ValueError(f"write_frames_csv: {len(files)} files for {len(times)} times")
    bad = np.flatnonzero(~np.isfinite(times))
    if bad.size:
        raise FileFormatError(path, None, f"cannot write: frame {bad[0]} has time {times[bad[0]]!r}")
    back = np.flatnonzero(np.diff(times) <= 0)
    if back.size:
        raise FileFormatError(path, None, f"cannot write: frame {back[0] + 1} at {times[back[0] + 1]!r} s does not "
                              f"come after frame {back[0]} at {times[back[0]]!r} s; frame times must increase strictly")
    extra = dict(extra or {})
    out = _io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow([*FRAMES_COLUMNS, *extra])
    base = path.parent.resolve()
    for k, (f, t) in enumerate(zip(files, times)):
        p = Path(f)
        if p.is_absolute() or os.path.isabs(str(f)):
            try:
                p = p.resolve().relative_to(base)
            except ValueError:
                pass
        w.writerow([p.as_posix(), repr(float(t)), *(v[k] for v in extra.values())])
    return atomic_write(path, out.getvalue())


@dataclass
class FrameTimes:
    """Frame timestamps: ``index`` (N,) int frame numbers, ``times`` (N,) seconds."""

    index: np.ndarray
    times: np.ndarray

    def __len__(self):
        return len(self.times)


def read_frame_times(path):
    """Read frame timestamps from a CSV file (see the module docstring). Returns
    :class:`FrameTimes`; raises FileFormatError naming the line on anything else (text where a
    number belongs, NaN, a time that does not increase)."""
    rows = content_lines(path, "a CSV of frame times")
    if not rows:
        raise FileFormatError(path, None, "no frame times (expected a 'frame_time' column or one time per line)")
    first = _fields(rows[0][1])
    try:
        float(first[0])
        header = None
    except ValueError:
        header = first
    if header is not None:
        if "frame_time" not in header:
            raise FileFormatError(path, rows[0][0], f"header must name a 'frame_time' column, got {','.join(header)}")
        tcol = header.index("frame_time")
        icol = header.index("frame_index") if "frame_index" in header else None
        rows = rows[1:]
    else:
        tcol, icol = 0, None
    width = len(header) if header is not None else 1
    index, times, last = [], [], None
    for k, (lineno, text) in enumerate(rows):
        fields = _fields(text)
        if len(fields) != width:
            raise FileFormatError(path, lineno, f"expected {width} field(s), got {len(fields)}")
        try:
            t = float(fields[tcol])
            index.append(int(fields[icol]) if icol is not None else k)
        except ValueError:
            raise FileFormatError(path, lineno, f"expected a number, got {text!r}") from None
        if not np.isfinite(t):
            raise FileFormatError(path, lineno, f"frame_time must be finite, got {fields[tcol]!r}")
        _check_order(path, lineno, t, last)
        last = (t, lineno)
        times.append(t)
    if not times:
        raise FileFormatError(path, None, "no frame times after the header")
    return FrameTimes(np.array(index, dtype=np.int64), np.array(times))
