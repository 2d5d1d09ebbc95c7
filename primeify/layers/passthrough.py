"""`PassThrough`: a wrapper layer that code around it can read like the module it wraps.

Upstream code reads attributes of its attention modules (``num_heads``, ``rope``, ...), so a layer that
replaces one (`PrimeAttention`, `MergedAttention`) answers for ``base`` whatever it does not have
itself, except the module's other entry points (``forward_*``): they would compute without the wrapper.
"""

from __future__ import annotations

from typing import Any, ClassVar

from torch import nn

__all__ = ["PassThrough"]


class PassThrough(nn.Module):
    """Attribute reads fall through to ``self.base``; ``forward*`` entry points are refused.

    Subclasses set ``own_children`` (names that must never fall through: their own submodules) and
    ``bypassed`` (what calling a ``forward*`` of ``base`` directly would skip, for the message).
    """

    own_children: ClassVar[tuple[str, ...]] = ("base",)
    bypassed: ClassVar[str] = "the wrapper"

    def __getattr__(self, name: str) -> Any:
        try:
            return super().__getattr__(name)
        except AttributeError:
            if name in self.own_children:
                raise
            if name.startswith("forward"):  # e.g. VGGT-Omega's forward_list
                raise AttributeError(f"{type(self.base).__name__}.{name} is not available through "
                                     f"{type(self).__name__}: it would bypass {self.bypassed}; call the layer "
                                     "itself") from None
            return getattr(self.base, name)
