"""`PrimeAttention`: one global-attention module, replaced by routed mixture-of-heads attention.

Per layer: q, k, v once (through the backbone's spec) -> router saliencies (and, under the ``probe``
policy, each cheap mode's error estimated at a few exact rows) -> a mode per (sample, head) from the
policy -> each mode batched over all of its pairs (one SDPA call for every exact head, one over the
kept keys for every strided head, one batched surrogate, one reduction for the mean heads) -> heads
merged in their original order -> the original output projection. The policy does the routing itself
(`Policy.route`, calling back into this layer's router, modes and checks); ``forward`` only applies the
``min_tokens`` gate of gated policies, records the modes and projects the merged heads.

The original module is kept, untouched, as ``base``: the ``exact`` policy (and any input shorter
than ``min_tokens``) calls it, so its output is the original's whatever the spec models, and
`primeify.unwrap` puts that same object back.
"""

from __future__ import annotations

from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import InputError, NonFiniteInputError
from ..seeds import derive_seed
from .config import PrimeConfig, check_thresholds
from .gate import AUTO, LADDER, AutoGate
from .modes import EXACT, MEAN, PROBED, STRIDED, SURROGATE
from .passthrough import PassThrough
from .policy import ORIGINAL, ExactPolicy, Policy, StaticPolicy, Thresholds
from .probe import exact_rows, projected_error
from .router import HeadRouter
from .spec import AttentionSpec, BoundCall
from .strided import strided_keys
from .surrogate import SurrogateAttention
from .tuned import TunedProjections

__all__ = ["PrimeAttention", "every_pair"]

_OWN_CHILDREN = ("base", "router", "surrogate", "tuned")


