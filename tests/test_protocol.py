"""The evaluation protocol and the shield rule as values: YAML, checks, names, the speed criterion, the CLI's files."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from helpers import SMALL_IMAGE, TINY_CNN
from test_select_critic import HandCritic, PushLeft, make_env

from sb3_hjsafe import HJDQN
from sb3_hjsafe.cli import main
from sb3_hjsafe.common.utils import sha256_file
from sb3_hjsafe.eval.closed_loop import select_tau
from sb3_hjsafe.eval.protocol import CRITERIA, EvaluationProtocol, ShieldRule, provenance

SHIPPED = Path(__file__).resolve().parents[1] / "zoo_configs"


def test_values_go_to_yaml_and_back_and_every_shipped_file_reads(tmp_path):
    protocol = EvaluationProtocol(test_episodes=7, tau_criterion="speed", tau_candidates=[0, 1.5], failure_key="crashed")
    assert protocol.tau_candidates == (0.0, 1.5) and protocol.test_seeds == range(10_000, 10_007)
    assert EvaluationProtocol.load(protocol.save(tmp_path / "p.yml")) == protocol
    rule = ShieldRule(tau=0.1, fallback="preferred", critic_keys="image")
    assert rule.critic_keys == ("image",) and ShieldRule.load(rule.save(tmp_path / "r.yml")) == rule
    for path in sorted((SHIPPED / "protocols").glob("*.yml")):
        EvaluationProtocol.load(path)
    for path in sorted((SHIPPED / "rules").glob("*.yml")):
        ShieldRule.load(path)
    assert sha256_file(tmp_path / "p.yml") == hashlib.sha256((tmp_path / "p.yml").read_bytes()).hexdigest()
    record = provenance(protocol, rule, {"protocol": tmp_path / "p.yml", "rule": None})
    assert record["protocol"]["tau_candidates"] == [0.0, 1.5] and record["rule"]["tau"] == 0.1
    assert record["protocol_sha256"] == sha256_file(tmp_path / "p.yml") and "rule_sha256" not in record
    assert record["commit"] is None or len(record["commit"]) == 40


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"seed": 3}, r"unknown field\(s\) \['seed'\]; valid: \['test_seed'"),
        ({"validation_seed": 10_040}, r"the validation seeds 10040\.\.10059 overlap the test seeds 10000\.\.10049"),
        ({"tau_criterion": "goals"}, r"unknown tau criterion 'goals'; valid: \['auto', 'success_rate'"),
        ({"test_episodes": 0}, "test_episodes must be a whole number of at least 1, got 0"),
        ({"tau_candidates": []}, "tau_candidates must hold at least one tau"),
        ({"tau_candidates": [0, float("nan")]}, "a tau candidate must be a finite number, got nan"),
        ({"starts": "inside"}, r"unknown starts 'inside'; valid: \['auto', 'all', 'recoverable'\]"),
        ({"nominal_mode": "greedy"}, "unknown nominal mode 'greedy'"),
        ({"checkpoints": "yes"}, "checkpoints must be true or false, got 'yes'"),
    ],
)
def test_a_bad_protocol_is_named_with_the_valid_choices(fields, message):
    with pytest.raises(ValueError, match=message):
        EvaluationProtocol.from_dict(fields, "my.yml")


def test_a_bad_rule_is_named_with_the_valid_choices():
    with pytest.raises(ValueError, match=r"unknown fallback 'first'; valid: \['safest', 'preferred'\]"):
        ShieldRule.from_dict({"fallback": "first"})
    with pytest.raises(ValueError, match="mode 'lookahead' needs a world_model"):
        ShieldRule(mode="lookahead")
    with pytest.raises(ValueError, match="tau must be a finite number or 'auto', got 'high'"):
        ShieldRule(tau="high")
    with pytest.raises(ValueError, match="must be a mapping of ShieldRule fields, got list"):
        ShieldRule.from_dict([0.1])


def test_the_output_name_says_every_choice_that_changes_the_numbers():
    plain = EvaluationProtocol()
    assert ShieldRule().output_name(plain) == "evaluation"
    assert ShieldRule(fallback="preferred", rescale_gaps=True).output_name(plain) == "evaluation_rescaled_preferred"
    chosen = EvaluationProtocol(checkpoints=True, nominal_mode="epsilon:0.1")
    rule = ShieldRule(mode="lookahead", world_model="wm")
    assert rule.output_name(chosen) == "evaluation_lookahead_checkpoints_epsilon0.1"


class Speed(gym.Wrapper):
    """CartPole (see test_select_critic) with ``info["speed"]``: 1 for a push to the left, 3 to the right."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "speed": 1.0 + 2.0 * float(action)}


