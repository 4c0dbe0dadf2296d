"""The latent failure classifier: loss, training, metrics, saving, and its use as the margin of an HJ model.

Tiny random-init backbones and small synthetic datasets (the layout of TrajectoryDataset.frames()): nothing is
downloaded and every training run takes well under a second.
"""

import copy
import json

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from torch import nn

from sb3_hjsafe import HJDQN
from sb3_hjsafe.backbones import make_backbone
from sb3_hjsafe.classifier import (
    ClassifierConfig,
    ClassifierMargin,
    FailureClassifier,
    accuracy_scatter,
    class_accuracies,
    classifier_loss,
    first_batch_correlation,
    gradient_penalty,
    hinge_loss,
    load_classifier_config,
    margin_map,
    pearson_correlation,
    probe_metrics,
    probe_table,
    train_classifier,
    trajectory_correlation,
)
from sb3_hjsafe.data import split_episodes
from sb3_hjsafe.hj.margins import make_margin_source

SIDE = 32
TINY_CNN = {"size": "tiny", "image_size": SIDE}
#: a tiny head and short runs: a few hundred frames, a handful of epochs
FAST = {"backbone": "scratch_cnn", "backbone_kwargs": TINY_CNN, "hidden": [32, 16], "batch_size": 32, "n_epochs": 6}
ENV = {"image_size": SIDE, "start_box": 3.0, "start_in_failure": True, "terminate_on_failure": False}


pytestmark = pytest.mark.usefixtures("one_thread")


class ToyDataset:
    """Frames in TrajectoryDataset.frames() layout: flat grey images whose brightness b sets the label.

    ``failure = b < 0.5`` and ``margin = b - 0.5``; no brightness within 0.1 of the boundary, so the classes are
    linearly separable. ``failure_episodes`` restricts failures to some episodes.
    """

    env_id = "toy"

    def __init__(self, n_episodes=10, length=16, seed=0, failure_episodes=None, margin=True, proprio=0):
        rng = np.random.default_rng(seed)
        n = n_episodes * length
        episode_id = np.repeat(np.arange(n_episodes), length)
        brightness = np.where(rng.random(n) < 0.5, rng.uniform(0.0, 0.4, n), rng.uniform(0.6, 1.0, n))
        if failure_episodes is not None:
            brightness = np.where(np.isin(episode_id, failure_episodes), brightness, rng.uniform(0.6, 1.0, n))
        pixels = np.repeat((brightness * 255).astype(np.uint8), SIDE * SIDE * 3).reshape(n, SIDE, SIDE, 3)
        self._frames = {
            "pixels": pixels,
            "proprio": rng.normal(size=(n, proprio)).astype(np.float32),
            "margin": (brightness - 0.5).astype(np.float32) if margin else np.full(n, np.nan, np.float32),
            "failure": brightness < 0.5,
            "success": np.zeros(n, dtype=bool),
            "episode_id": episode_id,
            "t": np.tile(np.arange(length), n_episodes),
        }

    def frames(self, episodes=None):
        return dict(self._frames)


def tiny_classifier(side=SIDE, seed=0, **kwargs):
    th.manual_seed(seed)
    return FailureClassifier(make_backbone("scratch_cnn", **TINY_CNN), (3, side, side), backbone_kwargs=TINY_CNN, **kwargs)


@pytest.fixture(scope="module")
def frozen_run(tmp_path_factory):
    return train_classifier(ToyDataset(), FAST, tmp_path_factory.mktemp("frozen"), progress_bar=False)


# ---------------------------------------------------------------------------------------------- losses
def test_hinge_loss_on_hand_made_values():
    # a pair separated by more than the margin: no loss
    assert hinge_loss(th.tensor([0.75, 2.0]), th.tensor([-0.75, -3.0])).item() == 0.0
    # relu(0.75 - 0.25) + relu(0.75 + 0.25); and each class is averaged on its own
    assert hinge_loss(th.tensor([0.25]), th.tensor([0.25])).item() == pytest.approx(1.5)
    assert hinge_loss(th.tensor([0.25, 2.0]), th.tensor([-1.0]), alpha=1.0).item() == pytest.approx(0.375)
    with pytest.raises(ValueError, match="h_failure is empty"):
        hinge_loss(th.tensor([1.0]), th.zeros(0))


def test_gradient_penalty_is_zero_at_the_target_norm():
    head = nn.Linear(4, 1)
    with th.no_grad():
        head.weight.copy_(th.tensor([[1.0, -2.0, 0.5, 2.0]]))
        head.weight.mul_(2.1 / head.weight.norm())
    z_safe, z_failure = th.randn(8, 4), th.randn(8, 4)
    assert gradient_penalty(head, z_safe, z_failure, lam=2.1).item() == pytest.approx(0.0, abs=1e-10)
    with th.no_grad():
        head.weight.mul_(1 / 2.1)  # norm 1: (1 - 2.1)^2 everywhere
    penalty = gradient_penalty(head, z_safe, z_failure, lam=2.1)
    assert penalty.item() == pytest.approx(1.21, rel=1e-5)
    penalty.backward()  # differentiable in the head's parameters
    assert head.weight.grad is not None and head.weight.grad.abs().sum() > 0


