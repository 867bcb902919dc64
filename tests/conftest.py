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
