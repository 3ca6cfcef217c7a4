"""Train states and the jitted train steps of the three learning stages.

- VMAE pretraining: masked reconstruction + KL on single tactile frames (both pads).
- Stage 1: every parameter, L = L_action + λ_sem L_sem + λ_coarse L_coarse + λ_fine L_fine.
- Stage 2: only the controller (or the VLA-Touch bridge) is updated, on the 80/20 clean/recovery mix;
  the base chunk it corrects comes from the frozen stage-1 model (`sample_actions`, 10 Euler steps), and
  row j of the chunk is corrected from the tactile frame of step t + j, the frame it acts on at inference.
Each step draws its batch on device from the `DeviceDataset` with a key folded from the step number.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from unitac_jax.models import inference
from unitac_jax.models.unitac import UniTacVLA, UniTacVLAConfig
from unitac_jax.models.vmae import TactileVMAE, VMAEConfig
from unitac_jax.policy.transforms import DELTA_SPACES, delta_to_absolute_unit
from unitac_jax.training.batches import DeviceDataset, sample_batch
from unitac_jax.training.config import OptimConfig


@struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array
    ema_params: Any = None


def make_optimizer(cfg: OptimConfig, total_steps: int, trainable_mask: Any = None) -> optax.GradientTransformation:
    warmup = min(cfg.warmup_steps, max(total_steps - 1, 0))
    if cfg.schedule == "cosine":
        lr = optax.warmup_cosine_decay_schedule(
            0.0, cfg.lr, warmup, max(total_steps, warmup + 1), end_value=cfg.lr * 0.1
        )
    elif cfg.schedule == "constant":
        lr = optax.join_schedules(
            [optax.linear_schedule(0.0, cfg.lr, max(warmup, 1)), optax.constant_schedule(cfg.lr)], [warmup]
        )
    else:
        raise ValueError(f"optim.schedule must be 'cosine' or 'constant', got {cfg.schedule!r}")
    tx = optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip),
        optax.adamw(lr, b1=cfg.b1, b2=cfg.b2, weight_decay=cfg.weight_decay),
    )
    if cfg.flat_update:  # see OptimConfig.flat_update; under a mask it flattens the trained leaves only
        tx = optax.flatten(tx)
    if trainable_mask is not None:
        tx = optax.multi_transform(
            {"train": tx, "freeze": optax.set_to_zero()},
            jax.tree_util.tree_map(lambda m: "train" if m else "freeze", trainable_mask),
        )
    return tx


def _apply_update(state: TrainState, tx, grads, ema_decay: float) -> TrainState:
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    ema = state.ema_params
    if ema is not None:
        ema = jax.tree_util.tree_map(lambda e, p: ema_decay * e + (1 - ema_decay) * p, ema, params)
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state, ema_params=ema)


def init_state(params, tx, seed: int, ema: bool) -> TrainState:
    return TrainState(
        step=jnp.int32(0),
        params=params,
        opt_state=tx.init(params),
        rng=jax.random.key_data(jax.random.key(seed)),
        ema_params=jax.tree_util.tree_map(jnp.copy, params) if ema else None,
    )


def _global_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree_util.tree_leaves(tree)))


def _step_keys(state: TrainState, step):
    base = jax.random.wrap_key_data(state.rng)
    k = jax.random.fold_in(base, step)
    return jax.random.split(k)


# ---- VMAE pretraining ------------------------------------------------------------------------------------------
def make_vmae_step(cfg: VMAEConfig, tx, batch_size: int, ema_decay: float = 0.0, mesh=None):
    model = TactileVMAE(cfg)

    @jax.jit
    def step_fn(state: TrainState, ds: DeviceDataset, step):
        k_batch, k_loss = _step_keys(state, step)
        k_ep, k_t = jax.random.split(k_batch)
        ep = jax.random.categorical(k_ep, jnp.log(ds.length.astype(jnp.float32)), shape=(batch_size,))
        t = jnp.floor(jax.random.uniform(k_t, (batch_size,)) * ds.length[ep]).astype(jnp.int32)
        fields = _constrain(ds.tactile[ds.row(ep, t)] / ds.tactile_scale, mesh)

        def loss_fn(p):
            return model.apply(p, fields, k_loss, method=TactileVMAE.pretrain_loss)

        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        metrics = dict(metrics, grad_norm=_global_norm(grads))
        return _apply_update(state, tx, grads, ema_decay), metrics

    return step_fn


def _constrain(batch, mesh):
    """Data parallelism: the batch drawn on device is split over the mesh; XLA partitions the step."""
    if mesh is None:
        return batch
    from unitac_jax.training.mesh import batch_sharding

    return jax.lax.with_sharding_constraint(batch, batch_sharding(mesh))


def history_len(cfg: UniTacVLAConfig) -> int:
    return cfg.history_len if cfg.tactile_history == "ssm" else 0


def inference_extras(batch) -> dict:
    """What some variants read besides obs and instruction (TacVLA's contact mask, TacMamba's history)."""
    return {k: batch[k] for k in ("contact", "tactile_history") if k in batch}


# ---- stage 1 ---------------------------------------------------------------------------------------------------
def early_draws(early_steps: int, early_weight: float, early_episodes: str = "all") -> tuple | None:
    """sample_batch's `early` argument from a StageConfig's fields (None: uniform over steps)."""
    if not early_steps or early_weight == 1.0:
        return None
    if early_episodes == "all":
        return (int(early_steps), float(early_weight))
    return (int(early_steps), float(early_weight), early_episodes)


def stage_early_draws(sc, ds: DeviceDataset) -> tuple | None:
    """`early_draws` of a StageConfig; refuses a "retried" weighting when `ds` has no episode for it to act on."""
    early = early_draws(sc.early_steps, sc.early_weight, sc.early_episodes)
    if early is not None and len(early) == 3 and not bool(jnp.any(ds.retried)):
        raise ValueError(
            "early_episodes='retried' weights the first steps of episodes cut after an executor's "
            "deviation, and this dataset has none: synthesise with a missing executor "
            "(--data.executor_params.insert_usb.miss_offset=0.0035 "
            "--data.executor_params.insert_usb.miss_fraction=0.5) and --data.executor_keep=demonstrated, "
            "or use --stage1.early_episodes=all"
        )
    return early


def make_stage1_step(
    cfg: UniTacVLAConfig,
    tx,
    batch_size: int,
    ema_decay: float = 0.0,
    mesh=None,
    donate: bool = False,
    early: tuple | None = None,
):
    """The jitted stage-1 step. `donate=True` gives the input train state's buffers to the output, so old and
    new state are not alive together (at paper size that is 60 GiB of parameters, gradients' worth of
    moments and EMA): the caller must not read the state it passed in, nor any array that shares its buffers."""
    model = UniTacVLA(cfg)
    bc = cfg.backbone

    @functools.partial(jax.jit, donate_argnums=(0,) if donate else ())
    def step_fn(state: TrainState, ds: DeviceDataset, step):
        check_dataset_actions(cfg, ds)
        k_batch, k_loss = _step_keys(state, step)
        batch = _constrain(
            sample_batch(
                ds,
                k_batch,
                batch_size,
                bc.action_horizon,
                bc.tactile_horizon,
                history_len=history_len(cfg),
                early=early,
            ),
            mesh,
        )

        def loss_fn(p):
            return model.apply(p, batch, k_loss, method=UniTacVLA.stage1_loss)

        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        metrics = dict(metrics, grad_norm=_global_norm(grads))
        return _apply_update(state, tx, grads, ema_decay), metrics

    return step_fn


# ---- stage 2 ---------------------------------------------------------------------------------------------------
STAGE2_MODULES = ("controller", "bridge")


def stage2_trainable_mask(params) -> Any:
    """True for the stage-2 refiner's parameters (controller or bridge), False for everything else."""

    def mark(path, _):
        names = [getattr(k, "key", getattr(k, "name", None)) for k in path]
        return any(n in STAGE2_MODULES for n in names)

    mask = jax.tree_util.tree_map_with_path(mark, params)
    if not any(jax.tree_util.tree_leaves(mask)):
        raise ValueError("stage 2: this model has no controller or bridge parameters to train")
    return mask


