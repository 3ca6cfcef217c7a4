"""Tokenizers for the T-CoT head.

`SimTokenizer` — a small deterministic word-level tokenizer for the sim T-CoT vocabulary (default).
Text is lowercased and split into tokens: words (runs of letters and '_'), single digits (so numbers such
as "4.3" need only ten digit tokens and '.'), newlines, and every other non-space character on its own
("first-person" is first / - / person). Spacing is not stored in the tokens: `decode` re-spaces by the
rules of ordinary English text, so a vocabulary can equally be built from running text or from a plain
word list:

- one space between tokens, except
- none before closing punctuation  . , ; : ! ? ) ] } %  and none after opening  ( [ {
- none on either side of  - / '  ("first-person", "and/or", "gripper's")
- none between digits, nor around . , : between digits ("4.3", "1,000", "10:30")
- none next to a newline.

Hence the exact round trip

    decode(encode(text)) == normalize(text)        for text whose tokens are all in the vocabulary,

and `normalize(text) == text` for text written in that canonical form, lowercase — which is how the sim's
T-CoT renderer writes (up to case). Unknown tokens become <unk> (id 3) and `decode` shows them as the
literal word "<unk>", so a lossy encode is visible rather than silent; `encode(..., strict=True)` raises
instead, naming them. Ids: <pad>=0, <bos>=1, <eos>=2, <unk>=3, then tokens by descending frequency in
the build texts (ties alphabetical), so the vocabulary does not depend on the order of the texts.

`HFTokenizer` — a Hugging Face `tokenizer.json` through the optional `tokenizers` package
(pip install unitac_jax[hf]), with the same encode / decode / encode_batch interface.
"""

from __future__ import annotations

import collections
import json
import os
import re
from typing import Iterable, Sequence

import numpy as np

PAD, BOS, EOS, UNK = "<pad>", "<bos>", "<eos>", "<unk>"
SPECIAL_TOKENS = (PAD, BOS, EOS, UNK)

_TOKEN = re.compile(r"\n|[a-z_]+|[0-9]|[^\s]")
_NO_SPACE_BEFORE = frozenset(".,;:!?)]}%-/'\n")
_NO_SPACE_AFTER = frozenset("([{-/'\n")
_BETWEEN_DIGITS = frozenset(".,:")


def _split(text: str) -> list[str]:
    return _TOKEN.findall(text.lower())


def _join(tokens: Sequence[str]) -> str:
    """Tokens -> text by the spacing rules in the module docstring."""
    out = []
    for i, tok in enumerate(tokens):
        prev = tokens[i - 1] if i else None
        glue = (
            prev is None
            or tok in _NO_SPACE_BEFORE
            or prev in _NO_SPACE_AFTER
            or (tok.isdigit() and prev.isdigit())
            or (tok.isdigit() and prev in _BETWEEN_DIGITS and i >= 2 and tokens[i - 2].isdigit())
        )
        out.append(tok if glue else " " + tok)
    return "".join(out)


def _pad_rows(
    rows: Sequence[Sequence[int]], max_len: int | None, pad_id: int, truncate: bool, left: bool
) -> tuple[np.ndarray, np.ndarray]:
    length = max((len(r) for r in rows), default=0) if max_len is None else max_len
    ids = np.full((len(rows), length), pad_id, np.int32)
    mask = np.zeros((len(rows), length), bool)
    for i, r in enumerate(rows):
        if len(r) > length:
            if not truncate:
                raise ValueError(
                    f"encode_batch: text {i} is {len(r)} tokens, longer than max_len={length}; "
                    "raise max_len or pass truncate=True"
                )
            r = r[:length]
        n = len(r)
        sl = slice(length - n, length) if left else slice(0, n)
        ids[i, sl] = r
        mask[i, sl] = True
    return ids, mask


