"""The ``da3`` adapter: Depth Anything 3 (ByteDance-Seed/Depth-Anything-3, PyPI ``depth-anything-3==0.1.1``).

A model is DA3 when some submodule (the DINOv2 ViT, ``backbone.pretrained`` upstream) holds a
ModuleList ``blocks`` of blocks with ``.attn.qkv`` and the integer fields ``alt_start`` and
``rope_start`` that DA3 adds to DINOv2. The class name plays no part, so the bare
``DepthAnything3Net``, the user-facing ``DepthAnything3`` wrapper (targets then start with
``model.``) and nested presets are all recognised. Targets mirror the backbone loop: block i is global
when ``alt_start != -1 and i >= alt_start and i % 2 == 1`` (small/base 5, 7, 9, 11; large 9, ..., 23;
giant 13, 15, ..., 39, since its alt_start is odd). Presets with ``alt_start == -1`` (da3metric-large,
da3mono-large) have no global attention and are refused.

``Attention.forward(x, pos=None, attn_mask=None)`` follows the common recipe (q/k LayerNorm where
enabled, ``rope(q, pos)`` from ``.rope``, default scale). Global positions put every patch at (1, 1)
and token 0 at (0, 0): RoPE cancels among patches but not against token 0, so it is applied. A mask
is broadcast over heads as upstream does, and ignored where upstream's manual path (``fused_attn=False``)
ignores it. The network expects ImageNet-normalised images; `forward` normalises.
"""

from __future__ import annotations

import json
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import torch
from torch import Tensor, nn

from primeify.data.preprocess import resize
from primeify.errors import BackboneMismatchError, InputError, MissingPackageError, WeightsError
from primeify.geometry import points_from_depth
from primeify.layers.spec import AttentionSpec, BoundCall

from .base import Adapter, import_upstream, load_weights, read_state_dict
from .common import find_submodules, flatten_outputs, join_path, mismatch_error

__all__ = ["DA3Adapter", "DA3AttentionSpec", "GLOBAL_PRESETS", "LOCAL_ONLY_PRESETS"]

# Upstream presets (depth_anything_3/configs/*.yaml) by whether their backbone has global attention.
GLOBAL_PRESETS = ("da3-small", "da3-base", "da3-large", "da3-giant", "da3nested-giant-large")
LOCAL_ONLY_PRESETS = ("da3metric-large", "da3mono-large")

_EXPECTED = ("Depth Anything 3 backbone (a submodule with a ModuleList `blocks` of blocks with `.attn.qkv` "
             "and integer `alt_start` and `rope_start`, i.e. `backbone.pretrained`)")
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class DA3AttentionSpec(AttentionSpec):
    """DA3's DINOv2 ``Attention``: the common recipe, with the mask (B, N, N) broadcast over heads."""

    arg_names: tuple[str, ...] = ("pos", "attn_mask")
    pos_arg: str | None = "pos"
    mask_arg: str | None = "attn_mask"

    def mask(self, call: BoundCall) -> Tensor | None:
        mask = super().mask(call)
        return None if mask is None else mask[:, None]  # (B, 1, N, N): upstream repeats it per head


_FUSED_SPEC = DA3AttentionSpec()
_MANUAL_SPEC = DA3AttentionSpec(mask_arg=None)  # upstream's non-fused path drops the mask


def _is_vit(module: nn.Module) -> bool:
    """Whether ``module`` is laid out like DA3's ``DinoVisionTransformer``."""
    blocks = getattr(module, "blocks", None)
    fields = (getattr(module, "alt_start", None), getattr(module, "rope_start", None))
    return (isinstance(blocks, nn.ModuleList) and len(blocks) > 0
            and all(isinstance(f, int) and not isinstance(f, bool) for f in fields)
            and all(hasattr(getattr(block, "attn", None), "qkv") for block in blocks))


