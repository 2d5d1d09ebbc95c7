"""The arithmetic of token merging: which tokens merge where, and merging and unmerging a sequence.

Pure tensor functions, no modules: `partition` splits a sequence of S frames of P tokens into destinations and
sources, `bipartite_match` pairs sources with their most cosine-similar destination (ToMe's bipartite soft
matching), `plan_merge` turns the chosen pairs into slots, and `merge` / `unmerge` apply a plan to tokens and to
a layer's outputs. `primeify.merging.MergedAttention` puts them around a layer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from ..errors import MergingError

__all__ = ["MergePlan", "MergeStats", "SharedPlans", "shared_plans", "DST_STRIDE", "check_ratio", "partition", "bipartite_match",
           "plan_merge", "merge", "unmerge", "merge_positions"]

DST_STRIDE = 4  # one extra destination per 4 patches of a later frame: FastVGGT's one per 2x2 cell
_SCORES_PER_CHUNK = 2**24  # similarities computed at once: bounds the memory of matching on long sequences


def check_ratio(ratio: float) -> float:
    """``ratio`` as a float.

    Args:
        ratio: share of the eligible tokens merged away.

    Raises:
        MergingError (a ValueError): ``ratio`` is not a number in [0, 1) (a bool, a string, NaN, 1 or more, negative).
    """
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0.0 <= ratio < 1.0:
        raise MergingError(f"the merge ratio is the share of eligible tokens merged away, a number in [0, 1); got {ratio!r}")
    return float(ratio)


@dataclass(frozen=True)
class MergeStats:
    """What one call merged.

    Attributes:
        tokens: tokens N of the call.
        merged: tokens merged away (each sample the same number).
        eligible: tokens that could be merged (patch tokens of the frames after the protected first one).
    """

    tokens: int
    merged: int
    eligible: int

    @property
    def kept(self) -> int:
        """Tokens the wrapped layer saw."""
        return self.tokens - self.merged

    @property
    def effective_ratio(self) -> float:
        """Merged tokens / eligible tokens (0 when none is eligible)."""
        return self.merged / self.eligible if self.eligible else 0.0


@dataclass(frozen=True)
class MergePlan:
    """Where every token goes in one call.

    Attributes:
        slot: (B, N) the slot of every token in the merged sequence; a merged token shares its destination's.
        kept: (B, N') the token behind every slot, ascending: the merged sequence keeps the original order.
    """

    slot: Tensor
    kept: Tensor


class SharedPlans:
    """Merge plans that groups of consecutive layers share within one forward (LiteVGGT's cached merging).

    Layer ``index`` leads its group when ``index % every == 0``: it matches and stores its plan; the others reuse
    their leader's, which skips their matching (token similarity changes little between adjacent layers). Every
    forward starts at layer 0, which opens a new generation: a follower only takes a plan its leader made in this
    forward, for tokens of the same shape and device, and otherwise matches for itself.

    Args:
        every: layers per group; 1 matches in every layer.
    """

    def __init__(self, every: int) -> None:
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise MergingError(f"layers per shared merge plan must be an int >= 1; got {every!r}")
        self.every = every
        self._generation = 0
        self._plans: dict[int, tuple[int, tuple[object, ...], MergePlan, MergeStats]] = {}  # by leader, with its generation

    def leader(self, index: int) -> int:
        """The layer whose plan layer ``index`` uses."""
        return index - index % self.every

    def get(self, index: int, key: tuple[object, ...]) -> tuple[MergePlan, MergeStats] | None:
        """The plan layer ``index`` may reuse for tokens described by ``key`` (None: match afresh)."""
        if index == 0:
            self._generation += 1
        leader = self.leader(index)
        stored = self._plans.get(leader) if leader != index else None
        if stored is None or stored[0] != self._generation or stored[1] != key:
            return None
        return stored[2], stored[3]

    def put(self, index: int, key: tuple[object, ...], plan: MergePlan, stats: MergeStats) -> None:
        """Store the plan a group's leader matched."""
        if index == self.leader(index):
            self._plans[index] = (self._generation, key, plan, stats)


def shared_plans(every: int) -> SharedPlans | None:
    """`SharedPlans` for groups of ``every`` layers, or None for 1 (every layer matches for itself).

    Raises:
        MergingError (a ValueError): ``every`` is not an int >= 1.
    """
    plans = SharedPlans(every)
    return plans if plans.every > 1 else None


def partition(frames: int, tokens_per_frame: int, special: int, merge: int, *, protect_first_frame: bool = True,
              seed: int = 0) -> tuple[Tensor, Tensor]:
    """Destination and source token indices (each ascending, int64, on the CPU) of a sequence of frames.

    Args:
        frames: frames S in the sequence.
        tokens_per_frame: tokens P per frame, special tokens included.
        special: special tokens at the start of every frame: always destinations.
        merge: sources that will be merged: fewer extra destinations are drawn where `DST_STRIDE` would leave fewer.
        protect_first_frame: every token of the first frame is a destination (its patches are not eligible).
        seed: draws which patch of each group of consecutive patches is the extra destination.
    """
    patches = tokens_per_frame - special
    first = 1 if protect_first_frame else 0
    later = frames - first
    extra = 0
    if later > 0:
        extra = max(0, min(math.ceil(patches / DST_STRIDE), patches - math.ceil(merge / later)))
    is_dst = torch.ones(frames, tokens_per_frame, dtype=torch.bool)  # (S, P)
    is_dst[first:, special:] = False
    if extra:
        edges = torch.arange(extra + 1) * patches // extra  # (extra + 1,) bounds of the groups of patches
        jitter = torch.rand(later, extra, generator=torch.Generator().manual_seed(seed))  # (S - first, extra)
        picks = edges[:-1] + (jitter * (edges[1:] - edges[:-1])).long()  # (S - first, extra) one patch per group
        is_dst[first:, special:].scatter_(1, picks, True)  # a view: marks the picks in is_dst
    flat = is_dst.flatten()  # (S * P,)
    return flat.nonzero().squeeze(1), (~flat).nonzero().squeeze(1)


@torch.no_grad()
def bipartite_match(metric: Tensor, src: Tensor, dst: Tensor, merge: int) -> tuple[Tensor, Tensor]:
    """Bipartite soft matching (ToMe): the ``merge`` sources most similar to some destination, and that destination.

    Args:
        metric: (B, N, D) features of the tokens, compared by cosine similarity.
        src: (Ns,) source token indices.
        dst: (Nd,) destination token indices.
        merge: sources to merge, at most Ns.

    Returns:
        The merged sources (B, merge) and the destination of each (B, merge), as token indices.
    """
    unit = F.normalize(metric, dim=-1)  # (B, N, D)
    best, choice = _best_destinations(unit[:, src], unit[:, dst])  # (B, Ns) each
    order = best.argsort(dim=1, descending=True, stable=True)[:, :merge]  # (B, merge) positions in src
    return src[order], dst[choice.gather(1, order)]


def _best_destinations(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Per row of a (B, Ns, D): its largest dot product with the rows of b (B, Nd, D) and which row, (B, Ns) each."""
    B, Ns, _ = a.shape
    chunk = max(1, _SCORES_PER_CHUNK // max(1, B * b.shape[1]))
    bt = b.transpose(1, 2)  # (B, D, Nd)
    parts = [torch.bmm(a[:, i:i + chunk], bt).max(dim=2) for i in range(0, Ns, chunk)]  # (B, chunk, Nd) -> (B, chunk)
    return torch.cat([p.values for p in parts], dim=1), torch.cat([p.indices for p in parts], dim=1)


def plan_merge(tokens: int, sources: Tensor, destinations: Tensor) -> MergePlan:
    """The plan that merges ``sources`` (B, r) into ``destinations`` (B, r), token indices of ``tokens`` tokens."""
    B, r = sources.shape
    keep = torch.ones(B, tokens, dtype=torch.bool, device=sources.device).scatter_(1, sources, False)  # (B, N)
    rank = keep.cumsum(dim=1) - 1  # (B, N) the slot of each kept token
    slot = rank.scatter(1, sources, rank.gather(1, destinations))  # (B, N) a source takes its destination's slot
    kept = torch.sort((~keep).to(torch.uint8), dim=1, stable=True).indices[:, :tokens - r]  # (B, N - r) kept, ascending
    return MergePlan(slot, kept)


def merge(x: Tensor, plan: MergePlan) -> Tensor:
    """Tokens (B, N, C) -> (B, N', C): each slot the mean of the tokens in it (every token of weight one: each
    layer merges the full sequence afresh, so no token stands for others yet)."""
    B, N, C = x.shape
    slots = plan.kept.shape[1]
    index = plan.slot.unsqueeze(-1)  # (B, N, 1)
    sums = x.new_zeros(B, slots, C).scatter_add(1, index.expand(B, N, C), x)  # (B, N', C)
    sizes = x.new_zeros(B, slots, 1).scatter_add(1, index, x.new_ones(B, N, 1))  # (B, N', 1) tokens per slot
    return sums / sizes


def unmerge(y: Tensor, plan: MergePlan) -> Tensor:
    """Outputs (B, N', C) -> (B, N, C): every token gets the output of its slot."""
    B, N = plan.slot.shape
    return y.gather(1, plan.slot.unsqueeze(-1).expand(B, N, y.shape[-1]))


def merge_positions(pos: Tensor, plan: MergePlan) -> Tensor:
    """Positions (B or 1, N, k) -> (B, N', k): each slot keeps the position of its own token (a kept one)."""
    B, slots = plan.kept.shape
    pos = pos.expand(B, *pos.shape[1:])  # (B, N, k)
    return pos.gather(1, plan.kept.unsqueeze(-1).expand(B, slots, pos.shape[-1]))


