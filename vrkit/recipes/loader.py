"""Read a recipe: YAML, ``include:``, ``--set`` overrides, validation, typed objects.

Order: the file and its includes are merged (bases first; mappings merge, lists and scalars
replace), then ``--set`` overrides apply, then the schema (:mod:`vrkit.recipes.schema`) checks
and fills defaults, then rigs, grid and plugins are built and cross-checked. Every failure is a
one-line :class:`~vrkit.errors.ConfigError` naming the file that set the value (an included file,
or ``--set``), the key path and what was expected.

Plugins (decision): every plugin a recipe names is imported during validation. A plugin that
fails to import is an error (its :class:`~vrkit.errors.PluginLoadError` message, prefixed with
the recipe file and key): nothing could run without it, and finding out before hours of data
generation is the point of validating. Importing also lets the loader check ``options`` against
the constructor, ``oracle`` against ``renders_any_rig`` and image sizes against ``image_stride``,
and lets the plan decide which synthesizers need a ``fit`` stage.
"""

from __future__ import annotations

import ast
import copy
import functools
import importlib.util
import math
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml

from vrkit._yaml import DuplicateKeyError, load_yaml
from vrkit.cache import file_sha256
from vrkit.data.bev import BEVGrid
from vrkit.errors import ConfigError, PluginError, VrkitError
from vrkit.nn.precision import resolve_precision
from vrkit.recipes.recipe import SOURCE, Checkpoint, DataSpec, EvalDataSpec, Experiment, OutputsSpec, PluginRef, Recipe, TrainSpec
from vrkit.recipes.schema import (OVERRIDE_FILE, RECIPE, ROTATION_DELTAS, TRAIN, Context, closest, format_path, key_path,
                                  origin_of)

__all__ = ["load_recipe", "read_recipe", "parse_override", "apply_override", "deep_merge", "OVERRIDE_FILE"]




def load_recipe(path: str | Path, overrides: Sequence[str] = (), *, registry: Any = None) -> Recipe:
    """Load, merge, override and validate a recipe.

    Args:
        path: the recipe YAML file.
        overrides: ``--set`` strings, ``"a.b=c"`` or ``"experiments[2].fractions=[0.5]"``; values
            are parsed as YAML (scalars and flow collections).
        registry: a :class:`vrkit.registry.Registry`; default: the installed plugins.

    Raises:
        ConfigError: one line naming the file, the key path and what was expected.

    Example:
        >>> recipe = load_recipe("recipes/smoke.yaml", ["train.max_steps=5"])  # doctest: +SKIP
        >>> recipe.train.max_steps  # doctest: +SKIP
        5
    """
    if registry is None:
        from vrkit.registry import default_registry

        registry = default_registry()
    path = Path(path)
    raw, origin = read_recipe(path, overrides)
    ctx = Context(file=str(path), origin=functools.partial(origin_of, origin))
    cfg = RECIPE.check(raw, ctx, ())
    _apply_training_preset(raw, cfg, registry)
    return _build(cfg, path, ctx, registry, origin)


def _apply_training_preset(raw: dict, cfg: dict, registry: Any) -> None:
    """The model's published optimisation (``BEVModel.training_preset``) for every field the recipe leaves unset.

    Fields are dotted paths (``train.lr``, ``grid.min_visibility``); a value the recipe or
    ``--set`` gives wins. An unknown model is left for ``_build`` to report.
    """
    try:
        cls = registry.get("bev_models", cfg["model"]["name"])
    except Exception:
        return
    preset = getattr(cls, "training_preset", None)
    if preset is None:
        return
    for dotted, value in preset(cfg["model"]["options"] or {}).items():
        section, field = dotted.split(".", 1)
        if field not in (raw.get(section) or {}):
            cfg[section][field] = value


def read_recipe(path: str | Path, overrides: Sequence[str] = ()) -> tuple[dict, dict[tuple, str]]:
    """The merged, overridden but unvalidated recipe, and which file set each key path."""
    path = Path(path)
    data, origin = _read_tree(path, ())
    for text in overrides:
        key, value = parse_override(text)
        if key[0] == "include":
            raise ConfigError("includes are resolved before overrides; edit the file instead", file=OVERRIDE_FILE,
                              key="include")
        done = apply_override(data, key, value)
        # The value replaced what the files said below this key: those keys are now the override's.
        for stale in [p for p in origin if len(p) > len(done) and p[:len(done)] == done]:
            del origin[stale]
        origin[done] = OVERRIDE_FILE
    return data, origin


# ----------------------------------------------------------------------------------------------
# Files and includes


def _read_yaml(path: Path, parent: tuple[Path, ...]) -> dict:
    where = str(parent[-1]) if parent else None
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"not a UTF-8 text file (byte {err.start} is {err.object[err.start:err.start + 1]!r}); "
                          "recipes are UTF-8 YAML", file=str(path)) from None
    except OSError as err:
        if parent:
            raise ConfigError(f"cannot read included file {str(path)!r}: {err.strerror}", file=where, key="include") from err
        raise ConfigError(f"cannot read the recipe: {err.strerror}", file=str(path)) from err
    try:
        data = load_yaml(text)
    except DuplicateKeyError as err:
        raise ConfigError(err.reason, file=str(path), key=format_path(err.path)) from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise ConfigError(f"invalid YAML{at}: {problem}", file=str(path)) from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"expected a mapping of recipe sections, got a {type(data).__name__}", file=str(path))
    return data


