"""Feature extractors trained from scratch with the safety critic."""

from __future__ import annotations

import difflib

import gymnasium as gym
import torch as th
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, NatureCNN
from torch import nn


class SpatialSoftmax(nn.Module):
    """Expected image coordinates of each channel's activation (Levine et al., 2016, "End-to-End Training of
    Deep Visuomotor Policies"): ``(B, C, H, W) -> (B, 2C)`` keypoints in ``[-1, 1]``, with a learned temperature.
    """

    grid: th.Tensor

    def __init__(self, height: int, width: int) -> None:
        super().__init__()
        ys, xs = th.meshgrid(th.linspace(-1, 1, height), th.linspace(-1, 1, width), indexing="ij")
        self.register_buffer("grid", th.stack([xs.reshape(-1), ys.reshape(-1)], dim=1), persistent=False)
        self.log_temperature = nn.Parameter(th.zeros(()))

    def forward(self, features: th.Tensor) -> th.Tensor:
        batch, channels = features.shape[:2]
        attention = th.softmax(features.flatten(2) / self.log_temperature.exp(), dim=-1)  # (B, C, H*W)
        return (attention @ self.grid).reshape(batch, 2 * channels)


class KeypointCNN(BaseFeaturesExtractor):
    """A small CNN whose spatial-softmax head turns images into keypoint coordinates, then an MLP.

    Where things are is what a safety critic needs from an overhead image; regressing it from flattened conv
    maps (SB3's ``NatureCNN``) takes many more gradient steps. The keypoints are concatenated with a global
    average of the feature maps, so that what is seen, not only where, also reaches the critic.

    :param observation_space: a channel-first image space (SB3 transposes channel-last images for you).
    :param features_dim: size of the output features.
    :param channels: channels of the two hidden conv layers.
    :param keypoints: number of keypoint channels (each gives an (x, y) pair).
    """

    def __init__(self, observation_space: gym.Space, features_dim: int = 128, channels: int = 32, keypoints: int = 16) -> None:
        if not (isinstance(observation_space, gym.spaces.Box) and is_image_space(observation_space, check_channels=False)):
            raise TypeError(f"KeypointCNN needs an image observation space, got {observation_space}")
        super().__init__(observation_space, features_dim)
        n_input = observation_space.shape[0]
        self.conv = nn.Sequential(
            nn.Conv2d(n_input, channels, kernel_size=5, stride=2, padding=2),
            nn.ReLU(),
            nn.Conv2d(channels, channels, kernel_size=3, padding=1),
            nn.ReLU(),
            nn.Conv2d(channels, keypoints, kernel_size=3, padding=1),
        )
        with th.no_grad():
            height, width = self.conv(th.zeros(1, *observation_space.shape)).shape[2:]
        self.keypoints = SpatialSoftmax(height, width)
        self.head = nn.Sequential(nn.Linear(3 * keypoints, features_dim), nn.ReLU())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        maps = self.conv(observations)
        return self.head(th.cat([self.keypoints(maps), maps.mean(dim=(2, 3))], dim=1))


#: Classes that YAML configs may name in ``policy_kwargs`` (nothing in a config is evaluated).
EXTRACTORS: dict[str, type[BaseFeaturesExtractor]] = {"KeypointCNN": KeypointCNN, "NatureCNN": NatureCNN}
ACTIVATIONS: dict[str, type[nn.Module]] = {
    cls.__name__: cls for cls in (nn.ReLU, nn.LeakyReLU, nn.ELU, nn.GELU, nn.SiLU, nn.Tanh)
}
_NAMED_CLASSES: dict[str, dict[str, type[nn.Module]]] = {
    "features_extractor_class": dict(EXTRACTORS),
    "activation_fn": ACTIVATIONS,
}


def resolve_class_names(policy_kwargs: dict | None) -> dict | None:
    """``policy_kwargs`` with classes given by name (``features_extractor_class: KeypointCNN``,
    ``activation_fn: LeakyReLU`` or ``nn.LeakyReLU`` as rl-zoo writes it) replaced by the classes, for YAML configs.
    """
    if not policy_kwargs:
        return policy_kwargs
    resolved = dict(policy_kwargs)
    for key, table in _NAMED_CLASSES.items():
        name = resolved.get(key)
        if not isinstance(name, str):
            continue
        short = name.removeprefix("nn.")
        if short not in table:
            close = difflib.get_close_matches(short, list(table), n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"unknown {key} {name!r};{hint} valid names: {sorted(table)}")
        resolved[key] = table[short]
    return resolved
