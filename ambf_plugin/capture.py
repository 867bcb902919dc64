"""``ambfpp capture pairs | pivot | publish``: the rospy side of the live haptic–tracker capture.

The capture itself (stillness, averaging, groups, the running fit, the files) is
:mod:`pipelines.registration.capture_files` and :mod:`pipelines.registration.capture`; this module
only subscribes and feeds it, so a capture from a bag (``--bag``, no ROS) runs the same code.

* Topics are subscribed as ``rospy.AnyMsg`` and decoded here: the poses must be
  ``geometry_msgs/PoseStamped``, the button ``sensor_msgs/Joy`` (button ``--button-index``) or
  ``std_msgs/Bool`` (found from the publisher's connection header, so either works unannounced).
* Every message gets its arrival time (the node's clock, nanoseconds, strictly increasing, taken
  under one lock so that arrival order is processing order). ``--record BAG`` writes each message,
  raw, with that time as its record time: ``--bag`` on that bag captures exactly the same pairs.
* Keys on stdin (one line each): Enter captures (with ``--enter``), ``n`` starts a new group,
  ``q`` stops. Ctrl-C stops too; the CSV on disk then holds every pair captured (it is rewritten,
  atomically, after each one).
* ``--tf-static PARENT CHILD``: the running fit is published on ``/tf_static``
  (``tf2_msgs/TFMessage``, latched) after every pair: translation = where T maps the child's
  origin, rotation = the nearest rotation of its 3×3 block (for an affine fit: as the plugin
  applies a ``T_pre``). ``capture publish`` keeps a transform YAML published that way.
"""

import queue
import sys
import threading
import time

import numpy as np

from pipelines.errors import PluginError
# the ROS-free half of the capture (the one import of pipelines.registration in ambf_plugin): what a
# live capture feeds, and the bag captures that ``--bag`` runs instead
from pipelines.registration.capture_files import (CaptureDisplay, CaptureRun, accepted_quaternion, capture_pairs_bag,
                                                  feed, joy_pressed, make_settings, pivot_from_bag, pivot_from_poses)

__all__ = ["LiveFeed", "capture_pairs_bag", "capture_pairs_live", "capture_pivot_live", "pivot_from_bag",
           "publish_transform", "tf_static_message"]

#: main-loop period (s): clock ticks (stale streams), keys, the status line
LOOP_S = 0.01
#: ROS 1 type names (connection header) → rosbags names
ROS_TYPES = {"geometry_msgs/PoseStamped": "geometry_msgs/msg/PoseStamped", "sensor_msgs/Joy": "sensor_msgs/msg/Joy",
             "std_msgs/Bool": "std_msgs/msg/Bool"}
POSE_TYPES = ("geometry_msgs/PoseStamped",)
TRIGGER_TYPES = ("sensor_msgs/Joy", "std_msgs/Bool")


def _require_master(what):
    import rosgraph
    if not rosgraph.is_master_online():
        raise PluginError(f"{what}: no ROS master at {rosgraph.get_master_uri()} (start roscore, or set "
                          "ROS_MASTER_URI; --bag BAG captures from a bag without ROS)")


def tf_static_message(T, parent, child):
    """A ``tf2_msgs/TFMessage`` with one transform parent → child from a 4×4 T (metres): the
    translation T[:3, 3], the nearest rotation of T[:3, :3] (an affine T's rigid part as the plugin
    applies it), stamped now."""
    import rospy
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage
    from pipelines import geometry
    q = geometry.matrix_to_quat(geometry.nearest_rotation(np.asarray(T)[:3, :3]))
    ts = TransformStamped()
    ts.header.stamp = rospy.Time.now()
    ts.header.frame_id, ts.child_frame_id = parent, child
    tr, r = ts.transform.translation, ts.transform.rotation
    tr.x, tr.y, tr.z = (float(v) for v in np.asarray(T)[:3, 3])
    r.x, r.y, r.z, r.w = (float(v) for v in q)
    return TFMessage(transforms=[ts])


def _tf_static_publisher():
    import rospy
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        raise PluginError("--tf-static needs tf2_msgs (Debian: python3-tf2-msgs)") from None
    return rospy.Publisher("/tf_static", TFMessage, queue_size=1, latch=True)


class _Recorder:
    """Raw messages with their arrival times into a ROS 1 bag (rosbags), connections added as
    topics first send; written as a hidden temporary file beside ``path``, renamed on close."""

    def __init__(self, path):
        from pathlib import Path
        from rosbags.rosbag1 import Writer
        from rosbags.typesys import Stores, get_typestore
        self.ts = get_typestore(Stores.ROS1_NOETIC)
        self.path = Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.tmp")       # renamed into place on close
        self.tmp.unlink(missing_ok=True)
        self.writer = Writer(self.tmp)
        self.writer.open()
        self.conns = {}

    def write(self, topic, ros_type, t_ns, raw):
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, ROS_TYPES[ros_type], typestore=self.ts)
        self.writer.write(self.conns[topic], t_ns, raw)

    def close(self):
        self.writer.close()
        self.tmp.replace(self.path)


