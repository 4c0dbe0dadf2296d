"""A grid file: {environment} x {backbone} x {frozen, partial, fine-tuned} x {critic, lookahead} x {seeds}, checked.

The YAML file names one environment; every backbone listed is trained in each of its training variants with each
seed, and each trained critic is evaluated with each switching rule. What several cells share (the dataset, each
backbone's world model) is a step of its own, built once. ``zoo_configs/grids/`` holds the shipped grids;
``docs/guide/grid.md`` describes every field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

#: the training variants of a backbone: frozen (encode once), its last blocks trained, trained whole
TRAININGS = ("frozen", "partial", "finetuned")
#: the switching rules a trained critic is evaluated with
MODES = ("critic", "lookahead")
ALGOS = ("hjdqn", "hjddpg")
TOP_FIELDS = {
    "env",
    "algo",
    "gym_packages",
    "seeds",
    "n_timesteps",
    "checkpoint_freq",
    "hyperparams",
    "training",
    "partial_blocks",
    "modes",
    "backbones",
    "dataset",
    "classifier",
    "evaluate",
    "resources",
}
BACKBONE_FIELDS = {"config", "hyperparams", "training", "modes", "world_model"}
CLASSIFIER_FIELDS = {"config", "hyperparams"}
WORLD_MODEL_FIELDS = {"config"}
DATASET_FIELDS = {"episodes", "controller", "controller_algo", "noise", "seed", "max_episode_steps", "env_kwargs"}
EVALUATE_FIELDS = {
    "protocol",
    "rule",
    "validation_episodes",
    "episodes",
    "seed",
    "tau",
    "tau_candidates",
    "tau_criterion",
    "tau_tolerance",
    "checkpoints",
    "validation_seed",
    "validation_side_by_side",
    "starts",
    "nominal",
    "nominal_algo",
    "nominal_mode",
    "max_steps",
    "failure_key",
    "success_key",
    "env_kwargs",
}
RESOURCE_FIELDS = {"cpus", "gpus"}
#: strings in hyperparameters that stand for what the grid builds (docs/guide/grid.md)
WORLD_MODEL_PLACEHOLDER, CLASSIFIER_PLACEHOLDER = "{world_model}", "{classifier}"


class GridError(ValueError):
    """A grid file that cannot be run: the message names the file, the field and what it accepts."""


@dataclass(frozen=True)
class BackboneEntry:
    name: str
    config: str | None
    hyperparams: dict[str, Any]
    training: tuple[str, ...]
    modes: tuple[str, ...]
    world_model_config: str | None


@dataclass(frozen=True)
class GridSpec:
    """A checked grid file (:func:`load_grid`)."""

    source: str
    env: str
    algo: str
    seeds: tuple[int, ...]
    backbones: tuple[BackboneEntry, ...]
    modes: tuple[str, ...]
    partial_blocks: int
    n_timesteps: int | None = None
    checkpoint_freq: int | None = None
    hyperparams: dict[str, Any] = field(default_factory=dict)
    gym_packages: tuple[str, ...] = ()
    dataset: dict[str, Any] = field(default_factory=dict)
    classifier: dict[str, Any] = field(default_factory=dict)
    evaluate: dict[str, Any] = field(default_factory=dict)
    resources: dict[str, float] = field(default_factory=lambda: {"cpus": 1, "gpus": 0})
    raw: dict[str, Any] = field(default_factory=dict)


def load_grid(path: str | Path) -> GridSpec:
    """Read and check a grid file.

    :raises FileNotFoundError: no file there.
    :raises GridError: a field is unknown, missing or of the wrong kind (the message names it and the choices).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no grid file at {path} (shipped grids: zoo_configs/grids/)")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise GridError(f"{path} is not valid YAML: {error}") from error
    return parse_grid(data, str(path))


