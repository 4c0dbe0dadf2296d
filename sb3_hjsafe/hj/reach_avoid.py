"""The discounted reach-avoid Bellman target and the discount schedule of HJ reachability learning.

Reference: Fisac et al., "Bridging Hamilton-Jacobi Safety Analysis and Reinforcement Learning", ICRA 2019.
Sign convention of the whole package: a margin ``h(s) > 0`` is safe; ``V(s) = max_a Q(s, a)``; the
backward reachable set is ``{V < 0}``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch as th


def reach_avoid_target(
    margins: th.Tensor,
    next_values: th.Tensor,
    next_margins: th.Tensor,
    dones: th.Tensor,
    gamma: float | th.Tensor,
    ignore_done: bool = False,
) -> th.Tensor:
    """Discounted safety target ``y = (1 - gamma) h(s) + gamma min(h(s), V(s'))``.

    For a terminal ``s'`` (``dones == 1``; time-limit truncations are not terminal) the target uses the margin
    of ``s'`` in place of ``V(s')``, since nothing follows it. ``ignore_done=True`` bootstraps through
    terminations instead, as the reference implementation of the paper does.

    :param margins: ``h(s)``, shape ``(B, 1)``.
    :param next_values: ``V_target(s')``, shape ``(B, 1)``.
    :param next_margins: ``h(s')``, shape ``(B, 1)``.
    :param dones: 1 where ``s'`` is terminal, shape ``(B, 1)``.
    :param gamma: discount in ``[0, 1]`` (a float, or a tensor broadcastable to ``(B, 1)`` for n-step buffers).
    :param ignore_done: bootstrap through terminal states.
    :return: the target, shape ``(B, 1)``.
    """
    future = next_values if ignore_done else th.where(dones.bool(), next_margins, next_values)
    return (1.0 - gamma) * margins + gamma * th.minimum(margins, future)


def advantage_learning_target(target: th.Tensor, q_values: th.Tensor, actions: th.Tensor, alpha: float) -> th.Tensor:
    """Advantage learning's target ``y - alpha (max_b Q(s, b) - Q(s, a))`` (Bellemare et al., AAAI 2016).

    Subtracting a share of the action's gap from the target leaves ``V(s) = max_a Q(s, a)`` (and so the BRS
    ``{V < 0}``) where it was, and multiplies every gap by ``1 / (1 - alpha)`` at the fixed point: with
    ``alpha = 0.9`` the greedy action leads by ten times what it led by under the plain target. Where the actions'
    values differ by less than the critic's error (a car whose one step turns it by a few hundredths of a radian),
    the ranking of the safe action then survives that error.

    >>> y = th.tensor([[0.5]]); q = th.tensor([[0.2, 0.4, 0.3]])
    >>> advantage_learning_target(y, q, th.tensor([[0]]), alpha=0.5)  # gap 0.2: y - 0.1
    tensor([[0.4000]])

    :param target: the target ``y`` of each sampled transition, shape ``(B, 1)``.
    :param q_values: ``Q(s, .)`` of the sampled states (the target network's), shape ``(B, n_actions)``.
    :param actions: the sampled actions' indices, shape ``(B, 1)``.
    :param alpha: the share of the gap subtracted, in ``[0, 1)``; ``0`` returns ``target`` unchanged.
    :return: the corrected target, shape ``(B, 1)``.
    """
    return subtract_gap(target, q_values.max(dim=1, keepdim=True).values, th.gather(q_values, 1, actions.long()), alpha)


def subtract_gap(target: th.Tensor, best: th.Tensor, taken: th.Tensor, alpha: float) -> th.Tensor:
    """``y - alpha max(best - taken, 0)``: advantage learning's correction from the value of the best action known and
    that of the taken one (continuous actions: the target actor's action and the sampled one; see
    :func:`advantage_learning_target` for discrete ones).

    A taken action valued above the best known one has no gap: its target is left alone, as the best action's is.

    >>> subtract_gap(th.tensor([[0.5], [0.5]]), th.tensor([[0.4], [0.1]]), th.tensor([[0.2], [0.3]]), alpha=0.5)
    tensor([[0.4000],
            [0.5000]])

    :param target: the target ``y`` of each sampled transition, shape ``(B, 1)``.
    :param best: the target network's value of the best action known, shape ``(B, 1)``.
    :param taken: its value of the sampled action, shape ``(B, 1)``.
    :param alpha: the share of the gap subtracted, in ``[0, 1)``; ``0`` returns ``target`` unchanged.
    """
    if alpha == 0.0:
        return target
    return target - alpha * (best - taken).clamp_min(0.0)


def check_advantage_learning(alpha: object) -> float:
    """``alpha`` as a float, or a ``ValueError`` naming it: advantage learning converges for ``0 <= alpha < 1``."""
    if isinstance(alpha, bool) or not isinstance(alpha, int | float) or not (0.0 <= alpha < 1.0):
        raise ValueError(
            f"advantage_learning must be a number in [0, 1) (0: the plain target; the gaps between actions grow "
            f"by 1 / (1 - alpha)), got {alpha!r}"
        )
    return float(alpha)


@dataclass(frozen=True)
class GammaSchedule:
    """safety_rl-style discount annealing toward 1: ``gamma_k = 1 - (1 - gamma_0) * decay ** floor(k / period)``.

    The discount starts low (a short, easy horizon) and moves toward ``end`` (the undiscounted HJ value) every
    ``period`` gradient steps, as in Fisac et al. (2019).

    >>> schedule = GammaSchedule(start=0.9, end=0.9999, decay=0.5, period=1000)
    >>> schedule(0), schedule(1000), schedule(10**6)
    (0.9, 0.95, 0.9999)

    :param start: ``gamma_0``.
    :param end: the cap, e.g. 0.9999.
    :param decay: factor applied to ``1 - gamma`` every period, in ``(0, 1]``.
    :param period: gradient steps between two changes.
    """

    start: float = 0.9
    end: float = 0.9999
    decay: float = 0.5
    period: int = 10_000

    def __post_init__(self) -> None:
        for name in ("start", "end"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and 0.0 <= value < 1.0):
                raise ValueError(f"GammaSchedule.{name} must be a number in [0, 1), got {value!r}")
        if self.end < self.start:
            raise ValueError(f"GammaSchedule.end ({self.end}) must be at least start ({self.start})")
        if not 0.0 < self.decay <= 1.0:
            raise ValueError(f"GammaSchedule.decay must be in (0, 1], got {self.decay!r}")
        if not (isinstance(self.period, int) and self.period > 0):
            raise ValueError(f"GammaSchedule.period must be a positive integer, got {self.period!r}")

    def __call__(self, n_updates: int) -> float:
        gamma = 1.0 - (1.0 - self.start) * self.decay ** (n_updates // self.period)
        return round(min(self.end, gamma), 12)

    @classmethod
    def from_spec(cls, spec: GammaSchedule | dict | None) -> GammaSchedule | None:
        """Accept a schedule, its keyword arguments as a dict (from YAML), or ``None`` (fixed gamma)."""
        if spec is None or isinstance(spec, cls):
            return spec
        if isinstance(spec, dict):
            unknown = set(spec) - {"start", "end", "decay", "period"}
            if unknown:
                raise ValueError(
                    f"unknown gamma_schedule key(s) {sorted(unknown)}; valid: ['decay', 'end', 'period', 'start']"
                )
            return cls(**spec)
        raise TypeError(f"gamma_schedule must be a GammaSchedule, a dict of its fields or None, got {type(spec).__name__}")
