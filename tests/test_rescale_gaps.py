"""``rescale_gaps``: the critic-only switch on an advantage-learning critic's values with the widened gaps undone.

The maths on hand-computed values and on the fixed point of a small reach-avoid problem; a real HJDQN trained with
advantage learning on gymnasium's CartPole (an env the package did not write) behind every face of the shield and
the exported graph; and every refusal.
"""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from helpers import TableCritic, cartpole_observations, pole_margin
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_hjsafe import HJDQN, SafetyFilter
from sb3_hjsafe.cli import main
from sb3_hjsafe.eval.closed_loop import select_tau
from sb3_hjsafe.hj.reach_avoid import advantage_learning_target, reach_avoid_target
from sb3_hjsafe.shield import ShieldedPolicy
from sb3_hjsafe.shield.bundle import load_filter_bundle, save_filter_bundle
from sb3_hjsafe.shield.onnx_shield import OnnxShield
from sb3_hjsafe.wrappers import SafetyShieldVecEnv, SafetyShieldWrapper

pytestmark = pytest.mark.usefixtures("one_thread")
ALPHA = 0.9


def test_the_nominal_value_gets_a_share_one_minus_alpha_of_its_gap():
    # V = 3, Q(a=1) = 1: rescaled with alpha 0.75, 3 + 0.25 * (1 - 3) = 2.5; with alpha 0.5, 3 - 0.5 * 2 = 2.0
    observation = np.zeros(1, dtype=np.float32)
    for alpha, expected in ((0.75, 2.5), (0.5, 2.0)):
        action, info = SafetyFilter(TableCritic(alpha), tau=2.4, rescale_gaps=True).decide(observation, 1)
        assert info["value"] == pytest.approx(expected)
        assert (int(action), info["intervened"]) == ((1, False) if expected >= 2.4 else (0, True))
    # the same tau without rescaling compares Q = 1 itself, and intervenes
    action, info = SafetyFilter(TableCritic(0.75), tau=2.4).decide(observation, 1)
    assert (int(action), info["intervened"], info["value"]) == (0, True, 1.0)
    # the best action keeps its value, V, either way
    assert SafetyFilter(TableCritic(0.75), tau=2.4, rescale_gaps=True).decide(observation, 0)[1]["value"] == 3.0


def test_rescaling_gives_the_plain_hj_values_at_the_fixed_point():
    """A five-state corridor (left, stay, right; the two ends unsafe): value iteration with the package's targets.

    Iterating the advantage-learning target to its fixed point keeps V and widens the gaps; V + (1 - alpha) (Q - V)
    of that fixed point equals the plain target's fixed point Q* in every state and action.
    """
    margins = th.tensor([-1.0, 0.5, 2.0, 1.0, -0.5])
    successor = th.tensor([[max(s - 1, 0), s, min(s + 1, 4)] for s in range(5)])
    h, h_next = margins[:, None].expand(5, 3), margins[successor]
    gamma = 0.9

    def iterate(alpha: float) -> th.Tensor:
        q = th.zeros(5, 3)
        for _ in range(3000):
            v_next = q.max(dim=1).values[successor]
            plain = reach_avoid_target(h.reshape(-1, 1), v_next.reshape(-1, 1), h_next.reshape(-1, 1), th.zeros(15, 1), gamma)
            rows = q.repeat_interleave(3, dim=0)  # the current Q(s, .) of each (s, a)
            actions = th.arange(3).repeat(5).reshape(-1, 1)
            q = advantage_learning_target(plain, rows, actions, alpha).reshape(5, 3)
        return q

    q_star, q_al = iterate(0.0), iterate(0.8)
    v = q_al.max(dim=1, keepdim=True).values
    assert th.allclose(v[:, 0], q_star.max(dim=1).values, atol=1e-4)  # V kept
    gaps = q_star.max(dim=1, keepdim=True).values - q_star
    assert gaps.max() > 0.1  # the problem has real gaps to widen
    assert th.allclose(v - q_al, gaps / (1 - 0.8), atol=1e-3)  # widened 1 / (1 - alpha) times
    assert th.allclose(v + (1 - 0.8) * (q_al - v), q_star, atol=1e-4)  # and undone by the rescaling