def _read_tree(path: Path, stack: tuple[Path, ...]) -> tuple[dict, dict[tuple, str]]:
    resolved = path.resolve()
    chain = [p.resolve() for p in stack]
    if resolved in chain:
        cycle = " -> ".join(str(p) for p in (*stack[chain.index(resolved):], path))
        raise ConfigError(f"include cycle: {cycle}", file=str(stack[-1]), key="include")
    data = _read_yaml(path, stack)
    includes = data.pop("include", None)
    if includes is None:
        includes = []
    elif isinstance(includes, str):
        includes = [includes]
    elif not (isinstance(includes, list) and all(isinstance(i, str) for i in includes)):
        raise ConfigError(f"expected a file name or a list of file names, got {includes!r}", file=str(path), key="include")
    _absolute_paths(data, path.parent)
    merged: dict = {}
    origin: dict[tuple, str] = {}
    for inc in includes:
        base, base_origin = _read_tree(path.parent / inc, (*stack, path))
        merged = deep_merge(merged, base)
        origin.update(base_origin)
    _record_origin(data, (), str(path), origin)
    return deep_merge(merged, data), origin


def _looks_like_path(value: Any) -> bool:
    return isinstance(value, str) and (value.endswith((".yaml", ".yml", ".json")) or "/" in value or "\\" in value)


def _absolute_paths(data: dict, base: Path) -> None:
    """Rig files, the model checkpoint and weights files in model options are relative to the recipe
    that names them, also after an include."""
    def against_base(path: str) -> str:
        given = Path(path).expanduser()
        return str(given if given.is_absolute() else (base / given).resolve())

    model = data.get("model")
    if isinstance(model, dict) and isinstance(model.get("checkpoint"), str):
        model["checkpoint"] = against_base(model["checkpoint"])
    options = model.get("options") if isinstance(model, dict) else None
    for key in WEIGHT_OPTIONS:
        if isinstance(options, dict) and isinstance(options.get(key), str):
            options[key] = against_base(options[key])
    rigs = data.get("rigs")
    if not isinstance(rigs, dict):
        return
    def fix(holder: Any, key: Any) -> None:
        value = holder.get(key) if isinstance(holder, dict) else None
        if _looks_like_path(value) and not Path(value).expanduser().is_absolute():
            holder[key] = str((base / Path(value).expanduser()).resolve())
        elif isinstance(value, dict):
            fix(value, "file")  # {file: rig.yaml, perturb: ...}

    fix(rigs, "source")
    for target in rigs.get("targets") if isinstance(rigs.get("targets"), list) else []:
        fix(target, "rig")


def _record_origin(data: Any, path: tuple, file: str, origin: dict) -> None:
    origin[path] = file
    if isinstance(data, dict):  # lists replace wholesale, so they are leaves
        for k, v in data.items():
            _record_origin(v, (*path, k), file, origin)


def deep_merge(base: Any, override: Any) -> Any:
    """``override`` on top of ``base``: mappings merge key by key, everything else replaces.

    Example:
        >>> deep_merge({"a": {"x": 1, "y": 2}, "l": [1, 2]}, {"a": {"y": 3}, "l": [9]})
        {'a': {'x': 1, 'y': 3}, 'l': [9]}
    """
    if isinstance(base, dict) and isinstance(override, dict):
        out = dict(base)
        for k, v in override.items():
            out[k] = deep_merge(base[k], v) if k in base else copy.deepcopy(v)
        return out
    return copy.deepcopy(override)


# ----------------------------------------------------------------------------------------------
# --set overrides


def parse_override(text: str) -> tuple[tuple, Any]:
    """``"experiments[2].fractions=[0.5]"`` -> ``(("experiments", 2, "fractions"), [0.5])``.

    Raises:
        ConfigError: no ``=``, an empty or malformed key, or a value that is not valid YAML.
    """
    if "=" not in text:
        raise ConfigError(f"expected KEY=VALUE, got {text!r}", file=OVERRIDE_FILE, key=text)
    key, value_text = text.split("=", 1)
    key = key.strip()
    path = key_path(key)
    if path is None:
        raise ConfigError(
            f"malformed key {key!r}; expected names separated by dots with optional [index], "
            "e.g. train.lr or experiments[2].fractions",
            file=OVERRIDE_FILE,
            key=key or None,
        )
    try:
        value = load_yaml(value_text) if value_text.strip() else None
    except DuplicateKeyError as err:
        raise ConfigError(f"the value {value_text!r} gives {format_path(err.path)!r} twice", file=OVERRIDE_FILE, key=key) from None
    except yaml.YAMLError as err:
        problem = getattr(err, "problem", None) or "not valid YAML"
        raise ConfigError(f"cannot parse the value {value_text!r}: {problem}", file=OVERRIDE_FILE, key=key) from err
    return path, value


