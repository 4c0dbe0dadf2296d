"""BackboneSpec: the one identity of a backbone (build, describe, compare, verify), saved as a plain mapping."""

import json

import pytest
import torch as th

from sb3_hjsafe.backbones import make_backbone
from sb3_hjsafe.backbones.spec import BackboneSpec
from sb3_hjsafe.backbones.weights import state_sha256

TINY = {"size": "tiny", "image_size": 32}


def tiny(seed=0, **kwargs):
    th.manual_seed(seed)
    return make_backbone("scratch_cnn", **{**TINY, **kwargs})


def test_a_spec_describes_the_module_it_was_made_of():
    module = tiny()
    spec = BackboneSpec.of(module, {**TINY, "pretrained": False}, finetune=True)
    assert (spec.name, spec.size, spec.image_size, spec.embed_dim, spec.n_tokens) == ("scratch_cnn", "tiny", 32, 16, 1)
    assert spec.builder_kwargs == {} and spec.sha256 == state_sha256(module.state_dict()) and spec.finetune
    assert spec.describe() == "fine-tuned scratch_cnn (size 'tiny', 32 px, weights: random initialisation)"
    assert BackboneSpec.of(module, {"weights": "/tmp/w.pth"}).weights == "file '/tmp/w.pth'"
    assert BackboneSpec.of(module, weights="trained with the world model").weights == "trained with the world model"


def test_a_spec_reads_as_the_mapping_it_is_saved_as():
    spec = BackboneSpec.of(tiny(), TINY)
    saved = json.loads(json.dumps(spec.to_dict()))
    assert BackboneSpec.from_dict(saved) == spec and dict(spec) == spec.to_dict()
    assert spec["sha256"] == spec.sha256 and spec.get("latent_dtype") is None and len(spec) == len(saved)
    with pytest.raises(KeyError):
        spec["nope"]
    with pytest.raises(ValueError, match=r"needs the fields \['sha256'\]"):
        BackboneSpec.from_dict({key: value for key, value in saved.items() if key != "sha256"})
    with pytest.raises(TypeError, match="a mapping of its fields, got list"):
        BackboneSpec.from_dict([])


def test_differences_name_each_field_and_the_checksum_only_when_asked():
    spec = BackboneSpec.of(tiny(seed=0), TINY)
    other = BackboneSpec.of(tiny(seed=1), TINY)  # another random init: the same architecture, other weights
    assert spec.differences(other, weights=False) == []
    assert spec.differences(other, weights=True) == [f"sha256: {spec.sha256!r} vs {other.sha256!r}"]
    assert spec.differences(other.replace(image_size=64, n_tokens=2), weights=False) == [
        "image_size: 32 vs 64",
        "n_tokens: 1 vs 2",
    ]
    assert spec.differences({"name": "scratch_cnn"}, weights=False, fields=("name", "size")) == ["size: 'tiny' vs None"]


def test_build_rebuilds_the_architecture_and_verify_checks_the_loaded_weights():
    module = tiny(seed=3)
    spec = BackboneSpec.of(module, TINY)
    rebuilt = spec.build()
    assert BackboneSpec.of(rebuilt, TINY).differences(spec, weights=False) == []
    with pytest.raises(ValueError, match=r"the backbone weights in model\.zip do not match the checksum .*corrupt"):
        spec.verify(rebuilt, "model.zip")  # random weights, not the saved ones
    rebuilt.load_state_dict(module.state_dict())
    spec.verify(rebuilt, "model.zip")
    with th.no_grad():
        next(rebuilt.parameters()).add_(1e-3)
    with pytest.raises(ValueError, match="do not match the checksum"):
        spec.verify(rebuilt, "model.zip")
    assert spec.with_weights_of(rebuilt).sha256 == state_sha256(rebuilt.state_dict())


def test_a_spec_refuses_what_is_not_a_registry_backbone():
    with pytest.raises(TypeError, match=r"describes a sb3_hjsafe\.backbones\.Backbone, got Linear"):
        BackboneSpec.of(th.nn.Linear(2, 2))
