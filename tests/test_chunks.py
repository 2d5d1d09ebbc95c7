"""The routed path's chunked inference computes what the whole-sequence autograd path computes."""

import pytest
import torch
from helpers import randomize_, ref_router_head, ref_surrogate_head
from torch.testing import assert_close

import primeify.layers.chunks
from primeify import AttentionSpec, PrimeAttention
from primeify.layers.chunks import token_chunks
from primeify.layers.modes import EXACT
from primeify.layers.policy import FixedPolicy
from primeify.layers.reference import ReferenceAttention, grid_positions
from primeify.layers.router import HeadRouter
from primeify.layers.surrogate import SurrogateAttention


@pytest.fixture
def tiny_chunks(monkeypatch):
    """A budget of 1 KiB per chunk: a few tokens each, so every test sequence spans many chunks."""
    monkeypatch.setattr(primeify.layers.chunks, "CPU_CHUNK_BYTES", 1024)


def test_chunks_cover_the_tokens_in_order_within_the_budget(monkeypatch):
    monkeypatch.setattr(primeify.layers.chunks, "CPU_CHUNK_BYTES", 1000)
    chunks = token_chunks(23, 300, torch.device("cpu"))  # 3 tokens of 300 bytes fit in 1000
    assert [(c.start, c.stop) for c in chunks] == [(0, 3), (3, 6), (6, 9), (9, 12), (12, 15), (15, 18), (18, 21), (21, 23)]
    assert token_chunks(23, 5000, torch.device("cpu")) == [slice(i, i + 1) for i in range(23)]  # never empty
    assert token_chunks(23, 300, torch.device("cuda")) == [slice(0, 23)]  # no chunks off the CPU


@pytest.mark.parametrize("heads", [None, [2, 0]])
def test_chunked_router_matches_the_per_head_float64_reference(tiny_chunks, heads):
    router = randomize_(HeadRouter(3, 8, hidden=5), seed=1).double()
    q, k = torch.randn(2, 3, 37, 8, dtype=torch.float64), torch.randn(2, 3, 37, 8, dtype=torch.float64)
    if heads is not None:
        q, k = q[:, heads], k[:, heads]
    with torch.no_grad():
        r, s = router(q, k, heads=heads)
    for b in range(2):
        for i, h in enumerate(heads or range(3)):
            r_ref, s_ref = ref_router_head(q[b, i], k[b, i], router.gate_tanh[h], router.gate_sigmoid[h], router.gate_out[h])
            assert_close(r[b, i], r_ref, atol=1e-12, rtol=1e-10)
            assert_close(s[b, i], s_ref, atol=1e-12, rtol=1e-10)


def test_chunked_router_in_float32_equals_the_autograd_path(tiny_chunks):
    router = randomize_(HeadRouter(4, 16), seed=2)
    q, k = torch.randn(1, 4, 301, 16) * 3, torch.randn(1, 4, 301, 16)  # large logits: the online softmax rescales
    r_grad, s_grad = router(q, k)
    with torch.inference_mode():
        r, s = router(q, k)
    assert_close(r, r_grad.detach())
    assert_close(s, s_grad.detach())


@pytest.mark.parametrize("switch", [{}, {"context": "mean"}, {"residual": False}])
def test_write_pairs_is_forward_of_the_pairs_written_into_their_slots(tiny_chunks, switch):
    sur = randomize_(SurrogateAttention(3, 8, hidden=6, **switch), seed=3).double().eval()
    qkv = torch.randn(2, 29, 3, 3, 8, dtype=torch.float64).permute(2, 0, 3, 1, 4)  # strided views, as the layer's
    v = qkv[2]  # (B, H, N, d)
    r = torch.softmax(torch.randn(2, 3, 29, dtype=torch.float64), dim=-1)
    pairs = [(0, 2), (1, 0), (1, 2)]
    out = torch.full((2, 29, 3, 8), float("nan"), dtype=torch.float64)
    with torch.no_grad():
        assert sur.can_write_pairs(v)
        sur.write_pairs(out, v, r, pairs)
        samples, heads = torch.tensor([0, 1, 1]), torch.tensor([2, 0, 2])
        expected = sur(v[samples, heads], r[samples, heads], heads)
    for i, (b, h) in enumerate(pairs):
        assert_close(out[b, :, h], expected[i], atol=1e-12, rtol=1e-10)
        if not switch:
            assert_close(out[b, :, h], ref_surrogate_head(v[b, h], r[b, h], sur, h), atol=1e-12, rtol=1e-10)
    assert bool(out[0, :, :2].isnan().all()) and bool(out[1, :, 1].isnan().all())  # other slots untouched


def test_write_pairs_is_only_for_the_mlp_at_inference():
    sur = SurrogateAttention(2, 8)
    v = torch.randn(1, 2, 5, 8)
    with torch.no_grad():
        assert not sur.train().can_write_pairs(v)  # dropout
        assert sur.eval().can_write_pairs(v)
        assert not sur.can_write_pairs(v.double())  # forward would convert v
        assert not SurrogateAttention(2, 8, kind="linear").eval().can_write_pairs(v)
    assert not sur.can_write_pairs(v)  # autograd: the differentiable forward


@pytest.mark.parametrize("qk_norm,rope", [(False, False), (True, True)])
def test_chunked_routed_layer_equals_the_autograd_path(tiny_chunks, qk_norm, rope):
    torch.manual_seed(0)
    prime = PrimeAttention(ReferenceAttention(32, 8, qk_norm=qk_norm, rope=rope), AttentionSpec()).eval()
    randomize_(prime.router, 1), randomize_(prime.surrogate, 2)
    prime.policy = FixedPolicy((0.375, 0.375, 0.25))
    x, pos = torch.randn(3, 24, 32), grid_positions(3, 2, 3, 4)
    expected = prime(x, pos=pos).detach()  # grad enabled: whole-sequence gathers and index_put
    modes = prime.last_modes
    with torch.inference_mode():
        out = prime(x, pos=pos)
    assert prime.last_modes.tolist() == modes.tolist() and bool((modes == EXACT).any())
    assert_close(out, expected)
