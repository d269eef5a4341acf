"""YAML configs for nested dataclass schemas, on OmegaConf structured configs.

A *schema* is a (nested) dataclass: its annotations say what a config may contain, its field
metadata what values are allowed::

    @dataclass
    class FalconConfig:
        rho: tuple[float, float, float] = field(
            default=(0.5, 0.2, 0.5), metadata={"range": (0.0, 1.0), "help": "vigilance per channel"}
        )
        td_rule: Literal["q_learning", "sarsa", "bounded_q"] = "bounded_q"

    cfg = load_config(TrainConfig, "configs/quick.yaml", ["falcon.rho=[0.6, 0.2, 0.5]"])

The engine is OmegaConf: the schema becomes one ``OmegaConf.structured`` config per class
(:func:`_template`, annotations OmegaConf lacks, like ``str | torch.device``, as ``Any``); the
file and the ``--set`` overrides are merged into a copy with ``OmegaConf.update`` (converting
``1`` to ``1.0`` and lists to tuples, checking ``Literal``, ``X | None``, tuple lengths, required
keys) and read back with ``OmegaConf.to_container``. The thin layer here adds what it lacks:

* every problem is collected (OmegaConf stops at the first), each naming the dotted key
  (``falcon.rho[0]``), the value, what is allowed and a ``difflib`` did-you-mean;
* strict scalars (OmegaConf reads ``1``/``"yes"`` as ``true``, ``12`` as ``"12"``, ``"7"`` as
  ``7``): a bool must be a bool, an int an int (not a bool or a float), a str a str; a float
  takes an int or a numeric string (``"1e-3"``);
* the per-key checks of the field metadata, one pass (:func:`check_fields`); cross-key checks
  are in ``__post_init__`` (reported as ``section 'falcon': ...``) and
  :func:`torchrl_falcon.run_guard.check_train_config`;
* YAML with anchors/aliases and duplicate keys refused and ``1e-3`` read as a float (YAML 1.2;
  PyYAML implements 1.1); strings are never interpolated (a ``${`` in a value is refused).

Field metadata: ``"range": (lo, hi)`` inclusive, ``None`` open, per element on containers, or a
tuple of ranges, one per position; ``"exclusive_low"``/``"exclusive_high": True``; ``"choices":
(...)`` for a non-``Literal`` field; ``"help"`` (messages, :func:`describe`); ``"allow_nonfinite":
True`` (otherwise every float must be finite: ``.inf`` trains into NaN weights or hangs loops
counting up to it); ``"big_int": True`` (otherwise ``|value| <= 2**63 - 1``, :data:`INT_LIMIT`);
``"max_len": n`` (a str or list of at most ``n`` items); ``"limit"``: why the bound is what it is
(shown with the help in messages and :func:`describe`).

A root schema can add metadata to the keys of the sections it reuses (library dataclasses whose
own metadata states what the library accepts) with a class attribute
``__config_metadata__ = {"falcon.q_range": {"range": (-1e9, 1e9), "limit": "..."}}``: per dotted
key, merged over the field's own metadata (``help`` is kept, the rest replaced).

Files: a config is read only from a regular file of at most :data:`MAX_FILE_BYTES`, and YAML
(files and ``--set`` values) nests at most :data:`MAX_DEPTH` levels; each limit is a one-line
:class:`ConfigError` (a FIFO would block for ever, ``/dev/zero`` fill the memory, 20,000 brackets
overflow the parser's recursion).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import math
import os
import re
import stat
import tempfile
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, Optional, TypeVar, Union

import yaml
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

__all__ = [
    "MAX_DEPTH",
    "MAX_FILE_BYTES",
    "ConfigError",
    "NestingError",
    "apply_overrides",
    "check_fields",
    "describe",
    "dump_yaml",
    "flatten_keys",
    "from_dict",
    "load_config",
    "load_yaml",
    "parse_override",
    "read_config_text",
    "save_config",
    "split_top_level",
    "to_dict",
]

T = TypeVar("T")

#: Field-metadata keys this module interprets (others are ignored and left to their owners).
METADATA_KEYS = ("range", "exclusive_low", "exclusive_high", "choices", "help", "allow_nonfinite", "big_int", "max_len", "limit")
#: Largest ``int`` magnitude accepted (int64) unless a field sets ``"big_int": True``.
INT_LIMIT = 2**63 - 1
#: Largest config file read (bytes). The repository's configs are ~1-3 KB; a 50 MB list took
#: ~8 GB of memory in PyYAML's node tree before anything could be checked.
MAX_FILE_BYTES = 1 << 20
#: Deepest nesting of YAML collections (files and ``--set`` values). Configs nest 3 levels
#: (``env.kwargs`` a few more); PyYAML's composer recurses per level and a 20,000-deep
#: document ends in a RecursionError.
MAX_DEPTH = 32
#: Characters of a value echoed in a message (a 50 MB name is not worth printing).
_ECHO = 80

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

    _depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if self._depth >= MAX_DEPTH and isinstance(event, (yaml.SequenceStartEvent, yaml.MappingStartEvent)):
            mark = event.start_mark
            raise NestingError(
                f"YAML nests deeper than {MAX_DEPTH} levels (line {mark.line + 1}, column {mark.column + 1}); "
                "configs nest a few levels: write the value flatter"
            )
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
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


class NestingError(yaml.YAMLError):
    """YAML nested deeper than :data:`MAX_DEPTH` (a one-line message)."""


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
# Schema introspection and messages
# --------------------------------------------------------------------------------------------

_NONE = type(None)
_SCALARS = (bool, int, float, str)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.init]


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (Union, types.UnionType)


def _strip_none(tp: Any) -> Any:
    """``X | None`` -> ``X`` (other types unchanged)."""
    if _is_union(tp):
        rest = [a for a in typing.get_args(tp) if a is not _NONE]
        if len(rest) == 1:
            return rest[0]
    return tp


def _section_types(tp: Any) -> list[Any]:
    """Types a dotted key can descend into: dataclasses, dict[str, X] (through ``| None``)."""
    if _is_union(tp):
        return [s for a in typing.get_args(tp) for s in _section_types(a)]
    return [tp] if _is_dataclass_type(tp) or typing.get_origin(tp) is dict else []


def _all_keys(cls: type, prefix: str = "") -> list[str]:
    """Every dotted key of a schema (sections included), for suggestions."""
    out: list[str] = []
    for f in _fields(cls):
        out.append(prefix + f.name)
        for sub in _section_types(_hints(cls)[f.name]):
            if _is_dataclass_type(sub):
                out.extend(_all_keys(sub, f"{prefix}{f.name}."))
    return out


def _type_name(tp: Any) -> str:
    if tp is _NONE:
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
        if len(set(args)) == 1 and args[0] in _SCALARS:
            return f"a list of {len(args)} {args[0].__name__}s"
        return f"a list of {len(args)} values [{', '.join(_type_name(a) for a in args)}]"
    if origin is list:
        return f"a list of {_type_name(args[0])}" if args else "a list"
    if origin is dict:
        return f"a mapping of str to {_type_name(args[1])}" if args else "a mapping"
    return getattr(tp, "__name__", str(tp))


def _fmt(value: Any) -> str:
    """Show a value the way a user wrote it (YAML-ish)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Mapping):
        return "a mapping " + _short(repr(dict(value)))
    if isinstance(value, (list, tuple)):
        return _short(repr(list(value)))
    return _short(repr(value))


