"""compile_backbone: a fine-tuned backbone compiled for the gradient steps, with the same numbers as eager."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure

from sb3_hjsafe import HJDDPG, HJDQN
from tests.test_backbone_algorithms import make, raw_observations

pytestmark = pytest.mark.usefixtures("one_thread")
ENV_ID = "sb3_hjsafe/DubinsCar-v0"


def test_compiled_gradient_steps_match_eager_and_the_model_loads_eager(tmp_path):
    model = make(HJDQN, ENV_ID, finetune=True, compile_backbone=True)
    assert not model._backbone_compiled  # nothing compiles before the first gradient step
    model.learn(48)
    assert model._backbone_compiled and model.backbone._compiled_call_impl is not None
    model.save(tmp_path / "model")
    loaded = HJDQN.load(tmp_path / "model", device="cpu")
    assert loaded.compile_backbone and not loaded._backbone_compiled  # kept, and eager until it trains
    observations = raw_observations(ENV_ID)
    before = model.q_values(observations)
    np.testing.assert_allclose(loaded.q_values(observations).numpy(), before.numpy(), atol=1e-5)

    # The same gradient steps, compiled and eager, on the same weights, optimizer state and replay buffer.
    loaded.compile_backbone = False
    loaded.replay_buffer = model.replay_buffer
    loaded.set_logger(configure(None, []))
    for each in (model, loaded):
        np.random.seed(1)
        th.manual_seed(1)
        each.train(gradient_steps=3, batch_size=16)
    after = model.q_values(observations)
    assert not th.allclose(after, before, atol=1e-4)  # the steps changed the values
    np.testing.assert_allclose(loaded.q_values(observations).numpy(), after.numpy(), atol=1e-5)
    assert not loaded._backbone_compiled


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"compile_backbone": "yes"}, TypeError, "compile_backbone must be True or False, got str 'yes'"),
        ({"compile_backbone": True}, ValueError, "compiles a fine-tuned backbone"),  # frozen
        ({"compile_backbone": True, "finetune": True, "finetune_blocks": 1}, ValueError, "no finetune_blocks"),
    ],
)
def test_bad_compile_backbone_is_refused(kwargs, error, match):
    with pytest.raises(error, match=match):
        make(HJDQN, ENV_ID, **kwargs)


def test_compile_backbone_needs_a_backbone():
    with pytest.raises(ValueError, match="pass backbone="):
        HJDQN("MlpPolicy", "CartPole-v1", compile_backbone=True, buffer_size=10)


def test_compile_backbone_without_a_cpp_compiler_is_a_clear_error(monkeypatch):
    monkeypatch.setattr("sb3_hjsafe.backbones.setup.shutil.which", lambda name: None)
    with pytest.raises(RuntimeError, match=r"compile_backbone=True needs a C\+\+ compiler"):
        make(HJDQN, ENV_ID, finetune=True, compile_backbone=True)


def test_hjddpg_trains_compiled_and_loads_eager(tmp_path):
    model = make(HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0", finetune=True, compile_backbone=True)
    model.learn(48)
    assert model._backbone_compiled and model.backbone._compiled_call_impl is not None
    model.save(tmp_path / "model")
    loaded = HJDDPG.load(tmp_path / "model", device="cpu")
    assert loaded.compile_backbone and not loaded._backbone_compiled
    observations = raw_observations("sb3_hjsafe/DubinsCarContinuous-v0")
    np.testing.assert_allclose(loaded.value(observations), model.value(observations), atol=1e-5)
