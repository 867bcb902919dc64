"""The committed haptic → tracker sample is what its script makes, and behaves as designed."""

import subprocess
import sys

import numpy as np

from pipelines.io import read_point_pairs, read_transform_yaml
from pipelines.registration import evaluate_groups, expected_fre, register_affine, register_rigid

from conftest import REPO

from pipelines.samples.haptic_tracker import SAMPLE_DIR as DIR


def load_script():
    from pipelines.samples import haptic_tracker
    return haptic_tracker


def test_script_reproduces_committed_files(tmp_path):
    mod = load_script()
    mod.main(["--out", str(tmp_path)])
    new, old = read_point_pairs(tmp_path / "pairs.csv"), read_point_pairs(DIR / "pairs.csv")
    assert np.array_equal(new.src, old.src) and np.array_equal(new.dst, old.dst)
    assert list(new.group) == list(old.group)
    assert read_transform_yaml(tmp_path / "ground_truth.yaml").extra == read_transform_yaml(DIR / "ground_truth.yaml").extra


def test_the_sample_ships_inside_the_package_and_the_checkout_script_remakes_it(tmp_path):
    assert DIR == REPO / "pipelines" / "samples" / "data" / "haptic_tracker"
    p = subprocess.run([sys.executable, str(REPO / "datasets" / "haptic_tracker" / "make_haptic_tracker.py"),
                        "--out", str(tmp_path)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "pairs.csv").read_bytes() == (DIR / "pairs.csv").read_bytes()


def test_affine_recovers_ground_truth_to_the_noise_limit():
    pairs = read_point_pairs(DIR / "pairs.csv")
    truth = read_transform_yaml(DIR / "ground_truth.yaml")
    gen = truth.extra["generator"]
    assert len(pairs) == 68 * 6 and len(set(pairs.group)) == 68
    inliers = np.ones(len(pairs), bool)
    inliers[gen["outlier_rows"]] = False
    fle = np.sqrt(3 * (gen["sigma_haptic_mm_per_axis"] ** 2 + gen["sigma_tracker_mm_per_axis"] ** 2)) * 1e-3
    fit = register_affine(pairs.src[inliers], pairs.dst[inliers])
    # FRE on the clean points matches the prediction (1 − 12/3N)·FLE² within 5 %
    assert abs(fit.fre_rms / expected_fre(fle, inliers.sum(), "affine") - 1) < 0.05
    # the fitted map is close to the truth: RMS over the points, ~√(12/3N)·FLE ≈ 0.013 mm
    true_dst = pairs.src @ truth.matrix[:3, :3].T + truth.matrix[:3, 3]
    err = np.sqrt(np.mean(np.sum((fit.apply(pairs.src) - true_dst) ** 2, axis=1)))
    assert err < 3 * np.sqrt(12 / (3 * inliers.sum())) * fle
    # a rigid fit cannot absorb the Touch's ~1 % scale errors
    assert register_rigid(pairs.src, pairs.dst).fre_rms > 2 * register_affine(pairs.src, pairs.dst).fre_rms


def test_outlier_groups_stand_out():
    pairs = read_point_pairs(DIR / "pairs.csv")
    gen = read_transform_yaml(DIR / "ground_truth.yaml").extra["generator"]
    ev = evaluate_groups(pairs, "affine", "rmse", cv=True)
    worst = {ev.groups[i] for i in np.argsort(ev.errors)[-len(gen["outlier_groups"]):]}
    assert len(worst & set(gen["outlier_groups"])) >= 4
