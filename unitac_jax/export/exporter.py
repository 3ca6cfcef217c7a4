"""Serialise PolicyFunctions into a runtime artefact with `jax.export` (layout: docs/RUNTIME.md).

Each function is exported once per batch variant — batch 1 and, where shape polymorphism lowers, a symbolic
batch ``b`` — and for all requested platforms in one serialisation (multi-platform lowering). Parameters are
arguments of the exported functions, never constants: the exporter wraps each function so it takes a flat
``{path: array}`` dict, and writes those arrays to a raw ``.bin`` file with a JSON index (dtype, shape,
offset). The runtime therefore needs no pytree registry, no pickle and no Flax to feed them back.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import platform as _platform
import shutil
import sys
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import export as jax_export

import unitac_jax
from unitac_jax import schema
from unitac_jax.export.policy_fns import PolicyFunctions, check_policy_outputs

FORMAT = "unitac_jax.runtime-artifact"
FORMAT_VERSION = 1
DEFAULT_PLATFORMS = ("cpu", "cuda")
PARAM_ALIGN = 64  # bytes; lets np.frombuffer views be aligned for any dtype
TOKENIZER_TYPE = "unitac_jax.SimTokenizer"  # the one tokenizer format the runtime reads (runtime/tokenizer.py)


class ExportError(RuntimeError):
    """Export failed; the message names the function, the variant and what to change."""


def _keystr(path) -> str:
    return jax.tree_util.keystr(path, simple=True, separator="/")


def flatten_params(params: Any) -> tuple[dict[str, np.ndarray], Callable[[dict], Any]]:
    """Flat {path: array} view of a params pytree, and the inverse used inside the traced wrapper."""
    leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(params)
    paths = [_keystr(p) for p, _ in leaves_with_path]
    if len(set(paths)) != len(paths):
        raise ExportError("params pytree has two leaves with the same key path; give every leaf a unique name")
    flat = {p: np.asarray(v) for p, (_, v) in zip(paths, leaves_with_path)}

    def unflatten(flat_in: dict) -> Any:
        return jax.tree_util.tree_unflatten(treedef, [flat_in[p] for p in paths])

    return flat, unflatten


def write_params(flat: dict[str, np.ndarray], bin_path: str, index_path: str) -> None:
    entries, offset = [], 0
    with open(bin_path, "wb") as f:
        for path in sorted(flat):
            arr = np.ascontiguousarray(flat[path])
            pad = (-offset) % PARAM_ALIGN
            f.write(b"\0" * pad)
            offset += pad
            data = arr.tobytes()
            f.write(data)
            entries.append(
                {
                    "path": path,
                    "dtype": jnp.dtype(arr.dtype).name,
                    "shape": list(arr.shape),
                    "offset": offset,
                    "nbytes": len(data),
                }
            )
            offset += len(data)
    with open(index_path, "w") as f:
        json.dump({"total_bytes": offset, "leaves": entries}, f, indent=1)


def _sds(shape, dtype) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(tuple(shape), jnp.dtype(dtype))


def _input_specs(pf: PolicyFunctions, batch: Any) -> dict[str, dict[str, jax.ShapeDtypeStruct]]:
    shapes = pf.obs_spec.shapes()
    obs = {k: _sds((batch, *s), d) for k, (s, d) in shapes.items()}
    tactile_shape, _ = shapes["tactile"]
    return {
        "chunk": {
            "obs": obs,
            "instruction_ids": _sds((batch, pf.instruction_len), np.int32),
            "rng": _sds((2,), np.uint32),
        },
        "controller": {
            "base_chunk": _sds((batch, pf.action_horizon, schema.ACTION_DIM), np.float32),
            "future_latents": _sds((batch, pf.tactile_horizon, pf.latent_dim), np.float32),
            "tactile": _sds((batch, *tactile_shape), np.float32),
            "step_idx": _sds((batch,), np.int32),
        },
    }


def _dims(shape) -> list:
    return [d if isinstance(d, int) else str(d) for d in shape]  # symbolic dims as their name, e.g. "b"


def _describe(tree: Any) -> list[dict]:
    return [
        {"name": _keystr(path), "shape": _dims(leaf.shape), "dtype": jnp.dtype(leaf.dtype).name}
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]
    ]


# Elements each packed piece starts on (pack_params): 128 is 256 bytes of bf16, so no piece is misaligned for
# vector loads.
PACK_ALIGN = 128


def pack_params(flat: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], list[dict], Callable[[dict], dict]]:
    """{path: array} -> ({"packed_<dtype>": 1-D buffer}, layout, unpack): every array of one dtype in one buffer,
    each piece starting at a multiple of PACK_ALIGN elements. `unpack` (traced inside the exported function)
    slices the buffers back into {path: array} with static offsets.

    Why: a call's host cost grows with its argument count (host dispatch per array), and at the
    30 Hz controller's size that cost is comparable to its GPU work (docs/RUNTIME.md)."""
    layout, sizes, dtypes = [], {}, {}
    for path in sorted(flat):
        arr = flat[path]
        name = f"packed_{jnp.dtype(arr.dtype).name}"
        start = sizes.get(name, 0)
        start += (-start) % PACK_ALIGN
        layout.append(
            {
                "path": path,
                "buffer": name,
                "offset": start,
                "shape": list(arr.shape),
                "dtype": jnp.dtype(arr.dtype).name,
            }
        )
        sizes[name], dtypes[name] = start + arr.size, arr.dtype
    buffers = {name: np.zeros(size, dtypes[name]) for name, size in sizes.items()}
    for e in layout:
        a = np.asarray(flat[e["path"]])
        buffers[e["buffer"]][e["offset"] : e["offset"] + a.size] = a.reshape(-1)

    def unpack(packed: dict) -> dict:
        return {
            e["path"]: jax.lax.slice(
                packed[e["buffer"]], (e["offset"],), (e["offset"] + int(np.prod(e["shape"], dtype=np.int64)),)
            ).reshape(e["shape"])
            for e in layout
        }

    return buffers, layout, unpack


