"""session build, register digitize and bag export, against independently computed truth."""

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation, Slerp

from conftest import random_transform
from pipelines.errors import FileFormatError, RegistrationError
from pipelines.io import (CameraModel, TransformRecord, read_points, read_points_frame, read_tum, write_camera_yaml,
                          write_transform_yaml, write_tum)
from pipelines.registration.digitize import digitize_files, digitize_points
from pipelines.session import read_session
from pipelines.geometry import mean_pose
from pipelines.session_build import build_session

RNG_SEED = 11


def smooth_track(rng, times, scale=0.05):
    """Poses along a smooth path: slerp between random key rotations, cubic-ish translations."""
    keys = np.linspace(times[0] - 0.1, times[-1] + 0.1, 6)
    rots = Slerp(keys, Rotation.from_rotvec(rng.normal(0, 0.4, (6, 3))))(times)
    T = np.tile(np.eye(4), (len(times), 1, 1))
    T[:, :3, :3] = rots.as_matrix()
    T[:, :3, 3] = rng.normal(0, scale, 3) + np.sin(np.outer(times, [1.3, 0.7, 2.1])) * scale
    return T


def interp(times, T, tq):
    """Independent reference interpolation (scipy Slerp + linear translation)."""
    R = Slerp(times, Rotation.from_matrix(T[:, :3, :3]))(tq).as_matrix()
    t = np.stack([np.interp(tq, times, T[:, k, 3]) for k in range(3)], axis=1)
    out = np.tile(np.eye(4), (len(tq), 1, 1))
    out[:, :3, :3], out[:, :3, 3] = R, t
    return out


@pytest.fixture()
def rig(tmp_path):
    rng = np.random.default_rng(RNG_SEED)
    t_tr = np.arange(0.0, 2.0, 0.01) + 100.0
    T_mic, T_drill = smooth_track(rng, t_tr), smooth_track(rng, t_tr)
    X, M, T_lr = random_transform(rng, 0.1), random_transform(rng, 0.05), random_transform(rng, 0.03)
    write_tum(tmp_path / "Microscope.tum", t_tr, T_mic)
    # the drill is hidden for 0.2 s: the frames there get no drill pose
    hid = (t_tr > 100.9) & (t_tr < 101.1)
    write_tum(tmp_path / "Drill.tum", t_tr, T_drill)
    rows = [ln for ln in (tmp_path / "Drill.tum").read_text().splitlines() if not ln.startswith("#")]
    (tmp_path / "Drill.tum").write_text("".join("0 0 0 0 0 0 0 0\n" if h else ln + "\n" for ln, h in zip(rows, hid)))
    for name, T in (("X.yaml", X), ("M.yaml", M), ("T_left_right.yaml", T_lr)):
        write_transform_yaml(tmp_path / name, TransformRecord(matrix=T, parent="a", child="b"))
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    for side in ("left", "right"):
        write_camera_yaml(tmp_path / f"{side}.yaml", CameraModel(K, np.zeros(5), 640, 480))
    frame_t = np.arange(0.05, 1.9, 1 / 30) + 100.0 - 0.02       # video clock: 20 ms behind
    (tmp_path / "frames.csv").write_text("file,frame_time\n" + "".join(f"f{i}.png,{float(t)!r}\n" for i, t in enumerate(frame_t)))
    (tmp_path / "mesh.stl").write_text("solid x\nendsolid x\n")
    spec = {"name": "t", "offset_s": 0.02,
            "rig": {"marker": "Microscope.tum", "hand_eye": "X.yaml"},
            "cameras": {"left": {"camera": "left.yaml", "frames": "frames.csv"},
                        "right": {"camera": "right.yaml", "frames": "frames.csv", "T_rig_camera": "T_left_right.yaml"}},
            "objects": {"drill": {"mesh": "mesh.stl", "units": "mm", "id": 1, "marker": "Drill.tum",
                                  "marker_to_object": "M.yaml", "keypoints": {"tip": [0, 0, 0.1]}}}}
    (tmp_path / "spec.yaml").write_text(yaml.safe_dump(spec))
    return dict(path=tmp_path, t_tr=t_tr, T_mic=T_mic, T_drill=T_drill, X=X, M=M, T_lr=T_lr, frame_t=frame_t, hid=hid)


