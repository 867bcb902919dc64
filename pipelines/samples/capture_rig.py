"""A simulated haptic–tracker rig for the live capture: a Touch-class stylus (1 kHz) whose tip
maps to the tracker frame by a known affine T, an OptiTrack-class marker on the stylus (120 Hz)
3 mm from the tip, a button, and a user who touches 12 places × 6 times, holding still at each.

:func:`make_rig` gives the message streams (arrival times, poses) and the truth;
:func:`pivot_poses` a pivot motion of the marker about the tip; :func:`write_rig_bag` writes
either as a ROS 1 bag (rosbags, no ROS); :func:`rig_noise_sigma` is the noise model's σ of one
captured pair. ``python -m pipelines.samples.capture_rig`` runs the capture on the rig
(from a bag, the same code path as live) with and without the tip-offset correction and prints
the per-group error of each beside what the noise alone predicts (``--seeds N``: and the spread of
the corrected figure over N seeds).
"""

import argparse
import io
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

SEED = 20260515
#: the stylus tip in the marker frame (m): 3 mm
TIP_OFFSET_M = np.array([1.0, 2.0, -2.0]) * 1e-3
HAPTIC_HZ, TRACKER_HZ = 1000.0, 120.0
NOISE_M = 1e-4                 # 0.1 mm per axis on every position message, both streams
ROT_NOISE_RAD = 1e-3           # tracker orientation noise per axis
WORKSPACE_MM = np.array([160.0, 120.0, 70.0])
GROUP_SIZE_MM = 30.0
T0_S = 1000.0                  # first message time (a bag needs times > 0)


def ground_truth_affine():
    """The rig's T_tracker_haptic (4×4, metres): rotation · per-axis scales · shear, translation."""
    T = np.eye(4)
    K = np.array([[1.010, 0.003, -0.002], [0.0, 0.992, 0.004], [0.0, 0.0, 1.005]])
    T[:3, :3] = Rotation.from_rotvec([0.4, -1.1, 0.3]).as_matrix() @ K
    T[:3, 3] = [0.35, -0.12, 1.25]
    return T


@dataclass
class PoseStream:
    """Messages of one pose topic: times (n,) s, p (n, 3) m, q (n, 4) xyzw."""

    times: np.ndarray
    p: np.ndarray
    q: np.ndarray

    def __len__(self):
        return len(self.times)


@dataclass
class Rig:
    """A simulated capture: ``haptic`` and ``tracker`` (:class:`PoseStream`, the tip pose of the
    stylus in the haptic frame, the marker pose in the tracker frame), ``button`` (times (m,),
    pressed (m,) bool: a press and a release per touch), and the truth: ``T`` (T_tracker_haptic),
    ``tip`` (3,) the tip in the marker frame, ``touch_src`` / ``touch_dst`` (K, 3) the true tip in
    each frame per touch, ``groups`` (K,), ``press_times`` (K,), ``noise_m`` / ``rot_noise_rad``
    per axis."""

    haptic: PoseStream
    tracker: PoseStream
    button_times: np.ndarray
    button_pressed: np.ndarray
    T: np.ndarray
    tip: np.ndarray
    touch_src: np.ndarray
    touch_dst: np.ndarray
    groups: np.ndarray
    press_times: np.ndarray
    noise_m: float
    rot_noise_rad: float
    settings: dict = field(default_factory=dict)


def _timeline(key_times, key_p, key_R, times):
    """Piecewise-linear positions and slerped rotations through keyframes, sampled at ``times``."""
    p = np.stack([np.interp(times, key_times, key_p[:, k]) for k in range(3)], axis=1)
    R = Slerp(key_times, key_R)(np.clip(times, key_times[0], key_times[-1]))
    return p, R