def apply_override(data: dict, path: tuple, value: Any) -> tuple:
    """Set ``data[path] = value`` in place, creating missing mappings.

    List indices must exist, except that the index one past the end of a list appends.

    Returns the path with negative list indices made positive.
    """
    node: Any = data
    done: list = []
    for depth, part in enumerate(path):
        last = depth == len(path) - 1
        here = format_path(path[: depth + 1])
        if isinstance(part, int):
            if not isinstance(node, list):
                raise ConfigError(
                    f"cannot index {format_path(path[:depth]) or 'the recipe'} with [{part}]: it is not a list",
                    file=OVERRIDE_FILE,
                    key=here,
                )
            if last and part == len(node):  # one past the end appends: --set 'experiments[4]={kind: nvs}'
                node.append(None)
            if not -len(node) <= part < len(node):
                raise ConfigError(
                    f"index {part} is out of range: {format_path(path[:depth])} has {len(node)} items "
                    f"(index {len(node)} appends one)",
                    file=OVERRIDE_FILE,
                    key=here,
                )
            part %= len(node)
        elif not isinstance(node, dict):
            raise ConfigError(
                f"cannot set key {part!r}: {format_path(path[:depth])} is a {type(node).__name__}, not a mapping",
                file=OVERRIDE_FILE,
                key=here,
            )
        done.append(part)
        if last:
            node[part] = value
        else:
            if isinstance(part, str) and (part not in node or node[part] is None):
                node[part] = {}
            node = node[part]
    return tuple(done)


# ----------------------------------------------------------------------------------------------
# Typed objects


def _wrap(err: VrkitError, ctx: Context, path: tuple) -> ConfigError:
    """Put the recipe file and key path on an error raised by vrkit.rig, BEVGrid or a plugin check."""
    key = format_path(path)
    if isinstance(err, ConfigError):
        if err.file:
            return ConfigError(err.message, file=err.file, key=err.key)
        sub = err.key or ""
        if sub and not sub.startswith(key):
            sub = f"{key}.{sub}" if not sub.startswith("[") else key + sub
        # The file that set the key at fault, which may not be the one that set its block.
        where = (key_path(sub) if sub else None) or path
        return ConfigError(err.message, file=ctx.file_of(where), key=sub or key)
    return ConfigError(str(err), file=ctx.file_of(path), key=key)


def _build(cfg: dict, path: Path, ctx: Context, registry: Any, origin: dict[tuple, str]) -> Recipe:
    cfg["name"] = cfg["name"] or re.sub(r"[^A-Za-z0-9_.+\-@]", "_", path.stem)
    if cfg["outputs"]["dir"] is None:
        cfg["outputs"]["dir"] = str(Path("runs") / cfg["name"])

    source, targets = _build_rigs(cfg["rigs"], ctx)
    from vrkit.rig.camera import image_size_problem  # vrkit.rig is loaded by _build_rigs already

    for rig, where in [(source, ("rigs", "source"))] + [(t, ("rigs",)) for t in targets]:
        for cam in rig.cameras:
            problem = image_size_problem(cam.width, cam.height)
            if problem:
                raise ctx.error(where, f"camera {cam.name!r} of rig {rig.name!r} is {cam.width}x{cam.height}, {problem}")
    grid = _build_grid(cfg["grid"], ctx)

    data = cfg["data"]
    adapter = _plugin(registry, "datasets", data["adapter"], data["options"], ctx, ("data", "adapter"), ("data", "options"))
    eval_data = None
    if data["test"] is not None:
        t = data["test"]
        eval_data = EvalDataSpec(
            _plugin(registry, "datasets", t["adapter"], t["options"], ctx, ("data", "test", "adapter"), ("data", "test", "options")),
            t["split"], t["train_split"])
    data_spec = DataSpec(adapter, data["train_split"], data["test_split"], eval_data, data["val_split"])
    model = _plugin(registry, "bev_models", cfg["model"]["name"], cfg["model"]["options"], ctx, ("model", "name"),
                    ("model", "options"), runner_args=("grid",))
    synths = {
        key: _plugin(registry, "synthesizers", s["name"], s["options"], ctx, ("synthesizers", key, "name"),
                     ("synthesizers", key, "options"))
        for key, s in cfg["synthesizers"].items()
    }
    train = _train_spec(cfg["train"])
    _check_image_size(train, ctx, ("train", "image_size"))
    _check_stride(model, train, source, targets, ctx, ("train", "image_size"))
    experiments = _build_experiments(cfg, source, targets, synths, data_spec.adapter_for("eval"), ctx)
    for i, exp in enumerate(experiments):
        if exp.train != train:
            _check_image_size(exp.train, ctx, ("experiments", i, "train", "image_size"))
            _check_stride(model, exp.train, source, targets, ctx, ("experiments", i, "train", "image_size"))
    checkpoint = _checkpoint(cfg["model"]["checkpoint"], ctx)
    weight_files = _weight_files(cfg["model"]["options"] or {}, ctx)
    experiments, skipped = _evaluation_only(cfg, experiments, checkpoint, ctx)
    _check_steps(cfg, experiments, checkpoint, ctx)
    _check_trainer(cfg["trainer"], ctx)
    _check_global_batch(cfg["trainer"], train, experiments, ctx)
    trainer, fit_trainer = resolve_precision(cfg["trainer"], model.cls)
    stages = cfg["outputs"].get("stages")
    outputs = OutputsSpec(dir=Path(cfg["outputs"]["dir"]), stages=None if stages is None else Path(stages),
                          **{k: v for k, v in cfg["outputs"].items() if k not in ("dir", "stages")})
    seeds = _seeds(cfg, ctx)
    return Recipe(
        name=cfg["name"],
        seed=seeds[0],
        seeds=seeds,
        data=data_spec,
        source_rig=source,
        targets=tuple(targets),
        grid=grid,
        model=model,
        synthesizers=synths,
        experiments=tuple(experiments),
        train=train,
        trainer=trainer,
        fit_trainer=fit_trainer,
        outputs=outputs,
        checkpoint=checkpoint,
        min_visibility=float(cfg["grid"]["min_visibility"]),
        skipped=skipped,
        weight_files=weight_files,
        path=path,
        config=cfg,
        origins=dict(origin),
    )


