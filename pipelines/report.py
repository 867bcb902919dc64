"""Human-facing output: summary statistics, Markdown tables and plots (matplotlib, Agg).

Every file is written through a temporary file and renamed into place.
"""

import csv
import io as _io
import json
from pathlib import Path

import numpy as np

from .io import atomic_write

#: rows of the statistics table, in order
STAT_ROWS = ("n", "mean", "median", "std", "variance", "min", "max", "range", "q1", "q3", "iqr")


def describe(values):
    """Summary statistics of a 1-D sample: n, mean, median, std and variance (sample, n − 1),
    min, max, range, q1, q3 (linear interpolation between order statistics, numpy's default)
    and iqr = q3 − q1. With a single value std and variance are 0."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise ValueError("describe: no values")
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    var = float(np.var(v, ddof=1)) if v.size > 1 else 0.0
    return {"n": int(v.size), "mean": float(v.mean()), "median": float(med), "std": float(np.sqrt(var)),
            "variance": var, "min": float(v.min()), "max": float(v.max()), "range": float(v.max() - v.min()),
            "q1": float(q1), "q3": float(q3), "iqr": float(q3 - q1)}


def stats_markdown(columns, unit):
    """A Markdown table of :func:`describe` results, one column per entry of ``columns``
    (name → stats). The variance row is in the squared unit when ``unit`` is a length."""
    names = list(columns)
    lines = ["| statistic | " + " | ".join(f"{n} ({unit})" for n in names) + " |",
             "|---|" + "---:|" * len(names)]
    for k in STAT_ROWS:
        label = f"variance ({unit}²)" if k == "variance" and unit == "mm" else k
        cells = [str(columns[n][k]) if k == "n" else f"{columns[n][k]:.6f}" for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def figure_png(fig, dpi=120):
    """PNG bytes of a matplotlib figure; a pyplot figure is closed afterwards."""
    import matplotlib.pyplot as plt
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def save_figure(fig, path, dpi=120):
    """Write a matplotlib figure as PNG through a temporary file and a rename; returns the path."""
    return atomic_write(path, figure_png(fig, dpi))


def plot_group_errors(series, labels, unit, out_dir, title="per-group error"):
    """Write ``line.png`` (error over groups), ``box.png`` and ``hist.png`` into ``out_dir``.

    series: name → (G,) errors, one figure per group; labels: the G group names.
    Returns the three paths.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = Path(out_dir)
    ylabel = f"error ({unit})"
    x = np.arange(len(labels))

    fig, ax = plt.subplots(figsize=(8, 3.5))
    for i, (name, e) in enumerate(series.items()):
        ax.plot(x, e, marker="o", ms=3, lw=1, color=f"C{i}",
                label=f"{name}: mean {np.mean(e):.3f}, median {np.median(e):.3f}")
        ax.axhline(np.median(e), color=f"C{i}", ls=":", lw=1)
    step = max(1, len(labels) // 17)
    ax.set_xticks(x[::step], [str(v) for v in labels[::step]], rotation=45)
    ax.set(xlabel="group", ylabel=ylabel, title=title)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    paths = [save_figure(fig, out / "line.png")]

    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(series), 4))
    ax.boxplot(list(series.values()), showmeans=True)
    ax.set_xticks(np.arange(1, len(series) + 1), list(series))
    ax.set(ylabel=ylabel, title=title)
    ax.grid(alpha=0.3, axis="y")
    paths.append(save_figure(fig, out / "box.png"))

    fig, ax = plt.subplots(figsize=(5, 3.5))
    allv = np.concatenate([np.asarray(e) for e in series.values()])
    bins = np.histogram_bin_edges(allv, bins=min(30, max(5, len(labels) // 3)))
    for name, e in series.items():
        ax.hist(e, bins=bins, alpha=0.6 if len(series) > 1 else 1.0, edgecolor="black", lw=0.5, label=name)
    ax.set(xlabel=ylabel, ylabel="groups", title=title)
    if len(series) > 1:
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    paths.append(save_figure(fig, out / "hist.png"))
    return paths


def write_group_report(evaluations, out_dir, source=""):
    """Write the report of per-group evaluations (``GroupEvaluation`` objects of one data set,
    e.g. fit-on-all and cross-validated) into ``out_dir``: ``stats.md``, ``stats.json``,
    ``per_group.csv``, ``line.png``, ``box.png``, ``hist.png``. Returns the Markdown table."""
    out = Path(out_dir)
    first = evaluations[0]
    names = {("cv" if ev.cv else "fit_all"): ev for ev in evaluations}
    table = stats_markdown({n: ev.stats for n, ev in names.items()}, first.unit)
    how = {"fit_all": "fit on all points, error of each group under that fit",
           "cv": "leave-one-group-out: each group measured under a fit that excluded it"}
    md = [f"# Registration evaluation: {first.method}", "",
          f"- source: `{source}`" if source else None,
          f"- groups: {len(first.groups)}, points: {int(first.n_points.sum())}",
          f"- per-group metric: {first.metric} ({first.unit})",
          *[f"- `{n}`: {how[n]}" for n in names], "", table,
          "Plots: `line.png` (error per group), `box.png`, `hist.png`; values per group in `per_group.csv`.", ""]
    atomic_write(out / "stats.md", "\n".join(line for line in md if line is not None))
    doc = {"method": first.method, "metric": first.metric, "unit": first.unit, "source": str(source),
           "matrix_fit_all": first.matrix.tolist(), "stats": {n: ev.stats for n, ev in names.items()}}
    atomic_write(out / "stats.json", json.dumps(doc, indent=2) + "\n")
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["group", "n_points"] + [f"{n}_{first.metric}_{first.unit.replace('²', '2')}" for n in names])
    for i, g in enumerate(first.groups):
        w.writerow([g, int(first.n_points[i])] + [repr(float(ev.errors[i])) for ev in names.values()])
    atomic_write(out / "per_group.csv", buf.getvalue())
    plot_group_errors({n: ev.errors for n, ev in names.items()}, first.groups, first.unit, out,
                      title=f"{first.method}: per-group {first.metric}")
    return table
