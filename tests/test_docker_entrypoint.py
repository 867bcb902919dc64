"""docker/entrypoint.sh never puts the VNC password in a process environment.

The entrypoint runs in full mode (display, window manager, VNC, noVNC, AMBF, plugin, replay, status
view) against a real rosmaster, with stub programs first on PATH for Xvfb, xauth, openbox, x11vnc,
websockify and ambf_simulator and a stub interpreter for the plugin, the replay, the sample poses
and the status view. Each stub copies its own ``/proc/<pid>/environ`` (the environment the kernel
started it with) to a folder and then behaves enough like the real program for the entrypoint to go
on (Xvfb makes its X socket, x11vnc and websockify listen on their ports). Once the entrypoint says
``ready``, the test also reads ``/proc/<pid>/environ`` of the entrypoint itself and of every live
process carrying the run's marker variable, and asserts that the password is in none of them —
while x11vnc did get it, through its password file.
"""

import os
import secrets
import signal
import subprocess
import time
from pathlib import Path

import pytest

from ros_support import Master, free_port

REPO = Path(__file__).resolve().parents[1]
ENTRYPOINT = REPO / "docker" / "entrypoint.sh"

#: the stub of every external program: record the environment, then act the part (by name)
STUB = r"""#!/bin/bash
name=$(basename "$0")
cp "/proc/$$/environ" "$STUB_LOG/$name.$$.environ"
printf '%s\n' "$@" >"$STUB_LOG/$name.$$.args"
case $name in
  Xvfb) exec /usr/bin/python3 "$STUB_DIR/serve.py" unix "/tmp/.X11-unix/X${1#:}" ;;
  x11vnc)
    while [ $# -gt 0 ]; do
      case $1 in -rfbport) port=$2 ;; -passwdfile) f=${2#rm:}; cp "$f" "$STUB_LOG/x11vnc.passwd"; rm -f "$f" ;; esac
      shift
    done
    exec /usr/bin/python3 "$STUB_DIR/serve.py" tcp "$port" ;;
  websockify) exec /usr/bin/python3 "$STUB_DIR/serve.py" tcp "${3##*:}" ;;
  xauth) exit 0 ;;
  python)
    case " $* " in
      *make_sample_poses.py*) out=${*##*--out }; out=${out%% *}; echo "$out/drill.tum /atracsys/Drill/measured_cp"; exit 0 ;;
    esac
    exec sleep 600 ;;
  *) exec sleep 600 ;;
esac
"""

#: listen on a unix socket path or a TCP port until SIGTERM (then remove the socket file)
SERVE = r"""
import os, signal, socket, sys
kind, where = sys.argv[1], sys.argv[2]
if kind == "unix":
    os.makedirs(os.path.dirname(where), exist_ok=True)
    try:
        os.chmod(os.path.dirname(where), 0o1777)
    except OSError:
        pass
    s = socket.socket(socket.AF_UNIX)
    s.bind(where)
else:
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", int(where)))
s.listen(1)
def stop(*_):
    if kind == "unix":
        try:
            os.unlink(where)
        except OSError:
            pass
    os._exit(0)
signal.signal(signal.SIGTERM, stop)
signal.signal(signal.SIGINT, stop)
while True:
    signal.pause()
"""

PROGRAMS = ("Xvfb", "xauth", "openbox", "x11vnc", "websockify", "ambf_simulator")


def free_display():
    for n in range(150, 400):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            return n
    raise RuntimeError("no free X display number")


def environ_of(pid):
    try:
        return Path(f"/proc/{pid}/environ").read_bytes()
    except OSError:
        return None


