"""Load and check a runtime artefact; run its exported chunk and controller functions.

Imports jax, numpy, the stdlib and ``unitac_jax.schema`` only (no Flax/Optax/Orbax/MuJoCo/MCAP): this is what
runs on the robot computer. The loader refuses an artefact unless every check passes, in this order, and the
`ArtifactError` it raises names the failed check (``err.check``):

  manifest     manifest.json exists
  sha256       manifest.json's hash matches manifest.sha256 (an edited manifest is caught here)
  manifest     manifest.json parses, is this format and a known format_version
  files        every file the manifest lists, and every file the functions need, is present
  sha256       every file's hash matches the manifest (a flipped byte anywhere is caught here)
  jax version  this jax lies in the supported window and can run the artefact's calling convention
  platform     this host's backend (and `controller_platform`'s) is one the artefact was lowered for and present
  schema       schema.json agrees with the exported signatures and, if given, with the expected ObsSpec
  params       the parameter files hold exactly the arrays (shapes, dtypes) the functions take
  deserialize  jax.export can read each function
  signature    the inputs and outputs the manifest declares for each exported variant are the program's own
               (its in_avals/out_avals: shapes and dtypes, field by field)
  schema       schema.json's sizes (instruction_len, action_horizon, tactile_horizon, latent_dim, the tactile
               frame) are those of the programs' inputs and outputs, which the call checks below rely on
  tokenizer    tokenizer.json, where the artefact carries one, is a tokenizer this runtime reads

The hashes catch corruption and accidental edits; they are no signature: whoever can write the artefact can
rewrite a hash too, so keep artefacts where only the deployment can write them.

Calls check their inputs against the schema and raise `unitac_jax.schema.SchemaError` naming the field; that
includes the value ranges the model would otherwise clamp silently (instruction ids within the vocabulary,
``step_idx`` within the chunk).
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import export as jax_export

from unitac_jax import schema
from unitac_jax.runtime.tokenizer import InstructionTokenizer, TokenizerError
from unitac_jax.schema import ObsSpec, SchemaError

FORMAT = "unitac_jax.runtime-artifact"
SUPPORTED_FORMAT_VERSIONS = (1,)
# jax versions that may export and run artefacts: the project's pinned range (pyproject: jax>=0.10,<0.12).
# jax.export itself promises ~6 months of backward and ~1 month of forward compatibility (StableHLO's
# guarantee); the calling-convention check below is jax's own hard limit. Loading an artefact exported by a
# *newer* jax than this one relies on forward compatibility and is reported in Policy.warnings
# (refused with strict=True).
JAX_WINDOW = ((0, 10), (0, 12))  # [min, max)
REQUIRED_FUNCTIONS = ("chunk", "controller")
MANIFEST_HASH_FILE = "manifest.sha256"  # "<sha256 hex>  manifest.json", the format `sha256sum -c` reads
ARG_NAMES = {
    "chunk": ("obs", "instruction_ids", "rng"),
    "controller": ("base_chunk", "future_latents", "tactile", "step_idx"),
}


class ArtifactError(RuntimeError):
    """An artefact failed a load check; ``check`` names which one (see module docstring)."""

    def __init__(self, check: str, message: str):
        self.check = check
        super().__init__(f"artefact check '{check}' failed: {message}")


def _version_tuple(v: str) -> tuple[int, ...]:
    parts = []
    for p in v.split("."):
        digits = "".join(ch for ch in p if ch.isdigit())
        if not digits:
            break
        parts.append(int(digits))
    return tuple(parts)


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_json(path: str, check: str) -> Any:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise ArtifactError(check, f"{os.path.basename(path)} is missing from {os.path.dirname(path)}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ArtifactError(check, f"{os.path.basename(path)} is not valid JSON ({e})") from None


def load_params(directory: str, stem: str) -> dict[str, np.ndarray]:
    """Read ``stem.bin`` with its JSON index into a flat {path: array} dict (zero-copy views of one buffer)."""
    index = _read_json(os.path.join(directory, stem + ".json"), "params")
    with open(os.path.join(directory, stem + ".bin"), "rb") as f:
        buf = f.read()
    if len(buf) != index.get("total_bytes", -1):
        raise ArtifactError("params", f"{stem}.bin has {len(buf)} bytes, its index says {index.get('total_bytes')}")
    flat = {}
    for leaf in index["leaves"]:
        dtype = jnp.dtype(leaf["dtype"])  # jnp.dtype knows bfloat16 and friends (ml_dtypes)
        count = int(np.prod(leaf["shape"], dtype=np.int64))
        if count * dtype.itemsize != leaf["nbytes"] or leaf["offset"] + leaf["nbytes"] > len(buf):
            raise ArtifactError("params", f"{stem}: leaf {leaf['path']!r} has an inconsistent size/offset")
        flat[leaf["path"]] = np.frombuffer(buf, dtype=dtype, count=count, offset=leaf["offset"]).reshape(leaf["shape"])
    return flat


def _jax_platform(platform: str | None) -> str:
    p = platform or jax.default_backend()
    return {"gpu": "cuda"}.get(p, p)


def _has_pinned_host(device: Any) -> bool:
    """An accelerator whose runtime can place outputs in pinned host memory (CUDA has it; the host needs none)."""
    try:
        return device.platform != "cpu" and any(m.kind == "pinned_host" for m in device.addressable_memories())
    except Exception:  # noqa: BLE001 — an older or partial backend without memory kinds: no host output
        return False


class ExportedFunction:
    """One deserialised function with its parameters resident on the device, jitted once per input shape.

    With ``host_output`` the program writes its outputs to pinned host memory, so reading them into numpy is
    not a separate device-to-host transfer. On a GPU that separate read-back is a large share of the 30 Hz
    controller's step and a visible part of the chunk's (docs/RUNTIME.md), so load_artifact turns it on for
    both functions. If the
    backend cannot compile it, the first call falls back to device outputs and `host_output_error` says why.
    """

    def __init__(self, exported: jax_export.Exported, params: dict[str, Any], device: Any, host_output: bool = False):
        self.exported = exported
        self.device = device
        # Resident once: the 30 Hz path moves only its inputs. The committed parameters also pin where jit
        # runs the call: its numpy inputs follow them to this device.
        self.params = jax.device_put(params, device)
        self._call = jax.jit(exported.call)
        self._host_call = None
        self.host_output = False  # True once a call has returned its outputs in pinned host memory
        self.host_output_error: str | None = None
        if host_output:
            from jax.sharding import SingleDeviceSharding

            self._host_call = jax.jit(
                exported.call, out_shardings=SingleDeviceSharding(device, memory_kind="pinned_host")
            )

    def __call__(self, *args):
        if self._host_call is not None:
            try:
                out = self._host_call(self.params, *args)
            except Exception as e:  # noqa: BLE001 — see below
                if self.host_output:
                    raise  # it worked before: this is the call's own error, not the memory kind's
                self._host_call = None
                self.host_output_error = f"{type(e).__name__}: {e}"[:500]
            else:
                self.host_output = True
                return out
        return self._call(self.params, *args)


def _control_input(x: Any, dtype: Any, device: Any) -> Any:
    """A numpy input as numpy (jit copies it), a jax array as itself, moved only if it lives elsewhere."""
    if isinstance(x, jax.Array):
        if x.dtype != dtype:
            raise SchemaError(f"control: a jax array input has dtype {x.dtype}, expected {np.dtype(dtype).name}")
        return x if x.devices() == {device} else jax.device_put(x, device)
    return np.asarray(x, dtype)


class StagedChunk(NamedTuple):
    """A chunk resident on the controller's device: ``control(s.actions, s.future_latents, tactile,
    s.step_indices[i])`` for the i-th control step since the chunk started (0 <= i < action_horizon)."""

    actions: jax.Array
    future_latents: jax.Array
    step_indices: tuple[jax.Array, ...]


class Policy:
    """A loaded artefact. `chunk` runs at 2 Hz, `control` at 30 Hz; both take and return numpy arrays.

    Inputs carry a leading batch dimension. Batch 1 uses the batch-1 export; other batch sizes need the
    symbolic-batch export (``has_symbolic_batch``). Calls from several threads are safe (jax dispatch is).
    """

    def __init__(
        self,
        directory: str,
        manifest: dict,
        schema_info: dict,
        norm_stats: dict,
        functions: dict[str, dict[str, ExportedFunction]],
        warnings: list[str],
        tokenizer: InstructionTokenizer | None = None,
    ):
        self.directory = directory
        self.tokenizer = tokenizer
        self.manifest = manifest
        self.schema = schema_info
        self.norm_stats = norm_stats
        self.warnings = warnings
        self._functions = functions
        self._staged_steps: dict[tuple, tuple[jax.Array, ...]] = {}
        self.obs_spec = ObsSpec(image_hw=tuple(schema_info["image_hw"]), tactile_hw=tuple(schema_info["tactile_hw"]))
        self.action_horizon = int(schema_info["action_horizon"])
        self.tactile_horizon = int(schema_info["tactile_horizon"])
        self.latent_dim = int(schema_info["latent_dim"])
        self.instruction_len = int(schema_info["instruction_len"])
        # ids the model's embedding covers; None for artefacts that do not record it (then only ids >= 0 are checked)
        vocab = schema_info.get("instruction_vocab_size")
        self.instruction_vocab_size = None if vocab is None else int(vocab)
        self.chunk_hz = manifest["rates"]["chunk_hz"]
        self.control_hz = manifest["rates"]["control_hz"]
        # control steps executed from each chunk before the next is requested: the cadence evaluation measured
        self.execute_steps = int(manifest["rates"].get("steps_per_chunk", self.control_hz // self.chunk_hz))
        self.model_name = manifest.get("model_name", "unknown")

    @property
    def devices(self) -> dict[str, str]:
        """Where each function runs, e.g. {"chunk": "cuda:0", "controller": "cpu:0"}."""
        return {
            name: f"{fn['batch1'].device.platform}:{fn['batch1'].device.id}" for name, fn in self._functions.items()
        }

    @property
    def controller_host_output(self) -> bool:
        """Whether the batch-1 controller returns its action in pinned host memory (see ExportedFunction)."""
        return self._functions["controller"]["batch1"].host_output

    @property
    def chunk_host_output(self) -> bool:
        """Whether the batch-1 chunk function returns its outputs in pinned host memory (see ExportedFunction)."""
        return self._functions["chunk"]["batch1"].host_output

    @property
    def has_symbolic_batch(self) -> bool:
        return all("batchN" in v for v in self._functions.values())

    def _variant(self, name: str, batch: int) -> ExportedFunction:
        variants = self._functions[name]
        if batch == 1 and "batch1" in variants:
            return variants["batch1"]
        if "batchN" in variants:
            return variants["batchN"]
        reason = self.manifest["functions"][name]["variants"].get("batchN", {}).get("error", "not exported")
        raise SchemaError(
            f"{name}: batch {batch} needs the symbolic-batch export, which this artefact lacks "
            f"({reason}); call with batch 1"
        )

    def instruction_ids(self, text: str, strict: bool = False) -> np.ndarray:
        """i32[instruction_len] for an instruction string, encoded as training encoded it (the artefact's
        tokenizer); `strict` refuses words outside the vocabulary instead of sending <unk>."""
        if self.tokenizer is None:
            raise SchemaError(
                "this artefact carries no tokenizer (exported without one); re-export it from a "
                "checkpoint whose config holds the run's tokenizer, or encode the ids yourself"
            )
        try:
            return self.tokenizer.encode(text, strict=strict)
        except TokenizerError as e:
            raise SchemaError(f"instruction: {e}") from None

    def _batch(self, arr: Any, field: str, where: str) -> int:
        shape = np.shape(arr)
        if len(shape) == 0:
            raise SchemaError(f"{where}: field {field!r} has no batch dimension; add a leading axis of size 1")
        return shape[0]

    def chunk(self, obs: Mapping[str, Any], instruction_ids: Any, rng: Any) -> dict[str, np.ndarray]:
        """obs (batched, raw units), instruction_ids i32[B,L], rng u32[2] -> {"actions", "future_latents"}."""
        schema.check_obs(obs, self.obs_spec, batch_dims=1, where="chunk observation")
        b = self._batch(obs["proprio"], "proprio", "chunk observation")
        ids = np.asarray(instruction_ids)
        if ids.shape != (b, self.instruction_len) or not np.issubdtype(ids.dtype, np.integer):
            raise SchemaError(
                f"chunk: instruction_ids has shape {ids.shape} dtype {ids.dtype}, expected "
                f"({b}, {self.instruction_len}) int32 (pad or truncate to instruction_len)"
            )
        hi = self.instruction_vocab_size
        if ids.size and (ids.min() < 0 or (hi is not None and ids.max() >= hi)):
            raise SchemaError(
                f"chunk: instruction_ids holds {int(ids.min())}..{int(ids.max())}, outside the model's "
                f"vocabulary [0, {hi if hi is not None else 'inf'}); the model would clamp them silently"
            )
        rng = np.asarray(rng)
        if rng.shape != (2,) or rng.dtype != np.uint32:
            raise SchemaError(f"chunk: rng has shape {rng.shape} dtype {rng.dtype}, expected (2,) uint32 key data")
        for k in obs:
            if np.shape(obs[k])[0] != b:
                raise SchemaError(f"chunk observation: field {k!r} has batch {np.shape(obs[k])[0]}, proprio has {b}")
        fn = self._variant("chunk", b)
        args = (
            {k: np.asarray(obs[k], dtype) for k, (_, dtype) in self.obs_spec.shapes().items()},
            ids.astype(np.int32),
            rng,
        )
        out = fn(*args)
        return {k: np.asarray(v) for k, v in out.items()}

    def control(self, base_chunk: Any, future_latents: Any, tactile: Any, step_idx: Any) -> np.ndarray:
        """base_chunk f32[B,H,8], future_latents f32[B,K,D], tactile f32[B,2,Ht,Wt,3], step_idx i32[B] -> f32[B,8].

        Inputs are numpy arrays, or jax arrays (those of `stage_for_control`: already on the controller's
        device, they are not copied again)."""
        b = self._batch(base_chunk, "base_chunk", "control")
        fn = self._variant("controller", b)
        expected = {
            "base_chunk": ((b, self.action_horizon, schema.ACTION_DIM), np.float32),
            "future_latents": ((b, self.tactile_horizon, self.latent_dim), np.float32),
            "tactile": ((b, *self.obs_spec.shapes()["tactile"][0]), np.float32),
            "step_idx": ((b,), np.int32),
        }
        given = {
            k: _control_input(v, expected[k][1], fn.device)
            for k, v in (
                ("base_chunk", base_chunk),
                ("future_latents", future_latents),
                ("tactile", tactile),
                ("step_idx", step_idx),
            )
        }
        for k, (shape, _) in expected.items():
            if tuple(given[k].shape) != shape:
                raise SchemaError(f"control: field {k!r} has shape {tuple(given[k].shape)}, expected {shape}")
        step = given["step_idx"]
        # numpy indices are checked here; jax arrays are `stage_for_control`'s, in range by construction, and
        # reading them back would cost the 30 Hz step a device-to-host copy
        if isinstance(step, np.ndarray) and step.size and (step.min() < 0 or step.max() >= self.action_horizon):
            raise SchemaError(
                f"control: field 'step_idx' holds {int(step.min())}..{int(step.max())}, outside "
                f"[0, {self.action_horizon}) (the chunk's action_horizon); the controller would clamp it "
                f"silently"
            )
        return np.asarray(fn(*given.values()))

    def stage_for_control(self, base_chunk: Any, future_latents: Any) -> "StagedChunk":
        """Copy a chunk's actions and future latents to the controller's device once, for the ~15 `control`
        calls at 30 Hz that use them; with the step indices kept there too, a tick then copies only its
        tactile frame to the device. Pass the result's fields to `control` (see `StagedChunk`)."""
        base_chunk = np.asarray(base_chunk, np.float32)
        b = self._batch(base_chunk, "base_chunk", "stage_for_control")
        future_latents = np.asarray(future_latents, np.float32)
        for k, arr, shape in (
            ("base_chunk", base_chunk, (b, self.action_horizon, schema.ACTION_DIM)),
            ("future_latents", future_latents, (b, self.tactile_horizon, self.latent_dim)),
        ):
            if arr.shape != shape:
                raise SchemaError(f"stage_for_control: field {k!r} has shape {arr.shape}, expected {shape}")
        device = self._variant("controller", b).device
        key = (b, device)
        if key not in self._staged_steps:  # built once per batch size: the indices never change
            self._staged_steps[key] = tuple(
                jax.device_put(np.full((b,), i, np.int32), device) for i in range(self.action_horizon)
            )
        return StagedChunk(
            jax.device_put(base_chunk, device), jax.device_put(future_latents, device), self._staged_steps[key]
        )

    def warmup(self, batch: int = 1) -> None:
        """Compile both functions for ``batch`` so the first real call meets its deadline."""
        ex = self.example_inputs(batch)
        out = self.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
        self.control(out["actions"], out["future_latents"], ex["obs"]["tactile"], np.zeros((batch,), np.int32))

    def example_inputs(self, batch: int = 1, seed: int = 0) -> dict[str, Any]:
        rs = np.random.default_rng(seed)
        shapes = self.obs_spec.shapes()
        return {
            "obs": {
                "images": rs.integers(0, 256, (batch, *shapes["images"][0]), dtype=np.uint8),
                "tactile": rs.normal(0, 0.5, (batch, *shapes["tactile"][0])).astype(np.float32),
                "proprio": rs.normal(0, 0.5, (batch, *shapes["proprio"][0])).astype(np.float32),
            },
            "instruction_ids": rs.integers(
                1, max(2, min(100, self.instruction_vocab_size or 100)), (batch, self.instruction_len), dtype=np.int32
            ),
            "rng": rs.integers(0, 2**32, (2,), dtype=np.uint32),
        }

    def check_reference(self, atol: float = 1e-5, rtol: float = 1e-4) -> float:
        """Re-run the exporter's reference inputs; return the largest |difference|, raise ArtifactError when it
        exceeds atol + rtol * max|reference| for any output. The defaults suit the exporter's platform; on
        another one (e.g. a GPU using TF32 matmuls for a CPU-made reference) pass looser tolerances."""
        with np.load(os.path.join(self.directory, "reference_io.npz"), allow_pickle=False) as ref:
            r = {k: ref[k] for k in ref.files}
        out = self.chunk(
            {k: r[f"chunk.in.obs.{k}"] for k in ("images", "tactile", "proprio")},
            r["chunk.in.instruction_ids"],
            r["chunk.in.rng"],
        )
        act = self.control(
            r["controller.in.base_chunk"],
            r["controller.in.future_latents"],
            r["controller.in.tactile"],
            r["controller.in.step_idx"],
        )
        worst = 0.0
        for name, got, want in (
            ("chunk actions", out["actions"], r["chunk.out.actions"]),
            ("chunk future_latents", out["future_latents"], r["chunk.out.future_latents"]),
            ("controller action", act, r["controller.out.action"]),
        ):
            diff = float(np.max(np.abs(got - want)))
            worst = max(worst, diff)
            if not diff <= atol + rtol * float(np.max(np.abs(want))):
                raise ArtifactError("reference", f"{name} differ from the exporter's reference outputs by {diff:g}")
        return worst


