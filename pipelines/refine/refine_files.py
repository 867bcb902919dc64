"""``ambfpp refine``: a session in, a session with image-refined poses and a report out.

For every frame and every object asked for, :func:`pipelines.refine.region.refine_pose` starts
at the session's (the tracker chain's) pose and aligns the object's silhouette, rendered by the
label renderer (:class:`pipelines.render.labels.LabelRenderer`: the same masks, depth and
visibility as the labels), to the frame. With a stereo YAML in the session (and two cameras
it names) both views are used at once: the pose refined is T_left_obj and the right camera sees
T_right_left · T_left_obj; without one each camera is refined alone. The prior is the chain's
covariance of T_cam_obj: per-axis σ (``prior_sigma_mm``, ``prior_sigma_deg``) or the first-order
covariance of a chain YAML (``chain``; :func:`pipelines.calibration.chain.analyze_chain`, the
chain running from the camera to the object frame). Each refined pose is then fused with the
prediction of its neighbours in time (:func:`pipelines.refine.temporal.smooth_in_time`), which
takes over where the image measured little (a drill's roll about its axis).

Output folder::

    session.yaml                 the input session with refined poses (cameras, frames, meshes and
                                 stereo YAML are the input's files, referenced by relative path)
    poses/<camera>_<object>.tum  T_cam_obj per frame: refined, or the chain's where kept
    covariance/<camera>_<object>.npy   (F, 6, 6) float64 covariance of each frame's pose (m², rad²;
                                 pipelines.geometry perturbation in the camera frame; the prior where
                                 kept; NaN where the object is absent)
    refine.csv                   per frame and object (below)
    report.md, corrections.png   summary and the corrections over time

refine.csv columns: ``frame, time, object, status`` (refined / kept / absent), ``reason``,
``correction_mm``, ``correction_deg`` (size of the image's correction to the chain pose, also
where it was not applied), ``dx_mm, dy_mm, dz_mm, rx_deg, ry_deg, rz_deg`` (its components,
reference camera axes), ``mahalanobis`` (under the prior), ``n_lines``, ``contrast``,
``good_share``, ``variance_factor``, ``sigma_mm``, ``sigma_deg`` (√trace of the translation /
rotation blocks of the written covariance), ``iou_before_<cam>``, ``iou_after_<cam>`` (the
rendered mask at the chain's / the refined pose, before the fusion over time, which moves it along
directions the silhouette hardly sees, against the frame's own segmentation: pixels
whose colour posterior p_f > 0.5 under the colour models taken at the chain's pose, inside the
object's rectangle grown by ``band_px``), ``seconds``.
"""

import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import geometry
from .region import RefineError, RegionParams, View, posterior_image, rebuilt_rows, refine_pose
from .temporal import MOTION_SIGMA_DEG, MOTION_SIGMA_MM, TIME_WINDOW, motion_covariance, smooth_in_time

#: default prior: the chain noise the issue names (0.3 mm, 0.2° per axis)
PRIOR_SIGMA_MM = 0.3
PRIOR_SIGMA_DEG = 0.2


@dataclass
class RefineResult:
    """Result of :func:`refine_session`: the output folder and session.yaml, ``rows`` (one dict
    per frame and object, the columns of refine.csv), ``pairs`` (camera groups refined together),
    ``seconds`` (total) and ``frame_seconds`` (per refined frame and object)."""

    out_dir: Path
    session_yaml: Path
    rows: list
    pairs: list
    seconds: float
    frame_seconds: list = field(default_factory=list)

    def counts(self, obj=None):
        """{status: count} over the rows (of one object)."""
        out = {"refined": 0, "kept": 0, "absent": 0}
        for r in self.rows:
            if obj is None or r["object"] == obj:
                out[r["status"]] += 1
        return out

    def lines(self):
        """Human-readable lines, as ``ambfpp refine`` prints them."""
        out = []
        for obj in dict.fromkeys(r["object"] for r in self.rows):
            c = self.counts(obj)
            rows = [r for r in self.rows if r["object"] == obj and r["status"] == "refined"]
            med_t = np.median([r["correction_mm"] for r in rows]) if rows else float("nan")
            med_r = np.median([r["correction_deg"] for r in rows]) if rows else float("nan")
            out.append(f"{obj}: {c['refined']} frames refined, {c['kept']} kept (chain pose, flagged), "
                       f"{c['absent']} absent; median correction {med_t:.3f} mm, {med_r:.3f}°")
        ms = 1e3 * np.median(self.frame_seconds) if self.frame_seconds else float("nan")
        views = " + ".join("/".join(p) for p in self.pairs)
        out.append(f"views {views}; {ms:.0f} ms per frame and object (median); {self.seconds:.1f} s in all "
                   f"-> {self.out_dir}")
        return out


