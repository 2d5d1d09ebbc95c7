"""What `bench layer` computes: the floor's definition, the rows of a sweep, its slopes and its plot; never timings."""

import json

import pytest
import torch
from torch.testing import assert_close

import primeify
from primeify.adapters import get_adapter
from primeify.bench import LayerBenchResult, bench_layer, format_layer_bench
from primeify.bench.floor import FloorAttention
from primeify.bench.layer import crossover, loglog_slopes
from primeify.cli import main
from primeify.layers.attention import PrimeAttention
from primeify.layers.modes import EXACT, MEAN, SURROGATE
from primeify.layers.reference import ReferenceAttention, grid_positions
from primeify.layers.spec import AttentionSpec


def _reference_layer(qk_norm: bool, rope: bool) -> PrimeAttention:
    torch.manual_seed(0)
    return PrimeAttention(ReferenceAttention(32, 4, qk_norm=qk_norm, rope=rope), AttentionSpec()).eval()


@pytest.mark.parametrize("qk_norm,rope", [(False, False), (True, True)])
def test_the_floor_with_every_head_exact_is_the_reference_attention(qk_norm, rope):
    layer = _reference_layer(qk_norm, rope)
    x, pos = torch.randn(2, 12, 32), grid_positions(2, 1, 3, 4)
    with torch.no_grad():
        assert_close(FloorAttention(layer, 4)(x, pos=pos), layer.base(x, pos=pos))


def test_the_floor_with_every_head_exact_is_the_vggt_twins_global_attention():
    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model(), "vggt")
    calls = []  # each global layer's real call: its tokens and its RoPE positions
    handles = [layer.register_forward_pre_hook(lambda m, args, kwargs: calls.append((m, args, kwargs)), with_kwargs=True)
               for layer in primeify.prime_layers(model).values()]
    with torch.no_grad():
        adapter.forward(model, torch.rand(1, 2, 3, 28, 28))
        for handle in handles:
            handle.remove()
        assert len(calls) == 2
        for layer, args, kwargs in calls:
            assert kwargs.get("pos") is not None and layer.base.q_norm is not None  # norms and RoPE both matter
            assert_close(FloorAttention(layer, layer.num_heads)(*args, **kwargs), layer.base(*args, **kwargs))


def test_the_floor_without_exact_heads_is_the_projection_of_zeros():
    layer = _reference_layer(True, True)
    x, pos = torch.randn(2, 12, 32), grid_positions(2, 1, 3, 4)
    with torch.no_grad():
        assert_close(FloorAttention(layer, 0)(x, pos=pos), layer.base.proj(torch.zeros_like(x)))
    with pytest.raises(ValueError, match="exact heads"):
        FloorAttention(layer, 5)


def test_a_sweep_has_a_row_per_token_count_with_the_fixed_mix(monkeypatch):
    recorded, floors = [], []
    record, floor_forward = PrimeAttention._record, FloorAttention.forward

    def spy_record(self, modes, saliency):
        recorded.append(modes)
        record(self, modes, saliency)

    def spy_floor(self, *args, **kwargs):
        floors.append(self.exact)
        return floor_forward(self, *args, **kwargs)

    monkeypatch.setattr(PrimeAttention, "_record", spy_record)
    monkeypatch.setattr(FloorAttention, "forward", spy_floor)
    rows = bench_layer([16, 48], dim=32, heads=8, fractions=(0.5, 0.25, 0.25), qk_norm=True, rope=True,
                       warmup=0, repeats=1)
    assert [r.tokens for r in rows] == [16, 48]
    assert all(r.error is None and r.original_s > 0 and r.prime_s > 0 and r.floor_s > 0 for r in rows)
    assert rows[0].counts == (4, 2, 2) and rows[0].to_dict()["prime_over_floor"] == rows[0].prime_s / rows[0].floor_s
    # Prime ran routed at that mix (not the exact fallback), the floor with the mix's exact heads
    assert [[row.count(m) for m in (MEAN, SURROGATE, EXACT)] for modes in recorded for row in modes.tolist()] == [[4, 2, 2]] * 2
    assert floors == [2, 2]


def test_the_probe_column_runs_the_probe_criterion_at_the_fixed_mix_s_exact_share():
    from primeify.layers.modes import STRIDED

    rows = bench_layer([64, 128], dim=32, heads=8, fractions=(0.5, 0.25, 0.25), warmup=0, repeats=1, probe=True)
    for r in rows:
        assert r.probe_s > 0 and sum(r.probe_counts) == 8 and r.probe_counts[EXACT] == 2  # 25 % of 8 heads
        assert r.probe_counts[SURROGATE] == 0 and r.probe_counts[MEAN] + r.probe_counts[STRIDED] == 6  # its modes
        assert r.to_dict()["probe_speedup"] == r.original_s / r.probe_s
    assert "probe speedup" in format_layer_bench(rows, probe=True) and "probe" not in format_layer_bench(rows)


