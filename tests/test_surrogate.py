import torch
from helpers import randomize_, ref_surrogate_head
from torch.testing import assert_close

from primeify.layers.surrogate import SurrogateAttention


def test_surrogate_matches_per_head_float64_reference():
    sur = randomize_(SurrogateAttention(3, 8, hidden=6, dropout=0.0), seed=2).double()
    v = torch.randn(4, 13, 8, dtype=torch.float64)
    r = torch.softmax(torch.randn(4, 13, dtype=torch.float64), dim=-1)
    heads = torch.tensor([2, 0, 2, 1])
    out = sur(v, r, heads)
    for p in range(4):
        assert_close(out[p], ref_surrogate_head(v[p], r[p], sur, int(heads[p])), atol=1e-10, rtol=1e-8)


def test_untrained_surrogate_outputs_the_routed_context():
    sur = SurrogateAttention(2, 8).eval()  # delta's last layer starts at zero
    v, r = torch.randn(2, 9, 8), torch.softmax(torch.randn(2, 9), -1)
    out = sur(v, r, torch.tensor([0, 1]))
    assert_close(out, (r.unsqueeze(1) @ v).expand_as(v))


def test_surrogate_dropout_only_in_training():
    sur = randomize_(SurrogateAttention(1, 8, hidden=16, dropout=0.5), seed=3)
    v, r, h = torch.randn(1, 9, 8), torch.softmax(torch.randn(1, 9), -1), torch.tensor([0])
    sur.eval()
    assert_close(sur(v, r, h), sur(v, r, h))
    sur.train()
    torch.manual_seed(0)
    assert not torch.allclose(sur(v, r, h), sur(v, r, h))


def test_seeded_dropout_is_a_function_of_each_pairs_seed_alone():
    sur = randomize_(SurrogateAttention(2, 8, hidden=16, dropout=0.5), seed=3).train()
    v, r, h = torch.randn(4, 9, 8), torch.softmax(torch.randn(4, 9), -1), torch.tensor([0, 1, 0, 1])
    seeds = [11, 12, 13, 14]
    torch.manual_seed(0)
    whole = sur(v, r, h, seeds=seeds)
    torch.manual_seed(1)  # another global RNG state, and the batch split in two
    halves = torch.cat([sur(v[:2], r[:2], h[:2], seeds=seeds[:2]), sur(v[2:], r[2:], h[2:], seeds=seeds[2:])])
    assert_close(halves, whole)  # the same masks: equal up to batched-matmul rounding
    assert not torch.allclose(sur(v, r, h, seeds=[21, 22, 23, 24]), whole)  # the masks do come from the seeds
    assert_close(sur.eval()(v, r, h, seeds=seeds), sur(v, r, h))  # and drop nothing in eval mode


def test_inference_path_equals_the_autograd_path():
    sur = randomize_(SurrogateAttention(2, 8, hidden=4, dropout=0.0), seed=4)
    v, r, h = torch.randn(3, 11, 8), torch.softmax(torch.randn(3, 11), -1), torch.tensor([1, 0, 1])
    expected = sur(v, r, h).detach()
    with torch.no_grad():
        assert_close(sur(v, r, h), expected)


def _ablated(seed=5, **switch):
    """A trained-looking surrogate and one with a single ablation switch, sharing every weight."""
    full = randomize_(SurrogateAttention(2, 8, hidden=6, dropout=0.0), seed=seed).double()
    ablated = SurrogateAttention(2, 8, hidden=6, dropout=0.0, **switch).double()
    ablated.load_state_dict(full.state_dict())
    return full, ablated


def test_mean_context_replaces_only_the_routed_context():
    full, ablated = _ablated(context="mean")
    v = torch.randn(3, 10, 8, dtype=torch.float64)
    r = torch.softmax(torch.randn(3, 10, dtype=torch.float64), dim=-1)
    heads = torch.tensor([0, 1, 1])
    uniform = torch.full_like(r, 1 / 10)  # the mean of V is the routed context of a uniform r
    assert_close(ablated(v, r, heads), full(v, uniform, heads))
    assert not torch.allclose(ablated(v, r, heads), full(v, r, heads))


def test_no_residual_is_the_routed_context_alone():
    full, ablated = _ablated(residual=False)
    v = torch.randn(2, 7, 8, dtype=torch.float64)
    r = torch.softmax(torch.randn(2, 7, dtype=torch.float64), dim=-1)
    out = ablated(v, r, torch.tensor([1, 0]))
    assert_close(out, (r.unsqueeze(1) @ v).expand_as(v))
    assert not torch.allclose(out, full(v, r, torch.tensor([1, 0])))


def test_linear_attention_surrogate_matches_its_formula():
    sur = SurrogateAttention(1, 4, kind="linear").double()
    g = torch.Generator().manual_seed(1)
    q, k, v = (torch.randn(2, 6, 4, generator=g, dtype=torch.float64) for _ in range(3))
    out = sur(v, torch.full((2, 6), 1 / 6, dtype=torch.float64), torch.tensor([0, 0]), q, k)
    phi = lambda t: torch.nn.functional.elu(t) + 1  # noqa: E731
    for p in range(2):
        weights = phi(q[p]) @ phi(k[p]).T  # (N, N) kernel scores, normalised per query
        assert_close(out[p], (weights / weights.sum(-1, keepdim=True)) @ v[p])
