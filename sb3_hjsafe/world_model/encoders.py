"""The action and proprioception encoders of the world model: small embeddings tiled onto every visual token."""

from __future__ import annotations

import torch
from torch import nn


class VectorEncoder(nn.Module):
    """Standardise a vector with dataset statistics, then map it to a small embedding (DINO-WM: 10 dims).

    The statistics are buffers, saved with the model: a loaded model standardises as the trained one did.

    :param in_dim: size of the raw vector (actions: ``frameskip`` x the action vector; proprioception).
    :param out_dim: size of the embedding.
    :param hidden: hidden width of a two-layer MLP; 0 gives a linear map (DINO-WM's 1x1 convolution).
    """

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, in_dim: int, out_dim: int, hidden: int = 32) -> None:
        super().__init__()
        self.in_dim, self.out_dim = in_dim, out_dim
        self.register_buffer("mean", torch.zeros(in_dim))
        self.register_buffer("std", torch.ones(in_dim))
        if hidden:
            self.net: nn.Module = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))
        else:
            self.net = nn.Linear(in_dim, out_dim)

    @torch.no_grad()
    def set_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Set the standardisation; dimensions that never vary are left unscaled.

        :param mean: per-dimension mean ``(in_dim,)``.
        :param std: per-dimension standard deviation ``(in_dim,)``.
        """
        mean, std = torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(std, dtype=torch.float32)
        if mean.shape != (self.in_dim,) or std.shape != (self.in_dim,):
            raise ValueError(f"statistics must have shape ({self.in_dim},), got {tuple(mean.shape)} and {tuple(std.shape)}")
        self.mean.copy_(mean)
        self.std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x.float() - self.mean) / self.std)
