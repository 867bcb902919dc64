"""The docker/ folder and the VNC-in-a-browser path.

Static checks (plain ``make test``, nothing extra needed): the Dockerfile (ARG AMBF_IMAGE before
FROM, a build step that fails without ``ambf_simulator`` on PATH, EXPOSE 6080, the entrypoint),
the compose file (ports bound to 127.0.0.1, the VNC password from the environment), the
entrypoint's syntax and its refusal to start without a password, the sample AMBF scene (names
and mass-0 bodies matching the plugin's scene) and the synthetic replay poses (taken through the
plugin's chains, they land where they were meant to).

The browser test (``make test-desktop``, which installs the Debian packages): it runs
``docker/entrypoint.sh --desktop-only`` on a private display and free ports, opens noVNC's page
in headless Chromium (driven over the DevTools protocol on a pipe), connects with the password
and checks that the screenshot shows the status view's banner above its accent stripe and the
preview image it was given, with noVNC's connect dialog gone; with a wrong password noVNC
reports the refusal and the desktop never appears. Further tests run the full mode without AMBF
(rosmaster, plugin and replay started by the entrypoint) and kill a part to see everything stop.
Without the packages these are skipped, with the reason; with ``AMBFPP_DESKTOP_REQUIRED=1`` (set
by ``make test-desktop``) they fail instead.
"""

import base64
import json
import os
import re
import secrets
import select
import shutil
import signal
import socket
import string
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml

from ambf_plugin import status_view

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
ENTRYPOINT = DOCKER / "entrypoint.sh"
ADF = REPO / "launch_config" / "adf"
SCENE = REPO / "launch_config" / "config" / "scene.yaml"
NOVNC_WEB = Path("/usr/share/novnc")


# ============================================================================ static: Dockerfile
def _dockerfile_instructions():
    """[(INSTRUCTION, argument text)] of docker/Dockerfile, comments dropped, continuations joined."""
    out, current = [], ""
    for raw in (DOCKER / "Dockerfile").read_text().splitlines():
        line = raw.strip()
        if not current and (not line or line.startswith("#")):
            continue
        if current and line.startswith("#"):
            continue
        current += (" " if current else "") + line.rstrip("\\").strip()
        if not line.endswith("\\"):
            word, _, rest = current.partition(" ")
            out.append((word.upper(), rest.strip()))
            current = ""
    return out


def test_dockerfile_starts_from_the_ambf_image_argument():
    ins = _dockerfile_instructions()
    words = [w for w, _ in ins]
    first_from = words.index("FROM")
    args_before = [a.split("=")[0] for w, a in ins[:first_from] if w == "ARG"]
    assert "AMBF_IMAGE" in args_before, "ARG AMBF_IMAGE must come before the first FROM"
    assert re.fullmatch(r"\$\{?AMBF_IMAGE\}?(\s+AS\s+\w+)?", ins[first_from][1], re.I), ins[first_from]
    assert words.count("FROM") == 1


def test_dockerfile_documents_the_base_image():
    text = (DOCKER / "Dockerfile").read_text()
    head = text.split("\nFROM", 1)[0]
    for needed in ("ROS Noetic", "ambf-2.0", "ambf_simulator"):
        assert needed in head, f"the Dockerfile's header must say what AMBF_IMAGE is: {needed!r} missing"


def test_dockerfile_checks_ambf_simulator_at_build_time():
    runs = [a for w, a in _dockerfile_instructions() if w == "RUN"]
    checks = [r for r in runs if "command -v ambf_simulator" in r]
    assert checks, "a RUN step must look for ambf_simulator"
    # the check must make the step fail: `command -v ambf_simulator ... || { ...; exit 1; }`
    assert any(re.search(r"command -v ambf_simulator[^|;&]*\|\|\s*\{[^}]*exit [1-9]", r) for r in checks), checks
    # and it must run before the project is installed (fail early, before the long steps)
    first_check = next(i for i, (w, a) in enumerate(_dockerfile_instructions()) if "command -v ambf_simulator" in a)
    first_copy = next(i for i, (w, _) in enumerate(_dockerfile_instructions()) if w == "COPY")
    assert first_check < first_copy


