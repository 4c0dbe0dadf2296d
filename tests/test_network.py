"""Real downloads from the model hubs (marker ``network``; skipped offline, and deselected by ``make test``).

The default test run never downloads: these check the official sources themselves where a network is there.
"""

import os
import socket

import pytest
import torch as th

from sb3_hjsafe.backbones import make_backbone


def _reachable(host: str) -> bool:
    if os.environ.get("HF_HUB_OFFLINE", "0") not in ("", "0"):
        return False
    try:
        socket.create_connection((host, 443), timeout=3).close()
        return True
    except OSError:
        return False


pytestmark = pytest.mark.network


@pytest.mark.skipif(not _reachable("dl.fbaipublicfiles.com"), reason="no network to dl.fbaipublicfiles.com")
def test_the_official_dinov2_small_checkpoint_downloads_and_loads_strictly():
    backbone = make_backbone("dinov2_cls", size="S", pretrained=True, image_size=112)
    tokens = backbone(th.full((1, 3, 64, 64), 128, dtype=th.uint8))
    assert tokens.shape == (1, 1, 384) and th.isfinite(tokens).all()


@pytest.mark.skipif(not _reachable("huggingface.co"), reason="no network to huggingface.co")
def test_the_hugging_face_dinov2_small_checkpoint_gives_the_official_features():
    hub = make_backbone("dinov2_cls", size="S", weights="hf", image_size=112)
    images = th.randint(0, 256, (2, 3, 64, 64), dtype=th.uint8)
    assert th.allclose(hub(images), make_backbone("dinov2_cls", size="S", weights="timm", image_size=112)(images), atol=1e-3)