def _check_schema(schema_info: dict, manifest: dict, expected_obs_spec: ObsSpec | None) -> None:
    try:
        spec = ObsSpec(image_hw=tuple(schema_info["image_hw"]), tactile_hw=tuple(schema_info["tactile_hw"]))
        for k in ("action_dim", "proprio_dim", "action_horizon", "tactile_horizon", "latent_dim", "instruction_len"):
            int(schema_info[k])
    except (KeyError, TypeError, ValueError) as e:
        raise ArtifactError("schema", f"schema.json is incomplete or malformed ({e!r})") from None
    steps = manifest.get("rates", {}).get("steps_per_chunk", schema.STEPS_PER_CHUNK)
    if not isinstance(steps, int) or not 1 <= steps <= int(schema_info["action_horizon"]):
        raise ArtifactError(
            "schema",
            f"manifest rates.steps_per_chunk {steps!r} is not a step count from 1 to the action horizon "
            f"{schema_info['action_horizon']}; re-export with --execute-steps in that range",
        )
    if schema_info["action_dim"] != schema.ACTION_DIM or schema_info["proprio_dim"] != schema.PROPRIO_DIM:
        raise ArtifactError(
            "schema",
            f"artefact action/proprio dims {schema_info['action_dim']}/"
            f"{schema_info['proprio_dim']} differ from this runtime's "
            f"{schema.ACTION_DIM}/{schema.PROPRIO_DIM}",
        )
    for k, (shape, dtype) in spec.shapes().items():
        declared = schema_info["obs"].get(k, {})
        if tuple(declared.get("shape", ())) != shape or declared.get("dtype") != np.dtype(dtype).name:
            raise ArtifactError(
                "schema",
                f"schema.json field {k!r} is {declared}, but image_hw/tactile_hw imply "
                f"shape {shape} {np.dtype(dtype).name}",
            )
    # The exported signatures must be the ones the schema describes.
    for variant in manifest["functions"]["chunk"]["variants"].values():
        if "inputs" not in variant:
            continue
        for inp in variant["inputs"]:
            if inp["name"].startswith("obs/"):
                field = inp["name"][4:]
                if tuple(inp["shape"][1:]) != spec.shapes()[field][0]:
                    raise ArtifactError(
                        "schema",
                        f"exported chunk input {inp['name']} has shape {inp['shape']}, "
                        f"schema.json says {spec.shapes()[field][0]} per item",
                    )
    if expected_obs_spec is not None and expected_obs_spec != spec:
        raise ArtifactError(
            "schema",
            f"the artefact's observation schema is {spec}, the robot provides "
            f"{expected_obs_spec}; export from a checkpoint trained at the robot's resolution "
            f"or configure the robot to match",
        )


