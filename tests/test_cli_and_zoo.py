import json
import subprocess
import sys

import pytest
import yaml
from helpers import SMALL_IMAGE, TINY_HJDQN, cli_overrides

from sb3_hjsafe.cli import main
from sb3_hjsafe.hj.algorithms import get_algorithm, load_safety_model
from sb3_hjsafe.zoo.config import config_path, load_hyperparameters
from sb3_hjsafe.zoo.run import latest_checkpoint, run_checkpoints, train


def test_unknown_algorithm_gets_a_suggestion():
    with pytest.raises(ValueError, match=r"Did you mean 'hjdqn'.*Valid algorithms: \['hjddpg', 'hjdqn'\]"):
        get_algorithm("hjdq")


def test_cli_reports_bad_env_id_with_suggestion(capsys):
    assert main(["train", "--algo", "hjdqn", "--env", "sb3_hjsafe/DubinsCar-v1", "--n-timesteps", "10"]) == 2
    assert "Did you mean 'sb3_hjsafe/DubinsCar-v0'" in capsys.readouterr().err


def test_cli_train_evaluate_brs(tmp_path, capsys):
    run = tmp_path / "run"
    overrides = cli_overrides(TINY_HJDQN)
    assert (
        main(
            [
                "train",
                "--algo",
                "hjdqn",
                "--env",
                "sb3_hjsafe/DubinsCar-v0",
                "--n-timesteps",
                "120",
                "--output",
                str(run),
                "--hyperparams",
                *overrides,
            ]
        )
        == 0
    )
    assert (run / "model.zip").is_file()
    recorded = yaml.safe_load((run / "config.yml").read_text())
    assert recorded["buffer_size"] == 500 and recorded["env_kwargs"]["image_size"] == SMALL_IMAGE
    assert {"args.yml", "command.txt", "versions.json"} <= {p.name for p in run.iterdir()}

    model = str(run / "model.zip")
    assert (
        main(
            [
                "evaluate",
                "--model",
                model,
                "--env",
                "sb3_hjsafe/DubinsCar-v0",
                "--episodes",
                "2",
                "--env-kwargs",
                f"image_size={SMALL_IMAGE}",
                "--max-steps",
                "50",
            ]
        )
        == 0
    )
    report = json.loads((run / "evaluation.json").read_text())
    assert report["shielded"]["n_episodes"] == 2 and "| shielded |" in (run / "evaluation.md").read_text()
    assert report["starts"] == "recoverable"  # the Dubins cars' default: starts outside the true BRS
    assert "episodes start outside the true BRS" in capsys.readouterr().out
    ordinary = ["--env", "sb3_hjsafe/DubinsCar-v0", "--episodes", "1", "--max-steps", "5", "--starts", "all"]
    assert main(["evaluate", "--model", model, *ordinary]) == 0
    assert json.loads((run / "evaluation.json").read_text())["starts"] == "all"
    assert main(["evaluate", "--model", model, *ordinary[:-1], "recoverable", "--env", "CartPole-v1"]) == 2
    assert "--starts recoverable needs a true BRS" in capsys.readouterr().err
    # tau chosen on validation episodes, never on test seeds
    small = ["--env", "sb3_hjsafe/DubinsCar-v0", "--env-kwargs", f"image_size={SMALL_IMAGE}", "max_episode_steps=5"]
    assert main(["evaluate", "--model", model, *small, "--episodes", "1", "--tau", "auto"]) == 0
    report = json.loads((run / "evaluation.json").read_text())
    assert [row["tau"] for row in report["tau_validation"]] == [0.0, 0.05, 0.1, 0.2, 0.3]
    assert report["tau"] in (0.0, 0.05, 0.1, 0.2, 0.3)
    assert main(["evaluate", "--model", model, *small, "--tau", "auto", "--seed", "20010"]) == 2
    assert "overlap the test seeds" in capsys.readouterr().err
    # a margin of another scale chooses from its own grid; the grid is checked before any episode runs
    own_grid = ["--episodes", "1", "--tau", "auto", "--tau-candidates", "0.5", "0"]
    assert main(["evaluate", "--model", model, *small, *own_grid]) == 0
    report = json.loads((run / "evaluation.json").read_text())
    assert [row["tau"] for row in report["tau_validation"]] == [0.0, 0.5] and report["tau"] in (0.0, 0.5)
    assert main(["evaluate", "--model", model, *small, "--tau", "0.1", "--tau-candidates", "0.5"]) == 2
    assert "--tau-candidates needs --tau auto (got --tau 0.1)" in capsys.readouterr().err
    assert main(["evaluate", "--model", model, *small, "--tau", "auto", "--tau-candidates", "0", "nan"]) == 2
    assert "a tau candidate must be a finite number, got nan" in capsys.readouterr().err
    # validation episodes side by side: the same episodes, so the same choice and rows
    assert main(["evaluate", "--model", model, *small, *own_grid, "--validation-side-by-side", "7"]) == 0
    batched = json.loads((run / "evaluation.json").read_text())
    assert batched["validation_side_by_side"] == 7 and batched["tau"] == report["tau"]
    for rows in (batched["tau_validation"], report["tau_validation"]):
        for row in rows:
            row.pop("mean_decision_ms")
    assert batched["tau_validation"] == report["tau_validation"]
    assert main(["evaluate", "--model", model, *small, "--tau", "0.1", "--validation-side-by-side", "4"]) == 2
    assert "--validation-side-by-side needs --tau auto (got --tau 0.1)" in capsys.readouterr().err
    assert main(["evaluate", "--model", model, *small, "--tau", "auto", "--validation-side-by-side", "0"]) == 2
    assert "--validation-side-by-side must be a number of episodes, at least 1; got 0" in capsys.readouterr().err
    assert main(["report", str(run), "--output", str(tmp_path / "table.md")]) == 0
    table = (tmp_path / "table.md").read_text()
    assert "| critic-only |" in table and f"| {report['tau']:g} |" in table
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert "no config.yml" in capsys.readouterr().err
    # the model was trained on 40 px images: evaluate takes that from its run, and a 64 px env asked for is refused
    one = ["evaluate", "--model", model, "--env", "sb3_hjsafe/DubinsCar-v0", "--episodes", "1", "--max-steps", "5"]
    assert main(one) == 0
    assert "observation options the model was trained with (its run's config.yml): {'image_size': 40}" in (
        capsys.readouterr().out
    )
    assert main([*one, "--env-kwargs", "image_size=64"]) == 2
    assert "expected (3, 40, 40)" in capsys.readouterr().err

    assert main(["brs", "--model", model, "--output", str(tmp_path / "brs.png")]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert 0.0 <= metrics["iou"] <= 1.0 and (tmp_path / "brs.png").stat().st_size > 10_000


def test_a_finished_training_goes_on_from_its_final_model(tmp_path):
    first = train(
        "hjdqn",
        "sb3_hjsafe/DubinsCar-v0",
        tmp_path,
        n_timesteps=100,
        overrides=TINY_HJDQN,
        checkpoint_freq=40,
        progress_bar=False,
    )
    assert first.resumed_from is None
    newest = latest_checkpoint(tmp_path / "checkpoints")
    assert newest is not None and newest.name == "checkpoint_80_steps.zip"
    assert [steps for steps, _ in run_checkpoints(tmp_path / "checkpoints")] == [40, 80]
    again = train(
        "hjdqn",
        "sb3_hjsafe/DubinsCar-v0",
        tmp_path,
        n_timesteps=160,
        overrides=TINY_HJDQN,
        checkpoint_freq=40,
        progress_bar=False,
    )
    assert again.resumed_from == tmp_path / "model.zip"  # the finished run goes on from its final model
    assert load_safety_model(again.model_path).num_timesteps == 160
    done = train("hjdqn", "sb3_hjsafe/DubinsCar-v0", tmp_path, n_timesteps=160, overrides=TINY_HJDQN, progress_bar=False)
    assert done.resumed_from is None and done.model_path == tmp_path / "model.zip"  # nothing left to train


def test_config_files_are_read_safely(tmp_path):
    bad = tmp_path / "bad.yml"
    bad.write_text('default:\n  policy_kwargs: "dict(net_arch=[64])"\n')
    with pytest.raises(ValueError, match="never evaluated"):
        load_hyperparameters(bad, "sb3_hjsafe/DubinsCar-v0")
    nodefault = tmp_path / "nodefault.yml"
    nodefault.write_text("sb3_hjsafe/DubinsCar-v0:\n  gamma: 0.9\n")
    with pytest.raises(ValueError, match="Did you mean 'sb3_hjsafe/DubinsCar-v0'"):
        load_hyperparameters(nodefault, "sb3_hjsafe/DubinsCar-v9")
    schedule = tmp_path / "schedule.yml"
    schedule.write_text("default:\n  learning_rate: lin_1e-3\n")
    assert load_hyperparameters(schedule, "x")["learning_rate"](1.0) == pytest.approx(1e-3)


def test_env_wrappers_of_a_config_wrap_every_training_env_in_order(tmp_path):
    import gymnasium as gym

    from sb3_hjsafe.wrappers import GreyscaleHistory
    from sb3_hjsafe.zoo.config import env_wrapper

    spec = [
        {"sb3_hjsafe.wrappers.GreyscaleHistory": {"stride": 2}},
        {"gymnasium.wrappers.TimeLimit": {"max_episode_steps": 7}},
    ]
    wrapped = env_wrapper(spec)(gym.make("sb3_hjsafe/DubinsCar-v0", image_size=SMALL_IMAGE))
    assert isinstance(wrapped, gym.wrappers.TimeLimit) and isinstance(wrapped.env, GreyscaleHistory)
    assert wrapped.env.history.stride == 2 and wrapped.spec.max_episode_steps == 7
    assert env_wrapper(None) is None
    with pytest.raises(ValueError, match=r"env_wrapper 'sb3_hjsafe.wrappers.NoSuchWrapper' is not a wrapper: write module"):
        env_wrapper("sb3_hjsafe.wrappers.NoSuchWrapper")
    result = train(
        "hjdqn",
        "sb3_hjsafe/DubinsCar-v0",
        tmp_path,
        n_timesteps=60,
        overrides={**TINY_HJDQN, "env_wrapper": spec},
        progress_bar=False,
    )
    assert yaml.safe_load((tmp_path / "config.yml").read_text())["env_wrapper"] == spec
    assert load_safety_model(result.model_path).num_timesteps >= 60
    with pytest.raises(ValueError, match="is not a wrapper"):
        train("hjdqn", "sb3_hjsafe/DubinsCar-v0", tmp_path / "bad", overrides={"env_wrapper": "no_module.Wrapper"})
    assert not (tmp_path / "bad").exists()  # refused before the run folder is written


def test_loading_a_truncated_model_is_a_clear_error(tmp_path):
    broken = tmp_path / "broken.zip"
    broken.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match="corrupt or truncated"):
        load_safety_model(broken)
    with pytest.raises(FileNotFoundError):
        load_safety_model(tmp_path / "missing.zip")


