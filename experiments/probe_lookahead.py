"""Does the lookahead rule rank the turns? The world model's one-step prediction against the critic's own Q.

The lookahead rule values a nominal turn ``a`` by ``max_b Q(z_hat', b)``, with ``z_hat'`` the world model's
prediction of the next frame's latent under ``a``; the critic-only rule by ``Q(z, a)``. Near a hazard only the turn
that leads out of it is safe, so a rule is only as good as its ranking of the three turns there. This probe draws
car states near the hazards (0 < h < 0.8), each with a history of two earlier states under random turns (the
world model reads three frames), and compares, against the ground truth's discounted Q (the grid solver's), how
often each of these gets the sign of the left-right gap and the best turn right:

* ``critic Q(z, a)``: the critic-only rule's scores;
* ``lookahead``: ``max_b Q(z_hat'(a), b)`` from the world model's predicted tokens;
* ``critic on the true next frame``: ``max_b Q(z(f(s, a)), b)``, what a perfect world model would give the rule;

and how far the predicted tokens move between the left and the right turn, against the true next frames' tokens.

Results: ``benchmarks/results/<name>.json``.

    grid=runs/grid/dubins_standardized_lookahead
    python -m experiments.probe_lookahead --critic $grid/cells/efficientnet_lite0-frozen-seed*/model.zip \\
        --world-model $grid/world_models/efficientnet_lite0/model
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np
import torch as th

from benchmarks.common import save
from experiments.probe_action_gap import GAMMA, gap_metrics, random_states, true_q
from sb3_hjsafe.common.actions import action_to_vector
from sb3_hjsafe.envs import DubinsCarEnv
from sb3_hjsafe.envs.dubins import DISCRETE_TURNS
from sb3_hjsafe.eval.brs import solve_dubins_brs

N_TURNS = len(DISCRETE_TURNS)


def states_near_hazards(env: DubinsCarEnv, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` histories of three states ``(n, 3, 3)`` ending near a hazard, and the two random turns between them."""
    histories: list[np.ndarray] = []
    turns: list[np.ndarray] = []
    while len(histories) < n:
        first = random_states(env, 4 * n, rng)
        between = rng.integers(N_TURNS, size=(len(first), 2))
        second = env.dynamics(first, DISCRETE_TURNS[between[:, 0]])
        third = env.dynamics(second, DISCRETE_TURNS[between[:, 1]])
        margin = env.margin(third[:, 0], third[:, 1])
        keep = (margin > 0) & (margin < 0.8) & (env.margin(first[:, 0], first[:, 1]) > 0)
        histories += list(np.stack([first, second, third], 1)[keep])
        turns += list(between[keep])
    return np.stack(histories[:n]), np.stack(turns[:n])


def frames_of(env: DubinsCarEnv, states: np.ndarray) -> np.ndarray:
    """Channel-first uint8 frames of ``states`` ``(..., 3)``, as the critic observes them."""
    size = env.config.image_size
    frames = np.stack([env.render_state(*s) for s in states.reshape(-1, 3)]).transpose(0, 3, 1, 2)
    return frames.reshape(*states.shape[:-1], 3, size, size)


