"""Random-shift augmentation of image observations in gradient steps (DrQ: Kostrikov, Yarats and Fergus, 2021).

Each sampled image is padded by ``pad`` pixels (edge pixels repeated) and a window of its own size is cropped
back at a random offset in ``[-pad, pad]`` along each axis. The observations and next observations of a batch
are shifted independently, as in DrQ; the replay buffer keeps the images as they were seen.
"""

from __future__ import annotations

from typing import Any, TypeVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from torch.nn import functional as F

Samples = TypeVar("Samples")


def random_shift(images: th.Tensor, pad: int, generator: th.Generator | None = None) -> th.Tensor:
    """Shift every image of a batch ``(B, C, H, W)`` by a random whole number of pixels in ``[-pad, pad]`` per axis.

    :param images: channel-first images (any dtype; uint8 stays uint8).
    :param pad: the largest shift in pixels; ``0`` returns the images unchanged.
    :param generator: the random generator of the offsets (default: torch's global one).
    """
    if pad == 0:
        return images
    batch, _, height, width = images.shape
    padded = F.pad(images.float(), (pad, pad, pad, pad), mode="replicate").to(images.dtype)
    offsets = th.randint(0, 2 * pad + 1, (2, batch), generator=generator, device=images.device)
    rows = offsets[0, :, None] + th.arange(height, device=images.device)  # (B, H)
    cols = offsets[1, :, None] + th.arange(width, device=images.device)  # (B, W)
    index = th.arange(batch, device=images.device)[:, None, None]
    # (B, H, W, C) from the padded (B, C, H + 2 pad, W + 2 pad): each image's window at its own offset
    return padded.permute(0, 2, 3, 1)[index, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2).contiguous()


def image_keys(space: spaces.Space) -> list[str | None]:
    """The image parts of an observation space: ``[None]`` for an image Box, the image keys of a Dict."""
    if isinstance(space, spaces.Dict):
        return [key for key, sub in space.spaces.items() if is_image_space(sub, check_channels=False)]
    return [None] if is_image_space(space, check_channels=False) else []


def shift_observations(observations: Any, keys: list[str | None], pad: int) -> Any:
    """:func:`random_shift` applied to the image parts ``keys`` of a batch of observations."""
    if isinstance(observations, dict):
        return {k: random_shift(v, pad) if k in keys else v for k, v in observations.items()}
    return random_shift(observations, pad)


def shift_samples(data: Samples, keys: list[str | None], pad: int) -> Samples:
    """A replay sample with its observations and next observations shifted independently."""
    return data._replace(  # type: ignore[attr-defined]
        observations=shift_observations(data.observations, keys, pad),  # type: ignore[attr-defined]
        next_observations=shift_observations(data.next_observations, keys, pad),  # type: ignore[attr-defined]
    )
