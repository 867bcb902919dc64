"""Every ```python block of the READMEs runs as written.

The blocks are taken from README.md, launch_config/README.md and docker/README.md (those that
have any), in order, and grouped by the ``## `` or ``### `` section they sit in: block k of a
section runs after blocks 0…k-1 of that section, in one namespace, in a temporary folder that the section's
setup fills with what the text assumes (a packaged training set ``train.h5`` and its session for
"Training data": a tiny synthetic stereo session packaged with ``package_session`` and
``pipelines.render.session_labels``; the real recordings for "Library"). A block whose section
has no setup here fails: add one.

A block may say what it needs in a first-lines comment ``# needs: WHAT[, WHAT]``:
``torch`` (skipped when torch is not importable), ``ros`` (run against a real ``rosmaster`` on a
free port, as tests/ros_support.py starts one, with ROS_MASTER_URI and friends set), ``ambf``
(a running AMBF simulator: always skipped here, no AMBF on these machines), ``cluster`` (an
existing Dask cluster, a batch system or Kubernetes: always skipped here). An earlier block of the
section whose needs are not met is left out of the blocks run before a later one.
"""

import os
import re
import shutil
from dataclasses import dataclass

import numpy as np
import pytest

from conftest import REPO, random_transform

DOCS = ("README.md", "launch_config/README.md", "docker/README.md")
BLOCK = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.M | re.S)
HEADING = re.compile(r"^#{2,3} +(.+?)\s*$", re.M)
FENCE = re.compile(r"^```.*?^```[ \t]*$", re.M | re.S)
NEEDS = re.compile(r"^#\s*needs:\s*(.+?)\s*$", re.M)
KNOWN_NEEDS = ("torch", "ros", "ambf", "cluster")
#: needs no machine of this project's CI has: such blocks are skipped and need no setup
NEVER_HERE = ("ambf", "cluster")


@dataclass
class Block:
    doc: str
    section: str
    index: int          # position among the python blocks of its section
    line: int           # first line of the code in the document
    code: str
    needs: tuple

    @property
    def id(self):
        return f"{self.doc}:{self.section}:{self.index}"


def python_blocks():
    """Every ```python block of DOCS, as :class:`Block` (in document order)."""
    out = []
    for doc in DOCS:
        path = REPO / doc
        if not path.is_file():
            continue
        text = path.read_text(encoding="utf-8")
        # headings outside fenced blocks (a '## ' comment line in a code block is no heading)
        bare = FENCE.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), text)
        heads = [(m.start(), m.group(1)) for m in HEADING.finditer(bare)]
        counts = {}
        for m in BLOCK.finditer(text):
            section = next((h for pos, h in reversed(heads) if pos < m.start()), "(top)")
            head = "\n".join(m.group(1).splitlines()[:3])
            needs = tuple(n.strip() for found in NEEDS.findall(head) for n in found.split(","))
            k = counts.get(section, 0)
            counts[section] = k + 1
            out.append(Block(doc, section, k, text.count("\n", 0, m.start(1)) + 1, m.group(1), needs))
    return out


BLOCKS = python_blocks()


# --------------------------------------------------------------------------- what each section assumes
@pytest.fixture(scope="module")
def packaged_session(tmp_path_factory):
    """(session folder, train.h5): 8 stereo frames of 160×120 with a drill and a phantom, labelled
    by the raycast backend of pipelines.render.session_labels (no GL)."""
    from pipelines.dataset import package_session
    from pipelines.render import session_labels
    from pipelines.samples.synthetic_dataset import write_synthetic_session
    root = tmp_path_factory.mktemp("readme")
    session = write_synthetic_session(root / "session", n_frames=8, size=(160, 120), stereo=True, untracked=(5,))
    path = package_session(session, root / "train.h5", labels=session_labels("raycast"), progress=False).path
    return session.parent, path


def setup_training_data(request, cwd):
    folder, h5 = request.getfixturevalue("packaged_session")
    shutil.copytree(folder, cwd / "session")
    shutil.copy(h5, cwd / "train.h5")


def check_training_data(block, env, cwd):
    import json
    if "StereoPairDataset" in block.code:
        assert env["sample"]["mask"].dtype == np.int64 and env["sample"]["rgb"].shape == (120, 160, 3)
        assert set(env["sample"]["objects"]) == {"drill", "phantom"}
        assert set(env["pair"]) == {"left", "right", "stereo"} and env["pair"]["stereo"]["T_right_left"].shape == (4, 4)
        assert env["batch"]["left"]["rgb"].shape == (4, 120, 160, 3)
    elif "torch" in block.needs:
        import torch
        assert env["batch"]["mask"].dtype == torch.int64 and tuple(env["batch"]["mask"].shape) == (8, 120, 160)
        assert tuple(env["batch"]["objects"]["drill"]["T_cam_obj"].shape) == (8, 4, 4)
    elif "export_bop" in block.code:
        info = json.loads((cwd / "bop" / "models" / "models_info.json").read_text())
        assert sorted(info) == ["1", "2"] and env["res"].undistorted and env["res"].n_images == 16


