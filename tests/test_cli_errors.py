"""The command line names the cause of a failure: the key SB3 cannot batch, the frame of a dependency where an error
arose, the whole traceback on ``--debug``; ``--gym-packages`` finds a module in the current folder.

The environments are a package of the test's own, written into a temporary folder: a grid world with MiniGrid's
observation layout (an image, a direction and a text ``mission``), and one whose ``step`` fails.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import pytest
import yaml

from sb3_hjsafe.cli import main
from sb3_hjsafe.cli_errors import DEBUG_VARIABLE, describe

PACKAGE = '''
import gymnasium as gym
import numpy as np


class MissionGrid(gym.Env):
    """MiniGrid's observation layout: a Dict of an image, a direction and a Text mission."""

    def __init__(self, with_mission=True):
        spaces = {"image": gym.spaces.Box(0, 255, (40, 40, 3), np.uint8), "direction": gym.spaces.Discrete(4)}
        if with_mission:
            spaces["mission"] = gym.spaces.Text(max_length=40)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Discrete(3)
        self.with_mission = with_mission

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._obs(), {"margin": 1.0}

    def step(self, action):
        return self._obs(), 0.0, False, False, {"margin": 1.0}

    def _obs(self):
        obs = {"image": np.zeros((40, 40, 3), np.uint8), "direction": 0}
        return {**obs, "mission": "get to the green goal square"} if self.with_mission else obs


class Broken(MissionGrid):
    def __init__(self):
        super().__init__(with_mission=False)

    def step(self, action):
        return self.simulate(action)

    def simulate(self, action):
        raise TypeError(f"the simulator takes a float force, got {type(action).__name__}")


