"""Recipes shipped with primeify (YAML; see primeify.pipeline.recipe for the schema)."""
