"""RecoverableStarts: starts outside the true BRS, deterministic per seed, the oracle shield keeps no violation."""

import gymnasium as gym
import numpy as np
import pytest

from sb3_hjsafe import DubinsPID
from sb3_hjsafe.eval.brs import GroundTruthCritic, solve_dubins_brs
from sb3_hjsafe.eval.closed_loop import run_episodes
from sb3_hjsafe.eval.starts import RecoverableStarts
from sb3_hjsafe.wrappers import ShieldedPolicy


def car(**kwargs):
    return gym.make("sb3_hjsafe/DubinsCar-v0", terminate_on_failure=False, **kwargs)


@pytest.fixture(scope="module")
def truth():
    return solve_dubins_brs(car().unwrapped, n_xy=61, n_theta=36)


def test_starts_are_never_in_the_true_brs_and_keep_the_recoverable_ordinary_starts(truth):
    plain, env = car(), RecoverableStarts(car(), truth)
    redrawn = 0
    for seed in range(300):
        _, info = env.reset(seed=seed)
        # the solver's value of the start the env actually holds, not the wrapper's own report
        assert truth.value_at(env.unwrapped.state) >= 0
        assert info["start_value"] == pytest.approx(float(truth.value_at(info["state"])))
        _, ordinary = plain.reset(seed=seed)
        if truth.value_at(ordinary["state"]) >= 0:
            np.testing.assert_array_equal(info["state"], ordinary["state"])
            assert info["start_redraws"] == 0
        else:
            redrawn += 1
            assert info["start_redraws"] >= 1
    assert 0 < redrawn < 60  # some ordinary starts lie in the BRS (4 of the quickstart's 50 test seeds)


def test_starts_are_deterministic_per_seed_and_respect_min_value(truth):
    first, second = RecoverableStarts(car(), truth, min_value=0.3), RecoverableStarts(car(), truth, min_value=0.3)
    for seed in (0, 7, 10_000, 10_001):
        a, b = first.reset(seed=seed)[1], second.reset(seed=seed)[1]
        np.testing.assert_array_equal(a["state"], b["state"])
        assert a["start_value"] >= 0.3
    np.testing.assert_array_equal(first.reset(seed=7)[1]["state"], second.reset(seed=7)[1]["state"])


def test_the_oracle_shield_keeps_no_violation_on_recoverable_starts(truth):
    grid_step = truth.xs[1] - truth.xs[0]  # the solved values are interpolated: the oracle switches one step early

    def oracle(make):
        env = make()
        policy = ShieldedPolicy(DubinsPID(env), GroundTruthCritic(env, truth), tau=grid_step)
        return sum(e.violations for e in run_episodes(env, policy, 40, seed=10_000, progress_bar=False))

    assert oracle(lambda: RecoverableStarts(car(), truth)) == 0
    assert oracle(car) > 0  # all starts: some begin inside the BRS


def test_a_given_start_is_taken_as_it_is(truth):
    env = RecoverableStarts(car(), truth)
    inside = [0.4 - 1.0, -1.2, 0.0]  # 0.2 before a hazard, heading at its centre: in the BRS
    _, info = env.reset(seed=0, options={"state": inside})
    np.testing.assert_allclose(info["state"], inside)
    assert info["start_value"] < 0 and info["start_redraws"] == 0


def test_bad_settings_are_refused(truth):
    with pytest.raises(TypeError, match="needs an sb3_hjsafe Dubins car, got CartPoleEnv"):
        RecoverableStarts(gym.make("CartPole-v1"), truth)
    with pytest.raises(ValueError, match="min_value must be a finite number, got nan"):
        RecoverableStarts(car(), truth, min_value=float("nan"))
    with pytest.raises(ValueError, match="max_draws must be an int >= 1, got 0"):
        RecoverableStarts(car(), truth, max_draws=0)
    with pytest.raises(RuntimeError, match=r"no start with true value >= 50.0 in 5 draws \(seed 3\)"):
        RecoverableStarts(car(), truth, min_value=50.0, max_draws=5).reset(seed=3)
