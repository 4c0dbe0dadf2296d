"""``sb3-hjsafe collect``, ``train-classifier`` and ``train-wm``: datasets and what is trained on them."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from sb3_hjsafe.cli.common import NOMINAL_ALGOS, key_value, keys_option, make_nominal


def add_parsers(commands: Any) -> None:
    """Add this module's commands to ``sb3-hjsafe``'s subparsers."""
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
        type=key_value,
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
        type=key_value,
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


def _collect(args: argparse.Namespace) -> int:
    from sb3_hjsafe.data import TrajectoryDataset, collect_dataset
    from sb3_hjsafe.envs import check_env_id
    from sb3_hjsafe.shield.policy import KeyedPolicy

    controller = None
    if args.controller != "pid" or args.controller_algo is not None:
        if args.controller_algo is None:
            raise ValueError(f"--controller-algo is required with a saved agent (--controller {args.controller})")
        check_env_id(args.env)
        agent = make_nominal(argparse.Namespace(nominal=args.controller, nominal_algo=args.controller_algo, env=args.env))
        controller = KeyedPolicy(agent(None), keys_option(args.controller_keys))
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


#: command -> handler
HANDLERS = {"collect": _collect, "train-classifier": _train_classifier, "train-wm": _train_wm}
