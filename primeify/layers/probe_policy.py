"""The measured criterion's policy: each head to the cheapest cheap mode whose error, estimated from a few exact
attention rows (`primeify.layers.probe`), is within a budget."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import torch
from torch import Tensor

from ..errors import InputError
from .config import PrimeConfig
from .modes import EXACT, PROBED, Mode, Routing, all_exact

if TYPE_CHECKING:
    from .attention import PrimeAttention
    from .spec import BoundCall

__all__ = ["ProbePolicy"]


@dataclass(frozen=True)
class ProbePolicy:
    """The measured criterion: each (sample, head) to the cheapest of the ``cheap`` modes whose error, estimated at
    ``rows`` exact probe rows (`primeify.layers.probe`), is at most the budget, else exact attention.

    The estimate is the rows' squared error through the head's slice of the output projection over their own
    projected energy, so a budget of 0.05 lets a mode change what the head adds to the layer by about 5 % (in
    energy) on the rows probed. ``observe=True``: every head exact, each layer's estimates recorded
    (``last_probe_errors``, (B, H, 3) in `PROBED` order) on the teacher's own hidden states, for calibrating a
    budget (`primeify.evaluate.calibrate.calibrate_probe_budget`).

    Args:
        budget: an override of the layer's ``probe_budget``; None: the layer's (`PrimeAttention.set_probe_budget`).
        rows: probe rows per head.
        cheap: the cheap modes to choose among (`PROBED` names; without ``surrogate`` no router runs).
        observe: estimate only, and run exact attention.
    """

    budget: float | None = None
    rows: int = PrimeConfig.probe_rows
    cheap: tuple[str, ...] = tuple(PrimeConfig.probe_modes.split("+"))
    observe: bool = False
    name: ClassVar[str] = "probe"

    def __post_init__(self) -> None:
        if self.budget is not None and not self.budget >= 0:  # NaN fails too
            raise InputError(f"the probe budget must be a number >= 0, got {self.budget}")
        if self.rows < 1:
            raise InputError(f"probe rows must be >= 1, got {self.rows}")
        cheap = tuple(self.cheap)
        if not cheap or any(m not in PROBED for m in cheap):
            raise InputError(f"the probe's cheap modes are among {PROBED}, got {self.cheap}")
        object.__setattr__(self, "cheap", tuple(m for m in PROBED if m in cheap))  # cheapest first

    def best_error(self, errors: Tensor) -> Tensor:
        """(B, H): the smallest estimated error (B, H, 3) among the policy's cheap modes."""
        return errors[..., [PROBED.index(m) for m in self.cheap]].amin(dim=-1)

    def assign(self, errors: Tensor, budget: float | None = None) -> Tensor:
        """Modes (B, H) from estimated errors (B, H, 3) in `PROBED` order.

        Args:
            errors: (B, H, 3) estimates (a mode not estimated is inf).
            budget: the layer's, used where the policy has none of its own.
        """
        budget = self.budget if self.budget is not None else budget
        if budget is None:
            raise InputError("ProbePolicy(budget=None) has no budget of its own: pass the layer's, or give the policy one")
        modes = torch.full(errors.shape[:-1], int(EXACT), dtype=torch.long, device=errors.device)
        for mode in reversed(self.cheap):  # the cheapest mode under the budget is written last
            modes[errors[..., PROBED.index(mode)] <= budget] = int(Mode[mode.upper()])
        return modes

    @property
    def gated(self) -> bool:
        """Whether the layer's ``min_tokens`` gate applies: yes, unless the policy only observes."""
        return not self.observe

    def route(self, layer: PrimeAttention, x: Tensor, call: BoundCall) -> Routing:
        """Each head to the cheapest mode whose estimated error is within the budget (the policy's own, else the
        layer's); with ``observe`` the original module, the estimates recorded (``layer.last_probe_errors``)."""
        q, k, v = layer.routed_qkv(x, call)  # (B, H, N, d) each
        # The router runs only where a surrogate may need its routing vector as context.
        r, s = layer.router(q, k) if "surrogate" in self.cheap else (None, None)  # (B, H, N), (B, H)
        errors = layer.probe_errors(q, k, v, r, self.rows, self.cheap)  # (B, H, 3)
        layer._check_finite(x, errors[..., PROBED.index(self.cheap[0])])
        layer.last_probe_errors = errors
        s = None if s is None else layer._saliency(s, x.shape[1])
        if self.observe:  # the original output, the estimates recorded
            return None, all_exact(layer, x), s
        modes = self.assign(errors, layer.probe_budget)
        return layer._routed(q, k, v, r, modes), modes, s
