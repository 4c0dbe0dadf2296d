"""One training run from an rl-zoo-format config: env, model, checkpoints, resume, and a record beside the model."""

from __future__ import annotations

import json
import os
import re
import shlex
import sys
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import yaml
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise, OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.vec_env import VecEnv

from sb3_hjsafe.common.utils import atomic_path, package_versions, sha256_file, write_json_atomic, write_text_atomic
from sb3_hjsafe.envs import (
    check_env_id,
    check_observation_space,
    import_env_packages,
    is_package_env,
    observation_options,
)
from sb3_hjsafe.hj.algorithms import get_algorithm, load_safety_model
from sb3_hjsafe.zoo.config import config_path, env_wrapper, load_hyperparameters, split_hyperparameters
from sb3_hjsafe.zoo.resume import (
    ResumePointCallback,
    discard_resume_point,
    load_resume_point,
    read_resume_point,
    run_logger,
    stop_on_signals,
)

CHECKPOINT_PREFIX = "checkpoint"
TRAINING_FILE = "training.json"


@dataclass
class TrainResult:
    model_path: Path
    hyperparameters: dict[str, Any]
    resumed_from: Path | None


def train(
    algo: str,
    env_id: str,
    output_dir: str | Path,
    config: str | Path | None = None,
    n_timesteps: int | None = None,
    seed: int = 0,
    overrides: dict[str, Any] | None = None,
    checkpoint_freq: int = 10_000,
    progress_bar: bool = True,
    verbose: int = 0,
    device: str = "auto",
    gym_packages: Sequence[str] = (),
    save_replay_buffer: bool = False,
) -> TrainResult:
    """Train ``algo`` on ``env_id`` with the config's hyperparameters and save ``<output_dir>/model.zip``.

    The run writes ``config.yml`` (the hyperparameters used), ``args.yml``, ``command.txt`` and
    ``versions.json`` beside the model, its log to ``progress.csv``, and every ``checkpoint_freq`` steps a resume
    point into ``<output_dir>/checkpoints`` (:mod:`sb3_hjsafe.zoo.resume`: the model as
    ``checkpoint_<steps>_steps.zip``, the replay buffer and the random states). Started again on the same
    ``output_dir``, it resumes from the newest resume point: the step count, schedules, buffer and log go on, and
    the envs are reset (seeded with ``seed`` plus the step count). SIGTERM or SIGINT stops the run at its next rollout
    start with a resume point there; a killed process loses the steps since its last point. Each part of the
    run is recorded in ``training.json`` (the step it started from, the step it reached, whether it was stopped).
    A finished run keeps its checkpoints but not its last resume point (the replay buffer is the largest file of a
    run): ``save_replay_buffer`` keeps the final buffer as ``replay_buffer.pkl`` beside the model, as rl-zoo3's
    ``--save-replay-buffer`` does. Started again, a finished run trains no more (its model is returned), or, with
    more ``n_timesteps``, goes on from its final model with an empty replay buffer. ``gym_packages`` are imported
    first, so that ids of other packages (``highway-v0`` with ``["highway_env"]``) are known.
    """
    cls = get_algorithm(algo)
    imported = import_env_packages(gym_packages)
    check_env_id(env_id)
    path = config_path(algo, config)
    hyperparams = {**load_hyperparameters(path, env_id), **(overrides or {})}
    run, algo_kwargs = split_hyperparameters(hyperparams)
    total = int(n_timesteps if n_timesteps is not None else run.get("n_timesteps", 100_000))
    if total < 1:
        raise ValueError(f"n_timesteps must be positive, got {total}")
    if checkpoint_freq < 1:
        raise ValueError(f"checkpoint_freq must be a positive number of steps, got {checkpoint_freq}")
    wrapper = env_wrapper(run.get("env_wrapper"))  # a bad one is refused before the run folder is written
    output_dir = Path(output_dir)
    checkpoints = output_dir / "checkpoints"
    _write_record(
        output_dir,
        path,
        hyperparams,
        dict(algo=algo, env=env_id, n_timesteps=total, seed=seed, gym_packages=list(gym_packages), gym_package_files=imported),
    )
    point = read_resume_point(checkpoints)
    resumed_at = None if point is None else int(point["num_timesteps"])
    env = _vec_env(env_id, int(run.get("n_envs", 1)), seed + (resumed_at or 0), run.get("env_kwargs"), wrapper)
    model_path = output_dir / "model.zip"
    # without a resume point: a finished run's final model (trained further, or already done), else the newest
    # checkpoint of a run written before resume points existed
    older = None if point is not None else (model_path if model_path.is_file() else latest_checkpoint(checkpoints))
    if point is not None:
        model = load_resume_point(cls, checkpoints, env, device=device)
        resumed_from = checkpoints / point["model"]
    elif older is not None:
        model = cls.load(older, env=env, device=device)
        if model.num_timesteps >= total:  # nothing left to train: the run is done
            env.close()
            return TrainResult(older, hyperparams, None)
        warnings.warn(
            f"{output_dir} has no resume point: training goes on from {older.name} ({model.num_timesteps} steps) with an "
            "empty replay buffer",
            stacklevel=2,
        )
        resumed_at, resumed_from = model.num_timesteps, older
    else:
        if "noise_type" in run:
            algo_kwargs["action_noise"] = action_noise(run["noise_type"], float(run.get("noise_std", 0.1)), env.action_space)
        model = cls(run.get("policy", "CnnPolicy"), env, seed=seed, verbose=verbose, device=device, **algo_kwargs)
        resumed_from = None
    model.set_logger(run_logger(output_dir, resumed_at, verbose))
    remaining = max(total - model.num_timesteps, 0)
    callback = ResumePointCallback(checkpoint_freq, checkpoints, prefix=CHECKPOINT_PREFIX)
    part = _start_part(output_dir, model.num_timesteps, total)
    if remaining > 0:
        with stop_on_signals(callback):
            model.learn(remaining, callback=callback, progress_bar=progress_bar, reset_num_timesteps=resumed_at is None)
    stopped_at = callback.stopped_at
    _end_part(output_dir, part, model.num_timesteps if stopped_at is None else stopped_at, stopped_at is not None)
    env.close()
    if stopped_at is not None:
        raise TrainingStopped(f"stopped at step {stopped_at} of {total}; run it again to resume", stopped_at)
    with atomic_path(model_path) as tmp:
        model.save(tmp)  # the temporary name has a suffix, so SB3 writes to it as is
    if save_replay_buffer:
        with atomic_path(output_dir / "replay_buffer.pkl") as tmp:
            model.save_replay_buffer(tmp)  # type: ignore[attr-defined]
    discard_resume_point(checkpoints)  # the run is whole: its buffer would only take disk space
    return TrainResult(model_path, hyperparams, resumed_from)


