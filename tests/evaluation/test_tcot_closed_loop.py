"""The closed-loop evaluation scores each plan's generated T-CoT against the sim's labels at the step the plan
was made from: the labels it records are the labeler's on that state, and a text that says exactly those labels
scores 100% on every field."""

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax import config as config_lib
from unitac_jax.data import episode as episode_lib
from unitac_jax.data import tcot as tcot_lib
from unitac_jax.data.labels import make_labeler
from unitac_jax.data.normstats import compute_norm_stats
from unitac_jax.data.synth import reset_episode
from unitac_jax.evaluation import closed_loop
from unitac_jax.models.unitac import init_params
from unitac_jax.models.variants import make_variant
from unitac_jax.pipeline.evaluate import eval_env_factory
from unitac_jax.pipeline.model_setup import fit_to_data
from unitac_jax.policy.text import build_tokenizer, encode_texts
from unitac_jax.schema import ObsSpec
from unitac_jax.training.config import get_preset

SPEC = ObsSpec(image_hw=(16, 16), tactile_hw=(8, 8))
H = 17
INSTRUCTION = "insert the usb plug into the socket"


def test_closed_loop_tcot_is_scored_against_the_labels_of_its_planning_step():
    cfg = config_lib.apply_overrides(
        get_preset("quickstart"),
        ["--data.tasks=insert_usb", "--data.episode_steps=15", "--data.image_hw=16,16", "--data.tactile_hw=8,8"],
    )
    env = eval_env_factory(cfg)("insert_usb")
    rng = np.random.default_rng(0)
    batch = episode_lib.stack_episodes([episode_lib.random_episode(rng, n, SPEC) for n in (20, 25)])
    tok = build_tokenizer([INSTRUCTION])
    mcfg = fit_to_data(make_variant("unitac", "tiny"), SPEC.image_hw, SPEC.tactile_hw, tok.vocab_size, H, 12, 72)
    assert mcfg.use_tcot and mcfg.use_coarse
    policy = closed_loop.PolicyBundle(
        mcfg, init_params(mcfg, jax.random.PRNGKey(0)), compute_norm_stats([batch], action_horizon=H), 1
    )
    ids, mask = encode_texts(tok, [INSTRUCTION], mcfg.instruction_len, "instruction")
    episodes = 2
    fn = closed_loop.make_rollout(env, policy, ids[0], mask[0], episodes, ("clean",), tcot=True)
    key = jax.random.PRNGKey(3)
    out = jax.device_get(fn(policy.params, key))
    n_plans = 1  # 15 control steps, one 15-step chunk
    assert out["tcot/ids"].shape[:2] == (episodes, n_plans)
    assert out["tcot/mask"][:, :, 0].all()  # <bos> leads every generated text

    # the first plan is made from the reset state: its labels are the labeler's there
    keys, profile_index, _ = closed_loop.eval_reset_keys(key, episodes, 1)
    setups = closed_loop.condition_setups(env, ("clean",))
    models, in_axes, shifts = closed_loop.condition_physics(env, setups, keys, episodes)
    profiles = tuple(p for p, _ in setups)
    labeler = make_labeler(env)

    @jax.jit  # one compile: an eager vmapped reset dispatches MJX (and the sensors) op by op
    def reset_labels(keys, models, profile_index, shifts):
        states = jax.vmap(lambda k, m, p, s: reset_episode(env, profiles, k, m, p, s), in_axes=(0, in_axes, 0, 0))(
            keys, models, profile_index, shifts
        )
        return jax.vmap(labeler)(jax.vmap(labeler.init)(states), states)[1]

    direct = reset_labels(keys, models, profile_index, shifts)
    for field in ("stage", "intensity_level", "slip_risk", "dominant", "visible"):
        np.testing.assert_array_equal(out[f"tcot/label/{field}"][:, 0], np.asarray(getattr(direct, field)), field)

    # a decoder that says exactly the recorded labels scores 100%; the random model's own text is scored too
    tcot = {k[5:]: v for k, v in out.items() if k.startswith("tcot/")}
    said = iter(
        tcot_lib.render_tcot(
            {f: tcot[f"label/{f}"][e, 0] for f in ("stage", "intensity_level", "slip_risk", "dominant", "visible")}
        )
        for e in range(episodes)
    )
    perfect = closed_loop.score_generated_tcot(tcot, lambda _ids: next(said))
    assert perfect["n"] == episodes * n_plans and perfect["all_correct"] == 1.0
    own = closed_loop.score_generated_tcot(tcot, tok.decode)
    assert own["n"] == episodes * n_plans and 0.0 <= own["all_correct"] <= 1.0
    assert jnp.all(jnp.isfinite(jnp.asarray([v for v in own.values()])))
