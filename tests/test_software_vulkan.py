"""The software Vulkan set-up: reading the machine's apt source, the cache layout, idempotence, bad machines."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from sb3_hjsafe.envs import software_vulkan as sv


def fake_cache(root: Path) -> Path:
    """A cache as install() leaves it: the unpacked driver and an ICD file naming it."""
    library = root / sv.LIBRARY_DIR
    library.mkdir(parents=True)
    (library / "libvulkan_lvp.so").write_bytes(b"")
    icd = {"file_format_version": "1.0.0", "ICD": {"library_path": str(library / "libvulkan_lvp.so")}}
    (root / sv.ICD_NAME).write_text(json.dumps(icd))
    return root


def test_deb822_source_is_read_and_security_mirror_skipped(tmp_path, monkeypatch):
    monkeypatch.setattr(sv, "_release_codename", lambda: "bookworm")
    parts = tmp_path / "sources.list.d"
    parts.mkdir()
    (parts / "debian.sources").write_text(
        "Types: deb\n# a comment: with a colon\nURIs: http://mirror.example/debian\nSuites: bookworm bookworm-updates\n"
        "Components: main\nSigned-By: /keys/debian.gpg\n\n"
        "Types: deb\nURIs: http://mirror.example/debian-security\nSuites: bookworm-security\nComponents: main\n"
    )
    assert sv.debian_source(tmp_path) == ("http://mirror.example/debian", "bookworm", "/keys/debian.gpg")


def test_one_line_source_is_read(tmp_path, monkeypatch):
    monkeypatch.setattr(sv, "_release_codename", lambda: "bookworm")
    (tmp_path / "sources.list").write_text(
        "# deb http://old.example/debian buster main\ndeb [arch=amd64] http://mirror.example/debian bookworm main\n"
    )
    uri, codename, keyring = sv.debian_source(tmp_path)
    assert (uri, codename) == ("http://mirror.example/debian", "bookworm")
    assert keyring.endswith("debian-archive-keyring.gpg")


def test_no_matching_source_names_the_release(tmp_path, monkeypatch):
    monkeypatch.setattr(sv, "_release_codename", lambda: "trixie")
    (tmp_path / "sources.list").write_text("deb http://mirror.example/debian bookworm main\n")
    with pytest.raises(sv.SoftwareVulkanError, match="'trixie'"):
        sv.debian_source(tmp_path)


def test_installed_cache_is_not_fetched_again(tmp_path, monkeypatch):
    root = fake_cache(tmp_path / "lavapipe")

    def no_commands(*args, **kwargs):
        raise AssertionError(f"install() ran {args[0]!r} on an installed cache")

    monkeypatch.setattr(subprocess, "run", no_commands)
    assert sv.is_installed(root)
    assert sv.install(root) == root / sv.ICD_NAME
    assert sv.install(root) == root / sv.ICD_NAME


def test_failed_step_leaves_no_cache(tmp_path, monkeypatch):
    monkeypatch.setattr(sv, "debian_source", lambda: ("http://mirror.example/debian", "bookworm", "/keys/k.gpg"))
    failed = subprocess.CompletedProcess(["apt-get"], 100, stdout="", stderr="E: Unable to locate package")
    monkeypatch.setattr(subprocess, "run", lambda *args, **kwargs: failed)
    root = tmp_path / "lavapipe"
    with pytest.raises(sv.SoftwareVulkanError, match=r"reading the package lists failed.*Unable to locate"):
        sv.install(root, quiet=True)
    assert not root.exists()
    assert list(tmp_path.iterdir()) == []  # the staging folder is gone too


def test_environment_and_printed_exports(tmp_path, capsys):
    root = fake_cache(tmp_path / "lavapipe")
    variables = sv.environment(root)
    assert variables == {"VK_ICD_FILENAMES": str(root / sv.ICD_NAME), "LD_LIBRARY_PATH": str(root / sv.LIBRARY_DIR)}
    assert sv.main(["--cache-dir", str(root)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines == [
        f"export VK_ICD_FILENAMES={root / sv.ICD_NAME}",
        f"export LD_LIBRARY_PATH={root / sv.LIBRARY_DIR}${{LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}}",
    ]


def test_activate_without_a_driver_says_how_to_get_one(tmp_path):
    assert not sv.is_installed(tmp_path)
    with pytest.raises(sv.SoftwareVulkanError, match=r"python -m sb3_hjsafe\.envs\.software_vulkan"):
        sv.activate(tmp_path)
    assert sv.auto_activate(tmp_path) is False


def test_auto_activate_leaves_a_chosen_driver_alone(tmp_path, monkeypatch):
    root = fake_cache(tmp_path / "lavapipe")
    monkeypatch.setenv("VK_ICD_FILENAMES", "/somewhere/nvidia_icd.json")
    assert sv.auto_activate(root) is False
    assert sv.has_gpu_driver()


def test_cache_dir_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("SB3_HJSAFE_VULKAN_DIR", str(tmp_path / "here"))
    assert sv.default_cache_dir() == tmp_path / "here"
    monkeypatch.delenv("SB3_HJSAFE_VULKAN_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert sv.default_cache_dir() == tmp_path / "cache" / "sb3_hjsafe" / "lavapipe"


@pytest.mark.vulkan
def test_real_cache_install_is_idempotent_and_opens_a_device():
    """conftest has installed the driver (or a GPU driver is set up); a second install() returns at once."""
    if sv.has_gpu_driver() and os.environ.get("VK_ICD_FILENAMES") != str(sv.icd_file()):
        pytest.skip("a GPU Vulkan driver is set up; the software driver is not used here")
    first = sv.install(quiet=True)
    stamp = first.stat().st_mtime_ns
    assert sv.install(quiet=True) == first and first.stat().st_mtime_ns == stamp
    library = json.loads(first.read_text())["ICD"]["library_path"]
    assert Path(library).is_file()
    assert sv.check() == (True, "")
