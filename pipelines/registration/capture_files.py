"""Live capture of haptic–tracker pairs, the workflow: one :class:`CaptureRun` turns pose,
button, key and clock events into the pairs CSV (and the fitted transform YAML), whatever feeds
it — :func:`capture_pairs_bag` from a ROS 1 bag (rosbags, no ROS), :mod:`ambf_plugin.capture`
from live topics. The tip-offset pivot: :func:`pivot_from_poses`, :func:`pivot_from_bag`.

Files written (each atomically, after every pair, so an interrupted capture loses nothing):

* the pairs CSV (:func:`pipelines.io.write_point_pairs`: ``# units: m``, header
  ``src_x,src_y,src_z,dst_x,dst_y,dst_z,group``; src = haptic, dst = tracker), which
  ``ambfpp register points`` and ``ambfpp register evaluate`` read;
* optionally the transform YAML of the running fit, ``T_<tracker>_<haptic>`` (affine by default:
  the plugin's ``T_pre`` reads it), with the error report under ``capture``: per-group RMS error,
  noise σ, the predicted error of the next point, the tip offsets used.
"""

import sys
import time
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, RegistrationError
from ..io import read_transform_yaml, write_point_pairs, write_transform_yaml
from .capture import CaptureEvent, CaptureSession, CaptureSettings, ClockOffset

#: a button offset at most this much (s) above the haptic stream's is taken for the same clock
SAME_CLOCK_S = 0.05

#: message types a capture reads (rosbags names)
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
TRIGGER_TYPES = ("sensor_msgs/msg/Joy", "std_msgs/msg/Bool")
#: seconds of capture time between two plain status lines (stdout not a terminal)
PLAIN_STATUS_EVERY_S = 5.0
#: wall seconds between two refreshes of the terminal status line
TTY_REFRESH_S = 0.1


def read_tip_offset(path) -> np.ndarray:
    """The tip (3,) metres in the tool frame from a transform YAML ``T_tool_tip`` (e.g. what
    ``ambfpp calibrate pivot`` or ``ambfpp capture pivot`` write): its translation."""
    rec = read_transform_yaml(path)
    return rec.matrix[:3, 3].copy()


def joy_pressed(buttons, index, where):
    """Whether button ``index`` of a sensor_msgs/Joy ``buttons`` array is down; a Joy message with
    too few buttons is a RegistrationError naming ``where``."""
    if not 0 <= index < len(buttons):
        raise RegistrationError(f"{where}: sensor_msgs/Joy has {len(buttons)} button(s); --button-index {index} "
                                "is not one of them")
    return bool(buttons[index])


class CaptureDisplay:
    """The capture's output: event lines, and a status line — refreshed in place on a terminal,
    a plain line every :data:`PLAIN_STATUS_EVERY_S` of capture time otherwise."""

    def __init__(self, out=None, tty=None):
        self.out = out or sys.stdout
        self.tty = bool(getattr(self.out, "isatty", lambda: False)()) if tty is None else tty
        self._next_plain = None
        self._last_refresh = 0.0
        self._shown = False

    def event(self, e):
        if self.tty and self._shown:
            self.out.write("\r\x1b[K")
            self._shown = False
        self.out.write(e.text + "\n")
        self.out.flush()

    def status(self, now, line):
        if self.tty:
            wall = time.monotonic()
            if wall - self._last_refresh >= TTY_REFRESH_S:
                self.out.write("\r\x1b[K" + line)
                self.out.flush()
                self._last_refresh, self._shown = wall, True
        elif self._next_plain is None or now >= self._next_plain:
            self.out.write("status: " + line + "\n")
            self.out.flush()
            self._next_plain = now + PLAIN_STATUS_EVERY_S

    def close(self):
        if self.tty and self._shown:
            self.out.write("\n")
            self.out.flush()


