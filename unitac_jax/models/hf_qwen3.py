"""Hugging Face Qwen3 checkpoints <-> `unitac_jax.models.qwen3` parameters.

`load_qwen3(directory)` reads `config.json` and `model.safetensors` (or a sharded
`model.safetensors.index.json`) and returns `(Qwen3Config, params)` with params in the layout documented in
qwen3.py. torch `nn.Linear` stores weights as [out, in]; Flax `Dense` kernels are [in, out], so every
projection is transposed, and per-layer tensors are stacked on a leading layer axis for the scanned stack.

safetensors files are read with the `safetensors` package when it is installed and otherwise with the small
reader below (the format: an 8-byte little-endian header length, a JSON header naming each tensor's dtype,
shape and byte range, then the raw little-endian buffers). bf16 tensors come back as `ml_dtypes.bfloat16`
(ml_dtypes ships with jax).
"""

from __future__ import annotations

import json
import os
import struct
from typing import Any, Mapping

import ml_dtypes
import numpy as np

from unitac_jax.models.qwen3 import Qwen3Config

_ST_DTYPES = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "BF16": np.dtype(ml_dtypes.bfloat16),
    "I64": np.dtype("<i8"),
    "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"),
    "I8": np.dtype("i1"),
    "U8": np.dtype("u1"),
    "BOOL": np.dtype("?"),
    "F8_E4M3": np.dtype(ml_dtypes.float8_e4m3fn),
    "F8_E5M2": np.dtype(ml_dtypes.float8_e5m2),
}
_ST_NAMES = {v: k for k, v in _ST_DTYPES.items()}


class CheckpointError(ValueError):
    """A checkpoint that does not fit the config or is malformed; the message names the tensor."""


# ------------------------------------------------------------------------------------ safetensors I/O


def _read_safetensors_builtin(path: str) -> dict[str, np.ndarray]:
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) != 8:
            raise CheckpointError(f"{path}: too short to be a safetensors file")
        (n,) = struct.unpack("<Q", head)
        if n > 100_000_000:
            raise CheckpointError(f"{path}: header length {n} is implausible; not a safetensors file?")
        header = json.loads(f.read(n))
    data = np.memmap(path, dtype=np.uint8, mode="r", offset=8 + n)
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        if info["dtype"] not in _ST_DTYPES:
            raise CheckpointError(f"{path}: tensor {name!r} has unsupported dtype {info['dtype']}")
        begin, end = info["data_offsets"]
        dtype = _ST_DTYPES[info["dtype"]]
        shape = tuple(info["shape"])
        if end - begin != dtype.itemsize * int(np.prod(shape, dtype=np.int64)):
            raise CheckpointError(f"{path}: tensor {name!r} byte range {begin}:{end} does not fit {shape} {dtype}")
        out[name] = np.asarray(data[begin:end]).view(dtype).reshape(shape)
    return out


def read_safetensors(path: str, backend: str = "auto") -> dict[str, np.ndarray]:
    """All tensors of one .safetensors file as numpy arrays. backend: 'auto' (the `safetensors` package if
    installed, else builtin), 'safetensors' or 'builtin'."""
    if backend not in ("auto", "safetensors", "builtin"):
        raise ValueError(f"read_safetensors: backend must be 'auto', 'safetensors' or 'builtin', got {backend!r}")
    if backend in ("auto", "safetensors"):
        try:
            from safetensors.numpy import load_file
        except ImportError:
            if backend == "safetensors":
                raise ImportError("the safetensors package is not installed: pip install unitac_jax[hf]") from None
        else:
            return dict(load_file(path))  # ml_dtypes is imported above, so numpy knows 'bfloat16'
    return _read_safetensors_builtin(path)


def write_safetensors(path: str, tensors: Mapping[str, np.ndarray], metadata: Mapping[str, str] | None = None) -> None:
    """Write numpy arrays as a .safetensors file (tensors sorted by name, 8-byte aligned header)."""
    header: dict[str, Any] = {"__metadata__": dict(metadata)} if metadata else {}
    offset, blobs = 0, []
    for name in sorted(tensors):
        arr = np.ascontiguousarray(tensors[name])
        dt = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        if np.dtype(dt) not in _ST_NAMES:
            raise CheckpointError(f"write_safetensors: tensor {name!r} has unsupported dtype {arr.dtype}")
        raw = arr.astype(dt).tobytes()
        header[name] = {
            "dtype": _ST_NAMES[np.dtype(dt)],
            "shape": list(arr.shape),
            "data_offsets": [offset, offset + len(raw)],
        }
        blobs.append(raw)
        offset += len(raw)
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for raw in blobs:
            f.write(raw)


