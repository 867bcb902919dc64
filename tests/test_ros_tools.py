"""ROS's own tools read what the plugin says: after ``make setup`` the generated ``ambf_msgs`` is
importable in the project's environment (a .pth file in the venv's site-packages) and
``rostopic echo`` decodes a RigidBodyCmd from a real rosmaster, through the ``.venv/bin/rostopic``
wrapper and through Debian's ``/usr/bin/rostopic`` with the documented PYTHONPATH line."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ambf_plugin import msgs as ambf_msgs_gen
from ros_support import Master

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
TOPIC = "/ambf/env/drill/Command"

#: a latched RigidBodyCmd publisher; prints "ready" once advertised, runs until terminated
PUBLISHER = r"""
import sys, rospy
from ambf_plugin.msgs import load
m = load()
rospy.init_node("cmd_pub", anonymous=True)
pub = rospy.Publisher(sys.argv[1], m.RigidBodyCmd, queue_size=1, latch=True)
cmd = m.RigidBodyCmd()
cmd.header.frame_id = "world"
cmd.cartesian_cmd_type = cmd.TYPE_POSITION
cmd.pose.position.x, cmd.pose.position.y, cmd.pose.position.z = 0.25, -0.125, 1.5
cmd.pose.orientation.w = 1.0
pub.publish(cmd)
print("ready", flush=True)
rospy.spin()
"""


@pytest.fixture(scope="module")
def publishing(tmp_path_factory):
    """A rosmaster and a latched RigidBodyCmd on TOPIC; yields the environment for child processes."""
    master = Master(tmp_path_factory.mktemp("ros_home")).start()
    env = dict(master.env)
    env.pop("PYTHONPATH", None)
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, TOPIC], env=dict(env, PYTHONPATH=str(REPO)),
                           stdout=subprocess.PIPE, text=True)
    try:
        assert pub.stdout.readline().strip() == "ready"
        yield env
    finally:
        pub.terminate()
        pub.wait(10)
        master.stop()


def _echo(cmd, env):
    return subprocess.run(cmd + ["echo", "-n", "1", TOPIC], env=env, capture_output=True, text=True, timeout=60)


def _assert_decoded(r):
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "cartesian_cmd_type: 1" in out and "frame_id: \"world\"" in out, out
    assert "x: 0.25" in out and "y: -0.125" in out and "z: 1.5" in out, out


def test_installed_package_is_the_current_one():
    root = ambf_msgs_gen.site_dir() / ambf_msgs_gen.INSTALL_DIR
    assert (root / "ambf_msgs" / ambf_msgs_gen.HASH_FILE).read_text().strip() == ambf_msgs_gen.msg_hash(), \
        "run `make setup`: the installed ambf_msgs is missing or older than ambf_plugin/msg/*.msg"
    assert sorted(p.name for p in root.iterdir()) == ["ambf_msgs"]       # nothing else joins PYTHONPATH
    # what rostopic, rosbag and rqt call, in a fresh process of the project's Python (no PYTHONPATH)
    code = "import roslib.message as r; c = r.get_message_class('ambf_msgs/RigidBodyCmd'); print(c._md5sum)"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60, cwd="/")
    assert r.stdout.strip() == "c54fc48da5e84240a367eff7725e74b4", r.stderr


def test_rostopic_wrapper_in_the_venv_decodes_a_rigid_body_cmd(publishing):
    wrapper = VENV_BIN / "rostopic"
    assert wrapper.is_file(), "run `make setup` (it writes .venv/bin/rostopic)"
    env = dict(publishing, PATH=f"{VENV_BIN}:{publishing['PATH']}")        # an activated venv
    _assert_decoded(_echo(["rostopic"], env))


def test_debian_rostopic_with_the_documented_pythonpath(publishing):
    path = subprocess.run([sys.executable, "-m", "ambf_plugin.msgs", "path"], capture_output=True, text=True,
                          check=True, timeout=60).stdout.strip()
    _assert_decoded(_echo(["/usr/bin/rostopic"], dict(publishing, PYTHONPATH=path)))


def test_debian_rostopic_alone_cannot_load_the_class(publishing):
    """The failure the wrapper and the PYTHONPATH line exist for (so the tests above can fail)."""
    r = _echo(["/usr/bin/rostopic"], publishing)
    assert r.returncode != 0 and "Cannot load message class for [ambf_msgs/RigidBodyCmd]" in r.stderr + r.stdout


def test_install_replaces_a_stale_copy_and_writes_wrappers(tmp_path):
    site, bin_dir = tmp_path / "site", tmp_path / "bin"
    bin_dir.mkdir()
    root = ambf_msgs_gen.install(site, bin_dir, python="/some/python")
    hash_file = root / "ambf_msgs" / ambf_msgs_gen.HASH_FILE
    assert hash_file.read_text().strip() == ambf_msgs_gen.msg_hash()
    assert (site / "ambfpp_ambf_msgs.pth").read_text().strip() == str(root)
    hash_file.write_text("0123456789abcdef\n")                               # as if made from older .msg files
    ambf_msgs_gen.install(site)
    assert hash_file.read_text().strip() == ambf_msgs_gen.msg_hash()
    assert sorted(p.name for p in site.iterdir()) == ["ambfpp_ambf_msgs", "ambfpp_ambf_msgs.pth"]
    wrapper = (bin_dir / "rostopic").read_text()
    assert wrapper.startswith("#!/bin/sh") and 'exec "/some/python" "/usr/bin/rostopic" "$@"' in wrapper
    assert os.access(bin_dir / "rostopic", os.X_OK)
