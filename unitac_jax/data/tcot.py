"""Tactile chain of thought (T-CoT): contact labels ↔ structured text with wording variation.

Structure (fixed, so generated text can be scored against labels): six clauses in this order,

    stage · intensity · visibility · slip · dominant modality · guidance

each clause drawn from a closed set of paraphrases (three per value), grouped into sentences by one of
a few join patterns (", while ", ", and ", "; " between adjacent clauses, or a full stop). The guidance
clause follows from the other labels by `guidance_index` (rules below). Example (variant 0, join 1):

    "Physical interaction takes place. Contact force is strong. Vision is largely occluded, while
     tactile signals exhibit rapid changes and potential slip. Tactile feedback should dominate the
     decision. Tighten the grip and slow down to stop the slip."

Parsing splits sentences on ". " and clauses on the join connectors, then looks each clause up (case
insensitive) in a table built from every paraphrase, so parsing is the exact inverse of rendering for
every variant by construction; the table is checked for ambiguity at import.

A variant is a mixed-radix integer in [0, NUM_VARIANTS): one paraphrase choice per field plus the join
pattern (`variant_digits`). Rendering is host-side Python (text is produced once per dataset);
`render_tcot_episode` renders only the distinct (labels, variant) combinations of an episode.
"""

from __future__ import annotations

import re
from typing import Any, Mapping, Sequence

import numpy as np

from unitac_jax.schema import CAMERAS, DOMINANT_MODALITIES, INTENSITIES, SLIP_RISKS, STAGES

GUIDANCES = ("approach", "approach_blind", "transport", "secure", "comply", "ease", "regrip")
VISIBILITIES = ((True, True), (True, False), (False, True), (False, False))  # (wrist, first_person)

# Clause order in the text; each entry: field name, the value names, paraphrases per value.
_PHRASES: dict[str, dict[Any, tuple[str, str, str]]] = {
    "stage": {
        "loose": (
            "no physical contact is made",
            "the gripper moves freely without contact",
            "nothing is touched yet",
        ),
        "holding": (
            "the object is held in the grasp",
            "the gripper is holding the object",
            "the object is grasped between the fingers",
        ),
        "contact": (
            "physical interaction takes place",
            "the held object is in contact with the environment",
            "the object presses against its surroundings",
        ),
    },
    "intensity_level": {
        "none": ("contact force is absent", "the pads register no force", "no force is sensed"),
        "light": ("contact force is light", "the pads sense a light force", "a gentle force is applied"),
        "moderate": (
            "contact force is moderate",
            "the pads sense a moderate force",
            "a firm but moderate force is applied",
        ),
        "strong": ("contact force is strong", "the pads sense a strong force", "a heavy force is applied"),
    },
    "visible": {
        (True, True): (
            "the contact region is clearly visible from both cameras",
            "vision observes the contact region from both views",
            "both cameras see the contact region",
        ),
        (True, False): (
            "the contact region is visible from the wrist camera but occluded from the first-person view",
            "only the wrist camera sees the contact region",
            "the first-person view is occluded but the wrist camera sees the contact region",
        ),
        (False, True): (
            "the contact region is visible from the first-person camera but occluded from the wrist view",
            "only the first-person camera sees the contact region",
            "the wrist view is occluded but the first-person camera sees the contact region",
        ),
        (False, False): (
            "vision is largely occluded",
            "the contact region is hidden from both cameras",
            "neither camera sees the contact region",
        ),
    },
    "slip_risk": {
        "low": (
            "tactile signals are steady with little risk of slip",
            "the tactile pattern is stable and slip is unlikely",
            "no sign of slip appears",
        ),
        "medium": (
            "tactile signals shift slightly with some risk of slip",
            "the tactile pattern drifts and slip may begin",
            "a moderate risk of slip is present",
        ),
        "high": (
            "tactile signals exhibit rapid changes and potential slip",
            "the tactile pattern changes quickly and slip is likely",
            "a high risk of slip is present",
        ),
    },
    "dominant": {
        "vision": (
            "visual feedback should dominate the decision",
            "vision should lead the decision",
            "the decision should rely mainly on vision",
        ),
        "balanced": (
            "vision and touch should be weighed equally",
            "visual and tactile feedback should be balanced",
            "the decision should combine vision and touch",
        ),
        "tactile": (
            "tactile feedback should dominate the decision",
            "touch should lead the decision",
            "the decision should rely mainly on touch",
        ),
    },
    "guidance": {
        "approach": (
            "approach the target under visual guidance",
            "move toward the target using the camera view",
            "continue the approach guided by vision",
        ),
        "approach_blind": (
            "approach slowly and wait for the first touch",
            "move cautiously until contact is felt",
            "advance carefully until the pads detect contact",
        ),
        "transport": (
            "carry the object toward the target",
            "transport the object to the goal",
            "move the held object toward its target",
        ),
        "secure": (
            "keep the grip firm and move carefully",
            "hold the object securely and limit accelerations",
            "maintain grip force and move gently",
        ),
        "comply": (
            "keep contact steady and correct the pose by touch",
            "follow the contact with small compliant corrections",
            "maintain contact and let touch guide fine adjustments",
        ),
        "ease": (
            "reduce the pressing force to avoid damage",
            "back off slightly to lower the contact force",
            "ease the applied force and stay compliant",
        ),
        "regrip": (
            "tighten the grip and slow down to stop the slip",
            "increase grip force and reduce speed to prevent slip",
            "secure the grasp before moving any further",
        ),
    },
}
FIELDS = tuple(_PHRASES)  # clause order
_VOCABS: dict[str, tuple] = {
    "stage": STAGES,
    "intensity_level": INTENSITIES,
    "visible": VISIBILITIES,
    "slip_risk": SLIP_RISKS,
    "dominant": DOMINANT_MODALITIES,
    "guidance": GUIDANCES,
}
NUM_PARAPHRASES = 3
# Join patterns: connector after clause i (i = 0..4); "." ends the sentence.
_J = ". "
JOIN_PATTERNS = (
    (_J, _J, _J, _J, _J),
    (_J, _J, ", while ", _J, _J),  # "Vision is largely occluded, while tactile signals …"
    (", and ", _J, "; ", _J, _J),
    (", and ", _J, ", while ", ". ", "; "),
)
CONNECTORS = (", while ", ", and ", "; ")
_SPLIT_CLAUSES = re.compile(r", while |, and |; ")
_SPLIT_SENTENCES = re.compile(r"\.\s+|\.$")
RADICES = (NUM_PARAPHRASES,) * len(FIELDS) + (len(JOIN_PATTERNS),)
NUM_VARIANTS = int(np.prod(RADICES))
TOKEN_PATTERN = re.compile(r"[A-Za-z]+(?:-[A-Za-z]+)*|[.,;]")


