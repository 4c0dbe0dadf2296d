"""Training runs that survive an interruption: resume points with the replay buffer, and one continuous log.

A *resume point* is what SB3 does not keep in a model file but a run needs to go on where it stopped:

* the model itself, as SB3 saves it (parameters, optimizers, step and update counts, schedules' progress, the
  margin source where it is saved with the model): the run's newest ``checkpoint_<steps>_steps.zip``, or
  ``stopped_<steps>_steps.zip`` where a stop was asked for between two checkpoints (a stop point is no checkpoint:
  it is not among the critics an evaluation chooses from, and it is removed once a later point supersedes it);
* the replay buffer (``save_replay_buffer``: every margin buffer the HJ models use, the compact latent and
  trunk-token ones included);
* the random states of Python, NumPy, torch and the model's action space (exploration, buffer sampling, action
  noise), which SB3 does not save. (HJDQN keeps DQN's count of steps, the phase of its target updates, through
  ``load`` itself.)

The three are written to temporary names and renamed, and ``resume.json``, which names them, is written last:
a process killed at any moment leaves the previous resume point whole and loses at most the steps since it. A
point is taken at the start of a rollout (SB3's ``_on_rollout_start``), where every collected transition is in
the buffer and every gradient step due for them is done, so a resumed run takes the same sequence of steps as an
uninterrupted one; only the environments are reset (as SB3's ``load`` does), and seeded anew from the step count
so that the resumed run does not replay the first episodes.
"""

from __future__ import annotations

import csv
import json
import os
import random
import signal
import sys
import threading
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import CSVOutputFormat, HumanOutputFormat, KVWriter, Logger

from sb3_hjsafe.common.utils import atomic_path, write_json_atomic

RESUME_FILE = "resume.json"
#: the model file prefix of a point taken where a stop was asked for (the checkpoints' is the callback's ``prefix``)
STOP_PREFIX = "stopped"
LOG_FILE = "progress.csv"
_STEP_COLUMN = "time/total_timesteps"


def random_states(model: BaseAlgorithm) -> dict[str, Any]:
    """The random states a training run draws from, as JSON-able values."""
    numpy_state: Any = np.random.get_state()
    states: dict[str, Any] = {
        "python": _listed(random.getstate()),
        "numpy": [numpy_state[0], numpy_state[1].tolist(), *numpy_state[2:]],
        "torch": th.get_rng_state().tolist(),
    }
    if th.cuda.is_available():
        states["torch_cuda"] = [state.tolist() for state in th.cuda.get_rng_state_all()]
    states["action_space"] = model.action_space.np_random.bit_generator.state
    return states