def make_rig(seed=SEED, n_groups=12, per_group=6, move_s=0.02, hold_s=0.06, press_delay_s=0.004,
             noise_m=NOISE_M, rot_noise_rad=ROT_NOISE_RAD, tip=TIP_OFFSET_M, max_tilt_deg=35.0,
             haptic_hz=HAPTIC_HZ, tracker_hz=TRACKER_HZ, gaps=(), lead_s=0.2) -> Rig:
    """Simulate a capture session.

    Touches: ``n_groups`` places in the Touch's 160 × 120 × 70 mm workspace, ``per_group`` touches
    each within a 30 mm cube about the place, each with its own stylus orientation (a tilt of up to
    ``max_tilt_deg`` about a random axis). For each touch the stylus moves for ``move_s`` (linear,
    slerp), holds for ``hold_s``; the button is pressed ``press_delay_s`` into the hold and released
    20 ms later. Messages: haptic at ``haptic_hz`` (tip position + ``noise_m`` per axis, exact
    orientation), tracker at ``tracker_hz`` (marker pose: tip − R·tip offset, + ``noise_m`` per axis
    and ``rot_noise_rad`` per axis). ``gaps``: (stream, start_s, end_s) intervals, seconds after the
    first message, in which that stream ('haptic', 'tracker' or 'button') sends nothing.
    ``lead_s``: still time before the first move. Returns :class:`Rig`.
    """
    rng = np.random.default_rng(seed)
    T = ground_truth_affine()
    k = n_groups * per_group
    centres = rng.uniform(-0.5, 0.5, (n_groups, 3)) * (WORKSPACE_MM - GROUP_SIZE_MM) * 1e-3
    src = (centres[:, None] + rng.uniform(-0.5, 0.5, (n_groups, per_group, 3)) * GROUP_SIZE_MM * 1e-3).reshape(-1, 3)
    axis = rng.normal(size=(k, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    R_h = Rotation.from_rotvec(axis * np.radians(rng.uniform(0, max_tilt_deg, (k, 1))))
    dst = src @ T[:3, :3].T + T[:3, 3]
    R_a = Rotation.from_matrix(np.linalg.svd(T[:3, :3])[0] @ np.linalg.svd(T[:3, :3])[2])
    R_mount = Rotation.from_rotvec([0.2, 0.9, -0.4])              # marker on the stylus
    R_t = R_a * R_h * R_mount
    # keyframes: rest at touch 0 for lead_s, then per touch: arrive (end of move), leave (end of hold)
    kt, kp_h, kR_h, kR_t, presses = [0.0], [src[0]], [R_h[0]], [R_t[0]], []
    t = lead_s
    for i in range(k):
        t += move_s
        kt += [t, t + hold_s]
        kp_h += [src[i], src[i]]
        kR_h += [R_h[i], R_h[i]]
        kR_t += [R_t[i], R_t[i]]
        presses.append(t + press_delay_s)
        t += hold_s
    kt, kp_h = np.array(kt), np.array(kp_h)
    kR_h, kR_t = Rotation.concatenate(kR_h), Rotation.concatenate(kR_t)
    duration = t + 0.1

    def stream(hz, name):
        # the two devices run on their own clocks: the haptic's ticks fall half a period after the
        # tracker's (so no two stamps coincide)
        times = np.arange(0.0, duration, 1.0 / hz) + (0.5 / hz if name == "haptic" else 0.0)
        for s, a, b in gaps:
            if s == name:
                times = times[(times < a) | (times >= b)]
        return times

    th = stream(haptic_hz, "haptic")
    p_h, Rh = _timeline(kt, kp_h, kR_h, th)
    haptic = PoseStream(T0_S + th, p_h + rng.normal(0, noise_m, p_h.shape), Rh.as_quat())
    tt = stream(tracker_hz, "tracker")
    p_src, _ = _timeline(kt, kp_h, kR_h, tt)
    Rt = Slerp(kt, kR_t)(np.clip(tt, kt[0], kt[-1]))
    tip_t = p_src @ T[:3, :3].T + T[:3, 3]
    marker = tip_t - Rt.apply(tip)
    Rt_noisy = Rotation.from_rotvec(rng.normal(0, rot_noise_rad, (len(tt), 3))) * Rt
    tracker = PoseStream(T0_S + tt, marker + rng.normal(0, noise_m, marker.shape), Rt_noisy.as_quat())
    bt = np.sort(np.concatenate([presses, np.array(presses) + 0.02]))
    bp = np.isin(bt, presses)
    keep = np.ones(len(bt), bool)
    for s, a, b in gaps:
        if s == "button":
            keep &= (bt < a) | (bt >= b)
    groups = np.repeat([f"g{g + 1:02d}" for g in range(n_groups)], per_group)
    settings = {"seed": seed, "n_groups": n_groups, "per_group": per_group, "move_s": move_s, "hold_s": hold_s,
                "haptic_hz": haptic_hz, "tracker_hz": tracker_hz, "max_tilt_deg": max_tilt_deg,
                "gaps": [list(g) for g in gaps]}
    return Rig(haptic=haptic, tracker=tracker, button_times=T0_S + bt[keep], button_pressed=bp[keep], T=T,
               tip=np.asarray(tip, float), touch_src=src, touch_dst=dst, groups=groups,
               press_times=T0_S + np.array(presses), noise_m=noise_m, rot_noise_rad=rot_noise_rad, settings=settings)


def pivot_poses(tip=TIP_OFFSET_M, n=600, hz=TRACKER_HZ, max_deg=30.0, noise_m=NOISE_M, rot_noise_rad=ROT_NOISE_RAD,
                seed=SEED + 1) -> PoseStream:
    """Marker poses (tracker frame) of the stylus pivoting about its tip in a divot: a cone sweep
    of up to ``max_deg`` plus a twist, ``n`` poses at ``hz``, with the rig's noise."""
    rng = np.random.default_rng(seed)
    pivot = np.array([0.30, -0.10, 1.22])
    u = np.linspace(0, 1, n)
    tilt = np.radians(max_deg) * (0.4 + 0.6 * np.abs(np.sin(3 * np.pi * u)))
    az = 4 * np.pi * u
    R = (Rotation.from_rotvec(np.stack([np.cos(az), np.sin(az), 0 * az], 1) * tilt[:, None])
         * Rotation.from_rotvec(np.stack([0 * u, 0 * u, np.radians(60) * np.sin(2 * np.pi * u)], 1))
         * Rotation.from_rotvec([0.2, 0.9, -0.4]))
    p = pivot - R.apply(tip)
    R_noisy = Rotation.from_rotvec(rng.normal(0, rot_noise_rad, (n, 3))) * R
    return PoseStream(T0_S + np.arange(n) / hz, p + rng.normal(0, noise_m, p.shape), R_noisy.as_quat())


def rig_noise_sigma(rig: Rig, n_samples: int, tip_error_m=None) -> float:
    """σ per axis (m) of one captured pair's residual under the rig's noise model, when each side
    is the mean of ``n_samples`` independent messages: (σ²_tracker + s̄² σ²_haptic + (2/3) σ²_rot
    ‖tip‖²) / n, s̄² the mean squared singular value of T's 3×3 block (the haptic noise seen in
    the tracker frame) and (2/3) σ²_rot ‖tip‖² the per-axis variance of a rotation error δθ × tip.
    ``tip_error_m`` (3,): an error of the tip offset used, which varies with the stylus orientation
    and is left out here (not noise)."""
    s2 = float(np.mean(np.linalg.svd(rig.T[:3, :3], compute_uv=False) ** 2))
    var = rig.noise_m ** 2 * (1 + s2) + 2 / 3 * rig.rot_noise_rad ** 2 * float(rig.tip @ rig.tip)
    return float(np.sqrt(var / n_samples))


# --------------------------------------------------------------------------- bags
RIG_TOPICS = {"haptic": "/haptic/measured_cp", "tracker": "/optitrack/stylus/pose", "button": "/haptic/button"}


def write_rig_bag(path, rig: Rig = None, topics=None, button_type="joy", pivot: PoseStream = None):
    """Write a rig (haptic and tracker PoseStamped, the button as sensor_msgs/Joy with button 0 or
    std_msgs/Bool) or a pivot recording (tracker PoseStamped only) as a ROS 1 bag; record time =
    header stamp = the message time. topics: stream → topic (default :data:`RIG_TOPICS`).
    Returns the path."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS1_NOETIC)
    P = ts.types
    topics = dict(RIG_TOPICS, **(topics or {}))

    def header(t, frame):
        ns = int(round(t * 1e9))
        return P["std_msgs/msg/Header"](seq=0, stamp=P["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                        frame_id=frame)

    def pose(t, p, q, frame):
        return P["geometry_msgs/msg/PoseStamped"](header=header(t, frame), pose=P["geometry_msgs/msg/Pose"](
            position=P["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=P["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))

    items = []                                   # (time, topic, msgtype, message)
    pose_type = "geometry_msgs/msg/PoseStamped"
    streams = [("tracker", pivot, "tracker")] if pivot is not None else [("haptic", rig.haptic, "haptic_base"),
                                                                        ("tracker", rig.tracker, "tracker")]
    for name, s, frame in streams:
        items += [(t, topics[name], pose_type, pose(t, p, q, frame)) for t, p, q in zip(s.times, s.p, s.q)]
    if pivot is None:
        for t, pressed in zip(rig.button_times, rig.button_pressed):
            if button_type == "joy":
                msg = P["sensor_msgs/msg/Joy"](header=header(t, ""), axes=np.zeros(0, np.float32),
                                               buttons=np.array([int(pressed), 0], np.int32))
                items.append((t, topics["button"], "sensor_msgs/msg/Joy", msg))
            else:
                items.append((t, topics["button"], "std_msgs/msg/Bool", P["std_msgs/msg/Bool"](data=bool(pressed))))
    items.sort(key=lambda x: x[0])
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    with Writer(tmp) as w:
        conns = {}
        for t, topic, msgtype, msg in items:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], int(round(t * 1e9)), ts.serialize_ros1(msg, msgtype))
    tmp.replace(path)
    return path


# --------------------------------------------------------------------------- the demonstration
def demonstrate(out_dir, seed=SEED, n_samples=3, window_s=0.03, still_mm=0.5, out=None):
    """Capture the rig from a bag with and without the tip-offset correction (the tip estimated
    by a pivot capture of :func:`pivot_poses`) and compare the per-group errors with the noise
    prediction. Returns {name: (measured RMS over groups mm, predicted mm, per-group errors)}."""
    from ..registration.capture import expected_group_errors
    from ..registration.capture_files import capture_pairs_bag, pivot_from_bag
    out = out or sys.stdout
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rig = make_rig(seed)
    bag = write_rig_bag(out_dir / "rig.bag", rig)
    pbag = write_rig_bag(out_dir / "pivot.bag", pivot=pivot_poses())
    tip = pivot_from_bag(pbag, RIG_TOPICS["tracker"], out_dir / "tip.yaml", tool_frame="marker", out=io.StringIO())
    print(f"pivot: tip {np.round(tip.tip_offset * 1e3, 4).tolist()} mm (truth {np.round(rig.tip * 1e3, 4).tolist()} mm), "
          f"error {np.linalg.norm(tip.tip_offset - rig.tip) * 1e6:.1f} µm", file=out)
    results = {}
    sigma = rig_noise_sigma(rig, n_samples)
    for name, tip_path in (("no tip correction", None), ("tip correction", out_dir / "tip.yaml")):
        csv = out_dir / f"pairs_{'tip' if tip_path else 'marker'}.csv"
        run = capture_pairs_bag(bag, RIG_TOPICS["haptic"], RIG_TOPICS["tracker"], RIG_TOPICS["button"], csv,
                                n_samples=n_samples, window_s=window_s, still_mm=still_mm, tip_offset=tip_path,
                                out=io.StringIO())
        f = run.session.fit
        pairs = run.session.pairs()
        pred = expected_group_errors(pairs.src, pairs.group, sigma)
        measured = float(np.sqrt(np.mean(f.group_rms_mm ** 2)))
        predicted = float(np.sqrt(np.mean(pred ** 2)))
        results[name] = (measured, predicted, f.group_rms_mm)
        print(f"{name:18s}: {run.session.n_pairs} pairs, per-group RMS error: RMS over groups {measured:.4f} mm, "
              f"median {np.median(f.group_rms_mm):.4f}, max {f.group_rms_mm.max():.4f} mm; noise alone predicts "
              f"{predicted:.4f} mm (ratio {measured / predicted:.3f})", file=out)
    return results


def seed_spread(out_dir, seeds, n_samples=3, out=None):
    """The tip-corrected ratio (measured / predicted per-group error) of the rig over ``seeds``
    (the true tip offset): how far one capture's figure strays from the noise prediction by chance."""
    from ..registration.capture import expected_group_errors
    from ..registration.capture_files import capture_pairs_bag
    from ..io import TransformRecord
    from .. import geometry
    from ..io import write_transform_yaml
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tip = write_transform_yaml(out_dir / "true_tip.yaml", TransformRecord(matrix=geometry.make_transform(None, TIP_OFFSET_M)))
    ratios = []
    for seed in seeds:
        rig = make_rig(seed)
        bag = write_rig_bag(out_dir / "seed.bag", rig)
        run = capture_pairs_bag(bag, RIG_TOPICS["haptic"], RIG_TOPICS["tracker"], RIG_TOPICS["button"],
                                out_dir / "seed.csv", n_samples=n_samples, window_s=0.03, still_mm=0.5, tip_offset=tip,
                                out=io.StringIO())
        pairs = run.session.pairs()
        pred = expected_group_errors(pairs.src, pairs.group, rig_noise_sigma(rig, n_samples))
        ratios.append(np.sqrt(np.mean(run.session.fit.group_rms_mm ** 2)) / np.sqrt(np.mean(pred ** 2)))
    r = np.array(ratios)
    dof = 3 * 72 - 12
    print(f"tip-corrected ratio over {len(r)} seeds: mean {r.mean():.3f}, std {r.std(ddof=1):.3f} (theory "
          f"1/sqrt(2*{dof}) = {1 / np.sqrt(2 * dof):.3f}), min {r.min():.3f}, max {r.max():.3f}", file=out or sys.stdout)
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for the bags, tip.yaml and the pairs CSVs")
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--seeds", type=int, default=0, metavar="N",
                    help="also the tip-corrected ratio over N more seeds (0, 1, …, N-1)")
    args = ap.parse_args(argv)
    demonstrate(args.out, args.seed)
    if args.seeds:
        seed_spread(args.out, range(args.seeds))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
