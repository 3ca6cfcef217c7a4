"""The T-CoT text head: a Qwen3-architecture causal decoder in Flax linen, used as a prefix-LM.

Numerically this is Hugging Face's `Qwen3ForCausalLM` forward (checked against a committed fixture in
tests/models/test_qwen3.py): pre-norm decoder layers of RMSNorm -> grouped-query attention with RMSNorm over
head_dim on q and k *before* RoPE -> residual -> RMSNorm -> SwiGLU MLP -> residual; a final RMSNorm; a tied or
untied LM head; no biases anywhere.

UniTacVLA conditions it on the unified tactile tokens: the caller projects them to `hidden_size` and passes
them as `prefix_embeds`. The sequence is then [prefix | text] with the attention rule of
`unitac_jax.models.masks.make_attn_mask` (prefix ar flags 0, text ar flags 1): prefix tokens attend to each
other bidirectionally and never to text, each text token attends to the whole prefix and to earlier text.

Parameters (all fp32 by default; the layer stack is an `nn.scan`, so every per-layer leaf has a leading
`num_hidden_layers` axis):

    embed_tokens/embedding                       [V, D]
    layers/input_layernorm/scale                 [N, D]
    layers/self_attn/{q_proj,k_proj,v_proj}/kernel  [N, D, H*hd], [N, D, KV*hd], [N, D, KV*hd]
    layers/self_attn/o_proj/kernel               [N, H*hd, D]
    layers/self_attn/{q_norm,k_norm}/scale       [N, hd]
    layers/post_attention_layernorm/scale        [N, D]
    layers/mlp/{gate_proj,up_proj}/kernel        [N, D, I]
    layers/mlp/down_proj/kernel                  [N, I, D]
    norm/scale                                   [D]
    lm_head/kernel                               [D, V]   (only when tie_word_embeddings is False)

Decoding uses an explicit KV cache (a plain pytree, `init_cache`) written with `dynamic_update_slice`, so
`generate` is one jitted program: a prefill over prefix + prompt, then a `lax.scan` of single-token steps.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from unitac_jax.config import ConfigError, select_preset
from unitac_jax.models.layers import RMSNorm, count_params
from unitac_jax.models.masks import make_attn_mask

Dtype = Any
_NEG_INF = -1e30  # finite, so a fully masked (padding) query row gives a uniform softmax, not NaN


# ----------------------------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class Qwen3Config:
    """Architecture numbers of a Qwen3 decoder (the fields of a Hugging Face Qwen3 `config.json`)."""

    vocab_size: int = 512
    hidden_size: int = 256
    intermediate_size: int = 768
    num_hidden_layers: int = 4
    num_attention_heads: int = 4
    num_key_value_heads: int = 2
    head_dim: int = 64
    rms_norm_eps: float = 1e-6
    rope_theta: float = 1_000_000.0
    tie_word_embeddings: bool = True
    max_position_embeddings: int = 1024

    def __post_init__(self):
        for name in (
            "vocab_size",
            "hidden_size",
            "intermediate_size",
            "num_hidden_layers",
            "num_attention_heads",
            "num_key_value_heads",
            "head_dim",
            "max_position_embeddings",
        ):
            if int(getattr(self, name)) <= 0:
                raise ConfigError(f"Qwen3Config.{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.num_attention_heads % self.num_key_value_heads:
            raise ConfigError(
                f"Qwen3Config: num_attention_heads={self.num_attention_heads} must be a multiple of "
                f"num_key_value_heads={self.num_key_value_heads} (grouped-query attention shares each kv head "
                "among an equal number of query heads)"
            )
        if self.head_dim % 2:
            raise ConfigError(f"Qwen3Config.head_dim must be even for rotary embeddings, got {self.head_dim}")

    @property
    def num_groups(self) -> int:
        return self.num_attention_heads // self.num_key_value_heads

    @classmethod
    def from_hf_dict(cls, d: Mapping[str, Any]) -> "Qwen3Config":
        """Build from a Hugging Face Qwen3 `config.json` dict (transformers 4.5x `rope_theta` or 5.x
        `rope_parameters` layout). Refuses features this implementation does not have, naming them."""
        model_type = d.get("model_type", "qwen3")
        if model_type != "qwen3":
            raise ConfigError(f"config.json has model_type={model_type!r}; this loader reads Qwen3 ('qwen3') only")
        if d.get("attention_bias", False):
            raise ConfigError(
                "config.json sets attention_bias=true; Qwen3 checkpoints have no attention biases "
                "and this implementation has none"
            )
        if d.get("hidden_act", "silu") != "silu":
            raise ConfigError(f"config.json sets hidden_act={d['hidden_act']!r}; only 'silu' (SwiGLU) is implemented")
        sliding = [t for t in d.get("layer_types") or [] if t != "full_attention"]
        if d.get("use_sliding_window", False) or sliding:
            raise ConfigError(
                "config.json asks for sliding-window attention (use_sliding_window / layer_types); "
                "only full attention is implemented"
            )
        rope = d.get("rope_parameters") or {}
        scaling = d.get("rope_scaling") or {}
        rope_type = rope.get("rope_type", scaling.get("rope_type", scaling.get("type", "default")))
        if rope_type != "default":
            raise ConfigError(f"config.json asks for rope_type={rope_type!r}; only default RoPE is implemented")
        theta = rope.get("rope_theta", d.get("rope_theta"))
        missing = [
            k
            for k in ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads")
            if k not in d
        ]
        if missing or theta is None:
            missing += [] if theta is not None else ["rope_theta (or rope_parameters.rope_theta)"]
            raise ConfigError(f"config.json lacks {missing}; is this a Qwen3 config?")
        heads = int(d["num_attention_heads"])
        return cls(
            vocab_size=int(d["vocab_size"]),
            hidden_size=int(d["hidden_size"]),
            intermediate_size=int(d["intermediate_size"]),
            num_hidden_layers=int(d["num_hidden_layers"]),
            num_attention_heads=heads,
            num_key_value_heads=int(d.get("num_key_value_heads") or heads),
            head_dim=int(d.get("head_dim") or int(d["hidden_size"]) // heads),
            rms_norm_eps=float(d.get("rms_norm_eps", 1e-6)),
            rope_theta=float(theta),
            tie_word_embeddings=bool(d.get("tie_word_embeddings", False)),
            max_position_embeddings=int(d.get("max_position_embeddings", 32768)),
        )

    def to_hf_dict(self) -> dict:
        """The `config.json` fields transformers needs to build the same model (`Qwen3Config(**d)`)."""
        return {
            "architectures": ["Qwen3ForCausalLM"],
            "model_type": "qwen3",
            "vocab_size": self.vocab_size,
            "hidden_size": self.hidden_size,
            "intermediate_size": self.intermediate_size,
            "num_hidden_layers": self.num_hidden_layers,
            "num_attention_heads": self.num_attention_heads,
            "num_key_value_heads": self.num_key_value_heads,
            "head_dim": self.head_dim,
            "hidden_act": "silu",
            "rms_norm_eps": self.rms_norm_eps,
            "rope_theta": self.rope_theta,
            "tie_word_embeddings": self.tie_word_embeddings,
            "max_position_embeddings": self.max_position_embeddings,
            "attention_bias": False,
            "use_sliding_window": False,
        }


QWEN3_PRESETS: dict[str, Qwen3Config] = {
    # Tests: small enough to compile in seconds on a 2-core CPU.
    "tiny": Qwen3Config(
        vocab_size=128,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=8,
        rope_theta=10_000.0,
        max_position_embeddings=512,
    ),
    # Our default T-CoT head (default): the sim T-CoT vocabulary is a few hundred words, texts ~100 tokens
    # after a 16*K = 192-token tactile prefix; vocab_size is set to the built SimTokenizer's size by callers.
    "sim": Qwen3Config(
        vocab_size=512,
        hidden_size=256,
        intermediate_size=768,
        num_hidden_layers=4,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=64,
        rope_theta=1_000_000.0,
        max_position_embeddings=1024,
    ),
    # Qwen/Qwen3-0.6B's config.json (paper: the T-CoT head has the Qwen3-0.6B architecture).
    "qwen3-0.6b": Qwen3Config(
        vocab_size=151936,
        hidden_size=1024,
        intermediate_size=3072,
        num_hidden_layers=28,
        num_attention_heads=16,
        num_key_value_heads=8,
        head_dim=128,
        rms_norm_eps=1e-6,
        rope_theta=1_000_000.0,
        tie_word_embeddings=True,
        max_position_embeddings=40960,
    ),
}


def qwen3_preset(name: str, **overrides: Any) -> Qwen3Config:
    """A named preset, optionally with fields replaced (e.g. `vocab_size=tokenizer.vocab_size`)."""
    return dataclasses.replace(select_preset(QWEN3_PRESETS, name, "Qwen3 preset"), **overrides)


# --------------------------------------------------------------------------------------------- pieces


def rope_cos_sin(positions: jax.Array, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """cos/sin [B, T, head_dim] in fp32, HF layout: the frequency vector is repeated, not interleaved."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    angles = positions.astype(jnp.float32)[..., None] * inv_freq
    angles = jnp.concatenate([angles, angles], axis=-1)
    return jnp.cos(angles), jnp.sin(angles)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x [B, T, heads, hd] rotated by position; the rotation runs in fp32 and returns x's dtype."""
    x32 = x.astype(jnp.float32)
    half = x.shape[-1] // 2
    rotated = jnp.concatenate([-x32[..., half:], x32[..., :half]], axis=-1)
    return (x32 * cos[:, :, None, :] + rotated * sin[:, :, None, :]).astype(x.dtype)


