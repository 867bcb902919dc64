"""One YAML loader and one declarative checker for every YAML mapping the toolkit reads.

Loading (:func:`load_yaml`, :func:`read_yaml_mapping`): the file must be UTF-8 text (a binary
file is refused), valid YAML, nested at most :data:`MAX_DEPTH` levels (checked on the parser's
event stream, before anything recursive runs, so a deeply nested file is one error and never a
RecursionError) and without a key given twice in one mapping. Every problem is one
:class:`FileFormatError` naming the file and the line. OpenCV's ``!!opencv-matrix`` nodes are
read as numpy arrays and OpenCV's ``%YAML:1.0`` first line is accepted, so files written by
``cv2.FileStorage`` load too.

Checking (:func:`check`, :func:`read_spec`): a spec is built from small pieces that say what a
value must be — :class:`Mapping` (known keys, required keys, defaults), :class:`MapOf` (a
mapping of names to values), :class:`ListOf`, :class:`Number` (type, finite, range),
:class:`Integer`, :class:`Bool`, :class:`String` (pattern), :class:`Choice`, :class:`Name` (a
plain name, see :func:`pipelines.io.base.is_plain_name`), :class:`Array` (numeric array of a
shape, finite), :class:`AnyOf`. A failed check raises :class:`SpecError` with the dotted key path
(``objects.drill.id``) and what was expected; :func:`read_spec` turns it into FileFormatError
``file:line: key: message``.

Example::

    SPEC = Mapping({"rate_hz": Key(Number(minimum=0), default=50.0),
                    "objects": Key(MapOf(Mapping({"id": Key(Integer(1, 65535), required=True)})),
                                   required=True)})
    doc = read_spec("scene.yaml", SPEC, "a scene")
"""

from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from .base import is_plain_name, read_text

#: deepest nesting of mappings and sequences accepted in a YAML file
MAX_DEPTH = 32
#: most nodes a YAML file may hold once its aliases are expanded (a "billion laughs" guard)
MAX_EXPANDED_NODES = 1_000_000
_MISSING = object()


# --------------------------------------------------------------------------- loading
def _loader_class():
    import yaml

    class Loader(yaml.SafeLoader):
        """SafeLoader that also reads OpenCV's ``!!opencv-matrix``."""

    def opencv_matrix(loader, node):
        m = loader.construct_mapping(node, deep=True)
        try:
            rows, cols = int(m["rows"]), int(m["cols"])
            data = np.array(m["data"], dtype=np.float64).ravel()
        except (KeyError, TypeError, ValueError):
            raise yaml.constructor.ConstructorError(None, None, "an opencv-matrix needs rows, cols and numeric data",
                                                    node.start_mark) from None
        if rows < 0 or cols < 0 or data.size != rows * cols:
            raise yaml.constructor.ConstructorError(None, None, f"opencv-matrix: rows × cols = {rows} × {cols} "
                                                    f"but data has {data.size} values", node.start_mark)
        return data.reshape(rows, cols)

    Loader.add_constructor("tag:yaml.org,2002:opencv-matrix", opencv_matrix)
    return Loader


_LOADER = None


def _loader():
    global _LOADER
    if _LOADER is None:
        _LOADER = _loader_class()
    return _LOADER


def _yaml_error(path, e):
    mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
    problem = getattr(e, "problem", None) or str(e).splitlines()[0]
    return FileFormatError(path, mark.line + 1 if mark is not None else None, f"not valid YAML ({problem})")


def _key_lines(path, node, lines, prefix, depth=0):
    """Record the line of every key path under ``node``; refuse a key given twice."""
    import yaml
    if depth > MAX_DEPTH or not isinstance(node, (yaml.MappingNode, yaml.SequenceNode)):
        return
    if isinstance(node, yaml.MappingNode):
        seen = {}
        for k, v in node.value:
            name = str(k.value) if isinstance(k, yaml.ScalarNode) else "?"
            if isinstance(k, yaml.ScalarNode) and k.tag != "tag:yaml.org,2002:merge":
                if name in seen:
                    raise FileFormatError(path, k.start_mark.line + 1, f"{_join(prefix, name)}: key given twice "
                                          f"(first on line {seen[name]})")
                seen[name] = k.start_mark.line + 1
            key = _join(prefix, name)
            lines.setdefault(key, k.start_mark.line + 1)
            _key_lines(path, v, lines, key, depth + 1)
    else:
        for i, v in enumerate(node.value):
            key = f"{prefix}[{i}]"
            lines.setdefault(key, v.start_mark.line + 1)
            _key_lines(path, v, lines, key, depth + 1)


