"""The dynamics-lookahead switching rule: a hand-made world model and critic, then the real parts together."""

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from sb3_hjsafe import HJDQN, DubinsPID, SafetyFilter, SafetyShieldWrapper, ShieldedPolicy
from sb3_hjsafe.backbones import make_backbone
from sb3_hjsafe.eval.closed_loop import compare_with_and_without_shield
from sb3_hjsafe.world_model import LatentWorldModel, WorldModelConfig

SPEC = {"name": "toy", "size": None, "image_size": 1, "sha256": "0"}


class ToyWorldModel:
    """One token of width 1; the next token is ``z + (a - 1)``: action 0 lowers it, 2 raises it.

    It records every history it was asked about, so the tests can check what the filter fed it.
    """

    history, proprio_size, action_size = 3, 0, 3
    device = torch.device("cpu")
    config = SimpleNamespace(frameskip=1)

    def __init__(self):
        self.seen = []

    def check_backbone(self, spec):
        if spec != SPEC:
            raise ValueError("another encoder")

    def latent(self, visual, proprio=None):
        return visual.float()

    def initial_history(self, z):
        return z[:, None].repeat(1, self.history, 1, 1), torch.zeros(len(z), self.history, self.action_size)

    def next_visual_tokens(self, z_history, action_history):
        self.seen.append((z_history.clone(), action_history.clone()))
        step = action_history[:, -1].argmax(dim=1).float() - 1
        return z_history[:, -1] + step[:, None, None]


class IdentityEncoder:
    """The toy critic's encoder: its observations are their own latents (one token of size 1)."""

    latent_dtype = np.dtype(np.float32)
    has_proprio, proprio_key = False, "proprio"

    def images(self, observation):
        return observation

    def proprio(self, observation):
        return None

    def with_tokens(self, observation, tokens):
        return tokens


class ToyLatentCritic:
    """A critic on the toy latents: ``V(z) = z``, ``Q(z, a) = z`` and the safe action is always 2."""

    observation_space = spaces.Box(-10, 10, (1, 1), np.float32)
    action_space = spaces.Discrete(3)
    backbone_spec = SPEC
    latent_encoder = IdentityEncoder()

    def encode_batch(self, batch):
        return batch

    def latent_value(self, obs):
        return np.asarray(obs, dtype=np.float32).reshape(len(obs), -1)[:, 0]

    def latent_q_value(self, obs, actions):
        return self.latent_value(obs)

    def latent_safe_action(self, obs):
        return np.full(len(obs), 2)


def latent(value):
    return np.array([[value]], dtype=np.float32)


def test_switches_on_the_predicted_value_not_the_current_one():
    filt = SafetyFilter(ToyLatentCritic(), tau=0.5, mode="lookahead", world_model=ToyWorldModel())
    # Now z = 1 (safe), but the nominal action 0 leads to z_hat = 0 < tau: switch to the safe action.
    action, info = filt.decide(latent(1.0), 0)
    assert action == 2 and info["intervened"] and info["value"] == pytest.approx(0.0)
    # Action 1 keeps z_hat = 1 >= tau: the nominal action stays (the critic-only rule would agree here).
    action, info = filt.decide(latent(1.0), 1)
    assert action == 1 and not info["intervened"] and info["value"] == pytest.approx(1.0)


def test_history_starts_with_copies_and_records_the_executed_action():
    world = ToyWorldModel()
    filt = SafetyFilter(ToyLatentCritic(), tau=0.5, mode="lookahead", world_model=world)
    filt.decide(latent(1.0), 0)  # intervenes: action 2 is executed
    filt.decide(latent(2.0), 1)
    first_z, first_actions = world.seen[0]
    assert first_z.flatten().tolist() == [1.0, 1.0, 1.0]
    assert first_actions[0, :2].abs().sum() == 0 and first_actions[0, 2].argmax() == 0  # zeros, then the candidate
    second_z, second_actions = world.seen[1]
    assert second_z.flatten().tolist() == [1.0, 1.0, 2.0]
    # The executed (safe) action 2 of the first step, not the nominal 0, is in the history.
    assert second_actions[0, 1].argmax() == 2 and second_actions[0, 2].argmax() == 1


def test_reset_and_episode_start_restart_the_history():
    world = ToyWorldModel()
    filt = SafetyFilter(ToyLatentCritic(), tau=0.5, mode="lookahead", world_model=world)
    filt.decide(latent(1.0), 1)
    filt.reset()
    filt.decide(latent(3.0), 1)
    assert world.seen[-1][0].flatten().tolist() == [3.0, 3.0, 3.0]
    batch = np.stack([latent(1.0), latent(1.0)])
    filt.decide(batch, np.array([1, 1]))
    filt.decide(np.stack([latent(4.0), latent(5.0)]), np.array([1, 1]), episode_start=np.array([False, True]))
    z_history = world.seen[-1][0]
    assert z_history[0].flatten().tolist() == [1.0, 1.0, 4.0]
    assert z_history[1].flatten().tolist() == [5.0, 5.0, 5.0]