def prior_covariance(prior_sigma_mm=PRIOR_SIGMA_MM, prior_sigma_deg=PRIOR_SIGMA_DEG, chain=None) -> np.ndarray:
    """The prior covariance (6, 6) of T_cam_obj (m², rad²; geometry perturbation): the first-order
    covariance of the chain YAML ``chain`` (:func:`pipelines.calibration.chain.analyze_chain`;
    the chain should run from the camera to the object frame), else diag of the per-axis σ."""
    if chain is not None:
        from ..calibration.chain import analyze_chain
        from ..calibration.chain_files import load_chain
        ch = load_chain(chain)
        cov = analyze_chain(ch.links, target=ch.target_m, n_samples=0).covariance
        if np.any(np.linalg.eigvalsh(0.5 * (cov + cov.T)) <= 0):
            raise RefineError(f"{chain}: the chain's covariance is singular (an exact direction); the prior "
                              "needs every direction uncertain: give each link's σ, or use --prior-sigma-mm/-deg")
        return cov
    s_t, s_r = float(prior_sigma_mm), float(prior_sigma_deg)
    if not (math.isfinite(s_t) and math.isfinite(s_r) and s_t > 0 and s_r > 0):
        raise RefineError(f"prior sigmas must be finite and > 0, got {prior_sigma_mm} mm, {prior_sigma_deg}°")
    return geometry.pose_covariance(s_t * 1e-3, math.radians(s_r))


def _stereo_pair(session):
    """(left key, right key, T_right_left) of the session's stereo YAML, or None without one."""
    st = session.stereo
    if not st:
        return None
    keys = list(session.cameras)
    by_name = {session.cameras[k].model.name: k for k in keys}
    left = by_name.get(str(st.get("left_camera", ""))) or ("left" if "left" in keys else None)
    right = by_name.get(str(st.get("right_camera", ""))) or ("right" if "right" in keys else None)
    if left is None or right is None or left == right:
        raise RefineError(f"session {session.name}: the stereo YAML names cameras {st.get('left_camera')!r} and "
                          f"{st.get('right_camera')!r}, which are not two of its cameras ({', '.join(keys)})")
    a, b = session.cameras[left], session.cameras[right]
    if len(a) != len(b) or np.max(np.abs(a.times - b.times), initial=0.0) > 1e-6:
        raise RefineError(f"session {session.name}: cameras {left} and {right} do not share their frame times "
                          f"({len(a)} and {len(b)} frames); a stereo refinement needs frame pairs")
    return left, right, np.asarray(st["T_right_left"], dtype=np.float64)


def _seg_iou(mask, seg, rect):
    """IoU of two bool images inside rect (x0, y0, x1, y1); NaN when both are empty there."""
    x0, y0, x1, y1 = rect
    a, b = mask[y0:y1, x0:x1], seg[y0:y1, x0:x1]
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else float("nan")


def _rect(masks, grow, W, H):
    ys, xs = np.nonzero(np.logical_or.reduce(masks))
    if xs.size == 0:
        return None
    return (max(int(xs.min()) - grow, 0), max(int(ys.min()) - grow, 0), min(int(xs.max()) + 1 + grow, W),
            min(int(ys.max()) + 1 + grow, H))