class SimTokenizer:
    """Word-level tokenizer for the sim T-CoT texts; build with `from_texts`, persist with save/load."""

    def __init__(self, tokens: Sequence[str]):
        tokens = list(tokens)
        if tuple(tokens[:4]) != SPECIAL_TOKENS:
            raise ValueError(f"SimTokenizer: the vocabulary must start with {list(SPECIAL_TOKENS)}, got {tokens[:4]}")
        if len(set(tokens)) != len(tokens):
            dup = [t for t, n in collections.Counter(tokens).items() if n > 1]
            raise ValueError(f"SimTokenizer: duplicate tokens in the vocabulary: {dup[:5]}")
        self.tokens = tokens
        self.index = {t: i for i, t in enumerate(tokens)}
        self.pad_id, self.bos_id, self.eos_id, self.unk_id = 0, 1, 2, 3

    @property
    def vocab_size(self) -> int:
        return len(self.tokens)

    @classmethod
    def from_texts(cls, texts: Iterable[str], min_count: int = 1, max_size: int | None = None) -> "SimTokenizer":
        """Vocabulary of every token seen at least `min_count` times in `texts` (running text or word
        lists alike), most frequent first, at most `max_size` tokens in all (specials included)."""
        counts = collections.Counter(p for t in texts for p in _split(t))
        ranked = sorted((p for p, n in counts.items() if n >= min_count), key=lambda p: (-counts[p], p))
        if max_size is not None:
            if max_size < len(SPECIAL_TOKENS):
                raise ValueError(f"SimTokenizer: max_size={max_size} leaves no room for the 4 special tokens")
            ranked = ranked[: max_size - len(SPECIAL_TOKENS)]
        return cls(list(SPECIAL_TOKENS) + ranked)

    @staticmethod
    def normalize(text: str) -> str:
        """The form `decode(encode(text))` returns when every token is known."""
        return _join(_split(text))

    def unknown_tokens(self, text: str) -> list[str]:
        return [p for p in _split(text) if p not in self.index]

    def encode(self, text: str, add_bos: bool = False, add_eos: bool = False, strict: bool = False) -> list[int]:
        ids = []
        for p in _split(text):
            i = self.index.get(p)
            if i is None:
                if strict:
                    raise ValueError(
                        f"SimTokenizer: tokens not in the vocabulary: {self.unknown_tokens(text)[:10]}; "
                        "rebuild the vocabulary from texts that include them"
                    )
                i = self.unk_id
            ids.append(i)
        return ([self.bos_id] if add_bos else []) + ids + ([self.eos_id] if add_eos else [])

    def decode(self, ids: Iterable[int], stop_at_eos: bool = True) -> str:
        """Text of `ids`; <pad> and <bos> are dropped, decoding stops at the first <eos> (unless
        stop_at_eos is False, then <eos> is dropped too); <unk> shows as the word "<unk>"."""
        out = []
        for i in (int(x) for x in ids):
            if i == self.eos_id and stop_at_eos:
                break
            if i in (self.pad_id, self.bos_id, self.eos_id):
                continue
            if not 0 <= i < len(self.tokens):
                raise ValueError(f"SimTokenizer.decode: id {i} is outside the vocabulary (size {len(self.tokens)})")
            out.append(self.tokens[i])
        return _join(out)

    def encode_batch(
        self,
        texts: Sequence[str],
        max_len: int | None = None,
        add_bos: bool = True,
        add_eos: bool = True,
        truncate: bool = False,
        left_pad: bool = False,
        strict: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(ids int32 [N, max_len], mask bool [N, max_len]) padded with <pad>; right padding for training,
        `left_pad=True` for generation prompts."""
        rows = [self.encode(t, add_bos, add_eos, strict) for t in texts]
        return _pad_rows(rows, max_len, self.pad_id, truncate, left_pad)

    def to_json(self) -> str:
        return json.dumps(
            {"type": "unitac_jax.SimTokenizer", "version": 1, "tokens": self.tokens}, ensure_ascii=False, indent=0
        )

    def save(self, path: str) -> None:
        with open(path, "w", encoding="utf-8") as f:
            f.write(self.to_json())

    @classmethod
    def from_json(cls, text: str) -> "SimTokenizer":
        data = json.loads(text)
        if data.get("type") != "unitac_jax.SimTokenizer":
            raise ValueError(
                f"not a SimTokenizer file (type={data.get('type')!r}); an HF tokenizer.json loads with HFTokenizer"
            )
        return cls(data["tokens"])

    @classmethod
    def load(cls, path: str) -> "SimTokenizer":
        with open(path, encoding="utf-8") as f:
            return cls.from_json(f.read())


class HFTokenizer:
    """A Hugging Face `tokenizer.json` (e.g. Qwen3's byte-level BPE) through the `tokenizers` package.

    `path` is the tokenizer.json or its directory; special-token names come from tokenizer_config.json
    beside it when present (Qwen3: eos "<|im_end|>", pad "<|endoftext|>", no bos), else from arguments.
    """

    def __init__(
        self, path: str, eos_token: str | None = None, pad_token: str | None = None, bos_token: str | None = None
    ):
        try:
            from tokenizers import Tokenizer
        except ImportError:
            raise ImportError(
                "HFTokenizer needs the Hugging Face `tokenizers` package: "
                "pip install unitac_jax[hf]  (or pip install tokenizers)"
            ) from None
        directory = path if os.path.isdir(path) else os.path.dirname(path)
        file = os.path.join(path, "tokenizer.json") if os.path.isdir(path) else path
        if not os.path.exists(file):
            raise FileNotFoundError(f"HFTokenizer: {file} does not exist")
        self._tok = Tokenizer.from_file(file)
        cfg_path = os.path.join(directory, "tokenizer_config.json")
        cfg = {}
        if os.path.exists(cfg_path):
            with open(cfg_path, encoding="utf-8") as f:
                cfg = json.load(f)

        def special(arg, key):
            name = arg if arg is not None else cfg.get(key)
            if isinstance(name, dict):  # older configs store AddedToken dicts
                name = name.get("content")
            if name is None:
                return None
            i = self._tok.token_to_id(name)
            if i is None:
                raise ValueError(f"HFTokenizer: special token {name!r} ({key}) is not in {file}")
            return i

        self.eos_id = special(eos_token, "eos_token")
        self.pad_id = special(pad_token, "pad_token")
        self.bos_id = special(bos_token, "bos_token")
        if self.pad_id is None:
            self.pad_id = self.eos_id if self.eos_id is not None else 0

    @property
    def vocab_size(self) -> int:
        return self._tok.get_vocab_size(with_added_tokens=True)

    def token_to_id(self, token: str) -> int | None:
        return self._tok.token_to_id(token)

    def encode(self, text: str, add_bos: bool = False, add_eos: bool = False) -> list[int]:
        ids = list(self._tok.encode(text, add_special_tokens=False).ids)
        if add_bos:
            if self.bos_id is None:
                raise ValueError("HFTokenizer: add_bos=True but this tokenizer has no bos token")
            ids = [self.bos_id] + ids
        if add_eos:
            if self.eos_id is None:
                raise ValueError("HFTokenizer: add_eos=True but this tokenizer has no eos token")
            ids = ids + [self.eos_id]
        return ids

    def decode(self, ids: Iterable[int], stop_at_eos: bool = True) -> str:
        ids = [int(i) for i in ids]
        if stop_at_eos and self.eos_id is not None and self.eos_id in ids:
            ids = ids[: ids.index(self.eos_id)]
        return self._tok.decode(ids, skip_special_tokens=True)

    def encode_batch(
        self,
        texts: Sequence[str],
        max_len: int | None = None,
        add_bos: bool = False,
        add_eos: bool = True,
        truncate: bool = False,
        left_pad: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        rows = [self.encode(t, add_bos, add_eos) for t in texts]
        return _pad_rows(rows, max_len, self.pad_id, truncate, left_pad)


__all__ = ["SimTokenizer", "HFTokenizer", "SPECIAL_TOKENS", "PAD", "BOS", "EOS", "UNK"]