def test_penalty_is_taken_between_the_classes():
    # h(z) = z^2 / 2 has gradient z: with the classes at 0 and 2 the interpolations have |grad| = 2t, t ~ U(0, 1)
    class Square(nn.Module):
        def forward(self, z):
            return (z**2).sum(dim=1) / 2

    z_safe, z_failure = th.zeros(20_000, 1), th.full((20_000, 1), 2.0)
    generator = th.Generator().manual_seed(0)
    # E[(2t - lam)^2] for lam = 0: E[4 t^2] = 4/3
    assert gradient_penalty(Square(), z_safe, z_failure, lam=0.0, generator=generator).item() == pytest.approx(4 / 3, rel=0.02)


def test_total_loss_is_hinge_plus_weighted_penalty():
    head = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 1))
    z_safe, z_failure = th.randn(6, 3), th.randn(6, 3) + 1
    total, hinge, penalty = classifier_loss(head, z_safe, z_failure, beta=0.1, generator=th.Generator().manual_seed(1))
    assert hinge.item() == pytest.approx(hinge_loss(head(z_safe).squeeze(1), head(z_failure).squeeze(1)).item())
    assert total.item() == pytest.approx(hinge.item() + 0.1 * penalty.item())


# ---------------------------------------------------------------------------------------------- metrics
def test_pearson_and_accuracies_on_hand_computed_arrays():
    # deviations (-1.5, -0.5, 0.5, 1.5) and (-3, -1, 0, 4): r = 11 / sqrt(5 * 26)
    assert pearson_correlation([1, 2, 3, 4], [2, 4, 5, 9]) == pytest.approx(11 / np.sqrt(130))
    assert pearson_correlation([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    h = [-1.0, 0.0, 0.5, 2.0, -0.2]
    failure = np.array([True, True, True, False, False])
    assert class_accuracies(h, failure) == pytest.approx((2 / 3, 1 / 2))  # h = 0 counts as failure
    metrics = probe_metrics(h, failure)  # no margin: correlation with the labels (1 = non-failure)
    assert metrics["correlation_target"] == "labels"
    assert metrics["correlation"] == pytest.approx(pearson_correlation(h, [0, 0, 0, 1, 1]))
    assert probe_metrics(h, failure, np.full(5, np.nan))["correlation_target"] == "labels"
    with_margin = probe_metrics(h, failure, [-2, -1, 0.1, 3, 1])
    assert with_margin["correlation_target"] == "margin" and (with_margin["n_failure"], with_margin["n_non_failure"]) == (3, 2)
    assert np.isnan(class_accuracies([1.0], np.array([False]))[0])


def test_trajectory_correlation_averages_the_episodes_that_reach_a_failure():
    # episode 0: h = 2 m exactly (r = 1); episode 1: r = 11 / sqrt(130) (the hand-computed pair above, shifted
    # so that its last frames fail); episode 2 never fails and h falls as m rises there (r = -1): not counted;
    # episode 3 fails but its h is constant: skipped
    h = [2.0, 0.0, -2.0, 1.0, 2.0, 3.0, 4.0, 3.0, 2.0, 1.0, -1.0, -1.0]
    margin = [1.0, 0.0, -1.0, -2.0, 0.0, 1.0, 5.0, 1.0, 2.0, 3.0, -0.5, 0.5]
    episodes = [0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 3, 3]
    failure = np.array(margin) < 0
    value, n = trajectory_correlation(h, margin, episodes, failure)
    assert n == 2 and value == pytest.approx((1.0 + 11 / np.sqrt(130)) / 2)
    metrics = probe_metrics(h, failure, margin, episodes)
    assert (metrics["trajectory_correlation"], metrics["n_failure_trajectories"]) == (pytest.approx(value), 2)
    assert "trajectory_correlation" not in probe_metrics(h, failure, margin)
    none_fail = trajectory_correlation([1.0, 2.0], [1.0, 2.0], [0, 0], [False, False])
    assert np.isnan(none_fail[0]) and none_fail[1] == 0
    with pytest.raises(ValueError, match="one value per frame, got 2, 2, 3 and 2"):
        trajectory_correlation([1.0, 2.0], [1.0, 2.0], [0, 0, 1], [False, True])


def test_first_batch_correlation_is_taken_on_the_first_batch_with_a_failure():
    # batches of 3: [0, 1, 2] has no failure; [3, 4, 5] holds one, and there h = -m (r = -1); the last batch,
    # where h = m, is never looked at
    h = [1.0, 2.0, 3.0, 2.0, 1.0, 0.0, 1.0, 2.0]
    margin = [0.5, 0.6, 0.7, -1.0, 0.0, 1.0, -0.5, 0.5]
    failure = np.array(margin) < 0
    assert first_batch_correlation(h, margin, failure, 3) == pytest.approx(-1.0)
    # batches of 4: [0..3] holds the failure at frame 3: hand-computed r of (1, 2, 3, 2) and (0.5, 0.6, 0.7, -1)
    dh, dm = np.array([-1.0, 0.0, 1.0, 0.0]), np.array([0.3, 0.4, 0.5, -1.2])
    assert first_batch_correlation(h, margin, failure, 4) == pytest.approx(dh @ dm / np.sqrt((dh @ dh) * (dm @ dm)))
    assert np.isnan(first_batch_correlation([1.0, 2.0], [1.0, 2.0], [False, False], 2))
    assert np.isnan(first_batch_correlation([1.0, 1.0], [-1.0, 2.0], [True, False], 2))  # constant h in that batch
    metrics = probe_metrics(h, failure, margin, [0, 0, 0, 1, 1, 1, 2, 2])
    assert set(metrics["first_batch_correlation"]) == {32, 64, 128, 256}  # one batch of all 8 frames at each
    assert metrics["first_batch_correlation"][32] == pytest.approx(pearson_correlation(h, margin))
    for bad in (1, 2.0, True):
        with pytest.raises(ValueError, match="batch_size must be an int >= 2"):
            first_batch_correlation(h, margin, failure, bad)
    with pytest.raises(ValueError, match="one value per frame, got 8, 8 and 2"):
        first_batch_correlation(h, margin, [True, False], 4)


def test_metrics_reject_bad_input():
    with pytest.raises(ValueError, match="h is constant"):
        pearson_correlation([1, 1, 1], [1, 2, 3])
    with pytest.raises(ValueError, match="h has 2 values but target has 3"):
        pearson_correlation([1, 2], [1, 2, 3])
    with pytest.raises(ValueError, match="target contains NaN"):
        pearson_correlation([1, 2, 3], [1, np.nan, 3])
    with pytest.raises(TypeError, match="failure labels must be bool"):
        class_accuracies([1.0, -1.0], [0, 1])


def test_probe_table_is_the_papers_layout():
    results = [
        {"backbone": "dinov2_cls", "finetune": True, "correlation": 0.908, "env": "Dubins"},
        {"backbone": "dinov2_cls", "finetune": False, "correlation": 0.976, "env": "Dubins"},
        {"backbone": "r3m", "finetune": True, "correlation": 0.942, "env": "Dubins"},
        {"backbone": "r3m", "finetune": False, "correlation": 0.963, "env": "Dubins"},
        {"backbone": "scratch_vit", "finetune": True, "correlation": 0.922, "env": "Dubins"},
    ]
    assert probe_table(results) == "\n".join(
        [
            "| backbone | Dubins FT | Dubins No FT |",
            "|---|---:|---:|",
            "| dinov2_cls | 0.908 | **0.976** |",
            "| r3m | **0.942** | 0.963 |",
            "| scratch_vit | 0.922 | - |",
        ]
    )
    with pytest.raises(ValueError, match="lacks \\['correlation'\\]"):
        probe_table([{"backbone": "r3m", "finetune": True}])
    with pytest.raises(ValueError, match="two results for backbone 'r3m'"):
        probe_table(results[2:4] + results[2:3])


def test_accuracy_scatter_is_written_atomically(tmp_path):
    results = [
        {"backbone": "r3m", "finetune": True, "failure_accuracy": 0.9, "non_failure_accuracy": 0.95},
        {"backbone": "r3m", "finetune": False, "failure_accuracy": 0.7, "non_failure_accuracy": 0.99},
    ]
    path = accuracy_scatter(results, tmp_path / "accuracy.png", title="Dubins")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["accuracy.png"]  # no temporary file left behind
    with pytest.raises(ValueError, match=r"must end in \.png, \.pdf or \.svg"):
        accuracy_scatter(results, tmp_path / "accuracy.jpg")


# ---------------------------------------------------------------------------------------------- training
@pytest.mark.parametrize("finetune", [False, True])
def test_classifier_learns_a_linearly_separable_toy_set(finetune, tmp_path):
    config = {**FAST, "finetune": finetune, "backbone_lr": 1e-3}
    run = train_classifier(ToyDataset(), config, tmp_path, progress_bar=False)
    metrics = run.metrics
    assert metrics["failure_accuracy"] == 1.0 and metrics["non_failure_accuracy"] == 1.0
    assert metrics["correlation_target"] == "margin" and metrics["correlation"] > 0.9
    assert metrics["finetune"] is finetune and metrics["backbone"] == "scratch_cnn"
    assert json.loads((tmp_path / "metrics.json").read_text())["correlation"] == pytest.approx(metrics["correlation"])
    if finetune:  # the backbone was trained; a frozen one is left exactly as built
        assert run.classifier.backbone_spec["sha256"] != tiny_classifier().backbone_spec["sha256"]
    else:
        assert run.classifier.backbone_spec["sha256"] == tiny_classifier().backbone_spec["sha256"]


def test_fine_tuned_backbone_has_its_own_learning_rate(tmp_path):
    run = train_classifier(ToyDataset(), {**FAST, "finetune": True, "n_epochs": 1}, tmp_path, progress_bar=False)
    from safetensors import safe_open

    with safe_open(str(tmp_path / "checkpoint.safetensors"), framework="pt") as handle:
        groups = json.loads(handle.metadata()["optimizer"])["param_groups"]
    assert {group["name"]: group["lr"] for group in groups} == {"heads": 1e-3, "backbone": 1e-5}
    assert run.classifier.finetune


def test_the_split_never_mixes_episodes(frozen_run, tmp_path):
    split = json.loads((frozen_run.path.parent / "split.json").read_text())
    train, val = set(split["train_episodes"]), set(split["val_episodes"])
    assert not train & val and train | val == set(range(10)) and len(val) == 2
    assert (split["train_episodes"], split["val_episodes"]) == split_episodes(range(10), 0.2, 0)
    # the metrics are those of the validation episodes' frames, all of them
    metrics = frozen_run.metrics
    assert metrics["n_failure"] + metrics["n_non_failure"] == 16 * len(val)
    assert 0 <= metrics["n_failure_trajectories"] <= len(val) and "val_trajectory_correlation" in frozen_run.history[-1]


def test_early_stopping_keeps_the_best_epoch(tmp_path):
    run = train_classifier(
        ToyDataset(), {**FAST, "n_epochs": 40, "patience": 2, "learning_rate": 0.05}, tmp_path, progress_bar=False
    )
    losses = [entry["val_loss"] for entry in run.history]
    best = int(np.argmin(losses))
    assert run.metrics["early_stopped"] and len(losses) == best + 1 + 2 < 40
    assert run.metrics["best_epoch"] == best + 1 and run.metrics["val_loss"] == pytest.approx(losses[best])
    from sb3_hjsafe.classifier.losses import hinge_loss as hinge

    frames = ToyDataset().frames()
    rows = np.isin(frames["episode_id"], json.loads((tmp_path / "split.json").read_text())["val_episodes"])
    h = th.as_tensor(run.classifier.predict_margin(frames["pixels"][rows]))
    failure = th.as_tensor(frames["failure"][rows])
    assert hinge(h[~failure], h[failure]).item() == pytest.approx(losses[best], rel=1e-3)  # the saved one is the best


def test_resumed_run_matches_an_uninterrupted_one(tmp_path):
    for kind, overrides in (("frozen", {}), ("finetune", {"finetune": True})):
        full = train_classifier(
            ToyDataset(), {**FAST, **overrides, "n_epochs": 4}, tmp_path / kind / "full", progress_bar=False
        )
        train_classifier(ToyDataset(), {**FAST, **overrides, "n_epochs": 2}, tmp_path / kind / "part", progress_bar=False)
        resumed = train_classifier(
            ToyDataset(), {**FAST, **overrides, "n_epochs": 4}, tmp_path / kind / "part", progress_bar=False
        )
        assert resumed.resumed_from_epoch == 2 and len(resumed.history) == 4
        assert [e["train_loss"] for e in resumed.history] == pytest.approx([e["train_loss"] for e in full.history], rel=1e-5)
        for key, value in full.classifier.state_dict().items():
            th.testing.assert_close(resumed.classifier.state_dict()[key], value, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match=r"another config \(learning_rate: 0.001 -> 0.01\)"):
        train_classifier(ToyDataset(), {**FAST, "learning_rate": 0.01}, tmp_path / "frozen" / "part", progress_bar=False)


def test_tensorboard_scalars_are_written(frozen_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(frozen_run.path.parent / "tb")).Reload()
    tags = set(events.Tags()["scalars"])
    assert {"train/loss", "train/hinge", "train/penalty", "val/loss", "val/correlation", "val/failure_accuracy"} <= tags
    assert len(events.Scalars("val/loss")) == len(frozen_run.history)


def test_proprioception_is_optional(tmp_path):
    dataset = ToyDataset(proprio=3)
    auto = train_classifier(dataset, FAST, tmp_path / "auto", progress_bar=False)
    assert auto.classifier.options["proprio_size"] == 3
    images_only = train_classifier(dataset, {**FAST, "use_proprio": False}, tmp_path / "off", progress_bar=False)
    assert images_only.classifier.options["proprio_size"] is None
    # the two are told apart in metrics and tables ("auto" resolved)
    assert auto.metrics["use_proprio"] is True and images_only.metrics["use_proprio"] is False
    from sb3_hjsafe.classifier.metrics import backbone_label

    assert backbone_label(auto.metrics).endswith(" + proprio") and not backbone_label(images_only.metrics).endswith("proprio")
    frames = dataset.frames()
    h = auto.classifier.predict_margin({"image": frames["pixels"][:5], "proprio": frames["proprio"][:5]})
    assert h.shape == (5,)
    with pytest.raises(ValueError, match="reads images and proprioception"):
        auto.classifier.predict_margin(frames["pixels"][:5])
    with pytest.raises(ValueError, match="no proprioception"):
        train_classifier(ToyDataset(), {**FAST, "use_proprio": True}, tmp_path / "none", progress_bar=False)


def test_without_a_margin_the_correlation_is_taken_with_the_labels(tmp_path):
    run = train_classifier(ToyDataset(margin=False), FAST, tmp_path, progress_bar=False)
    assert run.metrics["correlation_target"] == "labels" and run.metrics["correlation"] > 0.8


# ---------------------------------------------------------------------------------------------- saving
def test_save_load_round_trip_gives_identical_outputs(frozen_run, tmp_path):
    frames = ToyDataset(seed=1).frames()
    original = frozen_run.classifier
    path = original.save(tmp_path / "copy.safetensors", {"note": "round trip"})
    loaded = FailureClassifier.load(path)
    np.testing.assert_array_equal(loaded.predict_margin(frames["pixels"]), original.predict_margin(frames["pixels"]))
    channel_first = frames["pixels"][:3].transpose(0, 3, 1, 2)
    np.testing.assert_array_equal(loaded.predict_margin(channel_first), original.predict_margin(frames["pixels"][:3]))
    assert loaded.backbone_spec == original.backbone_spec and loaded.config == {"note": "round trip"}
    from safetensors import safe_open

    with safe_open(str(frozen_run.path), framework="pt") as handle:
        metadata = handle.metadata()
    assert json.loads(metadata["config"])["hidden"] == [32, 16]  # the training config is recorded
    assert json.loads(metadata["backbone_spec"])["name"] == "scratch_cnn" and "torch" in json.loads(metadata["versions"])


def test_fine_tuned_classifier_round_trip(tmp_path):
    run = train_classifier(ToyDataset(), {**FAST, "finetune": True, "n_epochs": 2}, tmp_path, progress_bar=False)
    loaded = FailureClassifier.load(run.path)
    frames = ToyDataset(seed=2).frames()
    np.testing.assert_array_equal(loaded.predict_margin(frames["pixels"]), run.classifier.predict_margin(frames["pixels"]))
    assert loaded.finetune and loaded.backbone_spec["sha256"] == run.classifier.backbone_spec["sha256"]


def test_corrupt_or_modified_files_are_refused(frozen_run, tmp_path):
    data = frozen_run.path.read_bytes()
    (tmp_path / "short.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        FailureClassifier.load(tmp_path / "short.safetensors")
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    with safe_open(str(frozen_run.path), framework="pt") as handle:
        metadata = handle.metadata()
    state = load_file(frozen_run.path)
    key = next(k for k in state if k.startswith("backbone.") and state[k].is_floating_point())
    state[key] = state[key] + 1
    save_file(state, tmp_path / "modified.safetensors", metadata=metadata)
    with pytest.raises(ValueError, match="do not match the checksum"):
        FailureClassifier.load(tmp_path / "modified.safetensors")
    save_file({"x": th.zeros(1)}, tmp_path / "other.safetensors", metadata={"format": "something else"})
    with pytest.raises(ValueError, match="is not a failure classifier"):
        FailureClassifier.load(tmp_path / "other.safetensors")


# ---------------------------------------------------------------------------------------------- bad input
def test_a_dataset_with_one_class_is_refused(tmp_path):
    dataset = ToyDataset(failure_episodes=[])
    with pytest.raises(ValueError, match=r"holds only non-failure states \(160 frames\)"):
        train_classifier(dataset, FAST, tmp_path, progress_bar=False)


def test_a_split_without_failures_on_one_side_is_refused(tmp_path):
    train_ids, _ = split_episodes(range(10), 0.2, 0)
    dataset = ToyDataset(failure_episodes=[train_ids[0]])  # every failure frame in one training episode
    with pytest.raises(ValueError, match=r"validation episodes .* hold no failure states.*change seed or val_fraction"):
        train_classifier(dataset, FAST, tmp_path, progress_bar=False)


@pytest.mark.parametrize("finetune", [False, True])
def test_nan_latents_are_a_clear_error(finetune, tmp_path):
    backbone = make_backbone("scratch_cnn", **TINY_CNN)
    with th.no_grad():
        next(backbone.parameters()).fill_(float("nan"))
    with pytest.raises(ValueError, match="non-finite latents"):
        train_classifier(ToyDataset(), {**FAST, "finetune": finetune}, tmp_path, backbone=backbone, progress_bar=False)


def test_bad_config_is_a_clear_error(tmp_path):
    with pytest.raises(
        ValueError, match=r"unknown classifier option\(s\) \['learning_rte'\]\. Did you mean 'learning_rate'\?"
    ):
        ClassifierConfig.from_mapping({"learning_rte": 1e-3})
    with pytest.raises(ValueError, match="val_fraction must be a number in \\(0, 1\\)"):
        ClassifierConfig(val_fraction=1.0)
    with pytest.raises(TypeError, match="learning_rate must be a finite number"):
        ClassifierConfig(learning_rate="fast")
    with pytest.raises(ValueError, match="use_proprio must be true, false or 'auto'"):
        ClassifierConfig(use_proprio="yes")
    with pytest.raises(ValueError, match="by_backbone must map backbone names"):
        train_classifier(ToyDataset(), {**FAST, "by_backbone": ["r3m"]}, tmp_path, progress_bar=False)


def test_the_shipped_config_picks_per_backbone_options():
    dubins = load_classifier_config(None, "sb3_hjsafe/DubinsCar-v0")
    assert dubins.backbone == "dinov2_cls" and dubins.use_proprio is False and dubins.hidden == [512, 256]
    assert (dubins.alpha, dubins.gp_lambda, dubins.gp_weight) == (0.75, 2.1, 0.1)
    scratch = load_classifier_config(None, "sb3_hjsafe/DubinsCar-v0", backbone="scratch_vit")
    assert scratch.finetune and scratch.backbone_lr == scratch.learning_rate and scratch.backbone_kwargs == {}
    assert load_classifier_config(None, "another/Env-v0").use_proprio == "auto"


def test_cli_trains_on_a_collected_dataset(tmp_path, capsys):
    from sb3_hjsafe.cli import main
    from sb3_hjsafe.data import TrajectoryDataset, collect_dataset

    dataset = collect_dataset(
        tmp_path / "data", "sb3_hjsafe/DubinsCar-v0", 6, max_episode_steps=20, env_kwargs=ENV, chunk_size=6, progress_bar=False
    )
    # a seed whose split has failure frames on both sides (few Dubins episodes reach a hazard)
    frames = TrajectoryDataset.open(dataset).frames()
    failing = set(frames["episode_id"][frames["failure"]].tolist())
    seed = next(s for s in range(50) if all(failing & set(side) for side in split_episodes(range(6), 0.34, s)))
    config = tmp_path / "classifier.yml"
    config.write_text(f"default:\n  hidden: [16]\n  batch_size: 16\n  n_epochs: 2\n  val_fraction: 0.34\n  seed: {seed}\n")
    argv = ["train-classifier", "--dataset", str(dataset), "--config", str(config), "--output", str(tmp_path / "run")]
    assert main([*argv, "--backbone", "scratch_cnn", "--hyperparams", "backbone_kwargs={size: tiny, image_size: 32}"]) == 0
    out = capsys.readouterr().out
    assert "saved" in out and '"correlation"' in out
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["env"] == "sb3_hjsafe/DubinsCar-v0" and metrics["correlation_target"] == "margin"
    assert FailureClassifier.load(tmp_path / "run" / "classifier.safetensors").options["proprio_size"] == 3
    # on Dubins the run also maps h over the whole arena
    grid = json.loads((tmp_path / "run" / "margin_map.json").read_text())
    assert -1 <= grid["grid_correlation"] <= 1 and 0 <= grid["failure_set"]["iou"] <= 1
    assert (tmp_path / "run" / "margin_map.png").stat().st_size > 10_000 and "h over the arena: correlation" in out
    # the paper's table and figure of the runs
    assert main(["probe-report", str(tmp_path / "run"), "--output", str(tmp_path / "report")]) == 0
    table = (tmp_path / "report" / "probe_table.md").read_text()
    assert "| scratch_cnn tiny 32 px + proprio |" in table and "DubinsCar-v0 FT" in table
    assert f"{metrics['correlation']:.3f}" in table
    assert (tmp_path / "report" / "accuracy.png").stat().st_size > 10_000
    capsys.readouterr()
    assert main(["probe-report", str(tmp_path / "run"), str(tmp_path / "data"), "--output", str(tmp_path / "r2")]) == 2
    assert f"no metrics.json in {tmp_path / 'data'}: pass the output folders" in capsys.readouterr().err
    assert not (tmp_path / "r2").exists()
    assert main([*argv, "--hyperparams", "learning_rte=0.1"]) == 2
    assert "Did you mean 'learning_rate'" in capsys.readouterr().err


class BodyReader:
    """A stand-in classifier that finds the car's body in the image and returns twice its true margin."""

    def __init__(self, env):
        self.env = env
        xs, ys = env._pixel_centres()
        self.x, self.y = np.meshgrid(xs, ys)  # image layout: rows are y (top is +arena), columns are x

    def predict_margin(self, images):
        body = np.abs(images.astype(np.float64) - [30, 60, 200]).max(axis=-1) < 30
        x = (body * self.x).sum(axis=(1, 2)) / body.sum(axis=(1, 2))
        y = (body * self.y).sum(axis=(1, 2)) / body.sum(axis=(1, 2))
        return 2 * self.env.margin(x, y)


def test_margin_map_of_a_classifier_that_reads_the_true_margin(tmp_path):
    from sb3_hjsafe.envs import DubinsCarEnv

    env = DubinsCarEnv(image_size=64)
    result = margin_map(BodyReader(env), env, tmp_path / "map.png", n_points=21)
    # the grid is indexed as the margin is: h = 2 m up to where the body's pixels put the car
    assert result["grid_correlation"] > 0.99 and result["failure_set"]["iou"] > 0.9
    assert (tmp_path / "map.png").stat().st_size > 10_000 and result["n_points"] == 21
    # a classifier that has h of the wrong sign gets the opposite
    flipped = BodyReader(env)
    flipped.predict_margin = lambda images: -BodyReader.predict_margin(flipped, images)
    assert margin_map(flipped, env, tmp_path / "flipped.png", n_points=11)["grid_correlation"] < -0.99


def test_margin_map_rejects_bad_input(tmp_path):
    import gymnasium as gym

    from sb3_hjsafe.envs import DubinsCarEnv

    env = DubinsCarEnv(image_size=64)
    with pytest.raises(TypeError, match="env must be a DubinsCarEnv, got CartPoleEnv"):
        margin_map(BodyReader(env), gym.make("CartPole-v1"), tmp_path / "map.png")
    with pytest.raises(ValueError, match="n_points must be an int >= 2, got 1"):
        margin_map(BodyReader(env), env, tmp_path / "map.png", n_points=1)
    with pytest.raises(ValueError, match=r"must end in \.png, \.pdf or \.svg"):
        margin_map(BodyReader(env), env, tmp_path / "map.jpg", n_points=3)
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------------------------------------- margin source
def make_hj(classifier_or_margin, backbone=None, backbone_kwargs=None, image_size=SIDE, **kwargs):
    env = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=2, seed=0, env_kwargs={**ENV, "image_size": image_size})
    policy_kwargs = (
        {"net_arch": [16]} if backbone is not None else {"features_extractor_kwargs": {"features_dim": 16}, "net_arch": [16]}
    )
    return HJDQN(
        "CnnPolicy",
        env,
        margin=classifier_or_margin,
        backbone=backbone,
        backbone_kwargs=backbone_kwargs,
        policy_kwargs=policy_kwargs,
        seed=0,
        device="cpu",
        **{"buffer_size": 200, "learning_starts": 1000, **kwargs},
    )


def test_hjdqn_on_the_classifiers_frozen_backbone_stores_its_margins(tmp_path):
    classifier = tiny_classifier()
    model = make_hj(classifier, backbone=classifier.backbone)
    calls = []
    classifier.backbone.register_forward_hook(lambda module, inputs, output: calls.append(len(inputs[0])))
    assert isinstance(model.margin_source, ClassifierMargin) and model.margin_source.latents_only
    model.learn(40)
    buffer, n = model.replay_buffer, model.replay_buffer.pos
    latents = buffer.observations[:n].reshape(-1, *buffer.observations.shape[2:])
    h = classifier.head.predict_margin(latents).reshape(n, 2)
    np.testing.assert_allclose(buffer.margins[:n], h, rtol=1e-5, atol=1e-6)  # h(z) of the latents the HJ model stored
    sample = buffer.sample(32)  # next latents are not stored apart from the latents (compact_buffers)
    next_h = classifier.head.predict_margin(sample.next_observations.numpy())
    np.testing.assert_allclose(sample.next_margins.numpy().ravel(), next_h, rtol=1e-5, atol=1e-6)
    assert len(calls) == model.num_timesteps // 2 + 1  # one backbone call per step: the margin reuses the latents
    # the same margins as the classifier on the raw images, up to the float16 rounding of cached latents
    obs = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=1, seed=3, env_kwargs=ENV).reset()
    latent = model.encode_observation(obs)
    assert model.margin_source.step_margins(latent, np.zeros(1), [{}])[0] == pytest.approx(
        classifier.predict_margin(obs)[0], abs=1e-3
    )


def test_hjdqn_with_its_own_extractor_gets_h_of_the_raw_images():
    classifier = tiny_classifier(side=40)  # SB3's NatureCNN needs 40 px or more
    model = make_hj(classifier, image_size=40)
    assert not model.margin_source.latents_only
    model.learn(30)
    buffer, n = model.replay_buffer, model.replay_buffer.pos
    images = buffer.observations[:n].reshape(-1, 3, 40, 40)  # uint8, channel-first, as SB3 stores them
    np.testing.assert_allclose(buffer.margins[:n], classifier.predict_margin(images).reshape(n, 2), rtol=1e-6, atol=1e-6)


def test_hj_model_with_a_classifier_margin_saves_and_loads(tmp_path):
    classifier = tiny_classifier()
    model = make_hj(classifier, backbone=classifier.backbone)
    model.save(tmp_path / "model")
    loaded = HJDQN.load(tmp_path / "model", env=make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=2, env_kwargs=ENV))
    source = loaded.margin_source
    assert isinstance(source, ClassifierMargin) and source.latents_only and source.classifier is None  # only the head
    latents = model.encode_observation(make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=2, seed=5, env_kwargs=ENV).reset())
    np.testing.assert_array_equal(source.step_margins(latents, np.zeros(2), [{}, {}]), classifier.head.predict_margin(latents))
    loaded.learn(10)  # it goes on training with the classifier's margins


