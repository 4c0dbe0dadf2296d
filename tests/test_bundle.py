"""Filter bundles: a critic, tau, mode and the filter's models in one huggingface_sb3-style folder, and the hub."""

import fnmatch
import hashlib
import json
import shutil
import zipfile
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import huggingface_hub
import numpy as np
import pytest
import torch
import yaml
from stable_baselines3.common.env_util import make_vec_env

from sb3_hjsafe import HJDQN, DubinsPID, SafetyFilter
from sb3_hjsafe.backbones import make_backbone
from sb3_hjsafe.classifier import FailureClassifier
from sb3_hjsafe.common.utils import package_versions
from sb3_hjsafe.eval.closed_loop import compare_with_and_without_shield
from sb3_hjsafe.shield import bundle as bundle_module
from sb3_hjsafe.shield.bundle import (
    MANIFEST_FILE,
    FilterBundle,
    load_filter_bundle,
    save_filter_bundle,
    verify_filter_bundle,
)
from sb3_hjsafe.shield.bundle_card import CARD_TAGS
from sb3_hjsafe.shield.bundle_hub import pull_filter_bundle, push_filter_bundle
from sb3_hjsafe.world_model import LatentWorldModel, WorldModelConfig

ENV_ID = "sb3_hjsafe/DubinsCar-v0"
TINY = {"size": "tiny", "image_size": 32}
N_OBSERVATIONS = 20


def make_env() -> gym.Env:
    return gym.make(ENV_ID, image_size=32, terminate_on_failure=False, max_episode_steps=10)


@pytest.fixture(scope="module")
def critic(one_thread):
    torch.manual_seed(0)
    env = make_vec_env(ENV_ID, n_envs=1, env_kwargs={"image_size": 32}, seed=0)
    model = HJDQN(
        "CnnPolicy",
        env,
        backbone="scratch_cnn",
        finetune=True,
        backbone_kwargs=TINY,
        buffer_size=100,
        learning_starts=10,
        device="cpu",
        seed=0,
    )
    return model.learn(30)


@pytest.fixture(scope="module")
def observations():
    """20 Dubins images (from 20 reset seeds), 20 more (the next step of each), and a nominal action for each."""
    env = make_env()
    first, second = [], []
    for seed in range(N_OBSERVATIONS):
        obs, _ = env.reset(seed=seed)
        first.append(obs)
        second.append(env.step(1)[0])
    nominal = np.random.default_rng(0).integers(0, 3, N_OBSERVATIONS)
    return np.stack(first), np.stack(second), nominal


def median_value(filt: SafetyFilter, obs: np.ndarray, nominal: np.ndarray) -> float:
    """A tau that splits the observations: about half the decisions intervene, so a changed critic shows."""
    return float(np.median(filt.decide(obs, nominal)[1]["value"]))


@pytest.fixture(scope="module")
def saved(critic, observations, tmp_path_factory):
    """A bundle of the critic, its tau and its evaluation (two short episodes with and without the shield)."""
    obs, _, nominal = observations
    tau = median_value(SafetyFilter(critic, tau=0.0), obs, nominal)
    evaluation = compare_with_and_without_shield(
        make_env, DubinsPID, critic, tau=tau, n_episodes=2, max_steps=10, progress_bar=False
    )
    folder = save_filter_bundle(tmp_path_factory.mktemp("bundles") / "dubins", critic, tau, evaluation=evaluation)
    return folder, tau, evaluation


@pytest.fixture(scope="module")
def evaluation(saved):
    return saved[2]


@pytest.fixture
def copy_of(saved, tmp_path):
    """A copy of the saved bundle that a test may damage."""
    return Path(shutil.copytree(saved[0], tmp_path / "copy"))


def edit_manifest(folder: Path, **changes) -> None:
    file = folder / MANIFEST_FILE
    manifest = json.loads(file.read_text())
    file.write_text(json.dumps({**manifest, **changes}))


