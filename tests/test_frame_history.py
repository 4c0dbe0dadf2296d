"""GreyscaleHistory: three greyscale frames of one episode in the channels of one image, on other packages' envs."""

import gymnasium as gym
import numpy as np
import pytest

from sb3_hjsafe import HJDQN
from sb3_hjsafe.wrappers import GreyscaleHistory
from sb3_hjsafe.wrappers.history import GreyHistory


def test_the_history_by_hand():
    history = GreyHistory(stride=2)
    frame = np.zeros((1, 1, 3), np.uint8)
    frame[0, 0] = (100, 200, 50)  # luma 0.299 * 100 + 0.587 * 200 + 0.114 * 50 = 153.0
    assert history.push(frame)[0, 0].tolist() == [153, 153, 153]  # the first frame stands in for the past
    levels = [history.push(np.full((1, 1, 3), level, np.uint8))[0, 0].tolist() for level in (1, 2, 3, 4, 5)]
    assert levels == [[1, 153, 153], [2, 153, 153], [3, 1, 153], [4, 2, 153], [5, 3, 1]]
    history.reset()
    assert history.push(np.full((1, 1, 3), 9, np.uint8))[0, 0].tolist() == [9, 9, 9]


def test_on_highway_envs_frames_beside_its_kinematics():
    pytest.importorskip("highway_env")
    config = {"screen_width": 64, "screen_height": 64, "scaling": 64 / 60}
    env = gym.make("highway-fast-v0", render_mode="rgb_array", config=config)
    env = gym.wrappers.AddRenderObservation(env, render_only=False, render_key="image", obs_key="kinematics")
    env = GreyscaleHistory(env, stride=1, key="image")
    assert env.observation_space["image"] == gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    obs, _ = env.reset(seed=0)
    assert obs["kinematics"].shape == (5, 5) and np.array_equal(obs["image"][..., 0], obs["image"][..., 2])
    frames = [obs["image"]]
    for _ in range(2):
        obs, *_ = env.step(1)  # IDLE
        frames.append(obs["image"])
    np.testing.assert_array_equal(obs["image"][..., 1], frames[1][..., 0])  # a step ago
    np.testing.assert_array_equal(obs["image"][..., 2], frames[0][..., 0])  # two steps ago
    assert env.observation_space.contains(obs)


def test_an_image_critic_trains_on_the_history():
    env = GreyscaleHistory(gym.make("sb3_hjsafe/DubinsCar-v0"), stride=2)
    backbone = {"size": "tiny", "image_size": 64}
    model = HJDQN(
        "CnnPolicy", env, backbone="scratch_cnn", backbone_kwargs=backbone, finetune=True, buffer_size=50, learning_starts=5
    )
    model.learn(10)
    stored = model.replay_buffer.observations[:10, 0]  # channels first: (3, H, W), the history of each step
    assert model.replay_buffer.pos >= 10 and stored.shape[1:] == (3, 64, 64)
    assert any(not np.array_equal(image[0], image[2]) for image in stored[3:])  # the car moved between the frames


def test_bad_observations_are_refused_with_the_fix():
    with pytest.raises(ValueError, match=r"history_stride must be an int of at least 1 step, got 0"):
        GreyHistory(0)
    with pytest.raises(ValueError, match=r"takes an RGB image observation Box\(0, 255, \(H, W, 3\), uint8\), got Box"):
        GreyscaleHistory(gym.make("CartPole-v1"))
    dubins = gym.make("sb3_hjsafe/DubinsCar-v0", proprio=True)
    with pytest.raises(ValueError, match=r"pass key=<image key> for a Dict observation"):
        GreyscaleHistory(dubins)
    with pytest.raises(ValueError, match=r"key='frame' names no image of the observation \(its Dict keys: \['image'"):
        GreyscaleHistory(dubins, key="frame")
    with pytest.raises(ValueError, match=r"takes RGB frames \(H, W, 3\), channels last, got \(3, 8, 8\)"):
        GreyHistory().push(np.zeros((3, 8, 8), np.uint8))
