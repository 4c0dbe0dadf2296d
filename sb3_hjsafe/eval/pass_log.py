"""The validation passes of one evaluation, kept in a file as each ends, so that a stopped evaluation resumes.

Choosing a critic among a run's checkpoints and its tau drives every pair (critic, tau) through the validation
episodes: for a vision critic on a CPU that is hours, longer than a machine may be held. :class:`PassLog` writes
each pass's summary atomically the moment it ends; :func:`~sb3_hjsafe.eval.closed_loop.select_critic` (and
:func:`~sb3_hjsafe.eval.under_protocol.tradeoff_under`, for its test passes too) reads a pass back instead of running
it again. A log belongs to one evaluation: its ``context`` (the protocol and rule, the
critics' files, anything else that decides the episodes) is stored with it, and a log whose context differs is
started afresh rather than mixed with passes of another evaluation. The episodes are seeded, so a pass read back
equals the pass a fresh run would have made.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from sb3_hjsafe.common.utils import write_json_atomic

#: the pass of the nominal policy alone (the reference every pair is judged against)
NOMINAL = "nominal alone"


class PassLog:
    """Validation passes by name (``"<critic>, tau=<tau>"``, or :data:`NOMINAL`), in ``path``.

    :param path: the log's JSON file (an evaluation writes it beside its results file).
    :param context: what decides the passes (JSON-serialisable); a stored log with another context is discarded.
    """

    def __init__(self, path: str | Path, context: dict[str, Any]) -> None:
        self.path = Path(path)
        self.context = json.loads(json.dumps(context, sort_keys=True, default=str))
        self.passes: dict[str, dict[str, Any]] = {}
        self.discarded: str | None = None  # why a stored log was not used, for the caller to say
        if self.path.exists():
            self._read()
        #: how many passes were read back from an earlier, stopped run of this evaluation
        self.resumed = len(self.passes)

    def _read(self) -> None:
        try:
            stored = json.loads(self.path.read_text())
        except (OSError, ValueError) as error:
            self.discarded = f"{self.path} is unreadable ({error})"
            return
        if not isinstance(stored, dict) or stored.get("context") != self.context:
            self.discarded = f"{self.path} was written by another evaluation (its protocol, rule or critics differ)"
            return
        self.passes = dict(stored.get("passes", {}))

    @staticmethod
    def key(critic: str, tau: float) -> str:
        return f"{critic}, tau={float(tau)!r}"

    def get(self, name: str) -> dict[str, Any] | None:
        """The stored summary of pass ``name``, or ``None`` where it has not run."""
        return self.passes.get(name)

    def put(self, name: str, summary: dict[str, Any]) -> None:
        """Keep pass ``name``'s summary, on disk at once."""
        self.passes[name] = summary
        write_json_atomic(self.path, {"context": self.context, "passes": self.passes})

    def remove(self) -> None:
        """Delete the file: the evaluation it served has written its results."""
        self.path.unlink(missing_ok=True)

    def __len__(self) -> int:
        return len(self.passes)


__all__ = ["NOMINAL", "PassLog"]