def test_rl_zoo_launcher_trains_hjdqn(tmp_path):
    config = tmp_path / "hjdqn.yml"
    entry = {"n_timesteps": 100, "policy": "CnnPolicy", "backbone": "scratch_cnn", "finetune": True, **TINY_HJDQN}
    config.write_text(yaml.safe_dump({"sb3_hjsafe/DubinsCar-v0": entry}))
    command = [
        sys.executable,
        "-m",
        "sb3_hjsafe.zoo.train",
        "--algo",
        "hjdqn",
        "--env",
        "sb3_hjsafe/DubinsCar-v0",
        "--conf-file",
        str(config),
        "-f",
        str(tmp_path / "logs"),
        "--seed",
        "0",
        "--eval-freq",
        "-1",
    ]
    subprocess.run(command, check=True, capture_output=True, timeout=300)
    saved = list((tmp_path / "logs" / "hjdqn").glob("*/*.zip"))
    assert saved and load_safety_model(saved[0]).num_timesteps == 100


@pytest.mark.parametrize("threads", [0, 1.5, True])
def test_quickstart_refuses_a_bad_thread_count_before_writing_anything(tmp_path, threads):
    from sb3_hjsafe.quickstart import run_quickstart

    with pytest.raises(ValueError, match=f"threads must be an int >= 1, got {threads!r}"):
        run_quickstart(tmp_path / "run", threads=threads)
    assert not (tmp_path / "run").exists()


