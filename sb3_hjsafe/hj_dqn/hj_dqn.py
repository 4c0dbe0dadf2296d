"""HJDQN: double DQN trained on the discounted Hamilton-Jacobi reach-avoid target."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.dqn.policies import DQNPolicy
from torch.nn import functional as F

from sb3_hjsafe.backbones.setup import BackboneMixin
from sb3_hjsafe.common.utils import polyak_update_unshared
from sb3_hjsafe.hj.buffers import MarginReplayBufferSamples, MarginStorage
from sb3_hjsafe.hj.counterfactual import (
    action_gap_loss,
    check_action_gap_weight,
    check_counterfactual_advantage,
    widened_gaps,
)
from sb3_hjsafe.hj.margins import MarginFn, MarginSource
from sb3_hjsafe.hj.mixin import HJMixin
from sb3_hjsafe.hj.reach_avoid import GammaSchedule, advantage_learning_target, check_advantage_learning

if TYPE_CHECKING:
    from sb3_hjsafe.backbones import Backbone, BackboneExtractor, LatentExtractor


class HJDQN(HJMixin, BackboneMixin, DQN):
    """Safety Q-learning for discrete actions (Fisac et al., 2019; Tabbara et al., 2025).

    SB3's :class:`~stable_baselines3.DQN` with two changes: the target is the reach-avoid target
    ``(1 - gamma) h(s) + gamma min(h(s), Q_target(s', argmax_a Q(s', a)))`` instead of ``r + gamma max Q``, and the
    next action is chosen by the online network (double DQN). ``Q(s, a)`` then estimates the discounted HJ safety
    value: ``V(s) = max_a Q(s, a) < 0`` marks the backward reachable set, and ``predict`` returns the safest
    action ``argmax_a Q``. Everything else (``learn``, callbacks, ``save``/``load``, VecEnvs) is DQN's.

    ``backbone="dinov2_cls"`` (any name of :func:`~sb3_hjsafe.backbones.list_backbones`) puts a pre-trained vision
    backbone in front of the Q-networks, held once for the Q and target networks: frozen, each observation is
    encoded once per environment step and the replay buffer stores latents; fine-tuned, it trains through the
    loss at ``backbone_lr`` (see :mod:`sb3_hjsafe.backbones.setup`). ``predict``, ``q_value``, ``value`` and
    ``safe_action`` take raw observations either way.

    >>> import sb3_hjsafe
    >>> model = HJDQN("CnnPolicy", "sb3_hjsafe/DubinsCar-v0", backbone="scratch_cnn",
    ...               backbone_kwargs={"size": "tiny", "image_size": 32}, buffer_size=100)
    >>> model.replay_buffer.observations.shape, model.replay_buffer.observations.dtype
    ((100, 1, 1, 16), dtype('float16'))

    Papers: Tabbara et al., "Designing Latent Safety Filters using Pre-Trained Vision Models"; Fisac et al.,
    "Bridging Hamilton-Jacobi Safety Analysis and Reinforcement Learning" (ICRA 2019).

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` or a DQN policy class.
    :param env: the environment (must report margins, see ``margin``).
    :param margin: where ``h(s)`` comes from: ``"info"`` (``info[margin_key]``), ``"reward"``, a callable
        ``fn(obs, info) -> float``, a :class:`~sb3_hjsafe.hj.margins.MarginSource`, or a trained
        :class:`~sb3_hjsafe.classifier.FailureClassifier` on this model's backbone (its ``h(z)``).
    :param margin_key: the ``info`` key read by ``margin="info"``.
    :param gamma_schedule: anneal the discount toward 1 (a :class:`GammaSchedule` or its fields as a dict);
        ``None`` keeps ``gamma`` fixed.
    :param ignore_done: bootstrap through terminal states (the paper's reference code) instead of using ``h(s')``.
    :param margin_scale: multiply margins by this factor (Q-values are in scaled units).
    :param random_shift: shift the images of each gradient step's batch by up to this many pixels (DrQ's random
        shift: edges repeated, observations and next observations independently); needs images in the replay buffer.
    :param backbone: a registry backbone name or a module from :func:`~sb3_hjsafe.backbones.make_backbone`;
        ``None`` keeps SB3's feature extractors. Head options (``pool``, ``proprio_dim``, ...) go in
        ``policy_kwargs["features_extractor_kwargs"]``; a Dict observation holds ``"image"`` and ``"proprio"``.
    :param finetune: train the backbone (the replay buffer then keeps images); ``False`` freezes it and caches latents.
    :param finetune_blocks: with ``finetune=True``, train only the backbone's last ``k`` blocks (transformer blocks of
        a ViT, stages of a CNN) and what follows them; the frozen trunk's outputs are cached in the replay buffer,
        so a gradient step runs only the trained blocks. ``None`` trains the whole backbone.
    :param adapter_rank: with ``finetune_blocks``, train low-rank adapters (LoRA) of this rank on the attention
        projections of those blocks instead of the blocks themselves (ViT backbones; needs ``peft``). ``None``: no
        adapters.
    :param backbone_kwargs: arguments of :func:`~sb3_hjsafe.backbones.make_backbone` (``size``, ``image_size``,
        ``pretrained``, ``weights``, ...).
    :param backbone_lr: learning rate of a fine-tuned backbone (the heads use ``learning_rate``); it follows the
        learning-rate schedule in proportion.
    :param latent_dtype: dtype of cached latents with a frozen backbone: ``"auto"`` (float16 where its rounding is
        negligible, see :mod:`sb3_hjsafe.backbones.encoding`), ``"float16"`` or ``"float32"``.
    :param advantage_learning: advantage learning's ``alpha`` in ``[0, 1)`` (Bellemare et al., 2016): the target
        loses ``alpha`` times the action's gap ``max_b Q_target(s, b) - Q_target(s, a)``, which leaves ``V`` and the
        BRS unchanged and widens the gaps between actions by ``1 / (1 - alpha)``, so that ``argmax_a Q`` (the safe
        action) is less at the mercy of the critic's error. ``Q(s, a)`` of a worse action is then lower, and the
        critic-only shield, which compares ``Q(s, a_nom)`` with ``tau``, needs its ``tau`` chosen again. ``0``
        (default): the plain target.
    :param compile_backbone: compile a fine-tuned backbone with ``torch.compile(dynamic=False)`` before the first
        gradient step (each batch shape compiles once; needs a C++ compiler on the CPU). A saved model keeps the
        option and loads eager: it compiles again only when it trains.
    :param counterfactual_actions: store, beside each real transition, the outcome of every other action from the
        same state, which the env reports in ``info["counterfactuals"]`` (wrap it in
        :class:`~sb3_hjsafe.wrappers.counterfactual.CounterfactualActions`, which steps copies of the simulator):
        every visited state is then trained with every action, each with its own next frame. Each environment step
        fills ``n_actions`` rows of the replay buffer (size ``buffer_size`` accordingly); the gradient steps per
        environment step are unchanged.
    :param action_gap_weight: with ``counterfactual_actions``, each gradient step samples whole states (every
        action's row of one step, ``batch_size // n_actions`` of them) and adds, with this weight, the squared error
        of the differences between a state's Q-values against the differences between their targets
        (:func:`~sb3_hjsafe.hj.counterfactual.action_gap_loss`): the ranking of the actions is then fitted apart from
        the error in the state's value. ``buffer_size`` must be a multiple of the number of actions. ``0``
        (default): rows sampled one by one, the plain loss.
    :param counterfactual_advantage: with ``counterfactual_actions`` and ``advantage_learning``, sample whole states
        (as ``action_gap_weight`` does) and widen each state's gaps from its own actions' targets, advantage
        learning's fixed point ``y_max - (y_max - y) / (1 - alpha)`` computed directly
        (:func:`~sb3_hjsafe.hj.counterfactual.widened_gaps`), instead of through the target network's gaps.
    :param kwargs: the keyword arguments of :class:`~stable_baselines3.DQN`.
    """

    def __init__(
        self,
        policy: str | type[DQNPolicy],
        env: GymEnv | str,
        *,
        margin: str | MarginFn | MarginSource = "info",
        margin_key: str = "margin",
        gamma_schedule: GammaSchedule | dict | None = None,
        ignore_done: bool = False,
        margin_scale: float = 1.0,
        random_shift: int = 0,
        backbone: str | Backbone | None = None,
        finetune: bool = False,
        finetune_blocks: int | None = None,
        backbone_kwargs: dict[str, Any] | None = None,
        backbone_lr: float = 1e-6,
        latent_dtype: str = "auto",
        compile_backbone: bool = False,
        adapter_rank: int | None = None,
        advantage_learning: float = 0.0,
        counterfactual_actions: bool = False,
        action_gap_weight: float = 0.0,
        counterfactual_advantage: bool = False,
        **kwargs: Any,
    ) -> None:
        self.advantage_learning = check_advantage_learning(advantage_learning)
        self.action_gap_weight = check_action_gap_weight(action_gap_weight, counterfactual_actions)
        self.counterfactual_advantage = check_counterfactual_advantage(
            counterfactual_advantage, counterfactual_actions, self.advantage_learning
        )
        self._init_hj(margin, margin_key, gamma_schedule, ignore_done, margin_scale, random_shift, counterfactual_actions)
        self._init_backbone(
            backbone, finetune, backbone_kwargs, backbone_lr, latent_dtype, finetune_blocks, compile_backbone, adapter_rank
        )
        super().__init__(policy, env, **kwargs)

    def _setup_model(self) -> None:
        self._setup_margin_buffer()
        # SB3's load sets the saved attributes and then calls this, where DQN restarts its count of steps: a loaded
        # model that trains on would move its target updates out of phase. The saved count is kept.
        n_calls = vars(self).get("_n_calls", 0)
        with self._backbone_setup():
            super()._setup_model()
        self._n_calls = n_calls
        if self.finetune:
            self.policy.optimizer = self._finetune_optimizer(self.q_net)

    def _on_step(self) -> None:
        """DQN's ``_on_step``, whose target update leaves a backbone shared by both networks alone."""
        self._n_calls += 1
        if self._n_calls % max(self.target_update_interval // self.n_envs, 1) == 0:
            polyak_update_unshared(self.q_net.parameters(), self.q_net_target.parameters(), self.tau)
            polyak_update_unshared(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
        self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
        self.logger.record("rollout/exploration_rate", self.exploration_rate)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self._compile_backbone_for_training()
        self._fit_token_statistics_once()
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        self._update_gamma()

        losses, gap_losses, unsafe_fractions = [], [], []
        n_actions = int(self.action_space.n)  # type: ignore[attr-defined]  # DQN's space is Discrete
        for _ in range(gradient_steps):
            # The margin buffers return margins beside the transitions (see hj/buffers.py).
            if self.samples_whole_states:  # every action's row of one step
                buffer = cast(MarginStorage, self.replay_buffer)
                data = buffer.sample_groups(max(batch_size // n_actions, 1), n_actions, env=self._vec_normalize_env)
            else:
                data = cast(MarginReplayBufferSamples, self.replay_buffer.sample(batch_size, env=self._vec_normalize_env))  # type: ignore[union-attr]
            data = self._augmented(data)
            with th.no_grad():
                # Double DQN: the online network picks the next action, the target network values it.
                online_next, target_next = self._next_q_values(data.next_observations)
                next_values = th.gather(target_next, dim=1, index=online_next.argmax(dim=1, keepdim=True))
                target = self.hj_target(data, next_values)

            q_values, target_q_values = self._current_q_values(data.observations)
            if self.counterfactual_advantage:  # advantage learning's fixed point, from the state's own targets
                target = widened_gaps(target, data.actions, n_actions, self.advantage_learning)
            elif target_q_values is not None:  # advantage learning
                target = advantage_learning_target(target, target_q_values, data.actions, self.advantage_learning)
            current = th.gather(q_values, dim=1, index=data.actions.long())
            loss = F.smooth_l1_loss(current, target)
            if self.action_gap_weight:
                gap_loss = action_gap_loss(current, target, data.actions, n_actions)
                gap_losses.append(gap_loss.item())
                loss = loss + self.action_gap_weight * gap_loss
            losses.append(loss.item())
            unsafe_fractions.append(self._unsafe_fractions(data))

            self.policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))
        if gap_losses:
            self.logger.record("train/action_gap_loss", np.mean(gap_losses))
        self._record_hj(losses, unsafe_fractions)

    @property
    def samples_whole_states(self) -> bool:
        """Whether a gradient step samples whole states (every action's row of one step) instead of rows."""
        return bool(self.action_gap_weight or self.counterfactual_advantage)

    def _next_q_values(self, next_observations: Any) -> tuple[th.Tensor, th.Tensor]:
        """``Q(s', .)`` of the online and the target network (call under ``no_grad``); see :meth:`_both_q_values`."""
        return self._both_q_values(next_observations)

    def _current_q_values(self, observations: Any) -> tuple[th.Tensor, th.Tensor | None]:
        """``Q(s, .)`` of the online network, with its graph, and of the target network where advantage learning
        needs it (else ``None``); a backbone they share runs once for both."""
        if not self.advantage_learning or self.counterfactual_advantage:  # the target network's gaps are not used
            return self.q_net(observations), None
        return self._both_q_values(observations, detach_target=True)

    def _both_q_values(self, observations: Any, detach_target: bool = False) -> tuple[th.Tensor, th.Tensor]:
        """``Q(., .)`` of the online and the target network; a backbone they share runs once for both.

        The two networks' extractors differ only in their heads (pooling, proprioception), so the shared module's
        tokens are computed once: the same numbers as two full passes, at a third less of a fine-tuned step.
        ``detach_target`` computes the target network's values without a graph (the online one keeps its own).
        """
        online, target = self.q_net, self.q_net_target
        # the backbone extractors (sb3_hjsafe.backbones, not imported here: it loads timm) have shares_tokens_with
        shares = getattr(online.features_extractor, "shares_tokens_with", None)
        if shares is None or not shares(target.features_extractor):
            online_q = online(observations)
            with th.set_grad_enabled(th.is_grad_enabled() and not detach_target):
                return online_q, target(observations)
        extractor = cast("BackboneExtractor | LatentExtractor", online.features_extractor)
        target_extractor = cast("BackboneExtractor | LatentExtractor", target.features_extractor)
        preprocessed = preprocess_obs(observations, online.observation_space, online.normalize_images)
        tokens = extractor.tokens(preprocessed)
        online_q = online.q_net(extractor.head(tokens, preprocessed))
        with th.set_grad_enabled(th.is_grad_enabled() and not detach_target):
            target_tokens = tokens.detach() if detach_target else tokens
            return online_q, target.q_net(target_extractor.head(target_tokens, preprocessed))

    # ------------------------------------------------------------------ the safety-critic interface (latents in)
    def latent_q_values(self, latents: Any) -> th.Tensor:
        """``Q(z, .)`` for a batch of :meth:`encode_batch` outputs, shape ``(B, n_actions)``."""
        obs_tensor, _ = self.policy.obs_to_tensor(latents)
        with th.no_grad():
            return self.q_net(obs_tensor)

    def q_values(self, observation: Any) -> th.Tensor:
        """``Q(s, .)`` for a batch of raw observations, shape ``(B, n_actions)``."""
        return self.latent_q_values(self.encode_observation(observation))

    def latent_q_value(self, latents: Any, actions: np.ndarray) -> np.ndarray:
        """``Q(z, a)`` for a batch of latents and env actions, shape ``(B,)``."""
        q = self.latent_q_values(latents)
        index = th.as_tensor(np.asarray(actions).reshape(-1, 1), device=q.device).long()
        return th.gather(q, 1, index).squeeze(1).cpu().numpy()

    def latent_value(self, latents: Any) -> np.ndarray:
        """``V(z) = max_a Q(z, a)`` for a batch of latents, shape ``(B,)``."""
        return self.latent_q_values(latents).max(dim=1).values.cpu().numpy()

    def latent_safe_action(self, latents: Any) -> np.ndarray:
        """The safest action ``argmax_a Q(z, a)`` for a batch of latents, shape ``(B,)``."""
        return self.latent_q_values(latents).argmax(dim=1).cpu().numpy()
