"""Training a failure classifier on a collected dataset: episode-level split, early stopping, checkpoints, resume.

The held-out episodes (:func:`~sb3_hjsafe.data.split_episodes`: whole episodes, never frames of one episode on
both sides) decide when to stop: training ends when their hinge loss has not improved for ``patience`` epochs,
and the classifier of the best epoch is kept. Batches are class-balanced: half non-failure, half failure frames
(the rarer class is drawn again once it runs out).

With a frozen backbone every frame is encoded once, in batches, before training (float16 where the rounding is
negligible, see :mod:`sb3_hjsafe.backbones.encoding`) and a gradient step is the head alone. A fine-tuned (or
from-scratch) backbone encodes each batch and learns at ``backbone_lr`` in its own optimizer parameter group.

A run writes into its output folder, each file atomically:

* ``classifier.safetensors``: the best classifier (:meth:`FailureClassifier.load` reads it);
* ``checkpoint.safetensors``: the state after the last finished epoch (trainable weights, optimizer, early
  stopping); a run started again on the same folder and config resumes from it (a larger ``n_epochs`` extends
  a finished run that did not stop early);
* ``metrics.json``: the probing metrics on the held-out episodes (the input of :func:`probe_table` and
  :func:`accuracy_scatter`); ``history.json``, ``config.yml``, ``split.json``, ``versions.json``;
* ``tb/``: TensorBoard scalars (``train/loss``, ``train/hinge``, ``train/penalty``, ``val/loss``,
  ``val/correlation``, ``val/failure_accuracy``, ``val/non_failure_accuracy``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import yaml
from tqdm.auto import tqdm

from sb3_hjsafe.backbones import Backbone, backbone_param_groups, make_backbone
from sb3_hjsafe.backbones.encoding import encode_images, resolve_latent_dtype
from sb3_hjsafe.classifier.config import ClassifierConfig, config_from_entry, load_classifier_config
from sb3_hjsafe.classifier.losses import classifier_loss, hinge_loss
from sb3_hjsafe.classifier.metrics import probe_metrics
from sb3_hjsafe.classifier.model import FailureClassifier
from sb3_hjsafe.common.utils import (
    atomic_path,
    package_versions,
    read_safetensors,
    write_json_atomic,
    write_text_atomic,
)

if TYPE_CHECKING:
    from sb3_hjsafe.data import TrajectoryDataset

#: held-out frames of a class below which the metrics are flagged as unreliable
FEW_HELD_OUT = 10
CLASSIFIER_FILE, CHECKPOINT_FILE, METRICS_FILE = "classifier.safetensors", "checkpoint.safetensors", "metrics.json"


# ---------------------------------------------------------------------------------------------- data
@dataclass
class _Frames:
    """The arrays of a dataset a classifier trains on, checked."""

    pixels: np.ndarray
    proprio: np.ndarray | None
    failure: np.ndarray
    margin: np.ndarray | None
    episode_id: np.ndarray

    def inputs(self, rows: np.ndarray, latents: np.ndarray | None = None) -> Any:
        """Observations of ``rows`` as :meth:`FailureClassifier.predict_margin` takes them (with ``latents``: the
        latents of those rows, as :meth:`FailureClassifier.latent_margin` takes them)."""
        image = self.pixels[rows] if latents is None else latents[rows]
        return image if self.proprio is None else {"image": image, "proprio": self.proprio[rows]}


def margins_of(
    classifier: FailureClassifier, frames: _Frames, rows: np.ndarray, latents: np.ndarray | None, batch_size: int
) -> np.ndarray:
    """``h`` of the frames ``rows``: from their cached latents with a frozen backbone (``latents``), else their pixels.

    With a partially fine-tuned backbone, ``latents`` are the frozen trunk's outputs: the trained blocks run on them.
    """
    if latents is not None and classifier.finetune_blocks is not None:
        device, parts = classifier.backbone.pixel_mean.device, []
        with torch.no_grad(), classifier.backbone.evaluating():
            for start in range(0, len(rows), batch_size):
                hidden = torch.as_tensor(latents[rows[start : start + batch_size]], device=device)
                parts.append(classifier.encode_trunk_outputs(hidden).cpu().numpy())
        tokens = np.concatenate(parts)
        inputs = tokens if frames.proprio is None else {"image": tokens, "proprio": frames.proprio[rows]}
        return classifier.latent_margin(inputs, batch_size)
    inputs = frames.inputs(rows, latents)
    if latents is None:
        return classifier.predict_margin(inputs, batch_size)
    return classifier.latent_margin(inputs, batch_size)


def _check_frames(frames: Mapping[str, Any], use_proprio: bool | str) -> _Frames:
    missing = [key for key in ("pixels", "failure", "margin", "episode_id") if key not in frames]
    if missing:
        raise ValueError(f"the dataset's frames lack {missing}; they have {sorted(frames)}")
    pixels, failure = np.asarray(frames["pixels"]), np.asarray(frames["failure"])
    if pixels.dtype != np.uint8 or pixels.ndim != 4 or pixels.shape[-1] != 3:
        raise ValueError(f"pixels must be uint8 (N, H, W, 3), got {pixels.dtype} {pixels.shape}")
    n = len(pixels)
    if failure.dtype != np.bool_ or failure.shape != (n,):
        raise ValueError(f"failure must be bool of shape ({n},), got {failure.dtype} {failure.shape}")
    margin = np.asarray(frames["margin"], dtype=np.float32).reshape(-1)
    episode_id = np.asarray(frames["episode_id"]).reshape(-1)
    for name, array in (("margin", margin), ("episode_id", episode_id)):
        if len(array) != n:
            raise ValueError(f"{name} has {len(array)} entries for {n} frames")
    n_failure = int(failure.sum())
    if n_failure in (0, n):
        kind = "failure" if n_failure else "non-failure"
        raise ValueError(
            f"the dataset holds only {kind} states ({n} frames): a failure classifier needs both failure and "
            "non-failure frames; collect episodes that reach the failure set (e.g. more action noise) and others"
        )
    return _Frames(pixels, _proprio(frames.get("proprio"), n, use_proprio), failure, _margin(margin), episode_id)


def _margin(margin: np.ndarray) -> np.ndarray | None:
    if np.isnan(margin).all():
        return None  # the simulator gives only labels: correlations are taken with them
    if not np.isfinite(margin).all():
        raise ValueError(f"margin has {int((~np.isfinite(margin)).sum())} non-finite values among {margin.size} frames")
    return margin


def _proprio(proprio: Any, n: int, use_proprio: bool | str) -> np.ndarray | None:
    array = None if proprio is None else np.asarray(proprio, dtype=np.float32)
    present = array is not None and array.ndim == 2 and array.shape[1] > 0
    if use_proprio is False or (use_proprio == "auto" and not present):
        return None
    if array is None or not present:
        raise ValueError("use_proprio=True, but the dataset has no proprioception: set use_proprio to false or 'auto'")
    if len(array) != n:
        raise ValueError(f"proprio has {len(array)} rows for {n} frames")
    if not np.isfinite(array).all():
        raise ValueError("the dataset's proprioception contains NaN or infinite values")
    return array


def _split(frames: _Frames, config: ClassifierConfig) -> tuple[np.ndarray, np.ndarray, list[int], list[int]]:
    from sb3_hjsafe.data import split_episodes

    train_ids, val_ids = split_episodes(np.unique(frames.episode_id).tolist(), config.val_fraction, config.seed)
    train, val = np.flatnonzero(np.isin(frames.episode_id, train_ids)), np.flatnonzero(np.isin(frames.episode_id, val_ids))
    for name, rows in (("training", train), ("validation", val)):
        n_failure = int(frames.failure[rows].sum())
        if n_failure in (0, len(rows)):
            kind = "failure" if n_failure == 0 else "non-failure"
            raise ValueError(
                f"the {name} episodes ({len(rows)} frames) hold no {kind} states: the split needs both classes on each "
                f"side; change seed or val_fraction (now {config.seed}, {config.val_fraction}) or collect more episodes"
            )
    n_failure = int(frames.failure[val].sum())
    if min(n_failure, len(val) - n_failure) < FEW_HELD_OUT:
        warnings.warn(
            f"the validation episodes hold only {n_failure} failure and {len(val) - n_failure} non-failure frames: "
            f"early stopping and the probing metrics rest on fewer than {FEW_HELD_OUT} frames of one class; collect "
            "more episodes or raise val_fraction",
            stacklevel=3,
        )
    return train, val, train_ids, val_ids


# ---------------------------------------------------------------------------------------------- the model
def build_classifier(
    config: ClassifierConfig, image_shape: tuple[int, int, int], proprio_size: int | None, backbone: Backbone | None = None
) -> FailureClassifier:
    """The untrained classifier of ``config`` (initial head weights from ``config.seed``).

    :param config: the options.
    :param image_shape: raw image shape, channel-first ``(3, H, W)``.
    :param proprio_size: length of the proprioception it reads, or ``None``.
    :param backbone: a backbone module to use instead of building ``config.backbone`` (a world model's encoder).
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        weights = None
        if backbone is None:
            built = make_backbone(config.backbone, **config.backbone_kwargs)
            if not isinstance(built, Backbone):
                raise TypeError(f"backbone {config.backbone!r} built a {type(built).__name__}, not a sb3_hjsafe Backbone")
            backbone = built
        else:
            weights = "those of the module passed in (saved with the classifier)"
        return FailureClassifier(
            backbone,
            image_shape,
            proprio_size=proprio_size,
            finetune=config.finetune,
            finetune_blocks=config.finetune_blocks,
            adapter_rank=config.adapter_rank,
            backbone_kwargs=config.backbone_kwargs or {"resize": backbone.resize},
            backbone_weights=weights,
            pool=config.pool,
            proprio_dim=config.proprio_dim,
            proprio_hidden=config.proprio_hidden,
            proprio_fusion=config.proprio_fusion,
            hidden=config.hidden,
        )


def encode_frames(
    classifier: FailureClassifier, pixels: np.ndarray, dtype: str = "float32", batch_size: int = 256, progress_bar: bool = True
) -> np.ndarray:
    """Tokens ``(N, T, D)`` of channel-last frames ``(N, H, W, 3)``, encoded once by a frozen backbone.

    With a partially fine-tuned backbone (``finetune_blocks``), the outputs of its frozen trunk instead.

    :param classifier: the classifier (its backbone must be frozen, or partially fine-tuned).
    :param pixels: uint8 frames.
    :param dtype: ``"float16"`` or ``"float32"``.
    :param batch_size: frames per backbone call.
    :param progress_bar: show a progress bar.
    """
    blocks = classifier.finetune_blocks or 0
    if classifier.finetune and not blocks:
        raise ValueError("a fine-tuned backbone changes while it trains: its latents cannot be computed once")
    parts = []
    for start in tqdm(range(0, len(pixels), batch_size), desc="encoding frames", disable=not progress_bar, leave=False):
        chunk = np.ascontiguousarray(pixels[start : start + batch_size].transpose(0, 3, 1, 2))
        try:
            parts.append(encode_images(classifier.backbone, chunk, dtype, blocks))
        except ValueError as error:
            raise ValueError(f"frames {start}..{start + len(chunk) - 1}: {error}") from error
    return np.concatenate(parts)


# ---------------------------------------------------------------------------------------------- training
@dataclass
class ClassifierRun:
    """What :func:`train_classifier` returns.

    :param classifier: the classifier of the best epoch, in eval mode.
    :param path: its file.
    :param metrics: the probing metrics on the held-out episodes (also in ``metrics.json``).
    :param history: one entry per epoch (losses and held-out metrics).
    :param resumed_from_epoch: the last epoch of the checkpoint the run resumed from, ``None`` for a fresh run.
    """

    classifier: FailureClassifier
    path: Path
    metrics: dict[str, Any]
    history: list[dict[str, Any]]
    resumed_from_epoch: int | None


@dataclass
class _State:
    """What early stopping and resuming need besides the weights."""

    epoch: int = 0
    best_loss: float = math.inf
    best_epoch: int = 0
    bad_epochs: int = 0
    stopped: bool = False
    history: list[dict[str, Any]] = field(default_factory=list)


def _resolve_config(
    config: ClassifierConfig | Mapping[str, Any] | str | Path | None,
    env_id: str | None,
    backbone: str | Backbone | None,
    finetune: bool | None,
    overrides: Mapping[str, Any] | None,
) -> ClassifierConfig:
    if backbone is not None and not isinstance(backbone, str | Backbone):
        raise TypeError(f"backbone must be a registry name or a Backbone module, got {type(backbone).__name__}")
    name = backbone.cfg.name if isinstance(backbone, Backbone) else backbone
    if isinstance(config, ClassifierConfig):
        values = config.to_dict()
        if name is not None and name != values["backbone"]:
            values.update(backbone=name, backbone_kwargs={})
    elif isinstance(config, Mapping):
        values = config_from_entry(config, name).to_dict()
    else:
        values = load_classifier_config(config, env_id, name).to_dict()
    if isinstance(backbone, Backbone):
        values["backbone_kwargs"] = {}  # the module is used as it is
    if finetune is not None:
        values["finetune"] = finetune
    return ClassifierConfig.from_mapping({**values, **dict(overrides or {})})


def train_classifier(
    dataset: TrajectoryDataset | str | Path,
    config: ClassifierConfig | Mapping[str, Any] | str | Path | None = None,
    output_dir: str | Path = "runs/classifier",
    *,
    backbone: str | Backbone | None = None,
    finetune: bool | None = None,
    overrides: Mapping[str, Any] | None = None,
    device: str | torch.device = "cpu",
    progress_bar: bool = True,
    tensorboard: bool = True,
) -> ClassifierRun:
    """Train a failure classifier on a collected dataset and save the best one (see the module docstring).

    :param dataset: a :class:`~sb3_hjsafe.data.TrajectoryDataset` or its folder.
    :param config: a :class:`ClassifierConfig`, a mapping of its options, or a YAML file keyed by env id
        (default: ``zoo_configs/classifier.yml``; the dataset's env id picks the entry).
    :param output_dir: where the run writes (and resumes from).
    :param backbone: a registry name (replaces the config's backbone and its kwargs) or a backbone module (a
        world model's WM-R encoder; frozen, or trained in place with ``finetune``).
    :param finetune: replaces the config's ``finetune``.
    :param overrides: further options replacing the config's.
    :param device: torch device.
    :param progress_bar: show progress bars.
    :param tensorboard: write TensorBoard scalars into ``<output_dir>/tb``.
    :return: the best classifier, its path, its held-out metrics and the history.
    """
    if isinstance(dataset, str | Path):
        from sb3_hjsafe.data import TrajectoryDataset

        dataset = TrajectoryDataset.open(dataset)
    env_id = getattr(dataset, "env_id", None)
    cfg = _resolve_config(config, env_id, backbone, finetune, overrides)
    frames = _check_frames(dataset.frames(), cfg.use_proprio)
    train_rows, val_rows, train_ids, val_ids = _split(frames, cfg)
    _, height, width, _ = frames.pixels.shape
    proprio_size = None if frames.proprio is None else frames.proprio.shape[1]
    classifier = build_classifier(cfg, (3, height, width), proprio_size, backbone if isinstance(backbone, Backbone) else None)
    classifier.to(device)
    optimizer = _optimizer(classifier, cfg)
    output = Path(output_dir)
    initial_sha = classifier.backbone_spec["sha256"]  # what the run starts from: a resumed run must start there too
    state = _resume(output / CHECKPOINT_FILE, cfg, classifier, optimizer, initial_sha)
    resumed = state.epoch if state.epoch > 0 else None
    _write_record(output, cfg, env_id, train_ids, val_ids)
    started = time.perf_counter()
    latents = None  # the frozen backbone's tokens, or the frozen trunk's outputs, of every frame
    if not cfg.finetune or cfg.finetune_blocks:
        dtype = cfg.latent_dtype
        if dtype == "auto":
            dtype, _ = resolve_latent_dtype("auto", classifier.backbone, (3, height, width), cfg.finetune_blocks or 0)
        latents = encode_frames(classifier, frames.pixels, dtype, cfg.encode_batch_size, progress_bar)
    encode_seconds = time.perf_counter() - started
    loop = _Loop(classifier, optimizer, cfg, frames, latents, train_rows, val_rows, torch.device(device))
    writer = _writer(output, tensorboard)
    try:
        epochs = tqdm(range(state.epoch, cfg.n_epochs), desc="classifier epochs", disable=not progress_bar or state.stopped)
        for epoch in epochs:
            if state.stopped:
                break
            entry = {"epoch": epoch + 1, **loop.train_epoch(epoch), **loop.validate()}
            _advance(state, entry, cfg.patience)
            if state.best_epoch == entry["epoch"]:
                classifier.save(output / CLASSIFIER_FILE, cfg.to_dict())
            _save_checkpoint(output / CHECKPOINT_FILE, cfg, classifier, optimizer, state, initial_sha)
            _log(writer, entry)
            epochs.set_postfix(val_loss=f"{entry['val_loss']:.4f}", best=state.best_epoch)
    finally:
        if writer is not None:
            writer.close()
    best = FailureClassifier.load(output / CLASSIFIER_FILE, device=device)
    # A partially fine-tuned classifier is measured on the pixels: its cached trunk outputs are not its latents.
    metrics = _final_metrics(best, frames, val_rows, None if cfg.finetune else latents, cfg, env_id, state)
    metrics.update(encode_seconds=encode_seconds, n_train_episodes=len(train_ids), n_val_episodes=len(val_ids))
    write_json_atomic(output / METRICS_FILE, metrics)
    write_json_atomic(output / "history.json", state.history)
    return ClassifierRun(best, output / CLASSIFIER_FILE, metrics, state.history, resumed)


def _optimizer(classifier: FailureClassifier, cfg: ClassifierConfig) -> torch.optim.Optimizer:
    groups = backbone_param_groups(classifier, lr=cfg.learning_rate, backbone_lr=cfg.backbone_lr)
    return torch.optim.Adam(groups, lr=cfg.learning_rate, weight_decay=cfg.weight_decay)


def _advance(state: _State, entry: dict[str, Any], patience: int) -> None:
    state.epoch = entry["epoch"]
    state.history.append(entry)
    if entry["val_loss"] < state.best_loss:
        state.best_loss, state.best_epoch, state.bad_epochs = entry["val_loss"], entry["epoch"], 0
    else:
        state.bad_epochs += 1
    state.stopped = state.bad_epochs >= patience
    entry["best_epoch"] = state.best_epoch


class _Loop:
    """One epoch of class-balanced gradient steps, and the held-out evaluation."""

    def __init__(
        self,
        classifier: FailureClassifier,
        optimizer: torch.optim.Optimizer,
        cfg: ClassifierConfig,
        frames: _Frames,
        latents: np.ndarray | None,
        train_rows: np.ndarray,
        val_rows: np.ndarray,
        device: torch.device,
    ) -> None:
        self.classifier, self.optimizer, self.cfg, self.frames, self.latents = classifier, optimizer, cfg, frames, latents
        self.safe_rows = train_rows[~frames.failure[train_rows]]
        self.failure_rows = train_rows[frames.failure[train_rows]]
        self.val_rows, self.device = val_rows, device
        self.steps = cfg.steps_per_epoch or max(math.ceil(len(train_rows) / cfg.batch_size), 1)

    def _features(self, rows: np.ndarray) -> torch.Tensor:
        frames, device = self.frames, self.device
        proprio = None if frames.proprio is None else torch.as_tensor(frames.proprio[rows], device=device)
        if self.latents is not None:
            tokens = torch.as_tensor(self.latents[rows], device=device).float()
            if self.classifier.finetune_blocks is not None:  # cached trunk outputs: the trained blocks run here
                tokens = self.classifier.encode_trunk_outputs(tokens)
            return self.classifier.head.features(self.classifier.latents(tokens, proprio))
        images = torch.as_tensor(np.ascontiguousarray(frames.pixels[rows].transpose(0, 3, 1, 2)), device=device)
        return self.classifier.features(images, proprio)

    def train_epoch(self, epoch: int) -> dict[str, float]:
        """Run one epoch; its batches and interpolations follow from ``(seed, epoch)``, so a resumed run repeats them."""
        cfg, half = self.cfg, self.cfg.batch_size // 2
        rng = np.random.default_rng([cfg.seed, epoch])
        safe, failure = (
            _draw(rows, self.steps * half, rng).reshape(self.steps, half) for rows in (self.safe_rows, self.failure_rows)
        )
        generator = torch.Generator(device=self.device).manual_seed(int(rng.integers(2**62)))
        self.classifier.train()
        sums = {"loss": 0.0, "hinge": 0.0, "penalty": 0.0}
        for step in range(self.steps):
            z_safe, z_failure = self._features(safe[step]), self._features(failure[step])
            if not (torch.isfinite(z_safe).all() and torch.isfinite(z_failure).all()):
                raise ValueError(f"non-finite latents at epoch {epoch + 1}, step {step + 1}: check the backbone's weights")
            losses = classifier_loss(
                self.classifier.head.mlp, z_safe, z_failure, cfg.alpha, cfg.gp_lambda, cfg.gp_weight, generator
            )
            if not torch.isfinite(losses[0]):
                raise ValueError(f"the loss became non-finite at epoch {epoch + 1}, step {step + 1}: lower learning_rate")
            self.optimizer.zero_grad()
            losses[0].backward()
            self.optimizer.step()
            for name, value in zip(sums, losses, strict=True):
                sums[name] += float(value.detach())
        return {f"train_{name}": value / self.steps for name, value in sums.items()}

    def predict(self, classifier: FailureClassifier, rows: np.ndarray) -> np.ndarray:
        """``h`` of the frames ``rows`` (from the cached latents when the backbone is frozen)."""
        h = margins_of(classifier, self.frames, rows, self.latents, self.cfg.encode_batch_size)
        if not np.all(np.isfinite(h)):
            raise ValueError("the classifier gave non-finite outputs on the held-out frames")
        return h

    def validate(self) -> dict[str, float]:
        """Held-out hinge loss (the early-stopping criterion) and probing metrics."""
        h = self.predict(self.classifier, self.val_rows)
        failure = self.frames.failure[self.val_rows]
        loss = float(hinge_loss(torch.as_tensor(h[~failure]), torch.as_tensor(h[failure]), self.cfg.alpha))
        margin = None if self.frames.margin is None else self.frames.margin[self.val_rows]
        metrics = probe_metrics(h, failure, margin, self.frames.episode_id[self.val_rows])
        keys = ("correlation", "trajectory_correlation", "failure_accuracy", "non_failure_accuracy")
        return {"val_loss": loss, **{f"val_{key}": metrics[key] for key in keys}}


def _draw(rows: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows: shuffled passes over ``rows``, as many as needed (a rare class is drawn again once it runs out)."""
    passes = math.ceil(n / len(rows))
    return np.concatenate([rng.permutation(rows) for _ in range(passes)])[:n]


def _final_metrics(
    classifier: FailureClassifier,
    frames: _Frames,
    val_rows: np.ndarray,
    latents: np.ndarray | None,
    cfg: ClassifierConfig,
    env_id: str | None,
    state: _State,
) -> dict[str, Any]:
    h = margins_of(classifier, frames, val_rows, latents, cfg.encode_batch_size)
    margin = None if frames.margin is None else frames.margin[val_rows]
    metrics = probe_metrics(h, frames.failure[val_rows], margin, frames.episode_id[val_rows])
    return {
        "env": env_id,
        "backbone": cfg.backbone,
        "backbone_kwargs": dict(cfg.backbone_kwargs),  # (written with to_jsonable for numpy values)
        "finetune": cfg.finetune,
        "finetune_blocks": cfg.finetune_blocks,
        "adapter_rank": cfg.adapter_rank,
        "use_proprio": frames.proprio is not None,  # as resolved from "auto"
        **metrics,
        "split": "validation episodes",
        "best_epoch": state.best_epoch,
        "epochs_run": state.epoch,
        "early_stopped": state.stopped,
        "val_loss": state.best_loss,
    }


# ---------------------------------------------------------------------------------------------- files
def _write_record(output: Path, cfg: ClassifierConfig, env_id: str | None, train_ids: list[int], val_ids: list[int]) -> None:
    write_text_atomic(output / "config.yml", yaml.safe_dump({"env_id": env_id, **cfg.to_dict()}, sort_keys=True))
    write_json_atomic(output / "split.json", {"train_episodes": train_ids, "val_episodes": val_ids})
    write_json_atomic(output / "versions.json", package_versions())


def _writer(output: Path, enabled: bool) -> Any:
    if not enabled:
        return None
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(output / "tb"))


def _log(writer: Any, entry: Mapping[str, Any]) -> None:
    if writer is None:
        return
    for key, value in entry.items():
        if key.startswith(("train_", "val_")) and isinstance(value, float) and math.isfinite(value):
            writer.add_scalar(key.replace("_", "/", 1), value, entry["epoch"])
    writer.flush()


def _trainable_state(classifier: FailureClassifier) -> dict[str, torch.Tensor]:
    # A frozen backbone is rebuilt from the config on resume (and checked by checksum): it is not checkpointed.
    state = classifier.state_dict()
    if not classifier.finetune:
        state = {key: value for key, value in state.items() if not key.startswith("backbone.")}
    return {key: value.detach().cpu().contiguous().clone() for key, value in state.items()}


def _save_checkpoint(
    path: Path,
    cfg: ClassifierConfig,
    classifier: FailureClassifier,
    optimizer: torch.optim.Optimizer,
    state: _State,
    initial_sha: str,
) -> None:
    from safetensors.torch import save_file

    tensors = {f"classifier.{key}": value for key, value in _trainable_state(classifier).items()}
    optimizer_state = optimizer.state_dict()
    plain: dict[str, dict[str, Any]] = {}
    for index, entries in optimizer_state["state"].items():
        for name, value in entries.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optimizer.{index}.{name}"] = value.detach().cpu().contiguous().clone()
            else:
                plain.setdefault(str(index), {})[name] = value
    metadata = {
        "format": "sb3_hjsafe.classifier_checkpoint",
        "config": json.dumps(cfg.to_dict()),
        "initial_backbone_sha256": initial_sha,
        "state": json.dumps(dataclasses.asdict(state)),
        "optimizer": json.dumps({"param_groups": optimizer_state["param_groups"], "state": plain}),
        "versions": json.dumps(package_versions()),
    }
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)


def _resume(
    path: Path, cfg: ClassifierConfig, classifier: FailureClassifier, optimizer: torch.optim.Optimizer, initial_sha: str
) -> _State:
    """Load the checkpoint at ``path`` into the classifier and optimizer, if there is one; the state to go on from."""
    if not path.is_file():
        return _State()
    try:
        tensors, metadata = read_safetensors(path, "checkpoint")
    except ValueError as error:
        raise ValueError(f"{error}; delete it to start over") from error
    # n_epochs only says when to stop: a finished run can be extended with a larger one.
    saved = {**json.loads(metadata.get("config", "{}")), "n_epochs": cfg.n_epochs}
    if saved != cfg.to_dict():
        changed = [
            f"{key}: {saved.get(key)!r} -> {value!r}" for key, value in cfg.to_dict().items() if saved.get(key) != value
        ]
        raise ValueError(
            f"{path.parent} holds a classifier run with another config ({'; '.join(changed)}): use another output "
            "folder, or delete the old run to start over"
        )
    if metadata.get("initial_backbone_sha256") != initial_sha:
        raise ValueError(
            f"the backbone's weights differ from those the run in {path.parent} started from: it cannot be resumed"
        )
    model_state = {key[len("classifier.") :]: value for key, value in tensors.items() if key.startswith("classifier.")}
    try:
        classifier.load_state_dict({**classifier.state_dict(), **model_state}, strict=True)
    except RuntimeError as error:
        raise ValueError(f"{path} does not hold this classifier's weights: {error}") from error
    saved_optimizer = json.loads(metadata["optimizer"])
    entries: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if key.startswith("optimizer."):
            _, index, name = key.split(".", 2)
            entries.setdefault(int(index), {})[name] = value
    for index, values in saved_optimizer["state"].items():
        entries.setdefault(int(index), {}).update(values)
    optimizer.load_state_dict({"state": entries, "param_groups": saved_optimizer["param_groups"]})
    return _State(**json.loads(metadata["state"]))
