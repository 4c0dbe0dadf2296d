"""Partial fine-tuning: the last k blocks of a backbone train, the frozen trunk's outputs are cached in the buffer.

Small random-init backbones and small images only: nothing is downloaded.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnvWrapper

from sb3_hjsafe import HJDDPG, HJDQN
from sb3_hjsafe.backbones import LatentExtractor, backbone_sizes, list_backbones, make_backbone
from sb3_hjsafe.backbones.encoding import LatentEncoder
from sb3_hjsafe.backbones.vit_utils import TimmViTBackbone

pytestmark = [
    pytest.mark.usefixtures("one_thread"),
    pytest.mark.filterwarnings("ignore:backbone=.* with random weights:UserWarning"),
]

IMAGE = 32
ENV = {"image_size": IMAGE, "start_box": 3.0, "start_in_failure": True, "terminate_on_failure": False}
#: DINOv2-S on tiny images: twelve blocks, small enough to train here
VIT_S = {"size": "S", "image_size": 28}
#: the smallest size of every registry backbone, at an image size it accepts
SMALL = {
    "dinov2_cls": {"size": "tiny", "image_size": 28},
    "dinov2_patch": {"size": "tiny", "image_size": 28},
    "vc1": {"size": "tiny", "image_size": IMAGE},
    "scratch_vit": {"size": "tiny", "image_size": IMAGE},
    "scratch_cnn": {"size": "tiny", "image_size": IMAGE},
    "wmr": {"size": "tiny", "image_size": IMAGE},
    "r3m": {"size": "18", "image_size": IMAGE},
    "resnet50": {"size": "50", "image_size": IMAGE},
    "efficientnet_lite0": {"size": "lite0", "image_size": IMAGE},
}


def library_forward(backbone, x):
    """The tokens of preprocessed images as the backbone's library computes them, in one call (not split)."""
    net = backbone.net
    if isinstance(backbone, TimmViTBackbone):
        return backbone.select_tokens(net.forward_features(x))
    if backbone.cfg.name == "r3m":
        return net((x / 255.0 - backbone.r3m_mean) / backbone.r3m_std).unsqueeze(1)
    return net(x).unsqueeze(1)


def test_every_registry_backbone_is_covered():
    assert set(SMALL) == set(list_backbones())
    assert all(SMALL[name]["size"] in backbone_sizes(name) for name in SMALL)


@pytest.mark.parametrize("name", sorted(SMALL))
def test_trunk_then_top_is_the_library_forward(name):
    th.manual_seed(0)
    backbone = make_backbone(name, **SMALL[name]).eval()
    images = th.randint(0, 256, (2, 3, IMAGE, IMAGE), dtype=th.uint8)
    with th.no_grad():
        reference = library_forward(backbone, backbone.preprocess(images))
        assert th.equal(backbone(images), reference)
        for k in sorted({1, min(2, backbone.n_blocks), backbone.n_blocks}):
            hidden = backbone.forward_trunk(images, k)
            assert tuple(hidden.shape[1:]) == backbone.trunk_output_shape(k)
            assert th.allclose(backbone.forward_top(hidden, k), reference, atol=1e-6)


def test_freeze_trunk_leaves_only_the_top_trainable():
    backbone = make_backbone("dinov2_cls", **VIT_S).freeze_trunk(2)
    trainable = {name for name, p in backbone.named_parameters() if p.requires_grad}
    depth = backbone.n_blocks
    expected_prefixes = (f"net.blocks.{depth - 2}.", f"net.blocks.{depth - 1}.", "net.norm.")
    assert trainable and all(name.startswith(expected_prefixes) for name in trainable)
    assert all(p.requires_grad for name, p in backbone.named_parameters() if name.startswith(expected_prefixes))
    backbone.train()
    backbone.trunk_eval(2)
    assert not backbone.net.patch_embed.training and not backbone.net.blocks[0].training
    assert backbone.net.blocks[depth - 1].training and backbone.net.norm.training


@pytest.mark.parametrize("blocks, error", [(0, ValueError), (5, ValueError), (True, TypeError), (1.0, TypeError)])
def test_bad_block_counts_name_the_valid_range(blocks, error):
    backbone = make_backbone("r3m", **SMALL["r3m"])  # 4 stages
    with pytest.raises(error, match=r"1 to 4"):
        backbone.check_trainable_blocks(blocks)


