"""A real ROS 1 master for integration tests: ``rosmaster --core`` on a free port, with a
private ROS_HOME, and the environment a child process needs to reach it; the *peer* (a rospy
node in its own process that plays the tracker, AMBF and ROS tools: it publishes input poses and
records what the plugin node sends), and helpers to start and stop the node itself."""

import json
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ros_env(port, ros_home):
    """os.environ plus ROS_MASTER_URI / ROS_IP / ROS_HOME for a master on ``port``."""
    env = dict(os.environ)
    env.update(ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_IP="127.0.0.1", ROS_HOSTNAME="127.0.0.1",
               ROS_HOME=str(ros_home), PYTHONUNBUFFERED="1")
    env.pop("ROS_NAMESPACE", None)
    return env


def wait_for_master(uri, timeout=10.0):
    """Block until the master at ``uri`` answers getPid; returns its pid."""
    import xmlrpc.client
    deadline = time.monotonic() + timeout
    while True:
        try:
            code, _, pid = xmlrpc.client.ServerProxy(uri).getPid("/test")
            if code == 1:
                return pid
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"no ROS master at {uri} after {timeout} s")
        time.sleep(0.02)


class Master:
    """A running rosmaster: ``env`` for child processes, ``uri``, ``stop()`` and ``start()``
    (the same port, so a restart looks to nodes like the master coming back)."""

    def __init__(self, ros_home, port=None):
        self.port = port or free_port()
        self.env = ros_env(self.port, ros_home)
        self.uri = self.env["ROS_MASTER_URI"]
        self.proc = None

    def start(self):
        self.proc = subprocess.Popen(["rosmaster", "--core", "-p", str(self.port)], env=self.env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_for_master(self.uri)
        return self

    def stop(self):
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@contextmanager
def running_master(ros_home):
    m = Master(ros_home).start()
    try:
        yield m
    finally:
        m.stop()


# The peer: one rospy node in its own process, driven by JSON lines on stdin; replies are stdout
# lines starting with '@@'. Received messages are kept as rows [recv_wall_s, stamp_s, px, py, pz,
# qx, qy, qz, qw, flag] (commands; flag = cartesian_cmd_type or enable_position_controller),
# [recv_wall_s, json] (String), [recv_wall_s, stamp_s, parent, child, px, ..., qw] (TFMessage),
# [recv_wall_s, stamp_s, {fields}] (CameraInfo) or [recv_wall_s, stamp_s, [status dicts]] (DiagnosticArray);
# command rows end with the header stamp in integer ns.
PEER = r'''
import json, sys, threading, time, warnings
warnings.simplefilter("ignore")
import rospy
from geometry_msgs.msg import Pose, PoseStamped, TransformStamped
from std_msgs.msg import String
from ambf_plugin.msgs import load
m = load()
spec = json.loads(sys.argv[1])
classes = {"PoseStamped": PoseStamped, "TransformStamped": TransformStamped, "Pose": Pose, "String": String,
           "RigidBodyCmd": m.RigidBodyCmd, "CameraCmd": m.CameraCmd}
if "TFMessage" in spec["subs"].values():
    from tf2_msgs.msg import TFMessage
    classes["TFMessage"] = TFMessage
if "CameraInfo" in spec["subs"].values():
    from sensor_msgs.msg import CameraInfo
    classes["CameraInfo"] = CameraInfo
if "DiagnosticArray" in spec["subs"].values():
    from ambf_plugin.node import diagnostic_msgs_module
    classes["DiagnosticArray"] = diagnostic_msgs_module().DiagnosticArray
rospy.init_node(spec["name"], anonymous=True, disable_signals=True)
lock = threading.Lock()
recv = {t: [] for t in spec["subs"]}

def pq(p, q):
    return [p.x, p.y, p.z, q.x, q.y, q.z, q.w]

def cb(msg, topic):
    now = time.time()
    kind = spec["subs"][topic]
    if kind == "String":
        rows = [[now, msg.data]]
    elif kind == "CameraInfo":
        r = msg.roi
        rows = [[now, msg.header.stamp.to_sec(), {
            "stamp_ns": msg.header.stamp.to_nsec(), "frame_id": msg.header.frame_id, "width": msg.width,
            "height": msg.height, "distortion_model": msg.distortion_model, "D": list(msg.D), "K": list(msg.K),
            "R": list(msg.R), "P": list(msg.P), "binning_x": msg.binning_x, "binning_y": msg.binning_y,
            "roi": [r.x_offset, r.y_offset, r.height, r.width, bool(r.do_rectify)]}]]
    elif kind == "DiagnosticArray":
        rows = [[now, msg.header.stamp.to_sec(),
                 [{"level": s.level, "name": s.name, "message": s.message, "hardware_id": s.hardware_id,
                   "values": {kv.key: kv.value for kv in s.values}} for s in msg.status]]]
    elif kind == "TFMessage":
        rows = [[now, t.header.stamp.to_sec(), t.header.frame_id, t.child_frame_id] + pq(t.transform.translation, t.transform.rotation)
                for t in msg.transforms]
    else:
        flag = msg.enable_position_controller if kind == "CameraCmd" else msg.cartesian_cmd_type
        rows = [[now, msg.header.stamp.to_sec()] + pq(msg.pose.position, msg.pose.orientation) + [int(flag),
                 msg.header.stamp.to_nsec()]]
    with lock:
        recv[topic].extend(rows)

subs = {t: rospy.Subscriber(t, classes[k], cb, callback_args=t, tcp_nodelay=True) for t, k in spec["subs"].items()}
pubs = {t: rospy.Publisher(t, classes[k], queue_size=None, tcp_nodelay=True) for t, k in spec["pubs"].items()}

def make(topic, item):
    stamp, x = item[0], item[1:]
    kind = spec["pubs"][topic]
    msg = classes[kind]()
    if kind == "Pose":
        pose_p, pose_q = msg.position, msg.orientation
    elif kind == "PoseStamped":
        pose_p, pose_q = msg.pose.position, msg.pose.orientation
    else:
        pose_p, pose_q = msg.transform.translation, msg.transform.rotation
    if kind != "Pose":
        msg.header.stamp = rospy.Time.now() if stamp is None else rospy.Time(stamp // 10**9, stamp % 10**9)
    pose_p.x, pose_p.y, pose_p.z = x[:3]
    pose_q.x, pose_q.y, pose_q.z, pose_q.w = x[3:]
    return msg

def reply(obj):
    sys.stdout.write("@@" + json.dumps(obj) + "\n")
    sys.stdout.flush()

reply({"ready": True})
for line in sys.stdin:
    cmd = json.loads(line)
    op = cmd["op"]
    if op == "connected":
        deadline = time.time() + cmd["within"]
        while time.time() < deadline:
            if all(p.get_num_connections() > 0 for p in pubs.values()) and \
               all(s.get_num_connections() > 0 for s in subs.values()):
                break
            time.sleep(0.01)
        reply({"pubs": {t: p.get_num_connections() for t, p in pubs.items()},
               "subs": {t: s.get_num_connections() for t, s in subs.items()}})
    elif op == "publish":
        sent = []
        for item in cmd["items"]:
            msg = make(cmd["topic"], item)
            sent.append(time.time())
            pubs[cmd["topic"]].publish(msg)
            if cmd.get("period"):
                time.sleep(cmd["period"])
        reply({"sent": sent})
    elif op == "flood":                    # n identity poses stamped now, as fast as publish() returns
        pub = pubs[cmd["topic"]]
        for i in range(cmd["n"]):
            pub.publish(make(cmd["topic"], [None, 0, 0, 0, 0, 0, 0, 1]))
        reply({"flooded": cmd["n"]})
    elif op == "count":
        with lock:
            reply({t: len(r) for t, r in recv.items()})
    elif op == "get":
        with lock:
            reply(recv[cmd["topic"]][cmd.get("start", 0):])
    elif op == "wait":
        deadline = time.time() + cmd["within"]
        while len(recv[cmd["topic"]]) < cmd["n"] and time.time() < deadline:
            time.sleep(0.005)
        reply(len(recv[cmd["topic"]]))
    elif op == "quit":
        reply("bye")
        break
rospy.signal_shutdown("quit")
'''


class Peer:
    """Test-side handle of a peer subprocess (see PEER)."""

    def __init__(self, env, pubs, subs, name="peer", timeout=20.0):
        self.proc = subprocess.Popen([sys.executable, "-c", PEER, json.dumps({"name": name, "pubs": pubs, "subs": subs})],
                                     env=env, cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True, bufsize=1)
        self.lines = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        assert self._reply(timeout) == {"ready": True}

    def _read(self):
        for line in self.proc.stdout:
            if line.startswith("@@"):
                self.lines.put(json.loads(line[2:]))
        self.lines.put(None)

    def _reply(self, timeout):
        try:
            r = self.lines.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"peer did not answer within {timeout} s") from None
        assert r is not None, f"peer exited (rc {self.proc.poll()})"
        return r

    def call(self, op, timeout=20.0, **kw):
        self.proc.stdin.write(json.dumps(dict(op=op, **kw)) + "\n")
        self.proc.stdin.flush()
        return self._reply(timeout)

    def connected(self, timeout=15.0):
        r = self.call("connected", timeout=timeout + 5, within=timeout)
        assert all(r["pubs"].values()) and all(r["subs"].values()), f"peer not connected to the node: {r}"

    def publish(self, topic, items, period=0.0):
        return self.call("publish", topic=topic, items=items, period=period)["sent"]

    def rows(self, topic, start=0):
        return self.call("get", topic=topic, start=start)

    def count(self, topic):
        return self.call("count")[topic]

    def wait(self, topic, n, timeout=3.0):
        return self.call("wait", timeout=timeout + 5, topic=topic, n=n, within=timeout)

    def close(self):
        if self.proc.poll() is None:
            try:
                self.call("quit", timeout=5)
                self.proc.wait(5)
            except (AssertionError, OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


def start_node(env, args, log):
    return subprocess.Popen(args, env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)


def stop_process(proc):
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextmanager
def node_with_peer(tmp_path_factory, config, node_name, pubs, subs):
    """A fresh master, the plugin node (``python -m ambf_plugin.node --config CONFIG``, its output
    in a log file) and a connected :class:`Peer`; yields (peer, master, node, log) and stops all
    three afterwards."""
    master = Master(tmp_path_factory.mktemp("ros_home")).start()
    log = open(tmp_path_factory.mktemp("log") / "node.log", "w+")
    node = start_node(master.env, [sys.executable, "-m", "ambf_plugin.node", "--config", str(config),
                                   f"__name:={node_name}", "__log:=/dev/null"], log)
    peer = None
    try:
        peer = Peer(master.env, name="peer", pubs=pubs, subs=subs)
        peer.connected()
        yield peer, master, node, log
    finally:
        if peer:
            peer.close()
        stop_process(node)
        master.stop()
        log.close()
