"""The one margin resolver: objects that offer a margin source, and a config's ``{classifier: PATH}`` in both
training paths (``sb3-hjsafe train`` and the rl-zoo3 launcher)."""

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import yaml
from helpers import SMALL_IMAGE

from sb3_hjsafe import HJDQN
from sb3_hjsafe.backbones import make_backbone
from sb3_hjsafe.classifier import ClassifierMargin, FailureClassifier
from sb3_hjsafe.hj.algorithms import load_safety_model
from sb3_hjsafe.hj.margins import MARGIN_FILES, InfoMargin, MarginSource, make_margin_source
from sb3_hjsafe.zoo.run import train

ENV_ID = "sb3_hjsafe/DubinsCar-v0"
#: a tiny fine-tuned HJDQN on 40 px Dubins images: its raw images reach the classifier, which encodes them itself
TINY = {
    "buffer_size": 200,
    "learning_starts": 40,
    "batch_size": 8,
    "n_envs": 1,
    "backbone": "scratch_cnn",
    "finetune": True,
    "backbone_kwargs": {"size": "tiny"},
    "policy_kwargs": {"net_arch": [16]},
    "env_kwargs": {"image_size": SMALL_IMAGE},
}


class ConstantMargin(MarginSource):
    name = "constant"

    def reset_margins(self, observations, infos):
        return np.full(len(infos), 0.5, np.float32)

    def step_margins(self, observations, rewards, infos):
        return np.full(len(infos), 0.5, np.float32)


class OffersAMargin:
    """Not a MarginSource itself: it offers one, as a trained failure classifier does."""

    def as_margin_source(self):
        return ConstantMargin()


@pytest.fixture
def classifier_file(tmp_path):
    classifier = FailureClassifier(
        make_backbone("scratch_cnn", size="tiny"), (3, SMALL_IMAGE, SMALL_IMAGE), backbone_kwargs={"size": "tiny"}
    )
    return classifier.save(tmp_path / "classifier.safetensors")


def test_an_object_offering_a_margin_source_is_one():
    assert isinstance(make_margin_source(OffersAMargin()), ConstantMargin)
    assert isinstance(make_margin_source("info", key="gap"), InfoMargin)
    with pytest.raises(
        ValueError, match=r"unknown margin source 'distance'; valid: 'info', 'reward', 'cost', 'module:function'"
    ):
        make_margin_source("distance")
    with pytest.raises(TypeError, match=r"margin must be 'info', 'reward'.*got int"):
        make_margin_source(3)


def test_a_mapping_names_a_saved_classifier(classifier_file):
    assert set(MARGIN_FILES) == {"classifier"}
    source = make_margin_source({"classifier": str(classifier_file)})
    assert isinstance(source, ClassifierMargin) and source.spec.name == "scratch_cnn"
    with pytest.raises(ValueError, match=r"must be one of \['\{classifier: PATH\}'\], got \{'critic': 'x'\}"):
        make_margin_source({"critic": "x"})
    with pytest.raises(FileNotFoundError, match="no classifier file"):
        make_margin_source({"classifier": str(classifier_file.parent / "missing.safetensors")})


def test_the_constructor_takes_the_config_form(classifier_file):
    env = gym.make(ENV_ID, image_size=SMALL_IMAGE)
    kwargs = {key: value for key, value in TINY.items() if key not in ("n_envs", "env_kwargs")}
    model = HJDQN("CnnPolicy", env, margin={"classifier": str(classifier_file)}, **kwargs)
    assert isinstance(model.margin_source, ClassifierMargin) and not model.margin_source.latents_only
    model.learn(48)
    # h(z) of the stored states, not info["margin"]: the classifier's own output for the same images
    n = model.replay_buffer.pos
    images = model.replay_buffer.observations[:n, 0]
    expected = model.margin_source.classifier.predict_margin(images)
    np.testing.assert_allclose(model.replay_buffer.margins[:n, 0], expected, rtol=1e-5, atol=1e-5)


def test_sb3_hjsafe_train_resolves_a_classifier_margin_from_yaml(tmp_path, classifier_file):
    config = tmp_path / "hjdqn.yml"
    config.write_text(yaml.safe_dump({ENV_ID: {"policy": "CnnPolicy", "margin": {"classifier": str(classifier_file)}}}))
    result = train("hjdqn", ENV_ID, tmp_path / "run", config=config, n_timesteps=60, overrides=TINY, progress_bar=False)
    model = load_safety_model(result.model_path)
    assert isinstance(model.margin_source, ClassifierMargin) and model.num_timesteps == 60


