#!/usr/bin/env python3
"""Accuracy of the calibration methods on synthetic rigs with ground truth.

Hand-eye (X = T_hand_cam): our Chou–Kamel, Daniilidis and robust pipeline (AX = XB), our Shah
and refined AX = ZB, and OpenCV's calibrateHandEye (TSAI, PARK, HORAUD, ANDREFF, DANIILIDIS) and
calibrateRobotWorldHandEye (SHAH, LI), all on the same data. Each trial draws a new rig
(pipelines.calibration.hand_eye.synthetic_rig: a camera on a hand viewing a fixed target, tilt up
to 35°, random roll) and new noise on the eye poses (isotropic rotation σ_rot and translation σ_t,
the hand poses exact); outliers are eye poses corrupted by 5–30° and 20–100 mm. Figures: rotation
error (°) and translation error (mm) of X, median / 90th percentile over the trials; and our
robust pipeline's empirical RMS error beside the first-order prediction from its covariance
(sqrt of the mean trace of the rotation / translation block).

Pivot (tip offset): pivot_calibration's methods on simulated pivoting poses, tip error beside
the prediction from its covariance.

Prints Markdown. ``--quick`` runs a short version (10 trials, one noise level per table).
"""

import argparse
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from pipelines import geometry
from pipelines.calibration import hand_eye as he

NOISE_LEVELS = ((0.05, 0.1), (0.2, 0.5), (0.5, 1.0))          # (σ_rot °, σ_t mm)
OUTLIER_FRACTIONS = (0.0, 0.1, 0.2, 0.3)
OURS = {
    "ours chou-kamel": he.hand_eye_chou_kamel,
    "ours daniilidis": he.hand_eye_daniilidis,
    "ours robust": he.hand_eye_robust,
    "ours AX=ZB shah": he.robot_world_hand_eye_shah,
    "ours AX=ZB refined": he.robot_world_hand_eye,
}
OPENCV = {f"opencv {m.upper()}": (lambda H, E, m=m: he.opencv_hand_eye(H, E, m))
          for m in ("tsai", "park", "horaud", "andreff", "daniilidis")}
OPENCV.update({f"opencv {m.upper()} (AX=ZB)": (lambda H, E, m=m: he.opencv_robot_world_hand_eye(H, E, m))
               for m in ("shah", "li")})
METHODS = {**OURS, **OPENCV}


def hand_eye_trial(task):
    """One trial: errors per method [rotation °, translation mm], and for our robust pipeline the
    squared errors, the predicted variances (trace of each covariance block) and the NEES."""
    n_poses, sigma_rot_deg, sigma_t_mm, fraction, geometry_seed, noise_seed = task
    rig = he.synthetic_rig(n_poses, np.radians(sigma_rot_deg), sigma_t_mm * 1e-3, fraction, seed=geometry_seed,
                           noise_seed=noise_seed)
    errors, robust = {}, None
    for name, fn in METHODS.items():
        try:
            r = fn(rig.T_base_hand, rig.T_cam_target)
        except Exception:                                   # a failed solve counts as an infinite error
            errors[name] = (np.inf, np.inf)
            continue
        dt, dr = geometry.pose_error(r.X, rig.X)
        errors[name] = (np.degrees(dr), dt * 1e3)
        if name == "ours robust":
            d = geometry.pose_delta(r.X, rig.X)
            robust = (dr ** 2, dt ** 2, np.trace(r.covariance[3:, 3:]), np.trace(r.covariance[:3, :3]),
                      float(d @ np.linalg.solve(r.covariance, d)))
    return errors, robust


def run_hand_eye(pool, n_poses, trials, levels, fractions):
    """{(fraction, level): (errors {method: (trials, 2)}, predicted RMS (rot, trans), empirical RMS, NEES/6)}.
    The rig of trial k is the same at every level and fraction; the noise is drawn anew for each."""
    tasks = [(n_poses, *lv, f, 1000 + k, 5000 + 1000 * (4 * li + fi) + k)
             for fi, f in enumerate(fractions) for li, lv in enumerate(levels) for k in range(trials)]
    out = list(pool.map(hand_eye_trial, tasks, chunksize=4))
    results = {}
    for b, (f, lv) in enumerate((f, lv) for f in fractions for lv in levels):
        chunk = out[b * trials:(b + 1) * trials]
        errs = {m: np.array([c[0][m] for c in chunk]) for m in METHODS}
        rob = np.array([c[1] for c in chunk if c[1] is not None])
        results[f, lv] = (errs, np.sqrt(rob[:, 2:4].mean(0)), np.sqrt(rob[:, 0:2].mean(0)), rob[:, 4].mean() / 6)
    return results


