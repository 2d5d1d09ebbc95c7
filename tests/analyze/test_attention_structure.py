"""Attention-structure statistics against a plain float64 computation of the full attention matrix."""

import math

import torch
from torch.testing import assert_close

from primeify.adapters import get_adapter
from primeify.analyze.attention import attention_structure, head_statistics


def test_head_statistics_match_the_full_attention_matrix():
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(2, 3, 50, 8, generator=g) * 2, torch.randn(2, 3, 50, 8, generator=g)
    stats = head_statistics(q, k, scale=8 ** -0.5, chunk=7)  # chunks that do not divide N
    attn = torch.softmax(q.double() @ k.double().transpose(-1, -2) / math.sqrt(8), dim=-1)  # (B, H, N, N)
    assert_close(stats["max_weight"].double(), attn.amax(-1).mean(-1), atol=1e-6, rtol=0)
    entropy = -(attn * attn.log()).sum(-1).mean(-1) / math.log(50)
    assert_close(stats["entropy"].double(), entropy, atol=1e-5, rtol=0)
    assert_close(stats["saliency"].double(), attn.amax(dim=(-1, -2)), atol=1e-6, rtol=0)


def test_uniform_attention_is_not_selective_and_one_hot_attention_is():
    q = torch.zeros(1, 2, 40, 4)
    k = torch.zeros(1, 2, 40, 4)
    q[:, 1], k[:, 1, 0] = 20.0, 20.0  # head 1: every query looks at key 0
    stats = head_statistics(q, k, scale=1.0)
    assert_close(stats["max_weight"][0, 0], torch.tensor(1 / 40))
    assert stats["entropy"][0, 0] > 0.999 and stats["max_weight"][0, 1] > 0.99 and stats["entropy"][0, 1] < 0.01


def test_attention_structure_covers_every_global_layer_of_a_model():
    adapter = get_adapter("pi3")
    model = adapter.tiny_model()
    report = attention_structure(adapter, model, [torch.rand(1, 3, 3, 28, 28)])
    assert list(report["layers"]) == adapter.targets(model)
    row = report["layers"][adapter.targets(model)[0]]
    assert len(row["max_weight"]) == 4 and row["uniform"] == 1 / (3 * (5 + 4))  # 3 frames of 5 registers + 2x2 patches
    assert 0 <= report["selective_share"] <= 1
