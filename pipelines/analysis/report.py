"""Report of a tracker-accuracy measurement: Markdown, JSON and a PNG, written atomically."""

import json
from pathlib import Path

import numpy as np

from ..io import atomic_write
from ..report import save_figure


def plot_tracker_accuracy(result, path):
    """Write a PNG of a :class:`TrackerAccuracyResult` and return its path.

    Top: displacement (mm) from the first segment mean along the main direction of travel
    against time, stationary segments shaded. Bottom: each step's error (µm) against the
    commanded step, with ±2 standard errors.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    r = result
    rel = r.positions_mm - r.segment_means_mm[0]
    travel = r.segment_means_mm[-1] - r.segment_means_mm[0]
    axis = travel / np.linalg.norm(travel) if np.linalg.norm(travel) > 0 else np.array([1.0, 0.0, 0.0])
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6.5), gridspec_kw={"height_ratios": [1.4, 1]})
    t0 = r.times[0]
    ax1.plot(r.times - t0, rel @ axis, lw=0.8, color="C0", label="along the travel direction")
    for k, (a, b) in enumerate(r.segment_times - t0):
        ax1.axvspan(a, b, color="C2", alpha=0.2, lw=0, label="stationary segments" if k == 0 else None)
    ax1.set(xlabel=f"time (s) from {t0:.3f} s", ylabel="displacement (mm)",
            title=f"stage steps: {r.n_steps} × {r.step_mm:g} mm commanded")
    ax1.legend(loc="upper left", fontsize=8)
    ax1.grid(alpha=0.3)
    k = np.arange(1, r.n_steps + 1)
    ax2.bar(k, r.step_errors_mm * 1e3, color="C0", yerr=2 * r.step_se_mm * 1e3, capsize=3)
    ax2.axhline(0, color="black", lw=0.8)
    ax2.set(xlabel="step", ylabel="measured − commanded (µm)",
            title=f"step {r.step_mean_mm:.4f} ± {r.step_std_mm:.4f} mm, worst error {r.worst_error_mm * 1e3:+.1f} µm "
                  f"(bars: ±2 s.e.)")
    ax2.set_xticks(k)
    ax2.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return save_figure(fig, path)


def tracker_accuracy_markdown(result, source=""):
    """The Markdown text of the report: summary figures, one row per step and per segment."""
    r = result
    lines = ["# Tracker accuracy: stage steps", ""]
    if source:
        lines.append(f"- source: `{source}`")
    lines += [f"- commanded step: {r.step_mm:g} mm; stationary segments: {len(r.segments)}; steps: {r.n_steps}",
              f"- measured step: {r.step_mean_mm:.4f} ± {r.step_std_mm:.4f} mm (mean ± std)",
              f"- worst step: {r.worst_step_mm:.4f} mm (error {r.worst_error_mm:+.4f} mm); "
              f"mean |error| {np.mean(np.abs(r.step_errors_mm)):.4f} mm",
              f"- jitter (RMS 3-D deviation from the segment mean): {r.jitter_rms_mm:.4f} mm",
              f"- hidden samples left out: {r.n_hidden}",
              "- settings: " + ", ".join(f"{k} = {v:g}" for k, v in r.settings.items()), "",
              "| step | measured (mm) | error (mm) | s.e. (mm) |", "|---:|---:|---:|---:|"]
    lines += [f"| {k + 1} | {r.steps_mm[k]:.4f} | {r.step_errors_mm[k]:+.4f} | {r.step_se_mm[k]:.4f} |"
              for k in range(r.n_steps)]
    lines += ["", "| segment | start (s) | end (s) | samples | jitter (mm) |", "|---:|---:|---:|---:|---:|"]
    t0 = r.times[0]
    lines += [f"| {k} | {a - t0:.2f} | {b - t0:.2f} | {r.segment_n[k]} | {r.jitter_mm[k]:.4f} |"
              for k, (a, b) in enumerate(r.segment_times)]
    lines += ["", f"Times from {t0:.6f} s. Plot: `tracker_accuracy.png`; all figures: `tracker_accuracy.json`.", ""]
    return "\n".join(lines)


def write_tracker_accuracy_report(result, out_dir, source=""):
    """Write ``tracker_accuracy.md``, ``tracker_accuracy.json`` and ``tracker_accuracy.png`` into
    ``out_dir`` (created if missing). Returns the three paths."""
    out = Path(out_dir)
    md = atomic_write(out / "tracker_accuracy.md", tracker_accuracy_markdown(result, source))
    doc = dict(result.to_dict(), source=str(source))
    js = atomic_write(out / "tracker_accuracy.json", json.dumps(doc, indent=2) + "\n")
    png = plot_tracker_accuracy(result, out / "tracker_accuracy.png")
    return md, js, png