# ---------------------------------------------------------------------------------------------- round trips
def test_loaded_bundle_makes_the_same_decisions(critic, observations, saved):
    folder, tau, _ = saved
    obs, _, nominal = observations
    by_hand = SafetyFilter(critic, tau=tau, mode="critic")
    loaded = load_filter_bundle(folder)
    assert isinstance(loaded.critic, HJDQN) and loaded.critic is not critic
    assert (loaded.tau, loaded.mode, loaded.world_model, loaded.classifier) == (tau, "critic", None, None)
    ours, theirs = loaded.safety_filter().decide(obs, nominal), by_hand.decide(obs, nominal)
    assert 0 < ours[1]["intervened"].sum() < N_OBSERVATIONS  # both outcomes occur: a changed critic would flip some
    np.testing.assert_array_equal(ours[0], theirs[0])
    np.testing.assert_array_equal(ours[1]["intervened"], theirs[1]["intervened"])
    np.testing.assert_allclose(ours[1]["value"], theirs[1]["value"], rtol=0, atol=1e-6)


def test_a_rule_makes_its_bundle_and_a_loaded_bundle_gives_its_rule(critic, saved, tmp_path):
    from sb3_hjsafe.eval.protocol import ShieldRule

    tau = saved[1]
    rule = ShieldRule(tau="auto", fallback="preferred")
    bundle = FilterBundle.from_rule(critic, rule, tau=tau, env_id="sb3_hjsafe/DubinsCar-v0")
    assert (bundle.tau, bundle.mode, bundle.fallback, bundle.rescale_gaps) == (tau, "critic", "preferred", False)
    loaded = load_filter_bundle(bundle.save(tmp_path / "ruled"))
    assert loaded.rule == ShieldRule(tau=tau, fallback="preferred")
    assert load_filter_bundle(saved[0]).rule == ShieldRule(tau=tau)  # a fixed tau, the default rule
    with pytest.raises(ValueError, match="the rule's tau is 'auto'"):
        FilterBundle.from_rule(critic, rule)
    with pytest.raises(ValueError, match=r"the rule fixes tau=0\.5; got tau=0\.25"):
        FilterBundle.from_rule(critic, ShieldRule(tau=0.5), tau=0.25)


def test_layout_and_manifest(critic, saved, evaluation):
    folder, tau, _ = saved
    name = "hjdqn-sb3_hjsafe-DubinsCar-v0"  # huggingface_sb3's <algorithm>-<env> with the env id of the critic's env
    assert {p.name for p in folder.iterdir()} == {
        f"{name}.zip",
        "config.json",
        "results.json",
        "README.md",
        MANIFEST_FILE,
    }
    manifest = json.loads((folder / MANIFEST_FILE).read_text())
    assert manifest["format"] == "sb3_hjsafe.filter_bundle" and manifest["format_version"] == 1
    assert (manifest["name"], manifest["critic"], manifest["algorithm"]) == (name, f"{name}.zip", "HJDQN")
    assert manifest["backbone_spec"] == critic.backbone_spec.to_dict()
    assert (manifest["tau"], manifest["mode"], manifest["env_id"]) == (tau, "critic", ENV_ID)
    assert manifest["world_model"] is None and manifest["classifier"] is None
    assert manifest["evaluation"] == json.loads(json.dumps(evaluation))
    assert manifest["versions"] == package_versions()
    listed = {p.name for p in folder.iterdir()} - {MANIFEST_FILE}
    assert set(manifest["files"]) == listed
    for relative, digest in manifest["files"].items():
        assert hashlib.sha256((folder / relative).read_bytes()).hexdigest() == digest
    assert not [p for p in folder.parent.iterdir() if p.name.startswith(".")]  # no temporary folder is left


