"""HJDQN / HJDDPG with registry backbones: frozen (encoded once, latents in the buffer) or fine-tuned, held once.

Tiny random-init backbones and 32 px images only: nothing is downloaded.
"""

import io
import json
import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.torch_layers import NatureCNN
from stable_baselines3.common.vec_env import VecNormalize

from sb3_hjsafe import HJDDPG, HJDQN, SafetyShieldWrapper
from sb3_hjsafe.backbones import Backbone, LatentExtractor, make_backbone
from sb3_hjsafe.hj.compact_buffers import CompactMarginDictReplayBuffer
from sb3_hjsafe.wrappers.latent import LatentVecEnv

IMAGE = 32
CASES = [(HJDQN, "sb3_hjsafe/DubinsCar-v0"), (HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0")]
ENV = {"image_size": IMAGE, "start_box": 3.0, "start_in_failure": True, "terminate_on_failure": False}
#: name -> make_backbone arguments of a tiny random-init build
TINY = {
    "scratch_cnn": {"size": "tiny", "image_size": IMAGE},
    "dinov2_cls": {"size": "tiny", "image_size": 28},
    "r3m": {"size": "18", "image_size": IMAGE},
}


pytestmark = pytest.mark.usefixtures("one_thread")


def make(cls, env_id, backbone="scratch_cnn", *, proprio=False, n_envs=2, seed=0, env_kwargs=None, **kwargs):
    env = make_vec_env(env_id, n_envs=n_envs, seed=seed, env_kwargs={**ENV, "proprio": proprio, **(env_kwargs or {})})
    defaults = dict(
        buffer_size=500,
        learning_starts=32,
        batch_size=16,
        policy_kwargs={"net_arch": [16]},
        seed=seed,
        device="cpu",
        backbone=backbone,
        backbone_kwargs=dict(TINY[backbone]) if isinstance(backbone, str) else None,
    )
    return cls("MultiInputPolicy" if proprio else "CnnPolicy", env, **{**defaults, **kwargs})


def raw_observations(env_id, n=4, proprio=False):
    env = gym.make(env_id, image_size=IMAGE, proprio=proprio)
    obs = [env.reset(seed=seed)[0] for seed in range(n)]
    return {key: np.stack([o[key] for o in obs]) for key in obs[0]} if proprio else np.stack(obs)


def state(module):
    return {key: value.clone() for key, value in module.state_dict().items()}


def backbones_in(module):
    return {id(sub) for sub in module.modules() if isinstance(sub, Backbone)}


# ---------------------------------------------------------------------------------------------- frozen / fine-tuned
@pytest.mark.parametrize("cls, env_id", CASES)
def test_frozen_backbone_stays_bit_identical(cls, env_id):
    # R3M has BatchNorm: encoding must not update its running statistics either.
    model = make(cls, env_id, "r3m")
    before = state(model.backbone)
    model.learn(80)
    assert model._n_updates > 0
    after = model.backbone.state_dict()
    assert all(th.equal(before[key], after[key]) for key in before)
    assert not any(p.requires_grad for p in model.backbone.parameters())


@pytest.mark.parametrize("cls, env_id", CASES)
def test_finetuned_backbone_trains_at_its_own_rate_and_target_updates_leave_it_alone(cls, env_id):
    # tau=1 and a target update every step: SB3's polyak_update would zero a backbone shared with the target.
    target = {"target_update_interval": 2} if cls is HJDQN else {}  # 2 envs: an update after every step
    model = make(cls, env_id, "dinov2_cls", finetune=True, backbone_lr=1e-5, learning_rate=1e-3, tau=1.0, **target)
    before = state(model.backbone)
    heads_before = [p.clone() for p in model.policy.parameters() if not any(p is q for q in model.backbone.parameters())]
    model.learn(80)
    n_updates = model._n_updates
    assert n_updates > 0
    step = max((model.backbone.state_dict()[key] - before[key]).abs().max().item() for key in before)
    # Adam moves a parameter by at most about 3.2 * lr per update (beta1=0.9, beta2=0.999): the backbone's rate.
    assert 0 < step <= 3.2 * 1e-5 * n_updates
    heads = [p for p in model.policy.parameters() if not any(p is q for q in model.backbone.parameters())]
    head_step = max((p - q).abs().max().item() for p, q in zip(heads, heads_before, strict=True))
    assert head_step > 3.2 * 1e-5 * n_updates
    optimizer = model.policy.optimizer if cls is HJDQN else model.critic.optimizer
    assert {g["name"]: g["lr"] for g in optimizer.param_groups} == pytest.approx({"heads": 1e-3, "backbone": 1e-5})
    if cls is HJDDPG:  # the actor uses the backbone's features; only the critic loss fine-tunes it
        actor_params = {id(p) for g in model.actor.optimizer.param_groups for p in g["params"]}
        assert not actor_params & {id(p) for p in model.backbone.parameters()}
    assert model.logger.name_to_value["train/backbone_learning_rate"] == pytest.approx(1e-5)


def test_learning_rate_schedule_scales_the_backbone_rate():
    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", finetune=True, learning_rate=lambda progress: 1e-3 * progress)
    model.set_logger(configure(None, []))
    model._current_progress_remaining = 0.5
    model._update_learning_rate(model.policy.optimizer)
    assert [g["lr"] for g in model.policy.optimizer.param_groups] == pytest.approx([5e-4, 5e-7])


# ---------------------------------------------------------------------------------------------- encode once
@pytest.mark.parametrize("cls, env_id", CASES)
def test_frozen_backbone_encodes_once_per_env_step_and_never_in_train(cls, env_id):
    wrapper = {"wrapper_class": gym.wrappers.TimeLimit, "wrapper_kwargs": {"max_episode_steps": 7}}
    env = make_vec_env(env_id, n_envs=2, seed=0, env_kwargs=ENV, **wrapper)
    model = cls("CnnPolicy", env, backbone="scratch_cnn", backbone_kwargs=TINY["scratch_cnn"], buffer_size=500,
                learning_starts=16, batch_size=16, policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")  # fmt: skip
    calls, in_train = [], []
    model.backbone.register_forward_hook(lambda module, inputs, output: calls.append(len(inputs[0])))
    train = model.train

    def counting_train(*args, **kwargs):
        before = len(calls)
        train(*args, **kwargs)
        in_train.append(len(calls) - before)

    model.train = counting_train
    model.learn(60)
    vec_steps = model.num_timesteps // 2
    assert len(calls) == vec_steps + 1  # one call per step of the VecEnv, plus the first reset
    assert in_train and sum(in_train) == 0
    assert sum(calls) > 2 * len(calls)  # episodes ended (time limit): their terminal observations were in the batch


@pytest.mark.parametrize("proprio", [False, True])
def test_buffer_holds_latents_of_the_visited_states_not_images(proprio):
    env_id = "sb3_hjsafe/DubinsCar-v0"
    # With proprioception the image of every stored state can be redrawn and encoded again.
    model = make(HJDQN, env_id, proprio=True, learning_starts=1000)
    model.learn(40)
    buffer = model.replay_buffer
    # Latents are stored once per transition (the next observation is the following one's, see compact_buffers).
    assert isinstance(buffer, CompactMarginDictReplayBuffer)
    n = buffer.pos
    stored = buffer.observations
    assert stored["image"].dtype == np.float16 and stored["image"].shape == (250, 2, 1, 16)
    assert not any(array.dtype == np.uint8 for array in stored.values())
    assert buffer.next_observations["image"].nbytes == 0
    assert buffer.sample(8).next_observations["image"].dtype == th.float16
    draw = gym.make(env_id, image_size=IMAGE).unwrapped.render_state
    states = stored["proprio"][:n].reshape(-1, 3)
    images = np.stack([draw(*s) for s in states]).transpose(0, 3, 1, 2)
    with th.no_grad():
        latents = model.backbone(th.as_tensor(images)).numpy()
    np.testing.assert_allclose(stored["image"][:n].reshape(-1, 1, 16), latents, atol=3e-3)
    if not proprio:
        image_model = make(HJDQN, env_id, latent_dtype="float32")
        assert image_model.replay_buffer.observations.dtype == np.float32
        assert image_model.replay_buffer.observations.shape == (250, 2, 1, 16)


@pytest.mark.parametrize("cls, env_id", CASES)
def test_finetuned_backbone_buffer_keeps_uint8_images(cls, env_id):
    model = make(cls, env_id, finetune=True)
    model.learn(40)
    assert model.replay_buffer.observations.dtype == np.uint8
    assert model.replay_buffer.observations.shape == (250, 2, 3, IMAGE, IMAGE)  # 500 transitions over 2 envs
    assert not isinstance(model.env, LatentVecEnv)


# ---------------------------------------------------------------------------------------------- one module
def test_one_backbone_module_is_shared():
    dqn = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", finetune=True)
    assert dqn.q_net.features_extractor.backbone is dqn.q_net_target.features_extractor.backbone is dqn.backbone
    assert backbones_in(dqn.policy) == {id(dqn.backbone)}
    ddpg = make(HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0", finetune=True)
    nets = (ddpg.actor, ddpg.actor_target, ddpg.critic, ddpg.critic_target)
    assert all(net.features_extractor.backbone is ddpg.backbone for net in nets)
    pointers = {net.features_extractor.backbone.net.proj[1].weight.data_ptr() for net in nets}
    assert len(pointers) == 1 and backbones_in(ddpg.policy) == {id(ddpg.backbone)}
    frozen = make(HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0")
    # A frozen backbone is not in the networks at all: they read the latents the env wrapper computed with it.
    assert not backbones_in(frozen.policy) and isinstance(frozen.actor.features_extractor, LatentExtractor)
    assert isinstance(frozen.env, LatentVecEnv) and frozen.env.encoder is frozen.latent_encoder
    assert frozen.latent_encoder.backbone is frozen.backbone


@pytest.mark.parametrize(
    "kwargs, runs_once",
    [
        (dict(finetune=True, proprio=True), True),
        (dict(finetune=True, finetune_blocks=1), True),
        (dict(), False),  # frozen: the networks read cached latents, no backbone runs in a gradient step
        (dict(backbone=None, env_kwargs={"image_size": 64}), False),  # SB3's NatureCNN: two networks, two passes
    ],
)
def test_double_dqn_next_values_run_a_shared_backbone_once_with_the_numbers_of_two_passes(kwargs, runs_once):
    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", **kwargs)
    model.learn(64)
    if kwargs.get("proprio"):
        with th.no_grad():  # the target's own head (its proprioception encoder) must still be the one used
            for p in model.q_net_target.features_extractor.proprio_encoder.parameters():
                p.add_(0.5)
    data = model.replay_buffer.sample(16)
    with th.no_grad():
        expected = model.q_net(data.next_observations), model.q_net_target(data.next_observations)
        runs = []
        if model.backbone is not None:  # every pass of a backbone, whole or its top, runs its blocks once
            blocks = model.backbone.run_blocks
            model.backbone.run_blocks = lambda *args: runs.append(1) or blocks(*args)
        online, target = model._next_q_values(data.next_observations)
    assert th.equal(online, expected[0]) and th.equal(target, expected[1])
    assert not th.equal(online, target)
    assert len(runs) == (1 if runs_once else 0)


@pytest.mark.parametrize(
    "kwargs",
    [dict(finetune=True), dict(finetune=True, finetune_blocks=1), dict(), dict(backbone=None, env_kwargs={"image_size": 64})],
)
def test_advantage_learning_current_values_are_both_networks_with_a_graph_only_online(kwargs):
    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", advantage_learning=0.5, **kwargs)
    model.learn(64)
    data = model.replay_buffer.sample(16)
    with th.no_grad():
        expected = model.q_net(data.observations), model.q_net_target(data.observations)
    online, target = model._current_q_values(data.observations)
    assert th.allclose(online, expected[0], atol=1e-6) and th.allclose(target, expected[1], atol=1e-6)
    assert online.requires_grad and not target.requires_grad


def test_advantage_learning_trains_on_the_target_minus_alpha_times_the_gap(monkeypatch):
    import sb3_hjsafe.hj_dqn.hj_dqn as module

    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", advantage_learning=0.75, finetune=True)
    model.learn(64)
    with th.no_grad():  # target heads unlike the online ones, so that the two networks' gaps differ
        for p in model.q_net_target.q_net.parameters():
            p.add_(0.1 * th.randn_like(p))
    batch = model.replay_buffer.sample(16)
    monkeypatch.setattr(model.replay_buffer, "sample", lambda *args, **kwargs: batch)
    seen = []

    def loss(current, target):
        seen.append(target)
        return (current - target).abs().mean()

    monkeypatch.setattr(module.F, "smooth_l1_loss", loss)
    with th.no_grad():
        online_next, target_next = model.q_net(batch.next_observations), model.q_net_target(batch.next_observations)
        next_values = th.gather(target_next, 1, online_next.argmax(dim=1, keepdim=True))
        plain = model.hj_target(batch, next_values)
        q = model.q_net_target(batch.observations)
        gaps = q.max(dim=1, keepdim=True).values - th.gather(q, 1, batch.actions.long())
    model.train(gradient_steps=1, batch_size=16)
    assert (gaps > 0).any()
    assert th.allclose(seen[0], plain - 0.75 * gaps, atol=1e-6)


def test_advantage_learning_is_saved_and_refused_out_of_range(tmp_path):
    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", advantage_learning=0.9, finetune=True)
    model.save(tmp_path / "model")
    assert HJDQN.load(tmp_path / "model", device="cpu").advantage_learning == 0.9
    with pytest.raises(ValueError, match=r"advantage_learning must be a number in \[0, 1\).*got 1.0"):
        make(HJDQN, "sb3_hjsafe/DubinsCar-v0", advantage_learning=1.0)


@pytest.mark.parametrize("finetune", [True, False])
def test_hjddpg_advantage_learning_trains_on_the_target_minus_alpha_times_the_target_actors_gap(monkeypatch, finetune):
    import sb3_hjsafe.hj_ddpg.hj_ddpg as module

    model = make(HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0", advantage_learning=0.75, finetune=finetune)
    model.learn(64)
    batch = model.replay_buffer.sample(16)
    monkeypatch.setattr(model.replay_buffer, "sample", lambda *args, **kwargs: batch)
    model.target_policy_noise = 0.0  # the next actions as the target actor gives them, for the hand computation
    seen = []

    def loss(current, target):
        seen.append(target)
        return ((current - target) ** 2).mean()

    monkeypatch.setattr(module.F, "mse_loss", loss)
    with th.no_grad():
        next_actions = model.actor_target(batch.next_observations).clamp(-1, 1)
        plain = model.hj_target(batch, model.critic_target(batch.next_observations, next_actions)[0])
        best = model.critic_target(batch.observations, model.actor_target(batch.observations))[0]
        taken = model.critic_target(batch.observations, batch.actions)[0]
    model.train(gradient_steps=1, batch_size=16)
    gaps = (best - taken).clamp_min(0.0)
    assert (gaps > 0).any() and ((best - taken) < 0).any()  # both cases: a gap, and a taken action valued above
    assert th.allclose(seen[0], plain - 0.75 * gaps, atol=1e-6)


def test_hjddpg_target_values_of_several_actions_encode_the_observations_once():
    model = make(HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0", finetune=True)
    model.learn(64)
    data = model.replay_buffer.sample(16)
    extractor = model.critic_target.features_extractor
    calls = []
    forward = extractor.forward
    extractor.forward = lambda observations: calls.append(1) or forward(observations)
    with th.no_grad():
        mu = model.actor_target(data.observations)
        best, taken = model._target_values(data.observations, mu, data.actions)
        assert len(calls) == 1
        for values, actions in ((best, mu), (taken, data.actions)):  # the minimum over the target critics
            expected = th.cat(model.critic_target(data.observations, actions), dim=1).min(dim=1, keepdim=True).values
            assert th.allclose(values, expected, atol=1e-6)


def test_hjddpg_advantage_learning_is_saved_and_refused_out_of_range(tmp_path):
    model = make(HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0", advantage_learning=0.9)
    model.save(tmp_path / "model")
    assert HJDDPG.load(tmp_path / "model", device="cpu").advantage_learning == 0.9
    with pytest.raises(ValueError, match=r"advantage_learning must be a number in \[0, 1\).*got -0.5"):
        make(HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0", advantage_learning=-0.5)


def test_backbone_none_keeps_sb3_extractors():
    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", backbone=None, env_kwargs={"image_size": 40},
                 policy_kwargs={"net_arch": [16], "features_extractor_kwargs": {"features_dim": 16}})  # fmt: skip
    assert model.backbone is None and model.backbone_spec is None and model.latent_observation_space is None
    assert isinstance(model.q_net.features_extractor, NatureCNN) and not isinstance(model.env, LatentVecEnv)
    assert model.replay_buffer.observations.dtype == np.uint8
    assert set(model.get_parameters()) == {"policy", "policy.optimizer"}
    assert [set(g) - {"params"} for g in model.policy.optimizer.param_groups] == [set(th.optim.Adam([th.zeros(1)]).defaults)]
    obs = raw_observations("sb3_hjsafe/DubinsCar-v0")[:, :40, :40]
    assert model.encode_observation(obs) is obs


# ---------------------------------------------------------------------------------------------- raw observations in
@pytest.mark.parametrize("cls, env_id", CASES)
def test_raw_and_latent_methods_give_the_same_answers(cls, env_id):
    model = make(cls, env_id)
    model.learn(40)
    obs = raw_observations(env_id)
    latents = model.encode_observation(obs)
    assert latents.dtype == np.float16 and latents.shape == (4, 1, 16)
    np.testing.assert_array_equal(model.value(obs), model.latent_value(latents))
    np.testing.assert_array_equal(model.safe_action(obs), model.latent_safe_action(latents))
    actions = model.safe_action(obs)
    np.testing.assert_array_equal(model.q_value(obs, actions), model.latent_q_value(latents, actions))
    np.testing.assert_array_equal(model.encode_batch(obs.transpose(0, 3, 1, 2)), latents)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], actions)
    with pytest.raises(ValueError, match="observation has shape"):
        model.predict(latents)  # latents are not raw observations: nothing guesses which one it was given
    single = model.predict(obs[0], deterministic=True)[0]  # one observation, without a batch axis
    assert single.shape == model.action_space.shape
    np.testing.assert_allclose(single, model.predict(obs, deterministic=True)[0][0], rtol=1e-5)


def test_shield_takes_raw_observations_and_encodes_once_per_decision():
    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0")
    model.learn(40)
    calls = []
    model.backbone.register_forward_hook(lambda *args: calls.append(1))
    shielded = SafetyShieldWrapper(gym.make("sb3_hjsafe/DubinsCar-v0", image_size=IMAGE), model, tau=100.0)
    shielded.reset(seed=0)
    _, _, _, _, info = shielded.step(1)
    assert info["shield"]["intervened"]  # tau above any value: the safe action is looked up too
    assert calls == [1]


# ---------------------------------------------------------------------------------------------- save / load
KINDS = {
    "frozen": dict(),
    "finetuned": dict(finetune=True),
    "frozen-dict": dict(
        proprio=True, backbone="dinov2_cls", policy_kwargs={"net_arch": [16], "features_extractor_kwargs": {"proprio_dim": 8}}
    ),
    "finetuned-dict": dict(proprio=True, finetune=True, backbone="dinov2_cls"),
}


def zip_entries(path):
    with zipfile.ZipFile(path) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


@pytest.mark.parametrize("kind", sorted(KINDS))
@pytest.mark.parametrize("cls, env_id", CASES)
def test_save_load_round_trip(cls, env_id, kind, tmp_path):
    options = dict(KINDS[kind])
    proprio = options.pop("proprio", False)
    model = make(cls, env_id, proprio=proprio, **options)
    model.learn(48)
    model.save(tmp_path / "model")
    entries = zip_entries(tmp_path / "model.zip")
    data = json.loads(entries["data"])
    spec = data["backbone_spec"]
    assert spec["name"] == model.backbone.cfg.name and spec["finetune"] == model.finetune and len(spec["sha256"]) == 64
    # The module is never pickled into the data: the policy kwargs are the user's, without the extractor.
    assert "features_extractor_class" not in data["policy_kwargs"] and "backbone" not in data
    policy = th.load(io.BytesIO(entries["policy.pth"]), weights_only=True)
    in_policy = [key for key in policy if ".backbone." in key]
    if model.finetune:
        assert "backbone.pth" not in entries
        # Held by every network, stored once: all copies of a weight share one storage in the file.
        copies = [policy[key] for key in in_policy if key.endswith("net.norm.weight") or key.endswith("net.proj.2.weight")]
        assert len(copies) == (2 if cls is HJDQN else 4) and len({t.untyped_storage().data_ptr() for t in copies}) == 1
    else:
        assert "backbone.pth" in entries and not in_policy

    loaded = cls.load(tmp_path / "model", device="cpu")
    obs = raw_observations(env_id, proprio=proprio)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    np.testing.assert_array_equal(model.value(obs), loaded.value(obs))
    for key, value in model.backbone.state_dict().items():
        assert th.equal(value, loaded.backbone.state_dict()[key])
    assert loaded.finetune == model.finetune and loaded.latent_dtype == model.latent_dtype
    if model.finetune:
        assert backbones_in(loaded.policy) == {id(loaded.backbone)}
        optimizer = loaded.policy.optimizer if cls is HJDQN else loaded.critic.optimizer
        assert [g["name"] for g in optimizer.param_groups] == ["heads", "backbone"]
    # It trains on: with a raw env (wrapped again for a frozen backbone) and its saved replay buffer layout.
    loaded.set_env(make_vec_env(env_id, n_envs=2, env_kwargs={**ENV, "proprio": proprio}))
    assert isinstance(loaded.env, LatentVecEnv) != model.finetune
    loaded.learn(8, reset_num_timesteps=False)


def test_loading_needs_no_weights_source(tmp_path):
    source = make_backbone("dinov2_cls", **TINY["dinov2_cls"])
    th.save(source.net.state_dict(), tmp_path / "weights.pth")
    kwargs = {**TINY["dinov2_cls"], "weights": str(tmp_path / "weights.pth")}
    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", backbone="dinov2_cls", backbone_kwargs=kwargs)
    assert model.backbone_spec["weights"] == f"file {str(tmp_path / 'weights.pth')!r}"
    model.save(tmp_path / "model")
    (tmp_path / "weights.pth").unlink()
    loaded = HJDQN.load(tmp_path / "model", device="cpu")
    obs = raw_observations("sb3_hjsafe/DubinsCar-v0")
    np.testing.assert_array_equal(model.value(obs), loaded.value(obs))


# ---------------------------------------------------------------------------------------------- bad input
def test_unknown_backbone_name_gets_a_suggestion():
    with pytest.raises(ValueError, match=r"unknown backbone 'dinov2_clss'\. Did you mean 'dinov2_cls'\?"):
        HJDQN("CnnPolicy", "sb3_hjsafe/DubinsCar-v0", backbone="dinov2_clss")


def test_images_the_backbone_cannot_take_are_refused():
    with pytest.raises(ValueError, match="resize=False for 28x28 images, got 32x32"):
        make(HJDQN, "sb3_hjsafe/DubinsCar-v0", backbone="dinov2_cls", backbone_kwargs={**TINY["dinov2_cls"], "resize": False})
    model = make(HJDQN, "sb3_hjsafe/DubinsCar-v0")
    obs = raw_observations("sb3_hjsafe/DubinsCar-v0")
    with pytest.raises(TypeError, match="dtype float32; expected uint8"):
        model.predict(obs.astype(np.float32))
    with pytest.raises(ValueError, match=r"observation has shape \(4, 16, 16, 3\)"):
        model.value(obs[:, :16, :16])
    with pytest.raises(TypeError, match="needs uint8 images"):
        HJDQN("MlpPolicy", "CartPole-v1", backbone="scratch_cnn", backbone_kwargs=TINY["scratch_cnn"], buffer_size=10)


def test_checkpoint_of_another_backbone_is_refused(tmp_path):
    env_id = "sb3_hjsafe/DubinsCar-v0"
    make(HJDQN, env_id).save(tmp_path / "scratch")
    dino = make(HJDQN, env_id, backbone="dinov2_cls")
    with pytest.raises(
        ValueError, match=r"another backbone than this model's frozen dinov2_cls \(size 'tiny', 28 px.*missing keys"
    ):
        dino.set_parameters(tmp_path / "scratch.zip")
    with pytest.raises(ValueError, match="hold a frozen backbone, but this model has a fine-tuned scratch_cnn"):
        make(HJDQN, env_id, finetune=True).set_parameters(tmp_path / "scratch.zip")
    plain = make(HJDQN, env_id, backbone=None, env_kwargs={"image_size": 40},
                 policy_kwargs={"net_arch": [16], "features_extractor_kwargs": {"features_dim": 16}})  # fmt: skip
    with pytest.raises(ValueError, match="hold a frozen backbone, but this model has backbone=None"):
        plain.set_parameters(tmp_path / "scratch.zip")
    with pytest.raises(ValueError, match=r"trained with a frozen scratch_cnn .*cannot be loaded with name='dinov2_cls'"):
        HJDQN.load(tmp_path / "scratch", backbone="dinov2_cls")
    with pytest.raises(ValueError, match=r"cannot be loaded with finetune=True \(saved: False\)"):
        HJDQN.load(tmp_path / "scratch", finetune=True)
    assert HJDQN.load(tmp_path / "scratch", backbone="scratch_cnn").backbone.cfg.name == "scratch_cnn"
    # A checkpoint of another architecture as the backbone's weights.
    th.save(make_backbone("r3m", **TINY["r3m"]).net.state_dict(), tmp_path / "resnet.pth")
    with pytest.raises(ValueError, match=r"which dinov2_cls \(tiny\) does not load"):
        make(
            HJDQN,
            env_id,
            backbone="dinov2_cls",
            backbone_kwargs={**TINY["dinov2_cls"], "weights": str(tmp_path / "resnet.pth")},
        )
    # Weights changed after saving: the checksum saved beside them no longer matches.
    entries = zip_entries(tmp_path / "scratch.zip")
    weights = th.load(io.BytesIO(entries["backbone.pth"]), weights_only=True)
    weights["net.proj.2.weight"] += 0.5
    entries["backbone.pth"] = io.BytesIO()
    th.save(weights, entries["backbone.pth"])
    with zipfile.ZipFile(tmp_path / "tampered.zip", "w") as archive:
        for name, content in entries.items():
            archive.writestr(name, content.getvalue() if isinstance(content, io.BytesIO) else content)
    with pytest.raises(ValueError, match="do not match the checksum saved with them"):
        HJDQN.load(tmp_path / "tampered.zip")


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        ({"backbone": None, "finetune": True}, ValueError, "finetune=True needs a backbone"),
        ({"backbone": None, "backbone_kwargs": {"size": "tiny"}}, ValueError, "needs a backbone"),
        ({"backbone": 3}, TypeError, "backbone must be a registry name"),
        ({"latent_dtype": "bfloat16"}, ValueError, "latent_dtype must be one of"),
        ({"backbone_lr": 0.0}, ValueError, "backbone_lr must be a positive"),
        ({"finetune": "yes"}, TypeError, "finetune must be True or False"),
        ({"policy_kwargs": {"features_extractor_class": NatureCNN}}, ValueError, "drop policy_kwargs"),
        (
            {"policy_kwargs": {"features_extractor_kwargs": {"features_dim": 8}}},
            ValueError,
            r"\['features_dim'\] do not apply",
        ),
    ],
)
def test_bad_backbone_arguments_are_refused(kwargs, error, message):
    with pytest.raises(error, match=message):
        make(HJDQN, "sb3_hjsafe/DubinsCar-v0", **kwargs)


def test_unsupported_combinations_are_refused():
    with pytest.raises(ValueError, match="share_features_extractor=False"):
        make(HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0", finetune=True,
             policy_kwargs={"net_arch": [16], "share_features_extractor": True})  # fmt: skip
    env = VecNormalize(make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=1, env_kwargs=ENV), norm_obs=False)
    with pytest.raises(ValueError, match="VecNormalize cannot be used with a frozen backbone"):
        HJDQN("CnnPolicy", env, backbone="scratch_cnn", backbone_kwargs=TINY["scratch_cnn"], buffer_size=10)
    frozen_module = make_backbone("scratch_cnn", **TINY["scratch_cnn"]).requires_grad_(False)
    with pytest.raises(ValueError, match="is frozen"):
        make(HJDQN, "sb3_hjsafe/DubinsCar-v0", backbone=frozen_module, finetune=True)
    with pytest.raises(ValueError, match="apply to a backbone name"):
        make(HJDQN, "sb3_hjsafe/DubinsCar-v0", backbone=frozen_module, backbone_kwargs={"size": "tiny"})


def test_a_frozen_backbone_with_random_weights_warns():
    with pytest.warns(UserWarning, match=r"backbone='scratch_cnn' is frozen with random weights.*finetune=True"):
        make(HJDQN, "sb3_hjsafe/DubinsCar-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # neither a fine-tuned one nor a module passed in warns
        make(HJDQN, "sb3_hjsafe/DubinsCar-v0", finetune=True)
        make(HJDQN, "sb3_hjsafe/DubinsCar-v0", backbone=make_backbone("scratch_cnn", **TINY["scratch_cnn"]))


#: a small replay buffer and early training, for the runs of a few dozen steps
SMALL = {"buffer_size": 200, "learning_starts": 16, "batch_size": 8, "policy_kwargs": {"net_arch": [16]}}


def test_grayscale_frames_from_a_gymnasium_wrapper_train_and_stacked_ones_are_refused_with_the_fix():
    def grey(**kwargs):
        return gym.wrappers.GrayscaleObservation(gym.make("sb3_hjsafe/DubinsCar-v0", **{**ENV, **kwargs}), keep_dim=True)

    model = HJDQN("CnnPolicy", grey(), backbone="scratch_cnn", backbone_kwargs=TINY["scratch_cnn"], finetune=True, **SMALL)
    model.learn(40)
    assert model.replay_buffer.observations.shape[-3:] == (1, IMAGE, IMAGE)
    frozen = HJDQN("CnnPolicy", grey(), backbone="scratch_cnn", backbone_kwargs=TINY["scratch_cnn"], **SMALL)
    obs, _ = grey().reset(seed=0)
    assert frozen.encode_observation(obs).shape == (1, 16)  # (H, W, 1) from the env, encoded as grey RGB
    stacked = gym.wrappers.FrameStackObservation(
        gym.wrappers.GrayscaleObservation(gym.make("sb3_hjsafe/DubinsCar-v0", **ENV)), 4
    )
    with pytest.raises(ValueError, match=r"got \(4, 32, 32\): a stack of frames is not one image.*stack their latents"):
        HJDQN("CnnPolicy", stacked, backbone="scratch_cnn", backbone_kwargs=TINY["scratch_cnn"], finetune=True, **SMALL)