class LiveFeed:
    """Subscriptions that feed a :class:`pipelines.registration.capture_files.CaptureRun` (or any
    object with its event methods) through :func:`pipelines.registration.capture_files.feed`.

    topics: stream → topic ('haptic', 'tracker', optional 'button'); button_index: the Joy button;
    record: a bag path or None. Callbacks run on rospy's threads under :attr:`lock`; an error in
    one (a bad message type, a file that cannot be written) is kept in :attr:`error` for the main
    loop to raise.
    """

    def __init__(self, run, topics, button_index=0, record=None, handler=None):
        import rospy
        from geometry_msgs.msg import PoseStamped
        self.run, self.topics, self.button_index = run, dict(topics), button_index
        self._PoseStamped = PoseStamped
        self.handler = handler or (lambda t, stream, payload: feed(run, t, stream, payload))
        self.lock = threading.Lock()
        self.error = None
        self.last_ns = 0
        self.recorder = _Recorder(record) if record else None
        self.subs = [rospy.Subscriber(topic, rospy.AnyMsg, self._callback, callback_args=stream, queue_size=1000,
                                      tcp_nodelay=True) for stream, topic in self.topics.items() if topic]

    def now_ns(self):
        """The node's clock in ns, strictly after every time handed out before (call under the lock)."""
        import rospy
        self.last_ns = max(rospy.Time.now().to_nsec(), self.last_ns + 1)
        return self.last_ns

    def _decode(self, stream, ros_type, raw):
        topic = self.topics[stream]
        allowed = TRIGGER_TYPES if stream == "button" else POSE_TYPES
        if ros_type not in allowed:
            raise PluginError(f"{topic} ({stream}) publishes {ros_type}, expected {' or '.join(allowed)}")
        if ros_type == "std_msgs/Bool":
            return (bool(raw[0]) if raw else False), None
        if ros_type == "sensor_msgs/Joy":
            from sensor_msgs.msg import Joy
            m = Joy().deserialize(raw)
            return joy_pressed(m.buttons, self.button_index, topic), (m.header.stamp.to_sec() or None)
        m = self._PoseStamped().deserialize(raw)
        p, o = m.pose.position, m.pose.orientation
        stamp = m.header.stamp.to_sec()
        return np.array([p.x, p.y, p.z]), np.array([o.x, o.y, o.z, o.w]), stamp != 0, stamp

    def _callback(self, msg, stream):
        if self.error is not None:
            return
        try:
            ros_type = msg._connection_header["type"]
            raw = msg._buff
            payload = self._decode(stream, ros_type, raw)
            with self.lock:
                t_ns = self.now_ns()
                if self.recorder is not None:
                    self.recorder.write(self.topics[stream], ros_type, t_ns, raw)
                self.handler(t_ns * 1e-9, stream, payload)
        except Exception as e:                     # rospy would only log it: hand it to the main loop
            self.error = e

    def tick(self):
        """The clock moved (stale streams, dropped triggers); returns the time used (s)."""
        with self.lock:
            t = self.now_ns() * 1e-9
            self.run.tick(t)
        return t

    def close(self):
        for s in self.subs:
            s.unregister()
        with self.lock:
            if self.recorder is not None:
                self.recorder.close()
                self.recorder = None


def _stdin_lines():
    """A queue of lines typed on stdin (a daemon thread reads them; EOF ends it)."""
    q = queue.Queue()

    def read():
        try:
            for line in sys.stdin:
                q.put(line)
        except (OSError, ValueError):
            pass
    if sys.stdin is not None and not sys.stdin.closed:
        threading.Thread(target=read, daemon=True).start()
    return q


def _loop(feed, keys, out, until=None):
    """The main loop: ticks, keys, errors from callbacks; returns on q, --count, ``until`` (a
    callable), rospy shutdown or Ctrl-C (said on ``out``)."""
    import rospy
    run = feed.run
    try:
        while not rospy.is_shutdown() and not run.stopped and not (until and until()):
            time.sleep(LOOP_S)
            if feed.error is not None:
                raise feed.error
            t = feed.tick()
            while True:
                try:
                    line = keys.get_nowait()
                except queue.Empty:
                    break
                with feed.lock:
                    run.key(t, line)
    except KeyboardInterrupt:
        print("\ninterrupted (Ctrl-C): stopping", file=out, flush=True)


