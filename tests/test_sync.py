"""Time alignment of tracker and video pose streams, and pairing of frames with tracker poses.

Ground truth: a smooth random hand-held motion (sums of sinusoids, 0.2–2 Hz, about 40°/s RMS
angular rate, 5 cm/s), seen by a 100 Hz tracker (noise σ 0.05 mm and 0.05° per axis, 0.5 ms
stamp jitter, hidden intervals with stamp 0) as the board marker, and by a 30 fps camera as
the board (PnP noise σ 0.3 mm and 0.2° per axis), through fixed transforms on both sides.
Times are ROS-like (1.7e9 s).
"""

import csv

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from pipelines import geometry as g
from pipelines.errors import FileFormatError, SyncError
from pipelines.io import read_tum, write_tum
from pipelines.sync import (estimate_time_offset, pair_frames, pose_stream, read_frame_times, read_tracker_tum,
                            sync_estimate, sync_pair, write_frame_index)
from pipelines.sync.align import _angular_speed, _masked_ncc

T0 = 1.7e9


def hand_motion(rng, rate_deg=40.0, speed_m_s=0.05, n=6, fmax=2.0):
    """A function t (M,) -> T_tracker_marker (M, 4, 4) of smooth random motion."""
    f = rng.uniform(0.2, fmax, (n, 6))
    phase = rng.uniform(0, 2 * np.pi, (n, 6))
    amp = rng.normal(size=(n, 6))
    amp[:, :3] *= np.radians(rate_deg) / np.sqrt(np.sum((amp[:, :3] * 2 * np.pi * f[:, :3]) ** 2) / 2)
    amp[:, 3:] *= speed_m_s / np.sqrt(np.sum((amp[:, 3:] * 2 * np.pi * f[:, 3:]) ** 2) / 2)
    R0 = g.so3_exp(rng.normal(size=3))
    p0 = np.array([0.05, -0.1, 1.2])

    def at(t):
        s = np.sum(amp * np.sin(2 * np.pi * f * (np.asarray(t) - T0)[:, None, None] + phase), axis=1)
        return g.make_transform(g.so3_exp(s[:, :3]) @ R0, p0 + s[:, 3:])
    return at


def noisy(rng, T, sigma_m, sigma_deg):
    d = np.concatenate([rng.normal(0, sigma_m, (len(T), 3)), rng.normal(0, np.radians(sigma_deg), (len(T), 3))], 1)
    return g.perturb(T, d)


def simulate(seed, offset_s, duration=60.0, n_hidden=3):
    """Tracker stream (times with 0 = hidden, poses with zeros there), video stream whose frame
    at t shows the scene of tracker time t + offset_s, and the ground truth."""
    rng = np.random.default_rng(seed)
    gt = hand_motion(rng)
    ta = T0 + np.arange(0, duration, 0.01)
    ta = ta + rng.normal(0, 0.0005, ta.size)
    Ta = noisy(rng, gt(ta), 0.05e-3, 0.05)
    truth_a = ta.copy()
    for _ in range(n_hidden):
        start, length = rng.uniform(1, duration - 2), rng.uniform(0.1, 0.5)
        hide = (truth_a >= T0 + start) & (truth_a < T0 + start + length)
        ta[hide] = 0.0
        Ta[hide] = 0.0
    tb = T0 + 1.0 + np.arange(0, duration - 2.0, 1 / 30)
    T_cam_tracker = g.make_transform(g.so3_exp(rng.normal(size=3)), rng.normal(size=3) * 0.3)
    T_marker_board = g.make_transform(g.so3_exp(rng.normal(size=3)), rng.normal(size=3) * 0.05)
    Tb = noisy(rng, T_cam_tracker @ gt(tb + offset_s) @ T_marker_board, 0.3e-3, 0.2)
    return ta, Ta, tb, Tb, gt


