"""One evaluation under an :class:`~sb3_hjsafe.eval.protocol.EvaluationProtocol` and a
:class:`~sb3_hjsafe.eval.protocol.ShieldRule`: tau (and the critic) chosen on the validation episodes where the rule
says ``tau: auto`` (:func:`choose_under`), then the nominal alone and shielded on the test episodes
(:func:`evaluate_under`; :func:`tradeoff_under` at every candidate tau), and what the results file records of how it
was made. ``sb3-hjsafe evaluate``, the quickstart and the task experiments run them; none chooses tau its own way.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import gymnasium as gym

from sb3_hjsafe.eval.closed_loop import EpisodeResult, compare_with_and_without_shield, run_episodes, select_critic
from sb3_hjsafe.eval.nominal_mode import acting
from sb3_hjsafe.eval.pass_log import PassLog
from sb3_hjsafe.eval.protocol import CRITERIA, EvaluationProtocol, ShieldRule, provenance
from sb3_hjsafe.shield import KeyedPolicy, ShieldedPolicy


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
    log: PassLog | None = None,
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
    :param log: the validation passes kept as each ends and read back on a resumed run
        (:class:`~sb3_hjsafe.eval.pass_log.PassLog`).
    """
    nominal = acting(make_nominal, protocol.nominal_mode, seed=protocol.test_seed)
    options = rule.filter_options()
    keys: dict[str, Any] = {"failure_key": protocol.failure_key, "success_key": protocol.success_key}
    criterion = CRITERIA.get(protocol.tau_criterion)  # its info mean (speed) is reported beside the test numbers too
    info_means = (criterion.info_mean,) if criterion is not None and criterion.info_mean else ()
    name, tau, validation = choose_under(
        protocol, rule, make_env, nominal, critics, world_model, side_by_side, progress_bar, log
    )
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


def choose_under(
    protocol: EvaluationProtocol,
    rule: ShieldRule,
    make_env: Callable[[], gym.Env],
    nominal: Callable[[gym.Env], Any],
    critics: Mapping[str, Any],
    world_model: Any = None,
    side_by_side: int = 1,
    progress_bar: bool = True,
    log: PassLog | None = None,
) -> tuple[str, float, list[dict[str, Any]]]:
    """The critic's name, tau and the validation rows of the choice: by
    :func:`~sb3_hjsafe.eval.closed_loop.select_critic` on the validation episodes where the rule says ``tau: auto``
    (among the critics where ``protocol.checkpoints``, else of the last), the rule's own tau and no rows where not.

    :param nominal: ``env -> agent``, already acting as ``protocol.nominal_mode`` says.
    """
    if not critics:
        raise ValueError("critics must hold at least one critic")
    name = list(critics)[-1]
    if rule.tau != "auto":
        return name, float(rule.tau), []
    return select_critic(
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
        log=log,
        failure_key=protocol.failure_key,
        success_key=protocol.success_key,
        **rule.filter_options(),
    )


def tradeoff_under(
    protocol: EvaluationProtocol,
    rule: ShieldRule,
    make_env: Callable[[], gym.Env],
    make_nominal: Callable[[gym.Env], Any],
    critics: Mapping[str, Any],
    world_model: Any = None,
    side_by_side: int = 1,
    progress_bar: bool = True,
    log: PassLog | None = None,
) -> dict[str, Any]:
    """The choice of :func:`evaluate_under` (critic and tau on the validation episodes), then the trade-off over
    tau: the nominal alone and the chosen critic's filter at every candidate tau on the test episodes, each policy
    with a nominal of its own (so that each draws the same per-episode noise).

    :param log: the validation and test passes kept as each ends and read back on a resumed run
        (:class:`~sb3_hjsafe.eval.pass_log.PassLog`).
    :return: ``critic`` (the chosen one's name), ``tau``, ``tau_validation`` (the rows of the choice), ``alone`` (the
        nominal's test episodes, :class:`~sb3_hjsafe.eval.closed_loop.EpisodeResult`) and ``shielded`` (tau ->
        episodes, every candidate).
    """
    nominal = acting(make_nominal, protocol.nominal_mode, seed=protocol.test_seed)
    choice = choose_under(protocol, rule, make_env, nominal, critics, world_model, side_by_side, progress_bar, log)
    name, chosen, validation = choice
    options = rule.filter_options()
    env = make_env()

    def test(policy: Callable[[], Any], desc: str) -> list[EpisodeResult]:
        key = f"test: {desc}"  # the test passes are kept in the log too, beside the validation's
        stored = log.get(key) if log is not None else None
        if stored is not None:
            return [EpisodeResult(**episode) for episode in stored["episodes"]]
        episodes = run_episodes(
            env, policy(), protocol.test_episodes, protocol.test_seed, protocol.max_steps, protocol.failure_key,
            desc, progress_bar, protocol.success_key,
        )  # fmt: skip
        if log is not None:
            log.put(key, {"episodes": [asdict(episode) for episode in episodes]})
        return episodes

    def filtered(tau: float) -> Callable[[], Any]:
        return lambda: ShieldedPolicy.from_rule(nominal(env), critics[name], rule, tau, world_model)

    alone = test(lambda: KeyedPolicy(nominal(env), options["nominal_keys"]), "nominal alone")
    taus = protocol.tau_candidates if rule.tau == "auto" else (chosen,)
    shielded = {tau: test(filtered(tau), f"tau={tau:g}") for tau in taus}
    env.close()
    return {"critic": name, "tau": chosen, "tau_validation": validation, "alone": alone, "shielded": shielded}
