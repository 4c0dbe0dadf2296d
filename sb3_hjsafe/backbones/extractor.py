"""Stable-Baselines3 features extractor around a registry backbone, with an optional proprioception encoder.

SB3 divides uint8 image observations by 255 before the extractor when the policy has ``normalize_images=True``
(its default). The backbones want raw pixels (they apply their own value range and mean/std), so
:class:`BackboneExtractor` takes the policy's ``normalize_images`` and, when it is ``True``, undoes the division
exactly (``round(x * 255)``: the observations were integers). Passing a mismatched flag is caught: a backbone
refuses float images whose maximum is at most 1.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_hjsafe.backbones.base import Backbone
from sb3_hjsafe.backbones.encoding import image_space_of
from sb3_hjsafe.backbones.registry import make_backbone
from sb3_hjsafe.common.utils import polyak_update_unshared  # noqa: F401  (part of this module's API)

POOLS = ("flatten", "mean")
FUSIONS = ("concat", "tokens")


def _split_space(space: spaces.Space, image_key: str, proprio_key: str) -> tuple[spaces.Box, spaces.Box | None]:
    if isinstance(space, spaces.Dict):
        keys = set(space.spaces)
        if image_key not in keys or not keys <= {image_key, proprio_key}:
            raise ValueError(
                f"Dict observations must have the key {image_key!r} and optionally {proprio_key!r}, got {sorted(keys)}; "
                "set image_key / proprio_key to your names"
            )
        proprio = space.spaces.get(proprio_key)
        if proprio is not None and not (isinstance(proprio, spaces.Box) and len(proprio.shape) == 1):
            raise TypeError(f"proprioception {proprio_key!r} must be a 1-D Box, got {proprio}")
        image = space.spaces[image_key]
    elif isinstance(space, spaces.Box):
        image, proprio = space, None
    else:
        raise TypeError(f"BackboneExtractor needs a Box image space or a Dict of image + proprio, got {space}")
    return image_space_of(image), proprio


class BackboneExtractor(BaseFeaturesExtractor):
    """Encode image observations with a registry backbone (frozen or fine-tuned), plus proprioception.

    Features: the backbone's tokens ``(B, T, D)``, flattened (``pool="flatten"``: ``T * D`` features, the paper's
    concatenation of DINOv2 patch tokens; a CLS backbone gives ``D``) or averaged over tokens (``pool="mean"``:
    ``D``). With Dict observations the ``"proprio"`` vector goes through its own MLP encoder (as in DINO-WM) to
    ``proprio_dim`` features, fused with the visual ones: appended once (``proprio_fusion="concat"``) or to every
    token before pooling (``"tokens"``, DINO-WM's layout).

    To share one backbone between networks (SB3 builds an extractor per network copy: Q and target Q, actor and
    critic), pass the same module instance as ``backbone``: it is held once. SB3's ``polyak_update`` must then skip
    it, since a shared parameter is its own target (``tau=1`` zeroes it, ``tau<1`` shrinks it): use
    :func:`polyak_update_unshared` for target updates.

    >>> from gymnasium import spaces
    >>> space = spaces.Box(0, 255, (3, 32, 32), dtype="uint8")
    >>> extractor = BackboneExtractor(space, "scratch_cnn", size="tiny", normalize_images=False)
    >>> extractor.features_dim
    16

    :param observation_space: ``Box(0, 255, (3, H, W), uint8)``, or a ``Dict`` of it and a 1-D proprio ``Box``.
    :param backbone: a registry name, or a backbone module (from :func:`make_backbone`) to share.
    :param pretrained: with a name: load the default weights.
    :param weights: with a name: weight source name, checkpoint path or state dict.
    :param size: with a name: the backbone size.
    :param image_size: with a name: the side the backbone runs on (inputs are resized to it).
    :param backbone_kwargs: with a name: further arguments of the backbone's builder.
    :param finetune: train the backbone; ``False`` freezes it (``requires_grad_(False)``, kept in eval mode, run
        without autograd), for every network sharing the module.
    :param normalize_images: the policy's ``normalize_images`` (SB3's default is ``True``): whether SB3 divided
        the images by 255, which is then undone.
    :param pool: ``"flatten"`` or ``"mean"`` over tokens.
    :param image_key: key of the image in Dict observations.
    :param proprio_key: key of the proprioception in Dict observations.
    :param proprio_dim: size of the proprioception embedding.
    :param proprio_hidden: hidden width of the proprioception MLP.
    :param proprio_fusion: ``"concat"`` or ``"tokens"``.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        backbone: str | Backbone = "dinov2_cls",
        *,
        pretrained: bool = False,
        weights: object = None,
        size: str | None = None,
        image_size: int | None = None,
        backbone_kwargs: dict | None = None,
        finetune: bool = False,
        normalize_images: bool = True,
        pool: str = "flatten",
        image_key: str = "image",
        proprio_key: str = "proprio",
        proprio_dim: int = 16,
        proprio_hidden: int = 64,
        proprio_fusion: str = "concat",
    ) -> None:
        _, proprio_space = _split_space(observation_space, image_key, proprio_key)
        _check_head_options(pool, proprio_fusion)
        if isinstance(backbone, str):
            built = make_backbone(
                backbone, pretrained=pretrained, weights=weights, size=size, image_size=image_size, **(backbone_kwargs or {})
            )
            if not isinstance(built, Backbone):  # every registry builder returns one; a custom registration may not
                raise TypeError(f"backbone {backbone!r} built a {type(built).__name__}, not a sb3_hjsafe.backbones.Backbone")
            module = built
        elif not isinstance(backbone, Backbone):
            raise TypeError(f"backbone must be a registry name or a Backbone module, got {type(backbone).__name__}")
        elif pretrained or weights is not None or size is not None or image_size is not None or backbone_kwargs:
            raise ValueError(
                "pretrained/weights/size/image_size/backbone_kwargs apply to a backbone name; "
                "pass them to make_backbone when you build the shared module"
            )
        else:
            module = backbone
        if finetune and not any(p.requires_grad for p in module.parameters()):
            raise ValueError("finetune=True, but this backbone module is frozen (a frozen extractor shares it)")
        if module.embed_dim is None:
            raise ValueError(f"backbone {module.cfg.name} does not know its embedding size (embed_dim=None)")
        features = _features_dim(module.n_tokens(), module.embed_dim, proprio_space, proprio_dim, pool, proprio_fusion)
        super().__init__(observation_space, features)
        self.finetune, self.normalize_images, self.pool = finetune, normalize_images, pool
        self.image_key, self.proprio_key, self.proprio_fusion = image_key, proprio_key, proprio_fusion
        self.backbone: Backbone = module
        if not finetune:
            module.requires_grad_(False)
            module.eval()
        self.proprio_encoder = _proprio_encoder(proprio_space, proprio_hidden, proprio_dim)

    def train(self, mode: bool = True) -> BackboneExtractor:
        """Set training mode, keeping a frozen backbone in eval mode (no dropout, no BatchNorm statistics updates).

        :param mode: training (``True``) or evaluation mode.
        """
        super().train(mode)
        if not self.finetune:
            self.backbone.eval()
        return self

    def forward(self, observations: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        return self.head(self.tokens(observations), observations)

    def tokens(self, observations: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        """What the shared backbone computes: its tokens ``(B, T, D)`` for the observations' images."""
        images = observations[self.image_key] if isinstance(observations, dict) else observations
        if self.normalize_images and images.is_floating_point():
            images = torch.round(images * 255.0)  # SB3 divided the uint8 pixels by 255: recover them exactly
        with torch.set_grad_enabled(self.finetune and torch.is_grad_enabled()):
            return self.backbone(images)

    def shares_tokens_with(self, other: BaseFeaturesExtractor) -> bool:
        """Whether ``other`` computes the same :meth:`tokens` (the same backbone module), so one pass serves both."""
        return isinstance(other, BackboneExtractor) and other.backbone is self.backbone and other.finetune == self.finetune

    def head(self, tokens: torch.Tensor, observations: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        """This extractor's own part: pooling, and the proprioception encoder and its fusion."""
        proprio = None
        if self.proprio_encoder is not None:
            assert isinstance(observations, dict)  # the space had a proprio key
            proprio = self.proprio_encoder(observations[self.proprio_key].float())
        return _pool_and_fuse(tokens, proprio, self.pool, self.proprio_fusion)


class LatentExtractor(BaseFeaturesExtractor):
    """The head of :class:`BackboneExtractor` on tokens a frozen backbone already computed.

    With a frozen backbone the HJ algorithms encode each observation once, when the environment returns it
    (:class:`~sb3_hjsafe.wrappers.latent.LatentVecEnv`), and the policy sees the tokens ``(T, D)`` instead of the
    image. This extractor pools them and fuses the proprioception exactly as :class:`BackboneExtractor` does, so
    a gradient step never runs the backbone.

    With partial fine-tuning (``backbone`` and ``trainable_blocks=k``), the cached latents are the output of the
    backbone's frozen trunk (:meth:`~sb3_hjsafe.backbones.base.Backbone.forward_trunk`), and this extractor runs
    the trained last ``k`` blocks and the backbone's finish on them before pooling: a gradient step runs only
    those blocks. As with :class:`BackboneExtractor`, pass one module to every network that shares it.

    >>> from gymnasium import spaces
    >>> LatentExtractor(spaces.Box(-float("inf"), float("inf"), (4, 32), dtype="float16"), pool="mean").features_dim
    32

    :param observation_space: tokens ``Box(-inf, inf, (T, D))`` (with ``backbone``: the trunk's outputs), or a
        ``Dict`` of them and a 1-D proprio ``Box``.
    :param backbone: partial fine-tuning: the backbone whose last ``trainable_blocks`` blocks run here.
    :param trainable_blocks: the number of last blocks of ``backbone`` that train (with ``backbone`` only).
    :param pool: ``"flatten"`` or ``"mean"`` over tokens.
    :param image_key: key of the tokens in Dict observations.
    :param proprio_key: key of the proprioception in Dict observations.
    :param proprio_dim: size of the proprioception embedding.
    :param proprio_hidden: hidden width of the proprioception MLP.
    :param proprio_fusion: ``"concat"`` or ``"tokens"``.
    :param standardize_tokens: centre each token value on its mean over the observations the statistics are
        fitted on and divide them all by one spread (:meth:`fit_token_statistics`; HJDQN and HJDDPG fit them on
        their replay buffer before their first gradient step). A pre-trained ViT's CLS token is mostly a constant
        vector with small changes from frame to frame; the head then learns from those changes instead of from the
        constant. With ``backbone`` the statistics are those of the pre-trained top's outputs before it trains, and
        stay fixed while it trains (an affine map in front of the head, not a normalisation that follows the
        blocks). The statistics are buffers, saved and loaded with the policy.
    """

    #: the statistics of ``standardize_tokens`` (registered only with it)
    token_mean: torch.Tensor
    token_scale: torch.Tensor
    token_statistics_fitted: torch.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        *,
        backbone: Backbone | None = None,
        trainable_blocks: int = 0,
        pool: str = "flatten",
        image_key: str = "image",
        proprio_key: str = "proprio",
        proprio_dim: int = 16,
        proprio_hidden: int = 64,
        proprio_fusion: str = "concat",
        standardize_tokens: bool = False,
    ) -> None:
        _check_head_options(pool, proprio_fusion)
        if not isinstance(standardize_tokens, bool):
            raise TypeError(f"standardize_tokens must be True or False, got {standardize_tokens!r}")
        if (backbone is None) != (trainable_blocks == 0):
            raise ValueError(
                "partial fine-tuning needs both backbone= (the shared module) and trainable_blocks >= 1; "
                f"got backbone={type(backbone).__name__} and trainable_blocks={trainable_blocks!r}"
            )
        proprio_space: spaces.Box | None = None
        tokens_space = observation_space
        if isinstance(observation_space, spaces.Dict):
            keys = set(observation_space.spaces)
            if image_key not in keys or not keys <= {image_key, proprio_key}:
                raise ValueError(
                    f"Dict latent observations must have the key {image_key!r} and optionally {proprio_key!r}, "
                    f"got {sorted(keys)}; set image_key / proprio_key to your names"
                )
            tokens_space = observation_space.spaces[image_key]
            proprio = observation_space.spaces.get(proprio_key)
            if proprio is not None:
                if not (isinstance(proprio, spaces.Box) and len(proprio.shape) == 1):
                    raise TypeError(f"proprioception {proprio_key!r} must be a 1-D Box, got {proprio}")
                proprio_space = proprio
        if backbone is not None:
            trunk_shape = backbone.trunk_output_shape(backbone.check_trainable_blocks(trainable_blocks))
            if not (isinstance(tokens_space, spaces.Box) and tokens_space.shape == trunk_shape):
                raise ValueError(
                    f"the latents {tokens_space} are not the output {trunk_shape} of {backbone.cfg.name}'s trunk "
                    f"before its last {trainable_blocks} blocks"
                )
            assert backbone.embed_dim is not None  # checked by every Backbone user before
            n_tokens, embed_dim = backbone.n_tokens(), backbone.embed_dim
        elif not (isinstance(tokens_space, spaces.Box) and len(tokens_space.shape) == 2):
            raise TypeError(f"LatentExtractor needs backbone tokens, a Box of shape (T, D), got {tokens_space}")
        else:
            n_tokens, embed_dim = tokens_space.shape
        super().__init__(
            observation_space, _features_dim(n_tokens, embed_dim, proprio_space, proprio_dim, pool, proprio_fusion)
        )
        self.pool, self.image_key, self.proprio_key, self.proprio_fusion = pool, image_key, proprio_key, proprio_fusion
        self.backbone, self.trainable_blocks = backbone, trainable_blocks
        self.proprio_encoder = _proprio_encoder(proprio_space, proprio_hidden, proprio_dim)
        self.standardize_tokens = standardize_tokens
        self._latent_shape = tuple(tokens_space.shape)
        if standardize_tokens:  # identity until fitted
            self.register_buffer("token_mean", torch.zeros(n_tokens, embed_dim))
            self.register_buffer("token_scale", torch.ones(()))
            self.register_buffer("token_statistics_fitted", torch.zeros((), dtype=torch.bool))

    @property
    def needs_token_statistics(self) -> bool:
        """Whether :meth:`fit_token_statistics` is still to be called (``standardize_tokens`` and not fitted yet)."""
        return self.standardize_tokens and not bool(self.token_statistics_fitted)

    def fit_token_statistics(self, tokens: torch.Tensor | np.ndarray) -> None:
        """Fix the standardisation from stored latents: the tokens' mean per value, and one spread.

        The spread is the standard deviation of all centred values together, so that a value that barely varies
        on these observations is not blown up where it varies more. With a partially fine-tuned backbone the
        latents are its frozen trunk's outputs and the statistics are those of its top's tokens on them, run in
        eval mode (as the critic runs when it decides), before the top has trained.

        :param tokens: latents of observations the model will see (the replay buffer's, at least two): frozen tokens
            ``(N, T, D)``, or with ``backbone`` the trunk's outputs.
        """
        if not self.standardize_tokens:
            raise ValueError("fit_token_statistics needs standardize_tokens=True")
        latents = torch.as_tensor(np.asarray(tokens, dtype=np.float32) if isinstance(tokens, np.ndarray) else tokens)
        latents = latents.to(self.token_mean.device, torch.float32)
        if tuple(latents.shape[1:]) != self._latent_shape or len(latents) < 2:
            raise ValueError(
                f"token statistics are fitted on at least two latents of shape {self._latent_shape}, "
                f"got a batch of shape {tuple(latents.shape)}"
            )
        if not torch.isfinite(latents).all():
            raise ValueError("token statistics cannot be fitted on non-finite latents")
        tokens = latents if self.backbone is None else self._top_tokens(latents)
        mean = tokens.mean(0)
        self.token_mean.copy_(mean)
        self.token_scale.copy_((tokens - mean).std().clamp_min(1e-6))
        self.token_statistics_fitted.fill_(True)

    def _top_tokens(self, trunk_outputs: torch.Tensor, chunk: int = 256) -> torch.Tensor:
        """The partially fine-tuned backbone's top on stored trunk outputs, in eval mode and without gradients."""
        assert self.backbone is not None
        with self.backbone.evaluating(), torch.no_grad():
            return torch.cat(
                [self.backbone.forward_top(part, self.trainable_blocks).float() for part in trunk_outputs.split(chunk)]
            )

    def train(self, mode: bool = True) -> LatentExtractor:
        """Set training mode; the frozen trunk of a partially fine-tuned backbone stays in eval mode.

        :param mode: training (``True``) or evaluation mode.
        """
        super().train(mode)
        if self.backbone is not None:
            self.backbone.trunk_eval(self.trainable_blocks)
        return self

    def forward(self, observations: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        return self.head(self.tokens(observations), observations)

    def tokens(self, observations: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        """The backbone's tokens: the cached latents, or the trained top of a partially fine-tuned backbone on them."""
        tokens = observations[self.image_key] if isinstance(observations, dict) else observations
        if self.backbone is not None:
            tokens = self.backbone.forward_top(tokens.float(), self.trainable_blocks)
        if self.standardize_tokens:
            tokens = (tokens.float() - self.token_mean) / self.token_scale
        return tokens

    def shares_tokens_with(self, other: BaseFeaturesExtractor) -> bool:
        """Whether ``other`` computes the same :meth:`tokens`, so one pass serves both (see :class:`BackboneExtractor`)."""
        return (
            isinstance(other, LatentExtractor)
            and other.backbone is self.backbone
            and other.trainable_blocks == self.trainable_blocks
        )

    def head(self, tokens: torch.Tensor, observations: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        """This extractor's own part: pooling, and the proprioception encoder and its fusion."""
        proprio = None
        if self.proprio_encoder is not None:
            assert isinstance(observations, dict)  # the space had a proprio key
            proprio = self.proprio_encoder(observations[self.proprio_key].float())
        return _pool_and_fuse(tokens.float(), proprio, self.pool, self.proprio_fusion)


def _check_head_options(pool: str, proprio_fusion: str) -> None:
    if pool not in POOLS:
        raise ValueError(f"pool must be one of {POOLS}, got {pool!r}")
    if proprio_fusion not in FUSIONS:
        raise ValueError(f"proprio_fusion must be one of {FUSIONS}, got {proprio_fusion!r}")


def _features_dim(
    n_tokens: int, embed_dim: int, proprio_space: spaces.Box | None, proprio_dim: int, pool: str, fusion: str
) -> int:
    width = embed_dim + (proprio_dim if proprio_space is not None and fusion == "tokens" else 0)
    features = width * (n_tokens if pool == "flatten" else 1)
    if proprio_space is not None and fusion == "concat":
        features += proprio_dim
    return features


def _proprio_encoder(proprio_space: spaces.Box | None, hidden: int, dim: int) -> nn.Module | None:
    if proprio_space is None:
        return None
    return nn.Sequential(nn.Linear(proprio_space.shape[0], hidden), nn.ReLU(), nn.Linear(hidden, dim))


def _pool_and_fuse(tokens: torch.Tensor, proprio: torch.Tensor | None, pool: str, fusion: str) -> torch.Tensor:
    """Tokens ``(B, T, D)`` and a proprio embedding ``(B, P)`` to features, as DINO-WM lays them out for ``"tokens"``."""
    if proprio is not None and fusion == "tokens":
        tokens = torch.cat([tokens, proprio.unsqueeze(1).expand(-1, tokens.shape[1], -1)], dim=-1)
    features = tokens.flatten(1) if pool == "flatten" else tokens.mean(dim=1)
    if proprio is not None and fusion == "concat":
        features = torch.cat([features, proprio], dim=1)
    return features


def _backbone_params(module: nn.Module) -> set[int]:
    return {id(p) for sub in module.modules() if isinstance(sub, Backbone) for p in sub.parameters()}


def backbone_param_groups(module: nn.Module, lr: float, backbone_lr: float) -> list[dict]:
    """Optimizer parameter groups with a separate learning rate for the backbone parameters.

    Shared parameters appear once; frozen ones are left out. Each group carries ``lr_scale`` (its learning rate
    over ``lr``): SB3's ``_update_learning_rate`` sets one rate on every group, so re-apply the ratio after it
    with :func:`set_group_learning_rates`.

    :param module: the policy (or any module) containing backbones.
    :param lr: learning rate of everything else.
    :param backbone_lr: learning rate of the backbones.
    :return: ``[{"params": other, "lr": lr, ...}, {"params": backbone, "lr": backbone_lr, ...}]`` (empty groups
        omitted).
    """
    in_backbone, seen = _backbone_params(module), set()
    heads: list[nn.Parameter] = []
    backbone: list[nn.Parameter] = []
    for param in module.parameters():
        if param.requires_grad and id(param) not in seen:
            seen.add(id(param))
            (backbone if id(param) in in_backbone else heads).append(param)
    groups = [
        {"params": heads, "lr": lr, "lr_scale": 1.0, "name": "heads"},
        {"params": backbone, "lr": backbone_lr, "lr_scale": backbone_lr / lr, "name": "backbone"},
    ]
    return [group for group in groups if group["params"]]


def set_group_learning_rates(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Set each group's learning rate to ``lr * group["lr_scale"]`` (1 where a group has no scale).

    :param optimizer: the optimizer built from :func:`backbone_param_groups`.
    :param lr: the current base learning rate (SB3's schedule value).
    """
    for group in optimizer.param_groups:
        group["lr"] = lr * group.get("lr_scale", 1.0)