def covariance_trial(task):
    sigma_rot_deg, sigma_t_mm, n_poses, noise_seed = task
    rig = he.synthetic_rig(n_poses, np.radians(sigma_rot_deg), sigma_t_mm * 1e-3, 0.0, seed=7, noise_seed=noise_seed)
    r = he.hand_eye_robust(rig.T_base_hand, rig.T_cam_target)
    return geometry.pose_delta(r.X, rig.X), r.covariance


def covariance_check(pool, n_poses, trials, levels):
    """{level: (RMS ratio rot, RMS ratio trans, NEES/6)} on one fixed rig over ``trials`` noise draws:
    empirical RMS error of X / sqrt(trace of the mean reported covariance block)."""
    out = {}
    for li, lv in enumerate(levels):
        res = list(pool.map(covariance_trial, [(*lv, n_poses, 90000 + 1000 * li + k) for k in range(trials)],
                            chunksize=8))
        d, C = np.array([o[0] for o in res]), np.array([o[1] for o in res])
        emp, rep = d.T @ d / len(d), C.mean(0)
        nees = np.mean([x @ np.linalg.solve(c, x) for x, c in zip(d, C)]) / 6
        out[lv] = (np.sqrt(np.trace(emp[3:, 3:]) / np.trace(rep[3:, 3:])),
                   np.sqrt(np.trace(emp[:3, :3]) / np.trace(rep[:3, :3])), nees)
    return out


def cell(a):
    med, p90 = np.median(a), np.percentile(a, 90)
    fmt = (lambda v: "fail" if not np.isfinite(v) else (f"{v:.3g}" if v < 100 else f"{v:.0f}"))
    return f"{fmt(med)} / {fmt(p90)}"


def score(med, lv):
    """Rotation and translation median errors in units of the noise, summed (to name a best method)."""
    return med[0] / lv[0] + med[1] / lv[1]


