"""Environments of other packages: ids that need their package imported, their own failure key, no success signal,
and episodes that end on a failure (as highway-env ends them on a crash)."""

import json
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN

from sb3_hjsafe import HJDQN
from sb3_hjsafe.cli import main
from sb3_hjsafe.envs import check_env_id, is_package_env
from sb3_hjsafe.eval.closed_loop import (
    EvaluationSummary,
    compare_with_and_without_shield,
    markdown_table,
    run_episodes,
    select_tau,
)
from sb3_hjsafe.hj.margins import make_margin_source

#: a package of its own that registers a car-following toy on import, with highway-env's conventions
PACKAGE = '''
import gymnasium as gym
import numpy as np
from gymnasium import spaces


class Follow(gym.Env):
    """1-D following: the gap shrinks when the ego accelerates (action 2), grows when it brakes (action 0).

    The reward is the ego's progress, as highway-env's is its speed: 1 accelerating, 0.5 holding, 0 braking.
    """

    observation_space = spaces.Box(-100.0, 100.0, (1,), np.float32)
    action_space = spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.gap = float(self.np_random.uniform(1.0, 3.0))
        return self._obs(), self._info()

    def step(self, action):
        self.gap -= 0.5 * (int(action) - 1)
        crashed = self.gap <= 0.0
        return self._obs(), 0.5 * int(action), crashed, False, self._info()

    def _obs(self):
        return np.array([self.gap], np.float32)

    def _info(self):
        return {"crashed": bool(self.gap <= 0.0), "gap": self.gap - 0.5}


def front_gap(observation, info):
    """A margin function of the package's own, named in configs as 'toy_follow_envs:front_gap'."""
    return float(observation[0]) - 0.5


gym.register("ToyFollow-v0", entry_point=Follow, max_episode_steps=20)
'''


