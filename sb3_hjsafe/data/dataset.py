"""Loading collected trajectories: whole episodes, fixed-length windows for the world model, flat frames.

A dataset folder (written by :func:`sb3_hjsafe.data.collect_dataset`) holds ``collection.json`` (the collection
arguments and package versions) and one `Minari <https://minari.farama.org>`_ dataset per chunk of episodes,
``chunk-00000-v0``, ``chunk-00001-v0``, ...: the folder is a Minari datasets root, so each chunk also opens with
``minari.load_dataset("chunk-00000-v0")`` under ``MINARI_DATASETS_PATH=<folder>``. Index ``t`` of ``margin``,
``failure`` and ``success`` belongs to frame ``t``: it is read from the ``info`` returned with that frame
(``reset``'s info for frame 0).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_hjsafe.common.actions import action_to_vector, vector_size

#: Name of the file that marks a dataset folder and records how it was collected.
COLLECTION_FILE = "collection.json"
#: Format tag written into :data:`COLLECTION_FILE`.
DATASET_FORMAT = "sb3_hjsafe.trajectories/1"
#: Observation keys read from ``Dict`` observations.
IMAGE_KEY, PROPRIO_KEY = "image", "proprio"


def chunk_id(index: int) -> str:
    """Minari dataset id of chunk ``index`` (``chunk-00003-v0``)."""
    return f"chunk-{index:05d}-v0"


def chunk_episodes(chunk: int, n_episodes: int, chunk_size: int) -> range:
    """Episode ids held by chunk ``chunk`` of a collection of ``n_episodes`` in chunks of ``chunk_size``."""
    return range(chunk * chunk_size, min((chunk + 1) * chunk_size, n_episodes))


def read_collection_file(path: str | Path) -> dict[str, Any]:
    """The content of a dataset folder's ``collection.json``, or a ``FileNotFoundError`` saying what was looked for."""
    path = Path(path)
    file = path / COLLECTION_FILE
    if not file.is_file():
        what = "does not exist" if not path.exists() else f"has no {COLLECTION_FILE}"
        raise FileNotFoundError(
            f"{path} is not an sb3-hjsafe trajectory dataset: the folder {what} (looked for {file}). "
            "Create one with sb3_hjsafe.data.collect_dataset(path) or `sb3-hjsafe collect --output DIR`."
        )
    content = json.loads(file.read_text())
    if not isinstance(content, dict) or content.get("format") != DATASET_FORMAT:
        found = content.get("format") if isinstance(content, dict) else type(content).__name__
        raise ValueError(f"{file} has format {found!r}; expected {DATASET_FORMAT!r}")
    return content


def import_minari() -> Any:
    """The ``minari`` module, or an ``ImportError`` saying how to install it (it is the ``data`` extra)."""
    try:
        import minari
    except ImportError as error:
        raise ImportError("datasets need Minari: pip install 'sb3_hjsafe[data]' (minari[create,hdf5], h5py)") from error
    return minari


# ---------------------------------------------------------------------------------------------- observations
def image_key(observation_space: spaces.Space) -> str | None:
    """Where the image is in observations of ``observation_space``: ``None`` for an image space, else its ``Dict`` key.

    :raises ValueError: when the observations hold no uint8 ``(H, W, 3)`` image.
    """
    if _is_rgb(observation_space):
        return None
    if isinstance(observation_space, spaces.Dict):
        if IMAGE_KEY in observation_space.spaces and _is_rgb(observation_space[IMAGE_KEY]):
            return IMAGE_KEY
        images = [key for key, space in observation_space.spaces.items() if _is_rgb(space)]
        if len(images) == 1:
            return images[0]
    raise ValueError(
        f"the observations hold no single uint8 (H, W, 3) image (observation space: {observation_space}); "
        f"the world model needs images: collect from an image environment, or a Dict with an {IMAGE_KEY!r} entry"
    )


def proprio_size(observation_space: spaces.Space) -> int | None:
    """Length of the ``"proprio"`` vector of ``Dict`` observations, ``None`` when there is none."""
    if isinstance(observation_space, spaces.Dict) and PROPRIO_KEY in observation_space.spaces:
        return int(np.prod(observation_space[PROPRIO_KEY].shape or ()))
    return None


def _is_rgb(space: spaces.Space) -> bool:
    return isinstance(space, spaces.Box) and space.dtype == np.uint8 and len(space.shape) == 3 and space.shape[-1] == 3