def parse_grid(data: Any, source: str = "grid") -> GridSpec:
    """Check a grid given as a mapping (what :func:`load_grid` read)."""
    check = _Checker(source)
    top = check.mapping(data, "", TOP_FIELDS)
    env = check.string(top.get("env"), "env", required=True)
    algo = check.choice(top.get("algo", "hjdqn"), "algo", ALGOS)
    seeds = check.int_list(top.get("seeds"), "seeds")
    default_training = check.choices(top.get("training", ["frozen"]), "training", TRAININGS)
    modes = check.choices(top.get("modes", ["critic"]), "modes", MODES)
    partial_blocks = check.positive_int(top.get("partial_blocks", 1), "partial_blocks")
    n_timesteps = None if top.get("n_timesteps") is None else check.positive_int(top["n_timesteps"], "n_timesteps")
    checkpoint_freq = top.get("checkpoint_freq")
    checkpoint_freq = None if checkpoint_freq is None else check.positive_int(checkpoint_freq, "checkpoint_freq")
    backbones_data = check.mapping(top.get("backbones"), "backbones", None, required=True)
    if not backbones_data:
        raise GridError(f"{source}: backbones: at least one backbone is needed (e.g. scratch_cnn, dinov2_cls)")
    from sb3_hjsafe.backbones import list_backbones  # the registry, checked only once the file reads as a grid

    backbones = []
    for name, options in backbones_data.items():
        where = f"backbones.{name}"
        check.choice(name, where, tuple(list_backbones()), what="backbone")
        entry = check.mapping(options if options is not None else {}, where, BACKBONE_FIELDS)
        world_model = entry.get("world_model")
        wm_config = None
        if world_model is not None:
            wm = check.mapping(world_model, f"{where}.world_model", WORLD_MODEL_FIELDS)
            wm_config = check.string(wm.get("config"), f"{where}.world_model.config", required=True)
        training = default_training
        if "training" in entry:
            training = check.choices(entry["training"], f"{where}.training", TRAININGS)
        backbone_modes = check.choices(entry["modes"], f"{where}.modes", MODES) if "modes" in entry else modes
        if "lookahead" in backbone_modes and "frozen" in training and wm_config is None:
            raise GridError(
                f"{source}: {where}.world_model: the lookahead mode needs a world model on this backbone; give "
                f"world_model: {{config: <world model YAML>}} or drop 'lookahead' from modes"
            )
        backbones.append(
            BackboneEntry(
                name=name,
                config=check.string(entry.get("config"), f"{where}.config"),
                hyperparams=check.mapping(entry.get("hyperparams", {}), f"{where}.hyperparams", None),
                training=training,
                modes=backbone_modes,
                world_model_config=wm_config,
            )
        )
    classifier = check.mapping(top.get("classifier", {}), "classifier", CLASSIFIER_FIELDS)
    if classifier:
        check.string(classifier.get("config"), "classifier.config")
        check.mapping(classifier.get("hyperparams", {}), "classifier.hyperparams", None)
    top_hyperparams = check.mapping(top.get("hyperparams", {}), "hyperparams", None)
    uses_classifier = any(contains({**top_hyperparams, **entry.hyperparams}, CLASSIFIER_PLACEHOLDER) for entry in backbones)
    needs_dataset = uses_classifier or any(entry.world_model_config for entry in backbones)
    dataset = check.mapping(top.get("dataset", {}), "dataset", DATASET_FIELDS)
    if needs_dataset and not dataset:
        raise GridError(
            f"{source}: dataset: world models and the failure classifier are trained on a collected dataset; "
            "give dataset: {episodes: N}"
        )
    evaluate = check.mapping(top.get("evaluate", {}), "evaluate", EVALUATE_FIELDS)
    if not isinstance(evaluate.get("checkpoints", False), bool):
        raise GridError(f"{source}: evaluate.checkpoints: must be true or false, got {evaluate['checkpoints']!r}")
    resources = check.mapping(top.get("resources", {}), "resources", RESOURCE_FIELDS)
    for key, value in resources.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
            raise GridError(f"{source}: resources.{key}: must be a number >= 0, got {value!r}")
    return GridSpec(
        source=source,
        env=env,
        algo=algo,
        seeds=seeds,
        backbones=tuple(backbones),
        modes=modes,
        partial_blocks=partial_blocks,
        n_timesteps=n_timesteps,
        checkpoint_freq=checkpoint_freq,
        hyperparams=top_hyperparams,
        gym_packages=tuple(check.string_list(top.get("gym_packages", []), "gym_packages")),
        dataset=dataset,
        classifier=classifier,
        evaluate=evaluate,
        resources={"cpus": 1, "gpus": 0, **resources},
        raw=top,
    )


def contains(value: Any, placeholder: str) -> bool:
    """Whether ``placeholder`` appears in a string anywhere in ``value`` (nested mappings and lists)."""
    if isinstance(value, str):
        return placeholder in value
    if isinstance(value, dict):
        return any(contains(item, placeholder) for item in value.values())
    if isinstance(value, list):
        return any(contains(item, placeholder) for item in value)
    return False


class _Checker:
    """Field checks whose errors name the file and the field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, message: str) -> GridError:
        return GridError(f"{self.source}: {where or 'the file'}: {message}")

    def mapping(self, value: Any, where: str, allowed: set[str] | None, required: bool = False) -> dict[str, Any]:
        if value is None and required:
            raise self.fail(where, "is required")
        if not isinstance(value, dict):
            raise self.fail(where, f"must be a mapping, got {type(value).__name__}")
        if allowed is not None:
            unknown = sorted(set(map(str, value)) - allowed)
            if unknown:
                raise self.fail(
                    f"{where + '.' if where else ''}{unknown[0]}", f"unknown field; valid fields: {sorted(allowed)}"
                )
        return dict(value)

    def string(self, value: Any, where: str, required: bool = False) -> Any:
        if value is None and not required:
            return None
        if not isinstance(value, str) or not value:
            raise self.fail(where, f"must be a non-empty string, got {value!r}")
        return value

    def string_list(self, value: Any, where: str) -> list[str]:
        if not isinstance(value, list) or not all(isinstance(item, str) for item in value):
            raise self.fail(where, f"must be a list of strings, got {value!r}")
        return value

    def choice(self, value: Any, where: str, choices: tuple[str, ...], what: str = "value") -> str:
        if value not in choices:
            raise self.fail(where, f"unknown {what} {value!r}; valid: {list(choices)}")
        return value

    def choices(self, value: Any, where: str, choices: tuple[str, ...]) -> tuple[str, ...]:
        items = value if isinstance(value, list) else [value]
        if not items:
            raise self.fail(where, f"must list at least one of {list(choices)}")
        return tuple(self.choice(item, where, choices) for item in items)

    def positive_int(self, value: Any, where: str) -> int:
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise self.fail(where, f"must be an integer >= 1, got {value!r}")
        return value

    def int_list(self, value: Any, where: str) -> tuple[int, ...]:
        if value is None:
            raise self.fail(where, "is required (e.g. seeds: [0, 1, 2])")
        items = value if isinstance(value, list) else [value]
        if not items or not all(isinstance(item, int) and not isinstance(item, bool) for item in items):
            raise self.fail(where, f"must be a list of integers, got {value!r}")
        if len(set(items)) != len(items):
            raise self.fail(where, f"lists a seed twice: {value!r}")
        return tuple(items)