def test_the_encoder_caches_the_trunk_output_float16_where_lossless():
    backbone = make_backbone("dinov2_cls", **VIT_S)
    raw = gym.spaces.Box(0, 255, (3, 28, 28), np.uint8)
    encoder, error = LatentEncoder.resolved(backbone, raw, "auto", trainable_blocks=1)
    n_patches = (28 // 14) ** 2
    assert encoder.latent_space.shape == (1 + n_patches, backbone.embed_dim)
    # the rounding is judged by what it does to the trained block's output, not to the residual stream itself
    probe = np.random.default_rng(1).integers(0, 256, (4, 3, 28, 28), dtype=np.uint8)
    with th.no_grad():
        hidden = backbone.eval().forward_trunk(th.as_tensor(probe), 1)
        out, out16 = backbone.forward_top(hidden, 1), backbone.forward_top(hidden.half().float(), 1)
    by_hand = float((out - out16).abs().max() / out.std())
    assert 0 < by_hand < 1e-2 and 0 < error["relative_error"] < 1e-2
    assert encoder.latent_dtype == np.float16
    images = np.random.default_rng(0).integers(0, 256, (3, 3, 28, 28), dtype=np.uint8)
    with th.no_grad():
        expected = backbone.eval().forward_trunk(th.as_tensor(images), 1).numpy()
    assert np.allclose(encoder.tokens_of_images(images).astype(np.float32), expected, atol=1e-2 * expected.std())


# ---------------------------------------------------------------------------------------------- in HJDQN / HJDDPG
class RecordObservations(VecEnvWrapper):
    """Keeps every raw observation the env returns (reset and step), before the latent wrapper encodes it."""

    def __init__(self, venv):
        super().__init__(venv)
        self.seen = []

    def reset(self):
        obs = self.venv.reset()
        self.seen.append(obs.copy())
        return obs

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.seen.append(obs.copy())
        return obs, rewards, dones, infos


def make(cls, env_id, backbone, blocks, **kwargs):
    env = RecordObservations(make_vec_env(env_id, n_envs=2, seed=0, env_kwargs=ENV))
    defaults = dict(
        buffer_size=500,
        learning_starts=32,
        batch_size=16,
        policy_kwargs={"net_arch": [16]},
        seed=0,
        device="cpu",
        backbone=backbone,
        backbone_kwargs=dict(VIT_S if backbone == "dinov2_cls" else SMALL[backbone]),
        finetune=True,
        finetune_blocks=blocks,
        backbone_lr=1e-3,
    )
    return cls("CnnPolicy", env, **{**defaults, **kwargs}), env


def trunk_and_top(model, blocks):
    top = {id(p) for module in model.backbone.top_modules(blocks) for p in module.parameters()}
    named = dict(model.backbone.named_parameters())
    return (
        {k: p.detach().clone() for k, p in named.items() if id(p) not in top},
        {k: p.detach().clone() for k, p in named.items() if id(p) in top},
    )


@pytest.mark.parametrize("cls, env_id", [(HJDQN, "sb3_hjsafe/DubinsCar-v0"), (HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0")])
def test_only_the_last_blocks_train_and_the_buffer_holds_trunk_outputs(cls, env_id):
    # R3M-18 has BatchNorm in every stage: the frozen stages' running statistics must not move either.
    model, recorder = make(cls, env_id, "r3m", 1)
    trunk_before, top_before = trunk_and_top(model, 1)
    buffers_before = {k: v.clone() for k, v in model.backbone.named_buffers() if "layer4" not in k}
    model.learn(80)
    assert model._n_updates > 0
    trunk_after, top_after = trunk_and_top(model, 1)
    assert all(th.equal(trunk_before[k], trunk_after[k]) for k in trunk_before)
    assert any(not th.equal(top_before[k], top_after[k]) for k in top_before)
    assert all(th.equal(v, dict(model.backbone.named_buffers())[k]) for k, v in buffers_before.items())
    # The extractors of every network hold the one module, and run only its top.
    extractors = [m for m in model.policy.modules() if isinstance(m, LatentExtractor)]
    assert extractors and all(e.backbone is model.backbone for e in extractors)
    # The stored latents are what the frozen trunk computes on the images the env returned.
    stored = model.replay_buffer.observations[:10]
    images = np.stack(recorder.seen[:10]).transpose(0, 1, 4, 2, 3)  # (10, n_envs, 3, H, W): obs of each transition
    with th.no_grad(), model.backbone.evaluating():
        expected = model.backbone.forward_trunk(th.as_tensor(images.reshape(-1, *images.shape[2:])), 1)
    expected = expected.numpy().reshape(stored.shape)
    assert np.allclose(stored.astype(np.float32), expected, atol=2e-2 * expected.std())


def test_a_gradient_step_never_runs_the_trunk(monkeypatch):
    model, _ = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", "dinov2_cls", 1)
    model.learn(40)

    def refuse(*args, **kwargs):
        raise AssertionError("the trunk ran during a gradient step")

    monkeypatch.setattr(model.backbone, "embed", refuse)
    monkeypatch.setattr(model.backbone.net.blocks[0], "forward", refuse)
    model.train(gradient_steps=2, batch_size=16)
    assert model._n_updates > 0


def test_save_and_load_give_identical_decisions(tmp_path):
    model, _ = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", "dinov2_cls", 2)
    model.learn(60)
    path = tmp_path / "partial.zip"
    model.save(path)
    loaded = HJDQN.load(path, device="cpu")
    assert loaded.finetune_blocks == 2 and loaded.backbone_spec.finetune_blocks == 2
    assert "partially fine-tuned (last 2 blocks)" in loaded.backbone_spec.describe()
    frozen = [name for name, p in loaded.backbone.named_parameters() if not p.requires_grad]
    assert frozen and all(not name.startswith(("net.blocks.10.", "net.blocks.11.", "net.norm.")) for name in frozen)
    env = gym.make("sb3_hjsafe/DubinsCar-v0", **ENV)
    obs = np.stack([env.reset(seed=s)[0] for s in range(5)])
    actions = np.arange(5) % env.action_space.n
    assert np.array_equal(model.q_value(obs, actions), loaded.q_value(obs, actions))
    with pytest.raises(ValueError, match="finetune_blocks=1"):
        HJDQN.load(path, device="cpu", finetune_blocks=1)


def test_finetune_blocks_needs_finetune():
    env = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=1, env_kwargs=ENV)
    with pytest.raises(ValueError, match="pass finetune=True"):
        HJDQN("CnnPolicy", env, backbone="wmr", backbone_kwargs=SMALL["wmr"], finetune_blocks=1)
    with pytest.raises(ValueError, match="1 to 2"):
        HJDQN("CnnPolicy", env, backbone="wmr", backbone_kwargs=SMALL["wmr"], finetune=True, finetune_blocks=9)


def test_a_random_frozen_trunk_warns():
    env = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=1, env_kwargs=ENV)
    with pytest.warns(UserWarning, match="frozen but for its last 1 of 2 blocks, with random weights"):
        HJDQN("CnnPolicy", env, backbone="wmr", backbone_kwargs=SMALL["wmr"], finetune=True, finetune_blocks=1)


def test_a_margin_function_is_refused_since_it_would_read_trunk_outputs():
    env = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=1, env_kwargs=ENV)
    with pytest.raises(ValueError, match=r"frozen trunk of a partially fine-tuned backbone.*margin='info'"):
        HJDQN(
            "CnnPolicy",
            env,
            margin=lambda obs, info: 1.0,
            backbone="wmr",
            backbone_kwargs=SMALL["wmr"],
            finetune=True,
            finetune_blocks=1,
        )


# ---------------------------------------------------------------------------------------------- low-rank adapters
def test_adapters_start_as_the_identity_and_train_in_place_of_the_last_blocks():
    th.manual_seed(0)
    backbone = make_backbone("dinov2_cls", **VIT_S).eval()
    images = th.randint(0, 256, (2, 3, 28, 28), dtype=th.uint8)
    with th.no_grad():
        before = backbone(images)
    backbone.freeze_trunk(2, adapter_rank=4)
    with th.no_grad():
        assert th.equal(backbone(images), before)  # B starts at zero
    trainable = {name for name, p in backbone.named_parameters() if p.requires_grad}
    adapters = {
        f"net.blocks.{i}.attn.{layer}.lora_{ab}.default.weight" for i in (10, 11) for layer in ("qkv", "proj") for ab in "AB"
    }
    assert trainable == adapters | {"net.norm.weight", "net.norm.bias"}
    assert backbone.net.blocks[11].attn.qkv.lora_A["default"].weight.shape == (4, backbone.embed_dim)


@pytest.mark.parametrize(
    "name, rank, match",
    [
        ("wmr", 4, r"attention projections \['attn.qkv', 'attn.proj'\].*wmr.*finetune_blocks without adapter_rank"),
        ("dinov2_cls", 0, "adapter_rank must be a positive int.*got 0"),
        ("dinov2_cls", True, "adapter_rank must be a positive int.*got True"),
        ("dinov2_cls", 2.0, "adapter_rank must be a positive int.*got 2.0"),
    ],
)
def test_bad_adapters_are_refused_by_name_and_change_nothing(name, rank, match):
    backbone = make_backbone(name, **(VIT_S if name == "dinov2_cls" else SMALL[name]))
    with pytest.raises(ValueError, match=match):
        backbone.freeze_trunk(1, adapter_rank=rank)
    assert all(p.requires_grad for p in backbone.parameters())


def test_hjdqn_with_adapters_trains_only_them_and_loads(tmp_path):
    model, _ = make(HJDQN, "sb3_hjsafe/DubinsCar-v0", "dinov2_cls", 1, adapter_rank=2)
    named = dict(model.backbone.named_parameters())
    before = {k: p.detach().clone() for k, p in named.items()}
    model.learn(80)
    assert model._n_updates > 0
    moved = {k for k, p in named.items() if not th.equal(before[k], p.detach())}
    # B starts at zero, so A's gradient is zero on the first step; both move afterwards, nothing else of the blocks
    assert {k for k in moved if "lora_B" in k} == {k for k in named if "lora_B" in k}
    assert moved <= {k for k in named if "lora_" in k} | {"net.norm.weight", "net.norm.bias"}
    path = tmp_path / "adapters.zip"
    model.save(path)
    loaded = HJDQN.load(path, device="cpu")
    assert loaded.backbone_spec.adapter_rank == 2 and loaded.adapter_rank == 2
    assert "rank-2 adapters in the last 1 blocks" in loaded.backbone_spec.describe()
    assert {k for k, p in loaded.backbone.named_parameters() if p.requires_grad} == {
        k for k, p in named.items() if p.requires_grad
    }
    env = gym.make("sb3_hjsafe/DubinsCar-v0", **ENV)
    obs = np.stack([env.reset(seed=s)[0] for s in range(5)])
    actions = np.arange(5) % env.action_space.n
    assert np.array_equal(model.q_value(obs, actions), loaded.q_value(obs, actions))
    with pytest.raises(ValueError, match=r"adapter_rank=4 \(saved: 2\)"):
        HJDQN.load(path, device="cpu", adapter_rank=4)


def test_adapter_rank_needs_finetune_blocks():
    env = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=1, env_kwargs=ENV)
    with pytest.raises(ValueError, match=r"adapter_rank=4 .*pass finetune=True and finetune_blocks=k"):
        HJDQN("CnnPolicy", env, backbone="dinov2_cls", backbone_kwargs=VIT_S, finetune=True, adapter_rank=4)


