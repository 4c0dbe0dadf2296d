import pytest
import torch as th

from sb3_hjsafe import GammaSchedule, reach_avoid_target
from sb3_hjsafe.hj.reach_avoid import advantage_learning_target, check_advantage_learning, subtract_gap


def col(*values: float) -> th.Tensor:
    return th.tensor(values, dtype=th.float32).reshape(-1, 1)


def test_target_bootstraps_with_min_of_margin_and_next_value():
    # y = (1 - g) h + g min(h, V'): with g = 0.9
    # h = 0.5, V' = 0.2 -> 0.05 + 0.18 = 0.23
    # h = 0.5, V' = 0.9 -> 0.05 + 0.45 = 0.5
    # h = -0.4, V' = 1 -> -0.04 - 0.36 = -0.4
    y = reach_avoid_target(col(0.5, 0.5, -0.4), col(0.2, 0.9, 1.0), col(9, 9, 9), col(0, 0, 0), gamma=0.9)
    assert th.allclose(y, col(0.23, 0.5, -0.4))


def test_terminal_transition_uses_margin_of_next_state():
    # terminal s' with h(s') = -0.3: y = 0.1 * 0.5 + 0.9 * min(0.5, -0.3) = -0.22, whatever V'(s') says
    y = reach_avoid_target(col(0.5), col(0.9), col(-0.3), col(1), gamma=0.9)
    assert th.allclose(y, col(-0.22))
    # terminal s' that is safer than s: y = 0.1 * 0.5 + 0.9 * min(0.5, 2.0) = 0.5
    assert th.allclose(reach_avoid_target(col(0.5), col(-5.0), col(2.0), col(1), gamma=0.9), col(0.5))


def test_ignore_done_bootstraps_through_termination():
    # ignore_done: y = 0.05 + 0.9 * min(0.5, 0.9) = 0.5 although s' is terminal with h(s') < 0
    y = reach_avoid_target(col(0.5), col(0.9), col(-0.3), col(1), gamma=0.9, ignore_done=True)
    assert th.allclose(y, col(0.5))


def test_gamma_zero_and_one_limits():
    h, v = col(0.7, -0.2), col(-1.0, 3.0)
    assert th.allclose(reach_avoid_target(h, v, h, col(0, 0), gamma=0.0), h)
    assert th.allclose(reach_avoid_target(h, v, h, col(0, 0), gamma=1.0), th.minimum(h, v))


def test_gamma_schedule_values():
    schedule = GammaSchedule(start=0.9, end=0.99, decay=0.5, period=10)
    # 1 - 0.1 * 0.5^k: 0.9, 0.95, 0.975, 0.9875, then capped at 0.99
    assert [schedule(k) for k in (0, 9, 10, 20, 30, 40, 1000)] == [0.9, 0.9, 0.95, 0.975, 0.9875, 0.99, 0.99]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"start": 1.0}, "start"),
        ({"start": float("nan")}, "start"),
        ({"end": 0.5, "start": 0.9}, "at least start"),
        ({"decay": 0.0}, "decay"),
        ({"period": 0}, "period"),
    ],
)
def test_gamma_schedule_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        GammaSchedule(**kwargs)


def test_gamma_schedule_from_spec():
    assert GammaSchedule.from_spec(None) is None
    assert GammaSchedule.from_spec({"start": 0.8, "period": 5}) == GammaSchedule(start=0.8, period=5)
    with pytest.raises(ValueError, match="unknown gamma_schedule key"):
        GammaSchedule.from_spec({"begin": 0.8})
    with pytest.raises(TypeError):
        GammaSchedule.from_spec(0.9)  # type: ignore[arg-type]


def test_advantage_learning_subtracts_a_share_of_the_action_gap():
    y = col(0.5, 0.5, -0.2)
    q = th.tensor([[0.2, 0.4, 0.3], [0.2, 0.4, 0.3], [-0.1, -0.6, -0.1]])
    # row 1: action 0, gap 0.4 - 0.2 = 0.2 -> 0.5 - 0.5 * 0.2 = 0.4
    # row 2: action 1 is the best one, gap 0 -> 0.5 (V's target is left alone)
    # row 3: action 1, gap -0.1 - (-0.6) = 0.5 -> -0.2 - 0.25 = -0.45
    out = advantage_learning_target(y, q, th.tensor([[0], [1], [1]]), alpha=0.5)
    assert th.allclose(out, col(0.4, 0.5, -0.45))
    assert advantage_learning_target(y, q, th.tensor([[0], [1], [1]]), alpha=0.0) is y


def test_subtract_gap_takes_a_share_of_the_best_known_actions_lead_and_none_where_the_taken_one_leads():
    y = col(0.5, 0.5, -0.2)
    best, taken = col(0.4, 0.1, -0.1), col(0.2, 0.3, -0.6)
    # row 1: gap 0.2 -> 0.5 - 0.5 * 0.2 = 0.4; row 2: the taken action is valued above the best known one: 0.5;
    # row 3: gap 0.5 -> -0.2 - 0.25 = -0.45
    assert th.allclose(subtract_gap(y, best, taken, alpha=0.5), col(0.4, 0.5, -0.45))
    assert subtract_gap(y, best, taken, alpha=0.0) is y


def test_advantage_learning_fixed_point_widens_gaps_and_keeps_the_value():
    # one state, two actions whose plain targets are 1.0 and 0.9 (a gap of 0.1); iterating Q <- y - alpha * gap(Q)
    # converges to Q(best) = 1.0 and Q(other) = 1.0 - 0.1 / (1 - alpha) = 0.5 with alpha = 0.8
    plain = th.tensor([[1.0, 0.9]])
    q = plain.clone()
    for _ in range(200):
        q = th.cat([advantage_learning_target(plain[:, [a]], q, th.tensor([[a]]), alpha=0.8) for a in (0, 1)], dim=1)
    assert th.allclose(q, th.tensor([[1.0, 0.5]]), atol=1e-5)


@pytest.mark.parametrize("alpha", [-0.1, 1.0, 1.5, float("nan"), True, "0.5", None])
def test_advantage_learning_rejects_values_outside_zero_one(alpha):
    with pytest.raises(ValueError, match=r"advantage_learning must be a number in \[0, 1\).*got"):
        check_advantage_learning(alpha)
    assert check_advantage_learning(0) == 0.0 and check_advantage_learning(0.9) == 0.9
