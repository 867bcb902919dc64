"""Live capture of haptic–tracker pairs without ROS: the algorithms (stillness, tips, leverages,
the running fit and its noise prediction), the session's state machine, and whole captures of
the simulated rig from ROS 1 bags (the same code path as live), with and without the tip-offset
correction; the CSV goes through ``ambfpp register evaluate`` and the transform into a plugin scene."""

import io

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipelines import geometry
from pipelines.errors import FileFormatError, RegistrationError
from pipelines.io import TransformRecord, read_point_pairs, read_transform_yaml, write_transform_yaml
from pipelines.samples import capture_rig as rigs
from pipelines.registration.capture import (CaptureSession, CaptureSettings, expected_group_errors, point_leverages,
                                            position_spread, running_fit, tip_positions)
from pipelines.registration.capture_files import CaptureDisplay, CaptureRun, capture_pairs_bag, feed, pivot_from_bag

H, TR, B = rigs.RIG_TOPICS["haptic"], rigs.RIG_TOPICS["tracker"], rigs.RIG_TOPICS["button"]
#: the rig's capture settings: short windows, 3 samples (the rig holds each touch for 80 ms)
FAST = dict(n_samples=3, window_s=0.03, still_mm=0.5)


@pytest.fixture(scope="module")
def rig_files(tmp_path_factory):
    """The default rig as a bag (Joy button), its pivot recording as a bag, and the true tip."""
    d = tmp_path_factory.mktemp("rig")
    rig = rigs.make_rig()
    write_transform_yaml(d / "true_tip.yaml", TransformRecord(matrix=geometry.make_transform(None, rig.tip)))
    return rig, rigs.write_rig_bag(d / "rig.bag", rig), rigs.write_rig_bag(d / "pivot.bag", pivot=rigs.pivot_poses()), d


def quiet():
    return io.StringIO()


# --------------------------------------------------------------------------- algorithms
def test_tip_positions_are_the_marker_poses_applied_to_the_offset(rng):
    q = Rotation.random(20, random_state=1).as_quat()
    p = rng.normal(size=(20, 3))
    off = np.array([0.001, -0.002, 0.0025])
    want = np.array([geometry.transform_points(geometry.pose_to_transform(pi, qi), off) for pi, qi in zip(p, q)])
    assert np.abs(tip_positions(p, q, off) - want).max() < 1e-15
    assert np.array_equal(tip_positions(p, q, None), p)


def test_spread_is_the_rms_distance_from_the_mean(rng):
    P = rng.normal(0, 1e-4, (20000, 3))
    assert position_spread(P) == pytest.approx(np.sqrt(3) * 1e-4, rel=0.02)
    line = np.outer(np.linspace(0, 1e-3, 1001), [1, 0, 0])
    assert position_spread(line) == pytest.approx(1e-3 / np.sqrt(12), rel=1e-3)
    assert position_spread(P[:1]) == 0.0


def test_leverages_are_the_hat_matrix_of_the_affine_design(rng):
    src = rng.uniform(-0.05, 0.05, (30, 3))
    X = np.hstack([src, np.ones((30, 1))])
    hat = X @ np.linalg.pinv(X)
    h = point_leverages(src)
    assert np.abs(h - np.diag(hat)).max() < 1e-12 and h.sum() == pytest.approx(4.0)
    assert point_leverages(src, src[:3]) == pytest.approx(h[:3])
    with pytest.raises(RegistrationError, match="not all in one plane"):
        point_leverages(np.c_[src[:, :2], np.zeros(30)])


