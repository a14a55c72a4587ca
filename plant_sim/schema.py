"""The config machinery of the whole project: declared sections, their parsers, their JSON Schema
and their serialisation.

Every config, job message and model file in the project is checked with these, so a bad
value always fails with the dotted path of the key (``tube.wall``) and the reason
(:class:`~plant_sim.errors.ConfigError`, defined with the other errors in :mod:`plant_sim.errors`
and importable from here as well). A section is a frozen dataclass whose fields are declared once
with :func:`setting`; :func:`parse_section` reads it, :func:`section_schema` publishes it,
:func:`to_builtins` writes it back.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import MISSING, fields, is_dataclass
from dataclasses import field as dc_field
from pathlib import Path
from typing import Any

import yaml

from plant_sim.errors import ConfigError, NoReply, ServiceError

__all__ = ["ConfigError", "ServiceError", "NoReply", "join", "mapping", "check_keys", "number", "positive",
           "integer", "vector", "choice", "load_yaml", "read_yaml", "setting", "parse_section", "real",
           "whole", "one_of", "flag", "optional", "section", "describe", "typed", "schema_of",
           "section_schema", "schema_errors", "schema_problems", "check_schema", "to_builtins"]


def join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def mapping(value: Any, field: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(field or "<root>", f"must be a mapping, got {type(value).__name__}")
    return value


def check_keys(value: Mapping[str, Any], field: str, required: set[str], optional: set[str]) -> None:
    """Reject unknown keys and report missing required ones."""
    for key in value:
        if not isinstance(key, str) or key not in required | optional:
            allowed = ", ".join(sorted(required | optional))
            raise ConfigError(join(field, str(key)), f"unknown key (allowed: {allowed})")
    for key in sorted(required):
        if key not in value:
            raise ConfigError(join(field, key), "required key is missing")


def number(
    value: Any,
    field: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
) -> float:
    """A finite real number within optional bounds (closed unless ``*_open``)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(field, f"must be a number, got {type(value).__name__} {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ConfigError(field, f"must be finite, got {x}")
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise ConfigError(field, f"must be {'>' if lo_open else '>='} {lo:g}, got {x:g}")
    if hi is not None and (x > hi or (hi_open and x == hi)):
        raise ConfigError(field, f"must be {'<' if hi_open else '<='} {hi:g}, got {x:g}")
    return x


def positive(value: Any, field: str) -> float:
    return number(value, field, lo=0.0, lo_open=True)


def integer(value: Any, field: str, *, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ConfigError(field, f"must be an integer, got {type(value).__name__} {value!r}")
    if lo is not None and value < lo:
        raise ConfigError(field, f"must be >= {lo}, got {value}")
    if hi is not None and value > hi:
        raise ConfigError(field, f"must be <= {hi}, got {value}")
    return int(value)


def vector(value: Any, field: str, n: int) -> tuple[float, ...]:
    if isinstance(value, str | bytes) or not hasattr(value, "__len__") or len(value) != n:
        raise ConfigError(field, f"must be a list of {n} numbers, got {value!r}")
    return tuple(number(v, f"{field}[{i}]") for i, v in enumerate(value))


def choice(value: Any, field: str, options: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in options:
        raise ConfigError(field, f"must be one of {', '.join(options)}, got {value!r}")
    return value


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads ``1e10`` and ``12.72e10`` as floats (YAML 1.2), not strings."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def load_yaml(text: str, what: str) -> Any:
    """Parse YAML text; a syntax error becomes a :class:`ConfigError` naming ``what``."""
    try:
        return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise ConfigError(what, f"not valid YAML: {exc}") from exc


def read_yaml(path: str | Path, what: str) -> Any:
    """Read and parse a YAML file; an unreadable file or bad YAML names the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), f"cannot read {what}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), f"not a text {what}: byte {exc.start} is not UTF-8") from exc
    return load_yaml(text, str(path))


# ----- declared sections --------------------------------------------------------------------
# A config section is a frozen dataclass whose fields are declared once with :func:`setting`:
# default, how a raw value is checked (the parsers below), and what it means. :func:`parse_section`
# reads a raw mapping into it: unknown keys, missing required keys and bad values all fail with
# the dotted field and the reason.

Parse = Callable[[Any, str], Any]


def setting(default: Any = MISSING, parse: Parse | None = None, doc: str = "", *,
            default_factory: Callable[[], Any] | Any = MISSING) -> Any:
    """A dataclass field of a config section: its default, its check and its meaning.

    Parameters
    ----------
    default : the value when the key is absent; leave it out for a required key.
    parse : ``parse(raw, field) -> value``, raising :class:`ConfigError` naming ``field``;
        ``None`` takes the raw value as it is.
    doc : one line for people (units, meaning).
    default_factory : instead of ``default``, for mutable defaults.
    """
    meta = {"parse": parse, "doc": doc}
    if default_factory is not MISSING:
        return dc_field(default_factory=default_factory, metadata=meta)
    return dc_field(default=default, metadata=meta)


def parse_section(cls: type, raw: Any, field: str) -> Any:
    """An instance of the section dataclass ``cls`` from a raw mapping (``None``: defaults).

    Every key must be a declared field; each value goes through its field's ``parse``; a
    ``check(field)`` method of ``cls``, if any, validates the fields together afterwards.
    """
    raw = {} if raw is None else mapping(raw, field)
    declared = fields(cls)
    required = {f.name for f in declared if f.default is MISSING and f.default_factory is MISSING}
    check_keys(raw, field, required, {f.name for f in declared} - required)
    values = {}
    for f in declared:
        if f.name in raw:
            parse = f.metadata.get("parse")
            values[f.name] = raw[f.name] if parse is None else parse(raw[f.name], join(field, f.name))
    obj = cls(**values)
    check = getattr(obj, "check", None)
    if check is not None:
        check(field)
    return obj


# Each parser carries the JSON Schema (draft 2020-12) of the raw values it accepts, so a client in
# another language can check a job or a scanner file before sending it (``scanctl schema``). The
# schema is a necessary condition: the few rules that join several fields (a transition shorter
# than a line, a table's size) are the parsers' alone.

def typed(parse: Parse, schema: dict[str, Any]) -> Parse:
    """``parse`` with the JSON Schema of what it accepts attached (returned for chaining)."""
    parse.json_schema = schema  # type: ignore[attr-defined]
    return parse


def schema_of(parse: Parse | None) -> dict[str, Any]:
    """The JSON Schema a parser accepts; ``{}`` (any value) for a parser that declares none."""
    return dict(getattr(parse, "json_schema", {}))


def _bounds(kind: str, lo: float | None, hi: float | None, lo_open: bool = False,
            hi_open: bool = False) -> dict[str, Any]:
    s: dict[str, Any] = {"type": kind}
    if lo is not None:
        s["exclusiveMinimum" if lo_open else "minimum"] = lo
    if hi is not None:
        s["exclusiveMaximum" if hi_open else "maximum"] = hi
    return s


def real(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
         hi_open: bool = False) -> Parse:
    """Parser of a finite number within optional bounds (see :func:`number`)."""
    return typed(lambda v, f: number(v, f, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open),
                 _bounds("number", lo, hi, lo_open, hi_open))


def whole(lo: int | None = None, hi: int | None = None) -> Parse:
    """Parser of an integer within optional bounds (see :func:`integer`)."""
    return typed(lambda v, f: integer(v, f, lo=lo, hi=hi), _bounds("integer", lo, hi))


def one_of(*options: str) -> Parse:
    """Parser of one of ``options``."""
    return typed(lambda v, f: choice(v, f, options), {"type": "string", "enum": list(options)})


def flag(value: Any, field: str) -> bool:
    """Parser of ``true`` / ``false``."""
    if not isinstance(value, bool):
        raise ConfigError(field, f"must be true or false, got {value!r}")
    return value


typed(flag, {"type": "boolean"})
typed(positive, _bounds("number", 0.0, None, lo_open=True))


def path_name(what: str) -> Parse:
    """Parser of a non-empty file or folder name (``what`` says which, in the error)."""
    def parse(value: Any, field: str) -> Path:
        if not isinstance(value, str | Path) or not str(value):
            raise ConfigError(field, f"must be a {what} name, got {value!r}")
        return Path(value)
    return typed(parse, {"type": "string", "minLength": 1})


def optional(parse: Parse) -> Parse:
    """Parser that lets ``null`` through and checks anything else with ``parse``."""
    inner = schema_of(parse)
    return typed(lambda v, f: None if v is None else parse(v, f),
                 {"anyOf": [inner, {"type": "null"}]} if inner else {})


def section(cls: type) -> Parse:
    """Parser of a nested section (another declared dataclass)."""
    return typed(lambda v, f: parse_section(cls, v, f), section_schema(cls))


def to_builtins(value: Any) -> Any:
    """``value`` as JSON and YAML hold it: a dataclass becomes a dict of its fields (in their
    order), a mapping a dict, a tuple, list or array a list, a :class:`~pathlib.Path` its string,
    a numpy scalar its Python number; ``None``, booleans, numbers and strings stay as they are.

    The one serialiser of the declared sections (what :func:`parse_section` reads, this writes):
    a section's builtins parse back into the same section.
    """
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_builtins(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, Mapping):
        return {k: to_builtins(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [to_builtins(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist"):  # a numpy array or scalar
        return value.tolist()
    raise TypeError(f"no JSON form for {type(value).__name__} {value!r}")


def _builtin(value: Any) -> Any:
    """``value`` as JSON would hold it, or ``None`` when it has no JSON form (a nested section)."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple | list):
        items = [_builtin(v) for v in value]
        return None if any(i is None for i in items) else items
    return None


def section_schema(cls: type, *, nullable: bool = True) -> dict[str, Any]:
    """The JSON Schema of a declared section: every field's schema, its meaning and its default;
    unknown keys refused, required keys required. ``nullable``: an empty section (``null``) is
    taken for all defaults, as :func:`parse_section` does."""
    props, required = {}, []
    for f in fields(cls):
        s = schema_of(f.metadata.get("parse"))
        if f.metadata.get("doc"):
            s["description"] = f.metadata["doc"]
        if f.default is MISSING and f.default_factory is MISSING:
            required.append(f.name)
        elif f.default is not MISSING and _builtin(f.default) is not None:
            s["default"] = _builtin(f.default)
        props[f.name] = s
    obj: dict[str, Any] = {"type": "object", "properties": props, "additionalProperties": False}
    if cls.__doc__:
        obj["description"] = cls.__doc__.strip().splitlines()[0]
    adjust = getattr(cls, "schema_adjust", None)  # a section whose file form differs from its fields
    if adjust is not None:
        obj = adjust(obj)
    if required:
        obj["required"] = required
        return obj
    return {"anyOf": [obj, {"type": "null"}]} if nullable else obj


def describe(cls: type) -> list[dict[str, Any]]:
    """The declared fields of a section: name, default and meaning (for docs and ``--help``)."""
    return [{"name": f.name, "default": None if f.default is MISSING else f.default,
             "doc": f.metadata.get("doc", "")} for f in fields(cls)]


_JSON_TYPES: dict[str, Callable[[Any], bool]] = {
    "object": lambda v: isinstance(v, Mapping),
    "array": lambda v: isinstance(v, list | tuple),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
    "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
    "integer": lambda v: (isinstance(v, int) and not isinstance(v, bool))
    or (isinstance(v, float) and v.is_integer()),
}


def schema_errors(value: Any, schema: Mapping[str, Any], field: str = "") -> list[str]:
    """Where ``value`` breaks ``schema``, as ``"dotted.field: reason"`` lines (empty: it conforms).

    Covers the part of JSON Schema that :func:`section_schema` writes (``type``, ``enum``,
    ``const``, bounds, ``pattern``, ``items``, ``minItems``/``maxItems``, ``properties``,
    ``required``, ``additionalProperties: false``, ``anyOf``), so a job can be checked against
    the published schema without a JSON Schema library."""
    return [f"{f or '<root>'}: {reason}" for f, reason in schema_problems(value, schema, field)]


def check_schema(value: Any, schema: Mapping[str, Any], root: str) -> None:
    """A :class:`ConfigError` naming the first field where ``value`` breaks ``schema`` and why
    (``root`` names the whole value), or nothing when it conforms."""
    problems = schema_problems(value, schema, "")
    if problems:
        field, reason = problems[0]
        raise ConfigError(field or root, reason)


_BOUNDS = (("minimum", ">=", lambda a, b: a < b), ("exclusiveMinimum", ">", lambda a, b: a <= b),
           ("maximum", "<=", lambda a, b: a > b), ("exclusiveMaximum", "<", lambda a, b: a >= b))


def schema_problems(value: Any, schema: Mapping[str, Any], field: str = "") -> list[tuple[str, str]]:
    """``(dotted field, reason)`` of every place ``value`` breaks ``schema`` (see
    :func:`schema_errors`); the root is the field ``""``."""
    if "anyOf" in schema:
        alts = [schema_problems(value, s, field) for s in schema["anyOf"]]
        if all(alts):
            return min(alts, key=len)
    kind = schema.get("type")
    if kind is not None and not _JSON_TYPES[kind](value):
        return [(field, f"must be of type {kind}, got {type(value).__name__} {value!r}")]
    if "const" in schema and value != schema["const"]:
        return [(field, f"must be {schema['const']!r}, got {value!r}")]
    if "enum" in schema and value not in schema["enum"]:
        return [(field, f"must be one of {', '.join(map(str, schema['enum']))}, got {value!r}")]
    problems: list[tuple[str, str]] = []
    if _JSON_TYPES["number"](value):
        problems += [(field, f"must be {op} {schema[key]:g}, got {value:g}") for key, op, bad in _BOUNDS
                     if key in schema and bad(value, schema[key])]
    if isinstance(value, str) and "pattern" in schema and not re.search(schema["pattern"], value):
        problems.append((field, f"{value!r} does not match {schema['pattern']!r}"))
    if isinstance(value, list | tuple):
        if not schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", len(value)):
            problems.append((field, f"has {len(value)} items"))
        for i, v in enumerate(value if "items" in schema else ()):
            problems += schema_problems(v, schema["items"], f"{field}[{i}]")
    if isinstance(value, Mapping):
        props = schema.get("properties", {})
        problems += [(join(field, k), "required key is missing") for k in schema.get("required", ())
                     if k not in value]
        for k, v in value.items():
            if k in props:
                problems += schema_problems(v, props[k], join(field, str(k)))
            elif schema.get("additionalProperties") is False:
                problems.append((join(field, str(k)), f"unknown key (allowed: {', '.join(sorted(props))})"))
            elif isinstance(schema.get("additionalProperties"), dict):
                problems += schema_problems(v, schema["additionalProperties"], join(field, str(k)))
    return problems