def test_card_config_and_results(saved, evaluation):
    folder, tau, _ = saved
    card = (folder / "README.md").read_text()
    assert card.startswith("---\n")
    front_text, body = card[4:].split("\n---\n", 1)
    front = yaml.safe_load(front_text)
    assert front["library_name"] == "stable-baselines3"
    assert {ENV_ID, *CARD_TAGS} <= set(front["tags"])
    assert {"stable-baselines3", "sb3-hjsafe", "safe-rl", "reinforcement-learning"} <= set(front["tags"])
    (index,) = front["model-index"]
    (result,) = index["results"]
    assert result["dataset"]["name"] == ENV_ID and result["task"]["type"] == "reinforcement-learning"
    metrics = {m["type"]: m["value"] for m in result["metrics"]}
    shielded = evaluation["shielded"]
    assert metrics["violations_per_episode"] == shielded["violations_per_episode"]
    assert metrics["interventions_per_episode"] == shielded["interventions_per_episode"]
    assert metrics["success_rate"] == shielded["success_rate"]
    assert "load_filter_bundle" in body and "safety_filter()" in body and "| shielded |" in body

    manifest = json.loads((folder / MANIFEST_FILE).read_text())
    with zipfile.ZipFile(folder / manifest["critic"]) as archive:
        data = json.loads(archive.read("data"))
    config = json.loads((folder / "config.json").read_text())
    assert {k: v for k, v in config.items() if k != "system_info"} == data
    assert config["system_info"]["Stable-Baselines3"]

    results = json.loads((folder / "results.json").read_text())
    returns = [e["episode_return"] for e in evaluation["shielded_episodes"]]
    assert (results["env_id"], results["tau"], results["mode"], results["n_eval_episodes"]) == (
        ENV_ID,
        tau,
        "critic",
        2,
    )
    assert results["mean_reward"] == pytest.approx(np.mean(returns)) and results["std_reward"] == pytest.approx(
        np.std(returns)
    )
    assert results["shielded"] == shielded and results["unshielded"] == evaluation["unshielded"]