def test_an_out_of_memory_row_is_reported_and_the_sweep_goes_on(monkeypatch):
    forward = FloorAttention.forward

    def short_of_memory(self, x, *args, **kwargs):
        if x.shape[1] > 16:
            raise RuntimeError("DefaultCPUAllocator: not enough memory: you tried to allocate 9 GiB")
        return forward(self, x, *args, **kwargs)

    monkeypatch.setattr(FloorAttention, "forward", short_of_memory)
    logged = []
    rows = bench_layer([8, 32, 16], dim=16, heads=2, fractions=(0.5, 0.0, 0.5), warmup=0, repeats=1, log=logged.append)
    assert logged == rows and [r.tokens for r in rows] == [8, 32, 16]
    assert [r.error is None for r in rows] == [True, False, True]
    assert "out of memory" in rows[1].error and rows[1].prime_s is None and rows[1].speedup is None
    assert rows[2].floor_s > 0  # the counts after it were measured
    table = format_layer_bench(rows)
    assert "out of memory" in table and len(table.splitlines()) == 5
    assert rows[1].tokens not in [r.tokens for r in rows if r.error is None]


def test_other_errors_are_raised(monkeypatch):
    monkeypatch.setattr(FloorAttention, "forward", lambda *a, **kw: (_ for _ in ()).throw(ValueError("a bug")))
    with pytest.raises(ValueError, match="a bug"):
        bench_layer([8], dim=16, heads=2, warmup=0, repeats=1)


def _row(tokens, original, prime, floor, error=None):
    return LayerBenchResult(tokens, 64, 4, (2, 1, 1), original, prime, floor, error)


def test_loglog_slopes_tell_linear_from_quadratic():
    rows = [_row(n, 1e-8 * n**2, 3e-5 * n, 2e-5 * n + 1e-9 * n**2) for n in (1024, 4096, 16384)]
    rows.append(_row(65536, None, None, None, "out of memory (OutOfMemoryError)"))
    slopes = loglog_slopes(rows)
    assert slopes["original"] == pytest.approx(2) and slopes["prime"] == pytest.approx(1)
    assert 1 < slopes["floor"] < 2
    assert loglog_slopes(rows[:1]) == {"original": None, "prime": None, "floor": None}
    assert crossover(rows) == 4096  # Prime slower at 1024 tokens, faster from 4096 on; the failed row ignored


def test_the_cli_prints_the_slopes_and_reports_every_row(capsys):
    assert main(["bench", "layer", "--tokens", "16,32", "--dim", "16", "--heads", "2", "--repeats", "1",
                 "--warmup", "0", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [r["tokens"] for r in report["results"]] == [16, 32]
    assert set(report["loglog_slopes"]) == {"original", "prime", "floor"}


def test_the_cli_refuses_no_repeats(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["bench", "layer", "--tokens", "16", "--dim", "16", "--heads", "2", "--repeats", "0"])
    assert exit_info.value.code == 2 and "--repeats" in capsys.readouterr().err


def test_the_scaling_plot_is_written(tmp_path):
    pytest.importorskip("matplotlib")
    from primeify.cli.plots import plot_layer_scaling

    rows = [_row(n, 1e-8 * n**2, 3e-5 * n, 2e-5 * n) for n in (1024, 2048)]
    rows.append(_row(4096, None, None, None, "out of memory (RuntimeError)"))
    path = tmp_path / "scaling.png"
    plot_layer_scaling(rows, str(path))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_static_plan_and_its_compiled_graph_are_timed_beside_the_others(monkeypatch):
    import torch

    from primeify.bench.layer import bench_layer, format_layer_bench

    compiled = []
    real = torch.compile

    def eager_compile(module, **kwargs):  # inductor would need a C++ toolchain: the graph is what is tested
        compiled.append(kwargs)
        return real(module, backend="eager", **kwargs)

    monkeypatch.setattr(torch, "compile", eager_compile)
    (row,) = bench_layer([96], dim=32, heads=4, qk_norm=True, warmup=0, repeats=1, static=True, compile=True)
    assert compiled == [{"fullgraph": True}]  # without RoPE: one graph, or it raises
    assert row.static_s > 0 and row.compiled_s > 0 and row.counts == (2, 2, 0)
    assert row.static_over_floor == row.static_s / row.floor_s
    table = format_layer_bench([row], static=True, compiled=True)
    assert "static/floor" in table and "compiled/floor" in table
