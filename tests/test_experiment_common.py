"""The experiments' shared parts: the summary over training seeds, filters on the command line, protocol files."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import pytest

from experiments.common import filter_results, over_seeds, parse_filter, protocol_and_rule
from sb3_hjsafe.common.utils import sha256_file
from sb3_hjsafe.eval.protocol import EvaluationProtocol

CONFIGS = Path(__file__).resolve().parents[1] / "zoo_configs"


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


def test_a_filter_names_its_run_and_optionally_its_own_taus():
    assert parse_filter("classifier h(z), seed 0=runs/clf:-1,0,0.5") == (
        "classifier h(z), seed 0",
        Path("runs/clf"),
        [-1.0, 0.0, 0.5],
    )
    assert parse_filter("true margin=runs/true") == ("true margin", Path("runs/true"), None)  # the protocol's taus
    for bad in ("runs/clf", "name=", "name=runs/clf:0,high"):
        with pytest.raises(argparse.ArgumentTypeError, match="NAME=RUN"):
            parse_filter(bad)


def test_protocol_and_rule_files_with_the_fields_a_command_line_replaces():
    protocol_file, rule_file = CONFIGS / "protocols" / "car_goal.yml", CONFIGS / "rules" / "car_goal.yml"
    protocol, rule, made = protocol_and_rule(protocol_file, rule_file, {"checkpoints": None}, {"fallback": None})
    assert protocol.checkpoints and rule.fallback == "preferred" and "overrides" not in made  # None: as the file says
    assert made["protocol_sha256"] == sha256_file(protocol_file) and made["rule_sha256"] == sha256_file(rule_file)
    protocol, rule, made = protocol_and_rule(protocol_file, rule_file, {"checkpoints": False}, {"fallback": "safest"})
    assert not protocol.checkpoints and rule.fallback == "safest" and made["protocol"]["checkpoints"] is False
    assert made["overrides"] == {"protocol": {"checkpoints": False}, "rule": {"fallback": "safest"}}
    with pytest.raises(ValueError, match="unknown fallback 'nearest'"):
        protocol_and_rule(protocol_file, rule_file, rule_fields={"fallback": "nearest"})


def test_a_stopped_filter_evaluation_resumes_from_its_runs_pass_log_and_the_log_goes_once_cached(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.zip").write_bytes(b"a critic")
    protocol, calls = EvaluationProtocol(checkpoints=False), []

    def evaluate(run, own, log):
        calls.append(log.resumed)
        if log.get("first") is None:
            log.put("first", {"violations_per_episode": 2.0})
            raise KeyboardInterrupt  # stopped after its first pass
        alone, shielded = {"violations_per_episode": 4.0, "g": 2.0}, {"violations_per_episode": 1.0, "g": 1.0}
        return {"tau": 0.0, "alone": alone, "shielded": {"0.0": shielded}}

    def results():
        filters = [("a filter", run, None)]
        return filter_results(filters, protocol, {"agent": "x"}, "task.json", evaluate, progress=("g", "goals"))

    with pytest.raises(KeyboardInterrupt):
        results()
    assert (run / "task.passes.json").is_file() and not (run / "task.json").exists()
    found = results()["a filter"]
    assert calls == [0, 1] and found["passes_resumed"] == 1
    assert found["kept_violations"] == 0.25 and found["kept_goals"] == 0.5
    assert not (run / "task.passes.json").exists() and (run / "task.json").is_file()
