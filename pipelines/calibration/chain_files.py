"""The ``analyze chain`` workflow: a chain YAML in (:mod:`pipelines.io.chain_yaml`), the
first-order and Monte-Carlo analysis of :mod:`pipelines.calibration.chain`, a report out
(Markdown table, bar chart of the shares, JSON of every figure, the composed transform YAML).
"""

import json
from pathlib import Path

import numpy as np

from ..errors import CalibrationError, FileFormatError
from ..io import atomic_write, read_chain_yaml, write_transform_yaml
from ..report import figure_png
from .chain import Chain, ChainAnalysis, ChainLink, analyze_chain


def load_chain(path) -> Chain:
    """Read a chain YAML (:mod:`pipelines.io.chain_yaml`) into a :class:`Chain` of
    :class:`ChainLink`. Relative ``file`` paths are resolved against the chain file's folder.
    Errors raise FileFormatError naming the chain file and the key (``links[2].sigma_rotation_deg: ...``).
    """
    doc = read_chain_yaml(path)
    links = []
    for i, r in enumerate(doc.links):
        try:
            links.append(ChainLink(matrix=r.matrix, covariance=r.covariance, name=r.name, inverse=r.inverse,
                                   parent=r.parent, child=r.child, source=r.source))
        except CalibrationError as e:
            raise FileFormatError(path, None, f"links[{i}]: {e}") from None
    return Chain(links=links, target_m=doc.target_m, path=str(path), description=doc.description)


# --------------------------------------------------------------------------- report
def _fmt(v, scale=1.0, digits=4):
    return " / ".join(f"{x * scale:.{digits}f}" for x in v)


def chain_markdown(analysis: ChainAnalysis) -> str:
    """The Markdown report of a chain analysis (per-link table, totals, Monte-Carlo check, warnings)."""
    a = analysis
    deg = 180.0 / np.pi
    mc = a.monte_carlo
    lines = [
        "# Transform chain sensitivity", "",
        f"Chain: `{a.first_frame}` → `{a.last_frame}`, {len(a.links)} links, T = L1 · L2 · … (left to right; "
        "a link marked inverse is used as the inverse of its stored transform).", "",
        f"Target point: ({_fmt(a.target_m, 1e3, 3)}) mm in `{a.last_frame}` → "
        f"({_fmt(a.target_first_m, 1e3, 3)}) mm in `{a.first_frame}`.", "",
        f"Std at the target (first-frame axes x / y / z): {_fmt(a.target_std_m, 1e3)} mm; "
        f"root of the summed variances {np.sqrt(np.trace(a.target_covariance)) * 1e3:.4f} mm.", "",
        f"Std of the composed rotation (x / y / z): {_fmt(a.rotation_std_rad, deg)} deg.", "",
        "| # | link | inverse | σ translation x / y / z (mm) | σ rotation x / y / z (deg) "
        "| share of translation variance at target | share of rotation variance | std at target x / y / z (mm) |",
        "|---:|---|:---:|---|---|---:|---:|---|",
    ]
    for k, (l, c) in enumerate(zip(a.links, a.contributions), 1):
        lines.append(f"| {k} | {l.name} | {'yes' if l.inverse else 'no'} | {_fmt(l.sigma_translation_m, 1e3)} "
                     f"| {_fmt(l.sigma_rotation_rad, deg)} | {c.share_translation:.4f} | {c.share_rotation:.4f} "
                     f"| {_fmt(c.target_std_m, 1e3)} |")
    lines.append(f"| | **total** | | | | {a.share_translation.sum():.4f} | {a.share_rotation.sum():.4f} "
                 f"| {_fmt(a.target_std_m, 1e3)} |")
    lines.append("")
    lines.append("σ: per-axis standard deviation of each stored transform (parent frame, the toolkit's "
                 "perturbation convention); shares and std at the target are first order.")
    if mc is not None:
        lines += ["", f"Monte-Carlo check ({mc.n_samples} samples, seed {mc.seed}): empirical / first-order trace "
                      f"ratio {mc.target_trace_ratio:.4f} for the target covariance, {mc.rotation_trace_ratio:.4f} "
                      "for the rotation covariance."]
    if a.frame_warnings:
        lines += ["", "Warnings:", ""] + [f"- {w}" for w in a.frame_warnings]
    return "\n".join(lines) + "\n"


