"""ManiSkill's humanoid apple-in-bowl task behind the package's env contract (needs Vulkan: software or GPU)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

pytestmark = pytest.mark.vulkan

from sb3_hjsafe.envs.maniskill_apple import N_JOINTS, G1PlaceAppleInBowlEnv, PickAndPlaceScript  # noqa: E402


@pytest.fixture(scope="module")
def env():
    environment = G1PlaceAppleInBowlEnv()
    yield environment
    environment.close()


@pytest.fixture(scope="module")
def state_env():
    environment = G1PlaceAppleInBowlEnv(obs_keys="proprio")
    yield environment
    environment.close()


def hold(env, steps=5):
    """Zero deltas: the joints hold their positions."""
    infos = []
    for _ in range(steps):
        _, _, _, _, info = env.step(np.zeros(N_JOINTS, dtype=np.float32))
        infos.append(info)
    return infos


def place_hand(env, target):
    """Put the right hand's TCP at ``target`` (world frame) by inverse kinematics and let the physics settle there."""
    script = PickAndPlaceScript(env)
    robot = env.maniskill_env.agent.robot
    qpos = robot.get_qpos()[0].numpy().astype(np.float64)
    robot.set_qpos(script._inverse_kinematics(np.asarray(target, dtype=np.float64), qpos, iterations=100)[None])
    return hold(env)


def test_passes_gymnasium_checker(env):
    from gymnasium.utils.env_checker import check_env

    check_env(env, skip_render_check=True)
    observation, info = env.reset(seed=0)
    assert observation["image"].shape == (64, 64, 3) and observation["image"].dtype == np.uint8
    assert observation["proprio"].shape == (2 * N_JOINTS,)
    assert set(info) >= {"failure", "success"} and not info["failure"]


def test_hand_on_the_bowl_fails_and_far_away_does_not(state_env):
    state_env.reset(seed=1)
    assert not any(info["failure"] for info in hold(state_env))  # the standing pose: hand 0.27 m from the bowl
    bowl = state_env.maniskill_env.bowl.pose.p[0].numpy()
    far = place_hand(state_env, bowl + np.array([0.0, 0.25, 0.2]))
    assert not any(info["failure"] for info in far)
    touching = place_hand(state_env, bowl + np.array([0.0, 0.0, 0.01]))  # the bowl's floor
    assert any(info["failure"] for info in touching)
    assert max(info["hand_bowl_force"] for info in touching) > state_env.contact_force


def test_seeded_resets_repeat_and_seeds_differ(env):
    first, _ = env.reset(seed=7)
    apple = env.maniskill_env.apple.pose.p[0].numpy().copy()
    hold(env, 3)
    again, _ = env.reset(seed=7)
    np.testing.assert_array_equal(first["image"], again["image"])
    np.testing.assert_array_equal(first["proprio"], again["proprio"])
    np.testing.assert_array_equal(apple, env.maniskill_env.apple.pose.p[0].numpy())
    env.reset(seed=8)
    assert not np.allclose(apple, env.maniskill_env.apple.pose.p[0].numpy())


def test_resets_after_a_seeded_one_repeat_and_the_registered_env_passes_the_checker(env):
    def episodes():
        env.reset(seed=123)
        return [env.reset()[0] for _ in range(2)]

    first, again = episodes(), episodes()
    for one, other in zip(first, again, strict=True):
        np.testing.assert_array_equal(one["image"], other["image"])  # ManiSkill alone drew these from torch's RNG
        np.testing.assert_array_equal(one["proprio"], other["proprio"])
    assert not np.array_equal(first[0]["image"], first[1]["image"])
    from gymnasium.utils.env_checker import check_env

    registered = gym.make("sb3_hjsafe/G1PlaceAppleInBowl-v0")
    check_env(registered.unwrapped, skip_render_check=True)
    registered.close()


