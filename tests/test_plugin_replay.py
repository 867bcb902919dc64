"""ambf_plugin.replay: the schedule (pure numpy) and the rospy replay against a real rosmaster,
checked by a recorder node in its own process (raw messages, decoded here)."""

import base64
import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ambf_plugin.replay import load_replay, replay_files, replay_schedule
from pipelines.errors import PluginError
from pipelines.geometry import quat_to_matrix
from pipelines.errors import FileFormatError
from pipelines.io import PoseTrajectory, read_tum, write_tum
from pipelines.io import tum as tum_module
from ros_support import Master
from conftest import random_transform

#: a recorder node: subscribes (rospy.AnyMsg) to comma-separated topics and writes one JSON line per
#: message (topic, receive time, raw bytes in base64), the first ``count`` of each topic; exits once
#: every topic has ``count`` messages, or after ``timeout`` s
RECORDER = r"""
import base64, json, sys, threading, time
import rospy
topics, count, out, timeout = sys.argv[1].split(","), int(sys.argv[2]), sys.argv[3], float(sys.argv[4])
rospy.init_node("recorder", anonymous=True)
lock, done, n = threading.Lock(), threading.Event(), dict.fromkeys(topics, 0)
f = open(out, "w")
def cb(msg, topic):
    with lock:
        if n[topic] < count:
            f.write(json.dumps({"topic": topic, "t": time.time(), "raw": base64.b64encode(msg._buff).decode()}) + "\n")
        n[topic] += 1
        if min(n.values()) >= count:
            done.set()
subs = [rospy.Subscriber(t, rospy.AnyMsg, cb, t, tcp_nodelay=True) for t in topics]
print("ready", flush=True)
done.wait(timeout)
with lock:
    f.close()
print("received", n, flush=True)
"""


def start_recorder(env, topics, count, out_path, timeout=60.0):
    """Start the recorder node (``count`` messages per topic); returns the Popen once it has subscribed."""
    proc = subprocess.Popen([sys.executable, "-c", RECORDER, ",".join(topics), str(count), str(out_path), str(timeout)],
                            env=env, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    return proc


def read_recording(path, msg_class):
    """(topic, message) pairs of a recorder file, decoded with ``msg_class`` (one message class, or a
    mapping topic → class)."""
    rows = [json.loads(line) for line in Path(path).read_text().splitlines()]
    cls = msg_class if isinstance(msg_class, dict) else {r["topic"]: msg_class for r in rows}
    return [(r["topic"], cls[r["topic"]]().deserialize(base64.b64decode(r["raw"]))) for r in rows]


def pose_matrix(pose):
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w])
    T[:3, 3] = pose.position.x, pose.position.y, pose.position.z
    return T


@pytest.fixture
def master(tmp_path):
    m = Master(tmp_path / "ros_home").start()
    yield m
    m.stop()


def _trajectory(rng, n, t0, dt):
    return PoseTrajectory(t0 + dt * np.arange(n), np.array([random_transform(rng) for _ in range(n)]))


# --------------------------------------------------------------------------- schedule (no ROS)
def test_schedule_merges_files_in_time_order(rng):
    a = _trajectory(rng, 5, 100.00, 0.010)
    b = _trajectory(rng, 4, 100.005, 0.010)
    s = replay_schedule([a, b])
    assert len(s) == 9
    assert np.all(np.diff(s.offset_s) >= 0)
    assert list(s.stream) == [0, 1, 0, 1, 0, 1, 0, 1, 0]
    np.testing.assert_allclose(s.offset_s[:3], [0.0, 0.005, 0.010], atol=1e-9)
    np.testing.assert_array_equal(s.T[s.stream == 1], b.T)
    assert s.loop_gap_s == pytest.approx(0.010)
    assert not s.hidden.any()


def test_schedule_equal_stamps_keep_file_order(rng):
    a, b = _trajectory(rng, 3, 5.0, 0.1), _trajectory(rng, 3, 5.0, 0.1)
    assert list(replay_schedule([a, b]).stream) == [0, 1, 0, 1, 0, 1]


