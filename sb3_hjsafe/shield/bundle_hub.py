"""A filter bundle on the Hugging Face hub: :func:`push_filter_bundle` checks and uploads one,
:func:`pull_filter_bundle` downloads and checks one (``huggingface_hub``, imported when used)."""

from __future__ import annotations

import glob
from pathlib import Path
from typing import Any

from sb3_hjsafe.common.utils import package_versions
from sb3_hjsafe.shield.bundle import PathLike, verify_filter_bundle
from sb3_hjsafe.shield.bundle_format import MANIFEST_FILE


def _hub() -> Any:
    try:
        import huggingface_hub
    except ImportError as error:
        raise ImportError(
            "sharing a bundle on the Hugging Face hub needs huggingface_hub: pip install huggingface-hub"
        ) from error
    return huggingface_hub


def push_filter_bundle(
    folder: PathLike, repo_id: str, token: str | None = None, private: bool = False, commit_message: str | None = None
) -> str:
    """Upload a bundle to a model repository of the Hugging Face hub (created if it does not exist).

    The bundle is verified first, and only its own files (the manifest and those it lists) are uploaded.

    :param folder: the bundle's folder.
    :param repo_id: the repository, ``"<user or organisation>/<name>"``.
    :param token: a hub token with write access (default: the one ``huggingface-cli login`` stored).
    :param private: create the repository as a private one (an existing repository keeps its visibility).
    :param commit_message: the commit's message (default: names the bundle).
    :return: the commit's URL.
    """
    folder = Path(folder)
    manifest = verify_filter_bundle(folder)
    hub = _hub()
    api = hub.HfApi(token=token, library_name="sb3_hjsafe", library_version=package_versions()["sb3_hjsafe"])
    api.create_repo(repo_id=repo_id, token=token, private=private, repo_type="model", exist_ok=True)
    # allow_patterns are fnmatch patterns: escape the names so that each matches itself only
    files = [glob.escape(relative) for relative in [MANIFEST_FILE, *manifest["files"]]]
    commit = api.upload_folder(
        repo_id=repo_id,
        folder_path=str(folder),
        repo_type="model",
        allow_patterns=files,
        commit_message=commit_message or f"Upload the safety filter bundle {manifest['name']}",
        token=token,
    )
    return str(getattr(commit, "commit_url", commit))


def pull_filter_bundle(
    repo_id: str, local_dir: PathLike | None = None, revision: str | None = None, token: str | None = None
) -> Path:
    """Download a bundle from the Hugging Face hub and verify it; :func:`load_filter_bundle` loads the result.

    :param repo_id: the repository, ``"<user or organisation>/<name>"``.
    :param local_dir: the folder to download into (default: the hub's cache).
    :param revision: a branch, tag or commit (default: the main branch).
    :param token: a hub token (private repositories).
    :return: the bundle's local folder.
    """
    hub = _hub()
    path = hub.snapshot_download(
        repo_id=repo_id,
        repo_type="model",
        revision=revision,
        local_dir=None if local_dir is None else str(local_dir),
        token=token,
        library_name="sb3_hjsafe",
        library_version=package_versions()["sb3_hjsafe"],
    )
    folder = Path(str(path))
    verify_filter_bundle(folder)
    return folder
