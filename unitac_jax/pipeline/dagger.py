"""The dagger stage: on-policy data for the backbone (DAgger, Ross et al. 2011), in rounds after stage 1.

Round r:
1. roll out the current student (stage 1's params in round 0, round r-1's fine-tune after) in the MJX scene,
   vectorised, with the closed-loop evaluation's plan / act program (`evaluation.closed_loop.Student`) and the
   synth stage's clean / pushed profile mix. At every plan boundary (2 Hz) the expert rather than the student
   executes the next chunk with probability beta_r = beta0 * beta_decay**r (per chunk or per episode);
2. relabel: from every plan-boundary state the expert is restarted and run `label_steps` steps in the sim
   (`data.relabel.expert_continuation`), one episode per visited state whose chunks are all the expert's;
3. aggregate: the round's episodes are written as MCAP to `dagger/round_<r>/` with their round, source and beta
   in the metadata, and join the dataset every later stage loads (`StageContext.load_data`);
4. fine-tune with the stage-1 objective for `--dagger.steps` steps on everything (`checkpoints/dagger_r<r>`).

Resumable per round: `dagger/round_<r>.json` makes a round's data durable (a killed write is removed and the
round rolled out again, from the same key); `dagger/round_<r>.done.json` marks its fine-tune finished; an
interrupted fine-tune continues from its newest checkpoint. Every round's rollout and fine-tune depends only
on the config, the round index and the previous round's saved params, so a resumed run gives the data and
the params of an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax.data import episode as episode_lib
from unitac_jax.pipeline import records
from unitac_jax.pipeline.context import StageContext, model_param_target
from unitac_jax.pipeline.run import write_json
from unitac_jax.pipeline.task_setup import task_env, task_experts
from unitac_jax.training import steps as steps_lib
from unitac_jax.training.distributed import is_main_process
from unitac_jax.training.loop import LoopConfig, run_stage

ROUND_KEY = 0xDA66  # folded into the run's seed for the rollout keys of every round


def beta(cfg, r: int) -> float:
    """The probability that the expert controls a chunk (or an episode) in round r."""
    return float(cfg.dagger.beta0 * cfg.dagger.beta_decay**r)


def label_steps(cfg, mcfg) -> int:
    return cfg.dagger.label_steps or mcfg.backbone.action_horizon


def round_key(seed: int, r: int, task_index: int) -> jax.Array:
    return jax.random.fold_in(
        jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), ROUND_KEY), r), task_index
    )


def stage_name(r: int) -> str:
    """The training-loop stage (checkpoints/, metrics_*.jsonl) of round r's fine-tune."""
    return f"dagger_r{r}"


def profile_mix(cfg, episodes: int) -> tuple[tuple[str, ...], np.ndarray]:
    """(profiles, profile index [episodes]) in the synth stage's clean / pushed proportion."""
    from unitac_jax.data.synth import profile_assignment

    d = cfg.data
    total = d.episodes_per_task + d.recovery_episodes_per_task
    if not d.recovery_episodes_per_task or not total:
        return (records.CLEAN,), np.zeros((episodes,), np.int32)
    pushed = round(episodes * d.recovery_episodes_per_task / total)
    return (records.CLEAN, d.perturb_profile), profile_assignment(np.arange(episodes), episodes, pushed)


