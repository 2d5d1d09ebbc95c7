"""The adapter contract: everything backbone-specific lives behind these methods.

An adapter knows one backbone family: how to recognise it from its module tree, where its
global attention is and how that attention is computed (an `AttentionSpec`), how to build it
from a local checkpoint, how its images are preprocessed, and a tiny configuration for tests
and demos (a structural twin from `primeify.twins` when the upstream package is absent).
"""

from __future__ import annotations

import difflib
import importlib
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import torch
from torch import Tensor, nn

from primeify.errors import (
    BackboneMismatchError,
    InputError,
    InputNotFoundError,
    MissingPackageError,
    TargetNotFoundError,
    WeightsError,
)
from primeify.layers.spec import AttentionSpec

from .common import mismatch_error

__all__ = ["Adapter", "resolve_targets", "read_state_dict", "load_weights", "import_upstream", "upstream_or_twin"]


class SurgeryAdapter:
    """Where a model's global attention is, and how it is called: all that `primeify.wrap` needs.

    Attributes:
        name: the backbone name used by ``wrap(model, backbone=...)`` and ``--backbone``.
        description: one line for ``primeify inspect`` and listings.
        expected: what `detect` looks for in the module tree, in words, for the mismatch error.
    """

    name: str = ""
    description: str = ""
    expected: str = ""

    def detect(self, model: nn.Module) -> bool:
        """Whether ``model`` is of this backbone, judged from its module tree (not its class name)."""
        return False

    def targets(self, model: nn.Module) -> list[str]:
        """Module paths of the global-attention modules, in forward order."""
        raise NotImplementedError(f"adapter {self.name!r} does not define targets")

    def spec(self, model: nn.Module, path: str, module: nn.Module) -> AttentionSpec:
        """How the module at ``path`` is called and computed."""
        return AttentionSpec()

    def check_model(self, model: nn.Module) -> None:
        """Raise if ``model`` cannot be wrapped as it is: by default, `BackboneMismatchError` when it is not
        of this backbone, saying what was expected (``expected``) and what was found. Adapters add their own
        checks (e.g. weights that were never loaded) after calling this."""
        if not self.detect(model):
            raise mismatch_error(self, model, self.expected)


def no_builtin_model(name: str) -> str:
    """Why a command cannot build a model of a surgery-only backbone, and what to do instead."""
    return (f"the {name} backbone has no built-in architecture, so primeify cannot build it (from --weights, a trained "
            f"teacher or a tiny configuration): build your model in Python and use the Python API, "
            f"primeify.wrap(model, {name!r}, config={{'targets': [...module paths or re: patterns...]}}) and "
            "primeify.Distiller to distil it (see examples/distill_your_model.py)")


