"""Runtime benchmark: p50/p99 latency of the chunk function and the controller step at batch 1, the policy
server's round trip, and the jitter of the 30 Hz loop.

    python -m experiments.bench.bench_runtime --artifact DIR            # an exported artefact
    python -m experiments.bench.bench_runtime --selftest                # build the export self-test artefact first
    python -m experiments.bench.bench_runtime --checkpoint DIR          # export a training checkpoint first (real model)
    python -m experiments.bench.bench_runtime --model pi05[:VARIANT]    # export UniTacVLA at a size with random weights
    [--flow-steps N] [--attention xla|cudnn] [--platforms cpu,cuda] [--kv-cache-align N] [--flow-unroll N]
    [--pack-params controller]
        # --model / --checkpoint: how the chunk is exported
    [--iters 2000] [--chunk-iters 200] [--loop-seconds 10] [--robot static|sim:TASK] [--keep-artifact DIR]
    [--out experiments/results/bench_runtime/bench_runtime_cpu.json]

`--model SIZE` builds the real UniTacVLA program (any `MODEL_PRESETS` size, `:VARIANT` optional) with random
weights and placeholder normalisation statistics, exports it through the same path as a checkpoint
(`model_policy.make_policy_functions` → `export_policy`, batch 1 only unless --symbolic-batch) and times
the artefact: latency does not depend on the weights (the T-CoT length aside), so this gives the H100
numbers of issues 4/6 without a trained checkpoint.

Latencies are end to end as the loop sees them (numpy in, numpy out, inputs checked against the schema);
`controller_breakdown` and `chunk_breakdown` split each function's time into the bare exported call with its
inputs on the device, with the read-back of its outputs, and with numpy inputs.
The loop's default robot is `StaticObservationRobot` (below): it returns one fixed, schema-valid observation
and discards the targets, so the loop numbers are the runtime's alone; ``--robot sim:insert_usb`` drives
the MJX scene instead (its step cost then shows in robot_send_ms). The JSON names the device (CPU model
or GPU kind), the jax version, what model was timed and the machine's load average (timings on a shared
machine are noisy: say so next to any number you quote).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time

import jax
import numpy as np

from unitac_jax.export.cli import add_compile_options, comma_list
from unitac_jax.runtime import LoopConfig, load_artifact, run_control_loop
from unitac_jax.runtime.artifact import ExportedFunction


class StaticObservationRobot:
    """Benchmark robot, not a simulator: one fixed schema-valid observation, targets discarded."""

    def __init__(self, policy):
        ex = policy.example_inputs(1, seed=0)
        self.obs_spec = policy.obs_spec
        self._obs = {k: v[0] for k, v in ex["obs"].items()}
        self._ticks = 0

    def read_observation(self):
        return self._obs

    def send_joint_targets(self, action):
        self._ticks += 1

    def clock_ns(self):
        return self._ticks * 33_333_333


def _percentiles(times_s, goal_ms: float = 1.0):
    """p50 / p99 / p99.9 / mean / max (ms), and how many calls took longer than `goal_ms` (the controller's
    goal): a p99 of 300 calls is the third-worst call, so the count says whether a tail is a few calls or many."""
    a = np.asarray(times_s) * 1e3
    return {
        "n": int(a.size),
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "p999_ms": float(np.percentile(a, 99.9)),
        "mean_ms": float(a.mean()),
        "max_ms": float(a.max()),
        f"calls_over_{goal_ms:g}_ms": int(np.sum(a > goal_ms)),
    }


def _time(fn, iters, warmup=5):
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def device_name() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        try:
            with open("/proc/cpuinfo") as f:
                model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
        except (OSError, StopIteration):
            model = platform.processor() or "unknown CPU"
        return f"{model} ({os.cpu_count()} cores visible)"
    return f"{d.device_kind} ({d.platform})"


def build_artifact(args, out_dir: str, robot=None) -> str:
    if args.selftest:
        from unitac_jax.export import export_policy
        from unitac_jax.export.selftest_policy import make_selftest_policy_functions

        # With a simulated robot: untrained weights around its home pose (arbitrary joint targets far from home
        # drive the scene into states no policy would reach), at its observation resolution.
        kw = (
            {}
            if robot is None
            else {"obs_spec": robot.obs_spec, "action_mean": robot.env.home_ctrl, "action_std": [0.02] * 7 + [0.002]}
        )
        export_policy(
            make_selftest_policy_functions(**kw),
            out_dir,
            platforms=("cpu", "cuda"),
            packed_params=comma_list(args.pack_params),
        )
    elif args.model:
        build_model_artifact(
            args.model,
            out_dir,
            args.symbolic_batch,
            args.flow_steps,
            args.attention,
            args.platforms,
            args.kv_cache_align,
            args.flow_unroll,
            comma_list(args.pack_params),
        )
    else:  # the real model, through the same path as `python -m unitac_jax.export`
        from unitac_jax.export import export_from_checkpoint

        export_from_checkpoint(
            args.checkpoint,
            out_dir,
            platforms=_platforms(args.attention, args.platforms),
            num_flow_steps=args.flow_steps,
            attention_impl=args.attention,
            kv_cache_align=args.kv_cache_align,
            flow_unroll=args.flow_unroll,
            packed_params=comma_list(args.pack_params),
        )
    return out_dir


def _platforms(attention_impl: str, platforms: str | None = None) -> tuple[str, ...]:
    if platforms:
        return comma_list(platforms)
    return ("cuda",) if attention_impl == "cudnn" else ("cpu", "cuda")  # cuDNN attention lowers for CUDA only


def build_model_artifact(
    spec: str,
    out_dir: str,
    symbolic_batch: bool = False,
    num_flow_steps: int | None = None,
    attention_impl: str = "xla",
    platforms: str | None = None,
    kv_cache_align: int = 1,
    flow_unroll: int = 1,
    packed_params: tuple[str, ...] = (),
) -> str:
    """Export UniTacVLA at size[:variant] with random weights (see the module docstring)."""
    from unitac_jax import config as config_lib
    from unitac_jax.data import episode as episode_lib
    from unitac_jax.data.normstats import compute_norm_stats
    from unitac_jax.export import export_policy
    from unitac_jax.export.model_policy import make_policy_functions
    from unitac_jax.models.unitac import random_params
    from unitac_jax.models.variants import make_variant
    from unitac_jax.schema import ObsSpec

    size, _, variant = spec.partition(":")
    variant = variant or "unitac"
    cfg = make_variant(variant, size)
    # placeholder statistics (only their proprio / action / tactile entries are read): one random episode
    norm = compute_norm_stats(
        [
            episode_lib.stack_episodes(
                [episode_lib.random_episode(np.random.default_rng(0), 40, ObsSpec(image_hw=(16, 16)))]
            )
        ]
    )
    config = {"model": config_lib.to_dict(cfg), "train": {"model": {"variant": variant, "size": f"{size}-random"}}}
    t = time.time()
    pf = make_policy_functions(
        config,
        random_params(cfg),
        norm.to_dict(),
        num_flow_steps=num_flow_steps,
        attention_impl=attention_impl,
        kv_cache_align=kv_cache_align,
        flow_unroll=flow_unroll,
    )
    export_policy(
        pf,
        out_dir,
        platforms=_platforms(attention_impl, platforms),
        symbolic_batch=symbolic_batch,
        packed_params=packed_params,
    )
    print(f"exported {variant}/{size} (random weights) in {time.time() - t:.0f} s to {out_dir}", flush=True)
    return out_dir


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--artifact")
    src.add_argument("--selftest", action="store_true")
    src.add_argument("--checkpoint", help="a training checkpoint: exported first (needs the model-side factory)")
    src.add_argument("--model", help="SIZE[:VARIANT]: UniTacVLA with random weights, exported first")
    ap.add_argument("--symbolic-batch", action="store_true", help="--model: also export the symbolic-batch variant")
    ap.add_argument(
        "--flow-steps",
        type=int,
        default=None,
        help="--model / --checkpoint: Euler steps of the action flow in the exported chunk (default: the model's)",
    )
    ap.add_argument(
        "--attention",
        choices=("xla", "cudnn"),
        default="xla",
        help="--model / --checkpoint: the exported chunk's attention kernel (cudnn: CUDA-only artefact)",
    )
    ap.add_argument(
        "--platforms",
        default=None,
        help="--model / --checkpoint: platforms to lower for (default cpu,cuda; cuda with --attention "
        "cudnn). A multi-platform export wraps each dot in a platform `case`; cuda alone has none",
    )
    add_compile_options(ap, scope="--model / --checkpoint: ")
    ap.add_argument("--keep-artifact", default=None, help="build the artefact here (kept) instead of a temp dir")
    ap.add_argument(
        "--iters",
        type=int,
        default=2000,
        help="controller steps timed (a p99 needs well over 100 calls; 2000 take ~2 s on a GPU)",
    )
    ap.add_argument("--chunk-iters", type=int, default=200, help="chunk calls timed")
    ap.add_argument("--loop-seconds", type=float, default=10.0)
    ap.add_argument("--robot", default="static", help="static | sim:TASK")
    ap.add_argument("--server", action="store_true", help="also time the policy server's round trip (tcp, websocket)")
    ap.add_argument(
        "--controller-platform",
        default=None,
        help="run the controller on this backend (e.g. cpu) while the chunk runs on the default one",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    sim_robot = None
    if args.robot.startswith("sim:"):
        from unitac_jax.runtime.sim_robot import SimRobot

        sim_robot = SimRobot(args.robot[4:])
    elif args.robot != "static":
        raise SystemExit(f"--robot must be 'static' or 'sim:TASK', got {args.robot!r}")
    t0 = time.time()
    artifact, temp_root = args.artifact, None
    if artifact is None:
        if not args.keep_artifact:  # removed at the end: a pi05 artefact is several GB
            temp_root = tempfile.mkdtemp(prefix="bench_runtime_")
        dest = args.keep_artifact or os.path.join(temp_root, "artifact")
        artifact = build_artifact(args, dest, sim_robot)
    build_s = time.time() - t0
    policy = load_artifact(artifact, controller_platform=args.controller_platform)
    t = time.time()
    policy.warmup()
    warmup_s = time.time() - t

    try:  # loose bounds: a GPU (TF32 matmuls) re-running a CPU-made reference differs by more than fp32 rounding
        reference = {"max_abs_diff": policy.check_reference(atol=1e-2, rtol=1e-2)}
    except Exception as e:  # noqa: BLE001 — reported, not fatal: the timings are still meaningful
        reference = {"error": str(e)}

    ex = policy.example_inputs(1, seed=1)
    chunk = policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
    step = np.zeros((1,), np.int32)
    chunk_times = _time(lambda: policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"]), args.chunk_iters)
    control_times = _time(
        lambda: policy.control(chunk["actions"], chunk["future_latents"], ex["obs"]["tactile"], step), args.iters
    )
    # The control loop's own path: the chunk staged once on the controller's device, only the tactile frame
    # copied per call (Policy.stage_for_control).
    staged = policy.stage_for_control(chunk["actions"], chunk["future_latents"])
    staged_times = _time(
        lambda: policy.control(staged.actions, staged.future_latents, ex["obs"]["tactile"], staged.step_indices[0]),
        args.iters,
    )

    # Where the controller's time goes, against controller_step (the whole Policy.control: schema checks, copies
    # both ways, the wait for the result): the exported call alone with its inputs already on the device, and
    # the same call with numpy inputs (host-to-device copies, no read-back).
    ctrl = policy._variant("controller", 1)
    host_args = (
        np.asarray(chunk["actions"], np.float32),
        np.asarray(chunk["future_latents"], np.float32),
        np.asarray(ex["obs"]["tactile"], np.float32),
        step,
    )
    dev_args = jax.device_put(host_args, ctrl.device)
    # ctrl._call: the plain jit of the exported call, its outputs in device memory (whatever Policy.control uses)
    plain = lambda *a: ctrl._call(ctrl.params, *a)
    breakdown = {
        "exported_call_device_inputs": _percentiles(_time(lambda: jax.block_until_ready(plain(*dev_args)), args.iters)),
        # the same plus the read-back of the action to numpy (what a caller needs to send it to the arm)
        "exported_call_device_inputs_read_back": _percentiles(_time(lambda: np.asarray(plain(*dev_args)), args.iters)),
        "exported_call_numpy_inputs": _percentiles(_time(lambda: jax.block_until_ready(plain(*host_args)), args.iters)),
    }
    # The program writing its output straight to pinned host memory (XLA's host memory kind), so the read-back
    # is not a separate device-to-host transfer: what Policy.control does on a GPU (controller_host_output).
    # Built here on any backend (load_artifact turns it on only where the device has pinned host memory).
    pinned = ExportedFunction(ctrl.exported, ctrl.params, ctrl.device, host_output=True)
    np.asarray(pinned(*dev_args))
    if pinned.host_output:
        breakdown["exported_call_device_inputs_pinned_host_output_read_back"] = _percentiles(
            _time(lambda: np.asarray(pinned(*dev_args)), args.iters)
        )
    else:
        breakdown["pinned_host_output_error"] = pinned.host_output_error

    # The same split for the chunk: Policy.chunk (schema checks, numpy inputs copied in, outputs read back)
    # against the bare exported call with its inputs already on the device.
    chunk_var = policy._variant("chunk", 1)
    chunk_host_args = (
        {k: np.asarray(ex["obs"][k], dtype) for k, (_, dtype) in policy.obs_spec.shapes().items()},
        np.asarray(ex["instruction_ids"], np.int32),
        np.asarray(ex["rng"]),
    )
    chunk_dev_args = jax.device_put(chunk_host_args, chunk_var.device)
    bare_chunk = lambda *a: chunk_var._call(chunk_var.params, *a)
    chunk_breakdown = {
        "exported_call_device_inputs": _percentiles(
            _time(lambda: jax.block_until_ready(bare_chunk(*chunk_dev_args)), args.chunk_iters), goal_ms=20.0
        ),
        "exported_call_device_inputs_read_back": _percentiles(
            _time(lambda: {k: np.asarray(v) for k, v in bare_chunk(*chunk_dev_args).items()}, args.chunk_iters),
            goal_ms=20.0,
        ),
        "exported_call_numpy_inputs": _percentiles(
            _time(lambda: jax.block_until_ready(bare_chunk(*chunk_host_args)), args.chunk_iters), goal_ms=20.0
        ),
    }
    # and with its outputs written to pinned host memory (what Policy.chunk does where the device has it)
    pinned_chunk = ExportedFunction(chunk_var.exported, chunk_var.params, chunk_var.device, host_output=True)
    jax.block_until_ready(pinned_chunk(*chunk_dev_args))
    if pinned_chunk.host_output:
        chunk_breakdown["exported_call_device_inputs_pinned_host_output_read_back"] = _percentiles(
            _time(lambda: {k: np.asarray(v) for k, v in pinned_chunk(*chunk_dev_args).items()}, args.chunk_iters),
            goal_ms=20.0,
        )
    else:
        chunk_breakdown["pinned_host_output_error"] = pinned_chunk.host_output_error

    server = {}
    if args.server:
        from unitac_jax.runtime.client import PolicyClient
        from unitac_jax.runtime.server import PolicyServer, websockets_available

        for transport in ["tcp"] + (["websocket"] if websockets_available() else []):
            with PolicyServer(policy, transport=transport) as srv, PolicyClient(srv.url) as c:
                rtt = _time(
                    lambda: c.control(chunk["actions"], chunk["future_latents"], ex["obs"]["tactile"], step), args.iters
                )
                server[transport] = {"control_round_trip": _percentiles(rtt)}

    robot = sim_robot if sim_robot is not None else StaticObservationRobot(policy)
    ids = np.arange(1, policy.instruction_len + 1, dtype=np.int32)
    report = run_control_loop(policy, robot, ids, LoopConfig(duration_s=args.loop_seconds))

    try:
        load = os.getloadavg()
    except OSError:
        load = None
    result = {
        "device": device_name(),
        "platform": jax.devices()[0].platform,
        "jax": jax.__version__,
        "python": sys.version.split()[0],
        "load_average_1_5_15": load,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "model_name": policy.model_name,
        "inference": policy.manifest.get("inference", {}),
        "export_platforms": policy.manifest["jax_export"]["platforms"],
        "function_devices": policy.devices,
        "host_output": {"chunk": policy.chunk_host_output, "controller": policy.controller_host_output},
        "artifact": os.path.abspath(artifact) if args.artifact else "built for this run",
        "obs_spec": {"image_hw": list(policy.obs_spec.image_hw), "tactile_hw": list(policy.obs_spec.tactile_hw)},
        "action_horizon": policy.action_horizon,
        "params": {n: f["n_params"] for n, f in policy.manifest["functions"].items()},
        "param_arrays": {n: len(fn["batch1"].params) for n, fn in policy._functions.items()},
        "build_s": build_s,
        "warmup_compile_s": warmup_s,
        "reference_check": reference,
        "artifact_warnings": policy.warnings,
        "batch": 1,
        "chunk_fn": _percentiles(chunk_times, goal_ms=20.0),  # Policy.chunk: numpy in, numpy out
        "chunk_breakdown": chunk_breakdown,
        "controller_step": _percentiles(control_times),  # numpy inputs (all four copied every call)
        "controller_step_staged": _percentiles(staged_times),  # the loop's path: only the tactile frame copied
        "controller_breakdown": breakdown,
        "controller_host_output": policy.controller_host_output,
        "controller_host_output_error": ctrl.host_output_error,
        "server": server,
        "loop": {"robot": args.robot, **report.to_dict()},
        "goals_h100": {"controller_step_p99_ms": 1.0, "chunk_p99_ms_pi05": 20.0, "chunk_period_ms": 500.0},
    }
    out = args.out or os.path.join(
        os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
        "results",
        "bench_runtime",
        f"bench_runtime_{result['platform']}.json",
    )
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=1)
    print(
        json.dumps(
            {k: result[k] for k in ("device", "model_name", "chunk_fn", "controller_step", "controller_step_staged")},
            indent=1,
        )
    )
    c, k, st = result["chunk_fn"], result["controller_step"], result["controller_step_staged"]
    print(
        f"[{result['model_name']} on {result['device']}] chunk p50 {c['p50_ms']:.2f} ms p99 {c['p99_ms']:.2f} ms "
        f"(n={c['n']}); controller p50 {k['p50_ms']:.3f} ms p99 {k['p99_ms']:.3f} ms (n={k['n']}), staged chunk "
        f"p50 {st['p50_ms']:.3f} ms p99 {st['p99_ms']:.3f} ms"
    )
    print(
        f"loop: {report.ticks} ticks, overruns {report.overruns}, missed {report.missed_ticks}, start jitter "
        f"p50 {report.start_jitter_ms['p50']:.3f} ms p99 {report.start_jitter_ms['p99']:.3f} ms, controller in loop "
        f"p99 {report.controller_ms['p99']:.3f} ms (while a chunk computes: "
        f"{report.controller_ms_chunk_in_flight['p99']:.3f} ms, n={report.controller_ms_chunk_in_flight['n']}; "
        f"otherwise {report.controller_ms_chunk_idle['p99']:.3f} ms), chunk in loop p99 "
        f"{report.chunk_latency_ms['p99']:.2f} ms; functions on {policy.devices}; wrote {out}"
    )
    if temp_root is not None:
        shutil.rmtree(temp_root, ignore_errors=True)
    return result


if __name__ == "__main__":
    main()
