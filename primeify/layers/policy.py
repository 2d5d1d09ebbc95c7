"""Routing policies: how saliencies s (B, H) become one compute mode per (sample, head).

- ``exact``: every head runs exact softmax attention; the wrapped model is the original one
  (``observe=True`` also records the routers' saliencies, for calibration).
- ``routed``: the paper's thresholds, ``s >= tau_high`` exact, ``tau_low < s < tau_high``
  surrogate, ``s <= tau_low`` mean pooling. Each sample of a batch is routed on its own.
- ``soft``: training-time mixture of all three modes (see `SoftPolicy.weights`).
- ``fixed``: each sample's heads ranked by saliency and split in given proportions, for
  benchmarks and calibration while routers are untrained.
- ``probe``: the measured criterion: each head to the cheapest mode whose error, estimated from a few exact
  attention rows, is under a budget (`ProbePolicy`); ``observe=True`` records the estimates beside exact attention.
- ``static``: one mode per head, the same for every input (`primeify.model.static` derives plans): no
  routing decision at inference, the router run only for the surrogate heads.

``routed`` is the layer's own criterion (`PrimeConfig.criterion`): the router's saliency at thresholds
(`RoutedPolicy`; also by the name ``saliency``, whatever the criterion), or the probe (`ProbePolicy`).
``routed``, ``soft`` and ``probe`` without thresholds or a budget of their own (the default) follow those of
the layer they run in, which it passes to ``assign``/``weights`` at every forward
(`PrimeAttention.set_thresholds`, `PrimeAttention.set_probe_budget`).

A `LayerPolicy` computes the layer itself from its q, k, v: distillation's stage 1
(`primeify.distill.stage1.Stage1Policy`) is one, set by the trainer as a policy object.

Every policy routes a layer's forward itself (`PrimeAttention.forward` only dispatches): ``gated`` says whether the
layer's ``min_tokens`` gate applies (below it the original attention runs instead), and ``route(layer, x, call)``
returns the merged output of the heads (B, N, H, d), or None for "run the original module", the modes (B, H) and
the saliencies (B, H) to record (None where no router decided). The policies call back into the layer's helpers
(its router, its modes, its checks); this module never imports the layer's.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Union

import torch
from torch import Tensor

from ..errors import InputError
from ..seeds import derive_seed
from .config import PrimeConfig, check_thresholds
from .modes import (
    BINARY,
    COST_RANK,
    EXACT,
    MEAN,
    PAPER_STAGE2,
    SURROGATE,
    THREE_MODES,
    Mode,
    Routing,
    all_exact,
    split_counts,
)
from .probe_policy import ProbePolicy

if TYPE_CHECKING:
    from .attention import PrimeAttention
    from .spec import BoundCall

__all__ = ["ExactPolicy", "RoutedPolicy", "SoftPolicy", "FixedPolicy", "LayerPolicy", "StaticPolicy", "Policy",
           "POLICY_NAMES", "Thresholds", "make_policy"]

def _by_saliency(layer: PrimeAttention, q: Tensor, k: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    """The router's routing vectors (B, H, N) and saliencies (B, H) in the layer's units, checked finite."""
    r, s = layer.router(q, k)  # (B, H, N), (B, H)
    layer._check_finite(x, s)
    return r, layer._saliency(s, x.shape[1])


@dataclass(frozen=True)
class ExactPolicy:
    """Every head exact. With ``observe`` the routers run beside it and their saliencies are kept
    (``last_saliency``), so thresholds can be calibrated on the teacher's own hidden states."""

    observe: bool = False
    name: ClassVar[str] = "exact"

    gated: ClassVar[bool] = False  # the layer's ``min_tokens`` gate: no, the original attention runs anyway

    def route(self, layer: PrimeAttention, x: Tensor, call: BoundCall) -> Routing:
        """The original module itself (exact means exact); with ``observe`` the routers' saliencies beside it."""
        s = None
        if self.observe:
            q, k, _ = layer.spec.qkv(layer.routed_base, x, call)  # (B, H, N, d)
            s = layer._saliency(layer.router(q, k)[1], x.shape[1])  # (B, H)
        return None, all_exact(layer, x), s