def _flat_wrappers(pf: PolicyFunctions, packed: Sequence[str] = ()):
    """{name: (fn(flat_params, *inputs), flat_params, packing layout or None)}; the functions named in `packed`
    take their parameters as pack_params' few buffers instead of one array per leaf."""
    chunk_flat, chunk_unflatten = flatten_params(pf.chunk_params)
    ctrl_flat, ctrl_unflatten = flatten_params(pf.controller_params)
    layouts = {"chunk": None, "controller": None}
    read = {"chunk": lambda p: p, "controller": lambda p: p}
    flats = {"chunk": chunk_flat, "controller": ctrl_flat}
    for name in packed:  # export_policy has checked the names
        flats[name], layouts[name], read[name] = pack_params(flats[name])

    def chunk(params, obs, instruction_ids, rng):
        return pf.chunk_fn(chunk_unflatten(read["chunk"](params)), obs, instruction_ids, rng)

    def controller(params, base_chunk, future_latents, tactile, step_idx):
        return pf.controller_fn(
            ctrl_unflatten(read["controller"](params)), base_chunk, future_latents, tactile, step_idx
        )

    return {
        "chunk": (chunk, flats["chunk"], layouts["chunk"]),
        "controller": (controller, flats["controller"], layouts["controller"]),
    }


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _serialization_version() -> int | None:
    try:  # private constant; recorded for diagnosis only, never relied upon
        from jax._src.export import serialization

        return int(serialization._SERIALIZATION_VERSION)
    except Exception:
        return None


# jax's custom-call targets for cuDNN's fused attention, forward pass (jax/_src/cudnn/fused_attention_stablehlo.py).
_CUDNN_ATTENTION_TARGETS = ("__cudnn$fmhaSoftmax", "__cudnn$fmhaScaleBiasSoftmax")


