"""Timestamped pose streams as the sync stage sees them: visible samples only, and where one
may interpolate between them.

A tracker pose whose stamp is 0 means "tool not visible" (the stamp-0 rule, stated once in
:mod:`pipelines.io.tum`): such a sample is never used as a pose. Its position in the recorded
order still says something: the tool was hidden between the visible samples on either side, so
no pose may be interpolated across it. When poses come from a TUM file the hidden samples may
simply be missing; the spacing check (``max_gap_s``) then catches the hole.

The readers live in :mod:`pipelines.io`: :func:`read_tracker_tum` here is
``pipelines.io.read_tum(path, keep_hidden=True)``; :func:`read_frame_times` is
:func:`pipelines.io.read_frame_times`.
"""

from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..errors import GeometryError, SyncError
from ..io import HIDDEN_STAMP, FrameTimes, read_frame_times, read_tum, visible_mask
from ..io import poses_at_times as poses_at_frames

__all__ = ["HIDDEN_STAMP", "FrameTimes", "read_frame_times", "poses_at_frames", "read_tracker_tum", "match_stamps",
           "pose_stream", "PoseStream", "pair_poses_by_time", "PosePairing", "STATUSES"]
#: default largest spacing of two samples one may interpolate between, as a multiple of the
#: stream's median spacing (2.5: one lost sample is bridged, two are not)
GAP_FACTOR = 2.5

def match_stamps(times_a, times_b, max_dt):
    """Pair two timestamp arrays one to one: candidate pairs are those within ``max_dt``
    seconds, taken closest first, each stamp used at most once; so no two unpaired stamps are
    within ``max_dt`` of each other. Input order does not matter.

    Returns (M, 2) integer index pairs (into times_a, times_b), sorted by the first index.
    Memory and time grow with the number of candidate pairs, not with len(a) × len(b).
    """
    ta = np.asarray(times_a, dtype=np.float64).ravel()
    tb = np.asarray(times_b, dtype=np.float64).ravel()
    if ta.size == 0 or tb.size == 0:
        return np.zeros((0, 2), dtype=int)
    order = np.argsort(tb, kind="stable")
    sb = tb[order]
    lo = np.searchsorted(sb, ta - max_dt, side="left")
    hi = np.searchsorted(sb, ta + max_dt, side="right")
    ia = np.repeat(np.arange(ta.size), hi - lo)
    jb = order[np.concatenate([np.arange(a, b) for a, b in zip(lo, hi)]).astype(int)] if ia.size else ia
    gap = np.abs(ta[ia] - tb[jb])
    used_a, used_b, pairs = np.zeros(ta.size, bool), np.zeros(tb.size, bool), []
    for k in np.argsort(gap, kind="stable"):
        i, j = ia[k], jb[k]
        if gap[k] <= max_dt and not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            pairs.append((i, j))
    return np.array(sorted(pairs), dtype=int).reshape(-1, 2)


STATUS_OK = "ok"
STATUS_HIDDEN = "hidden"
STATUS_GAP = "gap"
STATUS_OUTSIDE = "outside"
STATUSES = (STATUS_OK, STATUS_HIDDEN, STATUS_GAP, STATUS_OUTSIDE)


