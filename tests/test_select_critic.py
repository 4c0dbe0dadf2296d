"""``select_critic``: a critic among several (a run's checkpoints) and its tau, chosen on validation episodes.

Hand-made critics on gymnasium's CartPole (an env the package did not write) around a nominal that always pushes
left: one critic's safe action balances the pole, the other's is the nominal's own push, so the choice is known.
"""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from sb3_hjsafe.eval.closed_loop import select_critic, select_tau

MAX_STEPS = 60


class PoleFalls(gym.Wrapper):
    """CartPole with ``info["failure"]`` on the step that ends an episode early (the pole fell, or the cart left)."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, "failure": False}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "failure": terminated}


def make_env() -> gym.Env:
    return PoleFalls(gym.make("CartPole-v1"))


class PushLeft:
    """The nominal: action 0 whatever it sees; the pole falls within about ten steps."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.zeros(np.shape(observation)[:-1], dtype=int), state


class HandCritic:
    """``Q(s, safe(s)) = 1`` and ``-1`` for the other push; ``balances``: the safe push is towards the pole's lean
    (it keeps the pole up for the test's episodes), else always the nominal's left push."""

    observation_space, action_space = spaces.Box(-np.inf, np.inf, (4,)), spaces.Discrete(2)
    latent_encoder = backbone_spec = None

    def __init__(self, balances: bool) -> None:
        self.balances = balances

    def encode_batch(self, batch):
        return np.asarray(batch, dtype=np.float64)

    def latent_safe_action(self, z):
        if not self.balances:
            return np.zeros(len(z), dtype=int)
        return (3.0 * z[:, 2] + z[:, 3] > 0).astype(int)

    def latent_q_value(self, z, actions):
        return np.where(np.asarray(actions).reshape(-1) == self.latent_safe_action(z), 1.0, -1.0)

    def latent_value(self, z):
        return np.ones(len(z))


def select(critics, **kwargs):
    options = {"n_episodes": 3, "max_steps": MAX_STEPS, "criterion": "return", "success_key": None}
    return select_critic(
        make_env, lambda env: PushLeft(), critics, candidates=(0.0, -2.0), progress_bar=False, **{**options, **kwargs}
    )


def test_the_critic_that_keeps_the_pole_up_is_chosen_with_the_tau_that_lets_it_act():
    # tau -2: no action is rejected (every Q >= -1), so both critics leave the nominal alone and the pole falls;
    # tau 0: the left push is rejected where it is not the safe action; only the balancing critic changes anything
    name, tau, rows = select({"pusher": HandCritic(balances=False), "balancer": HandCritic(balances=True)})
    assert (name, tau) == ("balancer", 0.0)
    assert [(row["critic"], row["tau"]) for row in rows] == [
        ("pusher", -2.0),
        ("pusher", 0.0),
        ("balancer", -2.0),
        ("balancer", 0.0),
    ]
    by_pair = {(row["critic"], row["tau"]): row for row in rows}
    assert by_pair[("balancer", 0.0)]["violations_per_episode"] == 0
    assert by_pair[("balancer", 0.0)]["mean_episode_length"] == MAX_STEPS
    for pair in [("pusher", -2.0), ("pusher", 0.0), ("balancer", -2.0)]:  # the nominal's own episodes: one fall each
        assert by_pair[pair]["violations_per_episode"] == 1
        assert by_pair[pair]["mean_episode_length"] < 20
        assert by_pair[pair]["interventions_per_episode"] == 0
    # each row keeps what it was judged against: the nominal's return (its own episodes, as the untouched rows)
    assert [row["admissible"] for row in rows] == [True, True, True, True]  # 90% of a short return: all keep it
    assert {row["nominal_mean_return"] for row in rows} == {by_pair[("pusher", -2.0)]["mean_return"]}


def test_ties_go_to_the_critic_given_later_and_no_admissible_pair_gives_the_last_critics_smallest_tau():
    name, tau, _ = select({"early": HandCritic(balances=True), "late": HandCritic(balances=True)})
    assert (name, tau) == ("late", 0.0)
    # no pair keeps 100 times the nominal's return
    name, tau, rows = select(
        {"balancer": HandCritic(balances=True), "pusher": HandCritic(balances=False)}, success_tolerance=100.0
    )
    assert (name, tau) == ("pusher", -2.0)
    assert not any(row["admissible"] for row in rows)
    # 3 times the nominal's return (under 20 steps): only the balancer at tau 0 (60 steps) keeps it
    _, _, rows = select({"balancer": HandCritic(balances=True)}, success_tolerance=3.0)
    assert [row["admissible"] for row in rows] == [False, True]


def test_select_tau_is_select_critic_with_one_critic():
    tau, rows = select_tau(
        make_env, lambda env: PushLeft(), HandCritic(balances=True), candidates=(0.0, -2.0), n_episodes=3,
        max_steps=MAX_STEPS, criterion="return", success_key=None, progress_bar=False,
    )  # fmt: skip
    assert tau == 0.0
    assert [row["tau"] for row in rows] == [-2.0, 0.0]
    assert all("critic" not in row for row in rows)


def test_episodes_side_by_side_are_the_same_episodes_in_batches():
    critics = {"pusher": HandCritic(balances=False), "balancer": HandCritic(balances=True)}
    one_at_a_time = select(critics)

    def untimed(rows):
        return [{key: value for key, value in row.items() if key != "mean_decision_ms"} for row in rows]

    for side_by_side in (2, 3, 8):  # 3 episodes in 2 envs (one starts a second), in 3, in 8 (5 of them idle)
        batched = select(critics, side_by_side=side_by_side)
        assert batched[:2] == one_at_a_time[:2]
        assert untimed(batched[2]) == untimed(one_at_a_time[2])


def test_bad_input_is_refused_before_any_episode():
    def no_env():
        raise AssertionError("select_critic ran an episode before refusing")

    with pytest.raises(ValueError, match="critics must hold at least one critic"):
        select_critic(no_env, lambda env: PushLeft(), {})
    with pytest.raises(ValueError, match="candidates must hold at least one tau"):
        select_critic(no_env, lambda env: PushLeft(), {"a": HandCritic(True)}, candidates=())
    with pytest.raises(ValueError, match="a tau candidate must be a finite number, got inf"):
        select_critic(no_env, lambda env: PushLeft(), {"a": HandCritic(True)}, candidates=(0.0, float("inf")))
    with pytest.raises(ValueError, match="criterion must be one of"):
        select_critic(no_env, lambda env: PushLeft(), {"a": HandCritic(True)}, criterion="goals")
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match=f"side_by_side must be a whole number of episodes, at least 1; got {bad!r}"):
            select_critic(no_env, lambda env: PushLeft(), {"a": HandCritic(True)}, side_by_side=bad)
    # rescale_gaps needs advantage learning: the first critic has it, the second does not, and is refused too
    trained = HandCritic(True)
    trained.advantage_learning = 0.5
    with pytest.raises(ValueError, match="HandCritic was trained without it"):
        select_critic(no_env, lambda env: PushLeft(), {"a": trained, "b": HandCritic(False)}, rescale_gaps=True)
