"""Training-step benchmark: the real stage-1 and stage-2 train steps of unitac_jax.training (on-device batch
drawing from a DeviceDataset, loss, gradients, AdamW update) at a model size, with samples/s and MFU.

    python -m experiments.bench.bench_train --sizes small,paper --batch 32 --out experiments/results/bench_train/bench_train_h100.json

The dataset is random episodes in the episode layout (no sim: this times training, not synthesis) at the
preset's camera / tactile resolution. MFU uses bench_models' formula FLOP count of the stage-1 step
(`stage1_step_flops`: the forward's matmuls and attention ×3 for forward + backward, the stop-gradient VMAE
on the future frames ×1; `flops_terms_forward` gives the forward by component); stage 2's count adds the
10-step sampling of the frozen backbone's action expert, which bench_models does not model, so stage 2
reports step time and samples/s only. `flops_xla` (with --breakdown) is XLA's count of the compiled step,
which costs every scanned layer stack and blocked attention once (a lower bound); `--check_flops` adds
XLA's count of the step with every scan and map unrolled, at batch 2 on this device, next to the formula's
(`flops_check_b2`). `--profile DIR` writes XLA's device trace of three stage-1 steps (TensorBoard/Perfetto).

`--breakdown` adds where the stage-1 step goes: each component's forward + backward timed in isolation
(jitted, block_until_ready, median of --iters): the VMAE on the current frames (the backbone's tactile
tokens), the VMAE on the future frames (forward only: the coarse / fine targets are stop-gradient), the
backbone (vision, VLM and action experts with the tactile tokens as inputs), the Qwen3 T-CoT head, the coarse
predictor, the fine DiT, the on-device batch draw and the AdamW update over every parameter; each with XLA's
own FLOP count (`cost_analysis()`; it costs a scanned layer stack's body once, so it undercounts the scanned
experts, SigLIP and Qwen3) next to the whole step's, and the sum of the parts against the step.
A component's backward is taken with respect to its own parameters and its differentiable inputs (the
queries for the heads, the tactile tokens for the backbone), as in the whole step.
`step_without_update` is the step's batch draw, loss and gradients alone, so `update_in_step_s` (the step
minus it) is what the update costs inside the step, where XLA may fuse it with the gradients' last kernels;
`optimizer_parts` splits the isolated optimiser component: the update with and without the global-norm clip, the clip
alone, AdamW on one flat vector of the same size (the memory-bandwidth floor), the update through
optax.flatten, and a program that only takes the update's arguments (host dispatch); each with its fusion
count, about the kernels it launches, since a per-leaf update launches kernels per parameter leaf.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from experiments.bench.bench_models import peak_flops, stage1_flops_terms, stage1_step_flops, xla_step_flops
from unitac_jax.data import episode as episode_lib
from unitac_jax.data.normstats import compute_norm_stats
from unitac_jax.models.unitac import dummy_batch, init_params
from unitac_jax.models.variants import make_variant
from unitac_jax.pipeline.model_setup import fit_to_data
from unitac_jax.policy.text import build_tokenizer
from unitac_jax.schema import ACTION_HORIZON, ObsSpec
from unitac_jax.training import batches as batches_lib
from unitac_jax.training import steps as steps_lib
from unitac_jax.training.config import OptimConfig
from unitac_jax.training.loop import commit_to_device


def _time(fn, state, ds, iters):
    state, ds = commit_to_device((state, ds))  # else the second call compiles again (see training/loop.py)
    state, m = fn(state, ds, np.int32(0))  # compile
    jax.block_until_ready(m)
    times = []
    for i in range(iters):
        t0 = time.perf_counter()
        state, m = fn(state, ds, np.int32(i + 1))
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), state, {k: float(v) for k, v in jax.device_get(m).items()}


def _peak_bytes() -> int | None:
    """The device allocator's high-water mark so far (None where the backend keeps none, e.g. CPU): what the
    compile-time figures of probe_memory.py are checked against."""
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def _xla_flops(compiled) -> float | None:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax: one dict per computation
        cost = cost[0] if cost else None
    return None if not cost else float(cost.get("flops", 0.0))


def _fusions(compiled) -> int:
    """Fusion instructions of the optimised program: about the number of kernels one call launches."""
    return len(re.findall(r"= \S+ fusion\(", compiled.as_text()))


def _timed(fn, args, iters: int) -> dict:
    """compile, then the median of `iters` blocking calls, XLA's FLOP count of the program and its fusions."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return {
        "s": statistics.median(times),
        "compile_s": compile_s,
        "flops_xla": _xla_flops(compiled),
        "fusions": _fusions(compiled),
    }


