"""The public API surface: every advertised name resolves, and importing vrkit stays cheap."""

import subprocess
import sys

import vrkit


def test_every_public_name_resolves():
    for name in vrkit.__all__:
        assert getattr(vrkit, name) is not None, name


def test_import_vrkit_does_not_import_torch():
    code = "import sys, vrkit, vrkit.errors, vrkit.cli.main; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
