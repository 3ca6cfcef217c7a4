"""T-CoT text: exact inverse on every label combination and wording variant; malformed text rejected."""

import itertools

import numpy as np
import pytest

from unitac_jax.data import episode as ep_lib
from unitac_jax.data import tcot
from unitac_jax.schema import DOMINANT_MODALITIES, INTENSITIES, SLIP_RISKS, STAGES

ALL_LABELS = [
    {"stage": s, "intensity_level": i, "slip_risk": sl, "dominant": d, "visible": (vw, vf)}
    for s, i, sl, d, vw, vf in itertools.product(
        range(len(STAGES)),
        range(len(INTENSITIES)),
        range(len(SLIP_RISKS)),
        range(len(DOMINANT_MODALITIES)),
        (False, True),
        (False, True),
    )
]


def expected(labels):
    out = dict(labels)
    out["guidance"] = tcot.guidance_index(
        labels["stage"], labels["intensity_level"], labels["slip_risk"], *labels["visible"]
    )
    return out


def test_every_combination_and_every_wording_parses_back():
    # Every label combination × every paraphrase index (applied to all fields) × every join pattern:
    # each (field, value, paraphrase) clause appears under every join pattern.
    seen_texts = set()
    for labels in ALL_LABELS:
        want = expected(labels)
        for p in range(tcot.NUM_PARAPHRASES):
            for j in range(len(tcot.JOIN_PATTERNS)):
                text = tcot.render_tcot(labels, tcot.variant_index([p] * len(tcot.FIELDS), j))
                assert tcot.parse_tcot(text) == want, text
                seen_texts.add(text)
    assert len(seen_texts) == len(ALL_LABELS) * tcot.NUM_PARAPHRASES * len(tcot.JOIN_PATTERNS)  # all distinct


def test_random_mixed_variants_parse_back():
    rng = np.random.default_rng(0)
    for _ in range(600):
        labels = ALL_LABELS[rng.integers(len(ALL_LABELS))]
        text = tcot.render_tcot(labels, rng)
        assert tcot.parse_tcot(text) == expected(labels)


def test_variant_digits_are_a_bijection():
    for v in list(range(50)) + [tcot.NUM_VARIANTS - 1]:
        d = tcot.variant_digits(v)
        assert tcot.variant_index(d[:-1], d[-1]) == v
    with pytest.raises(ValueError, match="out of range"):
        tcot.variant_digits(tcot.NUM_VARIANTS)


def test_example_wording_from_the_brief_is_a_variant():
    labels = {
        "stage": "contact",
        "intensity_level": "strong",
        "slip_risk": "high",
        "dominant": "tactile",
        "visible": (False, False),
    }
    text = tcot.render_tcot(labels, tcot.variant_index([0] * 6, 1))
    assert "Physical interaction takes place." in text
    assert "Vision is largely occluded, while tactile signals exhibit rapid changes and potential slip." in text
    assert "Tactile feedback should dominate the decision." in text


def test_names_and_labels_dataclass_accepted():
    rng = np.random.default_rng(1)
    ep = ep_lib.random_episode(rng, 5)
    at3 = ep_lib.take_steps(ep, 3).labels
    by_index = tcot.render_tcot(at3, 7)
    names = {
        "stage": STAGES[int(at3.stage)],
        "intensity_level": INTENSITIES[int(at3.intensity_level)],
        "slip_risk": SLIP_RISKS[int(at3.slip_risk)],
        "dominant": DOMINANT_MODALITIES[int(at3.dominant)],
        "visible": tuple(bool(v) for v in at3.visible),
    }
    assert tcot.render_tcot(names, 7) == by_index
    with pytest.raises(ValueError, match="stage"):
        tcot.render_tcot(dict(names, stage="flying"))


GOOD = tcot.render_tcot(ALL_LABELS[100], 0)


