"""Make the synthetic rig session: a recorded session of a tracked ENT/otology set-up with its
ground truth, for the demo and for tests (datasets/sample_session.md describes the layout).

The rig: an optical tracker (100 Hz, fusionTrack 500 class noise, hidden intervals) that
follows a pointer, a drill, a phantom and a stereo microscope by their markers; the microscope
films interlaced 640×480 stereo video at 30 fps whose clock runs ``OFFSET_S`` from the
tracker's. Six sequences are recorded, each as a ROS 1 bag and as image folders + TUM files:
a board calibration (45 stations, tilts 15–50°), a hand-eye sweep, two pivots (pointer, drill),
a digitisation of the phantom with the pointer (landmark touches with their foot-pedal windows,
then a trace over the surface), and a drilling sequence.

Library use (``from pipelines.samples import rig_session``)::

    generate(out_dir, seed=7, quick=False)   # writes the session (atomically), returns the path
    ensure_sample_session(cache_dir=None)    # a cached copy, regenerated when missing or stale
    content_hash(directory)                  # sha256 over all files

Command line: ``python -m pipelines.samples.rig_session --out DIR [--seed N] [--quick]`` (or the
checkout's ``datasets/make_sample_session.py``) prints the path and the content hash. The same
seed gives byte-identical files. The default cache is :func:`cache_root` ``/ "sample_session"``.
"""

import argparse
import hashlib
import importlib.util
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

# the drilling images are rendered off screen; PyOpenGL picks its platform when first imported
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from .. import geometry as g                                            # noqa: E402
from ..camera.board import Board, write_board_yaml                      # noqa: E402
from ..errors import AmbfppError                                        # noqa: E402
from ..io import (CameraModel, TransformRecord, _plain, atomic_write, write_camera_yaml,  # noqa: E402
                  npy_bytes, write_frames_csv, write_transform_yaml, write_tum)

SEED = 7
#: pose_tracker(t_frame + OFFSET_S) matches the frame (the convention of pipelines/sync/align.py):
#: a frame stamped t (video clock) was exposed at t + OFFSET_S on the tracker's clock
OFFSET_S = -0.0237
FPS = 30
NS = 1_000_000_000
FRAME_NS = NS / FPS
FIELD_DELAY_NS = round(NS / 60)
#: tracker clock at the start of the first sequence (an arbitrary fixed date: no wall clock)
T0_NS = 1_718_000_000 * NS
SEQUENCE_SPACING_NS = 120 * NS
#: the first frame's video stamp after its sequence's tracker start, and the tracker tail after
#: the last field
FIRST_FRAME_NS = 300_000_000
TAIL_NS = 300_000_000
STATION_PERIOD_NS = NS
SEQUENCES = ("calibration", "handeye", "pivot_pointer", "pivot_drill", "digitization", "drilling", "surface")
TOOLS = ("Pointer", "Drill", "Phantom", "Microscope")
CAMERA_NAMES = ("left", "right")
#: frames / seconds per sequence: full session and the quick one of the tests
#: (digitization_s: the surface tracing, after the landmark touches of scene.digitization_plan)
SIZES = {False: {"calibration_stations": 45, "handeye_frames": 150, "drilling_frames": 60, "pivot_s": 8.0,
                 "digitization_s": 7.0, "surface_frames": 4},
         True: {"calibration_stations": 4, "handeye_frames": 8, "drilling_frames": 6, "pivot_s": 3.0,
                "digitization_s": 3.2, "surface_frames": 2}}
#: the still surface view: one frame every 0.2 s (independent image noise, nothing moves)
SURFACE_PERIOD_NS = 200_000_000
#: hidden intervals (40–150 ms) planned per moving tool
HIDDEN_INTERVALS = {"handeye": 2, "pivot_pointer": 2, "pivot_drill": 2, "digitization": 3, "drilling": 3}
#: calibration stations: board tilt range (degrees) and distance (m); tilts of 15–50° pin down the
#: focal length at this narrow field of view (σ fx ≈ 1.5 px with 20 stations tilted ≤ 35°)
CALIBRATION_TILT_DEG = (15.0, 50.0)
CALIBRATION_DISTANCE_M = (0.21, 0.30)
#: the foot-pedal window of a landmark touch: the middle PEDAL_WINDOW_S of each rest
PEDAL_WINDOW_S = 0.3
#: a transit sample must clear the surface by this much (m), or the scene breaks its promise
MIN_TRANSIT_CLEARANCE_M = 5e-5
#: the generation also depends on these library modules (their code shapes the output; a package
#: counts with every .py file under it)
DEPENDENCIES = ("pipelines.geometry", "pipelines.io", "pipelines.camera.board", "pipelines.camera.synthetic")
HASH_FILE = "GENERATOR_HASH"
#: environment variable naming the cache folder of generated sample data (see cache_root)
CACHE_ENV = "AMBFPP_CACHE"
#: the folder that holds the ``pipelines`` package (a checkout's root, or site-packages)
_ROOT = Path(__file__).resolve().parents[2]


class SampleSessionError(AmbfppError):
    """The sample session could not be generated (a scene that breaks its own promises)."""


def _helpers():
    """(scene, imaging, recording): the modules of :mod:`pipelines.samples.rig`."""
    from .rig import imaging, recording, scene
    return scene, imaging, recording


