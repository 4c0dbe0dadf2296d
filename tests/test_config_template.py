"""``sb3-hjsafe config``: a starting config read off an env's spaces and info, on other packages' envs."""

from __future__ import annotations

import gymnasium as gym
import pytest
import yaml

from sb3_hjsafe.cli import main
from sb3_hjsafe.zoo.template import config_template


class Cost(gym.Wrapper):
    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "cost": float(terminated)}


class Switches(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.action_space = gym.spaces.MultiBinary(2)


gym.register("test_template/CartPoleCost-v0", entry_point=lambda: Cost(gym.make("CartPole-v1")))
gym.register("test_template/Switches-v0", entry_point=lambda: Switches(gym.make("CartPole-v1")))


def entry(text: str, env_id: str) -> dict:
    config = yaml.safe_load(text)
    assert list(config) == [env_id]
    return config[env_id]


def test_the_algorithm_policy_and_margin_come_from_the_env():
    cost = config_template("test_template/CartPoleCost-v0")
    assert "sb3-hjsafe train --algo hjdqn" in cost
    hyperparams = entry(cost, "test_template/CartPoleCost-v0")
    assert (hyperparams["policy"], hyperparams["margin"]) == ("MlpPolicy", "cost") and "backbone" not in hyperparams
    assert hyperparams["env_wrapper"] == [
        {"sb3_hjsafe.wrappers.roll_in.ReferenceRollIn": {"controller": "random", "max_steps": 20}}
    ]
    box = config_template("MountainCarContinuous-v0")  # Box actions, no margin: the file says what to add
    assert "--algo hjddpg" in box and "neither info['margin'] nor info['cost']" in box
    assert entry(box, "MountainCarContinuous-v0")["noise_type"] == "normal"
    images = entry(config_template("sb3_hjsafe/DubinsCar-v0"), "sb3_hjsafe/DubinsCar-v0")
    assert (images["policy"], images["backbone"], images["margin"]) == ("CnnPolicy", "scratch_cnn", "info")


def test_the_command_writes_a_config_that_trains(tmp_path):
    config = tmp_path / "cost.yml"
    assert main(["config", "test_template/CartPoleCost-v0", "--output", str(config)]) == 0
    run = tmp_path / "run"
    argv = ["train", "--algo", "hjdqn", "--env", "test_template/CartPoleCost-v0", "--config", str(config)]
    assert main([*argv, "--output", str(run), "--n-timesteps", "300", "--hyperparams", "learning_starts=100"]) == 0
    assert (run / "model.zip").is_file()


def test_bad_input_is_named_and_nothing_is_written_over(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"has MultiBinary\(2\) actions; HJDQN learns Discrete and HJDDPG Box actions"):
        config_template("test_template/Switches-v0")
    existing = tmp_path / "mine.yml"
    existing.write_text("kept: true\n")
    assert main(["config", "CartPole-v1", "--output", str(existing)]) == 2
    assert "mine.yml exists: the config is not written over it" in capsys.readouterr().err
    assert existing.read_text() == "kept: true\n"
    pytest.importorskip("minigrid")
    assert main(["config", "MiniGrid-LavaGapS7-v0", "--gym-packages", "minigrid"]) == 2  # its text mission
    assert "observation key 'mission'" in capsys.readouterr().err
    assert main(["config", "CartPol-v1"]) == 2
    assert "CartPole-v1" in capsys.readouterr().err  # the id it meant
