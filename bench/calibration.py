#!/usr/bin/env python3
"""Accuracy of the calibration methods on synthetic rigs with ground truth.

Hand-eye: every method (ours: the maximum-likelihood default, Tsai, Park, Chou–Kamel, Daniilidis,
Shah; OpenCV's calibrateHandEye TSAI, PARK, HORAUD, ANDREFF, DANIILIDIS and calibrateRobotWorldHandEye
SHAH, LI) on a synthetic robot + tracker rig built like the real one
(pipelines.calibration.hand_eye_synthetic.tracker_rig), beside the ML fit told the true noise
model; the ML fit with 20 % gross outliers; and every method on the real recording
../shared/data/handeye_lcsr_20230828 by the data README's marker residual, with run times.

Pivot (tip offset): pivot_calibration's methods on simulated pivoting poses, tip error beside
the prediction from its covariance; with 10 % outliers displaced 3 mm (300 poses, σ 0.1 mm), each
method's tip error against least squares on the true inliers; and the residuals over the inliers
and over all poses on the real recordings of ../shared/data.

Intrinsics: a synthetic narrow-field stereo microscope, the default choice of radial terms
against plain OpenCV's three.

Prints Markdown. ``--quick`` runs a short version (8 trials, one noise level).
"""

import argparse
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from pipelines import geometry
from pipelines.calibration import hand_eye as he
from pipelines.calibration.hand_eye_opencv import (CV_HAND_EYE, CV_ROBOT_WORLD, opencv_hand_eye,
                                                   opencv_robot_world_hand_eye)
from pipelines.calibration.hand_eye_synthetic import tracker_rig

LEVELS_DEG = (0.02, 0.05, 0.1)           # tracker rotation σ per axis; tracker translation σ 0.1 mm per axis
OURS = {
    "ours ml (default)": he.hand_eye_ml,
    "ours tsai": he.hand_eye_tsai,
    "ours park": he.hand_eye_park,
    "ours chou-kamel": he.hand_eye_chou_kamel,
    "ours daniilidis": he.hand_eye_daniilidis,
    "ours shah (AX=ZB)": he.robot_world_hand_eye_shah,
}
OPENCV = {f"opencv {m.upper()}": (lambda H, E, m=m: opencv_hand_eye(H, E, m)) for m in CV_HAND_EYE}
OPENCV.update({f"opencv {m.upper()} (AX=ZB)": (lambda H, E, m=m: opencv_robot_world_hand_eye(H, E, m))
               for m in CV_ROBOT_WORLD})
TOLD = "ml told the true noise"
WRONG = "ml in the wrong frame (T_marker_tracker)"
METHODS = {**OURS, **OPENCV}


def hand_eye_trial(task):
    """One long-lever trial: X errors per method [rotation °, translation mm], and the ML fit's
    (δ, covariance) for the NEES."""
    n_poses, sigma_rot_deg, geometry_seed, noise_seed = task
    rig = tracker_rig(n_poses, 0.1e-3, np.radians(sigma_rot_deg), seed=geometry_seed, noise_seed=noise_seed)
    H, E = rig.T_base_hand, rig.T_cam_target
    fns = {**METHODS, TOLD: lambda H, E: he.hand_eye_ml(H, E, measured="target_cam", noise=rig.noise_cov),
           WRONG: lambda H, E: he.hand_eye_ml(H, E, measured="cam_target")}
    errors, ml = {}, None
    for name, fn in fns.items():
        try:
            r = fn(H, E)
        except Exception:                                   # a failed solve counts as an infinite error
            errors[name] = (np.inf, np.inf)
            continue
        dt, dr = geometry.pose_error(r.X, rig.X)
        errors[name] = (np.degrees(dr), dt * 1e3)
        if name == "ours ml (default)":
            ml = (geometry.pose_delta(r.X, rig.X), r.covariance, r.measured)
    return errors, ml


def cell(a):
    med, p90 = np.median(a), np.percentile(a, 90)
    fmt = (lambda v: "fail" if not np.isfinite(v) else (f"{v:.3g}" if v < 100 else f"{v:.0f}"))
    return f"{fmt(med)} / {fmt(p90)}"


def rms(a):
    return np.sqrt(np.mean(np.square(a), axis=0))


