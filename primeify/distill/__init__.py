"""Distillation of routers and surrogates from the frozen original (the paper's section 4.4)."""

from .losses import latent_loss, router_loss
from .stage1 import Stage1Policy
from .targets import AttentionTargets, attention_targets, chunk_size_for
from .trainer import Distiller, StageSummary

__all__ = ["Distiller", "StageSummary", "Stage1Policy", "AttentionTargets", "attention_targets", "chunk_size_for",
           "latent_loss", "router_loss"]
