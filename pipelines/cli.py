"""``ambfpp``: the command line. Each subcommand parses its arguments, calls one public
library function and prints what it found; errors caused by input print one line and exit 2."""

import argparse
import math
import sys
import warnings
from pathlib import Path

from . import __version__
from .errors import AmbfppError


#: largest |number| any option takes: far beyond every physical quantity the commands use (a Unix
#: time in seconds is 1.7e9), small enough that squares and sums of it never overflow
MAX_OPTION_MAGNITUDE = 1e12


def _number(text, test, expected):
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and abs(value) <= MAX_OPTION_MAGNITUDE and test(value)):
        raise argparse.ArgumentTypeError(f"expected {expected}" + ("" if "[" in expected or "(" in expected else
                                         f" (|x| ≤ {MAX_OPTION_MAGNITUDE:g})") + f", got {text!r}")
    return value


def _finite(text):
    """argparse type: a finite number (NaN and infinity refused)."""
    return _number(text, lambda v: True, "a finite number")


def _positive(text):
    """argparse type: a finite number > 0."""
    return _number(text, lambda v: v > 0, "a finite number > 0")


def _non_negative(text):
    """argparse type: a finite number >= 0."""
    return _number(text, lambda v: v >= 0, "a finite number >= 0")


def _bounded(low, high, low_open=True):
    """argparse type: a finite number in (low, high] (``low_open``) or [low, high]."""
    op = "(" if low_open else "["
    return lambda text: _number(text, lambda v: (v > low if low_open else v >= low) and v <= high,
                                f"a number in {op}{low:g}, {high:g}]")


def _int_in(low, high):
    """argparse type: an integer in [low, high]."""
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected an integer in {low}…{high}, got {text!r}")
        return value
    return parse


def _plain_name(text):
    """argparse type: a plain name (letters, digits, '_', '.', '-'): it becomes a file or folder name."""
    from .io import is_plain_name
    if not is_plain_name(text):
        raise argparse.ArgumentTypeError(f"expected a plain name (letters, digits, '_', '.', '-'; not a path), "
                                         f"got {text!r}")
    return text


#: seeds of numpy's generators
_seed = _int_in(0, 2 ** 32 - 1)
#: a coordinate in metres, within the toolkit's one limit (pipelines.geometry.MAX_ABS_COORDINATE_M)
_coordinate = _bounded(-1e4, 1e4, low_open=False)

#: argument dests that name what a command writes (files or folders), with their flag for messages
OUTPUT_DESTS = {"output": "-o/--output", "z_output": "--z-output", "index": "--index", "plot": "--plot",
                "out": "--out", "depth_output": "--depth", "preview_output": "--preview"}


def _paths(value):
    return [v for v in (value if isinstance(value, list) else [value]) if isinstance(v, str) and v]


def check_output_paths(args) -> None:
    """Refuse, before anything runs, an output path that is also an input (it would be
    overwritten), the same path given to two outputs, and an output folder that is an input
    folder. Inputs are the other path-like arguments that exist. Raises AmbfppError."""
    outs = [(OUTPUT_DESTS[d], v, Path(v).resolve()) for d in OUTPUT_DESTS for v in _paths(getattr(args, d, None))]
    ins = [(v, Path(v).resolve()) for d, val in vars(args).items() if d not in OUTPUT_DESTS and d != "func"
           for v in _paths(val) if Path(v).exists()]
    seen = {}
    for flag, v, r in outs:
        if r in seen:
            raise AmbfppError(f"{flag} {v}: the same path as {seen[r]}; give each output its own path")
        seen[r] = flag
        for q, qr in ins:
            if qr == r:
                raise AmbfppError(f"{flag} {v}: is also an input ({q}), which the output would overwrite or mix "
                                  "with; choose another output path")


def _register_points(args):
    from .io import read_point_pairs, write_transform_yaml
    from .registration import register_points
    pairs = read_point_pairs(args.pairs)
    res = register_points(pairs.src, pairs.dst, args.method)
    path = write_transform_yaml(args.output, res.to_record(parent=args.parent, child=args.child))
    print(f"{args.method}: {res.n_points} points, FRE RMS {res.fre_rms * 1e3:.4f} mm, "
          f"max {res.distances.max() * 1e3:.4f} mm, condition {res.condition:.1f}")
    if res.decomposition is not None:
        d = res.decomposition
        print(f"  scales {' '.join(f'{s:.5f}' for s in d.scales)}, shear {' '.join(f'{s:+.5f}' for s in d.shear)}")
    print(f"wrote {path}")


def _register_evaluate(args):
    from .io import read_point_pairs
    from .registration import evaluate_groups
    from .report import write_group_report
    pairs = read_point_pairs(args.pairs)
    evals = [evaluate_groups(pairs, args.method, args.metric, cv=cv, min_group_points=args.min_group_points)
             for cv in ((False, True) if args.cv else (False,))]
    table = write_group_report(evals, args.out, source=args.pairs)
    print(f"{args.method}, {len(evals[0].groups)} groups, per-group {args.metric}:")
    print(table)
    print(f"report: {Path(args.out) / 'stats.md'}")


def _register_phantom(args):
    from .registration.phantom import register_phantom_files
    res = register_phantom_files(args.points, args.mesh, args.landmarks, mesh_units=args.mesh_units,
                                 out_path=args.output, n_starts=args.n_starts,
                                 inlier_threshold=args.inlier_threshold_mm * 1e-3, tip_radius=args.tip_radius_mm * 1e-3)
    print(res.summary())
    print(f"wrote {args.output}")


def _register_stereo_surface(args):
    from .camera.stereo_surface import StereoSurfaceOptions
    from .camera.stereo_surface_files import stereo_surface_files
    if (args.min_depth_mm is None) != (args.max_depth_mm is None):
        raise AmbfppError("--min-depth-mm and --max-depth-mm go together (or leave both out for a coarse pass)")
    if args.min_depth_mm is not None and not args.min_depth_mm < args.max_depth_mm:
        raise AmbfppError(f"--min-depth-mm {args.min_depth_mm:g} must be below --max-depth-mm {args.max_depth_mm:g}")
    opts = StereoSurfaceOptions(
        min_depth_m=None if args.min_depth_mm is None else args.min_depth_mm * 1e-3,
        max_depth_m=None if args.max_depth_mm is None else args.max_depth_mm * 1e-3, block_size=args.block_size,
        mode=args.mode, roi=args.roi, combine=args.combine, refine=not args.no_refine,
        lr_max_diff_px=None if args.no_lr_check else args.lr_max_diff_px)
    run = stereo_surface_files(args.left, args.right, args.stereo, args.camera_left, args.camera_right, args.output,
                               options=opts, depth_path=args.depth_output, preview_path=args.preview_output,
                               progress=not args.no_progress)
    print(run.summary())


