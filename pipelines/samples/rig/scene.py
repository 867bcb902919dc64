"""The synthetic rig: cameras, tracked tools, meshes and the motion of every object over time.

Frames (metres, transforms ``T_a_b`` as in :mod:`pipelines.geometry`):

* ``world``: the table, z up, origin on the table under the phantom.
* ``tracker``: the optical tracker (fusionTrack-like camera axes: z forward, y down), about
  1.3 m from the table, looking down at it.
* ``head``: the stereo microscope's optics carrier; z along the viewing direction, the two
  cameras ``b/2`` either side of its origin along x, toed in so that their optical axes cross
  at 250 mm. ``microscope_marker`` is the tracked marker on the microscope body.
* ``left``, ``right``: the OpenCV camera frames (x right, y down, z forward).
* ``phantom``: the phantom mesh frame (origin at the centre of its base, z up, mm in the STL).
  ``phantom_marker``: its reference marker on an arm.
* ``drill``: the drill mesh frame (z along the shaft from the back of the handle to the bur);
  ``drill_marker`` the marker on the handle. The drill ``tip`` keypoint is the centre of the
  ball bur, the point a pivot in a divot turns about.
* ``Pointer``: the pointer's marker frame, which is also its mesh frame.
* ``board``: the chessboard frame of :mod:`pipelines.camera.board` (origin at the first inner
  corner, z away from a camera that reads it).

Motions are smooth analytic functions of the time ``u`` (s) since the start of a sequence, so
a pose is known exactly at any instant (field exposure, tracker sample). Nothing here is random.
"""

from dataclasses import dataclass

import numpy as np

from pipelines import geometry as g

IMAGE_SIZE = (640, 480)
#: stereo baseline (m) and the distance (m) at which the two optical axes cross
BASELINE_M = 0.025
CONVERGENCE_DISTANCE_M = 0.25
#: the phantom block (mm): footprint half sizes, edge fillet radius, grid step of the top surface
PHANTOM_HALF_MM = (30.0, 20.0)
PHANTOM_FILLET_MM = 4.0
PHANTOM_STEP_MM = 0.5
#: drill profile (mm, radius and height along the drill z): handle, nose, shank, ball bur
DRILL_HANDLE = (7.0, 95.0)          # radius, length
DRILL_NOSE_END = (3.0, 112.0)       # radius, z
DRILL_SHANK_RADIUS = 1.175          # a 2.35 mm shank
DRILL_BUR = (2.0, 150.0)            # radius, z of the centre
#: the pointer (mm): shaft radius, length from the tip to the grip, grip radius and length
POINTER_SHAFT = (1.5, 120.0)
POINTER_GRIP = (5.0, 25.0)


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _stack_rz(a):
    """Rotations about z (N, 3, 3) for angles a (N,)."""
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(a), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def _stack_rx(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(a), 3, 3))
    R[:, 0, 0], R[:, 1, 1], R[:, 1, 2], R[:, 2, 1], R[:, 2, 2] = 1.0, c, -s, s, c
    return R


def _stack_ry(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(a), 3, 3))
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1.0, -s, c
    return R


