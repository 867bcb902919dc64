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
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    from pipelines.geometry import quat_to_matrix
    return quat_to_matrix(q)


def random_transform(rng, scale=0.5):
    from pipelines.geometry import make_transform
    return make_transform(random_rotation(rng), rng.uniform(-scale, scale, 3))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
