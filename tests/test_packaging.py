"""The wheel carries what an installed ``ambfpp`` needs (issue 12): every module of ``pipelines``
and ``ambf_plugin``, the demo's sample data and generators, the plugin's .msg files, and the
``demo`` and ``plugin`` subcommands as entry points. Built offline from a copy of the checkout's
files (no build isolation, no dependencies); ``make check-install`` goes further: it installs the
wheel with its dependencies in a fresh venv and runs ``ambfpp demo``."""

import configparser
import shutil
import subprocess
import sys
import zipfile

import pytest

from conftest import REPO


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("needs the git checkout (the wheel is built from its files)")
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                           capture_output=True, check=True).stdout.split(b"\0")
    for rel in filter(None, (f.decode() for f in files)):
        if (REPO / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / rel, src / rel)
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                        "--disable-pip-version-check", "-w", str(out), str(src)], capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
    (whl,) = out.glob("ambfpp-*.whl")
    return src, zipfile.ZipFile(whl)


def test_the_wheel_holds_every_module_and_the_files_they_read(wheel):
    src, z = wheel
    names = set(z.namelist())
    modules = {p.relative_to(src).as_posix() for pkg in ("pipelines", "ambf_plugin") for p in (src / pkg).rglob("*.py")}
    assert modules and modules <= names, sorted(modules - names)
    for rel in ("pipelines/samples/data/haptic_tracker/pairs.csv",
                "pipelines/samples/data/haptic_tracker/ground_truth.yaml",
                "pipelines/samples/rig_session.py", "pipelines/samples/rig/scene.py"):
        assert rel in names, rel
    msgs = {p.relative_to(src).as_posix() for p in (src / "ambf_plugin" / "msg").glob("*.msg")}
    assert len(msgs) == 8 and msgs <= names
    assert not any(n.startswith(("tests/", "datasets/", "bench/")) for n in names)


def test_the_wheel_declares_the_command_and_its_extensions(wheel):
    _, z = wheel
    (ep,) = [n for n in z.namelist() if n.endswith(".dist-info/entry_points.txt")]
    cfg = configparser.ConfigParser()
    cfg.read_string(z.read(ep).decode())
    assert cfg["console_scripts"]["ambfpp"] == "pipelines.cli:main"
    assert dict(cfg["ambfpp.commands"]) == {"demo": "pipelines.samples.cli:register", "plugin": "ambf_plugin.cli:register"}
