"""The ``sb3-hjsafe`` command (also ``python -m sb3_hjsafe``): quickstart, train, evaluate, shield, report,
probe-report, brs, collect, train-classifier, train-wm."""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from sb3_hjsafe.cli_errors import DEBUG_VARIABLE, debug_requested, describe
from sb3_hjsafe.eval.protocol import STARTS, TEST_EPISODES, TEST_SEED, VALIDATION_EPISODES, VALIDATION_SEED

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


def _key_value(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected key=value, got {text!r}")
    key, value = text.split("=", 1)
    return key, yaml.safe_load(value)


def _tau(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"tau must be a number or 'auto', got {text!r}") from None


def _optional_key(text: str) -> str | None:
    return None if text.lower() == "none" else text


def _add_gym_packages(command: argparse.ArgumentParser) -> None:
    command.add_argument(
        "--gym-packages",
        nargs="+",
        default=[],
        metavar="MODULE",
        help="modules to import first, which register their environments (e.g. highway_env)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sb3-hjsafe", description="Latent HJ safety filters for Stable-Baselines3.")
    parser.add_argument(
        "--debug", action="store_true", help=f"print the whole traceback of a failure (or set {DEBUG_VARIABLE}=1)"
    )
    commands = parser.add_subparsers(dest="command", required=True)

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
    _add_gym_packages(tr)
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
        type=_key_value,
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="override hyperparameters, values in YAML syntax",
    )

    cf = commands.add_parser("config", help="write a starting config for an env id, read off its spaces and info")
    cf.add_argument("env", help="gymnasium env id")
    _add_gym_packages(cf)
    cf.add_argument("--env-kwargs", type=_key_value, nargs="*", default=[], metavar="KEY=VALUE", help="options of gym.make")
    cf.add_argument("--output", default=None, help="YAML file to write (default: print it)")

    ev = commands.add_parser("evaluate", help="closed-loop evaluation with and without the shield")
    ev.add_argument("--model", required=True, help="saved HJDQN/HJDDPG model (.zip)")
    ev.add_argument("--env", required=True, help="gymnasium env id (see train --env)")
    _add_gym_packages(ev)
    ev.add_argument("--failure-key", default="failure", help="the info key that flags a failure (default: failure)")
    ev.add_argument(
        "--success-key",
        type=_optional_key,
        default="success",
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
        "--tau", type=_tau, default=0.0, help="switching margin, or 'auto': chosen on validation episodes (--validation-seed)"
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
        default="auto",
        help="what a tau chosen by --tau auto keeps of the nominal's performance: success_rate, successes (per "
        "episode: goals reached), return; auto (default): the success rate where the env reports one, else the return",
    )
    ev.add_argument(
        "--tau-tolerance",
        type=float,
        default=0.9,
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
        default="auto",
        help="'recoverable': starts outside the true BRS (Dubins cars only, solved on a grid first); 'all': the env's "
        "own starts; 'auto' (default): recoverable for the Dubins cars, all elsewhere",
    )
    ev.add_argument("--max-steps", type=int, default=500)
    ev.add_argument(
        "--env-kwargs",
        type=_key_value,
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="environment options, e.g. image_size=128 (the model's training size)",
    )
    ev.add_argument("--output", default=None, help="folder for evaluation[_lookahead].json/.md (default: beside the model)")

    sh = commands.add_parser("shield", help="video of an agent under a trained filter, value and interventions drawn")
    sh.add_argument(
        "--agent",
        required=True,
        help="a saved SB3 / sb3-contrib agent (.zip, its class in --algo), or 'pid' (the env's reference controller)",
    )
    sh.add_argument("--algo", default=None, help=f"algorithm of the saved agent: {list(NOMINAL_ALGOS)}")
    sh.add_argument("--nominal-mode", default="deterministic", help=NOMINAL_MODE_HELP)
    sh.add_argument(
        "--filter",
        required=True,
        help="a saved HJDQN/HJDDPG critic (.zip, with --tau) or a filter bundle folder (its tau and mode by default)",
    )
    sh.add_argument("--tau", type=float, default=None, help="switching margin (required with a critic zip)")
    sh.add_argument(
        "--mode",
        choices=("critic", "lookahead"),
        default=None,
        help="switching rule; lookahead needs --world-model (default: the bundle's, else critic)",
    )
    sh.add_argument("--world-model", default=None, help="trained world model folder (lookahead; a bundle has its own)")
    sh.add_argument(
        "--fallback",
        choices=("safest", "preferred"),
        default=None,
        help="what replaces a rejected action: the critic's safest or the agent's favourite among those the critic "
        "passes (needs an SB3 agent with Discrete actions); default: the bundle's, else safest",
    )
    sh.add_argument(
        "--rescale-gaps",
        action="store_true",
        help="undo the widened gaps of a critic trained with advantage learning before the switch (critic mode; "
        "a bundle saved with it keeps it)",
    )
    sh.add_argument(
        "--backend",
        choices=("torch", "onnxruntime", "onnxruntime_int8", "auto"),
        default="torch",
        help="what runs the filter's decision (SafetyFilter(backend=...); default: torch)",
    )
    sh.add_argument("--env", default=None, help="gymnasium env id (see train --env; default: the bundle's env)")
    _add_gym_packages(sh)
    sh.add_argument(
        "--env-kwargs",
        type=_key_value,
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="environment options, e.g. image_size=128 (the critic's training options are read from its run)",
    )
    sh.add_argument("--failure-key", default="failure", help="the info key that flags a failure (default: failure)")
    sh.add_argument("--nominal-keys", nargs="+", default=None, metavar="KEY", help="Dict observation keys of the agent")
    sh.add_argument("--critic-keys", nargs="+", default=None, metavar="KEY", help="Dict observation keys of the critic")
    sh.add_argument("--episodes", type=int, default=3, help="episodes to record (default: 3)")
    sh.add_argument("--seed", type=int, default=TEST_SEED, help="first episode's seed (default: evaluate's first one)")
    sh.add_argument("--max-steps", type=int, default=500)
    sh.add_argument("--fps", type=int, default=20, help="frame rate of the video (default: 20)")
    sh.add_argument("--video", required=True, help="the video to write: .mp4 (imageio-ffmpeg) or .gif (imageio)")

    ex = commands.add_parser("export", help="the whole shield decision as one ONNX graph, for onnxruntime (OnnxShield)")
    ex.add_argument(
        "--filter",
        required=True,
        help="a saved HJDQN/HJDDPG critic (.zip, with --tau) or a filter bundle folder (its tau and mode by default)",
    )
    ex.add_argument("--tau", type=float, default=None, help="switching margin stored in the graph (required with a zip)")
    ex.add_argument("--mode", choices=("critic", "lookahead"), default=None, help="switching rule (see shield --mode)")
    ex.add_argument("--world-model", default=None, help="trained world model folder (lookahead; a bundle has its own)")
    ex.add_argument(
        "--rescale-gaps",
        action="store_true",
        help="undo the widened gaps of a critic trained with advantage learning before the switch (critic mode; "
        "a bundle saved with it keeps it)",
    )
    ex.add_argument("--int8", action="store_true", help="int8 weights (onnxruntime dynamic quantization)")
    ex.add_argument("--output", required=True, help="the .onnx file to write")

    gr = commands.add_parser("grid", help="the paper's experiment grid from one YAML file, here or on a Ray cluster")
    gr.add_argument("grid", help="grid file (zoo_configs/grids/*.yml; fields: docs/guide/grid.md)")
    gr.add_argument("--output", default=None, help="grid folder (default: runs/grid/<grid file name>); re-run to resume")
    gr.add_argument(
        "--backend", choices=("local", "ray"), default="local", help="run the steps here (default) or as Ray tasks"
    )
    gr.add_argument("--address", default=None, help="Ray cluster to join (with --backend ray; default: start a local one)")
    gr.add_argument("--dry-run", action="store_true", help="list the steps, done or not, with their commands; run nothing")
    gr.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="PATTERN",
        help="run only the steps matching these shell patterns (a step's name or its cell: 'dinov2_cls-frozen-*'), "
        "with the steps they need",
    )

    rep = commands.add_parser(
        "report", help="a grid folder's tables and figures, or the closed-loop table of several evaluated training runs"
    )
    rep.add_argument(
        "runs",
        nargs="+",
        help="a grid folder (sb3-hjsafe grid), a grid's results.json, or training folders holding evaluation.json",
    )
    rep.add_argument(
        "--output",
        default=None,
        help="grid: the report folder (default: <grid>/report); runs: a markdown file (default: print)",
    )

    pr = commands.add_parser(
        "probe-report", help="the paper's correlation table and accuracy figure of several failure-classifier runs"
    )
    pr.add_argument("runs", nargs="+", help="train-classifier output folders (each holds a metrics.json)")
    pr.add_argument("--output", required=True, help="folder for probe_table.md and accuracy.png")

    brs = commands.add_parser("brs", help="learned vs ground-truth BRS of a Dubins safety critic")
    brs.add_argument("--model", required=True)
    brs.add_argument("--theta", type=float, default=0.0)
    brs.add_argument("--output", default=None, help="figure path (default: brs.png beside the model)")

    co = commands.add_parser("collect", help="record a dataset of noisy reference-controller episodes (resumable)")
    co.add_argument("--output", required=True, help="dataset folder; rerun with the same arguments to resume")
    co.add_argument("--env", default="sb3_hjsafe/DubinsCar-v0", help="gymnasium env id (default: sb3_hjsafe/DubinsCar-v0)")
    co.add_argument("--episodes", type=int, default=200)
    co.add_argument(
        "--controller",
        default="pid",
        help="'pid' (the env's reference controller) or a saved SB3 / sb3-contrib agent (.zip; --controller-algo)",
    )
    co.add_argument("--controller-algo", default=None, help=f"algorithm of the saved agent: {list(NOMINAL_ALGOS)}")
    co.add_argument("--controller-keys", nargs="+", default=None, metavar="KEY", help="Dict observation keys of the agent")
    co.add_argument("--noise", type=float, default=0.3, help="random-action probability (Discrete) or Gaussian std (Box)")
    co.add_argument("--max-episode-steps", type=int, default=100)
    co.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i")
    co.add_argument(
        "--env-kwargs",
        type=_key_value,
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="environment options, e.g. image_size=128 (they override the collection defaults)",
    )

    tc = commands.add_parser("train-classifier", help="train a latent failure classifier h(z) on a collected dataset")
    tc.add_argument("--dataset", required=True, help="dataset folder (from `sb3-hjsafe collect`)")
    tc.add_argument("--config", default=None, help="YAML file keyed by env id (default: zoo_configs/classifier.yml)")
    tc.add_argument("--output", required=True, help="output folder; rerun with the same config to resume")
    tc.add_argument("--backbone", default=None, help="registry backbone, replacing the config's (e.g. r3m, scratch_vit)")
    tc.add_argument("--finetune", action="store_true", default=None, help="train the backbone with the classifier")
    tc.add_argument(
        "--finetune-blocks",
        type=int,
        default=None,
        metavar="K",
        help="train only the backbone's last K blocks with the classifier (implies --finetune)",
    )
    tc.add_argument("--device", default="cpu")
    tc.add_argument(
        "--hyperparams",
        type=_key_value,
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="override classifier options, values in YAML syntax, e.g. n_epochs=20",
    )

    wm = commands.add_parser("train-wm", help="train a DINO-WM-style latent world model on a collected dataset")
    wm.add_argument("--dataset", required=True, help="dataset folder (from `sb3-hjsafe collect`)")
    wm.add_argument("--config", default=None, help="YAML file (default: zoo_configs/world_model.yml)")
    wm.add_argument("--output", required=True, help="output folder: model/, metrics.json, rollouts.png, checkpoint")
    wm.add_argument("--backbone", default=None, help="registry backbone, replacing the config's (e.g. dinov2_cls, wmr)")
    wm.add_argument("--resume", action="store_true", help="continue from the checkpoint in --output")
    wm.add_argument("--device", default="cpu")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handlers = {
        "quickstart": _quickstart,
        "train": _train,
        "config": _config,
        "evaluate": _evaluate,
        "shield": _shield,
        "export": _export,
        "grid": _grid,
        "brs": _brs,
        "report": _report,
        "probe-report": _probe_report,
        "collect": _collect,
        "train-classifier": _train_classifier,
        "train-wm": _train_wm,
    }
    try:
        return handlers[args.command](args)
    except Exception as error:  # every failure is reported with its cause (cli_errors), never as a bare traceback
        if debug_requested(args.debug):
            traceback.print_exc()
        else:
            print(f"sb3-hjsafe {args.command}: error: {describe(error)}", file=sys.stderr)
        return 2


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