def test_noise_prediction_matches_a_monte_carlo_of_the_fit(rng):
    """expected_group_errors is what noise alone gives: over 300 noisy affine fits of 12 × 6 points
    the mean squared per-group error agrees with the prediction within 3 %."""
    T = rigs.ground_truth_affine()
    src = (rng.uniform(-0.06, 0.06, (12, 1, 3)) + rng.uniform(-0.015, 0.015, (12, 6, 3))).reshape(-1, 3)
    groups = np.repeat([f"g{i:02d}" for i in range(12)], 6)
    sigma = 5e-5
    s2 = np.mean(np.linalg.svd(T[:3, :3], compute_uv=False) ** 2)
    pred = expected_group_errors(src, groups, sigma * np.sqrt(1 + s2))
    sq = np.zeros(12)
    nxt = []
    for _ in range(300):
        a = src + rng.normal(0, sigma, src.shape)
        b = geometry.transform_points(T, src) + rng.normal(0, sigma, src.shape)
        f = running_fit(a, b, groups)
        sq += f.group_rms_mm ** 2 / 300
        nxt.append(f.next_point_mm)
    assert np.sqrt(sq.mean()) == pytest.approx(np.sqrt(np.mean(pred ** 2)), rel=0.03)
    # the predicted next-point error: a new point's error is larger than a fitted one's
    assert np.mean(nxt) > np.sqrt(np.mean(pred ** 2))


def test_running_fit_predicts_the_next_point_at_the_current_place(rng):
    src = rng.uniform(-0.05, 0.05, (10, 3))
    dst = src + rng.normal(0, 1e-4, src.shape)
    groups = np.array(["g01"] * 6 + ["g02"] * 4)
    f = running_fit(src, dst, groups, next_group="g02")
    h = point_leverages(src)
    assert f.next_leverage == pytest.approx(h[6:].mean())
    assert f.next_point_mm == pytest.approx(np.sqrt(3 * (f.sigma_mm ** 2) * (1 + h[6:].mean())))
    assert running_fit(src, dst, groups, next_group="g03").next_leverage == pytest.approx(0.4)
    four = running_fit(src[:4], dst[:4], groups[:4])
    assert four.sigma_mm is None and four.next_point_mm is None       # an affine fit of 4 points is exact


# --------------------------------------------------------------------------- the session
def feed_still(session, t0, t1, p_h, p_t, hz=200.0, noise=0.0, rng=None):
    events = []
    for t in np.arange(t0, t1, 1 / hz):
        for name, p in (("haptic", p_h), ("tracker", p_t)):
            n = rng.normal(0, noise, 3) if noise else 0
            events += session.pose(name, t, np.asarray(p) + n, [0, 0, 0, 1])
    return events


def test_a_trigger_waits_for_stillness_then_averages(rng):
    s = CaptureSession(CaptureSettings(n_samples=5, window_s=0.05, still_m=1e-4, group_size=2))
    for t in np.arange(0, 0.1, 0.005):                       # moving: 1 m/s
        s.pose("haptic", t, [t, 0, 0], [0, 0, 0, 1])
        s.pose("tracker", t, [0, t, 0], [0, 0, 0, 1])
    ev = s.trigger(0.1)
    assert ev[-1].kind == "trigger"
    for t in np.arange(0.1, 0.2, 0.005):                     # still moving: no pair
        assert not [e for e in s.pose("haptic", t, [t, 0, 0], [0, 0, 0, 1]) + s.pose("tracker", t, [0, t, 0],
                    [0, 0, 0, 1]) if e.kind == "pair"]
    ev = feed_still(s, 0.2, 0.3, [0.2, 0, 0], [0, 0.2, 0])
    pairs = [e for e in ev if e.kind == "pair"]
    assert len(pairs) == 1 and s.n_pairs == 1
    assert np.allclose(s.src[0], [0.2, 0, 0]) and np.allclose(s.dst[0], [0, 0.2, 0])
    assert pairs[0].t >= 0.25 - 1e-9                          # the window lies after the stop
    assert s.groups == ["g01"]


