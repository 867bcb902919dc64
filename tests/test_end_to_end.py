"""End to end: ``ambfpp demo`` on the sample rig session, judged from the packaged HDF5.

The demo runs once (module fixture) on the sample session (generated on first use and cached
in datasets/.cache of a checkout, about 40 s; the demo itself about 40 s), through the public command line;
the assertions read what it wrote. The quick variant of the session is too short for the time
alignment (it exists for the generator's own tests). Targets (issue 7): the drill's labels within median 0.3 mm and 0.3° of the truth, its
mask IoU against masks rendered from the true poses ≥ 0.97.
"""

import json

import h5py
import numpy as np
import pytest
import yaml

from pipelines.samples.demo import TARGETS, load_generator, run_demo


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    ses = load_generator().ensure_sample_session(progress=False)
    out = tmp_path_factory.mktemp("demo") / "out"
    lines = []
    result = run_demo(out, session_dir=ses, echo=lines.append)
    return dict(result=result, out=out, session=ses, lines=lines)


def test_drill_labels_meet_the_accuracy_targets(demo):
    for cam in ("left", "right"):
        s = demo["result"]["figures"][(cam, "drill")]
        assert s["translation_median_mm"] <= TARGETS["translation_median_mm"], s
        assert s["rotation_median_deg"] <= TARGETS["rotation_median_deg"], s
        assert s["iou_median"] >= TARGETS["iou_median"], s
        assert np.isfinite(s["keypoint_median_mm"]) and s["keypoint_median_mm"] <= 1.0, s
    assert demo["result"]["targets_met"]


def test_packaged_poses_are_the_session_poses_and_near_the_truth(demo):
    """Read the HDF5 with h5py alone: the labels equal the session's TUM poses, and the true
    pose of every labelled frame is within a few mm (a gross chain error would fail here)."""
    from pipelines.io import read_tum
    work = demo["result"]["work"]
    with h5py.File(work / "train.h5", "r") as f:
        g = f["cameras/left/objects/drill"]
        present, T = g["present"][()], g["T_cam_obj"][()]
        times = f["cameras/left/time"][()]
        assert f.attrs["complete"] and json.loads(f.attrs["objects"]) == {"drill": 1, "phantom": 2}
    ses_pose = read_tum(work / "session" / "poses" / "left_drill.tum")
    np.testing.assert_allclose(T[present], ses_pose.T, atol=1e-9)
    truth = read_tum(demo["session"] / "ground_truth" / "drilling_left_drill.tum")
    idx = np.searchsorted(truth.times, times[present])
    np.testing.assert_allclose(truth.times[idx], times[present], atol=1e-6)
    assert np.abs(truth.T[idx, :3, 3] - T[present, :3, 3]).max() < 3e-3
    assert present.sum() >= 0.8 * len(present)             # hidden intervals drop only a few frames


def test_report_holds_every_stage_with_its_error_against_truth(demo):
    md = demo["result"]["report_md"].read_text()
    for title in ("stereo calibration", "hand-eye", "pivot calibration", "phantom registration",
                  "session build", "render, package, dataset verify", "end-to-end", "analyze chain"):
        assert title in md, title
    assert md.count("error vs ground truth") >= 8
    html = demo["result"]["report_html"].read_text()
    assert html.startswith("<!doctype html>") and html.count("<img") >= 4
    for img in (demo["out"] / "end_to_end.png", demo["out"] / "work" / "handeye" / "offset.png"):
        assert img.stat().st_size > 5000
    assert any(line.startswith("[") for line in demo["lines"])             # progress per stage
    summary = json.loads((demo["out"] / "summary.json").read_text())
    assert summary["targets_met"] and len(summary["stages"]) >= 12


def test_stage_results_are_close_to_the_ground_truth(demo):
    """Each calibration result against the truth, loosely (the report gives the figures)."""
    from pipelines.io import read_camera_yaml, read_transform_yaml
    gt = yaml.safe_load((demo["session"] / "ground_truth.yaml").read_text())
    work = demo["result"]["work"]
    K = read_camera_yaml(work / "calib" / "left.yaml").K
    assert np.abs(K[:2, :3] - np.array(gt["cameras"]["left"]["K"])[:2, :3]).max() < 0.01 * K[0, 0]
    X = read_transform_yaml(work / "calib" / "X_microscope_marker_left.yaml").matrix
    assert np.linalg.norm(X[:3, 3] - np.array(gt["X_microscope_marker_left"])[:3, 3]) < 1e-3
    off = yaml.safe_load((work / "handeye" / "offset.yaml").read_text())["offset_s"]
    assert abs(off - gt["offset_s"]) < 2e-3
    tip = read_transform_yaml(work / "calib" / "pointer_tip.yaml").matrix[:3, 3]
    assert np.linalg.norm(tip - np.array(gt["pointer_tip"])) < 0.5e-3
    T = read_transform_yaml(work / "registration" / "T_phantommarker_phantom.yaml").matrix
    assert np.linalg.norm(T[:3, 3] - np.array(gt["T_phantommarker_phantom"])[:3, 3]) < 1e-3
