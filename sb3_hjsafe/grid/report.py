"""``sb3-hjsafe report <grid folder>``: the paper's tables and figures from what a grid wrote.

* ``closed_loop.md``: one row per backbone and training variant, critic-only and lookahead side by side, each the
  mean and standard deviation over the seeds of the shielded violations per episode, their share of the nominal's,
  the success rate and the interventions per episode; with the seeds counted, so a single draw shows as one; then
  (Dubins cars) the learned BRS's IoU with the ground truth discounted at the training gamma and undiscounted,
  the decision time and the saved size, each over the seeds. A cell's BRS IoU is kept in its ``brs.json``.
* ``classifier.md`` and ``classifier_accuracy.png``: the failure classifiers' probe table and accuracy figure.
* ``saliency.png``: occlusion saliency maps of each backbone's first-seed critic on the same evaluation frames.
* ``brs_<cell>.png``: learned vs ground-truth BRS of each first-seed critic (Dubins cars only).
* ``world_model_<backbone>.png``: the world models' decoded rollouts (written by ``train-wm``).
* ``models.md``: parameters, saved size and the evaluation's decision time of each first-seed critic.
* ``results.json``: the grid and every trained cell's results in one file (:func:`grid_results`), from which
  ``sb3-hjsafe report results.json`` prints the closed-loop table again, models and folders aside; several results
  files of one grid (cells run in other grid folders, on other machines) merge into one (:func:`merge_results`).

The report's ``README.md`` links them all.
"""

from __future__ import annotations

import json
import shutil
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from sb3_hjsafe.common.utils import write_json_atomic, write_text_atomic
from sb3_hjsafe.eval.closed_loop import format_rate
from sb3_hjsafe.eval.protocol import TEST_SEED

EVALUATION_FILES = {"critic": "evaluation.json", "lookahead": "evaluation_lookahead.json"}


def evaluation_file(folder: Path, mode: str) -> Path:
    """A cell's evaluation in ``mode``: the one whose critic was chosen among the run's checkpoints
    (``evaluate --checkpoints``, a grid's ``evaluate.checkpoints``) where there is one, else the final model's.

    Under a rule file the name says the rule's choices (``ShieldRule.output_name``: ``evaluation_preferred_checkpoints``
    for CarGoal's fallback); where the default names are absent, the cell's one evaluation of that mode is taken
    under whatever name it has (a grid evaluates one rule per mode), those of the chosen checkpoints first.
    """
    plain = Path(folder) / EVALUATION_FILES[mode]
    chosen = plain.with_name(f"{plain.stem}_checkpoints.json")
    for path in (chosen, plain):
        if path.is_file():
            return path
    others = [
        path
        for path in sorted(Path(folder).glob("evaluation*.json"))
        if not path.name.endswith(".passes.json") and path.stem.startswith("evaluation_lookahead") == (mode == "lookahead")
    ]
    others.sort(key=lambda path: "_checkpoints" not in path.stem)  # (a stable sort: by name after that)
    return others[0] if others else plain


SALIENCY_FRAMES = 2


def grid_cells(folder: Path) -> list[dict[str, Any]]:
    """Every cell of the grid folder that has finished training: its ``cell.json`` and its folder."""
    cells = []
    for cell_file in sorted((folder / "cells").glob("*/cell.json")):
        cells.append({**json.loads(cell_file.read_text()), "folder": cell_file.parent})
    return cells


def _mean_std(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}"


def _share(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.0%}"
    return f"{statistics.mean(values):.0%} ± {statistics.stdev(values):.0%}"


def _return_kept(report: dict[str, Any]) -> float | None:
    """The shielded nominal's mean return as a share of the nominal's own (``None`` without a positive one): the
    bar of tasks whose nominal has no success (HighwayFollow's distance)."""
    shielded, nominal = report["shielded"].get("mean_return"), report["unshielded"].get("mean_return")
    return shielded / nominal if shielded is not None and nominal is not None and nominal > 0 else None


