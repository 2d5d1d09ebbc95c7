"""Artifacts: the trained routers and surrogates of a wrapped model, and nothing else.

A folder with ``primeify_config.json`` (format and primeify versions, backbone, target paths, the build
config, each layer's runtime settings (thresholds, probe budget, ``min_tokens``), the static plan if any, a fingerprint
of the base weights, a free-form summary) and ``primeify_model.safetensors`` (the weights primeify trains,
keyed ``<target>.<name>``: routers, surrogates and, when distillation tuned them, the routed path's own
projections ``<target>.tuned.qkv.weight`` ...), in float32. The base model's weights are never written:
an artifact loads onto the very checkpoint it was distilled from. No pickles: JSON and safetensors only.

Format versions: 3 is written (2 with the criterion, the probe's settings and each layer's budget). 2 and 1 are
read: their layers take the build config's probe settings (criterion ``saliency``: they route as they did);
version 1's tuned base projections (``<target>.base.qkv.weight``) become the routed path's own
(``<target>.tuned.qkv.weight``), and its layers take the build config's ``min_tokens``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from ..errors import ArtifactError
from ..files import atomic_write, write_json
from ..layers.attention import PrimeAttention
from ..layers.config import PrimeConfig, check_thresholds
from ..layers.modes import MODE_NAMES
from ..layers.policy import RoutedPolicy, StaticPolicy, make_policy
from ..layers.probe_policy import ProbePolicy
from ..version import __version__
from .state import WrapState, check_not_merged, prime_layers

__all__ = ["save", "read_artifact", "write_thresholds", "write_probe_budget", "write_static_plan", "Artifact",
           "CONFIG_NAME", "WEIGHTS_NAME", "FORMAT_VERSION", "WEIGHTS_DTYPE"]

CONFIG_NAME = "primeify_config.json"
WEIGHTS_NAME = "primeify_model.safetensors"
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
WEIGHTS_DTYPE = "float32"  # of every weight primeify trains and saves, whatever the base model's dtype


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


def save(model: nn.Module, path: str | Path, *, summary: dict[str, Any] | None = None) -> Path:
    """Write the artifact of a wrapped model to the folder ``path`` (created; files replaced atomically).

    It holds everything that decides how the model runs routed: the build config, each layer's thresholds, probe
    budget and ``min_tokens``, its static plan where every layer has one, and the weights primeify trains (float32).
    """
    check_not_merged(model, "saved")  # the artifact's targets are the layers' paths without merging
    layers = prime_layers(model, required=True)
    state = cast(WrapState, model.primeify_state)
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {f"{p}.{name}": t.detach().to("cpu", torch.float32).contiguous()
               for p, layer in layers.items() for name, t in layer.prime_parameters().items()}
    static = all(layer.static_plan is not None for layer in layers.values())
    thresholds = {}
    for p, layer in layers.items():
        # the layer's, or those a routed policy set with its own overrides them with
        tau = layer.policy.routing_thresholds(layer.thresholds) if isinstance(layer.policy, RoutedPolicy) else layer.thresholds
        thresholds[p] = {"tau_low": tau[0], "tau_high": tau[1]}
    meta = {
        "format_version": FORMAT_VERSION,
        "primeify_version": __version__,
        "backbone": state.backbone,
        "targets": list(layers),
        "config": state.config.to_dict(),
        "weights_dtype": WEIGHTS_DTYPE,
        "thresholds": thresholds,
        "probe_budget": {p: _budget(layer) for p, layer in layers.items()},
        "min_tokens": {p: layer.min_tokens for p, layer in layers.items()},
        "base_fingerprint": _fingerprint(layers),
        "static_plan": {p: list(cast(StaticPolicy, layer.static_plan).modes) for p, layer in layers.items()} if static else None,
        "summary": summary or {},
    }
    atomic_write(out / WEIGHTS_NAME, lambda f: save_file(tensors, f, metadata={"format": "pt"}))
    write_json(out / CONFIG_NAME, meta)
    return out


def _budget(layer: PrimeAttention) -> float:
    """The layer's probe budget, or the one its probe policy overrides it with (as thresholds in `save`)."""
    policy = layer.policy
    return policy.budget if isinstance(policy, ProbePolicy) and policy.budget is not None else layer.probe_budget


