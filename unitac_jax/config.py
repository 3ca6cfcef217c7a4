"""Frozen-dataclass configs with named presets and command-line overrides.

Every config in the stack is a frozen dataclass (possibly nested).  `apply_overrides` takes
``--a.b=value`` style strings, parses each value against the field's declared type and refuses
unknown keys with a close-match suggestion, so a typo never silently runs the default.

Field types carry their checks, so a bad value is refused at parse time with its key named:
- enumerations are `typing.Literal`s (a value not among them gets the close-match suggestion);
- numbers with a range are `Annotated[int | float, Bounds(...)]` (`PositiveInt`, `Fraction`, ...);
- float fields are finite: a NaN or infinite setting only ever turns into NaN state;
- `FieldsByName` fields map a name to {field: number or tuple of numbers}, set one entry at a time
  (``--data.task_params.insert_usb.socket_yaw_range=0``).
`check_fields(self)` in a config's ``__post_init__`` applies the same checks to a config built in code or read
from JSON; a root config's ``validate()`` method, when it has one, checks what spans several fields once all
overrides are in.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
import types
import typing
from typing import Annotated, Any, Iterable, Mapping


class ConfigError(ValueError):
    """A bad config key or value; the message says what is wrong and how to fix it."""

    exit_code = 2  # a usage error, as argparse exits for its own (unitac_jax.cli)


# The one close-match suggestion of the package: unknown keys, enumerated values, presets, task, variant
# and profile names all suggest the same way.
CLOSE_MATCH_CUTOFF = 0.5
CLOSE_MATCHES = 3


def did_you_mean(word: str, candidates: Iterable[str], prefix: str = "") -> str:
    """`` Did you mean 'a' or 'b'?`` for the candidates close to `word` (each shown with `prefix`), else ''."""
    close = difflib.get_close_matches(word, [str(c) for c in candidates], n=CLOSE_MATCHES, cutoff=CLOSE_MATCH_CUTOFF)
    return f" Did you mean {' or '.join(repr(prefix + c) for c in close)}?" if close else ""


def check_choice(value: Any, choices: Iterable[Any], what: str) -> None:
    """Raise ConfigError ``<what>: 'x' is not one of [...]. Did you mean ...?`` unless `value` is a choice."""
    choices = list(choices)
    if value not in choices:
        raise ConfigError(f"{what}: {value!r} is not one of {choices}.{did_you_mean(str(value), choices)}")


@dataclasses.dataclass(frozen=True)
class Bounds:
    """The range of a numeric field: ``Annotated[int, Bounds(ge=1)]``."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None

    def problem(self, value: float) -> str | None:
        if self.ge is not None and self.le is not None and not self.ge <= value <= self.le:
            return f"must be in [{_num(self.ge)}, {_num(self.le)}]"
        if self.ge is not None and self.lt is not None and not self.ge <= value < self.lt:
            return f"must be in [{_num(self.ge)}, {_num(self.lt)})"
        for bound, ok, sign in (
            (self.ge, lambda b: value >= b, ">="),
            (self.gt, lambda b: value > b, ">"),
            (self.le, lambda b: value <= b, "<="),
            (self.lt, lambda b: value < b, "<"),
        ):
            if bound is not None and not ok(bound):
                return f"must be {sign} {_num(bound)}"
        return None


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else str(x)


PositiveInt = Annotated[int, Bounds(ge=1)]
NonNegativeInt = Annotated[int, Bounds(ge=0)]
NonNegativeFloat = Annotated[float, Bounds(ge=0)]
PositiveFloat = Annotated[float, Bounds(gt=0)]
Fraction = Annotated[float, Bounds(ge=0, le=1)]  # a share: 0 <= x <= 1
Decay = Annotated[float, Bounds(ge=0, lt=1)]  # an exponential moving average's weight of the past


class FieldsByName(dict):
    """An immutable {name: {field: number or tuple of numbers}} (per-task parameter overrides, say): hashable,
    so the frozen config holding it is too; JSON-able as the plain mapping it is. Set from the command line
    one entry at a time: ``--<key>.<name>.<field>=<number>[,<number>...]``."""

    def __init__(self, data: Mapping[str, Mapping[str, Any]] | Iterable[tuple[str, Any]] = ()):
        try:
            items = dict(data)
        except (TypeError, ValueError):
            raise ConfigError(f"expected a mapping {{name: {{field: value}}}}, got {data!r}") from None
        super().__init__((str(k), _frozen_fields(v)) for k, v in items.items())

    def __hash__(self):
        return hash(tuple(sorted((k, tuple(sorted(v.items()))) for k, v in self.items())))

    def __reduce__(self):
        return type(self), ({k: dict(v) for k, v in self.items()},)

    def _immutable(self, *a, **k):
        raise TypeError("FieldsByName is immutable; build a new one (dataclasses.replace on the config)")

    __setitem__ = __delitem__ = update = pop = popitem = clear = setdefault = __ior__ = _immutable  # type: ignore

    def with_entry(self, name: str, field: str, value: Any) -> "FieldsByName":
        out = {k: dict(v) for k, v in self.items()}
        out.setdefault(name, {})[field] = value
        return FieldsByName(out)


