"""Can a critic tell the three turns apart? Supervised regression of the true discounted Q, images vs car state.

A shield needs more than where the unsafe set is: next to a hazard it must know which turn leads out of it.
One 0.05 s step turns the Dubins car by 0.06 rad, so the three Q-values there differ by little (the "action
gap"). This probe trains a Q network by plain regression onto the ground-truth discounted Q of all three turns
(``Q(s, a) = (1 - g) h(s) + g min(h(s), V(f(s, a)))``, ``V`` from the grid solver), on fresh random states every
batch, and reports how well the predicted gap matches the true one near the hazards (0 < h < 0.8): from the
64 px image (KeypointCNN, the quickstart's encoder before scratch_cnn; for two sizes of the heading marker) and
from the car's state ``(x, y, cos theta, sin theta)``; optionally also from the tokens of a frozen registry
backbone (``--backbone``, e.g. a WM-R encoder trained with a world model), whose head alone is trained. Results:
``benchmarks/results/action_gap.json``.

``--critics`` instead measures trained HJDQN critics on the same 2,000 test states (their frames as the
environment renders them): how often the sign of their gap between the left and the right turn is the true one,
and how often their argmax is the truly best turn, near the hazards where the true gap is clear (> 0.01).
Results: ``benchmarks/results/action_gap_critics.json`` (or ``--name``).

    python -m experiments.probe_action_gap            # ~6 minutes on one core
    python -m experiments.probe_action_gap --steps 15000 --backbone wmr --backbone-weights runs/wm/wmr/model
    python -m experiments.probe_action_gap --critics runs/dubins_seeds/seed*/train/model.zip
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from benchmarks.common import save
from sb3_hjsafe.backbones import Backbone, make_backbone
from sb3_hjsafe.common.torch_layers import KeypointCNN
from sb3_hjsafe.envs import DubinsCarEnv
from sb3_hjsafe.envs.dubins import DISCRETE_TURNS
from sb3_hjsafe.eval.brs import DubinsBRS, solve_dubins_brs

GAMMA = 0.95
#: name -> (input, DubinsCarEnv options of the heading marker)
PROBES: dict[str, tuple[str, dict[str, float]]] = {
    "image, marker 0.45 / 0.15 (current)": ("image", {}),
    "image, marker 0.25 / 0.12 (previous)": ("image", {"nose_offset": 0.25, "nose_radius": 0.12}),
    "car state": ("state", {}),
}


def true_q(env: DubinsCarEnv, truth: DubinsBRS, states: np.ndarray, turns: np.ndarray = DISCRETE_TURNS) -> np.ndarray:
    """The discounted reach-avoid Q of each turn command (the three discrete ones by default), ``(B, len(turns))``."""
    margin = env.margin(states[:, 0], states[:, 1])
    successors = [truth.value_at(env.dynamics(states, turn)) for turn in turns]
    return np.stack([(1 - GAMMA) * margin + GAMMA * np.minimum(margin, v) for v in successors], axis=1)


def random_states(env: DubinsCarEnv, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` states ``(x, y, theta)`` drawn uniformly over the arena and the headings, ``(n, 3)``."""
    arena = env.config.arena
    return np.stack([rng.uniform(-arena, arena, n), rng.uniform(-arena, arena, n), rng.uniform(-np.pi, np.pi, n)], 1)


def gap_metrics(true: np.ndarray, predicted: np.ndarray, margin: np.ndarray) -> dict[str, float]:
    """How well ``predicted`` Q ``(B, 3)`` ranks the turns against ``true``, near the hazards (0 < h < 0.8); the sign
    counts where the true gap between the left and the right turn is clear (> 0.01)."""
    near = (margin > 0) & (margin < 0.8)
    true_gap, predicted_gap = (true[:, 2] - true[:, 0])[near], (predicted[:, 2] - predicted[:, 0])[near]
    clear = np.abs(true_gap) > 0.01
    return {
        "mean_abs_true_gap_near_hazards": float(np.abs(true_gap).mean()),
        "mean_abs_predicted_gap_near_hazards": float(np.abs(predicted_gap).mean()),
        "gap_correlation": float(np.corrcoef(true_gap, predicted_gap)[0, 1]),
        "gap_sign_agreement": float((np.sign(true_gap) == np.sign(predicted_gap))[clear].mean()),
        "argmax_is_best_turn": float((predicted.argmax(1)[near] == true.argmax(1)[near])[clear].mean()),
        "states_near_hazards": int(near.sum()),
        "of_them_with_a_clear_gap": int(clear.sum()),
    }


def batch(env: DubinsCarEnv, truth: DubinsBRS, kind: str, n: int, rng: np.random.Generator) -> tuple[Any, ...]:
    states = random_states(env, n, rng)
    if kind in ("image", "backbone"):
        inputs = np.stack([env.render_state(*s) for s in states]).transpose(0, 3, 1, 2).astype(np.float32) / 255
    else:
        inputs = np.stack([states[:, 0], states[:, 1], np.cos(states[:, 2]), np.sin(states[:, 2])], 1).astype(np.float32)
    q = true_q(env, truth, states)
    return th.as_tensor(inputs), th.as_tensor(q, dtype=th.float32), env.margin(states[:, 0], states[:, 1])


