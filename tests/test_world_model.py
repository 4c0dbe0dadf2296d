"""The DINO-WM-style latent world model, WM-R and ``sb3-hjsafe train-wm``.

Tiny random-init backbones and a synthetic dataset (a square the three actions push left, nowhere or right while
it drifts down) in the layout of ``sb3_hjsafe.data``: nothing is downloaded.
"""

import json

import numpy as np
import pytest
import torch
from gymnasium import spaces

from sb3_hjsafe.backbones import make_backbone
from sb3_hjsafe.data import Episode, TrajectoryDataset, action_to_vector
from sb3_hjsafe.world_model import (
    LatentCache,
    LatentWorldModel,
    compute_losses,
    load_config,
    make_config,
    train_world_model,
)
from sb3_hjsafe.world_model.model import backbone_from_config
from sb3_hjsafe.world_model.trainer import _pad_starts, evaluate_losses, reconstruction_loss, variance_loss
from sb3_hjsafe.world_model.windows import PixelWindows, window_batch

IMAGE, SQUARE, STEPS = 32, 6, 12
#: a world model small enough to train in a second
TINY = dict(
    backbone="scratch_cnn",
    backbone_size="tiny",
    image_size=IMAGE,
    depth=1,
    heads=2,
    dim_head=8,
    mlp_dim=32,
    embed_hidden=8,
    decoder_width=8,
    batch_size=8,
    epochs=2,
    val_fraction=0.25,
    checkpoint_every=2,
    log_every=1,
    eval_windows=8,
    figure_examples=2,
)
#: one-token (CLS) and N-token (patch) encoders
LAYOUTS = {
    "cls": dict(backbone="scratch_cnn", backbone_size="tiny", image_size=IMAGE),
    "patch": dict(backbone="dinov2_patch", backbone_size="tiny", image_size=28),  # 2 x 2 patches of 14 px
}


pytestmark = pytest.mark.usefixtures("one_thread")


def square_episode(episode_id: int, steps: int = STEPS) -> Episode:
    rng = np.random.default_rng(episode_id)
    x, y = int(rng.integers(6, IMAGE - 12)), int(rng.integers(0, 8))
    actions = rng.integers(0, 3, steps)
    background = np.zeros((IMAGE, IMAGE, 3), np.uint8)
    background[:, :, 2] = np.linspace(20, 90, IMAGE).astype(np.uint8)[None, :]
    pixels, states = [], []
    for t in range(steps + 1):
        frame = background.copy()
        frame[y : y + SQUARE, x : x + SQUARE] = (230, 60, 30)
        pixels.append(frame)
        states.append((x, y))
        if t < steps:
            x, y = int(np.clip(x + 2 * (actions[t] - 1), 0, IMAGE - SQUARE)), y + 1
    n = steps + 1
    return Episode(
        pixels=np.stack(pixels),
        proprio=np.asarray(states, np.float32),
        actions=action_to_vector(actions, spaces.Discrete(3)),
        margin=np.ones(n, np.float32),
        failure=np.zeros(n, bool),
        success=np.zeros(n, bool),
        episode_id=episode_id,
    )


def square_dataset(n_episodes: int = 4, steps: int = STEPS) -> TrajectoryDataset:
    image = spaces.Box(0, 255, (IMAGE, IMAGE, 3), np.uint8)
    space = spaces.Dict({"image": image, "proprio": spaces.Box(-np.inf, np.inf, (2,), np.float32)})
    episodes = [square_episode(i, steps) for i in range(n_episodes)]
    return TrajectoryDataset(episodes, space, spaces.Discrete(3), {"env_id": "test/Square-v0"})


def tiny_model(layout: str = "cls", **overrides) -> LatentWorldModel:
    config = make_config({**TINY, **LAYOUTS[layout], **overrides})
    backbone, kwargs = backbone_from_config(config)
    return LatentWorldModel(
        backbone, config, image_shape=(IMAGE, IMAGE), proprio_size=2, action_size=3, backbone_kwargs=kwargs
    ).eval()


