"""`derive_seed`: one seed per (stream, named parts), whatever the parts' order, never from a negative part."""

import itertools

import pytest
import torch

from primeify.seeds import derive_seed


def test_distinct_named_parts_give_distinct_seeds():
    seeds = {(stage, epoch): derive_seed("data-order", seed=67, stage=stage, epoch=epoch)
             for stage, epoch in itertools.product(range(3), range(200))}
    assert len(set(seeds.values())) == len(seeds)
    assert seeds[0, 101] != seeds[1, 0]  # what seed * 1009 + stage * 101 + epoch gave alike
    assert derive_seed("data-order", stage=1, epoch=0) != derive_seed("data-order", stage=0, epoch=1)  # bound to names
    assert derive_seed("data-order", stage=1) != derive_seed("data-order", epoch=1)
    assert derive_seed("data-order", seed=0) != derive_seed("surrogate-dropout", seed=0)  # streams apart
    assert derive_seed("data-order", seed=0) != derive_seed("data-order", seed=0, epoch=0)  # a part added


def test_part_order_does_not_matter_and_the_seed_fits_a_torch_generator():
    seed = derive_seed("surrogate-dropout", seed=67, stage=1, micro=5, sample=3, layer=2)
    assert seed == derive_seed("surrogate-dropout", layer=2, sample=3, micro=5, stage=1, seed=67)
    assert 0 <= seed < 2**63 and torch.Generator().manual_seed(seed).initial_seed() == seed
    assert derive_seed("head", sample_seed=seed, head=0) != derive_seed("head", sample_seed=seed, head=1)  # seeds nest
    assert derive_seed("data-order", seed=0, stage=0, epoch=0) == 7455880294717962536  # the same in every process


@pytest.mark.parametrize("part", [-1, 1.0, True, "1", None])
def test_negative_or_non_integer_parts_are_refused(part):
    with pytest.raises(ValueError, match="non-negative integers"):
        derive_seed("data-order", seed=0, epoch=part)