def _nominal_algo(algo: str | None, option: str) -> tuple[str, tuple[str, str]]:
    """The normalised name (``qr-dqn`` -> ``qrdqn``) and ``(module, class)`` of a saved agent's algorithm."""
    name = (algo or "").lower().replace("-", "").replace("_", "")
    if name not in NOMINAL_ALGOS:
        close = difflib.get_close_matches(name, list(NOMINAL_ALGOS), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"{option} {algo!r} is not one of {list(NOMINAL_ALGOS)}.{hint}")
    return name, NOMINAL_ALGOS[name]


def _make_nominal(args: argparse.Namespace) -> Any:
    """``env -> agent``: the env's reference controller (``pid``) or the saved agent of ``args.nominal``."""
    if args.nominal == "pid":  # the package's reference controller of that environment
        from sb3_hjsafe.envs import reference_controller

        return reference_controller(args.env)
    import importlib

    name, (module_name, class_name) = _nominal_algo(args.nominal_algo, "--nominal-algo")
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(f"--nominal-algo {name} needs {module_name}: pip install sb3-contrib") from error
    agent = getattr(module, class_name).load(args.nominal, device="cpu")
    return lambda env: agent


def _evaluate(args: argparse.Namespace) -> int:
    import gymnasium as gym

    from sb3_hjsafe.common.algorithms import load_safety_model
    from sb3_hjsafe.common.utils import write_json_atomic, write_text_atomic
    from sb3_hjsafe.envs import check_env_id, is_package_env
    from sb3_hjsafe.eval.closed_loop import markdown_table
    from sb3_hjsafe.eval.from_args import protocol_and_rule
    from sb3_hjsafe.eval.under_protocol import evaluate_under
    from sb3_hjsafe.zoo.run import run_critics, trained_observation_options

    protocol, rule = protocol_and_rule(args)  # both checked before anything is loaded or run
    _check_side_by_side(args, rule.tau)
    check_env_id(args.env, args.gym_packages)
    starts = _starts(protocol.starts, args.env)
    model = load_safety_model(args.model, device="cpu")
    world_model = None
    if rule.world_model is not None:
        from sb3_hjsafe.world_model import LatentWorldModel

        world_model = LatentWorldModel.load(rule.world_model).eval()

    # The package's environments run through failures for evaluation; another package's env keeps its own options.
    defaults = {"terminate_on_failure": False} if is_package_env(args.env) else {}
    trained = trained_observation_options(args.model, args.env)
    if trained:
        print(f"observation options the model was trained with (its run's config.yml): {trained}")
    env_kwargs = {**defaults, **trained, **dict(args.env_kwargs)}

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
    report = evaluate_under(
        protocol, rule, make_env, _make_nominal(args), critics, world_model, files, args.validation_side_by_side
    )
    for warning in _low_nominal_warnings(report["tau_validation"], protocol.tau_tolerance):
        print(f"warning: {warning}", file=sys.stderr)
    report["starts"] = starts
    output = Path(args.output) if args.output else Path(args.model).parent
    name = rule.output_name(protocol)
    write_json_atomic(output / f"{name}.json", report)
    table = markdown_table(report)
    write_text_atomic(output / f"{name}.md", table)
    print(table)
    return 0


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


