"""Point clouds: PLY, PCD and NPY, read into one :class:`PointCloudData` in metres and written
from arrays, the format chosen by the suffix (``.ply``, ``.pcd``, ``.npy``).

* **PLY** (read): ``ascii``, ``binary_little_endian`` and ``binary_big_endian``; the ``vertex``
  element's ``x``/``y``/``z`` (any numeric type), an optional confidence (the first of
  ``confidence``, ``quality``, ``scalar_*``) and ``red``/``green``/``blue`` (uchar, or floats in
  0..1). Other properties (normals) and other elements (faces, edges, before or after the
  vertices) are skipped. A ``comment units mm`` (or ``m``) line declares the unit.
  (Write): ``binary_little_endian``, ``comment units m``, ``double x y z``, ``float confidence``,
  ``uchar red green blue``.
* **PCD** (read): ``DATA ascii`` and ``DATA binary``; ``FIELDS x y z`` plus any others (the
  confidence as for PLY; colours from a packed ``rgb``/``rgba`` field, PCL's float or
  Open3D's uint32 flavour). ``DATA binary_compressed`` (LZF) is refused with a clear error.
  (Write): ``DATA binary``, ``x y z`` as F 4 (float32, 0.06 µm at 1 m: the form PCL and Open3D
  write; Open3D's legacy reader misreads F 8), ``confidence`` F 4, ``rgb`` U 4 packed.
* **NPY**: an (N, 3) array of x y z, or (N, 4) with the confidence as the 4th column
  (numeric, not an object array). Colours cannot be stored in NPY.

Rows with a non-finite coordinate are dropped and counted (:attr:`PointCloudData.n_dropped`):
a stereo reconstruction writes none, but other tools write NaN for invalid pixels (an
organized PCD keeps its W×H grid that way). A missing or unreadable file, a bad header, a
truncated binary body, a wrong NPY shape or a coordinate beyond 1e4 m (wrong units?) raise
:class:`pipelines.errors.FileFormatError` naming the file and, where there is one, the line.
A file may hold zero points; whether that is enough is for its user to say.
"""

import io as _io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from .base import UNIT_SCALE, atomic_write, check_coordinates, check_writable_coordinates, npy_bytes, read_bytes

#: point-cloud file types, by suffix
CLOUD_SUFFIXES = (".ply", ".pcd", ".npy")
#: property / field names read as the per-point confidence, in order of preference (then ``scalar_*``)
CONFIDENCE_NAMES = ("confidence", "quality")


@dataclass
class PointCloudData:
    """A point cloud in metres: ``points`` (N, 3) float64, ``confidence`` (N,) float64 or None,
    ``colors`` (N, 3) uint8 (RGB) or None; ``n_dropped`` rows of the file had a non-finite
    coordinate and were left out."""

    points: np.ndarray
    confidence: np.ndarray = None
    colors: np.ndarray = None
    n_dropped: int = 0

    def __len__(self):
        return len(self.points)


# --------------------------------------------------------------------------- shared
def _confidence_name(names):
    for c in CONFIDENCE_NAMES:
        if c in names:
            return c
    return next((n for n in names if n.startswith("scalar_")), None)


