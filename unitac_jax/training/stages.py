"""The pipeline's stages. Each `run_<stage>(ctx)` returns a JSON-able summary; outputs go to the run dir,
and a later stage that finds its input missing in memory (a resumed run) loads it from there."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax import config as config_lib
from unitac_jax import schema
from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import NormStats, compute_norm_stats
from unitac_jax.training import batches as batches_lib
from unitac_jax.training import steps as steps_lib
from unitac_jax.training.config import TrainConfig
from unitac_jax.training.distributed import is_main_process
from unitac_jax.training.loop import LoopConfig, run_stage
from unitac_jax.training.pipeline import write_json

CLEAN = "clean"


@dataclasses.dataclass
class StageContext:
    run: Any
    cfg: TrainConfig
    resume: bool
    data: Any = None  # (EpisodeBatch host, task index [N], clean [N], metas)
    norm: NormStats | None = None
    tokenizer: Any = None
    device_data: Any = None
    params: dict = dataclasses.field(default_factory=dict)  # "vmae", "stage1", "stage2"
    _model_cfg: Any = None

    # ---- data ------------------------------------------------------------------------------------------
    @property
    def tasks(self) -> tuple[str, ...]:
        return self.cfg.data.tasks

    def instructions(self) -> list[str]:
        from unitac_jax.sim.tasks import REGISTRY

        return [REGISTRY[t].instruction for t in self.tasks]

    def load_data(self):
        if self.data is not None:
            return self.data
        from unitac_jax.data.mcap import Dataset

        d = self.cfg.data
        if d.source == "synth" and all(os.path.exists(_task_record_path(self, t)) for t in self.tasks):
            return self._load_synth_records()
        directory = d.mcap_dir if d.source == "mcap" else self.run.path("data")
        if not os.path.isdir(directory):
            raise FileNotFoundError(
                f"no dataset at {directory}: run the 'synth' stage first, or pass --data.source=mcap "
                "--data.mcap_dir=DIR with a dataset written by python -m unitac_jax.synth"
            )
        t0 = time.perf_counter()
        ds = Dataset(directory)
        episodes, metas = [], []
        for ep, meta in ds.iter_episodes():
            if meta.task not in self.tasks:
                continue
            episodes.append(ep)
            metas.append(meta)
        if not episodes:
            raise ValueError(f"{directory}: no episodes of tasks {self.tasks}; choose --data.tasks from the "
                             f"tasks recorded there (python -m unitac_jax.data.inspect {directory})")
        batch = episode_lib.stack_episodes(episodes)
        wall = time.perf_counter() - t0
        steps = int(np.sum(batch.length))
        # The whole dataset then lives on the device and batches are gathered there, so this read is the
        # only host-side data cost of a run: training steps never wait on a loader.
        print(f"[data] read {len(episodes)} episodes ({steps} steps) from {directory} in {wall:.1f}s "
              f"({steps / max(wall, 1e-9):.0f} steps/s)")
        task_index = np.array([self.tasks.index(m.task) for m in metas], np.int32)
        clean = np.array([m.perturbation_profile == CLEAN for m in metas], bool)
        self.data = (batch, task_index, clean, metas)
        return self.data

    def _load_synth_records(self):
        t0 = time.perf_counter()
        batches, task_index, metas = [], [], []
        for ti, task in enumerate(self.tasks):
            with open(_task_record_path(self, task)) as f:
                record = json.load(f)
            batch, task_metas = _load_recorded_task(self, task, record)
            batches.append(batch)
            task_index.append(np.full(len(task_metas), ti, np.int32))
            metas.extend(task_metas)
        self.data = _assemble(batches, task_index, metas)
        print(f"[data] read {len(metas)} synthesised episodes ({int(np.sum(self.data[0].length))} steps) of "
              f"{len(self.tasks)} task(s) in {time.perf_counter() - t0:.1f}s")
        return self.data

    def load_norm(self) -> NormStats:
        if self.norm is None:
            path = self.run.path("norm_stats.json")
            if os.path.exists(path):
                self.norm = NormStats.load(path)
            else:
                batch = self.load_data()[0]
                self.norm = compute_norm_stats([batch], action_horizon=self.model_config().backbone.action_horizon)
                if is_main_process():
                    self.norm.save(path)
        return self.norm

    def load_tokenizer(self):
        if self.tokenizer is None:
            from unitac_jax.models.tokenizer import SimTokenizer

            path = self.run.path("tokenizer.json")
            if os.path.exists(path):
                self.tokenizer = SimTokenizer.load(path)
            else:
                self.tokenizer = batches_lib.build_tokenizer(self.instructions())
                if is_main_process():
                    self.tokenizer.save(path)
        return self.tokenizer

    # ---- model -----------------------------------------------------------------------------------------
    def model_config(self):
        if self._model_cfg is None:
            from unitac_jax.training.model_setup import model_config_for

            self._model_cfg = model_config_for(self.cfg, self.load_tokenizer(), self.instructions())
        return self._model_cfg

    def dataset_on_device(self):
        if self.device_data is None:
            batch, task_index, clean, metas = self.load_data()
            mcfg = self.model_config()
            self.device_data = self._replicated(batches_lib.build_device_dataset(
                batch, task_index, clean, self.instructions(), self.load_norm(), self.load_tokenizer(),
                instruction_len=mcfg.instruction_len, tcot_len=mcfg.tcot_len, seed=self.cfg.seed,
                action_space=mcfg.action_space, action_horizon=mcfg.backbone.action_horizon,
                retried=retried_episodes(metas),
            ))
        return self.device_data

    def _replicated(self, ds):
        mesh = self.mesh()
        if mesh is None:
            return ds
        from unitac_jax.training.mesh import replicate

        return replicate(ds, mesh)

    def stage_params(self, stage: str, target: Any) -> Any:
        """Final inference params of an earlier stage (memory, else its newest checkpoint)."""
        if stage in self.params:
            return self.params[stage]
        from unitac_jax.training.checkpoint import Checkpointer

        directory = self.run.path("checkpoints", stage)
        if not os.path.isdir(directory):
            raise FileNotFoundError(f"stage {stage!r} has no checkpoints in {directory}: run it first (--stages)")
        self.params[stage] = Checkpointer(directory).restore_params(target)
        return self.params[stage]

    def mesh(self):
        """A (data, fsdp) mesh when several devices are present; None on one device (no sharding overhead)."""
        if jax.device_count() == 1:
            return None
        from unitac_jax.training.mesh import make_mesh

        return make_mesh(self.cfg.mesh.fsdp)

    def place(self, state):
        mesh = self.mesh()
        if mesh is None:
            return state
        from unitac_jax.training.mesh import place_train_state

        return place_train_state(state, mesh)

    def loop_config(self, sc) -> LoopConfig:
        return LoopConfig(steps=sc.steps, log_every=sc.log_every, checkpoint_every=sc.checkpoint_every,
                          progress=self.cfg.progress)

    def assets(self) -> tuple[dict, dict]:
        """(norm stats, config) saved beside every checkpoint: the model config travels with its params so
        an inference-only load (export, evaluation elsewhere) needs nothing else."""
        cfg = {"train": config_lib.to_dict(self.cfg), "model": config_lib.to_dict(self.model_config()),
               "instructions": dict(zip(self.tasks, self.instructions())),
               "tokenizer": json.loads(self.load_tokenizer().to_json())}
        return self.load_norm().to_dict(), cfg


# ---- synthesis ---------------------------------------------------------------------------------------------
def _env_overrides(cfg: TrainConfig, task: str | None = None) -> dict:
    """make_env overrides from the data config; with `task`, also that task's `--data.task_params`."""
    d = cfg.data
    out = {"camera.height": d.image_hw[0], "camera.width": d.image_hw[1], "gel.height": d.tactile_hw[0],
           "gel.width": d.tactile_hw[1]}
    if d.episode_steps:
        out["episode_steps"] = d.episode_steps
    if task is not None:
        out.update({f"task.{field}": value for field, value in _task_params(cfg, task).items()})
    return out