def test_schedule_hidden_lines_keep_their_place_and_hide_intervals(rng):
    a = _trajectory(rng, 8, 10.0, 0.1)
    a.times[[0, 3, 4, 7]] = 0.0       # hidden at the start, two in the middle, one at the end
    s = replay_schedule([a], hide=[(0.25, 0.45)])
    # hidden lines are interpolated by position between their visible neighbours (t = 10.1 .. 10.6)
    np.testing.assert_allclose(s.offset_s, np.arange(8) * 0.1 - 0.1, atol=1e-9)
    # stamp-0 lines 0, 3, 4, 7; the interval adds the sample at 0.4 s (line 5)
    assert list(s.hidden) == [True, False, False, True, True, True, False, True]
    s2 = replay_schedule([a], hide=[(0.05, 0.15)])
    assert list(np.flatnonzero(s2.hidden)) == [0, 2, 3, 4, 7]


@pytest.mark.parametrize("times, hide, match", [
    ([1.0, 0.9, 1.1], None, "must not decrease"),
    ([0.0, 0.0, 0.0], None, "no visible sample"),
    ([1.0, 1.1, 1.2], [(0.5, 0.2)], "start < end"),
    ([1.0, 1.1, 1.2], [(0.1, 0.2, 0.3)], "pairs"),
])
def test_schedule_rejects(times, hide, match):
    traj = PoseTrajectory(np.array(times), np.tile(np.eye(4), (3, 1, 1)))
    with pytest.raises(PluginError, match=match):
        replay_schedule([traj], hide=hide)


