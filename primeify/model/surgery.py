"""Surgery: put `PrimeAttention` into a model and take it out again.

`wrap` runs every check (backbone, targets, module shapes, artifact) before it changes anything,
then swaps each target for a `PrimeAttention` holding the original as ``base`` and freezes every
parameter but the new ones. `unwrap` puts the very same original objects back and restores each
parameter's ``requires_grad``. `load` brings an artifact back (`primeify.model.export` reads and writes them).
The state a wrapped model carries is `primeify.model.state`'s.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, cast

import torch
from torch import nn

from ..adapters import Adapter, find_targets
from ..errors import AlreadyWrappedError, InputError, NotWrappedError
from ..layers.attention import PrimeAttention
from ..layers.config import PrimeConfig, check_thresholds
from ..layers.gate import CACHE_NAME, AutoGate
from ..layers.modes import MODE_NAMES
from ..layers.policy import Policy, StaticPolicy, make_policy
from .export import read_artifact
from .state import MERGE_STATE, WrapState, check_not_merged, prime_layers, replace_module

__all__ = ["wrap", "unwrap", "load", "set_policy", "temporary_policy", "apply_thresholds", "apply_probe_budget",
           "routing_report", "mode_counts", "format_routing_report", "prime_layers", "share_gate", "min_tokens_set_to",
           "replace_module", "check_not_merged", "MERGE_STATE"]


def wrap(
    model: nn.Module,
    backbone: str | None = None,
    *,
    config: PrimeConfig | Mapping[str, Any] | None = None,
    artifact: str | Path | None = None,
) -> nn.Module:
    """Replace the global attention of ``model`` with `PrimeAttention`, in place.

    Args:
        model: the model; changed in place and returned.
        backbone: adapter name (see `list_backbones`); detected from the module tree when None.
        config: `PrimeConfig` or a dict of its fields. An artifact's own config takes precedence.
        artifact: folder written by `primeify.save`; loads its routers, surrogates and thresholds
            and switches to the ``routed`` policy. Without one the policy is ``exact``.

    Raises:
        AlreadyWrappedError, BackboneMismatchError, TargetNotFoundError, UnsupportedModuleError,
        ArtifactError: before anything in ``model`` has changed.
        MergingError: the model is token-merged (`primeify.merge_tokens`): wrap first, then merge.
    """
    check_not_merged(model, "wrapped")  # merging goes around the wrapped layers, not inside them
    if prime_layers(model) or hasattr(model, "primeify_state"):
        raise AlreadyWrappedError(
            f"{type(model).__name__} already holds PrimeAttention layers; call primeify.unwrap(model) first, "
            "or primeify.load(model, artifact) to load other weights into the wrapped model"
        )
    loaded = read_artifact(artifact) if artifact is not None else None
    if loaded is not None:
        backbone = backbone or loaded.backbone
        config = loaded.config
    config = PrimeConfig.from_any(config)
    adapter, paths = find_targets(model, backbone, config.targets)

    with torch.random.fork_rng(devices=[]):
        torch.random.default_generator.manual_seed(config.seed)
        primes = {p: PrimeAttention(m, adapter.spec(model, p, m), config, path=p)
                  for p, m in ((p, model.get_submodule(p)) for p in paths)}
    if loaded is not None:
        loaded.check_against(model, adapter.name, primes)

    # Every check has passed: change the model.
    flags = {name: p.requires_grad for name, p in model.named_parameters()}
    model.requires_grad_(False)
    for path, prime in primes.items():
        replace_module(model, path, prime)
        for param in prime.prime_parameters().values():
            param.requires_grad_(True)
    state = WrapState(adapter.name, config, flags)
    if isinstance(adapter, Adapter):  # it knows the frame layout, whose special tokens the strided mode keeps
        state.hooks.append(model.register_forward_pre_hook(_frame_layout_hook(adapter, list(primes.values())),
                                                           with_kwargs=True))
    setattr(model, "primeify_state", state)  # a plain attribute: no Module or Tensor
    if loaded is not None:
        loaded.load_into(primes)
    share_gate(model, AutoGate(loaded.path / CACHE_NAME, loaded.mix) if loaded is not None else AutoGate())
    return model


def _frame_layout_hook(adapter: Adapter, layers: list[PrimeAttention]) -> Callable[..., None]:
    """A forward pre-hook giving ``layers`` the (tokens per frame, special tokens) of the images, the first tensor
    argument of at least 4 dimensions (..., 3, H, W); None without one, and the strided mode keeps every
    ``key_stride``-th token of the sequence instead."""
    def hook(module: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
        images = next((a for a in (*args, *kwargs.values()) if isinstance(a, torch.Tensor) and a.ndim >= 4), None)
        layout = None if images is None else (adapter.tokens_per_frame(images.shape[-2], images.shape[-1]),
                                              adapter.special_tokens)
        for layer in layers:
            layer.frame_layout = layout

    return hook


def share_gate(model: nn.Module, gate: AutoGate) -> None:
    """Give every layer of ``model`` the one `AutoGate` that measures ``min_tokens: auto`` for all of them."""
    for layer in prime_layers(model, required=True).values():
        layer.auto_gate = gate


def unwrap(model: nn.Module) -> nn.Module:
    """Put the original attention modules back (the same objects) and restore ``requires_grad``."""
    layers = prime_layers(model)
    if not layers:
        raise NotWrappedError(f"{type(model).__name__} holds no PrimeAttention layer; nothing to unwrap")
    for path, prime in layers.items():
        replace_module(model, path, prime.base)
    state: WrapState | None = model.__dict__.pop("primeify_state", None)
    if state is not None:
        for hook in state.hooks:
            hook.remove()
        for name, param in model.named_parameters():
            param.requires_grad_(state.requires_grad.get(name, param.requires_grad))
    return model


def load(model: nn.Module, path: str | Path) -> nn.Module:
    """Bring an artifact back: wraps a plain model, or loads into an already wrapped one (built with the same
    config)."""
    check_not_merged(model, "loaded into")
    layers = prime_layers(model)
    if not layers:
        return wrap(model, artifact=path)
    artifact = read_artifact(path)
    artifact.check_against(model, cast(WrapState, model.primeify_state).backbone, layers)
    artifact.load_into(layers)
    return model


def set_policy(model: nn.Module, policy: str, **kwargs: Any) -> nn.Module:
    """Switch every PrimeAttention layer to ``policy`` (`POLICY_NAMES`, or "static").

    ``routed`` is each layer's own criterion (`PrimeConfig.criterion`): the router's saliency (also by the name
    ``saliency``) or the probe (``probe``). ``saliency`` and ``soft`` route at each layer's thresholds, also after
    a later `apply_thresholds`, unless ``tau_low``/``tau_high`` override them; ``probe`` at each layer's budget
    (`apply_probe_budget`) unless ``budget`` overrides it; the soft temperature, the probe's rows and modes default
    to the layer's config; ``fixed`` takes ``fractions=(mean, surrogate, exact[, strided])``; ``static`` runs each
    layer's static plan (`primeify.model.static`). All layers are validated before any is switched.
    """
    layers = prime_layers(model, required=True)
    if policy == "static":
        missing = [path for path, layer in layers.items() if layer.static_plan is None]
        if missing or kwargs:
            raise InputError(f"policy 'static' takes no options and runs each layer's own plan; layers without one: "
                             f"{missing[:3]} (derive one with `primeify calibrate --static` or primeify.model.static.apply_plan)")
        policies: dict[str, Policy] = {path: cast(StaticPolicy, layer.static_plan) for path, layer in layers.items()}
    else:
        policies = {path: make_policy(policy, layer.config, **kwargs) for path, layer in layers.items()}
    for path, layer in layers.items():
        layer.policy = policies[path]
    return model


def apply_thresholds(model: nn.Module, tau_low: float, tau_high: float) -> nn.Module:
    """Give every layer the routing thresholds (``tau_low``, ``tau_high``): what its ``routed`` and ``soft``
    policies without thresholds of their own route at from the next forward on, the current policy included
    (an artifact on disk: `primeify.model.export.write_thresholds`).

    Args:
        model: a wrapped model.
        tau_low: saliency at or below which a head is mean-pooled, in the layers' saliency units.
        tau_high: saliency at or above which a head runs exact attention.
    """

    layers = prime_layers(model, required=True).values()
    for layer in layers:  # every layer checked before any changes
        check_thresholds(tau_low, tau_high, layer.config.saliency)
    for layer in layers:
        layer.set_thresholds(tau_low, tau_high)
    return model


def apply_probe_budget(model: nn.Module, budget: float) -> nn.Module:
    """Give every layer the probe budget ``budget``: what its ``probe`` policy (``routed`` under the probe criterion)
    without a budget of its own routes at from the next forward on (`primeify.evaluate.calibrate.calibrate_probe_budget`).

    Raises:
        ValueError: ``budget`` is not a number >= 0; no layer has changed (the first one refuses it).
    """
    for layer in prime_layers(model, required=True).values():
        layer.set_probe_budget(budget)
    return model


@contextlib.contextmanager
def temporary_policy(model: nn.Module, policy: str, **kwargs: Any) -> Iterator[nn.Module]:
    """`set_policy` for the duration of a ``with`` block; every layer gets its previous policy back after it
    (like peft's ``disable_adapter``)."""
    layers = prime_layers(model, required=True)
    saved = {path: layer.policy for path, layer in layers.items()}
    set_policy(model, policy, **kwargs)
    try:
        yield model
    finally:
        for path, layer in layers.items():
            layer.policy = saved[path]


def mode_counts(model: nn.Module) -> dict[str, dict[str, int]]:
    """Per layer path: heads sent to each mode (``mean``, ``surrogate``, ``exact``) in the last forward."""
    return {row["layer"]: {mode: row[mode] for mode in MODE_NAMES} for row in routing_report(model)}


def routing_report(model: nn.Module) -> list[dict[str, Any]]:
    """Per layer: heads sent to each mode in the last forward, summed over the batch."""
    rows = []
    for path, layer in prime_layers(model, required=True).items():
        modes = layer.last_modes
        counts = [0] * len(MODE_NAMES) if modes is None else torch.bincount(modes.flatten(), minlength=len(MODE_NAMES)).tolist()
        rows.append({
            "layer": path,
            "policy": layer.policy.name,
            "heads": layer.num_heads,
            "samples": 0 if modes is None else modes.shape[0],
            **dict(zip(MODE_NAMES, counts)),
        })
    return rows


def format_routing_report(rows: list[dict[str, Any]]) -> str:
    """The routing report as a plain-text table with a total row."""
    header = (f"{'layer':<40} {'policy':>7} {'mean':>6} {'surr.':>6} {'exact':>6} {'strid.':>6} {'exact %':>8}")
    lines = [header, "-" * len(header)]
    totals = dict.fromkeys(MODE_NAMES, 0)
    for row in [*rows, {"layer": "total", "policy": "", **{m: 0 for m in MODE_NAMES}}]:
        if row["layer"] == "total":
            row = {**row, **totals}
        else:
            totals = {m: totals[m] + row[m] for m in MODE_NAMES}
        share = 100 * row["exact"] / max(1, sum(row[m] for m in MODE_NAMES))
        lines.append(f"{row['layer']:<40} {row['policy']:>7} {row['mean']:>6} {row['surrogate']:>6} {row['exact']:>6} "
                     f"{row['strided']:>6} {share:>7.1f}%")
    return "\n".join(lines)


@contextlib.contextmanager
def min_tokens_set_to(layers: Iterable[PrimeAttention], value: int | str) -> Iterator[None]:
    """Temporarily give ``layers`` another ``min_tokens`` gate (0: always route; N + 1: never at N tokens)."""
    layers = list(layers)
    saved = [layer.min_tokens for layer in layers]
    for layer in layers:
        layer.set_min_tokens(value)
    try:
        yield
    finally:
        for layer, old in zip(layers, saved):
            layer.set_min_tokens(old)
