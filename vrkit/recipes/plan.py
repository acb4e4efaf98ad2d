"""The plan: the stages a recipe runs, in dependency order, each keyed by what it depends on.

Stage kinds and what each one's key covers (besides the keys of the stages it depends on):

========== ==================================================== ===============================
kind       one per                                              inputs hashed into the key
========== ==================================================== ===============================
prepare    split and rig: the source train and test sets, each  adapter (name, options, versions),
           target's test set, each target's train set when an   split name, the rig's cameras, grid,
           oracle trains on it (test and oracle sets from       the adapter's label definition
           ``data.test`` when set, plus the training data's
           own test split for the domain gap)
fit        synthesizer whose class sets ``requires_fit``, seed  synthesizer, seed, trainer
transform  synthesizer, target (or a multi-rig set), fraction,  synthesizer, target cameras,
           seed; for a preview, synthesizer and target: every    fraction (preview: split), seed
           frame of the source test split
train      experiment (and target / fraction where it trains    model, grid, train, trainer,
           one model each), seed                                seed, kind-specific settings
evaluate   trained model and evaluation rig (and the val split  the calibration passed in
           of NVS models with several fractions); for a         (preview: how it scores)
           preview, model and synthesized target
report     the whole run                                        outputs, experiments, targets
========== ==================================================== ===============================

Prepared data does not depend on the recipe's seeds: the adapter's options fix the frames (give
it its own seed option). It does depend on the ``grid``, which its BEV labels are rasterised on,
and on the adapter's label definition (``DatasetAdapter.label_definition``), which says what
they label: hashed by value, so two definitions never share prepared labels.
Stage ids are readable paths (``train/oracle/pitch+4``); ``--only`` matches them with shell
patterns. With several ``seeds`` every seeded stage id ends in ``/seed<N>``
(``train/oracle/pitch+4/seed1``); a seed's keys are the same whichever other seeds run beside
it, so adding a seed reuses the others' stages. Identical work (say ``source`` and
``source_star`` both needing the source model) is one stage.

A preview (``kind: preview``) adds no training of its own when it previews another experiment's
model: its evaluations of that model on the source rig and (``measure``) on each target's own
frames are that experiment's stages, by key. Without target-rig data (``measure: false``) it
prepares nothing of any target: the targets exist only as synthesized frames.

A runner must use only a stage's ``inputs``, its ``info`` labels and its dependencies' outputs,
so that the key really covers everything the output depends on.
"""

from __future__ import annotations

import fnmatch
from dataclasses import dataclass, field
from typing import Any, Iterator, Sequence

from vrkit.cache import stable_hash
from vrkit.errors import ConfigError
from vrkit.recipes.recipe import SOURCE, Experiment, Recipe

__all__ = ["Stage", "Plan", "build_plan", "STAGE_KINDS", "PLAN_FORMAT", "TRAIN_DATA", "PREVIEW"]

STAGE_KINDS = ("prepare", "fit", "transform", "train", "evaluate", "report")

#: The rig label of the source model's evaluation on the training data's own test split (only
#: with ``data.test``): set beside the evaluation data's source column, it shows the domain gap.
TRAIN_DATA = "source@train_data"

#: Bumped when the meaning of a stage's inputs changes, so old outputs are not reused.
PLAN_FORMAT = 1

#: The last part of a preview transform's stage id (``transform/homography/pitch+4/preview``).
PREVIEW = "preview"
#: In a preview evaluation's inputs: bumped when how it scores (the covered cells) changes.
PREVIEW_FORMAT = 1


@dataclass(frozen=True)
class Stage:
    """One unit of work.

    Args:
        id: readable unique id, e.g. ``evaluate/source/pitch+4``.
        kind: one of :data:`STAGE_KINDS`.
        deps: ids of the stages whose outputs it reads.
        key: :func:`vrkit.cache.stable_hash` of the kind, inputs, dependency keys and code version.
        inputs: what the output depends on (rigs, plugin references, recipe sections).
        info: labels for the runner and the report (experiment, rig label, deltas); not hashed.
        dep_keys: the keys of ``deps`` in the same order, so a stage picked with ``--only`` still
            knows where its inputs are stored.
    """

    id: str
    kind: str
    deps: tuple[str, ...]
    key: str
    inputs: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    info: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    dep_keys: tuple[str, ...] = ()