def hand_eye_section(pool, args):
    levels = NOISE_LEVELS[1:2] if args.quick else NOISE_LEVELS
    fractions = (0.0, 0.2) if args.quick else OUTLIER_FRACTIONS
    print(f"## Hand-eye: error of X = T_hand_cam, median / p90 over {args.trials} trials, "
          f"{args.poses} poses per rig\n")
    results = run_hand_eye(pool, args.poses, args.trials, levels, fractions)
    for f in fractions:
        print(f"### {f * 100:.0f} % outlier poses\n")
        print("| method | " + " | ".join(f"rot ° (σ {r}°, {t} mm) | trans mm (σ {r}°, {t} mm)"
                                        for r, t in levels) + " |")
        print("|---|" + "---:|" * (2 * len(levels)))
        for m in METHODS:
            cells = []
            for lv in levels:
                e = results[f, lv][0][m]
                cells += [cell(e[:, 0]), cell(e[:, 1])]
            print(f"| {m} | " + " | ".join(cells) + " |")
        print()

    cov_trials = 4 * args.trials
    cov = covariance_check(pool, args.poses, cov_trials, levels)
    print("### Robust pipeline: empirical error vs the first-order prediction from its covariance\n")
    print(f"Fixed rig (seed 7, {args.poses} poses), {cov_trials} noise draws per level: empirical RMS error of X "
          "over sqrt(trace) of the mean reported covariance block (1 = prediction right), and the mean NEES "
          "δᵀ C⁻¹ δ / 6 (δ = pose_delta(X, X_true)); 2σ sampling error of the NEES figure about "
          f"±{200 * np.sqrt(2 / (6 * cov_trials)):.0f} %, of an RMS ratio about "
          f"±{100 * np.sqrt(2 / (3 * cov_trials)):.0f} % or more.\n")
    print("| σ_rot ° | σ_t mm | rot RMS / predicted | trans RMS / predicted | NEES / 6 |")
    print("|---:|---:|---:|---:|---:|")
    for lv in levels:
        print(f"| {lv[0]} | {lv[1]} | {cov[lv][0]:.3f} | {cov[lv][1]:.3f} | {cov[lv][2]:.3f} |")
    print()
    print(f"Random rigs (the trials above): RMS error over all trials beside the prediction (sqrt of the mean "
          f"trace); a few poorly conditioned rigs dominate both, so the ratio is noisy at {args.trials} trials.\n")
    print("| outliers | σ_rot ° | σ_t mm | rot RMS ° | predicted ° | ratio | trans RMS mm | predicted mm | ratio "
          "| NEES/6 |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for f in fractions:
        for lv in levels:
            _, pred, emp, nees = results[f, lv]
            print(f"| {f * 100:.0f} % | {lv[0]} | {lv[1]} | {np.degrees(emp[0]):.4f} | {np.degrees(pred[0]):.4f} | "
                  f"{emp[0] / pred[0]:.3f} | {emp[1] * 1e3:.4f} | {pred[1] * 1e3:.4f} | {emp[1] / pred[1]:.3f} | "
                  f"{nees:.3f} |")
    print()

    print("### Targets\n")
    for lv in levels:
        errs = results[0.0, lv][0]
        med = {m: np.median(e, axis=0) for m, e in errs.items()}
        p90 = {m: np.percentile(e, 90, axis=0) for m, e in errs.items()}
        best_ours = min(OURS, key=lambda m: score(med[m], lv))
        cv_med = np.min([med[m] for m in OPENCV], axis=0)       # best OpenCV figure of each kind
        cv_p90 = np.min([p90[m] for m in OPENCV], axis=0)
        ok = bool(np.all(med[best_ours] <= cv_med))
        print(f"- σ {lv[0]}°, {lv[1]} mm, no outliers: best ours `{best_ours}` median {med[best_ours][0]:.4f}° / "
              f"{med[best_ours][1]:.4f} mm vs the best OpenCV median of each kind {cv_med[0]:.4f}° / "
              f"{cv_med[1]:.4f} mm: {'met' if ok else 'NOT met'}; p90 {p90[best_ours][0]:.4f}° / "
              f"{p90[best_ours][1]:.4f} mm vs {cv_p90[0]:.4f}° / {cv_p90[1]:.4f} mm "
              f"({'also' if np.all(p90[best_ours] <= cv_p90) else 'not'} ≤)")
        rr, rt, _ = cov[lv]
        within = abs(rr - 1) <= 0.10 and abs(rt - 1) <= 0.10
        print(f"  - robust error within 10 % of its first-order prediction (fixed rig): "
              f"{'met' if within else 'NOT met'} (ratios {rr:.3f} rot, {rt:.3f} trans)")
        if 0.2 in fractions:
            r = (np.median(results[0.2, lv][0]["ours robust"], axis=0)
                 / np.median(results[0.0, lv][0]["ours robust"], axis=0))
            print(f"  - 20 % outliers: robust median error {r[0]:.2f}× (rot), {r[1]:.2f}× (trans) its outlier-free "
                  f"error: {'met' if np.all(r <= 2) else 'NOT met'} (target ≤ 2×)")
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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="worker processes (default 2)")
    ap.add_argument("--trials", type=int, default=None, help="trials per configuration (default 50, quick 10)")
    ap.add_argument("--poses", type=int, default=20, help="poses per hand-eye rig (default 20)")
    ap.add_argument("--quick", action="store_true", help="short run: 10 trials, one noise level, 0 and 20 % outliers")
    args = ap.parse_args(argv)
    args.trials = args.trials or (10 if args.quick else 50)
    t0 = time.perf_counter()
    print(f"# Calibration accuracy (python {platform.python_version()}, numpy {np.__version__}"
          f"{', quick run' if args.quick else ''})\n")
    print("Synthetic rigs with ground truth; noise on the eye (camera) poses only, isotropic, in the "
          "geometry.perturb convention; a new rig and new noise per trial (fixed seeds).\n")
    with ProcessPoolExecutor(args.jobs) as pool:
        hand_eye_section(pool, args)
    pivot_section(args)
    print(f"_run time {time.perf_counter() - t0:.0f} s_")


if __name__ == "__main__":
    main()
