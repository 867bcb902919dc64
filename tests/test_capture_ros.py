"""``ambfpp capture pairs`` live, with a real rosmaster: the simulated rig (haptic 1 kHz, tracker
120 Hz, a Joy button; known affine T, 0.1 mm noise, a 3 mm tip offset) played by Debian's
``rosbag play`` into a capture subprocess. 12 groups × 6 touches against the truth; the fit on
/tf_static; the recorded bag captured again offline gives the same pairs; a tracker that stops is
named and its presses refused; Ctrl-C leaves every captured pair on disk."""

import io
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pipelines import geometry
from pipelines.cli import main as ambfpp
from pipelines.io import read_point_pairs, read_transform_yaml
from pipelines.samples import capture_rig as rigs
from pipelines.registration.capture import expected_group_errors, running_fit
from pipelines.registration.capture_files import capture_pairs_bag
from ros_support import REPO, Master, Peer, stop_process

H, TR, B = rigs.RIG_TOPICS["haptic"], rigs.RIG_TOPICS["tracker"], rigs.RIG_TOPICS["button"]
FAST = ["--samples", "3", "--window-s", "0.03", "--still-mm", "0.5"]
ROSBAG = str(Path(sys.executable).parent / "rosbag") if (Path(sys.executable).parent / "rosbag").exists() \
    else shutil.which("rosbag")


