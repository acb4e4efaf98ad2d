"""What each stage kind does. Every function writes into ``ctx.out`` (a temporary folder) and
returns a small JSON-able summary that goes into the stage's ``done.json``.

- prepare: adapter frames of one split and rig, labelled by the adapter's label definition ->
  ``frames.pt`` (see :mod:`vrkit.prepared`).
- fit: a synthesizer with ``requires_fit`` trained on the source training frames -> ``synthesizer.pt``.
- transform: a fraction of the source training frames re-rendered to the target rig(s) ->
  ``frames.pt`` of the transformed frames only (``source_index`` says which source frames they
  replace) and ``examples.pt`` (synthesized next to rendered target views, renderable data only).
- train: BEVTask + lightning.Trainer(**recipe.trainer, max_steps=train.max_steps) -> ``model.pt``
  (``{"state_dict", "vrkit_model"}``, loadable with ``torch.load(weights_only=True)``).
- evaluate: dataset-level BinaryJaccardIndex (logits > 0) per class on one rig's test frames ->
  ``metrics.json`` and ``examples.pt`` (the first frames' predicted probabilities).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset

from vrkit.data.holes import fill_holes
from vrkit.errors import ConfigError, DataError, PluginFailure, UnsupportedRigError
from vrkit.recipes import SOURCE, PluginRef, Recipe, Stage
from vrkit.prepared import (
    PreparedFrames,
    PreparedSamples,
    load_prepared,
    pack_frames,
    prepared_labels,
    rig_calibration,
    save_prepared,
)
from vrkit.runner.parallel import NO_BAR_ENV
from vrkit.training.distributed import per_rank_batch

__all__ = ["StageContext", "RUNNERS", "train_spec", "MODEL_FILE", "METRICS_FILE", "EXAMPLES_FILE", "load_model"]

MODEL_FILE = "model.pt"
METRICS_FILE = "metrics.json"
EXAMPLES_FILE = "examples.pt"
SYNTH_FILE = "synthesizer.pt"
#: Frames whose pictures a transform stage keeps (synthesized beside rendered).
TRANSFORM_EXAMPLES = 2


@dataclass
class StageContext:
    """What a stage function gets: the recipe, the stage, its dependencies' folders, its output folder."""

    recipe: Recipe
    stage: Stage
    deps: dict[str, Path]
    out: Path
    progress: Callable[[int, int], None] = lambda done, total: None
    cache: dict[str, Any] = field(default_factory=dict)
    #: Data adapters by domain, shared by the stages of one run: building one may index a whole
    #: data set (nuScenes tables, a benchmark tree), which no stage should repeat.
    adapters: dict[str, Any] = field(default_factory=dict)

    @property
    def seed(self) -> int:
        """This stage's seed (one of ``recipe.seeds``; stages that draw nothing take the first)."""
        return int(self.stage.inputs.get("seed", self.recipe.seed))

    def dep(self, kind: str, index: int = 0) -> Path:
        """The folder of the ``index``-th dependency of ``kind``."""
        found = [p for d, p in self.deps.items() if d.split("/", 1)[0] == kind]
        if len(found) <= index:
            raise ConfigError(f"stage {self.stage.id!r} has no {kind} dependency #{index}")
        return found[index]

    def adapter(self, domain: str = "train"):
        """The data adapter of ``domain`` (``"train"`` or ``"eval"``), built once per run."""
        key = domain if self.recipe.data.cross_domain else "train"
        if key not in self.adapters:
            self.adapters[key] = build_adapter(self.recipe, key)
        return self.adapters[key]

    def prepared(self, folder: Path) -> dict[str, Any]:
        key = str(folder)
        if key not in self.cache:
            self.cache[key] = load_prepared(folder)
        return self.cache[key]


def adapter_options_key(recipe: Recipe, domain: str = "train") -> str:
    """The recipe key of the options the adapter of ``domain`` is built with."""
    return "data.test.options" if domain == "eval" and recipe.data.cross_domain else "data.options"


def build_adapter(recipe: Recipe, domain: str = "train"):
    """The data adapter of ``domain``, built from the recipe; a ConfigError names the recipe key."""
    try:
        return recipe.data.adapter_for(domain).create()
    except ConfigError as err:  # name the recipe key, not just the constructor argument
        if err.key and not err.file:
            key = f"{adapter_options_key(recipe, domain)}.{err.key}"
            raise ConfigError(err.message, file=recipe.file_of(key), key=key) from None
        raise


def _data_key(recipe: Recipe, domain: str) -> str:
    return "data.test.adapter" if domain == "eval" and recipe.data.cross_domain else "data.adapter"