def test_a_classifier_of_another_backbone_is_refused():
    classifier = tiny_classifier(seed=0)
    with pytest.raises(
        ValueError, match=r"trained on a frozen scratch_cnn .* but this HJ model has a frozen scratch_cnn .*sha256"
    ):
        make_hj(classifier, backbone="scratch_cnn", backbone_kwargs=TINY_CNN)  # same architecture, other weights
    with pytest.raises(
        ValueError,
        match=r"trained on a frozen scratch_cnn .* HJ model has a frozen dinov2_cls .*name: 'scratch_cnn' vs 'dinov2_cls'",
    ):
        make_hj(classifier, backbone="dinov2_cls", backbone_kwargs={"size": "tiny", "image_size": 28})
    with pytest.raises(
        ValueError, match=r"trained on images of shape \(3, 32, 32\), but this model's observations have \(3, 40, 40\)"
    ):
        make_hj(classifier, image_size=40)


def test_a_fine_tuned_classifier_needs_raw_images():
    classifier = tiny_classifier(finetune=True)
    with pytest.raises(ValueError, match="A classifier with a fine-tuned backbone reads raw images"):
        make_hj(classifier, backbone=make_backbone("scratch_cnn", **TINY_CNN))
    model = make_hj(classifier, backbone="scratch_cnn", backbone_kwargs=TINY_CNN, finetune=True)  # raw images: accepted
    assert not model.margin_source.latents_only
    with pytest.raises(ValueError, match="would fine-tune the classifier's own backbone"):
        make_hj(classifier, backbone=classifier.backbone, finetune=True)


