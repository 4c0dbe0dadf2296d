"""Is a continuous Dubins filter's fault its actor or its critic? HJDDPG's safe action against the critic's own best.

An HJDDPG filter replaces a rejected action by its actor's ``mu(s)``, trained to climb the critic. Near a hazard
only the turn that leads out of it is safe, so the filter fails there if the actor misses the critic's best turn,
or if the critic ranks the turns wrongly. On car states near the hazards (0 < h < 0.8), against the ground truth's
discounted Q (the grid solver's, of the three extreme and straight turns' successors) this probe measures:

* the critic's ranking of the turns ``u = -1, 0, 1`` (:func:`experiments.probe_action_gap.gap_metrics`);
* the actor: how far ``Q(s, mu(s))`` falls below the best of 21 turns in ``[-1, 1]`` under the same critic, and
  how often ``mu(s)`` turns the way the truth's better extreme turn does.

Results: ``benchmarks/results/<name>.json``.

    python -m experiments.probe_actor --critics runs/grid/dubins_hjddpg/cells/scratch_cnn-finetuned-seed0/model.zip
"""

from __future__ import annotations

import argparse

import numpy as np
import torch as th

from benchmarks.common import save
from experiments.probe_action_gap import GAMMA, gap_metrics, random_states, true_q
from sb3_hjsafe.envs import DubinsCarEnv
from sb3_hjsafe.eval.brs import solve_dubins_brs

#: the turns the critic's own best is sought among
TURNS = np.linspace(-1.0, 1.0, 21)


def states_near_hazards(env: DubinsCarEnv, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` car states ``(n, 3)`` with a margin in ``(0, 0.8)``."""
    kept: list[np.ndarray] = []
    while sum(map(len, kept)) < n:
        states = random_states(env, 8 * n, rng)
        margin = env.margin(states[:, 0], states[:, 1])
        kept.append(states[(margin > 0) & (margin < 0.8)])
    return np.concatenate(kept)[:n]


def probe(model_path: str, n: int = 1000, seed: int = 0) -> dict[str, float]:
    from sb3_hjsafe.hj.algorithms import load_safety_model

    critic = load_safety_model(model_path, device="cpu")
    env = DubinsCarEnv(continuous=True)
    truth = solve_dubins_brs(DubinsCarEnv(), gamma=GAMMA)
    states = states_near_hazards(env, n, np.random.default_rng(seed))
    latents = critic.encode_batch(np.stack([env.render_state(*s) for s in states]).transpose(0, 3, 1, 2))
    q = np.stack([critic.latent_q_value(latents, np.full((n, 1), u, np.float32)) for u in TURNS], 1)
    actor = np.asarray(critic.latent_safe_action(latents), np.float32).reshape(n, 1)
    q_actor = critic.latent_q_value(latents, actor)
    extremes = true_q(env, truth, states, np.array([-1.0, 0.0, 1.0]))
    true_gap = extremes[:, 2] - extremes[:, 0]
    clear = np.abs(true_gap) > 0.01
    ranking = gap_metrics(extremes, q[:, [0, len(TURNS) // 2, -1]], env.margin(states[:, 0], states[:, 1]))
    return {
        **{f"critic_{key}": value for key, value in ranking.items()},
        "actor_q_below_best_of_21": float((q.max(1) - q_actor).mean()),
        "actor_turns_the_true_way": float((np.sign(actor[:, 0]) == np.sign(true_gap))[clear].mean()),
        "actor_mean_abs_action": float(np.abs(actor).mean()),
        "states": n,
    }


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--critics", nargs="+", required=True, help="trained HJDDPG models (model.zip or checkpoints)")
    parser.add_argument("--states", type=int, default=1000, help="states near the hazards")
    parser.add_argument("--name", default="probe_actor", help="result file stem")
    args = parser.parse_args()
    th.set_num_threads(1)
    rows = {path: probe(path, args.states) for path in args.critics}
    save(args.name, {"gamma": GAMMA, "turns": len(TURNS), "critics": rows})
    for path, row in rows.items():
        sign, best = row["critic_gap_sign_agreement"], row["critic_argmax_is_best_turn"]
        below, true_way = row["actor_q_below_best_of_21"], row["actor_turns_the_true_way"]
        print(f"{path}: critic sign {sign:.2f}, best turn {best:.2f}; actor {below:.4f} below, true way {true_way:.2f}")
