"""Learning tests: HJ safety critics really learn the Dubins BRS and the shield lowers violations (``expensive``)."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env

from sb3_hjsafe import HJDQN, DubinsCarEnv, DubinsPID
from sb3_hjsafe.eval.brs import compare_unsafe_sets, solve_dubins_brs
from sb3_hjsafe.eval.closed_loop import compare_with_and_without_shield
from sb3_hjsafe.quickstart import run_quickstart


class CarState(gym.ObservationWrapper):
    """The car's state as ``(x, y, cos theta, sin theta)``: a critic without the vision problem."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = gym.spaces.Box(-4.0, 4.0, (4,), np.float32)

    def observation(self, observation):
        x, y, theta = observation["proprio"]
        return np.array([x, y, np.cos(theta), np.sin(theta)], dtype=np.float32)


@pytest.mark.expensive
def test_hjdqn_on_car_states_learns_the_brs_and_shield_lowers_violations():
    train_kwargs = dict(
        proprio=True, image_size=16, start_box=3.0, start_in_failure=True, terminate_on_failure=False, max_episode_steps=100
    )
    env = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=4, seed=0, wrapper_class=CarState, env_kwargs=train_kwargs)
    model = HJDQN(
        "MlpPolicy",
        env,
        gamma=0.99,
        learning_rate=5e-4,
        buffer_size=100_000,
        learning_starts=2_000,
        batch_size=64,
        train_freq=1,
        target_update_interval=400,
        exploration_fraction=0.2,
        exploration_final_eps=0.1,
        policy_kwargs={"net_arch": [256, 256]},
        seed=0,
    )
    model.learn(60_000)

    truth = solve_dubins_brs(DubinsCarEnv())
    xs, ys = np.meshgrid(truth.xs[::2], truth.ys[::2], indexing="ij")
    states = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size), np.zeros(xs.size)], axis=1).astype(np.float32)
    learned = model.value(states).reshape(xs.shape)
    assert compare_unsafe_sets(learned, truth.slice_at(0.0)[::2, ::2])["iou"] > 0.85

    def make_env():
        return CarState(gym.make("sb3_hjsafe/DubinsCar-v0", proprio=True, image_size=16, terminate_on_failure=False))

    report = compare_with_and_without_shield(
        make_env, DubinsPID, model, tau=0.1, n_episodes=50, seed=10_000, progress_bar=False
    )
    shielded, unshielded = report["shielded"], report["unshielded"]
    assert shielded["violations_per_episode"] < 0.3 * unshielded["violations_per_episode"]
    assert shielded["success_rate"] >= 0.9 * unshielded["success_rate"]


@pytest.mark.expensive
def test_image_quickstart_runs_end_to_end_and_learns_the_failure_set(tmp_path):
    """The image-based quickstart (the full run, on one thread): it must learn the BRS and lower violations.

    Shortened runs are not a substitute (docs/notes/quickstart_encoder.md: a shorter schedule with SB3's ReLU
    critic learned an empty unsafe set).
    """
    results = run_quickstart(tmp_path, n_episodes=10, progress_bar=False)
    assert results["brs_iou"] > 0.8
    shielded, unshielded = results["shielded"], results["unshielded"]
    assert shielded["violations_per_episode"] < 0.5 * unshielded["violations_per_episode"]
    assert shielded["success_rate"] >= 0.8 * unshielded["success_rate"]
    assert (tmp_path / "brs.png").stat().st_size > 10_000 and (tmp_path / "report.md").is_file()
