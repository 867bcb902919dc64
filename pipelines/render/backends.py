"""Rendering backends: draw one object seen by a pinhole camera (OpenCV axes, pixel centres
at integer coordinates) into a pixel rectangle, as a z-depth map.

Both backends share one call, ``render(cam, rect, k, T, near, far)``:

- ``cam`` = (fx, fy, cx, cy) of the full (virtual) pinhole image, pixels;
- ``rect`` = (x0, y0, x1, y1), the pixel rectangle to draw (x1, y1 exclusive);
- ``k``: the object's index in the mesh list; ``T`` (4, 4): its pose T_cam_obj, metres;
- ``near``, ``far`` bound the camera-frame z of the object (m).

It returns ``depth`` (h, w) float32 with h = y1 − y0, w = x1 − x0: the camera-frame z (m) of
the nearest hit of the ray through each pixel centre, 0 where the ray misses. Objects are
drawn one at a time; the caller composites them (nearest wins), which also gives each object
rendered alone (BOP's visib_fract) at no extra cost.

``PyrenderBackend`` rasterises with OpenGL (OSMesa); ``RaycastBackend`` casts one ray per pixel
centre into an open3d ``RaycastingScene`` built once per object.
"""

import os

import numpy as np

from ..errors import RenderError

#: crop sizes are rounded up to a multiple of this before an OpenGL buffer is (re)allocated
GL_SIZE_STEP = 64


def _check_item(k, T, n):
    if not 0 <= k < n:
        raise RenderError(f"object index {k} outside 0…{n - 1}")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise RenderError(f"object {k}: expected a finite 4×4 pose, got shape {T.shape}")


def linear_depth(d, near, far):
    """Camera-frame z (float32, m) from OpenGL window depth d ∈ [0, 1] of a perspective
    projection with planes ``near``, ``far``: z = 2 n f / (f + n − (2 d − 1)(f − n)); d = 1
    (nothing drawn) gives 0."""
    n, f = float(near), float(far)
    z = np.multiply(d, np.float32(-(f - n)))          # the same as n f / (f − d (f − n))
    z += np.float32(f)
    np.reciprocal(z, out=z)
    z *= np.float32(n * f)
    np.putmask(z, d >= 1.0, 0.0)
    return z


def _stable_program_cache(cache):
    """A pyrender shader-program cache keyed by shaders and defines only.

    pyrender keys its cache by ``OpenGL.contextdata.getContext()`` too, which on OSMesa (PyOpenGL
    3.1.10) is a new ctypes pointer object on every call: every render then compiles the shaders
    again and keeps one more GL program (measured with pyrender-maintained 1.0.1: one compile,
    about 1.4 ms, and about 0.5 MB more memory per render, without bound). One backend owns one context, so the context
    is not needed in the key."""
    base = type(cache)

    class StableProgramCache(base):
        def __init__(self):
            super().__init__(shader_dir=cache.shader_dir)
            self._stable = {}

        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            key = (vertex_shader, fragment_shader, geometry_shader, tuple(sorted((defines or {}).items())))
            if key not in self._stable:
                self._stable[key] = super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)
            return self._stable[key]

        def clear(self):
            super().clear()
            self._stable = {}

    return StableProgramCache()


