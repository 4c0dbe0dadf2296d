"""docs/guide/your_env.md, run as written: its files, its Python blocks in order, its ``sb3-hjsafe`` commands.

The only changes are fewer steps and episodes (:data:`SHORTER`); each must match the page, so that the page and
this test cannot drift apart silently.
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from sb3_hjsafe.cli import main

pytest.importorskip("minigrid")

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "guide" / "your_env.md"
BLOCK = re.compile(r"```(?P<lang>\w+)(?: title=\"(?P<title>[^\"]+)\")?\n(?P<body>.*?)```", re.DOTALL)
#: guide text -> what the test runs instead (each must occur in the guide)
SHORTER = {
    "--n-timesteps 50000": "--n-timesteps 300 --hyperparams learning_starts=250 buffer_size=1000",
    "critic.learn(50_000, progress_bar=True)": "critic.learn(300)",
    "buffer_size=100_000, learning_starts=2_000": "buffer_size=1_000, learning_starts=250",
    "agent.learn(100_000)": "agent.learn(512)",
    "--tau auto --episodes 100": "--tau auto --episodes 2 --max-steps 10",
    'failure_key="cost")': 'failure_key="cost", max_steps=10)',
    "n_episodes=100": "n_episodes=2",
    "--video lava.gif": "--video lava.gif --episodes 1 --max-steps 10",
}


def shortened(text: str) -> str:
    for long, short in SHORTER.items():
        assert long in text, f"the guide no longer holds {long!r}: update SHORTER"
        text = text.replace(long, short)
    return text


def test_the_guide_runs_as_written(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    namespace: dict = {"__name__": "guide"}
    commands = 0
    for block in BLOCK.finditer(shortened(GUIDE.read_text())):
        lang, title, body = block["lang"], block["title"], block["body"]
        if lang == "python" and title:
            (tmp_path / title).write_text(body)
        elif lang == "python":
            exec(compile(body, str(GUIDE), "exec"), namespace)
        elif lang == "bash":
            for line in body.strip().splitlines():
                argv = shlex.split(line)
                assert argv[0] == "sb3-hjsafe", line
                assert main(argv[1:]) == 0, (line, capsys.readouterr().err)
                commands += 1
    assert commands == 5
    config = (tmp_path / "lava.yml").read_text()
    assert "--algo hjdqn" in config and "margin: cost" in config and "policy: CnnPolicy" in config
    report = json.loads((tmp_path / "runs" / "lava" / "evaluation_sampled.json").read_text())
    assert report["nominal_mode"] == "sampled" and report["failure_key"] == "cost"
    assert (tmp_path / "lava.gif").stat().st_size > 0 and (tmp_path / "lava_shield.onnx").stat().st_size > 0
    assert namespace["report"]["shielded"]["n_episodes"] == 2
    assert (tmp_path / "lava_critic.zip").is_file() and (tmp_path / "ppo_lava.zip").is_file()