def _seeds(cfg: dict, ctx: Context) -> tuple[int, ...]:
    """``seeds`` when given (it overrides ``seed``), else ``(seed,)``; each seed once."""
    seeds = cfg["seeds"] if cfg.get("seeds") is not None else [cfg["seed"]]
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise ctx.error(("seeds",), f"seed {repeated[0]} is listed twice; expected distinct seeds, e.g. [0, 1, 2]")
    return tuple(int(s) for s in seeds)


def _checkpoint(value: str | None, ctx: Context) -> Checkpoint | None:
    """The weights file, opened now: a folder, a text file or a pickle that would run code fails
    here in one line, not in the train stage after the data is prepared."""
    if value is None:
        return None
    where = ("model", "checkpoint")
    path = Path(value).expanduser().resolve()
    sha256 = _sha256(path, ctx, where, "a weights file (model.pt or .ckpt)")
    from vrkit.training.checkpoint import read_state_dict

    try:
        read_state_dict(path, mmap=True)  # mapped, not read: the hash above already read the file once
    except VrkitError as err:
        raise ctx.error(where, str(err)) from None
    return Checkpoint(path, sha256)


def _sha256(path: Path, ctx: Context, where: tuple, expected: str) -> str:
    if path.exists() and not path.is_file() and not path.is_dir():  # a device or a pipe: hashing it never ends
        raise ctx.error(where, f"{str(path)!r} is not a regular file; expected {expected}")
    try:
        return file_sha256(path)
    except IsADirectoryError:
        raise ctx.error(where, f"{str(path)!r} is a folder; expected {expected}") from None
    except OSError as err:
        raise ctx.error(where, f"cannot read {str(path)!r}: {err.strerror}") from None


#: Model options that name a weights file: stage keys hash the file's bytes, not only its name.
WEIGHT_OPTIONS = ("pretrained", "backbone_weights")


def _weight_files(options: Mapping[str, Any], ctx: Context) -> tuple[tuple[str, str], ...]:
    """``(option, SHA-256)`` of the weights files the model options name (an ImageNet trunk, say)."""
    return tuple((key, _sha256(Path(options[key]), ctx, ("model", "options", key), "a weights file"))
                 for key in WEIGHT_OPTIONS if isinstance(options.get(key), str))


def _evaluation_only(cfg: dict, experiments: list, checkpoint: Checkpoint | None, ctx: Context) -> tuple[list, tuple[str, ...]]:
    """With a checkpoint and ``train.max_steps: 0``, the recipe evaluates the checkpoint only.

    Experiments that must train (``extrinsic_aug``, ``nvs``, ``oracle``) and give no steps of their
    own are left out (``Recipe.skipped`` names them; ``vrkit run`` says so), so one recipe both
    evaluates (``--set train.max_steps=0``) and fine-tunes (with steps) a model.
    """
    if checkpoint is None or cfg["train"]["max_steps"] != 0:
        return experiments, ()
    keep, skipped = [], []
    for i, exp in enumerate(experiments):
        (keep if _own_steps(cfg, i) or exp.kind in _EVALUATES_A_CHECKPOINT else skipped).append(exp)
    if not keep:
        raise ctx.error(("train", "max_steps"), "0 steps evaluates model.checkpoint, but every experiment must train; "
                        "add a source experiment or give steps")
    left_out = {e.name for e in skipped}
    for i, exp in enumerate(experiments):
        if exp.kind == "preview" and exp.model_of in left_out:
            raise ctx.error(("experiments", i, "model_of"), f"0 steps evaluates model.checkpoint, so experiment "
                            f"{exp.model_of!r} trains no model to preview; give it steps with its train.max_steps")
    return keep, tuple(e.name for e in skipped)