def test_session_build_matches_the_chain_computed_independently(rig):
    out = rig["path"] / "session"
    built = build_session(rig["path"] / "spec.yaml", out)
    tq = rig["frame_t"] + 0.02
    near_hidden = (tq > 100.9 - 0.01) & (tq < 101.1 + 0.01)
    for cam, T_rig_cam in (("left", np.eye(4)), ("right", rig["T_lr"])):
        tum = read_tum(out / "poses" / f"{cam}_drill.tum")
        expect_t = rig["frame_t"][~near_hidden]
        np.testing.assert_allclose(tum.times, expect_t, atol=1e-9)
        cam_T = interp(rig["t_tr"], rig["T_mic"], tq[~near_hidden]) @ rig["X"] @ T_rig_cam
        ref = np.linalg.inv(cam_T) @ interp(rig["t_tr"][~rig["hid"]], rig["T_drill"][~rig["hid"]], tq[~near_hidden]) @ rig["M"]
        np.testing.assert_allclose(tum.T, ref, atol=1e-9)
        assert built.counts[(cam, "drill")] == int((~near_hidden).sum()) < len(tq)
    ses = read_session(out / "session.yaml")                   # the renderer's reader accepts it
    assert set(ses.cameras) == {"left", "right"} and ses.objects["drill"].keypoints["tip"][2] == 0.1


def test_session_build_static_rig_uses_the_mean_pose(rig):
    spec = yaml.safe_load((rig["path"] / "spec.yaml").read_text())
    spec["rig"]["static"] = True
    (rig["path"] / "spec.yaml").write_text(yaml.safe_dump(spec))
    built = build_session(rig["path"] / "spec.yaml", rig["path"] / "s2")
    assert built.static_spread[0] > 1e-3 and "really static" in built.summary()


def test_session_build_names_the_bad_key(rig):
    spec = yaml.safe_load((rig["path"] / "spec.yaml").read_text())
    spec["objects"]["drill"]["marker_to_objekt"] = "M.yaml"
    (rig["path"] / "spec.yaml").write_text(yaml.safe_dump(spec))
    with pytest.raises(FileFormatError, match="objects.drill.marker_to_objekt: unknown key"):
        build_session(rig["path"] / "spec.yaml", rig["path"] / "s3")
    spec["objects"]["drill"].pop("marker_to_objekt")
    spec["rig"]["hand_eye"] = "missing.yaml"
    (rig["path"] / "spec.yaml").write_text(yaml.safe_dump(spec))
    with pytest.raises(FileFormatError, match="rig.hand_eye: no such file"):
        build_session(rig["path"] / "spec.yaml", rig["path"] / "s3")


def test_mean_pose_of_noisy_samples():
    rng = np.random.default_rng(3)
    T0 = random_transform(rng, 0.2)
    def small():
        D = np.eye(4)
        D[:3, :3] = Rotation.from_rotvec(rng.normal(0, 1e-3, 3)).as_matrix()
        D[:3, 3] = rng.normal(0, 1e-4, 3)
        return D
    T = np.stack([T0 @ small() for _ in range(400)])
    Tm, dt, dr = mean_pose(T)
    assert np.linalg.norm(Tm[:3, 3] - T0[:3, 3]) < 3 * 1e-4 / np.sqrt(400) * 2 and dt > 1e-4
    assert np.allclose(Tm[:3, :3] @ Tm[:3, :3].T, np.eye(3), atol=1e-12)


