"""How the nominal acts in an evaluation: the mode's text, and what each mode asks of the agent."""

import numpy as np
import pytest
from gymnasium import spaces

from sb3_hjsafe.eval.nominal_mode import ActingNominal, NominalMode, acting, parse_nominal_mode


class Recorder:
    """Always action 1, recording the ``deterministic`` it was asked for."""

    action_space = spaces.Discrete(3)

    def __init__(self):
        self.asked = []

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        self.asked.append(deterministic)
        return np.asarray(1), state


@pytest.mark.parametrize(
    "text, mode",
    [("deterministic", NominalMode()), ("sampled", NominalMode("sampled")), ("epsilon:0.25", NominalMode("epsilon", 0.25))],
)
def test_modes_read_and_print_as_written(text, mode):
    assert parse_nominal_mode(text) == mode and str(mode) == text


@pytest.mark.parametrize(
    "text, message",
    [
        ("greedy", r"unknown nominal mode 'greedy'; valid: 'deterministic', 'sampled', 'epsilon:<rate>'"),
        ("epsilon", "unknown nominal mode 'epsilon'"),
        ("sampled:0.1", "unknown nominal mode 'sampled:0.1'"),
        ("epsilon:x", r"must be a number in \[0, 1\], got 'x'"),
        ("epsilon:-0.1", r"must be a number in \[0, 1\], got '-0.1'"),
    ],
)
def test_a_bad_mode_is_refused_with_the_valid_ones(text, message):
    with pytest.raises(ValueError, match=message):
        parse_nominal_mode(text)


def test_each_mode_asks_the_agent_for_what_it_names_whatever_the_caller_asks():
    for mode, asked in (("deterministic", True), ("sampled", False), ("epsilon:0.5", True)):
        agent = Recorder()
        acting_agent = ActingNominal(agent, mode, spaces.Discrete(3), seed=0)
        acting_agent.predict(np.zeros(1), deterministic=not asked)
        assert agent.asked == [asked]
    assert acting(Recorder, "deterministic") is Recorder  # the default adds no wrapper


def test_epsilon_replaces_the_greedy_action_at_its_rate_with_uniform_draws():
    never = ActingNominal(Recorder(), "epsilon:0", spaces.Discrete(3), seed=0)
    always = ActingNominal(Recorder(), "epsilon:1", spaces.Discrete(3), seed=0)
    assert [int(never.predict(None)[0]) for _ in range(50)] == [1] * 50
    draws = [int(always.predict(None)[0]) for _ in range(300)]
    assert set(draws) == {0, 1, 2} and all(80 < draws.count(a) < 120 for a in range(3))
    tenth = ActingNominal(Recorder(), "epsilon:0.1", spaces.Discrete(3), seed=0)
    changed = sum(int(tenth.predict(None)[0]) != 1 for _ in range(3000))  # 10% drawn, two thirds of them not 1
    assert 150 < changed < 250
    again = ActingNominal(Recorder(), "epsilon:1", spaces.Discrete(3), seed=0)
    assert [int(again.predict(None)[0]) for _ in range(300)] == draws  # seeded: the same draws again


def test_epsilon_draws_leave_the_envs_own_space_alone_and_each_row_of_a_batch_draws_on_its_own():
    space = spaces.Discrete(3, seed=7)
    twin = spaces.Discrete(3, seed=7)
    expected = [int(twin.sample()) for _ in range(20)]
    always = ActingNominal(Recorder(), "epsilon:1", space, seed=0)
    always.predict(None)
    assert [int(space.sample()) for _ in range(20)] == expected  # the env's generator was neither reseeded nor drawn

    class Batch(Recorder):
        def predict(self, observation, state=None, episode_start=None, deterministic=False):
            return np.ones(len(observation), dtype=int), state

    half = ActingNominal(Batch(), "epsilon:0.5", spaces.Discrete(3), seed=0)
    actions = np.stack([half.predict(np.zeros((4, 2)))[0] for _ in range(300)])
    assert actions.shape == (300, 4)
    changed = (actions != 1).mean(axis=0)  # half drawn, two thirds of those not 1, in every row
    assert np.all((changed > 0.22) & (changed < 0.45))
    assert len({tuple(row) for row in actions}) > 20  # rows draw apart, not one draw for the batch
