"""Correspondence supervision: the targets name the patch that really shows the same point, and the loss
is the cross-entropy of the supervised heads' attention, computed from the module's own q and k."""

import math

import pytest
import torch
import torch.nn.functional as F
from torch.testing import assert_close

from primeify.adapters import get_adapter
from primeify.data.synthetic import SyntheticScenes
from primeify.teachers.matching import AttentionTaps, patch_correspondences
from primeify.twins.vggt import tiny

KEYS = ("images", "depth", "world_points", "valid", "intrinsics", "extrinsics")


def _batch(views: int, height: int = 56, width: int = 84, seed: int = 3) -> dict[str, torch.Tensor]:
    scenes = SyntheticScenes(2, views, height, width, seed=seed)
    samples = [scenes[i] for i in range(2)]
    return {k: torch.stack([s[k] for s in samples]) for k in KEYS}


def test_a_view_seen_twice_maps_every_patch_onto_itself():
    batch = _batch(1)
    batch = {k: torch.cat([v, v], dim=1) for k, v in batch.items()}  # the same camera twice
    targets = patch_correspondences(batch, 14)  # (B, 2, 2, hw)
    hw = targets.shape[-1]
    seen = batch["valid"][:, 0, 7::14, 7::14].reshape(2, hw)
    assert (targets[:, 0, 1][seen] == torch.arange(hw).expand(2, hw)[seen]).all()
    assert (targets[:, 0, 1][~seen] == -1).all()  # the sky has no correspondence
    assert (targets[:, [0, 1], [0, 1]] == -1).all()  # nor has a view with itself


def test_each_target_patch_shows_the_same_world_point():
    batch, p = _batch(4), 14
    targets = patch_correspondences(batch, p)
    B, S, _, hw = targets.shape
    w = batch["valid"].shape[-1] // p
    assert (targets >= 0).float().mean() > 0.3  # most views overlap
    for b, s, t, i in (targets >= 0).nonzero().tolist():
        j = int(targets[b, s, t, i])
        point = batch["world_points"][b, s, (i // w) * p + p // 2, (i % w) * p + p // 2]
        patch = batch["world_points"][b, t, (j // w) * p:(j // w + 1) * p, (j % w) * p:(j % w + 1) * p].reshape(-1, 3)
        assert (patch - point).norm(dim=-1).min() < 0.15  # pixels are a few cm apart at these distances


def test_loss_is_the_cross_entropy_of_the_heads_attention_over_the_other_view():
    torch.manual_seed(0)
    model = tiny(seed=0).train()
    adapter = get_adapter("vggt")
    path = adapter.targets(model)[0]
    module = model.get_submodule(path)
    seen: dict[str, torch.Tensor] = {}
    # The reference: attention probabilities from the module's own qkv weights, by hand (no RoPE: positions
    # are the same in every view and RoPE's effect is tested through the spec elsewhere).
    module.rope = None
    module.register_forward_pre_hook(lambda m, args: seen.update(x=args[0]))
    taps = AttentionTaps([(module, adapter.spec(model, path, module))], heads=1, special=adapter.special_tokens)
    batch = _batch(2)
    model(batch["images"])
    targets = patch_correspondences(batch, 14)
    loss = taps.loss(targets)

    x = seen["x"]  # (B, S * P, C)
    B, N, C = x.shape
    heads = module.num_heads
    q, k, _ = module.qkv(x).reshape(B, N, 3, heads, C // heads).permute(2, 0, 3, 1, 4)  # (B, H, N, d)
    q, k = module.q_norm(q)[:, 0], module.k_norm(k)[:, 0]  # head 0: (B, N, d)
    q, k = (a.reshape(B, 2, -1, C // heads)[:, :, adapter.special_tokens:] for a in (q, k))  # (B, S, hw, d)
    per_sample = []
    for b in range(B):  # each sample's mean over its correspondences, then the batch mean
        terms = []
        for s, t in ((0, 1), (1, 0)):
            logits = q[b, s] @ k[b, t].T / math.sqrt(C // heads)  # (hw, hw)
            terms.append(F.cross_entropy(logits, targets[b, s, t], ignore_index=-1, reduction="sum"))
        per_sample.append(sum(terms) / (targets[b] >= 0).sum())
    assert_close(loss, sum(per_sample) / B, rtol=1e-5, atol=1e-6)


def test_taps_record_only_in_training_and_go_away_when_removed():
    model = tiny(seed=0)
    adapter = get_adapter("vggt")
    modules = [(model.get_submodule(p), adapter.spec(model, p, model.get_submodule(p))) for p in adapter.targets(model)]
    taps = AttentionTaps(modules, heads=1, special=adapter.special_tokens)
    batch = _batch(2)
    targets = patch_correspondences(batch, 14)
    with torch.no_grad():
        model.eval()(batch["images"])
    with pytest.raises(RuntimeError, match="training mode"):
        taps.loss(targets)
    model.train()(batch["images"])
    loss = taps.loss(targets)
    loss.backward()
    qkv = [m.qkv.weight.grad for m, _ in modules]
    assert all(g is not None and g.abs().sum() > 0 for g in qkv)  # the loss trains the layers it supervises
    taps.remove()
    model(batch["images"])
    with pytest.raises(RuntimeError):
        taps.loss(targets)
