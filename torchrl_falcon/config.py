"""Schema-driven YAML configs for nested dataclasses.

A *schema* is a (nested) dataclass whose field annotations say what a config may contain::

    @dataclass
    class FalconConfig:
        rho: tuple[float, float, float] = field(
            default=(0.5, 0.2, 0.5),
            metadata={"range": (0.0, 1.0), "help": "vigilance per channel"},
        )
        td_rule: Literal["q_learning", "sarsa", "bounded_q"] = "bounded_q"

    @dataclass
    class TrainConfig:
        seed: int = 0
        falcon: FalconConfig = field(default_factory=FalconConfig)

    cfg = load_config(TrainConfig, "configs/quick.yaml", ["falcon.rho=[0.6, 0.2, 0.5]"])

Everything is checked before any work starts: unknown keys (with a ``difflib`` suggestion),
wrong types and out-of-range values. *All* problems are collected in one pass and raised
together as one :class:`ConfigError`, each naming the dotted key (``falcon.rho[0]``), the
offending value and what is allowed.

Supported annotations: ``bool``, ``int``, ``float`` (an int is accepted and converted; a bool
never counts as a number), ``str``, ``Literal[...]``, ``X | None`` (and other unions, tried in
order), ``tuple[X, Y, Z]``, ``tuple[X, ...]``, ``list[X]`` (YAML lists), ``dict[str, X]``
(YAML mappings with free keys), ``typing.Any`` and nested dataclasses (YAML mappings).

Field metadata understood (``dataclasses.field(metadata={...})``):

``"range": (lo, hi)``
    inclusive bounds; either may be ``None`` (open). On a tuple/list/dict field the range
    applies to every element; a tuple of ranges (``((0, 1), (0, 1), (0, None))``) gives one
    range per position of a fixed-length tuple.
``"exclusive_low": True`` / ``"exclusive_high": True``
    make the corresponding bound strict.
``"choices": (...)``
    allowed values for a non-``Literal`` field (e.g. ``int`` team sizes ``(1, 2, 4, 8)``);
    applies per element on sequences.
``"help": "..."``
    shown in error messages and by :func:`describe`.
``"allow_nonfinite": True``
    accept ``inf``/``-inf``/``nan`` for a float field. Without it every float (also inside
    tuples, lists and mappings) must be finite: ``.inf`` or ``.nan`` are config errors, since
    they train silently into NaN weights or hang loops that count up to them.
``"big_int": True``
    accept ints beyond 64 bits (otherwise ``|value| <= 2**63 - 1``, :data:`INT_LIMIT`).

A dataclass's own ``__post_init__`` raising ``ValueError``/``TypeError`` is reported as a
config error naming the section.

PyYAML implements YAML 1.1, where ``1e-3`` is a *string*. Files and overrides here are read
with a loader that resolves such numbers as floats (YAML 1.2 behaviour), and float fields
also accept numeric strings like ``"1e-3"`` from data loaded elsewhere.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import os
import re
import tempfile
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar, Union

import yaml

__all__ = [
    "ConfigError",
    "apply_overrides",
    "describe",
    "dump_yaml",
    "flatten_keys",
    "from_dict",
    "load_config",
    "load_yaml",
    "parse_override",
    "save_config",
    "to_dict",
]

T = TypeVar("T")

#: Field-metadata keys this module interprets (others are ignored and left to their owners).
METADATA_KEYS = ("range", "exclusive_low", "exclusive_high", "choices", "help", "allow_nonfinite", "big_int")
#: Largest ``int`` magnitude accepted (int64) unless a field sets ``"big_int": True``.
INT_LIMIT = 2**63 - 1

_MAX_LISTED_KEYS = 30


class ConfigError(ValueError):
    """An invalid config: one or more problems, each naming the key, the value and what is allowed.

    ``errors`` holds the individual messages; ``str(err)`` lists them all.
    """

    def __init__(self, errors: str | Sequence[str], *, source: str | None = None) -> None:
        self.errors: list[str] = [errors] if isinstance(errors, str) else list(errors)
        self.source = source
        super().__init__(self._format())

    def _format(self) -> str:
        where = f"invalid config {self.source}" if self.source else "invalid config"
        if len(self.errors) == 1:
            return self.errors[0] if self.source is None else f"{where}: {self.errors[0]}"
        lines = "\n".join(f"  - {e}" for e in self.errors)
        return f"{where}: {len(self.errors)} errors:\n{lines}"


# --------------------------------------------------------------------------------------------
# YAML reading/writing
# --------------------------------------------------------------------------------------------

_FLOAT_RE = re.compile(
    r"""^[-+]?(?:
        [0-9][0-9_]*(?:\.[0-9_]*)?(?:[eE][-+]?[0-9]+)?
      | \.[0-9_]+(?:[eE][-+]?[0-9]+)?
    )$""",
    re.X,
)
_NUMERIC_STR_RE = re.compile(r"^\s*[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?\s*$")


class _Loader(yaml.SafeLoader):
    """Safe loader that reads ``1e-3`` as a float (YAML 1.2), rejects duplicate keys and aliases.

    Anchors (``&a``) and aliases (``*a``, also ``<<: *a`` merges) are refused while composing,
    before anything is built: a few hundred bytes of nested aliases ("billion laughs") expand to
    an exponentially large document that hangs the loader with growing memory.
    """

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        anchor = getattr(event, "anchor", None)
        if anchor is not None:
            what = "alias" if isinstance(event, yaml.AliasEvent) else "anchor"
            sign = "*" if what == "alias" else "&"
            raise yaml.composer.ComposerError(
                None,
                None,
                f"found YAML {what} {sign}{anchor}: anchors and aliases are not allowed in configs "
                "(write each value out; an alias bomb would hang the loader)",
                event.start_mark,
            )
        return super().compose_node(parent, index)


# add_implicit_resolver copies the parent's resolver table on first use, so SafeLoader is untouched.
# Appended after the built-in resolvers: ints ("10") and YAML 1.1 floats still resolve as before;
# only what would otherwise be a string ("1e-3", "1.0e3", "5E+2") becomes a float.
_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_RE, list("-+0123456789."))


def _construct_mapping(loader: _Loader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict[Any, yaml.Node] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping",
                node.start_mark,
                f"found duplicate key {key!r} (first at line {seen[key].start_mark.line + 1})",
                key_node.start_mark,
            )
        seen[key] = key_node
    return loader.construct_mapping(node, deep=deep)


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


class _Dumper(yaml.SafeDumper):
    """Safe dumper that quotes strings :class:`_Loader` would read back as floats (``'1e-3'``).

    It never writes anchors/aliases (one list object used twice is written out twice), since
    :class:`_Loader` refuses them.
    """

    def ignore_aliases(self, data: Any) -> bool:
        return True


_Dumper.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_RE, list("-+0123456789."))


def load_yaml(text: str) -> Any:
    """Parse YAML text safely, with ``1e-3`` as a float and duplicate keys rejected."""
    return yaml.load(text, Loader=_Loader)


def dump_yaml(data: Any) -> str:
    """Dump plain data as block-style YAML, keeping key order.

    Non-ASCII characters are escaped (``allow_unicode=False``): PyYAML writes some of them
    (NEL, U+0085) raw inside a quoted scalar, where its reader then folds them into a space.
    """
    return yaml.dump(
        data, Dumper=_Dumper, sort_keys=False, default_flow_style=None, allow_unicode=False
    )


# --------------------------------------------------------------------------------------------
# Schema introspection
# --------------------------------------------------------------------------------------------


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.init]


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (Union, types.UnionType)


def _section_types(tp: Any) -> list[Any]:
    """Types a dotted key can descend into: dataclasses, dict[str, X] (through ``| None``)."""
    if _is_union(tp):
        out = []
        for a in typing.get_args(tp):
            out.extend(_section_types(a))
        return out
    if _is_dataclass_type(tp) or typing.get_origin(tp) is dict:
        return [tp]
    return []


def _all_keys(cls: type, prefix: str = "") -> list[str]:
    """Every dotted key of a schema (sections included), for suggestions."""
    out: list[str] = []
    hints = _hints(cls)
    for f in _fields(cls):
        key = f"{prefix}{f.name}"
        out.append(key)
        for sub in _section_types(hints[f.name]):
            if _is_dataclass_type(sub):
                out.extend(_all_keys(sub, key + "."))
    return out


def _type_name(tp: Any) -> str:
    if tp is type(None):
        return "null"
    if tp is Any:
        return "any value"
    if _is_dataclass_type(tp):
        return f"a mapping (section {tp.__name__})"
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if _is_union(tp):
        return " or ".join(_type_name(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        if not args:
            return "a list"
        if len(set(args)) == 1 and args[0] in (bool, int, float, str):
            return f"a list of {len(args)} {args[0].__name__}s"
        return f"a list of {len(args)} values [{', '.join(_type_name(a) for a in args)}]"
    if origin is list:
        return f"a list of {_type_name(args[0])}" if args else "a list"
    if origin is dict:
        return f"a mapping of str to {_type_name(args[1])}" if args else "a mapping"
    return getattr(tp, "__name__", str(tp))


def _fmt(value: Any) -> str:
    """Show a value the way a user wrote it (YAML-ish), with its type when that helps."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Mapping):
        return "a mapping " + _short(repr(dict(value)))
    if isinstance(value, (list, tuple)):
        return _short(repr(list(value)))
    return _short(repr(value))


