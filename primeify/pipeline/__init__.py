"""The conversion pipeline: recipes and run folders here; `primeify.pipeline.convert`, above teachers, is imported on its own."""

from __future__ import annotations

from .recipe import (
    SCHEMA_VERSION,
    Field,
    RecipeError,
    dump_recipe,
    list_recipes,
    load_recipe,
    merge,
    parse_overrides,
    validate_recipe,
    validate_schema,
)
from .runs import MAY_CHANGE_ON_RESUME, REPLACED, RUN_RECORD, RunFolder, changed_keys, flatten, refuse_changes

__all__ = [
    # recipe
    "RecipeError", "Field", "SCHEMA_VERSION", "load_recipe", "validate_recipe", "validate_schema", "list_recipes",
    "parse_overrides", "merge", "dump_recipe",
    # runs
    "RunFolder", "flatten", "changed_keys", "refuse_changes", "MAY_CHANGE_ON_RESUME", "REPLACED", "RUN_RECORD",
]
