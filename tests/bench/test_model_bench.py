import pytest
from helpers import slow_routing_on_a_fake_clock

import primeify
from primeify.adapters import get_adapter
from primeify.bench import bench_model, format_model_bench


def test_an_out_of_memory_row_is_reported_and_the_others_kept():
    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model(), "vggt")
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))

    def forward(m, images):
        if images.shape[1] > 2:
            raise RuntimeError("CPU out of memory: tried to allocate 9 GiB")
        return adapter.forward(m, images)

    rows = bench_model(forward, model, [1, 2, 4], height=28, width=28, tokens_per_frame=9, warmup=0, repeats=1,
                       measure_flops=False)
    assert [r.error is None for r in rows] == [True, True, False]
    assert "out of memory" in rows[2].error and rows[1].prime_s > 0
    assert "out of memory" in format_model_bench(rows)
    # the model is left wrapped, whatever happened
    assert len(primeify.prime_layers(model)) == 2


def test_other_errors_are_raised_and_the_model_stays_wrapped():
    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model(), "vggt")
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))

    def forward(m, images):
        raise ValueError("a bug")

    with pytest.raises(ValueError, match="a bug"):
        bench_model(forward, model, [1], height=28, width=28, tokens_per_frame=9, warmup=0, repeats=1)
    assert len(primeify.prime_layers(model)) == 2


def test_original_timing_runs_the_original_modules():
    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model(), "vggt")
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
    seen = []
    original = model.aggregator.global_blocks[0].attn.base
    handle = original.register_forward_hook(lambda *a: seen.append("original"))
    bench_model(adapter.forward, model, [1], height=28, width=28, tokens_per_frame=9, warmup=0, repeats=2,
                measure_flops=False, measure_memory=False)
    handle.remove()
    # the original module runs alone only in the original passes (2 timed + the attention-share pass);
    # inside PrimeAttention it is never called (its submodules are)
    assert len(seen) == 3


def test_calibration_runs_exact_where_routing_is_slower(monkeypatch):
    from primeify.bench.model import calibrated_min_tokens

    slow_routing_on_a_fake_clock(monkeypatch)  # routing 50 fake ms slower per layer call
    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model(), "vggt")
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
    kwargs = dict(height=28, width=28, tokens_per_frame=9, warmup=0, repeats=2, measure_flops=False, measure_memory=False)
    plain = bench_model(adapter.forward, model, [1, 2], **kwargs)
    assert all(r.routed for r in plain) and all(r.prime_s > r.original_s for r in plain)
    calibrated = bench_model(adapter.forward, model, [1, 2], calibrate=True, **kwargs)
    assert not any(r.routed for r in calibrated)
    # two layers, 50 fake ms each, gone from the re-timed (exact) rows
    assert all(c.prime_s < p.prime_s - 0.05 for c, p in zip(calibrated, plain))
    assert calibrated_min_tokens(calibrated) is None and calibrated_min_tokens(plain) == 9
    assert all(layer.min_tokens == 0 for layer in primeify.prime_layers(model).values())  # gate restored


def test_the_floor_runs_the_exact_heads_prime_used_and_the_mix_is_reported(monkeypatch):
    from primeify.bench.floor import FloorAttention

    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model(), "vggt")  # 2 layers of 4 heads
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
    calls = []
    forward = FloorAttention.forward
    monkeypatch.setattr(FloorAttention, "forward", lambda self, *a, **k: calls.append(self.exact) or forward(self, *a, **k))
    (row,) = bench_model(adapter.forward, model, [2], height=28, width=28, tokens_per_frame=9, warmup=1, repeats=2,
                         measure_flops=False, measure_memory=False)
    assert row.mix == (0.5, 0.25, 0.25, 0.0)  # Mode order: mean, surrogate, exact, strided
    assert calls == [1] * 2 * 3  # one exact head, in both layers, in the warm-up and the two timed passes
    assert row.limit == pytest.approx(row.original_s / row.floor_s) and row.of_limit == pytest.approx(row.floor_s / row.prime_s)
    assert isinstance(model.aggregator.global_blocks[0].attn, primeify.PrimeAttention)  # Prime back in place
    assert "50/25/25" in format_model_bench([row])


