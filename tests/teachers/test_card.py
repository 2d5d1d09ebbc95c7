"""A teacher folder loads only when its weights, card and model agree; each kind of damage is named."""

import json

import pytest
import torch
from torch.testing import assert_close

from primeify.adapters import get_adapter
from primeify.cli import main
from primeify.errors import TeacherError
from primeify.teachers.card import load_teacher, save_teacher
from primeify.teachers.config import build_model, teacher_config
from primeify.teachers.source import resolve_teacher

TINY = ["model.embed_dim=32", "model.num_heads=2", "model.depth=1", "data.height=28", "data.width=28"]


@pytest.fixture
def folder(tmp_path):
    cfg = teacher_config("vggt", TINY)
    model = build_model(cfg, seed=3)
    return save_teacher(model, cfg, tmp_path / "teacher", {"training": {"steps": 0}}), model


def test_a_saved_teacher_loads_back_with_its_float16_weights(folder):
    path, model = folder
    loaded, card = load_teacher(path, "vggt")
    assert card["weights"]["dtype"] == "float16" and card["name"] == "vggt-s"
    for key, value in model.state_dict().items():
        assert_close(loaded.state_dict()[key], value.half().float(), atol=0, rtol=0)
    model.load_state_dict({k: v.half().float() for k, v in model.state_dict().items()})
    images = torch.rand(1, 2, 3, 28, 28)
    with torch.no_grad():
        assert_close(loaded(images)["depth"], model(images)["depth"], atol=0, rtol=0)


def test_a_damaged_weights_file_is_refused_by_its_checksum(folder):
    path = folder[0] / "model.safetensors"
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(TeacherError, match="damaged or was replaced: its SHA-256"):
        load_teacher(folder[0])


def test_a_truncated_card_says_so(folder):
    card = folder[0] / "card.json"
    card.write_text(card.read_text()[:100])
    with pytest.raises(TeacherError, match="card.json is damaged"):
        load_teacher(folder[0])


def test_a_card_whose_tensors_differ_from_the_file_is_refused(folder):
    card_path = folder[0] / "card.json"
    card = json.loads(card_path.read_text())
    card["weights"]["tensors"]["aggregator.camera_token"] = [1, 2, 1, 64]
    card_path.write_text(json.dumps(card))
    with pytest.raises(TeacherError, match="does not match its card: tensors differ .aggregator.camera_token"):
        load_teacher(folder[0])


def test_a_teacher_of_another_backbone_is_refused_naming_the_right_one(folder, capsys):
    with pytest.raises(TeacherError, match="holds a vggt teacher .vggt-s., not a pi3 one; use --backbone vggt"):
        resolve_teacher(get_adapter("pi3"), folder[0])
    assert main(["inspect", "--backbone", "pi3", "--weights", str(folder[0])]) == 2
    assert "use --backbone vggt" in capsys.readouterr().err


def test_a_folder_without_a_card_is_not_taken_for_a_teacher(tmp_path):
    with pytest.raises(TeacherError, match="holds no card.json"):
        load_teacher(tmp_path)


def test_a_card_that_predates_a_model_option_builds_the_model_it_was_trained_as(tmp_path, monkeypatch):
    from primeify.pipeline.recipe import Field
    from primeify.teachers import config

    cfg = teacher_config("pi3", [*TINY, "model.stem_convs=1"])
    model = build_model(cfg, seed=3)
    save_teacher(model, cfg, tmp_path, {"training": {"steps": 0}})
    card_path = tmp_path / "card.json"
    card = json.loads(card_path.read_text())
    del card["config"]["model"]["stem_convs"]  # written before the option existed
    card_path.write_text(json.dumps(card))
    # whatever today's default, the card's model is the one-convolution stem its weights fit
    monkeypatch.setitem(config._MODEL["pi3"], "stem_convs", Field(int, 4, minimum=1))
    assert teacher_config("pi3")["model"]["stem_convs"] == 4
    loaded, _ = load_teacher(tmp_path, "pi3")
    assert len(loaded.encoder.patch_embed.blocks) == 0
