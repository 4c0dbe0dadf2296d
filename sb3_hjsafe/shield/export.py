"""The whole shield decision as one ONNX graph: preprocessing, backbone, Q head, and the lookahead's prediction.

:func:`export_decision` traces what :meth:`SafetyFilter.decide <sb3_hjsafe.shield.SafetyFilter.decide>` computes
for an HJDQN or HJDDPG critic into a single graph (torch.onnx's ``torch.export``-based exporter, which also
covers the antialiased resize of the backbones' preprocessing), optionally with int8 weights
(onnxruntime's dynamic quantization). Its inputs are the raw observation batch (channel-first; one input per key of
a Dict observation), the nominal actions and ``tau``; its outputs the executed actions, whether the filter
intervened, and the value it compared with ``tau``. In ``lookahead`` mode the graph also reads and returns the
world model's latent and action histories, which :class:`~sb3_hjsafe.shield.onnx_shield.OnnxShield` keeps.

The graph carries its own description (observation and action spaces, mode, input names, default ``tau``) in
the ONNX metadata under :data:`METADATA_KEY`, so a deployed shield needs neither Stable-Baselines3 nor the model.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import tempfile
import warnings
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from sb3_hjsafe.common.utils import atomic_path
from sb3_hjsafe.shield.critic import SafetyCritic, check_safety_critic, gap_scale
from sb3_hjsafe.shield.lookahead import Lookahead

#: metadata entry holding the graph's description (a JSON object)
METADATA_KEY = "sb3_hjsafe.decision"
#: version of that description's layout
FORMAT_VERSION = 1
#: the exported graphs' opset (the first with the antialiased ``Resize``)
OPSET = 18
#: the batch of the example traced: two, so that the exporter keeps the batch dimension symbolic
_EXAMPLE_BATCH = 2


# ---------------------------------------------------------------------------------------------- spaces as JSON
def space_to_json(space: spaces.Space) -> dict[str, Any]:
    """A JSON-ready description of a ``Box``, ``Discrete`` or ``Dict`` space (:func:`space_from_json` reverses it)."""
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {key: space_to_json(sub) for key, sub in space.spaces.items()}}
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.Box):

        def bound(values: np.ndarray) -> Any:  # one number where the bound is uniform: image spaces stay small
            flat = np.asarray(values, dtype=np.float64).reshape(-1)
            return float(flat[0]) if flat.size and np.all(flat == flat[0]) else flat.tolist()

        low, high = bound(space.low), bound(space.high)
        return {"type": "Box", "shape": list(space.shape), "dtype": str(space.dtype), "low": low, "high": high}
    raise TypeError(f"only Box, Discrete and Dict spaces can be exported, got {space}")


def space_from_json(data: dict[str, Any]) -> spaces.Space:
    """The space :func:`space_to_json` described."""
    kind = data.get("type")
    if kind == "Dict":
        return spaces.Dict({key: space_from_json(sub) for key, sub in data["spaces"].items()})
    if kind == "Discrete":
        return spaces.Discrete(data["n"], start=data.get("start", 0))
    if kind == "Box":
        shape, dtype = tuple(data["shape"]), np.dtype(data["dtype"])

        def bound(value: Any) -> np.ndarray:
            return np.broadcast_to(np.asarray(value, dtype=np.float64), shape).astype(dtype)

        return spaces.Box(bound(data["low"]), bound(data["high"]), shape, dtype)
    raise ValueError(f"unknown space type {kind!r} in an exported decision; known: ['Box', 'Discrete', 'Dict']")


# ---------------------------------------------------------------------------------------------- the traced decision
class DecisionModule(nn.Module):
    """The filter's decision for a batch, as one torch module (what :func:`export_decision` traces).

    ``forward(*observation_parts, nominal, tau[, z_history, action_history, fresh])`` returns ``(action,
    intervened, value[, z_history, action_history])``, computed as the torch filter computes it: the frozen
    backbone (if any) encodes the images, its tokens are rounded to the latent dtype the replay buffer held, the
    critic's networks run on them. Lookahead: rows with ``fresh`` start from ``H`` copies of the current latent and
    zero actions, the others drop their oldest entry; the returned action history ends with the executed action.

    :param safety_model: a trained HJDQN (Discrete actions) or HJDDPG (Box actions).
    :param mode: ``"critic"`` or ``"lookahead"``.
    :param world_model: the lookahead's world model (checked as :class:`~sb3_hjsafe.shield.lookahead.Lookahead`
        checks it).
    :param gap_scale: critic mode: the value compared with ``tau`` is ``V + gap_scale (Q - V)`` (the filter's
        :attr:`~sb3_hjsafe.shield.SafetyFilter.gap_scale`, ``1 - alpha`` of an advantage-learning critic); ``None``:
        ``Q`` itself.
    """

    #: buffers of Box action spaces: the bounds SB3 scales actions between
    action_low: torch.Tensor
    action_high: torch.Tensor

    def __init__(
        self,
        safety_model: SafetyCritic,
        mode: str = "critic",
        world_model: Any | None = None,
        gap_scale: float | None = None,
    ) -> None:
        super().__init__()
        model = check_safety_critic(safety_model)
        if mode == "lookahead":
            Lookahead(model, world_model)  # the same checks as the torch filter's
        if gap_scale is not None and mode != "critic":
            raise ValueError(f"gap_scale applies to mode='critic' only; got mode={mode!r}")
        self.mode, self.gap_scale = mode, gap_scale
        self.observation_space = model.observation_space
        self.action_space = model.action_space
        self.keys = list(self.observation_space.spaces) if isinstance(self.observation_space, spaces.Dict) else None
        encoder = model.latent_encoder
        self.backbone = encoder.backbone if encoder is not None else None
        self.trainable_blocks = encoder.trainable_blocks if encoder is not None else 0
        self.image_key = encoder.image_key if encoder is not None else None
        self.proprio_key = encoder.proprio_key if encoder is not None and encoder.has_proprio else None
        self.latent_dtype = getattr(torch, encoder.latent_dtype.name) if encoder is not None else None
        self.world_model = world_model if mode == "lookahead" else None
        if isinstance(self.action_space, spaces.Discrete):
            if not hasattr(model, "q_net"):
                raise TypeError(f"{type(model).__name__} has Discrete actions but no q_net: only HJDQN can be exported")
            self.q_net = model.q_net  # type: ignore[attr-defined]
        elif isinstance(self.action_space, spaces.Box):
            if not (hasattr(model, "critic") and hasattr(model, "actor")):
                raise TypeError(f"{type(model).__name__} has Box actions but no actor/critic: only HJDDPG can be exported")
            self.critic, self.actor = model.critic, model.actor  # type: ignore[attr-defined]
            self.register_buffer("action_low", torch.as_tensor(self.action_space.low, dtype=torch.float32))
            self.register_buffer("action_high", torch.as_tensor(self.action_space.high, dtype=torch.float32))
        else:
            raise TypeError(f"only Discrete and Box action spaces can be exported, got {self.action_space}")
        self.eval()

    # ------------------------------------------------------------------ the critic on latents
    def _latents(self, observation: Any) -> Any:
        """The critic's input: the observation with its images replaced by the frozen backbone's tokens."""
        if self.backbone is None:
            return observation
        images = observation[self.image_key] if isinstance(observation, dict) else observation
        tokens = self.backbone.forward_trunk(images, self.trainable_blocks) if self.trainable_blocks else self.backbone(images)
        return self._with_tokens(observation, tokens)

    def _with_tokens(self, observation: Any, tokens: torch.Tensor) -> Any:
        tokens = tokens.float().to(self.latent_dtype)  # what the replay buffer stored, and the critic read
        return {**observation, self.image_key: tokens} if isinstance(observation, dict) else tokens

    def _q_value(self, latents: Any, actions: torch.Tensor) -> torch.Tensor:
        if isinstance(self.action_space, spaces.Discrete):
            return torch.gather(self.q_net(latents), 1, actions.reshape(-1, 1).long()).squeeze(1)
        scaled = 2.0 * (actions - self.action_low) / (self.action_high - self.action_low) - 1.0
        return self.critic.q1_forward(latents, scaled).squeeze(1)

    def _value_and_safe_action(self, latents: Any) -> tuple[torch.Tensor, torch.Tensor]:
        if isinstance(self.action_space, spaces.Discrete):
            q = self.q_net(latents)
            return q.max(dim=1).values, q.argmax(dim=1)
        scaled = self.actor(latents)
        value = self.critic.q1_forward(latents, scaled).squeeze(1)
        return value, self.action_low + 0.5 * (scaled + 1.0) * (self.action_high - self.action_low)

    def _vector(self, actions: torch.Tensor) -> torch.Tensor:
        """Actions as the world model reads them (:func:`~sb3_hjsafe.common.actions.action_to_vector`)."""
        if isinstance(self.action_space, spaces.Discrete):
            n, start = int(self.action_space.n), int(self.action_space.start)
            return torch.nn.functional.one_hot(actions.long() - start, n).float()
        return actions.reshape(actions.shape[0], -1).float()

    # ------------------------------------------------------------------ the decision
    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        n_parts = len(self.keys) if self.keys is not None else 1
        parts, (nominal, tau), history = inputs[:n_parts], inputs[n_parts : n_parts + 2], inputs[n_parts + 2 :]
        observation: Any = dict(zip(self.keys, parts, strict=True)) if self.keys is not None else parts[0]
        latents = self._latents(observation)
        best, safe = self._value_and_safe_action(latents)  # the safe action is the current state's, in both modes
        if self.world_model is None:
            value = self._q_value(latents, nominal)
            if self.gap_scale is not None:
                value = best + self.gap_scale * (value - best)
        else:
            z_history, action_history = self._histories(latents, nominal, *history)
            predicted = self.world_model.next_visual_tokens(z_history, action_history)
            value = self._value_and_safe_action(self._with_tokens(latents, predicted))[0]
        intervened = value < tau
        mask = intervened.reshape(-1, *([1] * (nominal.ndim - 1)))
        action = torch.where(mask, safe.to(nominal.dtype), nominal)
        if self.world_model is None:
            return action, intervened, value
        executed = torch.cat([action_history[:, :-1], self._vector(action)[:, None]], dim=1)
        return action, intervened, value, z_history, executed

    def _histories(
        self, latents: Any, nominal: torch.Tensor, z_history: torch.Tensor, action_history: torch.Tensor, fresh: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The world model's inputs: the histories rolled (or restarted where ``fresh``), the nominal action last."""
        assert self.world_model is not None
        tokens = latents[self.image_key] if isinstance(latents, dict) else latents
        proprio = latents[self.proprio_key] if self.proprio_key is not None and self.world_model.proprio_size else None
        z = self.world_model.latent(tokens.float(), proprio)
        restart_z = fresh.reshape(-1, 1, 1, 1)
        z_history = torch.where(restart_z, z[:, None].expand_as(z_history), torch.cat([z_history[:, 1:], z[:, None]], 1))
        zeros = torch.zeros_like(action_history[:, :1])
        rolled = torch.cat([action_history[:, 1:], zeros], 1)
        rolled = torch.where(fresh.reshape(-1, 1, 1), torch.zeros_like(action_history), rolled)
        return z_history, torch.cat([rolled[:, :-1], self._vector(nominal)[:, None]], dim=1)

    # ------------------------------------------------------------------ what the graph reads and returns
    def input_names(self) -> list[str]:
        observation = [f"observation.{key}" for key in self.keys] if self.keys is not None else ["observation"]
        history = ["z_history", "action_history", "fresh"] if self.world_model is not None else []
        return [*observation, "nominal_action", "tau", *history]

    def output_names(self) -> list[str]:
        history = ["z_history_out", "action_history_out"] if self.world_model is not None else []
        return ["action", "intervened", "value", *history]

    def example_inputs(self) -> tuple[torch.Tensor, ...]:
        """A batch of two sampled observations and actions, zero histories, ``tau = 0``."""
        batch = _EXAMPLE_BATCH
        space = self.observation_space
        subspaces = [cast(spaces.Dict, space)[key] for key in self.keys] if self.keys is not None else [space]
        parts = [torch.as_tensor(np.stack([sub.sample() for _ in range(batch)])) for sub in subspaces]
        nominal = torch.as_tensor(np.stack([np.asarray(self.action_space.sample()) for _ in range(batch)]))
        nominal = nominal.long() if isinstance(self.action_space, spaces.Discrete) else nominal.float()
        inputs = [*parts, nominal, torch.tensor(0.0)]
        if self.world_model is not None:
            wm = self.world_model
            inputs += [
                torch.zeros(batch, wm.history, wm.n_tokens, wm.latent_dim),
                torch.zeros(batch, wm.history, wm.action_size),
                torch.ones(batch, dtype=torch.bool),
            ]
        return tuple(inputs)

    def description(self, tau: float) -> dict[str, Any]:
        history = None
        if self.world_model is not None:
            wm = self.world_model
            history = {"z": [wm.history, wm.n_tokens, wm.latent_dim], "actions": [wm.history, wm.action_size]}
        return {
            "format": FORMAT_VERSION,
            "mode": self.mode,
            "tau": tau,
            "gap_scale": self.gap_scale,
            "observation_space": space_to_json(self.observation_space),
            "action_space": space_to_json(self.action_space),
            "inputs": self.input_names(),
            "outputs": self.output_names(),
            "history": history,
        }