def _task_params(cfg: TrainConfig, task: str) -> dict:
    """`task`'s `--data.task_params` as {field: value}."""
    return dict(cfg.data.task_params.get(task, {}))


def _task_env(make_env, cfg: TrainConfig, task: str, **kw):
    """The env of `task` as this run's synthesis and evaluation build it; a bad `--data.task_params` field
    is named with the option it came from."""
    from unitac_jax.config import ConfigError

    try:
        return make_env(task, **_env_overrides(cfg, task), **kw)
    except ConfigError as e:
        if cfg.data.task_params and "has no field" in str(e):
            raise ConfigError(f"--data.task_params: {e} (the fields are those of the task's dataclass in "
                              "unitac_jax/sim/tasks/)") from None
        raise


def _exploration(cfg: TrainConfig):
    from unitac_jax.data.exploration import ExplorationNoise

    d = cfg.data
    try:
        return ExplorationNoise(std_rad=d.exploration_std_rad, tau_steps=d.exploration_tau_steps,
                                steps=d.exploration_steps)
    except ValueError as e:
        raise ValueError(f"--data.exploration_*: {e}") from None


def _synth_program(env, expert, num_episodes: int, profiles, exploration, executor=None):
    """The synthesis program, its episodes sharded over every device when there are several (same
    episodes as the one-device program: each is seeded by its index)."""
    from unitac_jax.data.synth import make_program

    n_dev = jax.device_count()
    if n_dev > 1:
        if num_episodes % n_dev == 0:
            from unitac_jax.data.sharded_synth import make_sharded_program

            return make_sharded_program(env, expert, num_episodes, profile=profiles, exploration=exploration,
                                        executor=executor)
        print(f"[synth] {num_episodes} episodes do not split over {n_dev} devices: synthesising on one device "
              f"(use a multiple of {n_dev} episodes per task to shard)")
    return make_program(env, expert, num_episodes, profile=profiles, exploration=exploration, executor=executor)


