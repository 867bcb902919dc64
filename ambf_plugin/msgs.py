"""AMBF's ``ambf_msgs`` message classes, generated from ``ambf_plugin/msg/*.msg`` with
Debian's genpy (no catkin).

The ``.msg`` files copy AMBF's definitions (branch ambf-2.0) field for field, so the md5 sums
— which ROS 1 computes from the field lists — match AMBF's, and an unmodified AMBF accepts
our commands. Where the generated package lives:

* **installed** (``make setup`` runs ``python -m ambf_plugin.msgs install --bin .venv/bin``): into
  ``<site-packages>/ambfpp_ambf_msgs/ambf_msgs/`` with ``<site-packages>/ambfpp_ambf_msgs.pth``
  naming that folder, so ``import ambf_msgs`` works in the project's Python — and so in
  ``rostopic``, ``rosbag`` and ``rqt`` run with it: ``install`` writes small wrappers
  ``.venv/bin/rostopic`` (etc.) that run Debian's ``/usr/bin/rostopic`` with the venv's Python.
  For the Debian script itself (its ``/usr/bin/python3`` does not read the venv), put the folder
  on ``PYTHONPATH``: ``PYTHONPATH=$(.venv/bin/python -m ambf_plugin.msgs path) rostopic echo ...``.
  The folder holds nothing but ``ambf_msgs``.
* **cached** otherwise (or when the installed copy is older than the ``.msg`` files): in a folder
  named by a hash of the ``.msg`` files (``$AMBFPP_CACHE`` or ``~/.cache/ambfpp``), made once and
  reused.

Each generated package carries the hash of the ``.msg`` files it was made from
(``ambf_msgs/AMBFPP_MSG_HASH``). An importable ``ambf_msgs`` without that file (e.g. AMBF's own
catkin build) is used as it is.
"""

import argparse
import hashlib
import os
import shutil
import sys
import sysconfig
import tempfile
from pathlib import Path

MSG_DIR = Path(__file__).resolve().parent / "msg"
PACKAGE = "ambf_msgs"
#: Debian's installed message definitions that ambf_msgs depends on
SEARCH_PATH = {"std_msgs": ["/usr/share/std_msgs/msg"], "geometry_msgs": ["/usr/share/geometry_msgs/msg"]}
#: the file in a generated ``ambf_msgs`` package that holds :func:`msg_hash` of its sources
HASH_FILE = "AMBFPP_MSG_HASH"
#: the folder (in site-packages) that ``install`` generates into, and its .pth file
INSTALL_DIR = "ambfpp_ambf_msgs"
#: Debian's ROS command-line tools that ``install`` wraps (those present in /usr/bin)
TOOLS = ("rostopic", "rosbag", "rosmsg", "rosservice", "rqt", "rqt_bag", "rqt_plot", "rqt_topic", "rqt_console")


def _msg_files():
    return sorted(MSG_DIR.glob("*.msg"))


def msg_hash() -> str:
    """Hash of the .msg files (names and contents): the cache key, 16 hex digits."""
    h = hashlib.sha256()
    for p in _msg_files():
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def cache_root():
    return Path(os.environ.get("AMBFPP_CACHE", Path.home() / ".cache" / "ambfpp"))


def generate(out_root) -> Path:
    """Generate ``ambf_msgs`` (package ``out_root/ambf_msgs/msg``) with genpy; returns the path of
    ``msg``. The package gets :data:`HASH_FILE` with :func:`msg_hash`."""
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
    (out.parent / HASH_FILE).write_text(msg_hash() + "\n")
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


def _generated_hash(package_dir):
    """The HASH_FILE contents of a generated package folder, None for a package we did not make."""
    try:
        return (Path(package_dir) / HASH_FILE).read_text().strip()
    except OSError:
        return None


