"""The CUDA path (marker ``gpu``; skipped where torch sees no CUDA device): training, saving and shielding on a GPU
give what the CPU gives."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_hjsafe import HJDQN, DubinsCarEnv, SafetyFilter

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not th.cuda.is_available(), reason="no CUDA device"),
    pytest.mark.filterwarnings("ignore:backbone=.* with random weights:UserWarning"),
]

ENV = {"image_size": 32, "start_box": 3.0, "start_in_failure": True, "terminate_on_failure": False}
SMALL = {"buffer_size": 300, "learning_starts": 32, "batch_size": 16, "policy_kwargs": {"net_arch": [16]}}


@pytest.mark.parametrize(
    "options",
    [
        {"backbone": "scratch_cnn", "finetune": True, "backbone_kwargs": {"size": "tiny", "image_size": 32}},
        dict(backbone="dinov2_cls", finetune=True, finetune_blocks=1, backbone_kwargs={"size": "tiny", "image_size": 28}),
        {"backbone": "dinov2_cls", "backbone_kwargs": {"size": "tiny", "image_size": 28}},
    ],
    ids=["fine-tuned", "last block", "frozen"],
)
def test_a_critic_trained_on_cuda_loads_on_the_cpu_with_the_same_values(options, tmp_path):
    env = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=2, seed=0, env_kwargs=ENV)
    model = HJDQN("CnnPolicy", env, device="cuda", seed=0, **SMALL, **options)
    model.learn(96)
    assert model._n_updates > 0 and next(model.policy.parameters()).is_cuda
    model.save(tmp_path / "critic")
    on_cpu = HJDQN.load(tmp_path / "critic", device="cpu")
    car = DubinsCarEnv(image_size=32)
    frames = np.stack([car.render_state(0.1 * i, 0.0, 0.3) for i in range(8)]).transpose(0, 3, 1, 2)
    on_gpu = HJDQN.load(tmp_path / "critic", device="cuda")
    assert np.allclose(on_gpu.q_values(frames).cpu().numpy(), on_cpu.q_values(frames).numpy(), atol=1e-4)
    decisions = [SafetyFilter(critic, tau=0.0).decide(frames[0], np.asarray(1))[0] for critic in (on_gpu, on_cpu)]
    assert int(decisions[0]) == int(decisions[1])
