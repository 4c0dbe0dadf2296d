"""The evaluation protocol and the shield rule as values, each a YAML file fixed before an evaluation runs.

:class:`EvaluationProtocol` is what an evaluation runs: the test and validation seeds and counts, the starts, the
episode length, the tau criterion (one of :data:`CRITERIA`) and its tolerance, the candidate taus, whether the
critic is chosen among a run's checkpoints, how the nominal acts, the ``info`` keys of failure and success, and
the options the evaluation environment is made with (``env_kwargs``: whether a failure ends the episode, say).
:class:`ShieldRule` is the filter it evaluates: tau (a number, or ``"auto"``: chosen by the protocol), the switching
mode, the fallback, gap rescaling, the world model and the observation keys. Both are read from and written to YAML
(``zoo_configs/protocols/``, ``zoo_configs/rules/``); a results file records each one's content and SHA-256
(:func:`provenance`), so that a reader can check that the files were committed before the numbers were seen.

    >>> protocol = EvaluationProtocol.load("zoo_configs/protocols/dubins.yml")  # doctest: +SKIP
    >>> protocol.test_seeds                                                       # doctest: +SKIP
    range(10000, 10050)
"""

from __future__ import annotations

import dataclasses
import subprocess
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from sb3_hjsafe.common.utils import check_finite_number, is_finite_number, sha256_file, write_text_atomic
from sb3_hjsafe.eval.nominal_mode import parse_nominal_mode

#: the first test seed, the first validation seed and their counts: the defaults of every evaluation
TEST_SEED, TEST_EPISODES = 10_000, 50
VALIDATION_SEED, VALIDATION_EPISODES = 20_000, 20
#: the switching margins tau is chosen from by default, in the units of the true Dubins margin
TAU_CANDIDATES = (0.0, 0.05, 0.1, 0.2, 0.3)


@dataclass(frozen=True)
class Criterion:
    """What a chosen tau keeps of the nominal's performance on the validation episodes."""

    #: the field of :class:`~sb3_hjsafe.eval.closed_loop.EvaluationSummary` it reads; for ``info_mean``, the key
    #: of ``info`` whose per-step mean it reads
    summary_field: str
    description: str
    info_mean: str | None = None


#: the named tau criteria; ``"auto"`` is the success rate where the environment reports success, else the return
CRITERIA: dict[str, Criterion] = {
    "success_rate": Criterion("success_rate", "the share of episodes that succeed"),
    "successes": Criterion("successes_per_episode", "successes per episode (goals reached, where a task has several)"),
    "return": Criterion("mean_return", "the mean return (progress of a task without success; assumed positive)"),
    "speed": Criterion("info_means", "the mean of info['speed'] over every step (highway-env's speed)", "speed"),
}
CRITERION_NAMES = ("auto", *CRITERIA)
#: the starts an evaluation can use: the env's own, those outside the true BRS (Dubins cars), or by env
STARTS = ("auto", "all", "recoverable")


def resolve_criterion(name: str, reports_success: bool) -> Criterion:
    """The criterion ``name`` stands for (``"auto"``: success rate or return, as the environment reports success)."""
    if name == "auto":
        return CRITERIA["success_rate" if reports_success else "return"]
    if name not in CRITERIA:
        raise ValueError(f"unknown tau criterion {name!r}; valid: {list(CRITERION_NAMES)}")
    return CRITERIA[name]


