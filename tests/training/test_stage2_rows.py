"""Stage 2 sees the frame each row acts on: the batch gives row j of a chunk starting at t the tactile frame of
step t + j, and the residual learns, through the real stage-2 batch, loss and train step, a correction that only
that frame reveals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import compute_norm_stats
from unitac_jax.models.variants import make_variant
from unitac_jax.pipeline.model_setup import fit_to_data
from unitac_jax.policy.text import build_tokenizer
from unitac_jax.schema import ObsSpec
from unitac_jax.training import batches as batches_lib
from unitac_jax.training import steps as steps_lib
from unitac_jax.training.config import OptimConfig

SPEC = ObsSpec(image_hw=(16, 16), tactile_hw=(8, 8))
INSTRUCTIONS = ["insert the usb plug into the port"]
HORIZON = 8
LENGTH = 40
EPISODES = 8
CORRECTION = 0.05  # normalised units, inside the controller's 0.1 bound


def _shear_signs(rng) -> np.ndarray:
    """[N, T] ±1: the sign of the gel's shear, flipping after segments of 2-6 steps (several flips per chunk)."""
    signs = np.empty((EPISODES, LENGTH), np.float32)
    for n in range(EPISODES):
        s, t = float(rng.choice([-1.0, 1.0])), 0
        while t < LENGTH:
            seg = int(rng.integers(2, 7))
            signs[n, t : t + seg] = s
            s, t = -s, t + seg
    return signs


@pytest.fixture(scope="module")
def setup():
    rng = np.random.default_rng(0)
    eps = [episode_lib.random_episode(rng, LENGTH, SPEC) for _ in range(EPISODES)]
    batch = episode_lib.stack_episodes(eps)
    tok = build_tokenizer(INSTRUCTIONS)
    cfg = fit_to_data(make_variant("unitac", "tiny"), SPEC.image_hw, SPEC.tactile_hw, tok.vocab_size, HORIZON, 12, 72)
    ds = batches_lib.build_device_dataset(
        batch,
        np.zeros(EPISODES, np.int32),
        np.ones(EPISODES, bool),
        INSTRUCTIONS,
        compute_norm_stats([batch]),
        tok,
        cfg.instruction_len,
        cfg.tcot_len,
        tcot_variants=1,
    )
    signs = _shear_signs(rng)
    # Nothing but the shear sign tells one step from another: blank images and proprio, a gel field that is
    # the sign (normalised), the expert acting `CORRECTION * sign` of the step it acts on.
    # The dataset's step axis is episode-major with no padding: every episode here has LENGTH steps.
    flat = signs.reshape(EPISODES * LENGTH)
    field = flat[:, None, None, None, None] * np.ones((1, 2, *SPEC.tactile_hw, 3), np.float32)
    ds = ds.replace(
        images=jnp.zeros_like(ds.images),
        proprio=jnp.zeros_like(ds.proprio),
        tactile=jnp.asarray(field) * ds.tactile_scale,
        action=jnp.asarray(CORRECTION * flat[:, None] * np.ones((1, ds.action.shape[-1]), np.float32)),
        recovery=jnp.zeros_like(ds.recovery),
    )
    return dict(cfg=cfg, ds=ds, signs=signs)


def test_stage2_batch_gives_every_row_its_own_frame(setup):
    ds, signs = setup["ds"], setup["signs"]
    ep = jnp.array([0, 1, 2, 3], jnp.int32)
    t = jnp.array([0, 5, 33, LENGTH - 1], jnp.int32)  # the last two chunks run past the episode's end
    b = batches_lib.batch_at(ds, ep, t, jax.random.key(0), HORIZON, 2, row_frames=True)
    rows = np.asarray(b["row_tactile"])
    assert rows.shape == (4, HORIZON, 2, *SPEC.tactile_hw, 3)
    for i in range(4):
        idx = np.minimum(int(t[i]) + np.arange(HORIZON), LENGTH - 1)  # clamped like the action targets
        np.testing.assert_allclose(rows[i, :, 0, 0, 0, 0], signs[int(ep[i]), idx], atol=1e-6)
        # normalised as inference normalises (policy.plan.normalize_obs: the raw field over the tactile scale)
        np.testing.assert_allclose(rows[i, 0], np.asarray(b["obs"]["tactile"][i]), atol=1e-6)
    assert len(np.unique(rows[:2, :, 0, 0, 0, 0])) == 2, "every row of a chunk saw one frame"
    assert "row_tactile" not in batches_lib.batch_at(ds, ep, t, jax.random.key(0), HORIZON, 2)


def _chunk_start_bound(signs: np.ndarray) -> float:
    """The smallest expected L1 any controller can reach when every row of the chunk sees the chunk-start frame:
    it then knows only (sign at t, row j), and the best it can answer is the median target given those."""
    groups: dict[tuple, list] = {}
    for n in range(EPISODES):
        for t in range(LENGTH):
            for j in range(HORIZON):
                groups.setdefault((signs[n, t], j), []).append(CORRECTION * signs[n, min(t + j, LENGTH - 1)])
    errs = [np.abs(np.asarray(v) - np.median(v)) for v in groups.values()]
    return float(np.mean(np.concatenate(errs)))


def test_residual_learns_a_correction_only_the_current_frame_reveals(setup):
    cfg, ds = setup["cfg"], setup["ds"]
    bound = _chunk_start_bound(setup["signs"])
    assert bound > 0.3 * CORRECTION  # the chunk-start frame leaves much of the correction unknown

    from unitac_jax.models.unitac import init_params

    params = init_params(cfg, jax.random.PRNGKey(0))
    steps = 250
    tx = steps_lib.make_optimizer(
        OptimConfig(lr=3e-3, warmup_steps=10, weight_decay=0.0), steps, steps_lib.stage2_trainable_mask(params)
    )
    state = steps_lib.init_state(params, tx, 0, ema=False)
    zero_base = lambda p, batch, key: jnp.zeros_like(batch["expert_actions"])  # the correction is the whole target
    step_fn = steps_lib.make_stage2_step(cfg, tx, 16, clean_fraction=0.8, base_fn=zero_base)
    losses = []
    for i in range(steps):
        state, metrics = step_fn(state, ds, np.int32(i))
        losses.append(float(metrics["l_controller"]))
    end = np.mean(losses[-25:])
    assert losses[0] == pytest.approx(CORRECTION, rel=1e-3)  # a zero residual: the whole correction is the error
    print(f"chunk-start bound {bound:.4f}, final stage-2 loss {end:.4f}")
    assert end < 0.5 * bound, f"stage-2 loss {end:.4f} did not fall well below the chunk-start bound {bound:.4f}"