def test_dockerfile_check_fails_without_ambf(tmp_path):
    """Run the check step's shell text against fake base images: it passes with ROS Noetic and an
    ambf_simulator on PATH, and fails (saying why) without either."""
    check = next(a for w, a in _dockerfile_instructions() if w == "RUN" and "command -v ambf_simulator" in a)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    ros = tmp_path / "setup.bash"

    def run(distro="noetic", ambf=True):
        ros.write_text(f"export ROS_DISTRO={distro}\n")
        sim = bin_dir / "ambf_simulator"
        if ambf:
            sim.write_text("#!/bin/sh\n")
            sim.chmod(0o755)
        elif sim.exists():
            sim.unlink()
        env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "ROS_SETUP": str(ros), "AMBF_SETUP": str(tmp_path / "none"),
               "AMBF_BIN_DIR": str(bin_dir)}
        return subprocess.run(["/bin/bash", "-o", "pipefail", "-c", check], env=env, capture_output=True,
                              text=True, timeout=10)

    ok = run()
    assert ok.returncode == 0, ok.stderr
    no_ambf = run(ambf=False)
    assert no_ambf.returncode != 0 and "ambf_simulator is not on PATH" in no_ambf.stderr
    wrong_ros = run(distro="melodic")
    assert wrong_ros.returncode != 0 and "noetic" in wrong_ros.stderr
    ros.unlink()
    env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "ROS_SETUP": str(ros), "AMBF_SETUP": ""}
    no_ros = subprocess.run(["/bin/bash", "-o", "pipefail", "-c", check], env=env, capture_output=True, text=True,
                            timeout=10)
    assert no_ros.returncode != 0 and "ROS" in no_ros.stderr


def test_dockerfile_exposes_novnc_and_uses_the_entrypoint():
    ins = _dockerfile_instructions()
    exposed = " ".join(a for w, a in ins if w == "EXPOSE").split()
    assert "6080" in [p.split("/")[0] for p in exposed]
    entry = [a for w, a in ins if w == "ENTRYPOINT"]
    assert len(entry) == 1
    argv = json.loads(entry[0])            # exec form: signals reach the script directly
    assert argv[0].endswith("docker/entrypoint.sh")
    # the script it names is the one copied from the checkout's docker/ folder
    copied = [a.split() for w, a in ins if w == "COPY"]
    assert any(c[0].rstrip("/") == "docker" and argv[0] == c[-1].rstrip("/") + "/entrypoint.sh" for c in copied) \
        or any(c[0] == "docker/entrypoint.sh" and argv[0] == c[-1] for c in copied), (argv, copied)


# ============================================================================ static: compose
def _compose():
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def test_compose_binds_ports_to_localhost():
    services = _compose()["services"]
    assert services
    for name, svc in services.items():
        ports = svc.get("ports", [])
        assert ports, f"service {name} publishes no port"
        for p in ports:
            if isinstance(p, dict):
                assert p.get("host_ip") == "127.0.0.1", (name, p)
            else:
                assert str(p).startswith("127.0.0.1:"), f"{name}: port {p!r} is not bound to 127.0.0.1"
        assert "network_mode" not in svc or svc["network_mode"] != "host", name


def test_compose_takes_the_password_from_the_environment():
    for name, svc in _compose()["services"].items():
        env = svc.get("environment", {})
        if isinstance(env, list):
            env = dict(e.split("=", 1) if "=" in e else (e, None) for e in env)
        assert "VNC_PASSWORD" in env, name
        value = env["VNC_PASSWORD"]
        # from the caller's environment, and required (compose refuses to start without it)
        assert value is not None and re.fullmatch(r"\$\{VNC_PASSWORD:?\?[^}]*\}", value), value
        assert "VNC_INSECURE_NO_PASSWORD" not in env
        build = svc.get("build", {})
        assert "AMBF_IMAGE" in (build.get("args") or {}), "the compose build must pass AMBF_IMAGE"


# ============================================================================ static: entrypoint
def test_entrypoint_syntax():
    r = subprocess.run(["bash", "-n", str(ENTRYPOINT)], capture_output=True, text=True, timeout=10)
    assert r.returncode == 0, r.stderr
    assert os.access(ENTRYPOINT, os.X_OK)


def test_entrypoint_refuses_to_start_without_a_password(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("VNC_PASSWORD", "VNC_INSECURE_NO_PASSWORD")}
    env["TMPDIR"] = str(tmp_path)
    t0 = time.monotonic()
    r = subprocess.run([str(ENTRYPOINT), "--desktop-only"], env=env, capture_output=True, text=True, timeout=20)
    assert r.returncode == 2
    assert "VNC_PASSWORD" in r.stderr and "--no-password" in r.stderr
    assert time.monotonic() - t0 < 5
    assert list(tmp_path.iterdir()) == [], "nothing may be started or made before the password check"


