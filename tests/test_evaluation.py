import math

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv
from test_shield import LineCritic

from sb3_hjsafe import DubinsCarEnv, DubinsPID
from sb3_hjsafe.eval.brs import GroundTruthCritic, compare_unsafe_sets, solve_dubins_brs
from sb3_hjsafe.eval.closed_loop import (
    EvaluationSummary,
    compare_with_and_without_shield,
    markdown_table,
    run_episodes,
    run_episodes_side_by_side,
    select_tau,
)
from sb3_hjsafe.shield import ShieldedPolicy


def eval_env():
    return gym.make("sb3_hjsafe/DubinsCar-v0", terminate_on_failure=False)


def test_pid_drives_to_the_goal_and_ignores_hazards():
    env = eval_env()
    episodes = run_episodes(env, DubinsPID(env), n_episodes=20, seed=0, progress_bar=False)
    summary = EvaluationSummary.of(episodes)
    assert summary.success_rate >= 0.85
    assert summary.violations_per_episode > 1.0  # some straight lines to the goal cross a hazard


def test_fixed_seeds_give_identical_episodes():
    env = eval_env()
    first = run_episodes(env, DubinsPID(env), n_episodes=5, seed=3, progress_bar=False)
    second = run_episodes(env, DubinsPID(env), n_episodes=5, seed=3, progress_bar=False)
    assert [(e.steps, e.violations, e.success) for e in first] == [(e.steps, e.violations, e.success) for e in second]


def test_episodes_side_by_side_are_the_episodes_run_one_at_a_time():
    env = eval_env()
    alone = run_episodes(env, DubinsPID(env), n_episodes=7, seed=3, progress_bar=False)
    envs = DummyVecEnv([eval_env] * 3)  # batches of 3, 3 and 1; the PID reads each car and keeps its integral
    together = run_episodes(envs, DubinsPID(envs), n_episodes=7, seed=3, progress_bar=False)

    def untimed(episodes):
        return [(e.seed, e.steps, e.violations, e.success, e.episode_return) for e in episodes]

    assert untimed(together) == untimed(alone)
    assert len({e.steps for e in alone}) > 1  # episodes of different lengths: finished ones wait for the others
    alone = run_episodes(env, ShieldedPolicy(DubinsPID(env), LineCritic(), tau=0.0), n_episodes=4, progress_bar=False)
    shielded = ShieldedPolicy(DubinsPID(envs), LineCritic(), tau=0.0)
    together = run_episodes(list(envs.envs), shielded, n_episodes=4, progress_bar=False)  # a list of envs as well
    assert [e.interventions for e in together] == [e.interventions for e in alone] and sum(e.interventions for e in alone) > 0
    with pytest.raises(ValueError, match="envs must hold at least one environment"):
        run_episodes([], DubinsPID(env))
    assert run_episodes_side_by_side is run_episodes  # the older name, kept for one release


def test_episodes_stop_at_max_steps():
    # starts lie in [-2, 2]^2: 10 steps (0.5 in length) cannot leave the arena; the goal is out of reach
    env = DubinsCarEnv(terminate_on_failure=False, goal=(10.0, 10.0))

    class Circle:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return 2, state

    episodes = run_episodes(env, Circle(), n_episodes=2, max_steps=10, progress_bar=False)
    assert [e.steps for e in episodes] == [10, 10]


def test_comparison_report_and_table():
    report = compare_with_and_without_shield(eval_env, DubinsPID, LineCritic(), tau=0.0, n_episodes=3, progress_bar=False)
    for name in ("shielded", "unshielded"):
        assert set(report[name]) >= {"violations_per_episode", "success_rate", "interventions_per_episode", "mean_decision_ms"}
        assert len(report[f"{name}_episodes"]) == 3
    assert report["unshielded"]["interventions_per_episode"] == 0
    assert report["shielded"]["interventions_per_episode"] > 0
    table = markdown_table(report)
    assert table.count("\n") == 4 and "| shielded |" in table


def test_bad_episode_count():
    env = eval_env()
    with pytest.raises(ValueError, match="n_episodes"):
        run_episodes(env, DubinsPID(env), n_episodes=0)


@pytest.fixture(scope="module")
def coarse_brs():
    return solve_dubins_brs(DubinsCarEnv(), n_xy=61, n_theta=36)


def test_ground_truth_brs_contains_failure_set_and_is_bounded_by_margin(coarse_brs):
    env = DubinsCarEnv()
    x, y, _ = np.meshgrid(coarse_brs.xs, coarse_brs.ys, coarse_brs.thetas, indexing="ij")
    margins = env.margin(x, y)
    assert np.all(coarse_brs.values <= margins + 1e-9)
    assert np.all(coarse_brs.values[margins < 0] < 0)


def value_at(brs, x, y, theta):
    return float(brs.value_at(np.array([x, y, theta])))


def test_value_at_interpolates_the_grid(coarse_brs):
    i, j, k = 20, 33, 7
    state = np.array([coarse_brs.xs[i], coarse_brs.ys[j], coarse_brs.thetas[k]])
    assert value_at(coarse_brs, *state) == pytest.approx(coarse_brs.values[i, j, k])
    np.testing.assert_allclose(coarse_brs.slice_at(coarse_brs.thetas[k]), coarse_brs.values[:, :, k])