def load_artifact(
    directory: str,
    expected_obs_spec: ObsSpec | None = None,
    platform: str | None = None,
    strict: bool = False,
    device: Any = None,
    controller_platform: str | None = None,
) -> Policy:
    """Check and load an artefact (see module docstring for the checks). Raises ArtifactError naming the check.

    `controller_platform` runs the 30 Hz controller on another backend than the chunk function (default: the
    same). On one GPU both share its compute stream, so a controller step issued while a 2 Hz chunk is in
    flight waits for the chunk's kernels; ``controller_platform="cpu"`` keeps it off the GPU (see
    docs/RUNTIME.md, "Controller on the CPU")."""
    directory = os.path.abspath(directory)
    if not os.path.isdir(directory):
        raise ArtifactError("manifest", f"{directory} is not a directory")
    manifest = _read_hashed_manifest(directory)
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ArtifactError(
            "manifest",
            f"manifest.json is not a {FORMAT} manifest (format={manifest.get('format') if isinstance(manifest, dict) else None!r})",
        )
    if manifest.get("format_version") not in SUPPORTED_FORMAT_VERSIONS:
        raise ArtifactError(
            "manifest",
            f"format_version {manifest.get('format_version')!r} is not one this runtime "
            f"reads ({SUPPORTED_FORMAT_VERSIONS}); update unitac_jax or re-export",
        )
    for key in ("files", "functions", "jax_export", "exported_by", "rates"):
        if key not in manifest:
            raise ArtifactError("manifest", f"manifest.json lacks the {key!r} section")
    missing_fns = [f for f in REQUIRED_FUNCTIONS if f not in manifest["functions"]]
    if missing_fns:
        raise ArtifactError("manifest", f"manifest.json describes no {missing_fns} function(s)")

    odd = sorted(f for f in manifest["files"] if os.path.basename(f) != f or f.startswith("."))
    if odd:
        raise ArtifactError("manifest", f"manifest lists file names that are not plain names in the artefact: {odd}")
    # files: what the manifest lists and what the functions need must all be present.
    needed = {"schema.json", "norm_stats.json"}
    tok_info = manifest.get("tokenizer")
    if tok_info is not None:
        if not isinstance(tok_info, dict) or not isinstance(tok_info.get("file"), str):
            raise ArtifactError("manifest", f"manifest.json's 'tokenizer' section is malformed ({tok_info!r})")
        needed.add(tok_info["file"])
    for name in REQUIRED_FUNCTIONS:
        fn = manifest["functions"][name]
        needed |= {fn["params"] + ".bin", fn["params"] + ".json"}
        needed |= {v["file"] for v in fn["variants"].values() if "file" in v}
        if "batch1" not in fn["variants"] or "file" not in fn["variants"]["batch1"]:
            raise ArtifactError("manifest", f"{name} has no batch-1 export")
    unlisted = sorted(needed - set(manifest["files"]))
    if unlisted:
        raise ArtifactError("files", f"manifest lists no hash for {unlisted}; the artefact is incomplete, re-export it")
    absent = sorted(f for f in manifest["files"] if not os.path.isfile(os.path.join(directory, f)))
    if absent:
        raise ArtifactError(
            "files", f"missing file(s) {absent} in {directory}; the artefact is incomplete, copy it again or re-export"
        )

    for fname, info in sorted(manifest["files"].items()):
        path = os.path.join(directory, fname)
        got = _sha256(path)
        if got != info.get("sha256"):
            raise ArtifactError(
                "sha256",
                f"{fname} has sha256 {got[:16]}…, the manifest says "
                f"{str(info.get('sha256'))[:16]}… ({os.path.getsize(path)} bytes, manifest "
                f"{info.get('bytes')}); the file is corrupt or was modified",
            )

    warnings: list[str] = []
    here, exported_by = _version_tuple(jax.__version__), _version_tuple(str(manifest["exported_by"].get("jax", "")))
    lo, hi = JAX_WINDOW
    for who, v in (("this runtime's", here), ("the exporting", exported_by)):
        if not (lo <= v[:2] < hi):
            raise ArtifactError(
                "jax version",
                f"{who} jax {'.'.join(map(str, v)) or '?'} is outside the supported "
                f"window [{'.'.join(map(str, lo))}, {'.'.join(map(str, hi))})",
            )
    cc = manifest["jax_export"].get("calling_convention_version")
    cc_lo, cc_hi = (
        jax_export.minimum_supported_calling_convention_version,
        jax_export.maximum_supported_calling_convention_version,
    )
    if not isinstance(cc, int) or not cc_lo <= cc <= cc_hi:
        raise ArtifactError(
            "jax version",
            f"calling convention version {cc!r} is outside [{cc_lo}, {cc_hi}] that "
            f"jax {jax.__version__} can run; re-export with a jax in the window",
        )
    if exported_by > here:
        msg = (
            f"exported by jax {manifest['exported_by']['jax']}, newer than this jax {jax.__version__}: relies on "
            f"jax.export's ~1-month forward compatibility"
        )
        if strict:
            raise ArtifactError("jax version", msg)
        warnings.append(msg)

    plat = _jax_platform(platform)
    ctrl_plat = plat if controller_platform is None else _jax_platform(controller_platform)
    for p, who in ((plat, "this host runs"), (ctrl_plat, "the controller is to run")):
        if p not in manifest["jax_export"].get("platforms", []):
            raise ArtifactError(
                "platform",
                f"{who} on {p!r}; the artefact was lowered for "
                f"{manifest['jax_export'].get('platforms')}; re-export with --platforms including {p}",
            )

    schema_info = _read_json(os.path.join(directory, "schema.json"), "schema")
    _check_schema(schema_info, manifest, expected_obs_spec)
    norm_stats = _read_json(os.path.join(directory, "norm_stats.json"), "manifest")

    if device is None:
        device = jax.devices(plat)[0] if platform else jax.devices()[0]
    devices = {"chunk": device, "controller": device}
    if controller_platform is not None:
        try:
            devices["controller"] = jax.devices(ctrl_plat)[0]
        except RuntimeError as e:
            raise ArtifactError(
                "platform",
                f"controller_platform={controller_platform!r}: this process has no "
                f"{ctrl_plat!r} backend ({e}); available: {sorted({d.platform for d in jax.devices()})} "
                f"and cpu",
            ) from None
    functions: dict[str, dict[str, ExportedFunction]] = {}
    for name in REQUIRED_FUNCTIONS:
        fn_info = manifest["functions"][name]
        params = load_params(directory, fn_info["params"])
        functions[name] = {}
        for variant, vinfo in fn_info["variants"].items():
            if "file" not in vinfo:
                continue
            with open(os.path.join(directory, vinfo["file"]), "rb") as f:
                blob = bytearray(f.read())
            try:
                exported = jax_export.deserialize(blob)
            except Exception as e:  # noqa: BLE001 — any failure here means "cannot read this function"
                raise ArtifactError(
                    "deserialize",
                    f"{vinfo['file']} cannot be deserialised by jax {jax.__version__}: {type(e).__name__}: {e}",
                ) from None
            _check_params_match(exported, params, name, vinfo["file"])
            _check_signature(exported, vinfo, name, variant, schema_info)
            functions[name][variant] = ExportedFunction(
                exported, params, devices[name], host_output=_has_pinned_host(devices[name])
            )
    tokenizer = None
    if tok_info is not None:
        try:
            tokenizer = InstructionTokenizer.from_file(
                os.path.join(directory, tok_info["file"]),
                int(schema_info["instruction_len"]),
                add_bos=tok_info.get("add_bos", True),
                add_eos=tok_info.get("add_eos", True),
                instructions=tok_info.get("instructions"),
            )
        except (TokenizerError, ValueError, UnicodeDecodeError) as e:
            raise ArtifactError("tokenizer", f"{tok_info['file']}: {e}") from None
    return Policy(directory, manifest, schema_info, norm_stats, functions, warnings, tokenizer)


