"""WM-R: the ResNet encoder the paper trains jointly with a DINO-WM world model (randomly initialised, end to end).

``make_backbone("wmr")`` builds the untrained encoder (what :func:`~sb3_hjsafe.world_model.train_world_model`
trains with ``backbone: wmr``, and what a saved HJ model rebuilds before loading its own copy of the weights).
``make_backbone("wmr", weights="runs/wm")`` loads the encoder of a trained world model: its folder, or the
encoder file it holds (``encoder.safetensors``, also written by
:meth:`~sb3_hjsafe.world_model.LatentWorldModel.export_encoder`). That file records the size and image size the
encoder was trained at and the checksum of its weights, so a mismatched request or a corrupt file is refused.

The network is a small ResNet (torchvision ``BasicBlock`` stages) sized for 64 px images on a CPU, with
GroupNorm instead of BatchNorm, so that its tokens do not depend on the batch or on train/eval mode: the world
model is trained on the same tokens a frozen encoder later gives. Its final feature map is flattened and
projected to one embedding (``(B, 1, D)``), which keeps where things are in the image (pooling would lose it).
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torchvision.models.resnet import BasicBlock

from sb3_hjsafe.backbones.base import Backbone
from sb3_hjsafe.backbones.registry import BackboneCfg, get_backbone_cfg, register_backbone
from sb3_hjsafe.backbones.weights import build_backbone, state_sha256
from sb3_hjsafe.common.utils import read_safetensors

#: name of the encoder file inside a saved world model
ENCODER_FILE = "encoder.safetensors"
#: ``format`` entry of an encoder file's metadata
ENCODER_FORMAT = "sb3_hjsafe.encoder"


def _group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(math.gcd(8, channels), channels)


class SmallResNet(nn.Module):
    """A stride-2 3x3 stem, then one stage of ``BasicBlock`` per width (stride 2 from the second), then a projection.

    :param image_size: side of the square input.
    :param channels: width of each stage.
    :param blocks: residual blocks per stage.
    :param embed_dim: size of the output embedding.
    """

    def __init__(self, image_size: int, channels: Sequence[int], blocks: int, embed_dim: int) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, channels[0], 3, stride=2, padding=1, bias=False), _group_norm(channels[0]), nn.ReLU(inplace=True)
        )
        side, in_channels, stages = (image_size + 1) // 2, channels[0], []
        for index, width in enumerate(channels):
            stride = 1 if index == 0 else 2
            layers = []
            for block in range(blocks):
                downsample = None
                if block == 0 and (stride != 1 or in_channels != width):
                    downsample = nn.Sequential(nn.Conv2d(in_channels, width, 1, stride=stride, bias=False), _group_norm(width))
                layers.append(BasicBlock(in_channels, width, stride if block == 0 else 1, downsample, norm_layer=_group_norm))
                in_channels = width
            stages.append(nn.Sequential(*layers))
            side = (side + 1) // 2 if stride == 2 else side
        self.stages = nn.Sequential(*stages)
        self.proj = nn.Sequential(nn.Flatten(), nn.Linear(in_channels * side * side, embed_dim), nn.LayerNorm(embed_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.stages(self.stem(x)))


class WMRBackbone(Backbone):
    """The WM-R encoder as a registry backbone: one embedding token ``(B, 1, D)``.

    :param cfg: configuration (``wmr`` at one size).
    :param image_size: side of the square image the network runs on (the projection layer depends on it).
    :param resize: resize inputs of another size (otherwise they raise).
    """

    net: SmallResNet

    def __init__(self, cfg: BackboneCfg, *, image_size: int | None = None, resize: bool = True) -> None:
        super().__init__(cfg, image_size=image_size, resize=resize)
        kwargs = cfg.arch_kwargs
        self.net = SmallResNet(self.image_size, kwargs["channels"], kwargs["blocks"], int(cfg.embed_dim or 0))

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.stem(x)

    def blocks(self) -> Sequence[nn.Module]:
        return list(self.net.stages)

    def finish(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.net.proj(hidden).unsqueeze(1)

    def finish_modules(self) -> list[nn.Module]:
        return [self.net.proj]

    def convert_checkpoint(self, state: Mapping[str, torch.Tensor], layout: str) -> dict[str, torch.Tensor]:
        # Encoder files hold the whole backbone's state dict ("net.*"); plain state dicts of the network also load.
        return {key.removeprefix("net."): value for key, value in state.items()}


def write_encoder_file(backbone: Backbone, path: str | os.PathLike, spec: Mapping[str, Any]) -> Path:
    """Save a backbone's weights as a safetensors file with what identifies them in its metadata.

    :param backbone: the encoder.
    :param path: the file to write (atomically).
    :param spec: its backbone spec (:class:`~sb3_hjsafe.backbones.spec.BackboneSpec`), stored beside.
    :return: the path.
    """
    from safetensors.torch import save_file

    from sb3_hjsafe.common.utils import atomic_path

    # safetensors refuses tensors that share memory: write independent copies.
    state = {key: value.detach().cpu().contiguous().clone() for key, value in backbone.state_dict().items()}
    metadata = {
        "format": ENCODER_FORMAT,
        "backbone": backbone.cfg.name,
        "size": backbone.cfg.size,
        "image_size": str(backbone.image_size),
        "sha256": state_sha256(state),
        "spec": json.dumps(dict(spec), default=str),
    }
    with atomic_path(Path(path)) as tmp:
        save_file(state, str(tmp), metadata=metadata)
    return Path(path)


def read_encoder_file(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Read an encoder file: its state dict and metadata. A world-model folder stands for the encoder file in it.

    :param path: the file, or a saved world model's folder.
    :return: ``(state dict, metadata)``.
    """
    path = Path(path).expanduser()
    if path.is_dir():
        if not (path / ENCODER_FILE).is_file():
            raise FileNotFoundError(f"{path} is a folder without {ENCODER_FILE}: it is not a saved world model")
        path = path / ENCODER_FILE
    if not path.is_file():
        raise FileNotFoundError(f"encoder file {path} does not exist (expected a world-model folder or its {ENCODER_FILE})")
    state, metadata = read_safetensors(path)
    if metadata.get("format") != ENCODER_FORMAT:
        raise ValueError(f"{path} is not an encoder file written by sb3_hjsafe (metadata format {metadata.get('format')!r})")
    return state, metadata