def _dense(features: int, dtype: Dtype, name: str) -> nn.Dense:
    # HF initialises every Linear with N(0, initializer_range=0.02); no biases in Qwen3.
    return nn.Dense(
        features,
        use_bias=False,
        dtype=dtype,
        param_dtype=jnp.float32,
        kernel_init=nn.initializers.normal(0.02),
        name=name,
    )


class Qwen3Attention(nn.Module):
    """Grouped-query self-attention with q/k RMSNorm and RoPE, optionally reading/writing a KV cache."""

    config: Qwen3Config
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x, cos, sin, mask, kv_cache=None, cache_index=None):
        c = self.config
        b, t, _ = x.shape
        q = _dense(c.num_attention_heads * c.head_dim, self.dtype, "q_proj")(x)
        k = _dense(c.num_key_value_heads * c.head_dim, self.dtype, "k_proj")(x)
        v = _dense(c.num_key_value_heads * c.head_dim, self.dtype, "v_proj")(x)
        q = q.reshape(b, t, c.num_attention_heads, c.head_dim)
        k = k.reshape(b, t, c.num_key_value_heads, c.head_dim)
        v = v.reshape(b, t, c.num_key_value_heads, c.head_dim)
        q = RMSNorm(c.rms_norm_eps, self.dtype, name="q_norm")(q)
        k = RMSNorm(c.rms_norm_eps, self.dtype, name="k_norm")(k)
        q = apply_rope(q, cos, sin)
        k = apply_rope(k, cos, sin)
        if kv_cache is not None:
            # The cache holds every key/value written so far; this call's keys land at cache_index.
            k_all = jax.lax.dynamic_update_slice(kv_cache["k"], k.astype(kv_cache["k"].dtype), (0, cache_index, 0, 0))
            v_all = jax.lax.dynamic_update_slice(kv_cache["v"], v.astype(kv_cache["v"].dtype), (0, cache_index, 0, 0))
            new_cache = {"k": k_all, "v": v_all}
            k, v = k_all.astype(self.dtype), v_all.astype(self.dtype)
        else:
            new_cache = None
        # Query head h uses kv head h // num_groups (HF's repeat_kv order), so split H as (KV, G).
        q = q.reshape(b, t, c.num_key_value_heads, c.num_groups, c.head_dim)
        logits = jnp.einsum("btkgd,bskd->bkgts", q, k, preferred_element_type=jnp.float32)
        logits = logits * (c.head_dim**-0.5)
        logits = jnp.where(mask[:, None, None, :, :], logits, _NEG_INF)
        weights = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
        out = jnp.einsum("bkgts,bskd->btkgd", weights, v).reshape(b, t, c.num_attention_heads * c.head_dim)
        return _dense(c.hidden_size, self.dtype, "o_proj")(out), new_cache


