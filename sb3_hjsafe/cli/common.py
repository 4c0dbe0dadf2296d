"""What several ``sb3-hjsafe`` commands share: option types, the saved agents a nominal may be, the nominal's mode."""

from __future__ import annotations

import argparse
import difflib
from typing import Any

import yaml

#: the algorithms a saved nominal agent may come from: Stable-Baselines3's and sb3-contrib's (installed with rl-zoo3)
NOMINAL_ALGOS = {
    **{name: ("stable_baselines3", name.upper()) for name in ("a2c", "ddpg", "dqn", "ppo", "sac", "td3")},
    **{name: ("sb3_contrib", name.upper()) for name in ("ars", "qrdqn", "tqc", "trpo")},
    "recurrentppo": ("sb3_contrib", "RecurrentPPO"),
}


NOMINAL_MODE_HELP = (
    "how the nominal acts: 'deterministic' (SB3's greedy action, the default), 'sampled' (drawn from its policy) or "
    "'epsilon:<rate>' (a uniform random action at that rate)"
)


def key_value(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected key=value, got {text!r}")
    key, value = text.split("=", 1)
    return key, yaml.safe_load(value)


def tau_option(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"tau must be a number or 'auto', got {text!r}") from None


def optional_key(text: str) -> str | None:
    return None if text.lower() == "none" else text


def add_gym_packages(command: argparse.ArgumentParser) -> None:
    command.add_argument(
        "--gym-packages",
        nargs="+",
        default=[],
        metavar="MODULE",
        help="modules to import first, which register their environments (e.g. highway_env)",
    )


def nominal_algo(algo: str | None, option: str) -> tuple[str, tuple[str, str]]:
    """The normalised name (``qr-dqn`` -> ``qrdqn``) and ``(module, class)`` of a saved agent's algorithm."""
    name = (algo or "").lower().replace("-", "").replace("_", "")
    if name not in NOMINAL_ALGOS:
        close = difflib.get_close_matches(name, list(NOMINAL_ALGOS), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"{option} {algo!r} is not one of {list(NOMINAL_ALGOS)}.{hint}")
    return name, NOMINAL_ALGOS[name]


def make_nominal(args: argparse.Namespace) -> Any:
    """``env -> agent``: the env's reference controller (``pid``) or the saved agent of ``args.nominal``."""
    if args.nominal == "pid":  # the package's reference controller of that environment
        from sb3_hjsafe.envs import reference_controller

        return reference_controller(args.env)
    import importlib

    name, (module_name, class_name) = nominal_algo(args.nominal_algo, "--nominal-algo")
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(f"--nominal-algo {name} needs {module_name}: pip install sb3-contrib") from error
    agent = getattr(module, class_name).load(args.nominal, device="cpu")
    return lambda env: agent


def keys_option(values: list[str] | None) -> str | list[str] | None:
    return values[0] if values is not None and len(values) == 1 else values
