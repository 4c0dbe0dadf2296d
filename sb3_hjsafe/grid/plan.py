"""A grid as steps: the ``sb3-hjsafe`` commands that build it, each with its folder and the steps it needs.

Layout under the grid's output folder::

    dataset/                          collect (only when a world model needs it)
    classifiers/<backbone>/           train-classifier on that backbone (its h(z) is the margin of critics that name it)
    world_models/<backbone>/          train-wm (model/ is what the lookahead and WM-R read)
    cells/<backbone>-<training>-seed<k>/   train (config.yml, args.yml, model.zip) and evaluate
                                      (evaluation.json: critic-only; evaluation_lookahead.json), and cell.json
    logs/<step>.log                   each step's output
    .done/<step>.json                 written when a step has finished: a re-run skips it

A hyperparameter string ``"{world_model}"`` stands for the backbone's trained world model (WM-R's encoder
weights: ``backbone_kwargs: {weights: "{world_model}"}``), ``"{classifier}"`` for the failure classifier trained
on the backbone's own options (``margin: {classifier: "{classifier}"}``: a critic reads the margin of a classifier
of its own backbone, name, size, image size and, frozen, weights; a partially fine-tuned critic hands it its frozen
trunk's outputs, on which the classifier runs its own last blocks); that cell's training then waits for it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from sb3_hjsafe.grid.spec import CLASSIFIER_PLACEHOLDER, WORLD_MODEL_PLACEHOLDER, BackboneEntry, GridSpec, contains


@dataclass(frozen=True)
class Step:
    """One command of a grid: its unique name, its ``sb3-hjsafe`` arguments and the steps it waits for."""

    name: str
    argv: tuple[str, ...]
    needs: tuple[str, ...] = ()
    cell: dict[str, Any] | None = None
    folder: str = ""


@dataclass
class Plan:
    steps: list[Step]
    #: cells, or cells x modes, left out, with the reason (the lookahead needs a frozen backbone; a classifier
    #: margin a critic that is not partially fine-tuned)
    skipped: list[str] = field(default_factory=list)

    def cells(self) -> list[Step]:
        return [step for step in self.steps if step.name.startswith("train/")]


def cell_name(backbone: str, training: str, seed: int) -> str:
    return f"{backbone}-{training}-seed{seed}"


def plan_grid(spec: GridSpec, output: str | Path) -> Plan:
    """Every step of the grid, in an order where each step comes after those it needs."""
    root = Path(output)
    steps: list[Step] = []
    skipped: list[str] = []
    dataset = root / "dataset"
    if spec.dataset:
        steps.append(Step("dataset", ("collect", "--output", str(dataset), "--env", spec.env, *_options(spec.dataset))))
    for entry in spec.backbones:
        if contains({**spec.hyperparams, **entry.hyperparams}, CLASSIFIER_PLACEHOLDER):
            steps.append(_classifier_step(spec, entry, dataset, root))
        world_model = root / "world_models" / entry.name
        if entry.world_model_config:
            wm_argv = ["train-wm", "--dataset", str(dataset), "--config", entry.world_model_config]
            wm_argv += ["--output", str(world_model), "--backbone", entry.name]
            steps.append(Step(f"world_model/{entry.name}", tuple(wm_argv), ("dataset",)))
        for training in entry.training:
            for seed in spec.seeds:
                steps += _cell_steps(spec, entry, training, seed, root, world_model / "model", skipped)
    return Plan(steps, skipped)


def _cell_steps(
    spec: GridSpec, entry: BackboneEntry, training: str, seed: int, root: Path, world_model: Path, skipped: list[str]
) -> list[Step]:
    name = cell_name(entry.name, training, seed)
    folder = root / "cells" / name
    hyperparams: dict[str, Any] = {**spec.hyperparams, **entry.hyperparams, "backbone": entry.name}
    hyperparams.update(_training_options(training, spec.partial_blocks))
    uses_world_model = contains(hyperparams, WORLD_MODEL_PLACEHOLDER)
    uses_classifier = contains(hyperparams, CLASSIFIER_PLACEHOLDER)
    hyperparams = _substitute(hyperparams, WORLD_MODEL_PLACEHOLDER, str(world_model))
    classifier = root / "classifiers" / entry.name / "classifier.safetensors"
    hyperparams = _substitute(hyperparams, CLASSIFIER_PLACEHOLDER, str(classifier))
    argv = ["train", "--algo", spec.algo, "--env", spec.env, "--seed", str(seed), "--output", str(folder)]
    if entry.config:
        argv += ["--config", entry.config]
    if spec.n_timesteps:
        argv += ["--n-timesteps", str(spec.n_timesteps)]
    if spec.checkpoint_freq:
        argv += ["--checkpoint-freq", str(spec.checkpoint_freq)]
    if spec.gym_packages:
        argv += ["--gym-packages", *spec.gym_packages]
    argv += ["--hyperparams", *_key_values(hyperparams)]
    cell = {"backbone": entry.name, "training": training, "seed": seed, "env": spec.env, "algo": spec.algo}
    needs = ((f"world_model/{entry.name}",) if uses_world_model else ()) + (
        (f"classifier/{entry.name}",) if uses_classifier else ()
    )
    steps = [Step(f"train/{name}", tuple(argv), needs, cell, str(folder))]
    for mode in entry.modes:
        if mode == "lookahead" and training != "frozen":
            skipped.append(f"{name} x lookahead: the lookahead predicts a frozen backbone's latents")
            continue
        evaluate = ["evaluate", "--model", str(folder / "model.zip"), "--env", spec.env, *_options(spec.evaluate)]
        if spec.gym_packages:
            evaluate += ["--gym-packages", *spec.gym_packages]
        evaluate_needs = [f"train/{name}"]
        if mode == "lookahead":
            evaluate += ["--mode", "lookahead", "--world-model", str(world_model)]
            evaluate_needs.append(f"world_model/{entry.name}")
        steps.append(
            Step(f"evaluate/{name}/{mode}", tuple(evaluate), tuple(evaluate_needs), {**cell, "mode": mode}, str(folder))
        )
    return steps


def _classifier_step(spec: GridSpec, entry: BackboneEntry, dataset: Path, root: Path) -> Step:
    """The failure classifier of one backbone, on the options its critics train with (a margin is refused otherwise)."""
    from sb3_hjsafe.zoo.config import config_path, load_hyperparameters

    training = {**load_hyperparameters(config_path(spec.algo, entry.config), spec.env), **spec.hyperparams}
    training.update(entry.hyperparams)
    argv = ["train-classifier", "--dataset", str(dataset), "--output", str(root / "classifiers" / entry.name)]
    argv += ["--backbone", entry.name]
    if spec.classifier.get("config"):
        argv += ["--config", spec.classifier["config"]]
    options = {**spec.classifier.get("hyperparams", {}), "backbone_kwargs": training.get("backbone_kwargs") or {}}
    argv += ["--hyperparams", *_key_values(options)]
    return Step(f"classifier/{entry.name}", tuple(argv), ("dataset",))


def _training_options(training: str, partial_blocks: int) -> dict[str, Any]:
    # compile_backbone compiles a whole fine-tuned backbone: a config that asks for it (the Dubins quickstart's)
    # keeps it in the cells that fine-tune the whole backbone, and drops it in the others; a config's
    # finetune_blocks (a recipe written for partial fine-tuning) is cleared where the cell trains no or every block
    if training == "frozen":
        return {"finetune": False, "finetune_blocks": None, "compile_backbone": False}
    if training == "partial":
        return {"finetune": True, "finetune_blocks": partial_blocks, "compile_backbone": False}
    return {"finetune": True, "finetune_blocks": None}


def _options(options: dict[str, Any]) -> list[str]:
    """``{"tau_candidates": [0, 0.1], "env_kwargs": {"a": 1}, "checkpoints": True}`` -> ``--tau-candidates 0 0.1
    --env-kwargs a=1 --checkpoints`` (``True`` is a flag alone; ``False`` and ``None`` give nothing)."""
    argv: list[str] = []
    for key, value in options.items():
        if value is None or value is False:
            continue
        argv.append("--" + key.replace("_", "-"))
        if value is True:
            continue
        if isinstance(value, dict):
            argv += _key_values(value)
        elif isinstance(value, list):
            argv += [str(item) for item in value]
        else:
            argv.append(str(value))
    return argv


def _key_values(options: dict[str, Any]) -> list[str]:
    return [f"{key}={_yaml(value)}" for key, value in options.items()]


def _yaml(value: Any) -> str:
    """A value as the CLI's ``KEY=VALUE`` options read it (YAML, on one line)."""
    text = yaml.safe_dump(value, default_flow_style=True, width=10_000).strip()
    return text[: -len("...")].strip() if text.endswith("...") else text


def _substitute(value: Any, placeholder: str, path: str) -> Any:
    if isinstance(value, str):
        return value.replace(placeholder, path)
    if isinstance(value, dict):
        return {key: _substitute(item, placeholder, path) for key, item in value.items()}
    if isinstance(value, list):
        return [_substitute(item, placeholder, path) for item in value]
    return value