def _check_aliases(path, node, what):
    """Refuse a node graph whose aliases expand beyond :data:`MAX_EXPANDED_NODES` nodes or
    :data:`MAX_DEPTH` levels, or that refers to itself (``a: &a [*a]``).

    Aliases make the composed graph share node objects, so the expanded size is computed once
    per node (size = 1 + sum of the children's sizes), iteratively, without ever expanding."""
    import yaml
    size, depth, state = {}, {}, {}           # state: 1 = on the stack, 2 = done
    literal = 0
    stack = [(node, False)]
    while stack:
        n, children_done = stack.pop()
        key = id(n)
        kids = ()
        if isinstance(n, yaml.SequenceNode):
            kids = n.value
        elif isinstance(n, yaml.MappingNode):
            kids = [c for kv in n.value for c in kv]
        if not children_done:
            if state.get(key) == 2:
                continue
            if state.get(key) == 1:
                raise FileFormatError(path, n.start_mark.line + 1,
                                      f"a YAML alias refers to the node that holds it (recursive alias; expected {what})")
            state[key] = 1
            literal += 1
            stack.append((n, True))
            for c in kids:
                st = state.get(id(c))
                if st == 1:
                    raise FileFormatError(path, c.start_mark.line + 1, "a YAML alias refers to the node that holds it "
                                          f"(recursive alias; expected {what})")
                if st is None:
                    stack.append((c, False))
            continue
        state[key] = 2
        size[key] = 1 + sum(size[id(c)] for c in kids)
        depth[key] = (1 + max(depth[id(c)] for c in kids)) if kids else 0
        if size[key] > MAX_EXPANDED_NODES and size[key] > literal:
            raise FileFormatError(path, n.start_mark.line + 1, f"YAML aliases expand to more than "
                                  f"{MAX_EXPANDED_NODES} nodes (a 'billion laughs' file?)")
        if depth[key] > MAX_DEPTH:
            raise FileFormatError(path, n.start_mark.line + 1, f"YAML aliases nest more than {MAX_DEPTH} "
                                  f"levels deep (expected {what})")


def load_yaml(path, what="YAML", with_lines=False):
    """Load one YAML document from a file (rules in the module docstring).

    path: the file; what: the expected content, for messages. Returns the document (None for
    an empty file) or, with ``with_lines``, (document, {dotted key path: line number}).
    Raises FileFormatError naming the file and the line.
    """
    import yaml
    text = read_text(path, f"{what} (YAML text)")
    if text.startswith("%YAML:"):                     # cv2.FileStorage's header, not YAML 1.1 syntax
        text = "%YAML 1.1" + text[text.index("\n"):] if "\n" in text else ""
    Loader = _loader()
    try:
        depth = 0
        for ev in yaml.parse(text, Loader=Loader):
            if isinstance(ev, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
                depth += 1
                if depth > MAX_DEPTH:
                    raise FileFormatError(path, ev.start_mark.line + 1,
                                          f"nested more than {MAX_DEPTH} levels deep (expected {what})")
            elif isinstance(ev, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
                depth -= 1
        loader = Loader(text)
        try:
            node = loader.get_single_node()
            lines = {}
            if node is not None:
                _check_aliases(path, node, what)
                _key_lines(path, node, lines, "")
            doc = loader.construct_document(node) if node is not None else None
        finally:
            loader.dispose()
    except yaml.YAMLError as e:
        raise _yaml_error(path, e) from None
    except RecursionError:                            # aliases that build a cycle deeper than the text
        raise FileFormatError(path, None, f"nested too deeply (expected {what})") from None
    return (doc, lines) if with_lines else doc


def read_yaml_mapping(path, what):
    """Load a YAML file that must hold one mapping; ``what`` says what the mapping should
    contain, for the error. Unreadable, binary or deeply nested files, invalid YAML (with its
    line) and non-mappings raise FileFormatError naming the file."""
    doc = load_yaml(path, what)
    if not isinstance(doc, dict):
        raise FileFormatError(path, None, f"expected a mapping with {what}")
    return doc


# --------------------------------------------------------------------------- checking
class SpecError(Exception):
    """A value that does not match its spec: ``key`` (dotted path, '' for the document) and
    ``message`` (what was expected, what was found)."""

    def __init__(self, key, message):
        self.key, self.message = key, message
        super().__init__(f"{key}: {message}" if key else message)


def _join(key, sub):
    return f"{key}.{sub}" if key else str(sub)


def show(value):
    """A short description of a value for messages: ``int 3``, ``str 'big'``."""
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) < 60 else text[:57] + '...'}"


class Spec:
    """A check of one value: :meth:`check` returns the value (converted where the spec says)
    or raises SpecError at ``key``."""

    def check(self, value, key=""):
        raise NotImplementedError

    def __call__(self, value, key=""):
        return self.check(value, key)


