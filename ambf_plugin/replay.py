"""``ambfpp replay``: publish recorded tracker poses (TUM files) as ``geometry_msgs/PoseStamped``
at their recorded rate, the way the Atracsys ROS bridge publishes them live.

One TUM file per tool, one topic per file (e.g. ``/atracsys/Drill/measured_cp``). Several files
are merged in time order and paced in real time from their own stamps (scaled by ``rate``), so
the plugin node, ``rosbag record`` or any other subscriber sees what it would see from the
tracker. ``header.stamp`` is the time of publication (``rospy.Time.now()``), not the recorded
stamp; a hidden sample — a stamp-0 line in the file, or a sample inside a ``hide`` interval —
goes out with ``header.stamp`` = 0, as the bridge publishes a tool it cannot see.

:func:`replay_schedule` (pure numpy, no ROS) decides what is published when;
:func:`replay_files` runs the rospy node.
"""

import sys
import time
from dataclasses import dataclass

import numpy as np

from pipelines.errors import PluginError

#: how often (wall seconds) replay_files prints a progress line
PROGRESS_EVERY_S = 5.0
#: a publisher's outgoing queue (messages per subscriber connection): 1.5 s of one tool at the
#: fusionTrack's 335 Hz, so a subscriber that stalls briefly loses nothing and a dead one does not
#: block the replay (queue_size=None would publish synchronously and block on it)
QUEUE_SIZE = 500
#: longest wait (wall seconds, after the rate) between two consecutive poses that load_replay
#: accepts by default: a longer gap is most often a broken stamp (a 1e6 s jump would replay for
#: 11 days); ``max_gap_s=None`` (CLI ``--max-gap inf``) accepts any
MAX_GAP_S = 5.0


@dataclass
class ReplaySchedule:
    """What :func:`replay_files` publishes, in publication order (N messages).

    offset_s (N,): seconds after the first visible stamp of all files, in recorded time (divide by
    the rate for wall time); stream (N,) int: index of the file/topic; T (N, 4, 4): pose, metres;
    hidden (N,) bool: published with stamp 0; loop_gap_s: the pause between the last message and
    the first when looping (the median sample spacing of the files).
    """

    offset_s: np.ndarray
    stream: np.ndarray
    T: np.ndarray
    hidden: np.ndarray
    loop_gap_s: float

    def __len__(self):
        return len(self.offset_s)

    @property
    def duration_s(self):
        """Recorded time from the first message to the last (s)."""
        return float(self.offset_s[-1] - self.offset_s[0]) if len(self) else 0.0


@dataclass
class ReplayResult:
    """Summary of a replay: published (n_topics,) messages per topic, n_hidden of them with stamp 0,
    wall_s seconds from the first publication to the last, loops completed passes over the files."""

    topics: list
    published: np.ndarray
    n_hidden: int
    wall_s: float
    loops: int

    def summary(self):
        total = int(self.published.sum())
        rate = (total - 1) / self.wall_s if self.wall_s > 0 and total > 1 else 0.0
        per = ", ".join(f"{t} {n}" for t, n in zip(self.topics, self.published))
        return (f"replay: published {total} poses ({self.n_hidden} hidden) in {self.wall_s:.2f} s "
                f"({rate:.1f} msg/s, {self.loops} full pass{'es' if self.loops != 1 else ''}): {per}")


def _recorded_times(times, name):
    """Times for every line of one file: visible stamps as they are; a hidden line (stamp 0) gets a
    time interpolated by line position between its visible neighbours (extrapolated at the ends
    with the median spacing), so it is published where it was recorded."""
    t = np.asarray(times, dtype=np.float64)
    vis = np.flatnonzero(t != 0.0)
    if vis.size == 0:
        raise PluginError(f"{name}: no visible sample (every stamp is 0); nothing to pace the replay by")
    tv = t[vis]
    back = np.flatnonzero(np.diff(tv) < 0)
    if back.size:
        j = back[0]
        raise PluginError(f"{name}: stamps must not decrease; sample {vis[j + 1] + 1} at {tv[j + 1]:.6f} s "
                          f"follows {tv[j]:.6f} s ({back.size} such places)")
    dt = float(np.median(np.diff(tv))) if vis.size > 1 else 0.0
    idx = np.arange(t.size, dtype=np.float64)
    out = np.interp(idx, vis, tv)
    out = np.where(idx < vis[0], tv[0] - (vis[0] - idx) * dt, out)
    out = np.where(idx > vis[-1], tv[-1] + (idx - vis[-1]) * dt, out)
    return out, dt


