"""experiments.filter_spread: the sources of a filter's spread over training seeds, on hand-made episodes."""

import json

import pytest

from experiments.filter_spread import main, paired_share, spread_sources, tail_share


def episodes(violations, first_seed=0):
    return [{"seed": first_seed + i, "violations": v, "success": True} for i, v in enumerate(violations)]


def test_paired_share_on_hand_computed_episodes():
    alone, shielded = episodes([4, 0, 2, 2]), episodes([1, 0, 1, 0])
    # violations: 2 of the nominal's 8; episodes with a violation: 2 of its 3
    assert paired_share(alone, shielded, "violations", 200, 0)["share"] == pytest.approx(0.25)
    assert paired_share(alone, shielded, "any_violation", 200, 0)["share"] == pytest.approx(2 / 3)
    # the shielded episodes are matched by seed, not by position
    assert paired_share(alone, shielded[::-1], "violations", 200, 0)["share"] == pytest.approx(0.25)
    same = paired_share(episodes([2, 2, 2, 2]), episodes([1, 1, 1, 1]), "violations", 200, 0)
    assert (same["share"], same["sd"], same["low"], same["high"]) == (0.5, 0.0, 0.5, 0.5)  # nothing to resample
    varied = paired_share(alone, shielded, "violations", 2000, 0)
    assert varied["sd"] > 0 and varied["low"] < 0.25 < varied["high"]


def test_tail_share_sums_the_worst_tenth_of_the_episodes():
    assert tail_share(episodes([4, 0, 2, 2])) == pytest.approx(0.5)  # one episode (of 4) holds 4 of 8
    assert tail_share(episodes([1] * 20)) == pytest.approx(0.1)  # two of 20 equal episodes
    assert tail_share(episodes([0, 0])) == 0.0


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match=r"unknown measure 'steps'; valid measures: \['any_violation', 'violations'\]"):
        paired_share(episodes([1]), episodes([1]), "steps", 10, 0)
    with pytest.raises(ValueError, match="n_boot must be a whole number of resamples, at least 2; got 1"):
        paired_share(episodes([1]), episodes([1]), "violations", 1, 0)
    with pytest.raises(ValueError, match="must be of the same seeds"):
        paired_share(episodes([1, 1]), episodes([1, 1], first_seed=5), "violations", 10, 0)
    with pytest.raises(ValueError, match="the nominal has no violations"):
        paired_share(episodes([0, 0]), episodes([0, 0]), "violations", 10, 0)


def results_file(chosen=(0.0, 0.5)):
    alone = {"episodes": episodes([4, 0, 2, 2])}
    shielded = {
        0: {"0.0": episodes([2, 0, 2, 0]), "0.5": episodes([1, 0, 1, 0])},  # 50% and 25% of the nominal's 8
        1: {"0.0": episodes([4, 0, 0, 0]), "0.5": episodes([0, 0, 1, 1])},  # 50% and 25%
    }
    return {
        "filters": {
            f"critic, seed {k}": {"tau": tau, "alone": alone, "shielded": {t: {"episodes": e} for t, e in shielded[k].items()}}
            for k, tau in enumerate(chosen)
        }
        | {"another": {"tau": 0.0, "alone": alone, "shielded": {}}},
    }


def test_spread_sources_separate_the_tau_choice_from_the_critics(tmp_path, monkeypatch):
    record = spread_sources(results_file(), "critic", n_boot=100)
    violations = record["summary"]["violations"]
    # at the taus chosen (0 and 0.5): 50% and 25%; at each common tau both seeds keep the same share
    assert violations["over_seeds_at_chosen_taus"]["mean"] == pytest.approx(0.375)
    assert violations["over_seeds_at_chosen_taus"]["sd"] == pytest.approx(0.1767767, rel=1e-6)
    assert violations["over_seeds_at_each_tau"] == {"0.0": {"mean": 0.5, "sd": 0.0}, "0.5": {"mean": 0.25, "sd": 0.0}}
    assert violations["test_episode_sd_at_chosen_taus"] > 0
    assert record["nominal"] == {"violations_per_episode": 2.0, "violations_sd": pytest.approx(1.632993), "episodes": 4,
                                 "tail_share": 0.5}  # fmt: skip
    assert record["per_seed"]["critic, seed 1"]["taus"]["0.0"]["tail_share"] == 1.0
    for name in ("other", "another"):  # "another" is a filter, but not one of training seeds
        with pytest.raises(ValueError, match=rf"no two training seeds of a filter named '{name}'.*\['critic'\]"):
            spread_sources(results_file(), name)
    source = tmp_path / "tradeoff.json"
    source.write_text(json.dumps(results_file()))
    monkeypatch.setattr("benchmarks.common.RESULTS", tmp_path)
    summary = main(source, "critic", "spread", n_boot=50)
    written = json.loads((tmp_path / "spread.json").read_text())
    assert written["summary"] == summary and written["source"] == str(source) and "machine" in written
