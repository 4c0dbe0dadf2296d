"""HighwayMargin: info["margin"] and info["failure"] for highway-env's own environments."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sb3_hjsafe import HJDQN
from sb3_hjsafe.eval.closed_loop import compare_with_and_without_shield, run_episodes
from sb3_hjsafe.wrappers.highway import HighwayMargin

highway_env = pytest.importorskip("highway_env")
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

gym.register_envs(highway_env)


def with_lead(env, ahead, lead_speed=None):
    """The ego alone on its lane with one vehicle placed ``ahead`` metres in front (centre to centre)."""
    unwrapped = env.unwrapped
    ego = unwrapped.vehicle
    lane = unwrapped.road.network.get_lane(ego.lane_index)
    s, _ = lane.local_coordinates(ego.position)
    lead = Vehicle(unwrapped.road, lane.position(s + ahead, 0), lane.heading_at(s + ahead), ego.speed)
    lead.speed = ego.speed if lead_speed is None else lead_speed
    unwrapped.road.vehicles = [ego, lead]
    return ego, lead


def test_margins_of_hand_placed_vehicles():
    env = HighwayMargin(gym.make("highway-v0"))
    env.reset(seed=0)
    ego, lead = with_lead(env, 30.0)
    assert env.margin() == pytest.approx(30.0 - 5.0 - 2.0)  # bumper gap 25 m, equal speeds: min_gap only
    lead.speed = ego.speed - 10.0
    assert env.margin() == pytest.approx(25.0 - 2.0 - 10.0)  # closing at 10 m/s: 1 s of headway more
    with_lead(env, 5.0)  # bumpers touch
    assert env.margin() == pytest.approx(-2.0) and env.margin() < 0
    env.unwrapped.road.vehicles = [env.unwrapped.vehicle]
    assert env.margin() == pytest.approx(100.0 - 2.0)  # nobody ahead: the horizon
    env.unwrapped.vehicle.crashed = True
    assert env.margin() == pytest.approx(-2.0)


@pytest.mark.parametrize("env_id", ["highway-fast-v0", "merge-v0", "roundabout-v0", "intersection-v0"])
def test_every_scenario_reports_margin_and_failure(env_id):
    env = HighwayMargin(gym.make(env_id))
    check_env(env, skip_render_check=True)
    _, info = env.reset(seed=1)
    assert np.isfinite(info["margin"]) and info["failure"] == (info["margin"] < 0) and "crashed" in info
    for _ in range(5):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert np.isfinite(info["margin"]) and info["failure"] == (info["margin"] < 0)
        if terminated or truncated:
            break


def test_seeded_episodes_repeat_and_bad_settings_are_named():
    def margins(seed):
        env = HighwayMargin(gym.make("highway-fast-v0"))
        _, info = env.reset(seed=seed)
        values = [info["margin"]]
        for _ in range(5):
            values.append(env.step(1)[4]["margin"])
        return values

    assert margins(3) == margins(3)
    with pytest.raises(ValueError, match="min_gap must be a non-negative number"):
        HighwayMargin(gym.make("highway-fast-v0"), min_gap=-1)
    with pytest.raises(ValueError, match=r"horizon must be larger than min_gap=2\.0, got 1\.0"):
        HighwayMargin(gym.make("highway-fast-v0"), horizon=1.0)
    with pytest.raises(TypeError, match=r"needs a highway-env environment .* got CartPoleEnv"):
        HighwayMargin(gym.make("CartPole-v1"))


@pytest.mark.parametrize("observation", ["Kinematics", "GrayscaleObservation"])
def test_an_hj_model_trains_on_the_margin_with_each_observation_type(observation):
    config = {"observation": {"type": observation}}
    if observation == "GrayscaleObservation":
        config["observation"].update(observation_shape=(64, 64), stack_size=1, weights=[0.2989, 0.5870, 0.1140])
    env = HighwayMargin(gym.make("highway-fast-v0", config=config))
    policy = "MlpPolicy" if observation == "Kinematics" else "CnnPolicy"
    kwargs = (
        {"policy_kwargs": {"net_arch": [16]}}
        if observation == "Kinematics"
        else {
            "backbone": "scratch_cnn",
            "backbone_kwargs": {"size": "tiny", "image_size": 64},
            "finetune": True,
        }
    )
    model = HJDQN(policy, env, buffer_size=100, learning_starts=10, batch_size=8, **kwargs)
    model.learn(20)
    n = model.replay_buffer.pos
    assert n >= 20 and np.all(np.isfinite(model.replay_buffer.margins[:n]))
    episodes = run_episodes(env, model, n_episodes=1, max_steps=10, success_key=None, progress_bar=False)
    assert episodes[0].success is None and episodes[0].steps >= 1


def test_a_kinematics_dqn_trained_on_highway_is_shielded_by_an_image_critic():
    from stable_baselines3 import DQN

    from sb3_hjsafe import ShieldedPolicy

    def frames(render_only):  # highway-env's own RGB frames (150 x 600), beside its kinematics or alone
        env = HighwayMargin(gym.make("highway-fast-v0", render_mode="rgb_array"))
        return gym.wrappers.AddRenderObservation(env, render_only=render_only, render_key="image", obs_key="kinematics")

    dqn = DQN("MlpPolicy", HighwayMargin(gym.make("highway-fast-v0")), buffer_size=100, learning_starts=10)
    dqn.learn(20)  # the agent someone trained, on kinematics, knowing nothing of this package
    backbone = {"size": "tiny", "image_size": 64}
    critic = HJDQN("CnnPolicy", frames(True), backbone="scratch_cnn", backbone_kwargs=backbone, finetune=True, buffer_size=50)
    critic.learn(12)  # 150 x 600 frames, letterboxed to a square, then resized
    env = frames(False)
    agent = ShieldedPolicy(dqn, critic, tau=1e9, nominal_keys="kinematics", critic_keys="image")  # always switches
    obs, _ = env.reset(seed=0)
    action, _ = agent.predict(obs, deterministic=True)
    assert agent.last_info["intervened"] and int(action) == int(critic.safe_action(obs["image"][None])[0])
    assert agent.last_info["nominal_action"] == dqn.predict(obs["kinematics"], deterministic=True)[0]
    episodes = run_episodes(env, agent, n_episodes=1, max_steps=5, success_key=None, progress_bar=False)
    assert episodes[0].interventions == episodes[0].steps
    # the evaluation gives the agent alone its own key too, so the two rows compare the same agent
    keys = {"nominal_keys": "kinematics", "critic_keys": "image", "failure_key": "crashed", "success_key": None}
    report = compare_with_and_without_shield(
        lambda: frames(False), lambda env: dqn, critic, tau=1e9, n_episodes=1, max_steps=3, progress_bar=False, **keys
    )
    assert report["unshielded"]["interventions_per_episode"] == 0
    assert report["shielded"]["interventions_per_episode"] == report["shielded"]["mean_episode_length"]
    with pytest.raises(TypeError, match=r"the nominal policy reads the keys \['kinematics'\] of Dict observations"):
        kinematics_only = lambda: HighwayMargin(gym.make("highway-fast-v0"))  # noqa: E731
        compare_with_and_without_shield(kinematics_only, lambda env: dqn, critic, n_episodes=1, progress_bar=False, **keys)