def _got(value: Any) -> str:
    return "null" if value is None else f"{type(value).__name__} {_fmt(value)}"


def _short(s: str, n: int = 80) -> str:
    return s if len(s) <= n else s[: n - 3] + "..."


def _suggest(word: str, candidates: Sequence[str]) -> str | None:
    match = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return match[0] if match else None


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _help_suffix(meta: Mapping[str, Any]) -> str:
    parts = [str(meta[k]) for k in ("help", "limit") if meta.get(k)]
    return f" [{'; '.join(parts)}]" if parts else ""


def _meta(f: dataclasses.Field, key: str, extra: Mapping[str, Mapping[str, Any]]) -> Mapping[str, Any]:
    """The metadata of field ``f`` at dotted ``key``: its own, with the root schema's additions."""
    more = extra.get(key)
    return {**f.metadata, **more} if more else f.metadata


def _extra_meta(cls: type, path: str = "") -> dict[str, Mapping[str, Any]]:
    """A root schema's ``__config_metadata__``, keyed by the dotted keys as messages name them."""
    return {_join(path, k): v for k, v in getattr(cls, "__config_metadata__", {}).items()}


def _choice_error(value: Any, allowed: Sequence[Any], key: str, meta: Mapping[str, Any]) -> str:
    """``invalid value ...; allowed values: ...`` (with a spelling suggestion)."""
    msg = f"{key}: invalid value {_fmt(value)}; allowed values: {', '.join(repr(a) for a in allowed)}"
    if isinstance(value, str):
        hint = _suggest(value, [a for a in allowed if isinstance(a, str)])
        if hint is not None:
            msg += f" (did you mean {hint!r}?)"
    return msg + _help_suffix(meta)


