"""Intervention videos: annotated frames, the recorded episodes against the filter's own decisions, the CLI."""

import imageio.v3 as iio
import numpy as np
import pytest
from stable_baselines3 import DQN
from stable_baselines3.common.env_util import make_vec_env

from sb3_hjsafe import HJDQN, DubinsPID, SafetyFilter
from sb3_hjsafe.cli import main
from sb3_hjsafe.eval.video import (
    INTERVENED_COLOUR,
    KEPT_COLOUR,
    NO_DECISION_COLOUR,
    annotate_frame,
    as_rgb,
    frame_size,
    make_recording_env,
    record_shielded_episodes,
    separator_frames,
)
from sb3_hjsafe.shield.bundle import save_filter_bundle

ENV_ID = "sb3_hjsafe/DubinsCar-v0"
SIZE = 32
EPISODES, MAX_STEPS, FPS = 2, 12, 10


def make_env():
    return make_recording_env(ENV_ID, image_size=SIZE, terminate_on_failure=False)


@pytest.fixture(scope="module")
def critic(tmp_path_factory, one_thread):
    """A tiny untrained critic, saved and loaded as a trained one would be, and its zip."""
    env = make_vec_env(ENV_ID, n_envs=1, env_kwargs={"image_size": SIZE})
    model = HJDQN(
        "CnnPolicy",
        env,
        backbone="scratch_cnn",
        finetune=True,
        backbone_kwargs={"size": "tiny", "image_size": SIZE},
        buffer_size=100,
        learning_starts=10,
        device="cpu",
        seed=0,
    )
    path = tmp_path_factory.mktemp("critic") / "critic.zip"
    model.save(path)
    return HJDQN.load(path, device="cpu"), path


@pytest.fixture(scope="module")
def tau(critic):
    """The median of ``Q(s, a_pid)`` along a PID episode: a margin the filter crosses now and then."""
    model, _ = critic
    env = make_env()
    pid, probe = DubinsPID(env), SafetyFilter(model, tau=0.0)
    obs, _ = env.reset(seed=0)
    values = []
    for _ in range(MAX_STEPS):
        action, _ = pid.predict(obs)
        values.append(probe.decide(obs, action)[1]["value"])
        obs, *_ = env.step(action)
    return float(np.median(values))


def decided_interventions(model, tau_value, n_episodes, max_steps, seed=0):
    """Per episode, how often ``SafetyFilter.decide`` replaced the PID's action, rolled out without any video."""
    env, shield = make_env(), SafetyFilter(model, tau=tau_value)
    pid = DubinsPID(env)
    counts = []
    for index in range(n_episodes):
        obs, _ = env.reset(seed=seed + index)
        start, count = np.ones(1, dtype=bool), 0
        for _ in range(max_steps):
            nominal, _ = pid.predict(obs, episode_start=start, deterministic=True)
            start = np.zeros(1, dtype=bool)
            action, info = shield.decide(obs, nominal)
            count += info["intervened"]
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        counts.append(count)
    return counts


def close_to(pixel, colour, tolerance=12):
    return bool(np.all(np.abs(np.asarray(pixel, dtype=int) - np.asarray(colour)) <= tolerance))