class PrimeAttention(PassThrough):
    """Routed drop-in replacement for one attention module.

    Args:
        base: the original attention module; kept as ``self.base`` and never modified.
        spec: how ``base`` is called and how it computes q, k, v and its output.
        config: the build config (frozen: layers may share one): router and surrogate hyperparameters, and
            the initial runtime settings (thresholds, ``min_tokens``), which then live on the layer.
        path: the module's path in its model, for error messages and reports.
    """

    own_children = _OWN_CHILDREN
    bypassed = "routing (it would run the original attention)"

    def __init__(self, base: nn.Module, spec: AttentionSpec, config: PrimeConfig | None = None, *, path: str = "") -> None:
        super().__init__()
        spec.check(base, path)
        self.config = config if config is not None else PrimeConfig()
        # The runtime settings' only home (the config validated them); changed through set_thresholds/set_min_tokens.
        c = self.config
        self._tau_low, self._tau_high, self._min_tokens, self._probe_budget = c.tau_low, c.tau_high, c.min_tokens, c.probe_budget
        self.spec, self.path = spec, path
        self.base = base
        num_heads, head_dim = spec.num_heads(base), spec.head_dim(base)
        # Initialised on the CPU in float32, then moved: the same seed gives the same weights anywhere.
        self.router = HeadRouter(num_heads, head_dim, c.router_hidden, c.query)
        self.surrogate = SurrogateAttention(num_heads, head_dim, c.surrogate_hidden, c.dropout, c.context, c.residual,
                                            c.surrogate)
        # The routed path's own projections, when distillation tunes them: ``base`` stays the original.
        self.tuned = TunedProjections(base) if c.tuned_projections else None
        # Float32 whatever the base dtype, as peft keeps its adapters: bfloat16 AdamW updates of these small
        # weights would round away, and the modules cast their inputs (the router's softmaxes run in float32).
        weight = cast(nn.Linear, base.qkv).weight  # spec.check: an nn.Linear
        for module in (self.router, self.surrogate, self.tuned):
            if module is not None:
                module.to(device=weight.device)
        self.policy: Policy = ExactPolicy()
        self.static_plan: StaticPolicy | None = None  # this layer's static plan, if it has one (`set_static_plan`)
        self.last_modes: Tensor | None = None  # (B, H) modes of the last forward
        self.last_saliency: Tensor | None = None  # (B, H) saliencies of the last routed forward
        self.last_probe_errors: Tensor | None = None  # (B, H, 3) estimates of the last forward under ProbePolicy
        # (tokens per frame, special tokens per frame) of the current forward, for the strided mode's keys; set by
        # the hook `primeify.wrap` puts on models whose adapter knows them, None otherwise.
        self.frame_layout: tuple[int, int] | None = None
        # One seed per sample of the next forwards (the Distiller sets them): surrogate dropout is then a
        # function of the sample, not of the batch or the global RNG. None: ordinary dropout.
        self.dropout_seeds: list[int] | None = None
        self.auto_gate: AutoGate | None = None  # measures min_tokens "auto"; shared by a model's layers (wrap)
        self.register_load_state_dict_pre_hook(_accept_original_keys)
        self.train(base.training)  # a wrapped eval-mode model stays in eval mode (no surrogate dropout)

    @property
    def num_heads(self) -> int:
        return self.router.num_heads

    # -- runtime settings --------------------------------------------------------------------------
    @property
    def tau_low(self) -> float:
        """Saliency at or below which a head is mean-pooled, unless the policy has its own."""
        return self._tau_low

    @property
    def tau_high(self) -> float:
        """Saliency at or above which a head runs exact attention, unless the policy has its own."""
        return self._tau_high

    @property
    def thresholds(self) -> Thresholds:
        """(tau_low, tau_high): what ``routed`` and ``soft`` policies without thresholds of their own route at."""
        return self._tau_low, self._tau_high

    @property
    def probe_budget(self) -> float:
        """The estimated error a cheap mode may make under the ``probe`` policy, unless the policy has its own."""
        return self._probe_budget

    @property
    def min_tokens(self) -> int | str:
        """Below this many tokens the ``routed``, ``fixed`` and ``static`` policies run the original attention;
        ``"auto"``: the crossover measured on the device that runs the layer (`gate`)."""
        return self._min_tokens

    def set_thresholds(self, tau_low: float, tau_high: float) -> None:
        """Route at (``tau_low``, ``tau_high``) from the next forward on.

        Args:
            tau_low: saliency at or below which a head is mean-pooled, in the config's saliency units.
            tau_high: saliency at or above which a head runs exact attention.

        Raises:
            ValueError: the pair is invalid in the layer's saliency units; nothing has changed.
        """
        check_thresholds(tau_low, tau_high, self.config.saliency)
        self._tau_low, self._tau_high = tau_low, tau_high

    def set_probe_budget(self, budget: float) -> None:
        """Route the ``probe`` policy at ``budget`` from the next forward on.

        Raises:
            ValueError: ``budget`` is not a number >= 0; nothing has changed.
        """
        if isinstance(budget, bool) or not isinstance(budget, (int, float)) or not budget >= 0:  # NaN fails too
            raise InputError(f"the probe budget must be a number >= 0, got {budget!r}")
        self._probe_budget = float(budget)

    def set_min_tokens(self, value: int | str) -> None:
        """Run the original attention below ``value`` tokens from the next forward on.

        Args:
            value: the token count from which routing runs (0: always), or ``"auto"`` (`primeify.layers.gate`).

        Raises:
            ValueError: ``value`` is negative or another word; nothing has changed.
        """
        if value != AUTO and (not isinstance(value, int) or isinstance(value, bool) or value < 0):
            raise InputError(f"min_tokens must be a count >= 0 or 'auto', got {value!r}")
        self._min_tokens = value

    def gate(self, x: Tensor) -> int:
        """The ``min_tokens`` in force for the input ``x`` (B, N, C): the setting, or with ``"auto"`` the crossover
        for x's device and dtype (autocast's where it is on), measured the first time it is needed."""
        if self._min_tokens != AUTO:
            return cast(int, self._min_tokens)
        if x.shape[1] < LADDER[0]:
            return LADDER[0]  # shorter than any length routing pays at: exact, without measuring
        dtype = torch.get_autocast_dtype(x.device.type) if torch.is_autocast_enabled(x.device.type) else x.dtype
        if self.auto_gate is None:
            self.auto_gate = AutoGate()
        return self.auto_gate.min_tokens(self, x.device, dtype)

    def set_static_plan(self, modes: tuple[int, ...] | None) -> None:
        """The plan ``set_policy(model, "static")`` runs: one mode per head (None: none).

        Raises:
            ValueError: not one valid mode per head; nothing has changed.
        """
        plan = None if modes is None else StaticPolicy(tuple(modes))
        if plan is not None and len(plan.modes) != self.num_heads:
            raise InputError(f"{self.path or 'PrimeAttention'}: a static plan of {len(plan.modes)} heads for "
                             f"{self.num_heads} heads")
        self.static_plan = plan

    def forward(self, *args: Any, **kwargs: Any) -> Tensor:
        x, call = self.spec.bind(args, kwargs)
        B, N, C = x.shape
        policy: Policy = self.policy
        if policy.gated and N < self.gate(x):  # too few tokens for routing to pay
            policy = ORIGINAL
        y, modes, saliency = policy.route(self, x, call)  # the policy computes the modes and the heads (`Policy`)
        self._record(modes, saliency)
        if y is None:
            return self.base(*args, **kwargs)  # the original module itself: exact means exact
        return self.spec.project(self.routed_base, y.reshape(B, N, C))

    def routed_qkv(self, x: Tensor, call: BoundCall) -> tuple[Tensor, Tensor, Tensor]:
        """q, k, v (B, H, N, d) each of the routed path, for the input ``x`` (B, N, C) of a call whose arguments it
        can honour: `UnsupportedModuleError` for an argument it cannot, NotImplementedError for a mask."""
        self.spec.check_routable(call, self.path)
        q, k, v = self.spec.qkv(self.routed_base, x, call)
        self._check_routable(self.spec.mask(call))
        return q, k, v

    @property
    def routed_base(self) -> Any:
        """What the routed path computes q, k, v and the output projection with: ``base``, or ``base`` with the
        tuned projections in place of its own (`TunedProjections`); the exact path always runs ``base`` itself."""
        return self.base if self.tuned is None else self.tuned.view(self.base)

    def _saliency(self, s: Tensor, tokens: int) -> Tensor:
        """Saliencies (B, H) in the units the thresholds use: the router's own, or times N (relative)."""
        return s * tokens if self.config.saliency == "relative" else s

    def strided_keys(self, tokens: int, device: torch.device) -> tuple[Tensor, Tensor]:
        """The strided mode's kept keys (K,) and logit biases (K,) at ``tokens`` tokens (`primeify.layers.strided`), by the
        frame layout of the current forward where the model's adapter gives it."""
        per_frame, special = self.frame_layout or (None, 0)
        return strided_keys(tokens, self.config.key_stride, per_frame, special, device)

    def probe_errors(self, q: Tensor, k: Tensor, v: Tensor, r: Tensor | None, rows: int = PrimeConfig.probe_rows,
                     modes: tuple[str, ...] = PROBED) -> Tensor:
        """Estimated errors (B, H, 3) of mean pooling, the surrogate and the strided mode (`PROBED` order) at
        ``rows`` exact probe rows per head, as shares of the layer's output energy (`primeify.layers.probe`); a mode not
        in ``modes`` is not estimated (inf).

        Args:
            q, k, v: (B, H, N, d) of this layer.
            r: (B, H, N) the router's routing vectors (the surrogate's context); needed only for the surrogate.
            rows: probe rows per head.
            modes: the `PROBED` modes to estimate.
        """
        B, H, N, d = v.shape
        index, logits, exact = exact_rows(q, k, v, self.spec.scale(self.base), rows)  # (R,), (B, H, R, N), (B, H, R, d)
        weight = cast(nn.Linear, (self.tuned if self.tuned is not None else self.base).proj).weight  # (C, H * d)
        errors = torch.full((B, H, len(PROBED)), torch.inf, device=v.device)
        if "mean" in modes:
            mean = v.float().mean(dim=2, keepdim=True).expand_as(exact)  # (B, H, R, d)
            errors[..., 0] = projected_error(exact, mean, weight)
        if "surrogate" in modes:
            if r is None:
                raise ValueError("the surrogate's error needs the router's routing vectors r")
            heads = torch.arange(H, device=v.device).repeat(B)  # head of each flattened (b, h) pair
            qk = (q.reshape(B * H, N, d), k.reshape(B * H, N, d)) if self.surrogate.needs_qk else ()
            surrogate = self.surrogate(v.reshape(B * H, N, d), r.reshape(B * H, N), heads, *qk, at=index)  # (B * H, R, d)
            errors[..., 1] = projected_error(exact, surrogate.view(B, H, -1, d), weight)
        if "strided" in modes:
            kept, bias = self.strided_keys(N, v.device)
            strided = (logits[..., kept] + bias).softmax(dim=-1) @ v[:, :, kept].float()  # (B, H, R, d)
            errors[..., 2] = projected_error(exact, strided, weight)
        return errors

    # -- modes -------------------------------------------------------------------------------------
    def _attention(self, q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None = None) -> Tensor:
        """Exact softmax attention on 4-D (B, H, N, d) inputs (the CPU's 3-D path is much slower)."""
        return F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.spec.dropout_p(self.base), scale=self.spec.scale(self.base)
        )

    def _routed(self, q: Tensor, k: Tensor, v: Tensor, r: Tensor | None, modes: Tensor) -> Tensor:
        """Hard routing: each mode batched over its (sample, head) pairs (``r``, the router's routing vectors, is
        read at surrogate pairs only). Returns (B, N, H, d).

        The merged layout is written in one sequential pass that already holds the mean heads (constant over the
        tokens), then head by head for the others: a copy into the view ``y[b, :, h]`` is several times faster on
        the CPU than an index_put over all pairs, and the mean heads cost no strided write of their own."""
        y = self._mean_filled(v, _pairs(modes, MEAN))  # merged layout: the final reshape to (B, N, C) is free
        exact = _pairs(modes, EXACT)
        if exact:
            out = self._attention(*(_gather(t, exact) for t in (q, k, v)))  # (1, E, N, d)
            for (b, h), head in zip(exact, out[0]):
                y[b, :, h] = head
        strided = _pairs(modes, STRIDED)
        if strided:  # every query, over the kept keys only
            kept, bias = self.strided_keys(q.shape[2], q.device)
            out = self._attention(_gather(q, strided), _gather(k, strided)[:, :, kept], _gather(v, strided)[:, :, kept],
                                  bias.to(q.dtype).view(1, 1, 1, -1))  # (1, P, N, d); the bias broadcast over queries
            for (b, h), head in zip(strided, out[0]):
                y[b, :, h] = head
        surrogate = _pairs(modes, SURROGATE)
        r = cast(Tensor, r)  # None only from a probe without the surrogate among its modes: no surrogate pairs
        if surrogate and self.surrogate.can_write_pairs(v):  # inference: chunked, straight into y
            self.surrogate.write_pairs(y, v, r, surrogate)
        elif surrogate:
            sur_b, sur_h = (modes == SURROGATE).nonzero(as_tuple=True)
            qk = (q[sur_b, sur_h], k[sur_b, sur_h]) if self.surrogate.needs_qk else ()
            seeds = self.pair_seeds(sur_b, sur_h)
            y[sur_b, :, sur_h] = self.surrogate(v[sur_b, sur_h], r[sur_b, sur_h], sur_h, *qk, seeds=seeds)  # (S, N, d)
        return y

    @staticmethod
    def _mean_filled(v: Tensor, mean: list[tuple[int, int]]) -> Tensor:
        """The merged output (B, N, H, d) with each ``mean`` pair's slot holding that head's mean over the tokens;
        the other slots are the caller's to write (zeros if there are mean pairs, uninitialised if not)."""
        B, H, N, d = v.shape
        if not mean:
            return v.new_empty(B, N, H, d)
        row = v.new_zeros(B, 1, H, d)  # one token's worth of every head's output
        for b, h in mean:
            row[b, 0, h] = v[b, h].mean(dim=0)
        return row.expand(B, N, H, d).contiguous()

    def _static(self, q: Tensor, k: Tensor, v: Tensor, plan: StaticPolicy) -> Tensor:
        """A static plan: each mode over its heads for every sample, the router run only for the surrogate heads
        (their context is its routing vector). The head lists are constants: no data-dependent control flow.
        Returns (B, N, H, d)."""
        B, H, N, d = v.shape
        if len(plan.modes) != H:
            raise ValueError(f"{self.path or 'PrimeAttention'}: the static plan has {len(plan.modes)} heads, the layer {H}")
        exact, surrogate, mean, strided = plan.heads(EXACT), plan.heads(SURROGATE), plan.heads(MEAN), plan.heads(STRIDED)
        if not torch.compiler.is_compiling() and self.surrogate.can_write_pairs(v):  # eager inference: the routed path
            r = v.new_zeros(B, H, N, dtype=torch.promote_types(v.dtype, torch.float32))  # read at surrogate heads only
            for run in _runs(surrogate):  # views of q and k, run by run of adjacent heads: no gathered copies
                r[:, run] = self.router(q[:, run], k[:, run], heads=list(range(run.start, run.stop)))[0]
            return self._routed(q, k, v, r, plan.assign(B, v.device))  # per-head copies, chunked surrogate
        y = v.new_empty(B, N, H, d)  # one graph (torch.compile) or autograd: whole-tensor gathers and scatters
        if exact:
            y[:, :, exact] = self._attention(q[:, exact], k[:, exact], v[:, exact]).transpose(1, 2)  # (B, N, E, d)
        if strided:
            kept, bias = self.strided_keys(N, q.device)
            y[:, :, strided] = self._attention(q[:, strided], k[:, strided][:, :, kept], v[:, strided][:, :, kept],
                                               bias.to(q.dtype).view(1, 1, 1, -1)).transpose(1, 2)  # (B, N, Hs, d)
        if surrogate:
            qs, ks = q[:, surrogate], k[:, surrogate]  # (B, Hs, N, d)
            r = self.router(qs, ks, heads=surrogate)[0]  # (B, Hs, N)
            heads = torch.tensor(surrogate, device=v.device).repeat(B)  # head of each (sample, head) pair
            samples = torch.arange(B).repeat_interleave(len(surrogate))
            qk = (qs.flatten(0, 1), ks.flatten(0, 1)) if self.surrogate.needs_qk else ()
            out = self.surrogate(v[:, surrogate].flatten(0, 1), r.flatten(0, 1), heads, *qk,
                                 seeds=self.pair_seeds(samples, heads.cpu()))  # (B * Hs, N, d)
            y[:, :, surrogate] = out.view(B, len(surrogate), N, d).transpose(1, 2)  # (B, N, Hs, d)
        if mean:
            y[:, :, mean] = v[:, mean].mean(dim=2).unsqueeze(1)  # (B, 1, Hm, d) broadcast over N
        return y

    def _soft(self, q: Tensor, k: Tensor, v: Tensor, r: Tensor, weights: Tensor) -> Tensor:
        """Soft routing: every mode for every head, mixed by weights (B, H, 3). Returns (B, N, H, d)."""
        B, H, N, d = v.shape
        heads = torch.arange(H, device=v.device).repeat(B)  # head of each flattened (b, h) pair
        qk = (q.reshape(B * H, N, d), k.reshape(B * H, N, d)) if self.surrogate.needs_qk else ()
        seeds = self.pair_seeds(*every_pair(B, H))
        surrogate = self.surrogate(v.reshape(B * H, N, d), r.reshape(B * H, N), heads, *qk,
                                   seeds=seeds).view(B, H, N, d)
        mean = v.mean(dim=2, keepdim=True)  # (B, H, 1, d)
        w = weights.to(v.dtype)[..., None, None]  # (B, H, 3, 1, 1)
        y = w[:, :, MEAN] * mean + w[:, :, SURROGATE] * surrogate + w[:, :, EXACT] * self._attention(q, k, v)
        return y.transpose(1, 2)  # (B, N, H, d)

    def pair_seeds(self, samples: Tensor, heads: Tensor) -> list[int] | None:
        """Dropout seeds of (sample, head) pairs from the samples' `dropout_seeds`; None when no dropout draws them."""
        if self.dropout_seeds is None or not self.surrogate.training or self.surrogate.dropout.p == 0:
            return None
        return [derive_seed("surrogate-dropout-head", sample=self.dropout_seeds[b], head=h)
                for b, h in zip(samples.tolist(), heads.tolist())]

    # -- bookkeeping -------------------------------------------------------------------------------
    def _check_routable(self, mask: Tensor | None) -> None:
        if mask is not None:
            raise NotImplementedError(
                f"{self.path or 'PrimeAttention'}: routing with an attention mask is not supported "
                "(global attention of the supported backbones takes none); use the 'exact' policy"
            )

    def _check_finite(self, x: Tensor, saliency: Tensor) -> None:
        # A NaN or Inf in any token reaches every q and k of that token through the dense qkv
        # projection and then every saliency of its sample: checking (B, H) values is enough.
        if not self.config.check_finite or bool(torch.isfinite(saliency).all()):
            return
        n_nan, n_inf = int(torch.isnan(x).sum()), int(torch.isinf(x).sum())
        raise NonFiniteInputError(
            f"layer {self.path or '<unnamed>'} got non-finite routing saliencies ({n_nan} NaN and {n_inf} Inf values "
            f"in its input {tuple(x.shape)}): a router cannot route non-finite tokens. Check where they come from "
            "(weights not loaded, fp16 overflow, bad images), or use set_policy(model, 'exact') to propagate them "
            "as the original does."
        )

    def _record(self, modes: Tensor, saliency: Tensor | None) -> None:
        self.last_modes = modes.detach()
        self.last_saliency = None if saliency is None else saliency.detach()

    def prime_parameters(self) -> dict[str, nn.Parameter]:
        """The parameters primeify adds and trains, by name relative to this module."""
        modules = {"router": self.router, "surrogate": self.surrogate, "tuned": self.tuned}
        return {f"{name}.{p}": module.get_parameter(p) for name, module in modules.items() if module is not None
                for p in module.trainable_parameter_names}

    def extra_repr(self) -> str:
        return f"policy={self.policy!r}"