class Qwen3MLP(nn.Module):
    """SwiGLU: down(silu(gate(x)) * up(x))."""

    config: Qwen3Config
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        c = self.config
        gate = _dense(c.intermediate_size, self.dtype, "gate_proj")(x)
        up = _dense(c.intermediate_size, self.dtype, "up_proj")(x)
        return _dense(c.hidden_size, self.dtype, "down_proj")(nn.silu(gate) * up)


class Qwen3DecoderLayer(nn.Module):
    """One pre-norm decoder layer; scanned over the layer axis, so it takes and returns (carry, per-layer)."""

    config: Qwen3Config
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x, cos, sin, mask, kv_cache, cache_index):
        c = self.config
        h = RMSNorm(c.rms_norm_eps, self.dtype, name="input_layernorm")(x)
        h, new_cache = Qwen3Attention(c, self.dtype, name="self_attn")(h, cos, sin, mask, kv_cache, cache_index)
        x = x + h
        h = RMSNorm(c.rms_norm_eps, self.dtype, name="post_attention_layernorm")(x)
        x = x + Qwen3MLP(c, self.dtype, name="mlp")(h)
        return x, new_cache


# ---------------------------------------------------------------------------------------------- model


class Qwen3(nn.Module):
    """Qwen3 causal decoder used as a prefix-LM. `dtype` is the compute dtype (params stay fp32; norms,
    RoPE and softmax run in fp32; logits are returned in fp32). `remat` recomputes each layer in the
    backward pass to save activation memory."""

    config: Qwen3Config
    dtype: Dtype = jnp.float32
    remat: bool = False

    def setup(self):
        c = self.config
        self.embed_tokens = nn.Embed(
            c.vocab_size,
            c.hidden_size,
            dtype=self.dtype,
            param_dtype=jnp.float32,
            embedding_init=nn.initializers.normal(0.02),
        )
        layer = nn.remat(Qwen3DecoderLayer) if self.remat else Qwen3DecoderLayer
        self.layers = nn.scan(
            layer,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=(nn.broadcast, nn.broadcast, nn.broadcast, 0, nn.broadcast),
            length=c.num_hidden_layers,
        )(c, self.dtype)
        self.norm = RMSNorm(c.rms_norm_eps, self.dtype)
        if not c.tie_word_embeddings:
            self.lm_head = _dense(c.vocab_size, self.dtype, "lm_head")

    # -- inputs

    def _check_ids(self, ids, what):
        if ids.ndim != 2 or not jnp.issubdtype(ids.dtype, jnp.integer):
            raise ValueError(
                f"Qwen3: {what} must be integer token ids of shape [batch, length], got "
                f"shape {ids.shape} dtype {ids.dtype}"
            )

    def _embed_sequence(self, input_ids, prefix_embeds, prefix_mask, attention_mask):
        """[prefix | text] embeddings, validity mask and ar flags (0 = prefix block, 1 = causal text)."""
        self._check_ids(input_ids, "input_ids")
        b, length = input_ids.shape
        x = self.embed_tokens(input_ids)
        text_mask = jnp.ones((b, length), bool) if attention_mask is None else attention_mask.astype(bool)
        if text_mask.shape != (b, length):
            raise ValueError(
                f"Qwen3: attention_mask has shape {text_mask.shape}, expected {(b, length)} "
                "(one flag per input id, 1 = real token, 0 = padding)"
            )
        if prefix_embeds is None:
            if prefix_mask is not None:
                raise ValueError("Qwen3: prefix_mask given without prefix_embeds")
            self._check_length(length, "the text")
            return x, text_mask, jnp.ones((length,), jnp.int32)
        d = self.config.hidden_size
        if prefix_embeds.ndim != 3 or prefix_embeds.shape[0] != b or prefix_embeds.shape[2] != d:
            raise ValueError(
                f"Qwen3: prefix_embeds must be [batch={b}, P, hidden_size={d}], got "
                f"{prefix_embeds.shape}; project the tactile tokens to the decoder width first"
            )
        p = prefix_embeds.shape[1]
        pmask = jnp.ones((b, p), bool) if prefix_mask is None else prefix_mask.astype(bool)
        if pmask.shape != (b, p):
            raise ValueError(f"Qwen3: prefix_mask has shape {pmask.shape}, expected {(b, p)}")
        x = jnp.concatenate([prefix_embeds.astype(x.dtype), x], axis=1)
        self._check_length(p + length, "prefix + text")
        ar = jnp.concatenate([jnp.zeros((p,), jnp.int32), jnp.ones((length,), jnp.int32)])
        return x, jnp.concatenate([pmask, text_mask], axis=1), ar

    def _check_length(self, n, what):
        if n > self.config.max_position_embeddings:
            raise ValueError(
                f"Qwen3: {what} is {n} tokens, more than max_position_embeddings="
                f"{self.config.max_position_embeddings}; shorten it or raise the config's limit"
            )

    def _stack(self, x, positions, mask, kv_cache=None, cache_index=None):
        cos, sin = rope_cos_sin(positions, self.config.head_dim, self.config.rope_theta)
        x, new_cache = self.layers(x, cos, sin, mask, kv_cache, cache_index)
        return self.norm(x), new_cache

    def _logits(self, h):
        if self.config.tie_word_embeddings:
            logits = self.embed_tokens.attend(h)
        else:
            logits = self.lm_head(h)
        return logits.astype(jnp.float32)

    # -- public entry points (use through `model.apply(params, ..., method=...)`)

    def __call__(
        self, input_ids, prefix_embeds=None, prefix_mask=None, attention_mask=None, positions=None, return_hidden=False
    ):
        """Teacher-forced forward: logits [B, L, V] (fp32) for the text positions only, and with
        `return_hidden` also the final-norm hidden states of the text positions [B, L, D].

        `attention_mask` [B, L] / `prefix_mask` [B, P]: 1 = real token, 0 = padding (invisible to all).
        `positions` [B, P + L]: RoPE positions of the whole sequence; by default padding does not advance
        the position (positions = cumsum(mask) - 1), which equals 0..n-1 for right-padded rows and matches
        HF generation for left-padded ones.
        """
        h = self.hidden_states(input_ids, prefix_embeds, prefix_mask, attention_mask, positions)
        h = h[:, h.shape[1] - input_ids.shape[1] :]
        logits = self._logits(h)
        return (logits, h) if return_hidden else logits

    def hidden_states(self, input_ids, prefix_embeds=None, prefix_mask=None, attention_mask=None, positions=None):
        """Final-norm hidden states of the whole [prefix | text] sequence, [B, P + L, D] (arguments as in
        `__call__`); the prefix rows are the tactile tokens after reading each other through the decoder."""
        x, valid, ar = self._embed_sequence(input_ids, prefix_embeds, prefix_mask, attention_mask)
        if positions is None:
            positions = jnp.maximum(jnp.cumsum(valid.astype(jnp.int32), axis=1) - 1, 0)
        elif positions.shape != valid.shape:
            raise ValueError(
                f"Qwen3: positions has shape {positions.shape}, expected {valid.shape} "
                "(one position per prefix + text token)"
            )
        h, _ = self._stack(x, positions, make_attn_mask(valid, ar))
        return h

    def prefill(self, input_ids, cache, prefix_embeds=None, prefix_mask=None, attention_mask=None):
        """Run [prefix | prompt] into an empty cache (from `init_cache`); returns (logits of the last
        prompt position [B, V], cache). Padded prompts must be LEFT-padded so that the last position is
        real for every row."""
        x, valid, ar = self._embed_sequence(input_ids, prefix_embeds, prefix_mask, attention_mask)
        b, t = valid.shape
        size = cache["valid"].shape[1]
        if t > size:
            raise ValueError(f"Qwen3.prefill: prefix + prompt is {t} tokens but the cache holds {size}")
        positions = jnp.maximum(jnp.cumsum(valid.astype(jnp.int32), axis=1) - 1, 0)
        # Mask over the whole cache buffer: the written part follows the prefix-LM rule, the rest is empty.
        mask = jnp.pad(make_attn_mask(valid, ar), ((0, 0), (0, 0), (0, size - t)))
        h, kv = self._stack(x, positions, mask, {"k": cache["k"], "v": cache["v"]}, 0)
        new_cache = {
            "k": kv["k"],
            "v": kv["v"],
            "valid": jax.lax.dynamic_update_slice(cache["valid"], valid, (0, 0)),
            "index": jnp.asarray(t, jnp.int32),
            "next_position": jnp.sum(valid.astype(jnp.int32), axis=1),
        }
        return self._logits(h[:, -1]), new_cache

    def decode_step(self, token_ids, cache):
        """One new token per row [B] against the cache; returns (logits [B, V], cache)."""
        b = token_ids.shape[0]
        x = self.embed_tokens(token_ids[:, None])
        index = cache["index"]
        valid = jax.lax.dynamic_update_slice(cache["valid"], jnp.ones((b, 1), bool), (0, index))
        positions = cache["next_position"][:, None]
        # A new token sees everything written before it (prefix and earlier text) and itself.
        mask = valid[:, None, :]
        h, kv = self._stack(x, positions, mask, {"k": cache["k"], "v": cache["v"]}, index)
        new_cache = {
            "k": kv["k"],
            "v": kv["v"],
            "valid": valid,
            "index": index + 1,
            "next_position": cache["next_position"] + 1,
        }
        return self._logits(h[:, 0]), new_cache