def test_quickstart_trains_eagerly_and_says_so_without_a_cpp_compiler(tmp_path, monkeypatch):
    from sb3_hjsafe.quickstart import training_overrides

    assert load_hyperparameters(config_path("hjdqn", None), "sb3_hjsafe/DubinsCar-v0")["compile_backbone"] is True
    assert training_overrides(None) == {}  # this machine has a compiler
    monkeypatch.setattr("sb3_hjsafe.backbones.setup.shutil.which", lambda name: None)
    with pytest.warns(UserWarning, match="no C.. compiler .* trains its encoder eagerly .compile_backbone=False."):
        assert training_overrides(None) == {"compile_backbone": False}
    eager = tmp_path / "eager.yml"  # a config that does not compile needs nothing changed
    eager.write_text(yaml.safe_dump({"sb3_hjsafe/DubinsCar-v0": {"policy": "CnnPolicy", "compile_backbone": False}}))
    assert training_overrides(eager) == {}


def test_evaluation_takes_the_observation_options_a_run_trained_with(tmp_path):
    from sb3_hjsafe.envs import observation_options
    from sb3_hjsafe.zoo.run import trained_observation_options

    assert observation_options("sb3_hjsafe/HighwayFollow-v0") == (
        "image_size",
        "frame_history",
        "history_stride",
        "proprio",
        "continuous",
    )
    assert observation_options("sb3_hjsafe/DubinsCar-v0") == ("image_size", "proprio")
    env_kwargs = {"frame_history": 3, "history_stride": 3, "initial_gap": [3.0, 45.0], "initial_speed": [10.0, 35.0]}
    (tmp_path / "config.yml").write_text(yaml.safe_dump({"env_kwargs": env_kwargs}))
    (tmp_path / "args.yml").write_text(yaml.safe_dump({"env": "sb3_hjsafe/HighwayFollow-v0"}))
    model = tmp_path / "model.zip"
    # the frame history is what the model sees; the training distribution of gaps and speeds is not
    expected = {"frame_history": 3, "history_stride": 3}
    assert trained_observation_options(model, "sb3_hjsafe/HighwayFollow-v0") == expected
    assert trained_observation_options(model, "sb3_hjsafe:sb3_hjsafe/HighwayFollow-v0") == expected
    assert trained_observation_options(model, "sb3_hjsafe/DubinsCar-v0") == {}  # trained on another env
    assert trained_observation_options(tmp_path / "elsewhere" / "model.zip", "sb3_hjsafe/HighwayFollow-v0") == {}


