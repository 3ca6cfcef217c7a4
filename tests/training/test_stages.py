"""Training steps on a tiny model and random episodes (no sim): batches, stage 1/2 steps, bit-exact resume."""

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
from unitac_jax.training.config import OptimConfig, StageConfig
from unitac_jax.training.loop import LoopConfig, commit_to_device, run_stage

SPEC = ObsSpec(image_hw=(16, 16), tactile_hw=(8, 8))
INSTRUCTIONS = ["insert the usb plug into the port", "wipe the board"]


@pytest.fixture(scope="module")
def setup():
    rng = np.random.default_rng(0)
    eps = [episode_lib.random_episode(rng, n, SPEC) for n in (20, 30, 25, 18)]
    batch = episode_lib.stack_episodes(eps)
    norm = compute_norm_stats([batch])
    tok = build_tokenizer(INSTRUCTIONS)
    cfg = fit_to_data(
        make_variant("unitac", "tiny"),
        SPEC.image_hw,
        SPEC.tactile_hw,
        tok.vocab_size,
        15,
        instruction_len=12,
        tcot_len=72,
    )
    ds = batches_lib.build_device_dataset(
        batch,
        np.array([0, 1, 0, 1]),
        np.array([True, True, False, False]),
        INSTRUCTIONS,
        norm,
        tok,
        cfg.instruction_len,
        cfg.tcot_len,
        tcot_variants=2,
    )
    tx = steps_lib.make_optimizer(OptimConfig(lr=1e-3, warmup_steps=2), 6)
    # One compiled stage-1 step shared by every run below (a fresh closure would recompile).
    from unitac_jax.models.unitac import init_params

    params0 = init_params(cfg, jax.random.PRNGKey(0))
    return dict(
        batch=batch,
        norm=norm,
        tok=tok,
        cfg=cfg,
        ds=ds,
        tx=tx,
        params0=params0,
        step1=steps_lib.make_stage1_step(cfg, tx, 4),
    )


def test_sample_batch_gathers_the_right_steps(setup):
    ds = setup["ds"]
    b = jax.jit(lambda k: batches_lib.sample_batch(ds, k, 8, 15, 2))(jax.random.PRNGKey(3))
    # Recover (episode, t) for each sample by matching proprio rows, then check chunk and futures.
    prop = np.asarray(ds.proprio)  # [S, 16]: every valid step, episode-major
    length, start = np.asarray(ds.length), np.asarray(ds.start)
    np.testing.assert_array_equal(start, np.concatenate([[0], np.cumsum(length)[:-1]]))
    assert prop.shape[0] == length.sum()  # no padding rows
    for i in range(8):
        hits = np.argwhere(np.all(prop == np.asarray(b["obs"]["proprio"][i]), axis=-1))[:, 0]
        assert len(hits) == 1
        e = int(np.asarray(ds.step_episode)[hits[0]])
        t = int(hits[0] - start[e])
        assert 0 <= t < length[e]
        raw = np.asarray(setup["batch"].episodes.proprio[e, t], np.float32)
        np.testing.assert_allclose(prop[hits[0]], setup["norm"].normalize("proprio", raw, "quantile"), atol=1e-6)
        for h in range(15):
            np.testing.assert_array_equal(b["actions"][i, h], ds.action[start[e] + min(t + h, length[e] - 1)])
        for k in range(2):
            assert bool(b["future_mask"][i, k]) == (t + 1 + k <= length[e] - 1)
        # The T-CoT ids decode to text that parses back to the step's labels.
        from unitac_jax.data.tcot import parse_tcot

        text = setup["tok"].decode(np.asarray(b["tcot"]["ids"][i]))
        parsed = parse_tcot(text)
        lab = setup["batch"].episodes.labels
        assert parsed["stage"] == int(lab.stage[e, t]) and parsed["slip_risk"] == int(lab.slip_risk[e, t])
        ids = np.asarray(b["instruction"]["ids"][i])
        assert setup["tok"].decode(ids) == INSTRUCTIONS[int(ds.task[e])]