def _register_surface(args):
    from .registration.surface import register_surface_files
    res = register_surface_files(args.cloud, args.mesh, args.output, mesh_units=args.mesh_units, init_path=args.init,
                                 landmarks_path=args.landmarks, cloud_units=args.cloud_units, parent=args.parent,
                                 child=args.child, voxel_m=args.voxel_mm * 1e-3, min_overlap=args.min_overlap,
                                 inlier_threshold=args.inlier_threshold_mm * 1e-3, n_starts=args.n_starts,
                                 max_points=args.max_points, seed=args.seed)
    print(res.summary())
    print(f"wrote {args.output}")


def _register_digitize(args):
    from .registration.digitize import digitize_files
    res = digitize_files(args.pointer, args.tip, args.output, reference_tum=args.reference, max_dt=args.max_dt_ms * 1e-3,
                         windows=args.windows, model_points=args.model_points)
    print(res.summary())
    print(f"wrote {args.output}")


def _bag_export(args):
    from .bag import export_poses
    print(export_poses(args.bag, args.out, topics=args.topic).summary())


def _session_build(args):
    from .session_build import build_session
    print(build_session(args.spec, args.out).summary())


def _calibrate_pivot(args):
    from .calibration.pivot import pivot_calibration, read_pivot_poses
    from .io import write_transform_yaml
    poses = read_pivot_poses(args.poses)
    if poses.n_skipped:
        print(f"skipped {poses.n_skipped} line(s) that are not valid poses:")
        for line, reason in poses.skipped[:10]:
            print(f"  {args.poses}:{line}: {reason}")
    if poses.n_hidden:
        print(f"left out {poses.n_hidden} line(s) stamped 0 (tool not visible)")
    res = pivot_calibration(poses.T, method=args.method, threshold_mm=args.threshold_mm, seed=args.seed,
                            inlier_quantile=args.inlier_quantile)
    path = write_transform_yaml(args.output, res.to_record(tool_frame=args.tool_frame, skipped_lines=poses.n_skipped))
    print(res.summary())
    print(f"wrote {path}")
    for w in res.warnings:
        print(f"warning: {args.poses}: {w}", file=sys.stderr)


def _calibrate_hand_eye(args):
    from .calibration.hand_eye_files import calibrate_hand_eye_files
    run = calibrate_hand_eye_files(args.hand, args.eye, args.output, method=args.method, model=args.model,
                                   tolerance_s=args.tolerance_s, z_out_path=args.z_output, invert_eye=args.invert_eye,
                                   invert_hand=args.invert_hand, frames=(args.parent, args.child),
                                   z_frames=(args.z_parent, args.z_child), seed=args.seed, loss=args.loss,
                                   measured=args.measured, compare=args.compare)
    print(run.summary())


def _calibrate_hand_eye_from_phantom(args):
    from .calibration.hand_eye_phantom_files import hand_eye_from_phantom_files
    run = hand_eye_from_phantom_files(args.rig, args.surface, args.output, phantom_yaml=args.phantom,
                                      phantom_marker_tum=args.phantom_marker, registration_yaml=args.registration,
                                      window=args.window, hand_eye_yaml=args.hand_eye, parent=args.parent,
                                      child=args.child, max_spread_m=args.max_spread_mm * 1e-3,
                                      max_spread_rad=math.radians(args.max_spread_deg), n_samples=args.samples,
                                      seed=args.seed)
    print(run.summary())


def _camera_options(args):
    from .camera.calibrate import CalibrationOptions
    k = args.k_coefficients
    return CalibrationOptions(fix_principal_point=args.fix_principal_point, fix_aspect=args.fix_aspect,
                              model=args.model, optimize_target=args.optimize_target, reject_k=args.reject_k,
                              k_coefficients=k if k == "auto" else int(k), tangential=not args.no_tangential,
                              detector=args.detector, refine_intrinsics=getattr(args, "refine_intrinsics", False),
                              rectify_alpha=getattr(args, "alpha", -1.0))


def _calibrate_camera(args):
    from .camera.calibrate import calibrate_camera
    res = calibrate_camera(args.images, args.board, _camera_options(args), out_dir=args.out, topic=args.topic,
                           name=args.name, step=args.step)
    print(res.summary())


def _calibrate_stereo(args):
    from .camera.calibrate import calibrate_stereo
    if len(args.sources) not in (1, 2):
        raise AmbfppError("calibrate stereo: give LEFT_DIR RIGHT_DIR, or one .bag with --left-topic/--right-topic")
    left, right = (args.sources + [None])[:2]
    res = calibrate_stereo(left, right, board=args.board, options=_camera_options(args), out_dir=args.out,
                           left_topic=args.left_topic, right_topic=args.right_topic, max_dt=args.max_dt, step=args.step)
    print(res.summary())


def _analyze_chain(args):
    from .calibration.chain_files import analyze_chain_file, chain_markdown
    a, paths = analyze_chain_file(args.chain, target=args.target or None, n_samples=args.samples, seed=args.seed,
                                  out_dir=args.out)
    print(chain_markdown(a))
    for p in paths.values():
        print(f"wrote {p}")


def _video_deinterlace(args):
    import numpy as np
    from .video.deinterlace import deinterlace_video
    run = deinterlace_video(args.source, args.out, keep=args.keep, split=args.split_fields, detect_only=args.detect_only,
                            topic=args.topic, fps=args.fps, start=args.start_time, top_first=not args.bottom_first, threshold=args.threshold,
                            warn=lambda m: print(m, file=sys.stderr))
    r = run.report
    verdict = "interlaced" if r.overall else "progressive"
    print(f"{len(r.ratios)} frames: {int(r.interlaced.sum())} look interlaced (comb ratio median "
          f"{float(np.median(r.ratios)):.2f}, threshold {r.threshold:g}); overall: {verdict}")
    if run.written:
        if not r.overall:
            print("note: the frames do not look interlaced; deinterlacing halved their vertical resolution")
        print(f"wrote {len(run.written)} frames to {Path(args.out) / 'frames'} (index: {Path(args.out) / 'frames.csv'})")
    print(f"per-frame verdicts: {Path(args.out) / 'interlace.csv'}")