def served_rig(adapter, recipe: Recipe, label: str):
    """The rig ``adapter`` serves for the recipe's rig ``label``, with the data's exact calibration.

    A renderable adapter renders the recipe's rig itself. A recorded one resolves it with
    ``check_rig`` (a named viewpoint of the paper's benchmark, say); for the source label it may
    instead serve its own recorded rig, the one its data was taken with, when the cameras match:
    the recipe's source rig is then the nominal rig the targets are described from.

    Raises:
        UnsupportedRigError: the adapter has no data of that rig.
    """
    rig = recipe.rig(label)
    try:
        return adapter.check_rig(rig)
    except UnsupportedRigError:
        if label != SOURCE:
            raise
        recorded = adapter.source_rig()
        if recorded.camera_names != rig.camera_names:
            raise UnsupportedRigError(f"rigs.source has cameras {list(rig.camera_names)}, the data has "
                                      f"{list(recorded.camera_names)}") from None
        return recorded


# -- prepare -----------------------------------------------------------------------------------


def prepare_frames(ctx: StageContext):
    """The frames a prepare stage packs: its split of its domain's data, seen by its rig."""
    r, info = ctx.recipe, ctx.stage.info
    domain = info.get("domain", "train")
    adapter = ctx.adapter(domain)
    split, label = info["split"], info["rig"]
    check_prepare_split(r, ctx.stage, adapter)
    try:
        return adapter.frames(split, served_rig(adapter, r, label))
    except UnsupportedRigError as err:
        raise UnsupportedRigError(f"cannot prepare rig {label!r} ({ctx.stage.id}): {err}") from None


def check_prepare_split(recipe: Recipe, stage: Stage, adapter: Any) -> None:
    """Refuse a prepare stage whose split its domain's data set does not have."""
    domain, split = stage.info.get("domain", "train"), stage.info["split"]
    if split not in adapter.splits():
        raise DataError(f"{_data_key(recipe, domain)} {recipe.data.adapter_for(domain).name!r} has no split {split!r}; "
                        f"it offers {list(adapter.splits())}")


def run_prepare(ctx: StageContext) -> dict[str, Any]:
    r, info = ctx.recipe, ctx.stage.info
    domain = info.get("domain", "train")
    frames = prepare_frames(ctx)
    total = len(frames)
    if total == 0:
        raise DataError(f"split {info['split']!r} of {_data_key(r, domain)} {r.data.adapter_for(domain).name!r} has no frames")
    data = pack_frames((frames[i] for i in range(total)), r.grid, labels=ctx.stage.inputs["labels"],
                       progress=lambda k: ctx.progress(k, total))
    save_prepared(data, ctx.out)
    return {"frames": total, "image_size": list(data["images"].shape[-1:-3:-1]), "positive_cells": float(data["bev"].float().mean())}


def render_ahead_of(recipe: Recipe, stages, adapters: dict[str, Any], workers: int = 1,
                    progress: Callable[[int, int], None] | None = None) -> "RenderedAhead":
    """Render, scene by scene and in ``workers`` processes, the frames the prepare ``stages`` will read.

    The prepare stages then read them from the render cache (:func:`vrkit.render.frames.render_ahead`).
    Whatever goes wrong here (a split the data lacks, a rig it cannot render, a scene that does
    not load) is left to the prepare stage that meets it, which reports it as its own failure,
    with its stage id and log. Returns what :func:`~vrkit.render.frames.render_ahead` did (frames,
    scenes, processes), all zero when the pass itself failed.
    """
    from vrkit.render.frames import RenderedAhead, RenderedFrames, render_ahead

    sets = []
    for stage in stages:
        if stage.kind != "prepare":
            continue
        try:
            frames = prepare_frames(StageContext(recipe, stage, {}, Path(), adapters=adapters))
        except Exception:  # noqa: BLE001 - see above
            continue
        if isinstance(frames, RenderedFrames):
            sets.append(frames)
    try:
        return render_ahead(sets, workers, progress)
    except Exception:  # noqa: BLE001 - see above
        return RenderedAhead(0, 0, 0)


# -- fit ---------------------------------------------------------------------------------------


def source_train_frames(ctx: StageContext):
    """The source training frames as the adapter serves them, with everything a synthesizer may
    need that prepared data leaves out (temporal neighbours, lidar, depth, semantics)."""
    adapter = ctx.adapter("train")
    return adapter.frames(ctx.recipe.data.train_split, served_rig(adapter, ctx.recipe, SOURCE))


def run_fit(ctx: StageContext) -> dict[str, Any]:
    name = ctx.stage.info["synthesizer"]
    ref = ctx.recipe.synthesizers[name]
    frames = source_train_frames(ctx)
    if len(frames) == 0:
        raise DataError(f"synthesizer {name!r} needs fitting but the source training split has no frames")
    import lightning as L

    from vrkit.training.quiet import quiet_lightning

    # Initialisation and batch order follow the stage's seed, whatever ran before in this process.
    L.seed_everything(ctx.seed, workers=True, verbose=False)
    synth = ref.create()
    # As for BEV training: no progress bar into a log file unless the recipe asks for one.
    trainer = {"enable_progress_bar": _interactive(), **ctx.recipe.fit_trainer}
    with quiet_lightning():
        synth.fit(frames, trainer=trainer)
    torch.save(synth.state_dict(), ctx.out / SYNTH_FILE)
    return {"frames": len(frames)}