def _global_blocks(vit: nn.Module) -> list[int]:
    """Indices of the blocks the backbone loop runs as global attention."""
    start = cast(int, vit.alt_start)
    return [i for i in range(len(cast(nn.ModuleList, vit.blocks))) if start != -1 and i >= start and i % 2 == 1]


class DA3Adapter(Adapter):
    """Depth Anything 3: global attention over (B, S*P, C) in the backbone's odd blocks from ``alt_start`` on."""

    name = "da3"
    description = "Depth Anything 3 (depth-anything-3): backbone.pretrained.blocks.{i}.attn, odd i >= alt_start"
    expected = _EXPECTED
    install = "pip install addict omegaconf einops && pip install --no-deps depth-anything-3==0.1.1"
    patch_size = 14
    special_tokens = 1  # cls, overwritten by a camera token at alt_start
    default_resolution = (504, 504)  # 36 x 36 patches + 1 = 1297 tokens
    sizes = ("full", *GLOBAL_PRESETS)  # "full": da3-large (the giant presets also import upstream's optional evo)
    resolution = 504  # the longest side of upstream's default "upper_bound_resize"

    def __init__(self, preset: str | None = None) -> None:
        """``preset``: the upstream preset `build` gives a checkpoint that does not name its own (``--preset``)."""
        self.preset = preset

    # -- the module tree -------------------------------------------------------------------------
    def detect(self, model: nn.Module) -> bool:
        return bool(find_submodules(model, _is_vit))

    def targets(self, model: nn.Module) -> list[str]:
        return [join_path(path, f"blocks.{i}.attn")
                for path, vit in find_submodules(model, _is_vit) for i in _global_blocks(vit)]

    def spec(self, model: nn.Module, path: str, module: nn.Module) -> AttentionSpec:
        return _FUSED_SPEC if getattr(module, "fused_attn", True) else _MANUAL_SPEC

    def check_model(self, model: nn.Module) -> None:
        """Refuse a model that is not DA3, or a DA3 preset without global attention."""
        vits = find_submodules(model, _is_vit)
        if not vits:
            raise mismatch_error(self, model, _EXPECTED)
        if not self.targets(model):
            preset = getattr(model, "model_name", None)  # set by the DepthAnything3 wrapper
            what = f"preset {preset!r}" if preset else type(model).__name__
            raise BackboneMismatchError(
                f"this Depth Anything 3 model ({what}) has no global attention: its backbone {vits[0][0] or 'root'!r} "
                f"has alt_start = {vits[0][1].alt_start}, as the presets {' and '.join(LOCAL_ONLY_PRESETS)} do, so "
                f"there is nothing to accelerate. Presets with global attention: {', '.join(GLOBAL_PRESETS)}"
            )

    # -- running it ------------------------------------------------------------------------------
    def forward(self, model: nn.Module, images: Tensor) -> dict[str, Tensor]:
        """Every output tensor of the network on images (B, S, 3, H, W) in [0, 1], ImageNet-normalised here.

        A ``DepthAnything3`` wrapper is run through its network (``.model``): the wrapper's own forward
        runs under inference mode and fp16/bf16 autocast. Nested outputs get dotted keys.
        """
        inner = getattr(model, "model", None)
        net = inner if isinstance(inner, nn.Module) and self.detect(inner) else model
        mean = torch.tensor(_IMAGENET_MEAN, device=images.device, dtype=images.dtype).view(3, 1, 1)
        std = torch.tensor(_IMAGENET_STD, device=images.device, dtype=images.dtype).view(3, 1, 1)
        return flatten_outputs(net((images - mean) / std))

    def geometry(self, outputs: dict[str, Tensor], height: int, width: int) -> dict[str, Tensor]:
        """DA3 predicts depth and world-to-camera cameras; points are unprojected from them."""
        depth, extrinsics = outputs["depth"], outputs["extrinsics"]
        return {"depth": depth, "extrinsics": extrinsics,
                "points": points_from_depth(depth, outputs["intrinsics"], extrinsics)}

    # -- images ----------------------------------------------------------------------------------
    def _resized(self, height: int, width: int) -> tuple[int, int]:
        """Upstream's first resize: the longest side to 504 (Python rounding, at least 1 pixel)."""
        longest = max(height, width)
        if longest == self.resolution:
            return height, width
        scale = self.resolution / longest
        return max(1, round(height * scale)), max(1, round(width * scale))

    def _to_grid(self, x: int) -> int:
        """Nearest multiple of the patch size, ties going up, at least 1 (as upstream)."""
        down = x // self.patch_size * self.patch_size
        up = down + self.patch_size
        return max(1, up if up - x <= x - down else down)

    def target_size(self, height: int, width: int) -> tuple[int, int]:
        """Longest side 504, then each side to the nearest multiple of 14 (1080x1920 -> 284x504 -> 280x504)."""
        h, w = self._resized(height, width)
        return self._to_grid(h), self._to_grid(w)

    def preprocess(self, images: Tensor) -> Tensor:
        """Images (S, 3, h, w) in [0, 1] -> (S, 3, H, W) in [0, 1]: the two resizes of upstream (bicubic here).

        The ImageNet normalisation is left to `forward`, which takes [0, 1] images like every adapter.
        """
        resized = resize(images, self._resized(*images.shape[-2:]))
        return resize(resized, self.target_size(*images.shape[-2:]))

    # -- building --------------------------------------------------------------------------------
    def tiny_model(self, seed: int = 0) -> nn.Module:
        """The real da3-small network (34 M parameters; depth is fixed by the preset) with random weights."""
        with torch.random.fork_rng(devices=[]):  # seeded without touching the caller's RNG
            torch.manual_seed(seed)
            return self._network("da3-small").eval()

    def full_model(self, size: str = "full") -> tuple[nn.Module, str]:
        self.check_size(size)
        preset = "da3-large" if size == "full" else size
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            try:
                model = self._network(preset).eval()
            except ModuleNotFoundError as exc:  # e.g. the giant presets' 3DGS head imports evo
                raise MissingPackageError(f"upstream builds {preset} with the package {exc.name!r}, which is not "
                                          f"installed: pip install {exc.name}") from exc
        return model, f"upstream depth_anything_3 preset {preset}, random weights"

    # Takes no other keyword arguments (the preset fixes the network): narrower than Adapter.build's **kwargs.
    def build(self, weights: str | Path, *, preset: str | None = None) -> nn.Module:  # type: ignore[override]
        """The upstream network (``DepthAnything3Net``, what ``DepthAnything3.model`` holds) from a local checkpoint.

        Args:
            weights: a folder with ``config.json`` (``{"model_name": preset}``) and ``model.safetensors``, as
                ``DepthAnything3.save_pretrained`` and the HF depth-anything/DA3-* repos hold it; or a state
                dict file (``.safetensors`` / ``.pt``) together with ``preset``. Keys may carry the wrapper's
                ``model.`` prefix or not.
            preset: the upstream preset (``da3-small``, ...); needed when the folder has no config.json.
                Defaults to the adapter's own (``DA3Adapter(preset=...)``, the CLI's ``--preset``).

        Raises:
            ImportError: depth-anything-3 is not installed (names the install command).
            ValueError: the preset is missing, unknown, or contradicts config.json.
            WeightsError: the checkpoint file or its config.json is unreadable.
            BackboneMismatchError: the checkpoint is of another backbone or size.
        """
        preset = _preset(Path(weights), preset or self.preset)
        state = read_state_dict(weights, ("model.safetensors", "model.pt"))
        if state and all(key.startswith("model.") for key in state):  # saved from the DepthAnything3 wrapper
            state = {key[len("model."):]: value for key, value in state.items()}
        net = self._network(preset)
        return load_weights(net, _with_tied_aliases(net, state), str(weights), f"{self.name} ({preset})").eval()

    def _network(self, preset: str) -> nn.Module:
        """A randomly initialised upstream network of ``preset``, built from its config without the hub."""
        # Upstream's own deprecated calls (omegaconf's register_new_resolver, torch.jit.script at import, on recent
        # torch): nothing a user can act on.
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", r"register_new_resolver\(\) is deprecated", UserWarning)
            warnings.filterwarnings("ignore", r"`torch\.jit\.script` is deprecated", FutureWarning)
            cfg = import_upstream("depth_anything_3.cfg", self.install, self.name)
            registry = import_upstream("depth_anything_3.registry", self.install, self.name).MODEL_REGISTRY
            _log_through_logging(import_upstream("depth_anything_3.utils.logger", self.install, self.name).logger)
            if preset not in registry:
                raise InputError(f"unknown Depth Anything 3 preset {preset!r}; known: {', '.join(registry)}")
            return cfg.create_object(cfg.load_config(registry[preset]))


