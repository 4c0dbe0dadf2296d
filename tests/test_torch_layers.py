import gymnasium as gym
import numpy as np
import pytest
import torch as th
from torch import nn

from sb3_hjsafe import HJDQN
from sb3_hjsafe.common.torch_layers import KeypointCNN, SpatialSoftmax, resolve_class_names


def test_spatial_softmax_finds_the_peak():
    maps = th.full((1, 2, 5, 5), -50.0)
    maps[0, 0, 0, 4] = 50.0  # top-right corner: x = 1, y = -1 in the keypoint frame
    maps[0, 1, 2, 2] = 50.0  # centre
    keypoints = SpatialSoftmax(5, 5)(maps)
    np.testing.assert_allclose(keypoints.detach().numpy(), [[1.0, -1.0, 0.0, 0.0]], atol=1e-4)


def test_keypoint_cnn_shapes_and_gradients():
    space = gym.spaces.Box(0, 255, (3, 64, 64), np.uint8)
    extractor = KeypointCNN(space, features_dim=32, channels=8, keypoints=4)
    features = extractor(th.rand(5, 3, 64, 64))
    assert features.shape == (5, 32)
    features.sum().backward()
    assert all(p.grad is not None for p in extractor.parameters())
    with pytest.raises(TypeError, match="image observation space"):
        KeypointCNN(gym.spaces.Box(-1, 1, (4,)))


def test_extractor_named_in_a_config_is_resolved():
    kwargs = resolve_class_names({"features_extractor_class": "KeypointCNN", "net_arch": [8]})
    assert kwargs["features_extractor_class"] is KeypointCNN
    model = HJDQN(
        "CnnPolicy", "sb3_hjsafe/DubinsCar-v0", buffer_size=10, policy_kwargs={"features_extractor_class": "KeypointCNN"}
    )
    assert isinstance(model.policy.q_net.features_extractor, KeypointCNN)
    with pytest.raises(
        ValueError,
        match=r"unknown features_extractor_class 'Keypoint'; Did you mean 'KeypointCNN'\? "
        r"valid names: \['KeypointCNN', 'NatureCNN'\]",
    ):
        resolve_class_names({"features_extractor_class": "Keypoint"})


def test_activation_named_in_a_config_is_resolved():
    for name in ("LeakyReLU", "nn.LeakyReLU"):
        resolved = resolve_class_names({"activation_fn": name, "net_arch": [8]})
        assert resolved == {"activation_fn": nn.LeakyReLU, "net_arch": [8]}
    policy_kwargs = {"activation_fn": "ELU", "net_arch": [8]}
    model = HJDQN("CnnPolicy", "sb3_hjsafe/DubinsCar-v0", buffer_size=10, policy_kwargs=policy_kwargs)
    assert any(isinstance(layer, nn.ELU) for layer in model.policy.q_net.q_net)
    assert not any(isinstance(layer, nn.ReLU) for layer in model.policy.q_net.q_net)
    with pytest.raises(ValueError, match=r"unknown activation_fn 'LeakyRelu'; Did you mean 'LeakyReLU'\?"):
        resolve_class_names({"activation_fn": "LeakyRelu"})
