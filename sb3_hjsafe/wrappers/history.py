"""A short history of frames in one image: the greyscale frames of now, ``stride`` and ``2 * stride`` steps ago.

One frame shows where things are, not how fast they move, and a safety margin that depends on a closing speed is
then not a function of the observation. Stacking frames the usual way (``(k, H, W)``) gives an input no
pre-trained image backbone takes; putting three greyscale frames into the three channels of one image gives one
that every backbone of the registry takes, as it takes an RGB frame, at the cost of the colours.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: ITU-R BT.601 luma weights: an RGB frame to its greyscale
LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


class GreyHistory:
    """The frames of one episode, kept for :meth:`push` to return the history image ``(H, W, 3)``, uint8.

    Channel 0 is the newest greyscale frame, channel 1 the one ``stride`` steps before, channel 2 the one
    ``2 * stride`` steps before. An episode's first frame stands in for the past it has not had (a scene standing
    still), so every channel is defined from the first step on.

    >>> history = GreyHistory(stride=1)
    >>> frames = [np.full((2, 2, 3), level, dtype=np.uint8) for level in (10, 20, 30, 40)]
    >>> [history.push(frame)[0, 0].tolist() for frame in frames]
    [[10, 10, 10], [20, 10, 10], [30, 20, 10], [40, 30, 20]]

    :param stride: steps between the frames of the history.
    """

    def __init__(self, stride: int = 1) -> None:
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"history_stride must be an int of at least 1 step, got {stride!r}")
        self.stride = stride
        self.frames: deque[np.ndarray] = deque(maxlen=2 * stride + 1)

    def reset(self) -> None:
        """Forget the episode's frames (call it when a new episode starts)."""
        self.frames.clear()

    def push(self, frame: np.ndarray) -> np.ndarray:
        """Add the newest RGB frame ``(H, W, 3)``, uint8, and return the history image."""
        if frame.ndim != 3 or frame.shape[-1] != 3:
            raise ValueError(f"a frame history takes RGB frames (H, W, 3), channels last, got {frame.shape}")
        grey = np.rint(frame.astype(np.float32) @ LUMA).astype(np.uint8)
        if not self.frames:
            self.frames.extend([grey] * (2 * self.stride))
        self.frames.append(grey)
        return np.ascontiguousarray(np.stack([self.frames[-1], self.frames[-1 - self.stride], self.frames[0]], axis=-1))


class GreyscaleHistory(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Replace an RGB image observation (or the image under ``key`` of a Dict) by its :class:`GreyHistory`.

    >>> env = GreyscaleHistory(gym.make("CarRacing-v3"), stride=2)  # doctest: +SKIP
    >>> env.observation_space                                       # doctest: +SKIP
    Box(0, 255, (96, 96, 3), uint8)

    :param env: an environment whose observation is a uint8 ``Box`` of shape ``(H, W, 3)``, or a Dict holding one.
    :param stride: steps between the frames of the history.
    :param key: the image's key in a Dict observation (``None``: the observation is the image).
    """

    def __init__(self, env: gym.Env, stride: int = 1, key: str | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, stride=stride, key=key)
        gym.ObservationWrapper.__init__(self, env)
        space = env.observation_space
        if key is not None and not (isinstance(space, spaces.Dict) and key in space.spaces):
            keys = sorted(space.spaces) if isinstance(space, spaces.Dict) else None
            raise ValueError(f"key={key!r} names no image of the observation (its Dict keys: {keys})")
        image = space.spaces[key] if isinstance(space, spaces.Dict) and key is not None else space
        if not (isinstance(image, spaces.Box) and image.dtype == np.uint8 and len(image.shape) == 3 and image.shape[-1] == 3):
            raise ValueError(
                f"GreyscaleHistory takes an RGB image observation Box(0, 255, (H, W, 3), uint8), got {image}"
                + ("; pass key=<image key> for a Dict observation" if isinstance(image, spaces.Dict) else "")
            )
        self.key, self.history = key, GreyHistory(stride)
        history_space = spaces.Box(0, 255, image.shape, dtype=np.uint8)
        self.observation_space: spaces.Space = (
            spaces.Dict({**space.spaces, key: history_space}) if isinstance(space, spaces.Dict) and key else history_space
        )

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self.history.reset()
        return super().reset(**kwargs)

    def observation(self, observation: Any) -> Any:
        if self.key is None:
            return self.history.push(np.asarray(observation))
        return {**observation, self.key: self.history.push(np.asarray(observation[self.key]))}