def _with_tied_aliases(model: nn.Module, state: dict[str, Tensor]) -> dict[str, Tensor]:
    """``state`` with every name of a tied tensor of ``model``, where the checkpoint holds one of them.

    DA3's DualDPT reuses one module under several names (``head.scratch.output_conv2_aux.{0..3}.2``);
    ``save_pretrained`` (safetensors ``save_model``) writes each tied tensor once, under one name.
    """
    names_of: dict[int, list[str]] = {}
    for name, tensor in model.state_dict(keep_vars=True).items():
        names_of.setdefault(id(tensor), []).append(name)
    state = dict(state)
    for names in names_of.values():
        saved = next((name for name in names if name in state), None)
        if saved is not None:
            state.update({name: state[saved] for name in names if name not in state})
    return state


_UPSTREAM_LEVELS = {"ERROR": logging.ERROR, "WARN": logging.WARNING, "INFO": logging.INFO, "DEBUG": logging.DEBUG}


def _log_through_logging(upstream: Any) -> None:
    """Send the records of DA3's own logger to the `logging` logger ``depth_anything_3``.

    Upstream prints them, INFO and WARN to stdout (where they corrupt ``--json`` output) and INFO on every
    forward pass; through `logging` the application decides where they go and from which level (the CLI:
    stderr, WARNING and above unless ``--verbose``).
    """
    target = logging.getLogger("depth_anything_3")

    def log(level: str, *args: Any, **kwargs: Any) -> None:  # upstream's signature; print's kwargs are moot
        number = _UPSTREAM_LEVELS.get(level.split(":")[0].strip(), logging.INFO)
        if target.isEnabledFor(number):
            target.log(number, " ".join(str(arg) for arg in args))

    upstream.log = log  # the instance attribute shadows the method that info(), warn() ... call


