"""AMBF's ``ambf_msgs`` message classes, generated from ``ambf_plugin/msg/*.msg`` with
Debian's genpy (no catkin).

The ``.msg`` files copy AMBF's definitions (branch ambf-2.0) field for field, so the md5 sums
— which ROS 1 computes from the field lists — match AMBF's, and an unmodified AMBF accepts
our commands. The generated Python package is cached in a folder named by a hash of the
``.msg`` files (``$AMBFPP_CACHE`` or ``~/.cache/ambfpp``); it is made once and reused. If a
real ``ambf_msgs`` (e.g. AMBF's catkin build) is importable, that one is used instead.
"""

import hashlib
import os
import sys
import tempfile
from pathlib import Path

MSG_DIR = Path(__file__).resolve().parent / "msg"
PACKAGE = "ambf_msgs"
#: Debian's installed message definitions that ambf_msgs depends on
SEARCH_PATH = {"std_msgs": ["/usr/share/std_msgs/msg"], "geometry_msgs": ["/usr/share/geometry_msgs/msg"]}


def _msg_files():
    return sorted(MSG_DIR.glob("*.msg"))


def msg_hash():
    """Hash of the .msg files (names and contents): the cache key."""
    h = hashlib.sha256()
    for p in _msg_files():
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def cache_root():
    return Path(os.environ.get("AMBFPP_CACHE", Path.home() / ".cache" / "ambfpp"))


def generate(out_root):
    """Generate ``ambf_msgs`` (package ``out_root/ambf_msgs/msg``) with genpy; returns its path."""
    from genpy.generate_initpy import write_modules
    from genpy.generator import MsgGenerator
    out = Path(out_root) / PACKAGE / "msg"
    out.mkdir(parents=True, exist_ok=True)
    search = dict(SEARCH_PATH, **{PACKAGE: [str(MSG_DIR)]})
    rc = MsgGenerator().generate_messages(PACKAGE, [str(p) for p in _msg_files()], str(out), search)
    if rc:
        raise RuntimeError(f"genpy failed ({rc}) on {MSG_DIR}")
    write_modules(str(out))
    (out.parent / "__init__.py").write_text("")
    return out


def ensure_generated():
    """The cached generated package root for the current .msg files, made if missing (made in a
    temporary folder and renamed into place, so concurrent first imports are safe)."""
    root = cache_root() / f"{PACKAGE}-{msg_hash()}"
    if not (root / PACKAGE / "msg" / "__init__.py").is_file():
        root.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.", dir=root.parent))
        generate(tmp)
        try:
            os.replace(tmp, root)
        except OSError:                       # someone else finished first
            import shutil
            shutil.rmtree(tmp, ignore_errors=True)
    return root


def load():
    """The ``ambf_msgs.msg`` module: AMBF's own if installed, else ours (generated on demand)."""
    try:
        import ambf_msgs.msg as m
        if hasattr(m, "RigidBodyCmd"):
            return m
    except ImportError:
        pass
    root = str(ensure_generated())
    if root not in sys.path:
        sys.path.insert(0, root)
    for name in [n for n in sys.modules if n == PACKAGE or n.startswith(PACKAGE + ".")]:
        del sys.modules[name]
    import ambf_msgs.msg as m
    return m
