"""Images of the synthetic session: the fields of an interlaced stereo microscope camera.

Each frame is woven from two fields: the top field (even rows) exposed at the frame time and
the bottom field (odd rows) 1/60 s later. A field is rendered as an image of its own rows
(:func:`scene.field_camera_matrix`: fy and cy halve), so each field pixel integrates two frame
rows, as a field-integration CCD does, and nothing is rendered twice.

* Board scenes (calibration, hand-eye) are drawn by
  :func:`pipelines.camera.synthetic.render_board_view` (exact corners, distortion, 3×3
  supersampling, blur) on a uniform grey mat.
* The drilling scene is rendered by pyrender (OSMesa) with a point light in the microscope
  head and a side light: the phantom with a bone-like texture, the drill in steel, a green
  drape under them. pyrender draws an undistorted pinhole image that covers the distorted
  field (``PINHOLE_OVERSAMPLE`` pinhole pixels per image pixel); every field pixel centre is
  then looked up through the lens model (the ray map of ``pipelines.camera.synthetic``,
  ``cv2.undistortPoints`` inverted exactly) with ``cv2.remap``. pyrender's intrinsics get
  ``c + 0.5`` (it counts pixels from their corner, OpenCV from their centre; STACK.md).
* Every frame then gets the lens's vignetting (gain 1 − 0.18 ρ², ρ = distance to the
  principal point over the half diagonal) and Gaussian luminance noise of σ = 1 grey level (the
  same value in B, G and R), and is rounded to 8 bits. Board frames stay neutral grey
  (B = G = R): a white-balanced camera looking at a black-and-white board.

Randomness comes only from the numpy Generators passed in (seeded per frame and camera).
"""

import os

import numpy as np

from pipelines.camera.synthetic import _sample_rays, render_board_view

from .scene import IMAGE_SIZE, field_camera_matrix

NOISE_SIGMA = 1.0
VIGNETTING = 0.18
BOARD_BLUR_PX = 0.5
BOARD_BACKGROUND = 118.0
PINHOLE_OVERSAMPLE = 1.25


def field_rays(camera, parity):
    """Normalised undistorted coordinates (H/2, W, 2) float32 of the pixel centres of one field."""
    Kf = field_camera_matrix(camera.K, parity)
    w, h = IMAGE_SIZE
    return _sample_rays(np.ascontiguousarray(Kf).tobytes(), np.ascontiguousarray(camera.dist, float).tobytes(),
                        (w, h // 2), 1)[..., :2]


def board_field(board, texture, camera, parity, T_cam_board):
    """One field (H/2, W) float32 of the board at pose T_cam_board (m), grey levels."""
    w, h = IMAGE_SIZE
    img = render_board_view(board, field_camera_matrix(camera.K, parity), camera.dist, T_cam_board, (w, h // 2),
                            blur_px=BOARD_BLUR_PX, supersample=3, background=BOARD_BACKGROUND, texture=texture)
    return img.astype(np.float32)


def weave(top, bottom):
    """A frame (H, W[, C]) from its top field (even rows) and bottom field (odd rows)."""
    out = np.empty((top.shape[0] + bottom.shape[0],) + top.shape[1:], dtype=top.dtype)
    out[0::2], out[1::2] = top, bottom
    return out


def vignetting_gain(camera):
    """Gain (H, W) float32 of the lens's vignetting, 1 at the principal point."""
    w, h = IMAGE_SIZE
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rho2 = ((u - camera.K[0, 2]) ** 2 + (v - camera.K[1, 2]) ** 2) / (0.25 * (w * w + h * h))
    return (1.0 - VIGNETTING * rho2).astype(np.float32)


def finish(frame, gain, rng):
    """uint8 BGR (H, W, 3) from a frame (H, W) grey or (H, W, 3) BGR float: vignetting, then
    luminance noise (σ = NOISE_SIGMA grey levels, one value for the three channels), rounding."""
    noise = rng.normal(0.0, NOISE_SIGMA, frame.shape[:2]).astype(np.float32)
    if frame.ndim == 2:
        grey = np.clip(np.rint(frame * gain + noise), 0, 255).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)
    return np.clip(np.rint(frame * gain[:, :, None] + noise[:, :, None]), 0, 255).astype(np.uint8)


def encode_png(img):
    """PNG bytes of a uint8 image: zlib level 3 with the Sub filter, deterministic. For these noisy
    640×480 frames about 13 ms and 190 kB (grey board frames) to 390 kB (drilling), within 3 % of
    the smallest zlib level 6 with adaptive filters gives at 4–8 times the time."""
    import cv2
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3, cv2.IMWRITE_PNG_FILTER,
                                         cv2.IMWRITE_PNG_FILTER_SUB])
    if not ok:
        raise RuntimeError("cv2.imencode could not write a PNG")
    return buf.tobytes()


