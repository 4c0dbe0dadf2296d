"""The shield decision exported as one ONNX graph: the same decisions as the torch filter, on every kind of critic.

Tiny random-init models (HJDQN and HJDDPG, fine-tuned, frozen and partially fine-tuned backbones, Dict
observations, the lookahead's world model) on 32 px Dubins frames, and MLP critics on gymnasium's own CartPole and
Pendulum; nothing is downloaded. Each comparison sets tau at the median value, so both branches of the switch run.
"""

import copy

import gymnasium as gym
import numpy as np
import onnx
import pytest
import torch
from stable_baselines3.common.env_util import make_vec_env

from sb3_hjsafe import HJDDPG, HJDQN, SafetyFilter
from sb3_hjsafe.backbones import make_backbone
from sb3_hjsafe.cli import main
from sb3_hjsafe.shield.export import METADATA_KEY, export_decision, quantize_decision, space_from_json, space_to_json
from sb3_hjsafe.shield.onnx_shield import OnnxShield
from sb3_hjsafe.world_model import LatentWorldModel, WorldModelConfig

IMAGE = 32
TINY = {"size": "tiny", "image_size": IMAGE}
N = 16

pytestmark = pytest.mark.usefixtures("one_thread")


def dubins(env_id="sb3_hjsafe/DubinsCar-v0", **kwargs):
    return make_vec_env(env_id, n_envs=1, seed=0, env_kwargs={"image_size": IMAGE, **kwargs})


def frames(env_id, n=N, steps=0, **kwargs):
    env = gym.make(env_id, image_size=IMAGE, **kwargs)
    out = []
    for seed in range(n):
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            obs = env.step(env.action_space.sample())[0]
        out.append(obs)
    return {key: np.stack([o[key] for o in out]) for key in out[0]} if isinstance(out[0], dict) else np.stack(out)


def nominal_actions(space, n=N):
    space.seed(0)
    return np.stack([np.asarray(space.sample()) for _ in range(n)])


def assert_same_decisions(model, observations, nominal, **filter_kwargs):
    """The torch filter and the exported graph, at the median value as tau: equal actions, switches and values."""
    probe = SafetyFilter(model, tau=0.0, **filter_kwargs)
    tau = float(np.median(probe.decide(observations, nominal)[1]["value"]))
    torch_filter = SafetyFilter(model, tau=tau, **filter_kwargs)
    onnx_filter = SafetyFilter(model, tau=tau, backend="onnxruntime", **filter_kwargs)
    ours, theirs = onnx_filter.decide(observations, nominal), torch_filter.decide(observations, nominal)
    assert 0 < theirs[1]["intervened"].sum() < len(nominal), "tau should split the observations"
    np.testing.assert_allclose(ours[1]["value"], theirs[1]["value"], rtol=0, atol=1e-5)
    np.testing.assert_array_equal(ours[1]["intervened"], theirs[1]["intervened"])
    np.testing.assert_allclose(ours[0], theirs[0], rtol=0, atol=1e-5)
    assert ours[0].dtype == theirs[0].dtype
    return onnx_filter, torch_filter


# ---------------------------------------------------------------------------------------------- every kind of critic
def test_fine_tuned_cnn_critic():
    torch.manual_seed(0)
    model = HJDQN("CnnPolicy", dubins(), backbone="scratch_cnn", finetune=True, backbone_kwargs=TINY, buffer_size=100)
    onnx_filter, _ = assert_same_decisions(model, frames("sb3_hjsafe/DubinsCar-v0"), nominal_actions(model.action_space))
    # one observation, channel-last, as an env returns it: scalars back, as from the torch filter
    single = gym.make("sb3_hjsafe/DubinsCar-v0", image_size=IMAGE).reset(seed=3)[0]
    action, info = onnx_filter.decide(single, 1)
    assert isinstance(info["intervened"], bool) and isinstance(info["value"], float) and action.shape == ()


def test_frozen_backbone_with_float16_latents_and_proprioception_hjddpg():
    """HJDDPG on a frozen ViT (tokens rounded to float16, as the replay buffer stores them) and a Dict observation."""
    torch.manual_seed(0)
    env_id = "sb3_hjsafe/DubinsCarContinuous-v0"
    env = dubins(env_id, proprio=True)
    model = HJDDPG("MultiInputPolicy", env, backbone="scratch_vit", backbone_kwargs=TINY, buffer_size=100)
    assert model.latent_encoder is not None and model.latent_encoder.latent_dtype == np.float16
    assert_same_decisions(model, frames(env_id, proprio=True), nominal_actions(model.action_space))


