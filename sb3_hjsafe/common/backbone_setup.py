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
* **fine-tuned** (``finetune=True``): the networks' extractors are
  :class:`~sb3_hjsafe.backbones.BackboneExtractor` around the shared module, the replay buffer keeps the uint8
  images, and the backbone trains through the critic loss only, in its own optimizer parameter group with
  ``backbone_lr`` (the paper: 1e-6 for the encoder, 1e-3 for the critic). The target networks reuse the online
  backbone: a lagged copy of a ViT would double its memory and forward cost, while at a learning rate a thousand
  times below the heads' the backbone moves far less per update than the target heads lag; the target's lag
  comes from its heads. Target updates skip the shared tensors
  (:func:`~sb3_hjsafe.backbones.polyak_update_unshared`), which SB3's ``polyak_update`` would scale in place.
* **saving**: the saved data holds the backbone's :class:`~sb3_hjsafe.backbones.spec.BackboneSpec` (registry
  name, size, image size, builder options, weight source, SHA-256 of its state), never the module. A frozen
  backbone's weights are one ``backbone`` entry of the zip; a fine-tuned one's are in the policy's state dict,
  stored once (the networks share its tensors). ``load`` rebuilds the module from the spec without fetching any
  weights, loads the saved ones and checks the checksum; a request for another backbone, or parameters from
  another backbone, are refused.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_normalize
from torch import nn

if TYPE_CHECKING:
    from sb3_hjsafe.backbones import Backbone
    from sb3_hjsafe.backbones.encoding import LatentEncoder
    from sb3_hjsafe.backbones.spec import BackboneSpec
    from sb3_hjsafe.wrappers.latent import LatentVecEnv

# sb3_hjsafe.backbones is imported where a backbone is used: it loads timm and torchvision, which
# backbone=None models (and ``import sb3_hjsafe``) never need.

#: the features_extractor_kwargs a backbone model accepts: options of the head around the backbone
EXTRACTOR_OPTIONS = ("pool", "image_key", "proprio_key", "proprio_dim", "proprio_hidden", "proprio_fusion")
#: the keys of a fine-tuned backbone inside a policy state dict
IN_POLICY = ".features_extractor.backbone."

SelfBackboneMixin = TypeVar("SelfBackboneMixin", bound="BackboneMixin")


def _mismatch(ours: Mapping[str, th.Tensor], theirs: Mapping[str, th.Tensor]) -> str | None:
    missing = sorted(set(ours) - set(theirs))
    unexpected = sorted(set(theirs) - set(ours))
    shapes = [
        f"{k} {tuple(theirs[k].shape)} vs {tuple(ours[k].shape)}"
        for k in ours
        if k in theirs and ours[k].shape != theirs[k].shape
    ]
    if not (missing or unexpected or shapes):
        return None

    def few(items: list[str]) -> str:
        return "[" + ", ".join(items[:6]) + (f", ... {len(items) - 6} more" if len(items) > 6 else "") + "]"

    return f"missing keys {few(missing)}; unexpected keys {few(unexpected)}; shape mismatches (file vs model) {few(shapes)}"


