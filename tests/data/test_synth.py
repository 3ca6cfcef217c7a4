"""The compiled synthesis program: output validates against episode.py, is deterministic for a seed, is
one jitted function, and the CLI writes a readable MCAP dataset with norm stats and a summary."""

import json

import jax
import numpy as np
import pytest

from tests.data import synth_fixtures as fx
from unitac_jax.data import episode as ep_lib
from unitac_jax.data import exploration, mcap, synth
from unitac_jax.data.experts import make_expert
from unitac_jax.data.exploration import ExplorationNoise
from unitac_jax.sim import make_env


def test_output_validates_against_episode_layout():
    out = fx.insert_run()
    env = fx.insert_env()
    n, t = ep_lib.validate_batch(out.batch, env.obs_spec)
    assert (n, t) == (len(fx.INSERT_INDEX), fx.INSERT_STEPS)
    eps = out.batch.episodes
    assert eps.images.dtype == np.uint8 and eps.images.max() > 0, "cameras rendered"
    assert np.abs(eps.tactile[..., 0]).max() > 0.05, "gel fields carry the grasp"
    np.testing.assert_array_equal(eps.time_ns[0], ep_lib.control_times_ns(t))


def test_deterministic_for_a_seed_and_batch_independent():
    # Episode i depends on (key, index) only: a second call with first_index 1 computes episodes 1..5 again,
    # each at another position of the batch, and every output of theirs is the same to the bit (so a call is
    # also deterministic: a repeat of the same call would prove less).
    prog = fx.insert_program()
    a = fx.insert_run(0)
    c = synth.to_host(prog(jax.random.PRNGKey(0), 1, np.roll(fx.INSERT_INDEX, -1)))
    n = len(fx.INSERT_INDEX)
    checked = 0
    for (path, x), (_, y) in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(c)):
        x, y = np.asarray(x), np.asarray(y)
        if x.ndim and x.shape[0] == n:  # per episode
            np.testing.assert_array_equal(y[:-1], x[1:], err_msg=jax.tree_util.keystr(path))
            checked += 1
        else:
            np.testing.assert_array_equal(y, x, err_msg=jax.tree_util.keystr(path))
    assert checked >= 10, checked  # every episode field, the trace and the outcome
    assert not np.array_equal(c.batch.episodes.proprio[-1], a.batch.episodes.proprio[-1]), "episode 6 is new"


def test_program_is_one_jitted_call():
    prog = fx.insert_program()
    lowered = prog.lower(jax.random.PRNGKey(0))
    text = lowered.as_text()
    assert "while" in text  # the time scan is inside the program, not a host loop


def test_profile_assignment_exact_share():
    which = synth.profile_assignment(np.arange(100), 100, 20)
    assert which.sum() == 20 and which[:10].sum() == 2
    assert synth.profile_assignment(np.arange(5), 5, None).sum() == 0
    # integer arithmetic: 1 of 49 is one episode (a float share 1/49 times 49 rounds below 1)
    assert synth.profile_assignment(np.arange(49), 49, 1).sum() == 1
    with pytest.raises(ValueError, match="perturbed"):
        synth.profile_assignment(np.arange(3), 3, 4)
    with pytest.raises(ValueError, match="profile_index"):
        fx.insert_program()(jax.random.PRNGKey(0), 0, np.array([0, 5, 0, 0, 0, 0]))


def test_mcap_round_trip_of_synthesised_episode(tmp_path):
    out = fx.insert_run()
    env = fx.insert_env()
    ep = ep_lib.unstack_one(out.batch, 3)
    meta = ep_lib.EpisodeMeta(
        task="insert_usb",
        instruction=env.task.instruction,
        seed=3,
        success=bool(out.success[3]),
        expert_success=bool(out.success[3]),
        perturbation_profile="default",
        obs_spec=env.obs_spec,
    )
    path = mcap.write_episode(tmp_path / "ep.mcap", ep, meta)
    back, meta_back = mcap.read_episode(path)
    for name, value in ep_lib.iter_fields(ep):
        np.testing.assert_array_equal(ep_lib.get_field(back, name), value, err_msg=name)
    assert meta_back.perturbation_profile == "default"