def refine_session(session_yaml, out_dir, objects=None, prior_sigma_mm=PRIOR_SIGMA_MM, prior_sigma_deg=PRIOR_SIGMA_DEG,
                   chain=None, smoothing=0.0, stereo=None, progress=True, params=None, backend="pyrender",
                   frames=None, lod_tolerance_px=None, time_window=TIME_WINDOW, motion_sigma_mm=MOTION_SIGMA_MM,
                   motion_sigma_deg=MOTION_SIGMA_DEG) -> RefineResult:
    """Refine the poses of ``objects`` (default: all) of a session against its frames.

    session_yaml: session.yaml (or its folder); out_dir: output folder (layout in the module
    docstring; must not be the session's own folder); prior_sigma_mm / prior_sigma_deg: per-axis
    σ of the chain's pose, or ``chain``: a chain YAML whose first-order covariance is the prior;
    smoothing: σ in frames of a Gaussian average of the refined corrections over neighbouring
    refined frames (0: none; for chain errors that change slowly, e.g. calibration); stereo:
    True requires the stereo rig (RefineError without one), False refines each camera alone,
    None uses the rig when the session has one; params: :class:`RegionParams`; backend: the
    label renderer's; frames: frame indices to refine (default all; the others keep the chain's
    poses); lod_tolerance_px: the label renderer's level-of-detail tolerance (None: the labels'
    :data:`pipelines.render.labels.LOD_TOLERANCE_PX`; 0: always the full meshes; on the sample
    session both give the same drill silhouettes, 0 is slower); time_window: half-width (frames) of
    the neighbourhood whose quadratic fit each refined pose is fused with, direction by direction
    by their covariances (:func:`pipelines.refine.temporal.smooth_in_time`; 0: none);
    motion_sigma_mm, motion_sigma_deg: per-axis σ of the motion about that quadratic. Returns
    :class:`RefineResult`.
    """
    from ..io import atomic_write, npy_bytes, read_session_doc, write_tum
    from ..render.labels import LOD_TOLERANCE_PX, LabelRenderer, cached_camera_plan, check_inputs
    from ..render.overlay import read_frame
    from ..session import read_session, write_session_yaml
    t_start = time.perf_counter()
    params = params or RegionParams()
    session = read_session(session_yaml)
    out = Path(out_dir)
    if out.resolve() == Path(session.root).resolve():
        raise RefineError(f"{out_dir}: is the input session's folder; write the refined session elsewhere")
    names = list(session.objects)
    objects = list(names if objects is None else objects)
    for o in objects:
        if o not in session.objects:
            raise RefineError(f"no object {o!r} in session {session.name} (objects: {', '.join(names)})")
    pair = _stereo_pair(session) if stereo is not False else None
    if stereo and pair is None:
        raise RefineError(f"session {session.name} has no stereo YAML (key 'stereo'): a stereo refinement needs the "
                          "rig; add the stereo YAML of `ambfpp calibrate stereo` or refine each camera alone")
    if pair:
        groups = [(pair[0], pair[1])] + [(k,) for k in session.cameras if k not in pair[:2]]
        T_cam_ref = {pair[0]: np.eye(4), pair[1]: pair[2]}
    else:
        groups = [(k,) for k in session.cameras]
        T_cam_ref = {k: np.eye(4) for k in session.cameras}
    cov_prior = prior_covariance(prior_sigma_mm, prior_sigma_deg, chain)
    meshes = check_inputs(session)                       # frames exist and have the camera's size; meshes read
    renderer = LabelRenderer.from_session(session, backend, meshes=meshes,
                                          lod_tolerance_px=LOD_TOLERANCE_PX if lod_tolerance_px is None else lod_tolerance_px)
    plans = {k: cached_camera_plan(c.model, c.rectified).result() for k, c in session.cameras.items()}
    Rimg = {}
    for k, p in plans.items():
        R = np.eye(4)
        R[:3, :3] = p.R
        Rimg[k] = R
    poses = {k: {n: c.poses[n].copy() for n in names} for k, c in session.cameras.items()}
    covs = {k: {n: np.full((len(c), 6, 6), np.nan) for n in names} for k, c in session.cameras.items()}
    for k, c in session.cameras.items():
        for n in names:
            ok = np.all(np.isfinite(c.poses[n]), axis=(1, 2))
            covs[k][n][ok] = cov_prior
    rows, frame_seconds, corrections, row_of = [], [], {}, {}
    from tqdm import tqdm
    n_frames = {g: len(session.cameras[g[0]]) for g in groups}
    todo = {g: (range(n_frames[g]) if frames is None else [i for i in frames if 0 <= i < n_frames[g]]) for g in groups}
    bar = tqdm(total=sum(len(v) for v in todo.values()), disable=not progress, file=sys.stderr, unit="frame",
               desc="refine")
    try:
        for grp in groups:
            ref = grp[0]
            for i in todo[grp]:
                images = {}
                for k in grp:
                    images[k] = read_frame(session.cameras[k].files[i])
                for obj in objects:
                    rows.append(_refine_one(session, grp, ref, i, obj, names, images, poses, covs, plans, Rimg,
                                            T_cam_ref, cov_prior, renderer, params, frame_seconds, corrections))
                    row_of[(grp, obj, i)] = rows[-1]
                bar.update(1)
    finally:
        bar.close()
        renderer.close()
    if smoothing and smoothing > 0:
        _smooth(rows, corrections, poses, session, groups, T_cam_ref, float(smoothing))
    if time_window:
        Q = motion_covariance(motion_sigma_mm, motion_sigma_deg)
        for grp in groups:
            for obj in objects:
                keys = sorted(i for (g, o, i) in corrections if g == grp and o == obj)
                if not keys:
                    continue
                T = np.array([T_cam_ref[grp[0]] @ poses[grp[0]][obj][i] for i in keys])
                C = np.array([corrections[(grp, obj, i)][1] for i in keys])
                T2, C2 = smooth_in_time(np.array(keys), T, C, int(time_window), Q,      # reference camera frame
                                        times=session.cameras[grp[0]].times[keys])
                for n, i in enumerate(keys):
                    _store(poses, covs, grp, obj, i, T2[n], C2[n], T_cam_ref)
                    row_of[(grp, obj, i)].update(_sigmas(C2[n]))
    # ---- write the refined session
    out.mkdir(parents=True, exist_ok=True)
    (out / "poses").mkdir(exist_ok=True)
    (out / "covariance").mkdir(exist_ok=True)
    new = read_session_doc(session_yaml)
    new["poses"] = {}
    for k, c in session.cameras.items():
        new["poses"][k] = {}
        for n in names:
            ok = np.all(np.isfinite(poses[k][n]), axis=(1, 2))
            if not ok.any():
                continue
            path = out / "poses" / f"{k}_{n}.tum"
            write_tum(path, c.times[ok], poses[k][n][ok],
                      comment=f"T_{k}_{n}: refined by ambfpp refine where refine.csv says so, else the chain's pose")
            new["poses"][k][n] = os.fspath(path.resolve())
            atomic_write(out / "covariance" / f"{k}_{n}.npy", npy_bytes(covs[k][n]))
    out_yaml = write_session_yaml(out / "session.yaml", new)
    result = RefineResult(out, Path(out_yaml), rows, [tuple(g) for g in groups], time.perf_counter() - t_start,
                          frame_seconds)
    _write_report(result, session, list(session.cameras))          # its summary line gives the time so far
    result.seconds = time.perf_counter() - t_start
    return result