class Accelerate:
    """A nominal policy that always closes in (action 2): it crashes within a few steps."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.asarray(2), state


@pytest.fixture
def toy_package(tmp_path, monkeypatch):
    (tmp_path / "toy_follow_envs.py").write_text(textwrap.dedent(PACKAGE))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "toy_follow_envs"
    gym.registry.pop("ToyFollow-v0", None)  # the next test imports the package afresh, as a new process would
    sys.modules.pop("toy_follow_envs", None)


def test_an_id_of_another_package_is_found_once_its_package_is_imported(toy_package, capsys):
    with pytest.raises(ValueError, match=r"unknown environment id 'ToyFollow-v0'.*--gym-packages <module>"):
        check_env_id("ToyFollow-v0")
    assert main(["evaluate", "--model", "safety.zip", "--env", "ToyFollow-v0"]) == 2
    assert "an id of another package needs that package imported: --gym-packages" in capsys.readouterr().err
    assert check_env_id("toy_follow_envs:ToyFollow-v0") == "toy_follow_envs:ToyFollow-v0"
    assert check_env_id("ToyFollow-v0", [toy_package]) == "ToyFollow-v0"
    with pytest.raises(ValueError, match="cannot import the environment package 'no_such_envs'"):
        check_env_id("ToyFollow-v0", ["no_such_envs"])
    assert is_package_env("sb3_hjsafe/DubinsCar-v0") and not is_package_env("ToyFollow-v0")


def test_evaluation_reads_the_envs_own_failure_key_and_reports_no_success_it_has_none(toy_package):
    env = gym.make("toy_follow_envs:ToyFollow-v0")
    episodes = run_episodes(env, Accelerate(), n_episodes=3, failure_key="crashed", success_key=None, progress_bar=False)
    # the episode ends on the crash, and that crash is counted
    assert [e.violations for e in episodes] == [1, 1, 1] and all(e.success is None for e in episodes)
    assert all(e.steps < 20 for e in episodes)
    assert run_episodes(env, Accelerate(), 1, failure_key="crashed", progress_bar=False)[0].success is None  # no key
    with pytest.raises(ValueError, match=r"reports no info\['failure'\] at reset .*failure_key=\.\.\., e\.g\. 'crashed'"):
        run_episodes(env, Accelerate(), 1, progress_bar=False)


def test_shielding_on_another_packages_env_with_its_keys(toy_package):
    def make_env():
        return gym.make("toy_follow_envs:ToyFollow-v0")

    model = HJDQN("MlpPolicy", make_env(), margin="info", margin_key="gap", buffer_size=100, policy_kwargs={"net_arch": [8]})
    keys = {"failure_key": "crashed", "success_key": None}
    tau, rows = select_tau(
        make_env, lambda env: Accelerate(), model, candidates=(-1e9, 1e9), n_episodes=2, progress_bar=False, **keys
    )
    assert [row["success_rate"] for row in rows] == [None, None]
    report = compare_with_and_without_shield(
        make_env, lambda env: Accelerate(), model, tau=-1e9, n_episodes=2, progress_bar=False, **keys
    )
    assert report["unshielded"]["violations_per_episode"] == 1.0 and report["unshielded"]["success_rate"] is None
    assert report["failure_key"] == "crashed" and "| n/a |" in markdown_table(report)
    assert tau in (-1e9, 1e9)


class BrakeCritic:
    """A hand-made critic of the toy's gap: Q(s, a) = gap - 0.5 (a - 1); its safe action brakes (0)."""

    observation_space = gym.spaces.Box(-100.0, 100.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(3)
    latent_encoder = backbone_spec = None

    def encode_batch(self, batch):
        return batch

    def latent_q_value(self, obs, actions):
        return obs[:, 0] - 0.5 * (np.asarray(actions, dtype=float).reshape(-1) - 1)

    def latent_value(self, obs):
        return obs[:, 0] + 0.5

    def latent_safe_action(self, obs):
        return np.zeros(len(obs), dtype=np.int64)


def test_select_tau_keeps_the_return_where_the_env_reports_no_success(toy_package):
    def make_env():
        return gym.make("toy_follow_envs:ToyFollow-v0")

    keys = {"failure_key": "crashed", "success_key": None, "n_episodes": 3, "progress_bar": False}
    nominal = EvaluationSummary.of(run_episodes(make_env(), Accelerate(), desc="", **keys))
    # tau = 1e9 always brakes: no crash, and no progress either; -1e9 never intervenes
    tau, rows = select_tau(make_env, lambda env: Accelerate(), BrakeCritic(), candidates=(-1e9, 1e9), **keys)
    by_tau = {row["tau"]: row for row in rows}
    assert by_tau[1e9]["violations_per_episode"] == 0 and by_tau[1e9]["mean_return"] == 0.0
    assert by_tau[-1e9]["violations_per_episode"] == 1 and by_tau[-1e9]["mean_return"] == nominal.mean_return > 0
    assert tau == -1e9  # the one candidate that keeps 90% of the nominal's return


@pytest.mark.parametrize("algo", ["dqn", "qrdqn"])
def test_cli_evaluates_a_shield_on_another_packages_env(toy_package, tmp_path, capsys, algo):
    from sb3_contrib import QRDQN

    env = gym.make("toy_follow_envs:ToyFollow-v0")
    HJDQN("MlpPolicy", env, margin="info", margin_key="gap", buffer_size=100).save(tmp_path / "safety")
    nominal = {"dqn": DQN, "qrdqn": QRDQN}[algo]("MlpPolicy", env, buffer_size=100)  # SB3's own, or sb3-contrib's
    nominal.save(tmp_path / "nominal")
    args = ["evaluate", "--model", str(tmp_path / "safety.zip"), "--env", "ToyFollow-v0", "--gym-packages", toy_package]
    args += ["--nominal", str(tmp_path / "nominal.zip"), "--nominal-algo", algo, "--episodes", "2", "--max-steps", "20"]
    args += ["--failure-key", "crashed", "--success-key", "none", "--output", str(tmp_path / "eval")]
    assert main(args) == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "eval" / "evaluation.json").read_text())
    assert report["failure_key"] == "crashed" and report["shielded"]["success_rate"] is None
    # (the run would have failed had terminate_on_failure been forced into an env that does not take it)