class TCoTParseError(ValueError):
    """Text that no T-CoT variant produces; `.sentence` holds the offending sentence."""

    def __init__(self, message: str, sentence: str):
        super().__init__(message)
        self.sentence = sentence


def _check_tables() -> dict[str, tuple[str, int]]:
    """Clause text → (field, value index); refuse ambiguous or unsplittable phrasings at import."""
    table: dict[str, tuple[str, int]] = {}
    for field, by_value in _PHRASES.items():
        vocab = _VOCABS[field]
        if tuple(by_value) != tuple(vocab):
            raise AssertionError(f"T-CoT phrases for {field!r} must list values in order {vocab}")
        for vi, phrases in enumerate(by_value.values()):
            if len(phrases) != NUM_PARAPHRASES:
                raise AssertionError(f"T-CoT {field}={vocab[vi]!r} needs {NUM_PARAPHRASES} paraphrases")
            for p in phrases:
                if p != p.lower() or "." in p or _SPLIT_CLAUSES.search(p) or "," in p or ";" in p:
                    raise AssertionError(f"T-CoT clause {p!r} must be lower case without . , ; or connectors")
                if p in table and table[p] != (field, vi):
                    raise AssertionError(f"T-CoT clause {p!r} is ambiguous: {table[p]} and {(field, vi)}")
                table[p] = (field, vi)
    return table


_CLAUSE_TABLE = _check_tables()


def variant_digits(variant: int) -> tuple[int, ...]:
    """Mixed-radix digits of a variant: one paraphrase index per field, then the join pattern."""
    if not 0 <= int(variant) < NUM_VARIANTS:
        raise ValueError(f"T-CoT variant {variant} out of range; expected 0..{NUM_VARIANTS - 1}")
    digits, v = [], int(variant)
    for r in RADICES:
        digits.append(v % r)
        v //= r
    return tuple(digits)


def variant_index(paraphrases: Sequence[int], join: int) -> int:
    """Inverse of `variant_digits`."""
    v, scale = 0, 1
    for d, r in zip(tuple(paraphrases) + (join,), RADICES):
        if not 0 <= d < r:
            raise ValueError(f"T-CoT digit {d} out of range 0..{r - 1}")
        v += d * scale
        scale *= r
    return v


