"""TUM pose files: one line per pose, ``t tx ty tz qx qy qz qw`` (seconds, metres, quaternion
xyzw), ``#`` comments; commas may separate the columns.

**The stamp-0 rule** (stated here, applied by every reader of the toolkit): a pose whose stamp is
exactly 0 means "tool not visible" — the Atracsys ROS bridge still publishes a hidden tool, with
``header.stamp`` = 0 — and is never used as a pose, whatever its pose columns hold (the bridge
may write zeros, which are no quaternion). :func:`read_tum` leaves such lines out (counting them
in ``n_hidden``) or, with ``keep_hidden=True``, keeps them in file order at time 0 with an
identity pose, so a stream knows where the tool was hidden; :attr:`PoseTrajectory.visible`
is the mask of the others. The stamps of the visible poses must increase strictly: an earlier
or repeated stamp is an error naming the line (interpolation and pairing by time need order).
"""

import io as _io
import warnings
from dataclasses import dataclass, field
from itertools import chain

import numpy as np

from .. import geometry
from ..errors import FileFormatError, GeometryError
from .base import MAX_ABS_COORDINATE_M, atomic_write, check_coordinates, parse_float, read_lines

TUM_COLUMNS = ("t", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
#: the stamp of a sample whose tool was not visible
HIDDEN_STAMP = 0.0


def visible_mask(times):
    """The stamp-0 rule: True where a stamp says the pose is visible (stamp ≠ 0)."""
    return np.asarray(times, dtype=np.float64) != HIDDEN_STAMP


@dataclass
class PoseTrajectory:
    """Timestamped poses: ``times`` (N,) seconds, ``T`` (N, 4, 4) metres.

    ``skipped`` lists (line number, reason) of lines left out by a lenient read; ``n_hidden``
    counts the hidden (stamp-0) lines of the file, kept or left out. :attr:`visible` is the
    stamp-0 rule applied to ``times``.
    """

    times: np.ndarray
    T: np.ndarray
    skipped: list = field(default_factory=list)
    n_hidden: int = 0

    def __len__(self):
        return len(self.times)

    @property
    def visible(self):
        """(N,) bool: the poses that may be used (stamp ≠ 0)."""
        return visible_mask(self.times)

    def visible_only(self):
        """The trajectory of the visible poses only."""
        v = self.visible
        return PoseTrajectory(self.times[v], self.T[v], list(self.skipped), self.n_hidden)


def _parse_pose(path, lineno, fields):
    values = [parse_float(path, lineno, f, c) for f, c in zip(fields, TUM_COLUMNS)]
    check_coordinates(path, lineno, values[1:4], "tx ty tz")
    try:
        return values[0], geometry.pose_to_transform(values[1:4], values[4:8])
    except GeometryError as e:
        raise FileFormatError(path, lineno, str(e)) from None


def _hidden_stamp(fields):
    try:
        return float(fields[0]) == HIDDEN_STAMP
    except (ValueError, IndexError):
        return False


#: content made of only these characters is parsed by numpy's loadtxt (C): for such tokens it accepts
#: exactly what Python's ``float`` accepts and gives the same (correctly rounded) values; anything
#: else (underscores, inf/nan, other whitespace) goes through ``float`` token by token
_FAST_CHARS = b"0123456789eE+-. \t\n,"


def _fast_values(stripped, linenos):
    """(n, 8) float64 of the content lines when every one is 8 plain decimal numbers, else None."""
    content = "\n".join([stripped[k - 1] for k in linenos])
    try:
        if not linenos or content.encode("ascii").translate(None, _FAST_CHARS):
            return None                            # some other character: the token-by-token path
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            vals = np.loadtxt(_io.StringIO(content.replace(",", " ") if "," in content else content),
                              dtype=np.float64, comments=None, ndmin=2)
    except (UnicodeEncodeError, ValueError):
        return None
    return vals if vals.shape == (len(linenos), 8) else None


def read_tum(path, skip_invalid=False, keep_hidden=False):
    """Read a TUM pose file into a :class:`PoseTrajectory` (format and stamp-0 rule in the
    module docstring).

    path: the file. Strict by default: the first malformed line (wrong column count, text, NaN,
    |coordinate| > 1e4 m, a quaternion that is not unit) raises FileFormatError (file, line,
    what was expected). ``skip_invalid=True`` leaves such lines out and reports them in
    ``skipped`` instead. ``keep_hidden``: keep hidden (stamp-0) lines in place (time 0, identity
    pose) instead of leaving them out. Stamps of visible poses that do not increase strictly
    raise FileFormatError at the first offending line in both modes. The result must hold at
    least one visible pose.

    Vectorised (100 000 lines in well under a second): all lines are parsed at once (numpy's
    ``loadtxt`` when every line is 8 plain decimal numbers, else Python's ``float`` token by
    token), the finite / coordinate / unit-quaternion checks and the quaternion → matrix
    conversion run on all lines together, and only the lines these batch checks flag are re-read
    one by one (:func:`_parse_pose`), so each error is the one that line alone gives, with the
    same message.
    """
    # content_lines' rule (stripped, non-empty, not '#'), in one pass
    stripped = [s.strip() for s in read_lines(path, "a TUM pose file (t tx ty tz qx qy qz qw)")]
    linenos = [k for k, s in enumerate(stripped, 1) if s and s[0] != "#"]
    n = len(linenos)

    def fields(i):
        """The columns of content line i, as the one-line reader splits them."""
        return stripped[linenos[i] - 1].replace(",", " ").split()

    errors = {}                                    # row index -> FileFormatError of that line
    vals = _fast_values(stripped, linenos)
    if vals is not None:                           # every line: 8 plain decimal numbers
        count_ok = parsed = np.ones(n, dtype=bool)
    else:
        rows = [fields(i) for i in range(n)]
        count_ok = np.fromiter((len(r) == 8 for r in rows), dtype=bool, count=n)
        for i in np.flatnonzero(~count_ok):
            errors[int(i)] = FileFormatError(path, linenos[i], f"expected 8 columns ({' '.join(TUM_COLUMNS)}), "
                                                               f"got {len(rows[i])}")
        idx8 = np.flatnonzero(count_ok)
        vals = np.full((n, 8), np.nan)
        parsed = count_ok.copy()
        try:
            vals[idx8] = np.array(list(map(float, chain.from_iterable(rows[i] for i in idx8))),
                                  dtype=np.float64).reshape(-1, 8)
        except ValueError:                         # some token is no number: find the rows
            for i in idx8:
                try:
                    vals[i] = list(map(float, rows[i]))
                except ValueError:
                    parsed[i] = False
    hidden = parsed & (vals[:, 0] == HIDDEN_STAMP)
    for i in np.flatnonzero(count_ok & ~parsed):   # the stamp-0 rule wins over bad pose columns
        if _hidden_stamp(fields(i)):
            hidden[i] = True
    with np.errstate(invalid="ignore"):
        norm = np.linalg.norm(vals[:, 4:8], axis=-1)
        suspect = (~np.all(np.isfinite(vals), axis=1)
                   | (np.abs(vals[:, 1:4]).max(axis=1) > MAX_ABS_COORDINATE_M)
                   | ~(np.abs(norm - 1.0) <= geometry.QUATERNION_TOL * (1 - 1e-9)))
    for i in np.flatnonzero(count_ok & ~hidden & (suspect | ~parsed)):
        try:                                       # the exact one-line checks decide, and word the error
            _parse_pose(path, linenos[i], fields(i))
        except FileFormatError as e:
            errors[int(i)] = e
    valid = count_ok & ~hidden
    valid[list(errors)] = False
    vi = np.flatnonzero(valid)
    tv = vals[vi, 0]
    back = np.flatnonzero(~(tv[1:] > tv[:-1]))
    order_row = int(vi[back[0] + 1]) if back.size else None
    first_error = min(errors) if errors else None
    if not skip_invalid and first_error is not None and (order_row is None or first_error < order_row):
        raise errors[first_error]
    if order_row is not None:
        j = int(vi[back[0]])
        t, last = float(vals[order_row, 0]), float(vals[j, 0])
        raise FileFormatError(path, linenos[order_row], f"stamp {fields(order_row)[0]} "
                              f"{'repeats' if t == last else 'is before'} the stamp {last!r} of line {linenos[j]}: "
                              "TUM poses must be in strictly increasing time order (sort the file, or drop the "
                              "repeated line)")
    n_hidden = int(hidden.sum())
    if not vi.size:
        raise FileFormatError(path, None, "no valid pose lines (expected 't tx ty tz qx qy qz qw'"
                              + (f"; {n_hidden} hidden stamp-0 lines" if n_hidden else "") + ")")
    skipped = [(linenos[i], str(errors[i]).split(": ", 1)[1]) for i in sorted(errors)]
    keep = valid | hidden if keep_hidden else valid
    times = np.where(hidden[keep], HIDDEN_STAMP, vals[keep, 0])
    poses = np.zeros((int(keep.sum()), 4, 4))
    poses[:, 3, 3] = 1.0
    poses[~valid[keep], :3, :3] = np.eye(3)
    # geometry.pose_to_transform without make_transform's re-orthonormalisation (an SVD per pose):
    # quat_to_matrix's rotations (scipy, from checked unit quaternions) are orthonormal to 1e-15
    poses[valid[keep], :3, :3] = geometry.quat_to_matrix(vals[vi, 4:8])
    poses[valid[keep], :3, 3] = vals[vi, 1:4]
    return PoseTrajectory(times, poses, skipped, n_hidden)


def check_stamps(path, times, what="pose"):
    """Raise FileFormatError naming ``path`` unless ``times`` are finite and the visible ones
    (stamp ≠ 0) increase strictly: what :func:`read_tum` (and the frames readers) need."""
    t = np.asarray(times, dtype=np.float64).ravel()
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise FileFormatError(path, None, f"cannot write: {what} {bad[0]} has time {t[bad[0]]!r} "
                              f"({bad.size} not finite)")
    vis = np.flatnonzero(visible_mask(t))
    back = np.flatnonzero(np.diff(t[vis]) <= 0)
    if back.size:
        i, j = vis[back[0]], vis[back[0] + 1]
        raise FileFormatError(path, None, f"cannot write: {what} {j} at {t[j]!r} s does not come after {what} {i} "
                              f"at {t[i]!r} s ({back.size} such places); times must increase strictly")


def write_tum(path, times, T, comment=None):
    """Write poses (N, 4, 4) metres with timestamps (N,) seconds as a TUM file that
    :func:`read_tum` reads back exactly; ``comment`` goes in '#' lines first.

    Only visible poses are written: a time of exactly 0 would read back as "not visible" (the
    stamp-0 rule), so it is refused, as are times that are not finite or do not increase
    strictly, translations that are not finite or beyond 1e4 m (FileFormatError) and rotations
    that are not rigid (GeometryError); nothing is written then.
    """
    times = np.asarray(times, dtype=np.float64).ravel()
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    if times.shape != (len(T),):
        raise ValueError(f"write_tum: {len(times)} times for {len(T)} poses")
    check_stamps(path, times)
    zero = np.flatnonzero(~visible_mask(times))
    if zero.size:
        raise FileFormatError(path, None, f"cannot write: pose {zero[0]} has time 0, which a TUM file means as "
                              "'tool not visible' (the stamp-0 rule); give visible poses times other than 0 "
                              f"({zero.size} such poses)")
    tv = T[:, :3, 3]
    if not np.all(np.isfinite(tv)) or (tv.size and np.abs(tv).max() > MAX_ABS_COORDINATE_M):
        raise FileFormatError(path, None, f"cannot write: a translation is not finite or beyond "
                              f"{MAX_ABS_COORDINATE_M:g} m")
    t, q = geometry.transform_to_pose(T)
    out = _io.StringIO()
    for c in (comment or "").splitlines():
        out.write(f"# {c}\n")
    out.write("# " + " ".join(TUM_COLUMNS) + "  (s, m, quaternion xyzw)\n")
    for ti, pi, qi in zip(times, t, q):
        out.write(" ".join(repr(float(v)) for v in (ti, *pi, *qi)) + "\n")
    return atomic_write(path, out.getvalue())


def poses_at_times(query_times, pose_times, T, tol_s=1e-6):
    """(Q, 4, 4) poses of a trajectory at the query times: for each query the pose whose time
    is within ``tol_s`` seconds (the nearest neighbour in ``pose_times``, which must be
    increasing), NaN where there is none. Used where poses were written at the frame times
    (``sync pair``, ``session build``)."""
    q = np.asarray(query_times, dtype=np.float64)
    pt = np.asarray(pose_times, dtype=np.float64)
    out = np.full((len(q), 4, 4), np.nan)
    nearest = np.searchsorted(pt, q)
    for k, (tq, i) in enumerate(zip(q, nearest)):
        for c in (i - 1, i):
            if 0 <= c < len(pt) and abs(pt[c] - tq) <= tol_s:
                out[k] = T[c]
                break
    return out
