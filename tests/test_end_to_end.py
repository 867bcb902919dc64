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


def test_the_point_cloud_route_meets_its_targets_with_the_demos_own_calibration(demo):
    """Issue 16 on the sample session, through the public commands and the demo's own stereo
    calibration and phantom registration: T_left_phantom from the stereo surface within 0.2 mm /
    0.1° of the truth, X from this route within 0.3 mm / 0.1°, both in the report beside the
    hand-eye X."""
    from pipelines.geometry import pose_error
    from pipelines.io import read_cloud, read_transform_yaml
    gt = yaml.safe_load((demo["session"] / "ground_truth.yaml").read_text())
    work = demo["result"]["work"]
    cloud = read_cloud(work / "surface" / "cloud.ply")
    assert len(cloud.points) > 50_000 and cloud.confidence is not None
    T = read_transform_yaml(work / "surface" / "T_left_phantom.yaml")
    dt, dr = pose_error(T.matrix, np.array(gt["sequences"]["surface"]["T_left_phantom"]))
    assert dt < 0.2e-3 and np.degrees(dr) < 0.1, (dt, np.degrees(dr))
    X = read_transform_yaml(work / "calib" / "X_from_phantom.yaml")
    dt, dr = pose_error(X.matrix, np.array(gt["X_microscope_marker_left"]))
    assert dt < 0.3e-3 and np.degrees(dr) < 0.1, (dt, np.degrees(dr))
    assert X.covariance is not None
    md = demo["result"]["report_md"].read_text()
    assert "X from the phantom translation" in md and "X from the hand-eye sweep translation" in md


def test_refinement_stage_improves_the_noisy_drill_and_keeps_the_clean_one(demo):
    """Issue 17's demo stage: with 0.3 mm / 0.2° chain noise the refined drill's median translation and
    rotation errors are at most half the unrefined ones (measured 32 %, 29 %) and its IoU rises; without
    added noise none of them is worse (measured 75 %, 97 %, IoU 0.977 → 0.997)."""
    from pipelines.samples.refine_demo import median_stats
    from pipelines.refine.refine_files import accuracy_vs_truth
    ses, work = demo["session"], demo["result"]["work"]
    truth = {c: ses / "ground_truth" / f"drilling_{c}_drill.tum" for c in ("left", "right")}
    cams = {c: ses / "ground_truth" / f"{c}.yaml" for c in ("left", "right")}
    for before, after, worse_ok in ((work / "session" / "session.yaml", work / "refine" / "chain_prior" / "session.yaml", 1.0),
                                    (work / "refine" / "noisy_session" / "session.yaml",
                                     work / "refine" / "noisy" / "session.yaml", 0.5)):
        b = median_stats(accuracy_vs_truth(before, "drill", truth, cams))
        a = median_stats(accuracy_vs_truth(after, "drill", truth, cams))
        assert a["translation_mm"] <= worse_ok * b["translation_mm"], (a, b)
        assert a["rotation_deg"] <= worse_ok * b["rotation_deg"], (a, b)
        assert a["iou"] >= b["iou"], (a, b)
