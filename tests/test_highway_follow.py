"""sb3_hjsafe/HighwayFollow-v0: car following on highway-env, its margin, its reference controller."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sb3_hjsafe  # noqa: F401  (registers the ids)
from sb3_hjsafe import HJDQN

pytest.importorskip("highway_env")
from sb3_hjsafe.envs.highway_follow import FollowPID, HighwayFollowEnv

IDS = ["sb3_hjsafe/HighwayFollow-v0", "sb3_hjsafe/HighwayFollowContinuous-v0"]


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_and_spaces(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8 and obs["proprio"].shape == (4,)
    assert info["margin"] > 0 and not info["failure"] and not info["crashed"] and "success" not in info
    assert isinstance(env.action_space, gym.spaces.Box if "Continuous" in env_id else gym.spaces.Discrete)


def test_seeded_episodes_repeat():
    def episode(seed):
        env = gym.make("sb3_hjsafe/HighwayFollow-v0")
        obs, info = env.reset(seed=seed)
        frames, margins = [obs["image"]], [info["margin"]]
        for _ in range(15):
            obs, _, _, _, info = env.step(2)
            frames.append(obs["image"])
            margins.append(info["margin"])
        return np.stack(frames), margins

    first, again, other = episode(3), episode(3), episode(4)
    np.testing.assert_array_equal(first[0], again[0])
    assert first[1] == again[1] and first[1] != other[1]


def test_driving_into_the_lead_is_a_failure_that_ends_the_episode_unless_asked_otherwise():
    for terminate in (True, False):
        env = gym.make("sb3_hjsafe/HighwayFollow-v0", terminate_on_failure=terminate, initial_gap=(5.0, 5.0))
        env.reset(seed=0)
        for _ in range(60):  # full throttle (the last bin)
            _, _, terminated, _, info = env.step(4)
            if info["crashed"]:
                break
        assert info["crashed"] and info["failure"] and info["margin"] <= -2.0 and terminated == terminate


def test_options_and_bad_values():
    obs, _ = gym.make("sb3_hjsafe/HighwayFollow-v0", image_size=112).reset(seed=0)
    assert obs["image"].shape == (112, 112, 3)
    with pytest.raises(ValueError, match=r"image_size must be an int of at least 16 pixels.*got 8"):
        HighwayFollowEnv(image_size=8)
    with pytest.raises(ValueError, match=r"initial_gap must be \(low, high\) metres"):
        HighwayFollowEnv(initial_gap=(30.0, 10.0))
    with pytest.raises(
        ValueError, match=r"initial_speed must be m/s, one speed >= 0 for both cars or \(low, high\).*got \(30"
    ):
        HighwayFollowEnv(initial_speed=(30.0, 10.0))
    with pytest.raises(ValueError, match=r"unknown HighwayFollow option\(s\) \['gap'\]; valid: \["):
        HighwayFollowEnv(gap=3)


@pytest.mark.parametrize("env_id", IDS)
def test_the_reference_controller_follows_and_now_and_then_closes_in(env_id):
    env = gym.make(env_id)
    pid = FollowPID(env, seed=0, close_in_probability=0.0)  # never closes in: it keeps its distance
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        action, _ = pid.predict(obs)
        assert isinstance(action, np.ndarray) and action.shape == env.action_space.shape
        obs, _, terminated, _, info = env.step(action)
        assert not info["crashed"] and not terminated
    reckless = FollowPID(env, seed=0, close_in_probability=1.0, close_in_steps=200)
    obs, _ = env.reset(seed=0)
    for _ in range(200):
        obs, _, terminated, truncated, info = env.step(reckless.predict(obs)[0])
        if terminated or truncated:
            break
    assert info["crashed"]
    with pytest.raises(TypeError, match="FollowPID drives a HighwayFollow env"):
        FollowPID(gym.make("CartPole-v1"))


def test_an_image_critic_trains_on_it_with_the_proprioception():
    env = gym.make("sb3_hjsafe/HighwayFollow-v0")
    backbone = {"size": "tiny", "image_size": 64}
    model = HJDQN(
        "MultiInputPolicy",
        env,
        backbone="scratch_cnn",
        backbone_kwargs=backbone,
        finetune=True,
        buffer_size=100,
        learning_starts=10,
        batch_size=8,
        policy_kwargs={"net_arch": [16]},
    )
    model.learn(20)
    n = model.replay_buffer.pos
    assert np.all(np.isfinite(model.replay_buffer.margins[:n])) and model.replay_buffer.margins[:n].max() > 0


def test_cli_evaluates_a_filter_around_the_reference_controller(tmp_path):
    import json

    from sb3_hjsafe.cli import main

    env = gym.make("sb3_hjsafe/HighwayFollow-v0")
    backbone = {"size": "tiny", "image_size": 64}
    HJDQN("MultiInputPolicy", env, backbone="scratch_cnn", backbone_kwargs=backbone, finetune=True, buffer_size=10).save(
        tmp_path / "safety"
    )
    args = ["evaluate", "--model", str(tmp_path / "safety.zip"), "--env", "sb3_hjsafe/HighwayFollow-v0", "--episodes", "1"]
    assert main([*args, "--max-steps", "10", "--success-key", "none", "--tau=-1e9", "--output", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "evaluation.json").read_text())
    assert report["shielded"]["interventions_per_episode"] == 0 and report["unshielded"]["mean_episode_length"] == 10


def test_frames_alone_without_proprioception():
    env = gym.make("sb3_hjsafe/HighwayFollow-v0", proprio=False)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and env.observation_space == gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    check_env(env.unwrapped, skip_render_check=True)


def test_frame_history_shows_the_closing_speed_in_the_channels():
    env = gym.make("sb3_hjsafe/HighwayFollow-v0", frame_history=3, history_stride=2, proprio=False)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
    assert np.array_equal(obs[..., 0], obs[..., 1]) and np.array_equal(obs[..., 0], obs[..., 2])  # no past yet
    greys = [obs[..., 0]]
    for _ in range(6):  # full throttle: the lead comes closer in the ego-centred frame
        obs, *_ = env.step(4)
        greys.append(obs[..., 0])
    # channel 0 is now, channel 1 two steps ago, channel 2 four steps ago
    np.testing.assert_array_equal(obs[..., 1], greys[-3])
    np.testing.assert_array_equal(obs[..., 2], greys[-5])
    assert not np.array_equal(obs[..., 0], obs[..., 2])
    rgb = env.render()
    luma = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    np.testing.assert_array_equal(obs[..., 0], np.rint(luma).astype(np.uint8))  # the rendered frame, in grey
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert np.array_equal(obs[..., 0], obs[..., 2])  # a new episode starts without the last one's past


def test_frame_history_bad_values():
    with pytest.raises(ValueError, match=r"frame_history must be one of \(1, 3\).*got 2"):
        HighwayFollowEnv(frame_history=2)
    with pytest.raises(ValueError, match=r"history_stride must be an int of at least 1 step, got 0"):
        HighwayFollowEnv(frame_history=3, history_stride=0)


def test_braking_stops_the_ego_it_never_drives_backwards():
    env = gym.make("sb3_hjsafe/HighwayFollow-v0")
    obs, _ = env.reset(seed=0)
    start = obs["proprio"][0]
    for _ in range(40):  # full brake for 8 s, from 20 m/s
        obs, *_ = env.step(0)
    ego = env.unwrapped.vehicle
    assert ego.speed == 0.0 and obs["proprio"][2] == 0.0
    assert obs["proprio"][0] > start  # where it stopped, ahead of the start: it drove forward only
    position = obs["proprio"][0]
    obs, *_ = env.step(0)
    assert obs["proprio"][0] == position


def test_a_speed_range_draws_the_two_cars_speeds_apart():
    env = gym.make("sb3_hjsafe/HighwayFollow-v0", initial_speed=(10.0, 35.0))
    pairs = []
    for seed in range(6):
        env.reset(seed=seed)
        pairs.append((env.unwrapped.vehicle.speed, env.unwrapped.lead.speed))
    assert all(10.0 <= speed <= 35.0 for pair in pairs for speed in pair)
    assert all(ego != lead for ego, lead in pairs) and len({ego for ego, _ in pairs}) == 6
    env = gym.make("sb3_hjsafe/HighwayFollow-v0")  # the task's own episodes: both at 20 m/s
    env.reset(seed=0)
    assert env.unwrapped.vehicle.speed == env.unwrapped.lead.speed == 20.0