def look_at(eye, target, up=(0.0, 0.0, 1.0)):
    """Pose (4, 4) in the parent frame of a camera-axes frame (z forward, y down) at ``eye``
    looking at ``target``; ``up`` (parent frame) ends up along −y as far as possible."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    return g.make_transform(np.column_stack([x, np.cross(z, x), z]), eye)


def tilt_cone(theta, phi):
    """Rotations (N, 3, 3) tilting +z by ``theta`` about the horizontal axis at azimuth
    ``phi`` (radians, arrays): Rz(φ) Rx(θ) Rz(−φ)."""
    return _stack_rz(phi) @ _stack_rx(theta) @ _stack_rz(-phi)


def align(a, b):
    """The smallest rotation (3, 3) taking unit vector ``a`` to unit vector ``b`` (not opposite)."""
    a, b = np.asarray(a, float) / np.linalg.norm(a), np.asarray(b, float) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.eye(3)
    return g.so3_exp(axis / s * np.arctan2(s, float(a @ b)))


# --------------------------------------------------------------------------- cameras
@dataclass(frozen=True)
class Camera:
    """A camera of the microscope: name, K (3, 3) px, dist (5,) plumb_bob (OpenCV order)."""

    name: str
    K: np.ndarray
    dist: np.ndarray


LEFT = Camera("left", np.array([[1802.4, 0.0, 323.6], [0.0, 1797.9, 236.1], [0.0, 0.0, 1.0]]),
              np.array([-0.052, 0.021, 1.2e-4, -0.9e-4, 0.0]))
RIGHT = Camera("right", np.array([[1795.7, 0.0, 317.2], [0.0, 1791.3, 242.8], [0.0, 0.0, 1.0]]),
               np.array([-0.047, 0.017, -0.8e-4, 1.5e-4, 0.0]))
CAMERAS = (LEFT, RIGHT)


def field_camera_matrix(K, parity):
    """Intrinsics of one field of an interlaced frame, as an image of H/2 rows: field row j is
    frame row 2j + parity (parity 0: the top field, even rows; 1: the bottom field, odd rows).
    Row v = fy·y + cy of the frame is row (v − parity)/2 of the field, so fy and cy halve
    (cy after subtracting the parity); a field pixel spans two frame rows (field integration)."""
    Kf = np.array(K, dtype=np.float64)
    Kf[1, 1] = K[1, 1] / 2.0
    Kf[1, 2] = (K[1, 2] - parity) / 2.0
    return Kf


HALF_CONVERGENCE = np.arctan2(BASELINE_M / 2, CONVERGENCE_DISTANCE_M)
#: the cameras in the head frame; the right one carries a small assembly error (0.12°, 0.25°, 0.1 mm)
T_HEAD_LEFT = g.make_transform(rot_y(HALF_CONVERGENCE), [-BASELINE_M / 2, 0.0, 0.0])
T_HEAD_RIGHT = g.make_transform(rot_y(-HALF_CONVERGENCE) @ rot_x(np.deg2rad(0.12)) @ rot_z(np.deg2rad(0.25)),
                                [BASELINE_M / 2, 1.0e-4, 0.0])
T_LEFT_RIGHT = g.invert_transform(T_HEAD_LEFT) @ T_HEAD_RIGHT
#: the tracked marker on the microscope body, 140 mm up the body and off to one side
T_HEAD_MSCOPEMARKER = g.make_transform(g.so3_exp([0.9, -0.5, 0.35]), [0.045, -0.085, -0.14])
X_MSCOPEMARKER_LEFT = g.invert_transform(T_HEAD_MSCOPEMARKER) @ T_HEAD_LEFT


def head_orbit(target, distance, ax, ay, roll):
    """Head poses T_world_head (N, 4, 4) looking at ``target`` (3,) or (N, 3) from ``distance`` (N,) m:
    straight down, then tilted about the head x by ``ax``, about y by ``ay`` and rolled about
    the viewing axis by ``roll`` (N,) radians. The head origin stays on the viewing axis."""
    R0 = np.diag([1.0, -1.0, -1.0])
    R = R0 @ _stack_rx(ax) @ _stack_ry(ay) @ _stack_rz(roll)
    T = np.zeros((len(distance), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = np.asarray(target).reshape(-1, 3) - distance[:, None] * R[:, :, 2]
    T[:, 3, 3] = 1.0
    return T


# --------------------------------------------------------------------------- static placement
T_WORLD_TRACKER = look_at([0.15, -1.05, 0.80], [0.0, 0.0, 0.05])
T_TRACKER_WORLD = g.invert_transform(T_WORLD_TRACKER)
T_WORLD_PHANTOM = g.make_transform(rot_z(np.deg2rad(10.0)), [0.002, -0.003, 0.0])
T_PHANTOM_PHANTOMMARKER = g.make_transform(g.so3_exp([-0.75, 0.35, 0.3]), [-0.058, -0.012, 0.032])
T_PHANTOMMARKER_PHANTOM = g.invert_transform(T_PHANTOM_PHANTOMMARKER)
#: the microscope's working pose (calibration, pivots, digitisation, drilling): 250 mm above
#: the middle of the phantom's top, tilted by a few degrees
WORKING_TARGET = (T_WORLD_PHANTOM @ [0.0, 0.0, 0.022, 1.0])[:3]
T_WORLD_HEAD_WORK = head_orbit(WORKING_TARGET, np.array([0.25]), np.array([np.deg2rad(5.0)]),
                               np.array([np.deg2rad(-4.0)]), np.array([np.deg2rad(7.0)]))[0]
#: the hand-eye board lies on a grey mat beside the phantom, printed side up (board z down)
HANDEYE_BOARD_CENTRE = np.array([0.105, 0.012, 0.001])
R_WORLD_BOARD = rot_z(np.deg2rad(-12.0)) @ np.diag([1.0, -1.0, -1.0])
#: divots of the pivot block (world frame)
POINTER_DIVOT = np.array([-0.075, 0.055, 0.012])
DRILL_DIVOT = np.array([-0.05, -0.06, 0.012])


def world_board(board):
    """T_world_board (4, 4) of the hand-eye board: its pattern centre at HANDEYE_BOARD_CENTRE."""
    x0, y0, x1, y1 = board.pattern_extent()
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    return g.make_transform(R_WORLD_BOARD, HANDEYE_BOARD_CENTRE - R_WORLD_BOARD @ centre)


# --------------------------------------------------------------------------- drill and pointer
def _profile_arc(r, zc, a0, a1, n):
    """Points (n, 2) (radius, z) on a circle of radius r centred on the axis at zc, angles a
    from the +z axis (radians)."""
    a = np.linspace(a0, a1, n)
    return np.column_stack([r * np.sin(a), zc + r * np.cos(a)])


def drill_profile_mm():
    """The drill's outline (radius, z) in mm from the back of the handle (z = 0) to the bur apex."""
    r_h, l_h = DRILL_HANDLE
    r_n, z_n = DRILL_NOSE_END
    r_b, z_b = DRILL_BUR
    a_join = np.arcsin(DRILL_SHANK_RADIUS / r_b)          # where the shank meets the ball
    arc = _profile_arc(r_b, z_b, np.pi - a_join, 0.0, 14)
    return np.vstack([[0.0, 0.0], [r_h, 0.0], [r_h, l_h], [r_n, z_n], [DRILL_SHANK_RADIUS, z_n], arc])


