"""The generated ambf_msgs classes are wire compatible with AMBF (ambf-2.0): pinned md5 sums."""

import subprocess
import sys

import pytest

AMBF_MD5 = {
    "RigidBodyCmd": "c54fc48da5e84240a367eff7725e74b4",
    "RigidBodyState": "c0ba0eb38f2481828a038f3b17ce0623",
    "CameraCmd": "4c77af9a51e6b28efe30862e7d6b0479",
    "CameraState": "a407bd98dbe1308fc98fc9d52379c405",
    "ObjectCmd": "091c255bd5039de21056e952538cf83c",
    "WorldCmd": "6941ddbc8f8196cff4beb0278a6ad79d",
    "WorldState": "6e545bb4d1457db0c1ee58df8e46d570",
    # AMBF's ObjectState.msg has `std_msgs/String identifier` right after `sim_step`
    "ObjectState": "3dc87d37c7ec8f949bfbd135c2cfe5a8",
}


@pytest.fixture(scope="module")
def msgs(tmp_path_factory):
    import os
    os.environ["AMBFPP_CACHE"] = str(tmp_path_factory.mktemp("msgcache"))
    from ambf_plugin import msgs as m
    return m.load()


@pytest.mark.parametrize("name", sorted(AMBF_MD5))
def test_md5_sums_match_ambf(msgs, name):
    assert getattr(msgs, name)._md5sum == AMBF_MD5[name]
    assert getattr(msgs, name)._type == f"ambf_msgs/{name}"


def test_constants_and_round_trip(msgs):
    from io import BytesIO
    cmd = msgs.RigidBodyCmd()
    assert (cmd.TYPE_FORCE, cmd.TYPE_POSITION, cmd.TYPE_VELOCITY) == (0, 1, 2)
    cmd.cartesian_cmd_type = cmd.TYPE_POSITION
    cmd.pose.position.x, cmd.pose.orientation.w = 0.25, 1.0
    buf = BytesIO()
    cmd.serialize(buf)
    back = msgs.RigidBodyCmd().deserialize(buf.getvalue())
    assert back.cartesian_cmd_type == 1 and back.pose.position.x == 0.25 and back.pose.orientation.w == 1.0


def test_cache_is_reused_and_keyed_by_the_msg_files(tmp_path):
    code = ("import os, ambf_plugin.msgs as m; r = m.ensure_generated(); "
            "print(r.name, os.path.getmtime(r / 'ambf_msgs' / 'msg' / '__init__.py'))")
    env = {"AMBFPP_CACHE": str(tmp_path), "PATH": "/usr/bin:/bin"}
    first = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    second = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert first == second and first.startswith("ambf_msgs-")
    assert len(list(tmp_path.iterdir())) == 1
