"""One shareable folder per safety filter: the critic, ``tau``, the switching rule and the models the filter reads.

A trained filter is several artefacts: the HJ critic's zip, the ``tau`` an evaluation chose, and in
``lookahead`` mode a world model; a failure classifier may come with them. A bundle holds all of them in one
folder laid out like a huggingface_sb3 model repository, so that the Hugging Face hub shows it as a
Stable-Baselines3 model:

.. code-block:: text

    <folder>/
        <name>.zip                      the HJ critic (HJDQN or HJDDPG), as Stable-Baselines3 saves it
        config.json                     the critic's saved data as JSON, with the system it was saved on
        results.json                    the evaluation's summary (violations, success, interventions per episode)
        README.md                       the model card: YAML front matter (library, tags, model-index) and usage
        sb3_hjsafe_filter.json          the manifest: format, critic, algorithm, backbone spec, tau, mode, files
        world_model/                    a saved LatentWorldModel (lookahead mode only)
        failure_classifier.safetensors  a saved FailureClassifier (when one was given)

The manifest records the SHA-256 of every other file; :func:`load_filter_bundle` refuses a bundle with a
missing or modified file, naming it. Files the manifest does not list (the hub's ``.gitattributes``, the download
cache's ``.cache/``) are ignored. The checksums detect corruption and edits, not a malicious author: loading a
Stable-Baselines3 zip unpickles parts of it, so load bundles only from sources you trust.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import tempfile
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any

from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.utils import get_system_info

from sb3_hjsafe.common.utils import (
    check_finite_number,
    package_versions,
    replace_folder,
    sha256_file,
    write_json_atomic,
    write_text_atomic,
)
from sb3_hjsafe.eval.protocol import ShieldRule
from sb3_hjsafe.hj.algorithms import ALGOS, load_safety_model
from sb3_hjsafe.shield.bundle_card import finite_or_none, model_card, results_of
from sb3_hjsafe.shield.bundle_format import (
    BUNDLE_FORMAT,
    CARD_FILE,
    CLASSIFIER_FILE,
    CONFIG_FILE,
    FORMAT_VERSION,
    MANIFEST_FILE,
    READABLE_VERSIONS,
    RESULTS_FILE,
    WORLD_MODEL_DIR,
)
from sb3_hjsafe.shield.critic import FALLBACKS
from sb3_hjsafe.shield.filter import MODES, SafetyFilter

if TYPE_CHECKING:
    from sb3_hjsafe.classifier import FailureClassifier
    from sb3_hjsafe.hj_ddpg import HJDDPG
    from sb3_hjsafe.hj_dqn import HJDQN
    from sb3_hjsafe.world_model import LatentWorldModel

# A name becomes a file name and part of hub URLs: the characters the hub accepts in repository names.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,95}")

PathLike = str | os.PathLike[str]
#: the keys of a Dict observation a reader takes (one, several, or ``None`` for all of it)
Keys = str | Sequence[str] | None


# ---------------------------------------------------------------------------------------------- checks
def check_mode(mode: Any, where: str = "") -> str:
    """``mode`` if it is one of :data:`~sb3_hjsafe.shield.MODES`, else a ``ValueError`` naming it and the modes.

    :param mode: the switching rule.
    :param where: where the value came from, for the message (a manifest's path).
    """
    if mode not in MODES:
        source = f" in {where}" if where else ""
        raise ValueError(f"unknown shield mode {mode!r}{source}; valid modes: {list(MODES)}")
    return str(mode)


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(
            f"bundle name {name!r} is not usable as a file and repository name: use 1 to 96 letters, digits, "
            "'.', '_' or '-', starting with a letter or digit"
        )
    return name


def default_name(algorithm: str, env_id: str | None) -> str:
    """huggingface_sb3's model name, ``<algorithm>-<env>``: the env id with ``/`` as ``-`` (``module:`` dropped).

    >>> default_name("HJDQN", "sb3_hjsafe/DubinsCar-v0")
    'hjdqn-sb3_hjsafe-DubinsCar-v0'

    :param algorithm: the critic's algorithm (``HJDQN`` or ``HJDDPG``).
    :param env_id: the environment id, or ``None`` (the name is then ``<algorithm>-filter``).
    """
    env = "filter" if env_id is None else env_id.split(":")[-1].replace("/", "-")
    return _check_name(re.sub(r"[^A-Za-z0-9._-]", "-", f"{algorithm.lower()}-{env}")[:96])


def _families() -> dict[str, str]:
    # The policy module in a saved zip tells the algorithm, as load_safety_model reads it; derived from the
    # algorithms themselves so that the two cannot disagree.
    return {policy.__module__: cls.__name__ for cls in ALGOS.values() for policy in cls.policy_aliases.values()}


def _saved_data(path: Path) -> dict[str, Any]:
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as error:
        raise ValueError(f"{path} is not a saved Stable-Baselines3 model (corrupt or truncated?): {error}") from error
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a saved Stable-Baselines3 model: its data is a {type(data).__name__}")
    return data


def _algorithm_of(data: Mapping[str, Any], where: Path) -> str:
    policy = data.get("policy_class")
    module = str(policy.get("__module__", "")) if isinstance(policy, Mapping) else ""
    families = _families()
    if module not in families:
        raise ValueError(
            f"{where} holds a model with policy module {module!r}; a filter's critic is an HJDQN or HJDDPG model "
            f"(policy modules {sorted(families)})"
        )
    return families[module]


def _env_id_of(model: BaseAlgorithm) -> str | None:
    env = model.get_env()
    if env is None:
        return None
    try:
        spec = env.get_attr("spec", [0])[0]
    except Exception:  # the env id is only a default: a VecEnv that cannot tell it must not stop the save
        return None
    env_id = getattr(spec, "id", None)
    return env_id if isinstance(env_id, str) else None


def _critic_zip(critic: PathLike) -> Path:
    path = Path(critic)
    if not path.exists() and path.with_suffix(".zip").is_file():  # SB3 adds ".zip" to a path without a suffix
        path = path.with_suffix(".zip")
    if not path.is_file():
        raise FileNotFoundError(f"no saved critic at {path}")
    return path


def _bundle_files(folder: Path) -> list[str]:
    files = [path for path in folder.rglob("*") if path.is_file() and path != folder / MANIFEST_FILE]
    return sorted(path.relative_to(folder).as_posix() for path in files)


# ---------------------------------------------------------------------------------------------- evaluation
# ---------------------------------------------------------------------------------------------- saving
@dataclasses.dataclass
class FilterBundle:
    """What a shareable safety filter holds, before it is saved (:meth:`save`, or :func:`save_filter_bundle`).

    :param critic: the HJDQN or HJDDPG safety critic, or the path of its saved zip.
    :param tau: the switching margin, a finite number (in the critic's units).
    :param mode: the switching rule, one of :data:`~sb3_hjsafe.shield.MODES`.
    :param world_model: the :class:`~sb3_hjsafe.world_model.LatentWorldModel` of ``mode="lookahead"``, or the
        folder it was saved in (``lookahead`` mode only, as :class:`~sb3_hjsafe.shield.SafetyFilter` takes it).
    :param classifier: a :class:`~sb3_hjsafe.classifier.FailureClassifier` (such as the margin the critic was
        trained on), or the path of its saved file.
    :param env_id: the environment id (default: that of the critic's environment, then the world model's).
    :param evaluation: the evaluation ``tau`` was chosen with, any JSON mapping (such as the report of
        :func:`~sb3_hjsafe.eval.closed_loop.compare_with_and_without_shield`); its ``shielded`` summary gives
        the card's metrics.
    :param rescale_gaps: the filter undoes an advantage-learning critic's widened gaps before the switch
        (:class:`~sb3_hjsafe.shield.SafetyFilter`); part of the rule ``tau`` was chosen for.
    :param fallback: what replaces a rejected action, one of :data:`~sb3_hjsafe.shield.critic.FALLBACKS`.
    """

    critic: PathLike | HJDQN | HJDDPG
    tau: float
    mode: str = "critic"
    world_model: PathLike | LatentWorldModel | None = None
    classifier: PathLike | FailureClassifier | None = None
    env_id: str | None = None
    evaluation: Mapping[str, Any] | None = None
    rescale_gaps: bool = False
    fallback: str = "safest"

    def __post_init__(self) -> None:
        self.tau = check_finite_number("tau", self.tau)
        check_mode(self.mode)
        if not isinstance(self.rescale_gaps, bool):
            raise ValueError(f"rescale_gaps must be True or False, got {self.rescale_gaps!r}")
        if self.fallback not in FALLBACKS:
            raise ValueError(f"unknown fallback {self.fallback!r}; valid fallbacks: {list(FALLBACKS)}")
        if self.mode == "lookahead" and self.world_model is None:
            raise ValueError("mode='lookahead' needs world_model= (a LatentWorldModel or the folder it was saved in)")
        if self.mode != "lookahead" and self.world_model is not None:
            raise ValueError(f"a world model is used by mode='lookahead' only; got mode={self.mode!r}")
        if not isinstance(self.critic, str | os.PathLike) and not isinstance(self.critic, tuple(ALGOS.values())):
            kind = type(self.critic).__name__
            raise TypeError(f"critic must be an HJDQN or HJDDPG model or the path of its saved zip, not {kind}")
        if self.world_model is not None and not isinstance(self.world_model, str | os.PathLike):
            from sb3_hjsafe.world_model import LatentWorldModel

            if not isinstance(self.world_model, LatentWorldModel):  # the bundle saves and reloads it
                kind = type(self.world_model).__name__
                raise TypeError(f"world_model must be a LatentWorldModel or the folder it was saved in, not {kind}")
        if self.classifier is not None and not isinstance(self.classifier, str | os.PathLike):
            from sb3_hjsafe.classifier import FailureClassifier

            if not isinstance(self.classifier, FailureClassifier):
                kind = type(self.classifier).__name__
                raise TypeError(f"classifier must be a FailureClassifier or the path of its saved file, not {kind}")
        if self.env_id is not None and not isinstance(self.env_id, str):
            raise TypeError(f"env_id must be a string or None, not {type(self.env_id).__name__} {self.env_id!r}")
        if self.evaluation is not None and not isinstance(self.evaluation, Mapping):
            raise TypeError(f"evaluation must be a JSON mapping or None, not {type(self.evaluation).__name__}")
        if self.evaluation is not None:
            self._check_evaluation(self.evaluation)

    @classmethod
    def from_rule(
        cls,
        critic: PathLike | HJDQN | HJDDPG,
        rule: ShieldRule,
        tau: float | None = None,
        world_model: PathLike | LatentWorldModel | None = None,
        **fields: Any,
    ) -> FilterBundle:
        """The bundle of the filter a :class:`~sb3_hjsafe.eval.protocol.ShieldRule` describes: its mode, fallback and
        gap rescaling, ``tau`` the chosen one where the rule's is ``"auto"`` (a rule with a number keeps it), the
        world model the rule names unless one is given; ``fields``: the bundle's others (``classifier``, ``env_id``,
        ``evaluation``)."""
        world_model = rule.world_model if world_model is None else world_model
        tau = rule.chosen_tau(tau)
        return cls(critic, tau, rule.mode, world_model, rescale_gaps=rule.rescale_gaps, fallback=rule.fallback, **fields)

    def _check_evaluation(self, evaluation: Mapping[str, Any]) -> None:
        # The card publishes the evaluation's numbers as this filter's: an evaluation of another tau or mode (an
        # evaluation.json of the CLI records both) would describe another filter.
        tau, mode = finite_or_none(evaluation.get("tau")), evaluation.get("mode")
        if tau is not None and tau != self.tau:
            raise ValueError(f"the evaluation was made with tau={tau!r}, but the bundle's tau is {self.tau!r}")
        if isinstance(mode, str) and mode != self.mode:
            raise ValueError(f"the evaluation was made with mode={mode!r}, but the bundle's mode is {self.mode!r}")
        rescaled = evaluation.get("rescale_gaps", False) is True
        if rescaled != self.rescale_gaps:
            raise ValueError(
                f"the evaluation was made with rescale_gaps={rescaled}, but the bundle's rescale_gaps is {self.rescale_gaps}"
            )
        fallback = evaluation.get("fallback", "safest")
        if fallback != self.fallback:
            raise ValueError(f"the evaluation was made with fallback={fallback!r}, but the bundle's is {self.fallback!r}")

    def save(self, folder: PathLike, name: str | None = None) -> Path:
        """Write the bundle to ``folder`` as one step: a bundle already there is replaced, never half-overwritten.

        Everything is written into a temporary sibling folder, which is renamed to ``folder`` at the end; an
        interrupted save leaves neither a partial bundle nor the temporary folder.

        :param folder: the bundle's folder (a folder that exists must be empty or hold a bundle).
        :param name: the name of the critic's zip and of the card (default: ``<algorithm>-<env>``,
            :func:`default_name`).
        :return: the folder.
        """
        folder = Path(folder)
        if name is not None:
            _check_name(name)
        if folder.is_file() or (folder.is_dir() and any(folder.iterdir()) and not (folder / MANIFEST_FILE).is_file()):
            raise ValueError(f"{folder} exists and is not a filter bundle: refusing to replace it")
        self._check_inputs()
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".tmp", dir=folder.parent))
        umask = os.umask(0)
        os.umask(umask)  # reading the umask means setting it: set it straight back
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes the folder private; a bundle is an ordinary folder
        try:
            self._write(tmp, name)
            replace_folder(tmp, folder)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return folder

    def _check_inputs(self) -> None:
        """Refuse what would only fail on load: missing files, and a critic and world model that do not pair."""
        if isinstance(self.critic, str | os.PathLike):
            _critic_zip(self.critic)
        if isinstance(self.world_model, str | os.PathLike):
            from sb3_hjsafe.world_model.model import read_description

            read_description(self.world_model)
        if isinstance(self.classifier, str | os.PathLike):
            _check_classifier_file(Path(self.classifier))
        if self.mode == "lookahead" or self.rescale_gaps or self.fallback != "safest":
            # The checks of SafetyFilter itself, on the inputs: a lookahead's pairing (a frozen backbone, one
            # encoder, frameskip 1), a critic trained with the advantage learning that rescale_gaps undoes, an
            # HJDQN for the preferred fallback.
            critic, world_model = self._critic_model(), self._world_model()
            SafetyFilter(critic, self.tau, self.mode, world_model, rescale_gaps=self.rescale_gaps, fallback=self.fallback)

    def _critic_model(self) -> HJDQN | HJDDPG:
        if isinstance(self.critic, str | os.PathLike):
            return load_safety_model(_critic_zip(self.critic), device="cpu")
        return self.critic

    def _world_model(self) -> LatentWorldModel | None:
        if isinstance(self.world_model, str | os.PathLike):
            from sb3_hjsafe.world_model import LatentWorldModel

            return LatentWorldModel.load(self.world_model, device="cpu")
        return self.world_model

    def _default_env_id(self) -> str | None:
        if isinstance(self.critic, BaseAlgorithm) and (env_id := _env_id_of(self.critic)) is not None:
            return env_id
        if self.world_model is None:
            return None
        if isinstance(self.world_model, str | os.PathLike):
            from sb3_hjsafe.world_model.model import read_description

            return read_description(self.world_model).get("env_id")
        return getattr(self.world_model, "env_id", None)

    def _write(self, tmp: Path, name: str | None) -> None:
        staged = tmp / ".critic.zip"  # the name follows from the algorithm, which the saved zip tells
        if isinstance(self.critic, str | os.PathLike):
            shutil.copyfile(_critic_zip(self.critic), staged)
        else:
            self.critic.save(staged)
        data = _saved_data(staged)
        algorithm = _algorithm_of(data, staged)
        env_id = self.env_id if self.env_id is not None else self._default_env_id()
        name = name if name is not None else default_name(algorithm, env_id)
        critic_file = f"{name}.zip"
        os.replace(staged, tmp / critic_file)

        world_file = classifier_file = None
        if self.world_model is not None:
            world_file = WORLD_MODEL_DIR
            if isinstance(self.world_model, str | os.PathLike):
                shutil.copytree(self.world_model, tmp / world_file)
            else:
                self.world_model.save(tmp / world_file)
        if self.classifier is not None:
            classifier_file = CLASSIFIER_FILE
            if isinstance(self.classifier, str | os.PathLike):
                shutil.copyfile(self.classifier, tmp / classifier_file)
            else:
                self.classifier.save(tmp / classifier_file, self.classifier.config)

        # huggingface_sb3's config.json: the model's saved data, with the system it was saved on
        write_json_atomic(tmp / CONFIG_FILE, {**data, "system_info": get_system_info(print_info=False)[0]})
        write_json_atomic(tmp / RESULTS_FILE, results_of(env_id, self.tau, self.mode, self.evaluation))
        manifest: dict[str, Any] = {
            "format": BUNDLE_FORMAT,
            "format_version": FORMAT_VERSION,
            "name": name,
            "critic": critic_file,
            "algorithm": algorithm,
            "backbone_spec": data.get("backbone_spec"),
            "tau": self.tau,
            "mode": self.mode,
            "rescale_gaps": self.rescale_gaps,
            "fallback": self.fallback,
            "world_model": world_file,
            "classifier": classifier_file,
            "env_id": env_id,
            "evaluation": None if self.evaluation is None else dict(self.evaluation),
            "versions": package_versions(),
        }
        write_text_atomic(tmp / CARD_FILE, model_card(manifest))
        manifest["files"] = {path: sha256_file(tmp / path) for path in _bundle_files(tmp)}
        write_json_atomic(tmp / MANIFEST_FILE, manifest)  # last: a folder without a manifest is no bundle


def _check_classifier_file(path: Path) -> None:
    from safetensors import safe_open

    from sb3_hjsafe.classifier.model import FILE_FORMAT

    if not path.is_file():
        raise FileNotFoundError(f"no classifier file at {path}")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as handle:  # reads the header only
            metadata = dict(handle.metadata() or {})
    except Exception as error:  # safetensors raises its own error types for bad headers and short files
        raise ValueError(f"{path} is not a readable safetensors file (corrupt or truncated?): {error}") from error
    if metadata.get("format") != FILE_FORMAT:
        raise ValueError(f"{path} is not a failure classifier (format {metadata.get('format')!r}, not {FILE_FORMAT!r})")


def save_filter_bundle(
    folder: PathLike,
    critic: PathLike | HJDQN | HJDDPG,
    tau: float,
    mode: str = "critic",
    world_model: PathLike | LatentWorldModel | None = None,
    classifier: PathLike | FailureClassifier | None = None,
    env_id: str | None = None,
    evaluation: Mapping[str, Any] | None = None,
    name: str | None = None,
    rescale_gaps: bool = False,
    fallback: str = "safest",
) -> Path:
    """Save a safety filter as one bundle folder (see the module docstring for its layout).

    :param folder: the bundle's folder (a folder that exists must be empty or hold a bundle, which is replaced).
    :param critic: the HJDQN or HJDDPG safety critic, or the path of its saved zip.
    :param tau: the switching margin, a finite number (in the critic's units).
    :param mode: the switching rule, one of :data:`~sb3_hjsafe.shield.MODES`.
    :param world_model: the world model of ``mode="lookahead"`` (or its saved folder); ``lookahead`` mode only.
    :param classifier: a failure classifier to ship with the filter (or its saved file).
    :param env_id: the environment id (default: that of the critic's environment, then the world model's).
    :param evaluation: the evaluation ``tau`` was chosen with, a JSON mapping (such as the report of
        :func:`~sb3_hjsafe.eval.closed_loop.compare_with_and_without_shield`).
    :param name: the name of the critic's zip and of the card (default: ``<algorithm>-<env>``).
    :param rescale_gaps: the filter undoes an advantage-learning critic's widened gaps (see :class:`FilterBundle`).
    :param fallback: what replaces a rejected action (see :class:`FilterBundle`).
    :return: the folder.
    """
    bundle = FilterBundle(critic, tau, mode, world_model, classifier, env_id, evaluation, rescale_gaps, fallback)
    return bundle.save(folder, name)


# ---------------------------------------------------------------------------------------------- loading
def _read_manifest(folder: Path) -> dict[str, Any]:
    if not folder.is_dir():
        raise FileNotFoundError(f"no filter bundle at {folder}: it is not a folder")
    file = folder / MANIFEST_FILE
    if not file.is_file():
        raise FileNotFoundError(f"{folder} is not a filter bundle: it has no {MANIFEST_FILE}")
    try:
        manifest = json.loads(file.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{file} is not valid JSON (corrupt or truncated?): {error}") from error
    if not isinstance(manifest, dict) or manifest.get("format") != BUNDLE_FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise ValueError(f"{file} does not describe a filter bundle (format {found!r}, expected {BUNDLE_FORMAT!r})")
    version = manifest.get("format_version")
    if version not in READABLE_VERSIONS or isinstance(version, bool):
        raise ValueError(
            f"{file} has bundle format version {version!r}; this version of sb3_hjsafe reads versions "
            f"{list(READABLE_VERSIONS)} (a newer sb3_hjsafe may read it)"
        )
    return manifest


def _check_manifest(manifest: dict[str, Any], file: Path) -> None:
    check_mode(manifest.get("mode"), str(file))
    manifest["tau"] = check_finite_number(f"tau in {file}", manifest.get("tau"))
    manifest.setdefault("rescale_gaps", False)  # bundles saved before these options existed: Q itself, the safest
    manifest.setdefault("fallback", "safest")
    if not isinstance(manifest["rescale_gaps"], bool):
        raise ValueError(f"rescale_gaps in {file} must be true or false, got {manifest['rescale_gaps']!r}")
    if manifest["fallback"] not in FALLBACKS:
        raise ValueError(f"unknown fallback {manifest['fallback']!r} in {file}; valid fallbacks: {list(FALLBACKS)}")
    algorithms = sorted(set(_families().values()))
    if manifest.get("algorithm") not in algorithms:
        raise ValueError(f"unknown algorithm {manifest.get('algorithm')!r} in {file}; valid algorithms: {algorithms}")
    if manifest["mode"] == "lookahead" and not manifest.get("world_model"):
        raise ValueError(f"{file} says mode='lookahead' but names no world model")
    if manifest["mode"] != "lookahead" and manifest.get("world_model"):
        raise ValueError(f"{file} names a world model, which mode {manifest['mode']!r} does not use")
    files = manifest.get("files")
    if not isinstance(files, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
        raise ValueError(f"{file} has no valid 'files' table (file name -> SHA-256)")
    for relative in files:
        parts = PurePosixPath(relative).parts
        if not parts or PurePosixPath(relative).is_absolute() or ".." in parts:
            raise ValueError(f"{file} lists the file {relative!r}, which is outside the bundle")
    named = {"critic": manifest.get("critic"), "classifier": manifest.get("classifier")}
    for role, relative in named.items():
        if relative is not None and relative not in files:
            raise ValueError(f"{file} names the {role} file {relative!r} but records no checksum for it")
    world = manifest.get("world_model")
    if world and not any(relative.startswith(f"{world}/") for relative in files):
        raise ValueError(f"{file} names the world model folder {world!r} but records no checksum for its files")


def verify_filter_bundle(folder: PathLike) -> dict[str, Any]:
    """Check a bundle without loading its models: its manifest, and every file it lists against its SHA-256.

    :param folder: the bundle's folder.
    :return: the manifest.
    :raises FileNotFoundError: no bundle there, or a file it lists is missing (all of them are named).
    :raises ValueError: an unknown format or version, a bad mode or ``tau``, or modified files (named).
    """
    folder = Path(folder)
    manifest = _read_manifest(folder)
    file = folder / MANIFEST_FILE
    _check_manifest(manifest, file)
    files: dict[str, str] = manifest["files"]
    missing = [relative for relative in files if not (folder / relative).is_file()]
    if missing:
        raise FileNotFoundError(f"{folder} lacks the file(s) {missing}, which {MANIFEST_FILE} lists (incomplete copy?)")
    modified = [relative for relative, digest in files.items() if sha256_file(folder / relative) != digest]
    if modified:
        raise ValueError(
            f"the file(s) {modified} in {folder} do not match the SHA-256 recorded in {MANIFEST_FILE}: "
            "they were modified after the bundle was saved, or are corrupt"
        )
    return manifest


@dataclasses.dataclass
class LoadedFilterBundle:
    """A bundle's models, loaded: the critic, the world model and classifier where present, ``tau`` and ``mode``.

    :param critic: the HJDQN or HJDDPG safety critic.
    :param tau: the switching margin.
    :param mode: the switching rule.
    :param world_model: the world model (``lookahead`` mode), else ``None``.
    :param classifier: the failure classifier, if the bundle holds one.
    :param manifest: the bundle's manifest (``sb3_hjsafe_filter.json``).
    :param folder: the folder it was loaded from.
    :param rescale_gaps: the filter undoes an advantage-learning critic's widened gaps (see :class:`FilterBundle`).
    :param fallback: what replaces a rejected action (see :class:`FilterBundle`).
    """

    critic: HJDQN | HJDDPG
    tau: float
    mode: str
    world_model: LatentWorldModel | None
    classifier: FailureClassifier | None
    manifest: dict[str, Any]
    folder: Path
    rescale_gaps: bool = False
    fallback: str = "safest"

    @property
    def name(self) -> str:
        """The bundle's name (its critic zip is ``<name>.zip``)."""
        return str(self.manifest["name"])

    @property
    def env_id(self) -> str | None:
        """The environment id the filter was saved for, if known."""
        return self.manifest.get("env_id")

    @property
    def evaluation(self) -> dict[str, Any] | None:
        """The evaluation saved with the filter, if any."""
        return self.manifest.get("evaluation")

    @property
    def rule(self) -> ShieldRule:
        """The bundle's filter as a :class:`~sb3_hjsafe.eval.protocol.ShieldRule` (its tau fixed; the world model's
        folder inside the bundle)."""
        world_model = self.manifest.get("world_model")
        return ShieldRule(
            tau=self.tau,
            mode=self.mode,
            fallback=self.fallback,
            rescale_gaps=self.rescale_gaps,
            world_model=None if world_model is None else str(self.folder / world_model),
        )

    def safety_filter(self, encoder_dtype: str = "float32", critic_keys: Keys = None) -> SafetyFilter:
        """A new :class:`~sb3_hjsafe.shield.SafetyFilter` with the bundle's critic, ``tau``, mode and world model.

        Each call gives a filter of its own (with its own lookahead history).

        :param encoder_dtype: one of :data:`~sb3_hjsafe.shield.ENCODER_DTYPES` (how the filter encodes).
        :param critic_keys: the keys of a Dict observation the critic reads (``None``: all of it).
        """
        return SafetyFilter(
            self.critic,
            tau=self.tau,
            mode=self.mode,
            world_model=self.world_model,
            encoder_dtype=encoder_dtype,
            critic_keys=critic_keys,
            rescale_gaps=self.rescale_gaps,
            fallback=self.fallback,
        )


def load_filter_bundle(folder: PathLike, device: str = "cpu") -> LoadedFilterBundle:
    """Load a bundle written by :func:`save_filter_bundle`, after checking every file against its checksum.

    :param folder: the bundle's folder (a local one, or what :func:`pull_filter_bundle` returns).
    :param device: the device to load the models on.
    :return: the loaded bundle; ``.safety_filter()`` builds the filter.
    """
    folder = Path(folder)
    manifest = verify_filter_bundle(folder)
    critic = load_safety_model(folder / manifest["critic"], device=device)
    if type(critic).__name__ != manifest["algorithm"]:
        raise ValueError(
            f"{folder / manifest['critic']} holds an {type(critic).__name__} model; "
            f"{MANIFEST_FILE} says {manifest['algorithm']}"
        )
    world_model = classifier = None
    if manifest.get("world_model"):
        from sb3_hjsafe.world_model import LatentWorldModel

        world_model = LatentWorldModel.load(folder / manifest["world_model"], device=device)
    if manifest.get("classifier"):
        from sb3_hjsafe.classifier import FailureClassifier

        classifier = FailureClassifier.load(folder / manifest["classifier"], device=device)
    return LoadedFilterBundle(
        critic,
        manifest["tau"],
        manifest["mode"],
        world_model,
        classifier,
        manifest,
        folder,
        manifest["rescale_gaps"],
        manifest["fallback"],
    )
