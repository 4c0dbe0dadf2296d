"""Transposed-convolution decoder from visual tokens to the image, for visualising latents and predictions."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

#: side of the feature grid a one-token (CLS) latent is projected to before upsampling
CLS_GRID = 4


class TokenDecoder(nn.Module):
    """Decode visual tokens ``(N, T, D)`` into images ``(N, 3, h, w)`` with values in [0, 1].

    Patch tokens (``T = g * g``) are laid out on their ``g x g`` grid; a single token is projected to a
    ``4 x 4`` grid. Stride-2 transposed convolutions then double the grid until it covers the image (the
    channels halve each time, down to 8), and a final resize gives the exact image size. The tokens are
    layer-normalised first, so that backbones of any feature scale decode alike.

    The output is decoded on top of a background image (the per-pixel median of the training frames, see
    :meth:`set_background`; grey until set), as logits added to the background's: the decoder spends its
    capacity on what changes between frames. Without it, a decoder trained for minutes on Dubins frames drew the
    static hazards and goal but not the car, a few pixels of the image.

    :param n_tokens: tokens per image ``T`` (1, or a square number of patches).
    :param embed_dim: token width ``D``.
    :param image_shape: ``(h, w)`` of the images to reconstruct.
    :param width: channels of the first layer.
    """

    def __init__(self, n_tokens: int, embed_dim: int, image_shape: tuple[int, int], width: int = 64) -> None:
        super().__init__()
        grid = CLS_GRID if n_tokens == 1 else math.isqrt(n_tokens)
        if n_tokens != 1 and grid * grid != n_tokens:
            raise ValueError(f"the decoder needs 1 token or a square grid of patch tokens, got {n_tokens} tokens")
        self.n_tokens, self.grid, self.width, self.image_shape = n_tokens, grid, width, tuple(image_shape)
        self.register_buffer("background", torch.full((3, *self.image_shape), 0.5))
        self.norm = nn.LayerNorm(embed_dim)
        self.inp: nn.Module = nn.Linear(embed_dim, width * grid * grid) if n_tokens == 1 else nn.Conv2d(embed_dim, width, 1)
        layers: list[nn.Module] = []
        channels = width
        for _ in range(max(0, math.ceil(math.log2(max(image_shape) / grid)))):
            out = max(channels // 2, 8)
            layers += [nn.ConvTranspose2d(channels, out, 4, stride=2, padding=1), nn.GELU()]
            channels = out
        layers.append(nn.Conv2d(channels, 3, 3, padding=1))
        self.up = nn.Sequential(*layers)

    background: torch.Tensor

    @torch.no_grad()
    def set_background(self, image: torch.Tensor) -> None:
        """Set the image the decoder draws on.

        :param image: ``(3, h, w)`` with values in [0, 1], e.g. the per-pixel median of training frames.
        """
        if tuple(image.shape) != tuple(self.background.shape):
            raise ValueError(f"the background must have shape {tuple(self.background.shape)}, got {tuple(image.shape)}")
        self.background.copy_(image)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        batch = tokens.shape[0]
        x = self.norm(tokens.float())
        if self.n_tokens == 1:
            x = self.inp(x[:, 0]).view(batch, self.width, self.grid, self.grid)
        else:
            x = self.inp(x.transpose(1, 2).reshape(batch, -1, self.grid, self.grid))
        x = self.up(x)
        if tuple(x.shape[-2:]) != self.image_shape:
            x = F.interpolate(x, size=self.image_shape, mode="bilinear", align_corners=False)
        return torch.sigmoid(x + torch.logit(self.background.clamp(1 / 255, 254 / 255)))