def trainable_copy(backbone):
    """A copy of a classifier's (frozen) backbone for an HJ model to fine-tune."""
    return copy.deepcopy(backbone).requires_grad_(True)


@pytest.mark.filterwarnings("ignore:backbone=.* with random weights:UserWarning")
def test_a_partially_fine_tuned_hjdqn_gets_h_of_its_trunk_outputs(tmp_path):
    classifier = tiny_classifier()
    model = make_hj(
        classifier, backbone=trainable_copy(classifier.backbone), finetune=True, finetune_blocks=1, learning_starts=20
    )
    source = model.margin_source
    assert isinstance(source, ClassifierMargin) and source.trunk_blocks == 1 and not source.latents_only
    model.learn(60)  # 40 gradient steps train the HJ model's last block; the classifier's own stays as it was
    assert not th.equal(model.backbone.blocks()[-1][0].weight, classifier.backbone.blocks()[-1][0].weight)
    obs = make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=2, seed=3, env_kwargs=ENV).reset()
    trunk = model.encode_observation(obs)  # what the replay buffer stores: the frozen trunk's outputs
    assert trunk.shape[1:] == model.backbone.trunk_output_shape(1)
    expected = classifier.predict_margin(obs)
    np.testing.assert_allclose(source.step_margins(trunk, np.zeros(2), [{}, {}]), expected, rtol=1e-4, atol=1e-4)
    buffer, n = model.replay_buffer, model.replay_buffer.pos
    stored = buffer.observations[:n].reshape(-1, *buffer.observations.shape[2:])
    np.testing.assert_allclose(
        buffer.margins[:n].ravel(), source.step_margins(stored, np.zeros(len(stored)), [{}] * len(stored)), atol=1e-5
    )
    model.save(tmp_path / "model")
    loaded = HJDQN.load(tmp_path / "model", env=make_vec_env("sb3_hjsafe/DubinsCar-v0", n_envs=2, env_kwargs=ENV))
    assert loaded.margin_source.trunk_blocks == 1
    np.testing.assert_allclose(loaded.margin_source.step_margins(trunk, np.zeros(2), [{}, {}]), expected, rtol=1e-4, atol=1e-4)
    loaded.learn(10)