def _keys(values: list[str] | None) -> str | list[str] | None:
    return values[0] if values is not None and len(values) == 1 else values


@dataclasses.dataclass
class ShieldSource:
    """What ``--filter`` (a critic zip, or a bundle with its own settings) and the options around it give."""

    critic: Any
    critic_file: Path
    tau: float
    mode: str
    world_model: Any
    env_id: str | None
    rescale_gaps: bool
    fallback: str


def _shield_critic(args: argparse.Namespace) -> ShieldSource:
    """The critic of ``--filter`` and its settings: a bundle's own, unless given on the command line."""
    from sb3_hjsafe.common.algorithms import load_safety_model

    path = Path(args.filter)
    if not (path.exists() or path.with_suffix(".zip").is_file()):
        raise FileNotFoundError(f"no filter at {path}: --filter takes a critic zip or a filter bundle folder")
    world_model = None
    if args.world_model is not None:
        from sb3_hjsafe.world_model import LatentWorldModel

        world_model = LatentWorldModel.load(args.world_model).eval()
    fallback = getattr(args, "fallback", None)  # export has none: the graph always falls back to the safest
    if path.is_dir():
        from sb3_hjsafe.shield.bundle import load_filter_bundle

        bundle = load_filter_bundle(path)
        mode = args.mode or bundle.mode
        if world_model is None and mode == "lookahead":
            world_model = bundle.world_model
        return ShieldSource(
            bundle.critic,
            path / bundle.manifest["critic"],
            bundle.tau if args.tau is None else args.tau,
            mode,
            world_model,
            args.env or bundle.env_id,
            args.rescale_gaps or bundle.rescale_gaps,
            fallback or bundle.fallback,
        )
    if args.tau is None:
        raise ValueError(f"--tau is required with a critic zip (--filter {path}); a filter bundle holds its own")
    critic = load_safety_model(path, device="cpu")
    mode = args.mode or "critic"
    return ShieldSource(critic, path, args.tau, mode, world_model, args.env, args.rescale_gaps, fallback or "safest")