def test_stale_streams_are_named_and_refused_until_back():
    s = CaptureSession(CaptureSettings(n_samples=2, window_s=0.02, still_m=1e-3, stale_s=0.1),
                       names={"haptic": "/h", "tracker": "/t"})
    ev = s.trigger(0.0)
    assert ev[-1].kind == "refused" and "no message yet" in ev[-1].text and "/h" in ev[-1].text
    feed_still(s, 0.0, 0.2, [0, 0, 0], [1, 0, 0])
    for t in np.arange(0.2, 0.5, 0.005):                      # the tracker stops
        s.pose("haptic", t, [0, 0, 0], [0, 0, 0, 1])
    ev = s.tick(0.5)
    assert [e.kind for e in ev] == ["stale"] and "tracker (/t) stale" in ev[0].text
    ev = s.trigger(0.5)
    assert ev[-1].kind == "refused" and "tracker (/t)" in ev[-1].text and s.n_pairs == 0
    ev = feed_still(s, 0.5, 0.6, [0, 0, 0], [1, 0, 0])
    assert [e.kind for e in ev] == ["back"] and "tracker (/t) is back" in ev[0].text
    s.trigger(0.6)
    feed_still(s, 0.6, 0.7, [0, 0, 0], [1, 0, 0])
    assert s.n_pairs == 1 and s.n_refused == 2


def test_hidden_tracker_poses_count_as_silence():
    s = CaptureSession(CaptureSettings(n_samples=2, window_s=0.02, still_m=1e-3, stale_s=0.1))
    feed_still(s, 0.0, 0.1, [0, 0, 0], [1, 0, 0])
    for t in np.arange(0.1, 0.4, 0.005):
        s.pose("haptic", t, [0, 0, 0], [0, 0, 0, 1])
        s.pose("tracker", t, [1, 0, 0], [0, 0, 0, 1], visible=False)
    assert "tracker" in s.stale and "only hidden poses" in s.trigger(0.4)[-1].text


def test_groups_roll_over_and_start_on_request_and_triggers_expire():
    s = CaptureSession(CaptureSettings(n_samples=2, window_s=0.02, still_m=1e-3, group_size=2, max_wait_s=0.5, count=4))
    feed_still(s, -0.05, 0.0, [0, 0, 0], [0, 0, 0])
    t = 0.0
    for k in range(3):
        s.trigger(t)
        feed_still(s, t, t + 0.05, [k * 0.01, 0, 0], [0, k * 0.01, 0])
        t += 0.05
    s.new_group(t)                                            # g02 holds one point: the next starts g03
    s.trigger(t)
    feed_still(s, t, t + 0.05, [0, 0, 0.01], [0, 0, 0.02])
    assert s.groups == ["g01", "g01", "g02", "g03"] and s.done
    assert s.trigger(t + 0.1) == []                           # --count reached: nothing more
    s2 = CaptureSession(CaptureSettings(n_samples=2, window_s=0.02, still_m=1e-9, max_wait_s=0.5))
    feed_still(s2, -0.05, 0.0, [0, 0, 0], [0, 0, 0])
    s2.trigger(0.0)
    feed_still(s2, 0.0, 0.2, [0, 0, 0], [0, 0, 0], noise=1e-6, rng=np.random.default_rng(0))
    assert s2.tick(0.6)[-1].kind == "dropped" and s2.n_pairs == 0


def test_enter_and_keys_drive_a_run(tmp_path):
    out = io.StringIO()
    run = CaptureRun(CaptureSettings(n_samples=2, window_s=0.02, still_m=1e-3), tmp_path / "p.csv",
                     display=CaptureDisplay(out, tty=False), enter_triggers=True)
    for t in np.arange(0, 0.1, 0.005):
        if abs(t - 0.05) < 1e-9:
            run.key(t, "\n")
        run.haptic(t, np.zeros(3), np.array([0, 0, 0, 1.0]))
        run.tracker(t, np.ones(3), np.array([0, 0, 0, 1.0]))
    assert run.session.n_pairs == 1 and read_point_pairs(tmp_path / "p.csv").group.tolist() == ["g01"]
    run.key(0.1, "x\n")
    assert "n = new group" in out.getvalue().splitlines()[-1]
    run.key(0.1, "q\n")
    assert run.stopped