class CaptureRun:
    """One capture: a :class:`CaptureSession`, its display and its files.

    output: the pairs CSV; transform: the transform YAML to keep up to date (or None); frames:
    (parent, child) of that transform (default tracker, haptic); names: stream → topic (for
    messages); publish: callable(T 4×4, FitStatus) run after each refit (e.g. /tf_static).
    Sources call :meth:`haptic`, :meth:`tracker`, :meth:`button` (the button's state: a rising edge
    triggers), :meth:`enter`, :meth:`key` (a line typed: '' triggers in Enter mode, 'n' starts a new
    group, 'q' stops) and :meth:`tick`, in time order; :attr:`stopped` says when to stop.
    """

    def __init__(self, settings: CaptureSettings, output, transform=None, frames=("tracker", "haptic"), names=None,
                 display=None, publish=None, enter_triggers=False):
        self.output = Path(output)
        self.transform = None if transform is None else Path(transform)
        self.frames = tuple(frames)
        self.display = display or CaptureDisplay()
        self.publish = publish
        self.enter_triggers = enter_triggers
        self.session = CaptureSession(settings, on_pair=self._save, names=names)
        self._pressed = False
        self._button_clock = ClockOffset()
        self.quit = False
        self.n_written = 0

    @property
    def stopped(self):
        return self.quit or self.session.done

    # ------------------------------------------------------------------ events from a source
    def _show(self, events, now):
        for e in events:
            self.display.event(e)
        self.display.status(now, self.session.status_line(now))

    def haptic(self, t, p, q, stamp=None):
        self._show(self.session.pose("haptic", t, p, q, stamp=stamp), t)

    def tracker(self, t, p, q, visible=True, stamp=None):
        self._show(self.session.pose("tracker", t, p, q, visible, stamp=stamp), t)

    def button(self, t, pressed, stamp=None):
        """The button's state at arrival t; ``stamp``: its header stamp (Joy), mapped onto the node's
        clock like the poses' (the press time), or None (Bool: the arrival time). A button sends a
        message a press, too few for its own least latency, so where its offset lies within
        :data:`SAME_CLOCK_S` above the haptic stream's (the same clock, the press delivered later)
        the haptic's offset maps it."""
        if stamp:
            self._button_clock.add(t, stamp)
        rising = pressed and not self._pressed
        self._pressed = bool(pressed)
        if rising:
            when = None
            if stamp:
                own, haptic = self._button_clock.offset, self.session.streams["haptic"].clock.offset
                same = haptic is not None and -1e-3 <= own - haptic <= SAME_CLOCK_S
                when = stamp + (haptic if same else own)
            self._show(self.session.trigger(t, when), t)

    def enter(self, t):
        self._show(self.session.trigger(t), t)

    def key(self, t, text):
        cmd = text.strip().lower()
        if cmd == "" and self.enter_triggers:
            self.enter(t)
        elif cmd == "n":
            self._show(self.session.new_group(t), t)
        elif cmd == "q":
            self.quit = True
        elif cmd:
            what = "Enter = capture, " if self.enter_triggers else ""
            self.display.event(CaptureEvent("help", t, f"keys: {what}n = new group, q = stop (got {text.strip()!r})"))

    def tick(self, t):
        self._show(self.session.tick(t), t)

    # ------------------------------------------------------------------ files
    def record(self):
        """The running fit as a :class:`pipelines.io.TransformRecord` (None before a fit)."""
        from ..io import TransformRecord
        f = self.session.fit
        if f is None:
            return None
        cfg = self.session.settings
        ttype = {"affine": "affine", "similarity": "similarity"}.get(f.method, "rigid")
        extra = {"capture": dict(f.report(), pairs_file=str(self.output), n_groups=len(f.groups),
                                 tip_offsets_m={k: np.asarray(v).tolist() for k, v in cfg.tip_offsets.items()},
                                 settings={"n_samples": cfg.n_samples, "still_mm": cfg.still_m * 1e3,
                                           "window_s": cfg.window_s, "group_size": cfg.group_size})}
        return TransformRecord(matrix=f.matrix, parent=self.frames[0], child=self.frames[1], method=f.method,
                               n_samples=f.n_points, transform_type=ttype,
                               residuals={"fre_rms_m": f.fre_rms_mm * 1e-3,
                                          "group_rms_max_m": float(f.group_rms_mm.max()) * 1e-3,
                                          "group_rms_median_m": float(np.median(f.group_rms_mm)) * 1e-3},
                               extra=extra)

    def _save(self, session):
        write_point_pairs(self.output, session.pairs())
        self.n_written = session.n_pairs
        rec = self.record()
        if rec is not None:
            if self.transform is not None:
                write_transform_yaml(self.transform, rec)
            if self.publish is not None:
                self.publish(rec.matrix, session.fit)

    def finish(self):
        """Close the display and return a summary line."""
        self.display.close()
        s = self.session
        text = (f"captured {s.n_pairs} pairs in {len(set(s.groups))} group(s) → {self.output}"
                + (f" (triggers: {s.n_refused} refused, {s.n_dropped} dropped, {s.n_restarted} restarted)"
                   if s.n_refused or s.n_dropped or s.n_restarted else ""))
        if s.fit is not None:
            text += f"\n{s.fit_text(max_groups=10 ** 6)}"
            if self.transform is not None:
                text += f"\nT_{self.frames[0]}_{self.frames[1]} ({s.fit.method}) → {self.transform}"
        elif s.n_pairs == 0:
            text += " (nothing written: no pair was captured)"
        return text