def test_cli_names_the_nominal_algorithms_it_knows(toy_package, tmp_path, capsys):
    HJDQN("MlpPolicy", gym.make("toy_follow_envs:ToyFollow-v0"), margin="info", margin_key="gap").save(tmp_path / "safety")
    args = ["evaluate", "--model", str(tmp_path / "safety.zip"), "--env", "ToyFollow-v0", "--gym-packages", toy_package]
    assert main([*args, "--nominal", str(tmp_path / "agent.zip"), "--nominal-algo", "qrdq"]) == 2
    err = capsys.readouterr().err
    assert "--nominal-algo 'qrdq' is not one of" in err and "Did you mean 'qrdqn'?" in err and "'recurrentppo'" in err


def test_cli_trains_on_another_packages_env(toy_package, tmp_path):
    config = tmp_path / "hjdqn.yml"
    entry = {"policy": "MlpPolicy", "margin_key": "gap", "buffer_size": 200, "learning_starts": 20, "batch_size": 8}
    config.write_text(json.dumps({"ToyFollow-v0": {**entry, "policy_kwargs": {"net_arch": [8]}}}))  # JSON is YAML
    args = ["train", "--algo", "hjdqn", "--env", "ToyFollow-v0", "--gym-packages", toy_package, "--config", str(config)]
    assert main([*args, "--n-timesteps", "60", "--output", str(tmp_path / "run")]) == 0
    model = HJDQN.load(tmp_path / "run" / "model.zip")
    assert model.num_timesteps == 60 and model.margin_source.name == "info['gap']"
    assert "toy_follow_envs" in (tmp_path / "run" / "args.yml").read_text()


def test_a_margin_function_named_in_a_config_is_saved_by_name(toy_package, tmp_path):
    config = tmp_path / "hjdqn.yml"
    entry = {"policy": "MlpPolicy", "margin": "toy_follow_envs:front_gap", "buffer_size": 200, "learning_starts": 20}
    config.write_text(json.dumps({"ToyFollow-v0": {**entry, "batch_size": 8, "policy_kwargs": {"net_arch": [8]}}}))
    args = ["train", "--algo", "hjdqn", "--env", "ToyFollow-v0", "--gym-packages", toy_package, "--config", str(config)]
    assert main([*args, "--n-timesteps", "40", "--output", str(tmp_path / "run")]) == 0
    model = HJDQN.load(tmp_path / "run" / "model.zip")
    assert model.margin_saved and model.margin_source.name == "margin function toy_follow_envs:front_gap"
    margins = model.margin_source.step_margins(np.array([[2.0], [0.25]]), np.zeros(2), [{}, {}])
    assert margins.tolist() == [1.5, -0.25]
    # a process without the package loads it too (to predict); only reading a margin imports the function
    code = (
        f"from sb3_hjsafe import HJDQN; m = HJDQN.load({str(tmp_path / 'run' / 'model.zip')!r}); print(m.margin_source.name)"
    )
    shown = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert shown.stdout.strip() == "margin function toy_follow_envs:front_gap"
    with pytest.raises(ValueError, match="cannot import the margin function toy_follow_envs:rear_gap"):
        make_margin_source("toy_follow_envs:rear_gap").reset_margins(np.zeros((1, 1)), [{}])
    with pytest.raises(ValueError, match="a margin function is named 'module:function', got ':gap'"):
        make_margin_source(":gap")


