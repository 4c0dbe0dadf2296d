"""SafetyFilter(encoder_dtype="bfloat16"): the frozen backbone runs under bf16 autocast, the Q head stays float32.

Tiny random-init backbones on 32 px Dubins frames: nothing is downloaded.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_hjsafe import HJDQN, SafetyFilter, SafetyShieldWrapper

IMAGE = 32
#: SB3's NatureCNN, the extractor without a backbone, needs larger images
NATURE_CNN_IMAGE = 40
ENV = {"image_size": IMAGE, "terminate_on_failure": False}


pytestmark = pytest.mark.usefixtures("one_thread")


def model(backbone="scratch_cnn", image_size=IMAGE, **kwargs):
    env = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=1, seed=0, env_kwargs={**ENV, "image_size": image_size})
    backbone_kwargs = {"size": "tiny", "image_size": IMAGE} if backbone else None
    policy_kwargs = {"net_arch": [16]} if backbone else {"net_arch": [16], "features_extractor_kwargs": {"features_dim": 16}}
    return HJDQN(
        "CnnPolicy",
        env,
        backbone=backbone,
        backbone_kwargs=backbone_kwargs,
        buffer_size=100,
        policy_kwargs=policy_kwargs,
        seed=0,
        device="cpu",
        **kwargs,
    )


def frames(n=4, image_size=IMAGE):
    env = gym.make("sb3_hjsafe/DubinsCar-v0", **{**ENV, "image_size": image_size})
    observation, _ = env.reset(seed=0)
    out = []
    for _ in range(n):
        out.append(observation)
        observation, *_ = env.step(1)
    return np.stack(out)


def output_dtypes(modules):
    """Record the dtype of every Linear/Conv2d output inside ``modules``."""
    seen = []
    for module in modules:
        for layer in module.modules():
            if isinstance(layer, th.nn.Linear | th.nn.Conv2d):
                layer.register_forward_hook(lambda _m, _i, out: seen.append(out.dtype))
    return seen


def test_bfloat16_runs_the_backbone_in_bf16_and_the_head_in_float32():
    hj = model()
    backbone_dtypes, head_dtypes = output_dtypes([hj.backbone]), output_dtypes([hj.q_net])
    obs, nominal = frames(), np.array([0, 1, 2, 1])
    action, info = SafetyFilter(hj, encoder_dtype="bfloat16").decide(obs, nominal)
    assert backbone_dtypes and set(backbone_dtypes) == {th.bfloat16}
    assert head_dtypes and set(head_dtypes) == {th.float32}
    assert info["value"].dtype == np.float32 and action.shape == (4,)


def test_bfloat16_values_stay_close_to_float32_and_float32_is_unchanged():
    hj = model()
    obs, nominal = frames(), np.array([0, 1, 2, 1])
    backbone_dtypes = output_dtypes([hj.backbone])
    _, fp32 = SafetyFilter(hj).decide(obs, nominal)
    assert set(backbone_dtypes) == {th.float32}  # the default runs as before
    np.testing.assert_allclose(fp32["value"], hj.q_value(obs, nominal), rtol=0, atol=0)
    _, bf16 = SafetyFilter(hj, encoder_dtype="bfloat16").decide(obs, nominal)
    spread = np.abs(fp32["value"]).max()
    assert not np.array_equal(bf16["value"], fp32["value"])  # bf16 really ran
    np.testing.assert_allclose(bf16["value"], fp32["value"], atol=0.1 * spread)


def test_bfloat16_through_the_shield_wrapper():
    hj = model()
    env = SafetyShieldWrapper(gym.make("sb3_hjsafe/DubinsCar-v0", **ENV), SafetyFilter(hj, encoder_dtype="bfloat16"))
    obs, _ = env.reset(seed=0)
    _, fp32 = SafetyFilter(hj).decide(obs, 1)
    backbone_dtypes = output_dtypes([hj.backbone])  # from here on, every backbone call runs under bf16
    _, expected = SafetyFilter(hj, encoder_dtype="bfloat16").decide(obs, 1)
    _, _, _, _, info = env.step(1)
    assert info["shield"]["value"] == expected["value"] != fp32["value"] and info["shield"]["nominal_action"] == 1
    assert backbone_dtypes and set(backbone_dtypes) == {th.bfloat16}


def test_bfloat16_leaves_models_without_a_frozen_backbone_in_float32():
    hj = model(backbone=None, image_size=NATURE_CNN_IMAGE)
    dtypes = output_dtypes([hj.q_net])
    obs, nominal = frames(2, NATURE_CNN_IMAGE), np.array([0, 2])
    _, info = SafetyFilter(hj, encoder_dtype="bfloat16").decide(obs, nominal)
    assert set(dtypes) == {th.float32}
    np.testing.assert_array_equal(info["value"], SafetyFilter(hj).decide(obs, nominal)[1]["value"])


@pytest.mark.parametrize("bad", ["float16", "bf16", None])
def test_unknown_encoder_dtype_names_the_choices(bad):
    with pytest.raises(ValueError, match=r"encoder_dtype .*valid dtypes: \['float32', 'bfloat16'\]"):
        SafetyFilter(model(), encoder_dtype=bad)
