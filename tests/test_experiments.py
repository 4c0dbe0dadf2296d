"""The task experiments of benchmarks/ run under a protocol file and a rule file, and record both."""

import json

import gymnasium as gym
import numpy as np
import pytest
import yaml

import benchmarks.common
from sb3_hjsafe import HJDQN
from sb3_hjsafe.common.utils import sha256_file

#: a protocol of the experiments' form, small enough for a test
SMALL_PROTOCOL = {
    "test_seed": 10000,
    "test_episodes": 2,
    "validation_seed": 20000,
    "validation_episodes": 2,
    "max_steps": 8,
    "starts": "all",
    "tau_criterion": "return",
    "tau_tolerance": 0.9,
    "tau_candidates": [0.0, 4.0],
    "checkpoints": False,
    "nominal_mode": "deterministic",
    "failure_key": "crashed",
    "success_key": None,
}


@pytest.fixture
def results(tmp_path, monkeypatch):
    folder = tmp_path / "results"
    folder.mkdir()
    monkeypatch.setattr(benchmarks.common, "RESULTS", folder)
    return folder


def test_highway_follow_seeds_runs_under_its_protocol_and_rule_files_and_caches_per_run(tmp_path, results, monkeypatch):
    from experiments import highway_follow_seeds

    env = gym.make("sb3_hjsafe/HighwayFollow-v0")
    run = tmp_path / "seed0"
    critic = HJDQN("MultiInputPolicy", env, backbone="scratch_cnn", backbone_kwargs={"size": "tiny"}, buffer_size=10)
    critic.save(run / "model")
    protocol = tmp_path / "protocol.yml"
    protocol.write_text(yaml.safe_dump(SMALL_PROTOCOL))
    rule = highway_follow_seeds.CONFIGS / "rules" / "auto_tau.yml"

    summary = highway_follow_seeds.main([run], protocol, rule, "follow", figure=False)
    record = json.loads((results / "follow.json").read_text())
    assert record["protocol_sha256"] == sha256_file(protocol) and record["rule_sha256"] == sha256_file(rule)
    assert record["protocol"]["tau_candidates"] == [0.0, 4.0] and record["rule"]["tau"] == "auto"
    (evaluated,) = record["runs"]
    assert evaluated["tau"] in (0.0, 4.0) and [row["tau"] for row in evaluated["tau_validation"]] == [0.0, 4.0]
    assert len(evaluated["episodes"]["pid"]) == 2 and summary["collisions_kept"]["mean"] >= 0

    def no_evaluation(*args, **kwargs):
        raise AssertionError("the run's evaluation under the same protocol and rule was not read back")

    monkeypatch.setattr(highway_follow_seeds, "evaluate_under", no_evaluation)
    again = highway_follow_seeds.main([run], protocol, rule, "follow", figure=False)
    assert {key: value["mean"] for key, value in again.items()} == {key: value["mean"] for key, value in summary.items()}
    assert (run / "highway_follow_evaluation.json").is_file()  # the cache, named by the rule's output name


def test_car_goal_filter_runs_the_trade_off_under_the_shipped_rule_with_command_line_overrides(tmp_path, results, monkeypatch):
    from stable_baselines3 import PPO

    from experiments import car_goal_filter

    monkeypatch.setattr(car_goal_filter, "FIGURES", tmp_path)
    agent = tmp_path / "ppo.zip"
    PPO("MlpPolicy", gym.make(car_goal_filter.ENV_ID, obs_keys=("state",)), n_steps=8, batch_size=8).save(agent)
    run = tmp_path / "critic"
    critic_env = gym.make(car_goal_filter.ENV_ID, obs_keys=("image", "proprio"))
    HJDQN("MultiInputPolicy", critic_env, backbone="scratch_cnn", backbone_kwargs={"size": "tiny"}, buffer_size=10).save(
        run / "model"
    )
    protocol = tmp_path / "protocol.yml"
    protocol.write_text(yaml.safe_dump({**SMALL_PROTOCOL, "failure_key": "failure", "success_key": "success"}))
    fields = {"checkpoints": False, "test_episodes": 1}  # the run saved no checkpoints
    filters = [("classifier h(z), seed 0", run, [-1.0, 0.0]), ("classifier h(z), seed 1", run, None)]
    found = car_goal_filter.main(str(agent), filters, "goal", protocol, car_goal_filter.RULE_FILE, fields)
    record = json.loads((results / "goal.json").read_text())
    assert record["rule"]["fallback"] == "preferred" and record["rule"]["critic_keys"] == ["image", "proprio"]
    assert record["overrides"] == {"protocol": {"test_episodes": 1}}  # the file's checkpoints were false already
    assert list(found["classifier h(z), seed 0"]["shielded"]) == ["-1.0", "0.0"]  # the filter's own taus
    assert list(found["classifier h(z), seed 1"]["shielded"]) == ["0.0", "4.0"]  # the protocol's
    assert len(found["classifier h(z), seed 0"]["alone"]["episodes"]) == 1
    assert record["over_seeds"]["classifier h(z)"]["seeds"] == ["classifier h(z), seed 0", "classifier h(z), seed 1"]
    assert (tmp_path / "goal_tradeoff.png").is_file()