# A task's synthesised episodes are durable once its record `synth/<task>.json` exists: in the MCAP dataset
# (data/, listed in its index.json) when --data.write_mcap, else in `synth/<task>.npz`. An interrupted synth
# stage resumes at the first task without a record; files a killed MCAP write left behind are removed.
def _task_record_path(ctx: StageContext, task: str) -> str:
    return ctx.run.path("synth", f"{task}.json")


def _save_task_npz(path: str, batch: episode_lib.EpisodeBatch) -> None:
    flat = episode_lib.to_flat(batch.episodes)
    with open(path + ".tmp", "wb") as f:
        np.savez(f, __length__=np.asarray(batch.length), **{f"f:{k}": np.asarray(v) for k, v in flat.items()})
    os.replace(path + ".tmp", path)


def _load_task_npz(path: str) -> episode_lib.EpisodeBatch:
    try:
        with np.load(path) as z:
            fields = {k[2:]: z[k] for k in z.files if k.startswith("f:")}
            length = z["__length__"]
    except (OSError, ValueError, KeyError) as e:
        raise RuntimeError(f"{path}: cannot read the synthesised episodes ({e}); delete it and its .json record "
                           "beside it, then rerun with --resume to synthesise that task again") from None
    return episode_lib.EpisodeBatch(episodes=episode_lib.from_flat(fields), length=length)


def retried_episodes(metas) -> np.ndarray:
    """bool [N]: the episodes kept from after an executor's deviation (their metadata's
    demonstrated_from_step > 0, written by the synth stage and carried through MCAP), whose first rows are
    the expert's retry. An MCAP dataset recorded elsewhere has no such key: none retried."""
    return np.array([int(m.extra.get("demonstrated_from_step", "0")) > 0 for m in metas], bool)


def _assemble(batches, task_index, metas):
    """ctx.data from per-task (EpisodeBatch, task index [n], metas): one padded batch of every episode."""
    batch = episode_lib.stack_episodes([e for b in batches for e in episode_lib.unstack_episodes(b)])
    clean = np.array([m.perturbation_profile == CLEAN for m in metas], bool)
    return batch, np.concatenate(task_index), clean, metas


def _load_recorded_task(ctx: StageContext, task: str, record: dict):
    """(EpisodeBatch, metas) of a task synthesised by an earlier, interrupted run of the stage."""
    metas = [episode_lib.EpisodeMeta.from_strings(m, where=f"{_task_record_path(ctx, task)}") for m in record["metas"]]
    if record["store"] == "npz":
        return _load_task_npz(ctx.run.path("synth", f"{task}.npz")), metas
    from unitac_jax.data.mcap import Dataset

    ds = Dataset(ctx.run.path("data"))
    eps = [ds.read(i)[0] for i in ds.select(lambda e: e.task == task)]
    if len(eps) != len(metas):
        raise RuntimeError(f"{ctx.run.path('data')}: {len(eps)} episodes of {task} in the dataset, its record "
                           f"{_task_record_path(ctx, task)} says {len(metas)}; delete the record to synthesise "
                           "the task again")
    return episode_lib.stack_episodes(eps), metas


