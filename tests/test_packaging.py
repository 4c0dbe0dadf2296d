"""The wheel ships the hyperparameter files, and an installed (non-editable) copy trains with its default config.

The wheel is built from a copy of the sources (nothing is written into the checkout) without build isolation, so
no network is needed. The installed copy runs with ``python -S`` and an explicit ``PYTHONPATH`` of the install
folder and this environment's site-packages: ``-S`` skips the ``.pth`` files, so the editable install of the
checkout is not on the path, and the run happens in an empty folder.
"""

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from helpers import TINY_HJDQN, cli_overrides

ROOT = Path(__file__).resolve().parents[1]
#: what a wheel is built from
SOURCES = ("setup.py", "pyproject.toml", "README.md", "MANIFEST.in", "LICENSE", "sb3_hjsafe", "zoo_configs")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("wheel")
    source = work / "src"
    source.mkdir()
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(ROOT / name, source / name)
    command = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q"]
    subprocess.run([*command, "-w", str(work / "dist"), str(source)], check=True, capture_output=True, timeout=300)
    (built,) = (work / "dist").glob("sb3_hjsafe-*.whl")
    return built


def test_wheel_contains_every_zoo_config(wheel):
    shipped = {path.relative_to(ROOT / "zoo_configs").as_posix() for path in (ROOT / "zoo_configs").rglob("*.yml")}
    assert shipped, "no YAML file under zoo_configs/"
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = sorted(name for name in shipped if f"sb3_hjsafe/zoo_configs/{name}" not in names)
    assert not missing, f"the wheel lacks {missing}"
    assert any(name.endswith("/LICENSE") for name in names)


def test_installed_wheel_trains_with_the_default_config(wheel, tmp_path):
    site = tmp_path / "site"
    install = [sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "-q", "--target", str(site)]
    subprocess.run([*install, str(wheel)], check=True, capture_output=True, timeout=120)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    overrides = cli_overrides(TINY_HJDQN)
    argv = ["train", "--algo", "hjdqn", "--env", "sb3_hjsafe/DubinsCar-v0", "--n-timesteps", "120"]
    argv += ["--output", "run", "--hyperparams", *overrides]
    script = (
        "import sys\n"
        "from pathlib import Path\n"
        "import sb3_hjsafe\n"
        "from sb3_hjsafe.cli import main\n"
        "from sb3_hjsafe.zoo.config import config_dir\n"
        f"site = Path({str(site)!r})\n"
        "assert Path(sb3_hjsafe.__file__).is_relative_to(site), sb3_hjsafe.__file__\n"
        "assert config_dir() == site / 'sb3_hjsafe' / 'zoo_configs', config_dir()\n"
        f"sys.exit(main({argv!r}))\n"
    )
    path = os.pathsep.join([str(site), sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    env = {**os.environ, "PYTHONPATH": path, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-S", "-c", script], cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert (elsewhere / "run" / "model.zip").is_file()


def test_relative_config_paths_name_the_shipped_files_from_any_folder(tmp_path, monkeypatch):
    from sb3_hjsafe.zoo.config import config_dir, find_config

    monkeypatch.chdir(tmp_path)
    shipped = config_dir() / "dubins" / "hjdqn_dinov2_cls.yml"
    assert find_config("zoo_configs/dubins/hjdqn_dinov2_cls.yml") == shipped
    assert find_config("dubins/hjdqn_dinov2_cls.yml") == shipped
    (tmp_path / "dubins").mkdir()
    (tmp_path / "dubins" / "hjdqn_dinov2_cls.yml").write_text("default: {}\n")
    assert find_config("dubins/hjdqn_dinov2_cls.yml") == Path("dubins/hjdqn_dinov2_cls.yml")  # a local file wins
    with pytest.raises(FileNotFoundError, match=r"nor .* among the shipped configs"):
        find_config("dubins/no_such_file.yml")
