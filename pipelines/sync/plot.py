"""Plot of a time-offset estimate (matplotlib, Agg), written through an atomic rename."""

import numpy as np

from ..report import save_figure


def plot_time_offset(estimate, path):
    """Write a PNG of an :class:`pipelines.sync.OffsetEstimate` to ``path`` and return the path.

    Top: correlation against lag (ms) with the refined peak marked. Bottom: |ω| (°/s) of stream b
    against its time and of stream a shifted by the offset (a(t + offset) drawn at t), so
    aligned streams lie on each other.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    e = estimate
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6.5), gridspec_kw={"height_ratios": [1, 1.3]})
    ax1.plot(e.lags_s * 1e3, e.correlation, lw=1, color="C0")
    ax1.axvline(e.offset_s * 1e3, color="C3", ls="--", lw=1)
    ax1.plot([e.offset_s * 1e3], [e.peak_correlation], "o", color="C3",
             label=f"peak {e.peak_correlation:.3f} at {e.offset_s * 1e3:+.2f} ms")
    ax1.set(xlabel="offset (ms): pose_a(t + offset) vs pose_b(t)", ylabel="correlation of |ω|",
            title="time offset by cross-correlation of angular speed")
    ax1.legend(loc="lower right", fontsize=8)
    ax1.grid(alpha=0.3)
    t0 = e.grid_times[0]
    ax2.plot(e.grid_times - t0, np.degrees(e.speed_b), lw=0.8, color="C1", label="b (video)")
    ax2.plot(e.grid_times - e.offset_s - t0, np.degrees(e.speed_a), lw=0.8, color="C0", alpha=0.8,
             label="a (tracker), shifted by the offset")
    ax2.set(xlabel=f"time (s) from {t0:.3f} s, clock of b", ylabel="|ω| (°/s)")
    ax2.legend(loc="upper right", fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)