def randomize_head(model: LatentWorldModel) -> LatentWorldModel:
    """Give the zero-initialised output head weights, so that predictions depend on every input."""
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for param in model.predictor.head.parameters():
            param.copy_(torch.randn(param.shape, generator=generator) * 0.1)
    return model


def window(dataset: TrajectoryDataset, n: int = 4, history: int = 3):
    windows = dataset.windows(history=history)
    return PixelWindows({"all": windows}).batch("all", np.arange(n))


def latents(model: LatentWorldModel, frames: int | None = None, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(2, frames or model.history, model.n_tokens, model.latent_dim, generator=generator)


def actions(model: LatentWorldModel, steps: int | None = None) -> torch.Tensor:
    return torch.eye(3)[torch.tensor([[0, 1, 2, 1, 0, 2][: steps or model.history]] * 2)]


# ---------------------------------------------------------------------------------------------- the predictor
@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_frame_mask_is_block_causal(layout):
    model = randomize_head(tiny_model(layout))
    z, a = latents(model), actions(model)
    with torch.no_grad():
        before = model.predict_sequence(z, a)
        future = z.clone()
        future[:, -1] += 1.0
        future_actions = a.clone()
        future_actions[:, -1] = torch.tensor([1.0, 0.0, 0.0])
        after = model.predict_sequence(future, future_actions)
        past = z.clone()
        past[:, 0] += 1.0
        from_past = model.predict_sequence(past, a)
    # a later frame (or its action) cannot change the prediction made at an earlier frame ...
    torch.testing.assert_close(after[:, :-1], before[:, :-1], rtol=0, atol=0)
    assert not torch.allclose(after[:, -1], before[:, -1])
    # ... while an earlier frame informs every later prediction
    assert all(not torch.allclose(from_past[:, i], before[:, i]) for i in range(model.history))


@pytest.mark.parametrize("layout, tokens", [("cls", 1), ("patch", 4)])
def test_teacher_forcing_shapes(layout, tokens):
    model = tiny_model(layout)
    batch = window(square_dataset(1))
    B, H, T, D = 4, 3, tokens, model.embed_dim
    assert (model.n_tokens, model.latent_dim) == (T, D + 10)
    z = model.encode(batch.pixels, batch.proprio)
    assert z.shape == (B, H + 1, T, D + 10)
    assert model.predict_sequence(z[:, :-1], batch.actions).shape == (B, H, T, D + 10)
    assert model.predict(z[:, :-1], batch.actions).shape == (B, T, D + 10)
    assert model.next_visual_tokens(z[:, :-1], batch.actions).shape == (B, T, D)
    rollout = model.rollout(z[:, :-1], torch.cat([batch.actions, batch.actions[:, :2]], dim=1))
    assert rollout.shape == (B, 3, T, D + 10)
    assert model.decode(z).shape == (B, H + 1, IMAGE, IMAGE, 3) and model.decode(z).dtype == torch.uint8
    losses = compute_losses(model, batch, model.config)
    assert set(losses) == {"loss", "pred_loss", "recon_loss", "no_change"}
    assert all(value.ndim == 0 and torch.isfinite(value) for value in losses.values())
    # the visual part of a latent is the backbone's own tokens: what an HJ critic on that backbone reads
    with torch.no_grad():
        tokens_of_frames = model.backbone(batch.pixels[:, 0].permute(0, 3, 1, 2))
    torch.testing.assert_close(model.visual_tokens(z[:, 0]), tokens_of_frames)


def test_untrained_predictor_predicts_no_change():
    model = tiny_model()
    batch = window(square_dataset(1))
    z = model.encode(batch.pixels, batch.proprio)
    torch.testing.assert_close(model.predict(z[:, :-1], batch.actions), z[:, -2])
    losses = compute_losses(model, batch, model.config)
    torch.testing.assert_close(losses["pred_loss"], losses["no_change"])


def test_episode_start_is_history_copies_of_the_first_frame():
    model = tiny_model()
    z0 = latents(model, 1)[:, 0]
    z_history, a_history = model.initial_history(z0)
    assert torch.equal(z_history, z0[:, None].expand(2, 3, *z0.shape[1:])) and not a_history.any()
    # training pads windows into the same layout: frames before j become copies of frame j, their actions zero
    z = torch.arange(3.0).view(1, 3, 1, 1).expand(4, 3, 1, 2)
    padded, padded_actions = _pad_starts(z, torch.ones(4, 2, 3), 0.999, torch.Generator().manual_seed(0))
    assert padded[:, :, 0, 0].tolist() == [[1.0, 1.0, 2.0]] * 4
    assert padded_actions[:, :, 0].tolist() == [[0.0, 1.0]] * 4


def test_losses_of_a_trained_encoder_and_of_the_decoder():
    # the variance term is what keeps a trained encoder's tokens from all becoming one vector ...
    assert variance_loss(torch.ones(64, 16)) == pytest.approx(0.99)
    assert variance_loss(3 * torch.randn(64, 16, generator=torch.Generator().manual_seed(0))) == 0
    model = tiny_model(backbone="wmr", backbone_size="tiny", image_size=IMAGE)
    losses = compute_losses(model.train(), window(square_dataset(1)), model.config)
    losses["loss"].backward()
    assert losses["variance_loss"] > 0 and all(p.grad is not None for p in model.backbone.parameters())
    # ... and the pixels that differ from the background weigh 1 + recon_foreground_weight in the reconstruction
    background, images = torch.zeros(3, 4, 4), torch.zeros(1, 3, 4, 4)
    images[0, :, 0, 0] = 1.0
    config = make_config(recon_foreground_weight=5.0)
    missed_foreground = reconstruction_loss(torch.zeros(1, 3, 4, 4), images, background, config)
    missed_background = reconstruction_loss(images.flip(-1), images, background, config)
    assert missed_foreground == pytest.approx(6 / 21) and missed_background == pytest.approx(7 / 21)
    assert reconstruction_loss(images.flip(-1), images, background, make_config(recon_foreground_weight=0.0)) == 2 / 16


# ---------------------------------------------------------------------------------------------- saving
def test_save_load_gives_identical_predictions(tmp_path):
    model = randomize_head(tiny_model("patch"))
    model.proprio_encoder.set_statistics(torch.tensor([10.0, 5.0]), torch.tensor([4.0, 3.0]))
    batch = window(square_dataset(1))
    path = model.save(tmp_path / "wm")
    loaded = LatentWorldModel.load(path, backbone="dinov2_patch")
    with torch.no_grad():
        z, z_loaded = model.encode(batch.pixels, batch.proprio), loaded.encode(batch.pixels, batch.proprio)
        assert torch.equal(z, z_loaded)
        assert torch.equal(model.predict(z[:, :-1], batch.actions), loaded.predict(z[:, :-1], batch.actions))
        assert torch.equal(model.decode(z), loaded.decode(z))
    info = json.loads((path / "config.json").read_text())
    assert info["backbone"]["name"] == "dinov2_patch" and "torch" in info["versions"]
    assert info["config"]["depth"] == 1 and info["proprio_size"] == 2 and info["action_size"] == 3
    model.save(path)  # a saved model is replaced whole
    (path / "model.safetensors").write_bytes(b"not a tensor file")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        LatentWorldModel.load(path)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="is not a saved world model: refusing to replace it"):
        model.save(tmp_path / "other")