def setup_library(request, cwd):
    from pipelines import geometry as g
    from pipelines.io import PointPairs, write_point_pairs
    shared = request.getfixturevalue("shared_data")            # skips when the real recordings are absent
    tum = request.getfixturevalue("sksurgery_tum")
    rng = np.random.default_rng(4)
    T = random_transform(rng, 0.3)
    src = rng.uniform(-0.05, 0.05, (30, 3))
    write_point_pairs(cwd / "pairs.csv", PointPairs(src=src, dst=g.transform_points(T, src)))
    np.save(cwd / "truth.npy", T)
    shutil.copy(tum, cwd / "tool.tum")
    for name in ("hand.tum", "tracker_marker.tum"):
        shutil.copy(shared / "handeye_lcsr_20230828" / name, cwd / name)


def check_library(block, env, cwd):
    from pipelines.io import read_transform_yaml
    assert np.abs(read_transform_yaml(cwd / "T.yaml").matrix - np.load(cwd / "truth.npy")).max() < 1e-9
    assert env["tip"].method == "robust" and env["X"].translation_rms_mm < 1.92


SETUPS = {("README.md", "Training data"): (setup_training_data, check_training_data),
          ("README.md", "Library"): (setup_library, check_library)}


# --------------------------------------------------------------------------- needs
def unmet(needs):
    """Why ``needs`` cannot be met here ('' when they can)."""
    for need in needs:
        if need not in KNOWN_NEEDS:
            pytest.fail(f"'# needs: {need}': unknown (this test knows {', '.join(KNOWN_NEEDS)})")
        if need == "torch":
            try:
                import torch  # noqa: F401
            except ImportError:
                return "needs torch, which is not installed"
        elif need == "ambf":
            return "needs a running AMBF simulator, which these machines do not have"
        elif need == "cluster":
            return "needs an existing Dask cluster (batch system or Kubernetes)"
        elif need == "ros" and shutil.which("rosmaster") is None:
            return "needs rosmaster, which is not installed"
    return ""


def start_ros(stack, monkeypatch, tmp_path):
    """A real rosmaster on a free port (tests/ros_support.py), its environment set."""
    from ros_support import running_master
    if "ros" in stack:
        return
    master = running_master(tmp_path / "ros_home")
    m = master.__enter__()
    stack["ros"] = master
    for key in ("ROS_MASTER_URI", "ROS_IP", "ROS_HOSTNAME", "ROS_HOME"):
        monkeypatch.setenv(key, m.env[key])


# --------------------------------------------------------------------------- the test
def test_the_readmes_have_python_blocks():
    assert any(b.doc == "README.md" and b.section == "Training data" for b in BLOCKS)
    for b in BLOCKS:
        if set(b.needs) & set(NEVER_HERE):
            continue
        assert (b.doc, b.section) in SETUPS, (f"{b.doc}:{b.line} (section {b.section!r}): a python block this test "
                                              "has no setup for; add one to SETUPS in tests/test_readme_code.py")


@pytest.mark.parametrize("block", BLOCKS, ids=[b.id for b in BLOCKS])
def test_readme_block_runs(block, request, tmp_path, monkeypatch):
    why = unmet(block.needs)
    if why:
        pytest.skip(f"{block.doc}:{block.line}: {why}")
    if (block.doc, block.section) not in SETUPS:
        pytest.fail(f"{block.doc}:{block.line} (section {block.section!r}): no setup for this section in SETUPS")
    setup, check = SETUPS[(block.doc, block.section)]
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    run = [b for b in BLOCKS if (b.doc, b.section) == (block.doc, block.section) and b.index < block.index
           and not unmet(b.needs)] + [block]
    stack = {}
    try:
        if any("ros" in b.needs for b in run):
            start_ros(stack, monkeypatch, tmp_path)
        setup(request, cwd)
        monkeypatch.chdir(cwd)
        env = {"__name__": "__readme__"}
        for b in run:
            # line numbers of a traceback point into the README
            exec(compile("\n" * (b.line - 1) + b.code, str(REPO / b.doc), "exec"), env)
        check(block, env, cwd)
    finally:
        if "ros" in stack:
            stack["ros"].__exit__(None, None, None)
        os.chdir(REPO)