def read_checkpoint_tensors(directory: str, backend: str = "auto") -> dict[str, np.ndarray]:
    """Every tensor of a HF checkpoint directory: model.safetensors, or the shards an index names."""
    single = os.path.join(directory, "model.safetensors")
    index = os.path.join(directory, "model.safetensors.index.json")
    if os.path.exists(single):
        return read_safetensors(single, backend)
    if os.path.exists(index):
        with open(index) as f:
            shards = sorted(set(json.load(f)["weight_map"].values()))
        out: dict[str, np.ndarray] = {}
        for shard in shards:
            out.update(read_safetensors(os.path.join(directory, shard), backend))
        return out
    raise FileNotFoundError(
        f"{directory}: no model.safetensors or model.safetensors.index.json; download the "
        "checkpoint's safetensors weights (PyTorch .bin files are not read)"
    )


# --------------------------------------------------------------------------------------- name mapping

# Per-layer HF tensor (under model.layers.N.) -> (path in the scanned Flax 'layers' tree, transpose?)
_LAYER_MAP = {
    "input_layernorm.weight": (("input_layernorm", "scale"), False),
    "post_attention_layernorm.weight": (("post_attention_layernorm", "scale"), False),
    "self_attn.q_proj.weight": (("self_attn", "q_proj", "kernel"), True),
    "self_attn.k_proj.weight": (("self_attn", "k_proj", "kernel"), True),
    "self_attn.v_proj.weight": (("self_attn", "v_proj", "kernel"), True),
    "self_attn.o_proj.weight": (("self_attn", "o_proj", "kernel"), True),
    "self_attn.q_norm.weight": (("self_attn", "q_norm", "scale"), False),
    "self_attn.k_norm.weight": (("self_attn", "k_norm", "scale"), False),
    "mlp.gate_proj.weight": (("mlp", "gate_proj", "kernel"), True),
    "mlp.up_proj.weight": (("mlp", "up_proj", "kernel"), True),
    "mlp.down_proj.weight": (("mlp", "down_proj", "kernel"), True),
}


def hf_shapes(config: Qwen3Config) -> dict[str, tuple[int, ...]]:
    """The HF (torch layout) shape of every tensor a Qwen3ForCausalLM checkpoint of `config` holds."""
    c = config
    q, kv = c.num_attention_heads * c.head_dim, c.num_key_value_heads * c.head_dim
    per_layer = {
        "input_layernorm.weight": (c.hidden_size,),
        "post_attention_layernorm.weight": (c.hidden_size,),
        "self_attn.q_proj.weight": (q, c.hidden_size),
        "self_attn.k_proj.weight": (kv, c.hidden_size),
        "self_attn.v_proj.weight": (kv, c.hidden_size),
        "self_attn.o_proj.weight": (c.hidden_size, q),
        "self_attn.q_norm.weight": (c.head_dim,),
        "self_attn.k_norm.weight": (c.head_dim,),
        "mlp.gate_proj.weight": (c.intermediate_size, c.hidden_size),
        "mlp.up_proj.weight": (c.intermediate_size, c.hidden_size),
        "mlp.down_proj.weight": (c.hidden_size, c.intermediate_size),
    }
    shapes = {"model.embed_tokens.weight": (c.vocab_size, c.hidden_size), "model.norm.weight": (c.hidden_size,)}
    for i in range(c.num_hidden_layers):
        shapes.update({f"model.layers.{i}.{k}": v for k, v in per_layer.items()})
    if not c.tie_word_embeddings:
        shapes["lm_head.weight"] = (c.vocab_size, c.hidden_size)
    return shapes


