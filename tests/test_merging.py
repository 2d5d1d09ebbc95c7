"""Token merging (`primeify.merging`): exact at ratio 0, the sequence the layer sees, the matching against a
brute-force reference, refusals before any change, and fidelity on the trained teacher."""

import math

import pytest
import torch
from torch import nn
from torch.testing import assert_close

import primeify
from primeify import BackboneMismatchError, MergedAttention, MergingError, PrimeAttention
from primeify.adapters import get_adapter
from primeify.data.synthetic import SyntheticScenes
from primeify.evaluate.compare import relative_error
from primeify.layers.spec import AttentionSpec
from primeify.merging import DST_STRIDE, MergePlan, SharedPlans, bipartite_match, merge, partition, plan_merge, unmerge
from primeify.teachers import pretrained
from primeify.twins import pi3, vggt

TWINS = {"vggt": vggt.tiny, "pi3": pi3.tiny}
SPECIAL = 5  # both backbones: camera + 4 registers (VGGT), 5 registers (Pi3)
PER_FRAME = SPECIAL + 2 * 3  # 28 x 42 images: 2 x 3 patches of 14


def images(batch=2, frames=3, height=28, width=42, seed=1):
    return torch.rand(batch, frames, 3, height, width, generator=torch.Generator().manual_seed(seed))


def run(backbone, model, x):
    with torch.no_grad():
        return get_adapter(backbone).forward(model, x)


def attention_modules(model, backbone):
    return {path: model.get_submodule(path) for path in get_adapter(backbone).targets(model)}


def capture_inputs(modules):
    """Forward pre-hooks recording each module's (x, kwargs)."""
    seen = {}
    hooks = [m.register_forward_pre_hook(lambda mod, args, kwargs, p=p: seen.__setitem__(p, (args[0], kwargs)),
                                         with_kwargs=True) for p, m in modules.items()]
    return seen, hooks


@pytest.mark.parametrize("backbone", TWINS)
@pytest.mark.parametrize("wrapped", [False, True])
def test_ratio_zero_under_exact_equals_the_original(backbone, wrapped):
    model = TWINS[backbone](seed=0)
    x = images()
    before = run(backbone, model, x)
    if wrapped:
        primeify.wrap(model, backbone)  # policy exact
    primeify.merge_tokens(model, 0.0)
    after = run(backbone, model, x)
    for key, value in before.items():
        assert_close(after[key], value, rtol=0, atol=0)  # every slot is its own token: the same computation
    assert {row["effective_ratio"] for row in primeify.merging_report(model)} == {0.0}