@pytest.mark.filterwarnings("ignore:backbone=.* with random weights:UserWarning")
def test_a_classifier_whose_trunk_differs_is_refused_by_a_partially_fine_tuned_model():
    partial = {"finetune": True, "finetune_blocks": 1}
    with pytest.raises(ValueError, match=r"compute different trunk outputs \(largest difference"):
        make_hj(tiny_classifier(seed=0), backbone=trainable_copy(tiny_classifier(seed=1).backbone), **partial)
    whole = tiny_classifier(finetune=True)
    with pytest.raises(ValueError, match="fine-tuned its whole backbone, but this HJ model hands it the outputs"):
        make_hj(whole, backbone=trainable_copy(whole.backbone), **partial)
    top = tiny_classifier(finetune=True, finetune_blocks=1)  # its trunk is the frozen one: accepted
    assert make_hj(top, backbone=trainable_copy(top.backbone), **partial).margin_source.trunk_blocks == 1


def test_only_a_failure_classifier_module_is_a_margin():
    assert isinstance(make_margin_source(tiny_classifier()), ClassifierMargin)
    with pytest.raises(TypeError, match=r"must offer as_margin_source\(\) \(a FailureClassifier\), not Linear"):
        make_margin_source(nn.Linear(2, 1))
    with pytest.raises(TypeError, match="ClassifierMargin needs a FailureClassifier"):
        ClassifierMargin(nn.Linear(2, 1))


def test_a_validation_split_with_few_frames_of_a_class_is_flagged(tmp_path):
    # 12 episodes, failures in two of them; the split (seed 0) holds out episodes 2 and 9, so only a handful of
    # failure frames decide early stopping and the metrics
    data = ToyDataset(n_episodes=12, length=8, failure_episodes=[0, 2])
    with pytest.warns(UserWarning, match=r"validation episodes hold only \d failure and \d+ non-failure frames"):
        train_classifier(data, {**FAST, "n_epochs": 1}, tmp_path, progress_bar=False)
