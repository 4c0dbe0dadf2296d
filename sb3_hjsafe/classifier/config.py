"""Options of a failure-classifier run: :class:`ClassifierConfig`, checked on construction, and YAML entries.

``zoo_configs/classifier.yml`` keys entries by the dataset's env id (with a ``default:``); an entry's
``by_backbone`` table holds options that apply when that backbone is used, so that ``--backbone NAME`` alone picks
a sensible setup (:func:`config_from_entry`).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sb3_hjsafe.backbones.encoding import LATENT_DTYPES
from sb3_hjsafe.classifier.head import HIDDEN
from sb3_hjsafe.classifier.losses import ALPHA, GP_LAMBDA, GP_WEIGHT


@dataclass
class ClassifierConfig:
    """Options of a failure classifier and of its training (the keys of ``zoo_configs/classifier.yml``).

    :param backbone: registry backbone name (see :func:`~sb3_hjsafe.backbones.list_backbones`).
    :param backbone_kwargs: arguments of :func:`~sb3_hjsafe.backbones.make_backbone` (``size``, ``image_size``,
        ``pretrained``, ``weights``, ...).
    :param finetune: train the backbone with the head (the paper's FT); a random-init backbone such as
        ``scratch_vit`` fine-tuned at ``backbone_lr = learning_rate`` is the paper's Scratch.
    :param finetune_blocks: with ``finetune``, train only the backbone's last ``k`` blocks (transformer blocks of a
        ViT, stages of a CNN); the frozen trunk's outputs of every frame are computed once, before the first epoch.
    :param adapter_rank: with ``finetune_blocks``, train low-rank adapters of this rank on the attention projections
        of those blocks instead of the blocks (ViT backbones; needs ``peft``).
    :param use_proprio: read the dataset's proprioception besides the image: ``True``, ``False`` (the paper on
        Dubins, where the state can be read off the image) or ``"auto"`` (when the dataset has it).
    :param pool: ``"flatten"`` or ``"mean"`` over tokens.
    :param proprio_dim: size of the proprioception embedding.
    :param proprio_hidden: hidden width of the proprioception encoder.
    :param proprio_fusion: ``"concat"`` or ``"tokens"``.
    :param hidden: hidden widths of the MLP (the paper: 512, 256).
    :param alpha: margin of the hinge loss.
    :param gp_lambda: target gradient norm of the gradient penalty.
    :param gp_weight: weight ``beta`` of the gradient penalty.
    :param learning_rate: learning rate of the head (Adam).
    :param backbone_lr: learning rate of a fine-tuned backbone.
    :param weight_decay: Adam weight decay.
    :param batch_size: frames per gradient step, half of each class.
    :param n_epochs: most epochs to train.
    :param steps_per_epoch: gradient steps per epoch (default: training frames / batch size).
    :param patience: epochs without a better held-out loss before stopping.
    :param val_fraction: share of episodes held out.
    :param seed: seed of the split, the initial weights and the batches.
    :param encode_batch_size: frames per backbone call when encoding or evaluating.
    :param latent_dtype: storage of cached latents with a frozen backbone: ``"auto"``, ``"float16"``, ``"float32"``.
    """

    backbone: str = "dinov2_cls"
    backbone_kwargs: dict[str, Any] = field(default_factory=dict)
    finetune: bool = False
    finetune_blocks: int | None = None
    adapter_rank: int | None = None
    use_proprio: bool | str = "auto"
    pool: str = "flatten"
    proprio_dim: int = 16
    proprio_hidden: int = 64
    proprio_fusion: str = "concat"
    hidden: list[int] = field(default_factory=lambda: list(HIDDEN))
    alpha: float = ALPHA
    gp_lambda: float = GP_LAMBDA
    gp_weight: float = GP_WEIGHT
    learning_rate: float = 1e-3
    backbone_lr: float = 1e-5
    weight_decay: float = 0.0
    batch_size: int = 256
    n_epochs: int = 100
    steps_per_epoch: int | None = None
    patience: int = 10
    val_fraction: float = 0.2
    seed: int = 0
    encode_batch_size: int = 256
    latent_dtype: str = "auto"

    def __post_init__(self) -> None:
        _check_type("backbone", self.backbone, str)
        _check_type("backbone_kwargs", self.backbone_kwargs, dict)
        _check_type("finetune", self.finetune, bool)
        if self.finetune_blocks is not None:
            _check_count("finetune_blocks", self.finetune_blocks)
            if not self.finetune:
                raise ValueError(
                    f"finetune_blocks={self.finetune_blocks} trains the backbone's last blocks: set finetune: true"
                )
        if self.adapter_rank is not None:
            _check_count("adapter_rank", self.adapter_rank)
            if self.finetune_blocks is None:
                raise ValueError(
                    f"adapter_rank={self.adapter_rank} puts adapters in the backbone's last blocks: set finetune: true "
                    "and finetune_blocks: k (the number of last blocks that get them)"
                )
        if self.use_proprio not in (True, False, "auto"):
            raise ValueError(f"use_proprio must be true, false or 'auto', got {self.use_proprio!r}")
        for name in ("alpha", "gp_lambda", "learning_rate", "backbone_lr"):
            _check_number(name, getattr(self, name), positive=True)
        for name in ("gp_weight", "weight_decay"):
            _check_number(name, getattr(self, name), positive=False)
        for name in ("proprio_dim", "proprio_hidden", "n_epochs", "patience", "encode_batch_size"):
            _check_count(name, getattr(self, name))
        _check_count("batch_size", self.batch_size, minimum=2)
        if self.steps_per_epoch is not None:
            _check_count("steps_per_epoch", self.steps_per_epoch)
        _check_type("hidden", self.hidden, list)
        _check_type("seed", self.seed, int)
        if not (
            isinstance(self.val_fraction, int | float)
            and not isinstance(self.val_fraction, bool)
            and 0 < self.val_fraction < 1
        ):
            raise ValueError(f"val_fraction must be a number in (0, 1), got {self.val_fraction!r}")
        if self.latent_dtype not in LATENT_DTYPES:
            raise ValueError(f"latent_dtype must be one of {LATENT_DTYPES}, got {self.latent_dtype!r}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> ClassifierConfig:
        """A config from a mapping (a YAML entry); unknown keys are refused with a suggestion.

        :param values: the options.
        """
        if not isinstance(values, Mapping):
            raise TypeError(f"a classifier config must be a mapping of options, got {type(values).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = [key for key in values if key not in names]
        if unknown:
            close = difflib.get_close_matches(str(unknown[0]), names, n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"unknown classifier option(s) {unknown}.{hint} Valid options: {names}")
        return cls(**dict(values))

    def to_dict(self) -> dict[str, Any]:
        """The options as plain data (JSON/YAML)."""
        return dataclasses.asdict(self)


def _check_type(name: str, value: Any, kind: type) -> None:
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise TypeError(f"{name} must be a {kind.__name__}, got {type(value).__name__} {value!r}")


def _check_number(name: str, value: Any, positive: bool) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise TypeError(f"{name} must be a finite number, got {type(value).__name__} {value!r}")
    if value < 0 or (positive and value == 0):
        raise ValueError(f"{name} must be {'positive' if positive else 'non-negative'}, got {value!r}")


def _check_count(name: str, value: Any, minimum: int = 1) -> None:
    _check_type(name, value, int)
    if value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")


def config_from_entry(entry: Mapping[str, Any], backbone: str | None = None) -> ClassifierConfig:
    """A config from one YAML entry, with its ``by_backbone`` options for the backbone it ends up with.

    ``by_backbone`` maps backbone names to options that apply when that backbone is used (the weights and image
    size of each, a higher ``backbone_lr`` for a from-scratch one), so that ``backbone`` alone picks a sensible
    setup. The entry's own ``backbone_kwargs`` belong to its own backbone: picking another drops them.

    :param entry: the options, with an optional ``by_backbone`` mapping.
    :param backbone: a backbone name replacing the entry's.
    """
    if not isinstance(entry, Mapping):
        raise TypeError(f"a classifier config must be a mapping of options, got {type(entry).__name__}")
    values = dict(entry)
    table = values.pop("by_backbone", None) or {}
    if not isinstance(table, Mapping) or not all(isinstance(v, Mapping) for v in table.values()):
        raise ValueError(f"by_backbone must map backbone names to mappings of options, got {table!r}")
    if backbone is not None and backbone != values.get("backbone", ClassifierConfig.backbone):
        values["backbone"] = backbone
        values.pop("backbone_kwargs", None)
    options = dict(table.get(values.get("backbone", ClassifierConfig.backbone), {}))
    return ClassifierConfig.from_mapping({**values, **options})


def load_classifier_config(
    path: str | Path | None = None, env_id: str | None = None, backbone: str | None = None
) -> ClassifierConfig:
    """The entry for ``env_id`` (or ``default``) of a classifier YAML file, read with a safe loader.

    :param path: the YAML file (default: ``zoo_configs/classifier.yml``).
    :param env_id: the dataset's environment id.
    :param backbone: a backbone name replacing the entry's (see :func:`config_from_entry`).
    """
    from sb3_hjsafe.zoo.config import config_path, load_hyperparameters

    return config_from_entry(load_hyperparameters(config_path("classifier", path), env_id or "default"), backbone)
