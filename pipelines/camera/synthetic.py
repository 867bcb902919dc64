"""Synthetic images of a calibration board seen by a known camera (mono or stereo), for tests,
benchmarks and rendered sequences.

The board is drawn once as a texture in board coordinates (:func:`board_texture`). The board
plane maps to normalised image coordinates by the homography ``[r1 r2 t]`` of its pose
``T_cam_board``; a view without distortion is one ``cv2.warpPerspective`` of the texture. With
distortion, the ray of every (distorted) image sample is found once per camera (the distortion
model inverted with ``cv2.undistortPoints`` on a coarse grid, then a bicubic spline; error
< 1e-6 px) and cached, and each view is that ray map through the homography into the texture
(``cv2.perspectiveTransform``, ``cv2.remap``). Each pixel is the mean of ``supersample²``
samples spread evenly over its area (a box filter, symmetric, so corner positions are not
biased), then Gaussian blur (``blur_px``, σ in pixels) and Gaussian noise (``noise_sigma``,
grey levels) are added and the result is rounded to uint8. A 640×480 view takes about 40 ms
(supersample 3; the first view of a distorted camera about 0.3 s more for its ray map).
Pixel centres sit at integer coordinates (OpenCV), so a board corner lands where
``cv2.projectPoints`` puts it (:func:`project_corners`).

Everything random comes from a ``numpy.random.Generator`` the caller passes (seeded).
"""

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .. import geometry
from ..errors import CameraError


@dataclass
class BoardTexture:
    """A board drawn in its own frame: ``image`` (Ht, Wt) float32 grey levels; texture pixel
    (u, v) covers board points ``x0 + [u, u + 1) / px_per_m``, ``y0 + [v, v + 1) / px_per_m``
    (metres)."""

    image: np.ndarray
    px_per_m: float
    x0: float
    y0: float

    def to_texture(self, x, y):
        """Texture pixel coordinates (centres at integers) of board points x, y (metres)."""
        return (x - self.x0) * self.px_per_m - 0.5, (y - self.y0) * self.px_per_m - 0.5


@dataclass
class SyntheticCamera:
    """A known camera: K (3, 3), dist (OpenCV order, any length OpenCV takes), image_size
    (width, height) px, and its pose ``T_cam_ref`` in the reference frame of a rig (identity
    for a mono camera or the left camera of a stereo rig)."""

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple
    T_cam_ref: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.zeros(5) if self.dist is None else np.asarray(self.dist, dtype=np.float64).ravel()
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        self.T_cam_ref = geometry.check_transform(self.T_cam_ref, name="T_cam_ref")


@dataclass
class StereoRig:
    """Two known cameras; ``right.T_cam_ref`` is ``T_right_left`` (p_right = T_right_left p_left),
    the (R, T) that ``cv2.stereoCalibrate`` estimates. ``baseline``: distance between the optical
    centres (metres)."""

    left: SyntheticCamera
    right: SyntheticCamera

    @property
    def T_right_left(self):
        return self.right.T_cam_ref

    @property
    def baseline(self):
        return float(np.linalg.norm(self.right.T_cam_ref[:3, 3]))

    @property
    def cameras(self):
        return [self.left, self.right]


def stereo_rig(K_left, dist_left=None, baseline=0.025, image_size=(640, 480), K_right=None, dist_right=None,
               convergence_deg=0.0):
    """A stereo rig: the right camera sits ``baseline`` metres along the left camera's +x axis,
    toed in by ``convergence_deg`` about its y axis (a surgical microscope converges its two
    optical paths by a few degrees). ``K_right``/``dist_right`` default to the left ones.
    Returns a :class:`StereoRig`."""
    if not (np.isfinite(baseline) and baseline > 0):
        raise CameraError(f"stereo_rig: baseline must be positive metres, got {baseline}")
    a = np.deg2rad(convergence_deg)
    R_left_right = np.array([[np.cos(a), 0.0, -np.sin(a)], [0.0, 1.0, 0.0], [np.sin(a), 0.0, np.cos(a)]])
    T_left_right = geometry.make_transform(R_left_right, [baseline, 0.0, 0.0])
    left = SyntheticCamera(K_left, dist_left, image_size)
    right = SyntheticCamera(K_left if K_right is None else K_right, dist_left if dist_right is None else dist_right,
                            image_size, geometry.invert_transform(T_left_right))
    return StereoRig(left, right)


