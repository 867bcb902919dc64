"""Files a camera calibration writes: the stereo YAML, the report (Markdown + JSON) and the plot
of per-view errors. Every file goes through :func:`pipelines.io.atomic_write`.

The stereo YAML format (keys, units, the OpenCV ``FileStorage``-readable layout) and its reader
and writer live in :mod:`pipelines.io.stereo_yaml`; :func:`write_stereo_yaml` here makes its
document from a :class:`StereoCalibration` (and the two mono calibrations, for the
``intrinsics`` block: per camera name ``k_coefficients``, ``tangential``,
``k_coefficients_reason``, ``principal_point_sigma_px``).

Report JSON: ``cameras`` (per camera: intrinsics, standard deviations (``std_intrinsics``,
Gauss–Newton with the board poses marginalised; ``std_intrinsics_opencv``, OpenCV's own),
``principal_point_sigma_px``, ``k_coefficients`` and ``model_selection`` (the
cross-validation: per candidate count ``k`` its held-out and fit RMS px, paired difference to
the best and its standard error px², last radial term with σ, per-view held-out MSE px²;
``chosen``, ``reason``), ``calibration_warnings``, RMS, one entry per view with name, found,
used, rms_px, n_corners, warning; rejected views; calibration rounds), ``detector_selection``
(with ``detector: auto``: held-out RMS per detector and camera, chosen, reason; else null),
and for stereo ``stereo`` (R, T, baseline, covariance of T_left_right, epipolar error before
and after rectification as mean/std/max px, one entry per pair). Markdown says the same for a
person.
"""

import io as _io
import json
from pathlib import Path

import numpy as np

from ..io import atomic_write
from ..io.stereo_yaml import STEREO_YAML_MATRICES, read_stereo_yaml  # noqa: F401  (kept importable from here)
from ..io.stereo_yaml import write_stereo_yaml as _write_stereo_doc


def _stats(values):
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "mean": None, "std": None, "max": None}
    return {"n": int(v.size), "mean": float(v.mean()), "std": float(v.std()), "max": float(v.max())}


def write_stereo_yaml(path, stereo, monos=None):
    """Write a :class:`StereoCalibration` as a stereo YAML (:mod:`pipelines.io.stereo_yaml`);
    ``monos`` (the two :class:`MonoCalibration`) add the ``intrinsics`` block. Returns the path."""
    doc = {"image_width": stereo.left.width, "image_height": stereo.left.height,
           "left_camera": stereo.left.name, "right_camera": stereo.right.name, "units": "m",
           "R": np.asarray(stereo.R).tolist(), "T": np.asarray(stereo.T).ravel().tolist(),
           "T_right_left": stereo.T_right_left.tolist(), "E": np.asarray(stereo.E).tolist(),
           "F": np.asarray(stereo.F).tolist(), "baseline_m": stereo.baseline,
           "R1": stereo.R1.tolist(), "R2": stereo.R2.tolist(), "P1": stereo.P1.tolist(), "P2": stereo.P2.tolist(),
           "Q": stereo.Q.tolist(), "rms_px": stereo.rms, "n_pairs": int(stereo.used.sum())}
    if monos:
        doc["intrinsics"] = {m.camera.name: {
            "k_coefficients": m.k_coefficients, "tangential": bool(m.options.tangential),
            "k_coefficients_reason": _k_reason(m),
            "principal_point_sigma_px": [float(v) for v in m.principal_point_sigma]} for m in monos}
    return _write_stereo_doc(path, doc)


def _k_reason(cal):
    sel = cal.model_selection
    return sel["reason"] if sel else f"k_coefficients = {cal.k_coefficients}: fixed by option"