def test_evaluation_env_options_layer_defaults_training_protocol_and_overrides(tmp_path):
    from sb3_hjsafe.zoo.run import evaluation_env_kwargs

    (tmp_path / "config.yml").write_text(yaml.safe_dump({"env_kwargs": {"frame_history": 3, "initial_gap": [3, 9]}}))
    (tmp_path / "args.yml").write_text(yaml.safe_dump({"env": "sb3_hjsafe/HighwayFollow-v0"}))
    model = tmp_path / "model.zip"
    follow = "sb3_hjsafe/HighwayFollow-v0"
    assert evaluation_env_kwargs(model, follow) == {"terminate_on_failure": False, "frame_history": 3}
    # the protocol over the package's default and the training, the caller over everything
    protocol = {"terminate_on_failure": True, "frame_history": 1}
    assert evaluation_env_kwargs(model, follow, protocol) == {"terminate_on_failure": True, "frame_history": 1}
    assert evaluation_env_kwargs(model, follow, protocol, {"frame_history": 5}) == {
        "terminate_on_failure": True,
        "frame_history": 5,
    }
    # another package's env keeps its own options: no package default, no training options of another env
    assert evaluation_env_kwargs(model, "CartPole-v1") == {}
    assert evaluation_env_kwargs(model, "CartPole-v1", overrides={"sutton_barto_reward": True}) == {
        "sutton_barto_reward": True
    }


def test_quickstart_results_hold_recoverable_starts_seed_threads_and_wall_time(tmp_path):
    """A quickstart cut to 100 steps (no gradient step yet): what results.json records, not what a filter learns."""
    from sb3_hjsafe.common.utils import sha256_file
    from sb3_hjsafe.eval.protocol import TEST_SEED
    from sb3_hjsafe.quickstart import PROTOCOL_FILE, run_quickstart

    results = run_quickstart(tmp_path, n_timesteps=100, n_episodes=2, tau=0.1, seed=3, threads=2, progress_bar=False)
    assert results["seed"] == 3 and results["threads"] == 2
    assert results["config"].endswith("zoo_configs/hjdqn.yml")
    for name in ("shielded", "unshielded", "oracle"):
        row = results["recoverable"][name]
        assert row["episodes"] == 2
        assert {"violations_per_episode", "success_rate", "interventions_per_episode"} <= set(row)
    assert results["recoverable"]["oracle"]["violations_per_episode"] == 0
    assert results["recoverable"]["unshielded"]["interventions_per_episode"] == 0
    # 100 steps train in a few hundredths of a second once torch is warm: train_seconds (0.1 s steps) may read 0
    assert results["wall_seconds"] > 0 and results["wall_seconds"] >= results["train_seconds"] >= 0
    assert json.loads((tmp_path / "results.json").read_text()) == results
    episodes = json.loads((tmp_path / "episodes.json").read_text())
    assert [row["seed"] for row in episodes["recoverable_shielded_episodes"]] == [TEST_SEED, TEST_SEED + 1]
    # the shipped protocol file it ran under, with its digest; its test count is the one asked for
    assert results["protocol_sha256"] == sha256_file(PROTOCOL_FILE) and results["protocol"]["test_episodes"] == 2
    assert results["rule"]["tau"] == 0.1 and results["validation_seeds"] == [20_000, 20_019]
    report = (tmp_path / "report.md").read_text()
    assert "## Recoverable starts" in report and "## Ordinary starts" in report and "2 torch thread" in report