def _range_text(lo: Any, hi: Any, ex_lo: bool, ex_hi: bool) -> str:
    if lo is not None and hi is not None:
        return f"{lo} {'<' if ex_lo else '<='} value {'<' if ex_hi else '<='} {hi}"
    if lo is not None:
        return f"value {'>' if ex_lo else '>='} {lo}"
    if hi is not None:
        return f"value {'<' if ex_hi else '<='} {hi}"
    return "any value"


def _unknown_key_message(cls: type, path: str, name: Any, root: type | None, *, as_section: bool = False) -> str:
    """``unknown key ...; did you mean ...? valid keys: ...``.

    ``as_section``: the unknown name is used as a section (``foo.bar=1``, ``foo: {bar: 1}``);
    then only a close key of the same level is suggested, never a leaf of another section
    (``foo`` is not ``epsilon.floor``). A leaf name misplaced at the top level (``rho: 0.5``)
    gets the section it belongs to only on an exact match; deeper, close leaf names too.
    """
    valid = [f.name for f in _fields(cls)]
    msg = f"unknown key {_join(path, str(name))!r}"
    hint = _suggest(name, valid) if isinstance(name, str) else None
    if hint is not None:
        msg += f"; did you mean {_join(path, hint)!r}?"
    elif isinstance(name, str) and root is not None and not as_section:
        # Maybe it belongs to another section: compare with the last part of every dotted key.
        elsewhere = [k for k in _all_keys(root) if k.rsplit(".", 1)[-1] == name]
        if not elsewhere and path:
            leaves = {k.rsplit(".", 1)[-1]: k for k in _all_keys(root)}
            close = _suggest(name, list(leaves))
            elsewhere = [leaves[close]] if close else []
        if elsewhere:
            msg += f"; did you mean {elsewhere[0]!r}?"
    shown = valid if len(valid) <= _MAX_LISTED_KEYS else [*valid[:_MAX_LISTED_KEYS], "..."]
    section = f" in section {path!r}" if path else ""
    return msg + f"{' ' if msg.endswith('?') else '; '}valid keys{section}: {', '.join(shown)}"


# --------------------------------------------------------------------------------------------
# The OmegaConf schema of a dataclass
# --------------------------------------------------------------------------------------------


def _omega_type(tp: Any) -> Any:
    """The annotation OmegaConf gets for ``tp``: itself where OmegaConf supports it, else ``Any``
    (e.g. ``str | torch.device``), left to :func:`_strict_errors`."""
    if _is_dataclass_type(tp):
        return _omega_class(tp)
    if tp is Any or tp in (*_SCALARS, _NONE):
        return tp
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        return tp
    if _is_union(tp):
        if any(_is_dataclass_type(a) for a in args):
            raise TypeError(f"config schema: optional sections are not supported ({tp!r}); give the section defaults")
        mapped = [_omega_type(a) for a in args]
        if all(m in (*_SCALARS, _NONE) or typing.get_origin(m) is Literal for m in mapped):
            return Union[tuple(mapped)]  # noqa: UP007  (built at run time)
        rest = [m for m in mapped if m is not _NONE]
        return Optional[rest[0]] if len(rest) == 1 and rest[0] is not Any else Any  # noqa: UP045
    if origin is list:
        return list[_omega_type(args[0]) if args else Any]
    if origin is tuple:
        return tuple[tuple(a if a is Ellipsis else _omega_type(a) for a in args)] if args else tuple[Any, ...]
    if origin is dict:
        return dict[str, _omega_type(args[1]) if args else Any]
    return Any


