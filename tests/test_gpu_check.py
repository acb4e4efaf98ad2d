"""``make gpu-check`` without CUDA: one line, exit status 0 (benchmarks/gpu_check.py)."""

import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


def _run(*args):
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}  # no device even on a GPU machine
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, env=env, timeout=120)


def test_without_cuda_one_line_and_exit_0():
    res = _run()
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 1, res.stdout
    assert lines[0].startswith("gpu-check: no CUDA device here") and "nothing to check" in lines[0]


def test_dry_run_names_what_each_paper_recipe_needs():
    res = _run("--dry-run")
    assert res.returncode == 0, res.stderr
    rows = {line.split(" | ")[0].lstrip("| "): line for line in res.stdout.splitlines() if line.startswith("| ") and ".yaml" in line}
    paper = {p.name for p in (SCRIPT.parents[1] / "recipes" / "paper").glob("*.yaml")} - {"base.yaml"}
    assert set(rows) == paper
    # Recipes on recorded data say which root is missing instead of failing the check.
    assert "needs data" in rows["carla_sweeps.yaml"] and "--carla ROOT" in rows["carla_sweeps.yaml"]
    assert "--nuscenes ROOT" in rows["drivesim_table1.yaml"] and "--drivesim ROOT" in rows["drivesim_table1.yaml"]
    assert "--checkpoint FILE" in rows["official_checkpoint.yaml"]
    # The built-in world's recipes run, a few steps, on one device.
    for name in ("pitch_sweep.yaml", "paper_table1.yaml"):
        assert "dry run" in rows[name] and "train.max_steps=5" in rows[name] and "trainer.devices=1" in rows[name]
