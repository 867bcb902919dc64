"""The transform chain of the AMBF plugin and the checks on incoming tracker poses, in plain
numpy (no ROS): everything here is testable without a master.

The pose an AMBF object is commanded to, for an input pose ``T_in`` (e.g. the tracker's
``T_tracker_marker``)::

    T_world_obj = S(s) · T_world_tracker · T_pre · T_in · T_post

* ``T_post`` (rigid) sits right of the input: the pivot tip ``T_marker_tip``, the hand-eye
  ``X = T_marker_cam``, a mesh origin offset.
* ``T_pre`` sits left of the input: a fixed frame (rigid), or an affine / similarity map such as a
  haptic device → tracker registration (``ambfpp register points --method affine``). With a
  non-rigid ``T_pre = [M a; 0 1]`` the object's *origin* is mapped by the affine map and its
  *rotation* by the nearest rotation of M (polar decomposition, ``geometry.nearest_rotation``):
  with ``T_in · T_post = (R, p)``, ``position = M p + a`` and ``rotation = polar(M) R``. For a
  rigid ``T_pre`` this is exactly the matrix product.
* ``T_world_tracker`` (rigid, metres) registers the tracker frame to the AMBF world.
* ``S(s)`` is the world scale: AMBF worlds are often modelled in scaled units (s = 10: 1 m real
  = 10 AMBF units). It multiplies translations only, *after* the whole rigid chain:
  ``p_world = s · (T_world_tracker · T_pre · T_in · T_post) origin``; rotations are unchanged
  (the meshes are assumed to be modelled in the scaled units already).

AMBF cameras (chai3d) look along their **−x** axis with **+z** up (+y to the right), whereas the
calibration side (OpenCV) gives camera frames with x right, y down, z forward. A camera whose
chain ends in an OpenCV optical frame is commanded at ``T_world_cv · T_OPENCV_AMBFCAM``.
"""

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipelines import geometry
from pipelines.errors import GeometryError

#: Pose of AMBF's camera frame (x back, y right, z up) in the OpenCV camera frame (x right,
#: y down, z forward): T_world_ambfcam = T_world_cv @ T_OPENCV_AMBFCAM.
T_OPENCV_AMBFCAM = np.array([[0.0, 1.0, 0.0, 0.0],
                             [0.0, 0.0, -1.0, 0.0],
                             [-1.0, 0.0, 0.0, 0.0],
                             [0.0, 0.0, 0.0, 1.0]])

#: reasons an input pose is rejected, in the order they are checked
REJECT_REASONS = ("hidden", "nan", "non_unit", "future", "out_of_order")
#: the reason counted when an accepted input composes to a pose that may not be published
OUTPUT_REJECT = "rejected_output"
#: largest | ‖q‖ − 1 | of an outgoing quaternion (the chain's quaternion products keep it ~1e-15)
OUTPUT_QUATERNION_TOL = 1e-6
#: largest gain (singular value of the 3×3 block) of an affine pre-transform: a haptic or similarity
#: registration changes lengths by a factor of a few, never by a thousand
AFFINE_MAX_GAIN = 1e3

#: largest world scale (AMBF units per metre): 1000 is a world modelled in millimetres
MAX_SCALE = 1e3

#: smallest |det| of an affine pre-transform's 3×3 block (a near-singular map is an error)
AFFINE_MIN_DET = 1e-9


@dataclass(frozen=True)
class PoseChain:
    """A precomputed chain ``S(scale) · T_world_tracker · T_pre · T_in · T_post``.

    ``left`` (4, 4) = T_world_tracker · T_pre (affine in general), ``left_rotation`` (3, 3) =
    R_world_tracker · polar(M_pre), ``T_post`` (4, 4) rigid, ``scale`` > 0, and ``pre_is_rigid``.
    ``fast`` holds the same numbers as plain Python floats for the per-message path
    :func:`command_pose`: (left quaternion xyzw, post quaternion xyzw, post translation,
    scale · left 3×3 rows, scale · left translation). Build it with :func:`make_chain`.
    """

    left: np.ndarray
    left_rotation: np.ndarray
    T_post: np.ndarray
    scale: float
    pre_is_rigid: bool
    fast: tuple

    @property
    def output_limit(self):
        """Largest |coordinate| of a commanded position, AMBF units: ``scale`` ·
        ``geometry.MAX_ABS_COORDINATE_M`` (a world pose beyond 10 km is garbage)."""
        return self.scale * geometry.MAX_ABS_COORDINATE_M


