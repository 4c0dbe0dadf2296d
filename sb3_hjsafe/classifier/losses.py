"""The failure classifier's objective: a hinge loss around ``h = 0`` plus a gradient penalty between the classes.

``h > 0`` means safe, as everywhere in the package: safe latents are pushed above ``+alpha`` and failure latents
below ``-alpha``. (The paper's printed formula swaps the two terms; its code, with ``alpha = 0.75``, does it this
way.) The gradient penalty ``(||grad h(z~)|| - lambda)^2`` on random interpolations ``z~`` between failure and
non-failure latents keeps ``h`` smooth, with a set slope, across the boundary it learns.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

#: the paper's code: margin of the hinge, target gradient norm and weight of the penalty
ALPHA, GP_LAMBDA, GP_WEIGHT = 0.75, 2.1, 0.1


def _check_batch(name: str, values: torch.Tensor) -> None:
    if not isinstance(values, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(values).__name__}")
    if values.shape[0] == 0:
        raise ValueError(f"{name} is empty: every batch needs safe and failure states (use class-balanced batches)")


def hinge_loss(h_safe: torch.Tensor, h_failure: torch.Tensor, alpha: float = ALPHA) -> torch.Tensor:
    """``mean relu(alpha - h_safe) + mean relu(alpha + h_failure)``: zero once the classes are ``2 alpha`` apart.

    >>> hinge_loss(torch.tensor([1.0, 2.0]), torch.tensor([-1.0]))
    tensor(0.)

    :param h_safe: ``h`` of non-failure states, shape ``(B,)``.
    :param h_failure: ``h`` of failure states, shape ``(B',)``.
    :param alpha: the margin each class must clear.
    :return: the scalar loss.
    """
    _check_batch("h_safe", h_safe)
    _check_batch("h_failure", h_failure)
    return F.relu(alpha - h_safe).mean() + F.relu(alpha + h_failure).mean()


def gradient_penalty(
    head: nn.Module,
    z_safe: torch.Tensor,
    z_failure: torch.Tensor,
    lam: float = GP_LAMBDA,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """``mean (||grad_z h(z~)||_2 - lam)^2`` at ``z~ = t z_failure + (1 - t) z_safe``, ``t ~ U(0, 1)`` per pair.

    Pairs are formed row by row over the shorter batch. The interpolations are detached from whatever computed
    the latents: the penalty shapes the head (its slope in latent space), and an encoder being fine-tuned could
    otherwise meet it by rescaling its latents instead.

    :param head: maps latents ``(B, d)`` to ``h`` of shape ``(B,)`` or ``(B, 1)``.
    :param z_safe: latents of non-failure states ``(B, d)``.
    :param z_failure: latents of failure states ``(B', d)``.
    :param lam: the target gradient norm.
    :param generator: random generator of the interpolation weights.
    :return: the scalar penalty, differentiable in the head's parameters.
    """
    _check_batch("z_safe", z_safe)
    _check_batch("z_failure", z_failure)
    if z_safe.shape[1:] != z_failure.shape[1:]:
        raise ValueError(
            f"z_safe {tuple(z_safe.shape)} and z_failure {tuple(z_failure.shape)} must have the same latent shape"
        )
    n = min(len(z_safe), len(z_failure))
    t = torch.rand((n,) + (1,) * (z_safe.dim() - 1), generator=generator, device=z_safe.device, dtype=z_safe.dtype)
    z = (t * z_failure[:n] + (1 - t) * z_safe[:n]).detach().requires_grad_(True)
    with torch.enable_grad():
        (grad,) = torch.autograd.grad(head(z).sum(), z, create_graph=True)
    return ((grad.flatten(1).norm(dim=1) - lam) ** 2).mean()


def classifier_loss(
    head: nn.Module,
    z_safe: torch.Tensor,
    z_failure: torch.Tensor,
    alpha: float = ALPHA,
    lam: float = GP_LAMBDA,
    beta: float = GP_WEIGHT,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The training objective ``hinge + beta * penalty`` of a class-balanced batch of latents.

    :param head: maps latents ``(B, d)`` to ``h`` (``(B,)`` or ``(B, 1)``).
    :param z_safe: latents of non-failure states.
    :param z_failure: latents of failure states.
    :param alpha: margin of :func:`hinge_loss`.
    :param lam: target gradient norm of :func:`gradient_penalty`.
    :param beta: weight of the penalty.
    :param generator: random generator of the interpolation weights.
    :return: ``(total, hinge, penalty)``.
    """
    hinge = hinge_loss(head(z_safe).reshape(-1), head(z_failure).reshape(-1), alpha)
    penalty = gradient_penalty(head, z_safe, z_failure, lam, generator)
    return hinge + beta * penalty, hinge, penalty
