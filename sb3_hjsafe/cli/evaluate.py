"""``sb3-hjsafe evaluate``: the closed-loop evaluation, under a protocol and a shield rule."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from sb3_hjsafe.cli.common import (
    NOMINAL_ALGOS,
    NOMINAL_MODE_HELP,
    add_gym_packages,
    key_value,
    make_nominal,
    optional_key,
    tau_option,
)
from sb3_hjsafe.eval.from_args import option_defaults
from sb3_hjsafe.eval.protocol import STARTS, TEST_EPISODES, TEST_SEED, VALIDATION_EPISODES, VALIDATION_SEED


def add_parsers(commands: Any) -> None:
    """Add this module's commands to ``sb3-hjsafe``'s subparsers."""
    ev = commands.add_parser("evaluate", help="closed-loop evaluation with and without the shield")
    ev.add_argument("--model", required=True, help="saved HJDQN/HJDDPG model (.zip)")
    ev.add_argument("--env", required=True, help="gymnasium env id (see train --env)")
    add_gym_packages(ev)
    ev.add_argument("--failure-key", help="the info key that flags a failure (default: failure)")
    ev.add_argument(
        "--success-key",
        type=optional_key,
        help="the info key that flags task success, or 'none' where the env has none (default: success)",
    )
    ev.add_argument(
        "--nominal",
        default="pid",
        help="'pid' (the env's reference controller: Dubins, HighwayFollow, CarGoal) or a saved SB3 agent (.zip)",
    )
    ev.add_argument("--nominal-algo", default=None, help=f"algorithm of the saved nominal agent: {list(NOMINAL_ALGOS)}")
    ev.add_argument("--nominal-mode", default="deterministic", help=NOMINAL_MODE_HELP + "; recorded in the results file")
    ev.add_argument("--nominal-keys", nargs="+", default=None, metavar="KEY", help="Dict observation keys of the agent")
    ev.add_argument("--critic-keys", nargs="+", default=None, metavar="KEY", help="Dict observation keys of the critic")
    ev.add_argument(
        "--tau",
        type=tau_option,
        default=0.0,
        help="switching margin, or 'auto': chosen on validation episodes (--validation-seed)",
    )
    ev.add_argument(
        "--protocol",
        default=None,
        metavar="FILE",
        help="the evaluation protocol as a YAML file (zoo_configs/protocols/): seeds, counts, starts, the tau choice, "
        "the nominal's mode, the info keys; its options may then not be given here too. The results file records "
        "the file and its SHA-256",
    )
    ev.add_argument(
        "--rule",
        default=None,
        metavar="FILE",
        help="the shield rule as a YAML file (zoo_configs/rules/): tau, mode, fallback, rescale_gaps, world model, keys",
    )
    ev.add_argument("--validation-seed", type=int, default=VALIDATION_SEED, help="first seed of the episodes that choose tau")
    ev.add_argument(
        "--validation-episodes",
        type=int,
        default=VALIDATION_EPISODES,
        help=f"episodes that choose tau (default: {VALIDATION_EPISODES})",
    )
    ev.add_argument(
        "--validation-side-by-side",
        type=int,
        default=1,
        metavar="N",
        help="with --tau auto: run N validation episodes at a time, each in its own env, the critic deciding for all "
        "in one batch (the same episodes, faster for a vision backbone; default 1)",
    )
    ev.add_argument(
        "--tau-candidates",
        type=float,
        nargs="+",
        default=None,
        metavar="TAU",
        help="the values --tau auto chooses from, in the critic's units (default: closed_loop.TAU_CANDIDATES, 0 to 0.3); "
        "a margin of another scale (a failure classifier's h) needs its own",
    )
    ev.add_argument(
        "--tau-criterion",
        help="what a tau chosen by --tau auto keeps of the nominal's performance: success_rate, successes (per "
        "episode: goals reached), return, speed (the mean of info['speed']); auto (default): the success rate "
        "where the env reports one, else the return",
    )
    ev.add_argument(
        "--tau-tolerance",
        type=float,
        help="the share of that performance a chosen tau keeps (default: 0.9)",
    )
    ev.add_argument(
        "--checkpoints",
        action="store_true",
        help="with --tau auto: choose the critic too, among the model's run checkpoints (its folder's checkpoints/) "
        "and the model itself, by the same rule on the same validation episodes",
    )
    ev.add_argument("--mode", default="critic", help="switching rule: 'critic' or 'lookahead' (needs --world-model)")
    ev.add_argument("--world-model", default=None, help="trained world model folder (mode 'lookahead')")
    ev.add_argument(
        "--fallback",
        choices=("safest", "preferred"),
        default=None,
        help="what replaces a rejected action: the critic's safest (default) or the agent's favourite among those the "
        "critic passes (needs an SB3 agent with Discrete actions)",
    )
    ev.add_argument(
        "--rescale-gaps",
        action="store_true",
        help="undo the widened gaps of a critic trained with advantage learning before the switch (critic mode)",
    )
    ev.add_argument("--episodes", type=int, default=TEST_EPISODES, help=f"test episodes (default: {TEST_EPISODES})")
    ev.add_argument("--seed", type=int, default=TEST_SEED, help=f"first test seed (default: {TEST_SEED})")
    ev.add_argument(
        "--starts",
        choices=STARTS,
        help="'recoverable': starts outside the true BRS (Dubins cars only, solved on a grid first); 'all': the env's "
        "own starts; 'auto' (default): recoverable for the Dubins cars, all elsewhere",
    )
    ev.add_argument("--max-steps", type=int, help="cut episodes after this many steps (default: 500)")
    ev.add_argument(
        "--env-kwargs",
        type=key_value,
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="environment options, e.g. image_size=128 (the model's training size)",
    )
    ev.add_argument("--output", default=None, help="folder for evaluation[_lookahead].json/.md (default: beside the model)")
    # the protocol's and rule's own defaults, in one place: what --protocol / --rule files are checked against
    ev.set_defaults(**option_defaults())


def _evaluate(args: argparse.Namespace) -> int:
    import gymnasium as gym

    from sb3_hjsafe.common.utils import write_json_atomic, write_text_atomic
    from sb3_hjsafe.envs import check_env_id
    from sb3_hjsafe.eval.closed_loop import markdown_table
    from sb3_hjsafe.eval.from_args import protocol_and_rule
    from sb3_hjsafe.eval.under_protocol import evaluate_under
    from sb3_hjsafe.hj.algorithms import load_safety_model
    from sb3_hjsafe.zoo.run import evaluation_env_kwargs, run_critics

    protocol, rule = protocol_and_rule(args)  # both checked before anything is loaded or run
    _check_side_by_side(args, rule.tau)
    check_env_id(args.env, args.gym_packages)
    starts = _starts(protocol.starts, args.env)
    model = load_safety_model(args.model, device="cpu")
    world_model = None
    if rule.world_model is not None:
        from sb3_hjsafe.world_model import LatentWorldModel

        world_model = LatentWorldModel.load(rule.world_model).eval()

    env_kwargs = evaluation_env_kwargs(args.model, args.env, protocol.env_kwargs, dict(args.env_kwargs), announce=True)

    def make_env() -> gym.Env:
        return gym.make(args.env, **env_kwargs)

    if starts == "recoverable":
        from sb3_hjsafe.eval.starts import RecoverableStarts

        print("episodes start outside the true BRS (--starts recoverable): solving it on a grid first")
        ordinary_env = make_env
        probe = RecoverableStarts(ordinary_env())  # solves the BRS once, for the validation and the test episodes
        truth = probe.truth
        probe.close()

        def make_env() -> gym.Env:
            return RecoverableStarts(ordinary_env(), truth)

    critics = run_critics(args.model) if protocol.checkpoints else {"final": model}
    files = {"protocol": args.protocol, "rule": args.rule}
    output = Path(args.output) if args.output else Path(args.model).parent
    name = rule.output_name(protocol)
    log = _pass_log(output / f"{name}.passes.json", args, protocol, rule, env_kwargs, starts)
    report = evaluate_under(
        protocol, rule, make_env, make_nominal(args), critics, world_model, files, args.validation_side_by_side, log=log
    )
    for warning in _low_nominal_warnings(report["tau_validation"], protocol.tau_tolerance):
        print(f"warning: {warning}", file=sys.stderr)
    report["starts"] = starts
    report["env_kwargs"] = env_kwargs
    if log.resumed:  # the results file says the run was resumed, and how much of it was read back
        report["validation_passes_resumed"] = log.resumed
    write_json_atomic(output / f"{name}.json", report)
    table = markdown_table(report)
    write_text_atomic(output / f"{name}.md", table)
    log.remove()
    print(table)
    return 0


def _pass_log(path: Path, args: argparse.Namespace, protocol: Any, rule: Any, env_kwargs: dict[str, Any], starts: str) -> Any:
    """The log of this evaluation's validation passes (a stopped run resumes from it), for exactly these critic
    files, nominal, protocol, rule and environment: a log of any other evaluation is started afresh."""
    from sb3_hjsafe.common.utils import sha256_file
    from sb3_hjsafe.eval.pass_log import PassLog
    from sb3_hjsafe.zoo.run import critic_digests

    nominal = Path(args.nominal) if args.nominal and Path(args.nominal).is_file() else None
    context = {
        "env": args.env,
        "env_kwargs": env_kwargs,
        "starts": starts,
        "protocol": protocol.to_dict(),
        "rule": rule.to_dict(),
        "side_by_side": args.validation_side_by_side,
        "critics": critic_digests(args.model, protocol.checkpoints),
        "nominal": {"name": args.nominal, "algo": args.nominal_algo, "sha256": nominal and sha256_file(nominal)},
    }
    log = PassLog(path, context)
    if log.discarded:
        print(f"validation passes start afresh: {log.discarded}")
    elif log.resumed:
        print(f"resuming the validation: {log.resumed} passes read back from {path}")
    return log


def _check_side_by_side(args: argparse.Namespace, tau: float | str) -> None:
    """``--validation-side-by-side``: how the validation episodes run, so only where there are some."""
    if args.validation_side_by_side < 1:
        got = args.validation_side_by_side
        raise ValueError(f"--validation-side-by-side must be a number of episodes, at least 1; got {got}")
    if args.validation_side_by_side != 1 and tau != "auto":
        raise ValueError(f"--validation-side-by-side needs --tau auto (got --tau {tau}): it runs the validation episodes")


def _low_nominal_warnings(validation: list[dict[str, Any]], tolerance: float) -> list[str]:
    """What ``--tau auto`` should say when the nominal's own value of the kept quantity is too low to mean anything."""
    if not validation:
        return []
    warnings = []
    for key, value in validation[0].items():
        if key.startswith("nominal_") and isinstance(value, int | float) and value <= 0.05:
            warnings.append(
                f"--tau auto keeps {tolerance:g} of the nominal's own {key.removeprefix('nominal_')}, which is {value:g} on "
                "the validation episodes: every tau keeps that, so tau was chosen on violations alone (check the "
                "nominal: its mode, --nominal-mode sampled for a stochastic agent, or --tau-criterion)"
            )
    return warnings


def _starts(starts: str, env_id: str) -> str:
    """The start set an evaluation uses: recoverable starts exist where the true BRS can be solved (the Dubins cars)."""
    import gymnasium as gym

    dubins = gym.spec(env_id).entry_point == "sb3_hjsafe.envs.dubins:DubinsCarEnv"  # both Dubins ids, no other
    if starts == "auto":
        return "recoverable" if dubins else "all"
    if starts == "recoverable" and not dubins:
        raise ValueError(
            f"--starts recoverable needs a true BRS, solved for the sb3_hjsafe Dubins cars only; "
            f"evaluate {env_id} with --starts all"
        )
    return starts


#: command -> handler
HANDLERS = {"evaluate": _evaluate}