class BackboneMixin:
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
    ) -> None:
        if not isinstance(finetune, bool):
            raise TypeError(f"finetune must be True or False, got {type(finetune).__name__} {finetune!r}")
        if isinstance(backbone_lr, bool) or not (isinstance(backbone_lr, int | float) and math.isfinite(backbone_lr)):
            raise TypeError(f"backbone_lr must be a positive finite number, got {backbone_lr!r}")
        if backbone_lr <= 0:
            raise ValueError(f"backbone_lr must be a positive finite number, got {backbone_lr!r}")
        if backbone_kwargs is not None and not isinstance(backbone_kwargs, dict):
            raise TypeError(f"backbone_kwargs must be a dict of make_backbone arguments, got {type(backbone_kwargs).__name__}")
        self.finetune = finetune
        self.backbone_lr = float(backbone_lr)
        self.latent_dtype = latent_dtype
        self.backbone: Backbone | None = None
        self.backbone_spec: BackboneSpec | None = None
        #: the raw -> latent boundary of a frozen backbone (``None`` with a fine-tuned backbone or none)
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
        if not finetune:
            module.requires_grad_(False)
            module.eval()
        elif not any(p.requires_grad for p in module.parameters()):
            raise ValueError("finetune=True, but the backbone module passed in is frozen (requires_grad_(False))")
        self.backbone = cast("Backbone", module)
        self.backbone_spec = spec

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
        was_training = self.backbone.training
        self.backbone.eval()
        try:
            with th.no_grad():
                self.backbone(th.zeros((1, *image_space.shape), dtype=th.uint8, device=self.device))
        except ValueError as error:
            raise ValueError(f"the env's images {image_space.shape} do not suit the backbone: {error}") from error
        finally:
            self.backbone.train(was_training)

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
        from sb3_hjsafe.backbones.encoding import LatentEncoder, image_space_of, resolve_latent_dtype
        from sb3_hjsafe.backbones.spec import BackboneSpec

        spec = self.backbone_spec = BackboneSpec.from_dict(self.backbone_spec)  # a loaded model's data holds a dict
        backbone = self.backbone
        if backbone is None:  # loading: the saved file supplies the weights, nothing is fetched
            backbone = spec.build()
            backbone.requires_grad_(self.finetune).train(self.finetune)
            self.backbone = backbone
        backbone.to(self.device)
        options = self._extractor_options()
        image_key, proprio_key = options.get("image_key", "image"), options.get("proprio_key", "proprio")
        raw_space = self.observation_space
        image_space = image_space_of(raw_space, image_key)
        self._probe_backbone(image_space)
        policy_kwargs = self.policy_kwargs
        if self.finetune:
            # The buffer keeps uint8 images; SB3 only casts sampled batches to float, which the backbone reads as
            # pixels in [0, 255] (normalize_images=False spares dividing by 255 and multiplying back).
            normalize = policy_kwargs.get("normalize_images", False)
            extractor = {**options, "backbone": backbone, "finetune": True, "normalize_images": normalize}
            injected = {"features_extractor_class": BackboneExtractor, "normalize_images": normalize}
            policy_space = raw_space
        else:
            if spec.latent_dtype is None:
                dtype, error = resolve_latent_dtype(self.latent_dtype, backbone, image_space.shape)
                spec = self.backbone_spec = spec.replace(latent_dtype=dtype, float16_error=error)
            self.latent_dtype = str(spec.latent_dtype)
            self.latent_encoder = LatentEncoder(backbone, raw_space, self.latent_dtype, image_key, proprio_key)
            extractor, injected = options, {"features_extractor_class": LatentExtractor}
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

    # ------------------------------------------------------------------ saving and loading
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "backbone", "latent_encoder", "_sampling_from_latents"]  # type: ignore[misc]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()  # type: ignore[misc]
        if self.backbone_spec is not None and not self.finetune:
            # A frozen backbone is outside the policy: its weights are saved once, as their own entry.
            state_dicts = [*state_dicts, "backbone"]
        return state_dicts, variables

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        """SB3's ``save``, recording the checksum of the backbone's current weights in its spec.

        :param path: where to save (path or file-like).
        :param exclude: names of parameters to leave out, in addition to the defaults.
        :param include: names of parameters to keep, even if excluded by default.
        """
        spec = self.backbone_spec
        if self.backbone is None or spec is None:
            super().save(path, exclude, include)  # type: ignore[misc]
            return
        # Fine-tuning, or set_parameters from another file, changes the weights the checksum must describe.
        current = spec.with_weights_of(self.backbone)
        vars(self)["backbone_spec"] = current.to_dict()  # the saved data holds plain values, readable as JSON
        try:
            super().save(path, exclude, include)  # type: ignore[misc]
        finally:
            self.backbone_spec = current

    def _saved_backbone_state(self, params: Mapping[str, Any]) -> tuple[str, dict[str, th.Tensor]] | None:
        if "backbone" in params:
            return "frozen", dict(params["backbone"])
        policy = params.get("policy") or {}
        prefixes = sorted({key.split(IN_POLICY)[0] for key in policy if IN_POLICY in key})
        if not prefixes:
            return None
        head = prefixes[0] + IN_POLICY  # the networks share the module: one copy of the keys is its state
        return "fine-tuned", {key[len(head) :]: value for key, value in policy.items() if key.startswith(head)}

    def set_parameters(self, load_path_or_dict: Any, exact_match: bool = True, device: th.device | str = "auto") -> None:
        """SB3's ``set_parameters``, refusing parameters whose backbone is not this model's.

        :param load_path_or_dict: a saved model (path or file-like) or a dict of state dicts.
        :param exact_match: require every module of the model to be in the parameters.
        :param device: device to load the tensors on.
        """
        if isinstance(load_path_or_dict, dict):
            params = load_path_or_dict
        else:
            _, params, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
        saved = self._saved_backbone_state(params)
        where = "the parameters" if isinstance(load_path_or_dict, dict) else f"the parameters in {load_path_or_dict}"
        if self.backbone is None or self.backbone_spec is None:
            if saved is not None:
                raise ValueError(f"{where} hold a {saved[0]} backbone, but this model has backbone=None")
        elif saved is None:
            if exact_match:
                raise ValueError(f"{where} hold no backbone weights, but this model has a {self.backbone_spec.describe()}")
        else:
            mode = "fine-tuned" if self.finetune else "frozen"
            if saved[0] != mode:
                raise ValueError(f"{where} hold a {saved[0]} backbone, but this model has a {self.backbone_spec.describe()}")
            problem = _mismatch(self.backbone.state_dict(), saved[1])
            if problem is not None:
                raise ValueError(
                    f"{where} hold the weights of another backbone than this model's "
                    f"{self.backbone_spec.describe()}: {problem}"
                )
        super().set_parameters(params, exact_match, device)  # type: ignore[misc]

    @classmethod
    def load(
        cls: type[SelfBackboneMixin],
        path: Any,
        env: Any = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfBackboneMixin:
        """SB3's ``load``; the backbone is rebuilt from the saved spec and weights, with no download.

        ``backbone`` / ``backbone_kwargs`` / ``finetune`` may be passed to assert what the file must hold: a saved
        model keeps the backbone it was trained with, so another one is refused.

        :param path: the saved model (path or file-like).
        :param env: the environment to run it on (raw observations); ``None`` to only predict.
        :param device: device to load it on.
        :param custom_objects: saved objects to replace instead of unpickling them.
        :param print_system_info: print the system info saved with the model and the current one.
        :param force_reset: reset ``env`` before training.
        :param kwargs: attributes to set on the loaded model.
        """
        requested = {key: kwargs.pop(key) for key in ("backbone", "backbone_kwargs", "finetune") if key in kwargs}
        try:
            model = super().load(  # type: ignore[misc]
                path, env, device, custom_objects, print_system_info, force_reset, **kwargs
            )
        except KeyError as error:
            # SB3's load retries a failed set_parameters with a DQN-only patch, which turns our ValueError into a
            # KeyError for other algorithms: report the real cause.
            if isinstance(error.__context__, ValueError):
                raise error.__context__ from None
            raise
        model._check_loaded_backbone(path, requested)
        return model

    def _check_loaded_backbone(self, path: Any, requested: Mapping[str, Any]) -> None:
        spec = self.backbone_spec
        if spec is None:
            if requested.get("backbone") is not None:
                raise ValueError(f"{path} holds a model without a backbone; got backbone={requested['backbone']!r}")
            return
        from sb3_hjsafe.backbones import Backbone

        assert self.backbone is not None
        name = requested.get("backbone")
        name = name.cfg.name if isinstance(name, Backbone) else name
        kwargs = requested.get("backbone_kwargs") or {}
        wanted = {
            "name": name,
            "size": kwargs.get("size"),
            "image_size": kwargs.get("image_size"),
            "finetune": requested.get("finetune"),
        }
        clashes = [
            f"{key}={value!r} (saved: {spec[key]!r})"
            for key, value in wanted.items()
            if value is not None and value != spec[key]
        ]
        if clashes:
            raise ValueError(
                f"{path} holds a model trained with a {spec.describe()}; it cannot be loaded with {', '.join(clashes)}. "
                "A saved model keeps its backbone: load it without these arguments, or train a new model"
            )
        spec.verify(self.backbone, str(path))