def _synthesizer(ctx: StageContext, name: str):
    synth = ctx.recipe.synthesizers[name].create()
    fitted = [p for d, p in ctx.deps.items() if d.startswith("fit/")]
    if fitted:
        synth.load_state_dict(torch.load(fitted[0] / SYNTH_FILE, weights_only=True, map_location="cpu"))
    elif getattr(synth, "requires_fit", False):
        raise DataError(f"synthesizer {name!r} needs fitting but no fit stage output was found")
    return synth


# -- transform ---------------------------------------------------------------------------------


def transform_choice(n: int, fraction: float, n_targets: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Which of ``n`` source frames are transformed and to which target (index into the targets).

    ``round(fraction * n)`` frames (at least one), chosen by a seeded permutation; with several
    targets each chosen frame goes to a target drawn uniformly (the multi-rig experiment).
    """
    rng = np.random.default_rng([seed, 7919])
    count = min(n, max(1, int(round(fraction * n))))
    chosen = np.sort(rng.permutation(n)[:count])
    targets = rng.integers(0, n_targets, size=count) if n_targets > 1 else np.zeros(count, dtype=np.int64)
    return chosen, targets


def run_transform(ctx: StageContext) -> dict[str, Any]:
    r, info = ctx.recipe, ctx.stage.info
    name = info["synthesizer"]
    synth = _synthesizer(ctx, name)
    data = ctx.prepared(ctx.dep("prepare"))
    source = source_train_frames(ctx)
    if len(source) != len(data["images"]):
        raise DataError(f"{ctx.stage.id}: the adapter now serves {len(source)} source training frames, the prepared "
                        f"set has {len(data['images'])}; its data changed under the same options")
    labels = list(info["targets"])
    rigs = [_target_rig(ctx, t) for t in labels]
    chosen, which = transform_choice(len(source), float(info["fraction"]), len(rigs), ctx.seed)
    torch.manual_seed(ctx.seed)  # for synthesizers that sample
    total = len(chosen)

    def frames():
        for k, (i, t) in enumerate(zip(chosen, which)):
            out = synth.synthesize(source[int(i)], rigs[int(t)])
            check_synthesized(out, rigs[int(t)], ctx.recipe.synthesizers[info["synthesizer"]], int(i))
            yield out
            ctx.progress(k + 1, total)

    # Synthesized frames keep the source boxes, so the source data's definition labels them.
    out = pack_frames(frames(), r.grid, labels=prepared_labels(data), source_index=chosen.tolist())
    out["target_index"] = torch.as_tensor(which, dtype=torch.long)
    out["target_labels"] = labels
    save_prepared(out, ctx.out)
    _transform_examples(ctx, source, chosen, which, rigs, labels, out)
    return {"frames": total, "of": len(source), "targets": labels}


def check_synthesized(out: Any, target: Any, plugin: PluginRef, index: int) -> None:
    """Raise :class:`~vrkit.errors.PluginFailure` unless the synthesizer's frame (from source frame
    ``index``) is of ``target``'s rig and size, with images in [0, 1] and a bool valid mask:
    what its interface promises, and what training would otherwise silently take. ``plugin`` is
    the recipe's reference to the synthesizer, which names it as registered."""
    from vrkit._checks import frame_problem

    problem = frame_problem(out, target)
    if problem is not None:
        raise PluginFailure(f"{plugin.label} returned {problem.found} for source frame {index}; expected {problem.expected}")


def _target_rig(ctx: StageContext, label: str):
    """The rig frames are synthesized into: the evaluation data's exact calibration of the target
    where it serves one (recorded viewpoints), else the recipe's rig."""
    try:
        return served_rig(ctx.adapter("eval"), ctx.recipe, label)
    except UnsupportedRigError:
        return ctx.recipe.rig(label)


def _transform_examples(ctx, source, chosen, which, rigs, labels, out) -> None:
    """Source view, synthesized view and (renderable data) the rendered target view of a few frames."""
    r = ctx.recipe
    adapter = ctx.adapter("train")
    rendered = None
    ex: dict[str, Any] = {"source": [], "synthesized": [], "valid": [], "rendered": [], "target": []}
    for k in example_indices(len(chosen), TRANSFORM_EXAMPLES):
        i, t = int(chosen[k]), int(which[k])
        ex["source"].append(data_u8(source[i].images))
        ex["synthesized"].append(out["images"][k])
        ex["valid"].append(out["valid"][k] if out["valid"] is not None else torch.ones_like(out["images"][k][:, :1], dtype=torch.bool))
        ex["target"].append(labels[t])
        image = None
        if adapter.renders_any_rig:
            try:
                rendered = adapter.frames(r.data.train_split, rigs[t])
                image = data_u8(rendered[i].images)
            except Exception:  # pictures are a bonus: a renderer hiccup must not fail the stage
                image = None
        ex["rendered"].append(image if image is not None else torch.zeros_like(out["images"][k]))
    ex = {k: (torch.stack(v) if v and isinstance(v[0], torch.Tensor) else v) for k, v in ex.items()}
    torch.save(ex, ctx.out / EXAMPLES_FILE)