def replay_schedule(trajectories, hide=None, names=None):
    """Merge pose streams into one publication schedule.

    trajectories: list of :class:`pipelines.io.PoseTrajectory` (times (n,) seconds, 0 = hidden
    sample, as ``pipelines.io.read_tum(path, keep_hidden=True)`` keeps them; T (n, 4, 4) metres), one per
    topic. hide: list of (start_s, end_s) intervals, seconds after the first visible stamp of all
    files (recorded time), during which every sample is published as hidden. names: labels for
    messages (default "stream i").

    Returns :class:`ReplaySchedule`, sorted by time (stable: equal stamps keep file order).
    Raises PluginError on an empty list, a file without visible samples, decreasing stamps or a
    malformed interval.
    """
    if not trajectories:
        raise PluginError("replay: no pose files given")
    names = names or [f"stream {i}" for i in range(len(trajectories))]
    intervals = np.asarray(hide if hide else np.zeros((0, 2)), dtype=np.float64)
    if intervals.ndim != 2 or intervals.shape[1] != 2:
        raise PluginError(f"replay: hide intervals must be (start_s, end_s) pairs, got shape {intervals.shape}")
    bad = ~np.all(np.isfinite(intervals), axis=1) | (intervals[:, 1] <= intervals[:, 0])
    if bad.any():
        s, e = intervals[np.flatnonzero(bad)[0]]
        raise PluginError(f"replay: hide interval ({s}, {e}) must have finite start < end (seconds from the first stamp)")
    times, streams, poses, hidden, spacings = [], [], [], [], []
    for i, (traj, name) in enumerate(zip(trajectories, names)):
        t, dt = _recorded_times(traj.times, name)
        times.append(t)
        streams.append(np.full(t.size, i))
        poses.append(np.asarray(traj.T, dtype=np.float64).reshape(-1, 4, 4))
        hidden.append(np.asarray(traj.times) == 0.0)
        spacings.append(dt)
    t = np.concatenate(times)
    t0 = min(float(np.min(ti[np.asarray(tr.times) != 0.0])) for ti, tr in zip(times, trajectories))
    order = np.argsort(t, kind="stable")
    offset = t[order] - t0
    in_hide = ((offset[:, None] >= intervals[:, 0]) & (offset[:, None] < intervals[:, 1])).any(axis=1)
    return ReplaySchedule(offset_s=offset, stream=np.concatenate(streams)[order], T=np.concatenate(poses)[order],
                          hidden=np.concatenate(hidden)[order] | in_hide, loop_gap_s=float(np.median(spacings)))


@dataclass
class ReplayPlan:
    """What :func:`replay_files` publishes, loaded from TUM files: ``schedule`` (:class:`ReplaySchedule`)
    and, in its order, ``t_xyz`` (N, 3) metres and ``q_xyzw`` (N, 4) unit quaternions with w >= 0
    (identity for hidden samples)."""

    schedule: ReplaySchedule
    t_xyz: np.ndarray
    q_xyzw: np.ndarray


def _rigid_to_pose(T):
    """(t (N, 3), q_xyzw (N, 4), w >= 0) of transforms that are rigid already (from read_tum): one
    batched scipy conversion, without geometry.transform_to_pose's re-check (an SVD per pose)."""
    from scipy.spatial.transform import Rotation
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat() if len(T) else np.zeros((0, 4))
    return T[:, :3, 3].copy(), np.where(q[:, 3:4] < 0, -q, q)


def _line_of(path, sample):
    """Line number (1-based) of the ``sample``-th pose line of a TUM file read strictly with
    ``keep_hidden=True`` (one sample per content line, read_tum's rule)."""
    from pipelines.io.base import content_lines
    rows = content_lines(path, "a TUM file")
    return rows[sample][0] if 0 <= sample < len(rows) else None