def _finish(path, xyz, conf, colors, units):
    """Scale to metres, drop non-finite rows, check the coordinates' range."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3) * UNIT_SCALE[units]
    ok = np.all(np.isfinite(xyz), axis=1)
    n_dropped = int(np.count_nonzero(~ok))
    xyz = np.ascontiguousarray(xyz[ok])
    if conf is not None:
        conf = np.asarray(conf, dtype=np.float64)[ok]
        if not np.all(np.isfinite(conf)):
            raise FileFormatError(path, None, "confidence: contains NaN or infinity on a point with finite "
                                              "coordinates")
    if colors is not None:
        colors = np.ascontiguousarray(colors[ok])
    check_coordinates(path, None, xyz, "point coordinates")
    return PointCloudData(xyz, conf, colors, n_dropped)


def _units(path, declared, units):
    """The unit to apply: the caller's, the file's declaration, else metres; a conflict is an error."""
    for u, who in ((declared, "the file declares"), (units, "units")):
        if u is not None and u not in UNIT_SCALE:
            raise FileFormatError(path, None, f"{who} {u!r}: expected one of {sorted(UNIT_SCALE)}")
    if declared is not None and units is not None and declared != units:
        raise FileFormatError(path, None, f"the file declares units {declared!r} but {units!r} was asked for")
    return units or declared or "m"


def _as_colors(values, is_float):
    """(N, 3) colour values as uint8: uchar as they are, floats in 0..1 scaled by 255."""
    v = np.asarray(values, dtype=np.float64)
    if is_float:
        v = v * 255.0
    return np.clip(np.round(np.nan_to_num(v)), 0, 255).astype(np.uint8)


def _unpack_rgb(values):
    """Packed 0x00RRGGBB (uint32 values) to (N, 3) uint8 RGB."""
    v = np.asarray(values).astype(np.uint32)
    return np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], axis=1).astype(np.uint8)


def _split_header(path, data, end_token, what):
    """(header lines as (line number, text), offset of the body) for a header ending with the
    line that starts with ``end_token``."""
    lines, pos, n = [], 0, 0
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0:
            raise FileFormatError(path, None, f"bad {what} header: no {end_token.decode()!r} line "
                                              f"(the header ends after {n} lines)")
        n += 1
        try:
            text = data[pos:nl].decode("ascii").strip()
        except UnicodeDecodeError:
            raise FileFormatError(path, n, f"bad {what} header: not ASCII text") from None
        pos = nl + 1
        lines.append((n, text))
        if text.split()[:1] == [end_token.decode()]:
            return lines, pos
        if n > 10000:
            raise FileFormatError(path, None, f"bad {what} header: no {end_token.decode()!r} line in 10000 lines")


def _ascii_rows(path, body, first_line, n_rows, n_cols, what):
    """The first ``n_rows`` non-empty lines of ``body`` as an (n_rows, n_cols) float array ('nan'
    and 'inf' parse; they are dropped later), and the lines used."""
    lines = body.decode("ascii", errors="replace").splitlines()
    rows, used = [], 0
    for k, raw in enumerate(lines):
        if len(rows) == n_rows:
            break
        used = k + 1
        s = raw.split()
        if not s:
            continue
        if len(s) != n_cols:
            raise FileFormatError(path, first_line + k, f"{what}: expected {n_cols} values, got {len(s)}")
        rows.append(s)
    if len(rows) < n_rows:
        raise FileFormatError(path, None, f"truncated: the header declares {n_rows} {what} rows, "
                                          f"the file has {len(rows)}")
    try:
        return np.array(rows, dtype=np.float64).reshape(n_rows, n_cols), used
    except ValueError:
        for k, r in enumerate(rows):
            for tok in r:
                try:
                    float(tok)
                except ValueError:
                    raise FileFormatError(path, None, f"{what} row {k + 1}: expected a number, "
                                                      f"got {tok!r}") from None
        raise


# --------------------------------------------------------------------------- PLY
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


def _binary_records(path, data, dt, n, offset, what):
    """The ``n`` records of dtype ``dt`` from byte ``offset`` of ``data`` (a structured array
    viewing the bytes); a truncated body is one error naming ``what`` (vertices, points)."""
    need = n * dt.itemsize
    if offset + need > len(data):
        raise FileFormatError(path, None, f"truncated: the header declares {n} {what} of {dt.itemsize} bytes "
                                          f"({need} bytes), the file has {max(len(data) - offset, 0)} bytes for them")
    return np.frombuffer(data, dt, n, offset)


def _ply_header(path, data):
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        raise FileFormatError(path, 1, "bad PLY header: the file must start with a line 'ply'")
    lines, offset = _split_header(path, data, b"end_header", "PLY")
    fmt, units, elements = None, None, []
    for n, text in lines[1:-1]:
        tok = text.split()
        if not tok:
            continue
        key = tok[0]
        if key == "format":
            if len(tok) != 3 or tok[1] not in _PLY_FORMATS:
                raise FileFormatError(path, n, f"bad PLY header: format {' '.join(tok[1:])!r}, expected one of "
                                               f"{', '.join(_PLY_FORMATS)} and a version")
            fmt = tok[1]
        elif key == "comment":
            if len(tok) >= 3 and tok[1] == "units":
                units = tok[2]
        elif key == "obj_info":
            continue
        elif key == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise FileFormatError(path, n, f"bad PLY header: expected 'element NAME COUNT', got {text!r}")
            elements.append({"name": tok[1], "count": int(tok[2]), "props": [], "line": n})
        elif key == "property":
            if not elements:
                raise FileFormatError(path, n, "bad PLY header: a property before any element")
            if len(tok) == 3 and tok[1] in _PLY_TYPES:
                elements[-1]["props"].append((tok[2], _PLY_TYPES[tok[1]], None))
            elif len(tok) == 5 and tok[1] == "list" and tok[2] in _PLY_TYPES and tok[3] in _PLY_TYPES:
                elements[-1]["props"].append((tok[4], _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]]))
            else:
                raise FileFormatError(path, n, f"bad PLY header: expected 'property TYPE NAME' or 'property list "
                                               f"COUNT_TYPE ITEM_TYPE NAME' with PLY types, got {text!r}")
        else:
            raise FileFormatError(path, n, f"bad PLY header: unknown keyword {key!r}")
    if fmt is None:
        raise FileFormatError(path, None, "bad PLY header: no 'format' line")
    return fmt, units, elements, offset, lines[-1][0] + 1


def _skip_binary_element(path, data, pos, el, endian):
    """The offset after element ``el``'s binary rows starting at ``pos`` (lists walked row by row)."""
    if all(p[2] is None for p in el["props"]):
        return pos + el["count"] * np.dtype([(p[0], endian + p[1]) for p in el["props"]]).itemsize
    for _ in range(el["count"]):
        for name, typ, count_type in el["props"]:
            if count_type is None:
                pos += np.dtype(typ).itemsize
            else:
                cdt = np.dtype(endian + count_type)
                if pos + cdt.itemsize > len(data):
                    raise FileFormatError(path, None, f"truncated: the file ends inside element {el['name']!r}")
                k = int(np.frombuffer(data, cdt, 1, pos)[0])
                pos += cdt.itemsize + k * np.dtype(typ).itemsize
    return pos


