"""A stopped evaluation resumes: the validation passes kept as each ends (``PassLog``), read back by
``select_critic`` and by ``sb3-hjsafe evaluate``, and started afresh where they belong to another evaluation.

CartPole (an env the package did not write) with the hand-made critics of ``test_select_critic``; the CLI on a
small HJDQN on the Dubins car and its run's checkpoints.
"""

from __future__ import annotations

import json

import gymnasium as gym
import pytest
from helpers import SMALL_IMAGE, TINY_CNN
from test_select_critic import HandCritic, PushLeft, make_env

import sb3_hjsafe.eval.closed_loop as closed_loop
import sb3_hjsafe.eval.under_protocol as under_protocol
from sb3_hjsafe import HJDQN
from sb3_hjsafe.cli import main
from sb3_hjsafe.eval.closed_loop import select_critic
from sb3_hjsafe.eval.pass_log import NOMINAL, PassLog
from sb3_hjsafe.eval.protocol import EvaluationProtocol, ShieldRule
from sb3_hjsafe.eval.under_protocol import tradeoff_under


class Stop(Exception):
    """The process is stopped (a machine given back, a killed job) in the middle of the validation."""


class CountingCritic(HandCritic):
    """A hand critic that counts the batches it encodes."""

    def __init__(self, balances: bool) -> None:
        super().__init__(balances)
        self.calls = 0

    def encode_batch(self, batch):
        self.calls += 1
        return super().encode_batch(batch)


def stopping_at_pass(monkeypatch, number: int) -> None:
    """Stop the run as its ``number``-th validation pass starts (the passes before it have ended)."""
    real_run_episodes, started = closed_loop.run_episodes, []

    def run_episodes(*args, **kwargs):
        started.append(1)
        if len(started) == number:
            raise Stop
        return real_run_episodes(*args, **kwargs)

    monkeypatch.setattr(closed_loop, "run_episodes", run_episodes)  # the validation's passes
    monkeypatch.setattr(under_protocol, "run_episodes", run_episodes)  # the trade-off's test passes


def outcome(row: dict) -> dict:
    """A summary less its decision time (a clock, not an outcome of the episodes)."""
    return {key: value for key, value in row.items() if key != "mean_decision_ms"}


def choose(critics, log):
    options = {"n_episodes": 3, "max_steps": 60, "criterion": "return", "success_key": None, "progress_bar": False}
    return select_critic(make_env, lambda env: PushLeft(), critics, candidates=(0.0, -2.0), log=log, **options)


def test_a_stopped_choice_resumes_from_its_log_and_chooses_as_an_uninterrupted_one(tmp_path, monkeypatch):
    uninterrupted = choose({"pusher": HandCritic(False), "balancer": HandCritic(True)}, log=None)
    log = PassLog(tmp_path / "passes.json", {"evaluation": 1})
    with monkeypatch.context() as patch:  # the nominal's and three pairs' passes end; the fourth pair's is stopped
        stopping_at_pass(patch, 5)
        with pytest.raises(Stop):
            choose({"pusher": HandCritic(False), "balancer": HandCritic(True)}, log)
    on_disk = json.loads((tmp_path / "passes.json").read_text())
    assert on_disk["context"] == {"evaluation": 1}
    assert sorted(on_disk["passes"]) == sorted([NOMINAL, "pusher, tau=-2.0", "pusher, tau=0.0", "balancer, tau=-2.0"])
    resumed_log = PassLog(tmp_path / "passes.json", {"evaluation": 1})
    assert resumed_log.resumed == 4 and resumed_log.discarded is None
    pusher, balancer = CountingCritic(False), CountingCritic(True)
    name, tau, rows = choose({"pusher": pusher, "balancer": balancer}, resumed_log)
    assert (name, tau) == uninterrupted[:2] == ("balancer", 0.0)
    assert [outcome(row) for row in rows] == [outcome(row) for row in uninterrupted[2]]
    assert pusher.calls == 0, "the pusher's passes were read back, not run again"
    assert balancer.calls > 0, "the balancer's stopped pass ran"
    assert len(resumed_log) == 5 and resumed_log.get("balancer, tau=0.0")["violations_per_episode"] == 0


