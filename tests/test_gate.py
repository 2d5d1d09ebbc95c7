"""``min_tokens: auto``: measured once per device and dtype where the model runs, kept beside the artifact."""

import json

import torch
from helpers import GLOBAL_TARGETS, TinyAlternating

import primeify
from primeify.bench.layer import LayerBenchResult
from primeify.layers import gate
from primeify.layers.gate import CACHE_NAME, AutoGate


def fake_bench(calls, crossover=1024):
    """A layer bench whose Prime is faster than the original from ``crossover`` tokens on."""
    def bench_layer(tokens, **kwargs):
        calls.append((tokens[0], kwargs["fractions"]))
        n = tokens[0]
        return [LayerBenchResult(n, kwargs["dim"], kwargs["heads"], (0, 0, 0), original_s=n * n * 1e-9,
                                 prime_s=crossover * n * 1e-9 * (0.99 if n >= crossover else 1.01))]
    return bench_layer


def wrapped(min_tokens):
    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS, "min_tokens": min_tokens})
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
    return model


def test_auto_measures_the_crossover_once_and_keeps_it_in_the_cache(tmp_path, monkeypatch):
    calls, lines = [], []
    monkeypatch.setattr("primeify.bench.layer.bench_layer", fake_bench(calls))
    model = wrapped("auto")
    primeify.model.surgery.share_gate(model, AutoGate(tmp_path / CACHE_NAME, (0.5, 0.3, 0.2), log=lines.append))
    layers = list(primeify.prime_layers(model).values())
    with torch.no_grad():
        model(torch.randn(1, 2, 603, 32))  # 1206 tokens a layer: above 1024, routed
    assert [layer.last_modes.eq(2).all().item() for layer in layers] == [False] * len(layers)
    assert [n for n, _ in calls] == [256, 512, 1024, 2048] and calls[0][1] == (0.5, 0.3, 0.2)  # stops after 2 paying
    assert "routing pays from 1024 tokens on" in lines[0] and len(lines) == 1  # measured once for every layer
    with torch.no_grad():
        model(torch.randn(1, 2, 399, 32))  # 798 tokens: below the crossover, exact
    assert all(layer.last_modes.eq(2).all() for layer in layers) and len(calls) == 4
    stored = json.loads((tmp_path / CACHE_NAME).read_text())
    (key, record), = stored.items()
    assert key.startswith("cpu: ") and "float32" in key and record["min_tokens"] == 1024
    fresh = AutoGate(tmp_path / CACHE_NAME, (0.5, 0.3, 0.2))  # another process: read back, not measured again
    assert fresh.min_tokens(layers[0], torch.device("cpu"), torch.float32) == 1024 and len(calls) == 4
    assert fresh.min_tokens(layers[0], torch.device("cpu"), torch.bfloat16) == 1024 and len(calls) == 8  # a new key


def test_short_inputs_never_measure_and_counts_stay_counts(monkeypatch):
    calls = []
    monkeypatch.setattr("primeify.bench.layer.bench_layer", fake_bench(calls))
    model = wrapped("auto")
    with torch.no_grad():
        model(torch.randn(1, 2, 9, 32))  # 18 tokens: below the ladder's first rung
    assert not calls and all(layer.last_modes.eq(2).all() for layer in primeify.prime_layers(model).values())
    model = wrapped(0)
    with torch.no_grad():
        model(torch.randn(1, 2, 9, 32))
    assert not calls and not all(layer.last_modes.eq(2).all() for layer in primeify.prime_layers(model).values())


def test_routing_that_never_pays_gates_above_the_longest_length_measured(monkeypatch):
    calls, lines = [], []
    monkeypatch.setattr("primeify.bench.layer.bench_layer", fake_bench(calls, crossover=10**9))
    layer = next(iter(primeify.prime_layers(wrapped("auto")).values()))
    assert AutoGate(log=lines.append).min_tokens(layer, torch.device("cpu"), torch.float32) == 2 * gate.LADDER[-1]
    assert len(calls) == len(gate.LADDER) and "paid at no measured length" in lines[0]


def test_an_artifact_keeps_auto_and_its_measurements(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr("primeify.bench.layer.bench_layer", fake_bench(calls))
    primeify.save(wrapped("auto"), tmp_path / "a")
    assert set(json.loads((tmp_path / "a" / "primeify_config.json").read_text())["min_tokens"].values()) == {"auto"}
    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating().eval(), artifact=tmp_path / "a")
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.25, 0.25))
    with torch.no_grad():
        model(torch.randn(1, 2, 603, 32))
    assert (tmp_path / "a" / CACHE_NAME).is_file() and len(calls) == 4  # kept beside the artifact's weights


def test_measuring_leaves_the_callers_random_state_alone_and_a_damaged_cache_is_measured_again(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr("primeify.bench.layer.bench_layer", lambda tokens, **kw: (torch.manual_seed(0),
                                                                                   fake_bench(calls)(tokens, **kw))[1])
    (tmp_path / CACHE_NAME).write_text('{"cpu: somewhere": {"rows": []}, "broken": 3}')
    layer = next(iter(primeify.prime_layers(wrapped("auto")).values()))
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    assert AutoGate(tmp_path / CACHE_NAME).min_tokens(layer, torch.device("cpu"), torch.float32) == 1024
    assert torch.equal(torch.random.get_rng_state(), before) and calls
    stored = json.loads((tmp_path / CACHE_NAME).read_text())
    assert {"cpu: somewhere", "broken"} < set(stored)  # other entries are kept as they were