def _fsum(tree) -> jax.Array:
    """A scalar of every float leaf: a cotangent for a component's outputs that feed later components."""
    return sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating))


def stage1_breakdown(cfg, params, ds, batch_size: int, tx, iters: int, step_s: float) -> dict:
    """Per-component forward + backward times of the stage-1 step (see the module docstring)."""
    from unitac_jax.models import flow
    from unitac_jax.models.predictors import coarse_loss
    from unitac_jax.models.qwen3 import next_token_targets, tcot_loss
    from unitac_jax.models.unitac import UniTacVLA

    model = UniTacVLA(cfg)
    bc = cfg.backbone
    hist = steps_lib.history_len(cfg)

    def draw(ds, key):
        return batches_lib.sample_batch(ds, key, batch_size, bc.action_horizon, bc.tactile_horizon, history_len=hist)

    key = jax.random.PRNGKey(1)
    batch = jax.jit(draw)(ds, key)

    def prepare(m, batch, rng):  # the intermediates stage1_loss computes, as the components' inputs
        k_noise, k_time, k_fine_noise, k_fine_time = jax.random.split(rng, 4)
        actions = jnp.asarray(batch["actions"], jnp.float32)
        noise = jax.random.normal(k_noise, actions.shape, jnp.float32)
        t = flow.sample_time(k_time, actions.shape[:1])
        inputs = m.backbone_inputs(batch)
        out = m.backbone(inputs, flow.interpolate(actions, noise, t), t)
        d = {"inputs": inputs, "noise": noise, "t": t, "queries": out["queries"]}
        if cfg.use_tcot:
            d["tcot_hidden"] = m.tcot_forward(out["queries"], batch["tcot"]["ids"], batch["tcot"].get("mask"))[1]
        if cfg.use_coarse:
            d["targets"] = m.future_targets(batch["future_tactile"])
            x = d["targets"]["patch_latents"]
            d["fine_noise"] = jax.random.normal(k_fine_noise, x.shape, jnp.float32)
            d["fine_t"] = flow.sample_time(k_fine_time, x.shape[:1])
        return d

    mid = jax.jit(lambda p, b, r: model.apply(p, b, r, method=prepare))(params, batch, key)
    top = params["params"]

    def component(names, method, diff, rest=None):
        """(fn(sub params, all params, differentiable inputs, other inputs) -> grads, its args) of one
        component: `method(module, diff, rest)` is its scalar loss."""
        names = [n for n in names if n in top]

        def loss(sub, p, x, r):
            return model.apply({**p, "params": {**p["params"], **sub}}, x, r, method=method)

        sub = {n: top[n] for n in names}
        return (lambda sub, p, x, r: jax.grad(loss, argnums=(0, 2))(sub, p, x, r)), (sub, params, diff, rest)

    def backbone_loss(m, x, r):
        actions = jnp.asarray(r["actions"], jnp.float32)
        out = m.backbone({**r["inputs"], **x}, flow.interpolate(actions, r["noise"], r["t"]), r["t"])
        return flow.flow_loss(out["velocity"], actions, r["noise"], None) + _fsum(out["queries"])

    parts = {}
    if cfg.uses_tactile and cfg.use_tactile_input:
        parts["vmae_tactile_tokens"] = component(
            ["tactile_encoder"],
            lambda m, x, r: _fsum(m.encode_tactile(x)["patch_mean"]),
            batch["obs"]["tactile"],
        )
    if cfg.use_coarse:
        parts["vmae_future_targets (forward only)"] = (
            lambda p, x: model.apply(p, x, method=lambda m, x: m.future_targets(x)),
            (params, batch["future_tactile"]),
        )
    floats = ("tactile", "soft_prompt")  # what upstream components feed the backbone
    parts["backbone"] = component(
        ["backbone"],
        backbone_loss,
        {k: v for k, v in mid["inputs"].items() if k in floats and v is not None},
        {
            "inputs": {k: v for k, v in mid["inputs"].items() if k not in floats},
            "actions": batch["actions"],
            "noise": mid["noise"],
            "t": mid["t"],
        },
    )
    if cfg.use_tcot:
        ids, tmask = batch["tcot"]["ids"], batch["tcot"].get("mask")

        def tcot_part(m, q, r):
            logits, hidden = m.tcot_forward(q, r["ids"], r["mask"])
            targets, tm = next_token_targets(r["ids"], r["mask"])
            return tcot_loss(logits, targets, tm) + _fsum(hidden)

        parts["tcot_head"] = component(["tcot", "tcot_in_proj"], tcot_part, mid["queries"], {"ids": ids, "mask": tmask})
    if cfg.use_coarse:
        fmask = batch.get("future_mask")
        parts["coarse_predictor"] = component(
            ["coarse"],
            lambda m, q, r: coarse_loss(m.coarse_prediction(q), r, fmask),
            mid["queries"],
            mid["targets"]["global_latent"],
        )
    if cfg.use_fine:
        x1 = mid["targets"]["patch_latents"]
        fm = None if batch.get("future_mask") is None else batch["future_mask"][:, :, None, None]
        coarse = jax.jit(lambda p, q: model.apply(p, q, method=lambda m, q: m.coarse_prediction(q)))(
            params, mid["queries"]
        )

        def fine_part(m, x, r):
            ctx, ctx_mask = m.fine_context(x["queries"], x.get("tcot_hidden"), r["tcot_mask"])
            xt = flow.interpolate(r["x1"], r["noise"], r["t"])
            v = m.fine_velocity(xt, r["t"], r["coarse"], ctx, ctx_mask)
            return flow.flow_loss(v, r["x1"], r["noise"], r["mask"])

        diff = {"queries": mid["queries"], **({"tcot_hidden": mid["tcot_hidden"]} if cfg.use_tcot else {})}
        rest = {
            "x1": x1,
            "noise": mid["fine_noise"],
            "t": mid["fine_t"],
            "coarse": coarse,
            "mask": fm,
            "tcot_mask": tmask if cfg.use_tcot else None,
        }
        parts["fine_dit"] = component(["fine_dit", "tcot_context_proj"], fine_part, diff, rest)
    parts["batch_draw"] = (draw, (ds, key))
    opt_state = tx.init(params)
    grads = jax.tree.map(jnp.ones_like, params)

    def update(params, opt_state, grads):
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

    parts["optimizer"] = (update, (params, opt_state, grads))

    out = {}
    for name, (fn, args) in parts.items():
        out[name] = _timed(fn, args, iters)
        print(f"[bench_train] breakdown {name}: {out[name]['s'] * 1e3:.2f} ms", flush=True)
    total = sum(v["s"] for v in out.values())

    def no_update(params, ds, key):  # the step's batch draw, loss and gradients, without the optimiser update
        b = draw(ds, key)
        grads = jax.grad(lambda p: model.apply(p, b, key, method=UniTacVLA.stage1_loss)[0])(params)
        return jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grads)))

    without = _timed(no_update, (params, ds, key), iters)
    print(f"[bench_train] step without the update: {without['s'] * 1e3:.2f} ms", flush=True)
    opt = {}
    for name, (fn, args) in optimizer_parts(params, tx, grads).items():
        opt[name] = _timed(fn, args, iters)
        print(
            f"[bench_train] optimizer {name}: {opt[name]['s'] * 1e3:.2f} ms, {opt[name]['fusions']} fusions", flush=True
        )
    return {
        "components": out,
        "sum_of_components_s": total,
        "step_s": step_s,
        "share_of_step": {k: v["s"] / step_s for k, v in out.items()},
        "optimizer_parts": opt,
        "step_without_update": without,
        "update_in_step_s": step_s - without["s"],
    }


