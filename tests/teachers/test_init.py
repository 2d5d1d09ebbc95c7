"""`train.init`: a teacher run that starts from another trained teacher's weights instead of its seed's."""

import json
import sys

import pytest
from helpers import kill_at_checkpoint
from safetensors.torch import load_file
from torch.testing import assert_close

from primeify.cli import main

TINY = ["model.embed_dim=32", "model.num_heads=2", "model.depth=1", "data.height=28", "data.width=28",
        "data.min_views=2", "data.max_views=3", "data.held_out_scenes=1", "train.warmup_steps=2",
        "train.checkpoint_every=2", "train.log_every=1", "camera_phase.steps=0"]


def train(out, *extra, backbone="vggt"):
    assert main(["teacher", "train", "--backbone", backbone, "--out", str(out), *TINY, *extra]) == 0


def assert_same(a, b):
    assert a.keys() == b.keys() and a
    for key in a:
        assert_close(a[key], b[key], atol=0, rtol=0, msg=key)


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    """A trained tiny teacher to start from."""
    out = tmp_path_factory.mktemp("first")
    train(out, "train.steps=4")
    return out


def test_a_run_at_lr_0_from_a_teacher_keeps_its_weights_and_names_it(first, tmp_path):
    out = tmp_path / "second"
    train(out, "train.steps=2", "train.lr=0", f"train.init={first}", "data.seed=2")
    assert_same(load_file(out / "model.safetensors"), load_file(first / "model.safetensors"))
    seeded = tmp_path / "seeded"
    train(seeded, "train.steps=2", "train.lr=0", "data.seed=2")  # without init: the seed's random weights
    key = "aggregator.global_blocks.0.attn.qkv.weight"
    assert (load_file(seeded / "model.safetensors")[key] - load_file(out / "model.safetensors")[key]).abs().max() > 1e-3
    card, before = (json.loads((d / "card.json").read_text()) for d in (out, first))
    tensors = len(before["weights"]["tensors"])
    assert card["training"]["init"] == {"path": str(first), "name": "vggt-s", "backbone": "vggt",
                                        "sha256": before["weights"]["sha256"], "command": before["training"]["command"],
                                        "tensors": f"{tensors} of {tensors}"}
    assert f"train.init={first}" in card["training"]["command"]  # the command reproduces the run from that teacher
    third = tmp_path / "third"  # a run from that second teacher holds the whole chain
    train(third, "train.steps=2", "train.lr=0", f"train.init={out}")
    chain = json.loads((third / "card.json").read_text())["training"]["init"]
    assert chain["path"] == str(out) and chain["init"] == card["training"]["init"]


def test_training_from_a_teacher_moves_on_from_its_weights(first, tmp_path):
    out = tmp_path / "second"
    train(out, "train.steps=2", f"train.init={first}")
    start, end = load_file(first / "model.safetensors"), load_file(out / "model.safetensors")
    moved = max(float((end[k].float() - start[k].float()).abs().max()) for k in start)
    # two AdamW steps at lr <= 1e-3 move a weight by at most about 2e-3: it went on from the teacher, not from scratch
    assert 0 < moved < 5e-3


def test_a_teacher_of_another_architecture_or_backbone_is_refused_before_anything_is_written(first, tmp_path, capsys):
    out = tmp_path / "wider"
    assert main(["teacher", "train", "--backbone", "vggt", "--out", str(out), *TINY, "model.embed_dim=48",
                 f"train.init={first}"]) == 2
    err = capsys.readouterr().err
    assert "train.init" in err and "model.embed_dim: 32 there, 48 here" in err
    assert not out.exists()
    assert main(["teacher", "train", "--backbone", "pi3", "--out", str(out), *TINY, f"train.init={first}"]) == 2
    assert "holds a vggt teacher" in capsys.readouterr().err and not out.exists()
    assert main(["teacher", "train", "--backbone", "vggt", "--out", str(out), *TINY,
                 f"train.init={tmp_path / 'nothing'}"]) == 2
    assert "not a primeify teacher folder" in capsys.readouterr().err and not out.exists()


def test_a_shipped_teacher_s_name_starts_a_run_from_it(tmp_path, capsys):
    out = tmp_path / "run"
    # pi3-s is found by its name: the tiny model does not fit it, and is refused naming pi3-s's architecture
    assert main(["teacher", "train", "--backbone", "vggt", "--out", str(out), *TINY, "train.init=pi3-s"]) == 2
    assert "model.embed_dim: 192 there, 32 here" in capsys.readouterr().err and not out.exists()
    assert main(["teacher", "train", "--backbone", "vggt", "--out", str(out), *TINY, "train.init=pi3-xl"]) == 2
    err = capsys.readouterr().err
    assert "'pi3-xl' is neither a teacher folder nor the name of a shipped teacher (vggt-s, pi3-s)" in err
    assert not out.exists()


@pytest.mark.slow
def test_resume_after_sigkill_from_a_teacher_gives_the_same_weights(first, tmp_path):
    run = ["teacher", "train", "--backbone", "vggt", *TINY, "train.steps=16", f"train.init={first}"]
    reference = tmp_path / "whole"
    assert main([*run[:4], "--out", str(reference), *run[4:]]) == 0
    out = tmp_path / "killed"
    kill_at_checkpoint([sys.executable, "-m", "primeify", *run[:4], "--out", str(out), *run[4:]], out, 4)
    assert main([*run[:4], "--out", str(out), "--resume"]) == 0
    assert (out / "model.safetensors").read_bytes() == (reference / "model.safetensors").read_bytes()
    assert json.loads((out / "card.json").read_text())["training"]["init"]["path"] == str(first)
