"""Tracker accuracy on a micrometer stage: synthetic recordings with known steps.

Ground truth: a marker moved along a random direction in 10 steps of 5 mm ± up to 50 µm (set
per step), 100 Hz, white tracker noise σ 0.03 mm per axis, dwell 1–2 s, moves of 0.5 s with a
cosine velocity profile, hidden samples (stamp 0) here and there.
"""

import json

import numpy as np
import pytest

from pipelines import geometry as g
from pipelines.analysis import analyze_tracker_accuracy, tracker_accuracy, write_tracker_accuracy_report
from pipelines.errors import AnalysisError
from pipelines.io import write_tum

T0 = 1.7e9


def stage_recording(seed, n_steps=10, step_mm=5.0, deviation_mm=0.05, noise_mm=0.03, rate_hz=100.0, move_s=0.5,
                    n_hidden=5):
    """(times (N,), T (N, 4, 4), true steps (n_steps,) mm, true dwell intervals (n_steps + 1, 2) s)."""
    rng = np.random.default_rng(seed)
    steps = step_mm + rng.uniform(-deviation_mm, deviation_mm, n_steps)
    stops = np.concatenate([[0.0], np.cumsum(steps)])
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    dwell = rng.uniform(1.0, 2.0, n_steps + 1)
    starts = np.concatenate([[0.0], np.cumsum(dwell[:-1] + move_s)])
    t = np.arange(0.0, starts[-1] + dwell[-1], 1 / rate_hz)
    k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, n_steps)
    u = np.clip((t - starts[k] - dwell[k]) / move_s, 0.0, 1.0)          # 0 while dwelling
    s = stops[k] + np.where(k < n_steps, steps[np.minimum(k, n_steps - 1)], 0.0) * (1 - np.cos(np.pi * u)) / 2
    p = np.array([0.1, -0.05, 1.3]) + 1e-3 * (s[:, None] * axis + rng.normal(0, noise_mm, (len(t), 3)))
    T = g.make_transform(np.repeat(g.so3_exp(rng.normal(size=3))[None], len(t), 0), p)
    times = T0 + t
    for i in rng.choice(len(t), n_hidden, replace=False):
        times[i] = 0.0
        T[i] = 0.0
    return times, T, steps, T0 + np.stack([starts, starts + dwell], 1)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_steps_recovered_within_10um(seed):
    times, T, steps, dwell = stage_recording(seed)
    r = tracker_accuracy(times, T, step_mm=5.0)
    assert len(r.segments) == 11 and r.n_steps == 10 and r.n_hidden == 5
    assert np.abs(r.steps_mm - steps).max() < 0.01
    assert np.allclose(r.step_errors_mm, r.steps_mm - 5.0)
    # every segment lies inside a true dwell, and covers most of it
    for k, (a, b) in enumerate(r.segment_times):
        assert dwell[k, 0] <= a < b <= dwell[k, 1]
        assert b - a > dwell[k, 1] - dwell[k, 0] - 0.5
    # jitter of white noise σ per axis: RMS 3-D deviation σ√3 (sample means take 3 of 3n dof)
    assert r.jitter_rms_mm == pytest.approx(0.03 * np.sqrt(3), rel=0.05)
    assert np.all(np.abs(r.steps_mm - steps) < 4 * r.step_se_mm)
    assert r.worst_error_mm == pytest.approx((r.steps_mm - 5)[np.argmax(np.abs(r.steps_mm - 5))])


def test_step_standard_error_matches_the_scatter():
    # over many steps the normalised errors (measured − true) / s.e. have unit variance
    z = []
    for seed in range(20, 32):
        times, T, steps, _ = stage_recording(seed, n_hidden=0)
        r = tracker_accuracy(times, T)
        z.append((r.steps_mm - steps) / r.step_se_mm)
    z = np.concatenate(z)
    assert len(z) == 120 and abs(np.std(z) - 1.0) < 0.2 and abs(np.mean(z)) < 0.3


