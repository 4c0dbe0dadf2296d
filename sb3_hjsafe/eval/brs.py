"""Backward reachable sets (BRS) of the Dubins car: ground truth from a grid solver, learned from a safety critic.

The ground truth solves the undiscounted reach-avoid Bellman equation ``V(s) = min(h(s), max_a V(f(s, a)))``
on a regular ``(x, y, theta)`` grid by value iteration, with ``f`` the environment's own Euler step and
trilinear interpolation between grid points (a semi-Lagrangian scheme). Leaving the arena ends an episode
without failure, so a state whose successor is outside the arena takes that successor's margin.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from scipy.ndimage import map_coordinates
from tqdm.auto import tqdm

from sb3_hjsafe.envs.dubins import DISCRETE_TURNS, DubinsCarEnv
from sb3_hjsafe.shield import SafetyCritic


@dataclass
class DubinsBRS:
    """Safety values on a grid: ``values[i, j, k]`` is ``V(xs[i], ys[j], thetas[k])``; ``V < 0`` is the BRS."""

    xs: np.ndarray
    ys: np.ndarray
    thetas: np.ndarray
    values: np.ndarray
    iterations: int

    def value_at(self, states: np.ndarray) -> np.ndarray:
        """``V`` at arbitrary ``(..., 3)`` states, interpolated on the grid (periodic in theta)."""
        states = np.asarray(states, dtype=np.float64)
        coords = np.stack(
            [
                (states[..., 0] - self.xs[0]) / (self.xs[1] - self.xs[0]),
                (states[..., 1] - self.ys[0]) / (self.ys[1] - self.ys[0]),
                ((states[..., 2] - self.thetas[0]) / (self.thetas[1] - self.thetas[0])) % len(self.thetas),
            ]
        ).reshape(3, -1)
        padded = np.concatenate([self.values, self.values[:, :, :1]], axis=2)
        return map_coordinates(padded, coords, order=1, mode="nearest").reshape(states.shape[:-1])

    def slice_at(self, theta: float) -> np.ndarray:
        """``V(x, y, theta)`` on the ``(x, y)`` grid, interpolated in theta, shape ``(len(xs), len(ys))``."""
        step = self.thetas[1] - self.thetas[0]
        position = ((theta - self.thetas[0]) / step) % len(self.thetas)
        low = int(np.floor(position))
        weight = position - low
        high = (low + 1) % len(self.thetas)
        return (1 - weight) * self.values[:, :, low] + weight * self.values[:, :, high]


def solve_dubins_brs(
    env: DubinsCarEnv,
    n_xy: int = 121,
    n_theta: int = 72,
    turns: np.ndarray = DISCRETE_TURNS,
    gamma: float = 1.0,
    tol: float = 1e-5,
    max_iterations: int = 2_000,
    progress_bar: bool = False,
) -> DubinsBRS:
    """Ground-truth safety values of ``env``'s dynamics by value iteration (see the module docstring).

    :param env: the Dubins car whose geometry and dynamics are solved.
    :param n_xy: grid points along x and along y, over the whole arena.
    :param n_theta: grid points along theta (periodic).
    :param turns: the turn commands available (the discrete env's three by default).
    :param gamma: discount; ``1`` (default) is the true BRS, ``< 1`` solves the discounted equation
        ``V = (1 - gamma) h + gamma min(h, max_a V')`` that an HJ critic learns.
    :param tol: stop when no value changes by more than this in one sweep.
    :param max_iterations: stop after this many sweeps in any case.
    :param progress_bar: show a progress bar over the sweeps.

    Solutions for the package's own :class:`DubinsCarEnv` are kept for the process (keyed by the geometry, the
    dynamics and the solver's settings; the image options play no part), so an evaluation that needs the same BRS
    again (validation and test starts, several models) solves it once. Their arrays are read-only.
    """
    if type(env) is DubinsCarEnv:  # a subclass may change the dynamics: solved anew
        cfg = env.config
        geometry = (cfg.arena, cfg.speed, cfg.dt, cfg.max_turn_rate, tuple(map(tuple, cfg.hazards)), cfg.hazard_radius)
        settings = (n_xy, n_theta, tuple(np.asarray(turns, dtype=np.float64).tolist()), gamma, tol, max_iterations)
        return _solve_once(geometry, settings, progress_bar)
    return _solve(env, n_xy, n_theta, turns, gamma, tol, max_iterations, progress_bar)


#: solutions kept for the process, by geometry and solver settings (see :func:`solve_dubins_brs`)
_SOLVED: dict[tuple, DubinsBRS] = {}


def _solve_once(geometry: tuple, settings: tuple, progress_bar: bool) -> DubinsBRS:
    if (geometry, settings) not in _SOLVED:
        arena, speed, dt, max_turn_rate, hazards, hazard_radius = geometry
        env = DubinsCarEnv(
            arena=arena, speed=speed, dt=dt, max_turn_rate=max_turn_rate, hazards=hazards, hazard_radius=hazard_radius
        )
        n_xy, n_theta, turns, gamma, tol, max_iterations = settings
        brs = _solve(env, n_xy, n_theta, np.array(turns), gamma, tol, max_iterations, progress_bar)
        for array in (brs.xs, brs.ys, brs.thetas, brs.values):
            array.flags.writeable = False  # shared by every caller
        if len(_SOLVED) >= 8:
            _SOLVED.pop(next(iter(_SOLVED)))  # the oldest
        _SOLVED[geometry, settings] = brs
    return _SOLVED[geometry, settings]


def _solve(
    env: DubinsCarEnv,
    n_xy: int,
    n_theta: int,
    turns: np.ndarray,
    gamma: float,
    tol: float,
    max_iterations: int,
    progress_bar: bool,
) -> DubinsBRS:
    a = env.config.arena
    xs, ys = np.linspace(-a, a, n_xy), np.linspace(-a, a, n_xy)
    thetas = np.linspace(-np.pi, np.pi, n_theta, endpoint=False)
    grid = np.stack(np.meshgrid(xs, ys, thetas, indexing="ij"), axis=-1)
    margins = env.margin(grid[..., 0], grid[..., 1])
    successors, inside, exit_values = [], [], []
    for turn in turns:
        nxt = env.dynamics(grid, turn)
        coords = np.stack(
            [
                (nxt[..., 0] + a) / (xs[1] - xs[0]),
                (nxt[..., 1] + a) / (ys[1] - ys[0]),
                (nxt[..., 2] - thetas[0]) / (thetas[1] - thetas[0]),
            ]
        ).reshape(3, -1)
        is_inside = (np.abs(nxt[..., 0]) <= a) & (np.abs(nxt[..., 1]) <= a)
        successors.append(coords)
        inside.append(is_inside)
        exit_values.append(env.margin(nxt[..., 0], nxt[..., 1]))
    values = np.array(margins, dtype=np.float64)
    iterations = 0
    with tqdm(total=max_iterations, desc="ground-truth BRS", disable=not progress_bar, leave=False) as bar:
        while iterations < max_iterations:
            iterations += 1
            # theta is periodic: pad one slice so interpolation wraps around.
            padded = np.concatenate([values, values[:, :, :1]], axis=2)
            best = np.full(values.shape, -np.inf)
            for coords, is_inside, exit_value in zip(successors, inside, exit_values, strict=True):
                c = coords.copy()
                c[2] %= len(thetas)
                following = map_coordinates(padded, c, order=1, mode="nearest").reshape(values.shape)
                best = np.maximum(best, np.where(is_inside, following, exit_value))
            new = (1.0 - gamma) * margins + gamma * np.minimum(margins, best)
            change = float(np.abs(new - values).max())
            values = new
            bar.update(1)
            bar.set_postfix(change=f"{change:.2e}")
            if change < tol:
                break
    return DubinsBRS(xs=xs, ys=ys, thetas=thetas, values=values, iterations=iterations)


def learned_value_map(
    value_fn: Callable[[np.ndarray], np.ndarray],
    env: DubinsCarEnv,
    xs: np.ndarray,
    ys: np.ndarray,
    theta: float,
    batch_size: int = 256,
) -> np.ndarray:
    """``value_fn`` (e.g. ``model.value``) on images of the car rendered at every ``(x, y)``, shape ``(len(xs), len(ys))``."""
    points = [(x, y) for x in xs for y in ys]
    values = np.empty(len(points), dtype=np.float64)
    for start in range(0, len(points), batch_size):
        chunk = points[start : start + batch_size]
        images = np.stack([env.render_state(x, y, theta) for x, y in chunk])
        observation: object = images
        if env.config.proprio:
            proprio = np.array([[x, y, theta] for x, y in chunk], dtype=np.float32)
            observation = {"image": images, "proprio": proprio}
        values[start : start + len(chunk)] = value_fn(observation)  # type: ignore[arg-type]
    return values.reshape(len(xs), len(ys))


def compare_unsafe_sets(learned: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Agreement of two value maps on the same grid: IoU of ``{V < 0}`` and the rate of unsafe states called safe."""
    learned_unsafe, true_unsafe = learned < 0, truth < 0
    union = np.logical_or(learned_unsafe, true_unsafe).sum()
    missed = np.logical_and(true_unsafe, ~learned_unsafe).sum()
    false_alarms = np.logical_and(~true_unsafe, learned_unsafe).sum()
    return {
        "iou": float(np.logical_and(learned_unsafe, true_unsafe).sum() / union) if union else 1.0,
        "unsafe_called_safe": float(missed / true_unsafe.sum()) if true_unsafe.any() else 0.0,
        "safe_called_unsafe": float(false_alarms / (~true_unsafe).sum()) if (~true_unsafe).any() else 0.0,
    }


def plot_brs(
    path: str | Path,
    env: DubinsCarEnv,
    xs: np.ndarray,
    ys: np.ndarray,
    maps: dict[str, np.ndarray],
    theta: float,
) -> Path:
    """Side-by-side BRS figure (the paper's style: BRS in red, hazards outlined, goal in green); written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    from sb3_hjsafe.common.utils import atomic_path

    fig, axes = plt.subplots(1, len(maps), figsize=(3.6 * len(maps), 3.6), squeeze=False)
    # imshow extents are pixel edges: half a grid step beyond the first and last grid points
    dx, dy = (xs[1] - xs[0]) / 2, (ys[1] - ys[0]) / 2
    extent = (xs[0] - dx, xs[-1] + dx, ys[0] - dy, ys[-1] + dy)
    for ax, (title, values) in zip(axes[0], maps.items(), strict=True):
        ax.imshow((values < 0).T, origin="lower", extent=extent, cmap=ListedColormap(["white", "tab:red"]), vmin=0, vmax=1)
        ax.contour(xs, ys, values.T, levels=[0.0], colors="k", linewidths=0.8)
        for cx, cy in env.config.hazards:
            ax.add_patch(plt.Circle((cx, cy), env.config.hazard_radius, fill=False, ls="--", color="0.3"))
        ax.add_patch(plt.Circle(env.config.goal, env.config.goal_radius, color="tab:green", alpha=0.6))
        ax.set_title(title)
        ax.set_aspect("equal")
        ax.set_xlabel("x")
    axes[0][0].set_ylabel("y")
    fig.suptitle(f"BRS (V < 0, red) at theta = {theta:.2f} rad")
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path


def dubins_options_of(model: SafetyCritic | Any) -> dict[str, Any]:
    """The Dubins image size and proprioception setting a safety model was trained with (from its observation space)."""
    space = model.observation_space
    proprio = isinstance(space, spaces.Dict)
    image_space = space["image"] if proprio else space  # type: ignore[index]
    shape = tuple(image_space.shape or ())
    if len(shape) != 3:
        raise ValueError(f"expected a model trained on Dubins images, its observation space is {space}")
    return {"image_size": int(shape[1] if shape[0] == 3 else shape[0]), "proprio": proprio}


def brs_comparison(
    model: Any,
    env: DubinsCarEnv,
    figure_path: str | Path | None = None,
    theta: float = 0.0,
    n_xy: int = 61,
    truth: DubinsBRS | None = None,
    progress_bar: bool = True,
) -> dict[str, Any]:
    """IoU of the learned unsafe set ``{max_a Q < 0}`` with the true BRS at ``theta``, on an ``n_xy^2`` grid.

    ``model`` is a trained HJ model (anything with ``value(raw observations)``).

    The ground truth (``truth``, else solved here on a 121 x 121 x 72 grid) is read at the learned map's grid points.
    """
    if truth is None:
        truth = solve_dubins_brs(env, progress_bar=progress_bar)
    step = (len(truth.xs) - 1) // (n_xy - 1)
    if (len(truth.xs) - 1) % (n_xy - 1):
        raise ValueError(f"n_xy - 1 must divide {len(truth.xs) - 1}, got n_xy={n_xy}")
    xs, ys = truth.xs[::step], truth.ys[::step]
    true_map = truth.slice_at(theta)[::step, ::step]
    learned = learned_value_map(model.value, env, xs, ys, theta)
    metrics: dict[str, Any] = {"theta": theta, "grid": n_xy, **compare_unsafe_sets(learned, true_map)}
    if figure_path is not None:
        plot_brs(figure_path, env, xs, ys, {"learned V(z) = max_a Q": learned, "ground truth": true_map}, theta)
        metrics["figure"] = str(figure_path)
    metrics["true_unsafe_fraction"] = float(np.mean(true_map < 0))
    metrics["learned_unsafe_fraction"] = float(np.mean(learned < 0))
    return metrics


class GroundTruthCritic:
    """The true BRS value as a safety critic: the ceiling any learned Dubins filter can reach on a test set.

    Privileged: it ignores the observation and reads the car's state from the environment it is bound to, so
    ``Q(s, a) = V(f(s, a))`` with ``V`` from :func:`solve_dubins_brs` and ``f`` the env's own step (discrete
    turns only). Wrap it like any trained critic: ``ShieldedPolicy(DubinsPID(env), GroundTruthCritic(env, truth))``.

    :param env: the (single, not vectorized) Dubins environment it shields.
    :param truth: the solved values (default: solved now for ``env``'s geometry).
    """

    #: it reads the env's state, not latents: the batch a filter converts is its input as it is
    latent_encoder = None
    backbone_spec = None

    def __init__(self, env: Any, truth: DubinsBRS | None = None) -> None:
        car = getattr(env, "unwrapped", None)
        if not isinstance(car, DubinsCarEnv) or car.continuous:
            raise TypeError(f"GroundTruthCritic needs a discrete sb3_hjsafe Dubins env, got {type(car).__name__}")
        self.car, self.observation_space, self.action_space = car, env.observation_space, env.action_space
        self.truth = truth if truth is not None else solve_dubins_brs(car)

    def encode_batch(self, batch: Any) -> Any:
        """The batch itself: the critic ignores observations."""
        return batch

    def _q_values(self, observation: Any) -> np.ndarray:
        first = observation[next(iter(observation))] if isinstance(observation, dict) else observation
        if len(first) != 1:
            raise ValueError(f"GroundTruthCritic shields one environment: got a batch of {len(first)} observations")
        successors = self.car.dynamics(self.car.state, DISCRETE_TURNS)  # (n_turns, 3)
        return self.truth.value_at(successors)[None]

    def latent_q_value(self, observation: Any, actions: np.ndarray) -> np.ndarray:
        """``V(f(s, a))`` of the bound env's current state ``s``, shape ``(1,)``."""
        return self._q_values(observation)[0, np.asarray(actions, dtype=np.int64).reshape(-1)]

    def latent_value(self, observation: Any) -> np.ndarray:
        """``max_a V(f(s, a))``, shape ``(1,)``."""
        return self._q_values(observation).max(axis=1)

    def latent_safe_action(self, observation: Any) -> np.ndarray:
        """``argmax_a V(f(s, a))``, shape ``(1,)``."""
        return self._q_values(observation).argmax(axis=1)