@dataclass(frozen=True)
class EvaluationProtocol:
    """How an evaluation runs (see the module's docstring); every field is checked when it is made."""

    test_seed: int = TEST_SEED
    test_episodes: int = TEST_EPISODES
    validation_seed: int = VALIDATION_SEED
    validation_episodes: int = VALIDATION_EPISODES
    max_steps: int = 500
    starts: str = "auto"
    tau_criterion: str = "auto"
    tau_tolerance: float = 0.9
    tau_candidates: tuple[float, ...] = TAU_CANDIDATES
    checkpoints: bool = False
    nominal_mode: str = "deterministic"
    failure_key: str = "failure"
    success_key: str | None = "success"
    #: ``gym.make`` options of the evaluation environment that the protocol fixes (``{terminate_on_failure: true}``
    #: where a failure ends the episode); they override the evaluating code's own defaults and are overridden only
    #: by options given on the command line (``sb3-hjsafe evaluate`` reports the options it ran with)
    env_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.env_kwargs, Mapping) or not all(isinstance(key, str) for key in self.env_kwargs):
            raise ValueError(f"protocol field env_kwargs must be a mapping of gym.make options, got {self.env_kwargs!r}")
        object.__setattr__(self, "env_kwargs", dict(self.env_kwargs))
        for name in ("test_episodes", "validation_episodes", "max_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"protocol field {name} must be a whole number of at least 1, got {value!r}")
        for name in ("test_seed", "validation_seed"):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int):
                raise ValueError(f"protocol field {name} must be a whole number, got {getattr(self, name)!r}")
        if set(self.test_seeds) & set(self.validation_seeds):
            raise ValueError(
                f"the validation seeds {_span(self.validation_seeds)} overlap the test seeds {_span(self.test_seeds)}: "
                "tau must not be chosen on test episodes"
            )
        if self.starts not in STARTS:
            raise ValueError(f"unknown starts {self.starts!r}; valid: {list(STARTS)}")
        if self.tau_criterion not in CRITERION_NAMES:
            raise ValueError(f"unknown tau criterion {self.tau_criterion!r}; valid: {list(CRITERION_NAMES)}")
        if not is_finite_number(self.tau_tolerance) or self.tau_tolerance < 0:
            raise ValueError(f"protocol field tau_tolerance must be a finite number >= 0, got {self.tau_tolerance!r}")
        candidates = tuple(check_finite_number("a tau candidate", tau) for tau in self.tau_candidates)
        if not candidates:
            raise ValueError("protocol field tau_candidates must hold at least one tau")
        object.__setattr__(self, "tau_candidates", candidates)
        if not isinstance(self.checkpoints, bool):
            raise ValueError(f"protocol field checkpoints must be true or false, got {self.checkpoints!r}")
        parse_nominal_mode(self.nominal_mode)

    @property
    def test_seeds(self) -> range:
        return range(self.test_seed, self.test_seed + self.test_episodes)

    @property
    def validation_seeds(self) -> range:
        return range(self.validation_seed, self.validation_seed + self.validation_episodes)

    @classmethod
    def from_dict(cls, data: Any, source: str = "protocol") -> EvaluationProtocol:
        return _from_dict(cls, data, source)

    @classmethod
    def load(cls, path: str | Path) -> EvaluationProtocol:
        return cls.from_dict(_read_yaml(path), str(path))

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)

    def save(self, path: str | Path) -> Path:
        return _write_yaml(path, self.to_dict())


@dataclass(frozen=True)
class ShieldRule:
    """The filter an evaluation runs (see the module's docstring)."""

    tau: float | str = "auto"
    mode: str = "critic"
    fallback: str = "safest"
    rescale_gaps: bool = False
    world_model: str | None = None
    nominal_keys: tuple[str, ...] | None = None
    critic_keys: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        from sb3_hjsafe.shield.critic import FALLBACKS
        from sb3_hjsafe.shield.filter import MODES

        if self.tau != "auto" and not is_finite_number(self.tau):
            raise ValueError(f"rule field tau must be a finite number or 'auto', got {self.tau!r}")
        if self.mode not in MODES:
            raise ValueError(f"unknown shield mode {self.mode!r}; valid: {list(MODES)}")
        if (self.mode == "lookahead") != (self.world_model is not None):
            raise ValueError(f"mode 'lookahead' needs a world_model and only it reads one; got mode={self.mode!r}")
        if self.fallback not in FALLBACKS:
            raise ValueError(f"unknown fallback {self.fallback!r}; valid: {list(FALLBACKS)}")
        for name in ("nominal_keys", "critic_keys"):
            keys = getattr(self, name)
            if isinstance(keys, str):
                object.__setattr__(self, name, (keys,))
            elif keys is not None:
                object.__setattr__(self, name, tuple(keys))

    def output_name(self, protocol: EvaluationProtocol) -> str:
        """The results file's name (no suffix) for this rule under ``protocol``: one name per choice that changes
        the numbers, so that evaluations of several rules of one critic sit side by side."""
        name = "evaluation" if self.mode == "critic" else f"evaluation_{self.mode}"
        name += "_rescaled" if self.rescale_gaps else ""
        name += "" if self.fallback == "safest" else f"_{self.fallback}"
        name += "_checkpoints" if protocol.checkpoints else ""
        return name + ("" if protocol.nominal_mode == "deterministic" else "_" + protocol.nominal_mode.replace(":", ""))

    def chosen_tau(self, tau: float | None = None) -> float:
        """The rule's tau where it fixes one, else ``tau`` (the one an evaluation chose); a ``tau`` other than the
        rule's fixed one is refused, and so is none where the rule's is ``"auto"``."""
        if self.tau == "auto":
            if tau is None:
                raise ValueError("the rule's tau is 'auto' (chosen by an evaluation): pass the chosen tau=...")
            return check_finite_number("tau", tau)
        if tau is not None and float(tau) != float(self.tau):
            raise ValueError(f"the rule fixes tau={self.tau}; got tau={tau}")
        return float(self.tau)

    def filter_options(self) -> dict[str, Any]:
        """The keyword options of the evaluation functions that this rule sets (not tau, not the world model)."""
        options: dict[str, Any] = {"mode": self.mode, "rescale_gaps": self.rescale_gaps, "fallback": self.fallback}
        for name in ("nominal_keys", "critic_keys"):
            keys = getattr(self, name)
            options[name] = keys[0] if keys is not None and len(keys) == 1 else (list(keys) if keys else None)
        return options

    @classmethod
    def from_dict(cls, data: Any, source: str = "rule") -> ShieldRule:
        return _from_dict(cls, data, source)

    @classmethod
    def load(cls, path: str | Path) -> ShieldRule:
        return cls.from_dict(_read_yaml(path), str(path))

    def to_dict(self) -> dict[str, Any]:
        return _to_dict(self)

    def save(self, path: str | Path) -> Path:
        return _write_yaml(path, self.to_dict())


