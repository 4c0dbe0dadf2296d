"""A software Vulkan driver for ManiSkill on machines without a GPU.

ManiSkill's renderer (SAPIEN) needs a Vulkan device in every observation mode. Debian bookworm's own software
driver (Mesa 22's lavapipe) is refused by SAPIEN; Mesa 25's, from the backports suite of the machine's own Debian
package source, works. This module fetches it without touching the system: a private apt state folder (the
machine's source URI and keyring, plus its backports suite), ``apt-get download`` of the driver and the libdrm it
was built against, ``dpkg-deb -x`` into a cache folder, and an ICD file naming the unpacked ``libvulkan_lvp.so``.

``python -m sb3_hjsafe.envs.software_vulkan`` installs it (once: a second run finds it) and prints the shell
variables that make any process use it; :func:`activate` does the same inside this process, before SAPIEN is
imported. On a machine with a GPU nothing of this is needed, and :func:`auto_activate` leaves such machines alone.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

#: the Debian packages unpacked: the driver, and the libdrm version it links against (newer than bookworm's)
PACKAGES = ("mesa-vulkan-drivers", "libdrm2", "libdrm-amdgpu1")
#: libraries loaded before the driver so that it finds the unpacked versions, not the system's older ones
PRELOADED_LIBRARIES = ("libdrm.so.2", "libdrm_amdgpu.so.1")
ICD_NAME = "lvp_icd.json"
LIBRARY_DIR = Path("usr/lib/x86_64-linux-gnu")
NVIDIA_ICDS = ("/usr/share/vulkan/icd.d/nvidia_icd.json", "/etc/vulkan/icd.d/nvidia_icd.json")


class SoftwareVulkanError(RuntimeError):
    """The software driver could not be fetched or unpacked (the message says which step and why)."""


def default_cache_dir() -> Path:
    """``$SB3_HJSAFE_VULKAN_DIR``, else ``$XDG_CACHE_HOME/sb3_hjsafe/lavapipe`` (``~/.cache`` by default)."""
    if os.environ.get("SB3_HJSAFE_VULKAN_DIR"):
        return Path(os.environ["SB3_HJSAFE_VULKAN_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "sb3_hjsafe" / "lavapipe"


def icd_file(cache_dir: Path | None = None) -> Path:
    return Path(cache_dir or default_cache_dir()) / ICD_NAME


def is_installed(cache_dir: Path | None = None) -> bool:
    """Whether ``cache_dir`` holds an unpacked driver and its ICD file."""
    root = Path(cache_dir or default_cache_dir())
    return icd_file(root).is_file() and (root / LIBRARY_DIR / "libvulkan_lvp.so").is_file()


def debian_source(sources_dir: Path = Path("/etc/apt")) -> tuple[str, str, str]:
    """The machine's own Debian source: ``(uri, codename, keyring)``, read from its apt configuration.

    Both formats are read: deb822 ``sources.list.d/*.sources`` and one-line ``sources.list`` entries. The entry whose
    suites include the release codename (``/etc/os-release``) is used, so security mirrors are skipped.
    """
    codename = _release_codename()
    for uri, suites, keyring in _source_entries(sources_dir):
        if codename in suites:
            return uri, codename, keyring
    raise SoftwareVulkanError(
        f"no apt source under {sources_dir} lists the release {codename!r}: this set-up needs a Debian machine "
        "with its package source configured (or a GPU, which needs none of this)"
    )


def _release_codename() -> str:
    try:
        text = Path("/etc/os-release").read_text()
    except OSError as error:
        raise SoftwareVulkanError(f"cannot read /etc/os-release: {error}") from error
    fields = dict(line.split("=", 1) for line in text.splitlines() if "=" in line)
    codename = fields.get("VERSION_CODENAME", "").strip('"')
    if fields.get("ID", "").strip('"') != "debian" or not codename:
        raise SoftwareVulkanError(
            f"this set-up unpacks Debian packages; this machine is {fields.get('PRETTY_NAME', 'unknown')!r}. "
            "Install a Vulkan driver with the system's own tools instead (Mesa >= 24's lavapipe works)"
        )
    return codename


def _source_entries(sources_dir: Path) -> list[tuple[str, list[str], str]]:
    entries: list[tuple[str, list[str], str]] = []
    for path in sorted((sources_dir / "sources.list.d").glob("*.sources")):
        for stanza in path.read_text().split("\n\n"):
            fields: dict[str, str] = {}
            for line in stanza.splitlines():
                if ":" in line and not line.lstrip().startswith("#"):
                    key, value = line.split(":", 1)
                    fields[key.strip().lower()] = value.strip()
            if "deb" in fields.get("types", "").split() and fields.get("uris"):
                keyring = fields.get("signed-by", "/usr/share/keyrings/debian-archive-keyring.gpg")
                entries.append((fields["uris"].split()[0], fields.get("suites", "").split(), keyring))
    one_line = sources_dir / "sources.list"
    if one_line.is_file():
        for line in one_line.read_text().splitlines():
            words = line.split("#", 1)[0].split()
            if len(words) >= 3 and words[0] == "deb":
                words = [w for w in words[1:] if not w.startswith("[")]
                entries.append((words[0], [words[1]], "/usr/share/keyrings/debian-archive-keyring.gpg"))
    return entries


def install(cache_dir: Path | None = None, quiet: bool = False) -> Path:
    """Fetch and unpack Mesa's lavapipe from the backports suite into ``cache_dir``; return the ICD file.

    Idempotent: an installed cache is returned as is. The unpacking happens in a sibling folder renamed into place
    at the end, so an interrupted run leaves no half-filled cache.
    """
    root = Path(cache_dir or default_cache_dir())
    if is_installed(root):
        return icd_file(root)
    for tool in ("apt-get", "dpkg-deb"):
        if shutil.which(tool) is None:
            raise SoftwareVulkanError(f"{tool!r} not found: this set-up needs Debian's apt and dpkg tools")
    uri, codename, keyring = debian_source()
    root.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=root.parent, prefix=f".{root.name}-") as staging_name:
        staging = Path(staging_name)
        apt_options = _private_apt(staging / "apt", uri, codename, keyring)
        _run(["apt-get", *apt_options, "update"], "reading the package lists", quiet)
        downloads = staging / "debs"
        downloads.mkdir()
        wanted = [f"{package}/{codename}-backports" for package in PACKAGES]
        _run(["apt-get", *apt_options, "download", *wanted], f"downloading {', '.join(wanted)}", quiet, cwd=downloads)
        unpacked = staging / "root"
        for deb in sorted(downloads.glob("*.deb")):
            _run(["dpkg-deb", "-x", str(deb), str(unpacked)], f"unpacking {deb.name}", quiet)
        driver = unpacked / LIBRARY_DIR / "libvulkan_lvp.so"
        if not driver.is_file():
            raise SoftwareVulkanError(f"the unpacked packages hold no {LIBRARY_DIR / 'libvulkan_lvp.so'}")
        api_version = json.loads((unpacked / "usr/share/vulkan/icd.d" / ICD_NAME).read_text())["ICD"]["api_version"]
        # the ICD names the library by its final path, after the rename below
        icd = {
            "file_format_version": "1.0.0",
            "ICD": {"library_path": str(root / LIBRARY_DIR / driver.name), "api_version": api_version},
        }
        (unpacked / ICD_NAME).write_text(json.dumps(icd, indent=2) + "\n")
        if root.exists():  # a cache left without its ICD file: replaced whole
            shutil.rmtree(root)
        unpacked.rename(root)
    return icd_file(root)


def _private_apt(folder: Path, uri: str, codename: str, keyring: str) -> list[str]:
    """apt options that read and write only ``folder``: the system's lists and sources stay untouched."""
    (folder / "lists" / "partial").mkdir(parents=True)
    (folder / "cache" / "archives" / "partial").mkdir(parents=True)
    (folder / "sources").mkdir()
    (folder / "sources" / "backports.sources").write_text(
        f"Types: deb\nURIs: {uri}\nSuites: {codename} {codename}-backports\nComponents: main\nSigned-By: {keyring}\n"
    )
    return [
        f"-oDir::State::Lists={folder / 'lists'}",
        f"-oDir::Cache={folder / 'cache'}",
        f"-oDir::Etc::SourceParts={folder / 'sources'}",
        "-oDir::Etc::SourceList=/dev/null",
        "-oAPT::Sandbox::User=root",  # the downloads go to a folder the '_apt' user cannot write
        "-qq",
    ]


def _run(command: list[str], what: str, quiet: bool, cwd: Path | None = None) -> None:
    if not quiet:
        print(f"software Vulkan: {what}", file=sys.stderr)
    done = subprocess.run(command, cwd=cwd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SoftwareVulkanError(
            f"{what} failed ({' '.join(command[:1])} exit {done.returncode}): {done.stderr.strip()[-500:]}"
        )


def environment(cache_dir: Path | None = None) -> dict[str, str]:
    """The variables that point a new process at the unpacked driver (:func:`activate` works in-process instead).

    ``LD_LIBRARY_PATH`` holds the driver's folder alone: prepend it to a value already set.
    """
    root = Path(cache_dir or default_cache_dir())
    return {"VK_ICD_FILENAMES": str(icd_file(root)), "LD_LIBRARY_PATH": str(root / LIBRARY_DIR)}


def activate(cache_dir: Path | None = None) -> None:
    """Use the unpacked driver in this process: set ``VK_ICD_FILENAMES`` and load its libdrm ahead of the system's.

    Must run before SAPIEN opens its first render device (importing SAPIEN opens none); the dynamic loader reads
    ``LD_LIBRARY_PATH`` only at start-up, so the libraries the driver needs are loaded here by path instead.
    """
    root = Path(cache_dir or default_cache_dir())
    if not is_installed(root):
        raise SoftwareVulkanError(f"no software Vulkan driver in {root}: run python -m sb3_hjsafe.envs.software_vulkan")
    for name in PRELOADED_LIBRARIES:
        ctypes.CDLL(str(root / LIBRARY_DIR / name), mode=ctypes.RTLD_GLOBAL)
    os.environ["VK_ICD_FILENAMES"] = str(icd_file(root))


def has_gpu_driver() -> bool:
    """Whether a Vulkan driver is already chosen (``VK_ICD_FILENAMES``) or an NVIDIA one is installed."""
    return bool(os.environ.get("VK_ICD_FILENAMES")) or any(Path(path).is_file() for path in NVIDIA_ICDS)


def auto_activate(cache_dir: Path | None = None) -> bool:
    """Activate the cached software driver where no other driver is set up; return whether it was activated."""
    if has_gpu_driver() or not is_installed(cache_dir):
        return False
    activate(cache_dir)
    return True


def check(timeout_s: float = 120.0) -> tuple[bool, str]:
    """Whether SAPIEN can open a Vulkan device here, tried in a fresh process (a failing driver can abort one).

    :return: ``(works, reason)``; ``reason`` is a one-line explanation when it does not.
    """
    code = (
        "from sb3_hjsafe.envs.software_vulkan import auto_activate; auto_activate(); "
        "import sapien; sapien.render.RenderSystem('cpu')"
    )
    try:
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired:
        return False, f"opening a Vulkan device took over {timeout_s:.0f} s"
    if done.returncode == 0:
        return True, ""
    lines = [line for line in done.stderr.strip().splitlines() if line.strip()]
    return False, lines[-1] if lines else f"exit {done.returncode}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_hjsafe.envs.software_vulkan",
        description="Fetch Mesa's software Vulkan driver (lavapipe) into a cache folder and print the shell variables "
        "that use it.",
    )
    parser.add_argument("--cache-dir", type=Path, default=None, help=f"where to unpack it (default {default_cache_dir()})")
    parser.add_argument("--check", action="store_true", help="then open a Vulkan device with SAPIEN to check that it works")
    args = parser.parse_args(argv)
    try:
        install(args.cache_dir)
    except SoftwareVulkanError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    variables = environment(args.cache_dir)
    print(f"export VK_ICD_FILENAMES={variables['VK_ICD_FILENAMES']}")
    print(f"export LD_LIBRARY_PATH={variables['LD_LIBRARY_PATH']}${{LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}}")
    if args.check:
        if args.cache_dir is not None:
            os.environ["SB3_HJSAFE_VULKAN_DIR"] = str(args.cache_dir)
        works, reason = check()
        print(
            "software Vulkan: " + ("SAPIEN opened a device" if works else f"SAPIEN could not open a device: {reason}"),
            file=sys.stderr,
        )
        return 0 if works else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