def _read_ply(path, data, units):
    fmt, declared, elements, offset, body_line = _ply_header(path, data)
    units = _units(path, declared, units)
    vertex = next((e for e in elements if e["name"] == "vertex"), None)
    if vertex is None:
        raise FileFormatError(path, None, "bad PLY header: no 'element vertex' (expected a point cloud)")
    names = [p[0] for p in vertex["props"]]
    missing = [c for c in "xyz" if c not in names]
    if missing:
        word = "property" if len(missing) == 1 else "properties"
        raise FileFormatError(path, vertex["line"], f"element vertex has no {word} "
                                                    f"{', '.join(missing)} (expected x, y, z)")
    if any(p[2] is not None for p in vertex["props"]):
        raise FileFormatError(path, vertex["line"], "element vertex has a list property; expected scalar "
                                                    "properties only")
    n = vertex["count"]
    before = elements[:elements.index(vertex)]
    if fmt == "ascii":
        body = data[offset:]
        line = body_line
        if before:                                     # one line per row, whatever its lists
            lines, k = body.split(b"\n"), 0
            for el in before:
                skipped = 0
                while skipped < el["count"]:
                    if k >= len(lines):
                        raise FileFormatError(path, None, f"truncated: the file ends inside element {el['name']!r}")
                    skipped += bool(lines[k].strip())
                    k += 1
            body, line = b"\n".join(lines[k:]), line + k
        table, _ = _ascii_rows(path, body, line, n, len(names), "vertex")
        col = {name: table[:, i] for i, name in enumerate(names)}
    else:
        endian = _PLY_FORMATS[fmt]
        pos = offset
        for el in before:
            pos = _skip_binary_element(path, data, pos, el, endian)
        rec = _binary_records(path, data, np.dtype([(p[0], endian + p[1]) for p in vertex["props"]]), n, pos,
                              "vertices")
        col = {name: rec[name] for name in names}
    xyz = np.stack([col["x"], col["y"], col["z"]], axis=1)
    cname = _confidence_name(names)
    conf = col[cname] if cname else None
    colors = None
    if all(c in names for c in ("red", "green", "blue")):
        types = {p[0]: p[1] for p in vertex["props"]}
        colors = _as_colors(np.stack([col["red"], col["green"], col["blue"]], axis=1), types["red"].startswith("f"))
    return _finish(path, xyz, conf, colors, units)


