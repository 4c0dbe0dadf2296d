"""Encode once: a frozen backbone turns each image observation into tokens when the environment returns it.

With a frozen backbone the latent ``z = backbone(image)`` of an observation never changes, so it is computed
once per environment step, by :class:`LatentVecEnv`, and Stable-Baselines3's machinery (the replay buffer, the
policy, the gradient steps) only ever sees latents: a gradient step never runs the backbone, and the replay
buffer stores tokens ``(T, D)`` instead of images. The encoding itself is
:class:`~sb3_hjsafe.backbones.encoding.LatentEncoder`'s.
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from sb3_hjsafe.backbones.base import Backbone
from sb3_hjsafe.backbones.encoding import LatentEncoder


class LatentVecEnv(VecEnvWrapper):
    """A VecEnv whose image observations are replaced by the tokens of a frozen backbone, computed once per step.

    Each ``step`` encodes the returned observations and the ``infos[i]["terminal_observation"]`` of finished
    episodes in one backbone call; each ``reset`` in one call. Proprioception in Dict observations passes
    through unchanged. The HJ algorithms wrap their environment in it when their backbone is frozen; it also
    works on its own, to collect latents for any SB3 algorithm.

    >>> from stable_baselines3.common.env_util import make_vec_env
    >>> from sb3_hjsafe.backbones import make_backbone
    >>> from stable_baselines3.common.vec_env import VecTransposeImage
    >>> venv = VecTransposeImage(make_vec_env("sb3_hjsafe/DubinsCar-v0", env_kwargs={"image_size": 32}))
    >>> backbone = make_backbone("scratch_cnn", size="tiny", image_size=32).requires_grad_(False)
    >>> env = LatentVecEnv(venv, backbone)
    >>> env.reset().shape, env.observation_space.dtype
    ((1, 1, 16), dtype('float16'))

    :param venv: the environment, with channel-first uint8 images (SB3's ``VecTransposeImage`` gives them).
    :param encoder: a :class:`~sb3_hjsafe.backbones.encoding.LatentEncoder` for ``venv``'s observation space, or a
        frozen registry backbone (no parameter requires a gradient) to build one from.
    :param dtype: dtype of the latents when ``encoder`` is a backbone: ``"float16"`` or ``"float32"``.
    :param image_key: key of the image in Dict observations when ``encoder`` is a backbone.
    """

    def __init__(
        self, venv: VecEnv, encoder: LatentEncoder | Backbone, dtype: str = "float16", image_key: str = "image"
    ) -> None:
        if not isinstance(venv, VecEnv):
            raise TypeError(f"LatentVecEnv wraps a VecEnv, got {type(venv).__name__}: use make_vec_env or DummyVecEnv")
        if isinstance(encoder, Backbone):
            if any(p.requires_grad for p in encoder.parameters()):
                raise ValueError(
                    "LatentVecEnv needs a frozen backbone (backbone.requires_grad_(False)): the latents of a backbone "
                    "being fine-tuned change, so caching them would feed the critic stale features"
                )
            encoder = LatentEncoder(encoder, venv.observation_space, dtype, image_key)
        elif not isinstance(encoder, LatentEncoder):
            raise TypeError(f"encoder must be a LatentEncoder or a frozen Backbone, got {type(encoder).__name__}")
        if encoder.raw_space != venv.observation_space:
            raise ValueError(
                f"the encoder reads observations {encoder.raw_space}, but the env returns {venv.observation_space}"
            )
        self.encoder = encoder
        self.raw_observation_space = venv.observation_space
        super().__init__(venv, observation_space=encoder.latent_space)

    def reset(self) -> VecEnvObs:
        return self.encoder.encode_batch(self.venv.reset())

    def step_wait(self) -> VecEnvStepReturn:
        observations, rewards, dones, infos = self.venv.step_wait()
        encoder = self.encoder
        finished = [i for i, info in enumerate(infos) if dones[i] and info.get("terminal_observation") is not None]
        images = encoder.images(observations)
        if finished:  # the terminal observations join the step's batch: still one backbone call per step
            terminal = np.stack([encoder.images(infos[i]["terminal_observation"]) for i in finished])
            images = np.concatenate([images, terminal])
        latents = encoder.tokens_of_images(images)
        for row, i in enumerate(finished, start=self.num_envs):
            infos[i]["terminal_observation"] = encoder.with_tokens(infos[i]["terminal_observation"], latents[row])
        return encoder.with_tokens(observations, latents[: self.num_envs]), rewards, dones, infos
