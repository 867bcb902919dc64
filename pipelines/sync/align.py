"""Time offset between two pose streams, from the cross-correlation of their angular speeds.

Stream a is usually the tracker (about 100 Hz, up to about 335 Hz for a fusionTrack 500) and
stream b a video-derived pose per frame (PnP of a calibration target, 30 fps, noisier). Their
clocks differ by an unknown constant ``offset_s``, defined so that

    pose_a(t + offset_s)  matches  pose_b(t)

i.e. for a frame stamped t the tracker pose to use is the one at t + offset_s. A video stamped
34 ms late (its frame shows what the tracker stamped 34 ms earlier) gives offset_s = −0.034.

Why angular speed: the two streams are of different frames (the tracker sees a marker, the
camera sees the target), but the *rotation angle between two instants* is the same for
``R(t)`` and for ``A R(t) B`` and its inverse, for any fixed A and B. So |ω(t)| agrees between
the streams whenever the motion the camera sees (target relative to camera) is the motion of
the tracked marker relative to the tracker, up to fixed transforms on either side: the
marker is rigidly attached to the moving body (target or camera) and the other of the two is
still relative to the tracker. If both the camera and the target move, |ω| does not agree and
this method does not apply.

Method (in the spirit of the temporal calibration by correlation of angular-velocity norms in
Furrer, Fehr, Novkovic et al., "Evaluation of combined time-offset estimation and hand-eye
calibration on robotic datasets", FSR 2017; see also Kelly and Sukhatme, "A general framework
for temporal calibration of multiple proprioceptive and exteroceptive sensors", ISER 2010):

1. each stream keeps its visible samples (stamp 0 = hidden, :func:`pose_stream`); both are
   resampled (slerp) on one grid of step 1/``grid_hz`` (500 Hz) over their overlap widened by the
   lag window; grid points that fall in a hidden interval or a gap are marked invalid;
2. |ω| on the grid by a central difference of rotations, ``‖log(R(t−h)ᵀ R(t+h))‖ / 2h``
   (h = ``diff_s``, 0.1 s), then a light Gaussian of σ = ``smooth_s`` (the same symmetric,
   zero-phase operators on both streams, so they shift neither); a value is valid only where
   its whole window is;
3. the normalised (Pearson) cross-correlation over the valid pairs of each lag, all lags at
   once by FFT (masked NCC, Padfield, "Masked object registration in the Fourier domain",
   IEEE TIP 21(5), 2012), over lags within ±``max_offset_s``;
4. the best lag refined to sub-sample resolution by a parabola through the peak and its two
   neighbours; the spread of the estimates on ``n_blocks`` consecutive blocks of stream b gives
   a standard error.

Measured on the simulated hand-held recordings of tests/test_sync.py (60 s, tracker 100 Hz with
σ 0.05 mm / 0.05° per axis and hidden intervals, video 30 fps with PnP σ 0.3 mm / 0.2° per axis,
about 40°/s RMS rotation): error 0.17 ms RMS, 0.40 ms worst over 30 recordings, and the block
standard error agreed (0.18 ms RMS); about 0.5 s per minute of recording on one core.
Without noise the error is below 0.01 ms; the video's rotation noise sets the limit.
"""

from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..errors import SyncError
from ..io import read_tum
from .streams import STATUS_OK, pose_stream, read_tracker_tum

#: default half-width of the central difference of rotations (s); see estimate_time_offset
DIFF_S = 0.1
#: default σ of the Gaussian applied to |ω| (s)
SMOOTH_S = 0.02


