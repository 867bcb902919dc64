import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

os.environ.setdefault("MPLBACKEND", "Agg")
settings.register_profile("ambfpp", deadline=None, max_examples=40, derandomize=True)
settings.load_profile("ambfpp")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture
def shared_data():
    """The real recordings in ../shared/data (CI lays them beside the checkout)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent")
    return SHARED_DATA


def shifted_tum_copy(src, dst, offset_s=1.0):
    """Copy a TUM file with every stamp moved by ``offset_s`` seconds; returns ``dst``.

    The real pointer poses of ``pivot_sksurgery/poses.tum`` are stamped t = index × 0.01 s from
    0, and a stamp of 0 means "tool not visible" (the stamp-0 rule of pipelines.io.tum): read as
    they are, they give 56 visible poses. Their converter's zero start means nothing (the source
    has no times), so the tests that compare with scikit-surgery's figures on all 57 poses read
    them with stamps from 1 s, as the LCSR recordings are stamped."""
    out = []
    for line in Path(src).read_text().splitlines():
        fields = line.split()
        if fields and not line.lstrip().startswith("#"):
            line = " ".join([f"{float(fields[0]) + offset_s:.6f}"] + fields[1:])
        out.append(line)
    Path(dst).write_text("\n".join(out) + "\n")
    return Path(dst)


@pytest.fixture
def sksurgery_tum(shared_data, tmp_path_factory):
    """``pivot_sksurgery/poses.tum`` with its stamps from 1 s (:func:`shifted_tum_copy`): 57 visible poses."""
    src = shared_data / "pivot_sksurgery" / "poses.tum"
    if not src.is_file():
        pytest.skip(f"real pivot recording {src} is absent")
    return shifted_tum_copy(src, tmp_path_factory.mktemp("sksurgery") / "poses.tum")


def random_rotation(rng):
    """A uniformly random rotation matrix (scipy only: independent of the code under test)."""
    from scipy.spatial.transform import Rotation
    return Rotation.from_quat(rng.normal(size=4)).as_matrix()


def random_transform(rng, scale=0.5):
    """A random rigid 4×4 transform, translation uniform in ±scale metres (numpy + scipy only)."""
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = rng.uniform(-scale, scale, 3)
    return T


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
