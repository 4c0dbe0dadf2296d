"""The switching rule of a latent safety filter (Algorithm 1 of Tabbara et al., 2025), in one place.

Both faces of the shield call :meth:`SafetyFilter.decide`: :class:`~sb3_hjsafe.wrappers.SafetyShieldWrapper`
(around an environment) and :class:`~sb3_hjsafe.shield.ShieldedPolicy` (around an agent).
"""

from __future__ import annotations

import contextlib
import importlib.util
import statistics
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from sb3_hjsafe.common.cpu import has_native_bf16
from sb3_hjsafe.common.utils import check_finite_number, observation_batch, select_keys
from sb3_hjsafe.shield.critic import SafetyCritic, check_fallback, check_safety_critic, gap_scale
from sb3_hjsafe.shield.decision import decision_batch, decision_result
from sb3_hjsafe.shield.lookahead import Lookahead
from sb3_hjsafe.shield.onnx_shield import OnnxShield

#: Switching rules: ``"critic"`` compares ``Q(z, a_nom)`` with ``tau`` (the paper's critic-only mode);
#: ``"lookahead"`` compares ``max_a Q(z_hat, a)`` with ``tau``, ``z_hat`` the world model's prediction of the next
#: latent under ``a_nom`` (the paper's dynamics-lookahead mode).
MODES = ("critic", "lookahead")
#: What ``encoder_dtype`` accepts: the frozen backbone runs in float32, or under ``torch.autocast`` in bfloat16.
ENCODER_DTYPES = ("float32", "bfloat16")
#: What runs the decision: ``"torch"`` (the model itself); ``"onnxruntime"``: the whole decision exported as one
#: ONNX graph (:func:`~sb3_hjsafe.shield.export.export_decision`) in float32; ``"onnxruntime_int8"``: that graph
#: with int8 weights; ``"auto"``: the fastest variant this machine runs, timed on sampled observations when the
#: filter is built: among those that compute the float32 decision (torch, onnxruntime), and with
#: ``reduced_precision=True`` also the int8 graph and (where the CPU has native bf16) torch with a bf16 encoder.
BACKENDS = ("torch", "onnxruntime", "onnxruntime_int8", "auto")
#: ``backend="auto"``: sampled observations, untimed rounds and timed rounds per variant
AUTO_PROBES, AUTO_WARMUP, AUTO_ROUNDS = 4, 3, 15


