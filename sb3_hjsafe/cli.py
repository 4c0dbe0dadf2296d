"""The ``sb3-hjsafe`` command (also ``python -m sb3_hjsafe``): quickstart, train, evaluate, brs."""

from __future__ import annotations

import argparse
import difflib
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

#: SB3 algorithms a nominal agent may have been trained with.
NOMINAL_ALGOS = ("a2c", "ddpg", "dqn", "ppo", "sac", "td3")


def _key_value(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected key=value, got {text!r}")
    key, value = text.split("=", 1)
    return key, yaml.safe_load(value)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sb3-hjsafe", description="Latent HJ safety filters for Stable-Baselines3.")
    commands = parser.add_subparsers(dest="command", required=True)

    quick = commands.add_parser("quickstart", help="train, shield and evaluate an image-based filter on the Dubins car")
    quick.add_argument("--output", default="runs/quickstart", help="output folder (default: runs/quickstart)")
    quick.add_argument("--n-timesteps", type=int, default=None, help="override the config's n_timesteps")
    quick.add_argument("--episodes", type=int, default=50, help="evaluation episodes (default: 50)")
    quick.add_argument("--tau", type=float, default=None, help="switching margin (default: chosen on validation episodes)")

    tr = commands.add_parser("train", help="train an HJ safety critic from an rl-zoo-format YAML config")
    tr.add_argument("--algo", required=True, help="hjdqn or hjddpg")
    tr.add_argument("--env", required=True, help="gymnasium env id, e.g. sb3_hjsafe/DubinsCar-v0")
    tr.add_argument("--config", default=None, help="YAML file (default: zoo_configs/<algo>.yml)")
    tr.add_argument("--n-timesteps", type=int, default=None)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--output", default=None, help="output folder (default: runs/<algo>/<env>)")
    tr.add_argument(
        "--hyperparams",
        type=_key_value,
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="override hyperparameters, values in YAML syntax",
    )

    ev = commands.add_parser("evaluate", help="closed-loop evaluation with and without the shield")
    ev.add_argument("--model", required=True, help="saved HJDQN/HJDDPG model (.zip)")
    ev.add_argument("--env", required=True)
    ev.add_argument("--nominal", default="pid", help="'pid' (Dubins reference controller) or a saved SB3 agent (.zip)")
    ev.add_argument("--nominal-algo", default=None, help=f"algorithm of the saved nominal agent: {list(NOMINAL_ALGOS)}")
    ev.add_argument("--tau", type=float, default=0.0)
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--seed", type=int, default=10_000)
    ev.add_argument("--max-steps", type=int, default=500)
    ev.add_argument(
        "--env-kwargs",
        type=_key_value,
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="environment options, e.g. image_size=128 (the model's training size)",
    )
    ev.add_argument("--output", default=None, help="folder for evaluation.json and evaluation.md (default: beside the model)")

    brs = commands.add_parser("brs", help="learned vs ground-truth BRS of a Dubins safety critic")
    brs.add_argument("--model", required=True)
    brs.add_argument("--theta", type=float, default=0.0)
    brs.add_argument("--output", default=None, help="figure path (default: brs.png beside the model)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return {"quickstart": _quickstart, "train": _train, "evaluate": _evaluate, "brs": _brs}[args.command](args)
    except (ValueError, TypeError, FileNotFoundError) as error:
        print(f"sb3-hjsafe {args.command}: error: {error}", file=sys.stderr)
        return 2


def _quickstart(args: argparse.Namespace) -> int:
    from sb3_hjsafe.quickstart import run_quickstart

    results = run_quickstart(args.output, n_timesteps=args.n_timesteps, n_episodes=args.episodes, tau=args.tau)
    print((Path(args.output) / "report.md").read_text())
    print(json.dumps({k: results[k] for k in ("model", "brs_iou")}, indent=2))
    return 0


def _train(args: argparse.Namespace) -> int:
    from sb3_hjsafe.zoo.run import train

    output = args.output or f"runs/{args.algo.lower()}/{args.env.replace('/', '_')}"
    result = train(
        args.algo,
        args.env,
        output,
        config=args.config,
        n_timesteps=args.n_timesteps,
        seed=args.seed,
        overrides=dict(args.hyperparams),
    )
    print(f"saved {result.model_path}")
    return 0


def _make_nominal(args: argparse.Namespace) -> Any:
    from sb3_hjsafe.envs import DubinsPID

    if args.nominal == "pid":
        return DubinsPID
    import stable_baselines3

    name = (args.nominal_algo or "").lower()
    if name not in NOMINAL_ALGOS:
        close = difflib.get_close_matches(name, NOMINAL_ALGOS, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"--nominal-algo {args.nominal_algo!r} is not one of {list(NOMINAL_ALGOS)}.{hint}")
    agent = getattr(stable_baselines3, name.upper()).load(args.nominal, device="cpu")
    return lambda env: agent


def _evaluate(args: argparse.Namespace) -> int:
    import gymnasium as gym

    from sb3_hjsafe.common.algorithms import load_safety_model
    from sb3_hjsafe.common.utils import write_json_atomic, write_text_atomic
    from sb3_hjsafe.envs import check_env_id
    from sb3_hjsafe.eval.closed_loop import compare_with_and_without_shield, markdown_table

    check_env_id(args.env)
    model = load_safety_model(args.model, device="cpu")
    make_nominal = _make_nominal(args)
    report = compare_with_and_without_shield(
        lambda: gym.make(args.env, **{"terminate_on_failure": False, **dict(args.env_kwargs)}),
        make_nominal,
        model,
        tau=args.tau,
        n_episodes=args.episodes,
        seed=args.seed,
        max_steps=args.max_steps,
    )
    output = Path(args.output) if args.output else Path(args.model).parent
    write_json_atomic(output / "evaluation.json", report)
    table = markdown_table(report)
    write_text_atomic(output / "evaluation.md", table)
    print(table)
    return 0


def _brs(args: argparse.Namespace) -> int:
    from sb3_hjsafe.common.algorithms import load_safety_model
    from sb3_hjsafe.envs import DubinsCarEnv
    from sb3_hjsafe.eval.brs import brs_comparison, dubins_options_of

    model = load_safety_model(args.model, device="cpu")
    figure = Path(args.output) if args.output else Path(args.model).parent / "brs.png"
    metrics = brs_comparison(model, DubinsCarEnv(**dubins_options_of(model)), figure_path=figure, theta=args.theta)
    print(json.dumps(metrics, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
