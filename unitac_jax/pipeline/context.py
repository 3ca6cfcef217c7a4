"""What the pipeline's stages share: the run, its config and what earlier stages produced (data, norm stats,
tokenizer, the dataset on the device, params). A stage that finds an input missing in memory (a resumed run)
loads it from the run dir."""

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
from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import NormStats, compute_norm_stats
from unitac_jax.pipeline import records
from unitac_jax.policy.text import build_tokenizer
from unitac_jax.training import batches as batches_lib
from unitac_jax.training.config import TrainConfig
from unitac_jax.training.distributed import is_main_process
from unitac_jax.training.loop import LoopConfig


@dataclasses.dataclass
class StageContext:
    run: Any
    cfg: TrainConfig
    resume: bool
    data: Any = None  # (EpisodeBatch, or EpisodeBuckets with DAgger rounds, host; task index [N], clean [N], metas)
    norm: NormStats | None = None
    tokenizer: Any = None
    device_data: Any = None
    params: dict = dataclasses.field(default_factory=dict)  # "vmae", "stage1", "dagger_r<r>", "stage2"
    _model_cfg: Any = None

    # ---- data ------------------------------------------------------------------------------------------
    @property
    def tasks(self) -> tuple[str, ...]:
        return self.cfg.data.tasks

    def instructions(self) -> list[str]:
        from unitac_jax.sim.tasks import REGISTRY

        return [REGISTRY[t].instruction for t in self.tasks]

    def load_data(self):
        """(episodes, task index, clean, metas) of the run's dataset: the synthesised (or --data.mcap_dir)
        episodes as one EpisodeBatch, then those of every DAgger round recorded so far (dagger/,
        pipeline/dagger.py), each round its own padded batch of an EpisodeBuckets."""
        if self.data is not None:
            return self.data
        self._load_base_data()
        batches, task_index, metas = records.dagger_rounds(self.run, self.tasks)
        if batches:
            batch, base_index, _, base_metas = self.data
            self.data = records.assemble(
                [batch] + batches, [base_index] + task_index, list(base_metas) + metas, pad=False
            )
            print(f"[data] + {len(metas)} on-policy (DAgger) episodes of {len(batches)} round(s)")
        return self.data

    def _load_base_data(self):
        from unitac_jax.data.mcap import Dataset

        d = self.cfg.data
        if d.source == "synth" and all(os.path.exists(records.task_record_path(self.run, t)) for t in self.tasks):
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
            raise ValueError(
                f"{directory}: no episodes of tasks {self.tasks}; choose --data.tasks from the "
                f"tasks recorded there (python -m unitac_jax.data.inspect {directory})"
            )
        batch = episode_lib.stack_episodes(episodes)
        wall = time.perf_counter() - t0
        steps = int(np.sum(batch.length))
        # The whole dataset then lives on the device and batches are gathered there, so this read is the
        # only host-side data cost of a run: training steps never wait on a loader.
        print(
            f"[data] read {len(episodes)} episodes ({steps} steps) from {directory} in {wall:.1f}s "
            f"({steps / max(wall, 1e-9):.0f} steps/s)"
        )
        task_index = np.array([self.tasks.index(m.task) for m in metas], np.int32)
        clean = np.array([m.perturbation_profile == records.CLEAN for m in metas], bool)
        self.data = (batch, task_index, clean, metas)
        return self.data

    def _load_synth_records(self):
        t0 = time.perf_counter()
        batches, task_index, metas = [], [], []
        for ti, task in enumerate(self.tasks):
            with open(records.task_record_path(self.run, task)) as f:
                record = json.load(f)
            batch, task_metas = records.load_recorded_task(self.run, task, record)
            batches.append(batch)
            task_index.append(np.full(len(task_metas), ti, np.int32))
            metas.extend(task_metas)
        self.data = records.assemble(batches, task_index, metas)
        print(
            f"[data] read {len(metas)} synthesised episodes ({int(np.sum(self.data[0].length))} steps) of "
            f"{len(self.tasks)} task(s) in {time.perf_counter() - t0:.1f}s"
        )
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
                self.tokenizer = build_tokenizer(self.instructions())
                if is_main_process():
                    self.tokenizer.save(path)
        return self.tokenizer

    # ---- model -----------------------------------------------------------------------------------------
    def model_config(self):
        if self._model_cfg is None:
            from unitac_jax.pipeline.model_setup import model_config_for
            from unitac_jax.policy.plan import check_execute_steps, check_rtc

            mcfg = model_config_for(self.cfg, self.load_tokenizer(), self.instructions())
            # refused before training, not at the evaluation after it
            m, h = self.cfg.model, mcfg.backbone.action_horizon
            check_execute_steps(m.execute_steps, h)
            if m.realtime_chunking:
                check_rtc(m.execute_steps, m.rtc_frozen_steps, h)
            self._model_cfg = mcfg
        return self._model_cfg

    def dataset_on_device(self):
        if self.device_data is None:
            batch, task_index, clean, metas = self.load_data()
            mcfg = self.model_config()
            self.device_data = self._replicated(
                batches_lib.build_device_dataset(
                    batch,
                    task_index,
                    clean,
                    self.instructions(),
                    self.load_norm(),
                    self.load_tokenizer(),
                    instruction_len=mcfg.instruction_len,
                    tcot_len=mcfg.tcot_len,
                    seed=self.cfg.seed,
                    action_space=mcfg.action_space,
                    action_horizon=mcfg.backbone.action_horizon,
                    retried=records.retried_episodes(metas),
                )
            )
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

    def backbone_stage(self) -> str:
        """The stage whose params are the trained backbone: the last DAgger round's fine-tune where the dagger
        stage finished, else stage 1."""
        last = f"dagger_r{self.cfg.dagger.rounds - 1}"
        if last in self.params or self.run.done("dagger") is not None:
            return last
        return "stage1"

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
        return LoopConfig(
            steps=sc.steps, log_every=sc.log_every, checkpoint_every=sc.checkpoint_every, progress=self.cfg.progress
        )

    def assets(self) -> tuple[dict, dict]:
        """(norm stats, config) saved beside every checkpoint: the model config travels with its params so
        an inference-only load (export, evaluation elsewhere) needs nothing else."""
        cfg = {
            "train": config_lib.to_dict(self.cfg),
            "model": config_lib.to_dict(self.model_config()),
            "instructions": dict(zip(self.tasks, self.instructions())),
            "tokenizer": json.loads(self.load_tokenizer().to_json()),
        }
        return self.load_norm().to_dict(), cfg


def model_param_target(mcfg):
    """Zero params of the model's shapes: the restore target of a checkpoint."""
    from unitac_jax.models.unitac import abstract_params

    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), abstract_params(mcfg))


def final_params(ctx: StageContext, mcfg):
    """(stage, params) of the run's final checkpoint: stage 2's where the variant has one and it ran, else the
    backbone's (`StageContext.backbone_stage`)."""
    stage = (
        "stage2"
        if mcfg.has_stage2 and ("stage2" in ctx.params or os.path.isdir(ctx.run.path("checkpoints", "stage2")))
        else ctx.backbone_stage()
    )
    return stage, ctx.stage_params(stage, model_param_target(mcfg))
