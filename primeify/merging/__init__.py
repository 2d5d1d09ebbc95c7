"""FastVGGT-style token merging around the global attention layers: merge plans and the merging wrappers."""

from __future__ import annotations

from .merge_plan import (
    DST_STRIDE,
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
from .merging import (
    MATCH_METRICS,
    MergedAttention,
    format_merging_report,
    merge_tokens,
    merged_layers,
    merging_report,
    unmerge_tokens,
)

__all__ = [
    # merge_plan
    "MergePlan", "MergeStats", "SharedPlans", "shared_plans", "DST_STRIDE", "check_ratio", "partition",
    "bipartite_match", "plan_merge", "merge", "unmerge", "merge_positions",
    # merging
    "MergedAttention", "MATCH_METRICS", "merge_tokens", "unmerge_tokens", "merged_layers", "merging_report",
    "format_merging_report",
]