def data_u8(images: torch.Tensor) -> torch.Tensor:
    return (images.detach().float().clamp(0, 1) * 255).round().to(torch.uint8).cpu()


# -- train -------------------------------------------------------------------------------------


def train_spec(recipe: Recipe, stage: Stage):
    """The ``train`` settings of ``stage``'s experiment: its own block, else the recipe's."""
    name = stage.info.get("experiment")
    exp = recipe.experiment(name) if name else None
    return exp.train if exp is not None and exp.train is not None else recipe.train


def _train_spec(ctx: StageContext):
    name = ctx.stage.info.get("experiment")
    return train_spec(ctx.recipe, ctx.stage), ctx.recipe.experiment(name) if name else None


def _native_size(data: dict[str, Any]) -> tuple[int, int]:
    return int(data["images"].shape[-1]), int(data["images"].shape[-2])


def _datasets(ctx: StageContext, spec, sets: list[tuple[dict, list[int] | None]], extrinsic_bounds) -> Dataset:
    """Training samples from ``(prepared data, indices)`` pairs: straight from the tensors when
    nothing is augmented or resized, else through :class:`~vrkit.training.BEVFrameDataset`."""
    from vrkit.training import BEVFrameDataset, ExtrinsicAugmentation, ImageAugmentation

    size = tuple(spec.image_size) if spec.image_size else None
    grid = ctx.recipe.grid
    # Stored labels mirror exactly when the grid is symmetric about the ego's x axis.
    symmetric = abs(grid.y[0] + grid.y[1]) < 1e-9
    parts: list[Dataset] = []
    for data, idx in sets:
        if idx is not None and len(idx) == 0:
            continue
        plain = (not spec.augment and extrinsic_bounds is None and (size is None or size == _native_size(data))
                 and (symmetric or not spec.flip))
        if plain:
            parts.append(PreparedSamples(data, idx, flip=0.5 if spec.flip else 0.0))
        else:
            if spec.augment:
                aug = ImageAugmentation()
            elif spec.flip:
                aug = ImageAugmentation(resize=(1.0, 1.0), rotate_deg=0.0, flip=0.5)
            else:
                aug = None
            ext = None
            if extrinsic_bounds is not None:
                deg = {k: [math.degrees(v) for v in extrinsic_bounds.get(k, (0.0, 0.0))] for k in ("yaw", "pitch", "roll")}
                ext = ExtrinsicAugmentation(yaw_deg=tuple(deg["yaw"]), pitch_deg=tuple(deg["pitch"]), roll_deg=tuple(deg["roll"]))
            parts.append(BEVFrameDataset(PreparedFrames(data, idx), ctx.recipe.grid, size, aug, ext, seed=ctx.seed,
                                         labels=prepared_labels(data)))
    if not parts:
        raise DataError(f"stage {ctx.stage.id}: no training frames")
    return parts[0] if len(parts) == 1 else ConcatDataset(parts)


def build_model(recipe: Recipe):
    return recipe.model.create(grid=recipe.grid)


def initial_model(recipe: Recipe):
    """The model a train stage starts from: built from the recipe, with ``model.checkpoint`` loaded."""
    model = build_model(recipe)
    if recipe.checkpoint is not None:
        from vrkit.training import load_weights

        load_weights(model, recipe.checkpoint.path, expected=recipe.model.name)
    return model


@dataclass
class TrainingSetup:
    """What a train stage hands Lightning: the model, its task, the loader and the Trainer options."""

    model: Any
    task: Any
    loader: DataLoader
    dataset: Dataset
    spec: Any
    mode: str
    trainer_options: dict[str, Any]