@pytest.mark.parametrize("kwargs, match", [
    (dict(topics=["/a", "/b"]), "one topic per TUM file"),
    (dict(topics=["/a"], rate=0.0), "positive speed factor"),
    (dict(topics=["/a"], start_delay=-1.0), "start_delay"),
    (dict(topics=["bad topic!"]), "--topic 'bad topic!': not a legal ROS topic name"),
    (dict(topics=["/a//b"]), "not a legal ROS topic name"),
    (dict(topics=[""]), "not a legal ROS topic name"),
    (dict(topics=["/a"], max_gap_s=0.0), "max_gap_s must be > 0"),
])
def test_replay_argument_errors(tmp_path, kwargs, match):
    write_tum(tmp_path / "a.tum", [1.0, 2.0], np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(PluginError, match=match):
        replay_files([tmp_path / "a.tum"], **kwargs)


def test_replay_without_master_says_so(tmp_path, monkeypatch):
    from ros_support import free_port
    write_tum(tmp_path / "a.tum", [1.0, 2.0], np.tile(np.eye(4), (2, 1, 1)))
    monkeypatch.setenv("ROS_MASTER_URI", f"http://127.0.0.1:{free_port()}")
    with pytest.raises(PluginError, match="no ROS master"):
        replay_files([tmp_path / "a.tum"], ["/a"])


def test_a_long_gap_between_poses_is_refused_at_load_time_with_file_and_line(tmp_path, capsys):
    from pipelines.cli import main
    p = tmp_path / "gap.tum"
    p.write_text("# tool\n1.0 0 0 0 0 0 0 1\n1.1 0 0 0 0 0 0 1\n\n1000001.0 0 0 0 0 0 0 1\n")
    with pytest.raises(FileFormatError, match=r"gap\.tum:5: stamp 1000001\.000000 s comes 1e\+06 s after the previous "
                                              r"pose \(line 3\): the replay would wait 1e\+06 s"):
        load_replay([p])
    # the wait is wall time: a fast enough rate makes it short, and a larger limit or none accepts it
    assert len(load_replay([p], rate=1e6).schedule) == 3
    assert len(load_replay([p], max_gap_s=None).schedule) == 3
    q = tmp_path / "later.tum"                          # each file is fine; together they leave a gap
    write_tum(q, [50.0, 50.1], np.tile(np.eye(4), (2, 1, 1)))
    write_tum(tmp_path / "early.tum", [1.0, 1.1], np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(FileFormatError, match="later.tum: its poses continue 48.9 s after the last pose"):
        load_replay([tmp_path / "early.tum", q])
    # the CLI: exit 2, one line, before any ROS node starts (no master needed)
    assert main(["replay", str(p), "--topic", "/a", "--start-delay", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "gap.tum:5:" in err[0] and "--max-gap" in err[0], err
    assert main(["replay", str(p), "--topic", "bad topic!", "--start-delay", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a legal ROS topic name" in err[0], err


def test_plugin_without_config_is_a_usage_error(capsys):
    from pipelines.cli import main
    assert main(["plugin"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "give --config scene.yaml" in err[0], err


# --------------------------------------------------------------------------- loading (vectorised)
def reference_read_tum(path, skip_invalid=False, keep_hidden=False):
    """The one-line-at-a-time TUM reader that ``read_tum`` replaced (its code before it was
    vectorised): the specification the vectorised reader must match, result and error alike."""
    from pipelines.io.base import content_lines
    times, poses, skipped = [], [], []
    n_hidden, last, last_line = 0, None, None
    for lineno, line in content_lines(path, "a TUM pose file (t tx ty tz qx qy qz qw)"):
        fields = line.replace(",", " ").split()
        try:
            if len(fields) != 8:
                raise FileFormatError(path, lineno, f"expected 8 columns ({' '.join(tum_module.TUM_COLUMNS)}), "
                                                    f"got {len(fields)}")
            if tum_module._hidden_stamp(fields):
                n_hidden += 1
                if keep_hidden:
                    times.append(0.0)
                    poses.append(np.eye(4))
                continue
            t, T = tum_module._parse_pose(path, lineno, fields)
        except FileFormatError as e:
            if not skip_invalid:
                raise
            skipped.append((lineno, str(e).split(": ", 1)[1]))
            continue
        if last is not None and not t > last:
            raise FileFormatError(path, lineno, f"stamp {fields[0]} {'repeats' if t == last else 'is before'} the "
                                  f"stamp {last!r} of line {last_line}: TUM poses must be in strictly increasing "
                                  "time order (sort the file, or drop the repeated line)")
        last, last_line = t, lineno
        times.append(t)
        poses.append(T)
    if last is None:
        raise FileFormatError(path, None, "no valid pose lines (expected 't tx ty tz qx qy qz qw'"
                              + (f"; {n_hidden} hidden stamp-0 lines" if n_hidden else "") + ")")
    return PoseTrajectory(np.array(times), np.array(poses).reshape(-1, 4, 4), skipped, n_hidden)


def _fuzz_line(rng, t):
    """One TUM line of a random kind (mostly valid), stamp ``t``."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    p = rng.normal(scale=0.3, size=3)
    cols = [repr(float(t))] + [repr(float(v)) for v in (*p, *q)]
    kind = rng.choice(30)
    if kind == 0:
        return "0 0 0 0 0 0 0 0"                                   # the bridge's hidden line
    if kind == 1:
        return "0 a b c d e f g"                                   # hidden: the other columns do not matter
    if kind == 2:
        return " ".join(cols[:7])                                  # 7 columns
    if kind == 3:
        return " ".join(cols + ["1"])                              # 9 columns
    if kind == 4:
        cols[rng.integers(8)] = "x1"
    elif kind == 5:
        cols[rng.integers(8)] = rng.choice(["nan", "inf", "-inf", "NaN"])
    elif kind == 6:
        cols[1 + rng.integers(3)] = "2e4"                          # beyond 1e4 m
    elif kind == 7:
        cols[4 + rng.integers(4)] = "0.9"                          # not a unit quaternion
    elif kind == 8:
        return ", ".join(cols)                                     # comma separated
    elif kind == 9:
        return "  # a comment " + " ".join(cols)
    elif kind == 10:
        return "   "
    elif kind == 11:
        cols[1] = "1_0e-4"                                         # Python's float takes underscores
    elif kind == 12:
        return "\t".join(cols) + "  "
    elif kind == 13:
        cols[0] = "-0"                                             # -0 is stamp 0: hidden
    elif kind == 14:
        return ",,,"
    return " ".join(cols)


def _outcome(fn, path, **kw):
    try:
        r = fn(path, **kw)
    except FileFormatError as e:
        return ("error", str(e))
    return ("ok", r)


@pytest.mark.parametrize("seed", range(40))
def test_vectorised_read_tum_matches_the_one_line_reader(tmp_path, seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 60))
    t = 100.0 + np.cumsum(rng.uniform(0.001, 0.01, n))
    if seed % 4 == 3:                                              # some files are out of order
        i = int(rng.integers(n))
        t[i] = t[max(i - 1, 0)] - rng.choice([0.0, 0.5])
    clean = seed % 5 == 0                                          # and some are clean (the fast path)
    lines = [" ".join(repr(float(v)) for v in (ti, 0.1, 0.2, 0.3, 0, 0, 0, 1)) if clean else _fuzz_line(rng, ti)
             for ti in t]
    path = tmp_path / "poses.tum"
    path.write_text("# t tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n")
    for kw in (dict(), dict(skip_invalid=True), dict(keep_hidden=True), dict(skip_invalid=True, keep_hidden=True)):
        want, got = _outcome(reference_read_tum, path, **kw), _outcome(read_tum, path, **kw)
        assert got[0] == want[0], (kw, want, got)
        if want[0] == "error":
            assert got[1] == want[1], kw
            continue
        w, g = want[1], got[1]
        assert g.skipped == w.skipped and g.n_hidden == w.n_hidden, kw
        np.testing.assert_array_equal(g.times, w.times)
        np.testing.assert_allclose(g.T, w.T, rtol=0, atol=1e-15)


def test_clean_files_take_the_fast_path(tmp_path, rng):
    T = np.array([random_transform(rng) for _ in range(50)])
    write_tum(tmp_path / "a.tum", 1.0 + 0.01 * np.arange(50), T)
    stripped = [s.strip() for s in (tmp_path / "a.tum").read_text().splitlines()]
    linenos = [k for k, s in enumerate(stripped, 1) if s and s[0] != "#"]
    vals = tum_module._fast_values(stripped, linenos)
    assert vals is not None and vals.shape == (50, 8)
    np.testing.assert_allclose(read_tum(tmp_path / "a.tum").T, T, atol=1e-12)


def test_load_replay_errors_name_file_and_line(tmp_path, rng):
    T = np.array([random_transform(rng) for _ in range(5)])
    write_tum(tmp_path / "a.tum", 1.0 + 0.01 * np.arange(5), T)
    lines = (tmp_path / "a.tum").read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split()[4], "0.5", 1)      # a quaternion that is not unit, line 4
    (tmp_path / "b.tum").write_text("\n".join(lines) + "\n")
    plan = load_replay([tmp_path / "a.tum"])
    np.testing.assert_allclose(plan.t_xyz, T[:, :3, 3], atol=1e-15)
    R = np.array([quat_to_matrix(q) for q in plan.q_xyzw])
    np.testing.assert_allclose(R, T[:, :3, :3], atol=1e-12)
    assert np.all(plan.q_xyzw[:, 3] >= 0)
    with pytest.raises(FileFormatError, match=rf"b\.tum:4: quaternion_xyzw: not a unit quaternion"):
        load_replay([tmp_path / "a.tum", tmp_path / "b.tum"])


# --------------------------------------------------------------------------- over ROS
def _write_with_hidden_lines(path, times, T, hidden_rows):
    """A TUM file whose ``hidden_rows`` are the bridge's all-zero lines."""
    write_tum(path, times, T)
    lines = path.read_text().splitlines()
    header = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if not ln.startswith("#")]
    for r in hidden_rows:
        body[r] = "0 0 0 0 0 0 0 0"
    path.write_text("\n".join(header + body) + "\n")


def test_replay_two_files_poses_rate_and_hidden(tmp_path, rng, master):
    from geometry_msgs.msg import PoseStamped
    n, dt, rate = 120, 0.01, 2.0
    Ta = np.array([random_transform(rng) for _ in range(n)])
    Tb = np.array([random_transform(rng) for _ in range(n)])
    ta, tb = 500.0 + dt * np.arange(n), 500.004 + dt * np.arange(n)
    _write_with_hidden_lines(tmp_path / "drill.tum", ta, Ta, hidden_rows=[10, 11])
    write_tum(tmp_path / "pointer.tum", tb, Tb)
    topics = ["/atracsys/Drill/measured_cp", "/atracsys/Pointer/measured_cp"]
    hide = (0.295, 0.495)    # samples 30..49 of both: drill at t - 500 = 0.30 .. 0.49, pointer at 0.304 .. 0.494
    rec = start_recorder(master.env, topics, n, tmp_path / "rec.jsonl")
    code = ("import sys; from ambf_plugin.replay import replay_files; "
            f"replay_files(sys.argv[1:3], {topics!r}, rate={rate}, frame_id='tracker', hide=[{hide!r}], "
            "start_delay=0.0, wait_subscribers=1)")
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "drill.tum"), str(tmp_path / "pointer.tum")],
                         env=master.env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert f"published {2 * n} poses" in res.stdout
    rec.wait(timeout=30)
    msgs = read_recording(tmp_path / "rec.jsonl", PoseStamped)
    for topic, T, t in ((topics[0], Ta, ta), (topics[1], Tb, tb)):
        got = [m for tp, m in msgs if tp == topic]
        assert len(got) == n
        stamps = np.array([m.header.stamp.to_sec() for m in got])
        expect_hidden = np.zeros(n, bool)
        expect_hidden[30:50] = True
        if topic == topics[0]:
            expect_hidden[[10, 11]] = True
        np.testing.assert_array_equal(stamps == 0.0, expect_hidden)
        visible = ~expect_hidden
        P = np.array([pose_matrix(m.pose) for m in got])
        if topic == topics[0]:       # the file's zero lines come out as identity poses
            np.testing.assert_allclose(P[[10, 11]], np.tile(np.eye(4), (2, 1, 1)), atol=1e-12)
            visible[[10, 11]] = False
            P[[10, 11]] = T[[10, 11]]
        np.testing.assert_allclose(P, T, atol=1e-9)
        assert all(m.header.frame_id == "tracker" for m in got)
        # the publication stamps follow the recorded spacing, scaled by the rate
        span = stamps[visible][-1] - stamps[visible][0]
        recorded = (t[visible][-1] - t[visible][0]) / rate
        assert span == pytest.approx(recorded, rel=0.10)


def test_cli_replay_loops_until_interrupted(tmp_path, rng, master):
    from geometry_msgs.msg import PoseStamped
    n = 20
    T = np.array([random_transform(rng) for _ in range(n)])
    write_tum(tmp_path / "tool.tum", 1.0 + 0.005 * np.arange(n), T)
    rec = start_recorder(master.env, ["/tool"], 2 * n + 5, tmp_path / "rec.jsonl")
    ambfpp = Path(sys.executable).with_name("ambfpp")
    proc = subprocess.Popen([str(ambfpp), "replay", str(tmp_path / "tool.tum"), "--topic", "/tool", "--loop",
                             "--start-delay", "0", "--wait-subscribers", "1"],
                            env=master.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        rec.wait(timeout=60)
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "looping" in out and "full passes" in out
    got = np.array([pose_matrix(m.pose) for _, m in read_recording(tmp_path / "rec.jsonl", PoseStamped)])
    assert len(got) == 2 * n + 5
    np.testing.assert_allclose(got, T[np.arange(2 * n + 5) % n], atol=1e-9)


def test_the_fast_parser_accepts_exactly_what_float_accepts():
    """_fast_values (numpy's loadtxt) on lines of digits, signs, '.', 'e': accepted exactly when every
    token is a Python float, with the same values; otherwise None (the token-by-token path)."""
    rng = np.random.default_rng(7)
    alphabet = list("0123456789eE+-.")
    tokens = ["+.5", "-.5e-3", "5e+0", ".", "+", "e", "1e5+", "0.0.0", "1.e5", "-00", "1e", "E1", "--", "1-2"]
    tokens += ["".join(rng.choice(alphabet, size=int(rng.integers(1, 6)))) for _ in range(1500)]
    for tok in tokens:
        line = f"1.5 {tok} 0 0 0 0 0 1"
        try:
            want = np.array([float(v) for v in line.split()])
        except ValueError:
            want = None
        got = tum_module._fast_values([line], [1])
        if want is None:
            assert got is None, tok
        else:
            assert got is not None and np.array_equal(got[0], want), tok