def run_rig_delivered(tmp_path, rig, tracker_arrival=None, button_delay=0.0, button_clock=0.0):
    """Feed a rig to a CaptureRun in arrival order: the tracker's messages at ``tracker_arrival(stamp)``
    (default: on time), the button's ``button_delay`` s late, its stamps ``button_clock`` s off the
    poses' clock. Returns the session."""
    arrive = {"haptic": lambda t: t, "tracker": tracker_arrival or (lambda t: t)}
    events = [(arrive[name](t), name, (p, q, True, t))
              for name, s in (("haptic", rig.haptic), ("tracker", rig.tracker)) for t, p, q in zip(s.times, s.p, s.q)]
    events += [(t + button_delay, "button", (bool(b), t + button_clock))
               for t, b in zip(rig.button_times, rig.button_pressed)]
    events.sort(key=lambda e: e[0])
    settings = CaptureSettings(n_samples=3, window_s=0.03, still_m=5e-4, stale_s=1.0, tip_offsets={"tracker": rig.tip})
    run = CaptureRun(settings, tmp_path / "late.csv", display=CaptureDisplay(quiet(), tty=False))
    state = {}
    for t, name, payload in events:
        feed(run, t, name, payload, state=state)
    return run.session


def assert_every_touch_is_a_pair(s, rig):
    assert (s.n_pairs, s.n_restarted, s.n_dropped, s.n_refused) == (len(rig.touch_src), 0, 0, 0)
    assert np.linalg.norm(s.pairs().src - rig.touch_src, axis=1).max() < 5 * rig.noise_m
    assert np.linalg.norm(s.pairs().dst - rig.touch_dst, axis=1).max() < 5 * rig.noise_m


def test_a_stream_delivered_late_in_bursts_is_judged_by_its_stamps(tmp_path):
    """The tracker's messages arrive up to 150 ms late, in bursts (ROS 1 on a loaded machine): more
    than the 50 ms move plus the 30 ms window, so by arrival time the tracker would still look
    still at the previous touch and pair it with this one's haptic point; judged on the header
    stamps every pair holds the same touch on both sides."""
    rig = rigs.make_rig(seed=5, n_groups=3, move_s=0.05, hold_s=0.2)
    assert_every_touch_is_a_pair(run_rig_delivered(tmp_path, rig, lambda t: t + 0.15 * ((t * 3) % 1)), rig)


def test_a_press_that_arrives_before_the_last_hold_is_measured_restarts_nothing(tmp_path):
    """The tracker's messages held back and sent in a burst every 150 ms, longer than a whole touch
    (20 ms move + 60 ms hold): a press often arrives before the tracker's samples of the previous hold.
    Judged on stamps, the earlier press is still captured on them (not restarted by the later one),
    and every touch is a pair."""
    rig = rigs.make_rig(seed=6, n_groups=3)
    assert_every_touch_is_a_pair(run_rig_delivered(tmp_path, rig, lambda t: np.ceil(t / 0.15) * 0.15), rig)


@pytest.mark.parametrize("delay, clock", [(0.03, 0.0), (0.0, 5.0)])
def test_a_press_is_timed_by_its_stamp_from_the_first_one_on(tmp_path, delay, clock):
    """Every press 30 ms late, on a 60 ms hold that a 30 ms window must fit after the press: on the
    poses' clock its stamp maps through the haptic's offset (the button's own, from a message a
    press, would put each press at its arrival and miss every hold); on a clock 5 s off, its own."""
    rig = rigs.make_rig(seed=7, n_groups=2)
    assert_every_touch_is_a_pair(run_rig_delivered(tmp_path, rig, button_delay=delay, button_clock=clock), rig)


def test_a_second_press_while_moving_restarts_the_first():
    s = CaptureSession(CaptureSettings(n_samples=2, window_s=0.02, still_m=1e-4))
    for t in np.arange(0, 0.1, 0.005):                       # moving the whole time
        if t == 0.05:
            assert s.trigger(t)[-1].kind == "trigger"
        s.pose("haptic", t, [t, 0, 0], [0, 0, 0, 1])
        s.pose("tracker", t, [0, t, 0], [0, 0, 0, 1])
    assert s.trigger(0.1) == []                              # not decided until a sample after 0.1 arrives
    ev = feed_still(s, 0.1, 0.2, [0.1, 0, 0], [0, 0.1, 0])
    assert [e.kind for e in ev] == ["trigger", "pair"] and ev[0].text.startswith("trigger: restarted, hold still")
    assert s.n_restarted == 1 and s.n_pairs == 1 and np.allclose(s.src[0], [0.1, 0, 0])