# --------------------------------------------------------------------------- offset
@pytest.mark.parametrize("seed,offset", [(11, -0.034), (12, 0.034), (13, -0.022), (14, 0.0071), (15, 0.0)])
def test_offset_recovered_within_1ms(seed, offset):
    ta, Ta, tb, Tb, _ = simulate(seed, offset)
    est = estimate_time_offset(ta, Ta, tb, Tb)
    assert abs(est.offset_s - offset) < 1e-3, (est.offset_s, offset)
    assert est.peak_correlation > 0.9
    assert est.offset_std_s < 1e-3
    assert est.overlap_s > 50
    assert est.settings["hidden_a"] == np.count_nonzero(ta == 0) > 0
    k = np.nanargmax(est.correlation)
    assert abs(est.lags_s[k] - est.offset_s) <= est.grid_dt_s / 2 + 1e-12


def test_sign_convention_and_swapped_streams():
    # the tracker leads: a video frame at t shows what the tracker saw 34 ms earlier
    ta, Ta, tb, Tb, _ = simulate(21, -0.034)
    ab = estimate_time_offset(ta, Ta, tb, Tb)
    ba = estimate_time_offset(tb, Tb, ta, Ta)
    assert ab.offset_s < 0
    assert abs(ab.offset_s + ba.offset_s) < 1e-9
    assert np.allclose(ab.correlation, ba.correlation[::-1], atol=1e-9, equal_nan=True)


def test_hidden_rows_are_never_used():
    ta, Ta, tb, Tb, _ = simulate(22, 0.02)
    ref = estimate_time_offset(ta, Ta, tb, Tb)
    garbage = Ta.copy()
    garbage[ta == 0] = np.random.default_rng(0).normal(size=(np.count_nonzero(ta == 0), 4, 4))
    assert estimate_time_offset(ta, garbage, tb, Tb).offset_s == ref.offset_s
    # a TUM file may leave hidden samples out: the spacing check makes the same mask
    keep = ta != 0
    assert estimate_time_offset(ta[keep], Ta[keep], tb, Tb).offset_s == ref.offset_s


def test_masked_ncc_matches_pearson_per_lag():
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=300), rng.normal(size=300)
    y[5:] += 0.8 * x[:-5]
    x[rng.random(300) < 0.1] = np.nan
    y[40:60] = np.nan
    r, n = _masked_ncc(x, y, 20)
    for k in range(-20, 21):
        i = np.arange(max(0, -k), min(300, 300 - k))
        xi, yi = x[i + k], y[i]
        ok = np.isfinite(xi) & np.isfinite(yi)
        assert n[k + 20] == ok.sum()
        assert r[k + 20] == pytest.approx(np.corrcoef(xi[ok], yi[ok])[0, 1], abs=1e-9)
    assert np.nanargmax(r) - 20 == -5   # y[i] follows x[i - 5]


def test_angular_speed_is_frame_independent():
    # constant 30°/s about a tilted axis, seen through arbitrary fixed transforms, both sides
    rng = np.random.default_rng(4)
    t = 1.0 + np.arange(0, 3, 0.01)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T = g.make_transform(g.so3_exp(np.radians(30) * t[:, None] * axis), rng.normal(size=(len(t), 3)))
    A = g.make_transform(g.so3_exp(rng.normal(size=3)), rng.normal(size=3))
    B = g.make_transform(g.so3_exp(rng.normal(size=3)), rng.normal(size=3))
    grid = 1.5 + 0.002 * np.arange(1000)
    for poses in (T, A @ T @ B, g.invert_transform(A @ T @ B)):
        w = _angular_speed(pose_stream(t, poses), grid, 0.002, 10, 5.0)
        # invalid where the difference (±10) and the Gaussian (±15) windows leave the grid
        assert np.isnan(w[:25]).all() and np.isnan(w[-25:]).all()
        assert np.allclose(np.degrees(w[25:-25]), 30.0, atol=1e-9)


