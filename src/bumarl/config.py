"""One config system: frozen dataclasses, a help text and an allowed range per field.

Every config in bumarl is a frozen dataclass whose fields are declared with :func:`param`,
which records a one-line help text and the allowed values. :func:`from_dict` builds a config
from nested plain data (a preset, a ``--set key=value`` override, a ``config.yaml``) and
validates every field once; errors are :class:`ConfigError` (a ``ValueError``) naming the field,
the value and what is allowed, and unknown keys suggest the nearest valid one.

>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class Toy:
...     lr: float = param(1e-3, "learning rate", low=0.0, low_open=True)
>>> from_dict(Toy, {"lr": 0.1}).lr
0.1
>>> from_dict(Toy, {"lrr": 0.1})
Traceback (most recent call last):
...
bumarl.config.ConfigError: unknown key 'lrr' in Toy (did you mean 'lr'?); allowed: lr
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

import yaml

NUMBER = re.compile(
    r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|(?i:\.?inf|infinity|\.?nan))"
)
"""A number as typed or written: decimal or scientific ASCII notation, or an infinity or NaN in
any case, also in YAML's spelling (``.inf``, ``-.inf``, ``.nan``, as ``config.yaml`` writes them).
Python's ``float()`` also takes digit groups (``1_0``) and non-ASCII digits: typos, refused."""
INTEGER = re.compile(r"[+-]?[0-9]+")
"""An integer as typed: ASCII digits (``int()`` also takes ``1_000`` and other scripts' digits)."""


def parse_number(text: str) -> float | None:
    """``text`` as a float if it is a :data:`NUMBER` (YAML's spellings included), else None."""
    if NUMBER.fullmatch(text) is None:
        return None
    try:
        return float(text)  # every match but YAML's spellings, which float() refuses
    except ValueError:
        return float(text.lower().replace(".inf", "inf").replace(".nan", "nan"))


T = TypeVar("T")


class ConfigError(ValueError):
    """A config value or key is not allowed; the message names the key and what is allowed."""


FLOAT32_MAX = 3.4028234663852886e38
FLOAT32_TINY = 1.1754943508222875e-38
"""The runs compute in float32: a non-zero real field must lie in [FLOAT32_TINY, FLOAT32_MAX] in
magnitude (float32's largest and smallest normal numbers), or it overflows to inf or rounds to
0 (or loses its precision) once it meets a tensor."""


MAX_TRIALS = 100_000
"""The upper bound of every experiment's ``trials``, far above any study (the dissertation's
largest is 50): an absurd value is refused with its range before anything is written, instead
of overflowing or growing into the machine's memory (a value within it may still need more
memory than the machine has: the run then stops with an out-of-memory error)."""
MIN_TRANSITIONS = 2
"""The smallest chapter-3 data set (``n_transitions``, ``bumarl data --n``)."""
MAX_TRANSITIONS = 10_000_000
"""The upper bound of a chapter-3 data set's size (``n_transitions``, ``bumarl data --n``):
over 100 times the dissertation's 70,394, refused with its range instead of generating for days."""
MAX_THREADS = 1024
"""The upper bound of every experiment's ``threads`` (torch CPU threads): each costs a stack,
and beyond the machine's cores they only compete."""


def param(
    default: Any,
    help: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    choices: Sequence[Any] | None = None,
    allow_inf: bool = False,
) -> Any:
    """Declare a config field with its help text and allowed range (closed unless ``*_open``).

    Numbers must be finite unless ``allow_inf`` (a field for which infinity means something,
    e.g. t-Adam's ``k_dof = inf``, which is Adam)."""
    meta = {
        "help": help,
        "low": low,
        "high": high,
        "low_open": low_open,
        "high_open": high_open,
        "choices": tuple(choices) if choices is not None else None,
        "allow_inf": allow_inf,
    }
    if dataclasses.is_dataclass(default) and not isinstance(default, type):
        return dataclasses.field(default_factory=lambda: default, metadata=meta)
    if isinstance(default, list | dict):
        raise TypeError("mutable defaults are not allowed in a frozen config; use a tuple")
    return dataclasses.field(default=default, metadata=meta)


