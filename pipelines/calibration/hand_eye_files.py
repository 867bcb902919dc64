"""Hand-eye calibration from files (the ``calibrate hand-eye`` workflow): two TUM pose files in,
transform YAML out, with every method's residual side by side on request.

Files: the hand file holds T_base_hand (robot T_base_EE, or a tracked marker T_tracker_marker);
the eye file holds T_cam_target (a board seen by a camera), or its inverse with ``invert_eye``
(e.g. a tracker's T_tracker_marker, or ETH hand_eye_calibration's poses_W_E); ``invert_hand`` does
the same for the hand file. The poses are paired by time
(:func:`pipelines.sync.streams.pair_poses_by_time`), checked for being the wrong way round
(:func:`pipelines.calibration.hand_eye.check_input_orientation`) and solved.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import geometry
from ..errors import CalibrationError
from . import hand_eye as he
from .hand_eye_opencv import CV_HAND_EYE, CV_ROBOT_WORLD, opencv_hand_eye, opencv_robot_world_hand_eye

#: methods by model: AX = XB (X; Z fitted to it) and AX = ZB (X and Z); 'ml' is the default of both
HAND_EYE_METHODS = ("ml", "tsai", "park", "chou-kamel", "daniilidis") + tuple(f"opencv-{m}" for m in CV_HAND_EYE)
ROBOT_WORLD_METHODS = ("ml", "shah") + tuple(f"opencv-{m}" for m in CV_ROBOT_WORLD)
MODELS = ("axxb", "axzb")


def _table(model, seed, loss, measured):
    closed = {"tsai": he.hand_eye_tsai, "park": he.hand_eye_park, "chou-kamel": he.hand_eye_chou_kamel,
              "daniilidis": he.hand_eye_daniilidis, "shah": he.robot_world_hand_eye_shah}
    table = {"ml": lambda H, E: he.hand_eye_ml(H, E, measured=measured, loss=loss, seed=seed)}
    names = HAND_EYE_METHODS if model == "axxb" else ROBOT_WORLD_METHODS
    for name in names[1:]:
        if name in closed:
            table[name] = closed[name]
        elif name.removeprefix("opencv-") in CV_HAND_EYE and model == "axxb":
            table[name] = lambda H, E, m=name.removeprefix("opencv-"): opencv_hand_eye(H, E, m)
        else:
            table[name] = lambda H, E, m=name.removeprefix("opencv-"): opencv_robot_world_hand_eye(H, E, m)
    return table


def solve_hand_eye(T_base_hand: np.ndarray, T_cam_target: np.ndarray, method: str = "ml", model: str = "axxb",
                   seed: int = 0, loss: str = "huber", measured: str = "auto") -> he.HandEyeResult:
    """Dispatch by name: model 'axxb' (methods :data:`HAND_EYE_METHODS`) or 'axzb'
    (:data:`ROBOT_WORLD_METHODS`). Inputs (N, 4, 4) metres. measured: the residual frame
    ('auto': the ML method's choice; for other methods the frame where they fit better).
    Returns a :class:`pipelines.calibration.hand_eye.HandEyeResult`."""
    if model not in MODELS:
        raise CalibrationError(f"hand-eye: model must be 'axxb' or 'axzb', got {model!r}")
    table = _table(model, seed, loss, measured)
    if method not in table:
        raise CalibrationError(f"hand-eye ({model}): method must be one of {', '.join(table)}, got {method!r}")
    res = table[method](T_base_hand, T_cam_target)
    if method == "ml":                     # it chose (or was given) its frame itself
        return res
    frame = he.better_frame(T_base_hand, T_cam_target, res.X, res.Z) if measured == "auto" else measured
    return he.with_measured(res, T_base_hand, T_cam_target, frame)


def compare_methods(T_base_hand: np.ndarray, T_cam_target: np.ndarray, measured: str, seed: int = 0,
                    loss: str = "huber", done: he.HandEyeResult = None) -> list:
    """Every method of both models (ours and OpenCV's five + two) on the same poses, residuals in
    the one frame ``measured`` ('cam_target' or 'target_cam'). ``done``: a result already computed
    (used as it is, first). Returns a list of :class:`HandEyeResult` (the ML fit, shared by both
    models, once)."""
    out = [] if done is None else [done]
    for model in MODELS:
        for name, fn in _table(model, seed, loss, measured).items():
            if (name == "ml" and model == "axzb") or any(r.method == name for r in out):
                continue
            out.append(he.with_measured(fn(T_base_hand, T_cam_target), T_base_hand, T_cam_target, measured))
    return out



def comparison_table(results: list) -> str:
    """A markdown table of the residuals (over all poses) of several results."""
    lines = ["| method | translation RMS (mm) | median | max | rotation RMS (°) | median | max |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        f = r.figures()
        lines.append(f"| {r.method} | {f['translation_rms_mm']:.4f} | {f['translation_median_mm']:.4f} | "
                     f"{f['translation_max_mm']:.4f} | {f['rotation_rms_deg']:.4f} | {f['rotation_median_deg']:.4f} | "
                     f"{f['rotation_max_deg']:.4f} |")
    return "\n".join(lines)


def hand_eye_record(result: he.HandEyeResult, which: str = "X", parent: str = "hand", child: str = "cam",
                    notes: list = (), comparison: list = ()):
    """X = T_hand_cam (``which='X'``) or Z = T_base_target (``'Z'``) as a
    :class:`pipelines.io.TransformRecord`: residual figures over all poses (named by frame), the
    down-weighted poses, the noise estimate, warnings (``notes``) and the compared methods."""
    from ..io import TransformRecord
    matrix, cov = (result.X, result.covariance) if which == "X" else (result.Z, result.covariance_z)
    extra = {"estimated": which, "n_poses": result.n_poses, "n_motions": result.n_motions,
             "chain": "T_base_hand[i] @ X @ T_cam_target[i] = Z; X = T_hand_cam, Z = T_base_target",
             "residual_frame": result.measured,
             "residual_note": f"over all {result.n_poses} poses, of the measured pose "
                              f"({'T_cam_target' if result.measured == 'cam_target' else 'T_target_cam'})"}
    if result.weights is not None:
        extra["downweighted_indices"] = result.downweighted
        extra["smallest_weight"] = float(result.weights.min())
    if result.sigma_t_m is not None:
        extra["noise_model"] = ("hand poses exact; measured pose perturbed by isotropic translation and rotation "
                                "noise (sigma per axis), robust loss on the Mahalanobis distance")
        extra["noise_sigma_t_mm"] = result.sigma_t_m * 1e3
        extra["noise_sigma_rot_deg"] = float(np.degrees(result.sigma_rot_rad))
    if notes:
        extra["warnings"] = list(notes)
    if comparison:
        extra["comparison"] = {r.method: r.figures() for r in comparison}
    if result.settings:
        extra["settings"] = result.settings
    return TransformRecord(matrix=matrix, parent=parent, child=child, method=f"hand_eye_{result.method}",
                           n_samples=result.n_poses, transform_type="rigid", residuals=result.figures(),
                           covariance=cov, extra=extra)


@dataclass
class HandEyeRun:
    """What :func:`calibrate_hand_eye_files` did: pairing, result, warnings, comparison, files."""

    pairing: object
    result: he.HandEyeResult
    model: str
    written: list
    notes: list = field(default_factory=list)
    comparison: list = field(default_factory=list)

    def summary(self) -> str:
        """The lines the CLI prints."""
        p = self.pairing
        lines = [f"paired {len(p)} poses within ±{np.abs(p.dt).max() * 1e3:.3f} ms (max |Δt|); unmatched: "
                 f"{p.unmatched_a} hand, {p.unmatched_b} eye; not visible (stamp 0): {p.invisible_a} hand, "
                 f"{p.invisible_b} eye", self.result.summary()]
        lines += [f"warning: {n}" for n in self.notes]
        if self.comparison:
            lines += [f"all methods, residual over all {self.result.n_poses} poses in the same frame:",
                      comparison_table(self.comparison)]
        lines += [f"wrote {w}" for w in self.written]
        return "\n".join(lines)


def calibrate_hand_eye_files(hand_path, eye_path, out_path, method: str = None, model: str = "axxb",
                             tolerance_s: float = 0.005, z_out_path=None, invert_eye: bool = False,
                             invert_hand: bool = False, frames: tuple = ("hand", "cam"),
                             z_frames: tuple = ("base", "target"), seed: int = 0, loss: str = "huber",
                             measured: str = "auto", compare: bool = False) -> HandEyeRun:
    """Hand-eye calibration from two TUM files; writes X (and for AX = ZB, Z) as transform YAML.

    hand_path: TUM poses T_base_hand (or T_hand_base with ``invert_hand``). eye_path: TUM poses
    T_cam_target (or T_target_cam with ``invert_eye``). Pairs them within tolerance_s seconds,
    warns when the poses look the wrong way round, solves with :func:`solve_hand_eye` (method
    default 'ml'), writes X = T_hand_cam to ``out_path`` (frames = (parent, child)) and, for
    'axzb', Z = T_base_target to ``z_out_path`` (default: out_path with '_Z' before the suffix).
    compare: also run every other method (ours and OpenCV's) and record their residuals, in the
    same frame, in the summary and the YAML. Returns a :class:`HandEyeRun`; print its summary().
    """
    from ..io import write_transform_yaml
    from ..sync.streams import pair_poses_by_time, read_tracker_tum
    hand, eye = read_tracker_tum(hand_path), read_tracker_tum(eye_path)
    T_hand = geometry.invert_transform(hand.T) if invert_hand else hand.T
    T_eye = geometry.invert_transform(eye.T) if invert_eye else eye.T
    pairing = pair_poses_by_time(hand.times, T_hand, eye.times, T_eye, tolerance_s, names=(hand_path, eye_path))
    H, E = pairing.T_a, pairing.T_b
    notes = []
    check = he.check_input_orientation(H, E, seed=seed)
    if check.message:
        notes.append(check.message)
    result = solve_hand_eye(H, E, method or "ml", model, seed, loss, measured)
    comparison = compare_methods(H, E, result.measured, seed, loss, done=result) if compare else []
    written = [write_transform_yaml(out_path, hand_eye_record(result, "X", *frames, notes, comparison))]
    if model == "axzb":
        out_path = Path(out_path)
        z_out_path = z_out_path or out_path.with_name(out_path.stem + "_Z" + out_path.suffix)
        written.append(write_transform_yaml(z_out_path, hand_eye_record(result, "Z", *z_frames, notes, comparison)))
    return HandEyeRun(pairing=pairing, result=result, model=model, written=written, notes=notes,
                      comparison=comparison)
