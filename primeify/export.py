"""Artifacts: the trained routers and surrogates of a wrapped model, and nothing else.

A folder with ``primeify_config.json`` (format and primeify versions, backbone, target paths,
hyperparameters, per-layer thresholds, a fingerprint of the base weights, a free-form summary)
and ``primeify_model.safetensors`` (router and surrogate weights keyed ``<target>.<name>``, plus the
projections of the base weights when distillation tuned them, ``<target>.base.qkv.weight`` ...).
No pickles: JSON and safetensors only.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from .attention import PrimeAttention
from .config import PrimeConfig, check_thresholds
from .errors import ArtifactError
from .files import default_mode
from .policy import RoutedPolicy, StaticPolicy

__all__ = ["save", "load", "read_artifact", "set_thresholds", "set_static_plan", "Artifact", "CONFIG_NAME", "WEIGHTS_NAME",
           "FORMAT_VERSION"]

CONFIG_NAME = "primeify_config.json"
WEIGHTS_NAME = "primeify_model.safetensors"
FORMAT_VERSION = 1


def _fingerprint(layers: dict[str, PrimeAttention]) -> str:
    """A cheap hash of the base weights of the targets: shapes plus an evenly strided sample."""
    digest = hashlib.sha256()
    for path, layer in layers.items():
        for name, tensor in layer.base.state_dict().items():
            flat = tensor.detach().flatten()
            sample = flat[:: max(1, flat.numel() // 1024)].to("cpu", torch.float64)
            digest.update(f"{path}.{name}{tuple(tensor.shape)}".encode())
            digest.update(sample.numpy().round(5).tobytes())
    return digest.hexdigest()[:16]


def save(model: nn.Module, path: str | Path, *, summary: dict[str, Any] | None = None,
         tuned_base: dict[str, torch.Tensor] | None = None) -> Path:
    """Write the artifact of a wrapped model to the folder ``path`` (created; files replaced atomically).

    ``tuned_base`` adds base weights that distillation tuned (``<target>.base.qkv.weight``, ...), while the
    model holds the original ones: the fingerprint is of the original weights, which the artifact loads onto.
    """
    from .surgery import WrapState, check_not_merged, prime_layers

    check_not_merged(model, "saved")  # the artifact's targets are the layers' paths without merging
    layers = prime_layers(model, required=True)
    state = cast(WrapState, model.primeify_state)
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {f"{p}.{name}": t.detach().to("cpu").contiguous()
               for p, layer in layers.items() for name, t in layer.prime_parameters().items()}
    base = _base_parameters(layers)
    for key, value in (tuned_base or {}).items():
        if key not in base or base[key].shape != value.shape:
            raise ArtifactError(f"tuned base weight {key!r} is not a base parameter of a wrapped layer of that shape")
        tensors[key] = value.detach().to("cpu").contiguous()
    static = all(layer.static_plan is not None for layer in layers.values())
    thresholds = {}
    for p, layer in layers.items():
        # the layer's, or those a routed policy set with its own overrides them with
        tau = layer.policy.routing_thresholds(layer.thresholds) if isinstance(layer.policy, RoutedPolicy) else layer.thresholds
        thresholds[p] = {"tau_low": tau[0], "tau_high": tau[1]}
    from . import __version__

    meta = {
        "format_version": FORMAT_VERSION,
        "primeify_version": __version__,
        "backbone": state.backbone,
        "targets": list(layers),
        "config": state.config.to_dict(),
        "thresholds": thresholds,
        "base_fingerprint": _fingerprint(layers),
        "tuned_base": sorted(tuned_base or {}),
        "static_plan": {p: list(cast(StaticPolicy, layer.static_plan).modes) for p, layer in layers.items()} if static else None,
        "summary": summary or {},
    }
    _atomic_write(out / WEIGHTS_NAME, lambda f: save_file(tensors, f, metadata={"format": "pt"}))
    _atomic_write(out / CONFIG_NAME, lambda f: Path(f).write_text(json.dumps(meta, indent=2) + "\n"))
    return out


def _base_parameters(layers: dict[str, PrimeAttention]) -> dict[str, nn.Parameter]:
    return {f"{p}.base.{name}": t for p, layer in layers.items() for name, t in layer.base.named_parameters()}


def _atomic_write(target: Path, write: Any) -> None:
    for stale in target.parent.glob(f".{target.name}.*"):  # left behind by a write that was killed
        stale.unlink(missing_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, default_mode())  # not mkstemp's (nor safetensors') 0o600: as readable as the rest of the folder
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@dataclass
class Artifact:
    """An artifact read from disk and checked for internal consistency."""

    path: Path
    backbone: str
    targets: list[str]
    config: PrimeConfig
    thresholds: dict[str, dict[str, float]]
    fingerprint: str
    tensors: dict[str, torch.Tensor]
    summary: dict[str, Any]
    tuned_base: list[str]
    static_plan: dict[str, tuple[int, ...]] | None = None  # one mode per head per layer (`primeify.static`)

    def check_against(self, model: nn.Module, backbone: str, layers: dict[str, PrimeAttention]) -> None:
        """Raise `ArtifactError` unless the artifact fits these (not yet inserted) layers."""
        if backbone != self.backbone:
            raise ArtifactError(f"{self.path} was made for backbone {self.backbone!r}, the model is {backbone!r}")
        if list(layers) != self.targets:
            missing = sorted(set(self.targets) - set(layers))
            extra = sorted(set(layers) - set(self.targets))
            raise ArtifactError(f"{self.path} targets do not match the model: in the artifact only {missing[:5]}, "
                                f"in the model only {extra[:5]}")
        expected = {f"{p}.{n}": t.shape for p, layer in layers.items() for n, t in layer.prime_parameters().items()}
        base = _base_parameters(layers)
        expected.update({k: base[k].shape for k in self.tuned_base if k in base})
        missing = sorted(set(expected) - set(self.tensors))
        unexpected = sorted(set(self.tensors) - set(expected))
        wrong = [k for k in expected if k in self.tensors and self.tensors[k].shape != expected[k]]
        if missing or unexpected or wrong:
            raise ArtifactError(
                f"{self.path / WEIGHTS_NAME} does not fit the model: missing {missing[:5]}, unexpected {unexpected[:5]}, "
                f"wrong shape {[(k, tuple(self.tensors[k].shape), tuple(expected[k])) for k in wrong[:5]]}"
            )
        if self.static_plan is not None:
            wrong_heads = [p for p, layer in layers.items() if len(self.static_plan[p]) != layer.num_heads]
            if wrong_heads:
                raise ArtifactError(f"{self.path}'s static plan does not fit the model's head counts at {wrong_heads[:5]}")
        found = _fingerprint(layers)
        if found != self.fingerprint:
            raise ArtifactError(
                f"{self.path} was distilled from other base weights (fingerprint {self.fingerprint}, this model {found}); "
                "load the checkpoint it was made from before wrapping"
            )

    def load_into(self, layers: dict[str, PrimeAttention]) -> None:
        base = _base_parameters(layers)
        with torch.no_grad():
            for key in self.tuned_base:  # projections that distillation tuned, onto the original weights
                base[key].copy_(self.tensors[key])
            for p, layer in layers.items():
                for name, param in layer.prime_parameters().items():
                    param.copy_(self.tensors[f"{p}.{name}"])
                layer.set_thresholds(self.thresholds[p]["tau_low"], self.thresholds[p]["tau_high"])  # read_artifact checked them
                layer.set_static_plan(None if self.static_plan is None else self.static_plan[p])  # check_against: fits

    def set_default_policy(self, layers: dict[str, PrimeAttention]) -> None:
        """The artifact's own policy: its static plan where it has one, else routing by its thresholds."""
        for layer in layers.values():
            layer.policy = layer.static_plan or RoutedPolicy()