def test_stage2_mix_draws_recovery_steps(setup):
    ds = setup["ds"]
    k = jax.random.PRNGKey(0)
    ep, t = jax.jit(lambda k: batches_lib._draw_steps(ds, k, 4000, 0.8))(k)
    ep, t = np.asarray(ep), np.asarray(t)
    clean = np.asarray(ds.clean)[ep]
    rec = np.asarray(ds.recovery)[np.asarray(ds.start)[ep] + t]
    assert 0.75 < clean.mean() < 0.85  # 80/20 mix
    assert rec[~clean].all()  # the 20% are disturbance/recovery steps


def test_buckets_hold_short_segments_without_padding_and_draw_the_padded_layouts_batches(setup):
    # DAgger's layout: the demonstrations in one padded batch, short relabelled segments in another. The
    # device dataset holds only valid steps either way, and the same key draws the same batches from it as
    # from every episode padded to the longest.
    rng = np.random.default_rng(1)
    segments = [episode_lib.random_episode(rng, 4, SPEC) for _ in range(6)]
    long_eps = episode_lib.unstack_episodes(setup["batch"])
    buckets = episode_lib.EpisodeBuckets((setup["batch"], episode_lib.stack_episodes(segments)))
    padded = episode_lib.stack_episodes(long_eps + segments)
    np.testing.assert_array_equal(buckets.length, padded.length)
    task = np.array([0, 1, 0, 1] + [0] * 6)
    clean = np.array([True, True, False, False] + [False] * 6)
    build = lambda eps: batches_lib.build_device_dataset(
        eps, task, clean, INSTRUCTIONS, setup["norm"], setup["tok"], 12, 72, tcot_variants=2
    )
    ds_b, ds_p = build(buckets), build(padded)
    assert ds_b.images.shape[0] == ds_p.images.shape[0] == 20 + 30 + 25 + 18 + 6 * 4  # valid steps only
    assert ds_b.max_length == 30
    for a, b in zip(jax.tree.leaves(ds_b), jax.tree.leaves(ds_p)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    key = jax.random.PRNGKey(5)
    draw = jax.jit(lambda ds, k: batches_lib.sample_batch(ds, k, 16, 15, 2, clean_fraction=0.5))
    for a, b in zip(jax.tree.leaves(draw(ds_b, key)), jax.tree.leaves(draw(ds_p, key))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a segment's chunk holds its own last action past its end, never the next episode's rows
    last_row = 93 + 3  # the first segment: rows 93..96
    b = batches_lib.batch_at(ds_b, jnp.array([4]), jnp.array([2]), key, 15, 2)
    np.testing.assert_array_equal(b["actions"][0, 1:], np.repeat(np.asarray(ds_b.action)[last_row][None], 14, 0))
    assert not bool(b["future_mask"][0, 1])
    # the norm statistics of the buckets are those of the padded batch's valid steps
    stats_b = compute_norm_stats([buckets]).fields["proprio"]
    stats_p = compute_norm_stats([padded]).fields["proprio"]
    np.testing.assert_allclose(stats_b.mean, stats_p.mean, rtol=1e-6)


def test_early_step_weighting_draws_the_first_steps_that_many_times_as_often(setup):
    ds = setup["ds"]  # episodes of 20, 30, 25 and 18 steps
    length = np.asarray(ds.length)
    n = 200_000
    ep, t = jax.jit(lambda k: batches_lib._draw_steps(ds, k, n, None, (5, 4.0)))(jax.random.PRNGKey(1))
    ep, t = np.asarray(ep), np.asarray(t)
    assert np.all(t < length[ep])
    # Per-step weight 4 on t < 5, 1 elsewhere: every (episode, step) pair's frequency is proportional to it.
    step_w = np.where(np.arange(length.max())[None] < 5, 4.0, 1.0) * (np.arange(length.max())[None] < length[:, None])
    counts = np.zeros_like(step_w)
    np.add.at(counts, (ep, t), 1)
    p = step_w / step_w.sum()
    assert np.all(np.abs(counts / n - p) <= 5 * np.sqrt(p / n)), "frequencies within 5 sigma of the weights"
    early_share = counts[:, :5].sum() / n
    assert abs(early_share - p[:, :5].sum()) < 0.01 and early_share > 0.5  # 80 of 153 weight units
    # Uniform draws are unchanged by the option's existence (a resumed run of an old config draws the same).
    key = jax.random.PRNGKey(2)
    k_ep, k_t = jax.random.split(key, 5)[:2]
    ep0, t0 = batches_lib._draw_steps(ds, key, 64, None)
    ref_ep = jax.random.categorical(k_ep, jnp.log(ds.length.astype(jnp.float32) + 1e-9), shape=(64,))
    np.testing.assert_array_equal(ep0, ref_ep)
    np.testing.assert_array_equal(t0, jnp.floor(jax.random.uniform(k_t, (64,)) * ds.length[ref_ep]).astype(jnp.int32))
    assert steps_lib.early_draws(0, 20.0) is None and steps_lib.early_draws(15, 1.0) is None
    with pytest.raises(ValueError, match="early_weight"):
        StageConfig(early_steps=5, early_weight=-1.0)


def test_early_weighting_of_retried_episodes_only_leaves_the_others_uniform(setup):
    ds = setup["ds"].replace(retried=jnp.array([False, True, False, True]))  # episodes of 20, 30, 25, 18 steps
    length = np.asarray(ds.length)
    n = 200_000
    early = steps_lib.early_draws(5, 4.0, "retried")
    ep, t = jax.jit(lambda k: batches_lib._draw_steps(ds, k, n, None, early))(jax.random.PRNGKey(1))
    ep, t = np.asarray(ep), np.asarray(t)
    assert np.all(t < length[ep])
    valid = np.arange(length.max())[None] < length[:, None]
    step_w = np.where((np.arange(length.max())[None] < 5) & np.asarray(ds.retried)[:, None], 4.0, 1.0) * valid
    counts = np.zeros_like(step_w)
    np.add.at(counts, (ep, t), 1)
    p = step_w / step_w.sum()
    assert np.all(np.abs(counts / n - p) <= 5 * np.sqrt(p / n)), "frequencies within 5 sigma of the weights"
    # Stage 2's clean draws: the same rule over the clean episodes (0 and 1); episode 1 is retried.
    ep2, t2 = jax.jit(lambda k: batches_lib._draw_steps(ds, k, n, 1.0, early))(jax.random.PRNGKey(2))
    ep2, t2 = np.asarray(ep2), np.asarray(t2)
    assert set(np.unique(ep2)) == {0, 1}
    share0 = np.mean(t2[ep2 == 0] < 5)
    share1 = np.mean(t2[ep2 == 1] < 5)
    assert abs(share0 - 5 / 20) < 0.01 and abs(share1 - 20 / 45) < 0.01
    with pytest.raises(ValueError, match="early_episodes"):
        StageConfig(early_steps=5, early_weight=4.0, early_episodes="cut")
    with pytest.raises(ValueError, match="has none"):  # the fixture's dataset: no episode retried
        steps_lib.stage_early_draws(StageConfig(early_steps=5, early_weight=4.0, early_episodes="retried"), setup["ds"])
    assert steps_lib.stage_early_draws(StageConfig(early_steps=5, early_weight=4.0), setup["ds"]) == (5, 4.0)


def _run(setup, tmp_path, name, stop_after=None, step_fn=None, checkpoint_every=100, async_checkpoint=False):
    ds = setup["ds"]
    steps = 6
    tx = setup["tx"]

    def init():  # a copy: a donating step frees the state it is given
        return steps_lib.init_state(jax.tree.map(jnp.copy, setup["params0"]), tx, 7, ema=False)

    step_fn = setup["step1"] if step_fn is None else step_fn
    loop = LoopConfig(
        steps=steps, log_every=1, checkpoint_every=checkpoint_every, progress=False, async_checkpoint=async_checkpoint
    )
    return run_stage(
        name, str(tmp_path), loop, init, step_fn, ds, lambda s: s.params, {}, {}, resume=True, stop_after=stop_after
    )


def test_resume_continues_bit_for_bit(setup, tmp_path):
    full, _ = _run(setup, tmp_path / "a", "stage1")
    # run_stage commits a fresh init to the device: the step's outputs are committed, so an uncommitted
    # first state used to make the second step compile the whole train step again.
    if hasattr(setup["step1"], "_cache_size"):
        assert setup["step1"]._cache_size() == 1
    part, step = _run(setup, tmp_path / "b", "stage1", stop_after=3)
    assert step == 3
    resumed, step = _run(setup, tmp_path / "b", "stage1")
    assert step == 6
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    rows = list(open(tmp_path / "a" / "metrics_stage1.jsonl"))
    assert len(rows) == 6 and "l_action" in rows[0]
    assert (tmp_path / "a" / "loss_stage1.png").exists()


def test_stage2_updates_only_the_controller(setup):
    cfg, ds = setup["cfg"], setup["ds"]
    params = setup["params0"]
    mask = steps_lib.stage2_trainable_mask(params)
    tx = steps_lib.make_optimizer(OptimConfig(lr=1e-2, warmup_steps=0), 3, trainable_mask=mask)
    state = steps_lib.init_state(params, tx, 0, ema=False)
    step_fn = steps_lib.make_stage2_step(cfg, tx, 4, clean_fraction=0.8)
    new, metrics = step_fn(state, ds, np.int32(0))
    assert np.isfinite(float(metrics["loss"]))
    changed = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), params, new.params)
    flat_mask = jax.tree.leaves(mask)
    flat_changed = jax.tree.leaves(changed)
    assert any(flat_changed)
    assert all(m or not c for m, c in zip(flat_mask, flat_changed))  # nothing outside the controller moved