DRILL_TIP_MM = np.array([0.0, 0.0, DRILL_BUR[1]])
#: the marker on the handle: 32 mm out from the axis on an arm, 45 mm from the back; its z
#: points away from the handle, its x along the shaft, tilted 12° on its mount (the CAD)
_R_DRILL_MARKER = np.column_stack([[0.0, 0.0, 1.0], np.cross([0.0, -1.0, 0.0], [0.0, 0.0, 1.0]), [0.0, -1.0, 0.0]])
T_DRILL_DRILLMARKER = g.make_transform(_R_DRILL_MARKER @ rot_x(np.deg2rad(12.0)), [0.0, -0.032, 0.045])
T_DRILLMARKER_DRILL = g.invert_transform(T_DRILL_DRILLMARKER)
DRILL_TIP_MARKER = g.transform_points(T_DRILLMARKER_DRILL, DRILL_TIP_MM * 1e-3)

#: the pointer in its marker frame: the marker plate at the origin, the shaft from a hub below
#: it down to the tip
POINTER_TIP = np.array([0.0012, -0.1562, -0.0216])
POINTER_HUB = np.array([0.0, -0.018, -0.006])


def pointer_profile_mm():
    """The pointer's outline (radius, s) in mm along its axis from the tip (s = 0) to the hub."""
    length = np.linalg.norm(POINTER_HUB - POINTER_TIP) * 1e3
    r_s, l_s = POINTER_SHAFT
    r_g, _ = POINTER_GRIP
    return np.array([[0.0, 0.0], [0.45, 0.3], [r_s, 6.0], [r_s, l_s], [r_g, l_s + 3.0], [r_g, length], [0.0, length]])


def pointer_mesh_transform_mm():
    """T_Pointer_profile (4, 4), mm: places the revolved profile (axis +z, tip at 0) so that
    its tip lands on POINTER_TIP and its axis runs to POINTER_HUB."""
    axis = POINTER_HUB - POINTER_TIP
    return g.make_transform(align([0.0, 0.0, 1.0], axis), POINTER_TIP * 1e3)