def init_cache(config: Qwen3Config, batch: int, max_len: int, dtype: Dtype = jnp.float32) -> dict:
    """An empty KV cache for `max_len` tokens (prefix + prompt + generated): k/v are
    [num_layers, B, max_len, num_kv_heads, head_dim]."""
    shape = (config.num_hidden_layers, batch, max_len, config.num_key_value_heads, config.head_dim)
    return {
        "k": jnp.zeros(shape, dtype),
        "v": jnp.zeros(shape, dtype),
        "valid": jnp.zeros((batch, max_len), bool),
        "index": jnp.zeros((), jnp.int32),
        "next_position": jnp.zeros((batch,), jnp.int32),
    }


def generate(
    model: Qwen3,
    params,
    prefix,
    prompt_ids,
    max_new_tokens: int,
    *,
    prefix_mask=None,
    prompt_mask=None,
    temperature: float = 0.0,
    rng=None,
    eos_id: int = -1,
    pad_id: int = 0,
    stop_at_eos: bool = False,
):
    """Greedy (temperature 0) or temperature sampling of `max_new_tokens` tokens per row, with a KV cache.

    prefix: [B, P, hidden] prefix embeddings or None; prompt_ids: [B, Lp] (at least one token, e.g. <bos>;
    left-pad ragged prompts and pass `prompt_mask`). Returns int32 [B, max_new_tokens]; once a row has
    produced `eos_id` (-1: never stop), its later tokens are `pad_id`. Sampling needs `rng`.
    One compiled program per (model, shapes, max_new_tokens, stop_at_eos); temperature, eos_id and pad_id
    are traced. `stop_at_eos` decodes in a `lax.while_loop` that ends once every row has produced `eos_id`
    (the remaining columns are `pad_id`, exactly what the fixed-length scan writes there), so a T-CoT that
    ends early costs only its own length; the scan (default) always runs `max_new_tokens` steps.
    Call it inside your own jit too: the checks below only read static shapes and Python numbers.
    """
    if max_new_tokens < 1:
        raise ValueError(f"generate: max_new_tokens must be >= 1, got {max_new_tokens}")
    if isinstance(temperature, (int, float)):
        if temperature < 0:
            raise ValueError(f"generate: temperature must be >= 0 (0 = greedy), got {temperature}")
        if temperature > 0 and rng is None:
            raise ValueError("generate: temperature > 0 samples and needs rng=jax.random.key(...)")
    if prompt_ids.ndim != 2 or prompt_ids.shape[1] < 1:
        raise ValueError(f"generate: prompt_ids must be [batch, >=1] (e.g. a <bos> column), got {prompt_ids.shape}")
    total = (0 if prefix is None else prefix.shape[1]) + prompt_ids.shape[1] + max_new_tokens
    if total > model.config.max_position_embeddings:
        raise ValueError(
            f"generate: prefix + prompt + max_new_tokens = {total} tokens exceeds "
            f"max_position_embeddings={model.config.max_position_embeddings}"
        )
    rng = jax.random.key(0) if rng is None else rng
    return _generate(
        model,
        params,
        prefix,
        prompt_ids,
        max_new_tokens,
        prefix_mask,
        prompt_mask,
        jnp.asarray(temperature, jnp.float32),
        rng,
        jnp.asarray(eos_id, jnp.int32),
        jnp.asarray(pad_id, jnp.int32),
        stop_at_eos,
    )


