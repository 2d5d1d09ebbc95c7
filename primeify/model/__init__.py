"""A wrapped model: its state, surgery in and out, artifacts, static plans, inspection and routing cost."""

from __future__ import annotations

from .cost import DECISIONS, layer_cost, routing_cost
from .export import (
    CONFIG_NAME,
    FORMAT_VERSION,
    WEIGHTS_DTYPE,
    WEIGHTS_NAME,
    Artifact,
    read_artifact,
    save,
    write_probe_budget,
    write_static_plan,
    write_thresholds,
)
from .inspection import format_inspection, inspect
from .state import MERGE_STATE, WrapState, check_not_merged, prime_layers, replace_module
from .static import apply_plan, derive_plan, format_plan, mode_statistics, plan_by_damage, plan_on
from .surgery import (
    apply_probe_budget,
    apply_thresholds,
    format_routing_report,
    load,
    min_tokens_set_to,
    mode_counts,
    routing_report,
    set_policy,
    share_gate,
    temporary_policy,
    unwrap,
    wrap,
)

__all__ = [
    # state
    "WrapState", "prime_layers", "replace_module", "check_not_merged", "MERGE_STATE",
    # surgery
    "wrap", "unwrap", "load", "set_policy", "temporary_policy", "apply_thresholds", "apply_probe_budget",
    "routing_report", "mode_counts", "format_routing_report", "share_gate", "min_tokens_set_to",
    # export
    "save", "read_artifact", "write_thresholds", "write_probe_budget", "write_static_plan", "Artifact", "CONFIG_NAME",
    "WEIGHTS_NAME", "FORMAT_VERSION", "WEIGHTS_DTYPE",
    # static
    "mode_statistics", "derive_plan", "plan_by_damage", "format_plan", "apply_plan", "plan_on",
    # inspection
    "inspect", "format_inspection",
    # cost
    "routing_cost", "layer_cost", "DECISIONS",
]
