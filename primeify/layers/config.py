"""`PrimeConfig`: the hyperparameters of the routers and surrogates that surgery inserts."""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..errors import InputError

__all__ = ["PrimeConfig", "check_thresholds", "SALIENCY_UNITS", "CRITERIA", "PROBE_MODES", "CHOICES", "BOUNDS"]

SALIENCY_UNITS = ("absolute", "relative")
CRITERIA = ("saliency", "probe")  # what decides a head's mode: the paper's router, or errors measured at probe rows
# The cheap modes the probe may choose (cheapest first, "+"-joined): every non-empty subset of the three.
PROBE_MODES = ("mean", "surrogate", "strided", "mean+surrogate", "mean+strided", "surrogate+strided",
               "mean+surrogate+strided")
# The allowed values of PrimeConfig's fields, in one place: the recipes' `surgery` section is derived from them.
CHOICES = {"saliency": SALIENCY_UNITS, "routing": ("three", "binary"), "query": ("pooled", "mean"),
           "context": ("routed", "mean"), "residual": (True, False), "surrogate": ("mlp", "linear"),
           "tuned_projections": (True, False), "criterion": CRITERIA, "probe_modes": PROBE_MODES}
BOUNDS = {"key_stride": (1, None), "probe_rows": (1, None), "probe_budget": (0.0, None), "router_hidden": (1, None),
          "surrogate_hidden": (1, None), "dropout": (0.0, 0.99), "min_tokens": (0, None),
          "soft_temperature": (1e-6, None), "seed": (0, None)}  # (minimum, maximum), inclusive


def check_thresholds(tau_low: float, tau_high: float, saliency: str | None = "absolute") -> None:
    """Raise ValueError unless ``0 <= tau_low < tau_high``, and ``tau_high <= 1`` for absolute saliencies
    (probabilities); relative ones (multiples of uniform attention) have no upper bound. ``None``: either."""
    upper = 1.0 if saliency == "absolute" else math.inf
    if not (0.0 <= tau_low < tau_high <= upper):
        bound = " <= 1 (absolute saliencies are probabilities)" if saliency == "absolute" else ""
        raise InputError(
            f"routing thresholds need 0 <= tau_low < tau_high{bound}, got tau_low={tau_low}, "
            f"tau_high={tau_high}; the paper's defaults are tau_low={PrimeConfig.tau_low}, "
            f"tau_high={PrimeConfig.tau_high} (absolute)"
        )