def _bar_chart_png(analysis):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = [l.name for l in analysis.links]
    y = np.arange(len(names))
    fig = Figure(figsize=(7, 1.6 + 0.45 * len(names)), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    h = 0.38
    ax.barh(y - h / 2, analysis.share_translation, h, label="translation variance at target")
    ax.barh(y + h / 2, analysis.share_rotation, h, label="rotation variance")
    ax.set_yticks(y, names)
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("share of the chain's variance (first order)")
    ax.set_title(f"{analysis.first_frame} → {analysis.last_frame}")
    fig.legend(loc="outside lower center", ncol=2, fontsize=8)
    ax.grid(axis="x", alpha=0.3)
    return figure_png(fig)


def _json_value(x):
    if isinstance(x, np.ndarray):
        return _json_value(x.tolist())
    if isinstance(x, (list, tuple)):
        return [_json_value(v) for v in x]
    if isinstance(x, dict):
        return {k: _json_value(v) for k, v in x.items()}
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.generic):
        return x.item()
    return x


def _json(analysis):
    a = analysis
    mc = a.monte_carlo
    doc = {
        "first_frame": a.first_frame, "last_frame": a.last_frame, "units": "m, rad",
        "matrix": a.matrix, "covariance": a.covariance,
        "target_point_last_frame_m": a.target_m, "target_point_first_frame_m": a.target_first_m,
        "target_covariance_m2": a.target_covariance, "target_std_m": a.target_std_m,
        "rotation_std_rad": a.rotation_std_rad,
        "links": [{"name": l.name, "inverse": l.inverse, "source": l.source, "parent": l.parent, "child": l.child,
                   "matrix": l.matrix, "covariance": l.covariance, "sigma_translation_m": l.sigma_translation_m,
                   "sigma_rotation_rad": l.sigma_rotation_rad, "share_translation": c.share_translation,
                   "share_rotation": c.share_rotation, "target_std_m": c.target_std_m}
                  for l, c in zip(a.links, a.contributions)],
        "monte_carlo": None if mc is None else {
            "n_samples": mc.n_samples, "seed": mc.seed, "pose_covariance": mc.pose_covariance,
            "target_covariance_m2": mc.target_covariance, "target_trace_ratio": mc.target_trace_ratio,
            "rotation_trace_ratio": mc.rotation_trace_ratio},
        "frame_warnings": a.frame_warnings,
    }
    return json.dumps(_json_value(doc), indent=2) + "\n"


def write_chain_report(analysis: ChainAnalysis, out_dir) -> dict:
    """Write a chain analysis into ``out_dir``: ``chain_report.md`` (per-link table), ``chain_shares.png``
    (bar chart of the shares), ``chain_analysis.json`` (every figure, metres and radians) and
    ``chain_composed.yaml`` (the composed transform with its covariance, a transform YAML).
    Returns a dict name → path."""
    out = Path(out_dir)
    return {
        "markdown": atomic_write(out / "chain_report.md", chain_markdown(analysis)),
        "png": atomic_write(out / "chain_shares.png", _bar_chart_png(analysis)),
        "json": atomic_write(out / "chain_analysis.json", _json(analysis)),
        "yaml": write_transform_yaml(out / "chain_composed.yaml", analysis.to_record()),
    }


def analyze_chain_file(path, target=None, n_samples=5000, seed=0, out_dir=None):
    """The ``analyze chain`` workflow: read the chain YAML at ``path``, analyse it at ``target``
    ((3,) m in the last frame; default the file's ``target_point``) with ``n_samples``
    Monte-Carlo samples (``seed``), and write the report into ``out_dir`` when given.
    Returns (ChainAnalysis, {name: path written})."""
    chain = load_chain(path)
    a = analyze_chain(chain.links, target=chain.target_m if target is None else target, n_samples=n_samples,
                      seed=seed)
    return a, (write_chain_report(a, out_dir) if out_dir else {})