class SafetyFilter:
    """Least-restrictive safety filter: keep the nominal action unless the safety critic says it is unsafe.

    ``critic`` mode (Algorithm 1, critic-only): ``p = Q(z, a_nom)``; if ``p < tau`` the filter returns the safe
    action ``argmax_a Q(z, a)``, else ``a_nom``. A larger ``tau`` intervenes earlier (more conservative).

    ``rescale_gaps=True`` (critic mode, a critic trained with ``advantage_learning=alpha > 0``) compares
    ``p = V(z) + (1 - alpha) (Q(z, a_nom) - V(z))`` with ``tau`` instead. Advantage learning's target leaves ``V``
    where it was and widens every action's gap ``V - Q`` by ``1 / (1 - alpha)`` at its fixed point; this undoes
    the widening, so that ``p`` is the HJ value of the nominal action there and ``tau`` keeps the margin's units.
    Without it, at that fixed point, such a critic's switch compares the HJ value with ``alpha V(z) + (1 - alpha)
    tau``: it intervenes wherever the nominal action lies more than ``(1 - alpha) (V(z) - tau)`` below the best
    one, near a hazard or not. The safe action is ``argmax_a Q`` either way.

    ``fallback="preferred"`` (Discrete actions, critic mode) replaces a rejected nominal action with the action the
    nominal policy ranks highest among those whose own value ``p(a)`` (rescaled as above where asked) is at least
    ``tau``, and with the safest action where none is: the least change to the agent's behaviour that the critic
    deems safe. :meth:`decide` then needs the nominal policy's ``preferences`` (scores per action: Q-values or
    logits); :class:`~sb3_hjsafe.shield.ShieldedPolicy` reads them off an SB3 agent itself.

    ``lookahead`` mode (dynamics lookahead): ``p = max_a Q(z_hat, a)`` with ``z_hat`` the next latent that
    ``world_model`` predicts from the last ``H`` latents and actions and ``a_nom``; the same switch follows. The
    filter then keeps each environment's history: :meth:`reset` (or ``episode_start`` in :meth:`decide`) starts an
    episode with ``H`` copies of its first latent and zero actions, as the paper does, and the action executed is
    appended after every decision. The critic and the world model must share one frozen encoder (checked).

    Each observation is converted once (channel order, checks, batching), encoded once by the critic's
    :class:`~sb3_hjsafe.backbones.encoding.LatentEncoder`, and the critic's ``latent_*`` methods read the latents.

    >>> import numpy as np
    >>> from gymnasium import spaces
    >>> class Critic:  # Q(s, a) = s[0] - a: a one-dimensional toy that reads its observations as they are
    ...     observation_space, action_space = spaces.Box(-10, 10, (1,)), spaces.Discrete(2)
    ...     latent_encoder = backbone_spec = None
    ...     def encode_batch(self, batch): return batch
    ...     def latent_q_value(self, z, actions): return z[:, 0] - actions.reshape(-1)
    ...     def latent_value(self, z): return z[:, 0]
    ...     def latent_safe_action(self, z): return np.zeros(len(z), dtype=int)
    >>> action, info = SafetyFilter(Critic(), tau=0.5).decide(np.array([1.0]), 1)
    >>> int(action), bool(info["intervened"]), float(info["value"])
    (0, True, 0.0)

    :param safety_model: a :class:`~sb3_hjsafe.shield.SafetyCritic` such as a trained HJDQN or HJDDPG.
    :param tau: the switching margin, a finite number (in the critic's units; the paper uses ``tau >= 0``).
    :param mode: the switching rule, one of :data:`MODES`.
    :param world_model: a trained :class:`~sb3_hjsafe.world_model.LatentWorldModel` on the critic's own frozen
        backbone (``lookahead`` mode only).
    :param rescale_gaps: compare the nominal action's value with its advantage-learning gap undone (``critic``
        mode, critics with ``advantage_learning > 0`` only; see above).
    :param fallback: what replaces a rejected nominal action, one of :data:`~sb3_hjsafe.shield.critic.FALLBACKS` (see above).
    :param encoder_dtype: one of :data:`ENCODER_DTYPES`. ``"bfloat16"`` encodes observations under
        ``torch.autocast`` in bfloat16 (the Q head, the world model and the switch stay float32): faster on CPUs
        with native bf16 (avx512_bf16 or AMX; see the latency results in ``docs/results/``), much slower where
        bf16 is emulated, and ``Q`` moves by a few percent of its spread across states, which can flip decisions
        that close to ``tau``. Models without a frozen backbone are unaffected.
    :param critic_keys: the keys of Dict observations the critic reads (``None``: the whole observation).
    :param backend: one of :data:`BACKENDS`. The onnxruntime ones export the decision when the filter is built
        (seconds, once) and give the same decisions as torch, up to float rounding, in float32;
        int8 weights move ``Q`` slightly, which can flip decisions close to ``tau``. After ``"auto"``,
        :attr:`backend` names the variant chosen and :attr:`backend_timings` what each one took.
    :param reduced_precision: with ``backend="auto"``: let it choose int8 weights or a bf16 encoder too. They are
        often the fastest variants of ViT filters on CPUs, and they change some decisions (how many:
        ``docs/results/speed.md``): measure their agreement on your own frames first.
    """

    def __init__(
        self,
        safety_model: SafetyCritic,
        tau: float = 0.0,
        mode: str = "critic",
        world_model: Any | None = None,
        encoder_dtype: str = "float32",
        critic_keys: str | Sequence[str] | None = None,
        backend: str = "torch",
        reduced_precision: bool = False,
        rescale_gaps: bool = False,
        fallback: str = "safest",
    ) -> None:
        self.safety_model = check_safety_critic(safety_model)
        self.critic_keys = critic_keys
        if mode not in MODES:
            raise ValueError(f"unknown shield mode {mode!r}; valid modes: {list(MODES)}")
        #: what multiplies the nominal action's gap ``Q - V`` before the switch: ``1 - alpha``, or ``None`` (no
        #: rescaling: ``Q`` itself is compared)
        self.gap_scale = gap_scale(safety_model, mode, rescale_gaps)
        self.rescale_gaps = rescale_gaps
        self.fallback = check_fallback(fallback, safety_model, mode, backend)
        if encoder_dtype not in ENCODER_DTYPES:
            raise ValueError(f"unknown encoder_dtype {encoder_dtype!r}; valid dtypes: {list(ENCODER_DTYPES)}")
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; valid backends: {list(BACKENDS)}")
        if backend != "torch" and encoder_dtype != "float32":
            raise ValueError(
                f"encoder_dtype={encoder_dtype!r} applies to backend='torch' only (got backend={backend!r}); "
                "backend='auto' tries bfloat16 itself where the CPU has it natively"
            )
        if world_model is not None and mode != "lookahead":
            raise ValueError(f"a world model is used by mode='lookahead' only; got mode={mode!r}")
        if reduced_precision and backend != "auto":
            raise ValueError(f"reduced_precision=True is a choice for backend='auto'; backend={backend!r} is fixed")
        self.reduced_precision = reduced_precision
        self.encoder_dtype = encoder_dtype
        self.tau = check_finite_number("tau", tau)
        self.mode = mode
        self.world_model = world_model
        self.lookahead = Lookahead(safety_model, world_model) if mode == "lookahead" else None
        self.onnx_shield: OnnxShield | None = None
        #: median seconds per decision of each variant ``backend="auto"`` timed (``None`` for other backends)
        self.backend_timings: dict[str, float] | None = None
        if backend == "auto":
            backend = self._choose_fastest()
        elif backend != "torch":
            self.onnx_shield = self._onnx_shield(int8=backend == "onnxruntime_int8")
        #: the backend that runs the decision: ``"torch"``, ``"onnxruntime"`` or ``"onnxruntime_int8"``
        self.backend = backend

    @classmethod
    def from_rule(
        cls, safety_model: SafetyCritic, rule: Any, tau: float | None = None, world_model: Any = None, **options: Any
    ) -> SafetyFilter:
        """The filter a :class:`~sb3_hjsafe.eval.protocol.ShieldRule` describes, around ``safety_model``.

        :param rule: the rule (its mode, fallback, gap rescaling and critic keys).
        :param tau: the switching margin where the rule's is ``"auto"`` (the one an evaluation chose); a rule with
            a number keeps it, and a different ``tau`` is refused.
        :param world_model: the loaded world model of a ``lookahead`` rule (the rule names its folder).
        :param options: the filter's other options (``encoder_dtype``, ``backend``, ...).
        """
        rule_options = rule.filter_options()
        return cls(
            safety_model,
            tau=rule.chosen_tau(tau),
            mode=rule_options["mode"],
            world_model=world_model,
            critic_keys=rule_options["critic_keys"],
            rescale_gaps=rule_options["rescale_gaps"],
            fallback=rule_options["fallback"],
            **options,
        )

    def reset(self) -> None:
        """Forget the lookahead history (a new episode starts in every environment)."""
        if self.lookahead is not None:
            self.lookahead.reset()
        if self.onnx_shield is not None:
            self.onnx_shield.reset()

    def decide(
        self,
        observation: Any,
        nominal_action: Any,
        episode_start: np.ndarray | None = None,
        preferences: Any = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Filter one nominal action (or a batch) for one raw observation (or a batch).

        :param observation: a raw observation (or batch), as the environment returns it.
        :param nominal_action: the action (or batch) the nominal policy proposes.
        :param episode_start: which environments start an episode with this observation (``lookahead`` mode
            resets their history); ``None``: as after :meth:`reset`, only the first call starts episodes.
        :param preferences: ``fallback="preferred"`` only (and required there): the nominal policy's score of each
            action, shape ``(n_actions,)`` (or ``(B, n_actions)`` for a batch); higher is preferred.

        :return: the action to execute and ``{"intervened", "value", "nominal_action"}`` (scalars for a single
            observation, arrays for a batch).
        """
        observation = select_keys(observation, self.critic_keys, "the critic")
        batch, nominal, vectorized = decision_batch(observation, nominal_action, self.safety_model.observation_space)
        scores = self._preference_batch(preferences, len(nominal))
        if self.onnx_shield is not None:
            action, intervened, value = self.onnx_shield.run(batch, nominal, episode_start, self.tau)
        else:
            action, intervened, value = self._torch_decision(batch, nominal, episode_start, scores)
        return decision_result(action, intervened, value, nominal, vectorized)

    def _preference_batch(self, preferences: Any, n: int) -> np.ndarray | None:
        if self.fallback == "safest":
            if preferences is not None:
                raise ValueError("preferences are read by fallback='preferred' only; this filter's fallback is 'safest'")
            return None
        if preferences is None:
            raise ValueError(
                "fallback='preferred' needs the nominal policy's preferences (decide(..., preferences=scores)); "
                "ShieldedPolicy reads them off an SB3 agent"
            )
        scores = np.asarray(preferences, dtype=np.float64).reshape(n, -1)
        n_actions = int(self.safety_model.action_space.n)  # type: ignore[attr-defined]
        if scores.shape[1] != n_actions:
            raise ValueError(f"preferences score {scores.shape[1]} actions per observation; the action space has {n_actions}")
        return scores

    def admissible_actions(self, observation: Any) -> np.ndarray:
        """Which discrete actions pass the switch in ``observation`` (a raw observation, or a batch): the mask an
        agent that chooses only among them reads (sb3-contrib's ``MaskablePPO``,
        :class:`~sb3_hjsafe.wrappers.action_mask.SafeActionMask`).

        An action passes where its own value (gap-rescaled as the switch compares it) is at least ``tau``; where
        none does, the critic's safest action alone: the actions ``fallback="preferred"`` ranks. Critic mode, an
        HJDQN critic.

        :return: booleans of shape ``(n_actions,)`` for one observation, ``(B, n_actions)`` for a batch.
        """
        critic = self.safety_model
        if not isinstance(critic.action_space, spaces.Discrete) or not hasattr(critic, "latent_q_values"):
            raise ValueError(
                f"admissible actions are discrete actions with a value each: they need an HJDQN critic, got "
                f"{type(critic).__name__} with {critic.action_space}"
            )
        if self.mode != "critic":
            raise ValueError(f"admissible actions are those of mode='critic' (each action's value); got mode={self.mode!r}")
        observation = select_keys(observation, self.critic_keys, "the critic")
        batch, vectorized = observation_batch(observation, self.safety_model.observation_space)
        with torch.no_grad(), self._encoder_autocast():
            latents = self.safety_model.encode_batch(batch)
        admissible, _ = self._admissible(latents)
        return admissible if vectorized else admissible[0]

    def _admissible(self, latents: Any) -> tuple[np.ndarray, np.ndarray]:
        """Per row, which actions' values pass the switch (the safest one alone where none does), and the values."""
        q = self.safety_model.latent_q_values(latents).cpu().numpy()  # type: ignore[attr-defined]
        best = q.max(axis=1, keepdims=True)
        values = q if self.gap_scale is None else best + self.gap_scale * (q - best)
        admissible = values >= self.tau
        none = ~admissible.any(axis=1)
        admissible[none, q[none].argmax(axis=1)] = True
        return admissible, q

    def _preferred_actions(self, latents: Any, scores: np.ndarray) -> np.ndarray:
        """Per row, the best-scored action whose own value passes the switch; the safest where none does."""
        admissible, _ = self._admissible(latents)
        return np.where(admissible, scores, -np.inf).argmax(axis=1)

    def _torch_decision(
        self, batch: Any, nominal: np.ndarray, episode_start: np.ndarray | None, scores: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        critic = self.safety_model
        with self._encoder_autocast():
            latents = critic.encode_batch(batch)  # the frozen backbone, if any, runs here and only here
        if self.lookahead is None:
            value = critic.latent_q_value(latents, nominal)
            if self.gap_scale is not None:
                best = critic.latent_value(latents)
                value = best + self.gap_scale * (value - best)
        else:
            value = self.lookahead.predicted_value(latents, nominal, episode_start)
        intervened = value < self.tau
        action = nominal.copy()
        if intervened.any():
            safe = critic.latent_safe_action(latents) if scores is None else self._preferred_actions(latents, scores)
            safe = np.asarray(safe).reshape(nominal.shape).astype(nominal.dtype)
            action[intervened] = safe[intervened]
        if self.lookahead is not None:
            self.lookahead.record(action)
        return action, intervened, value

    def _encoder_autocast(self) -> contextlib.AbstractContextManager:
        if self.encoder_dtype == "float32":
            return contextlib.nullcontext()
        device = torch.device(getattr(self.safety_model, "device", "cpu"))
        return torch.autocast(device.type, dtype=torch.bfloat16)

    # ------------------------------------------------------------------ backends
    def _onnx_shield(self, int8: bool, exported: bytes | None = None) -> OnnxShield:
        """The decision exported (or ``exported``, the float32 export, quantized) and opened with onnxruntime."""
        from sb3_hjsafe.shield.export import export_decision, quantize_decision

        if exported is None:
            exported = export_decision(
                self.safety_model, tau=self.tau, mode=self.mode, world_model=self.world_model, rescale_gaps=self.rescale_gaps
            )
        return OnnxShield(quantize_decision(exported) if int8 else exported, threads=torch.get_num_threads())

    def _candidates(self) -> dict[str, tuple[OnnxShield | None, str]]:
        """The variants this machine can run: each one's ONNX shield (``None``: torch) and encoder dtype."""
        candidates: dict[str, tuple[OnnxShield | None, str]] = {"torch": (None, "float32")}
        reduced = self.reduced_precision
        if reduced and self.safety_model.latent_encoder is not None and has_native_bf16():
            candidates["torch_bfloat16"] = (None, "bfloat16")
        if all(importlib.util.find_spec(name) for name in ("onnxruntime", "onnxscript", "onnx")):
            fp32 = self._onnx_shield(int8=False)
            candidates["onnxruntime"] = (fp32, "float32")
            if reduced:
                candidates["onnxruntime_int8"] = (self._onnx_shield(int8=True, exported=fp32.data), "float32")
        return candidates

    def _choose_fastest(self) -> str:
        """Time every candidate variant on sampled observations, alternating, and keep the fastest."""
        space = self.safety_model.observation_space
        probe, nominal = [space.sample() for _ in range(AUTO_PROBES)], self.safety_model.action_space.sample()
        candidates = self._candidates()
        samples: dict[str, list[float]] = {name: [] for name in candidates}
        for round_index in range(AUTO_WARMUP + AUTO_ROUNDS):
            for name, (shield, dtype) in candidates.items():
                self.onnx_shield, self.encoder_dtype = shield, dtype
                start = time.perf_counter()
                self.decide(probe[round_index % AUTO_PROBES], nominal)
                if round_index >= AUTO_WARMUP:
                    samples[name].append(time.perf_counter() - start)
        self.backend_timings = {name: statistics.median(times) for name, times in samples.items()}
        fastest = min(self.backend_timings, key=self.backend_timings.__getitem__)
        self.onnx_shield, self.encoder_dtype = candidates[fastest]
        self.reset()
        return fastest.replace("torch_bfloat16", "torch")
