"""Occlusion saliency of a safety critic (sb3_hjsafe.eval.saliency)."""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from sb3_hjsafe.eval.saliency import SaliencyMap, occlusion_saliency, saliency_figure


class RegionCritic:
    """``V`` = mean brightness, in ``[0, 1]``, of one image region; it records the batch sizes it is called with.

    :param rows: the rows of the region.
    :param cols: the columns of the region.
    :param proprio: when given, every Dict batch must carry exactly this proprioception in each row.
    :param key: the image's key in Dict observations.
    """

    def __init__(
        self,
        rows: slice = slice(0, 8),
        cols: slice = slice(0, 8),
        proprio: np.ndarray | None = None,
        key: str = "image",
    ) -> None:
        self.rows, self.cols, self.proprio, self.key = rows, cols, proprio, key
        self.batch_sizes: list[int] = []
        self.proprio_checked = 0

    def value(self, observation: Any) -> np.ndarray:
        images = observation[self.key] if isinstance(observation, dict) else observation
        assert images.ndim == 4 and images.shape[-1] in (1, 3) and images.dtype == np.uint8, images.shape
        if self.proprio is not None:
            proprio = observation["proprio"]
            assert proprio.dtype == self.proprio.dtype
            np.testing.assert_array_equal(proprio, np.broadcast_to(self.proprio, (len(images), *self.proprio.shape)))
            self.proprio_checked += len(images)
        self.batch_sizes.append(len(images))
        return images[:, self.rows, self.cols].mean(axis=(1, 2, 3)) / 255.0


def grey_image(level: int, size: int = 32, channels: int = 3) -> np.ndarray:
    return np.full((size, size, channels), level, dtype=np.uint8)


def test_the_region_the_critic_reads_lights_up_and_nothing_else() -> None:
    saliency = occlusion_saliency(RegionCritic(), grey_image(200))  # patch 8, stride 4: 7 x 7 positions
    assert saliency.delta.shape == (7, 7)
    assert saliency.value == pytest.approx(200 / 255)
    # by hand: (0, 0) hides the whole 8x8 region (200 -> 0); (0, 1) hides its columns 4-7 (half of it: mean 100);
    # (1, 1) hides rows 4-7 x columns 4-7 (a quarter: mean 150)
    assert saliency.delta[0, 0] == pytest.approx(-200 / 255)
    assert saliency.delta[0, 1] == pytest.approx(-100 / 255)
    assert saliency.delta[1, 0] == pytest.approx(-100 / 255)
    assert saliency.delta[1, 1] == pytest.approx(-50 / 255)
    assert np.unravel_index(np.argmax(np.abs(saliency.delta)), saliency.delta.shape) == (0, 0)
    # every patch starting at row >= 8 or column >= 8 misses the region: exactly no change
    assert {tuple(p) for p in np.argwhere(saliency.delta != 0)} == {(0, 0), (0, 1), (1, 0), (1, 1)}
    assert saliency.patch == 8 and saliency.stride == 4 and saliency.fill == 0 and saliency.image_shape == (32, 32)


def test_a_white_patch_on_a_dark_region_changes_the_value_the_other_way() -> None:
    light = occlusion_saliency(RegionCritic(), grey_image(200), fill="black")
    dark_black = occlusion_saliency(RegionCritic(), grey_image(0), fill="black")
    dark_white = occlusion_saliency(RegionCritic(), grey_image(0), fill="white")
    np.testing.assert_array_equal(dark_black.delta, 0.0)  # black on black hides nothing
    assert dark_white.fill == 255
    assert dark_white.delta[0, 0] == pytest.approx(1.0) and dark_white.delta[0, 1] == pytest.approx(0.5)
    np.testing.assert_array_equal(np.sign(dark_white.delta), -np.sign(light.delta))
    grey_fill = occlusion_saliency(RegionCritic(), grey_image(200), fill=100)
    assert grey_fill.fill == 100 and grey_fill.delta[0, 0] == pytest.approx(-100 / 255)


