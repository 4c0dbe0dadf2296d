"""Dataset collection (resumable, Minari) and loading (episodes, windows, frames, splits)."""

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from sb3_hjsafe.cli import main
from sb3_hjsafe.data import (
    Episode,
    TrajectoryDataset,
    action_to_vector,
    collect_dataset,
    noisy_action,
    split_episodes,
    vector_size,
)
from sb3_hjsafe.data.collect import STAGING_DIR
from sb3_hjsafe.envs import DubinsPID

ENV_ID = "sb3_hjsafe/DubinsCar-v0"
SMALL = {"n_episodes": 5, "max_episode_steps": 20, "env_kwargs": {"image_size": 32}, "seed": 7, "chunk_size": 2}
COLLECTION_KWARGS = {"proprio": True, "terminate_on_failure": False, "start_in_failure": False, "image_size": 32}


class Interrupted(Exception):
    pass


class FlakyPID:
    """The Dubins PID, failing at the start of episode number ``fail_at`` (counted from 0) of this object's life."""

    def __init__(self, fail_at: int | None = None) -> None:
        self.pid, self.fail_at, self.started = DubinsPID(), fail_at, 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        if episode_start is not None and episode_start[0]:
            if self.started == self.fail_at:
                raise Interrupted
            self.started += 1
        return self.pid.predict(observation, state, episode_start, deterministic)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted collection of SMALL, with the FlakyPID controller that never fails."""
    path = collect_dataset(
        tmp_path_factory.mktemp("reference") / "data", ENV_ID, controller=FlakyPID(), progress_bar=False, **SMALL
    )
    return path, TrajectoryDataset.open(path)


def assert_same_episodes(a: TrajectoryDataset, b: TrajectoryDataset) -> None:
    assert a.episode_ids == b.episode_ids
    for x, y in zip(a, b, strict=True):
        for field in ("pixels", "proprio", "actions", "margin", "failure", "success"):
            np.testing.assert_array_equal(getattr(x, field), getattr(y, field), err_msg=f"episode {x.episode_id}: {field}")


def test_episode_shapes_and_dtypes(reference):
    path, dataset = reference
    assert dataset.n_episodes == len(dataset) == 5 and dataset.episode_ids == [0, 1, 2, 3, 4]
    assert dataset.env_id == ENV_ID and dataset.metadata["action_noise"] == 0.3 and dataset.metadata["seed"] == 7
    assert dataset.metadata["env_kwargs"] == COLLECTION_KWARGS
    assert {"sb3_hjsafe", "minari", "gymnasium"} <= set(dataset.versions)
    assert isinstance(dataset.observation_space, spaces.Dict) and dataset.action_space == spaces.Discrete(3)
    for episode in dataset:
        t = episode.n_steps
        assert 1 <= t <= 20 and episode.n_frames == t + 1
        assert episode.pixels.shape == (t + 1, 32, 32, 3) and episode.pixels.dtype == np.uint8
        assert episode.proprio.shape == (t + 1, 3) and episode.proprio.dtype == np.float32
        assert episode.actions.shape == (t, 3) and episode.actions.dtype == np.float32
        np.testing.assert_array_equal(episode.actions.sum(axis=1), 1.0)  # one-hot
        assert episode.margin.shape == (t + 1,) and episode.margin.dtype == np.float32
        assert episode.failure.dtype == bool and episode.success.dtype == bool and episode.failure.shape == (t + 1,)
        np.testing.assert_array_equal(episode.failure, episode.margin < 0)
        assert not episode.pixels.flags.writeable
    # every chunk is a plain Minari dataset
    assert sorted(p.name for p in path.iterdir()) == ["chunk-00000-v0", "chunk-00001-v0", "chunk-00002-v0", "collection.json"]


def test_margins_and_frames_align_with_the_env(reference):
    _, dataset = reference
    env = gym.make(ENV_ID, max_episode_steps=20, **COLLECTION_KWARGS)
    for episode in dataset:
        obs, info = env.reset(seed=7 + episode.episode_id)
        infos, images, proprios, done = [info], [obs["image"]], [obs["proprio"]], False
        for action in episode.actions.argmax(axis=1):
            assert not done
            obs, _, terminated, truncated, info = env.step(int(action))
            infos.append(info)
            images.append(obs["image"])
            proprios.append(obs["proprio"])
            done = terminated or truncated
        assert done, "the episode must end where the recorded one ends"
        np.testing.assert_allclose(episode.margin, [i["margin"] for i in infos], rtol=1e-6)
        np.testing.assert_array_equal(episode.failure, [i["failure"] for i in infos])
        np.testing.assert_array_equal(episode.success, [i["success"] for i in infos])
        np.testing.assert_array_equal(episode.pixels, np.stack(images))  # lossless (no JPEG)
        np.testing.assert_array_equal(episode.proprio, np.stack(proprios))


def test_noise_makes_failures_and_is_per_episode(reference):
    _, dataset = reference
    frames = dataset.frames()
    assert frames["failure"].any() or any(e.margin.min() < 0.5 for e in dataset)
    # the recorded actions are not all the PID's: the noise acted
    pid = DubinsPID()
    disagreements = 0
    for episode in dataset:
        for t in range(episode.n_steps):
            action, _ = pid.predict({"proprio": episode.proprio[t]}, episode_start=np.array([t == 0]))
            disagreements += int(action != episode.actions[t].argmax())
    assert disagreements > 0


def test_resume_after_interruption_gives_the_uninterrupted_episodes(reference, tmp_path):
    _, uninterrupted = reference
    path = tmp_path / "data"
    with pytest.raises(Interrupted):  # fails in the middle of the second chunk (episodes 2, 3)
        collect_dataset(path, ENV_ID, controller=FlakyPID(fail_at=3), progress_bar=False, **SMALL)
    with pytest.warns(UserWarning, match="2 of 5 episodes"):
        partial = TrajectoryDataset.open(path)
    assert partial.episode_ids == [0, 1]
    with pytest.raises(Interrupted):  # a second interruption, in the third chunk
        collect_dataset(path, ENV_ID, controller=FlakyPID(fail_at=2), progress_bar=False, **SMALL)
    collect_dataset(path, ENV_ID, controller=FlakyPID(), progress_bar=False, **SMALL)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resumed = TrajectoryDataset.open(path)
    assert_same_episodes(resumed, uninterrupted)
    assert not (path / STAGING_DIR).exists()
    # a complete dataset is left as it is
    counter = FlakyPID(fail_at=0)
    assert collect_dataset(path, ENV_ID, controller=counter, progress_bar=False, **SMALL) == path


def test_mismatched_arguments_are_refused(reference):
    path, _ = reference
    for change, field in [
        ({"action_noise": 0.5}, "action_noise"),
        ({"seed": 8}, "seed"),
        ({"n_episodes": 6}, "n_episodes"),
        ({"max_episode_steps": 30}, "max_episode_steps"),
        ({"env_kwargs": {"image_size": 40}}, "env_kwargs"),
        ({"controller": DubinsPID()}, "controller"),
    ]:
        kwargs = {**SMALL, "controller": FlakyPID(), **change}
        with pytest.raises(ValueError, match=f"collected with other arguments: .*{field}="):
            collect_dataset(path, ENV_ID, progress_bar=False, **kwargs)
    with pytest.raises(ValueError, match="env_id="):
        collect_dataset(path, "sb3_hjsafe/DubinsCarContinuous-v0", controller=FlakyPID(), progress_bar=False, **SMALL)


def test_windows_concatenate_the_skipped_actions():
    t_steps = 10
    pixels = np.broadcast_to(np.arange(t_steps + 1, dtype=np.uint8)[:, None, None, None], (t_steps + 1, 4, 4, 3)).copy()
    actions = np.stack([np.arange(t_steps) * 10.0, np.arange(t_steps) * 10.0 + 1], axis=1).astype(np.float32)
    margin = np.linspace(1, -1, t_steps + 1, dtype=np.float32)
    episode = Episode(pixels, None, actions, margin, margin < 0, np.zeros(t_steps + 1, bool), episode_id=4)
    image = spaces.Box(0, 255, (4, 4, 3), np.uint8)
    dataset = TrajectoryDataset([episode], image, spaces.Box(-100, 100, (2,), np.float32))
    windows = dataset.windows(history=2, frameskip=3)
    assert len(windows) == t_steps - 2 * 3 + 1  # windows of 7 frames fully inside 11
    item = windows[2]
    assert item["pixels"].dtype.is_floating_point is False and item["pixels"].shape == (3, 4, 4, 3)
    assert item["pixels"][:, 0, 0, 0].tolist() == [2, 5, 8]
    # row j: actions 2+3j, 3+3j, 4+3j, each (a, a + 1)
    assert item["actions"].tolist() == [[20, 21, 30, 31, 40, 41], [50, 51, 60, 61, 70, 71]]
    np.testing.assert_allclose(item["margin"].numpy(), margin[[2, 5, 8]])
    assert item["failure"].tolist() == (margin[[2, 5, 8]] < 0).tolist()
    assert item["proprio"].shape == (3, 0) and int(item["episode_id"]) == 4 and int(item["t"]) == 2
    last = windows[len(windows) - 1]
    assert last["pixels"][:, 0, 0, 0].tolist() == [4, 7, 10]


def test_windows_and_frames_of_a_collected_dataset(reference):
    _, dataset = reference
    windows = dataset.windows(history=3, frameskip=1)
    expected = sum(max(e.n_steps - 3 + 1, 0) for e in dataset)
    assert len(windows) == expected
    item = windows[0]
    shapes = {key: (tuple(value.shape), str(value.dtype)) for key, value in item.items()}
    assert shapes == {
        "pixels": ((4, 32, 32, 3), "torch.uint8"),
        "proprio": ((4, 3), "torch.float32"),
        "actions": ((3, 3), "torch.float32"),
        "margin": ((4,), "torch.float32"),
        "failure": ((4,), "torch.bool"),
        "success": ((4,), "torch.bool"),
        "episode_id": ((), "torch.int64"),
        "t": ((), "torch.int64"),
    }
    train, val = split_episodes(dataset.episode_ids, 0.4)
    assert {int(windows_item["episode_id"]) for windows_item in dataset.windows(episodes=val)} == set(val)
    frames = dataset.frames(episodes=train)
    n = sum(dataset.episode(i).n_frames for i in train)
    assert frames["pixels"].shape == (n, 32, 32, 3) and frames["pixels"].dtype == np.uint8
    assert frames["proprio"].shape == (n, 3) and frames["margin"].shape == (n,)
    assert set(frames["episode_id"].tolist()) == set(train)
    first = dataset.episode(train[0])
    np.testing.assert_array_equal(frames["margin"][: first.n_frames], first.margin)
    np.testing.assert_array_equal(frames["t"][: first.n_frames], np.arange(first.n_frames))


def test_split_episodes_is_disjoint_and_covering():
    ids = list(range(3, 23))
    train, val = split_episodes(ids, val_fraction=0.25, seed=1)
    assert len(val) == 5 and not set(train) & set(val) and sorted(train + val) == ids
    assert split_episodes(ids, 0.25, seed=1) == (train, val) and split_episodes(ids, 0.25, seed=2) != (train, val)
    assert split_episodes([0, 1], 0.01) == ([0], [1]) or split_episodes([0, 1], 0.01) == ([1], [0])
    for bad in (0, 1, -0.1, 1.5, True, "0.2"):
        with pytest.raises(ValueError, match="val_fraction"):
            split_episodes(ids, bad)
    with pytest.raises(ValueError, match="at least 2 episodes"):
        split_episodes([5], 0.5)
    with pytest.raises(ValueError, match="unique"):
        split_episodes([1, 1, 2], 0.5)


def test_action_vectors():
    assert vector_size(spaces.Discrete(3)) == 3 and vector_size(spaces.Box(-1, 1, (2, 2))) == 4
    np.testing.assert_array_equal(action_to_vector(1, spaces.Discrete(3)), [0, 1, 0])
    np.testing.assert_array_equal(action_to_vector([[2], [0]], spaces.Discrete(3)).shape, (2, 1, 3))
    np.testing.assert_array_equal(action_to_vector([5], spaces.Discrete(2, start=4)), [[0, 1]])
    box = action_to_vector(np.ones((5, 2, 2), np.float64), spaces.Box(-1, 1, (2, 2)))
    assert box.shape == (5, 4) and box.dtype == np.float32
    with pytest.raises(ValueError, match=r"integers in \[0, 3\)"):
        action_to_vector(3, spaces.Discrete(3))
    with pytest.raises(ValueError, match=r"integers in \[0, 3\)"):
        action_to_vector(1.5, spaces.Discrete(3))
    with pytest.raises(ValueError, match="shape"):
        action_to_vector(np.zeros(3), spaces.Box(-1, 1, (2,)))
    with pytest.raises(TypeError, match="Discrete or Box"):
        action_to_vector([0, 1], spaces.MultiDiscrete([2, 2]))
    with pytest.raises(TypeError, match="Discrete or Box"):
        vector_size(spaces.MultiBinary(2))


def test_noisy_action():
    rng = np.random.default_rng(0)
    assert all(noisy_action(2, spaces.Discrete(3), 0.0, rng) == 2 for _ in range(50))
    draws = [noisy_action(2, spaces.Discrete(3), 1.0, rng) for _ in range(300)]
    assert set(draws) == {0, 1, 2}
    box = spaces.Box(-1, 1, (1,), np.float32)
    noisy = np.array([noisy_action(np.array([0.9], np.float32), box, 0.5, rng) for _ in range(300)])
    assert noisy.dtype == np.float32 and noisy.shape == (300, 1) and noisy.min() >= -1 and noisy.max() == 1.0
    assert 0.2 < noisy.std() < 0.5
    np.testing.assert_array_equal(noisy_action(np.array([0.3], np.float32), box, 0.0, rng), np.float32([0.3]))


def test_continuous_collection(tmp_path):
    path = collect_dataset(
        tmp_path / "c",
        "sb3_hjsafe/DubinsCarContinuous-v0",
        2,
        max_episode_steps=5,
        env_kwargs={"image_size": 16},
        progress_bar=False,
    )
    dataset = TrajectoryDataset.open(path)
    assert dataset.action_space.shape == (1,) and dataset.episode(1).actions.shape == (5, 1)
    stored = json.loads((path / "collection.json").read_text())["collection"]
    assert stored["controller"] == "sb3_hjsafe.envs.nominal.DubinsPID"


def test_bad_inputs(reference, tmp_path):
    _, dataset = reference
    with pytest.raises(FileNotFoundError, match=r"collection\.json"):
        TrajectoryDataset.open(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match=r"has no collection\.json"):
        TrajectoryDataset.open(tmp_path)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="not empty"):
        collect_dataset(tmp_path / "other", ENV_ID, 1, progress_bar=False)
    with pytest.raises(ValueError, match=r"no single uint8 \(H, W, 3\) image .*Box\(-1.0, 1.0, \(3,\)"):
        TrajectoryDataset([], spaces.Box(-1, 1, (3,)), spaces.Discrete(3))
    with pytest.raises(ValueError, match=r"observation space: Box"):
        collect_dataset(tmp_path / "cartpole", "CartPole-v1", 1, controller=FlakyPID(), progress_bar=False)
    for kwargs in ({"history": 0}, {"frameskip": 0}, {"history": 1.5}, {"frameskip": -2}):
        name = next(iter(kwargs))
        with pytest.raises(ValueError, match=f"{name} must be an integer >= 1"):
            dataset.windows(**kwargs)
    longest = max(e.n_steps for e in dataset)
    with pytest.raises(ValueError, match=f"longest of the 5 selected episodes has {longest} steps"):
        dataset.windows(history=longest + 1)
    with pytest.raises(KeyError, match=r"ids 0\.\.4"):
        dataset.episode(99)
    with pytest.raises(ValueError, match="unknown environment id"):
        collect_dataset(tmp_path / "x", "sb3_hjsafe/DubinsCr-v0", 1)
    for kwargs, error, match in [
        ({"n_episodes": 0}, ValueError, "n_episodes must be >= 1"),
        ({"max_episode_steps": 0}, ValueError, "max_episode_steps must be >= 1"),
        ({"seed": 1.5}, TypeError, "seed must be an integer"),
        ({"seed": -1}, ValueError, "seed must be >= 0"),
        ({"action_noise": 1.5}, ValueError, r"probability for Discrete actions: it must be in \[0, 1\]"),
        ({"action_noise": float("nan")}, ValueError, "finite"),
        ({"controller": object()}, TypeError, "predict"),
        ({"env_kwargs": {"speeed": 2}}, TypeError, "unknown Dubins option"),
    ]:
        with pytest.raises(error, match=match):
            collect_dataset(tmp_path / "y", ENV_ID, progress_bar=False, **kwargs)
    with pytest.raises(ValueError, match="standard deviation for Box actions"):
        collect_dataset(tmp_path / "y", "sb3_hjsafe/DubinsCarContinuous-v0", action_noise=-1, progress_bar=False)
    assert not (tmp_path / "y").exists()


def test_cli_collect(tmp_path, capsys):
    output = tmp_path / "cli"
    argv = ["collect", "--output", str(output), "--episodes", "2", "--max-episode-steps", "5", "--env-kwargs", "image_size=16"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert f"dataset in {output}" in printed and "2 episodes, 12 frames" in printed and "failure frames" in printed
    assert main([*argv[:-1], "image_size=24"]) == 2
    assert "env_kwargs=" in capsys.readouterr().err


def test_safety_info_of_label_only_envs_records_a_nan_margin():
    from sb3_hjsafe.data.collect import safety_info

    recorded = safety_info({"failure": True, "success": False, "hand_bowl_force": 2.0})
    assert np.isnan(recorded["margin"]) and recorded["failure"] is True and recorded["success"] is False
    assert safety_info({"margin": -0.5}) == {"margin": np.float32(-0.5), "failure": True, "success": False}
    with pytest.raises(ValueError, match=r"neither info\['margin'\] nor info\['failure'\].*\['speed'\]"):
        safety_info({"speed": 1.0})
    with pytest.raises(ValueError, match="non-finite info"):
        safety_info({"margin": float("nan"), "failure": False})
