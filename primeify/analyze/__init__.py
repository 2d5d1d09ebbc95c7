"""Analysis of a model's global attention: how selective its heads are."""

from .attention import attention_structure, format_attention_structure, head_statistics

__all__ = ["attention_structure", "format_attention_structure", "head_statistics"]