def _allowed(meta: Mapping[str, Any], unbounded: str = "any value of its type") -> str:
    if meta.get("choices") is not None:
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    parts = []
    if meta.get("low") is not None:
        parts.append(f"{'>' if meta['low_open'] else '>='} {meta['low']}")
    if meta.get("high") is not None:
        parts.append(f"{'<' if meta['high_open'] else '<='} {meta['high']}")
    return " and ".join(parts) if parts else unbounded


def describe(cls: type, prefix: str = "") -> list[tuple[str, str, Any, str]]:
    """Rows ``(key, type, default, help + allowed)`` for every (nested) field of ``cls``."""
    rows = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = prefix + f.name
        tp = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[operator]
        if dataclasses.is_dataclass(tp):
            rows.extend(describe(typing.cast(type, tp), key + "."))
            continue
        help_ = f.metadata.get("help", "")
        rows.append((key, _type_name(tp), default, f"{help_} ({_allowed(f.metadata)})"))
    return rows


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


_EXPECTED = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
"""What a field of each scalar type takes, in the words of both type errors (from_dict's
conversion and validate's check)."""


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Convert ``value`` (possibly a string from the command line) to the field type ``tp``
    (NaN passes: :func:`validate` rejects it with the field's range)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{key}: invalid value {value!r}")
    if origin is tuple:
        args = typing.get_args(tp)
        if isinstance(value, str):
            # "a, b" is what one types: each item is stripped, as numbers are; one matching
            # pair of brackets around the list may be typed too.
            inner = value.strip()
            if inner[:1] in ("[", "(") or inner[-1:] in ("]", ")"):
                if inner[:1] + inner[-1:] not in ("[]", "()"):
                    raise ConfigError(f"{key}: unmatched brackets in the list {value!r}")
                inner = inner[1:-1].strip()
            value = [v.strip() for v in inner.split(",")] if inner else []
            if value and value[-1] == "":
                value.pop()  # "1," is a one-item list, as Python writes a one-item tuple
            if "" in value:
                raise ConfigError(f"{key}: an empty item in the list {inner!r}")
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        elem = args[0] if args else Any
        return tuple(_coerce(v, elem, key) for v in value)
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{key}: expected {_EXPECTED[bool]}, got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected {_EXPECTED[int]}, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str) and INTEGER.fullmatch(value.strip()):
            return int(value)
        raise ConfigError(f"{key}: expected {_EXPECTED[int]}, got {value!r}")
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected {_EXPECTED[float]}, got {value!r}")
        if isinstance(value, int | float):
            try:
                return float(value)
            except OverflowError:  # an integer beyond float64
                raise ConfigError(f"{key}: {value} is beyond a float64") from None
        number = parse_number(value.strip()) if isinstance(value, str) else None
        if number is None:
            raise ConfigError(f"{key}: expected {_EXPECTED[float]}, got {value!r}")
        return number
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected {_EXPECTED[str]}, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported field type {tp!r}")


