"""The strided mode: every query over each frame's special tokens and every stride-th patch, against float64."""

import math

import pytest
import torch
from helpers import ref_qkv
from torch.testing import assert_close

from primeify import AttentionSpec, PrimeAttention
from primeify.layers.modes import EXACT, MEAN, STRIDED
from primeify.layers.policy import StaticPolicy
from primeify.layers.reference import ReferenceAttention, grid_positions
from primeify.layers.strided import strided_keys


def test_each_frame_keeps_its_special_tokens_and_every_stride_th_patch():
    kept, bias = strided_keys(14, 2, tokens_per_frame=7, special=2)  # frames [s s p p p p p] x 2
    assert kept.tolist() == [0, 1, 2, 4, 6, 7, 8, 9, 11, 13]
    assert bias.tolist() == pytest.approx([0, 0, *[math.log(2)] * 3] * 2)
    kept, bias = strided_keys(10, 3)  # no layout: every third token
    assert kept.tolist() == [0, 3, 6, 9] and bias.tolist() == pytest.approx([math.log(3)] * 4)
    kept, _ = strided_keys(15, 2, tokens_per_frame=7, special=2)  # not whole frames: the layout is not trusted
    assert kept.tolist() == list(range(0, 15, 2))


@pytest.mark.parametrize("compiled_path", [False, True])
def test_a_strided_head_is_softmax_over_the_kept_keys_in_float64(compiled_path):
    torch.manual_seed(0)
    base = ReferenceAttention(32, 4, qk_norm=True, rope=True).double().eval()
    prime = PrimeAttention(base, AttentionSpec()).double().eval()
    prime.frame_layout = (12, 2)  # two frames of 2 special tokens and 10 patches
    prime.policy = StaticPolicy((STRIDED, EXACT, STRIDED, MEAN))
    x, pos = torch.randn(2, 24, 32, dtype=torch.float64), grid_positions(2, 2, 3, 4)
    if compiled_path:  # the whole-tensor path (autograd, torch.compile) instead of the per-pair copies
        out = prime(x, pos=pos)
    else:
        with torch.no_grad():
            out = prime(x, pos=pos)
    q, k, v = ref_qkv(base, x, pos)  # (B, H, N, d)
    kept, bias = strided_keys(24, 4, 12, 2)
    heads = []
    for h in range(4):
        if h in (0, 2):
            logits = q[:, h] @ k[:, h, kept].transpose(-1, -2) * base.head_dim ** -0.5 + bias.double()
            heads.append(logits.softmax(-1) @ v[:, h, kept])
        elif h == 1:
            heads.append((q[:, h] @ k[:, h].transpose(-1, -2) * base.head_dim ** -0.5).softmax(-1) @ v[:, h])
        else:
            heads.append(v[:, h].mean(dim=1, keepdim=True).expand(-1, 24, -1))
    expected = base.proj(torch.stack(heads, dim=2).reshape(2, 24, 32))  # (B, N, H, d) -> (B, N, C)
    assert_close(out, expected, atol=1e-9, rtol=1e-7)
    assert prime.last_modes.tolist() == [[STRIDED, EXACT, STRIDED, MEAN]] * 2
