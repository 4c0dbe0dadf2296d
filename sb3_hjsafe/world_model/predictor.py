"""The ViT predictor of DINO-WM: a transformer over the tokens of the last H frames with a block-causal frame mask."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def block_causal_mask(n_frames: int, n_tokens: int, device: torch.device | None = None) -> torch.Tensor:
    """Attention mask over ``n_frames * n_tokens`` tokens: a token of frame ``i`` sees the tokens of frames ``<= i``.

    >>> block_causal_mask(2, 2).int().tolist()
    [[1, 1, 0, 0], [1, 1, 0, 0], [1, 1, 1, 1], [1, 1, 1, 1]]

    :param n_frames: frames in the sequence.
    :param n_tokens: tokens per frame.
    :param device: device of the mask.
    :return: a boolean ``(L, L)`` mask, ``True`` where attention is allowed (``scaled_dot_product_attention``'s
        convention).
    """
    frame = torch.arange(n_frames * n_tokens, device=device) // n_tokens
    return frame[None, :] <= frame[:, None]


class Attention(nn.Module):
    """Multi-head self-attention whose inner width ``heads * dim_head`` need not equal the token width.

    :param dim: token width.
    :param heads: attention heads.
    :param dim_head: width of each head.
    :param dropout: dropout on the attention weights and the output.
    """

    def __init__(self, dim: int, heads: int, dim_head: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.dim_head, self.dropout = heads, dim_head, dropout
        self.qkv = nn.Linear(dim, 3 * heads * dim_head, bias=False)
        self.proj = nn.Sequential(nn.Linear(heads * dim_head, dim), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        batch, length, _ = x.shape
        q, k, v = self.qkv(x).view(batch, length, 3, self.heads, self.dim_head).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        return self.proj(out.transpose(1, 2).reshape(batch, length, self.heads * self.dim_head))


class Block(nn.Module):
    """Pre-norm transformer block: masked attention, then an MLP, each with a residual connection.

    :param dim: token width.
    :param heads: attention heads.
    :param dim_head: width of each head.
    :param mlp_dim: hidden width of the MLP.
    :param dropout: dropout in attention and MLP.
    """

    def __init__(self, dim: int, heads: int, dim_head: int, mlp_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dim_head, dropout)
        self.mlp = nn.Sequential(
            nn.Linear(dim, mlp_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(mlp_dim, dim), nn.Dropout(dropout)
        )

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), mask)
        return x + self.mlp(self.norm2(x))


class ViTPredictor(nn.Module):
    """Predict the latent of frame ``t + 1`` at the tokens of frame ``t``, for every frame of an H-frame history.

    Each input token is a frame's latent token (visual token and proprioception embedding, ``latent_dim``) with
    the frame's action embedding concatenated along the features; learned position embeddings cover all
    ``n_frames * n_tokens`` positions, and the block-causal mask keeps frame ``i`` from seeing later frames, so
    one pass trains every position with teacher forcing. The output is the input latent plus a change read out
    by a zero-initialised linear head: an untrained predictor predicts "no change", and training learns the
    dynamics as a correction to it.

    :param n_frames: history length ``H``.
    :param n_tokens: tokens per frame ``T``.
    :param latent_dim: width of a latent token (visual + proprioception embedding).
    :param action_dim: width of the action embedding.
    :param depth: transformer blocks.
    :param heads: attention heads per block.
    :param dim_head: width of each head.
    :param mlp_dim: hidden width of each block's MLP.
    :param dropout: dropout in attention and MLPs.
    """

    mask: torch.Tensor

    def __init__(
        self,
        n_frames: int,
        n_tokens: int,
        latent_dim: int,
        action_dim: int,
        depth: int,
        heads: int,
        dim_head: int,
        mlp_dim: int,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.n_frames, self.n_tokens, self.latent_dim = n_frames, n_tokens, latent_dim
        dim = latent_dim + action_dim
        self.pos_embed = nn.Parameter(torch.zeros(1, n_frames * n_tokens, dim))
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        self.blocks = nn.ModuleList(Block(dim, heads, dim_head, mlp_dim, dropout) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, latent_dim)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.register_buffer("mask", block_causal_mask(n_frames, n_tokens), persistent=False)

    def forward(self, z: torch.Tensor, action_embedding: torch.Tensor) -> torch.Tensor:
        """Predictions of the next latent at every frame.

        :param z: latents of the history ``(B, H, T, latent_dim)``.
        :param action_embedding: embeddings of the history's actions ``(B, H, action_dim)``.
        :return: predicted latents ``(B, H, T, latent_dim)``: position ``i`` predicts frame ``i + 1``.
        """
        batch, frames, tokens, width = z.shape
        actions = action_embedding[:, :, None, :].expand(batch, frames, tokens, action_embedding.shape[-1])
        x = torch.cat([z, actions], dim=-1).reshape(batch, frames * tokens, -1) + self.pos_embed
        for block in self.blocks:
            x = block(x, self.mask)
        return z + self.head(self.norm(x)).view(batch, frames, tokens, width)
