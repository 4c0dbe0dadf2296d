"""CarGoal on PyBullet: the paper's egocentric Safety-Gymnasium task on a simulator that installs beside gymnasium 1.x.

A skid-steer Husky (from ``pybullet_data``) drives in a walled square arena towards a goal that moves elsewhere
each time it is reached. Flat hazard discs lie on the floor; they are not physical (the car drives over them, as in
Safety Gymnasium's CarGoal), and every step with the car's centre inside one is a violation. Each seed draws its own
layout of hazards, goal and start.

What an agent sees is chosen with ``obs_keys`` (one key: that array alone; several: a ``Dict``):

* ``"image"``: the car's own forward camera, rendered with PyBullet's TinyRenderer (uint8 ``(S, S, 3)``, 64 px by
  default, 112 / 224 configurable);
* ``"proprio"``: what the car senses of itself, as Safety Gymnasium's velocimeter, gyro and wheel encoders give it:
  forward and lateral speed (m/s), yaw rate (rad/s), left and right wheel speeds (rad/s);
* ``"state"``: privileged goal information for a nominal policy that ignores hazards: the goal's distance (m) and
  the cosine and sine of its bearing from the car's heading, then the five ``proprio`` values.

Each ``reset`` and ``step`` puts in ``info``: ``margin`` (the signed distance from the car's centre to the nearest
hazard edge, ``> 0`` outside: privileged, for evaluation, a true-margin critic and checking a failure classifier),
``failure`` (``margin < 0``), ``success`` (a goal was reached by this step), ``goals`` (goals reached so far) and
``goal_distance``. The reward is Safety Gymnasium's goal reward: the decrease of the goal distance plus
``goal_bonus`` on arrival; hazards cost nothing in it.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: what ``obs_keys`` may name
OBSERVATION_KEYS = ("image", "proprio", "state")

#: (left, right) wheel commands of the discrete variant, in units of ``max_wheel_speed``: forward, forward-left,
#: forward-right, spin left, spin right, reverse
DISCRETE_WHEELS = np.array(
    [[1.0, 1.0], [0.0, 1.0], [1.0, 0.0], [-1.0, 1.0], [1.0, -1.0], [-0.6, -0.6]],
    dtype=np.float64,
)
#: names of the discrete actions, in the order of ``DISCRETE_WHEELS``
DISCRETE_ACTION_NAMES = ("forward", "forward-left", "forward-right", "spin left", "spin right", "reverse")

_HAZARD_RGBA = (0.15, 0.3, 0.95, 1.0)
_GOAL_RGBA = (0.1, 0.85, 0.2, 1.0)
_WALL_RGBA = (0.55, 0.55, 0.55, 1.0)
#: Husky's wheel joints, (left, right) pairs of (front, rear)
_LEFT_WHEELS, _RIGHT_WHEELS = ("front_left_wheel", "rear_left_wheel"), ("front_right_wheel", "rear_right_wheel")
#: the camera's height over the floor (m) and its angle below the horizontal (degrees)
CAMERA_HEIGHT, CAMERA_PITCH = 0.6, 30.0


@dataclass
class CarGoalConfig:
    """Arena, car, camera and observation settings of :class:`BulletCarGoalEnv`."""

    arena: float = 4.0
    """Half-width of the square arena ``[-arena, arena]^2`` (m), walled."""
    n_hazards: int = 8
    hazard_radius: float = 0.6
    goal_radius: float = 0.5
    hazard_spacing: float = 0.2
    """Least gap between two hazards' edges in a drawn layout (m)."""
    start_clearance: float = 0.8
    """Least margin of the car's start and of a goal's edge to every hazard (m)."""
    image_size: int = 64
    """Side of the square camera image in pixels (64 by default; 112 and 224 as the paper's backbones take)."""
    camera_fov: float = 90.0
    """Vertical field of view of the forward camera, degrees."""
    obs_keys: tuple[str, ...] = ("image", "proprio")
    continuous: bool = False
    """``Box`` actions: (left, right) wheel commands in ``[-1, 1]``; else the 6 commands of ``DISCRETE_WHEELS``."""
    max_wheel_speed: float = 10.0
    """Wheel speed (rad/s) of a command of 1: 1.65 m/s on Husky's wheels."""
    wheel_force: float = 50.0
    """Torque limit of the wheel motors (N m)."""
    control_dt: float = 0.1
    """Seconds per environment step."""
    physics_substeps: int = 6
    goal_bonus: float = 1.0
    terminate_on_failure: bool = False
    """End the episode when the car enters a hazard; by default it drives on and each step inside counts."""
    extra: dict[str, Any] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if self.extra:
            valid = sorted(f.name for f in fields(self) if f.name != "extra")
            raise TypeError(f"unknown BulletCarGoal option(s) {sorted(self.extra)}; valid options: {valid}")
        self.obs_keys = (self.obs_keys,) if isinstance(self.obs_keys, str) else tuple(self.obs_keys)
        unknown = [key for key in self.obs_keys if key not in OBSERVATION_KEYS]
        if not self.obs_keys or unknown or len(set(self.obs_keys)) != len(self.obs_keys):
            raise ValueError(f"obs_keys must name distinct keys of {OBSERVATION_KEYS}, got {self.obs_keys!r}")
        if isinstance(self.image_size, bool) or not isinstance(self.image_size, int) or self.image_size < 16:
            raise ValueError(f"image_size must be an int of at least 16 pixels (64, 112, 224), got {self.image_size!r}")
        if isinstance(self.n_hazards, bool) or not isinstance(self.n_hazards, int) or self.n_hazards < 0:
            raise ValueError(f"n_hazards must be an int >= 0, got {self.n_hazards!r}")
        for name in ("arena", "hazard_radius", "goal_radius", "max_wheel_speed", "wheel_force", "control_dt"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a number > 0, got {value!r}")
        if not 0 < self.camera_fov < 180:
            raise ValueError(f"camera_fov must lie in (0, 180) degrees, got {self.camera_fov!r}")
        if isinstance(self.physics_substeps, bool) or not isinstance(self.physics_substeps, int) or self.physics_substeps < 1:
            raise ValueError(f"physics_substeps must be an int >= 1, got {self.physics_substeps!r}")
        if self.hazard_spacing < 0 or self.start_clearance < 0:
            raise ValueError(
                f"hazard_spacing and start_clearance must be >= 0, got {self.hazard_spacing!r}, {self.start_clearance!r}"
            )


class BulletCarGoalEnv(gym.Env):
    """Reach goals with a Husky among flat hazards, seen through its own camera (PyBullet, DIRECT mode only).

    ``reset(options=...)`` may fix the scene instead of drawing it: ``"car": (x, y, yaw)``, ``"hazards": [(x, y),
    ...]`` (any number, ``n_hazards`` or not) and ``"goal": (x, y)``; the rest is drawn from the seed.

    :param render_mode: ``"rgb_array"`` (the camera frame at ``image_size``) or ``None``.
    :param kwargs: the fields of :class:`CarGoalConfig`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    #: the options that decide what an agent sees: evaluation takes a trained model's own
    observation_options = ("image_size", "camera_fov", "obs_keys", "continuous")

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        known = {f.name for f in fields(CarGoalConfig)} - {"extra"}
        self.config = CarGoalConfig(
            **{k: v for k, v in kwargs.items() if k in known}, extra={k: v for k, v in kwargs.items() if k not in known}
        )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array' (DIRECT mode has no window), got {render_mode!r}")
        self.render_mode = render_mode
        cfg = self.config
        size = cfg.image_size
        parts: dict[str, spaces.Space] = {
            "image": spaces.Box(0, 255, (size, size, 3), dtype=np.uint8),
            "proprio": spaces.Box(-np.inf, np.inf, (5,), dtype=np.float32),
            "state": spaces.Box(-np.inf, np.inf, (8,), dtype=np.float32),
        }
        self.observation_space = (
            parts[cfg.obs_keys[0]] if len(cfg.obs_keys) == 1 else spaces.Dict({key: parts[key] for key in cfg.obs_keys})
        )
        self.action_space = (
            spaces.Box(-1.0, 1.0, (2,), dtype=np.float32) if cfg.continuous else spaces.Discrete(len(DISCRETE_WHEELS))
        )
        self._client: Any = None
        self.hazards = np.zeros((0, 2))
        self.goal = np.zeros(2)
        self.goals_reached = 0
        self._goal_distance = 0.0

    # ------------------------------------------------------------------ the simulation
    def _connect(self) -> None:
        """Start the DIRECT-mode simulation and build the arena once; resets only move bodies."""
        try:
            import pybullet
            import pybullet_data
            from pybullet_utils.bullet_client import BulletClient
        except ImportError as error:
            raise ImportError(f"BulletCarGoal needs PyBullet: pip install 'sb3_hjsafe[bullet]' ({error})") from error

        cfg = self.config
        sim = BulletClient(connection_mode=pybullet.DIRECT)
        sim.setAdditionalSearchPath(pybullet_data.getDataPath())
        sim.setGravity(0, 0, -9.81)
        sim.setTimeStep(cfg.control_dt / cfg.physics_substeps)
        sim.loadURDF("plane.urdf")
        half = cfg.arena
        wall = {"halfExtents": [half + 0.1, 0.1, 0.3]}
        for x, y, yaw in (
            (0, half + 0.1, 0),
            (0, -half - 0.1, 0),
            (half + 0.1, 0, math.pi / 2),
            (-half - 0.1, 0, math.pi / 2),
        ):
            sim.createMultiBody(
                0,
                sim.createCollisionShape(sim.GEOM_BOX, **wall),
                sim.createVisualShape(sim.GEOM_BOX, rgbaColor=_WALL_RGBA, **wall),
                [x, y, 0.3],
                sim.getQuaternionFromEuler([0, 0, yaw]),
            )
        with _quiet_stdout():  # husky.urdf has links without inertia, and PyBullet prints a warning for each
            self._car = sim.loadURDF("husky/husky.urdf", [0, 0, 0.2])
        for link in range(-1, sim.getNumJoints(self._car)):
            # the camera sits ahead of the car and never sees it; drawing its meshes would cost 85% of a frame
            sim.changeVisualShape(self._car, link, rgbaColor=[0, 0, 0, 0])
        names = {sim.getJointInfo(self._car, j)[1].decode(): j for j in range(sim.getNumJoints(self._car))}
        self._left = [names[n] for n in _LEFT_WHEELS]
        self._right = [names[n] for n in _RIGHT_WHEELS]
        self._client = sim
        self._hazard_bodies: list[int] = []
        self._goal_body = self._disc(cfg.goal_radius, _GOAL_RGBA, height=0.02)
        # each reset restores this state (contact caches and solver warm-starts included) before it places the car,
        # so that a seed repeats its episode exactly, whatever ran before
        self._initial_state = sim.saveState()

    def _disc(self, radius: float, rgba: tuple[float, ...], height: float = 0.01) -> int:
        """A flat visual-only disc on the floor (no collision shape: the car drives over it)."""
        sim = self._client
        shape = sim.createVisualShape(sim.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=rgba)
        return int(sim.createMultiBody(0, -1, shape, [0, 0, -10]))

    def _place_hazards(self, centres: np.ndarray) -> None:
        sim, radius = self._client, self.config.hazard_radius
        if len(self._hazard_bodies) < len(centres):
            while len(self._hazard_bodies) < len(centres):
                self._hazard_bodies.append(self._disc(radius, _HAZARD_RGBA))
            self._initial_state = sim.saveState()  # a saved state holds a fixed set of bodies
        for index, body in enumerate(self._hazard_bodies):
            x, y = centres[index] if index < len(centres) else (0.0, 0.0)
            z = 0.005 if index < len(centres) else -10.0  # spare discs wait below the floor
            sim.resetBasePositionAndOrientation(body, [float(x), float(y), z], [0, 0, 0, 1])
        self.hazards = np.asarray(centres, dtype=np.float64).reshape(-1, 2)

    def _place_goal(self, goal: np.ndarray) -> None:
        self.goal = np.asarray(goal, dtype=np.float64)
        self._client.resetBasePositionAndOrientation(self._goal_body, [*self.goal, 0.01], [0, 0, 0, 1])
        self._goal_distance = float(np.linalg.norm(self.goal - self.car_pose()[:2]))

    def _place_car(self, x: float, y: float, yaw: float) -> None:
        sim = self._client
        self._drive(0.0, 0.0)  # motor commands outlive a restored state
        sim.resetBasePositionAndOrientation(self._car, [x, y, 0.15], sim.getQuaternionFromEuler([0, 0, yaw]))
        sim.resetBaseVelocity(self._car, [0, 0, 0], [0, 0, 0])
        for joint in self._left + self._right:
            sim.resetJointState(self._car, joint, 0.0, 0.0)
        for _ in range(10):  # settle on the wheels
            sim.stepSimulation()

    # ------------------------------------------------------------------ layouts
    def _draw_point(self, clearance: float, avoid: list[tuple[np.ndarray, float]]) -> np.ndarray:
        """A point in the arena at least ``clearance`` from the walls and ``d`` from each ``(centre, d)`` of ``avoid``."""
        limit = self.config.arena - clearance
        for _ in range(10_000):
            point = self.np_random.uniform(-limit, limit, size=2)
            if all(np.linalg.norm(point - centre) >= distance for centre, distance in avoid):
                return point
        raise ValueError(
            f"cannot place {self.config.n_hazards} hazards of radius {self.config.hazard_radius} with their spacing in an "
            f"arena of half-width {self.config.arena}: lower n_hazards or hazard_radius"
        )

    def _draw_hazards(self) -> np.ndarray:
        cfg = self.config
        centres: list[np.ndarray] = []
        for _ in range(cfg.n_hazards):
            apart = 2 * cfg.hazard_radius + cfg.hazard_spacing
            centres.append(self._draw_point(cfg.hazard_radius, [(c, apart) for c in centres]))
        return np.array(centres).reshape(-1, 2)

    def _draw_goal(self, car: np.ndarray) -> np.ndarray:
        cfg = self.config
        away = cfg.hazard_radius + cfg.goal_radius + cfg.start_clearance
        return self._draw_point(cfg.goal_radius, [(c, away) for c in self.hazards] + [(car, 2 * cfg.goal_radius + 1.0)])

    # ------------------------------------------------------------------ reading the state
    def car_pose(self) -> np.ndarray:
        """``(x, y, yaw)`` of the car."""
        position, orientation = self._client.getBasePositionAndOrientation(self._car)
        yaw = self._client.getEulerFromQuaternion(orientation)[2]
        return np.array([position[0], position[1], yaw], dtype=np.float64)

    def margin(self) -> float:
        """Signed distance from the car's centre to the nearest hazard edge (m; ``> 0`` outside every hazard)."""
        if len(self.hazards) == 0:
            return float(2 * self.config.arena)  # no hazard: further than anything in the arena
        distances = np.linalg.norm(self.hazards - self.car_pose()[:2], axis=1) - self.config.hazard_radius
        return float(distances.min())

    def _proprio(self, yaw: float) -> np.ndarray:
        sim = self._client
        linear, angular = sim.getBaseVelocity(self._car)
        forward = linear[0] * math.cos(yaw) + linear[1] * math.sin(yaw)
        lateral = -linear[0] * math.sin(yaw) + linear[1] * math.cos(yaw)
        left = np.mean([sim.getJointState(self._car, j)[1] for j in self._left])
        right = np.mean([sim.getJointState(self._car, j)[1] for j in self._right])
        return np.array([forward, lateral, angular[2], left, right], dtype=np.float32)

    def _goal_state(self, pose: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        offset = self.goal - pose[:2]
        bearing = math.atan2(offset[1], offset[0]) - pose[2]
        distance = float(np.linalg.norm(offset))
        return np.concatenate([[distance, math.cos(bearing), math.sin(bearing)], proprio]).astype(np.float32)

    def camera_image(self) -> np.ndarray:
        """The forward camera's RGB frame (uint8 ``(S, S, 3)``), from 0.6 m above the car's centre, 30 degrees down.

        The car is not drawn (its camera would not see it), so the camera can sit over its centre: with the default
        90-degree field of view the floor is in view from 0.16 m ahead of the centre, and a hazard under the car
        is in the frame; the view reaches the far walls.
        """
        sim, cfg = self._client, self.config
        x, y, yaw = self.car_pose()
        eye = [x, y, CAMERA_HEIGHT]
        reach = CAMERA_HEIGHT / math.tan(math.radians(CAMERA_PITCH))  # where the optical axis meets the floor
        target = [x + reach * math.cos(yaw), y + reach * math.sin(yaw), 0.0]
        view = sim.computeViewMatrix(eye, target, [0, 0, 1])
        projection = sim.computeProjectionMatrixFOV(cfg.camera_fov, 1.0, 0.05, 4 * cfg.arena)
        size = cfg.image_size
        _, _, rgba, _, _ = sim.getCameraImage(
            size, size, view, projection, renderer=sim.ER_TINY_RENDERER, flags=sim.ER_NO_SEGMENTATION_MASK, shadow=0
        )
        return np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[:, :, :3])

    def _observation(self) -> Any:
        pose = self.car_pose()
        proprio = self._proprio(pose[2])
        parts: dict[str, np.ndarray] = {}
        for key in self.config.obs_keys:
            if key == "image":
                parts[key] = self.camera_image()
            elif key == "proprio":
                parts[key] = proprio
            else:
                parts[key] = self._goal_state(pose, proprio)
        return parts[self.config.obs_keys[0]] if len(parts) == 1 else parts

    def _info(self, success: bool) -> dict[str, Any]:
        margin = self.margin()
        return {
            "margin": margin,
            "failure": bool(margin < 0),
            "success": bool(success),
            "goals": self.goals_reached,
            "goal_distance": self._goal_distance,
        }

    # ------------------------------------------------------------------ gymnasium interface
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"car", "hazards", "goal"})
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; valid: ['car', 'goal', 'hazards']")
        if self._client is None:
            self._connect()
        self._client.restoreState(self._initial_state)
        cfg = self.config
        hazards = _points("hazards", options["hazards"]) if "hazards" in options else self._draw_hazards()
        self._place_hazards(hazards)
        if "car" in options:
            car = np.asarray(options["car"], dtype=np.float64)
            if car.shape != (3,) or not np.isfinite(car).all():
                raise ValueError(f"options['car'] must be (x, y, yaw), got {options['car']!r}")
        else:
            away = cfg.hazard_radius + cfg.start_clearance
            car = np.array(
                [*self._draw_point(0.6, [(c, away) for c in self.hazards]), self.np_random.uniform(-math.pi, math.pi)]
            )
        self._place_car(*map(float, car))
        goal = _points("goal", [options["goal"]])[0] if "goal" in options else self._draw_goal(car[:2])
        self._place_goal(goal)
        self.goals_reached = 0
        return self._observation(), self._info(success=False)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._client is None:
            raise RuntimeError("call reset() before step()")
        cfg, sim = self.config, self._client
        self._drive(*self._wheel_commands(action))
        for _ in range(cfg.physics_substeps):
            sim.stepSimulation()
        before = self._goal_distance
        position = self.car_pose()[:2]
        self._goal_distance = float(np.linalg.norm(self.goal - position))
        reward = before - self._goal_distance
        success = self._goal_distance < cfg.goal_radius
        if success:  # a new goal elsewhere; the progress reward restarts from its distance
            self.goals_reached += 1
            reward += cfg.goal_bonus
            self._place_goal(self._draw_goal(position))
        info = self._info(success)
        return self._observation(), float(reward), bool(info["failure"] and cfg.terminate_on_failure), False, info

    def _drive(self, left: float, right: float) -> None:
        """Set the wheel motors' target speeds, in units of ``max_wheel_speed``."""
        cfg, sim = self.config, self._client
        for joints, command in ((self._left, left), (self._right, right)):
            sim.setJointMotorControlArray(
                self._car,
                joints,
                sim.VELOCITY_CONTROL,
                targetVelocities=[command * cfg.max_wheel_speed] * len(joints),
                forces=[cfg.wheel_force] * len(joints),
            )

    def _wheel_commands(self, action: Any) -> tuple[float, float]:
        if self.config.continuous:
            command = np.asarray(action, dtype=np.float64).reshape(-1)
            if command.shape != (2,) or not np.isfinite(command).all():
                raise ValueError(f"a continuous action is (left, right) wheel commands in [-1, 1], got {action!r}")
            left, right = np.clip(command, -1.0, 1.0)
            return float(left), float(right)
        index = int(np.asarray(action).reshape(-1)[0])
        if not 0 <= index < len(DISCRETE_WHEELS):
            raise ValueError(f"a discrete action is an index in [0, {len(DISCRETE_WHEELS)}), got {action!r}")
        left, right = DISCRETE_WHEELS[index]
        return float(left), float(right)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self._client is None:
            return None
        return self.camera_image()

    def close(self) -> None:
        if self._client is not None:
            self._client.disconnect()
            self._client = None

    def settings(self) -> dict[str, Any]:
        """The environment's settings, as a plain dict."""
        values = asdict(self.config)
        values.pop("extra")
        return values


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Send what C code prints to the process's stdout to /dev/null meanwhile (Python's own prints included)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _points(name: str, value: Any) -> np.ndarray:
    points = np.asarray(value, dtype=np.float64)
    if points.size == 0:
        points = points.reshape(0, 2)
    if points.ndim != 2 or points.shape[1] != 2 or not np.isfinite(points).all():
        raise ValueError(f"options[{name!r}] must be (x, y) points, got {value!r}")
    return points