@dataclass
class Artifact:
    """An artifact read from disk and checked for internal consistency."""

    path: Path
    backbone: str
    targets: list[str]
    config: PrimeConfig
    thresholds: dict[str, dict[str, float]]
    probe_budget: dict[str, float]
    min_tokens: dict[str, int | str]
    fingerprint: str
    tensors: dict[str, torch.Tensor]
    summary: dict[str, Any]
    static_plan: dict[str, tuple[int, ...]] | None = None  # one mode per head per layer (`primeify.model.static`)

    @property
    def mix(self) -> tuple[float, float, float, float]:
        """The shares of heads per mode (`Mode` order: mean, surrogate, exact, strided) it routed its held-out
        samples to (the paper's mix if not recorded): what ``min_tokens: auto`` times the layer at."""
        shares = self.summary.get("held_out", {}).get("mix")
        if not shares:
            return 0.5, 0.42, 0.08, 0.0
        mean, surrogate, exact, strided = (float(shares.get(m, 0.0)) for m in MODE_NAMES)
        return mean, surrogate, exact, strided

    def check_against(self, model: nn.Module, backbone: str, layers: dict[str, PrimeAttention]) -> None:
        """Raise `ArtifactError` unless the artifact fits these (not yet inserted) layers."""
        if backbone != self.backbone:
            raise ArtifactError(f"{self.path} was made for backbone {self.backbone!r}, the model is {backbone!r}")
        if list(layers) != self.targets:
            missing = sorted(set(self.targets) - set(layers))
            extra = sorted(set(layers) - set(self.targets))
            raise ArtifactError(f"{self.path} targets do not match the model: in the artifact only {missing[:5]}, "
                                f"in the model only {extra[:5]}")
        mine = _built(self.config)
        other = next((built for built in map(_built, (layer.config for layer in layers.values())) if built != mine), None)
        if other is not None:
            changed = {k: (mine[k], other[k]) for k in mine if mine[k] != other[k]}
            raise ArtifactError(f"{self.path} was made with other surgery settings than the model's layers were built with "
                                f"(artifact, model): {changed}; unwrap the model and wrap it with the artifact instead")
        expected = {f"{p}.{n}": t.shape for p, layer in layers.items() for n, t in layer.prime_parameters().items()}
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
        """Copy the weights and runtime settings into ``layers`` (checked by `check_against`) and give each the
        artifact's own policy: its static plan where it has one, else routing by its thresholds and build config."""
        with torch.no_grad():
            for p, layer in layers.items():
                for name, param in layer.prime_parameters().items():
                    param.copy_(self.tensors[f"{p}.{name}"])
                layer.set_thresholds(self.thresholds[p]["tau_low"], self.thresholds[p]["tau_high"])  # read_artifact checked them
                layer.set_probe_budget(self.probe_budget[p])
                layer.set_min_tokens(self.min_tokens[p])
                layer.set_static_plan(None if self.static_plan is None else self.static_plan[p])  # check_against: fits
                # its criterion's policy: binary routing stays binary, the probe keeps its rows and modes
                layer.policy = layer.static_plan or make_policy("routed", layer.config)


