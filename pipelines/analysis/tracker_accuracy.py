"""Tracker accuracy from a micrometer-stage recording: a marker moved in known steps.

The stage moves the marker by a commanded step (e.g. 5 mm), waits, moves again. The tracker
stream (poses in metres) then holds stationary segments separated by moves. For each
stationary segment the mean position is the tracker's reading of that stage position; the
distance between consecutive means is the measured step, to be compared with the commanded
step. This is the relative-distance accuracy test of optical trackers (cf. ASTM E3064-16,
"Standard test method for evaluating the performance of optical tracking systems that measure
six degrees of freedom (6DOF) pose", and the "5 mm step" check of the reference rig), plus the
jitter (repeatability) of the tracker while the marker stands still.

Segmentation: positions are smoothed by a centred moving average over a window of ``smooth_s``
(by time, so uneven sampling and gaps are handled); the speed at each sample is the difference
of the smoothed positions read at t ± ``smooth_s`` (linear interpolation) over that span;
samples slower than ``velocity_threshold_mm_s`` are stationary; runs of stationary samples are
trimmed by ``trim_s`` at both ends (settling of the stage, the smoothing's reach) and kept if they
last at least ``min_segment_s``.

Figures (millimetres; a name carries its unit): per segment the mean position, the jitter
(RMS 3-D distance of the samples from the mean, i.e. sqrt(σx² + σy² + σz²) for white noise)
and the sample covariance; per step the measured length, its error against the commanded step
and its standard error, sqrt(uᵀΣ_k u / n_k + uᵀΣ_{k+1} u / n_{k+1}) along the step direction u
(white noise assumed: a tracker's noise correlated over time makes it optimistic); over the
steps the mean ± std of the measured length and the worst |error|.
"""

from dataclasses import dataclass, field

import numpy as np

from ..errors import AnalysisError
from ..io.tum import visible_mask


@dataclass
class TrackerAccuracyResult:
    """Result of :func:`tracker_accuracy` (millimetres and seconds; see the module docstring).

    segments (S, 2) int: first and last sample index (of the visible samples) of each stationary
    segment; segment_times (S, 2) s; segment_means_mm (S, 3); segment_n (S,); jitter_mm (S,);
    segment_cov_mm2 (S, 3, 3) sample covariance of the positions. steps_mm (S − 1,): measured step
    lengths; step_errors_mm (S − 1,): measured − commanded; step_se_mm (S − 1,): standard error of
    each step along its direction. step_mm: the commanded step. times (N,) s and
    positions_mm (N, 3), speed_mm_s (N,), stationary (N,) bool of the visible samples, for plots.
    settings: the parameters used; n_hidden: stamp-0 samples left out.
    """

    step_mm: float
    segments: np.ndarray
    segment_times: np.ndarray
    segment_means_mm: np.ndarray
    segment_n: np.ndarray
    jitter_mm: np.ndarray
    segment_cov_mm2: np.ndarray
    steps_mm: np.ndarray
    step_errors_mm: np.ndarray
    step_se_mm: np.ndarray
    times: np.ndarray
    positions_mm: np.ndarray
    speed_mm_s: np.ndarray
    stationary: np.ndarray
    n_hidden: int = 0
    settings: dict = field(default_factory=dict)

    @property
    def n_steps(self):
        return int(self.steps_mm.size)

    @property
    def step_mean_mm(self):
        return float(self.steps_mm.mean())

    @property
    def step_std_mm(self):
        """Sample standard deviation (n − 1) of the measured steps; 0 for one step."""
        return float(self.steps_mm.std(ddof=1)) if self.n_steps > 1 else 0.0

    @property
    def worst_error_mm(self):
        """The step error of largest magnitude, with its sign."""
        return float(self.step_errors_mm[np.argmax(np.abs(self.step_errors_mm))])

    @property
    def worst_step_mm(self):
        """The measured step farthest from the commanded step."""
        return float(self.steps_mm[np.argmax(np.abs(self.step_errors_mm))])

    @property
    def jitter_rms_mm(self):
        """RMS of the per-segment jitter, weighted by samples: the overall jitter."""
        return float(np.sqrt(np.sum(self.segment_n * self.jitter_mm ** 2) / np.sum(self.segment_n)))

    def summary(self):
        """A few lines for a person."""
        return "\n".join([
            f"tracker accuracy: {self.segments.shape[0]} stationary segments, {self.n_steps} steps of "
            f"{self.step_mm:g} mm commanded",
            f"measured step {self.step_mean_mm:.4f} ± {self.step_std_mm:.4f} mm (mean ± std), worst "
            f"{self.worst_step_mm:.4f} mm (error {self.worst_error_mm:+.4f} mm), mean |error| "
            f"{np.mean(np.abs(self.step_errors_mm)):.4f} mm",
            f"jitter (RMS 3-D deviation from the segment mean) {self.jitter_rms_mm:.4f} mm overall, "
            f"{self.jitter_mm.min():.4f}..{self.jitter_mm.max():.4f} mm per segment",
        ])

    def to_dict(self):
        """Plain-Python figures for JSON."""
        return {
            "units": {"length": "mm", "time": "s"},
            "step_mm_commanded": self.step_mm, "n_segments": int(self.segments.shape[0]), "n_steps": self.n_steps,
            "step_mean_mm": self.step_mean_mm, "step_std_mm": self.step_std_mm,
            "worst_step_mm": self.worst_step_mm, "worst_error_mm": self.worst_error_mm,
            "mean_abs_error_mm": float(np.mean(np.abs(self.step_errors_mm))),
            "jitter_rms_mm": self.jitter_rms_mm, "n_hidden": self.n_hidden,
            "steps": [{"from_segment": k, "to_segment": k + 1, "measured_mm": float(self.steps_mm[k]),
                       "error_mm": float(self.step_errors_mm[k]), "se_mm": float(self.step_se_mm[k])}
                      for k in range(self.n_steps)],
            "segments": [{"index": k, "t_start_s": float(self.segment_times[k, 0]),
                          "t_end_s": float(self.segment_times[k, 1]), "n_samples": int(self.segment_n[k]),
                          "mean_mm": self.segment_means_mm[k].tolist(), "jitter_mm": float(self.jitter_mm[k]),
                          "std_mm": np.sqrt(np.diag(self.segment_cov_mm2[k])).tolist()}
                         for k in range(self.segments.shape[0])],
            "settings": dict(self.settings),
        }