ORIGINAL = ExactPolicy()  # what a gated policy's layer runs below its min_tokens: the original attention


def _check_modes(modes: tuple[str, ...], allowed: tuple[tuple[str, ...], ...]) -> tuple[str, ...]:
    modes = tuple(modes)
    if modes not in allowed:
        raise InputError(f"modes {modes} are not a supported mix; allowed: {', '.join(map(str, allowed))}")
    return modes


Thresholds = tuple[float, float]  # (tau_low, tau_high), in the saliency units of the layer's config


@dataclass(frozen=True)
class _ThresholdPolicy:
    """A policy that routes at thresholds: its own where given, else those of the layer it runs in.

    Args:
        tau_low: an override of the layer's ``tau_low``; None: the layer's (`PrimeAttention.set_thresholds`).
        tau_high: an override of the layer's ``tau_high``; None: the layer's.
    """

    tau_low: float | None = None
    tau_high: float | None = None

    def __post_init__(self) -> None:
        if self.tau_low is not None and self.tau_high is not None:
            check_thresholds(self.tau_low, self.tau_high, saliency=None)  # units: the layer's config

    def routing_thresholds(self, thresholds: Thresholds | None = None) -> Thresholds:
        """The (tau_low, tau_high) this policy routes at: its own where set, else ``thresholds``.

        Args:
            thresholds: the layer's (tau_low, tau_high); may be left out when the policy has both of its own.

        Raises:
            ValueError: a threshold is neither the policy's nor given, or the pair they make is invalid.
        """
        if self.tau_low is not None and self.tau_high is not None:
            return self.tau_low, self.tau_high
        if thresholds is None:
            raise InputError(
                f"{type(self).__name__}(tau_low={self.tau_low}, tau_high={self.tau_high}) has no thresholds of its own: "
                "pass the layer's, thresholds=(tau_low, tau_high), or give the policy both"
            )
        low = thresholds[0] if self.tau_low is None else self.tau_low
        high = thresholds[1] if self.tau_high is None else self.tau_high
        check_thresholds(low, high, saliency=None)  # a one-sided override may cross the layer's other threshold
        return low, high


@dataclass(frozen=True)
class RoutedPolicy(_ThresholdPolicy):
    """``modes=BINARY`` routes every head below ``tau_high`` to mean pooling (no surrogate)."""

    modes: tuple[str, ...] = THREE_MODES
    name: ClassVar[str] = "routed"

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "modes", _check_modes(self.modes, (THREE_MODES, BINARY)))

    def assign(self, saliency: Tensor, thresholds: Thresholds | None = None) -> Tensor:
        """Modes (B, H) int64 from saliencies (B, H); the boundaries follow the paper's equation.

        Args:
            saliency: (B, H) saliencies in the layer's units.
            thresholds: the layer's (tau_low, tau_high), used where the policy has none of its own.
        """
        tau_low, tau_high = self.routing_thresholds(thresholds)
        modes = torch.full_like(saliency, SURROGATE if "surrogate" in self.modes else MEAN, dtype=torch.long)
        modes[saliency >= tau_high] = EXACT
        modes[saliency <= tau_low] = MEAN
        return modes

    gated: ClassVar[bool] = True  # the layer's ``min_tokens`` gate applies

    def route(self, layer: PrimeAttention, x: Tensor, call: BoundCall) -> Routing:
        """Each head to the mode its saliency falls in at the thresholds (the policy's own, else the layer's)."""
        q, k, v = layer.routed_qkv(x, call)  # (B, H, N, d) each
        r, s = _by_saliency(layer, q, k, x)
        modes = self.assign(s, layer.thresholds)
        return layer._routed(q, k, v, r, modes), modes, s


