"""The plugin never publishes a wrong pose, a wild stamp never freezes a tool, one slow
subscriber never stalls the other objects, and /diagnostics says what happened (issue 13).

Against a real rosmaster: the node runs as a subprocess, the peer (tests/ros_support.py) plays the
tracker and AMBF. Expected poses are computed here: the scene has identity transforms and
``scale: 2``, so a command is the input with its translation doubled."""

import json
import socket
import struct
import time
import xmlrpc.client

import numpy as np
import pytest
import yaml

from ros_support import Peer, node_with_peer

pytest.importorskip("rospy")

NODE = "plugin_safety"
DRILL, POINTER = "/atracsys/Drill/measured_cp", "/atracsys/Pointer/measured_cp"
CMD = {"drill": "/ambf/env/drill/Command", "pointer": "/ambf/env/pointer/Command",
       "phantom": "/ambf/env/phantom/Command"}
STATUS, DIAG = f"/{NODE}/status", "/diagnostics"
SCALE = 2.0
REASONS = ("hidden", "nan", "non_unit", "future", "out_of_order", "rejected_output")


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    (d / "scene.yaml").write_text(yaml.safe_dump({
        "world": {"scale": SCALE}, "rate_hz": 50, "status_rate_hz": 10, "log_period_s": 0, "future_margin_s": 1.0,
        "objects": {"drill": {"kind": "body", "topic": DRILL}, "pointer": {"kind": "body", "topic": POINTER},
                    "phantom": {"kind": "body", "pose": {"translation": [0.1, 0.2, 0.3]}}}}))
    subs = {**{t: "RigidBodyCmd" for t in CMD.values()}, STATUS: "String", DIAG: "DiagnosticArray"}
    with node_with_peer(tmp_path_factory, d / "scene.yaml", NODE, {DRILL: "PoseStamped", POINTER: "PoseStamped"},
                        subs) as (peer, master, node, _):
        yield peer, master, node


def now_ns():
    return time.time_ns()