class Key:
    """One key of a :class:`Mapping`: its spec, whether it is required, its default."""

    def __init__(self, spec, required=False, default=_MISSING, what=""):
        self.spec, self.required, self.default, self.what = spec, required, default, what


class Anything(Spec):
    """Any value, as it is."""

    def check(self, value, key=""):
        return value


class Number(Spec):
    """A finite int or float (not bool), as float; ``minimum``/``maximum`` bound it (exclusive
    unless ``inclusive``)."""

    def __init__(self, minimum=None, maximum=None, inclusive=False):
        self.minimum, self.maximum, self.inclusive = minimum, maximum, inclusive

    def _type(self, value, key):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SpecError(key, f"expected a number, got {show(value)}")
        return float(value)

    def check(self, value, key=""):
        v = self._type(value, key)
        if not np.isfinite(v):
            raise SpecError(key, f"expected a finite number, got {value!r}")
        op = ">=" if self.inclusive else ">"
        if self.minimum is not None and (v < self.minimum if self.inclusive else v <= self.minimum):
            raise SpecError(key, f"must be {op} {self.minimum:g}, got {value!r}")
        op = "<=" if self.inclusive else "<"
        if self.maximum is not None and (v > self.maximum if self.inclusive else v >= self.maximum):
            raise SpecError(key, f"must be {op} {self.maximum:g}, got {value!r}")
        return v


class Integer(Number):
    """An int (not bool) in [minimum, maximum] (inclusive)."""

    def __init__(self, minimum=None, maximum=None):
        super().__init__(minimum, maximum, inclusive=True)

    def _type(self, value, key):
        if isinstance(value, bool) or not isinstance(value, int):
            rng = "" if self.minimum is None and self.maximum is None else \
                f" {'' if self.minimum is None else self.minimum}…{'' if self.maximum is None else self.maximum}"
            raise SpecError(key, f"expected an integer{rng}, got {show(value)}")
        return value

    def check(self, value, key=""):
        super().check(value, key)
        return int(value)


class Bool(Spec):
    """true or false."""

    def check(self, value, key=""):
        if not isinstance(value, bool):
            raise SpecError(key, f"expected true or false, got {show(value)}")
        return value


class String(Spec):
    """A string, matching ``pattern`` (a compiled regex, matched from the start) when given;
    ``what`` describes it in the message."""

    def __init__(self, pattern=None, what="a string", nonempty=False):
        self.pattern, self.what, self.nonempty = pattern, what, nonempty

    def check(self, value, key=""):
        if (not isinstance(value, str) or (self.nonempty and not value)
                or (self.pattern is not None and not self.pattern.match(value))):
            raise SpecError(key, f"expected {self.what}, got {show(value)}")
        return value


class Name(Spec):
    """A plain name (letters, digits, ``_``, ``.``, ``-``; not ``.`` or ``..``): what may become a
    file or folder name."""

    def __init__(self, what="name"):
        self.what = what

    def check(self, value, key=""):
        if not is_plain_name(value):
            raise SpecError(key, f"expected a plain {self.what} (letters, digits, '_', '.', '-'; not a path, "
                                 f"not '.' or '..'), got {value!r}")
        return value


class Choice(Spec):
    """One of ``choices`` (compared with ==; bools never match numbers)."""

    def __init__(self, *choices):
        self.choices = choices

    def check(self, value, key=""):
        if isinstance(value, (dict, list)) or not any(value == c and type(value) is type(c) for c in self.choices):
            raise SpecError(key, f"expected one of {', '.join(map(str, self.choices))}, got {show(value)}")
        return value


