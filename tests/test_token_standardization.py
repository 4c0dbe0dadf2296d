"""``standardize_tokens``: a frozen backbone's tokens centred per value and scaled by one spread, fitted once on the
replay buffer before the first gradient step, the same in every network, saved and loaded with the policy."""

import copy
import re

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env

from sb3_hjsafe import HJDDPG, HJDQN
from sb3_hjsafe.backbones import LatentExtractor, make_backbone

IMAGE = 32
ENV = {"image_size": IMAGE, "start_box": 3.0, "start_in_failure": True, "terminate_on_failure": False}
TINY = {"size": "tiny", "image_size": IMAGE}
STANDARDIZED = {"net_arch": [16], "features_extractor_kwargs": {"standardize_tokens": True}}

pytestmark = pytest.mark.usefixtures("one_thread")


def tokens_space(shape=(2, 3)):
    return spaces.Box(-np.inf, np.inf, shape, dtype=np.float32)


def extractors(model):
    return [module for module in model.policy.modules() if isinstance(module, LatentExtractor)]


def make(cls, env_id="sb3_hjsafe/DubinsCar-v0", **kwargs):
    env = make_vec_env(env_id, n_envs=2, seed=0, env_kwargs=ENV)
    options = dict(
        backbone="scratch_cnn", backbone_kwargs=TINY, buffer_size=500, learning_starts=32, batch_size=16, seed=0,
        device="cpu", policy_kwargs=STANDARDIZED,
    )  # fmt: skip
    return cls("CnnPolicy", env, **{**options, **kwargs})


def test_statistics_are_the_mean_per_value_and_one_spread_hand_computed():
    extractor = LatentExtractor(tokens_space(), standardize_tokens=True)
    batch = th.tensor([[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], [[3.0, 2.0, 1.0], [6.0, 5.0, 4.0]]])
    th.testing.assert_close(extractor(batch), batch.flatten(1))  # identity until fitted
    assert extractor.needs_token_statistics
    extractor.fit_token_statistics(batch.numpy())
    # mean [[2, 2, 2], [5, 5, 5]]; the centred values are +-1 and 0, eight of the twelve nonzero: sd sqrt(8 / 11)
    spread = np.sqrt(8 / 11)
    expected = th.tensor([[-1.0, 0.0, 1.0, -1.0, 0.0, 1.0], [1.0, 0.0, -1.0, 1.0, 0.0, -1.0]]) / spread
    th.testing.assert_close(extractor(batch), expected)
    assert not extractor.needs_token_statistics
    assert float(extractor.token_scale) == pytest.approx(spread)
    assert set(extractor.state_dict()) >= {"token_mean", "token_scale", "token_statistics_fitted"}
    # without the option nothing is registered: saved models of before load unchanged
    assert not any("token" in key for key in LatentExtractor(tokens_space()).state_dict())


@pytest.mark.parametrize(
    "tokens, message",
    [
        (np.zeros((1, 2, 3)), "at least two latents of shape"),
        (np.zeros((4, 3, 2)), r"got a batch of shape \(4, 3, 2\)"),
        (np.full((4, 2, 3), np.nan), "non-finite"),
    ],
)
def test_fitting_on_bad_latents_is_refused_and_changes_nothing(tokens, message):
    extractor = LatentExtractor(tokens_space(), standardize_tokens=True)
    with pytest.raises(ValueError, match=message):
        extractor.fit_token_statistics(tokens)
    assert extractor.needs_token_statistics and float(extractor.token_scale) == 1.0


def test_bad_options_are_refused():
    with pytest.raises(TypeError, match="standardize_tokens must be True or False, got 'yes'"):
        LatentExtractor(tokens_space(), standardize_tokens="yes")
    with pytest.raises(ValueError, match="needs standardize_tokens=True"):
        LatentExtractor(tokens_space()).fit_token_statistics(np.zeros((2, 2, 3)))
    with pytest.raises(ValueError, match=r"a fully fine-tuned backbone stores images.*finetune=False or finetune_blocks"):
        make(HJDQN, finetune=True)


def test_hjdqn_fits_every_network_once_on_the_buffer_before_its_first_gradient_step(monkeypatch, tmp_path):
    model = make(HJDQN)
    fitted = []
    original = LatentExtractor.fit_token_statistics

    def recording(self, tokens):
        fitted.append((np.array(tokens), model.replay_buffer.pos, model._n_updates))
        original(self, tokens)

    monkeypatch.setattr(LatentExtractor, "fit_token_statistics", recording)
    model.learn(64)
    assert len(fitted) == 2 and len(extractors(model)) == 2  # the online and the target network, once each
    (tokens, pos, updates), _ = fitted
    assert updates == 0 and pos > 0
    stored = model.replay_buffer.observations[:pos]
    np.testing.assert_array_equal(tokens, stored.reshape(-1, *stored.shape[2:]))
    online, target = extractors(model)
    th.testing.assert_close(online.token_mean, th.as_tensor(tokens, dtype=th.float32).mean(0))
    assert th.equal(online.token_mean, target.token_mean) and th.equal(online.token_scale, target.token_scale)

    model.save(tmp_path / "model")
    loaded = HJDQN.load(tmp_path / "model", device="cpu")
    for ours, theirs in zip(extractors(model), extractors(loaded), strict=True):
        assert th.equal(ours.token_mean, theirs.token_mean) and not theirs.needs_token_statistics
    obs = np.stack([gym.make("sb3_hjsafe/DubinsCar-v0", **ENV).reset(seed=seed)[0] for seed in range(3)])
    np.testing.assert_array_equal(model.value(obs), loaded.value(obs))
    loaded.set_env(make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=2, env_kwargs=ENV))
    loaded.learn(16, reset_num_timesteps=False)  # trains on with the statistics it was saved with
    assert len(fitted) == 2


