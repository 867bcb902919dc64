"""launch_config/: ``roslaunch ambfpp_launch plugin.launch`` (package found through
ROS_PACKAGE_PATH, no catkin) starts the plugin node on the shipped example scene; poses replayed
into it come out as AMBF commands whose poses follow the scene's transform files, computed here
independently of ambf_plugin.config."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipelines.io import read_transform_yaml, write_tum
from ros_support import Master
from conftest import random_transform
from test_plugin_replay import pose_matrix, read_recording, start_recorder

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / "launch_config"
CONFIG = LAUNCH / "config"
#: AMBF's camera axes (x back, y right, z up) in OpenCV camera axes (x right, y down, z forward)
OPENCV_TO_AMBF_CAMERA = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0, 0, 0, 1.0]])


@pytest.fixture
def master(tmp_path):
    m = Master(tmp_path / "ros_home").start()
    yield m
    m.stop()


def launch_env(master):
    return dict(master.env, ROS_PACKAGE_PATH=f"{LAUNCH}{os.pathsep}{os.environ.get('ROS_PACKAGE_PATH', '')}",
                AMBFPP_PYTHON=sys.executable)


def stop(proc, timeout=20):
    """SIGINT (what Ctrl-C sends), then SIGKILL if it does not exit."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def world_pose(*chain):
    """S(scale) · product of the chain, the scale of the shipped scene on translations only."""
    scale = yaml.safe_load((CONFIG / "scene.yaml").read_text())["world"]["scale"]
    T = np.linalg.multi_dot(chain) if len(chain) > 1 else chain[0].copy()
    T[:3, 3] *= scale
    return T


def matched(poses, expected, tol=1e-9):
    """Index into ``expected`` of each pose (−1 when none is within tol)."""
    err = np.abs(poses[:, None] - expected[None]).max(axis=(2, 3))
    return np.where(err.min(axis=1) <= tol, err.argmin(axis=1), -1)


def test_package_layout_for_roslaunch():
    assert (LAUNCH / "package.xml").is_file()
    assert "<name>ambfpp_launch</name>" in (LAUNCH / "package.xml").read_text()
    script = LAUNCH / "scripts" / "ambfpp_plugin_node"
    assert os.access(script, os.X_OK)
    launch = (LAUNCH / "launch" / "plugin.launch").read_text()
    assert 'type="ambfpp_plugin_node"' in launch
    assert '<arg name="config" default="$(find ambfpp_launch)/config/scene.yaml"/>' in launch


def test_roslaunch_example_scene_commands_follow_replayed_poses(tmp_path, rng, master):
    from ambf_plugin.msgs import load
    m = load()
    env = launch_env(master)
    W = read_transform_yaml(CONFIG / "world_tracker.yaml").matrix
    tip = read_transform_yaml(CONFIG / "drill_tip.yaml").matrix
    X = read_transform_yaml(CONFIG / "hand_eye_left.yaml").matrix
    P = read_transform_yaml(CONFIG / "phantom_tracker.yaml").matrix
    n = 5
    T_drill = np.array([random_transform(rng) for _ in range(n)])
    T_scope = np.array([random_transform(rng) for _ in range(n)])
    write_tum(tmp_path / "drill.tum", 10.0 + 0.01 * np.arange(n), T_drill)
    write_tum(tmp_path / "scope.tum", 10.005 + 0.01 * np.arange(n), T_scope)
    topics = {"drill": "/ambf/env/drill/Command", "phantom": "/ambf/env/phantom/Command",
              "camera": "/ambf/env/cameras/microscope_left/Command"}
    rec = start_recorder(master.env, list(topics.values()), 12, tmp_path / "rec.jsonl")
    log = open(tmp_path / "roslaunch.log", "w")
    launch = subprocess.Popen(["roslaunch", "ambfpp_launch", "plugin.launch"], env=env, stdout=log,
                              stderr=subprocess.STDOUT)
    replay = None
    try:
        replay = subprocess.Popen([str(Path(sys.executable).with_name("ambfpp")), "replay", str(tmp_path / "drill.tum"),
                                   str(tmp_path / "scope.tum"), "--topic", "/atracsys/Drill/measured_cp",
                                   "/atracsys/Microscope/measured_cp", "--loop", "--start-delay", "0",
                                   "--wait-subscribers", "1"], env=master.env, stdout=subprocess.DEVNULL)
        rec.wait(timeout=90)
    finally:
        for p in (replay, launch, rec):
            if p is not None:
                stop(p)
        log.close()
    msgs = read_recording(tmp_path / "rec.jsonl", {topics["drill"]: m.RigidBodyCmd, topics["phantom"]: m.RigidBodyCmd,
                                                    topics["camera"]: m.CameraCmd})
    by_topic = {t: [msg for tp, msg in msgs if tp == t] for t in topics.values()}
    log_text = (tmp_path / "roslaunch.log").read_text()
    assert all(len(by_topic[t]) == 12 for t in topics.values()), log_text[-3000:]

    drill = by_topic[topics["drill"]]
    assert all(c.cartesian_cmd_type == c.TYPE_POSITION for c in drill)
    expect = np.array([world_pose(W, T, tip) for T in T_drill])
    idx = matched(np.array([pose_matrix(c.pose) for c in drill]), expect)
    assert np.all(idx >= 0) and set(idx) == set(range(n))

    phantom = by_topic[topics["phantom"]]
    assert np.all(matched(np.array([pose_matrix(c.pose) for c in phantom]), world_pose(W, P)[None]) == 0)

    cam = by_topic[topics["camera"]]
    assert all(c.enable_position_controller for c in cam)
    expect = np.array([world_pose(W, T, X, OPENCV_TO_AMBF_CAMERA) for T in T_scope])
    idx = matched(np.array([pose_matrix(c.pose) for c in cam]), expect)
    assert np.all(idx >= 0) and set(idx) == set(range(n))


def test_roslaunch_with_a_bad_scene_stops_with_one_line(tmp_path, master):
    bad = tmp_path / "scene.yaml"
    bad.write_text("objects:\n  drill:\n    kind: body\n    topic: /atracsys/Drill/measured_cp\n    T_post: nowhere.yaml\n")
    res = subprocess.run(["roslaunch", "ambfpp_launch", "plugin.launch", f"config:={bad}"], env=launch_env(master),
                         capture_output=True, text=True, timeout=60)
    out = res.stdout + res.stderr
    assert "objects.drill.T_post: no such file 'nowhere.yaml'" in out
    assert "process has died" in out or "exit code 2" in out