@functools.cache
def _omega_class(cls: type) -> type:
    """A plain dataclass with ``cls``'s init fields, OmegaConf-compatible annotations and the
    defaults as plain data."""
    specs = []
    for f in _fields(cls):
        tp = _hints(cls)[f.name]
        if _is_dataclass_type(tp):
            if f.default_factory is not tp:
                raise TypeError(f"config schema {cls.__name__}.{f.name}: a section's default must be field(default_factory={tp.__name__})")
            spec = dataclasses.field(default_factory=_omega_class(tp))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            spec = dataclasses.field(default=MISSING)
        else:
            spec = dataclasses.field(default_factory=lambda f=f: _plain(f.default if f.default is not dataclasses.MISSING else f.default_factory()))
        specs.append((f.name, _omega_type(tp), spec))
    return dataclasses.make_dataclass(f"{cls.__name__}Schema", specs)


@functools.cache
def _template(cls: type) -> DictConfig:
    """``OmegaConf.structured`` of ``cls`` holding its defaults (deep-copied for each use)."""
    return OmegaConf.structured(_omega_class(cls))


# --------------------------------------------------------------------------------------------
# Validation: strict types, OmegaConf merge, metadata checks, construction
# --------------------------------------------------------------------------------------------


def _elements(tp: Any, value: Any, key: str, meta: Mapping[str, Any]) -> list[tuple[Any, Any, str, Mapping[str, Any]]]:
    """``(type, value, key, metadata)`` of each element of a list, tuple or mapping ``value`` of
    container type ``tp``; none for other values, or for a fixed-length tuple given another
    number of values (OmegaConf refuses that)."""
    tp = _strip_none(tp)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is dict and isinstance(value, Mapping):
        return [(args[1] if args else Any, v, f"{key}.{k}", meta) for k, v in value.items()]
    if origin not in (list, tuple) or not isinstance(value, (list, tuple)):
        return []
    if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
        if len(args) != len(value):
            return []
        types_ = list(args)
    else:
        types_ = [args[0] if args else Any] * len(value)
    return [(t, v, f"{key}[{i}]", _element_meta(meta, i)) for i, (t, v) in enumerate(zip(types_, value, strict=True))]


def _element_meta(meta: Mapping[str, Any], i: int) -> Mapping[str, Any]:
    rng = meta.get("range")
    if rng is not None and len(rng) > 0 and isinstance(rng[0], (tuple, list)):
        return {**meta, "range": rng[i] if i < len(rng) else None}
    return meta


def _strict_errors(tp: Any, value: Any, key: str, meta: Mapping[str, Any]) -> list[str]:
    """The type errors OmegaConf would let through by converting (``1`` to ``true``, ``12`` to
    ``"12"``, ``"7"`` to ``7``) or cannot see (``Any`` annotations), per element of containers."""

    def bad(expected: str | None = None) -> list[str]:
        return [f"{key}: expected {expected or _type_name(tp)}, got {_got(value)}{_help_suffix(meta)}"]

    if isinstance(value, str) and "${" in value:
        return [f"{key}: value {_fmt(value)} contains '${{': interpolations are not supported in configs; "
                f"write the value out{_help_suffix(meta)}"]
    if value is None or tp is Any:
        return []  # None for a non-optional key: OmegaConf refuses it (_omega_error)
    if _is_union(tp) and _strip_none(tp) is tp:  # a union of several types: one must take it
        return [] if any(not _strict_errors(a, value, key, meta) for a in typing.get_args(tp)) else bad()
    tp = _strip_none(tp)
    if tp is bool:
        return [] if isinstance(value, bool) else bad("bool (true or false)")
    if tp is int:
        return [] if isinstance(value, int) and not isinstance(value, bool) else bad()
    if tp is float:
        numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
        return [] if numeric or (isinstance(value, str) and _NUMERIC_STR_RE.match(value)) else bad()
    if tp is str:
        return [] if isinstance(value, str) else bad("str (quote it if it looks like a number or a boolean)")
    if isinstance(value, Mapping) and typing.get_origin(tp) is dict:
        keys = [f"{key}: keys must be strings, got {_got(k)}" for k in value if not isinstance(k, str)]
        if keys:
            return keys
    if isinstance(tp, type) and not _is_dataclass_type(tp) and typing.get_origin(tp) is None:
        return [] if isinstance(value, tp) else bad()  # a plain class OmegaConf cannot hold
    return [e for args in _elements(tp, value, key, meta) for e in _strict_errors(*args)]


