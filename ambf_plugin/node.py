"""The AMBF plugin node: tracker poses in, AMBF object and camera commands out.

Run it as ``ambfpp plugin --config scene.yaml [--node-name N]`` or, for roslaunch,
``python -m ambf_plugin.node --config scene.yaml`` (ROS remapping arguments such as
``__name:=...`` and ``_param:=...`` are stripped with ``rospy.myargv``). The scene file is
validated first (:mod:`ambf_plugin.config`): a bad one stops the node with one line naming the
file and key and exit status 2, before anything touches ROS.

What it does:

* subscribes to every tracked object's input topic; on each incoming pose it checks it
  (:func:`ambf_plugin.chain.check_input`: stamp 0 = hidden, NaN/inf, non-unit quaternion, stamp
  more than ``future_margin_s`` ahead of the node's clock = future, stamp not newer than the last
  accepted one = out of order → rejected, counted, never published; a future stamp does not become
  the last accepted one), computes ``T_world_obj`` through the object's chain, checks the composed
  pose (:func:`ambf_plugin.chain.check_output`: finite, within ``scale`` · 1e4 m, unit quaternion;
  else ``rejected_output``, counted, and the object holds its last good pose) and publishes the
  command at once, in the subscriber's thread (``RigidBodyCmd`` with ``cartesian_cmd_type =
  TYPE_POSITION``, or ``CameraCmd`` with ``enable_position_controller = true``; ``header.stamp`` =
  the node's clock when the input was checked, the pose in AMBF world units, quaternion xyzw).
  The messages are composed under the object's lock and published after it is released, so
  ``~status`` and the other objects never wait on a slow subscriber. Command publishers are
  synchronous (``queue_size=None``, TCP_NODELAY): rospy's queued publisher added tens of ms at
  p99 here. The flip side: a subscriber that stops reading altogether blocks the threads that
  publish *that* object (its input callback and its steady loop) once its socket buffer is full;
  other objects, status and diagnostics go on;
* one steady loop per object at ``rate_hz`` re-sends its last good command (fixed objects
  included) when it has not been sent for 0.75 of a period, with a fresh stamp, so AMBF's 0.5 s
  watchdog never drops an object and a rejected or silent input holds the last good pose. Sends
  of one object are serialised and a batch overtaken by a newer one is dropped, never sent late;
* a camera with a ``calibration`` also gets ``sensor_msgs/CameraInfo`` on
  ``<camera namespace>/camera_info`` (frame ``camera_info_frame``) with each of its commands,
  stamped as the command (queued publisher, so a stalled image consumer never holds the camera);
* optionally broadcasts the same poses on ``/tf`` (``tf2_msgs/TFMessage``), plus, for a camera
  with a calibration, its optical frame as a fixed child of its tf frame;
* publishes ``diagnostic_msgs/DiagnosticArray`` on ``/diagnostics`` with each ``~status``: one
  ``DiagnosticStatus`` per object named ``<node>: <object>``, hardware_id = its command topic,
  level ERROR when ``future`` or ``rejected_output`` rose since the last one, WARN when
  ``hidden`` / ``nan`` / ``non_unit`` / ``out_of_order`` rose or a tracked input has had no
  accepted pose for 0.5 s, else OK, and the counters as key-values (:func:`diagnostic_entries`);
* survives a rosmaster restart: it polls the master's ``getPid`` every 0.2 s; when the master
  comes back (a new pid, or the same after an outage) it registers all its publishers,
  subscribers and services again with the master's XML-RPC ``registerPublisher`` /
  ``registerSubscriber`` / ``registerService`` under its own caller id and node URI
  (``rospy.core.get_node_uri()``), and hands the publishers the master reports for each
  subscribed topic to its own slave API ``publisherUpdate``, which makes rospy connect to them.
  rospy itself registers only once, at start. Connections made before the outage keep working
  during it (they are peer to peer).

Status: ``~status`` (``std_msgs/String`` holding one JSON object), about ``status_rate_hz``
times a second, and a ``rospy.loginfo`` line per object every ``log_period_s``. The JSON::

    {"node": "/ambfpp_plugin", "time": <unix s>, "uptime_s": <s>, "config": <scene path>,
     "rate_hz": <steady rate>, "window_s": <s the rates and latencies cover>,
     "master": {"uri": <str>, "up": <bool>, "pid": <int|null>, "restarts": <int>,
                "last_reregister_ms": <ms from seeing the master back to registered | null>},
     "objects": {<name>: {
        "kind": "body"|"camera", "fixed": <bool>, "input": <topic|null>, "type": <type|null>,
        "command": <command topic>, "camera_info": <camera_info topic|null>,
        "input_hz": <received msgs/s over the window>, "output_hz": <published commands/s>,
        "received": <n>, "accepted": <n>, "hidden": <n>, "nan": <n>, "non_unit": <n>,
        "future": <n>, "out_of_order": <n>, "rejected_output": <n>,
        "published": <n>,                                    # counts since start
        "last_input_age_s": <s since the last input message | null>,
        "last_accepted_age_s": <s since the last accepted input | null>,
        "last_reject": {"reason": <one of hidden|nan|non_unit|future|out_of_order|rejected_output>,
                        "detail": <str>,
                        "age_s": <s>} | null,
        "latency_ms": {"callback_to_publish": <stats|null>, "stamp_to_publish": <stats|null>},
        "position": [x, y, z] | null, "quaternion_xyzw": [x, y, z, w] | null}}}

with ``stats = {"n": <samples>, "median": <ms>, "p99": <ms>, "max": <ms>}`` over the window.
``received`` = ``accepted`` + hidden + nan + non_unit + future + out_of_order + rejected_output.
``callback_to_publish`` runs from the entry of the input callback to the return of
``publish()``; ``stamp_to_publish`` from the input's ``header.stamp`` to the command's
``header.stamp`` (taken when the input is checked; ROS time, meaningful when the tracker's clock
is this machine's). Latencies cover accepted inputs only; the steady re-sends are not counted.
``last_reregister_ms`` runs from the first poll that finds the restarted master to the end of
re-registration (the 0.2 s poll period comes on top). ``position`` / ``quaternion_xyzw`` are the
last commanded pose in AMBF world units.
"""