def capture_pairs_live(haptic, tracker, output, button=None, enter=False, button_index=0, transform=None,
                       frames=("tracker", "haptic"), tf_static=None, record=None, node_name="ambfpp_capture",
                       out=None, **settings):
    """Capture pairs from live topics (a rospy node) until q, ``count`` pairs or Ctrl-C.

    haptic, tracker: PoseStamped topics (the haptic stylus tip in the haptic base frame, the
    stylus marker in the tracker frame); button: trigger topic (Joy with ``button_index`` or Bool;
    rising edges), or ``enter=True`` for the Enter key. output: pairs CSV; transform: transform YAML
    of the running fit (optional); frames: its (parent, child); tf_static: (parent, child) to
    publish the fit on /tf_static, or None; record: bag of everything received; settings:
    :func:`pipelines.registration.capture_files.make_settings` keywords. Returns the CaptureRun.
    """
    if (button is None) == (not enter):
        raise PluginError("capture pairs: give exactly one trigger: --button TOPIC or --enter")
    cfg = make_settings(**settings)
    _require_master("capture pairs")
    import rospy
    rospy.init_node(node_name, anonymous=True, disable_signals=True)
    publish = None
    if tf_static:
        pub = _tf_static_publisher()

        def publish(T, fit):
            pub.publish(tf_static_message(T, *tf_static))
    run = CaptureRun(cfg, output, transform=transform, frames=frames, names={"haptic": haptic, "tracker": tracker},
                     display=CaptureDisplay(out), publish=publish, enter_triggers=enter)
    feed = LiveFeed(run, {"haptic": haptic, "tracker": tracker, "button": button}, button_index, record)
    trig = f"button {button}" + (f" [{button_index}]" if button else "") if button else "Enter"
    print(f"capture: haptic {haptic}, tracker {tracker}, trigger {trig}; {cfg.n_samples} samples per point, still "
          f"below {cfg.still_m * 1e3:g} mm over {cfg.window_s:g} s; groups of {cfg.group_size}; keys: "
          f"{'Enter = capture, ' if enter else ''}n = new group, q = stop → {output}", file=run.display.out, flush=True)
    try:
        _loop(feed, _stdin_lines(), run.display.out)
    finally:
        feed.close()
        print(run.finish(), file=run.display.out, flush=True)
        rospy.signal_shutdown("capture finished")
    return run


def capture_pivot_live(tracker, output, duration_s=None, method="robust", tool_frame="marker", record=None,
                       node_name="ambfpp_capture_pivot", out=None):
    """Collect the visible poses of a PoseStamped topic while the stylus pivots about its tip (for
    ``duration_s`` seconds, or until q / Enter / Ctrl-C), then estimate the tip offset
    (:func:`pipelines.registration.capture_files.pivot_from_poses`) and write it as T_marker_tip."""
    from pipelines import geometry
    out = out or sys.stdout
    _require_master("capture pivot")
    import rospy
    rospy.init_node(node_name, anonymous=True, disable_signals=True)
    poses = []

    class Collect:                                    # what LiveFeed and _loop drive: ticks, keys (any ends it)
        stopped = False

        def tick(self, t):
            pass

        def key(self, t, line):
            self.stopped = True

    def keep(t, stream, payload):
        p, q, visible, _ = payload
        q = accepted_quaternion(p, q) if visible else None
        if q is not None:
            poses.append(geometry.pose_to_transform(p, q))

    collect = Collect()
    feed = LiveFeed(collect, {"tracker": tracker}, record=record, handler=keep)
    start = time.monotonic()
    print(f"capture pivot: pivot the stylus about its tip on {tracker}; "
          + (f"{duration_s:g} s" if duration_s else "Enter or q to finish, Ctrl-C also"), file=out, flush=True)
    try:
        _loop(feed, _stdin_lines(), out, until=lambda: duration_s is not None and time.monotonic() - start >= duration_s)
    finally:
        feed.close()
        rospy.signal_shutdown("capture finished")
    print(f"capture pivot: {len(poses)} visible poses", file=out, flush=True)
    if len(poses) < 4:
        raise PluginError(f"capture pivot: {len(poses)} visible pose(s) on {tracker}; need at least 4 while the "
                          "stylus pivots")
    return pivot_from_poses(np.array(poses), output, method=method, tool_frame=tool_frame, out=out)


def publish_transform(path, parent=None, child=None, node_name="ambfpp_tf_static", out=None, duration_s=None):
    """Publish a transform YAML on /tf_static (latched) as parent → child (default: the YAML's
    frames) until Ctrl-C (or ``duration_s``), as tf2's static_transform_publisher does."""
    from pipelines.io import read_transform_yaml
    out = out or sys.stdout
    rec = read_transform_yaml(path)
    parent, child = parent or rec.parent, child or rec.child
    _require_master("capture publish")
    import rospy
    rospy.init_node(node_name, anonymous=True, disable_signals=True)
    pub = _tf_static_publisher()
    pub.publish(tf_static_message(rec.matrix, parent, child))
    note = "" if rec.transform_type == "rigid" else f" (rigid part of the {rec.transform_type} transform)"
    print(f"publishing {path} on /tf_static as {parent} → {child}{note}; Ctrl-C to stop", file=out, flush=True)
    start = time.monotonic()
    try:
        while not rospy.is_shutdown() and (duration_s is None or time.monotonic() - start < duration_s):
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    rospy.signal_shutdown("done")
