"""Recipes: declarative experiments in YAML, validated before anything runs, and their plan of stages.

Example:
    >>> from vrkit.recipes import load_recipe, build_plan  # doctest: +SKIP
    >>> recipe = load_recipe("recipes/smoke.yaml", ["train.max_steps=5"])  # doctest: +SKIP
    >>> print(build_plan(recipe).format())  # doctest: +SKIP
"""

from vrkit.recipes.loader import apply_override, deep_merge, load_recipe, parse_override, read_recipe
from vrkit.recipes.plan import PLAN_FORMAT, STAGE_KINDS, Plan, Stage, build_plan
from vrkit.recipes.recipe import SOURCE, Checkpoint, DataSpec, EvalDataSpec, Experiment, OutputsSpec, PluginRef, Recipe, TrainSpec
from vrkit.recipes.schema import RECIPE, schema_reference

__all__ = [
    "load_recipe",
    "read_recipe",
    "parse_override",
    "apply_override",
    "deep_merge",
    "build_plan",
    "Plan",
    "Stage",
    "STAGE_KINDS",
    "PLAN_FORMAT",
    "Recipe",
    "PluginRef",
    "DataSpec",
    "EvalDataSpec",
    "Checkpoint",
    "Experiment",
    "TrainSpec",
    "OutputsSpec",
    "SOURCE",
    "RECIPE",
    "schema_reference",
]