def make_chain(T_world_tracker=None, scale=1.0, T_pre=None, T_post=None):
    """Validate the links of a plugin chain and precompute it.

    T_world_tracker: (4, 4) rigid, metres (default identity). scale: finite, in (0, MAX_SCALE]
    (AMBF units per metre). T_pre: (4, 4) rigid or affine (last row [0, 0, 0, 1], det(M) > 0,
    largest singular value <= AFFINE_MAX_GAIN); default identity. T_post: (4, 4) rigid; default
    identity. Every link's translation must be within ``geometry.MAX_ABS_COORDINATE_M`` metres, so
    only an absurd input can make the composed pose overflow (:func:`check_output` catches that).
    Returns a :class:`PoseChain`. Raises GeometryError naming the link that is wrong.
    """
    W = np.eye(4) if T_world_tracker is None else geometry.check_transform(T_world_tracker, name="T_world_tracker")
    Q = np.eye(4) if T_post is None else geometry.check_transform(T_post, name="T_post")
    for name, M in (("T_world_tracker", W), ("T_post", Q)):
        if np.abs(M[:3, 3]).max() > geometry.MAX_ABS_COORDINATE_M:
            raise GeometryError(f"{name}: translation beyond {geometry.MAX_ABS_COORDINATE_M:g} m (wrong units?)")
    try:
        s = float(scale)
    except (TypeError, ValueError):
        raise GeometryError(f"scale: expected a number, got {scale!r}") from None
    if not np.isfinite(s) or s <= 0 or s > MAX_SCALE:
        raise GeometryError(f"scale: must be finite, > 0 and <= {MAX_SCALE:g}, got {scale!r}")
    P, rigid = _check_pre(T_pre)
    if np.abs(P[:3, 3]).max() > geometry.MAX_ABS_COORDINATE_M:
        raise GeometryError(f"T_pre: translation beyond {geometry.MAX_ABS_COORDINATE_M:g} m (wrong units?)")
    R_pre = P[:3, :3] if rigid else geometry.nearest_rotation(P[:3, :3])
    left_rotation = geometry.check_rotation(W[:3, :3] @ R_pre)
    left = W @ P
    fast = (tuple(Rotation.from_matrix(left_rotation).as_quat().tolist()),
            tuple(Rotation.from_matrix(Q[:3, :3]).as_quat().tolist()), tuple(Q[:3, 3].tolist()),
            tuple(tuple(row) for row in (s * left[:3, :3]).tolist()), tuple((s * left[:3, 3]).tolist()))
    return PoseChain(left=left, left_rotation=left_rotation, T_post=Q, scale=s, pre_is_rigid=rigid, fast=fast)


