"""Tracker streams and recordings of the synthetic session: 100 Hz samples with noise and
hidden intervals, ROS 1 bags (rosbags) and TUM files.

Times are integer nanoseconds until they are written; a stamp in seconds is always
``sec + nanosec · 1e-9`` with float64 arithmetic, the expression :func:`pipelines.bag.stamp_seconds`
uses, so a stamp read from the bag equals the one in the TUM file bit for bit.

Tracker model (a fusionTrack 500 class tracker behind the cisst/SAW Atracsys ROS bridge):

* one sample per tool every 10 ms, each stamp jittered uniformly by ±0.15 ms;
* a visible sample is the true pose perturbed by independent Gaussian noise,
  δ = [δt, δφ] with σ = 0.03 mm per axis and 0.015° per axis, applied as
  :func:`pipelines.geometry.perturb` (tracker frame, rotation about the marker origin);
* a hidden sample is still published, with header stamp 0 and the last published pose (all
  zeros before the first visible sample): how the bridge reports a tool it does not see.
"""

from dataclasses import dataclass, field

import numpy as np

from pipelines import geometry as g
from pipelines.io import write_tum

NS = 1_000_000_000
RATE_HZ = 100
PERIOD_NS = NS // RATE_HZ
STAMP_JITTER_NS = 150_000
SIGMA_T_M = 3.0e-5
SIGMA_R_DEG = 0.015
SPORADIC_DROPOUT = 0.003
HIDDEN_INTERVAL_S = (0.04, 0.15)


def ns_to_s(ns):
    """Seconds (float64) of integer nanoseconds, as ``sec + nanosec * 1e-9`` (scalar or array)."""
    ns = np.asarray(ns, dtype=np.int64)
    return (ns // NS).astype(np.float64) + (ns % NS).astype(np.float64) * 1e-9


def sample_stamps(start_ns, duration_s, rng):
    """Tracker stamps (N,) int64 ns: one every 10 ms from ``start_ns`` over ``duration_s``, jittered."""
    n = int(round(duration_s * RATE_HZ)) + 1
    jitter = rng.integers(-STAMP_JITTER_NS, STAMP_JITTER_NS + 1, n)
    return start_ns + np.arange(n, dtype=np.int64) * PERIOD_NS + jitter


@dataclass
class ToolStream:
    """One tool's samples in one sequence.

    state: 'moving', 'static' or 'absent' (never seen: every sample hidden). stamps_ns (N,)
    nominal sample stamps; visible (N,) bool; T_true (N, 4, 4) T_tracker_tool or None when
    absent; T_pub (N, 4, 4) what the bridge publishes (noisy pose; hidden: the last published
    pose, zeros before the first); intervals: [(first, last)] stamps (ns) of the hidden runs
    that were planned (sporadic single drops not included).
    """

    tool: str
    state: str
    stamps_ns: np.ndarray
    visible: np.ndarray
    T_true: np.ndarray
    T_pub: np.ndarray
    intervals: list = field(default_factory=list)

    @property
    def n_hidden(self):
        return int((~self.visible).sum())


def hidden_runs(u, n_intervals, rng):
    """Hidden mask (N,) over sample times u (s): ``n_intervals`` runs of 40–150 ms placed in the
    middle 80 % of the span, plus sporadic single drops (rate 0.3 %)."""
    hidden = rng.random(len(u)) < SPORADIC_DROPOUT
    span = u[-1] - u[0]
    for _ in range(n_intervals):
        length = rng.uniform(*HIDDEN_INTERVAL_S)
        start = rng.uniform(u[0] + 0.1 * span, u[0] + 0.9 * span - length)
        hidden |= (u >= start) & (u <= start + length)
    return hidden


def _runs(mask):
    """[(first, last)] index pairs of the runs of True in ``mask``."""
    padded = np.concatenate([[False], mask, [False]])
    d = np.diff(padded.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1))


def make_stream(tool, state, stamps_ns, T_true, rng_hidden, rng_noise, n_intervals=0):
    """A :class:`ToolStream`: the true poses T_true (N, 4, 4) (None when absent) sampled at
    ``stamps_ns`` with noise and hidden samples (see the module docstring)."""
    n = len(stamps_ns)
    u = (stamps_ns - stamps_ns[0]) * 1e-9
    if state == "absent":
        return ToolStream(tool, state, stamps_ns, np.zeros(n, bool), None, np.zeros((n, 4, 4)))
    hidden = hidden_runs(u, n_intervals if state == "moving" else 0, rng_hidden)
    delta = np.concatenate([rng_noise.normal(0.0, SIGMA_T_M, (n, 3)),
                            rng_noise.normal(0.0, np.deg2rad(SIGMA_R_DEG), (n, 3))], axis=1)
    T_meas = g.perturb(T_true, delta)
    T_pub = np.zeros((n, 4, 4))
    last = None
    for i in range(n):
        if not hidden[i]:
            last = T_meas[i]
        if last is not None:
            T_pub[i] = last
    runs = [(int(stamps_ns[a]), int(stamps_ns[b])) for a, b in _runs(hidden) if b > a]
    return ToolStream(tool, state, stamps_ns, ~hidden, T_true, T_pub, runs)


