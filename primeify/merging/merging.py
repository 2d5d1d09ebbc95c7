"""Token merging for global attention (FastVGGT-style): fewer tokens into the layer, every token out of it.

`MergedAttention` wraps one global-attention layer, the original module or a `PrimeAttention` (then merging
runs before routing), and is called exactly like it. The tokens x (B, N, C) are S frames of P tokens, each
frame its special tokens first, then its patches. Per call:

    destinations = every token of the first frame, every frame's special tokens, and in each later frame one
                   patch per group of `DST_STRIDE` consecutive patches (a seeded random one of the group)
    sources      = the other patches of the later frames
    eligible     = the patch tokens of frames 1..S-1; r = round(ratio * eligible) tokens are merged away
    matching     = every source finds its most cosine-similar destination (on the tokens, or on the layer's
                   keys before RoPE); the r sources with the most similar destinations are merged into them
    merging      = each destination becomes the mean of itself and the sources merged into it
    the layer    = runs on the N - r remaining tokens, in their original order, each with its own position
    unmerging    = every token takes the output of the token it was merged into (its own if kept)

With ``plan_every`` k > 1, groups of k consecutive layers share the plan their first layer matched (`SharedPlans`,
LiteVGGT's cached merging): matching costs about an eighth of dense attention per layer at `DST_STRIDE` 4, more
than the exact heads Prime leaves, so sharing is what makes merging pay on top of Prime.

The ratio is never capped: when it asks for more sources than the default destinations leave (FastVGGT caps
at 0.75 silently), fewer extra destinations are drawn, down to none (sources then merge into the first frame
and the special tokens). A ratio that cannot be met, one that rounds to no token (a single frame has no
eligible token), is refused at call time; each layer records what it merged (`merging_report`).

`merge_tokens` puts the wrapper around every global-attention target, after every check; `unmerge_tokens`
puts the very same modules back.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.hooks import RemovableHandle

from ..adapters import Adapter, SurgeryAdapter, detect_adapter, find_targets, get_adapter
from ..errors import BackboneMismatchError, MergingError
from ..layers.attention import PrimeAttention
from ..layers.passthrough import PassThrough
from ..layers.spec import AttentionSpec, BoundCall
from ..model.state import MERGE_STATE, WrapState, prime_layers, replace_module
from .merge_plan import (
    MergePlan,
    MergeStats,
    SharedPlans,
    bipartite_match,
    check_ratio,
    merge,
    merge_positions,
    partition,
    plan_merge,
    shared_plans,
    unmerge,
)

__all__ = ["MergedAttention", "MATCH_METRICS", "merge_tokens", "unmerge_tokens", "merged_layers", "merging_report",
           "format_merging_report"]

MATCH_METRICS = ("tokens", "keys")
_STATE = MERGE_STATE
_OWN_CHILDREN = ("base",)


class MergedAttention(PassThrough):
    """Token merging around one global-attention layer, called exactly like it.

    Args:
        base: the layer, an original attention module or a `PrimeAttention`; kept, unchanged, as ``self.base``.
        spec: how the layer is called (and, for ``match="keys"``, how its keys are computed).
        ratio: share of the eligible tokens merged away, in [0, 1); settable (``layer.ratio = 0.3``).
        special: special tokens at the start of every frame (camera, registers): always kept.
        tokens_per_frame: tokens P per frame, special tokens included; None until set (`merge_tokens` sets it
            from each forward's images).
        match: compare tokens by the cosine similarity of the layer's input (``"tokens"``, FastVGGT) or of its
            keys before RoPE (``"keys"``, ToMe; costs one more qkv projection).
        protect_first_frame: every token of the first frame (the reference frame) is kept.
        seed: draws which patch of each group of `DST_STRIDE` patches is an extra destination.
        path: the module's path in its model, for messages and reports.
        shared: plans shared with the model's other merging layers; None: this layer always matches.
        index: this layer's place among them (0 for the first layer a forward runs).
    """

    own_children = _OWN_CHILDREN
    bypassed = "token merging (it would run on the unmerged tokens)"

    def __init__(self, base: nn.Module, spec: AttentionSpec, ratio: float, special: int, *,
                 tokens_per_frame: int | None = None, match: str = "tokens", protect_first_frame: bool = True,
                 seed: int = 0, path: str = "", shared: SharedPlans | None = None, index: int = 0) -> None:
        super().__init__()
        if match not in MATCH_METRICS:
            raise MergingError(f"match must be one of {', '.join(MATCH_METRICS)}; got {match!r}")
        if match == "keys":
            spec.check(_original(base), path)
        self.base = base
        self.spec, self.special, self.match, self.path = spec, special, match, path
        self.protect_first_frame, self.seed = protect_first_frame, seed
        self.shared, self.index = shared, index
        self.tokens_per_frame = tokens_per_frame
        self.ratio = ratio
        self.last_stats: MergeStats | None = None  # what the last forward merged
        self._partitions: dict[tuple[int, int, int, torch.device], tuple[Tensor, Tensor]] = {}
        self.train(base.training)

    @property
    def ratio(self) -> float:
        """Share of the eligible tokens merged away."""
        return self._ratio

    @ratio.setter
    def ratio(self, value: float) -> None:
        self._ratio = check_ratio(value)

    @property
    def last_effective_ratio(self) -> float | None:
        """Merged / eligible tokens of the last forward (None before the first)."""
        return None if self.last_stats is None else self.last_stats.effective_ratio

    def forward(self, *args: Any, **kwargs: Any) -> Tensor:
        x, call = self.spec.bind(args, kwargs)
        given = _given_names(self.spec, args, kwargs)
        self._check_call(x, call)
        plan, stats = self.plan(x, call)
        inner = {name: call[name] for name in given}  # only what the caller gave: defaults stay the layer's own
        pos_name = self.spec.pos_arg
        if pos_name is not None and call.get(pos_name) is not None:
            inner[pos_name] = merge_positions(call[pos_name], plan)
        out = self.base(merge(x, plan), **inner)  # (B, N', C)
        self.last_stats = stats
        return unmerge(out, plan)  # (B, N, C)

    def plan(self, x: Tensor, call: BoundCall) -> tuple[MergePlan, MergeStats]:
        """Which tokens merge into which in this call, and the counts.

        Args:
            x: the call's tokens (B, N, C).
            call: its other arguments by name (`AttentionSpec.bind`); ``match="keys"`` computes the keys with them.

        Raises:
            MergingError: the tokens per frame are unknown or do not divide N, or the ratio rounds to no token.
        """
        B, N, _ = x.shape
        key = (B, N, self._ratio, x.device)
        reused = None if self.shared is None else self.shared.get(self.index, key)
        if reused is not None:
            return reused
        frames, tokens_per_frame = self._frames(N)
        later = frames - (1 if self.protect_first_frame else 0)
        eligible = later * (tokens_per_frame - self.special)
        count = round(self._ratio * eligible)
        if self._ratio > 0 and count == 0:
            raise MergingError(
                f"{self.path or 'MergedAttention'}: merge ratio {self._ratio} of {eligible} eligible tokens (patches of "
                f"{later} of {frames} frames, {tokens_per_frame} tokens each) is no token; merging is never capped or "
                "skipped silently: use more frames, a larger ratio, or ratio 0")
        if count == 0:
            identity = torch.arange(N, device=x.device).expand(B, N)  # (B, N)
            return MergePlan(identity, identity), MergeStats(N, 0, eligible)
        dst, src = self._partition(frames, tokens_per_frame, count, x.device)
        with torch.no_grad():
            sources, destinations = bipartite_match(self._metric(x, call), src, dst, count)  # (B, count) each
        plan, stats = plan_merge(N, sources, destinations), MergeStats(N, count, eligible)
        if self.shared is not None:
            self.shared.put(self.index, key, plan, stats)
        return plan, stats

    def _frames(self, tokens: int) -> tuple[int, int]:
        """(frames S, tokens per frame P) of a call of ``tokens`` tokens."""
        per_frame = self.tokens_per_frame
        where = self.path or "MergedAttention"
        if per_frame is None:
            raise MergingError(f"{where}: the tokens per frame are unknown: run the model itself (merge_tokens reads "
                               "them off its images) or pass tokens_per_frame= to merge_tokens")
        if per_frame <= self.special or tokens % per_frame:
            raise MergingError(f"{where}: {tokens} tokens are not whole frames of {per_frame} tokens with "
                               f"{self.special} special tokens and at least one patch each")
        return tokens // per_frame, per_frame

    def _partition(self, frames: int, tokens_per_frame: int, count: int, device: torch.device) -> tuple[Tensor, Tensor]:
        """`partition` on ``device``, kept per layout: every forward of a layout draws the same destinations."""
        key = (frames, tokens_per_frame, count, device)
        if key not in self._partitions:
            dst, src = partition(frames, tokens_per_frame, self.special, count,
                                 protect_first_frame=self.protect_first_frame, seed=self.seed)
            self._partitions[key] = dst.to(device), src.to(device)
        return self._partitions[key]

    def _metric(self, x: Tensor, call: BoundCall) -> Tensor:
        """What tokens are compared on: (B, N, C) tokens, or (B, N, H*d) every head's key side by side."""
        if self.match == "tokens":
            return x
        unrotated = {**call, self.spec.pos_arg: None} if self.spec.pos_arg else call  # content, not position
        _, k, _ = self.spec.qkv(_original(self.base), x, unrotated)  # (B, H, N, d)
        return k.transpose(1, 2).flatten(2)  # (B, N, H*d)

    def _check_call(self, x: Tensor, call: BoundCall) -> None:
        """Refuse arguments that follow the tokens in a way merging cannot carry over."""
        B, N, _ = x.shape
        where = self.path or "MergedAttention"
        mask = call.get(self.spec.mask_arg) if self.spec.mask_arg else None
        if mask is not None:
            raise MergingError(f"{where}: token merging cannot merge an attention mask ({self.spec.mask_arg}); "
                               "call the layer without one or unmerge_tokens(model)")
        for name, value in call.items():
            if name == self.spec.pos_arg and value is not None:
                if not (isinstance(value, Tensor) and value.ndim == 3 and value.shape[1] == N and value.shape[0] in (1, B)):
                    what = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                    raise MergingError(f"{where}: positions {name} must be a tensor (B, N, k) = ({B}, {N}, k) to be "
                                       f"merged with the tokens; got {what}")
            elif isinstance(value, Tensor):
                raise MergingError(f"{where}: argument {name} is a tensor: token merging cannot tell how it follows "
                                   "the tokens; call the layer without it or unmerge_tokens(model)")

    def extra_repr(self) -> str:
        every = "" if self.shared is None else f", plan_every={self.shared.every}, index={self.index}"
        return (f"ratio={self._ratio}, match={self.match!r}, special={self.special}, "
                f"tokens_per_frame={self.tokens_per_frame}, protect_first_frame={self.protect_first_frame}{every}")


def _original(module: nn.Module) -> nn.Module:
    """The original attention module behind ``module`` (a `PrimeAttention` keeps it as ``base``)."""
    return module.base if isinstance(module, PrimeAttention) else module


def _given_names(spec: AttentionSpec, args: tuple[Any, ...], kwargs: dict[str, Any]) -> list[str]:
    """Names of the arguments after x that the caller gave (`AttentionSpec.bind` has checked them)."""
    positional = list(spec.arg_names[: max(0, len(args) - 1)])
    return positional + [name for name in kwargs if name != "x"]


# -- surgery ---------------------------------------------------------------------------------------------


@dataclass
class MergeState:
    """What `unmerge_tokens` needs, kept on the model as ``model.primeify_merge_state``.

    Attributes:
        backbone: the adapter's name.
        hook: the forward pre-hook that sets the layers' tokens per frame from the images; None when fixed.
    """

    backbone: str
    hook: RemovableHandle | None


def merged_layers(model: nn.Module, *, required: bool = False) -> dict[str, MergedAttention]:
    """The token-merging layers of ``model`` by path, in module order (``required``: `MergingError` if none)."""
    layers = {name: m for name, m in model.named_modules() if isinstance(m, MergedAttention)}
    if required and not layers:
        raise MergingError(f"{type(model).__name__} holds no token-merging layer; call primeify.merge_tokens(model, ratio)")
    return layers


def merge_tokens(
    model: nn.Module,
    ratio: float,
    backbone: str | None = None,
    *,
    match: str = "tokens",
    protect_first_frame: bool = True,
    seed: int = 0,
    targets: Sequence[str] | None = None,
    special: int | None = None,
    tokens_per_frame: int | None = None,
    plan_every: int = 1,
) -> nn.Module:
    """Merge tokens before every global-attention layer of ``model``, in place (see the module's docstring).

    On a model wrapped by `primeify.wrap` it wraps the `PrimeAttention` layers: merging runs before routing.

    Args:
        model: the model; changed in place and returned.
        ratio: share of the eligible tokens (patches of the frames after the first) merged away, in [0, 1).
        backbone: adapter name; the wrapped model's, or detected from the module tree, when None.
        match: ``"tokens"`` (cosine similarity of the layer's input, FastVGGT) or ``"keys"`` (of its keys).
        protect_first_frame: keep every token of the first frame.
        seed: draws the extra destinations.
        targets: module paths or ``re:`` patterns (the generic adapter's); default: the wrapped layers, else
            the adapter's targets.
        special: special tokens per frame; default: the adapter's ``special_tokens``.
        tokens_per_frame: tokens per frame, fixed; default: read off each forward's images (their last two sizes)
            through the adapter's ``tokens_per_frame``.
        plan_every: consecutive layers that share one merge plan (`SharedPlans`); 1: every layer matches.

    Raises:
        MergingError (a ValueError): a ratio outside [0, 1), an unknown ``match``, no known special tokens or tokens
            per frame, ``plan_every`` below 1, a model that is merged already.
        ValueError: no target.
        BackboneMismatchError, TargetNotFoundError, UnsupportedModuleError: as `primeify.wrap`.
        All before anything in ``model`` has changed.
    """
    ratio = check_ratio(ratio)
    if match not in MATCH_METRICS:
        raise MergingError(f"match must be one of {', '.join(MATCH_METRICS)}; got {match!r}")
    if merged_layers(model) or hasattr(model, _STATE):
        raise MergingError(f"{type(model).__name__} is token-merged already; call primeify.unmerge_tokens(model) first")
    state: WrapState | None = getattr(model, "primeify_state", None)
    if backbone is None and state is not None:
        backbone = state.backbone
    adapter = get_adapter(backbone) if backbone is not None else detect_adapter(model)
    if state is not None and adapter.name != state.backbone:
        raise BackboneMismatchError(f"{type(model).__name__} is wrapped as a {state.backbone} model; merge_tokens was "
                                    f"given backbone {adapter.name!r}")
    adapter, paths = find_targets(model, adapter, targets, default=list(prime_layers(model)))
    special = _special_tokens(adapter, special)
    images_adapter = adapter if tokens_per_frame is None and isinstance(adapter, Adapter) else None
    if tokens_per_frame is None and images_adapter is None:
        raise MergingError(f"the {adapter.name} adapter cannot tell the tokens per frame from the images: pass "
                           "tokens_per_frame= (special tokens included)")
    if tokens_per_frame is not None and (isinstance(tokens_per_frame, bool) or not isinstance(tokens_per_frame, int)
                                         or tokens_per_frame <= special):
        raise MergingError(f"tokens_per_frame must be an int above the {special} special tokens; got {tokens_per_frame!r}")
    shared = shared_plans(plan_every)  # checks plan_every
    layers = {path: MergedAttention(module, _spec(adapter, model, path, module), ratio, special,
                                    tokens_per_frame=tokens_per_frame, match=match,
                                    protect_first_frame=protect_first_frame, seed=seed, path=path, shared=shared,
                                    index=index)
              for index, (path, module) in enumerate((p, model.get_submodule(p)) for p in paths)}

    # Every check has passed: change the model.
    for path, layer in layers.items():
        replace_module(model, path, layer)
    hook = None
    if images_adapter is not None:
        hook = model.register_forward_pre_hook(_tokens_per_frame_hook(images_adapter, list(layers.values())),
                                               with_kwargs=True)
    setattr(model, _STATE, MergeState(adapter.name, hook))  # a plain attribute: no Module or Tensor
    return model


def unmerge_tokens(model: nn.Module) -> nn.Module:
    """Put the layers that `merge_tokens` wrapped back (the same objects) and remove its hook."""
    layers = merged_layers(model)
    if not layers:
        raise MergingError(f"{type(model).__name__} holds no token-merging layer; nothing to unmerge")
    for path, layer in layers.items():
        replace_module(model, path, layer.base)
    state: MergeState | None = model.__dict__.pop(_STATE, None)
    if state is not None and state.hook is not None:
        state.hook.remove()
    return model


def _spec(adapter: SurgeryAdapter, model: nn.Module, path: str, module: nn.Module) -> AttentionSpec:
    """How the target is called: a `PrimeAttention`'s own spec, else the adapter's for the original."""
    return module.spec if isinstance(module, PrimeAttention) else adapter.spec(model, path, module)


def _special_tokens(adapter: SurgeryAdapter, special: int | None) -> int:
    count = special if special is not None else getattr(adapter, "special_tokens", None)
    if count is None:
        raise MergingError(f"the {adapter.name} adapter does not know the special tokens per frame: pass special=")
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise MergingError(f"special must be an int >= 0 (special tokens per frame); got {count!r}")
    return count


def _tokens_per_frame_hook(adapter: Adapter, layers: list[MergedAttention]) -> Callable[..., None]:
    """A forward pre-hook giving ``layers`` the tokens per frame of the images (the first tensor argument of at
    least 4 dimensions: (..., 3, H, W)); None when there is none, so that a layer refuses rather than guesses."""
    def hook(module: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
        images = next((a for a in (*args, *kwargs.values()) if isinstance(a, Tensor) and a.ndim >= 4), None)
        tokens = None if images is None else adapter.tokens_per_frame(images.shape[-2], images.shape[-1])
        for layer in layers:
            layer.tokens_per_frame = tokens

    return hook


# -- reports ---------------------------------------------------------------------------------------------


def merging_report(model: nn.Module) -> list[dict[str, Any]]:
    """Per merging layer: the ratio asked for, and the tokens in, kept, merged, eligible and the effective ratio of
    the last forward (None before the first)."""
    rows = []
    for path, layer in merged_layers(model, required=True).items():
        stats = layer.last_stats
        rows.append({
            "layer": path,
            "ratio": layer.ratio,
            "match": layer.match,
            "tokens": None if stats is None else stats.tokens,
            "kept": None if stats is None else stats.kept,
            "merged": None if stats is None else stats.merged,
            "eligible": None if stats is None else stats.eligible,
            "effective_ratio": None if stats is None else stats.effective_ratio,
        })
    return rows


def format_merging_report(rows: list[dict[str, Any]]) -> str:
    """The merging report as a plain-text table."""
    header = f"{'layer':<40} {'ratio':>6} {'tokens':>7} {'kept':>7} {'merged':>7} {'eligible':>8} {'effective':>9}"
    lines = [header, "-" * len(header)]
    for row in rows:
        if row["tokens"] is None:
            lines.append(f"{row['layer']:<40} {row['ratio']:>6.3f} {'(no forward yet)':>41}")
            continue
        lines.append(f"{row['layer']:<40} {row['ratio']:>6.3f} {row['tokens']:>7} {row['kept']:>7} {row['merged']:>7} "
                     f"{row['eligible']:>8} {row['effective_ratio']:>9.4f}")
    return "\n".join(lines)