gym.register("MissionGrid-v0", entry_point=MissionGrid, max_episode_steps=10)
gym.register("BrokenGrid-v0", entry_point=Broken, max_episode_steps=10)
'''
CONFIG = {"policy": "MultiInputPolicy", "buffer_size": 100, "learning_starts": 10, "batch_size": 8}


@pytest.fixture
def grid_package(tmp_path, monkeypatch):
    (tmp_path / "mission_grid.py").write_text(textwrap.dedent(PACKAGE))
    config = tmp_path / "hjdqn.yml"
    entry = {**CONFIG, "policy_kwargs": {"net_arch": [8]}}
    config.write_text(yaml.safe_dump({"MissionGrid-v0": entry, "BrokenGrid-v0": entry}))
    monkeypatch.chdir(tmp_path)  # the module is found in the current folder, as python -m finds it
    monkeypatch.setattr(sys, "path", list(sys.path))  # which the CLI then puts on sys.path: undone after the test
    monkeypatch.delenv(DEBUG_VARIABLE, raising=False)
    yield config
    for env_id in ("MissionGrid-v0", "BrokenGrid-v0"):
        gym.registry.pop(env_id, None)
    sys.modules.pop("mission_grid", None)


def train_args(env_id, config, output):
    return ["train", "--algo", "hjdqn", "--env", env_id, "--gym-packages", "mission_grid", "--config", str(config),
            "--n-timesteps", "20", "--output", str(output)]  # fmt: skip


def test_a_text_observation_key_is_named_with_the_wrapper_that_drops_it(grid_package, tmp_path, capsys):
    assert main(train_args("MissionGrid-v0", grid_package, tmp_path / "run")) == 2
    err = capsys.readouterr().err
    assert "observation key 'mission' of MissionGrid-v0 is a Text space" in err
    assert "gymnasium.wrappers.FilterObservation: {filter_keys: ['direction', 'image']}" in err
    # the fix, as the message writes it, trains
    config = yaml.safe_load(grid_package.read_text())
    config["MissionGrid-v0"]["env_wrapper"] = {"gymnasium.wrappers.FilterObservation": {"filter_keys": ["direction", "image"]}}
    grid_package.write_text(yaml.safe_dump(config))
    assert main(train_args("MissionGrid-v0", grid_package, tmp_path / "run")) == 0, capsys.readouterr().err


def test_an_error_inside_the_users_env_is_shown_with_its_type_frame_and_the_call_that_led_there(
    grid_package, tmp_path, capsys
):
    assert main(train_args("BrokenGrid-v0", grid_package, tmp_path / "run")) == 2
    err = capsys.readouterr().err
    assert "error: TypeError: the simulator takes a float force, got int64" in err
    assert f"raised in {tmp_path / 'mission_grid.py'}:" in err and ", in simulate" in err
    assert "called from sb3_hjsafe " in err and "--debug" in err
    assert "Traceback" not in err
    assert main(["--debug", *train_args("BrokenGrid-v0", grid_package, tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "in step" in err and "stable_baselines3" in err


def test_the_debug_variable_prints_the_traceback_too(grid_package, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv(DEBUG_VARIABLE, "1")
    assert main(train_args("BrokenGrid-v0", grid_package, tmp_path / "run")) == 2
    assert "Traceback (most recent call last)" in capsys.readouterr().err


def test_the_packages_own_checks_stay_one_line(grid_package, capsys):
    assert main(["train", "--algo", "hjdqm", "--env", "MissionGrid-v0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Did you mean 'hjdqn'" in err and "raised in" not in err


def test_a_bug_of_the_package_is_not_passed_off_as_a_users_mistake():
    def buggy():
        return {}["missing"]

    try:
        buggy()
    except KeyError as error:
        text = describe(error)
    assert text.startswith("KeyError: 'missing'") and "raised in" in text


def test_the_console_script_imports_an_env_module_from_the_current_folder_and_records_it(grid_package, tmp_path):
    script = Path(sys.executable).with_name("sb3-hjsafe")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"OMP_NUM_THREADS": "1"}
    config = yaml.safe_load(grid_package.read_text())
    config["MissionGrid-v0"]["env_wrapper"] = {"gymnasium.wrappers.FilterObservation": {"filter_keys": ["direction", "image"]}}
    grid_package.write_text(yaml.safe_dump(config))
    done = subprocess.run(
        [str(script), *train_args("MissionGrid-v0", grid_package, tmp_path / "run")],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    args = yaml.safe_load((tmp_path / "run" / "args.yml").read_text())
    assert args["gym_package_files"] == {"mission_grid": str(tmp_path / "mission_grid.py")}
    assert (tmp_path / "run" / "command.txt").read_text().startswith(f"cd {tmp_path} && ")
    assert json.loads((tmp_path / "run" / "training.json").read_text())["parts"][0]["end_step"] == 20


def test_minigrids_mission_is_named_as_the_key_sb3_cannot_batch(tmp_path, capsys):
    pytest.importorskip("minigrid")
    args = ["train", "--algo", "hjdqn", "--env", "MiniGrid-LavaGapS7-v0", "--gym-packages", "minigrid"]
    assert main([*args, "--output", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "observation key 'mission' of MiniGrid-LavaGapS7-v0 is a MissionSpace space" in err
    assert "filter_keys: ['direction', 'image']" in err and "Traceback" not in err


def test_the_console_script_finds_a_margin_function_in_the_current_folder(tmp_path):
    script = Path(sys.executable).with_name("sb3-hjsafe")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"OMP_NUM_THREADS": "1"}
    (tmp_path / "pole_margin.py").write_text("def margin(observation, info):\n    return 0.2 - abs(observation[2])\n")
    config = tmp_path / "hjdqn.yml"
    config.write_text(yaml.safe_dump({"CartPole-v1": {"policy": "MlpPolicy", "buffer_size": 100, "learning_starts": 10}}))
    argv = ["train", "--algo", "hjdqn", "--env", "CartPole-v1", "--config", str(config), "--n-timesteps", "20"]
    argv += ["--output", str(tmp_path / "run"), "--hyperparams", "margin=pole_margin:margin"]  # no --gym-packages
    done = subprocess.run([str(script), *argv], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert yaml.safe_load((tmp_path / "run" / "config.yml").read_text())["margin"] == "pole_margin:margin"