def run_synth(ctx: StageContext) -> dict:
    cfg = ctx.cfg
    d = cfg.data
    if d.source == "mcap":
        batch, task_index, clean, _ = ctx.load_data()
        ctx.load_norm()
        return {"source": d.mcap_dir, "episodes": int(len(task_index)), "steps": int(np.sum(batch.length))}
    from unitac_jax.data.experts import make_expert
    from unitac_jax.data.mcap import write_episodes
    from unitac_jax.data.synth import to_host
    from unitac_jax.sim import make_env

    out_dir = ctx.run.path("data")
    os.makedirs(ctx.run.path("synth"), exist_ok=True)
    records = {}
    for task in ctx.tasks:
        path = _task_record_path(ctx, task)
        if os.path.exists(path) and ctx.resume:
            with open(path) as f:
                records[task] = json.load(f)
        elif os.path.exists(path) and is_main_process():  # a fresh run does not inherit another's episodes
            os.remove(path)
    if d.write_mcap and is_main_process():
        from unitac_jax.data.mcap import prune_to_tasks

        removed = prune_to_tasks(out_dir, {t for t, r in records.items() if r["store"] == "mcap"})
        if removed:
            print(f"[synth] removed {removed} episode file(s) of an interrupted write from {out_dir}")
    all_batches, all_task, all_metas = [], [], []
    summary = {"tasks": {}}
    for ti, task in enumerate(ctx.tasks):
        if task in records:
            kept, kept_metas = _load_recorded_task(ctx, task, records[task])
            summary["tasks"][task] = dict(records[task]["summary"], resumed=True)
            print(f"[synth] {task}: {len(kept_metas)} episodes from the interrupted run ({records[task]['store']})")
        else:
            kept, kept_metas, summary["tasks"][task] = _synthesise_task(ctx, ti, task, make_env, make_expert, to_host)
            store = "mcap" if d.write_mcap else "npz"
            if is_main_process():
                if d.write_mcap:
                    write_episodes(out_dir, kept, kept_metas)
                else:
                    _save_task_npz(ctx.run.path("synth", f"{task}.npz"), kept)
                record = {"store": store, "summary": summary["tasks"][task],
                          "metas": [m.to_strings(int(n)) for m, n in zip(kept_metas, np.asarray(kept.length))]}
                write_json(_task_record_path(ctx, task), record)
        all_batches.append(kept)
        all_task.append(np.full(len(kept_metas), ti, np.int32))
        all_metas.extend(kept_metas)
    ctx.data = _assemble(all_batches, all_task, all_metas)
    batch = ctx.data[0]
    ctx.norm = compute_norm_stats([batch], action_horizon=ctx.model_config().backbone.action_horizon)
    if is_main_process():
        ctx.norm.save(ctx.run.path("norm_stats.json"))
    summary["episodes"] = int(len(all_metas))
    summary["steps"] = int(np.sum(batch.length))
    summary["hours"] = summary["steps"] / schema.CONTROL_HZ / 3600
    return summary


def task_field_overrides(entries, tasks, option: str = "--task-params",
                         example: str = "insert_usb.max_turn=0.03") -> dict[str, dict[str, float]]:
    """A script option's entries "task.field=value" → {task: {field: value}} (numbers only; the training
    config's --data.task_params / expert_params / executor_params are mappings, config.FieldsByName)."""
    out: dict[str, dict[str, float]] = {}
    for entry in entries:
        head, sep, value = entry.partition("=")
        task, dot, field = head.partition(".")
        if not sep or not dot or not field:
            raise ValueError(f"{option}: {entry!r} is not task.field=value (e.g. {example})")
        if task not in tasks:
            raise ValueError(f"{option}: {entry!r} names task {task!r}, which is not in --data.tasks {list(tasks)}")
        try:
            # A tuple field takes its numbers joined by ":" (the CLI splits the option itself on ",").
            numbers = tuple(_number(v) for v in value.split(":"))
        except ValueError:
            raise ValueError(f"{option}: {entry!r}: the value must be a number, or numbers joined by ':' for "
                             "a tuple field (e.g. insert_usb.socket_xy_range=0.004:0.004)") from None
        out.setdefault(task, {})[field] = numbers[0] if len(numbers) == 1 else numbers
    return out


