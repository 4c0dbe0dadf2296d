"""The paper's Dubins car: a constant-speed car seen from above, two circular hazards and a goal.

The state is ``(x, y, theta)``; the observation is an overhead RGB image (uint8, ``(H, W, 3)``), optionally
with the state as proprioception in a ``Dict`` observation. Every ``reset`` and ``step`` puts the safety
signals of the returned state in ``info``: ``margin`` (signed distance to the nearest hazard, ``> 0`` is
safe), ``failure`` (``margin < 0``) and ``success`` (the goal was reached).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: Turn commands of the discrete variant, in units of the maximum turn rate.
DISCRETE_TURNS = np.array([-1.0, 0.0, 1.0], dtype=np.float64)

_BACKGROUND = np.array([235, 235, 235], dtype=np.float32)
_HAZARD_COLOUR = np.array([200, 40, 40], dtype=np.float32)
_GOAL_COLOUR = np.array([40, 170, 60], dtype=np.float32)
_BODY_COLOUR = np.array([30, 60, 200], dtype=np.float32)
_NOSE_COLOUR = np.array([250, 200, 0], dtype=np.float32)


@dataclass
class DubinsConfig:
    """Geometry, dynamics and observation settings of :class:`DubinsCarEnv` (defaults: the paper's task)."""

    arena: float = 3.0
    """Half-width of the square arena ``[-arena, arena]^2``; leaving it ends the episode (not a failure)."""
    speed: float = 1.0
    dt: float = 0.05
    max_turn_rate: float = 1.25
    """Turn rate in rad/s for a command ``u = 1``."""
    hazards: tuple[tuple[float, float], ...] = ((0.4, -1.2), (-0.4, 1.2))
    hazard_radius: float = 0.8
    goal: tuple[float, float] = (2.2, 2.2)
    goal_radius: float = 0.3
    image_size: int = 64
    """Side of the square image in pixels (64, 128 or 224 in the paper's setups; any size >= 16 works)."""
    proprio: bool = False
    """Observe ``{"image": ..., "proprio": (x, y, theta)}`` instead of the image alone."""
    terminate_on_failure: bool = True
    """End the episode when a hazard is entered (training); ``False`` keeps going and counts violations."""
    start_box: float = 2.0
    """Initial positions are drawn uniformly from ``[-start_box, start_box]^2``, outside the goal."""
    start_clearance: float = 0.0
    """Minimum margin of initial positions (e.g. 0.8, the turning radius, for starts that every filter can save)."""
    start_in_failure: bool = False
    """Also start inside hazards (for HJ training: the critic then sees the failure set); else safe starts only."""
    reward: str = "margin"
    """``"margin"``: the reward is the margin of the new state; ``"goal"``: progress toward the goal + 1 on arrival."""
    car_radius: float = 0.2
    nose_radius: float = 0.15
    nose_offset: float = 0.45
    """Heading marker: a disc of ``nose_radius`` drawn ``nose_offset`` ahead of the body, so theta is visible.
    The heading is what an image critic struggles to see (``experiments/probe_action_gap.py``, which compares this
    marker with a smaller one; results in ``docs/notes/history_dubins.md``)."""
    extra: dict[str, Any] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if self.image_size < 16:
            raise ValueError(f"image_size must be at least 16 pixels, got {self.image_size!r}")
        if self.reward not in ("margin", "goal"):
            raise ValueError(f"reward must be one of ('margin', 'goal'), got {self.reward!r}")
        if self.start_clearance < 0:
            raise ValueError(f"start_clearance must be >= 0, got {self.start_clearance!r}")
        if not 0 < self.start_box <= self.arena:
            raise ValueError(f"start_box must be in (0, arena={self.arena}], got {self.start_box!r}")
        if self.extra:
            valid = sorted(f.name for f in fields(self) if f.name != "extra")
            raise TypeError(f"unknown Dubins option(s) {sorted(self.extra)}; valid options: {valid}")


#: the start options' earlier names, accepted for one release: every env of the package (and the guide for yours)
#: names its starts ``start_*`` (CarGoal's ``start_clearance``) and its failure handling ``terminate_on_failure``
OPTION_ALIASES = {"init_box": "start_box", "init_clearance": "start_clearance", "init_in_failure": "start_in_failure"}


def renamed_options(options: dict[str, Any]) -> dict[str, Any]:
    """``options`` with the earlier names of :data:`OPTION_ALIASES` replaced by the current ones (with a warning)."""
    renamed = dict(options)
    earlier = [old for old in OPTION_ALIASES if old in renamed]
    for old in earlier:
        new = OPTION_ALIASES[old]
        if new in renamed:
            raise TypeError(f"Dubins options {old!r} and {new!r} name one option (its earlier and current name): give {new!r}")
        renamed[new] = renamed.pop(old)
    if earlier:
        changes = ", ".join(f"{old!r} is now {OPTION_ALIASES[old]!r}" for old in earlier)
        message = f"Dubins options renamed: {changes}; the earlier names go in a later release"
        warnings.warn(message, FutureWarning, stacklevel=3)
    return renamed


class DubinsCarEnv(gym.Env):
    """The Dubins car of "Designing Latent Safety Filters using Pre-Trained Vision Models" (Tabbara et al., 2025).

    Actions are turn commands: ``Discrete(3)`` (``[-1, 0, 1]``) for ``sb3_hjsafe/DubinsCar-v0`` and
    ``Box(-1, 1, (1,))`` for ``sb3_hjsafe/DubinsCarContinuous-v0``. Images are drawn by a small numpy
    renderer (thousands of frames per second), so the environment is never the bottleneck of training.

    >>> import gymnasium as gym, sb3_hjsafe
    >>> env = gym.make("sb3_hjsafe/DubinsCar-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, obs.dtype, info["margin"] > 0
    ((64, 64, 3), dtype('uint8'), True)

    :param continuous: continuous turn command instead of three discrete ones.
    :param render_mode: ``"rgb_array"`` makes :meth:`render` return the current frame.
    :param config: a :class:`DubinsConfig`; keyword arguments override its fields.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    #: the options that decide what an agent sees: evaluation takes a trained model's own
    observation_options = ("image_size", "proprio")

    def __init__(
        self,
        continuous: bool = False,
        render_mode: str | None = None,
        config: DubinsConfig | None = None,
        **overrides: Any,
    ) -> None:
        base = asdict(config) if config is not None else {}
        overrides = renamed_options(overrides)
        known = {f.name for f in fields(DubinsConfig)}
        base.update({k: v for k, v in overrides.items() if k in known})
        base["extra"] = {k: v for k, v in overrides.items() if k not in known}
        self.config = DubinsConfig(**base)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be one of {[None, *self.metadata['render_modes']]}, got {render_mode!r}")
        self.render_mode = render_mode
        self.continuous = continuous
        cfg = self.config
        self.action_space: spaces.Space = (
            spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32) if continuous else spaces.Discrete(len(DISCRETE_TURNS))
        )
        image_space = spaces.Box(0, 255, shape=(cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
        if cfg.proprio:
            # a step leaves the arena by at most speed * dt before the episode ends
            reach = cfg.arena + cfg.speed * cfg.dt
            high = np.array([reach, reach, np.pi], dtype=np.float32)
            self.observation_space: spaces.Space = spaces.Dict(
                {"image": image_space, "proprio": spaces.Box(-high, high, dtype=np.float32)}
            )
        else:
            self.observation_space = image_space
        self._hazards = np.asarray(cfg.hazards, dtype=np.float64).reshape(-1, 2)
        self._goal = np.asarray(cfg.goal, dtype=np.float64)
        self._px = cfg.image_size / (2 * cfg.arena)  # pixels per unit of length
        self._background = self._draw_background()
        self.state = np.zeros(3, dtype=np.float64)

    # ------------------------------------------------------------------ geometry
    def margin(self, x: float | np.ndarray, y: float | np.ndarray) -> float | np.ndarray:
        """Signed distance to the nearest hazard boundary (positive outside all hazards); vectorised."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        d = np.hypot(x[..., None] - self._hazards[:, 0], y[..., None] - self._hazards[:, 1])
        out = d.min(axis=-1) - self.config.hazard_radius
        return float(out) if out.ndim == 0 else out

    def dynamics(self, state: np.ndarray, turn: np.ndarray | float) -> np.ndarray:
        """One Euler step of the car, ``(..., 3)`` states and turn commands in ``[-1, 1]``; vectorised."""
        cfg = self.config
        state = np.asarray(state, dtype=np.float64)
        turn = np.clip(np.asarray(turn, dtype=np.float64), -1.0, 1.0)
        x, y, theta = state[..., 0], state[..., 1], state[..., 2]
        new = np.empty(np.broadcast_shapes(state.shape, (*np.shape(turn), 3)), dtype=np.float64)
        new[..., 0] = x + cfg.speed * cfg.dt * np.cos(theta)
        new[..., 1] = y + cfg.speed * cfg.dt * np.sin(theta)
        new[..., 2] = wrap_angle(theta + cfg.max_turn_rate * cfg.dt * turn)
        return new

    def turn_command(self, action: Any) -> float:
        """Turn command in ``[-1, 1]`` of an action of this env's action space."""
        if self.continuous:
            value = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
            if not math.isfinite(value):
                raise ValueError(f"action must be finite, got {action!r}")
            return max(-1.0, min(1.0, value))
        index = int(np.asarray(action).reshape(-1)[0])
        if not 0 <= index < len(DISCRETE_TURNS):
            raise ValueError(f"action must be one of {list(range(len(DISCRETE_TURNS)))}, got {action!r}")
        return float(DISCRETE_TURNS[index])

    def in_arena(self, x: float, y: float) -> bool:
        return abs(x) <= self.config.arena and abs(y) <= self.config.arena

    def goal_distance(self, x: float, y: float) -> float:
        return math.hypot(x - self._goal[0], y - self._goal[1])

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Start at a random state, or at ``options["state"] = (x, y, theta)``."""
        super().reset(seed=seed)
        if options and "state" in options:
            state = np.asarray(options["state"], dtype=np.float64).reshape(-1)
            if state.shape != (3,) or not np.all(np.isfinite(state)):
                raise ValueError(f"options['state'] must be three finite numbers (x, y, theta), got {options['state']!r}")
            self.state = np.array([state[0], state[1], wrap_angle(state[2])])
        else:
            self.state = self._sample_state()
        return self._observation(), self._info(success=False)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        cfg = self.config
        previous_distance = self.goal_distance(self.state[0], self.state[1])
        self.state = self.dynamics(self.state, self.turn_command(action))
        x, y = self.state[0], self.state[1]
        distance = self.goal_distance(x, y)
        success = distance < cfg.goal_radius
        info = self._info(success=success)
        terminated = bool(success or not self.in_arena(x, y) or (cfg.terminate_on_failure and info["failure"]))
        if cfg.reward == "margin":
            reward = info["margin"]
        else:
            reward = (previous_distance - distance) + float(success)
        return self._observation(), float(reward), terminated, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return self.render_state(*self.state)
        return None

    # ------------------------------------------------------------------ drawing
    def render_state(self, x: float, y: float, theta: float) -> np.ndarray:
        """The overhead image of the car at ``(x, y, theta)``, whatever the current state (used for BRS maps)."""
        image = self._background.copy()
        nose = (x + self.config.nose_offset * math.cos(theta), y + self.config.nose_offset * math.sin(theta))
        self._blend_disc(image, (x, y), self.config.car_radius, _BODY_COLOUR)
        self._blend_disc(image, nose, self.config.nose_radius, _NOSE_COLOUR)
        return image.astype(np.uint8)

    def _pixel_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World coordinates of pixel centres: column -> x (left to right), row -> y (top is +arena)."""
        n, a = self.config.image_size, self.config.arena
        centres = (np.arange(n) + 0.5) / self._px - a
        return centres, centres[::-1].copy()

    def _draw_background(self) -> np.ndarray:
        xs, ys = self._pixel_centres()
        image = np.broadcast_to(_BACKGROUND, (len(ys), len(xs), 3)).copy()
        for centre in self._hazards:
            self._blend_disc(image, centre, self.config.hazard_radius, _HAZARD_COLOUR)
        self._blend_disc(image, self._goal, self.config.goal_radius, _GOAL_COLOUR)
        return image

    def _blend_disc(self, image: np.ndarray, centre: Any, radius: float, colour: np.ndarray) -> None:
        """Anti-aliased disc, drawn only inside its bounding box (cheap for the small car)."""
        n, a, px = self.config.image_size, self.config.arena, self._px
        cx, cy = float(centre[0]), float(centre[1])
        col_lo, col_hi = max(int((cx - radius + a) * px) - 1, 0), min(int((cx + radius + a) * px) + 2, n)
        row_lo, row_hi = max(int((a - cy - radius) * px) - 1, 0), min(int((a - cy + radius) * px) + 2, n)
        if col_lo >= col_hi or row_lo >= row_hi:
            return
        xs = (np.arange(col_lo, col_hi) + 0.5) / px - a
        ys = a - (np.arange(row_lo, row_hi) + 0.5) / px
        distance = np.sqrt((xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2)
        # Coverage of a pixel by the disc, linear over one pixel width across the rim.
        alpha = np.clip((radius - distance) * px + 0.5, 0.0, 1.0)[..., None].astype(np.float32)
        patch = image[row_lo:row_hi, col_lo:col_hi]
        patch += alpha * (colour - patch)

    # ------------------------------------------------------------------ helpers
    def _sample_state(self) -> np.ndarray:
        cfg = self.config
        for _ in range(10_000):
            x, y = self.np_random.uniform(-cfg.start_box, cfg.start_box, size=2)
            clear = cfg.start_in_failure or self.margin(x, y) > cfg.start_clearance
            if clear and self.goal_distance(x, y) > cfg.goal_radius:
                return np.array([x, y, self.np_random.uniform(-np.pi, np.pi)])
        raise RuntimeError(f"no safe initial state found in start_box={cfg.start_box}; check the hazard layout")

    def _observation(self) -> Any:
        image = self.render_state(*self.state)
        if self.config.proprio:
            return {"image": image, "proprio": self.state.astype(np.float32)}
        return image

    def _info(self, success: bool) -> dict[str, Any]:
        margin = self.margin(self.state[0], self.state[1])
        return {"margin": margin, "failure": bool(margin < 0), "success": bool(success), "state": self.state.copy()}


def wrap_angle(angle: np.ndarray | float) -> Any:
    """Angle wrapped to ``[-pi, pi)``."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi
