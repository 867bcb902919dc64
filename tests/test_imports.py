"""Boundaries that hold (issue 12): the import graph of ``pipelines`` and ``ambf_plugin``, read
statically from the source with :mod:`ast` (module-level and function-level imports alike,
``importlib.import_module("...")`` with a literal name too; ``if TYPE_CHECKING:`` blocks are left
out since they never run).

Rules (DESIGN.md, "Dependency direction"):

- ``pipelines.session``, ``pipelines.render``, ``pipelines.dataset`` and ``ambf_plugin`` import, of
  the toolkit, only ``pipelines.geometry``, ``pipelines.io`` and ``pipelines.errors`` (plus their
  own package, and the bare ``pipelines`` package for ``__version__``);
- ``pipelines.geometry`` uses only ``pipelines.errors``; ``pipelines.errors`` nothing of ours;
- ``pipelines`` never imports ``ambf_plugin`` nor ROS (rospy, genpy, rosgraph, the msg packages);
- nothing imports ``pipelines.samples`` (the demo and the sample-data generators, outside the
  library core; the ``demo`` subcommand comes in through an entry point) but itself;
- no import cycles between modules.

One edge is allowed across these rules, in :data:`ALLOWED_EDGES`: the live capture's rospy side
(``ambf_plugin.capture``, issue 15) feeds the ROS-free capture workflow of
``pipelines.registration``; nothing else of ``ambf_plugin`` reaches the algorithms.

A forbidden edge is reported as ``file:line importer -> imported``.
"""

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

from conftest import REPO

PACKAGES = ("pipelines", "ambf_plugin")
#: what the restricted layers may import of the toolkit
CORE = ("pipelines.geometry", "pipelines.io", "pipelines.errors")
#: edges (importer, imported) a restricted layer may take besides CORE
ALLOWED_EDGES = {("ambf_plugin.capture", "pipelines.registration.capture_files")}
#: restricted layer -> its own package (always allowed to itself)
RESTRICTED = ("pipelines.session", "pipelines.render", "pipelines.dataset", "ambf_plugin")
#: module (or package) -> what it may import of ours, besides itself
LOWER_RULES = {"pipelines.geometry": ("pipelines.errors",), "pipelines.errors": ()}
#: outside the library core: imported by nothing but itself (and the tests)
SAMPLES = "pipelines.samples"
ROS_MODULES = ("rospy", "genpy", "genmsg", "rosgraph", "roslib", "rosbag", "std_msgs", "geometry_msgs",
               "sensor_msgs", "tf2_msgs", "ambf_msgs")

@dataclass(frozen=True)
class Edge:
    """``importer`` imports ``imported`` (module names) at ``path``:``line``."""

    importer: str
    imported: str
    path: str
    line: int

    def __str__(self):
        return f"{self.path}:{self.line} {self.importer} -> {self.imported}"


def find_modules(root, packages=PACKAGES):
    """{module name: (file path, is a package __init__)} of every .py file under ``root/<package>``."""
    mods = {}
    for pkg in packages:
        for p in sorted((Path(root) / pkg).rglob("*.py")):
            parts = list(p.relative_to(root).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            mods[".".join(parts)] = (p, is_pkg)
    return mods


def _type_checking_lines(tree):
    """Line numbers inside ``if TYPE_CHECKING:`` blocks (never executed)."""
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            t = node.test
            name = t.id if isinstance(t, ast.Name) else t.attr if isinstance(t, ast.Attribute) else None
            if name == "TYPE_CHECKING":
                for sub in node.body:
                    lines.update(range(sub.lineno, (sub.end_lineno or sub.lineno) + 1))
    return lines


def imported_names(tree, module, is_pkg):
    """(absolute dotted name, line, ``from`` module or None) of everything a module's source
    imports, wherever it stands: ``import a.b``; ``from .x import y`` (as ``<pkg>.x.y``, a submodule
    or a name of ``<pkg>.x``); ``importlib.import_module("a.b")`` and ``__import__("a.b")`` with
    literal names."""
    package = module if is_pkg else module.rpartition(".")[0]
    skip = _type_checking_lines(tree)
    out = []
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module
            out += [(f"{prefix}.{a.name}" if a.name != "*" else prefix, node.lineno, prefix) for a in node.names]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
            if name in ("import_module", "__import__"):
                target = node.args[0].value
                if target.startswith("."):
                    level = len(target) - len(target.lstrip("."))
                    base = package.split(".")
                    base = base[:len(base) - level + 1]
                    target = ".".join(base + ([target.lstrip(".")] if target.lstrip(".") else []))
                out.append((target, node.lineno, None))
    return out


def _resolve(name, mods):
    """The deepest module of ``mods`` that ``name`` is or lies in, or None (not ours)."""
    while name and name not in mods:
        name = name.rpartition(".")[0]
    return name or None


def import_graph(root=REPO, packages=PACKAGES):
    """(modules, edges to our modules, imported top-level names outside ours) of the source under
    ``root``. ``from a import b`` gives one edge: to ``a.b`` when that is a module, else to ``a``."""
    mods = find_modules(root, packages)
    edges, external = [], []
    for module, (path, is_pkg) in mods.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        rel = path.relative_to(root).as_posix()
        seen = set()
        for name, line, prefix in imported_names(tree, module, is_pkg):
            # `from a import b`: the module a.b when there is one, else a (b is a name in it)
            target = name if name in mods else _resolve(prefix if prefix is not None else name, mods)
            if target is None:
                external.append(Edge(module, name.split(".")[0], rel, line))
            elif target != module and (target, line) not in seen:
                seen.add((target, line))
                edges.append(Edge(module, target, rel, line))
    return mods, edges, external


def _within(name, prefix):
    return name == prefix or name.startswith(prefix + ".")


def forbidden_edges(edges):
    """Edges that break the rules of the module docstring."""
    bad = []
    for e in edges:
        if (e.importer, e.imported) in ALLOWED_EDGES:
            continue
        layer = next((r for r in RESTRICTED if _within(e.importer, r)), None)
        if layer is not None:
            own = "ambf_plugin" if layer == "ambf_plugin" else layer
            if not (_within(e.imported, own) or e.imported == "pipelines"
                    or any(_within(e.imported, c) for c in CORE)):
                bad.append(e)
            continue
        low = next((r for r in LOWER_RULES if _within(e.importer, r)), None)
        if low is not None and not (_within(e.imported, low) or any(_within(e.imported, c) for c in LOWER_RULES[low])):
            bad.append(e)
        elif _within(e.importer, "pipelines") and _within(e.imported, "ambf_plugin"):
            bad.append(e)
        elif _within(e.imported, SAMPLES) and not _within(e.importer, SAMPLES):
            bad.append(e)
    return bad


def import_cycles(edges):
    """Strongly connected components of more than one module (Tarjan), each as a list of the
    edges inside it, sorted; one component per cycle family."""
    graph = {}
    for e in edges:
        graph.setdefault(e.importer, []).append(e.imported)
    index, low, stack, on_stack, comps = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [sorted((e for e in edges if e.importer in c and e.imported in c), key=str) for c in comps]


@pytest.fixture(scope="module")
def graph():
    return import_graph()


# --------------------------------------------------------------------------- the reader itself
def test_the_reader_sees_function_level_relative_and_literal_dynamic_imports(tmp_path):
    pkg = tmp_path / "pipelines"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "errors.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from .a import thing\n")
    (pkg / "sub" / "a.py").write_text("def f():\n    from .. import errors\n    from ..sub import b\n")
    (pkg / "sub" / "b.py").write_text("import importlib\nfrom typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                      "    from . import c\ndef g():\n"
                                      "    return importlib.import_module('pipelines.sub.a')\n")
    (pkg / "sub" / "c.py").write_text("import numpy\nfrom pipelines.sub.a import f\n")
    _, edges, external = import_graph(tmp_path, ("pipelines",))
    got = {(e.importer, e.imported) for e in edges}
    assert got == {("pipelines.sub", "pipelines.sub.a"), ("pipelines.sub.a", "pipelines.errors"),
                   ("pipelines.sub.a", "pipelines.sub.b"), ("pipelines.sub.b", "pipelines.sub.a"),
                   ("pipelines.sub.c", "pipelines.sub.a")}
    assert {e.imported for e in external} >= {"numpy", "importlib", "typing"}
    cycles = import_cycles(edges)
    assert [{(e.importer, e.imported) for e in c} for c in cycles] == [
        {("pipelines.sub.a", "pipelines.sub.b"), ("pipelines.sub.b", "pipelines.sub.a")}]
    assert any(str(e) == "pipelines/sub/a.py:3 pipelines.sub.a -> pipelines.sub.b" for e in cycles[0])


def test_the_rules_flag_a_restricted_layer_reaching_sideways():
    e = [Edge("pipelines.dataset.writer", "pipelines.render", "w.py", 1),
         Edge("pipelines.dataset.writer", "pipelines.io.tum", "w.py", 2),
         Edge("pipelines.render.labels", "pipelines.render.backends", "l.py", 3),
         Edge("ambf_plugin.node", "ambf_plugin.chain", "n.py", 4),
         Edge("ambf_plugin.replay", "pipelines.sync", "r.py", 5),
         Edge("pipelines.geometry", "pipelines.io", "g.py", 6),
         Edge("pipelines.cli", "ambf_plugin.cli", "c.py", 7),
         Edge("pipelines.cli", "pipelines.calibration", "c.py", 8),
         Edge("pipelines.cli", "pipelines.samples.demo", "c.py", 9),
         Edge("pipelines.samples.demo", "pipelines.cli", "d.py", 10)]
    assert [x.line for x in forbidden_edges(e)] == [1, 5, 6, 7, 9]


def test_the_graph_holds_the_whole_toolkit(graph):
    mods, edges, _ = graph
    assert {"pipelines.cli", "pipelines.geometry", "pipelines.dataset.writer", "ambf_plugin.node"} <= set(mods)
    pairs = {(e.importer, e.imported) for e in edges}
    assert ("pipelines.dataset.writer", "pipelines.dataset.layout") in pairs
    assert ("ambf_plugin.node", "pipelines.geometry") in pairs


# --------------------------------------------------------------------------- the rules
def test_the_import_rules_hold(graph):
    """session, render, dataset and ambf_plugin import only geometry, io and errors; the other rules of
    the module docstring; each forbidden edge is named with its file and line."""
    _, edges, _ = graph
    bad = forbidden_edges(edges)
    assert not bad, "forbidden imports:\n" + "\n".join(map(str, bad))


def test_pipelines_never_imports_ros(graph):
    _, _, external = graph
    bad = [e for e in external if _within(e.importer, "pipelines") and e.imported in ROS_MODULES]
    assert not bad, "ROS imported outside ambf_plugin:\n" + "\n".join(map(str, bad))


def test_no_import_cycles(graph):
    _, edges, _ = graph
    cycles = import_cycles(edges)
    assert not cycles, "import cycles:\n" + "\n\n".join("\n".join(map(str, c)) for c in cycles)


def test_video_error_lives_with_the_other_errors():
    from pipelines.errors import AmbfppError, VideoError
    from pipelines.video import deinterlace, sources
    assert deinterlace.VideoError is VideoError and sources.VideoError is VideoError      # re-exported, one class
    assert issubclass(VideoError, AmbfppError)
