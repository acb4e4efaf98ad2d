"""A third-party distribution with its own pyproject.toml registers a BEV model; vrkit finds and uses it.

The package is built and pip-installed (``--target``, no network) by ``fixtures.thirdparty``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from fixtures.thirdparty import third_party_plugin  # noqa: F401  (pytest fixture)
from vrkit.data.bev import BEVGrid
from vrkit.registry import create_plugin, get_plugin, plugin_names
from vrkit.testing import bev_inputs, check_plugin

GRID = BEVGrid(x=(-8.0, 8.0), y=(-8.0, 8.0), resolution=1.0)


# Tiny tensors: one torch thread per module (see conftest.py).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_listed_by_vrkit_plugins_in_a_fresh_process(third_party_plugin):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(third_party_plugin.site), os.environ.get("PYTHONPATH", "")]))
    env.pop("VRKIT_DISABLE_PLUGINS", None)
    done = subprocess.run(
        [sys.executable, "-m", "vrkit.cli.main", "plugins", "--json", "--kind", "bev_models"],
        capture_output=True, text=True, env=env, timeout=120,
    )
    assert done.returncode == 0, done.stderr
    rows = {r["name"]: r for r in json.loads(done.stdout)}
    assert rows["acme"] == {
        "kind": "bev_models",
        "name": "acme",
        "target": "acme_bev.model:AcmeBEV",
        "distribution": "acme-bev",
        "version": "1.2.3",
        "status": "not loaded",
    }


def test_loaded_and_used_by_name(third_party_plugin):
    assert "acme" in plugin_names("bev_models")
    cls = get_plugin("bev_models", "acme")
    assert (cls.__module__, cls.__name__) == ("acme_bev.model", "AcmeBEV")
    model = create_plugin("bev_models", "acme", grid=GRID, channels=4, gain=3.0).eval()
    with torch.no_grad():
        out = model(*bev_inputs(2, 1, 32, 64))
    assert out.shape == (2, *GRID.shape)


def test_passes_conformance_and_check_command(third_party_plugin, capsys):
    registry = third_party_plugin.registry()
    assert [(i.name, i.distribution, i.version) for i in registry.entries()] == [("acme", "acme-bev", "1.2.3")]
    check_plugin("bev_models", "acme", registry=registry)

    import argparse

    from vrkit.cli import plugins as plugins_cli

    parser = argparse.ArgumentParser()
    plugins_cli.add_parser(parser.add_subparsers())
    assert plugins_cli.run(parser.parse_args(["plugins", "--check", "--json"]), registry=registry) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert (row["name"], row["status"], row["check"]) == ("acme", "ok", "pass")