#: Experiment kinds whose model can be the checkpoint as it is (no training of their own); a preview
#: of a source model previews the checkpoint as it is.
_EVALUATES_A_CHECKPOINT = ("source", "source_star", "preview")


def _own_steps(cfg: dict, i: int) -> bool:
    """Whether experiment ``i`` sets its own ``train.max_steps``."""
    return cfg["experiments"][i]["train"].get("max_steps") is not None


def _check_steps(cfg: dict, experiments: Sequence[Experiment], checkpoint: Checkpoint | None, ctx: Context) -> None:
    """``max_steps: 0`` evaluates a checkpoint as it is: only meaningful with one, and only for models
    that need no training of their own (source, source_star)."""
    position = {e["name"]: i for i, e in enumerate(cfg["experiments"])}
    for exp in experiments:
        if exp.train.max_steps > 0:
            continue
        i = position[exp.name]
        where = ("experiments", i, "train", "max_steps") if _own_steps(cfg, i) else ("train", "max_steps")
        if checkpoint is None:
            raise ctx.error(where, "0 steps trains nothing; set model.checkpoint to evaluate a trained model, or give steps")
        if exp.kind not in _EVALUATES_A_CHECKPOINT:
            raise ctx.error(where, f"experiment {exp.name!r} ({exp.kind}) must train to differ from the checkpoint; "
                            f"give it steps with experiments[{i}].train.max_steps")


def _train_spec(cfg: Mapping[str, Any]) -> TrainSpec:
    image_size = cfg["image_size"]
    return TrainSpec(**{**cfg, "image_size": None if image_size is None else tuple(image_size)})


def _rig_api():
    from vrkit import rig  # imported late: vrkit.rig pulls in torch

    return rig


def _build_rigs(cfg: dict, ctx: Context) -> tuple[Any, list]:
    rig_api = _rig_api()

    def load(spec, path):
        try:
            return rig_api.load_rig(spec, file=ctx.file_of(path), key=format_path(path))
        except VrkitError as err:
            raise _wrap(err, ctx, path) from err

    source = load(cfg["source"], ("rigs", "source"))
    targets: list = []
    made_by: dict[str, str] = {}

    def add(rig, where: tuple) -> None:
        if rig.name == SOURCE:
            raise ctx.error((*where, "name"), f"the target name {SOURCE!r} is reserved for the source rig")
        if rig.name in made_by:
            raise ctx.error(where, f"duplicate target name {rig.name!r} (also made by {made_by[rig.name]}); names must be unique")
        made_by[rig.name] = format_path(where)
        targets.append(rig)

    for i, t in enumerate(cfg["targets"]):
        where = ("rigs", "targets", i)
        base = source if t["rig"] is None else load(t["rig"], (*where, "rig"))
        name, deltas = t["name"], {}
        if t["perturb"]:
            try:
                deltas = rig_api.deltas_to_code(t["perturb"], file=ctx.file_of(where), key=format_path((*where, "perturb")))
            except VrkitError as err:
                raise _wrap(err, ctx, (*where, "perturb")) from err
            name = name or rig_api.format_deltas(deltas)
        elif t["rig"] is None:
            raise ctx.error(where, "expected a 'perturb' mapping, a 'rig', or both; this target equals the source")
        name = name or base.name
        try:
            rig = base.perturb(**deltas, name=name)
        except VrkitError as err:
            raise _wrap(err, ctx, where) from err
        add(rig, where)

    for i, sweep in enumerate(cfg["sweeps"]):
        where = ("rigs", "sweeps", i)
        try:
            points = rig_api.expand_sweep(sweep, file=ctx.file_of(where), key=format_path(where))
            rigs = [source.perturb(**p.deltas, name=p.name) for p in points]
        except VrkitError as err:
            raise _wrap(err, ctx, where) from err
        for rig in rigs:
            add(rig, where)
    return source, targets


#: BEV cells beyond which a grid is refused up front (the paper's 200 x 200 is 40 k).
MAX_GRID_CELLS = 16_000_000


def _build_grid(cfg: dict, ctx: Context) -> BEVGrid:
    try:
        (x0, x1), (y0, y1), res = cfg["x"], cfg["y"], float(cfg["resolution"])
        cells = abs(x1 - x0) / res * abs(y1 - y0) / res if res > 0 else 0
    except (TypeError, ValueError):
        cells = 0
    if cells > MAX_GRID_CELLS:
        raise ctx.error(("grid", "resolution"), f"{cells / 1e6:.0f} M cells per map ({cells * 4 / 2**30:.1f} GiB per "
                        f"float32 label map); vrkit takes at most {MAX_GRID_CELLS / 1e6:.0f} M (grid.resolution is the cell size in metres)")
    try:
        return BEVGrid(x=tuple(cfg["x"]), y=tuple(cfg["y"]), resolution=cfg["resolution"], classes=cfg["classes"])
    except ConfigError as err:
        raise _wrap(err, ctx, ("grid",)) from err