class _Fields(dict):
    """One name's {field: value} inside a FieldsByName: immutable and hashable too."""

    def __hash__(self):
        return hash(tuple(sorted(self.items())))

    def __reduce__(self):
        return type(self), (dict(self),)

    def _immutable(self, *a, **k):
        raise TypeError("FieldsByName is immutable; build a new one (dataclasses.replace on the config)")

    __setitem__ = __delitem__ = update = pop = popitem = clear = setdefault = __ior__ = _immutable  # type: ignore


def _frozen_fields(fields: Mapping[str, Any]) -> _Fields:
    if not isinstance(fields, Mapping):
        raise ConfigError(f"expected a mapping of field names to numbers, got {fields!r}")
    return _Fields((str(f), tuple(v) if isinstance(v, list) else v) for f, v in fields.items())


_IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def parse_number(text: str) -> int | float:
    """An int where the text is one ("3"), else a float ("3.0", "1e-3"); finite."""
    text = text.strip()
    number = float(text)
    if not math.isfinite(number):
        raise ValueError(f"{text!r} is not finite")
    return int(number) if number.is_integer() and "." not in text and "e" not in text.lower() else number


def _parse_field_value(text: str, key: str) -> int | float | tuple:
    items = [t for t in text.strip("()[]").split(",") if t.strip()]
    try:
        numbers = tuple(parse_number(t) for t in items)
    except ValueError:
        numbers = ()
    if not numbers:
        raise ConfigError(f"--{key}={text}: expected a finite number, or numbers joined by ',' for a tuple field")
    return numbers if "," in text else numbers[0]


def _key_choices(hint: Any) -> tuple | None:
    """The names a FieldsByName field accepts: those of its ``Annotated[FieldsByName, Literal[...]]``, if any."""
    for extra in typing.get_args(hint)[1:] if typing.get_origin(hint) is Annotated else ():
        if typing.get_origin(extra) is typing.Literal:
            return typing.get_args(extra)
    return None


def _base_type(hint: Any) -> Any:
    return typing.get_args(hint)[0] if typing.get_origin(hint) is Annotated else hint


def _bounds(hint: Any) -> list[Bounds]:
    if typing.get_origin(hint) is not Annotated:
        return []
    return [m for m in typing.get_args(hint)[1:] if isinstance(m, Bounds)]


def check_value(value: Any, hint: Any, what: str) -> None:
    """Raise ConfigError ``<what>: <problem>`` when `value` breaks its type's checks (Literal choices, Bounds,
    finite floats), recursing into tuples; `what` names the field (``--stage1.batch_size=0``)."""
    base = _base_type(hint)
    origin, args = typing.get_origin(base), typing.get_args(base)
    if isinstance(value, FieldsByName):
        choices = _key_choices(hint)
        for name in value if choices is not None else ():
            check_choice(name, choices, what.split("=", 1)[0])
        return
    if origin is typing.Literal:
        check_choice(value, args, what.rsplit("=", 1)[0] if "=" in what else what)
        return
    if origin is typing.Union or origin is types.UnionType:
        if value is None:
            return
        non_none = [a for a in args if a is not type(None)]
        if len(non_none) == 1:
            check_value(value, non_none[0], what)
        return
    if origin is tuple and isinstance(value, tuple):
        elems = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        for v, a in zip(value, elems):
            check_value(v, a, what)
        return
    if isinstance(value, float) and base is float and not math.isfinite(value):
        raise ConfigError(f"{what}: must be a finite number")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        for b in _bounds(hint):
            problem = b.problem(value)
            if problem:
                raise ConfigError(f"{what}: {problem}")


def check_fields(cfg: Any) -> None:
    """Every field of the dataclass `cfg` against its declared type's checks (for ``__post_init__``: a config
    built in code or read from JSON is held to what the command line is). A plain mapping given for a
    FieldsByName field is stored as one, so the frozen config stays immutable and hashable."""
    hints = typing.get_type_hints(type(cfg), include_extras=True)
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if _base_type(hints[f.name]) is FieldsByName and not isinstance(value, FieldsByName):
            value = FieldsByName(value)
            object.__setattr__(cfg, f.name, value)
        check_value(value, hints[f.name], f"{f.name}={value!r}")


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
    if typing.get_origin(typ) is Annotated:
        value = _parse_value(text, typing.get_args(typ)[0], key)
        check_value(value, typ, f"--{key}={text}")
        return value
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
        raise last or ConfigError(f"--{key}={text}: cannot parse it")
    if origin is typing.Literal:
        for a in args:
            if str(a) == text:
                return a
        raise ConfigError(f"--{key}={text}: {text!r} is not one of {list(args)}.{did_you_mean(text, args)}")
    if origin in (tuple, list):
        items = [t for t in text.strip("()[]").split(",") if t.strip()]
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_parse_value(t.strip(), args[0], key) for t in items)
        if origin is tuple and args:
            if len(items) != len(args):
                raise ConfigError(f"--{key}={text}: expected {len(args)} comma-separated values")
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
        raise ConfigError(f"--{key}={text}: expected a boolean (true/false)")
    if typ is int:
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"--{key}={text}: expected an integer") from None
    if typ is float:
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"--{key}={text}: expected a number") from None
        if not math.isfinite(value):  # a NaN or infinite setting only ever turns into NaN state
            raise ConfigError(f"--{key}={text}: must be a finite number")
        return value
    if typ is str or typ is Any:
        return text
    raise ConfigError(f"--{key}: fields of type {typ} cannot be set from the command line")