def training_setup(ctx: StageContext) -> TrainingSetup:
    """The training of a train stage, ready to fit (``benchmarks/bench_training_step.py`` profiles it)."""
    from vrkit.training import BEVTask

    r, inputs = ctx.recipe, ctx.stage.inputs
    spec, _ = _train_spec(ctx)
    mode = inputs.get("mode", "source")
    model = initial_model(r)
    prepared = [p for d, p in ctx.deps.items() if d.startswith("prepare/")]
    transformed = [p for d, p in ctx.deps.items() if d.startswith("transform/")]
    base = ctx.prepared(prepared[0])
    sets: list[tuple[dict, list[int] | None]]
    if transformed:
        synth = ctx.prepared(transformed[0])
        replaced = set(synth["source_index"].tolist())
        sets = [(base, [i for i in range(len(base["images"])) if i not in replaced]), (synth, None)]
    else:
        sets = [(base, None)]
    bounds = inputs.get("bounds") if mode == "extrinsic_aug" else None
    if mode == "extrinsic_aug" and bounds is None:
        bounds = {}
    dataset = _datasets(ctx, spec, sets, bounds)

    task = BEVTask(model, loss=spec.loss, pos_weight=spec.pos_weight, optimizer=spec.optimizer, lr=spec.lr, weight_decay=spec.weight_decay,
                   schedule=spec.schedule, min_visibility=r.min_visibility or None, eval_names=[], val_names=[])
    task.plugin = r.model.label
    options = {"logger": False, "enable_checkpointing": False, "enable_model_summary": False,
               "num_sanity_val_steps": 0, "limit_val_batches": 0, "default_root_dir": str(ctx.out / "lightning"),
               # Lightning's bar redraws every step; into a log file that is thousands of lines per
               # training. The runner's own lines say what runs; trainer.enable_progress_bar overrides.
               "enable_progress_bar": _interactive()}
    options.update(r.trainer)
    options["max_steps"] = spec.max_steps
    if spec.gradient_clip_val is not None:
        options["gradient_clip_val"] = spec.gradient_clip_val
    # train.batch_size is the global batch: under DDP each process loads its share of it (and
    # Lightning's DistributedSampler gives each a different part of the data).
    batch = per_rank_batch(spec.batch_size, options)
    generator = torch.Generator().manual_seed(ctx.seed)
    loader = DataLoader(dataset, batch_size=batch, shuffle=True, num_workers=spec.num_workers,
                        persistent_workers=spec.num_workers > 0, drop_last=len(dataset) > spec.batch_size,
                        generator=generator)
    return TrainingSetup(model, task, loader, dataset, spec, mode, options)


def _interactive() -> bool:
    if os.environ.get(NO_BAR_ENV):  # a --parallel worker: its bar would cross the others'
        return False
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced or closed stderr
        return False


def run_train(ctx: StageContext) -> dict[str, Any]:
    import lightning as L

    from vrkit.training.quiet import quiet_lightning

    r = ctx.recipe
    L.seed_everything(ctx.seed, workers=True, verbose=False)
    spec, _ = _train_spec(ctx)
    mode = ctx.stage.inputs.get("mode", "source")
    if spec.max_steps == 0:  # the checkpoint evaluated as it is
        _save_model(ctx, initial_model(r))
        return {"steps": 0, "frames": 0, "seconds": 0.0, "samples_per_s": None, "final_loss": None, "mode": mode,
                "checkpoint": str(r.checkpoint.path) if r.checkpoint else None}
    setup = training_setup(ctx)
    with quiet_lightning():
        trainer = L.Trainer(**setup.trainer_options)
        start = time.perf_counter()
        trainer.fit(setup.task, train_dataloaders=setup.loader)
        seconds = time.perf_counter() - start
    if trainer.global_step < spec.max_steps and trainer.interrupted:
        raise KeyboardInterrupt
    _save_model(ctx, setup.model)
    _remove(ctx.out / "lightning")
    loss = trainer.callback_metrics.get("train/loss")
    return {"steps": int(trainer.global_step), "frames": len(setup.dataset), "seconds": round(seconds, 2),
            "samples_per_s": round(trainer.global_step * spec.batch_size / max(seconds, 1e-9), 2),
            "final_loss": None if loss is None else float(loss), "mode": mode, "batch_per_process": setup.loader.batch_size}


def _save_model(ctx: StageContext, model) -> None:
    r = ctx.recipe
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    cls = type(model)
    torch.save({"state_dict": state,
                "vrkit_model": {"name": r.model.name, "class": f"{cls.__module__}.{cls.__qualname__}",
                                "options": json.dumps(r.model.options, sort_keys=True, default=str),
                                "grid": json.dumps(r.grid.to_dict(), sort_keys=True)}},
               ctx.out / MODEL_FILE)


def _remove(path: Path) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)


def load_model(recipe: Recipe, folder: Path):
    """The trained model of a train stage folder, rebuilt from the recipe and its state dict."""
    from vrkit.training import load_weights

    return load_weights(build_model(recipe), Path(folder) / MODEL_FILE, expected=recipe.model.name)


# -- evaluate ----------------------------------------------------------------------------------


def eval_device(recipe: Recipe) -> torch.device:
    """Where evaluation runs: a GPU when the trainer block asks for one (or ``auto``) and one exists."""
    acc = str(recipe.trainer.get("accelerator", "auto")).lower()
    if acc in ("gpu", "cuda", "auto") and torch.cuda.is_available():
        return torch.device("cuda")
    return torch.device("cpu")