def hand_eye_section(pool, args):
    levels = LEVELS_DEG[1:2] if args.quick else LEVELS_DEG
    print(f"## Hand-eye on a long-lever robot + tracker rig: error of X = T_EE_marker, {args.trials} trials, "
          f"{args.poses} poses per rig\n")
    print("`tracker_rig`: a marker 8–12 cm from the end effector, seen from 1.0–1.4 m; the end effector moves "
          "±5 cm and rotates up to 25°, 20° and 2° (one axis barely); noise per axis on the tracker's "
          "T_tracker_marker (0.1 mm and σ_rot, tracker frame) and on the robot (0.05 mm, 0.01°). A new rig and new "
          "noise per trial (fixed seeds). Cells: median / p90 of the rotation (°) and translation (mm) error.\n")
    tasks = [(args.poses, lv, 1000 + k, 5000 + 1000 * li + k) for li, lv in enumerate(levels) for k in range(args.trials)]
    out = list(pool.map(hand_eye_trial, tasks, chunksize=2))
    names = [*METHODS, TOLD, WRONG]
    print("| method | " + " | ".join(f"rot ° (σ_rot {lv}°) | trans mm (σ_rot {lv}°)" for lv in levels) + " |")
    print("|---|" + "---:|" * (2 * len(levels)))
    errs = {}
    for li, lv in enumerate(levels):
        chunk = out[li * args.trials:(li + 1) * args.trials]
        errs[lv] = {m: np.array([c[0][m] for c in chunk]) for m in names}
        errs[lv]["_ml"] = [c[1] for c in chunk]
    for m in names:
        print(f"| {m} | " + " | ".join(f"{cell(errs[lv][m][:, 0])} | {cell(errs[lv][m][:, 1])}" for lv in levels) + " |")
    print("\n### Targets (RMS error over the trials)\n")
    for lv in levels:
        e = errs[lv]
        ml, told = rms(e["ours ml (default)"]), rms(e[TOLD])
        best = {k: min(OPENCV, key=lambda m: rms(e[m])[k]) for k in (0, 1)}
        cv = np.array([rms(e[best[0]])[0], rms(e[best[1]])[1]])
        d = np.array([x[0] for x in e["_ml"] if x is not None])
        C = np.array([x[1] for x in e["_ml"] if x is not None])
        nees = np.mean([x @ np.linalg.solve(c, x) for x, c in zip(d, C)]) / 6
        frames = sum(x[2] == "target_cam" for x in e["_ml"] if x is not None)
        print(f"- σ_rot {lv}°: ml {ml[0]:.5f}° / {ml[1]:.4f} mm; best OpenCV {cv[0]:.5f}° ({best[0]}) / {cv[1]:.4f} mm "
              f"({best[1]}): {'met' if np.all(ml <= cv) else 'NOT met'} (ratio {ml[0] / cv[0]:.3f}, "
              f"{ml[1] / cv[1]:.3f}); told the true noise {told[0]:.5f}° / {told[1]:.4f} mm: within 10 % "
              f"{'met' if np.all(ml <= 1.1 * told) else 'NOT met'} (ratio {ml[0] / told[0]:.3f}, {ml[1] / told[1]:.3f}); "
              f"NEES/6 {nees:.3f} (the robot noise is not in the model); frame T_tracker_marker chosen in "
              f"{frames} of {len(d)} trials")
    print()
    hand_eye_outliers(args)
    hand_eye_real()