def _read_hashed_manifest(directory: str) -> Any:
    """manifest.json, parsed from the very bytes whose hash matched manifest.sha256."""
    path = os.path.join(directory, "manifest.json")
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise ArtifactError("manifest", f"manifest.json is missing from {directory}") from None
    try:
        with open(os.path.join(directory, MANIFEST_HASH_FILE), encoding="ascii") as f:
            line = f.read().split()
    except FileNotFoundError:
        raise ArtifactError(
            "files",
            f"{MANIFEST_HASH_FILE} is missing from {directory}: the artefact is incomplete "
            f"or older than hashed manifests; copy it again or re-export",
        ) from None
    except UnicodeDecodeError:
        line = []
    if len(line) != 2 or line[1] != "manifest.json" or len(line[0]) != 64:
        raise ArtifactError("sha256", f"{MANIFEST_HASH_FILE} is not one '<sha256>  manifest.json' line; re-export")
    got = hashlib.sha256(raw).hexdigest()
    if got != line[0].lower():
        raise ArtifactError(
            "sha256",
            f"manifest.json has sha256 {got[:16]}…, {MANIFEST_HASH_FILE} says "
            f"{line[0][:16]}…; the manifest is corrupt or was edited: copy the artefact again or "
            f"re-export",
        )
    try:
        return json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ArtifactError("manifest", f"manifest.json is not valid JSON ({e})") from None