def _plugin(registry, kind: str, name: str, options: dict, ctx: Context, name_path: tuple, options_path: tuple,
            runner_args: tuple[str, ...] = ()) -> PluginRef:
    known = registry.names(kind)
    if name.split(":", 1)[-1] not in known:
        best = closest(name, known)
        hint = f"did you mean {best!r}? " if best else ""
        listed = ", ".join(known) if known else "(none installed)"
        raise ctx.error(name_path, f"unknown {kind} plugin {name!r}; {hint}installed {kind} plugins: {listed}")
    try:
        info = registry.info(kind, name)
        cls = registry.get(kind, name)
    except PluginError as err:
        raise ctx.error(name_path, str(err)) from err
    for arg in runner_args:
        if arg in options:
            raise ctx.error((*options_path, arg), f"{arg!r} is set by vrkit from the recipe's {arg} section, not an option")
    from vrkit.registry import check_options

    try:
        check_options(cls, {**options, **{a: None for a in runner_args}}, plugin=f"{kind} plugin {name!r}",
                      supplied=runner_args)
    except ConfigError as err:
        sub = (*options_path, err.key) if err.key else options_path
        raise ConfigError(err.message, file=ctx.file_of(sub), key=format_path(sub)) from err
    return PluginRef(kind, name, dict(options), info.distribution, info.version, cls)


def _default_name(e: dict) -> str:
    if e["kind"] == "nvs":
        return f"nvs_{e['synthesizer']}" + ("_multi" if e["multi_rig"] else "")
    if e["kind"] == "preview":
        return f"preview_{e['synthesizer']}" + (f"_{e['model_of']}" if e["model_of"] else "")
    return e["kind"]


def _relative(rig, source) -> dict[str, float]:
    return {k: float(rig.deltas.get(k, 0.0)) - float(source.deltas.get(k, 0.0)) for k in ROTATION_DELTAS}


def _build_experiments(cfg: dict, source, targets: list, synths: dict, adapter: PluginRef,
                       ctx: Context) -> list[Experiment]:
    names = [t.name for t in targets]
    # Whether the data has frames of a target rig (rendered, or recorded under its name): what
    # oracles train on and previews measure against.
    serves_targets = bool(getattr(adapter.cls, "renders_any_rig", False) or getattr(adapter.cls, "serves_named_rigs", False))
    out: list[Experiment] = []
    explicit = [e["name"] for e in cfg["experiments"] if e["name"]]
    taken: set[str] = set()
    for i, e in enumerate(cfg["experiments"]):
        where = ("experiments", i)
        kind = e["kind"]
        if kind in ("nvs", "preview"):
            if e["synthesizer"] is None:
                if len(synths) != 1:
                    raise ctx.error((*where, "synthesizer"), "missing required key; expected one of the keys of "
                                    f"synthesizers: {', '.join(synths) or '(none defined)'}")
                e["synthesizer"] = next(iter(synths))
            elif e["synthesizer"] not in synths:
                best = closest(e["synthesizer"], list(synths))
                hint = f"did you mean {best!r}? " if best else ""
                raise ctx.error((*where, "synthesizer"), f"unknown synthesizer {e['synthesizer']!r}; {hint}expected a key "
                                f"of synthesizers: {', '.join(synths) or '(none defined)'}")
        if e["targets"] == "all":
            chosen = tuple(names)
        else:
            for j, t in enumerate(e["targets"]):
                if t not in names:
                    best = closest(t, names)
                    hint = f"did you mean {best!r}? " if best else ""
                    raise ctx.error((*where, "targets", j), f"unknown target rig {t!r}; {hint}targets: {', '.join(names) or '(none)'}")
            chosen = tuple(dict.fromkeys(e["targets"]))
        if kind in ("source_star", "nvs", "oracle", "preview") and not chosen:
            raise ctx.error((*where, "kind"), f"a {kind} experiment needs at least one target rig; add rigs.targets or rigs.sweeps")
        if kind in ("nvs", "source_star", "preview"):  # each maps camera k of the source rig to camera k of the target
            for t in chosen:
                rig = targets[names.index(t)]
                if rig.camera_names != source.camera_names:
                    raise ctx.error((*where, "targets"), f"{kind} needs target rigs with the source's cameras "
                                    f"{list(source.camera_names)}; {t!r} has {list(rig.camera_names)}")
        if kind == "oracle" and adapter.cls is not None and not serves_targets:
            raise ctx.error((*where, "kind"), f"oracle needs training frames of each target rig, and the data adapter "
                            f"{adapter.name!r} serves only its recorded rig (neither renders_any_rig nor serves_named_rigs)")
        bounds = None
        if kind == "extrinsic_aug":
            rel = [_relative(targets[names.index(n)], source) for n in chosen]
            bounds = _bounds(e.get("bounds"), rel, ctx, (*where, "bounds"))
            e["bounds"] = {k: [math.degrees(lo), math.degrees(hi)] for k, (lo, hi) in bounds.items()}
        if kind == "nvs":
            if len(set(e["fractions"])) != len(e["fractions"]):
                raise ctx.error((*where, "fractions"), f"duplicate fractions in {e['fractions']}")
        measure = False
        if kind == "preview":
            if e["measure"] is None:
                e["measure"] = serves_targets
            elif e["measure"] and not serves_targets:
                raise ctx.error((*where, "measure"), f"measuring needs each target rig's own test frames, and the data "
                                f"adapter {adapter.name!r} serves only its recorded rig; set measure: false")
            measure = bool(e["measure"])
        own = {k: TRAIN.fields[k].spec.check(v, ctx, (*where, "train", k)) if v is not None else None
               for k, v in e["train"].items()}
        e["train"] = own
        train = _train_spec({**cfg["train"], **own})
        name = e["name"]
        if name is None:
            base = _default_name(e)
            name, n = base, 2
            while name in taken or name in explicit:
                name, n = f"{base}-{n}", n + 1
            e["name"] = name
        elif name in taken:
            raise ctx.error((*where, "name"), f"duplicate experiment name {name!r}; names must be unique")
        taken.add(name)
        out.append(Experiment(
            kind=kind, name=name, targets=chosen, synthesizer=e.get("synthesizer"),
            fractions=tuple(e.get("fractions") or ()), multi_rig=bool(e.get("multi_rig", False)), bounds=bounds,
            train=train, model_of=e.get("model_of"), measure=measure, holes=e.get("holes") or "nearest",
        ))
    return _resolve_model_of(cfg, out, ctx)