def _runs(mask):
    """(first, last) index pairs of the runs of True in a 1-D bool array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.stack([np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1], axis=1)


def tracker_accuracy(times, T, step_mm=5.0, velocity_threshold_mm_s=0.5, min_segment_s=0.5, smooth_s=0.1,
                     trim_s=0.1):
    """Measure a tracker's step accuracy and jitter from a stage recording (see module docstring).

    times (N,) s, 0 = hidden (left out); T (N, 4, 4) poses of the marker in the tracker, metres
    (only the translations are used). step_mm: the commanded step. velocity_threshold_mm_s: speed
    below which a sample is stationary. min_segment_s: shortest stationary segment kept (after
    trimming). smooth_s: moving-average width and difference half-width. trim_s: cut from both
    ends of each stationary run.
    Returns :class:`TrackerAccuracyResult`. Raises AnalysisError on bad input, fewer than two
    stationary segments, or a recording that never moves.
    """
    t = np.asarray(times, dtype=np.float64)
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        raise AnalysisError("tracker_accuracy: poses must be a numeric (N, 4, 4) array") from None
    if t.ndim != 1 or T.shape != (len(t), 4, 4):
        raise AnalysisError(f"tracker_accuracy: expected times (N,) and poses (N, 4, 4), got {t.shape} and {T.shape}")
    for name, v in (("step_mm", step_mm), ("velocity_threshold_mm_s", velocity_threshold_mm_s),
                    ("min_segment_s", min_segment_s), ("smooth_s", smooth_s)):
        if not (np.isfinite(v) and v > 0):
            raise AnalysisError(f"tracker_accuracy: {name} must be a positive number, got {v}")
    if not (np.isfinite(trim_s) and trim_s >= 0):
        raise AnalysisError(f"tracker_accuracy: trim_s must be >= 0, got {trim_s}")
    vis = np.isfinite(t) & visible_mask(t)
    t, p = t[vis], T[vis, :3, 3] * 1e3
    if len(t) < 3:
        raise AnalysisError(f"tracker_accuracy: {len(t)} visible samples, need many more (a stage recording)")
    if not np.all(np.isfinite(p)):
        raise AnalysisError(f"tracker_accuracy: {np.count_nonzero(~np.isfinite(p).all(axis=1))} visible poses hold NaN")
    if not np.all(np.diff(t) > 0):
        raise AnalysisError("tracker_accuracy: timestamps of the visible samples must increase")

    # centred moving average over a window of smooth_s (by time: uneven sampling and gaps are
    # fine), then a central difference of the smoothed positions over ±smooth_s
    cum = np.concatenate([np.zeros((1, 3)), np.cumsum(p, axis=0)])
    first = np.searchsorted(t, t - smooth_s / 2, side="left")
    last = np.searchsorted(t, t + smooth_s / 2, side="right")
    ps = (cum[last] - cum[first]) / (last - first)[:, None]
    lo = np.clip(t - smooth_s, t[0], t[-1])
    hi = np.clip(t + smooth_s, t[0], t[-1])
    diff = np.stack([np.interp(hi, t, ps[:, k]) - np.interp(lo, t, ps[:, k]) for k in range(3)], axis=1)
    speed = np.linalg.norm(diff, axis=1) / np.maximum(hi - lo, 1e-12)
    inside = (t - smooth_s >= t[0]) & (t + smooth_s <= t[-1])
    if not inside.any():
        raise AnalysisError(f"tracker_accuracy: the recording lasts {t[-1] - t[0]:.3f} s, too short for "
                            f"smooth_s = {smooth_s:g} s and segments of min_segment_s = {min_segment_s:g} s")
    stationary = (speed < velocity_threshold_mm_s) & inside
    if not np.any(speed[inside] >= velocity_threshold_mm_s):
        raise AnalysisError(f"tracker_accuracy: the marker never moves (peak speed {speed[inside].max():.3f} mm/s "
                            f"< velocity_threshold_mm_s = {velocity_threshold_mm_s:g}); expected stage steps")
    segs = []
    for i0, i1 in _runs(stationary):
        keep = np.flatnonzero((t >= t[i0] + trim_s) & (t <= t[i1] - trim_s))
        if keep.size >= 2 and t[keep[-1]] - t[keep[0]] >= min_segment_s:
            segs.append((keep[0], keep[-1]))
    if len(segs) < 2:
        runs = _runs(stationary)
        longest = max((t[b] - t[a] for a, b in runs), default=0.0)
        raise AnalysisError(f"tracker_accuracy: {len(segs)} stationary segment(s) of at least {min_segment_s:g} s "
                            f"(speed < {velocity_threshold_mm_s:g} mm/s, trimmed by {trim_s:g} s; longest stationary "
                            f"run {longest:.2f} s), need 2 or more; check velocity_threshold_mm_s and min_segment_s")
    segs = np.array(segs)
    groups = [p[i0:i1 + 1] for i0, i1 in segs]
    means = np.array([q.mean(axis=0) for q in groups])
    n = np.array([len(q) for q in groups])
    jitter = np.array([np.sqrt(np.mean(np.sum((q - m) ** 2, axis=1))) for q, m in zip(groups, means)])
    cov = np.array([np.cov(q, rowvar=False) for q in groups])
    d = np.diff(means, axis=0)
    steps = np.linalg.norm(d, axis=1)
    u = d / np.maximum(steps, 1e-300)[:, None]
    var_before = np.einsum("si,sij,sj->s", u, cov[:-1], u) / n[:-1]
    var_after = np.einsum("si,sij,sj->s", u, cov[1:], u) / n[1:]
    step_se = np.sqrt(var_before + var_after)
    settings = {"velocity_threshold_mm_s": float(velocity_threshold_mm_s), "min_segment_s": float(min_segment_s),
                "smooth_s": float(smooth_s), "trim_s": float(trim_s)}
    return TrackerAccuracyResult(
        step_mm=float(step_mm), segments=segs, segment_times=t[segs], segment_means_mm=means, segment_n=n,
        jitter_mm=jitter, segment_cov_mm2=cov, steps_mm=steps, step_errors_mm=steps - step_mm,
        step_se_mm=step_se, times=t, positions_mm=p, speed_mm_s=speed,
        stationary=stationary, n_hidden=int(np.count_nonzero(~vis)), settings=settings)


def analyze_tracker_accuracy(poses_path, out_dir, step_mm=5.0, **kwargs):
    """``ambfpp analyze tracker-accuracy``: read a TUM file of marker poses (stamp-0 lines =
    hidden, :func:`pipelines.sync.read_tracker_tum`), run :func:`tracker_accuracy` (``kwargs`` go
    to it) and write the report into ``out_dir``. Returns :class:`TrackerAccuracyResult`."""
    from ..sync.streams import read_tracker_tum
    from .report import write_tracker_accuracy_report
    traj = read_tracker_tum(poses_path)
    result = tracker_accuracy(traj.times, traj.T, step_mm=step_mm, **kwargs)
    write_tracker_accuracy_report(result, out_dir, source=poses_path)
    return result
