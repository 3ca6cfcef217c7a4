"""Training batches drawn on device from episode arrays, with no host round trip per step.

`build_device_dataset` turns an `EpisodeBatch` or `EpisodeBuckets` (synthesised on device or read from MCAP)
into a `DeviceDataset`: every valid step of every episode in one flat step axis (episode i's steps are rows
start[i] .. start[i] + length[i] - 1, so short segments cost no padding), normalised proprio/actions, a per-step label code and a small table of tokenised T-CoT
texts (every label combination × a few wording variants, rendered once on the host), the tokenised
instruction of each task.  `sample_batch` then draws (episode, step) pairs with a key and gathers the
model batch of `docs/MODELS.md` (observation at t, action chunk t..t+H-1, future tactile t+1..t+K, the
T-CoT ids of step t, the contact mask and force estimate; for stage 2 the frame of every chunk row t..t+H-1) — a pure, jittable function of (dataset, key).

Action chunks are drawn in the model's action space (`unitac_jax.policy.transforms`): the backbone's target
("actions") in absolute or delta units, the stage-2 refiners' target ("expert_actions") always absolute.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from unitac_jax.data import episode as episode_lib
from unitac_jax.data import tcot as tcot_lib
from unitac_jax.data.episode import EpisodeBatch, EpisodeBuckets
from unitac_jax.data.normstats import ARM_DIMS, NormStats
from unitac_jax.models.tokenizer import SimTokenizer
from unitac_jax.policy.text import encode_texts
from unitac_jax.policy.transforms import (
    DELTA_SPACES,
    NORM_MODE,
    action_anchor,
    check_action_space,
    contact_from_tactile,
    delta_stats_arrays,
    quantile_arrays,
    tactile_scale,
    to_unit,
)
from unitac_jax.schema import DOMINANT_MODALITIES, INTENSITIES, SLIP_RISKS, STAGES

_RADICES = (len(STAGES), len(INTENSITIES), len(SLIP_RISKS), len(DOMINANT_MODALITIES), 2, 2)
NUM_LABEL_CODES = int(np.prod(_RADICES))


def label_code(stage, level, slip, dominant, vis_wrist, vis_fp):
    """Mixed-radix code of one step's categorical labels (works on numpy and jax arrays)."""
    code = stage
    for value, radix in zip((level, slip, dominant, vis_wrist, vis_fp), _RADICES[1:]):
        code = code * radix + value
    return code


def decode_label_code(code: int) -> dict[str, Any]:
    digits = []
    for radix in reversed(_RADICES):
        digits.append(code % radix)
        code //= radix
    stage, level, slip, dom, vw, vf = reversed(digits)
    return {
        "stage": stage,
        "intensity_level": level,
        "slip_risk": slip,
        "dominant": dom,
        "visible": np.array([bool(vw), bool(vf)]),
    }


def tcot_table(tokenizer: SimTokenizer, num_variants: int, max_len: int, seed: int = 0):
    """Token ids [NUM_LABEL_CODES * num_variants, max_len] and mask for every (label code, variant)."""
    rng = np.random.default_rng(seed)
    variant_ids = rng.choice(tcot_lib.NUM_VARIANTS, size=num_variants, replace=False)
    texts = [tcot_lib.render_tcot(decode_label_code(c), int(v)) for c in range(NUM_LABEL_CODES) for v in variant_ids]
    return encode_texts(tokenizer, texts, max_len, what="T-CoT text")


