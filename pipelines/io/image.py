"""Image files (PNG, JPEG and the other formats OpenCV reads) as 8-bit arrays.

One reader for every workflow that takes an image file: a missing file, a file OpenCV cannot
decode, a bit depth other than 8 or 16 and a size other than the one expected each raise
FileFormatError naming the file. 16-bit images keep their high byte.
"""

from pathlib import Path

import numpy as np

from ..errors import FileFormatError

#: the suffixes taken as images in a folder of images
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
COLOR_MODES = ("any", "bgr", "gray")


def read_image(path, color: str = "any", size=None) -> np.ndarray:
    """An image file as uint8: ``color`` "any" (H, W) gray or (H, W, 3) BGR as stored (alpha
    dropped), "bgr" always (H, W, 3), "gray" always (H, W); ``size`` (W, H): the size it must
    have (None: any). Raises FileFormatError naming the file when it is missing, not decodable,
    not 8/16-bit or of another size."""
    import cv2
    if color not in COLOR_MODES:
        raise ValueError(f"color: expected one of {COLOR_MODES}, got {color!r}")
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(path, None, "no such image file" if not path.exists() else "not a regular file")
    try:
        data = np.fromfile(str(path), np.uint8)
    except OSError as e:
        raise FileFormatError(path, None, f"cannot read the image ({e.strerror or e})") from None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise FileFormatError(path, None, f"not a readable image (expected one of {', '.join(IMAGE_SUFFIXES)})")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3, 4))):
        raise FileFormatError(path, None, f"expected an 8- or 16-bit gray or colour image, got {img.dtype} "
                                          f"shape {img.shape}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if color == "bgr" and img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif color == "gray" and img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise FileFormatError(path, None, f"image is {img.shape[1]}×{img.shape[0]} px, expected "
                                          f"{size[0]}×{size[1]} px")
    return img
