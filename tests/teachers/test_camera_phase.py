"""The camera phase: camera loss alone on fewer views at its own schedule, then every loss from a fresh optimizer."""

import json
import math

import pytest
import torch
from torch.testing import assert_close

from primeify.distill.checkpoint import load_checkpoint
from primeify.pipeline.recipe import RecipeError
from primeify.teachers.config import build_model, teacher_config
from primeify.teachers.trainer import TeacherTrainer, total_steps, views_for_step

TINY = ["model.embed_dim=32", "model.num_heads=2", "model.depth=1", "data.height=28", "data.width=28",
        "data.min_views=2", "data.max_views=5", "train.lr=1e-3", "train.warmup_steps=2", "train.steps=4",
        "train.checkpoint_every=2", "train.keep_checkpoints=5", "train.log_every=1", "camera_phase.steps=4",
        "camera_phase.lr=3e-4", "camera_phase.warmup_steps=2", "camera_phase.max_views=2"]


class Stop(Exception):
    pass


def train(out, backbone="vggt", resume=False, stop_at=None, extra=()):
    cfg = teacher_config(backbone, [*TINY, *extra])
    model = build_model(cfg, seed=cfg["train"]["seed"])

    def on_step(step):
        if step == stop_at:
            raise Stop

    try:
        TeacherTrainer(model, cfg, out).fit(resume=resume, on_step=on_step)
    except Stop:
        pass
    return model.state_dict()


def log(out):
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def cosine(step, warmup, total, peak):
    return peak * min(1.0, (step + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(step, total) / total))


@pytest.mark.parametrize("backbone", ["vggt", "pi3"])
def test_the_phase_trains_the_camera_alone_on_its_views_then_every_loss(tmp_path, backbone):
    train(tmp_path, backbone)
    rows = log(tmp_path)
    weights = teacher_config(backbone)["loss"]
    kept = ["camera"] + (["points"] if backbone == "pi3" else [])  # Pi3's translations are read at its points' scale
    assert [r["step"] for r in rows] == list(range(1, 9))
    for row in rows[:4]:  # camera only, at most camera_phase.max_views views
        assert row["views"] == 2
        assert_close(row["total"], sum(weights[k] * row[k] for k in kept), rtol=1e-6, atol=0)
    assert all(abs(r["total"] - sum(weights[k] * r[k] for k in kept)) > 1e-4 for r in rows[4:])  # all count again
    # lr of step s is logged after its update: the scheduler has moved on to s + 1 (0-based)
    expected = [cosine(s, 2, 4, 3e-4) for s in range(1, 4)] + [cosine(s, 2, 4, 1e-3) for s in range(0, 4)]
    assert_close([r["lr"] for r in rows[:7]], expected, rtol=1e-6, atol=1e-12)


def test_a_run_stopped_at_the_phase_boundary_resumes_to_the_same_weights(tmp_path):
    reference = train(tmp_path / "whole")
    train(tmp_path / "stopped", stop_at=4)  # checkpoint-4 holds the camera phase's optimizer state
    resumed = train(tmp_path / "stopped", resume=True)
    assert resumed.keys() == reference.keys()
    for name in reference:
        assert_close(resumed[name], reference[name], atol=0, rtol=0, msg=name)


def test_the_full_losses_start_from_a_fresh_optimizer(tmp_path):
    assert total_steps(teacher_config("vggt", TINY)) == 8
    train(tmp_path)
    counts = {float(s["step"]) for s in load_checkpoint(tmp_path / "checkpoint-8", 0)["optimizer"]["state"].values()}
    assert counts == {4.0}  # AdamW's moments count the 4 full-loss steps only


def test_phase_views_and_refusals():
    data = teacher_config("vggt", TINY)["data"]
    assert all(views_for_step(data, 0, s, 2) == 2 for s in range(20))
    assert max(views_for_step(data, 0, s) for s in range(50)) > 2
    with pytest.raises(RecipeError) as info:
        teacher_config("vggt", ["camera_phase.steps=10", "camera_phase.max_views=2", "data.min_views=3",
                                "camera_phase.max_veiws=3"])
    errors = "\n".join(info.value.errors)
    assert "camera_phase.max_views: 2 is below data.min_views 3" in errors
    assert "did you mean 'camera_phase.max_views'" in errors
    assert teacher_config("vggt", ["data.min_views=5", "camera_phase.steps=0"])["camera_phase"]["max_views"] == 4  # off


def test_the_phase_never_draws_more_views_than_the_data_allows(tmp_path):
    capped = ["data.max_views=3", "camera_phase.max_views=4", "camera_phase.steps=8", "train.steps=1"]
    data = teacher_config("vggt", [*TINY, *capped])["data"]
    assert any(views_for_step(data, 0, s, 4) == 4 for s in range(8))  # uncapped, the phase would draw 4
    train(tmp_path, extra=capped)
    assert {r["views"] for r in log(tmp_path)[:8]} <= {2, 3}


@pytest.mark.parametrize("backbone", ["vggt", "pi3"])
def test_camera_lr_gives_the_camera_head_its_own_peak_after_the_phase(tmp_path, backbone):
    train(tmp_path, backbone, extra=["train.camera_lr=2e-4"])
    model = build_model(teacher_config(backbone, TINY))
    names = [n for n, _ in model.named_parameters()]
    camera = [n for n in names if n.split(".")[0] in ("camera_head", "camera_decoder")]
    for step, peaks in ((2, (3e-4, 3e-4)), (6, (1e-3, 2e-4))):  # in the phase both at its peak, then each at its own
        groups = load_checkpoint(tmp_path / f"checkpoint-{step}", 0)["optimizer"]["param_groups"]
        assert [len(g["params"]) for g in groups] == [len(names) - len(camera), len(camera)]
        s = step if step < 4 else step - 4
        assert_close([g["lr"] for g in groups], [cosine(s, 2, 4, p) for p in peaks], rtol=1e-6, atol=1e-12)


def test_camera_lr_at_the_rate_of_the_rest_trains_the_same_weights(tmp_path):
    plain = train(tmp_path / "plain", "pi3", extra=["train.steps=2", "camera_phase.steps=1"])
    split = train(tmp_path / "split", "pi3", extra=["train.steps=2", "camera_phase.steps=1", "train.camera_lr=1e-3"])
    assert_close(split, plain, rtol=0, atol=0)
    other = train(tmp_path / "other", "pi3", extra=["train.steps=2", "camera_phase.steps=1", "train.camera_lr=1e-4"])
    head = [k for k in plain if k.startswith("camera_head.")]
    assert head and not any(torch.equal(other[k], plain[k]) for k in head)


def test_camera_lr_of_0_is_refused_with_a_camera_phase():
    with pytest.raises(RecipeError, match="train.camera_lr: 0 would freeze the camera head"):
        teacher_config("vggt", ["train.camera_lr=0"])
    assert teacher_config("vggt", ["train.camera_lr=0", "camera_phase.steps=0"])["train"]["camera_lr"] == 0.0
