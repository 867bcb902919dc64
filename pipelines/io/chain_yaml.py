"""Chain YAML: a chain of rigid transforms with their uncertainties, as ``analyze chain`` reads it.

Layout (relative ``file`` paths are resolved against the chain file's folder)::

    units: mm                      # required, m or mm: unit of inline `matrix` translations
    description: drill tip in the camera frame      # optional, free text
    target_point_mm: [0, 0, 0]     # optional, in the LAST frame (or target_point_m); default origin
    links:                         # required, composed left to right
      - file: camera_tracker.yaml  # a transform YAML; its 6×6 `covariance` is the link's
        inverse: true              # optional, default false: use the inverse of the stored transform
        name: tracker_in_camera    # optional, default: the file's stem
      - name: hand_eye
        matrix: [[1, 0, 0, 10], [0, 1, 0, 0], [0, 0, 1, 120], [0, 0, 0, 1]]  # T_parent_child, `units`
        parent: drill_marker       # optional frame names (used for consistency warnings)
        child: drill
        sigma_translation_mm: [0.5, 0.5, 0.5]   # per-axis σ, parent frame (or sigma_translation_m);
        sigma_rotation_deg: [0.1, 0.1, 0.1]     # (or sigma_rotation_rad); a single number = all axes
      - name: exact_offset
        matrix: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 5], [0, 0, 0, 1]]
        covariance: [[...6 rows of 6...]]       # or a full 6×6 covariance (m², rad²), translation first

A link's uncertainty is, in this order of precedence, its sigma keys (both the translation and
the rotation sigma, zeros for an exact part: a diagonal covariance diag(σ_t², σ_φ²)), its inline
``covariance``, or the linked file's ``covariance``; one of them must exist. Covariances follow
the :mod:`pipelines.geometry` perturbation convention and describe the stored transform.
Unknown keys are errors (a misspelt sigma would otherwise be silently ignored).
:func:`write_chain_yaml` writes every link inline (``units: m``, ``matrix`` and ``covariance``),
so what it writes reads back to the same chain.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import geometry
from ..errors import FileFormatError, GeometryError
from .base import MAX_ABS_COORDINATE_M, UNIT_SCALE, atomic_write
from .spec import (Array, Bool, Choice, Key, ListOf, Mapping, Spec, SpecError, String, load_yaml, resolve_file,
                   show, spec_error)
from .transform_yaml import read_transform_yaml

LENGTH_SCALE = {"_m": 1.0, "_mm": 1e-3}
ANGLE_SCALE = {"_rad": 1.0, "_deg": np.pi / 180.0}


class Sigmas(Spec):
    """Per-axis standard deviations: one number for all three axes or three numbers, finite, >= 0."""

    def check(self, value, key=""):
        if isinstance(value, (bool, str, dict)):
            raise SpecError(key, f"expected a number or 3 numbers, got {show(value)}")
        a = Array((3,)).check([value] * 3 if isinstance(value, (int, float)) else value, key)
        if np.any(a < 0):
            raise SpecError(key, f"sigmas must be >= 0, got {value!r}")
        return a


_TEXT = String(what="a string")
LINK_SPEC = Mapping({
    "name": String(what="a link name", nonempty=True), "file": String(what="a file path", nonempty=True),
    "matrix": Array((4, 4)), "covariance": Array((6, 6)), "parent": _TEXT, "child": _TEXT,
    "inverse": Key(Bool(), default=False),
    **{f"sigma_translation{s}": Sigmas() for s in LENGTH_SCALE}, **{f"sigma_rotation{s}": Sigmas() for s in ANGLE_SCALE},
}, what="a mapping with 'file' or 'matrix'")
#: the declarative spec of a chain YAML; the rules between keys are checked by :func:`read_chain_yaml`
CHAIN_SPEC = Mapping({
    "units": Key(Choice(*UNIT_SCALE), required=True, what="m or mm: the unit of inline matrix translations"),
    "description": _TEXT,
    **{f"target_point{s}": Array((3,)) for s in LENGTH_SCALE},
    "links": Key(ListOf(LINK_SPEC, min_len=1, what="a non-empty list of links"), required=True),
}, what="a chain (keys units, links[, target_point_m])")


@dataclass
class ChainLinkRecord:
    """One link as stored: ``matrix`` T_parent_child (4×4, m), ``covariance`` (6×6, m² and rad², of
    the stored transform), ``inverse`` (the chain uses matrix⁻¹), frame names ('' if unknown),
    ``name`` and ``source`` (the linked file, or 'inline')."""

    matrix: np.ndarray
    covariance: np.ndarray
    name: str
    inverse: bool = False
    parent: str = ""
    child: str = ""
    source: str = "inline"


@dataclass
class ChainFile:
    """A chain YAML: ``links`` (:class:`ChainLinkRecord`, left to right), ``target_m`` (3,) in the
    last frame, ``description`` and the ``path`` it was read from."""

    links: list
    target_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    description: str = ""
    path: str = ""


def _one_of(doc, where, stem, scales):
    """(key, scale) of the single key stem+suffix present in doc, (None, None) if none; SpecError
    when several are."""
    found = [stem + s for s in scales if stem + s in doc]
    if len(found) > 1:
        raise SpecError(where, f"give one of {', '.join(found)}, not both")
    return (found[0], scales[found[0][len(stem):]]) if found else (None, None)


def _link_covariance(doc, where):
    """The covariance a link's own keys give (sigmas or inline covariance), or None."""
    kt, st = _one_of(doc, where, "sigma_translation", LENGTH_SCALE)
    kr, sr = _one_of(doc, where, "sigma_rotation", ANGLE_SCALE)
    if (kt is None) != (kr is None):
        given, missing = (kt, "sigma_rotation_rad|deg") if kt else (kr, "sigma_translation_m|mm")
        raise SpecError(f"{where}.{given}", f"given without {missing} (give both; zeros for an exact part)")
    if kt is not None and "covariance" in doc:
        raise SpecError(where, "give sigma keys or covariance, not both")
    if kt is not None:
        return np.diag(np.r_[doc[kt] * st, doc[kr] * sr] ** 2)
    if "covariance" in doc:
        try:
            return geometry.check_covariance(doc["covariance"], name="covariance")
        except GeometryError as e:
            raise SpecError(where, str(e)) from None
    return None