@dataclass
class PoseStream:
    """The visible samples of a pose stream, in time order.

    times (N,) seconds, strictly increasing; T (N, 4, 4) rigid poses, metres.
    hidden_between (N − 1,) bool: hidden (stamp-0) samples were recorded between sample i and
    i + 1. max_gap_s: the largest spacing interpolated across. n_hidden: hidden samples removed.
    """

    times: np.ndarray
    T: np.ndarray
    hidden_between: np.ndarray
    max_gap_s: float
    n_hidden: int
    name: str = "stream"

    def __len__(self):
        return len(self.times)

    @property
    def median_dt(self):
        """Median spacing of the visible samples (s)."""
        return float(np.median(np.diff(self.times)))

    def locate(self, query_times):
        """Whether a pose can be interpolated at each query time: an array (M,) of status
        strings, in this order of precedence: 'outside' (before the first or after the last
        visible sample), 'ok' (on a sample), 'hidden' (the bracketing samples straddle hidden
        samples), 'gap' (they are more than ``max_gap_s`` apart), otherwise 'ok'."""
        q = np.atleast_1d(np.asarray(query_times, dtype=np.float64))
        t = self.times
        i = np.clip(np.searchsorted(t, q, side="right") - 1, 0, len(t) - 2)
        on_sample = (q == t[i]) | (q == t[i + 1])
        status = np.full(q.shape, STATUS_OK, dtype="<U7")
        status[(t[i + 1] - t[i] > self.max_gap_s) & ~on_sample] = STATUS_GAP
        status[self.hidden_between[i] & ~on_sample] = STATUS_HIDDEN
        status[~np.isfinite(q) | (q < t[0]) | (q > t[-1])] = STATUS_OUTSIDE
        return status

    def interpolate(self, query_times):
        """Poses (M, 4, 4) at query times that :meth:`locate` calls 'ok' (slerp + linear,
        :func:`pipelines.geometry.interpolate_poses`)."""
        return geometry.interpolate_poses(self.times, self.T, query_times)


def pose_stream(times, T, max_gap_s=None, name="stream"):
    """Validate a recorded pose stream and keep its visible samples.

    times: (N,) seconds in recorded order, ``0`` for a hidden sample; T: (N, 4, 4) poses, metres
    (rows of hidden samples are not looked at). max_gap_s: largest spacing of two visible samples
    that may be interpolated across; None = :data:`GAP_FACTOR` × the median spacing.
    Returns :class:`PoseStream`. Raises SyncError on wrong shapes, NaN stamps, fewer than 2
    visible samples, stamps that do not increase, or a visible pose that is not rigid.
    """
    t = np.asarray(times, dtype=np.float64)
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        raise SyncError(f"{name}: poses must be a numeric (N, 4, 4) array") from None
    if t.ndim != 1 or T.shape != (len(t), 4, 4):
        raise SyncError(f"{name}: expected times (N,) and poses (N, 4, 4), got {t.shape} and {T.shape}")
    if not np.all(np.isfinite(t)):
        raise SyncError(f"{name}: {np.count_nonzero(~np.isfinite(t))} timestamps are NaN or infinite")
    hidden = ~visible_mask(t)
    vis = np.flatnonzero(~hidden)
    if len(vis) == 0:
        raise SyncError(f"{name}: the tool is never visible (all {len(t)} samples are stamped 0 = hidden)")
    if len(vis) < 2:
        raise SyncError(f"{name}: {len(vis)} visible samples (of {len(t)}; stamp 0 = hidden), need at least 2")
    tv = t[vis]
    back = np.flatnonzero(np.diff(tv) <= 0)
    if back.size:
        j = back[0]
        raise SyncError(f"{name}: timestamps must increase; visible sample {vis[j + 1]} at {tv[j + 1]:.6f} s "
                        f"follows {tv[j]:.6f} s ({back.size} such places)")
    try:
        Tv = geometry.check_transform(T[vis], name=f"{name} poses")
    except GeometryError as e:
        raise SyncError(str(e)) from None
    n_hidden_before = np.cumsum(hidden)[vis]
    between = np.diff(n_hidden_before) > 0
    if max_gap_s is None:
        max_gap_s = GAP_FACTOR * float(np.median(np.diff(tv)))
    elif not (np.isfinite(max_gap_s) and max_gap_s > 0):
        raise SyncError(f"{name}: max_gap_s must be a positive number of seconds, got {max_gap_s}")
    return PoseStream(tv, Tv, between, float(max_gap_s), int(hidden.sum()), name)


# --------------------------------------------------------------------------- readers
def read_tracker_tum(path):
    """Read a tracker TUM file (``t tx ty tz qx qy qz qw``, s, m) that may hold hidden samples:
    :func:`pipelines.io.read_tum` with ``keep_hidden=True``. A stamp-0 line is kept, in file
    order, as time 0 with an identity pose, so :func:`pose_stream` knows where the tool was
    hidden; any other malformed line, or visible stamps out of order, raises FileFormatError
    (file, line, reason). Returns a :class:`pipelines.io.PoseTrajectory`."""
    return read_tum(path, keep_hidden=True)