def test_hjddpg_fits_its_four_networks_alike():
    model = make(HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0")
    model.learn(48)
    found = extractors(model)
    assert len(found) == 4 and not any(extractor.needs_token_statistics for extractor in found)
    assert all(th.equal(found[0].token_mean, other.token_mean) for other in found[1:])


class PoleMargin(gym.Wrapper):
    """The cart's distance to the edge of CartPole's track (2.4 m), as the margin a critic learns."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, "margin": 2.4 - abs(float(self.env.unwrapped.state[0]))}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "margin": 2.4 - abs(float(self.env.unwrapped.state[0]))}


def test_standardized_tokens_of_a_gymnasium_pixel_env():
    """gymnasium's CartPole seen through its own renderer (gymnasium's pixel wrappers), not a package env."""

    def pixels():
        env = gym.make("CartPole-v1", render_mode="rgb_array")
        env = gym.wrappers.ResizeObservation(gym.wrappers.AddRenderObservation(env, render_only=True), (IMAGE, IMAGE))
        return PoleMargin(env)

    env = make_vec_env(pixels, n_envs=1, seed=0)
    model = HJDQN("CnnPolicy", env, backbone="scratch_cnn", backbone_kwargs=TINY, buffer_size=200, learning_starts=20,
                  batch_size=8, policy_kwargs=STANDARDIZED, device="cpu", seed=0)  # fmt: skip
    model.learn(30)
    online, _ = extractors(model)
    assert not online.needs_token_statistics and float(online.token_scale) > 0
    obs, _ = pixels().reset(seed=1)
    assert np.isfinite(model.value(obs[None])).all()


def test_with_trained_blocks_the_statistics_are_the_pretrained_tops_in_eval_mode():
    backbone = make_backbone("dinov2_cls", size="tiny", image_size=28).freeze_trunk(1)
    trunk = backbone.trunk_output_shape(1)
    extractor = LatentExtractor(tokens_space(trunk), backbone=backbone, trainable_blocks=1, standardize_tokens=True)
    extractor.train()
    trained = [module for module in backbone.modules() if module.training]
    latents = th.randn(6, *trunk)
    with backbone.evaluating(), th.no_grad():
        top = backbone.forward_top(latents, 1)
    with pytest.raises(ValueError, match=rf"latents of shape {re.escape(str(trunk))}, got a batch of shape \(6, 3\)"):
        extractor.fit_token_statistics(th.zeros(6, 3))
    extractor.fit_token_statistics(latents)
    th.testing.assert_close(extractor.token_mean, top.mean(0))
    th.testing.assert_close(extractor.token_scale, (top - top.mean(0)).std())
    assert [module for module in backbone.modules() if module.training] == trained  # modes restored
    with th.no_grad():
        standardized = extractor.eval().tokens(latents)
    assert abs(float(standardized.mean())) < 1e-5 and float(standardized.std()) == pytest.approx(1.0, abs=1e-4)


def test_hjdqn_with_its_last_block_trained_fits_on_the_trunk_outputs_it_stored(monkeypatch):
    model = make(HJDQN, backbone="dinov2_cls", backbone_kwargs={"size": "tiny", "image_size": 28}, finetune=True,
                 finetune_blocks=1, backbone_lr=1e-3)  # fmt: skip
    pretrained = copy.deepcopy(model.backbone)
    fitted = []
    original = LatentExtractor.fit_token_statistics

    def recording(self, tokens):
        fitted.append(np.array(tokens))
        original(self, tokens)

    monkeypatch.setattr(LatentExtractor, "fit_token_statistics", recording)
    model.learn(96)
    found = extractors(model)
    assert len(fitted) == len(found) == 2 and not any(extractor.needs_token_statistics for extractor in found)
    with pretrained.evaluating(), th.no_grad():
        top = pretrained.forward_top(th.as_tensor(fitted[0], dtype=th.float32), 1)
    # the top trained on after the fit; the statistics stay those of the pre-trained top
    moved = [not th.equal(a, b) for a, b in zip(model.backbone.parameters(), pretrained.parameters(), strict=True)]
    assert any(moved)
    for extractor in found:
        th.testing.assert_close(extractor.token_mean, top.mean(0))
