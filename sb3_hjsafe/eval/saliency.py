"""Occlusion saliency of a safety critic: where in the image the safety value ``V(s) = max_a Q(s, a)`` comes from.

A square patch of one grey level is slid over the observation image with a stride; each position is scored by how
much ``V`` changes when that region is hidden (the saliency figures of Tabbara et al., 2025). Positions start at
the top-left pixel and step by ``stride``; a patch never crosses the image border, so the image is tiled by
``(H - patch) // stride + 1`` rows and ``(W - patch) // stride + 1`` columns of positions, and when
``stride`` does not divide ``H - patch`` (or ``W - patch``) the last few rows (columns) of pixels are never hidden.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sb3_hjsafe.common.utils import atomic_path

#: the named grey levels of ``fill``; any int in ``[0, 255]`` is accepted as well
FILLS = {"black": 0, "white": 255}
#: the formats :func:`saliency_figure` writes, named by the path's suffix
FIGURE_FORMATS = ("png", "pdf", "svg")
#: diverging, white at 0: red where hiding a region raises ``V``, blue where it lowers it
_CMAP = "RdBu_r"


class SupportsValue(Protocol):
    """A safety model that gives ``V(s)`` for a batch of raw observations (an ``HJDQN`` or ``HJDDPG`` does)."""

    def value(self, observation: Any) -> np.ndarray:
        """``V(s)`` for a batch of raw observations (channel-last images), shape ``(B,)``."""
        ...


@dataclass(frozen=True, eq=False)
class SaliencyMap:
    """The change of the safety value when each patch position of one observation's image is hidden.

    :param delta: ``V(occluded) - V(original)``, shape ``(rows, cols)``; ``delta[i, j]`` hides the pixels
        ``[i * stride, i * stride + patch)`` x ``[j * stride, j * stride + patch)``. Negative: hiding the region
        lowers the safety value (the critic reads it as a sign of safety); positive: hiding it raises the value (the
        critic reads it as a sign of danger).
    :param value: ``V`` of the unoccluded observation.
    :param patch: the side of the square patch, in pixels.
    :param stride: the step between patch positions, in pixels.
    :param fill: the grey level the patch was filled with, ``0`` (black) to ``255`` (white).
    :param image_shape: the image's ``(H, W)``.
    """

    delta: np.ndarray
    value: float
    patch: int
    stride: int
    fill: int
    image_shape: tuple[int, int]

    def pixel_map(self) -> np.ndarray:
        """Per pixel, the mean ``delta`` of the patch positions that hide it, shape ``image_shape``.

        Pixels no position hides (the border rows and columns the last patch does not reach) are NaN: nothing was
        measured there, and a figure leaves them transparent.
        """
        total = np.zeros(self.image_shape, dtype=np.float64)
        count = np.zeros(self.image_shape, dtype=np.int64)
        for (i, j), delta in np.ndenumerate(self.delta):
            rows = slice(i * self.stride, i * self.stride + self.patch)
            cols = slice(j * self.stride, j * self.stride + self.patch)
            total[rows, cols] += delta
            count[rows, cols] += 1
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(count > 0, total / np.maximum(count, 1), np.nan)

    def upsampled(self, shape: tuple[int, int] | None = None) -> np.ndarray:
        """:meth:`pixel_map` resized to ``shape`` (nearest pixel), e.g. to draw it over an image shown larger.

        :param shape: the ``(height, width)`` wanted; ``None``: the image's own (the per-pixel map itself).
        """
        pixels = self.pixel_map()
        if shape is None:
            return pixels
        if (
            not isinstance(shape, Sequence)
            or len(shape) != 2
            or any(isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1 for n in shape)
        ):
            raise ValueError(f"shape must be two positive ints (height, width), got {shape!r}")
        if tuple(shape) == self.image_shape:
            return pixels
        # the centre of each output pixel, in input pixels: a plain nearest-neighbour resize, upward or downward
        rows = ((np.arange(shape[0]) + 0.5) * self.image_shape[0] / shape[0]).astype(np.int64)
        cols = ((np.arange(shape[1]) + 0.5) * self.image_shape[1] / shape[1]).astype(np.int64)
        return pixels[np.ix_(rows, cols)]


def _check_int(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an int >= {low}, got {type(value).__name__} {value!r}")
    if value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {name}={value!r}")
    return int(value)


def fill_level(fill: str | int) -> int:
    """The grey level of a ``fill`` argument: ``"black"`` (0), ``"white"`` (255) or an int in ``[0, 255]``.

    :param fill: the fill to resolve.
    """
    choices = f"valid fills: {sorted(FILLS)} or an int 0-255"
    if isinstance(fill, str):
        if fill not in FILLS:
            raise ValueError(f"unknown fill {fill!r}; {choices}")
        return FILLS[fill]
    if isinstance(fill, bool) or not isinstance(fill, int | np.integer):
        raise TypeError(f"fill must be a str or an int, got {type(fill).__name__} {fill!r}; {choices}")
    if not 0 <= fill <= 255:
        raise ValueError(f"fill={fill!r} is out of range; {choices}")
    return int(fill)


def _image_of(observation: Any, image_key: str) -> np.ndarray:
    """The channel-last uint8 image of one raw observation (an array, or a Dict observation's ``image_key``)."""
    if isinstance(observation, Mapping):
        if image_key not in observation:
            keys = sorted(observation)
            raise ValueError(f"the observation has no image under image_key={image_key!r}; its keys: {keys}")
        image = np.asarray(observation[image_key])
    else:
        image = np.asarray(observation)
    if image.ndim != 3 or image.shape[-1] not in (1, 3):
        layouts = "(H, W, 3) or (H, W, 1)"
        raise ValueError(f"expected one channel-last image {layouts} as the env returns it, got shape {image.shape}")
    if image.dtype != np.uint8:
        raise TypeError(f"the image must be uint8 in [0, 255], as the env returns it, got dtype {image.dtype}")
    return image


def _occluded_batches(
    observation: Any,
    image: np.ndarray,
    image_key: str,
    corners: list[tuple[int, int]],
    patch: int,
    fill: int,
    size: int,
) -> Iterator[Any]:
    """Batches of at most ``size`` occluded observations, in the order of ``corners``, built one batch at a time."""
    for start in range(0, len(corners), size):
        chunk = corners[start : start + size]
        # one batch at a time: all positions of a 224 px image at once would take hundreds of MB
        images = np.repeat(image[None], len(chunk), axis=0)
        for k, (top, left) in enumerate(chunk):
            images[k, top : top + patch, left : left + patch] = fill
        if isinstance(observation, Mapping):
            yield {
                key: images if key == image_key else np.repeat(np.asarray(value)[None], len(chunk), axis=0)
                for key, value in observation.items()
            }
        else:
            yield images


def _values(critic: SupportsValue, batch: Any, n: int) -> np.ndarray:
    values = np.asarray(critic.value(batch), dtype=np.float64).reshape(-1)
    if values.shape != (n,):
        raise ValueError(f"{type(critic).__name__}.value returned {values.shape[0]} value(s) for a batch of {n}")
    return values


def occlusion_saliency(
    critic: SupportsValue,
    observation: np.ndarray | Mapping[str, Any],
    patch: int = 8,
    stride: int = 4,
    fill: str | int = "black",
    batch_size: int = 64,
    image_key: str = "image",
) -> SaliencyMap:
    """Occlusion saliency of one observation: ``V(occluded) - V(original)`` at every patch position.

    The critic sees the original observation once and the occluded ones in batches of ``batch_size``
    (``1 + ceil(n_positions / batch_size)`` calls of ``critic.value``), as channel-last batches ``(B, H, W, C)``
    in the environment's layout; a Dict observation's other keys go with every occluded image unchanged.

    :param critic: an ``HJDQN`` or ``HJDDPG`` model, or anything with ``value(observation_batch) -> (B,)``.
    :param observation: one raw observation as the env returns it: a uint8 image ``(H, W, 3)`` or ``(H, W, 1)``,
        or a Dict observation holding one under ``image_key``.
    :param patch: the side of the square patch, in pixels, at most the image's smaller side.
    :param stride: the step between patch positions, in pixels (see the module docstring for the border).
    :param fill: the patch's grey level: ``"black"`` (0), ``"white"`` (255) or an int in ``[0, 255]``.
    :param batch_size: occluded observations per call of ``critic.value``.
    :param image_key: the key of the image in a Dict observation.
    :return: the :class:`SaliencyMap`.
    """
    if not callable(getattr(critic, "value", None)):
        raise TypeError(
            f"{type(critic).__name__} has no value(observation_batch) method; use an HJDQN or HJDDPG model or an "
            f"object with one"
        )
    image = _image_of(observation, image_key)
    patch = _check_int("patch", patch, 1)
    stride = _check_int("stride", stride, 1)
    batch_size = _check_int("batch_size", batch_size, 1)
    level = fill_level(fill)
    height, width = image.shape[:2]
    if patch > min(height, width):
        largest = min(height, width)
        raise ValueError(f"patch={patch} is larger than the {height}x{width} image; valid patches: 1 to {largest}")
    rows, cols = (height - patch) // stride + 1, (width - patch) // stride + 1
    corners = [(i * stride, j * stride) for i in range(rows) for j in range(cols)]

    if isinstance(observation, Mapping):
        original: Any = {key: np.asarray(value)[None] for key, value in observation.items()}
    else:
        original = image[None]
    value = float(_values(critic, original, 1)[0])
    deltas = np.empty(len(corners), dtype=np.float64)
    batches = _occluded_batches(observation, image, image_key, corners, patch, level, batch_size)
    for start, batch in zip(range(0, len(corners), batch_size), batches, strict=True):
        n = min(batch_size, len(corners) - start)
        deltas[start : start + n] = _values(critic, batch, n) - value
    return SaliencyMap(
        delta=deltas.reshape(rows, cols),
        value=value,
        patch=patch,
        stride=stride,
        fill=level,
        image_shape=(height, width),
    )


def _figure_path(path: str | Path) -> tuple[Path, str]:
    path = Path(path)
    suffix = path.suffix.lstrip(".").lower()
    if suffix not in FIGURE_FORMATS:
        raise ValueError(f"figure path {path} must end in one of {['.' + f for f in FIGURE_FORMATS]}")
    return path, suffix


def saliency_figure(
    observations: Sequence[np.ndarray | Mapping[str, Any]],
    maps: Sequence[SaliencyMap],
    path: str | Path,
    titles: Sequence[str] | None = None,
    title: str | None = None,
    image_key: str = "image",
) -> Path:
    """The paper's saliency figure: one column per observation, its image above and its saliency map below.

    The map is drawn over the faded image in a diverging colormap centred at 0 with the same limits for every
    observation and one colour bar: red where hiding the region raises ``V`` (the critic reads danger there),
    blue where hiding it lowers ``V`` (the critic reads safety there), white where it changes nothing; pixels no
    patch hid are left uncoloured. The file is written atomically, in the format its suffix names (``.png``,
    ``.pdf``, ``.svg``).

    :param observations: the raw observations the maps were computed on (images or Dict observations).
    :param maps: one :class:`SaliencyMap` per observation, from :func:`occlusion_saliency`.
    :param path: where to save the figure.
    :param titles: one title per observation (default: its index); ``V`` is written under each map.
    :param title: the figure's title.
    :param image_key: the key of the image in Dict observations.
    :return: the path.
    """
    path, suffix = _figure_path(path)
    if len(observations) != len(maps) or not maps:
        raise ValueError(f"need one map per observation, at least one: got {len(observations)} and {len(maps)}")
    if titles is not None and len(titles) != len(maps):
        raise ValueError(f"need one title per observation: got {len(titles)} titles for {len(maps)} observations")
    images = [_image_of(observation, image_key) for observation in observations]
    for index, (image, saliency) in enumerate(zip(images, maps, strict=True)):
        if image.shape[:2] != saliency.image_shape:
            raise ValueError(
                f"map {index} was computed on a {saliency.image_shape} image, observation {index} is {image.shape[:2]}"
            )

    import matplotlib

    matplotlib.use("Agg")  # files only: no display is needed or assumed
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    # one symmetric scale for all maps, so that equal colours mean equal changes of V across the figure
    limit = max(float(np.max(np.abs(saliency.delta))) for saliency in maps)
    limit = limit if limit > 0 else 1.0
    n = len(maps)
    norm = Normalize(vmin=-limit, vmax=limit)
    figure, axes = plt.subplots(2, n, figsize=(2.4 * n + 1.0, 5.0), squeeze=False, layout="constrained")
    try:
        for column, (image, saliency) in enumerate(zip(images, maps, strict=True)):
            grey = image.mean(axis=-1)
            top, bottom = axes[0, column], axes[1, column]
            top.imshow(image[..., 0] if image.shape[-1] == 1 else image, cmap="gray", vmin=0, vmax=255)
            top.set_title(titles[column] if titles is not None else f"observation {column}", fontsize=9)
            # the image faded to grey under the map: it shows where a region is without competing with its colour
            bottom.imshow(grey, cmap="gray", vmin=0, vmax=255, alpha=0.5)
            bottom.imshow(saliency.pixel_map(), cmap=_CMAP, norm=norm, alpha=0.75, interpolation="nearest")
            details = f"patch {saliency.patch}, stride {saliency.stride}, fill {saliency.fill}"
            bottom.set_title(f"V = {saliency.value:.3g}; {details}", fontsize=7)
            for ax in (top, bottom):
                ax.set_xticks([])
                ax.set_yticks([])
        axes[0, 0].set_ylabel("observation", fontsize=8)
        axes[1, 0].set_ylabel("occlusion saliency", fontsize=8)
        # the bar shows the colours of the scale at full strength, not as faded by the overlay
        bar = figure.colorbar(ScalarMappable(norm=norm, cmap=_CMAP), ax=axes.ravel().tolist(), shrink=0.8)
        bar.set_label("V(occluded) - V(original)")
        if title:
            figure.suptitle(title)
        with atomic_path(path) as tmp:
            figure.savefig(tmp, format=suffix, dpi=120)
    finally:
        plt.close(figure)
    return path