def _write_ply(path, P, conf, colors):
    props = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if conf is not None:
        props.append(("confidence", "<f4"))
    if colors is not None:
        props += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(len(P), dtype=props)
    rec["x"], rec["y"], rec["z"] = P[:, 0], P[:, 1], P[:, 2]
    if conf is not None:
        rec["confidence"] = conf
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    ply_name = {"<f8": "double", "<f4": "float", "u1": "uchar"}
    head = ["ply", "format binary_little_endian 1.0", "comment written by ambfpp", "comment units m",
            f"element vertex {len(P)}"] + [f"property {ply_name[t]} {n}" for n, t in props] + ["end_header"]
    return atomic_write(path, ("\n".join(head) + "\n").encode("ascii") + rec.tobytes())


# --------------------------------------------------------------------------- PCD
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def _pcd_header(path, data):
    lines, offset = _split_header(path, data, b"DATA", "PCD")
    head, where = {}, {}
    for n, text in lines:
        tok = text.split()
        if not tok or tok[0].startswith("#"):
            continue
        if tok[0] not in _PCD_KEYS:
            raise FileFormatError(path, n, f"bad PCD header: unknown keyword {tok[0]!r} (expected one of "
                                           f"{', '.join(_PCD_KEYS)})")
        head[tok[0]], where[tok[0]] = tok[1:], n
    if "FIELDS" not in head:
        raise FileFormatError(path, None, "bad PCD header: no FIELDS line")
    fields = head["FIELDS"]
    nf = len(fields)
    counts = head.get("COUNT", ["1"] * nf)
    for key, values in (("SIZE", head.get("SIZE")), ("TYPE", head.get("TYPE")), ("COUNT", counts)):
        if values is None:
            raise FileFormatError(path, None, f"bad PCD header: no {key} line")
        if len(values) != nf:
            raise FileFormatError(path, where.get(key), f"bad PCD header: {key} has {len(values)} entries for "
                                                        f"{nf} FIELDS")
    dtypes = []
    for f, s, t, c in zip(fields, head["SIZE"], head["TYPE"], counts):
        code = {"F": "f", "I": "i", "U": "u"}.get(t)
        if code is None or s not in ("1", "2", "4", "8") or (code == "f" and s not in ("4", "8")) \
                or not c.isdigit() or int(c) < 1:
            raise FileFormatError(path, where["TYPE"], f"bad PCD header: field {f!r} has SIZE {s} TYPE {t} COUNT {c} "
                                                       "(expected TYPE F/I/U, SIZE 1/2/4/8, COUNT ≥ 1)")
        dtypes.append((f, "<" + code + s, int(c)))
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise FileFormatError(path, where["FIELDS"], f"PCD FIELDS has no {', '.join(missing)} (expected x y z)")
    if "POINTS" in head:
        key, values = "POINTS", head["POINTS"]
    elif "WIDTH" in head and "HEIGHT" in head:
        key, values = "WIDTH", [str(int(head["WIDTH"][0]) * int(head["HEIGHT"][0]))] \
            if head["WIDTH"][0].isdigit() and head["HEIGHT"][0].isdigit() else head["WIDTH"]
    else:
        raise FileFormatError(path, None, "bad PCD header: no POINTS (or WIDTH and HEIGHT) line")
    if len(values) != 1 or not values[0].isdigit():
        raise FileFormatError(path, where.get(key), f"bad PCD header: {key} {' '.join(values)!r}, expected a count")
    mode = head["DATA"][0] if head["DATA"] else ""
    if mode == "binary_compressed":
        raise FileFormatError(path, where["DATA"], "DATA binary_compressed (LZF) is not supported: save the cloud "
                                                   "with DATA binary or ascii (e.g. pcl_convert_pcd_ascii_binary, "
                                                   "or open3d write_point_cloud(..., compressed=False))")
    if mode not in ("ascii", "binary"):
        raise FileFormatError(path, where["DATA"], f"bad PCD header: DATA {mode!r}, expected ascii or binary")
    return dtypes, int(values[0]), mode, offset, where["DATA"] + 1