def make_dagger_rollout(
    env, expert, policy, instr_ids, instr_mask, num_episodes, profiles, steps, beta_unit, keep_states=False
):
    """A jitted fn (params, key, profile_index [E], beta) -> dict of one round's rollouts of `env`:
    "rows" Episode [E, chunks, steps] (the expert's continuation from every plan-boundary state), "by_expert"
    [E, chunks] (the expert executed that chunk), "start_step" [E, chunks], "success" / "ever_success" [E]
    (the task predicate of the executed episode) and, with `keep_states`, "states" (the plan-boundary env
    states, [chunks, E]: for tests that call the expert on them)."""
    from unitac_jax.data import relabel
    from unitac_jax.data.labels import make_labeler
    from unitac_jax.data.synth import reset_episode
    from unitac_jax.evaluation.closed_loop import make_student

    student = make_student(policy, instr_ids, instr_mask, num_episodes)
    spc = student.execute_steps  # the student replans as the evaluation does (`--model.execute_steps`)
    if steps < spc:
        raise ValueError(f"--dagger.label_steps={steps}: at least the {spc} control steps a chunk executes")
    labeler = make_labeler(env)
    profs = tuple(env.check_profile(p) for p in profiles)  # user profiles (--data.profiles) included
    n_chunks = math.ceil(env.cfg.episode_steps / spc)
    step_env = jax.vmap(env.step)

    def cat(a, b):
        return jax.tree.map(lambda x, y: jnp.concatenate([x, y]), a, b)

    def select(mask, a, b):  # per episode: a where mask else b, over a batched pytree
        return jax.tree.map(lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b)

    def run(params, key, profile_index, beta_now):
        k_reset, k_plan, k_beta = jax.random.split(key, 3)
        states = jax.vmap(lambda k, p: reset_episode(env, profs, k, None, p))(
            jax.random.split(k_reset, num_episodes), profile_index
        )
        u = jax.random.uniform(k_beta, (n_chunks, num_episodes))
        if beta_unit == "episode":
            u = jnp.broadcast_to(u[:1], u.shape)
        by_expert = u < beta_now

        def plan_step(carry, xs):
            states, history = carry
            k, expert_controls = xs
            chunk = student.plan(params, states, history, k)
            es, lcarry = relabel.restart(expert, labeler, states)

            # One scan and one batched env step [2E] for both branches: the student executing its chunk
            # (the first 15 steps) and the expert's continuation from the same states (`steps` steps), so
            # the program holds one MJX step, not two.
            def step(c, i):
                s_student, h, s_expert, es, lcarry, mid = c
                es, lcarry, row, a_expert = relabel.label_step(expert, labeler, s_expert, es, lcarry)
                _, a_student = student.act(params, s_student, chunk, jnp.minimum(i, spc - 1))
                both = step_env(cat(s_student, s_expert), jnp.concatenate([a_student, a_expert]).astype(jnp.float32))
                new_student = jax.tree.map(lambda x: x[:num_episodes], both)
                new_expert = jax.tree.map(lambda x: x[num_episodes:], both)
                running = i < spc
                s_student = jax.tree.map(lambda a, b: jnp.where(running, a, b), new_student, s_student)
                h = jnp.where(running, student.observe(h, new_student), h)
                mid = jax.tree.map(lambda a, b: jnp.where(i == spc - 1, a, b), new_expert, mid)
                return (s_student, h, new_expert, es, lcarry, mid), row

            (s_student, h_student, _, _, _, mid), rows = jax.lax.scan(
                step, (states, history, states, es, lcarry, states), jnp.arange(steps)
            )
            rows = relabel.time_rows(rows)
            h_expert = history
            for t in range(1, spc + 1):  # the student's tactile history sees the frames of the expert's chunk
                frame = rows.tactile[:, t] if t < spc else mid.obs["tactile"]
                h_expert = student.observe_frame(h_expert, frame)
            out = {"rows": rows, "by_expert": expert_controls, "start_step": states.step}
            if keep_states:
                out["states"] = states
            nxt = (select(expert_controls, mid, s_student), select(expert_controls, h_expert, h_student))
            return nxt, out

        (states, _), out = jax.lax.scan(
            plan_step, (states, student.initial_history(states)), (jax.random.split(k_plan, n_chunks), by_expert)
        )
        result = {
            "rows": jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out["rows"]),
            "by_expert": out["by_expert"].T,
            "start_step": out["start_step"].T,
            "success": states.success,
            "ever_success": states.ever_success,
        }
        if keep_states:
            result["states"] = out["states"]
        return result

    return jax.jit(run)


def _round_paths(ctx: StageContext, r: int) -> tuple[str, str, str]:
    return (
        ctx.run.path("dagger", f"round_{r}"),
        ctx.run.path("dagger", f"round_{r}.json"),
        ctx.run.path("dagger", f"round_{r}.done.json"),
    )