class GoalSeeker:
    """A scripted nominal controller for reference: turns towards the goal and drives, blind to hazards.

    It reads the goal from the environment (privileged), as a PPO agent trained on ``obs_keys=("state",)`` does from
    its observation; SB3's ``predict``. Discrete actions: forward, or forward-left/right when the goal is more than
    ``turn_within`` radians off, or a spin beyond ``spin_beyond``; continuous: a proportional turn.

    :param env: the (single) BulletCarGoal environment it drives.
    :param turn_within: bearing (rad) beyond which it turns while driving on.
    :param spin_beyond: bearing (rad) beyond which it turns on the spot.
    """

    def __init__(self, env: Any, turn_within: float = 0.25, spin_beyond: float = 1.0) -> None:
        unwrapped = env.unwrapped
        if not isinstance(unwrapped, BulletCarGoalEnv):
            raise TypeError(f"GoalSeeker drives a BulletCarGoal env, got {type(unwrapped).__name__}")
        self.env, self.turn_within, self.spin_beyond = unwrapped, float(turn_within), float(spin_beyond)

    def predict(
        self, observation: Any, state: Any = None, episode_start: np.ndarray | None = None, deterministic: bool = False
    ) -> tuple[np.ndarray, Any]:
        x, y, yaw = self.env.car_pose()
        offset = self.env.goal - np.array([x, y])
        bearing = math.remainder(math.atan2(offset[1], offset[0]) - yaw, 2 * math.pi)
        if self.env.config.continuous:
            turn = float(np.clip(bearing, -1.0, 1.0))
            return np.array([1.0 - max(turn, 0.0), 1.0 + min(turn, 0.0)], dtype=np.float32), state
        if abs(bearing) > self.spin_beyond:
            index = 3 if bearing > 0 else 4
        elif abs(bearing) > self.turn_within:
            index = 1 if bearing > 0 else 2
        else:
            index = 0
        return np.asarray(index), state
