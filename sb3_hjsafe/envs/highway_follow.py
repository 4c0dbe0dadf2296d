"""Car following on highway-env: the paper's CARLA car-following task on a simulator that installs everywhere.

The ego drives behind a lead vehicle on a one-lane road; the lead changes its target speed at random (it brakes
and speeds up), and the ego must keep its distance. Observations are ego-centred RGB frames from highway-env's own
renderer, square (no distortion), with the proprioception ``(x, y, v, heading)`` beside them in a Dict
(``proprio=False``: the frames alone). One frame shows the gap but not how fast it closes, so ``frame_history=3``
replaces the colour frame by a short history: the greyscale frames of now, ``history_stride`` and
``2 * history_stride`` steps ago in the image's three channels (every image backbone takes it, as it takes an RGB
frame; the ego is fixed in the frame, so the lead's shift between the channels is the closing speed).
``info["margin"]`` is
the bumper-to-bumper gap to the lead minus a closing-speed safe distance
(:func:`~sb3_hjsafe.wrappers.highway.lane_gap_margin`), ``info["failure"]`` is ``margin < 0`` and
``info["crashed"]`` is highway-env's own collision flag; a collision ends the episode unless
``terminate_on_failure=False``. There is no task success (evaluate with ``success_key=None``).
:class:`FollowPID` is the reference controller: a noisy PID on the gap that now and then closes in.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from sb3_hjsafe.wrappers.highway import lane_gap_margin
from sb3_hjsafe.wrappers.history import GreyHistory

#: the ego's accelerations of the discrete variant, m/s^2 (DiscreteAction bins over this range)
ACCELERATION_RANGE = (-6.0, 3.0)
#: the speeds the lead picks its targets from, m/s
LEAD_SPEEDS = (10.0, 30.0)
#: metres of road across the frame (51 ahead of the ego): the PID's 20 m gap and the 33 m it takes to brake away a
#: 20 m/s closing speed at 6 m/s^2 both lie in view
FRAME_METRES = 60.0
#: what ``frame_history`` accepts: one RGB frame, or three greyscale frames in the image's channels
FRAME_HISTORIES = (1, 3)


class RandomSpeedLead(IDMVehicle):
    """An IDM vehicle whose target speed jumps, at random moments, to a random speed: it brakes and speeds up."""

    change_probability = 0.02  # per simulation step
    rng: np.random.Generator

    def act(self, action: Any = None) -> None:
        if self.rng.random() < self.change_probability:
            self.target_speed = float(self.rng.uniform(*LEAD_SPEEDS))
        super().act(action)


class ForwardVehicle(Vehicle):
    """The ego: a vehicle that brakes to a stop and stays there, where highway-env's would drive backwards."""

    def step(self, dt: float) -> None:
        super().step(dt)  # moves at the speed it had, then applies the acceleration
        # (highway-env does not annotate its speed)
        self.speed = max(self.speed, 0.0)  # type: ignore[has-type]


