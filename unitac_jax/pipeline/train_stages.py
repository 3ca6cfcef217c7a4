"""The training stages: VMAE pretraining, stage 1 (the backbone and its heads), stage 2 (the refiners on a
frozen stage 1). Each trains through `training.loop.run_stage` (checkpoints, resume, metrics) and keeps its
inference params in the context for the next stage."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp

from unitac_jax.pipeline.context import StageContext, model_param_target
from unitac_jax.training import steps as steps_lib
from unitac_jax.training.loop import run_stage


def run_vmae(ctx: StageContext) -> dict:
    from unitac_jax.models.vmae import TactileVMAE

    mcfg = ctx.model_config()
    if not mcfg.uses_tactile:
        return {"skipped": f"variant {ctx.cfg.model.variant!r} reads no tactile input"}
    sc = ctx.cfg.vmae
    if steps_lib.early_draws(sc.early_steps, sc.early_weight):
        raise ValueError(
            "--vmae.early_steps / --vmae.early_weight: the VMAE stage draws tactile frames uniformly; "
            "early-step weighting is a stage1 / stage2 setting (--stage1.early_steps=...)"
        )
    vcfg = mcfg.vmae
    ds = ctx.dataset_on_device()
    tx = steps_lib.make_optimizer(sc.optim, sc.steps)
    model = TactileVMAE(vcfg)

    def init():
        fields = ds.tactile[:1]
        params = jax.jit(model.init)(jax.random.PRNGKey(ctx.cfg.seed), fields, jax.random.PRNGKey(1))
        return ctx.place(steps_lib.init_state(params, tx, ctx.cfg.seed + 1, ema=sc.optim.ema_decay > 0))

    step_fn = steps_lib.make_vmae_step(vcfg, tx, sc.batch_size, sc.optim.ema_decay, mesh=ctx.mesh())
    norm, cfgd = ctx.assets()
    state, step = run_stage(
        "vmae", ctx.run.dir, ctx.loop_config(sc), init, step_fn, ds, inference_params, norm, cfgd, resume=ctx.resume
    )
    ctx.params["vmae"] = inference_params(state)
    return {"steps": int(step)}


def inference_params(state: steps_lib.TrainState):
    return state.ema_params if state.ema_params is not None else state.params


# ---- stage 1 -----------------------------------------------------------------------------------------------
def _init_model_params(ctx: StageContext, mcfg, seed: int):
    from unitac_jax.models.unitac import init_params, load_pretrained_vmae
    from unitac_jax.models.vmae import TactileVMAE

    params = init_params(mcfg, jax.random.PRNGKey(seed))
    pretrained = "vmae" in ctx.params or os.path.isdir(ctx.run.path("checkpoints", "vmae"))
    if mcfg.uses_tactile and pretrained:
        target = jax.eval_shape(
            lambda: TactileVMAE(mcfg.vmae).init(
                jax.random.PRNGKey(0), jnp.zeros((1, 2, *mcfg.vmae.image_hw, 3)), jax.random.PRNGKey(1)
            )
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

    step_fn = steps_lib.make_stage1_step(
        mcfg,
        tx,
        sc.batch_size,
        sc.optim.ema_decay,
        mesh=ctx.mesh(),
        donate=True,
        early=steps_lib.stage_early_draws(sc, ds),
    )
    norm, cfgd = ctx.assets()
    state, step = run_stage(
        "stage1", ctx.run.dir, ctx.loop_config(sc), init, step_fn, ds, inference_params, norm, cfgd, resume=ctx.resume
    )
    ctx.params["stage1"] = inference_params(state)
    return {"steps": int(step)}


def run_stage2(ctx: StageContext) -> dict:
    mcfg = ctx.model_config()
    if not mcfg.has_stage2:
        return {"skipped": f"variant {ctx.cfg.model.variant!r} has no stage-2 refiner"}
    sc = ctx.cfg.stage2
    ds = ctx.dataset_on_device()
    if not bool(jnp.any(~ds.clean)):
        print("[stage2] warning: no disturbance-recovery episodes in the dataset; training on clean data only")

    params0 = ctx.stage_params(ctx.backbone_stage(), model_param_target(mcfg))  # stage 1, or DAgger's fine-tune
    tx = steps_lib.make_optimizer(sc.optim, sc.steps, trainable_mask=steps_lib.stage2_trainable_mask(params0))

    def init():
        return ctx.place(steps_lib.init_state(params0, tx, ctx.cfg.seed + 4, ema=sc.optim.ema_decay > 0))

    step_fn = steps_lib.make_stage2_step(
        mcfg,
        tx,
        sc.batch_size,
        ctx.cfg.clean_fraction,
        sc.optim.ema_decay,
        mesh=ctx.mesh(),
        early=steps_lib.stage_early_draws(sc, ds),
    )
    norm, cfgd = ctx.assets()
    state, step = run_stage(
        "stage2", ctx.run.dir, ctx.loop_config(sc), init, step_fn, ds, inference_params, norm, cfgd, resume=ctx.resume
    )
    ctx.params["stage2"] = inference_params(state)
    return {"steps": int(step)}
