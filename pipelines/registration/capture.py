"""Live capture of paired haptic–tracker points, array level (no ROS, no files).

A user touches a place with the haptic stylus, presses a button (or Enter) and holds still; the
capture waits until both pose streams are still, averages the last samples of each and appends
one pair (haptic point → source, tracker point → destination) with its group label. This module
holds the algorithms; :mod:`pipelines.registration.capture_files` runs a capture from a bag and
writes the files, :mod:`ambf_plugin.capture` feeds it live from ROS topics.

* :func:`tip_positions` — the tip of a tracked stylus from marker poses and the marker-to-tip
  offset (the pivot calibration's ``p_tip``): ``p_tip_tracker = R_i p_tip + t_i``.
* :func:`position_spread` — stillness: the RMS distance of positions from their mean (m).
* :func:`point_leverages` — leverages h_ii of the affine design [src 1] (hat-matrix diagonal).
* :func:`running_fit` — the fit of the pairs so far: error per group and the predicted error
  of the next point.
* :func:`expected_group_errors` — what noise alone gives per group (the noise model's prediction).
* :class:`CaptureSession` — the state machine fed with pose, trigger and clock events.

Times are float64 seconds on one clock (arrival times: the live node's clock, or a bag's record
times), positions metres, quaternions xyzw.
"""

from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..errors import RegistrationError
from ..io import PointPairs
from .points import METHODS, register_points

#: the pose streams of a capture, in the order (source, destination)
STREAMS = ("haptic", "tracker")
#: fewest pairs before the running fit is shown (an affine fit needs 4 non-coplanar points)
MIN_FIT_POINTS = 4


def tip_positions(p: np.ndarray, q_xyzw: np.ndarray, offset=None) -> np.ndarray:
    """Positions of a point fixed in the tool frame: ``R(q_i) · offset + p_i``.

    p (N, 3) metres, q_xyzw (N, 4) unit quaternions (the tool poses, e.g. T_tracker_marker);
    offset (3,) metres, the point in the tool frame (the pivot calibration's tip, T_marker_tip's
    translation), or None for the tool origin (p itself). Returns (N, 3) metres.
    """
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    if offset is None:
        return p
    return p + geometry.quat_to_matrix(np.asarray(q_xyzw, dtype=np.float64).reshape(-1, 4)) @ \
        np.asarray(offset, dtype=np.float64)


def position_spread(P: np.ndarray) -> float:
    """Stillness figure of positions P (N, 3) metres: the RMS distance from their mean (m).

    Pure noise of σ per axis gives √3·σ; a steady motion along a line over a length L gives
    L/√12, so a threshold well above √3·σ separates holding still from moving. 0 for fewer than
    2 points.
    """
    P = np.asarray(P, dtype=np.float64).reshape(-1, 3)
    if len(P) < 2:
        return 0.0
    return float(np.sqrt(np.mean(np.sum((P - P.mean(axis=0)) ** 2, axis=1))))


