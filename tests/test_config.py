import dataclasses
from typing import Literal

import pytest

from unitac_jax.config import ConfigError, apply_overrides, from_dict, select_preset, to_dict


@dataclasses.dataclass(frozen=True)
class Inner:
    width: int = 64
    dropout: float = 0.0
    mode: Literal["a", "b"] = "a"


@dataclasses.dataclass(frozen=True)
class Outer:
    name: str = "x"
    use_ema: bool = True
    sizes: tuple[int, ...] = (1, 2)
    limit: float | None = None
    inner: Inner = Inner()


def test_overrides_parse_types_and_nesting():
    cfg = apply_overrides(Outer(), ["--inner.width=128", "--use_ema=false", "--sizes=3,4,5", "--inner.mode=b"])
    assert cfg.inner.width == 128 and cfg.use_ema is False and cfg.sizes == (3, 4, 5) and cfg.inner.mode == "b"


def test_optional_fields_take_a_value_or_none():
    # PEP 604 unions (`float | None`) were refused as "cannot be set from the command line" before.
    cfg = apply_overrides(Outer(), ["--limit=0.5"])
    assert cfg.limit == 0.5
    assert apply_overrides(cfg, ["--limit=none"]).limit is None
    with pytest.raises(ConfigError, match="limit: expected a number"):
        apply_overrides(Outer(), ["--limit=high"])


def test_unknown_key_suggests_close_match():
    with pytest.raises(ConfigError, match="inner.width"):
        apply_overrides(Outer(), ["--inner.widht=3"])


def test_bad_value_names_key():
    with pytest.raises(ConfigError, match="inner.width: expected an integer"):
        apply_overrides(Outer(), ["--inner.width=wide"])
    with pytest.raises(ConfigError, match="not one of"):
        apply_overrides(Outer(), ["--inner.mode=c"])


def test_round_trip_dict():
    cfg = apply_overrides(Outer(), ["--inner.dropout=0.5"])
    assert from_dict(Outer, to_dict(cfg)) == cfg


def test_preset_suggestion():
    with pytest.raises(ConfigError, match="quickstart"):
        select_preset({"quickstart": 1, "paper": 2}, "quikstart")