def _omega_error(tp: Any, value: Any, key: str, meta: Mapping[str, Any]) -> str:
    """The message for a value OmegaConf refused (after :func:`_strict_errors` found nothing)."""
    inner = _strip_none(tp) if value is not None else tp
    args = typing.get_args(inner)
    if typing.get_origin(inner) is Literal:
        return _choice_error(value, args, key, meta)
    expected, got = _type_name(tp), _got(value)
    if typing.get_origin(inner) is tuple and isinstance(value, (list, tuple)) and args and args[-1] is not Ellipsis and len(value) != len(args):
        expected, got = _type_name(inner), f"{len(value)} value{'s' if len(value) != 1 else ''} {_fmt(value)}"
    return f"{key}: expected {expected}, got {got}{_help_suffix(meta)}"


def _merge(
    node: DictConfig, cls: type, data: Mapping[str, Any], path: str, errors: list[str], root: type | None,
    extra: Mapping[str, Mapping[str, Any]],
) -> None:
    """Merge plain ``data`` into the structured config ``node`` (of schema ``cls``) key by key,
    recording every problem instead of stopping at the first."""
    fields = {f.name: f for f in _fields(cls)}
    for name, value in data.items():
        key, f = _join(path, str(name)), fields.get(name)  # type: ignore[call-overload]
        if f is None:
            errors.append(_unknown_key_message(cls, path, name, root, as_section=isinstance(value, Mapping)))
            continue
        tp = _hints(cls)[name]
        if _is_dataclass_type(tp):
            value = to_dict(value) if isinstance(value, tp) else {} if value is None else value  # None: "falcon:" emptied
            if isinstance(value, Mapping):
                _merge(node[name], tp, value, key, errors, root, extra)
            else:
                errors.append(f"{key}: expected {_type_name(tp)}, got {_got(value)}")
            continue
        meta = _meta(f, key, extra)
        problems = _strict_errors(tp, value, key, meta)
        if problems:
            errors.extend(problems)
            continue
        try:
            OmegaConf.update(node, name, value, merge=False)
        except (OmegaConfBaseException, ValueError, TypeError, OverflowError):
            errors.append(_omega_error(tp, value, key, meta))


def _check_value(tp: Any, value: Any, key: str, meta: Mapping[str, Any], errors: list[str]) -> None:
    """The per-key checks of one (converted) value: length, finite floats, int64, choices, range."""
    max_len = meta.get("max_len")
    if max_len is not None and isinstance(value, (str, list, tuple)) and len(value) > max_len:
        what = "characters" if isinstance(value, str) else "items"
        errors.append(f"{key}: value {_fmt(value)} is too long ({len(value)} {what}); allowed: at most "
                      f"{max_len} {what}{_help_suffix(meta)}")
        return
    elements = _elements(tp, value, key, {k: v for k, v in meta.items() if k != "max_len"})
    if elements or isinstance(value, (list, tuple, Mapping)):
        for args in elements:
            _check_value(*args, errors)
        return
    inner = _strip_none(tp)
    ok_int = not isinstance(value, int) or isinstance(value, bool) or abs(value) <= INT_LIMIT or meta.get("big_int")
    if value is None:
        return
    if typing.get_origin(inner) is Literal and value not in typing.get_args(inner):
        errors.append(_choice_error(value, typing.get_args(inner), key, meta))
    elif isinstance(value, float) and not math.isfinite(value) and not meta.get("allow_nonfinite"):
        errors.append(f"{key}: value {_fmt(value)} is not a finite number; allowed: finite floats{_help_suffix(meta)}")
    elif not ok_int:
        errors.append(f"{key}: value {_short(str(value), 40)} is too large; allowed: integers with "
                      f"|value| <= {INT_LIMIT} (2**63 - 1){_help_suffix(meta)}")
    elif meta.get("choices") is not None and value not in meta["choices"]:
        errors.append(_choice_error(value, meta["choices"], key, meta))
    elif meta.get("range") is not None and not isinstance(value, (str, bool)):
        lo, hi = meta["range"]
        ex_lo, ex_hi = bool(meta.get("exclusive_low")), bool(meta.get("exclusive_high"))
        ok = value == value  # NaN is never in range
        if lo is not None:
            ok = ok and (value > lo if ex_lo else value >= lo)
        if hi is not None:
            ok = ok and (value < hi if ex_hi else value <= hi)
        if not ok:
            errors.append(f"{key}: value {_fmt(value)} is out of range; allowed: "
                          f"{_range_text(lo, hi, ex_lo, ex_hi)}{_help_suffix(meta)}")