_EOS_CHECK_EVERY = 8


@functools.partial(jax.jit, static_argnames=("model", "max_new_tokens", "stop_at_eos"))
def _generate(
    model,
    params,
    prefix,
    prompt_ids,
    max_new_tokens,
    prefix_mask,
    prompt_mask,
    temperature,
    rng,
    eos_id,
    pad_id,
    stop_at_eos=False,
):
    b, lp = prompt_ids.shape
    p = 0 if prefix is None else prefix.shape[1]
    # stop_at_eos decodes in blocks of _EOS_CHECK_EVERY tokens between checks (a data-dependent loop condition
    # costs a device-to-host sync per iteration on a GPU); the extra tokens of the last block are dropped. The
    # cache keeps its size: steps past the last returned token write at the clamped last slot, which no
    # returned token reads any more, so the returned tokens are computed exactly as by the scan.
    n_blocks = -(-(max_new_tokens - 1) // _EOS_CHECK_EVERY)
    n_decode = 1 + n_blocks * _EOS_CHECK_EVERY if stop_at_eos else max_new_tokens
    cache = init_cache(model.config, b, p + lp + max_new_tokens, model.dtype)

    def pick(logits, key):
        greedy = jnp.argmax(logits, axis=-1).astype(jnp.int32)
        # The sampled branch is computed always (cheap next to the decoder) so temperature can be traced.
        sampled = jax.random.categorical(key, logits / jnp.maximum(temperature, 1e-6), axis=-1).astype(jnp.int32)
        return jnp.where(temperature > 0, sampled, greedy)

    def finish(tok, done):
        tok = jnp.where(done, pad_id, tok)
        return tok, done | (tok == eos_id)

    logits, cache = model.apply(params, prompt_ids, cache, prefix, prefix_mask, prompt_mask, method=Qwen3.prefill)
    keys = jax.random.split(rng, max_new_tokens)
    if n_decode > max_new_tokens:  # the dropped tail's keys: any (its tokens are never returned)
        keys = jnp.concatenate([keys, jax.random.split(jax.random.fold_in(rng, 1), n_decode - max_new_tokens)])
    first, done = finish(pick(logits, keys[0]), jnp.zeros((b,), bool))

    def step(carry, key):
        tok, done, cache = carry
        logits, cache = model.apply(params, tok, cache, method=Qwen3.decode_step)
        nxt, done = finish(pick(logits, key), done)
        return (nxt, done, cache), nxt

    if max_new_tokens == 1:
        return first[:, None]
    if not stop_at_eos:
        _, rest = jax.lax.scan(step, (first, done, cache), keys[1:])
        return jnp.concatenate([first[:, None], rest.T], axis=1)

    out = jnp.full((b, n_decode), pad_id, jnp.int32).at[:, 0].set(first)

    def cond(carry):
        i, _, done, _, _ = carry
        return (i < max_new_tokens) & ~jnp.all(done)

    def body(carry):
        i, tok, done, cache, out = carry
        block_keys = jax.lax.dynamic_slice_in_dim(keys, i, _EOS_CHECK_EVERY)
        (tok, done, cache), toks = jax.lax.scan(step, (tok, done, cache), block_keys, unroll=True)
        out = jax.lax.dynamic_update_slice(out, toks.T, (0, i))
        return i + _EOS_CHECK_EVERY, tok, done, cache, out

    out = jax.lax.while_loop(cond, body, (jnp.asarray(1, jnp.int32), first, done, cache, out))[-1]
    return out[:, :max_new_tokens]


# ----------------------------------------------------------------------------------------------- loss


def next_token_targets(input_ids: jax.Array, attention_mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Teacher-forcing targets: targets[:, t] = input_ids[:, t + 1]; the mask is 1 where both tokens are
    real (the last position, and positions next to padding, predict nothing)."""
    mask = jnp.ones(input_ids.shape, bool) if attention_mask is None else attention_mask.astype(bool)
    targets = jnp.concatenate([input_ids[:, 1:], jnp.zeros_like(input_ids[:, :1])], axis=1)
    tmask = jnp.concatenate([mask[:, 1:] & mask[:, :-1], jnp.zeros_like(mask[:, :1])], axis=1)
    return targets, tmask


def tcot_loss(logits: jax.Array, targets: jax.Array, mask: jax.Array) -> jax.Array:
    """L_sem: mean token-level cross-entropy over the text positions where mask is 1 (fp32)."""
    if logits.shape[:-1] != targets.shape or targets.shape != mask.shape:
        raise ValueError(
            f"tcot_loss: logits {logits.shape}, targets {targets.shape} and mask {mask.shape} must "
            "agree as [B, L, V], [B, L], [B, L]"
        )
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(logp, targets[..., None].astype(jnp.int32), axis=-1)[..., 0]
    m = mask.astype(jnp.float32)
    return jnp.sum(nll * m) / jnp.maximum(jnp.sum(m), 1.0)


# ------------------------------------------------------------------------------------------- counting


def expected_param_count(config: Qwen3Config) -> int:
    """Parameters of a Qwen3 model from its config, written out term by term."""
    c = config
    attn = c.hidden_size * c.head_dim * (2 * c.num_attention_heads + 2 * c.num_key_value_heads) + 2 * c.head_dim
    mlp = 3 * c.hidden_size * c.intermediate_size
    per_layer = attn + mlp + 2 * c.hidden_size
    head = 0 if c.tie_word_embeddings else c.hidden_size * c.vocab_size
    return c.vocab_size * c.hidden_size + c.num_hidden_layers * per_layer + c.hidden_size + head


def abstract_params(config: Qwen3Config) -> Any:
    """Parameter shapes without allocating them (`jax.eval_shape` of init)."""
    model = Qwen3(config)
    ids = jnp.zeros((1, 4), jnp.int32)
    return jax.eval_shape(lambda: model.init(jax.random.key(0), ids))["params"]


def num_params(params: Any) -> int:
    return count_params(params)


def flops_per_token(config: Qwen3Config, context: int) -> float:
    """Approximate forward matmul FLOPs per token at an attention context length (2 per multiply-add;
    the LM head counts, the embedding lookup and the norms' few parameters are noise)."""
    c = config
    dense = expected_param_count(dataclasses.replace(c, tie_word_embeddings=False)) - c.vocab_size * c.hidden_size
    attn = 2 * c.num_hidden_layers * c.num_attention_heads * c.head_dim * context
    return float(2 * dense + 2 * attn)


__all__ = [
    "Qwen3Config",
    "QWEN3_PRESETS",
    "qwen3_preset",
    "Qwen3",
    "init_cache",
    "generate",
    "tcot_loss",
    "next_token_targets",
    "expected_param_count",
    "abstract_params",
    "num_params",
    "rope_cos_sin",
    "apply_rope",
    "flops_per_token",
]
