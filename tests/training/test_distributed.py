"""Scale-out on 4 fake CPU devices: the sharded stage-1 step and the sharded synthesis program compute
what their single-device versions compute; multi-host spec resolution and host-local data splits.

The fake-device checks need XLA_FLAGS set before jax is imported, so each runs in its own subprocess.
Both subprocesses start together in one module fixture so their compiles overlap on CI's two cores
(the MJX compile of the synthesis check is the long pole, ~1-2 min).
"""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from unitac_jax.training import distributed

PRELUDE = """
import os
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
import jax, jax.numpy as jnp, numpy as np
assert jax.device_count() == 4, jax.devices()
"""

TRAIN_SCRIPT = PRELUDE + textwrap.dedent(
    """
    from unitac_jax.data import episode as episode_lib
    from unitac_jax.data.normstats import compute_norm_stats
    from unitac_jax.schema import ObsSpec
    from unitac_jax.training import batches as batches_lib, steps as steps_lib
    from unitac_jax.training.config import OptimConfig
    from unitac_jax.pipeline.model_setup import fit_to_data
    from unitac_jax.policy.text import build_tokenizer
    from unitac_jax.training.mesh import make_mesh, place_train_state, replicate, FSDP_AXIS
    from unitac_jax.training.loop import commit_to_device
    from unitac_jax.models.variants import make_variant
    from unitac_jax.models.unitac import init_params

    spec = ObsSpec(image_hw=(16, 16), tactile_hw=(8, 8))
    instr = ["insert the usb plug into the port", "wipe the board"]
    rng = np.random.default_rng(0)
    batch = episode_lib.stack_episodes([episode_lib.random_episode(rng, n, spec) for n in (20, 30, 25, 18)])
    tok = build_tokenizer(instr)
    cfg = fit_to_data(make_variant("unitac", "tiny"), spec.image_hw, spec.tactile_hw, tok.vocab_size, 15,
                      instruction_len=12, tcot_len=72)
    ds = batches_lib.build_device_dataset(batch, np.array([0, 1, 0, 1]), np.array([True, True, False, False]),
                                          instr, compute_norm_stats([batch]), tok, cfg.instruction_len, cfg.tcot_len)
    tx = steps_lib.make_optimizer(OptimConfig(lr=1e-3, warmup_steps=0), 10)
    params = init_params(cfg, jax.random.PRNGKey(0))
    B = 8

    def run(mesh):
        state = steps_lib.init_state(params, tx, 7, ema=True)
        data = ds
        if mesh is None:  # committed, as run_stage does: else the second step compiles the step again
            state, data = commit_to_device((state, data))
        else:
            state = place_train_state(state, mesh, min_size=256)  # small threshold: FSDP really shards
            data = replicate(ds, mesh)
        step = steps_lib.make_stage1_step(cfg, tx, B, ema_decay=0.9, mesh=mesh)
        losses = []
        for i in range(2):
            state, m = step(state, data, np.int32(i))
            losses.append(float(m["loss"]))
        return state, losses

    ref, ref_l = run(None)
    assert all(np.isfinite(ref_l)) and ref_l[0] != ref_l[1]
    # One mesh of data 2 x fsdp 2: the batch split over the data axis (gradients averaged across it) and the
    # parameters split over the fsdp axis, both in one compiled step (a pure data-parallel mesh is the same
    # step with the fsdp axis of size one, and a compile more).
    mesh = make_mesh(2)
    state, losses = run(mesh)
    leaves = jax.tree.leaves(state.params)
    # some parameter really lives split over the fsdp axis
    assert any(FSDP_AXIS in str(x.sharding.spec) for x in leaves), "no parameter was FSDP-sharded"
    assert all(len(x.sharding.device_set) == 4 for x in leaves)
    np.testing.assert_allclose(losses, ref_l, rtol=2e-5, atol=1e-6)
    # Adam divides each gradient by its own running RMS, so an element whose gradient is at rounding
    # level (sharded reductions sum in another order) can move by anything up to the learning rate per
    # step: rounding decides its update's size and even its sign (seen: 1 element of 14,176 off by 4.7e-5
    # on one 2-core VM). So: all but 0.1% of the elements within 2e-5 (1% of the 2e-3 a well-conditioned
    # element moves in 2 steps of lr 1e-3), and none further than two steps of a flipped sign (4e-3). A
    # sharding bug (a gradient not averaged, or averaged twice) moves most elements, not a few.
    for name, tree in (("params", "params"), ("ema", "ema_params")):
        pairs = [(np.asarray(a), np.asarray(b)) for a, b in
                 zip(jax.tree.leaves(getattr(ref, tree)), jax.tree.leaves(getattr(state, tree)))]
        off = sum(int(np.sum(np.abs(b - a) > 2e-5 + 1e-4 * np.abs(a))) for a, b in pairs)
        total = sum(a.size for a, _ in pairs)
        worst = max(float(np.max(np.abs(b - a))) for a, b in pairs)
        assert off <= 1e-3 * total and worst <= 4e-3, f"{name}: {off} of {total} elements off, worst {worst:.2e}"
    # The step moved the params (an identity step would also "agree").
    moved = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(state.params)))
    assert moved > 1e-4, moved
    print("TRAIN_OK")
    """
)

