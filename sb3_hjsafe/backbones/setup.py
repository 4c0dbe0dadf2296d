"""A registry vision backbone inside HJDQN / HJDDPG: built once, frozen (encode once) or fine-tuned, saved once.

``backbone=None`` (the default) leaves SB3's own feature extractors exactly as they are. With a backbone:

* **one module per model.** The model holds the backbone; every network that needs it (Q and target Q; actor,
  critic and their targets) uses that same module, so a ViT is never built, held or saved twice.
* **frozen** (``finetune=False``, the default): the environment is wrapped in
  :class:`~sb3_hjsafe.wrappers.latent.LatentVecEnv`, which encodes each observation once, when it is returned.
  The policy is built on the latent space (:class:`~sb3_hjsafe.backbones.LatentExtractor`: pooling and the
  proprioception encoder), the replay buffer stores latents (float16 where lossless enough, see
  :mod:`sb3_hjsafe.backbones.encoding`), and gradient steps never run the backbone. The model's
  :class:`~sb3_hjsafe.backbones.encoding.LatentEncoder` (``model.latent_encoder``) is the one place raw
  observations become latents: ``predict``, ``q_value``, ``value`` and ``safe_action`` take raw observations and
  encode them there; ``latent_q_value``, ``latent_value`` and ``latent_safe_action`` take latents.
  ``model.observation_space`` stays the raw space, as the shield and ``load(path, env)`` expect. A callable
  ``margin`` then receives the latent observations, which is what a latent failure classifier ``h(z)`` needs.
* **partially fine-tuned** (``finetune=True, finetune_blocks=k``): the last ``k`` blocks of the backbone and what
  follows them (its final norm or head) train, the trunk before them is frozen. The trunk's output for each
  observation is computed once, as a frozen backbone's latents are (``LatentVecEnv``, the same
  :class:`~sb3_hjsafe.backbones.encoding.LatentEncoder` with ``trainable_blocks=k``, float16 where lossless), and
  the replay buffer stores it; the networks' :class:`~sb3_hjsafe.backbones.LatentExtractor` run the trained
  blocks on it, so a gradient step runs only the top. The trained blocks learn at ``backbone_lr`` and are
  saved as a fine-tuned backbone's are (the whole module, once, in the policy's state dict). With
  ``adapter_rank=r``, low-rank adapters of rank ``r`` on the attention projections of those blocks train instead
  of the blocks' own weights (:meth:`~sb3_hjsafe.backbones.base.Backbone.freeze_trunk`; ViTs, needs ``peft``).
* **fine-tuned** (``finetune=True``): the networks' extractors are
  :class:`~sb3_hjsafe.backbones.BackboneExtractor` around the shared module, the replay buffer keeps the uint8
  images, and the backbone trains through the critic loss only, in its own optimizer parameter group with
  ``backbone_lr`` (the paper: 1e-6 for the encoder, 1e-3 for the critic). The target networks reuse the online
  backbone: a lagged copy of a ViT would double its memory and forward cost, while at a learning rate a thousand
  times below the heads' the backbone moves far less per update than the target heads lag; the target's lag
  comes from its heads. Target updates skip the shared tensors
  (:func:`~sb3_hjsafe.backbones.polyak_update_unshared`), which SB3's ``polyak_update`` would scale in place.
* **saving**: the saved data holds the backbone's :class:`~sb3_hjsafe.backbones.spec.BackboneSpec` (registry
  name, size, image size, builder options, weight source, SHA-256 of its state), never the module
  (:mod:`sb3_hjsafe.backbones.saving`).
"""

from __future__ import annotations

import math
import shutil
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_normalize
from torch import nn

from sb3_hjsafe.backbones.saving import BackboneSaving

if TYPE_CHECKING:
    from sb3_hjsafe.backbones import Backbone
    from sb3_hjsafe.backbones.encoding import LatentEncoder
    from sb3_hjsafe.backbones.spec import BackboneSpec
    from sb3_hjsafe.wrappers.latent import LatentVecEnv

# sb3_hjsafe.backbones is imported where a backbone is used: it loads timm and torchvision, which
# backbone=None models (and ``import sb3_hjsafe``) never need.

