import pytest
import torch

from primeify.layers.modes import EXACT, MEAN, SURROGATE, split_counts
from primeify.layers.policy import FixedPolicy, RoutedPolicy, SoftPolicy, make_policy


def test_routed_boundaries_follow_the_paper():
    policy = RoutedPolicy(0.01, 0.2)
    s = torch.tensor([[0.0, 0.01, 0.0100001, 0.1, 0.1999999, 0.2, 0.9]])
    assert policy.assign(s).tolist() == [[MEAN, MEAN, SURROGATE, SURROGATE, SURROGATE, EXACT, EXACT]]


@pytest.mark.parametrize("low,high", [(0.2, 0.2), (0.3, 0.1), (-0.1, 0.5)])
def test_bad_thresholds_are_rejected(low, high):
    with pytest.raises(ValueError, match="tau_low < tau_high"):
        RoutedPolicy(low, high)


def test_thresholds_above_one_are_relative_saliencies_only():
    from primeify import PrimeConfig

    with pytest.raises(ValueError, match="absolute saliencies are probabilities"):
        PrimeConfig(tau_low=2.0, tau_high=40.0)
    assert PrimeConfig(tau_low=2.0, tau_high=40.0, saliency="relative").tau_high == 40.0
    assert RoutedPolicy(2.0, 40.0).assign(torch.tensor([[1.0, 3.0, 50.0]])).tolist() == [[MEAN, SURROGATE, EXACT]]


@pytest.mark.parametrize("fractions", [(0.5, 0.5, 0.5), (0.2, 0.2, 0.2), (1.2, -0.2, 0.0), (0.5, 0.5)])
def test_bad_fractions_are_rejected(fractions):
    with pytest.raises(ValueError, match="fractions"):
        FixedPolicy(fractions)


def test_split_counts():
    assert split_counts(16, (0.5, 0.42, 0.08)) == (8, 7, 1)
    assert split_counts(4, (0.25, 0.25, 0.5)) == (1, 1, 2)
    assert split_counts(3, (1 / 3, 1 / 3, 1 / 3)) == (1, 1, 1)
    for h in range(1, 40):
        assert sum(split_counts(h, (0.5, 0.42, 0.08))) == h


def test_fixed_ranks_each_sample_by_saliency():
    s = torch.tensor([[0.1, 0.9, 0.5, 0.3], [0.9, 0.1, 0.3, 0.5]])
    modes = FixedPolicy((0.5, 0.25, 0.25)).assign(s)
    assert modes.tolist() == [[MEAN, EXACT, SURROGATE, MEAN], [EXACT, MEAN, MEAN, SURROGATE]]


def test_soft_weights_are_a_distribution_that_hardens_to_routed():
    s = torch.tensor([[0.001, 0.05, 0.5]])
    w = SoftPolicy(0.01, 0.2, temperature=0.5).weights(s)
    torch.testing.assert_close(w.sum(-1), torch.ones(1, 3))
    assert bool((w > 0).all())
    sharp = SoftPolicy(0.01, 0.2, temperature=1e-3).weights(s)
    assert sharp.argmax(-1).tolist() == RoutedPolicy(0.01, 0.2).assign(s).tolist()
    assert float(sharp.max(-1).values.min()) > 0.999


def test_the_papers_stage2_mix_has_no_mean_pooling():
    s = torch.tensor([[0.001, 0.05, 0.5]])
    both = SoftPolicy(0.01, 0.2, temperature=0.5, modes=("surrogate", "exact")).weights(s)
    three = SoftPolicy(0.01, 0.2, temperature=0.5).weights(s)
    assert bool((both[..., MEAN] == 0).all()) and bool((three[..., MEAN] > 0).all())
    torch.testing.assert_close(both[..., EXACT], three[..., EXACT])  # the exact gate is the same
    torch.testing.assert_close(both.sum(-1), torch.ones(1, 3))


def test_a_policy_without_thresholds_routes_at_the_layers_and_an_override_wins():
    s = torch.tensor([[0.005, 0.05, 0.5]])
    with pytest.raises(ValueError, match="no thresholds of its own"):
        RoutedPolicy().assign(s)
    assert RoutedPolicy().assign(s, thresholds=(0.01, 0.2)).tolist() == [[MEAN, SURROGATE, EXACT]]
    assert RoutedPolicy().assign(s, thresholds=(0.1, 0.6)).tolist() == [[MEAN, MEAN, SURROGATE]]
    assert RoutedPolicy(0.01, 0.2).assign(s, thresholds=(0.1, 0.6)).tolist() == [[MEAN, SURROGATE, EXACT]]
    assert RoutedPolicy(tau_high=0.04).assign(s, thresholds=(0.01, 0.2)).tolist() == [[MEAN, EXACT, EXACT]]
    with pytest.raises(ValueError, match="tau_low < tau_high"):  # a one-sided override crossing the layer's other
        RoutedPolicy(tau_low=0.3).assign(s, thresholds=(0.01, 0.2))
    torch.testing.assert_close(SoftPolicy().weights(s, (0.01, 0.2)), SoftPolicy(0.01, 0.2).weights(s))
    with pytest.raises(ValueError, match="no thresholds of its own"):
        SoftPolicy().weights(s)