@dataclass(frozen=True)
class SoftPolicy(_ThresholdPolicy):
    """Differentiable routing for training.

    With u = log s, each head's output is ``w_mean * mean + w_sur * surrogate + w_exact * exact``:

        w_exact = sigmoid((u - log tau_high) / T)
        w_mean  = sigmoid((log tau_low - u) / T)
        w_sur   = 1 - w_exact - w_mean

    Gating in log-saliency matches the thresholds' spread (s lies in [1/N, 1]). Because
    tau_low < tau_high, w_exact + w_mean < 1, so all three weights are positive and sum to 1, and
    as T -> 0 the mixture becomes the routed policy. All modes run for all heads: training cost.
    With ``modes=PAPER_STAGE2`` (the paper's stage 2) only surrogate and exact attention mix,
    ``w_sur = 1 - w_exact``, and mean pooling comes in at export, untrained; with ``modes=BINARY``
    only mean pooling and exact attention, ``w_mean = 1 - w_exact``.
    """

    temperature: float = PrimeConfig.soft_temperature
    modes: tuple[str, ...] = THREE_MODES
    name: ClassVar[str] = "soft"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.temperature <= 0:
            raise InputError(f"soft temperature must be > 0, got {self.temperature}")
        object.__setattr__(self, "modes", _check_modes(self.modes, (THREE_MODES, PAPER_STAGE2, BINARY)))

    def weights(self, saliency: Tensor, thresholds: Thresholds | None = None) -> Tensor:
        """Mixture weights (B, H, 3) in mode order (mean, surrogate, exact).

        Args:
            saliency: (B, H) saliencies in the layer's units.
            thresholds: the layer's (tau_low, tau_high), used where the policy has none of its own.
        """
        tau_low, tau_high = self.routing_thresholds(thresholds)
        u = saliency.clamp_min(1e-12).log()
        w_exact = torch.sigmoid((u - math.log(tau_high)) / self.temperature)
        if self.modes == PAPER_STAGE2:
            w_mean = torch.zeros_like(w_exact)
        elif self.modes == BINARY:
            w_mean = 1.0 - w_exact
        else:
            w_mean = torch.sigmoid((math.log(max(tau_low, 1e-12)) - u) / self.temperature)
        return torch.stack([w_mean, 1.0 - w_exact - w_mean, w_exact], dim=-1)

    def assign(self, saliency: Tensor, thresholds: Thresholds | None = None) -> Tensor:
        """The dominant mode of each head, for routing reports (arguments as `weights`)."""
        return self.weights(saliency, thresholds).argmax(dim=-1)

    gated: ClassVar[bool] = False  # the layer's ``min_tokens`` gate: no, training mixes the modes at every length

    def route(self, layer: PrimeAttention, x: Tensor, call: BoundCall) -> Routing:
        """Every mode for every head, mixed by `weights`; the dominant mode of each head recorded."""
        q, k, v = layer.routed_qkv(x, call)  # (B, H, N, d) each
        r, s = _by_saliency(layer, q, k, x)
        y = layer._soft(q, k, v, r, self.weights(s, layer.thresholds))
        return y, self.assign(s, layer.thresholds), s


