"""HJDDPG: DDPG trained on the discounted Hamilton-Jacobi reach-avoid target."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar, cast

import numpy as np
import torch as th
from stable_baselines3 import DDPG
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.td3.policies import TD3Policy
from torch.nn import functional as F

from sb3_hjsafe.backbones.setup import BackboneMixin
from sb3_hjsafe.common.utils import polyak_update_unshared
from sb3_hjsafe.hj.buffers import MarginReplayBufferSamples
from sb3_hjsafe.hj.margins import MarginFn, MarginSource
from sb3_hjsafe.hj.mixin import HJMixin
from sb3_hjsafe.hj.reach_avoid import GammaSchedule, check_advantage_learning, subtract_gap

if TYPE_CHECKING:
    from sb3_hjsafe.backbones import Backbone


class HJDDPG(HJMixin, BackboneMixin, DDPG):
    """Safety actor-critic for continuous actions (Fisac et al., 2019; Tabbara et al., 2025).

    SB3's :class:`~stable_baselines3.DDPG` (TD3's update with one critic, no target noise, no policy delay) whose
    critic regresses the reach-avoid target ``(1 - gamma) h(s) + gamma min(h(s), Q_target(s', mu_target(s')))``.
    The actor maximises ``Q`` and so becomes the safest policy; ``predict`` returns its action. With
    ``n_critics > 1`` the next value is the minimum over critics, as in TD3.

    ``backbone="dinov2_cls"`` (any name of :func:`~sb3_hjsafe.backbones.list_backbones`) puts a pre-trained vision
    backbone in front of the actor, the critic and their targets, held once for all four: frozen, each observation
    is encoded once per environment step and the replay buffer stores latents; fine-tuned, it trains through the
    critic loss at ``backbone_lr`` (the actor uses its features without updating it; see
    :mod:`sb3_hjsafe.backbones.setup`). ``predict``, ``q_value``, ``value`` and ``safe_action`` take raw
    observations either way.

    Papers: Tabbara et al., "Designing Latent Safety Filters using Pre-Trained Vision Models"; Fisac et al.,
    "Bridging Hamilton-Jacobi Safety Analysis and Reinforcement Learning" (ICRA 2019).

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` or a TD3 policy class.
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
    :param compile_backbone: compile a fine-tuned backbone with ``torch.compile(dynamic=False)`` before the first
        gradient step (each batch shape compiles once; needs a C++ compiler on the CPU). A saved model keeps the
        option and loads eager: it compiles again only when it trains.
    :param advantage_learning: advantage learning's ``alpha`` in ``[0, 1)`` (Bellemare et al., 2016), as
        :class:`~sb3_hjsafe.HJDQN`'s, with the target actor's action as the best one known: the target loses
        ``alpha`` times ``max(Q_target(s, mu_target(s)) - Q_target(s, a), 0)``, which leaves ``V`` where it was and
        widens the critic's gaps between actions, so that the actor climbs a slope its error does not hide. ``0``
        (default): the plain target.
    :param kwargs: the keyword arguments of :class:`~stable_baselines3.DDPG`.
    """

    _policy_kwargs_defaults: ClassVar[dict[str, Any]] = {"n_critics": 1}  # DDPG's single critic

    def __init__(
        self,
        policy: str | type[TD3Policy],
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
        **kwargs: Any,
    ) -> None:
        self.advantage_learning = check_advantage_learning(advantage_learning)
        self._init_hj(margin, margin_key, gamma_schedule, ignore_done, margin_scale, random_shift)
        self._init_backbone(
            backbone, finetune, backbone_kwargs, backbone_lr, latent_dtype, finetune_blocks, compile_backbone, adapter_rank
        )
        if kwargs.get("policy_kwargs") is not None:
            # DDPG writes n_critics into policy_kwargs: a copy keeps the caller's dict (often reused) unchanged, and
            # load() completes a dict given to check against the saved one the same way.
            kwargs["policy_kwargs"] = dict(kwargs["policy_kwargs"])
        super().__init__(policy, env, **kwargs)

    def _setup_model(self) -> None:
        self._setup_margin_buffer()
        if self.finetune and self.policy_kwargs.get("share_features_extractor", False):
            raise ValueError(
                "finetune=True needs share_features_extractor=False: with a shared extractor SB3 trains it through the "
                "actor loss only, and the backbone is fine-tuned through the critic loss (it is held once either way)"
            )
        with self._backbone_setup():
            super()._setup_model()
        if self.finetune:
            self.critic.optimizer = self._finetune_optimizer(self.critic)
            self.actor.optimizer = self._finetune_optimizer(self.actor, train_backbone=False)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self._compile_backbone_for_training()
        self._fit_token_statistics_once()
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        self._update_gamma()

        actor_losses, critic_losses, unsafe_fractions = [], [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            # The margin buffers return margins beside the transitions (see hj/buffers.py).
            data = cast(MarginReplayBufferSamples, self.replay_buffer.sample(batch_size, env=self._vec_normalize_env))  # type: ignore[union-attr]
            data = self._augmented(data)
            with th.no_grad():
                noise = (
                    data.actions.clone()
                    .normal_(0, self.target_policy_noise)
                    .clamp(-self.target_noise_clip, self.target_noise_clip)
                )
                next_actions = (self.actor_target(data.next_observations) + noise).clamp(-1, 1)
                next_values = self._target_value(data.next_observations, next_actions)
                target = self.hj_target(data, next_values)
                if self.advantage_learning:
                    best, taken = self._target_values(data.observations, self.actor_target(data.observations), data.actions)
                    target = subtract_gap(target, best, taken, self.advantage_learning)

            current = self.critic(data.observations, data.actions)
            critic_loss = sum(F.mse_loss(q, target) for q in current)
            assert isinstance(critic_loss, th.Tensor)
            critic_losses.append(critic_loss.item())
            unsafe_fractions.append(self._unsafe_fractions(data))
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            if self._n_updates % self.policy_delay == 0:
                # The actor climbs Q: it becomes the policy that keeps the safety value highest.
                actor_loss = -self.critic.q1_forward(data.observations, self.actor(data.observations)).mean()  # type: ignore[arg-type]
                actor_losses.append(actor_loss.item())
                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()
                # A backbone shared by the networks is its own target: these updates leave it alone.
                polyak_update_unshared(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update_unshared(self.actor.parameters(), self.actor_target.parameters(), self.tau)
                polyak_update_unshared(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
                polyak_update_unshared(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if actor_losses:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
        self._record_hj(critic_losses, unsafe_fractions)

    def _target_value(self, observations: Any, actions: th.Tensor) -> th.Tensor:
        """The target critics' value of ``actions`` (the minimum over critics, as for the next values), ``(B, 1)``."""
        (value,) = self._target_values(observations, actions)
        return value

    def _target_values(self, observations: Any, *actions: th.Tensor) -> list[th.Tensor]:
        """:meth:`_target_value` of several batches of actions on the same observations, encoded once."""
        critic = self.critic_target
        features = critic.extract_features(observations, critic.features_extractor)
        return [
            th.cat([q_net(th.cat([features, batch], dim=1)) for q_net in critic.q_networks], dim=1)
            .min(dim=1, keepdim=True)
            .values
            for batch in actions
        ]

    # ------------------------------------------------------------------ the safety-critic interface (latents in)
    def latent_q_value(self, latents: Any, actions: np.ndarray) -> np.ndarray:
        """``Q(z, a)`` (first critic) for a batch of :meth:`encode_batch` outputs and env actions, shape ``(B,)``."""
        obs_tensor, _ = self.policy.obs_to_tensor(latents)
        shape = self.action_space.shape or ()
        scaled = self.policy.scale_action(np.asarray(actions, dtype=np.float32).reshape(-1, *shape))
        with th.no_grad():
            q = self.critic.q1_forward(obs_tensor, th.as_tensor(scaled, device=self.device))  # type: ignore[arg-type]
        return q.squeeze(1).cpu().numpy()

    def latent_value(self, latents: Any) -> np.ndarray:
        """``V(z) = Q(z, mu(z))``: the value of the actor's (safest) action, shape ``(B,)``."""
        obs_tensor, _ = self.policy.obs_to_tensor(latents)
        with th.no_grad():
            q = self.critic.q1_forward(obs_tensor, self.actor(obs_tensor))  # type: ignore[arg-type]
        return q.squeeze(1).cpu().numpy()

    def latent_safe_action(self, latents: Any) -> np.ndarray:
        """The actor's (safest) action in the env's action space, shape ``(B, *action_shape)``."""
        obs_tensor, _ = self.policy.obs_to_tensor(latents)
        with th.no_grad():
            scaled = self.actor(obs_tensor).cpu().numpy()
        return self.policy.unscale_action(scaled)
