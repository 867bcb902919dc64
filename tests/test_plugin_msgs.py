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


def test_a_stale_installed_copy_is_not_used(tmp_path):
    """An importable ambf_msgs made by us from other .msg files (its AMBFPP_MSG_HASH differs) is
    passed over for a freshly generated one; AMBF's own package (no hash file) would be used."""
    from ambf_plugin import msgs as m
    stale = tmp_path / "stale"
    m.generate(stale)
    (stale / "ambf_msgs" / m.HASH_FILE).write_text("0000000000000000\n")
    code = ("import ambf_plugin.msgs as m; x = m.load(); import ambf_msgs; "
            "print(ambf_msgs.__file__); print(x.ObjectState._md5sum)")
    env = {"AMBFPP_CACHE": str(tmp_path / "cache"), "PATH": "/usr/bin:/bin", "PYTHONPATH": str(stale)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True,
                         cwd=str(tmp_path)).stdout.split()
    assert out[0].startswith(str(tmp_path / "cache")) and out[1] == AMBF_MD5["ObjectState"]
    (stale / "ambf_msgs" / m.HASH_FILE).unlink()                  # now it looks like AMBF's own build
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True,
                         cwd=str(tmp_path)).stdout.split()
    assert out[0].startswith(str(stale))
