"""The layers: PrimeAttention, one global-attention module routed per (sample, head), and everything it is built of."""

from __future__ import annotations

from .attention import PrimeAttention, every_pair
from .chunks import scratch, token_chunks
from .config import BOUNDS, CHOICES, CRITERIA, PROBE_MODES, SALIENCY_UNITS, PrimeConfig, check_thresholds
from .dropout import seeded_dropout
from .gate import AUTO, CACHE_NAME, LADDER, AutoGate, device_key
from .modes import (
    BINARY,
    COST_RANK,
    EXACT,
    MEAN,
    MODE_NAMES,
    PAPER_STAGE2,
    PROBED,
    STRIDED,
    SURROGATE,
    THREE_MODES,
    Mode,
    Routing,
    split_counts,
)
from .passthrough import PassThrough
from .policy import (
    POLICY_NAMES,
    ExactPolicy,
    FixedPolicy,
    LayerPolicy,
    Policy,
    RoutedPolicy,
    SoftPolicy,
    StaticPolicy,
    Thresholds,
    make_policy,
)
from .probe import exact_rows, probe_indices, projected_error
from .probe_policy import ProbePolicy
from .reference import ReferenceAttention, Rope2D, grid_positions
from .router import HeadRouter
from .spec import AttentionSpec, BoundCall
from .strided import strided_keys
from .surrogate import SurrogateAttention
from .tuned import TunedProjections

__all__ = [
    # config
    "PrimeConfig", "check_thresholds", "SALIENCY_UNITS", "CRITERIA", "PROBE_MODES", "CHOICES", "BOUNDS",
    # spec
    "AttentionSpec", "BoundCall",
    # policy
    "MEAN", "SURROGATE", "EXACT", "MODE_NAMES", "THREE_MODES", "PROBED", "COST_RANK", "STRIDED", "BINARY",
    "PAPER_STAGE2", "ExactPolicy", "RoutedPolicy", "SoftPolicy", "FixedPolicy", "ProbePolicy", "LayerPolicy",
    "StaticPolicy", "Mode", "Policy", "Routing", "POLICY_NAMES", "Thresholds", "make_policy", "split_counts",
    # attention
    "PrimeAttention", "every_pair",
    # router
    "HeadRouter",
    # surrogate
    "SurrogateAttention",
    # probe
    "probe_indices", "exact_rows", "projected_error",
    # strided
    "strided_keys",
    # tuned
    "TunedProjections",
    # passthrough
    "PassThrough",
    # dropout
    "seeded_dropout",
    # chunks (CPU_CHUNK_BYTES, a setting, is read from primeify.layers.chunks itself)
    "scratch", "token_chunks",
    # reference
    "ReferenceAttention", "Rope2D", "grid_positions",
    # gate
    "AutoGate", "AUTO", "CACHE_NAME", "LADDER", "device_key",
]
