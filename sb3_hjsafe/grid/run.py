"""Run a grid's steps: in this process's machine one after another, or as Ray tasks on a local or remote cluster.

Every step is an ``sb3-hjsafe`` command run in a child process (``python -m sb3_hjsafe ...``), its output in
``logs/<step>.log``. A step that finished leaves ``.done/<step>.json``; a re-run skips it. A step that was
interrupted runs again, and resumes: training from its newest checkpoint, collection from the episodes on disk.
With Ray, steps whose needs are met run at once as tasks, each declaring the grid's ``resources`` (CPUs, GPUs).
"""

from __future__ import annotations

import fcntl
import fnmatch
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tqdm import tqdm

from sb3_hjsafe.common.utils import write_json_atomic, write_text_atomic
from sb3_hjsafe.grid.plan import Plan, Step, plan_grid
from sb3_hjsafe.grid.spec import GridSpec

BACKENDS = ("local", "ray")


class GridStepError(RuntimeError):
    """A step's command failed: the message names the step, its command and its log."""


def done_file(output: Path, step: Step) -> Path:
    return output / ".done" / f"{step.name.replace('/', '__')}.json"


def log_file(output: Path, step: Step) -> Path:
    return output / "logs" / f"{step.name.replace('/', '__')}.log"


@contextmanager
def step_lock(path: Path, argv: Sequence[str]) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` while a step runs: two grid processes on one folder (``--only`` lets a
    user start several) never run the same step at once. Released when the process ends, however it ends."""
    handle = open(path, "a")
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise GridStepError(
                f"another process is running this step (it holds {path}): sb3-hjsafe {' '.join(argv)}; run the grid "
                "again once it has finished, or give the other process other steps (--only)"
            ) from None
        yield
    finally:
        handle.close()


def run_step(
    argv: Sequence[str], log: str, done: str, cell: dict[str, Any] | None, folder: str, cwd: str | None = None
) -> float:
    """Run one ``sb3-hjsafe`` command in a child process; mark it done when it succeeds.

    A step found done once its lock is held (another grid process on the folder finished it) is not run again: 0 s.

    A module-level function so that Ray can ship it to a worker. ``cwd``: the folder the grid was started in, where
    the grid file's relative paths (configs) are read, when the worker has it. Returns the seconds it took.
    """
    start = time.time()
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with step_lock(Path(log).with_suffix(".lock"), argv):
        # Another grid process on this folder may have finished the step since this one listed what to run: its
        # results and log stay as they are.
        if Path(done).is_file():
            return 0.0
        with open(log, "w") as handle:
            handle.write("sb3-hjsafe " + " ".join(argv) + "\n")
            handle.flush()
            where = cwd if cwd is not None and Path(cwd).is_dir() else None
            command = [sys.executable, "-m", "sb3_hjsafe", *argv]
            returncode = run_child(command, handle, where)
    if returncode != 0:
        tail = Path(log).read_text().splitlines()[-5:]
        # 130: a training stopped by SIGTERM / SIGINT at a resume point (sb3-hjsafe train's exit code for it)
        how = "stopped by a signal, with a resume point" if returncode == 130 else f"failed (exit {returncode})"
        raise GridStepError(f"step {how}: sb3-hjsafe {' '.join(argv)}\nlog {log}:\n" + "\n".join(tail))
    seconds = time.time() - start
    record: dict[str, Any] = {"argv": list(argv), "seconds": seconds, "finished": time.strftime("%Y-%m-%d %H:%M:%S")}
    if cell is not None and folder:
        cell_record = {key: value for key, value in cell.items() if key != "mode"}
        resumed = resumed_from_steps(Path(folder))
        if resumed:  # the training spanned several processes: say from which steps it went on
            cell_record["resumed_from_steps"] = resumed
        write_json_atomic(Path(folder) / "cell.json", cell_record)
    write_json_atomic(done, record)
    return seconds


def run_child(command: list[str], handle: Any, cwd: str | None) -> int:
    """Run a step's process to its end; its exit code.

    A SIGTERM to the grid process (``kill``, a scheduler's stop) is passed on to the step's process, so that a stopped
    grid leaves nothing running on in its cell (a training then stops at a resume point, and a re-run of the grid
    resumes it rather than starting a second training beside an orphan). Only the main thread can take signals:
    elsewhere (a Ray worker) the step runs as it is.
    """
    child = subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT, cwd=cwd)
    forwarding = threading.current_thread() is threading.main_thread()
    if forwarding:
        previous = signal.signal(signal.SIGTERM, lambda signum, frame: child.send_signal(signum))
    try:
        return child.wait()
    finally:
        if forwarding:
            signal.signal(signal.SIGTERM, previous)
        if child.poll() is None:  # the grid process itself is going (an error, Ctrl-C): its step goes with it
            child.terminate()
            child.wait()


def resumed_from_steps(folder: Path) -> list[int]:
    """The steps a cell's training was resumed from (its ``training.json``), in order; ``[]`` for one run whole."""
    from sb3_hjsafe.zoo.run import training_parts

    return [part["start_step"] for part in training_parts(folder)[1:]]


def run_grid(
    spec: GridSpec,
    output: str | Path,
    backend: str = "local",
    address: str | None = None,
    progress_bar: bool = True,
    echo: Callable[[str], None] = print,
    only: Sequence[str] = (),
) -> Plan:
    """Run every step of the grid not yet done, in dependency order.

    :param spec: the checked grid (:func:`~sb3_hjsafe.grid.spec.load_grid`).
    :param output: the grid's folder (a copy of the grid file is kept there as ``grid.yml``).
    :param backend: ``"local"`` (steps one after another here) or ``"ray"``.
    :param address: with ``"ray"``: the cluster to join (``ray.init(address=...)``); ``None`` starts a local one.
    :param only: shell patterns (``fnmatch``) of the steps to run, matched against a step's name
        (``train/dinov2_cls-frozen-seed0``, ``evaluate/dinov2_cls-frozen-seed0/critic``) or its cell's part
        (``dinov2_cls-frozen-seed0``); the steps they need that are not done run too. Empty: every step.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown grid backend {backend!r}; valid backends: {list(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ValueError("--address names a Ray cluster: it needs --backend ray")
    output = Path(output).resolve()  # the steps' paths hold wherever a Ray worker starts
    plan = plan_grid(spec, output)
    _keep_grid_file(spec, output)
    for reason in plan.skipped:
        echo(f"left out: {reason}")
    pending = [step for step in plan.steps if not done_file(output, step).is_file()]
    if only:
        pending = selected_steps(pending, only)
        echo(f"--only {' '.join(only)}: {len(pending)} steps to run")
    if len(pending) < len(plan.steps) and not only:
        echo(f"{len(plan.steps) - len(pending)} of {len(plan.steps)} steps already done: skipped")
    bar = tqdm(total=len(pending), desc="grid steps", unit="step", disable=not progress_bar or not pending)
    try:
        if backend == "local":
            for step in pending:
                bar.set_postfix_str(step.name)
                run_step(*_arguments(step, output))
                bar.update()
        else:
            _run_ray(pending, output, spec.resources, address, bar)
    finally:
        bar.close()
    return plan


def selected_steps(pending: list[Step], patterns: Sequence[str]) -> list[Step]:
    """The pending steps that match one of ``patterns`` (see :func:`run_grid`), with the pending steps they need."""
    by_name = {step.name: step for step in pending}

    def matches(name: str) -> bool:
        cell = name.split("/")[1] if "/" in name else name
        return any(fnmatch.fnmatchcase(name, p) or fnmatch.fnmatchcase(cell, p) for p in patterns)

    chosen = {name for name in by_name if matches(name)}
    frontier = list(chosen)
    while frontier:  # what a chosen step needs, and is not done, runs too
        for need in by_name[frontier.pop()].needs:
            if need in by_name and need not in chosen:
                chosen.add(need)
                frontier.append(need)
    if not chosen:
        raise ValueError(f"--only {list(patterns)} matches no pending step; pending: {sorted(by_name)[:8]} ...")
    return [step for step in pending if step.name in chosen]


def _arguments(step: Step, output: Path) -> tuple[Any, ...]:
    return step.argv, str(log_file(output, step)), str(done_file(output, step)), step.cell, step.folder, os.getcwd()


def _run_ray(pending: list[Step], output: Path, resources: dict[str, float], address: str | None, bar: tqdm) -> None:
    try:
        import ray
    except ImportError as error:
        raise ImportError("the Ray backend needs ray: pip install 'sb3_hjsafe[dist]'") from error
    started_here = not ray.is_initialized()
    if started_here:
        # Workers must import this package as this process does: from its source folder too.
        source = str(Path(__file__).resolve().parents[2])
        runtime_env = {"env_vars": {"PYTHONPATH": os.pathsep.join(filter(None, [source, os.environ.get("PYTHONPATH")]))}}
        ray.init(address=address, runtime_env=runtime_env, include_dashboard=False, log_to_driver=False)
    remote = ray.remote(run_step).options(num_cpus=resources["cpus"], num_gpus=resources["gpus"], max_retries=0)
    done: set[str] = set()  # steps finished in this run; those done before are not pending
    waiting = {step.name: step for step in pending}
    pending_names = set(waiting)
    running: dict[Any, Step] = {}
    try:
        while waiting or running:
            ready = [s for s in waiting.values() if all(n in done or n not in pending_names for n in s.needs)]
            for step in ready:
                running[remote.remote(*_arguments(step, output))] = step
                del waiting[step.name]
            if not running:
                raise GridStepError(f"steps wait for steps that never run: {sorted(waiting)}")
            finished, _ = ray.wait(list(running), num_returns=1)
            step = running.pop(finished[0])
            try:
                ray.get(finished[0])
            except ray.exceptions.RayTaskError as error:
                raise GridStepError(str(error.cause) if error.cause is not None else str(error)) from error
            done.add(step.name)
            bar.set_postfix_str(step.name)
            bar.update()
    finally:
        for ref in running:
            ray.cancel(ref, force=True)
        if started_here:
            ray.shutdown()


def _keep_grid_file(spec: GridSpec, output: Path) -> None:
    """A copy of the grid beside its results, so that ``report`` knows what was asked; another grid is refused."""
    import yaml

    copy = output / "grid.yml"
    text = yaml.safe_dump(spec.raw, sort_keys=False)
    if copy.is_file() and _measured(yaml.safe_load(copy.read_text())) != _measured(spec.raw):
        raise ValueError(
            f"{output} holds another grid ({copy} differs from {spec.source} in what it measures): use another "
            "--output, or remove the folder"
        )
    write_text_atomic(copy, text)


#: grid fields that say how the grid runs, not what it measures: a grid that changes only these goes on in its folder
HOW_IT_RUNS = {("resources",), ("evaluate", "validation_side_by_side")}


def _measured(raw: dict[str, Any]) -> dict[str, Any]:
    """``raw`` without the fields of :data:`HOW_IT_RUNS`."""
    measured = {key: value for key, value in raw.items() if (key,) not in HOW_IT_RUNS}
    for section, field in (path for path in HOW_IT_RUNS if len(path) == 2):
        if isinstance(measured.get(section), dict):
            measured[section] = {key: value for key, value in measured[section].items() if key != field}
    return measured


def grid_status(spec: GridSpec, output: str | Path) -> dict[str, Any]:
    """Which steps are done, for ``sb3-hjsafe grid --dry-run``."""
    output = Path(output).resolve()
    plan = plan_grid(spec, output)
    return {
        "steps": [
            {"name": s.name, "done": done_file(output, s).is_file(), "command": "sb3-hjsafe " + " ".join(s.argv)}
            for s in plan.steps
        ],
        "left_out": plan.skipped,
    }
