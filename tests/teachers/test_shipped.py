"""The shipped trained teachers: they load, match their cards, and clearly do geometry on held-out scenes."""

import json

import pytest

from primeify.adapters import get_adapter
from primeify.cli import main
from primeify.teachers import evaluate_teacher, load_teacher, pretrained, read_card, shipped_teacher_dir, teacher_config
from primeify.teachers.config import saved_teacher_config

BACKBONES = ["vggt", "pi3"]


@pytest.mark.parametrize("backbone", BACKBONES)
def test_the_shipped_teacher_reaches_its_card_and_the_accuracy_floors(backbone):
    model, card = load_teacher(shipped_teacher_dir(backbone), backbone)
    assert card["weights"]["bytes"] <= 25 * 2**20
    report = evaluate_teacher(get_adapter(backbone), model, card["config"]["data"], views=(8,))
    teacher, baseline = report["views"]["8"]["teacher"], report["views"]["8"]["baseline"]
    # deterministic: the card's own numbers. Pose scores count view pairs within a threshold, and another CPU's
    # kernels may move a pair's error across one: one pair of all the scenes' may flip
    pair = 1 / (card["config"]["data"]["held_out_scenes"] * (8 * 7 // 2))  # 28 view pairs per 8-view scene
    for key, value in card["accuracy"]["views"]["8"]["teacher"].items():
        assert teacher[key] == pytest.approx(value, abs=1.01 * pair if key.endswith("@30") else 1e-4), key
    # it does geometry, better than the trivial baselines on every metric ...
    assert teacher["abs_rel_seq"] <= 0.85 * baseline["abs_rel_seq"] and teacher["delta_seq"] >= 1.3 * baseline["delta_seq"]
    assert teacher["auc@30"] >= 0.05 and baseline["auc@30"] == 0.0 and teacher["cd"] <= 0.6 * baseline["cd"]
    # ... and at the floors the teachers are meant to reach: AUC@30 >= 0.40 and AbsRel at most a third of the baseline's
    assert teacher["auc@30"] >= 0.40 and teacher["abs_rel_seq"] <= baseline["abs_rel_seq"] / 3
    assert card["attention"]["selective_share"] > 0.1  # the router has heads to find


@pytest.mark.parametrize("backbone", BACKBONES)
def test_the_card_s_command_trains_the_shipped_teacher_from_the_default_one(backbone):
    # the card's command gives its configuration; its chain of train.init records (each teacher's command, backbone
    # and SHA-256) ends at `primeify teacher train --backbone B` with no overrides, or at a shipped teacher's card
    card = read_card(shipped_teacher_dir(backbone))
    link, source = card["training"], backbone
    prefix = f"primeify teacher train --backbone {backbone} --out DIR"
    assert saved_teacher_config(card["config"]) == teacher_config(backbone, link["command"].removeprefix(prefix).split())
    while True:
        command, init = link["command"], link.get("init")
        prefix = f"primeify teacher train --backbone {source} --out DIR"
        assert command.startswith(prefix) and (init is None) == (command == prefix)
        teacher_config(source, command.removeprefix(prefix).split())  # every command of the chain is valid
        if init is None:
            break
        assert f"train.init={init['path']}" in command and len(init["sha256"]) == 64
        shipped = read_card(shipped_teacher_dir(init["backbone"]))
        if init["sha256"] == shipped["weights"]["sha256"]:  # a shipped teacher: its own card goes on with the chain
            assert init["command"] == shipped["training"]["command"]
            break
        link, source = init, init["backbone"]


def test_held_out_scenes_are_not_training_scenes():
    for backbone in BACKBONES:
        data = load_teacher(shipped_teacher_dir(backbone))[1]["config"]["data"]
        assert data["held_out_seed"] != data["seed"]


def test_pretrained_and_eval_without_an_artifact_use_the_shipped_teacher(capsys):
    assert pretrained("pi3").decoder is not None
    assert main(["eval", "--backbone", "vggt", "--views", "4", "--samples", "1", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["teacher"].startswith("trained synthetic teacher vggt-s")
    assert set(report["views"]["4"]) == {"teacher", "baseline"}


def test_a_backbone_without_a_trained_teacher_says_it_runs_on_random_weights(capsys):
    assert main(["inspect", "--backbone", "vggt-omega", "--json"]) == 0
    assert "random-weight" in json.loads(capsys.readouterr().out)["model"]
    with pytest.raises(SystemExit) as info:
        main(["eval", "--backbone", "da3"])
    assert info.value.code == 2 and "no trained da3 teacher ships with primeify" in capsys.readouterr().err
