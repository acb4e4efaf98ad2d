"""``trainer.precision: auto``: bf16-mixed for BEV training only where the device has native bfloat16."""

from __future__ import annotations

import pytest
import torch

from vrkit import BEVModel
from vrkit.nn import precision
from vrkit.nn.precision import auto_precision, resolve_precision

from test_plan import make_registry, plan_of  # noqa: F401  (the plan tests' registry and recipe)
from test_plan import recipe_file  # noqa: F401  (a fixture)


@pytest.fixture
def cpu_with(monkeypatch):
    """Pretend this is a CPU-only machine whose bfloat16 probes answer ``amx`` / ``avx512_bf16``."""

    def set_probes(amx: bool | None, avx512_bf16: bool | None):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
        for name, value in (("_is_amx_tile_supported", amx), ("_is_avx512_bf16_supported", avx512_bf16)):
            if value is None:
                monkeypatch.delattr(torch.cpu, name, raising=False)
            else:
                monkeypatch.setattr(torch.cpu, name, lambda v=value: v, raising=False)

    return set_probes


@pytest.mark.parametrize("amx, avx512_bf16, expected", [
    (True, True, "bf16-mixed"), (False, True, "bf16-mixed"), (True, False, "bf16-mixed"),
    (False, False, "32-true"), (None, None, "32-true"),  # a torch without the probes: float32
])
def test_auto_is_bf16_mixed_only_on_a_cpu_with_native_bfloat16(cpu_with, amx, avx512_bf16, expected):
    cpu_with(amx, avx512_bf16)
    assert auto_precision("auto") == expected
    assert auto_precision("cpu") == expected
    assert auto_precision("mps") == "32-true"


def test_auto_on_gpus_asks_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    for supported, expected in ((True, "bf16-mixed"), (False, "32-true")):
        monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda s=supported: s)
        assert auto_precision("gpu") == expected and auto_precision("auto") == expected


def test_auto_resolves_for_bev_training_and_leaves_fits_in_float32(monkeypatch):
    monkeypatch.setattr(precision, "native_bf16", lambda accelerator: True)
    train, fit = resolve_precision({"accelerator": "cpu", "devices": 1, "precision": "auto"})
    assert train == {"accelerator": "cpu", "devices": 1, "precision": "bf16-mixed"}
    assert fit == {"accelerator": "cpu", "devices": 1, "precision": "32-true"}
    for explicit in ("bf16-mixed", "32-true", "16-mixed"):  # Lightning's own values apply to both, unchanged
        train, fit = resolve_precision({"precision": explicit})
        assert train == fit == {"precision": explicit}
    assert resolve_precision({}) == ({}, {})


def test_auto_keeps_float32_for_a_model_that_declares_it(monkeypatch):
    monkeypatch.setattr(precision, "native_bf16", lambda accelerator: True)

    class Float32Model(BEVModel):
        mixed_precision = False

    assert BEVModel.mixed_precision is True
    assert resolve_precision({"precision": "auto"}, BEVModel)[0] == {"precision": "bf16-mixed"}
    assert resolve_precision({"precision": "auto"}, Float32Model) == ({"precision": "32-true"}, {"precision": "32-true"})
    # An explicit precision is the user's choice, whatever the model declares.
    assert resolve_precision({"precision": "bf16-mixed"}, Float32Model)[0] == {"precision": "bf16-mixed"}


def test_the_plan_keys_the_resolved_precision(recipe_file, monkeypatch):  # noqa: F811
    keys = {}
    for native in (True, False):
        monkeypatch.setattr(precision, "native_bf16", lambda accelerator, n=native: n)
        plan = plan_of(recipe_file, ["trainer.precision=auto"])
        assert plan["train/source"].inputs["trainer"]["precision"] == ("bf16-mixed" if native else "32-true")
        assert plan["fit/learned"].inputs["trainer"]["precision"] == "32-true"
        keys[native] = plan
    # Another machine's precision is another training; the fit is the same on both, and the same
    # as an explicit 32-true recipe's (whose stages auto reuses where bfloat16 is not native).
    assert keys[True]["train/source"].key != keys[False]["train/source"].key
    explicit = plan_of(recipe_file, ["trainer.precision=32-true"])
    assert keys[True]["fit/learned"].key == keys[False]["fit/learned"].key == explicit["fit/learned"].key
    assert explicit["train/source"].key == keys[False]["train/source"].key


def test_the_plan_trains_a_float32_model_in_float32_under_auto(recipe_file, monkeypatch):  # noqa: F811
    monkeypatch.setattr(precision, "native_bf16", lambda accelerator: True)
    model_cls = make_registry().get("bev_models", "lss")
    monkeypatch.setattr(model_cls, "mixed_precision", False, raising=False)
    plan = plan_of(recipe_file, ["trainer.precision=auto"])
    assert plan["train/source"].inputs["trainer"]["precision"] == "32-true"


def test_cvt_table1_trains_the_same_stages_on_cpus_with_and_without_bfloat16(monkeypatch):
    # Its seeds are run a session at a time on whatever machine a session gets, and joined by
    # stage key (vrkit report --results): so its recipe pins the precision rather than say auto.
    from pathlib import Path

    from vrkit.recipes import build_plan, load_recipe

    path = Path(__file__).resolve().parents[1] / "recipes" / "paper_table1_cvt.yaml"
    keys = []
    for native in (True, False):
        monkeypatch.setattr(precision, "native_bf16", lambda accelerator, n=native: n)
        plan = build_plan(load_recipe(path, ["seeds=[0]"]))
        keys.append({s.id: s.key for s in plan})
        assert plan["train/source"].inputs["trainer"]["precision"] == "32-true"
    assert keys[0] == keys[1]
