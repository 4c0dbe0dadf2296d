"""Every ``sb3-hjsafe`` command with relative paths, run from a temporary working folder (as the README's commands are).

The commands share one folder: a dataset collected there feeds train-wm and train-classifier, a model trained
there feeds evaluate, report and brs. Sizes are tiny (16-40 px images, a few episodes, tens of steps).
"""

import json
from pathlib import Path

import pytest
import yaml
from helpers import SMALL_IMAGE, TINY_HJDQN, cli_overrides

from sb3_hjsafe.cli import main
from sb3_hjsafe.data import TrajectoryDataset, split_episodes
from sb3_hjsafe.hj.algorithms import load_safety_model

pytestmark = pytest.mark.usefixtures("one_thread")

ENV_ID = "sb3_hjsafe/DubinsCar-v0"
#: the dataset's image side (the tiny scratch CNN of train-wm and train-classifier reads 32 px)
SIDE = 32
DATASET = "datasets/dubins"  # the README's own relative path
#: episodes that start anywhere, failure set included, so that the classifier sees failure frames
COLLECT = ["--episodes", "6", "--max-episode-steps", "20", "--env-kwargs", f"image_size={SIDE}", "start_box=3.0"]
COLLECT += ["start_in_failure=true"]
#: a world model small enough to train in seconds
TINY_WM = {
    "backbone_size": "tiny",
    "image_size": SIDE,
    "depth": 1,
    "heads": 2,
    "dim_head": 8,
    "mlp_dim": 32,
    "embed_hidden": 8,
    "decoder_width": 8,
    "batch_size": 8,
    "epochs": 1,
    "val_fraction": 0.34,
    "log_every": 1,
    "eval_windows": 4,
    "figure_examples": 2,
}


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """The working folder of every test here, holding a dataset that ``collect`` wrote at a relative path."""
    root = tmp_path_factory.mktemp("cwd")
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        assert main(["collect", "--output", DATASET, *COLLECT]) == 0
    return root


@pytest.fixture
def cwd(workdir, monkeypatch) -> Path:
    monkeypatch.chdir(workdir)
    return workdir


def test_collect_into_a_relative_folder(cwd, capsys):
    dataset = TrajectoryDataset.open(DATASET)
    assert dataset.n_episodes == 6 and dataset.episode(0).pixels.shape[1:] == (SIDE, SIDE, 3)
    assert sorted(p.name for p in (cwd / DATASET).iterdir()) == ["chunk-00000-v0", "collection.json"]  # no staging left
    # rerunning the command resumes the complete dataset: nothing to do
    assert main(["collect", "--output", DATASET, *COLLECT]) == 0
    assert f"dataset in {DATASET}" in capsys.readouterr().out
    # a path that climbs out of a subfolder and back in
    (cwd / "sub").mkdir(exist_ok=True)
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(cwd / "sub")
        other = ["--episodes", "1", "--max-episode-steps", "3", "--env-kwargs", "image_size=16"]
        assert main(["collect", "--output", "../datasets/other", *other]) == 0
    assert TrajectoryDataset.open("datasets/other").n_episodes == 1