def test_too_short_overlap():
    ta, Ta, tb, Tb, _ = simulate(23, 0.0, duration=8.0, n_hidden=0)
    with pytest.raises(SyncError, match="overlap for 5.97 s < min_overlap_s = 10 s"):
        estimate_time_offset(ta, Ta, tb, Tb, min_overlap_s=10.0)
    with pytest.raises(SyncError, match="overlap for 0.00 s"):
        estimate_time_offset(ta, Ta, tb + 100.0, Tb)


def test_no_motion():
    t = T0 + np.arange(0, 20, 0.01)
    rng = np.random.default_rng(5)
    still = noisy(rng, np.repeat(g.make_transform(None, [0, 0, 1.0])[None], len(t), 0), 0.05e-3, 0.05)
    _, _, tb, Tb, _ = simulate(24, 0.0, duration=20.0)
    with pytest.raises(SyncError, match=r"stream a shows too little rotation.*°/s < min_speed_deg_s = 5°/s"):
        estimate_time_offset(t, still, tb, Tb)


def test_offset_outside_window_and_unrelated_streams():
    ta, Ta, tb, Tb, _ = simulate(25, 0.25, duration=30.0)
    with pytest.raises(SyncError, match=r"peak \(0\.\d+\) lies on the edge of the lag window at \+200 ms"):
        estimate_time_offset(ta, Ta, tb, Tb, max_offset_s=0.2)
    assert estimate_time_offset(ta, Ta, tb, Tb).offset_s == pytest.approx(0.25, abs=1e-3)
    # beyond the window, the best interior lag is a side lobe of the (quasi-periodic) motion
    ta, Ta, tb, Tb, _ = simulate(25, 0.3, duration=30.0)
    with pytest.raises(SyncError, match=r"no clear correlation peak: best 0\.[34]\d+ .* beyond ±0.2 s"):
        estimate_time_offset(ta, Ta, tb, Tb, max_offset_s=0.2)
    _, _, tc, Tc, _ = simulate(26, 0.0, duration=30.0)   # another motion altogether
    with pytest.raises(SyncError, match="no clear correlation peak: best 0.0"):
        estimate_time_offset(ta, Ta, tc, Tc)


def test_bad_streams():
    t = np.arange(10.0)
    T = np.repeat(np.eye(4)[None], 10, 0)
    with pytest.raises(SyncError, match=r"timestamps must increase; visible sample 5"):
        pose_stream(np.r_[t[:5], 3.5, t[6:]], T)
    with pytest.raises(SyncError, match="1 visible samples"):
        pose_stream(np.r_[1.0, np.zeros(9)], T)
    with pytest.raises(SyncError, match="NaN"):
        pose_stream(np.r_[np.nan, t[1:]], T)
    with pytest.raises(SyncError, match=r"expected times \(N,\) and poses \(N, 4, 4\)"):
        pose_stream(t, T[:5])
    bad = T.copy()
    bad[3, :3, :3] *= 2
    with pytest.raises(SyncError, match="not orthonormal"):
        pose_stream(t, bad)


