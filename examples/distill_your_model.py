"""Distil routers and surrogates for your own model with the generic adapter.

    python examples/distill_your_model.py

Any attention with a fused ``qkv`` Linear, optional ``q_norm``/``k_norm``, an optional RoPE and
``proj`` works; name the global-attention modules by path or ``re:`` pattern.
"""

import tempfile

import torch
from torch import nn

import primeify
from primeify.distill import Distiller
from primeify.evaluate.calibrate import calibrate_thresholds
from primeify.layers.reference import ReferenceAttention
from primeify.model.export import write_thresholds
from primeify.pipeline.recipe import validate_recipe


class TinyViT(nn.Module):
    """Stand-in for your model: 4 pre-norm blocks over (B, N, C) tokens."""

    def __init__(self, dim: int = 64, heads: int = 4) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(nn.ModuleDict({"norm": nn.LayerNorm(dim), "attn": ReferenceAttention(dim, heads, rope=False)})
                                    for _ in range(4))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = x + block["attn"](block["norm"](x))
        return x


def sharpen(attn: ReferenceAttention, heads: list[int], factor: float) -> None:
    """Scale the q and k rows of ``heads``: their attention becomes selective, as trained heads often are
    (a random model's heads all attend almost uniformly, and a router rightly sends them all to mean pooling)."""
    d = attn.head_dim
    with torch.no_grad():
        for h in heads:
            for part in (0, 1):  # the qkv rows are [q | k | v], heads contiguous
                attn.qkv.weight[part * attn.num_heads * d + h * d:part * attn.num_heads * d + (h + 1) * d] *= factor


torch.manual_seed(0)
model = TinyViT().eval()
sharpen(model.blocks[1]["attn"], [0, 1], 6.0)
sharpen(model.blocks[3]["attn"], [2], 6.0)
centres = torch.randn(8, 64, generator=torch.Generator().manual_seed(99)) * 2  # tokens in 8 clusters: structure to find


def batch(i: int) -> dict[str, torch.Tensor]:  # your data
    g = torch.Generator().manual_seed(i)
    return {"images": centres[torch.randint(0, 8, (256,), generator=g)] + 0.5 * torch.randn(256, 64, generator=g)}


forward = lambda m, x: {"out": m(x)}  # noqa: E731 (how primeify calls your model: inputs -> dict of outputs)
# Relative saliency (multiples of uniform attention) and thresholds calibrated on held-out inputs: a quarter of
# the heads exact, half on mean pooling, the rest on the learned surrogate.
primeify.wrap(model, "generic", config={"targets": [r"re:blocks\.\d*[13]\.attn"], "saliency": "relative"})
data, held_out = [batch(i) for i in range(16)], [batch(100 + i)["images"][None] for i in range(4)]
recipe = validate_recipe({"backbone": "generic", "distill": {"stage1": {"epochs": 3}, "stage2": {"epochs": 1}}})

with tempfile.TemporaryDirectory() as out:
    stages = Distiller(model, forward, data, recipe["distill"], out, batch_size=4).fit()
    print({s.name: s.losses for s in stages})
    tau = calibrate_thresholds(model, forward, held_out, exact_fraction=0.25, mean_fraction=0.5)
    primeify.save(model, out + "/artifact")  # routers and surrogates only: safetensors + JSON
    write_thresholds(out + "/artifact", *tau, record={"exact_fraction": 0.25, "mean_fraction": 0.5})

    torch.manual_seed(0)  # the same base weights, as when you load your checkpoint again
    fresh = TinyViT().eval()
    sharpen(fresh.blocks[1]["attn"], [0, 1], 6.0)
    sharpen(fresh.blocks[3]["attn"], [2], 6.0)
    fresh = primeify.wrap(fresh, artifact=out + "/artifact")  # routed policy, frozen thresholds
with torch.no_grad():
    fresh(held_out[0])
print(f"thresholds (relative saliency): tau_low {tau[0]:.3g}, tau_high {tau[1]:.3g}")
print(primeify.format_routing_report(primeify.routing_report(fresh)))