class Array(Spec):
    """A numeric array of ``shape`` (a size-matching flat list is reshaped when ``reshape``),
    finite, with |values| ≤ ``limit`` when given; returned as float64."""

    def __init__(self, shape, limit=None, reshape=False):
        self.shape, self.limit, self.reshape = tuple(shape), limit, reshape

    def check(self, value, key=""):
        what = "×".join(map(str, self.shape))
        if isinstance(value, (str, bytes, dict, bool)):
            raise SpecError(key, f"expected {what} numbers, got {show(value)}")
        try:
            a = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise SpecError(key, f"expected {what} numbers, got {show(value)}") from None
        if self.reshape and a.size == int(np.prod(self.shape)):
            a = a.reshape(self.shape)
        if a.shape != self.shape:
            raise SpecError(key, f"expected shape {self.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise SpecError(key, "contains NaN or infinity")
        if self.limit is not None and a.size and np.abs(a).max() > self.limit:
            raise SpecError(key, f"|value| {np.abs(a).max():.6g} is beyond {self.limit:g} (physically impossible)")
        return a


class ListOf(Spec):
    """A list whose items match ``item``; ``min_len``/``max_len`` bound its length."""

    def __init__(self, item, min_len=0, max_len=None, what="a list"):
        self.item, self.min_len, self.max_len, self.what = item, min_len, max_len, what

    def check(self, value, key=""):
        if not isinstance(value, list):
            raise SpecError(key, f"expected {self.what}, got {show(value)}")
        if len(value) < self.min_len or (self.max_len is not None and len(value) > self.max_len):
            n = f"{self.min_len}" if self.max_len == self.min_len else \
                f"{self.min_len}…{'' if self.max_len is None else self.max_len}"
            raise SpecError(key, f"expected {self.what} ({n} items), got {len(value)}")
        return [self.item.check(v, f"{key}[{i}]") for i, v in enumerate(value)]


class Mapping(Spec):
    """A mapping with the keys of ``keys`` (name → :class:`Key`, or a bare Spec for an optional
    key without default). Unknown keys are refused unless ``extra`` is a Spec for them; a
    missing required key is refused at this mapping's key; defaults fill absent keys. Returns a
    dict in the order of ``keys`` (then the extra keys)."""

    def __init__(self, keys, extra=None, what="a mapping"):
        self.keys = {k: (v if isinstance(v, Key) else Key(v)) for k, v in keys.items()}
        self.extra, self.what = extra, what

    def check(self, value, key=""):
        if not isinstance(value, dict):
            raise SpecError(key, f"expected {self.what}, got {show(value)}")
        if self.extra is None:
            for k in value:
                if not isinstance(k, str) or k not in self.keys:
                    raise SpecError(_join(key, str(k)), f"unknown key (expected one of {', '.join(self.keys)})")
        out = {}
        for name, k in self.keys.items():
            if name in value:
                out[name] = k.spec.check(value[name], _join(key, name))
            elif k.required:
                raise SpecError(key, f"missing key '{name}'" + (f" ({k.what})" if k.what else ""))
            elif k.default is not _MISSING:
                out[name] = k.default
        for name, v in value.items():
            if name not in self.keys:
                out[name] = self.extra.check(v, _join(key, str(name)))
        return out


class MapOf(Spec):
    """A mapping of ``key`` (default :class:`Name`) to ``value``; at least ``min_size`` entries."""

    def __init__(self, value, key=None, min_size=0, what="a mapping"):
        self.value, self.key, self.min_size, self.what = value, key or Name(), min_size, what

    def check(self, value, key=""):
        if not isinstance(value, dict) or len(value) < self.min_size:
            what = self.what if self.min_size == 0 else f"a non-empty {self.what.removeprefix('a ')}"
            raise SpecError(key, f"expected {what}, got {show(value)}")
        out = {}
        for k, v in value.items():
            sub = _join(key, str(k))
            self.key.check(k, sub)
            out[k] = self.value.check(v, sub)
        return out


class AnyOf(Spec):
    """The first of ``specs`` that accepts the value; when none does, the error of the spec
    chosen by ``pick(value)`` (an index, default: the last spec)."""

    def __init__(self, *specs, pick=None):
        self.specs, self.pick = specs, pick

    def check(self, value, key=""):
        errors = []
        for s in self.specs:
            try:
                return s.check(value, key)
            except SpecError as e:
                errors.append(e)
        raise errors[self.pick(value) if self.pick else -1]


def check(doc, spec, key=""):
    """Check ``doc`` against ``spec``; returns the checked value. Raises SpecError."""
    return spec.check(doc, key)


def read_spec(path, spec, what):
    """Load a YAML file (:func:`load_yaml`) and check it against ``spec``.

    path: the file; spec: a :class:`Spec`; what: the expected content, for messages. Returns
    the checked document. Raises FileFormatError ``file:line: key: message`` (the line of the
    key where it is known).
    """
    doc, lines = load_yaml(path, what, with_lines=True)
    try:
        return spec.check(doc)
    except SpecError as e:
        raise spec_error(path, e, lines) from None


def spec_error(path, e, lines=None):
    """The FileFormatError of a SpecError raised for ``path`` (``lines``: key path → line)."""
    line = None
    if lines:
        k = e.key
        while k and line is None:
            line = lines.get(k)
            k = k.rpartition(".")[0]
    return FileFormatError(path, line, str(e))


def resolve_file(path, key, value, root=None, must_exist=True):
    """A file named by ``value`` relative to ``root`` (default: ``path``'s folder), resolved.
    Raises SpecError at ``key`` for a value that is not a non-empty string, a missing file
    (``must_exist``) or a directory."""
    if not isinstance(value, str) or not value:
        raise SpecError(key, f"expected a file path, got {value!r}")
    root = Path(path).parent if root is None else Path(root)
    p = (root / value).resolve()
    if must_exist and not p.exists():
        raise SpecError(key, f"no such file '{value}'")
    if p.is_dir():
        raise SpecError(key, f"'{value}' is a directory, expected a file")
    return p