def _mono_json(cal, detections):
    by_name = {n: i for i, n in enumerate(cal.view_names)}
    views = []
    for d in detections.detections:
        i = by_name.get(d.name)
        views.append({"name": d.name, "found": d.found, "used": bool(cal.used[i]) if i is not None else False,
                      "rms_px": float(cal.per_view_rms[i]) if i is not None else None,
                      "n_corners": d.n_corners, "warning": d.warning})
    cam = cal.camera
    return {"name": cam.name, "image_size": [cam.width, cam.height], "distortion_model": cam.distortion_model,
            "K": cam.K.tolist(), "dist": cam.dist.tolist(), "std_intrinsics": cal.std_intrinsics,
            "std_intrinsics_opencv": cal.std_intrinsics_opencv,
            "covariance_intrinsics": None if cal.covariance_intrinsics is None else cal.covariance_intrinsics.tolist(),
            "principal_point_sigma_px": list(cal.principal_point_sigma), "k_coefficients": cal.k_coefficients,
            "tangential": bool(cal.options.tangential), "k_coefficients_reason": _k_reason(cal),
            "model_selection": cal.model_selection, "calibration_warnings": list(cal.warnings),
            "rms_px": cal.rms, "n_images": len(detections), "n_found": len(cal.view_names),
            "n_used": int(cal.used.sum()), "n_points": cal.n_points, "views": views, "rejected": cal.rejected,
            "rounds": cal.rounds, "refined_object_points": None if cal.object_points is None else cal.object_points.tolist()}


def _stereo_json(st):
    pairs = [{"name": n, "used": bool(u), "rms_left_px": _num(r[0]), "rms_right_px": _num(r[1]),
              "epipolar_mean_px": _num(e), "rectified_dy_mean_px": _num(d)}
             for n, u, r, e, d in zip(st.pair_names, st.used, st.per_pair_rms, st.epipolar_pair_px,
                                      st.rectified_dy_pair_px)]
    return {"rms_px": st.rms, "baseline_m": st.baseline, "R": st.R.tolist(), "T": st.T.tolist(),
            "T_left_right": st.T_left_right.tolist(), "covariance_T_left_right": st.covariance.tolist(),
            "sigma_px": st.sigma_px, "epipolar_px": _stats(st.epipolar_px), "rectified_dy_px": _stats(st.rectified_dy_px),
            "n_pairs": len(st.pair_names), "n_used": int(st.used.sum()), "n_points": st.n_points, "pairs": pairs,
            "rejected": st.rejected, "rounds": st.rounds, "flipped_orderings": st.flipped}


def _num(x):
    return None if x is None or not np.isfinite(x) else float(x)


