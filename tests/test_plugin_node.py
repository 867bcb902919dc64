"""The AMBF plugin node against a real rosmaster: the node runs as a subprocess (as roslaunch or
``ambfpp plugin`` would start it) and a second subprocess, the *peer*, plays the tracker and AMBF:
it publishes input poses and records the commands, /tf and ~status the node sends. The expected
poses are computed here with plain numpy and scipy, independently of the plugin's code."""

import json
import subprocess
import sys
import time
import xmlrpc.client
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipelines.io import TransformRecord, write_transform_yaml
from conftest import random_transform
from ros_support import Master, Peer, free_port, node_with_peer, ros_env, start_node, stop_process

pytest.importorskip("rospy")

REPO = Path(__file__).resolve().parents[1]
NODE = "plugin_test"
DRILL, MICRO, STYLUS, PROBE = "/atracsys/Drill/measured_cp", "/atracsys/Microscope/measured_cp", "/haptic/stylus", "/probe/pose"
CMD = {"drill": "/ambf/env/drill/Command", "microscope": "/ambf/env/cameras/microscope/Command",
       "stylus": "/ambf/env/stylus/Command", "probe": "/ambf/env/probe/Command", "phantom": "/ambf/env/phantom/Command"}
STATUS = f"/{NODE}/status"
SCALE = 10.0
TOL_M, TOL_RAD = 1e-6, 1e-6

# --------------------------------------------------------------------------- independent maths
def T_from_pq(pq):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(pq[3:7]).as_matrix()
    T[:3, 3] = pq[:3]
    return T


def pq_from_T(T):
    return list(T[:3, 3]) + list(Rotation.from_matrix(T[:3, :3]).as_quat())


def polar_rotation(M):
    U, _, Vt = np.linalg.svd(M)
    return U @ Vt


#: AMBF's camera frame in OpenCV camera coordinates: AMBF x = back (−z_cv), y = right (x_cv), z = up (−y_cv)
R_CV_AMBF = np.column_stack([[0, 0, -1], [1, 0, 0], [0, -1, 0]]).astype(float)


def expected_rigid(W, pre, T_in, post, scale=SCALE):
    T = W @ pre @ T_in @ post
    T[:3, 3] *= scale
    return T


def expected_affine(W, A, T_in, scale=SCALE):
    out = np.eye(4)
    out[:3, :3] = W[:3, :3] @ polar_rotation(A[:3, :3]) @ T_in[:3, :3]
    out[:3, 3] = scale * (W[:3, :3] @ (A[:3, :3] @ T_in[:3, 3] + A[:3, 3]) + W[:3, 3])
    return out


def pose_close(row_pq, T, tol_m=TOL_M, tol_rad=TOL_RAD):
    dt = np.linalg.norm(np.asarray(row_pq[:3]) - T[:3, 3])
    dr = (Rotation.from_quat(row_pq[3:7]).inv() * Rotation.from_matrix(T[:3, :3])).magnitude()
    return dt <= tol_m and dr <= tol_rad