def _dims(shape) -> list:
    return [d if isinstance(d, int) else str(d) for d in shape]  # a symbolic dim by its name, e.g. "b"


def _describe(tree: Any) -> dict[str, tuple[list, str]]:
    """{field path: (shape, dtype name)}, field paths as the exporter writes them ("obs/images", "actions")."""
    return {
        jax.tree_util.keystr(path, simple=True, separator="/"): (_dims(leaf.shape), jnp.dtype(leaf.dtype).name)
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]
    }


def _program_signature(exported: jax_export.Exported, name: str) -> dict[str, dict[str, tuple[list, str]]]:
    args = jax.tree_util.tree_unflatten(exported.in_tree, exported.in_avals)[0][1:]  # ((params, *args), kwargs)
    outs = jax.tree_util.tree_unflatten(exported.out_tree, exported.out_avals)
    return {
        "inputs": _describe(dict(zip(ARG_NAMES[name], args))),
        "outputs": _describe(outs) if isinstance(outs, dict) else _describe({"action": outs}),
    }


def _schema_signature(schema_info: dict, name: str, batch: Any) -> dict[str, dict[str, tuple[list, str]]]:
    """What schema.json (the sizes the calls check against) says the program's inputs and outputs are."""
    h, k, d = schema_info["action_horizon"], schema_info["tactile_horizon"], schema_info["latent_dim"]
    if name == "chunk":
        inputs = {f"obs/{f}": ([batch, *v["shape"]], v["dtype"]) for f, v in schema_info["obs"].items()}
        inputs.update({"instruction_ids": ([batch, schema_info["instruction_len"]], "int32"), "rng": ([2], "uint32")})
        outputs = {"actions": ([batch, h, schema.ACTION_DIM], "float32"), "future_latents": ([batch, k, d], "float32")}
    else:
        inputs = {
            "base_chunk": ([batch, h, schema.ACTION_DIM], "float32"),
            "future_latents": ([batch, k, d], "float32"),
            "tactile": ([batch, *schema_info["obs"]["tactile"]["shape"]], "float32"),
            "step_idx": ([batch], "int32"),
        }
        outputs = {"action": ([batch, schema.ACTION_DIM], "float32")}
    return {"inputs": inputs, "outputs": outputs}