def single_task_fields(task: str, spec: str, option: str = "--task-params") -> dict[str, float]:
    """A script option's "field=value,…" for the one `task` it runs (`--data.task_params` without the task
    prefix) → {field: value}, checked as `task_field_overrides` checks them; `make_env(task,
    **{f"task.{field}": value})` takes them."""
    entries = [f"{task}.{e}" for e in spec.split(",") if e]
    return task_field_overrides(entries, (task,), option, example="socket_yaw_range=0").get(task, {})


def _number(text: str) -> float | int:
    number = float(text)
    return int(number) if number.is_integer() and "." not in text and "e" not in text.lower() else number


EXECUTOR_KEEP = ("demonstrated", "all")


def task_experts(cfg: TrainConfig, tasks, task: str, env, make_expert):
    """(labelling expert, its --data.expert_params, executing expert or None, its --data.executor_params)
    for one task's synthesis; a bad field is named with the option it came from."""
    d = cfg.data
    params = dict(d.expert_params.get(task, {}))
    try:
        expert = make_expert(task, env, **params)
    except ValueError as e:  # an unknown field of the task's parameter dataclass (the message lists them)
        raise ValueError(f"--data.expert_params for {task}: {e}") from None
    executor_params = dict(d.executor_params.get(task, {}))
    executor = None
    if d.executor_keep not in EXECUTOR_KEEP:
        raise ValueError(f"--data.executor_keep={d.executor_keep!r}: expected one of {list(EXECUTOR_KEEP)}")
    if executor_params:
        try:
            executor = make_expert(task, env, **{**params, **executor_params})
        except ValueError as e:
            raise ValueError(f"--data.executor_params for {task}: {e}") from None
    return expert, params, executor, executor_params


def _synthesise_task(ctx: StageContext, ti: int, task: str, make_env, make_expert, to_host):
    """Run the expert program for one task: (kept EpisodeBatch, their metas, the task's summary)."""
    cfg = ctx.cfg
    d = cfg.data
    env = _task_env(make_env, cfg, task)
    expert, params, executor, executor_params = task_experts(cfg, ctx.tasks, task, env, make_expert)
    n_clean, n_rec = d.episodes_per_task, d.recovery_episodes_per_task
    profiles = (CLEAN, d.perturb_profile) if n_rec else (CLEAN,)
    exploration = _exploration(cfg)
    program = _synth_program(env, expert, n_clean + n_rec, profiles, exploration, executor)
    profile_index = np.array([0] * n_clean + [1] * n_rec, np.int32)
    t0 = time.perf_counter()
    out = program(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), ti), 0, profile_index)
    if jax.process_count() > 1:  # every host keeps the whole (small) demonstration set
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    out = to_host(out)
    wall = time.perf_counter() - t0
    success = np.asarray(out.success)
    demonstrated_from = None
    if executor is not None and d.executor_keep == "demonstrated":
        from unitac_jax.data.synth import demonstrated_suffix

        out, demonstrated_from = demonstrated_suffix(out)
    metas = [
        episode_lib.EpisodeMeta(
            task=task, instruction=env.task.instruction, seed=int(out.episode_index[i]),
            success=bool(success[i]), expert_success=bool(success[i]),
            perturbation_profile=profiles[profile_index[i]], obs_spec=env.obs_spec,
            extra={**({"exploration": exploration.describe()} if exploration.enabled else {}),
                   **({"executor_params": ",".join(f"{k}={v}" for k, v in executor_params.items())}
                      if executor_params else {}),
                   **({"demonstrated_from_step": str(int(demonstrated_from[i]))}
                      if demonstrated_from is not None else {})},
        )
        for i in range(n_clean + n_rec)
    ]
    # Failed expert episodes are not demonstrations: keep only the successful ones.
    # An executor's episode that deviated up to its last row demonstrates nothing (length 0).
    usable = np.asarray(out.batch.length) > 0
    keep = np.nonzero(usable if d.keep_failed_episodes else success & usable)[0]
    if len(keep) == 0:
        raise RuntimeError(f"{task}: the scripted expert failed every episode of {program.steps} steps; no "
                           "demonstrations to train on (a longer --data.episode_steps, or "
                           "--data.keep_failed_episodes=true for a smoke test)")
    kept = episode_lib.EpisodeBatch(
        episodes=jax.tree.map(lambda a: a[keep], out.batch.episodes), length=out.batch.length[keep]
    )
    task_summary = {
        "episodes": int(n_clean + n_rec), "kept": int(len(keep)), "wall_s": wall,
        "expert_success_clean": float(success[:n_clean].mean()) if n_clean else None,
        "expert_success_perturbed": float(success[n_clean:].mean()) if n_rec else None,
        "exploration": exploration.describe(),
        "expert_params": params,
        "executor_params": executor_params,
        "executor_keep": d.executor_keep if executor is not None else None,
        "demonstrated_from_step": ({"median": float(np.median(demonstrated_from)),
                                    "share_cut": float(np.mean(demonstrated_from > 0))}
                                   if demonstrated_from is not None else None),
        "task_params": _task_params(cfg, task),
    }
    print(f"[synth] {task}: {n_clean + n_rec} episodes x {program.steps} steps in {wall:.1f}s; expert success "
          f"clean {task_summary['expert_success_clean']}, perturbed {task_summary['expert_success_perturbed']}"
          + (f"; exploration noise {exploration.describe()}" if exploration.enabled else "")
          + (f"; executing expert {executor_params} (labels: the unchanged expert's)" if executor_params else ""))
    return kept, [metas[i] for i in keep], task_summary


