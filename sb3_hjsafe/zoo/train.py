"""Train HJ safety critics with rl-baselines3-zoo: ``python -m sb3_hjsafe.zoo.train --algo hjdqn --env ...``.

rl-zoo3 has no plugin hook: its ``ALGOS`` table is a plain dict, copied into its modules, and the ``--algo``
choices are fixed when its parser is built. This launcher adds ``hjdqn`` and ``hjddpg`` to every copy, makes
``--conf-file`` default to this package's ``zoo_configs/<algo>.yml``, and hands over to ``rl_zoo3.train``.
All of the zoo's options work (``--n-timesteps``, ``--hyperparams``, ``--eval-freq``, ``-f``, ...).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import sb3_hjsafe  # noqa: F401  (registers the environments)
from sb3_hjsafe.hj.algorithms import ALGOS
from sb3_hjsafe.zoo.config import config_path


def register_with_zoo() -> None:
    """Add the HJ algorithms to rl-zoo3's algorithm tables (idempotent)."""
    import rl_zoo3
    import rl_zoo3.exp_manager
    import rl_zoo3.train
    import rl_zoo3.utils

    for table in {
        id(t): t for t in (rl_zoo3.ALGOS, rl_zoo3.utils.ALGOS, rl_zoo3.train.ALGOS, rl_zoo3.exp_manager.ALGOS)
    }.values():
        table.update(ALGOS)


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--algo" in argv and not any(flag in argv for flag in ("-conf", "--conf-file")):
        algo = argv[argv.index("--algo") + 1]
        if algo in ALGOS:
            argv += ["--conf-file", str(config_path(algo))]
    register_with_zoo()
    import rl_zoo3.train

    sys.argv = ["rl_zoo3.train", *argv]
    rl_zoo3.train.train()


if __name__ == "__main__":
    main()
