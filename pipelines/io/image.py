"""Image files (PNG, JPEG and the other formats OpenCV reads) as 8-bit arrays.

One reader for every workflow that takes an image file (:func:`read_image`): a missing file, a
file OpenCV cannot decode, a bit depth other than 8 or 16 and a size other than the one expected
each raise FileFormatError naming the file. 16-bit images keep their high byte.

:func:`check_frame_image` checks a frame image without decoding it: it reads only the header and
the last bytes of a JPEG (the image size, the bit depth and the end marker), and walks a PNG's
chunks checking their CRCs (no decompression), so a truncated or damaged file fails here, before
libpng prints a line of its own; other formats are decoded once.
"""

import struct
import zlib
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


def write_png(path, image: np.ndarray):
    """Encode ``image`` (uint8 gray or BGR, or 16-bit) as PNG and write it atomically to ``path``
    (nothing is left behind on failure); returns the path."""
    import cv2
    from .base import atomic_write
    ok, buf = cv2.imencode(".png", np.asarray(image))
    if not ok:
        raise FileFormatError(path, None, "cv2.imencode could not encode the image as PNG")
    return atomic_write(path, buf.tobytes())


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic), which carry the size
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
#: bytes of a JPEG's head searched for its start-of-frame segment, and of its tail for the end marker
JPEG_HEAD_BYTES = 1 << 20
JPEG_TAIL_BYTES = 4096


def _png_header(path, fh, size):
    """(width, height, bit depth) of a PNG whose first 8 bytes were its signature; every chunk's
    CRC is checked on the way to IEND (no decompression), so a truncated or damaged file fails
    here and not inside libpng, which would print its own line on stderr."""
    head = fh.read(25)
    if len(head) < 25 or head[4:8] != b"IHDR":
        raise FileFormatError(path, None, "not a readable image (PNG without an IHDR header)")
    width, height, depth = struct.unpack(">IIB", head[8:17])
    fh.seek(8)
    while True:
        hdr = fh.read(8)
        if len(hdr) < 8:
            raise FileFormatError(path, None, "not a readable image (PNG cut short: no IEND chunk at its end)")
        length, kind = int.from_bytes(hdr[:4], "big"), hdr[4:]
        body = fh.read(length + 4)
        if len(body) < length + 4:
            raise FileFormatError(path, None, "not a readable image (PNG cut short: no IEND chunk at its end)")
        if zlib.crc32(kind + body[:length]) != int.from_bytes(body[length:], "big"):
            raise FileFormatError(path, None, f"not a readable image (PNG chunk {kind.decode('latin-1')!r} "
                                              f"damaged: CRC mismatch)")
        if kind == b"IEND":
            return width, height, depth


def _jpeg_header(path, fh, size):
    """(width, height, bit depth) of a JPEG whose first 2 bytes were its SOI marker."""
    data = fh.read(JPEG_HEAD_BYTES)
    i = 0
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise FileFormatError(path, None, "not a readable image (damaged JPEG marker)")
        marker = data[i + 1]
        if marker == 0xFF:                    # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in _JPEG_SOF:
            if i + 9 > len(data):
                break
            depth, height, width = struct.unpack(">BHH", data[i + 4:i + 9])
            fh.seek(max(0, size - JPEG_TAIL_BYTES))
            if b"\xff\xd9" not in fh.read():
                raise FileFormatError(path, None, "not a readable image (JPEG cut short: no end-of-image marker)")
            return width, height, depth
        if marker == 0xDA or length < 2:      # scan data before any frame header
            break
        i += 2 + length
    raise FileFormatError(path, None, "not a readable image (JPEG without a frame header)")


def check_frame_image(path, width, height):
    """FileFormatError naming ``path`` unless it is an image file of ``width`` × ``height``
    pixels, 8 bits per channel, that is not cut short (PNG: header and chunk CRCs; JPEG: header
    and end marker; other formats: decoded with OpenCV)."""
    p = Path(path)
    if p.is_dir():
        raise FileFormatError(path, None, "is a directory, expected a frame image")
    if not p.is_file():
        raise FileFormatError(path, None, "no such frame image" if not p.exists() else "not a regular file")
    try:
        size = p.stat().st_size
        if size == 0:
            raise FileFormatError(path, None, "frame image is empty (0 bytes)")
        with open(p, "rb") as fh:
            sig = fh.read(8)
            if sig == PNG_SIGNATURE:
                w, h, depth = _png_header(path, fh, size)
            elif sig[:2] == b"\xff\xd8":
                fh.seek(2)
                w, h, depth = _jpeg_header(path, fh, size)
            else:
                w, h, depth = _decoded_size(path, p)
    except OSError as e:
        raise FileFormatError(path, None, f"cannot read the frame image ({e.strerror or e})") from None
    if depth != 8 and not (sig == PNG_SIGNATURE and depth < 8):
        raise FileFormatError(path, None, f"expected an 8-bit image, got {depth} bits per channel")
    if (w, h) != (width, height):
        raise FileFormatError(path, None, f"image is {w}×{h}, the camera model says {width}×{height}")


def _decoded_size(path, p):
    """(width, height, bits) of an image in another format, decoded from its bytes (no OpenCV
    warning on stderr for a file it cannot read)."""
    import cv2
    img = cv2.imdecode(np.fromfile(str(p), np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileFormatError(path, None, "not a readable image (not a format OpenCV decodes)")
    return img.shape[1], img.shape[0], 8 * img.dtype.itemsize
