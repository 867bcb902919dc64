#!/usr/bin/env python3
"""Stereo surface (``ambfpp register stereo-surface``): depth error against the ground truth as a
function of the working distance, and the time per pair against one plain SGBM.

Prints Markdown:

1. on the sample stereo view of the textured phantom (pipelines.samples.surface_view, the sample
   rig's microscope: f ≈ 1800 px, baseline 25 mm, 640×480, image noise as in the sample
   session), rendered at each distance, with the stereo YAML made by cv2.stereoRectify from the
   true cameras: median and 95th percentile of |z − z_true| (mm) over the phantom's pixels, the
   fraction of them with a depth, for SGBM alone (1/16 px, no refinement), one refined pair,
   4 frames combined by the median of the per-frame disparities, and 4 frames averaged before
   matching; and the median σ the refinement predicts along the ray (mm);
2. the time of one 640×480 pair through :func:`reconstruct_surface` (rectification, coarse range
   pass or given depth range, SGBM left and right, speckle filter, refinement, points) and of one
   plain ``cv2.StereoSGBM.compute`` on the same rectified pair with the same search range and
   block size, medians of interleaved repeats, and their ratio.
"""

import argparse
import os
import platform
import time

import cv2
import numpy as np

from pipelines import geometry as g
from pipelines.camera import stereo_surface as ss
from pipelines.camera.calibrate import stereo_doc_from_cameras
from pipelines.samples.surface_view import render_stereo_view


def stereo_doc(left, right, T_left_right):
    """The stereo YAML content of the true rig (as ``calibrate stereo`` writes it)."""
    return stereo_doc_from_cameras(left, right, g.invert_transform(T_left_right))


def errors_mm(surface, view):
    z, truth, mask = surface.depth_map(), view.depth_left, view.phantom_mask_left
    k = (z > 0) & (truth > 0) & mask
    e = np.abs(z[k] - truth[k]) * 1e3
    return np.median(e), np.percentile(e, 95), k.sum() / mask.sum()


def distance_table(distances, n_frames):
    print(f"## Depth error over the phantom vs working distance ({n_frames} frames where combined)\n")
    print("| distance (mm) | disparity at the phantom (px, calibration's rectification) | SGBM only: median / p95 (mm) "
          "| refined, 1 pair: median / p95 (mm), valid | median of 4 frames | mean of 4 images | predicted σ (mm) |")
    print("|---|---|---|---|---|---|---|")
    for dist in distances:
        view = render_stereo_view(distance_m=dist, n_frames=n_frames, seed=0)
        cams = view.cameras
        doc = stereo_doc(cams["left"], cams["right"], view.T_left_right)
        rect = ss.rectification_from_calibration(doc, cams["left"], cams["right"])
        plain = ss.reconstruct_surface(rect, view.left[:1], view.right[:1], ss.StereoSurfaceOptions(refine=False))
        one = ss.reconstruct_surface(rect, view.left[:1], view.right[:1])
        med = ss.reconstruct_surface(rect, view.left, view.right, ss.StereoSurfaceOptions(combine="median"))
        mean = ss.reconstruct_surface(rect, view.left, view.right, ss.StereoSurfaceOptions(combine="mean_image"))
        zt = view.depth_left[view.phantom_mask_left]
        cal = doc["Q"]
        d_cal = (cal[2, 3] / np.median(zt) - cal[3, 3]) / cal[3, 2]
        ep, e1, em, ea = errors_mm(plain, view), errors_mm(one, view), errors_mm(med, view), errors_mm(mean, view)
        on = view.phantom_mask_left[one.pixels[:, 1].astype(int), one.pixels[:, 0].astype(int)]
        print(f"| {dist * 1e3:.0f} | {d_cal:.0f} | {ep[0]:.3f} / {ep[1]:.3f} | {e1[0]:.3f} / {e1[1]:.3f}, {e1[2]:.1%} "
              f"| {em[0]:.3f} / {em[1]:.3f} | {ea[0]:.3f} / {ea[1]:.3f} | {np.median(one.sigma_m[on]) * 1e3:.3f} |")
    print()


def timing_table(distance, repeat):
    view = render_stereo_view(distance_m=distance, n_frames=1, seed=0)
    cams = view.cameras
    rect = ss.rectification_from_calibration(stereo_doc(cams["left"], cams["right"], view.T_left_right),
                                             cams["left"], cams["right"])
    warm = ss.reconstruct_surface(rect, view.left, view.right)          # maps and the pixel grid, made once
    Lr = rect.rectify(cv2.cvtColor(view.left[0], cv2.COLOR_BGR2GRAY), "left")
    Rr = rect.rectify(cv2.cvtColor(view.right[0], cv2.COLOR_BGR2GRAY), "right")
    lo, num = warm.min_disparity, warm.num_disparities
    sgbm = ss.sgbm_matcher(lo, num, 5, "3way")
    z = view.depth_left[view.phantom_mask_left]
    fixed = ss.StereoSurfaceOptions(min_depth_m=float(z.min()) * 0.95, max_depth_m=float(z.max()) * 1.05)
    fns = {"plain": lambda: sgbm.compute(Lr, Rr),
           "auto": lambda: ss.reconstruct_surface(rect, view.left, view.right),
           "fixed": lambda: ss.reconstruct_surface(rect, view.left, view.right, fixed),
           "norefine": lambda: ss.reconstruct_surface(rect, view.left, view.right,
                                                      ss.StereoSurfaceOptions(refine=False))}
    times = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    t = {k: float(np.median(v)) for k, v in times.items()}
    print(f"## Time per 640×480 pair at {distance * 1e3:.0f} mm (median of {repeat}, interleaved; rectified "
          f"{rect.size[0]}×{rect.size[1]}, disparities {lo}…{lo + num})\n")
    print("| run | ms | ratio to one plain SGBM |")
    print("|---|---|---|")
    print(f"| one plain cv2.StereoSGBM.compute (3-way, block 5, same range) | {t['plain'] * 1e3:.0f} | 1.00 |")
    print(f"| reconstruct_surface, range from the coarse pass (default) | {t['auto'] * 1e3:.0f} | "
          f"{t['auto'] / t['plain']:.2f} |")
    print(f"| reconstruct_surface, depth range given | {t['fixed'] * 1e3:.0f} | {t['fixed'] / t['plain']:.2f} |")
    print(f"| reconstruct_surface, no refinement (coarse pass) | {t['norefine'] * 1e3:.0f} | "
          f"{t['norefine'] / t['plain']:.2f} |")
    print()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--distances", type=float, nargs="+", default=[0.20, 0.25, 0.30], help="working distances, m")
    ap.add_argument("--frames", type=int, default=4, help="frames of the static sequence")
    ap.add_argument("--repeat", type=int, default=9, help="repeats of the timing table")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"# Stereo surface (python {platform.python_version()}, OpenCV {cv2.__version__}, {os.cpu_count()} cores, "
          f"load average {load})\n")
    distance_table(args.distances, args.frames)
    timing_table(0.25, args.repeat)
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"_{time.perf_counter() - t0:.0f} s; load average at the end {load}_")


if __name__ == "__main__":
    main()
