"""End to end: ``vrkit run recipes/smoke.yaml`` (shrunk further by overrides) on the built-in
procedural world, then a second run that recomputes nothing."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from vrkit.cli.main import main

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "recipes" / "smoke.yaml"

pytest.importorskip("vrkit_procedural")
pytest.importorskip("vrkit_lss")

# Still every stage kind of the recipe, only fewer frames and steps (CI runs the file as is).
SHRINK = [
    "data.options.frames_per_scene=3",
    "train.max_steps=3",
    "train.batch_size=2",
    "trainer.enable_progress_bar=false",
]


@pytest.mark.slow
def test_smoke_recipe_end_to_end_then_nothing_recomputed(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("VRKIT_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    args = ["run", str(SMOKE), "--out", str(out)] + [a for s in SHRINK for a in ("--set", s)]
    assert main(args) == 0
    rows = list(csv.DictReader((out / "results.csv").open()))
    # source on 3 rigs, source* and oracle on 2 targets each: one row for seed 0, one summary row.
    cells = sorted([("source", "source"), ("source", "pitch-4"), ("source", "pitch+4"),
                    ("source_star", "pitch-4"), ("source_star", "pitch+4"), ("oracle", "pitch-4"), ("oracle", "pitch+4")])
    assert sorted((r["method"], r["rig"]) for r in rows if r["row"] == "seed") == cells
    assert sorted((r["method"], r["rig"]) for r in rows if r["row"] == "summary") == cells
    assert all(0.0 <= float(r["iou"]) <= 1.0 for r in rows)
    assert {r["seed"] for r in rows if r["row"] == "seed"} == {"0"}
    results = json.loads((out / "results.json").read_text())
    assert results["recipe"] == "smoke" and not results["missing"]
    assert (out / "report.md").read_text().count("| oracle |") == 1
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "src='http" not in html
    assert (out / "plots" / "iou_vs_pitch.png").is_file()
    assert (out / "examples" / "bev_pitch-4.png").is_file()
    stamps = {p: p.stat().st_mtime_ns for p in (out / "stages").rglob("*") if p.is_file()}
    capsys.readouterr()

    assert main(args) == 0
    err = capsys.readouterr().err
    assert "16 of 17 stages already done" in err and "finished 1 stage(s), reused 16" in err
    assert {p: p.stat().st_mtime_ns for p in (out / "stages").rglob("*") if p.is_file()} == stamps

    # A second seed reuses every stage of the first and runs its own trainings and evaluations.
    assert main(args + ["--set", "seeds=[0,1]"]) == 0
    err = capsys.readouterr().err
    assert "16 of 27 stages already done" in err and "finished 11 stage(s), reused 16" in err
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert sorted((r["method"], r["rig"], r["seed"]) for r in rows if r["row"] == "seed") == sorted(
        (m, rig, seed) for m, rig in cells for seed in ("0", "1"))
    summary = [r for r in rows if r["row"] == "summary"]
    assert sorted((r["method"], r["rig"]) for r in summary) == cells and all(r["n"] == "2" for r in summary)
    for r in summary:
        seeds = [float(x["iou"]) for x in rows if x["row"] == "seed" and (x["method"], x["rig"]) == (r["method"], r["rig"])]
        assert float(r["iou"]) == pytest.approx(sum(seeds) / 2, abs=1e-5)
        assert float(r["iou_ci_low"]) <= float(r["iou"]) <= float(r["iou_ci_high"])
    assert "± the half-width of the 95% Student-t interval" in (out / "report.md").read_text()