@pytest.mark.parametrize("backbone", TWINS)
def test_the_layer_sees_the_merged_sequence_with_the_kept_tokens_positions(backbone):
    model = TWINS[backbone](seed=0)
    originals = attention_modules(model, backbone)
    pos_name = "pos" if backbone == "vggt" else "xpos"
    full, hooks = capture_inputs(originals)
    run(backbone, model, images())
    for hook in hooks:
        hook.remove()
    primeify.merge_tokens(model, 0.5)
    merged, _ = capture_inputs(originals)
    outputs = {}
    for path, layer in attention_modules(model, backbone).items():
        layer.register_forward_hook(lambda mod, args, out, p=path: outputs.__setitem__(p, out))
    run(backbone, model, images())
    frames, eligible = 3, 2 * 6
    for path, (x, kwargs) in merged.items():
        assert x.shape == (2, frames * PER_FRAME - eligible // 2, 64)  # 33 tokens, 6 merged away
        pos, full_pos = kwargs[pos_name], full[path][1][pos_name]
        assert_close(pos[:, :PER_FRAME], full_pos[:, :PER_FRAME], rtol=0, atol=0)  # the first frame, as it was
        assert (pos == 0).all(-1).sum(1).tolist() == [frames * SPECIAL] * 2  # every frame's special tokens kept
        assert outputs[path].shape == (2, frames * PER_FRAME, 64)  # unmerged: a token for every token
    for row in primeify.merging_report(model):
        assert (row["tokens"], row["kept"], row["merged"], row["eligible"]) == (33, 27, 6, 12)
        assert row["effective_ratio"] == 0.5
    assert "effective" in primeify.format_merging_report(primeify.merging_report(model))


def test_merging_a_wrapped_model_merges_before_routing_and_each_undo_gives_back_the_very_modules():
    model = TWINS["vggt"](seed=0)
    originals = attention_modules(model, "vggt")
    primeify.wrap(model, "vggt")
    primes = attention_modules(model, "vggt")
    primeify.set_policy(model, "fixed", fractions=(0.25, 0.25, 0.5))
    seen, _ = capture_inputs(primes)
    primeify.merge_tokens(model, 0.5)
    assert all(isinstance(m, MergedAttention) and m.base is primes[p] for p, m in attention_modules(model, "vggt").items())
    run("vggt", model, images())
    assert {tuple(x.shape) for x, _ in seen.values()} == {(2, 27, 64)}  # the router sees the merged sequence
    assert all(layer.last_modes is not None for layer in primeify.prime_layers(model).values())
    assert primeify.unmerge_tokens(model) is model
    assert attention_modules(model, "vggt") == primes and not primeify.merged_layers(model)
    wraps = [hook.id for hook in model.primeify_state.hooks]  # wrap's own (the frame layout), not merging's
    assert list(model._forward_pre_hooks) == wraps and not hasattr(model, "primeify_merge_state")
    primeify.unwrap(model)
    assert attention_modules(model, "vggt") == originals and not model._forward_pre_hooks


def test_unwrap_inside_merging_keeps_merging_around_the_originals():
    model = TWINS["pi3"](seed=0)
    originals = attention_modules(model, "pi3")
    primeify.merge_tokens(primeify.wrap(model, "pi3"), 0.5)
    primeify.unwrap(model)
    assert all(m.base is originals[p] for p, m in attention_modules(model, "pi3").items())
    run("pi3", model, images())
    primeify.unmerge_tokens(model)
    assert attention_modules(model, "pi3") == originals


def test_bad_arguments_are_refused_before_any_change():
    model = TWINS["vggt"](seed=0)
    originals = attention_modules(model, "vggt")
    for ratio in (-0.1, 1.0, 1.5, float("nan"), True, "0.5"):
        with pytest.raises(ValueError, match=r"\[0, 1\)"):
            primeify.merge_tokens(model, ratio)
    with pytest.raises(BackboneMismatchError, match="unknown backbone 'nope'; known: vggt"):
        primeify.merge_tokens(model, 0.5, "nope")
    with pytest.raises(BackboneMismatchError):
        primeify.merge_tokens(model, 0.5, "pi3")
    with pytest.raises(ValueError, match="match must be one of tokens, keys"):
        primeify.merge_tokens(model, 0.5, match="values")
    with pytest.raises(ValueError, match="pass special="):
        primeify.merge_tokens(model, 0.5, "generic", targets=list(originals))
    with pytest.raises(ValueError, match="pass tokens_per_frame="):
        primeify.merge_tokens(model, 0.5, "generic", targets=list(originals), special=5)
    with pytest.raises(ValueError, match="tokens_per_frame must be an int above the 5 special tokens"):
        primeify.merge_tokens(model, 0.5, tokens_per_frame=5)
    assert attention_modules(model, "vggt") == originals
    assert not model._forward_pre_hooks and not hasattr(model, "primeify_merge_state")
    with pytest.raises(MergingError, match="nothing to unmerge"):
        primeify.unmerge_tokens(model)
    primeify.merge_tokens(model, 0.5)
    with pytest.raises(MergingError, match="token-merged already"):
        primeify.merge_tokens(model, 0.25)
    with pytest.raises(MergingError, match="cannot be wrapped"):
        primeify.wrap(model)
    assert all(m.base is originals[p] for p, m in attention_modules(model, "vggt").items())


def test_a_merged_wrapped_model_is_not_saved(tmp_path):
    model = primeify.merge_tokens(primeify.wrap(TWINS["vggt"](seed=0)), 0.5)
    with pytest.raises(MergingError, match="cannot be saved"):
        primeify.save(model, tmp_path / "artifact")
    assert not (tmp_path / "artifact").exists()


def test_a_ratio_that_merges_no_token_is_refused_at_call_time_never_skipped():
    model = primeify.merge_tokens(TWINS["vggt"](seed=0), 0.5)
    with pytest.raises(MergingError, match=r"0 eligible tokens \(patches of 0 of 1 frames"):
        run("vggt", model, images(frames=1))  # a single frame: nothing is eligible
    for layer in primeify.merged_layers(model).values():
        layer.ratio = 0.01  # 1% of 12 tokens rounds to none
    with pytest.raises(MergingError, match="ratio 0.01 of 12 eligible tokens"):
        run("vggt", model, images())
    with pytest.raises(ValueError):
        next(iter(primeify.merged_layers(model).values())).ratio = 1.0
    for layer in primeify.merged_layers(model).values():
        layer.ratio = 0.0
    run("vggt", model, images(frames=1))


def test_large_ratios_are_met_exactly_not_capped():
    model = primeify.merge_tokens(TWINS["vggt"](seed=0), 0.9)
    run("vggt", model, images(frames=4, height=56, width=56))  # 16 patches a frame, 48 eligible
    for row in primeify.merging_report(model):
        assert (row["merged"], row["eligible"]) == (round(0.9 * 48), 48)  # FastVGGT would stop at 0.75 (36)
    run("vggt", model, images(frames=2))  # another resolution and view count: the hook reads them off the images
    assert {row["tokens"] for row in primeify.merging_report(model)} == {2 * PER_FRAME}


def test_keys_matching_and_an_unprotected_first_frame():
    model = primeify.merge_tokens(TWINS["vggt"](seed=0), 0.5, match="keys", protect_first_frame=False)
    run("vggt", model, images())
    for row in primeify.merging_report(model):
        assert (row["match"], row["merged"], row["eligible"]) == ("keys", 9, 18)  # every frame's 6 patches


def test_the_merged_layer_reads_through_to_the_layer_and_trains():
    model = TWINS["vggt"](seed=0).train()
    model.aggregator.checkpointing = False
    original = model.aggregator.global_blocks[0].attn
    primeify.merge_tokens(model, 0.5)
    layer = model.aggregator.global_blocks[0].attn
    assert layer.training and layer.num_heads == original.num_heads and layer.rope is original.rope
    with pytest.raises(AttributeError, match="bypass token merging"):
        getattr(layer, "forward_list")
    get_adapter("vggt").forward(model, images())["depth"].mean().backward()
    assert original.qkv.weight.grad is not None and torch.isfinite(original.qkv.weight.grad).all()


# -- the pieces, against plain references ---------------------------------------------------------------


def test_partition_keeps_the_first_frame_and_special_tokens_and_spreads_the_extra_destinations():
    frames, per_frame, special = 3, 5 + 12, 5
    dst, src = partition(frames, per_frame, special, merge=4, seed=3)
    assert sorted(dst.tolist() + src.tolist()) == list(range(frames * per_frame))
    dst_set = set(dst.tolist())
    assert set(range(per_frame)) <= dst_set  # the first frame
    assert all(f * per_frame + s in dst_set for f in range(frames) for s in range(special))
    for f in (1, 2):  # one extra destination in each group of DST_STRIDE consecutive patches
        extra = [t - f * per_frame - special for t in dst.tolist() if f * per_frame + special <= t < (f + 1) * per_frame]
        assert [t // DST_STRIDE for t in extra] == list(range(math.ceil(12 / DST_STRIDE)))
    assert torch.equal(partition(frames, per_frame, special, 4, seed=3)[0], dst)  # seeded
    dst, src = partition(frames, per_frame, special, merge=23)  # 23 sources of 24 patches: no extra destination
    assert len(src) == 24 and len(dst) == per_frame + 2 * special
    assert len(partition(frames, per_frame, special, merge=20)[1]) == 2 * 10  # 2 extra destinations a frame, not 3


def brute_force_match(metric, src, dst, r):
    """Per sample: every source's most cosine-similar destination, the r best sources, in plain Python."""
    out = []
    for sample in metric.double():
        best = []
        for s in src:
            scores = [float(torch.dot(sample[s], sample[d]) / (sample[s].norm() * sample[d].norm())) for d in dst]
            j = max(range(len(dst)), key=scores.__getitem__)
            best.append((scores[j], s, dst[j]))
        best.sort(key=lambda item: -item[0])
        out.append({s: d for _, s, d in best[:r]})
    return out


def test_bipartite_matching_and_averaging_against_a_brute_force_reference():
    g = torch.Generator().manual_seed(0)
    metric = torch.randn(2, 12, 5, generator=g)
    src, dst = [1, 2, 4, 5, 7, 8, 10, 11], [0, 3, 6, 9]
    sources, destinations = bipartite_match(metric, torch.tensor(src), torch.tensor(dst), 5)
    expected = brute_force_match(metric, src, dst, 5)
    for b in range(2):
        assert dict(zip(sources[b].tolist(), destinations[b].tolist())) == expected[b]

    plan = plan_merge(12, sources, destinations)
    x = torch.randn(2, 12, 3, generator=g)
    merged = merge(x, plan)
    assert merged.shape == (2, 7, 3)
    for b in range(2):
        kept = [t for t in range(12) if t not in expected[b]]
        assert plan.kept[b].tolist() == kept  # the remaining tokens, in their original order
        for slot, token in enumerate(kept):  # each a destination's mean with the sources merged into it
            group = [token] + [s for s, d in expected[b].items() if d == token]
            assert_close(merged[b, slot], x[b, group].mean(0))
    restored = unmerge(merged, plan)
    for b in range(2):
        for token in range(12):
            owner = expected[b].get(token, token)
            assert_close(restored[b, token], merged[b, plan.kept[b].tolist().index(owner)], rtol=0, atol=0)


class Echo(nn.Module):
    """An attention-shaped stand-in returning its input, so a merged call's output is the unmerged merge."""

    def forward(self, x, pos=None):
        return x


def test_the_layer_merges_and_unmerges_around_any_call():
    layer = MergedAttention(Echo(), AttentionSpec(), 0.5, special=1, tokens_per_frame=5)
    x = torch.randn(2, 15, 4, generator=torch.Generator().manual_seed(1))
    pos = torch.arange(15).view(1, 15, 1).expand(2, 15, 2)
    plan, stats = layer.plan(x, {"pos": pos})
    assert (stats.merged, stats.eligible, stats.kept) == (4, 8, 11)
    assert_close(layer(x, pos=pos), unmerge(merge(x, plan), plan))
    assert torch.equal(plan.slot[:, :5], torch.arange(5).expand(2, 5))  # the first frame keeps its slots
    assert layer.last_effective_ratio == 0.5
    assert isinstance(plan, MergePlan)
    with pytest.raises(MergingError, match="15 tokens are not whole frames of 4 tokens"):
        MergedAttention(Echo(), AttentionSpec(), 0.5, special=1, tokens_per_frame=4)(x)
    with pytest.raises(MergingError, match="positions pos must be a tensor"):
        layer(x, pos=pos[:, :3])
    with pytest.raises(MergingError, match="tokens per frame are unknown"):
        MergedAttention(Echo(), AttentionSpec(), 0.5, special=1)(x)


def test_merging_a_prime_layer_on_its_own_reads_the_original_keys():
    base = vggt.Attention(16, num_heads=2)
    prime = PrimeAttention(base, AttentionSpec())
    layer = MergedAttention(prime, AttentionSpec(), 0.5, special=1, tokens_per_frame=5, match="keys")
    assert layer(torch.randn(1, 10, 16)).shape == (1, 10, 16) and layer.last_stats.merged == 2


# -- fidelity on the trained teacher ------------------------------------------------------------------------


def relative_rotation_error(pred, ref):
    """Mean angle (degrees) between predicted and reference rotations of cameras 1.. relative to camera 0."""
    def relative(e):
        return e[..., :3, :3] @ e[:, :1, :3, :3].transpose(-1, -2)

    r = relative(pred) @ relative(ref).transpose(-1, -2)
    cos = ((r.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return float(torch.rad2deg(torch.acos(cos))[:, 1:].mean())


def test_merging_half_the_eligible_tokens_keeps_the_trained_teachers_depth_and_cameras():
    model, adapter = pretrained("vggt"), get_adapter("vggt")
    data = SyntheticScenes(2, 8, 84, 112, seed=1)
    x = torch.stack([data[i]["images"] for i in range(2)])
    ref = adapter.geometry(run("vggt", model, x), 84, 112)
    primeify.merge_tokens(model, 0.5)
    merged = adapter.geometry(run("vggt", model, x), 84, 112)
    assert {row["effective_ratio"] for row in primeify.merging_report(model)} == {0.5}
    # measured on the shipped vggt-s: depth 0.138 relative error (over every pixel, the sky's included: 0.021 AbsRel
    # on valid pixels in `primeify eval --merge 0.5`), relative camera rotations 2.0 degrees (424 tokens -> 256),
    # where the teacher is 13.5 degrees from the truth on these scenes (its poses read across views: merging moves them)
    assert relative_error(merged["depth"], ref["depth"]) < 0.15
    assert relative_rotation_error(merged["extrinsics"], ref["extrinsics"]) < 5.0


def kept_positions(backbone, plan_every, frames=3, seed=1):
    """The positions each global layer of a merged tiny twin sees, for one forward."""
    model = TWINS[backbone](seed=0)
    originals = attention_modules(model, backbone)
    primeify.merge_tokens(model, 0.5, plan_every=plan_every)
    seen, _ = capture_inputs(originals)
    run(backbone, model, images(frames=frames, seed=seed))
    pos_name = "pos" if backbone == "vggt" else "xpos"
    return model, [seen[p][1][pos_name] for p in originals]


@pytest.mark.parametrize("backbone", TWINS)
def test_layers_sharing_a_plan_see_their_leaders_merged_sequence_and_match_once(backbone, monkeypatch):
    import primeify.merging.merging as merging

    _, alone = kept_positions(backbone, 1, frames=4, seed=3)
    assert not torch.equal(alone[0], alone[1])  # each layer matching for itself keeps other tokens here
    calls = []
    monkeypatch.setattr(merging, "bipartite_match", lambda *a, **k: calls.append(1) or bipartite_match(*a, **k))
    model, shared = kept_positions(backbone, 2, frames=4, seed=3)
    assert len(calls) == 1  # two global layers, one plan
    assert_close(shared[0], alone[0], rtol=0, atol=0)  # the leader matches as before
    assert_close(shared[1], shared[0], rtol=0, atol=0)  # its follower reuses that very plan
    assert all(row["effective_ratio"] == 0.5 for row in primeify.merging_report(model))
    assert "plan_every=2" in repr(model)


def test_a_shared_plan_never_outlives_its_forward_or_its_shape():
    plans = SharedPlans(2)
    plan, stats = MergePlan(torch.zeros(1, 4, dtype=torch.long), torch.zeros(1, 3, dtype=torch.long)), None
    assert plans.get(0, ("a",)) is None  # a leader always matches: forward 1 begins
    plans.put(0, ("a",), plan, stats)
    assert plans.get(1, ("a",)) == (plan, stats)
    assert plans.get(1, ("b",)) is None  # other tokens (batch, length, ratio or device): match afresh
    assert plans.get(0, ("a",)) is None  # forward 2 begins: the leader matches again ...
    assert plans.get(1, ("a",)) is None  # ... and until it has, its follower does not take forward 1's plan
    assert plans.get(3, ("a",)) is None and plans.leader(3) == 2
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ValueError, match="an int >= 1"):
            primeify.merge_tokens(TWINS["vggt"](seed=0), 0.5, plan_every=bad)
