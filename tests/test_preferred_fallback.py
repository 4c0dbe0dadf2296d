"""``fallback="preferred"``: a rejected nominal action gives way to the agent's own favourite among the admissible ones.

Hand-computed choices on a table critic, the scores read off SB3's DQN and PPO on gymnasium's CartPole (an env the
package did not write), a shielded DQN on it, and every refusal.
"""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from helpers import TableCritic, cartpole_observations, pole_margin
from stable_baselines3 import DQN, PPO

from sb3_hjsafe import HJDDPG, HJDQN, SafetyFilter
from sb3_hjsafe.cli import main
from sb3_hjsafe.eval.closed_loop import select_tau
from sb3_hjsafe.shield import ShieldedPolicy
from sb3_hjsafe.shield.policy import action_preferences
from sb3_hjsafe.wrappers import SafetyShieldWrapper

pytestmark = pytest.mark.usefixtures("one_thread")


OBS = np.zeros(1, dtype=np.float32)
PREFERENCES = np.array([0.0, 5.0, 4.0])  # the agent likes action 1 best, then 2, then 0


@pytest.mark.parametrize(
    ("tau", "alpha", "expected"),
    [
        (1.5, 0.0, 2),  # Q(1) = 1 < 1.5: rejected; 0 (3) and 2 (2) pass, the agent prefers 2
        (2.5, 0.0, 0),  # only 0 passes
        (3.5, 0.0, 0),  # none passes: the safest, 0
        (2.6, 0.75, 2),  # rescaled: 3 + 0.25 (Q - 3) = (3, 2.5, 2.75); 1 rejected, 2 passes
        (2.9, 0.75, 0),  # rescaled, only 0 passes
    ],
)
def test_the_preferred_admissible_action_replaces_a_rejected_one(tau, alpha, expected):
    shield = SafetyFilter(TableCritic(alpha), tau=tau, rescale_gaps=alpha > 0, fallback="preferred")
    action, info = shield.decide(OBS, 1, preferences=PREFERENCES)
    assert info["intervened"] and int(action) == expected
    # the safest fallback takes 0 in every one of these cases
    assert int(SafetyFilter(TableCritic(alpha), tau=tau, rescale_gaps=alpha > 0).decide(OBS, 1)[0]) == 0


def test_a_batch_ranks_each_row_by_its_own_preferences():
    shield = SafetyFilter(TableCritic(), tau=1.5, fallback="preferred")
    preferences = np.array([[0.0, 5.0, 4.0], [9.0, 5.0, 4.0], [0.0, 5.0, 4.0]])
    actions, info = shield.decide(np.zeros((3, 1), dtype=np.float32), np.array([1, 1, 0]), preferences=preferences)
    # rows 0 and 1 rejected (Q(1) = 1): 2 and 0 by their preferences; row 2 keeps its admissible nominal action 0
    np.testing.assert_array_equal(actions, [2, 0, 0])
    np.testing.assert_array_equal(info["intervened"], [True, True, False])


def test_scores_are_read_off_sb3_agents_and_refused_for_controllers():
    env = gym.make("CartPole-v1")
    observations = cartpole_observations()
    dqn, ppo = DQN("MlpPolicy", env, seed=0, device="cpu"), PPO("MlpPolicy", env, seed=0, device="cpu")
    with th.no_grad():
        q = dqn.q_net(th.as_tensor(observations)).numpy()
        logits = ppo.policy.get_distribution(th.as_tensor(observations)).distribution.logits.numpy()
    np.testing.assert_allclose(action_preferences(dqn, observations), q, rtol=1e-6)
    np.testing.assert_allclose(action_preferences(ppo.policy, observations), logits, rtol=1e-6)
    # the scores' favourites are the agents' own deterministic actions
    np.testing.assert_array_equal(
        action_preferences(dqn, observations).argmax(1), dqn.predict(observations, deterministic=True)[0]
    )

    class Controller:
        def predict(self, observation, state=None, episode_start=None, deterministic=False):
            return 0, state

    critic = HJDQN("MlpPolicy", env, margin=pole_margin, buffer_size=100, device="cpu")
    with pytest.raises(TypeError, match=r"Controller is not an SB3 model or policy.*use fallback=.safest."):
        ShieldedPolicy(Controller(), critic, fallback="preferred")


