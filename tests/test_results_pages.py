"""The results pages' generated tables are what their results files give: a page that drifts from its JSON fails.

Each entry names a page, the results file its table is generated from, and the command that generates it
(``sb3-hjsafe report <results.json>``, the same function as below).
"""

import json
from pathlib import Path

import pytest

from sb3_hjsafe.grid.report import closed_loop_markdown, closed_loop_rows

ROOT = Path(__file__).resolve().parents[1]
#: page -> the grid results file whose closed-loop table it shows
GENERATED = {"docs/results/dubins.md": "benchmarks/results/dubins_pretrained.json"}


@pytest.mark.parametrize("page, results", list(GENERATED.items()))
def test_a_pages_generated_table_is_its_results_files(page, results):
    cells = json.loads((ROOT / results).read_text())["cells"]
    table = closed_loop_markdown(closed_loop_rows(cells))
    assert table in (ROOT / page).read_text(), f"{page}'s table differs from {results}: sb3-hjsafe report {results}"
    assert f"sb3-hjsafe report {results}" in (ROOT / page).read_text()  # the page names the command