@dataclass(frozen=True)
class PrimeConfig:
    """What `primeify.wrap` builds into every target: frozen, so that layers may share one.

    ``tau_low``, ``tau_high``, ``probe_budget`` and ``min_tokens`` are the initial values of each layer's runtime
    settings; after wrapping they live on the layers (`PrimeAttention.set_thresholds`, `PrimeAttention.set_probe_budget`,
    `PrimeAttention.set_min_tokens`, `primeify.apply_thresholds`).

    Args:
        router_hidden: hidden size of each head's gated attention pooling (paper: 64).
        surrogate_hidden: hidden size of the surrogate's two MLPs (paper: 64).
        dropout: dropout inside the surrogate MLPs while training (paper: 0.1).
        tau_low: saliency at or below which a head is mean-pooled under the routed policy.
        tau_high: saliency at or above which a head runs exact softmax attention.
        saliency: the units thresholds are in. ``"absolute"``: the router's ``s = max_k r_k``, a
            probability (the paper's). ``"relative"``: ``s * N``, in multiples of uniform attention
            ``1 / N``. A softmax maximum falls as tokens are added, so absolute thresholds calibrated
            at one sequence length route differently at another; relative ones keep their meaning.
        soft_temperature: temperature of the soft policy's gates, in units of log-saliency.
        routing: ``"three"`` modes (the method), or ``"binary"``: exact or mean pooling only (ablation).
        query: the router's pooled query: ``"pooled"`` (gated attention pooling, the method) or
            ``"mean"`` (the mean query; ablation).
        context: the surrogate's context ``C``: ``"routed"`` (``r V``, the method) or ``"mean"`` (the mean
            of V; ablation).
        residual: the surrogate's gated per-token correction ``gamma * delta`` (False: ``C`` alone; ablation).
        surrogate: ``"mlp"`` (the method) or ``"linear"``: parameter-free linear attention with the
            head's own q and k, ``phi(q) (phi(k)^T V) / (phi(q) . sum phi(k))``, ``phi = elu + 1`` (ablation).
        tuned_projections: give the routed path its own float32 copy of each layer's q/k/v and output
            projections (`primeify.layers.tuned.TunedProjections`), which distillation's stage 2 tunes
            (``distill.stage2.train_exact_projections``); ``base`` and the exact policy keep the original ones.
        key_stride: the strided mode's stride: every query attends to each frame's special tokens and every
            ``key_stride``-th patch token (`primeify.layers.strided`).
        criterion: what the ``routed`` policy decides a head's mode by. ``"saliency"``: the paper's router and
            thresholds (`RoutedPolicy`). ``"probe"``: the measured criterion (`ProbePolicy`): each head to the
            cheapest of ``probe_modes`` whose error, estimated from ``probe_rows`` exact attention rows, is at most
            the layer's ``probe_budget``, else exact attention.
        probe_modes: the cheap modes the probe chooses among, ``"+"``-joined (`PROBE_MODES`). Without
            ``surrogate`` no router runs at inference.
        probe_rows: exact attention rows per head the probe estimates errors from (linear in N).
        probe_budget: the estimated error (a share of the layer's output energy) a cheap mode may make.
        targets: module paths or ``re:`` patterns; required by the ``generic`` adapter and, for
            the other adapters, a replacement of the targets they find.
        check_finite: raise `NonFiniteInputError` when a routed layer sees NaN or Inf.
        min_tokens: below this many tokens a routed layer runs exact attention, which is cheaper
            there than the router's overhead; ``"auto"``: the crossover measured on the device and dtype the
            model runs on, once, and kept beside the artifact (`primeify.layers.gate`).
        seed: seed of the router and surrogate initialisation (paper: 67).
    """

    router_hidden: int = 64
    surrogate_hidden: int = 64
    dropout: float = 0.1
    tau_low: float = 0.01
    tau_high: float = 0.2
    soft_temperature: float = 0.5
    saliency: str = "absolute"
    routing: str = "three"
    query: str = "pooled"
    context: str = "routed"
    residual: bool = True
    surrogate: str = "mlp"
    tuned_projections: bool = False
    key_stride: int = 4
    criterion: str = "saliency"
    probe_modes: str = "mean+strided"
    probe_rows: int = 16
    probe_budget: float = 0.05
    targets: list[str] | None = None
    check_finite: bool = True
    min_tokens: int | str = 0
    seed: int = 67

    def __post_init__(self) -> None:
        for name, allowed in CHOICES.items():
            if getattr(self, name) not in allowed:
                raise InputError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {getattr(self, name)!r}")
        check_thresholds(self.tau_low, self.tau_high, self.saliency)
        if isinstance(self.min_tokens, str) and self.min_tokens != "auto":
            raise InputError(f"min_tokens must be a count >= 0 or 'auto', got {self.min_tokens!r}")
        for name, (low, high) in BOUNDS.items():
            value = getattr(self, name)
            if name == "min_tokens" and value == "auto":
                continue
            if not value >= low or (high is not None and value > high):  # NaN fails too
                raise InputError(f"{name} must be in [{low}, {high if high is not None else 'inf'}], got {value}")
        if isinstance(self.targets, str):
            object.__setattr__(self, "targets", [self.targets])  # frozen: set once, before anyone sees it

    @classmethod
    def from_any(cls, config: "PrimeConfig | Mapping[str, Any] | None") -> "PrimeConfig":
        """Accept a PrimeConfig, a mapping of its fields (unknown keys rejected), or None."""
        if config is None:
            return cls()
        if isinstance(config, cls):
            return config
        if not isinstance(config, Mapping):
            raise TypeError(f"config must be a PrimeConfig or a dict, got {type(config).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = [k for k in config if k not in names]
        if unknown:
            hints = []
            for key in unknown:
                close = difflib.get_close_matches(key, names, n=1)
                hints.append(f"{key!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            raise InputError(f"unknown PrimeConfig keys: {', '.join(hints)}; allowed: {', '.join(names)}")
        return cls(**dict(config))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
