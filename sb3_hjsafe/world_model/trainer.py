"""Training a latent world model on a trajectory dataset: teacher forcing, checkpoints, resume, metrics, figure.

:func:`train_world_model` splits the dataset by episode, trains for ``config.epochs`` passes over the training
windows with AdamW (tqdm progress bar, tensorboard scalars ``train/*`` and ``val/*``), and writes into
``output_dir``:

* ``config.yml``: the resolved config; ``checkpoint.safetensors``: the latest checkpoint (model, optimizer, random
  states, step; written atomically every ``checkpoint_every`` steps and after every epoch);
* ``latents.safetensors``: the cached tokens (precomputed-latent mode);
* ``model/``: the trained :class:`~sb3_hjsafe.world_model.LatentWorldModel`; ``metrics.json`` and
  ``rollouts.png``: k-step open-loop metrics and the decoded rollouts on validation episodes.

Run again on the same ``output_dir`` with ``resume=True``, it continues from the checkpoint's step with the same
batches and random draws as an uninterrupted run. The batch order of an epoch is a function of the seed and
the epoch, so it needs no state; the random generators are saved in the checkpoint.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
import yaml
from torch.utils.data import Dataset
from tqdm.auto import tqdm

from sb3_hjsafe.backbones.spec import BackboneSpec
from sb3_hjsafe.common.utils import (
    atomic_path,
    package_versions,
    read_safetensors,
    write_json_atomic,
    write_text_atomic,
)
from sb3_hjsafe.world_model.config import WorldModelConfig, config_changes, load_config
from sb3_hjsafe.world_model.figures import plot_rollouts
from sb3_hjsafe.world_model.metrics import evaluation_indices, rollout_metrics
from sb3_hjsafe.world_model.model import LatentWorldModel, backbone_from_config
from sb3_hjsafe.world_model.windows import LatentCache, PixelWindows, WindowBatch, WindowSource

CHECKPOINT_FILE = "checkpoint.safetensors"
CHECKPOINT_FORMAT = "sb3_hjsafe.world_model.checkpoint"
CACHE_FILE = "latents.safetensors"
#: a pixel is foreground when a channel differs from the background by more than this (values in [0, 1])
FOREGROUND_THRESHOLD = 0.1

#: ``callback(step, logs)``; returning ``False`` stops training after a checkpoint
Callback = Callable[[int, dict[str, float]], "bool | None"]


@dataclass
class TrainResult:
    """What a training run produced.

    :param model: the world model (trained as far as the run went).
    :param output_dir: the run's folder.
    :param model_path: the saved model's folder (``None`` when a callback stopped the run early).
    :param metrics: the k-step metrics (``None`` without validation windows, or when stopped early).
    :param start_step: the step the run started from (a resumed run: the checkpoint's).
    :param step: the step it ended at.
    :param completed: whether every epoch ran.
    """

    model: LatentWorldModel
    output_dir: Path
    model_path: Path | None
    metrics: dict[str, Any] | None
    start_step: int
    step: int
    completed: bool


# ---------------------------------------------------------------------- the dataset
def _open_dataset(dataset: Any) -> Any:
    from sb3_hjsafe.data import TrajectoryDataset

    if isinstance(dataset, str | Path):
        return TrajectoryDataset.open(dataset)
    if not isinstance(dataset, TrajectoryDataset):
        raise TypeError(f"dataset must be a TrajectoryDataset or the folder of one, got {type(dataset).__name__}")
    return dataset


def _check_images(dataset: Any) -> None:
    from sb3_hjsafe.data import image_key

    try:
        image_key(dataset.observation_space)
    except ValueError as error:
        where = getattr(dataset, "env_id", None) or type(dataset).__name__
        raise ValueError(f"cannot train a world model on the dataset of {where}: {error}") from error


def _split(dataset: Any, config: WorldModelConfig) -> tuple[list[int], list[int]]:
    from sb3_hjsafe.data import split_episodes

    ids = [int(i) for i in dataset.episode_ids]
    if config.val_fraction == 0:
        return ids, []
    return split_episodes(ids, config.val_fraction, config.seed)


def _layout(windows: Dataset, config: WorldModelConfig) -> tuple[tuple[int, int], int, int]:
    batch = PixelWindows({"train": windows}).batch("train", np.arange(1))
    frames = config.history + 1
    if batch.pixels.shape[1] != frames:
        raise ValueError(f"windows hold {batch.pixels.shape[1]} frames; history H={config.history} needs {frames}")
    # proprio_embed_dim 0 trains on images alone (the paper's Dubins setting), whatever the dataset holds
    proprio = 0 if batch.proprio is None or config.proprio_embed_dim == 0 else batch.proprio.shape[-1]
    return (batch.pixels.shape[2], batch.pixels.shape[3]), proprio, batch.actions.shape[-1]


# ---------------------------------------------------------------------- one step
def _pad_starts(
    z: torch.Tensor, actions: torch.Tensor, fraction: float, generator: torch.Generator
) -> tuple[torch.Tensor, ...]:
    """Turn some windows into episode starts: their first ``j`` frames become copies of frame ``j``, zero actions."""
    batch, frames = z.shape[:2]
    history = frames - 1
    chosen = torch.rand(batch, generator=generator) < fraction
    pad = torch.where(chosen, torch.randint(1, history, (batch,), generator=generator), 0).to(z.device)
    positions = torch.arange(frames, device=z.device)
    index = torch.maximum(positions[None], pad[:, None])
    z = torch.take_along_dim(z, index[:, :, None, None], dim=1)
    return z, actions * (positions[None, :history] >= pad[:, None]).unsqueeze(-1)


def compute_losses(
    model: LatentWorldModel, batch: WindowBatch, config: WorldModelConfig, generator: torch.Generator | None = None
) -> dict[str, torch.Tensor]:
    """The training losses of a batch of windows.

    ``pred_loss``: the latent consistency loss, the MSE between the predictions of frames ``1..H`` (teacher
    forcing) and their encodings, over the visual and proprioception dims (the action dims are not predicted);
    the targets are detached. ``recon_loss``: the decoder's MSE on the frames, from detached tokens unless the
    encoder is trained (WM-R), where it keeps the latent from collapsing. ``no_change``: the MSE of predicting
    each frame's latent for the next one.

    :param model: the world model.
    :param batch: windows of ``H + 1`` frames.
    :param config: the training config (``recon_weight``, ``recon_foreground_weight``, ``variance_weight``,
        ``start_padding``).
    :param generator: draws the start-of-episode padding; ``None`` (evaluation) pads nothing.
    """
    device = model.device
    visual = batch.visual.to(device) if batch.visual is not None else model.encode_visual(batch.pixels)
    z = model.latent(visual, model.proprio_of(batch.proprio))
    actions = batch.actions.to(device)
    if generator is not None and config.start_padding > 0 and model.history > 1:
        z, actions = _pad_starts(z, actions, config.start_padding, generator)
    target = z[:, 1:].detach()
    pred_loss = F.mse_loss(model.predict_sequence(z[:, :-1], actions), target)
    # A trained encoder learns from the reconstruction of every frame it encodes (that keeps its latent from
    # collapsing); a frozen one only feeds the decoder, for which each window's newest frame is enough: over an
    # epoch every frame is the newest of some window, at a quarter of the decoding cost (H = 3).
    tokens, pixels = (visual, batch.pixels) if model.trains_encoder else (visual[:, -1:].detach(), batch.pixels[:, -1:])
    images = pixels.to(device).flatten(0, 1).permute(0, 3, 1, 2).float() / 255.0
    recon_loss = reconstruction_loss(model.decoder(tokens.flatten(0, 1)), images, model.decoder.background, config)
    losses = {
        "loss": pred_loss + config.recon_weight * recon_loss,
        "pred_loss": pred_loss,
        "recon_loss": recon_loss,
        "no_change": F.mse_loss(z[:, :-1].detach(), target),
    }
    if model.trains_encoder and config.variance_weight > 0:
        losses["variance_loss"] = variance_loss(visual)
        losses["loss"] = losses["loss"] + config.variance_weight * losses["variance_loss"]
    return losses


def reconstruction_loss(
    decoded: torch.Tensor, images: torch.Tensor, background: torch.Tensor, config: WorldModelConfig
) -> torch.Tensor:
    """The decoder's MSE, with the pixels that differ from the background weighted ``1 + recon_foreground_weight``.

    What moves (a car covering a few pixels of the frame) would otherwise hardly count next to the static scene
    (see ``docs/notes/world_models.md``).

    :param decoded: decoded images ``(N, 3, h, w)`` in [0, 1].
    :param images: the true images, same shape.
    :param background: the decoder's background ``(3, h, w)``.
    :param config: the config (``recon_foreground_weight``).
    """
    error = (decoded - images).pow(2)
    if config.recon_foreground_weight == 0:
        return error.mean()
    foreground = (images - background).abs().amax(dim=1, keepdim=True) > FOREGROUND_THRESHOLD
    weight = 1.0 + config.recon_foreground_weight * foreground.float()
    return (weight * error).sum() / (weight.sum() * error.shape[1])


def variance_loss(tokens: torch.Tensor, target_std: float = 1.0) -> torch.Tensor:
    """VICReg's variance term (Bardes et al., 2022): how far each token dimension's spread over the batch is below
    ``target_std``.

    A trained encoder needs it beside the reconstruction loss: the prediction loss pulls the latents of
    consecutive frames together, and the decoder still reconstructs from differences that have shrunk to a tiny
    fraction of the latent's scale, which no critic reading the latent could use (``docs/notes/world_models.md``).

    :param tokens: visual tokens ``(..., D)`` of a batch of frames.
    :param target_std: the spread each dimension is kept at or above.
    """
    flat = tokens.reshape(-1, tokens.shape[-1])
    return F.relu(target_std - torch.sqrt(flat.var(0) + 1e-4)).mean()


def make_optimizer(model: LatentWorldModel, config: WorldModelConfig) -> torch.optim.AdamW:
    """AdamW with one learning rate for the predictor and the action/proprio encoders, one for the decoder, and
    one for a trained visual encoder.

    :param model: the world model.
    :param config: the config (``lr``, ``decoder_lr``, ``encoder_lr``, ``weight_decay``).
    """
    dynamics = [p for name, p in model.named_parameters() if not name.startswith(("backbone.", "decoder."))]
    groups = [{"params": dynamics, "lr": config.lr}, {"params": list(model.decoder.parameters()), "lr": config.decoder_lr}]
    if model.trains_encoder:
        groups.append({"params": list(model.backbone.parameters()), "lr": config.encoder_lr})
    return torch.optim.AdamW(groups, weight_decay=config.weight_decay)


@torch.no_grad()
def evaluate_losses(model: LatentWorldModel, source: WindowSource, split: str, config: WorldModelConfig) -> dict[str, float]:
    """Mean losses over (up to ``config.val_windows``) windows of a split, without padding or dropout.

    :param model: the world model.
    :param source: the windows.
    :param split: the split to score.
    :param config: the config.
    """
    model.eval()
    indices = evaluation_indices(source.size(split), config.val_windows)
    sums: dict[str, float] = {}
    for start in range(0, len(indices), config.batch_size):
        rows = indices[start : start + config.batch_size]
        for name, value in compute_losses(model, source.batch(split, rows), config).items():
            sums[name] = sums.get(name, 0.0) + float(value) * len(rows)
    return {name: value / len(indices) for name, value in sums.items()}


# ---------------------------------------------------------------------- checkpoints
def _checkpoint_tensors(model: LatentWorldModel, optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    state = model.state_dict() if model.trains_encoder else model.head_state_dict()
    tensors = {f"model/{key}": value.detach().cpu().contiguous().clone() for key, value in state.items()}
    saved = optimizer.state_dict()
    numbers: dict[str, dict[str, Any]] = {}
    for param, entries in saved["state"].items():
        for name, value in entries.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optim/{param}/{name}"] = value.detach().cpu().contiguous().clone()
            else:
                numbers.setdefault(str(param), {})[name] = value
    return tensors, {"param_groups": saved["param_groups"], "numbers": numbers}


def save_checkpoint(
    path: Path, model: LatentWorldModel, optimizer: torch.optim.Optimizer, generator: torch.Generator, step: int
) -> None:
    """Write a checkpoint (model, optimizer, random states, step) as one safetensors file, atomically.

    :param path: the file.
    :param model: the world model.
    :param optimizer: its optimizer.
    :param generator: the start-padding generator.
    :param step: gradient steps done.
    """
    from safetensors.torch import save_file

    tensors, optimizer_info = _checkpoint_tensors(model, optimizer)
    tensors["rng/torch"], tensors["rng/padding"] = torch.get_rng_state(), generator.get_state()
    metadata = {
        "format": CHECKPOINT_FORMAT,
        "step": str(step),
        "config": json.dumps(model.config.to_dict()),
        "backbone": json.dumps(model.backbone_spec.to_dict(), default=str),
        "optimizer": json.dumps(optimizer_info),
        "versions": json.dumps(package_versions()),
    }
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)


def _read_checkpoint(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    tensors, metadata = read_safetensors(path, "checkpoint")
    if metadata.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a world-model checkpoint (format {metadata.get('format')!r})")
    return tensors, metadata


def _check_checkpoint_backbone(path: Path, saved: Mapping[str, Any], model: LatentWorldModel) -> None:
    ours = model.backbone_spec
    # A trained encoder's checksum changes with every step: the checkpoint restores it.
    clashes = ours.differences(saved, weights=not model.trains_encoder, fields=("name", "size", "image_size", "finetune"))
    if clashes:
        raise ValueError(
            f"the checkpoint {path} was trained with a {BackboneSpec.from_dict(saved).describe()}, but this run has a "
            f"{ours.describe()} (this run vs checkpoint: {', '.join(clashes)}): resume with the checkpoint's backbone, "
            "or use another output folder"
        )


def load_checkpoint(path: Path, model: LatentWorldModel, optimizer: torch.optim.Optimizer, generator: torch.Generator) -> int:
    """Restore a checkpoint into a run built from the same config and backbone; refuse any other.

    :param path: the checkpoint file.
    :param model: the run's world model.
    :param optimizer: its optimizer.
    :param generator: the start-padding generator.
    :return: the checkpoint's step.
    """
    from sb3_hjsafe.backbones.weights import load_state_strict

    tensors, metadata = _read_checkpoint(path)
    _check_checkpoint_backbone(path, json.loads(metadata["backbone"]), model)
    changes = config_changes(json.loads(metadata["config"]), model.config)
    if changes:
        raise ValueError(
            f"the checkpoint {path} was trained with another config ({'; '.join(changes)}): resume with its config"
        )
    state = {key[len("model/") :]: value for key, value in tensors.items() if key.startswith("model/")}
    if not model.trains_encoder:  # a frozen backbone is not checkpointed: it is the run's own (checksum checked above)
        state.update({f"backbone.{key}": value for key, value in model.backbone.state_dict().items()})
    load_state_strict(model, state, f"the world model of the checkpoint {path}")
    info = json.loads(metadata["optimizer"])
    per_param: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if key.startswith("optim/"):
            _, param, name = key.split("/", 2)
            per_param.setdefault(int(param), {})[name] = value
    for param, entries in info["numbers"].items():
        per_param.setdefault(int(param), {}).update(entries)
    groups = [{**group, "betas": tuple(group["betas"])} if "betas" in group else group for group in info["param_groups"]]
    optimizer.load_state_dict({"state": per_param, "param_groups": groups})
    torch.set_rng_state(tensors["rng/torch"])
    generator.set_state(tensors["rng/padding"])
    return int(metadata["step"])


# ---------------------------------------------------------------------- the run
def _cache_key(model: LatentWorldModel, config: WorldModelConfig, dataset: Any, ids: Mapping[str, list]) -> dict[str, Any]:
    spec = model.backbone_spec
    return {
        "backbone": {key: spec[key] for key in ("name", "size", "image_size", "builder_kwargs", "sha256")},
        "env_id": getattr(dataset, "env_id", None),
        "history": config.history,
        "frameskip": config.frameskip,
        "latent_dtype": config.latent_dtype,
        "episodes": {split: [str(i) for i in split_ids] for split, split_ids in ids.items()},
    }


def _window_source(
    model: LatentWorldModel,
    config: WorldModelConfig,
    dataset: Any,
    splits: Mapping[str, Dataset],
    ids: Mapping[str, list],
    output_dir: Path,
    progress_bar: bool,
) -> WindowSource:
    if not config.uses_cache:
        return PixelWindows(splits)
    key = _cache_key(model, config, dataset, ids)
    cache = LatentCache.load(output_dir / CACHE_FILE, key)
    if cache is None:
        cache = LatentCache.build(model.backbone, splits, latent_dtype=config.latent_dtype, key=key, progress_bar=progress_bar)
        cache.save(output_dir / CACHE_FILE)
    return cache


def _set_statistics(model: LatentWorldModel, source: WindowSource) -> None:
    stats = source.statistics("train")
    if model.proprio_encoder is not None and stats["proprio"] is not None:
        model.proprio_encoder.set_statistics(*stats["proprio"])
    if stats["actions"] is not None:
        model.action_encoder.set_statistics(*stats["actions"])
    model.decoder.set_background(stats["background"].to(model.device))


def _log(writer: Any, prefix: str, values: Mapping[str, float], step: int) -> None:
    for name, value in values.items():
        writer.add_scalar(f"{prefix}/{name}", value, step)


def _final_outputs(
    model: LatentWorldModel, dataset: Any, ids: list, split: str, config: WorldModelConfig, output_dir: Path
) -> dict | None:
    if config.eval_windows == 0 or not ids:
        return None
    try:
        windows = dataset.windows(
            history=config.history + max(config.eval_horizons) - 1, frameskip=config.frameskip, episodes=ids
        )
    except ValueError as error:  # episodes too short for the longest horizon
        write_json_atomic(output_dir / "metrics.json", {"skipped": str(error)})
        return None
    metrics, examples = rollout_metrics(
        model,
        windows,
        config.eval_horizons,
        max_windows=config.eval_windows,
        batch_size=config.batch_size,
        examples=config.figure_examples,
    )
    metrics.update(backbone=model.backbone_spec["name"], episodes=split)
    write_json_atomic(output_dir / "metrics.json", metrics)
    if examples:
        title = f"{model.backbone_spec['name']}: {max(config.eval_horizons)}-step open-loop rollouts ({split} episodes)"
        plot_rollouts(examples, output_dir / "rollouts.png", title)
    return metrics


def train_world_model(
    dataset: Any,
    config: WorldModelConfig | Mapping[str, Any] | str | Path | None = None,
    output_dir: str | Path = "runs/world_model",
    *,
    backbone: str | None = None,
    resume: bool = False,
    device: str = "cpu",
    progress_bar: bool = True,
    callback: Callback | None = None,
) -> TrainResult:
    """Train a latent world model on a dataset's windows (see the module docstring for what is written).

    :param dataset: a :class:`~sb3_hjsafe.data.TrajectoryDataset`, or the folder of one.
    :param config: a config, a mapping of its fields, a YAML file, or ``None`` for ``zoo_configs/world_model.yml``.
    :param output_dir: the run's folder.
    :param backbone: overrides the config's backbone name.
    :param resume: continue from the checkpoint in ``output_dir`` (without it, a checkpoint there is an error).
    :param device: torch device.
    :param progress_bar: show progress bars.
    :param callback: called after every step with ``(step, losses)``; returning ``False`` stops after a checkpoint.
    :return: the model, where it was saved, its metrics and the steps run.
    """
    config = load_config(config, **({"backbone": backbone} if backbone is not None else {}))
    dataset = _open_dataset(dataset)
    _check_images(dataset)
    output_dir = Path(output_dir)
    checkpoint = output_dir / CHECKPOINT_FILE
    if checkpoint.is_file() and not resume:
        raise ValueError(
            f"{output_dir} holds a checkpoint: pass resume=True (--resume) to continue it, or another output folder"
        )
    train_ids, val_ids = _split(dataset, config)
    ids = {"train": train_ids, "val": val_ids}
    splits = {"train": dataset.windows(history=config.history, frameskip=config.frameskip, episodes=train_ids)}
    if val_ids:
        try:
            splits["val"] = dataset.windows(history=config.history, frameskip=config.frameskip, episodes=val_ids)
        except ValueError:  # validation episodes too short for a window: train without validation losses
            pass
    image_shape, proprio_size, action_size = _layout(splits["train"], config)
    torch.manual_seed(config.seed)
    module, kwargs = backbone_from_config(config)
    model = LatentWorldModel(
        module,
        config,
        image_shape=image_shape,
        proprio_size=proprio_size,
        action_size=action_size,
        backbone_kwargs=kwargs,
        env_id=getattr(dataset, "env_id", None),
    ).to(device)
    output_dir.mkdir(parents=True, exist_ok=True)
    source = _window_source(model, config, dataset, splits, ids, output_dir, progress_bar)
    _set_statistics(model, source)
    optimizer = make_optimizer(model, config)
    generator = torch.Generator().manual_seed(config.seed)
    start = load_checkpoint(checkpoint, model, optimizer, generator) if checkpoint.is_file() else 0
    write_text_atomic(output_dir / "config.yml", yaml.safe_dump(config.to_dict(), sort_keys=False))
    step, completed = _train_loop(model, optimizer, generator, source, config, output_dir, start, progress_bar, callback)
    if not completed:
        return TrainResult(model, output_dir, None, None, start, step, False)
    model_path = model.save(output_dir / "model")
    split = "validation" if val_ids else "training"
    metrics = _final_outputs(model, dataset, val_ids or train_ids, split, config, output_dir)
    return TrainResult(model, output_dir, model_path, metrics, start, step, True)


def _train_loop(
    model: LatentWorldModel,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    source: WindowSource,
    config: WorldModelConfig,
    output_dir: Path,
    start: int,
    progress_bar: bool,
    callback: Callback | None,
) -> tuple[int, bool]:
    from torch.utils.tensorboard import SummaryWriter

    n_train = source.size("train")
    per_epoch = math.ceil(n_train / config.batch_size)
    total, step = config.epochs * per_epoch, start
    checkpoint = output_dir / CHECKPOINT_FILE
    params = [p for group in optimizer.param_groups for p in group["params"]]
    writer = SummaryWriter(str(output_dir / "tensorboard"), purge_step=start if start else None)
    bar = tqdm(total=total, initial=start, desc="training world model", unit="step", disable=not progress_bar)
    try:
        while step < total:
            epoch, offset = divmod(step, per_epoch)
            order = np.random.default_rng([config.seed, epoch]).permutation(n_train)
            for index in range(offset, per_epoch):
                model.train()
                logs = compute_losses(
                    model, source.batch("train", order[index * config.batch_size :][: config.batch_size]), config, generator
                )
                optimizer.zero_grad(set_to_none=True)
                logs["loss"].backward()
                if config.grad_clip:
                    torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
                optimizer.step()
                step += 1
                values = {name: float(value.detach()) for name, value in logs.items()}
                bar.update()
                bar.set_postfix(loss=f"{values['pred_loss']:.4g}", no_change=f"{values['no_change']:.4g}")
                if step % config.log_every == 0:
                    _log(writer, "train", values, step)
                if callback is not None and callback(step, values) is False:
                    save_checkpoint(checkpoint, model, optimizer, generator, step)
                    return step, False
                if step % config.checkpoint_every == 0 and index + 1 < per_epoch:
                    save_checkpoint(checkpoint, model, optimizer, generator, step)
            if source.size("val"):
                _log(writer, "val", evaluate_losses(model, source, "val", config), step)
            save_checkpoint(checkpoint, model, optimizer, generator, step)
    finally:
        bar.close()
        writer.close()
    return step, True