def _check_range(value: Any, meta: Mapping[str, Any], key: str) -> None:
    if value is None:
        return
    items = value if isinstance(value, tuple) else (value,)
    if meta.get("choices") is not None and any(v not in meta["choices"] for v in items):
        raise ConfigError(f"{key}={value!r} is not allowed; allowed: {_allowed(meta)}")
    for v in items:
        if not isinstance(v, int | float) or isinstance(v, bool):
            continue
        if math.isnan(v):
            allowed = _allowed(meta, unbounded="any number")
            raise ConfigError(f"{key}={value!r}: NaN is not allowed; allowed: {allowed}")
        if math.isinf(v) and not meta.get("allow_inf", False):
            allowed = _allowed(meta, unbounded="any number")
            raise ConfigError(f"{key}={value!r} must be finite; allowed: {allowed}")
        low, high = meta.get("low"), meta.get("high")
        bad_low = low is not None and (v <= low if meta["low_open"] else v < low)
        bad_high = high is not None and (v >= high if meta["high_open"] else v > high)
        if bad_low or bad_high:
            raise ConfigError(f"{key}={value!r} is out of range; allowed: {_allowed(meta)}")
        # Every integer setting ends up in a torch or NumPy int64, where a larger one fails
        # with a traceback from deep inside the run.
        if isinstance(v, int) and not -(2**63) <= v < 2**63:
            raise ConfigError(
                f"{key}={value!r} is beyond a 64-bit integer, in which the runs count; "
                "allowed: integers from -2**63 to 2**63 - 1"
                + (f", and {_allowed(meta)}" if meta.get("low") is not None else "")
            )
        if isinstance(v, float) and math.isfinite(v) and v != 0.0:
            if not FLOAT32_TINY <= abs(v) <= FLOAT32_MAX:
                raise ConfigError(
                    f"{key}={value!r} is beyond float32, in which the runs compute: its "
                    f"magnitude must lie in [{FLOAT32_TINY:.4g}, {FLOAT32_MAX:.4g}] (or the value "
                    f"be 0 where allowed); allowed: {_allowed(meta, unbounded='any number')}"
                )


def validate(cfg: Any, prefix: str = "") -> None:
    """Check every field of a (nested) config instance against its declared type and range,
    then the relations between its fields: a config class may define
    ``check_relations(prefix)``, which raises :class:`ConfigError` naming the keys (with
    ``prefix``) and what they must satisfy (e.g. ``sigma_init > sigma_min``).

    The type check is strict where :func:`from_dict` converts: a config built in code with
    ``n_res=1.5`` or ``n_res=True`` is refused, not truncated to 1 (an int is a float)."""
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        expected = _type_mismatch(v, hints[f.name])
        if expected is not None:
            raise ConfigError(f"{prefix}{f.name}: expected {expected}, got {v!r}")
        if dataclasses.is_dataclass(v):
            validate(v, prefix + f.name + ".")
        else:
            _check_range(v, f.metadata, prefix + f.name)
    relations = getattr(cfg, "check_relations", None)
    if relations is not None:
        relations(prefix)