# --------------------------------------------------------------------------- textures
def _fbm(rng, shape, cells, octaves=5, gain=0.55):
    """Fractal value noise (H, W) float32 in about [−1, 1]: ``octaves`` layers of uniform
    random lattices (``cells`` across at the coarsest, doubling) resized bicubically."""
    import cv2
    h, w = shape
    out = np.zeros(shape, np.float32)
    amp, total = 1.0, 0.0
    for k in range(octaves):
        n = cells * 2 ** k
        lattice = rng.uniform(-1.0, 1.0, (max(2, int(n * h / w)), n)).astype(np.float32)
        out += amp * cv2.resize(lattice, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= gain
    return out / total


def bone_texture(rng, shape=(704, 1024)):
    """RGB uint8 texture of a bone-like surface: ivory, mottled, with fine grain, small darker
    pores and a few reddish patches."""
    base = np.array([0.86, 0.80, 0.66], np.float32)
    mottle = 1.0 + 0.18 * _fbm(rng, shape, 5) + 0.06 * _fbm(rng, shape, 220, octaves=1)
    pores = np.clip((_fbm(rng, shape, 140, octaves=2) - 0.42) * 5.0, 0.0, 1.0)
    red = np.clip((_fbm(rng, shape, 4, octaves=3) - 0.2) * 2.0, 0.0, 1.0)
    img = base * mottle[..., None] * (1.0 - 0.3 * pores[..., None])
    img = img * (1.0 - 0.22 * red[..., None] * np.array([0.0, 0.6, 0.8], np.float32))
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)


