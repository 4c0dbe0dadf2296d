"""Weights of the registry backbones: sources, cache, checksums, reading and strict loading of checkpoints.

``pretrained=True`` fetches the default source of a backbone into the cache folder (``$SB3_HJSAFE_CACHE``,
default ``~/.cache/sb3_hjsafe``). Offline (``HF_HUB_OFFLINE=1``) nothing is downloaded: a checkpoint missing from
the cache raises one :class:`WeightsUnavailableError` that says where to put the file or how to pass it
(``weights="path/to/file"``). Checkpoints are read with ``torch.load(weights_only=True)`` or safetensors, their
layout (torch.hub DINOv2, MAE, R3M, efficientnet-pytorch, ...) is detected from their keys, converted by the
backbone, and loaded strictly.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import logging
import os
import pickle
import socket
import tempfile
import urllib.parse
import urllib.request
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar, cast

import torch

from sb3_hjsafe.backbones.registry import BackboneCfg, WeightSource
from sb3_hjsafe.common.utils import sha256_file

if TYPE_CHECKING:
    from sb3_hjsafe.backbones.base import Backbone

BackboneT = TypeVar("BackboneT", bound="Backbone")

logger = logging.getLogger(__name__)

#: seconds a download waits for the server before giving up (per connection attempt and per read)
DOWNLOAD_TIMEOUT_S = float(os.environ.get("SB3_HJSAFE_DOWNLOAD_TIMEOUT", "15"))


class WeightsUnavailableError(FileNotFoundError):
    """A checkpoint is neither cached, nor installed, nor downloadable right now."""


def cache_dir() -> Path:
    """Folder where downloaded checkpoints are kept: ``$SB3_HJSAFE_CACHE`` or ``~/.cache/sb3_hjsafe``."""
    return Path(os.environ.get("SB3_HJSAFE_CACHE", "~/.cache/sb3_hjsafe")).expanduser()


def offline() -> bool:
    """Whether downloads are switched off (``HF_HUB_OFFLINE`` set to 1/true/yes/on)."""
    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in {"1", "true", "yes", "on"}


def state_sha256(state: Mapping[str, torch.Tensor]) -> str:
    """Hex SHA-256 of a state dict: its keys, dtypes, shapes and bytes (independent of device and key order).

    Identifies the weights a model was built with, so that a saved model can refuse another backbone's.

    :param state: a state dict (``module.state_dict()``).
    """
    digest = hashlib.sha256()
    for key in sorted(state):
        tensor = state[key].detach().cpu().contiguous()
        digest.update(f"{key}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def _cache_path(source: WeightSource, cfg: BackboneCfg) -> Path:
    name = source.filename or (source.url.rstrip("/").rsplit("/", 1)[-1] if source.url else f"{source.name}.pth")
    return cache_dir() / cfg.family / name


def _package_path(source: WeightSource) -> Path | None:
    top, _, rest = (source.package_file or "").partition("/")
    spec = importlib.util.find_spec(top) if top else None
    if spec is None or not spec.submodule_search_locations:
        return None
    path = Path(next(iter(spec.submodule_search_locations))) / rest
    return path if path.is_file() else None


def _unreachable(url: str, timeout: float = 5.0) -> str | None:
    """Why the host of ``url`` cannot be reached (``None`` when a TCP connection opens within ``timeout``)."""
    parts = urllib.parse.urlsplit(url)
    try:
        socket.create_connection((parts.hostname, parts.port or 443), timeout=timeout).close()
    except OSError as error:
        return f"{parts.hostname} unreachable: {error}"
    return None


def _download(url: str, dest: Path, sha256: str | None) -> Path:
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=dest.name + ".", suffix=".part")
    digest = hashlib.sha256()
    try:
        with os.fdopen(fd, "wb") as out, urllib.request.urlopen(url, timeout=DOWNLOAD_TIMEOUT_S) as response:
            for chunk in iter(lambda: response.read(1 << 20), b""):
                digest.update(chunk)
                out.write(chunk)
        if sha256 and not digest.hexdigest().startswith(sha256.lower()):
            raise ValueError(f"checksum mismatch for {url}: sha256 {digest.hexdigest()}, expected {sha256}")
        os.replace(tmp, dest)  # only a complete, verified file ever has the cache name
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return dest


def _from_hub(source: WeightSource, tried: list[str]) -> Path | None:
    from huggingface_hub import constants, hf_hub_download

    # Probe the hub first: when it is unreachable, huggingface_hub retries for about 20 seconds before failing.
    why = "HF_HUB_OFFLINE is set" if offline() else _unreachable(constants.ENDPOINT)
    # fetch only calls this when both hf_hub_id and hf_filename are set
    repo_id, filename = cast(str, source.hf_hub_id), cast(str, source.hf_filename)
    try:
        return Path(
            hf_hub_download(
                repo_id,
                filename,
                cache_dir=cache_dir() / "hf",
                local_files_only=why is not None,
                etag_timeout=DOWNLOAD_TIMEOUT_S,
            )
        )
    except Exception as error:  # the hub raises many types (not cached, missing repo, HTTP errors)
        tried.append(f"Hugging Face hub {source.hf_hub_id}/{source.hf_filename} ({why or error}; not in its cache)")
        return None


def fetch(source: WeightSource, cfg: BackboneCfg) -> Path:
    """Local path of a weight source's checkpoint, downloading it into the cache if needed.

    Tries, in order: the installed package file, the cache, the Hugging Face hub, the URL. Offline
    (``HF_HUB_OFFLINE=1``) nothing is downloaded. Every failure is reported in one error.

    :param source: the weight source.
    :param cfg: the backbone it is for (names the cache sub-folder and the error messages).
    :return: path of the checkpoint file.
    """
    tried: list[str] = []
    if source.package_file:
        path = _package_path(source)
        if path is not None:
            if source.sha256 and not sha256_file(path).startswith(source.sha256.lower()):
                raise ValueError(f"{path} does not have the sha256 {source.sha256} of {source.package}: reinstall it")
            return path
        tried.append(f"package file {source.package_file} (not installed: pip install {source.package})")
    dest = _cache_path(source, cfg)
    if source.url:
        if dest.is_file():
            return dest
        tried.append(f"cache file {dest}")
    if source.hf_hub_id and source.hf_filename:
        path = _from_hub(source, tried)
        if path is not None:
            return path
    if source.url and offline():
        tried.append(f"download {source.url} (skipped: HF_HUB_OFFLINE is set)")
    elif source.url:
        try:
            logger.info("downloading %s to %s", source.url, dest)
            return _download(source.url, dest, source.sha256)
        except OSError as error:
            tried.append(f"download {source.url} ({error})")
    where = f", or put the file at {dest}" if source.url else ""
    raise WeightsUnavailableError(
        f"no checkpoint for {cfg.name} ({cfg.size}) weights {source.name!r}. Tried: {'; '.join(tried)}. "
        f"Provide it with weights='path/to/checkpoint' (.pth/.pt/.safetensors/.onnx){where}."
    )


#: readers for checkpoint files other than torch/safetensors, keyed by file suffix (".onnx")
READERS: dict[str, Callable[[Path], dict[str, torch.Tensor]]] = {}


def register_reader(suffix: str, reader: Callable[[Path], dict[str, torch.Tensor]]) -> None:
    """Teach :func:`read_checkpoint` a file type.

    :param suffix: file suffix, with the dot (``".onnx"``).
    :param reader: function from a path to a state dict.
    """
    READERS[suffix.lower()] = reader


#: keys under which checkpoints keep their state dict (MAE/VC-1: "model", R3M: "r3m")
CONTAINER_KEYS = ("model", "state_dict", "r3m")


def _unwrap(checkpoint: object, where: object) -> dict[str, torch.Tensor]:
    if isinstance(checkpoint, Mapping) and checkpoint and all(isinstance(v, torch.Tensor) for v in checkpoint.values()):
        return dict(checkpoint)
    if isinstance(checkpoint, Mapping):
        for key in CONTAINER_KEYS:
            if isinstance(checkpoint.get(key), Mapping):
                return _unwrap(checkpoint[key], where)
        keys = list(checkpoint)[:10]
        raise ValueError(f"{where} holds no state dict: top-level keys {keys}, expected tensors or one of {CONTAINER_KEYS}")
    raise ValueError(f"{where} holds a {type(checkpoint).__name__}, not a state dict")


def read_checkpoint(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read the state dict stored in a checkpoint file.

    ``.safetensors`` files are read with safetensors, registered suffixes (``.onnx``) with their reader, anything
    else with ``torch.load(weights_only=True)``; a state dict nested under ``"model"``, ``"state_dict"`` or
    ``"r3m"`` is unwrapped.

    :param path: the checkpoint file.
    :return: the state dict, on the CPU.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file {path} does not exist")
    suffix = path.suffix.lower()
    if suffix in READERS:
        return READERS[suffix](path)
    if suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            return load_file(path)
        except Exception as error:  # safetensors raises its own error type for bad headers and short files
            raise ValueError(f"{path} is not a readable safetensors file (corrupt or truncated?): {error}") from error
    try:
        # MAE-style checkpoints (VC-1) also pickle their argparse arguments: a plain namespace, safe to rebuild.
        with torch.serialization.safe_globals([argparse.Namespace]):
            checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        raise ValueError(
            f"{path} holds Python objects that torch.load(weights_only=True) refuses to unpickle ({error}); "
            "re-save only its state dict (torch.save(model.state_dict(), path))"
        ) from error
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError) as error:
        raise ValueError(f"{path} is not a readable torch checkpoint (corrupt or truncated?): {error}") from error
    return _unwrap(checkpoint, path)


def _has_any(state: Mapping[str, object], *keys: str) -> bool:
    return any(key in state for key in keys)


#: checkpoint layouts, checked in order: name -> (description, test on the state dict)
LAYOUTS: dict[str, tuple[str, Callable[[Mapping[str, object]], bool]]] = {
    "r3m": ("R3M (module.convnet.* ResNet keys)", lambda s: any(k.startswith("module.convnet.") for k in s)),
    "hf-dinov2": ("Hugging Face transformers Dinov2Model", lambda s: "embeddings.patch_embeddings.projection.weight" in s),
    "dinov2-hub": (
        "DINOv2 torch.hub (facebookresearch/dinov2)",
        lambda s: "mask_token" in s and _has_any(s, "blocks.0.ls1.gamma", "blocks.0.0.ls1.gamma"),
    ),
    "timm-dinov2": ("timm ViT with layer scale (vit_*_patch14_dinov2)", lambda s: "blocks.0.ls1.gamma" in s),
    "timm-vit": ("ViT with timm key names (MAE, VC-1, timm)", lambda s: "blocks.0.attn.qkv.weight" in s),
    "torchvision-resnet": ("torchvision/timm ResNet", lambda s: "conv1.weight" in s and "layer1.0.conv1.weight" in s),
    "efficientnet-pytorch": ("efficientnet-pytorch EfficientNet", lambda s: "_conv_stem.weight" in s),
    "timm-efficientnet": ("timm EfficientNet", lambda s: "conv_stem.weight" in s and "blocks.0.0.conv_dw.weight" in s),
}


def detect_layout(state: Mapping[str, object]) -> str | None:
    """Name of the layout (a key of :data:`LAYOUTS`) of a state dict, or ``None`` if none matches.

    :param state: the state dict.
    """
    return next((name for name, (_, test) in LAYOUTS.items() if test(state)), None)


def _few(items: list[str], n: int = 8) -> str:
    return "[" + ", ".join(items[:n]) + (f", ... ({len(items) - n} more)" if len(items) > n else "") + "]"


def load_state_strict(net: torch.nn.Module, state: Mapping[str, torch.Tensor], what: str) -> None:
    """``net.load_state_dict(state, strict=True)`` with an error that names every mismatch.

    :param net: the module to load into.
    :param state: the state dict, in ``net``'s key names.
    :param what: what ``net`` is, for the error message.
    """
    own = net.state_dict()
    state = dict(state)
    for key in own:
        # Checkpoints saved before BatchNorm counted its batches lack the counter; it does not affect outputs.
        if key.endswith("num_batches_tracked") and key not in state:
            state[key] = own[key]
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [
        f"{k}: {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in own if k in state and state[k].shape != own[k].shape
    ]
    if missing or unexpected or shapes:
        raise ValueError(
            f"checkpoint does not match {what}: missing keys {_few(missing)}; unexpected keys {_few(unexpected)}; "
            f"shape mismatches (checkpoint vs model) {_few(shapes)}"
        )
    net.load_state_dict(state, strict=True)


def resolve_weights(cfg: BackboneCfg, *, pretrained: bool, weights: object) -> Path | Mapping | None:
    """What a builder must load: a checkpoint path, a state dict, or nothing (random initialisation).

    Called before the network is built, so a missing checkpoint fails fast.

    :param cfg: the backbone configuration.
    :param pretrained: load the default source (``cfg.sources[0]``) when ``weights`` is ``None``.
    :param weights: a source name, a path, a state dict, or ``None``.
    """
    if weights is None and not pretrained:
        return None
    if weights is None:
        if not cfg.sources:
            raise ValueError(f"{cfg.name} ({cfg.size}) has no pretrained weights: use pretrained=False or weights='path'")
        return fetch(cfg.sources[0], cfg)
    if isinstance(weights, Mapping):
        return weights
    if isinstance(weights, str) and weights in {src.name for src in cfg.sources}:
        return fetch(cfg.source(weights), cfg)
    if isinstance(weights, str | os.PathLike):
        path = Path(weights).expanduser()
        if path.is_file():
            return path
        names = [src.name for src in cfg.sources]
        raise ValueError(f"weights={weights!r} is neither a weight source of {cfg.name} ({names}) nor an existing file")
    raise TypeError(f"weights must be a source name, a path or a state dict, got {type(weights).__name__}")


def load_weights(module: Backbone, weights: Path | Mapping) -> None:
    """Load a checkpoint into a backbone: detect its layout, refuse other architectures, convert, load strictly.

    :param module: the backbone.
    :param weights: a checkpoint path or a state dict.
    """
    cfg = module.cfg
    state = _unwrap(weights, "the state dict") if isinstance(weights, Mapping) else read_checkpoint(weights)
    layout = detect_layout(state)
    if layout is not None and layout not in module.accepted_layouts:
        accepted = ", ".join(f"{name} ({LAYOUTS[name][0]})" for name in module.accepted_layouts) or "its own state dicts"
        raise ValueError(
            f"{weights if isinstance(weights, Path) else 'the state dict'} is a {LAYOUTS[layout][0]} checkpoint "
            f"(layout {layout!r}), which {cfg.name} ({cfg.size}) does not load; it loads: {accepted}"
        )
    converted = module.convert_checkpoint(state, layout or "native")
    load_state_strict(module.net, converted, f"{cfg.name} size {cfg.size!r} ({cfg.arch})")


def build_backbone(factory: Callable[[], BackboneT], cfg: BackboneCfg, *, pretrained: bool, weights: object) -> BackboneT:
    """Resolve the weights (failing fast), build the module, load the weights.

    :param factory: builds the randomly initialised module.
    :param cfg: its configuration.
    :param pretrained: load the default source when ``weights`` is ``None``.
    :param weights: a source name, a path, a state dict, or ``None``.
    """
    target = resolve_weights(cfg, pretrained=pretrained, weights=weights)
    module = factory()
    if target is not None:
        load_weights(module, target)
    return module