def test_partially_fine_tuned_backbone():
    torch.manual_seed(0)
    model = HJDQN(
        "CnnPolicy", dubins(), backbone="scratch_vit", finetune=True, finetune_blocks=1, backbone_kwargs=TINY, buffer_size=100
    )
    assert model.latent_encoder.trainable_blocks == 1
    assert_same_decisions(model, frames("sb3_hjsafe/DubinsCar-v0"), nominal_actions(model.action_space))


@pytest.mark.parametrize("partial", [{}, {"finetune": True, "finetune_blocks": 1}], ids=["frozen", "last block"])
def test_standardized_tokens_travel_into_the_graph(partial):
    """``standardize_tokens``' fitted statistics (frozen tokens, or a trained top's) are part of the exported decision.

    float32 latents: the standardisation divides by the tokens' spread, which would magnify the odd float16 rounding
    that flips between the two backends' last bits (that rounding is checked above, without the division).
    """
    torch.manual_seed(0)
    model = HJDQN("CnnPolicy", dubins(), backbone="scratch_vit", backbone_kwargs=TINY, latent_dtype="float32",
                  buffer_size=100, learning_starts=32, batch_size=8, seed=0,
                  policy_kwargs={"features_extractor_kwargs": {"standardize_tokens": True}}, **partial)  # fmt: skip
    model.learn(40)
    extractor = model.policy.q_net.features_extractor
    assert not extractor.needs_token_statistics and float(extractor.token_scale) != 1.0
    assert_same_decisions(model, frames("sb3_hjsafe/DubinsCar-v0"), nominal_actions(model.action_space))


@pytest.mark.parametrize("cls, env_id", [(HJDQN, "CartPole-v1"), (HJDDPG, "Pendulum-v1")])
def test_critics_on_gymnasium_envs(cls, env_id):
    """Environments this package did not write: state observations, Discrete and Box actions (Pendulum's in [-2, 2])."""
    torch.manual_seed(0)
    env = gym.make(env_id)
    model = cls("MlpPolicy", env, margin=lambda obs, info: float(obs[0]), buffer_size=100, seed=0)
    env.observation_space.seed(0)
    observations = np.stack([env.observation_space.sample() for _ in range(N)])
    _, torch_filter = assert_same_decisions(model, observations, nominal_actions(env.action_space))
    if cls is HJDDPG:  # the safe action is the actor's, unscaled to the env's bounds
        assert np.all(np.abs(torch_filter.decide(observations, nominal_actions(env.action_space))[0]) <= 2.0)


def test_lookahead_histories_over_episode_starts():
    """The graph rolls the world model's histories as the torch filter does, over steps and per-env restarts."""
    torch.manual_seed(0)
    model = HJDQN(
        "CnnPolicy", dubins(), backbone=make_backbone("scratch_cnn", **TINY), buffer_size=100, policy_kwargs={"net_arch": [16]}
    )
    config = WorldModelConfig(depth=1, heads=2, dim_head=8, mlp_dim=16, decoder_width=8)
    world = LatentWorldModel(
        model.backbone, config, image_shape=(IMAGE, IMAGE), proprio_size=0, action_size=3, backbone_spec=model.backbone_spec
    ).eval()
    with torch.no_grad():  # the output head starts at zero (no change predicted): give the prediction some content
        for param in world.predictor.head.parameters():
            param.copy_(torch.randn(param.shape) * 0.3)
    steps = [frames("sb3_hjsafe/DubinsCar-v0", steps=k) for k in range(4)]
    nominal = nominal_actions(model.action_space)
    kwargs = {"mode": "lookahead", "world_model": world}
    tau = float(np.median(SafetyFilter(model, tau=0.0, **kwargs).decide(steps[0], nominal)[1]["value"]))
    ours = SafetyFilter(model, tau=tau, backend="onnxruntime", **kwargs)
    theirs = SafetyFilter(model, tau=tau, **kwargs)
    restarts = [None, np.zeros(N, bool), np.arange(N) % 3 == 0, np.zeros(N, bool)]
    switched = 0
    for obs, episode_start in zip(steps, restarts, strict=True):
        a, b = ours.decide(obs, nominal, episode_start), theirs.decide(obs, nominal, episode_start)
        # the predicted tokens are rounded to float16 (the critic's latent dtype): a float32 difference of 1e-7
        # before the rounding can move a token by one float16 step, the value by about 1e-4
        np.testing.assert_allclose(a[1]["value"], b[1]["value"], rtol=0, atol=1e-3)
        np.testing.assert_array_equal(a[1]["intervened"], b[1]["intervened"])
        np.testing.assert_array_equal(a[0], b[0])
        switched += int(b[1]["intervened"].sum())
    assert 0 < switched < 4 * N
    np.testing.assert_allclose(ours.onnx_shield._action_history, theirs.lookahead.action_history.numpy(), atol=0)
    # the latents are float16-rounded tokens: equal, or one float16 step apart
    np.testing.assert_allclose(ours.onnx_shield._z_history, theirs.lookahead.z_history.numpy(), rtol=1e-3, atol=1e-5)
    ours.reset()
    assert ours.onnx_shield._z_history is None