def processes_with(marker):
    """pid -> environ bytes of live processes whose environment holds ``marker`` (e.g. ``K=V``)."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            env = environ_of(d.name)
            if env and marker.encode() in env.split(b"\0"):
                out[int(d.name)] = env
    return out


@pytest.fixture
def stubs(tmp_path):
    """(bin folder with the stubs, log folder, stub python path)."""
    bin_dir, log = tmp_path / "bin", tmp_path / "log"
    bin_dir.mkdir()
    log.mkdir()
    (bin_dir / "serve.py").write_text(SERVE)
    for name in (*PROGRAMS, "python"):
        p = bin_dir / name
        p.write_text(STUB)
        p.chmod(0o755)
    return bin_dir, log


#: what the stub interpreter must have been asked to run (plugin, replay, status view, sample poses)
PYTHON_JOBS = ("ambf_plugin.node", "pipelines.cli", "ambf_plugin.status_view", "make_sample_poses.py")


def _all_recorded(log):
    names = {p.name.split(".")[0] for p in log.glob("*.environ")}
    args = " ".join(p.read_text() for p in log.glob("python.*.args"))
    return set(PROGRAMS) | {"python"} <= names and all(j in args for j in PYTHON_JOBS)


def _run(tmp_path, stubs, password_env):
    """Run the entrypoint until ready with ``password_env`` (the password variables); returns
    (entrypoint pid environ, {pid: environ} of everything it runs, stub log folder), then stops it."""
    bin_dir, log = stubs
    master = Master(tmp_path / "ros_home").start()
    web = tmp_path / "novnc"
    web.mkdir()
    (web / "vnc.html").write_text("<html></html>")
    marker = f"AMBFPP_ENTRYPOINT_TEST={secrets.token_hex(8)}"
    env = {k: v for k, v in master.env.items() if not k.startswith("VNC_")}
    env.update(password_env)
    env.update(dict([marker.split("=", 1)]), PATH=f"{bin_dir}:{env['PATH']}", STUB_LOG=str(log), STUB_DIR=str(bin_dir),
               DISPLAY_NUM=f":{free_display()}", VNC_PORT=str(free_port()), NOVNC_PORT=str(free_port()),
               NOVNC_WEB=str(web), WINDOW_MANAGER="openbox", AMBFPP_PYTHON=str(bin_dir / "python"),
               TMPDIR=str(tmp_path), LOG_DIR=str(tmp_path / "logs"), STATUS_VIEW="1")
    proc = subprocess.Popen([str(ENTRYPOINT)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    lines = []
    try:
        deadline = time.monotonic() + 60
        for line in proc.stdout:
            lines.append(line)
            if "ambfpp-desktop: ready" in line or time.monotonic() > deadline:
                break
        assert any("ambfpp-desktop: ready" in ln for ln in lines), "".join(lines)
        # the last children were started just before "ready": wait until every stub has recorded itself
        deadline = time.monotonic() + 30
        while not _all_recorded(log) and time.monotonic() < deadline:
            time.sleep(0.02)
        own = environ_of(proc.pid)
        children = processes_with(marker)
        children.pop(proc.pid, None)
        return own, children, log, "".join(lines)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        master.stop()


@pytest.mark.parametrize("how", ["VNC_PASSWORD", "VNC_PASSWORD_FILE"])
def test_no_process_the_entrypoint_starts_has_the_password(tmp_path, stubs, how):
    password = "pw" + secrets.token_hex(6)
    if how == "VNC_PASSWORD":
        password_env = {"VNC_PASSWORD": password}
    else:
        (tmp_path / "secret").write_text(password + "\n")
        password_env = {"VNC_PASSWORD_FILE": str(tmp_path / "secret")}
    own, children, log, out = _run(tmp_path, stubs, password_env)
    # what the stubs recorded: every external program ran (so every environment was seen) ...
    recorded = {p.name.split(".")[0]: p.read_bytes() for p in log.glob("*.environ")}
    assert set(PROGRAMS) | {"python"} <= set(recorded), (sorted(recorded), out)
    args = " ".join(p.read_text() for p in log.glob("python.*.args"))
    for what in PYTHON_JOBS:
        assert what in args, what
    # ... and none of them, nor any live process of the run, nor the entrypoint itself, holds the password
    for name, env in recorded.items():
        assert password.encode() not in env, f"{name} has the password in its environment"
        assert b"VNC_PASSWORD=" not in env, name
    assert len(children) >= len(PROGRAMS), children
    for pid, env in children.items():
        assert password.encode() not in env, f"pid {pid} has the password in its environment"
    assert own is not None and password.encode() not in own, "the entrypoint's own environment has the password"
    # x11vnc got it by file, and the file is gone
    assert (log / "x11vnc.passwd").read_text() == password + "\n"
    x11vnc_args = next(log.glob("x11vnc.*.args")).read_text().split("\n")
    assert "-passwdfile" in x11vnc_args and password not in x11vnc_args
    assert not list(tmp_path.glob("ambfpp-vncpass.*")) and not list(tmp_path.glob("ambfpp-desktop.*"))


def test_the_password_file_route_refuses_an_unreadable_file(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("VNC_")}
    env.update(VNC_PASSWORD_FILE=str(tmp_path / "missing"), TMPDIR=str(tmp_path))
    r = subprocess.run([str(ENTRYPOINT), "--desktop-only"], env=env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "VNC_PASSWORD_FILE" in r.stderr and "missing" in r.stderr
