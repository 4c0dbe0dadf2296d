import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env

from sb3_hjsafe.envs import ENV_SPECS, DubinsCarEnv, check_env_id


@pytest.mark.parametrize("env_id", sorted(env_id for env_id in ENV_SPECS if "Dubins" in env_id))
@pytest.mark.parametrize("proprio", [False, True])
def test_check_env_on_every_registered_dubins_env(env_id, proprio):  # HighwayFollow: test_highway_follow.py
    env = gym.make(env_id, proprio=proprio)
    check_env(env.unwrapped)
    gym_check_env(env.unwrapped, skip_render_check=True)


def test_margin_is_signed_distance_to_nearest_hazard():
    env = DubinsCarEnv()
    assert env.margin(0.4, -1.2) == pytest.approx(-0.8)  # hazard centre
    assert env.margin(0.4, -0.4) == pytest.approx(0.0)  # on the rim
    assert env.margin(2.4, -1.2) == pytest.approx(1.2)
    assert env.margin(-0.4, 1.2 + 1.0) == pytest.approx(0.2)  # nearest is the other hazard


def test_dynamics_follow_the_paper():
    env = DubinsCarEnv()
    env.reset(options={"state": (0.0, 0.0, 0.0)})
    env.step(1)  # straight: x += speed * dt
    assert env.state == pytest.approx([0.05, 0.0, 0.0])
    env.step(2)  # full left turn: theta += 1.25 * 0.05
    assert env.state[2] == pytest.approx(0.0625)
    cont = DubinsCarEnv(continuous=True)
    cont.reset(options={"state": (0.0, 0.0, math.pi / 2)})
    cont.step(np.array([-0.5], dtype=np.float32))
    assert cont.state == pytest.approx([0.0, 0.05, math.pi / 2 - 0.5 * 1.25 * 0.05], abs=1e-9)


def test_info_carries_margin_failure_success_with_each_state():
    env = DubinsCarEnv()
    _, info = env.reset(options={"state": (0.4, -0.35, -math.pi / 2)})
    assert info["margin"] == pytest.approx(0.05) and not info["failure"] and not info["success"]
    _, reward, terminated, _, info = env.step(1)
    assert info["margin"] == pytest.approx(0.0, abs=1e-9)
    assert reward == info["margin"]  # reward="margin"
    _, _, terminated, _, info = env.step(1)
    assert info["failure"] and terminated  # terminate_on_failure=True by default


def test_evaluation_mode_keeps_going_through_failures():
    env = DubinsCarEnv(terminate_on_failure=False)
    env.reset(options={"state": (0.4, -0.3, -math.pi / 2)})
    failures = 0
    for _ in range(10):
        _, _, terminated, _, info = env.step(1)
        failures += info["failure"]
        assert not terminated
    assert failures >= 8


def test_goal_and_leaving_the_arena_end_the_episode():
    env = DubinsCarEnv()
    env.reset(options={"state": (2.2 - 0.32, 2.2, 0.0)})
    _, _, terminated, _, info = env.step(1)
    assert terminated and info["success"]
    env.reset(options={"state": (2.99, 0.0, 0.0)})
    _, _, terminated, _, info = env.step(1)
    assert terminated and not info["success"] and not info["failure"]


def test_goal_reward_rewards_progress():
    env = DubinsCarEnv(reward="goal")
    env.reset(options={"state": (0.0, 2.2, 0.0)})
    _, reward, *_ = env.step(1)
    assert reward == pytest.approx(0.05)


@pytest.mark.parametrize("size", [64, 128, 224])
def test_render_state_sizes_and_heading_is_visible(size):
    env = DubinsCarEnv(image_size=size)
    east, north = env.render_state(-1.0, 0.0, 0.0), env.render_state(-1.0, 0.0, math.pi / 2)
    assert east.shape == (size, size, 3) and east.dtype == np.uint8
    assert np.abs(east.astype(int) - north).sum() > 0
    np.testing.assert_array_equal(east, env.render_state(-1.0, 0.0, 0.0))


def test_render_state_draws_the_car_where_it_is():
    env = DubinsCarEnv()
    image = env.render_state(-2.0, -2.0, 0.0)
    blue = (image[..., 2] > 150) & (image[..., 0] < 100)
    rows, cols = np.nonzero(blue)
    # x = -2 -> column (1/6) * 64 = 10.7; y = -2 -> row (5/6) * 64 = 53.3
    assert abs(cols.mean() - 10.7) < 1.5 and abs(rows.mean() - 53.3) < 1.5


def test_observation_matches_render_and_proprio():
    env = DubinsCarEnv(proprio=True, render_mode="rgb_array")
    obs, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs["image"], env.render())
    np.testing.assert_allclose(obs["proprio"], env.state, rtol=1e-6)


def test_resets_are_reproducible_and_start_safe():
    env = DubinsCarEnv()
    first = [env.reset(seed=s)[1]["state"] for s in range(20)]
    again = [env.reset(seed=s)[1]["state"] for s in range(20)]
    np.testing.assert_array_equal(first, again)
    assert all(env.margin(x, y) > 0 for x, y, _ in first)


def test_bad_configuration_and_actions_are_refused():
    with pytest.raises(TypeError, match="unknown Dubins option"):
        DubinsCarEnv(imagesize=64)
    with pytest.raises(ValueError, match="image_size"):
        DubinsCarEnv(image_size=8)
    with pytest.raises(ValueError, match="reward"):
        DubinsCarEnv(reward="distance")
    env = DubinsCarEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be one of"):
        env.step(3)
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"state": (0.0, float("nan"), 0.0)})


def test_unknown_env_id_gets_a_suggestion():
    with pytest.raises(ValueError, match="Did you mean 'sb3_hjsafe/DubinsCar-v0'"):
        check_env_id("sb3_hjsafe/DubinsCr-v0")


def test_start_options_take_their_earlier_names_with_a_warning():
    with pytest.warns(FutureWarning, match="'init_box' is now 'start_box'"):
        env = gym.make("sb3_hjsafe/DubinsCar-v0", init_box=1.0, init_in_failure=True, init_clearance=0.1).unwrapped
    assert (env.config.start_box, env.config.start_in_failure, env.config.start_clearance) == (1.0, True, 0.1)
    renamed = [env.reset(seed=s)[1]["state"] for s in range(5)]
    current = DubinsCarEnv(start_box=1.0, start_in_failure=True, start_clearance=0.1)
    np.testing.assert_array_equal(renamed, [current.reset(seed=s)[1]["state"] for s in range(5)])
    with pytest.raises(TypeError, match="'init_box' and 'start_box' name one option"):
        DubinsCarEnv(init_box=1.0, start_box=2.0)