def cache_root() -> Path:
    """The folder of generated sample data: ``$AMBFPP_CACHE`` when set; in a source checkout
    (``pipelines/`` beside ``pyproject.toml`` and ``datasets/``) its ``datasets/.cache``; else
    ``$XDG_CACHE_HOME/ambfpp`` (default ``~/.cache/ambfpp``), as for an installed package."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    if (_ROOT / "pyproject.toml").is_file() and (_ROOT / "datasets").is_dir():
        return _ROOT / "datasets" / ".cache"
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "ambfpp"


def _static(T):
    return lambda u: np.repeat(np.asarray(T)[None], len(u), axis=0)


# --------------------------------------------------------------------------- the session
@dataclass
class Session:
    """What a generation run shares: output folder, seed, sizes, the scene's fixed parts and
    the ground truth being collected (``truth``, written last)."""

    out: Path
    seed: int
    quick: bool
    progress: bool
    sizes: dict
    scene: object
    imaging: object
    recording: object
    board: Board
    grid: object = None
    board_texture: object = None
    digitization: object = None
    renderer: object = None
    truth: dict = field(default_factory=dict)

    def rng(self, *key):
        """A Generator for one purpose (key of small integers), independent of call order."""
        return np.random.default_rng([self.seed, *key])

    def bar(self, name, total):
        from tqdm import tqdm
        return tqdm(total=total, desc=f"{name:<14}", unit="frame" if total > 1 else "seq", leave=True,
                    disable=not self.progress, file=sys.stderr)


def _write_fixed_files(s):
    """board.yaml, meshes/, cad/ and the camera YAMLs of the ground truth."""
    import trimesh
    sc = s.scene
    write_board_yaml(s.out / "board.yaml", s.board, units="mm")
    V, F = sc.phantom_mesh_mm(s.grid)
    drill = trimesh.creation.revolve(sc.drill_profile_mm(), sections=64)
    pointer = trimesh.creation.revolve(sc.pointer_profile_mm(), sections=32)
    pointer.apply_transform(sc.pointer_mesh_transform_mm())
    for name, mesh in (("phantom", trimesh.Trimesh(V, F, process=False)), ("drill", drill), ("pointer", pointer)):
        if not (mesh.is_watertight and mesh.volume > 0):
            raise SampleSessionError(f"mesh {name}: not a closed, outward-facing surface")
        atomic_write(s.out / "meshes" / f"{name}.stl", mesh.export(file_type="stl"))
    write_transform_yaml(s.out / "cad" / "drill_marker_to_mesh.yaml", TransformRecord(
        matrix=sc.T_DRILLMARKER_DRILL, parent="drill_marker", child="drill", method="CAD (exact, synthetic)",
        extra={"note": "drill mesh frame (meshes/drill.stl) in the drill marker frame"}))
    atomic_write(s.out / "cad" / "drill_keypoints.yaml",
                 "# drill keypoints in the drill mesh frame (meshes/drill.stl), metres;\n"
                 "# tip = centre of the ball bur (the point a pivot in a divot turns about)\n"
                 + yaml.safe_dump({"tip": (sc.DRILL_TIP_MM * 1e-3).tolist()}, default_flow_style=None))
    rows = ["# units: m", "# landmarks on the phantom's top, phantom mesh frame", "name,x,y,z"]
    rows += [f"{n}," + ",".join(repr(float(v)) for v in p) for n, p in sc.phantom_landmarks(s.grid)]
    atomic_write(s.out / "cad" / "phantom_landmarks.csv", "\n".join(rows) + "\n")
    for cam in sc.CAMERAS:
        write_camera_yaml(s.out / "ground_truth" / f"{cam.name}.yaml",
                          CameraModel(cam.K, cam.dist, *sc.IMAGE_SIZE, name=f"microscope_{cam.name}"))


@dataclass
class SequencePlan:
    """One sequence: index, name, tracker start (ns), tracker span (s), frame stamps (ns,
    video clock) or None, and per tool (state, u → T_tracker_tool (N, 4, 4) or None)."""

    index: int
    name: str
    start_ns: int
    span_s: float
    frames_ns: np.ndarray
    tools: dict


def _frame_stamps(start_ns, n, period_ns):
    return start_ns + FIRST_FRAME_NS + np.round(np.arange(n) * period_ns).astype(np.int64)


def _span_for_frames(start_ns, frames_ns):
    """Tracker span (s) that covers every field of the frames plus the tail."""
    last = frames_ns[-1] + FIELD_DELAY_NS + round(OFFSET_S * NS) + TAIL_NS
    return (last - start_ns) / NS


def _exposure_u(plan, stamp_ns):
    """Sequence time u (s, tracker clock since the start) at which a field stamped
    ``stamp_ns`` (video clock) was exposed."""
    return (np.asarray(stamp_ns) - plan.start_ns) * 1e-9 + OFFSET_S


def _plans(s):
    """The six :class:`SequencePlan` of the session."""
    sc, z = s.scene, s.sizes
    W = sc.T_TRACKER_WORLD
    microscope = _static(W @ sc.T_WORLD_HEAD_WORK @ sc.T_HEAD_MSCOPEMARKER)
    phantom = _static(W @ sc.T_WORLD_PHANTOM @ sc.T_PHANTOM_PHANTOMMARKER)
    base = {"Phantom": ("static", phantom), "Microscope": ("static", microscope), "Pointer": ("absent", None),
            "Drill": ("absent", None)}
    starts = {name: T0_NS + i * SEQUENCE_SPACING_NS for i, name in enumerate(SEQUENCES)}
    plans = []

    def add(name, frames, span, **tools):
        plans.append(SequencePlan(SEQUENCES.index(name), name, starts[name], span, frames, {**base, **tools}))

    f = _frame_stamps(starts["calibration"], z["calibration_stations"], STATION_PERIOD_NS)
    add("calibration", f, _span_for_frames(starts["calibration"], f))
    f = _frame_stamps(starts["handeye"], z["handeye_frames"], FRAME_NS)
    add("handeye", f, _span_for_frames(starts["handeye"], f),
        Microscope=("moving", lambda u: W @ sc.handeye_head(u, s.board) @ sc.T_HEAD_MSCOPEMARKER))
    add("pivot_pointer", None, z["pivot_s"], Pointer=("moving", lambda u: W @ sc.pivot_tool(
        u, sc.POINTER_TIP, sc.POINTER_HUB - sc.POINTER_TIP, [0.0, 0.0, 1.0], sc.POINTER_DIVOT)))
    shaft_marker = sc.T_DRILLMARKER_DRILL[:3, :3] @ [0.0, 0.0, -1.0]
    add("pivot_drill", None, z["pivot_s"], Drill=("moving", lambda u: W @ sc.pivot_tool(
        u, sc.DRILL_TIP_MARKER, shaft_marker, [0.0, 0.0, 1.0], sc.DRILL_DIVOT)))
    add("digitization", None, s.digitization.surface_start_ns / NS + z["digitization_s"],
        Pointer=("moving", lambda u: W @ sc.digitization_pointer(u, s.grid, s.digitization)[0]))
    f = _frame_stamps(starts["drilling"], z["drilling_frames"], FRAME_NS)
    span = _span_for_frames(starts["drilling"], f)
    add("drilling", f, span,
        Drill=("moving", lambda u: W @ sc.drilling_drill(u, s.grid, span) @ sc.T_DRILL_DRILLMARKER))
    f = _frame_stamps(starts["surface"], z["surface_frames"], SURFACE_PERIOD_NS)
    add("surface", f, _span_for_frames(starts["surface"], f))
    return plans


def _streams(s, plan):
    """Tool → :class:`recording.ToolStream` for one sequence."""
    rec = s.recording
    stamps = rec.sample_stamps(plan.start_ns, plan.span_s, s.rng(plan.index, 1))
    u = (stamps - plan.start_ns) * 1e-9
    out = {}
    for k, tool in enumerate(TOOLS):
        state, motion = plan.tools[tool]
        out[tool] = rec.make_stream(tool, state, stamps, None if motion is None else motion(u),
                                    s.rng(plan.index, 2, k), s.rng(plan.index, 3, k),
                                    HIDDEN_INTERVALS.get(plan.name, 0))
    return out


def _tool_truth(s, plan, streams):
    """Ground-truth summary of the tracker streams of one sequence (and their TUM files)."""
    rec = s.recording
    out = {}
    for tool, st in streams.items():
        entry = {"state": st.state, "n_samples": len(st.stamps_ns), "n_hidden": st.n_hidden}
        if st.state != "absent":
            measured = f"{plan.name}/{tool}.tum"
            truth = f"ground_truth/{plan.name}_tracker_{tool}.tum"
            rec.write_measured_tum(s.out / measured, st, plan.name)
            rec.write_truth_tum(s.out / truth, st, plan.name)
            entry.update(measured=measured, truth=truth, hidden_intervals=[
                [float(rec.ns_to_s(a)), float(rec.ns_to_s(b))] for a, b in st.intervals])
        out[tool] = entry
    return out


# --------------------------------------------------------------------------- frames
def _check_board_in_view(s, T_cam_board, cam, where, margin_px=6.0):
    """Raise SampleSessionError unless the board's pattern, grown by half a square, projects
    inside the image with ``margin_px`` to spare."""
    import cv2
    x0, y0, x1, y1 = s.board.pattern_extent()
    h = 0.5 * s.board.square_size
    outline = np.array([[x0 - h, y0 - h, 0], [x1 + h, y0 - h, 0], [x1 + h, y1 + h, 0], [x0 - h, y1 + h, 0]])
    p = cv2.projectPoints(outline, cv2.Rodrigues(T_cam_board[:3, :3])[0], T_cam_board[:3, 3], cam.K, cam.dist)[0]
    p = p.reshape(-1, 2)
    w, hgt = s.scene.IMAGE_SIZE
    if p.min() < margin_px or p[:, 0].max() > w - 1 - margin_px or p[:, 1].max() > hgt - 1 - margin_px:
        raise SampleSessionError(f"{where}: the board leaves the {cam.name} camera's view")


def _board_frame(s, cam, T_fields):
    """A board frame (H, W) float32 from the board poses of its two fields in camera ``cam``."""
    im = s.imaging
    return im.weave(*(im.board_field(s.board, s.board_texture, cam, p, T_fields[p]) for p in (0, 1)))


def _record_frames(s, plan, bag, poses_at, render, bar):
    """Render, write and record every frame of an image sequence.

    poses_at(k, u) → {key: (2, 4, 4)}: the ground-truth poses of frame k's two fields, exposed
    at sequence times u (2,);
    render(camera, poses) → the frame (float, grey or BGR) of that camera. Writes
    ``<seq>/{left,right}/NNNNNN.png`` and ``<seq>/frames.csv`` and returns {key: (F, 2, 4, 4)}.
    """
    im, rec, sc = s.imaging, s.recording, s.scene
    gains = {cam.name: im.vignetting_gain(cam) for cam in sc.CAMERAS}
    truth, files, times = {}, [], []
    for k, stamp in enumerate(plan.frames_ns):
        u = _exposure_u(plan, [stamp, stamp + FIELD_DELAY_NS])
        poses = poses_at(k, u)
        for key, T in poses.items():
            truth.setdefault(key, []).append(T)
        pngs = {}
        for c, cam in enumerate(sc.CAMERAS):
            frame = im.finish(render(cam, poses), gains[cam.name], s.rng(plan.index, 30, k, c))
            pngs[cam.name] = im.encode_png(frame)
            atomic_write(s.out / plan.name / cam.name / f"{k:06d}.png", pngs[cam.name])
        record_ns = plan.start_ns + int(round((u[1] + 1.0 / 60 + 0.015) * NS))
        bag.write_images(record_ns, int(stamp), pngs)
        files.append(f"left/{k:06d}.png")
        times.append(float(rec.ns_to_s(stamp)))
        bar.update(1)
    write_frames_csv(s.out / plan.name / "frames.csv", files, times)
    return {key: np.array(v) for key, v in truth.items()}


def _write_frame_truth(s, plan, truth):
    """Per key ``<cam>_<obj>``: TUM of T_cam_obj at the frame times (first field) and a
    ``_fields`` TUM at both field times (video clock). Returns {key: file} of the first kind."""
    times = s.recording.ns_to_s(plan.frames_ns)
    t2 = s.recording.ns_to_s(plan.frames_ns + FIELD_DELAY_NS)
    files = {}
    for key, T in sorted(truth.items()):
        name = f"ground_truth/{plan.name}_{key}.tum"
        write_tum(s.out / name, times, T[:, 0], comment=f"ground truth T_{key} of {plan.name}: first (top) field, "
                                                       "at the frame times (video clock)")
        both = np.stack([times, t2], axis=1).ravel()
        write_tum(s.out / f"ground_truth/{plan.name}_{key}_fields.tum", both, T.reshape(-1, 4, 4),
                  comment=f"ground truth T_{key} of {plan.name} at both field times (video clock): top field "
                          "at the frame time, bottom field 1/60 s later")
        files[f"T_{key}"] = name
    return files


def _frames_entry(s, plan, truth):
    """The ``frames`` entry of an image sequence: frame times, where the images are, and the
    ground-truth TUM files (written here)."""
    return {"time": s.recording.ns_to_s(plan.frames_ns), "count": len(plan.frames_ns), "folder": plan.name,
            "frames_csv": f"{plan.name}/frames.csv", "left": f"{plan.name}/left", "right": f"{plan.name}/right",
            **_write_frame_truth(s, plan, truth)}


def _calibration_frames(s, plan, bag, bar):
    from pipelines.camera.synthetic import SyntheticCamera, random_board_poses
    sc = s.scene
    cams = [SyntheticCamera(sc.LEFT.K, sc.LEFT.dist, sc.IMAGE_SIZE),
            SyntheticCamera(sc.RIGHT.K, sc.RIGHT.dist, sc.IMAGE_SIZE, g.invert_transform(sc.T_LEFT_RIGHT))]
    stations = random_board_poses(s.board, cams, len(plan.frames_ns), s.rng(plan.index, 20),
                                  distance=CALIBRATION_DISTANCE_M, min_tilt_deg=CALIBRATION_TILT_DEG[0],
                                  max_tilt_deg=CALIBRATION_TILT_DEG[1], max_roll_deg=25.0, margin_px=12.0,
                                  centre_range=(0.35, 0.65))
    T_right_left = g.invert_transform(sc.T_LEFT_RIGHT)

    def poses_at(k, u):
        T = stations[k]
        return {"left_board": np.stack([T, T]), "right_board": np.stack([T_right_left @ T] * 2)}

    def render(cam, poses):
        return _board_frame(s, cam, poses[f"{cam.name}_board"])

    truth = _record_frames(s, plan, bag, poses_at, render, bar)
    return {"frames": _frames_entry(s, plan, truth), "T_left_board": truth["left_board"][:, 0],
            "note": "board held still at each station: one frame per station, both fields alike"}


def _handeye_frames(s, plan, bag, bar):
    sc = s.scene
    T_world_board = sc.world_board(s.board)

    def poses_at(k, u):
        head = sc.handeye_head(u, s.board)
        out = {}
        for cam, T_head_cam in ((sc.LEFT, sc.T_HEAD_LEFT), (sc.RIGHT, sc.T_HEAD_RIGHT)):
            out[f"{cam.name}_board"] = g.invert_transform(head @ T_head_cam) @ T_world_board
        for p in (0, 1):
            _check_board_in_view(s, out["left_board"][p], sc.LEFT, f"handeye at u = {u[p]:.4f} s")
        return out

    def render(cam, poses):
        return _board_frame(s, cam, poses[f"{cam.name}_board"])

    truth = _record_frames(s, plan, bag, poses_at, render, bar)
    return {"frames": _frames_entry(s, plan, truth),
            "T_tracker_board": sc.T_TRACKER_WORLD @ T_world_board, "T_world_board": T_world_board,
            "note": "board fixed on the table; the microscope sweeps about it (left camera always sees it whole)"}


def _drilling_renderer(s):
    """The pyrender scene of the drilling sequence (built once per run)."""
    if s.renderer is None:
        im, sc = s.imaging, s.scene
        s.renderer = im.DrillingRenderer(im.phantom_parts(s.grid), im.drill_parts(sc.drill_profile_mm(), 64),
                                         im.bone_texture(s.rng(90, 1)), im.drape_texture(s.rng(90, 2)), sc.CAMERAS)
    return s.renderer


def _working_views(sc):
    """({camera: T_cam_world}, {camera: T_cam_head}) with the microscope at its working pose."""
    T_cam_world = {cam.name: g.invert_transform(sc.T_WORLD_HEAD_WORK @ T)
                   for cam, T in ((sc.LEFT, sc.T_HEAD_LEFT), (sc.RIGHT, sc.T_HEAD_RIGHT))}
    T_cam_head = {"left": g.invert_transform(sc.T_HEAD_LEFT), "right": g.invert_transform(sc.T_HEAD_RIGHT)}
    return T_cam_world, T_cam_head


def _surface_frames(s, plan, bag, bar):
    """The still stereo view of the phantom (the drill put away): the frames as recorded (each
    with its own image noise) and, per camera, the noise-free z-depth and the phantom's mask."""
    sc, im = s.scene, s.imaging
    renderer = _drilling_renderer(s)
    T_cam_world, T_cam_head = _working_views(sc)
    T_cam_phantom = {n: T_cam_world[n] @ sc.T_WORLD_PHANTOM for n in CAMERA_NAMES}
    still = {n: renderer.render_static(n, T_cam_phantom[n], T_cam_world[n], T_cam_head[n]) for n in CAMERA_NAMES}
    truth = _record_frames(s, plan, bag, lambda k, u: {f"{n}_phantom": np.stack([T_cam_phantom[n]] * 2)
                                                       for n in CAMERA_NAMES},
                           lambda cam, poses: still[cam.name][0], bar)
    files = {}
    for n, (_, z, mask) in still.items():
        files[f"depth_{n}"] = f"ground_truth/surface_depth_{n}.npy"
        files[f"phantom_mask_{n}"] = f"ground_truth/surface_phantom_mask_{n}.png"
        atomic_write(s.out / files[f"depth_{n}"], npy_bytes(z))
        atomic_write(s.out / files[f"phantom_mask_{n}"], im.encode_png(mask.astype(np.uint8) * 255))
    return {"frames": _frames_entry(s, plan, truth), **files, "T_left_phantom": T_cam_phantom["left"],
            "T_right_phantom": T_cam_phantom["right"],
            "note": "microscope and phantom still at the working pose, the drill put away: a stereo view of the "
                    "textured phantom for surface reconstruction; depth = z in the camera's OpenCV frame (m, float32, "
                    "the distorted image's pixel grid), mask = where the phantom is the nearest surface"}


