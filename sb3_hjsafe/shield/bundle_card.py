"""The model card and the results file of a filter bundle (:mod:`sb3_hjsafe.shield.bundle`): the README the
Hugging Face hub shows, with the metadata it indexes, and the evaluation's numbers in the hub's format."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import yaml

from sb3_hjsafe.common.utils import is_finite_number
from sb3_hjsafe.shield.bundle_format import MANIFEST_FILE

#: the model card's tags besides the environment id (the hub lists the model under each)
CARD_TAGS = ("stable-baselines3", "sb3-hjsafe", "safe-rl", "reinforcement-learning", "deep-reinforcement-learning")
#: the summary fields of an evaluation that become the card's metrics, with their names there
CARD_METRICS = {
    "violations_per_episode": "violations per episode",
    "success_rate": "success rate",
    "interventions_per_episode": "interventions per episode",
}


def _summaries(evaluation: Mapping[str, Any] | None) -> dict[str, Mapping[str, Any]]:
    """The per-filter summaries of an evaluation: those of a with/without-shield report, or the mapping itself."""
    if evaluation is None:
        return {}
    found = {key: evaluation[key] for key in ("shielded", "unshielded") if isinstance(evaluation.get(key), Mapping)}
    if not found and "violations_per_episode" in evaluation:  # a single summary (an EvaluationSummary as a dict)
        found = {"shielded": evaluation}
    return found


def finite_or_none(value: Any) -> float | None:
    """``value`` as a float where it is a finite number, else ``None`` (what the card leaves out)."""
    return float(value) if is_finite_number(value) else None


def _returns(evaluation: Mapping[str, Any] | None) -> tuple[float, float] | None:
    """Mean and standard deviation of the shielded episodes' returns, where the evaluation lists its episodes."""
    rows = (evaluation or {}).get("shielded_episodes")
    if not isinstance(rows, Sequence) or not rows:
        return None
    returns = [finite_or_none(row.get("episode_return")) if isinstance(row, Mapping) else None for row in rows]
    if any(value is None for value in returns):  # the mean of some of the episodes would misstate the filter
        return None
    array = np.asarray(returns, dtype=np.float64)
    return float(array.mean()), float(array.std())


def results_of(env_id: str | None, tau: float, mode: str, evaluation: Mapping[str, Any] | None) -> dict[str, Any]:
    results: dict[str, Any] = {"env_id": env_id, "tau": tau, "mode": mode}
    summaries = _summaries(evaluation)
    shielded = summaries.get("shielded", {})
    if "n_episodes" in shielded:
        results["n_eval_episodes"] = shielded["n_episodes"]
    returns = _returns(evaluation)
    if returns is not None:  # the keys huggingface_sb3 writes, so that tools reading its results.json read these
        results["mean_reward"], results["std_reward"] = returns
    return {**results, **{key: dict(value) for key, value in summaries.items()}}


# ---------------------------------------------------------------------------------------------- the model card
def _card_metadata(name: str, env_id: str | None, evaluation: Mapping[str, Any] | None) -> dict[str, Any]:
    metadata: dict[str, Any] = {
        "library_name": "stable-baselines3",
        "tags": [*([env_id] if env_id else []), *CARD_TAGS],
    }
    shielded = _summaries(evaluation).get("shielded", {})
    metrics = [
        {"type": key, "value": value, "name": label}
        for key, label in CARD_METRICS.items()
        if (value := finite_or_none(shielded.get(key))) is not None
    ]
    returns = _returns(evaluation)
    if returns is not None:
        spread = f"{returns[0]:.2f} +/- {returns[1]:.2f}"  # huggingface_sb3's form of the value
        metrics.append({"type": "mean_reward", "value": spread, "name": "mean_reward"})
    if metrics:
        dataset = env_id or "unspecified environment"
        metadata["model-index"] = [
            {
                "name": name,
                "results": [
                    {
                        "task": {"type": "reinforcement-learning", "name": "reinforcement-learning"},
                        "dataset": {"name": dataset, "type": dataset},
                        "metrics": metrics,
                    }
                ],
            }
        ]
    return metadata


def _format_value(value: Any) -> str:
    number = finite_or_none(value)
    return "n/a" if number is None else f"{number:.2f}"


def _evaluation_table(evaluation: Mapping[str, Any] | None) -> str:
    summaries = _summaries(evaluation)
    if not summaries:
        return "No evaluation was saved with this filter.\n"
    header = "| filter | " + " | ".join(CARD_METRICS.values()) + " |"
    lines = [header, "|---|" + "---:|" * len(CARD_METRICS)]
    for filter_name, summary in summaries.items():
        lines.append(f"| {filter_name} | " + " | ".join(_format_value(summary.get(key)) for key in CARD_METRICS) + " |")
    episodes = summaries.get("shielded", {}).get("n_episodes")
    note = f"\nOn {episodes} evaluation episodes.\n" if episodes is not None else "\n"
    return "\n".join(lines) + "\n" + note


def model_card(manifest: Mapping[str, Any]) -> str:
    name, env_id, evaluation = manifest["name"], manifest["env_id"], manifest["evaluation"]
    front = yaml.safe_dump(_card_metadata(name, env_id, evaluation), sort_keys=False, allow_unicode=True)
    on_env = f" on **{env_id}**" if env_id else ""
    parts = [f"the {manifest['algorithm']} critic `{manifest['critic']}`"]
    if manifest["world_model"]:
        parts.append(f"the latent world model `{manifest['world_model']}/`")
    if manifest["classifier"]:
        parts.append(f"the failure classifier `{manifest['classifier']}`")
    if manifest["mode"] == "lookahead":
        rule = "the nominal action is kept unless the world model's next latent has `max_a Q(z_hat, a) < tau`"
    elif manifest.get("rescale_gaps"):
        rule = (
            "the nominal action is kept unless `V(z) + (1 - alpha) (Q(z, a_nom) - V(z)) < tau`, its value with the "
            "action gap that the critic's advantage learning (`alpha`) widened undone"
        )
    else:
        rule = "the nominal action is kept unless `Q(z, a_nom) < tau`"
    replacement = (
        "the action the agent scores highest among those whose own value passes the same test (the critic's safest "
        "where none does)"
        if manifest.get("fallback") == "preferred"
        else "the critic's safest action"
    )
    return f"""---
{front}---

# **{name}**: a latent Hamilton-Jacobi safety filter{on_env}

A least-restrictive safety filter made with `sb3_hjsafe`.
Mode `{manifest["mode"]}`, `tau = {manifest["tau"]!r}`: {rule}; otherwise {replacement} replaces it.

The bundle holds {", ".join(parts)}, and `{MANIFEST_FILE}`: the settings and the SHA-256 of every file.

## Evaluation

{_evaluation_table(evaluation)}
## Usage (with sb3_hjsafe)

```python
from sb3_hjsafe.shield.bundle import load_filter_bundle
from sb3_hjsafe.shield.bundle_hub import pull_filter_bundle

bundle = load_filter_bundle(pull_filter_bundle("<this repository's id>"))  # or the path of a local copy
shield = bundle.safety_filter()
action, info = shield.decide(observation, nominal_action)  # info["intervened"], info["value"]
```

The critic alone loads with `{manifest["algorithm"]}.load("{manifest["critic"]}")`
(`from sb3_hjsafe import {manifest["algorithm"]}`).
Loading the bundle checks every file against its checksum: a file edited after the bundle was saved, this card
included, is refused.
"""
