"""Declarative validation of YAML configuration files, with errors that name the file, line and key.

Every config of the project (cell description, device config, grasp files) is a
tree of ``Section`` and ``Value`` nodes.  Unknown keys are refused, defaults are
filled in, and the first problem is reported as one line, e.g.
``cell.yaml:12: camera.fx: expected a number, got 'abc'``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import yaml

from service.core.errors import UserError

_REQUIRED = object()


class ConfigError(UserError, ValueError):
    """A user mistake in a configuration file; its message is one line meant for the user."""


@dataclass(frozen=True)
class Value:
    """A leaf: ``kind`` is one of 'number', 'int', 'str', 'bool', 'vector', 'matrix', 'any'."""

    kind: str
    default: Any = _REQUIRED
    doc: str = ""
    length: int | None = None  # for 'vector': required length; for 'matrix': (rows == cols == length)
    choices: tuple = ()
    check: Callable[[Any], str | None] | None = None  # returns an error text or None

    @property
    def required(self) -> bool:
        return self.default is _REQUIRED


@dataclass(frozen=True)
class Section:
    """A mapping with known keys; ``optional`` sections may be left out (their defaults apply)."""

    fields: dict
    optional: bool = False
    doc: str = ""
    none_if_absent: bool = False  # an absent optional section is None instead of its defaults


@dataclass(frozen=True)
class ListOf:
    """A list of items that all follow ``item``; ``min_items`` guards against empty lists."""

    item: Any
    default: Any = _REQUIRED
    min_items: int = 0
    doc: str = ""

    @property
    def required(self) -> bool:
        return self.default is _REQUIRED


@dataclass
class _Source:
    name: str
    lines: dict = field(default_factory=dict)  # key path tuple -> 1-based line

    def where(self, path: tuple) -> str:
        for n in range(len(path), -1, -1):
            line = self.lines.get(path[:n])
            if line is not None:
                return f"{self.name}:{line}"
        return self.name


def _dotted(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "(top level)"


def _record_lines(node, path: tuple, lines: dict, source: str) -> None:
    lines[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        seen = set()
        for key_node, value_node in node.value:
            key = key_node.value
            if key in seen:
                raise ConfigError(f"{source}:{key_node.start_mark.line + 1}: {_dotted(path + (key,))}: duplicate key")
            seen.add(key)
            _record_lines(value_node, path + (key,), lines, source)
            lines[path + (key,)] = key_node.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _record_lines(item, path + (i,), lines, source)


def load(path: str | Path, schema: Section) -> dict:
    """Read a YAML file and validate it against ``schema``; raises ``ConfigError`` (one line)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read: {e}") from None
    return parse(text, schema, source=str(path))


def parse(text: str, schema: Section, *, source: str = "<config>") -> dict:
    """Validate YAML ``text`` against ``schema``; ``source`` names it in error messages."""
    try:
        node = yaml.compose(text)
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{source}:{mark.line + 1}" if mark else source
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"{where}: not valid YAML: {problem}") from None
    src = _Source(source)
    if node is not None:
        _record_lines(node, (), src.lines, source)
    if data is None:
        data = {}
    return _validate(schema, data, (), src)


def validate(schema: Section, data: Any, *, source: str = "<config>") -> dict:
    """Validate an already-parsed mapping (e.g. a section embedded in another document)."""
    return _validate(schema, data, (), _Source(source))


def _fail(src: _Source, path: tuple, msg: str):
    raise ConfigError(f"{src.where(path)}: {_dotted(path)}: {msg}")


def _validate(spec, data, path: tuple, src: _Source):
    if isinstance(spec, Section):
        if data is None and spec.none_if_absent:
            return None
        if not isinstance(data, dict):
            _fail(src, path, f"expected a mapping of keys, got {_describe(data)}")
        unknown = [k for k in data if k not in spec.fields]
        if unknown:
            known = ", ".join(sorted(spec.fields))
            _fail(src, path + (unknown[0],), f"unknown key (known keys here: {known})")
        out = {}
        for key, sub in spec.fields.items():
            if key in data:
                out[key] = _validate(sub, data[key], path + (key,), src)
            else:
                out[key] = _default(sub, path + (key,), src)
        return out
    if isinstance(spec, ListOf):
        if data is None and spec.default is None:  # an explicit null where absence means None
            return None
        if not isinstance(data, list):
            _fail(src, path, f"expected a list, got {_describe(data)}")
        if len(data) < spec.min_items:
            _fail(src, path, f"expected at least {spec.min_items} item(s), got {len(data)}")
        return [_validate(spec.item, item, path + (i,), src) for i, item in enumerate(data)]
    return _value(spec, data, path, src)


def _default(spec, path: tuple, src: _Source):
    if isinstance(spec, Section):
        if not spec.optional:
            _fail(src, path, "missing required section")
        return None if spec.none_if_absent else _validate(spec, {}, path, src)
    if spec.default is _REQUIRED:
        _fail(src, path, "missing required key")
    return spec.default() if callable(spec.default) else spec.default


def _describe(v) -> str:
    if isinstance(v, dict):
        return "a mapping"
    if isinstance(v, list):
        return f"a list of {len(v)}"
    if v is None:
        return "nothing (null)"
    return repr(v)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _value(spec: Value, v, path: tuple, src: _Source):
    if v is None and spec.default is None:  # an explicit null where absence means None
        return None
    k = spec.kind
    if k == "number":
        if not _is_number(v):
            _fail(src, path, f"expected a number, got {_describe(v)}")
        v = float(v)
    elif k == "int":
        if not isinstance(v, int) or isinstance(v, bool):
            _fail(src, path, f"expected a whole number, got {_describe(v)}")
    elif k == "str":
        if not isinstance(v, str):
            _fail(src, path, f"expected text, got {_describe(v)}")
    elif k == "bool":
        if not isinstance(v, bool):
            _fail(src, path, f"expected true or false, got {_describe(v)}")
    elif k == "vector":
        if not isinstance(v, list) or not all(_is_number(x) for x in v):
            _fail(src, path, f"expected a list of numbers, got {_describe(v)}")
        if spec.length is not None and len(v) != spec.length:
            _fail(src, path, f"expected {spec.length} numbers, got {len(v)}")
        v = [float(x) for x in v]
    elif k == "matrix":
        n = spec.length
        if (
            not isinstance(v, list)
            or len(v) != n
            or not all(isinstance(r, list) and len(r) == n and all(_is_number(x) for x in r) for r in v)
        ):
            _fail(src, path, f"expected a {n}x{n} matrix of numbers (a list of {n} rows), got {_describe(v)}")
        v = [[float(x) for x in r] for r in v]
    elif k != "any":
        raise TypeError(f"unknown value kind {k!r}")
    if spec.choices and v not in spec.choices:
        _fail(src, path, f"expected one of {', '.join(map(str, spec.choices))}, got {_describe(v)}")
    if spec.check is not None:
        problem = spec.check(v)
        if problem:
            _fail(src, path, problem)
    return v


def positive(v) -> str | None:
    return None if v > 0 else f"must be > 0, got {v}"


def non_negative(v) -> str | None:
    return None if v >= 0 else f"must be >= 0, got {v}"