def rollout_round(ctx: StageContext, r: int, params, programs=None) -> tuple[episode_lib.EpisodeBatch, list, dict]:
    """Round r's on-policy episodes of every task: (EpisodeBatch on the host, their metas, per-task summary).
    `programs` (a dict the caller keeps across rounds) holds each task's rollout program: the params are its
    argument and the run's norm stats (its constants) are fixed once synthesised, so later rounds run the
    program the first one traced."""
    from unitac_jax.data.experts import make_expert
    from unitac_jax.evaluation.closed_loop import PolicyBundle
    from unitac_jax.policy.text import encode_texts
    from unitac_jax.sim import make_env

    cfg = ctx.cfg
    mcfg = ctx.model_config()
    n = cfg.dagger.episodes
    length = label_steps(cfg, mcfg)
    profiles, profile_index = profile_mix(cfg, n)
    ids, mask = encode_texts(ctx.load_tokenizer(), ctx.instructions(), mcfg.instruction_len, "instruction")
    policy = PolicyBundle(mcfg, params, ctx.load_norm(), cfg.eval.num_flow_steps, execute_steps=cfg.model.execute_steps)
    b = beta(cfg, r)
    programs = {} if programs is None else programs
    episodes, metas, summary = [], [], {}
    for ti, task in enumerate(ctx.tasks):
        if task not in programs:
            env = task_env(make_env, cfg.data, task)
            expert, _, _, _ = task_experts(cfg.data, task, env, make_expert)
            fn = make_dagger_rollout(env, expert, policy, ids[ti], mask[ti], n, profiles, length, cfg.dagger.beta_unit)
            programs[task] = (fn, env)
        fn, env = programs[task]
        out = jax.device_get(fn(params, round_key(cfg.seed, r, ti), jnp.asarray(profile_index), jnp.float32(b)))
        rows = out["rows"]
        n_chunks = out["by_expert"].shape[1]
        flat = jax.tree.map(lambda x: np.asarray(x).reshape((n * n_chunks,) + x.shape[2:]), rows)
        times = episode_lib.control_times_ns(length)
        flat = episode_lib.Episode(**{**vars(flat), "time_ns": np.broadcast_to(times, (n * n_chunks, length)).copy()})
        batch = episode_lib.EpisodeBatch(episodes=flat, length=np.full((n * n_chunks,), length, np.int32))
        episodes.extend(episode_lib.unstack_episodes(batch))
        success = np.asarray(out["success"], bool)
        by_expert = np.asarray(out["by_expert"], bool)
        student_only = ~by_expert.any(axis=1)
        for i in range(n):
            for k in range(n_chunks):
                metas.append(
                    episode_lib.EpisodeMeta(
                        task=task,
                        instruction=env.task.instruction,
                        seed=i,
                        success=bool(success[i]),
                        expert_success=bool(success[i]),
                        perturbation_profile=profiles[profile_index[i]],
                        obs_spec=env.obs_spec,
                        extra={
                            "source": "dagger",
                            "dagger_round": str(r),
                            "dagger_beta": repr(b),
                            "dagger_chunk": str(k),
                            "dagger_start_step": str(int(out["start_step"][i, k])),
                            "dagger_controller": "expert" if by_expert[i, k] else "student",
                            "dagger_expert_share": repr(float(by_expert[i].mean())),
                        },
                    )
                )
        summary[task] = {
            "episodes": n,
            "relabelled_states": int(n * n_chunks),
            "success": float(success.mean()),
            "ever_success": float(np.mean(out["ever_success"])),
            "expert_chunk_share": float(by_expert.mean()),
            # the student's own closed-loop success: the episodes the expert never took over
            "student_only_episodes": int(student_only.sum()),
            "student_only_success": float(success[student_only].mean()) if student_only.any() else None,
        }
        print(
            f"[dagger] round {r} {task}: {n} rollouts (beta {b:.3f}, expert chunks {100 * by_expert.mean():.0f}%), "
            f"success {100 * success.mean():.0f}%, {n * n_chunks} states relabelled"
        )
    return episode_lib.stack_episodes(episodes), metas, summary


