"""Report of a reprojection evaluation: Markdown, JSON, per-frame CSV, a plot over frames and
overlay images, all written through temporary files."""

import csv
import io as _io
import json
from pathlib import Path

import numpy as np

from ..io import atomic_write
from ..report import save_figure

#: BGR colours of the reprojected corners, one per X
COLOURS = [(0, 0, 255), (255, 0, 255), (255, 128, 0), (0, 200, 255)]


def reprojection_markdown(results):
    """A table with one row per X: frames, corners, RMS / median / p95 in px and mm."""
    lines = ["# Hand-eye evaluation by reprojection", "",
             "| X | frames | corners | RMS (px) | median (px) | p95 (px) | RMS (mm) | median (mm) | p95 (mm) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        s = r.stats()
        lines.append(f"| {r.label} | {s['frames']} | {s['corners']} | {s['rms_px']:.3f} | {s['median_px']:.3f} "
                     f"| {s['p95_px']:.3f} | {s['rms_mm']:.4f} | {s['median_mm']:.4f} | {s['p95_mm']:.4f} |")
    lines += ["", "mm: the pixel error scaled to the board's depth (e · Z / f).", ""]
    return "\n".join(lines)


def plot_reprojection(results, path):
    """PNG of the per-frame RMS error (px) of each X over the frames."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9, 3.5))
    for k, r in enumerate(results):
        s = r.stats()
        ax.plot(np.arange(len(r.per_frame_px)), r.per_frame_px, marker="o", ms=3, lw=1, color=f"C{k}",
                label=f"{r.label}: RMS {s['rms_px']:.2f} px ({s['rms_mm']:.3f} mm)")
    ax.set(xlabel="frame", ylabel="RMS reprojection error (px)", title="board corners through the chain")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def write_overlay(image_path, results, index, path):
    """An overlay of frame ``index``: detected corners (green circles) and each X's
    reprojected corners (crosses, one colour per X), with a legend line per X."""
    import cv2
    img = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if img is None:
        return None
    det = results[0].detected[index]
    for u, v in det:
        cv2.circle(img, (int(round(u)), int(round(v))), 4, (0, 200, 0), 1, cv2.LINE_AA)
    for k, r in enumerate(results):
        colour = COLOURS[k % len(COLOURS)]
        for u, v in r.predicted[index]:
            cv2.drawMarker(img, (int(round(u)), int(round(v))), colour, cv2.MARKER_CROSS, 7, 1, cv2.LINE_AA)
        cv2.putText(img, f"{r.label}: {r.per_frame_px[index]:.2f} px", (8, 20 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX,
                    0.5, colour, 1, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", img)
    return atomic_write(path, png.tobytes()) if ok else None


def write_reprojection_report(results, image_paths, out_dir, n_overlays=6):
    """Write ``reprojection.md``, ``reprojection.json``, ``per_frame.csv``, ``reprojection.png``
    and ``overlays/*.png`` (up to ``n_overlays`` frames spread over the sequence) into
    ``out_dir``; returns the Markdown text."""
    out = Path(out_dir)
    md = reprojection_markdown(results)
    atomic_write(out / "reprojection.md", md)
    atomic_write(out / "reprojection.json", json.dumps({r.label: r.stats() for r in results}, indent=2) + "\n")
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "name"] + [f"{r.label}_rms_px" for r in results] + [f"{r.label}_rms_mm" for r in results])
    for i, name in enumerate(results[0].names):
        w.writerow([i, name] + [f"{r.per_frame_px[i]:.6f}" for r in results] + [f"{r.per_frame_mm[i]:.6f}" for r in results])
    atomic_write(out / "per_frame.csv", buf.getvalue())
    plot_reprojection(results, out / "reprojection.png")
    used = [i for i, d in enumerate(results[0].detected) if d is not None]
    for i in [used[j] for j in np.unique(np.linspace(0, len(used) - 1, min(n_overlays, len(used))).astype(int))]:
        write_overlay(image_paths[i], results, i, out / "overlays" / f"{Path(image_paths[i]).stem}.png")
    return md
