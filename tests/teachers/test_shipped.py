"""The shipped trained teachers: they load, match their cards, and clearly do geometry on held-out scenes."""

import json
from unittest import mock

import pytest
import torch

from primeify.adapters import get_adapter
from primeify.cli import main
from primeify.data import SyntheticScenes, synthetic
from primeify.teachers import evaluate_teacher, load_teacher, pretrained, read_card, shipped_teacher_dir, teacher_config
from primeify.teachers.config import saved_teacher_config
from primeify.teachers.trainer import total_steps, training_batch

BACKBONES = ["vggt", "pi3"]


@pytest.mark.slow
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


def training_configs(card: dict) -> list[dict]:
    """The configuration of every run that trained the weights of ``card``: its own, then its train.init chain's
    (a shipped teacher in the chain: its card's own chain)."""
    configs, link = [saved_teacher_config(card["config"])], card["training"]
    while (init := link.get("init")) is not None:
        shipped = read_card(shipped_teacher_dir(init["backbone"]))
        if init["sha256"] == shipped["weights"]["sha256"]:
            return configs + training_configs(shipped)
        prefix = f"primeify teacher train --backbone {init['backbone']} --out DIR"
        configs.append(teacher_config(init["backbone"], init["command"].removeprefix(prefix).split()))
        link = init
    return configs


def drawn_generators(draw, expected: int) -> set[int]:
    """The seeds of the generators that the scenes of ``draw()`` are drawn from, through SyntheticScenes as it is.

    A scene and its cameras come from its generator alone (`SyntheticScenes`), so two scenes are the same one
    exactly when their generators' seeds are. Geometry, cameras and rendering are stubbed out: only which scenes
    are drawn is computed (tens of thousands in a second)."""
    seeds: list[int] = []

    def scene(g, *args):
        seeds.append(g.initial_seed())

    def cameras(g, views, *args):
        return torch.zeros(views, 3, 3), torch.zeros(views, 3, 4)

    with mock.patch.object(synthetic, "sample_scene", scene), mock.patch.object(synthetic, "sample_cameras", cameras), \
            mock.patch.object(synthetic, "render", lambda *args: {k: torch.zeros(0) for k in ("images", "depth",
                                                                                            "world_points", "valid")}):
        draw()
    assert len(seeds) == expected  # every scene drawn went through the stub: none was missed
    return set(seeds)


def trained_generators(cfg: dict) -> set[int]:
    """The generators of the scenes that a run of ``cfg`` trains on, every step's, as `TeacherTrainer.fit` draws them."""
    data, phase, steps = cfg["data"], cfg["camera_phase"], total_steps(cfg)

    def run():
        for step in range(steps):
            training_batch(data, step, range(data["batch_size"]),
                           min(phase["max_views"], data["max_views"]) if step < phase["steps"] else None)

    return drawn_generators(run, steps * data["batch_size"])


def test_held_out_scenes_are_not_training_scenes():
    # the evaluation's scenes are none of those any training step of the shipped weights drew, in any run of the chain
    runs: dict[str, set[int]] = {}  # the vggt chain holds the pi3 teacher's runs
    for backbone in BACKBONES:
        card = read_card(shipped_teacher_dir(backbone))
        data, count = card["config"]["data"], card["config"]["data"]["held_out_scenes"]
        scenes = SyntheticScenes(count, 8, data["height"], data["width"], seed=data["held_out_seed"])  # as evaluated
        held_out = drawn_generators(lambda: [scenes[i] for i in range(count)], count)
        assert len(held_out) == count  # distinct scenes
        for cfg in training_configs(card):
            key = json.dumps(cfg, sort_keys=True)
            if key not in runs:
                runs[key] = trained_generators(cfg)
            assert not held_out & runs[key], (backbone, cfg["name"])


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
