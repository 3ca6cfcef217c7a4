"""The variants mean what the paper means: each ablation rung adds one component, K is a config field that
reaches every part, the TacVLA gate follows the measured contact, UniTacVLA† reads no touch at inference."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax import config as config_lib
from unitac_jax.models import inference as inf
from unitac_jax.models.unitac import random_params
from unitac_jax.models.variants import ABLATION_LADDER, LADDER_COMPONENTS, make_variant
from unitac_jax.models.vmae import synthetic_tactile_fields
from unitac_jax.policy.plan import chunk_extras
from unitac_jax.policy.transforms import CONTACT_INDENT_MM
from unitac_jax.training.config import get_preset

B = 2


def _flat(cfg, prefix=""):
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out.update(_flat(v, prefix + f.name + "."))
        else:
            out[prefix + f.name] = v
    return out


def test_each_ladder_rung_differs_from_the_rung_below_in_exactly_its_one_component():
    below = _flat(make_variant("vision_only", "small"))  # the first rung adds touch to the vision-only VLA
    for rung, component in zip(ABLATION_LADDER, LADDER_COMPONENTS, strict=True):
        cfg = _flat(make_variant(rung, "small"))
        diff = sorted(k for k in cfg if cfg[k] != below[k])
        field = "backbone.use_queries" if component == "use_queries" else component
        assert diff == [field], (rung, diff)
        assert cfg[field] is True and below[field] is False, rung
        below = cfg
    assert below == _flat(make_variant("unitac", "small"))  # the top rung is the full model


def test_tactile_horizon_is_a_config_field_that_reaches_every_part():
    from unitac_jax.pipeline.model_setup import model_config_for
    from unitac_jax.policy.text import build_tokenizer

    instr = ["insert the usb stick"]
    tok = build_tokenizer(instr)
    base = config_lib.apply_overrides(get_preset("quickstart"), ["--data.tasks=insert_usb"])
    default = model_config_for(base, tok, instr)
    assert default.backbone.tactile_horizon == make_variant("unitac", "tiny").backbone.tactile_horizon
    cfg = config_lib.apply_overrides(base, ["--model.tactile_horizon=5"])
    m = model_config_for(cfg, tok, instr)
    b = m.backbone
    assert (b.tactile_horizon, b.num_queries, m.dit.horizon, m.controller.tactile_horizon) == (
        5,
        5 * b.queries_per_step,
        5,
        5,
    )
    try:
        config_lib.apply_overrides(base, ["--model.tactile_horizon=-1"])
    except config_lib.ConfigError:
        pass
    else:
        raise AssertionError("a negative K was accepted")


def _obs(cfg, tactile):
    h, w = cfg.image_hw
    return dict(images=jnp.zeros((B, 2, h, w, 3), jnp.uint8), tactile=tactile, proprio=jnp.zeros((B, 16), jnp.float32))


def _instruction(cfg):
    li = cfg.instruction_len
    return dict(ids=jnp.full((B, li), 5, jnp.int32), mask=jnp.ones((B, li), bool))


def test_tacvla_gate_follows_the_pads_measured_normal_field():
    cfg = make_variant("tacvla", "tiny")
    params = random_params(cfg, seed=3, scale=0.1)
    th, tw = cfg.vmae.image_hw
    shear = synthetic_tactile_fields(jax.random.key(0), B, (th, tw))
    # pad 0 pressed (normal indentation above the contact threshold), pad 1 only sheared: no contact
    fields = shear.at[:, :, :, :, 0].set(0.0).at[:, 0, th // 2, tw // 2, 0].set(3 * CONTACT_INDENT_MM)
    contact = chunk_extras(fields)["contact"]
    np.testing.assert_array_equal(np.asarray(contact), [[True, False]] * B)

    def actions(tactile):
        extras = chunk_extras(tactile)
        out = inf.infer_chunk(params, cfg, _obs(cfg, tactile), _instruction(cfg), jax.random.key(1), 2, extras)
        return np.asarray(out["actions"])

    ref = actions(fields)
    other = synthetic_tactile_fields(jax.random.key(7), B, (th, tw)).at[..., 0].set(0.0)
    # what the un-pressed pad feels does not reach the policy; what the pressed pad feels does
    np.testing.assert_array_equal(actions(fields.at[:, 1].set(other[:, 1])), ref)
    pressed = fields.at[:, 0, :, :, 1:].set(other[:, 0, :, :, 1:])
    assert np.abs(actions(pressed) - ref).max() > 1e-6


def test_unitac_dagger_reads_no_touch_at_inference():
    cfg = dataclasses.replace(make_variant("unitac", "tiny"), drop_tactile_at_inference=True)
    params = random_params(cfg, seed=4, scale=0.1)
    th, tw = cfg.vmae.image_hw
    a = synthetic_tactile_fields(jax.random.key(2), B, (th, tw))
    b = synthetic_tactile_fields(jax.random.key(3), B, (th, tw)) * 3.0
    outs = []
    for fields in (a, b):
        chunk = inf.infer_chunk(params, cfg, _obs(cfg, fields), _instruction(cfg), jax.random.key(1), 2)
        step = inf.controller_step(params, cfg, chunk["actions"], chunk["future_latents"], fields, 1)
        outs.append((np.asarray(chunk["actions"]), np.asarray(chunk["future_latents"]), np.asarray(step)))
    for x, y in zip(*outs):
        np.testing.assert_array_equal(x, y)