class TrainingStopped(RuntimeError):
    """A run stopped by a signal before its last step, with a resume point where it stopped.

    :param steps: the step count it reached.
    """

    def __init__(self, message: str, steps: int):
        super().__init__(message)
        self.steps = steps


def training_parts(output_dir: str | Path) -> list[dict[str, Any]]:
    """The parts a run was trained in (``training.json``): each part's ``start_step``, ``end_step`` (``None`` for
    one killed before it ended) and whether it was ``stopped`` by a signal; ``[]`` for a folder with none."""
    path = Path(output_dir) / TRAINING_FILE
    return json.loads(path.read_text())["parts"] if path.is_file() else []


def _start_part(output_dir: Path, start_step: int, total: int) -> int:
    parts = [*training_parts(output_dir), {"start_step": start_step, "end_step": None, "n_timesteps": total}]
    write_json_atomic(output_dir / TRAINING_FILE, {"parts": parts})
    return len(parts) - 1


def _end_part(output_dir: Path, index: int, end_step: int, stopped: bool) -> None:
    parts = training_parts(output_dir)
    parts[index].update(end_step=end_step, stopped=stopped)
    write_json_atomic(output_dir / TRAINING_FILE, {"parts": parts})


def _vec_env(
    env_id: str, n_envs: int, seed: int, env_kwargs: dict[str, Any] | None, wrapper: Callable[[gym.Env], gym.Env] | None
) -> VecEnv:
    """SB3's ``make_vec_env``; where it fails, an observation space it cannot batch is named as the cause."""
    try:
        return make_vec_env(env_id, n_envs=n_envs, seed=seed, env_kwargs=env_kwargs, wrapper_class=wrapper)
    except Exception:
        probe = gym.make(env_id, **(env_kwargs or {}))
        try:
            check_observation_space((wrapper(probe) if wrapper else probe).observation_space, env_id)
        finally:
            probe.close()
        raise


def trained_observation_options(model_path: str | Path, env_id: str) -> dict[str, Any]:
    """The options that decide what the env shows (``observation_options``) that a run trained its model with.

    Read from the run's ``config.yml`` beside ``model_path`` (what :func:`train` writes), and only when its
    ``args.yml`` names ``env_id``: a frame history or an image size changes the observations, often without
    changing their shape, so a model evaluated without them is silently wrong. Nothing is found for a model
    saved elsewhere (``{}``).

    :param model_path: the trained model's file.
    :param env_id: the env it is about to run on.
    """
    folder = Path(model_path).parent
    config_file, args_file = folder / "config.yml", folder / "args.yml"
    if not (config_file.is_file() and args_file.is_file()):
        return {}
    trained_on = (yaml.safe_load(args_file.read_text()) or {}).get("env")
    if trained_on is None or trained_on.rpartition(":")[2] != env_id.rpartition(":")[2]:
        return {}
    env_kwargs = (yaml.safe_load(config_file.read_text()) or {}).get("env_kwargs") or {}
    return {key: env_kwargs[key] for key in observation_options(env_id) if key in env_kwargs}