def _short(s: str, n: int = 80) -> str:
    return s if len(s) <= n else s[: n - 3] + "..."


def _suggest(word: str, candidates: Sequence[str]) -> str | None:
    match = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return match[0] if match else None


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


# --------------------------------------------------------------------------------------------
# Conversion / validation
# --------------------------------------------------------------------------------------------


class _Invalid:
    """Marker for a value that failed validation (its errors are already recorded)."""

    def __repr__(self) -> str:
        return "<invalid>"


_INVALID: Any = _Invalid()


@dataclasses.dataclass
class _Ctx:
    errors: list[str]
    root: type | None = None  # for cross-section key suggestions


def flatten_keys(d: Mapping[str, Any], leaf: Callable[[Any], Any] = lambda v: v, prefix: str = "") -> dict[str, Any]:
    """Nested mappings as one level of dotted keys (``{"a": {"b": 1}}`` -> ``{"a.b": 1}``),
    each leaf value passed through ``leaf``."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(flatten_keys(v, leaf, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = leaf(v)
    return out


def _help_suffix(meta: Mapping[str, Any]) -> str:
    h = meta.get("help")
    return f" [{h}]" if h else ""


def _convert(tp: Any, value: Any, key: str, ctx: _Ctx, meta: Mapping[str, Any]) -> Any:
    """Convert ``value`` to ``tp``; on failure record an error and return ``_INVALID``."""
    errors = ctx.errors
    origin, args = typing.get_origin(tp), typing.get_args(tp)

    def refuse(problem: str) -> Any:
        errors.append(f"{key}: {problem}{_help_suffix(meta)}")
        return _INVALID

    def bad(expected: str | None = None) -> Any:
        expected = expected or _type_name(tp)
        got = "null" if value is None else f"{type(value).__name__} {_fmt(value)}"
        return refuse(f"expected {expected}, got {got}")

    if tp is Any:
        return value
    if _is_union(tp):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:  # X | None: report X's own, more precise, errors
            return _convert(options[0], value, key, ctx, meta)
        for opt in options:
            trial = _Ctx([], ctx.root)
            out = _convert(opt, value, key, trial, meta)
            if not trial.errors:
                return out
        return bad()
    if origin is Literal:
        for a in args:
            if value == a and type(value) is type(a):
                return a
        if isinstance(value, float) and any(type(a) is int and a == value for a in args):
            return int(value)
        return _invalid_choice(value, args, key, errors, meta)
    if _is_dataclass_type(tp):
        if isinstance(value, tp):
            return value
        if value is None:  # an empty YAML section ("falcon:" with every key commented out)
            value = {}
        if not isinstance(value, Mapping):
            return bad()
        return _build(tp, value, key, ctx)
    if tp is bool:
        return value if isinstance(value, bool) else bad("bool (true or false)")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            if abs(value) > INT_LIMIT and not meta.get("big_int"):
                return refuse(f"value {_short(str(value), 40)} is too large; allowed: integers with "
                              f"|value| <= {INT_LIMIT} (2**63 - 1)")
            return _check_scalar(value, key, errors, meta)
        return bad()
    if tp is float:
        if isinstance(value, bool):
            return bad()
        if isinstance(value, int):
            try:
                value = float(value)
            except OverflowError:
                value = math.inf if value > 0 else -math.inf
        if isinstance(value, str) and _NUMERIC_STR_RE.match(value):
            value = float(value)
        if isinstance(value, float):
            if not math.isfinite(value) and not meta.get("allow_nonfinite"):
                return refuse(f"value {_fmt(value)} is not a finite number; allowed: finite floats")
            return _check_scalar(value, key, errors, meta)
        return bad()
    if tp is str:
        if isinstance(value, str):
            return _check_scalar(value, key, errors, meta)
        return bad("str (quote it if it looks like a number or a boolean)")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            return bad()
        variadic = origin is list or not args or (len(args) == 2 and args[1] is Ellipsis)
        if variadic:
            elem_types = [args[0] if args else Any] * len(value)
        else:
            if len(value) != len(args):
                return refuse(f"expected {_type_name(tp)}, got {len(value)} value{'s' if len(value) != 1 else ''} {_fmt(value)}")
            elem_types = list(args)
        out = []
        for i, (et, v) in enumerate(zip(elem_types, value, strict=True)):
            out.append(_convert(et, v, f"{key}[{i}]", ctx, _element_meta(meta, i)))
        if any(o is _INVALID for o in out):
            return _INVALID
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, Mapping):
            return bad()
        kt, vt = args if args else (Any, Any)
        result: dict[Any, Any] = {}
        ok = True
        for k, v in value.items():
            if kt is str and not isinstance(k, str):
                errors.append(f"{key}: keys must be strings, got {type(k).__name__} {_fmt(k)}")
                ok = False
                continue
            out_v = _convert(vt, v, f"{key}.{k}", ctx, meta)
            ok = ok and out_v is not _INVALID
            result[k] = out_v
        return result if ok else _INVALID
    if isinstance(tp, type):  # any other plain class: accept instances as they are
        return value if isinstance(value, tp) else bad()
    raise TypeError(f"config schema: unsupported annotation {tp!r} for key {key!r}")


def _element_meta(meta: Mapping[str, Any], i: int) -> Mapping[str, Any]:
    rng = meta.get("range")
    if rng is not None and len(rng) > 0 and isinstance(rng[0], (tuple, list)):
        return {**meta, "range": rng[i] if i < len(rng) else None}
    return meta


def _invalid_choice(value: Any, allowed: Sequence[Any], key: str, errors: list[str], meta: Mapping[str, Any]) -> Any:
    """Record "invalid value; allowed values: ..." (with a spelling suggestion) for a Literal or ``choices``."""
    msg = f"{key}: invalid value {_fmt(value)}; allowed values: {', '.join(repr(a) for a in allowed)}"
    if isinstance(value, str):
        hint = _suggest(value, [a for a in allowed if isinstance(a, str)])
        if hint is not None:
            msg += f" (did you mean {hint!r}?)"
    errors.append(msg + _help_suffix(meta))
    return _INVALID


def _check_scalar(value: Any, key: str, errors: list[str], meta: Mapping[str, Any]) -> Any:
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        return _invalid_choice(value, choices, key, errors, meta)
    rng = meta.get("range")
    if rng is None or isinstance(value, str):
        return value
    lo, hi = rng
    ex_lo, ex_hi = bool(meta.get("exclusive_low")), bool(meta.get("exclusive_high"))
    ok = value == value  # NaN is never in range
    if lo is not None:
        ok = ok and (value > lo if ex_lo else value >= lo)
    if hi is not None:
        ok = ok and (value < hi if ex_hi else value <= hi)
    if not ok:
        errors.append(
            f"{key}: value {_fmt(value)} is out of range; allowed: "
            f"{_range_text(lo, hi, ex_lo, ex_hi)}{_help_suffix(meta)}"
        )
        return _INVALID
    return value


def _range_text(lo: Any, hi: Any, ex_lo: bool, ex_hi: bool) -> str:
    if lo is not None and hi is not None:
        return f"{lo} {'<' if ex_lo else '<='} value {'<' if ex_hi else '<='} {hi}"
    if lo is not None:
        return f"value {'>' if ex_lo else '>='} {lo}"
    if hi is not None:
        return f"value {'<' if ex_hi else '<='} {hi}"
    return "any value"


def _unknown_key_message(
    cls: type, path: str, name: Any, ctx: _Ctx, *, as_section: bool = False
) -> str:
    """``unknown key ...; did you mean ...? valid keys: ...``.

    ``as_section``: the unknown name is used as a section (``foo.bar=1``, ``foo: {bar: 1}``);
    then only a close key of the same level is suggested, never a leaf of another section
    (``foo`` is not ``epsilon.floor``). A leaf name misplaced at the top level (``rho: 0.5``)
    gets the section it belongs to only on an exact match; deeper, close leaf names too.
    """
    key = _join(path, str(name))
    valid = [f.name for f in _fields(cls)]
    msg = f"unknown key {key!r}"
    hint = _suggest(str(name), valid) if isinstance(name, str) else None
    if hint is not None:
        msg += f"; did you mean {_join(path, hint)!r}?"
    elif isinstance(name, str) and ctx.root is not None and not as_section:
        # Maybe it belongs to another section: compare with the last part of every dotted key.
        elsewhere = [k for k in _all_keys(ctx.root) if k.rsplit(".", 1)[-1] == name]
        if not elsewhere and path:
            leaves = {k.rsplit(".", 1)[-1]: k for k in _all_keys(ctx.root)}
            close = _suggest(name, list(leaves))
            elsewhere = [leaves[close]] if close else []
        if elsewhere:
            msg += f"; did you mean {elsewhere[0]!r}?"
    shown = valid if len(valid) <= _MAX_LISTED_KEYS else [*valid[:_MAX_LISTED_KEYS], "..."]
    section = f" in section {path!r}" if path else ""
    sep = " " if msg.endswith("?") else "; "
    return msg + f"{sep}valid keys{section}: {', '.join(shown)}"


def _build(cls: type, data: Mapping[str, Any], path: str, ctx: _Ctx) -> Any:
    hints = _hints(cls)
    fields = {f.name: f for f in _fields(cls)}
    kwargs: dict[str, Any] = {}
    ok = True
    for name, value in data.items():
        if name not in fields:
            ctx.errors.append(
                _unknown_key_message(cls, path, name, ctx, as_section=isinstance(value, Mapping))
            )
            ok = False
            continue
        f = fields[name]
        out = _convert(hints[name], value, _join(path, name), ctx, f.metadata)
        if out is _INVALID:
            ok = False
        else:
            kwargs[name] = out
    for name, f in fields.items():
        if name in data:
            continue
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            ctx.errors.append(
                f"missing required key {_join(path, name)!r} "
                f"(expected {_type_name(hints[name])}){_help_suffix(f.metadata)}"
            )
            ok = False
    if not ok:
        return _INVALID
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        where = f"section {path!r}" if path else f"config ({cls.__name__})"
        ctx.errors.append(f"{where}: {exc}")
        return _INVALID


def from_dict(schema_cls: type[T], data: Mapping[str, Any], *, path: str = "") -> T:
    """Build and validate a ``schema_cls`` instance from plain (YAML-loaded) data.

    Keys not given take the dataclass defaults. ``path`` prefixes every key in error messages
    (e.g. ``"falcon"`` when validating only that section). Raises :class:`ConfigError` listing
    every problem found.
    """
    if not _is_dataclass_type(schema_cls):
        raise TypeError(f"schema_cls must be a dataclass type, got {schema_cls!r}")
    if not isinstance(data, Mapping):
        where = f"section {path!r}" if path else "config"
        raise ConfigError(
            f"{where}: expected a mapping (key: value), got {type(data).__name__} {_fmt(data)}"
        )
    ctx = _Ctx([], root=schema_cls if not path else None)
    out = _build(schema_cls, data, path, ctx)
    if ctx.errors:
        raise ConfigError(ctx.errors)
    return out


def to_dict(instance: Any) -> dict[str, Any]:
    """Plain, YAML-safe data for a schema instance (tuples become lists).

    ``from_dict(type(x), to_dict(x)) == x`` for any valid instance ``x``.
    """
    if not (dataclasses.is_dataclass(instance) and not isinstance(instance, type)):
        raise TypeError(f"to_dict expects a dataclass instance, got {type(instance).__name__}")
    return _plain(instance)


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init}
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


# --------------------------------------------------------------------------------------------
# Files and overrides
# --------------------------------------------------------------------------------------------

_KEY_PART_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")


def parse_override(s: str) -> tuple[list[str], Any]:
    """Parse one ``--set`` override ``a.b.c=value`` into ``(["a", "b", "c"], value)``.

    The value is parsed as YAML (``1e-3``, ``true``, ``null``, ``[0.5, 0.2, 0.5]``, ``bounded_q``);
    an empty value means ``null``.
    """
    if "=" not in s:
        raise ConfigError(
            f"override {s!r} has no '='; expected KEY=VALUE, e.g. falcon.rho=[0.5,0.2,0.5]"
        )
    raw_key, raw_value = s.split("=", 1)
    raw_key = raw_key.strip()
    keys = raw_key.split(".")
    if not raw_key or not all(_KEY_PART_RE.match(k) for k in keys):
        raise ConfigError(
            f"override {s!r}: invalid key {raw_key!r}; expected dotted names like falcon.rho"
        )
    try:
        value = load_yaml(raw_value) if raw_value.strip() else None
    except yaml.YAMLError as exc:
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(
            f"override {s!r}: value {raw_value!r} is not valid YAML ({problem}); "
            "quote strings and write lists as [a, b, c]"
        ) from None
    return keys, value


def _check_override_key(schema_cls: type, keys: list[str], text: str) -> str | None:
    """Return an error message if ``keys`` does not name a settable key of the schema."""
    cls: Any = schema_cls
    for depth, name in enumerate(keys):
        prefix = ".".join(keys[:depth])
        if typing.get_origin(cls) is dict:  # free-form mapping: any key below it is fine
            return None
        fields = {f.name: f for f in _fields(cls)}
        if name not in fields:
            msg = _unknown_key_message(
                cls, prefix, name, _Ctx([], schema_cls), as_section=depth < len(keys) - 1
            )
            return f"override {text!r}: {msg}"
        if depth == len(keys) - 1:
            return None
        sections = _section_types(_hints(cls)[name])
        if not sections:
            key = ".".join(keys[: depth + 1])
            return (
                f"override {text!r}: {key!r} is a value of type "
                f"{_type_name(_hints(cls)[name])}, not a section; set it as {key}=VALUE"
            )
        cls = sections[0]
    return None


def _apply_override(data: dict[str, Any], keys: list[str], value: Any) -> None:
    node = data
    for k in keys[:-1]:
        child = node.get(k)
        if not isinstance(child, dict):
            child = {} if not isinstance(child, Mapping) else dict(child)
            node[k] = child
        node = child
    node[keys[-1]] = value


def _copy_tree(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _copy_tree(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_copy_tree(v) for v in value]
    return value


def apply_overrides(
    schema_cls: type, data: Mapping[str, Any], overrides: Sequence[str]
) -> tuple[dict[str, Any], list[str]]:
    """Apply ``--set`` overrides to a copy of ``data``; return ``(new_data, errors)``."""
    out = _copy_tree(data)
    errors: list[str] = []
    for text in overrides:
        try:
            keys, value = parse_override(text)
        except ConfigError as exc:
            errors.extend(exc.errors)
            continue
        err = _check_override_key(schema_cls, keys, text)
        if err is not None:
            errors.append(err)
            continue
        _apply_override(out, keys, value)
    return out, errors


def _read_mapping(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read config file {path}: {exc}") from None
    try:
        data = load_yaml(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from None
    if data is None:
        raise ConfigError(
            f"config file {path} is empty; expected a mapping of keys to values "
            "(write '{}' to use every default)"
        )
    if not isinstance(data, dict):
        raise ConfigError(
            f"config file {path} must contain a mapping (key: value) at the top level, "
            f"got {type(data).__name__} {_fmt(data)}"
        )
    return data


def load_config(
    schema_cls: type[T], path: str | os.PathLike[str] | None, overrides: Sequence[str] = ()
) -> T:
    """Load a YAML config file, apply ``--set``-style overrides and validate it against a schema.

    ``path=None`` starts from the schema's defaults. Overrides are applied in order, later ones
    winning. Problems in the file and in the overrides are reported together in one
    :class:`ConfigError`; nothing is returned unless the whole config is valid.
    """
    source = str(path) if path is not None else None
    data = _read_mapping(Path(path)) if path is not None else {}
    data, errors = apply_overrides(schema_cls, data, overrides)
    try:
        result = from_dict(schema_cls, data)
    except ConfigError as exc:
        errors.extend(exc.errors)
        result = None
    if errors:
        raise ConfigError(errors, source=source)
    return typing.cast(T, result)


def save_config(instance: Any, path: str | os.PathLike[str]) -> Path:
    """Write the resolved config as YAML (atomically: temp file + rename); return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = dump_yaml(to_dict(instance))
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def describe(schema_cls: type, prefix: str = "") -> str:
    """One line per key: dotted name, type, default, range and help (for ``--help``-style output)."""
    lines: list[str] = []
    hints = _hints(schema_cls)
    for f in _fields(schema_cls):
        key = f"{prefix}{f.name}"
        tp = hints[f.name]
        if _is_dataclass_type(tp):
            lines.append(f"{key}:  section {tp.__name__}")
            lines.append(describe(tp, key + "."))
            continue
        if f.default is not dataclasses.MISSING:
            default = f"default {_fmt(_plain(f.default))}"
        elif f.default_factory is not dataclasses.MISSING:
            default = f"default {_fmt(_plain(f.default_factory()))}"
        else:
            default = "required"
        parts = [f"{key}: {_type_name(tp)}", default]
        rng = f.metadata.get("range")
        if rng is not None:
            if len(rng) > 0 and isinstance(rng[0], (tuple, list)):
                parts.append(
                    "ranges " + "; ".join(_range_text(lo, hi, False, False) for lo, hi in rng)
                )
            else:
                lo, hi = rng
                parts.append(
                    _range_text(
                        lo,
                        hi,
                        bool(f.metadata.get("exclusive_low")),
                        bool(f.metadata.get("exclusive_high")),
                    )
                )
        if "choices" in f.metadata:
            parts.append("choices " + ", ".join(repr(c) for c in f.metadata["choices"]))
        if f.metadata.get("help"):
            parts.append(str(f.metadata["help"]))
        lines.append(",  ".join(parts))
    return "\n".join(line for line in lines if line)