def wait_command(peer, topic, start, position, timeout=3.0):
    """Rows on ``topic`` from row ``start`` up to the first whose position is ``position`` (AMBF units)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rows = peer.rows(topic, start)
        for i, r in enumerate(rows):
            if np.allclose(r[2:5], position, atol=1e-9, rtol=0):
                return rows[: i + 1]
        peer.wait(topic, start + len(rows) + 1, timeout=0.2)
    raise AssertionError(f"no command at {position} on {topic} within {timeout} s")


def status_after(peer, t_wall, until=lambda s: True, timeout=3.0):
    """The first ~status made after wall time ``t_wall`` that satisfies ``until``."""
    deadline = time.monotonic() + timeout
    while True:
        for _, data in peer.rows(STATUS, max(0, peer.count(STATUS) - 30)):
            s = json.loads(data)
            if s["time"] > t_wall and until(s):
                return s
        if time.monotonic() > deadline:
            raise AssertionError("no matching ~status")
        time.sleep(0.02)


def diagnostics_after(peer, t_wall, until, timeout=3.0):
    """{object: diagnostic} of the first /diagnostics received after wall time ``t_wall`` whose
    statuses satisfy ``until``."""
    deadline = time.monotonic() + timeout
    while True:
        for recv, _, statuses in peer.rows(DIAG, max(0, peer.count(DIAG) - 30)):
            by = {s["name"].split(": ", 1)[1]: s for s in statuses}
            if recv > t_wall and until(by):
                return by
        if time.monotonic() > deadline:
            raise AssertionError("no matching /diagnostics")
        time.sleep(0.02)


def pose(x, y, z, q=(0.0, 0.0, 0.0, 1.0)):
    return [x, y, z, *q]


# --------------------------------------------------------------------------- never a wrong pose
def test_overflowing_input_holds_the_last_good_pose_and_is_counted(rig):
    """(1e308, 1e308, 1e308) is finite and passes the input checks; times scale 2 it is inf. The
    drill must hold its last good pose (re-sent by the steady loop) and count rejected_output."""
    peer, _, _ = rig
    t_before = time.time()
    before = status_after(peer, t_before)["objects"]["drill"]
    start = peer.count(CMD["drill"])
    t0 = now_ns()
    peer.publish(DRILL, [[t0] + pose(0.1, 0.2, 0.3)])
    wait_command(peer, CMD["drill"], start, [0.2, 0.4, 0.6])
    good_at = peer.count(CMD["drill"])
    peer.publish(DRILL, [[t0 + 1_000_000] + pose(1e308, 1e308, 1e308)])
    peer.publish(DRILL, [[t0 + 2_000_000] + pose(1e308, -1e308, 0.0)])
    s = status_after(peer, time.time(), until=lambda s: s["objects"]["drill"]["rejected_output"]
                     - before["rejected_output"] >= 2)
    n = peer.wait(CMD["drill"], good_at + 10, timeout=3.0)     # 10 steady re-sends after the rejections
    rows = np.array([r[2:9] for r in peer.rows(CMD["drill"], good_at - 1)], dtype=float)
    assert n >= good_at + 10 and np.all(np.isfinite(rows)), "a non-finite pose was commanded"
    np.testing.assert_allclose(rows[:, :3], np.tile([0.2, 0.4, 0.6], (len(rows), 1)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 3:7], axis=1), 1.0, atol=1e-9)
    d = s["objects"]["drill"]
    assert d["rejected_output"] - before["rejected_output"] == 2 and d["accepted"] - before["accepted"] == 1
    assert d["last_reject"]["reason"] == "rejected_output" and "NaN/inf" in d["last_reject"]["detail"]
    assert d["received"] == d["accepted"] + sum(d[r] for r in REASONS)
    # the held pose is the last good one, and the next good input drives the tool again
    assert d["position"] == pytest.approx([0.2, 0.4, 0.6], abs=1e-12)
    start = peer.count(CMD["drill"])
    peer.publish(DRILL, [[t0 + 3_000_000] + pose(-0.1, 0.0, 0.05)])
    wait_command(peer, CMD["drill"], start, [-0.2, 0.0, 0.1])


def test_a_future_stamp_is_rejected_and_does_not_freeze_the_tool(rig):
    """One sample stamped now + 1e6 s is refused as `future`; the next correct (older) sample is
    still accepted, because the future stamp never became the last accepted one."""
    peer, _, _ = rig
    before = status_after(peer, time.time())["objects"]["drill"]
    t0 = now_ns()
    start = peer.count(CMD["drill"])
    peer.publish(DRILL, [[t0] + pose(0.01, 0.02, 0.03)])
    wait_command(peer, CMD["drill"], start, [0.02, 0.04, 0.06])
    after_good = peer.count(CMD["drill"])
    peer.publish(DRILL, [[t0 + 10**15] + pose(0.5, 0.5, 0.5)])          # now + 1e6 s
    peer.publish(DRILL, [[t0 + 1_500_000_000] + pose(0.5, 0.5, 0.5)])   # 1.5 s ahead: beyond the 1 s margin
    peer.publish(DRILL, [[t0 + 1_000_000] + pose(0.04, 0.0, 0.0)])      # correct, 1 ms after the last good one
    rows = wait_command(peer, CMD["drill"], after_good, [0.08, 0.0, 0.0])
    assert not any(np.allclose(r[2:5], [1.0, 1.0, 1.0]) for r in rows), "a future-stamped pose was commanded"
    s = status_after(peer, time.time(), until=lambda s: s["objects"]["drill"]["future"] - before["future"] >= 2)
    d = s["objects"]["drill"]
    assert d["future"] - before["future"] == 2 and d["out_of_order"] == before["out_of_order"]
    assert d["accepted"] - before["accepted"] == 2
    assert d["last_reject"]["reason"] == "future" and "ahead of the node's clock" in d["last_reject"]["detail"]
    # the command stamp is the node's clock, not the input's
    assert all(abs(r[10] - time.time_ns()) < 60 * 10**9 for r in rows)


# --------------------------------------------------------------------------- /diagnostics
def test_diagnostics_error_warn_and_ok(rig):
    peer, _, _ = rig
    t0 = now_ns()
    peer.publish(DRILL, [[t0] + pose(0.0, 0.0, 0.1)])
    t_future = time.time()
    peer.publish(DRILL, [[t0 + 10**15] + pose(0.0, 0.0, 0.2)])
    by = diagnostics_after(peer, t_future, lambda by: by["drill"]["level"] == 2)
    drill = by["drill"]
    assert "future" in drill["message"] and drill["hardware_id"] == CMD["drill"]
    assert int(drill["values"]["future"]) >= 1 and drill["values"]["command"] == CMD["drill"]
    for key in ("received", "accepted", "published") + REASONS:
        assert key in drill["values"], key
    assert by["phantom"]["level"] == 0 and by["phantom"]["message"] == "fixed pose"
    # the pointer has never had an input: stale → WARN
    assert by["pointer"]["level"] == 1 and "no accepted input" in by["pointer"]["message"]
    assert by["drill"]["name"] == f"{NODE}: drill"
    # a hidden tool warns
    t_hidden = time.time()
    peer.publish(POINTER, [[0] + pose(0, 0, 0)])
    by = diagnostics_after(peer, t_hidden, lambda by: "hidden" in by["pointer"]["message"])
    assert by["pointer"]["level"] == 1
    # good inputs streaming and no new rejection: OK again (the ERROR covers only the window it rose in)
    t_stream = time.time()
    peer.publish(DRILL, [[now_ns() + i * 1000] + pose(0.0, 0.0, 0.3) for i in range(60)], period=0.01)
    by = diagnostics_after(peer, t_stream + 0.25, lambda by: True)
    assert by["drill"]["level"] == 0, by["drill"]
    assert by["drill"]["message"].startswith("tracking at")


def test_diagnostic_classes_have_ros_md5_sums():
    """The DiagnosticArray the node publishes is ROS's (generated when Debian's python3-diagnostic-msgs
    is missing): rqt_robot_monitor / rostopic only connect when the md5 sums agree."""
    from ambf_plugin.node import diagnostic_msgs_module
    m = diagnostic_msgs_module()
    assert m.DiagnosticArray._md5sum == "60810da900de1dd6ddd437c3503511da"
    assert m.DiagnosticStatus._md5sum == "d0ce08bc6e5ba34c7754f563a9cabaf1"
    assert m.KeyValue._md5sum == "cf57fdc6617a881a88c16e768132149c"
    assert (m.DiagnosticStatus.OK, m.DiagnosticStatus.WARN, m.DiagnosticStatus.ERROR) == (0, 1, 2)


def test_diagnostic_entries_levels_follow_the_counters():
    from ambf_plugin.node import diagnostic_entries

    def obj(**kw):
        o = dict(kind="body", fixed=False, input="/t", command="/c", input_hz=100.0, output_hz=100.0, received=0,
                 accepted=0, published=0, last_input_age_s=0.01, last_accepted_age_s=0.01, last_reject=None,
                 **{r: 0 for r in REASONS})
        o.update(kw)
        return o

    status = {"node": "/n", "objects": {"a": obj(rejected_output=3), "b": obj(future=1, hidden=5), "c": obj(hidden=2),
                                        "d": obj(), "e": obj(last_accepted_age_s=2.0), "f": obj(fixed=True, input=None,
                                                                                             last_accepted_age_s=None)}}
    levels = {e["name"]: e["level"] for e in diagnostic_entries(status)}
    assert levels == {"n: a": 2, "n: b": 2, "n: c": 1, "n: d": 0, "n: e": 1, "n: f": 0}
    # counters that did not rise since the previous diagnostics no longer count
    prev = {name: dict(o) for name, o in status["objects"].items()}
    levels = {e["name"]: e["level"] for e in diagnostic_entries(status, prev)}
    assert levels == {"n: a": 0, "n: b": 0, "n: c": 0, "n: d": 0, "n: e": 1, "n: f": 0}


# --------------------------------------------------------------------------- a slow subscriber
def _recv_exact(s, n):
    b = b""
    while len(b) < n:
        chunk = s.recv(n - len(b))
        if not chunk:
            raise ConnectionError("closed")
        b += chunk
    return b


def stalled_subscriber(master_uri, node, topic, type_name, md5):
    """A TCPROS subscriber that completes the handshake and then never reads: the node's
    synchronous publish() to it blocks once the socket buffers are full."""
    caller = "/stalled_subscriber"
    code, msg, node_uri = xmlrpc.client.ServerProxy(master_uri).lookupNode(caller, node)
    assert code == 1, msg
    code, msg, proto = xmlrpc.client.ServerProxy(node_uri).requestTopic(caller, topic, [["TCPROS"]])
    assert code == 1, msg
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect((proto[1], proto[2]))
    fields = [f"{k}={v}".encode() for k, v in (("callerid", caller), ("topic", topic), ("md5sum", md5),
                                               ("type", type_name), ("tcp_nodelay", "1"))]
    body = b"".join(struct.pack("<I", len(f)) + f for f in fields)
    s.sendall(struct.pack("<I", len(body)) + body)
    _recv_exact(s, struct.unpack("<I", _recv_exact(s, 4))[0])      # the node's reply header
    return s


def test_a_stalled_subscriber_blocks_only_its_own_object(rig):
    """A subscriber of the drill's command that stops reading blocks the drill's publish(); the
    phantom's steady re-sends, the pointer's commands, ~status and /diagnostics must go on."""
    peer, master, _ = rig
    from ambf_plugin.msgs import load
    cls = load().RigidBodyCmd
    slow = stalled_subscriber(master.uri, f"/{NODE}", CMD["drill"], cls._type, cls._md5sum)
    flooder = Peer(master.env, name="flooder", pubs={DRILL: "PoseStamped"}, subs={})
    try:
        flooder.connected()
        flooder.proc.stdin.write(json.dumps({"op": "flood", "topic": DRILL, "n": 3_000_000}) + "\n")
        flooder.proc.stdin.flush()
        # wait until the drill's command stream is stuck: published flat over >= 0.5 s of status
        deadline, stuck = time.monotonic() + 90, None
        while time.monotonic() < deadline and stuck is None:
            rows = [json.loads(x) for _, x in peer.rows(STATUS, max(0, peer.count(STATUS) - 30))]
            for a in rows:
                later = [b for b in rows if b["time"] - a["time"] >= 0.5]
                if later and later[-1]["objects"]["drill"]["published"] == a["objects"]["drill"]["published"] \
                        and a["objects"]["drill"]["received"] > 0:
                    stuck = (a, later[-1])
                    break
            time.sleep(0.1)
        assert stuck is not None, "the drill's publish() never blocked: the stalled subscriber did not fill up"
        a, b = stuck
        dt = b["time"] - a["time"]
        # while the drill was stuck the phantom kept its 50 Hz steady re-sends and status kept coming
        assert b["objects"]["phantom"]["published"] - a["objects"]["phantom"]["published"] >= 0.5 * 50 * dt
        t = time.time()
        status_after(peer, t, timeout=2.0)
        n_diag = peer.count(DIAG)
        start = peer.count(CMD["pointer"])
        peer.publish(POINTER, [[now_ns()] + pose(0.3, 0.0, 0.0)])
        wait_command(peer, CMD["pointer"], start, [0.6, 0.0, 0.0], timeout=2.0)
        start = peer.count(CMD["phantom"])
        assert peer.wait(CMD["phantom"], start + 10, timeout=2.0) >= start + 10
        assert peer.wait(DIAG, n_diag + 2, timeout=2.0) >= n_diag + 2
        last = json.loads(peer.rows(STATUS, peer.count(STATUS) - 1)[0][1])
        assert last["objects"]["drill"]["published"] == b["objects"]["drill"]["published"], "drill not stuck"
    finally:
        slow.close()
        flooder.proc.kill()
        flooder.proc.wait()
