"""``ambfpp demo``: the whole chain on the synthetic rig session, judged against its ground truth.

The sample session (:mod:`pipelines.samples.rig_session`: a tracker, a stereo microscope with a
marker, a drill, a phantom and a pointer, recorded as ROS 1 bags; generated on first use and
cached) is processed with the public command line only, one ``ambfpp`` call per step:

 1. ``bag export``            tracker topics → TUM, per sequence
 2. ``video deinterlace``     calibration (detect only), hand-eye and drilling videos
 3. ``calibrate stereo``      intrinsics, distortion, T_left_right (from the calibration bag)
 4. ``video board-poses``     the fixed board in the moving left camera (hand-eye sequence)
 5. ``sync estimate``         tracker–video clock offset from the angular speeds
 6. ``sync pair``             microscope marker pose at every hand-eye frame
 7. ``calibrate hand-eye``    X = T_microscopemarker_left
 8. ``calibrate pivot``       pointer tip and drill tip
 9. ``register digitize``     pointer tip points on the phantom, in its marker's frame
10. ``register phantom``      T_phantommarker_phantom (ICP, multi-start)
11. ``session build``         T_cam_obj per drilling frame for both cameras
12. ``render``                masks, depth, keypoints + overlays on the real frames
13. ``package`` / ``dataset verify``   the HDF5 training set
14. the chain sensitivity (``analyze chain``'s first-order propagation) that predicts the drill
    pose error and says which link limits it;
15. end-to-end: the drill's packaged labels against the true poses (and that prediction), masks
    against masks rendered from the true poses through the true camera;
16. the point-cloud route, X without the hand-eye sweep: ``register stereo-surface`` (the still
    stereo view of the phantom → a cloud in the left camera), ``register surface`` (→
    T_left_phantom), ``calibrate hand-eye-from-phantom`` (X from the microscope marker, the
    phantom registration and T_left_phantom), beside the hand-eye X and the truth.
17. ``refine``: the drill's poses refined against the stereo frames (region-based, with the chain's
    covariance as the prior), as recorded and with added chain noise, against the truth.

Each stage's result is compared with the ground truth and with its own predicted uncertainty;
``report.md`` and ``report.html`` (with the plots and overlays) go to the output folder, and a
summary table is printed. Reference figures: the reference tracked-microscope system reports
0.6 mm tool translation error and about 1 mm / 1° pose error; our targets are median ≤ 0.3 mm,
≤ 0.3° and mask IoU ≥ 0.97.
"""

import contextlib
import html
import io
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..errors import AmbfppError
from .haptic_tracker import SAMPLE_DIR

LEFT_TOPIC = "/microscope/left/image_raw/compressed"
RIGHT_TOPIC = "/microscope/right/image_raw/compressed"
TARGETS = {"translation_median_mm": 0.3, "rotation_median_deg": 0.3, "iou_median": 0.97}
REFERENCE = {"tool_translation_mm": 0.6, "pose_mm": 1.0, "pose_deg": 1.0}


@dataclass
class Stage:
    """One step of the demo: its commands, a table of figures (rows of quantity, ours, error vs
    truth, predicted 1σ, reference figure), images (paths relative to the report) and notes."""

    title: str
    commands: list = field(default_factory=list)
    rows: list = field(default_factory=list)
    images: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    seconds: float = 0.0


def load_generator():
    """The sample-session generator module, :mod:`pipelines.samples.rig_session`."""
    from . import rig_session
    return rig_session


class _Runner:
    """Runs ``ambfpp`` commands in-process, logs their output, times the stages."""

    def __init__(self, out, echo):
        self.out, self.echo = out, echo
        self.stages = []
        self.log = out / "commands.log"
        self.log.write_text("")

    def cli(self, stage, *argv):
        from ..cli import main
        argv = [os.fspath(a) if isinstance(a, Path) else str(a) for a in argv]
        here = os.path.abspath(self.out)               # paths shown relative to the report
        topics = {"--topic", "--left-topic", "--right-topic"}
        shown = "ambfpp " + " ".join(os.path.relpath(os.path.abspath(a), here)
                                     if os.sep in a and not (k and argv[k - 1] in topics) else a
                                     for k, a in enumerate(argv))
        stage.commands.append(shown)
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(argv)
        text = out.getvalue()
        # progress bars redraw with \r: keep their last state in the log
        errors = "\n".join(line.split("\r")[-1] for line in err.getvalue().splitlines())
        with self.log.open("a") as f:
            f.write(f"$ {shown}\n{text}{errors}\n\n")
        if rc:
            raise AmbfppError(f"demo stage '{stage.title}' failed: {shown}\n{(text + errors).strip()}")
        return text

    @contextlib.contextmanager
    def stage(self, title):
        st = Stage(title)
        n = len(self.stages) + 1
        self.echo(f"[{n:2d}] {title} …")
        t0 = time.perf_counter()
        yield st
        st.seconds = time.perf_counter() - t0
        self.stages.append(st)
        self.echo(f"     done in {st.seconds:.1f} s")


