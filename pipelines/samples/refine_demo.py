"""The demo's refinement stage (``ambfpp refine``, issue 17): the drilling session's drill poses
refined against its stereo frames, once as the chain gives them (prior: the chain's own
first-order covariance, from a chain YAML as ``analyze chain`` reads it) and once with added
chain noise of 0.3 mm / 0.2° per frame (prior: those σ), each judged against the ground truth.
The lead calls :func:`stage_refine` from :mod:`pipelines.samples.demo`."""

import os
from pathlib import Path

import numpy as np
import yaml

#: the chain noise added for the second run (per axis, per frame), as issue 17 asks
NOISE_MM, NOISE_DEG, NOISE_SEED = 0.3, 0.2, 17


def truth_stereo_session(sample, root, n_frames=14) -> Path:
    """A small stereo session from the sample session's drilling sequence (tests, benchmark): the
    first ``n_frames`` frames with the drill in view, deinterlaced (keep top, as the demo does),
    the true cameras, a stereo YAML from cv2.stereoRectify with the true T_left_right, and the true
    poses as the session's. Returns its session.yaml."""
    import csv
    import cv2
    from .. import geometry
    from ..camera.calibrate import stereo_doc_from_cameras
    from ..io import read_camera_yaml, read_tum, write_frames_csv
    from ..io.stereo_yaml import write_stereo_yaml
    from ..io.tum import poses_at_times
    from ..session import write_session_yaml
    from ..video.deinterlace import deinterlace
    sample, root = Path(sample), Path(root)
    gt = yaml.safe_load((sample / "ground_truth.yaml").read_text())
    with open(sample / "drilling" / "frames.csv") as fh:
        times = np.array([float(r["frame_time"]) for r in csv.DictReader(fh)])
    drill = read_tum(sample / "ground_truth" / "drilling_left_drill.tum")
    pick = np.flatnonzero(np.isfinite(poses_at_times(times, drill.times, drill.T, 1e-6)[:, 0, 0]))[:n_frames]
    for cam in ("left", "right"):
        (root / cam).mkdir(parents=True, exist_ok=True)
        files = []
        for j in pick:
            files.append(root / cam / f"{j:06d}.png")
            cv2.imwrite(str(files[-1]), deinterlace(cv2.imread(str(sample / "drilling" / cam / f"{j:06d}.png")), "top"))
        write_frames_csv(root / cam / "frames.csv", files, times[pick])
    L, R = (read_camera_yaml(sample / "ground_truth" / f"{c}.yaml") for c in ("left", "right"))
    T_rl = geometry.invert_transform(np.array(gt["T_left_right"], float))
    write_stereo_yaml(root / "stereo.yaml", stereo_doc_from_cameras(L, R, T_rl, alpha=0))
    doc = {"name": "sample_drilling_truth",
           "cameras": {c: {"camera": str(sample / "ground_truth" / f"{c}.yaml"), "frames": str(root / c / "frames.csv")}
                       for c in ("left", "right")},
           "stereo": str(root / "stereo.yaml"),
           "objects": {"drill": {"mesh": str(sample / "meshes" / "drill.stl"), "units": "mm", "id": 1},
                       "phantom": {"mesh": str(sample / "meshes" / "phantom.stl"), "units": "mm", "id": 2}},
           "poses": {c: {o: str(sample / "ground_truth" / f"drilling_{c}_{o}.tum") for o in ("drill", "phantom")}
                     for c in ("left", "right")}}
    return Path(write_session_yaml(root / "session.yaml", doc))


