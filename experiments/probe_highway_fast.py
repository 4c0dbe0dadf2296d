"""Screening frozen backbones on highway-fast-v0's frames: do their features carry what a critic there needs?

On highway-fast-v0 the critics on frozen DINOv2-S and EfficientNet-Lite0 tokens keep most of the DQN's crashes
where the Scratch critics keep a fifth to a third (``docs/results/highway.md``). This probe asks whether the frozen
features are at fault or the bootstrapped critic trained on them: it regresses, from the critic's own observation
(the 64 px three-frame greyscale history of ``zoo_configs/highway/hjdqn_highway_fast.yml``), what the shield decides
on: the margin in the ego's lane (``HighwayMargin``: the gap ahead less 2 m and one second of closing speed), the
gap and the closing speed, and the margin the ego would have in the lane to its left and to its right (where a
lane change leads; ``-2`` m where there is no such lane). The frames are those of the agent's episodes, a random
action 30% of the time (the critics' training sees exploration too), held out by whole episodes. Each frozen
backbone's tokens go through the critic's head (``[256, 256]`` LeakyReLU) on standardised tokens, as the frozen
critics' ``standardize_tokens``; the shipped Scratch encoder trained with the head is the reference. Reported on
the held-out episodes: R^2 of each target, the error where the margin is small, and the encoding cost.

    python -m experiments.probe_highway_fast --agent runs/agents/dqn/highway-fast-v0_1/highway-fast-v0.zip
    python -m experiments.probe_highway_fast --agent AGENT --backbones dinov2_patch --no-scratch \\
        --results probe_highway_fast_patch
    python -m experiments.probe_highway_fast --agent AGENT --render-size 128 --no-scratch --results probe_highway_fast_128

Results: ``benchmarks/results/probe_highway_fast.json``; the table in ``docs/notes/pretrained_backbones.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
import yaml
from tqdm import tqdm

from benchmarks.common import save
from experiments.highway_fast_shield import ENV_ID, env_factory_of
from experiments.probe_frame_history import BACKBONES, NEAR_BOUNDARY, backbone_inputs, encode, fit, scores, token_variation
from sb3_hjsafe.backbones import make_backbone
from sb3_hjsafe.wrappers.highway import lane_gap_margin

#: the shipped critic config, whose observation and margin the probe reads
CONFIG = Path(__file__).resolve().parents[1] / "zoo_configs" / "highway" / "hjdqn_highway_fast.yml"
TARGETS = ("margin", "gap", "closing speed", "margin, left lane", "margin, right lane")
#: ``HighwayMargin``'s defaults: the safe distance is MIN_GAP plus one second of closing speed, gaps at most HORIZON
MIN_GAP, TIME_HEADWAY, HORIZON = 2.0, 1.0, 100.0
#: the critics' frozen backbones (the Dubins table's two), as their highway-fast configs build them
FROZEN = ("dinov2_cls", "efficientnet_lite0")


def neighbour_margin(env: gym.Env, offset: int) -> float:
    """The margin the ego would have in the lane ``offset`` lanes over (-1 left, +1 right); ``-MIN_GAP`` where
    there is none."""
    road, ego = env.unwrapped.road, env.unwrapped.vehicle  # type: ignore[attr-defined]
    start, end, lane = ego.lane_index
    target = lane + offset
    if not 0 <= target < len(road.network.graph[start][end]):
        return -MIN_GAP
    return lane_gap_margin(road, ego, MIN_GAP, TIME_HEADWAY, HORIZON, lane_index=(start, end, target))


def targets_of(env: gym.Env, info: dict[str, Any]) -> list[float]:
    """The probe's targets in the env's present state (:data:`TARGETS`)."""
    road, ego = env.unwrapped.road, env.unwrapped.vehicle  # type: ignore[attr-defined]
    front, _ = road.neighbour_vehicles(ego, ego.lane_index)
    closing = 0.0 if front is None else max(float(ego.speed) - float(front.speed), 0.0)
    gap = info["margin"] + MIN_GAP + TIME_HEADWAY * closing
    return [info["margin"], gap, closing, neighbour_margin(env, -1), neighbour_margin(env, 1)]


#: the shipped critic's frame size (``screen_width`` / ``screen_height`` of its config)
RENDER_SIZE = 64


def rendered_at(config: dict[str, Any], size: int) -> dict[str, Any]:
    """The critic config with its frames drawn at ``size`` pixels: the same view of the road (the scaling grows
    with the screen), more pixels per car."""
    screen = config["env_kwargs"]["config"]
    scaling = screen["scaling"] * size / screen["screen_width"]
    env_config = {**screen, "screen_width": size, "screen_height": size, "scaling": scaling}
    return {**config, "env_kwargs": {**config["env_kwargs"], "config": env_config}}


def backbone_options(name: str, size: int) -> dict[str, Any]:
    """A probe backbone's options for frames of ``size`` pixels: EfficientNet at that size, DINOv2 at the largest
    multiple of its 14 px patch not above it (the shipped 56 px for the 64 px frames)."""
    options = dict(BACKBONES[name])
    if size != RENDER_SIZE:
        options["image_size"] = 14 * (size // 14) if name.startswith("dinov2") else size
    return options


def collect(agent: Any, episodes: int, seed: int, explore: float = 0.3, size: int = RENDER_SIZE) -> dict[str, np.ndarray]:
    """The critic's frames (drawn at ``size`` pixels) and their targets over the agent's episodes, a random action
    ``explore`` of the time."""
    config = rendered_at(yaml.safe_load(CONFIG.read_text())[ENV_ID], size)
    env = env_factory_of(config)()
    rng = np.random.default_rng(seed)
    rows: dict[str, list[Any]] = {"image": [], "episode": [], "targets": []}
    for episode in tqdm(range(episodes), desc="collecting frames", unit="episode"):
        obs, info = env.reset(seed=seed + episode)
        done = False
        while not done:
            rows["image"].append(obs["image"])
            rows["episode"].append(episode)
            rows["targets"].append(targets_of(env, info))
            action = agent.predict(obs["kinematics"], deterministic=True)[0]
            if rng.random() < explore:  # from the probe's own generator: a run's episodes repeat with its seed
                action = rng.integers(env.action_space.n)  # type: ignore[attr-defined]
            obs, _, terminated, truncated, info = env.step(int(action))
            done = terminated or truncated
    env.close()
    return {key: np.asarray(value) for key, value in rows.items()}


def main(
    agent_path: str,
    episodes: int,
    steps: int,
    results: str = "probe_highway_fast",
    seed: int = 0,
    backbones: tuple[str, ...] = FROZEN,
    scratch: bool = True,
    size: int = RENDER_SIZE,
) -> dict[str, Any]:
    from stable_baselines3 import DQN

    th.set_num_threads(1)
    data = collect(DQN.load(agent_path, device="cpu"), episodes, seed, size=size)
    targets = data["targets"].astype(np.float32)
    train = data["episode"] < int(0.75 * episodes)  # whole episodes held out: no neighbouring frames in both splits
    no_proprio = th.zeros((len(targets), 0))  # the highway-fast critics see the frames alone
    rows: dict[str, Any] = {}

    def record(name: str, inputs: th.Tensor, ms: float | None, encoder: Any = None) -> None:
        # (proprioception "raw": there is none to standardise)
        predicted = fit(inputs, no_proprio, targets, train, steps, seed, encoder, proprio_scaling="raw")
        rows[name] = {**scores(targets[~train], predicted[~train], TARGETS), "ms_per_observation": ms}
        print(f"{name}: " + ", ".join(f"{k} R2 {rows[name][k]['r2']}" for k in TARGETS), flush=True)

    for name in backbones:
        backbone = make_backbone(name, **backbone_options(name, size)).eval()
        features, ms = encode(backbone, data["image"], "history as one image")
        record(f"{name}, frozen, standardised", features, ms)
        rows[f"{name}, frozen, standardised"]["token_variation"] = token_variation(features[train])
    if scratch:  # the reference: the shipped Scratch encoder, trained with the head
        images = backbone_inputs(data["image"], "history as one image")
        record("scratch_cnn trained with the head", images, None, make_backbone("scratch_cnn"))
    save(
        results,
        {
            "agent": agent_path,
            "config": str(CONFIG.relative_to(CONFIG.parents[2])),
            "episodes": episodes,
            "explore": 0.3,
            "observations": {"train": int(train.sum()), "test": int((~train).sum()), "near_boundary": NEAR_BOUNDARY},
            "head": {"net_arch": [256, 256], "steps": steps, "batch_size": 64, "learning_rate": 5e-4},
            "render_size": size,
            "backbones": {name: backbone_options(name, size) for name in backbones},
            "results": rows,
        },
    )
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", required=True, help="the saved DQN agent on the kinematics (.zip)")
    parser.add_argument("--episodes", type=int, default=200, help="episodes collected (a quarter held out; default: 200)")
    parser.add_argument("--steps", type=int, default=3000, help="gradient steps of each head (default: 3000)")
    parser.add_argument("--backbones", nargs="+", default=list(FROZEN), choices=list(BACKBONES), help="frozen backbones")
    parser.add_argument("--no-scratch", action="store_true", help="leave out the Scratch encoder trained with the head")
    parser.add_argument("--render-size", type=int, default=RENDER_SIZE, help="frame size in pixels (default: 64)")
    parser.add_argument("--results", default="probe_highway_fast", help="results file stem (benchmarks/results/)")
    args = parser.parse_args()
    main(
        args.agent, args.episodes, args.steps, args.results, backbones=tuple(args.backbones),
        scratch=not args.no_scratch, size=args.render_size,
    )  # fmt: skip