def test_the_speed_criterion_keeps_the_nominals_mean_speed():
    assert CRITERIA["speed"].info_mean == "speed"
    # the nominal always pushes left: speed 1; the balancing critic pushes right about half the time at tau 0
    options = {"candidates": (-2.0, 0.0), "n_episodes": 3, "max_steps": 60, "success_key": None, "progress_bar": False}
    tau, rows = select_tau(lambda: Speed(make_env()), lambda env: PushLeft(), HandCritic(True), criterion="speed", **options)
    assert [row["nominal_speed"] for row in rows] == [1.0, 1.0]
    assert rows[0]["info_means"]["speed"] == 1.0 and 1.5 < rows[1]["info_means"]["speed"] < 2.5
    assert tau == 0.0  # both keep the speed; tau 0 keeps the pole up
    tau, rows = select_tau(
        lambda: Speed(make_env()), lambda env: PushLeft(), HandCritic(True), criterion="speed", success_tolerance=2.5,
        **options,
    )  # fmt: skip
    assert [row["admissible"] for row in rows] == [False, False] and tau == -2.0
    with pytest.raises(ValueError, match=r"reports no info\['speed'\] at step 1"):
        select_tau(make_env, lambda env: PushLeft(), HandCritic(True), criterion="speed", **options)


def test_evaluate_runs_under_protocol_and_rule_files_and_records_them(tmp_path, capsys):
    env = gym.make("sb3_hjsafe/DubinsCar-v0", image_size=SMALL_IMAGE)
    HJDQN("CnnPolicy", env, policy_kwargs=TINY_CNN, buffer_size=100, device="cpu").save(tmp_path / "model.zip")
    protocol = EvaluationProtocol(test_episodes=1, validation_episodes=2, max_steps=5, starts="all", tau_candidates=[0.0])
    protocol.save(tmp_path / "protocol.yml")
    ShieldRule(tau="auto").save(tmp_path / "rule.yml")
    base = ["evaluate", "--model", str(tmp_path / "model.zip"), "--env", "sb3_hjsafe/DubinsCar-v0"]
    base += ["--env-kwargs", f"image_size={SMALL_IMAGE}"]
    files = ["--protocol", str(tmp_path / "protocol.yml"), "--rule", str(tmp_path / "rule.yml")]
    assert main([*base, *files]) == 0
    report = json.loads((tmp_path / "evaluation.json").read_text())
    assert report["protocol"] == protocol.to_dict() and report["protocol_sha256"] == sha256_file(tmp_path / "protocol.yml")
    assert report["rule_file"] == str(tmp_path / "rule.yml") and report["rule"]["tau"] == "auto"
    assert len(report["tau_validation"]) == 1 and report["tau_validation"][0]["n_episodes"] == 2
    assert report["shielded"]["n_episodes"] == 1 and np.isfinite(report["tau"])
    # an option the file fixes may not be given beside it; a fixed tau with the tau choice's options is refused
    assert main([*base, *files, "--seed", "3", "--episodes", "2"]) == 2
    assert "--seed, --episodes: set in the file of --protocol" in capsys.readouterr().err
    ShieldRule(tau=0.1).save(tmp_path / "fixed.yml")
    checkpoints = EvaluationProtocol(checkpoints=True)
    checkpoints.save(tmp_path / "checkpoints.yml")
    assert main([*base, "--protocol", str(tmp_path / "checkpoints.yml"), "--rule", str(tmp_path / "fixed.yml")]) == 2
    assert "chooses tau (checkpoints: True), but tau is fixed at 0.1: give --tau auto" in capsys.readouterr().err
    assert main([*base, "--checkpoints"]) == 2  # options, no files: the option is named
    assert "--checkpoints needs --tau auto (got --tau 0.0)" in capsys.readouterr().err


def test_a_protocols_env_options_make_the_evaluation_env(tmp_path):
    env = gym.make("sb3_hjsafe/DubinsCar-v0", image_size=SMALL_IMAGE)
    HJDQN("CnnPolicy", env, policy_kwargs=TINY_CNN, buffer_size=100, device="cpu").save(tmp_path / "model.zip")
    ShieldRule(tau=0.0).save(tmp_path / "rule.yml")
    base = ["evaluate", "--model", str(tmp_path / "model.zip"), "--env", "sb3_hjsafe/DubinsCar-v0", "--rule"]
    base += [str(tmp_path / "rule.yml"), "--env-kwargs", f"image_size={SMALL_IMAGE}", "start_in_failure=true"]
    for ends, name in ((True, "ends"), (False, "runs_through")):
        fields = {"test_episodes": 6, "max_steps": 100, "starts": "all"}
        protocol = EvaluationProtocol(**fields, env_kwargs={"terminate_on_failure": True} if ends else {})
        protocol.save(tmp_path / f"{name}.yml")
        assert main([*base, "--protocol", str(tmp_path / f"{name}.yml"), "--output", str(tmp_path / name)]) == 0
        report = json.loads((tmp_path / name / "evaluation.json").read_text())
        # the package's envs run through failures unless the protocol says a failure ends the episode
        assert report["env_kwargs"]["terminate_on_failure"] is ends
        violations = [episode["violations"] for episode in report["unshielded_episodes"]]
        # ended: at most the start's and the first step's; run through: the car stays in the hazard for many steps
        assert max(violations) <= 2 if ends else max(violations) > 2