def _resolve_model_of(cfg: dict, experiments: list[Experiment], ctx: Context) -> list[Experiment]:
    """Check each preview's ``model_of`` (and default it to the recipe's source experiment).

    A preview predicts what a model trained on source-rig data scores on a target, so the model
    must be one of those (source, extrinsic_aug, nvs); an nvs experiment's model must exist for
    every previewed target and be one model per target (one fraction).
    """
    import dataclasses

    from vrkit.recipes.schema import PREVIEWABLE_KINDS

    by_name = {e.name: e for e in experiments}
    sources = [e.name for e in experiments if e.kind == "source"]
    out = []
    for i, exp in enumerate(experiments):
        if exp.kind != "preview":
            out.append(exp)
            continue
        where = ("experiments", i, "model_of")
        name = exp.model_of or (sources[0] if sources else None)
        if name is not None:
            model = by_name.get(name)
            if model is None:
                best = closest(name, list(by_name))
                hint = f"did you mean {best!r}? " if best else ""
                raise ctx.error(where, f"unknown experiment {name!r}; {hint}expected the name of a "
                                f"{', '.join(PREVIEWABLE_KINDS)} experiment of this recipe")
            if model.kind not in PREVIEWABLE_KINDS:
                raise ctx.error(where, f"experiment {name!r} is a {model.kind} experiment; a preview predicts the IoU of a "
                                f"model trained on source-rig data: expected a {', '.join(PREVIEWABLE_KINDS)} experiment")
            if model.kind == "nvs" and len(model.fractions) != 1:
                raise ctx.error(where, f"nvs experiment {name!r} trains at {len(model.fractions)} fractions "
                                f"{list(model.fractions)}; expected one model to preview: give it one fraction")
            missing = [t for t in exp.targets if t not in model.targets]
            if model.kind == "nvs" and missing:
                raise ctx.error(where, f"nvs experiment {name!r} has no model for target(s) {', '.join(missing)}; "
                                f"preview only its targets {', '.join(model.targets)}")
            cfg["experiments"][i]["model_of"] = name
        out.append(dataclasses.replace(exp, model_of=name))
    return out


def _bounds(given: dict | None, deltas: list[dict], ctx: Context, path: tuple) -> dict[str, tuple[float, float]]:
    """Radian bounds: as given (degrees), or the span of the targets' rotations, always including 0."""
    if given is not None:
        out = {}
        for axis, (lo, hi) in given.items():
            if lo > hi:
                raise ctx.error((*path, axis), f"expected [min, max] with min <= max, got {[lo, hi]}")
            out[axis] = (math.radians(lo), math.radians(hi))
        return {axis: out.get(axis, (0.0, 0.0)) for axis in ROTATION_DELTAS}
    out = {}
    for axis in ROTATION_DELTAS:
        values = [d[axis] for d in deltas] + [0.0]
        out[axis] = (min(values), max(values))
    return out


@functools.lru_cache(maxsize=None)
def trainer_parameters() -> tuple[str, ...] | None:
    """Keyword names of ``lightning.Trainer.__init__``, read from its source without importing lightning.

    Importing lightning costs seconds; validation should not. ``None`` when it cannot be read.
    """
    try:
        spec = importlib.util.find_spec("lightning")
        if spec is None or spec.origin is None:
            return None
        source = Path(spec.origin).parent / "pytorch" / "trainer" / "trainer.py"
        tree = ast.parse(source.read_text())
    except (OSError, SyntaxError, ValueError, ImportError):
        return None
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name == "Trainer":
            for item in node.body:
                if isinstance(item, ast.FunctionDef) and item.name == "__init__":
                    args = item.args
                    if args.kwarg is not None:
                        return None
                    return tuple(a.arg for a in (*args.args, *args.kwonlyargs) if a.arg != "self")
    return None


