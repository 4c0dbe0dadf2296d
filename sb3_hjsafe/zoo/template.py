"""A starting config for an environment id: what ``sb3-hjsafe config ENV_ID`` writes.

The template is read off the env itself: its action space picks the algorithm (HJDQN for Discrete actions, HJDDPG
for Box ones), its observation space the policy and encoder (images: ``CnnPolicy`` with the package's Scratch
encoder trained with the critic; a Dict: ``MultiInputPolicy``; vectors: ``MlpPolicy``), and the ``info`` of a reset
and one random step the margin (``info["margin"]``: ``"info"``; ``info["cost"]``: ``"cost"``; neither: a margin the
user must supply, said in the file). The hyperparameters are the quickstart's critic recipe; every line says what it
does. The output is rl-zoo3's format, keyed by the env id, which ``sb3-hjsafe train --config`` reads.
"""

from __future__ import annotations

import json
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space

from sb3_hjsafe.envs import check_observation_space


def config_template(env_id: str, env_kwargs: dict[str, Any] | None = None, seed: int = 0) -> str:
    """The text of a starting config for ``env_id`` (made with ``env_kwargs``), read off the env's spaces and info.

    :raises ValueError: the env's actions are neither Discrete nor Box (what HJDQN and HJDDPG learn), or its
        observations hold a key SB3 cannot batch (named, with the wrapper that drops it).
    """
    env = gym.make(env_id, **(env_kwargs or {}))
    try:
        observation_space, action_space = env.observation_space, env.action_space
        if isinstance(action_space, spaces.Discrete):
            algo = "hjdqn"
        elif isinstance(action_space, spaces.Box):
            algo = "hjddpg"
        else:
            raise ValueError(
                f"{env_id} has {action_space} actions; HJDQN learns Discrete and HJDDPG Box actions (wrap the env so "
                "that its actions are one of them)"
            )
        _, reset_info = env.reset(seed=seed)
        env.action_space.seed(seed)
        _, _, _, _, step_info = env.step(env.action_space.sample())
    finally:
        env.close()
    check_observation_space(observation_space, env_id)  # a key SB3 cannot batch is named with the wrapper that drops it
    policy, images = _policy(observation_space)
    margin, margin_comment = _margin({**reset_info, **step_info})
    lines = [
        f"# A starting config for {env_id}, written by sb3-hjsafe config (rl-zoo format: keyed by the env id).",
        f"#   sb3-hjsafe train --algo {algo} --env {env_id} --config <this file>",
        "# Every option: docs/guide/algorithms.md; a guide for your own env: docs/guide/your_env.md.",
        f"{_yaml_key(env_id)}:",
        "  n_timesteps: 50000",
        f"  policy: {policy}",
    ]
    if images:
        lines += [
            "  # images: the package's Scratch encoder, trained with the critic; a pre-trained backbone instead",
            "  # (dinov2_cls, efficientnet_lite0, ...): docs/guide/backbones.md",
            "  backbone: scratch_cnn",
            "  # its smallest size (16-32-64-64 channels): the quickstart's, a quarter of S's compute per image",
            "  backbone_kwargs: {size: XS}",
            "  finetune: true",
            "  backbone_lr: 0.0005",
        ]
    lines += [f"  # {line}" for line in margin_comment] + [f"  margin: {margin}"]
    lines += [
        "  policy_kwargs:",
        "    net_arch: [256, 256]",
        "    # LeakyReLU: ReLU units of a critic whose inputs barely differ can all die together",
        "    activation_fn: LeakyReLU",
        "  # the critic must see states near failures: episodes start after up to 20 random steps",
        "  # (sb3_hjsafe.wrappers.roll_in.ReferenceRollIn; controller: 'module:Class' rolls in your own controller)",
        "  env_wrapper:",
        "    - sb3_hjsafe.wrappers.roll_in.ReferenceRollIn: {controller: random, max_steps: 20}",
        "  # the discount of the reach-avoid target: how far ahead the critic looks (1 / (1 - gamma) steps)",
        "  gamma: 0.95",
        "  learning_rate: 0.0005",
        "  buffer_size: 100000",
        "  learning_starts: 2000",
        "  batch_size: 64",
        "  train_freq: 1",
        "  gradient_steps: 1",
        "  # Polyak-averaged target networks",
        "  tau: 0.01",
    ]
    if algo == "hjdqn":
        lines += [
            "  target_update_interval: 1",
            "  # advantage learning: widens the gaps between the actions' values, where one step changes little",
            "  advantage_learning: 0.9",
            "  exploration_fraction: 0.2",
            "  exploration_final_eps: 0.1",
        ]
    else:
        lines += ["  # exploration noise on the actor's actions", "  noise_type: normal", "  noise_std: 0.2"]
    return "\n".join(lines) + "\n"


def _policy(space: spaces.Space) -> tuple[str, bool]:
    """SB3's policy for observations of ``space``, and whether they hold images."""
    if isinstance(space, spaces.Dict):
        return "MultiInputPolicy", any(is_image_space(sub, check_channels=False) for sub in space.spaces.values())
    if is_image_space(space, check_channels=False):
        return "CnnPolicy", True
    if isinstance(space, spaces.Box) and len(space.shape) == 1 and np.issubdtype(space.dtype, np.floating):
        return "MlpPolicy", False
    raise ValueError(
        f"observations of {space} are neither images, a Dict nor a vector: wrap the env so that SB3 can read them "
        "(gymnasium.wrappers.FlattenObservation, or a Dict of images and vectors)"
    )


def _margin(info: dict[str, Any]) -> tuple[str, list[str]]:
    """The margin a config should read from an env whose info is ``info``, and the comment that says why."""
    keys = sorted(info)
    if "margin" in info:
        return "info", [f"h(s) = info['margin'], which this env reports (its info keys: {keys})"]
    if "cost" in info:
        return "cost", [f"failure labels from info['cost'] (h = -1 where it is positive), which this env reports ({keys})"]
    return "info", [
        f"this env reports neither info['margin'] nor info['cost'] (its info keys: {keys}): add a wrapper that writes",
        "one (docs/guide/your_env.md), or set margin: 'module:function' (fn(obs, info) -> signed distance to failure)",
    ]


def _yaml_key(env_id: str) -> str:
    """``env_id`` as a YAML mapping key: quoted, as an id with a ``module:`` prefix needs."""
    return json.dumps(env_id)