def _shield_agent(args: argparse.Namespace, env_id: str) -> Any:
    """The agent of ``--agent`` / ``--algo``, as ``evaluate --nominal`` / ``--nominal-algo`` loads it."""
    import importlib.util

    if args.agent == "pid":
        if args.algo is not None:
            raise ValueError(f"--algo {args.algo} names the class of a saved agent; --agent pid needs none")
    else:
        if args.algo is None:
            raise ValueError(f"--algo is required with a saved agent (--agent {args.agent}): {list(NOMINAL_ALGOS)}")
        name, (module, _) = _nominal_algo(args.algo, "--algo")
        if importlib.util.find_spec(module) is None:
            raise ValueError(f"--algo {name} needs {module}: pip install sb3-contrib")
        agent = Path(args.agent)
        if not (agent.is_file() or agent.with_suffix(".zip").is_file()):
            raise FileNotFoundError(f"no saved agent at {agent}")
    return _make_nominal(argparse.Namespace(nominal=args.agent, nominal_algo=args.algo, env=env_id))


def _shield(args: argparse.Namespace) -> int:
    from sb3_hjsafe.envs import check_env_id, is_package_env
    from sb3_hjsafe.eval.nominal_mode import acting
    from sb3_hjsafe.eval.video import check_video_path, make_recording_env, record_shielded_episodes
    from sb3_hjsafe.shield import SafetyFilter
    from sb3_hjsafe.zoo.run import trained_observation_options

    video = check_video_path(args.video)  # before any model is loaded
    source = _shield_critic(args)
    env_id = source.env_id
    if env_id is None:
        raise ValueError(f"--env is required: {args.filter} names no environment")
    check_env_id(env_id, args.gym_packages)
    if source.mode == "lookahead" and source.world_model is None:
        raise ValueError("--mode lookahead needs --world-model (a trained world model folder)")
    nominal = acting(_shield_agent(args, env_id), args.nominal_mode, seed=args.seed)
    critic_keys = _keys(args.critic_keys)
    safety_filter = SafetyFilter(
        source.critic,
        tau=source.tau,
        mode=source.mode,
        world_model=source.world_model,
        critic_keys=critic_keys,
        backend=args.backend,
        rescale_gaps=source.rescale_gaps,
        fallback=source.fallback,
    )

    # as evaluate builds it: the package's environments run through failures, the critic's observation options
    defaults = {"terminate_on_failure": False} if is_package_env(env_id) else {}
    trained = trained_observation_options(source.critic_file, env_id)
    if trained:
        print(f"observation options the critic was trained with (its run's config.yml): {trained}")
    env_kwargs = {**defaults, **trained, **dict(args.env_kwargs)}
    summary = record_shielded_episodes(
        lambda: make_recording_env(env_id, **env_kwargs),
        nominal,
        safety_filter,
        video,
        n_episodes=args.episodes,
        seed=args.seed,
        max_steps=args.max_steps,
        fps=args.fps,
        failure_key=args.failure_key,
        nominal_keys=_keys(args.nominal_keys),
        critic_keys=critic_keys,
    )
    print(summary.table())
    return 0