SYNTH_SCRIPT = PRELUDE + textwrap.dedent(
    """
    from unitac_jax.sim import make_env
    from unitac_jax.data.experts import make_expert
    from unitac_jax.data import synth
    from unitac_jax.data.sharded_synth import make_sharded_program, host_local

    env = make_env("insert_usb", cameras=False, tactile=False, episode_steps=10)
    expert = make_expert("insert_usb", env)
    profiles = ("clean", "default")
    pi = np.array([0, 1, 0, 1], np.int32)
    key = jax.random.PRNGKey(3)
    ref = synth.make_program(env, expert, 4, profile=profiles)(key, 5, pi)
    sharded_prog = make_sharded_program(env, expert, 4, profile=profiles)
    out = sharded_prog(key, 5, pi)
    sh = out.batch.episodes.proprio.sharding
    assert len(sh.device_set) == 4 and not sh.is_fully_replicated, sh
    assert [len(s.data) for s in out.batch.episodes.proprio.addressable_shards] == [1, 1, 1, 1]
    a = jax.tree_util.tree_flatten_with_path(host_local(ref))[0]
    b = jax.tree.leaves(host_local(out))
    assert len(a) == len(b)
    moved = np.abs(np.diff(np.asarray(ref.batch.episodes.proprio), axis=1)).max()
    assert moved > 1e-3, "the episodes did not move: the comparison would be vacuous"
    for (path, x), y in zip(a, b):
        name = jax.tree_util.keystr(path)
        assert x.shape == y.shape, (name, x.shape, y.shape)
        if x.dtype.kind == "f":
            # vmap over 4 vs 1 episode changes XLA's vectorisation, hence float rounding inside the
            # contact solver; 10 control steps of contact keep it at the 1e-4 level.
            np.testing.assert_allclose(y, x, rtol=1e-3, atol=2e-3, err_msg=name)
        else:
            np.testing.assert_array_equal(y, x, err_msg=name)
    np.testing.assert_array_equal(np.asarray(out.episode_index), [5, 6, 7, 8])
    print("SYNTH_OK")
    """
)


@pytest.fixture(scope="module")
def fake_device_runs():
    env = dict(os.environ)
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = repo + os.pathsep + env.get("PYTHONPATH", "")
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for name, script in (("train", TRAIN_SCRIPT), ("synth", SYNTH_SCRIPT))
    }
    results = {}
    try:
        for name, p in procs.items():
            # A guard against a hang, not a speed bound: alone each script takes ~7 min on the 2-core dev VM
            # (2026-12-16), and with the other xdist worker busy 600 s was not always enough.
            out, err = p.communicate(timeout=1500)
            results[name] = (p.returncode, out, err)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    return results


def test_sharded_stage1_step_matches_single_device(fake_device_runs):
    rc, out, err = fake_device_runs["train"]
    assert rc == 0 and "TRAIN_OK" in out, err[-4000:]


@pytest.mark.slow
def test_sharded_synthesis_matches_unsharded(fake_device_runs):
    rc, out, err = fake_device_runs["synth"]
    assert rc == 0 and "SYNTH_OK" in out, err[-4000:]


# ---- multi-host spec and host-local splits (pure, no devices) ----------------------------------------------------
def test_single_process_resolves_to_no_distributed_init():
    assert distributed.resolve_spec(environ={}) is None
    assert distributed.resolve_spec(environ={"SLURM_NTASKS": "1", "SLURM_JOB_NODELIST": "n1"}) is None
    assert distributed.maybe_initialize_distributed(environ={}) is None


def test_coordinator_from_env_and_args():
    spec = distributed.resolve_spec(
        environ={
            "UNITAC_COORDINATOR": "node0:1234",
            "UNITAC_NUM_PROCESSES": "4",
            "UNITAC_PROCESS_ID": "2",
            "UNITAC_LOCAL_DEVICE_IDS": "0,1",
        }
    )
    assert spec.initialize_kwargs() == {
        "coordinator_address": "node0:1234",
        "num_processes": 4,
        "process_id": 2,
        "local_device_ids": [0, 1],
    }
    # explicit arguments win over the environment
    spec = distributed.resolve_spec("h:9", 2, 1, environ={"UNITAC_COORDINATOR": "node0:1234"})
    assert (spec.coordinator, spec.num_processes, spec.process_id, spec.source) == ("h:9", 2, 1, "args")
    slurm = distributed.resolve_spec(environ={"SLURM_NTASKS": "8", "SLURM_STEP_NODELIST": "n[1-8]"})
    assert slurm.source == "slurm" and slurm.initialize_kwargs() == {}


@pytest.mark.parametrize(
    "env,match",
    [
        ({"UNITAC_COORDINATOR": "node0"}, "host:port"),
        ({"UNITAC_COORDINATOR": "node0:1"}, "UNITAC_NUM_PROCESSES"),
        ({"UNITAC_COORDINATOR": "node0:1", "UNITAC_NUM_PROCESSES": "2", "UNITAC_PROCESS_ID": "2"}, "0..1"),
        ({"UNITAC_COORDINATOR": "node0:1", "UNITAC_NUM_PROCESSES": "two", "UNITAC_PROCESS_ID": "0"}, "integer"),
        ({"SLURM_NTASKS": "2"}, "srun"),
    ],
)
def test_bad_distributed_settings_are_refused(env, match):
    with pytest.raises(ValueError, match=match):
        distributed.resolve_spec(environ=env)


def test_process_episode_ranges_partition_the_dataset():
    ranges = [distributed.process_episode_range(12, i, 3) for i in range(3)]
    assert sorted(i for r in ranges for i in r) == list(range(12))
    assert [len(r) for r in ranges] == [4, 4, 4]
    with pytest.raises(ValueError, match="multiple of 5"):
        distributed.process_episode_range(12, 0, 5)
    assert distributed.local_episode_range(6) == range(6)  # one process holds everything
    np.testing.assert_array_equal(distributed.local_profile_index(np.arange(6), 6), np.arange(6))