@pytest.mark.slow
def test_cpu_peak_memory_is_measured_in_a_fresh_process_and_grows_with_frames():
    from primeify.bench.peak import peak_in_subprocess

    settings = {"backbone": "vggt", "fractions": [0.5, 0.25, 0.25], "min_tokens": 0}
    small, large = (peak_in_subprocess(settings, frames, "prime") for frames in (2, 16))
    assert small is not None and large is not None
    assert 0 < small < large  # 8 times the tokens: activations and attention grow
    assert peak_in_subprocess({**settings, "backbone": "nope"}, 2, "prime") is None  # a failed probe gives no figure


def test_prepare_bench_refuses_what_cannot_be_measured():
    from primeify.bench.setup import prepare_bench

    with pytest.raises(ValueError, match="exactly one of"):
        prepare_bench("vggt")
    with pytest.raises(ValueError, match="drop --weights and --artifact"):
        prepare_bench("vggt", size="full", weights="w.pt", fractions=(0.5, 0.42, 0.08))
    with pytest.raises(ValueError, match="sizes: full"):
        prepare_bench("vggt", size="huge", fractions=(0.5, 0.42, 0.08))
    with pytest.raises(ValueError, match="has no top-level module"):
        prepare_bench("vggt", fractions=(0.5, 0.42, 0.08), without=["track_head_typo"])


def test_bench_size_needs_a_forced_mix(capsys):
    from primeify.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["bench", "--backbone", "pi3", "--size", "full"])
    assert exit_.value.code == 2 and "--fractions" in capsys.readouterr().err


def test_auto_dtype_is_bfloat16_only_where_the_hardware_runs_it_natively(monkeypatch):
    import torch

    from primeify.bench import dtype as dtypes

    amx = "processor\t: 0\nflags\t\t: fpu sse avx512f avx512_bf16 amx_bf16 amx_tile\n"
    old = "processor\t: 0\nflags\t\t: fpu sse avx2 avx512f\n"
    assert dtypes.cpu_bf16_support(amx) == "AMX-BF16" and dtypes.cpu_bf16_support(old) is None
    assert dtypes.cpu_bf16_support("flags : avx512_bf16\n") == "AVX512-BF16"
    monkeypatch.setattr(dtypes, "cpu_bf16_support", lambda: "AMX-BF16")
    assert dtypes.resolve_dtype("auto", "cpu") == (torch.bfloat16, "auto: this CPU runs bfloat16 natively (AMX-BF16)")
    monkeypatch.setattr(dtypes, "cpu_bf16_support", lambda: None)
    assert dtypes.resolve_dtype("auto", "cpu")[0] == torch.float32
    assert dtypes.resolve_dtype("bfloat16", "cpu")[0] == torch.bfloat16


