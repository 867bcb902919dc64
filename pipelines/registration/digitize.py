"""Points digitised with a tracked pointer, in the frame of a reference marker.

A pointer with a calibrated tip ``p_tip`` (in the pointer marker frame, from ``calibrate
pivot``) touches or slides over a surface. Each visible pointer pose gives the tip in the
tracker frame, ``T_tracker_pointer · p_tip``; when the object carries a reference marker, the
point is expressed in that marker's frame, ``T_tracker_ref⁻¹ · T_tracker_pointer · p_tip``, with
the reference pose of the same tracker frame (stamps within ``max_dt``), so that the object may
move during digitisation and the registration (``register phantom``) gives T_ref_object, the
transform the plugin and the label renderer need. This is the standard dynamic-reference
set-up of optical navigation (e.g. Fitzpatrick, West and Maurer, IEEE TMI 17(5), 1998, for why
the reference marker is near the target).
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import RegistrationError


@dataclass
class DigitizedPoints:
    """``points`` (N, 3) metres in the reference frame (the tracker frame without reference),
    their ``times`` (N,) s, and the pointer poses that found no reference pose (``n_unpaired``)."""

    points: np.ndarray
    times: np.ndarray
    n_unpaired: int
    frame: str

    def summary(self):
        extra = f", {self.n_unpaired} pointer poses without a reference pose left out" if self.n_unpaired else ""
        return f"{len(self.points)} points in the {self.frame} frame{extra}"


def digitize_points(pointer_times, T_tracker_pointer, tip, ref_times=None, T_tracker_ref=None, max_dt=0.002,
                    frame="reference"):
    """Tip positions of a tracked pointer, in the tracker or a reference marker's frame.

    pointer_times (N,) s and T_tracker_pointer (N, 4, 4) m: visible pointer poses; tip (3,) m in
    the pointer frame. ref_times (M,) / T_tracker_ref (M, 4, 4): the reference marker's visible
    poses (None: points stay in the tracker frame); each pointer pose is paired one to one with
    the reference pose nearest in time within ``max_dt`` s (same tracker clock), others are left
    out. Returns :class:`DigitizedPoints`. Raises RegistrationError when nothing pairs.
    """
    from ..sync.streams import match_stamps
    T_p = np.asarray(T_tracker_pointer, dtype=np.float64).reshape(-1, 4, 4)
    t_p = np.asarray(pointer_times, dtype=np.float64).ravel()
    tip = np.asarray(tip, dtype=np.float64).ravel()
    if tip.shape != (3,) or not np.all(np.isfinite(tip)):
        raise RegistrationError(f"digitize: the tip must be 3 finite numbers (m), got {tip.tolist()}")
    if len(t_p) != len(T_p) or len(T_p) == 0:
        raise RegistrationError(f"digitize: {len(t_p)} times for {len(T_p)} pointer poses (need ≥ 1 of each, equal)")
    P = T_p[:, :3, :3] @ tip + T_p[:, :3, 3]
    if T_tracker_ref is None:
        return DigitizedPoints(P, t_p, 0, "tracker")
    T_r = np.asarray(T_tracker_ref, dtype=np.float64).reshape(-1, 4, 4)
    pairs = match_stamps(t_p, np.asarray(ref_times, dtype=np.float64), max_dt)
    if len(pairs) == 0:
        raise RegistrationError(f"digitize: no pointer pose has a reference pose within {max_dt * 1e3:g} ms")
    i, j = pairs[:, 0], pairs[:, 1]
    R, t = T_r[j, :3, :3], T_r[j, :3, 3]
    local = np.einsum("nji,nj->ni", R, P[i] - t)          # R^T (p - t)
    return DigitizedPoints(local, t_p[i], len(t_p) - len(i), frame)


def read_windows(path):
    """Time windows CSV: header ``t_start,t_end`` (seconds, tracker clock) and optionally
    ``name`` (each name at most once); '#' comments. Returns a list of (name or None, t_start,
    t_end). Errors name the line."""
    import csv
    from ..errors import FileFormatError
    from ..io import read_lines
    rows = [(n, ln) for n, ln in enumerate(read_lines(path), 1) if ln.strip() and not ln.lstrip().startswith("#")]
    if not rows:
        raise FileFormatError(path, None, "empty: expected a header t_start,t_end[,name]")
    header = [h.strip() for h in next(csv.reader([rows[0][1]]))]
    if "t_start" not in header or "t_end" not in header:
        raise FileFormatError(path, rows[0][0], f"header must name t_start and t_end (and optionally name), got {','.join(header)}")
    a, b = header.index("t_start"), header.index("t_end")
    c = header.index("name") if "name" in header else None
    out, first_line = [], {}
    for lineno, text in rows[1:]:
        f = [x.strip() for x in next(csv.reader([text]))]
        if len(f) != len(header):
            raise FileFormatError(path, lineno, f"expected {len(header)} fields ({','.join(header)}), got {len(f)}")
        try:
            t0, t1 = float(f[a]), float(f[b])
        except ValueError:
            raise FileFormatError(path, lineno, f"t_start/t_end: expected numbers, got {f[a]!r}, {f[b]!r}") from None
        if not t1 > t0:
            raise FileFormatError(path, lineno, f"t_end {t1} must be after t_start {t0}")
        name = f[c] if c is not None else None
        if name:
            if name in first_line:
                raise FileFormatError(path, lineno, f"name {name!r} given twice (first on line {first_line[name]}): "
                                      "each window names one landmark")
            first_line[name] = lineno
        out.append((name, t0, t1))
    if not out:
        raise FileFormatError(path, None, "no windows after the header")
    return out


def _read_named_points(path):
    """name → (3,) m from a CSV with ``name,x,y,z`` (``# units:`` as :func:`pipelines.io.read_points`)."""
    from ..errors import FileFormatError
    from ..io import read_length_table
    P, names = read_length_table(path, ("x", "y", "z"), "name", unique_labels=True)
    if names is None:
        raise FileFormatError(path, None, "expected a 'name' column (name,x,y,z) to pair the landmarks by name")
    return dict(zip(names, P))


def digitize_files(pointer_tum, tip_yaml, out_csv, reference_tum=None, max_dt=0.002, windows=None, model_points=None):
    """:func:`digitize_points` on files: the pointer's TUM (stamp-0 lines = hidden), the pivot
    result YAML (its translation is the tip in the pointer frame) and optionally the reference
    marker's TUM. Without ``windows`` it writes every point (x,y,z CSV, metres: what ``register
    phantom`` reads). With a windows CSV (:func:`read_windows`) without names only the points
    inside the windows are kept (e.g. the span where the pointer slid over the surface); with
    names (landmark touches, e.g. foot-pedal events) each window gives one point, the mean tip
    over it, written as ``name,x,y,z``, or, with ``model_points`` (``name,x,y,z`` of the same
    landmarks on the mesh), as the paired CSV (src = mesh, dst = digitised) that ``register
    phantom --landmarks`` takes. Returns :class:`DigitizedPoints` (the points written).
    """
    import csv
    import io as _io
    from ..io import PointPairs, atomic_write, is_plain_name, read_transform_yaml, write_point_pairs, write_points
    from ..io import read_tum

    def visible(path):
        traj = read_tum(path)                  # visible poses only (the stamp-0 rule of pipelines.io.tum)
        return traj.times, traj.T
    t_p, T_p = visible(pointer_tum)
    if len(t_p) == 0:
        raise RegistrationError(f"{pointer_tum}: no visible pointer pose")
    tip = read_transform_yaml(tip_yaml).matrix[:3, 3]
    t_r, T_r = visible(reference_tum) if reference_tum else (None, None)
    stem = Path(reference_tum).stem if reference_tum else None
    res = digitize_points(t_p, T_p, tip, t_r, T_r, max_dt,
                          frame="tracker" if stem is None else (stem if is_plain_name(stem) else "reference"))
    where = f"digitised with {pointer_tum} (tip from {tip_yaml})" + (
        f" in the frame of {reference_tum}" if reference_tum else " in the tracker frame")
    if windows is None:
        write_points(out_csv, res.points, comment=where, frame=res.frame)
        return res
    wins = read_windows(windows)
    inside = [(res.times >= t0) & (res.times <= t1) for _, t0, t1 in wins]
    if wins[0][0] is None:
        keep = np.any(inside, axis=0)
        if not keep.any():
            raise RegistrationError(f"{windows}: no digitised point lies inside the windows")
        write_points(out_csv, res.points[keep], comment=f"{where}; inside the windows of {windows}", frame=res.frame)
        return DigitizedPoints(res.points[keep], res.times[keep], res.n_unpaired, res.frame)
    empty = [name for (name, _, _), m in zip(wins, inside) if not m.any()]
    if empty:
        raise RegistrationError(f"{windows}: no digitised point inside the window(s) of {', '.join(empty)}")
    names = [w[0] for w in wins]
    P = np.array([res.points[m].mean(axis=0) for m in inside])
    T = np.array([res.times[m].mean() for m in inside])
    if model_points is not None:
        model = _read_named_points(model_points)
        missing = [n for n in names if n not in model]
        if missing:
            raise RegistrationError(f"{model_points}: no model point named {', '.join(missing)} (has {', '.join(model)})")
        write_point_pairs(out_csv, PointPairs(np.array([model[n] for n in names]), P, np.array(names)))
    else:
        buf = _io.StringIO()
        buf.write(f"# {where}; one mean point per window of {windows}\n# frame: {res.frame}\n# units: m\n")
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(("name", "x", "y", "z"))
        w.writerows([n, *map(repr, map(float, p))] for n, p in zip(names, P))
        atomic_write(out_csv, buf.getvalue())
    return DigitizedPoints(P, T, res.n_unpaired, res.frame)