def test_cli_writes_dataset(tmp_path, capsys, monkeypatch):
    from unitac_jax import synth as cli
    from unitac_jax.data import shared_batch

    # The fixture's compiled program stands in for build_program (same task, 6 episodes a batch, a
    # clean/default mix), so the CLI's writing path runs without another MJX compile.
    mix = [
        "--data.tasks=insert_usb",
        "--data.episodes_per_task=4",
        "--data.recovery_episodes_per_task=4",
        "--data.perturb_profile=default",
    ]
    args = cli.parse_args([*mix, "--batch", "6", "--out", str(tmp_path)])
    # The serial and the pooled run below synthesise the same two batches: the program runs each once.
    program = fx.insert_program_remembering_calls()
    summary = cli.write_dataset(args, program)
    ds = mcap.Dataset(tmp_path)
    assert len(ds) == 8 and ds.total_steps == 8 * fx.INSERT_STEPS
    profiles = sorted(e.perturbation_profile for e in ds.entries)
    assert profiles == ["clean"] * 4 + ["default"] * 4
    assert [e.perturbation_profile for e in ds.entries][:4] == ["clean", "default"] * 2  # interleaved: every prefix
    on_disk = json.loads((tmp_path / "synth_summary.json").read_text())
    assert on_disk["episodes"] == 8 and on_disk["steps"] == 8 * fx.INSERT_STEPS
    assert sum(on_disk["labels"]["stage"].values()) == on_disk["steps"]
    assert summary["expert_success"]["clean (clean)"]["episodes"] == 4
    stats = json.loads((tmp_path / "norm_stats.json").read_text())
    assert stats["num_episodes"] == 8
    episode, meta = ds[0]
    assert meta.task == "insert_usb" and meta.scene_mjcf and "usb_plug" in meta.scene_mjcf
    printed = capsys.readouterr().out
    assert "expert success clean" in printed and "stage" in printed and "h of 30 Hz demonstration per minute" in printed
    with pytest.raises(SystemExit, match="--data.tasks"):
        cli.write_dataset(
            cli.parse_args(
                [
                    "--data.tasks=wipe_board",
                    "--data.episodes_per_task=1",
                    "--data.recovery_episodes_per_task=0",
                    "--out",
                    str(tmp_path),
                ]
            ),
            fx.insert_program(),
        )

    # The writer-pool path (back-pressure over the double-buffered batches) with float16 gel fields writes
    # the same episodes; only the tactile fields are rounded, to float16.
    # The batches reach the writers through a shared file (here in a tmp dir, whatever /dev/shm's size on
    # the test machine), which is gone afterwards.
    pooled, shm = tmp_path / "pooled", tmp_path / "shm"
    shm.mkdir()
    monkeypatch.setattr(shared_batch, "SHM_DIR", shm)
    monkeypatch.setattr(cli, "SHM_MARGIN_BYTES", 0)
    args = cli.parse_args(
        [*mix, "--batch", "6", "--out", str(pooled), "--workers", "2", "--tactile-encoding", "float16le"]
    )
    pooled_summary = cli.write_dataset(args, program)
    assert pooled_summary["labels"] == summary["labels"]
    assert pooled_summary["writer_handover"] == {"shared memory": 2, "pickled": 0}
    assert list(shm.iterdir()) == []
    # The writers computed the tactile statistics (from the float32 fields, before float16 encoding): the same
    # histogram quantiles, and moments to float64 rounding, as the parent's own pass.
    pooled_stats = json.loads((pooled / "norm_stats.json").read_text())
    assert pooled_stats["num_episodes"] == stats["num_episodes"] and pooled_stats["num_steps"] == stats["num_steps"]
    for field in ("tactile", "proprio", "action"):
        for key in ("q01", "q99", "min", "max", "quantile_bin_width"):
            assert pooled_stats["fields"][field][key] == stats["fields"][field][key], (field, key)
        for key in ("mean", "std"):
            np.testing.assert_allclose(
                pooled_stats["fields"][field][key],
                stats["fields"][field][key],
                rtol=1e-12,
                atol=1e-15,
                err_msg=f"{field} {key}",
            )
    ds16 = mcap.Dataset(pooled)
    assert [e.file for e in ds16.entries] == [e.file for e in ds.entries]
    for i in (0, 7):
        (a, meta_a), (b, meta_b) = ds[i], ds16[i]
        assert meta_a == meta_b
        for name, value in ep_lib.iter_fields(a):
            want = value.astype(np.float16).astype(np.float32) if name == "tactile" else value
            np.testing.assert_array_equal(ep_lib.get_field(b, name), want, err_msg=name)