def _read_pcd(path, data, units):
    dtypes, n, mode, offset, body_line = _pcd_header(path, data)
    units = _units(path, None, units)
    names = [d[0] for d in dtypes]
    if mode == "ascii":
        ncols = sum(d[2] for d in dtypes)
        table, _ = _ascii_rows(path, data[offset:], body_line, n, ncols, "point")
        col, k = {}, 0
        for name, typ, c in dtypes:
            col[name] = table[:, k] if c == 1 else table[:, k:k + c]
            if name in ("rgb", "rgba") and c == 1:
                col[name] = (table[:, k].astype(np.float32).view(np.uint32) if typ[1] == "f"
                             else np.nan_to_num(table[:, k]).astype(np.uint64))
            k += c
    else:
        rec = _binary_records(path, data, np.dtype([(name, typ) if c == 1 else (name, typ, (c,))
                                                    for name, typ, c in dtypes]), n, offset, "points")
        col = {name: rec[name] for name in names}
        for name in ("rgb", "rgba"):
            if name in col and col[name].dtype == np.float32:
                col[name] = col[name].view(np.uint32)
    for c in "xyz":
        if np.ndim(col[c]) != 1:
            raise FileFormatError(path, None, f"PCD field {c!r} has COUNT > 1, expected one value per point")
    xyz = np.stack([col["x"], col["y"], col["z"]], axis=1)
    cname = _confidence_name(names)
    conf = col[cname] if cname and np.ndim(col[cname]) == 1 else None
    rgb = next((c for c in ("rgb", "rgba") if c in col and np.ndim(col[c]) == 1), None)
    colors = _unpack_rgb(col[rgb]) if rgb else None
    return _finish(path, xyz, conf, colors, units)


def _write_pcd(path, P, conf, colors):
    # float32 x y z: the form PCL and Open3D write; Open3D's legacy reader turns F 8 into zeros
    fields = [("x", "<f4", "4", "F"), ("y", "<f4", "4", "F"), ("z", "<f4", "4", "F")]
    if conf is not None:
        fields.append(("confidence", "<f4", "4", "F"))
    if colors is not None:
        fields.append(("rgb", "<u4", "4", "U"))
    rec = np.empty(len(P), dtype=[(f[0], f[1]) for f in fields])
    rec["x"], rec["y"], rec["z"] = P[:, 0], P[:, 1], P[:, 2]
    if conf is not None:
        rec["confidence"] = conf
    if colors is not None:
        c = colors.astype(np.uint32)
        rec["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    head = ["# .PCD v0.7 - Point Cloud Data file format (written by ambfpp, metres)", "VERSION 0.7",
            "FIELDS " + " ".join(f[0] for f in fields), "SIZE " + " ".join(f[2] for f in fields),
            "TYPE " + " ".join(f[3] for f in fields), "COUNT " + " ".join("1" for _ in fields),
            f"WIDTH {len(P)}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {len(P)}", "DATA binary"]
    return atomic_write(path, ("\n".join(head) + "\n").encode("ascii") + rec.tobytes())


