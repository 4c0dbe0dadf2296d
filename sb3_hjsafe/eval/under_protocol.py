"""One evaluation under an :class:`~sb3_hjsafe.eval.protocol.EvaluationProtocol` and a
:class:`~sb3_hjsafe.eval.protocol.ShieldRule`: tau (and the critic) chosen on the validation episodes where the rule
says ``tau: auto``, then the nominal alone and shielded on the test episodes, and what the results file records of
how it was made. ``sb3-hjsafe evaluate`` and the task experiments run it; none of them chooses tau its own way.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym

from sb3_hjsafe.eval.closed_loop import compare_with_and_without_shield, select_critic
from sb3_hjsafe.eval.nominal_mode import acting
from sb3_hjsafe.eval.protocol import CRITERIA, EvaluationProtocol, ShieldRule, provenance


def evaluate_under(
    protocol: EvaluationProtocol,
    rule: ShieldRule,
    make_env: Callable[[], gym.Env],
    make_nominal: Callable[[gym.Env], Any],
    critics: Mapping[str, Any],
    world_model: Any = None,
    files: Mapping[str, str | Path | None] | None = None,
    side_by_side: int = 1,
    progress_bar: bool = True,
) -> dict[str, Any]:
    """The report of :func:`~sb3_hjsafe.eval.closed_loop.compare_with_and_without_shield` under ``protocol`` and
    ``rule``, with ``tau_validation`` (the rows of the choice), ``critic`` (the chosen one's name, with
    ``protocol.checkpoints``) and :func:`~sb3_hjsafe.eval.protocol.provenance`.

    :param make_nominal: ``env -> agent``, acting as ``protocol.nominal_mode`` says (wrapped here).
    :param critics: name -> critic, in training order: one (``{"final": model}``), or a run's checkpoints and final
        model where ``protocol.checkpoints`` (:func:`sb3_hjsafe.zoo.run.run_critics`); the last is used where the
        rule fixes tau.
    :param files: the protocol and rule files the values were read from (``{"protocol": path, "rule": path}``).
    :param side_by_side: validation episodes run at a time (how the protocol runs, not part of it).
    """
    if not critics:
        raise ValueError("critics must hold at least one critic")
    nominal = acting(make_nominal, protocol.nominal_mode, seed=protocol.test_seed)
    options = rule.filter_options()
    keys: dict[str, Any] = {"failure_key": protocol.failure_key, "success_key": protocol.success_key}
    criterion = CRITERIA.get(protocol.tau_criterion)  # its info mean (speed) is reported beside the test numbers too
    info_means = (criterion.info_mean,) if criterion is not None and criterion.info_mean else ()
    validation: list[dict[str, Any]] = []
    name = list(critics)[-1]
    if rule.tau == "auto":
        name, tau, validation = select_critic(
            make_env,
            nominal,
            critics if protocol.checkpoints else {name: critics[name]},
            candidates=protocol.tau_candidates,
            n_episodes=protocol.validation_episodes,
            seed=protocol.validation_seed,
            max_steps=protocol.max_steps,
            success_tolerance=protocol.tau_tolerance,
            criterion=protocol.tau_criterion,
            world_model=world_model,
            side_by_side=side_by_side,
            progress_bar=progress_bar,
            **options,
            **keys,
        )
    else:
        tau = float(rule.tau)
    report = compare_with_and_without_shield(
        make_env,
        nominal,
        critics[name],
        tau=tau,
        n_episodes=protocol.test_episodes,
        seed=protocol.test_seed,
        max_steps=protocol.max_steps,
        world_model=world_model,
        progress_bar=progress_bar,
        info_means=info_means,
        **options,
        **keys,
    )
    report["tau_validation"] = validation
    if protocol.checkpoints:
        report["critic"] = name
    report["nominal_mode"] = protocol.nominal_mode
    if side_by_side != 1:
        report["validation_side_by_side"] = side_by_side
    report.update(provenance(protocol, rule, dict(files or {})))
    return report