def test_donating_stage1_step_frees_the_old_state_and_computes_the_same(setup, tmp_path):
    """The trainer's stage-1 step donates its state (old and new state are not alive together): same result
    as the plain step, the state passed in is gone afterwards, and asynchronous checkpoints written while
    the next donated step runs hold the right values (a killed run resumes to the plain run's result)."""
    cfg, tx, ds = setup["cfg"], setup["tx"], setup["ds"]
    donating = steps_lib.make_stage1_step(cfg, tx, 4, donate=True)
    full, _ = _run(setup, tmp_path / "plain", "stage1")
    kw = dict(step_fn=donating, checkpoint_every=1, async_checkpoint=True)
    _, step = _run(setup, tmp_path / "donated", "stage1", stop_after=3, **kw)
    resumed, step = _run(setup, tmp_path / "donated", "stage1", **kw)
    assert step == 6
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Committed, as run_stage commits them: an uncommitted argument would compile both steps once more.
    fresh = lambda: commit_to_device(
        steps_lib.init_state(
            jax.tree.map(jnp.copy, setup["params0"]),
            tx,
            0,
            ema=False,
        )
    )
    ds = commit_to_device(ds)
    want, m_want = setup["step1"](fresh(), ds, np.int32(0))
    given = fresh()
    got, m_got = donating(given, ds, np.int32(0))
    if hasattr(donating, "_cache_size"):  # the donated resume and this call reused the one executable
        assert donating._cache_size() == 1 and setup["step1"]._cache_size() == 1
    assert float(m_got["loss"]) == float(m_want["loss"])
    for a, b in zip(jax.tree.leaves(got.params), jax.tree.leaves(want.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert all(x.is_deleted() for x in jax.tree.leaves(given.params))