def _check_all(cls: type, data: Mapping[str, Any], path: str, errors: list[str], extra: Mapping[str, Mapping[str, Any]]) -> None:
    for f in _fields(cls):
        if f.name not in data:
            continue
        tp, value, key = _hints(cls)[f.name], data[f.name], _join(path, f.name)
        if _is_dataclass_type(tp) and isinstance(value, Mapping):
            _check_all(tp, value, key, errors, extra)
        elif not (isinstance(value, str) and value == MISSING):
            _check_value(tp, value, key, _meta(f, key, extra), errors)


def check_fields(instance: Any, *, path: str = "") -> None:
    """The per-key checks of the field metadata (ranges, choices, finite floats, int64 and
    ``Literal`` values) of a dataclass instance and its sections, e.g. one built in code.

    The single implementation of these checks: :func:`from_dict` runs it on every config it
    builds. Raises :class:`ConfigError` listing every problem.
    """
    errors: list[str] = []
    _check_all(type(instance), to_dict(instance), path, errors, _extra_meta(type(instance), path))
    if errors:
        raise ConfigError(errors)


def _instantiate(cls: type, data: Mapping[str, Any], path: str, errors: list[str], extra: Mapping[str, Mapping[str, Any]]) -> Any:
    """Build ``cls`` (and its sections) from checked plain data; ``__post_init__`` errors are
    reported naming the section. Returns None after recording an error."""
    kwargs: dict[str, Any] = {}
    ok = True
    for f in _fields(cls):
        tp, value, key = _hints(cls)[f.name], data[f.name], _join(path, f.name)
        if _is_dataclass_type(tp):
            value = _instantiate(tp, value, key, errors, extra)
            ok = ok and value is not None
        elif isinstance(value, str) and value == MISSING:
            errors.append(f"missing required key {key!r} (expected {_type_name(tp)}){_help_suffix(_meta(f, key, extra))}")
            ok = False
        kwargs[f.name] = value
    if not ok:
        return None
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        errors.append(f"{f'section {path!r}' if path else f'config ({cls.__name__})'}: {exc}")
        return None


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
        raise ConfigError(f"{where}: expected a mapping (key: value), got {type(data).__name__} {_fmt(data)}")
    prepare = getattr(schema_cls, "config_prepare", None)
    if callable(prepare):  # a schema's own step on the plain data (TrainConfig: falcon.preset fills keys)
        data = prepare(data)
    cfg = copy.deepcopy(_template(schema_cls))
    errors: list[str] = []
    extra = _extra_meta(schema_cls, path)
    _merge(cfg, schema_cls, data, path, errors, schema_cls if not path else None, extra)
    plain = typing.cast(dict, OmegaConf.to_container(cfg, resolve=False))
    _check_all(schema_cls, plain, path, errors, extra)  # a value OmegaConf refused kept its (valid) default
    out = None if errors else _instantiate(schema_cls, plain, path, errors, extra)
    if errors:
        raise ConfigError(errors)
    return typing.cast(T, out)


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


