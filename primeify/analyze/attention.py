"""How structured a model's global attention is: per head, its largest weights and its entropy.

For every global-attention layer (the adapter's targets) and head, over the queries of a forward
pass: the mean of each query's largest attention weight, the mean entropy of each query's
attention normalised by that of uniform attention (log N, so 1.0 is uniform), and the saliency
the router estimates, ``max_k max_q A[q, k]``. A head counts as *selective* when its queries'
largest weight is on average at least 10 times uniform (10 / N): a router has something to find
there. Queries are taken in chunks, so no N x N matrix is held.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

if TYPE_CHECKING:
    from ..adapters import Adapter

__all__ = ["SELECTIVE_FACTOR", "head_statistics", "attention_structure", "format_attention_structure"]

SELECTIVE_FACTOR = 10.0


@torch.no_grad()
def head_statistics(q: Tensor, k: Tensor, scale: float, chunk: int = 256) -> dict[str, Tensor]:
    """Per-head statistics of softmax(q k^T * scale) for q, k (B, H, N, d); each value (B, H)."""
    B, H, N, _ = q.shape
    k_t = k.float().transpose(-1, -2)  # (B, H, d, N)
    top, entropy = q.new_zeros(B, H, dtype=torch.float32), q.new_zeros(B, H, dtype=torch.float32)
    saliency = q.new_zeros(B, H, dtype=torch.float32)
    for start in range(0, N, chunk):
        logits = q[:, :, start:start + chunk].float() @ k_t * scale  # (B, H, c, N)
        attn = logits.softmax(dim=-1)
        top += attn.amax(dim=-1).sum(dim=-1)
        entropy -= (attn * logits.log_softmax(dim=-1)).sum(dim=-1).sum(dim=-1)
        saliency = torch.maximum(saliency, attn.amax(dim=(-1, -2)))
    n = torch.tensor(float(N))
    return {"max_weight": top / N, "entropy": entropy / N / n.log(), "saliency": saliency, "tokens": torch.full((B, H), N)}


@torch.no_grad()
def attention_structure(adapter: Adapter, model: nn.Module, batches: Iterable[Tensor]) -> dict[str, Any]:
    """Per layer and head, `head_statistics` averaged over ``batches`` of images (B, S, 3, H, W).

    Returns ``{"layers": {path: {"max_weight": [...per head], "entropy": [...], "saliency": [...],
    "uniform": 1 / N, "selective_heads": n}}, "selective_share": share of all heads}``.
    """
    targets = adapter.targets(model)
    modules = dict(model.named_modules())
    sums: dict[str, dict[str, Tensor]] = {}
    counts: dict[str, int] = {}

    def hook(path: str, module: nn.Module, args: tuple, kwargs: dict) -> None:
        spec = adapter.spec(model, path, module)
        x, call = spec.bind(args, kwargs)
        q, k, _ = spec.qkv(module, x, call)
        stats = head_statistics(q, k, spec.scale(module))
        acc = sums.setdefault(path, {})
        for key, value in stats.items():
            acc[key] = acc.get(key, 0) + value.float().sum(0)
        counts[path] = counts.get(path, 0) + q.shape[0]

    handles = [modules[p].register_forward_pre_hook(lambda m, a, kw, p=p: hook(p, m, a, kw), with_kwargs=True)
               for p in targets]
    try:
        for images in batches:
            adapter.forward(model, images)
    finally:
        for handle in handles:
            handle.remove()
    layers: dict[str, Any] = {}
    selective = total = 0
    for path in targets:
        mean = {key: value / counts[path] for key, value in sums[path].items()}
        uniform = 1.0 / float(mean["tokens"].mean())
        chosen = int((mean["max_weight"] >= SELECTIVE_FACTOR * uniform).sum())
        selective, total = selective + chosen, total + mean["max_weight"].numel()
        layers[path] = {"max_weight": [round(float(v), 5) for v in mean["max_weight"]],
                        "entropy": [round(float(v), 4) for v in mean["entropy"]],
                        "saliency": [round(float(v), 4) for v in mean["saliency"]],
                        "uniform": uniform, "selective_heads": chosen}
    return {"layers": layers, "selective_share": selective / max(1, total), "selective_factor": SELECTIVE_FACTOR}


def format_attention_structure(report: dict[str, Any]) -> str:
    """One line per layer: the heads' largest weights (as multiples of uniform), entropy, selective count."""
    lines = [f"global attention structure (per head, mean over queries; selective: largest weight >= "
             f"{report['selective_factor']:g} x uniform)",
             f"{'layer':<32} {'tokens':>6} {'max weight / uniform (min-median-max)':>38} {'entropy / log N (min-max)':>26} "
             f"{'selective':>9}"]
    for path, row in report["layers"].items():
        ratios = sorted(v / row["uniform"] for v in row["max_weight"])
        ent = row["entropy"]
        lines.append(f"{path:<32} {round(1 / row['uniform']):>6} {ratios[0]:>14.1f} {ratios[len(ratios) // 2]:>11.1f} "
                     f"{ratios[-1]:>11.1f} {min(ent):>13.3f} {max(ent):>12.3f} "
                     f"{row['selective_heads']:>5}/{len(ratios)}")
    lines.append(f"selective heads: {100 * report['selective_share']:.1f} % of all global heads")
    return "\n".join(lines)