# --------------------------------------------------------------------------- phantom
def phantom_relief_mm(x, y):
    """Height (mm) of the phantom's top before the edge fillet: a tilted plane with a dome, a
    ridge, a pit and a few bumps, no symmetry (so that a surface registration is well posed)."""
    h = 21.0 + 0.03 * x - 0.02 * y
    h = h + 3.2 * np.exp(-((x + 9.0) ** 2 + (y - 3.0) ** 2) / (2 * 8.0 ** 2))
    ridge = (y - 0.35 * x + 9.0) / np.hypot(1.0, 0.35)
    h = h + 1.4 * np.exp(-ridge ** 2 / (2 * 1.8 ** 2)) / (1.0 + np.exp(-(x - 2.0) / 3.0))
    h = h - 2.6 * np.exp(-((x - 13.0) ** 2 + (y + 6.0) ** 2) / (2 * 4.5 ** 2))
    for cx, cy, a, s in PHANTOM_BUMPS:
        h = h + a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s ** 2))
    return h


PHANTOM_BUMPS = ((18.0, 11.0, 1.1, 2.5), (-22.0, -12.0, 0.9, 3.0), (4.0, -14.0, 0.8, 2.0), (-3.0, 13.0, 1.0, 2.2),
                 (24.0, -3.0, -0.7, 2.5))
#: named points on the phantom's top (x, y in mm; z from the mesh)
PHANTOM_LANDMARKS_XY = (("dome", -9.0, 3.0), ("pit", 13.0, -6.0), ("bump_ne", 18.0, 11.0),
                        ("bump_sw", -22.0, -12.0), ("bump_n", -3.0, 13.0), ("bump_s", 4.0, -14.0))


@dataclass
class PhantomGrid:
    """The phantom's top surface as a height grid (mm): ``x`` (nx,), ``y`` (ny,), ``z`` (ny, nx)
    float32-exact values (what the STL holds). Cell (i, j) is split along the diagonal from
    (i, j) to (i + 1, j + 1)."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray

    def height(self, px, py):
        """Height (mm) of the triangulated top surface at points (px, py) (mm, arrays)."""
        step = self.x[1] - self.x[0]
        fx_all = (np.asarray(px) - self.x[0]) / step
        fy_all = (np.asarray(py) - self.y[0]) / step
        j = np.clip(np.floor(fx_all).astype(int), 0, len(self.x) - 2)
        i = np.clip(np.floor(fy_all).astype(int), 0, len(self.y) - 2)
        fx, fy = fx_all - j, fy_all - i
        za, zb, zc, zd = self.z[i, j], self.z[i, j + 1], self.z[i + 1, j + 1], self.z[i + 1, j]
        upper = fx >= fy                                   # triangle (a, b, c), else (a, c, d)
        return np.where(upper, za + fx * (zb - za) + fy * (zc - zb), za + fy * (zd - za) + fx * (zc - zd))


def phantom_grid():
    """The :class:`PhantomGrid` of the top surface, with the edge fillet applied."""
    hx, hy = PHANTOM_HALF_MM
    step, r = PHANTOM_STEP_MM, PHANTOM_FILLET_MM
    x = np.arange(-hx, hx + step / 2, step)
    y = np.arange(-hy, hy + step / 2, step)
    X, Y = np.meshgrid(x, y)
    d = np.minimum(hx - np.abs(X), hy - np.abs(Y))
    drop = np.where(d < r, r - np.sqrt(np.maximum(r ** 2 - (r - d) ** 2, 0.0)), 0.0)
    z = (phantom_relief_mm(X, Y) - drop).astype(np.float32).astype(np.float64)
    return PhantomGrid(x, y, z)


def phantom_mesh_mm(grid):
    """Watertight phantom mesh (V (n, 3) mm, F (m, 3), outward winding): the top grid, walls
    down to z = 0 along the grid's boundary, and a fan for the flat base."""
    ny, nx = grid.z.shape
    X, Y = np.meshgrid(grid.x, grid.y)
    top = np.column_stack([X.ravel(), Y.ravel(), grid.z.ravel()])
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = [np.column_stack([a, b, c]), np.column_stack([a, c, d])]
    # boundary ring, counter-clockwise seen from above
    ring = np.concatenate([idx[0, :-1], idx[:-1, -1], idx[-1, :0:-1], idx[:0:-1, 0]])
    n_top = len(top)
    bottom = top[ring].copy()
    bottom[:, 2] = 0.0
    k = np.arange(len(ring))
    t0, t1 = ring[k], ring[(k + 1) % len(ring)]
    b0, b1 = n_top + k, n_top + (k + 1) % len(ring)
    faces += [np.column_stack([t0, b0, b1]), np.column_stack([t0, b1, t1])]
    centre = n_top + len(ring)
    faces.append(np.column_stack([np.full(len(ring), centre), b1, b0]))
    V = np.vstack([top, bottom, [[0.0, 0.0, 0.0]]])
    return V, np.vstack(faces).astype(np.int64)