def export_decision(
    safety_model: SafetyCritic,
    path: str | Path | None = None,
    *,
    tau: float = 0.0,
    mode: str = "critic",
    world_model: Any | None = None,
    int8: bool = False,
    rescale_gaps: bool = False,
) -> bytes:
    """Export the shield's whole decision as one ONNX graph (see the module docstring).

    :param safety_model: a trained HJDQN or HJDDPG (on the CPU).
    :param path: where to write the ``.onnx`` file (atomically); ``None``: only return its bytes.
    :param tau: the switching margin stored as the graph's default (the graph reads ``tau`` as an input).
    :param mode: ``"critic"`` or ``"lookahead"``.
    :param world_model: the lookahead's world model.
    :param int8: int8 weights for every matrix product (onnxruntime's dynamic quantization; activations are
        quantized on the fly). Faster for ViTs on CPUs, and the values move slightly: compare decisions first.
    :param rescale_gaps: compare the nominal action's value with its advantage-learning gap undone, as
        :class:`~sb3_hjsafe.shield.SafetyFilter` does with ``rescale_gaps=True``.
    :return: the ONNX model's bytes.
    """
    try:
        import onnx  # noqa: F401  (the exporter and its dependency: fail here with the install line)
        import onnxscript  # noqa: F401
    except ImportError as error:
        raise ImportError("exporting a shield needs onnx and onnxscript: pip install 'sb3_hjsafe[export]'") from error
    if mode not in ("critic", "lookahead"):
        raise ValueError(f"unknown shield mode {mode!r}; valid modes: ['critic', 'lookahead']")
    if world_model is not None and mode != "lookahead":
        raise ValueError(f"a world model is used by mode='lookahead' only; got mode={mode!r}")
    device = getattr(safety_model, "device", torch.device("cpu"))
    if torch.device(device).type != "cpu":
        raise ValueError(f"export a critic loaded on the CPU (HJDQN.load(path, device='cpu')), got device={device}")
    module = DecisionModule(safety_model, mode, world_model, gap_scale(safety_model, mode, rescale_gaps))
    example = module.example_inputs()
    batch = torch.export.Dim("batch", min=1)
    dynamic = tuple({0: batch} if value.ndim else None for value in example)
    # the exporter prints its progress to stdout; the tracer warns about Python control flow it specialised
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), torch.no_grad():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            module,
            example,
            dynamo=True,
            opset_version=OPSET,
            input_names=module.input_names(),
            output_names=module.output_names(),
            dynamic_shapes=(dynamic,),  # forward(*inputs): one varargs parameter
            verbose=False,
        )
    proto = program.model_proto  # type: ignore[union-attr]
    _set_description(proto, {**module.description(float(tau)), "int8": False})
    data = proto.SerializeToString()
    if int8:
        data = quantize_decision(data)
    if path is not None:
        with atomic_path(path) as tmp:
            tmp.write_bytes(data)
    return data