def run_evaluate(ctx: StageContext) -> dict[str, Any]:
    r, stage = ctx.recipe, ctx.stage
    spec, _ = _train_spec(ctx)
    model = load_model(r, ctx.dep("train"))
    data = ctx.prepared(ctx.dep("prepare"))
    calib_cams = stage.inputs.get("calibration")
    calib_rig = None
    if calib_cams is not None:  # source*: the calibration the source model was trained with
        calib_rig = served_rig(ctx.adapter("train"), r, SOURCE)
    scores, examples = score_model(ctx, model, _evaluation_samples(r, spec, data, calib_rig), spec)
    result = {"iou": scores["all"]["iou"], "iou_per_class": scores["all"]["iou_per_class"], "frames": len(data["images"]),
              "classes": list(r.grid.class_names), "calibration": "source" if calib_cams is not None else "own",
              "min_visibility": r.min_visibility}
    (ctx.out / METRICS_FILE).write_text(json.dumps(result, indent=2))
    torch.save(examples, ctx.out / EXAMPLES_FILE)
    return result


def _evaluation_samples(r, spec, data: dict[str, Any], calibration_rig=None) -> Dataset:
    """The prepared frames as the model is fed them: at the training image size, with the
    calibration of ``calibration_rig`` (None: each frame's own)."""
    size = tuple(spec.image_size) if spec.image_size else None
    if size is None or size == _native_size(data):
        calibration = None if calibration_rig is None else rig_calibration(calibration_rig, _native_size(data))
        return PreparedSamples(data, calibration=calibration)
    from vrkit.training import BEVFrameDataset

    return BEVFrameDataset(PreparedFrames(data), r.grid, size, calibration_rig=calibration_rig, labels=prepared_labels(data))


def score_model(ctx: StageContext, model, dataset: Dataset, spec,
                cells: Mapping[str, torch.Tensor | None] | None = None) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """The dataset-level IoU of ``model`` on ``dataset``, once per entry of ``cells``.

    ``cells`` maps a scoring's name to the ``[F, X, Y]`` bool cells it counts (None: every
    cell; default ``{"all": None}``); cells left out, like those of objects below the recipe's
    visibility filter, are neither hits nor misses. Returns per scoring ``iou``,
    ``iou_per_class`` and ``labelled`` (the positive cells it counted), and the examples file's
    content (a few frames' probabilities).
    """
    from torchmetrics.classification import BinaryJaccardIndex

    from vrkit.training import IGNORE_INDEX, counted_cells
    from vrkit.training.task import check_logits

    r = ctx.recipe
    cells = {"all": None} if cells is None else cells
    device = eval_device(r)
    model.to(device).eval()
    names = r.grid.class_names
    metrics = {which: ([BinaryJaccardIndex(ignore_index=IGNORE_INDEX).to(device) for _ in names],
                       BinaryJaccardIndex(ignore_index=IGNORE_INDEX).to(device)) for which in cells}
    labelled = dict.fromkeys(cells, 0.0)
    loader = DataLoader(dataset, batch_size=max(1, min(16, spec.batch_size * 2)), shuffle=False)
    n, done = len(dataset), 0
    wanted = example_indices(n, int(r.outputs.examples))
    kept: dict[int, torch.Tensor] = {}
    with torch.inference_mode():
        for batch in loader:
            logits = model(batch["images"].to(device), batch["intrinsics"].to(device), batch["extrinsics"].to(device))
            count = len(batch["images"])
            if done == 0:
                check_logits(logits, model, count, r.model.label)
            # Probabilities in [0, 1] make torchmetrics threshold at 0.5 = logits > 0, never guess.
            prob = torch.sigmoid(logits.float())
            target = batch["bev"].to(device).long()
            if r.min_visibility > 0:
                counted = counted_cells(target, batch["visibility"], r.min_visibility)
                target = target.masked_fill(~counted, IGNORE_INDEX)
            for which, mask in cells.items():
                t = target
                if mask is not None:
                    t = target.masked_fill(~mask[done:done + count].to(device)[:, None].expand_as(target), IGNORE_INDEX)
                per_class, total_metric = metrics[which]
                total_metric.update(prob, t)
                for c, m in enumerate(per_class):
                    m.update(prob[:, c], t[:, c])
                labelled[which] += float((t == 1).sum())
            for i in wanted:
                if done <= i < done + count:
                    kept[i] = (prob[i - done] * 255).round().to(torch.uint8).cpu()
            done += count
            ctx.progress(done, n)
    scores = {which: {"iou": float(total_metric.compute()),
                      "iou_per_class": {name: float(m.compute()) for name, m in zip(names, per_class)},
                      "labelled": labelled[which]}
              for which, (per_class, total_metric) in metrics.items()}
    examples = {"prob": torch.stack([kept[i] for i in wanted]) if wanted else torch.zeros(0), "index": wanted}
    return scores, examples