def _link(path, doc, i, scale):
    where = f"links[{i}]"
    if ("file" in doc) == ("matrix" in doc):
        raise SpecError(where, "give exactly one of 'file' and 'matrix'")
    cov = _link_covariance(doc, where)
    if "file" in doc:
        linked = resolve_file(path, f"{where}.file", doc["file"])
        try:
            rec = read_transform_yaml(linked)
        except FileFormatError as e:
            raise SpecError(f"{where}.file", str(e)) from None
        if rec.transform_type != "rigid":
            raise SpecError(f"{where}.file", f"{linked} holds a {rec.transform_type} transform; "
                                             "a chain needs rigid transforms")
        if cov is None and rec.covariance is None:
            raise SpecError(f"{where}.file", f"{linked} has no covariance; add sigma_translation_mm and "
                                             "sigma_rotation_deg to the link")
        if cov is None:
            try:
                cov = geometry.check_covariance(rec.covariance, name=f"{linked} covariance")
            except GeometryError as e:
                raise SpecError(f"{where}.file", str(e)) from None
        return ChainLinkRecord(matrix=rec.matrix, covariance=cov, name=doc.get("name", linked.stem),
                               inverse=doc["inverse"], parent=doc.get("parent", rec.parent),
                               child=doc.get("child", rec.child), source=str(linked))
    if cov is None:
        raise SpecError(where, "an inline matrix needs sigma_translation_m|mm and sigma_rotation_rad|deg, "
                               "or covariance")
    M = doc["matrix"].copy()
    M[:3, 3] *= scale
    if np.abs(M[:3, 3]).max() > MAX_ABS_COORDINATE_M:
        raise SpecError(f"{where}.matrix", f"translation {np.abs(M[:3, 3]).max():.6g} m is beyond "
                                           f"{MAX_ABS_COORDINATE_M:g} m (physically impossible; wrong units?)")
    try:
        M = geometry.check_transform(M, name="not a rigid transform:")
    except GeometryError as e:
        raise SpecError(f"{where}.matrix", str(e)) from None
    return ChainLinkRecord(matrix=M, covariance=cov, name=doc.get("name", f"link{i + 1}"),
                           inverse=doc["inverse"], parent=doc.get("parent", ""), child=doc.get("child", ""))


def read_chain_yaml(path) -> ChainFile:
    """Read a chain YAML (layout in the module docstring) into a :class:`ChainFile`, translations
    and covariances in metres and radians. Every problem raises one FileFormatError naming the
    chain file, the key (``links[2].sigma_rotation_deg``) and its line."""
    doc, lines = load_yaml(path, "a chain (keys units, links[, target_point_m])", with_lines=True)
    try:
        doc = CHAIN_SPEC.check(doc)
        key, scale = _one_of(doc, "", "target_point", LENGTH_SCALE)
        target = np.zeros(3) if key is None else doc[key] * scale
        if np.abs(target).max() > MAX_ABS_COORDINATE_M:
            raise SpecError(key, f"beyond {MAX_ABS_COORDINATE_M:g} m (physically impossible; wrong units?)")
        links = [_link(path, d, i, UNIT_SCALE[doc["units"]]) for i, d in enumerate(doc["links"])]
    except SpecError as e:
        raise spec_error(path, e, lines) from None
    return ChainFile(links=links, target_m=target, description=doc.get("description", ""), path=str(path))


def write_chain_yaml(path, chain: ChainFile) -> Path:
    """Write a :class:`ChainFile` as chain YAML with every link inline (units m, matrix and
    covariance); atomic. Returns the path."""
    import yaml
    links = []
    for link in chain.links:
        d = {"name": link.name, "matrix": geometry.check_transform(link.matrix).tolist(),
             "covariance": geometry.check_covariance(link.covariance).tolist(), "inverse": bool(link.inverse)}
        d.update({k: getattr(link, k) for k in ("parent", "child") if getattr(link, k)})
        links.append(d)
    doc = {"units": "m"}
    if chain.description:
        doc["description"] = chain.description
    doc["target_point_m"] = np.asarray(chain.target_m, dtype=np.float64).tolist()
    doc["links"] = links
    return atomic_write(path, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120))