def test_bad_settings_are_named():
    with pytest.raises(RegistrationError, match="still_m must be a length > 0"):
        CaptureSession(CaptureSettings(still_m=0.0))
    with pytest.raises(RegistrationError, match="method must be one of"):
        CaptureSettings(method="nope").check()


# --------------------------------------------------------------------------- the rig from bags
def test_tip_correction_brings_the_per_group_error_to_the_noise_prediction(rig_files):
    """The rig (known affine T, 0.1 mm noise per message, a 3 mm marker-to-tip offset, 12 × 6
    touches with the stylus tilted up to 35°): with the pivot-estimated tip the per-group error (RMS
    over the groups) is within 10 % of what the noise alone predicts; with the marker position it
    is several times larger."""
    rig, bag, pivot_bag, d = rig_files
    tip = pivot_from_bag(pivot_bag, TR, d / "tip.yaml", out=quiet())
    assert np.linalg.norm(tip.tip_offset - rig.tip) < 3e-5
    assert np.linalg.norm(read_transform_yaml(d / "tip.yaml").matrix[:3, 3] - rig.tip) < 3e-5
    sigma = rigs.rig_noise_sigma(rig, FAST["n_samples"])
    figures = {}
    for name, tip_path in (("marker", None), ("tip", d / "tip.yaml")):
        run = capture_pairs_bag(bag, H, TR, B, d / f"{name}.csv", tip_offset=tip_path, out=quiet(), **FAST)
        pairs = run.session.pairs()
        assert len(pairs) == 72 and list(dict.fromkeys(pairs.group)) == [f"g{i:02d}" for i in range(1, 13)]
        pred = np.sqrt(np.mean(expected_group_errors(pairs.src, pairs.group, sigma) ** 2))
        figures[name] = np.sqrt(np.mean(run.session.fit.group_rms_mm ** 2)) / pred
        # the haptic side is the tip already: every point within 5σ of the true touch (σ/√3 per axis, 3 axes)
        assert np.linalg.norm(pairs.src - rig.touch_src, axis=1).max() < 5 * rig.noise_m
    assert abs(figures["tip"] - 1) < 0.10, figures
    assert figures["marker"] > 4, figures
    T = run.session.fit.matrix
    assert np.abs(geometry.transform_points(T, rig.touch_src) - rig.touch_dst).max() < 1e-4


def test_the_bag_pivot_leaves_out_broken_poses(rig_files, tmp_path):
    """A pivot bag with NaN positions and non-unit quaternions among its poses: they are left out and
    counted, as the live capture hides them, and the tip is the clean recording's."""
    from pipelines.samples.capture_rig import PoseStream
    rig, _, pivot_bag, d = rig_files
    clean = rigs.pivot_poses()
    p, q = clean.p.copy(), clean.q.copy()
    p[[5, 50]] = np.nan
    q[[7, 70, 170]] *= 1.5
    broken = rigs.write_rig_bag(tmp_path / "broken.bag", pivot=PoseStream(clean.times, p, q))
    out = quiet()
    tip = pivot_from_bag(broken, TR, tmp_path / "tip.yaml", out=out)
    assert "left out 5 pose(s) with a non-finite value or a non-unit quaternion" in out.getvalue()
    keep = np.setdiff1d(np.arange(len(p)), [5, 50, 7, 70, 170])
    from pipelines.calibration.pivot import pivot_calibration
    want = pivot_calibration(np.array([geometry.pose_to_transform(p[i], q[i]) for i in keep]), method="robust")
    assert np.allclose(tip.tip_offset, want.tip_offset, atol=1e-9)
    assert np.linalg.norm(tip.tip_offset - rig.tip) < 3e-5