@struct.dataclass
class DeviceDataset:
    # Per step: S = the number of valid steps of all episodes, episode-major (no padding).
    images: jax.Array  # uint8 [S, 2, Hi, Wi, 3]
    tactile: jax.Array  # f32 [S, 2, Ht, Wt, 3]
    proprio: jax.Array  # f32 [S, 16], normalised
    action: jax.Array  # f32 [S, 8], normalised
    label_code: jax.Array  # i32 [S]
    pad_force: jax.Array  # f32 [S, 2, 3] (fx, fy, fn) per pad
    recovery: jax.Array  # bool [S]: perturbed or recovering
    joint_pos: jax.Array  # f32 [S, 7] raw arm joint state (the delta chunks' anchor)
    action_raw: jax.Array  # f32 [S, 8] raw targets
    step_episode: jax.Array  # i32 [S]: the episode a step belongs to
    # Per episode (N):
    length: jax.Array  # i32 [N]
    start: jax.Array  # i32 [N]: the row of its first step
    task: jax.Array  # i32 [N]
    clean: jax.Array  # bool [N]: a clean demonstration (no perturbation profile)
    retried: jax.Array  # bool [N]: kept from after an executor's deviation (its first rows are the retry)
    instr_ids: jax.Array  # i32 [n_tasks, L]
    instr_mask: jax.Array
    tcot_ids: jax.Array  # i32 [codes * variants, Lt]
    tcot_mask: jax.Array
    tactile_scale: jax.Array  # f32 [3]: fields are stored raw (mm) and divided by this when batched
    action_stats: dict  # {"q01", "q99"} f32 [8]: absolute quantiles
    delta_stats: dict  # action_delta's ([8]) or action_delta_step's ([H, 8]); = action_stats for absolute datasets
    num_variants: int = struct.field(pytree_node=False, default=1)
    action_space: str = struct.field(pytree_node=False, default="absolute")
    max_length: int = struct.field(pytree_node=False, default=1)  # the longest episode's length

    def row(self, ep: jax.Array, t: jax.Array) -> jax.Array:
        """The step row of (episode, step) pairs (any matching shapes)."""
        return self.start[ep] + t


def _flat_steps(episodes: EpisodeBatch | EpisodeBuckets):
    """(valid steps of every episode, episode-major, as one numpy Episode [S, ...]; lengths [N])."""
    parts = [episode_lib.valid_steps(b) for b in episode_lib.as_batches(episodes)]
    flat = parts[0] if len(parts) == 1 else jax.tree.map(lambda *a: np.concatenate(a), *parts)
    return flat, np.asarray(episodes.length, np.int32)


def build_device_dataset(
    episodes: EpisodeBatch,
    task_index: np.ndarray,
    clean: np.ndarray,
    instructions: Sequence[str],
    norm: NormStats,
    tokenizer: SimTokenizer,
    instruction_len: int,
    tcot_len: int,
    tcot_variants: int = 8,
    seed: int = 0,
    action_space: str = "absolute",
    action_horizon: int | None = None,
    retried: np.ndarray | None = None,
) -> DeviceDataset:
    """`action_space="delta"` needs norm stats computed with `action_horizon` = the model's chunk length.
    `retried` bool [N]: episodes cut to the part after an executor's deviation (default: none)."""
    horizon = action_horizon if action_horizon is not None else norm.action_horizon
    check_action_space(action_space, norm, horizon)
    ep, length = _flat_steps(episodes)
    start = np.concatenate([[0], np.cumsum(length)[:-1]]).astype(np.int32)
    lab = ep.labels
    code = label_code(
        jnp.asarray(lab.stage, jnp.int32),
        jnp.asarray(lab.intensity_level, jnp.int32),
        jnp.asarray(lab.slip_risk, jnp.int32),
        jnp.asarray(lab.dominant, jnp.int32),
        jnp.asarray(lab.visible[..., 0], jnp.int32),
        jnp.asarray(lab.visible[..., 1], jnp.int32),
    )
    instr_ids, instr_mask = encode_texts(tokenizer, list(instructions), instruction_len, what="instruction")
    t_ids, t_mask = tcot_table(tokenizer, tcot_variants, tcot_len, seed)
    return DeviceDataset(
        images=jnp.asarray(ep.images),
        tactile=jnp.asarray(ep.tactile, jnp.float32),
        proprio=jnp.asarray(norm.normalize("proprio", jnp.asarray(ep.proprio, jnp.float32), NORM_MODE)),
        action=jnp.asarray(norm.normalize("action", jnp.asarray(ep.action, jnp.float32), NORM_MODE)),
        label_code=code.astype(jnp.int32),
        pad_force=jnp.asarray(ep.pad_wrench, jnp.float32),
        recovery=jnp.asarray(ep.perturbed) | jnp.asarray(ep.recovery),
        joint_pos=jnp.asarray(ep.proprio, jnp.float32)[..., :ARM_DIMS],
        action_raw=jnp.asarray(ep.action, jnp.float32),
        step_episode=jnp.asarray(np.repeat(np.arange(len(length), dtype=np.int32), length)),
        length=jnp.asarray(length),
        start=jnp.asarray(start),
        retried=(
            jnp.zeros(length.shape, bool)
            if retried is None
            else jnp.asarray(np.asarray(retried, bool).reshape(length.shape))
        ),
        task=jnp.asarray(task_index, jnp.int32),
        clean=jnp.asarray(clean, bool),
        instr_ids=jnp.asarray(instr_ids),
        instr_mask=jnp.asarray(instr_mask),
        tcot_ids=jnp.asarray(t_ids),
        tcot_mask=jnp.asarray(t_mask),
        tactile_scale=jnp.asarray(tactile_scale(norm)),
        action_stats=quantile_arrays(norm, "action"),
        delta_stats=(
            delta_stats_arrays(norm, action_space, horizon)
            if action_space in DELTA_SPACES
            else quantile_arrays(norm, "action")
        ),
        num_variants=tcot_variants,
        action_space=action_space,
        max_length=int(length.max()),
    )