@dataclass(frozen=True)
class Plan:
    """Stages in a topological order (every stage after its dependencies)."""

    stages: tuple[Stage, ...]
    name: str = ""

    def __iter__(self) -> Iterator[Stage]:
        return iter(self.stages)

    def __len__(self) -> int:
        return len(self.stages)

    def __getitem__(self, stage_id: str) -> Stage:
        for s in self.stages:
            if s.id == stage_id:
                return s
        raise KeyError(stage_id)

    def __contains__(self, stage_id: object) -> bool:
        return any(s.id == stage_id for s in self.stages)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(s.id for s in self.stages)

    @property
    def keys(self) -> dict[str, str]:
        """Stage id -> key."""
        return {s.id: s.key for s in self.stages}

    def of_kind(self, kind: str) -> tuple[Stage, ...]:
        return tuple(s for s in self.stages if s.kind == kind)

    def counts(self) -> dict[str, int]:
        return {k: len(self.of_kind(k)) for k in STAGE_KINDS}

    def summary(self) -> str:
        """``"14 stages: 4 prepare, 0 fit, 0 transform, 4 train, 5 evaluate, 1 report"``."""
        parts = ", ".join(f"{n} {k}" for k, n in self.counts().items())
        return f"{len(self)} stage{'s' if len(self) != 1 else ''}: {parts}"

    def select(self, patterns: str | Sequence[str], *, with_deps: bool = False) -> "Plan":
        """The stages whose ids match any shell pattern (``train/*``, ``evaluate/*/pitch+4``).

        With ``with_deps`` their dependencies, transitively, come too. Order is kept.

        Raises:
            ConfigError: a pattern matches no stage.
        """
        if isinstance(patterns, str):
            patterns = [patterns]
        chosen: set[str] = set()
        for pattern in patterns:
            hits = {s.id for s in self.stages if fnmatch.fnmatchcase(s.id, pattern)}
            if not hits:
                kinds = ", ".join(f"{k}/..." for k, n in self.counts().items() if n)
                raise ConfigError(f"no stage matches {pattern!r}; stage ids look like {kinds} (see --plan)", key="--only")
            chosen |= hits
        if with_deps:
            by_id = {s.id: s for s in self.stages}
            todo = list(chosen)
            while todo:
                for dep in by_id[todo.pop()].deps:
                    if dep not in chosen:
                        chosen.add(dep)
                        todo.append(dep)
        return Plan(tuple(s for s in self.stages if s.id in chosen), self.name)

    def without(self, stage_ids: Sequence[str]) -> "Plan":
        """The plan less ``stage_ids`` and the stages that only they needed, transitively (a
        training all of whose evaluations are dropped, the transform only that training read, ...).

        A stage nothing in the plan depends on stays (it was chosen for itself, say by ``--only
        'train/*'``), and so does the report, which reports whatever is finished. Order is kept.
        """
        dropped = set(stage_ids) & set(self.ids)
        dependents: dict[str, list[str]] = {s.id: [] for s in self.stages}
        for s in self.stages:
            if s.kind != "report":
                for dep in s.deps:
                    if dep in dependents:  # a selected plan may lack a stage's finished inputs
                        dependents[dep].append(s.id)
        for s in reversed(self.stages):  # every stage's dependents are decided before it
            users = dependents[s.id]
            if s.kind != "report" and users and all(u in dropped for u in users):
                dropped.add(s.id)
        return Plan(tuple(s for s in self.stages if s.id not in dropped), self.name)

    def format(self) -> str:
        """A table (stage, kind, depends on, key) and the summary line."""
        rows = [("STAGE", "KIND", "DEPENDS ON", "KEY")]
        for s in self.stages:
            rows.append((s.id, s.kind, _deps_text(s.deps), s.key))
        widths = [max(len(r[i]) for r in rows) for i in range(3)]
        lines = [f"{r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[2]:<{widths[2]}}  {r[3]}".rstrip() for r in rows]
        title = f"plan for {self.name}: " if self.name else ""
        return "\n".join([*lines, "", title + self.summary()])

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly: ``{"name", "stages": [{"id", "kind", "deps", "dep_keys", "key"}], "counts"}``."""
        return {
            "name": self.name,
            "stages": [
                {"id": s.id, "kind": s.kind, "deps": list(s.deps), "dep_keys": list(s.dep_keys), "key": s.key}
                for s in self.stages
            ],
            "counts": self.counts(),
        }


#: Settings that change how fast or how visibly a stage runs, not what it produces: not hashed.
_NOT_RESULTS = {
    "train": {"num_workers"},
    "trainer": {"enable_progress_bar", "enable_model_summary", "log_every_n_steps", "logger", "enable_checkpointing",
                "default_root_dir"},
}


def _trainer(options: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in options.items() if k not in _NOT_RESULTS["trainer"]}


def _deps_text(deps: Sequence[str]) -> str:
    if not deps:
        return "-"
    if len(deps) <= 3:
        return ", ".join(deps)
    kinds = sorted({d.split("/", 1)[0] for d in deps})
    return f"{len(deps)} stages ({', '.join(kinds)})"


def _code_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vrkit")
    except PackageNotFoundError:
        return "unknown"


def _label_definition(recipe: Recipe, domain: str) -> Any:
    """The label definition of the adapter serving ``domain``, from its class and options."""
    from vrkit.data.labels import LabelDefinition

    ref = recipe.data.adapter_for(domain)
    how = getattr(ref.cls, "label_definition", None)
    if how is None:  # not a DatasetAdapter subclass: it labels as the base class does
        return LabelDefinition()
    where = "data.test.options" if domain == "eval" and recipe.data.cross_domain else "data.options"
    try:
        labels = how(dict(ref.options))
    except ConfigError as err:  # name the recipe key, not just the adapter's option
        raise ConfigError(err.message, file=str(recipe.path) if recipe.path else None,
                          key=f"{where}.{err.key}" if err.key else where) from None
    if not isinstance(labels, LabelDefinition):
        raise ConfigError(f"adapter {ref.name!r}: label_definition() returned a {type(labels).__name__}; "
                          "expected a vrkit.data.LabelDefinition", key=where)
    return labels


def _cameras(rig: Any) -> list:
    """A rig by value, without its name: renaming a target must not redo its data."""
    return [c.to_dict() for c in rig.cameras]


class _Builder:
    def __init__(self, recipe: Recipe) -> None:
        self.recipe = recipe
        self.stages: dict[str, Stage] = {}
        self.by_key: dict[tuple[str, str], str] = {}
        self.code = _code_version()
        self.seed = recipe.seeds[0]
        self.tag = ""  # the seed's stage id suffix, when there are several
        #: (experiment, target label or None for one model of every rig, seed) -> train stage id,
        #: so that a preview finds the model of the experiment it previews.
        self.models: dict[tuple[str, str | None, int], str] = {}

    def for_seed(self, seed: int) -> None:
        """Plan the following stages for ``seed``."""
        self.seed = seed
        self.tag = f"/seed{seed}" if len(self.recipe.seeds) > 1 else ""

    def add(self, stage_id: str, kind: str, deps: Sequence[str], inputs: dict, info: dict | None = None) -> str:
        """Add a stage unless the same work (kind and key) is already planned; return its id."""
        deps = tuple(dict.fromkeys(deps))
        dep_keys = tuple(self.stages[d].key for d in deps)
        key = stable_hash({"format": PLAN_FORMAT, "code": self.code, "kind": kind, "inputs": inputs, "deps": dep_keys})
        if (kind, key) in self.by_key:
            return self.by_key[(kind, key)]
        if stage_id in self.stages:  # same id, different work: a naming collision, never silent
            raise ConfigError(f"two different stages would be called {stage_id!r}; rename an experiment or target")
        self.stages[stage_id] = Stage(stage_id, kind, deps, key, inputs, dict(info or {}), dep_keys)
        self.by_key[(kind, key)] = stage_id
        return stage_id

    # -- stage factories --------------------------------------------------------------------

    def prepare(self, label: str, role: str, domain: str | None = None) -> str:
        """Frames of rig ``label`` for ``role`` (``train``, ``test`` or ``val``).

        The source model trains on the training data; every test set, validation set and every
        oracle's training set come from the evaluation data (``data.test``, which defaults to the
        training data): the adapter that serves the target rigs. ``domain="train"`` for a test
        set asks for the training data's own test split instead.
        """
        r = self.recipe
        if domain is None:
            domain = "train" if (label == SOURCE and role == "train") else "eval"
        adapter, split = r.data.adapter_for(domain), r.data.split_for(domain, role)
        suffix = "_train_data" if (domain == "train" and role == "test" and r.data.cross_domain) else ""
        rig = r.rig(label)
        return self.add(
            f"prepare/{label}/{role}{suffix}",
            "prepare",
            (),
            {"adapter": adapter, "split": split, "cameras": _cameras(rig), "grid": r.grid,
             "labels": _label_definition(r, domain)},
            {"rig": label, "role": role, "split": split, "domain": domain},
        )

    def fit(self, synth: str) -> str | None:
        ref = self.recipe.synthesizers[synth]
        if not getattr(ref.cls, "requires_fit", False):
            return None
        r = self.recipe
        return self.add(
            f"fit/{synth}{self.tag}",
            "fit",
            (self.prepare(SOURCE, "train"),),
            {"synthesizer": ref, "seed": self.seed, "trainer": _trainer(r.fit_trainer)},
            {"synthesizer": synth, "seed": self.seed},
        )

    def _synthesis_inputs(self, synth: str, split: str) -> list[str]:
        """What a transform by ``synth`` of the source rig's ``split`` reads: that split, and the
        synthesizer's fit where it needs one."""
        deps = [self.prepare(SOURCE, split)]  # the split joins the plan before the fit does
        fitted = self.fit(synth)
        return deps + ([fitted] if fitted else [])

    def transform(self, synth: str, labels: Sequence[str], fraction: float, group: str) -> str:
        r = self.recipe
        return self.add(
            f"transform/{synth}/{group}/{fraction:g}{self.tag}",
            "transform",
            self._synthesis_inputs(synth, "train"),
            {
                "synthesizer": r.synthesizers[synth],
                "targets": [_cameras(r.rig(t)) for t in labels],
                "fraction": fraction,
                "seed": self.seed,
            },
            {"synthesizer": synth, "targets": list(labels), "fraction": fraction, "seed": self.seed},
        )

    def train(self, stage_id: str, exp: Experiment, deps: Sequence[str], mode: dict, info: dict) -> str:
        r = self.recipe
        spec = exp.train or r.train
        train = {k: v for k, v in spec.to_dict().items() if k not in _NOT_RESULTS["train"]}
        inputs = {"model": r.model, "grid": r.grid, "train": train, "trainer": _trainer(r.trainer), "seed": self.seed,
                  "min_visibility": r.min_visibility, **mode}
        if r.checkpoint is not None:  # by content: a moved file is the same model, an overwritten one is not
            inputs["checkpoint"] = r.checkpoint.sha256
        if r.weight_files:  # likewise the weights files the model's options name (an ImageNet trunk)
            inputs["weight_files"] = dict(r.weight_files)
        return self.add(stage_id + self.tag, "train", deps, inputs, {**info, "seed": self.seed})

    def evaluate(self, stage_id: str, model: str, label: str, exp: Experiment, *, calibration: str | None = None,
                 fraction: float | None = None, domain: str | None = None, role: str = "test",
                 labels: dict | None = None) -> str:
        """Evaluate ``model`` on rig ``label``'s ``role`` split (``test``, or ``val`` for choices).

        ``labels`` overrides the info labels (a preview's own source model reports as ``source``)."""
        r = self.recipe
        inputs = {"calibration": None if calibration is None else _cameras(r.rig(calibration)),
                  "min_visibility": r.min_visibility}
        info = {"experiment": exp.name, "kind": exp.kind, "rig": TRAIN_DATA if domain == "train" else label,
                "deltas": r.deltas(label), "fraction": fraction, "model": model, "seed": self.seed, "split": role}
        if labels:
            info.update(labels)
            if "method" in labels:
                info["kind"] = "source"
        return self.add(stage_id + self.tag, "evaluate", (model, self.prepare(label, role, domain)), inputs, info)

    def nvs_evaluations(self, exp: Experiment, model: str, label: str, fraction: float) -> list[str]:
        """The test evaluation of an NVS model, and with several fractions and a validation split
        the validation one the report picks the fraction by."""
        base = f"evaluate/{exp.name}/{label}/{fraction:g}"
        out = [self.evaluate(base, model, label, exp, fraction=fraction)]
        if len(exp.fractions) > 1 and self.recipe.data.val_split is not None:
            out.append(self.evaluate(f"{base}/val", model, label, exp, fraction=fraction, role="val"))
        return out

    # -- experiments ------------------------------------------------------------------------

    def experiment(self, exp: Experiment) -> list[str]:
        """Add the stages of one experiment; return its evaluate stage ids."""
        info = {"experiment": exp.name, "kind": exp.kind}
        # Oracles train on target frames, and a checkpoint evaluated as it is (max_steps 0) on none.
        trains = (exp.train or self.recipe.train).max_steps > 0
        source_train = self.prepare(SOURCE, "train") if trains and exp.kind != "oracle" else None
        evals = []
        if exp.kind in ("source", "source_star"):
            deps = [source_train] if source_train else []
            model = self.train(f"train/{exp.name}", exp, deps, {"mode": "source"}, info)
            self.models[(exp.name, None, self.seed)] = model
            if exp.kind == "source":
                if self.recipe.data.cross_domain:  # the same model on its own kind of data: the domain gap
                    evals.append(self.evaluate(f"evaluate/{exp.name}/{TRAIN_DATA}", model, SOURCE, exp, domain="train"))
                for label in (SOURCE, *exp.targets):
                    evals.append(self.evaluate(f"evaluate/{exp.name}/{label}", model, label, exp))
            else:
                for label in exp.targets:
                    evals.append(self.evaluate(f"evaluate/{exp.name}/{label}", model, label, exp, calibration=SOURCE))
        elif exp.kind == "extrinsic_aug":
            bounds = {k: list(v) for k, v in (exp.bounds or {}).items()}
            model = self.train(f"train/{exp.name}", exp, [source_train], {"mode": "extrinsic_aug", "bounds": bounds}, info)
            self.models[(exp.name, None, self.seed)] = model
            for label in (SOURCE, *exp.targets):
                evals.append(self.evaluate(f"evaluate/{exp.name}/{label}", model, label, exp))
        elif exp.kind == "oracle":
            for label in exp.targets:
                model = self.train(f"train/{exp.name}/{label}", exp, [self.prepare(label, "train")], {"mode": "oracle"},
                                   {**info, "rig": label})
                evals.append(self.evaluate(f"evaluate/{exp.name}/{label}", model, label, exp))
        elif exp.kind == "nvs":
            synth = exp.synthesizer
            for fraction in exp.fractions:
                if exp.multi_rig:
                    group = "multi" if len(exp.targets) == len(self.recipe.targets) else f"multi-{exp.name}"
                    data = self.transform(synth, exp.targets, fraction, group)
                    model = self.train(f"train/{exp.name}/{fraction:g}", exp, [source_train, data],
                                       {"mode": "nvs", "fraction": fraction}, {**info, "fraction": fraction})
                    self.models[(exp.name, None, self.seed)] = model
                    # One model for every rig: the source rig too, where it must not have lost accuracy.
                    for label in (SOURCE, *exp.targets):
                        evals.extend(self.nvs_evaluations(exp, model, label, fraction))
                else:
                    for label in exp.targets:
                        data = self.transform(synth, [label], fraction, label)
                        model = self.train(f"train/{exp.name}/{label}/{fraction:g}", exp, [source_train, data],
                                           {"mode": "nvs", "fraction": fraction},
                                           {**info, "rig": label, "fraction": fraction})
                        self.models[(exp.name, label, self.seed)] = model
                        evals.extend(self.nvs_evaluations(exp, model, label, fraction))
        elif exp.kind == "preview":
            evals.extend(self.preview(exp))
        else:  # the schema refuses other kinds; this guards additions to EXPERIMENT_KINDS
            raise ConfigError(f"no plan for experiment kind {exp.kind!r}", key=f"experiments.{exp.name}")
        return evals


    # -- previews ---------------------------------------------------------------------------

    def preview_transform(self, synth: str, label: str) -> str:
        """The source rig's test split re-rendered into rig ``label``, every frame, labels unchanged."""
        r = self.recipe
        return self.add(
            f"transform/{synth}/{label}/{PREVIEW}{self.tag}",
            "transform",
            self._synthesis_inputs(synth, "test"),
            {"synthesizer": r.synthesizers[synth], "targets": [_cameras(r.rig(label))], "split": "test",
             "seed": self.seed},
            {"synthesizer": synth, "targets": [label], "fraction": 1.0, "seed": self.seed, "preview": True},
        )

    def preview(self, exp: Experiment) -> list[str]:
        """A preview's stages: its model's prediction on each target (from the source test split
        re-rendered there), the model on the source rig, and with ``measure`` on each target's own
        frames. The model's own evaluations are those of the experiment it previews (the same
        keys), so nothing is evaluated twice."""
        r = self.recipe
        if exp.model_of is None:  # a source model of the preview's own (or model.checkpoint as it is)
            trains = exp.train.max_steps > 0
            deps = [self.prepare(SOURCE, "train")] if trains else []
            info = {"experiment": exp.name, "kind": "source", "method": "source"}
            single = self.train(f"train/{exp.name}", exp, deps, {"mode": "source"}, info)
            model_exp = exp
            model_for = lambda label: single  # noqa: E731
        else:
            model_exp = r.experiment(exp.model_of)
            per_target = model_exp.kind == "nvs" and not model_exp.multi_rig
            model_for = lambda label: self.models[(model_exp.name, label if per_target else None, self.seed)]  # noqa: E731
        labelled = {"method": "source"} if exp.model_of is None else {}
        fraction = model_exp.fractions[0] if model_exp.kind == "nvs" else None

        def measured_id(label: str) -> str:
            # The previewed experiment's own ids (the stages are that experiment's, by key); a
            # preview's own model gets ids apart from the predictions'.
            base = f"evaluate/{exp.name}/measured/{label}" if exp.model_of is None else f"evaluate/{model_exp.name}/{label}"
            return f"{base}/{fraction:g}" if fraction is not None else base

        evals = []
        # The model on its own rig: the point every prediction starts from (a per-target nvs model
        # has no source-rig evaluation of its own).
        source_eval = None
        if not (model_exp.kind == "nvs" and not model_exp.multi_rig):
            model = model_for(SOURCE)
            source_eval = self.evaluate(measured_id(SOURCE), model, SOURCE, model_exp, fraction=fraction, labels=labelled)
            evals.append(source_eval)
        for label in exp.targets:
            model = model_for(label)
            measured = None
            if exp.measure:
                measured = self.evaluate(measured_id(label), model, label, model_exp, fraction=fraction, labels=labelled)
                evals.append(measured)
            data = self.preview_transform(exp.synthesizer, label)
            inputs = {"calibration": None, "min_visibility": r.min_visibility, "preview": PREVIEW_FORMAT,
                      "holes": exp.holes}
            info = {"experiment": exp.name, "kind": "preview", "rig": label, "deltas": r.deltas(label), "holes": exp.holes,
                    "fraction": None, "model": model, "seed": self.seed, "split": "test",
                    "synthesizer": exp.synthesizer, "model_of": model_exp.name if exp.model_of else None,
                    "model_experiment": model_exp.name, "measured": measured, "source_eval": source_eval}
            evals.append(self.add(f"evaluate/{exp.name}/{label}{self.tag}", "evaluate", (model, data), inputs, info))
        return evals