def probe(
    critic_path: str, world_model_path: str, n: int = 1000, seed: int = 0, env: DubinsCarEnv | None = None
) -> dict[str, Any]:
    """Every score's metrics on ``n`` histories near the hazards, and the turn's effect on the predicted tokens.

    :param env: the Dubins car the critic was trained on (its frames); when ``None``, the default one with the
        observation options (the image size) the critic's run trained it with.
    """
    from sb3_hjsafe.hj.algorithms import load_safety_model
    from sb3_hjsafe.world_model import LatentWorldModel
    from sb3_hjsafe.zoo.run import trained_observation_options

    critic = load_safety_model(critic_path, device="cpu")
    world_model = LatentWorldModel.load(world_model_path, backbone=critic.backbone_spec)
    encoder = critic.latent_encoder
    env = env or DubinsCarEnv(**trained_observation_options(critic_path, "sb3_hjsafe/DubinsCar-v0"))
    truth = solve_dubins_brs(env, gamma=GAMMA)
    histories, past_turns = states_near_hazards(env, n, np.random.default_rng(seed))
    now = histories[:, 2]
    latents = [critic.encode_batch(frames_of(env, histories[:, k])) for k in range(3)]
    with th.no_grad():
        z = th.stack([world_model.latent(th.as_tensor(np.asarray(encoder.images(x), np.float32))) for x in latents], 1)
    scores: dict[str, np.ndarray] = {
        "critic Q(z, a)": np.stack([critic.latent_q_value(latents[2], np.full(n, a)) for a in range(N_TURNS)], 1),
    }
    lookahead, oracle, predicted_tokens, true_tokens = [], [], [], []
    for a in range(N_TURNS):
        actions = np.concatenate([past_turns, np.full((n, 1), a)], 1)
        vectors = th.as_tensor(action_to_vector(actions.reshape(-1), critic.action_space)).reshape(n, 3, -1).float()
        with th.no_grad():
            predicted = world_model.next_visual_tokens(z, vectors).numpy().astype(encoder.latent_dtype)
        lookahead.append(critic.latent_value(encoder.with_tokens(latents[2], predicted)))
        following = critic.encode_batch(frames_of(env, env.dynamics(now, np.full(n, DISCRETE_TURNS[a]))))
        oracle.append(critic.latent_value(following))
        predicted_tokens.append(predicted.reshape(n, -1).astype(np.float32))
        true_tokens.append(np.asarray(encoder.images(following), np.float32).reshape(n, -1))
    scores["lookahead max_b Q(z_hat'(a), b)"] = np.stack(lookahead, 1)
    scores["critic on the true next frame"] = np.stack(oracle, 1)
    q = true_q(env, truth, now)
    margin = env.margin(now[:, 0], now[:, 1])
    return {
        **{name: gap_metrics(q, values, margin) for name, values in scores.items()},
        "turn's effect on the tokens": turn_effect(predicted_tokens, true_tokens),
    }


def turn_effect(predicted: list[np.ndarray], true: list[np.ndarray]) -> dict[str, float]:
    """How the world model's next tokens differ between the left and the right turn, against the true next frames'.

    ``size``: the norm of the predicted difference over the true one (median over the states); ``cosine``: the
    median cosine between the two differences (1: the predicted turn moves the tokens the way the true one does).
    """
    predicted_gap, true_gap = predicted[-1] - predicted[0], true[-1] - true[0]
    norms = np.linalg.norm(predicted_gap, axis=1), np.linalg.norm(true_gap, axis=1)
    cosine = (predicted_gap * true_gap).sum(1) / np.maximum(norms[0] * norms[1], 1e-12)
    return {"size": float(np.median(norms[0] / np.maximum(norms[1], 1e-12))), "cosine": float(np.median(cosine))}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--critic", nargs="+", required=True, help="trained HJDQN critics on a frozen backbone")
    parser.add_argument("--world-model", required=True, help="a world model on the same backbone (frameskip 1)")
    parser.add_argument("--states", type=int, default=1000, help="states near the hazards")
    parser.add_argument("--name", default="probe_lookahead", help="result file stem")
    args = parser.parse_args()
    th.set_num_threads(1)
    rows = {path: probe(path, args.world_model, args.states) for path in args.critic}
    save(args.name, {"gamma": GAMMA, "world_model": args.world_model, "states": args.states, "critics": rows})
    for path, row in rows.items():
        for name, metrics in row.items():
            if "size" in metrics:
                print(f"{path} | {name}: size {metrics['size']:.3f} of the true one, cosine {metrics['cosine']:.2f}")
                continue
            gap, true_gap = metrics["mean_abs_predicted_gap_near_hazards"], metrics["mean_abs_true_gap_near_hazards"]
            print(
                f"{path} | {name}: sign {metrics['gap_sign_agreement']:.2f}, "
                f"best turn {metrics['argmax_is_best_turn']:.2f}, |gap| {gap:.4f} (true {true_gap:.4f})"
            )
