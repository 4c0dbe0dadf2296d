"""Learning tests: an image-based HJ filter really lowers violations. Long, hence marked ``expensive``."""

import pytest

from sb3_hjsafe.quickstart import run_quickstart


@pytest.mark.expensive
def test_hjdqn_filter_lowers_violations_on_dubins(tmp_path):
    results = run_quickstart(tmp_path, n_timesteps=40_000, n_episodes=20, progress_bar=False)
    shielded, unshielded = results["shielded"], results["unshielded"]
    assert unshielded["violations_per_episode"] > 2.0
    assert shielded["violations_per_episode"] < 0.5 * unshielded["violations_per_episode"]
    assert shielded["success_rate"] >= 0.8 * unshielded["success_rate"]
    assert results["brs_iou"] > 0.5