# ---------------------------------------------------------------------------------------------- training
@pytest.fixture(scope="module")
def frozen_run(tmp_path_factory):
    """A tiny run on a frozen backbone (precomputed latents), shared by the tests that read its outputs."""
    return train_world_model(square_dataset(), TINY, tmp_path_factory.mktemp("frozen"), progress_bar=False)


def test_precomputed_run_writes_model_metrics_and_figure(frozen_run):
    out = frozen_run.output_dir
    assert frozen_run.completed and frozen_run.step == 2 * 4  # 3 training episodes x 10 windows, in batches of 8
    assert (out / "rollouts.png").read_bytes()[:4] == b"\x89PNG"
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["k"]) == {"1", "5"}
    for k in ("1", "5"):
        assert {"latent_mse", "no_change_mse", "ratio_to_no_change", "psnr", "psnr_reconstruction"} <= set(metrics["k"][k])
    assert metrics["k"]["5"]["no_change_mse"] > metrics["k"]["1"]["no_change_mse"] > 0
    # every distinct image of the 4 episodes is encoded once (states the episodes share look alike), in float16
    from safetensors import safe_open

    with safe_open(str(out / "latents.safetensors"), framework="pt") as file:
        key = json.loads(file.metadata()["info"])["key"]
    cache = LatentCache.load(out / "latents.safetensors", key)
    distinct = {frame.tobytes() for frame in square_dataset().frames()["pixels"]}
    assert 40 < len(distinct) < 4 * (STEPS + 1)
    assert cache.tokens.shape == (len(distinct), 1, 16) and cache.tokens.dtype == torch.float16
    assert cache.size("train") == 30 and cache.size("val") == 10 and cache.info["dtype"] == "float16"
    assert LatentCache.load(out / "latents.safetensors", {**key, "history": 2}) is None  # other inputs: rebuilt
    loaded = LatentWorldModel.load(frozen_run.model_path)
    assert loaded.backbone_spec["sha256"] == frozen_run.model.backbone_spec["sha256"]
    # the decoder draws on the per-pixel median of the training frames: here the background without the square
    expected = np.linspace(20, 90, IMAGE).astype(np.uint8) / 255.0
    torch.testing.assert_close(loaded.decoder.background[2, 0], torch.tensor(expected, dtype=torch.float32))
    assert loaded.proprio_encoder.mean.shape == (2,) and loaded.proprio_encoder.std.min() > 1