def board_texture(board, px_per_square=64, margin_squares=1.0, white=230.0, black=25.0):
    """Draw ``board`` (chessboard or ChArUco) as a :class:`BoardTexture` with ``px_per_square``
    texture pixels per square and a white margin of ``margin_squares`` squares around the
    pattern (the quiet zone detectors need). ChArUco markers come from
    ``CharucoBoard.generateImage`` (1-bit borders)."""
    pps = int(px_per_square)
    margin = int(round(margin_squares * pps))
    x0, y0, x1, y1 = board.pattern_extent()
    nx, ny = int(round((x1 - x0) / board.square_size)), int(round((y1 - y0) / board.square_size))
    if board.kind == "chessboard":
        ij = np.add.outer(np.arange(ny * pps) // pps, np.arange(nx * pps) // pps)
        pattern = np.where(ij % 2 == 0, 0.0, 1.0)
        img = np.ones((ny * pps + 2 * margin, nx * pps + 2 * margin))
        img[margin:margin + ny * pps, margin:margin + nx * pps] = pattern
    else:
        size = (nx * pps + 2 * margin, ny * pps + 2 * margin)
        img = board.cv2_charuco_board().generateImage(size, marginSize=margin, borderBits=1) / 255.0
    px_per_m = pps / board.square_size
    return BoardTexture(image=(black + (white - black) * img).astype(np.float32), px_per_m=px_per_m,
                        x0=x0 - margin / px_per_m, y0=y0 - margin / px_per_m)


#: spacing (px) of the grid on which the distortion is inverted exactly before spline
#: interpolation to the sub-pixel samples (interpolation error < 1e-6 px for usual lenses)
_UNDISTORT_GRID_PX = 8


@lru_cache(maxsize=4)
def _sample_rays(K_bytes, dist_bytes, image_size, supersample):
    """Normalised undistorted coordinates (Hs, Ws, 2) float32 of the sub-pixel samples of a
    distorted camera: ``cv2.undistortPoints`` (iterated to convergence) on a grid every
    :data:`_UNDISTORT_GRID_PX` pixels, then a bicubic spline to every sample."""
    import cv2
    from scipy.interpolate import RectBivariateSpline
    K = np.frombuffer(K_bytes).reshape(3, 3)
    dist = np.frombuffer(dist_bytes)
    w, h = image_size
    step, pad = _UNDISTORT_GRID_PX, 3 * _UNDISTORT_GRID_PX
    gu = np.arange(-pad, w + pad + 1, step, dtype=np.float64)
    gv = np.arange(-pad, h + pad + 1, step, dtype=np.float64)
    grid = np.stack(np.meshgrid(gu, gv), axis=-1).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(grid, K, dist, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15))
    xy = xy.reshape(len(gv), len(gu), 2)
    u = (np.arange(w * supersample) + 0.5) / supersample - 0.5
    v = (np.arange(h * supersample) + 0.5) / supersample - 0.5
    return np.stack([RectBivariateSpline(gv, gu, xy[..., c])(v, u) for c in range(2)], axis=-1).astype(np.float32)


def _check_camera(K, dist, image_size):
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CameraError(f"K must be a finite 3×3 intrinsic matrix with fx, fy > 0, got {K.tolist()}")
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    if dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
        raise CameraError(f"dist must hold 4, 5, 8, 12 or 14 finite coefficients, got {dist.size}")
    w, h = (int(image_size[0]), int(image_size[1]))
    if w < 16 or h < 16:
        raise CameraError(f"image_size must be (width, height) ≥ 16 px, got {image_size}")
    return K, dist, (w, h)