def test_lookahead_needs_a_matching_world_model():
    with pytest.raises(ValueError, match="needs world_model="):
        SafetyFilter(ToyLatentCritic(), mode="lookahead")
    with pytest.raises(ValueError, match="another encoder"):
        SafetyFilter(ToyLatentCritic(), mode="lookahead", world_model=_other_encoder_world())
    with pytest.raises(ValueError, match="used by mode='lookahead' only"):
        SafetyFilter(ToyLatentCritic(), mode="critic", world_model=ToyWorldModel())
    skipping = ToyWorldModel()
    skipping.config = SimpleNamespace(frameskip=2)
    with pytest.raises(ValueError, match="frameskip=1, got frameskip=2"):
        SafetyFilter(ToyLatentCritic(), mode="lookahead", world_model=skipping)


def _other_encoder_world():
    world = ToyWorldModel()
    world.check_backbone = lambda spec: (_ for _ in ()).throw(ValueError("another encoder"))
    return world


def test_lookahead_refuses_a_critic_without_a_frozen_backbone():
    model = HJDQN("CnnPolicy", gym.make("sb3_hjsafe/DubinsCar-v0"), buffer_size=100)  # SB3's own NatureCNN
    with pytest.raises(ValueError, match="frozen registry backbone"):
        SafetyFilter(model, mode="lookahead", world_model=ToyWorldModel())


def _tiny_world_model(backbone, model):
    config = WorldModelConfig(depth=1, heads=2, dim_head=8, mlp_dim=16, decoder_width=8)
    return LatentWorldModel(
        backbone, config, image_shape=(32, 32), proprio_size=0, action_size=3, backbone_spec=model.backbone_spec
    ).eval()


def test_real_critic_and_world_model_shield_an_episode():
    torch.manual_seed(0)
    env = gym.make("sb3_hjsafe/DubinsCar-v0", image_size=32, terminate_on_failure=False)
    backbone = make_backbone("scratch_cnn", size="tiny", image_size=32)
    model = HJDQN("CnnPolicy", env, backbone=backbone, buffer_size=100)
    world = _tiny_world_model(model.backbone, model)
    shielded = SafetyShieldWrapper(env, model, tau=0.0, mode="lookahead", world_model=world)
    shielded.reset(seed=0)
    for _ in range(5):
        _, _, _, _, info = shielded.step(1)
    assert set(info["shield"]) >= {"intervened", "value", "nominal_action"}
    assert np.isfinite(info["shield"]["value"])

    other = make_backbone("scratch_cnn", size="tiny", image_size=32)  # another random init: another encoder
    with pytest.raises(ValueError, match="must share one encoder"):
        ShieldedPolicy(
            DubinsPID(env),
            model,
            mode="lookahead",
            world_model=_tiny_world_model(other, HJDQN("CnnPolicy", env, backbone=other, buffer_size=100)),
        )


def test_reported_value_is_the_critic_at_the_predicted_latent():
    torch.manual_seed(0)
    env = gym.make("sb3_hjsafe/DubinsCar-v0", image_size=32, terminate_on_failure=False)
    model = HJDQN("CnnPolicy", env, backbone=make_backbone("scratch_cnn", size="tiny", image_size=32), buffer_size=100)
    world = _tiny_world_model(model.backbone, model)
    filt = SafetyFilter(model, tau=-1e9, mode="lookahead", world_model=world)  # never switches
    obs, _ = env.reset(seed=3)
    _, info = filt.decide(obs, 2)
    tokens = torch.as_tensor(model.encode_observation(obs[None].transpose(0, 3, 1, 2)), dtype=torch.float32)
    z_history, actions = world.initial_history(world.latent(tokens))
    actions[:, -1, 2] = 1.0
    with torch.no_grad():
        predicted = world.next_visual_tokens(z_history, actions).numpy().astype(model.latent_observation_space.dtype)
    assert info["value"] == pytest.approx(float(model.latent_value(predicted)[0]), abs=1e-5)


def test_closed_loop_evaluation_in_lookahead_mode():
    torch.manual_seed(0)

    def make_env():
        return gym.make("sb3_hjsafe/DubinsCar-v0", image_size=32, terminate_on_failure=False, max_episode_steps=20)

    model = HJDQN("CnnPolicy", make_env(), backbone=make_backbone("scratch_cnn", size="tiny", image_size=32), buffer_size=100)
    world = _tiny_world_model(model.backbone, model)

    def evaluate(tau):
        return compare_with_and_without_shield(
            make_env, DubinsPID, model, tau=tau, mode="lookahead", n_episodes=2, seed=0, progress_bar=False, world_model=world
        )

    never, always = evaluate(-1e9), evaluate(1e9)
    assert never["mode"] == "lookahead" and never["shielded"]["n_episodes"] == 2
    # A filter that never switches leaves the PID's episodes exactly as they were...
    for key in ("seed", "steps", "violations", "success"):
        assert [e[key] for e in never["shielded_episodes"]] == [e[key] for e in never["unshielded_episodes"]]
    assert never["shielded"]["interventions_per_episode"] == 0
    # ... one that always switches intervenes at every step, and drives the car with the critic's safe actions.
    assert [e["interventions"] for e in always["shielded_episodes"]] == [e["steps"] for e in always["shielded_episodes"]]
    env = make_env()
    agent = ShieldedPolicy(DubinsPID(env), model, tau=1e9, mode="lookahead", world_model=world)
    obs, _ = env.reset(seed=0)
    action, _ = agent.predict(obs, episode_start=np.array([True]))
    assert int(action) == int(model.safe_action(obs[None])[0]) and agent.last_info["intervened"]
