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


def digitize_files(pointer_tum, tip_yaml, out_csv, reference_tum=None, max_dt=0.002):
    """:func:`digitize_points` on files: the pointer's TUM (stamp-0 lines = hidden), the pivot
    result YAML (its translation is the tip in the pointer frame) and optionally the reference
    marker's TUM; writes the points CSV (x,y,z, metres) that ``register phantom`` reads."""
    from ..io import read_transform_yaml, write_points
    from ..sync.streams import HIDDEN_STAMP, read_tracker_tum
    def visible(path):
        traj = read_tracker_tum(path)
        keep = traj.times != HIDDEN_STAMP
        return traj.times[keep], traj.T[keep]
    t_p, T_p = visible(pointer_tum)
    if len(t_p) == 0:
        raise RegistrationError(f"{pointer_tum}: no visible pointer pose")
    tip = read_transform_yaml(tip_yaml).matrix[:3, 3]
    t_r, T_r = visible(reference_tum) if reference_tum else (None, None)
    res = digitize_points(t_p, T_p, tip, t_r, T_r, max_dt,
                          frame="tracker" if reference_tum is None else Path(reference_tum).stem)
    write_points(out_csv, res.points, comment=f"digitised with {pointer_tum} (tip from {tip_yaml})"
                 + (f" in the frame of {reference_tum}" if reference_tum else " in the tracker frame"))
    return res
