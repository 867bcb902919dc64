"""``ambfpp demo``: the sample haptic → tracker evaluation, with its error against ground truth."""

from pathlib import Path

import numpy as np

from .io import atomic_write, read_point_pairs, read_transform_yaml, write_transform_yaml
from .registration import evaluate_groups, register_points
from .report import write_group_report

SAMPLE_DIR = Path(__file__).resolve().parents[1] / "datasets" / "haptic_tracker"


def run_demo(out_dir, sample_dir=SAMPLE_DIR):
    """Evaluate affine and rigid haptic → tracker registration on the sample set.

    Writes ``out_dir/haptic_tracker/{affine,rigid}/`` reports (fit-on-all and leave-one-group-out),
    the fitted ``T_tracker_haptic_affine.yaml`` and ``summary.md``. Returns the summary text.
    The error against ground truth is the RMS over the sample's true points of
    ‖T_fit(p) − T_true(p)‖, which no noise enters.
    """
    out = Path(out_dir) / "haptic_tracker"
    pairs = read_point_pairs(sample_dir / "pairs.csv")
    truth = read_transform_yaml(sample_dir / "ground_truth.yaml")
    rows = ["| method | groups | fit-all median (mm) | CV median (mm) | CV mean (mm) | CV max (mm) "
            "| error vs truth, RMS (mm) |", "|---|---:|---:|---:|---:|---:|---:|"]
    for method in ("affine", "rigid"):
        evals = [evaluate_groups(pairs, method, "rmse", cv=False), evaluate_groups(pairs, method, "rmse", cv=True)]
        write_group_report(evals, out / method, source=sample_dir / "pairs.csv")
        fit = register_points(pairs.src, pairs.dst, method)
        if method == "affine":
            write_transform_yaml(out / "T_tracker_haptic_affine.yaml", fit.to_record("tracker", "haptic"))
        diff = fit.apply(pairs.src) - (pairs.src @ truth.matrix[:3, :3].T + truth.matrix[:3, 3])
        vs_truth = np.sqrt(np.mean(np.sum(diff ** 2, axis=1))) * 1e3
        a, c = evals[0].stats, evals[1].stats
        rows.append(f"| {method} | {a['n']} | {a['median']:.4f} | {c['median']:.4f} | {c['mean']:.4f} "
                    f"| {c['max']:.4f} | {vs_truth:.4f} |")
    text = "\n".join([
        "# AMBF++ demo: haptic (Touch) → tracker (OptiTrack) registration", "",
        f"Sample: `{sample_dir / 'pairs.csv'}` ({len(pairs)} points). Per-group error = RMS distance (mm).",
        "Reference evaluation (Cashbaugh–Kitts affine, 68 groups): mean 0.2031, median 0.1417 mm.", "",
        *rows, "",
        f"Reports: {out / 'affine' / 'stats.md'}, {out / 'rigid' / 'stats.md'}", ""])
    atomic_write(out / "summary.md", text)
    return text