def _early_steps(early: tuple, retried: jax.Array):
    """(steps, weight) of `early`; steps per episode [N] when only the retried episodes are weighted."""
    steps, weight = early[:2]
    if len(early) > 2 and early[2] == "retried":
        return jnp.where(retried, steps, 0), weight
    return steps, weight


def _episode_weights(length: jax.Array, early: tuple | None, retried: jax.Array | None = None) -> jax.Array:
    """Each episode's total step weight: its length, plus (w - 1) per step of its first `early_steps`."""
    weights = length.astype(jnp.float32)  # uniform over steps, not over episodes
    if early is None:
        return weights
    steps, weight = _early_steps(early, retried)
    return weights + (weight - 1.0) * jnp.minimum(length, steps).astype(jnp.float32)


def _draw_t(key, length: jax.Array, early: tuple | None, retried: jax.Array | None = None) -> jax.Array:
    """A step of each episode of `length` [B]: uniform, or the first `early_steps` with weight w each
    (`retried` [B]: of the drawn episodes, for an early weighting of the retried ones only)."""
    if early is None:
        return jnp.floor(jax.random.uniform(key, length.shape) * length).astype(jnp.int32)
    steps, weight = _early_steps(early, retried)
    k_seg, k_t = jax.random.split(key)
    n_early = jnp.minimum(length, steps).astype(jnp.float32)
    n_late = length.astype(jnp.float32) - n_early
    in_early = jax.random.uniform(k_seg, length.shape) * (n_late + weight * n_early) < weight * n_early
    u = jax.random.uniform(k_t, length.shape)
    t = jnp.where(in_early, jnp.floor(u * n_early), n_early + jnp.floor(u * n_late)).astype(jnp.int32)
    return jnp.clip(t, 0, length - 1)


def _draw_steps(ds: DeviceDataset, key, batch_size: int, clean_fraction: float | None, early: tuple | None = None):
    """(episode, step) pairs: uniform over valid steps, or the stage-2 clean/recovery mix. `early`:
    (early_steps, early_weight), the first steps of each episode drawn that many times as often."""
    k_ep, k_t, k_mix, k_rec_ep, k_rec_t = jax.random.split(key, 5)
    weights = _episode_weights(ds.length, early, ds.retried)
    if clean_fraction is None:
        ep = jax.random.categorical(k_ep, jnp.log(weights + 1e-9), shape=(batch_size,))
        return ep, _draw_t(k_t, ds.length[ep], early, ds.retried[ep])
    # Stage 2: clean_fraction of the batch from clean demonstrations, the rest from perturbed/recovery steps.
    clean_w = jnp.where(ds.clean, weights, 0.0)
    ep_c = jax.random.categorical(k_ep, jnp.log(clean_w + 1e-9), shape=(batch_size,))
    t_c = _draw_t(k_t, ds.length[ep_c], early, ds.retried[ep_c])
    rec_step = ds.recovery & ~ds.clean[ds.step_episode]
    n_episodes = ds.length.shape[0]
    rec_w = jax.ops.segment_sum(rec_step.astype(jnp.float32), ds.step_episode, n_episodes)
    ep_r = jax.random.categorical(k_rec_ep, jnp.log(rec_w + 1e-9), shape=(batch_size,))
    # The drawn episodes' recovery steps over the longest episode's length (the same draw as on a padded layout).
    steps = jnp.arange(ds.max_length)[None]
    in_ep = steps < ds.length[ep_r][:, None]
    rec_mask = in_ep & rec_step[jnp.where(in_ep, ds.row(ep_r[:, None], steps), 0)]
    t_r = jax.random.categorical(k_rec_t, jnp.where(rec_mask, 0.0, -1e9), axis=-1).astype(jnp.int32)
    has_rec = rec_w.sum() > 0
    use_clean = (jax.random.uniform(k_mix, (batch_size,)) < clean_fraction) | ~has_rec
    return jnp.where(use_clean, ep_c, ep_r), jnp.where(use_clean, t_c, t_r)


