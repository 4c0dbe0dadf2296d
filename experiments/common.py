"""What the task experiments share: evaluations cached in their run folders, filters named on the command line,
protocol and rule files with a command line's replaced fields, the trade-off rows, the summary over training
seeds. Results files are written by :func:`benchmarks.common.save` (into ``benchmarks/results/``, with the CPU)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from benchmarks.common import spread
from sb3_hjsafe.common.utils import write_json_atomic
from sb3_hjsafe.eval.pass_log import PassLog
from sb3_hjsafe.eval.protocol import EvaluationProtocol, ShieldRule, provenance
from sb3_hjsafe.zoo.run import critic_digests


def cached_evaluation(path: Path, protocol: dict[str, Any], evaluate: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """A run's evaluation, kept in its folder: read back when an earlier one followed the same ``protocol``.

    A benchmark run again with more training seeds then evaluates only the new runs; delete the file (or change
    the protocol: episodes, seeds, tau candidates, agent) to evaluate again.

    :param path: the cache file, inside the run's folder.
    :param protocol: what the evaluation depends on besides the run (JSON values).
    :param evaluate: computes the evaluation.
    """
    if path.is_file():
        result = json.loads(path.read_text())
        if result.get("protocol") == protocol:
            return result
    result = {"protocol": protocol, **evaluate()}
    write_json_atomic(path, result)
    return result


def parse_filter(text: str) -> tuple[str, Path, list[float] | None]:
    """``"NAME=RUN:TAU,TAU,..."`` -> (name, run folder, taus); ``"NAME=RUN"`` -> (name, run folder, ``None``: the
    protocol's candidates)."""
    name, sep, rest = text.partition("=")
    run, sep2, taus = rest.rpartition(":")
    if not (sep and name and rest):
        raise argparse.ArgumentTypeError(f"expected NAME=RUN or NAME=RUN:TAU,TAU,..., got {text!r}")
    if not sep2:
        return name, Path(rest), None
    try:
        return name, Path(run), [float(tau) for tau in taus.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"the taus of {text!r} must be numbers: NAME=RUN:TAU,TAU,...") from None


def protocol_and_rule(
    protocol_file: Path,
    rule_file: Path,
    protocol_fields: dict[str, Any] | None = None,
    rule_fields: dict[str, Any] | None = None,
) -> tuple[EvaluationProtocol, ShieldRule, dict[str, Any]]:
    """The protocol and the rule of two files, with the fields a command line replaces (``None`` values: as the file
    says), and what a results file records of them (:func:`~sb3_hjsafe.eval.protocol.provenance`, the replaced fields
    under ``overrides``: then the values differ from the files' hashes)."""
    protocol, rule = EvaluationProtocol.load(protocol_file), ShieldRule.load(rule_file)
    replaced = {
        "protocol": {k: v for k, v in (protocol_fields or {}).items() if v is not None and v != getattr(protocol, k)},
        "rule": {k: v for k, v in (rule_fields or {}).items() if v is not None and v != getattr(rule, k)},
    }
    protocol, rule = dataclasses.replace(protocol, **replaced["protocol"]), dataclasses.replace(rule, **replaced["rule"])
    made = provenance(protocol, rule, {"protocol": protocol_file, "rule": rule_file})
    if replaced["protocol"] or replaced["rule"]:
        made["overrides"] = {name: fields for name, fields in replaced.items() if fields}
    return protocol, rule, made


def filter_results(
    filters: list[tuple[str, Path, list[float] | None]],
    protocol: EvaluationProtocol,
    key: dict[str, Any],
    cache: str,
    evaluate: Callable[[Path, EvaluationProtocol], dict[str, Any]],
    progress: tuple[str, str],
) -> dict[str, Any]:
    """Each filter run's evaluation (cached in its folder), with the share of the nominal's violations and of its
    progress that the validation-chosen tau keeps.

    :param filters: ``(name, run folder, taus)`` of each filter; its taus (in its margin's units) replace the
        protocol's candidates, ``None`` keeps them.
    :param protocol: the evaluation protocol.
    :param key: what every evaluation depends on besides the run and its protocol (the agent, the rule).
    :param cache: the cache file's name inside each run folder.
    :param evaluate: ``evaluate(run, protocol, log)`` -> ``{"tau", "alone", "shielded": {str(tau): row}, ...}``;
        ``log`` (:class:`~sb3_hjsafe.eval.pass_log.PassLog`, in the run's folder beside the cache) keeps each pass as
        it ends, so that a stopped evaluation resumes, and is deleted once the evaluation is cached.
    :param progress: ``(row key, name)`` of the task's progress, e.g. ``("success_rate", "success")``: the share
        kept is stored as ``kept_<name>``.
    """
    row_key, name_of_progress = progress
    results: dict[str, Any] = {}
    passes = cache.replace(".json", ".passes.json")

    def logged(run: Path, own: EvaluationProtocol) -> dict[str, Any]:
        context = {**key, "protocol": own.to_dict(), "critics": critic_digests(run / "model.zip", own.checkpoints)}
        log = PassLog(run / passes, context)
        if log.resumed:
            print(f"{run}: resuming its evaluation, {log.resumed} passes read back")
        made = evaluate(run, own, log)
        return {**made, "passes_resumed": log.resumed} if log.resumed else made

    for name, run, taus in filters:
        own = protocol if taus is None else dataclasses.replace(protocol, tau_candidates=tuple(taus))
        result = cached_evaluation(run / cache, {**key, "protocol": own.to_dict()}, lambda run=run, own=own: logged(run, own))
        (run / passes).unlink(missing_ok=True)  # cached: its passes are done with
        chosen, alone = result["shielded"][str(result["tau"])], result["alone"]
        results[name] = {
            "run": str(run),
            **result,
            "kept_violations": chosen["violations_per_episode"] / max(alone["violations_per_episode"], 1e-9),
            f"kept_{name_of_progress}": chosen[row_key] / max(alone[row_key], 1e-9),
        }
    return results


def tradeoff_rows(made: dict[str, Any], summary_row: Callable[[list[Any]], dict[str, Any]]) -> dict[str, Any]:
    """:func:`~sb3_hjsafe.eval.under_protocol.tradeoff_under`'s episodes as a task's summary rows (``summary_row``),
    the shielded ones keyed by ``str(tau)``."""
    return {
        "critic": made["critic"],
        "tau": made["tau"],
        "tau_validation": made["tau_validation"],
        "alone": summary_row(made["alone"]),
        "shielded": {str(tau): summary_row(episodes) for tau, episodes in made["shielded"].items()},
    }


#: a filter named "NAME, seed K" is one training draw of the filter NAME
SEED_SUFFIX = ", seed "


def over_seeds(results: dict[str, Any], progress: str) -> dict[str, Any]:
    """The mean and spread over training seeds of what each filter's chosen tau keeps.

    Filters named ``"NAME, seed K"`` (see :func:`filter_results`) are draws of one filter ``NAME``; each group gets
    ``kept_violations`` and ``kept_<progress>`` as :func:`spread` of its draws, with ``seeds`` naming them.
    """
    groups: dict[str, list[dict[str, Any]]] = {}
    for name, result in results.items():
        base, sep, _ = name.partition(SEED_SUFFIX)
        if sep:
            groups.setdefault(base, []).append({"name": name, **result})
    return {
        base: {
            "seeds": [draw["name"] for draw in draws],
            "kept_violations": spread([draw["kept_violations"] for draw in draws]),
            f"kept_{progress}": spread([draw[f"kept_{progress}"] for draw in draws]),
        }
        for base, draws in groups.items()
    }