def _clean(x):
    """NaN/inf to None and numpy to plain Python, recursively, for strict JSON."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (float, np.floating)):
        return _num(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def _fmt(x, spec=".4f"):
    return "—" if x is None else format(x, spec)


def _mono_markdown(m):
    K = np.array(m["K"])
    std = m["std_intrinsics"]
    lines = [f"## Camera `{m['name']}`", "",
             f"{m['image_size'][0]}×{m['image_size'][1]} px, {m['distortion_model']}; board found in "
             f"{m['n_found']} of {m['n_images']} images, {m['n_used']} views used ({m['n_points']} corners).", "",
             "| parameter | value | std |", "|---|---:|---:|"]
    for name, v in (("fx", K[0, 0]), ("fy", K[1, 1]), ("cx", K[0, 2]), ("cy", K[1, 2])):
        lines.append(f"| {name} (px) | {v:.4f} | {std.get(name, 0):.4f} |")
    for name, v in zip(list(std)[4:], m["dist"]):
        lines.append(f"| {name} | {v:.6g} | {std[name]:.3g} |")
    lines += [f"| RMS reprojection (px) | {m['rms_px']:.4f} | |", "",
              "σ: Gauss–Newton with the board poses marginalised (0: held fixed); OpenCV's own σ(cx, cy): "
              + ", ".join(_fmt((m["std_intrinsics_opencv"] or {}).get(k), ".3f") for k in ("cx", "cy")) + " px.", "",
              f"Radial terms: {m['k_coefficients_reason']}."]
    sel = m["model_selection"]
    if sel and sel["candidates"]:
        lines += ["", "| k | held-out RMS (px) | fit RMS (px) | Δ MSE vs best (px²) | SE (px²) | last term ± σ | chosen |",
                  "|---:|---:|---:|---:|---:|---|:---:|"]
        for c in sel["candidates"]:
            t = c.get("last_term")
            term = f"{t['name']} = {t['value']:.4g} ± {t['sigma']:.2g}" if t else "—"
            lines.append(f"| {c['k']} | {_fmt(c['held_out_rms_px'])} | {_fmt(c.get('fit_rms_px'))} | "
                         f"{_fmt(c.get('mean_diff_px2'), '.3g')} | {_fmt(c.get('se_px2'), '.3g')} | {term} | "
                         f"{'yes' if c['k'] == sel['chosen'] else ''} |")
    lines += [f"- warning: {w}" for w in m["calibration_warnings"]]
    lines += ["", "| view | corners | used | RMS (px) | note |", "|---|---:|:---:|---:|---|"]
    for v in m["views"]:
        lines.append(f"| {v['name']} | {v['n_corners']} | {'yes' if v['used'] else 'no'} | {_fmt(v['rms_px'])} | "
                     f"{v['warning'] or ''} |")
    return lines + _rejected_lines(m["rejected"], "view")


def _rejected_lines(rejected, what):
    return ([""] + [f"- rejected {what} {r['name']} in round {r['round']}: RMS {r['rms_px']:.4f} px > "
                    f"{r['threshold_px']:.4f} px" for r in rejected]) if rejected else []


def _stereo_markdown(s, unmatched):
    e, d = s["epipolar_px"], s["rectified_dy_px"]
    t = np.array(s["T_left_right"])[:3, 3]
    sd = np.sqrt(np.diag(np.array(s["covariance_T_left_right"])))
    lines = ["## Stereo", "", f"{s['n_used']} of {s['n_pairs']} pairs used ({s['n_points']} corners), "
             f"stereo RMS {s['rms_px']:.4f} px, baseline {s['baseline_m'] * 1e3:.4f} mm "
             f"(right camera at {', '.join(f'{v * 1e3:.4f}' for v in t)} mm in the left frame, "
             f"σ {', '.join(f'{v * 1e3:.4f}' for v in sd[:3])} mm, {', '.join(f'{np.degrees(v):.4f}' for v in sd[3:])}°).",
             "", "| epipolar error | mean (px) | std (px) | max (px) |", "|---|---:|---:|---:|",
             f"| before rectification (distance to F-lines, undistorted) | {e['mean']:.4f} | {e['std']:.4f} | {e['max']:.4f} |",
             f"| after rectification (\\|Δy\\|) | {d['mean']:.4f} | {d['std']:.4f} | {d['max']:.4f} |", "",
             "| pair | used | RMS left (px) | RMS right (px) | epipolar (px) | \\|Δy\\| (px) |", "|---|:---:|---:|---:|---:|---:|"]
    for p in s["pairs"]:
        lines.append(f"| {p['name']} | {'yes' if p['used'] else 'no'} | {_fmt(p['rms_left_px'])} | "
                     f"{_fmt(p['rms_right_px'])} | {_fmt(p['epipolar_mean_px'])} | {_fmt(p['rectified_dy_mean_px'])} |")
    lines += _rejected_lines(s["rejected"], "pair")
    if s["flipped_orderings"]:
        lines += ["", f"Reversed the right corner order of {', '.join(s['flipped_orderings'])} to match the left."]
    for side, names in unmatched.items():
        if names:
            lines += ["", f"Unmatched {side} images ({len(names)}): {', '.join(names)}."]
    return lines


def plot_view_errors(panels, path, reject_k=None):
    """Bar chart of per-view RMS errors, one panel per entry of ``panels``.

    panels: list of (title, names, rms (N,) px, used (N,) bool). Used views are blue, rejected
    grey; the median of the used views is a dotted line and, with ``reject_k``, the rejection
    bound k × median a dashed one. Writes a PNG to ``path`` and returns the path.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(panels), 1, figsize=(max(6.0, 0.32 * max(len(p[1]) for p in panels) + 2),
                                                      2.8 * len(panels)), squeeze=False, layout="constrained")
    for ax, (title, names, rms, used) in zip(axes[:, 0], panels):
        rms, used = np.asarray(rms, dtype=np.float64), np.asarray(used, dtype=bool)
        x = np.arange(len(names))
        ax.bar(x, np.nan_to_num(rms), color=np.where(used, "C0", "0.6"))
        if used.any():
            med = float(np.median(rms[used]))
            ax.axhline(med, color="k", ls=":", lw=1, label=f"median {med:.3f} px")
            if reject_k:
                ax.axhline(reject_k * med, color="C3", ls="--", lw=1, label=f"{reject_k:g} × median")
            ax.legend(fontsize=7, loc="upper right")
        labels = [n if len(n) <= 18 else "…" + n[-17:] for n in map(str, names)]
        ax.set_xticks(x, labels, rotation=60, ha="right", fontsize=7)
        ax.set(ylabel="RMS (px)", title=title)
        ax.grid(axis="y", alpha=0.3)
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return atomic_write(path, buf.getvalue())