# ---------------------------------------------------------------------------------------------- failure classifier
class GreyDataset:
    """Frames in ``TrajectoryDataset.frames()`` layout: flat grey images, failure where the brightness is low."""

    env_id = "grey"

    def __init__(self, n_episodes=8, length=16, seed=0):
        rng = np.random.default_rng(seed)
        n = n_episodes * length
        brightness = np.where(rng.random(n) < 0.5, rng.uniform(0.0, 0.4, n), rng.uniform(0.6, 1.0, n))
        self._frames = {
            "pixels": np.repeat((brightness * 255).astype(np.uint8), IMAGE * IMAGE * 3).reshape(n, IMAGE, IMAGE, 3),
            "proprio": np.zeros((n, 0), np.float32),
            "margin": (brightness - 0.5).astype(np.float32),
            "failure": brightness < 0.5,
            "success": np.zeros(n, dtype=bool),
            "episode_id": np.repeat(np.arange(n_episodes), length),
        }

    def frames(self):
        return self._frames


def train_partial_classifier(backbone, folder, **options):
    """A classifier on ``backbone`` with its last block trained, on :class:`GreyDataset`; and the weights as built."""
    from sb3_hjsafe.classifier import train_classifier

    config = {
        "backbone": backbone,
        "backbone_kwargs": SMALL[backbone],
        "finetune": True,
        "finetune_blocks": 1,
        "backbone_lr": 1e-3,
        "hidden": [32, 16],
        "batch_size": 32,
        "n_epochs": 6,
        **options,
    }
    with th.random.fork_rng(devices=[]):
        th.manual_seed(0)  # the classifier builds its backbone from the config's seed
        initial = make_backbone(backbone, **SMALL[backbone]).state_dict()
    return train_classifier(GreyDataset(), config, folder, progress_bar=False), initial


