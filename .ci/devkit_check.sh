#!/usr/bin/env bash
# vrkit's nuScenes exports loaded by the official nuscenes-devkit 1.2.0, which needs numpy < 2, so it
# gets a throw-away virtualenv of its own (about 0.5 GB, removed at exit). Needs .venv (make test).
set -euo pipefail
cd "$(dirname "$0")/.."
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
export VRKIT_CACHE="$work/cache"
# 1. Boring frames: two cameras, lidar, turned ego poses.  2. The built-in world through the CLI.
.venv/bin/python tests/devkit/make_export.py "$work/boring"
.venv/bin/vrkit export nuscenes "procedural:scenes={test: 1},frames_per_scene=3,blocks=1" --split test --out "$work/town"
.venv/bin/python tests/devkit/make_export.py --existing "$work/town"
"${PYTHON:-python3}" -m venv "$work/venv"
"$work/venv/bin/python" -m pip install --quiet nuscenes-devkit==1.2.0
"$work/venv/bin/python" tests/devkit/check_devkit.py "$work/boring"
"$work/venv/bin/python" tests/devkit/check_devkit.py "$work/town"