# --------------------------------------------------------------------------- ROS 1 bag
class BagRecorder:
    """A ROS 1 bag written with rosbags (Stores.ROS1_NOETIC) in record-time order.

    Tracker topics ``/atracsys/<Tool>/measured_cp`` (geometry_msgs/PoseStamped, frame_id
    'tracker') and the image topics ``/microscope/<left|right>/image_raw/compressed``
    (sensor_msgs/CompressedImage, format 'png', bgr8). Tracker messages are queued with
    :meth:`queue_tracker` and written, merged by record time, as images arrive
    (:meth:`write_images`) and at :meth:`close`.
    """

    IMAGE_TOPIC = "/microscope/{}/image_raw/compressed"
    POSE_TOPIC = "/atracsys/{}/measured_cp"

    def __init__(self, path, tools, cameras=()):
        from rosbags.rosbag1 import Writer
        from rosbags.typesys import Stores, get_typestore
        self.ts = ts = get_typestore(Stores.ROS1_NOETIC)
        self.types = {k: ts.types[k] for k in ("geometry_msgs/msg/PoseStamped", "std_msgs/msg/Header",
                                               "builtin_interfaces/msg/Time", "geometry_msgs/msg/Pose",
                                               "geometry_msgs/msg/Point", "geometry_msgs/msg/Quaternion",
                                               "sensor_msgs/msg/CompressedImage")}
        self.writer = Writer(path)
        self.writer.open()
        self.conns = {}
        for tool in tools:
            self.conns[tool] = self.writer.add_connection(self.POSE_TOPIC.format(tool), "geometry_msgs/msg/PoseStamped",
                                                          typestore=ts)
        for cam in cameras:
            self.conns[cam] = self.writer.add_connection(self.IMAGE_TOPIC.format(cam), "sensor_msgs/msg/CompressedImage",
                                                         typestore=ts)
        self.seq = {k: 0 for k in self.conns}
        self.queue = []
        self.next = 0
        self._sorted = False

    def _header(self, key, stamp_ns, frame_id):
        T = self.types
        stamp = T["builtin_interfaces/msg/Time"](sec=int(stamp_ns // NS), nanosec=int(stamp_ns % NS))
        header = T["std_msgs/msg/Header"](seq=self.seq[key], stamp=stamp, frame_id=frame_id)
        self.seq[key] += 1
        return header

    def queue_tracker(self, stream, latency_ns, order):
        """Queue every sample of a :class:`ToolStream`, recorded ``latency_ns`` after its
        nominal stamp (``order`` separates tools recorded in the same instant)."""
        T = self.types
        pos, quat = stream.T_pub[:, :3, 3], np.zeros((len(stream.stamps_ns), 4))
        ok = stream.T_pub[:, 3, 3] == 1.0
        if ok.any():
            quat[ok] = g.matrix_to_quat(stream.T_pub[ok, :3, :3])
        for i, t_ns in enumerate(stream.stamps_ns):
            stamp = int(t_ns) if stream.visible[i] else 0
            pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](*map(float, pos[i])),
                                               orientation=T["geometry_msgs/msg/Quaternion"](*map(float, quat[i])))
            msg = T["geometry_msgs/msg/PoseStamped"](header=self._header(stream.tool, stamp, "tracker"), pose=pose)
            raw = self.ts.serialize_ros1(msg, "geometry_msgs/msg/PoseStamped")
            self.queue.append((int(t_ns) + latency_ns + order, stream.tool, raw))
        self._sorted = False

    def _flush(self, until_ns):
        if not self._sorted:
            if self.next:
                raise RuntimeError("BagRecorder: tracker messages must all be queued before the first image")
            self.queue.sort(key=lambda e: (e[0], e[1]))
            self._sorted = True
        while self.next < len(self.queue) and self.queue[self.next][0] <= until_ns:
            t, key, raw = self.queue[self.next]
            self.writer.write(self.conns[key], t, raw)
            self.next += 1

    def write_images(self, record_ns, stamp_ns, pngs):
        """Write one stereo pair (``pngs``: camera → PNG bytes) with header stamp ``stamp_ns``
        (video clock), recorded at ``record_ns``, after the tracker messages recorded before."""
        self._flush(record_ns)
        T = self.types
        for cam, data in pngs.items():
            msg = T["sensor_msgs/msg/CompressedImage"](header=self._header(cam, stamp_ns, f"microscope_{cam}"),
                                                        format="png", data=np.frombuffer(data, dtype=np.uint8))
            self.writer.write(self.conns[cam], record_ns, self.ts.serialize_ros1(msg, "sensor_msgs/msg/CompressedImage"))

    def close(self):
        self._flush(np.iinfo(np.int64).max)
        self.writer.close()


def write_measured_tum(path, stream, sequence):
    """The visible samples of a stream as TUM (tracker clock); hidden samples left out."""
    vis = stream.visible
    write_tum(path, ns_to_s(stream.stamps_ns[vis]), stream.T_pub[vis],
              comment=f"/atracsys/{stream.tool}/measured_cp in {sequence}: T_tracker_{stream.tool}, tracker clock; "
                      f"{stream.n_hidden} hidden samples (stamp 0) left out")


def write_truth_tum(path, stream, sequence):
    """The true poses of a stream at every sample stamp (hidden ones included) as TUM."""
    write_tum(path, ns_to_s(stream.stamps_ns), stream.T_true,
              comment=f"ground truth T_tracker_{stream.tool} in {sequence} at the nominal sample stamps "
                      f"(tracker clock), hidden samples included")
