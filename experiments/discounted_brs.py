"""How far the exact discounted BRS lies from the true one: the best BRS score a critic trained at ``gamma`` can get.

An HJ critic learns the discounted equation ``V = (1 - gamma) h + gamma min(h, max_a V')``, whose unsafe set
``{V < 0}`` shrinks as ``gamma`` falls: a failure many steps ahead weighs less than the positive margins before it.
The quickstart compares its critic with the undiscounted BRS (``gamma = 1``). This benchmark solves both on the grid
(:func:`~sb3_hjsafe.eval.brs.solve_dubins_brs`) and scores each discounted solution as the quickstart scores a
critic (:func:`~sb3_hjsafe.eval.brs.compare_unsafe_sets`, theta = 0, the 61 x 61 grid of ``brs_comparison``).
Results: ``benchmarks/results/discounted_brs.json``.

    python -m experiments.discounted_brs                      # gammas 0.95 0.975 0.9875 0.99
"""

from __future__ import annotations

import argparse

from benchmarks.common import save
from sb3_hjsafe.envs import DubinsCarEnv
from sb3_hjsafe.eval.brs import compare_unsafe_sets, solve_dubins_brs

#: the quickstart's grid step over the solver's 121 points (``brs_comparison``'s 61 x 61 grid)
STEP = 2


def main(gammas: list[float]) -> dict[str, dict[str, float]]:
    env = DubinsCarEnv()
    truth = solve_dubins_brs(env).slice_at(0.0)[::STEP, ::STEP]
    rows = {}
    for gamma in gammas:
        discounted = solve_dubins_brs(env, gamma=gamma).slice_at(0.0)[::STEP, ::STEP]
        rows[str(gamma)] = compare_unsafe_sets(discounted, truth)
    save("discounted_brs", {"theta": 0.0, "grid": len(truth), "gammas": rows})
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gammas", type=float, nargs="+", default=[0.95, 0.975, 0.9875, 0.99])
    for gamma, row in main(parser.parse_args().gammas).items():
        print(f"gamma {gamma}: " + ", ".join(f"{key} {value:.3f}" for key, value in row.items()))