def test_digitize_points_in_the_reference_frame(tmp_path):
    rng = np.random.default_rng(5)
    n = 50
    tip = np.array([0.01, -0.02, 0.15])
    T_ref = random_transform(rng, 0.3)
    surface = rng.uniform(-0.03, 0.03, (n, 3))                  # points in the reference frame
    T_ptr = []
    for p in surface:
        R = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_matrix()
        world = T_ref[:3, :3] @ p + T_ref[:3, 3]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, world - R @ tip
        T_ptr.append(T)
    t = 1.0 + np.arange(n) * 0.01
    res = digitize_points(t, T_ptr, tip, t + 3e-4, np.repeat(T_ref[None], n, 0), max_dt=1e-3)
    np.testing.assert_allclose(res.points, surface, atol=1e-12)
    write_tum(tmp_path / "ptr.tum", t, np.array(T_ptr))
    write_tum(tmp_path / "ref.tum", t[::2], np.repeat(T_ref[None], (n + 1) // 2, 0))   # half the reference samples
    write_transform_yaml(tmp_path / "tip.yaml", TransformRecord(matrix=np.block([[np.eye(3), tip[:, None]],
                                                                                 [np.zeros((1, 3)), np.ones((1, 1))]]),
                                                                parent="ptr", child="tip"))
    r = digitize_files(tmp_path / "ptr.tum", tmp_path / "tip.yaml", tmp_path / "pts.csv", tmp_path / "ref.tum")
    assert r.n_unpaired == n // 2 and "without a reference pose" in r.summary()
    np.testing.assert_allclose(read_points(tmp_path / "pts.csv"), surface[::2], atol=1e-12)
    assert read_points_frame(tmp_path / "pts.csv") == "ref"            # the reference TUM's name
    digitize_files(tmp_path / "ptr.tum", tmp_path / "tip.yaml", tmp_path / "pts_tracker.csv")
    assert read_points_frame(tmp_path / "pts_tracker.csv") == "tracker"
    with pytest.raises(RegistrationError, match="within 1 ms"):
        digitize_points(t, T_ptr, tip, t + 0.5, np.repeat(T_ref[None], n, 0), max_dt=1e-3)


def write_pose_bag(bag, n, hidden):
    """A ROS 1 bag with PoseStamped on /atracsys/Drill and /atracsys/Phantom, ``n`` messages each
    at 100 Hz from t = 10 s, x = 1 mm per message; ``hidden(tool, i)`` gives the Atracsys bridge's
    hidden message (stamp 0, zero pose)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS1_NOETIC)
    PoseStamped, Header = ts.types["geometry_msgs/msg/PoseStamped"], ts.types["std_msgs/msg/Header"]
    Pose, Point, Quat = ts.types["geometry_msgs/msg/Pose"], ts.types["geometry_msgs/msg/Point"], ts.types["geometry_msgs/msg/Quaternion"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    with Writer(bag) as w:
        conns = {tool: w.add_connection(f"/atracsys/{tool}/measured_cp", PoseStamped.__msgtype__, typestore=ts)
                 for tool in ("Drill", "Phantom")}
        for i in range(n):
            for tool, c in conns.items():
                h = hidden(tool, i)
                stamp = Time(sec=0, nanosec=0) if h else Time(sec=10, nanosec=i * 10_000_000)
                msg = PoseStamped(header=Header(seq=i, stamp=stamp, frame_id="tracker"),
                                  pose=Pose(position=Point(x=0.0 if h else 0.001 * i, y=0.0, z=0.0),
                                            orientation=Quat(x=0, y=0, z=0, w=1)))
                w.write(c, 10 * 10**9 + i * 10**7, ts.serialize_ros1(msg, PoseStamped.__msgtype__))


def test_bag_export_writes_one_tum_per_tool(tmp_path):
    from pipelines.bag import export_poses, tool_name
    bag = tmp_path / "t.bag"
    write_pose_bag(bag, 20, lambda tool, i: tool == "Drill" and i in (3, 4))
    res = export_poses(bag, tmp_path / "out")
    drill = read_tum(tmp_path / "out" / "Drill.tum")
    assert len(drill.times) == 18 and "2 hidden" in res.summary()
    np.testing.assert_allclose(drill.T[:, 0, 3], [0.001 * i for i in range(20) if i not in (3, 4)])
    assert len(read_tum(tmp_path / "out" / "Phantom.tum").times) == 20
    assert tool_name("/atracsys/Pointer/measured_cp") == "Pointer" and tool_name("/vicon/a/b") == "vicon_a_b"
    with pytest.raises(FileFormatError, match="not in the bag"):
        export_poses(bag, tmp_path / "o2", topics=["/atracsys/Nope/measured_cp"])


def test_bag_export_of_a_named_topic_that_is_always_hidden_is_an_error(tmp_path):
    from pipelines.bag import export_poses
    bag = tmp_path / "t.bag"
    write_pose_bag(bag, 10, lambda tool, i: tool == "Drill")
    # all topics: the hidden tool is a note, the other is written
    res = export_poses(bag, tmp_path / "all")
    assert sorted(p.name for p in (tmp_path / "all").iterdir()) == ["Phantom.tum"]
    assert "no visible pose, not written" in res.summary()
    # named: an error naming the bag and the topic, and nothing written (not even the good topic)
    with pytest.raises(FileFormatError) as e:
        export_poses(bag, tmp_path / "named", topics=["/atracsys/Phantom/measured_cp", "/atracsys/Drill/measured_cp"])
    assert str(e.value).startswith(f"{bag}: topic /atracsys/Drill/measured_cp: no visible pose to export (10 messages: "
                                   "10 hidden"), str(e.value)
    assert not (tmp_path / "named").exists()


def test_digitize_windows_give_landmark_pairs_and_spans(tmp_path):
    rng = np.random.default_rng(8)
    tip = np.array([0.0, 0.0, 0.12])
    marks = {"a": [0.01, 0.0, 0.0], "b": [0.0, 0.02, 0.0], "c": [-0.01, -0.01, 0.005]}
    times, T_ptr = [], []
    t = 1.0
    for name, p in marks.items():                      # 20 noisy samples resting on each landmark
        for _ in range(20):
            R = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, np.array(p) + rng.normal(0, 1e-5, 3) - R @ tip
            T_ptr.append(T)
            times.append(t)
            t += 0.01
        t += 0.5
    write_tum(tmp_path / "ptr.tum", np.array(times), np.array(T_ptr))
    write_transform_yaml(tmp_path / "tip.yaml", TransformRecord(matrix=np.block([[np.eye(3), tip[:, None]],
                                                                                 [np.zeros((1, 3)), np.ones((1, 1))]]),
                                                                parent="ptr", child="tip"))
    (tmp_path / "win.csv").write_text("name,t_start,t_end\n" + "".join(
        f"{n},{1.0 + k * 0.7 + 0.02},{1.0 + k * 0.7 + 0.17}\n" for k, n in enumerate(marks)))
    model = {n: np.array(p) + [0.1, 0, 0] for n, p in marks.items()}          # the mesh is 10 cm away
    (tmp_path / "model.csv").write_text("# units: m\nname,x,y,z\n" + "".join(
        f"{n},{p[0]},{p[1]},{p[2]}\n" for n, p in reversed(list(model.items()))))
    res = digitize_files(tmp_path / "ptr.tum", tmp_path / "tip.yaml", tmp_path / "pairs.csv",
                         windows=tmp_path / "win.csv", model_points=tmp_path / "model.csv")
    np.testing.assert_allclose(res.points, list(marks.values()), atol=1e-5)
    from pipelines.io import read_point_pairs
    pairs = read_point_pairs(tmp_path / "pairs.csv")
    np.testing.assert_allclose(pairs.src - pairs.dst, np.tile([0.1, 0, 0], (3, 1)), atol=1e-5)
    assert list(pairs.group) == list(marks)
    (tmp_path / "span.csv").write_text("t_start,t_end\n1.0,1.195\n")             # the first landmark only
    span = digitize_files(tmp_path / "ptr.tum", tmp_path / "tip.yaml", tmp_path / "s.csv", windows=tmp_path / "span.csv")
    assert len(span.points) == 20 and len(read_points(tmp_path / "s.csv")) == 20
    (tmp_path / "bad.csv").write_text("name,t_start,t_end\nz,50,51\n")
    with pytest.raises(RegistrationError, match="window.*of z"):
        digitize_files(tmp_path / "ptr.tum", tmp_path / "tip.yaml", tmp_path / "x.csv", windows=tmp_path / "bad.csv")
    # a landmark name given twice, in the windows or in the model points, is refused with both lines
    rows = (tmp_path / "win.csv").read_text().splitlines()
    (tmp_path / "dup_win.csv").write_text("\n".join(rows + [rows[1]]) + "\n")
    with pytest.raises(FileFormatError, match=r"dup_win\.csv:5: name 'a' given twice \(first on line 2\)"):
        digitize_files(tmp_path / "ptr.tum", tmp_path / "tip.yaml", tmp_path / "d.csv", windows=tmp_path / "dup_win.csv",
                       model_points=tmp_path / "model.csv")
    rows = (tmp_path / "model.csv").read_text().splitlines()
    (tmp_path / "dup_model.csv").write_text("\n".join(rows + [rows[2]]) + "\n")
    with pytest.raises(FileFormatError, match=r"dup_model\.csv:6: name 'c' given twice \(first on line 3\)"):
        digitize_files(tmp_path / "ptr.tum", tmp_path / "tip.yaml", tmp_path / "d.csv", windows=tmp_path / "win.csv",
                       model_points=tmp_path / "dup_model.csv")
    assert not (tmp_path / "d.csv").exists()


@pytest.mark.parametrize("fault, expected", [
    ("late", "never pairs"),            # the drill's recording starts after the video ends
    ("hidden", "20 hidden stamp-0 lines"),  # the drill is hidden in every line (stamp 0)
])
def test_session_build_marker_that_never_pairs_is_one_line(rig, fault, expected):
    from test_cli import run
    drill = rig["path"] / "Drill.tum"
    if fault == "late":
        write_tum(drill, rig["t_tr"] + 500.0, rig["T_drill"])
    else:
        drill.write_text("0 0 0 0 0 0 0 0\n" * 20)
    out = rig["path"] / "s4"
    p = run("session", "build", str(rig["path"] / "spec.yaml"), "--out", str(out), ok=False)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert str(drill) in lines[0] and expected in lines[0], lines[0]
    assert not out.exists() and not list(rig["path"].glob("s4*"))