# ---- VMAE pretraining --------------------------------------------------------------------------------------
def run_vmae(ctx: StageContext) -> dict:
    from unitac_jax.models.vmae import TactileVMAE

    mcfg = ctx.model_config()
    if not mcfg.uses_tactile:
        return {"skipped": f"variant {ctx.cfg.model.variant!r} reads no tactile input"}
    sc = ctx.cfg.vmae
    if steps_lib.early_draws(sc.early_steps, sc.early_weight):
        raise ValueError("--vmae.early_steps / --vmae.early_weight: the VMAE stage draws tactile frames uniformly; "
                         "early-step weighting is a stage1 / stage2 setting (--stage1.early_steps=...)")
    vcfg = mcfg.vmae
    ds = ctx.dataset_on_device()
    tx = steps_lib.make_optimizer(sc.optim, sc.steps)
    model = TactileVMAE(vcfg)

    def init():
        fields = ds.tactile[:1, 0]
        params = jax.jit(model.init)(jax.random.PRNGKey(ctx.cfg.seed), fields, jax.random.PRNGKey(1))
        return ctx.place(steps_lib.init_state(params, tx, ctx.cfg.seed + 1, ema=sc.optim.ema_decay > 0))

    step_fn = steps_lib.make_vmae_step(vcfg, tx, sc.batch_size, sc.optim.ema_decay, mesh=ctx.mesh())
    norm, cfgd = ctx.assets()
    state, step = run_stage("vmae", ctx.run.dir, ctx.loop_config(sc), init, step_fn, ds,
                            _inference_params, norm, cfgd, resume=ctx.resume)
    ctx.params["vmae"] = _inference_params(state)
    return {"steps": int(step)}


def _inference_params(state: steps_lib.TrainState):
    return state.ema_params if state.ema_params is not None else state.params


# ---- stage 1 -----------------------------------------------------------------------------------------------
def _init_model_params(ctx: StageContext, mcfg, seed: int):
    from unitac_jax.models.unitac import init_params, load_pretrained_vmae
    from unitac_jax.models.vmae import TactileVMAE

    params = init_params(mcfg, jax.random.PRNGKey(seed))
    pretrained = "vmae" in ctx.params or os.path.isdir(ctx.run.path("checkpoints", "vmae"))
    if mcfg.uses_tactile and pretrained:
        target = jax.eval_shape(
            lambda: TactileVMAE(mcfg.vmae).init(jax.random.PRNGKey(0), jnp.zeros((1, 2, *mcfg.vmae.image_hw, 3)),
                                                jax.random.PRNGKey(1))
        )
        vmae = ctx.stage_params("vmae", jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), target))
        # copied: stage 1's step donates its state, which must not free the arrays ctx.params keeps
        params = load_pretrained_vmae(params, jax.tree.map(jnp.copy, vmae))
    return params