def _check_pre(T_pre):
    """(T_pre, is_rigid): a rigid transform (re-orthonormalised) or a validated affine map."""
    if T_pre is None:
        return np.eye(4), True
    try:
        return geometry.check_transform(T_pre, name="T_pre"), True
    except GeometryError:
        pass
    P = np.asarray(T_pre, dtype=np.float64)
    if P.shape != (4, 4) or not np.all(np.isfinite(P)):
        raise GeometryError(f"T_pre: expected a finite 4×4 matrix, got shape {P.shape}")
    if np.abs(P[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise GeometryError(f"T_pre: last row must be [0, 0, 0, 1], got {P[3].tolist()}")
    gain = float(np.linalg.svd(P[:3, :3], compute_uv=False)[0])
    if gain > AFFINE_MAX_GAIN:
        raise GeometryError(f"T_pre: the affine map stretches lengths by {gain:.3g} (more than {AFFINE_MAX_GAIN:g}); "
                            "wrong units?")
    det = np.linalg.det(P[:3, :3])
    if det <= AFFINE_MIN_DET:
        what = "a reflection (det < 0)" if det < 0 else f"singular (det {det:.3g})"
        raise GeometryError(f"T_pre: the affine map is {what}; it cannot carry a rotation")
    return P, False


def world_pose(chain, T_in):
    """The commanded pose of an object, in AMBF world units.

    chain: :class:`PoseChain`; T_in: (4, 4) rigid input pose (metres). Returns (4, 4) rigid:
    rotation ``left_rotation · R(T_in · T_post)``, translation ``scale · (left · p)`` with p the
    translation of ``T_in · T_post`` (see the module docstring for the affine case).
    """
    T = np.asarray(T_in, dtype=np.float64) @ chain.T_post
    out = np.eye(4)
    out[:3, :3] = chain.left_rotation @ T[:3, :3]
    out[:3, 3] = chain.scale * (chain.left[:3, :3] @ T[:3, 3] + chain.left[:3, 3])
    return out


def _qmul(a, b):
    """Hamilton product a ⊗ b of two xyzw quaternions given as 4-tuples of floats."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def _qrotate(q, v):
    """Vector v (3-tuple) rotated by the unit xyzw quaternion q: v + 2w(u×v) + 2u×(u×v)."""
    x, y, z, w = q
    vx, vy, vz = v
    cx, cy, cz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (vx + w * cx + y * cz - z * cy, vy + w * cy + z * cx - x * cz, vz + w * cz + x * cy - y * cx)


def command_pose(chain, position, quaternion_xyzw):
    """:func:`world_pose` for one input given as position + unit quaternion, as position +
    quaternion, in plain Python floats: the node's per-message path (about 2 µs here, against
    about 45 µs through scipy ``Rotation`` and 500 µs through the checked 4×4 conversions of
    ``pipelines.geometry``; under the GIL every µs of the callback is shared by all tools).

    position (3,) m; quaternion_xyzw (4,) unit (as :func:`check_input` returns it). Returns
    (position 3-tuple in AMBF units, quaternion xyzw 4-tuple with w >= 0), equal to
    ``geometry.transform_to_pose(world_pose(chain, T_in))``.
    """
    q_left, q_post, t_post, L, l = chain.fast
    q_in = tuple(quaternion_xyzw)
    rx, ry, rz = _qrotate(q_in, t_post)
    px, py, pz = rx + position[0], ry + position[1], rz + position[2]
    p_world = tuple(m[0] * px + m[1] * py + m[2] * pz + c for m, c in zip(L, l))
    q = _qmul(_qmul(q_left, q_in), q_post)
    if q[3] < 0 or (q[3] == 0 and next((c for c in q if c != 0), 0) < 0):
        q = (-q[0], -q[1], -q[2], -q[3])
    return p_world, q


@dataclass(frozen=True)
class InputCheck:
    """Verdict on one incoming pose: ``reason`` None (accepted) or one of REJECT_REASONS, a
    human ``detail``, and when accepted the ``position`` 3-tuple and normalised
    ``quaternion_xyzw`` (4,); ``T`` is the same as a 4×4 transform."""

    reason: object
    detail: str = ""
    position: tuple = None
    quaternion_xyzw: tuple = None

    @property
    def accepted(self):
        return self.reason is None

    @property
    def T(self):
        return None if self.reason is not None else geometry.pose_to_transform(self.position, self.quaternion_xyzw)


def check_input(position, quaternion_xyzw, stamp=None, last_stamp=None, tol=geometry.QUATERNION_TOL,
                now=None, future_margin=None):
    """Decide whether a tracker pose may drive an object.

    position (3,) metres; quaternion_xyzw (4,); stamp: header stamp in integer nanoseconds (so
    comparisons are exact; None for an unstamped ``geometry_msgs/Pose``); last_stamp: stamp of the
    last accepted pose, same unit (None if none); now, future_margin: the node's clock and the
    allowed lead of a stamp over it, integer ns (None: no future check).
    Checked in order: ``hidden`` (stamp exactly 0: the Atracsys bridge's "tool not visible"),
    ``nan`` (any NaN/inf in position or quaternion), ``non_unit`` (| ‖q‖ − 1 | > tol, as
    ``geometry.check_quaternion``; within tol q is normalised), ``future`` (stamp > now +
    future_margin: a clock jump or garbage; the caller must not take it as the last accepted
    stamp, or every later correct pose would be out of order), ``out_of_order`` (stamp <=
    last_stamp). Returns an :class:`InputCheck`.
    """
    if stamp is not None and stamp == 0:
        return InputCheck("hidden", "header.stamp is 0 (tool not visible)")
    p = tuple(float(v) for v in position)
    q = tuple(float(v) for v in quaternion_xyzw)
    if len(p) != 3 or len(q) != 4:
        raise GeometryError(f"check_input: expected position (3,) and quaternion (4,), got {len(p)} and {len(q)}")
    if not all(map(math.isfinite, p + q)):
        return InputCheck("nan", "position or orientation holds NaN/inf")
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if abs(n - 1.0) > tol:
        return InputCheck("non_unit", f"quaternion_xyzw: not a unit quaternion (norm {n:.6g}, tolerance {tol:g})")
    if stamp is not None and now is not None and future_margin is not None and stamp > now + future_margin:
        return InputCheck("future", f"stamp {stamp * 1e-9:.9f} s is {(stamp - now) * 1e-9:.3g} s ahead of the node's "
                                    f"clock (margin {future_margin * 1e-9:g} s)")
    if stamp is not None and last_stamp is not None and stamp <= last_stamp:
        return InputCheck("out_of_order", f"stamp {stamp * 1e-9:.9f} s <= last accepted {last_stamp * 1e-9:.9f} s")
    return InputCheck(None, "", p, (q[0] / n, q[1] / n, q[2] / n, q[3] / n))


def check_output(position, quaternion_xyzw, limit):
    """Whether a composed pose may be published: None when it may, else a one-line reason.

    position (3,) AMBF units; quaternion_xyzw (4,); limit: largest |coordinate| (AMBF units,
    :attr:`PoseChain.output_limit`). Refused: any NaN/inf (e.g. a finite 1e308 input times
    ``scale: 2``), a coordinate beyond ``limit``, or | ‖q‖ − 1 | > :data:`OUTPUT_QUATERNION_TOL`.
    Plain Python floats: about 1 µs on the per-message path.
    """
    p = tuple(position)
    q = tuple(quaternion_xyzw)
    if not all(map(math.isfinite, p + q)):
        return f"composed pose holds NaN/inf (position {p!r:.120})"
    if max(map(abs, p)) > limit:
        return f"composed position beyond {limit:g} AMBF units (position {p!r:.120})"
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if abs(n - 1.0) > OUTPUT_QUATERNION_TOL:
        return f"composed quaternion is not unit (norm {n:.9g})"
    return None