def make_settings(group_size=6, n_samples=10, still_mm=0.05, window_s=0.3, stale_s=0.5, max_wait_s=10.0,
                  method="affine", tip_offset=None, haptic_tip_offset=None, count=None) -> CaptureSettings:
    """:class:`CaptureSettings` from command-line units (mm) and tip-offset YAML paths
    (``tip_offset``: the tracker marker's T_marker_tip; ``haptic_tip_offset``: the haptic stylus's,
    when its pose is not at the tip)."""
    tips = {}
    if tip_offset is not None:
        tips["tracker"] = read_tip_offset(tip_offset)
    if haptic_tip_offset is not None:
        tips["haptic"] = read_tip_offset(haptic_tip_offset)
    return CaptureSettings(group_size=int(group_size), n_samples=int(n_samples), still_m=float(still_mm) * 1e-3,
                           window_s=float(window_s), stale_s=float(stale_s), max_wait_s=float(max_wait_s),
                           method=method, tip_offsets=tips, count=count).check()


# --------------------------------------------------------------------------- bags
def _bag_payload(msg, msgtype, stream, button_index, where):
    """The payload of one bag message for :func:`iter_bag_events`."""
    from ..io.bag import stamp_seconds
    if stream == "button":
        if msgtype == "std_msgs/msg/Bool":
            return bool(msg.data), None
        return joy_pressed(msg.buttons, button_index, where), stamp_seconds(msg.header) or None
    p, o = msg.pose.position, msg.pose.orientation
    stamp = stamp_seconds(msg.header)
    return np.array([p.x, p.y, p.z]), np.array([o.x, o.y, o.z, o.w]), stamp != 0, stamp


def _with_stream_names(e, stream_of):
    """The FileFormatError ``e`` of the bag reader with each topic it quotes followed by the
    capture stream it feeds ('/a/b' → '/a/b' (haptic))."""
    where = f"{e.path}:{e.line}: " if e.line is not None else f"{e.path}: "
    text = str(e)[len(where):] if str(e).startswith(where) else str(e)
    for topic, stream in stream_of.items():
        text = text.replace(f"topic {topic!r}", f"topic {topic!r} ({', '.join(stream)})")
    return FileFormatError(e.path, e.line, text)


def iter_bag_events(bag, topics, button_index=0):
    """Events of a capture from a ROS 1 bag, in record-time order: (t s, stream, payload) with
    stream 'haptic' / 'tracker' and payload (p (3,), q (4,), visible, stamp s) for PoseStamped,
    stream 'button' and payload (pressed, stamp s or None) for sensor_msgs/Joy (button
    ``button_index``) or std_msgs/Bool (no stamp). topics: stream → topic ('button' optional). The record time is the arrival
    time, as the live capture uses it (a bag it ``--record``-ed replays exactly)."""
    from ..io.bag import bag_messages
    wanted, stream_of = {}, {}                    # a topic given to two streams must suit both
    for stream, topic in topics.items():
        if topic is not None:
            allowed = (POSE_TYPE,) if stream != "button" else TRIGGER_TYPES
            both = tuple(t for t in wanted.get(topic, allowed) if t in allowed)
            if not both:
                raise FileFormatError(bag, None, f"topic {topic!r} is given for {stream_of[topic][0]} and {stream}, "
                                                 f"which take different message types; give each its own topic")
            wanted[topic] = both
            stream_of.setdefault(topic, []).append(stream)
    try:
        for topic, msgtype, t, msg in bag_messages(bag, wanted):
            for stream in stream_of[topic]:
                yield t, stream, _bag_payload(msg, msgtype, stream, button_index, f"{bag}: {topic}")
    except FileFormatError as e:
        raise _with_stream_names(e, stream_of) from None


def accepted_quaternion(p: np.ndarray, q: np.ndarray):
    """q normalised when p and q are finite and |q| is within 1e-3 of 1 (a pose the live node
    accepts), else None (the pose counts as hidden)."""
    nq = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(p)) and np.isfinite(nq) and abs(nq - 1) <= 1e-3):
        return None
    return np.asarray(q, dtype=np.float64) / nq