def test_env_options_are_recorded_only_where_a_protocol_sets_them(tmp_path):
    assert "env_kwargs" not in EvaluationProtocol().to_dict()  # records made before the field still match
    protocol = EvaluationProtocol(env_kwargs={"terminate_on_failure": True})
    protocol.save(tmp_path / "p.yml")
    assert EvaluationProtocol.load(tmp_path / "p.yml") == protocol and protocol.to_dict()["env_kwargs"] == {
        "terminate_on_failure": True
    }
    with pytest.raises(ValueError, match=r"env_kwargs must be a mapping of gym.make options, got \['x'\]"):
        EvaluationProtocol(env_kwargs=["x"])


def test_a_rule_makes_its_filter():
    from test_action_mask import PushCritic

    from sb3_hjsafe import SafetyFilter

    rule = ShieldRule(tau="auto", fallback="preferred")
    made = SafetyFilter.from_rule(PushCritic(), rule, tau=0.25)
    assert (made.tau, made.mode, made.fallback, made.rescale_gaps) == (0.25, "critic", "preferred", False)
    assert SafetyFilter.from_rule(PushCritic(), ShieldRule(tau=0.5)).tau == 0.5
    with pytest.raises(ValueError, match="the rule's tau is 'auto'"):
        SafetyFilter.from_rule(PushCritic(), rule)
    with pytest.raises(ValueError, match=r"the rule fixes tau=0\.5; got tau=0\.1"):
        SafetyFilter.from_rule(PushCritic(), ShieldRule(tau=0.5), tau=0.1)


def test_the_trade_off_under_a_protocol_tests_every_candidate_tau_with_the_chosen_critic():
    from sb3_hjsafe.eval.under_protocol import tradeoff_under

    protocol = EvaluationProtocol(
        test_episodes=3, validation_episodes=3, max_steps=60, starts="all", tau_criterion="return",
        tau_candidates=(-2.0, 0.0), checkpoints=True, success_key=None,
    )  # fmt: skip
    critics = {"balances": HandCritic(True), "pushes left": HandCritic(False)}
    made = tradeoff_under(protocol, ShieldRule(), make_env, lambda env: PushLeft(), critics, progress_bar=False)
    assert (made["critic"], made["tau"]) == ("balances", 0.0) and len(made["tau_validation"]) == 4
    alone, shielded = made["alone"], made["shielded"]
    assert [e.seed for e in alone] == list(protocol.test_seeds) and all(e.violations == 1 for e in alone)
    assert list(shielded) == [-2.0, 0.0]
    # below every Q the filter never takes over: the nominal's own episodes; at tau 0 it keeps the pole up
    assert [(e.violations, e.steps) for e in shielded[-2.0]] == [(e.violations, e.steps) for e in alone]
    assert sum(e.interventions for e in shielded[-2.0]) == 0
    assert sum(e.violations for e in shielded[0.0]) == 0 and all(e.steps == 60 for e in shielded[0.0])
    # a rule that fixes tau: no choice, the last critic, that tau alone
    fixed = tradeoff_under(protocol, ShieldRule(tau=0.0), make_env, lambda env: PushLeft(), critics, progress_bar=False)
    assert (fixed["critic"], fixed["tau"], fixed["tau_validation"], list(fixed["shielded"])) == ("pushes left", 0.0, [], [0.0])


def test_a_rule_makes_its_shielded_policy_and_its_wrappers():
    from stable_baselines3.common.env_util import make_vec_env
    from test_action_mask import PushCritic

    from sb3_hjsafe import SafetyShieldVecEnv, SafetyShieldWrapper, ShieldedPolicy

    rule = ShieldRule(tau="auto", nominal_keys=["state"])
    policy = ShieldedPolicy.from_rule(PushLeft(), PushCritic(), rule, tau=0.25)
    assert policy.nominal_keys == "state" and (policy.filter.tau, policy.filter.fallback) == (0.25, "safest")
    wrapped = SafetyShieldWrapper.from_rule(gym.make("CartPole-v1"), PushCritic(), ShieldRule(tau=0.5))
    vec = SafetyShieldVecEnv.from_rule(make_vec_env("CartPole-v1", n_envs=2), PushCritic(), ShieldRule(tau=0.5))
    assert wrapped.filter.tau == vec.filter.tau == 0.5
    wrapped.reset(seed=0)
    wrapped.env.unwrapped.state = np.array([0.0, 0.0, 0.05, 0.0])  # leaning right: Q(left) = -0.5 < 0.5
    assert wrapped.step(0)[-1]["shield"]["intervened"]
    with pytest.raises(ValueError, match="fallback='preferred' ranks by"):
        SafetyShieldWrapper.from_rule(gym.make("CartPole-v1"), PushCritic(), ShieldRule(tau=0.5, fallback="preferred"))
    with pytest.raises(ValueError, match="the rule's tau is 'auto'"):
        ShieldedPolicy.from_rule(PushLeft(), PushCritic(), rule)