class HighwayFollowEnv(AbstractEnv):
    """Follow a lead vehicle that brakes and speeds up at random; frames and proprioception in, a margin in ``info``.

    ``initial_speed`` is one speed for both cars (20 m/s: the task's episodes) or a ``(low, high)`` range from which
    the ego's and the lead's are drawn apart (gaps that close and open from the first step: for training).

    :param config: highway-env config overrides; the keys of :meth:`default_config` (``image_size``,
        ``frame_history``, ``history_stride``, ``continuous``, ``initial_gap``, ``lead_change_probability``,
        ``min_gap``, ``time_headway``, ``terminate_on_failure``, ``duration`` ...).
    :param render_mode: ``"rgb_array"`` (the default, and the only mode: the frames are the observation).
    :param kwargs: config keys as keyword arguments (``gym.make(..., image_size=112)``).
    """

    #: the options that decide what an agent sees: evaluation takes a trained model's own (training distributions,
    #: such as ``initial_gap``, are left to the task's defaults)
    observation_options = ("image_size", "frame_history", "history_stride", "proprio", "continuous")

    def __init__(self, config: dict | None = None, render_mode: str | None = "rgb_array", **kwargs: Any) -> None:
        unknown = sorted(set(kwargs) - set(self.default_config()))
        if unknown:
            raise ValueError(f"unknown HighwayFollow option(s) {unknown}; valid: {sorted(FOLLOW_OPTIONS)}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"HighwayFollow renders its observations as rgb_array frames; got render_mode={render_mode!r}")
        config = {**(config or {}), **kwargs}
        _check_follow_config(config)
        self._history = GreyHistory(config.get("history_stride", 2))  # (checks the stride)
        super().__init__({**config, **_derived(config)}, render_mode="rgb_array")

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        utils.update_config(
            config,
            {
                "observation": {"type": "Kinematics"},  # replaced by the frames and proprioception below
                "action": {"type": "DiscreteAction", "longitudinal": True, "lateral": False, "actions_per_axis": 5},
                "image_size": 64,
                "frame_history": 1,
                "history_stride": 2,  # steps between the frames of the history
                "proprio": True,
                "continuous": False,
                "lanes_count": 1,
                "initial_speed": 20.0,
                "initial_gap": (20.0, 40.0),
                "lead_change_probability": 0.02,
                "min_gap": 2.0,
                "time_headway": 1.0,
                "horizon": 100.0,
                "terminate_on_failure": True,
                "duration": 40,  # [s]
                "policy_frequency": 5,  # [Hz]
                "simulation_frequency": 15,  # [Hz]
                "centering_position": [0.15, 0.5],  # the ego near the left edge: 51 m of road ahead in view
            },
        )
        return config

    # ------------------------------------------------------------------ spaces and observations
    def define_spaces(self) -> None:
        super().define_spaces()
        size = int(self.config["image_size"])
        image = spaces.Box(0, 255, (size, size, 3), dtype=np.uint8)
        proprio = spaces.Box(-np.inf, np.inf, (4,), dtype=np.float32)
        space: spaces.Space = spaces.Dict({"image": image, "proprio": proprio}) if self.config["proprio"] else image
        self.observation_space = space

    def _observe(self) -> Any:
        frame = self._image()
        if not self.config["proprio"]:
            return frame
        ego = self.vehicle
        proprio = np.array([ego.position[0], ego.position[1], ego.speed, ego.heading], dtype=np.float32)
        return {"image": frame, "proprio": proprio}

    def _image(self) -> np.ndarray:
        """The observed image: the rendered RGB frame, or the greyscale history (newest frame in channel 0)."""
        frame = np.asarray(super().render(), dtype=np.uint8)
        if int(self.config["frame_history"]) == 1:
            return np.ascontiguousarray(frame)
        return self._history.push(frame)

    # ------------------------------------------------------------------ the scene
    def _reset(self) -> None:
        self.road = Road(
            network=RoadNetwork.straight_road_network(1, speed_limit=35), np_random=self.np_random, record_history=False
        )
        lane = self.road.network.get_lane(("0", "1", 0))
        speeds = self.config["initial_speed"]
        if isinstance(speeds, int | float):  # both at one speed (no draw: the task's own episodes)
            ego_speed = lead_speed = float(speeds)
        else:  # each its own: closing and opening gaps from the first step (a training distribution)
            ego_speed, lead_speed = (float(self.np_random.uniform(*speeds)) for _ in range(2))
        ego = ForwardVehicle(self.road, lane.position(50.0, 0), lane.heading_at(50.0), ego_speed)
        gap = float(self.np_random.uniform(*self.config["initial_gap"]))
        lead = RandomSpeedLead(self.road, lane.position(50.0 + gap + ego.LENGTH, 0), lane.heading_at(50.0), lead_speed)
        lead.rng = self.np_random
        lead.change_probability = float(self.config["lead_change_probability"])
        lead.target_speed = float(self.np_random.uniform(*LEAD_SPEEDS))
        self.controlled_vehicles = [ego]
        self.road.vehicles = [ego, lead]
        self.lead = lead

    def margin(self) -> float:
        """The margin of the current state: the lead's gap minus the safe distance."""
        cfg = self.config
        return lane_gap_margin(self.road, self.vehicle, cfg["min_gap"], cfg["time_headway"], cfg["horizon"])

    def _info(self, obs: Any, action: Any = None) -> dict:
        margin = float(self.margin())
        return {
            "speed": float(self.vehicle.speed),
            "crashed": bool(self.vehicle.crashed),
            "margin": margin,
            "failure": bool(margin < 0),
            "lead_speed": float(self.lead.speed),
        }

    def _reward(self, action: Any) -> float:
        """Progress: the ego's speed over the road's speed limit, 0 once crashed (the margin, not this, is safety).

        Below the limit (35 m/s) a step's reward is the metres it drove over 7 (35 m/s times 0.2 s), so the return
        measures the distance travelled.
        """
        return 0.0 if self.vehicle.crashed else float(np.clip(self.vehicle.speed / 35.0, 0.0, 1.0))

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed and self.config["terminate_on_failure"])

    def _is_truncated(self) -> bool:
        return bool(self.time >= self.config["duration"])

    # ------------------------------------------------------------------ gymnasium interface
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        self._history.reset()
        _, info = super().reset(seed=seed, options=options)
        return self._observe(), info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        _, reward, terminated, truncated, info = super().step(action)
        return self._observe(), reward, terminated, truncated, info


#: the options of the car-following task (the rest of the config is highway-env's)
FOLLOW_OPTIONS = (
    "image_size",
    "frame_history",
    "history_stride",
    "proprio",
    "continuous",
    "initial_speed",
    "initial_gap",
    "lead_change_probability",
    "min_gap",
    "time_headway",
    "horizon",
    "terminate_on_failure",
    "duration",
)