class Capture:
    """``python -m pipelines.cli capture pairs ...`` (or another ``capture`` command) as a subprocess;
    its output lines in a queue."""

    def __init__(self, env, args, command="pairs"):
        self.proc = subprocess.Popen([sys.executable, "-m", "pipelines.cli", "capture", command, *args], env=env,
                                     cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.lines, self.all = queue.Queue(), []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.all.append(line)
            self.lines.put(line)

    def wait_for(self, text, timeout=30.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if text in self.lines.get(timeout=0.1):
                    return
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
        raise AssertionError(f"capture never printed {text!r}:\n{''.join(self.all)}")

    def interrupt(self, timeout=20.0):
        self.proc.send_signal(signal.SIGINT)
        rc = self.proc.wait(timeout)
        time.sleep(0.05)
        return rc, "".join(self.all)


def play(env, bag):
    """rosbag play, once every topic of the bag has a connected subscriber (a loaded machine can take
    over a second to connect one; a capture that misses the first touch's tracker poses restarts
    its trigger and loses a pair); returns the process."""
    return subprocess.Popen([ROSBAG, "play", "-q", "--wait-for-subscribers", "-d", "0.2", str(bag)], env=env, cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@pytest.fixture
def master(tmp_path_factory):
    m = Master(tmp_path_factory.mktemp("ros_home")).start()
    yield m
    m.stop()


def test_a_live_capture_of_12_groups_matches_the_truth_and_its_recording(master, tmp_path):
    # seed 0: its offline capture sits near the prediction (ratio 0.97; over seeds the ratio spreads
    # by ±5 %, 1/√(2·204)), so the live run's timing cannot carry it across the 10 % line by chance
    rig = rigs.make_rig(seed=0)
    bag = rigs.write_rig_bag(tmp_path / "rig.bag", rig)
    rigs.write_rig_bag(tmp_path / "pivot.bag", pivot=rigs.pivot_poses())
    assert ambfpp(["capture", "pivot", "--bag", str(tmp_path / "pivot.bag"), "--tracker", TR,
                   "-o", str(tmp_path / "tip.yaml")]) == 0
    peer = Peer(master.env, pubs={}, subs={"/tf_static": "TFMessage"})
    cap = Capture(master.env, ["--haptic", H, "--tracker", TR, "--button", B, "-o", str(tmp_path / "pairs.csv"), *FAST,
                               "--tip-offset", str(tmp_path / "tip.yaml"), "--transform", str(tmp_path / "T.yaml"),
                               "--tf-static", "tracker", "haptic", "--record", str(tmp_path / "rec.bag")])
    try:
        cap.wait_for("capture: haptic")
        player = play(master.env, bag)
        assert player.wait(60) == 0
        rc, text = cap.interrupt()
        assert rc == 0, text
        assert "interrupted (Ctrl-C)" in text and "captured 72 pairs in 12 group(s)" in text, text
        tf = peer.rows("/tf_static")
    finally:
        stop_process(cap.proc)
        peer.close()
    pairs = read_point_pairs(tmp_path / "pairs.csv")
    assert len(pairs) == 72 and list(dict.fromkeys(pairs.group)) == [f"g{i:02d}" for i in range(1, 13)]
    assert np.linalg.norm(pairs.src - rig.touch_src, axis=1).max() < 5 * rig.noise_m
    # after the tip correction: per-group error within 10 % of what the noise alone predicts
    fit = running_fit(pairs.src, pairs.dst, pairs.group)
    pred = expected_group_errors(pairs.src, pairs.group, rigs.rig_noise_sigma(rig, 3))
    ratio = np.sqrt(np.mean(fit.group_rms_mm ** 2)) / np.sqrt(np.mean(pred ** 2))
    print(f"live capture: per-group error (RMS over 12 groups) {np.sqrt(np.mean(fit.group_rms_mm ** 2)):.4f} mm, "
          f"noise alone predicts {np.sqrt(np.mean(pred ** 2)):.4f} mm, ratio {ratio:.3f}")
    assert abs(ratio - 1) < 0.10, ratio
    rec = read_transform_yaml(tmp_path / "T.yaml")
    assert np.abs(rec.matrix - fit.matrix).max() < 1e-12 and rec.transform_type == "affine"
    assert np.abs(geometry.transform_points(rec.matrix, rig.touch_src) - rig.touch_dst).max() < 1e-4
    # the last /tf_static message is the fit's rigid part, tracker → haptic
    last = tf[-1]
    assert last[2:4] == ["tracker", "haptic"] and len(tf) == 72 - 3
    assert np.allclose(last[4:7], rec.matrix[:3, 3], atol=1e-12)
    R = geometry.quat_to_matrix(last[7:11])
    assert np.abs(R - geometry.nearest_rotation(rec.matrix[:3, :3])).max() < 1e-9
    # what the capture received, captured again offline: the same pairs, bit for bit
    again = capture_pairs_bag(tmp_path / "rec.bag", H, TR, B, tmp_path / "again.csv", n_samples=3, window_s=0.03,
                              still_mm=0.5, tip_offset=tmp_path / "tip.yaml", out=io.StringIO())
    assert again.session.n_pairs == 72
    assert (tmp_path / "again.csv").read_text() == (tmp_path / "pairs.csv").read_text()
    # and register evaluate reads the live CSV as it is
    assert ambfpp(["register", "evaluate", str(tmp_path / "pairs.csv"), "--out", str(tmp_path / "ev")]) == 0


def test_a_stopped_tracker_is_named_and_ctrl_c_keeps_every_pair(master, tmp_path):
    rig = rigs.make_rig(seed=3, n_groups=3, gaps=[("tracker", 0.5, 0.95)])
    bag = rigs.write_rig_bag(tmp_path / "gap.bag", rig, button_type="bool")
    cap = Capture(master.env, ["--haptic", H, "--tracker", TR, "--button", B, "-o", str(tmp_path / "pairs.csv"), *FAST,
                               "--stale-s", "0.1"])
    player = None
    try:
        cap.wait_for("capture: haptic")
        player = play(master.env, bag)
        cap.wait_for("is back")
        cap.wait_for("pair 9 (")
        rc, text = cap.interrupt()
    finally:
        stop_process(cap.proc)
        if player is not None:
            stop_process(player)
    assert rc == 0, text
    assert f"tracker ({TR}) stale: no message for" in text and text.count("capture refused") >= 2, text
    n_captured = text.count(") captured")
    assert n_captured >= 9 and "interrupted (Ctrl-C)" in text
    pairs = read_point_pairs(tmp_path / "pairs.csv")
    assert len(pairs) == n_captured                 # every pair captured before the Ctrl-C is on disk
    nearest = np.linalg.norm(pairs.src[:, None] - rig.touch_src[None], axis=2).min(axis=1)
    assert nearest.max() < 5 * rig.noise_m                                         # each one a real touch


def test_a_live_pivot_capture_and_a_published_transform(master, tmp_path):
    """``capture pivot`` on live poses (Ctrl-C ends the collection, then the robust pivot fit) finds
    the 3 mm tip; ``capture publish`` keeps an affine transform YAML on /tf_static (latched) as its
    rigid part."""
    from pipelines.io import TransformRecord, write_transform_yaml
    bag = rigs.write_rig_bag(tmp_path / "pivot.bag", pivot=rigs.pivot_poses(n=240))
    cap = Capture(master.env, ["--tracker", TR, "-o", str(tmp_path / "tip.yaml")], command="pivot")
    try:
        cap.wait_for("capture pivot: pivot the stylus")
        assert play(master.env, bag).wait(60) == 0
        rc, text = cap.interrupt()
    finally:
        stop_process(cap.proc)
    assert rc == 0 and "capture pivot: 240 visible poses" in text, text
    tip = read_transform_yaml(tmp_path / "tip.yaml")
    assert (tip.parent, tip.child) == ("marker", "tip")
    assert np.linalg.norm(tip.matrix[:3, 3] - rigs.TIP_OFFSET_M) < 5e-5

    T = rigs.ground_truth_affine()
    write_transform_yaml(tmp_path / "T.yaml", TransformRecord(matrix=T, parent="tracker", child="haptic",
                                                              transform_type="affine"))
    pub = subprocess.Popen([sys.executable, "-m", "pipelines.cli", "capture", "publish", str(tmp_path / "T.yaml")],
                           env=master.env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    peer = None
    try:
        assert "on /tf_static as tracker → haptic (rigid part of the affine" in pub.stdout.readline()
        peer = Peer(master.env, pubs={}, subs={"/tf_static": "TFMessage"})      # latched: a late subscriber gets it
        assert peer.wait("/tf_static", 1, timeout=10) == 1
        row = peer.rows("/tf_static")[0]
    finally:
        if peer:
            peer.close()
        pub.send_signal(signal.SIGINT)
        assert pub.wait(10) == 0
    assert row[2:4] == ["tracker", "haptic"] and np.allclose(row[4:7], T[:3, 3], atol=1e-12)
    assert np.abs(geometry.quat_to_matrix(row[7:11]) - geometry.nearest_rotation(T[:3, :3])).max() < 1e-9
