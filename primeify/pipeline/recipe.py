"""YAML recipes: a versioned schema, validated before anything runs.

A recipe says which backbone to convert, how to wrap it, on what data, how to distill, and how
to export. `load_recipe` reads one (a shipped name or a path), applies ``key=value`` overrides,
and validates everything at once: each error names its dotted path; unknown keys get the closest
valid key; choices are listed; numbers are coerced (PyYAML reads ``1e-4`` as a string).
"""

from __future__ import annotations

import copy
import difflib
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from ..errors import PrimeifyError
from ..layers.config import BOUNDS, CHOICES, PrimeConfig

__all__ = ["RecipeError", "Field", "SCHEMA_VERSION", "load_recipe", "validate_recipe", "validate_schema", "list_recipes",
           "parse_overrides", "merge", "dump_recipe"]

SCHEMA_VERSION = 1


class RecipeError(PrimeifyError, ValueError):
    """A recipe failed validation; ``errors`` lists every problem as "dotted.path: message"."""

    def __init__(self, errors: list[str], source: str = "recipe") -> None:
        self.errors = errors
        super().__init__(f"{source} is invalid ({len(errors)} problem{'s' * (len(errors) != 1)}):\n  " + "\n  ".join(errors))


@dataclass(frozen=True)
class Field:
    """One recipe value: its type, default, and constraints."""

    kind: type | tuple[type, ...]
    default: Any = None
    choices: tuple[Any, ...] | None = None
    minimum: float | None = None
    maximum: float | None = None
    nullable: bool = False


def _stage(epochs: int, lr: float) -> dict[str, Field]:
    return {
        "epochs": Field(int, epochs, minimum=0),
        "max_steps": Field(int, None, minimum=1, nullable=True),
        "lr": Field(float, lr, minimum=0.0),
        "weight_decay": Field(float, 1e-4, minimum=0.0),
        "warmup_steps": Field(int, 0, minimum=0),
        "grad_accum": Field(int, 1, minimum=1),
        "max_grad_norm": Field(float, 1.0, minimum=0.0, nullable=True),
    }


# The recipe's own defaults where they differ from PrimeConfig's (which `wrap` uses as they are): a recipe
# converts a real model, where exact attention is cheaper than routing below a length that depends on the
# device (`primeify.layers.gate` measures it where the artifact runs), relative thresholds hold across sequence
# lengths, and heads are chosen by the errors measured at probe rows, which the router's saliency does not
# predict on models that compare views (docs/criteria.md).
RECIPE_SURGERY_DEFAULTS = {"min_tokens": "auto", "saliency": "relative", "criterion": "probe"}
_SURGERY_KEYS = ("router_hidden", "surrogate_hidden", "dropout", "targets", "min_tokens", "saliency", "routing", "query",
                 "context", "residual", "surrogate", "key_stride", "criterion", "probe_modes", "probe_rows")


def surgery_schema() -> dict[str, Field]:
    """The recipe's ``surgery`` section: PrimeConfig's fields, with their types, choices and bounds."""
    base = PrimeConfig()
    out: dict[str, Field] = {}
    for name in _SURGERY_KEYS:
        default = RECIPE_SURGERY_DEFAULTS.get(name, getattr(base, name))
        if name == "targets":
            out[name] = Field(list, None, nullable=True)
        elif name == "min_tokens":  # a count, or "auto": measured on the device that runs the artifact
            out[name] = Field((int, str), default, choices=("auto",), minimum=BOUNDS[name][0])
        elif isinstance(default, bool):
            out[name] = Field(bool, default)
        else:
            low, high = BOUNDS.get(name, (None, None))
            out[name] = Field(type(default), default, choices=CHOICES.get(name), minimum=low, maximum=high)
    return out