def test_a_dict_observation_keeps_its_other_keys() -> None:
    image = grey_image(200)
    image[3, 5] = 17  # not uniform, so that the copy check below means something
    proprio = np.array([0.5, -1.0, 2.0], dtype=np.float32)
    observation = {"image": image.copy(), "proprio": proprio.copy()}
    critic = RegionCritic(proprio=proprio)
    saliency = occlusion_saliency(critic, observation)
    assert critic.proprio_checked == 1 + 49  # the original and every occluded observation carried it
    np.testing.assert_array_equal(saliency.delta, occlusion_saliency(RegionCritic(), image).delta)
    np.testing.assert_array_equal(observation["image"], image)  # the caller's observation is left as it was
    np.testing.assert_array_equal(observation["proprio"], proprio)
    other_key = occlusion_saliency(RegionCritic(key="pixels"), {"pixels": image, "state": proprio}, image_key="pixels")
    np.testing.assert_array_equal(other_key.delta, saliency.delta)


@pytest.mark.parametrize(
    ("height", "width", "patch", "stride", "shape"),
    [
        (32, 32, 8, 4, (7, 7)),
        (30, 30, 8, 4, (6, 6)),  # 30 - 8 = 22 is not a multiple of 4: the last 2 rows and columns are never hidden
        (32, 24, 8, 4, (7, 5)),
        (32, 32, 32, 1, (1, 1)),  # the patch is the whole image
        (32, 32, 8, 100, (1, 1)),  # a stride beyond the image: the top-left position only
    ],
)
def test_positions_fit_inside_the_image(height: int, width: int, patch: int, stride: int, shape: tuple) -> None:
    critic = RegionCritic()
    image = np.full((height, width, 1), 90, dtype=np.uint8)
    saliency = occlusion_saliency(critic, image, patch=patch, stride=stride)
    assert saliency.delta.shape == shape == ((height - patch) // stride + 1, (width - patch) // stride + 1)
    if height == width:
        assert saliency.delta.size == ((height - patch) // stride + 1) ** 2
    assert sum(critic.batch_sizes) == 1 + saliency.delta.size


def test_the_border_the_last_patch_misses_is_not_measured() -> None:
    # 30 px, patch 8, stride 4: patches start at 0, 4, ..., 20 and end at pixel 27; pixels 28 and 29 stay visible
    bottom = occlusion_saliency(RegionCritic(rows=slice(28, 30), cols=slice(0, 30)), grey_image(200, size=30))
    np.testing.assert_array_equal(bottom.delta, 0.0)
    pixels = bottom.pixel_map()
    assert np.isnan(pixels[28:]).all() and np.isnan(pixels[:, 28:]).all()
    assert np.isfinite(pixels[:28, :28]).all()
    # the row just inside the border is still hidden by the last row of patches
    inside = occlusion_saliency(RegionCritic(rows=slice(27, 28), cols=slice(0, 30)), grey_image(200, size=30))
    assert (inside.delta[-1] < 0).all() and (inside.delta[:-1] == 0).all()


def test_the_pixel_map_averages_the_patches_over_each_pixel() -> None:
    saliency = occlusion_saliency(RegionCritic(), grey_image(200))
    pixels = saliency.pixel_map()
    assert pixels.shape == (32, 32) and np.isfinite(pixels).all()
    assert pixels[0, 0] == pytest.approx(-200 / 255)  # only position (0, 0) covers it
    # pixel (5, 5) lies under positions (0, 0), (0, 1), (1, 0) and (1, 1)
    assert pixels[5, 5] == pytest.approx((-200 - 100 - 100 - 50) / 4 / 255)
    assert pixels[20, 20] == 0.0
    np.testing.assert_array_equal(saliency.upsampled(), pixels)
    np.testing.assert_array_equal(saliency.upsampled((32, 32)), pixels)
    larger = saliency.upsampled((64, 64))
    assert larger.shape == (64, 64) and larger[1, 1] == pixels[0, 0] and larger[11, 11] == pixels[5, 5]
    assert saliency.upsampled((16, 8)).shape == (16, 8)
    with pytest.raises(ValueError, match=r"shape must be two positive ints \(height, width\), got \(0, 4\)"):
        saliency.upsampled((0, 4))


def test_batches_give_the_same_map_in_ceil_n_over_batch_size_calls() -> None:
    image = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    small, large = RegionCritic(), RegionCritic()
    by_7 = occlusion_saliency(small, image, stride=3, batch_size=7)  # (32 - 8) // 3 + 1 = 9: 81 positions
    by_64 = occlusion_saliency(large, image, stride=3, batch_size=64)
    n = by_7.delta.size
    assert n == 81
    np.testing.assert_array_equal(by_7.delta, by_64.delta)
    # the original observation once, then the occluded ones
    assert small.batch_sizes == [1] + [7] * (math.ceil(n / 7) - 1) + [n % 7]
    assert len(small.batch_sizes) - 1 == math.ceil(n / 7)
    assert large.batch_sizes == [1, 64, 17]


def test_a_real_hjdqn_gives_a_finite_map(one_thread: None) -> None:
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_hjsafe import HJDQN

    model = HJDQN(
        "CnnPolicy",
        make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=1, env_kwargs={"image_size": 32}),
        backbone="scratch_cnn",
        finetune=True,
        backbone_kwargs={"size": "tiny", "image_size": 32},
        buffer_size=100,
        learning_starts=10,
        device="cpu",
    )
    env = gym.make("sb3_hjsafe/DubinsCar-v0", image_size=32)
    observation, _ = env.reset(seed=0)
    saliency = occlusion_saliency(model, observation, batch_size=16)
    assert saliency.delta.shape == (7, 7) and np.isfinite(saliency.delta).all()
    assert saliency.value == pytest.approx(float(model.value(observation[None])[0]), abs=1e-6)
    assert np.abs(saliency.delta).max() > 0  # the network sees the occlusions
    # one position by hand: the same change as valuing the occluded image alone (the batch reached it channel-last)
    occluded = observation.copy()
    occluded[4:12, 8:16] = 0
    by_hand = float(model.value(occluded[None])[0]) - saliency.value
    assert saliency.delta[1, 2] == pytest.approx(by_hand, abs=1e-5)


def two_maps() -> tuple[list[Any], list[SaliencyMap]]:
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    proprio = np.zeros(3, dtype=np.float32)
    observations: list[Any] = [image, {"image": image[..., :1].copy(), "proprio": proprio}]
    maps = [
        occlusion_saliency(RegionCritic(), image),
        occlusion_saliency(RegionCritic(), observations[1], fill="white"),
    ]
    return observations, maps


def test_the_figure_is_written_atomically(tmp_path: Path) -> None:
    import matplotlib.image

    observations, maps = two_maps()
    path = saliency_figure(observations, maps, tmp_path / "figures" / "saliency.png", titles=["rgb", "grey"], title="t")
    assert path == tmp_path / "figures" / "saliency.png"
    assert path.stat().st_size > 10_000
    pixels = matplotlib.image.imread(path)
    assert pixels.ndim == 3 and pixels.std() > 0.05  # drawn, not a blank canvas
    assert sorted(p.name for p in path.parent.iterdir()) == ["saliency.png"]  # no temporary file left behind
    assert saliency_figure(observations, maps, tmp_path / "saliency.svg").read_text().lstrip().startswith("<?xml")
    # a critic that ignores the image: every change is 0, and the scale still has a width
    flat = occlusion_saliency(RegionCritic(), grey_image(0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert saliency_figure([grey_image(0)], [flat], tmp_path / "flat.png").stat().st_size > 0


def test_a_failed_figure_leaves_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from matplotlib.figure import Figure

    observations, maps = two_maps()
    path = tmp_path / "saliency.pdf"
    path.write_bytes(b"old")

    def broken_savefig(self: Figure, fname: Any, **kwargs: Any) -> None:
        Path(fname).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(Figure, "savefig", broken_savefig)
    with pytest.raises(OSError, match="disk full"):
        saliency_figure(observations, maps, path)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["saliency.pdf"]


def test_the_figure_refuses_bad_arguments(tmp_path: Path) -> None:
    observations, maps = two_maps()
    with pytest.raises(ValueError, match=r"must end in one of \['\.png', '\.pdf', '\.svg'\]"):
        saliency_figure(observations, maps, tmp_path / "saliency.jpg")
    with pytest.raises(ValueError, match="need one map per observation, at least one: got 2 and 1"):
        saliency_figure(observations, maps[:1], tmp_path / "saliency.png")
    with pytest.raises(ValueError, match="need one title per observation: got 1 titles for 2 observations"):
        saliency_figure(observations, maps, tmp_path / "saliency.png", titles=["one"])
    small = occlusion_saliency(RegionCritic(), grey_image(10, size=16))
    with pytest.raises(ValueError, match=r"map 0 was computed on a \(16, 16\) image, observation 0 is \(32, 32\)"):
        saliency_figure(observations[:1], [small], tmp_path / "saliency.png")
    assert list(tmp_path.iterdir()) == []


class WrongLength:
    def value(self, observation: Any) -> np.ndarray:
        return np.zeros(len(observation) + 1)


@pytest.mark.parametrize(
    ("critic", "observation", "kwargs", "error", "message"),
    [
        (
            RegionCritic(),
            grey_image(0),
            {"patch": 40},
            ValueError,
            r"patch=40 is larger than the 32x32 image; valid patches: 1 to 32",
        ),
        (
            RegionCritic(),
            np.zeros((32, 24, 3), dtype=np.uint8),
            {"patch": 30},
            ValueError,
            r"patch=30 is larger than the 32x24 image; valid patches: 1 to 24",
        ),
        (RegionCritic(), grey_image(0), {"patch": 0}, ValueError, r"patch must be an int >= 1, got patch=0"),
        (RegionCritic(), grey_image(0), {"stride": 0}, ValueError, r"stride must be an int >= 1, got stride=0"),
        (RegionCritic(), grey_image(0), {"stride": 2.0}, TypeError, r"stride must be an int >= 1, got float 2.0"),
        (RegionCritic(), grey_image(0), {"batch_size": 0}, ValueError, r"batch_size must be an int >= 1"),
        (
            RegionCritic(),
            grey_image(0),
            {"fill": "grey"},
            ValueError,
            r"unknown fill 'grey'; valid fills: \['black', 'white'\] or an int 0-255",
        ),
        (RegionCritic(), grey_image(0), {"fill": 256}, ValueError, r"fill=256 is out of range; valid fills"),
        (RegionCritic(), grey_image(0), {"fill": 0.5}, TypeError, r"fill must be a str or an int, got float 0.5"),
        (
            RegionCritic(),
            grey_image(0).astype(np.float32),
            {},
            TypeError,
            r"the image must be uint8 in \[0, 255\], as the env returns it, got dtype float32",
        ),
        (
            RegionCritic(),
            {"pixels": grey_image(0), "proprio": np.zeros(3)},
            {},
            ValueError,
            r"no image under image_key='image'; its keys: \['pixels', 'proprio'\]",
        ),
        (
            RegionCritic(),
            np.zeros((3, 32, 32), dtype=np.uint8),
            {},
            ValueError,
            r"expected one channel-last image \(H, W, 3\) or \(H, W, 1\) .* got shape \(3, 32, 32\)",
        ),
        (object(), grey_image(0), {}, TypeError, r"object has no value\(observation_batch\) method"),
        (WrongLength(), grey_image(0), {}, ValueError, r"WrongLength.value returned 2 value\(s\) for a batch of 1"),
    ],
)
def test_bad_inputs_are_refused(critic: Any, observation: Any, kwargs: dict, error: type, message: str) -> None:
    with pytest.raises(error, match=message):
        occlusion_saliency(critic, observation, **kwargs)
