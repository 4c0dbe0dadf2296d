"""Collecting trajectory datasets: a reference controller plus action noise, recorded with Minari.

Episodes are written in chunks, each a complete Minari dataset that is built in a hidden staging folder and
renamed into place only once it is whole. An interrupted collection therefore loses at most the chunk in
progress, which the next call with the same arguments redoes from its seeds: episode ``i`` is always reset
with seed ``seed + i`` and draws its action noise from its own generator, so a resumed collection holds
exactly the episodes an uninterrupted one would.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from tqdm.auto import tqdm

from sb3_hjsafe.common.utils import check_finite_number, package_versions, to_jsonable, write_json_atomic
from sb3_hjsafe.data.dataset import (
    COLLECTION_FILE,
    DATASET_FORMAT,
    chunk_episodes,
    chunk_id,
    image_key,
    import_minari,
    read_collection_file,
)
from sb3_hjsafe.envs import check_env_id, reference_controller

#: Environment options for collection, per environment entry point: episodes that approach hazards, enter and
#: leave them (no termination on failure), from safe starts, with proprioception beside the image (and, for
#: CarGoal, the privileged goal state a trained nominal agent reads).
COLLECTION_ENV_DEFAULTS: dict[str, dict[str, Any]] = {
    "sb3_hjsafe.envs.dubins:DubinsCarEnv": {"proprio": True, "terminate_on_failure": False, "start_in_failure": False},
    "sb3_hjsafe.envs.bullet_car_goal:BulletCarGoalEnv": {"obs_keys": ["image", "proprio", "state"]},
}

#: Hidden folder where the chunk in progress is built (removed at the start of every collection).
STAGING_DIR = ".staging"
#: Second entropy word of the noise generators, so that the noise of episode ``i`` is not the environment's
#: own random stream (gymnasium seeds ``reset(seed=s)`` with the same PCG64 generator as ``default_rng(s)``).
_NOISE_STREAM = 0x6E6F6973


def collect_dataset(
    path: str | Path,
    env_id: str = "sb3_hjsafe/DubinsCar-v0",
    n_episodes: int = 200,
    *,
    controller: Any = None,
    action_noise: float = 0.3,
    env_kwargs: dict[str, Any] | None = None,
    max_episode_steps: int = 100,
    seed: int = 0,
    chunk_size: int = 10,
    progress_bar: bool = True,
) -> Path:
    """Run the environment's reference controller with action noise and record the episodes as a dataset.

    Calling it again with the same arguments resumes an interrupted collection (or returns at once when the
    dataset is complete); other arguments are refused with the name of the field that differs.

    >>> from sb3_hjsafe.data import TrajectoryDataset, collect_dataset
    >>> path = collect_dataset("datasets/dubins", n_episodes=200)  # doctest: +SKIP
    >>> TrajectoryDataset.open(path).episode(0).pixels.shape  # doctest: +SKIP
    (101, 64, 64, 3)

    :param path: dataset folder (created if needed; a Minari datasets root, see :mod:`sb3_hjsafe.data.dataset`).
    :param env_id: gymnasium id of an environment with an image observation and ``info["margin"]`` (or, where the
        simulator labels failures only, ``info["failure"]``: the margin is then recorded as NaN).
    :param n_episodes: number of episodes.
    :param controller: any object with SB3's ``predict(obs, state, episode_start, deterministic)``; default: the
        environment's reference controller (``DubinsPID`` for the Dubins car).
    :param action_noise: ``Discrete`` actions: probability of a uniformly random action; ``Box`` actions: standard
        deviation of the Gaussian noise added (then clipped to the bounds).
    :param env_kwargs: environment options; they override the collection defaults (for the Dubins car
        ``proprio=True, terminate_on_failure=False, start_in_failure=False``).
    :param max_episode_steps: time limit of an episode.
    :param seed: episode ``i`` is reset with seed ``seed + i``.
    :param chunk_size: episodes per chunk (the most an interruption can cost).
    :param progress_bar: show a tqdm bar over episodes.
    :return: the dataset folder.
    """
    path = Path(path)
    env_id = check_env_id(env_id)
    entry_point = str(gym.spec(env_id).entry_point)
    kwargs = {**COLLECTION_ENV_DEFAULTS.get(entry_point, {}), **(env_kwargs or {})}
    env = gym.make(env_id, max_episode_steps=_positive_int("max_episode_steps", max_episode_steps), **kwargs)
    try:
        image_key(env.observation_space)
        if controller is None:
            controller = reference_controller(env_id)(env)
        if not callable(getattr(controller, "predict", None)):
            raise TypeError(f"controller must have SB3's predict(observation, ...) method, got {type(controller).__name__}")
        args = {
            "env_id": env_id,
            "n_episodes": _positive_int("n_episodes", n_episodes),
            "controller": f"{type(controller).__module__}.{type(controller).__qualname__}",
            "action_noise": _check_noise(action_noise, env.action_space),
            "env_kwargs": kwargs,
            "max_episode_steps": max_episode_steps,
            "seed": _non_negative_int("seed", seed),
            "chunk_size": _positive_int("chunk_size", chunk_size),
        }
        _start_or_resume(path, args)
        _collect_chunks(path, env, controller, args, progress_bar)
    finally:
        env.close()
    return path


def _collect_chunks(path: Path, env: gym.Env, controller: Any, args: dict[str, Any], progress_bar: bool) -> None:
    DataCollector = import_minari().DataCollector

    n_episodes, chunk_size = args["n_episodes"], args["chunk_size"]
    chunks = range(-(-n_episodes // chunk_size))
    todo = [c for c in chunks if not _chunk_done(path, c)]
    done = n_episodes - sum(len(chunk_episodes(c, n_episodes, chunk_size)) for c in todo)
    if not todo:
        return
    staging = path / STAGING_DIR
    shutil.rmtree(staging, ignore_errors=True)  # a chunk left half-written by an interruption
    staging.mkdir()
    with _minari_root(staging), tqdm(total=n_episodes, initial=done, unit="episode", disable=not progress_bar) as bar:
        # raw uint8 frames: Minari's default JPEG encoding would change the pixels
        collector = DataCollector(env, step_data_callback=SafetyInfoCallback, record_infos=True, jpeg_encoding=False)
        try:
            for chunk in todo:
                for episode_id in chunk_episodes(chunk, n_episodes, chunk_size):
                    _run_episode(collector, controller, episode_id, args)
                    bar.update(1)
                _create_chunk(collector, chunk, args)
                os.replace(staging / chunk_id(chunk), path / chunk_id(chunk))
        finally:
            collector.close()
    shutil.rmtree(staging, ignore_errors=True)


def _run_episode(env: gym.Env, controller: Any, episode_id: int, args: dict[str, Any]) -> None:
    episode_seed = args["seed"] + episode_id
    rng = np.random.default_rng([episode_seed, _NOISE_STREAM])
    observation, _ = env.reset(seed=episode_seed)
    state, start, done = None, True, False
    while not done:
        action, state = controller.predict(observation, state=state, episode_start=np.array([start]), deterministic=True)
        action = noisy_action(action, env.action_space, args["action_noise"], rng)
        observation, _, terminated, truncated, _ = env.step(action)
        start, done = False, terminated or truncated


def noisy_action(action: Any, action_space: spaces.Space, noise: float, rng: np.random.Generator) -> Any:
    """``action`` with exploration noise: a uniformly random ``Discrete`` action with probability ``noise``, or
    Gaussian noise of standard deviation ``noise`` on a ``Box`` action, clipped to its bounds.
    """
    if isinstance(action_space, spaces.Discrete):
        index = int(np.asarray(action).reshape(-1)[0])
        if rng.random() < noise:
            index = int(action_space.start + rng.integers(action_space.n))
        return index
    if isinstance(action_space, spaces.Box):
        value = np.asarray(action, dtype=np.float64).reshape(action_space.shape)
        value = value + rng.normal(0.0, noise, size=action_space.shape)
        return np.clip(value, action_space.low, action_space.high).astype(action_space.dtype)
    raise TypeError(f"action noise needs a Discrete or Box action space, got {action_space}")


def _create_chunk(collector: Any, chunk: int, args: dict[str, Any]) -> None:
    episodes = chunk_episodes(chunk, args["n_episodes"], args["chunk_size"])
    with warnings.catch_warnings():
        # Minari asks for an author, e-mail and code link; the collection arguments are recorded instead
        warnings.filterwarnings("ignore", message=r"`(author|author_email|code_permalink)` is set to None")
        collector.create_dataset(
            chunk_id(chunk),
            eval_env=collector.env.spec,
            algorithm_name=f"{args['controller']} + action noise {args['action_noise']}",
            description=(
                f"sb3-hjsafe trajectories of {args['env_id']}, episodes {episodes.start}..{episodes.stop - 1} "
                f"(episode i reset with seed {args['seed']} + i); infos: margin, failure, success."
            ),
        )


class SafetyInfoCallback:
    """Minari step-data callback that records the safety signals of ``info`` only, each frame: ``margin``
    (float32), ``failure`` and ``success`` (bool). Other info entries are dropped, since Minari needs the same
    info structure at every step. ``failure`` defaults to ``margin < 0`` and ``success`` to ``False``.
    """

    def __call__(
        self,
        env: gym.Env,
        obs: Any,
        info: dict[str, Any],
        action: Any = None,
        rew: Any = None,
        terminated: bool | None = None,
        truncated: bool | None = None,
    ) -> dict[str, Any]:
        return {
            "action": action,
            "observation": obs,
            "reward": rew,
            "terminated": terminated,
            "truncated": truncated,
            "info": safety_info(info),
        }


def safety_info(info: dict[str, Any]) -> dict[str, Any]:
    """``margin``, ``failure`` and ``success`` of an env's ``info``, checked.

    An env that labels failures only (``info["failure"]``, no true distance, as ManiSkill's contacts) records a NaN
    margin: the failure classifier learns one from the labels. An env with neither gets a clear error.
    """
    if "margin" not in info:
        if "failure" not in info:
            raise ValueError(
                f"the environment returned neither info['margin'] nor info['failure'] (its info keys: {sorted(info)}); "
                "datasets record the safety signal of every frame: wrap the env to report one of them"
            )
        return {"margin": np.float32(np.nan), "failure": bool(info["failure"]), "success": bool(info.get("success", False))}
    margin = float(info["margin"])
    if not np.isfinite(margin):
        raise ValueError(f"the environment returned a non-finite info['margin'] = {margin!r}")
    return {
        "margin": np.float32(margin),
        "failure": bool(info.get("failure", margin < 0)),
        "success": bool(info.get("success", False)),
    }


@contextmanager
def _minari_root(root: Path) -> Iterator[None]:
    """Point Minari at ``root`` (it reads ``MINARI_DATASETS_PATH`` when a collector or dataset is created).

    The path is made absolute: Minari joins a relative root onto paths it has already built from it.
    """
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).absolute())
    try:
        yield
    finally:
        if previous is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def _start_or_resume(path: Path, args: dict[str, Any]) -> None:
    """Write ``collection.json`` in a new folder, or check that an existing one was collected with ``args``."""
    if (path / COLLECTION_FILE).exists():
        stored = read_collection_file(path)["collection"]
        # JSON round trip, so that tuples and numpy scalars compare as they were stored
        wanted = _json_round_trip(args)
        differing = [
            f"{field}={stored.get(field)!r} (this call: {wanted.get(field)!r})"
            for field in sorted(set(stored) | set(wanted))
            if stored.get(field) != wanted.get(field)
        ]
        if differing:
            raise ValueError(
                f"{path} was collected with other arguments: {'; '.join(differing)}. "
                "Resume with the stored arguments, or collect into another folder."
            )
        return
    if path.exists() and any(path.iterdir()):
        raise ValueError(
            f"{path} is not empty and holds no {COLLECTION_FILE}: it is not a dataset to resume. Choose a new or empty folder."
        )
    versions = {**package_versions(), "minari": metadata.version("minari")}
    write_json_atomic(path / COLLECTION_FILE, {"format": DATASET_FORMAT, "collection": args, "versions": versions})


def _json_round_trip(data: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(data, default=to_jsonable))


def _chunk_done(path: Path, chunk: int) -> bool:
    return (path / chunk_id(chunk) / "data" / "metadata.json").is_file()


def _check_noise(noise: Any, action_space: spaces.Space) -> float:
    value = check_finite_number("action_noise", noise)
    if isinstance(action_space, spaces.Discrete) and not 0 <= value <= 1:
        raise ValueError(f"action_noise is a probability for Discrete actions: it must be in [0, 1], got {noise!r}")
    if isinstance(action_space, spaces.Box) and value < 0:
        raise ValueError(f"action_noise is a standard deviation for Box actions: it must be >= 0, got {noise!r}")
    if not isinstance(action_space, spaces.Discrete | spaces.Box):
        raise TypeError(f"collection needs a Discrete or Box action space, got {action_space}")
    return value


def _integer(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    return int(value)


def _non_negative_int(name: str, value: Any) -> int:
    if _integer(name, value) < 0:
        raise ValueError(f"{name} must be >= 0 (episode i is reset with seed + i), got {value!r}")
    return int(value)


def _positive_int(name: str, value: Any) -> int:
    if _integer(name, value) < 1:
        raise ValueError(f"{name} must be >= 1, got {value!r}")
    return int(value)
