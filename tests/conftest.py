import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch as th

import sb3_hjsafe  # noqa: F401  (registers the environments)

th.set_num_threads(2)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests marked ``vulkan`` need a Vulkan device for ManiSkill's renderer: where none is set up, fetch the software
    driver (once; cached), and skip them with the reason where it still does not work."""
    needing = [item for item in items if item.get_closest_marker("vulkan")]
    if not needing:
        return
    from sb3_hjsafe.envs import software_vulkan

    reason = ""
    try:
        import mani_skill  # noqa: F401
    except ImportError:
        reason = "ManiSkill is not installed (pip install 'sb3-hjsafe[maniskill]')"
    if not reason and not software_vulkan.has_gpu_driver():
        try:
            software_vulkan.install(quiet=True)
        except software_vulkan.SoftwareVulkanError as error:
            reason = f"no Vulkan device and the software driver could not be fetched: {error}"
    if not reason:
        works, why = software_vulkan.check()
        reason = "" if works else f"SAPIEN cannot open a Vulkan device: {why}"
    if reason:
        skip = pytest.mark.skip(reason=reason.splitlines()[0])
        for item in needing:
            item.add_marker(skip)


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a test module: tiny models gain nothing from a second thread, and OpenMP threads
    waiting for a busy core cost seconds a call."""
    before = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(before)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
