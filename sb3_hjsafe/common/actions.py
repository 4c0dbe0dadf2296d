"""Actions as vectors: the form the world model and the lookahead read actions of any Discrete or Box space in."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces


def vector_size(action_space: spaces.Space) -> int:
    """Length ``A`` of the vector :func:`action_to_vector` makes of one action of ``action_space``."""
    if isinstance(action_space, spaces.Discrete):
        return int(action_space.n)
    if isinstance(action_space, spaces.Box):
        return int(np.prod(action_space.shape))
    raise TypeError(f"actions must come from a Discrete or Box space, got {action_space}")


def action_to_vector(action: Any, action_space: spaces.Space) -> np.ndarray:
    """Float32 vectors ``(..., A)`` of actions: one-hot for ``Discrete``, flattened values for ``Box``.

    >>> from gymnasium import spaces
    >>> action_to_vector([2, 0], spaces.Discrete(3))
    array([[0., 0., 1.],
           [1., 0., 0.]], dtype=float32)

    :param action: one action or an array of them (leading batch dimensions are kept).
    :param action_space: the space the actions belong to.
    :return: ``float32`` array of shape ``(*batch, vector_size(action_space))``.
    """
    array = np.asarray(action)
    if isinstance(action_space, spaces.Discrete):
        n, start = int(action_space.n), int(action_space.start)
        if not np.issubdtype(array.dtype, np.integer):
            if not np.all(np.mod(array, 1) == 0):
                raise ValueError(f"Discrete actions must be integers in [{start}, {start + n}), got {array!r}")
            array = array.astype(np.int64)
        index = array - start
        if np.any((index < 0) | (index >= n)):
            raise ValueError(f"Discrete actions must be integers in [{start}, {start + n}), got {array!r}")
        return np.eye(n, dtype=np.float32)[index]
    if isinstance(action_space, spaces.Box):
        shape = tuple(action_space.shape)
        if array.shape[array.ndim - len(shape) :] != shape:
            raise ValueError(f"Box actions must have shape (..., *{shape}), got shape {array.shape}")
        return array.reshape(*array.shape[: array.ndim - len(shape)], vector_size(action_space)).astype(np.float32)
    raise TypeError(f"actions must come from a Discrete or Box space, got {action_space}")