def test_the_rl_zoo_launcher_resolves_a_classifier_margin_from_yaml(tmp_path, classifier_file):
    config = tmp_path / "hjdqn.yml"
    entry = {"n_timesteps": 60, "policy": "CnnPolicy", **TINY, "margin": {"classifier": str(classifier_file)}}
    config.write_text(yaml.safe_dump({ENV_ID: entry}))
    command = [sys.executable, "-m", "sb3_hjsafe.zoo.train", "--algo", "hjdqn", "--env", ENV_ID, "--conf-file", str(config)]
    command += ["-f", str(tmp_path / "logs"), "--seed", "0", "--eval-freq", "-1"]
    finished = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert finished.returncode == 0, finished.stderr[-3000:]
    saved = list((tmp_path / "logs" / "hjdqn").glob("*/*.zip"))
    assert saved and isinstance(load_safety_model(saved[0]).margin_source, ClassifierMargin)


@pytest.mark.parametrize("returned", [None, True, "half", np.zeros(2)])
def test_a_margin_function_that_returns_no_number_is_named(returned):
    def gap(observation, info):
        return 1.0 if info["env"] == 0 else returned  # env 0 is fine, env 1 is not

    with pytest.raises(TypeError, match=r"margin function gap returned .* for env 1: a margin function must return one"):
        make_margin_source(gap).step_margins(np.zeros((2, 1)), np.zeros(2), [{"env": 0}, {"env": 1}])
    assert make_margin_source(lambda obs, info: np.float16(0.5)).reset_margins(np.zeros((1, 1)), [{}]).tolist() == [0.5]


def test_a_reward_that_is_never_negative_warns_once():
    source = make_margin_source("reward")
    rewards = np.full(10, 0.5)
    with pytest.warns(UserWarning, match=r"none of the first 1000 rewards was negative"):
        for _ in range(100):
            source.step_margins(None, rewards, [{}] * 10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        source.step_margins(None, rewards, [{}] * 10)  # once is enough
        signed = make_margin_source("reward")
        for _ in range(200):
            signed.step_margins(None, np.array([0.5, -0.1]), [{}, {}])  # a signed margin: no warning


def test_a_margin_function_of_three_arguments_gets_the_env_index():
    seen = []

    def per_env(observation, info, env_index):
        seen.append(env_index)
        return float(env_index) - 0.5

    assert make_margin_source(per_env).step_margins(np.zeros((3, 1)), np.zeros(3), [{}] * 3).tolist() == [-0.5, 0.5, 1.5]
    assert seen == [0, 1, 2]
    assert make_margin_source(lambda *args: len(args)).reset_margins(np.zeros((1, 1)), [{}]).tolist() == [2.0]


class CostWalk(gym.Env):
    """Safety-Gymnasium's conventions: no cost at reset; each step's ``info["cost"]`` is 1 in the hazard (x > 1)."""

    observation_space = gym.spaces.Box(-5.0, 5.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = 0.0
        return np.array([self.x], np.float32), {}

    def step(self, action):
        self.x += 0.5 if action == 1 else -0.5
        cost = float(self.x > 1.0)
        return np.array([self.x], np.float32), 0.0, False, abs(self.x) >= 3, {"cost": cost, "cost_hazards": cost}


def test_safety_gymnasium_costs_are_failure_labels():
    source = make_margin_source("cost")
    assert source.name == "cost info['cost']" and make_margin_source("cost", "cost_hazards").key == "cost_hazards"
    assert np.isnan(source.reset_margins(None, [{}])).all()  # the first state takes its successor's label
    assert source.step_margins(None, np.zeros(3), [{"cost": 0.0}, {"cost": 2.5}, {"cost": 0}]).tolist() == [1, -1, 1]
    with pytest.raises(ValueError, match=r"env 0 returned no info\['cost'\] with a step .*'cost_hazards'"):
        source.step_margins(None, np.zeros(1), [{"cost_hazards": 1.0}])
    model = HJDQN("MlpPolicy", CostWalk(), margin="cost", buffer_size=200, learning_starts=20, batch_size=8, seed=0)
    model.learn(120)
    buffer = model.replay_buffer
    margins, next_margins = buffer.margins[: buffer.pos, 0], buffer.next_margins[: buffer.pos, 0]
    assert set(np.unique(margins)) <= {-1.0, 1.0} and (next_margins == -1).any() and (next_margins == 1).any()
    x_next = buffer.next_observations[: buffer.pos, 0, 0]
    assert np.array_equal(next_margins == -1, x_next > 1.0)  # unsafe exactly where the env charged a cost
