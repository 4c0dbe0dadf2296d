"""The benchmarks' summary over training seeds."""

from __future__ import annotations

import math

import pytest

from benchmarks.common import over_seeds, shield_rule


def draw(violations: float, goals: float) -> dict[str, float]:
    return {"kept_violations": violations, "kept_goals": goals, "tau": 0.5}


def test_draws_of_one_filter_are_summarised_by_mean_and_sample_sd() -> None:
    results = {
        "classifier h(z), seed 0": draw(0.2, 0.5),
        "classifier h(z), seed 1": draw(0.4, 0.7),
        "classifier h(z), seed 2": draw(0.6, 0.6),
        "true margin": draw(0.3, 0.4),
    }
    summary = over_seeds(results, "goals")
    assert list(summary) == ["classifier h(z)"]  # a filter without draws is not summarised
    group = summary["classifier h(z)"]
    assert group["seeds"] == ["classifier h(z), seed 0", "classifier h(z), seed 1", "classifier h(z), seed 2"]
    assert group["kept_violations"]["mean"] == pytest.approx(0.4)
    assert group["kept_violations"]["sd"] == pytest.approx(0.2)  # sqrt((0.04 + 0 + 0.04) / 2)
    assert group["kept_goals"]["mean"] == pytest.approx(0.6)
    assert group["kept_goals"]["sd"] == pytest.approx(0.1)


def test_one_draw_has_no_spread() -> None:
    group = over_seeds({"a, seed 3": draw(0.25, 0.75)}, "goals")["a"]
    assert group["kept_violations"]["mean"] == 0.25
    assert math.isnan(group["kept_violations"]["sd"])


def test_shield_rule_names_only_what_differs_from_the_default():
    assert shield_rule(False, "safest") == ({}, "")
    assert shield_rule(True, "safest") == ({"rescale_gaps": True}, "_rescaled")
    assert shield_rule(True, "preferred") == ({"rescale_gaps": True, "fallback": "preferred"}, "_rescaled_preferred")
