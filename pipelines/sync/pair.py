"""Pair video frames with tracker poses, once the clock offset is known.

For a frame stamped t the tracker pose is the one at ``t + offset_s`` (the sign of
:func:`pipelines.sync.estimate_time_offset`), interpolated between the two visible tracker
samples around it (slerp + linear, :func:`pipelines.geometry.interpolate_poses`). A frame gets
no pose, with the reason counted, when that time is

* ``outside`` the visible tracker samples (before the first, after the last);
* ``hidden``: the two samples around it straddle hidden (stamp-0) samples;
* ``gap``: the two samples around it are more than ``max_gap_s`` apart (hidden samples that a
  TUM file simply left out show up this way).

Outputs: a TUM file of the paired poses at the *frame* times (the video clock), and a frame
index CSV ``frame_index,frame_time,tracker_time,status`` with one row per frame.
"""

import csv
import io as _io
from dataclasses import dataclass, field

import numpy as np

from ..errors import SyncError
from ..io import atomic_write, write_tum
from .streams import STATUS_OK, STATUSES, pose_stream, read_frame_times, read_tracker_tum

INDEX_COLUMNS = ("frame_index", "frame_time", "tracker_time", "status")


@dataclass
class PairedFrames:
    """Result of :func:`pair_frames`.

    frame_index (N,) int, frame_times (N,) s, tracker_times (N,) = frame_times + offset_s,
    status (N,) str ('ok', 'hidden', 'gap', 'outside'), for every frame. T (K, 4, 4): the
    interpolated tracker poses of the K frames whose status is 'ok', in frame order (metres).
    counts: frames per status. offset_s, max_gap_s: the settings used.
    """

    frame_index: np.ndarray
    frame_times: np.ndarray
    tracker_times: np.ndarray
    status: np.ndarray
    T: np.ndarray
    offset_s: float
    max_gap_s: float
    counts: dict = field(default_factory=dict)

    @property
    def ok(self):
        """(N,) bool: frames that got a pose."""
        return self.status == STATUS_OK

    def summary(self):
        """One line for a person."""
        drops = ", ".join(f"{self.counts[s]} {s}" for s in STATUSES[1:])
        return (f"{self.counts[STATUS_OK]} of {len(self.status)} frames paired at offset "
                f"{self.offset_s * 1e3:+.2f} ms; "
                f"dropped: {drops} (max gap {self.max_gap_s * 1e3:.1f} ms)")


def pair_frames(frame_times, tracker_times, T_tracker, offset_s, max_gap_s=None, frame_index=None, name="tracker"):
    """The tracker pose of every video frame, interpolated at frame time + offset_s.

    frame_times (N,) s (video clock); tracker_times (M,) s in recorded order, 0 = hidden;
    T_tracker (M, 4, 4) metres (hidden rows are ignored); offset_s: pose_tracker(t + offset_s)
    matches the frame at t. max_gap_s: largest spacing of two tracker samples interpolated
    across (default: 2.5 × the median spacing of the visible samples). frame_index (N,) int:
    frame numbers to carry (default 0..N−1). name: what the tracker stream is (e.g. its file),
    for messages.
    Returns :class:`PairedFrames`. Raises SyncError on bad shapes or NaN (see :func:`pose_stream`).
    """
    ft = np.atleast_1d(np.asarray(frame_times, dtype=np.float64))
    if ft.ndim != 1 or ft.size == 0 or not np.all(np.isfinite(ft)):
        raise SyncError(f"pair_frames: frame_times must be a non-empty (N,) array of finite seconds, "
                        f"got shape {ft.shape}")
    if not np.isfinite(offset_s):
        raise SyncError(f"pair_frames: offset_s must be finite, got {offset_s}")
    idx = np.arange(len(ft)) if frame_index is None else np.asarray(frame_index, dtype=np.int64)
    if idx.shape != ft.shape:
        raise SyncError(f"pair_frames: {len(idx)} frame indices for {len(ft)} frame times")
    stream = pose_stream(tracker_times, T_tracker, max_gap_s, name)
    tq = ft + float(offset_s)
    status = stream.locate(tq)
    ok = status == STATUS_OK
    T = stream.interpolate(tq[ok]) if ok.any() else np.zeros((0, 4, 4))
    counts = {s: int(np.count_nonzero(status == s)) for s in STATUSES}
    return PairedFrames(idx, ft, tq, status, T, float(offset_s), stream.max_gap_s, counts)


def write_paired_tum(path, paired, comment=None):
    """Write the paired tracker poses at the frame times (video clock) as a TUM file."""
    note = (f"tracker poses paired to video frames: the pose at frame_time + offset_s, offset_s = "
            f"{paired.offset_s!r} s, max gap {paired.max_gap_s:.6g} s; {paired.counts[STATUS_OK]} of "
            f"{len(paired.status)} frames")
    return write_tum(path, paired.frame_times[paired.ok], paired.T,
                     comment=note if comment is None else f"{comment}\n{note}")


def write_frame_index(path, paired):
    """Write the frame index CSV: ``frame_index,frame_time,tracker_time,status``, one row per
    frame (seconds; tracker_time = frame_time + offset_s, the time the pose was sought at)."""
    out = _io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(INDEX_COLUMNS)
    for i, f, t, s in zip(paired.frame_index, paired.frame_times, paired.tracker_times, paired.status):
        w.writerow([int(i), repr(float(f)), repr(float(t)), s])
    return atomic_write(path, out.getvalue())


def sync_pair(tracker_path, frames_path, offset_s, tum_out, index_out, max_gap_s=None):
    """``ambfpp sync pair``: read a tracker TUM (stamp-0 lines = hidden) and a frame-times CSV
    (:func:`read_frame_times`), pair them (:func:`pair_frames`), write the paired TUM and the
    frame index CSV. Returns :class:`PairedFrames`."""
    tracker = read_tracker_tum(tracker_path)
    frames = read_frame_times(frames_path)
    paired = pair_frames(frames.times, tracker.times, tracker.T, offset_s, max_gap_s, frames.index,
                         name=str(tracker_path))
    if paired.counts[STATUS_OK] == 0:
        raise SyncError(f"no frame could be paired ({paired.summary()}); check offset_s and that the files "
                        f"share a clock (frames {frames.times[0]:.3f}..{frames.times[-1]:.3f} s)")
    write_paired_tum(tum_out, paired, comment=f"tracker: {tracker_path}, frames: {frames_path}")
    write_frame_index(index_out, paired)
    return paired