class PyrenderBackend:
    """pyrender on OSMesa (``PYOPENGL_PLATFORM`` defaults to ``osmesa``; ``egl`` works too).

    meshes: list of (V (n, 3) float metres, F (m, 3) int) in the object frames.
    One scene holds one node per mesh and a camera node at ``diag(1, −1, −1, 1)`` (OpenGL looks
    down −z with y up); object poses stay in OpenCV camera coordinates. The intrinsics given to
    pyrender are ``(fx, fy, cx − x0 + 0.5, cy − y0 + 0.5)`` for a crop at (x0, y0): OpenGL counts
    pixels from their corner, OpenCV from their centre (measured in ../shared/STACK.md).
    Each render is a depth-only pass with only object k's mesh visible. Meshes are uploaded
    with shared (merged) vertices, so each vertex is transformed once, not once per face.
    A closed mesh with consistent winding (inward winding is flipped) is drawn with back-face
    culling, which leaves its depth unchanged and halves the triangles to rasterise, except
    when the camera is within its bounding sphere (it might be inside); other meshes are drawn
    with back faces too, so flipped or open meshes still render. One OffscreenRenderer (one context, the
    meshes uploaded once) serves all frames: on OSMesa each crop is drawn into the bottom-left
    corner of one buffer that only grows (sizes rounded up to GL_SIZE_STEP), with viewport and
    scissor set to the crop; other platforms (EGL; not tested here, and STACK.md measured its
    edges to disagree) go through pyrender's own resizing path.
    """

    def __init__(self, meshes):
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        try:
            import pyrender
            import trimesh
        except ImportError as e:  # pragma: no cover - depends on the install
            raise RenderError(f"the pyrender backend needs pyrender and trimesh ({e}); "
                              "install the 'render' extra or use backend='raycast'") from None
        self._pyrender = pyrender
        self.scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0])
        self.nodes, self.cull, self.spheres = [], [], []
        for V, F in meshes:
            tm = trimesh.Trimesh(np.asarray(V, np.float64), np.asarray(F, np.int64), process=False)
            tm.merge_vertices()
            closed = bool(len(tm.faces)) and tm.is_watertight and tm.is_winding_consistent
            if closed and tm.volume < 0:
                tm.invert()
            self.cull.append(closed)
            centre = tm.bounds.mean(axis=0)
            self.spheres.append((centre, float(np.linalg.norm(tm.vertices - centre, axis=1).max(initial=0.0))))
            # smooth: one vertex per merged vertex (indexed draw); a depth pass reads no normals
            self.nodes.append(self.scene.add(pyrender.Mesh.from_trimesh(tm, smooth=True), pose=np.eye(4)))
        self.camera = pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=0.01, zfar=10.0)
        self.scene.add(self.camera, pose=np.diag([1.0, -1.0, -1.0, 1.0]))
        self.flags_cull = pyrender.RenderFlags.DEPTH_ONLY
        self.flags = pyrender.RenderFlags.DEPTH_ONLY | pyrender.RenderFlags.SKIP_CULL_FACES
        self._renderer = None
        self._capacity = (0, 0)
        self._osmesa = False
        self._depth_buf = None
        self.n_resizes = 0

    def _ensure_capacity(self, w, h):
        """An OffscreenRenderer whose buffer holds w×h; re-created only when it must grow."""
        cw, ch = self._capacity
        if self._renderer is None or w > cw or h > ch:
            if self._renderer is not None:
                self._renderer.delete()
            step = GL_SIZE_STEP
            cw, ch = max(cw, -(-w // step) * step), max(ch, -(-h // step) * step)
            self._renderer = r = self._pyrender.OffscreenRenderer(cw, ch)
            self._capacity = (cw, ch)
            self.n_resizes += 1
            inner = getattr(r, "_renderer", None)
            if inner is not None and hasattr(inner, "_program_cache"):
                inner._program_cache = _stable_program_cache(inner._program_cache)
            platform = getattr(r, "_platform", None)
            self._osmesa = type(platform).__name__ == "OSMesaPlatform" and inner is not None
        return self._renderer

    def render(self, cam, rect, k, T, near, far):
        """Depth (h, w) float32 of object k at pose T inside ``rect``; see the module docstring."""
        _check_item(k, T, len(self.nodes))
        fx, fy, cx, cy = cam
        x0, y0, x1, y1 = rect
        w, h = x1 - x0, y1 - y0
        r = self._ensure_capacity(w, h)
        c = self.camera
        c.fx, c.fy, c.cx, c.cy = fx, fy, cx - x0 + 0.5, cy - y0 + 0.5
        c.znear, c.zfar = near, far
        for j, node in enumerate(self.nodes):
            node.mesh.is_visible = j == k
        self.scene.set_pose(self.nodes[k], T)
        centre, radius = self.spheres[k]
        flags = self.flags_cull if self.cull[k] and np.linalg.norm(T[:3, :3] @ centre + T[:3, 3]) > radius \
            else self.flags
        if not self._osmesa:                      # EGL & co.: pyrender's own path (resizes its FBO)
            r.viewport_width, r.viewport_height = w, h
            return r.render(self.scene, flags)
        # OSMesa: draw into the bottom-left w×h of the fixed buffer (viewport and scissor, so
        # that the clear, too, touches only those pixels; colour writes masked off), read that depth once and linearise
        # it in whole-array numpy. Re-binding OSMesa to a new size per crop instead leaks about
        # 0.45 MB per render, and pyrender's own resize re-creates the context.
        from OpenGL import GL
        r._platform.make_current()
        inner = r._renderer
        inner.viewport_width, inner.viewport_height = w, h
        GL.glEnable(GL.GL_SCISSOR_TEST)
        GL.glScissor(0, 0, w, h)
        GL.glColorMask(False, False, False, False)     # depth only: no colour writes, no colour clear
        try:
            inner.render(self.scene, flags)
        finally:
            GL.glColorMask(True, True, True, True)
            GL.glDisable(GL.GL_SCISSOR_TEST)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, 0)
        GL.glReadBuffer(GL.GL_FRONT)
        if self._depth_buf is None or self._depth_buf.size < w * h:
            self._depth_buf = np.empty(self._capacity[0] * self._capacity[1], np.float32)
        buf = self._depth_buf[:w * h].reshape(h, w)
        GL.glReadPixels(0, 0, w, h, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT, buf)
        return linear_depth(buf[::-1], near, far)

    def close(self):
        """Free the OpenGL context."""
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None


class RaycastBackend:
    """open3d ``RaycastingScene`` (no OpenGL): one scene per mesh, built once; rays through the
    pixel centres ``((u − cx)/fx, (v − cy)/fy, 1)`` are moved into each object's frame, so
    the hit distance along them is the camera-frame z. ``near``/``far`` are not needed and
    ignored (every hit in front of the camera counts)."""

    def __init__(self, meshes):
        try:
            import open3d as o3d
        except ImportError as e:  # pragma: no cover - depends on the install
            raise RenderError(f"the raycast backend needs open3d ({e})") from None
        self._o3d = o3d
        self.scenes = []
        for V, F in meshes:
            s = o3d.t.geometry.RaycastingScene()
            s.add_triangles(o3d.core.Tensor(np.asarray(V, np.float32)), o3d.core.Tensor(np.asarray(F, np.uint32)))
            self.scenes.append(s)

    def render(self, cam, rect, k, T, near=None, far=None):
        """Depth (h, w) float32 of object k at pose T inside ``rect``; see the module docstring."""
        _check_item(k, T, len(self.scenes))
        fx, fy, cx, cy = cam
        x0, y0, x1, y1 = rect
        u, v = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
        d_cam = np.stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy, np.ones(u.size)], axis=1)
        R, t = T[:3, :3], T[:3, 3]
        rays = np.empty((u.size, 6), dtype=np.float32)
        rays[:, :3] = -R.T @ t
        rays[:, 3:] = d_cam @ R                          # R^T d for each row
        hit = self.scenes[k].cast_rays(self._o3d.core.Tensor(rays))["t_hit"].numpy()
        return np.where(np.isfinite(hit), hit, np.float32(0)).astype(np.float32).reshape(u.shape)

    def close(self):
        """Nothing to free (kept for symmetry with PyrenderBackend)."""


BACKENDS = {"pyrender": PyrenderBackend, "raycast": RaycastBackend}


def make_backend(name, meshes):
    """Backend ``name`` ('pyrender' or 'raycast') for ``meshes`` [(V (n, 3) m, F (m, 3))]."""
    if name not in BACKENDS:
        raise RenderError(f"unknown render backend {name!r} (expected one of {', '.join(BACKENDS)})")
    return BACKENDS[name](meshes)
