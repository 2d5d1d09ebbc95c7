import dataclasses

import pytest
import torch
from helpers import randomize_, ref_exact_head, ref_qkv, ref_router_head, ref_surrogate_head
from torch.testing import assert_close

from primeify import AttentionSpec, NonFiniteInputError, PrimeAttention
from primeify.layers.modes import EXACT, MEAN, SURROGATE
from primeify.layers.policy import FixedPolicy, RoutedPolicy, SoftPolicy
from primeify.layers.reference import ReferenceAttention, grid_positions


def make_layer(dim=32, heads=4, qk_norm=True, rope=True, seed=0, dtype=torch.float32):
    torch.manual_seed(seed)
    base = ReferenceAttention(dim, heads, qk_norm=qk_norm, rope=rope).to(dtype).eval()
    prime = PrimeAttention(base, AttentionSpec()).eval()
    randomize_(prime.router, seed + 1)
    randomize_(prime.surrogate, seed + 2)
    return base, prime


def inputs(batch, tokens=24, dim=32, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, tokens, dim, generator=g).to(dtype), grid_positions(batch, 2, 3, 4)


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("qk_norm,rope", [(True, True), (False, False), (True, False), (False, True)])
def test_exact_policy_equals_the_original(batch, qk_norm, rope):
    base, prime = make_layer(qk_norm=qk_norm, rope=rope)
    x, pos = inputs(batch)
    with torch.no_grad():
        expected = base(x, pos=pos)
        for out in (prime(x, pos=pos), prime(x, pos), prime(x=x, pos=pos)):
            assert_close(out, expected, atol=1e-6, rtol=0)


def reference_routed_output(base, prime, x, pos, policy):
    """Brute force in float64: per sample and head, the router, the policy and that head's mode."""
    q, k, v = ref_qkv(base, x, pos)
    B, H, N, d = v.shape
    y = torch.zeros(B, N, H, d, dtype=x.dtype)
    modes = torch.zeros(B, H, dtype=torch.long)
    router = prime.router
    for b in range(B):
        rs = [ref_router_head(q[b, h], k[b, h], router.gate_tanh[h], router.gate_sigmoid[h], router.gate_out[h])
              for h in range(H)]
        modes[b] = policy.assign(torch.stack([s for _, s in rs])[None])[0]
        for h in range(H):
            if modes[b, h] == EXACT:
                y[b, :, h] = ref_exact_head(q[b, h], k[b, h], v[b, h])
            elif modes[b, h] == SURROGATE:
                y[b, :, h] = ref_surrogate_head(v[b, h], rs[h][0], prime.surrogate, h)
            else:
                y[b, :, h] = v[b, h].mean(dim=0)
    return base.proj(y.reshape(B, N, H * d)), modes