@pytest.mark.parametrize("variant", ["ppo", "ppo_shield", "maskable_ppo"])
def test_safe_training_on_the_dubins_car_reads_the_state_while_the_critic_reads_the_frame(variant):
    from experiments import safe_training

    env = gym.make("sb3_hjsafe/DubinsCar-v0")
    critic = HJDQN("CnnPolicy", env, backbone="scratch_cnn", backbone_kwargs={"size": "tiny"}, buffer_size=10)
    small = {"n_steps": 32, "batch_size": 32}
    agent, counted = safe_training.train_variant(variant, critic, seed=0, steps=64, tau=0.0, task="dubins", **small)
    assert agent.observation_space.shape == (3,) and counted.steps == 64  # the agent sees (x, y, theta) alone
    final = safe_training.alone(agent, episodes=1, task="dubins")
    assert final["failures_per_episode"] in (0.0, 1.0)  # an episode ends at its first failure


def test_probe_frame_history_splits_each_frame_of_the_history_and_scores_by_hand():
    import numpy as np
    import torch as th

    from experiments.probe_frame_history import backbone_inputs, scores, token_variation

    history = np.zeros((2, 4, 4, 3), np.uint8)
    for b in range(2):
        for k in range(3):
            history[b, ..., k] = 10 * b + k  # observation b's frame k
    per_frame = backbone_inputs(history, "each frame on its own")
    assert per_frame.shape == (6, 1, 4, 4) and per_frame[:, 0, 0, 0].tolist() == [0, 1, 2, 10, 11, 12]
    assert backbone_inputs(history, "history as one image").shape == (2, 3, 4, 4)
    assert backbone_inputs(history, "newest frame only")[:, 0, 0, 0].tolist() == [0, 10]
    # margins 0, 20 (only the first below 10 m), the other targets predicted exactly
    true = np.array([[0.0, 1.0, 2.0], [20.0, 3.0, 4.0]])
    predicted = true + np.array([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    margin = scores(true, predicted)["margin"]
    assert margin["r2"] == pytest.approx(1 - 4 / 200) and margin["rmse"] == pytest.approx(np.sqrt(2))
    assert margin["rmse_near_boundary"] == pytest.approx(2.0) and scores(true, predicted)["gap"]["r2"] == 1.0
    # values 1 and 3 (sd sqrt(2), |mean| 2) and a constant 5 (sd 0): (sqrt(2) + 0) / 2 over (2 + 5) / 2
    assert token_variation(th.tensor([[1.0, 5.0], [3.0, 5.0]])) == pytest.approx(np.sqrt(2) / 7)


def test_probe_frame_history_refuses_an_unknown_proprioception_scaling():
    import numpy as np
    import torch as th

    from experiments import probe_frame_history
    from experiments.probe_frame_history import fit

    with pytest.raises(ValueError, match=r"'scaled'.*standardised"):
        fit(th.zeros((4, 2)), th.zeros((4, 2)), np.zeros((4, 3)), np.ones(4, bool), 1, 0, proprio_scaling="scaled")
    with pytest.raises(ValueError, match=r"\['scaled'\].*standardised"):  # before any episode is collected
        probe_frame_history.main(["efficientnet_lite0"], ["history as one image"], ["raw"], episodes=4,
                                 steps_per_episode=12, steps=1, proprio_scalings=("raw", "scaled"))  # fmt: skip


def test_probe_frame_history_runs_on_real_weights_and_records_raw_and_centred_rows(results):
    from experiments import probe_frame_history

    probe_frame_history.main(["efficientnet_lite0"], ["history as one image"], ["raw", "centred"], episodes=4,
                             steps_per_episode=12, steps=5, scratch=False, results="probe",
                             proprio_scalings=("standardised", "raw"))  # fmt: skip
    record = json.loads((results / "probe.json").read_text())
    rows = record["results"]
    assert list(rows) == [
        "proprioception alone",
        "proprioception alone, raw proprioception",
        "efficientnet_lite0, history as one image, raw tokens",
        "efficientnet_lite0, history as one image, raw tokens, raw proprioception",
        "efficientnet_lite0, history as one image",
        "efficientnet_lite0, history as one image, raw proprioception",
    ]
    assert record["proprio_scalings"] == ["standardised", "raw"]
    assert rows["efficientnet_lite0, history as one image"]["token_variation"] > 0
    assert set(rows["proprioception alone"]) == {"margin", "gap", "closing speed", "ms_per_observation"}
    assert record["observations"]["train"] > 0 and record["observations"]["test"] > 0


def test_probe_lookahead_draws_histories_that_end_near_a_hazard_under_their_turns():
    from experiments.probe_lookahead import states_near_hazards
    from sb3_hjsafe.envs import DubinsCarEnv
    from sb3_hjsafe.envs.dubins import DISCRETE_TURNS

    env = DubinsCarEnv()
    histories, turns = states_near_hazards(env, 50, np.random.default_rng(0))
    assert histories.shape == (50, 3, 3) and turns.shape == (50, 2)
    margin = env.margin(histories[:, 2, 0], histories[:, 2, 1])
    assert ((margin > 0) & (margin < 0.8)).all()
    for k in range(2):
        np.testing.assert_allclose(histories[:, k + 1], env.dynamics(histories[:, k], DISCRETE_TURNS[turns[:, k]]))


def test_probe_lookahead_turn_effect_by_hand():
    from experiments.probe_lookahead import turn_effect

    true = [np.array([[0.0, 0.0], [0.0, 0.0]]), np.zeros((2, 2)), np.array([[2.0, 0.0], [0.0, 1.0]])]
    # state 0: half the true difference, the same way; state 1: a tenth of it, at right angles
    predicted = [np.zeros((2, 2)), np.zeros((2, 2)), np.array([[1.0, 0.0], [0.1, 0.0]])]
    effect = turn_effect(predicted, true)
    assert effect["size"] == pytest.approx(np.median([0.5, 0.1]))
    assert effect["cosine"] == pytest.approx(np.median([1.0, 0.0]))


def test_probe_lookahead_runs_on_a_saved_critic_and_world_model(tmp_path):
    import torch

    from experiments.probe_lookahead import probe
    from sb3_hjsafe.backbones import make_backbone
    from sb3_hjsafe.envs import DubinsCarEnv
    from sb3_hjsafe.world_model import LatentWorldModel, WorldModelConfig

    torch.manual_seed(0)
    env = DubinsCarEnv(image_size=32)
    model = HJDQN("CnnPolicy", env, backbone=make_backbone("scratch_cnn", size="tiny", image_size=32), buffer_size=100)
    model.save(tmp_path / "critic.zip")
    config = WorldModelConfig(depth=1, heads=2, dim_head=8, mlp_dim=16, decoder_width=8)
    world = LatentWorldModel(
        model.backbone, config, image_shape=(32, 32), proprio_size=0, action_size=3, backbone_spec=model.backbone_spec
    )
    with torch.no_grad():  # a predictor whose output depends on the action (a fresh one starts near the last frame)
        for name, parameter in world.named_parameters():
            if not name.startswith("backbone"):
                parameter.normal_(0.0, 0.2)
    world.save(tmp_path / "world_model")
    rows = probe(str(tmp_path / "critic.zip"), str(tmp_path / "world_model"), n=40, env=env)
    for name in ("critic Q(z, a)", "lookahead max_b Q(z_hat'(a), b)", "critic on the true next frame"):
        assert 0.0 <= rows[name]["gap_sign_agreement"] <= 1.0 and rows[name]["states_near_hazards"] == 40
    effect = rows["turn's effect on the tokens"]
    assert effect["size"] > 0 and -1.0 <= effect["cosine"] <= 1.0


def test_probe_actor_runs_on_a_saved_hjddpg_critic(tmp_path):
    from experiments.probe_actor import probe
    from sb3_hjsafe import HJDDPG
    from sb3_hjsafe.backbones import make_backbone

    env = gym.make("sb3_hjsafe/DubinsCarContinuous-v0")
    model = HJDDPG("CnnPolicy", env, backbone=make_backbone("scratch_cnn", size="tiny", image_size=64), finetune=True,
                   buffer_size=100, learning_starts=20, batch_size=8, seed=0, device="cpu")  # fmt: skip
    model.learn(40)
    model.save(tmp_path / "critic.zip")
    row = probe(str(tmp_path / "critic.zip"), n=30)
    assert row["states"] == 30 and row["critic_states_near_hazards"] == 30
    for key in ("critic_gap_sign_agreement", "critic_argmax_is_best_turn", "actor_turns_the_true_way"):
        assert 0.0 <= row[key] <= 1.0
    assert 0.0 <= row["actor_mean_abs_action"] <= 1.0 and np.isfinite(row["actor_q_below_best_of_21"])


def test_probe_pretrained_draws_the_frames_at_the_variants_size():
    """Frames drawn at 128 px are the same scene as the 64 px ones, with more detail: averaged over 2 x 2 pixels they
    match the 64 px frames but at the edges of the discs, where each is anti-aliased at its own resolution."""
    from experiments.probe_pretrained import VARIANTS, rendered

    assert VARIANTS["efficientnet_lite0@128/render128/standardized"].render_size == 128
    assert VARIANTS["efficientnet_lite0@128/standardized"].render_size == 64  # the 64 px frames, resized by the backbone
    states = np.array([[0.5, -0.3, 1.0], [-1.0, 2.0, -2.5]])
    small, large = rendered(states, 64).astype(float), rendered(states, 128).astype(float)
    assert small.shape == (2, 64, 64, 3) and large.shape == (2, 128, 128, 3)
    pooled = large.reshape(2, 64, 2, 64, 2, 3).mean(axis=(2, 4))
    assert np.abs(pooled - small).mean() < 0.5 and not np.array_equal(rendered(states[::-1], 128), large)


@pytest.mark.parametrize(
    ("config", "expected"),
    [
        ({"backbone": "scratch_cnn", "finetune": True}, "finetuned"),
        ({"finetune": True, "finetune_blocks": 1}, "partial"),
        (
            {"finetune": False, "policy_kwargs": {"features_extractor_kwargs": {"standardize_tokens": True}}},
            "frozen, standardised",
        ),
        ({"finetune": False, "policy_kwargs": {"net_arch": [8]}}, "frozen"),
    ],
)
def test_highway_fast_results_name_each_critics_backbone_training_as_the_grid_does(config, expected):
    from experiments.highway_fast_shield import training_of

    assert training_of(config) == expected


def test_probe_highway_fast_margins_of_the_neighbouring_lanes_by_hand():
    import yaml as yaml_

    from experiments.highway_fast_shield import ENV_ID, env_factory_of
    from experiments.probe_highway_fast import CONFIG, MIN_GAP, neighbour_margin, targets_of

    env = env_factory_of(yaml_.safe_load(CONFIG.read_text())[ENV_ID])()
    checked = set()
    for seed in range(6):
        _, info = env.reset(seed=seed)
        road, ego = env.unwrapped.road, env.unwrapped.vehicle
        start, end, lane = ego.lane_index
        lanes = len(road.network.graph[start][end])
        for offset in (-1, 1):
            if not 0 <= lane + offset < lanes:
                assert neighbour_margin(env, offset) == -MIN_GAP  # no lane there: as unsafe as a touch
                checked.add("no lane")
                continue
            ahead = [
                (ego.lane_distance_to(v), v) for v in road.vehicles
                if v is not ego and v.lane_index == (start, end, lane + offset) and ego.lane_distance_to(v) > 0
            ]  # fmt: skip
            if not ahead:
                continue
            distance, front = min(ahead, key=lambda pair: pair[0])
            gap = min(distance - (ego.LENGTH + front.LENGTH) / 2, 100.0)
            by_hand = gap - (MIN_GAP + max(ego.speed - front.speed, 0.0))
            assert neighbour_margin(env, offset) == pytest.approx(by_hand)
            checked.add("a lane")
        margin, gap, closing, *_ = targets_of(env, info)
        assert margin == info["margin"] and gap == pytest.approx(margin + MIN_GAP + closing)
    env.close()
    assert checked == {"no lane", "a lane"}  # both cases were met


def test_probe_highway_fast_runs_on_real_weights(tmp_path, results):
    from stable_baselines3 import DQN

    from experiments import probe_highway_fast

    agent = tmp_path / "dqn.zip"
    DQN("MlpPolicy", gym.make("highway-fast-v0"), buffer_size=10).save(agent)
    rows = probe_highway_fast.main(str(agent), episodes=4, steps=5, results="probe_fast")
    record = json.loads((results / "probe_fast.json").read_text())
    assert (
        list(record["results"])
        == list(rows)
        == [
            "dinov2_cls, frozen, standardised",
            "efficientnet_lite0, frozen, standardised",
            "scratch_cnn trained with the head",
        ]
    )
    assert set(rows["scratch_cnn trained with the head"]) == {*probe_highway_fast.TARGETS, "ms_per_observation"}
    assert rows["dinov2_cls, frozen, standardised"]["ms_per_observation"] > 0
    assert record["observations"]["train"] > 0 and record["observations"]["test"] > 0
    patch = probe_highway_fast.main(str(agent), 4, 5, "probe_patch", backbones=("dinov2_patch",), scratch=False)
    assert list(patch) == ["dinov2_patch, frozen, standardised"]
    assert list(json.loads((results / "probe_patch.json").read_text())["backbones"]) == ["dinov2_patch"]


def test_probe_highway_fast_draws_the_same_view_at_more_pixels():
    import yaml as yaml_

    from experiments.highway_fast_shield import ENV_ID, env_factory_of
    from experiments.probe_highway_fast import CONFIG, backbone_options, rendered_at

    config = yaml_.safe_load(CONFIG.read_text())[ENV_ID]
    frames = {}
    for size in (64, 128):
        env = env_factory_of(rendered_at(config, size))()
        frames[size] = env.reset(seed=3)[0]["image"]
        env.close()
    assert frames[64].shape == (64, 64, 3) and frames[128].shape == (128, 128, 3)
    # the same view: the larger frame, halved, is the smaller one up to the drawing's anti-aliasing
    halved = frames[128].reshape(64, 2, 64, 2, 3).mean((1, 3))
    assert np.abs(halved - frames[64]).mean() < 9  # (5 measured; 14 where the scaling is left at 64 px's)
    assert backbone_options("dinov2_cls", 64)["image_size"] == 56  # the shipped sizes at the shipped frames
    assert backbone_options("dinov2_cls", 128)["image_size"] == 126  # the largest multiple of its 14 px patch
    assert backbone_options("efficientnet_lite0", 128)["image_size"] == 128


def test_classifier_margin_swap_gives_a_critic_another_backbones_classifier_as_its_margin(tmp_path, monkeypatch):
    """A critic on a small scratch encoder trains on the h(z) of a classifier on another (tiny) backbone, read from
    the raw frames: the stored margins are the classifier's own outputs for the stored images."""
    from experiments import classifier_margin_swap as swap
    from sb3_hjsafe.backbones import make_backbone
    from sb3_hjsafe.classifier import FailureClassifier

    side, tiny = 40, {"size": "tiny"}
    classifier = FailureClassifier(make_backbone("scratch_cnn", **tiny), (3, side, side), backbone_kwargs=tiny)
    monkeypatch.setenv(swap.CLASSIFIER_VARIABLE, str(classifier.save(tmp_path / "classifier.safetensors")))
    swap._classifier.cache_clear()
    env = gym.make("sb3_hjsafe/DubinsCar-v0", image_size=side)
    reference = "experiments.classifier_margin_swap:classifier_margin"
    model = HJDQN("CnnPolicy", env, margin=reference, backbone="scratch_cnn", finetune=True, backbone_kwargs={"size": "XS"},
                  buffer_size=200, learning_starts=40, batch_size=8, policy_kwargs={"net_arch": [16]}, seed=0)  # fmt: skip
    model.learn(48)
    n = model.replay_buffer.pos
    expected = classifier.predict_margin(model.replay_buffer.observations[:n, 0])
    np.testing.assert_allclose(model.replay_buffer.margins[:n, 0], expected, rtol=1e-5, atol=1e-5)
    assert len(np.unique(np.round(expected, 4))) > 1  # the margins vary with the frames
    monkeypatch.setenv(swap.CLASSIFIER_VARIABLE, str(tmp_path / "missing.safetensors"))
    missing = f"no failure classifier at .*missing.safetensors .*{swap.CLASSIFIER_VARIABLE}"
    with pytest.raises(FileNotFoundError, match=missing):
        swap.classifier_margin(env.observation_space.sample(), {})
