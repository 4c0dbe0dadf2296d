"""What identifies a backbone: one value class, saved with every artefact that holds or reads one.

A :class:`BackboneSpec` holds enough to rebuild the module without fetching weights (registry name, size, image
size, builder options) and to tell whether two encoders produce the same latents (embedding size, token count,
the SHA-256 of the weights). HJ models, world models and failure classifiers save it and compare it with
:meth:`BackboneSpec.differences`; loaders rebuild with :meth:`BackboneSpec.build` and check the restored weights
with :meth:`BackboneSpec.verify`.

It reads like the mapping it is saved as (``spec["sha256"]``, ``dict(spec)``), so that JSON files and saved
models hold plain values.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from typing import Any

from torch import nn

from sb3_hjsafe.backbones.base import Backbone
from sb3_hjsafe.backbones.registry import make_backbone
from sb3_hjsafe.backbones.weights import state_sha256

#: what makes two specs the same encoder, before comparing weights
IDENTITY_FIELDS = ("name", "size", "image_size", "embed_dim", "n_tokens")
#: what :attr:`BackboneSpec.weights` says of a module built without pretrained weights
RANDOM_WEIGHTS = "random initialisation"
#: ``make_backbone`` arguments that choose weights: a rebuilt module takes its weights from the saved file instead
WEIGHT_ARGS = ("pretrained", "weights")


@dataclasses.dataclass(frozen=True)
class BackboneSpec(Mapping):
    """The identity of a registry backbone (frozen; read it as a mapping of its fields).

    >>> from sb3_hjsafe.backbones import make_backbone
    >>> module = make_backbone("scratch_cnn", size="tiny", image_size=32)
    >>> spec = BackboneSpec.of(module, {"size": "tiny", "image_size": 32}, finetune=False)
    >>> spec.describe()
    "frozen scratch_cnn (size 'tiny', 32 px, weights: random initialisation)"
    >>> spec.differences(spec.replace(image_size=64), weights=True)
    ['image_size: 32 vs 64']

    :param name: registry name.
    :param size: size tag.
    :param arch: the architecture the registry names for that size.
    :param image_size: side of the square image the network runs on.
    :param embed_dim: token size ``D``.
    :param n_tokens: tokens per image ``T``.
    :param builder_kwargs: the other ``make_backbone`` options it was built with.
    :param weights: where its weights came from, in words.
    :param finetune: whether it trains with the model that holds it.
    :param sha256: checksum of its weights (:func:`~sb3_hjsafe.backbones.weights.state_sha256`).
    :param latent_dtype: dtype its cached latents are stored in (frozen HJ backbones; ``None`` elsewhere).
    :param float16_error: the float16 rounding error measured when ``latent_dtype`` was chosen.
    :param finetune_blocks: partial fine-tuning: the number of last blocks that train (``None``: all or none).
    :param adapter_rank: the rank of the low-rank adapters that train in those blocks instead of their own weights
        (:meth:`~sb3_hjsafe.backbones.base.Backbone.freeze_trunk`; ``None``: no adapters).
    """

    name: str
    size: str
    arch: str
    image_size: int
    embed_dim: int
    n_tokens: int
    builder_kwargs: dict[str, Any]
    weights: str
    finetune: bool
    sha256: str
    latent_dtype: str | None = None
    float16_error: dict[str, float] | None = None
    finetune_blocks: int | None = None
    adapter_rank: int | None = None

    # ------------------------------------------------------------------ building
    @classmethod
    def of(
        cls, module: nn.Module, kwargs: Mapping[str, Any] | None = None, finetune: bool = False, weights: str | None = None
    ) -> BackboneSpec:
        """The spec of a module built by ``make_backbone(module.cfg.name, **kwargs)``.

        :param module: the backbone.
        :param kwargs: the ``make_backbone`` arguments it was built with (other than the name).
        :param finetune: whether it is fine-tuned.
        :param weights: description of its weights (default: from ``kwargs``).
        """
        if not isinstance(module, Backbone):
            raise TypeError(f"a backbone spec describes a sb3_hjsafe.backbones.Backbone, got {type(module).__name__}")
        if module.embed_dim is None:
            raise ValueError(f"backbone {module.cfg.name} does not know its embedding size (embed_dim=None)")
        kwargs = dict(kwargs or {})
        cfg = module.cfg
        return cls(
            name=cfg.name,
            size=cfg.size,
            arch=cfg.arch,
            image_size=module.image_size,
            embed_dim=module.embed_dim,
            n_tokens=module.n_tokens(),
            builder_kwargs={k: v for k, v in kwargs.items() if k not in (*WEIGHT_ARGS, "size", "image_size")},
            weights=weights or _describe_weights(module, kwargs),
            finetune=bool(finetune),
            sha256=state_sha256(module.state_dict()),
        )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> BackboneSpec:
        """A spec from the mapping it was saved as (:meth:`to_dict`, a JSON file, a saved model's data).

        :param data: the saved fields.
        """
        if isinstance(data, BackboneSpec):
            return data
        if not isinstance(data, Mapping):
            raise TypeError(f"a backbone spec is a mapping of its fields, got {type(data).__name__}")
        names = [field.name for field in dataclasses.fields(cls)]
        required = [field.name for field in dataclasses.fields(cls) if field.default is dataclasses.MISSING]
        missing = [key for key in required if key not in data]
        if missing:
            raise ValueError(f"a backbone spec needs the fields {missing} (it has {sorted(data)})")
        return cls(**{key: data[key] for key in names if key in data})

    def to_dict(self) -> dict[str, Any]:
        """The plain mapping saved in JSON files and models."""
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> BackboneSpec:
        """A copy with some fields changed (``with_weights_of`` for the checksum)."""
        return dataclasses.replace(self, **changes)

    def with_weights_of(self, module: nn.Module) -> BackboneSpec:
        """This spec with the checksum of ``module``'s current weights (fine-tuning changes them).

        :param module: the backbone it describes.
        """
        return self.replace(sha256=state_sha256(module.state_dict()))

    def build(self) -> Backbone:
        """A module of this architecture with random or default weights: the caller loads the saved ones."""
        module = make_backbone(self.name, size=self.size, image_size=self.image_size, **self.builder_kwargs)
        if not isinstance(module, Backbone):  # every registry builder returns one; a custom registration may not
            raise TypeError(f"backbone {self.name!r} built a {type(module).__name__}, not a sb3_hjsafe.backbones.Backbone")
        return module

    # ------------------------------------------------------------------ comparing
    def describe(self) -> str:
        """One line for error messages: mode, name, size, image size and weights."""
        mode = "fine-tuned" if self.finetune else "frozen"
        if self.finetune_blocks is not None:
            mode = f"partially fine-tuned (last {self.finetune_blocks} blocks)"
        if self.adapter_rank is not None:
            mode = f"partially fine-tuned (rank-{self.adapter_rank} adapters in the last {self.finetune_blocks} blocks)"
        return f"{mode} {self.name} (size {self.size!r}, {self.image_size} px, weights: {self.weights})"

    def differences(self, other: Mapping[str, Any], weights: bool, fields: tuple[str, ...] = IDENTITY_FIELDS) -> list[str]:
        """The fields in which ``other`` differs from this spec, as ``"field: ours vs theirs"``.

        :param other: another spec (or its saved mapping; fields it lacks count as different).
        :param weights: also compare the weights' checksums.
        :param fields: the fields to compare besides the checksum.
        """
        keys = (*fields, "sha256") if weights else fields
        return [f"{key}: {self[key]!r} vs {other.get(key)!r}" for key in keys if other.get(key) != self[key]]

    def verify(self, module: nn.Module, where: str) -> None:
        """Raise ``ValueError`` unless ``module``'s weights have this spec's checksum.

        :param module: the backbone whose saved weights were just loaded.
        :param where: the file or object the weights came from, for the message.
        """
        found = state_sha256(module.state_dict())
        if found != self.sha256:
            raise ValueError(
                f"the backbone weights in {where} do not match the checksum saved with them ({self.sha256[:12]}..., "
                f"found {found[:12]}...): the file is corrupt or was modified"
            )

    # ------------------------------------------------------------------ read as a mapping
    def __getitem__(self, key: str) -> Any:
        if key not in self._field_names():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._field_names())

    def __len__(self) -> int:
        return len(self._field_names())

    @classmethod
    def _field_names(cls) -> tuple[str, ...]:
        return tuple(field.name for field in dataclasses.fields(cls))


def _describe_weights(module: Backbone, kwargs: Mapping[str, Any]) -> str:
    weights, pretrained = kwargs.get("weights"), kwargs.get("pretrained", False)
    if isinstance(weights, Mapping):
        return "a state dict"
    if weights is not None:
        names = {source.name for source in module.cfg.sources}
        return f"source {weights!r}" if isinstance(weights, str) and weights in names else f"file {str(weights)!r}"
    if pretrained:
        return f"source {module.cfg.sources[0].name!r}"
    return RANDOM_WEIGHTS