def _refine_one(session, grp, ref, i, obj, names, images, poses, covs, plans, Rimg, T_cam_ref, cov_prior, renderer,
                params, frame_seconds, corrections):
    """Refine one object in one frame of one camera group; update poses/covs; return the CSV row."""
    k_obj = names.index(obj)
    oid = session.objects[obj].id
    T_prior = poses[ref][obj][i].copy()
    row = {"frame": int(i), "time": float(session.cameras[ref].times[i]), "object": obj, "status": "absent",
           "reason": "no pose in this frame"}
    present = all(np.all(np.isfinite(poses[k][obj][i])) for k in grp)
    if not present:
        return row
    t0 = time.perf_counter()
    views = [View(images[k], plans[k].K, plans[k].dist, Rimg[k] @ T_cam_ref[k], k, rebuilt_rows(images[k]) if
                  params.kept_rows_only else None) for k in grp]
    cache = {}

    def render(T):
        out = []
        for k in grp:
            P = np.stack([poses[k][n][i] for n in names])
            P[k_obj] = T_cam_ref[k] @ T
            lab = renderer.render(plans[k], P, k, i)
            out.append((lab.mask, lab.depth))
        cache[T.tobytes()] = out
        return out

    res = refine_pose(views, T_prior, cov_prior, render, oid, params)
    frame_seconds.append(time.perf_counter() - t0)
    done = list(cache.values())               # renders in call order: first at the prior, last at the estimate
    renders_prior = done[0]
    renders_after = done[-1] if res.refined else done[0]
    d = res.correction
    row.update({"status": "refined" if res.refined else "kept", "reason": res.reason,
                "correction_mm": float(np.linalg.norm(d[:3]) * 1e3), "correction_deg": float(np.degrees(np.linalg.norm(d[3:]))),
                "dx_mm": d[0] * 1e3, "dy_mm": d[1] * 1e3, "dz_mm": d[2] * 1e3,
                "rx_deg": math.degrees(d[3]), "ry_deg": math.degrees(d[4]), "rz_deg": math.degrees(d[5]),
                "mahalanobis": res.mahalanobis, "n_lines": int(sum(res.n_lines)), "contrast": res.contrast,
                "good_share": res.good_share, "variance_factor": res.variance_factor, **_sigmas(res.covariance)})
    for v, model, (ids0, _), (ids1, _) in zip(views, res.prior_models, renders_prior, renders_after):
        m0, m1 = ids0 == oid, ids1 == oid
        H, W = m0.shape
        rect = _rect([m0, m1], int(params.band_px), W, H)
        if rect is None:
            row[f"iou_before_{v.name}"] = row[f"iou_after_{v.name}"] = float("nan")
            continue
        seg = posterior_image(v.image, model.h_f, model.h_b, params.bins, rect) > 0.5
        row[f"iou_before_{v.name}"] = _seg_iou(m0, seg, rect)
        row[f"iou_after_{v.name}"] = _seg_iou(m1, seg, rect)
    row["seconds"] = frame_seconds[-1]
    if res.refined:
        corrections[(grp, obj, i)] = (d, res.covariance)
        _store(poses, covs, grp, obj, i, res.T, res.covariance, T_cam_ref)
    return row