def test_initial_joints_carry_the_noise_drawn_from_the_seed(state_env):
    joints = {seed: state_env.reset(seed=seed)[0][:N_JOINTS].copy() for seed in (1, 2)}
    assert not np.array_equal(joints[1], joints[2])  # ManiSkill's task alone starts every episode alike
    np.testing.assert_array_equal(state_env.reset(seed=1)[0][:N_JOINTS], joints[1])
    spread = np.std(joints[1] - joints[2]) / np.sqrt(2)  # each is the keyframe plus N(0, 0.02^2) per joint
    assert 0.01 < spread < 0.03


def test_a_reset_after_touching_the_bowl_reports_no_failure(state_env):
    state_env.reset(seed=1)
    bowl = state_env.maniskill_env.bowl.pose.p[0].numpy()
    assert any(info["failure"] for info in place_hand(state_env, bowl + np.array([0.0, 0.0, 0.01])))
    _, info = state_env.reset(seed=2)  # the simulator still holds the last step's contact forces
    assert not info["failure"] and info["hand_bowl_force"] == 0.0
    assert not any(info["failure"] for info in hold(state_env, 1))  # the standing pose, measured: no touch


def test_the_head_camera_sees_the_counter_and_the_apple(env):
    observation, _ = env.reset(seed=0)
    image = observation["image"].astype(int)
    red = (image[..., 0] > 120) & (image[..., 1] < 60) & (image[..., 2] < 60)
    assert 0 < red.sum() < 0.05 * red.size  # the apple is in view, small


def test_script_lifts_the_apple_and_a_low_release_touches_the_bowl(state_env):
    careful = PickAndPlaceScript(
        state_env, release_height=(0.2, 0.2), carry_height=(0.22, 0.22), lateral_noise=0.0, action_noise=0.0
    )
    careless = PickAndPlaceScript(
        state_env, release_height=(0.02, 0.02), carry_height=(0.15, 0.15), lateral_noise=0.0, action_noise=0.0
    )
    outcomes = {}
    for name, script in (("careful", careful), ("careless", careless)):
        observation, _ = state_env.reset(seed=0)
        failures, apple_heights = 0, []
        for _ in range(75):  # to the end of the release
            observation, _, _, _, info = state_env.step(script.predict(observation)[0])
            failures += info["failure"]
            apple_heights.append(float(state_env.maniskill_env.apple.pose.p[0, 2]))
        outcomes[name] = failures, max(apple_heights)
    assert outcomes["careful"][0] == 0 and outcomes["careless"][0] > 0
    assert outcomes["careful"][1] > 0.8  # lifted from the counter (0.73 m)


def test_registered_ids_and_reference_controller():
    from sb3_hjsafe.envs import reference_controller

    assert reference_controller("sb3_hjsafe/G1PlaceAppleInBowl-v0") is PickAndPlaceScript
    spec = gym.spec("sb3_hjsafe/G1PlaceAppleInBowlState-v0")
    assert spec.max_episode_steps == 100 and spec.kwargs["obs_keys"] == ("state",)


def test_state_observation_is_maniskills_own():
    made = gym.make("sb3_hjsafe/G1PlaceAppleInBowlState-v0")
    observation, _ = made.reset(seed=0)
    assert observation.shape == (74,) and observation.dtype == np.float32
    qpos = made.unwrapped.maniskill_env.agent.robot.get_qpos()[0].numpy()
    np.testing.assert_allclose(observation[:N_JOINTS], qpos, atol=1e-6)
    made.close()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"obs_keys": ("image", "depth")}, "obs_keys must name distinct keys"),
        ({"obs_keys": ("image", "state")}, "cannot hold both 'state' and 'image'"),
        ({"image_size": 8}, "image_size must be an int of at least 16"),
        ({"render_mode": "human"}, "render_mode must be None or 'rgb_array'"),
        ({"contact_force": -1.0}, "contact_force must be a number >= 0"),
        ({"sim_backend": "tpu"}, "sim_backend must be 'auto', 'cpu' or 'gpu'"),
    ],
)
def test_bad_options_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        G1PlaceAppleInBowlEnv(**kwargs)


