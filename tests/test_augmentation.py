"""Random-shift augmentation (DrQ) of the images in HJ gradient steps."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env

from sb3_hjsafe import HJDDPG, HJDQN
from sb3_hjsafe.hj.augmentation import image_keys, random_shift

pytestmark = pytest.mark.usefixtures("one_thread")
ENV = {"image_size": 32, "start_box": 3.0, "start_in_failure": True, "terminate_on_failure": False}


def shifted_by_hand(image: np.ndarray, dy: int, dx: int, pad: int) -> np.ndarray:
    """The window at offset (dy, dx) of the edge-padded (C, H, W) image."""
    padded = np.pad(image, ((0, 0), (pad, pad), (pad, pad)), mode="edge")
    return padded[:, dy : dy + image.shape[1], dx : dx + image.shape[2]]


def test_each_image_is_one_window_of_its_edge_padded_self():
    images = th.randint(0, 256, (6, 3, 5, 7), dtype=th.uint8)
    out = random_shift(images, pad=2, generator=th.Generator().manual_seed(0))
    assert out.dtype == th.uint8 and out.shape == images.shape
    offsets = th.randint(0, 5, (2, 6), generator=th.Generator().manual_seed(0))  # what the generator drew
    for b in range(6):
        expected = shifted_by_hand(images[b].numpy(), int(offsets[0, b]), int(offsets[1, b]), pad=2)
        np.testing.assert_array_equal(out[b].numpy(), expected)
    assert random_shift(images, pad=0) is images


def test_a_shift_by_hand():
    image = th.arange(9, dtype=th.float32).reshape(1, 1, 3, 3)  # rows 0 1 2 / 3 4 5 / 6 7 8
    generator = th.Generator().manual_seed(0)
    while True:  # draw until the offsets are (2, 0): the window one row down, one column left
        state = generator.get_state()
        if th.randint(0, 3, (2, 1), generator=generator).flatten().tolist() == [2, 0]:
            break
    generator.set_state(state)
    out = random_shift(image, pad=1, generator=generator)
    np.testing.assert_array_equal(out[0, 0].numpy(), [[3, 3, 4], [6, 6, 7], [6, 6, 7]])


def test_image_keys_of_spaces():
    image = spaces.Box(0, 255, (3, 8, 8), np.uint8)
    assert image_keys(image) == [None]
    assert image_keys(spaces.Dict({"image": image, "proprio": spaces.Box(-1, 1, (3,))})) == ["image"]
    assert image_keys(spaces.Box(-1, 1, (3,))) == []


@pytest.mark.parametrize("cls, env_id", [(HJDQN, "sb3_hjsafe/DubinsCar-v0"), (HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0")])
@pytest.mark.parametrize("proprio", [False, True])
def test_gradient_steps_see_independently_shifted_observations_and_the_buffer_keeps_the_originals(
    cls, env_id, proprio, tmp_path
):
    env = make_vec_env(env_id, n_envs=2, seed=0, env_kwargs={**ENV, "proprio": proprio})
    model = cls(
        "MultiInputPolicy" if proprio else "CnnPolicy",
        env,
        backbone="scratch_cnn",
        backbone_kwargs={"size": "tiny", "image_size": 32},
        finetune=True,
        random_shift=3,
        buffer_size=200,
        learning_starts=32,
        batch_size=16,
        policy_kwargs={"net_arch": [16]},
        seed=0,
    )
    model.learn(64)  # trains through the augmented batches
    data = model.replay_buffer.sample(16)
    shifted = model._augmented(data)
    image = (lambda o: o["image"]) if proprio else (lambda o: o)
    assert image(shifted.observations).dtype == image(data.observations).dtype == th.uint8
    assert not th.equal(image(shifted.observations), image(data.observations))
    assert not th.equal(image(shifted.next_observations), image(data.next_observations))
    # s and s' are shifted independently: the same images as both come out differently
    same = model._augmented(data._replace(next_observations=data.observations))
    assert not th.equal(image(same.observations), image(same.next_observations))
    assert th.equal(shifted.actions, data.actions) and th.equal(shifted.margins, data.margins)
    if proprio:  # only the images move
        assert th.equal(shifted.observations["proprio"], data.observations["proprio"])
    model.save(tmp_path / "model")
    assert cls.load(tmp_path / "model", env=env).random_shift == 3


def test_random_shift_is_refused_where_the_buffer_holds_no_images():
    env = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=1, env_kwargs=ENV)
    with pytest.raises(ValueError, match="random_shift must be an int >= 0 \\(pixels\\), got -1"):
        HJDQN("CnnPolicy", env, random_shift=-1, buffer_size=100)
    frozen = dict(backbone="scratch_cnn", backbone_kwargs={"size": "tiny", "image_size": 32}, buffer_size=100)
    with pytest.raises(ValueError, match="holds latents of a frozen backbone"):
        HJDQN("CnnPolicy", env, random_shift=2, **frozen)
    with pytest.raises(ValueError, match="holds no image"):
        HJDQN("MlpPolicy", "CartPole-v1", margin=lambda obs, info: 1.0, random_shift=2, buffer_size=100)