def _pairs(modes: Tensor, mode: int) -> list[tuple[int, int]]:
    """(sample, head) of each pair of ``modes`` (B, H) in ``mode``, in (B, H) order."""
    return [(b, h) for b, h in (modes == mode).nonzero().tolist()]


def _runs(heads: list[int]) -> list[slice]:
    """Ascending ``heads`` as runs of adjacent indices: [1, 2, 3, 7] -> [slice(1, 4), slice(7, 8)]."""
    runs: list[slice] = []
    for h in heads:
        if runs and runs[-1].stop == h:
            runs[-1] = slice(runs[-1].start, h + 1)
        else:
            runs.append(slice(h, h + 1))
    return runs


def _gather(t: Tensor, pairs: list[tuple[int, int]]) -> Tensor:
    """(1, P, N, d): t[b, h] of each (sample, head) pair of t (B, H, N, d), as one SDPA batch. A stack of views
    copies each head's rows once; advanced indexing of a strided view of the qkv output is several times slower."""
    return torch.stack([t[b, h] for b, h in pairs]).unsqueeze(0)


def every_pair(batch: int, heads: int) -> tuple[Tensor, Tensor]:
    """(sample, head) indices of all pairs in (B, H) order, on the CPU: seeding them needs no device sync."""
    return torch.arange(batch).repeat_interleave(heads), torch.arange(heads).repeat(batch)


def _accept_original_keys(module: PrimeAttention, state_dict: dict, prefix: str, *_: Any) -> None:
    """Let upstream checkpoints load into a wrapped model.

    Keys under this layer without ``base.``/``router.``/``surrogate.``/``tuned.`` are the original module's and
    move under ``base.``. A checkpoint with no primeify keys for this layer (an upstream one) keeps
    the current router and surrogate weights, so ``load_state_dict(upstream, strict=True)`` works.
    """
    own = [key for key in state_dict if key.startswith(prefix)]
    for key in own:
        rest = key[len(prefix):]
        if rest.split(".", 1)[0] not in _OWN_CHILDREN:
            state_dict[f"{prefix}base.{rest}"] = state_dict.pop(key)
    if not any(key[len(prefix):].startswith(("router.", "surrogate.", "tuned.")) for key in own):
        for name, param in module.prime_parameters().items():
            state_dict[prefix + name] = param.detach()