def feed(run: CaptureRun, t, stream, payload, tick_s=0.01, state=None):
    """Give one event to ``run`` (a pose, the button state: payloads as :func:`iter_bag_events`
    yields them), ticking its clock every ``tick_s`` of event time before it; ``state`` (a dict kept by the caller) holds the next tick time. Pose
    payloads are checked as the live node checks them: a non-finite value or a quaternion whose
    norm is off by more than 1e-3 is left out (hidden)."""
    nxt = state.get("next_tick") if state is not None else None
    if nxt is None or t >= nxt:
        run.tick(t)
        if state is not None:
            state["next_tick"] = t + tick_s
    if stream == "button":
        run.button(t, *payload)
        return
    p, q, visible, stamp = payload
    q_unit = accepted_quaternion(p, q)
    if q_unit is None:
        visible = False
    else:
        q = q_unit
    if stream == "haptic":
        if visible:
            run.haptic(t, p, q, stamp=stamp)
    else:
        run.tracker(t, p, q, visible, stamp=stamp)


def capture_pairs_bag(bag, haptic, tracker, button, output, button_index=0, transform=None,
                      frames=("tracker", "haptic"), out=None, **settings) -> CaptureRun:
    """Run a capture from a ROS 1 bag: the haptic and tracker PoseStamped topics and the button
    topic (sensor_msgs/Joy with ``button_index``, or std_msgs/Bool; rising edges trigger), with
    the bag's record times as arrival times. ``settings``: :func:`make_settings` keywords (mm,
    tip-offset YAML paths). Writes ``output`` (and ``transform``) after every pair; prints event
    lines to ``out``. Returns the :class:`CaptureRun` (its ``session`` holds pairs and fit).
    """
    cfg = make_settings(**settings)
    names = {"haptic": haptic, "tracker": tracker}
    run = CaptureRun(cfg, output, transform=transform, frames=frames, names=names,
                     display=CaptureDisplay(out, tty=False))
    state = {}
    last = None
    for t, stream, payload in iter_bag_events(bag, {"haptic": haptic, "tracker": tracker, "button": button},
                                              button_index):
        feed(run, t, stream, payload, state=state)
        last = t
        if run.stopped:
            break
    if last is not None:
        run.tick(last)
    print(run.finish(), file=run.display.out)
    return run


# --------------------------------------------------------------------------- pivot
def pivot_from_poses(T_tracker_marker, output, method="robust", tool_frame="marker", max_poses=2000, out=None):
    """Tip offset of the tracked stylus marker from poses pivoting about the tip
    (:func:`pipelines.calibration.pivot.pivot_calibration`, robust by default); at most
    ``max_poses`` evenly spaced poses are used. Writes T_<tool_frame>_tip as a transform YAML
    (``capture pairs --tip-offset`` reads it) and returns the PivotResult."""
    from ..calibration.pivot import pivot_calibration
    T = np.asarray(T_tracker_marker, dtype=np.float64)
    if len(T) > max_poses:
        T = T[np.linspace(0, len(T) - 1, max_poses).round().astype(int)]
    res = pivot_calibration(T, method=method)
    path = write_transform_yaml(output, res.to_record(tool_frame=tool_frame, tip_frame="tip"))
    print(res.summary(), file=out or sys.stdout)
    for w in res.warnings:
        print(f"warning: {w}", file=out or sys.stdout)
    print(f"wrote {path}", file=out or sys.stdout)
    return res


def pivot_from_bag(bag, tracker, output, method="robust", tool_frame="marker", out=None):
    """:func:`pivot_from_poses` on the visible poses of a PoseStamped topic of a bag; poses with a
    non-finite value or a quaternion whose norm is off by more than 1e-3 are left out as hidden
    (as the live capture does) and counted."""
    from .. import geometry
    T, bad = [], 0
    for _, _, (p, q, vis, _) in iter_bag_events(bag, {"tracker": tracker}):
        q_unit = accepted_quaternion(p, q) if vis else None
        bad += bool(vis and q_unit is None)
        if q_unit is not None:
            T.append(geometry.pose_to_transform(p, q_unit))
    if bad:
        print(f"{bag}: topic {tracker!r}: left out {bad} pose(s) with a non-finite value or a non-unit quaternion",
              file=out or sys.stdout)
    if not T:
        raise FileFormatError(bag, None, f"topic {tracker!r} holds no visible pose")
    return pivot_from_poses(np.array(T), output, method=method, tool_frame=tool_frame, out=out)