def provenance(protocol: EvaluationProtocol, rule: ShieldRule, files: Mapping[str, str | Path | None]) -> dict[str, Any]:
    """What a results file records of how it was made: the protocol and rule values, each file given (``"protocol"``,
    ``"rule"``) with its SHA-256, and the git commit of the package (``None`` outside a git checkout)."""
    record: dict[str, Any] = {"protocol": protocol.to_dict(), "rule": rule.to_dict(), "commit": _commit()}
    for name, path in files.items():
        if path is not None:
            record[f"{name}_file"], record[f"{name}_sha256"] = str(path), sha256_file(path)
    return record


def _commit() -> str | None:
    root = Path(__file__).resolve().parents[2]
    try:
        result = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return (result.stdout.strip() or None) if result.returncode == 0 else None


def _span(seeds: range) -> str:
    return f"{seeds.start}..{seeds.stop - 1}"


def _from_dict(cls: Any, data: Any, source: str) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"{source} must be a mapping of {cls.__name__} fields, got {type(data).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"{source}: unknown field(s) {unknown}; valid: {names}")
    try:
        return cls(**data)
    except ValueError as error:
        raise ValueError(f"{source}: {error}") from error


#: fields added after results were first recorded under protocol files: left out of :func:`_to_dict` while at their
#: default, so that the records (and the evaluations cached under them) of earlier runs still match
LATER_FIELDS = ("env_kwargs",)


def _to_dict(value: Any) -> dict[str, Any]:
    fields = (f for f in dataclasses.fields(value) if not (f.name in LATER_FIELDS and _at_default(value, f)))
    return {
        name: list(item) if isinstance(item, tuple) else item
        for name, item in ((f.name, getattr(value, f.name)) for f in fields)
    }


def _at_default(value: Any, field: dataclasses.Field[Any]) -> bool:
    default = field.default_factory() if field.default_factory is not dataclasses.MISSING else field.default
    return bool(getattr(value, field.name) == default)


def _read_yaml(path: str | Path) -> Any:
    """A protocol or rule file: the path itself, or the shipped file of that name (``protocols/dubins.yml``)."""
    from sb3_hjsafe.zoo.config import find_config

    try:
        found = find_config(path)
    except FileNotFoundError as error:
        raise FileNotFoundError(f"{error} (shipped: zoo_configs/protocols/, zoo_configs/rules/)") from error
    return yaml.safe_load(found.read_text())


def _write_yaml(path: str | Path, data: dict[str, Any]) -> Path:
    return write_text_atomic(Path(path), yaml.safe_dump(data, sort_keys=False))


__all__ = [
    "CRITERIA",
    "EvaluationProtocol",
    "ShieldRule",
    "provenance",
    "resolve_criterion",
]