# The schema: sections of fields (nested dicts are sections).
SCHEMA: dict[str, Any] = {
    "version": Field(int, SCHEMA_VERSION, choices=(SCHEMA_VERSION,)),
    "backbone": Field(str, None),
    "surgery": surgery_schema(),
    "data": {
        "source": Field(str, "synthetic", choices=("synthetic", "folder")),
        "path": Field(str, None, nullable=True),
        "views": Field(int, 4, minimum=1),
        "sampling": Field(str, "stride", choices=("stride", "random")),
        "stride": Field(int, 1, minimum=1),
        "num_scenes": Field(int, 16, minimum=1),
        "height": Field(int, 56, minimum=1),
        "width": Field(int, 56, minimum=1),
        "val_samples": Field(int, 4, minimum=0),
        "batch_size": Field(int, 1, minimum=1),
        # loader processes per training process, reading samples ahead of the step (0: the step's own thread);
        # "auto": none on a CPU, up to 4 on an accelerator. Any value trains the same weights.
        "workers": Field((int, str), "auto", choices=("auto",), minimum=0, maximum=64),
    },
    "distill": {
        "seed": Field(int, PrimeConfig.seed, minimum=0),  # of the routers' initialisation and of the training
        # fp16 would need a loss scaler stepping the optimizer; bf16 needs none (and is what GPUs train in)
        "mixed_precision": Field(str, "auto", choices=("auto", "no", "bf16")),
        "checkpoint_every": Field(int, 50, minimum=1),
        "keep_checkpoints": Field(int, 2, minimum=1),
        "log_every": Field(int, 1, minimum=1),
        "stage1": {**_stage(10, 1e-3), "peak_weight": Field(float, 1.0, minimum=0.0),
                   "cos_weight": Field(float, 1.0, minimum=0.0)},
        "stage2": {
            **_stage(1, 1e-4),
            "temperature": Field(float, PrimeConfig.soft_temperature, minimum=BOUNDS["soft_temperature"][0]),
            # the soft mixture: the paper's surrogate + exact (mean pooling added at export), or all three modes
            "mix": Field(str, "surrogate_exact", choices=("surrogate_exact", "all")),
            "target": Field(str, "outputs", choices=("outputs", "layers", "both")),
            "train_exact_projections": Field(bool, False),
            # the paper fine-tunes surrogate and exact branches only; trained routers would drift towards exact
            # attention (more exact heads always fit the teacher better) and away from calibrated thresholds
            "train_routers": Field(bool, False),
        },
    },
    "export": {
        # the router's thresholds and the probe's budget: fixed below, or calibrated to exact_fraction on held-out
        # samples (both are kept, so either criterion runs the artifact: `set_policy(model, "saliency")`)
        "thresholds": Field(str, "calibrate", choices=("fixed", "calibrate")),
        "tau_low": Field(float, PrimeConfig.tau_low, minimum=0.0),
        "tau_high": Field(float, PrimeConfig.tau_high, minimum=0.0),
        "probe_budget": Field(float, PrimeConfig.probe_budget, minimum=0.0),
        "exact_fraction": Field(float, 0.25, minimum=0.0, maximum=1.0),
        "mean_fraction": Field(float, 0.5, minimum=0.0, maximum=1.0),
        # fidelity floors against the teacher, checked on the held-out samples after stage 2 (primeify calibrate)
        "max_auc_drop": Field(float, None, minimum=0.0, maximum=1.0, nullable=True),
        "max_abs_rel": Field(float, None, minimum=0.0, nullable=True),
    },
}


def _coerce(value: Any, f: Field, path: str, errors: list[str]) -> Any:
    if value is None:
        if not f.nullable and f.default is not None:
            errors.append(f"{path}: must not be null (default {f.default!r})")
        return value
    kinds: tuple[type[Any], ...] = f.kind if isinstance(f.kind, tuple) else (f.kind,)
    if float in kinds and isinstance(value, str):
        try:
            value = float(value)  # PyYAML 1.1 reads 1e-4 (no dot) as a string
        except ValueError:
            pass
    if int in kinds and isinstance(value, float) and value.is_integer():
        value = int(value)
    if float in kinds and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        errors.append(f"{path}: expected {' or '.join(k.__name__ for k in kinds)}, got {type(value).__name__} {value!r}")
        return value
    # A field of words or numbers (data.workers: "auto" or a count): the choices are its words, the bounds its numbers'.
    either = str in kinds and (int in kinds or float in kinds)
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if f.choices is not None and value not in f.choices and not (either and number):
        errors.append(f"{path}: {value!r} is not allowed; allowed: {', '.join(map(repr, f.choices))}"
                      + (" or a number" if either else ""))
    if number and f.minimum is not None and value < f.minimum:
        errors.append(f"{path}: {value!r} is below the minimum {f.minimum}")
    if number and f.maximum is not None and value > f.maximum:
        errors.append(f"{path}: {value!r} is above the maximum {f.maximum}")
    return value


def _validate(raw: Any, schema: dict[str, Any], prefix: str, errors: list[str]) -> dict[str, Any]:
    if not isinstance(raw, dict):
        errors.append(f"{prefix or 'recipe'}: expected a mapping, got {type(raw).__name__}")
        raw = {}
    out: dict[str, Any] = {}
    for key in raw:
        if key not in schema:
            close = difflib.get_close_matches(str(key), list(schema), n=1)
            hint = f"; did you mean '{prefix}{close[0]}'?" if close else ""
            errors.append(f"{prefix}{key}: unknown key{hint} (allowed: {', '.join(schema)})")
    for key, spec in schema.items():
        path = f"{prefix}{key}"
        if isinstance(spec, dict):
            out[key] = _validate(raw.get(key, {}), spec, path + ".", errors)
        else:
            out[key] = _coerce(raw[key], spec, path, errors) if key in raw else copy.deepcopy(spec.default)
    return out


def validate_schema(raw: Any, schema: dict[str, Any], errors: list[str]) -> dict[str, Any]:
    """``raw`` checked against ``schema`` (sections of `Field`), defaults filled in; problems go to ``errors``."""
    return _validate(raw, schema, "", errors)