def example_indices(n: int, count: int) -> list[int]:
    """``count`` frames spread evenly over ``n`` (consecutive frames are one scene, one picture)."""
    if n <= 0 or count <= 0:
        return []
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, min(count, n))})


# -- preview -----------------------------------------------------------------------------------
#
# A preview predicts a model's IoU on a target rig from source-rig data alone: the source test
# split re-rendered into the target by a view synthesizer is a labelled target-rig test set,
# because BEV labels live in the ego frame and do not move with the cameras.

#: Heights (metres above the ground) of the points of a cell's column that must be shown for the
#: cell to count as covered: the ground and the body of a car standing on it (a car is about
#: 1.5 m tall). A cell whose content the synthesized views leave in a hole cannot be predicted
#: from them, whatever the model.
COVER_HEIGHTS = (0.0, 0.75, 1.5)


def covered_cells(valid: torch.Tensor | None, intrinsics: torch.Tensor, extrinsics: torch.Tensor, grid,
                  image_size: tuple[int, int], heights: tuple[float, ...] = COVER_HEIGHTS) -> torch.Tensor:
    """The BEV cells the synthesized views cover, ``[F, X, Y]`` bool.

    A point of a cell's column (its centre at each of ``heights``) is a *hole* when it projects
    inside some camera's image but onto no valid pixel of any camera; a cell is covered unless
    one of its points is a hole. Cells outside every camera's view are covered: the true target
    views do not show them either, so scoring them is the same on both.

    Shapes: ``valid`` ``[F, N, 1, H, W]`` bool (None: every pixel valid), ``intrinsics``
    ``[F, N, 3, 3]``, ``extrinsics`` ``[F, N, 4, 4]`` sensor_to_ego; ``image_size`` ``(W, H)``.

    Example:
        >>> from vrkit.data.bev import BEVGrid
        >>> g = BEVGrid(x=(0.0, 4.0), y=(-2.0, 2.0), resolution=1.0, classes={"v": ["vehicle.*"]})
        >>> K = torch.tensor([[[[10.0, 0, 8], [0, 10, 4], [0, 0, 1]]]])
        >>> covered_cells(None, K, torch.eye(4)[None, None], g, (16, 8)).shape
        torch.Size([1, 4, 4])
    """
    _, nx, ny = grid.shape
    F = int(intrinsics.shape[0])
    if valid is None:
        return torch.ones(F, nx, ny, dtype=torch.bool)
    W, H = image_size
    xy = grid.cell_centers(torch.float64).reshape(-1, 2)
    pts = torch.cat([torch.cat([xy, torch.full_like(xy[:, :1], float(z))], 1) for z in heights])  # [Z*X*Y, 3]
    out = torch.empty(F, nx, ny, dtype=torch.bool)
    for f in range(F):
        seen = torch.zeros(len(pts), dtype=torch.bool)
        shown = torch.zeros(len(pts), dtype=torch.bool)
        for n in range(int(intrinsics.shape[1])):
            E = extrinsics[f, n].to(torch.float64)
            cam = (pts - E[:3, 3]) @ E[:3, :3]  # R^T (p - t): ego -> camera (OpenCV)
            z = cam[:, 2]
            uvw = cam @ intrinsics[f, n].to(torch.float64).T
            front = z > 1e-3
            u = torch.where(front, uvw[:, 0] / z.clamp(min=1e-3), torch.full_like(z, -1.0))
            v = torch.where(front, uvw[:, 1] / z.clamp(min=1e-3), torch.full_like(z, -1.0))
            inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            ui, vi = u.clamp(0, W - 1).long(), v.clamp(0, H - 1).long()
            ok = inside & valid[f, n, 0][vi, ui].cpu()
            seen |= inside
            shown |= ok
        hole = (seen & ~shown).reshape(len(heights), nx, ny)
        out[f] = ~hole.any(0)
    return out


def run_preview_transform(ctx: StageContext) -> dict[str, Any]:
    """Every frame of the source test split re-rendered into one target rig; labels unchanged."""
    r, info = ctx.recipe, ctx.stage.info
    name = info["synthesizer"]
    synth = _synthesizer(ctx, name)
    data = ctx.prepared(ctx.dep("prepare"))
    adapter = ctx.adapter("eval")  # the source test split comes from the evaluation data
    split = r.data.split_for("eval", "test")
    source = adapter.frames(split, served_rig(adapter, r, SOURCE))
    if len(source) != len(data["images"]):
        raise DataError(f"{ctx.stage.id}: the adapter now serves {len(source)} source test frames, the prepared "
                        f"set has {len(data['images'])}; its data changed under the same options")
    label = info["targets"][0]
    rig = _target_rig(ctx, label)
    torch.manual_seed(ctx.seed)  # for synthesizers that sample
    total = len(source)

    def frames():
        for i in range(total):
            out = synth.synthesize(source[i], rig)
            check_synthesized(out, rig, r.synthesizers[name], i)
            yield out
            ctx.progress(i + 1, total)

    # Synthesized frames keep the source boxes, so the source data's definition labels them.
    out = pack_frames(frames(), r.grid, labels=prepared_labels(data))
    out["target_index"] = torch.zeros(total, dtype=torch.long)
    out["target_labels"] = [label]
    save_prepared(out, ctx.out)
    _preview_examples(ctx, adapter, split, source, rig, label, out)
    valid = out["valid"]
    return {"frames": total, "targets": [label], "split": split,
            "valid_pixels": 1.0 if valid is None else float(valid.float().mean())}