@dataclass
class OffsetEstimate:
    """Result of :func:`estimate_time_offset`.

    offset_s: pose_a(t + offset_s) matches pose_b(t) (seconds). peak_correlation: the Pearson
    correlation of the two |ω| signals at that lag. lags_s (K,), correlation (K,): the lag curve
    (NaN where the overlap is shorter than min_overlap_s). n_samples: grid samples where both
    signals are valid at the peak lag (overlap_s = n_samples × grid_dt_s). grid_times (L,) s,
    speed_a (L,), speed_b (L,) rad/s on the grid (NaN where invalid), for plots.
    block_offsets_s (B,): the estimate on each block of stream b (NaN where a block had no
    clear peak); offset_std_s: their standard deviation / √B, a standard error of offset_s
    (NaN with fewer than 2 blocks). settings: the parameters used.
    """

    offset_s: float
    peak_correlation: float
    lags_s: np.ndarray
    correlation: np.ndarray
    n_samples: int
    grid_dt_s: float
    grid_times: np.ndarray
    speed_a: np.ndarray
    speed_b: np.ndarray
    block_offsets_s: np.ndarray
    offset_std_s: float
    settings: dict = field(default_factory=dict)

    @property
    def overlap_s(self):
        return self.n_samples * self.grid_dt_s

    def plot(self, path):
        """Write the PNG of :func:`pipelines.sync.plot.plot_time_offset`; returns its path."""
        from .plot import plot_time_offset
        return plot_time_offset(self, path)

    def summary(self):
        """Two lines for a person, in milliseconds."""
        n_blocks = np.count_nonzero(np.isfinite(self.block_offsets_s))
        sd = f" ± {self.offset_std_s * 1e3:.2f} ms (1σ, {n_blocks} blocks)" if np.isfinite(self.offset_std_s) else ""
        return (f"time offset {self.offset_s * 1e3:+.2f} ms{sd}: the tracker pose for a frame at t is at t + offset\n"
                f"peak correlation {self.peak_correlation:.3f} over {self.overlap_s:.1f} s of overlap "
                f"(lag window ±{self.settings['max_offset_s'] * 1e3:.0f} ms)")


def _all_valid(mask, r):
    """out[k] = mask[k − r .. k + r] all true (false near the ends)."""
    if r == 0:
        return mask.copy()
    out = np.zeros_like(mask)
    if len(mask) <= 2 * r:
        return out
    c = np.concatenate([[0], np.cumsum(~mask)])
    out[r:len(mask) - r] = (c[2 * r + 1:] - c[:len(mask) - 2 * r]) == 0
    return out


def _angular_speed(stream, grid, dt, half_window, sigma):
    """|ω| (rad/s) of a :class:`PoseStream` on a uniform grid, NaN where invalid.

    grid (L,) s with step dt. Central difference of rotations over ±half_window samples, then a
    Gaussian of ``sigma`` samples truncated at 3σ; a value needs its whole support valid.
    """
    from scipy.ndimage import convolve1d
    ok = stream.locate(grid) == STATUS_OK
    R = np.broadcast_to(np.eye(3), (len(grid), 3, 3)).copy()
    if ok.any():
        R[ok] = stream.interpolate(grid[ok])[:, :3, :3]
    m = half_window
    speed = np.zeros(len(grid))
    if len(grid) > 2 * m:
        rel = np.swapaxes(R[:-2 * m], -1, -2) @ R[2 * m:]
        speed[m:len(grid) - m] = np.linalg.norm(geometry.so3_log(rel), axis=-1) / (2 * m * dt)
    valid = _all_valid(ok, m)
    if sigma > 0:
        r = int(np.ceil(3 * sigma))
        x = np.arange(-r, r + 1)
        kernel = np.exp(-0.5 * (x / sigma) ** 2)
        speed = convolve1d(np.where(valid, speed, 0.0), kernel / kernel.sum(), mode="constant")
        valid = _all_valid(valid, r)
    return np.where(valid, speed, np.nan)


