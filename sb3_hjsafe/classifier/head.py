"""The head of the failure classifier: ``h`` on latents (tokens, with the proprioception beside them)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from sb3_hjsafe.backbones import LatentExtractor
from sb3_hjsafe.backbones.encoding import ENCODE_BATCH

#: the paper's head: d -> 512 -> 256 -> 1
HIDDEN = (512, 256)
#: the options of a classifier that shape its head
HEAD_OPTIONS = ("pool", "proprio_dim", "proprio_hidden", "proprio_fusion", "hidden", "image_key", "proprio_key")


def latent_space(
    n_tokens: int, embed_dim: int, proprio_size: int | None, image_key: str = "image", proprio_key: str = "proprio"
) -> spaces.Space:
    """The latent observation a classifier head reads: tokens ``(T, D)``, with the proprioception beside them.

    :param n_tokens: tokens per image ``T``.
    :param embed_dim: token size ``D``.
    :param proprio_size: length of the proprioception vector, ``None`` without proprioception.
    :param image_key: key of the tokens in the Dict space.
    :param proprio_key: key of the proprioception in the Dict space.
    """
    tokens = spaces.Box(-np.inf, np.inf, (n_tokens, embed_dim), dtype=np.float32)
    if proprio_size is None:
        return tokens
    return spaces.Dict({image_key: tokens, proprio_key: spaces.Box(-np.inf, np.inf, (proprio_size,), dtype=np.float32)})


class ClassifierHead(nn.Module):
    """``h`` on latents: :class:`~sb3_hjsafe.backbones.LatentExtractor` (pooling, proprioception) then the MLP.

    :param space: the latent space (from :func:`latent_space`).
    :param pool: ``"flatten"`` or ``"mean"`` over tokens.
    :param proprio_dim: size of the proprioception embedding.
    :param proprio_hidden: hidden width of the proprioception encoder.
    :param proprio_fusion: ``"concat"`` or ``"tokens"``.
    :param hidden: widths of the MLP's hidden layers.
    :param image_key: key of the tokens in Dict latents.
    :param proprio_key: key of the proprioception in Dict latents.
    """

    def __init__(
        self,
        space: spaces.Space,
        *,
        pool: str = "flatten",
        proprio_dim: int = 16,
        proprio_hidden: int = 64,
        proprio_fusion: str = "concat",
        hidden: Sequence[int] = HIDDEN,
        image_key: str = "image",
        proprio_key: str = "proprio",
    ) -> None:
        super().__init__()
        if not (len(hidden) > 0 and all(isinstance(w, int) and not isinstance(w, bool) and w > 0 for w in hidden)):
            raise ValueError(f"hidden must be a non-empty list of positive ints (the paper: [512, 256]), got {hidden!r}")
        self.image_key = image_key
        #: the latents it reads
        self.latent_space = space
        self.extractor = LatentExtractor(
            space,
            pool=pool,
            image_key=image_key,
            proprio_key=proprio_key,
            proprio_dim=proprio_dim,
            proprio_hidden=proprio_hidden,
            proprio_fusion=proprio_fusion,
        )
        layers: list[nn.Module] = []
        width = self.extractor.features_dim
        for size in hidden:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        #: the MLP from ``z`` (``(B, d)``) to ``h`` (``(B,)``)
        self.mlp = nn.Sequential(*layers, nn.Linear(width, 1), nn.Flatten(0))

    @property
    def latent_dim(self) -> int:
        """Size ``d`` of the latent state ``z`` the MLP reads."""
        return self.extractor.features_dim

    def features(self, latents: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        """The latent state ``z`` ``(B, d)``: tokens pooled and fused with the proprioception embedding."""
        return self.extractor(latents)

    def forward(self, latents: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        """``h`` ``(B,)`` of latents (tokens ``(B, T, D)``, or a dict of them and the proprioception)."""
        return self.mlp(self.features(latents))

    def predict_margin(self, latents: Any, batch_size: int = ENCODE_BATCH) -> np.ndarray:
        """``h`` of latents in numpy (tokens ``(T, D)`` or ``(B, T, D)`` in any float dtype, or a dict of them).

        :param latents: the latents, as the HJ model's :class:`~sb3_hjsafe.backbones.encoding.LatentEncoder` makes them.
        :param batch_size: latents per forward pass.
        :return: ``h``, shape ``(B,)`` for a batch, ``()`` for one.
        """
        tokens = np.asarray(latents[self.image_key] if isinstance(latents, Mapping) else latents)
        if not np.all(np.isfinite(tokens)):
            raise ValueError("the latents contain NaN or infinite values")
        return batched_forward(self, latents, tokens.ndim == 3, batch_size, self.image_key)


def select_inputs(observation: Any, options: Mapping[str, Any]) -> Any:
    """The parts of an observation a classifier reads: the image (or its tokens), with the proprioception if it reads it.

    :param observation: an array, or a dict holding ``options["image_key"]`` (and ``options["proprio_key"]``).
    :param options: the classifier's options (:attr:`FailureClassifier.options`).
    :return: an array, or a dict of the two arrays when the classifier reads proprioception.
    """
    image_key, proprio_key, reads_proprio = options["image_key"], options["proprio_key"], options["proprio_size"] is not None
    if isinstance(observation, Mapping):
        if image_key not in observation:
            raise ValueError(f"observation lacks the image key {image_key!r}; it has {sorted(observation)}")
        if not reads_proprio:
            return observation[image_key]
        if proprio_key not in observation:
            raise ValueError(f"this classifier reads proprioception {proprio_key!r}; observation keys: {sorted(observation)}")
        return {image_key: observation[image_key], proprio_key: observation[proprio_key]}
    if reads_proprio:
        raise ValueError(
            f"this classifier reads images and proprioception: pass a dict with {image_key!r} and {proprio_key!r}"
        )
    return observation


def batched_forward(module: nn.Module, inputs: Any, vectorized: bool, batch_size: int, image_key: str) -> np.ndarray:
    """``module`` on numpy inputs in batches, in eval mode and without autograd, as float32 numpy."""
    if not vectorized:
        inputs = (
            {k: np.asarray(v)[None] for k, v in inputs.items()} if isinstance(inputs, Mapping) else np.asarray(inputs)[None]
        )
    n = len(inputs[image_key] if isinstance(inputs, Mapping) else inputs)
    device = next(module.parameters()).device
    was_training, parts = module.training, []
    module.eval()
    try:
        with torch.no_grad():
            for start in range(0, n, batch_size):
                parts.append(module(to_tensors(inputs, slice(start, start + batch_size), device)).float().cpu().numpy())
    finally:
        module.train(was_training)
    margins = np.concatenate(parts) if parts else np.zeros(0, np.float32)
    return margins if vectorized else margins[0]


def to_tensors(obs: Any, rows: slice, device: torch.device) -> Any:
    if isinstance(obs, Mapping):
        return {
            key: torch.as_tensor(np.ascontiguousarray(np.asarray(value)[rows]), device=device) for key, value in obs.items()
        }
    return torch.as_tensor(np.ascontiguousarray(np.asarray(obs)[rows]), device=device)
