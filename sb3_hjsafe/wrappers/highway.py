"""A safety margin for any highway-env environment, from the road's own vehicles.

highway-env reports ``info["crashed"]`` and a reward in ``[0, 1]``, neither of which is a signed distance to
failure. :class:`HighwayMargin` adds ``info["margin"]`` and ``info["failure"]`` to any of its environments
(``highway``, ``highway-fast``, ``merge``, ``roundabout``, ``intersection``, ...), whatever their observation type
(kinematics, grayscale, RGB frames), so that HJ models train with ``margin="info"`` (a declarative margin, saved
with the model) and evaluation counts ``failure_key="failure"``. It is the way this package recommends to give
any environment a margin: computed where the simulator's state is, and written into ``info``.
"""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium as gym

from sb3_hjsafe.common.utils import check_finite_number


class HighwayMargin(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """``info["margin"]``: the gap to the vehicle ahead in the ego's lane, minus a safe distance; ``h < 0`` fails.

    The gap is bumper to bumper, along the lane (highway-env's ``neighbour_vehicles`` and ``lane_distance_to``), at
    most ``horizon`` when no vehicle is ahead. The safe distance grows with the closing speed:
    ``min_gap + time_headway * max(v_ego - v_lead, 0)``, so a lead 30 m ahead at equal speed is safe and a car that
    touches it is not. A crash from any side (``vehicle.crashed``) makes the margin at most ``-min_gap``.
    ``info["failure"]`` is ``margin < 0``; highway-env's own ``info["crashed"]`` stays as it is.

    >>> import gymnasium as gym, highway_env
    >>> env = HighwayMargin(gym.make("highway-fast-v0"))
    >>> obs, info = env.reset(seed=0)
    >>> bool(info["margin"] > 0), info["failure"]
    (True, False)

    :param env: a highway-env environment (its ``unwrapped`` has ``road`` and ``vehicle``).
    :param min_gap: the gap, in metres, below which the ego is unsafe even at equal speeds.
    :param time_headway: seconds of closing speed added to the safe distance.
    :param horizon: the gap, in metres, reported when no vehicle is ahead (and the largest one reported).
    """

    def __init__(self, env: gym.Env, min_gap: float = 2.0, time_headway: float = 1.0, horizon: float = 100.0) -> None:
        for name, value in (("min_gap", min_gap), ("time_headway", time_headway), ("horizon", horizon)):
            if check_finite_number(name, value) < 0:
                raise ValueError(f"{name} must be a non-negative number of metres (seconds for time_headway), got {value!r}")
        if horizon <= min_gap:
            raise ValueError(f"horizon must be larger than min_gap={min_gap}, got {horizon!r}")
        unwrapped = env.unwrapped
        if not (hasattr(unwrapped, "road") and hasattr(unwrapped, "vehicle")):
            raise TypeError(
                f"HighwayMargin needs a highway-env environment (with .road and .vehicle), got {type(unwrapped).__name__}"
            )
        gym.utils.RecordConstructorArgs.__init__(self, min_gap=min_gap, time_headway=time_headway, horizon=horizon)
        gym.Wrapper.__init__(self, env)
        self.min_gap, self.time_headway, self.horizon = float(min_gap), float(time_headway), float(horizon)

    def margin(self) -> float:
        """The margin of the current state (see the class docstring)."""
        unwrapped = self.env.unwrapped
        return lane_gap_margin(unwrapped.road, unwrapped.vehicle, self.min_gap, self.time_headway, self.horizon)  # type: ignore[attr-defined]

    def _with_safety(self, info: dict[str, Any]) -> dict[str, Any]:
        margin = float(self.margin())
        return {**info, "margin": margin, "failure": bool(margin < 0)}

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        return obs, self._with_safety(info)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._with_safety(info)


def lane_gap_margin(road: Any, ego: Any, min_gap: float, time_headway: float, horizon: float, lane_index: Any = None) -> float:
    """The gap to the vehicle ahead in ``ego``'s lane, bumper to bumper, minus a closing-speed safe distance.

    :param road: a highway-env ``Road``.
    :param ego: the vehicle whose margin it is.
    :param min_gap: the gap, in metres, below which the ego is unsafe even at equal speeds.
    :param time_headway: seconds of closing speed added to the safe distance.
    :param horizon: the gap reported when no vehicle is ahead (and the largest one reported).
    :param lane_index: another lane's highway-env index (a neighbouring lane, for the margin the ego would have
        there); default: its own.
    :return: the margin; at most ``-min_gap`` once the ego has crashed.
    """
    front, _ = road.neighbour_vehicles(ego, ego.lane_index if lane_index is None else lane_index)
    if front is None:
        gap, closing = horizon, 0.0
    else:
        gap = float(ego.lane_distance_to(front)) - (ego.LENGTH + front.LENGTH) / 2
        gap = horizon if math.isnan(gap) else min(gap, horizon)
        closing = max(float(ego.speed) - float(front.speed), 0.0)
    margin = gap - (min_gap + time_headway * closing)
    return min(margin, -min_gap) if ego.crashed else margin
