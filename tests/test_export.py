import json
import os

import pytest
import torch
from helpers import GLOBAL_TARGETS, TinyAlternating, randomize_
from torch.testing import assert_close

import primeify
from primeify import ArtifactError
from primeify.model.export import CONFIG_NAME, WEIGHTS_NAME

CONFIG = {"targets": GLOBAL_TARGETS, "tau_low": 0.02, "tau_high": 0.1}


def trained(seed=0):
    torch.manual_seed(seed)
    model = primeify.wrap(TinyAlternating().eval(), "generic", config=CONFIG)
    for layer in primeify.prime_layers(model).values():
        randomize_(layer.router, seed=1), randomize_(layer.surrogate, seed=2)
    return model


def fresh(seed=0):
    torch.manual_seed(seed)
    return TinyAlternating().eval()


def test_save_then_wrap_with_artifact_reproduces_the_routed_model(tmp_path):
    model = trained()
    primeify.set_policy(model, "routed")
    x = torch.randn(2, 2, 9, 32)
    with torch.no_grad():
        expected = model(x)
    primeify.save(model, tmp_path / "art", summary={"steps": 3})
    meta = json.loads((tmp_path / "art" / CONFIG_NAME).read_text())
    assert meta["backbone"] == "generic" and meta["targets"] == ["blocks.1.attn", "blocks.3.attn"]
    assert meta["thresholds"]["blocks.1.attn"] == {"tau_low": 0.02, "tau_high": 0.1}
    restored = primeify.wrap(fresh(), artifact=tmp_path / "art")
    assert all(layer.policy.name == "routed" for layer in primeify.prime_layers(restored).values())
    with torch.no_grad():
        assert_close(restored(x), expected, atol=1e-6, rtol=0)
    # primeify.load into a wrapped model gives the same
    again = primeify.wrap(fresh(), "generic", config=CONFIG)
    primeify.load(again, tmp_path / "art")
    with torch.no_grad():
        assert_close(again(x), expected, atol=1e-6, rtol=0)


def test_artifact_holds_only_new_weights(tmp_path):
    from safetensors.torch import load_file

    primeify.save(trained(), tmp_path)
    keys = load_file(tmp_path / WEIGHTS_NAME).keys()
    assert keys and all(".router." in k or ".surrogate." in k for k in keys)


def test_artifact_for_other_base_weights_is_refused_without_changing_the_model(tmp_path):
    primeify.save(trained(), tmp_path)
    other = fresh(seed=9)
    with pytest.raises(ArtifactError, match="other base weights"):
        primeify.wrap(other, artifact=tmp_path)
    assert not primeify.prime_layers(other)


def test_missing_corrupt_and_mismatched_artifacts(tmp_path):
    with pytest.raises(ArtifactError, match="is missing"):
        primeify.wrap(fresh(), artifact=tmp_path / "nothing")
    primeify.save(trained(), tmp_path)
    (tmp_path / WEIGHTS_NAME).write_bytes(b"not a safetensors file")
    with pytest.raises(ArtifactError, match="corrupt"):
        primeify.wrap(fresh(), artifact=tmp_path)
    primeify.save(trained(), tmp_path)
    (tmp_path / CONFIG_NAME).write_text("{ broken")
    with pytest.raises(ArtifactError, match="corrupt"):
        primeify.wrap(fresh(), artifact=tmp_path)
    primeify.save(trained(), tmp_path)
    meta = json.loads((tmp_path / CONFIG_NAME).read_text())
    meta["targets"] = ["blocks.1.attn"]
    (tmp_path / CONFIG_NAME).write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="targets do not match"):
        primeify.load(primeify.wrap(fresh(), "generic", config=CONFIG), tmp_path)


def test_artifact_files_follow_the_umask_like_the_rest_of_the_folder(tmp_path):
    old = os.umask(0o027)
    try:
        primeify.save(trained(), tmp_path / "art")
        (tmp_path / "art" / "summary.json").write_text("{}")  # as convert writes it beside the artifact
    finally:
        os.umask(old)
    modes = {f.name: oct(f.stat().st_mode & 0o777) for f in (tmp_path / "art").iterdir()}
    assert modes == {CONFIG_NAME: "0o640", WEIGHTS_NAME: "0o640", "summary.json": "0o640"}