def test_lookahead_bundle_with_a_world_model_and_a_classifier(observations, tmp_path, one_thread):
    torch.manual_seed(0)
    env = gym.make(ENV_ID, image_size=32)
    model = HJDQN("CnnPolicy", env, backbone=make_backbone("scratch_cnn", **TINY), buffer_size=100, device="cpu")
    config = WorldModelConfig(depth=1, heads=2, dim_head=8, mlp_dim=16, decoder_width=8)
    world = LatentWorldModel(
        model.backbone, config, image_shape=(32, 32), proprio_size=0, action_size=3, backbone_spec=model.backbone_spec
    ).eval()
    with torch.no_grad():  # the output head starts at zero (no change predicted): give the prediction some content
        for param in world.predictor.head.parameters():
            param.copy_(torch.randn(param.shape) * 0.1)
    classifier = FailureClassifier(make_backbone("scratch_cnn", **TINY), (3, 32, 32), backbone_kwargs=TINY)
    first, second, nominal = observations
    probe = SafetyFilter(model, tau=0.0, mode="lookahead", world_model=world)
    tau = median_value(probe, first, nominal)

    folder = save_filter_bundle(tmp_path / "b", model, tau, "lookahead", world, classifier, env_id=ENV_ID, name="look")
    manifest = verify_filter_bundle(folder)
    assert (manifest["world_model"], manifest["classifier"]) == ("world_model", "failure_classifier.safetensors")
    assert {"world_model/config.json", "world_model/model.safetensors", "failure_classifier.safetensors"} <= set(
        manifest["files"]
    )
    loaded = load_filter_bundle(folder)
    assert isinstance(loaded.world_model, LatentWorldModel) and isinstance(loaded.classifier, FailureClassifier)
    ours, theirs = loaded.safety_filter(), SafetyFilter(model, tau=tau, mode="lookahead", world_model=world)
    starts = np.ones(N_OBSERVATIONS, dtype=bool)
    # Two steps of 20 episodes: the second decision reads the histories the first one recorded.
    for obs, episode_start in ((first, starts), (second, ~starts)):
        a, b = ours.decide(obs, nominal, episode_start), theirs.decide(obs, nominal, episode_start)
        assert 0 < b[1]["intervened"].sum() < N_OBSERVATIONS
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1]["intervened"], b[1]["intervened"])
        np.testing.assert_allclose(a[1]["value"], b[1]["value"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(loaded.classifier.predict_margin(first), classifier.predict_margin(first), atol=1e-6)


# ---------------------------------------------------------------------------------------------- integrity
@pytest.mark.parametrize("target", ["critic", "README.md", "results.json"])
def test_a_modified_file_is_refused_by_name(copy_of, target):
    manifest = json.loads((copy_of / MANIFEST_FILE).read_text())
    name = manifest["critic"] if target == "critic" else target
    data = bytearray((copy_of / name).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy_of / name).write_bytes(bytes(data))
    with pytest.raises(ValueError, match=rf"\['{name}'\].*do not match the SHA-256"):
        load_filter_bundle(copy_of)


def test_a_missing_file_is_named_and_unlisted_files_are_ignored(copy_of):
    (copy_of / ".gitattributes").write_text("*.zip filter=lfs\n")  # what the hub adds: not part of the bundle
    assert verify_filter_bundle(copy_of)["mode"] == "critic"
    (copy_of / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"lacks the file\(s\) \['config.json'\]"):
        load_filter_bundle(copy_of)


@pytest.mark.parametrize(
    ("changes", "error", "match"),
    [
        ({"format_version": 99}, ValueError, r"bundle format version 99; .* reads versions \[1\]"),
        ({"format": "something.else"}, ValueError, "does not describe a filter bundle"),
        ({"mode": "oracle"}, ValueError, r"unknown shield mode 'oracle' in .*; valid modes: \['critic', 'lookahead'\]"),
        ({"tau": float("nan")}, ValueError, "tau in .* must be a finite number, got nan"),
        ({"tau": "0.5"}, TypeError, "tau in .* must be a finite number"),
        ({"algorithm": "PPO"}, ValueError, r"unknown algorithm 'PPO' .*valid algorithms: \['HJDDPG', 'HJDQN'\]"),
        ({"mode": "lookahead"}, ValueError, "mode='lookahead' but names no world model"),
        ({"files": {"../outside.zip": "0"}}, ValueError, "outside the bundle"),
        ({"critic": "other.zip"}, ValueError, "names the critic file 'other.zip' but records no checksum"),
    ],
)
def test_a_bad_manifest_is_refused(copy_of, changes, error, match):
    edit_manifest(copy_of, **changes)
    with pytest.raises(error, match=match):
        load_filter_bundle(copy_of)


def test_no_bundle_there(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a folder"):
        load_filter_bundle(tmp_path / "nothing")
    with pytest.raises(FileNotFoundError, match=f"has no {MANIFEST_FILE}"):
        load_filter_bundle(tmp_path)


# ---------------------------------------------------------------------------------------------- atomic saving
def test_an_interrupted_save_leaves_nothing_behind(critic, saved, tmp_path, monkeypatch):
    def interrupted(path, text):
        raise KeyboardInterrupt  # the card is written after the critic, its config and the results

    monkeypatch.setattr(bundle_module, "write_text_atomic", interrupted)
    with pytest.raises(KeyboardInterrupt):
        save_filter_bundle(tmp_path / "new", critic, 0.0)
    assert list(tmp_path.iterdir()) == []

    # Over an existing bundle, an interrupted save leaves the old one as it was.
    old = Path(shutil.copytree(saved[0], tmp_path / "old"))
    before = {p.name: p.read_bytes() for p in old.iterdir()}
    with pytest.raises(KeyboardInterrupt):
        save_filter_bundle(old, critic, 1.0, name="other")
    assert [p.name for p in tmp_path.iterdir()] == ["old"]
    assert {p.name: p.read_bytes() for p in old.iterdir()} == before


def test_a_save_replaces_a_bundle_and_refuses_other_folders(critic, saved, tmp_path):
    folder = Path(shutil.copytree(saved[0], tmp_path / "b"))
    old_zip = json.loads((folder / MANIFEST_FILE).read_text())["critic"]
    save_filter_bundle(folder, folder / old_zip, 0.25, env_id=None, name="renamed")  # from its own critic file
    manifest = verify_filter_bundle(folder)
    assert manifest["critic"] == "renamed.zip" and not (folder / old_zip).exists() and manifest["tau"] == 0.25
    assert [p.name for p in tmp_path.iterdir()] == ["b"]  # nor the old bundle, nor the temporary folder remain
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="exists and is not a filter bundle: refusing to replace it"):
        save_filter_bundle(other, critic, 0.0)
    assert (other / "notes.txt").read_text() == "keep me"


def test_bad_inputs_on_save(critic, saved, tmp_path):
    zip_path = saved[0] / json.loads((saved[0] / MANIFEST_FILE).read_text())["critic"]
    not_a_model = tmp_path / "plain.zip"
    with zipfile.ZipFile(not_a_model, "w") as archive:
        archive.writestr("readme", "hello")
    cases = [
        ({"mode": "oracle"}, ValueError, r"unknown shield mode 'oracle'; valid modes: \['critic', 'lookahead'\]"),
        ({"tau": float("nan")}, ValueError, "tau must be a finite number, got nan"),
        ({"tau": float("inf")}, ValueError, "tau must be a finite number, got inf"),
        ({"tau": "0.1"}, TypeError, "tau must be a finite number, got str '0.1'"),
        ({"mode": "lookahead"}, ValueError, "mode='lookahead' needs world_model="),
        ({"world_model": "runs/wm"}, ValueError, "used by mode='lookahead' only; got mode='critic'"),
        ({"critic": tmp_path / "missing.zip"}, FileNotFoundError, "no saved critic at"),
        ({"critic": object()}, TypeError, "critic must be an HJDQN or HJDDPG model or the path of its saved zip"),
        ({"critic": not_a_model}, ValueError, "is not a saved Stable-Baselines3 model"),
        ({"classifier": zip_path}, ValueError, "is not a readable safetensors file"),
        ({"classifier": tmp_path / "missing.safetensors"}, FileNotFoundError, "no classifier file at"),
        ({"name": "org/name"}, ValueError, "bundle name 'org/name' is not usable"),
        ({"env_id": 3}, TypeError, "env_id must be a string or None"),
        ({"classifier": object()}, TypeError, "classifier must be a FailureClassifier or the path of its saved file"),
        ({"mode": "lookahead", "world_model": object()}, TypeError, "world_model must be a LatentWorldModel or the"),
        ({"evaluation": [1, 2]}, TypeError, "evaluation must be a JSON mapping or None, not list"),
        ({"evaluation": {"when": object()}}, TypeError, "cannot write object to JSON"),
        ({"evaluation": {"tau": 0.5}}, ValueError, r"evaluation was made with tau=0.5, but the bundle's tau is 0.0"),
        ({"evaluation": {"mode": "lookahead"}}, ValueError, "evaluation was made with mode='lookahead', but the"),
    ]
    for changes, error, match in cases:
        kwargs = {"critic": critic, "tau": 0.0, **changes}
        with pytest.raises(error, match=match):
            save_filter_bundle(tmp_path / "bundle", **kwargs)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.zip"]  # nothing half-written


def test_lookahead_needs_a_critic_with_a_frozen_backbone(critic, tmp_path):
    world = LatentWorldModel(
        make_backbone("scratch_cnn", **TINY),
        WorldModelConfig(depth=1, heads=2, dim_head=8, mlp_dim=16, decoder_width=8),
        image_shape=(32, 32),
        proprio_size=0,
        action_size=3,
        backbone_kwargs=TINY,
    )
    with pytest.raises(ValueError, match="frozen registry backbone"):  # SafetyFilter's own check, at save time
        FilterBundle(critic, 0.0, "lookahead", world).save(tmp_path / "b")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------- the hub
def fake_hub(monkeypatch, remote: Path) -> list:
    """``HfApi`` and ``snapshot_download`` that upload to and download from folders under ``remote``."""
    calls: list = []

    class FakeApi:
        def __init__(self, **kwargs):
            calls.append(("HfApi", kwargs))

        def create_repo(self, **kwargs):
            calls.append(("create_repo", kwargs))
            (remote / kwargs["repo_id"]).mkdir(parents=True, exist_ok=True)

        def upload_folder(self, **kwargs):
            calls.append(("upload_folder", kwargs))
            source = Path(kwargs["folder_path"])
            for path in source.rglob("*"):
                relative = path.relative_to(source).as_posix()
                patterns = kwargs.get("allow_patterns")
                if path.is_file() and (patterns is None or any(fnmatch.fnmatch(relative, p) for p in patterns)):
                    target = remote / kwargs["repo_id"] / relative
                    target.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(path, target)
            return SimpleNamespace(commit_url=f"https://huggingface.co/{kwargs['repo_id']}/commit/1")

    def snapshot_download(**kwargs):
        calls.append(("snapshot_download", kwargs))
        local = kwargs.get("local_dir") or remote / "cache" / kwargs["repo_id"].replace("/", "--")
        shutil.copytree(remote / kwargs["repo_id"], local, dirs_exist_ok=True)
        (Path(local) / ".gitattributes").write_text("*.zip filter=lfs diff=lfs merge=lfs -text\n")
        return str(local)

    monkeypatch.setattr(huggingface_hub, "HfApi", FakeApi)
    monkeypatch.setattr(huggingface_hub, "snapshot_download", snapshot_download)
    return calls


def test_push_and_pull_through_a_fake_hub(copy_of, saved, observations, tmp_path, monkeypatch):
    calls = fake_hub(monkeypatch, tmp_path / "hub")
    (copy_of / "scratch.txt").write_text("not part of the bundle")
    url = push_filter_bundle(copy_of, "someone/dubins-filter", token="hf_x", private=True)
    assert url == "https://huggingface.co/someone/dubins-filter/commit/1"
    (_, init), (_, create), (_, upload) = calls
    assert init["token"] == "hf_x"
    assert create == {
        "repo_id": "someone/dubins-filter",
        "token": "hf_x",
        "private": True,
        "repo_type": "model",
        "exist_ok": True,
    }
    assert (upload["repo_id"], upload["repo_type"], upload["folder_path"]) == (
        "someone/dubins-filter",
        "model",
        str(copy_of),
    )
    repo = tmp_path / "hub" / "someone" / "dubins-filter"
    uploaded = {p.relative_to(repo).as_posix() for p in repo.rglob("*") if p.is_file()}
    manifest = json.loads((copy_of / MANIFEST_FILE).read_text())
    assert uploaded == {MANIFEST_FILE, *manifest["files"]}  # the bundle's own files, not the scratch file

    pulled = pull_filter_bundle("someone/dubins-filter", local_dir=tmp_path / "pulled", revision="v1")
    assert pulled == tmp_path / "pulled"
    assert calls[-1][1]["repo_id"] == "someone/dubins-filter" and calls[-1][1]["revision"] == "v1"
    assert calls[-1][1]["repo_type"] == "model"
    obs, _, nominal = observations
    a = load_filter_bundle(pulled).safety_filter().decide(obs, nominal)
    b = load_filter_bundle(saved[0]).safety_filter().decide(obs, nominal)
    np.testing.assert_array_equal(a[0], b[0])
    assert pull_filter_bundle("someone/dubins-filter").name == "someone--dubins-filter"  # into the (fake) cache

    (tmp_path / "hub" / "someone/dubins-filter" / "results.json").write_text("{}")  # changed on the hub
    with pytest.raises(ValueError, match=r"\['results.json'\] .* do not match"):
        pull_filter_bundle("someone/dubins-filter", local_dir=tmp_path / "again")


def test_push_refuses_a_damaged_bundle(copy_of, tmp_path, monkeypatch):
    calls = fake_hub(monkeypatch, tmp_path / "hub")
    (copy_of / "README.md").write_text("edited")
    with pytest.raises(ValueError, match=r"\['README.md'\]"):
        push_filter_bundle(copy_of, "someone/dubins-filter")
    assert calls == []  # nothing was created or uploaded