def export_policy(
    pf: PolicyFunctions,
    out_dir: str,
    platforms: Sequence[str] = DEFAULT_PLATFORMS,
    symbolic_batch: bool = True,
    overwrite: bool = False,
    check_atol: float = 1e-5,
    check_rtol: float = 1e-5,
    packed_params: Sequence[str] = (),
    tokenizer: Mapping | None = None,
    instructions: Mapping[str, str] | None = None,
    instruction_vocab_size: int | None = None,
    execute_steps: int = schema.STEPS_PER_CHUNK,
) -> dict:
    """Write the artefact for ``pf`` to ``out_dir`` and return its manifest.

    ``execute_steps`` (1 .. the action horizon) is the number of control steps the runtime executes from each
    chunk before it requests the next: the manifest's ``rates.steps_per_chunk``, with ``rates.chunk_hz`` =
    control_hz / execute_steps, the cadence the policy was evaluated at (``--model.execute_steps``).

    ``packed_params`` names functions ("controller", "chunk") whose parameters are stored and passed as one
    buffer per dtype (`pack_params`; the manifest's ``packed_params`` holds each leaf's place) instead of one
    array per leaf: fewer arguments per call for the runtime to dispatch.

    After writing, every exported variant is deserialised and run on example inputs (on this host's platform)
    and compared with the in-process functions; a mismatch above ``check_atol + check_rtol * max|output|`` fails
    the export.
    Those inputs and the in-process outputs are stored as ``reference_io.npz`` so a deployment can re-check.

    ``tokenizer`` (the run's SimTokenizer as its JSON dict, `SimTokenizer.to_json`) is written as tokenizer.json,
    with ``instructions`` ({task: instruction text}) in the manifest, so the robot side turns an instruction into
    the chunk function's ids with the training encoding (`unitac_jax.runtime.tokenizer`).
    ``instruction_vocab_size`` (ids the model's text embedding covers) goes into schema.json; the runtime then
    refuses instruction ids outside it rather than letting the model clamp them.
    """
    platforms = tuple(platforms)
    if not platforms:
        raise ExportError("platforms is empty; pass e.g. ('cpu', 'cuda')")
    if not isinstance(execute_steps, (int, np.integer)) or not 1 <= execute_steps <= pf.action_horizon:
        raise ExportError(
            f"execute_steps={execute_steps!r}: must be an integer from 1 to the action horizon {pf.action_horizon} "
            "(past the chunk's end there is no planned action to execute)"
        )
    unknown = set(packed_params) - {"chunk", "controller"}
    if unknown:  # before anything is written
        raise ExportError(f"packed_params: unknown function(s) {sorted(unknown)}; choose from 'chunk', 'controller'")
    disabled_checks = ()
    if pf.inference.get("attention_impl", "xla") == "cudnn":
        if platforms != ("cuda",):
            raise ExportError(
                f"a chunk function with cuDNN attention runs on CUDA only; export it with "
                f"platforms=('cuda',) (--platforms cuda), not {platforms}"
            )
        # jax.export refuses custom calls without a compatibility guarantee; cuDNN's fused attention is one. The
        # manifest's jax version window is what keeps such an artefact to the jax that wrote it.
        disabled_checks = tuple(jax_export.DisabledSafetyCheck.custom_call(t) for t in _CUDNN_ATTENTION_TARGETS)
    if tokenizer is not None and (
        not isinstance(tokenizer, Mapping)
        or tokenizer.get("type") != TOKENIZER_TYPE
        or not isinstance(tokenizer.get("tokens"), list)
    ):
        kind = tokenizer.get("type") if isinstance(tokenizer, Mapping) else None
        raise ExportError(
            f"tokenizer must be a {TOKENIZER_TYPE} JSON dict (SimTokenizer.to_json), got "
            f"{type(tokenizer).__name__} of type {kind!r}"
        )
    if (
        tokenizer is not None
        and instruction_vocab_size is not None
        and len(tokenizer["tokens"]) > instruction_vocab_size
    ):
        raise ExportError(
            f"the tokenizer has {len(tokenizer['tokens'])} tokens, more than the model's text vocabulary "
            f"({instruction_vocab_size}): its ids would not all reach the model"
        )
    if os.path.exists(out_dir) and os.listdir(out_dir):
        if not overwrite:
            raise ExportError(f"{out_dir} exists and is not empty; pass overwrite=True (--overwrite) or another --out")
        shutil.rmtree(out_dir)
    os.makedirs(out_dir, exist_ok=True)

    wrappers = _flat_wrappers(pf, tuple(packed_params))
    files: list[str] = []
    functions: dict[str, Any] = {}
    calling_conventions = set()
    ex = pf.example_inputs(batch=1, seed=1)
    ex_args = {
        "chunk": (ex["obs"], ex["instruction_ids"], ex["rng"]),
        "controller": (ex["base_chunk"], ex["future_latents"], ex["tactile"], ex["step_idx"]),
    }
    reference: dict[str, np.ndarray] = {}
    sym_batch = jax_export.symbolic_shape("b")[0] if symbolic_batch else None

    for name, (fn, flat, layout) in wrappers.items():
        param_file = f"{name}_params"
        write_params(flat, os.path.join(out_dir, param_file + ".bin"), os.path.join(out_dir, param_file + ".json"))
        files += [param_file + ".bin", param_file + ".json"]
        param_specs = {p: _sds(v.shape, v.dtype) for p, v in flat.items()}
        jitted = jax.jit(fn)
        expected = jitted(flat, *ex_args[name])
        if name == "chunk":
            check_policy_outputs(expected, 1, pf.action_horizon, pf.tactile_horizon, pf.latent_dim, "chunk_fn")
        else:
            schema.check_action(expected, batch_dims=1, where="controller_fn output")
        variants = {}
        for variant, batch in (("batch1", 1), ("batchN", sym_batch)):
            if batch is None:
                continue
            in_specs = _input_specs(pf, batch)[name]
            try:
                exp = jax_export.export(jitted, platforms=platforms, disabled_checks=disabled_checks)(
                    param_specs, *in_specs.values()
                )
            except Exception as e:  # noqa: BLE001 — symbolic batch may legitimately fail to lower
                if variant == "batchN":
                    variants[variant] = {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"}
                    continue
                raise ExportError(
                    f"exporting {name} ({variant}) for platforms {platforms} failed: {e}. If a "
                    f"platform cannot be lowered here, export with fewer --platforms."
                ) from e
            fname = f"{name}_{variant}.jaxexport"
            with open(os.path.join(out_dir, fname), "wb") as f:
                f.write(exp.serialize())
            files.append(fname)
            calling_conventions.add(exp.calling_convention_version)
            # Round trip: the bytes on disk, not the in-memory object, must reproduce the in-process output.
            with open(os.path.join(out_dir, fname), "rb") as f:
                back = jax_export.deserialize(bytearray(f.read()))
            got = back.call(flat, *ex_args[name])
            pairs = list(zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(expected)))
            diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in pairs)
            scale = max(float(np.max(np.abs(np.asarray(b)))) for _, b in pairs)
            if not diff <= check_atol + check_rtol * scale:
                raise ExportError(
                    f"{name} ({variant}): deserialised function differs from the in-process one by "
                    f"{diff:g} (> {check_atol:g} + {check_rtol:g} x {scale:g})"
                )
            variants[variant] = {
                "file": fname,
                "batch": batch if isinstance(batch, int) else str(batch),
                "inputs": _describe(in_specs),
                "outputs": _describe(jax.tree_util.tree_unflatten(exp.out_tree, exp.out_avals))
                if name == "chunk"
                else [
                    {
                        "name": "action",
                        "shape": _dims(exp.out_avals[0].shape),
                        "dtype": jnp.dtype(exp.out_avals[0].dtype).name,
                    }
                ],
                "export_check_max_abs_diff": diff,
            }
        functions[name] = {
            "params": param_file,
            "variants": variants,
            "n_params": int(sum(np.prod(e["shape"], dtype=np.int64) for e in layout))
            if layout
            else int(sum(v.size for v in flat.values())),
        }
        if layout:
            functions[name]["packed_params"] = layout
        reference.update(_reference_entries(name, ex_args[name], expected))

    np.savez(os.path.join(out_dir, "reference_io.npz"), **reference)
    tokenizer_info = None
    if tokenizer is not None:
        with open(os.path.join(out_dir, "tokenizer.json"), "w", encoding="utf-8") as f:
            json.dump(dict(tokenizer), f, ensure_ascii=False, indent=0)
        files.append("tokenizer.json")
        # The encoding training uses for instructions (policy.text.encode_texts): <bos> text <eos>, right-padded
        # with <pad> to instruction_len.
        tokenizer_info = {
            "file": "tokenizer.json",
            "type": TOKENIZER_TYPE,
            "add_bos": True,
            "add_eos": True,
            "padding": "right",
            "instructions": dict(instructions or {}),
        }
    files.append("reference_io.npz")
    with open(os.path.join(out_dir, "norm_stats.json"), "w") as f:
        json.dump(pf.norm_stats, f, indent=1, sort_keys=True)
    files.append("norm_stats.json")
    with open(os.path.join(out_dir, "schema.json"), "w") as f:
        json.dump(schema_dict(pf, instruction_vocab_size), f, indent=1, sort_keys=True)
    files.append("schema.json")

    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_name": pf.model_name,
        "inference": dict(pf.inference),
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "exported_by": {
            "unitac_jax": unitac_jax.__version__,
            "jax": jax.__version__,
            "jaxlib": getattr(__import__("jaxlib"), "__version__", None),
            "python": sys.version.split()[0],
            "host": _platform.platform(),
        },
        "jax_export": {
            "platforms": list(platforms),
            "calling_convention_version": max(calling_conventions),
            "serialization_version": _serialization_version(),
        },
        "rates": chunk_rates(int(execute_steps)),
        "functions": functions,
        "tokenizer": tokenizer_info,
        "files": {
            fn: {"sha256": sha256_file(os.path.join(out_dir, fn)), "bytes": os.path.getsize(os.path.join(out_dir, fn))}
            for fn in sorted(files)
        },
    }
    with open(os.path.join(out_dir, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=1)
    write_manifest_hash(out_dir)
    return manifest


def chunk_rates(execute_steps: int) -> dict:
    """The manifest's "rates": the 30 Hz control rate, `execute_steps` control steps executed per chunk
    ("steps_per_chunk") and the chunk rate that makes (an int where it divides evenly, as 2 Hz does)."""
    hz = schema.CONTROL_HZ / execute_steps
    return {
        "chunk_hz": int(hz) if hz == int(hz) else round(hz, 6),
        "control_hz": schema.CONTROL_HZ,
        "steps_per_chunk": execute_steps,
    }


MANIFEST_HASH_FILE = "manifest.sha256"


def write_manifest_hash(out_dir: str) -> None:
    """manifest.sha256 beside manifest.json, in `sha256sum` format (so `sha256sum -c manifest.sha256` checks it):
    the manifest holds every other file's hash, and this one covers the manifest itself."""
    digest = sha256_file(os.path.join(out_dir, "manifest.json"))
    with open(os.path.join(out_dir, MANIFEST_HASH_FILE), "w") as f:
        f.write(f"{digest}  manifest.json\n")


_ARG_NAMES = {
    "chunk": ("obs", "instruction_ids", "rng"),
    "controller": ("base_chunk", "future_latents", "tactile", "step_idx"),
}


def _reference_entries(name: str, args: tuple, out: Any) -> dict[str, np.ndarray]:
    """Flat, self-describing keys: 'chunk.in.obs.images', 'chunk.out.actions', 'controller.out.action'."""
    entries = {}
    for arg_name, arg in zip(_ARG_NAMES[name], args):
        if isinstance(arg, dict):
            entries.update({f"{name}.in.{arg_name}.{k}": np.asarray(v) for k, v in arg.items()})
        else:
            entries[f"{name}.in.{arg_name}"] = np.asarray(arg)
    if isinstance(out, dict):
        entries.update({f"{name}.out.{k}": np.asarray(v) for k, v in out.items()})
    else:
        entries[f"{name}.out.action"] = np.asarray(out)
    return entries


def schema_dict(pf: PolicyFunctions, instruction_vocab_size: int | None = None) -> dict:
    return {
        "obs": {k: {"shape": list(s), "dtype": np.dtype(d).name} for k, (s, d) in pf.obs_spec.shapes().items()},
        "image_hw": list(pf.obs_spec.image_hw),
        "tactile_hw": list(pf.obs_spec.tactile_hw),
        "cameras": list(schema.CAMERAS),
        "pads": list(schema.PADS),
        "tactile_channels": list(schema.TACTILE_CHANNELS),
        "action_dim": schema.ACTION_DIM,
        "proprio_dim": schema.PROPRIO_DIM,
        "action_horizon": pf.action_horizon,
        "tactile_horizon": pf.tactile_horizon,
        "latent_dim": pf.latent_dim,
        "instruction_len": pf.instruction_len,
        "instruction_vocab_size": None if instruction_vocab_size is None else int(instruction_vocab_size),
        "units": {
            "action": "joint-position targets: 7 arm joints (rad) + gripper opening (m), raw (unnormalised)",
            "images": "uint8 RGB",
            "tactile": "raw gel fields (normal, shear_x, shear_y)",
            "proprio": "[q_arm(7), q_gripper(1), qd_arm(7), qd_gripper(1)], raw",
        },
    }


def export_from_checkpoint(
    checkpoint_dir: str,
    out_dir: str,
    step: int | None = None,
    platforms: Sequence[str] = DEFAULT_PLATFORMS,
    overwrite: bool = False,
    num_flow_steps: int | None = None,
    attention_impl: str = "xla",
    kv_cache_align: int = 1,
    flow_unroll: int = 1,
    packed_params: Sequence[str] = (),
    execute_steps: int | None = None,
) -> dict:
    """Checkpoint (unitac_jax.training's Orbax layout) -> artefact, through the model side's factory.
    ``execute_steps``: export_policy's; None takes the training run's ``model.execute_steps`` (15 for
    checkpoints that do not record it).

    Contract with the model side: ``unitac_jax.export.model_policy.make_policy_functions(config, params,
    norm_stats) -> PolicyFunctions``, where ``config`` is the checkpoint's ``config`` asset (the JSON dict
    training saved), ``params`` its ``params`` item restored as saved (nested dicts of arrays), and
    ``norm_stats`` its ``norm_stats`` asset. The returned functions take and return raw units
    (see policy_fns.py: normalisation inside, statistics as arrays in the params). ``num_flow_steps``
    overrides the model's Euler step count for the action flow (the chunk's latency lever, docs/RUNTIME.md);
    ``attention_impl``, ``kv_cache_align`` and ``flow_unroll`` choose how the chunk is compiled (same actions);
    ``packed_params`` is export_policy's.
    """
    from unitac_jax.export.model_policy import make_policy_functions

    config, params, norm_stats = restore_for_export(checkpoint_dir, step)
    pf = make_policy_functions(
        config,
        params,
        norm_stats,
        num_flow_steps=num_flow_steps,
        attention_impl=attention_impl,
        kv_cache_align=kv_cache_align,
        flow_unroll=flow_unroll,
    )
    if not isinstance(pf, PolicyFunctions):
        raise TypeError(f"make_policy_functions returned {type(pf).__name__}, expected PolicyFunctions")
    return export_policy(
        pf,
        out_dir,
        platforms=platforms,
        overwrite=overwrite,
        packed_params=packed_params,
        tokenizer=config.get("tokenizer"),
        instructions=config.get("instructions"),
        instruction_vocab_size=config.get("model", {}).get("backbone", {}).get("text_vocab_size"),
        execute_steps=(
            config.get("train", {}).get("model", {}).get("execute_steps", schema.STEPS_PER_CHUNK)
            if execute_steps is None
            else execute_steps
        ),
    )


def restore_for_export(checkpoint_dir: str, step: int | None = None) -> tuple[dict, Any, dict]:
    """(config, params, norm_stats) of a training checkpoint; params restored as saved, without a target."""
    import orbax.checkpoint as ocp

    if not os.path.isdir(checkpoint_dir):
        raise FileNotFoundError(f"checkpoint directory {checkpoint_dir!r} does not exist")
    mngr = ocp.CheckpointManager(
        os.path.abspath(checkpoint_dir),
        item_handlers={
            "params": ocp.StandardCheckpointHandler(),
            "norm_stats": ocp.JsonCheckpointHandler(),
            "config": ocp.JsonCheckpointHandler(),
        },
    )
    try:
        step = mngr.latest_step() if step is None else step
        if step is None or step not in mngr.all_steps():
            raise FileNotFoundError(
                f"no checkpoint step {step} in {checkpoint_dir}; available: {list(mngr.all_steps())}"
            )
        out = mngr.restore(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardRestore(), norm_stats=ocp.args.JsonRestore(), config=ocp.args.JsonRestore()
            ),
        )
    finally:
        mngr.close()
    return out["config"], out["params"], out["norm_stats"]