# ---------------------------------------------------------------------------------------------- episodes
@dataclass(frozen=True, eq=False)
class Episode:
    """One episode of ``T`` steps and ``T + 1`` frames; arrays are read-only.

    :param pixels: uint8 ``(T + 1, H, W, 3)`` images.
    :param proprio: float32 ``(T + 1, P)`` proprioception, or ``None``.
    :param actions: float32 ``(T, A)`` action vectors (:func:`action_to_vector`); action ``t`` leads from frame
        ``t`` to frame ``t + 1``.
    :param margin: float32 ``(T + 1,)`` margin of each frame (``> 0`` is safe).
    :param failure: bool ``(T + 1,)``.
    :param success: bool ``(T + 1,)``.
    :param episode_id: index of the episode in its collection (it was reset with seed ``seed + episode_id``).
    """

    pixels: np.ndarray
    proprio: np.ndarray | None
    actions: np.ndarray
    margin: np.ndarray
    failure: np.ndarray
    success: np.ndarray
    episode_id: int

    def __post_init__(self) -> None:
        frames = len(self.pixels)
        if self.pixels.dtype != np.uint8 or self.pixels.ndim != 4 or self.pixels.shape[-1] != 3:
            raise ValueError(f"pixels must be uint8 (T + 1, H, W, 3), got {self.pixels.dtype} {self.pixels.shape}")
        if self.actions.ndim != 2 or len(self.actions) != frames - 1:
            raise ValueError(f"actions must be (T, A) = ({frames - 1}, A) for {frames} frames, got {self.actions.shape}")
        per_frame = {"margin": self.margin, "failure": self.failure, "success": self.success}
        if self.proprio is not None:
            per_frame["proprio"] = self.proprio
        for name, array in per_frame.items():
            if len(array) != frames:
                raise ValueError(f"{name} has {len(array)} entries for {frames} frames")
        for array in per_frame.values():
            array.flags.writeable = False
        self.pixels.flags.writeable = self.actions.flags.writeable = False

    @property
    def n_steps(self) -> int:
        """Number of actions ``T`` (the episode has ``T + 1`` frames)."""
        return len(self.actions)

    @property
    def n_frames(self) -> int:
        return len(self.pixels)


def episode_from_minari(episode: Any, observation_space: spaces.Space, action_space: spaces.Space, episode_id: int) -> Episode:
    """An :class:`Episode` from a Minari ``EpisodeData`` that recorded ``margin``/``failure``/``success`` infos."""
    observations, infos = episode.observations, episode.infos or {}
    missing = [key for key in ("margin", "failure", "success") if key not in infos]
    if missing:
        raise ValueError(f"episode {episode_id} recorded no info {missing} (recorded: {sorted(infos)})")
    key, n_proprio = image_key(observation_space), proprio_size(observation_space)
    proprio = None
    if n_proprio is not None:
        proprio = np.asarray(observations[PROPRIO_KEY], dtype=np.float32).reshape(-1, n_proprio)
    return Episode(
        pixels=np.asarray(observations if key is None else observations[key], dtype=np.uint8),
        proprio=proprio,
        actions=action_to_vector(episode.actions, action_space),
        margin=np.asarray(infos["margin"], dtype=np.float32).reshape(-1),
        failure=np.asarray(infos["failure"], dtype=bool).reshape(-1),
        success=np.asarray(infos["success"], dtype=bool).reshape(-1),
        episode_id=int(episode_id),
    )


