import dataclasses
import json
from typing import Annotated, Literal

import pytest

from unitac_jax.config import (
    ConfigError,
    Decay,
    FieldsByName,
    Fraction,
    PositiveInt,
    apply_overrides,
    check_fields,
    from_dict,
    select_preset,
    to_dict,
)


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
    with pytest.raises(ConfigError, match="--limit=high: expected a number"):
        apply_overrides(Outer(), ["--limit=high"])


def test_unknown_key_suggests_close_match():
    with pytest.raises(ConfigError, match="inner.width"):
        apply_overrides(Outer(), ["--inner.widht=3"])


def test_bad_value_names_key():
    with pytest.raises(ConfigError, match="--inner.width=wide: expected an integer"):
        apply_overrides(Outer(), ["--inner.width=wide"])
    with pytest.raises(ConfigError, match="not one of"):
        apply_overrides(Outer(), ["--inner.mode=c"])


def test_round_trip_dict():
    cfg = apply_overrides(Outer(), ["--inner.dropout=0.5"])
    assert from_dict(Outer, to_dict(cfg)) == cfg


def test_preset_suggestion():
    with pytest.raises(ConfigError, match="quickstart"):
        select_preset({"quickstart": 1, "paper": 2}, "quikstart")


def test_an_enumerated_value_gets_the_close_match():
    with pytest.raises(ConfigError, match=r"--inner.mode=bb: 'bb' is not one of \['a', 'b'\]. Did you mean 'b'\?"):
        apply_overrides(Outer(), ["--inner.mode=bb"])


@dataclasses.dataclass(frozen=True)
class Checked:
    count: PositiveInt = 1
    share: Fraction = 0.5
    decay: Decay = 0.0
    rate: float = 1.0
    kinds: tuple[Literal["x", "y"], ...] = ("x",)
    params: Annotated[FieldsByName, Literal["insert_usb", "wipe_board"]] = FieldsByName()

    def __post_init__(self):
        check_fields(self)


def test_numbers_are_checked_at_parse_time_naming_the_key():
    for override, message in (
        ("--count=0", "--count=0: must be >= 1"),
        ("--share=1.5", r"--share=1.5: must be in \[0, 1\]"),
        ("--decay=1", r"--decay=1: must be in \[0, 1\)"),
        ("--rate=nan", "--rate=nan: must be a finite"),
        ("--rate=inf", "must be a finite"),
        ("--kinds=x,z", "'z' is not one of"),
    ):
        with pytest.raises(ConfigError, match=message):
            apply_overrides(Checked(), [override])
    assert apply_overrides(Checked(), ["--count=3", "--share=1", "--decay=0.99"]) == Checked(
        count=3, share=1.0, decay=0.99
    )
    # a config built in code (or read from JSON) is held to the same checks
    with pytest.raises(ConfigError, match="count=0: must be >= 1"):
        Checked(count=0)
    with pytest.raises(ConfigError, match="kinds: 'z' is not one of"):
        Checked(kinds=("x", "z"))


def test_a_mapping_field_is_set_one_entry_at_a_time_and_round_trips():
    cfg = apply_overrides(
        Checked(),
        [
            "--params.insert_usb.socket_xy_range=0.004,0.002",
            "--params.insert_usb.n=3",
            "--params.wipe_board.speed=1e-3",
        ],
    )
    assert cfg.params == {"insert_usb": {"socket_xy_range": (0.004, 0.002), "n": 3}, "wipe_board": {"speed": 0.001}}
    assert isinstance(cfg.params["insert_usb"]["n"], int) and hash(cfg) == hash(from_dict(Checked, to_dict(cfg)))
    assert from_dict(Checked, json.loads(json.dumps(to_dict(cfg)))) == cfg  # config.json's lists become tuples
    with pytest.raises(TypeError):
        cfg.params["wipe_board"] = {}
    for override, message in (
        ("--params.insrt_usb.n=1", "Did you mean 'insert_usb'"),
        ("--params.insert_usb.n=fast", "--params.insert_usb.n=fast: expected a finite number"),
        ("--params.insert_usb.n=nan", "expected a finite number"),
        ("--params.insert_usb=1", "set one entry at a time"),
        ("--params=insert_usb.n=1:2", r"as --params.insert_usb.n=1,2 "),
    ):
        with pytest.raises(ConfigError, match=message):
            apply_overrides(Checked(), [override])
    with pytest.raises(ConfigError, match="'insrt_usb' is not one of"):
        Checked(params={"insrt_usb": {"n": 1}})


def test_train_config_per_task_options_and_an_older_run_s_string_form():
    from unitac_jax.training.config import TrainConfig, get_preset

    cfg = apply_overrides(
        get_preset("quickstart"),
        [
            "--data.tasks=insert_usb,wipe_board",
            "--data.expert_params.insert_usb.max_turn=0.03",
            "--data.expert_params.insert_usb.retry_steps=90",
        ],
    )
    assert cfg.data.expert_params == {"insert_usb": {"max_turn": 0.03, "retry_steps": 90}}
    # a task the run does not have is refused once every override is in (so the order of options is free)
    apply_overrides(get_preset("quickstart"), ["--data.task_params.wipe_board.x=1", "--data.tasks=wipe_board"])
    with pytest.raises(
        ConfigError,
        match=r"--data.executor_params.adjust_tube.x: task 'adjust_tube' is not in "
        r"--data.tasks \['insert_usb'\]",
    ):
        apply_overrides(get_preset("quickstart"), ["--data.executor_params.adjust_tube.x=1"])
    old = to_dict(get_preset("quickstart"))
    old["data"]["task_params"] = ["insert_usb.socket_xy_range=0:0", "insert_usb.socket_yaw_range=0"]
    assert from_dict(TrainConfig, old).data.task_params == {
        "insert_usb": {"socket_xy_range": (0, 0), "socket_yaw_range": 0}
    }
    old["data"]["task_params"] = ["socket_yaw_range=0"]
    with pytest.raises(ConfigError, match="data.task_params: the saved entry 'socket_yaw_range=0' is not task.field"):
        from_dict(TrainConfig, old)


def test_the_registries_are_keyed_by_the_names_configs_accept():
    from unitac_jax import schema
    from unitac_jax.models.variants import MODEL_PRESETS, VARIANTS, make_variant
    from unitac_jax.sim.perturb import HELD_OUT, PROFILES
    from unitac_jax.sim.tasks import REGISTRY

    assert tuple(PROFILES) == schema.PERTURB_PROFILES and tuple(MODEL_PRESETS) == schema.MODEL_SIZES
    assert tuple(HELD_OUT) == schema.HELD_OUT_PROFILES
    assert VARIANTS == schema.MODEL_VARIANTS and set(REGISTRY) <= set(schema.TASKS)
    for variant in schema.MODEL_VARIANTS:  # every name a config accepts builds
        make_variant(variant, "tiny")