@pytest.mark.slow
def test_bench_gives_a_table_per_dtype_with_memory_from_fresh_processes(capsys):
    import json

    from primeify.cli import main

    argv = ["bench", "--backbone", "vggt", "--fractions", "0.5,0.25,0.25", "--frames", "2", "--repeats", "1",
            "--warmup", "0", "--no-flops", "--json", "--min-tokens", "0", "--dtype", "float32,bfloat16"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert [d["dtype"] for d in report["dtypes"]] == ["float32", "bfloat16"]
    assert [r["dtype"] for r in report["rows"]] == ["float32", "bfloat16"]
    assert all(r["original_peak_bytes"] > 0 and r["prime_peak_bytes"] > 0 for r in report["rows"])
    # the trained vggt-s has 6 heads: 3 mean, and one of the 0.25 shares rounds up (largest remainder, ties cheaper)
    assert all(r["mix"] == pytest.approx([3 / 6, 2 / 6, 1 / 6, 0.0]) and r["floor_s"] > 0 for r in report["rows"])


def test_merging_rows_time_merging_alone_and_before_prime_at_the_asked_ratio():
    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model(), "vggt")
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
    seen = []
    base = model.aggregator.global_blocks[0].attn.base
    handle = base.register_forward_pre_hook(lambda m, args, kwargs: seen.append(args[0].shape[1]), with_kwargs=True)
    (row,) = bench_model(adapter.forward, model, [3], height=28, width=28, tokens_per_frame=9, warmup=0, repeats=1,
                         measure_flops=False, measure_memory=False, merge=0.5, special_tokens=adapter.special_tokens)
    handle.remove()
    assert row.merge_s > 0 and row.prime_merge_s > 0 and row.merge_ratio == 0.5  # 4 of 8 eligible patches
    assert 27 - 4 in seen  # the original layer saw the merged sequence in the merging-alone pass
    assert isinstance(model.aggregator.global_blocks[0].attn, primeify.PrimeAttention)
    assert "merge" in format_model_bench([row]).splitlines()[0]


@pytest.mark.slow
def test_the_memory_curve_goes_on_for_each_variant_until_its_process_fails(monkeypatch, capsys):
    import json

    import primeify.bench.peak as peak
    from primeify.cli import main

    calls = []

    def fake(model, frames, which, dtype, lean, threads=None):  # the original "runs out of memory" above 4 frames
        calls.append((frames, which))
        return None if which == "original" and frames > 4 else 1000 * frames

    monkeypatch.setattr(peak, "peak_in_subprocess", fake)
    rows = peak.memory_curve({}, [8, 2, 4, 16], "float32")
    assert [r["frames"] for r in rows] == [2, 4, 8, 16]
    assert [r["original_bytes"] for r in rows] == [2000, 4000, None, None]
    assert [r["prime_bytes"] for r in rows] == [2000, 4000, 8000, 16000]
    assert (16, "original") not in calls  # not run again once failed
    assert "-" in peak.format_memory_curve(rows).splitlines()[-1]
    monkeypatch.undo()
    argv = ["bench", "--backbone", "vggt", "--fractions", "0.5,0.25,0.25", "--frames", "2,8", "--memory-only",
            "--dtype", "float32", "--json"]
    assert main(argv) == 0  # real fresh processes
    report = json.loads(capsys.readouterr().out)
    assert [r["frames"] for r in report["rows"]] == [2, 8]
    assert all(r["original_bytes"] > 0 and r["prime_bytes"] > 0 for r in report["rows"])


def test_the_static_row_runs_prime_frozen_to_the_modes_it_routed_and_gives_the_policy_back():
    from primeify.layers.policy import FixedPolicy, StaticPolicy

    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model(), "vggt")
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
    layers = primeify.prime_layers(model)
    seen = []
    for layer in layers.values():
        layer.router.register_forward_pre_hook(lambda m, args, kwargs, owner=layer: seen.append(type(owner.policy)),
                                                with_kwargs=True)
    (row,) = bench_model(adapter.forward, model, [3], height=28, width=28, tokens_per_frame=9, warmup=0, repeats=1,
                         measure_flops=False, measure_memory=False, static=True)
    assert row.static_s > 0 and row.static_speedup == pytest.approx(row.original_s / row.static_s)
    assert StaticPolicy in seen and FixedPolicy in seen  # the static pass ran its plans, the Prime pass routed
    assert all(isinstance(layer.policy, FixedPolicy) for layer in layers.values())  # given back
    header = format_model_bench([], static=True).splitlines()[0]
    assert "static" in header and header == format_model_bench([row]).splitlines()[0]  # printed before the rows
    assert len(format_model_bench([row], header=False, static=True)) <= len(header) + 1
