"""Rendering backends: draw objects seen by a pinhole camera (OpenCV axes, pixel centres at
integer coordinates) into a pixel rectangle.

Both backends share one call, ``render(cam, rect, k, T, near, far)``:

- ``cam`` = (fx, fy, cx, cy) of the full (virtual) pinhole image, pixels;
- ``rect`` = (x0, y0, x1, y1), the pixel rectangle to draw (x1, y1 exclusive);
- ``k``: the object's index in the mesh list; ``T`` (4, 4): its pose T_cam_obj, metres;
- ``near``, ``far`` bound the camera-frame z of the object (m).

It returns ``depth`` (h, w) float32 with h = y1 − y0, w = x1 − x0: the camera-frame z (m) of
the nearest hit of the ray through each pixel centre, 0 where the ray misses: object k alone
(the caller composites objects, nearest wins, which also gives each object rendered alone,
BOP's visib_fract).

``PyrenderBackend`` (OpenGL: OSMesa or EGL through pyrender's platform layer) also draws many
objects in one pass, :meth:`PyrenderBackend.render_ids`: ids and depth of the nearest surface
plus, in the stencil buffer, a silhouette bit per object where its unoccluded silhouette might
be hidden (see the method). ``RaycastBackend`` casts one ray per pixel centre into an open3d
``RaycastingScene`` built once per object.
"""

import ctypes
import os

import numpy as np

from ..errors import RenderError

#: framebuffer sizes are rounded up to a multiple of this before it is (re)allocated
GL_SIZE_STEP = 64
#: side (px) of the viewport every draw uses (the pinhole image is its top-left corner): one projection
#: per camera whatever rectangle is drawn, so the same pixel rounds the same way in every pass
VIEWPORT_PX = 8192
#: objects k < STENCIL_BITS get a silhouette bit in :meth:`PyrenderBackend.render_ids` (8-bit stencil)
STENCIL_BITS = 8
#: a rectangle covering at least this fraction of the framebuffer is cleared with the whole
#: framebuffer (llvmpipe clears a whole framebuffer tile by tile, about 2.5× faster per pixel than
#: a scissored clear, which it draws as a quad)
FULL_CLEAR_FRACTION = 0.4


def _check_item(k, T, n):
    if not 0 <= k < n:
        raise RenderError(f"object index {k} outside 0…{n - 1}")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise RenderError(f"object {k}: expected a finite 4×4 pose, got shape {T.shape}")