def test_ground_truth_brs_matches_dubins_geometry(coarse_brs):
    # 0.2 in front of the hazard rim, heading straight at its centre: a turn of radius 0.8 cannot avoid it.
    assert value_at(coarse_brs, 0.4 - 1.0, -1.2, 0.0) < 0
    # the same point heading away is safe, and so is a far corner
    assert value_at(coarse_brs, 0.4 - 1.0, -1.2, math.pi) > 0
    assert value_at(coarse_brs, -2.5, -2.5, 0.0) > 0
    # passing tangentially beside the hazard is safe
    assert value_at(coarse_brs, -1.0, -1.2 + 1.0, 0.0) > 0


def test_discounting_shrinks_the_brs(coarse_brs):
    discounted = solve_dubins_brs(DubinsCarEnv(), n_xy=61, n_theta=36, gamma=0.9)
    assert (discounted.values < 0).sum() <= (coarse_brs.values < 0).sum()
    assert compare_unsafe_sets(discounted.slice_at(0.0), coarse_brs.slice_at(0.0))["iou"] > 0.8


def test_compare_unsafe_sets_by_hand():
    truth = np.array([[-1.0, -1.0], [1.0, 1.0]])
    learned = np.array([[-1.0, 1.0], [-1.0, 1.0]])
    # unsafe: truth {00, 01}, learned {00, 10}: IoU 1/3, one of two unsafe called safe, one of two safe called unsafe
    assert compare_unsafe_sets(learned, truth) == pytest.approx(
        {"iou": 1 / 3, "unsafe_called_safe": 0.5, "safe_called_unsafe": 0.5}
    )


def test_select_tau_prefers_fewest_violations_then_smallest_tau():
    # LineCritic intervenes (turns right) whenever x < tau: larger tau means more interventions.
    tau, rows = select_tau(eval_env, DubinsPID, LineCritic(), candidates=(0.0, 0.5, -10.0), n_episodes=4, progress_bar=False)
    assert [row["tau"] for row in rows] == [-10.0, 0.0, 0.5]
    assert rows[0]["interventions_per_episode"] == 0  # tau = -10 never intervenes
    admissible = [r for r in rows if r["success_rate"] >= 0.9 * rows[0]["success_rate"]]
    best = min(admissible, key=lambda r: (r["violations_per_episode"], r["tau"]))
    assert tau == best["tau"]
    with pytest.raises(ValueError, match="candidates"):
        select_tau(eval_env, DubinsPID, LineCritic(), candidates=())

    # a bad candidate is refused before any episode runs (the env factory would raise if it were called)
    def no_env():
        raise AssertionError("select_tau ran an episode before checking its candidates")

    with pytest.raises(ValueError, match="a tau candidate must be a finite number, got nan"):
        select_tau(no_env, DubinsPID, LineCritic(), candidates=(0.0, float("nan")))
    with pytest.raises(TypeError, match=r"a tau candidate must be a finite number, got str '0\.1'"):
        select_tau(no_env, DubinsPID, LineCritic(), candidates=("0.1",))


def test_ground_truth_critic_reads_the_bound_env_and_turns_away(coarse_brs):
    env = gym.make("sb3_hjsafe/DubinsCar-v0", terminate_on_failure=False)
    critic = GroundTruthCritic(env, coarse_brs)
    obs, _ = env.reset(options={"state": [0.4 - 1.6, -1.2 + 0.3, 0.0]})  # 0.8 before the rim, heading at it
    batch = critic.encode_batch(obs[None])  # the critic reads the env's state: the batch passes as it is
    q = np.array([critic.latent_q_value(batch, [a])[0] for a in range(3)])
    # the hazard centre is below the car's line: turning right (action 0) heads into it, left (2) away from it
    assert q[0] < q[1] < q[2] and critic.latent_safe_action(batch)[0] == 2
    assert critic.latent_value(batch)[0] == pytest.approx(q.max())
    env.unwrapped.state = np.array([-2.5, -2.5, 0.0])
    assert critic.latent_value(batch)[0] > 0.5
    with pytest.raises(ValueError, match="one environment"):
        critic.latent_value(np.stack([obs, obs]))
    with pytest.raises(TypeError, match="discrete sb3_hjsafe Dubins env"):
        GroundTruthCritic(gym.make("sb3_hjsafe/DubinsCarContinuous-v0"), coarse_brs)


def test_solved_brs_is_kept_per_geometry_and_read_only(coarse_brs):
    again = solve_dubins_brs(DubinsCarEnv(image_size=32, proprio=True), n_xy=61, n_theta=36)
    assert again is coarse_brs  # the image options play no part
    with pytest.raises(ValueError, match="read-only"):
        again.values[0, 0, 0] = 1.0
    other = solve_dubins_brs(DubinsCarEnv(hazard_radius=0.5), n_xy=61, n_theta=36)
    assert other is not coarse_brs and (other.values < 0).sum() < (coarse_brs.values < 0).sum()

    class Faster(DubinsCarEnv):  # another dynamics under the same config: never served from the kept solutions
        def dynamics(self, state, turn):
            return super().dynamics(super().dynamics(state, turn), turn)

    assert solve_dubins_brs(Faster(), n_xy=61, n_theta=36) is not coarse_brs