def _check_gaps(tum_paths, trajectories, schedule, rate, max_gap_s):
    """FileFormatError (file, line) at the first pose that would be published more than
    ``max_gap_s`` wall seconds after the one before it (recorded gap / rate)."""
    from pipelines.errors import FileFormatError
    if max_gap_s is None or not np.isfinite(max_gap_s):
        return
    hint = f"replay refuses waits over {max_gap_s:g} s (--max-gap S allows longer ones, --max-gap inf any)"
    for path, traj in zip(tum_paths, trajectories):      # within one file: name both lines
        t = np.asarray(traj.times, dtype=np.float64)
        vis = np.flatnonzero(t != 0.0)
        far = np.flatnonzero(np.diff(t[vis]) / rate > max_gap_s)
        if far.size:
            j = far[0]
            a, b = vis[j], vis[j + 1]
            raise FileFormatError(path, _line_of(path, b), f"stamp {t[b]:.6f} s comes {t[b] - t[a]:.6g} s after the "
                                  f"previous pose (line {_line_of(path, a)}): the replay would wait "
                                  f"{(t[b] - t[a]) / rate:.6g} s; {hint}")
    far = np.flatnonzero(np.diff(schedule.offset_s) / rate > max_gap_s)
    if far.size:                                          # between files: no file has poses in the gap
        k = far[0]
        gap = schedule.offset_s[k + 1] - schedule.offset_s[k]
        a, b = tum_paths[schedule.stream[k]], tum_paths[schedule.stream[k + 1]]
        raise FileFormatError(b, None, f"its poses continue {gap:.6g} s after the last pose before them (in {a}): "
                              f"the replay would wait {gap / rate:.6g} s with nothing to publish; {hint}")


def load_replay(tum_paths, hide=None, rate=1.0, max_gap_s=MAX_GAP_S) -> ReplayPlan:
    """Read TUM pose files and build what :func:`replay_files` publishes (no ROS).

    tum_paths: TUM files (``t tx ty tz qx qy qz qw``: s, m, xyzw; stamp-0 lines are hidden samples),
    read with :func:`pipelines.io.read_tum` (``keep_hidden=True``): every check and error message
    (file and line) is that reader's. hide: (start_s, end_s) intervals as in :func:`replay_schedule`.
    rate: the playback speed factor; max_gap_s: longest wall-clock wait between two consecutive
    poses (recorded gap / rate) accepted, None for no limit (default :data:`MAX_GAP_S`).
    Vectorised: 100 000 lines load in a fraction of a second (``bench/replay_load.py``).
    Returns :class:`ReplayPlan`. Raises FileFormatError for a malformed file or a gap over
    ``max_gap_s`` (file and line), PluginError as :func:`replay_schedule`.
    """
    from pipelines.io import read_tum
    trajectories = [read_tum(p, keep_hidden=True) for p in tum_paths]
    schedule = replay_schedule(trajectories, hide=hide, names=[str(p) for p in tum_paths])
    _check_gaps(tum_paths, trajectories, schedule, rate, max_gap_s)
    t_xyz, q_xyzw = _rigid_to_pose(schedule.T)
    return ReplayPlan(schedule, t_xyz, q_xyzw)


def is_legal_topic(name):
    """True for a legal ROS graph resource name usable as a topic (rosgraph.names.is_legal_name,
    not empty)."""
    try:
        from rosgraph.names import is_legal_name
    except ImportError:                                   # the same rule, without ROS installed
        import re

        def is_legal_name(n):
            m = re.match(r"^[\~\/A-Za-z][\w\/]*$", n)
            return m is not None and m.group(0) == n and "//" not in n
    return isinstance(name, str) and name != "" and bool(is_legal_name(name))


def _check_arguments(tum_paths, topics, rate, start_delay, wait_subscribers, max_gap_s=None):
    if not tum_paths:
        raise PluginError("replay: give at least one TUM file")
    if topics is None or len(topics) != len(tum_paths):
        raise PluginError(f"replay: one topic per TUM file; got {len(tum_paths)} file(s) and "
                          f"{0 if topics is None else len(topics)} topic(s)")
    for t in topics:
        if not is_legal_topic(t):
            raise PluginError(f"replay: --topic {t!r}: not a legal ROS topic name (letters, digits, '_' and '/', "
                              "starting with a letter or '/', e.g. /atracsys/Drill/measured_cp)")
    if len(set(topics)) != len(topics):
        raise PluginError(f"replay: topics must differ, got {list(topics)}")
    if max_gap_s is not None and not (max_gap_s > 0):
        raise PluginError(f"replay: max_gap_s must be > 0 s (or None / inf for no limit), got {max_gap_s}")
    if not (np.isfinite(rate) and rate > 0):
        raise PluginError(f"replay: rate must be a positive speed factor, got {rate}")
    if not (np.isfinite(start_delay) and start_delay >= 0):
        raise PluginError(f"replay: start_delay must be >= 0 s, got {start_delay}")
    if wait_subscribers < 0:
        raise PluginError(f"replay: wait_subscribers must be >= 0, got {wait_subscribers}")


def _wait_for_subscribers(publishers, count, timeout_s):
    """Block until every publisher has ``count`` subscriber connections (polling, 10 ms)."""
    import rospy
    deadline = time.monotonic() + timeout_s
    while not rospy.is_shutdown():
        have = [p.get_num_connections() for p in publishers]
        if min(have) >= count:
            return
        if time.monotonic() > deadline:
            missing = [p.resolved_name for p, n in zip(publishers, have) if n < count]
            raise PluginError(f"replay: fewer than {count} subscriber(s) after {timeout_s:.0f} s on {', '.join(missing)}")
        time.sleep(0.01)


