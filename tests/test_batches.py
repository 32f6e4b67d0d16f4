"""Training masks of poorer skeletons (``moma_rt.export.batches``): which patterns a window drops, and how often."""

from __future__ import annotations

import numpy as np
import pytest

from moma_rt.export.batches import absent_patterns, drop_patterns, pattern_probabilities
from moma_rt.slots import default_slots


@pytest.fixture(scope="module")
def patterns():
    return absent_patterns(default_slots())


def test_pattern_probabilities_default_to_a_half_and_take_the_given_ones(patterns):
    probs = pattern_probabilities({"spine": 0.8, "fingers": 0.0}, patterns)
    assert probs["spine"] == 0.8 and probs["fingers"] == 0.0
    assert all(probs[k] == 0.5 for k in patterns if k not in ("spine", "fingers"))
    assert pattern_probabilities(None, patterns) == {k: 0.5 for k in patterns}


@pytest.mark.parametrize("given, words", [({"spines": 0.5}, "unknown patterns ['spines']"),
                                          ({"toes": 1.5}, "must lie in [0, 1]")])
def test_pattern_probabilities_refuse_unknown_names_and_rates_outside_zero_one(patterns, given, words):
    with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("]", r"\]")):
        pattern_probabilities(given, patterns)


def test_a_pattern_at_one_is_always_dropped_and_patterns_at_zero_never(patterns):
    slots = default_slots()
    probs = pattern_probabilities({k: (1.0 if k == "spine" else 0.0) for k in patterns}, patterns)
    full = np.ones(slots.num_slots, dtype=bool)
    rng = np.random.default_rng(0)
    spine_slots = {slots.index(n) for n in ("spine1", "spine2", "neck")}
    seen = set()
    for _ in range(200):
        out = drop_patterns(full, patterns, probs, rng)
        gone = set(np.flatnonzero(~out).tolist())
        assert gone and gone <= spine_slots
        seen.add(frozenset(gone))
    # Every alternative of the pattern is drawn: spine1, spine2, both, the neck.
    assert len(seen) == len(patterns["spine"]) == 4
    assert full.all()  # the input is not modified


def test_drop_rates_follow_the_probabilities(patterns):
    slots = default_slots()
    probs = pattern_probabilities({"fingers": 0.2, "head_end": 0.9}, patterns)
    rng = np.random.default_rng(1)
    full = np.ones(slots.num_slots, dtype=bool)
    head_end = slots.index("head_end")
    thumb1 = slots.index("thumb1_l")  # only the "fingers" pattern removes a first finger link
    runs = np.array([drop_patterns(full, patterns, probs, rng) for _ in range(4000)])
    assert abs((~runs[:, head_end]).mean() - 0.9) < 0.03
    assert abs((~runs[:, thumb1]).mean() - 0.2) < 0.03
