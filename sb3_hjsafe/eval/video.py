"""Videos of a shielded agent: each frame shows the filter's value, ``tau`` and whether the shield intervened.

:func:`record_shielded_episodes` runs an agent under a :class:`~sb3_hjsafe.shield.SafetyFilter` for a few seeded
episodes and writes one video (``.mp4`` through imageio-ffmpeg, ``.gif`` through imageio). Every decision gives one
frame: the state the decision was made in (``env.render()`` where the env renders ``rgb_array`` frames, else the
image of the observation), scaled up with nearest-neighbour to at least :data:`MIN_FRAME_SIZE` pixels, inside a
border that is red on the steps the shield replaced the agent's action (with the word ``SHIELD``) and green on the
others, above a panel with the episode, the step, the value ``V`` the filter compared with ``tau`` (``Q(z, a_nom)``
in critic mode, ``max_a Q(z_hat, a)`` in lookahead mode) and ``tau``. A state in failure (``info[failure_key]``)
gets a yellow frame around the image and the word ``FAILURE``. Each episode ends with one frame of its last state
(grey border: no decision is made there), so a crash that ends an episode is in the video, and episodes are
separated by :func:`separator_frames` black frames.
"""

from __future__ import annotations

import importlib.util
import math
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
from PIL import Image, ImageDraw, ImageFont
from tqdm.auto import tqdm

from sb3_hjsafe.common.utils import atomic_path
from sb3_hjsafe.shield import NominalPolicy, SafetyFilter, ShieldedPolicy

#: what a video path may end with, and the modules that write it
VIDEO_FORMATS = {".mp4": ("imageio", "imageio_ffmpeg"), ".gif": ("imageio",)}
#: frames are scaled up (by a whole factor, nearest-neighbour) until their longer side has at least this many pixels,
#: so that a 64 px observation and the text beside it can be read
MIN_FRAME_SIZE = 256
#: how long the black frames between two episodes last
SEPARATOR_SECONDS = 0.5
#: the border of a step where the shield replaced the agent's action, of one where it did not, and of an episode's
#: last state (no decision)
INTERVENED_COLOUR = (220, 30, 30)
KEPT_COLOUR = (40, 170, 60)
NO_DECISION_COLOUR = (128, 128, 128)
#: the frame around the image of a state in failure, and its label
FAILURE_COLOUR = (255, 210, 0)
_PANEL_COLOUR = (24, 24, 24)
_TEXT_COLOUR = (235, 235, 235)
# ffmpeg's H.264 encoder wants both sides divisible by 16; imageio would otherwise resize (and warn) on every video
_BLOCK = 16

Keys = str | Sequence[str] | None


@dataclass(frozen=True)
class EpisodeVideo:
    """One recorded episode.

    :param seed: the seed it was reset with.
    :param steps: the steps it ran (decisions of the filter).
    :param interventions: the steps where the shield replaced the agent's action.
    :param failures: the states with ``info[failure_key]`` set, the first one included (as ``evaluate`` counts).
    :param episode_return: the sum of the environment's rewards.
    :param frames: the frames it has in the video (one per step and its last state).
    """

    seed: int
    steps: int
    interventions: int
    failures: int
    episode_return: float
    frames: int