def _type_mismatch(value: Any, tp: Any) -> str | None:
    """What a field of type ``tp`` takes, if ``value`` is not of it; None if it is (types that
    configs do not use pass unchecked)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        found = [_type_mismatch(value, a) for a in options if a is not type(None)]
        if (value is None and type(None) in options) or None in found:
            return None
        return " or ".join(w for w in found if w is not None) + (
            " or none" if type(None) in options else ""
        )
    if origin is tuple:
        if not isinstance(value, tuple):
            return "a tuple"
        args = typing.get_args(tp)
        problems = [_type_mismatch(v, args[0]) for v in value] if args else []
        bad = next((p for p in problems if p is not None), None)
        return None if bad is None else f"a tuple, each item {bad}"
    if tp is bool:
        return None if isinstance(value, bool) else _EXPECTED[bool]
    if tp is int:
        return None if isinstance(value, int) and not isinstance(value, bool) else _EXPECTED[int]
    if tp is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        return None if ok else _EXPECTED[float]
    if tp is str:
        return None if isinstance(value, str) else _EXPECTED[str]
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):  # a nested config's field
        return None if isinstance(value, tp) else f"an instance of {tp.__name__}"
    return None


def check_unique(cfg: Any, prefix: str, *names: str) -> None:
    """Raise :class:`ConfigError` if a tuple field among ``names`` is empty
    (:func:`check_not_empty`) or repeats a value: a list of settings (conditions, methods, grid
    values) names each once, since a repeat would run a second set of trials under the same
    label and pool them with the first."""
    check_not_empty(cfg, prefix, *names)
    for name in names:
        values = getattr(cfg, name)
        repeated = sorted({v for v in values if values.count(v) > 1}, key=str)
        if repeated:
            shown = ", ".join(repr(v) for v in repeated)
            raise ConfigError(f"{prefix}{name} repeats {shown}; list each value once")


def check_not_empty(cfg: Any, prefix: str, *names: str) -> None:
    """Raise :class:`ConfigError` if a tuple field among ``names`` is empty: a list of settings
    (conditions, methods, grid values) that names none would run nothing (``--set methods=``
    gives an empty tuple)."""
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    for name in names:
        if not getattr(cfg, name):
            meta = fields[name].metadata
            if meta.get("choices") is not None:
                allowed = "one or more of " + ", ".join(repr(c) for c in meta["choices"])
            else:
                allowed = "one or more values, each " + _allowed(meta)
            raise ConfigError(f"{prefix}{name} is empty; allowed: {allowed}")


def from_dict(
    cls: type[T], data: Mapping[str, Any], prefix: str = "", *, check_values: bool = True
) -> T:
    """Build and validate a config of type ``cls`` from nested plain data.

    Missing keys take their defaults. Raises :class:`ConfigError` on an unknown key (with the
    nearest valid key suggested), a value of the wrong type or, with ``check_values``, a value
    out of range or fields that break a relation (:func:`validate`; without it the caller
    validates, e.g. to accept a run folder whose config an earlier version allowed).
    """
    fields = {f.name: f for f in dataclasses.fields(typing.cast(Any, cls))}
    if not isinstance(data, Mapping):
        name = prefix.rstrip(".") or cls.__name__
        keys = ", ".join(prefix + k for k in fields)
        raise ConfigError(f"{name} is a section, not a value ({data!r}); its keys: {keys}")
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for k, v in data.items():
        if k not in fields:
            near = difflib.get_close_matches(str(k), list(fields), n=1)
            hint = f" (did you mean {prefix + near[0]!r}?)" if near else ""
            raise ConfigError(
                f"unknown key {prefix + str(k)!r} in {cls.__name__}{hint}; "
                f"allowed: {', '.join(fields)}"
            )
        tp = hints[k]
        if dataclasses.is_dataclass(tp):
            kwargs[k] = from_dict(
                typing.cast(type, tp), v, prefix + k + ".", check_values=check_values
            )
        else:
            kwargs[k] = _coerce(v, tp, prefix + k)
    cfg = cls(**kwargs)
    if check_values:
        validate(cfg, prefix)
    return cfg


def to_dict(cfg: Any) -> dict[str, Any]:
    """Nested plain data of a config (tuples become lists), ready for YAML."""

    def plain(v: Any) -> Any:
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(dataclasses.asdict(cfg))


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """Turn ``["a.b=1", "c=x"]`` into nested ``{"a": {"b": "1"}, "c": "x"}`` (strings kept).

    A key given twice is refused: which of two values was meant cannot be told.
    """
    out: dict[str, Any] = {}
    for pair in pairs:
        if "=" not in pair:
            raise ConfigError(f"--set expects key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        parts = key.strip().split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {key}: {p!r} is not a section")
        if parts[-1] in node:
            earlier = node[parts[-1]]
            raise ConfigError(
                f"--set {key.strip()} is given twice ({earlier!r} and {value.strip()!r}); "
                "give each key once"
                if not isinstance(earlier, dict)
                else f"--set {key.strip()}: {parts[-1]!r} is a section"
            )
        node[parts[-1]] = value.strip()
    return out


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive dict merge: values of ``over`` win; nested mappings are merged."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def dump_yaml(cfg: Any) -> str:
    """The resolved config as YAML text (``config.yaml`` of the results contract)."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping (PyYAML keeps the last:
    a hand-edited config.yaml with ``trials`` twice would be read silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"the key {key!r} is given twice", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep)


def load_yaml(text: str, source: str = "config.yaml") -> dict[str, Any]:
    """Parse YAML text written by :func:`dump_yaml` back to nested plain data; errors name
    ``source`` (the file's path) in one line."""
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader: no arbitrary objects
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"{source} is not valid YAML{where}: {problem}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{source} does not hold a mapping")
    return data
