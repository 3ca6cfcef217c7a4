"""Frozen-dataclass configs with named presets and command-line overrides.

Every config in the stack is a frozen dataclass (possibly nested).  `apply_overrides` takes
``--a.b=value`` style strings, parses each value against the field's declared type and refuses
unknown keys with a close-match suggestion, so a typo never silently runs the default.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from typing import Any, Iterable, Mapping


class ConfigError(ValueError):
    """A bad config key or value; the message says what is wrong and how to fix it."""

    exit_code = 2  # a usage error, as argparse exits for its own (unitac_jax.cli)


def _field_paths(cfg: Any, prefix: str = "") -> list[str]:
    out = []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        path = prefix + f.name
        out.append(path)
        if dataclasses.is_dataclass(v):
            out.extend(_field_paths(v, path + "."))
    return out


def _parse_value(text: str, typ: Any, key: str) -> Any:
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin is typing.Union or origin is types.UnionType:
        non_none = [a for a in args if a is not type(None)]
        if text.lower() in ("none", "null") and len(non_none) < len(args):
            return None
        last = None
        for a in non_none:
            try:
                return _parse_value(text, a, key)
            except ConfigError as e:
                last = e
        raise last or ConfigError(f"{key}: cannot parse {text!r}")
    if origin is typing.Literal:
        for a in args:
            if str(a) == text:
                return a
        raise ConfigError(f"{key}: {text!r} is not one of {list(args)}")
    if origin in (tuple, list):
        items = [t for t in text.strip("()[]").split(",") if t.strip()]
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_parse_value(t.strip(), args[0], key) for t in items)
        if origin is tuple and args:
            if len(items) != len(args):
                raise ConfigError(f"{key}: expected {len(args)} comma-separated values, got {text!r}")
            return tuple(_parse_value(t.strip(), a, key) for t, a in zip(items, args))
        elem = args[0] if args else str
        seq = [_parse_value(t.strip(), elem, key) for t in items]
        return tuple(seq) if origin is tuple else seq
    if typ is bool:
        low = text.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{key}: expected a boolean (true/false), got {text!r}")
    if typ is int:
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"{key}: expected an integer, got {text!r}") from None
    if typ is float:
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"{key}: expected a number, got {text!r}") from None
    if typ is str or typ is Any:
        return text
    raise ConfigError(f"{key}: fields of type {typ} cannot be set from the command line")


def replace_path(cfg: Any, path: str, value_text: str, _prefix: str = "") -> Any:
    """Return ``cfg`` with the dotted field ``path`` set from its string form."""
    head, _, rest = path.partition(".")
    full = _prefix + path
    names = {f.name: f for f in dataclasses.fields(cfg)}
    if head not in names:
        candidates = [_prefix + c for c in _field_paths(cfg)]
        close = difflib.get_close_matches(full, candidates, n=3, cutoff=0.5)
        hint = f" Did you mean {' or '.join(repr('--' + c) for c in close)}?" if close else ""
        raise ConfigError(f"unknown config key {'--' + full!r} for {type(cfg).__name__}.{hint}")
    current = getattr(cfg, head)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"{head!r} is a plain value, it has no sub-key {rest!r}")
        return dataclasses.replace(cfg, **{head: replace_path(current, rest, value_text, _prefix + head + ".")})
    if dataclasses.is_dataclass(current):
        raise ConfigError(f"{full!r} is a group; set one of its fields, e.g. --{full}.{dataclasses.fields(current)[0].name}=...")
    hints = typing.get_type_hints(type(cfg))
    return dataclasses.replace(cfg, **{head: _parse_value(value_text, hints[head], full)})


def apply_overrides(cfg: Any, overrides: Iterable[str]) -> Any:
    """Apply ``--key=value`` (or ``key=value``) strings to a frozen dataclass config."""
    for item in overrides:
        text = item[2:] if item.startswith("--") else item
        if "=" not in text:
            raise ConfigError(f"override {item!r} must look like --key=value")
        key, value = text.split("=", 1)
        cfg = replace_path(cfg, key.strip().replace("-", "_"), value)
    return cfg


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def to_json(cfg: Any) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True, default=str)


def from_dict(cls: type, data: Mapping[str, Any]) -> Any:
    """Rebuild a (nested) frozen dataclass from `to_dict` output, refusing unknown keys."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        key = sorted(unknown)[0]
        close = difflib.get_close_matches(key, sorted(names), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"unknown key {key!r} for {cls.__name__}.{hint}")
    kwargs = {}
    for k, v in data.items():
        t = hints[k]
        optional = [a for a in typing.get_args(t) if dataclasses.is_dataclass(a)]  # e.g. `BridgeConfig | None`
        if dataclasses.is_dataclass(t) and isinstance(v, Mapping):
            kwargs[k] = from_dict(t, v)
        elif len(optional) == 1 and isinstance(v, Mapping):
            kwargs[k] = from_dict(optional[0], v)
        elif typing.get_origin(t) is tuple and isinstance(v, list):
            kwargs[k] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        else:
            kwargs[k] = v
    return cls(**kwargs)


def select_preset(presets: Mapping[str, Any], name: str, what: str = "preset") -> Any:
    if name not in presets:
        close = difflib.get_close_matches(name, list(presets), n=3, cutoff=0.4)
        hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ConfigError(f"unknown {what} {name!r}; known: {sorted(presets)}.{hint}")
    return presets[name]