def border_pixels(frame):
    h, w = frame.shape[:2]
    return [frame[0, 0], frame[0, w - 1], frame[h - 1, 0], frame[h - 1, w - 1], frame[h // 2, 0], frame[0, w // 2]]


def test_annotate_frame_scales_up_and_colours_the_border():
    black = np.zeros((64, 64, 3), dtype=np.uint8)
    shielded = annotate_frame(black, 0.1, 0.2, True, False, 3, 1)
    kept = annotate_frame(black, 0.3, 0.2, False, False, 3, 1)
    last = annotate_frame(black, None, 0.2, None, False, 4, 1)
    assert shielded.shape == kept.shape == (*frame_size(64, 64), 3) and shielded.dtype == np.uint8
    assert min(shielded.shape[:2]) >= 256 and shielded.shape[0] % 16 == shielded.shape[1] % 16 == 0
    assert all(tuple(p) == INTERVENED_COLOUR for p in border_pixels(shielded))
    assert all(tuple(p) == KEPT_COLOUR for p in border_pixels(kept))
    assert all(tuple(p) == NO_DECISION_COLOUR for p in border_pixels(last))
    # nearest-neighbour: one white pixel becomes one white square of the scale factor's side
    dot = black.copy()
    dot[0, 0] = 255
    changed = np.argwhere(np.any(annotate_frame(dot, 0.1, 0.2, True, False, 3, 1) != shielded, axis=-1))
    (top, left), (bottom, right) = changed.min(axis=0), changed.max(axis=0)
    assert (bottom - top + 1, right - left + 1) == (4, 4) and len(changed) == 16


def test_annotate_frame_draws_the_value_the_shield_and_failures():
    black = np.zeros((64, 64, 3), dtype=np.uint8)
    base = annotate_frame(black, 0.1, 0.2, False, False, 3, 1)
    assert not np.array_equal(base, annotate_frame(black, 0.9, 0.2, False, False, 3, 1))  # V is written
    assert not np.array_equal(base, annotate_frame(black, 0.1, 0.5, False, False, 3, 1))  # tau is written
    assert not np.array_equal(base, annotate_frame(black, 0.1, 0.2, False, False, 4, 1))  # the step
    assert not np.array_equal(base, annotate_frame(black, 0.1, 0.2, False, False, 3, 2))  # the episode
    failed = annotate_frame(black, 0.1, 0.2, False, True, 3, 1)
    inner = base.shape[0] // 2, base.shape[1] // 2
    assert np.array_equal(base[inner], failed[inner]) and not np.array_equal(base, failed)
    # SHIELD is written in the panel, not only in the border's colour
    shielded = annotate_frame(black, 0.1, 0.2, True, False, 3, 1)
    panel = slice(base.shape[0] * 5 // 6, base.shape[0] - 10), slice(10, base.shape[1] - 10)
    assert not np.array_equal(base[panel], shielded[panel])


def test_as_rgb_reads_channel_first_grey_and_float_images():
    grey = np.arange(64 * 64, dtype=np.float32).reshape(64, 64) / (64 * 64)
    assert as_rgb(grey).shape == (64, 64, 3) and as_rgb(grey)[-1, -1, 0] == 254
    assert as_rgb(np.zeros((3, 40, 50), dtype=np.uint8)).shape == (40, 50, 3)
    assert as_rgb(np.zeros((40, 50, 4), dtype=np.uint8)).shape == (40, 50, 3)
    with pytest.raises(ValueError, match="expected an image"):
        as_rgb(np.zeros(12))


def test_recorded_videos_match_the_filter_decisions(critic, tau, tmp_path):
    model, _ = critic
    decided = decided_interventions(model, tau, EPISODES, MAX_STEPS)
    for suffix in (".mp4", ".gif"):
        path = tmp_path / f"episodes{suffix}"
        summary = record_shielded_episodes(
            make_env, DubinsPID, SafetyFilter(model, tau=tau), path, EPISODES, max_steps=MAX_STEPS, fps=FPS
        )
        steps = [e.steps for e in summary.episodes]
        expected = sum(s + 1 for s in steps) + separator_frames(FPS) * (EPISODES - 1)
        frames = iio.imread(path, index=None)
        assert len(frames) == summary.frames == expected, suffix
        assert frames.shape[1:] == (*frame_size(SIZE, SIZE), 3)
        assert [e.interventions for e in summary.episodes] == decided
        assert 0 < summary.interventions < summary.steps, "tau should make the filter intervene sometimes"
        assert [e.seed for e in summary.episodes] == [0, 1] and all(s == MAX_STEPS for s in steps)
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left
    # the GIF's frames carry the decisions: red borders on the interventions, green on the other steps
    red = sum(close_to(f[0, 0], INTERVENED_COLOUR) for f in frames)
    green = sum(close_to(f[0, 0], KEPT_COLOUR) for f in frames)
    assert (red, green) == (summary.interventions, summary.steps - summary.interventions)
    assert "| all |" in summary.table()


def test_an_interrupted_recording_leaves_no_file(critic, tmp_path):
    model, _ = critic

    class Breaks:
        def __init__(self, env):
            self.pid, self.calls = DubinsPID(env), 0

        def predict(self, observation, state=None, episode_start=None, deterministic=False):
            self.calls += 1
            if self.calls == 5:
                raise RuntimeError("the agent failed")
            return self.pid.predict(observation, state, episode_start, deterministic)

    for suffix in (".mp4", ".gif"):
        fresh, kept = tmp_path / f"fresh{suffix}", tmp_path / f"kept{suffix}"
        kept.write_bytes(b"an earlier video")
        for path in (fresh, kept):
            with pytest.raises(RuntimeError, match="the agent failed"):
                record_shielded_episodes(make_env, Breaks, SafetyFilter(model, tau=0.0), path, max_steps=MAX_STEPS)
        assert not fresh.exists() and kept.read_bytes() == b"an earlier video"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.gif", "kept.mp4"]


def test_cli_records_a_critic_zip_a_saved_agent_and_a_bundle(critic, tau, tmp_path, capsys):
    _, critic_zip = critic
    common = ["--episodes", "1", "--max-steps", "4", "--seed", "0", "--fps", str(FPS)]
    env = ["--env", ENV_ID, "--env-kwargs", f"image_size={SIZE}"]
    video = tmp_path / "pid.mp4"
    argv = ["video", "--agent", "pid", "--filter", str(critic_zip), "--tau", str(tau), *env, *common]
    assert main([*argv, "--video", str(video)]) == 0
    assert video.is_file() and len(iio.imread(video, index=None)) == 5
    table = capsys.readouterr().out
    assert "| all |" in table
    # the exported decision (onnxruntime) intervenes where torch did: the same episode table
    assert main([*argv, "--backend", "onnxruntime", "--video", str(tmp_path / "onnx.mp4")]) == 0
    assert capsys.readouterr().out == table.replace("pid.mp4", "onnx.mp4")
    # the command's old name is an alias of it: the same episode table
    assert main(["shield", *argv[1:], "--video", str(tmp_path / "old.mp4")]) == 0
    assert capsys.readouterr().out == table.replace("pid.mp4", "old.mp4")

    agent = DQN("MlpPolicy", make_vec_env(ENV_ID, n_envs=1, env_kwargs={"image_size": SIZE}), buffer_size=100)
    agent.save(tmp_path / "dqn.zip")
    video = tmp_path / "dqn.gif"
    argv = ["shield", "--agent", str(tmp_path / "dqn.zip"), "--algo", "dqn", "--filter", str(critic_zip)]
    assert main([*argv, "--tau", str(tau), "--mode", "critic", *env, *common, "--video", str(video)]) == 0
    assert video.is_file() and len(iio.imread(video, index=None)) == 5
    noisy = tmp_path / "dqn_epsilon.gif"  # the agent as it is deployed, with exploration noise
    assert main([*argv, "--tau", str(tau), *env, *common, "--nominal-mode", "epsilon:0.5", "--video", str(noisy)]) == 0
    assert len(iio.imread(noisy, index=None)) == 5

    bundle = save_filter_bundle(tmp_path / "bundle", HJDQN.load(critic_zip, device="cpu"), tau=tau, env_id=ENV_ID)
    video = tmp_path / "bundle.gif"  # tau, mode and env come from the bundle
    argv = ["shield", "--agent", "pid", "--filter", str(bundle), "--env-kwargs", f"image_size={SIZE}", *common]
    assert main([*argv, "--video", str(video)]) == 0 and video.is_file()
    assert f"tau {tau:g}, mode critic" in capsys.readouterr().out


def test_cli_refuses_bad_input(critic, tmp_path, capsys):
    _, critic_zip = critic
    base = ["shield", "--agent", "pid", "--filter", str(critic_zip), "--env", ENV_ID, "--episodes", "1"]

    assert main([*base, "--tau", "0", "--video", str(tmp_path / "out.avi")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sb3-hjsafe shield: error:") and "'.avi'" in err and "['.gif', '.mp4']" in err

    assert main([*base, "--video", str(tmp_path / "out.mp4")]) == 2
    assert "--tau is required with a critic zip" in capsys.readouterr().err

    saved = ["--agent", str(tmp_path / "none.zip"), "--filter", str(critic_zip), "--tau", "0", "--env", ENV_ID]
    assert main(["shield", *saved, "--video", str(tmp_path / "out.mp4")]) == 2
    assert "--algo is required with a saved agent" in capsys.readouterr().err
    assert main(["shield", *saved, "--algo", "ppo2", "--video", str(tmp_path / "out.mp4")]) == 2
    assert "Did you mean 'ppo'?" in capsys.readouterr().err
    assert main([*base, "--tau", "0", "--mode", "lookahead", "--video", str(tmp_path / "out.mp4")]) == 2
    assert "--mode lookahead needs --world-model" in capsys.readouterr().err
    assert main([*base, "--tau", "0", "--nominal-mode", "greedy", "--video", str(tmp_path / "out.mp4")]) == 2
    assert "unknown nominal mode 'greedy'" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
