"""``sb3-hjsafe quickstart``, ``train`` and ``config``: training a critic, and a starting config for it."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from sb3_hjsafe.cli.common import add_gym_packages, key_value


def add_parsers(commands: Any) -> None:
    """Add this module's commands to ``sb3-hjsafe``'s subparsers."""
    quick = commands.add_parser("quickstart", help="train, shield and evaluate an image-based filter on the Dubins car")
    quick.add_argument("--output", default="runs/quickstart", help="output folder (default: runs/quickstart)")
    quick.add_argument("--n-timesteps", type=int, default=None, help="override the config's n_timesteps")
    quick.add_argument("--episodes", type=int, default=50, help="evaluation episodes (default: 50)")
    quick.add_argument("--tau", type=float, default=None, help="switching margin (default: chosen on validation episodes)")
    quick.add_argument("--seed", type=int, default=0, help="training seed (default: 0)")
    quick.add_argument(
        "--config", default=None, help="YAML with a sb3_hjsafe/DubinsCar-v0 entry (default: zoo_configs/hjdqn.yml)"
    )
    quick.add_argument("--threads", type=int, default=1, help="torch threads (default: 1; recorded in results.json)")
    tr = commands.add_parser("train", help="train an HJ safety critic from an rl-zoo-format YAML config")
    tr.add_argument("--algo", required=True, help="hjdqn or hjddpg")
    tr.add_argument("--env", required=True, help="gymnasium env id, e.g. sb3_hjsafe/DubinsCar-v0 or highway_env:highway-v0")
    add_gym_packages(tr)
    tr.add_argument("--config", default=None, help="YAML file (default: zoo_configs/<algo>.yml)")
    tr.add_argument("--n-timesteps", type=int, default=None)
    tr.add_argument(
        "--checkpoint-freq",
        type=int,
        default=10_000,
        help="environment steps between resume points (model, replay buffer, random states; default: 10000)",
    )
    tr.add_argument(
        "--save-replay-buffer",
        action="store_true",
        help="keep the final replay buffer as replay_buffer.pkl beside the model (as rl-zoo3's flag)",
    )
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--output", default=None, help="output folder (default: runs/<algo>/<env>)")
    tr.add_argument(
        "--hyperparams",
        type=key_value,
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="override hyperparameters, values in YAML syntax",
    )
    cf = commands.add_parser("config", help="write a starting config for an env id, read off its spaces and info")
    cf.add_argument("env", help="gymnasium env id")
    add_gym_packages(cf)
    cf.add_argument("--env-kwargs", type=key_value, nargs="*", default=[], metavar="KEY=VALUE", help="options of gym.make")
    cf.add_argument("--output", default=None, help="YAML file to write (default: print it)")


def _quickstart(args: argparse.Namespace) -> int:
    from sb3_hjsafe.quickstart import run_quickstart

    results = run_quickstart(
        args.output,
        n_timesteps=args.n_timesteps,
        n_episodes=args.episodes,
        tau=args.tau,
        seed=args.seed,
        threads=args.threads,
        config=args.config,
    )
    print((Path(args.output) / "report.md").read_text())
    print(json.dumps({k: results[k] for k in ("model", "brs_iou")}, indent=2))
    return 0


def _train(args: argparse.Namespace) -> int:
    from sb3_hjsafe.zoo.run import TrainingStopped, train

    output = args.output or f"runs/{args.algo.lower()}/{args.env.replace('/', '_')}"
    try:
        result = train(
            args.algo,
            args.env,
            output,
            config=args.config,
            n_timesteps=args.n_timesteps,
            seed=args.seed,
            overrides=dict(args.hyperparams),
            checkpoint_freq=args.checkpoint_freq,
            gym_packages=args.gym_packages,
            save_replay_buffer=args.save_replay_buffer,
        )
    except TrainingStopped as stop:
        print(f"sb3-hjsafe train: {stop} (the same command)", file=sys.stderr)
        return 130  # the shell's code for a run ended by a signal
    if result.resumed_from is not None:
        print(f"resumed from {result.resumed_from}")
    print(f"saved {result.model_path}")
    return 0


def _config(args: argparse.Namespace) -> int:
    from sb3_hjsafe.common.utils import write_text_atomic
    from sb3_hjsafe.envs import check_env_id
    from sb3_hjsafe.zoo.template import config_template

    check_env_id(args.env, args.gym_packages)
    text = config_template(args.env, dict(args.env_kwargs))
    if args.output is None:
        print(text, end="")
    elif Path(args.output).exists():
        raise FileExistsError(f"{args.output} exists: the config is not written over it (choose another --output)")
    else:
        write_text_atomic(Path(args.output), text)
        print(f"wrote {args.output}")
    return 0


#: command -> handler
HANDLERS = {"quickstart": _quickstart, "train": _train, "config": _config}