def build_plan(recipe: Recipe) -> Plan:
    """The stages ``recipe`` runs, in a topological order.

    Example:
        >>> plan = build_plan(load_recipe("recipes/smoke.yaml"))  # doctest: +SKIP
        >>> print(plan.summary())  # doctest: +SKIP
        8 stages: 3 prepare, 0 fit, 0 transform, 2 train, 4 evaluate, 1 report
    """
    b = _Builder(recipe)
    evals: list[str] = []
    for seed in recipe.seeds:
        b.for_seed(seed)
        # Previews last: they reuse the models (and evaluations) of the experiments they preview.
        for exp in sorted(recipe.experiments, key=lambda e: e.kind == "preview"):
            evals.extend(b.experiment(exp))
    outputs = recipe.outputs.to_dict()
    b.add(
        "report",
        "report",
        evals,
        {
            "outputs": outputs,
            # Names and settings label the report; training settings reach it through the evaluate keys.
            "experiments": [{k: v for k, v in e.to_dict().items() if k != "train"} for e in recipe.experiments],
            "targets": {t.name: recipe.deltas(t.name) for t in recipe.targets},
            "name": recipe.name,
            "seeds": list(recipe.seeds),
        },
        {"dir": outputs["dir"]},
    )
    # Every dependency points to an earlier kind, so grouping by kind keeps a topological order
    # (and lets a runner make all data first).
    order = sorted(b.stages.values(), key=lambda s: STAGE_KINDS.index(s.kind))
    return Plan(tuple(order), recipe.name)
