"""Constants and helpers shared by the test modules (``from helpers import ...``; conftest.py holds fixtures only).

pytest puts this folder on ``sys.path`` (``rootdir/tests`` has no ``__init__.py``, and the default ``prepend``
import mode inserts it), so the test modules import this file by its name.
"""

import json

#: Small images keep CNN tests fast; 40 px is the smallest size SB3's NatureCNN accepts with margin.
SMALL_IMAGE = 40
#: A NatureCNN with a 16-d output and one 16-unit hidden layer: the smallest CnnPolicy of the tests.
TINY_CNN = {"features_extractor_kwargs": {"features_dim": 16}, "net_arch": [16]}
#: Overrides of the Dubins entry of zoo_configs/hjdqn.yml that make a training run tiny (its scratch_cnn at the
#: tiny size, on small images, eager: compiling would take longer than the run)
TINY_HJDQN = {
    "compile_backbone": False,
    "buffer_size": 500,
    "learning_starts": 50,
    "batch_size": 16,
    "n_envs": 1,
    "backbone_kwargs": {"size": "tiny"},
    "policy_kwargs": {"net_arch": [16]},
    "env_kwargs": {"image_size": SMALL_IMAGE},
}


def cli_overrides(hyperparameters: dict) -> list[str]:
    """``--hyperparams`` arguments (``KEY=VALUE``, values in YAML syntax) for a dict of hyperparameters."""
    return [f"{key}={json.dumps(value)}" for key, value in hyperparameters.items()]