def _masked_ncc(x, y, max_lag):
    """Pearson correlation of x[i + k] and y[i] over the i where both are finite, for lags
    k = −max_lag .. max_lag; returns (r (2K+1,), n (2K+1,) pair counts). By FFT (Padfield 2012)."""
    from scipy.signal import correlate
    mx, my = np.isfinite(x), np.isfinite(y)
    xc = np.where(mx, x - np.nanmean(x), 0.0)
    yc = np.where(my, y - np.nanmean(y), 0.0)
    fx, fy = mx.astype(float), my.astype(float)
    centre = len(y) - 1
    sl = slice(centre - max_lag, centre + max_lag + 1)

    def corr(u, v):
        return correlate(u, v, mode="full", method="fft")[sl]

    n = np.round(corr(fx, fy))
    sx, sy = corr(xc, fy), corr(fx, yc)
    sxx, syy, sxy = corr(xc * xc, fy), corr(fx, yc * yc), corr(xc, yc)
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = sxy - sx * sy / n
        vx = sxx - sx * sx / n
        vy = syy - sy * sy / n
        r = cov / np.sqrt(vx * vy)
    r[(n < 3) | ~(vx > 0) | ~(vy > 0)] = np.nan
    return r, n


def _peak(r, n, min_n):
    """Index of the best lag among those with n >= min_n, its sub-sample shift (parabola
    through the peak and its neighbours, in [−0.5, 0.5]) and whether it is interior."""
    rr = np.where(n >= min_n, r, np.nan)
    if not np.any(np.isfinite(rr)):
        return None, 0.0, False
    k = int(np.nanargmax(rr))
    if k == 0 or k == len(rr) - 1 or not (np.isfinite(rr[k - 1]) and np.isfinite(rr[k + 1])):
        return k, 0.0, False
    y0, y1, y2 = rr[k - 1], rr[k], rr[k + 1]
    den = y0 - 2 * y1 + y2
    shift = 0.5 * (y0 - y2) / den if den < 0 else 0.0
    return k, float(np.clip(shift, -0.5, 0.5)), True


