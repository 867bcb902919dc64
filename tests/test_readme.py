"""The README's library example runs as written, on real recordings and a synthetic point set."""

import shutil

import numpy as np

from conftest import REPO, random_transform


def readme_block(heading):
    """The first ```python block after a README heading."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    rest = text[text.index(heading):]
    start = rest.index("```python\n") + len("```python\n")
    return rest[start:rest.index("```", start)]


def test_library_example_runs(tmp_path, shared_data, sksurgery_tum, monkeypatch):
    from pipelines import geometry as g
    from pipelines.io import PointPairs, read_transform_yaml, write_point_pairs
    rng = np.random.default_rng(4)
    T = random_transform(rng, 0.3)
    src = rng.uniform(-0.05, 0.05, (30, 3))
    write_point_pairs(tmp_path / "pairs.csv", PointPairs(src=src, dst=g.transform_points(T, src)))
    shutil.copy(sksurgery_tum, tmp_path / "tool.tum")       # stamps from 1 s: see conftest.shifted_tum_copy
    for name in ("hand.tum", "tracker_marker.tum"):
        shutil.copy(shared_data / "handeye_lcsr_20230828" / name, tmp_path / name)
    monkeypatch.chdir(tmp_path)
    env = {}
    exec(compile(readme_block("## Library"), "README.md (Library)", "exec"), env)
    assert np.abs(read_transform_yaml(tmp_path / "T.yaml").matrix - T).max() < 1e-9
    assert env["tip"].method == "robust" and env["tip"].rms_coord_inliers <= 1.09e-3
    assert env["X"].measured == "target_cam" and env["X"].translation_rms_mm < 1.92
