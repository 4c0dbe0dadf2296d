"""A shield that runs an exported decision graph (:func:`~sb3_hjsafe.shield.export.export_decision`) with onnxruntime.

It needs neither Stable-Baselines3 nor the trained model: the graph describes its own observation and action
spaces. :class:`~sb3_hjsafe.shield.SafetyFilter` runs one inside when built with ``backend="onnxruntime"``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_hjsafe.shield.decision import decision_batch, decision_result
from sb3_hjsafe.shield.export import FORMAT_VERSION, METADATA_KEY, space_from_json


class OnnxShield:
    """Filter nominal actions with an exported decision graph, as :meth:`SafetyFilter.decide` would.

    >>> shield = OnnxShield("shield.onnx")  # doctest: +SKIP
    >>> action, info = shield.decide(observation, nominal_action)  # doctest: +SKIP

    :param source: the ``.onnx`` file, or its bytes.
    :param tau: the switching margin; ``None``: the one stored at export.
    :param threads: onnxruntime's intra-op threads (``None``: its default, one per physical core). With
        ``OMP_WAIT_POLICY=passive`` in the environment its threads sleep instead of spinning between calls, as
        torch's do.
    """

    def __init__(self, source: str | Path | bytes, tau: float | None = None, threads: int | None = None) -> None:
        try:
            import onnxruntime as ort
        except ImportError as error:
            raise ImportError("running an exported shield needs onnxruntime: pip install 'sb3_hjsafe[export]'") from error
        if isinstance(source, (str, Path)):
            if not Path(source).is_file():
                raise FileNotFoundError(f"no exported shield at {source} (write one with sb3-hjsafe export)")
            data = Path(source).read_bytes()
        else:
            data = bytes(source)
        options = ort.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads, options.inter_op_num_threads = int(threads), 1
        if os.environ.get("OMP_WAIT_POLICY", "").lower() == "passive":
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own exception types for unreadable models
            raise ValueError(f"{_name(source)} is not a readable ONNX model: {error}") from error
        text = self.session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        if text is None:
            raise ValueError(f"{_name(source)} is not a shield decision exported by sb3_hjsafe (no {METADATA_KEY!r} metadata)")
        self.description: dict[str, Any] = json.loads(text)
        if self.description.get("format") != FORMAT_VERSION:
            raise ValueError(
                f"{_name(source)} has decision format {self.description.get('format')!r}; "
                f"this sb3_hjsafe reads format {FORMAT_VERSION}: export it again"
            )
        self.mode: str = self.description["mode"]
        self.int8: bool = bool(self.description.get("int8", False))
        self.observation_space = space_from_json(self.description["observation_space"])
        self.action_space = space_from_json(self.description["action_space"])
        self.tau = float(self.description["tau"] if tau is None else tau)
        #: the ONNX model's bytes
        self.data = data
        self._z_history: np.ndarray | None = None
        self._action_history: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the lookahead history (a new episode starts in every environment)."""
        self._z_history = self._action_history = None

    def decide(
        self, observation: Any, nominal_action: Any, episode_start: np.ndarray | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Filter one nominal action (or a batch): the contract of :meth:`SafetyFilter.decide`."""
        batch, nominal, vectorized = decision_batch(observation, nominal_action, self.observation_space)
        action, intervened, value = self.run(batch, nominal, episode_start, self.tau)
        return decision_result(action, intervened, value, nominal, vectorized)

    def run(
        self, batch: Any, nominal: np.ndarray, episode_start: np.ndarray | None, tau: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The graph on a checked batch (:func:`~sb3_hjsafe.shield.decision.decision_batch`): actions, switches, values."""
        space = self.observation_space
        if isinstance(space, spaces.Dict):
            feeds = {
                f"observation.{key}": np.ascontiguousarray(batch[key], dtype=sub.dtype) for key, sub in space.spaces.items()
            }
        else:
            feeds = {"observation": np.ascontiguousarray(batch, dtype=space.dtype)}
        discrete = isinstance(self.action_space, spaces.Discrete)
        feeds["nominal_action"] = np.ascontiguousarray(nominal, dtype=np.int64 if discrete else np.float32)
        feeds["tau"] = np.asarray(tau, dtype=np.float32)
        n = len(nominal)
        if self.mode == "lookahead":
            feeds.update(self._history_feeds(n, episode_start))
        outputs = self.session.run(None, feeds)
        action, intervened, value = outputs[:3]
        if self.mode == "lookahead":
            self._z_history, self._action_history = outputs[3], outputs[4]
        return action.astype(nominal.dtype, copy=False), intervened.astype(bool), value

    def _history_feeds(self, n: int, episode_start: np.ndarray | None) -> dict[str, np.ndarray]:
        """The histories the graph rolls: zeros and all rows fresh on the first call (or a new batch size)."""
        shapes = self.description["history"]
        if self._z_history is None or self._action_history is None or len(self._z_history) != n:
            z = np.zeros((n, *shapes["z"]), np.float32)
            actions = np.zeros((n, *shapes["actions"]), np.float32)
            fresh = np.ones(n, dtype=bool)
        else:
            z, actions = self._z_history, self._action_history
            fresh = np.zeros(n, bool) if episode_start is None else np.asarray(episode_start, dtype=bool).reshape(n)
        return {"z_history": z, "action_history": actions, "fresh": fresh}


def _name(source: str | Path | bytes) -> str:
    return "the given bytes" if isinstance(source, (bytes, bytearray, memoryview)) else str(source)