def _sync_estimate(args):
    from .sync import sync_estimate
    est = sync_estimate(args.tracker, args.video, max_offset_s=args.max_offset_s, plot_path=args.plot,
                        out_path=args.output, min_overlap_s=args.min_overlap_s)
    print(est.summary())
    for path in (args.plot, args.output):
        if path:
            print(f"wrote {path}")


def _sync_pair(args):
    from .sync import sync_pair
    paired = sync_pair(args.tracker, args.frames, args.offset_s, args.output, args.index, max_gap_s=args.max_gap_s)
    print(paired.summary())
    print(f"wrote {args.output} and {args.index}")


def _analyze_tracker_accuracy(args):
    from .analysis import analyze_tracker_accuracy
    r = analyze_tracker_accuracy(args.poses, args.out, step_mm=args.step_mm,
                                 velocity_threshold_mm_s=args.velocity_threshold_mm_s, min_segment_s=args.min_segment_s)
    print(r.summary())
    print(f"report: {Path(args.out) / 'tracker_accuracy.md'}")


def _analyze_reprojection(args):
    from .analysis.reprojection import evaluate_reprojection
    from .analysis.reprojection_report import reprojection_markdown
    results = evaluate_reprojection(args.camera, args.board, args.x, args.target, args.poses, args.frames, args.out,
                                    n_overlays=args.overlays)
    print(reprojection_markdown(results))
    print(f"report: {Path(args.out) / 'reprojection.md'}")


def _video_board_poses(args):
    from .camera.pnp import board_poses_files
    poses = board_poses_files(args.source, args.camera, args.board, args.output, fps=args.fps,
                              start=args.start_time)
    print(poses.summary())
    print(f"wrote {args.output}")


def _render(args):
    from .render import render_to_folder
    summary = render_to_folder(args.session, args.out, backend=args.backend, camera_key=args.camera,
                               overlays=args.overlays, lod_tolerance_px=args.lod_tolerance)
    print("\n".join(summary.lines()))


def _refine(args):
    from .refine.refine_files import refine_session
    res = refine_session(args.session, args.out, objects=args.objects, prior_sigma_mm=args.prior_sigma_mm,
                         prior_sigma_deg=args.prior_sigma_deg, chain=args.chain, smoothing=args.smooth,
                         stereo=args.stereo, progress=not args.no_progress,
                         time_window=args.time_window, motion_sigma_mm=args.motion_sigma_mm,
                         motion_sigma_deg=args.motion_sigma_deg)
    print("\n".join(res.lines()))
    print(f"wrote {res.session_yaml} and {res.out_dir / 'report.md'}")


def _package(args):
    from .render import session_labels
    if len(args.session) > 1 or args.scheduler or args.dask_workers:
        from .dataset.distributed import package_sessions
        for flag, value in (("--shard-frames", args.shard_frames), ("--workers", args.workers)):
            if value:
                raise AmbfppError(f"{flag}: on Dask every task writes one shard of --frames-per-task frames of one "
                                  f"camera in one process; leave {flag} out")
        res = package_sessions(args.session, args.output, labels=session_labels(args.backend, lod_tolerance_px=args.lod_tolerance),
                               scheduler=args.scheduler, n_workers=args.dask_workers,
                               frames_per_task=args.frames_per_task, compression=args.compression,
                               rectify=args.rectify, resume=args.resume, progress=not args.no_progress)
        print(res.summary())
        return
    from .dataset.writer import package_session
    res = package_session(args.session[0], args.output, compression=args.compression, shard_frames=args.shard_frames,
                          resume=args.resume, labels=session_labels(args.backend, lod_tolerance_px=args.lod_tolerance), progress=not args.no_progress,
                          workers=args.workers, rectify=args.rectify)
    print(res.summary())


def _dataset_info(args):
    from .dataset.tools import dataset_info
    print(dataset_info(args.path))


def _dataset_verify(args):
    from .dataset.tools import verify_dataset
    rep = verify_dataset(args.path)
    print(rep)
    if not rep.ok:
        print(f"ambfpp: error: {rep.error_line()}", file=sys.stderr)
        return 2
    return 0


def _dataset_export_bop(args):
    from .dataset.tools import export_bop
    meshes = None
    if args.mesh:
        meshes = {}
        for spec in args.mesh:
            name, sep, file = spec.partition("=")
            if not sep or not name or not file:
                raise AmbfppError(f"--mesh: expected NAME=FILE (an object name and its mesh file), got {spec!r}")
            if name in meshes:
                raise AmbfppError(f"--mesh: object {name!r} given twice")
            meshes[name] = file
    res = export_bop(args.path, args.out, camera_key=args.camera, split=args.split, image_format=args.format,
                     depth_scale=args.depth_scale, session=args.session, meshes=meshes, undistort=args.undistort)
    print(res.summary())


def _group(sub, name, help):
    """A subcommand that holds subcommands of its own."""
    return sub.add_parser(name, help=help).add_subparsers(dest=f"{name}_command", required=True, metavar="SUBCOMMAND")


def _add_extensions(sub):
    """Subcommands that other packages of the distribution add (entry points of group
    ``ambfpp.commands``: a function taking the subparsers object), e.g. ``ambf_plugin``'s
    ``plugin`` and ``replay``, and ``demo`` (:mod:`pipelines.samples.cli`). The core never imports
    them."""
    from importlib.metadata import entry_points
    for ep in sorted(entry_points(group="ambfpp.commands"), key=lambda e: e.name):
        ep.load()(sub)


