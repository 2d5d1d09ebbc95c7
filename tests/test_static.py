"""Static plans: derived from the routed policy's own decisions, and run without routing decisions."""

import pytest
import torch

from primeify.policy import EXACT, MEAN, SURROGATE
from primeify.static import StaticPolicy, derive_plan


def test_a_stable_head_keeps_its_mode_and_an_unstable_one_its_costliest_frequent_mode():
    counts = {"layer": torch.tensor([
        [10, 0, 0],  # always mean
        [1, 9, 0],  # surrogate in 90 %
        [5, 0, 5],  # mean or exact: exact
        [0, 8, 2],  # surrogate 80 %, exact 20 %: exact
        [0, 19, 1],  # exact in 5 %, below 1 - stability: surrogate
    ])}
    plan, summary = derive_plan(counts, stability=0.9)
    assert plan == {"layer": (MEAN, SURROGATE, EXACT, EXACT, SURROGATE)}
    assert summary["stable_heads"] == 2 + 1  # heads 0 and 1 (>= 90 %), head 4 (95 %)
    assert summary["heads"] == {"mean": 1, "surrogate": 2, "exact": 2}
    with pytest.raises(ValueError, match="stability"):
        derive_plan(counts, stability=0.4)


def test_a_static_policy_gives_every_sample_the_plan_and_refuses_bad_modes():
    policy = StaticPolicy((MEAN, EXACT, SURROGATE))
    assert policy.assign(2).tolist() == [[0, 2, 1], [0, 2, 1]]
    assert policy.heads(EXACT) == [1]
    with pytest.raises(ValueError, match="one mode per head"):
        StaticPolicy((0, 3))
