"""What every reader and writer of :mod:`pipelines.io` shares, written once.

* :func:`atomic_write`: a temporary file beside the target, renamed into place; the final file
  gets the mode an ordinary ``open()`` would give (``0o666 & ~umask``); a full disk (or any other
  OS error) is one :class:`FileFormatError` naming the path, with no final and no temporary file.
* :func:`read_text`: the text of a file, or one FileFormatError for a missing file, a directory,
  a binary file or bytes that are not UTF-8 (with the line where they start).
* :func:`parse_float`, :func:`check_coordinates`: numbers that are finite and physically
  possible (|coordinate| ≤ :data:`MAX_ABS_COORDINATE_M`).
* :func:`check_name`: a name that becomes a file or folder name is a plain name
  (:data:`PLAIN_NAME`): letters, digits, ``_``, ``.``, ``-``; never a path, never ``.``/``..``.
"""

import errno
import math
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from .. import geometry
from ..errors import FileFormatError

#: length units a file may declare, in metres
UNIT_SCALE = {"m": 1.0, "mm": 1e-3}
#: largest |coordinate| (metres) any reader accepts (one limit for the toolkit, see geometry)
MAX_ABS_COORDINATE_M = geometry.MAX_ABS_COORDINATE_M
#: a plain name: what a camera key or an object name may be, since it becomes a file or folder name
PLAIN_NAME = re.compile(r"[A-Za-z0-9_.-]+")
#: bytes looked at to tell a binary file from a text file
_SNIFF_BYTES = 8192


# --------------------------------------------------------------------------- writing
def _umask():
    """The process umask, read without changing it where /proc allows (Linux), else by setting
    and restoring it."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_error(path, e):
    """The one-line FileFormatError for an OSError met while writing ``path``."""
    reason = e.strerror or str(e) or type(e).__name__
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        reason = f"{reason} (disk full); nothing was written"
    return FileFormatError(path, None, f"cannot write: {reason}")


def npy_bytes(a):
    """The bytes of the .npy file of array ``a`` (no pickles), for :func:`atomic_write`."""
    import io
    buf = io.BytesIO()
    np.save(buf, np.asarray(a), allow_pickle=False)
    return buf.getvalue()


def atomic_write(path, data):
    """Write ``data`` (str, written as UTF-8, or bytes) to ``path`` through a temporary file in
    the same folder and a rename, so a reader never sees half a file.

    path: the target (its folder is created). The final file's mode is ``0o666 & ~umask``, as
    ``open()`` would make it (mkstemp alone makes 0600). Returns the path. Any OSError (disk
    full, read-only file system, permission, a directory in the way) raises FileFormatError
    naming the path; the temporary file is removed and an existing target is left as it was.
    """
    path = Path(path)
    if path.is_dir():
        raise FileFormatError(path, None, "cannot write: is a directory, expected a file")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise write_error(path, e) from None
    try:
        try:
            os.fchmod(fd, 0o666 & ~_umask())
        except OSError:
            pass                               # a file system without modes (e.g. FAT): keep mkstemp's
        if isinstance(data, str):
            data = data.encode("utf-8")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise write_error(path, e) from None
        raise
    return path


# --------------------------------------------------------------------------- reading
def read_bytes(path):
    """The bytes of a file. A missing file, a directory or an unreadable file raises
    FileFormatError naming the path."""
    p = Path(path)
    try:
        return p.read_bytes()
    except IsADirectoryError:
        raise FileFormatError(path, None, "is a directory, expected a file") from None
    except OSError as e:
        raise FileFormatError(path, None, e.strerror or str(e)) from None


def read_text(path, what="text"):
    """The text of a UTF-8 file (a leading BOM is dropped).

    A missing file, a directory, a binary file (NUL bytes) or bytes that are not UTF-8 raise
    FileFormatError naming the path (and the line where undecodable bytes start); ``what``
    names the expected content in the message (e.g. 'a TUM pose file').
    """
    data = read_bytes(path)
    if b"\0" in data[:_SNIFF_BYTES]:
        raise FileFormatError(path, None, f"a binary file, expected {what}")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise FileFormatError(path, line, f"not UTF-8 text (byte {e.start}), expected {what}") from None


def read_lines(path, what="text"):
    """The lines of a text file (see :func:`read_text`)."""
    return read_text(path, what).splitlines()


def content_lines(path, what="text"):
    """(line number, stripped text) of the non-empty lines of a text file that are not
    ``#`` comments."""
    out = []
    for n, s in enumerate(read_lines(path, what), 1):
        s = s.strip()
        if s and not s.startswith("#"):
            out.append((n, s))
    return out


# --------------------------------------------------------------------------- values
def parse_float(path, lineno, text, what):
    """``text`` as a finite float, else FileFormatError (file, line, ``what``: expected ...)."""
    try:
        value = float(text)
    except ValueError:
        raise FileFormatError(path, lineno, f"{what}: expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise FileFormatError(path, lineno, f"{what}: expected a finite number, got {text!r}")
    return value


def check_writable_coordinates(path, P, what):
    """``P`` as float64, or FileFormatError naming ``path`` when a coordinate (m) is not finite or
    beyond :data:`MAX_ABS_COORDINATE_M` (nothing is written)."""
    P = np.asarray(P, dtype=np.float64)
    if P.size and (not np.all(np.isfinite(P)) or np.abs(P).max() > MAX_ABS_COORDINATE_M):
        raise FileFormatError(path, None, f"cannot write {what}: a coordinate is not finite or beyond "
                                          f"{MAX_ABS_COORDINATE_M:g} m")
    return P


def check_coordinates(path, line, values, what, limit=MAX_ABS_COORDINATE_M):
    """Raise FileFormatError when a coordinate (metres) is not finite or beyond ``limit``."""
    a = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise FileFormatError(path, line, f"{what}: contains NaN or infinity")
    if a.size and np.abs(a).max() > limit:
        raise FileFormatError(path, line, f"{what}: |coordinate| {np.abs(a).max():.6g} m is beyond {limit:g} m "
                                          "(physically impossible; wrong units?)")
    return a


def is_plain_name(value):
    """True for a plain name (:data:`PLAIN_NAME`, not '.' or '..')."""
    return isinstance(value, str) and PLAIN_NAME.fullmatch(value) is not None and value not in (".", "..")


def check_name(path, key, value, what="name"):
    """``value`` if it is a plain name, else FileFormatError naming the file and the key: a
    name that becomes a file or folder name must never be a path."""
    if not is_plain_name(value):
        raise FileFormatError(path, None, f"{key}: expected a plain {what} (letters, digits, '_', '.', '-'; "
                                          f"not a path, not '.' or '..'), got {value!r}")
    return value


def plain(x):
    """numpy scalars/arrays to plain Python (recursively), for YAML and JSON."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    return x