# --------------------------------------------------------------------------- pose pairing by time (hand-eye input)
@dataclass
class PosePairing:
    """Two pose streams paired by nearest timestamp (see :func:`pair_poses_by_time`).

    T_a, T_b (K, 4, 4); times_a, times_b (K,) seconds; index_a, index_b (K,) indices into the
    inputs; dt (K,) = times_b − times_a. unmatched_a, unmatched_b: visible poses of each stream
    left without a partner; invisible_a, invisible_b: poses dropped for a zero timestamp
    (tracker "not visible").
    """

    T_a: np.ndarray
    T_b: np.ndarray
    times_a: np.ndarray
    times_b: np.ndarray
    index_a: np.ndarray
    index_b: np.ndarray
    dt: np.ndarray
    unmatched_a: int
    unmatched_b: int
    invisible_a: int
    invisible_b: int

    def __len__(self):
        return len(self.index_a)


def _check_stream(times, T, name):
    t = np.asarray(times, dtype=np.float64)
    if t.ndim != 1 or not np.all(np.isfinite(t)):
        raise SyncError(f"pairing: {name} times must be a finite 1-D array, got shape {t.shape}")
    T = geometry.check_transform(T, name=f"pairing: {name} poses")
    if T.shape != (len(t), 4, 4):
        raise SyncError(f"pairing: {len(t)} {name} times but poses of shape {T.shape}")
    return t, T


def _smallest_gap(ta, tb):
    """Smallest |ta[i] − tb[j]| over all pairs (seconds)."""
    sb = np.sort(tb)
    k = np.clip(np.searchsorted(sb, ta), 1, len(sb) - 1) if len(sb) > 1 else np.zeros(len(ta), int)
    return float(np.min(np.minimum(np.abs(sb[k] - ta), np.abs(sb[np.maximum(k - 1, 0)] - ta))))


def pair_poses_by_time(times_a: np.ndarray, T_a: np.ndarray, times_b: np.ndarray, T_b: np.ndarray,
                       tolerance_s: float, names: tuple = ("a", "b")) -> "PosePairing":
    """Pair two timestamped pose streams by nearest timestamp within ``tolerance_s`` seconds.

    times_a (Na,), T_a (Na, 4, 4), times_b (Nb,), T_b (Nb, 4, 4). Poses stamped 0 are
    "not visible" and dropped. Pairs are matched one to one by
    :func:`pipelines.sync.streams.match_stamps` (within tolerance_s, closest first). Pairs come
    out in the order of stream a. names: what the two streams are called in messages (e.g. their
    files). Returns a :class:`PosePairing` with the unmatched counts of both sides. Raises
    SyncError if nothing pairs (reports the smallest gap seen).
    """
    na, nb = (str(n) for n in names)
    ta, Ta = _check_stream(times_a, T_a, na)
    tb, Tb = _check_stream(times_b, T_b, nb)
    if not tolerance_s > 0:
        raise SyncError(f"pairing: tolerance_s must be > 0, got {tolerance_s}")
    va, vb = np.flatnonzero(visible_mask(ta)), np.flatnonzero(visible_mask(tb))
    if len(va) == 0 or len(vb) == 0:
        raise SyncError(f"pairing: no visible poses (nonzero stamps): {len(va)} in {na}, {len(vb)} in {nb}")
    pairs = match_stamps(ta[va], tb[vb], tolerance_s)
    if len(pairs) == 0:
        raise SyncError(f"pairing {na} with {nb}: no pose pairs within {tolerance_s:g} s; the smallest time gap is "
                        f"{_smallest_gap(ta[va], tb[vb]):.6g} s (are the clocks offset?)")
    ia, ib = va[pairs[:, 0]], vb[pairs[:, 1]]
    return PosePairing(T_a=Ta[ia], T_b=Tb[ib], times_a=ta[ia], times_b=tb[ib], index_a=ia, index_b=ib,
                       dt=tb[ib] - ta[ia], unmatched_a=int(len(va) - len(ia)), unmatched_b=int(len(vb) - len(ib)),
                       invisible_a=int(len(ta) - len(va)), invisible_b=int(len(tb) - len(vb)))