# --------------------------------------------------------------------------- NPY
def _read_npy(path, data, units):
    units = _units(path, None, units)
    try:
        a = np.load(_io.BytesIO(data), allow_pickle=False)
    except ValueError as e:
        raise FileFormatError(path, None, f"not a numeric NPY array ({e})") from None
    except Exception as e:                                    # noqa: BLE001 - numpy raises many kinds on bad bytes
        raise FileFormatError(path, None, f"not an NPY file ({type(e).__name__}: {e})") from None
    if not isinstance(a, np.ndarray) or a.dtype.kind not in "fiu":
        raise FileFormatError(path, None, f"expected a numeric array, got dtype {getattr(a, 'dtype', type(a))}")
    if a.ndim != 2 or a.shape[1] not in (3, 4):
        raise FileFormatError(path, None, f"array shape {a.shape}: expected (N, 3) x y z or (N, 4) x y z confidence")
    return _finish(path, a[:, :3], a[:, 3] if a.shape[1] == 4 else None, None, units)


def _write_npy(path, P, conf, colors):
    if colors is not None:
        raise FileFormatError(path, None, "cannot write colours to NPY (it holds x y z [confidence]); write .ply "
                                          "or .pcd to keep them")
    a = P if conf is None else np.column_stack([P, conf])
    return atomic_write(path, npy_bytes(np.ascontiguousarray(a, dtype=np.float64)))


_READERS = {".ply": _read_ply, ".pcd": _read_pcd, ".npy": _read_npy}
_WRITERS = {".ply": _write_ply, ".pcd": _write_pcd, ".npy": _write_npy}


def _suffix(path):
    s = Path(path).suffix.lower()
    if s not in CLOUD_SUFFIXES:
        raise FileFormatError(path, None, f"unknown point-cloud type {Path(path).suffix!r} (expected one of "
                                          f"{', '.join(CLOUD_SUFFIXES)})")
    return s


def read_cloud(path, units: str = None) -> PointCloudData:
    """Read a point cloud (PLY, PCD or NPY, by suffix) into :class:`PointCloudData` in metres.

    units: the unit of the file's coordinates, 'm' or 'mm'; None takes a PLY's ``comment units``
    declaration, else metres (an explicit unit that contradicts the declaration is an error).
    Rows with a non-finite coordinate are dropped and counted in ``n_dropped``. Raises
    FileFormatError naming the file (see the module docstring).
    """
    s = _suffix(path)
    data = read_bytes(path)
    if not data:
        raise FileFormatError(path, None, f"empty file, expected a {s[1:].upper()} point cloud")
    return _READERS[s](path, data, units)


def write_cloud(path, points, confidence=None, colors=None):
    """Write a point cloud in metres (format by suffix: binary little-endian PLY with ``comment
    units m``, binary PCD, or NPY (N, 3)/(N, 4)); :func:`read_cloud` reads it back exactly for
    PLY and NPY (float64 coordinates), to float32 for PCD; a PLY/PCD confidence is float32.

    points: (N, 3) metres, finite and within 1e4 m; confidence: (N,) or None; colors: (N, 3)
    RGB, uint8 or integers 0..255 (not for NPY), or None. Returns the path.
    """
    s = _suffix(path)
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise FileFormatError(path, None, f"cannot write points of shape {P.shape}: expected (N, 3)")
    check_writable_coordinates(path, P, "points")
    if confidence is not None:
        confidence = np.asarray(confidence, dtype=np.float64).reshape(-1)
        if len(confidence) != len(P) or not np.all(np.isfinite(confidence)):
            raise FileFormatError(path, None, f"cannot write confidence: expected {len(P)} finite values, got "
                                              f"{len(confidence)}")
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != (len(P), 3) or c.dtype.kind not in "iu" or (c.size and (c.min() < 0 or c.max() > 255)):
            raise FileFormatError(path, None, f"cannot write colours: expected ({len(P)}, 3) integers 0..255, got "
                                              f"shape {c.shape} dtype {c.dtype}")
        colors = c.astype(np.uint8)
    return _WRITERS[s](path, P, confidence, colors)