def test_anisotropic_noise_enters_the_step_error_along_the_step():
    # depth (z) noise 5 × larger than x, y; steps along x: the step s.e. follows σx, not σz
    rng = np.random.default_rng(7)
    t = T0 + np.arange(0, 6.0, 0.01)
    x = np.where(t - T0 < 2.75, 0.0, 5.0)
    x[(t - T0 >= 2.5) & (t - T0 < 3.0)] = np.linspace(0, 5, 50)
    p = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1) + rng.normal(0, 1, (len(t), 3)) * [0.02, 0.02, 0.1]
    r = tracker_accuracy(t, g.make_transform(None, p * 1e-3))
    n = r.segment_n
    assert r.step_se_mm[0] == pytest.approx(0.02 * np.sqrt(1 / n[0] + 1 / n[1]), rel=0.15)
    assert r.jitter_rms_mm == pytest.approx(np.sqrt(0.02 ** 2 * 2 + 0.1 ** 2), rel=0.05)


def test_report_files(tmp_path):
    times, T, steps, _ = stage_recording(4)
    r = tracker_accuracy(times, T)
    md, js, png = write_tracker_accuracy_report(r, tmp_path / "out", source="stage.tum")
    doc = json.loads(js.read_text())
    assert doc["n_steps"] == 10 and doc["units"]["length"] == "mm"
    assert doc["worst_error_mm"] == pytest.approx(r.worst_error_mm)
    assert [s["measured_mm"] for s in doc["steps"]] == pytest.approx(list(r.steps_mm))
    text = md.read_text()
    assert f"{r.step_mean_mm:.4f} ± {r.step_std_mm:.4f} mm" in text and text.count("\n| ") == 10 + 11 + 2
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_from_a_tum_file_with_hidden_lines(tmp_path):
    times, T, steps, _ = stage_recording(5)
    vis = times != 0
    write_tum(tmp_path / "stage.tum", times[vis], T[vis])
    body = (tmp_path / "stage.tum").read_text() + "0 0 0 0 0 0 0 0\n"
    (tmp_path / "stage.tum").write_text(body)
    r = analyze_tracker_accuracy(tmp_path / "stage.tum", tmp_path / "rep", step_mm=5.0)
    assert r.n_hidden == 1 and np.abs(r.steps_mm - steps).max() < 0.01
    assert (tmp_path / "rep" / "tracker_accuracy.md").is_file()


def test_no_motion_or_no_stationary_segment():
    rng = np.random.default_rng(8)
    t = T0 + np.arange(0, 5.0, 0.01)
    still = g.make_transform(None, 1e-3 * rng.normal(0, 0.03, (len(t), 3)) + [0, 0, 1])
    with pytest.raises(AnalysisError, match=r"never moves \(peak speed 0\.\d+ mm/s < velocity_threshold_mm_s = 0.5\)"):
        tracker_accuracy(t, still)
    moving = g.make_transform(None, np.outer(t - T0, [0.01, 0, 0]) + [0, 0, 1])      # 10 mm/s throughout
    with pytest.raises(AnalysisError, match="0 stationary segment"):
        tracker_accuracy(t, moving)
    times, T, _, _ = stage_recording(9)
    with pytest.raises(AnalysisError, match=r"stationary segment\(s\) of at least 3 s"):
        tracker_accuracy(times, T, min_segment_s=3.0)


def test_bad_input():
    times, T, _, _ = stage_recording(10)
    with pytest.raises(AnalysisError, match=r"expected times \(N,\) and poses \(N, 4, 4\)"):
        tracker_accuracy(times[:-1], T)
    with pytest.raises(AnalysisError, match="step_mm must be a positive number"):
        tracker_accuracy(times, T, step_mm=-5)
    with pytest.raises(AnalysisError, match="must increase"):
        tracker_accuracy(times[::-1], T[::-1])
    bad = T.copy()
    bad[100, 0, 3] = np.nan
    with pytest.raises(AnalysisError, match="1 visible poses hold NaN"):
        tracker_accuracy(times, bad)
    with pytest.raises(AnalysisError, match="lasts 0.150 s, too short"):
        tracker_accuracy(times[1:17], T[1:17])