#: Trainer arguments the recipe sets elsewhere.
_OWNED_BY_TRAIN = {"max_steps": "train.max_steps", "gradient_clip_val": "train.gradient_clip_val"}


_ACCELERATORS = ("auto", "cpu", "gpu", "cuda", "mps", "tpu", "xla", "hpu")
_PRECISIONS = ("auto", "64-true", "32-true", "16-true", "16-mixed", "bf16-true", "bf16-mixed", "transformer-engine",
               "transformer-engine-float16", "64", "32", "16", "bf16")


def _check_trainer_values(trainer: dict, ctx: Context) -> None:
    """What Lightning would refuse only after the data stages have run: refused at plan time."""
    acc = trainer.get("accelerator")
    if acc is not None and not (isinstance(acc, str) and acc.lower() in _ACCELERATORS):
        raise ctx.error(("trainer", "accelerator"), f"expected one of {', '.join(_ACCELERATORS)}, got {acc!r}")
    if trainer.get("sync_batchnorm") and isinstance(acc, str) and acc.lower() == "cpu":
        # torch's SyncBatchNorm refuses CPU modules, after the data stages have run
        raise ctx.error(("trainer", "sync_batchnorm"), "torch's SyncBatchNorm runs on GPUs only; drop it or use "
                        "trainer.accelerator: gpu")
    prec = trainer.get("precision")
    if prec is not None and str(prec) not in _PRECISIONS:
        raise ctx.error(("trainer", "precision"), f"expected auto or one of {', '.join(_PRECISIONS[1:7])} (Lightning's names), got {prec!r}")
    dev = trainer.get("devices")
    if dev is None or dev == "auto":
        return
    ok = (isinstance(dev, int) and not isinstance(dev, bool) and (dev >= 1 or dev == -1)) or (
        isinstance(dev, list) and dev and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in dev)) or (
        isinstance(dev, str) and all(part.strip().isdigit() for part in dev.split(",") if part.strip()) and dev.strip(", "))
    if not ok:
        raise ctx.error(("trainer", "devices"), f"expected 'auto', a count >= 1 (or -1 for all), or device indices like [0, 1], got {dev!r}")


def _check_trainer(trainer: dict, ctx: Context) -> None:
    _check_trainer_values(trainer, ctx)
    for key in trainer:
        if key in _OWNED_BY_TRAIN:
            raise ctx.error(("trainer", key), f"set {_OWNED_BY_TRAIN[key]} instead; the trainer block must not repeat it")
    known = trainer_parameters()
    if known is None:
        return
    for key in trainer:
        if key not in known:
            best = closest(key, known)
            hint = f"; did you mean {best!r}?" if best else ""
            raise ctx.error(("trainer", key), f"lightning.Trainer has no argument {key!r}{hint}")


def _check_global_batch(trainer: dict, train: TrainSpec, experiments, ctx: Context) -> None:
    """``train.batch_size`` is the global batch: refused now when the DDP processes cannot share it evenly."""
    from vrkit.training.distributed import per_rank_batch

    specs = [(("train", "batch_size"), train)] + [(("experiments", i, "train", "batch_size"), exp.train)
                                                   for i, exp in enumerate(experiments) if exp.train is not None]
    for path, spec in specs:
        if spec.max_steps == 0:
            continue
        try:
            per_rank_batch(spec.batch_size, trainer)
        except ConfigError as err:
            raise ctx.error(path, err.message) from None


def _check_image_size(train: TrainSpec, ctx: Context, size_path: tuple) -> None:
    """Hold ``train.image_size`` to the cap the rigs' sizes obey: else every prepare stage renders
    before the train stage's first resize fails to allocate."""
    from vrkit.rig.camera import image_size_problem

    if train.image_size is not None:
        w, h = train.image_size
        problem = image_size_problem(w, h)
        if problem:
            raise ctx.error(size_path, f"{w}x{h} is {problem}")


def _check_stride(model: PluginRef, train: TrainSpec, source, targets, ctx: Context, size_path: tuple) -> None:
    required = getattr(model.cls, "required_stride", None)
    stride = int((required(model.options) if required is not None else getattr(model.cls, "image_stride", 1)) or 1)
    if stride <= 1:
        return
    if train.image_size is not None:
        w, h = train.image_size
        if w % stride or h % stride:
            raise ctx.error(size_path, f"model {model.name!r} needs width and height divisible by "
                            f"{stride}, got {w}x{h}")
        return
    for rig, path in [(source, ("rigs", "source"))] + [(t, ("rigs",)) for t in targets]:
        for cam in rig.cameras:
            if cam.width % stride or cam.height % stride:
                raise ctx.error(path, f"camera {cam.name!r} of rig {rig.name!r} is {cam.width}x{cam.height}; model "
                                f"{model.name!r} needs sizes divisible by {stride} (resize the rig or set train.image_size)")
