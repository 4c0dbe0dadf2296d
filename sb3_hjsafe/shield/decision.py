"""What every shield does around its decision: batch the inputs the same way, return the result the same way.

Shared by :class:`~sb3_hjsafe.shield.SafetyFilter` (torch or onnxruntime inside) and
:class:`~sb3_hjsafe.shield.onnx_shield.OnnxShield` (an exported graph alone).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_hjsafe.common.utils import observation_batch


def decision_batch(observation: Any, nominal_action: Any, space: spaces.Space) -> tuple[Any, np.ndarray, bool]:
    """The observation as a checked batch in ``space``'s layout, the nominal actions as a batch, and whether the
    observation already was one.

    :raises ValueError: the numbers of observations and nominal actions differ.
    """
    batch, vectorized = observation_batch(observation, space)
    n = len(next(iter(batch.values()))) if isinstance(batch, dict) else len(batch)
    nominal = np.asarray(nominal_action)
    nominal_batch = nominal if vectorized else nominal.reshape(1, *nominal.shape)
    if len(nominal_batch) != n:
        raise ValueError(f"got {len(nominal_batch)} nominal action(s) for {n} observation(s)")
    return batch, nominal_batch, vectorized


def decision_result(
    action: np.ndarray, intervened: np.ndarray, value: np.ndarray, nominal: np.ndarray, vectorized: bool
) -> tuple[np.ndarray, dict[str, Any]]:
    """The action(s) to execute and ``{"intervened", "value", "nominal_action"}``: arrays for a batch, scalars for one."""
    if vectorized:
        return action, {"intervened": intervened, "value": value, "nominal_action": nominal}
    return action[0], {"intervened": bool(intervened[0]), "value": float(value[0]), "nominal_action": nominal[0]}
