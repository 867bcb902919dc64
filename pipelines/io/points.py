"""Point CSV files.

* Paired 3-D points: header ``src_x,src_y,src_z,dst_x,dst_y,dst_z[,group]`` (columns in any
  order, others ignored), one pair per row (:func:`read_point_pairs`, :func:`write_point_pairs`).
* Points: header ``x,y,z`` (:func:`read_points`, :func:`write_points`).

Metres unless a comment line ``# units: mm`` (or ``m``) comes before the header; a points CSV
may name its frame in ``# frame: NAME`` (:func:`read_points_frame`); other ``#`` lines are
comments. Every coordinate must be finite and within 1e4 m; a problem raises
FileFormatError naming the file, the line and what was expected.
"""

import csv
import io as _io
from dataclasses import dataclass

import numpy as np

from ..errors import FileFormatError
from .base import (UNIT_SCALE, atomic_write, check_coordinates, check_writable_coordinates, is_plain_name,
                   parse_float, read_lines)

PAIR_COLUMNS = ("src_x", "src_y", "src_z", "dst_x", "dst_y", "dst_z")
POINT_COLUMNS = ("x", "y", "z")


@dataclass
class PointPairs:
    """Paired points in metres: ``src`` (N, 3), ``dst`` (N, 3), ``group`` (N,) labels or None."""

    src: np.ndarray
    dst: np.ndarray
    group: np.ndarray = None

    def __len__(self):
        return len(self.src)


def read_length_table(path, columns, label_column=None, unique_labels=False):
    """Read a CSV of lengths: '#' comments, an optional ``# units: mm|m`` comment before the
    header, a header naming at least ``columns`` (any order, other columns ignored), and
    rows of numbers. Returns (values (N, len(columns)) in metres, labels list or None); the
    labels are the ``label_column`` strings when the header has that column. With
    ``unique_labels`` (labels that name things, e.g. model points) a label given twice is a
    FileFormatError naming both lines."""
    units, body = "m", []
    for lineno, raw in enumerate(read_lines(path, "a CSV table"), 1):
        s = raw.strip()
        if s.startswith("#"):
            key, _, value = s[1:].partition(":")
            if key.strip().lower() == "units":
                units = value.strip()
                if units not in UNIT_SCALE:
                    raise FileFormatError(path, lineno, f"units: expected one of {sorted(UNIT_SCALE)}, got {units!r}")
            continue
        if s:
            body.append((lineno, raw))
    expected = ",".join(columns) + (f"[,{label_column}]" if label_column else "")
    if not body:
        raise FileFormatError(path, None, f"empty: expected a header {expected}")
    head_line, head = body[0]
    header = [h.strip() for h in next(csv.reader([head]))]
    missing = [c for c in columns if c not in header]
    if missing:
        raise FileFormatError(path, head_line, f"header is missing column(s) {', '.join(missing)} "
                              f"(expected {expected}, got {','.join(header)})")
    cols = [header.index(c) for c in columns]
    lcol = header.index(label_column) if label_column in header else None
    values, labels, first_line = [], [], {}
    scale = UNIT_SCALE[units]
    for lineno, raw in body[1:]:
        row = next(csv.reader([raw]))
        if len(row) != len(header):
            raise FileFormatError(path, lineno, f"expected {len(header)} fields ({','.join(header)}), got {len(row)}")
        v = [parse_float(path, lineno, row[c].strip(), columns[k]) for k, c in enumerate(cols)]
        check_coordinates(path, lineno, np.array(v) * scale, ",".join(columns))
        values.append(v)
        if lcol is not None:
            label = row[lcol].strip()
            if not label:
                raise FileFormatError(path, lineno, f"{label_column}: expected a label, got an empty field")
            if unique_labels and label in first_line:
                raise FileFormatError(path, lineno, f"{label_column} {label!r} given twice (first on line "
                                      f"{first_line[label]}): each {label_column} must be unique")
            first_line.setdefault(label, lineno)
            labels.append(label)
    if not values:
        raise FileFormatError(path, None, "no data rows after the header")
    return np.array(values) * scale, (labels if lcol is not None else None)


def read_point_pairs(path):
    """Read a paired-point CSV (header ``src_x,src_y,src_z,dst_x,dst_y,dst_z[,group]``) into
    :class:`PointPairs` in metres; groups are kept as strings in order of appearance."""
    v, groups = read_length_table(path, PAIR_COLUMNS, "group")
    return PointPairs(v[:, :3], v[:, 3:], np.array(groups) if groups is not None else None)


def read_points(path):
    """Read a points CSV (header ``x,y,z``, other columns ignored) into an (N, 3) array in
    metres; ``# units: mm`` before the header declares millimetres."""
    return read_length_table(path, POINT_COLUMNS)[0]


def read_points_frame(path):
    """The frame a points CSV declares in a ``# frame: NAME`` comment before its header (as
    :func:`write_points` writes it), or None when it declares none. A name that is not a plain
    name is a FileFormatError naming the line."""
    for lineno, raw in enumerate(read_lines(path, "a CSV table"), 1):
        s = raw.strip()
        if s and not s.startswith("#"):
            return None
        key, _, value = s[1:].partition(":")
        if key.strip().lower() == "frame":
            if not is_plain_name(value.strip()):
                raise FileFormatError(path, lineno, f"frame: expected a plain name, got {value.strip()!r}")
            return value.strip()
    return None


def write_points(path, P, comment=None, frame=None):
    """Write points (N, 3) metres as a CSV with header ``x,y,z`` (``# units: m``), which
    :func:`read_points` reads; ``comment`` goes in '#' lines first; ``frame``: the plain name of
    the frame the points are in, written as ``# frame: NAME`` (:func:`read_points_frame`)."""
    P = check_writable_coordinates(path, np.asarray(P, dtype=np.float64).reshape(-1, 3), "points")
    if frame is not None and not is_plain_name(frame):
        raise FileFormatError(path, None, f"frame: expected a plain name, got {frame!r}")
    out = _io.StringIO()
    for c in (comment or "").splitlines():
        out.write(f"# {c}\n")
    if frame is not None:
        out.write(f"# frame: {frame}\n")
    out.write("# units: m\n")
    w = csv.writer(out, lineterminator="\n")
    w.writerow(POINT_COLUMNS)
    w.writerows([repr(float(v)) for v in row] for row in P)
    return atomic_write(path, out.getvalue())


def write_point_pairs(path, pairs):
    """Write :class:`PointPairs` as CSV in metres (with a ``group`` column if it has groups)."""
    check_writable_coordinates(path, pairs.src, "point pairs")
    check_writable_coordinates(path, pairs.dst, "point pairs")
    out = _io.StringIO()
    out.write("# units: m\n")
    w = csv.writer(out, lineterminator="\n")
    w.writerow(PAIR_COLUMNS + (("group",) if pairs.group is not None else ()))
    for i in range(len(pairs)):
        row = [repr(float(v)) for v in (*pairs.src[i], *pairs.dst[i])]
        w.writerow(row + ([str(pairs.group[i])] if pairs.group is not None else []))
    return atomic_write(path, out.getvalue())