def set_random_states(model: BaseAlgorithm, states: dict[str, Any]) -> None:
    """Restore what :func:`random_states` returned."""
    random.setstate(_tupled(states["python"]))
    name, keys, *rest = states["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), *rest))  # type: ignore[arg-type]
    th.set_rng_state(th.tensor(states["torch"], dtype=th.uint8))
    if "torch_cuda" in states and th.cuda.is_available():
        th.cuda.set_rng_state_all([th.tensor(state, dtype=th.uint8) for state in states["torch_cuda"]])
    model.action_space.np_random.bit_generator.state = states["action_space"]


def save_resume_point(model: BaseAlgorithm, folder: str | Path, prefix: str = "checkpoint", stop: bool = False) -> Path:
    """Write ``model`` (``<prefix>_<steps>_steps.zip``), its replay buffer and its random states into ``folder``.

    :param stop: a point taken where a stop was asked for: its model is ``stopped_<steps>_steps.zip`` (no checkpoint),
        removed again when a later point supersedes it.
    :return: the path of ``resume.json``, which names the three and is written last.
    """
    folder = Path(folder)
    steps = model.num_timesteps
    model_path = folder / f"{STOP_PREFIX if stop else prefix}_{steps}_steps.zip"
    buffer_path = folder / f"replay_buffer_{steps}_steps.pkl"
    with atomic_path(model_path) as tmp:
        model.save(tmp)
    with atomic_path(buffer_path) as tmp:
        model.save_replay_buffer(tmp)  # type: ignore[attr-defined]
    previous = read_resume_point(folder)
    record = {
        "num_timesteps": steps,
        "model": model_path.name,
        "replay_buffer": buffer_path.name,
        "stop": stop,
        "random_states": random_states(model),
    }
    resume_file = write_json_atomic(folder / RESUME_FILE, record)
    if previous is not None:
        _remove_superseded(folder, previous, keep={model_path.name, buffer_path.name})
    return resume_file


def _remove_superseded(folder: Path, record: dict[str, Any], keep: Collection[str] = ()) -> None:
    """Remove an earlier point's replay buffer (one on disk: they are large) and its model where it was a stop point."""
    names = [record["replay_buffer"], *([record["model"]] if record.get("stop") else [])]
    for name in names:
        if name not in keep:
            (folder / name).unlink(missing_ok=True)


def read_resume_point(folder: str | Path) -> dict[str, Any] | None:
    """The record of ``folder``'s resume point, or ``None`` where there is none whole (its files present)."""
    folder = Path(folder)
    path = folder / RESUME_FILE
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as error:  # written atomically, so only a hand-edited file gets here
        raise ValueError(f"{path} is not a resume record ({error}); remove it to resume from the newest checkpoint") from error
    if not all((folder / record[key]).is_file() for key in ("model", "replay_buffer")):
        return None
    return record


def discard_resume_point(folder: str | Path) -> None:
    """Remove ``folder``'s resume record, its replay buffer and its stop point's model; the checkpoints stay."""
    record = read_resume_point(folder)
    (Path(folder) / RESUME_FILE).unlink(missing_ok=True)
    if record is not None:
        _remove_superseded(Path(folder), record)


def load_resume_point(cls: type[BaseAlgorithm], folder: str | Path, env: Any, device: str = "auto") -> BaseAlgorithm:
    """The model of ``folder``'s resume point on ``env``, with its replay buffer and random states.

    :param cls: the model's algorithm class.
    :param folder: a run's ``checkpoints`` folder.
    :param env: the (freshly made) environment to go on training on; it is reset, as SB3's ``load`` does.
    :param device: the device to load onto.
    """
    record = read_resume_point(folder)
    if record is None:
        raise FileNotFoundError(f"no resume point in {folder} (expected {RESUME_FILE} and the files it names)")
    folder = Path(folder)
    model = cls.load(folder / record["model"], env=env, device=device)
    model.load_replay_buffer(folder / record["replay_buffer"])  # type: ignore[attr-defined]
    set_random_states(model, record["random_states"])
    return model


class ResumePointCallback(BaseCallback):
    """Take a resume point every ``save_freq`` environment steps, and one where a stop was asked for.

    Points are taken at the start of a rollout (see the module's docstring). After :meth:`request_stop` (called by
    the SIGTERM / SIGINT handlers of :func:`stop_on_signals`), the next rollout start takes a point and the step
    after it ends ``learn``, unstored, so that nothing the point holds is lost; ``stopped_at`` is then that point's
    step count.

    :param save_freq: environment steps (summed over the envs) between two points.
    :param folder: where they go (a run's ``checkpoints``).
    :param prefix: the model files' name prefix (``<prefix>_<steps>_steps.zip``, as SB3's ``CheckpointCallback``).
    """

    def __init__(self, save_freq: int, folder: str | Path, prefix: str = "checkpoint", verbose: int = 0):
        super().__init__(verbose)
        if save_freq < 1:
            raise ValueError(f"save_freq must be a positive number of steps, got {save_freq}")
        self.save_freq = save_freq
        self.folder = Path(folder)
        self.prefix = prefix
        self.stop_requested = False
        self.stopped_at: int | None = None
        self._last_saved: int | None = None

    def _init_callback(self) -> None:
        # the model's count: the callback's own is 0 until its first step, which would make a resumed run's first
        # rollout start a checkpoint of the resume step
        self._last_saved = self.model.num_timesteps

    def _on_rollout_start(self) -> None:
        assert self._last_saved is not None
        due = self.num_timesteps // self.save_freq > self._last_saved // self.save_freq
        if (due or self.stop_requested) and self.stopped_at is None:
            self.take_point(stop=self.stop_requested and not due)
            if self.stop_requested:
                self.stopped_at = self.num_timesteps

    def take_point(self, stop: bool = False) -> None:
        """Write a resume point of the model now (:func:`save_resume_point`; ``stop``: a stop point, no checkpoint)."""
        save_resume_point(self.model, self.folder, self.prefix, stop=stop)
        self._last_saved = self.num_timesteps

    def _on_step(self) -> bool:
        return self.stopped_at is None

    def request_stop(self) -> None:
        self.stop_requested = True


@contextmanager
def stop_on_signals(callback: ResumePointCallback) -> Iterator[None]:
    """While inside, SIGTERM and SIGINT ask ``callback`` to stop the run (a second one stops it at once)."""

    def handler(signum: int, frame: Any) -> None:
        if callback.stop_requested:
            raise KeyboardInterrupt
        callback.request_stop()

    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    else:  # signal handlers can only be set from the main thread (a Ray worker's task may not be)
        previous = {}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


class ResumedCSVOutputFormat(CSVOutputFormat):
    """SB3's CSV log, continued: the rows an earlier part of the run wrote up to ``up_to_step`` are kept.

    Rows logged after the resume point (by a process killed before its next point) are dropped, so the file
    reads as one run whose step column only grows.

    :param filename: the log file (``progress.csv``).
    :param up_to_step: the resume point's step count; ``None`` starts a new file.
    """

    def __init__(self, filename: str | Path, up_to_step: int | None):
        kept = _rows_up_to(Path(filename), up_to_step) if up_to_step is not None else []
        with atomic_path(filename) as tmp:
            with open(tmp, "w", newline="") as handle:
                csv.writer(handle).writerows(kept)
        self.file = open(filename, "r+")  # SB3 rewrites the header in place when new keys appear
        self.file.seek(0, os.SEEK_END)
        self.keys: list[str] = list(kept[0]) if kept else []
        self.separator = ","
        self.quotechar = '"'


def _rows_up_to(path: Path, step: int) -> list[list[str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    if not rows or _STEP_COLUMN not in rows[0]:
        return rows[:1]
    column = rows[0].index(_STEP_COLUMN)
    return [rows[0], *(row for row in rows[1:] if row[column] == "" or float(row[column]) <= step)]


def run_logger(output_dir: str | Path, resumed_at: int | None, verbose: int = 0) -> Logger:
    """The logger of a training run: ``<output_dir>/progress.csv``, continued across resumes (and stdout if verbose)."""
    formats: list[KVWriter] = [ResumedCSVOutputFormat(Path(output_dir) / LOG_FILE, resumed_at)]
    if verbose >= 1:
        formats.append(HumanOutputFormat(sys.stdout))
    return Logger(str(output_dir), formats)


def _listed(value: Any) -> Any:
    return [_listed(item) for item in value] if isinstance(value, tuple | list) else value


def _tupled(value: Any) -> Any:
    return tuple(_tupled(item) for item in value) if isinstance(value, list) else value