def tertile_policy(prime, x, pos):
    """Thresholds between the observed saliencies, so that all three modes occur."""
    with torch.no_grad():
        q, k, _ = prime.spec.qkv(prime.base, x, {"pos": pos})
        s = prime.router(q, k)[1].flatten().sort().values
    n = len(s)
    return RoutedPolicy(float(s[n // 3 - 1] + s[n // 3]) / 2, float(s[2 * n // 3 - 1] + s[2 * n // 3]) / 2)


@pytest.mark.parametrize("batch", [1, 3])
def test_routed_matches_float64_brute_force(batch):
    base, prime = make_layer()
    base.double(), prime.double()
    x, pos = inputs(batch, dtype=torch.float64)
    prime.policy = tertile_policy(prime, x, pos)
    with torch.no_grad():
        out = prime(x, pos=pos)
        expected, modes = reference_routed_output(base, prime, x, pos, prime.policy)
    assert prime.last_modes.tolist() == modes.tolist()
    assert set(modes.flatten().tolist()) == {MEAN, SURROGATE, EXACT}
    assert_close(out, expected, atol=1e-9, rtol=1e-7)


def test_fixed_matches_float64_brute_force_and_counts():
    base, prime = make_layer(heads=8, dim=64)
    base.double(), prime.double()
    x, pos = inputs(3, dim=64, dtype=torch.float64)
    prime.policy = FixedPolicy((0.5, 0.25, 0.25))
    with torch.no_grad():
        out = prime(x, pos=pos)
        expected, modes = reference_routed_output(base, prime, x, pos, prime.policy)
    assert_close(out, expected, atol=1e-9, rtol=1e-7)
    for row in prime.last_modes.tolist():
        assert [row.count(m) for m in (MEAN, SURROGATE, EXACT)] == [4, 2, 2]


def test_each_sample_is_routed_on_its_own():
    base, prime = make_layer()
    x, pos = inputs(3)
    x[1] = x[1] * 0.01 + x[1, :1]  # near-identical tokens: diffuse attention, low saliency
    prime.policy = tertile_policy(prime, x, pos)
    with torch.no_grad():
        batched = prime(x, pos=pos)
        modes = prime.last_modes.clone()
        alone = [prime(x[b:b + 1], pos=pos[b:b + 1]) for b in range(3)]
    assert len({tuple(row) for row in modes.tolist()}) > 1, "samples should route differently"
    for b in range(3):
        assert_close(batched[b:b + 1], alone[b], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("policy", ["soft", "stage1", "routed"])
def test_seeded_surrogate_dropout_follows_the_sample_not_the_batch(policy):
    """With a dropout seed per sample, a training batch split in parts drops out as the whole batch:
    what lets a batch split over processes train as on one."""
    from primeify.distill.stage1 import Stage1Policy

    base, prime = make_layer()  # the default surrogate dropout, 0.1
    x, pos = inputs(3)
    x[1] = x[1] * 0.01 + x[1, :1]  # all three modes occur under the tertile policy
    prime.policy = {"soft": SoftPolicy(0.01, 0.2, temperature=1.0), "stage1": Stage1Policy(),
                    "routed": tertile_policy(prime, x, pos)}[policy]
    prime.train()
    outputs = []
    prime.surrogate.register_forward_hook(lambda module, args, out: outputs.append(out.detach()))

    def surrogate_outputs(samples, seeds):
        outputs.clear()
        for part in samples:
            torch.manual_seed(len(outputs))  # a different global RNG state for every call
            prime.dropout_seeds = seeds[part]
            prime(x[part], pos=pos[part])
        return torch.cat(outputs)

    whole = surrogate_outputs([slice(0, 3)], [5, 6, 7])
    assert_close(surrogate_outputs([slice(0, 1), slice(1, 3)], [5, 6, 7]), whole, atol=1e-6, rtol=1e-6)
    assert not torch.allclose(surrogate_outputs([slice(0, 3)], [8, 9, 10]), whole, atol=1e-3)  # the seeds draw the masks


def test_soft_gradients_reach_router_and_surrogate_only():
    base, prime = make_layer()
    prime.train()
    for p in base.parameters():
        p.requires_grad_(False)
    prime.policy = SoftPolicy(0.01, 0.2, temperature=1.0)
    x, pos = inputs(2)
    x.requires_grad_(True)
    prime(x, pos=pos).square().mean().backward()
    for name, p in prime.named_parameters():
        if name.startswith(("router.", "surrogate.")):
            assert p.grad is not None and float(p.grad.abs().sum()) > 0, name
        else:
            assert p.grad is None, name


def test_bf16_inputs_run_in_every_policy():
    base, prime = make_layer(dtype=torch.bfloat16)
    x, pos = inputs(2, dtype=torch.bfloat16)
    for policy in (None, FixedPolicy((0.5, 0.25, 0.25)), RoutedPolicy(0.01, 0.2), SoftPolicy()):
        if policy is not None:
            prime.policy = policy
        with torch.no_grad():
            out = prime(x, pos=pos)
        assert out.dtype == torch.bfloat16 and out.shape == x.shape and bool(torch.isfinite(out).all())


def test_nan_input_to_a_routed_layer_raises_but_exact_propagates():
    base, prime = make_layer()
    x, pos = inputs(2)
    x[1, 5, 3] = float("nan")
    with torch.no_grad():
        assert bool(torch.isnan(prime(x, pos=pos)).any())  # exact: as the original
        prime.policy = RoutedPolicy()
        with pytest.raises(NonFiniteInputError, match="1 NaN and 0 Inf"):
            prime(x, pos=pos)


def test_bad_calls_are_rejected():
    _, prime = make_layer()
    x, pos = inputs(1)
    with pytest.raises(TypeError, match="unexpected keyword argument 'xpos'"):
        prime(x, xpos=pos)
    with pytest.raises(TypeError, match="multiple values"):
        prime(x, pos, pos=pos)


def test_stage1_policy_outputs_exact_and_trains_both_modules_from_their_losses():
    from primeify.distill.stage1 import Stage1Policy

    base, prime = make_layer()
    for p in base.parameters():
        p.requires_grad_(False)
    x, pos = inputs(2)
    with torch.no_grad():
        expected = base(x, pos=pos)
    prime.policy = Stage1Policy()
    out = prime(x, pos=pos)
    assert_close(out, expected, atol=1e-5, rtol=0)
    losses = prime.policy.losses
    assert set(losses) == {"router", "latent"} and all(float(v.detach()) > 0 for v in losses.values())
    losses["router"].backward(retain_graph=True)
    assert prime.router.gate_out.grad is not None and prime.surrogate.fc1_v.grad is None
    losses["latent"].backward()
    assert prime.surrogate.fc1_v.grad is not None


def test_short_inputs_run_exact_below_min_tokens():
    base, prime = make_layer()
    x, pos = inputs(2)  # 24 tokens
    prime.policy = FixedPolicy((0.5, 0.25, 0.25))
    with torch.no_grad():
        expected = base(x, pos=pos)
        prime.set_min_tokens(25)
        assert_close(prime(x, pos=pos), expected, atol=1e-6, rtol=0)
        assert bool((prime.last_modes == EXACT).all())
        prime.set_min_tokens(24)
        assert not torch.allclose(prime(x, pos=pos), expected, atol=1e-4)


def test_relative_saliency_is_the_routers_times_tokens_and_survives_a_doubled_sequence():
    base, prime = make_layer(rope=False)
    x, _ = inputs(2)
    prime.policy = FixedPolicy((0.5, 0.25, 0.25))
    with torch.no_grad():
        prime(x)
        absolute = prime.last_saliency.clone()
        prime.config = dataclasses.replace(prime.config, saliency="relative")
        prime(x)
        assert_close(prime.last_saliency, absolute * x.shape[1])
        relative = prime.last_saliency.clone()
        prime(torch.cat([x, x], dim=1))  # every token twice: each attention weight halves
        assert_close(prime.last_saliency, relative, rtol=1e-5, atol=1e-5)  # relative: unchanged
        prime.config = dataclasses.replace(prime.config, saliency="absolute")
        prime(torch.cat([x, x], dim=1))
        assert_close(prime.last_saliency, absolute / 2, rtol=1e-5, atol=1e-6)  # absolute: halved


def test_the_layer_owns_its_runtime_settings_and_checks_them_before_changing():
    _, prime = make_layer()
    with pytest.raises(ValueError, match="absolute saliencies are probabilities"):
        prime.set_thresholds(2.0, 40.0)  # the layer's units: absolute
    with pytest.raises(ValueError, match="min_tokens must be a count >= 0"):
        prime.set_min_tokens(-1)
    assert (prime.thresholds, prime.min_tokens) == ((0.01, 0.2), 0)  # the config's initial values, unchanged
    with pytest.raises(AttributeError):
        prime.tau_low = 0.5  # only through set_thresholds, which checks
    prime.set_thresholds(0.02, 0.3)
    assert (prime.tau_low, prime.tau_high) == (0.02, 0.3) and prime.config.tau_low == 0.01  # the build config stays
    with pytest.raises(dataclasses.FrozenInstanceError):
        prime.config.tau_low = 0.02


def test_a_policy_without_thresholds_follows_the_layers():
    _, prime = make_layer()
    x, pos = inputs(2)
    prime.policy = RoutedPolicy()
    with torch.no_grad():
        prime(x, pos=pos)
        saliency = prime.last_saliency
        prime.set_thresholds(0.0, float(saliency.min()) / 2)  # every head above tau_high: exact
        prime(x, pos=pos)
        assert bool((prime.last_modes == EXACT).all())
        prime.set_thresholds(float(saliency.max()), min(1.0, float(saliency.max()) * 2))  # every head at or below tau_low
        prime(x, pos=pos)
        assert bool((prime.last_modes == MEAN).all())