def _trained_state(cfg: BackboneCfg, weights: object, image_size: int | None) -> tuple[object, int | None, str | None]:
    """The state dict, image size and checksum that ``weights`` (folder, encoder file or state dict) give WM-R."""
    if isinstance(weights, Mapping):
        return weights, image_size, None
    if not isinstance(weights, str | os.PathLike):
        raise TypeError(
            f"weights of wmr must be a trained world-model folder, its {ENCODER_FILE}, or a state dict; "
            f"got {type(weights).__name__}"
        )
    state, metadata = read_encoder_file(weights)
    if metadata["backbone"] != "wmr":
        raise ValueError(
            f"{weights} holds the encoder of a world model trained on the frozen backbone {metadata['backbone']!r}, "
            f"not WM-R: use make_backbone({metadata['backbone']!r}, ...) with that backbone's own weights"
        )
    if metadata["size"] != cfg.size:
        raise ValueError(
            f"{weights} holds a WM-R of size {metadata['size']!r}; pass size={metadata['size']!r} (got {cfg.size!r})"
        )
    trained = int(metadata["image_size"])
    if image_size is not None and image_size != trained:
        raise ValueError(
            f"{weights} holds a WM-R trained at {trained} px, whose projection layer fixes that size: pass "
            f"image_size={trained} (or leave it out); inputs of other sizes are resized to it"
        )
    return state, trained, metadata["sha256"]


def wmr(
    *,
    pretrained: bool = False,
    weights: object = None,
    size: str | None = None,
    image_size: int | None = None,
    resize: bool = True,
) -> WMRBackbone:
    """WM-R encoder, one embedding token ``(B, 1, D)``: untrained, or trained with a world model.

    :param pretrained: must be ``False``: WM-R has no published weights; a trained one comes from ``weights``.
    :param weights: a trained world model's folder, its ``encoder.safetensors``, or a state dict.
    :param size: ``"S"`` (default: stages of 32-64-128-256 channels, 256-d) or ``"tiny"`` (8-16 channels, 16-d).
    :param image_size: side of the square input (default: the trained encoder's, else 64).
    :param resize: resize inputs of another size (otherwise they raise).
    """
    cfg = get_backbone_cfg("wmr", size)
    if pretrained and weights is None:
        raise ValueError(
            "wmr has no published weights: it is trained with a world model (sb3-hjsafe train-wm with backbone: wmr). "
            "Pass weights='<world-model folder>' (or its encoder.safetensors), or pretrained=False for an untrained one"
        )
    sha256 = None
    if weights is not None:
        weights, image_size, sha256 = _trained_state(cfg, weights, image_size)
    factory = functools.partial(WMRBackbone, cfg, image_size=image_size, resize=resize)
    module = build_backbone(factory, cfg, pretrained=False, weights=weights)
    if sha256 is not None and state_sha256(module.state_dict()) != sha256:
        raise ValueError("the WM-R weights do not match the checksum saved with them: the encoder file is corrupt or modified")
    return module


_COMMON: dict[str, Any] = dict(
    name="wmr",
    family="wmr",
    builder=wmr,
    arch="SmallResNet (torchvision BasicBlock, GroupNorm)",
    token_layout="cls",
    input_size=64,
    value_range="-1-1",
    mean=None,
    std=None,
    min_image_size=16,
    licence="MIT",
)
register_backbone(
    BackboneCfg(
        size="S",
        embed_dim=256,
        default=True,
        arch_kwargs={"channels": (32, 64, 128, 256), "blocks": 1},
        notes="random-init ResNet trained end to end with a world model (the paper's WM-R); 4 stages, 256-d",
        **_COMMON,
    ),
    BackboneCfg(
        size="tiny",
        embed_dim=16,
        arch_kwargs={"channels": (8, 16), "blocks": 1},
        notes="two-stage WM-R (8-16 channels, 16-d), for tests",
        **_COMMON,
    ),
)