def check_dataset_actions(cfg: UniTacVLAConfig, ds: DeviceDataset) -> None:
    """Trace-time: the dataset's chunks are in the representation the model predicts."""
    if ds.action_space != cfg.action_space:
        raise ValueError(
            f"the dataset holds {ds.action_space!r} action chunks, the model predicts "
            f"{cfg.action_space!r} ones: build it with build_device_dataset(..., "
            f"action_space={cfg.action_space!r})"
        )


def make_stage2_step(
    cfg: UniTacVLAConfig,
    tx,
    batch_size: int,
    clean_fraction: float,
    ema_decay: float = 0.0,
    mesh=None,
    early: tuple | None = None,
    base_fn=None,
):
    """The jitted stage-2 step. `base_fn(params, batch, key) -> [B, H, A]` (absolute-normalised) is the chunk
    the controller corrects; None: the frozen backbone's own sample on the batch's observation, what the
    controller corrects at inference. A caller whose base chunks are known otherwise (chunks recorded in a
    student's rollout, a learner test with a fixed base) passes its own."""
    model = UniTacVLA(cfg)
    bc = cfg.backbone

    def backbone_base(params, batch, key, ds):
        base = inference.sample_actions(
            params,
            cfg,
            batch["obs"],
            batch["instruction"],
            key,
            num_steps=cfg.num_flow_steps,
            extras=inference_extras(batch),
        )
        if cfg.action_space in DELTA_SPACES:  # the refiners correct absolute-normalised chunks
            base = delta_to_absolute_unit(base, batch["joint_pos"], ds.delta_stats, ds.action_stats)
        return base

    @jax.jit
    def step_fn(state: TrainState, ds: DeviceDataset, step):
        check_dataset_actions(cfg, ds)
        k_batch, k_loss = _step_keys(state, step)
        k_base, k_loss = jax.random.split(k_loss)
        batch = _constrain(
            sample_batch(
                ds,
                k_batch,
                batch_size,
                bc.action_horizon,
                bc.tactile_horizon,
                clean_fraction,
                history_len=history_len(cfg),
                early=early,
                row_frames=cfg.use_controller,
            ),
            mesh,
        )
        # The chunk the frozen backbone would have produced: what the controller corrects at inference.
        frozen = jax.lax.stop_gradient(state.params)
        base = backbone_base(frozen, batch, k_base, ds) if base_fn is None else base_fn(frozen, batch, k_base)
        batch = dict(batch, base_actions=jax.lax.stop_gradient(base))

        def loss_fn(p):
            return model.apply(p, batch, k_loss, method=UniTacVLA.stage2_loss)

        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        metrics = dict(
            metrics, grad_norm=_global_norm(grads), base_l1=jnp.mean(jnp.abs(base - batch["expert_actions"]))
        )
        return _apply_update(state, tx, grads, ema_decay), metrics

    return step_fn