def _mono_panel(title, cal):
    return (title, cal.view_names, cal.per_view_rms, cal.used)


def write_calibration_report(out_dir, monos, detections, stereo=None, unmatched=None, board=None, options=None,
                             warnings=(), detector_selection=None):
    """Write ``report.json``, ``report.md`` and ``per_view_errors.png`` into ``out_dir``.

    monos: list of :class:`MonoCalibration` (one, or left and right); detections: their
    :class:`DetectionSet` in the same order; stereo: :class:`StereoCalibration` or None;
    unmatched: {"left": names, "right": names} for stereo folders; detector_selection: the
    dict of :func:`pipelines.camera.calibrate.select_detector` or None. Returns {name: path}.
    """
    from dataclasses import asdict
    out = Path(out_dir)
    doc = {"board": asdict(board) if board is not None else None,
           "options": asdict(options) if options is not None else None,
           "detector_selection": detector_selection,
           "cameras": [_mono_json(c, d) for c, d in zip(monos, detections)],
           "warnings": list(warnings)}
    if stereo is not None:
        doc["stereo"] = _stereo_json(stereo)
        doc["unmatched"] = unmatched or {}
    files = {"report_json": atomic_write(out / "report.json", json.dumps(_clean(doc), indent=1, allow_nan=False) + "\n")}
    lines = ["# Camera calibration", ""]
    if board is not None:
        lines += [f"Board: {board.kind}, {board.corner_grid[0]}×{board.corner_grid[1]} inner corners, "
                  f"square {board.square_size * 1e3:g} mm"
                  + (f", detector {board.detector}." if board.kind == "chessboard" else "."), ""]
    if detector_selection:
        lines += ["## Detector", "", f"{detector_selection['reason']}.", ""]
    for m in doc["cameras"]:
        lines += _mono_markdown(m) + [""]
    if stereo is not None:
        lines += _stereo_markdown(doc["stereo"], doc["unmatched"]) + [""]
    if warnings:
        lines += ["## Warnings", ""] + [f"- {w}" for w in warnings] + [""]
    files["report_md"] = atomic_write(out / "report.md", "\n".join(lines))
    panels = [_mono_panel(f"{c.camera.name}: per-view RMS (mono)", c) for c in monos]
    if stereo is not None:
        names = [n.split(" + ")[0] for n in stereo.pair_names]
        panels.append(("stereo: per-pair RMS (left)", names, stereo.per_pair_rms[:, 0], stereo.used))
        panels.append(("stereo: per-pair RMS (right)", names, stereo.per_pair_rms[:, 1], stereo.used))
    k = options.reject_k if options is not None else None
    files["plot"] = plot_view_errors(panels, out / "per_view_errors.png", reject_k=k)
    return files