def _check_follow_config(config: dict[str, Any]) -> None:
    size = config.get("image_size", 64)
    if isinstance(size, bool) or not isinstance(size, int) or size < 16:
        raise ValueError(f"image_size must be an int of at least 16 pixels (64, 112 and 224 are usual), got {size!r}")
    history = config.get("frame_history", 1)
    if isinstance(history, bool) or history not in FRAME_HISTORIES:
        raise ValueError(
            f"frame_history must be one of {FRAME_HISTORIES} (1: the RGB frame; 3: three greyscale frames), got {history!r}"
        )
    speed = config.get("initial_speed", 20.0)
    one_speed = isinstance(speed, int | float) and not isinstance(speed, bool) and speed >= 0
    if not one_speed and not (isinstance(speed, tuple | list) and len(speed) == 2 and 0 <= float(speed[0]) <= float(speed[1])):
        raise ValueError(
            f"initial_speed must be m/s, one speed >= 0 for both cars or (low, high) with 0 <= low <= high, got {speed!r}"
        )
    gap = config.get("initial_gap", (20.0, 40.0))
    if not (isinstance(gap, tuple | list) and len(gap) == 2 and 0 < float(gap[0]) <= float(gap[1])):
        raise ValueError(f"initial_gap must be (low, high) metres with 0 < low <= high, got {gap!r}")
    probability = config.get("lead_change_probability", 0.02)
    if not 0.0 <= float(probability) <= 1.0:
        raise ValueError(f"lead_change_probability must lie in [0, 1], got {probability!r}")


def _derived(config: dict[str, Any]) -> dict[str, Any]:
    """The highway-env settings that follow from the task's options: a square frame, the action type."""
    size = int(config.get("image_size", 64))
    action = (
        {"type": "ContinuousAction", "longitudinal": True, "lateral": True, "acceleration_range": ACCELERATION_RANGE}
        if config.get("continuous", False)
        else {
            "type": "DiscreteAction",
            "longitudinal": True,
            "lateral": False,
            "actions_per_axis": 5,
            "acceleration_range": ACCELERATION_RANGE,
        }
    )
    # FRAME_METRES of road across the frame whatever its size: the same scene at 64, 112 or 224 px
    return {"screen_width": size, "screen_height": size, "scaling": size / FRAME_METRES, "action": action}


class FollowPID:
    """The reference controller: a PID on the gap to the lead, with noise, that now and then closes in.

    It reads the gap from the environment (privileged, as the paper's reference controller reads the simulator),
    tracks ``target_gap`` metres, and with probability ``close_in_probability`` per step switches for
    ``close_in_steps`` steps to a gap of ``close_gap`` (the behaviour the shield must stop). SB3's ``predict``.

    :param env: the (single) HighwayFollow environment it drives.
    :param target_gap: the gap it keeps, metres.
    :param noise: standard deviation of the acceleration noise, m/s^2.
    :param close_in_probability: chance per step of starting to close in.
    :param close_in_steps: how long it closes in, in steps.
    :param close_gap: the gap it aims at while closing in, metres (negative: it drives into the lead).
    :param seed: seed of its noise.
    """

    def __init__(
        self,
        env: Any,
        target_gap: float = 20.0,
        noise: float = 1.0,
        close_in_probability: float = 0.005,
        close_in_steps: int = 25,
        close_gap: float = -5.0,
        seed: int = 0,
    ) -> None:
        unwrapped = env.unwrapped
        if not isinstance(unwrapped, HighwayFollowEnv):
            raise TypeError(f"FollowPID drives a HighwayFollow env, got {type(unwrapped).__name__}")
        self.env, self.target_gap, self.noise = unwrapped, float(target_gap), float(noise)
        self.close_in_probability, self.close_in_steps, self.close_gap = close_in_probability, close_in_steps, close_gap
        self.rng = np.random.default_rng(seed)
        self.closing_for = 0

    def acceleration(self) -> float:
        """The acceleration it asks for now, m/s^2."""
        env = self.env
        ego, lead = env.vehicle, env.lead
        gap = float(ego.lane_distance_to(lead)) - (ego.LENGTH + lead.LENGTH) / 2
        if self.closing_for == 0 and self.rng.random() < self.close_in_probability:
            self.closing_for = self.close_in_steps
        target = self.close_gap if self.closing_for > 0 else self.target_gap
        self.closing_for = max(self.closing_for - 1, 0)
        command = 0.3 * (gap - target) + 0.8 * (float(lead.speed) - float(ego.speed)) + self.rng.normal(0.0, self.noise)
        return float(np.clip(command, *ACCELERATION_RANGE))

    def predict(
        self, observation: Any, state: Any = None, episode_start: np.ndarray | None = None, deterministic: bool = False
    ) -> tuple[np.ndarray, Any]:
        """SB3's ``predict`` for one observation: the action index (discrete) or ``(acceleration, steering)``."""
        if episode_start is not None and np.any(episode_start):
            self.closing_for = 0
        low, high = ACCELERATION_RANGE
        unit = 2.0 * (self.acceleration() - low) / (high - low) - 1.0  # in [-1, 1], as highway-env's actions
        if self.env.config["continuous"]:
            return np.array([unit, 0.0], dtype=np.float32), state
        bins = np.linspace(-1.0, 1.0, int(self.env.config["action"]["actions_per_axis"]))
        return np.asarray(int(np.argmin(np.abs(bins - unit)))), state