#: the features_extractor_kwargs a backbone model accepts: options of the head around the backbone
EXTRACTOR_OPTIONS = (
    "pool", "image_key", "proprio_key", "proprio_dim", "proprio_hidden", "proprio_fusion", "standardize_tokens"
)  # fmt: skip
#: the most stored latents the token statistics of ``standardize_tokens`` are fitted on
TOKEN_STATISTICS_SAMPLES = 10_000


class BackboneMixin(BackboneSaving):
    """A registry backbone in an SB3 off-policy algorithm (place it before the algorithm in the bases).

    The algorithm calls :meth:`_init_backbone` before its parent's ``__init__``, runs its parent's
    ``_setup_model`` inside :meth:`_backbone_setup`, and passes observations through :meth:`encode_observation`
    before the policy sees them. See the module docstring for the design.
    """

    #: set while SB3 samples a training action from ``self._last_obs``: those observations are latents already
    _sampling_from_latents = False

    # Provided by the SB3 algorithm this mixin is combined with.
    env: VecEnv | None
    observation_space: spaces.Space
    policy_kwargs: dict[str, Any]
    policy: Any
    device: th.device
    lr_schedule: Schedule
    logger: Logger
    _current_progress_remaining: float

    def _init_backbone(
        self,
        backbone: str | Backbone | None,
        finetune: bool,
        backbone_kwargs: dict[str, Any] | None,
        backbone_lr: float,
        latent_dtype: str,
        finetune_blocks: int | None = None,
        compile_backbone: bool = False,
        adapter_rank: int | None = None,
    ) -> None:
        if not isinstance(finetune, bool):
            raise TypeError(f"finetune must be True or False, got {type(finetune).__name__} {finetune!r}")
        if not isinstance(compile_backbone, bool):
            given = f"{type(compile_backbone).__name__} {compile_backbone!r}"
            raise TypeError(f"compile_backbone must be True or False, got {given}")
        if compile_backbone and (backbone is None or not finetune or finetune_blocks is not None):
            raise ValueError(
                "compile_backbone=True compiles a fine-tuned backbone for the gradient steps, which run it whole: pass "
                "backbone=... with finetune=True and no finetune_blocks (a frozen or partially fine-tuned backbone's "
                "gradient steps do not run it)"
            )
        if compile_backbone:
            _check_cpp_compiler()
        _check_partial_options(finetune, finetune_blocks, adapter_rank)
        if isinstance(backbone_lr, bool) or not (isinstance(backbone_lr, int | float) and math.isfinite(backbone_lr)):
            raise TypeError(f"backbone_lr must be a positive finite number, got {backbone_lr!r}")
        if backbone_lr <= 0:
            raise ValueError(f"backbone_lr must be a positive finite number, got {backbone_lr!r}")
        if backbone_kwargs is not None and not isinstance(backbone_kwargs, dict):
            raise TypeError(f"backbone_kwargs must be a dict of make_backbone arguments, got {type(backbone_kwargs).__name__}")
        self.finetune = finetune
        #: partial fine-tuning: the number of last blocks that train (``None``: all of a fine-tuned backbone)
        self.finetune_blocks = finetune_blocks
        #: the rank of the low-rank adapters that train in those blocks instead of them (``None``: no adapters)
        self.adapter_rank = adapter_rank
        self.backbone_lr = float(backbone_lr)
        self.latent_dtype = latent_dtype
        #: compile the fine-tuned backbone at the first gradient step (:meth:`_compile_backbone_for_training`)
        self.compile_backbone = compile_backbone
        self._backbone_compiled = False
        self.backbone: Backbone | None = None
        self.backbone_spec: BackboneSpec | None = None
        #: the raw -> latent boundary of a frozen or partially fine-tuned backbone (``None`` otherwise)
        self.latent_encoder: LatentEncoder | None = None
        if backbone is None:
            if finetune or backbone_kwargs:
                given = "finetune=True" if finetune else f"backbone_kwargs={backbone_kwargs!r}"
                raise ValueError(
                    f"{given} needs a backbone: pass backbone='dinov2_cls' (or another name from "
                    "sb3_hjsafe.backbones.list_backbones()), or drop it to keep SB3's own feature extractors"
                )
            return
        from sb3_hjsafe.backbones import Backbone, make_backbone
        from sb3_hjsafe.backbones.encoding import LATENT_DTYPES
        from sb3_hjsafe.backbones.spec import BackboneSpec

        if latent_dtype not in LATENT_DTYPES:
            raise ValueError(f"latent_dtype must be one of {LATENT_DTYPES}, got {latent_dtype!r}")
        kwargs = dict(backbone_kwargs or {})
        weights = None
        if isinstance(backbone, str):
            module = make_backbone(backbone, **kwargs)
        elif isinstance(backbone, Backbone):
            if kwargs:
                raise ValueError(
                    f"backbone_kwargs={kwargs!r} apply to a backbone name; "
                    "pass them to make_backbone when you build the module"
                )
            module, weights = backbone, "those of the module passed in (saved with the model)"
            kwargs = {"resize": module.resize}
        else:
            raise TypeError(f"backbone must be a registry name, a Backbone module or None, got {type(backbone).__name__}")
        spec = BackboneSpec.of(module, kwargs, finetune, weights)  # also refuses a module that is not a Backbone
        self.backbone = cast("Backbone", module)
        self.backbone_spec = self._freeze_as_asked(self.backbone, spec, finetune_blocks, adapter_rank)

    def _freeze_as_asked(
        self, module: Backbone, spec: BackboneSpec, finetune_blocks: int | None, adapter_rank: int | None
    ) -> BackboneSpec:
        """Freeze all, none or the trunk of a new model's backbone; warn where frozen weights are random."""
        from sb3_hjsafe.backbones.spec import RANDOM_WEIGHTS

        finetune = spec.finetune
        if finetune and not any(p.requires_grad for p in module.parameters()):
            raise ValueError("finetune=True, but the backbone module passed in is frozen (requires_grad_(False))")
        if finetune_blocks is not None:
            module.check_trainable_blocks(finetune_blocks)
            module.freeze_trunk(finetune_blocks, adapter_rank)
            spec = spec.replace(finetune_blocks=finetune_blocks, adapter_rank=adapter_rank)
        elif not finetune:
            module.requires_grad_(False)
            module.eval()
        if (not finetune or finetune_blocks is not None) and spec.weights == RANDOM_WEIGHTS:
            frozen = "frozen" if not finetune else f"frozen but for its last {finetune_blocks} of {module.n_blocks} blocks,"
            warnings.warn(
                f"backbone={spec.name!r} is {frozen} with random weights: its frozen features never learn. Pass "
                "finetune=True (without finetune_blocks) to train it with the critic (the paper's Scratch), or "
                "pretrained weights in backbone_kwargs (pretrained=True, weights=...)",
                UserWarning,
                stacklevel=4,
            )
        return spec

    def _compile_backbone_for_training(self) -> None:
        """With ``compile_backbone``, compile the backbone in place before the first gradient step.

        ``nn.Module.compile(dynamic=False)``: the state dict keeps its keys, so saving and loading are unchanged.
        Each input shape compiles once (the gradient step's batches, the collection's ``n_envs`` observations);
        torch runs the module eagerly past its recompile limit. A loaded model starts eager and compiles when it
        trains again, so evaluating or exporting it never waits for a compile.
        """
        if not self.compile_backbone or self._backbone_compiled:
            return
        assert self.backbone is not None
        _check_cpp_compiler()
        self.backbone.compile(dynamic=False)
        self._backbone_compiled = True

    def _fit_token_statistics_once(self) -> None:
        """Before the first gradient step, fit ``standardize_tokens``' statistics on the stored latents.

        Every network's extractor (online and target) gets the same statistics, from the first
        :data:`TOKEN_STATISTICS_SAMPLES` transitions of the replay buffer (those collected before learning starts);
        they are fixed afterwards, so the targets never move under the critic. A loaded model keeps its own.
        """
        from sb3_hjsafe.backbones import LatentExtractor

        waiting = [m for m in self.policy.modules() if isinstance(m, LatentExtractor) and m.needs_token_statistics]
        if not waiting:
            return
        buffer = self.replay_buffer  # type: ignore[attr-defined]  # the off-policy algorithm's
        stored = buffer.observations
        if isinstance(stored, dict):
            stored = stored[self._extractor_options().get("image_key", "image")]
        filled = buffer.buffer_size if buffer.full else buffer.pos
        tokens = np.asarray(stored[:filled]).reshape(-1, *stored.shape[2:])[:TOKEN_STATISTICS_SAMPLES]
        for extractor in waiting:
            extractor.fit_token_statistics(tokens)
        self.logger.record("train/token_scale", float(waiting[0].token_scale))

    def _caches_latents(self) -> bool:
        """Whether the replay buffer stores latents (a frozen backbone's, or a partially fine-tuned one's trunk's)."""
        return self.backbone_spec is not None and (not self.finetune or bool(self.finetune_blocks))

    @property
    def latent_observation_space(self) -> spaces.Space | None:
        """The observation space the policy and the replay buffer see with a frozen backbone (``None`` otherwise)."""
        return None if self.latent_encoder is None else self.latent_encoder.latent_space

    # ------------------------------------------------------------------ building the model
    def _extractor_options(self) -> dict[str, Any]:
        if "features_extractor_class" in self.policy_kwargs:
            raise ValueError(
                "backbone= sets the features extractor: drop policy_kwargs['features_extractor_class'] (pass the head "
                f"options {list(EXTRACTOR_OPTIONS)} in policy_kwargs['features_extractor_kwargs'])"
            )
        options = dict(self.policy_kwargs.get("features_extractor_kwargs") or {})
        unknown = sorted(set(options) - set(EXTRACTOR_OPTIONS))
        if unknown:
            raise ValueError(
                f"features_extractor_kwargs {unknown} do not apply with backbone=: valid options are "
                f"{list(EXTRACTOR_OPTIONS)}; backbone arguments (size, image_size, weights, ...) go in backbone_kwargs"
            )
        return options

    def _probe_backbone(self, image_space: spaces.Box) -> None:
        """Run the backbone on one image of the env's size: a size it refuses is reported now, not mid-training."""
        assert self.backbone is not None
        try:
            with self.backbone.evaluating(), th.no_grad():
                self.backbone(th.zeros((1, *image_space.shape), dtype=th.uint8, device=self.device))
        except ValueError as error:
            raise ValueError(f"the env's images {image_space.shape} do not suit the backbone: {error}") from error

    @contextmanager
    def _backbone_setup(self) -> Iterator[None]:
        """Around the parent's ``_setup_model``: the policy and the replay buffer get the backbone's spaces.

        SB3 builds both from ``self.observation_space`` and ``self.policy_kwargs``; they hold the latent space and
        the extractor (with the module) only while it runs, so that neither the module nor the latent space is
        pickled into the saved data, and ``observation_space`` stays the raw space that environments are checked
        against.
        """
        if self.backbone_spec is None:
            yield
            return
        from sb3_hjsafe.backbones import BackboneExtractor, LatentExtractor
        from sb3_hjsafe.backbones.encoding import LatentEncoder, image_space_of
        from sb3_hjsafe.backbones.spec import BackboneSpec

        spec = self.backbone_spec = BackboneSpec.from_dict(self.backbone_spec)  # a loaded model's data holds a dict
        backbone = self.backbone
        blocks = self.finetune_blocks or 0
        if backbone is None:  # loading: the saved file supplies the weights, nothing is fetched
            backbone = spec.build()
            if blocks:
                backbone.freeze_trunk(blocks, spec.adapter_rank)
            else:
                backbone.requires_grad_(self.finetune).train(self.finetune)
            self.backbone = backbone
        backbone.to(self.device)
        options = self._extractor_options()
        image_key, proprio_key = options.get("image_key", "image"), options.get("proprio_key", "proprio")
        raw_space = self.observation_space
        image_space = image_space_of(raw_space, image_key)
        self._probe_backbone(image_space)
        policy_kwargs = self.policy_kwargs
        if options.get("standardize_tokens") and self.finetune and not blocks:
            raise ValueError(
                "standardize_tokens is fitted on stored latents: a frozen backbone's tokens (finetune=False) or a "
                "partially fine-tuned one's trunk outputs (finetune_blocks); a fully fine-tuned backbone stores "
                "images. Drop it from features_extractor_kwargs, or train with finetune=False or finetune_blocks"
            )
        if self.finetune and not blocks:
            # The buffer keeps uint8 images; SB3 only casts sampled batches to float, which the backbone reads as
            # pixels in [0, 255] (normalize_images=False spares dividing by 255 and multiplying back).
            normalize = policy_kwargs.get("normalize_images", False)
            extractor = {**options, "backbone": backbone, "finetune": True, "normalize_images": normalize}
            injected = {"features_extractor_class": BackboneExtractor, "normalize_images": normalize}
            policy_space = raw_space
        else:
            # Frozen, or partially: the latents are the outputs of the whole backbone, or of its frozen trunk.
            if spec.latent_dtype is None:  # a new model measures the dtype; a loaded one keeps the saved one
                encoder, error = LatentEncoder.resolved(
                    backbone, raw_space, self.latent_dtype, image_key, proprio_key, trainable_blocks=blocks
                )
                spec = self.backbone_spec = spec.replace(latent_dtype=str(encoder.latent_dtype), float16_error=error)
            else:
                encoder = LatentEncoder(backbone, raw_space, str(spec.latent_dtype), image_key, proprio_key, blocks)
            self.latent_encoder = encoder
            self.latent_dtype = str(encoder.latent_dtype)
            extractor = {**options, "backbone": backbone, "trainable_blocks": blocks} if blocks else options
            injected = {"features_extractor_class": LatentExtractor}
            policy_space = self.latent_encoder.latent_space
            if self.env is not None:
                self.env = self._latent_env(self.env)
        self.policy_kwargs = {**policy_kwargs, **injected, "features_extractor_kwargs": extractor}
        self.observation_space = policy_space
        try:
            yield
        finally:
            self.policy_kwargs = policy_kwargs
            self.observation_space = raw_space

    def _latent_env(self, env: VecEnv) -> LatentVecEnv:
        from sb3_hjsafe.wrappers.latent import LatentVecEnv

        assert self.latent_encoder is not None
        if isinstance(env, LatentVecEnv):
            env = env.venv
        if unwrap_vec_normalize(env) is not None:
            raise ValueError(
                "VecNormalize cannot be used with a frozen backbone: SB3 would store its original (raw image) "
                "observations in the replay buffer instead of the latents. Remove VecNormalize, or use finetune=True"
            )
        return LatentVecEnv(env, self.latent_encoder)

    def _finetune_optimizer(self, module: nn.Module, train_backbone: bool = True) -> th.optim.Optimizer:
        """An optimizer of the policy's class and options over ``module``: the backbone in its own parameter group.

        :param module: the network whose loss trains it (the Q-network, the critic, the actor).
        :param train_backbone: include the backbone (only the critic loss fine-tunes it, not the actor's).
        """
        from sb3_hjsafe.backbones import backbone_param_groups

        lr = self.lr_schedule(1)
        groups = backbone_param_groups(module, lr=lr, backbone_lr=self.backbone_lr)
        if not train_backbone:
            groups = [group for group in groups if group["name"] != "backbone"]
        return self.policy.optimizer_class(groups, **self.policy.optimizer_kwargs)  # type: ignore[call-arg]

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        super()._update_learning_rate(optimizers)  # type: ignore[misc]
        if not self.finetune:
            return
        from sb3_hjsafe.backbones import set_group_learning_rates

        # SB3 has just set one rate on every group: give the backbone group its own again.
        lr = self.lr_schedule(self._current_progress_remaining)
        for optimizer in optimizers if isinstance(optimizers, list) else [optimizers]:
            set_group_learning_rates(optimizer, lr)
        self.logger.record("train/backbone_learning_rate", lr * self.backbone_lr / self.lr_schedule(1))

    # ------------------------------------------------------------------ raw observations in
    def encode_observation(self, observation: Any) -> Any:
        """The observation the policy takes, for a raw one (single or batched, channel-last or channel-first images).

        With a frozen backbone, its latents (:meth:`LatentEncoder.encode`); with a fine-tuned backbone or none, the
        observation itself (SB3's policy converts it).

        :param observation: a raw observation or batch, as the environment returns it.
        """
        if self.latent_encoder is None:
            return observation
        return self.latent_encoder.encode(observation)

    def encode_batch(self, batch: Any) -> Any:
        """The latents of a batch of raw observations already in the model's layout (see ``observation_batch``).

        The safety-critic interface: a filter converts an observation once and calls the ``latent_*`` methods on
        what this returns. Without a frozen backbone the batch itself is the critic's input.

        :param batch: a batch of raw observations, channel-first and checked.
        """
        return batch if self.latent_encoder is None else self.latent_encoder.encode_batch(batch)

    if TYPE_CHECKING:  # the algorithm defines these three on latents (the outputs of encode_batch)

        def latent_q_value(self, latents: Any, actions: np.ndarray) -> np.ndarray: ...
        def latent_value(self, latents: Any) -> np.ndarray: ...
        def latent_safe_action(self, latents: Any) -> np.ndarray: ...

    def q_value(self, observation: Any, actions: np.ndarray) -> np.ndarray:
        """``Q(s, a)`` for a batch of raw observations and env actions, shape ``(B,)``."""
        return self.latent_q_value(self.encode_observation(observation), actions)

    def value(self, observation: Any) -> np.ndarray:
        """``V(s)``, the value of the safest action, for a batch of raw observations, shape ``(B,)``."""
        return self.latent_value(self.encode_observation(observation))

    def safe_action(self, observation: Any) -> np.ndarray:
        """The safest action for a batch of raw observations, in the env's action space."""
        return self.latent_safe_action(self.encode_observation(observation))

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``, on raw observations whatever the backbone.

        :param observation: the input observation (raw, as the environment returns it).
        :param state: the last states (recurrent policies).
        :param episode_start: the last masks (recurrent policies).
        :param deterministic: whether to return deterministic actions.
        """
        if not self._sampling_from_latents:
            observation = self.encode_observation(observation)
        return super().predict(observation, state, episode_start, deterministic)  # type: ignore[misc]

    def _sample_action(self, *args: Any, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
        """SB3's ``_sample_action``: it predicts from ``self._last_obs``, which the LatentVecEnv already encoded."""
        self._sampling_from_latents = self.latent_encoder is not None
        try:
            return super()._sample_action(*args, **kwargs)  # type: ignore[misc]
        finally:
            self._sampling_from_latents = False

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        """SB3's ``set_env`` for a raw environment; with a frozen backbone it is then wrapped to encode once.

        :param env: the environment (raw observations, as at construction).
        :param force_reset: reset it before training.
        """
        from sb3_hjsafe.wrappers.latent import LatentVecEnv

        super().set_env(env.venv if isinstance(env, LatentVecEnv) else env, force_reset)  # type: ignore[misc]
        if self.latent_encoder is not None and self.env is not None:
            self.env = self._latent_env(self.env)