def test_cli_chooses_a_checkpoint_with_tau_on_another_packages_env(toy_package, tmp_path, capsys):
    from sb3_hjsafe.zoo.run import train

    entry = {"policy": "MlpPolicy", "margin_key": "gap", "buffer_size": 200, "learning_starts": 20, "batch_size": 8}
    overrides = {**entry, "policy_kwargs": {"net_arch": [8]}}
    run = tmp_path / "run"
    train(
        "hjdqn",
        "ToyFollow-v0",
        run,
        n_timesteps=60,
        overrides=overrides,
        checkpoint_freq=20,
        gym_packages=[toy_package],
        progress_bar=False,
    )
    DQN("MlpPolicy", gym.make("toy_follow_envs:ToyFollow-v0"), buffer_size=100).save(tmp_path / "nominal")
    args = ["evaluate", "--model", str(run / "model.zip"), "--env", "ToyFollow-v0", "--gym-packages", toy_package]
    args += ["--nominal", str(tmp_path / "nominal.zip"), "--nominal-algo", "dqn", "--episodes", "2", "--max-steps", "20"]
    args += ["--failure-key", "crashed", "--success-key", "none"]
    auto = ["--tau", "auto", "--tau-candidates", "-1000000000", "1000000000", "--checkpoints"]
    assert main([*args, *auto]) == 0, capsys.readouterr().err
    report = json.loads((run / "evaluation_checkpoints.json").read_text())
    # checkpoints at 20 and 40 steps; the one at 60 is the final model less its last gradient step
    pairs = [(row["critic"], row["tau"]) for row in report["tau_validation"]]
    assert pairs == [(critic, tau) for critic in ("20 steps", "40 steps", "final") for tau in (-1e9, 1e9)]
    assert report["critic"] in {"20 steps", "40 steps", "final"} and report["tau"] in (-1e9, 1e9)

    assert main([*args, "--tau", "0", "--checkpoints"]) == 2
    assert "--checkpoints needs --tau auto (got --tau 0.0)" in capsys.readouterr().err
    HJDQN.load(run / "model.zip").save(tmp_path / "alone" / "model.zip")  # a model without its run's checkpoints
    assert main([*args[:2], str(tmp_path / "alone" / "model.zip"), *args[3:], *auto]) == 2
    assert f"no checkpoints beside {tmp_path / 'alone' / 'model.zip'}" in capsys.readouterr().err


def test_cli_evaluates_a_ppo_agent_as_it_acts_sampled_or_greedy(toy_package, tmp_path, capsys):
    from stable_baselines3 import PPO

    env = gym.make("toy_follow_envs:ToyFollow-v0")
    HJDQN("MlpPolicy", env, margin="info", margin_key="gap", buffer_size=100).save(tmp_path / "safety")
    agent = PPO("MlpPolicy", env, n_steps=64, batch_size=32)
    with th.no_grad():  # the greedy action brakes (never crashes); a sampled one closes in 39% of the time
        agent.policy.action_net.weight.zero_()
        agent.policy.action_net.bias.copy_(th.tensor([1.0, 0.0, 0.9]))
    agent.save(tmp_path / "ppo")
    args = ["evaluate", "--model", str(tmp_path / "safety.zip"), "--env", "ToyFollow-v0", "--gym-packages", toy_package]
    args += ["--nominal", str(tmp_path / "ppo.zip"), "--nominal-algo", "ppo", "--episodes", "20", "--max-steps", "20"]
    args += ["--failure-key", "crashed", "--success-key", "none", "--output", str(tmp_path / "eval"), "--tau=-1e9"]
    assert main(args) == 0, capsys.readouterr().err
    assert main([*args, "--nominal-mode", "sampled"]) == 0, capsys.readouterr().err
    greedy = json.loads((tmp_path / "eval" / "evaluation.json").read_text())
    sampled = json.loads((tmp_path / "eval" / "evaluation_sampled.json").read_text())
    assert (greedy["nominal_mode"], sampled["nominal_mode"]) == ("deterministic", "sampled")
    # greedy, it never crashes; sampled, some of its 20 episodes end in a crash (all but surely: 0.6 ** 20 = 4e-5 not)
    assert greedy["unshielded"]["violations_per_episode"] == 0 and sampled["unshielded"]["violations_per_episode"] > 0
    assert main([*args, "--nominal-mode", "epsilon:2"]) == 2
    assert "the epsilon of nominal mode 'epsilon:2' must be a number in [0, 1]" in capsys.readouterr().err
    # the greedy agent brakes: its return (what tau keeps where the env reports no success) is 0, so any tau keeps it
    auto = [a for a in args if a != "--tau=-1e9"] + ["--tau", "auto", "--tau-candidates", "0", "0.1"]
    assert main(auto) == 0
    err = capsys.readouterr().err
    assert "warning: --tau auto keeps 0.9 of the nominal's own mean_return, which is 0 on the validation episodes" in err
    assert main([*auto, "--nominal-mode", "sampled"]) == 0 and "warning" not in capsys.readouterr().err
