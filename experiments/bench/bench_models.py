"""Model benchmark: stage-1 training step (forward + backward) time and MFU, and batch-1 inference latency.

    python -m experiments.bench.bench_models --sizes tiny,small --out experiments/results/bench_models/bench_models_cpu.json
    python -m experiments.bench.bench_models --sizes small,pi05 --out experiments/results/bench_models/bench_models_h100.json
    python -m experiments.bench.bench_models --latency-only --sizes small,pi05 --iters 300 \
        --out experiments/results/bench_models/bench_models_latency_h100.json      # inference latency only (~minutes)

Measured per size (the full UniTacVLA variant unless --variant says otherwise):
- `train_step`: jit(value_and_grad(stage1_loss)) at --batch; median wall time over --iters runs after a
  warm-up (compile time reported separately).
- FLOPs, two ways: `flops_formula` is counted here from the architecture (2·m·n·k per matmul, attention
  scores and weighted sums; norms, softmax and elementwise ops not counted; `stage1_step_flops`: forward ×3
  for forward + backward, but ×1 for the stop-gradient VMAE on the future frames), and `flops_xla` is XLA's
  `compiled.cost_analysis()["flops"]`. XLA costs a while loop's body once, not once per trip, so it
  undercounts every scanned stack (the Gemma experts, SigLIP, Qwen3) and the query blocks of long attention
  (`lax.map`); MFU is therefore computed from the formula count. `xla_step_flops` is XLA's count of the
  same step with every scan and map unrolled (compile only), what tests/training/test_flop_formula.py
  checks the formula against. Peak FLOP/s comes from the device kind (bf16 or TF32 dense
  tensor-core peaks) or --peak_tflops; on CPU there is no peak and MFU is null.
- `sample_actions` (prefix + queries cached once, 10 Euler steps of the action expert), the uncached
  reference, `controller_step` (VMAE on the real-time fields + controller), `infer_chunk` (actions +
  coarse + T-CoT generation + fine DiT) and `infer_chunk_control` (the actions and the coarse future
  latents only: what the runtime's exported chunk function computes, since XLA drops the text decode and
  the DiT sampling that nothing downstream reads): batch-1 latency, median over --iters.
- `--latency-only`: just the batch-1 inference latencies, p50 / p99 over --iters (default 200) blocking calls
  with parameters and inputs already on the device, one line per function: the optimised paths
  (`inference_params` weights, the one-row controller step, also called with only the controller's sub-tree as
  the runtime does) next to the reference ones (`controller_step_reference`: full VMAE + every controller
  row with the whole fp32 pytree; `*_fp32_params`: fp32 weights cast at every call). Parameters are random
  (`--init random`, no init compile) unless `--init model`.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import re
import statistics
import time
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax.models import inference as inf
from unitac_jax.models.layers import count_params
from unitac_jax.models.unitac import UniTacVLA, UniTacVLAConfig, dummy_batch, init_params, random_params
from unitac_jax.models.variants import make_variant, with_dtype
from unitac_jax.models.vmae import num_patches
from unitac_jax.schema import CAMERAS, PADS

# Dense tensor-core peaks (FLOP/s) by device kind substring: (bf16, tf32).
PEAKS = {"H100": (989e12, 494e12), "H200": (989e12, 494e12), "A100": (312e12, 156e12), "RTX 4090": (165e12, 82.6e12)}


# ---- FLOP formula ------------------------------------------------------------------------------------------------
def _attn(tq: int, tk: int, heads: int, head_dim: int) -> float:
    return 2.0 * 2.0 * tq * tk * heads * head_dim  # scores + weighted sum


def _vit_block(tokens: int, width: int, mlp: int, heads: int) -> float:
    return 2.0 * tokens * (4 * width * width + 2 * width * mlp) + _attn(tokens, tokens, heads, width // heads)


def stage1_flops_terms(cfg: UniTacVLAConfig, batch: Mapping) -> dict[str, float]:
    """Matmul + attention FLOPs of one stage-1 forward pass per batch, by component (see module docstring).

    `vmae_future` is the VMAE on the K future frames: its latents are stop-gradient targets, so the step runs
    it forward only (see `stage1_step_flops`)."""
    bc = cfg.backbone
    b = batch["actions"].shape[0]
    h, w = cfg.image_hw
    img_tokens = (h // bc.vision.patch_size) * (w // bc.vision.patch_size)
    v = bc.vision
    vision = len(CAMERAS) * (
        2.0 * img_tokens * (v.patch_size**2 * 3) * v.width
        + v.depth * _vit_block(img_tokens, v.width, v.mlp_dim, v.num_heads)
        + 2.0 * img_tokens * v.width * bc.vlm.width
    )
    p = num_patches(cfg.vmae)
    n_tactile = len(PADS) * p if cfg.use_tactile_input else 0
    n_soft = cfg.ssm.n_prompt if cfg.tactile_history == "ssm" else 0
    n_ctx = (
        len(CAMERAS) * img_tokens
        + batch["instruction"]["ids"].shape[1]
        + (bc.state_dim if bc.use_state_tokens else 0)
        + n_tactile
        + n_soft
        + bc.num_queries
    )
    n_act = bc.action_horizon
    total = n_ctx + n_act

    def expert_matmuls(c, tokens):
        per_layer = (
            c.num_heads * c.width * c.head_dim * 2 + 2 * c.num_kv_heads * c.width * c.head_dim + 3 * c.width * c.mlp_dim
        )
        return 2.0 * tokens * per_layer * c.depth

    g = bc.vlm
    attn = g.depth * (_attn(n_ctx, n_ctx, g.num_heads, g.head_dim) + _attn(n_act, total, g.num_heads, g.head_dim))
    backbone = expert_matmuls(bc.vlm, n_ctx) + expert_matmuls(bc.action_expert, n_act) + attn
    backbone += 2.0 * n_tactile * cfg.vmae.latent_dim * g.width

    vm = cfg.vmae
    per_frame = len(PADS) * (
        2.0 * p * vm.patch_size**2 * vm.channels * vm.width
        + vm.depth * _vit_block(p + 1, vm.width, int(vm.mlp_ratio * vm.width), vm.num_heads)
        + 2.0 * (p + 1) * vm.width * 2 * vm.latent_dim
    )
    vmae = per_frame * ((1 if cfg.use_tactile_input else 0) + (cfg.history_len if n_soft else 0))
    vmae_future = per_frame * (bc.tactile_horizon if cfg.use_coarse else 0)
    tcot = coarse = fine = 0.0
    if cfg.use_tcot:
        q = cfg.tcot
        lt = batch["tcot"]["ids"].shape[1]
        n = bc.num_queries + lt
        per_layer = (
            q.hidden_size * q.head_dim * (2 * q.num_attention_heads + 2 * q.num_key_value_heads)
            + 3 * q.hidden_size * q.intermediate_size
        )
        tcot += 2.0 * n * per_layer * q.num_hidden_layers + q.num_hidden_layers * _attn(
            n, n, q.num_attention_heads, q.head_dim
        )
        tcot += 2.0 * lt * q.hidden_size * q.vocab_size + 2.0 * bc.num_queries * g.width * q.hidden_size
    if cfg.use_coarse:
        coarse = 2.0 * bc.tactile_horizon * (g.width * cfg.coarse_hidden + cfg.coarse_hidden * vm.latent_dim)
    if cfg.use_fine:
        d = cfg.dit
        n = bc.tactile_horizon * d.num_patches
        n_c = bc.num_queries + (batch["tcot"]["ids"].shape[1] if cfg.use_tcot else 0)
        block = 2.0 * n * (4 * d.width**2 + 2 * d.width * d.width + 2 * d.width * int(d.mlp_ratio * d.width))
        block += 2.0 * n_c * 2 * d.width * d.width  # cross-attention keys/values
        block += _attn(n, n, d.num_heads, d.width // d.num_heads) + _attn(n, n_c, d.num_heads, d.width // d.num_heads)
        fine = d.depth * block + 2.0 * n * 2 * d.latent_dim * d.width + 2.0 * n_c * g.width * d.width
    terms = dict(
        vision=vision, backbone=backbone, vmae=vmae, vmae_future=vmae_future, tcot=tcot, coarse=coarse, fine=fine
    )
    return {k: b * x for k, x in terms.items()}


# Stage-1 terms computed under stop_gradient: nothing flows back through them, so the step runs them forward only.
FORWARD_ONLY_TERMS = ("vmae_future",)


def stage1_forward_flops(cfg: UniTacVLAConfig, batch: Mapping) -> float:
    """Matmul + attention FLOPs of one stage-1 forward pass per batch (see module docstring)."""
    return sum(stage1_flops_terms(cfg, batch).values())


def stage1_step_flops(cfg: UniTacVLAConfig, batch: Mapping) -> float:
    """Matmul + attention FLOPs of one stage-1 train step (forward + backward): 3x the forward of every
    differentiated term (the backward computes two products per forward matmul: the gradient with respect to
    the input and to the weight) and 1x the stop-gradient ones (FORWARD_ONLY_TERMS). Rematerialisation's
    recomputed forwards are not counted: MFU counts the model's FLOPs, not the program's."""
    terms = stage1_flops_terms(cfg, batch)
    return sum(x if k in FORWARD_ONLY_TERMS else 3.0 * x for k, x in terms.items())


@contextlib.contextmanager
def unrolled_loops():
    """While active, `jax.lax.scan` and `jax.lax.map` unroll fully: XLA's cost_analysis() costs a while loop's
    body once, so only the unrolled program's count is the whole program's. For counting (lower and compile,
    do not run it: the unrolled program is the same computation, only slower to compile)."""
    scan, map_ = jax.lax.scan, jax.lax.map

    def unrolled_scan(*args, **kwargs):
        return scan(*args, **dict(kwargs, unroll=True))

    def unrolled_map(f, xs, **_):
        return unrolled_scan(lambda _, x: (None, f(x)), None, xs)[1]

    jax.lax.scan, jax.lax.map = unrolled_scan, unrolled_map
    try:
        yield
    finally:
        jax.lax.scan, jax.lax.map = scan, map_


def loops_with_matmuls(jaxpr) -> int:
    """How many loops of a (closed) jaxpr contain a matmul or convolution: 0 where XLA's count of the program
    is complete. A scan unrolled to its length (or of length 1) lowers to one trip of the whole body, so it is
    no loop here; loops of scalar work (e.g. a sampler's rejection loop) cost nothing and do not count."""

    def subjaxprs(eqn):
        for v in eqn.params.values():
            for x in v if isinstance(v, (tuple, list)) else (v,):
                if isinstance(x, jax.extend.core.ClosedJaxpr):
                    yield x.jaxpr
                elif isinstance(x, jax.extend.core.Jaxpr):
                    yield x

    def has_matmul(jx) -> bool:
        return any(
            e.primitive.name in ("dot_general", "conv_general_dilated") or any(has_matmul(s) for s in subjaxprs(e))
            for e in jx.eqns
        )

    def count(jx) -> int:
        n = 0
        for e in jx.eqns:
            looped = e.primitive.name == "while" or (
                e.primitive.name == "scan" and int(e.params["unroll"]) < int(e.params["length"])
            )
            if looped and any(has_matmul(s) for s in subjaxprs(e)):
                n += 1
            else:
                n += sum(count(s) for s in subjaxprs(e))
        return n

    return count(getattr(jaxpr, "jaxpr", jaxpr))


def xla_step_flops(cfg: UniTacVLAConfig, params, batch: Mapping) -> dict:
    """XLA's FLOP count of jit(grad(stage1_loss)) and of its forward, every scan and map unrolled
    (`unrolled_loops`), with `loops_left`, the loops with matmuls that remain (0: the counts are complete)."""
    model = UniTacVLA(cfg)
    key = jax.random.key(0)

    def loss(p, b, r):
        return model.apply(p, b, r, method=UniTacVLA.stage1_loss)[0]

    out = {}
    with unrolled_loops():
        for name, fn in (("forward", loss), ("step", jax.grad(loss))):
            out[f"loops_left_{name}"] = loops_with_matmuls(jax.make_jaxpr(fn)(params, batch, key))
            cost = jax.jit(fn).lower(params, batch, key).compile().cost_analysis()
            cost = cost[0] if isinstance(cost, (list, tuple)) else cost  # older jax: one dict per computation
            out[name] = float(cost["flops"])
    return out


# ---- timing ------------------------------------------------------------------------------------------------------
def latency(fn, iters: int, warmup: int = 5) -> dict:
    """p50 / p99 / mean / max (ms) of `iters` blocking calls after `warmup` (the first of which compiles)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first_s = time.perf_counter() - t0
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    a = np.asarray(times) * 1e3
    return {
        "first_call_s": first_s,
        "n": int(a.size),
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "mean_ms": float(a.mean()),
        "max_ms": float(a.max()),
    }


def bench_latency(size: str, args) -> dict:
    """Batch-1 latency of the inference functions, the optimised paths next to the reference ones
    (fp32 parameters cast at every call, full controller computation), inputs and parameters already on
    the device."""
    cfg = make_variant(args.variant, size)
    if args.dtype:
        cfg = with_dtype(cfg, args.dtype)
    t0 = time.perf_counter()
    params = init_params(cfg, jax.random.key(0), dummy_batch(cfg, 1)) if args.init == "model" else random_params(cfg)
    params = jax.block_until_ready(params)
    init_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fast = jax.block_until_ready(inf.inference_params(params, cfg))
    prep_s = time.perf_counter() - t0
    n_cast = sum(int(a.dtype != b.dtype) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(fast)))
    one = dummy_batch(cfg, 1)
    ks = jax.random.split(jax.random.key(1), 4)
    obs = dict(
        one["obs"],
        tactile=jax.random.normal(ks[0], one["obs"]["tactile"].shape),
        proprio=jax.random.uniform(ks[1], one["obs"]["proprio"].shape, minval=-1.0, maxval=1.0),
    )
    obs, ins = jax.device_put((obs, one["instruction"]))
    key = jax.random.key(0)
    b = cfg.backbone
    chunk = jax.device_put(jax.random.normal(ks[2], (1, b.action_horizon, b.action_dim)))
    future = jax.device_put(jax.random.normal(ks[3], (1, b.tactile_horizon, cfg.vmae.latent_dim)))
    step = jax.device_put(jnp.asarray(3, jnp.int32))
    sub = lambda p: {
        "params": {k: p["params"][k] for k in ("tactile_encoder", "controller", "bridge") if k in p["params"]}
    }
    fast_sub = sub(fast)
    it, itc = args.iters, max(20, args.iters // max(1, args.chunk_iters_div))
    fns = {
        # the 30 Hz step: reference = the full computation with the whole fp32 pytree (what controller_step was)
        "controller_step_reference": (
            lambda: inf.controller_step_reference(params, cfg, chunk, future, obs["tactile"], step),
            it,
        ),
        "controller_step": (lambda: inf.controller_step(fast, cfg, chunk, future, obs["tactile"], step), it),
        # what the runtime's exported controller gets: the VMAE + controller sub-tree only
        "controller_step_subtree": (
            lambda: inf.controller_step(fast_sub, cfg, chunk, future, obs["tactile"], step),
            it,
        ),
        "sample_actions_fp32_params": (lambda: inf.sample_actions(params, cfg, obs, ins, key), itc),
        "sample_actions": (lambda: inf.sample_actions(fast, cfg, obs, ins, key), itc),
    }
    # Where the chunk's time goes: the prefix pass (both cameras, text, state, tactile, queries through the VLM
    # expert, keys/values cached) vs the Euler steps of the action expert against that cache, as a while loop
    # and unrolled.
    model = UniTacVLA(cfg)
    encode = jax.jit(
        lambda p, o, i: model.apply(p, {"obs": o, "instruction": i}, True, method=UniTacVLA.encode_context)
    )
    ctx = jax.block_until_ready(encode(fast, obs, ins))
    noise = jax.device_put(jax.random.normal(ks[2], (1, b.action_horizon, b.action_dim)))
    denoise = jax.jit(inf._sample_from_context, static_argnames=("cfg", "num_steps", "unroll"))
    fns.update(
        {
            "encode_context": (lambda: encode(fast, obs, ins), itc),
            "denoise_10_steps": (lambda: denoise(fast, cfg, ctx, noise, 10), itc),
            "denoise_10_steps_unrolled": (lambda: denoise(fast, cfg, ctx, noise, 10, True), itc),
            "denoise_1_step": (lambda: denoise(fast, cfg, ctx, noise, 1), itc),
            "sample_actions_unrolled": (lambda: inf.sample_actions(fast, cfg, obs, ins, key, unroll=True), itc),
        }
    )
    # The same with the scan over transformer layers unrolled (same parameters, straight-line layers).
    cfg_lu = dataclasses.replace(cfg, backbone=dataclasses.replace(b, layer_unroll=b.vlm.depth))
    fns.update(
        {
            "denoise_10_steps_layers_unrolled": (lambda: denoise(fast, cfg_lu, ctx, noise, 10), itc),
            "sample_actions_layers_unrolled": (lambda: inf.sample_actions(fast, cfg_lu, obs, ins, key), itc),
            "sample_actions_all_unrolled": (lambda: inf.sample_actions(fast, cfg_lu, obs, ins, key, unroll=True), itc),
        }
    )
    if cfg.use_coarse:
        fns["infer_chunk_fp32_params"] = (lambda: inf.infer_chunk(params, cfg, obs, ins, key), itc)
        fns["infer_chunk"] = (lambda: inf.infer_chunk(fast, cfg, obs, ins, key), itc)

        # What the runtime's exported chunk function computes: the actions and the controller's future latents.
        # XLA drops the T-CoT decode and the fine DiT's sampling, whose outputs nothing reads (inspection only).
        def _control(p, o, i, k):
            out = inf.infer_chunk(p, cfg, o, i, k)  # once: a comprehension calling it per key traced it twice
            return {n: out[n] for n in ("actions", "future_latents")}

        control = jax.jit(_control)
        fns["infer_chunk_control"] = (lambda: control(fast, obs, ins, key), itc)
    if cfg.use_tcot:  # the greedy T-CoT decode alone: fixed-length scan vs the while_loop that stops at <eos>
        from unitac_jax.models.layers import resolve_dtype
        from unitac_jax.models.qwen3 import Qwen3, generate

        prefix = jax.jit(lambda p, q: model.apply(p, q, method=UniTacVLA.tcot_prefix))(fast, ctx["queries"])
        qwen = Qwen3(cfg.tcot, dtype=resolve_dtype(cfg.dtype))
        bos = jnp.full((1, 1), cfg.tcot_bos_id, jnp.int32)
        tp = {"params": fast["params"]["tcot"]}
        for mode in (False, True):
            fns[f"tcot_generate_{'stop_at_eos' if mode else 'scan'}"] = (
                lambda mode=mode: generate(
                    qwen,
                    tp,
                    prefix,
                    bos,
                    cfg.tcot_max_new_tokens,
                    eos_id=cfg.tcot_eos_id,
                    pad_id=cfg.tcot_pad_id,
                    stop_at_eos=mode,
                ),
                itc,
            )
    if args.uncached:
        fns["sample_actions_uncached"] = (lambda: inf.sample_actions_uncached(fast, cfg, obs, ins, key), itc)
    hlo = {}
    if args.hlo_counts:  # what the compiler made of the 30 Hz step and the denoise loop (kernels, CUDA graphs)
        lowered = {
            "controller_step_reference": lambda: inf.controller_step_reference.lower(
                params, cfg, chunk, future, obs["tactile"], step
            ),
            "controller_step": lambda: inf.controller_step.lower(fast, cfg, chunk, future, obs["tactile"], step),
            "denoise_1_step": lambda: denoise.lower(fast, cfg, ctx, noise, 1, 1),
            "denoise_10_steps": lambda: denoise.lower(fast, cfg, ctx, noise, 10, 1),
            "denoise_10_steps_unrolled": lambda: denoise.lower(fast, cfg, ctx, noise, 10, True),
        }
        for name, lower in lowered.items():
            txt = lower().compile().as_text()
            # `= TYPE op(`: TYPE may be a tuple with spaces (while loops, cuBLAS custom-calls), so match lazily.
            ops = re.findall(r"= .*? ([a-z][\w-]*)\(", txt)
            hlo[name] = {k: ops.count(k) for k in ("fusion", "custom-call", "dot", "convert", "while", "call")}
            hlo[name]["command_buffer_computations"] = txt.count("command_buffer")
            print(f"[{size}/{cfg.dtype}] {name} compiled: {hlo[name]}", flush=True)
    if args.only:
        fns = {k: v for k, v in fns.items() if re.search(args.only, k)}
    lat = {}
    for name, (fn, n) in fns.items():
        lat[name] = latency(fn, n)
        r = lat[name]
        print(
            f"[{size}/{cfg.dtype}] {name:28s} p50 {r['p50_ms']:8.3f} ms  p99 {r['p99_ms']:8.3f} ms  "
            f"(n={r['n']}, first call {r['first_call_s']:.1f} s)",
            flush=True,
        )
    out = {
        "size": size,
        "variant": args.variant,
        "dtype": cfg.dtype,
        "init": args.init,
        "init_s": init_s,
        "inference_params_s": prep_s,
        "leaves_stored_in_compute_dtype": n_cast,
        "leaves": len(jax.tree.leaves(params)),
        "compiled_ops": hlo,
        "latency_batch1": lat,
    }
    if cfg.use_tcot:
        res = inf.infer_chunk(fast, cfg, obs, ins, key)
        out["tcot_generated_tokens"] = int(jnp.sum(res["tcot_mask"])) - 1
        print(
            f"[{size}] T-CoT generated {out['tcot_generated_tokens']} of {cfg.tcot_max_new_tokens} tokens "
            "(stop at <eos>; random weights rarely emit it)",
            flush=True,
        )
    return out


def _median_time(fn, iters: int) -> float:
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _compile(fn, *args):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def _xla_flops(compiled) -> float | None:
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return float(ca.get("flops")) if ca and "flops" in ca else None
    except Exception:  # noqa: BLE001 - some backends do not implement it
        return None


def peak_flops(dtype: str, override: float | None) -> float | None:
    if override:
        return override * 1e12
    kind = jax.devices()[0].device_kind
    for name, (bf16, tf32) in PEAKS.items():
        if name in kind:
            return bf16 if dtype == "bfloat16" else tf32
    return None


def bench_size(size: str, args) -> dict:
    cfg = make_variant(args.variant, size)
    if args.dtype:
        cfg = with_dtype(cfg, args.dtype)
    result: dict = {"size": size, "variant": args.variant, "dtype": cfg.dtype, "batch": args.batch}
    key = jax.random.key(0)
    batch = dummy_batch(cfg, args.batch)
    t0 = time.perf_counter()
    params = jax.block_until_ready(init_params(cfg, key, dummy_batch(cfg, 1)))
    result["init_s"] = time.perf_counter() - t0
    result["params"] = count_params(params)
    result["params_by_part"] = {k: count_params(v) for k, v in params["params"].items()}
    model = UniTacVLA(cfg)

    grad_fn = jax.value_and_grad(lambda p, b, r: model.apply(p, b, r, method=UniTacVLA.stage1_loss), has_aux=True)
    compiled, compile_s = _compile(grad_fn, params, batch, key)
    result["train_step"] = {"compile_s": compile_s}
    step_s = _median_time(lambda: compiled(params, batch, key), args.iters)
    flops = stage1_step_flops(cfg, batch)
    peak = peak_flops(cfg.dtype, args.peak_tflops)
    result["train_step"].update(
        step_s=step_s,
        samples_per_s=args.batch / step_s,
        flops_formula=flops,
        flops_xla=_xla_flops(compiled),
        achieved_tflops=flops / step_s / 1e12,
        peak_tflops=None if peak is None else peak / 1e12,
        mfu=None if peak is None else flops / step_s / peak,
    )

    # batch-1 latency of the inference functions
    one = dummy_batch(cfg, 1)
    obs, ins = one["obs"], one["instruction"]
    lat: dict = {}
    for name, fn in (("sample_actions", inf.sample_actions), ("sample_actions_uncached", inf.sample_actions_uncached)):
        if name.endswith("uncached") and not args.uncached:
            continue
        t0 = time.perf_counter()
        jax.block_until_ready(fn(params, cfg, obs, ins, key))
        lat[name] = {
            "compile_s": time.perf_counter() - t0,
            "latency_ms": 1e3 * _median_time(lambda: fn(params, cfg, obs, ins, key), args.iters),
        }
    chunk = inf.sample_actions(params, cfg, obs, ins, key)
    future = jnp.zeros((1, cfg.backbone.tactile_horizon, cfg.vmae.latent_dim), jnp.float32)
    t0 = time.perf_counter()
    jax.block_until_ready(inf.controller_step(params, cfg, chunk, future, obs["tactile"], 0))
    lat["controller_step"] = {
        "compile_s": time.perf_counter() - t0,
        "latency_ms": 1e3
        * _median_time(lambda: inf.controller_step(params, cfg, chunk, future, obs["tactile"], 3), args.iters),
    }
    if cfg.use_coarse:
        t0 = time.perf_counter()
        jax.block_until_ready(inf.infer_chunk(params, cfg, obs, ins, key))
        lat["infer_chunk"] = {
            "compile_s": time.perf_counter() - t0,
            "latency_ms": 1e3 * _median_time(lambda: inf.infer_chunk(params, cfg, obs, ins, key), args.iters),
        }
    result["latency_batch1"] = lat
    return result


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="small,pi05", help="comma-separated MODEL_PRESETS names")
    ap.add_argument("--variant", default="unitac")
    ap.add_argument("--batch", type=int, default=8, help="training-step batch size")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--dtype", default=None, choices=[None, "float32", "bfloat16"], help="override the preset's dtype")
    ap.add_argument("--peak_tflops", type=float, default=None, help="device peak for MFU when the kind is unknown")
    ap.add_argument("--uncached", action="store_true", help="also time the uncached sample_actions reference")
    ap.add_argument("--out", default=None, help="write the JSON here")
    ap.add_argument(
        "--latency-only",
        action="store_true",
        help="only the batch-1 inference latencies (p50/p99), optimised next to reference paths",
    )
    ap.add_argument(
        "--init",
        default=None,
        choices=["random", "model"],
        help="parameters for --latency-only: random leaves (default, no init compile) or the model's init",
    )
    ap.add_argument(
        "--hlo-counts", action="store_true", help="--latency-only: count the compiled controller step's ops"
    )
    ap.add_argument(
        "--only", default=None, help="--latency-only: time only the functions whose name matches this regex"
    )
    ap.add_argument(
        "--chunk-iters-div",
        type=int,
        default=1,
        help="--latency-only: chunk functions run iters / this many times (at least 20)",
    )
    args = ap.parse_args(argv)
    if args.latency_only:
        args.init = args.init or "random"
        if args.iters == 10:  # the training-step default; percentiles need more
            args.iters = 200
    dev = jax.devices()[0]
    report = {
        "device": {"platform": dev.platform, "kind": dev.device_kind, "count": jax.device_count()},
        "host": {"cpus": os.cpu_count(), "python": platform.python_version(), "jax": jax.__version__},
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        # Other work on the host skews CPU timings; the 1-minute load average at start says how much.
        "load_average_at_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "results": [],
    }
    print(f"device: {dev.platform} / {dev.device_kind} x{jax.device_count()}", flush=True)
    for size in [s for s in args.sizes.split(",") if s]:
        if args.latency_only:
            report["results"].append(bench_latency(size, args))
            if args.out:
                os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
                with open(args.out, "w") as f:
                    json.dump(report, f, indent=2)
            continue
        r = bench_size(size, args)
        report["results"].append(r)
        ts = r["train_step"]
        mfu = "n/a" if ts["mfu"] is None else f"{100 * ts['mfu']:.1f}%"
        print(
            f"[{size}] params {r['params'] / 1e6:.1f}M  train step {1e3 * ts['step_s']:.1f} ms @ batch {args.batch} "
            f"({ts['achieved_tflops']:.3f} TFLOP/s, MFU {mfu})  "
            + "  ".join(f"{k} {v['latency_ms']:.2f} ms" for k, v in r["latency_batch1"].items()),
            flush=True,
        )
        if args.out:  # write after every size, so a later OOM keeps the earlier numbers
            os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
            with open(args.out, "w") as f:
                json.dump(report, f, indent=2)
    return report


if __name__ == "__main__":
    main()