def cpp_compiler_available() -> bool:
    """Whether a C++ compiler is on PATH, which torch.compile's CPU backend (inductor) needs for its kernels."""
    return any(shutil.which(name) for name in ("c++", "g++", "clang++"))


def _check_partial_options(finetune: bool, finetune_blocks: int | None, adapter_rank: int | None) -> None:
    """Refuse partial fine-tuning options given without the one they need, by name."""
    if finetune_blocks is not None and not finetune:
        raise ValueError(
            f"finetune_blocks={finetune_blocks!r} trains the backbone's last blocks: pass finetune=True with it "
            "(finetune=False freezes the whole backbone)"
        )
    if adapter_rank is not None and finetune_blocks is None:
        raise ValueError(
            f"adapter_rank={adapter_rank!r} puts low-rank adapters in the backbone's last blocks: pass "
            "finetune=True and finetune_blocks=k with it (the number of last blocks that get adapters)"
        )


def _check_cpp_compiler() -> None:
    """Refuse ``compile_backbone=True`` early where no C++ compiler is installed."""
    if not cpp_compiler_available():
        raise RuntimeError(
            "compile_backbone=True needs a C++ compiler for torch.compile's CPU kernels (none of c++, g++, clang++ "
            "is on PATH): install one (e.g. apt install g++) or leave compile_backbone=False"
        )