def _check_signature(exported: jax_export.Exported, vinfo: dict, name: str, variant: str, schema_info: dict) -> None:
    """The manifest's declared fields, and schema.json's sizes, against the deserialised program's avals."""
    program = _program_signature(exported, name)
    for side in ("inputs", "outputs"):
        declared = {e.get("name"): (list(e.get("shape", [])), e.get("dtype")) for e in vinfo.get(side, [])}
        for field in sorted(set(declared) | set(program[side])):
            if declared.get(field) != program[side].get(field):
                raise ArtifactError(
                    "signature",
                    f"manifest functions.{name}.variants.{variant}.{side} field "
                    f"{field!r} is {_fmt(declared.get(field))}, the exported program {vinfo['file']} "
                    f"has {_fmt(program[side].get(field))}; the manifest does not describe its "
                    f"program: re-export",
                )
    batch = program["inputs"]["step_idx" if name == "controller" else "instruction_ids"][0][0]
    expected = _schema_signature(schema_info, name, batch)
    for side in ("inputs", "outputs"):
        for field, want in expected[side].items():
            if program[side].get(field) != want:
                raise ArtifactError(
                    "schema",
                    f"schema.json implies {name} {side[:-1]} {field!r} is {_fmt(want)}, the "
                    f"exported program {vinfo['file']} has {_fmt(program[side].get(field))}: re-export",
                )


def _fmt(sig: tuple[list, str] | None) -> str:
    return "absent" if sig is None else f"shape {sig[0]} {sig[1]}"


def _check_params_match(exported: jax_export.Exported, params: dict[str, np.ndarray], name: str, fname: str) -> None:
    in_args = jax.tree_util.tree_unflatten(exported.in_tree, exported.in_avals)
    param_avals = in_args[0][0]  # in_tree is ((params, *args), kwargs)
    if not isinstance(param_avals, dict) or set(param_avals) != set(params):
        extra = sorted(set(params) - set(param_avals or {}))[:3]
        lacking = sorted(set(param_avals or {}) - set(params))[:3]
        raise ArtifactError(
            "params", f"{fname} takes other parameters than the file holds (missing {lacking}, unexpected {extra})"
        )
    for path, aval in param_avals.items():
        arr = params[path]
        if tuple(aval.shape) != arr.shape or jnp.dtype(aval.dtype) != arr.dtype:
            raise ArtifactError(
                "params",
                f"{name} parameter {path!r} is {arr.shape} {arr.dtype} in the file but "
                f"{tuple(aval.shape)} {aval.dtype} in {fname}",
            )