def _preset(path: Path, preset: str | None) -> str:
    """The preset named by ``preset`` and/or the folder's config.json; they must agree."""
    config = path / "config.json" if path.is_dir() else None
    saved = _saved_preset(config) if config is not None and config.is_file() else None
    if preset is not None and saved is not None and preset != saved:
        raise InputError(f"preset {preset!r} was named, but {config} says {saved!r}; drop the preset (--preset) "
                         "or fix the file")
    if preset is None and saved is None:
        raise InputError(f"{path} has no config.json naming its Depth Anything 3 preset: name it with --preset NAME "
                         f"on the command line or build(weights, preset='da3-small') in Python, or give a folder "
                         f'holding it as model.safetensors beside a config.json {{"model_name": NAME}}; presets with '
                         f"global attention: {', '.join(GLOBAL_PRESETS)}")
    return cast(str, preset or saved)  # one of them is given: checked above


def _saved_preset(config: Path) -> str | None:
    """The ``model_name`` of a checkpoint folder's config.json."""
    fix = 'restore it (upstream writes {"model_name": "da3-small"} or another preset) or give the weights file with --preset'
    try:
        saved = json.loads(config.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsError(f"{config} is not readable JSON ({exc}); {fix}") from exc
    if not isinstance(saved, dict):
        raise WeightsError(f"{config} holds a JSON {type(saved).__name__}, not an object; {fix}")
    return saved.get("model_name")
