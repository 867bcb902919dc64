"""``ambfpp register stereo-surface``: stereo images and a stereo calibration in, a point cloud out.

Inputs: LEFT and RIGHT are each one image file, a folder of images (every image file of the
folder, in natural order: ``img2`` before ``img10``), or a frames CSV (``file,frame_time``,
:func:`pipelines.io.read_frames_csv`); both sides must give the same number of frames (one pair,
or a static sequence that :func:`pipelines.camera.stereo_surface.reconstruct_surface` combines).
The calibration is the stereo YAML of ``ambfpp calibrate stereo`` and the two cameras' ROS YAMLs.

Outputs (each written atomically; nothing is written when the reconstruction fails):

* the cloud (``.ply``: x y z in metres in the left camera's OpenCV frame, the confidence and the
  left image's colours; ``.pcd`` the same; ``.npy``: (N, 4) x y z confidence), written by
  :func:`pipelines.io.write_cloud`;
* optionally ``depth``: a ``.npy`` (H, W) float32 z-depth map in metres on the original left
  image's pixels (0 where there is no point), to compare with a ground truth;
* optionally ``preview``: a PNG of the left image with the valid depths coloured (near red, far
  blue) and the ROI outlined, for a person to look at.
"""

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CameraError, FileFormatError
from ..io import atomic_write, npy_bytes, read_camera_yaml, read_frames_csv, read_stereo_yaml, write_cloud
from ..io.image import IMAGE_SUFFIXES, write_png
from .sources import list_images
from .stereo_surface import StereoSurfaceOptions, preview_image, rectification_from_calibration, reconstruct_surface


def image_paths(path) -> list:
    """The image files an input names: an image file (one frame), a folder of images (natural
    order) or a frames CSV (its ``file`` column, relative to the CSV's folder). Raises
    FileFormatError / CameraError for a missing path, an empty folder or another kind of file."""
    path = Path(path)
    if path.is_dir():
        return list_images(path)
    if not path.exists():
        raise FileFormatError(path, None, "no such file or folder: expected an image, a folder of images or a "
                                          "frames CSV")
    if path.suffix.lower() == ".csv":
        return list(read_frames_csv(path)[0])
    if path.suffix.lower() in IMAGE_SUFFIXES:
        return [path]
    raise FileFormatError(path, None, f"expected an image ({', '.join(IMAGE_SUFFIXES)}), a folder of images or a "
                                      "frames CSV (.csv)")


def read_image(path, size=None) -> np.ndarray:
    """An image file as uint8 (gray or BGR; :func:`pipelines.io.image.read_image`) of the stereo
    calibration's ``size`` (W, H); FileFormatError naming the file otherwise."""
    from ..io.image import read_image as read
    img = read(path)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise FileFormatError(path, None, f"image is {img.shape[1]}×{img.shape[0]} px, the stereo calibration "
                                          f"{size[0]}×{size[1]} px: images and calibration must belong together")
    return img


@dataclass
class StereoSurfaceRun:
    """What :func:`stereo_surface_files` did: ``surface`` (:class:`StereoSurface`), ``files``
    (name → path written: cloud, depth, preview), ``left`` / ``right`` the image files used."""

    surface: object
    files: dict = field(default_factory=dict)
    left: list = field(default_factory=list)
    right: list = field(default_factory=list)

    def summary(self) -> str:
        s = self.surface
        z = s.points[:, 2] * 1e3
        lines = [f"stereo surface: {len(s)} points kept ({100 * s.valid_fraction:.1f} % of the ROI's "
                 f"{(s.roi[2] - s.roi[0]) * (s.roi[3] - s.roi[1])} pixels valid), {s.n_frames} frame pair(s)",
                 f"  depth {z.min():.2f}…{z.max():.2f} mm (median {np.median(z):.2f} mm), median confidence "
                 f"{np.median(s.confidence):.3f}",
                 f"  disparities searched {s.min_disparity}…{s.min_disparity + s.num_disparities} px"
                 f"{' (range from a coarse pass)' if s.coarse else ''}, {s.seconds:.2f} s"]
        lines += [f"wrote {p}" for p in self.files.values()]
        return "\n".join(lines)


def stereo_surface_files(left, right, stereo_path, camera_left_path, camera_right_path, out_path,
                         options: StereoSurfaceOptions = None, depth_path=None, preview_path=None,
                         progress: bool = True) -> StereoSurfaceRun:
    """``ambfpp register stereo-surface``: read the inputs (module docstring), reconstruct the surface
    (:func:`reconstruct_surface` with ``options``), write the cloud to ``out_path`` (``.ply``,
    ``.pcd`` or ``.npy``) and, when given, the depth map (``depth_path``, ``.npy``) and the preview
    (``preview_path``, ``.png``). progress: a tqdm bar on stderr while reading and matching.
    Returns :class:`StereoSurfaceRun`. Raises FileFormatError / CameraError (nothing written) for
    unreadable or mismatched inputs and for a reconstruction without valid disparity.
    """
    from tqdm import tqdm
    options = options or StereoSurfaceOptions()
    for p, what, suffixes in ((out_path, "cloud", (".ply", ".pcd", ".npy")), (depth_path, "depth map", (".npy",)),
                              (preview_path, "preview", (".png",))):
        if p is not None and Path(p).suffix.lower() not in suffixes:
            raise FileFormatError(p, None, f"the {what} is written as {' or '.join(suffixes)}, got "
                                           f"{Path(p).suffix or 'no suffix'!r}")
    stereo = read_stereo_yaml(stereo_path)
    cam_l, cam_r = read_camera_yaml(camera_left_path), read_camera_yaml(camera_right_path)
    rect = rectification_from_calibration(stereo, cam_l, cam_r)
    lp, rp = image_paths(left), image_paths(right)
    if len(lp) != len(rp):
        raise CameraError(f"{left}: {len(lp)} left image(s) but {right}: {len(rp)} right image(s); a static "
                          "sequence needs the same number of frames on both sides")
    size = rect.left.image_size
    n_match = 1 if options.combine == "mean_image" else len(lp)
    with tqdm(total=2 * len(lp) + n_match, disable=not progress or len(lp) < 2, file=sys.stderr, unit="img",
              desc="stereo-surface", leave=False) as bar:
        lefts, rights = [], []
        for a, b in zip(lp, rp):
            lefts.append(read_image(a, size))
            rights.append(read_image(b, size))
            bar.update(2)
        surface = reconstruct_surface(rect, lefts, rights, options, progress=lambda: bar.update(1))
    run = StereoSurfaceRun(surface=surface, left=lp, right=rp)
    colors = None if Path(out_path).suffix.lower() == ".npy" else surface.colors
    run.files["cloud"] = write_cloud(out_path, surface.points, confidence=surface.confidence, colors=colors)
    if depth_path is not None:
        run.files["depth"] = atomic_write(depth_path, npy_bytes(surface.depth_map()))
    if preview_path is not None:
        run.files["preview"] = write_png(preview_path, preview_image(lefts[0], surface))
    return run
