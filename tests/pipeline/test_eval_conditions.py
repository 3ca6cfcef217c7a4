"""Evaluation conditions never seen in training: a user profile defined on the command line (a JSON file
here) and a named held-out profile, one with evaluation-time physics randomisation, reach the closed-loop
evaluation unchanged, and its results JSON names each condition's full profile parameters."""

import dataclasses
import json
import os

import jax
import numpy as np

from unitac_jax import config as config_lib
from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import compute_norm_stats
from unitac_jax.evaluation import closed_loop
from unitac_jax.models.unitac import init_params
from unitac_jax.models.variants import make_variant
from unitac_jax.pipeline.evaluate import eval_env_factory
from unitac_jax.pipeline.model_setup import fit_to_data
from unitac_jax.policy.text import build_tokenizer, encode_texts
from unitac_jax.schema import ObsSpec
from unitac_jax.sim import perturb
from unitac_jax.training.config import get_preset

SPEC = ObsSpec(image_hw=(16, 16), tactile_hw=(8, 8))
H = 17
USER = {"base": "default", "direction": [0, 0, 1], "force_range": [1.5, 4.5], "onset_phase": "contact"}


def test_a_held_out_profile_from_the_command_line_reaches_the_eval_results_unchanged(tmp_path):
    path = tmp_path / "profiles.json"
    path.write_text(json.dumps({"up_push": USER}))
    cfg = config_lib.apply_overrides(
        get_preset("quickstart"),
        [
            "--data.tasks=insert_usb",
            "--data.episode_steps=15",
            "--data.image_hw=16,16",
            "--data.tactile_hw=8,8",
            f"--eval.profiles={path}",
            "--eval.conditions=clean,up_push+mass,heldout_1p5x",
        ],
    )
    assert cfg.eval.conditions == ("clean", "up_push+mass", "heldout_1p5x")
    expected = {
        "clean": perturb.PROFILES["clean"],
        "up_push+mass": dataclasses.replace(
            perturb.PROFILES["default"], direction=(0.0, 0.0, 1.0), force_range=(1.5, 4.5), onset_phase="contact"
        ),
        "heldout_1p5x": perturb.HELD_OUT["heldout_1p5x"],
    }

    rng = np.random.default_rng(0)
    batch = episode_lib.stack_episodes([episode_lib.random_episode(rng, n, SPEC) for n in (20, 25)])
    tok = build_tokenizer(["insert the usb plug into the socket"])
    mcfg = fit_to_data(make_variant("vision_only", "tiny"), SPEC.image_hw, SPEC.tactile_hw, tok.vocab_size, H, 12, 72)
    policy = closed_loop.PolicyBundle(
        mcfg, init_params(mcfg, jax.random.PRNGKey(0)), compute_norm_stats([batch], action_horizon=H), 1
    )
    ids, mask = encode_texts(tok, ["insert the usb plug into the socket"], mcfg.instruction_len, "instruction")
    rows = closed_loop.evaluate(
        eval_env_factory(cfg),
        ["insert_usb"],
        cfg.eval.conditions,
        policy,
        {"insert_usb": (ids[0], mask[0])},
        1,
        5,
        "rand",
    )
    closed_loop.write_results(rows, str(tmp_path))
    with open(os.path.join(tmp_path, "eval.json")) as f:
        saved = json.load(f)
    assert [r["condition"] for r in saved] == list(cfg.eval.conditions)
    for r in saved:
        assert r["profile"] == perturb.describe(expected[r["condition"]]), r["condition"]
        assert r["physics"] == (["mass"] if r["condition"] == "up_push+mass" else [])
    assert saved[1]["profile"]["direction"] == [0.0, 0.0, 1.0] and saved[1]["profile"]["force_range"] == [1.5, 4.5]
    assert "physics_ranges" in saved[1] and "physics_ranges" not in saved[0]