def validate_recipe(raw: dict[str, Any], source: str = "recipe", backbones: Sequence[str] | None = None) -> dict[str, Any]:
    """The fully resolved recipe (defaults filled in), or `RecipeError` listing every problem."""
    errors: list[str] = []
    recipe = validate_schema(raw, SCHEMA, errors)
    if recipe.get("backbone") is None:
        errors.append("backbone: required" + (f" (one of {', '.join(backbones)})" if backbones else ""))
    elif backbones is not None and recipe["backbone"] not in backbones:
        errors.append(f"backbone: {recipe['backbone']!r} is not known; allowed: {', '.join(backbones)}")
    export = recipe["export"]
    if isinstance(export["tau_low"], float) and isinstance(export["tau_high"], float) and export["tau_low"] >= export["tau_high"]:
        errors.append(f"export.tau_low: must be below export.tau_high ({export['tau_low']} >= {export['tau_high']})")
    fixed = export["thresholds"] == "fixed" and isinstance(export["tau_high"], float)
    if fixed and recipe["surgery"]["saliency"] == "relative" and export["tau_high"] <= 1:
        errors.append(f"export.tau_high: {export['tau_high']} is at most uniform attention in relative units (multiples "
                      "of 1/N, so above 1); calibrate (export.thresholds: calibrate), give relative thresholds, or use "
                      f"surgery.saliency: absolute for the paper's {PrimeConfig.tau_low} / {PrimeConfig.tau_high}")
    if recipe["surgery"]["saliency"] == "absolute" and isinstance(export["tau_high"], float) and export["tau_high"] > 1:
        errors.append(f"export.tau_high: {export['tau_high']} is above 1, the largest absolute saliency (a probability); "
                      "use surgery.saliency: relative for thresholds in multiples of uniform attention")
    if (export["max_auc_drop"] is not None or export["max_abs_rel"] is not None) and export["thresholds"] != "calibrate":
        errors.append("export.max_auc_drop: fidelity floors choose the thresholds; set export.thresholds: calibrate")
    data = recipe["data"]
    if data["source"] == "folder" and not data["path"]:
        errors.append("data.path: required when data.source is 'folder'")
    if errors:
        raise RecipeError(errors, source)
    return recipe


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["distill.stage1.lr=3e-4", "data.views=8"]`` -> a nested dict (values parsed as YAML)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise RecipeError([f"{item}: overrides look like dotted.key=value"], "command line")
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise RecipeError([f"{key}: {part} is set twice"], "command line")
        node[parts[-1]] = yaml.safe_load(value) if value else None
    return out


def merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``extra`` laid over it, section by section."""
    out = dict(base)
    for key, value in extra.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def list_recipes() -> list[str]:
    """Names of the recipes shipped with primeify."""
    return sorted(p.name[:-5] for p in resources.files("primeify.recipes").iterdir() if p.name.endswith(".yaml"))


def _read(name_or_path: str | Path) -> tuple[dict[str, Any], str]:
    path = Path(name_or_path)
    # A path when it looks like one; a bare word is a shipped recipe's name (even if a folder of that name exists).
    if path.suffix in (".yaml", ".yml") or len(path.parts) > 1 or path.is_file():
        if not path.is_file():
            raise RecipeError([f"{path}: no such recipe file"], str(path))
        text, source = path.read_text(), str(path)
    else:
        name = str(name_or_path)
        if name not in list_recipes():
            close = difflib.get_close_matches(name, list_recipes(), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise RecipeError([f"{name}: no shipped recipe of that name{hint}; shipped: {', '.join(list_recipes())}"], name)
        text, source = resources.files("primeify.recipes").joinpath(f"{name}.yaml").read_text(), f"recipe {name!r}"
    try:
        raw = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise RecipeError([f"not valid YAML: {exc}"], source) from exc
    return raw, source


def load_recipe(name_or_path: str | Path, overrides: Sequence[str] = (), *, backbone: str | None = None,
                backbones: Sequence[str] | None = None) -> dict[str, Any]:
    """Read, override (``key=value``; ``backbone`` too), and validate a recipe."""
    raw, source = _read(name_or_path)
    extra = parse_overrides(overrides)
    if backbone is not None:
        said = [(where, v) for where, v in ((source, raw.get("backbone")), ("an override", extra.get("backbone")))
                if v is not None and v != backbone]
        if said:
            raise RecipeError([f"backbone: {where} says {v!r} but --backbone is {backbone!r}; make them agree (or "
                               "drop the recipe's backbone key)" for where, v in said], source)
        extra["backbone"] = backbone
    return validate_recipe(merge(raw, extra), source, backbones)


def dump_recipe(recipe: dict[str, Any], path: str | Path) -> None:
    """Write the fully resolved recipe (as run) next to the results."""
    Path(path).write_text(yaml.safe_dump(recipe, sort_keys=False))