def cell_record(cell: dict[str, Any]) -> dict[str, Any]:
    """What a grid's results file keeps of one trained cell (``cell`` as :func:`grid_cells` lists it): its
    ``cell.json``, its evaluations by switching rule, its ``brs.json``, its training's parts and its saved size."""
    from sb3_hjsafe.zoo.run import training_parts

    folder = Path(cell["folder"])
    evaluations = {}
    for mode in EVALUATION_FILES:
        path = evaluation_file(folder, mode)
        if path.is_file():
            evaluations[mode] = json.loads(path.read_text())
    model = folder / "model.zip"
    return {
        **{key: value for key, value in cell.items() if key != "folder"},
        "cell": folder.name,
        "evaluations": evaluations,
        "brs": json.loads((folder / BRS_FILE).read_text()) if (folder / BRS_FILE).is_file() else None,
        "training_parts": training_parts(folder),
        "model_mb": model.stat().st_size / 1e6 if model.is_file() else None,
    }


def grid_results(folder: str | Path) -> dict[str, Any]:
    """A grid folder's results in one value (what ``report`` writes as ``results.json``): the grid, the machine and
    every trained cell's :func:`cell_record`; :func:`closed_loop_rows` reads it as it reads the folder."""
    import yaml

    from sb3_hjsafe.common.cpu import cpu_flags, cpu_model
    from sb3_hjsafe.common.utils import package_versions

    folder = Path(folder)
    return {
        "grid": yaml.safe_load((folder / "grid.yml").read_text()),
        "machine": {"cpu": cpu_model(), "cpu_flags": cpu_flags()},
        "versions": package_versions(),
        "cells": [cell_record(cell) for cell in grid_cells(folder)],
    }


def merge_results(files: list[str | Path]) -> dict[str, Any]:
    """Several results files of one grid (:func:`grid_results`, each from its own grid folder: cells trained on other
    machines or at other times) as one: the grid, every file's cells, and each file's machine and package versions
    beside the names of the cells it holds (``parts``), so that each cell's timings keep the CPU they ran on.

    :raises ValueError: a file that is no results file, files of different grids, or a cell in two files.
    """
    records = []
    for file in files:
        record = json.loads(Path(file).read_text())
        if not isinstance(record, dict) or not isinstance(record.get("cells"), list) or "grid" not in record:
            raise ValueError(f"{file} is not a grid's results file (no 'grid' and 'cells'; written by report <grid>)")
        records.append((str(file), record))
    first_file, first = records[0]
    cells: list[dict[str, Any]] = []
    owner: dict[str, str] = {}
    for file, record in records:
        if record["grid"] != first["grid"]:
            raise ValueError(f"{file} is the results file of another grid than {first_file}: only one grid's files merge")
        for cell in record["cells"]:
            if cell["cell"] in owner:
                raise ValueError(f"cell {cell['cell']!r} is in both {owner[cell['cell']]} and {file}: keep one of them")
            owner[cell["cell"]] = file
            cells.append(cell)
    parts = []
    for _, record in records:
        for part in record.get("parts") or [{k: record.get(k) for k in ("machine", "versions")}]:
            names = part.get("cells") or [cell["cell"] for cell in record["cells"]]
            parts.append({"machine": part["machine"], "versions": part["versions"], "cells": names})
    return {"grid": first["grid"], "machine": first["machine"], "versions": first["versions"], "cells": cells, "parts": parts}


