"""LatentVecEnv and the encode-once helpers: latents of the right states, once per step, float16 where lossless."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnvWrapper, VecTransposeImage

from sb3_hjsafe.backbones import make_backbone
from sb3_hjsafe.backbones.encoding import (
    FP16_TOLERANCE,
    LatentEncoder,
    encode_images,
    float16_error,
    latent_space_of,
    resolve_latent_dtype,
)
from sb3_hjsafe.wrappers.latent import LatentVecEnv

IMAGE = 32
ENV_ID = "sb3_hjsafe/DubinsCar-v0"


pytestmark = pytest.mark.usefixtures("one_thread")


def frozen(name="scratch_cnn", size="tiny", image_size=IMAGE):
    return make_backbone(name, size=size, image_size=image_size).requires_grad_(False).eval()


class Recorder(VecEnvWrapper):
    """Keeps a copy of the raw observations and terminal observations the wrapped VecEnv returns."""

    def __init__(self, venv):
        super().__init__(venv)
        self.steps = []

    def reset(self):
        self.first = self.venv.reset()
        return self.first

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        terminal = {i: info["terminal_observation"].copy() for i, info in enumerate(infos) if "terminal_observation" in info}
        self.steps.append((obs.copy(), terminal))
        return obs, rewards, dones, infos


def raw_venv(n_envs=2, proprio=False, max_steps=None):
    wrapper = (
        {"wrapper_class": gym.wrappers.TimeLimit, "wrapper_kwargs": {"max_episode_steps": max_steps}} if max_steps else {}
    )
    env_kwargs = {"image_size": IMAGE, "proprio": proprio, "terminate_on_failure": False}
    env = make_vec_env(ENV_ID, n_envs=n_envs, seed=0, env_kwargs=env_kwargs, **wrapper)
    return VecTransposeImage(env)


def test_latent_spaces():
    backbone = frozen("dinov2_patch", image_size=28)
    image = spaces.Box(0, 255, (3, IMAGE, IMAGE), np.uint8)
    assert latent_space_of(image, backbone, "float16") == spaces.Box(-np.inf, np.inf, (4, 32), np.float16)
    proprio = spaces.Box(-1, 1, (3,), np.float32)
    latent = latent_space_of(spaces.Dict({"image": image, "proprio": proprio}), backbone, "float32")
    assert latent["image"] == spaces.Box(-np.inf, np.inf, (4, 32), np.float32) and latent["proprio"] == proprio
    with pytest.raises(ValueError, match="dtype must be float16 or float32, got 'int8'"):
        latent_space_of(image, backbone, "int8")


def test_every_step_and_terminal_observation_is_encoded_once():
    backbone, reference = frozen(), frozen()
    reference.load_state_dict(backbone.state_dict())  # encodes the checks, so that the hook counts the wrapper's calls
    calls = []
    backbone.register_forward_hook(lambda module, inputs, output: calls.append(len(inputs[0])))
    recorder = Recorder(raw_venv(max_steps=3))
    env = LatentVecEnv(recorder, backbone)
    first = env.reset()
    np.testing.assert_array_equal(first, encode_images(reference, recorder.first, np.float16))
    n_terminal = 0
    for _ in range(7):
        obs, _, dones, infos = env.step(np.array([1, 2]))
        raw, terminal = recorder.steps[-1]
        np.testing.assert_allclose(obs, encode_images(reference, raw, np.float16), atol=2e-3)
        assert obs.dtype == np.float16 and obs.shape == (2, 1, 16)
        for i, raw_terminal in terminal.items():
            assert dones[i]
            latent = infos[i]["terminal_observation"]
            assert latent.dtype == np.float16 and latent.shape == (1, 16)
            np.testing.assert_allclose(latent, encode_images(reference, raw_terminal[None], np.float16)[0], atol=2e-3)
            n_terminal += 1
    assert n_terminal >= 4  # both envs end at least after steps 3 and 6 (time limit)
    # One backbone call per reset and per step, the terminal observations in the same batch as the step's.
    assert calls == [2] + [2 + len(terminal) for _, terminal in recorder.steps]


def test_dict_observations_keep_their_proprioception():
    backbone = frozen()
    recorder = Recorder(raw_venv(proprio=True))
    env = LatentVecEnv(recorder, backbone, dtype="float32")
    obs = env.reset()
    assert obs["image"].dtype == np.float32 and obs["image"].shape == (2, 1, 16)
    np.testing.assert_array_equal(obs["proprio"], recorder.first["proprio"])
    np.testing.assert_array_equal(obs["image"], encode_images(backbone, recorder.first["image"], np.float32))


def test_wrapper_refuses_bad_arguments():
    venv = raw_venv()
    with pytest.raises(ValueError, match="needs a frozen backbone"):
        LatentVecEnv(venv, make_backbone("scratch_cnn", size="tiny", image_size=IMAGE))
    with pytest.raises(TypeError, match="wraps a VecEnv"):
        LatentVecEnv(gym.make(ENV_ID), frozen())
    with pytest.raises(ValueError, match="'float16' or 'float32'"):
        LatentVecEnv(venv, frozen(), dtype="bfloat16")
    with pytest.raises(TypeError, match="needs uint8 images"):
        latent_space_of(spaces.Box(0, 1, (3, IMAGE, IMAGE), np.float32), frozen(), "float16")
    with pytest.raises(ValueError, match=r"image under 'image', got keys \['rgb'\]"):
        latent_space_of(spaces.Dict({"rgb": spaces.Box(0, 255, (3, 8, 8), np.uint8)}), frozen(), "float16")


def test_latent_encoder_converts_raw_observations_once_and_refuses_anything_else():
    backbone = frozen()
    raw_space = spaces.Box(0, 255, (3, IMAGE, IMAGE), np.uint8)
    encoder = LatentEncoder(backbone, raw_space, "float16")
    assert encoder.latent_space == latent_space_of(raw_space, backbone, "float16") and not encoder.has_proprio
    image = gym.make(ENV_ID, image_size=IMAGE).reset(seed=0)[0]  # channel last, as the env returns it
    single = encoder.encode(image)
    assert single.shape == (1, 16) and single.dtype == np.float16
    batch = encoder.encode(np.stack([image, image]))
    assert batch.shape == (2, 1, 16)
    np.testing.assert_allclose(batch[0], single, atol=2e-3)
    np.testing.assert_array_equal(encoder.encode(image.transpose(2, 0, 1)), single)  # channel first, as SB3 stores it
    np.testing.assert_array_equal(single, encode_images(backbone, image.transpose(2, 0, 1)[None], np.float16)[0])
    with pytest.raises(ValueError, match=r"observation has shape \(2, 1, 16\)"):
        encoder.encode(batch)  # latents are not raw observations: nothing guesses which one it was given
    with pytest.raises(TypeError, match="dtype float32; expected uint8"):
        encoder.encode(image.astype(np.float32))
    with pytest.raises(ValueError, match=r"shape \(40, 40, 3\)"):
        encoder.encode(np.zeros((40, 40, 3), np.uint8))
    with pytest.raises(ValueError, match="resolve 'auto' first"):
        LatentEncoder(backbone, raw_space, "auto")


def test_latent_encoder_passes_proprioception_through_under_its_own_keys():
    backbone = frozen()
    raw_space = spaces.Dict(
        {"rgb": spaces.Box(0, 255, (3, IMAGE, IMAGE), np.uint8), "joints": spaces.Box(-1, 1, (2,), np.float32)}
    )
    encoder, error = LatentEncoder.resolved(backbone, raw_space, "auto", image_key="rgb", proprio_key="joints")
    assert encoder.has_proprio and encoder.latent_dtype == np.float16 and error["relative_error"] <= FP16_TOLERANCE
    joints = np.array([0.5, -0.5], np.float32)
    latent = encoder.encode({"rgb": np.zeros((IMAGE, IMAGE, 3), np.uint8), "joints": joints})
    assert latent["rgb"].shape == (1, 16)
    np.testing.assert_array_equal(encoder.proprio(latent), joints)
    np.testing.assert_array_equal(encoder.images(latent), latent["rgb"])
    with pytest.raises(ValueError, match="lacks key"):
        encoder.encode({"rgb": np.zeros((IMAGE, IMAGE, 3), np.uint8)})


def test_float16_is_chosen_only_where_lossless_enough():
    image_shape = (3, IMAGE, IMAGE)
    backbone = frozen()
    error = float16_error(backbone, image_shape)
    # The backbone ends in a LayerNorm: latents of unit spread, float16 rounds them by at most 2^-11 relative.
    assert 0 < error["max_abs_error"] <= error["max_abs"] * 2**-11
    assert error["relative_error"] < FP16_TOLERANCE
    assert resolve_latent_dtype("auto", backbone, image_shape)[0] == "float16"
    assert resolve_latent_dtype("float32", backbone, image_shape)[0] == "float32"
    with th.no_grad():
        backbone.net.proj[-1].weight.mul_(1e5)  # outputs beyond float16's range (65504)
    assert resolve_latent_dtype("auto", backbone, image_shape)[0] == "float32"
    with pytest.raises(ValueError, match="overflow float16: use latent_dtype='float32'"):
        encode_images(backbone, np.zeros((1, *image_shape), np.uint8) + 128, np.float16)
    with pytest.raises(ValueError, match="latent_dtype must be one of"):
        resolve_latent_dtype("half", backbone, image_shape)