def run_stage1(ctx: StageContext) -> dict:
    mcfg = ctx.model_config()
    sc = ctx.cfg.stage1
    ds = ctx.dataset_on_device()
    tx = steps_lib.make_optimizer(sc.optim, sc.steps)

    def init():
        params = _init_model_params(ctx, mcfg, ctx.cfg.seed + 2)
        return ctx.place(steps_lib.init_state(params, tx, ctx.cfg.seed + 3, ema=sc.optim.ema_decay > 0))

    step_fn = steps_lib.make_stage1_step(mcfg, tx, sc.batch_size, sc.optim.ema_decay, mesh=ctx.mesh(), donate=True,
                                         early=steps_lib.stage_early_draws(sc, ds))
    norm, cfgd = ctx.assets()
    state, step = run_stage("stage1", ctx.run.dir, ctx.loop_config(sc), init, step_fn, ds,
                            _inference_params, norm, cfgd, resume=ctx.resume)
    ctx.params["stage1"] = _inference_params(state)
    return {"steps": int(step)}


# ---- stage 2 -----------------------------------------------------------------------------------------------
def _model_param_target(mcfg):
    from unitac_jax.models.unitac import abstract_params

    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), abstract_params(mcfg))


def run_stage2(ctx: StageContext) -> dict:
    mcfg = ctx.model_config()
    if not mcfg.has_stage2:
        return {"skipped": f"variant {ctx.cfg.model.variant!r} has no stage-2 refiner"}
    sc = ctx.cfg.stage2
    ds = ctx.dataset_on_device()
    if not bool(jnp.any(~ds.clean)):
        print("[stage2] warning: no disturbance-recovery episodes in the dataset; training on clean data only")

    params0 = ctx.stage_params("stage1", _model_param_target(mcfg))
    tx = steps_lib.make_optimizer(sc.optim, sc.steps, trainable_mask=steps_lib.stage2_trainable_mask(params0))

    def init():
        return ctx.place(steps_lib.init_state(params0, tx, ctx.cfg.seed + 4, ema=sc.optim.ema_decay > 0))
    step_fn = steps_lib.make_stage2_step(mcfg, tx, sc.batch_size, ctx.cfg.clean_fraction, sc.optim.ema_decay,
                                         mesh=ctx.mesh(), early=steps_lib.stage_early_draws(sc, ds))
    norm, cfgd = ctx.assets()
    state, step = run_stage("stage2", ctx.run.dir, ctx.loop_config(sc), init, step_fn, ds,
                            _inference_params, norm, cfgd, resume=ctx.resume)
    ctx.params["stage2"] = _inference_params(state)
    return {"steps": int(step)}


# ---- evaluation --------------------------------------------------------------------------------------------
def final_params(ctx: StageContext, mcfg):
    stage = "stage2" if mcfg.has_stage2 and (
        "stage2" in ctx.params or os.path.isdir(ctx.run.path("checkpoints", "stage2"))) else "stage1"
    return stage, ctx.stage_params(stage, _model_param_target(mcfg))


def eval_marker(cfg, run_dir: str) -> str:
    """The stages/ marker and results folder of an evaluation, so that evaluating another checkpoint or another
    flow step count of a finished run neither skips nor overwrites the earlier results:
    - "eval" for the final checkpoint, "eval_<stage>" for an explicit eval.stage;
    - with "_flow<n>" appended when that folder already holds an evaluation made with another
      eval.num_flow_steps (each marker records its count; markers from before that count as the default 10).
    So a run's own evaluation is always eval/, whatever its step count."""
    from unitac_jax.training.config import EvalConfig

    name = "eval" if cfg.eval.stage == "final" else f"eval_{cfg.eval.stage}"
    n = cfg.eval.num_flow_steps
    marker = os.path.join(run_dir, "stages", f"{name}.json")
    if os.path.exists(marker):
        with open(marker) as f:
            recorded = json.load(f).get("num_flow_steps", EvalConfig.num_flow_steps)
        if recorded != n:
            name += f"_flow{n}"
    return name