def _drilling_frames(s, plan, bag, bar):
    sc = s.scene
    renderer = _drilling_renderer(s)
    T_cam_world, T_cam_head = _working_views(sc)

    def poses_at(k, u):
        T_world_drill = sc.drilling_drill(u, s.grid, plan.span_s)
        out = {}
        for cam in CAMERA_NAMES:
            out[f"{cam}_drill"] = T_cam_world[cam] @ T_world_drill
            out[f"{cam}_phantom"] = np.stack([T_cam_world[cam] @ sc.T_WORLD_PHANTOM] * 2)
        return out

    def render(cam, poses):
        n = cam.name
        fields = [renderer.render_field(n, p, poses[f"{n}_phantom"][p], poses[f"{n}_drill"][p], T_cam_world[n],
                                        T_cam_head[n]) for p in (0, 1)]
        return s.imaging.weave(*fields)

    truth = _record_frames(s, plan, bag, poses_at, render, bar)
    return {"frames": _frames_entry(s, plan, truth),
            "note": "microscope and phantom still; the drill moves over and into the phantom"}


def _pivot_truth(s, plan):
    sc = s.scene
    if plan.name == "pivot_pointer":
        return {"tool": "Pointer", "pivot_point_tracker": g.transform_points(sc.T_TRACKER_WORLD, sc.POINTER_DIVOT),
                "tip_marker": sc.POINTER_TIP}
    return {"tool": "Drill", "pivot_point_tracker": g.transform_points(sc.T_TRACKER_WORLD, sc.DRILL_DIVOT),
            "tip_marker": sc.DRILL_TIP_MARKER}