def hand_eye_outliers(args):
    """The ML fit with 20 % gross outliers (5–30°, 20–100 mm) against the outlier-free fit."""
    trials = max(args.trials // 2, 4)
    rows = {"huber": [], "cauchy": []}
    for k in range(trials):
        a = tracker_rig(args.poses, seed=3000 + k, noise_seed=4000 + k)
        b = tracker_rig(args.poses, outlier_fraction=0.2, seed=3000 + k, noise_seed=4000 + k)
        for loss in rows:
            ra, rb = (he.hand_eye_ml(r.T_base_hand, r.T_cam_target, loss=loss) for r in (a, b))
            ea, eb = (np.array(geometry.pose_error(r.X, rig.X)) for r, rig in ((ra, a), (rb, b)))
            caught = len(set(rb.downweighted) & set(np.flatnonzero(b.outliers))) / b.outliers.sum()
            rows[loss].append((*ea, *eb, caught, len(set(rb.downweighted) - set(np.flatnonzero(b.outliers)))))
    print(f"## Hand-eye with 20 % outlier poses (tracker rig, σ_rot 0.05°, {trials} trials)\n")
    print("| loss | RMS error clean rot ° / trans mm | with outliers | ratio | outliers down-weighted | clean poses "
          "down-weighted |")
    print("|---|---:|---:|---:|---:|---:|")
    for loss, r in rows.items():
        r = np.array(r)
        c, o = rms(r[:, :2]), rms(r[:, 2:4])
        print(f"| {loss} | {np.degrees(c[1]):.4f} / {c[0] * 1e3:.4f} | {np.degrees(o[1]):.4f} / {o[0] * 1e3:.4f} | "
              f"{o[1] / c[1]:.2f} / {o[0] / c[0]:.2f} | {100 * r[:, 4].mean():.0f} % | {r[:, 5].mean():.1f} per rig |")
    print()


def marker_residual(A, M, X):
    """The data README's marker residual (mm) and rotation RMS (°): Z̄ = mean of A_i X M_i⁻¹, predicted
    T_tracker_marker_i = Z̄⁻¹ A_i X."""
    Zbar = he.fit_z(A, geometry.invert_transform(M), X)
    pred = geometry.invert_transform(Zbar) @ A @ X
    d = np.linalg.norm(pred[:, :3, 3] - M[:, :3, 3], axis=1)
    ang = geometry.rotation_angle(pred[:, :3, :3] @ np.swapaxes(M[:, :3, :3], 1, 2))
    return 1e3 * np.sqrt(np.mean(d ** 2)), np.degrees(np.sqrt(np.mean(ang ** 2)))


def hand_eye_real():
    """Every method on ../shared/data/handeye_lcsr_20230828 by the marker residual, with run times; the
    default's run time on 1001 pairs (the recording twice)."""
    from pathlib import Path

    from pipelines.io import read_tum
    d = Path(__file__).resolve().parents[2] / "shared" / "data" / "handeye_lcsr_20230828"
    if not d.is_dir():
        print(f"## Hand-eye on a real recording\n\n({d} not found)\n")
        return
    A, M = read_tum(d / "hand.tum").T, read_tum(d / "tracker_marker.tum").T
    E = geometry.invert_transform(M)
    print(f"## Hand-eye on a real robot + Atracsys recording (handeye_lcsr_20230828, {len(A)} pairs)\n")
    print("Marker residual as the data README defines it (Z̄ = mean of A_i X T_tracker_marker_i⁻¹; RMS over all pairs "
          "of the predicted against the measured marker position).\n")
    print("| method | marker residual mm | rotation RMS ° | s |")
    print("|---|---:|---:|---:|")
    figs = {}
    for name, fn in METHODS.items():
        t0 = time.perf_counter()
        r = fn(A, E)
        s = time.perf_counter() - t0
        figs[name] = marker_residual(A, M, r.X)
        print(f"| {name} | {figs[name][0]:.4f} | {figs[name][1]:.4f} | {s:.2f} |")
    best = min(OPENCV, key=lambda m: figs[m][0])
    ours = figs["ours ml (default)"][0]
    A2, E2 = np.concatenate([A, A]), np.concatenate([E, E])
    t0 = time.perf_counter()
    he.hand_eye_ml(A2, E2)
    t2 = time.perf_counter() - t0
    print(f"\n- default {ours:.4f} mm vs best OpenCV {figs[best][0]:.4f} mm ({best}): "
          f"{100 * (1 - ours / figs[best][0]):+.1f} %; target ≤ 1.92 mm: {'met' if ours <= 1.92 else 'NOT met'}")
    print(f"- default on 1002 pairs (the recording twice): {t2:.2f} s (target ≤ 5 s)")
    check = he.check_input_orientation(A, M)
    (t0, r0), (t1, r1) = check.figures["as given"], check.figures["eye poses inverted"]
    print(f"- T_tracker_marker given as recorded (without --invert-eye): named "
          f"{'yes' if check.message and '--invert-eye' in check.message else 'NO'}; median residual {t0:.2f} mm / "
          f"{r0:.3f}° as given, {t1:.2f} mm / {r1:.3f}° inverted\n")


# --------------------------------------------------------------------------- intrinsics
def narrow_field_section(args):
    """Stereo calibration of a synthetic narrow-field microscope (fx 2400 px, 24.5 mm baseline, true
    k3 = 0, 15 views): the default automatic choice of radial terms against plain OpenCV's three."""
    from pipelines.camera import synthetic as sy
    from pipelines.camera.calibrate import CalibrationOptions, calibrate_stereo
    seeds = (1,) if args.quick else (0, 1, 2, 3, 4)
    print(f"## Intrinsics of a narrow-field stereo microscope (synthetic, 15 views, seeds {', '.join(map(str, seeds))})\n")
    print("fx 2400 px, 1280×1024, baseline 24.5 mm, true k3 = 0; default options (radial terms chosen by held-out "
          "views) against `--k-coefficients 3` (plain OpenCV). Principal-point error in units of its reported σ.\n")
    print("| seed | options | radial terms L / R | fx error L / R % | baseline error % | worst cx, cy error px "
          "| worst error / σ | k3 L / R | s |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    for seed in seeds:
        case = sy.narrow_field_microscope(seed=seed)
        for label, opts in (("default", CalibrationOptions()), ("3 terms", CalibrationOptions(k_coefficients=3))):
            t0 = time.perf_counter()
            res = calibrate_stereo(case.left, case.right, case.board, opts, progress=False)
            sec = time.perf_counter() - t0
            e = sy.stereo_calibration_errors(res, case.rig)
            L, R = e["left"], e["right"]
            pp = np.abs([*L["pp_error_px"], *R["pp_error_px"]])
            z = pp / np.array([*L["pp_sigma_px"], *R["pp_sigma_px"]])
            print(f"| {seed} | {label} | {L['k_coefficients']} / {R['k_coefficients']} | {L['fx_error_pct']:+.3f} / "
                  f"{R['fx_error_pct']:+.3f} | {e['baseline_error_pct']:+.3f} | {pp.max():.2f} | {z.max():.2f} | "
                  f"{L['k3']:+.2f} / {R['k3']:+.2f} | {sec:.1f} |")
    print("\nTargets (issue 11): fx within 0.05 %, baseline within 0.1 %, each principal-point error within 2σ and "
          "under 2 px, |k3| ≤ 1.\n")
    stereo_real_section()


def stereo_real_section():
    """OpenCV's 13 sample stereo pairs (../shared/data/stereo_opencv, square = 1): plain OpenCV's settings
    (11 px corner window, three radial terms) against the defaults."""
    from pathlib import Path

    from pipelines.camera.board import Board
    from pipelines.camera.calibrate import CalibrationOptions, calibrate_stereo
    d = Path(__file__).resolve().parents[2] / "shared" / "data" / "stereo_opencv"
    if not d.is_dir():
        print(f"## Stereo calibration on OpenCV's sample pairs\n\n({d} not found)\n")
        return
    print("## Stereo calibration on OpenCV's sample pairs (13 pairs, 640×480, square = 1)\n")
    print("| settings | radial terms L / R | left RMS px | right RMS px | stereo RMS px | baseline | rectified \\|Δy\\| px "
          "mean ± sd | σ cx L / R px |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    runs = (("plain OpenCV: 11 px window, 3 radial terms", Board("chessboard", 9, 6, 1.0, subpix_window=11),
             CalibrationOptions(k_coefficients=3)),
            ("11 px window, `--reject-k 2`, 3 radial terms", Board("chessboard", 9, 6, 1.0, subpix_window=11),
             CalibrationOptions(k_coefficients=3, reject_k=2.0)),
            ("default (window from the corner spacing, radial terms chosen)", Board("chessboard", 9, 6, 1.0),
             CalibrationOptions()))
    for label, board, opts in runs:
        r = calibrate_stereo(d / "left", d / "right", board, opts, progress=False)
        dy = np.abs(r.stereo.rectified_dy_px)
        print(f"| {label} | {r.left.k_coefficients} / {r.right.k_coefficients} | {r.left.rms:.4f} | {r.right.rms:.4f} | "
              f"{r.stereo.rms:.4f} | {r.stereo.baseline:.4f} | {dy.mean():.4f} ± {dy.std():.4f} | "
              f"{r.left.principal_point_sigma[0]:.3f} / {r.right.principal_point_sigma[0]:.3f} |")
    print()


# --------------------------------------------------------------------------- pivot
def pivot_section(args):
    try:
        from pipelines.calibration.pivot import METHODS as PIVOT_METHODS, pivot_calibration
    except ImportError as e:
        print(f"## Pivot\n\n(pivot calibration not available: {e})\n")
        return
    trials = args.trials
    sigma_mm = (0.05, 0.25) if not args.quick else (0.25,)
    print(f"## Pivot: tip offset error (mm), {trials} trials, 40 poses pivoting ±25°, "
          f"isotropic marker noise σ on the tool position\n")
    print("| σ mm | method | tip error median / p90 mm | RMS mm | predicted RMS mm | ratio |")
    print("|---:|---|---:|---:|---:|---:|")
    for s in sigma_mm:
        for method in PIVOT_METHODS:
            errs, pred = [], []
            for k in range(trials):
                rng = np.random.default_rng(9000 + k)
                tip, pivot = np.array([0.01, -0.005, 0.15]), np.array([0.1, 0.2, 1.0])
                R = geometry.so3_exp(rng.uniform(-1, 1, (40, 3)) * np.radians([25, 25, 90]))
                t = pivot - np.einsum("nij,j->ni", R, tip) + rng.normal(0, s * 1e-3, (40, 3))
                res = pivot_calibration(geometry.make_transform(R, t), method=method)
                errs.append(np.linalg.norm(res.tip_offset - tip))
                pred.append(np.trace(res.tip_covariance))
            e = np.array(errs) * 1e3
            rms, p = np.sqrt(np.mean(e ** 2)), np.sqrt(np.mean(pred)) * 1e3
            print(f"| {s} | {method} | {cell(e)} | {rms:.4f} | {p:.4f} | {rms / p:.3f} |")
    print()
    pivot_outlier_section(args, pivot_calibration)
    pivot_real_section(pivot_calibration)


def pivot_outlier_case(seed, n=300, sigma_mm=0.1, fraction=0.1, displacement_mm=3.0):
    """Pivoting poses (±25°, ±25°, ±90°) with σ per axis on the tool position; a fraction displaced by
    ``displacement_mm`` in a random direction. Returns (T, true tip, clean mask)."""
    rng = np.random.default_rng(seed)
    tip, pivot = np.array([0.01, -0.005, 0.15]), np.array([0.1, 0.2, 1.0])
    R = geometry.so3_exp(rng.uniform(-1, 1, (n, 3)) * np.radians([25, 25, 90]))
    t = pivot - np.einsum("nij,j->ni", R, tip) + rng.normal(0, sigma_mm * 1e-3, (n, 3))
    bad = rng.choice(n, int(round(fraction * n)), replace=False)
    u = rng.normal(size=(len(bad), 3))
    t[bad] += displacement_mm * 1e-3 * u / np.linalg.norm(u, axis=1, keepdims=True)
    clean = np.ones(n, bool)
    clean[bad] = False
    return geometry.make_transform(R, t), tip, clean


def pivot_outlier_section(args, pivot_calibration):
    """Tip error with 10 % outliers displaced 3 mm (300 poses, σ 0.1 mm per axis) against least squares on
    the true inliers; and the fraction of clean poses each method keeps."""
    trials = args.trials
    runs = {"robust (default, no threshold)": dict(method="robust"), "ransac (default 4 mm)": dict(method="ransac"),
            "ransac 1 mm": dict(method="ransac", threshold_mm=1.0), "algebraic (all poses)": dict(method="algebraic")}
    errs = {name: [] for name in [*runs, "least squares on the true inliers"]}
    kept, rejected = {name: [] for name in runs}, {name: [] for name in runs}
    for k in range(trials):
        T, tip, clean = pivot_outlier_case(9500 + k)
        for name, kw in runs.items():
            res = pivot_calibration(T, **kw)
            errs[name].append(np.linalg.norm(res.tip_offset - tip))
            kept[name].append(res.inliers[clean].mean())
            rejected[name].append(1 - res.inliers[~clean].mean())
        errs["least squares on the true inliers"].append(
            np.linalg.norm(pivot_calibration(T[clean], "algebraic").tip_offset - tip))
    ref = np.sqrt(np.mean(np.square(errs["least squares on the true inliers"])))
    print(f"## Pivot with outliers: 300 poses (±25°, ±25°, ±90°), σ 0.1 mm per axis, 10 % of them displaced "
          f"3 mm, {trials} trials\n")
    print("| method | tip error median / p90 mm | RMS mm | RMS / inlier-only LSQ | clean poses kept | outliers "
          "rejected |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, e in errs.items():
        e = np.array(e)
        rms = np.sqrt(np.mean(e ** 2))
        extra = (f"{100 * np.mean(kept[name]):.1f} % | {100 * np.mean(rejected[name]):.1f} %" if name in runs
                 else "— | —")
        print(f"| {name} | {cell(e * 1e3)} | {rms * 1e3:.4f} | {rms / ref:.3f} | {extra} |")
    robust, lsq = np.array(errs["robust (default, no threshold)"]), np.array(errs["least squares on the true inliers"])
    r = np.sqrt(np.mean(robust ** 2)) / ref
    print(f"\n- target: default tip error ≤ 1.5× the inlier-only least squares: {'met' if r <= 1.5 else 'NOT met'} "
          f"(RMS ratio {r:.3f}; per trial: median {np.median(robust / lsq):.2f}×, worst {np.max(robust / lsq):.2f}×, "
          f"{np.mean(robust / lsq <= 1.5) * 100:.0f} % of trials ≤ 1.5×)\n")


def _read_all_pivot_poses(path, read_pivot_poses):
    """The poses of a pivot TUM, all of them: pivot_sksurgery is stamped t = index × 0.01 s from
    0, and a stamp of 0 means "not visible" (pipelines.io.tum), so its stamps are moved to start
    at 1 s (as the LCSR recordings are stamped) before reading; the scikit-surgery figures are
    for all 57 poses."""
    import tempfile
    from pathlib import Path
    lines = Path(path).read_text().splitlines()
    if not any(ln.split()[:1] == ["0.000000"] for ln in lines if not ln.startswith("#")):
        return read_pivot_poses(path).T
    with tempfile.TemporaryDirectory() as d:
        out = [ln if ln.startswith("#") or not ln.split() else
               " ".join([f"{float(ln.split()[0]) + 1.0:.6f}"] + ln.split()[1:]) for ln in lines]
        (Path(d) / "poses.tum").write_text("\n".join(out) + "\n")
        return read_pivot_poses(Path(d) / "poses.tum").T


def pivot_real_section(pivot_calibration):
    """The real recordings of ../shared/data: residuals over the inliers and over all poses (mm)."""
    from pathlib import Path

    from pipelines.calibration.pivot import read_pivot_poses
    data = Path(__file__).resolve().parents[2] / "shared" / "data"
    files = {"pivot_sksurgery (57 poses)": data / "pivot_sksurgery" / "poses.tum",
             "pivot_lcsr_20230824 (1001 poses)": data / "pivot_lcsr_20230824" / "pivot.tum"}
    files = {k: v for k, v in files.items() if v.is_file()}
    if not files:
        print(f"## Pivot on real recordings\n\n(none found under {data})\n")
        return
    print("## Pivot on real recordings: residual RMS per coordinate (mm) over the inliers and over all poses\n")
    print("| recording | method | inliers | RMS/coord inliers | RMS/coord all poses | max distance inliers "
          "| threshold mm | ms |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for name, path in files.items():
        T = _read_all_pivot_poses(path, read_pivot_poses)
        for label, kw in (("robust (default)", {}), ("ransac 4 mm", dict(method="ransac")),
                          ("ransac 1 mm", dict(method="ransac", threshold_mm=1.0)),
                          ("algebraic", dict(method="algebraic"))):
            t0 = time.perf_counter()
            res = pivot_calibration(T, **kw)
            ms = (time.perf_counter() - t0) * 1e3
            thr = res.settings.get("threshold_m")
            print(f"| {name} | {label} | {res.n_inliers} / {res.n_poses} | {res.rms_coord_inliers * 1e3:.4f} | "
                  f"{res.rms_coord_all * 1e3:.4f} | {res.max_distance_inliers * 1e3:.3f} | "
                  f"{'—' if thr is None else f'{thr * 1e3:.3f}'} | {ms:.1f} |")
    print("\nReferences (data README): scikit-surgerycalibration RANSAC 1.0903 mm over 46 of 57 poses; least "
          "squares on the Atracsys recording 0.2203 mm.\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="worker processes (default 2)")
    ap.add_argument("--trials", type=int, default=None, help="trials per configuration (default 50, quick 10)")
    ap.add_argument("--poses", type=int, default=150, help="poses per hand-eye rig (default 150)")
    ap.add_argument("--quick", action="store_true", help="short run: 8 trials, one noise level")
    args = ap.parse_args(argv)
    args.trials = args.trials or (8 if args.quick else 30)
    t0 = time.perf_counter()
    print(f"# Calibration accuracy (python {platform.python_version()}, numpy {np.__version__}"
          f"{', quick run' if args.quick else ''})\n")
    with ProcessPoolExecutor(args.jobs) as pool:
        hand_eye_section(pool, args)
    pivot_section(args)
    narrow_field_section(args)
    print(f"_run time {time.perf_counter() - t0:.0f} s_")


if __name__ == "__main__":
    main()