def test_make_policy_takes_the_fields_of_the_policy_and_no_thresholds_from_the_config():
    from primeify import PrimeConfig

    config = PrimeConfig(tau_low=0.05, tau_high=0.3, soft_temperature=0.7)
    routed, soft = make_policy("routed", config), make_policy("soft", config)
    assert (routed.tau_low, routed.tau_high, soft.tau_low, soft.tau_high) == (None,) * 4  # None: the layer's
    assert soft.temperature == 0.7
    assert make_policy("routed", config, tau_high=0.4).tau_high == 0.4
    with pytest.raises(TypeError, match=r"\['tau_low', 'tau_high', 'modes'\], got unknown \['temperature'\]"):
        make_policy("routed", temperature=1.0)


def test_make_policy_errors_name_the_allowed_values():
    with pytest.raises(ValueError, match="allowed: exact, routed, soft, fixed"):
        make_policy("rooted")
    with pytest.raises(TypeError, match="fractions"):
        make_policy("fixed", tau_low=0.1)


def test_binary_routing_sends_the_surrogate_band_to_mean_pooling():
    s = torch.tensor([[0.005, 0.05, 0.5]])
    assert RoutedPolicy(0.01, 0.2, modes=("mean", "exact")).assign(s).tolist() == [[MEAN, MEAN, EXACT]]
    w = SoftPolicy(0.01, 0.2, modes=("mean", "exact")).weights(s)
    assert bool((w[..., SURROGATE] == 0).all())
    torch.testing.assert_close(w[..., EXACT], SoftPolicy(0.01, 0.2).weights(s)[..., EXACT])
    from primeify import PrimeConfig

    assert make_policy("routed", PrimeConfig(routing="binary")).modes == ("mean", "exact")


def test_random_order_splits_by_the_same_counts_but_ignores_saliency():
    s = torch.arange(16.0).repeat(64, 1)  # every sample: head 15 most salient
    modes = FixedPolicy((0.5, 0.25, 0.25), order="random", seed=3).assign(s)
    assert ((modes == EXACT).sum(-1) == 4).all() and ((modes == SURROGATE).sum(-1) == 4).all()
    assert (modes[:, 15] == EXACT).float().mean() < 0.6  # saliency-ordered, it would always be exact
    assert torch.equal(modes, FixedPolicy((0.5, 0.25, 0.25), order="random", seed=3).assign(s))


def test_random_heads_are_drawn_afresh_per_layer_call_and_sample_and_reproducibly():
    s = torch.zeros(8, 16)  # eight samples of one batch
    first, second = FixedPolicy((0.5, 0.25, 0.25), order="random"), FixedPolicy((0.5, 0.25, 0.25), order="random")
    a, b = first.assign(s, layer="blocks.0"), first.assign(s, layer="blocks.0")  # two calls of one layer
    other = second.assign(s, layer="blocks.1")  # another layer's first call
    assert len({tuple(row.tolist()) for row in a}) == 8  # every sample its own draw
    assert not torch.equal(a, b) and not torch.equal(a, other)
    again = FixedPolicy((0.5, 0.25, 0.25), order="random")
    assert torch.equal(again.assign(s, layer="blocks.0"), a) and torch.equal(again.assign(s, layer="blocks.0"), b)
    reseeded = FixedPolicy((0.5, 0.25, 0.25), order="random", seed=1)
    assert not torch.equal(reseeded.assign(s, layer="blocks.0"), a)


def test_random_heads_differ_between_the_layers_of_a_wrapped_model():
    from helpers import GLOBAL_TARGETS, TinyAlternating

    import primeify

    model = primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS})
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25), order="random")
    with torch.no_grad():
        model(torch.randn(4, 2, 9, 32))
    modes = [layer.last_modes for layer in primeify.prime_layers(model).values()]
    assert len(modes) >= 2 and not all(torch.equal(m, modes[0]) for m in modes[1:])
    assert not all(torch.equal(row, modes[0][0]) for row in modes[0][1:])  # nor the samples of one batch