# ---------------------------------------------------------------------------------------------- int8, auto, files
@pytest.fixture(scope="module")
def vit_critic(one_thread):
    torch.manual_seed(0)
    return HJDQN("CnnPolicy", dubins(), backbone="scratch_vit", backbone_kwargs=TINY, buffer_size=100, seed=0)


def test_int8_weights_keep_most_decisions(vit_critic):
    observations, nominal = frames("sb3_hjsafe/DubinsCar-v0", n=64), nominal_actions(vit_critic.action_space, 64)
    values = SafetyFilter(vit_critic, tau=0.0).decide(observations, nominal)[1]["value"]
    tau = float(np.median(values))
    fp32 = SafetyFilter(vit_critic, tau=tau, backend="onnxruntime")
    int8 = SafetyFilter(vit_critic, tau=tau, backend="onnxruntime_int8")
    assert int8.onnx_shield.int8 and not fp32.onnx_shield.int8
    weights = onnx.load_from_string(int8.onnx_shield.data).graph.initializer
    assert any(init.data_type == onnx.TensorProto.INT8 for init in weights)
    assert len(int8.onnx_shield.data) < len(fp32.onnx_shield.data)
    a, b = int8.decide(observations, nominal), fp32.decide(observations, nominal)
    # a tiny random-init ViT quantizes poorly (values move by a sizeable share of their spread), but in order
    assert np.corrcoef(a[1]["value"], b[1]["value"])[0, 1] > 0.95
    assert np.mean(a[1]["intervened"] == b[1]["intervened"]) >= 0.8


def test_auto_times_the_variants_and_keeps_the_fastest(vit_critic, monkeypatch):
    monkeypatch.setattr("sb3_hjsafe.shield.filter.has_native_bf16", lambda: True)  # as on an avx512_bf16 CPU
    exact = SafetyFilter(vit_critic, tau=0.0, backend="auto")  # only variants that compute the float32 decision
    assert set(exact.backend_timings) == {"torch", "onnxruntime"} and exact.encoder_dtype == "float32"
    chosen = SafetyFilter(vit_critic, tau=0.0, backend="auto", reduced_precision=True)
    timings = chosen.backend_timings
    assert set(timings) == {"torch", "torch_bfloat16", "onnxruntime", "onnxruntime_int8"}
    fastest = min(timings, key=timings.get)
    assert chosen.backend == fastest.replace("torch_bfloat16", "torch")
    assert chosen.encoder_dtype == ("bfloat16" if fastest == "torch_bfloat16" else "float32")
    assert (chosen.onnx_shield is not None) == fastest.startswith("onnxruntime")
    monkeypatch.setattr("sb3_hjsafe.shield.filter.has_native_bf16", lambda: False)  # AVX2 only: no bf16 candidate
    assert "torch_bfloat16" not in SafetyFilter(vit_critic, tau=0.0, backend="auto", reduced_precision=True).backend_timings


def test_exported_file_runs_alone_and_describes_itself(vit_critic, tmp_path):
    path = tmp_path / "shield.onnx"
    data = export_decision(vit_critic, path, tau=0.25)
    assert path.read_bytes() == data and not list(tmp_path.glob(".*tmp"))
    onnx.checker.check_model(onnx.load(str(path)))
    shield = OnnxShield(path)
    assert shield.tau == 0.25 and shield.mode == "critic" and not shield.int8
    assert shield.observation_space == vit_critic.observation_space and shield.action_space == vit_critic.action_space
    observations, nominal = frames("sb3_hjsafe/DubinsCar-v0"), nominal_actions(vit_critic.action_space)
    ours, theirs = shield.decide(observations, nominal), SafetyFilter(vit_critic, tau=0.25).decide(observations, nominal)
    np.testing.assert_allclose(ours[1]["value"], theirs[1]["value"], atol=1e-5)
    assert OnnxShield(path, tau=-1.0).tau == -1.0
    assert OnnxShield(quantize_decision(data)).int8