import argparse
import hashlib
import json
import os
import sys
import tempfile
import threading
import time
import warnings
import xmlrpc.client
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipelines import geometry
from pipelines.errors import AmbfppError

from .chain import OUTPUT_REJECT, REJECT_REASONS, T_OPENCV_AMBFCAM, check_input, check_output, command_pose
from .config import load_scene

#: seconds between two getPid polls of the master
MASTER_POLL_S = 0.2
#: timeout of one XML-RPC call to the master, s
MASTER_TIMEOUT_S = 0.5
#: a command older than this fraction of the steady period is re-sent by the steady loop
REPUBLISH_FRACTION = 0.75
#: most latency samples kept per object and status window
LATENCY_SAMPLES = 20000
#: publisher queue of each command topic. None = synchronous publish() in the calling thread:
#: measured on loopback at ~310 Hz, input → command p99 2.9 ms, against 42 ms with rospy's
#: queued (per-connection thread) publisher and queue_size=10.
COMMAND_QUEUE_SIZE = None
#: publisher queue of each camera_info topic: queued, so a stalled image_proc / rviz never holds
#: up the camera's command
CAMERA_INFO_QUEUE_SIZE = 10
#: an input silent (or with no accepted pose) for longer than this (s) makes its diagnostic WARN
STALE_INPUT_S = 0.5
#: counters that make an object's diagnostic ERROR when they rise (a pose that may not be sent)
ERROR_COUNTERS = ("future", OUTPUT_REJECT)
#: counters that make it WARN when they rise
WARN_COUNTERS = ("hidden", "nan", "non_unit", "out_of_order")
#: diagnostic_msgs/DiagnosticStatus levels
DIAG_OK, DIAG_WARN, DIAG_ERROR = 0, 1, 2
#: pose of the OpenCV optical frame in AMBF's camera frame (constant child of a camera's tf frame)
T_AMBFCAM_OPENCV = T_OPENCV_AMBFCAM.T
_Q_AMBFCAM_OPENCV = tuple(float(v) for v in geometry.matrix_to_quat(T_AMBFCAM_OPENCV[:3, :3]))
#: diagnostic_msgs definitions (ROS 1 common_msgs, Debian ros-diagnostic-msgs 1.13.1), used to
#: generate the classes when Debian's python3-diagnostic-msgs is not installed
DIAGNOSTIC_MSGS = {
    "KeyValue": "string key\nstring value\n",
    "DiagnosticStatus": "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n\nbyte level\nstring name\n"
                        "string message\nstring hardware_id\nKeyValue[] values\n",
    "DiagnosticArray": "Header header\nDiagnosticStatus[] status\n",
}


