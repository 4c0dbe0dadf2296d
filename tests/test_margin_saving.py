"""Margin functions are the caller's code: a model saves what its margin was, not the function, and loads anywhere."""

import subprocess
import sys
import threading

import gymnasium as gym
import numpy as np
import pytest

from sb3_hjsafe import HJDDPG, HJDQN
from sb3_hjsafe.hj.margins import CallableMargin, InfoMargin, UnsavedMargin

ALGOS = {HJDQN: "CartPole-v1", HJDDPG: "Pendulum-v1"}
TINY = {"buffer_size": 200, "learning_starts": 20, "batch_size": 8, "policy_kwargs": {"net_arch": [8]}}


def closure_margin():
    """A margin over something that cannot be pickled (as a closure over a rendering env would be)."""
    lock = threading.Lock()

    def first_coordinate(observation, info):
        with lock:
            return float(observation[0])

    return first_coordinate


@pytest.mark.parametrize("cls", ALGOS)
def test_a_closure_margin_is_not_saved_and_the_model_loads_in_a_process_without_it(cls, tmp_path):
    model = cls("MlpPolicy", ALGOS[cls], margin=closure_margin(), seed=0, **TINY)
    model.learn(40)
    model.save(tmp_path / "model")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip"]  # nothing half-written beside it
    code = (
        f"from sb3_hjsafe import {cls.__name__} as C; m = C.load({str(tmp_path / 'model.zip')!r}); "
        "print(m.margin_description, type(m.margin_source).__name__, m.predict(m.observation_space.sample())[0].shape)"
    )
    shown = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True).stdout
    assert shown.startswith("margin function first_coordinate UnsavedMargin")
    loaded = cls.load(tmp_path / "model.zip", env=gym.make(ALGOS[cls]))
    assert isinstance(loaded.margin_source, UnsavedMargin)
    with pytest.raises(ValueError, match=r"trained with a margin function first_coordinate, .*load\(path, env, margin=fn\)"):
        loaded.learn(10)
    again = cls.load(tmp_path / "model.zip", env=gym.make(ALGOS[cls]), margin=closure_margin())
    again.learn(10, reset_num_timesteps=False)
    assert isinstance(again.margin_source, CallableMargin) and again.num_timesteps >= 50


def test_keeping_a_margin_that_cannot_be_saved_is_a_clear_error_that_writes_nothing(tmp_path):
    model = HJDQN("MlpPolicy", "CartPole-v1", margin=closure_margin(), **TINY)
    with pytest.raises(ValueError, match=r"the margin function first_coordinate cannot be saved with the model \(TypeError"):
        model.save(tmp_path / "model", include=["margin_source"])
    assert list(tmp_path.iterdir()) == []


def test_a_declarative_margin_is_saved_and_set_margin_replaces_any(tmp_path):
    model = HJDQN("MlpPolicy", "CartPole-v1", margin="reward", **TINY)
    model.save(tmp_path / "model")
    loaded = HJDQN.load(tmp_path / "model.zip")
    assert loaded.margin_source.name == "reward" and loaded.margin_saved
    loaded.set_margin("info", margin_key="gap")
    assert isinstance(loaded.margin_source, InfoMargin) and loaded.margin_description == "info['gap']"
    # replaced on load as SB3 users do: the model still names what it lacks instead of failing in bind()
    replaced = HJDQN.load(tmp_path / "model.zip", env=gym.make("CartPole-v1"), custom_objects={"margin_source": None})
    with pytest.raises(ValueError, match="trained with a reward"):
        replaced.learn(5)
    assert np.isfinite(replaced.q_values(np.zeros((1, 4), np.float32)).numpy()).all()
