"""Runs that survive an interruption: a resume point holds what the stopped run had, and the run goes on from it.

Tiny models on 32 px Dubins frames (every buffer class the HJ models use: images, cached latents of a frozen
backbone, trunk tokens of a partially fine-tuned one) and gymnasium's own CartPole (another package's env, with a
margin function); a killed ``sb3-hjsafe train`` and a killed grid run in child processes.
"""

import copy
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch as th
import yaml
from helpers import TINY_HJDQN
from stable_baselines3.common.env_util import make_vec_env

from sb3_hjsafe import HJDDPG, HJDQN
from sb3_hjsafe.grid import load_grid, run_grid
from sb3_hjsafe.hj.compact_buffers import CompactStorage
from sb3_hjsafe.zoo.resume import (
    RESUME_FILE,
    ResumePointCallback,
    load_resume_point,
    read_resume_point,
)
from sb3_hjsafe.zoo.run import TrainingStopped, run_checkpoints, train, training_parts

pytestmark = [
    pytest.mark.usefixtures("one_thread"),
    pytest.mark.filterwarnings("ignore:backbone=.* with random weights:UserWarning"),
]

ENV = {"image_size": 32, "start_box": 3.0, "start_in_failure": True, "terminate_on_failure": False, "max_episode_steps": 30}
SMALL = {"buffer_size": 300, "learning_starts": 16, "batch_size": 8, "train_freq": 1, "policy_kwargs": {"net_arch": [16]}}
SMALL["device"] = "cpu"
#: (algorithm, env id, backbone options): the buffer each keeps
CASES = {
    "images (fine-tuned)": (HJDQN, "sb3_hjsafe/DubinsCar-v0", {"backbone": "scratch_cnn", "finetune": True}),
    "latents (frozen)": (HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0", {"backbone": "scratch_cnn"}),
    "trunk tokens (last block)": (
        HJDQN,
        "sb3_hjsafe/DubinsCar-v0",
        dict(backbone="dinov2_cls", finetune=True, finetune_blocks=1, backbone_kwargs={"size": "tiny", "image_size": 28}),
    ),
}


def build(cls, env_id, options, seed=0):
    env = make_vec_env(env_id, n_envs=2, seed=seed, env_kwargs=ENV)
    options = {"backbone_kwargs": {"size": "tiny", "image_size": 32}, **options}
    return cls("CnnPolicy", env, seed=seed, **SMALL, **options)


class StopAt(ResumePointCallback):
    """Asks for a stop once ``stop`` steps are done, as the SIGTERM handler of ``train`` does, and keeps what the
    model held when its point was taken."""

    def __init__(self, stop, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.stop = stop

    def _on_step(self):
        if self.num_timesteps >= self.stop:
            self.request_stop()
        return super()._on_step()

    def take_point(self, stop=False):
        super().take_point(stop)
        model = self.model
        self.at_point = {
            "buffer": {k: v.copy() for k, v in buffer_arrays(model.replay_buffer).items()},
            "pos": (model.replay_buffer.pos, model.replay_buffer.full),
            "parameters": {k: v.clone() for k, v in model.policy.state_dict().items()},
            "optimizers": copy.deepcopy(optimizer_states(model)),
            "counts": (model.num_timesteps, model._n_updates, getattr(model, "_n_calls", None)),
            "random_states": (np.random.get_state(), th.get_rng_state(), copy.deepcopy(model.action_space.np_random)),
        }


def buffer_arrays(buffer):
    arrays = {name: value for name, value in vars(buffer).items() if isinstance(value, np.ndarray)}
    for name in ("observations", "next_observations"):  # dict buffers keep a dict of arrays
        if isinstance(getattr(buffer, name, None), dict):
            arrays.update({f"{name}.{key}": value for key, value in getattr(buffer, name).items()})
    if isinstance(buffer, CompactStorage):  # the pending next observations and the episode ends kept apart
        arrays.update({f"pending.{key}": value for key, value in buffer._pending.items()})
        arrays.update({f"side.{index}.{key}": v for index, entry in buffer._side.items() for key, v in entry.items()})
    return arrays


def optimizer_states(model):
    """The state of each optimizer of a model: DQN's one, DDPG's actor and critic ones."""
    owners = {"q": getattr(model, "q_net", None) and model.policy, "actor": getattr(model, "actor", None)}
    owners["critic"] = getattr(model, "critic", None)
    return {name: owner.optimizer.state_dict() for name, owner in owners.items() if owner is not None}


def states_equal(first, second):
    if isinstance(first, th.Tensor):
        return th.equal(first, second)
    if isinstance(first, dict):
        return first.keys() == second.keys() and all(states_equal(first[k], second[k]) for k in first)
    if isinstance(first, list | tuple):
        return len(first) == len(second) and all(states_equal(a, b) for a, b in zip(first, second, strict=True))
    return first == second


@pytest.mark.parametrize("case", list(CASES))
def test_a_resume_point_holds_the_buffer_optimizer_parameters_and_random_states_of_the_stop(case, tmp_path):
    cls, env_id, options = CASES[case]
    model = build(cls, env_id, options)
    callback = StopAt(60, 1000, tmp_path)
    model.learn(200, callback=callback)
    at_stop = callback.at_point
    assert callback.stopped_at == 60 and at_stop["counts"][1] > 0  # gradient steps were taken before the stop
    assert model.num_timesteps == 62  # the step after the point ran, and was not stored

    resumed = load_resume_point(cls, tmp_path, make_vec_env(env_id, n_envs=2, seed=1, env_kwargs=ENV), device="cpu")
    assert type(resumed.replay_buffer) is type(model.replay_buffer)
    assert (resumed.replay_buffer.pos, resumed.replay_buffer.full) == at_stop["pos"] == (30, False)
    loaded = buffer_arrays(resumed.replay_buffer)
    assert loaded.keys() == at_stop["buffer"].keys() and len(loaded) > 6
    assert all(np.array_equal(loaded[k], v, equal_nan=True) for k, v in at_stop["buffer"].items())
    assert states_equal(dict(resumed.policy.state_dict()), at_stop["parameters"])
    assert at_stop["optimizers"] and states_equal(optimizer_states(resumed), at_stop["optimizers"])
    assert all(state["state"] for state in at_stop["optimizers"].values())  # Adam's moments, not a fresh optimizer
    assert (resumed.num_timesteps, resumed._n_updates, getattr(resumed, "_n_calls", None)) == at_stop["counts"]
    # the same random numbers come next: exploration, buffer sampling and noise go on as they would have
    numpy_state, torch_state, space_rng = at_stop["random_states"]
    np.random.set_state(numpy_state)
    expected = np.random.rand(3), th.set_rng_state(torch_state) or th.rand(3), space_rng.random(3)
    draws = load_resume_point(cls, tmp_path, None, device="cpu"), np.random.rand(3), th.rand(3)
    assert np.array_equal(draws[1], expected[0]) and th.equal(draws[2], expected[1])
    assert np.array_equal(draws[0].action_space.np_random.random(3), expected[2])
    # and it trains on: the first transitions after the resume follow the stored ones (the envs were reset)
    resumed.learn(20, reset_num_timesteps=False)
    assert resumed.num_timesteps == 80 and resumed.replay_buffer.pos == 40 and resumed._n_updates > at_stop["counts"][1]


def test_points_are_taken_every_save_freq_steps_and_keep_one_buffer(tmp_path):
    model = build(*CASES["images (fine-tuned)"][:2], {"backbone": "scratch_cnn", "finetune": True})
    model.learn(100, callback=ResumePointCallback(40, tmp_path))
    record = read_resume_point(tmp_path)
    assert record["num_timesteps"] == 80 and record["model"] == "checkpoint_80_steps.zip"
    assert {p.name for p in tmp_path.iterdir()} == {
        "checkpoint_40_steps.zip",
        "checkpoint_80_steps.zip",
        RESUME_FILE,
        "replay_buffer_80_steps.pkl",
    }
    (tmp_path / "replay_buffer_80_steps.pkl").unlink()  # a point whose files are not all there is no point
    assert read_resume_point(tmp_path) is None
    with pytest.raises(FileNotFoundError, match="no resume point"):
        load_resume_point(HJDQN, tmp_path, None)
    with pytest.raises(ValueError, match="save_freq must be a positive number of steps, got 0"):
        ResumePointCallback(0, tmp_path)


def progress_steps(folder: Path) -> list[int]:
    with open(folder / "progress.csv", newline="") as handle:
        return [int(float(row["time/total_timesteps"])) for row in csv.DictReader(handle)]


def test_a_stopped_train_resumes_to_the_uninterrupted_runs_step_count_with_one_log(tmp_path, monkeypatch):
    options = {**TINY_HJDQN, "n_envs": 2, "env_kwargs": {**TINY_HJDQN["env_kwargs"], "max_episode_steps": 10}}
    run = dict(algo="hjdqn", env_id="sb3_hjsafe/DubinsCar-v0", n_timesteps=240, overrides=options, progress_bar=False)
    whole = train(output_dir=tmp_path / "whole", checkpoint_freq=40, **run)

    original_on_step = ResumePointCallback._on_step

    def stop_at_100(self):  # what SIGTERM does, at a step known in advance
        if self.num_timesteps >= 100:
            self.request_stop()
        return original_on_step(self)

    monkeypatch.setattr(ResumePointCallback, "_on_step", stop_at_100)
    with pytest.raises(TrainingStopped, match="stopped at step 100 of 240; run it again to resume") as stopped:
        train(output_dir=tmp_path / "parts", checkpoint_freq=40, **run)
    assert stopped.value.steps == 100 and read_resume_point(tmp_path / "parts" / "checkpoints")["num_timesteps"] == 100
    monkeypatch.setattr(ResumePointCallback, "_on_step", original_on_step)
    again = train(output_dir=tmp_path / "parts", checkpoint_freq=40, **run)

    # the stop point resumed the run but is no checkpoint: an evaluation's candidates are the grid's every 40 steps
    assert again.resumed_from == tmp_path / "parts" / "checkpoints" / "stopped_100_steps.zip"
    assert [steps for steps, _ in run_checkpoints(tmp_path / "parts" / "checkpoints")] == [40, 80, 120, 160, 200]
    assert not (tmp_path / "parts" / "checkpoints" / "stopped_100_steps.zip").exists()  # superseded at 120
    assert HJDQN.load(again.model_path).num_timesteps == HJDQN.load(whole.model_path).num_timesteps == 240
    assert training_parts(tmp_path / "parts") == [
        {"start_step": 0, "end_step": 100, "n_timesteps": 240, "stopped": True},
        {"start_step": 100, "end_step": 240, "n_timesteps": 240, "stopped": False},
    ]
    steps = progress_steps(tmp_path / "parts")
    assert steps == sorted(steps) and len(set(steps)) == len(steps)  # one log: its step column only grows
    assert steps[0] < 100 < steps[-1] and len(steps) == len(progress_steps(tmp_path / "whole"))
    # a finished run keeps its checkpoints, not its last buffer
    assert read_resume_point(tmp_path / "parts" / "checkpoints") is None
    assert not list((tmp_path / "parts" / "checkpoints").glob("*.pkl"))


CARTPOLE = {
    "policy": "MlpPolicy",
    "margin": "helpers:pole_margin",
    "buffer_size": 2000,
    "learning_starts": 50,
    "batch_size": 16,
    "policy_kwargs": {"net_arch": [16]},
}


def run_until_point(argv: list[str], folder: Path, env: dict[str, str]) -> int:
    """Start ``argv`` in a child process, kill it (SIGKILL) once it has taken a resume point; return that point's step."""
    process = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    try:
        while read_resume_point(folder) is None:
            if process.poll() is not None:
                raise AssertionError(f"the run ended before its first resume point: {process.stderr.read()}")
            if time.time() > deadline:
                raise AssertionError("no resume point within 240 s")
            time.sleep(0.2)
        process.send_signal(signal.SIGKILL)
        process.wait(30)
    finally:
        if process.poll() is None:
            process.kill()
    return read_resume_point(folder)["num_timesteps"]


def child_env() -> dict[str, str]:
    tests = str(Path(__file__).resolve().parent)  # the margin function lives in tests/helpers.py
    path = os.pathsep.join(filter(None, [tests, os.environ.get("PYTHONPATH")]))
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1"}


def test_a_killed_train_on_another_packages_env_loses_only_the_steps_since_its_last_point(tmp_path):
    config = tmp_path / "hjdqn.yml"
    config.write_text(yaml.safe_dump({"CartPole-v1": CARTPOLE}))
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "sb3_hjsafe", "train", "--algo", "hjdqn", "--env", "CartPole-v1", "--config", str(config)]
    argv += ["--output", str(out), "--n-timesteps", "3000", "--checkpoint-freq", "500"]
    killed_at = run_until_point(argv, out / "checkpoints", child_env())
    assert killed_at >= 500 and not (out / "model.zip").exists()
    assert training_parts(out)[0]["end_step"] is None  # the killed part never ended
    done = subprocess.run(argv, env=child_env(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"resumed from {out / 'checkpoints' / f'checkpoint_{killed_at}_steps.zip'}" in done.stdout
    model = HJDQN.load(out / "model.zip")
    assert model.num_timesteps == 3000 and model.margin_source.name == "margin function helpers:pole_margin"
    assert [part["start_step"] for part in training_parts(out)] == [0, killed_at]
    steps = progress_steps(out)
    assert steps == sorted(steps) and len(set(steps)) == len(steps)


def test_a_killed_grid_cell_resumes_from_its_last_point_and_says_so(tmp_path):
    grid = {
        "env": "sb3_hjsafe/DubinsCar-v0",
        "algo": "hjdqn",
        "seeds": [0],
        "n_timesteps": 400,
        "checkpoint_freq": 100,
        "training": ["finetuned"],
        "hyperparams": {**{k: v for k, v in TINY_HJDQN.items() if k != "backbone_kwargs"}, "env_kwargs": ENV},
        "backbones": {"scratch_cnn": {"hyperparams": {"backbone_kwargs": {"size": "tiny", "image_size": 32}}}},
        "evaluate": {"episodes": 1, "max_steps": 5, "tau": 0.0, "starts": "all"},
    }
    path = tmp_path / "grid.yml"
    path.write_text(yaml.safe_dump(grid))
    out = tmp_path / "out"
    cell = out / "cells" / "scratch_cnn-finetuned-seed0"
    argv = [sys.executable, "-m", "sb3_hjsafe", "grid", str(path), "--output", str(out)]
    killed_at = run_until_point(argv, cell / "checkpoints", child_env())
    # the grid's own process was killed; its child (the training) goes with it or is ended here
    subprocess.run(["pkill", "-KILL", "-f", str(cell)], check=False)
    time.sleep(0.5)
    point = read_resume_point(cell / "checkpoints")["num_timesteps"]
    assert point >= killed_at and not (cell / "model.zip").exists()
    run_grid(load_grid(path), out, progress_bar=False, echo=lambda message: None)
    record = json.loads((cell / "cell.json").read_text())
    assert record["resumed_from_steps"] == [point] and point % 100 == 0
    assert HJDQN.load(cell / "model.zip").num_timesteps == 400 and (cell / "evaluation.json").is_file()
