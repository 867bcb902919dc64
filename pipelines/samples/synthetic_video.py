"""Synthetic interlaced video of a moving calibration board, with its progressive truth.

A frame of interlaced video is woven from two fields exposed half a frame apart: its even
lines come from the scene at the frame time (top field first) and its odd lines from the
scene half a frame period later. The board views are rendered by
:func:`pipelines.camera.synthetic.render_board_view`.
"""

from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..errors import VideoError


def weave_fields(first, second, top_first=True):
    """An interlaced frame from two full frames: the first-exposed field's lines from ``first``
    (even lines when ``top_first``), the other field's lines from ``second``."""
    first, second = np.asarray(first), np.asarray(second)
    if first.shape != second.shape:
        raise VideoError(f"fields differ in shape: {first.shape} vs {second.shape}")
    out = first.copy()
    other = slice(1, None, 2) if top_first else slice(0, None, 2)
    out[other] = second[other]
    return out


@dataclass
class InterlacedSequence:
    """frames: interlaced frames (N, H, W) uint8; truth_first / truth_second: the progressive
    frames at the two field times; times (N,) frame times (s); T_cam_board (N, 2, 4, 4): the
    board poses at the two field times; fps."""

    frames: np.ndarray
    truth_first: np.ndarray
    truth_second: np.ndarray
    times: np.ndarray
    T_cam_board: np.ndarray
    fps: float


def moving_board_sequence(board, K, image_size, n_frames=8, fps=30.0, speed_m_s=0.15, depth_m=0.3,
                          dist=None, interlaced=True, top_first=True, seed=0, blur_px=0.6, noise_sigma=1.5):
    """Render ``n_frames`` frames of ``board`` sliding sideways across the view at ``speed_m_s``
    and turning slowly, ``depth_m`` in front of the camera (K, dist, image_size as in
    :func:`pipelines.camera.synthetic.render_board_view`). With ``interlaced`` each frame is
    woven from its two field times (:func:`weave_fields`); without, it is the progressive frame
    at the frame time. Seeded noise. Returns an :class:`InterlacedSequence`.
    """
    from ..camera.synthetic import board_texture, render_board_view
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = board.pattern_extent()
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    tex = board_texture(board)
    period = 1.0 / fps
    times = np.arange(n_frames) * period
    span = speed_m_s * period * n_frames

    def pose(t):
        R = geometry.so3_exp([0.25 + 0.4 * t, -0.2, 0.1 + 0.6 * t])
        return geometry.make_transform(R, [-span / 2 + speed_m_s * t, 0.004, depth_m] - R @ centre)

    kw = dict(blur_px=blur_px, noise_sigma=noise_sigma, rng=rng, texture=tex)
    poses = np.array([[pose(t), pose(t + period / 2)] for t in times])
    first = np.array([render_board_view(board, K, dist, P[0], image_size, **kw) for P in poses])
    second = np.array([render_board_view(board, K, dist, P[1], image_size, **kw) for P in poses])
    frames = np.array([weave_fields(a, b, top_first) for a, b in zip(first, second)]) if interlaced else first
    return InterlacedSequence(frames, first, second, times, poses, fps)
