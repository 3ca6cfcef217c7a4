"""Where a stage-1 training step's memory goes: compile (never run) jit(value_and_grad(stage1_loss)) with
abstract parameters and batch, and read XLA's `memory_analysis()` of the compiled program.

    python -m experiments.probes.probe_memory --size paper --batch 2 --variants vision_only,abl_tcot,abl_coarse,unitac \
        --out experiments/results/probe_memory/probe_memory_paper_cpu.json

Nothing is allocated beyond what the compiler itself needs, so paper size can be probed on a laptop.  The
ablation ladder switches one component on at a time (vision-only backbone → + tactile tokens and T-CoT head →
+ coarse predictor and the VMAE over the future fields → + fine DiT = the full model), so the differences
between rows attribute the step's temporary memory to the components.  `--mode forward` compiles the loss
alone (no backward); `--mode train` a whole AdamW step with parameters and moments donated; `--fsdp N`
shards parameters and moments over N devices (N fake host devices on CPU) and gives per-device figures.  The figures are the compiling backend's: XLA:CPU and XLA:GPU fuse, schedule and
rematerialise differently, so compare rows of one backend only, and treat CPU rows as an attribution, not as a
GPU memory prediction.
"""

# ruff: noqa: E402 (the fake device count must be set before jax is imported)
from __future__ import annotations

import os
import sys


def _fake_devices_for_fsdp(argv) -> None:
    """--fsdp N on CPU needs N host devices, which XLA reads from its flags before jax starts."""
    for i, a in enumerate(argv):
        n = (
            a.split("=", 1)[1]
            if a.startswith("--fsdp=")
            else (argv[i + 1] if a == "--fsdp" and i + 1 < len(argv) else None)
        )
        if n is not None and int(n) > 1:  # only the CPU platform reads it, so it is harmless on a GPU
            os.environ["XLA_FLAGS"] = (
                os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={int(n)}"
            ).strip()


_fake_devices_for_fsdp(sys.argv[1:])

import argparse
import json
import time

import jax
import numpy as np
import optax

from unitac_jax.models.unitac import UniTacVLA, abstract_params, dummy_batch
from unitac_jax.models.variants import make_variant
from unitac_jax.training import mesh as mesh_lib
from unitac_jax.training.config import OptimConfig
from unitac_jax.training.steps import make_optimizer

GIB = 1024**3


def _bytes(tree) -> int:
    return int(sum(np.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)))


def probe(variant: str, size: str, batch: int, mode: str, fsdp: int = 1, donate: bool = True) -> dict:
    """mode: "forward" (the loss), "grad" (loss and gradients) or "train" (a whole AdamW step, parameters
    and moments donated, as the trainer runs it). fsdp > 1 shards parameters (and moments) over that many
    devices (`training.mesh.param_shardings`) and the batch over all; the figures are then per device."""
    cfg = make_variant(variant, size)
    model = UniTacVLA(cfg)
    params = abstract_params(cfg)
    abstract_batch = jax.eval_shape(lambda: dummy_batch(cfg, batch))
    key = jax.ShapeDtypeStruct((2,), np.uint32)

    def loss(p, b, k):
        return model.apply(p, b, k, method=UniTacVLA.stage1_loss)

    tx = make_optimizer(OptimConfig(), 1000)
    opt_state = jax.eval_shape(tx.init, params)

    def train(p, o, b, k):
        (value, _), grads = jax.value_and_grad(loss, has_aux=True)(p, b, k)
        updates, o = tx.update(grads, o, p)
        return optax.apply_updates(p, updates), o, value

    args = (params, abstract_batch, key) if mode != "train" else (params, opt_state, abstract_batch, key)
    fn = {"forward": loss, "grad": jax.value_and_grad(loss, has_aux=True), "train": train}[mode]
    jit_kw = {"donate_argnums": (0, 1)} if mode == "train" and donate else {}
    if fsdp > 1:
        mesh = mesh_lib.make_mesh(fsdp, jax.devices()[:fsdp])
        p_sh = mesh_lib.param_shardings(params, mesh)
        b_sh = jax.tree.map(lambda _: mesh_lib.batch_sharding(mesh), abstract_batch)
        rep = mesh_lib.replicated(mesh)
        if mode == "train":
            o_sh = mesh_lib.param_shardings(opt_state, mesh)
            jit_kw.update(in_shardings=(p_sh, o_sh, b_sh, rep), out_shardings=(p_sh, o_sh, rep))
        else:
            jit_kw.update(in_shardings=(p_sh, b_sh, rep))
    t0 = time.perf_counter()
    compiled = jax.jit(fn, **jit_kw).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    row = {
        "variant": variant,
        "size": size,
        "batch": batch,
        "mode": mode,
        "fsdp": fsdp,
        "backend": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        "compile_s": round(compile_s, 1),
        "param_bytes": _bytes(params),
        "batch_bytes": _bytes(abstract_batch),
        "optimizer_state_bytes": _bytes(opt_state) if mode == "train" else 0,
        "donated": mode == "train" and donate,
    }
    for name in (
        "temp_size_in_bytes",
        "argument_size_in_bytes",
        "output_size_in_bytes",
        "alias_size_in_bytes",
        "generated_code_size_in_bytes",
    ):
        row[name] = int(getattr(mem, name, -1)) if mem is not None else None
    if mem is not None:
        row["temp_gib"] = round(row["temp_size_in_bytes"] / GIB, 3)
        row["total_gib"] = round(
            (
                row["temp_size_in_bytes"]
                + row["argument_size_in_bytes"]
                + row["output_size_in_bytes"]
                - row["alias_size_in_bytes"]
            )
            / GIB,
            3,
        )
    return row


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="paper")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--variants", default="vision_only,abl_tcot,abl_coarse,unitac")
    ap.add_argument("--mode", choices=("grad", "forward", "train"), default="grad")
    ap.add_argument(
        "--fsdp",
        type=int,
        default=1,
        help="shard parameters over this many devices (fake CPU "
        "devices when run on CPU); memory figures are per device",
    )
    ap.add_argument(
        "--no-donate",
        action="store_true",
        help="--mode train without donating parameters and "
        "moments: old and new train state are both alive, as in a step jitted without donate_argnums",
    )
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    rows = []
    for v in a.variants.split(","):
        row = probe(v, a.size, a.batch, a.mode, a.fsdp, donate=not a.no_donate)
        rows.append(row)
        print(
            json.dumps(
                {
                    k: row[k]
                    for k in ("variant", "batch", "mode", "fsdp", "compile_s", "temp_gib", "total_gib")
                    if k in row
                }
            ),
            flush=True,
        )
        if a.out:  # after every row, so an interrupted probe keeps what it compiled
            os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
            with open(a.out, "w") as f:
                json.dump({"command": " ".join(sys.argv), "jax": jax.__version__, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