def test_plot_and_summary(tmp_path):
    ta, Ta, tb, Tb, _ = simulate(27, -0.034, duration=20.0)
    est = estimate_time_offset(ta, Ta, tb, Tb)
    path = est.plot(tmp_path / "sub" / "offset.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
    assert f"{est.offset_s * 1e3:+.2f} ms" in est.summary() and "peak correlation" in est.summary()


# --------------------------------------------------------------------------- pairing
def test_pairing_matches_ground_truth_at_noise_level():
    offset = -0.034
    ta, Ta, tb, Tb, gt = simulate(31, offset)
    p = pair_frames(tb, ta, Ta, offset)
    assert p.counts["ok"] + p.counts["hidden"] == len(tb) and p.counts["hidden"] > 0
    dt, dr = g.pose_error(p.T, gt(tb[p.ok] + offset))
    # tracker noise: 3-D RMS √3 × 0.05 mm, angle RMS √3 × 0.05°; interpolation halves neither much
    assert np.sqrt(np.mean(dt ** 2)) < np.sqrt(3) * 0.05e-3 and dt.max() < 0.3e-3
    assert np.degrees(np.sqrt(np.mean(dr ** 2))) < np.sqrt(3) * 0.05 and np.degrees(dr.max()) < 0.3
    # independent slerp (scipy) over the visible samples
    vis = ta != 0
    rot = Slerp(ta[vis] - T0, Rotation.from_matrix(Ta[vis, :3, :3]))(tb[p.ok] + offset - T0)
    assert np.degrees(g.rotation_angle(rot.as_matrix().transpose(0, 2, 1) @ p.T[:, :3, :3])).max() < 1e-6
    lin = np.stack([np.interp(tb[p.ok] + offset, ta[vis], Ta[vis, k, 3]) for k in range(3)], 1)
    assert np.abs(lin - p.T[:, :3, 3]).max() < 1e-12


def test_drop_counts_for_hidden_gaps_and_span():
    t = 100.0 + 0.01 * np.arange(1000)          # 100 Hz, 100.00 .. 109.99 s
    T = g.make_transform(g.so3_exp(np.outer(t - 100, [0, 0, 0.5])), np.outer(t - 100, [0.01, 0, 0]))
    t = t.copy()
    t[200:230] = 0.0                             # hidden 102.00 .. 102.29
    t[600] = 0.0                                 # one hidden sample: 106.00 (spacing 20 ms < max gap)
    keep = np.ones(1000, bool)
    keep[500:505] = False                        # left out: 105.00 .. 105.04 -> a 60 ms gap
    t, T = t[keep], T[keep]
    offset = 0.0153
    frames = 99.5 + np.arange(0, 11.0, 1 / 30)   # 99.5 .. 110.47 s
    q = frames + offset
    p = pair_frames(frames, t, T, offset)
    expect = {"outside": np.sum((q < 100.0) | (q > 109.99 + 1e-9)),
              "hidden": np.sum(((q > 101.99) & (q < 102.30)) | ((q > 105.99) & (q < 106.01))),
              "gap": np.sum((q > 104.99) & (q < 105.05))}
    for k, v in expect.items():
        assert p.counts[k] == v > 0, k
    assert p.counts["ok"] == len(frames) - sum(expect.values())
    assert p.max_gap_s == pytest.approx(0.025)
    assert np.all(p.tracker_times == q)
    # the ok poses are on the (noise-free, constant-rate) trajectory
    ok = p.ok
    assert np.allclose(p.T[:, 0, 3], 0.01 * (q[ok] - 100), atol=1e-12)
    with pytest.raises(SyncError, match="offset_s must be finite"):
        pair_frames(frames, t, T, np.nan)
    assert pair_frames(frames, t, T, offset, max_gap_s=0.1).counts["gap"] == 0


def test_frame_on_a_sample_next_to_a_gap_is_kept():
    t = np.array([1.0, 1.01, 1.02, 2.0, 2.01])
    T = np.repeat(np.eye(4)[None], 5, 0)
    p = pair_frames([1.02, 1.03, 2.0], t, T, 0.0)
    assert list(p.status) == ["ok", "gap", "ok"]


# --------------------------------------------------------------------------- files
def _write_tracker_tum(path, ta, Ta):
    """A tracker TUM as the recorder writes it: hidden samples as stamp-0 lines of zeros."""
    write_tum(path, ta[ta != 0], Ta[ta != 0])
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    it = iter(lines)
    out = ["# tracker: /atracsys/Board/measured_cp"]
    out += ["0 0 0 0 0 0 0 0" if s == 0 else next(it) for s in ta]
    path.write_text("\n".join(out) + "\n")


def test_sync_files_end_to_end(tmp_path):
    offset = -0.022
    ta, Ta, tb, Tb, _ = simulate(41, offset, duration=30.0)
    _write_tracker_tum(tmp_path / "tracker.tum", ta, Ta)
    write_tum(tmp_path / "video.tum", tb, Tb)
    tr = read_tracker_tum(tmp_path / "tracker.tum")
    assert np.array_equal(tr.times == 0, ta == 0)
    est = sync_estimate(tmp_path / "tracker.tum", tmp_path / "video.tum", plot_path=tmp_path / "offset.png")
    assert abs(est.offset_s - offset) < 1e-3 and (tmp_path / "offset.png").is_file()

    with open(tmp_path / "frames.csv", "w") as f:
        f.write("# frame stamps\nframe_index,frame_time\n")
        f.writelines(f"{100 + i},{float(t)!r}\n" for i, t in enumerate(tb))
    p = sync_pair(tmp_path / "tracker.tum", tmp_path / "frames.csv", est.offset_s, tmp_path / "out" / "paired.tum",
                  tmp_path / "out" / "frames_paired.csv")
    assert p.counts["hidden"] > 0 and np.array_equal(p.frame_index, 100 + np.arange(len(tb)))
    back = read_tum(tmp_path / "out" / "paired.tum")
    assert np.array_equal(back.times, tb[p.ok]) and np.allclose(back.T, p.T, atol=1e-12)
    with open(tmp_path / "out" / "frames_paired.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["status"] for r in rows] == list(p.status)
    assert float(rows[3]["tracker_time"]) == pytest.approx(tb[3] + est.offset_s, abs=1e-6)
    again = read_frame_times(tmp_path / "out" / "frames_paired.csv")
    assert np.array_equal(again.index, p.frame_index) and np.array_equal(again.times, tb)


def test_read_frame_times_forms_and_errors(tmp_path):
    (tmp_path / "plain.txt").write_text("# stamps\n10.0\n10.5\n11.0\n")
    ft = read_frame_times(tmp_path / "plain.txt")
    assert list(ft.index) == [0, 1, 2] and list(ft.times) == [10.0, 10.5, 11.0]
    (tmp_path / "bad_header.csv").write_text("index,stamp\n0,1.0\n")
    with pytest.raises(FileFormatError, match=r"bad_header.csv:1: header must name a 'frame_time' column"):
        read_frame_times(tmp_path / "bad_header.csv")
    (tmp_path / "bad_value.csv").write_text("frame_time\n1.0\nabc\n")
    with pytest.raises(FileFormatError, match=r"bad_value.csv:3: expected a number"):
        read_frame_times(tmp_path / "bad_value.csv")
    (tmp_path / "bad.tum").write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 zero 0 0 0 1\n")
    with pytest.raises(FileFormatError, match=r"bad.tum:2"):
        read_tracker_tum(tmp_path / "bad.tum")


def test_pair_with_no_match_raises(tmp_path):
    t = 1.0 + 0.01 * np.arange(100)
    write_tum(tmp_path / "tracker.tum", t, np.repeat(np.eye(4)[None], 100, 0))
    (tmp_path / "frames.csv").write_text("frame_time\n50.0\n51.0\n")
    with pytest.raises(SyncError, match="no frame could be paired"):
        sync_pair(tmp_path / "tracker.tum", tmp_path / "frames.csv", 0.0, tmp_path / "p.tum", tmp_path / "i.csv")
    assert not (tmp_path / "p.tum").exists()


def test_write_frame_index_keeps_every_frame(tmp_path):
    t = 0.01 * np.arange(1, 101)
    p = pair_frames([0.0, 0.5, 2.0], t, np.repeat(np.eye(4)[None], 100, 0), 0.0)
    write_frame_index(tmp_path / "i.csv", p)
    assert (tmp_path / "i.csv").read_text().splitlines() == [
        "frame_index,frame_time,tracker_time,status", "0,0.0,0.0,outside", "1,0.5,0.5,ok", "2,2.0,2.0,outside"]