def test_the_csv_goes_unchanged_through_register_evaluate_and_the_transform_into_a_scene(rig_files, tmp_path):
    from ambf_plugin.config import load_scene
    from pipelines.cli import main
    rig, bag, _, d = rig_files
    csv = tmp_path / "pairs.csv"
    run = capture_pairs_bag(bag, H, TR, B, csv, transform=tmp_path / "T.yaml", tip_offset=d / "true_tip.yaml",
                            out=quiet(), **FAST)
    text = csv.read_text()
    assert text.startswith("# units: m\nsrc_x,src_y,src_z,dst_x,dst_y,dst_z,group\n")
    assert main(["register", "evaluate", str(csv), "--out", str(tmp_path / "ev")]) == 0
    rows = [r.split(",") for r in (tmp_path / "ev" / "per_group.csv").read_text().split()[1:]]
    assert [r[0] for r in rows] == [f"g{i:02d}" for i in range(1, 13)] and {r[1] for r in rows} == {"6"}
    assert np.allclose([float(r[2]) for r in rows], run.session.fit.group_rms_mm, rtol=1e-9)
    assert main(["register", "points", str(csv), "--method", "affine", "-o", str(tmp_path / "T2.yaml")]) == 0
    rec = read_transform_yaml(tmp_path / "T.yaml")
    assert np.abs(rec.matrix - read_transform_yaml(tmp_path / "T2.yaml").matrix).max() < 1e-12
    assert (rec.parent, rec.child, rec.transform_type) == ("tracker", "haptic", "affine")
    assert set(rec.extra["capture"]["group_rms_mm"]) == {f"g{i:02d}" for i in range(1, 13)}
    assert rec.extra["capture"]["predicted_next_point_rms_mm"] == pytest.approx(run.session.fit.next_point_mm)
    (tmp_path / "scene.yaml").write_text("objects:\n  stylus:\n    kind: body\n    topic: /haptic/measured_cp\n"
                                         "    T_pre: {file: T.yaml}\n")
    scene = load_scene(tmp_path / "scene.yaml")
    assert np.abs(scene.objects[0].chain.left - rec.matrix).max() < 1e-12 and not scene.objects[0].chain.pre_is_rigid


def test_a_bool_button_and_a_stopped_tracker_in_a_bag(tmp_path):
    """std_msgs/Bool triggers as Joy does; presses while the tracker is silent are refused, naming it."""
    rig = rigs.make_rig(seed=3, n_groups=2, gaps=[("tracker", 0.5, 0.95)])
    in_gap = int(np.sum((rig.press_times - rigs.T0_S > 0.5) & (rig.press_times - rigs.T0_S < 0.95 + 0.03)))
    bag = rigs.write_rig_bag(tmp_path / "gap.bag", rig, button_type="bool")
    out = io.StringIO()
    run = capture_pairs_bag(bag, H, TR, B, tmp_path / "p.csv", out=out, stale_s=0.1, **FAST)
    text = out.getvalue()
    assert f"tracker ({TR}) stale" in text and f"tracker ({TR}) is back" in text
    assert text.count("capture refused") == run.session.n_refused >= 2
    s = run.session                      # every press is a pair, refused, or restarted by the next press
    assert s.n_pairs + s.n_refused + s.n_restarted == 12 and s.n_dropped == 0
    assert s.n_refused >= in_gap - 1 and s.n_restarted <= 1
    assert len(read_point_pairs(tmp_path / "p.csv")) == run.session.n_pairs


def test_bag_errors_name_the_bag_and_topic(rig_files, tmp_path):
    _, bag, _, _ = rig_files
    with pytest.raises(FileFormatError, match=r"rig\.bag.*'/nope' \(button\) is not in the bag"):
        capture_pairs_bag(bag, H, TR, "/nope", tmp_path / "p.csv", out=quiet(), **FAST)
    with pytest.raises(FileFormatError, match=r"has type sensor_msgs/msg/Joy, expected geometry_msgs/msg/PoseStamped"):
        capture_pairs_bag(bag, B, TR, None, tmp_path / "p.csv", out=quiet(), **FAST)
    with pytest.raises(FileFormatError, match=r"given for haptic and button, which take different message types"):
        capture_pairs_bag(bag, B, TR, B, tmp_path / "p.csv", out=quiet(), **FAST)
    with pytest.raises(RegistrationError, match=r"sensor_msgs/Joy has 2 button\(s\); --button-index 5"):
        capture_pairs_bag(bag, H, TR, B, tmp_path / "p.csv", button_index=5, out=quiet(), **FAST)