@pytest.mark.parametrize("handover", ["shared memory", "pickled"])
def test_parallel_mcap_writing_matches_serial(tmp_path, monkeypatch, handover):
    import concurrent.futures
    import multiprocessing

    from unitac_jax import synth as cli
    from unitac_jax.data import shared_batch
    from unitac_jax.schema import ObsSpec

    spec = ObsSpec(image_hw=(4, 4), tactile_hw=(3, 4))
    rng = np.random.default_rng(0)
    episodes = [ep_lib.random_episode(rng, t, spec) for t in (5, 3, 4)]  # padded to 5 in the batch
    batch = ep_lib.stack_episodes(episodes)
    metas = [
        ep_lib.EpisodeMeta(task="insert_usb", instruction="x", seed=i, success=True, expert_success=True, obs_spec=spec)
        for i in range(3)
    ]
    shm = tmp_path / "shm"
    shm.mkdir()
    # "pickled": the shared-memory file system has too little room for the batch plus the margin
    monkeypatch.setattr(cli, "SHM_MARGIN_BYTES", 0 if handover == "shared memory" else 1 << 62)
    out = tmp_path / "out"
    with (
        concurrent.futures.ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool,
        shared_batch.SharedArena(shm) as arena,
    ):
        futures, shared = cli.write_parallel(pool, out, batch, metas, 0, arena=arena, stats_fields=("tactile",))
        assert (shared is not None) == (handover == "shared memory")
        paths, stats = zip(*[f.result() for f in futures])
        if shared is not None:
            shared.close()
    assert list(shm.iterdir()) == []
    ds = mcap.Dataset.reindex(out)
    assert len(ds) == 3 and [p.split("/")[-1] for p in paths] == [e.file for e in ds.entries]
    from unitac_jax.data import normstats

    for i, ep in enumerate(episodes):
        own = normstats.field_running_stats(ep, "tactile")  # each worker's stats cover its episode's valid steps
        np.testing.assert_array_equal(stats[i]["tactile"].counts, own.counts)
        np.testing.assert_array_equal(stats[i]["tactile"].mean, own.mean)
        back, meta = ds[i]
        assert meta.seed == i
        for name, value in ep_lib.iter_fields(ep):
            np.testing.assert_array_equal(ep_lib.get_field(back, name), value, err_msg=name)


def test_shared_batch_gives_each_episode_cut_to_its_length_and_says_when_it_is_gone(tmp_path):
    import pickle

    from unitac_jax.data import shared_batch
    from unitac_jax.schema import ObsSpec

    spec = ObsSpec(image_hw=(4, 4), tactile_hw=(3, 4))
    rng = np.random.default_rng(1)
    batch = ep_lib.stack_episodes([ep_lib.random_episode(rng, t, spec) for t in (2, 6)])
    with shared_batch.SharedArena(tmp_path) as arena, shared_batch.SharedBatch(batch, arena) as shared:
        refs = pickle.loads(pickle.dumps(shared.episodes()))  # what a worker receives
        assert len(pickle.dumps(refs[1])) < 4096  # a reference, not the arrays
        for i, ref in enumerate(refs):
            want = ep_lib.unstack_one(batch, i)
            got = ref.load()
            for (path, a), (_, b) in zip(
                jax.tree_util.tree_leaves_with_path(want), jax.tree_util.tree_leaves_with_path(got)
            ):
                assert a.dtype == b.dtype, path
                np.testing.assert_array_equal(b, a, err_msg=str(path))
        assert shared_batch.nbytes(batch) >= sum(np.asarray(a).nbytes for a in jax.tree.leaves(batch.episodes))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError, match="removed before episode 1 was read"):
        refs[1].load()

    # An arena hands the file of a written batch to the next one (its pages are already allocated), grows it
    # for a bigger batch, and removes its files when closed.
    bigger = ep_lib.stack_episodes([ep_lib.random_episode(rng, t, spec) for t in (7, 3, 5)])
    with shared_batch.SharedArena(tmp_path) as arena:
        first = shared_batch.SharedBatch(batch, arena)
        path = first.path
        first.close()
        assert [p.name for p in tmp_path.iterdir()] == [path.split("/")[-1]]  # given back, not removed
        second = shared_batch.SharedBatch(bigger, arena)
        assert second.path == path and second.size >= shared_batch.nbytes(bigger)
        for i, ref in enumerate(second.episodes()):
            np.testing.assert_array_equal(ref.load().tactile, ep_lib.unstack_one(bigger, i).tactile)
        assert arena.free_bytes_needed(1) > 0  # the one file is in use
        second.close()
        assert arena.free_bytes_needed(second.size) == 0
    assert list(tmp_path.iterdir()) == []