# --------------------------------------------------------------------------------------------
# Files and overrides
# --------------------------------------------------------------------------------------------

_KEY_PART_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")


def split_top_level(text: str) -> list[str]:
    """Split on commas outside brackets: ``a=[64,64],b=1`` -> ``["a=[64,64]", "b=1"]`` (pieces as written).

    The list syntax of the sweep scripts' command lines (``--grid``, ``--point``), where a YAML
    list value holds commas of its own.
    """
    out, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    out.append(cur)
    return out


def parse_override(s: str) -> tuple[list[str], Any]:
    """Parse one ``--set`` override ``a.b.c=value`` into ``(["a", "b", "c"], value)``.

    The value is parsed as YAML (``1e-3``, ``true``, ``null``, ``[0.5, 0.2, 0.5]``, ``bounded_q``);
    an empty value means ``null``.
    """
    shown = _short(repr(s), _ECHO)  # what messages echo of it: an override may be megabytes long
    if "=" not in s:
        raise ConfigError(f"override {shown} has no '='; expected KEY=VALUE, e.g. falcon.rho=[0.5,0.2,0.5]")
    raw_key, raw_value = s.split("=", 1)
    keys = raw_key.strip().split(".")
    if not raw_key.strip() or not all(_KEY_PART_RE.match(k) for k in keys):
        raise ConfigError(f"override {shown}: invalid key {_short(repr(raw_key.strip()), _ECHO)}; expected dotted names like falcon.rho")
    try:
        return keys, (load_yaml(raw_value) if raw_value.strip() else None)
    except NestingError as exc:
        raise ConfigError(f"override {shown}: {exc}") from None
    except yaml.YAMLError as exc:
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(
            f"override {shown}: value {_short(repr(raw_value), _ECHO)} is not valid YAML ({problem}); "
            "quote strings and write lists as [a, b, c]"
        ) from None


def _check_override_key(schema_cls: type, keys: list[str], text: str) -> str | None:
    """Return an error message if ``keys`` does not name a settable key of the schema."""
    cls: Any = schema_cls
    for depth, name in enumerate(keys):
        if typing.get_origin(cls) is dict:  # free-form mapping: any key below it is fine
            return None
        if name not in {f.name for f in _fields(cls)}:
            msg = _unknown_key_message(cls, ".".join(keys[:depth]), name, schema_cls, as_section=depth < len(keys) - 1)
            return f"override {_short(repr(text), _ECHO)}: {msg}"
        sections = _section_types(_hints(cls)[name])
        if depth < len(keys) - 1 and not sections:
            key = ".".join(keys[: depth + 1])
            return (f"override {_short(repr(text), _ECHO)}: {key!r} is a value of type {_type_name(_hints(cls)[name])}, "
                    f"not a section; set it as {key}=VALUE")
        cls = sections[0] if sections else None
    return None


def apply_overrides(schema_cls: type, data: Mapping[str, Any], overrides: Sequence[str]) -> tuple[dict[str, Any], list[str]]:
    """Apply ``--set`` overrides to a copy of ``data``; return ``(new_data, errors)``."""
    out = copy.deepcopy(dict(data))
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
        node, path = out, []
        for k in keys[:-1]:  # a missing or null section becomes a mapping
            path.append(k)
            if node.get(k) is not None and not isinstance(node[k], Mapping):
                # The file or an earlier --set gave the section a non-mapping value: replacing it
                # with {key: value} would hide that error and drop the section's other keys.
                errors.append(
                    f"override {_short(repr(text), _ECHO)}: {'.'.join(path)!r} was set to {_got(node[k])} (in the file or an "
                    f"earlier --set), not a mapping; fix that value first (e.g. remove it, or write {'.'.join(path)}: {{...}})"
                )
                break
            node[k] = dict(node[k]) if isinstance(node.get(k), Mapping) else {}
            node = node[k]
        else:
            node[keys[-1]] = value
    return out, errors