def _built(config: PrimeConfig) -> dict[str, Any]:
    """What a layer's build config decides about the artifact's weights and routing: all of it but the seed of
    the initialisation and the initial runtime settings, which loading replaces."""
    runtime = ("seed", "tau_low", "tau_high", "probe_budget", "min_tokens")
    return {k: v for k, v in config.to_dict().items() if k not in runtime}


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
        if version not in READABLE_VERSIONS:
            raise ArtifactError(f"{config_file} has format version {version}; this primeify reads versions "
                                f"{', '.join(map(str, READABLE_VERSIONS))} (upgrade primeify to read it)")
        tuned_v1 = list(meta.get("tuned_base") or [])  # version 1 wrote tuned projections over base's names
        config = PrimeConfig.from_any({"saliency": "absolute", **meta["config"],  # the oldest artifacts: absolute
                                       **({"tuned_projections": True} if tuned_v1 else {})})
        targets = list(meta["targets"])
        min_tokens = meta.get("min_tokens") or dict.fromkeys(targets, config.min_tokens)  # version 1: the build value
        budgets = meta.get("probe_budget") or dict.fromkeys(targets, config.probe_budget)  # versions 1, 2: the build value
        artifact = Artifact(folder, meta["backbone"], targets, config, dict(meta["thresholds"]),
                            {p: float(budgets[p]) for p in targets}, {p: min_tokens[p] for p in targets},
                            meta["base_fingerprint"], {}, dict(meta.get("summary") or {}))
        for target in targets:  # checked here: loading sets them on the layers after the weights
            check_thresholds(artifact.thresholds[target]["tau_low"], artifact.thresholds[target]["tau_high"], config.saliency)
            # a count >= 0 or "auto", a budget >= 0; else ValueError
            PrimeConfig(min_tokens=artifact.min_tokens[target], probe_budget=artifact.probe_budget[target])
        if meta.get("static_plan") is not None:
            plan = meta["static_plan"]
            if sorted(plan) != sorted(targets):
                raise ArtifactError(f"{config_file}'s static plan does not name the artifact's targets")
            artifact.static_plan = {p: StaticPolicy(tuple(plan[p])).modes for p in targets}  # values checked
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, ArtifactError):
            raise
        raise ArtifactError(f"{config_file} is corrupt or incomplete ({type(exc).__name__}: {exc})") from exc
    try:
        tensors = load_file(weights_file)
    except (SafetensorError, OSError) as exc:
        raise ArtifactError(f"{weights_file} is corrupt ({exc}); re-export the artifact") from exc
    renamed = {key: key.replace(".base.", ".tuned.", 1) for key in tuned_v1}
    artifact.tensors = {renamed.get(key, key): value for key, value in tensors.items()}
    return artifact


def write_thresholds(path: str | Path, tau_low: float, tau_high: float, record: dict[str, Any]) -> None:
    """Write the thresholds (``tau_low``, ``tau_high``) for every layer into the artifact at ``path``, keeping
    ``record`` (how they were chosen) in its summary under ``calibration``; the weights are not touched (a model
    in memory: `primeify.apply_thresholds`)."""
    artifact = read_artifact(path)  # checked first: a damaged artifact is not rewritten
    check_thresholds(tau_low, tau_high, artifact.config.saliency)
    _update_config(artifact, {"thresholds": {p: {"tau_low": tau_low, "tau_high": tau_high} for p in artifact.targets}},
                   "calibration", record)


def write_probe_budget(path: str | Path, budget: float, record: dict[str, Any]) -> None:
    """Write the probe budget ``budget`` for every layer into the artifact at ``path``, keeping ``record`` (how it
    was chosen) in its summary under ``probe_calibration``; the weights are not touched (a model in memory:
    `primeify.apply_probe_budget`)."""
    artifact = read_artifact(path)  # checked first: a damaged artifact is not rewritten
    PrimeConfig(probe_budget=budget)  # a number >= 0, else ValueError
    _update_config(artifact, {"probe_budget": dict.fromkeys(artifact.targets, float(budget))}, "probe_calibration", record)


def write_static_plan(path: str | Path, plan: dict[str, tuple[int, ...]] | None, record: dict[str, Any]) -> None:
    """Write ``plan`` (`primeify.model.static.derive_plan`) into the artifact at ``path`` as its default policy, keeping
    ``record`` (how it was derived) in its summary under ``static``; None removes a plan. Weights are untouched."""
    artifact = read_artifact(path)  # checked first: a damaged artifact is not rewritten
    if plan is not None and sorted(plan) != sorted(artifact.targets):
        raise ArtifactError(f"the plan names other layers than {artifact.path}'s targets")
    modes = None if plan is None else {p: [int(m) for m in StaticPolicy(tuple(plan[p])).modes] for p in artifact.targets}
    _update_config(artifact, {"static_plan": modes}, "static", record)


def _update_config(artifact: Artifact, fields: dict[str, Any], record_name: str, record: dict[str, Any]) -> None:
    """Replace ``fields`` of the artifact's config file and keep ``record`` in its summary under ``record_name``."""
    config_file = artifact.path / CONFIG_NAME
    meta = json.loads(config_file.read_text())
    meta.update(fields)
    meta.setdefault("summary", {})[record_name] = record
    write_json(config_file, meta)
