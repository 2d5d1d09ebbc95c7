"""The distiller's data: the order of every (stage, epoch) drawn from its own seed, read by loader workers
without changing what trains, also across a resume; the convert datasets work in workers."""

import json
import pickle
import shutil

import pytest
import torch
from helpers import GLOBAL_TARGETS, TinyAlternating
from torch.utils.data import DataLoader

import primeify
from primeify.adapters import get_adapter
from primeify.distill.trainer import Distiller, _Images, _stack
from primeify.pipeline.convert import build_datasets
from primeify.pipeline.recipe import validate_recipe


class Tokens(torch.utils.data.Dataset):
    """Deterministic random "images" (token grids the tiny model takes directly)."""

    def __init__(self, n: int = 8) -> None:
        self.n = n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        return {"images": torch.randn(2, 9, 32, generator=torch.Generator().manual_seed(i))}


def distiller(out, workers=0, samples=8, batch_size=2, keep=2):
    """Stage 1 for 7 steps of 2 micro-batches (several epochs), stage 2 for 3, a checkpoint every 2 global steps,
    with the default surrogate dropout (drawn per dataset index)."""
    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS, "router_hidden": 8,
                                                                     "surrogate_hidden": 8})
    recipe = validate_recipe({"backbone": "generic", "distill": {
        "checkpoint_every": 2, "keep_checkpoints": keep,
        "stage1": {"epochs": 100, "max_steps": 7, "lr": 1e-2, "grad_accum": 2},
        "stage2": {"epochs": 100, "max_steps": 3, "lr": 1e-3, "target": "both"}}})
    return Distiller(model, lambda m, x: {"out": m(x)}, Tokens(samples), recipe["distill"], out, batch_size=batch_size,
                     workers=workers)


def distil(out, workers=0, resume=None, keep=2):
    """The trained weights, and every logged step's loss terms (and step, learning rate; not its time)."""
    d = distiller(out, workers, keep=keep)
    d.fit(resume=resume)
    weights = {n: p.detach().clone() for n, p in d.raw_model.named_parameters() if ".router." in n or ".surrogate." in n}
    steps = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    return weights, [{k: v for k, v in step.items() if k != "time"} for step in steps]


def assert_equal_weights(a, b):
    assert a.keys() == b.keys() and a
    for name in a:
        assert torch.equal(a[name], b[name]), name


def test_stage1_epoch_101_and_stage2_epoch_0_get_different_orders(tmp_path):
    d = distiller(tmp_path, samples=16, batch_size=16)  # one micro-batch per epoch: micro-batch = epoch
    first, late, second = d._indices("stage1", 0), d._indices("stage1", 101), d._indices("stage2", 0)
    assert sorted(late) == sorted(second) == list(range(16))  # every epoch is an order of every sample
    assert late != second and first != second and d._indices("stage1", 1) != first
    assert d._indices("stage1", 101) == late  # a function of (seed, stage, epoch)


def test_workers_train_the_same_weights_and_losses_bit_for_bit(tmp_path):
    weights, steps = distil(tmp_path / "inline", workers=0)
    with_workers, steps_with_workers = distil(tmp_path / "workers", workers=2)
    assert_equal_weights(with_workers, weights)
    assert len(steps) == 10 and steps_with_workers == steps  # every step's losses, to the last bit


@pytest.mark.parametrize("checkpoint", [4, 8], ids=["in stage 1", "in stage 2"])
def test_a_run_resumed_with_workers_ends_with_the_uninterrupted_weights(tmp_path, checkpoint):
    reference, _ = distil(tmp_path / "uninterrupted", workers=0, keep=10)  # checkpoints 2, 4, ..., 10 kept
    out = tmp_path / "resumed"
    shutil.copytree(tmp_path / "uninterrupted", out)
    for later in out.glob("checkpoint-*"):
        if int(later.name.split("-")[1]) > checkpoint:
            shutil.rmtree(later)  # as if the run had died right after this checkpoint
    resumed, _ = distil(out, workers=2, resume="latest", keep=10)  # another worker count than it started with
    assert_equal_weights(resumed, reference)


@pytest.mark.parametrize("source", ["synthetic", "folder"])
def test_the_convert_datasets_load_alike_in_workers_and_pickle(tmp_path, source):
    from PIL import Image

    g = torch.Generator().manual_seed(0)
    for scene in ("a", "b"):
        (tmp_path / scene).mkdir()
        for i in range(4):
            pixels = (torch.rand(28, 28, 3, generator=g) * 255).to(torch.uint8).numpy()
            Image.fromarray(pixels).save(tmp_path / scene / f"{i}.jpg")
    data = {"source": source, "path": str(tmp_path), "views": 2, "sampling": "random", "stride": 1, "num_scenes": 4,
            "height": 28, "width": 28, "val_samples": 1}
    train, _, _ = build_datasets(get_adapter("pi3"), data, seed=3)
    batches = [[0, 2], [1, 3]] if len(train) >= 4 else [[0, 1]]
    inline = [torch.stack([train[i]["images"] for i in b]) for b in batches]
    loaded = list(DataLoader(_Images(train), batch_sampler=batches, num_workers=2, collate_fn=_stack))
    assert [indices for indices, _ in loaded] == batches
    assert all(torch.equal(images, want) for (_, images), want in zip(loaded, inline))
    copy = pickle.loads(pickle.dumps(train))  # what workers that spawn (not fork) are sent
    assert torch.equal(copy[1]["images"], train[1]["images"])


def test_auto_workers_none_on_a_cpu_and_up_to_four_per_process_on_an_accelerator(monkeypatch):
    from primeify.distill.trainer import _resolve_workers

    assert _resolve_workers("auto", torch.device("cpu")) == 0 and _resolve_workers(3, torch.device("cpu")) == 3
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: set(range(16)), raising=False)
    assert _resolve_workers("auto", torch.device("cuda")) == 4
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")  # 8 training processes share the 16 cores
    assert _resolve_workers("auto", torch.device("cuda")) == 1
    with pytest.raises(ValueError, match="workers must be"):
        _resolve_workers(-1, torch.device("cpu"))