def guidance_index(
    stage: Any, intensity_level: Any, slip_risk: Any, visible_wrist: Any, visible_first_person: Any
) -> Any:
    """The guidance that follows from the labels (ints → int; numpy arrays → int8 array, vectorised).

    First rule that holds: high slip → regrip; contact with strong force → ease; contact → comply;
    holding with medium slip → secure; holding → transport; loose with the contact region seen by some
    camera → approach; loose and unseen → approach_blind.
    """
    if all(np.ndim(a) == 0 for a in (stage, intensity_level, slip_risk, visible_wrist, visible_first_person)):
        return _guidance_scalar(
            int(stage), int(intensity_level), int(slip_risk), bool(visible_wrist) or bool(visible_first_person)
        )
    stage = np.asarray(stage)
    seen = np.asarray(visible_wrist, bool) | np.asarray(visible_first_person, bool)
    conditions = [
        np.asarray(slip_risk) == _HIGH,
        (stage == _CONTACT) & (np.asarray(intensity_level) == _STRONG),
        stage == _CONTACT,
        (stage == _HOLDING) & (np.asarray(slip_risk) == _MEDIUM),
        stage == _HOLDING,
        seen,
    ]
    choices = [GUIDANCES.index(g) for g in ("regrip", "ease", "comply", "secure", "transport", "approach")]
    return np.select(conditions, choices, default=GUIDANCES.index("approach_blind")).astype(np.int8)


_HIGH, _MEDIUM = SLIP_RISKS.index("high"), SLIP_RISKS.index("medium")
_CONTACT, _HOLDING = STAGES.index("contact"), STAGES.index("holding")
_STRONG = INTENSITIES.index("strong")


def _guidance_scalar(stage: int, level: int, slip: int, seen: bool) -> int:
    if slip == _HIGH:
        name = "regrip"
    elif stage == _CONTACT:
        name = "ease" if level == _STRONG else "comply"
    elif stage == _HOLDING:
        name = "secure" if slip == _MEDIUM else "transport"
    else:
        name = "approach" if seen else "approach_blind"
    return GUIDANCES.index(name)


def _index(value: Any, vocab: Sequence[str], field: str) -> int:
    if isinstance(value, str):
        if value not in vocab:
            raise ValueError(f"T-CoT label {field}={value!r} unknown; expected one of {tuple(vocab)}")
        return vocab.index(value)
    i = int(np.asarray(value))
    if not 0 <= i < len(vocab):
        raise ValueError(f"T-CoT label {field}={i} out of range; expected 0..{len(vocab) - 1} for {tuple(vocab)}")
    return i


def _get(labels: Any, key: str) -> Any:
    return labels[key] if isinstance(labels, Mapping) else getattr(labels, key)


def _label_indices(labels: Any) -> dict[str, int]:
    """Mapping or `episode.Labels` at one step → value index per text field (guidance derived)."""
    vis = np.asarray(_get(labels, "visible")).astype(bool).reshape(-1)
    if vis.shape != (len(CAMERAS),):
        raise ValueError(f"T-CoT label 'visible' must hold one bool per camera {CAMERAS}, got {vis.shape}")
    out = {
        "stage": _index(_get(labels, "stage"), STAGES, "stage"),
        "intensity_level": _index(_get(labels, "intensity_level"), INTENSITIES, "intensity_level"),
        "visible": VISIBILITIES.index((bool(vis[0]), bool(vis[1]))),
        "slip_risk": _index(_get(labels, "slip_risk"), SLIP_RISKS, "slip_risk"),
        "dominant": _index(_get(labels, "dominant"), DOMINANT_MODALITIES, "dominant"),
    }
    out["guidance"] = guidance_index(out["stage"], out["intensity_level"], out["slip_risk"], vis[0], vis[1])
    return out


def _render_indices(idx: Mapping[str, int], digits: Sequence[int]) -> str:
    clauses = [_PHRASES[f][_VOCABS[f][idx[f]]][digits[k]] for k, f in enumerate(FIELDS)]
    joins = JOIN_PATTERNS[digits[-1]]
    parts, start = [], True
    for k, clause in enumerate(clauses):
        parts.append(clause[0].upper() + clause[1:] if start else clause)
        sep = joins[k] if k < len(joins) else "."
        parts.append(sep)
        start = sep.startswith(".")
    return "".join(parts).rstrip()