def _sigmas(cov):
    """refine.csv's sigma_mm / sigma_deg: √trace of the translation / rotation blocks of a covariance."""
    return {"sigma_mm": float(np.sqrt(np.trace(cov[:3, :3])) * 1e3),
            "sigma_deg": float(np.degrees(np.sqrt(np.trace(cov[3:, 3:]))))}


def _store(poses, covs, grp, obj, i, T_ref_obj, cov_ref, T_cam_ref):
    """Write a pose of the group's reference frame and its covariance into every camera of the group."""
    B = np.zeros((6, 6))
    for k in grp:
        R = T_cam_ref[k][:3, :3]
        poses[k][obj][i] = T_cam_ref[k] @ T_ref_obj
        B[:3, :3], B[3:, 3:] = R, R
        covs[k][obj][i] = B @ cov_ref @ B.T


def _smooth(rows, corrections, poses, session, groups, T_cam_ref, sigma):
    """Replace each refined correction by the Gaussian-weighted (σ = ``sigma`` frames, ±3σ) mean
    of the refined corrections around it, applied to the chain's pose again."""
    for grp in groups:
        ref = grp[0]
        for obj in session.objects:
            keys = sorted(i for (g, o, i) in corrections if g == grp and o == obj)
            if len(keys) < 2:
                continue
            idx = np.array(keys)
            D = np.array([corrections[(grp, obj, i)][0] for i in keys])
            for i in keys:
                w = np.exp(-0.5 * ((idx - i) / sigma) ** 2) * (np.abs(idx - i) <= 3 * sigma)
                d = (w[:, None] * D).sum(axis=0) / w.sum()
                T = geometry.perturb(session.cameras[ref].poses[obj][i], d)
                for k in grp:
                    poses[k][obj][i] = T_cam_ref[k] @ T
            done = set(keys)
            for r in rows:
                if r["object"] == obj and r["status"] == "refined" and r["frame"] in done:
                    r["reason"] = f"refined, smoothed (σ {sigma:g} frames)"