def test_a_shielded_dqn_on_cartpole_falls_back_to_its_preference():
    env = gym.make("CartPole-v1")
    dqn = DQN("MlpPolicy", env, seed=0, device="cpu")
    critic = HJDQN("MlpPolicy", env, margin=pole_margin, advantage_learning=0.5, learning_starts=100, buffer_size=2000,
                   policy_kwargs={"net_arch": [32]}, seed=0, device="cpu").learn(600)  # fmt: skip
    observations = cartpole_observations()
    with th.no_grad():
        q = critic.q_net(th.as_tensor(observations)).numpy()
    nominal = dqn.predict(observations, deterministic=True)[0]
    values = q[np.arange(len(q)), nominal]
    tau = float(np.median(values))  # about half the nominal actions are rejected
    agent = ShieldedPolicy(dqn, critic, tau=tau, fallback="preferred")
    actions, _ = agent.predict(observations, deterministic=True)
    rejected = values < tau
    assert rejected.any() and not rejected.all()
    np.testing.assert_array_equal(actions[~rejected], nominal[~rejected])
    # two actions: a rejected one gives way to the other where that one passes, else to the safest
    other = 1 - nominal
    expected = np.where(q[np.arange(len(q)), other] >= tau, other, q.argmax(1))
    np.testing.assert_array_equal(actions[rejected], expected[rejected])


def test_refusals_name_the_problem():
    critic = TableCritic()
    with pytest.raises(ValueError, match=r"unknown fallback 'nearest'; valid fallbacks: \['safest', 'preferred'\]"):
        SafetyFilter(critic, fallback="nearest")
    with pytest.raises(ValueError, match="runs on backend='torch' only"):
        SafetyFilter(critic, fallback="preferred", backend="onnxruntime")
    ddpg = HJDDPG("MlpPolicy", gym.make("Pendulum-v1"), margin=lambda obs, info: 1.0, buffer_size=100, device="cpu")
    with pytest.raises(ValueError, match="it needs an HJDQN critic, got HJDDPG"):
        SafetyFilter(ddpg, fallback="preferred")
    shield = SafetyFilter(critic, tau=1.5, fallback="preferred")
    with pytest.raises(ValueError, match=r"needs the nominal policy's preferences \(decide\(..., preferences=scores\)\)"):
        shield.decide(OBS, 1)
    with pytest.raises(ValueError, match="preferences score 2 actions per observation; the action space has 3"):
        shield.decide(OBS, 1, preferences=[1.0, 2.0])
    with pytest.raises(ValueError, match="read by fallback='preferred' only"):
        SafetyFilter(critic).decide(OBS, 1, preferences=PREFERENCES)
    env = gym.make("CartPole-v1")
    cartpole_critic = HJDQN("MlpPolicy", env, margin=pole_margin, buffer_size=100, device="cpu")
    with pytest.raises(ValueError, match=r"SafetyShieldWrapper sees the agent's actions, not the agent.*ShieldedPolicy"):
        SafetyShieldWrapper(env, SafetyFilter(cartpole_critic, fallback="preferred"))
    with pytest.raises(ValueError, match="mode='critic' only"):
        SafetyFilter(cartpole_critic, mode="lookahead", fallback="preferred")

    def no_env():
        raise AssertionError("select_tau ran an episode before refusing")

    with pytest.raises(ValueError, match="unknown fallback"):
        select_tau(no_env, lambda env: None, cartpole_critic, fallback="first")


def test_evaluate_on_the_command_line_takes_both_options(tmp_path):
    """highway-env's highway-fast-v0 (kinematics, five actions, info["crashed"]): a DQN shielded through the CLI."""
    pytest.importorskip("highway_env")
    env = gym.make("highway-fast-v0")
    DQN("MlpPolicy", env, seed=0, device="cpu").save(tmp_path / "dqn.zip")
    critic = HJDQN("MlpPolicy", env, margin=lambda obs, info: 1.0, advantage_learning=0.5, buffer_size=100, device="cpu")
    critic.save(tmp_path / "critic.zip")
    base = ["evaluate", "--model", str(tmp_path / "critic.zip"), "--env", "highway-fast-v0", "--gym-packages", "highway_env"]
    base += ["--episodes", "2", "--max-steps", "3", "--failure-key", "crashed", "--success-key", "none"]
    base += ["--output", str(tmp_path)]
    agent = ["--nominal", str(tmp_path / "dqn.zip"), "--nominal-algo", "dqn"]
    assert main([*base, *agent, "--rescale-gaps", "--fallback", "preferred"]) == 0
    report = json.loads((tmp_path / "evaluation_rescaled_preferred.json").read_text())
    assert report["rescale_gaps"] is True and report["fallback"] == "preferred"
    assert report["shielded"]["n_episodes"] == 2
    with pytest.raises(SystemExit):  # argparse names the valid choices
        main([*base, *agent, "--fallback", "nearest"])