def _sigmas(cov):
    """(σ translation mm, σ rotation °) of a 6×6 covariance: √trace of each block."""
    if cov is None:
        return float("nan"), float("nan")
    cov = np.asarray(cov)
    return float(np.sqrt(np.trace(cov[:3, :3])) * 1e3), float(np.degrees(np.sqrt(np.trace(cov[3:, 3:]))))


def _transform_rows(label, T_est, T_true, cov=None):
    from ..geometry import pose_error
    s_t, s_r = _sigmas(cov)
    dt, dr = pose_error(T_est, T_true)
    return [(f"{label} translation", f"{np.linalg.norm(T_est[:3, 3]) * 1e3:.3f} mm (‖t‖)",
             f"{dt * 1e3:.3f} mm", f"{s_t:.3f} mm", "—"),
            (f"{label} rotation", "", f"{np.degrees(dr):.4f}°", f"{s_r:.4f}°", "—")]


def _fmt(v, spec):
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


# --------------------------------------------------------------------------- the stages
def _stage_export(run, ses, work):
    with run.stage("export the tracker streams (bag export)") as st:
        for seq in ("pivot_pointer", "pivot_drill", "digitization", "handeye", "drilling", "surface"):
            run.cli(st, "bag", "export", ses / f"{seq}.bag", "--out", work / "tracker" / seq)
        n = sum(1 for _ in (work / "tracker").rglob("*.tum"))
        st.rows.append(("TUM files written", str(n), "", "", ""))
        st.notes.append("Hidden samples (header stamp 0, the Atracsys bridge's 'not visible') are left out and "
                        "counted in each file's header comment.")