def _normalise_names(tensors: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    # A bare Qwen3Model checkpoint has no "model." prefix; give it one so both spell the same.
    out = {}
    for k, v in tensors.items():
        out[k if k.startswith("model.") or k == "lm_head.weight" else "model." + k] = v
    return out


def params_from_hf(config: Qwen3Config, tensors: Mapping[str, np.ndarray], dtype: Any = np.float32) -> dict:
    """Map HF tensor names/layouts to the Flax params tree of `Qwen3(config)` (the 'params' collection).

    Raises CheckpointError naming the tensor on a missing tensor, an unexpected one, or a shape that does
    not fit the config (both shapes in the message)."""
    tensors = _normalise_names(tensors)
    expected = hf_shapes(config)
    if config.tie_word_embeddings and "lm_head.weight" in tensors:
        # Tied checkpoints sometimes still carry the (identical) head; it must at least fit.
        expected = {**expected, "lm_head.weight": (config.vocab_size, config.hidden_size)}
    missing = [k for k in expected if k not in tensors]
    if missing:
        hint = (
            " (the config says tie_word_embeddings=false but the checkpoint has no separate head)"
            if missing == ["lm_head.weight"]
            else ""
        )
        raise CheckpointError(f"checkpoint lacks {len(missing)} tensor(s) the config needs, e.g. {missing[:3]}{hint}")
    unexpected = sorted(k for k in tensors if k not in expected)
    if unexpected:
        raise CheckpointError(
            f"checkpoint has {len(unexpected)} tensor(s) this Qwen3 config does not use, e.g. "
            f"{unexpected[:3]}; is num_hidden_layers right, or does it have biases?"
        )
    for name, shape in expected.items():
        got = tuple(tensors[name].shape)
        if got != shape:
            raise CheckpointError(
                f"checkpoint tensor {name!r} has shape {got} but the config needs {shape}; "
                "the config.json and the weights disagree"
            )

    def get(name, transpose=False):
        a = np.asarray(tensors[name]).astype(dtype)
        return a.T if transpose else a

    layers: dict[str, Any] = {}
    for hf_name, (path, transpose) in _LAYER_MAP.items():
        stacked = np.stack([get(f"model.layers.{i}.{hf_name}", transpose) for i in range(config.num_hidden_layers)])
        node = layers
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = stacked
    params = {
        "embed_tokens": {"embedding": get("model.embed_tokens.weight")},
        "layers": layers,
        "norm": {"scale": get("model.norm.weight")},
    }
    if not config.tie_word_embeddings:
        params["lm_head"] = {"kernel": get("lm_head.weight", transpose=True)}
    return params


def params_to_hf(config: Qwen3Config, params: Mapping[str, Any], dtype: Any = np.float32) -> dict[str, np.ndarray]:
    """Inverse of `params_from_hf`: HF names and torch layouts (for export to transformers)."""
    p = params.get("params", params)
    out = {
        "model.embed_tokens.weight": np.asarray(p["embed_tokens"]["embedding"], dtype),
        "model.norm.weight": np.asarray(p["norm"]["scale"], dtype),
    }
    for hf_name, (path, transpose) in _LAYER_MAP.items():
        node = p["layers"]
        for key in path:
            node = node[key]
        stacked = np.asarray(node, dtype)
        for i in range(config.num_hidden_layers):
            out[f"model.layers.{i}.{hf_name}"] = np.ascontiguousarray(stacked[i].T if transpose else stacked[i])
    if not config.tie_word_embeddings:
        out["lm_head.weight"] = np.ascontiguousarray(np.asarray(p["lm_head"]["kernel"], dtype).T)
    return out


# ------------------------------------------------------------------------------------------ directory


def load_qwen3_config(directory: str) -> Qwen3Config:
    path = os.path.join(directory, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{directory}: no config.json (expected a Hugging Face Qwen3 checkpoint directory)")
    with open(path) as f:
        return Qwen3Config.from_hf_dict(json.load(f))


def load_qwen3(directory: str, dtype: Any = np.float32, backend: str = "auto") -> tuple[Qwen3Config, dict]:
    """(config, params) from a HF Qwen3 directory (config.json + model.safetensors). `params` is the
    'params' collection: apply with `Qwen3(config).apply({'params': params}, ...)`. Weights are cast to
    `dtype` (fp32 by default, whatever the checkpoint stores, e.g. bf16)."""
    config = load_qwen3_config(directory)
    return config, params_from_hf(config, read_checkpoint_tensors(directory, backend), dtype)


def load_qwen3_pretrained(directory: str, dtype: Any = np.float32, backend: str = "auto"):
    """(config, params, HFTokenizer) from a local HF directory holding config.json, model.safetensors and
    tokenizer.json (e.g. a download of Qwen/Qwen3-0.6B) — the `qwen3-0.6b` T-CoT head. Needs the optional
    `tokenizers` package (pip install unitac_jax[hf])."""
    from unitac_jax.models.tokenizer import HFTokenizer

    config, params = load_qwen3(directory, dtype, backend)
    tokenizer = HFTokenizer(directory)
    if tokenizer.vocab_size > config.vocab_size:
        raise CheckpointError(
            f"{directory}: tokenizer.json has {tokenizer.vocab_size} tokens but the model's "
            f"vocab_size is {config.vocab_size}; the tokenizer belongs to another model"
        )
    return config, params, tokenizer


def save_qwen3(directory: str, config: Qwen3Config, params: Mapping[str, Any], dtype: Any = np.float32) -> None:
    """Write config.json + model.safetensors that `load_qwen3` and transformers' Qwen3ForCausalLM read."""
    os.makedirs(directory, exist_ok=True)
    with open(os.path.join(directory, "config.json"), "w") as f:
        json.dump(config.to_hf_dict(), f, indent=2)
    write_safetensors(
        os.path.join(directory, "model.safetensors"), params_to_hf(config, params, dtype), metadata={"format": "pt"}
    )


__all__ = [
    "CheckpointError",
    "read_safetensors",
    "write_safetensors",
    "read_checkpoint_tensors",
    "hf_shapes",
    "params_from_hf",
    "params_to_hf",
    "load_qwen3_config",
    "load_qwen3",
    "load_qwen3_pretrained",
    "save_qwen3",
]