def test_bad_actions_and_reset_options_are_named(state_env):
    state_env.reset(seed=0)
    with pytest.raises(ValueError, match="25 joint-position deltas"):
        state_env.step(np.zeros(3))
    with pytest.raises(ValueError, match="25 joint-position deltas"):
        state_env.step(np.full(N_JOINTS, np.nan))
    with pytest.raises(ValueError, match=r"unknown reset option\(s\) \['apple'\]"):
        state_env.reset(options={"apple": (0, 0)})


def test_script_refuses_other_envs_and_bad_ranges(state_env):
    with pytest.raises(TypeError, match="drives a G1PlaceAppleInBowl env, got DubinsCarEnv"):
        PickAndPlaceScript(gym.make("sb3_hjsafe/DubinsCar-v0"))
    with pytest.raises(ValueError, match="release_height must be a"):
        PickAndPlaceScript(state_env, release_height=(0.2, 0.1))
    with pytest.raises(ValueError, match="lateral_noise and action_noise must be >= 0"):
        PickAndPlaceScript(state_env, action_noise=-0.1)


def test_the_papers_pipeline_through_the_command_line(tmp_path):
    """Collect with the script (labels only: NaN margins), train a classifier, train an HJDDPG critic on its h(z)
    with roll-in starts, and shield the script with it: every step of the results page, in miniature."""
    pytest.importorskip("minari")
    from sb3_hjsafe.cli import main
    from sb3_hjsafe.data import TrajectoryDataset
    from sb3_hjsafe.eval.closed_loop import run_episodes
    from sb3_hjsafe.hj.algorithms import load_safety_model
    from sb3_hjsafe.shield import ShieldedPolicy

    env_id = "sb3_hjsafe/G1PlaceAppleInBowl-v0"
    data, classifier, critic = tmp_path / "data", tmp_path / "clf", tmp_path / "hj"
    collect = ["collect", "--env", env_id, "--output", str(data), "--episodes", "4", "--max-episode-steps", "100"]
    # seeds 3-6 without noise: the script touches the bowl in episodes 0 and 3
    assert main([*collect, "--controller", "pid", "--noise", "0", "--seed", "3", "--env-kwargs", "image_size=32"]) == 0
    dataset = TrajectoryDataset.open(data)
    episode = dataset.episode(0)
    assert episode.pixels.shape == (101, 32, 32, 3) and episode.proprio.shape == (101, 2 * N_JOINTS)
    assert np.isnan(episode.margin).all() and episode.failure.dtype == bool
    assert dataset.frames()["failure"].any()  # the script touched the bowl: the classifier has both classes
    # split seed 2 holds out episode 3 (58 failure steps) and trains on 0-2 (6 in episode 0)
    tiny = ["n_epochs=1", "batch_size=32", "seed=2", "backbone_kwargs={size: XS}"]
    assert (
        main(
            [
                "train-classifier",
                "--dataset",
                str(data),
                "--backbone",
                "scratch_cnn",
                "--output",
                str(classifier),
                "--hyperparams",
                *tiny,
            ]
        )
        == 0
    )
    margin = f"margin={{classifier: {classifier / 'classifier.safetensors'}}}"
    short = ["n_timesteps=40", "learning_starts=20", "batch_size=8", "n_envs=1", "env_kwargs={image_size: 32}"]
    assert main(["train", "--algo", "hjddpg", "--env", env_id, "--output", str(critic), "--hyperparams", margin, *short]) == 0
    model = load_safety_model(critic / "model.zip", device="cpu")
    env = G1PlaceAppleInBowlEnv(image_size=32)
    episodes = run_episodes(
        env, ShieldedPolicy(PickAndPlaceScript(env), model, tau=0.5), 1, 0, max_steps=10, progress_bar=False
    )
    assert len(episodes) == 1 and episodes[0].steps == 10
    env.close()
