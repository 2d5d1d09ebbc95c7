"""The teacher trainer resumes past a damaged newest checkpoint (the distiller's checkpoint helpers)."""

import logging

from torch.testing import assert_close

from primeify.teachers.config import build_model, teacher_config
from primeify.teachers.trainer import TeacherTrainer

TINY = ["model.embed_dim=32", "model.num_heads=2", "model.depth=1", "data.height=28", "data.width=28",
        "data.min_views=2", "data.max_views=3", "train.warmup_steps=2", "train.steps=6", "train.checkpoint_every=2",
        "train.keep_checkpoints=3", "camera_phase.steps=0"]


def train(out, resume=False):
    cfg = teacher_config("vggt", TINY)
    model = build_model(cfg, seed=cfg["train"]["seed"])
    TeacherTrainer(model, cfg, out).fit(resume=resume)
    return model.state_dict()


def test_resume_skips_a_truncated_newest_checkpoint_and_ends_with_the_same_weights(tmp_path, caplog):
    reference = train(tmp_path)
    weights = tmp_path / "checkpoint-6" / "weights.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    with caplog.at_level(logging.WARNING, "primeify"):
        resumed = train(tmp_path, resume=True)  # from checkpoint-4: steps 5 and 6 again
    assert "checkpoint-6" in caplog.text and "resuming from checkpoint-4" in caplog.text
    assert resumed.keys() == reference.keys()
    for name in reference:
        assert_close(resumed[name], reference[name], atol=0, rtol=0, msg=name)
