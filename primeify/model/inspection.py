"""`primeify.inspect`: what a wrap would do to a model, without changing it."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import nn

from ..adapters import Adapter, find_targets
from ..layers.config import PrimeConfig
from ..layers.router import HeadRouter
from ..layers.surrogate import SurrogateAttention

__all__ = ["inspect", "format_inspection"]


def _added_parameters(num_heads: int, head_dim: int, config: PrimeConfig) -> int:
    # Built on the meta device: exact counts, no memory, no initialisation work.
    router = HeadRouter(num_heads, head_dim, config.router_hidden, device="meta")
    surrogate = SurrogateAttention(num_heads, head_dim, config.surrogate_hidden, device="meta")
    return sum(p.numel() for m in (router, surrogate) for p in m.parameters())


def inspect(model: nn.Module, backbone: str | None = None, *,
            config: PrimeConfig | Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The targets a wrap would replace, their heads and head size, tokens per frame at the
    backbone's default resolution, and the parameters a wrap would add. ``model`` is not changed.

    Raises:
        BackboneMismatchError, TargetNotFoundError, UnsupportedModuleError, ValueError: as `primeify.wrap` would.
    """
    config = PrimeConfig.from_any(config)
    adapter, paths = find_targets(model, backbone, config.targets)
    layers: list[dict[str, Any]] = []
    for path in paths:
        module = model.get_submodule(path)
        spec = adapter.spec(model, path, module)
        spec.check(module, path)
        heads, head_dim = spec.num_heads(module), spec.head_dim(module)
        layers.append({"path": path, "class": type(module).__name__, "heads": heads, "head_dim": head_dim,
                       "added_parameters": _added_parameters(heads, head_dim, config)})
    resolution, tokens = None, None
    if isinstance(adapter, Adapter) and adapter.default_resolution:  # a surgery-only adapter (generic) knows none
        resolution, tokens = list(adapter.default_resolution), adapter.tokens_per_frame()
    base_params = sum(p.numel() for p in model.parameters())
    added = sum(layer["added_parameters"] for layer in layers)
    return {
        "backbone": adapter.name,
        "model_class": type(model).__name__,
        "targets": len(layers),
        "layers": layers,
        "heads_total": sum(layer["heads"] for layer in layers),
        "default_resolution": resolution,
        "tokens_per_frame": tokens,
        "base_parameters": base_params,
        "added_parameters": added,
        "added_fraction": added / max(1, base_params),
    }


def format_inspection(info: dict[str, Any]) -> str:
    """`inspect`'s result as a human table."""
    lines = [f"backbone: {info['backbone']} ({info['model_class']})"]
    if info["tokens_per_frame"] is not None:
        h, w = info["default_resolution"]
        lines.append(f"tokens per frame at {h}x{w}: {info['tokens_per_frame']}")
    lines += [f"global-attention targets: {info['targets']} ({info['heads_total']} heads)", ""]
    header = f"{'target':<48} {'class':<20} {'heads':>5} {'head_dim':>8} {'added params':>13}"
    lines += [header, "-" * len(header)]
    for layer in info["layers"]:
        lines.append(f"{layer['path']:<48} {layer['class']:<20} {layer['heads']:>5} {layer['head_dim']:>8} "
                     f"{layer['added_parameters']:>13,}")
    lines.append("")
    lines.append(f"base parameters {info['base_parameters']:,}; a wrap adds {info['added_parameters']:,} "
                 f"({100 * info['added_fraction']:.2f} %)")
    return "\n".join(lines)
