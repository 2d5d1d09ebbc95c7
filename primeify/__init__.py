"""primeify: routed mixture-of-heads global attention (VGGT-Prime) for visual geometry transformers.

    import primeify
    primeify.wrap(model)                         # backbone detected; policy "exact" until trained
    primeify.set_policy(model, "fixed", fractions=(0.5, 0.42, 0.08))
    print(primeify.format_routing_report(primeify.routing_report(model)))
    primeify.unwrap(model)                       # the very same original modules
    primeify.merge_tokens(model, 0.5)            # FastVGGT-style token merging before global attention
    print(primeify.format_merging_report(primeify.merging_report(model)))  # after a forward: effective ratios
    primeify.unmerge_tokens(model)
"""

from __future__ import annotations

from .adapters import list_backbones
from .distill import Distiller
from .errors import (
    AlreadyWrappedError,
    ArtifactError,
    BackboneMismatchError,
    CheckpointError,
    DataReadError,
    DeviceError,
    InputError,
    InputNotFoundError,
    MergingError,
    MissingPackageError,
    NoBuiltinModelError,
    NonFiniteInputError,
    NotWrappedError,
    PrimeifyError,
    RunExistsError,
    TargetNotFoundError,
    TeacherError,
    UninitializedWeightsError,
    UnsupportedModuleError,
    WeightsError,
)
from .layers.attention import PrimeAttention
from .layers.config import PrimeConfig
from .layers.policy import POLICY_NAMES
from .layers.router import HeadRouter
from .layers.spec import AttentionSpec
from .layers.surrogate import SurrogateAttention
from .merging.merging import MergedAttention, format_merging_report, merge_tokens, merged_layers, merging_report, unmerge_tokens
from .model.export import save
from .model.inspection import format_inspection, inspect
from .model.surgery import (
    apply_probe_budget,
    apply_thresholds,
    format_routing_report,
    load,
    prime_layers,
    routing_report,
    set_policy,
    temporary_policy,
    unwrap,
    wrap,
)
from .pipeline.recipe import RecipeError
from .version import __version__ as __version__  # pyproject.toml alone states it (`primeify.version`)

__all__ = [
    "wrap",
    "unwrap",
    "set_policy",
    "temporary_policy",
    "apply_thresholds",
    "apply_probe_budget",
    "routing_report",
    "format_routing_report",
    "prime_layers",
    "merge_tokens",
    "unmerge_tokens",
    "merged_layers",
    "merging_report",
    "format_merging_report",
    "inspect",
    "format_inspection",
    "save",
    "load",
    "list_backbones",
    "PrimeAttention",
    "MergedAttention",
    "PrimeConfig",
    "HeadRouter",
    "SurrogateAttention",
    "AttentionSpec",
    "POLICY_NAMES",
    "Distiller",
    "RecipeError",
    "PrimeifyError",
    "InputError",
    "InputNotFoundError",
    "RunExistsError",
    "MissingPackageError",
    "DeviceError",
    "DataReadError",
    "AlreadyWrappedError",
    "NotWrappedError",
    "TargetNotFoundError",
    "UnsupportedModuleError",
    "BackboneMismatchError",
    "NonFiniteInputError",
    "UninitializedWeightsError",
    "ArtifactError",
    "TeacherError",
    "WeightsError",
    "CheckpointError",
    "NoBuiltinModelError",
    "MergingError",
]