def evaluation_env_kwargs(
    model_path: str | Path,
    env_id: str,
    protocol_env_kwargs: Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | None = None,
    *,
    announce: bool = False,
) -> dict[str, Any]:
    """The options an evaluation makes ``env_id`` with, each layer over the one before.

    The package's environments run through failures (``terminate_on_failure=False``; another package's env keeps
    its own options), then the observation options the model was trained with
    (:func:`trained_observation_options`), then the protocol's ``env_kwargs``, then the user's ``overrides``.

    :param model_path: the model (critic) file being evaluated.
    :param env_id: the env it runs on.
    :param protocol_env_kwargs: the evaluation protocol's options (``EvaluationProtocol.env_kwargs``).
    :param overrides: the caller's own options (a command line's ``--env-kwargs``).
    :param announce: print the trained observation options when there are any.
    """
    defaults = {"terminate_on_failure": False} if is_package_env(env_id) else {}
    trained = trained_observation_options(model_path, env_id)
    if trained and announce:
        print(f"observation options the model was trained with (its run's config.yml): {trained}")
    return {**defaults, **trained, **(protocol_env_kwargs or {}), **(overrides or {})}


def action_noise(kind: str, std: float, action_space: spaces.Space) -> ActionNoise:
    """The zoo's ``noise_type`` / ``noise_std`` keys as an SB3 action noise."""
    if not isinstance(action_space, spaces.Box):
        raise ValueError(f"noise_type={kind!r} needs a continuous (Box) action space, got {action_space}")
    shape = action_space.shape
    kinds = {"normal": NormalActionNoise, "ornstein-uhlenbeck": OrnsteinUhlenbeckActionNoise}
    if kind not in kinds:
        raise ValueError(f"unknown noise_type {kind!r}; valid: {sorted(kinds)}")
    return kinds[kind](mean=np.zeros(shape), sigma=std * np.ones(shape))


def run_checkpoints(folder: Path) -> list[tuple[int, Path]]:
    """``(steps, path)`` of every checkpoint in ``folder`` (a run's ``checkpoints``), in training order."""
    found = []
    for candidate in Path(folder).glob(f"{CHECKPOINT_PREFIX}_*_steps.zip"):
        match = re.fullmatch(rf"{CHECKPOINT_PREFIX}_(\d+)_steps\.zip", candidate.name)
        if match:
            found.append((int(match.group(1)), candidate))
    return sorted(found)


def run_critics(model_path: str | Path, device: str = "cpu") -> dict[str, Any]:
    """A run's critics in training order, loaded: every checkpoint saved before its final model (``"<steps>
    steps"``), then the final model (``"final"``); the candidates of
    :func:`~sb3_hjsafe.eval.closed_loop.select_critic`.

    The last checkpoint is left out where it is the final model less its last gradient step.
    """
    final = load_safety_model(model_path, device=device)
    folder = Path(model_path).parent / "checkpoints"
    if not folder.is_dir():
        raise FileNotFoundError(f"no checkpoints beside {model_path} (expected the run's {folder}): train it with `train`")
    critics = {
        f"{steps} steps": load_safety_model(path, device=device)
        for steps, path in run_checkpoints(folder)
        if steps < final.num_timesteps
    }
    return {**critics, "final": final}


def critic_digests(model_path: str | Path, checkpoints: bool) -> dict[str, str]:
    """File name -> SHA-256 of the critics an evaluation draws from: the model, and with ``checkpoints`` every
    checkpoint of its run (what decides :class:`~sb3_hjsafe.eval.pass_log.PassLog`'s passes)."""
    model = Path(model_path)
    files = [model, *(path for _, path in run_checkpoints(model.parent / "checkpoints"))] if checkpoints else [model]
    return {path.name: sha256_file(path) for path in files}


def latest_checkpoint(folder: Path) -> Path | None:
    """The checkpoint with the most steps in ``folder``, or ``None``."""
    found = run_checkpoints(folder)
    return found[-1][1] if found else None


def _write_record(output_dir: Path, config: Path, hyperparams: dict[str, Any], args: dict[str, Any]) -> None:
    def plain(value: Any) -> Any:
        return value if isinstance(value, int | float | str | bool | list | dict | type(None)) else repr(value)

    write_text_atomic(output_dir / "config.yml", yaml.safe_dump({k: plain(v) for k, v in hyperparams.items()}, sort_keys=True))
    write_text_atomic(output_dir / "args.yml", yaml.safe_dump({**args, "config": str(config)}, sort_keys=True))
    # the module search path the run's imports (its --gym-packages, margin functions) were found on
    search_path = f"PYTHONPATH={shlex.quote(os.environ['PYTHONPATH'])} " if os.environ.get("PYTHONPATH") else ""
    command = f"cd {shlex.quote(os.getcwd())} && {search_path}{shlex.join([sys.executable, *sys.argv])}\n"
    write_text_atomic(output_dir / "command.txt", command)
    write_json_atomic(output_dir / "versions.json", package_versions())
