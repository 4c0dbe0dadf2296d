"""How the command line reports a failure: the package's own checks in one line, anything else with where it arose.

The package's checks raise ``ValueError`` / ``TypeError`` with messages written for users (the bad value and the
valid choices): those are shown as they are. An exception raised inside a dependency (SB3, gymnasium, the user's
own env) is shown with its type, its message, the frame where it arose and the package's call that led there, and a
known fix where there is one; ``--debug`` (or ``SB3_HJSAFE_DEBUG=1``) prints the whole traceback instead.
"""

from __future__ import annotations

import os
import traceback
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parent
DEBUG_VARIABLE = "SB3_HJSAFE_DEBUG"

#: (words in a dependency's message, the fix): failures whose cause is known
KNOWN_FIXES = (
    (
        "Unexpected observation shape",
        "the model was trained on other observations: give the env the options it was trained with (--env-kwargs)",
    ),
)


def debug_requested(flag: bool = False) -> bool:
    """Whether to print whole tracebacks: ``--debug``, or ``SB3_HJSAFE_DEBUG`` set to anything but ``0`` or empty."""
    return flag or os.environ.get(DEBUG_VARIABLE, "0") not in ("", "0")


#: what the package's own checks raise, with messages written for users
USER_ERRORS = (ValueError, TypeError, OSError, ImportError, MemoryError, RuntimeError)


def describe(error: BaseException) -> str:
    """The lines that report ``error`` to a user of the command line (without a traceback)."""
    frames = traceback.extract_tb(error.__traceback__)
    if not frames or (_is_ours(frames[-1].filename) and isinstance(error, USER_ERRORS)):
        return str(error)  # the package's own check: its message names the bad value and the choices
    origin = frames[-1]
    ours = [frame for frame in frames if _is_ours(frame.filename)]
    lines = [f"{type(error).__name__}: {error}", f"  raised in {origin.filename}:{origin.lineno}, in {origin.name}"]
    if ours:
        lines.append(f"  called from sb3_hjsafe {_relative(ours[-1].filename)}:{ours[-1].lineno}, in {ours[-1].name}")
    lines += [f"  fix: {fix}" for words, fix in KNOWN_FIXES if words in str(error)]
    lines.append(f"  (the whole traceback: --debug, or {DEBUG_VARIABLE}=1)")
    return "\n".join(lines)


def _is_ours(filename: str) -> bool:
    return Path(filename).resolve().is_relative_to(PACKAGE_ROOT)


def _relative(filename: str) -> str:
    return str(Path(filename).resolve().relative_to(PACKAGE_ROOT))