@pytest.mark.parametrize(
    "text, bad_sentence, message",
    [
        (GOOD.replace("Contact force is", "Contact pressure is"), "Contact pressure is", "cannot parse clause"),
        (GOOD + " The robot sings.", "The robot sings", "cannot parse clause"),
        (". ".join(GOOD.split(". ")[:3]) + ".", None, "missing"),
        (
            ". ".join([GOOD.split(". ")[1], GOOD.split(". ")[0]] + GOOD.split(". ")[2:]),
            GOOD.split(". ")[1],
            "was expected",
        ),
        (GOOD.rstrip("."), None, "full stop"),
    ],
)
def test_malformed_text_rejected_naming_the_sentence(text, bad_sentence, message):
    with pytest.raises(tcot.TCoTParseError, match=message) as err:
        tcot.parse_tcot(text)
    if bad_sentence is not None:
        assert bad_sentence in err.value.sentence
        assert bad_sentence in str(err.value)


def test_guidance_that_does_not_follow_is_rejected():
    labels = {"stage": 0, "intensity_level": 0, "slip_risk": 0, "dominant": 0, "visible": (True, True)}  # → approach
    text = tcot.render_tcot(labels, 0)
    wrong = text.replace("Approach the target under visual guidance", "Tighten the grip and slow down to stop the slip")
    with pytest.raises(tcot.TCoTParseError, match="does not follow") as err:
        tcot.parse_tcot(wrong)
    assert "Tighten the grip" in err.value.sentence


def test_lenient_scoring_of_partial_and_wrong_text():
    ref = {"stage": 2, "intensity_level": 3, "slip_risk": 2, "dominant": 2, "visible": (False, True)}
    perfect = tcot.render_tcot(ref, 5)
    s = tcot.score_tcot(perfect, ref)
    assert s["all"] == 1.0 and s["parsed"] == 1.0 and all(s[f] == 1.0 for f in tcot.SCORE_FIELDS)

    other = dict(ref, slip_risk=0, visible=(True, True))
    s = tcot.score_tcot(tcot.render_tcot(other, 5), ref)
    assert s["slip_risk"] == 0.0 and s["visible_wrist"] == 0.0 and s["visible_first_person"] == 1.0
    assert s["stage"] == 1.0 and s["dominant"] == 1.0 and s["all"] == 0.0
    assert s["guidance"] == 0.0  # ref implies regrip (high slip); the text's labels imply ease

    truncated = perfect.split(". ")[0] + ". garbage words here"
    s = tcot.score_tcot(truncated, ref)
    assert s["stage"] == 1.0 and s["dominant"] == 0.0 and 0 < s["parsed"] < 1
    assert tcot.score_tcot("", ref)["parsed"] == 0.0

    batch = tcot.score_tcot_batch([perfect, truncated], [ref, ref])
    assert batch["stage"] == 1.0 and batch["dominant"] == 0.5


def test_vocabulary_is_exactly_the_tokens_produced():
    produced = set()
    for labels in ALL_LABELS:
        for p in range(tcot.NUM_PARAPHRASES):
            for j in range(len(tcot.JOIN_PATTERNS)):
                produced.update(tcot.tcot_tokenize(tcot.render_tcot(labels, tcot.variant_index([p] * 6, j))))
    vocab = tcot.tcot_vocabulary()
    assert vocab == sorted(set(vocab))
    assert produced == set(vocab)


def test_episode_rendering_matches_per_step_rendering():
    rng = np.random.default_rng(2)
    ep = ep_lib.random_episode(rng, 64)
    variants = rng.integers(0, tcot.NUM_VARIANTS, 64)
    texts = tcot.render_tcot_episode(ep.labels, variants)
    for t in range(64):
        assert texts[t] == tcot.render_tcot(ep_lib.take_steps(ep, t).labels, int(variants[t]))
    a = tcot.render_tcot_episode(ep.labels, np.random.default_rng(9))
    b = tcot.render_tcot_episode(ep.labels, np.random.default_rng(9))
    assert a == b
    parsed = [tcot.parse_tcot(x) for x in a]
    assert [p["stage"] for p in parsed] == ep.labels.stage.tolist()
    assert [p["visible"] for p in parsed] == [tuple(v) for v in ep.labels.visible.tolist()]
