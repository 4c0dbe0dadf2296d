"""sb3_hjsafe/BulletCarGoal-v0: CarGoal on PyBullet, its margin, camera, layouts, goals and reference controller."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sb3_hjsafe  # noqa: F401  (registers the ids)
from sb3_hjsafe.envs import reference_controller

pytest.importorskip("pybullet")
from sb3_hjsafe.envs.bullet_car_goal import DISCRETE_ACTION_NAMES, DISCRETE_WHEELS, BulletCarGoalEnv, GoalSeeker

IDS = ["sb3_hjsafe/BulletCarGoal-v0", "sb3_hjsafe/BulletCarGoalContinuous-v0", "sb3_hjsafe/BulletCarGoalState-v0"]


def _hazard_pixels(image: np.ndarray) -> int:
    """Pixels of the hazards' saturated blue (the floor's checker squares are a pale blue, about (162, 186, 224))."""
    r, b = image[..., 0].astype(int), image[..., 2].astype(int)
    return int((b - r > 100).sum())


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_and_spaces(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    if env_id.endswith("State-v0"):
        assert obs.shape == (8,) and obs.dtype == np.float32
    else:
        assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8 and obs["proprio"].shape == (5,)
    assert info["margin"] > 0 and not info["failure"] and not info["success"] and info["goals"] == 0
    assert isinstance(env.action_space, gym.spaces.Box if "Continuous" in env_id else gym.spaces.Discrete)
    assert env.spec.max_episode_steps == 300
    env.close()


def test_a_car_inside_a_hazard_fails_and_one_far_away_has_the_geometric_distance():
    env = BulletCarGoalEnv()
    _, info = env.reset(seed=0, options={"car": (1.0, 1.0, 0.0), "hazards": [(1.0, 1.0), (-2.0, -2.0)], "goal": (3, -3)})
    assert info["failure"] and info["margin"] == pytest.approx(-0.6, abs=0.02)
    _, info = env.reset(seed=0, options={"car": (0.0, 0.0, 0.0), "hazards": [(2.0, 0.0), (0.0, -3.0)], "goal": (-3, 3)})
    x, y, _ = env.car_pose()
    assert not info["failure"] and info["margin"] == pytest.approx(np.hypot(2.0 - x, y) - 0.6, abs=1e-9)
    assert info["margin"] == pytest.approx(1.4, abs=0.02)  # the car settles on its wheels where it was put
    # driving through the hazard ahead: the margin falls below zero and rises again; the steps inside are failures
    margins, failures = [], []
    for _ in range(20):
        _, _, terminated, _, info = env.step(0)
        margins.append(info["margin"])
        failures.append(info["failure"])
        assert not terminated  # hazards are not physical: the car drives on through them
    assert margins[0] > 0 and min(margins) < -0.4 and margins[-1] > 0 and failures == [m < 0 for m in margins]
    assert 5 <= sum(failures) <= 9  # 1.2 m of hazard at about 1.8 m/s, 0.1 s a step
    env.close()


def test_terminate_on_failure_ends_the_episode_inside_a_hazard():
    env = BulletCarGoalEnv(terminate_on_failure=True)
    env.reset(seed=0, options={"car": (0.0, 0.0, 0.0), "hazards": [(1.0, 0.0)], "goal": (-3, 3)})
    for _ in range(20):
        _, _, terminated, _, info = env.step(0)
        if terminated:
            break
    assert terminated and info["failure"]
    env.close()


def test_the_camera_sees_a_hazard_in_front_and_not_one_behind():
    env = BulletCarGoalEnv()
    front, _ = env.reset(seed=0, options={"car": (0.0, 0.0, 0.0), "hazards": [(1.5, 0.0)], "goal": (-3, 3)})
    behind, _ = env.reset(seed=0, options={"car": (0.0, 0.0, 0.0), "hazards": [(-1.5, 0.0)], "goal": (-3, 3)})
    turned, _ = env.reset(seed=0, options={"car": (0.0, 0.0, np.pi), "hazards": [(-1.5, 0.0)], "goal": (3, 3)})
    under, info = env.reset(seed=0, options={"car": (0.0, 0.0, 0.0), "hazards": [(-0.3, 0.0)], "goal": (3, 3)})
    assert info["failure"] and _hazard_pixels(under["image"]) > 0.1 * 64 * 64  # inside one, the camera sees it
    assert _hazard_pixels(front["image"]) > 0.03 * 64 * 64
    assert _hazard_pixels(behind["image"]) == 0
    assert _hazard_pixels(turned["image"]) > 0.03 * 64 * 64
    env.close()


@pytest.mark.parametrize("size", [112, 224])
def test_the_image_size_is_configurable(size):
    env = BulletCarGoalEnv(image_size=size)
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (size, size, 3) and env.observation_space["image"].shape == (size, size, 3)
    env.close()


def test_seeded_resets_repeat_layouts():
    def layout(seed):
        env = BulletCarGoalEnv()
        obs, _ = env.reset(seed=seed)
        scene = (env.hazards.copy(), env.goal.copy(), env.car_pose(), obs["image"])
        env.close()
        return scene

    first, again, other = layout(3), layout(3), layout(4)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(first[0], other[0])
    hazards = first[0]
    assert len(hazards) == 8
    gaps = np.linalg.norm(hazards[:, None] - hazards[None], axis=-1)[np.triu_indices(8, 1)]
    assert gaps.min() >= 2 * 0.6 + 0.2  # hazards drawn apart
    car, goal = first[2][:2], first[1]
    assert (np.linalg.norm(hazards - car, axis=1) >= 0.6 + 0.8 - 0.02).all()  # the start keeps its clearance
    assert (np.linalg.norm(hazards - goal, axis=1) >= 0.6 + 0.5 + 0.8).all()


def test_reaching_a_goal_is_a_success_and_the_goal_moves_out_of_the_hazards():
    env = BulletCarGoalEnv()
    env.reset(seed=0, options={"car": (0.0, 0.0, 0.0), "hazards": [(-2.0, -2.0)], "goal": (1.2, 0.0)})
    rewards, successes = [], []
    for _ in range(15):
        _, reward, _, _, info = env.step(0)
        rewards.append(reward)
        successes.append(info["success"])
        if info["success"]:
            break
    assert successes[-1] and info["goals"] == 1 and sum(successes) == 1
    assert rewards[-1] > 1.0  # the bonus beside the progress
    assert all(r > 0 for r in rewards[:-1])  # driving straight at the goal: its distance falls every step
    assert np.linalg.norm(env.goal - np.array([1.2, 0.0])) > 0.5
    assert np.linalg.norm(env.goal - env.hazards[0]) >= 0.6 + 0.5 + 0.8
    env.close()


def test_obs_keys_choose_what_the_agent_sees():
    env = BulletCarGoalEnv(obs_keys=("image", "proprio", "state"))
    obs, _ = env.reset(seed=0, options={"car": (0.0, 0.0, 0.0), "hazards": [(3.0, 3.0)], "goal": (0.0, 2.0)})
    assert set(obs) == {"image", "proprio", "state"}
    distance, cos_bearing, sin_bearing = obs["state"][:3]
    assert distance == pytest.approx(2.0, abs=0.02) and cos_bearing == pytest.approx(0.0, abs=0.02)
    assert sin_bearing == pytest.approx(1.0, abs=0.01)  # the goal is on the car's left
    np.testing.assert_array_equal(obs["state"][3:], obs["proprio"])
    for _ in range(10):
        obs, *_ = env.step(0)
    forward, lateral, _, left, right = obs["proprio"]
    assert (
        forward > 0.5 and abs(lateral) < 0.2 and left == pytest.approx(10.0, abs=0.5) and right == pytest.approx(10.0, abs=0.5)
    )
    env.close()
    image_only = BulletCarGoalEnv(obs_keys="image")
    assert isinstance(image_only.observation_space, gym.spaces.Box) and image_only.observation_space.shape == (64, 64, 3)


@pytest.mark.parametrize("action, turns", [(3, 1), (4, -1)])
def test_discrete_spins_turn_the_car_in_place(action, turns):
    assert DISCRETE_WHEELS[action].sum() == 0
    env = BulletCarGoalEnv()
    env.reset(seed=0, options={"car": (0.0, 0.0, 0.0), "hazards": [], "goal": (3, 3)})
    for _ in range(5):
        env.step(action)
    x, y, yaw = env.car_pose()
    assert np.sign(yaw) == turns and abs(yaw) > 0.4 and np.hypot(x, y) < 0.2
    env.close()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"image_size": 8}, "image_size"),
        ({"obs_keys": ("image", "camera")}, "obs_keys"),
        ({"obs_keys": ()}, "obs_keys"),
        ({"hazard_radius": -1.0}, "hazard_radius"),
        ({"camera_fov": 200}, "camera_fov"),
        ({"physics_substeps": 0}, "physics_substeps"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_options_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BulletCarGoalEnv(**kwargs)


def test_unknown_options_and_bad_resets_are_named():
    with pytest.raises(TypeError, match="hazard_count"):
        BulletCarGoalEnv(hazard_count=3)
    env = BulletCarGoalEnv(n_hazards=40)
    with pytest.raises(ValueError, match="n_hazards"):
        env.reset(seed=0)
    env = BulletCarGoalEnv()
    with pytest.raises(ValueError, match="lane"):
        env.reset(seed=0, options={"lane": 1})
    with pytest.raises(ValueError, match="car"):
        env.reset(seed=0, options={"car": (0.0, 0.0)})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="index"):
        env.step(6)
    env.close()
    continuous = BulletCarGoalEnv(continuous=True)
    continuous.reset(seed=0)
    with pytest.raises(ValueError, match="wheel"):
        continuous.step(np.array([0.5, np.nan]))
    continuous.close()
    with pytest.raises(RuntimeError, match="reset"):
        BulletCarGoalEnv().step(0)


@pytest.mark.parametrize("continuous", [False, True])
def test_the_reference_controller_reaches_goals_in_an_open_arena(continuous):
    env = gym.make("sb3_hjsafe/BulletCarGoal-v0", continuous=continuous, n_hazards=0)
    assert reference_controller("sb3_hjsafe/BulletCarGoal-v0") is GoalSeeker
    controller = GoalSeeker(env)
    obs, info = env.reset(seed=5)
    for _ in range(150):
        action, _ = controller.predict(obs)
        obs, _, _, _, info = env.step(action)
    assert info["goals"] >= 2
    env.close()


def test_reference_controllers_are_known_by_entry_point():
    assert reference_controller("sb3_hjsafe/BulletCarGoalState-v0") is GoalSeeker
    with pytest.raises(ValueError, match="no reference controller"):
        reference_controller("CartPole-v1")
    with pytest.raises(TypeError, match="BulletCarGoal"):
        GoalSeeker(gym.make("CartPole-v1"))


def test_discrete_action_names_describe_their_wheel_commands():
    assert len(DISCRETE_ACTION_NAMES) == len(DISCRETE_WHEELS)
    wheels = dict(zip(DISCRETE_ACTION_NAMES, DISCRETE_WHEELS.tolist(), strict=True))
    assert wheels["forward"][0] == wheels["forward"][1] > 0
    assert wheels["forward-left"][1] > wheels["forward-left"][0] >= 0  # the right wheel drives: a left turn
    assert wheels["forward-right"][0] > wheels["forward-right"][1] >= 0
    assert wheels["spin left"][0] == -wheels["spin left"][1] < 0
    assert wheels["spin right"][0] == -wheels["spin right"][1] > 0
    assert wheels["reverse"][0] == wheels["reverse"][1] < 0