def test_a_tiny_world_model_overfits_a_tiny_dataset(tmp_path):
    dataset = square_dataset(2)
    config = {**TINY, "epochs": 40, "lr": 3e-3, "val_fraction": 0.0, "start_padding": 0.0, "eval_windows": 0}
    first = []
    result = train_world_model(dataset, config, tmp_path, progress_bar=False, callback=lambda step, logs: first.append(logs))
    final = evaluate_losses(result.model, PixelWindows({"train": dataset.windows(3)}), "train", result.model.config)
    assert final["pred_loss"] < first[0]["pred_loss"] / 10
    assert final["pred_loss"] < 0.2 * final["no_change"]


def test_images_only_model_on_a_dataset_with_proprioception(tmp_path):
    """proprio_embed_dim 0 (the paper's Dubins setting) ignores the dataset's proprioception, as the shield must."""
    config = {**TINY, "epochs": 1, "proprio_embed_dim": 0, "val_fraction": 0.0, "eval_windows": 2}
    model = train_world_model(square_dataset(2), config, tmp_path, progress_bar=False).model
    assert model.proprio_encoder is None and model.proprio_size == 0
    assert model.latent_dim == model.embed_dim
    z = model.encode(torch.zeros(1, IMAGE, IMAGE, 3, dtype=torch.uint8))
    assert z.shape == (1, model.n_tokens, model.embed_dim)


def test_resume_continues_from_the_same_step(tmp_path):
    dataset = square_dataset()
    config = {**TINY, "dropout": 0.1, "start_padding": 0.5, "eval_windows": 0, "epochs": 3}
    whole = train_world_model(dataset, config, tmp_path / "whole", progress_bar=False)

    def interrupt(step, logs):
        if step == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_world_model(dataset, config, tmp_path / "cut", progress_bar=False, callback=interrupt)
    with pytest.raises(ValueError, match="holds a checkpoint: pass resume=True"):
        train_world_model(dataset, config, tmp_path / "cut", progress_bar=False)
    resumed = train_world_model(dataset, config, tmp_path / "cut", resume=True, progress_bar=False)
    assert (resumed.start_step, resumed.step) == (4, whole.step)  # the last checkpoint before the interruption
    for key, value in whole.model.state_dict().items():
        assert torch.equal(value, resumed.model.state_dict()[key]), key
    with pytest.raises(ValueError, match=r"trained with a frozen scratch_cnn .* this run has a frozen scratch_vit"):
        train_world_model(dataset, config, tmp_path / "cut", backbone="scratch_vit", resume=True, progress_bar=False)
    with pytest.raises(ValueError, match=r"another config \(depth: 1 -> 2"):
        train_world_model(dataset, {**config, "depth": 2}, tmp_path / "cut", resume=True, progress_bar=False)
    assert "depth: 1" in (tmp_path / "cut" / "config.yml").read_text()  # a refused run leaves the record alone


