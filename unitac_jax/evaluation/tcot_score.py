"""Generated T-CoT text scored against the simulator's ground-truth contact labels.

The T-CoT head writes structured text (`data.tcot`: stage · intensity · visibility · slip · dominant
modality · guidance, each clause from a closed set of paraphrases); `data.labels` computes the same quantities
from the privileged sim state. A generated text is parsed leniently (`tcot.parse_tcot(strict=False)`: unknown
clauses skipped, an absent or contradictory field counts as not stated) and each field compared with the
labels of the step it was generated at:

- accuracy per field: the stated value is the label's (a field not stated is wrong), for the contact state
  (`stage`), the force level (`intensity_level`), slip (`slip_risk`), visibility per camera, the dominant
  modality and the guidance the labels imply;
- for the ordered fields (force level none < light < moderate < strong, slip risk low < medium < high):
  `within_one` (the stated level at most one step off) and `mean_abs_error` in levels, both over the texts
  that state the field (`stated` says how many did), since an ordinal error of two levels is a worse reading
  of the pads than one of one level.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from unitac_jax.data import tcot as tcot_lib
from unitac_jax.schema import DOMINANT_MODALITIES, INTENSITIES, SLIP_RISKS, STAGES

NOMINAL_FIELDS = ("stage", "dominant", "guidance", "visible_wrist", "visible_first_person")
ORDERED_FIELDS = {"intensity_level": INTENSITIES, "slip_risk": SLIP_RISKS}
SCORED_FIELDS = (
    "stage",
    "intensity_level",
    "slip_risk",
    "visible_wrist",
    "visible_first_person",
    "dominant",
    "guidance",
)
_VOCABS = {"stage": STAGES, "intensity_level": INTENSITIES, "slip_risk": SLIP_RISKS, "dominant": DOMINANT_MODALITIES}


def _index(value: Any, vocab: Sequence[str]) -> int:
    return vocab.index(value) if isinstance(value, str) else int(np.asarray(value))


def truth(labels: Mapping[str, Any]) -> dict[str, int]:
    """One step's labels (a mapping or `episode.Labels` of scalars: stage, intensity_level, slip_risk, visible
    [2], dominant; ints or names) → the index of every scored field."""
    get = (lambda k: labels[k]) if isinstance(labels, Mapping) else (lambda k: getattr(labels, k))
    out = {f: _index(get(f), v) for f, v in _VOCABS.items()}
    vis = np.asarray(get("visible")).astype(bool).reshape(-1)
    out["visible_wrist"], out["visible_first_person"] = int(vis[0]), int(vis[1])
    out["guidance"] = int(
        tcot_lib.guidance_index(out["stage"], out["intensity_level"], out["slip_risk"], vis[0], vis[1])
    )
    return out


def stated(text: str) -> dict[str, int | None]:
    """What a generated text says, field by field (None: not stated, or stated twice differently)."""
    got = tcot_lib.parse_tcot(text, strict=False)
    out = {f: got[f] for f in ("stage", "intensity_level", "slip_risk", "dominant", "guidance")}
    vis = got["visible"]
    out["visible_wrist"] = None if vis is None else int(vis[0])
    out["visible_first_person"] = None if vis is None else int(vis[1])
    return out


def score_texts(texts: Sequence[str], labels: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Scores of generated texts against the labels of the steps they were generated at (one each):
    {"n", "accuracy": {field: share}, "stated": {field: share}, "all_correct", and per ordered field
    "within_one" and "mean_abs_error" (over the texts stating it; None when none did)}."""
    if len(texts) != len(labels):
        raise ValueError(f"score_texts: {len(texts)} texts but {len(labels)} label sets")
    if not texts:
        raise ValueError("score_texts: nothing to score")
    said = [stated(t) for t in texts]
    true = [truth(lab) for lab in labels]
    out: dict[str, Any] = {"n": len(texts), "accuracy": {}, "stated": {}, "within_one": {}, "mean_abs_error": {}}
    right = np.ones(len(texts), bool)
    for f in SCORED_FIELDS:
        got = [s[f] for s in said]
        ok = np.array([g is not None and g == t[f] for g, t in zip(got, true)])
        right &= ok
        out["accuracy"][f] = float(ok.mean())
        out["stated"][f] = float(np.mean([g is not None for g in got]))
        if f in ORDERED_FIELDS:
            err = np.array([abs(g - t[f]) for g, t in zip(got, true) if g is not None], float)
            out["within_one"][f] = float(np.mean(err <= 1)) if err.size else None
            out["mean_abs_error"][f] = float(err.mean()) if err.size else None
    out["all_correct"] = float(right.mean())
    return out


def flat_scores(scores: Mapping[str, Any]) -> dict[str, float]:
    """`score_texts`'s result as one flat {name: value} dict (a report row's "tcot_score"), n included."""
    out = {"n": scores["n"], "all_correct": scores["all_correct"]}
    for group in ("accuracy", "within_one", "mean_abs_error"):
        for f, v in scores[group].items():
            if v is not None:
                out[f"{f}" if group == "accuracy" else f"{f}_{group}"] = v
    return out
