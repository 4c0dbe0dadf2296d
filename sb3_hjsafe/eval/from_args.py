"""``sb3-hjsafe evaluate``'s options as one :class:`EvaluationProtocol` and one :class:`ShieldRule`.

The options are the fields of the two objects; ``--protocol FILE`` and ``--rule FILE`` give them from YAML instead,
and then the options they hold may not be given on the command line too (a results file must be explainable by its
files alone).
"""

from __future__ import annotations

import argparse
from typing import Any

from sb3_hjsafe.eval.protocol import EvaluationProtocol, ShieldRule

#: command-line option -> protocol field
PROTOCOL_OPTIONS = {
    "seed": "test_seed",
    "episodes": "test_episodes",
    "validation_seed": "validation_seed",
    "validation_episodes": "validation_episodes",
    "max_steps": "max_steps",
    "starts": "starts",
    "tau_criterion": "tau_criterion",
    "tau_tolerance": "tau_tolerance",
    "tau_candidates": "tau_candidates",
    "checkpoints": "checkpoints",
    "nominal_mode": "nominal_mode",
    "failure_key": "failure_key",
    "success_key": "success_key",
}
#: command-line option -> rule field
RULE_OPTIONS = {
    "tau": "tau",
    "mode": "mode",
    "fallback": "fallback",
    "rescale_gaps": "rescale_gaps",
    "world_model": "world_model",
    "nominal_keys": "nominal_keys",
    "critic_keys": "critic_keys",
}
#: the tau choice's own options, which a fixed tau leaves nothing to do for
TAU_CHOICE_FIELDS = ("tau_criterion", "tau_tolerance", "tau_candidates", "checkpoints")


def option_defaults() -> dict[str, Any]:
    """The command line's defaults: those of the two objects (``None`` where the objects' own default applies)."""
    protocol, rule = EvaluationProtocol(), ShieldRule(tau=0.0)  # the command line's tau is 0 unless given
    defaults = {option: getattr(protocol, name) for option, name in PROTOCOL_OPTIONS.items()}
    defaults.update({option: getattr(rule, name) for option, name in RULE_OPTIONS.items()})
    defaults["tau_candidates"] = None  # nargs="+": None stands for the protocol's default candidates
    return defaults


def protocol_and_rule(args: argparse.Namespace) -> tuple[EvaluationProtocol, ShieldRule]:
    """The protocol and rule of ``evaluate``'s options (``args.protocol`` / ``args.rule``: files that give them).

    :raises ValueError: an option is given beside the file that fixes it, or the two do not fit together (the
        tau choice's options with a fixed tau).
    """
    defaults = option_defaults()
    protocol = _built(EvaluationProtocol, args, args.protocol, PROTOCOL_OPTIONS, defaults, "--protocol")
    rule = _built(ShieldRule, args, args.rule, RULE_OPTIONS, defaults, "--rule")
    if rule.tau != "auto":
        chosen = EvaluationProtocol()
        for name in TAU_CHOICE_FIELDS:
            if getattr(protocol, name) == getattr(chosen, name):
                continue
            if args.protocol is not None:  # the file says how tau is chosen: the rule must leave it to it
                raise ValueError(
                    f"the protocol {args.protocol} chooses tau ({name}: {getattr(protocol, name)}), but tau is fixed at "
                    f"{rule.tau}: give --tau auto (or a rule file with tau: auto)"
                )
            option = "--" + next(o for o, f in PROTOCOL_OPTIONS.items() if f == name).replace("_", "-")
            raise ValueError(f"{option} needs --tau auto (got --tau {rule.tau}): it is part of how tau is chosen")
    return protocol, rule


#: options whose ``None`` stands for the default (not a value of the field)
NONE_IS_DEFAULT = ("fallback", "tau_candidates")


def _built(
    cls: Any, args: argparse.Namespace, path: str | None, options: dict[str, str], defaults: dict[str, Any], flag: str
) -> Any:
    """``cls`` from the options that differ from their defaults, or from the file at ``path`` where none does."""
    given = {
        name: getattr(args, option)
        for option, name in options.items()
        if getattr(args, option) != defaults[option] and not (getattr(args, option) is None and option in NONE_IS_DEFAULT)
    }
    if path is None:
        if cls is ShieldRule:
            given.setdefault("tau", 0.0)
        return cls(**given)
    if given:
        flags = ", ".join("--" + option.replace("_", "-") for option, name in options.items() if name in given)
        raise ValueError(f"{flags}: set in the file of {flag} {path}; give each option in one place only")
    return cls.load(path)