def test_train_wm_train_classifier_and_probe_report_read_and_write_relative_paths(cwd, capsys):
    Path("configs").mkdir(exist_ok=True)
    Path("configs/wm.yml").write_text(yaml.safe_dump(TINY_WM))
    args = ["train-wm", "--dataset", DATASET, "--config", "configs/wm.yml", "--output", "runs/wm", "--backbone", "scratch_cnn"]
    assert main(args) == 0
    assert "saved" in capsys.readouterr().out and (cwd / "runs/wm/model").exists()
    assert main([*args, "--resume"]) == 0  # resumes from the checkpoint it wrote there

    # a split seed whose held-out episodes hold failure frames on both sides (as test_classifier does)
    frames = TrajectoryDataset.open(DATASET).frames()
    failing = set(frames["episode_id"][frames["failure"]].tolist())
    seed = next(s for s in range(50) if all(failing & set(side) for side in split_episodes(range(6), 0.34, s)))
    Path("configs/classifier.yml").write_text(
        f"default:\n  hidden: [16]\n  batch_size: 16\n  n_epochs: 1\n  val_fraction: 0.34\n  seed: {seed}\n"
    )
    argv = ["train-classifier", "--dataset", DATASET, "--config", "configs/classifier.yml", "--output", "runs/classifier"]
    tiny = ["--backbone", "scratch_cnn", "--hyperparams", f"backbone_kwargs={{size: tiny, image_size: {SIDE}}}"]
    assert main([*argv, *tiny]) == 0
    assert {"classifier.safetensors", "metrics.json", "margin_map.png"} <= {
        p.name for p in (cwd / "runs/classifier").iterdir()
    }
    assert main(["probe-report", "runs/classifier", "--output", "reports/probe"]) == 0
    assert "| scratch_cnn tiny 32 px + proprio |" in (cwd / "reports/probe/probe_table.md").read_text()
    assert (cwd / "reports/probe/accuracy.png").is_file()


def test_train_evaluate_report_and_brs_read_and_write_relative_paths(cwd, capsys):
    overrides = cli_overrides(TINY_HJDQN)
    # no --output: the default runs/<algo>/<env> is relative to the working folder
    assert main(["train", "--algo", "hjdqn", "--env", ENV_ID, "--n-timesteps", "60", "--hyperparams", *overrides]) == 0
    run = Path("runs/hjdqn/sb3_hjsafe_DubinsCar-v0")
    assert (cwd / run / "model.zip").is_file() and load_safety_model(run / "model").num_timesteps == 60
    # a config file given by a relative path
    Path("configs").mkdir(exist_ok=True)
    shipped = yaml.safe_load((cwd / run / "config.yml").read_text())
    Path("configs/hjdqn.yml").write_text(yaml.safe_dump({ENV_ID: {**shipped, "n_timesteps": 60}}))
    assert main(["train", "--algo", "hjdqn", "--env", ENV_ID, "--config", "configs/hjdqn.yml", "--output", "runs/own"]) == 0
    assert yaml.safe_load((cwd / "runs/own/config.yml").read_text())["buffer_size"] == TINY_HJDQN["buffer_size"]

    model = str(run / "model.zip")
    small = ["--env", ENV_ID, "--episodes", "1", "--max-steps", "10", "--env-kwargs", f"image_size={SMALL_IMAGE}"]
    assert main(["evaluate", "--model", model, *small, "--output", "evaluations"]) == 0
    assert json.loads((cwd / "evaluations/evaluation.json").read_text())["shielded"]["n_episodes"] == 1
    assert main(["evaluate", "--model", model, *small]) == 0  # default: beside the model
    assert (cwd / run / "evaluation.json").is_file() and (cwd / run / "evaluation.md").is_file()
    capsys.readouterr()
    # the lookahead rule reads a world model folder by its relative path (one on another backbone is refused)
    code = main(["evaluate", "--model", model, *small, "--mode", "lookahead", "--world-model", "runs/missing-wm"])
    assert code == 2 and "runs/missing-wm" in capsys.readouterr().err

    assert main(["report", str(run), "--output", "reports/table.md"]) == 0
    assert "| critic-only |" in (cwd / "reports/table.md").read_text()
    assert main(["brs", "--model", model, "--output", "figures/brs.png"]) == 0
    assert (cwd / "figures/brs.png").stat().st_size > 10_000
    assert main(["brs", "--model", model]) == 0 and (cwd / run / "brs.png").is_file()


@pytest.mark.expensive
def test_quickstart_writes_into_a_relative_folder(cwd, capsys):
    """The quickstart computes the ground-truth BRS of the Dubins car, which takes tens of seconds on its own."""
    assert main(["quickstart", "--output", "runs/quickstart", "--n-timesteps", "100", "--episodes", "1", "--tau", "0.1"]) == 0
    assert {"report.md", "results.json", "brs.png"} <= {p.name for p in (cwd / "runs/quickstart").iterdir()}
    assert '"model": "runs/quickstart/train/model.zip"' in capsys.readouterr().out
