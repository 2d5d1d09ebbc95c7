"""Training checkpoints: a damaged newest one is skipped on resume (with a warning naming it); file modes."""

import json
import logging
import os

import pytest
import torch
from helpers import GLOBAL_TARGETS, TinyAlternating
from torch.testing import assert_close

import primeify
from primeify import CheckpointError
from primeify.distill.checkpoint import latest_checkpoint, load_checkpoint, rng_state, save_checkpoint
from primeify.distill.trainer import Distiller
from primeify.pipeline.recipe import validate_recipe


class Tokens(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 8

    def __getitem__(self, i: int) -> dict:
        return {"images": torch.randn(2, 9, 32, generator=torch.Generator().manual_seed(i))}


def distil(out, resume=None):
    """Stage 1 for 7 steps, stage 2 for 3, a checkpoint every 2 global steps and at each stage's end (8 and 10 kept)."""
    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS, "router_hidden": 8,
                                                                     "surrogate_hidden": 8, "dropout": 0.0})
    recipe = validate_recipe({"backbone": "generic", "distill": {
        "checkpoint_every": 2, "keep_checkpoints": 2,
        "stage1": {"epochs": 100, "max_steps": 7, "lr": 1e-2}, "stage2": {"epochs": 100, "max_steps": 3, "lr": 1e-3}}})
    Distiller(model, lambda m, x: {"out": m(x)}, Tokens(), recipe["distill"], out, batch_size=2).fit(resume=resume)
    return {n: p.detach().clone() for n, p in model.named_parameters() if ".router." in n or ".surrogate." in n}


def truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_resume_skips_a_truncated_newest_checkpoint_and_ends_with_the_same_weights(tmp_path, caplog):
    reference = distil(tmp_path)
    assert [p.name for p in sorted(tmp_path.glob("checkpoint-*"))] == ["checkpoint-10", "checkpoint-8"]
    truncate(tmp_path / "checkpoint-10" / "weights.safetensors")
    with caplog.at_level(logging.WARNING, "primeify"):
        resumed = distil(tmp_path, resume="latest")  # from checkpoint-8, in the middle of stage 2
    warning = caplog.text
    assert "checkpoint-10" in warning and "weights.safetensors" in warning and "resuming from checkpoint-8" in warning
    assert resumed.keys() == reference.keys()
    for name in reference:
        assert_close(resumed[name], reference[name], atol=1e-6, rtol=0, msg=name)


def save(folder, step):
    param = torch.nn.Parameter(torch.ones(3))
    optimizer = torch.optim.AdamW([param])
    param.grad = torch.ones(3)
    optimizer.step()
    return save_checkpoint(folder, step, weights={"w": param.detach()}, optimizer=optimizer,
                           trainer_state={"step": step}, rng={0: rng_state()}, keep=3)


DAMAGES = {
    "truncated weights": lambda c: truncate(c / "weights.safetensors"),
    "truncated optimizer": lambda c: truncate(c / "optimizer.safetensors"),
    "broken trainer state": lambda c: (c / "trainer_state.json").write_text('{"step": '),
    "missing optimizer state": lambda c: (c / "optimizer.json").unlink(),
    "empty rng state": lambda c: (c / "rng-0.safetensors").write_bytes(b""),
}


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_a_damaged_checkpoint_is_skipped_by_latest_and_refused_by_name_on_load(tmp_path, caplog, damage):
    save(tmp_path, 1)
    newest = save(tmp_path, 2)
    DAMAGES[damage](newest)
    assert latest_checkpoint(tmp_path) == tmp_path / "checkpoint-1"
    assert f"{newest} (" in caplog.text
    with pytest.raises(CheckpointError, match=rf"checkpoint {newest} is incomplete or corrupt .*start over"):
        load_checkpoint(newest)


def test_no_complete_checkpoint_left_says_so(tmp_path, caplog):
    truncate(save(tmp_path, 1) / "weights.safetensors")
    assert latest_checkpoint(tmp_path) is None
    assert "checkpoint-1" in caplog.text and "no complete checkpoint is left" in caplog.text


def test_checkpoint_files_follow_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        folder = save(tmp_path, 1)
    finally:
        os.umask(old)
    assert {f.name: oct(f.stat().st_mode & 0o777) for f in folder.iterdir()} == \
        {f.name: "0o640" for f in folder.iterdir()}
    assert oct(folder.stat().st_mode & 0o777) == "0o750"
    assert json.loads((folder / "trainer_state.json").read_text()) == {"step": 1}