@dataclass(frozen=True)
class FixedPolicy:
    """Each sample's heads split in ``fractions`` (mean, surrogate, exact), or (mean, surrogate, exact, strided) in
    `Mode` order: the most salient exact, the next strided, the next surrogate, the rest mean (the cost order);
    with ``order="random"`` by a random ranking instead: the random-assignment baseline.

    The random ranking is drawn afresh for every layer, every call and every sample of a batch, each from
    ``derive_seed("random-heads", seed, layer, call, sample)``: reproducible for the same sequence of calls, and
    never one pattern shared by all layers and samples. Each layer gets its own policy object (`make_policy`),
    whose call counter starts at 0.
    """

    fractions: tuple[float, ...] = (0.5, 0.42, 0.08)
    order: str = "saliency"
    seed: int = 0
    name: ClassVar[str] = "fixed"
    _calls: Iterator[int] = field(default_factory=itertools.count, init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        fractions = tuple(float(f) for f in self.fractions)
        if len(fractions) not in (3, 4) or any(f < 0 or not math.isfinite(f) for f in fractions):
            raise InputError(f"fractions must be three or four non-negative numbers (mean, surrogate, exact[, strided]), "
                             f"got {self.fractions}")
        if abs(sum(fractions) - 1.0) > 1e-6:
            raise InputError(f"fractions (mean, surrogate, exact[, strided]) must sum to 1, got {self.fractions} "
                             f"(sum {sum(fractions):.6g})")
        object.__setattr__(self, "fractions", fractions)
        if self.order not in ("saliency", "random"):
            raise InputError(f"order must be 'saliency' or 'random', got {self.order!r}")
        if self.seed < 0:
            raise InputError(f"seed must be >= 0, got {self.seed}")

    def assign(self, saliency: Tensor, layer: str = "") -> Tensor:
        """Modes (B, H): the most salient heads of each sample exact, the next strided, the next surrogate, the rest
        mean.

        Args:
            saliency: (B, H) saliencies (any units: only their order counts).
            layer: the layer's path; a part of the random ranking's seed.
        """
        counts = split_counts(saliency.shape[-1], self.fractions)  # in Mode order
        if self.order == "random":
            call, where = next(self._calls), zlib.crc32(layer.encode())
            draws = [torch.rand(saliency.shape[-1], generator=torch.Generator().manual_seed(
                derive_seed("random-heads", seed=self.seed, layer=where, call=call, sample=b))) for b in range(len(saliency))]
            saliency = torch.stack(draws).to(saliency.device)  # (B, H)
        rank = saliency.argsort(dim=-1, descending=True).argsort(dim=-1)  # (B, H): 0 = most salient
        modes = torch.full_like(rank, MEAN)
        below = 0  # heads more salient than the current mode's
        for mode in sorted(Mode, key=COST_RANK.__getitem__, reverse=True)[:-1]:  # exact, strided, surrogate
            count = counts[mode] if mode < len(counts) else 0
            modes[(rank >= below) & (rank < below + count)] = mode
            below += count
        return modes

    gated: ClassVar[bool] = True  # the layer's ``min_tokens`` gate applies

    def route(self, layer: PrimeAttention, x: Tensor, call: BoundCall) -> Routing:
        """Each sample's heads split in the policy's fractions by their saliency (or a random ranking)."""
        q, k, v = layer.routed_qkv(x, call)  # (B, H, N, d) each
        r, s = _by_saliency(layer, q, k, x)
        modes = self.assign(s, layer=layer.path)
        return layer._routed(q, k, v, r, modes), modes, s


@dataclass(frozen=True)
class StaticPolicy:
    """One mode per head, the same for every input (`Mode` values, head order)."""

    modes: tuple[int, ...]
    name: ClassVar[str] = "static"

    def __post_init__(self) -> None:
        modes = tuple(int(m) for m in self.modes)
        if not modes or any(m not in tuple(Mode) for m in modes):
            raise InputError(f"a static plan needs one mode per head, each 0 (mean), 1 (surrogate), 2 (exact) or 3 "
                             f"(strided); got {self.modes}")
        object.__setattr__(self, "modes", modes)

    def heads(self, mode: int) -> list[int]:
        """The heads frozen to ``mode``."""
        return [h for h, m in enumerate(self.modes) if m == mode]

    def assign(self, batch: int, device: torch.device | str = "cpu") -> Tensor:
        """Modes (B, H) for a batch of ``batch`` samples: the plan, for every sample."""
        return torch.tensor(self.modes, dtype=torch.long, device=device).expand(batch, -1)

    gated: ClassVar[bool] = True  # the layer's ``min_tokens`` gate applies

    def route(self, layer: PrimeAttention, x: Tensor, call: BoundCall) -> Routing:
        """The frozen plan: no routing decision, no saliency."""
        q, k, v = layer.routed_qkv(x, call)  # (B, H, N, d) each
        y = layer._static(q, k, v, self)
        if not torch.compiler.is_compiling():  # a data-dependent check: outside compiled graphs only
            # Every mode mixes all tokens (a mean, a softmax over the keys, the router's pooling), so a NaN or Inf
            # anywhere reaches the first token's output of every head: (B, H) values, not the whole output.
            layer._check_finite(x, y[:, 0].sum(dim=-1, dtype=torch.float32))
        return y, self.assign(x.shape[0], x.device), None


class LayerPolicy:
    """A policy that computes the layer from its q, k, v itself (stage 1 of distillation is one).

    `forward_layer` gets the layer and its q, k, v (B, H, N, d) and returns the attention output
    (B, H, N, d) and the routers' saliencies (B, H) in the router's own units; the layer records every
    head as exact.
    """

    name: ClassVar[str] = "layer"

    def forward_layer(self, layer: Any, q: Tensor, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    gated: ClassVar[bool] = False  # the layer's ``min_tokens`` gate: no, the policy computes the layer at every length

    def route(self, layer: PrimeAttention, x: Tensor, call: BoundCall) -> Routing:
        """`forward_layer`'s output, every head recorded exact beside the routers' saliencies."""
        q, k, v = layer.routed_qkv(x, call)  # (B, H, N, d) each
        out, s = self.forward_layer(layer, q, k, v)  # (B, H, N, d), (B, H)
        layer._check_finite(x, s)
        return out.transpose(1, 2), all_exact(layer, x), layer._saliency(s, x.shape[1])  # (B, N, H, d)


Policy = Union[ExactPolicy, RoutedPolicy, SoftPolicy, FixedPolicy, ProbePolicy, StaticPolicy, LayerPolicy]
_POLICIES: dict[str, type] = {p.name: p for p in (ExactPolicy, RoutedPolicy, SoftPolicy, FixedPolicy, ProbePolicy)}
_POLICIES["saliency"] = RoutedPolicy  # the paper's criterion by name, whatever the layer's own
POLICY_NAMES = tuple(_POLICIES)


def make_policy(policy: "str | Policy", config: PrimeConfig | None = None, **kwargs: Any) -> Policy:
    """Build a policy by name; its options are its dataclass fields.

    Args:
        policy: a name of `POLICY_NAMES`, or a policy object (returned as it is). ``routed`` is the config's
            criterion: `RoutedPolicy`, or `ProbePolicy` where ``config.criterion`` is ``"probe"``.
        config: the layer's build config: the routing's modes, the soft temperature and the probe's rows and modes
            unless given. Thresholds and budgets are not taken from it: a policy without its own routes at the
            layer's (`PrimeAttention.set_thresholds`, `PrimeAttention.set_probe_budget`).
        **kwargs: fields of the policy's class (e.g. ``fractions`` of ``fixed``, ``tau_low`` to override the layer's).
    """
    if not isinstance(policy, str):
        if kwargs:
            raise TypeError("pass keyword arguments with a policy name, not with a policy object")
        return policy
    if policy not in _POLICIES:
        raise InputError(f"unknown policy {policy!r}; allowed: {', '.join(POLICY_NAMES)}")
    config = config or PrimeConfig()
    cls = ProbePolicy if policy == "routed" and config.criterion == "probe" else _POLICIES[policy]
    allowed = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        what = f"policy {policy!r}" + (" (criterion probe: a ProbePolicy)" if cls is not _POLICIES[policy] else "")
        raise TypeError(f"{what} takes {allowed}, got unknown {unknown}")
    return cls(**{**_config_defaults(allowed, config), **kwargs})


def _config_defaults(fields: list[str], config: PrimeConfig) -> dict[str, Any]:
    """The values of a policy's ``fields`` that the build config decides (it never changes after wrapping)."""
    defaults = {"modes": BINARY if config.routing == "binary" else THREE_MODES, "temperature": config.soft_temperature,
                "rows": config.probe_rows, "cheap": tuple(config.probe_modes.split("+"))}
    return {name: value for name, value in defaults.items() if name in fields}