def read_artifact(path: str | Path) -> Artifact:
    """Read and validate an artifact folder; `ArtifactError` names what is wrong."""
    folder = Path(path)
    config_file, weights_file = folder / CONFIG_NAME, folder / WEIGHTS_NAME
    for f in (config_file, weights_file):
        if not f.is_file():
            raise ArtifactError(f"{folder} is not a primeify artifact: {f.name} is missing (write one with primeify.save "
                                "or primeify convert)")
    try:
        meta = json.loads(config_file.read_text())
        version = meta["format_version"]
        if version != FORMAT_VERSION:
            raise ArtifactError(f"{config_file} has format version {version}; this primeify reads version {FORMAT_VERSION}")
        config = PrimeConfig.from_any({"saliency": "absolute", **meta["config"]})  # older artifacts: absolute
        artifact = Artifact(folder, meta["backbone"], list(meta["targets"]), config, dict(meta["thresholds"]),
                            meta["base_fingerprint"], {}, dict(meta.get("summary") or {}), list(meta.get("tuned_base", [])))
        for target in artifact.targets:  # checked here: loading sets them on the layers after the weights
            check_thresholds(artifact.thresholds[target]["tau_low"], artifact.thresholds[target]["tau_high"], config.saliency)
        if meta.get("static_plan") is not None:
            plan = meta["static_plan"]
            if sorted(plan) != sorted(artifact.targets):
                raise ArtifactError(f"{config_file}'s static plan does not name the artifact's targets")
            artifact.static_plan = {p: StaticPolicy(tuple(plan[p])).modes for p in artifact.targets}  # values checked
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, ArtifactError):
            raise
        raise ArtifactError(f"{config_file} is corrupt or incomplete ({type(exc).__name__}: {exc})") from exc
    try:
        artifact.tensors = load_file(weights_file)
    except (SafetensorError, OSError) as exc:
        raise ArtifactError(f"{weights_file} is corrupt ({exc}); re-export the artifact") from exc
    return artifact


