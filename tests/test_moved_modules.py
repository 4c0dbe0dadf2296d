"""Modules that moved keep their earlier paths for models saved before: the same module objects, one class each."""

import base64
import importlib
import json
import pickle
import zipfile

import gymnasium as gym
import pytest

from sb3_hjsafe import HJDQN
from sb3_hjsafe.common import MOVED


@pytest.mark.parametrize("earlier", sorted(MOVED))
def test_an_earlier_path_imports_the_module_it_moved_to(earlier):
    assert importlib.import_module(earlier) is importlib.import_module(MOVED[earlier])


def test_a_model_that_names_its_buffer_by_its_earlier_module_loads(tmp_path):
    from sb3_hjsafe.hj.buffers import MarginReplayBuffer

    model = HJDQN("MlpPolicy", gym.make("CartPole-v1"), margin="helpers:pole_margin", buffer_size=50, device="cpu")
    model.save(tmp_path / "model")
    # what a model saved before the move holds: SB3's pickled reference to the buffer class's earlier module
    with zipfile.ZipFile(tmp_path / "model.zip") as source:
        data = json.loads(source.read("data"))
        earlier = pickle.dumps(pickle.loads(b"csb3_hjsafe.common.buffers\nMarginReplayBuffer\n."), protocol=0)
        assert earlier.startswith(b"csb3_hjsafe.hj.buffers")  # (a class pickles by its module's name)
        data["replay_buffer_class"][":serialized:"] = base64.b64encode(
            b"csb3_hjsafe.common.buffers\nMarginReplayBuffer\n."
        ).decode()
        with zipfile.ZipFile(tmp_path / "earlier.zip", "w") as target:
            for item in source.infolist():
                target.writestr(item, json.dumps(data) if item.filename == "data" else source.read(item.filename))
    assert HJDQN.load(tmp_path / "earlier.zip", device="cpu").replay_buffer_class is MarginReplayBuffer