def drape_texture(rng, shape=(1024, 1024)):
    """RGB uint8 texture of a dark green surgical drape with soft folds and a fine weave."""
    h, w = shape
    base = np.array([0.10, 0.30, 0.22], np.float32)
    folds = 1.0 + 0.35 * _fbm(rng, shape, 3, octaves=3)
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    weave_pattern = 1.0 + 0.08 * np.sin(u * 1.9) * np.sin(v * 1.9) + 0.06 * _fbm(rng, shape, 128, octaves=1)
    img = base * (folds * weave_pattern)[..., None]
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- pyrender scene
class DrillingRenderer:
    """pyrender (OSMesa) scene of the drilling sequence, rendered one field at a time.

    phantom: (top V (n, 3) mm, top F, wall V, wall F) of the phantom's visible surfaces;
    drill_parts: [(trimesh in mm, material name)]; textures: bone and drape (RGB uint8);
    cameras: the :class:`scene.Camera` pair. Object poses are given per render in the OpenCV
    frame of the camera being rendered (the pyrender camera node sits at diag(1, −1, −1, 1)).
    """

    MATERIALS = {"handle": ([0.22, 0.24, 0.27], 0.3, 0.45), "steel": ([0.78, 0.78, 0.80], 0.75, 0.28),
                 "bur": ([0.86, 0.76, 0.50], 0.8, 0.4)}

    def __init__(self, phantom_parts, drill_parts, bone_tex, drape_tex, cameras, drape_half_m=0.2):
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        import pyrender
        from OpenGL import platform
        if type(platform.PLATFORM).__name__ not in ("OSMesaPlatform", "EGLPlatform"):
            raise RuntimeError(f"PyOpenGL was imported with the {type(platform.PLATFORM).__name__} (needs a display); "
                               "set PYOPENGL_PLATFORM=osmesa before anything imports OpenGL or pyrender")

        from pipelines.render.backends import _stable_program_cache
        self._pyrender = pyrender
        scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 1.0], ambient_light=[0.06, 0.06, 0.06])
        bone = pyrender.MetallicRoughnessMaterial(
            baseColorTexture=pyrender.Texture(source=bone_tex, source_channels="RGB"), metallicFactor=0.0,
            roughnessFactor=0.75)
        prims = [self._primitive(V, F, N, uv, bone) for V, F, N, uv in phantom_parts]
        self.phantom = scene.add(pyrender.Mesh(prims), pose=np.eye(4))
        prims = []
        for tm, name in drill_parts:
            colour, metal, rough = self.MATERIALS[name]
            mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=colour + [1.0], metallicFactor=metal,
                                                     roughnessFactor=rough)
            prims.append(self._primitive(tm.vertices * 1e-3, tm.faces, tm.vertex_normals, None, mat))
        self.drill = scene.add(pyrender.Mesh(prims), pose=np.eye(4))
        s = drape_half_m
        V = np.array([[-s, -s, -3e-4], [s, -s, -3e-4], [s, s, -3e-4], [-s, s, -3e-4]])
        drape = pyrender.MetallicRoughnessMaterial(
            baseColorTexture=pyrender.Texture(source=drape_tex, source_channels="RGB"), metallicFactor=0.0,
            roughnessFactor=0.9)
        self.drape = scene.add(pyrender.Mesh([self._primitive(
            V, np.array([[0, 1, 2], [0, 2, 3]]), np.tile([0.0, 0.0, 1.0], (4, 1)),
            np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]), drape)]), pose=np.eye(4))
        self.lamp = scene.add(pyrender.PointLight(color=[1.0, 0.97, 0.92], intensity=0.08), pose=np.eye(4))
        self.side = scene.add(pyrender.DirectionalLight(color=[1.0, 1.0, 1.0], intensity=1.6), pose=np.eye(4))
        self.camera = pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=0.02, zfar=2.0)
        scene.add(self.camera, pose=np.diag([1.0, -1.0, -1.0, 1.0]))
        self.scene = scene
        self.views = {}
        for cam in cameras:
            for parity in (0, 1):
                self.views[cam.name, parity] = self._view(cam, parity)
        # one viewport for every view (each view's pinhole fits in its top-left corner): a
        # viewport that changes size makes pyrender rebuild its framebuffers
        width = max(v["size"][0] for v in self.views.values())
        height = max(v["size"][1] for v in self.views.values())
        self.renderer = pyrender.OffscreenRenderer(width, height)
        inner = getattr(self.renderer, "_renderer", None)
        if inner is not None and hasattr(inner, "_program_cache"):
            inner._program_cache = _stable_program_cache(inner._program_cache)

    def _primitive(self, V, F, N, uv, material):
        return self._pyrender.Primitive(positions=np.asarray(V, np.float32), normals=np.asarray(N, np.float32),
                                        indices=np.asarray(F, np.uint32),
                                        texcoord_0=None if uv is None else np.asarray(uv, np.float32),
                                        material=material)

    @staticmethod
    def _view(cam, parity, margin=3.0):
        """Pinhole intrinsics covering one field and its remap maps from field pixels."""
        rays = field_rays(cam, parity).astype(np.float64)
        fx = cam.K[0, 0] * PINHOLE_OVERSAMPLE
        fy = cam.K[1, 1] / 2.0 * PINHOLE_OVERSAMPLE
        x, y = rays[..., 0], rays[..., 1]
        cx, cy = margin - fx * x.min(), margin - fy * y.min()
        size = (int(np.ceil(fx * (x.max() - x.min()) + 2 * margin)), int(np.ceil(fy * (y.max() - y.min()) + 2 * margin)))
        return {"intrinsics": (fx, fy, cx, cy), "size": size,
                "map_x": (fx * x + cx).astype(np.float32), "map_y": (fy * y + cy).astype(np.float32)}

    def render_field(self, cam_name, parity, T_cam_phantom, T_cam_drill, T_cam_world, T_cam_head, only=None,
                     depth=False):
        """One field (H/2, W, 3) float32 BGR (0–255) of the scene at the given poses (m);
        ``only`` (a set of 'phantom', 'drill', 'drape') draws just those objects (for checks).
        ``depth``: also return the field's z-depth (H/2, W) float32 m in the camera's OpenCV frame
        (0 where nothing is drawn), resampled by nearest neighbour so no depth mixes two surfaces."""
        import cv2
        view = self.views[cam_name, parity]
        fx, fy, cx, cy = view["intrinsics"]
        c = self.camera
        c.fx, c.fy, c.cx, c.cy = fx, fy, cx + 0.5, cy + 0.5
        for name, node in (("phantom", self.phantom), ("drill", self.drill), ("drape", self.drape)):
            node.mesh.is_visible = only is None or name in only
        self.scene.set_pose(self.phantom, T_cam_phantom)
        self.scene.set_pose(self.drill, T_cam_drill)
        self.scene.set_pose(self.drape, T_cam_world)
        self.scene.set_pose(self.lamp, T_cam_head)
        # side light: from high up on the −x, −y side of the room (pyrender lights shine along −z)
        side = T_cam_world.copy()
        side[:3, :3] = T_cam_world[:3, :3] @ _side_light_rotation()
        self.scene.set_pose(self.side, side)
        rgb, z = self.renderer.render(self.scene)
        src = np.ascontiguousarray(rgb[:, :, ::-1], dtype=np.float32)
        field = cv2.remap(src, view["map_x"], view["map_y"], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if not depth:
            return field
        return field, cv2.remap(np.ascontiguousarray(z, dtype=np.float32), view["map_x"], view["map_y"],
                                cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)

    def render_static(self, cam_name, T_cam_phantom, T_cam_world, T_cam_head):
        """A frame of a still scene without the drill (both fields at one pose): (BGR (H, W, 3)
        float32, z-depth (H, W) float32 m, phantom mask (H, W) bool — where the phantom is the
        nearest surface)."""
        away = np.eye(4)
        away[2, 3] = -10.0                                  # behind the camera, never drawn
        fields = [self.render_field(cam_name, p, T_cam_phantom, away, T_cam_world, T_cam_head,
                                    only={"phantom", "drape"}, depth=True) for p in (0, 1)]
        phantom = [self.render_field(cam_name, p, T_cam_phantom, away, T_cam_world, T_cam_head, only={"phantom"},
                                     depth=True)[1] for p in (0, 1)]
        z = weave(fields[0][1], fields[1][1])
        zp = weave(*phantom)
        return weave(fields[0][0], fields[1][0]), z, (zp > 0) & (np.abs(zp - z) < 1e-5)

    def close(self):
        self.renderer.delete()


def _side_light_rotation():
    """Rotation whose −z axis is the side light's direction of travel in the world frame
    (downwards, towards +x and +y)."""
    d = np.array([0.55, 0.5, -0.45])
    d /= np.linalg.norm(d)
    z = -d
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def phantom_parts(grid):
    """The phantom's visible surfaces for the renderer: [(V (n, 3) m, F, vertex normals, uv)]
    for the top (uv: planar over the footprint) and the walls (uv: along the perimeter and
    up). The geometry is that of :func:`scene.phantom_mesh_mm` (the base is never seen)."""
    import trimesh

    from .scene import phantom_mesh_mm
    V, F = phantom_mesh_mm(grid)
    ny, nx = grid.z.shape
    n_top = nx * ny
    n_top_faces = 2 * (nx - 1) * (ny - 1)
    x0, x1, y0, y1 = grid.x[0], grid.x[-1], grid.y[0], grid.y[-1]
    top = trimesh.Trimesh(V[:n_top], F[:n_top_faces], process=False)
    uv_top = np.column_stack([(V[:n_top, 0] - x0) / (x1 - x0), (V[:n_top, 1] - y0) / (y1 - y0)])
    n_ring = len(V) - n_top - 1
    wall_faces = F[n_top_faces:n_top_faces + 2 * n_ring]
    used = np.unique(wall_faces)
    remap = np.full(len(V), -1)
    remap[used] = np.arange(len(used))
    walls = trimesh.Trimesh(V[used], remap[wall_faces], process=False)
    ring_xy = V[n_top:n_top + n_ring, :2]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ring_xy, axis=0), axis=1))])
    s_of = np.zeros(len(V))
    s_of[n_top:n_top + n_ring] = arc
    s_of[F[n_top_faces:n_top_faces + n_ring, 0]] = arc                 # the top ring (t0 of each quad)
    perimeter = arc[-1] + np.linalg.norm(ring_xy[0] - ring_xy[-1])
    uv_walls = np.column_stack([s_of[used] / perimeter * 4.0, V[used, 2] / 60.0])
    return [(top.vertices * 1e-3, top.faces, top.vertex_normals, uv_top),
            (walls.vertices * 1e-3, walls.faces, walls.vertex_normals, uv_walls)]


def drill_parts(profile, sections):
    """The drill's surfaces for the renderer, one open surface of revolution per stretch of
    the outline so that edges stay sharp: [(trimesh in mm, material name)]. ``profile`` is
    :func:`scene.drill_profile_mm` (cap, handle, nose, step, shank, then the bur arc)."""
    import trimesh
    p = np.asarray(profile, float)
    stretches = [(p[0:2], "handle"), (p[1:3], "handle"), (p[2:4], "handle"), (p[3:5], "steel"), (p[4:6], "steel"),
                 (p[5:], "bur")]
    return [(trimesh.creation.revolve(seg, sections=sections), name) for seg, name in stretches]