def closed_loop_rows(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (backbone, training, mode): the seeds' evaluations gathered.

    :param cells: cells as :func:`grid_cells` lists them (read from their folders), or the ``cells`` of a results
        file (:func:`grid_results`).
    """
    groups: dict[tuple[str, str, str], list[tuple[dict[str, Any], dict[str, Any]]]] = {}
    for cell in cells:
        record = cell if "evaluations" in cell else cell_record(cell)
        for mode, report in record["evaluations"].items():
            groups.setdefault((record["backbone"], record["training"], mode), []).append((report, record))
    rows = []
    for (backbone, training, mode), pairs in sorted(groups.items()):
        reports, records = [report for report, _ in pairs], [record for _, record in pairs]
        brs = [record["brs"] for record in records if record["brs"] is not None]
        decision = [r["shielded"]["mean_decision_ms"] for r in reports if r["shielded"].get("mean_decision_ms") is not None]
        sizes = [record["model_mb"] for record in records if record["model_mb"] is not None]
        shielded = [r["shielded"]["violations_per_episode"] for r in reports]
        nominal = [r["unshielded"]["violations_per_episode"] for r in reports]
        shares = [s / n for s, n in zip(shielded, nominal, strict=True) if n > 0]
        success = [r["shielded"]["success_rate"] for r in reports if r["shielded"].get("success_rate") is not None]
        returns = [_return_kept(r) for r in reports]
        rows.append(
            {
                "backbone": backbone,
                "training": training,
                "mode": mode,
                "seeds": len(reports),
                "violations": _mean_std(shielded),
                "nominal": _mean_std(nominal),
                "share": _share(shares) if shares else "n/a",
                "success": _mean_std(success) if success else "n/a",
                "nominal_success": format_rate(reports[0]["unshielded"].get("success_rate")),
                "return_kept": _share(returns) if None not in returns else "n/a",  # type: ignore[arg-type]
                "interventions": _mean_std([r["shielded"]["interventions_per_episode"] for r in reports]),
                "tau": ", ".join(f"{r['tau']:g}" for r in reports),
                "brs_iou_discounted": _mean_std([b["discounted"]["iou"] for b in brs]) if brs else "",
                "brs_iou": _mean_std([b["undiscounted"]["iou"] for b in brs]) if brs else "",
                "decision_ms": f"{statistics.mean(decision):.1f}" if decision else "",
                "size_mb": f"{statistics.mean(sizes):.1f}" if sizes else "",
            }
        )
    return rows


def closed_loop_markdown(rows: list[dict[str, Any]]) -> str:
    """The paper's layout: a row per backbone and training, the two switching rules side by side."""
    by_cell: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for row in rows:
        by_cell.setdefault((row["backbone"], row["training"]), {})[row["mode"]] = row
    lines = [
        "Mean ± standard deviation over the seeds (a single seed shows one number: one draw). Violations per episode "
        "of the shielded nominal, their share of the nominal's own, its success rate, its return as a share of the "
        "nominal's and the interventions per episode; the critic's learned BRS against the ground truth discounted "
        "at its training gamma and undiscounted (IoU, Dubins cars), its decision time and saved size.",
        "",
        "| backbone | training | seeds | critic-only: violations | share | success | return kept | interventions "
        "| lookahead: violations | share | success | return kept | interventions | nominal: violations | success "
        "| BRS IoU (training gamma) | BRS IoU (gamma 1) | decision (ms) | size (MB) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for (backbone, training), modes in by_cell.items():
        critic, lookahead = modes.get("critic"), modes.get("lookahead")
        first = critic or lookahead
        assert first is not None
        seeds = "/".join(str(row["seeds"]) for row in (critic, lookahead) if row is not None)

        def cells(row: dict[str, Any] | None) -> str:
            if row is None:
                return "| | | | |"
            return f"{row['violations']} | {row['share']} | {row['success']} | {row['return_kept']} | {row['interventions']} |"

        lines.append(
            f"| {backbone} | {training} | {seeds} | {cells(critic)} {cells(lookahead)} {first['nominal']} | "
            f"{first['nominal_success']} | {first['brs_iou_discounted']} | {first['brs_iou']} | {first['decision_ms']} | "
            f"{first['size_mb']} |"
        )
    return "\n".join(lines) + "\n"


def first_seed_critics(cells: list[dict[str, Any]]) -> list[tuple[dict[str, Any], Any]]:
    """Each backbone and training variant's first-seed cell with its critic, loaded once for every figure and table."""
    from sb3_hjsafe.hj.algorithms import load_safety_model

    return [(cell, load_safety_model(Path(cell["folder"]) / "model.zip", device="cpu")) for cell in _first_seeds(cells)]


def model_table(critics: list[tuple[dict[str, Any], Any]]) -> str:
    """Parameters, saved size and decision time (from the critic-only evaluation) of each first-seed critic."""
    lines = ["| cell | parameters (M) | saved (MB) | decision (ms) |", "|---|---:|---:|---:|"]
    for cell, model in critics:
        model_file = Path(cell["folder"]) / "model.zip"
        backbone = getattr(model, "backbone", None)  # a frozen one sits outside the policy
        tensors = {id(p): p for p in [*model.policy.parameters(), *(backbone.parameters() if backbone is not None else [])]}
        params = sum(p.numel() for p in tensors.values())
        evaluation = evaluation_file(cell["folder"], "critic")
        decision = json.loads(evaluation.read_text())["shielded"]["mean_decision_ms"] if evaluation.is_file() else None
        ms = f"{decision:.1f}" if decision is not None else ""
        lines.append(f"| {Path(cell['folder']).name} | {params / 1e6:.2f} | {model_file.stat().st_size / 1e6:.1f} | {ms} |")
    return "\n".join(lines) + "\n"


def _first_seeds(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    first: dict[tuple[str, str], dict[str, Any]] = {}
    for cell in sorted(cells, key=lambda c: c["seed"]):
        first.setdefault((cell["backbone"], cell["training"]), cell)
    return list(first.values())


def saliency_report(
    critics: list[tuple[dict[str, Any], Any]],
    env_id: str,
    path: Path,
    seed: int = TEST_SEED,
    echo: Callable[[str], None] = print,
) -> Path | None:
    """Occlusion saliency of each first-seed critic on the same frames (the first evaluation seeds' starts).

    A critic whose observations hold no single image to occlude (a stack of frames) is left out, with the reason.
    """
    import gymnasium as gym

    from sb3_hjsafe.eval.saliency import occlusion_saliency, saliency_figure

    observations, maps, titles = [], [], []
    for cell, model in critics:
        env = gym.make(env_id, **_observation_options(Path(cell["folder"]), env_id))
        for index in range(SALIENCY_FRAMES):
            observation, _ = env.reset(seed=seed + index)
            try:
                side = min(_image_side(observation), 64)
                saliency = occlusion_saliency(model, observation, patch=max(side // 8, 2), stride=max(side // 16, 1))
            except (ValueError, TypeError) as error:
                echo(f"saliency: {Path(cell['folder']).name} left out: {error}")
                break
            observations.append(observation)
            maps.append(saliency)
            titles.append(f"{Path(cell['folder']).name}\nseed {seed + index}")
        env.close()
    if not maps:
        return None
    return saliency_figure(observations, maps, path, titles=titles, title="occlusion saliency: V(occluded) - V")


def _image_side(observation: Any) -> int:
    image = np.asarray(observation.get("image") if isinstance(observation, dict) else observation)
    if image.ndim != 3:
        raise ValueError(f"no channel-last image to occlude (observation shape {image.shape})")
    return int(min(image.shape[:2]))


def _observation_options(run: Path, env_id: str) -> dict[str, Any]:
    from sb3_hjsafe.zoo.run import trained_observation_options

    return trained_observation_options(run / "model.zip", env_id)


def brs_report(critics: list[tuple[dict[str, Any], Any]], env_id: str, output: Path) -> list[Path]:
    """Learned vs ground-truth BRS of each first-seed critic: the Dubins cars only (the grid solver's geometry)."""
    import gymnasium as gym

    from sb3_hjsafe.envs.dubins import DubinsCarEnv
    from sb3_hjsafe.eval.brs import brs_comparison, solve_dubins_brs

    figures, truth = [], None
    for cell, model in critics:
        env = gym.make(env_id, **_observation_options(Path(cell["folder"]), env_id)).unwrapped
        if not isinstance(env, DubinsCarEnv):
            return []
        truth = truth or solve_dubins_brs(env, progress_bar=False)
        figure = output / f"brs_{Path(cell['folder']).name}.png"
        brs_comparison(model, env, figure, truth=truth, progress_bar=False)
        figures.append(figure)
    return figures


BRS_FILE = "brs.json"


def is_dubins(env_id: str) -> bool:
    """Whether ``env_id`` is one of the Dubins cars, whose BRS the grid solver gives (read off its entry point)."""
    import gymnasium as gym

    return gym.spec(env_id.rpartition(":")[2]).entry_point == "sb3_hjsafe.envs.dubins:DubinsCarEnv"


def evaluated_critic(folder: Path) -> Path:
    """The critic file a cell's critic-only evaluation used: the checkpoint it chose (``evaluate --checkpoints``:
    ``"40000 steps"`` is ``checkpoints/checkpoint_40000_steps.zip``), else the final ``model.zip``."""
    chosen = evaluation_file(folder, "critic")
    name = json.loads(chosen.read_text()).get("critic", "final") if chosen.is_file() else "final"
    if name == "final":
        return folder / "model.zip"
    return folder / "checkpoints" / f"checkpoint_{name.removesuffix(' steps')}_steps.zip"


def cell_brs(folder: Path, env_id: str, truths: dict[float, Any]) -> dict[str, Any] | None:
    """A Dubins cell's learned BRS against the ground truth discounted at its training gamma and undiscounted, at
    theta = 0 (``brs.json`` in its folder, computed once), for the critic its evaluation chose
    (:func:`evaluated_critic`); ``None`` for another env or a cell not yet trained.

    :param folder: the cell's folder (``model.zip``, ``config.yml``).
    :param env_id: the grid's env.
    :param truths: solved ground truths by gamma, shared between cells (filled here).
    """
    import gymnasium as gym
    import yaml

    from sb3_hjsafe.envs.dubins import DubinsCarEnv
    from sb3_hjsafe.eval.brs import brs_comparison, solve_dubins_brs
    from sb3_hjsafe.hj.algorithms import load_safety_model

    if (folder / BRS_FILE).is_file():
        return json.loads((folder / BRS_FILE).read_text())
    critic_file = evaluated_critic(folder)
    if not critic_file.is_file() or not is_dubins(env_id):
        return None
    env = gym.make(env_id, **_observation_options(folder, env_id)).unwrapped
    assert isinstance(env, DubinsCarEnv)
    gamma = float((yaml.safe_load((folder / "config.yml").read_text()) or {}).get("gamma", 0.99))
    model = load_safety_model(critic_file, device="cpu")
    result: dict[str, Any] = {"gamma": gamma, "critic": critic_file.name}
    for name, value in (("discounted", gamma), ("undiscounted", 1.0)):
        if value not in truths:
            truths[value] = solve_dubins_brs(env, gamma=value, progress_bar=False)
        result[name] = brs_comparison(model, env, truth=truths[value], progress_bar=False)
    write_json_atomic(folder / BRS_FILE, result)
    return result


def grid_report(folder: str | Path, output: str | Path | None = None, echo: Callable[[str], None] = print) -> Path:
    """Write the report of a grid folder (see the module docstring) into ``output`` (default ``<folder>/report``).

    :return: the report's ``README.md``.
    """
    import yaml

    folder = Path(folder)
    grid_file = folder / "grid.yml"
    if not grid_file.is_file():
        raise FileNotFoundError(f"{folder} is not a grid folder (no grid.yml; written by sb3-hjsafe grid)")
    grid = yaml.safe_load(grid_file.read_text())
    output = Path(output) if output is not None else folder / "report"
    output.mkdir(parents=True, exist_ok=True)
    cells = grid_cells(folder)
    if not cells:
        raise FileNotFoundError(f"{folder} has no trained cell yet: run sb3-hjsafe grid first")
    env_id = grid["env"]
    sections = [f"# Grid report: {env_id}", ""]
    if is_dubins(env_id):
        echo("BRS IoU of every cell ...")
        truths: dict[float, Any] = {}
        for cell in cells:
            cell_brs(Path(cell["folder"]), env_id, truths)
    results = grid_results(folder)
    write_json_atomic(output / "results.json", results)
    rows = closed_loop_rows(results["cells"])
    if rows:
        write_text_atomic(output / "closed_loop.md", closed_loop_markdown(rows))
        sections += ["## Closed loop", "", closed_loop_markdown(rows)]
    classifiers = [json.loads(path.read_text()) for path in sorted((folder / "classifiers").glob("*/metrics.json"))]
    if classifiers:
        from sb3_hjsafe.classifier import accuracy_scatter, probe_table

        write_text_atomic(output / "classifier.md", probe_table(classifiers))
        accuracy_scatter(classifiers, output / "classifier_accuracy.png")
        sections += ["## Failure classifiers", "", probe_table(classifiers), "![accuracy](classifier_accuracy.png)", ""]
    echo("saliency maps ...")
    critics = first_seed_critics(cells)
    saliency = saliency_report(critics, env_id, output / "saliency.png", echo=echo)
    if saliency is not None:
        sections += ["## Occlusion saliency", "", f"![saliency]({saliency.name})", ""]
    echo("BRS maps ...")
    brs_figures = brs_report(critics, env_id, output)
    if brs_figures:
        sections += ["## Learned vs ground-truth BRS (first seed)", ""]
        sections += [f"![{figure.stem}]({figure.name})" for figure in brs_figures] + [""]
    for rollouts in sorted((folder / "world_models").glob("*/rollouts.png")):
        target = output / f"world_model_{rollouts.parent.name}.png"
        shutil.copyfile(rollouts, target)
        sections += [f"## World model: {rollouts.parent.name}", "", f"![rollouts]({target.name})", ""]
    tables = model_table(critics)
    write_text_atomic(output / "models.md", tables)
    sections += ["## Models", "", tables]
    readme = write_text_atomic(output / "README.md", "\n".join(sections) + "\n")
    echo(f"wrote {readme}")
    return readme