def test_a_partially_fine_tuned_classifier_trains_only_its_top_and_loads(tmp_path):
    from sb3_hjsafe.classifier import FailureClassifier

    run, initial = train_partial_classifier("scratch_cnn", tmp_path)
    assert run.metrics["failure_accuracy"] == 1.0 and run.metrics["non_failure_accuracy"] == 1.0
    trained = run.classifier.backbone
    top = {id(p) for module in trained.top_modules(1) for p in module.parameters()}
    named = dict(trained.named_parameters())
    for name, value in named.items():  # the trunk is exactly as built, every tensor of the top has moved
        assert th.equal(value.detach(), initial[name]) != (id(value) in top), name
    loaded = FailureClassifier.load(run.path)
    assert loaded.finetune_blocks == 1 and loaded.backbone_spec["finetune_blocks"] == 1
    frames = GreyDataset(seed=3).frames()["pixels"]
    np.testing.assert_array_equal(loaded.predict_margin(frames), run.classifier.predict_margin(frames))
    assert [p.requires_grad for p in loaded.backbone.parameters()] == [id(p) in top for p in trained.parameters()]


def test_a_classifier_with_adapters_trains_only_them_and_loads(tmp_path):
    from sb3_hjsafe.classifier import FailureClassifier

    run, initial = train_partial_classifier("scratch_vit", tmp_path, adapter_rank=2, n_epochs=3)
    trained = dict(run.classifier.backbone.named_parameters())
    for name, value in trained.items():  # every weight of the block is as built; only its adapters moved
        if "lora_" not in name and not name.startswith("net.norm."):
            assert th.equal(value.detach(), initial[name.replace(".base_layer", "")]), name
    assert any("lora_B" in name and value.abs().sum() > 0 for name, value in trained.items())
    loaded = FailureClassifier.load(run.path)
    assert loaded.backbone_spec["adapter_rank"] == 2
    frames = GreyDataset(seed=3).frames()["pixels"]
    np.testing.assert_array_equal(loaded.predict_margin(frames), run.classifier.predict_margin(frames))
    with pytest.raises(ValueError, match="adapter_rank=2 puts adapters in the backbone's last blocks"):
        train_partial_classifier("scratch_vit", tmp_path / "bad", adapter_rank=2, finetune_blocks=None)