def point_leverages(src: np.ndarray, query=None) -> np.ndarray:
    """Leverages of the affine design X = [src 1] (N, 4): ``h = x (XᵀX)⁻¹ xᵀ``.

    src (N, 3) metres (N >= 4, not coplanar). query (M, 3): points to evaluate (default: src
    itself, giving the hat-matrix diagonal h_ii, which sums to 4). A fitted point's residual has
    variance σ²(1 − h_ii) per axis; a new point at x, measured against the fit, σ²(1 + h(x)).
    Exact for the affine fit, a first-order figure for rigid and similarity fits.
    Reference: Hoaglin and Welsch, "The hat matrix in regression and ANOVA", Am. Stat. 32(1), 1978.
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    c = src.mean(axis=0)                                   # centred for conditioning; h is unchanged
    X = np.hstack([src - c, np.ones((len(src), 1))])
    G = X.T @ X
    if len(src) < 4 or np.linalg.cond(G) > 1e12:
        raise RegistrationError(f"leverages need >= 4 source points not all in one plane (got {len(src)})")
    Q = X if query is None else np.hstack([np.asarray(query, dtype=np.float64).reshape(-1, 3) - c,
                                           np.ones((len(np.asarray(query).reshape(-1, 3)), 1))])
    return np.einsum("ij,ij->i", Q @ np.linalg.inv(G), Q)


def _group_order(groups):
    """Labels in order of first appearance and the index of each row's label."""
    labels, first, inverse = np.unique(np.asarray(groups), return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return [str(labels[k]) for k in order], rank[inverse]


@dataclass
class FitStatus:
    """The running fit of the pairs so far (:func:`running_fit`).

    matrix: T_dst_src (4×4); method; n_points; fre_rms_mm: RMS residual over all points;
    groups: labels in order of appearance; group_rms_mm (G,): RMS residual of each group's points;
    sigma_mm: estimated noise per axis, √(RSS / (3N − p)) (None when 3N <= p); next_point_mm: the
    predicted RMS 3-D error of the next point measured against this fit, √(3σ²(1 + h_next))
    (None without σ); next_leverage: the h_next used.
    """

    matrix: np.ndarray
    method: str
    n_points: int
    fre_rms_mm: float
    groups: list
    group_rms_mm: np.ndarray
    sigma_mm: float = None
    next_point_mm: float = None
    next_leverage: float = None

    def report(self):
        """The figures as plain values (for a transform YAML's extra keys), millimetres."""
        return {"method": self.method, "n_points": self.n_points, "fre_rms_mm": self.fre_rms_mm,
                "group_rms_mm": {g: float(e) for g, e in zip(self.groups, self.group_rms_mm)},
                "noise_sigma_per_axis_mm": self.sigma_mm, "predicted_next_point_rms_mm": self.next_point_mm}


def running_fit(src: np.ndarray, dst: np.ndarray, groups, method: str = "affine", next_group=None) -> FitStatus:
    """Fit dst ≈ T(src) to the pairs so far and predict the error of the next one.

    src, dst (N, 3) metres, N >= 4; groups (N,) labels; method: a name of
    :data:`pipelines.registration.METHODS`. next_group: the label the next point will get; when it
    already holds points the next point is taken to lie where they do (consecutive touches of one
    place) and h_next is their mean leverage, else (a new place) the mean leverage of all points,
    4/N. σ² = RSS / (3N − p) with p the method's degrees of freedom (12 affine, 6 rigid).
    Returns :class:`FitStatus`. Raises RegistrationError (degenerate points, unknown method).
    """
    if method not in METHODS:
        raise RegistrationError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    n = len(src)
    if n < MIN_FIT_POINTS:
        raise RegistrationError(f"running fit needs at least {MIN_FIT_POINTS} pairs, got {n}")
    res = register_points(src, dst, method)
    labels, idx = _group_order(groups)
    d2 = res.distances ** 2
    group_rms = np.sqrt(np.bincount(idx, d2, len(labels)) / np.bincount(idx, minlength=len(labels))) * 1e3
    p = METHODS[method][1]
    sigma = next_mm = h_next = None
    if 3 * n > p:
        sigma2 = float(np.sum(d2) / (3 * n - p))
        h = point_leverages(src)
        same = np.asarray(groups) == next_group if next_group is not None else np.zeros(n, bool)
        h_next = float(h[same].mean()) if same.any() else 4.0 / n
        sigma = float(np.sqrt(sigma2) * 1e3)
        next_mm = float(np.sqrt(3 * sigma2 * (1 + h_next)) * 1e3)
    return FitStatus(matrix=res.matrix, method=method, n_points=n, fre_rms_mm=res.fre_rms * 1e3, groups=labels,
                     group_rms_mm=group_rms, sigma_mm=sigma, next_point_mm=next_mm, next_leverage=h_next)


def expected_group_errors(src: np.ndarray, groups, sigma_axis_m: float) -> np.ndarray:
    """Per-group RMS residual (mm) that noise alone gives an affine fit, in order of appearance.

    src (N, 3) metres; groups (N,); sigma_axis_m: the noise of one pair's residual per axis (m),
    σ² = σ²_dst + s̄² σ²_src for independent isotropic noise on both sides (s̄² the mean squared
    singular value of the affine block, 1 for a rigid map). E‖r_i‖² = 3σ²(1 − h_ii), so a group
    gives √(mean_i 3σ²(1 − h_ii)). Reference: Hoaglin and Welsch 1978 (as :func:`point_leverages`).
    """
    h = point_leverages(src)
    labels, idx = _group_order(groups)
    e2 = 3 * sigma_axis_m ** 2 * (1 - h)
    return np.sqrt(np.bincount(idx, e2, len(labels)) / np.bincount(idx, minlength=len(labels))) * 1e3


# --------------------------------------------------------------------------- the session
@dataclass
class CaptureSettings:
    """How a capture decides (lengths metres, times seconds).

    group_size: touches per group before a new one starts; n_samples: samples of each stream
    averaged per pair; still_m: largest :func:`position_spread` counted as still; window_s: the
    stillness window (the last ``window_s`` seconds, or the last ``n_samples`` samples where they
    span longer); stale_s: a stream without a (visible) message for longer is stale;
    max_wait_s: a trigger not captured within this is dropped; method: the running fit's method;
    tip_offsets: stream name → (3,) point in the stream's tool frame (e.g. the tracker marker's tip
    from a pivot calibration), or absent for the tool origin; count: stop after this many pairs (None: no limit).
    """

    group_size: int = 6
    n_samples: int = 10
    still_m: float = 5e-5
    window_s: float = 0.3
    stale_s: float = 0.5
    max_wait_s: float = 10.0
    method: str = "affine"
    tip_offsets: dict = field(default_factory=dict)
    count: int = None

    def check(self):
        """Raise RegistrationError naming the first setting out of range."""
        rules = [("group_size", self.group_size >= 1, "an integer >= 1"),
                 ("n_samples", self.n_samples >= 1, "an integer >= 1"),
                 ("still_m", np.isfinite(self.still_m) and self.still_m > 0, "a length > 0"),
                 ("window_s", np.isfinite(self.window_s) and self.window_s > 0, "seconds > 0"),
                 ("stale_s", np.isfinite(self.stale_s) and self.stale_s > 0, "seconds > 0"),
                 ("max_wait_s", self.max_wait_s > 0, "seconds > 0"),
                 ("method", self.method in METHODS, f"one of {', '.join(METHODS)}"),
                 ("count", self.count is None or self.count >= 1, "None or an integer >= 1")]
        for name, ok, what in rules:
            if not ok:
                raise RegistrationError(f"capture: {name} must be {what}, got {getattr(self, name)!r}")
        for k, v in self.tip_offsets.items():
            if k not in STREAMS or np.asarray(v).shape != (3,) or not np.all(np.isfinite(v)):
                raise RegistrationError(f"capture: tip offset of {k!r} must be 3 finite metres for a stream in {STREAMS}")
        return self


class ClockOffset:
    """Maps a stream's header stamps onto the node's clock: offset = the smallest
    (arrival − stamp) over the last ``window_s`` seconds of arrivals (a sliding minimum: the
    clock difference plus the least transport latency). A stamp then maps to
    ``stamp + offset`` ≈ when it was measured, on the node's clock, whatever the stream's clock
    and however late a message arrives (ROS 1 delivers in bursts on a loaded machine)."""

    def __init__(self, window_s=30.0):
        from collections import deque
        self.window_s = window_s
        self._q = deque()                          # (arrival, offset), offsets increasing

    def add(self, arrival, stamp):
        off = arrival - stamp
        while self._q and self._q[-1][1] >= off:
            self._q.pop()
        self._q.append((arrival, off))
        while self._q[0][0] < arrival - self.window_s:
            self._q.popleft()

    @property
    def offset(self):
        return self._q[0][1] if self._q else None


class _Stream:
    """Recent samples of one pose stream: header stamps s (n,) on the stream's clock, tip
    positions p (n, 3), quaternions q (n, 4), in numpy arrays compacted as they fill; the clock
    mapping (:class:`ClockOffset`); the last (visible) arrival time."""

    def __init__(self, name, offset, capacity=4096):
        self.name, self.offset = name, offset
        self.s = np.empty(capacity)
        self.p = np.empty((capacity, 3))
        self.q = np.empty((capacity, 4))
        self.n = 0
        self.clock = ClockOffset()
        self.last = None            # arrival time of the last visible sample
        self.last_any = None        # arrival time of the last message, hidden ones included
        self.n_hidden = self.n_out_of_order = 0

    def add(self, t, stamp, p, q, keep_s):
        """Add a sample (arrival t, stamp); False (and not kept) when its stamp is not after the last."""
        self.last = self.last_any = t
        if self.n and stamp <= self.s[self.n - 1]:
            self.n_out_of_order += 1
            return False
        self.clock.add(t, stamp)
        if self.n == len(self.s):
            keep = int(np.count_nonzero(self.s[:self.n] >= stamp - keep_s))
            if keep > len(self.s) // 2:                         # grow rather than drop what a window needs
                for a in ("s", "p", "q"):
                    old = getattr(self, a)
                    setattr(self, a, np.concatenate([old, np.empty_like(old)]))
            else:
                for a in ("s", "p", "q"):
                    arr = getattr(self, a)
                    arr[:keep] = arr[self.n - keep:self.n]
                self.n = keep
        self.s[self.n] = stamp
        self.q[self.n] = q
        self.p[self.n] = tip_positions(p, q, self.offset)[0]
        self.n += 1
        return True

    @property
    def latest(self):
        """Time of the newest sample on the node's clock (None before any)."""
        return self.s[self.n - 1] + self.clock.offset if self.n else None

    def window(self, t_end, since, window_s, n_samples, end=None):
        """The samples (a slice) that decide stillness at node time ``t_end``: those in the last
        ``window_s`` before it and at least the last ``n_samples`` up to it — or None when they do not
        all lie after ``since`` (the trigger) or are fewer than max(2, n_samples). ``end``: the index
        after the last sample, when t_end is this stream's own sample (compared on its raw stamp)."""
        if t_end - window_s < since:
            return None
        s_end = self.s[end - 1] if end is not None else t_end - self.clock.offset
        if end is None:
            end = int(np.searchsorted(self.s[:self.n], s_end, side="right"))
        start = min(int(np.searchsorted(self.s[:self.n], s_end - window_s, side="right")), end - n_samples)
        if start < 0 or end - start < 2 or self.s[start] + self.clock.offset < since:
            return None
        return slice(start, end)

    def spread(self, window_s):
        """position_spread of the last window_s seconds of samples (None with fewer than 2)."""
        if not self.n:
            return None
        start = int(np.searchsorted(self.s[:self.n], self.s[self.n - 1] - window_s, side="right"))
        return position_spread(self.p[start:self.n]) if self.n - start >= 2 else None


@dataclass
class CaptureEvent:
    """Something a display shows as a line: ``kind`` (trigger, pair, refused, dropped, stale,
    back, group, done), ``t`` (s), ``text`` (one line), ``pair_index`` (for 'pair')."""

    kind: str
    t: float
    text: str
    pair_index: int = None


class CaptureSession:
    """The capture state machine; feed it events in time order, from any source.

    ``pose(stream, t, p, q, visible=True, stamp=None)``: one pose message of 'haptic' or 'tracker'
    (arrival time t s on the node's clock, position p (3,) m, quaternion q (4,) xyzw, header stamp
    s — on any clock, mapped onto the node's by :class:`ClockOffset`; None: the arrival time;
    ``visible=False`` for a hidden tracker pose, stamp 0: counted, never used; a stamp not after
    the stream's last is left out). ``trigger(t, when=None)``: a button press (rising edge) or Enter.
    ``new_group(t)``: the next pair starts a new group. ``tick(t)``: the clock moved (stale
    streams, dropped triggers). Each returns a list of :class:`CaptureEvent`.

    A trigger while a stream is stale (no visible message for ``stale_s``) is refused, naming the
    stream. Otherwise it waits until both streams have been still since the trigger (see
    :class:`CaptureSettings`) over one stretch of measurement time (stamps, so a stream delivered
    late is judged on what it measured), then averages the last ``n_samples`` tip positions of each and
    appends a pair: source = haptic, destination = tracker. A press while one waits restarts it from
    the new press's time — decided on stamps too: the waiting one is still captured on samples
    measured before the new press that arrive after it. Groups are labelled g01, g02, …
    ``on_pair(session)`` (optional) runs after each pair (e.g. to write the CSV).
    ``names``: stream → what messages call it (e.g. the topic).
    """

    def __init__(self, settings: CaptureSettings, on_pair=None, names=None):
        self.settings = settings.check()
        self.names = {s: (names or {}).get(s, s) for s in STREAMS}
        self.streams = {s: _Stream(s, None if settings.tip_offsets.get(s) is None
                                   else np.asarray(settings.tip_offsets[s], dtype=np.float64)) for s in STREAMS}
        self.on_pair = on_pair
        self.src, self.dst, self.groups, self.times = [], [], [], []
        self.group_number, self.in_group = 1, 0
        self.pending = None                   # the press being judged (node time), and those after it
        self.queued = []
        self._tried = -np.inf                 # the last tracker stamp judged for the pending trigger
        self.stale = set()
        self.fit = None
        self.fit_error = None
        self.now = None
        self.n_refused = self.n_dropped = self.n_restarted = 0
        self._keep_s = 2 * settings.window_s + 1.0

    # ------------------------------------------------------------------ state
    @property
    def n_pairs(self):
        return len(self.src)

    @property
    def group(self):
        """The label the next pair gets."""
        return f"g{self.group_number:02d}"

    @property
    def done(self):
        return self.settings.count is not None and self.n_pairs >= self.settings.count

    def pairs(self) -> PointPairs:
        """The pairs so far (metres), with their groups."""
        return PointPairs(np.array(self.src).reshape(-1, 3), np.array(self.dst).reshape(-1, 3),
                          np.array(self.groups, dtype=str))

    def stream_state(self, name, now):
        """(spread m or None, seconds since the last visible message or None) of a stream."""
        s = self.streams[name]
        return s.spread(self.settings.window_s), None if s.last is None else now - s.last

    # ------------------------------------------------------------------ events
    def pose(self, stream, t, p, q, visible=True, stamp=None):
        s = self.streams[stream]
        self.now = t
        if not visible:
            s.n_hidden += 1
            s.last_any = t
            return self._check_stale(t)
        if not s.add(t, t if stamp is None else stamp, p, q, self._keep_s):
            return []
        events = []
        if stream in self.stale:
            self.stale.discard(stream)
            events.append(CaptureEvent("back", t, f"{stream} ({self.names[stream]}) is back"))
        if self.pending is not None:
            events += self._try_capture(t)
        return events

    def trigger(self, t, when=None):
        """A trigger arriving at t; ``when``: the press time on the node's clock when known (a Joy
        stamp mapped like the poses), else t."""
        self.now = t
        events = self._check_stale(t)
        if self.done:
            return events
        missing = [s for s in STREAMS if self.streams[s].last is None or s in self.stale]
        if missing:
            self.n_refused += 1
            return events + [CaptureEvent("refused", t, "capture refused: " + "; ".join(
                self._stale_text(s, t) for s in missing) + "; waiting for it to come back")]
        when = t if when is None else min(t, when)
        if self.pending is None:
            return events + self._start(t, when)
        self.queued.append(max(when, self.queued[-1] if self.queued else self.pending))
        return events + self._try_capture(t)

    def _start(self, t, when, restarted=False):
        """Judge the press at node time ``when`` from now on."""
        self.pending, self._tried = when, -np.inf
        return [CaptureEvent("trigger", t, f"trigger: {'restarted, ' if restarted else ''}hold still "
                                           f"({self.group}, point {self.in_group + 1}/{self.settings.group_size})")]

    def _next(self, t, restarted=False):
        """The pending press is over (captured, dropped or restarted): the next queued one, if any."""
        self.pending = None
        if not self.queued or self.done:
            self.queued = []
            return []
        return self._start(t, self.queued.pop(0), restarted)

    def new_group(self, t):
        self.now = t
        if self.in_group:
            self.group_number += 1
            self.in_group = 0
        return [CaptureEvent("group", t, f"next pair starts group {self.group}")]

    def tick(self, t):
        self.now = t
        events = self._check_stale(t)
        if self.pending is not None and t - self.pending > self.settings.max_wait_s:
            self.n_dropped += 1
            events.append(CaptureEvent("dropped", t, f"trigger dropped: the streams were not still within "
                                                     f"{self.settings.max_wait_s:g} s (spread limit "
                                                     f"{self.settings.still_m * 1e3:g} mm); press again"))
            events += self._next(t)
        return events

    # ------------------------------------------------------------------ internals
    def _stale_text(self, s, t):
        st = self.streams[s]
        if st.last is None:
            return f"{s} ({self.names[s]}): no {'visible ' if st.n_hidden else ''}message yet"
        hidden = " (only hidden poses: tool not visible)" if st.last_any is not None and st.last_any > st.last else ""
        return f"{s} ({self.names[s]}) stale: no message for {t - st.last:.2f} s{hidden}"

    def _check_stale(self, t):
        events = []
        for s in STREAMS:
            last = self.streams[s].last
            if last is not None and t - last > self.settings.stale_s and s not in self.stale:
                self.stale.add(s)
                events.append(CaptureEvent("stale", t, self._stale_text(s, t)))
        if self.pending is not None and self.stale:
            self.n_restarted += len(self.queued)    # each press but the last was restarted by the next
            self.pending, self.queued = None, []
            self.n_refused += 1
            events.append(CaptureEvent("refused", t, "capture refused: " + "; ".join(
                self._stale_text(s, t) for s in sorted(self.stale)) + "; press again when it is back"))
        return events

    def _try_capture(self, t):
        """Capture when both streams are still over one stretch of measurement time. The stretches
        end at the tracker's samples, tried in stamp order from the trigger + window on; one is
        judged once the haptic stream has samples up to it. So the decision depends on the stamps
        only, not on how the messages of the two streams interleave on arrival (a stream that
        arrives late is judged on what it measured then, and a bag of what arrived replays it)."""
        cfg = self.settings
        ref, other = self.streams["tracker"], self.streams["haptic"]
        events = []
        while True:
            first = int(np.searchsorted(ref.s[:ref.n], self._tried, side="right"))
            first = max(first, int(np.searchsorted(ref.s[:ref.n], self.pending + cfg.window_s - ref.clock.offset,
                                                   side="left")))
            if first >= ref.n:
                return events
            t_end = ref.s[first] + ref.clock.offset
            if self.queued and t_end >= self.queued[0]:
                self.n_restarted += 1              # not still before the next press: judge that one
                events += self._next(t, restarted=True)
                continue
            if other.latest < t_end:
                return events                      # wait for the haptic samples up to t_end
            self._tried = ref.s[first]
            windows = {"tracker": ref.window(t_end, self.pending, cfg.window_s, cfg.n_samples, end=first + 1),
                       "haptic": other.window(t_end, self.pending, cfg.window_s, cfg.n_samples)}
            if all(sl is not None and position_spread(self.streams[k].p[sl]) <= cfg.still_m for k, sl in windows.items()):
                break
        point = {k: self.streams[k].p[sl.stop - cfg.n_samples:sl.stop].mean(axis=0) for k, sl in windows.items()}
        self.src.append(point["haptic"])
        self.dst.append(point["tracker"])
        self.groups.append(self.group)
        self.times.append(t)
        label = self.group
        self.in_group += 1
        if self.in_group >= cfg.group_size:
            self.group_number += 1
            self.in_group = 0
        self._refit()
        if self.on_pair is not None:
            self.on_pair(self)
        text = f"pair {self.n_pairs} ({label}) captured" + (f"; {self.fit_text()}" if self.fit else "")
        events.append(CaptureEvent("pair", t, text, pair_index=self.n_pairs - 1))
        if self.done:
            events.append(CaptureEvent("done", t, f"{self.n_pairs} pairs captured (--count reached)"))
        events += self._next(t)
        return events + (self._try_capture(t) if self.pending is not None else [])

    def _refit(self):
        self.fit = self.fit_error = None
        if self.n_pairs < MIN_FIT_POINTS:
            return
        try:
            self.fit = running_fit(self.src, self.dst, self.groups, self.settings.method,
                                   next_group=self.group if self.in_group else None)
        except RegistrationError as e:            # e.g. the first points are coplanar: say so, keep capturing
            self.fit_error = str(e)

    def fit_text(self, max_groups=12):
        """The running fit in one line, millimetres: error per group (the last ``max_groups``), the
        predicted error of the next point."""
        f = self.fit
        if f is None:
            return f"fit: {self.fit_error}" if self.fit_error else ""
        shown = list(zip(f.groups, f.group_rms_mm))[-max_groups:]
        per = " ".join(f"{g} {e:.3f}" for g, e in shown)
        nxt = f"{f.next_point_mm:.3f} mm" if f.next_point_mm is not None else "n/a (too few points)"
        return f"{f.method} fit RMS {f.fre_rms_mm:.3f} mm, per group [{per}] mm, next point ≈ {nxt}"

    def status_line(self, now):
        """One line: pairs, group, stillness of each stream (mm), pending trigger, fit."""
        parts = [f"pairs {self.n_pairs}", f"{self.group} {self.in_group}/{self.settings.group_size}"]
        for s in STREAMS:
            spread, age = self.stream_state(s, now)
            if age is None:
                parts.append(f"{s} -")
            elif s in self.stale:
                parts.append(f"{s} STALE {age:.1f}s")
            else:
                still = "still" if spread is not None and spread <= self.settings.still_m else "moving"
                parts.append(f"{s} {still} {spread * 1e3:.3f}mm" if spread is not None else f"{s} -")
        if self.pending is not None:
            parts.append(f"waiting {now - self.pending:.1f}s")
        if self.fit is not None:
            f = self.fit
            worst = int(np.argmax(f.group_rms_mm))
            parts.append(f"fit {f.fre_rms_mm:.3f}mm, worst {f.groups[worst]} {f.group_rms_mm[worst]:.3f}mm"
                         + (f", next ≈{f.next_point_mm:.3f}mm" if f.next_point_mm is not None else ""))
        return " | ".join(parts)