@pytest.fixture(scope="module")
def cartpole_critic(one_thread):
    model = HJDQN("MlpPolicy", gym.make("CartPole-v1"), margin=pole_margin, advantage_learning=ALPHA, learning_starts=200,
                  buffer_size=5000, batch_size=32, target_update_interval=200, gamma=0.9,
                  policy_kwargs={"net_arch": [32, 32]}, seed=0, device="cpu")  # fmt: skip
    return model.learn(2000)


def test_a_trained_critic_on_cartpole_switches_on_the_rescaled_values(cartpole_critic):
    observations = cartpole_observations()
    with th.no_grad():
        q = cartpole_critic.q_net(th.as_tensor(observations)).numpy()
    nominal = q.argmin(axis=1)  # the worse action everywhere: every decision reads a real gap
    expected = q.max(axis=1) + (1 - ALPHA) * (q[np.arange(len(q)), nominal] - q.max(axis=1))
    tau = float(np.median(expected))
    raw = SafetyFilter(cartpole_critic, tau=tau).decide(observations, nominal)[1]
    rescaled_filter = SafetyFilter(cartpole_critic, tau=tau, rescale_gaps=True)
    rescaled = rescaled_filter.decide(observations, nominal)[1]
    assert rescaled_filter.gap_scale == pytest.approx(1 - ALPHA)
    np.testing.assert_allclose(rescaled["value"], expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(raw["value"], q[np.arange(len(q)), nominal], rtol=1e-5, atol=1e-6)
    # the rescaled value is never below Q: it intervenes only where the raw switch does, and on fewer states here
    assert np.all(rescaled["value"] >= raw["value"] - 1e-6)
    assert not np.any(rescaled["intervened"] & ~raw["intervened"])
    assert rescaled["intervened"].sum() < raw["intervened"].sum()


class Left:
    """A nominal controller with SB3's predict: always push left."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.zeros(len(observation), dtype=int), state


def test_every_face_of_the_shield_takes_the_option(cartpole_critic):
    observations = cartpole_observations(8)
    tau = 0.0
    reference = SafetyFilter(cartpole_critic, tau=tau, rescale_gaps=True).decide(observations, np.zeros(8, dtype=int))[1]

    agent = ShieldedPolicy(Left(), cartpole_critic, tau=tau, rescale_gaps=True)
    agent.predict(observations)
    np.testing.assert_allclose(agent.last_info["value"], reference["value"], rtol=1e-6)

    env = SafetyShieldWrapper(gym.make("CartPole-v1"), cartpole_critic, tau=tau, rescale_gaps=True)
    obs, _ = env.reset(seed=0)
    expected = SafetyFilter(cartpole_critic, tau=tau, rescale_gaps=True).decide(obs, 0)[1]["value"]
    assert env.step(0)[4]["shield"]["value"] == pytest.approx(expected)

    venv = SafetyShieldVecEnv(DummyVecEnv([lambda: gym.make("CartPole-v1")] * 2), cartpole_critic, tau=tau, rescale_gaps=True)
    assert venv.filter.gap_scale == pytest.approx(1 - ALPHA)
    venv.reset()
    infos = venv.step(np.zeros(2, dtype=int))[3]
    assert all("shield" in info for info in infos)


def test_the_exported_graph_rescales_as_torch_does(cartpole_critic):
    pytest.importorskip("onnxruntime")
    observations = cartpole_observations()
    nominal = np.random.default_rng(1).integers(0, 2, len(observations))
    values = SafetyFilter(cartpole_critic, tau=0.0, rescale_gaps=True).decide(observations, nominal)[1]["value"]
    tau = float(np.median(values))  # both branches of the switch run
    torch_decision = SafetyFilter(cartpole_critic, tau=tau, rescale_gaps=True).decide(observations, nominal)
    onnx_filter = SafetyFilter(cartpole_critic, tau=tau, rescale_gaps=True, backend="onnxruntime")
    onnx_decision = onnx_filter.decide(observations, nominal)
    np.testing.assert_array_equal(onnx_decision[0], torch_decision[0])
    np.testing.assert_allclose(onnx_decision[1]["value"], torch_decision[1]["value"], rtol=1e-5, atol=1e-6)
    assert onnx_filter.onnx_shield.description["gap_scale"] == pytest.approx(1 - ALPHA)


def test_refusals_name_the_problem_and_build_nothing(cartpole_critic):
    plain = HJDQN("MlpPolicy", gym.make("CartPole-v1"), margin=pole_margin, buffer_size=100, device="cpu")
    with pytest.raises(ValueError, match=r"trained without it \(advantage_learning=0\): drop rescale_gaps"):
        SafetyFilter(plain, rescale_gaps=True)
    with pytest.raises(ValueError, match=r"mode='critic' only.*got mode='lookahead'"):
        SafetyFilter(cartpole_critic, mode="lookahead", rescale_gaps=True)
    with pytest.raises(ValueError, match=r"rescale_gaps must be True or False, got 'yes'"):
        SafetyFilter(cartpole_critic, rescale_gaps="yes")
    built_without = SafetyFilter(cartpole_critic)
    with pytest.raises(ValueError, match="the filter given was built without it"):
        ShieldedPolicy(Left(), built_without, rescale_gaps=True)

    def no_env():
        raise AssertionError("select_tau ran an episode before refusing")

    with pytest.raises(ValueError, match="drop rescale_gaps"):
        select_tau(no_env, lambda env: None, plain, rescale_gaps=True)


def test_a_bundle_keeps_the_option_and_refuses_what_contradicts_it(cartpole_critic, tmp_path):
    observations = cartpole_observations()
    nominal = np.zeros(len(observations), dtype=int)
    tau = float(np.median(SafetyFilter(cartpole_critic, rescale_gaps=True).decide(observations, nominal)[1]["value"]))
    folder = save_filter_bundle(tmp_path / "b", cartpole_critic, tau, env_id="CartPole-v1", rescale_gaps=True)
    bundle = load_filter_bundle(folder)
    assert bundle.rescale_gaps and bundle.manifest["rescale_gaps"] is True
    assert "(1 - alpha)" in (folder / "README.md").read_text()
    loaded, original = bundle.safety_filter(), SafetyFilter(cartpole_critic, tau=tau, rescale_gaps=True)
    np.testing.assert_array_equal(loaded.decide(observations, nominal)[0], original.decide(observations, nominal)[0])

    # a bundle saved before the option existed has no entry: it compares Q itself
    manifest = json.loads((folder / "sb3_hjsafe_filter.json").read_text())
    del manifest["rescale_gaps"]
    (folder / "sb3_hjsafe_filter.json").write_text(json.dumps(manifest))
    assert load_filter_bundle(folder).safety_filter().gap_scale is None

    with pytest.raises(ValueError, match=r"made with rescale_gaps=False, but the bundle's rescale_gaps is True"):
        save_filter_bundle(tmp_path / "c", cartpole_critic, 0.0, evaluation={"tau": 0.0}, rescale_gaps=True)
    plain = HJDQN("MlpPolicy", gym.make("CartPole-v1"), margin=pole_margin, buffer_size=100, device="cpu")
    with pytest.raises(ValueError, match="drop rescale_gaps"):
        save_filter_bundle(tmp_path / "d", plain, 0.0, rescale_gaps=True)
    assert not (tmp_path / "c").exists() and not (tmp_path / "d").exists()


def test_the_command_line_exports_the_rescaled_decision(cartpole_critic, tmp_path):
    pytest.importorskip("onnxruntime")
    cartpole_critic.save(tmp_path / "critic.zip")
    command = ["export", "--filter", str(tmp_path / "critic.zip"), "--tau", "0.1", "--output"]
    assert main([*command, str(tmp_path / "rescaled.onnx"), "--rescale-gaps"]) == 0
    assert main([*command, str(tmp_path / "plain.onnx")]) == 0
    assert OnnxShield(tmp_path / "rescaled.onnx").description["gap_scale"] == pytest.approx(1 - ALPHA)
    assert OnnxShield(tmp_path / "plain.onnx").description["gap_scale"] is None