# --------------------------------------------------------------------------- the scene
@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Write a scene with every kind of link; returns (path, dict of the ground-truth matrices)."""
    d = tmp_path_factory.mktemp("scene")
    rng = np.random.default_rng(20240605)
    gt = {"W": random_transform(rng, 0.5), "drill_pre": random_transform(rng, 0.1), "tip": np.eye(4), "X": random_transform(rng, 0.08),
          "phantom": random_transform(rng, 0.6), "probe_post": random_transform(rng, 0.05)}
    gt["tip"][:3, 3] = [0.01, -0.02, 0.16]
    A = np.eye(4)
    A[:3, :3] = Rotation.from_rotvec([0.2, -0.1, 0.4]).as_matrix() @ np.array([[1.02, 0.03, 0], [0, 0.97, 0.02],
                                                                                [0.01, 0, 1.05]])
    A[:3, 3] = [0.05, -0.1, 0.2]
    gt["A"] = A
    write_transform_yaml(d / "world_tracker.yaml", TransformRecord(gt["W"], parent="world", child="tracker"))
    write_transform_yaml(d / "drill_tip.yaml", TransformRecord(gt["tip"], parent="drill_marker", child="tip"))
    write_transform_yaml(d / "hand_eye.yaml", TransformRecord(gt["X"], parent="micro_marker", child="cam"))
    write_transform_yaml(d / "haptic.yaml", TransformRecord(A, parent="tracker", child="haptic", transform_type="affine"))
    # the phantom file stores the inverse, T_phantom_tracker, to exercise `inverse: true`
    write_transform_yaml(d / "phantom_tracker.yaml",
                         TransformRecord(np.linalg.inv(gt["phantom"]), parent="phantom", child="tracker"))
    pre_mm = gt["drill_pre"].copy()
    pre_mm[:3, 3] *= 1e3
    q_post = Rotation.from_matrix(gt["probe_post"][:3, :3]).as_quat()
    doc = {
        "world": {"T_world_tracker": "world_tracker.yaml", "scale": SCALE},
        "rate_hz": 50, "status_rate_hz": 20, "log_period_s": 1, "tf": {"parent_frame": "ambf_world"},
        "objects": {
            "drill": {"kind": "body", "topic": DRILL, "T_pre": {"matrix": pre_mm.tolist(), "units": "mm"},
                      "T_post": "drill_tip.yaml"},
            "microscope": {"kind": "camera", "topic": MICRO, "T_post": {"file": "hand_eye.yaml"}},
            "stylus": {"kind": "body", "topic": STYLUS, "type": "TransformStamped", "T_pre": {"file": "haptic.yaml"}},
            "probe": {"kind": "body", "topic": PROBE, "type": "Pose",
                      "T_post": {"translation": gt["probe_post"][:3, 3].tolist(), "quaternion_xyzw": q_post.tolist()}},
            "phantom": {"kind": "body", "pose": {"file": "phantom_tracker.yaml", "inverse": True}},
        }}
    import yaml
    (d / "scene.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return d / "scene.yaml", gt


@pytest.fixture(scope="module")
def rig(scene, tmp_path_factory):
    """A master, the node (python -m ambf_plugin.node with roslaunch-style remaps) and a peer."""
    pubs = {DRILL: "PoseStamped", MICRO: "PoseStamped", STYLUS: "TransformStamped", PROBE: "Pose"}
    subs = {**{t: ("CameraCmd" if k == "microscope" else "RigidBodyCmd") for k, t in CMD.items()},
            STATUS: "String", "/tf": "TFMessage"}
    with node_with_peer(tmp_path_factory, scene[0], NODE, pubs, subs) as (peer, _, node, log):
        yield peer, scene[1], node, log


def send_and_wait(peer, topic, cmd_topic, items, expected, timeout=3.0):
    """Publish items; wait for a command matching ``expected`` (4×4); return the rows received
    on cmd_topic from just before publishing up to and including that command."""
    start = peer.count(cmd_topic)
    peer.publish(topic, items)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rows = peer.rows(cmd_topic, start)
        for i, r in enumerate(rows):
            if pose_close(r[2:9], expected):
                return rows[: i + 1]
        peer.wait(cmd_topic, start + len(rows) + 1, timeout=0.2)
    raise AssertionError(f"no command on {cmd_topic} matched the expected pose within {timeout} s; last "
                         f"{peer.rows(cmd_topic, start)[-1:] if peer.count(cmd_topic) > start else 'none'}")


def latest_status(peer, start=None, after=None, timeout=3.0, until=lambda s: True):
    """The newest ~status JSON the node made after wall time ``after`` that satisfies ``until``,
    among those received since row ``start`` (default: the last few)."""
    deadline = time.monotonic() + timeout
    start = max(0, peer.count(STATUS) - 5) if start is None else start
    while True:
        rows = peer.rows(STATUS, start)
        for _, data in reversed(rows):
            s = json.loads(data)
            if (after is None or s["time"] > after) and until(s):
                return s
        if time.monotonic() > deadline:
            raise AssertionError("no matching status message")
        time.sleep(0.02)


def stamp_now():
    return time.time_ns()


# --------------------------------------------------------------------------- tests
def test_commands_match_the_numpy_chain(rig):
    peer, gt, _, _ = rig
    rng = np.random.default_rng(7)
    W = gt["W"]
    cases = [
        ("drill", DRILL, lambda T: expected_rigid(W, gt["drill_pre"], T, gt["tip"])),
        ("microscope", MICRO, lambda T: expected_rigid(W, np.eye(4), T, gt["X"] @ _R4(R_CV_AMBF))),
        ("stylus", STYLUS, lambda T: expected_affine(W, gt["A"], T)),
        ("probe", PROBE, lambda T: expected_rigid(W, np.eye(4), T, gt["probe_post"])),
    ]
    for name, topic, expect in cases:
        for _ in range(2):
            T_in = random_transform(rng, 0.4)
            rows = send_and_wait(peer, topic, CMD[name], [[stamp_now()] + pq_from_T(T_in)], expect(T_in))
            flag = rows[-1][9]
            assert flag == 1, f"{name}: cartesian_cmd_type / enable_position_controller is {flag}"
    # the fixed phantom: T_world_phantom = S · W · (T_phantom_tracker)⁻¹, republished continuously
    n = peer.wait(CMD["phantom"], 1)
    assert n >= 1
    row = peer.rows(CMD["phantom"], n - 1)[0]
    assert pose_close(row[2:9], expected_rigid(W, np.eye(4), gt["phantom"], np.eye(4)))


def _R4(R):
    T = np.eye(4)
    T[:3, :3] = R
    return T


def test_camera_looks_where_the_opencv_camera_looks(rig):
    """AMBF's camera looks along its −x axis with +z up: that must be the OpenCV camera's +z and −y."""
    peer, gt, _, _ = rig
    T_in = random_transform(np.random.default_rng(11), 0.3)
    T_cv = gt["W"] @ T_in @ gt["X"]
    exp = expected_rigid(gt["W"], np.eye(4), T_in, gt["X"] @ _R4(R_CV_AMBF))
    row = send_and_wait(peer, MICRO, CMD["microscope"], [[stamp_now()] + pq_from_T(T_in)], exp)[-1]
    R = Rotation.from_quat(row[5:9]).as_matrix()
    np.testing.assert_allclose(R @ [-1, 0, 0], T_cv[:3, :3] @ [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(R @ [0, 0, 1], T_cv[:3, :3] @ [0, -1, 0], atol=1e-9)


def test_bad_inputs_never_reach_the_output(rig):
    peer, gt, _, _ = rig
    W, pre, tip = gt["W"], gt["drill_pre"], gt["tip"]
    rng = np.random.default_rng(3)
    before = latest_status(peer, after=time.time())["objects"]["drill"]     # counts every earlier input
    status_start = peer.count(STATUS)
    good, later = random_transform(rng, 0.3), random_transform(rng, 0.3)
    t0 = stamp_now()
    send_and_wait(peer, DRILL, CMD["drill"], [[t0] + pq_from_T(good)], expected_rigid(W, pre, good, tip))
    start = peer.count(CMD["drill"])
    bad = [pq_from_T(random_transform(rng, 0.3)) for _ in range(5)]
    bad[1][0] = float("nan")
    bad[2][3:7] = list(np.asarray(bad[2][3:7]) * 1.5)          # |q| = 1.5
    items = [[0] + bad[0],                                     # hidden (stamp 0)
             [t0 + 1_000_000] + bad[1],                        # NaN
             [t0 + 2_000_000] + bad[2],                        # non-unit quaternion
             [t0 - 1_000_000] + bad[3],                        # older than the last accepted
             [t0] + bad[4]]                                    # equal to the last accepted
    peer.publish(DRILL, items, period=0.002)
    # a quaternion 4e-4 off unit length is within the tolerance: normalised and used
    near = pq_from_T(later)
    near[3:7] = list(np.asarray(near[3:7]) * (1 + 4e-4))
    send_and_wait(peer, DRILL, CMD["drill"], [[t0 + 3_000_000] + near], expected_rigid(W, pre, later, tip))
    for r in peer.rows(CMD["drill"], start):                    # every command since the bad inputs
        assert pose_close(r[2:9], expected_rigid(W, pre, good, tip)) or \
            pose_close(r[2:9], expected_rigid(W, pre, later, tip)), f"a rejected pose was commanded: {r}"
    # the unstamped Pose input has no hidden/out-of-order notion, but NaN is still refused
    peer.publish(PROBE, [[None, float("nan"), 0, 0, 0, 0, 0, 1]])
    want = {"hidden": 1, "nan": 1, "non_unit": 1, "out_of_order": 2, "accepted": 2, "received": 7}
    s = latest_status(peer, status_start,
                      until=lambda s: all(s["objects"]["drill"][k] - before[k] >= v for k, v in want.items())
                      and s["objects"]["probe"]["nan"] >= 1)
    drill = s["objects"]["drill"]
    assert {k: drill[k] - before[k] for k in want} == want
    reasons = ("hidden", "nan", "non_unit", "future", "out_of_order", "rejected_output")
    assert drill["last_reject"] is None or drill["last_reject"]["reason"] in reasons
    assert drill["received"] == drill["accepted"] + sum(drill[r] for r in reasons)


def test_steady_republish_keeps_commands_fresh_while_input_is_silent(rig):
    peer, gt, _, _ = rig
    # one input, then silence: count the commands from the first one that carries it (on a loaded
    # machine the node may publish the previous pose a few more times before it reads the input)
    send_and_wait(peer, DRILL, CMD["drill"], [[stamp_now()] + pq_from_T(np.eye(4))],
                  expected_rigid(gt["W"], gt["drill_pre"], np.eye(4), gt["tip"]))
    for name in ("drill", "phantom"):
        start = peer.count(CMD[name])
        peer.wait(CMD[name], start + 25, timeout=3.0)
        rows = np.array([r[:9] for r in peer.rows(CMD[name], start)][:25])
        assert len(rows) == 25
        gaps = np.diff(rows[:, 0])
        age = rows[:, 0] - rows[:, 1]
        assert gaps.max() < 0.1 and age.max() < 0.1, f"{name}: max gap {gaps.max():.3f} s, max age {age.max():.3f} s"
        assert np.allclose(rows[:, 2:9], rows[-1, 2:9]), f"{name}: the held pose changed while the input was silent"
        # the steady rate is 50 Hz: 25 commands take about half a second
        assert 0.3 < rows[-1, 0] - rows[0, 0] < 1.5


def test_status_reports_rates_latency_and_master(rig):
    peer, _, _, _ = rig
    status_start = peer.count(STATUS)
    sent = peer.publish(DRILL, [[stamp_now() + i * 1000] + pq_from_T(np.eye(4)) for i in range(40)], period=0.005)
    s = latest_status(peer, status_start, after=sent[-1],
                      until=lambda s: s["objects"]["drill"]["latency_ms"]["callback_to_publish"])
    d = s["objects"]["drill"]
    assert s["node"] == f"/{NODE}" and s["master"]["up"] and s["master"]["restarts"] == 0
    for key in ("input_hz", "output_hz", "last_input_age_s", "last_accepted_age_s", "position", "quaternion_xyzw"):
        assert d[key] is not None, key
    lat = d["latency_ms"]["callback_to_publish"]
    assert 0 < lat["median"] <= lat["p99"] <= lat["max"] < 1000
    assert d["latency_ms"]["stamp_to_publish"]["n"] >= 1
    assert s["objects"]["phantom"]["fixed"] and s["objects"]["phantom"]["input"] is None
    assert s["objects"]["phantom"]["output_hz"] > 10


def test_tf_carries_the_commanded_poses(rig):
    peer, gt, _, _ = rig
    T_in = random_transform(np.random.default_rng(5), 0.3)
    exp = expected_rigid(gt["W"], gt["drill_pre"], T_in, gt["tip"])
    start = peer.count("/tf")
    send_and_wait(peer, DRILL, CMD["drill"], [[stamp_now()] + pq_from_T(T_in)], exp)
    peer.wait("/tf", start + 1)
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline:
        rows = peer.rows("/tf", start)
        hits = [r for r in rows if r[2:4] == ["ambf_world", "drill"] and pose_close(r[4:11], exp)]
        if hits and "phantom" in {r[3] for r in rows}:
            break
        time.sleep(0.02)
    assert hits, "no /tf transform ambf_world → drill at the commanded pose"
    assert "phantom" in {r[3] for r in rows}, "the fixed phantom is not on /tf"


def test_node_logs_status_lines(rig):
    _, _, _, log = rig
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline:
        log.flush()
        log.seek(0)
        text = log.read()
        if "drill: in " in text and "out-of-order" in text:
            break
        time.sleep(0.05)
    assert "drill: in " in text and "phantom: in " in text


def test_master_restart_reconnects_within_2_s(tmp_path):
    """Stop and restart the master on the same port: the node (started through the ambfpp CLI)
    keeps publishing to connected peers while it is down and re-registers within 2 s."""
    import yaml
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump(
        {"status_rate_hz": 10, "objects": {"drill": {"kind": "body", "topic": DRILL}}}))
    master = Master(tmp_path / "home").start()
    ambfpp = Path(sys.executable).parent / "ambfpp"
    node_name = "plugin_restart"
    with open(tmp_path / "node.log", "w+") as log:
        node = start_node(master.env, [str(ambfpp), "plugin", "--config", str(tmp_path / "scene.yaml"),
                                       "--node-name", node_name], log)
        a = b = None
        try:
            a = Peer(master.env, name="peer_a", pubs={DRILL: "PoseStamped"}, subs={CMD["drill"]: "RigidBodyCmd"})
            a.connected()
            T1 = random_transform(np.random.default_rng(1), 0.3)
            send_and_wait(a, DRILL, CMD["drill"], [[stamp_now()] + pq_from_T(T1)], T1)
            master.stop()
            n = a.count(CMD["drill"])
            assert a.wait(CMD["drill"], n + 10, timeout=2.0) >= n + 10, "commands stopped while the master was down"
            a.close()
            a = None
            master.start()                      # same port; returns once getPid answers
            t_back = time.monotonic()
            proxy = xmlrpc.client.ServerProxy(master.uri)
            while True:
                _, _, (pubs, subs, _) = proxy.getSystemState("/test")
                pubs, subs = dict(pubs), dict(subs)
                if f"/{node_name}" in pubs.get(CMD["drill"], []) and f"/{node_name}" in subs.get(DRILL, []):
                    break
                assert time.monotonic() - t_back < 2.0, f"node not re-registered 2 s after the master's return: {pubs} {subs}"
                time.sleep(0.01)
            t_registered = time.monotonic() - t_back
            b = Peer(master.env, name="peer_b", pubs={DRILL: "PoseStamped"},
                     subs={CMD["drill"]: "RigidBodyCmd", f"/{node_name}/status": "String"})
            b.connected()
            T2 = random_transform(np.random.default_rng(2), 0.3)
            send_and_wait(b, DRILL, CMD["drill"], [[stamp_now()] + pq_from_T(T2)], T2)
            t_flow = time.monotonic() - t_back
            b.wait(f"/{node_name}/status", 1)
            s = json.loads(b.rows(f"/{node_name}/status")[-1][1])
            assert s["master"]["restarts"] == 1 and s["master"]["up"]
            assert s["master"]["last_reregister_ms"] < 2000
            print(f"re-registered {t_registered * 1e3:.0f} ms after the master's return "
                  f"(node's own figure {s['master']['last_reregister_ms']:.0f} ms); "
                  f"data flowing through a fresh peer after {t_flow:.2f} s")
        finally:
            for p in (a, b):
                if p:
                    p.close()
            stop_process(node)
            master.stop()


@pytest.mark.parametrize("how", ["module", "cli"])
def test_bad_config_fails_fast_with_one_line(tmp_path, how):
    import yaml
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump(
        {"objects": {"drill": {"kind": "body", "topic": DRILL, "T_post": {"file": "tip.yaml"}}}}))
    env = ros_env(free_port(), tmp_path / "home")          # no master: the node must not get that far
    args = ([sys.executable, "-m", "ambf_plugin.node", "--config", "scene.yaml", "__name:=x"] if how == "module"
            else [str(Path(sys.executable).parent / "ambfpp"), "plugin", "--config", "scene.yaml"])
    r = subprocess.run(args, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "scene.yaml: objects.drill.T_post.file: no such file 'tip.yaml'" in lines[0]