def test_the_trade_off_keeps_its_test_passes_too_and_a_resumed_one_equals_an_uninterrupted_one(tmp_path, monkeypatch):
    protocol = EvaluationProtocol(
        validation_episodes=2, test_episodes=2, max_steps=60, starts="all", tau_candidates=[0.0, -2.0],
        tau_criterion="return", success_key=None,
    )  # fmt: skip
    rule = ShieldRule(tau="auto")

    def trade_off(critic, log):
        return tradeoff_under(protocol, rule, make_env, lambda env: PushLeft(), {"final": critic}, log=log)

    whole = trade_off(HandCritic(True), None)
    log = PassLog(tmp_path / "passes.json", {"evaluation": 2})
    with monkeypatch.context() as patch:  # validation: the nominal and two taus; test: the nominal and tau 0 end
        stopping_at_pass(patch, 6)
        with pytest.raises(Stop):
            trade_off(HandCritic(True), log)
    assert sorted(name for name in log.passes if name.startswith("test")) == ["test: nominal alone", "test: tau=0"]
    critic = CountingCritic(True)
    resumed = trade_off(critic, PassLog(tmp_path / "passes.json", {"evaluation": 2}))
    assert (resumed["critic"], resumed["tau"]) == (whole["critic"], whole["tau"]) == ("final", 0.0)
    assert critic.calls > 0  # the last test pass ran
    for tau in (0.0, -2.0):
        assert [episode.violations for episode in resumed["shielded"][tau]] == [
            episode.violations for episode in whole["shielded"][tau]
        ]
    assert [episode.steps for episode in resumed["alone"]] == [episode.steps for episode in whole["alone"]]


def test_a_log_of_another_evaluation_or_an_unreadable_one_is_started_afresh(tmp_path):
    log = PassLog(tmp_path / "passes.json", {"critics": {"model.zip": "aaa"}})
    log.put(NOMINAL, {"n_episodes": 3})
    other = PassLog(tmp_path / "passes.json", {"critics": {"model.zip": "bbb"}})
    assert len(other) == 0 and other.resumed == 0 and "written by another evaluation" in other.discarded
    same = PassLog(tmp_path / "passes.json", {"critics": {"model.zip": "aaa"}})
    assert same.get(NOMINAL) == {"n_episodes": 3} and same.discarded is None
    (tmp_path / "passes.json").write_text('{"context": ')  # a file cut short
    broken = PassLog(tmp_path / "passes.json", {"critics": {"model.zip": "aaa"}})
    assert len(broken) == 0 and "unreadable" in broken.discarded
    broken.remove()
    assert not (tmp_path / "passes.json").exists()
    broken.remove()  # removing what is not there is no error


def test_evaluate_resumes_a_stopped_validation_says_so_and_removes_its_log(tmp_path, monkeypatch, capsys):
    env = gym.make("sb3_hjsafe/DubinsCar-v0", image_size=SMALL_IMAGE)
    model = HJDQN("CnnPolicy", env, policy_kwargs=TINY_CNN, buffer_size=100, learning_starts=10, device="cpu", seed=0)
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    model.learn(20)
    model.save(tmp_path / "run" / "checkpoints" / "checkpoint_20_steps.zip")
    model.learn(20, reset_num_timesteps=False)
    model.save(tmp_path / "run" / "model.zip")
    protocol = EvaluationProtocol(
        test_episodes=1, validation_episodes=2, max_steps=5, starts="all", tau_candidates=[0.0, 0.5], checkpoints=True
    )
    protocol.save(tmp_path / "protocol.yml")
    ShieldRule(tau="auto").save(tmp_path / "rule.yml")
    base = ["evaluate", "--model", str(tmp_path / "run" / "model.zip"), "--env", "sb3_hjsafe/DubinsCar-v0"]
    base += ["--env-kwargs", f"image_size={SMALL_IMAGE}", "--protocol", str(tmp_path / "protocol.yml")]
    base += ["--rule", str(tmp_path / "rule.yml")]
    assert main([*base, "--output", str(tmp_path / "whole")]) == 0
    whole = json.loads((tmp_path / "whole" / "evaluation_checkpoints.json").read_text())
    assert "validation_passes_resumed" not in whole
    assert not (tmp_path / "whole" / "evaluation_checkpoints.passes.json").exists()

    with monkeypatch.context() as patch:  # the nominal and two of the four pairs (two critics, two taus) end
        stopping_at_pass(patch, 4)
        assert main([*base, "--output", str(tmp_path / "stopped")]) != 0  # the CLI reports the error and exits
    assert len(json.loads((tmp_path / "stopped" / "evaluation_checkpoints.passes.json").read_text())["passes"]) == 3
    capsys.readouterr()
    assert main([*base, "--output", str(tmp_path / "stopped")]) == 0
    assert "resuming the validation: 3 passes read back" in capsys.readouterr().out
    resumed = json.loads((tmp_path / "stopped" / "evaluation_checkpoints.json").read_text())
    assert resumed["validation_passes_resumed"] == 3
    assert not (tmp_path / "stopped" / "evaluation_checkpoints.passes.json").exists()
    assert (resumed["critic"], resumed["tau"]) == (whole["critic"], whole["tau"])
    assert [outcome(row) for row in resumed["tau_validation"]] == [outcome(row) for row in whole["tau_validation"]]
    assert outcome(resumed["shielded"]) == outcome(whole["shielded"])