# ---------------------------------------------------------------------------------------------- WM-R
@pytest.fixture(scope="module")
def wmr_run(tmp_path_factory):
    config = {**TINY, "backbone": "wmr", "epochs": 1, "eval_windows": 0}
    return train_world_model(square_dataset(), config, tmp_path_factory.mktemp("wmr"), progress_bar=False)


def test_wmr_trains_its_encoder_and_loads_as_a_registry_backbone(wmr_run, tmp_path):
    model, batch = wmr_run.model, window(square_dataset(1))
    images = batch.pixels[:, 0].permute(0, 3, 1, 2)
    torch.manual_seed(0)
    untrained = make_backbone("wmr", size="tiny", image_size=IMAGE).eval()
    assert model.trains_encoder and not wmr_run.model_path.joinpath("../latents.safetensors").exists()
    assert not torch.equal(untrained(images), model.backbone(images))  # end to end: the encoder was trained
    file = model.export_encoder(tmp_path / "wmr.safetensors")
    for weights in (wmr_run.model_path, str(file)):
        backbone = make_backbone("wmr", size="tiny", weights=weights).eval()
        assert backbone.image_size == IMAGE
        with torch.no_grad():
            assert torch.equal(backbone(images), model.backbone(images))
    with pytest.raises(ValueError, match="holds a WM-R of size 'tiny'; pass size='tiny'"):
        make_backbone("wmr", weights=wmr_run.model_path)
    with pytest.raises(ValueError, match=r"trained at 32 px.*pass image_size=32"):
        make_backbone("wmr", size="tiny", image_size=64, weights=wmr_run.model_path)
    with pytest.raises(ValueError, match="wmr has no published weights"):
        make_backbone("wmr", pretrained=True)
    with pytest.raises(FileNotFoundError, match=r"without encoder\.safetensors"):
        make_backbone("wmr", weights=tmp_path)


def test_wmr_backbone_in_an_hj_critic(wmr_run, tmp_path):
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_hjsafe import HJDQN

    env = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=1, env_kwargs={"image_size": IMAGE})
    weights = {"size": "tiny", "weights": str(wmr_run.model_path)}
    critic = HJDQN("CnnPolicy", env, backbone="wmr", backbone_kwargs=weights, buffer_size=100, policy_kwargs={"net_arch": [8]})
    wmr_run.model.check_backbone(critic.backbone_spec)  # the world model and the critic share one encoder
    critic.save(tmp_path / "critic.zip")
    loaded = HJDQN.load(tmp_path / "critic.zip")  # rebuilt from the spec, then the saved weights: no world model needed
    obs = env.reset()
    assert torch.equal(
        critic.q_net(torch.as_tensor(critic.encode_observation(obs))),
        loaded.q_net(torch.as_tensor(loaded.encode_observation(obs))),
    )