@dataclass(frozen=True)
class VideoSummary:
    """What :func:`record_shielded_episodes` wrote.

    :param path: the video.
    :param fps: its frame rate.
    :param frames: the frames it holds, separators included.
    :param tau: the filter's switching margin.
    :param mode: the filter's switching rule.
    :param episodes: one row per episode.
    """

    path: Path
    fps: int
    frames: int
    tau: float
    mode: str
    episodes: tuple[EpisodeVideo, ...]

    @property
    def steps(self) -> int:
        """The steps of all episodes."""
        return sum(e.steps for e in self.episodes)

    @property
    def interventions(self) -> int:
        """The interventions of all episodes."""
        return sum(e.interventions for e in self.episodes)

    @property
    def failures(self) -> int:
        """The failure states of all episodes."""
        return sum(e.failures for e in self.episodes)

    def table(self) -> str:
        """The episodes as a markdown table, with a total row and the file written."""
        lines = [
            f"{self.path}: {self.frames} frames at {self.fps} fps (tau {self.tau:g}, mode {self.mode})",
            "",
            "| episode | seed | steps | interventions | failures | return |",
            "|---:|---:|---:|---:|---:|---:|",
        ]
        for index, e in enumerate(self.episodes, start=1):
            row = (index, e.seed, e.steps, e.interventions, e.failures, f"{e.episode_return:.2f}")
            lines.append("| " + " | ".join(map(str, row)) + " |")
        total_return = sum(e.episode_return for e in self.episodes)
        lines.append(f"| all | | {self.steps} | {self.interventions} | {self.failures} | {total_return:.2f} |")
        return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------- paths and envs