def replace_path(cfg: Any, path: str, value_text: str, _prefix: str = "") -> Any:
    """Return ``cfg`` with the dotted field ``path`` set from its string form."""
    head, _, rest = path.partition(".")
    full = _prefix + path
    names = {f.name: f for f in dataclasses.fields(cfg)}
    if head not in names:
        candidates = [_prefix + c for c in _field_paths(cfg)]
        raise ConfigError(
            f"unknown config key {'--' + full!r} for {type(cfg).__name__}.{did_you_mean(full, candidates, prefix='--')}"
        )
    current = getattr(cfg, head)
    hints = typing.get_type_hints(type(cfg), include_extras=True)
    if isinstance(current, FieldsByName):
        return dataclasses.replace(cfg, **{head: _set_entry(current, hints[head], rest, value_text, _prefix + head)})
    if rest:
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"{head!r} is a plain value, it has no sub-key {rest!r}")
        return dataclasses.replace(cfg, **{head: replace_path(current, rest, value_text, _prefix + head + ".")})
    if dataclasses.is_dataclass(current):
        example = dataclasses.fields(current)[0].name
        raise ConfigError(f"{full!r} is a group; set one of its fields, e.g. --{full}.{example}=...")
    return dataclasses.replace(cfg, **{head: _parse_value(value_text, hints[head], full)})


def _set_entry(current: FieldsByName, hint: Any, rest: str, value_text: str, key: str) -> FieldsByName:
    """`current` with ``<name>.<field>`` (`rest`) set; the name checked against the field's choices."""
    name, _, field = rest.partition(".")
    choices = _key_choices(hint)
    if not rest or not field or "." in field or not _IDENTIFIER.match(field):
        old = [e.partition("=") for e in value_text.split(",") if e]  # the older "name.field=a:b,..." form
        example = (
            " ".join(f"--{key}.{h}={v.replace(':', ',')}" for h, _, v in old)
            if not rest and old and all(sep and "." in h for h, sep, _ in old)
            else f"--{key}.NAME.FIELD=VALUE"
        )
        raise ConfigError(
            f"--{key}{'.' + rest if rest else ''}={value_text}: set one entry at a time, as "
            f"{example} (numbers joined by ',' for a tuple field)"
        )
    if choices is not None:
        check_choice(name, choices, f"--{key}.{rest}")
    return current.with_entry(name, field, _parse_field_value(value_text, f"{key}.{rest}"))


def apply_overrides(cfg: Any, overrides: Iterable[str]) -> Any:
    """Apply ``--key=value`` (or ``key=value``) strings to a frozen dataclass config."""
    for item in overrides:
        text = item[2:] if item.startswith("--") else item
        if "=" not in text:
            raise ConfigError(f"override {item!r} must look like --key=value")
        key, value = text.split("=", 1)
        cfg = replace_path(cfg, key.strip().replace("-", "_"), value)
    validate = getattr(cfg, "validate", None)
    if callable(validate):  # checks spanning several fields, once every override is in
        validate()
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
        raise ConfigError(f"unknown key {key!r} for {cls.__name__}.{did_you_mean(key, sorted(names))}")
    kwargs = {}
    legacy = getattr(cls, "from_legacy", None)  # a class's reader of a field's value as older code wrote it
    for k, v in data.items():
        t = hints[k]
        if legacy is not None:
            v = legacy(k, v)
        optional = [a for a in typing.get_args(t) if dataclasses.is_dataclass(a)]  # e.g. `BridgeConfig | None`
        if dataclasses.is_dataclass(t) and isinstance(v, Mapping):
            kwargs[k] = from_dict(t, v)
        elif len(optional) == 1 and isinstance(v, Mapping):
            kwargs[k] = from_dict(optional[0], v)
        elif t is FieldsByName and isinstance(v, Mapping):
            kwargs[k] = FieldsByName(v)
        elif typing.get_origin(t) is tuple and isinstance(v, list):
            kwargs[k] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        else:
            kwargs[k] = v
    return cls(**kwargs)


def select_preset(presets: Mapping[str, Any], name: str, what: str = "preset") -> Any:
    if name not in presets:
        raise ConfigError(f"unknown {what} {name!r}; known: {sorted(presets)}.{did_you_mean(name, presets)}")
    return presets[name]