def replay_files(tum_paths, topics, rate=1.0, loop=False, frame_id="tracker", hide=None, start_delay=0.5,
                 wait_subscribers=0, wait_timeout_s=30.0, node_name="ambfpp_replay", out=None, max_gap_s=MAX_GAP_S):
    """Publish TUM pose files as ``geometry_msgs/PoseStamped`` at their recorded rate (a rospy node).

    tum_paths: TUM files (``t tx ty tz qx qy qz qw``, s, m; stamp-0 lines are hidden samples), one
    per topic in ``topics``. rate: speed factor (2 = twice as fast). loop: start again after the
    last pose, until the node is shut down (Ctrl-C). frame_id: ``header.frame_id``. hide: (start_s,
    end_s) intervals, seconds after the first stamp, published with ``header.stamp`` = 0.
    start_delay: seconds to wait after advertising, for subscribers to connect. wait_subscribers:
    before that, wait until every topic has this many subscribers (at most ``wait_timeout_s``).
    node_name: base name of the (anonymous) node. out: stream for progress lines (stdout).
    max_gap_s: longest wait between two consecutive poses accepted (see :func:`load_replay`).
    Topics must be legal ROS names; both are checked before any node starts.

    Every other ``header.stamp`` is the time of publication, ``rospy.Time.now()``. Publication
    times follow the files' stamps to within the scheduler's jitter (sub-millisecond here); when a
    pose is late it goes out at once and the next keeps its own schedule, so errors never add up.
    Returns :class:`ReplayResult` (and prints it). Raises PluginError if the files and topics do
    not pair up, a file cannot be paced, or no ROS master answers.
    """
    out = out or sys.stdout
    _check_arguments(tum_paths, topics, rate, start_delay, wait_subscribers, max_gap_s)
    plan = load_replay(tum_paths, hide=hide, rate=rate, max_gap_s=max_gap_s)
    schedule, t_xyz, q_xyzw = plan.schedule, plan.t_xyz, plan.q_xyzw

    import rosgraph
    import rospy
    from geometry_msgs.msg import PoseStamped
    if not rosgraph.is_master_online():
        raise PluginError(f"replay: no ROS master at {rosgraph.get_master_uri()} (start roscore, or set ROS_MASTER_URI)")
    rospy.init_node(node_name, anonymous=True)
    pubs = [rospy.Publisher(topic, PoseStamped, queue_size=QUEUE_SIZE) for topic in topics]
    if wait_subscribers:
        _wait_for_subscribers(pubs, wait_subscribers, wait_timeout_s)
    time.sleep(start_delay)
    period = schedule.duration_s + schedule.loop_gap_s
    print(f"replay: {len(schedule)} poses from {len(tum_paths)} file(s) over {schedule.duration_s:.2f} s "
          f"(x{rate:g}{', looping' if loop else ''}) on {', '.join(topics)}", file=out, flush=True)

    published = np.zeros(len(topics), dtype=int)
    n_hidden, loops, k = 0, 0, 0
    msg = PoseStamped()
    msg.header.frame_id = frame_id
    start = time.monotonic()
    first = last = None
    next_report = start + PROGRESS_EVERY_S
    try:
        while not rospy.is_shutdown():
            target = start + (loops * period + schedule.offset_s[k] - schedule.offset_s[0]) / rate
            delay = target - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if rospy.is_shutdown():
                break
            hidden = bool(schedule.hidden[k])
            msg.header.stamp = rospy.Time(0) if hidden else rospy.Time.now()
            p, o = msg.pose.position, msg.pose.orientation
            p.x, p.y, p.z = t_xyz[k]
            o.x, o.y, o.z, o.w = q_xyzw[k]
            pubs[schedule.stream[k]].publish(msg)
            last = time.monotonic()
            first = first or last
            published[schedule.stream[k]] += 1
            n_hidden += hidden
            if last >= next_report:
                print(f"replay: {last - start:.1f} s, {published.sum()} poses", file=out, flush=True)
                next_report += PROGRESS_EVERY_S
            k += 1
            if k == len(schedule):
                loops += 1
                k = 0
                if not loop:
                    break
    except KeyboardInterrupt:
        pass
    result = ReplayResult(list(topics), published, n_hidden, (last - first) if first else 0.0, loops)
    print(result.summary(), file=out, flush=True)
    return result
