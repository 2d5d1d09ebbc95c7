"""`AttentionSpec`: the backbone-specific plumbing around one attention module.

A spec knows how the replaced module is called (which argument is the position, which the mask),
how to compute q, k, v exactly as the module does (fused ``qkv``, optional q/k norm, optional
RoPE), and how to apply its output projection. `PrimeAttention` does everything else.

The base spec implements the recipe shared by VGGT, VGGT-Omega, Pi3, DA3 and timm's ViTs:

    qkv = base.qkv(x)                                 # called as a module: subclasses may mask it
    q, k, v = split into heads                        # rows ordered [q | k | v]
    q, k = base.q_norm(q), base.k_norm(k)             # when present and not None
    q, k = rope(q, pos), rope(k, pos)                 # when a RoPE and a position are given
    out = base.proj_drop(base.proj(merge(attention(q, k, v))))

Adapters subclass it where a backbone differs (e.g. a RoPE passed as an argument).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

from torch import Tensor, nn

from ..errors import UnsupportedModuleError

__all__ = ["AttentionSpec", "BoundCall"]

BoundCall = dict[str, Any]


@dataclass(frozen=True)
class AttentionSpec:
    """How to call into and compute one attention class.

    Args:
        arg_names: names of the forward arguments after ``x``, in positional order.
        pos_arg: which of them carries RoPE positions (None: no position argument).
        mask_arg: which of them carries an attention mask or bias (None: no mask argument).
        rope_attr: attribute of the module holding the RoPE callable ``rope(t, pos)``.
        unsupported: (name, default) of arguments the routed path cannot honour (say ``is_causal``); a call
            that gives one another value is refused on the routed path (the exact path runs the module itself).
    """

    arg_names: tuple[str, ...] = ("pos",)
    pos_arg: str | None = "pos"
    mask_arg: str | None = None
    rope_attr: str = "rope"
    unsupported: tuple[tuple[str, Any], ...] = ()

    # -- checks, run before any model is changed -------------------------------------------------
    def check(self, base: nn.Module, path: str = "") -> None:
        """Raise `UnsupportedModuleError` unless ``base`` follows the fused-qkv recipe."""
        where = f" at {path!r}" if path else ""
        qkv: Any = getattr(base, "qkv", None)  # checked to be an nn.Linear below
        proj = getattr(base, "proj", None)
        problems = []
        if not isinstance(qkv, nn.Linear):
            problems.append(f"`qkv` is {type(qkv).__name__ if qkv is not None else 'missing'}, expected nn.Linear(dim, 3*dim)")
        if not isinstance(proj, nn.Module):
            problems.append("`proj` (the output projection) is missing")
        if not isinstance(getattr(base, "num_heads", None), int):
            problems.append("`num_heads` (int) is missing")
        if not problems:
            dim = qkv.in_features
            if qkv.out_features != 3 * dim:
                problems.append(f"`qkv` maps {dim} -> {qkv.out_features}, expected {dim} -> {3 * dim}")
            elif dim % base.num_heads:
                problems.append(f"dim {dim} is not divisible by num_heads {base.num_heads}")
        if not problems:
            params = _argument_names(base)
            missing = [a for a in self.arg_names if a not in params]
            if missing:
                problems.append(f"forward{tuple(['x', *params])} lacks argument(s) {missing}")
            required = [name for name, default in self.unsupported if default is inspect.Parameter.empty]
            if required:
                problems.append(f"forward argument(s) {required} are neither positions nor a mask, and required")
        known = {*_RECIPE_CHILDREN, self.rope_attr}
        extra = [f"`{name}` ({type(child).__name__})" for name, child in base.named_children()
                 if name not in known and not _is_identity(child)]
        if extra:  # e.g. timm's scale_norm LayerNorm before `proj`: the routed path would skip it
            problems.append(f"child module(s) {', '.join(extra)} are not part of the recipe (the routed path "
                            "would skip them; leave this module out of the targets)")
        own = [f"`{name}`" for name, _ in base.named_parameters(recurse=False)]
        if own:  # e.g. EVA's q_bias / v_bias, added to qkv's output by hand: the routed path would drop them
            problems.append(f"parameter(s) {', '.join(own)} of the module itself are not part of the recipe")
        if not isinstance(getattr(base, "scale", 1.0), (int, float)):
            problems.append(f"`scale` is a {type(base.scale).__name__}, not a number")
        if problems:
            raise UnsupportedModuleError(
                f"{type(base).__name__}{where} is not an attention module of a supported shape: "
                + "; ".join(problems)
                + ". Expected the common recipe: a fused `qkv` Linear, `num_heads`, optional `q_norm`/`k_norm`, "
                "an optional RoPE, and `proj`."
            )

    # -- the call ------------------------------------------------------------------------------------
    def bind(self, args: tuple[Any, ...], kwargs: dict[str, Any]) -> tuple[Tensor, BoundCall]:
        """Map the replaced module's positional and keyword arguments to (x, {name: value})."""
        if args:
            x, rest = args[0], args[1:]
        elif "x" in kwargs:
            kwargs = dict(kwargs)
            x, rest = kwargs.pop("x"), ()
        else:
            raise TypeError("attention forward needs the input tokens x as first argument")
        if len(rest) > len(self.arg_names):
            raise TypeError(f"attention forward takes (x, {', '.join(self.arg_names)}), got {1 + len(rest)} positional arguments")
        call: BoundCall = dict.fromkeys(self.arg_names)
        call.update(zip(self.arg_names, rest))
        for name, value in kwargs.items():
            if name not in call:
                raise TypeError(f"attention forward got an unexpected keyword argument {name!r}; "
                                f"takes (x, {', '.join(self.arg_names)})")
            if name in self.arg_names[: len(rest)]:
                raise TypeError(f"attention forward got multiple values for argument {name!r}")
            call[name] = value
        return x, call

    def mask(self, call: BoundCall) -> Tensor | None:
        return call.get(self.mask_arg) if self.mask_arg else None

    def check_routable(self, call: BoundCall, path: str = "") -> None:
        """Refuse a call whose arguments the routed path cannot honour (the exact policy runs the module itself)."""
        given = [f"{name}={call[name]!r}" for name, default in self.unsupported if _differs(call.get(name), default)]
        if given:
            raise UnsupportedModuleError(f"{path or 'PrimeAttention'}: routing cannot honour {', '.join(given)}; "
                                         "use the 'exact' policy for such calls")

    # -- the computation -----------------------------------------------------------------------------
    def num_heads(self, base: nn.Module) -> int:
        return int(getattr(base, "num_heads"))

    def head_dim(self, base: nn.Module) -> int:
        return cast(nn.Linear, base.qkv).in_features // self.num_heads(base)

    def scale(self, base: nn.Module) -> float:
        return float(getattr(base, "scale", self.head_dim(base) ** -0.5))

    def dropout_p(self, base: nn.Module) -> float:
        drop = getattr(base, "attn_drop", None)
        return float(drop.p) if base.training and isinstance(drop, nn.Dropout) else 0.0

    def rope(self, base: nn.Module, call: BoundCall) -> Callable[[Tensor, Any], Tensor] | None:
        return getattr(base, self.rope_attr, None)

    def qkv(self, base: nn.Module, x: Tensor, call: BoundCall) -> tuple[Tensor, Tensor, Tensor]:
        """q, k, v of shape (B, H, N, d), after q/k norm and RoPE, exactly as ``base`` computes them."""
        B, N, C = x.shape
        H = self.num_heads(base)
        qkv = cast(nn.Module, base.qkv)(x).reshape(B, N, 3, H, C // H).permute(2, 0, 3, 1, 4)  # (3, B, H, N, d)
        q, k, v = qkv.unbind(0)  # (B, H, N, d) each
        q_norm, k_norm = getattr(base, "q_norm", None), getattr(base, "k_norm", None)
        if q_norm is not None:
            q = q_norm(q)
        if k_norm is not None:
            k = k_norm(k)
        rope = self.rope(base, call)
        pos = call.get(self.pos_arg) if self.pos_arg else None
        if rope is not None and pos is not None:
            q, k = rope(q, pos), rope(k, pos)
        return q, k, v

    def project(self, base: nn.Module, y: Tensor) -> Tensor:
        """Output projection of merged heads y (B, N, C)."""
        y = cast(nn.Module, base.proj)(y)
        drop = getattr(base, "proj_drop", None)
        return drop(y) if drop is not None else y

    @staticmethod
    def infer(base: nn.Module) -> "AttentionSpec":
        """A spec for an unknown attention class, read off its forward signature: arguments other than the
        positions and the mask are `unsupported` (their defaults only)."""
        params = _argument_names(base)
        pos = next((p for p in ("pos", "xpos", "positions", "rope_pos") if p in params), None)
        mask = next((p for p in ("attn_mask", "attn_bias", "mask") if p in params), None)
        defaults = {p.name: p.default for p in inspect.signature(base.forward).parameters.values()}
        unsupported = tuple((p, defaults[p]) for p in params if p not in (pos, mask))
        return AttentionSpec(arg_names=params, pos_arg=pos, mask_arg=mask, unsupported=unsupported)


_RECIPE_CHILDREN = ("qkv", "q_norm", "k_norm", "attn_drop", "proj", "proj_drop")


def _differs(value: Any, default: Any) -> bool:
    """Whether an argument was given a value other than its default (None counts as not given)."""
    if value is None or value is default:
        return False
    try:
        return bool(value != default)
    except (RuntimeError, TypeError):  # a tensor, say: given
        return True


def _is_identity(module: nn.Module) -> bool:
    return isinstance(module, nn.Identity) or (isinstance(module, nn.Dropout) and module.p == 0)


def _argument_names(base: nn.Module) -> tuple[str, ...]:
    """Names of ``base.forward``'s named arguments after x."""
    named = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    params = inspect.signature(base.forward).parameters.values()
    return tuple(p.name for p in params if p.kind in named)[1:]