# ---------------------------------------------------------------------------------------------- bad input
def test_bad_input_gets_a_clear_error(frozen_run):
    model = frozen_run.model
    z, a = latents(model), actions(model)
    with pytest.raises(ValueError, match=r"holds 2 frames, but this world model has history length H=3.*initial_history"):
        model.predict(z[:, :2], a[:, :2])
    with pytest.raises(ValueError, match=r"action vectors of size 2, expected 3 \(frameskip 1 x the env's action vector"):
        model.predict(z, a[..., :2])
    with pytest.raises(ValueError, match="actions must hold at least H=3 steps"):
        model.rollout(z, a[:, :2])
    with pytest.raises(ValueError, match="needs proprioception"):
        model.encode(torch.zeros(1, IMAGE, IMAGE, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"proprio must have shape \(1, 2\)"):
        model.encode(torch.zeros(1, IMAGE, IMAGE, 3, dtype=torch.uint8), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="pixels must be images"):
        model.encode_visual(torch.zeros(IMAGE, IMAGE, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"trained on a frozen scratch_cnn .*not on backbone 'r3m'"):
        LatentWorldModel.load(frozen_run.model_path, backbone="r3m")
    other = make_backbone("scratch_cnn", size="tiny", image_size=IMAGE)
    with pytest.raises(ValueError, match=r"the encoder given differs \(world model vs given: sha256: "):
        model.check_backbone(other)
    with pytest.raises(ValueError, match="frozen backbone 'scratch_cnn', not WM-R"):
        make_backbone("wmr", size="tiny", weights=frozen_run.model_path)


def test_bad_datasets_and_configs_get_a_clear_error(tmp_path):
    dataset = square_dataset(2)
    dataset.observation_space = spaces.Box(-1.0, 1.0, (3,), np.float32)  # as a dataset of state observations
    with pytest.raises(ValueError, match=r"cannot train a world model on the dataset of test/Square-v0: .*needs images"):
        train_world_model(dataset, TINY, tmp_path)
    with pytest.raises(TypeError, match="must be a TrajectoryDataset or the folder of one"):
        train_world_model([1, 2], TINY, tmp_path)
    with pytest.raises(ValueError, match=r"windows lack \['pixels'\]"):
        window_batch({"actions": torch.zeros(1, 3, 3)})
    with pytest.raises(ValueError, match=r"unknown world-model config key\(s\) 'histroy' \(did you mean 'history'\?\)"):
        make_config({"histroy": 3})
    with pytest.raises(ValueError, match=r"unknown preset 'gpu'; valid presets: \['cpu', 'dino_wm'\]"):
        make_config(preset="gpu")
    with pytest.raises(ValueError, match="precompute=true caches the tokens of a frozen encoder"):
        make_config(backbone="wmr", precompute=True)
    with pytest.raises(ValueError, match="history must be an int >= 1, got 0"):
        make_config(history=0)
    with pytest.raises(ValueError, match="start_padding must be in"):
        make_config(start_padding=1.5)
    (tmp_path / "list.yml").write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="must hold a mapping of world-model config keys"):
        load_config(tmp_path / "list.yml")


def test_config_presets_and_default_file():
    default = load_config()
    assert default.preset == "cpu" and default.history == 3 and default.backbone == "wmr" and default.uses_cache is False
    dino = make_config(preset="dino_wm", backbone="dinov2_patch")
    assert (dino.depth, dino.heads, dino.dim_head, dino.mlp_dim, dino.epochs) == (6, 16, 64, 2048, 100)
    assert dino.uses_cache and not dino.trains_encoder
    assert make_config(backbone="wmr", backbone_weights="runs/wm").trains_encoder is False


def test_cli_train_wm(tmp_path, capsys):
    from sb3_hjsafe.cli import main
    from sb3_hjsafe.data import collect_dataset

    data = collect_dataset(
        tmp_path / "data",
        n_episodes=2,
        max_episode_steps=8,
        env_kwargs={"image_size": IMAGE},
        chunk_size=2,
        progress_bar=False,
    )
    config = tmp_path / "wm.yml"
    config.write_text("\n".join(f"{key}: {json.dumps(value)}" for key, value in {**TINY, "val_fraction": 0.5}.items()))
    args = ["train-wm", "--dataset", str(data), "--config", str(config), "--output", str(tmp_path / "wm")]
    assert main([*args, "--backbone", "scratch_cnn"]) == 0
    assert "saved" in capsys.readouterr().out
    assert LatentWorldModel.load(tmp_path / "wm" / "model").proprio_size == 3  # Dubins: x, y, theta
    assert main(args) == 2
    assert "pass resume=True (--resume)" in capsys.readouterr().err
    assert main([*args, "--resume"]) == 0