class TrajectoryDataset:
    """Episodes held in memory, with the spaces they came from and how they were collected.

    >>> dataset = TrajectoryDataset.open("datasets/dubins")  # doctest: +SKIP
    >>> windows = dataset.windows(history=3, frameskip=1)  # doctest: +SKIP

    :param episodes: the episodes, any order (they are sorted by id).
    :param observation_space: observation space of the environment (it must hold an image).
    :param action_space: action space of the environment.
    :param metadata: the collection arguments (``env_id``, ``n_episodes``, ``action_noise``, ...).
    :param versions: package versions at collection time.
    :param path: the folder the dataset was read from, if any.
    """

    def __init__(
        self,
        episodes: Sequence[Episode],
        observation_space: spaces.Space,
        action_space: spaces.Space,
        metadata: dict[str, Any] | None = None,
        versions: dict[str, str] | None = None,
        path: str | Path | None = None,
    ) -> None:
        image_key(observation_space)
        vector_size(action_space)
        self._episodes = {episode.episode_id: episode for episode in sorted(episodes, key=lambda e: e.episode_id)}
        if len(self._episodes) != len(episodes):
            raise ValueError("episode ids must be unique")
        self.observation_space = observation_space
        self.action_space = action_space
        self.metadata: dict[str, Any] = dict(metadata or {})
        self.versions: dict[str, str] = dict(versions or {})
        self.path = Path(path) if path is not None else None

    @classmethod
    def open(cls, path: str | Path) -> TrajectoryDataset:
        """Load every complete chunk of the dataset folder ``path`` into memory.

        An interrupted collection loads with the episodes it has and a warning (``collect_dataset`` finishes it).

        :param path: folder written by :func:`sb3_hjsafe.data.collect_dataset`.
        """
        MinariDataset = import_minari().MinariDataset
        path = Path(path)
        content = read_collection_file(path)
        args = content["collection"]
        n_episodes, chunk_size, seed = int(args["n_episodes"]), int(args["chunk_size"]), int(args["seed"])
        episodes: list[Episode] = []
        observation_space = action_space = None
        for chunk in range(-(-n_episodes // chunk_size)):
            data_path = path / chunk_id(chunk) / "data"
            if not (data_path / "metadata.json").is_file():
                continue
            minari_dataset = MinariDataset(data_path)
            observation_space, action_space = minari_dataset.observation_space, minari_dataset.action_space
            expected = chunk_episodes(chunk, n_episodes, chunk_size)
            seeds = [meta.get("seed") for meta in minari_dataset.storage.get_episode_metadata(range(len(minari_dataset)))]
            if seeds != [seed + i for i in expected]:
                raise ValueError(
                    f"{data_path} holds episodes reset with seeds {seeds}; expected {[seed + i for i in expected]}. "
                    "The chunk does not belong to this collection: delete it and run the collection again to redo it."
                )
            for episode_id, episode in zip(expected, minari_dataset.iterate_episodes(), strict=True):
                episodes.append(episode_from_minari(episode, observation_space, action_space, episode_id))
        if observation_space is None or action_space is None:
            raise ValueError(f"{path} holds no complete chunk of episodes yet: run the collection again to fill it")
        if len(episodes) < n_episodes:
            warnings.warn(
                f"{path} holds {len(episodes)} of {n_episodes} episodes: its collection was interrupted. "
                "Run collect_dataset (or `sb3-hjsafe collect`) again with the same arguments to finish it.",
                stacklevel=2,
            )
        return cls(episodes, observation_space, action_space, args, content.get("versions"), path)

    # ------------------------------------------------------------------ episodes
    @property
    def n_episodes(self) -> int:
        return len(self._episodes)

    @property
    def episode_ids(self) -> list[int]:
        return list(self._episodes)

    @property
    def env_id(self) -> str | None:
        return self.metadata.get("env_id")

    @property
    def n_frames(self) -> int:
        return sum(episode.n_frames for episode in self._episodes.values())

    def __len__(self) -> int:
        return self.n_episodes

    def __iter__(self) -> Iterator[Episode]:
        return iter(self._episodes.values())

    def episode(self, episode_id: int) -> Episode:
        """The episode with id ``episode_id`` (ids run from 0 in collection order)."""
        if episode_id not in self._episodes:
            ids = self.episode_ids
            span = f"{ids[0]}..{ids[-1]}" if ids else "none"
            raise KeyError(f"no episode {episode_id!r} in this dataset ({self.n_episodes} episodes, ids {span})")
        return self._episodes[episode_id]

    def _select(self, episodes: Sequence[int] | None) -> list[Episode]:
        if episodes is None:
            return list(self._episodes.values())
        return [self.episode(int(i)) for i in episodes]

    # ------------------------------------------------------------------ views
    def windows(self, history: int = 3, frameskip: int = 1, episodes: Sequence[int] | None = None) -> TrajectoryWindows:
        """Windows of ``history + 1`` frames ``t, t + k, ..., t + history * k`` (``k = frameskip``), for the world model.

        :param history: number of context frames before the predicted one (>= 1).
        :param frameskip: environment steps between kept frames (>= 1); the ``frameskip`` actions in between are
            concatenated into one action vector, as DINO-WM does.
        :param episodes: episode ids to draw windows from (a split); all episodes by default.
        """
        return TrajectoryWindows(self._select(episodes), history, frameskip, proprio_size(self.observation_space))

    def frames(self, episodes: Sequence[int] | None = None) -> dict[str, np.ndarray]:
        """All frames of ``episodes`` concatenated (for the failure classifier and latent caches).

        :return: ``pixels`` uint8 ``(N, H, W, 3)``, ``proprio`` float32 ``(N, P)`` (``P = 0`` without proprioception),
            ``margin`` float32, ``failure`` and ``success`` bool, ``episode_id`` and ``t`` (frame index) int64, ``(N,)``.
        """
        selected = self._select(episodes)
        if not selected:
            raise ValueError("no episodes selected")
        n_proprio = proprio_size(self.observation_space) or 0
        return {
            "pixels": np.concatenate([e.pixels for e in selected]),
            "proprio": np.concatenate([_proprio_of(e, n_proprio) for e in selected]),
            "margin": np.concatenate([e.margin for e in selected]),
            "failure": np.concatenate([e.failure for e in selected]),
            "success": np.concatenate([e.success for e in selected]),
            "episode_id": np.concatenate([np.full(e.n_frames, e.episode_id, dtype=np.int64) for e in selected]),
            "t": np.concatenate([np.arange(e.n_frames, dtype=np.int64) for e in selected]),
        }

    def __repr__(self) -> str:
        return f"TrajectoryDataset(env_id={self.env_id!r}, n_episodes={self.n_episodes}, n_frames={self.n_frames})"


def _proprio_of(episode: Episode, n_proprio: int) -> np.ndarray:
    if episode.proprio is None:
        return np.zeros((episode.n_frames, n_proprio), dtype=np.float32)
    return episode.proprio


class TrajectoryWindows(th.utils.data.Dataset):
    """Every window of ``history + 1`` kept frames that lies fully inside one episode (see ``TrajectoryDataset.windows``).

    Items are dicts of tensors: ``pixels`` uint8 ``(history + 1, H, W, 3)``, ``proprio`` float32
    ``(history + 1, P)`` (``P = 0`` without proprioception), ``actions`` float32 ``(history, frameskip * A)``,
    ``margin`` float32 / ``failure`` bool / ``success`` bool ``(history + 1,)`` of the kept frames,
    ``episode_id`` and ``t`` (index of the first frame) int64 scalars.
    """

    def __init__(self, episodes: Sequence[Episode], history: int, frameskip: int, n_proprio: int | None = None) -> None:
        for name, value in (("history", history), ("frameskip", frameskip)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        self.history, self.frameskip = int(history), int(frameskip)
        self.span = self.history * self.frameskip  # steps from the first to the last kept frame
        self.episodes = list(episodes)
        self.n_proprio = n_proprio or 0
        self._index = [(e, t) for e, episode in enumerate(self.episodes) for t in range(episode.n_steps - self.span + 1)]
        if not self._index:
            longest = max((episode.n_steps for episode in self.episodes), default=0)
            raise ValueError(
                f"no episode is long enough for a window of history={history}, frameskip={frameskip}: a window spans "
                f"{self.span} steps ({self.history + 1} kept frames out of {self.span + 1}); the longest of the "
                f"{len(self.episodes)} selected episodes has {longest} steps. "
                "Lower history or frameskip, or collect longer episodes."
            )

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, index: int) -> dict[str, th.Tensor]:
        e, t = self._index[index]
        episode = self.episodes[e]
        kept = np.arange(t, t + self.span + 1, self.frameskip)
        # the frameskip actions between kept frames j and j + 1, concatenated
        actions = episode.actions[t : t + self.span].reshape(self.history, -1)
        return {
            "pixels": th.from_numpy(episode.pixels[kept]),
            "proprio": th.from_numpy(_proprio_of(episode, self.n_proprio)[kept]),
            "actions": th.from_numpy(np.array(actions)),
            "margin": th.from_numpy(episode.margin[kept]),
            "failure": th.from_numpy(episode.failure[kept]),
            "success": th.from_numpy(episode.success[kept]),
            "episode_id": th.tensor(episode.episode_id, dtype=th.int64),
            "t": th.tensor(t, dtype=th.int64),
        }


# ---------------------------------------------------------------------------------------------- splits
def split_episodes(episode_ids: Sequence[int], val_fraction: float = 0.2, seed: int = 0) -> tuple[list[int], list[int]]:
    """A random split of whole episodes into training and validation ids (never one episode on both sides).

    :param episode_ids: the ids to split, e.g. ``dataset.episode_ids``.
    :param val_fraction: share of episodes for validation, in ``(0, 1)``; at least one episode goes to each side.
    :param seed: seed of the shuffle.
    :return: ``(train_ids, val_ids)``, each sorted.
    """
    ids = [int(i) for i in episode_ids]
    if isinstance(val_fraction, bool) or not isinstance(val_fraction, int | float) or not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must be a number in (0, 1), got {val_fraction!r}")
    if len(set(ids)) != len(ids):
        raise ValueError(f"episode ids must be unique, got duplicates in {ids}")
    if len(ids) < 2:
        raise ValueError(f"a split needs at least 2 episodes (one per side), got {len(ids)}")
    n_val = min(max(round(val_fraction * len(ids)), 1), len(ids) - 1)
    order = np.random.default_rng(seed).permutation(len(ids))
    val = sorted(ids[i] for i in order[:n_val])
    train = sorted(ids[i] for i in order[n_val:])
    return train, val
