"""A still stereo view of the sample rig's textured phantom at a chosen working distance, with its
ground truth: what the sample session's ``surface`` sequence records at 250 mm, for tests and
benchmarks of the point-cloud route (stereo surface → ``register surface``) at other distances.

    view = render_stereo_view(distance_m=0.30, n_frames=4, seed=1)
    view.left[0], view.right[0]        # (480, 640, 3) uint8 BGR, lens-distorted, image noise σ = 1
    view.depth_left                    # (480, 640) float32 z-depth (m), left camera, noise-free
    view.T_left_phantom                # the phantom mesh (meshes/phantom.stl, mm) in the left camera

The microscope looks at the middle of the phantom's top with the working pose's tilts; only the
distance changes. The renderer and textures are those of the sample session (same seed).
"""

import os
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from .. import geometry as g                      # noqa: E402
from ..io import CameraModel                      # noqa: E402


@dataclass
class StereoView:
    """Frames of both cameras (lists of uint8 BGR), the noise-free z-depth (m) and phantom mask of
    each camera, T_left_phantom / T_right_phantom (4×4 m), T_left_right (p_left = T p_right) and the
    true camera models."""

    left: list
    right: list
    depth_left: np.ndarray
    depth_right: np.ndarray
    phantom_mask_left: np.ndarray
    phantom_mask_right: np.ndarray
    T_left_phantom: np.ndarray
    T_right_phantom: np.ndarray
    T_left_right: np.ndarray
    cameras: dict
    distance_m: float


def render_stereo_view(distance_m: float = 0.25, n_frames: int = 1, seed: int = 0, noise: bool = True) -> StereoView:
    """Render ``n_frames`` frames of the still phantom from ``distance_m`` (m, 0.15–0.5) with the
    sample session's microscope; each frame gets its own image noise (seeded by ``seed``; none
    with ``noise=False``, then all frames are the same). Returns a :class:`StereoView`."""
    from . import rig_session
    from .rig import imaging as im
    from .rig import scene as sc
    if not (0.15 <= distance_m <= 0.5 and n_frames >= 1):
        raise ValueError(f"render_stereo_view: distance 0.15–0.5 m and n_frames ≥ 1, got {distance_m}, {n_frames}")
    grid = sc.phantom_grid()
    tex = np.random.default_rng([rig_session.SEED, 90, 1]), np.random.default_rng([rig_session.SEED, 90, 2])
    renderer = im.DrillingRenderer(im.phantom_parts(grid), im.drill_parts(sc.drill_profile_mm(), 64),
                                   im.bone_texture(tex[0]), im.drape_texture(tex[1]), sc.CAMERAS)
    head = sc.head_orbit(sc.WORKING_TARGET, np.array([distance_m]), np.array([np.deg2rad(5.0)]),
                         np.array([np.deg2rad(-4.0)]), np.array([np.deg2rad(7.0)]))[0]
    views, frames = {}, {}
    try:
        for cam, T_head_cam in ((sc.LEFT, sc.T_HEAD_LEFT), (sc.RIGHT, sc.T_HEAD_RIGHT)):
            T_cam_world = g.invert_transform(head @ T_head_cam)
            T_cam_phantom = T_cam_world @ sc.T_WORLD_PHANTOM
            bgr, z, mask = renderer.render_static(cam.name, T_cam_phantom, T_cam_world, g.invert_transform(T_head_cam))
            gain = im.vignetting_gain(cam)
            rng = np.random.default_rng([seed, 1 if cam.name == "left" else 2])
            frames[cam.name] = [im.finish(bgr, gain, rng) if noise else
                                np.clip(np.rint(bgr * gain[:, :, None]), 0, 255).astype(np.uint8)
                                for _ in range(n_frames)]
            views[cam.name] = (z, mask, T_cam_phantom)
    finally:
        renderer.close()
    cams = {c.name: CameraModel(c.K, c.dist, *sc.IMAGE_SIZE, name=f"microscope_{c.name}") for c in sc.CAMERAS}
    return StereoView(left=frames["left"], right=frames["right"], depth_left=views["left"][0],
                      depth_right=views["right"][0], phantom_mask_left=views["left"][1],
                      phantom_mask_right=views["right"][1], T_left_phantom=views["left"][2],
                      T_right_phantom=views["right"][2], T_left_right=sc.T_LEFT_RIGHT.copy(), cameras=cams,
                      distance_m=float(distance_m))
