"""CarGoal through the command line: a saved PPO agent on the goal state collects data and is shielded by an
image critic, each reading its own keys of one Dict observation."""

import json

import gymnasium as gym
import numpy as np
import pytest

import sb3_hjsafe  # noqa: F401  (registers the ids)
from sb3_hjsafe import HJDQN
from sb3_hjsafe.cli import main
from sb3_hjsafe.eval.closed_loop import EvaluationSummary, run_episodes

pytest.importorskip("pybullet")
pytest.importorskip("minari")
from stable_baselines3 import PPO

from sb3_hjsafe.data import TrajectoryDataset
from sb3_hjsafe.envs.bullet_car_goal import GoalSeeker


@pytest.fixture(scope="module")
def agent_zip(tmp_path_factory):
    """A PPO agent on the privileged goal state (a few updates: it drives, which is all these tests need)."""
    path = tmp_path_factory.mktemp("agent") / "ppo"
    PPO("MlpPolicy", "sb3_hjsafe/BulletCarGoalState-v0", n_steps=32, batch_size=32, n_epochs=1, seed=0).learn(64).save(path)
    return str(path) + ".zip"


def test_collect_records_a_saved_agent_reading_its_keys(tmp_path, agent_zip, capsys):
    common = ["collect", "--env", "sb3_hjsafe/BulletCarGoal-v0", "--episodes", "2", "--max-episode-steps", "15"]
    output = ["--output", str(tmp_path / "data")]
    agent = ["--controller", agent_zip, "--controller-algo", "ppo", "--controller-keys", "state"]
    assert main([*common, *output, *agent]) == 0
    dataset = TrajectoryDataset.open(tmp_path / "data")
    episode = dataset.episode(0)
    assert dataset.n_episodes == 2 and episode.pixels.shape == (16, 64, 64, 3)
    assert np.isfinite(episode.margin).all() and episode.failure.dtype == bool
    # the agent reads the goal state of the camera env's Dict observation: without its keys it cannot
    assert main([*common, "--output", str(tmp_path / "other"), "--controller", agent_zip, "--controller-algo", "ppo"]) == 2
    assert main([*common, *output, "--controller", agent_zip]) == 2
    assert "--controller-algo is required" in capsys.readouterr().err
    assert main([*common, *output, "--controller-keys", "state"]) == 2


def test_evaluate_shields_a_saved_agent_with_an_image_critic(tmp_path, agent_zip):
    env = gym.make("sb3_hjsafe/BulletCarGoal-v0")  # image and proprioception: what the critic reads
    backbone = {"size": "tiny", "image_size": 64}
    HJDQN("MultiInputPolicy", env, backbone="scratch_cnn", backbone_kwargs=backbone, finetune=True, buffer_size=10).save(
        tmp_path / "safety"
    )
    args = ["evaluate", "--model", str(tmp_path / "safety.zip"), "--env", "sb3_hjsafe/BulletCarGoal-v0"]
    args += ["--nominal", agent_zip, "--nominal-algo", "ppo", "--nominal-keys", "state"]
    args += ["--critic-keys", "image", "proprio", "--env-kwargs", "obs_keys=[image,proprio,state]"]
    args += ["--episodes", "2", "--max-steps", "12", "--output", str(tmp_path)]
    assert main([*args, "--tau=-1e9"]) == 0  # a tau below every value: the shield never intervenes
    report = json.loads((tmp_path / "evaluation.json").read_text())
    assert report["shielded"]["interventions_per_episode"] == 0
    assert report["shielded"]["violations_per_episode"] == report["unshielded"]["violations_per_episode"]
    assert main([*args, "--tau=1e9"]) == 0  # above every value: it always intervenes
    report = json.loads((tmp_path / "evaluation.json").read_text())
    assert report["shielded"]["interventions_per_episode"] == 12
    assert "successes / episode" in (tmp_path / "evaluation.md").read_text()


def test_episodes_with_several_goals_count_each_success():
    env = gym.make("sb3_hjsafe/BulletCarGoal-v0", n_hazards=0)
    episodes = run_episodes(env, GoalSeeker(env), n_episodes=2, seed=5, max_steps=150, progress_bar=False)
    summary = EvaluationSummary.of(episodes)
    assert all(e.success and e.successes >= 2 for e in episodes)
    assert summary.success_rate == 1.0 and summary.successes_per_episode == np.mean([e.successes for e in episodes])
    env.close()


def test_tau_chosen_to_keep_half_the_goals(tmp_path):
    env = gym.make("sb3_hjsafe/BulletCarGoal-v0")
    backbone = {"size": "tiny", "image_size": 64}
    HJDQN("MultiInputPolicy", env, backbone="scratch_cnn", backbone_kwargs=backbone, finetune=True, buffer_size=10).save(
        tmp_path / "safety"
    )
    base = ["evaluate", "--model", str(tmp_path / "safety.zip"), "--env", "sb3_hjsafe/BulletCarGoal-v0", "--nominal", "pid"]
    base += ["--episodes", "1", "--max-steps", "30", "--output", str(tmp_path)]
    args = [*base, "--tau", "auto", "--tau-candidates", "-1000.0", "1000.0"]
    args += ["--tau-criterion", "successes", "--tau-tolerance", "0.5"]
    assert main(args) == 0
    report = json.loads((tmp_path / "evaluation.json").read_text())
    never, always = report["tau_validation"]  # -1000: the scripted agent alone; 1000: the critic's action always
    assert always["interventions_per_episode"] == 30 and never["interventions_per_episode"] == 0
    keeps = [row for row in (never, always) if row["successes_per_episode"] >= 0.5 * never["successes_per_episode"]]
    assert report["tau"] == min(keeps, key=lambda row: (row["violations_per_episode"], row["tau"]))["tau"]
    assert main([*base, "--tau", "0.1", "--tau-criterion", "successes"]) == 2  # it chooses tau: needs --tau auto
    assert main([*args, "--tau-criterion", "goals"]) == 2