def write_drill_chain(ses, work, gt, path) -> Path:
    """A chain YAML for T_left_drill: the hand-eye X (inverted), the microscope marker (mean of its
    static samples, inverted), one drill marker sample, the CAD marker → mesh transform (exact);
    tracker σ from the ground truth's noise model (what a user reads off the tracker's data sheet)."""
    from .. import geometry
    from ..io import read_transform_yaml, read_tum
    noise = gt.get("tracker_noise", {})
    s_t = float(noise.get("translation_sigma_m_per_axis", 3e-5)) * 1e3
    s_r = float(np.degrees(noise.get("rotation_sigma_rad_per_axis", np.radians(0.015))))
    mic = read_tum(work / "tracker" / "drilling" / "Microscope.tum")
    drill = read_tum(work / "tracker" / "drilling" / "Drill.tum")
    cad = read_transform_yaml(ses / "cad" / "drill_marker_to_mesh.yaml")
    n = len(mic.T)                                     # read_tum keeps the visible samples only
    T_mic = geometry.mean_pose(mic.T)[0]
    doc = {"units": "m", "description": "T_left_drill: camera → drill mesh (issue-3 chain, for ambfpp refine)",
           "links": [
               {"name": "hand_eye_X", "file": os.path.relpath(work / "calib" / "X_microscope_marker_left.yaml",
                                                               path.parent), "inverse": True},
               {"name": "microscope_marker", "matrix": T_mic.tolist(), "inverse": True,
                "sigma_translation_mm": float(s_t / np.sqrt(n)), "sigma_rotation_deg": float(s_r / np.sqrt(n))},
               {"name": "drill_marker", "matrix": drill.T[len(drill.T) // 2].tolist(),
                "sigma_translation_mm": s_t, "sigma_rotation_deg": s_r},
               {"name": "cad_marker_to_mesh", "matrix": cad.matrix.tolist(),
                "sigma_translation_mm": 0.0, "sigma_rotation_deg": 0.0}]}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def median_stats(acc):
    """Median translation (mm), rotation (°), rotation without the symmetry axis (°), point
    displacement (mm; NaN without a point) and IoU over the frames and cameras of
    :func:`accuracy_vs_truth` results (NaN entries left out)."""
    def med(key):
        v = np.concatenate([a[key] for a in acc.values()])
        v = v[np.isfinite(v)]
        return float(np.median(v)) if v.size else float("nan")
    return {k: med(k) for k in ("translation_mm", "rotation_deg", "rotation_perp_deg", "point_mm", "iou")}


def stage_refine(run, ses, work, gt, session_yaml):
    """Demo stage: refine the drill (``ambfpp refine``) without and with added chain noise and
    compare both with the truth (rows: quantity, ours, error vs truth, predicted 1σ, reference).
    The rows go into the demo report."""
    from ..refine.refine_files import accuracy_vs_truth, add_chain_noise
    ses, work = Path(ses), Path(work)
    truth = {c: ses / "ground_truth" / f"drilling_{c}_drill.tum" for c in ("left", "right")}
    cams = {c: ses / "ground_truth" / f"{c}.yaml" for c in ("left", "right")}
    out = work / "refine"
    with run.stage("pose refinement against the frames (refine)") as st:
        chain = write_drill_chain(ses, work, gt, out / "chain_drill.yaml")
        text = run.cli(st, "refine", session_yaml, "--out", out / "chain_prior", "--objects", "drill", "--chain", chain,
                       "--no-progress")
        st.notes.append("Without added noise (prior: the chain's first-order covariance): " + text.strip().splitlines()[0])
        noisy = add_chain_noise(session_yaml, out / "noisy_session", "drill", NOISE_MM, NOISE_DEG, NOISE_SEED)
        text2 = run.cli(st, "refine", noisy, "--out", out / "noisy", "--objects", "drill", "--prior-sigma-mm",
                        str(NOISE_MM), "--prior-sigma-deg", str(NOISE_DEG), "--no-progress")
        st.notes.append(f"With {NOISE_MM} mm / {NOISE_DEG}° chain noise per frame (seed {NOISE_SEED}; prior: those σ): "
                        + text2.strip().splitlines()[0])
        st.notes.append(text2.strip().splitlines()[1])
        for label, before, after in (("chain", session_yaml, out / "chain_prior" / "session.yaml"),
                                     (f"chain + {NOISE_MM} mm / {NOISE_DEG}° noise", noisy, out / "noisy" / "session.yaml")):
            b = median_stats(accuracy_vs_truth(before, "drill", truth, cams))
            a = median_stats(accuracy_vs_truth(after, "drill", truth, cams))
            st.rows.append((f"{label}: drill translation (median, both cameras)", "refined",
                            f"{b['translation_mm']:.3f} → {a['translation_mm']:.3f} mm "
                            f"({100 * a['translation_mm'] / b['translation_mm']:.0f} %)", "", "≤ 50 % (issue 17, noisy)"))
            st.rows.append((f"{label}: drill rotation (median)", "refined",
                            f"{b['rotation_deg']:.3f} → {a['rotation_deg']:.3f}° "
                            f"({100 * a['rotation_deg'] / b['rotation_deg']:.0f} %)", "", "≤ 50 % (issue 17, noisy)"))
            st.rows.append((f"{label}: drill rotation without the axis of symmetry (median)", "refined",
                            f"{b['rotation_perp_deg']:.3f} → {a['rotation_perp_deg']:.3f}° "
                            f"({100 * a['rotation_perp_deg'] / b['rotation_perp_deg']:.0f} %)", "", ""))
            st.rows.append((f"{label}: drill mask IoU vs true masks (median)", "refined",
                            f"{b['iou']:.4f} → {a['iou']:.4f}", "", ""))
        st.images.append(os.path.relpath(out / "noisy" / "corrections.png", run.out))
        st.notes.append("The drill is a surface of revolution: its rotation about its own axis does not change the "
                        "silhouette, so per frame the prior alone holds it (the covariance shows it); the fusion of "
                        "each frame with its neighbours' quadratic fit (±4 frames) reduces that component of the chain "
                        "noise. Refinement uses the label renderer's masks and depth (one projection code) and both "
                        "stereo views at once.")