def _stage_stereo(run, ses, work, gt):
    from ..io import read_camera_yaml, read_transform_yaml
    with run.stage("stereo calibration (calibrate stereo)") as st:
        out = work / "calib"
        text = run.cli(st, "video", "deinterlace", ses / "calibration.bag", "--topic", LEFT_TOPIC, "--detect-only",
                       "--out", work / "video" / "calibration_left")
        st.notes.append("Calibration frames: " + text.strip().splitlines()[0]
                        + " — the board stood still at each station, so the frames are used as recorded.")
        run.cli(st, "calibrate", "stereo", ses / "calibration.bag", "--left-topic", LEFT_TOPIC,
                "--right-topic", RIGHT_TOPIC, "--board", ses / "board.yaml", "--refine-intrinsics", "--out", out)
        report = json.loads((out / "report.json").read_text())
        for k, side in enumerate(("left", "right")):
            m = read_camera_yaml(out / f"{side}.yaml")
            K_true = np.array(gt["cameras"][side]["K"], float)
            std = report["cameras"][k].get("std_intrinsics", {})
            for name, (i, j) in (("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2))):
                st.rows.append((f"{side} {name}", f"{m.K[i, j]:.2f} px", f"{m.K[i, j] - K_true[i, j]:+.3f} px",
                                f"{std[name]:.3f} px" if name in std else "", ""))
        rec = read_transform_yaml(out / "T_left_right.yaml")
        T_true = np.array(gt["T_left_right"], float)
        st.rows.append(("stereo RMS reprojection", f"{rec.residuals['stereo_rms_px']:.3f} px", "", "",
                        "0.45 px (OpenCV sample pairs, plain OpenCV)"))
        st.rows.append(("baseline", f"{np.linalg.norm(rec.matrix[:3, 3]) * 1e3:.3f} mm",
                        f"{(np.linalg.norm(rec.matrix[:3, 3]) - np.linalg.norm(T_true[:3, 3])) * 1e3:+.3f} mm", "", ""))
        st.rows += _transform_rows("T_left_right", rec.matrix, T_true, rec.covariance)
        if (out / "per_view_errors.png").exists():
            st.images.append(os.path.relpath(out / "per_view_errors.png", run.out))


def _stage_deinterlace(run, ses, work, seq, sides=("left",)):
    with run.stage(f"deinterlace the {seq} video (video deinterlace)") as st:
        for side in sides:
            text = run.cli(st, "video", "deinterlace", ses / f"{seq}.bag", "--topic",
                           LEFT_TOPIC if side == "left" else RIGHT_TOPIC, "--out", work / "video" / f"{seq}_{side}")
            st.rows.append((f"{side} frames", text.strip().splitlines()[0], "", "", ""))
    return {side: work / "video" / f"{seq}_{side}" / "frames.csv" for side in sides}


def _stage_hand_eye(run, ses, work, gt, frames_csv):
    from ..io import read_transform_yaml
    with run.stage("time alignment and hand-eye (board-poses, sync estimate/pair, calibrate hand-eye)") as st:
        eye = work / "handeye" / "T_left_board.tum"
        run.cli(st, "video", "board-poses", frames_csv, "--camera", work / "calib" / "left.yaml",
                "--board", ses / "board.yaml", "-o", eye)
        marker = work / "tracker" / "handeye" / "Microscope.tum"
        run.cli(st, "sync", "estimate", marker, eye, "--max-offset-s", "0.15", "--min-overlap-s", "3", "--plot", work / "handeye" / "offset.png",
                "-o", work / "handeye" / "offset.yaml")
        off = yaml.safe_load((work / "handeye" / "offset.yaml").read_text())
        st.rows.append(("tracker–video offset", f"{off['offset_s'] * 1e3:+.2f} ms",
                        f"{(off['offset_s'] - gt['offset_s']) * 1e3:+.3f} ms",
                        _fmt(off["offset_std_s"] * 1e3, ".3f") + " ms" if off["offset_std_s"] is not None
                        else "— (too short for block estimates)", ""))
        st.images.append(os.path.relpath(work / "handeye" / "offset.png", run.out))
        hand = work / "handeye" / "T_tracker_microscope_marker.tum"
        run.cli(st, "sync", "pair", marker, frames_csv, "--offset-s", repr(off["offset_s"]), "-o", hand,
                "--index", work / "handeye" / "paired.csv")
        X = work / "calib" / "X_microscope_marker_left.yaml"
        run.cli(st, "calibrate", "hand-eye", hand, eye, "-o", X, "--parent", "microscope_marker", "--child", "left")
        rec = read_transform_yaml(X)
        st.rows += _transform_rows("X = T_marker_left", rec.matrix, np.array(gt["X_microscope_marker_left"], float),
                                   rec.covariance)
    return off["offset_s"]


def _stage_pivots(run, work, gt):
    from ..io import read_transform_yaml
    with run.stage("pivot calibration of the pointer and the drill (calibrate pivot)") as st:
        for tool, key in (("Pointer", "pointer_tip"), ("Drill", "drill_tip_marker")):
            out = work / "calib" / f"{tool.lower()}_tip.yaml"
            run.cli(st, "calibrate", "pivot", work / "tracker" / f"pivot_{tool.lower()}" / f"{tool}.tum",
                    "-o", out, "--tool-frame", f"{tool.lower()}_marker")
            rec = read_transform_yaml(out)
            tip_true = np.array(gt[key], float)
            err = np.linalg.norm(rec.matrix[:3, 3] - tip_true) * 1e3
            sig = np.sqrt(np.trace(rec.covariance[:3, :3])) * 1e3 if rec.covariance is not None else float("nan")
            rms = rec.residuals.get("inliers_rms_distance_m")
            st.rows.append((f"{tool} tip", f"{np.linalg.norm(rec.matrix[:3, 3]) * 1e3:.2f} mm from the marker",
                            f"{err:.3f} mm", f"{sig:.3f} mm",
                            "1.09 mm residual of scikit-surgery's RANSAC (real pointer data)" if tool == "Pointer" else ""))
            if rms is not None:
                st.notes.append(f"{tool}: RMS distance of the pivot residuals over the inlier poses {rms * 1e3:.3f} mm.")


def _stage_phantom(run, ses, work, gt):
    from ..io import read_transform_yaml
    from ..registration.phantom import load_mesh
    with run.stage("phantom registration (register digitize, register phantom)") as st:
        pts = work / "registration" / "phantom_points.csv"
        digitize = ("register", "digitize", work / "tracker" / "digitization" / "Pointer.tum",
                    "--tip", work / "calib" / "pointer_tip.yaml",
                    "--reference", work / "tracker" / "digitization" / "Phantom.tum")
        landmarks = ses / "digitization" / "landmarks.csv"
        surface = ses / "digitization" / "surface.csv"
        run.cli(st, *digitize, *(("--windows", surface) if surface.exists() else ()), "-o", pts)
        out = work / "registration" / "T_phantommarker_phantom.yaml"
        if landmarks.exists():                   # touches of named landmarks: the start of ICP
            pairs = work / "registration" / "landmark_pairs.csv"
            run.cli(st, *digitize, "--windows", landmarks, "--model-points", ses / "cad" / "phantom_landmarks.csv",
                    "-o", pairs)
            start = ("--landmarks", pairs)
            st.notes.append("ICP starts from the landmark touches (pointer resting on named points, windows from "
                            "the recording's foot-pedal events), then fits the traced surface.")
        else:                                    # no landmarks: a denser multi-start search
            start = ("--n-starts", "400")
        text = run.cli(st, "register", "phantom", pts, ses / "meshes" / "phantom.stl", "--mesh-units", "mm",
                       *start, "-o", out)
        st.notes.append(text.strip().splitlines()[0])
        rec = read_transform_yaml(out)
        T_true = np.array(gt["T_phantommarker_phantom"], float)
        st.rows += _transform_rows("T_phantommarker_phantom", rec.matrix, T_true, rec.covariance)
        V = np.asarray(load_mesh(ses / "meshes" / "phantom.stl", units="mm").vertices)
        d = (V @ rec.matrix[:3, :3].T + rec.matrix[:3, 3]) - (V @ T_true[:3, :3].T + T_true[:3, 3])
        st.rows.append(("surface displacement over the mesh", "", f"{np.sqrt((d ** 2).sum(1).mean()) * 1e3:.3f} mm RMS",
                        "", ""))
    return out


def _stage_surface(run, ses, work, gt, reg):
    """The point-cloud route (issue 16) with the demo's own stereo calibration and registration."""
    from ..io import read_transform_yaml
    if not (ses / "surface").is_dir():
        return
    with run.stage("point-cloud route: X from the stereo surface (register stereo-surface, register surface, "
                   "calibrate hand-eye-from-phantom)") as st:
        d, calib = work / "surface", work / "calib"
        cloud, T_lp = d / "cloud.ply", d / "T_left_phantom.yaml"
        text = run.cli(st, "register", "stereo-surface", ses / "surface" / "left", ses / "surface" / "right",
                       "--stereo", calib / "stereo.yaml", "--camera-left", calib / "left.yaml",
                       "--camera-right", calib / "right.yaml", "--preview", d / "preview.png", "-o", cloud)
        st.notes.append(text.strip().splitlines()[-1])
        if (d / "preview.png").exists():
            st.images.append(os.path.relpath(d / "preview.png", run.out))
        text = run.cli(st, "register", "surface", cloud, ses / "meshes" / "phantom.stl", "--mesh-units", "mm",
                       "--parent", "left", "-o", T_lp)
        st.notes.append(text.strip().splitlines()[0])
        rec = read_transform_yaml(T_lp)
        seq = gt["sequences"]["surface"]
        st.rows += _transform_rows("T_left_phantom (stereo surface)", rec.matrix, np.array(seq["T_left_phantom"], float),
                                   rec.covariance)
        X_he, X = calib / "X_microscope_marker_left.yaml", calib / "X_from_phantom.yaml"
        tracker = work / "tracker" / "surface"
        run.cli(st, "calibrate", "hand-eye-from-phantom", "--rig", tracker / "Microscope.tum",
                "--phantom-marker", tracker / "Phantom.tum", "--registration", reg, "--surface", T_lp,
                "--hand-eye", X_he, "--parent", "microscope_marker", "--child", "left", "-o", X)
        X_true = np.array(gt["X_microscope_marker_left"], float)
        rec = read_transform_yaml(X)
        st.rows += _transform_rows("X from the phantom", rec.matrix, X_true, rec.covariance)
        he = read_transform_yaml(X_he)
        st.rows += _transform_rows("X from the hand-eye sweep", he.matrix, X_true, he.covariance)
        st.notes.append("Both routes use the demo's own stereo calibration; the point-cloud route needs no board "
                        "sweep, only a still view of the phantom. Its error includes the stereo calibration's "
                        "(baseline and focal length scale the depth), the phantom registration's and the "
                        "tracker's; the reference system reports 0.2 mm phantom pose error for its learned stereo "
                        "(ICP baselines 0.7 mm).")


def _stage_session(run, ses, work, gt, offset, frames, reg):
    with run.stage("drilling session: poses at every frame (session build)") as st:
        kp = yaml.safe_load((ses / "cad" / "drill_keypoints.yaml").read_text())
        spec = {
            "name": "sample_drilling", "offset_s": float(offset),
            "rig": {"marker": "tracker/drilling/Microscope.tum", "hand_eye": "calib/X_microscope_marker_left.yaml",
                    "static": True},
            "cameras": {"left": {"camera": "calib/left.yaml", "frames": os.path.relpath(frames["left"], work)},
                        "right": {"camera": "calib/right.yaml", "frames": os.path.relpath(frames["right"], work),
                                  "T_rig_camera": "calib/T_left_right.yaml"}},
            "stereo": "calib/stereo.yaml",
            "objects": {
                "drill": {"mesh": os.path.relpath(ses / "meshes" / "drill.stl", work), "units": "mm", "id": 1,
                          "keypoints": {k: [float(x) for x in v] for k, v in kp.items()},
                          "marker": "tracker/drilling/Drill.tum",
                          "marker_to_object": os.path.relpath(ses / "cad" / "drill_marker_to_mesh.yaml", work)},
                "phantom": {"mesh": os.path.relpath(ses / "meshes" / "phantom.stl", work), "units": "mm", "id": 2,
                            "marker": "tracker/drilling/Phantom.tum",
                            "marker_to_object": os.path.relpath(reg, work)}}}
        spec_path = work / "session_spec.yaml"
        spec_path.write_text(yaml.safe_dump(spec, sort_keys=False))
        text = run.cli(st, "session", "build", spec_path, "--out", work / "session")
        for line in text.strip().splitlines()[1:]:
            st.notes.append(line.strip())
        st.notes.append("The microscope stood on its stand during drilling (`rig.static`): its marker pose is the "
                        "mean of its samples, which divides the tracker's rotation noise — magnified by the working "
                        "distance — by √N.")
    return work / "session" / "session.yaml"


def _stage_labels(run, work, session_yaml):
    with run.stage("labels and training set (render, package, dataset verify)") as st:
        run.cli(st, "render", session_yaml, "--out", work / "render", "--overlays", "10")
        h5 = work / "train.h5"
        text = run.cli(st, "package", session_yaml, "-o", h5, "--no-progress")
        st.rows.append(("training set", text.strip().splitlines()[-1] if text.strip() else str(h5), "", "", ""))
        text = run.cli(st, "dataset", "verify", h5)
        st.rows.append(("dataset verify", text.strip().splitlines()[0], "", "", ""))
        from ..session import read_session
        ses_read = read_session(session_yaml)
        for cam in ("left", "right"):                 # two overlays per camera with the drill in view
            with_drill = set(np.flatnonzero(np.isfinite(ses_read.cameras[cam].poses["drill"][:, 0, 0])))
            shots = [p for p in sorted((work / "render" / cam / "overlay").glob("*.png"))
                     if p.stem.isdigit() and int(p.stem) in with_drill]
            st.images += [os.path.relpath(p, run.out) for p in shots[:: max(len(shots) // 2, 1)][:2]]
    return h5


def _truth_tum(path):
    from ..io import read_tum
    tr = read_tum(path)
    return tr.times, tr.T


def _stage_end_to_end(run, ses, work, gt, h5, session_yaml, predicted):
    from ..analysis.end_to_end import evaluate_labels
    with run.stage("end-to-end accuracy of the packaged labels") as st:
        results = {}
        for cam in ("left", "right"):
            truth = {o: _truth_tum(ses / "ground_truth" / f"drilling_{cam}_{o}.tum") for o in ("drill", "phantom")}
            results[cam] = evaluate_labels(h5, truth, session_yaml, camera=cam,
                                           truth_camera=ses / "ground_truth" / f"{cam}.yaml")
        figs = {}
        for cam, per in results.items():
            for obj, acc in per.items():
                s = acc.stats()
                figs[(cam, obj)] = s
                p_t, p_r = predicted[cam] if obj == "drill" else ("", "")
                st.rows.append((f"{cam} {obj} translation", f"{acc.n_compared} frames",
                                f"median {s['translation_median_mm']:.3f} / p95 {s['translation_p95_mm']:.3f} mm",
                                f"{p_t:.3f} mm RMS" if p_t != "" else "",
                                f"{REFERENCE['tool_translation_mm']} mm (reference system)" if obj == "drill" else ""))
                st.rows.append((f"{cam} {obj} rotation", "",
                                f"median {s['rotation_median_deg']:.3f} / p95 {s['rotation_p95_deg']:.3f}°",
                                f"{p_r:.3f}° RMS" if p_r != "" else "",
                                f"~{REFERENCE['pose_deg']}° (reference system)" if obj == "drill" else ""))
                if acc.keypoint:
                    st.rows.append((f"{cam} {obj} {acc.keypoint}", "",
                                    f"median {s['keypoint_median_mm']:.3f} / p95 {s['keypoint_p95_mm']:.3f} mm", "", ""))
                st.rows.append((f"{cam} {obj} mask IoU", "", f"median {s['iou_median']:.4f} / p5 {s['iou_p5']:.4f}", "", ""))
        fig = _error_figure(results, run.out / "end_to_end.png")
        st.images.append(os.path.relpath(fig, run.out))
    return figs


def _error_figure(results, path):
    from ..report import save_figure
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for cam, per in results.items():
        acc = per["drill"]
        axes[0].plot(acc.times - acc.times[0], acc.translation_mm, ".-", label=f"{cam}")
        axes[1].plot(acc.times - acc.times[0], acc.rotation_deg, ".-", label=f"{cam}")
        axes[2].plot(acc.times - acc.times[0], acc.iou, ".-", label=f"{cam}")
    for ax, title, target in zip(axes, ("drill translation error (mm)", "drill rotation error (°)", "drill mask IoU"),
                                 (TARGETS["translation_median_mm"], TARGETS["rotation_median_deg"], TARGETS["iou_median"])):
        ax.axhline(target, color="k", ls="--", lw=0.8, label="target")
        ax.set_title(title)
        ax.set_xlabel("time in the drilling sequence (s)")
        ax.legend()
    return save_figure(fig, path)


def _stage_chain(run, work, gt):
    """First-order shares of the drill pose error per link (issue-3 chain analysis)."""
    from ..calibration.chain import ChainLink, analyze_chain
    from ..geometry import pose_covariance
    from ..io import read_camera_yaml, read_transform_yaml, read_tum
    with run.stage("which link limits the drill pose (analyze chain)") as st:
        noise = gt.get("tracker_noise", {})
        s_t = float(noise.get("translation_sigma_m_per_axis", 3e-5))
        s_r = float(noise.get("rotation_sigma_rad_per_axis", np.radians(0.015)))
        tool_cov = pose_covariance(s_t, s_r)
        mic = read_tum(work / "tracker" / "drilling" / "Microscope.tum")
        drill = read_tum(work / "tracker" / "drilling" / "Drill.tum")
        X = read_transform_yaml(work / "calib" / "X_microscope_marker_left.yaml")
        links = [ChainLink(X.matrix, X.covariance if X.covariance is not None else np.zeros((6, 6)),
                           name="hand-eye X (calibrate hand-eye)", inverse=True),
                 ChainLink(mic.T[0], tool_cov / max(len(mic.T), 1), name="microscope marker (tracker, mean of the static samples)",
                           inverse=True),
                 ChainLink(drill.T[len(drill.T) // 2], tool_cov, name="drill marker (tracker, one sample)")]
        a = analyze_chain(links, n_samples=0)
        total = sum(c.target_covariance for c in a.contributions)
        LR = read_transform_yaml(work / "calib" / "T_left_right.yaml")
        right = analyze_chain([ChainLink(LR.matrix, LR.covariance if LR.covariance is not None else np.zeros((6, 6)),
                                         name="stereo T_left_right", inverse=True), *links], n_samples=0)
        for c in a.contributions:
            st.rows.append((c.name, f"{100 * c.share_translation:.0f} % of translation variance",
                            f"{100 * c.share_rotation:.0f} % of rotation variance",
                            f"{np.sqrt(np.trace(c.target_covariance)) * 1e3:.3f} mm", ""))
        st.rows.append(("rigid chain, all links", "", "", f"{np.sqrt(np.trace(total)) * 1e3:.3f} mm at the drill origin", ""))
        # the camera model is no rigid link: a focal length off by δf/f scales PnP depths, so the
        # hand-eye X and every label inherit a depth error of about (δf/f)·z
        std = json.loads((work / "calib" / "report.json").read_text())["cameras"][0].get("std_intrinsics", {})
        z = np.median(read_tum(work / "session" / "poses" / "left_drill.tum").T[:, 2, 3])
        fx = read_camera_yaml(work / "calib" / "left.yaml").K[0, 0]
        depth_sd = std.get("fx", float("nan")) / fx * z
        st.rows.append(("left focal length (calibrate stereo)", f"σ_fx/fx = {100 * std.get('fx', float('nan')) / fx:.3f} %",
                        "", f"{depth_sd * 1e3:.3f} mm along the optical axis at z = {z * 1e3:.0f} mm", ""))
        shares = {c.name: np.trace(c.target_covariance) for c in a.contributions}
        shares["left focal length (calibrate stereo)"] = depth_sd ** 2
        worst = max(shares, key=shares.get)
        st.notes.append(f"Largest predicted contribution to the drill's translation error: {worst}. The first-order "
                        "chain analysis (Barfoot–Furgale) covers the rigid links; the focal-length line is the depth "
                        "scale error that a calibrated camera passes on to PnP, the hand-eye X and the labels.")

        def predicted(analysis):              # (RMS translation mm, RMS rotation °), focal depth added
            cov_p = sum(c.target_covariance for c in analysis.contributions)
            cov_r = sum(c.pose_covariance[3:, 3:] for c in analysis.contributions)
            return (float(np.sqrt(np.trace(cov_p) + depth_sd ** 2) * 1e3), float(np.degrees(np.sqrt(np.trace(cov_r)))))
        return worst, {"left": predicted(a), "right": predicted(right)}




def haptic_tracker_evaluation(out_dir, sample_dir=SAMPLE_DIR) -> str:
    """Evaluate affine and rigid haptic → tracker registration on the recorded sample set
    (:data:`pipelines.samples.haptic_tracker.SAMPLE_DIR`, package data; the issue-2 check, run as the demo's last stage).

    Writes ``out_dir/haptic_tracker/{affine,rigid}/`` reports (fit-on-all and leave-one-group-out),
    the fitted ``T_tracker_haptic_affine.yaml`` and ``summary.md``. Returns the summary text.
    The error against ground truth is the RMS over the sample's true points of
    ‖T_fit(p) − T_true(p)‖, which no noise enters.
    """
    from ..io import atomic_write, read_point_pairs, read_transform_yaml, write_transform_yaml
    from ..registration import evaluate_groups, register_points
    from ..report import write_group_report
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


# --------------------------------------------------------------------------- report
def _markdown(stages, summary_rows, ses, total_s):
    lines = ["# AMBF++ demo: the whole chain on the sample rig session", "",
             f"Session: `{ses}` (synthetic, seeded; ground truth beside it). Total time {total_s:.0f} s.", "",
             "## Summary", "", *summary_rows, ""]
    for i, st in enumerate(stages, 1):
        lines += [f"## {i}. {st.title}", "", f"{st.seconds:.1f} s.", ""]
        if st.commands:
            lines += ["```", *st.commands, "```", ""]
        if st.rows:
            lines += ["| quantity | result | error vs ground truth | predicted 1σ | reference |",
                      "|---|---|---|---|---|"]
            lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in st.rows]
            lines.append("")
        lines += [f"- {n}" for n in st.notes]
        if st.notes:
            lines.append("")
        lines += [f"![{Path(im).stem}]({im})" for im in st.images]
        if st.images:
            lines.append("")
    return "\n".join(lines)


def _html(stages, summary, ses, total_s, notes=()):
    esc = html.escape

    def table(header, rows):
        out = ["<table><tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr>"]
        out += ["<tr>" + "".join(f"<td>{esc(str(c))}</td>" for c in r) + "</tr>" for r in rows]
        return "\n".join(out + ["</table>"])
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>AMBF++ demo report</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:left}"
             "th{background:#eee}pre{background:#f6f6f6;padding:.5em;overflow-x:auto}img{max-width:100%;"
             "border:1px solid #ccc;margin:4px 0}.fail{color:#b00}.ok{color:#070}</style></head><body>",
             "<h1>AMBF++ demo: the whole chain on the sample rig session</h1>",
             f"<p>Session: <code>{esc(str(ses))}</code> (synthetic, seeded; ground truth beside it). "
             f"Total time {total_s:.0f} s.</p>", "<h2>Summary</h2>", table(*summary),
             *(f"<p>{esc(n.replace('**', ''))}</p>" for n in notes)]
    for i, st in enumerate(stages, 1):
        parts.append(f"<h2>{i}. {esc(st.title)}</h2><p>{st.seconds:.1f} s.</p>")
        if st.commands:
            parts.append("<pre>" + esc("\n".join(st.commands)) + "</pre>")
        if st.rows:
            parts.append(table(("quantity", "result", "error vs ground truth", "predicted 1σ", "reference"), st.rows))
        if st.notes:
            parts.append("<ul>" + "".join(f"<li>{esc(n)}</li>" for n in st.notes) + "</ul>")
        parts += [f"<img src='{esc(im)}' alt='{esc(Path(im).stem)}'>" for im in st.images]
    parts.append("</body></html>")
    return "\n".join(parts)


def _summary(figs, limiting):
    header = ("camera / object", "translation median (mm)", "p95 (mm)", "rotation median (°)", "p95 (°)",
              "tip median (mm)", "IoU median", "targets met")
    rows = []
    met_all = True
    for (cam, obj), s in figs.items():
        met = "—"
        if obj == "drill":
            ok = (s["translation_median_mm"] <= TARGETS["translation_median_mm"]
                  and s["rotation_median_deg"] <= TARGETS["rotation_median_deg"] and s["iou_median"] >= TARGETS["iou_median"])
            met_all &= ok
            met = "yes" if ok else "NO"
        rows.append((f"{cam} / {obj}", _fmt(s["translation_median_mm"], ".3f"), _fmt(s["translation_p95_mm"], ".3f"),
                     _fmt(s["rotation_median_deg"], ".3f"), _fmt(s["rotation_p95_deg"], ".3f"),
                     _fmt(s["keypoint_median_mm"], ".3f"), _fmt(s["iou_median"], ".4f"), met))
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]
    md += ["", f"Targets (drill): median ≤ {TARGETS['translation_median_mm']} mm and ≤ {TARGETS['rotation_median_deg']}°, "
           f"mask IoU ≥ {TARGETS['iou_median']}; the reference system reports {REFERENCE['tool_translation_mm']} mm tool "
           f"translation error and about {REFERENCE['pose_mm']} mm / {REFERENCE['pose_deg']}° pose error."]
    if not met_all:
        md.append(f"Not met: the link with the largest share of the drill's error is **{limiting}** (chain analysis).")
    return md, (header, rows), met_all


def run_demo(out_dir, session_dir=None, echo=print) -> dict:
    """Run the whole chain on the sample session and write ``out_dir/report.md`` and
    ``report.html`` (plots and overlays beside them; the intermediate files under
    ``out_dir/work``; every command's output in ``commands.log``).

    out_dir: output folder (replaced). session_dir: an existing sample session (default: the
    cached one, generated on first use, about 40 s). echo: progress printer. Returns a dict with ``summary`` (Markdown), ``figures`` {(camera, object):
    stats}, ``targets_met`` and the report paths.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    if out.exists():
        shutil.rmtree(out)
    work = out / "work"
    work.mkdir(parents=True)
    run = _Runner(out, echo)
    with run.stage("sample session (pipelines.samples.rig_session, cached)") as st:
        gen = load_generator()
        if session_dir is None:
            session_dir = gen.ensure_sample_session()
        ses = Path(session_dir).resolve()
        st.rows.append(("session folder", str(ses), "", "", ""))
    gt = yaml.safe_load((ses / "ground_truth.yaml").read_text())
    _stage_export(run, ses, work)
    _stage_stereo(run, ses, work, gt)
    frames_he = _stage_deinterlace(run, ses, work, "handeye")
    offset = _stage_hand_eye(run, ses, work, gt, frames_he["left"])
    _stage_pivots(run, work, gt)
    reg = _stage_phantom(run, ses, work, gt)
    _stage_surface(run, ses, work, gt, reg)
    frames_dr = _stage_deinterlace(run, ses, work, "drilling", sides=("left", "right"))
    session_yaml = _stage_session(run, ses, work, gt, offset, frames_dr, reg)
    h5 = _stage_labels(run, work, session_yaml)
    limiting, predicted = _stage_chain(run, work, gt)
    figs = _stage_end_to_end(run, ses, work, gt, h5, session_yaml, predicted)
    from .refine_demo import stage_refine
    stage_refine(run, ses, work, gt, session_yaml)
    with run.stage("haptic → tracker registration (recorded sample, register evaluate)") as st:
        text = haptic_tracker_evaluation(out)
        st.rows += [tuple(c.strip() for c in line.strip("|").split("|"))[:5] for line in text.splitlines()
                    if line.startswith("| affine") or line.startswith("| rigid")]
        st.notes.append("Columns: method, groups, fit-all median, CV median, CV mean (mm); reference "
                        "(Cashbaugh–Kitts affine): median 0.1417 mm. Full report: haptic_tracker/summary.md.")
    total = time.perf_counter() - t0
    md_summary, html_summary, met = _summary(figs, limiting)
    from ..io import atomic_write
    report_md = atomic_write(out / "report.md", _markdown(run.stages, md_summary, ses, total))
    report_html = atomic_write(out / "report.html", _html(run.stages, html_summary, ses, total,
                                                          [ln for ln in md_summary if ln and not ln.startswith("|")]))
    atomic_write(out / "summary.json", json.dumps(
        {"figures": {f"{c}/{o}": s for (c, o), s in figs.items()}, "targets": TARGETS, "targets_met": met,
         "limiting_link": limiting, "seconds": total,
         "stages": [{"title": s.title, "seconds": s.seconds} for s in run.stages]}, indent=2))
    return {"summary": "\n".join(md_summary), "figures": figs, "targets_met": met, "report_md": report_md,
            "report_html": report_html, "seconds": total, "work": work}


def main_text(result: dict) -> str:
    """What ``ambfpp demo`` prints: the summary table and where the report is."""
    return "\n".join([result["summary"], "", f"report: {result['report_md']} (and {result['report_html'].name}); "
                      f"{result['seconds']:.0f} s"])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(print(main_text(run_demo(sys.argv[1] if len(sys.argv) > 1 else "out/demo"))))