class Adapter(SurgeryAdapter):
    """A backbone primeify runs itself: surgery, plus how to run, feed, measure and build the model.

    Attributes:
        install: the command that installs the upstream package (named in errors).
        patch_size: image patch size in pixels.
        special_tokens: tokens per frame that are not patches (camera, register, cls).
        default_resolution: (height, width) of the backbone's default input, for token counts.
        sizes: the published configurations `full_model` builds; ``"full"`` is the flagship.
    """

    install: str = ""
    patch_size: int = 14
    special_tokens: int = 0
    default_resolution: tuple[int, int] | None = None
    sizes: tuple[str, ...] = ()

    # -- running it ------------------------------------------------------------------------------
    def forward(self, model: nn.Module, images: Tensor) -> dict[str, Tensor]:
        """Run ``model`` on images (B, S, 3, H, W) in [0, 1]; every output tensor, by name."""
        out = model(images)
        return {k: v for k, v in out.items() if isinstance(v, Tensor)}

    def lean_forward(self, model: nn.Module, images: Tensor) -> dict[str, Tensor]:
        """`forward`, keeping only the intermediate layers the heads read (less memory at long sequences); the
        same outputs. Backbones whose forward keeps nothing it does not need run `forward` itself."""
        return self.forward(model, images)

    def geometry(self, outputs: dict[str, Tensor], height: int, width: int) -> dict[str, Tensor]:
        """The backbone's predictions in common form, for evaluation: ``depth`` (B, S, H, W) z-depth,
        ``extrinsics`` (B, S, 3, 4) world-to-camera (OpenCV axes), ``points`` (B, S, H, W, 3) world points."""
        raise NotImplementedError(f"adapter {self.name!r} does not map its outputs to depth, cameras and points")

    # -- images ----------------------------------------------------------------------------------
    def target_size(self, height: int, width: int) -> tuple[int, int]:
        """(H, W) the backbone's preprocessing gives an image of ``height`` x ``width`` pixels."""
        raise NotImplementedError(f"adapter {self.name!r} does not define its preprocessing")

    def preprocess(self, images: Tensor) -> Tensor:
        """Images (S, 3, h, w) in [0, 1] -> (S, 3, H, W) as the backbone expects them."""
        from primeify.data.preprocess import resize

        return resize(images, self.target_size(*images.shape[-2:]))

    def tokens_per_frame(self, height: int | None = None, width: int | None = None) -> int:
        """Tokens of one preprocessed frame (special tokens included); default resolution if omitted."""
        if height is None or width is None:
            if self.default_resolution is None:
                raise NotImplementedError(f"adapter {self.name!r} has no default resolution; pass height and width")
            height, width = self.default_resolution
        return self.special_tokens + (height // self.patch_size) * (width // self.patch_size)

    # -- building --------------------------------------------------------------------------------
    def tiny_model(self, seed: int = 0) -> nn.Module:
        """A tiny random-weight model of this backbone's structure, for tests and demos."""
        raise NotImplementedError(f"adapter {self.name!r} has no tiny configuration")

    def build(self, weights: str | Path, **kwargs: Any) -> nn.Module:
        """The upstream model loaded from a local checkpoint file or folder."""
        raise NotImplementedError(f"adapter {self.name!r} cannot build from a checkpoint")

    def full_model(self, size: str = "full") -> tuple[nn.Module, str]:
        """A published configuration with random weights, in eval mode, and a note of what was built.

        For speed and memory only: with the routing mix forced, timing does not depend on the weights,
        and no checkpoint is needed. Built by the installed upstream package, else by primeify's twin.

        Raises:
            InputError (a ValueError): ``size`` is not one of `sizes` (the message lists them).
        """
        raise NotImplementedError(f"adapter {self.name!r} has no published sizes to build")

    def check_size(self, size: str) -> None:
        if size not in self.sizes:
            raise InputError(f"{self.name} has no size {size!r}; sizes: {', '.join(self.sizes) or 'none'}")


def upstream_or_twin(module: str, cls: str, twin: Callable[[], nn.Module], what: str) -> tuple[nn.Module, str]:
    """``module.cls()`` of the installed upstream package with random weights, else ``twin()``; and a note saying which."""
    try:
        upstream = importlib.import_module(module)
    except ImportError:
        return twin().eval(), f"primeify's twin of {what} (upstream {module} is not installed), random weights"
    return getattr(upstream, cls)().eval(), f"upstream {module}.{cls} ({what}), random weights"


def import_upstream(module: str, install: str, backbone: str) -> ModuleType:
    """Import an upstream module, or say which command installs it (`MissingPackageError`, an ImportError)."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingPackageError(
            f"building {backbone} from a checkpoint needs its upstream package ({module!r} is not importable: {exc}); "
            f"install it with: {install}"
        ) from exc


def read_state_dict(path: str | Path, names: Sequence[str] = ("model.safetensors", "model.pt")) -> dict[str, Tensor]:
    """A state dict from a ``.safetensors`` or ``.pt`` file, or from a folder holding one of ``names``.

    ``.pt`` files load with ``torch.load(weights_only=True)``: no pickled code runs.
    """
    path = Path(path)
    if path.is_dir():
        found = [path / n for n in names if (path / n).is_file()]
        if not found:
            raise InputNotFoundError(f"{path} holds none of {', '.join(names)}")
        path = found[0]
    if not path.is_file():
        raise InputNotFoundError(f"checkpoint {path} does not exist")
    state = _read_safetensors(path) if path.suffix == ".safetensors" else _read_torch(path)
    if isinstance(state, dict) and isinstance(state.get("model"), dict):  # {"model": state_dict, ...}
        state = state["model"]
    if not isinstance(state, dict):
        raise BackboneMismatchError(f"{path} holds a {type(state).__name__}, not a state dict")
    return state


_REDO = "download or save it again (torch.save(model.state_dict(), path) or safetensors), or pass another --weights"


def _read_safetensors(path: Path) -> dict[str, Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(path)
    except (SafetensorError, OSError) as exc:
        raise WeightsError(f"{path} is not a readable safetensors file ({exc}): it is truncated, damaged or of "
                           f"another format; {_REDO}") from exc


def _read_torch(path: Path) -> Any:
    """``torch.load(weights_only=True)``; whatever it raises (pickle, zip or key errors alike) means the file is
    not a checkpoint it can read."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise WeightsError(f"{path} is not a PyTorch checkpoint that torch.load(weights_only=True) can read "
                           f"({type(exc).__name__}: {reason}): it is truncated, damaged, not a checkpoint, or holds "
                           f"pickled objects other than tensors; {_REDO}") from exc


def load_weights(model: nn.Module, state: dict[str, Tensor], source: str, backbone: str) -> nn.Module:
    """Load ``state`` strictly; on mismatch, an error naming the missing and unexpected keys."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    wrong = [k for k in expected if k in state and state[k].shape != expected[k].shape]
    if missing or unexpected or wrong:
        def show(keys: list[str]) -> str:
            return f"{len(keys)} ({', '.join(keys[:4])}{', ...' if len(keys) > 4 else ''})"

        raise BackboneMismatchError(
            f"{source} does not fit this {backbone} model: missing keys {show(missing)}, unexpected keys "
            f"{show(unexpected)}, wrong shapes {show(wrong)}. Is it a checkpoint of another backbone or size?"
        )
    model.load_state_dict(state, strict=True)
    return model


def resolve_targets(model: nn.Module, patterns: Sequence[str]) -> list[str]:
    """Module paths from exact paths or ``re:`` patterns (full match), in the model's module order.

    Raises:
        TargetNotFoundError: a path or pattern matches nothing; the message lists the nearest paths.
    """
    names = [name for name, _ in model.named_modules() if name]
    found: set[str] = set()
    for pattern in patterns:
        if pattern.startswith("re:"):
            regex = re.compile(pattern[3:])
            matches = [n for n in names if regex.fullmatch(n)]
            if not matches:
                raise TargetNotFoundError(f"pattern {pattern!r} matches no module path; {_nearest(pattern[3:], names)}")
            found.update(matches)
        elif pattern in names:
            found.add(pattern)
        else:
            raise TargetNotFoundError(f"no module at path {pattern!r}; {_nearest(pattern, names)}")
    return [n for n in names if n in found]


def _nearest(path: str, names: list[str]) -> str:
    close = difflib.get_close_matches(path, names, n=5, cutoff=0.4)
    if not close:  # fall back to the modules that look like attention
        close = [n for n in names if n.rsplit(".", 1)[-1] in ("attn", "attention", "self_attn")][:5]
    return f"nearest real paths: {', '.join(close)}" if close else f"the model has {len(names)} modules, none close"