def optimizer_parts(params, tx, grads) -> dict:
    """Where the optimiser component's time goes, each alone (module docstring): the update with and without
    the global-norm clip, the clip alone, the same AdamW on one flat vector of as many parameters (the memory
    bandwidth floor), the same update through optax.flatten (one vector inside, the tree outside), and a program
    that only takes the update's arguments (the host's per-argument dispatch cost)."""
    cfg = OptimConfig()
    update_with = lambda t: update_with_tree(t, params, grads)
    adamw = optax.adamw(cfg.lr, b1=cfg.b1, b2=cfg.b2, weight_decay=cfg.weight_decay)
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    flat = jnp.zeros((n,), jnp.float32)
    return {
        "clip + adamw (as in the step)": update_with(tx),
        "adamw only": update_with(adamw),
        "clip only": update_with(optax.clip_by_global_norm(cfg.grad_clip)),
        "one flat leaf, same size": update_with_tree(tx, flat, jnp.ones_like(flat)),
        "optax.flatten(clip + adamw)": update_with(optax.flatten(tx)),
        "dispatch only": (lambda p, s, g: jax.tree.leaves(s)[0], update_with(tx)[1]),
    }


def update_with_tree(tx, params, grads):
    """(update fn, its arguments) of `tx` on `params`."""
    state = tx.init(params)

    def update(params, state, grads):
        updates, state = tx.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    return update, (params, state, grads)