def check_video_path(path: str | os.PathLike[str]) -> Path:
    """``path`` as a :class:`~pathlib.Path`, if its suffix is one of :data:`VIDEO_FORMATS` and its writer is installed.

    :param path: where the video goes.
    :raises ValueError: another suffix (naming the valid ones), or a writer that is not installed.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_FORMATS:
        raise ValueError(
            f"cannot write a video to {path}: the suffix {path.suffix or '(none)'!r} is not one of "
            f"{sorted(VIDEO_FORMATS)} (.mp4 through imageio-ffmpeg, .gif through imageio)"
        )
    missing = [module for module in VIDEO_FORMATS[suffix] if importlib.util.find_spec(module) is None]
    if missing:
        packages = " ".join(module.replace("_", "-") for module in missing)
        raise ValueError(f"writing {suffix} videos needs {missing}: pip install {packages}")
    return path


def renders_rgb_array(env_id: str) -> bool:
    """Whether the env registered as ``env_id`` lists ``"rgb_array"`` among its render modes.

    :param env_id: a registered gymnasium id, optionally ``"module:id"`` (the module is imported).
    """
    module, _, name = env_id.rpartition(":")
    if module:
        importlib.import_module(module)
    entry = gym.spec(name).entry_point
    creator = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
    metadata = getattr(creator, "metadata", None)
    return isinstance(metadata, dict) and "rgb_array" in (metadata.get("render_modes") or ())


def make_recording_env(env_id: str, **env_kwargs: Any) -> gym.Env:
    """``gym.make(env_id, **env_kwargs)``, with ``render_mode="rgb_array"`` where the env offers it.

    An env without that mode is made as it is; :func:`record_shielded_episodes` then draws its observations' image.

    :param env_id: a registered gymnasium id, optionally ``"module:id"``.
    :param env_kwargs: the env's options (a ``render_mode`` among them is kept).
    """
    if "render_mode" not in env_kwargs and renders_rgb_array(env_id):
        env_kwargs = {**env_kwargs, "render_mode": "rgb_array"}
    return gym.make(env_id, **env_kwargs)


# ---------------------------------------------------------------------------------------------- frames
def _is_image(array: np.ndarray) -> bool:
    if array.ndim == 2:
        return min(array.shape) >= 8
    if array.ndim != 3:
        return False
    channels_last, channels_first = array.shape[-1] <= 4, array.shape[0] <= 4
    spatial = array.shape[:2] if channels_last else array.shape[1:]
    return (channels_last or channels_first) and min(spatial) >= 8


def as_rgb(image: Any) -> np.ndarray:
    """An image as ``(H, W, 3)`` uint8: channel-first images transposed, one channel repeated, an alpha channel dropped.

    Float images in ``[0, 1]`` are scaled to ``[0, 255]``; two channels show the last one in grey.

    :param image: ``(H, W)``, ``(H, W, C)`` or ``(C, H, W)`` with ``C <= 4``.
    :raises ValueError: an array that is no image.
    """
    array = np.asarray(image)
    if not _is_image(array):
        raise ValueError(f"expected an image (H, W), (H, W, C) or (C, H, W) with C <= 4, got shape {array.shape}")
    if array.ndim == 2:
        array = array[..., None]
    elif array.shape[-1] > 4:  # (C, H, W): the channel axis is the short one
        array = np.moveaxis(array, 0, -1)
    if array.dtype != np.uint8:
        array = array.astype(np.float64)
        if np.isfinite(array).all() and array.max(initial=0.0) <= 1.0:
            array = array * 255.0
        array = np.clip(np.nan_to_num(array), 0, 255).astype(np.uint8)
    channels = array.shape[-1]
    if channels == 1:
        array = np.repeat(array, 3, axis=-1)
    elif channels == 4:
        array = array[..., :3]
    elif channels == 2:
        array = np.repeat(array[..., -1:], 3, axis=-1)
    return np.ascontiguousarray(array)


def observation_image(observation: Any, keys: Keys = None) -> np.ndarray | None:
    """The image part of an observation: the observation itself, or the first image among ``keys`` of a Dict one.

    :param observation: a raw observation.
    :param keys: the keys of a Dict observation to look in, in order (``None``: all of them).
    :return: the image as ``(H, W, 3)`` uint8, or ``None`` where there is none.
    """
    if isinstance(observation, dict):
        names = list(observation) if keys is None else [keys] if isinstance(keys, str) else list(keys)
        candidates = [observation[name] for name in names if name in observation]
    else:
        candidates = [observation]
    for candidate in candidates:
        array = np.asarray(candidate)
        if _is_image(array):
            return as_rgb(array)
    return None


def _round_up(n: int) -> int:
    return -(-n // _BLOCK) * _BLOCK


@dataclass(frozen=True)
class _Layout:
    scale: int
    border: int
    font_size: int
    height: int
    width: int
    image_top: int
    image_left: int
    panel_top: int


@lru_cache(maxsize=16)
def _layout(height: int, width: int) -> _Layout:
    scale = max(1, math.ceil(MIN_FRAME_SIZE / max(height, width)))
    border = max(6, (width * scale) // 64)
    out_width = _round_up(width * scale + 2 * border)
    font_size = int(np.clip(out_width // 18, 12, 32))
    panel = 2 * (font_size + 6) + 6
    out_height = _round_up(height * scale + 2 * border + panel)
    left = (out_width - width * scale) // 2
    return _Layout(scale, border, font_size, out_height, out_width, border, left, border + height * scale)


@lru_cache(maxsize=8)
def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, ImportError, OSError):  # Pillow without FreeType: the small bitmap font
        return ImageFont.load_default()


def frame_size(height: int, width: int) -> tuple[int, int]:
    """The ``(height, width)`` of the frames :func:`annotate_frame` makes of ``(height, width)`` images.

    :param height: the image's height.
    :param width: the image's width.
    """
    layout = _layout(height, width)
    return layout.height, layout.width


def annotate_frame(
    frame: np.ndarray,
    value: float | None,
    tau: float,
    intervened: bool | None,
    failed: bool,
    step: int,
    episode: int,
) -> np.ndarray:
    """One video frame: ``frame`` scaled up, a border that says whether the shield intervened, and a text panel.

    :param frame: the image of the state (``(H, W)``, ``(H, W, C)`` or ``(C, H, W)``; see :func:`as_rgb`).
    :param value: the value the filter compared with ``tau`` at this state; ``None``: no decision (an episode's
        last state).
    :param tau: the filter's switching margin.
    :param intervened: whether the shield replaced the agent's action (red border and ``SHIELD``; green border
        otherwise); ``None``: no decision (grey border).
    :param failed: whether the state is in failure (a yellow frame around the image and ``FAILURE``).
    :param step: the step of the episode, shown as it is.
    :param episode: the episode, shown as it is.
    :return: a ``(*frame_size(H, W), 3)`` uint8 image.
    """
    image = as_rgb(frame)
    height, width = image.shape[:2]
    layout = _layout(height, width)
    canvas = np.empty((layout.height, layout.width, 3), dtype=np.uint8)
    canvas[:] = _PANEL_COLOUR
    top, left, scale = layout.image_top, layout.image_left, layout.scale
    canvas[top : top + height * scale, left : left + width * scale] = image.repeat(scale, axis=0).repeat(scale, axis=1)
    if failed:  # on the image's own edge: the border stays the shield's
        edge = max(2, layout.border // 2)
        bottom, right = top + height * scale, left + width * scale
        for rows, cols in (
            (slice(top, top + edge), slice(left, right)),
            (slice(bottom - edge, bottom), slice(left, right)),
            (slice(top, bottom), slice(left, left + edge)),
            (slice(top, bottom), slice(right - edge, right)),
        ):
            canvas[rows, cols] = FAILURE_COLOUR
    colour = NO_DECISION_COLOUR if intervened is None else INTERVENED_COLOUR if intervened else KEPT_COLOUR
    b = layout.border
    canvas[:b], canvas[-b:], canvas[:, :b], canvas[:, -b:] = colour, colour, colour, colour

    picture = Image.fromarray(canvas)
    draw = ImageDraw.Draw(picture)
    font = _font(layout.font_size)
    line = layout.font_size + 6
    x_left, x_right = b + 4, layout.width - b - 4
    y1, y2 = layout.panel_top + 5, layout.panel_top + 5 + line
    draw.text((x_left, y1), f"episode {episode}  step {step}", fill=_TEXT_COLOUR, font=font)
    value_text = "V n/a" if value is None else f"V {float(value):+.3f}"
    draw.text((x_left, y2), f"{value_text}  tau {float(tau):+.3f}", fill=_TEXT_COLOUR, font=font)
    if intervened is None:
        draw.text((x_right, y1), "end", fill=NO_DECISION_COLOUR, font=font, anchor="ra")
    elif intervened:
        draw.text((x_right, y1), "SHIELD", fill=INTERVENED_COLOUR, font=font, anchor="ra")
    if failed:
        draw.text((x_right, y2), "FAILURE", fill=FAILURE_COLOUR, font=font, anchor="ra")
    return np.asarray(picture, dtype=np.uint8)


def separator_frames(fps: int) -> int:
    """How many black frames separate two episodes at ``fps`` frames per second (:data:`SEPARATOR_SECONDS`).

    :param fps: the video's frame rate.
    """
    return max(1, round(SEPARATOR_SECONDS * fps))


def _separators(height: int, width: int, next_episode: int, n_episodes: int, count: int) -> Iterator[np.ndarray]:
    """Black frames that announce the next episode, a bar filling along the bottom.

    The bar makes every frame differ: a GIF writer merges identical frames, which would change the frame count.
    """
    font = _font(int(np.clip(width // 18, 12, 32)))
    for index in range(count):
        picture = Image.new("RGB", (width, height))
        draw = ImageDraw.Draw(picture)
        text = f"episode {next_episode} of {n_episodes}"
        draw.text((width // 2, height // 2), text, fill=_TEXT_COLOUR, font=font, anchor="mm")
        bar = max(1, round(width * (index + 1) / count))
        draw.rectangle((0, height - 4, bar - 1, height - 1), fill=NO_DECISION_COLOUR)
        yield np.asarray(picture, dtype=np.uint8)


# ---------------------------------------------------------------------------------------------- recording
@contextmanager
def _video_writer(path: Path, fps: int) -> Iterator[Callable[[np.ndarray], None]]:
    """A function that appends a frame to a video written at a temporary path and renamed to ``path`` at the end.

    The temporary file keeps the video's suffix (ffmpeg picks the container by it); an exception leaves no file,
    and a video already at ``path`` stays as it was.
    """
    import imageio.v2 as imageio

    suffix = path.suffix.lower()
    with atomic_path(path) as finished:
        partial = finished.with_name(finished.name + suffix)
        try:
            if suffix == ".mp4":
                options = {"fps": fps, "codec": "libx264", "macro_block_size": _BLOCK, "ffmpeg_log_level": "error"}
                writer = imageio.get_writer(partial, format="FFMPEG", mode="I", **options)
            else:
                writer = imageio.get_writer(partial, format="GIF", mode="I", duration=1000.0 / fps, loop=0)
            with writer:
                yield writer.append_data
            os.replace(partial, finished)
        finally:
            partial.unlink(missing_ok=True)


def _failure(info: dict[str, Any], key: str, when: str) -> bool:
    if key not in info:
        raise ValueError(
            f"the environment reports no info[{key!r}] at {when} (its keys: {sorted(info)}): pass the key that flags "
            "a failure (failure_key=..., e.g. 'crashed' for highway-env)"
        )
    return bool(info[key])


def _bind_nominal(nominal: NominalPolicy | Callable[[gym.Env], NominalPolicy], env: gym.Env) -> NominalPolicy:
    # a class (DubinsPID) has a predict too, unbound: it is built on the env like any other factory
    if isinstance(nominal, type) or not callable(getattr(nominal, "predict", None)):
        if not callable(nominal):
            raise TypeError(f"nominal must have SB3's predict or build such a policy from the env; got {nominal!r}")
        return cast(Callable[[gym.Env], NominalPolicy], nominal)(env)
    return cast(NominalPolicy, nominal)


def _check_positive(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def record_shielded_episodes(
    make_env: Callable[[], gym.Env],
    nominal: NominalPolicy | Callable[[gym.Env], NominalPolicy],
    safety_filter: SafetyFilter,
    path: str | os.PathLike[str],
    n_episodes: int = 3,
    seed: int = 0,
    max_steps: int = 500,
    fps: int = 20,
    failure_key: str = "failure",
    nominal_keys: Keys = None,
    critic_keys: Keys = None,
    progress_bar: bool = True,
) -> VideoSummary:
    """Run ``nominal`` under ``safety_filter`` for ``n_episodes`` seeded episodes and write them as one video.

    Episode ``i`` is reset with seed ``seed + i`` and cut after ``max_steps`` steps; the agent acts
    deterministically, as in :func:`~sb3_hjsafe.eval.closed_loop.run_episodes`. Each step gives one frame of the
    state the filter decided in (:func:`annotate_frame`), each episode one more of its last state, and
    :func:`separator_frames` black frames go between episodes. The file is written beside ``path`` and renamed at
    the end: an interrupted recording leaves no file.

    :param make_env: builds the (single, not vectorized) env; one with ``render_mode="rgb_array"`` shows its
        rendered frames (see :func:`make_recording_env`), another the image of its observations.
    :param nominal: the agent: anything with SB3's ``predict``, or a function of the env that builds one (a
        reference controller such as :class:`~sb3_hjsafe.envs.DubinsPID`).
    :param safety_filter: the filter (its ``tau`` and mode are drawn on the frames).
    :param path: the video, ending in one of :data:`VIDEO_FORMATS`.
    :param n_episodes: how many episodes.
    :param seed: the seed of the first episode.
    :param max_steps: cut episodes after this many steps.
    :param fps: the video's frame rate.
    :param failure_key: the ``info`` key that flags a failure (``"crashed"`` for highway-env).
    :param nominal_keys: the keys of a Dict observation the agent reads (``None``: all of it).
    :param critic_keys: the keys of a Dict observation the critic reads; it must be the filter's own (as
        :class:`~sb3_hjsafe.shield.ShieldedPolicy` checks). They, or the filter's, also name where the image is
        when the env renders no frames.
    :param progress_bar: show a tqdm bar over the episodes.
    :return: what was written, per episode.
    """
    path = check_video_path(path)
    if not isinstance(safety_filter, SafetyFilter):
        raise TypeError(
            f"safety_filter must be a SafetyFilter (SafetyFilter(critic, tau=...)), got {type(safety_filter).__name__}"
        )
    n_episodes = _check_positive("n_episodes", n_episodes)
    max_steps = _check_positive("max_steps", max_steps)
    fps = _check_positive("fps", fps)
    env = make_env()
    try:
        agent = _bind_nominal(nominal, env)
        policy = ShieldedPolicy(agent, safety_filter, nominal_keys=nominal_keys, critic_keys=critic_keys)
        recorder = _EpisodeRecorder(env, policy, failure_key, critic_keys or safety_filter.critic_keys)
        episodes: list[EpisodeVideo] = []
        frames = 0
        with _video_writer(path, fps) as append:
            for index in tqdm(range(n_episodes), desc="recording", unit="episode", disable=not progress_bar):
                if index:
                    height, width = recorder.frame_shape
                    for separator in _separators(height, width, index + 1, n_episodes, separator_frames(fps)):
                        append(separator)
                        frames += 1
                episode = recorder.record(seed + index, index + 1, max_steps, append)
                frames += episode.frames
                episodes.append(episode)
    finally:
        env.close()
    return VideoSummary(path, fps, frames, safety_filter.tau, safety_filter.mode, tuple(episodes))


class _EpisodeRecorder:
    """Runs one episode of a shielded agent and appends its annotated frames to a video."""

    def __init__(self, env: gym.Env, policy: ShieldedPolicy, failure_key: str, image_keys: Keys) -> None:
        self.env, self.policy, self.failure_key, self.image_keys = env, policy, failure_key, image_keys
        self.renders = getattr(env, "render_mode", None) == "rgb_array"
        self.frame_shape = (0, 0)

    def image(self, observation: Any) -> np.ndarray:
        """The picture of the current state: the env's rendered frame, else its observation's image."""
        frame = self.env.render() if self.renders else None
        image = as_rgb(frame) if frame is not None else observation_image(observation, self.image_keys)
        if image is None:
            raise ValueError(
                "the env renders no rgb_array frames and its observations hold no image: make it with "
                "render_mode='rgb_array' (make_recording_env does where the env offers it)"
            )
        return image

    def record(self, seed: int, number: int, max_steps: int, append: Callable[[np.ndarray], None]) -> EpisodeVideo:
        """Episode ``number`` (as shown on its frames), reset with ``seed``."""
        tau = self.policy.filter.tau
        observation, info = self.env.reset(seed=seed)
        failed = _failure(info, self.failure_key, "reset")
        failures, interventions, steps, episode_return = int(failed), 0, 0, 0.0
        episode_start = np.ones(1, dtype=bool)
        while steps < max_steps:
            image = self.image(observation)  # the state the filter decides in, before the env moves on
            action, _ = self.policy.predict(observation, episode_start=episode_start, deterministic=True)
            episode_start = np.zeros(1, dtype=bool)
            decision = self.policy.last_info
            intervened = bool(decision["intervened"])
            interventions += intervened
            value = float(decision["value"])
            self._append(append, annotate_frame(image, value, tau, intervened, failed, steps, number))
            observation, reward, terminated, truncated, info = self.env.step(action)
            steps += 1
            episode_return += float(reward)
            failed = _failure(info, self.failure_key, f"step {steps}")
            failures += failed
            if terminated or truncated:
                break
        # the last state, with no decision: a crash that ends the episode is seen too
        self._append(append, annotate_frame(self.image(observation), None, tau, None, failed, steps, number))
        return EpisodeVideo(seed, steps, interventions, failures, episode_return, steps + 1)

    def _append(self, append: Callable[[np.ndarray], None], frame: np.ndarray) -> None:
        self.frame_shape = (frame.shape[0], frame.shape[1])
        append(frame)


__all__ = [
    "MIN_FRAME_SIZE",
    "SEPARATOR_SECONDS",
    "VIDEO_FORMATS",
    "EpisodeVideo",
    "VideoSummary",
    "annotate_frame",
    "as_rgb",
    "check_video_path",
    "frame_size",
    "make_recording_env",
    "observation_image",
    "record_shielded_episodes",
    "renders_rgb_array",
    "separator_frames",
]