def _preview_examples(ctx: StageContext, adapter, split: str, source, rig, label: str, out: dict[str, Any]) -> None:
    """Source view, synthesized view and (renderable data) the true target view of a few test frames."""
    picked = example_indices(len(source), TRANSFORM_EXAMPLES)
    rendered = None
    if adapter.renders_any_rig:
        try:
            rendered = adapter.frames(split, rig)
        except Exception:  # pictures are a bonus: a renderer hiccup must not fail the stage
            rendered = None
    ex: dict[str, Any] = {"source": [], "synthesized": [], "valid": [], "rendered": [], "target": []}
    for i in picked:
        ex["source"].append(data_u8(source[i].images))
        ex["synthesized"].append(out["images"][i])
        ex["valid"].append(out["valid"][i] if out["valid"] is not None else torch.ones_like(out["images"][i][:, :1], dtype=torch.bool))
        ex["target"].append(label)
        image = None
        if rendered is not None:
            try:
                image = data_u8(rendered[i].images)
            except Exception:  # as above
                image = None
        ex["rendered"].append(image if image is not None else torch.zeros_like(out["images"][i]))
    ex = {k: (torch.stack(v) if v and isinstance(v[0], torch.Tensor) else v) for k, v in ex.items()}
    torch.save(ex, ctx.out / EXAMPLES_FILE)


def run_preview_evaluate(ctx: StageContext) -> dict[str, Any]:
    """The IoU a model scores on synthesized target-rig frames: on all cells, and on the cells the
    synthesized views cover (:func:`covered_cells`); ``metrics.json`` holds both, named."""
    r, stage = ctx.recipe, ctx.stage
    exp = r.experiment(stage.info.get("model_experiment") or stage.info["experiment"])
    spec = exp.train or r.train
    holes = stage.inputs.get("holes", "nearest")
    model = load_model(r, ctx.dep("train"))
    data = ctx.prepared(ctx.dep("transform"))
    covered = covered_cells(data["valid"], data["intrinsics"], data["extrinsics"], r.grid, _native_size(data))
    data = {**data, "images": fill_holes(data["images"], data["valid"], holes)}
    scores, examples = score_model(ctx, model, _evaluation_samples(r, spec, data), spec,
                                   {"all": None, "covered": covered})
    every, shown = scores["all"], scores["covered"]
    out = {"iou": every["iou"], "iou_per_class": every["iou_per_class"], "iou_covered": shown["iou"],
           "iou_covered_per_class": shown["iou_per_class"],
           "scoring": {"iou": "all cells", "iou_covered": "covered cells: those whose column (heights "
                       f"{', '.join(f'{h:g}' for h in COVER_HEIGHTS)} m) the synthesized views show"},
           "holes": holes,
           "covered_cells": float(covered.float().mean()),
           "uncovered_labelled": 1.0 - shown["labelled"] / every["labelled"] if every["labelled"] else 0.0,
           "frames": len(data["images"]), "classes": list(r.grid.class_names), "calibration": "own",
           "min_visibility": r.min_visibility, "synthesizer": stage.info.get("synthesizer"), "preview": True}
    (ctx.out / METRICS_FILE).write_text(json.dumps(out, indent=2))
    torch.save(examples, ctx.out / EXAMPLES_FILE)
    return out


def run_transform_stage(ctx: StageContext) -> dict[str, Any]:
    """A transform stage: training frames for an nvs experiment, or a preview's test frames."""
    return run_preview_transform(ctx) if ctx.stage.info.get("preview") else run_transform(ctx)


def run_evaluate_stage(ctx: StageContext) -> dict[str, Any]:
    """An evaluate stage: a model on a rig's own frames, or a preview on synthesized frames."""
    return run_preview_evaluate(ctx) if ctx.stage.info.get("kind") == "preview" else run_evaluate(ctx)


RUNNERS: dict[str, Callable[[StageContext], dict[str, Any]]] = {
    "prepare": run_prepare,
    "fit": run_fit,
    "transform": run_transform_stage,
    "train": run_train,
    "evaluate": run_evaluate_stage,
}