def test_the_probe_table_gives_a_partially_fine_tuned_classifier_its_own_row():
    from sb3_hjsafe.classifier import probe_table

    table = probe_table(
        [
            {"backbone": "dinov2_cls", "finetune": True, "correlation": 0.9, "env": "Dubins"},
            {"backbone": "dinov2_cls", "finetune": True, "finetune_blocks": 2, "correlation": 0.8, "env": "Dubins"},
        ]
    )
    assert "| dinov2_cls | **0.900** | - |" in table and "| dinov2_cls (last 2 blocks) | 0.800 | - |" in table


class AngleMargin(gym.Wrapper):
    """``info["margin"]`` for gymnasium's Pendulum: how far the pole is from hanging within 30 degrees of the bottom."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, self._with_margin(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._with_margin(info)

    def _with_margin(self, info):
        theta = float(self.unwrapped.state[0])  # 0 upright, pi hanging
        return {**info, "margin": abs(np.arctan2(np.sin(theta), np.cos(theta))) - np.pi + np.pi / 6}


def test_hjddpg_with_adapters_on_gymnasiums_pendulum_frames(tmp_path):
    """An env the package did not write: gymnasium's Pendulum seen through its own renderer, resized by gymnasium."""

    def pendulum_frames():
        env = gym.make("Pendulum-v1", render_mode="rgb_array", max_episode_steps=40)
        env = gym.wrappers.AddRenderObservation(AngleMargin(env), render_only=True)
        return gym.wrappers.ResizeObservation(env, (28, 28))

    env = make_vec_env(pendulum_frames, n_envs=1, seed=0)
    model = HJDDPG(
        "CnnPolicy",
        env,
        buffer_size=200,
        learning_starts=32,
        batch_size=16,
        policy_kwargs={"net_arch": [16]},
        seed=0,
        device="cpu",
        backbone="dinov2_cls",
        backbone_kwargs=VIT_S,
        finetune=True,
        finetune_blocks=1,
        adapter_rank=2,
        backbone_lr=1e-3,
    )
    base = {k: p.detach().clone() for k, p in model.backbone.named_parameters() if "lora_" not in k}
    model.learn(60)
    assert model._n_updates > 0
    named = dict(model.backbone.named_parameters())
    assert all(th.equal(value, named[k]) for k, value in base.items() if not k.startswith("net.norm."))
    assert all(named[k].abs().sum() > 0 for k in named if "lora_B" in k)
    model.save(tmp_path / "pendulum.zip")
    loaded = HJDDPG.load(tmp_path / "pendulum.zip", device="cpu")
    obs = env.reset()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