def estimate_time_offset(times_a, T_a, times_b, T_b, max_offset_s=0.5, grid_hz=500.0, diff_s=None,
                         smooth_s=None, max_gap_s=None, min_overlap_s=5.0, min_speed_deg_s=5.0,
                         min_correlation=0.5, n_blocks=4, min_block_s=5.0):
    """Estimate the clock offset between pose stream a (tracker) and pose stream b (video).

    times_a (N,), T_a (N, 4, 4): stream a in recorded order, stamp 0 = hidden (never used).
    times_b (M,), T_b (M, 4, 4): stream b (e.g. the target pose per frame from PnP).
    Seconds and metres; only rotations are used. The assumption that makes the two comparable
    (one rigid body moving, the other still relative to the tracker) and the method are in the
    module docstring.
    max_offset_s: lag window ±max_offset_s. grid_hz: rate of the common grid (500 Hz: 2 ms lag
    steps before the sub-sample refinement; finer grids change the result by microseconds).
    diff_s: half-width h of the central difference (default 0.1 s, at least the larger median
    sample spacing): the difference over 2h is a boxcar average of ω, and a wide one beats the
    video's rotation noise; 0.1 s suits hand-held motion up to about 2 Hz (on the simulated
    recordings of tests/test_sync.py the error RMS is 0.46 ms at h = 33 ms, 0.19 ms at 0.1 s,
    0.13 ms at 0.15 s, 0.38 ms at 0.3 s); lower it for faster shaking. smooth_s: σ of a light
    Gaussian on |ω| (default 0.02 s). max_gap_s: largest sample spacing interpolated across,
    for both streams (default: 2.5 × each stream's median spacing). min_overlap_s: fewest seconds
    of valid pairs a lag needs. min_speed_deg_s: the 90th percentile of each |ω| must reach it.
    min_correlation: lowest accepted peak (0.5: unrelated motions give about 0.1, a side lobe of
    a quasi-periodic motion about 0.4, a true peak 0.9 or more). n_blocks: blocks of stream b
    for the standard error; fewer when blocks would be shorter than ``min_block_s`` (a block of a
    second or two of slow motion has no reliable peak of its own), and none (``offset_std_s``
    NaN) when fewer than two fit.

    Returns :class:`OffsetEstimate` with ``pose_a(t + offset_s) ≈ pose_b(t)``. Raises SyncError
    on bad streams, an overlap shorter than min_overlap_s, no motion, a peak on the edge of the
    lag window or a peak below min_correlation.
    """
    for name, v in (("max_offset_s", max_offset_s), ("grid_hz", grid_hz), ("min_overlap_s", min_overlap_s)):
        if not (np.isfinite(v) and v > 0):
            raise SyncError(f"estimate_time_offset: {name} must be a positive number, got {v}")
    sa = pose_stream(times_a, T_a, max_gap_s, "stream a")
    sb = pose_stream(times_b, T_b, max_gap_s, "stream b")
    dt = 1.0 / grid_hz
    lo, hi = max(sa.times[0], sb.times[0]), min(sa.times[-1], sb.times[-1])
    if hi - lo < min_overlap_s:
        raise SyncError(f"the streams overlap for {max(hi - lo, 0.0):.2f} s < min_overlap_s = {min_overlap_s:g} s "
                        f"(a: {sa.times[0]:.3f}..{sa.times[-1]:.3f} s, b: {sb.times[0]:.3f}..{sb.times[-1]:.3f} s)")
    diff_s = max(DIFF_S, sa.median_dt, sb.median_dt) if diff_s is None else float(diff_s)
    smooth_s = SMOOTH_S if smooth_s is None else float(smooth_s)
    if not (diff_s > 0 and smooth_s >= 0):
        raise SyncError(f"estimate_time_offset: need diff_s > 0 and smooth_s >= 0, got {diff_s} and {smooth_s}")
    start = max(lo - max_offset_s, min(sa.times[0], sb.times[0]))
    stop = min(hi + max_offset_s, max(sa.times[-1], sb.times[-1]))
    grid = start + dt * np.arange(int(np.floor((stop - start) / dt)) + 1)
    half = max(1, int(round(diff_s / dt)))
    sigma = smooth_s / dt
    wa = _angular_speed(sa, grid, dt, half, sigma)
    wb = _angular_speed(sb, grid, dt, half, sigma)
    for name, w in (("a", wa), ("b", wb)):
        inside = w[(grid >= lo) & (grid <= hi)]
        inside = inside[np.isfinite(inside)]
        p90 = np.degrees(np.percentile(inside, 90)) if inside.size else 0.0
        if p90 < min_speed_deg_s:
            raise SyncError(f"stream {name} shows too little rotation to align: 90th percentile of |ω| is "
                            f"{p90:.2f}°/s < min_speed_deg_s = {min_speed_deg_s:g}°/s; rotate the target "
                            f"(tens of °/s) while recording")
    max_lag = int(round(max_offset_s / dt))
    lags = dt * np.arange(-max_lag, max_lag + 1)
    min_n = min_overlap_s / dt
    r, n = _masked_ncc(wa, wb, max_lag)
    k, shift, interior = _peak(r, n, min_n)
    if k is None:
        raise SyncError(f"no lag within ±{max_offset_s:g} s has {min_overlap_s:g} s of valid pairs "
                        f"(most: {n.max() * dt:.2f} s); hidden intervals or gaps leave too little overlap")
    if not interior and k in (0, len(lags) - 1):
        raise SyncError(f"the correlation peak ({r[k]:.3f}) lies on the edge of the lag window at "
                        f"{lags[k] * 1e3:+.0f} ms: increase max_offset_s (now {max_offset_s:g} s)")
    if not interior:
        raise SyncError(f"the correlation peak ({r[k]:.3f}) at {lags[k] * 1e3:+.0f} ms lies next to lags with less "
                        f"than min_overlap_s = {min_overlap_s:g} s of valid pairs: record a longer overlap")
    if r[k] < min_correlation:
        raise SyncError(f"no clear correlation peak: best {r[k]:.3f} at {lags[k] * 1e3:+.1f} ms < min_correlation = "
                        f"{min_correlation:g} (do the two streams see the same motion? could the offset lie beyond "
                        f"±{max_offset_s:g} s?)")
    offset = float(lags[k] + shift * dt)

    vb = np.flatnonzero(np.isfinite(wb) & (grid >= lo) & (grid <= hi))
    n_fit = int(vb.size * dt // float(min_block_s)) if min_block_s > 0 else int(n_blocks)
    blocks = np.full(max(min(int(n_blocks), n_fit), 0), np.nan)
    if blocks.size < 2:
        blocks = np.full(0, np.nan)
    for j, idx in enumerate(np.array_split(vb, len(blocks)) if len(blocks) else []):
        wbj = np.full_like(wb, np.nan)
        wbj[idx] = wb[idx]
        rj, nj = _masked_ncc(wa, wbj, max_lag)
        kj, sj, ok = _peak(rj, nj, 0.5 * len(idx))
        if ok and rj[kj] >= min_correlation:
            blocks[j] = lags[kj] + sj * dt
    good = blocks[np.isfinite(blocks)]
    std = float(np.std(good, ddof=1) / np.sqrt(good.size)) if good.size >= 2 else float("nan")
    settings = {"max_offset_s": float(max_offset_s), "grid_hz": float(grid_hz), "diff_s": diff_s,
                "smooth_s": smooth_s, "max_gap_a_s": sa.max_gap_s, "max_gap_b_s": sb.max_gap_s,
                "min_overlap_s": float(min_overlap_s), "min_speed_deg_s": float(min_speed_deg_s),
                "min_correlation": float(min_correlation), "n_blocks": int(blocks.size),
                "min_block_s": float(min_block_s),
                "hidden_a": sa.n_hidden, "hidden_b": sb.n_hidden}
    return OffsetEstimate(offset, float(r[k]), lags, np.where(n >= min_n, r, np.nan), int(n[k]), dt, grid,
                          wa, wb, blocks, std, settings)


def sync_estimate(tracker_path, video_path, max_offset_s=0.5, plot_path=None, out_path=None, **kwargs):
    """``ambfpp sync estimate``: read the tracker TUM (stamp-0 lines = hidden,
    :func:`read_tracker_tum`) and the video pose TUM (strict), run :func:`estimate_time_offset`
    (``kwargs`` go to it), write its plot to ``plot_path`` and, if ``out_path`` is given, a YAML
    with ``offset_s``, ``offset_std_s`` (null when unknown), ``peak_correlation``, ``overlap_s`` and the inputs.
    An output path that is a directory is refused before anything is written; the YAML is
    written before the plot and removed again if the plot cannot be written.
    Returns :class:`OffsetEstimate`."""
    from pathlib import Path
    from ..errors import FileFormatError
    from ..io import atomic_write
    for p in (out_path, plot_path):                  # refuse an output in the way before writing either
        if p is not None and Path(p).is_dir():
            raise FileFormatError(p, None, "cannot write: is a directory, expected a file")
    tracker = read_tracker_tum(tracker_path)
    video = read_tum(video_path)
    est = estimate_time_offset(tracker.times, tracker.T, video.times, video.T, max_offset_s=max_offset_s, **kwargs)
    new_yaml = out_path is not None and not Path(out_path).exists()
    if out_path is not None:                          # the result first, the picture of it second
        import yaml
        std = float(est.offset_std_s)
        doc = {"offset_s": float(est.offset_s), "offset_std_s": std if np.isfinite(std) else None,
               "peak_correlation": float(est.peak_correlation), "overlap_s": float(est.overlap_s),
               "meaning": "the tracker pose for a frame stamped t is the one at t + offset_s",
               "tracker": str(tracker_path), "video": str(video_path)}
        atomic_write(out_path, yaml.safe_dump(doc, sort_keys=False))
    if plot_path is not None:
        try:
            est.plot(plot_path)
        except BaseException:                         # no half result: the YAML goes too
            if new_yaml:
                Path(out_path).unlink(missing_ok=True)
            raise
    return est