def _projection(cam, size, near, far):
    """OpenGL clip-from-camera matrix (4, 4) for OpenCV camera coordinates (x right, y down,
    z forward): pixel centre (u, v) = (fx x/z + cx, fy y/z + cy) lands on window coordinates
    (u + 0.5, v + 0.5) of a viewport of ``size`` (W, H) px (OpenGL samples pixel centres at
    half-integers; window row v is image row v, no flip); clip w = z, and window depth rises
    with z from 0 at ``near`` to 1 at ``far`` (m)."""
    fx, fy, cx, cy = cam
    W, H = size
    n, f = float(near), float(far)
    return np.array([[2 * fx / W, 0.0, 2 * (cx + 0.5) / W - 1, 0.0],
                     [0.0, 2 * fy / H, 2 * (cy + 0.5) / H - 1, 0.0],
                     [0.0, 0.0, (f + n) / (f - n), -2 * f * n / (f - n)],
                     [0.0, 0.0, 1.0, 0.0]])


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
    """OpenGL on pyrender's platform layer (OSMesa by default; ``PYOPENGL_PLATFORM=egl`` works too).

    meshes: list of (V (n, 3) float metres, F (m, 3) int) in the object frames; levels: optional
    list (one per mesh) of coarser versions [(V, F), …] of it (levels of detail 1, 2, …; level 0 is
    the mesh itself), chosen per draw by the caller (``levels`` of :meth:`render_ids`).
    pyrender gives the context (its ``platforms`` module); what is drawn goes through one small
    shader program of our own (pyrender's forward pass costs milliseconds of Python per frame and
    knows only colour, depth and flat-colour segmentation). The program draws in OpenCV camera
    coordinates: clip = P · T_cam_obj · p with P mapping pixel centre (u, v) to window
    (u + 0.5, v + 0.5) of one VIEWPORT_PX square viewport (rows are not flipped, so
    window row v is image row v and the winding seen by OpenGL is mirrored: front faces are
    clockwise). Each fragment writes the camera-frame z of its point (interpolated in 3-D, so
    exact on the triangle's plane, not recovered from the depth buffer) and the object's mask id
    (R16UI); depth test on a 24-bit depth buffer (window depth in [0, 1] steps of 2^-24, the same
    steps as a float buffer has near 1, where all of it lies; half the bytes to clear and test),
    whose 8-bit stencil collects silhouette bits: a fragment of object k < STENCIL_BITS that passes the depth test sets bit ``1 << k``
    (stencil write mask 1 << k, op REPLACE).

    Meshes are uploaded once with shared (merged) vertices, so each vertex is transformed once.
    A closed mesh with consistent winding (inward winding is flipped) is drawn with back faces
    culled, which leaves its depth unchanged and halves the triangles to rasterise, except when
    the camera is within its bounding sphere (it might be inside); other meshes are drawn with
    back faces too, so flipped or open meshes still render. One framebuffer object, whose size
    only grows (rounded up to GL_SIZE_STEP), serves all frames; drawing and reading touch only the
    pixel rectangle asked for (scissor), clearing too unless the rectangle covers much of the
    framebuffer (FULL_CLEAR_FRACTION: then the whole framebuffer is cleared, which is faster); results are read straight into the
    caller's arrays (row stride set with GL_PACK_ROW_LENGTH), so no per-frame buffer is allocated.
    """

    VERTEX_SHADER = """#version 330 core
layout(location = 0) in vec3 position;
uniform mat4 clip_from_object;
uniform vec4 z_row;
out float z_cam;
invariant gl_Position;
void main() {
    vec4 p = vec4(position, 1.0);
    z_cam = dot(z_row, p);
    gl_Position = clip_from_object * p;
}
"""
    FRAGMENT_SHADER = """#version 330 core
in float z_cam;
uniform uint label;
layout(location = 0) out float depth;
layout(location = 1) out uint id;
void main() {
    depth = z_cam;
    id = label;
}
"""

    def __init__(self, meshes, levels=None):
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        try:
            import trimesh
            from OpenGL import GL
        except ImportError as e:  # pragma: no cover - depends on the install
            raise RenderError(f"the pyrender backend needs pyrender, PyOpenGL and trimesh ({e}); "
                              "install the 'render' extra or use backend='raycast'") from None
        self._GL = GL
        name = os.environ["PYOPENGL_PLATFORM"]
        if name == "osmesa":
            from pyrender.platforms.osmesa import OSMesaPlatform as Platform
        elif name == "egl":
            from pyrender.platforms.egl import EGLPlatform as Platform
        else:
            raise RenderError(f"PYOPENGL_PLATFORM={name!r}: the pyrender backend runs on 'osmesa' or 'egl'")
        self._platform = Platform(GL_SIZE_STEP, GL_SIZE_STEP)
        self._platform.init_context()
        self._platform.make_current()
        self.n_programs = 0
        self._program = self._compile()
        self._loc = {n: GL.glGetUniformLocation(self._program, n) for n in ("clip_from_object", "z_row", "label")}
        self.n_objects = len(meshes)
        levels = levels or [()] * self.n_objects
        if len(levels) != self.n_objects:
            raise RenderError(f"{self.n_objects} meshes but levels of detail for {len(levels)}")
        self._buffers = []
        # per object, per level: (vertex array, index count, cull back faces, bounding sphere)
        self._levels = [[self._prepare(trimesh, V, F) for V, F in [mesh, *more]]
                        for mesh, more in zip(meshes, levels)]
        self._fbo, self._rbos, self._capacity = None, None, (0, 0)
        self.n_resizes = 0
        GL.glFrontFace(GL.GL_CW)                 # rows not flipped: OpenGL sees mirrored windings
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL.glStencilFunc(GL.GL_ALWAYS, 0xFF, 0xFF)
        GL.glStencilOp(GL.GL_KEEP, GL.GL_KEEP, GL.GL_REPLACE)   # depth test passed: set the masked bit
        self._clear_f = np.zeros(4, np.float32)
        self._clear_u = np.zeros(4, np.uint32)
        self._scratch = {}

    def _prepare(self, trimesh, V, F):
        """(vertex array, index count, closed, (centre, radius)) of one mesh: vertices merged, a
        closed mesh with inward winding flipped; closed means watertight with consistent winding."""
        tm = trimesh.Trimesh(np.asarray(V, np.float64), np.asarray(F, np.int64), process=False)
        tm.merge_vertices()
        closed = bool(len(tm.faces)) and tm.is_watertight and tm.is_winding_consistent
        if closed and tm.volume < 0:
            tm.invert()
        centre = tm.bounds.mean(axis=0)
        radius = float(np.linalg.norm(tm.vertices - centre, axis=1).max(initial=0.0))
        return self._upload(tm.vertices, tm.faces), tm.faces.size, closed, (centre, radius)

    @property
    def cull(self):
        """Per object: whether its full mesh (level 0) is drawn with back faces culled."""
        return [lv[0][2] for lv in self._levels]

    def n_levels(self, k):
        """Number of levels of detail of object k (1: the mesh alone)."""
        return len(self._levels[k])

    def _compile(self):
        from OpenGL.GL import shaders
        GL = self._GL
        prog = shaders.compileProgram(shaders.compileShader(self.VERTEX_SHADER, GL.GL_VERTEX_SHADER),
                                      shaders.compileShader(self.FRAGMENT_SHADER, GL.GL_FRAGMENT_SHADER),
                                      validate=False)
        self.n_programs += 1
        return prog

    def _upload(self, V, F):
        """A vertex array object holding V (float32) and F (uint32) in GPU buffers."""
        GL = self._GL
        vao = GL.glGenVertexArrays(1)
        GL.glBindVertexArray(vao)
        vbo, ebo = GL.glGenBuffers(2)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, vbo)
        GL.glBufferData(GL.GL_ARRAY_BUFFER, np.ascontiguousarray(V, np.float32), GL.GL_STATIC_DRAW)
        GL.glEnableVertexAttribArray(0)
        GL.glVertexAttribPointer(0, 3, GL.GL_FLOAT, False, 0, None)
        GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, ebo)
        GL.glBufferData(GL.GL_ELEMENT_ARRAY_BUFFER, np.ascontiguousarray(F, np.uint32), GL.GL_STATIC_DRAW)
        GL.glBindVertexArray(0)
        self._buffers += [vbo, ebo]
        return vao

    def _ensure_capacity(self, w, h):
        """A framebuffer object of at least w×h (z R32F, id R16UI, depth 24 + stencil 8); re-created
        only when it must grow, in GL_SIZE_STEP steps."""
        GL = self._GL
        cw, ch = self._capacity
        if self._fbo is not None and w <= cw and h <= ch:
            return
        if self._fbo is not None:
            GL.glDeleteRenderbuffers(len(self._rbos), self._rbos)
            GL.glDeleteFramebuffers(1, [self._fbo])
        step = GL_SIZE_STEP
        cw, ch = max(cw, -(-w // step) * step), max(ch, -(-h // step) * step)
        self._fbo = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self._fbo)
        self._rbos = list(GL.glGenRenderbuffers(3))
        formats = (GL.GL_R32F, GL.GL_R16UI, GL.GL_DEPTH24_STENCIL8)
        attach = (GL.GL_COLOR_ATTACHMENT0, GL.GL_COLOR_ATTACHMENT1, GL.GL_DEPTH_STENCIL_ATTACHMENT)
        for rb, fmt, at in zip(self._rbos, formats, attach):
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rb)
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, fmt, cw, ch)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, at, GL.GL_RENDERBUFFER, rb)
        status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
        if status != GL.GL_FRAMEBUFFER_COMPLETE:
            raise RenderError(f"OpenGL framebuffer {cw}×{ch} incomplete (status {status:#x})")
        self._capacity = (cw, ch)
        self.n_resizes += 1

    def _begin(self, size, rect):
        """Make the context current, bind the framebuffer (large enough for ``size`` (W, H)),
        set the VIEWPORT_PX viewport and scissor ``rect``."""
        GL = self._GL
        if max(size) > VIEWPORT_PX:
            raise RenderError(f"pinhole image {size[0]}×{size[1]} px: the pyrender backend draws at most "
                              f"{VIEWPORT_PX} px per side")
        self._platform.make_current()
        self._ensure_capacity(*size)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self._fbo)
        GL.glViewport(0, 0, VIEWPORT_PX, VIEWPORT_PX)
        GL.glEnable(GL.GL_SCISSOR_TEST)
        self._scissor(rect)
        GL.glUseProgram(self._program)

    def _scissor(self, rect):
        x0, y0, x1, y1 = (int(v) for v in rect)
        self._GL.glScissor(x0, y0, x1 - x0, y1 - y0)

    def _clear(self, rect, ids=True):
        """Clear z, ids (0; not when ``ids`` is false) and depth-stencil (1, 0) inside ``rect``, or
        in the whole framebuffer when ``rect`` covers FULL_CLEAR_FRACTION of it (llvmpipe's fast
        path)."""
        GL = self._GL
        x0, y0, x1, y1 = rect
        full = (x1 - x0) * (y1 - y0) >= FULL_CLEAR_FRACTION * self._capacity[0] * self._capacity[1]
        if full:
            GL.glDisable(GL.GL_SCISSOR_TEST)
        GL.glStencilMask(0xFF)
        GL.glClearBufferfv(GL.GL_COLOR, 0, self._clear_f)
        if ids:
            GL.glClearBufferuiv(GL.GL_COLOR, 1, self._clear_u)
        GL.glClearBufferfi(GL.GL_DEPTH_STENCIL, 0, 1.0, 0)
        if full:
            GL.glEnable(GL.GL_SCISSOR_TEST)

    def _draw(self, P, k, T, label, level=0):
        """Draw level ``level`` of object k at pose T (OpenCV camera frame) with projection P; its
        silhouette bit (if k < STENCIL_BITS) is the stencil write mask."""
        GL = self._GL
        GL.glStencilMask(1 << k if k < STENCIL_BITS else 0)
        GL.glUniformMatrix4fv(self._loc["clip_from_object"], 1, True, (P @ T).astype(np.float32))
        GL.glUniform4fv(self._loc["z_row"], 1, T[2].astype(np.float32))
        GL.glUniform1ui(self._loc["label"], int(label))
        vao, n, closed, (centre, radius) = self._levels[k][level]
        if closed and np.linalg.norm(T[:3, :3] @ centre + T[:3, 3]) > radius:
            GL.glEnable(GL.GL_CULL_FACE)
        else:
            GL.glDisable(GL.GL_CULL_FACE)
        GL.glBindVertexArray(vao)
        GL.glDrawElements(GL.GL_TRIANGLES, n, GL.GL_UNSIGNED_INT, None)

    def _read(self, attachment, rect, out, fmt, gltype):
        """Read ``rect`` of colour attachment ``attachment`` (None: the depth-stencil buffer) into
        ``out`` ((h, w), rows may be strided)."""
        GL = self._GL
        x0, y0, x1, y1 = (int(v) for v in rect)
        if out.shape != (y1 - y0, x1 - x0) or out.strides[1] != out.itemsize or out.strides[0] % out.itemsize:
            raise RenderError(f"read-back array {out.shape} {out.strides} does not fit rectangle {rect}")
        GL.glPixelStorei(GL.GL_PACK_ROW_LENGTH, out.strides[0] // out.itemsize)
        if attachment is not None:
            GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0 + attachment)
        GL.glReadPixels(x0, y0, x1 - x0, y1 - y0, fmt, gltype, ctypes.c_void_p(out.ctypes.data))
        GL.glPixelStorei(GL.GL_PACK_ROW_LENGTH, 0)

    def render_ids(self, cam, size, rect, items, near, far, depth_out, ids_out, hide=(), hide_rect=None,
                   levels=None):
        """One pass for many objects: ids and depth of the nearest surface, and silhouette bits.

        cam (fx, fy, cx, cy), size (W, H): the pinhole image (px); rect (x0, y0, x1, y1): the
        pixels to draw (cleared first); items: [(k, T_cam_obj (4, 4), mask id)], drawn in this
        order with the depth test; near, far: bound the camera-frame z of every object (m).
        depth_out (h, w) float32, ids_out (h, w) uint16 (h, w of rect; row-strided views allowed):
        receive the camera-frame z (m, 0 = nothing) and the id of the nearest surface (0 = none);
        ids_out None: ids are neither drawn nor read.
        Every fragment of object k < STENCIL_BITS that passes the depth test sets bit 1 << k.
        hide: [(k, T, rect_k)]: object k is drawn again inside rect_k after all items, behind the
        final surface (GL_GREATER, no depth writes), setting its bit: then every pixel of rect_k
        where object k is hidden has its bit, even where a nearer object drawn before k made all
        of k's fragments fail. Returns the bits (uint8 (h', w')) over ``hide_rect``, or None
        when hide_rect is None. A bit is only ever set on a pixel of the object's silhouette.
        levels: per object index, the level of detail drawn (both times), None: all level 0.
        """
        GL = self._GL
        for k, T, _ in items:
            _check_item(k, T, self.n_objects)
        self._begin(size, rect)
        P = _projection(cam, (VIEWPORT_PX, VIEWPORT_PX), near, far)
        with_ids = ids_out is not None
        GL.glDrawBuffers(2, [GL.GL_COLOR_ATTACHMENT0, GL.GL_COLOR_ATTACHMENT1 if with_ids else GL.GL_NONE])
        self._clear(rect, with_ids)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glEnable(GL.GL_STENCIL_TEST)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDepthMask(True)
        try:
            for k, T, label in items:
                self._draw(P, k, T, label, 0 if levels is None else levels[k])
            if hide:
                GL.glDrawBuffers(2, [GL.GL_NONE, GL.GL_NONE])
                GL.glDepthFunc(GL.GL_GREATER)
                GL.glDepthMask(False)
                for k, T, r in hide:
                    self._scissor(r)
                    self._draw(P, k, T, 0, 0 if levels is None else levels[k])
        finally:
            GL.glDisable(GL.GL_STENCIL_TEST)
            GL.glDepthFunc(GL.GL_LESS)
            GL.glDepthMask(True)
        self._read(0, rect, depth_out, GL.GL_RED, GL.GL_FLOAT)
        if with_ids:
            self._read(1, rect, ids_out, GL.GL_RED_INTEGER, GL.GL_UNSIGNED_SHORT)
        if hide_rect is None:
            return None
        bits = self._buffer("bits", (hide_rect[3] - hide_rect[1], hide_rect[2] - hide_rect[0]), np.uint8)
        self._read(None, hide_rect, bits, GL.GL_STENCIL_INDEX, GL.GL_UNSIGNED_BYTE)
        return bits

    def _buffer(self, name, shape, dtype):
        """A reused array of ``shape`` (a view of a buffer that only grows)."""
        n = int(np.prod(shape))
        buf = self._scratch.get(name)
        if buf is None or buf.size < n or buf.dtype != dtype:
            buf = self._scratch[name] = np.empty(max(n, 1), dtype)
        return buf[:n].reshape(shape)

    def render(self, cam, rect, k, T, near, far, level=0):
        """Depth (h, w) float32 of object k alone at pose T inside ``rect`` (its level of detail
        ``level``); see the module docstring."""
        _check_item(k, T, self.n_objects)
        x0, y0, x1, y1 = rect
        depth = np.empty((y1 - y0, x1 - x0), np.float32)
        levels = [0] * self.n_objects
        levels[k] = level
        self.render_ids(cam, (x1, y1), rect, [(k, T, 1)], near, far, depth, None, levels=levels)
        return depth

    def close(self):
        """Free the OpenGL context."""
        if self._platform is not None:
            self._platform.make_current()
            self._platform.delete_context()
            self._platform = None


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

    def render(self, cam, rect, k, T, near=None, far=None, level=0):
        """Depth (h, w) float32 of object k at pose T inside ``rect``; see the module docstring.
        level: must be 0 (full meshes only)."""
        _check_item(k, T, len(self.scenes))
        if level:
            raise RenderError(f"object {k}: the raycast backend has no level of detail {level}")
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


def make_backend(name, meshes, levels=None):
    """Backend ``name`` ('pyrender' or 'raycast') for ``meshes`` [(V (n, 3) m, F (m, 3))];
    levels: per mesh, its coarser versions [(V, F), …] (pyrender only; the raycast backend takes
    none)."""
    if name not in BACKENDS:
        raise RenderError(f"unknown render backend {name!r} (expected one of {', '.join(BACKENDS)})")
    if name == "raycast":
        if levels and any(levels):
            raise RenderError("the raycast backend draws full meshes only (no levels of detail)")
        return BACKENDS[name](meshes)
    return BACKENDS[name](meshes, levels)