def render_board_view(board, K, dist, T_cam_board, image_size, blur_px=0.0, noise_sigma=0.0, rng=None,
                      occlusion=None, supersample=3, background=120.0, occluder=90.0, texture=None):
    """Render the board seen by a known camera (method in the module docstring).

    board: :class:`Board`. K (3, 3) px; dist: OpenCV distortion coefficients or None;
    T_cam_board (4, 4): board pose in the camera (metres, OpenCV camera frame); image_size:
    (width, height). blur_px: Gaussian σ (px) applied after sampling; noise_sigma: σ of
    additive Gaussian noise (grey levels; needs ``rng``). occlusion: None or (u0, v0, u1, v1)
    fractions of the pattern's width/height whose rectangle is painted ``occluder`` grey, as if
    an instrument hid it. texture: a :class:`BoardTexture` to reuse (drawn from ``board`` when
    None). Returns a uint8 (H, W) image.
    """
    import cv2
    K, dist, (w, h) = _check_camera(K, dist, image_size)
    T = geometry.check_transform(T_cam_board, name="T_cam_board")
    if noise_sigma > 0 and rng is None:
        raise CameraError("render_board_view: noise_sigma > 0 needs a seeded rng (numpy Generator)")
    s = int(supersample)
    tex = board_texture(board) if texture is None else texture
    image = tex.image
    if occlusion is not None:
        fx0, fy0, fx1, fy1 = (float(v) for v in occlusion)
        if not (0 <= fx0 < fx1 <= 1 and 0 <= fy0 < fy1 <= 1):
            raise CameraError(f"occlusion must be fractions (u0, v0, u1, v1) with 0 ≤ u0 < u1 ≤ 1, got {occlusion}")
        x0, y0, x1, y1 = board.pattern_extent()
        ua, va = tex.to_texture(x0 + fx0 * (x1 - x0), y0 + fy0 * (y1 - y0))
        ub, vb = tex.to_texture(x0 + fx1 * (x1 - x0), y0 + fy1 * (y1 - y0))
        image = image.copy()
        image[int(round(va + 0.5)):int(round(vb + 0.5)), int(round(ua + 0.5)):int(round(ub + 0.5))] = occluder
    # board (x, y, 1) → normalised image point: [r1 r2 t]; texture pixel → board: affine A⁻¹
    tw, th = tex.image.shape[1] / tex.px_per_m, tex.image.shape[0] / tex.px_per_m
    outline = np.array([[tex.x0, tex.y0, 0], [tex.x0 + tw, tex.y0, 0], [tex.x0, tex.y0 + th, 0],
                        [tex.x0 + tw, tex.y0 + th, 0]])
    if np.any(geometry.transform_points(T, outline)[:, 2] <= 1e-9):
        raise CameraError("render_board_view: the board (with its margin) reaches behind the camera")
    A = np.array([[tex.px_per_m, 0, -tex.x0 * tex.px_per_m - 0.5], [0, tex.px_per_m, -tex.y0 * tex.px_per_m - 0.5],
                  [0, 0, 1]])
    H_tex_norm = A @ np.linalg.inv(np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]]))
    size_fine = (w * s, h * s)
    border = dict(borderMode=cv2.BORDER_CONSTANT, borderValue=float(background))
    if np.any(dist != 0):
        rays = _sample_rays(K.tobytes(), dist.tobytes(), (w, h), s)
        maps = cv2.perspectiveTransform(rays.reshape(-1, 1, 2), H_tex_norm).reshape(h * s, w * s, 2)
        fine = cv2.remap(image, maps, None, cv2.INTER_LINEAR, **border)
    else:
        # sample j of the fine grid is output pixel (j + 0.5)/s − 0.5
        S = np.array([[1 / s, 0, 0.5 / s - 0.5], [0, 1 / s, 0.5 / s - 0.5], [0, 0, 1]])
        M = H_tex_norm @ np.linalg.inv(K) @ S
        fine = cv2.warpPerspective(image, M, size_fine, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, **border)
    img = cv2.resize(fine, (w, h), interpolation=cv2.INTER_AREA) if s > 1 else fine
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(blur_px))
    if noise_sigma > 0:
        img = img + rng.normal(0.0, float(noise_sigma), img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_stereo_view(board, rig, T_left_board, rng=None, **kwargs):
    """Render one stereo pair of ``board`` at pose ``T_left_board`` (board in the left camera)
    with :func:`render_board_view` (same keyword arguments). Returns (left, right) uint8 images."""
    left, right = render_views(board, rig, [geometry.check_transform(T_left_board, name="T_left_board")], rng=rng,
                               **kwargs)
    return left[0], right[0]


def _camera_list(cameras):
    if isinstance(cameras, StereoRig):
        return cameras.cameras
    return [cameras] if isinstance(cameras, SyntheticCamera) else list(cameras)


def project_corners(board, camera, T_ref_board):
    """True image positions (n_corners, 2) px of the board's inner corners in ``camera``
    (a :class:`SyntheticCamera`) for the board pose ``T_ref_board`` in the rig frame."""
    import cv2
    T = camera.T_cam_ref @ geometry.check_transform(T_ref_board, name="T_ref_board")
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    pts, _ = cv2.projectPoints(board.object_points(), rvec, T[:3, 3], camera.K, camera.dist)
    return pts.reshape(-1, 2)


def random_board_poses(board, cameras, n, rng, distance=(0.25, 0.45), max_tilt_deg=45.0, max_roll_deg=30.0,
                       margin_px=12.0, centre_range=(0.2, 0.8), min_tilt_deg=0.0, max_tries=5000):
    """``n`` varied board poses ``T_ref_board`` (n, 4, 4) that every camera sees whole.

    cameras: :class:`SyntheticCamera` list (a :class:`StereoRig`'s ``cameras``, or one camera).
    The board centre is put at a depth drawn uniformly from ``distance`` (metres) on the ray of
    a pixel drawn uniformly from ``centre_range`` (fractions of the reference camera's width and
    height; spread the boards over the image to pin down distortion and principal point); the
    board faces the camera, tilted by an angle drawn uniformly from [``min_tilt_deg``,
    ``max_tilt_deg``] about a random in-plane axis and rolled by up to ``max_roll_deg``. Poses whose
    inner corners, or the pattern outline grown by half a square (the quiet zone a chessboard
    detector needs), fall within ``margin_px`` of an image border or behind a camera are drawn
    again.
    Raises CameraError when fewer than ``n`` poses are found in ``max_tries`` draws.
    """
    import cv2
    cameras = _camera_list(cameras)
    x0, y0, x1, y1 = board.pattern_extent()
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    s = 0.5 * board.square_size
    outline = np.array([[x0 - s, y0 - s, 0], [x1 + s, y0 - s, 0], [x1 + s, y1 + s, 0], [x0 - s, y1 + s, 0]])
    obj = np.vstack([board.object_points(), outline])
    ref = cameras[0]
    w, h = ref.image_size
    poses = []
    for _ in range(int(max_tries)):
        if len(poses) == n:
            break
        d = rng.uniform(*distance)
        pix = np.array([rng.uniform(*centre_range) * w, rng.uniform(*centre_range) * h, 1.0])
        ray = np.linalg.solve(ref.K, pix)
        c = geometry.invert_transform(ref.T_cam_ref) @ np.append(d * ray / ray[2], 1.0)
        axis = np.array([*rng.normal(size=2), 0.0])
        tilt = np.deg2rad(rng.uniform(min_tilt_deg, max_tilt_deg)) * axis / np.linalg.norm(axis)
        roll = np.array([0.0, 0.0, np.deg2rad(rng.uniform(-max_roll_deg, max_roll_deg))])
        R = geometry.so3_exp(tilt) @ geometry.so3_exp(roll)
        T = geometry.make_transform(R, c[:3] - R @ centre)
        ok = True
        for cam in cameras:
            Tc = cam.T_cam_ref @ T
            if np.any(geometry.transform_points(Tc, obj)[:, 2] <= 0):
                ok = False
                break
            pts, _ = cv2.projectPoints(obj, cv2.Rodrigues(Tc[:3, :3])[0], Tc[:3, 3], cam.K, cam.dist)
            pts = pts.reshape(-1, 2)
            cw, ch = cam.image_size
            if (pts.min() < margin_px or pts[:, 0].max() > cw - 1 - margin_px or pts[:, 1].max() > ch - 1 - margin_px):
                ok = False
                break
        if ok:
            poses.append(T)
    if len(poses) < n:
        raise CameraError(f"random_board_poses: only {len(poses)} of {n} poses keep the board in view "
                          f"after {max_tries} draws (distance {distance} m): move the board further away")
    return np.array(poses)


def render_views(board, cameras, poses, rng=None, texture=None, **kwargs):
    """Render every board pose ``T_ref_board`` of ``poses`` (n, 4, 4) in every camera.

    cameras: a :class:`StereoRig`, one :class:`SyntheticCamera` or a list of them; keyword
    arguments go to :func:`render_board_view` (blur_px, noise_sigma, occlusion, …). The
    texture is drawn once. Returns one list of n uint8 images per camera (camera-major).
    """
    cams = _camera_list(cameras)
    tex = board_texture(board) if texture is None else texture
    out = [[] for _ in cams]
    for T in np.asarray(poses).reshape(-1, 4, 4):
        for images, cam in zip(out, cams):
            images.append(render_board_view(board, cam.K, cam.dist, cam.T_cam_ref @ T, cam.image_size, rng=rng,
                                            texture=tex, **kwargs))
    return out


# --------------------------------------------------------------------------- a narrow-field microscope
#: image size (px) of the narrow-field stereo microscope of :func:`narrow_field_microscope`
MICROSCOPE_IMAGE_SIZE = (1280, 1024)
#: its two cameras: K (fx ≈ 2400 px: a 30° field across 1280 px) and plumb_bob distortion with k3 = 0
MICROSCOPE_K = (np.array([[2400.0, 0.0, 647.3], [0.0, 2398.5, 506.9], [0.0, 0.0, 1.0]]),
                np.array([[2395.0, 0.0, 635.8], [0.0, 2393.0, 518.4], [0.0, 0.0, 1.0]]))
MICROSCOPE_DIST = (np.array([-0.06, 0.03, 2e-4, -1e-4, 0.0]), np.array([-0.05, 0.02, -1e-4, 2e-4, 0.0]))
#: baseline (m) and convergence (degrees: the optical axes cross at about 250 mm)
MICROSCOPE_BASELINE = 0.0245
MICROSCOPE_CONVERGENCE_DEG = 5.6


@dataclass
class SyntheticStereoViews:
    """Rendered stereo views of a board: the rig (ground truth), the board, the board poses
    ``T_left_board`` (n, 4, 4) and the left and right uint8 images (n each)."""

    rig: StereoRig
    board: object
    poses: np.ndarray
    left: list
    right: list


def narrow_field_microscope(seed=0, n_views=15, blur_px=1.2, noise_sigma=2.0, supersample=2, board=None):
    """Rendered calibration views of a narrow-field stereo microscope (a fixed, seeded case for
    tests and benchmarks).

    Rig: :data:`MICROSCOPE_K`, :data:`MICROSCOPE_DIST` (true k3 = 0), 1280×1024 px,
    baseline 24.5 mm, axes converging by 5.6°. Board: a 9×6 inner-corner chessboard of 5 mm
    squares (40 × 25 mm of corners, about a third of the 133 × 107 mm field at 250 mm) unless
    ``board`` is given. ``n_views`` poses from :func:`random_board_poses` (depth 220–280 mm,
    tilt 15–45°, centre within the middle 40 % of the image) drawn with
    ``numpy.random.default_rng(seed)``, rendered with ``blur_px`` (σ px), ``noise_sigma``
    (grey levels) and ``supersample``. About 2 s for 15 pairs. Returns :class:`SyntheticStereoViews`.
    """
    from .board import Board
    rig = stereo_rig(MICROSCOPE_K[0], MICROSCOPE_DIST[0], baseline=MICROSCOPE_BASELINE, image_size=MICROSCOPE_IMAGE_SIZE,
                     K_right=MICROSCOPE_K[1], dist_right=MICROSCOPE_DIST[1], convergence_deg=MICROSCOPE_CONVERGENCE_DEG)
    board = Board("chessboard", 9, 6, 0.005) if board is None else board
    rng = np.random.default_rng(seed)
    poses = random_board_poses(board, rig, n_views, rng, distance=(0.22, 0.28), min_tilt_deg=15.0, max_tilt_deg=45.0,
                               centre_range=(0.3, 0.7))
    left, right = render_views(board, rig, poses, rng=rng, blur_px=blur_px, noise_sigma=noise_sigma,
                               supersample=supersample)
    return SyntheticStereoViews(rig=rig, board=board, poses=poses, left=left, right=right)


def stereo_calibration_errors(result, rig):
    """Figures of a stereo calibration against the rig it was made from.

    result: a :class:`pipelines.camera.calibrate.StereoCalibrationResult`; rig: the
    :class:`StereoRig`. Returns a dict: ``baseline_error_pct``, ``rotation_error_deg`` (of
    R_right_left), ``rectified_dy_mean_px``, and per camera (``left``, ``right``):
    ``fx_error_pct``, ``fy_error_pct``, ``pp_error_px`` (cx, cy), ``pp_sigma_px`` (σ cx, σ cy of
    the mono calibration), ``k_coefficients``, ``dist`` (the coefficients), ``k3``.
    """
    st = result.stereo
    dR = np.asarray(st.R) @ rig.T_right_left[:3, :3].T
    out = {"baseline_error_pct": 100.0 * (st.baseline / rig.baseline - 1.0),
           "rotation_error_deg": float(np.degrees(geometry.rotation_angle(dR))),
           "rectified_dy_mean_px": float(np.mean(st.rectified_dy_px))}
    for side, mono, cam, truth in (("left", result.left, st.left, rig.left), ("right", result.right, st.right, rig.right)):
        K, Kt = cam.K, truth.K
        out[side] = {"fx_error_pct": 100.0 * (K[0, 0] / Kt[0, 0] - 1.0), "fy_error_pct": 100.0 * (K[1, 1] / Kt[1, 1] - 1.0),
                     "pp_error_px": (float(K[0, 2] - Kt[0, 2]), float(K[1, 2] - Kt[1, 2])),
                     "pp_sigma_px": tuple(float(v) for v in mono.principal_point_sigma),
                     "k_coefficients": mono.k_coefficients, "dist": np.asarray(cam.dist).tolist(),
                     "k3": float(cam.dist[4]) if cam.dist.size > 4 else 0.0}
    return out