def eval_params(ctx: StageContext, mcfg):
    """(stage, params) of the checkpoint `cfg.eval.stage` names; refuses a stage this run cannot have."""
    want = ctx.cfg.eval.stage
    if want == "final":
        return final_params(ctx, mcfg)
    if want == "stage2" and not mcfg.has_stage2:
        raise config_lib.ConfigError(f"eval.stage=stage2: variant {ctx.cfg.model.variant!r} has no controller, "
                                     "so no stage 2; evaluate stage1 (or final)")
    if want not in ctx.params and not os.path.isdir(ctx.run.path("checkpoints", want)):
        raise FileNotFoundError(f"eval.stage={want}: no {want} checkpoints in {ctx.run.path('checkpoints', want)}; "
                                f"run --stages={want} first")
    return want, ctx.stage_params(want, _model_param_target(mcfg))


def run_eval(ctx: StageContext) -> dict:
    from unitac_jax.evaluation.closed_loop import PolicyBundle, evaluate, success_table, write_results
    from unitac_jax.sim import make_env

    mcfg = ctx.model_config()
    stage, params = eval_params(ctx, mcfg)
    out_dir = eval_marker(ctx.cfg, ctx.run.dir)
    tok = ctx.load_tokenizer()
    ids, mask = batches_lib.encode_texts(tok, ctx.instructions(), mcfg.instruction_len, "instruction")
    instructions = {t: (ids[i], mask[i]) for i, t in enumerate(ctx.tasks)}
    policy = PolicyBundle(mcfg, params, ctx.load_norm(), ctx.cfg.eval.num_flow_steps)
    rows = evaluate(lambda task, **kw: _task_env(make_env, ctx.cfg, task, **kw), ctx.tasks, ctx.cfg.eval.conditions, policy,
                    instructions, ctx.cfg.eval.episodes_per_task, ctx.cfg.eval.seed,
                    label=f"{ctx.cfg.model.variant}/{stage}", trace_episodes=ctx.cfg.eval.trace_episodes,
                    trace_dir=ctx.run.path(out_dir) if is_main_process() else None)
    jpath, mpath = ctx.run.path(out_dir, "eval.json"), ctx.run.path(out_dir, "eval.md")
    if is_main_process():
        write_results(rows, ctx.run.path(out_dir))
    plot = ctx.run.path(out_dir, "eval.png")
    print("\n" + success_table(rows) + "\n" + (f"\n[eval] plot: {plot}\n" if rows else ""))
    return {"results": jpath, "table": mpath, "plot": plot if rows else None, "rows": rows,
            "num_flow_steps": ctx.cfg.eval.num_flow_steps}


# ---- export ------------------------------------------------------------------------------------------------
def run_export(ctx: StageContext) -> dict:
    """The final stage's newest checkpoint -> a runtime artefact in <run>/export (jax.export, params beside).

    Only process 0 writes it. On a machine without a GPU the cuda lowering is still attempted (jax.export
    lowers for platforms it does not run on); a platform that fails to lower is recorded in the manifest.
    """
    import shutil

    from unitac_jax.export.exporter import export_from_checkpoint

    mcfg = ctx.model_config()
    stage, _ = final_params(ctx, mcfg)
    ckpt = ctx.run.path("checkpoints", stage)
    if not os.path.isdir(ckpt):
        raise FileNotFoundError(f"export: no {stage} checkpoints in {ckpt}; run --stages={stage} first")
    out = ctx.run.path("export")
    if not is_main_process():
        return {"artifact": out, "written_by": 0}
    if os.path.isdir(out):  # a re-run (e.g. --resume after an interrupted export) replaces a partial artefact
        shutil.rmtree(out)
    manifest = export_from_checkpoint(ckpt, out)
    functions = {name: sorted(fn["variants"]) for name, fn in manifest["functions"].items()}
    print(f"[export] {stage} checkpoint -> {out} ({', '.join(manifest['jax_export']['platforms'])}); "
          f"run it with unitac_jax.runtime (docs/RUNTIME.md)")
    return {"artifact": out, "stage": stage, "functions": functions}