def render_tcot(labels: Any, variant: int | np.random.Generator = 0) -> str:
    """Render one step's labels (mapping or `Labels` of scalars; ints or names) into T-CoT text.

    `variant` is an index in [0, NUM_VARIANTS) or a numpy Generator to draw one from.
    """
    if isinstance(variant, np.random.Generator):
        variant = int(variant.integers(NUM_VARIANTS))
    return _render_indices(_label_indices(labels), variant_digits(variant))


def _split(text: str) -> list[tuple[str, list[str]]]:
    text = " ".join(text.split())
    sentences = [s for s in _SPLIT_SENTENCES.split(text) if s.strip()]
    return [(s, [c.strip() for c in _SPLIT_CLAUSES.split(s)]) for s in sentences]


def parse_tcot(text: str, strict: bool = True) -> dict[str, Any]:
    """Text → {"stage", "intensity_level", "slip_risk", "dominant", "guidance": int, "visible": (bool, bool)}.

    Strict mode is the inverse of `render_tcot` on every variant and raises `TCoTParseError` naming the
    offending sentence on anything else (unknown clause, missing/repeated/out-of-order field, a
    guidance that does not follow from the other labels, text without a final full stop). Lenient
    mode (strict=False) never raises: unknown clauses are skipped, absent or contradictory fields are
    None, for scoring generated text.
    """
    if not isinstance(text, str):
        raise TypeError(f"parse_tcot expects a str, got {type(text).__name__}")
    found: dict[str, list[int]] = {f: [] for f in FIELDS}
    order: list[str] = []
    stripped = text.strip()
    if strict and not stripped.endswith("."):
        raise TCoTParseError(f"T-CoT text must end with a full stop; last sentence {stripped[-80:]!r}", stripped[-80:])
    for sentence, clauses in _split(text):
        for clause in clauses:
            hit = _CLAUSE_TABLE.get(clause.lower())
            if hit is None:
                if strict:
                    expect = FIELDS[len(order)] if len(order) < len(FIELDS) else None
                    what = (
                        f"expected a {expect!r} clause such as {_PHRASES[expect][_VOCABS[expect][0]][0]!r}"
                        if expect
                        else "expected nothing after the guidance"
                    )
                    raise TCoTParseError(
                        f"T-CoT: cannot parse clause {clause!r} in sentence {sentence!r}; {what}", sentence
                    )
                continue
            field, value = hit
            if strict:
                k = len(order)
                if k >= len(FIELDS) or FIELDS[k] != field:
                    expect = FIELDS[k] if k < len(FIELDS) else "end of text"
                    raise TCoTParseError(
                        f"T-CoT: sentence {sentence!r} has a {field!r} clause where {expect!r} was expected (order {FIELDS})",
                        sentence,
                    )
            order.append(field)
            found[field].append(value)
    if strict and len(order) < len(FIELDS):
        last = _split(text)[-1][0] if _split(text) else ""
        raise TCoTParseError(
            f"T-CoT: text ends after {order}; missing {list(FIELDS[len(order) :])} (last sentence {last!r})", last
        )

    def pick(field: str) -> int | None:
        values = set(found[field])
        return found[field][0] if len(values) == 1 else None

    out: dict[str, Any] = {f: pick(f) for f in FIELDS if f != "visible"}
    vis = pick("visible")
    out["visible"] = VISIBILITIES[vis] if vis is not None else None
    if strict:
        expected = guidance_index(
            out["stage"], out["intensity_level"], out["slip_risk"], out["visible"][0], out["visible"][1]
        )
        if out["guidance"] != expected:
            sentence = next(
                s for s, cl in _split(text) if any(_CLAUSE_TABLE.get(c.lower(), ("",))[0] == "guidance" for c in cl)
            )
            raise TCoTParseError(
                f"T-CoT: guidance {GUIDANCES[out['guidance']]!r} in {sentence!r} does not follow from the labels; "
                f"expected {GUIDANCES[expected]!r}",
                sentence,
            )
    return out


SCORE_FIELDS = (
    "stage",
    "intensity_level",
    "visible_wrist",
    "visible_first_person",
    "slip_risk",
    "dominant",
    "guidance",
)


