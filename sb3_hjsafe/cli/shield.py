"""``sb3-hjsafe video`` (an agent under a filter, recorded; ``shield`` is its old name) and ``export`` (the
decision as one ONNX graph)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from sb3_hjsafe.cli.common import (
    NOMINAL_ALGOS,
    NOMINAL_MODE_HELP,
    add_gym_packages,
    key_value,
    keys_option,
    make_nominal,
    nominal_algo,
)
from sb3_hjsafe.eval.protocol import TEST_SEED


def add_parsers(commands: Any) -> None:
    """Add this module's commands to ``sb3-hjsafe``'s subparsers."""
    sh = commands.add_parser(
        "video",
        aliases=["shield"],  # its name before 0.3; kept for one release
        help="video of an agent under a trained filter, value and interventions drawn (also: shield, its old name)",
    )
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
    add_gym_packages(sh)
    sh.add_argument(
        "--env-kwargs",
        type=key_value,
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
    from sb3_hjsafe.hj.algorithms import load_safety_model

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
        name, (module, _) = nominal_algo(args.algo, "--algo")
        if importlib.util.find_spec(module) is None:
            raise ValueError(f"--algo {name} needs {module}: pip install sb3-contrib")
        agent = Path(args.agent)
        if not (agent.is_file() or agent.with_suffix(".zip").is_file()):
            raise FileNotFoundError(f"no saved agent at {agent}")
    return make_nominal(argparse.Namespace(nominal=args.agent, nominal_algo=args.algo, env=env_id))


def _shield(args: argparse.Namespace) -> int:
    from sb3_hjsafe.envs import check_env_id
    from sb3_hjsafe.eval.nominal_mode import acting
    from sb3_hjsafe.eval.video import check_video_path, make_recording_env, record_shielded_episodes
    from sb3_hjsafe.shield import SafetyFilter
    from sb3_hjsafe.zoo.run import evaluation_env_kwargs

    video = check_video_path(args.video)  # before any model is loaded
    source = _shield_critic(args)
    env_id = source.env_id
    if env_id is None:
        raise ValueError(f"--env is required: {args.filter} names no environment")
    check_env_id(env_id, args.gym_packages)
    if source.mode == "lookahead" and source.world_model is None:
        raise ValueError("--mode lookahead needs --world-model (a trained world model folder)")
    nominal = acting(_shield_agent(args, env_id), args.nominal_mode, seed=args.seed)
    critic_keys = keys_option(args.critic_keys)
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

    # the env as evaluate makes it
    env_kwargs = evaluation_env_kwargs(source.critic_file, env_id, overrides=dict(args.env_kwargs), announce=True)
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
        nominal_keys=keys_option(args.nominal_keys),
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


#: command -> handler
HANDLERS = {"video": _shield, "shield": _shield, "export": _export}