def test_exploration_noise_is_an_ou_process_in_its_window_and_leaves_the_gripper_alone():
    noise = ExplorationNoise(std_rad=0.004, tau_steps=8.0, steps=50)
    state = jax.vmap(lambda k: exploration.init(noise, k))(jax.random.split(jax.random.PRNGKey(3), 2000))
    step = jax.jit(jax.vmap(lambda s, t: exploration.advance(noise, s, t), in_axes=(0, None)))
    offsets = []
    for t in range(60):
        state, off = step(state, t)
        offsets.append(np.asarray(off))
    offsets = np.stack(offsets, 1)  # [episodes, T, 8]
    arm = offsets[:, :50, :7]
    assert np.all(offsets[..., 7] == 0), "the gripper command is never perturbed"
    assert np.all(offsets[:, 50:] == 0), "no noise after the window"
    np.testing.assert_allclose(arm.std(), 0.004, rtol=0.05)  # stationary from the first step
    lag1 = np.mean(arm[:, 1:] * arm[:, :-1]) / np.mean(arm**2)
    np.testing.assert_allclose(lag1, np.exp(-1 / 8.0), atol=0.02)
    with pytest.raises(ValueError, match="tau_steps"):
        ExplorationNoise(std_rad=0.01, tau_steps=0.0)
    with pytest.raises(ValueError, match="std_rad"):
        ExplorationNoise(std_rad=-1.0)


def test_exploration_noise_moves_the_arm_but_not_the_scene_and_the_labels_stay_the_experts():
    clean = fx.wipe_run()  # episodes 0..3 of PRNGKey(0), no noise
    env = make_env("wipe_board", episode_steps=fx.WIPE_STEPS, tactile=False, cameras=False)
    steps, window = 12, 8
    noise = ExplorationNoise(std_rad=0.02, tau_steps=4.0, steps=window)
    prog = synth.make_program(env, make_expert("wipe_board", env), 2, steps, "clean", record=False, exploration=noise)
    noisy = synth.to_host(prog(jax.random.PRNGKey(0)))
    ex = np.asarray(noisy.trace["exploration"])  # [2, T, 7]: executed minus recorded
    assert np.all(np.abs(ex[:, :window]).max(axis=(1, 2)) > 0.01) and np.all(ex[:, window:] == 0)
    a, b = clean.batch.episodes, noisy.batch.episodes
    # Same scene and the same first label: the noise has its own key and acts only after the first action.
    np.testing.assert_array_equal(b.proprio[:, 0], a.proprio[:2, 0])
    np.testing.assert_allclose(b.action[:, 0], a.action[:2, 0], atol=1e-6)
    # The executed noise moved the arm, and the expert's recorded actions respond to where it went.
    assert np.abs(b.proprio[:, 3, :7] - a.proprio[:2, 3, :7]).max() > 1e-3
    assert np.abs(b.action[:, 3, :7] - a.action[:2, 3, :7]).max() > 1e-3


