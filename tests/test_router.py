import torch
from helpers import randomize_, ref_router_head
from torch.testing import assert_close

from primeify.layers.router import HeadRouter


def test_router_matches_per_head_float64_reference():
    router = randomize_(HeadRouter(3, 8, hidden=5), seed=1).double()
    q, k = torch.randn(2, 3, 11, 8, dtype=torch.float64), torch.randn(2, 3, 11, 8, dtype=torch.float64)
    r, s = router(q, k)
    for b in range(2):
        for h in range(3):
            r_ref, s_ref = ref_router_head(q[b, h], k[b, h], router.gate_tanh[h], router.gate_sigmoid[h], router.gate_out[h])
            assert_close(r[b, h].double(), r_ref, atol=1e-6, rtol=1e-5)
            assert_close(s[b, h].double(), s_ref, atol=1e-6, rtol=1e-5)


def test_router_outputs_are_distributions_in_float32():
    router = HeadRouter(4, 16)
    r, s = router(torch.randn(2, 4, 50, 16), torch.randn(2, 4, 50, 16))
    assert r.shape == (2, 4, 50) and s.shape == (2, 4) and r.dtype == torch.float32
    assert_close(r.sum(-1), torch.ones(2, 4))
    assert bool(((s >= 1 / 50 - 1e-7) & (s <= 1)).all())


def test_router_initialisation_pools_the_mean_query():
    router = HeadRouter(2, 8)  # gate_out = 0: alpha is uniform
    q, k = torch.randn(1, 2, 20, 8), torch.randn(1, 2, 20, 8)
    r, _ = router(q, k)
    expected = torch.softmax((q.mean(2, keepdim=True) @ k.transpose(-1, -2)).squeeze(2) / 8**0.5, dim=-1)
    assert_close(r, expected)


def test_router_bf16_input_keeps_float32_saliency():
    router = HeadRouter(2, 8).to(torch.bfloat16)
    r, s = router(torch.randn(1, 2, 30, 8, dtype=torch.bfloat16), torch.randn(1, 2, 30, 8, dtype=torch.bfloat16))
    assert r.dtype == s.dtype == torch.float32 and bool(torch.isfinite(s).all())


def test_bf16_inference_follows_the_float64_reference_across_token_chunks(monkeypatch):
    # bf16 gates' matmul, float32 for the rest; a small chunk size makes the online softmax span several chunks
    monkeypatch.setattr("primeify.layers.chunks.CPU_CHUNK_BYTES", 2 * 3 * 2 * 5 * 4 * 7)  # (B, H, 2h) float32: 7 tokens a chunk
    router = randomize_(HeadRouter(3, 8, hidden=5), seed=2).to(torch.bfloat16)
    q, k = torch.randn(2, 3, 40, 8, dtype=torch.bfloat16), torch.randn(2, 3, 40, 8, dtype=torch.bfloat16)
    with torch.no_grad():
        r, s = router(q, k)
    for b in range(2):
        for h in range(3):
            w = (router.gate_tanh[h], router.gate_sigmoid[h], router.gate_out[h])
            r_ref, s_ref = ref_router_head(q[b, h].double(), k[b, h].double(), *(t.double() for t in w))
            assert_close(r[b, h].double(), r_ref, atol=2e-3, rtol=2e-2)
            assert_close(s[b, h].double(), s_ref, atol=2e-3, rtol=2e-2)


def test_inference_path_equals_the_autograd_path():
    router = HeadRouter(3, 8, hidden=5)
    torch.nn.init.normal_(router.gate_out)
    q, k = torch.randn(2, 3, 17, 8), torch.randn(2, 3, 17, 8)
    r_grad, s_grad = router(q, k)
    with torch.no_grad():
        r, s = router(q, k)
    assert_close(r, r_grad.detach())
    assert_close(s, s_grad.detach())


def test_mean_query_ablation_pools_the_plain_mean_whatever_the_gates():
    trained = randomize_(HeadRouter(2, 8, hidden=5), seed=3)
    ablated = HeadRouter(2, 8, hidden=5, query="mean")
    ablated.load_state_dict(trained.state_dict())
    q, k = torch.randn(1, 2, 12, 8), torch.randn(1, 2, 12, 8)
    r, s = ablated(q, k)
    expected = torch.softmax((q.mean(-2, keepdim=True) @ k.transpose(-1, -2)).squeeze(-2) / 8 ** 0.5, dim=-1)
    assert_close(r, expected)
    assert not torch.allclose(r, trained(q, k)[0])  # the trained gates would have pooled differently