class FrozenTokens(nn.Module):
    """A frozen backbone's tokens, flattened: images in ``[0, 1]`` -> ``(B, T * D)``."""

    def __init__(self, backbone: Backbone) -> None:
        super().__init__()
        self.backbone = backbone.eval().requires_grad_(False)

    def forward(self, images: th.Tensor) -> th.Tensor:
        with th.no_grad():
            return self.backbone(images * 255).flatten(1)


def network(kind: str, image_size: int, backbone: Backbone | None = None) -> nn.Module:
    if kind == "image":
        encoder: nn.Module = KeypointCNN(spaces.Box(0, 255, (3, image_size, image_size), np.uint8), 128, 16, 16)
    elif kind == "backbone" and backbone is not None:
        width = backbone.n_tokens() * int(backbone.embed_dim or 0)
        encoder = nn.Sequential(FrozenTokens(backbone), nn.Linear(width, 128), nn.ReLU())
    elif kind == "state":
        encoder = nn.Sequential(nn.Linear(4, 128), nn.ReLU())
    else:
        raise ValueError(f"unknown probe input {kind!r} (a backbone probe needs the backbone)")
    return nn.Sequential(encoder, nn.Linear(128, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 3))


def probe(
    kind: str, options: dict[str, float], truth: DubinsBRS, steps: int, seed: int = 0, backbone: Backbone | None = None
) -> dict[str, float]:
    th.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = DubinsCarEnv(**options)
    net = network(kind, env.config.image_size, backbone)
    optimizer = th.optim.Adam(net.parameters(), lr=5e-4)
    test_inputs, test_q, test_margin = batch(env, truth, kind, 2000, rng)
    started = time.perf_counter()
    for _ in range(steps):
        inputs, q, _ = batch(env, truth, kind, 64, rng)
        loss = nn.functional.mse_loss(net(inputs), q)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with th.no_grad():
        predicted = net(test_inputs)
    return {
        "q_rmse": float(((predicted - test_q) ** 2).mean().sqrt()),
        **gap_metrics(test_q.numpy(), predicted.numpy(), test_margin),
        "seconds": time.perf_counter() - started,
    }


def critic_gaps(model_path: str, truth: DubinsBRS, n: int = 2000, seed: int = 0) -> dict[str, float]:
    """A trained critic's gaps on the probe's test states (the same draws as :func:`probe`'s test batch)."""
    from sb3_hjsafe.hj.algorithms import load_safety_model

    env = DubinsCarEnv()
    states = random_states(env, n, np.random.default_rng(seed))
    frames = np.stack([env.render_state(*s) for s in states])
    predicted = load_safety_model(model_path, device="cpu").q_values(frames).numpy()
    return gap_metrics(true_q(env, truth, states), predicted, env.margin(states[:, 0], states[:, 1]))


def main(steps: int = 3000, backbone: str | None = None, backbone_weights: str | None = None) -> dict:
    th.set_num_threads(1)
    truth = solve_dubins_brs(DubinsCarEnv(), gamma=GAMMA)
    results = {name: probe(kind, options, truth, steps) for name, (kind, options) in PROBES.items()}
    if backbone is not None:
        module = make_backbone(backbone, **({"weights": backbone_weights} if backbone_weights else {}))
        label = f"frozen {backbone}" + (f" ({backbone_weights})" if backbone_weights else "")
        results[label] = probe("backbone", {}, truth, steps, backbone=module)
    name = "action_gap" if steps == 3000 and backbone is None else f"action_gap_{steps}" + (f"_{backbone}" if backbone else "")
    save(name, {"gamma": GAMMA, "steps": steps, "batch_size": 64, "results": results})
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="regression steps per probe")
    parser.add_argument("--backbone", help="also probe the frozen tokens of this registry backbone")
    parser.add_argument("--backbone-weights", help="its weights (a source name or a path, e.g. a WM-R model folder)")
    parser.add_argument("--critics", nargs="+", help="measure these trained HJDQN models (model.zip) instead")
    parser.add_argument("--name", default="action_gap_critics", help="result file stem with --critics")
    args = parser.parse_args()
    if args.critics:
        th.set_num_threads(1)
        truth = solve_dubins_brs(DubinsCarEnv(), gamma=GAMMA)
        rows = {path: critic_gaps(path, truth) for path in args.critics}
        save(args.name, {"gamma": GAMMA, "critics": rows})
    else:
        rows = main(args.steps, args.backbone, args.backbone_weights)
    for name, row in rows.items():
        print(f"{name}: " + ", ".join(f"{key} {value:.3f}" for key, value in row.items()))