def _set_description(proto: Any, description: dict[str, Any]) -> None:
    del proto.metadata_props[:]
    proto.metadata_props.add(key=METADATA_KEY, value=json.dumps(description))


def quantize_decision(exported: bytes) -> bytes:
    """An exported float32 decision with int8 weights (its description says so)."""
    import onnx

    proto = onnx.load_from_string(exported)
    description = {entry.key: entry.value for entry in proto.metadata_props}.get(METADATA_KEY)
    if description is None:
        raise ValueError(f"not a decision exported by export_decision (no {METADATA_KEY!r} metadata)")
    quantized = onnx.load_from_string(quantize_int8(exported))
    _set_description(quantized, {**json.loads(description), "int8": True})
    return quantized.SerializeToString()


def quantize_int8(model_bytes: bytes) -> bytes:
    """An ONNX model with int8 weights and dynamically quantized activations (onnxruntime's quantizer works on files)."""
    try:
        from onnxruntime.quantization import QuantType, quantize_dynamic
    except ImportError as error:
        raise ImportError("int8 export needs onnxruntime: pip install 'sb3_hjsafe[export]'") from error
    with tempfile.TemporaryDirectory() as folder:
        source, target = Path(folder, "fp32.onnx"), Path(folder, "int8.onnx")
        source.write_bytes(model_bytes)
        root = logging.getLogger()
        level = root.level
        root.setLevel(logging.ERROR)  # its advice to run shape inference first, once per model
        try:
            quantize_dynamic(source, target, weight_type=QuantType.QInt8)
        finally:
            root.setLevel(level)
        return target.read_bytes()