def load():
    """The ``ambf_msgs.msg`` module: AMBF's own if importable, else ours — the installed copy when
    it was made from the current .msg files, otherwise the cache (generated on demand)."""
    try:
        import ambf_msgs.msg as m
        if hasattr(m, "RigidBodyCmd"):
            made_from = _generated_hash(Path(m.__file__).resolve().parent.parent)
            if made_from is None or made_from == msg_hash():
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


def site_dir() -> Path:
    """This interpreter's site-packages (the venv's, run with ``.venv/bin/python``)."""
    return Path(sysconfig.get_paths()["purelib"])


def install(site=None, bin_dir=None, python=None) -> Path:
    """Generate ``ambf_msgs`` into ``site/ambfpp_ambf_msgs/`` and write ``site/ambfpp_ambf_msgs.pth``
    naming it, so every process of that Python imports it; returns the folder (put it on
    ``PYTHONPATH`` for other interpreters). Replaces an older copy atomically (made beside it and
    renamed). site: site-packages folder (default :func:`site_dir`). bin_dir: also write wrappers
    there for Debian's ROS tools in /usr/bin (:data:`TOOLS`), each running the tool with ``python``
    (default ``sys.executable``)."""
    site = Path(site) if site else site_dir()
    root = site / INSTALL_DIR
    if _generated_hash(root / PACKAGE) != msg_hash():
        site.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{INSTALL_DIR}.", dir=site))
        try:
            generate(tmp)
            old = None
            if root.exists():
                old = site / f".{INSTALL_DIR}.old.{os.getpid()}"
                os.replace(root, old)
            os.replace(tmp, root)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    pth = site / f"{INSTALL_DIR}.pth"
    tmp_pth = pth.with_name(pth.name + ".tmp")
    tmp_pth.write_text(str(root) + "\n")
    os.replace(tmp_pth, pth)
    if bin_dir:
        write_wrappers(bin_dir, python or sys.executable)
    return root


def write_wrappers(bin_dir, python, tools_dir="/usr/bin") -> list:
    """Write ``bin_dir/<tool>`` for each of :data:`TOOLS` found in ``tools_dir``: a shell script that
    runs ``python tools_dir/<tool> ARGS``, so the tool imports what ``python`` imports (our
    ``ambf_msgs``). Returns the paths written."""
    written = []
    for tool in TOOLS:
        target = Path(tools_dir) / tool
        if not target.is_file():
            continue
        path = Path(bin_dir) / tool
        text = ("#!/bin/sh\n# written by `make setup` (python -m ambf_plugin.msgs install): Debian's "
                f"{target} with this environment's Python,\n# which imports the generated ambf_msgs\n"
                f'exec "{python}" "{target}" "$@"\n')
        tmp = path.with_name(f".{tool}.tmp")
        tmp.write_text(text)
        tmp.chmod(0o755)
        os.replace(tmp, path)
        written.append(path)
    return written


def main(argv=None) -> int:
    """``python -m ambf_plugin.msgs install [--site DIR] [--bin DIR]`` | ``path``."""
    ap = argparse.ArgumentParser(prog="python -m ambf_plugin.msgs",
                                 description="generate AMBF's ambf_msgs (genpy) into this Python's site-packages")
    sub = ap.add_subparsers(dest="command", required=True)
    ins = sub.add_parser("install", help="generate into site-packages/ambfpp_ambf_msgs + a .pth file")
    ins.add_argument("--site", help="site-packages folder (default: this interpreter's)")
    ins.add_argument("--bin", help="also write rostopic/rosbag/rqt wrappers into this folder (e.g. .venv/bin)")
    sub.add_parser("path", help="print the folder to put on PYTHONPATH (generating it if needed)")
    args = ap.parse_args(argv)
    if args.command == "install":
        root = install(args.site, args.bin)
        print(f"ambf_msgs ({msg_hash()}) in {root}")
    else:
        installed = site_dir() / INSTALL_DIR
        print(installed if _generated_hash(installed / PACKAGE) == msg_hash() else ensure_generated())
    return 0


if __name__ == "__main__":
    sys.exit(main())
