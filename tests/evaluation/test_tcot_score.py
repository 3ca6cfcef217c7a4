"""The T-CoT scorer on hand-made texts with known scores."""

import pytest

from unitac_jax.evaluation.tcot_score import flat_scores, score_texts

TRUTH = dict(stage="contact", intensity_level="strong", slip_risk="low", visible=[True, False], dominant="tactile")

# every field right (the guidance that follows from the labels is "ease")
RIGHT = (
    "Physical interaction takes place. Contact force is strong. The contact region is visible from the wrist "
    "camera but occluded from the first-person view. Tactile signals are steady with little risk of slip. "
    "Tactile feedback should dominate the decision. Reduce the pressing force to avoid damage."
)
# stage wrong (holding), force one level off (moderate), slip two levels off (high), visibility both seen
# (wrist right, first-person wrong), dominant right, guidance wrong (regrip)
WRONG = (
    "The object is held in the grasp. Contact force is moderate. Both cameras see the contact region; tactile "
    "signals exhibit rapid changes and potential slip. Tactile feedback should dominate the decision. Tighten "
    "the grip and slow down to stop the slip."
)
# only two clauses that parse (force three levels off, stage right), the rest noise
PARTIAL = "Physical interaction takes place. Contact force is absent. The robot thinks about lunch."


def test_known_scores_per_field_and_ordinal():
    s = score_texts([RIGHT, WRONG, PARTIAL], [TRUTH] * 3)
    assert s["n"] == 3
    acc = s["accuracy"]
    assert acc["stage"] == pytest.approx(2 / 3)  # RIGHT, PARTIAL
    assert acc["intensity_level"] == pytest.approx(1 / 3)  # RIGHT only
    assert acc["slip_risk"] == pytest.approx(1 / 3)
    assert acc["visible_wrist"] == pytest.approx(2 / 3) and acc["visible_first_person"] == pytest.approx(1 / 3)
    assert acc["dominant"] == pytest.approx(2 / 3) and acc["guidance"] == pytest.approx(1 / 3)
    assert s["all_correct"] == pytest.approx(1 / 3)
    assert s["stated"]["slip_risk"] == pytest.approx(2 / 3) and s["stated"]["intensity_level"] == 1.0
    # force: errors 0, 1, 3 levels over the three texts that state it
    assert s["within_one"]["intensity_level"] == pytest.approx(2 / 3)
    assert s["mean_abs_error"]["intensity_level"] == pytest.approx(4 / 3)
    # slip: errors 0 and 2 over the two texts that state it
    assert s["within_one"]["slip_risk"] == pytest.approx(1 / 2)
    assert s["mean_abs_error"]["slip_risk"] == pytest.approx(1.0)
    flat = flat_scores(s)
    assert flat["n"] == 3 and flat["stage"] == pytest.approx(2 / 3)
    assert flat["slip_risk_mean_abs_error"] == pytest.approx(1.0)


def test_integer_labels_and_nothing_stated():
    ints = dict(stage=2, intensity_level=3, slip_risk=0, visible=[1, 0], dominant=2)
    assert score_texts([RIGHT], [ints])["all_correct"] == 1.0
    s = score_texts(["nonsense"], [ints])
    assert s["all_correct"] == 0.0 and s["mean_abs_error"]["slip_risk"] is None
    with pytest.raises(ValueError, match="2 texts but 1"):
        score_texts([RIGHT, RIGHT], [ints])