def _write_report(result, session, cameras):
    """refine.csv, corrections.png and report.md in the output folder."""
    from ..io import atomic_write
    from ..report import save_figure
    cols = ["frame", "time", "object", "status", "reason", "correction_mm", "correction_deg", "dx_mm", "dy_mm",
            "dz_mm", "rx_deg", "ry_deg", "rz_deg", "mahalanobis", "n_lines", "contrast", "good_share",
            "variance_factor", "sigma_mm", "sigma_deg"]
    cols += [f"{w}_{k}" for k in cameras for w in ("iou_before", "iou_after")] + ["seconds"]

    def fmt(v, col=""):
        if col == "time" and isinstance(v, float):
            return f"{v:.6f}"
        if isinstance(v, float):
            return "" if not math.isfinite(v) else f"{v:.6g}"
        return str(v).replace(",", ";")
    lines = [",".join(cols)] + [",".join(fmt(r.get(c, ""), c) for c in cols) for r in result.rows]
    atomic_write(result.out_dir / "refine.csv", "\n".join(lines) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    objs = list(dict.fromkeys(r["object"] for r in result.rows))
    fig, axes = plt.subplots(len(objs) or 1, 2, figsize=(11, 3.2 * max(len(objs), 1)), squeeze=False)
    for a, obj in zip(axes, objs):
        rs = [r for r in result.rows if r["object"] == obj and r["status"] != "absent"]
        for status, marker in (("refined", "o"), ("kept", "x")):
            sel = [r for r in rs if r["status"] == status]
            t = [r["time"] - result.rows[0]["time"] for r in sel]
            a[0].plot(t, [r["correction_mm"] for r in sel], marker, label=status)
            a[1].plot(t, [r["correction_deg"] for r in sel], marker, label=status)
        a[0].set_title(f"{obj}: image correction to the chain pose (mm)")
        a[1].set_title(f"{obj}: image correction (°)")
        for ax in a:
            ax.set_xlabel("time in the session (s)")
            ax.legend()
    fig.tight_layout()
    save_figure(fig, result.out_dir / "corrections.png")
    plt.close(fig)
    md = [f"# Pose refinement: {session.name}", "", *[f"- {ln}" for ln in result.lines()], "",
          "| object | status | frames | median correction (mm) | median correction (°) | median IoU before | "
          "median IoU after |", "|---|---|---|---|---|---|---|"]
    ref_cam = result.pairs[0][0] if result.pairs else cameras[0]
    for obj in objs:
        for status in ("refined", "kept"):
            rs = [r for r in result.rows if r["object"] == obj and r["status"] == status]
            if not rs:
                continue

            def med(key):
                v = [r.get(key, float("nan")) for r in rs]
                v = [x for x in v if isinstance(x, float) and math.isfinite(x)]
                return f"{np.median(v):.4f}" if v else "—"
            md.append(f"| {obj} | {status} | {len(rs)} | {med('correction_mm')} | {med('correction_deg')} | "
                      f"{med('iou_before_' + ref_cam)} | {med('iou_after_' + ref_cam)} |")
    kept = [r for r in result.rows if r["status"] == "kept"]
    if kept:
        md += ["", "Frames where the chain's pose was kept (flagged):", ""]
        md += [f"- frame {r['frame']} {r['object']}: {r['reason']}" for r in kept]
    md += ["", "![corrections](corrections.png)", "",
           "IoU: the rendered mask against the frame's own colour segmentation (p_f > 0.5) in the object's "
           f"rectangle, camera {ref_cam}. Per-frame figures: refine.csv; covariances: covariance/*.npy."]
    atomic_write(result.out_dir / "report.md", "\n".join(md) + "\n")


# --------------------------------------------------------------------------- evaluation helpers
def add_chain_noise(session_yaml, out_dir, obj, sigma_mm, sigma_deg, seed=0) -> Path:
    """Write a copy of a session whose poses of ``obj`` carry extra chain noise: per frame a
    perturbation δ ~ N(0, diag(σ_t², σ_φ²)) (:func:`pipelines.geometry.perturb`, in the first
    camera's frame; the stereo YAML's T_right_left carries it to the right camera, other cameras
    get their own draw) with ``numpy.random.default_rng(seed)``. For measuring what refinement
    removes (the demo, the benchmark, the tests). Returns the new session.yaml."""
    from ..io import read_session_doc, write_tum
    from ..session import read_session, write_session_yaml
    session = read_session(session_yaml)
    if obj not in session.objects:
        raise RefineError(f"no object {obj!r} in session {session.name} (objects: {', '.join(session.objects)})")
    out = Path(out_dir)
    (out / "poses").mkdir(parents=True, exist_ok=True)
    new = read_session_doc(session_yaml)
    rng = np.random.default_rng(seed)
    sig = np.r_[[float(sigma_mm) * 1e-3] * 3, [math.radians(float(sigma_deg))] * 3]
    pair = _stereo_pair(session)
    keys = list(session.cameras)
    ref = pair[0] if pair else keys[0]
    F = len(session.cameras[ref])
    deltas = rng.normal(size=(F, 6)) * sig
    for k in keys:
        c = session.cameras[k]
        T = c.poses[obj].copy()
        ok = np.all(np.isfinite(T), axis=(1, 2))
        if pair and k == pair[1]:
            Tl = session.cameras[ref].poses[obj]
            okl = np.all(np.isfinite(Tl), axis=(1, 2)) & ok
            T[okl] = pair[2] @ geometry.perturb(Tl[okl], deltas[okl])
        elif k == ref:
            T[ok] = geometry.perturb(T[ok], deltas[ok])
        else:
            T[ok] = geometry.perturb(T[ok], rng.normal(size=(int(ok.sum()), 6)) * sig)
        if ok.any():
            p = out / "poses" / f"{k}_{obj}.tum"
            write_tum(p, c.times[ok], T[ok], comment=f"T_{k}_{obj} with added noise {sigma_mm} mm / {sigma_deg} deg, "
                                                      f"seed {seed}")
            new["poses"][k][obj] = os.fspath(p.resolve())
    return Path(write_session_yaml(out / "session.yaml", new))


def accuracy_vs_truth(session_yaml, obj, truth, truth_cameras=None, masks=True, backend="pyrender",
                      point=None) -> dict:
    """Errors of a session's poses of ``obj`` against true poses, per camera.

    truth: {camera key: TUM of the true T_cam_obj at the frame times}; truth_cameras: {camera
    key: camera YAML of the true camera} (masks are rendered from the true poses through it, the
    session's through its own camera; default: the session's). Returns {camera: dict of arrays
    ``frames``, ``translation_mm``, ``rotation_deg``, ``rotation_perp_deg`` (the rotation error
    without its component about the object's z axis — the axis of a surface of revolution such
    as the drill), ``point_mm`` (the displacement of ``point`` (3,) m in the object frame, e.g. the
    drill's tip; NaN without one) and ``iou`` (NaN without masks)}."""
    from ..analysis.end_to_end import pose_errors
    from ..io import read_camera_yaml, read_tum
    from ..io.tum import poses_at_times
    from ..render.labels import LabelRenderer, cached_camera_plan
    from ..session import read_session
    session = read_session(session_yaml)
    if obj not in session.objects:
        raise RefineError(f"no object {obj!r} in session {session.name}")
    names = list(session.objects)
    k_obj = names.index(obj)
    out = {}
    renderer = LabelRenderer.from_session(session, backend) if masks else None
    try:
        for cam, tum in truth.items():
            c = session.cameras[cam]
            tr = read_tum(tum)
            Tt = poses_at_times(c.times, tr.times, tr.T, 1e-6)
            T = c.poses[obj]
            ok = np.all(np.isfinite(T), axis=(1, 2)) & np.all(np.isfinite(Tt), axis=(1, 2))
            fr = np.flatnonzero(ok)
            dt, dr, pt = pose_errors(T[ok], Tt[ok], point)
            d = geometry.pose_delta(T[ok], Tt[ok])[:, 3:]
            ax = Tt[ok][:, :3, 2]
            perp = d - ax * np.sum(ax * d, axis=1, keepdims=True)
            iou = np.full(len(fr), np.nan)
            if masks:
                plan = cached_camera_plan(c.model, c.rectified).result()
                tplan = cached_camera_plan(read_camera_yaml(truth_cameras[cam])).result() \
                    if truth_cameras and cam in truth_cameras else plan
                only = np.full((len(names), 4, 4), np.nan)
                for j, i in enumerate(fr):
                    a, b = only.copy(), only.copy()
                    a[k_obj], b[k_obj] = T[i], Tt[i]
                    m1 = renderer.render(plan, a).mask == session.objects[obj].id
                    m2 = renderer.render(tplan, b).mask == session.objects[obj].id
                    u = np.count_nonzero(m1 | m2)
                    iou[j] = np.count_nonzero(m1 & m2) / u if u else np.nan
            pt = pt * 1e3 if pt is not None else np.full(len(fr), np.nan)
            out[cam] = {"frames": fr, "translation_mm": dt * 1e3, "rotation_deg": np.degrees(dr), "point_mm": pt,
                        "rotation_perp_deg": np.degrees(np.linalg.norm(perp, axis=1)), "iou": iou}
    finally:
        if renderer is not None:
            renderer.close()
    return out
