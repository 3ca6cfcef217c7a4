"""Where the batch-1 chunk's time goes on a GPU: a device-side profile of the 2 Hz chunk function's parts.

    python -m experiments.bench.profile_chunk --size pi05 --out experiments/results/profile_chunk/profile_chunk_pi05_h100.json

For each function (random weights, `inference_params`, inputs on the device) it reports the wall time per
call (p50 / p99 over --iters blocking calls) and, from a `jax.profiler` trace of --profile-calls calls read
back with `jax.profiler.ProfileData`:
- kernels per call and the GPU's busy time per call (the union of kernel intervals on every stream), so
  `idle = wall - busy` is time the GPU waited for the host (launch-bound) rather than computed;
- the largest kernels by total time. (Which model scope launched a kernel is not in the trace on the GPU
  image: its kernels run inside XLA's command buffers, and their stats name only the buffer.)

Functions: `encode_context` (the prefix pass: cameras, text, state, tactile, queries through the VLM
expert, keys/values cached), `denoise_<n>` (n Euler steps of the action expert against that cache) and
`chunk_<n>` (what the runtime's exported chunk function computes: actions + the controller's future
latents, n flow steps), each in the training layout (stacked layers, no suffix) and in the inference layouts:
the layer scan unrolled (`_lu`), one parameter set per layer (`_pl`, `inference.per_layer_inference(...,
fuse_projections=False)`), per layer with fused projections (`_fu`: q/k/v and the GeGLU halves as one matmul
each; what the exporter uses), `_fu` with cuDNN flash attention (`_cu`, BackboneConfig.attention_impl), and
`_fu` with the cached context padded to a multiple of 128 keys with the action tokens (`_fa`,
BackboneConfig.kv_cache_align), `_fu` with the Euler loop unrolled into straight-line code (`_ur`,
BackboneConfig.flow_unroll) and both (`_fau`).
While a profile is active XLA:GPU runs op by op instead of through its command buffers (CUDA graphs) unless
XLA_FLAGS has --xla_enable_command_buffers_during_profiling=true: kernel durations and counts carry over, but
the gaps between kernels (`kernel_sequence`'s gap_us) and `wall_ms_per_call_while_profiling` are those of op-by-op
launches, not of the production run that the p50 / p99 wall times measure.
It also checks that the layouts compute the same chunk (max |difference| of each output, bf16 at pi05), and
reports a layout that fails to compile (cuDNN attention on a card without it) instead of stopping.
`--hlo-top N` records, for each function's N largest kernels, the HLO fusion behind each (its shapes and the jax
ops fused into it, from the compiled module's text): what a pad or concatenate kernel in the trace is for.
`controller_step` profiles the 30 Hz controller step the same way (inputs on the device), in the training layout
and with q/k/v fused in the tactile encoder's and the controller's blocks (`controller_step_fq`, the exporter's).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import glob
import json
import os
import platform
import re
import shutil
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.bench_models import latency
from unitac_jax.models import inference as inf
from unitac_jax.models.unitac import UniTacVLA, dummy_batch, random_params
from unitac_jax.models.variants import make_variant

_NON_KERNEL_LINES = ("XLA Modules", "XLA Ops", "Steps", "XLA TraceMe", "Framework", "Source code")


def _union_ns(intervals) -> float:
    total, end = 0.0, -np.inf
    for s, e in sorted(intervals):
        if s > end:
            total += e - s
            end = e
        elif e > end:
            total += e - end
            end = e
    return total


def summarise_trace(xplane_path: str, calls: int, top: int = 25, sequence: int = 0) -> dict:
    from jax.profiler import ProfileData

    data = ProfileData.from_file(xplane_path)
    gpu_planes = [p for p in data.planes if p.name.startswith("/device:GPU")]
    if not gpu_planes:
        return {"error": f"no /device:GPU plane in the trace (planes: {[p.name for p in data.planes]})"}
    plane = gpu_planes[0]
    lines = {line.name: list(line.events) for line in plane.lines}
    kernels, named, by_name, counts, stat_keys = [], [], collections.Counter(), collections.Counter(), set()
    for name, events in lines.items():
        if name.startswith(_NON_KERNEL_LINES):
            continue
        for ev in events:
            stat_keys.update(dict(ev.stats))
            kernels.append((ev.start_ns, ev.start_ns + ev.duration_ns))
            named.append((ev.start_ns, ev.duration_ns, ev.name))
            by_name[ev.name] += ev.duration_ns
            counts[ev.name] += 1
    busy = _union_ns(kernels)
    first = sorted(named)[:sequence]
    summed = sum(e - s for s, e in kernels)
    return {
        "lines": {k: len(v) for k, v in lines.items()},
        "kernel_stat_keys": sorted(stat_keys),
        "kernels_per_call": len(kernels) / calls,
        "busy_ms_per_call": busy / calls / 1e6,
        "summed_kernel_ms_per_call": summed / calls / 1e6,
        "span_ms_per_call": (max(e for _, e in kernels) - min(s for s, _ in kernels)) / calls / 1e6 if kernels else 0.0,
        "top_kernels": [
            {"name": n[:160], "ms_per_call": t / calls / 1e6, "count_per_call": counts[n] / calls}
            for n, t in by_name.most_common(top)
        ],
        # the first `sequence` kernels in launch order (one layer's pattern: what a fusion could remove), each
        # with the idle time since the previous one ended
        "kernel_sequence": [
            {"name": n[:120], "us": d / 1e3, "gap_us": (s - prev_end) / 1e3}
            for (s, d, n), prev_end in zip(first, [first[0][0] if first else 0] + [s + d for s, d, _ in first])
        ],
    }


_COMPUTATION_HEAD = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) \(.*\{\s*$")


def _without_metadata(hlo: str) -> str:
    return re.sub(r", metadata=\{[^}]*\}", "", hlo)


def hlo_fusions(hlo_text: str, kernel_names, max_chars: int = 2500) -> dict:
    """What XLA fused into each named kernel, from a compiled module's text (`.as_text()` after optimisation).

    A GPU trace names a fusion's kernel after its HLO instruction with '.' written '_' (`loop_pad_fusion.34` runs
    as `loop_pad_fusion_34`). For each name found: the instruction's line (result shape, kind, operands) and the
    body of the computation it calls, whose `op_name` metadata names the jax op that produced each HLO op.
    cuBLAS and cuDNN kernels (nvjet_*, cutlass_*, ...) have no instruction of their name and are skipped."""
    computations, current, lines_of = {}, None, {}
    for line in hlo_text.splitlines():
        m = _COMPUTATION_HEAD.match(line)
        if m:
            current = m.group(1)
            computations[current] = [line]
            continue
        if current is not None:
            computations[current].append(line)
            if line.startswith("}"):
                current = None
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = ", line)
        if m:
            lines_of.setdefault(m.group(1).replace(".", "_"), line.strip())
    out = {}
    for name in kernel_names:
        line = lines_of.get(name)
        if line is None:
            continue
        called = re.search(r"calls=%?([\w.\-]+)", line)
        body = "\n".join(computations.get(called.group(1), [])) if called else ""
        out[name] = {
            "instruction": _without_metadata(line)[:600],
            "body": _without_metadata(body)[:max_chars],
            "jax_ops": sorted(set(re.findall(r'op_name="([^"]+)"', line + body)))[:20],
        }
    return out


def _bound(jitted, *args):
    """`jitted(*args)` as a thunk whose `.lower()` lowers the same call (for --hlo-top)."""
    call = functools.partial(jitted, *args)
    call.lower = lambda: jitted.lower(*args)
    return call


def profile(fn, calls: int, keep_dir: str | None, tag: str, sequence: int = 0) -> dict:
    jax.block_until_ready(fn())
    d = tempfile.mkdtemp(prefix=f"prof_{tag}_")
    jax.profiler.start_trace(d)
    t0 = time.perf_counter()
    for _ in range(calls):
        jax.block_until_ready(fn())
    wall = (time.perf_counter() - t0) / calls
    jax.profiler.stop_trace()
    paths = glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True)
    if not paths:
        return {"error": f"no xplane.pb written under {d}"}
    out = summarise_trace(paths[0], calls, sequence=sequence)
    out["wall_ms_per_call_while_profiling"] = wall * 1e3
    if keep_dir:
        os.makedirs(keep_dir, exist_ok=True)
        shutil.copy(paths[0], os.path.join(keep_dir, f"{tag}.xplane.pb"))
    shutil.rmtree(d, ignore_errors=True)
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="pi05")
    ap.add_argument("--variant", default="unitac")
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--profile-calls", type=int, default=3)
    ap.add_argument("--steps", default="10,5", help="flow step counts to time")
    ap.add_argument("--only", default=None, help="regex: profile only the functions whose name matches")
    ap.add_argument("--keep-traces", default=None, help="copy each xplane.pb here")
    ap.add_argument(
        "--kernel-sequence",
        type=int,
        default=0,
        help="record each function's first N kernels in launch order (name, duration, gap before it)",
    )
    ap.add_argument(
        "--hlo-top",
        type=int,
        default=0,
        help="for each function's N largest kernels, record what XLA fused into them (hlo_fusions)",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    cfg = make_variant(args.variant, args.size)
    b = cfg.backbone
    cfg_lu = dataclasses.replace(cfg, backbone=dataclasses.replace(b, layer_unroll=b.vlm.depth))
    t0 = time.perf_counter()
    params = jax.block_until_ready(inf.inference_params(random_params(cfg), cfg))
    init_s = time.perf_counter() - t0
    one = dummy_batch(cfg, 1)
    ks = jax.random.split(jax.random.key(1), 4)
    obs = dict(
        one["obs"],
        images=jax.random.randint(ks[3], one["obs"]["images"].shape, 0, 256, jnp.int32).astype(jnp.uint8),
        tactile=jax.random.normal(ks[0], one["obs"]["tactile"].shape),
        proprio=jax.random.uniform(ks[1], one["obs"]["proprio"].shape, minval=-1.0, maxval=1.0),
    )
    obs, ins = jax.device_put((obs, one["instruction"]))
    key = jax.random.key(0)
    noise = jax.device_put(jax.random.normal(ks[2], (1, b.action_horizon, b.action_dim)))
    steps = [int(s) for s in args.steps.split(",")]

    params_pl, cfg_pl = inf.per_layer_inference(params, cfg, fuse_projections=False)
    params_fu, cfg_fu = inf.per_layer_inference(params, cfg)
    cfg_cu = dataclasses.replace(cfg_fu, backbone=dataclasses.replace(cfg_fu.backbone, attention_impl="cudnn"))
    cfg_fa = dataclasses.replace(cfg_fu, backbone=dataclasses.replace(cfg_fu.backbone, kv_cache_align=128))
    unrolled = max(steps + [1])  # every timed step count straight-line
    cfg_ur = dataclasses.replace(cfg_fu, backbone=dataclasses.replace(cfg_fu.backbone, flow_unroll=unrolled))
    cfg_fau = dataclasses.replace(cfg_fa, backbone=dataclasses.replace(cfg_fa.backbone, flow_unroll=unrolled))
    layouts = {
        "": (cfg, params),
        "_lu": (cfg_lu, params),
        "_pl": (cfg_pl, params_pl),
        "_fu": (cfg_fu, params_fu),
        "_cu": (cfg_cu, params_fu),
        "_fa": (cfg_fa, params_fu),
        "_ur": (cfg_ur, params_fu),
        "_fau": (cfg_fau, params_fu),
    }
    if args.only:  # build only the layouts some selected function uses (each costs a context pass here)
        layouts = {
            t: v
            for t, v in layouts.items()
            if any(
                re.search(args.only, f"{f}{t}")
                for f in ["encode_context", "denoise_1"] + [f"{k}_{n}" for k in ("denoise", "chunk") for n in steps]
            )
        }
    fns, failed = {}, {}
    for tag, (c, p) in layouts.items():
        model = UniTacVLA(c)
        encode = jax.jit(
            lambda p, o, i, model=model: model.apply(
                p, {"obs": o, "instruction": i}, True, method=UniTacVLA.encode_context
            )
        )
        try:
            ctx = jax.block_until_ready(encode(p, obs, ins))
        except Exception as e:  # e.g. cuDNN attention on a card or cuDNN that lacks it: report, go on
            print(f"layout {tag}: the context pass failed: {type(e).__name__}: {str(e)[:400]}", flush=True)
            failed[tag] = f"{type(e).__name__}: {str(e)[:400]}"
            continue
        denoise = jax.jit(inf._sample_from_context, static_argnames=("cfg", "num_steps", "unroll"))
        fns[f"encode_context{tag}"] = _bound(encode, p, obs, ins)
        for n in [1] + steps:
            fns[f"denoise_{n}{tag}"] = _bound(denoise, p, c, ctx, noise, n)
        for n in steps:

            def chunk_fn(p, o, i, k, n=n, c=c):
                out = inf.infer_chunk(p, c, o, i, k, n)
                return {name: out[name] for name in ("actions", "future_latents")}

            chunk = jax.jit(chunk_fn)
            fns[f"chunk_{n}{tag}"] = _bound(chunk, p, obs, ins, key)
    # the 30 Hz controller step (the tactile encoder's class token + one controller row; no backbone, so one
    # layout): its inputs on the device, as the loop stages them
    ctrl = jax.jit(inf.controller_step, static_argnames=("cfg",))
    ctrl_in = jax.device_put(
        (
            jnp.zeros((1, b.action_horizon, b.action_dim)),
            jnp.zeros((1, b.tactile_horizon, cfg.vmae.latent_dim)),
            obs["tactile"],
            jnp.zeros((1,), jnp.int32),
        )
    )
    fns["controller_step"] = _bound(ctrl, params, cfg, *ctrl_in)
    fns["controller_step_fq"] = _bound(ctrl, params_fu, cfg_fu, *ctrl_in)
    if args.only:
        fns = {k: v for k, v in fns.items() if re.search(args.only, k)}
    # every inference layout must compute the per-layer layout's chunk (itself tested equal to the stacked
    # model's; bf16 at pi05: rounding-level differences), or the stacked one where that is timed instead
    check = {}
    for n in steps:
        ref_tag = next((t for t in ("_pl", "", "_fu") if f"chunk_{n}{t}" in fns), None)
        if ref_tag is None:
            continue
        a = fns[f"chunk_{n}{ref_tag}"]()
        for tag in ("", "_pl", "_fu", "_cu", "_fa", "_ur", "_fau"):
            if tag == ref_tag or f"chunk_{n}{tag}" not in fns:
                continue
            try:
                b = fns[f"chunk_{n}{tag}"]()
            except Exception as e:  # noqa: BLE001
                check[f"chunk_{n}{tag}"] = {"error": f"{type(e).__name__}: {str(e)[:400]}"}
                fns.pop(f"chunk_{n}{tag}")
                continue
            d = {k: float(jnp.max(jnp.abs(a[k].astype(jnp.float32) - b[k].astype(jnp.float32)))) for k in a}
            check[f"chunk_{n}{tag} vs chunk_{n}{ref_tag}"] = dict(
                d, actions_max_abs=float(jnp.max(jnp.abs(a["actions"])))
            )
    if "controller_step" in fns and "controller_step_fq" in fns:
        a, b = fns["controller_step"](), fns["controller_step_fq"]()
        check["controller_step_fq vs controller_step"] = {"action": float(jnp.max(jnp.abs(a - b)))}
    print("layouts against each other:", check, "failed:", failed, flush=True)

    dev = jax.devices()[0]
    results = {}
    for name, fn in fns.items():
        try:
            r = latency(fn, args.iters, warmup=3)
        except Exception as e:  # noqa: BLE001 — one failing layout must not lose the others' timings
            results[name] = {"error": f"{type(e).__name__}: {str(e)[:400]}"}
            print(f"{name}: failed: {results[name]['error']}", flush=True)
            continue
        if dev.platform == "gpu":
            try:
                r["profile"] = profile(fn, args.profile_calls, args.keep_traces, name, args.kernel_sequence)
            except Exception as e:  # a profiler failure must not lose the timings
                r["profile"] = {"error": f"{type(e).__name__}: {e}"}
        if args.hlo_top and r.get("profile", {}).get("top_kernels"):
            try:  # jit's cache holds the executable, so this recompiles: seconds at pi05, once per function
                text = fn.lower().compile().as_text()
                r["hlo_fusions"] = hlo_fusions(text, [k["name"] for k in r["profile"]["top_kernels"][: args.hlo_top]])
            except Exception as e:  # noqa: BLE001
                r["hlo_fusions"] = {"error": f"{type(e).__name__}: {str(e)[:400]}"}
        results[name] = r
        p = r.get("profile", {})
        print(
            f"{name:22s} p50 {r['p50_ms']:8.3f} p99 {r['p99_ms']:8.3f} ms | kernels/call {p.get('kernels_per_call', 0):7.0f}"
            f" busy {p.get('busy_ms_per_call', 0):7.3f} ms (first call {r['first_call_s']:.1f} s)",
            flush=True,
        )
        for k in p.get("top_kernels", [])[:8]:
            print(f"      {k['ms_per_call']:7.3f} ms  x{k['count_per_call']:5.0f}  {k['name'][:100]}", flush=True)
    out = {
        "device": {"platform": dev.platform, "kind": dev.device_kind},
        "size": args.size,
        "variant": args.variant,
        "dtype": cfg.dtype,
        "jax": jax.__version__,
        "python": platform.python_version(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "init_s": init_s,
        "layout_max_abs_diff": check,
        "layouts_failed": failed,
        "results": results,
    }
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
