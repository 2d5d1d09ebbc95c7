"""The example scripts run as a user would run them, and what each says it shows is recomputed here."""

import math
import re
import runpy
from pathlib import Path

import pytest
import torch
from helpers import ref_qkv, ref_router_head
from torch import Tensor, nn
from torch.testing import assert_close

import primeify
from primeify.adapters import get_adapter
from primeify.model.surgery import prime_layers
from primeify.teachers import pretrained, read_card, shipped_teacher_dir

EXAMPLES = sorted((Path(__file__).resolve().parents[1] / "examples").glob("*.py"))
ROW = re.compile(r"^(\S+)\s+(\w+)\s+(\d+)\s+(\d+)\s+(\d+)\s+0\s+[\d.]+%$")  # a layer row (no strided heads)
TARGET = re.compile(r"^(\S+)\s+(\w+)\s+(\d+)\s+(\d+)\s+([\d,]+)$")  # an inspection's target row


def routing_rows(out: str) -> dict[str, tuple[int, int, int]]:
    """The last routing report that ``out`` prints: (mean, surrogate, exact) heads by layer, and its total row."""
    rows: dict[str, tuple[int, int, int]] = {}
    for line in out.splitlines():
        if line.startswith("layer ") and "policy" in line:
            rows = {}  # a later report replaces an earlier one
        elif (row := ROW.match(line)) is not None:
            rows[row[1]] = (int(row[3]), int(row[4]), int(row[5]))
        elif line.startswith("total"):
            mean, surrogate, exact, strided = map(int, line.split()[1:5])
            assert strided == 0, line  # the examples' policies never choose the strided mode
            rows["total"] = (mean, surrogate, exact)
    assert rows, f"no routing report in the output:\n{out}"
    return rows


def printed(pattern: str, out: str) -> re.Match:
    """The line of ``out`` that ``pattern`` matches (whole lines)."""
    found = re.search(pattern, out, re.M)
    assert found is not None, f"{pattern!r} matches no line of the output:\n{out}"
    return found


def largest_remainder(heads: int, fractions: tuple[float, ...]) -> tuple[int, ...]:
    """Head counts nearest to ``fractions`` of ``heads`` that sum to ``heads``."""
    raw = [f * heads for f in fractions]
    counts = [math.floor(r) for r in raw]
    for i in sorted(range(len(raw)), key=lambda i: counts[i] - raw[i])[:heads - sum(counts)]:
        counts[i] += 1
    return tuple(counts)