def test_entrypoint_rejects_bad_settings(tmp_path):
    env = dict(os.environ, VNC_PASSWORD="x", TMPDIR=str(tmp_path))
    for key, value, message in (("GEOMETRY", "big", "GEOMETRY"), ("VNC_PORT", "70000", "VNC_PORT"),
                                ("DISPLAY_NUM", "one", "DISPLAY_NUM")):
        r = subprocess.run([str(ENTRYPOINT), "--desktop-only"], env=dict(env, **{key: value}),
                           capture_output=True, text=True, timeout=20)
        assert r.returncode == 2 and message in r.stderr, (key, r.stderr)
    r = subprocess.run([str(ENTRYPOINT), "--bogus"], env=env, capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and "--bogus" in r.stderr


# ============================================================================ static: sample scene
def _adf(name):
    return yaml.safe_load((ADF / name).read_text())


def test_adf_launch_file_refers_to_existing_files():
    launch = _adf("launch.yaml")
    for key in ("world config", "color config", "input devices config"):   # all required by ADF 1.0
        assert (ADF / launch[key]).is_file(), key
    assert launch["multibody configs"] and all((ADF / f).is_file() for f in launch["multibody configs"])


def test_adf_scene_matches_the_plugin_scene():
    from ambf_plugin.config import load_scene
    scene = load_scene(SCENE)
    launch = _adf("launch.yaml")
    bodies = {}
    for f in launch["multibody configs"]:
        doc = _adf(f)
        for ident in doc["bodies"]:
            assert ident.startswith("BODY "), ident
            bodies[doc[ident]["name"]] = doc[ident]
    world = _adf(launch["world config"])
    cameras = {world[c]["name"]: world[c] for c in world["cameras"]}
    for obj in scene.objects:
        if obj.kind == "body":
            assert obj.name in bodies, f"scene body {obj.name!r} is not in the ADF"
            body = bodies[obj.name]
            assert body["mass"] == 0.0, f"{obj.name}: tracked bodies must be mass 0 (kinematic)"
            assert {"position", "orientation"} <= set(body["location"])
            assert "shape" in body or "compound shape" in body or "mesh" in body
        else:
            assert obj.name in cameras, f"scene camera {obj.name!r} is not in the ADF world"
            assert "parent" not in cameras[obj.name], "a tracked camera must have no parent"
            assert cameras[obj.name]["namespace"] == "cameras/"


def _sample_poses_module():
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_sample_poses", ADF / "make_sample_poses.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_sample_poses_land_where_meant(tmp_path):
    """Through the plugin's own chains the synthetic tracker poses give the intended world poses:
    the drill tip on its circle around the phantom, the left camera looking at the phantom."""
    from ambf_plugin.chain import world_pose
    from ambf_plugin.config import load_scene
    from pipelines.io import read_tum
    m = _sample_poses_module()
    scene = load_scene(SCENE)
    objs = {o.name: o for o in scene.objects}
    written = dict((topic, path) for path, topic in m.write_sample_poses(SCENE, tmp_path, duration_s=2.0, rate_hz=20))
    assert set(written) == {objs[n].topic for n in ("drill", "pointer", "microscope_left")}
    centre = objs["phantom"].fixed_pose[:3, 3]

    traj = read_tum(written[objs["drill"].topic])
    assert len(traj.times) == 40 and traj.times[0] == m.T0_S
    tips = np.array([world_pose(objs["drill"].chain, T)[:3, 3] for T in traj.T])
    radial = tips[:, :2] - centre[:2]
    np.testing.assert_allclose(np.linalg.norm(radial, axis=1), m.DRILL_RADIUS_M, atol=1e-9)
    np.testing.assert_allclose(tips[:, 2] - centre[2], m.DRILL_HEIGHT_M, atol=1e-9)
    angle = np.unwrap(np.arctan2(radial[:, 1], radial[:, 0]))
    np.testing.assert_allclose(angle[-1] - angle[0], 2 * np.pi * 39 / 40, atol=1e-9)   # one turn per pass

    # the marker is 0.18 m behind the tip and above it: the handle points up
    marker_world = np.array([(scene.T_world_tracker @ T)[:3, 3] for T in traj.T])
    assert np.all(marker_world[:, 2] > tips[:, 2] + 0.1)

    cam = read_tum(written[objs["microscope_left"].topic])
    for T_in in cam.T[::7]:
        T_world_ambf = world_pose(objs["microscope_left"].chain, T_in)
        # AMBF camera frame: it looks along -x; the phantom must be straight ahead, 0.25 m away
        to_phantom = centre - T_world_ambf[:3, 3]
        ahead = -T_world_ambf[:3, 0]
        cos = ahead @ to_phantom / np.linalg.norm(to_phantom)
        assert cos > np.cos(np.radians(5)), cos
        assert abs(np.linalg.norm(to_phantom) - m.MICROSCOPE_HEIGHT_M) < 0.02


def test_sample_poses_cli_prints_path_topic_pairs(tmp_path):
    r = subprocess.run([sys.executable, str(ADF / "make_sample_poses.py"), "--out", str(tmp_path),
                        "--duration", "0.5", "--rate", "10"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    pairs = [line.split() for line in r.stdout.splitlines()]
    assert len(pairs) == 3 and all(Path(p).is_file() and t.startswith("/atracsys/") for p, t in pairs)
    bad = subprocess.run([sys.executable, str(ADF / "make_sample_poses.py"), "--out", str(tmp_path),
                          "--scene", str(tmp_path / "missing.yaml")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "missing.yaml" in bad.stderr


# ============================================================================ static: status view
def _node_status():
    """A status dict in the plugin node's schema (ambf_plugin.node)."""
    obj = dict(kind="body", fixed=False, input="/atracsys/Drill/measured_cp", type="PoseStamped",
               command="/ambf/env/drill/Command", input_hz=99.84, output_hz=100.2, received=1200, accepted=1180,
               hidden=15, nan=2, non_unit=1, out_of_order=2, published=1300, last_input_age_s=0.01,
               last_accepted_age_s=0.01, last_reject={"reason": "hidden", "detail": "stamp 0", "age_s": 3.0},
               latency_ms={"callback_to_publish": None, "stamp_to_publish": None},
               position=[0.1234, -0.5, 1.0], quaternion_xyzw=[0, 0, 0, 1])
    cam = dict(obj, kind="camera", last_reject=None, position=None, hidden=0, nan=0, non_unit=0, out_of_order=0)
    return {"node": "/ambfpp_plugin", "time": 0.0, "uptime_s": 12.4, "config": "scene.yaml", "rate_hz": 50,
            "window_s": 1.0, "master": {"uri": "http://127.0.0.1:11311", "up": True, "pid": 1, "restarts": 0,
                                        "last_reregister_ms": None},
            "objects": {"drill": obj, "microscope_left": cam}}


def test_status_view_formats_the_node_status():
    text = status_view.format_status(_node_status())
    assert text.header.startswith("/ambfpp_plugin") and "master up" in text.header and "restart" not in text.header
    assert len(text.rows) == 3 and text.rows[0].startswith("object")
    drill = next(r for r in text.rows if r.startswith("drill"))
    fields = drill.split()
    assert fields[:7] == ["drill", "body", "99.8", "100.2", "1180", "15", "5"]   # rejected = nan + non_unit + ooo
    assert "(0.123, -0.500, 1.000)" in drill and drill.endswith("hidden")
    cam = next(r for r in text.rows if r.startswith("microscope_left"))
    assert " - " in cam + " " and cam.split()[6] == "0"
    # every row has the same column layout as the titles
    assert text.rows[1].index("body") == text.rows[0].index("kind")


def test_status_view_tolerates_partial_status():
    s = {"objects": {"x": {}}, "master": {"up": False, "restarts": 2}}
    text = status_view.format_status(s)
    assert "DOWN" in text.header and "2 restart" in text.header
    assert text.rows[1].split()[:2] == ["x", "?"]


def test_status_feed_without_ros_never_imports_rospy():
    feed = status_view.StatusFeed("/ambfpp_plugin/status", use_ros=False)
    before = "rospy" in sys.modules
    assert feed.poll() == (None, None)
    assert "no-ros" in feed.reason
    assert ("rospy" in sys.modules) == before


def test_status_view_geometry_fits_the_screen():
    assert status_view.default_geometry(1920, 1080) == "1060x480+40+40"
    assert status_view.default_geometry(800, 600) == "720x480+40+40"
    assert status_view.default_geometry(640, 400) == "560x320+40+40"


def test_colours_are_distinct():
    """The screenshot check relies on banner and accent being far apart from each other and from
    greys (noVNC's page and openbox's frames are grey/blue-grey)."""
    b, a = np.array(status_view.BANNER_RGB), np.array(status_view.ACCENT_RGB)
    assert np.abs(b - a).max() > 100
    for c in (b, a):
        assert c.max() - c.min() > 120       # saturated: no grey is near it


# ============================================================================ browser test
DESKTOP_COMMANDS = {"Xvfb": "xvfb", "x11vnc": "x11vnc", "websockify": "websockify", "xauth": "xauth",
                    "chromium": "chromium"}
COLOUR_TOL = 40          # per channel: VNC's tight/JPEG encoding and scaling blur flat colours a little
PREVIEW_RGB = (0, 170, 170)   # the preview image the browser test hands the status view (teal)


def _desktop_missing():
    missing = [pkg for cmd, pkg in DESKTOP_COMMANDS.items() if shutil.which(cmd) is None]
    if not (NOVNC_WEB / "vnc.html").is_file():
        missing.append("novnc")
    if not (shutil.which("openbox") or shutil.which("fluxbox")):
        missing.append("openbox")
    try:
        import tkinter  # noqa: F401
    except ImportError:
        missing.append("python3-tk")
    return missing


def _require_desktop(missing):
    """Skip (or, with AMBFPP_DESKTOP_REQUIRED=1, fail) when desktop packages are missing."""
    if missing:
        reason = f"desktop packages missing: {' '.join(missing)} (make test-desktop installs them)"
        if os.environ.get("AMBFPP_DESKTOP_REQUIRED") == "1":
            pytest.fail(reason)
        pytest.skip(reason)


@pytest.fixture
def desktop_packages():
    _require_desktop(_desktop_missing())


def test_missing_desktop_packages_skip_or_fail(monkeypatch):
    monkeypatch.delenv("AMBFPP_DESKTOP_REQUIRED", raising=False)
    _require_desktop([])
    with pytest.raises(pytest.skip.Exception, match="x11vnc novnc"):
        _require_desktop(["x11vnc", "novnc"])
    monkeypatch.setenv("AMBFPP_DESKTOP_REQUIRED", "1")
    with pytest.raises(pytest.fail.Exception, match="x11vnc"):
        _require_desktop(["x11vnc"])


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _free_display():
    for n in range(60, 200):
        if not (Path(f"/tmp/.X11-unix/X{n}").exists() or Path(f"/tmp/.X{n}-lock").exists()):
            return n
    raise RuntimeError("no free X display number between :60 and :199")


def _listen_addresses(port):
    """Local addresses (hex, as in /proc/net/tcp) of sockets listening on ``port``."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            addr, hexport = f[1].rsplit(":", 1)
            if f[3] == "0A" and int(hexport, 16) == port:
                found.append(addr)
    return found


class Desktop:
    """``docker/entrypoint.sh ARGS`` on a private display and free ports (no ARGS: the full mode)."""

    def __init__(self, tmp, password, args=("--desktop-only",), extra_env=None):
        self.display, self.vnc_port, self.novnc_port = _free_display(), _free_port(), _free_port()
        self.log_dir = tmp / "logs"
        env = dict(os.environ, VNC_PASSWORD=password, DISPLAY_NUM=f":{self.display}", VNC_PORT=str(self.vnc_port),
                   NOVNC_PORT=str(self.novnc_port), GEOMETRY="800x600", LOG_DIR=str(self.log_dir),
                   TMPDIR=str(tmp), AMBFPP_PYTHON=sys.executable, PYTHONUNBUFFERED="1", **(extra_env or {}))
        env.pop("VNC_INSECURE_NO_PASSWORD", None)
        self.proc = subprocess.Popen([str(ENTRYPOINT), *args], env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.lines = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_ready(self, timeout=30.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(line.endswith(": ready") for line in self.lines):
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"entrypoint not ready (exit {self.proc.poll()}):\n" + "\n".join(self.lines)
                             + self.logs())

    def logs(self):
        out = []
        for p in sorted(self.log_dir.glob("*.log")) if self.log_dir.is_dir() else []:
            out.append(f"\n--- {p.name}\n" + "\n".join(p.read_text(errors="replace").splitlines()[-15:]))
        return "".join(out)

    def stop(self, timeout=15.0):
        """SIGTERM; returns the seconds it took the entrypoint to stop everything and exit."""
        if self.proc.poll() is not None:
            return 0.0
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)
            raise AssertionError("the entrypoint did not stop within 15 s of SIGTERM")
        return time.monotonic() - t0


class DevTools:
    """Headless Chromium driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``:
    JSON messages ended by NUL, the browser reads fd 3 and writes fd 4). No websocket needed."""

    def __init__(self, user_data_dir, window=(1024, 768)):
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()
        args = [shutil.which("chromium"), "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--remote-debugging-pipe", f"--user-data-dir={user_data_dir}", f"--window-size={window[0]},{window[1]}",
                "--no-first-run", "--no-default-browser-check", "--disable-extensions", "--hide-scrollbars",
                "--mute-audio", "--disable-background-networking", "about:blank"]
        # give the browser our pipe ends as fds 3 and 4
        self.proc = subprocess.Popen(["bash", "-c", f'exec "$@" 3<&{to_browser_r} 4>&{from_browser_w}', "_", *args],
                                     pass_fds=(to_browser_r, from_browser_w), stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, start_new_session=True)
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buf = b""
        self._id = 0

    def call(self, method, params=None, session=None, timeout=15.0):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._to_browser, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            reply = self._next_message(deadline, method)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"DevTools {method}: {reply['error']}")
                return reply["result"]

    def _next_message(self, deadline, what):
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"DevTools: no answer to {what}")
            ready, _, _ = select.select([self._from_browser], [], [], left)
            if ready:
                chunk = os.read(self._from_browser, 1 << 20)
                if not chunk:
                    raise RuntimeError(f"DevTools: the browser closed the pipe (exit {self.proc.poll()})")
                self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        return json.loads(raw)

    def open(self, url):
        """A new page showing ``url``; returns its session id."""
        target = self.call("Target.createTarget", {"url": url})["targetId"]
        return self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]

    def evaluate(self, session, expression):
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True}, session=session)
        return r["result"].get("value")

    def screenshot(self, session):
        """The page as an (H, W, 3) uint8 RGB array, and the PNG bytes."""
        import cv2
        png = base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"}, session=session)["data"])
        bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        return bgr[:, :, ::-1].copy(), png

    def close(self):
        try:
            self.call("Browser.close", timeout=5)
        except (OSError, RuntimeError, TimeoutError):
            pass
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)
        os.close(self._to_browser)
        os.close(self._from_browser)


NOVNC_STATE_JS = """(() => {
  const s = document.getElementById('noVNC_status');
  const c = document.querySelector('#noVNC_container canvas');
  const cls = document.documentElement.classList;
  return {connected: cls.contains('noVNC_connected'), status: s ? s.textContent : '',
          statusShown: s ? s.classList.contains('noVNC_open') : false,
          error: s ? s.classList.contains('noVNC_status_error') : false,
          connectDialog: !!document.querySelector('#noVNC_connect_dlg.noVNC_open'),
          dialogOpacity: (d => d ? parseFloat(getComputedStyle(d).opacity) : 0)(document.getElementById('noVNC_connect_dlg')),
          canvas: c ? [c.width, c.height] : null};
})()"""


def _processes_with_env(entry):
    """Pids of processes whose environment holds ``entry`` (e.g. ``TMPDIR=/the/test/folder``)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if entry.encode() in (d / "environ").read_bytes().split(b"\0"):
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def _colour_mask(img, rgb, tol=COLOUR_TOL):
    return np.all(np.abs(img.astype(np.int16) - np.array(rgb, np.int16)) <= tol, axis=2)


def _wait_state(tools, session, done, timeout, what):
    deadline = time.monotonic() + timeout
    state = None
    while time.monotonic() < deadline:
        state = tools.evaluate(session, NOVNC_STATE_JS)
        if state and done(state):
            return state
        time.sleep(0.1)
    raise AssertionError(f"noVNC: {what} not seen within {timeout} s; last state {state}")


def _desktop_visible(img):
    """(banner pixels fraction, accent pixels fraction, banner above accent) in a screenshot."""
    banner, accent = _colour_mask(img, status_view.BANNER_RGB), _colour_mask(img, status_view.ACCENT_RGB)
    above = bool(banner.any() and accent.any()
                 and np.median(np.nonzero(banner)[0]) < np.median(np.nonzero(accent)[0]))
    return banner.mean(), accent.mean(), above


def test_vnc_in_the_browser(desktop_packages, tmp_path):
    alphabet = string.ascii_letters + string.digits
    password = "".join(secrets.choice(alphabet) for _ in range(8))
    wrong = "".join(secrets.choice(alphabet) for _ in range(8))
    while wrong == password:
        wrong = "".join(secrets.choice(alphabet) for _ in range(8))
    shots = tmp_path / "shots"
    shots.mkdir()
    import cv2
    preview = tmp_path / "preview.png"
    tile = np.zeros((120, 200, 3), np.uint8)
    tile[:] = PREVIEW_RGB[::-1]                   # BGR
    tile[40:80, 60:140] = 255
    cv2.imwrite(str(preview), tile)
    t_start = time.monotonic()
    desktop = Desktop(tmp_path, password, args=("--desktop-only", "--image", str(preview)))
    tools = None
    try:
        desktop.wait_ready()
        t_ready = time.monotonic() - t_start
        # VNC only on loopback; noVNC on 127.0.0.1 by default
        assert set(_listen_addresses(desktop.vnc_port)) == {"0100007F"}, _listen_addresses(desktop.vnc_port)
        assert set(_listen_addresses(desktop.novnc_port)) == {"0100007F"}, _listen_addresses(desktop.novnc_port)
        base = f"http://127.0.0.1:{desktop.novnc_port}/vnc.html"
        with urllib.request.urlopen(base, timeout=5) as r:
            assert r.status == 200 and b"noVNC" in r.read()
        assert any(base in line for line in desktop.lines), "the entrypoint must print where to point the browser"

        tools = DevTools(tmp_path / "chromium")
        # (b) a wrong password is refused: noVNC says so and the desktop never shows
        bad = tools.open(f"{base}?autoconnect=true&resize=scale&password={wrong}")
        state = _wait_state(tools, bad, lambda s: s["error"] and s["statusShown"] and not s["connected"]
                            and re.search(r"rejected|[Ff]ailed|[Aa]uthentication", s["status"]), 20, "a refusal")
        refusal = state["status"]
        # noVNC then offers its connect dialog again (the page a user sees after the refusal; its
        # fade-in takes 0.5 s)
        _wait_state(tools, bad, lambda s: s["connectDialog"] and s["dialogOpacity"] == 1 and not s["connected"], 10,
                    "the connect dialog")
        img, png = tools.screenshot(bad)
        (shots / "wrong_password.png").write_bytes(png)
        banner, accent, _ = _desktop_visible(img)
        assert banner < 1e-4 and accent < 1e-4 and _colour_mask(img, PREVIEW_RGB).mean() < 1e-4, (banner, accent)
        assert not tools.evaluate(bad, NOVNC_STATE_JS)["connected"]

        # (a) the right password: connected, the remote framebuffer is the display, the status view shows
        good = tools.open(f"{base}?autoconnect=true&resize=scale&password={password}")
        state = _wait_state(tools, good, lambda s: s["connected"], 20, "a connection")
        assert state["canvas"] is not None and not state["connectDialog"]
        deadline = time.monotonic() + 15
        while True:
            img, png = tools.screenshot(good)
            banner, accent, above = _desktop_visible(img)
            if (banner > 0.01 and accent > 0.002 and above) or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        (shots / "desktop.png").write_bytes(png)
        assert banner > 0.01 and accent > 0.002 and above, (banner, accent, above, state)
        # the status view shows the preview image it was given (16000 px of 800x600 teal, scaled)
        teal = _colour_mask(img, PREVIEW_RGB).mean()
        assert teal > 0.005, teal
        t_shown = time.monotonic() - t_start
        # the canvas holds the remote 800x600 framebuffer (scaled to the window)
        width = tools.evaluate(good, "document.querySelector('#noVNC_container canvas').width")
        height = tools.evaluate(good, "document.querySelector('#noVNC_container canvas').height")
        assert abs(width / height - 800 / 600) < 0.02, (width, height)
        print(f"desktop test: wrong password: noVNC said {refusal!r}; "
              f"entrypoint ready {t_ready:.1f} s, desktop in the browser {t_shown:.1f} s; "
              f"banner {banner:.3f}, accent {accent:.3f} of the screenshot ({img.shape[1]}x{img.shape[0]}); "
              f"screenshots in {shots}")
        # every process of the desktop inherited the test's TMPDIR: Xvfb, openbox, x11vnc, websockify,
        # the status view (and the entrypoint itself)
        started = _processes_with_env(f"TMPDIR={tmp_path}")
        assert len(started) >= 6, started
    finally:
        if tools is not None:
            tools.close()
        stop_s = desktop.stop()
    assert _processes_with_env(f"TMPDIR={tmp_path}") == [], "processes left after SIGTERM"
    # everything the entrypoint started is gone: the display socket and both ports
    assert desktop.proc.returncode == 143, (desktop.proc.returncode, desktop.lines)
    assert not Path(f"/tmp/.X11-unix/X{desktop.display}").exists()
    assert not _listen_addresses(desktop.vnc_port) and not _listen_addresses(desktop.novnc_port)
    assert not list(tmp_path.glob("ambfpp-desktop.*")), "the entrypoint's runtime folder must be removed"
    assert stop_s < 6, stop_s


#: prints the second plugin status (JSON) in which the drill has accepted poses (the first one's
#: rate window may have begun before the replay did); exits non-zero after argv[2] s
STATUS_ONCE = """
import json, sys, time, rospy
from std_msgs.msg import String
rospy.init_node("status_probe", anonymous=True)
deadline = time.monotonic() + float(sys.argv[2])
seen = 0
while time.monotonic() < deadline:
    try:
        msg = rospy.wait_for_message(sys.argv[1], String, timeout=max(0.1, deadline - time.monotonic()))
    except rospy.ROSException:
        break
    seen += json.loads(msg.data)["objects"]["drill"]["accepted"] > 0
    if seen == 2:
        print(msg.data)
        sys.exit(0)
sys.exit("no status with accepted drill poses")
"""


def test_entrypoint_runs_the_plugin_fed_by_replay(desktop_packages, tmp_path):
    """Full mode without AMBF: the entrypoint starts its own rosmaster, the plugin and a looping
    replay of the sample poses; the plugin's status shows the drill accepted at the replay's
    100 Hz and commanded on its circle around the phantom."""
    if shutil.which("rosmaster") is None:
        pytest.skip("rosmaster missing (Debian python3-rosmaster; make setup installs it)")
    from ambf_plugin.config import load_scene
    m = _sample_poses_module()
    master_port = _free_port()
    desktop = Desktop(tmp_path, "pw123456", args=(),
                      extra_env={"ROS_MASTER_URI": f"http://127.0.0.1:{master_port}", "ROS_IP": "127.0.0.1",
                                 "ROS_HOME": str(tmp_path / "ros"), "ROS_SETUP": "", "AMBF_SIMULATOR": "no-ambf-here"})
    try:
        desktop.wait_ready()
        text = "\n".join(desktop.lines)
        assert "AMBF: not started" in text and "replay:" in text
        env = dict(os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{master_port}", ROS_IP="127.0.0.1",
                   ROS_HOME=str(tmp_path / "ros"))
        probe = subprocess.run([sys.executable, "-c", STATUS_ONCE, "/ambfpp_plugin/status", "20"], env=env,
                               capture_output=True, text=True, timeout=40)
        assert probe.returncode == 0, probe.stderr + desktop.logs()
        status = json.loads(probe.stdout)
    finally:
        desktop.stop()
    assert desktop.proc.returncode == 143
    drill = status["objects"]["drill"]
    assert drill["accepted"] > 0 and drill["nan"] == drill["non_unit"] == drill["out_of_order"] == 0
    assert drill["input_hz"] == pytest.approx(100.0, rel=0.2)
    centre = {o.name: o for o in load_scene(SCENE).objects}["phantom"].fixed_pose[:3, 3]
    p = np.array(drill["position"])
    assert np.linalg.norm(p[:2] - centre[:2]) == pytest.approx(m.DRILL_RADIUS_M, abs=1e-4)
    assert p[2] - centre[2] == pytest.approx(m.DRILL_HEIGHT_M, abs=1e-4)
    np.testing.assert_allclose(status["objects"]["phantom"]["position"], centre, atol=1e-6)
    assert not Path(f"/tmp/.X11-unix/X{desktop.display}").exists()
    assert not _listen_addresses(master_port), "the entrypoint's rosmaster must be stopped"


def test_entrypoint_stops_everything_when_a_part_dies(desktop_packages, tmp_path):
    """Killing the X server (an essential process) makes the entrypoint stop the rest and exit 1."""
    desktop = Desktop(tmp_path, "pw123456")
    try:
        desktop.wait_ready()
        lock = Path(f"/tmp/.X{desktop.display}-lock")
        xvfb_pid = int(lock.read_text().split()[0])
        os.kill(xvfb_pid, signal.SIGTERM)      # (SIGTERM: Xvfb removes its lock and socket)
        desktop.proc.wait(10)
    finally:
        desktop.stop()
    assert desktop.proc.returncode == 1, desktop.lines
    ended = [line for line in desktop.lines if "ended" in line and "stopping everything" in line]
    assert ended, desktop.lines
    assert not _listen_addresses(desktop.vnc_port) and not _listen_addresses(desktop.novnc_port)
    assert not list(tmp_path.glob("ambfpp-desktop.*"))