def phantom_landmarks(grid):
    """[(name, (3,) metres)] of PHANTOM_LANDMARKS_XY on the mesh surface (phantom frame)."""
    out = []
    for name, x, y in PHANTOM_LANDMARKS_XY:
        out.append((name, np.array([x, y, float(grid.height(x, y))]) * 1e-3))
    return out


# --------------------------------------------------------------------------- motions
def _poses(R, t):
    T = np.zeros((len(t), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def _sin(u, amp, period, phase=0.0):
    return amp * np.sin(2 * np.pi * np.asarray(u) / period + phase)


def handeye_head(u, board):
    """T_world_head (N, 4, 4) of the hand-eye sweep at times u (s): the microscope turns about a
    point that wanders ±10 mm × ±5 mm around the board centre (periods 2.3 s and 1.9 s), tilting
    by up to 20° about two axes, rolling by 8° and changing its distance by ±12 mm; angular speed
    about 10–25°/s, image motion up to about 4 px between the two fields of a frame."""
    u = np.asarray(u, float)
    x0, y0, x1, y1 = board.pattern_extent()
    centre = (world_board(board) @ [(x0 + x1) / 2, (y0 + y1) / 2, 0.0, 1.0])[:3]
    target = centre + np.column_stack([_sin(u, 0.010, 2.3), _sin(u, 0.005, 1.9, 0.8), np.zeros_like(u)])
    return head_orbit(target, 0.262 + _sin(u, 0.012, 2.9, 0.7), np.deg2rad(_sin(u, 20.0, 7.0, 0.3)),
                      np.deg2rad(_sin(u, 18.0, 6.0, 1.9)), np.deg2rad(4.0 + _sin(u, 8.0, 5.5, 0.4)))


def pivot_tool(u, tip_local, shaft_local, normal_local, divot):
    """T_world_tool (N, 4, 4) of a tool pivoting with its tip ``tip_local`` (tool frame, m)
    fixed in the ``divot`` (world, m): the shaft direction ``shaft_local`` (tool frame, tip →
    handle) sweeps a cone about the vertical of 15–30° half-angle, one turn per 2.6 s, with
    ±15° of spin about the shaft. The tool's ``normal_local`` faces the tracker on average."""
    u = np.asarray(u, float)
    R_up = align(shaft_local, [0.0, 0.0, 1.0])
    n = R_up @ np.asarray(normal_local, float)
    to_tracker = T_WORLD_TRACKER[:3, 3] - divot
    spin0 = np.arctan2(to_tracker[1], to_tracker[0]) - np.arctan2(n[1], n[0])
    theta = np.deg2rad(22.5 + _sin(u, 7.5, 3.1))
    phi = 2 * np.pi * u / 2.6
    R = tilt_cone(theta, phi) @ _stack_rz(spin0 + np.deg2rad(_sin(u, 15.0, 4.7))) @ R_up
    return _poses(R, divot - R @ tip_local)


def digitization_tip_mm(u):
    """Pointer tip path of the surface tracing (x, y mm in the phantom frame) at times u (s)
    since the tracing began."""
    return _sin(u, 23.0, 8.3, 0.3), _sin(u, 14.0, 5.9, 1.0)


#: the landmark touches that open the digitisation: rest on each landmark (s); a transit takes
#: TRANSIT_BASE_S + distance / TRANSIT_SPEED_MM_S and rises TRANSIT_LIFT_MM (mm) above the
#: straight line between its ends (more where the surface rises above that line); the pointer
#: starts hovering DIGITIZATION_START_MM (mm: x, y from the first landmark, height over the surface)
LANDMARK_REST_S = 0.4
TRANSIT_BASE_S = 0.3
TRANSIT_SPEED_MM_S = 80.0
TRANSIT_LIFT_MM = 8.0
DIGITIZATION_START_MM = (-10.0, 8.0, 10.0)
#: while the tip rests on a landmark the pointer turns at this fraction of its usual rate
REST_TURN_RATE = 0.3
#: phase boundaries lie 5 ms off the 10 ms tracker grid (stamps jitter by ±0.15 ms only), so
#: no sample falls on a touch-down or a lift-off
PHASE_GRID_NS = 10_000_000


@dataclass(frozen=True)
class DigitizationPlan:
    """Schedule of the digitisation sequence: landmark touches, then the surface tracing.

    names (L,) landmark names and points_mm (L, 3) their positions (phantom frame, mm, on the
    mesh); boundaries_ns (2L + 1,) int: the ends of the phases transit 0, rest 0, transit 1,
    rest 1, ..., rest L−1, transit L (ns since the sequence start); the surface tracing runs
    from the last boundary on. Transit k goes from starts_mm[k] to ends_mm[k] (mm) rising
    lifts_mm[k] (mm) above the straight line between them at its middle.
    """

    names: tuple
    points_mm: np.ndarray
    boundaries_ns: np.ndarray
    starts_mm: np.ndarray
    ends_mm: np.ndarray
    lifts_mm: np.ndarray

    @property
    def rests_ns(self):
        """(L, 2) int: touch-down and lift-off of each landmark rest (ns since the start)."""
        b = self.boundaries_ns
        return np.column_stack([b[0:-1:2], b[1::2]])

    @property
    def surface_start_ns(self):
        """When the tip touches down to trace the surface (ns since the start)."""
        return int(self.boundaries_ns[-1])


def _off_grid_ns(u_s):
    """The phase boundary (int ns) nearest after ``u_s`` (s) that lies 5 ms off the tracker grid."""
    return (int(np.floor(u_s * 1e9 / PHASE_GRID_NS)) * PHASE_GRID_NS) + PHASE_GRID_NS // 2


def _smooth_step(s):
    """Minimum-jerk step 10s³ − 15s⁴ + 6s⁵ of s in [0, 1]."""
    return s ** 3 * (10.0 - 15.0 * s + 6.0 * s ** 2)


def _transit_lift_mm(grid, a, b):
    """Lift (mm) of a transit from a to b (mm): TRANSIT_LIFT_MM plus how far the surface rises
    above the straight line a → b anywhere along it."""
    s = np.linspace(0.0, 1.0, 401)
    line = a + s[:, None] * (b - a)
    excess = grid.height(line[:, 0], line[:, 1]) - line[:, 2]
    return TRANSIT_LIFT_MM + max(0.0, float(excess.max()))


def digitization_plan(grid):
    """The :class:`DigitizationPlan`: the pointer hovers beside the first landmark, then touches
    each landmark of PHANTOM_LANDMARKS_XY in order, resting LANDMARK_REST_S on each, and lands
    where the surface tracing (:func:`digitization_tip_mm` at 0) begins."""
    names = tuple(n for n, _, _ in PHANTOM_LANDMARKS_XY)
    pts = np.array([[x, y, float(grid.height(x, y))] for _, x, y in PHANTOM_LANDMARKS_XY])
    dx, dy, dz = DIGITIZATION_START_MM
    x0, y0 = pts[0, 0] + dx, pts[0, 1] + dy
    start = np.array([x0, y0, float(grid.height(x0, y0)) + dz])
    sx, sy = digitization_tip_mm(0.0)
    trace = np.array([sx, sy, float(grid.height(sx, sy))])
    starts = np.vstack([start, pts])
    ends = np.vstack([pts, trace])
    bounds, t = [], 0
    for k in range(len(starts)):
        dist = float(np.linalg.norm(ends[k] - starts[k]))
        t = _off_grid_ns(t * 1e-9 + TRANSIT_BASE_S + dist / TRANSIT_SPEED_MM_S)
        bounds.append(t)
        if k < len(pts):
            t = t + int(round(LANDMARK_REST_S * 1e9))
            bounds.append(t)
    lifts = np.array([_transit_lift_mm(grid, a, b) for a, b in zip(starts, ends)])
    return DigitizationPlan(names, pts, np.array(bounds, dtype=np.int64), starts, ends, lifts)


def digitization_phase(u, plan):
    """Phase index (N,) int of times u (s since the start): 2k transit k, 2k + 1 rest on
    landmark k, 2L + 1 the surface tracing (L landmarks). A phase holds [its start, its end)."""
    return np.searchsorted(plan.boundaries_ns * 1e-9, np.asarray(u, float), side="right")


def digitization_tip_phantom_mm(u, grid, plan):
    """The true tip (N, 3) mm in the phantom frame at times u (s): on a landmark while resting,
    on the surface while tracing, and above the surface in a transit (the line between its ends
    lifted by ``lifts_mm`` · sin(π s), moving along it with a minimum-jerk profile s)."""
    u = np.asarray(u, float)
    phase = digitization_phase(u, plan)
    b = np.concatenate([[0], plan.boundaries_ns]) * 1e-9
    n_lm = len(plan.names)
    tip = np.empty((len(u), 3))
    for k in range(n_lm + 1):
        m = phase == 2 * k
        if m.any():
            s = np.clip((u[m] - b[2 * k]) / (b[2 * k + 1] - b[2 * k]), 0.0, 1.0)
            a, e = plan.starts_mm[k], plan.ends_mm[k]
            tip[m] = a + _smooth_step(s)[:, None] * (e - a)
            tip[m, 2] += plan.lifts_mm[k] * np.sin(np.pi * s)
        if k < n_lm:
            tip[phase == 2 * k + 1] = plan.points_mm[k]
    m = phase == 2 * n_lm + 1
    x, y = digitization_tip_mm(u[m] - b[-1])
    tip[m] = np.column_stack([x, y, grid.height(x, y)])
    return tip


def _turn_clock(u, plan):
    """The time (s) that drives the pointer's orientation at times u (s): u itself, running at
    REST_TURN_RATE during the landmark rests (continuous)."""
    rests = plan.rests_ns * 1e-9
    resting = np.clip(np.asarray(u, float)[:, None] - rests[:, 0], 0.0, rests[:, 1] - rests[:, 0]).sum(axis=1)
    return u - (1.0 - REST_TURN_RATE) * resting


def digitization_pointer(u, grid, plan):
    """(T_world_Pointer (N, 4, 4), tip (N, 3) m in the phantom frame) over the digitisation
    sequence (:func:`digitization_tip_phantom_mm`): the shaft tilted 16–24° from the phantom's
    vertical, its azimuth swinging ±25° and the pointer turning ±10° about it, slowly, and slower
    still while the tip rests on a landmark (1–2° over a rest: a hand holding the tip on the point)."""
    u = np.asarray(u, float)
    tip_ph = digitization_tip_phantom_mm(u, grid, plan) * 1e-3
    shaft = POINTER_HUB - POINTER_TIP
    R_up = align(shaft, [0.0, 0.0, 1.0])
    v = _turn_clock(u, plan)
    R_ph = tilt_cone(np.deg2rad(20.0 + _sin(v, 4.0, 3.7)), np.deg2rad(-100.0 + _sin(v, 25.0, 6.0))) \
        @ _stack_rz(np.deg2rad(_sin(v, 10.0, 4.1))) @ R_up
    T_ph = _poses(R_ph, tip_ph - R_ph @ POINTER_TIP)
    return T_WORLD_PHANTOM @ T_ph, tip_ph


def drilling_tip_mm(u, duration):
    """Bur centre path (x, y mm in the phantom frame) and its height over the surface (mm)."""
    u = np.asarray(u, float)
    x = -6.0 + 12.0 * u / duration + _sin(u, 4.0, 0.9)
    y = 3.0 + _sin(u, 5.0, 1.4, 0.5)
    return x, y, 1.2 + _sin(u, 2.0, 1.1, 2.0)


def drilling_drill(u, grid, duration):
    """T_world_drill (N, 4, 4) while drilling: the bur centre moves over the phantom's top at up
    to about 30 mm/s and dips up to 0.8 mm below it (the bur partly inside), the shaft tilted
    38° towards −x, turning and spinning by a few degrees."""
    x, y, h = drilling_tip_mm(u, duration)
    tip_ph = np.column_stack([x, y, grid.height(x, y) + h]) * 1e-3
    flip = rot_x(np.pi)                                   # drill −z (tip → handle) to +z
    R_ph = tilt_cone(np.deg2rad(38.0 + _sin(u, 3.0, 1.3)), np.deg2rad(200.0 + _sin(u, 8.0, 1.7))) \
        @ _stack_rz(np.deg2rad(30.0 + _sin(u, 20.0, 1.9))) @ flip
    return T_WORLD_PHANTOM @ _poses(R_ph, tip_ph - R_ph @ (DRILL_TIP_MM * 1e-3))