def test_spaces_survive_json():
    space = gym.spaces.Dict(
        {
            "image": gym.spaces.Box(0, 255, (3, 8, 8), np.uint8),
            "proprio": gym.spaces.Box(np.array([-1.0, -np.inf]), np.array([1.0, np.inf]), dtype=np.float32),
            "mode": gym.spaces.Discrete(4, start=1),
        }
    )
    assert space_from_json(space_to_json(space)) == space
    assert space_to_json(space)["spaces"]["image"]["low"] == 0.0  # a uniform bound is one number


# ---------------------------------------------------------------------------------------------- the command
def test_export_command(vit_critic, tmp_path, capsys):
    critic = tmp_path / "critic.zip"
    vit_critic.save(critic)
    assert main(["export", "--filter", str(critic), "--tau", "0.5", "--int8", "--output", str(tmp_path / "s.onnx")]) == 0
    shield = OnnxShield(tmp_path / "s.onnx")
    assert shield.int8 and shield.tau == 0.5
    assert "s.onnx" in capsys.readouterr().out
    assert main(["export", "--filter", str(critic), "--output", str(tmp_path / "t.onnx")]) == 2
    assert "--tau is required" in capsys.readouterr().err
    assert main(["export", "--filter", str(tmp_path / "missing.zip"), "--tau", "0", "--output", str(tmp_path / "u.onnx")]) == 2
    assert "no filter at" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- bad input
def test_bad_backend_and_dtype_are_named(vit_critic):
    with pytest.raises(ValueError, match=r"unknown backend 'tensorrt'.*'onnxruntime_int8'"):
        SafetyFilter(vit_critic, backend="tensorrt")
    with pytest.raises(ValueError, match="encoder_dtype='bfloat16' applies to backend='torch' only"):
        SafetyFilter(vit_critic, backend="onnxruntime", encoder_dtype="bfloat16")
    with pytest.raises(ValueError, match="reduced_precision=True is a choice for backend='auto'"):
        SafetyFilter(vit_critic, backend="onnxruntime_int8", reduced_precision=True)


def test_bad_exports_are_refused(vit_critic, tmp_path):
    with pytest.raises(ValueError, match="unknown shield mode 'ahead'"):
        export_decision(vit_critic, mode="ahead")
    with pytest.raises(ValueError, match="needs world_model"):
        export_decision(vit_critic, mode="lookahead")

    class NotHJ:  # a safety critic without an HJDQN's networks
        observation_space, action_space = vit_critic.observation_space, vit_critic.action_space
        latent_encoder = backbone_spec = None

        def encode_batch(self, batch):
            return batch

        latent_q_value = latent_value = latent_safe_action = encode_batch

    with pytest.raises(TypeError, match="only HJDQN can be exported"):
        export_decision(NotHJ())


def test_bad_files_are_refused(vit_critic, tmp_path):
    with pytest.raises(FileNotFoundError, match="no exported shield at"):
        OnnxShield(tmp_path / "none.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="is not a readable ONNX model"):
        OnnxShield(tmp_path / "junk.onnx")
    plain = copy.deepcopy(onnx.load_from_string(export_decision(vit_critic)))
    del plain.metadata_props[:]
    with pytest.raises(ValueError, match="not a shield decision exported by sb3_hjsafe"):
        OnnxShield(plain.SerializeToString())
    stale = onnx.load_from_string(export_decision(vit_critic))
    stale.metadata_props[0].value = stale.metadata_props[0].value.replace('"format": 1', '"format": 99')
    assert stale.metadata_props[0].key == METADATA_KEY
    with pytest.raises(ValueError, match="decision format 99"):
        OnnxShield(stale.SerializeToString())
    shield = OnnxShield(export_decision(vit_critic))
    with pytest.raises(ValueError, match="nominal action"):
        shield.decide(frames("sb3_hjsafe/DubinsCar-v0", n=3), np.zeros(2, np.int64))