def load(model: nn.Module, path: str | Path) -> nn.Module:
    """Bring an artifact back: wraps a plain model, or loads into an already wrapped one."""
    from .surgery import WrapState, check_not_merged, prime_layers, wrap

    check_not_merged(model, "loaded into")
    layers = prime_layers(model)
    if not layers:
        return wrap(model, artifact=path)
    artifact = read_artifact(path)
    artifact.check_against(model, cast(WrapState, model.primeify_state).backbone, layers)
    artifact.load_into(layers)
    artifact.set_default_policy(layers)
    return model


def set_thresholds(path: str | Path, tau_low: float, tau_high: float, record: dict[str, Any]) -> None:
    """Give every layer of the artifact at ``path`` the thresholds (``tau_low``, ``tau_high``) and keep
    ``record`` (how they were chosen) in its summary under ``calibration``; the weights are not touched."""
    artifact = read_artifact(path)  # checked first: a damaged artifact is not rewritten
    config_file = artifact.path / CONFIG_NAME
    meta = json.loads(config_file.read_text())
    check_thresholds(tau_low, tau_high, artifact.config.saliency)
    meta["thresholds"] = {p: {"tau_low": tau_low, "tau_high": tau_high} for p in artifact.targets}
    meta.setdefault("summary", {})["calibration"] = record
    _atomic_write(config_file, lambda f: Path(f).write_text(json.dumps(meta, indent=2) + "\n"))


def set_static_plan(path: str | Path, plan: dict[str, tuple[int, ...]] | None, record: dict[str, Any]) -> None:
    """Write ``plan`` (`primeify.static.derive_plan`) into the artifact at ``path`` as its default policy, keeping
    ``record`` (how it was derived) in its summary under ``static``; None removes a plan. Weights are untouched."""
    artifact = read_artifact(path)  # checked first: a damaged artifact is not rewritten
    if plan is not None and sorted(plan) != sorted(artifact.targets):
        raise ArtifactError(f"the plan names other layers than {artifact.path}'s targets")
    config_file = artifact.path / CONFIG_NAME
    meta = json.loads(config_file.read_text())
    meta["static_plan"] = None if plan is None else {p: [int(m) for m in StaticPolicy(tuple(plan[p])).modes]
                                                      for p in artifact.targets}
    meta.setdefault("summary", {})["static"] = record
    _atomic_write(config_file, lambda f: Path(f).write_text(json.dumps(meta, indent=2) + "\n"))