def _export(args: argparse.Namespace) -> int:
    from sb3_hjsafe.shield.export import export_decision

    args.env = None  # the graph does not depend on the environment
    source = _shield_critic(args)
    if source.mode == "lookahead" and source.world_model is None:
        raise ValueError("--mode lookahead needs --world-model (a trained world model folder)")
    if source.fallback != "safest":
        raise ValueError(
            f"the bundle's fallback={source.fallback!r} reads the agent's preferences, which an exported graph has "
            "no input for: only the safest fallback exports"
        )
    data = export_decision(
        source.critic,
        args.output,
        tau=source.tau,
        mode=source.mode,
        world_model=source.world_model,
        int8=args.int8,
        rescale_gaps=source.rescale_gaps,
    )
    precision = "int8 weights" if args.int8 else "float32"
    print(
        f"wrote {args.output} ({len(data) / 1e6:.1f} MB, {source.mode} mode, {precision}, tau={source.tau}); run it with "
        "sb3_hjsafe.shield.onnx_shield.OnnxShield or SafetyFilter(..., backend='onnxruntime')"
    )
    return 0


def _grid(args: argparse.Namespace) -> int:
    from sb3_hjsafe.grid import GridStepError, grid_status, load_grid, run_grid

    spec = load_grid(args.grid)
    output = Path(args.output or Path("runs/grid") / Path(args.grid).stem)
    if args.dry_run:
        status = grid_status(spec, output)
        for step in status["steps"]:
            print(f"[{'done' if step['done'] else '    '}] {step['name']}: {step['command']}")
        for reason in status["left_out"]:
            print(f"left out: {reason}")
        return 0
    try:
        plan = run_grid(spec, output, backend=args.backend, address=args.address, only=args.only or ())
    except GridStepError as error:
        print(
            f"sb3-hjsafe grid: {error}\nfix the cause and run the same command again: finished steps are skipped",
            file=sys.stderr,
        )
        return 1
    print(f"grid done: {len(plan.cells())} cells in {output}; its table: sb3-hjsafe report {output}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from sb3_hjsafe.common.utils import write_text_atomic
    from sb3_hjsafe.eval.report import closed_loop_table

    if len(args.runs) == 1 and (Path(args.runs[0]) / "grid.yml").is_file():
        from sb3_hjsafe.grid.report import grid_report

        grid_report(args.runs[0], args.output)
        return 0
    if len(args.runs) == 1 and args.runs[0].endswith(".json"):  # a grid's results file (report's results.json)
        from sb3_hjsafe.grid.report import closed_loop_markdown, closed_loop_rows

        cells = json.loads(Path(args.runs[0]).read_text()).get("cells")
        if not isinstance(cells, list):
            raise ValueError(f"{args.runs[0]} is not a grid's results file (no 'cells' list; written by report <grid>)")
        table = closed_loop_markdown(closed_loop_rows(cells))
    else:
        table = closed_loop_table(args.runs)
    if args.output:
        write_text_atomic(args.output, table)
    print(table)
    return 0


def _probe_report(args: argparse.Namespace) -> int:
    from sb3_hjsafe.classifier import accuracy_scatter, probe_table
    from sb3_hjsafe.classifier.trainer import METRICS_FILE
    from sb3_hjsafe.common.utils import write_text_atomic

    results = []
    for run in map(Path, args.runs):
        if not (run / METRICS_FILE).is_file():
            raise FileNotFoundError(f"no {METRICS_FILE} in {run}: pass the output folders of train-classifier runs")
        result = json.loads((run / METRICS_FILE).read_text())
        if "backbone_kwargs" not in result and (run / "config.yml").is_file():  # a run from before metrics kept them
            result["backbone_kwargs"] = (yaml.safe_load((run / "config.yml").read_text()) or {}).get("backbone_kwargs")
        results.append(result)
    output = Path(args.output)
    table = probe_table(results)
    write_text_atomic(output / "probe_table.md", table + "\n")
    accuracy_scatter(results, output / "accuracy.png")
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


def _collect(args: argparse.Namespace) -> int:
    from sb3_hjsafe.data import TrajectoryDataset, collect_dataset
    from sb3_hjsafe.envs import check_env_id
    from sb3_hjsafe.shield.policy import KeyedPolicy

    controller = None
    if args.controller != "pid" or args.controller_algo is not None:
        if args.controller_algo is None:
            raise ValueError(f"--controller-algo is required with a saved agent (--controller {args.controller})")
        check_env_id(args.env)
        agent = _make_nominal(argparse.Namespace(nominal=args.controller, nominal_algo=args.controller_algo, env=args.env))
        controller = KeyedPolicy(agent(None), _keys(args.controller_keys))
    elif args.controller_keys is not None:
        raise ValueError("--controller-keys selects the observation keys of a saved agent (--controller agent.zip)")
    path = collect_dataset(
        args.output,
        args.env,
        args.episodes,
        controller=controller,
        action_noise=args.noise,
        env_kwargs=dict(args.env_kwargs),
        max_episode_steps=args.max_episode_steps,
        seed=args.seed,
    )
    dataset = TrajectoryDataset.open(path)
    failures = sum(int(episode.failure.sum()) for episode in dataset)
    print(f"dataset in {path}")
    print(f"{dataset.n_episodes} episodes, {dataset.n_frames} frames, {failures / dataset.n_frames:.1%} failure frames")
    return 0


def _train_classifier(args: argparse.Namespace) -> int:
    from sb3_hjsafe.classifier import train_classifier

    run = train_classifier(
        args.dataset,
        args.config,
        args.output,
        backbone=args.backbone,
        finetune=True if args.finetune_blocks is not None else args.finetune,
        overrides={**dict(args.hyperparams), **({"finetune_blocks": args.finetune_blocks} if args.finetune_blocks else {})},
        device=args.device,
    )
    print(f"saved {run.path}")
    keys = ("correlation", "trajectory_correlation", "failure_accuracy", "non_failure_accuracy")
    print(json.dumps({k: run.metrics[k] for k in keys}, indent=2))
    env_id = run.metrics.get("env")
    if env_id is not None and env_id.startswith("sb3_hjsafe/DubinsCar"):
        _dubins_margin_map(run.classifier, env_id, Path(args.output))
    return 0


def _dubins_margin_map(classifier: Any, env_id: str, output: Path) -> None:
    """On Dubins, where the truth is known everywhere: ``h`` over the whole arena (``margin_map.png`` / ``.json``)."""
    import gymnasium as gym

    from sb3_hjsafe.classifier import margin_map
    from sb3_hjsafe.common.utils import write_json_atomic

    _, height, _ = classifier.options["image_shape"]
    env = gym.make(env_id, image_size=height, proprio=classifier.options["proprio_size"] is not None)
    result = margin_map(classifier, env, output / "margin_map.png")
    write_json_atomic(output / "margin_map.json", result)
    print(
        f"h over the arena: correlation {result['grid_correlation']:.3f}, failure-set IoU {result['failure_set']['iou']:.3f}"
    )


def _train_wm(args: argparse.Namespace) -> int:
    from sb3_hjsafe.world_model import train_world_model

    result = train_world_model(
        args.dataset, args.config, args.output, backbone=args.backbone, resume=args.resume, device=args.device
    )
    print(f"saved {result.model_path} (steps {result.start_step} -> {result.step})")
    if result.metrics is not None:
        print(json.dumps(result.metrics["k"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