def build_parser():
    from .registration import METHODS, METRICS
    p = argparse.ArgumentParser(prog="ambfpp", description="AMBF++: calibration, registration and training data "
                                "for tracked surgical scenes and the AMBF simulator.")
    p.add_argument("--version", action="version", version=f"ambfpp {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    rsub = _group(sub, "register", "point-set registration and its evaluation")
    pts = rsub.add_parser("points", help="fit one transform dst ≈ T(src) to a paired-point CSV")
    pts.add_argument("pairs", help="CSV with src_x,src_y,src_z,dst_x,dst_y,dst_z[,group]")
    pts.add_argument("--method", choices=list(METHODS), default="rigid")
    pts.add_argument("-o", "--output", required=True, help="transform YAML to write")
    pts.add_argument("--parent", default="dst", help="frame name of the destination points (default: dst)")
    pts.add_argument("--child", default="src", help="frame name of the source points (default: src)")
    pts.set_defaults(func=_register_points)

    ev = rsub.add_parser("evaluate", help="per-group error statistics, table and plots")
    ev.add_argument("pairs", help="CSV with a group column")
    ev.add_argument("--method", choices=list(METHODS), default="affine")
    ev.add_argument("--metric", choices=list(METRICS), default="rmse",
                    help="per-group figure: rmse (mm), mean distance (mm) or mse (mm²); default rmse")
    ev.add_argument("--cv", action="store_true", help="also leave-one-group-out cross-validation")
    ev.add_argument("--min-group-points", type=_int_in(1, 10 ** 6), default=3, help="smallest group accepted (default: 3)")
    ev.add_argument("--out", required=True, help="folder for stats.md, stats.json, per_group.csv and plots")
    ev.set_defaults(func=_register_evaluate)

    ph = rsub.add_parser("phantom", help="pointer points (tracker frame) to a phantom mesh by ICP")
    ph.add_argument("points", help="CSV with x,y,z of the digitised points (tracker frame)")
    ph.add_argument("mesh", help="phantom mesh (STL, PLY, OBJ, OFF)")
    ph.add_argument("--mesh-units", choices=["m", "mm"], default="m", help="units of the mesh file (default m)")
    ph.add_argument("--landmarks", help="paired-point CSV: src = mesh, dst = tracker (a start; default: "
                    "multi-start search over rotations)")
    ph.add_argument("--n-starts", type=_int_in(1, 10000), default=64, help="rotations tried without landmarks (default 64)")
    ph.add_argument("--inlier-threshold-mm", type=_positive, default=1.0, help="inlier distance (default 1 mm)")
    ph.add_argument("--tip-radius-mm", type=_non_negative, default=0.0, help="ball-tip radius of the pointer (default 0)")
    ph.add_argument("-o", "--output", required=True, help="transform YAML T_tracker_phantom to write")
    ph.set_defaults(func=_register_phantom)

    su = rsub.add_parser("surface", help="a camera-frame point cloud (PLY, PCD, NPY) to a phantom mesh: T_cam_phantom "
                         "with its covariance")
    su.add_argument("cloud", help="point cloud in the camera frame (.ply, .pcd or .npy), e.g. from 'register "
                    "stereo-surface' or another tool")
    su.add_argument("mesh", help="phantom mesh (STL, PLY, OBJ, OFF)")
    su.add_argument("--mesh-units", choices=["m", "mm"], default="m", help="units of the mesh file (default m)")
    su.add_argument("--cloud-units", choices=["m", "mm"], default=None,
                    help="units of the cloud (default: the PLY's 'comment units', else m)")
    start = su.add_mutually_exclusive_group()
    start.add_argument("--init", help="transform YAML: a guess of T_cam_phantom (default: multi-start search)")
    start.add_argument("--landmarks", help="paired-point CSV: src = mesh, dst = camera frame (a start)")
    su.add_argument("--voxel-mm", type=_bounded(0, 100), default=1.0,
                    help="downsampling voxel, about the stereo matcher's block on the surface (default 1 mm)")
    su.add_argument("--max-points", type=_int_in(30, 10 ** 7), default=20000,
                    help="most points kept after downsampling (default 20000)")
    su.add_argument("--min-overlap", type=_bounded(0, 1), default=0.3,
                    help="least share of the points that must lie on the mesh (default 0.3)")
    su.add_argument("--inlier-threshold-mm", type=_positive, default=1.0, help="inlier distance (default 1 mm)")
    su.add_argument("--n-starts", type=_int_in(1, 10000), default=32, help="rotations tried without --init or "
                    "--landmarks (default 32)")
    su.add_argument("--seed", type=_seed, default=0, help="seed of the point caps (default 0)")
    su.add_argument("--parent", type=_plain_name, default="left", help="camera frame name written (default left)")
    su.add_argument("--child", type=_plain_name, default="phantom", help="mesh frame name written (default phantom)")
    su.add_argument("-o", "--output", required=True, help="transform YAML T_cam_phantom to write")
    su.set_defaults(func=_register_surface)

    ss = rsub.add_parser("stereo-surface", help="stereo images to a point cloud (left camera frame) by SGBM with a "
                         "left-right check and sub-pixel refinement")
    ss.add_argument("left", help="left image, folder of images or frames CSV (several frames: one static scene)")
    ss.add_argument("right", help="right image(s), as LEFT and as many")
    ss.add_argument("--stereo", required=True, help="stereo YAML of 'calibrate stereo' (R, T, R1, R2, P1, P2, Q)")
    ss.add_argument("--camera-left", required=True, help="ROS camera YAML of the left camera")
    ss.add_argument("--camera-right", required=True, help="ROS camera YAML of the right camera")
    ss.add_argument("--roi", type=_int_in(0, 100_000), nargs=4, metavar=("X0", "Y0", "X1", "Y1"),
                    help="pixels of the original left image to reconstruct, x0 <= u < x1, y0 <= v < y1 (default all)")
    ss.add_argument("--min-depth-mm", type=_positive, help="nearest depth searched, mm (with --max-depth-mm; default: "
                    "a coarse pass finds the range)")
    ss.add_argument("--max-depth-mm", type=_positive, help="farthest depth searched, mm")
    ss.add_argument("--block-size", type=_int_in(3, 21), default=5, help="SGBM block side, odd px (default 5)")
    ss.add_argument("--mode", default="3way", help="SGBM mode: 3way (default), hh (8 paths) or sgbm")
    ss.add_argument("--combine", default="median", help="several frames: median of the "
                    "per-frame disparities (default) or mean_image (average the images, match once)")
    ss.add_argument("--lr-max-diff-px", type=_positive, default=1.0, help="left-right check tolerance (default 1 px)")
    ss.add_argument("--no-lr-check", action="store_true", help="keep pixels that fail the left-right check")
    ss.add_argument("--no-refine", action="store_true", help="SGBM's 1/16 px disparities without the sub-pixel "
                    "Lucas-Kanade refinement")
    ss.add_argument("--depth", dest="depth_output", help="also write the z-depth map (m) of the left image as .npy")
    ss.add_argument("--preview", dest="preview_output", help="also write a PNG of the left image with the depths "
                    "coloured")
    ss.add_argument("--no-progress", action="store_true", help="no progress bar")
    ss.add_argument("-o", "--output", required=True, help="point cloud to write (.ply, .pcd or .npy)")
    ss.set_defaults(func=_register_stereo_surface)

    dg = rsub.add_parser("digitize", help="pointer tip positions (tracker or reference-marker frame) as a points CSV")
    dg.add_argument("pointer", help="TUM file of T_tracker_pointer (stamp-0 lines = hidden)")
    dg.add_argument("--tip", required=True, help="pivot result YAML (calibrate pivot): the tip in the pointer frame")
    dg.add_argument("--reference", help="TUM of the object's reference marker: points in its frame (default: tracker)")
    dg.add_argument("--max-dt-ms", type=_positive, default=2.0, help="pointer/reference stamp pairing window (default 2 ms)")
    dg.add_argument("--windows", help="CSV t_start,t_end[,name]: keep the points inside (no name) or one mean "
                    "point per named window (landmark touches)")
    dg.add_argument("--model-points", help="with named windows: CSV name,x,y,z of the landmarks on the mesh; writes "
                    "the pairs CSV that 'register phantom --landmarks' takes")
    dg.add_argument("-o", "--output", required=True, help="points CSV (x,y,z, metres) to write")
    dg.set_defaults(func=_register_digitize)

    csub = _group(sub, "calibrate", "pivot, hand-eye and camera calibration")
    piv = csub.add_parser("pivot", help="tool tip from poses pivoting about a fixed point")
    piv.add_argument("poses", help="TUM file of T_tracker_tool (lines that are not valid poses are skipped)")
    piv.add_argument("--method", choices=["robust", "algebraic", "sphere", "ransac"], default="robust",
                     help="robust (default: outliers beyond k·σ̂, the noise σ̂ estimated from the poses), algebraic "
                          "(least squares), sphere, ransac (fixed threshold)")
    piv.add_argument("--threshold-mm", type=_bounded(0, 1000), default=None,
                     help="fixed inlier distance, mm: overrides the robust method's k·σ̂; RANSAC's (default 4 mm)")
    piv.add_argument("--inlier-quantile", type=_bounded(0, 0.999999), default=0.975,
                     help="robust: χ²₃ probability that sets k (default 0.975, k = 3.06: 2.5 %% of clean poses fall "
                          "out)")
    piv.add_argument("--seed", type=_seed, default=0, help="seed of the robust / RANSAC minimal samples (default 0)")
    piv.add_argument("--tool-frame", default="tool", help="name of the tool frame (default: tool)")
    piv.add_argument("-o", "--output", required=True, help="transform YAML T_tool_tip to write")
    piv.set_defaults(func=_calibrate_pivot)

    from .calibration.hand_eye_files import HAND_EYE_METHODS, ROBOT_WORLD_METHODS
    he = csub.add_parser("hand-eye", help="hand-eye AX=XB (X = T_hand_cam) or robot-world AX=ZB")
    he.add_argument("hand", help="TUM of T_base_hand (robot T_base_EE, or the camera marker in the tracker)")
    he.add_argument("eye", help="TUM of T_cam_target (the board in the camera, e.g. by PnP); with --invert-eye "
                                "T_target_cam (e.g. the tracker's T_tracker_marker)")
    he.add_argument("--model", choices=["axxb", "axzb"], default="axxb", help="axxb (default: writes X) or axzb "
                    "(also writes Z)")
    he.add_argument("--method", choices=list(dict.fromkeys(HAND_EYE_METHODS + ROBOT_WORLD_METHODS)), default=None,
                    help="ml (default: maximum likelihood with estimated noise, robust loss); axxb: tsai, park, "
                         "chou-kamel, daniilidis, opencv-{tsai,park,horaud,andreff,daniilidis}; axzb: shah, "
                         "opencv-shah, opencv-li")
    he.add_argument("--loss", choices=["huber", "cauchy", "linear"], default="huber",
                    help="ml's robust loss on each pose's Mahalanobis distance (default huber)")
    he.add_argument("--measured", choices=["auto", "cam_target", "target_cam"], default="auto",
                    help="frame of what the eye sensor measured, where residuals live: cam_target (a camera sees "
                         "a board), target_cam (a tracker sees a marker); auto (default) picks the better fit")
    he.add_argument("--compare", action="store_true", help="also run every other method, OpenCV's included, and "
                    "list their residuals over all poses in the same frame")
    he.add_argument("--tolerance-s", type=_positive, default=0.005, help="largest stamp difference of a pair (default 5 ms)")
    he.add_argument("--invert-eye", action="store_true", help="EYE holds T_target_cam (invert it)")
    he.add_argument("--invert-hand", action="store_true", help="HAND holds T_hand_base (invert it)")
    he.add_argument("--seed", type=_seed, default=0, help="seed of ml's random subset starts (default 0)")
    he.add_argument("--parent", default="hand", help="frame names written for X (default hand → cam)")
    he.add_argument("--child", default="cam")
    he.add_argument("--z-parent", default="base", help="frame names written for Z (default base → target)")
    he.add_argument("--z-child", default="target")
    he.add_argument("--z-output", help="Z YAML (axzb; default: OUTPUT with _Z)")
    he.add_argument("-o", "--output", required=True, help="transform YAML of X to write")
    he.set_defaults(func=_calibrate_hand_eye)

    hp = csub.add_parser("hand-eye-from-phantom", help="X = T_tracker_rig⁻¹ · T_tracker_phantom · T_cam_phantom⁻¹ "
                         "(the point-cloud route, no sweep), with its first-order covariance")
    hp.add_argument("--rig", required=True, help="TUM of the still rig marker T_tracker_rig (averaged)")
    hp.add_argument("--surface", required=True, help="transform YAML T_cam_phantom ('register surface')")
    ph_src = hp.add_mutually_exclusive_group(required=True)
    ph_src.add_argument("--phantom", help="transform YAML T_tracker_phantom ('register phantom')")
    ph_src.add_argument("--phantom-marker", help="TUM of the still phantom marker T_tracker_phantommarker (averaged; "
                        "with --registration)")
    hp.add_argument("--registration", help="transform YAML T_phantommarker_phantom ('register phantom' on points "
                    "digitised with --reference)")
    hp.add_argument("--window", type=_finite, nargs=2, metavar=("T0", "T1"), help="use the TUM samples in [T0, T1] s")
    hp.add_argument("--hand-eye", help="transform YAML of a hand-eye X to compare with")
    hp.add_argument("--max-spread-mm", type=_positive, default=0.5, help="a still marker's samples stay within this of "
                    "their mean (default 0.5 mm)")
    hp.add_argument("--max-spread-deg", type=_positive, default=0.2, help="… and within this angle (default 0.2°)")
    hp.add_argument("--samples", type=_int_in(0, 10 ** 6), default=2000, help="Monte-Carlo check samples (default 2000)")
    hp.add_argument("--seed", type=_seed, default=0)
    hp.add_argument("--parent", type=_plain_name, default="microscope_marker", help="frame names written for X "
                    "(default microscope_marker → left)")
    hp.add_argument("--child", type=_plain_name, default="left")
    hp.add_argument("-o", "--output", required=True, help="transform YAML of X to write")
    hp.set_defaults(func=_calibrate_hand_eye_from_phantom)

    def camera_options(p):
        p.add_argument("--board", required=True, help="board YAML (chessboard or ChArUco)")
        p.add_argument("--fix-principal-point", action="store_true", help="keep cx, cy at the image centre")
        p.add_argument("--fix-aspect", action="store_true", help="keep fx / fy fixed (1)")
        p.add_argument("--model", choices=["plumb_bob", "rational"], default="plumb_bob", help="distortion model")
        p.add_argument("--k-coefficients", default="auto", choices=["auto", *map(str, range(7))],
                       help="radial coefficients estimated (0-3 plumb_bob, 0-6 rational; the rest held at 0); "
                       "auto (default): the fewest whose held-out reprojection error is as good (cross-validation)")
        p.add_argument("--no-tangential", action="store_true", help="hold p1 = p2 = 0 (CALIB_ZERO_TANGENT_DIST)")
        p.add_argument("--detector", choices=["classic", "sb", "auto"], help="chessboard corners: classic "
                       "(findChessboardCorners + cornerSubPix), sb (findChessboardCornersSB), auto (both, keep the "
                       "lower held-out error); default: the board YAML's")
        p.add_argument("--optimize-target", action="store_true", help="also optimise the board geometry "
                       "(cv2.calibrateCameraRO)")
        p.add_argument("--reject-k", type=_positive, help="reject views whose RMS exceeds K × the median, recalibrate")
        p.add_argument("--step", type=_int_in(1, 10 ** 9), default=1, help="use every STEP-th image or message (default 1)")
        p.add_argument("--out", required=True, help="output folder (YAMLs, report, overlays)")

    cam = csub.add_parser("camera", help="mono camera calibration from board images")
    cam.add_argument("images", help="folder of images, or a .bag with --topic")
    cam.add_argument("--topic", help="image topic when IMAGES is a bag")
    cam.add_argument("--name", type=_plain_name, default="camera", help="camera_name in the YAML (default: camera)")
    camera_options(cam)
    cam.set_defaults(func=_calibrate_camera)

    st = csub.add_parser("stereo", help="stereo calibration and rectification from board image pairs")
    st.add_argument("sources", nargs="+", metavar="SOURCE", help="LEFT_DIR RIGHT_DIR, or one .bag")
    st.add_argument("--left-topic", help="left image topic (bag)")
    st.add_argument("--right-topic", help="right image topic (bag)")
    st.add_argument("--max-dt", type=_positive, default=0.005, help="bag pairs: largest stamp difference (default 5 ms)")
    st.add_argument("--refine-intrinsics", action="store_true", help="refine the intrinsics in stereoCalibrate")
    st.add_argument("--alpha", type=_bounded(-1, 1, low_open=False), default=-1.0,
                    help="stereoRectify alpha: 0 (only valid pixels) … 1 (all source pixels), or -1 (default, OpenCV's)")
    camera_options(st)
    st.set_defaults(func=_calibrate_stereo)

    asub = _group(sub, "analyze", "error analysis of calibrated chains")
    ch = asub.add_parser("chain", help="first-order and Monte-Carlo uncertainty of a transform chain")
    ch.add_argument("chain", help="chain YAML (links: transform YAML files or inline matrices, with σ)")
    ch.add_argument("--target", type=_coordinate, nargs=3, metavar=("X", "Y", "Z"),
                    help="target point in the last frame, metres (default: the chain file's)")
    ch.add_argument("--samples", type=_int_in(0, 10 ** 6), default=5000,
                    help="Monte-Carlo samples, 0 (none) or 2…1000000 (default 5000)")
    ch.add_argument("--seed", type=_seed, default=0)
    ch.add_argument("--out", help="folder for chain_report.md, chain_shares.png, chain_analysis.json")
    ch.set_defaults(func=_analyze_chain)

    ta = asub.add_parser("tracker-accuracy", help="steps of a marker moved by a micrometer stage")
    ta.add_argument("poses", help="TUM file of the marker's poses")
    ta.add_argument("--step-mm", type=_positive, default=5.0, help="commanded step (default 5 mm)")
    ta.add_argument("--velocity-threshold-mm-s", type=_positive, default=0.5,
                    help="speed below which the marker counts as still (default 0.5 mm/s)")
    ta.add_argument("--min-segment-s", type=_positive, default=0.5, help="shortest still segment (default 0.5 s)")
    ta.add_argument("--out", required=True, help="folder for tracker_accuracy.md/.json/.png")
    ta.set_defaults(func=_analyze_tracker_accuracy)

    rp = asub.add_parser("reprojection", help="hand-eye result judged by reprojecting the board corners")
    rp.add_argument("x", nargs="+", metavar="X.yaml", help="hand-eye result(s) T_marker_cam; several are compared")
    rp.add_argument("--camera", required=True, help="camera YAML (ROS camera_calibration)")
    rp.add_argument("--board", required=True, help="board YAML")
    rp.add_argument("--target", required=True, help="transform YAML of the board in the tracker frame")
    rp.add_argument("--poses", required=True, help="TUM of the camera marker's poses at the frame times (sync pair)")
    rp.add_argument("--frames", required=True, help="CSV with file,frame_time (as video deinterlace writes)")
    rp.add_argument("--overlays", type=_int_in(0, 10 ** 6), default=6, help="overlay images to write (default 6)")
    rp.add_argument("--out", required=True, help="report folder")
    rp.set_defaults(func=_analyze_reprojection)

    ssub = _group(sub, "sync", "tracker–video time alignment and frame pairing")
    se = ssub.add_parser("estimate", help="time offset by cross-correlating angular speeds")
    se.add_argument("tracker", help="TUM file of the tracker's poses")
    se.add_argument("video", help="TUM file of the video-derived poses (target pose per frame, by PnP)")
    se.add_argument("--max-offset-s", type=_bounded(0, 3600), default=0.5, help="lag window ± (default 0.5 s)")
    se.add_argument("--min-overlap-s", type=_bounded(0, 10 ** 7), default=5.0,
                    help="shortest overlap of the two streams a lag may rest on (default 5 s)")
    se.add_argument("--plot", help="PNG of the correlation and the aligned speeds")
    se.add_argument("-o", "--output", help="YAML with offset_s (and its 1σ, peak correlation) to write")
    se.set_defaults(func=_sync_estimate)
    sp = ssub.add_parser("pair", help="the tracker pose (slerp) at every frame time + offset")
    sp.add_argument("tracker", help="TUM file of the tracker's poses (stamp-0 lines = hidden)")
    sp.add_argument("frames", help="CSV with a frame_time column (or one time per line)")
    sp.add_argument("--offset-s", type=_finite, required=True, help="from 'sync estimate': tracker time = frame time + offset")
    sp.add_argument("--max-gap-s", type=_positive, default=None, help="largest tracker gap bridged (default 2.5 samples)")
    sp.add_argument("-o", "--output", required=True, help="TUM of paired poses at the frame times")
    sp.add_argument("--index", required=True, help="frame index CSV (frame_index, frame_time, tracker_time, status)")
    sp.set_defaults(func=_sync_pair)

    vsub = _group(sub, "video", "video tools")
    de = vsub.add_parser("deinterlace", help="detect interlacing and deinterlace by line interpolation")
    de.add_argument("source", help="image folder, video file, or .bag (with --topic)")
    de.add_argument("--topic", help="image topic when SOURCE is a bag")
    de.add_argument("--fps", type=_positive, help="frame rate (default: the video's, else 30)")
    de.add_argument("--start-time", type=_positive, metavar="S",
                    help="time of the first frame of a folder or video file, s (default one frame period, "
                         "time = start + index / fps; never 0, which a TUM stamp means as 'not visible')")
    de.add_argument("--keep", choices=["top", "bottom"], default="top", help="field to keep (default top: even lines)")
    de.add_argument("--split-fields", action="store_true", help="write both fields as frames at their own times")
    de.add_argument("--bottom-first", action="store_true", help="the bottom field is exposed first")
    de.add_argument("--detect-only", action="store_true", help="only report per-frame verdicts")
    de.add_argument("--threshold", type=_positive, default=1.5, help="comb ratio above which a frame is interlaced")
    de.add_argument("--out", required=True, help="output folder")
    de.set_defaults(func=_video_deinterlace)

    bp = vsub.add_parser("board-poses", help="the board's pose in the camera per frame (PnP), as TUM")
    bp.add_argument("source", help="frames CSV (file,frame_time) or a folder of images")
    bp.add_argument("--camera", required=True, help="camera YAML")
    bp.add_argument("--board", required=True, help="board YAML")
    bp.add_argument("--fps", type=_positive, default=30.0, help="frame rate for a folder (time = start + index / fps)")
    bp.add_argument("--start-time", type=_positive, metavar="S",
                    help="time of the first image of a folder, s (default one frame period; never 0, which a TUM "
                         "stamp means as 'not visible')")
    bp.add_argument("-o", "--output", required=True, help="TUM of T_cam_board at the frame times")
    bp.set_defaults(func=_video_board_poses)

    bsub = _group(sub, "bag", "ROS 1 bag tools")
    be = bsub.add_parser("export", help="PoseStamped topics of a bag as TUM files (one per tool)")
    be.add_argument("bag", help="ROS 1 bag")
    be.add_argument("--topic", action="append", help="a pose topic to export (repeatable; default: all)")
    be.add_argument("--out", required=True, help="folder for <Tool>.tum")
    be.set_defaults(func=_bag_export)

    ssn = _group(sub, "session", "build a labelled session from recordings and calibrations")
    sb = ssn.add_parser("build", help="session.yaml + T_cam_obj per frame from tracker TUMs, hand-eye and registrations")
    sb.add_argument("spec", help="session spec YAML (see pipelines/session_build.py)")
    sb.add_argument("--out", required=True, help="session folder to write")
    sb.set_defaults(func=_session_build)

    rn = sub.add_parser("render", help="masks, depth and 6-DoF labels aligned to a session's frames")
    rn.add_argument("session", help="session.yaml (or its folder)")
    rn.add_argument("--out", required=True, help="output folder (per camera: mask/, depth/, labels.json)")
    rn.add_argument("--backend", choices=["pyrender", "raycast"], default="pyrender",
                    help="pyrender on OSMesa (default) or open3d raycasting (no GL)")
    rn.add_argument("--camera", help="camera key (default: all)")
    rn.add_argument("--overlays", type=_int_in(0, 10 ** 6), default=0, help="write N overlay PNGs (mask contours on the frame)")
    rn.add_argument("--lod-tolerance", type=_bounded(0.0, 100.0, low_open=False), default=0.25, metavar="PX",
                    help="levels of detail of the pyrender backend: coarser meshes where their distance to the full "
                         "mesh projects to at most PX pixels (default 0.25; 0: full meshes)")
    rn.set_defaults(func=_render)

    rf = sub.add_parser("refine", help="refine each frame's object poses by aligning the rendered silhouettes to the "
                                       "frames (region-based, both stereo views, the chain's pose as prior)")
    rf.add_argument("session", help="session.yaml (or its folder)")
    rf.add_argument("--out", required=True, help="folder for the refined session, refine.csv, covariances and report")
    rf.add_argument("--objects", nargs="+", help="objects to refine (default: all)")
    prior = rf.add_mutually_exclusive_group()
    prior.add_argument("--chain", help="chain YAML (as `analyze chain` reads it, camera → object): its first-order "
                                       "covariance is the prior")
    rf.add_argument("--prior-sigma-mm", type=_bounded(0.0, 1e3), default=0.3, metavar="MM",
                    help="per-axis σ of the chain's translation (default 0.3; ignored with --chain)")
    rf.add_argument("--prior-sigma-deg", type=_bounded(0.0, 90.0), default=0.2, metavar="DEG",
                    help="per-axis σ of the chain's rotation (default 0.2; ignored with --chain)")
    rf.add_argument("--smooth", nargs="?", type=_bounded(0.0, 1e3), const=1.0, default=0.0, metavar="FRAMES",
                    help="average the refined corrections over neighbouring frames (Gaussian σ, default 1 frame)")
    rf.add_argument("--time-window", type=_int_in(0, 1000), default=4, metavar="FRAMES",
                    help="half-width of the quadratic fit over neighbouring frames that each pose is fused with "
                         "where the image measured it less well than the fit predicts it (e.g. a drill's roll "
                         "about its axis; default 4, 0: none)")
    rf.add_argument("--motion-sigma-mm", type=_bounded(0.0, 1e3), default=0.05, metavar="MM",
                    help="per-axis σ of the motion about that quadratic (default 0.05)")
    rf.add_argument("--motion-sigma-deg", type=_bounded(0.0, 90.0), default=0.05, metavar="DEG",
                    help="per-axis σ of the rotation about that quadratic (default 0.05)")
    views = rf.add_mutually_exclusive_group()
    views.add_argument("--stereo", action="store_true", default=None,
                       help="require the session's stereo rig (default: use it when the session has one)")
    views.add_argument("--mono", dest="stereo", action="store_false", help="refine each camera alone")
    rf.add_argument("--no-progress", action="store_true", help="no progress bar")
    rf.set_defaults(func=_refine)

    pk = sub.add_parser("package", help="render labels for a session and write one HDF5 training set")
    pk.add_argument("session", nargs="+", help="session.yaml (or its folder); several: packaged on Dask")
    pk.add_argument("-o", "--output", required=True,
                    help="HDF5 file to write (train.h5); with several sessions or --scheduler: the output folder "
                         "(per session a master <session folder>.h5 and its shards)")
    pk.add_argument("--compression", choices=["gzip", "lzf", "blosc-lz4", "zstd", "none"], default="gzip",
                    help="gzip (default: level 1 with shuffle, any HDF5 reader), lzf, blosc-lz4 / zstd (readers "
                         "need hdf5plugin), none")
    pk.add_argument("--shard-frames", type=_int_in(1, 10 ** 9), help="write shards of N frames plus a virtual-dataset master")
    pk.add_argument("--resume", action="store_true", help="continue an interrupted run")
    pk.add_argument("--backend", choices=["pyrender", "raycast"], default="pyrender", help="label renderer")
    pk.add_argument("--lod-tolerance", type=_bounded(0.0, 100.0, low_open=False), default=0.25, metavar="PX",
                    help="levels of detail of the pyrender backend: coarser meshes where their distance to the full "
                         "mesh projects to at most PX pixels (default 0.25; 0: full meshes)")
    pk.add_argument("--workers", type=_int_in(1, 4096), metavar="N",
                    help="label worker processes (default: the cores but one, at most one per 100 frames; "
                         "1: everything in one process)")
    pk.add_argument("--rectify", metavar="STEREO_YAML",
                    help="store rectified frames (R1/P1, R2/P2 of this stereo YAML) with labels rendered for the "
                         "rectified cameras (K = P[:, :3], no distortion)")
    pk.add_argument("--scheduler", metavar="ADDRESS",
                    help="Dask scheduler to run on (tcp://host:8786); default with several sessions: a LocalCluster "
                         "on this machine")
    pk.add_argument("--dask-workers", type=_int_in(1, 4096), metavar="N",
                    help="worker processes of the LocalCluster (default: the cores)")
    pk.add_argument("--frames-per-task", type=_int_in(1, 10 ** 9), default=300, metavar="N",
                    help="on Dask: frames of one camera per task and shard (default 300)")
    pk.add_argument("--no-progress", action="store_true", help="no progress bar")
    pk.set_defaults(func=_package)

    dsub = _group(sub, "dataset", "inspect, verify and export HDF5 training sets")
    di = dsub.add_parser("info", help="layout, counts, sizes, conventions")
    di.add_argument("path")
    di.set_defaults(func=_dataset_info)
    dv = dsub.add_parser("verify", help="shapes, NaN, quaternions, mask ids, every chunk readable (exit 2 if broken)")
    dv.add_argument("path")
    dv.set_defaults(func=_dataset_verify)
    db = dsub.add_parser("export-bop", help="write the BOP layout (models, scene_camera/gt/gt_info, rgb, depth, mask_visib)")
    db.add_argument("path")
    db.add_argument("--out", required=True, help="BOP dataset folder")
    db.add_argument("--camera", help="camera key (default: all)")
    db.add_argument("--split", type=_plain_name, default="train", help="split name (default train)")
    db.add_argument("--format", choices=["png", "jpg"], default="png", help="rgb image format")
    db.add_argument("--depth-scale", type=_bounded(0, 1e6), default=0.1, help="mm per depth PNG unit (default 0.1)")
    dm = db.add_mutually_exclusive_group()
    dm.add_argument("--session", help="session.yaml (or folder) the file was packaged from: its meshes become "
                                      "models/obj_XXXXXX.ply (mm) + models_info.json")
    dm.add_argument("--mesh", action="append", metavar="NAME=FILE",
                    help="an object's mesh file, in the units the file recorded (repeat for every object)")
    db.add_argument("--undistort", action="store_true",
                    help="remap images, depth and masks to the pinhole camera with the same K (cam_K)")
    db.set_defaults(func=_dataset_export_bop)

    _add_extensions(sub)
    return p


def _naming_inputs(e, args):
    """The message of ``e``, led by the command's input files when it names none of the command's
    paths (an algorithm's error, e.g. collinear points or too few poses, says what is wrong, not
    where)."""
    from .errors import FileFormatError
    text = str(e)
    if isinstance(e, FileFormatError):
        return text
    ins = list(dict.fromkeys(v for d, val in vars(args).items() if d not in OUTPUT_DESTS and d != "func"
                             for v in _paths(val) if Path(v).is_file() or Path(v).is_dir()))
    named = ins + [v for d in OUTPUT_DESTS for v in _paths(getattr(args, d, None))]
    if not ins or any(v in text or str(Path(v).resolve()) in text for v in named):
        return text
    return f"{', '.join(ins)}: {text}"


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"warning: {message}", file=sys.stderr)


def main(argv=None):
    args = build_parser().parse_args(argv)
    warnings.showwarning = _show_warning
    try:
        check_output_paths(args)
    except AmbfppError as e:
        print(f"ambfpp: error: {e}", file=sys.stderr)
        return 2
    try:
        rc = args.func(args)
    except AmbfppError as e:
        print(f"ambfpp: error: {_naming_inputs(e, args)}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"ambfpp: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 2
    return rc or 0


if __name__ == "__main__":
    sys.exit(main())