def wrap_and_route(ns: dict, out: str) -> None:
    card = read_card(shipped_teacher_dir("vggt"))
    size, arch = card["config"]["data"], card["config"]["model"]
    images, adapter = ns["images"], get_adapter("vggt")
    assert images.shape == (1, 8, 3, size["height"], size["width"])  # at the size the teacher was trained at
    reference = pretrained("vggt")  # never wrapped
    with torch.no_grad():
        expected = adapter.forward(reference, images)

    # the inspection: a target per global block, the card's heads and head size, the model's parameters
    targets = [row for line in out.splitlines() if (row := TARGET.match(line)) is not None]
    assert [t[1] for t in targets] == [f"aggregator.global_blocks.{i}.attn" for i in range(arch["depth"])], out
    assert {(int(t[3]), int(t[4])) for t in targets} == {(arch["num_heads"], arch["embed_dim"] // arch["num_heads"])}
    base = int(printed(r"^base parameters ([\d,]+)", out)[1].replace(",", ""))
    assert base == sum(p.numel() for p in reference.parameters()) == card["weights"]["parameters"]

    # the exact policy is the original model, and the difference printed is the one there is
    assert ns["same"].keys() == expected.keys()
    for key in expected:
        assert_close(ns["same"][key], expected[key], msg=key)
    difference = float(printed(r"^exact policy, max difference: (\S+)$", out)[1])
    assert difference == pytest.approx(max(float((ns["same"][k] - expected[k]).abs().max()) for k in expected), abs=1e-6)

    # the fixed mix: each layer's heads split in the example's fractions (mean, surrogate, exact), largest remainder
    rows = routing_rows(out)
    split = largest_remainder(arch["num_heads"], (0.5, 0.42, 0.08))
    assert {layer: counts for layer, counts in rows.items() if layer != "total"} == \
        {f"aggregator.global_blocks.{i}.attn": split for i in range(arch["depth"])}
    assert rows["total"] == tuple(arch["depth"] * n for n in split)

    # unwrapped: the original model again, parameters and function
    model = ns["model"]
    assert not prime_layers(model)
    assert model.state_dict().keys() == reference.state_dict().keys()
    with torch.no_grad():
        again = adapter.forward(model, images)
    for key in expected:
        assert_close(again[key], expected[key], msg=key)


def reference_saliencies(model: nn.Module, inputs: Tensor) -> dict[str, Tensor]:
    """Relative saliency (B, H) of each wrapped layer in a forward of ``model`` under its current policy,
    recomputed from the layer's input with the plain router of tests/helpers.py (times the tokens: relative)."""
    layers, seen = prime_layers(model), {}
    hooks = [layer.register_forward_pre_hook(lambda m, args, path=path: seen.__setitem__(path, args[0]))
             for path, layer in layers.items()]
    try:
        with torch.no_grad():
            model(inputs)
    finally:
        for hook in hooks:
            hook.remove()
    out = {}
    with torch.no_grad():
        for path, layer in layers.items():
            q, k, _ = ref_qkv(layer.base, seen[path], None)
            r = layer.router
            out[path] = torch.stack([torch.stack([ref_router_head(q[b, h], k[b, h], r.gate_tanh[h], r.gate_sigmoid[h],
                                                                  r.gate_out[h])[1] for h in range(q.shape[1])])
                                     for b in range(q.shape[0])]) * q.shape[2]
    return out


def distill_your_model(ns: dict, out: str) -> None:
    model, fresh, held_out = ns["model"], ns["fresh"], ns["held_out"]
    # the artifact holds the trained routers and surrogates: with the same base weights, the same model
    trained, loaded = model.state_dict(), fresh.state_dict()
    assert trained.keys() == loaded.keys()
    for key in trained:
        assert_close(loaded[key], trained[key], msg=key)
    layers = prime_layers(fresh)
    assert {layer.policy.name for layer in layers.values()} == {"routed"}
    low, high = next(iter(layers.values())).thresholds
    assert all(layer.thresholds == (low, high) for layer in layers.values())
    assert printed(r"tau_low (\S+), tau_high (\S+)$", out).groups() == (f"{low:.3g}", f"{high:.3g}")

    # the report printed is the routing of held_out[0] at those thresholds
    rows = routing_rows(out)
    for path, s in reference_saliencies(fresh, held_out[0]).items():
        exact, mean = int((s >= high).sum()), int((s <= low).sum())
        assert rows[path] == (mean, s.numel() - mean - exact, exact), path
    total = rows["total"]
    assert total == tuple(map(sum, zip(*(rows[path] for path in layers))))
    assert total[2] > 0 and total[0] > 0  # the sharpened heads run exact, not every head is pooled

    # calibrated on the held-out inputs, with every layer exact: a quarter of their heads exact, half mean-pooled
    primeify.set_policy(fresh, "exact")
    s = torch.cat([t.flatten() for x in held_out for t in reference_saliencies(fresh, x).values()])
    assert (int((s >= high).sum()), int((s <= low).sum())) == (s.numel() // 4, s.numel() // 2)


CLAIMS = {"wrap_and_route.py": wrap_and_route, "distill_your_model.py": distill_your_model}


@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.name)
def test_the_example_shows_what_it_says(script, capsys):
    assert script.name in CLAIMS, f"{script.name}: add the check of what it shows to CLAIMS"
    ns = runpy.run_path(str(script), run_name="__main__")
    CLAIMS[script.name](ns, capsys.readouterr().out)


def test_the_gpu_script_names_only_options_the_command_line_has():
    import shlex

    from primeify.cli import _build_parser

    text = (Path(__file__).resolve().parents[1] / "examples" / "bench_gpu.sh").read_text().replace("\\\n", " ")
    commands = [shlex.split(line)[1:] for line in text.splitlines() if line.startswith("primeify ")]
    assert len(commands) == 2
    parser = _build_parser()
    for argv in commands:
        parser.parse_args(argv)  # an unknown or misspelt option exits with status 2