def _file_kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def read_config_text(path: str | os.PathLike[str]) -> str:
    """The text of a config file: a regular file of at most :data:`MAX_FILE_BYTES`, UTF-8.

    Opened without blocking (``O_NONBLOCK``: a FIFO without a writer would block ``open`` for
    ever) and checked with ``fstat`` on the open descriptor, so what is read is what was
    checked. Raises :class:`ConfigError` (one line).
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"config file {path} is a directory; pass a YAML file") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise ConfigError(f"config file {path} is {_file_kind(st.st_mode)}, not a regular file; pass a YAML file")
    with os.fdopen(fd, "rb") as f:
        if st.st_size > MAX_FILE_BYTES:
            raise ConfigError(f"config file {path} is {st.st_size} bytes; allowed: at most {MAX_FILE_BYTES} bytes (configs are a few KB)")
        try:
            raw = f.read(MAX_FILE_BYTES + 1)  # +1: a file that grew since fstat is still caught
        except OSError as exc:
            raise ConfigError(f"cannot read config file {path}: {exc.strerror or exc}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(f"config file {path} is larger than {MAX_FILE_BYTES} bytes; allowed: at most {MAX_FILE_BYTES} bytes")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"cannot read config file {path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def _read_mapping(path: Path) -> dict[str, Any]:
    text = read_config_text(path)
    try:
        data = load_yaml(text)
    except NestingError as exc:
        raise ConfigError(f"config file {path}: {exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from None
    if data is None:
        raise ConfigError(f"config file {path} is empty; expected a mapping of keys to values (write '{{}}' to use every default)")
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must contain a mapping (key: value) at the top level, got {_got(data)}")
    return data


def load_config(schema_cls: type[T], path: str | os.PathLike[str] | None, overrides: Sequence[str] = ()) -> T:
    """Load a YAML config file, apply ``--set``-style overrides and validate it against a schema.

    ``path=None`` starts from the schema's defaults. Overrides are applied in order, later ones
    winning. Problems in the file and in the overrides are reported together in one
    :class:`ConfigError`; nothing is returned unless the whole config is valid.
    """
    data, errors = apply_overrides(schema_cls, _read_mapping(Path(path)) if path is not None else {}, overrides)
    try:
        result = from_dict(schema_cls, data)
    except ConfigError as exc:
        errors.extend(exc.errors)
    if errors:
        raise ConfigError(errors, source=str(path) if path is not None else None)
    return result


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


def describe(schema_cls: type, prefix: str = "", _extra: Mapping[str, Mapping[str, Any]] | None = None) -> str:
    """One line per key: dotted name, type, default, range, length, help and the reason of the
    bound (for ``--help``-style output)."""
    extra = _extra_meta(schema_cls, prefix.rstrip(".")) if _extra is None else _extra
    lines: list[str] = []
    for f in _fields(schema_cls):
        key, tp = prefix + f.name, _hints(schema_cls)[f.name]
        meta = _meta(f, key, extra)
        if _is_dataclass_type(tp):
            lines += [f"{key}:  section {tp.__name__}", describe(tp, key + ".", extra)]
            continue
        if f.default is not dataclasses.MISSING:
            default = f"default {_fmt(_plain(f.default))}"
        elif f.default_factory is not dataclasses.MISSING:
            default = f"default {_fmt(_plain(f.default_factory()))}"
        else:
            default = "required"
        parts = [f"{key}: {_type_name(tp)}", default]
        rng = meta.get("range")
        if rng is not None and len(rng) > 0 and isinstance(rng[0], (tuple, list)):
            parts.append("ranges " + "; ".join(_range_text(lo, hi, False, False) for lo, hi in rng))
        elif rng is not None:
            parts.append(_range_text(*rng, bool(meta.get("exclusive_low")), bool(meta.get("exclusive_high"))))
        if "choices" in meta:
            parts.append("choices " + ", ".join(repr(c) for c in meta["choices"]))
        if meta.get("max_len") is not None:
            parts.append(f"at most {meta['max_len']} {'characters' if _strip_none(tp) is str else 'items'}")
        if meta.get("help"):
            parts.append(str(meta["help"]))
        if meta.get("limit"):
            parts.append(f"bound: {meta['limit']}")
        lines.append(",  ".join(parts))
    return "\n".join(line for line in lines if line)