def sample_batch(
    ds: DeviceDataset,
    key: jax.Array,
    batch_size: int,
    action_horizon: int,
    tactile_horizon: int,
    clean_fraction: float | None = None,
    history_len: int = 0,
    early: tuple | None = None,
    row_frames: bool = False,
) -> dict[str, Any]:
    """One model batch (docs/MODELS.md layout) drawn on device. `early` = (early_steps, early_weight):
    the first early_steps control steps of every episode are drawn early_weight times as often (None:
    uniform over steps); (early_steps, early_weight, "retried"): of the `ds.retried` episodes only.
    `row_frames`: also "row_tactile", every chunk row's own frame (see `batch_at`)."""
    k_steps, k_var = jax.random.split(key)
    ep, t = _draw_steps(ds, k_steps, batch_size, clean_fraction, early)
    return batch_at(ds, ep, t, k_var, action_horizon, tactile_horizon, history_len, row_frames)


def batch_at(
    ds: DeviceDataset,
    ep: jax.Array,
    t: jax.Array,
    key: jax.Array,
    action_horizon: int,
    tactile_horizon: int,
    history_len: int = 0,
    row_frames: bool = False,
) -> dict[str, Any]:
    """The model batch of the given (episode [B], step [B]) pairs; `key` draws the T-CoT wording variant.

    `row_frames` adds "row_tactile" [B, H, 2, Ht, Wt, 3]: row j holds the normalised frame of step t + j,
    clamped at the episode's end like the action targets, because at inference the controller corrects row j
    with the field observed at that step, not the one the chunk was planned from."""
    batch_size = ep.shape[0]
    k_var = key
    last = ds.length[ep] - 1
    chunk_t = jnp.minimum(t[:, None] + jnp.arange(action_horizon)[None], last[:, None])  # hold the last action
    fut_raw = t[:, None] + 1 + jnp.arange(tactile_horizon)[None]
    future_mask = fut_raw <= last[:, None]
    fut_t = jnp.minimum(fut_raw, last[:, None])
    variant = jax.random.randint(k_var, (batch_size,), 0, ds.num_variants)
    at = ds.row(ep, t)  # [B]
    chunk_rows = ds.row(ep[:, None], chunk_t)  # [B, H]
    row = ds.label_code[at] * ds.num_variants + variant
    task = ds.task[ep]
    actions = ds.action[chunk_rows]  # absolute-normalised: the stage-2 refiners' target
    anchor = ds.joint_pos[at]
    if ds.action_space in DELTA_SPACES:
        targets = ds.action_raw[chunk_rows] - action_anchor(anchor)[:, None]
        backbone_actions = to_unit(targets, ds.delta_stats["q01"], ds.delta_stats["q99"])
    else:
        backbone_actions = actions
    raw_tactile = ds.tactile[at]
    scale = ds.tactile_scale
    batch = {
        "obs": {"images": ds.images[at], "tactile": raw_tactile / scale, "proprio": ds.proprio[at]},
        "instruction": {"ids": ds.instr_ids[task], "mask": ds.instr_mask[task]},
        "actions": backbone_actions,
        "joint_pos": anchor,  # raw [B, 7] joint state at t: turns delta chunks back into targets
        "future_tactile": ds.tactile[ds.row(ep[:, None], fut_t)] / scale,
        "future_mask": future_mask,
        "tcot": {"ids": ds.tcot_ids[row], "mask": ds.tcot_mask[row]},
        "contact": contact_from_tactile(raw_tactile),
        "expert_actions": actions,
        # No "force": VLA-Touch's estimate is computed from the observed fields, as at inference.
    }
    if history_len:
        # TacMamba's tactile history: the last `history_len` frames up to t (clamped at the episode start).
        hist_t = jnp.maximum(t[:, None] - jnp.arange(history_len)[::-1][None], 0)
        batch["tactile_history"] = ds.tactile[ds.row(ep[:, None], hist_t)] / scale
    if row_frames:
        batch["row_tactile"] = ds.tactile[chunk_rows] / scale
    return batch