def _phase_labels(s, phase):
    """'transit', a landmark name or 'surface' for each phase index of scene.digitization_phase."""
    names = s.digitization.names
    return ["transit" if k % 2 == 0 else (names[k // 2] if k // 2 < len(names) else "surface") for k in phase]


def _check_digitization(s, tip, phase):
    """Raise SampleSessionError unless every rest sample's true tip is its landmark and every
    transit sample clears the surface by MIN_TRANSIT_CLEARANCE_M (tip (N, 3) m, phantom frame)."""
    dp, n_lm = s.digitization, len(s.digitization.names)
    rest = (phase % 2 == 1) & (phase < 2 * n_lm)
    if not np.array_equal(tip[rest], dp.points_mm[phase[rest] // 2] * 1e-3):
        raise SampleSessionError("digitization: a resting tip is off its landmark")
    transit = phase % 2 == 0
    clearance = tip[transit, 2] - s.grid.height(tip[transit, 0] * 1e3, tip[transit, 1] * 1e3) * 1e-3
    if clearance.min() < MIN_TRANSIT_CLEARANCE_M:
        raise SampleSessionError(f"digitization: a transit sample is {clearance.min() * 1e3:.3f} mm over the surface "
                                 f"(needs {MIN_TRANSIT_CLEARANCE_M * 1e3:g} mm)")


def _digitization_truth(s, plan, streams):
    """The true tip points (phantom frame) at every Pointer sample as a CSV, the foot-pedal
    windows of the landmark touches (digitization/landmarks.csv), the span of the surface tracing
    (digitization/surface.csv) and the true landmarks (``s.truth['digitization_landmarks']``)."""
    sc, rec, dp = s.scene, s.recording, s.digitization
    st = streams["Pointer"]
    u = (st.stamps_ns - plan.start_ns) * 1e-9
    _, tip = sc.digitization_pointer(u, s.grid, dp)
    phase = sc.digitization_phase(u, dp)
    _check_digitization(s, tip, phase)
    t = rec.ns_to_s(st.stamps_ns)
    rows = ["# units: m", "# true pointer tip in the phantom mesh frame at each Pointer sample (tracker clock; "
            "hidden samples included, see column visible); phase: a landmark's name while resting on it, transit "
            "(above the surface) or surface (tracing it)", "t,x,y,z,visible,phase"]
    rows += [",".join(repr(float(x)) for x in (ti, *p)) + f",{int(v)},{ph}"
             for ti, p, v, ph in zip(t, tip, st.visible, _phase_labels(s, phase))]
    name = f"ground_truth/{plan.name}_tip_phantom.csv"
    atomic_write(s.out / name, "\n".join(rows) + "\n")

    margin = round((sc.LANDMARK_REST_S - PEDAL_WINDOW_S) / 2 * NS)
    T_pm_p = sc.T_PHANTOMMARKER_PHANTOM
    windows, landmarks = ["name,t_start,t_end"], {}
    for k, (lm, (a, b)) in enumerate(zip(dp.names, dp.rests_ns)):
        win = rec.ns_to_s(plan.start_ns + np.array([a + margin, b - margin]))
        rest = rec.ns_to_s(plan.start_ns + np.array([a, b]))
        inside = (st.stamps_ns >= plan.start_ns + a + margin) & (st.stamps_ns <= plan.start_ns + b - margin)
        p_ph = dp.points_mm[k] * 1e-3
        windows.append(f"{lm},{float(win[0])!r},{float(win[1])!r}")
        landmarks[lm] = {"tip_phantom_marker": g.transform_points(T_pm_p, p_ph), "tip_phantom": p_ph,
                         "window": win, "rest": rest,
                         "n_paired_in_window": int((inside & st.visible & streams["Phantom"].visible).sum())}
    atomic_write(s.out / plan.name / "landmarks.csv",
                 "# foot-pedal events of the landmark touches: tracker clock (s), the middle "
                 f"{PEDAL_WINDOW_S:g} s of each rest\n" + "\n".join(windows) + "\n")
    surface = [float(rec.ns_to_s(plan.start_ns + dp.surface_start_ns)), float(t[-1])]
    atomic_write(s.out / plan.name / "surface.csv",
                 "# the surface tracing: tracker clock (s), from the touch-down to the last sample\n"
                 f"t_start,t_end\n{surface[0]!r},{surface[1]!r}\n")
    s.truth["digitization_landmarks"] = landmarks
    return {"tip_phantom": name, "n_visible": int(st.visible.sum()), "landmarks": f"{plan.name}/landmarks.csv",
            "surface": f"{plan.name}/surface.csv", "surface_span": surface,
            "n_surface_visible": int((st.visible & (phase == 2 * len(dp.names) + 1)).sum()),
            "note": "the pointer touches each landmark of cad/phantom_landmarks.csv in file order (tip on the "
                    "mesh, resting; digitization_landmarks), moving between them above the surface, then traces "
                    "the top (tip on the mesh, distance 0); measured tips scatter by the tracker noise"}


def _run_sequence(s, plan):
    """Streams, bag, TUM files, frames and ground truth of one sequence."""
    rec = s.recording
    streams = _streams(s, plan)
    cameras = CAMERA_NAMES if plan.frames_ns is not None else ()
    bag = rec.BagRecorder(s.out / f"{plan.name}.bag", TOOLS, cameras)
    for k, tool in enumerate(TOOLS):
        bag.queue_tracker(streams[tool], latency_ns=2_000_000, order=50_000 * k)
    entry = {"bag": f"{plan.name}.bag", "tracker_start": float(rec.ns_to_s(streams["Phantom"].stamps_ns[0])),
             "tracker_end": float(rec.ns_to_s(streams["Phantom"].stamps_ns[-1]))}
    with s.bar(plan.name, len(plan.frames_ns) if plan.frames_ns is not None else 1) as bar:
        try:
            if plan.name == "calibration":
                entry.update(_calibration_frames(s, plan, bag, bar))
            elif plan.name == "handeye":
                entry.update(_handeye_frames(s, plan, bag, bar))
            elif plan.name == "drilling":
                entry.update(_drilling_frames(s, plan, bag, bar))
            elif plan.name == "surface":
                entry.update(_surface_frames(s, plan, bag, bar))
            elif plan.name.startswith("pivot"):
                entry.update(_pivot_truth(s, plan))
            else:
                entry.update(_digitization_truth(s, plan, streams))
        finally:
            bag.close()
        entry["tools"] = _tool_truth(s, plan, streams)
        if plan.frames_ns is None:
            bar.update(1)
    return entry


def _static_truth(s):
    sc, rec = s.scene, s.recording
    W = sc.T_TRACKER_WORLD
    return {
        "seed": s.seed, "quick": s.quick,
        "units": {"length": "m", "time": "s", "angle": "rad", "meshes": "mm (STL)"},
        "conventions": {
            "transforms": "T_a_b: 4x4 row-major, p_a = T_a_b p_b (pose of b in a), metres",
            "quaternions": "xyzw (Hamilton)", "cameras": "OpenCV axes (x right, y down, z forward), pixel centres "
                                                        "at integer coordinates",
            "clocks": "tracker stamps and bag record times: tracker clock; image stamps, frames.csv and the "
                      "per-frame ground truth: video clock = tracker clock - offset_s"},
        "image_size": list(sc.IMAGE_SIZE),
        "cameras": {cam.name: {"K": cam.K, "dist": cam.dist, "distortion_model": "plumb_bob",
                               "file": f"ground_truth/{cam.name}.yaml"} for cam in sc.CAMERAS},
        "T_left_right": sc.T_LEFT_RIGHT,
        "baseline_m": float(np.linalg.norm(sc.T_LEFT_RIGHT[:3, 3])),
        "X_microscope_marker_left": sc.X_MSCOPEMARKER_LEFT,
        "X_microscope_marker_right": sc.X_MSCOPEMARKER_LEFT @ sc.T_LEFT_RIGHT,
        "T_phantommarker_phantom": sc.T_PHANTOMMARKER_PHANTOM,
        "T_drillmarker_drill": sc.T_DRILLMARKER_DRILL,
        "pointer_tip": sc.POINTER_TIP,
        "drill_tip_marker": sc.DRILL_TIP_MARKER,
        "drill_tip_mesh": sc.DRILL_TIP_MM * 1e-3,
        "offset_s": OFFSET_S,
        "offset_convention": "pose_tracker(t_frame + offset_s) matches the frame (pipelines/sync/align.py)",
        "interlacing": {"fps": FPS, "field_order": "top_first", "first_field": "even rows (0, 2, ...) exposed at "
                        "the frame time", "second_field": "odd rows exposed 1/60 s later",
                        "field_delay_s": FIELD_DELAY_NS / NS, "field_pixel_rows": 2,
                        "note": "each field integrates two frame rows (field-integration CCD)"},
        "tracker_noise": {"rate_hz": rec.RATE_HZ, "translation_sigma_m_per_axis": rec.SIGMA_T_M,
                          "rotation_sigma_deg_per_axis": rec.SIGMA_R_DEG,
                          "rotation_sigma_rad_per_axis": float(np.deg2rad(rec.SIGMA_R_DEG)),
                          "model": "independent per tool and sample: pipelines.geometry.perturb(T_true, [dt, dphi]), "
                                   "tracker frame, rotation about the marker origin",
                          "stamp_jitter_s": rec.STAMP_JITTER_NS / NS, "stamp_jitter_kind": "uniform +-",
                          "sporadic_dropout_rate": rec.SPORADIC_DROPOUT,
                          "hidden_interval_s": list(rec.HIDDEN_INTERVAL_S),
                          "hidden_message": "header.stamp = 0 with the last published pose (zeros before the first)"},
        "image_noise": {"sigma_grey_levels": s.imaging.NOISE_SIGMA, "kind": "Gaussian luminance noise, the same in "
                        "B, G and R", "vignetting": f"gain 1 - {s.imaging.VIGNETTING} rho^2, rho = distance to the "
                        "principal point / half diagonal", "board_blur_sigma_px": s.imaging.BOARD_BLUR_PX},
        "static": {"T_tracker_world": W, "T_world_phantom": sc.T_WORLD_PHANTOM,
                   "T_tracker_phantom": W @ sc.T_WORLD_PHANTOM,
                   "T_tracker_phantommarker": W @ sc.T_WORLD_PHANTOM @ sc.T_PHANTOM_PHANTOMMARKER,
                   "T_tracker_microscope_marker_working": W @ sc.T_WORLD_HEAD_WORK @ sc.T_HEAD_MSCOPEMARKER,
                   "T_tracker_left_working": W @ sc.T_WORLD_HEAD_WORK @ sc.T_HEAD_LEFT,
                   "note": "phantom and (outside the hand-eye sweep) microscope stay where they are in every sequence"},
        "board": {"file": "board.yaml", "type": "chessboard", "inner_corners": [s.board.cols, s.board.rows],
                  "square_size_m": s.board.square_size},
        "meshes": {"drill": "meshes/drill.stl", "phantom": "meshes/phantom.stl", "pointer": "meshes/pointer.stl",
                   "units": "mm", "note": "mesh frame = object frame; pointer mesh frame = Pointer marker frame"},
        "cad": {"drill_marker_to_mesh": "cad/drill_marker_to_mesh.yaml", "drill_keypoints": "cad/drill_keypoints.yaml",
                "phantom_landmarks": "cad/phantom_landmarks.csv"},
    }


def _build(out, seed, quick, progress):
    scene, imaging, recording = _helpers()
    s = Session(out=out, seed=int(seed), quick=bool(quick), progress=progress, sizes=SIZES[bool(quick)],
                scene=scene, imaging=imaging, recording=recording, board=Board("chessboard", 9, 6, 0.005))
    from pipelines.camera.synthetic import board_texture
    s.grid = scene.phantom_grid()
    s.digitization = scene.digitization_plan(s.grid)
    s.board_texture = board_texture(s.board)
    _write_fixed_files(s)
    truth = _static_truth(s)
    truth["generator"] = {"module": "pipelines.samples.rig_session", "hash": generator_hash(seed)}
    try:
        truth["sequences"] = {plan.name: _run_sequence(s, plan) for plan in _plans(s)}
        truth.update(s.truth)
    finally:
        if s.renderer is not None:
            s.renderer.close()
    atomic_write(out / "ground_truth.yaml", yaml.safe_dump(_plain(truth), sort_keys=False, default_flow_style=None,
                                                           width=120))
    atomic_write(out / HASH_FILE, generator_hash(seed) + "\n")


# --------------------------------------------------------------------------- public API
def _module_files(name):
    """The source file of module ``name``, or every .py file under it for a package, sorted."""
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        raise SampleSessionError(f"generator hash: module {name} not found")
    origin = Path(spec.origin).resolve()
    if spec.submodule_search_locations:
        return sorted(origin.parent.rglob("*.py"))
    return [origin]


def generator_hash(seed: int = SEED) -> str:
    """sha256 (hex) of the seed and of the source files the output depends on: this module, the
    package :mod:`pipelines.samples.rig` and the library modules of DEPENDENCIES, each as its
    path relative to the folder holding ``pipelines`` (the same in a checkout and an install)
    and its bytes."""
    h = hashlib.sha256(f"seed={int(seed)}\n".encode())
    files = [Path(__file__).resolve(), *_module_files("pipelines.samples.rig")]
    for name in DEPENDENCIES:
        files += _module_files(name)
    for p in files:
        h.update(p.relative_to(_ROOT).as_posix().encode() + b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()


def content_hash(directory) -> str:
    """sha256 (hex) over every file under ``directory``: for each, in order of its relative
    POSIX path, the path, a NUL byte, its size (8 bytes, little endian) and its bytes."""
    root = Path(directory)
    h = hashlib.sha256()
    for rel in sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()):
        data = (root / rel).read_bytes()
        h.update(rel.encode() + b"\0" + len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


def generate(out_dir, seed: int = SEED, quick: bool = False, progress: bool = True) -> Path:
    """Write the session into ``out_dir`` and return its path.

    Built in ``<out_dir>.partial`` (removed first if left over) and renamed into place, so
    ``out_dir`` is either the old content or the complete new one. ``quick`` makes a small
    session (4 calibration stations, 8 hand-eye and 6 drilling frames, 3 s pivots) for tests.
    ``progress`` prints one tqdm line per sequence on stderr.
    """
    out = Path(out_dir)
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    try:
        _build(partial, seed, quick, progress)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if out.exists():
        old = out.with_name(out.name + ".old")
        if old.exists():
            shutil.rmtree(old)
        out.rename(old)
        partial.rename(out)
        shutil.rmtree(old)
    else:
        partial.rename(out)
    return out


def ensure_sample_session(cache_dir=None, seed: int = SEED, progress: bool = True) -> Path:
    """A full session in ``cache_dir`` (default ``cache_root() / "sample_session"``), generated when
    it is missing or its GENERATOR_HASH differs from :func:`generator_hash` (the generator's
    sources or the seed changed). Concurrent callers wait on a lock file beside the folder."""
    cache = Path(cache_dir) if cache_dir is not None else cache_root() / "sample_session"
    cache.parent.mkdir(parents=True, exist_ok=True)
    want = generator_hash(seed)

    def fresh():
        f = cache / HASH_FILE
        return f.is_file() and f.read_text().strip() == want

    if fresh():
        return cache
    with open(cache.with_name(cache.name + ".lock"), "w") as lock:
        try:
            import fcntl
            fcntl.flock(lock, fcntl.LOCK_EX)
        except ImportError:                      # pragma: no cover - not POSIX
            pass
        if not fresh():
            generate(cache, seed=seed, quick=False, progress=progress)
    return cache


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder to write (replaced atomically)")
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--quick", action="store_true", help="a small session (for tests)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    out = generate(args.out, seed=args.seed, quick=args.quick, progress=not args.no_progress)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(out)
    print(f"content hash {content_hash(out)}")
    print(f"{size / 1e6:.1f} MB in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