def score_tcot(generated: str, reference_labels: Any) -> dict[str, float]:
    """Per-field accuracy (0 or 1) of generated text against reference labels, parsing leniently.

    Keys: SCORE_FIELDS, plus "all" (every field right) and "parsed" (fraction of fields found at all).
    The guidance is scored against the guidance the reference labels imply.
    """
    ref = _label_indices(reference_labels)
    got = parse_tcot(generated, strict=False)
    ref_vis = VISIBILITIES[ref["visible"]]
    scores: dict[str, float] = {}
    for f in ("stage", "intensity_level", "slip_risk", "dominant", "guidance"):
        scores[f] = float(got[f] is not None and got[f] == ref[f])
    for cam, name in enumerate(("visible_wrist", "visible_first_person")):
        scores[name] = float(got["visible"] is not None and got["visible"][cam] == ref_vis[cam])
    scores = {k: scores[k] for k in SCORE_FIELDS}
    scores["all"] = float(all(v == 1.0 for v in scores.values()))
    scores["parsed"] = float(np.mean([got[f] is not None for f in FIELDS]))
    return scores


def score_tcot_batch(generated: Sequence[str], reference_labels: Sequence[Any]) -> dict[str, float]:
    """Mean of `score_tcot` over pairs."""
    if len(generated) != len(reference_labels):
        raise ValueError(f"score_tcot_batch: {len(generated)} texts but {len(reference_labels)} label sets")
    if not generated:
        raise ValueError("score_tcot_batch: nothing to score")
    rows = [score_tcot(g, r) for g, r in zip(generated, reference_labels)]
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def tcot_tokenize(text: str) -> list[str]:
    """Words (letters and inner hyphens) and the punctuation . , ; — the unit of `tcot_vocabulary`."""
    return TOKEN_PATTERN.findall(text)


def tcot_vocabulary() -> list[str]:
    """Every token (`tcot_tokenize`) any variant can produce, case kept, sorted."""
    words: set[str] = {".", ",", ";"}
    for pattern in JOIN_PATTERNS:
        starts = [True] + [sep.startswith(".") for sep in pattern]
        for k, field in enumerate(FIELDS):
            for phrases in _PHRASES[field].values():
                for p in phrases:
                    shown = p[0].upper() + p[1:] if starts[k] else p
                    words.update(tcot_tokenize(shown))
        for sep in pattern:
            words.update(tcot_tokenize(sep))
    return sorted(words)


def render_tcot_episode(labels: Any, variants: int | np.random.Generator | np.ndarray = 0) -> list[str]:
    """Render every step of an episode's `Labels` (arrays [T]) into text, host-side.

    `variants`: one index for all steps, an index per step [T], or a Generator drawing one variant per
    run of identical labels. Only the distinct (labels, variant) combinations are rendered.
    """
    stage = np.asarray(_get(labels, "stage")).astype(np.int64)
    t = stage.shape[0]
    level = np.asarray(_get(labels, "intensity_level")).astype(np.int64)
    slip = np.asarray(_get(labels, "slip_risk")).astype(np.int64)
    dom = np.asarray(_get(labels, "dominant")).astype(np.int64)
    vis = np.asarray(_get(labels, "visible")).astype(bool)
    if vis.shape != (t, len(CAMERAS)):
        raise ValueError(f"render_tcot_episode: visible has shape {vis.shape}, expected ({t}, {len(CAMERAS)})")
    for name, arr, vocab in (
        ("stage", stage, STAGES),
        ("intensity_level", level, INTENSITIES),
        ("slip_risk", slip, SLIP_RISKS),
        ("dominant", dom, DOMINANT_MODALITIES),
    ):
        if ((arr < 0) | (arr >= len(vocab))).any():
            raise ValueError(f"render_tcot_episode: {name} has values outside 0..{len(vocab) - 1}")
    labels_key = np.stack([stage, level, slip, dom, vis[:, 0].astype(np.int64), vis[:, 1].astype(np.int64)], axis=1)
    if isinstance(variants, np.random.Generator):
        # one draw per run of identical labels: the wording holds still while the contact state does
        new_run = np.ones(t, bool)
        new_run[1:] = (labels_key[1:] != labels_key[:-1]).any(axis=1)
        run_id = np.cumsum(new_run) - 1
        var = variants.integers(0, NUM_VARIANTS, int(run_id[-1]) + 1 if t else 0)[run_id]
    else:
        var = np.broadcast_to(np.asarray(variants, dtype=np.int64), (t,))
    key = np.concatenate([labels_key, var[:, None]], axis=1)
    unique, inverse = np.unique(key, axis=0, return_inverse=True)
    texts = [
        render_tcot({"stage": s, "intensity_level": lv, "slip_risk": sl, "dominant": d, "visible": (vw, vf)}, int(v))
        for s, lv, sl, d, vw, vf, v in unique
    ]
    return [texts[i] for i in np.asarray(inverse).reshape(-1)]