def test_draw_miss_has_the_offset_the_share_and_every_direction():
    from unitac_jax.data.experts.insert import InsertParams, draw_miss

    misses = np.asarray(
        jax.vmap(lambda k: draw_miss(InsertParams(miss_offset=0.003, miss_fraction=0.25), k))(
            jax.random.split(jax.random.PRNGKey(1), 4000)
        )
    )
    radius = np.linalg.norm(misses, axis=1)
    on = radius > 0
    np.testing.assert_allclose(radius[on], 0.003, rtol=1e-5)
    assert abs(on.mean() - 0.25) < 0.03
    angles = np.arctan2(misses[on, 1], misses[on, 0])
    assert np.histogram(angles, bins=8, range=(-np.pi, np.pi))[0].min() > 0.6 * on.sum() / 8
    assert not np.any(np.asarray(draw_miss(InsertParams(), jax.random.PRNGKey(0))))
    with pytest.raises(ValueError, match="miss_fraction"):
        InsertParams(miss_fraction=1.5)


def test_a_missing_executor_lands_beside_the_mouth_and_retries_while_the_labels_stay_the_experts():
    env = make_env(
        "insert_usb",
        tactile=False,
        cameras=False,
        # The creeping grasp this executor's miss was sized for: with the stick-slip element on, the missed
        # descent shows no tip force before its retry (open, docs/STATUS.md), so the miss is tested without it.
        **{"task.socket_xy_range": (0.0, 0.0), "task.socket_yaw_range": 0.0, "physics.stiction": False},
    )
    expert = make_expert("insert_usb", env)
    executor = make_expert("insert_usb", env, miss_offset=0.0035, miss_fraction=0.5)
    prog = synth.make_program(env, expert, 4, 80, "clean", record=False, executor=executor)
    out = synth.to_host(prog(jax.random.PRNGKey(0)))
    executed, labelled = np.asarray(out.trace["executor_phase"]), np.asarray(out.trace["phase"])
    force = np.asarray(out.trace["task_force"])
    missed = np.any(executed != labelled, axis=1)
    assert missed.any() and not missed.all(), "a miss_fraction of 0.5 over 4 episodes: some miss, some do not"
    for i in np.nonzero(missed)[0]:
        first = np.argmax(executed[i] == 1)
        back = first + np.argmax(executed[i, first:] == 0)
        assert executed[i, first] == 1 and back > first, "its missed descent ends back in ALIGN (the retry)"
        # It stood the plug on the socket's face: tip force with no insertion.
        assert np.max(force[i, first:back]) > 1.0
        # The labelling expert, seeing the tip ~3.5 mm off the axis, never descends there: it is in ALIGN.
        assert np.all(labelled[i, first:back] == 0)
    for i in np.nonzero(~missed)[0]:  # no miss drawn: the executor is the expert, and it seats the plug
        assert np.any(executed[i] == 2)
    # The demonstrated part: from the first row after the last deviation, which comes after the retry.
    differs = np.asarray(out.trace["executed_differs"])
    assert np.array_equal(differs.any(axis=1), missed)
    cut, start = synth.demonstrated_suffix(out)
    for i in range(4):
        s = start[i]
        assert (s > np.argmax(executed[i] == 1)) if missed[i] else s == 0
        assert not differs[i, s:].any() and (s == 0 or differs[i, s - 1])
        assert cut.batch.length[i] == 80 - s
        np.testing.assert_array_equal(cut.batch.episodes.proprio[i, : 80 - s], out.batch.episodes.proprio[i, s:])
        np.testing.assert_array_equal(cut.batch.episodes.action[i, : 80 - s], out.batch.episodes.action[i, s:])
        np.testing.assert_array_equal(cut.trace["phase"][i, : 80 - s], labelled[i, s:])
    assert np.array_equal(cut.batch.episodes.time_ns[0], ep_lib.control_times_ns(80))
    with pytest.raises(ValueError, match="executed_differs"):
        synth.demonstrated_suffix(fx.wipe_run())
    with pytest.raises(ValueError, match="executor 'insert_usb' was made for another env"):
        synth.make_program(
            env,
            expert,
            2,
            80,
            "clean",
            record=False,
            executor=make_expert("insert_usb", make_env("insert_usb", tactile=False, cameras=False)),
        )
