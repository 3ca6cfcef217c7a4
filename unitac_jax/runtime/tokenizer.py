"""The artefact's tokenizer on the robot side: an instruction string -> the chunk function's instruction ids.

Reads the SimTokenizer JSON the exporter copies into the artefact (tokenizer.json) with the stdlib and numpy
only: the robot computer has no `unitac_jax.models`. The split rule and the ids must be those of
`unitac_jax.models.tokenizer.SimTokenizer`, and the layout that of training's instruction encoding
(`policy.text.encode_texts`: <bos> text <eos>, right-padded with <pad>); tests/runtime/test_tokenizer.py
compares both on the task instructions.
"""

from __future__ import annotations

import json
import re
from typing import Mapping

import numpy as np

TOKENIZER_TYPE = "unitac_jax.SimTokenizer"
SPECIAL_TOKENS = ("<pad>", "<bos>", "<eos>", "<unk>")
# Words (letters and '_'), single digits, newlines and every other non-space character on its own, after
# lowercasing: SimTokenizer's rule, copied because the runtime may not import the model side.
_TOKEN = re.compile(r"\n|[a-z_]+|[0-9]|[^\s]")


class TokenizerError(ValueError):
    """The tokenizer file is not one this runtime reads, or an instruction cannot be encoded."""


class InstructionTokenizer:
    """Encodes instructions exactly as training did for the model this artefact holds."""

    def __init__(
        self,
        data: Mapping,
        instruction_len: int,
        add_bos: bool = True,
        add_eos: bool = True,
        instructions: Mapping[str, str] | None = None,
    ):
        if not isinstance(data, Mapping) or data.get("type") != TOKENIZER_TYPE:
            raise TokenizerError(
                f"tokenizer.json is not a {TOKENIZER_TYPE} file "
                f"(type={data.get('type') if isinstance(data, Mapping) else None!r})"
            )
        tokens = data.get("tokens")
        if not isinstance(tokens, list) or tuple(tokens[:4]) != SPECIAL_TOKENS or len(set(tokens)) != len(tokens):
            raise TokenizerError(
                f"tokenizer.json's vocabulary must be unique tokens starting with {list(SPECIAL_TOKENS)}"
            )
        self.tokens = tokens
        self.index = {t: i for i, t in enumerate(tokens)}
        self.pad_id, self.bos_id, self.eos_id, self.unk_id = 0, 1, 2, 3
        self.instruction_len = int(instruction_len)
        self.add_bos, self.add_eos = bool(add_bos), bool(add_eos)
        self.instructions = dict(instructions or {})

    @classmethod
    def from_file(cls, path: str, instruction_len: int, **kwargs) -> "InstructionTokenizer":
        with open(path, encoding="utf-8") as f:
            return cls(json.load(f), instruction_len, **kwargs)

    def unknown_tokens(self, text: str) -> list[str]:
        return [p for p in _TOKEN.findall(text.lower()) if p not in self.index]

    def encode(self, text: str, strict: bool = False) -> np.ndarray:
        """i32[instruction_len]: the ids `run_control_loop` takes. Unknown words become <unk> as in training;
        `strict` refuses them instead (a robot operator's typo then fails loudly rather than reaching the model)."""
        if strict and self.unknown_tokens(text):
            raise TokenizerError(f"instruction words not in the model's vocabulary: {self.unknown_tokens(text)[:10]}")
        ids = [self.index.get(p, self.unk_id) for p in _TOKEN.findall(text.lower())]
        ids = ([self.bos_id] if self.add_bos else []) + ids + ([self.eos_id] if self.add_eos else [])
        if len(ids) > self.instruction_len:
            raise TokenizerError(
                f"instruction needs {len(ids)} tokens, the model takes {self.instruction_len}; shorten it"
            )
        out = np.full((self.instruction_len,), self.pad_id, np.int32)
        out[: len(ids)] = ids
        return out

    def encode_task(self, task: str, strict: bool = True) -> np.ndarray:
        """The ids of a training task's instruction, by task name (the manifest's ``tokenizer.instructions``)."""
        if task not in self.instructions:
            raise TokenizerError(
                f"task {task!r} is not one the model was trained on; known: {sorted(self.instructions)}"
            )
        return self.encode(self.instructions[task], strict=strict)