def _fine_tune(ctx: StageContext, r: int, params) -> tuple[object, dict]:
    mcfg = ctx.model_config()
    cfg = ctx.cfg
    sc = cfg.stage1
    dc = cfg.dagger
    ds = ctx.dataset_on_device()
    tx = steps_lib.make_optimizer(sc.optim, dc.steps)

    def init():
        # copied: the step donates its state, which must not free the arrays ctx.params keeps
        p = jax.tree.map(jnp.copy, params)
        return ctx.place(steps_lib.init_state(p, tx, cfg.seed + 10 + r, ema=sc.optim.ema_decay > 0))

    step_fn = steps_lib.make_stage1_step(
        mcfg,
        tx,
        sc.batch_size,
        sc.optim.ema_decay,
        mesh=ctx.mesh(),
        donate=True,
        early=steps_lib.stage_early_draws(sc, ds),
    )
    from unitac_jax.pipeline.train_stages import inference_params

    loop = LoopConfig(
        steps=dc.steps, log_every=dc.log_every, checkpoint_every=dc.checkpoint_every, progress=cfg.progress
    )
    norm, cfgd = ctx.assets()
    name = stage_name(r)
    state, step = run_stage(name, ctx.run.dir, loop, init, step_fn, ds, inference_params, norm, cfgd, resume=ctx.resume)
    from unitac_jax.training.metrics import read_jsonl

    logged = read_jsonl(ctx.run.path(f"metrics_{name}.jsonl"))
    losses = [float(row["loss"]) for row in logged if "loss" in row]
    return inference_params(state), {"steps": int(step), "final_loss": losses[-1] if losses else None}


def run_dagger(ctx: StageContext) -> dict:
    cfg = ctx.cfg
    dc = cfg.dagger
    mcfg = ctx.model_config()
    target = model_param_target(mcfg)
    os.makedirs(ctx.run.path("dagger"), exist_ok=True)
    params = ctx.stage_params("stage1", target)
    rounds = []
    programs: dict = {}  # each task's rollout program, built in the first round rolled out here
    for r in range(dc.rounds):
        data_dir, record_path, done_path = _round_paths(ctx, r)
        if os.path.exists(done_path):
            with open(done_path) as f:
                rounds.append(json.load(f))
            params = ctx.stage_params(stage_name(r), target)
            print(f"[dagger] round {r}: done earlier ({done_path})")
            continue
        if os.path.exists(record_path):
            with open(record_path) as f:
                rollout_summary = json.load(f)["summary"]
            print(f"[dagger] round {r}: episodes from the interrupted run ({data_dir})")
        else:
            if os.path.isdir(data_dir) and is_main_process():  # a killed write: roll the round out again
                shutil.rmtree(data_dir)
            batch, metas, rollout_summary = rollout_round(ctx, r, params, programs)
            if is_main_process():
                from unitac_jax.data.mcap import write_episodes

                write_episodes(data_dir, batch, metas)
                record = {
                    "summary": rollout_summary,
                    "metas": [m.to_strings(int(n)) for m, n in zip(metas, np.asarray(batch.length))],
                }
                write_json(record_path, record)
        ctx.data = ctx.device_data = None  # the next load holds this round's episodes too
        params, tune = _fine_tune(ctx, r, params)
        ctx.params[stage_name(r)] = params
        summary = {"round": r, "beta": beta(cfg, r), "rollouts": rollout_summary, "fine_tune": tune}
        write_json(done_path, summary)
        rounds.append(summary)
    ctx.params["dagger"] = params
    plot = ctx.run.path("dagger_rounds.png")
    if is_main_process() and rounds:
        from unitac_jax.evaluation.plots import plot_rounds

        plot_rounds(rounds, [_round_losses(ctx, s["round"]) for s in rounds], plot)
    return {
        "rounds": rounds,
        "backbone": stage_name(dc.rounds - 1),
        "episodes": int(len(ctx.load_data()[3])),
        "plot": plot if rounds else None,
    }


def _round_losses(ctx: StageContext, r: int) -> list[tuple[int, float]]:
    from unitac_jax.training.metrics import read_jsonl

    path = ctx.run.path(f"metrics_{stage_name(r)}.jsonl")
    if not os.path.exists(path):
        return []
    return [(int(row["step"]), float(row["loss"])) for row in read_jsonl(path) if "loss" in row]
