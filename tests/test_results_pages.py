"""The results pages' generated tables are what their results files give: a page that drifts from its JSON fails.

The tables and their files are listed in ``benchmarks/pages.py``; ``python -m benchmarks.pages`` (``make results``)
writes them.
"""

from __future__ import annotations

import pytest

from benchmarks.pages import ROOT, TABLES, Table


@pytest.mark.parametrize("table", TABLES, ids=lambda table: table.results.rsplit("/", 1)[-1])
def test_a_pages_generated_table_is_its_results_files(table: Table):
    text = (ROOT / table.page).read_text()
    assert table.section(text) == table.generated(), f"{table.page} differs from {table.results}: make results"


def test_a_stale_table_is_written_and_a_page_without_its_marker_is_named(tmp_path, monkeypatch):
    import benchmarks.pages as pages

    page = tmp_path / "docs" / "page.md"
    page.parent.mkdir()
    table = Table("docs/page.md", "benchmarks/results/highway_fast_preferred.json", pages.highway_fast)
    monkeypatch.setattr(pages, "ROOT", tmp_path)
    (tmp_path / "benchmarks" / "results").mkdir(parents=True)
    (tmp_path / table.results).write_text((ROOT / table.results).read_text())
    page.write_text(f"# A page\n\n{table.marker}\n| an old table |\n{pages.END}\n\nMore text.\n")
    assert table.write() and not table.write()  # written once, then already current
    text = page.read_text()
    assert "| seed0 | -2 | 0.14 | 25% |" in text and "| an old table |" not in text and text.endswith("More text.\n")
    page.write_text("# A page without its marker\n")
    with pytest.raises(ValueError, match="has no marker"):
        table.write()


def test_the_readmes_headline_numbers_are_those_of_the_results_files():
    import json

    readme = (ROOT / "README.md").read_text()
    fast = json.loads((ROOT / "benchmarks/results/highway_fast_preferred.json").read_text())["summary"]
    crashes, speed = fast["crashes_kept"], fast["speed_kept"]
    assert f"{crashes['mean']:.0%} ± {crashes['sd']:.0%} of its crashes at {speed['mean']:.0%} of its speed" in readme
    goal = json.loads((ROOT / "benchmarks/results/car_goal_filter_advantage_checkpoints.json").read_text())
    (group,) = goal["over_seeds"].values()
    violations, goals = group["kept_violations"], group["kept_goals"]
    kept = f"{violations['mean']:.0%} ± {violations['sd']:.0%} of the agent's violations"
    assert f"{kept} at {goals['mean']:.0%} ± {goals['sd']:.0%}" in readme


def test_the_readmes_pre_trained_numbers_are_those_of_the_dubins_grid():
    import json

    from sb3_hjsafe.grid.report import closed_loop_rows

    cells = json.loads((ROOT / "benchmarks/results/dubins_pretrained.json").read_text())["cells"]
    share = {(row["backbone"], row["training"]): row["share"] for row in closed_loop_rows(cells)}
    readme = (ROOT / "README.md").read_text()
    expected = f"DINOv2-S frozen {share['dinov2_cls', 'frozen']}, last block trained {share['dinov2_cls', 'partial']}"
    assert expected in readme