class _TimeoutTransport(xmlrpc.client.Transport):
    """xmlrpc transport with a socket timeout, so a hung master never blocks the poll loop."""

    def __init__(self, timeout):
        super().__init__()
        self._timeout = timeout

    def make_connection(self, host):
        conn = super().make_connection(host)
        conn.timeout = self._timeout
        return conn


def _proxy(uri):
    return xmlrpc.client.ServerProxy(uri, transport=_TimeoutTransport(MASTER_TIMEOUT_S))


def _latency_stats(samples_s):
    """{"n", "median", "p99", "max"} in ms of a list of seconds, or None when empty."""
    if not samples_s:
        return None
    a = np.asarray(samples_s) * 1e3
    return {"n": int(a.size), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def diagnostic_msgs_module():
    """The ``diagnostic_msgs.msg`` module: Debian's (python3-diagnostic-msgs) when installed, else
    classes generated with genpy from :data:`DIAGNOSTIC_MSGS` (same md5 sums: DiagnosticArray
    60810da900de1dd6ddd437c3503511da), cached in ``$AMBFPP_CACHE`` or ``~/.cache/ambfpp`` under a
    hash of the definitions. The generated folder is appended to ``sys.path``, so an installed
    package always wins."""
    try:
        import diagnostic_msgs.msg as m
        return m
    except ImportError:
        pass
    h = hashlib.sha256(json.dumps(DIAGNOSTIC_MSGS, sort_keys=True).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("AMBFPP_CACHE", Path.home() / ".cache" / "ambfpp"))
    root = cache / f"diagnostic_msgs-{h}"
    if not (root / "diagnostic_msgs" / "msg" / "__init__.py").is_file():
        from genpy.generate_initpy import write_modules
        from genpy.generator import MsgGenerator
        root.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.", dir=root.parent))
        src, out = tmp / "src", tmp / "diagnostic_msgs" / "msg"
        src.mkdir()
        out.mkdir(parents=True)
        for name, text in DIAGNOSTIC_MSGS.items():
            (src / f"{name}.msg").write_text(text)
        search = {"std_msgs": ["/usr/share/std_msgs/msg"], "diagnostic_msgs": [str(src)]}
        files = [str(src / f"{n}.msg") for n in DIAGNOSTIC_MSGS]
        if MsgGenerator().generate_messages("diagnostic_msgs", files, str(out), search):
            raise RuntimeError("genpy failed on diagnostic_msgs")
        write_modules(str(out))
        (out.parent / "__init__.py").write_text("")
        try:
            os.replace(tmp, root)
        except OSError:                          # someone else finished first
            import shutil
            shutil.rmtree(tmp, ignore_errors=True)
    if str(root) not in sys.path:
        sys.path.append(str(root))
    import diagnostic_msgs.msg as m
    return m


def camera_info_fields(model, frame_id):
    """The fields of a ``sensor_msgs/CameraInfo`` for a :class:`pipelines.io.CameraModel`, as a dict
    of keyword arguments (``header`` excluded): width, height (px), distortion_model, D (list),
    K (9, row-major, px), R (9), P (12, px); binning and ROI zero (= full resolution), so
    image_geometry's ``PinholeCameraModel.fromCameraInfo`` reads K and P unchanged."""
    return dict(width=int(model.width), height=int(model.height), distortion_model=str(model.distortion_model),
                D=[float(v) for v in model.dist], K=[float(v) for v in np.asarray(model.K).ravel()],
                R=[float(v) for v in np.asarray(model.R).ravel()], P=[float(v) for v in np.asarray(model.P).ravel()],
                binning_x=0, binning_y=0, frame_id=frame_id)


def diagnostic_entries(status, previous=None, stale_s=STALE_INPUT_S):
    """One diagnostic per object of a status dict (schema in the module docstring).

    status: what :meth:`PluginNode.status` returns; previous: {object: counts dict} of the last
    call (None: first call, so every counter counts as risen from 0); stale_s: an input silent or
    with no accepted pose for longer than this (s) is stale. Returns a list of dicts {level
    (0 OK, 1 WARN, 2 ERROR), name ("<node>: <object>"), message, hardware_id (the command topic),
    values [(key, text)]}. ERROR when ``future`` or ``rejected_output`` rose since ``previous``;
    WARN when ``hidden``, ``nan``, ``non_unit`` or ``out_of_order`` rose, or the input is stale;
    else OK.
    """
    previous = previous or {}
    out = []
    for name, o in status["objects"].items():
        before = previous.get(name, {})
        rose = {k: int(o.get(k, 0)) - int(before.get(k, 0)) for k in ERROR_COUNTERS + WARN_COUNTERS}
        errors = [f"{rose[k]} {k.replace('_', ' ')}" for k in ERROR_COUNTERS if rose[k] > 0]
        warns = [f"{rose[k]} {k.replace('_', ' ')}" for k in WARN_COUNTERS if rose[k] > 0]
        if not o["fixed"]:
            age = o.get("last_accepted_age_s")
            if age is None:
                warns.append("no accepted input yet")
            elif age > stale_s:
                warns.append(f"no accepted input for {age:.1f} s")
        if errors:
            level, message = DIAG_ERROR, "rejected: " + ", ".join(errors) + "; holding the last good pose"
        elif warns:
            level, message = DIAG_WARN, ", ".join(warns)
        else:
            level, message = DIAG_OK, "fixed pose" if o["fixed"] else f"tracking at {o['input_hz']:.1f} Hz"
        keys = ("kind", "input", "command", "input_hz", "output_hz", "received", "accepted") + REJECT_REASONS + \
               (OUTPUT_REJECT, "published", "last_input_age_s", "last_accepted_age_s")
        values = [(k, "" if o.get(k) is None else (f"{o[k]:.6g}" if isinstance(o[k], float) else str(o[k])))
                  for k in keys]
        if o.get("last_reject"):
            values.append(("last_reject", f"{o['last_reject']['reason']}: {o['last_reject']['detail']}"))
        out.append({"level": level, "name": f"{status['node'].lstrip('/')}: {name}", "message": message,
                    "hardware_id": o["command"], "values": values})
    return out


@dataclass
class ObjectRuntime:
    """Live state of one configured object. ``lock`` guards the state (pose, counters, stamps,
    latencies, ``seq``); ``pub_lock`` is held only while this object's messages go out, and
    ``sent_seq`` (under it) is the sequence number of the last batch sent, so a batch composed
    earlier but sent later (another thread overtook it) is dropped instead of sent out of order."""

    cfg: object
    publisher: object = None
    info_publisher: object = None
    info_fields: dict = None
    counts: dict = field(default_factory=lambda: dict(received=0, accepted=0, published=0,
                                                      **{r: 0 for r in REJECT_REASONS + (OUTPUT_REJECT,)}))
    last_stamp_ns: object = None
    pose: object = None                 # (position (3,), quaternion xyzw (4,)) in AMBF world units
    last_input: object = None           # monotonic s
    last_accepted: object = None
    last_publish: object = None
    last_reject: object = None          # (reason, detail, monotonic s)
    cb_latency: list = field(default_factory=list)
    stamp_latency: list = field(default_factory=list)
    seq: int = 0
    sent_seq: int = 0
    lock: object = field(default_factory=threading.Lock)
    pub_lock: object = field(default_factory=threading.Lock)


class PluginNode:
    """The running plugin: publishers, subscribers and its loops (one steady republish loop per
    object, status + diagnostics, master watch). Built by :func:`run_node` after ``rospy.init_node``."""

    def __init__(self, scene, rospy, ambf_msgs):
        from geometry_msgs.msg import Pose, PoseStamped, TransformStamped
        from std_msgs.msg import String
        self.scene, self.rospy, self.msgs = scene, rospy, ambf_msgs
        self._input_classes = {"PoseStamped": PoseStamped, "TransformStamped": TransformStamped, "Pose": Pose}
        self._TransformStamped, self._String = TransformStamped, String
        self.objects = [ObjectRuntime(cfg=o) for o in scene.objects]
        for rt in self.objects:
            if rt.cfg.fixed:
                p, q = geometry.transform_to_pose(rt.cfg.fixed_pose)
                rt.pose = (tuple(float(v) for v in p), tuple(float(v) for v in q))
        self._future_margin_ns = int(round(scene.future_margin_s * 1e9))
        self._stop = threading.Event()
        self._threads = []
        self._started = time.monotonic()
        self.master = {"uri": None, "up": False, "pid": None, "restarts": 0, "last_reregister_ms": None}
        self._reregister_pending = False
        self._master_back_at = None
        self._prev = {}                   # name -> (received, published, monotonic s) at the last status
        self._prev_diag = None            # name -> counts at the last diagnostics
        self._last_log = time.monotonic()

    # ------------------------------------------------------------------ set-up
    def start(self):
        rospy = self.rospy
        import rosgraph
        self.master["uri"] = rosgraph.get_master_uri()
        self._tf_pub = None
        if self.scene.tf_parent is not None:
            from tf2_msgs.msg import TFMessage
            self._TFMessage = TFMessage
            self._tf_pub = rospy.Publisher("/tf", TFMessage, queue_size=100, tcp_nodelay=True)
        if any(rt.cfg.camera_model is not None for rt in self.objects):
            from sensor_msgs.msg import CameraInfo
            self._CameraInfo = CameraInfo
        with warnings.catch_warnings():               # rospy warns on purpose about queue_size=None
            warnings.simplefilter("ignore", SyntaxWarning)
            for rt in self.objects:
                cls = self.msgs.CameraCmd if rt.cfg.kind == "camera" else self.msgs.RigidBodyCmd
                rt.publisher = rospy.Publisher(rt.cfg.command_topic, cls, queue_size=COMMAND_QUEUE_SIZE,
                                               tcp_nodelay=True)
                if rt.cfg.camera_model is not None:
                    rt.info_fields = camera_info_fields(rt.cfg.camera_model, rt.cfg.camera_info_frame)
                    rt.info_publisher = rospy.Publisher(rt.cfg.camera_info_topic, self._CameraInfo,
                                                        queue_size=CAMERA_INFO_QUEUE_SIZE, tcp_nodelay=True)
        self._status_pub = rospy.Publisher("~status", self._String, queue_size=2)
        self._diag = diagnostic_msgs_module()
        self._diag_pub = rospy.Publisher("/diagnostics", self._diag.DiagnosticArray, queue_size=2)
        for rt in self.objects:
            if not rt.cfg.fixed:
                rospy.Subscriber(rt.cfg.topic, self._input_classes[rt.cfg.input_type], self._on_input,
                                 callback_args=rt, queue_size=20, tcp_nodelay=True)
        loops = [(self._steady_loop, (rt,), f"steady_{rt.cfg.name}") for rt in self.objects]
        loops += [(self._status_loop, (), "status"), (self._master_loop, (), "master")]
        for target, args, name in loops:
            t = threading.Thread(target=self._guard, args=(target, *args), name=name, daemon=True)
            t.start()
            self._threads.append(t)
        rospy.on_shutdown(self.stop)
        for rt in self.objects:
            rospy.loginfo("ambfpp plugin: %s %s <- %s; command %s%s%s", rt.cfg.kind, rt.cfg.name,
                          "fixed pose" if rt.cfg.fixed else f"{rt.cfg.topic} ({rt.cfg.input_type})",
                          rt.cfg.command_topic,
                          "" if rt.info_publisher is None else
                          f"; camera_info {rt.cfg.camera_info_topic} ({rt.cfg.camera_info_frame})",
                          "".join(f", {k} {v}" for k, v in rt.cfg.sources.items()))

    def stop(self, *_):
        self._stop.set()

    def _guard(self, loop, *args):
        try:
            loop(*args)
        except Exception as e:                         # a loop must not die silently
            if not (self._stop.is_set() or self.rospy.is_shutdown()):
                self.rospy.logerr("ambfpp plugin: %s stopped: %s: %s", loop.__name__, type(e).__name__, e)

    # ------------------------------------------------------------------ data path
    def _on_input(self, msg, rt):
        t_arrival = time.perf_counter()
        if rt.cfg.input_type == "Pose":
            stamp_ns, pos, ori = None, msg.position, msg.orientation
        elif rt.cfg.input_type == "PoseStamped":
            stamp_ns, pos, ori = msg.header.stamp.to_nsec(), msg.pose.position, msg.pose.orientation
        else:
            stamp_ns, pos, ori = msg.header.stamp.to_nsec(), msg.transform.translation, msg.transform.rotation
        now = self.rospy.Time.now()
        with rt.lock:                                  # decide and compose under the lock ...
            rt.counts["received"] += 1
            rt.last_input = time.monotonic()
            verdict = check_input((pos.x, pos.y, pos.z), (ori.x, ori.y, ori.z, ori.w), stamp_ns, rt.last_stamp_ns,
                                  self.scene.quaternion_tolerance, now.to_nsec(), self._future_margin_ns)
            if not verdict.accepted:
                rt.counts[verdict.reason] += 1
                rt.last_reject = (verdict.reason, verdict.detail, rt.last_input)
                return
            pose = command_pose(rt.cfg.chain, verdict.position, verdict.quaternion_xyzw)
            problem = check_output(pose[0], pose[1], rt.cfg.chain.output_limit)
            if problem is not None:                    # hold the last good pose; the stamp does not move
                rt.counts[OUTPUT_REJECT] += 1
                rt.last_reject = (OUTPUT_REJECT, problem, rt.last_input)
                return
            rt.last_stamp_ns = stamp_ns
            rt.pose = pose
            rt.counts["accepted"] += 1
            rt.last_accepted = rt.last_input
            batch = self._compose(rt, now)
        self._send(rt, batch)                          # ... and publish outside it
        dt = time.perf_counter() - t_arrival
        with rt.lock:
            if len(rt.cb_latency) < LATENCY_SAMPLES:
                rt.cb_latency.append(dt)
                if stamp_ns is not None:
                    rt.stamp_latency.append((now.to_nsec() - stamp_ns) * 1e-9)

    def _compose(self, rt, now):
        """The messages that send rt's held pose stamped ``now`` (caller holds rt.lock): (seq,
        [(publisher, message), ...]). The pose was checked (:func:`check_output`) when it was
        stored, so every batch carries a finite pose with a unit quaternion."""
        (px, py, pz), (qx, qy, qz, qw) = rt.pose
        if rt.cfg.kind == "camera":
            cmd = self.msgs.CameraCmd()
            cmd.enable_position_controller = True
        else:
            cmd = self.msgs.RigidBodyCmd()
            cmd.cartesian_cmd_type = cmd.TYPE_POSITION
        cmd.header.stamp = now
        p, o = cmd.pose.position, cmd.pose.orientation
        p.x, p.y, p.z = float(px), float(py), float(pz)
        o.x, o.y, o.z, o.w = float(qx), float(qy), float(qz), float(qw)
        out = [(rt.publisher, cmd)]
        if rt.info_publisher is not None:
            info = self._CameraInfo(**{k: v for k, v in rt.info_fields.items() if k != "frame_id"})
            info.header.stamp = now
            info.header.frame_id = rt.info_fields["frame_id"]
            out.append((rt.info_publisher, info))
        if self._tf_pub is not None:
            tf = self._TransformStamped()
            tf.header.stamp = now
            tf.header.frame_id = self.scene.tf_parent
            tf.child_frame_id = rt.cfg.tf_frame
            tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z = p.x, p.y, p.z
            r = tf.transform.rotation
            r.x, r.y, r.z, r.w = o.x, o.y, o.z, o.w
            transforms = [tf]
            if rt.info_publisher is not None:          # the optical frame camera_info names
                opt = self._TransformStamped()
                opt.header.stamp = now
                opt.header.frame_id = rt.cfg.tf_frame
                opt.child_frame_id = rt.info_fields["frame_id"]
                opt.transform.rotation.x, opt.transform.rotation.y, opt.transform.rotation.z, \
                    opt.transform.rotation.w = _Q_AMBFCAM_OPENCV
                transforms.append(opt)
            out.append((self._tf_pub, self._TFMessage(transforms=transforms)))
        rt.seq += 1
        return rt.seq, out

    def _send(self, rt, batch, block=True):
        """Publish a batch from :meth:`_compose` without holding rt.lock. Sends of one object are
        serialised by rt.pub_lock; a batch older than the last one sent is dropped. block=False
        (the steady loop): skip when another thread is sending this object right now. Returns
        True when the batch went out."""
        seq, messages = batch
        if not rt.pub_lock.acquire(blocking=block):
            return False
        try:
            if seq <= rt.sent_seq:
                return False
            for publisher, msg in messages:
                publisher.publish(msg)
            rt.sent_seq = seq
            rt.last_publish = time.monotonic()
            rt.counts["published"] += 1
            return True
        finally:
            rt.pub_lock.release()

    def _steady_loop(self, rt):
        """Re-send rt's last good command when it has not been sent for REPUBLISH_FRACTION of a
        period. One loop (thread) per object, so a subscriber that blocks one object's publish
        never delays the others."""
        period = 1.0 / self.scene.rate_hz
        due = time.monotonic()
        while not self._stopping():
            batch = None
            with rt.lock:
                now = time.monotonic()
                if rt.pose is not None and (rt.last_publish is None
                                            or now - rt.last_publish >= REPUBLISH_FRACTION * period):
                    batch = self._compose(rt, self.rospy.Time.now())
            if batch is not None:
                self._send(rt, batch, block=False)
            due += period
            delay = due - time.monotonic()
            if delay < -period:                        # fell behind (machine stalled): do not burst
                due, delay = time.monotonic(), 0.0
            self._stop.wait(max(delay, 0.0))

    def _stopping(self):
        return self._stop.is_set() or self.rospy.is_shutdown()

    # ------------------------------------------------------------------ status
    def status(self):
        """The status dict (schema in the module docstring); resets the latency window."""
        now = time.monotonic()
        objects = {}
        window = None
        for rt in self.objects:
            with rt.lock:
                counts = dict(rt.counts)
                cb, st, rt.cb_latency, rt.stamp_latency = rt.cb_latency, rt.stamp_latency, [], []
                pose, last_input, last_accepted, reject = rt.pose, rt.last_input, rt.last_accepted, rt.last_reject
            prev = self._prev.get(rt.cfg.name, (0, 0, self._started))
            dt = max(now - prev[2], 1e-9)
            window = dt
            self._prev[rt.cfg.name] = (counts["received"], counts["published"], now)
            age = (lambda t: None if t is None else now - t)
            objects[rt.cfg.name] = dict(
                kind=rt.cfg.kind, fixed=rt.cfg.fixed, input=rt.cfg.topic, type=rt.cfg.input_type,
                command=rt.cfg.command_topic, camera_info=rt.cfg.camera_info_topic,
                input_hz=(counts["received"] - prev[0]) / dt, output_hz=(counts["published"] - prev[1]) / dt,
                **counts,
                last_input_age_s=age(last_input), last_accepted_age_s=age(last_accepted),
                last_reject=None if reject is None else {"reason": reject[0], "detail": reject[1],
                                                         "age_s": now - reject[2]},
                latency_ms={"callback_to_publish": _latency_stats(cb), "stamp_to_publish": _latency_stats(st)},
                position=None if pose is None else [float(v) for v in pose[0]],
                quaternion_xyzw=None if pose is None else [float(v) for v in pose[1]])
        return {"node": self.rospy.get_caller_id(), "time": time.time(), "uptime_s": now - self._started,
                "config": self.scene.path, "rate_hz": self.scene.rate_hz, "window_s": window,
                "master": dict(self.master), "objects": objects}

    def diagnostics(self, status):
        """A ``diagnostic_msgs/DiagnosticArray`` for a status dict (:func:`diagnostic_entries`
        against the counts of the previous call)."""
        d = self._diag
        arr = d.DiagnosticArray()
        arr.header.stamp = self.rospy.Time.now()
        for e in diagnostic_entries(status, self._prev_diag):
            arr.status.append(d.DiagnosticStatus(level=e["level"], name=e["name"], message=e["message"],
                                                 hardware_id=e["hardware_id"],
                                                 values=[d.KeyValue(key=k, value=v) for k, v in e["values"]]))
        self._prev_diag = {name: {k: o.get(k, 0) for k in ERROR_COUNTERS + WARN_COUNTERS}
                           for name, o in status["objects"].items()}
        return arr

    def _status_loop(self):
        period = 1.0 / self.scene.status_rate_hz
        while not self._stop.wait(period) and not self.rospy.is_shutdown():
            s = self.status()
            self._status_pub.publish(self._String(data=json.dumps(s)))
            self._diag_pub.publish(self.diagnostics(s))
            if self.scene.log_period_s and time.monotonic() - self._last_log >= self.scene.log_period_s:
                self._last_log = time.monotonic()
                for name, o in s["objects"].items():
                    self.rospy.loginfo("ambfpp plugin: %s", status_line(name, o))

    # ------------------------------------------------------------------ master restarts
    def _master_pid(self):
        try:
            code, _, pid = _proxy(self.master["uri"]).getPid(self.rospy.get_caller_id())
            return pid if code == 1 else None
        except (OSError, xmlrpc.client.Error):
            return None

    def _master_loop(self):
        while not self._stopping():
            pid = self._master_pid()
            if pid is None:
                if self.master["up"]:
                    self.rospy.logwarn("ambfpp plugin: ROS master %s is gone; still publishing to connected "
                                       "subscribers, waiting for it to come back", self.master["uri"])
                self.master["up"] = False
            else:
                known = self.master["pid"]
                if known is not None and (pid != known or not self.master["up"]):
                    self._reregister_pending = True
                    self._master_back_at = time.monotonic()
                    if pid != known:
                        self.master["restarts"] += 1
                self.master.update(up=True, pid=pid)
                if self._reregister_pending:
                    self._try_reregister()
            self._stop.wait(MASTER_POLL_S)

    def _try_reregister(self):
        try:
            n = reregister_with_master(self.master["uri"], self.rospy)
        except (OSError, xmlrpc.client.Error, RuntimeError) as e:
            self.rospy.logwarn("ambfpp plugin: re-registration with the master failed (%s); retrying", e)
            return
        self._reregister_pending = False
        ms = (time.monotonic() - self._master_back_at) * 1e3
        self.master["last_reregister_ms"] = ms
        self.rospy.loginfo("ambfpp plugin: ROS master back (pid %s): re-registered %d publishers, %d subscribers, "
                           "%d services in %.1f ms", self.master["pid"], *n, ms)


def reregister_with_master(master_uri, rospy):
    """Register this process's rospy publishers, subscribers and services again with the master.

    Used after a rosmaster restart: a new master knows nothing of the node, and rospy registers
    only once. For every publication ``registerPublisher(caller_id, topic, type, node_uri)``; for
    every subscription ``registerSubscriber(...)``, whose reply (the topic's current publishers)
    goes to this node's own ``publisherUpdate`` slave call so rospy connects to them; for every
    service ``registerService``. Returns (n_publishers, n_subscribers, n_services). Raises
    OSError / xmlrpc errors when the master cannot be reached, RuntimeError when it refuses.
    """
    from rospy.impl.registration import get_service_manager, get_topic_manager
    caller_id, node_uri = rospy.get_caller_id(), rospy.core.get_node_uri()
    master, own = _proxy(master_uri), _proxy(node_uri)
    tm = get_topic_manager()
    pubs, subs, srvs = tm.get_publications(), tm.get_subscriptions(), get_service_manager().get_services()

    def ok(reply, what):
        code, msg, val = reply
        if code != 1:
            raise RuntimeError(f"master refused {what}: {msg}")
        return val

    for topic, dtype in pubs:
        ok(master.registerPublisher(caller_id, topic, dtype, node_uri), f"publisher {topic}")
    for topic, dtype in subs:
        publishers = ok(master.registerSubscriber(caller_id, topic, dtype, node_uri), f"subscriber {topic}")
        if publishers:
            own.publisherUpdate("/master", topic, publishers)
    for name, service_uri in srvs:
        ok(master.registerService(caller_id, name, service_uri, node_uri), f"service {name}")
    return len(pubs), len(subs), len(srvs)


def status_line(name, o):
    """One human line for an object's status entry (the log line)."""
    def f(v, fmt):
        return "-" if v is None else format(v, fmt)
    lat = o["latency_ms"]["callback_to_publish"]
    return (f"{name}: in {o['input_hz']:.1f} Hz, out {o['output_hz']:.1f} Hz, accepted {o['accepted']}, "
            f"hidden {o['hidden']}, nan {o['nan']}, non-unit {o['non_unit']}, future {o['future']}, "
            f"out-of-order {o['out_of_order']}, rejected output {o['rejected_output']}, "
            f"last input {f(o['last_input_age_s'], '.3f')} s ago, added latency median "
            f"{f(lat and lat['median'], '.3f')} ms, p99 {f(lat and lat['p99'], '.3f')} ms"
            + (f", last reject: {o['last_reject']['reason']}" if o["last_reject"] else ""))


def run_node(config_path, node_name="ambfpp_plugin"):
    """Run the plugin node until ROS shuts it down.

    config_path: the scene YAML (:mod:`ambf_plugin.config`), validated before rospy starts, so a
    bad file raises :class:`~ambf_plugin.config.ConfigError` at once. node_name: the ROS node name
    (a ``__name:=`` remapping on the command line wins). Blocks in ``rospy.spin()``.
    """
    scene = load_scene(config_path)
    import rospy

    from .msgs import load
    msgs = load()
    rospy.init_node(node_name)
    node = PluginNode(scene, rospy, msgs)
    node.start()
    rospy.spin()
    node.stop()


def main(argv=None):
    """``python -m ambf_plugin.node --config scene.yaml [--node-name N]``; returns the exit status."""
    import rospy
    parser = argparse.ArgumentParser(prog="python -m ambf_plugin.node",
                                     description="AMBF++ plugin node: tracker poses → AMBF commands")
    parser.add_argument("--config", required=True, help="scene YAML (see ambf_plugin/config.py)")
    parser.add_argument("--node-name", default="ambfpp_plugin", help="ROS node name (default ambfpp_plugin)")
    args = parser.parse_args(rospy.myargv(sys.argv if argv is None else argv)[1:])
    try:
        run_node(args.config, node_name=args.node_name)
    except AmbfppError as e:
        print(f"ambfpp plugin: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