def bench(
    size: str,
    batch: int,
    iters: int,
    episodes: int,
    steps: int,
    breakdown: bool = False,
    check_flops: bool = False,
    profile_dir: str | None = None,
    flat_update: bool = False,
) -> dict:
    base = make_variant("unitac", size)
    spec = ObsSpec(image_hw=tuple(base.image_hw), tactile_hw=tuple(base.vmae.image_hw))
    rng = np.random.default_rng(0)
    eps = [episode_lib.random_episode(rng, steps, spec) for _ in range(episodes)]
    data = episode_lib.stack_episodes(eps)
    norm = compute_norm_stats([data])
    tok = build_tokenizer(["insert the usb plug into the port"])
    cfg = fit_to_data(
        base, spec.image_hw, spec.tactile_hw, tok.vocab_size, ACTION_HORIZON, instruction_len=16, tcot_len=72
    )
    ds = batches_lib.build_device_dataset(
        data,
        np.zeros(episodes, np.int32),
        np.arange(episodes) % 5 != 0,
        ["insert the usb plug into the port"],
        norm,
        tok,
        cfg.instruction_len,
        cfg.tcot_len,
    )
    t0 = time.perf_counter()
    params = init_params(cfg, jax.random.PRNGKey(0))
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    out = {
        "size": size,
        "batch": batch,
        "params": n_params,
        "dtype": cfg.dtype,
        "flat_update": flat_update,
        "init_s": time.perf_counter() - t0,
    }
    optim = OptimConfig(flat_update=flat_update)
    tx1 = steps_lib.make_optimizer(optim, 1000)
    state = steps_lib.init_state(params, tx1, 0, ema=False)
    t0 = time.perf_counter()
    # Donated as in the trainer (pipeline/train_stages.py): old and new state are never alive together.
    step1 = steps_lib.make_stage1_step(cfg, tx1, batch, donate=True)
    s1, state, m1 = _time(step1, state, ds, iters)
    flops = stage1_step_flops(cfg, dummy_batch(cfg, batch))
    peak = peak_flops(cfg.dtype, None)
    if profile_dir:  # XLA's device trace of a few steps (TensorBoard / Perfetto)
        with jax.profiler.trace(os.path.join(profile_dir, f"{size}_b{batch}")):
            for i in range(3):
                state, m = step1(state, ds, np.int32(iters + 1 + i))
            jax.block_until_ready(m)
    out["stage1"] = {
        "step_s": s1,
        "samples_per_s": batch / s1,
        "flops_per_step": flops,
        "flops_terms_forward": stage1_flops_terms(cfg, dummy_batch(cfg, batch)),
        # XLA's own count of the whole step (scanned layer stacks costed once: a lower bound)
        "flops_xla": _xla_flops(step1.lower(state, ds, np.int32(0)).compile()) if breakdown else None,
        "mfu": None if peak is None else flops / s1 / peak,
        "loss": m1.get("loss"),
        "wall_incl_compile_s": time.perf_counter() - t0,
        "peak_bytes_in_use": _peak_bytes(),
    }
    params1 = state.params
    if check_flops:  # the formula against XLA's count of the step with every scan unrolled, at batch 2
        small = dummy_batch(cfg, 2)
        xla = xla_step_flops(cfg, params1, small)
        out["stage1"]["flops_check_b2"] = dict(xla, formula_step=stage1_step_flops(cfg, small))
        print(f"[bench_train] flops check (batch 2): {out['stage1']['flops_check_b2']}", flush=True)
    if breakdown:
        out["stage1"]["breakdown"] = stage1_breakdown(cfg, params1, ds, batch, tx1, iters, s1)
    del state  # stage 1's optimiser moments (2x the parameters) need not stay alive through stage 2
    mask = steps_lib.stage2_trainable_mask(params1)
    tx2 = steps_lib.make_optimizer(optim, 1000, trainable_mask=mask)
    state2 = steps_lib.init_state(params1, tx2, 0, ema=False)
    t0 = time.perf_counter()
    s2, _, m2 = _time(steps_lib.make_stage2_step(cfg, tx2, batch, 0.8), state2, ds, iters)
    out["stage2"] = {
        "step_s": s2,
        "samples_per_s": batch / s2,
        "loss": m2.get("loss"),
        "wall_incl_compile_s": time.perf_counter() - t0,
        "peak_bytes_in_use": _peak_bytes(),
    }
    print(json.dumps(out), flush=True)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="tiny")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--out", default=None)
    ap.add_argument("--breakdown", action="store_true", help="also time each stage-1 component (module docstring)")
    ap.add_argument("--check_flops", action="store_true", help="XLA's unrolled count of the step vs the formula")
    ap.add_argument("--flat_update", action="store_true", help="both stages with OptimConfig.flat_update=True")
    ap.add_argument("--profile", default=None, help="write an XLA device trace of 3 stage-1 steps under this dir")
    args = ap.parse_args()
    dev = jax.devices()[0]
    res = {
        "device": getattr(dev, "device_kind", dev.platform),
        "platform": dev.platform,
        "jax": jax.__version__,
        "results": [],
    }
    for size in args.sizes.split(","):
        try:
            res["results"].append(
                bench(
                    size,
                    args.batch,
                    args.iters,
                    args.episodes,
                    args.steps,
                    args.breakdown,
                    args.check_flops,
                    args.profile,
                    args.flat_update,
                )
            )
        except Exception as e:  # record the failure (e.g. out of memory) and go on with the next size
            res["results"].append({"size": size, "error": f"{type(e).__name__}: {str(e)[:500]}"})
            print(res["results"][-1], flush=True)
        if args.out:  # after every size: a run stopped by a time limit keeps what it measured
            os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
            with open(args.out, "w") as f:
                json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
