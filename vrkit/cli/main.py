"""``vrkit`` command line: one module per sub-command, each with ``add_parser`` and ``run``."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Sequence

from vrkit.errors import VrkitError

# Sub-command -> its module in vrkit.cli; each defines add_parser(subparsers) and run(args) -> int.
COMMANDS = {"rig": "rig", "plugins": "plugins", "run": "run", "report": "report", "render": "render", "export": "export",
            "nvs-eval": "nvs_eval"}


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser; given ``argv`` naming a known sub-command, only that sub-command's module is
    imported. Several import torch, which alone takes seconds: ``vrkit plugins`` must not wait for it."""
    parser = argparse.ArgumentParser(prog="vrkit", description="Viewpoint robustness for BEV segmentation.")
    parser.add_argument("--version", action="version", version=f"vrkit {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = _command(argv)
    for name, module_name in COMMANDS.items():
        if chosen is not None and name != chosen:
            continue
        module = importlib.import_module(f"vrkit.cli.{module_name}")
        module.add_parser(sub).set_defaults(_run=module.run)
    return parser


def _command(argv: Sequence[str] | None) -> str | None:
    """The sub-command ``argv`` names when it is a known one (the top level takes no valued options)."""
    words = list(sys.argv[1:] if argv is None else argv)
    first = next((w for w in words if not w.startswith("-")), None)
    return first if first in COMMANDS else None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``vrkit`` console script. User errors print one line and exit 2; an
    operating-system error (a file in the way, a full disk) prints one line and exits 1."""
    quiet_native_libraries()
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except VrkitError as err:
        print(f"vrkit: error: {err}", file=sys.stderr)
        return err.exit_code
    except OSError as err:  # the file system refused: a path in the way, a full disk, permissions
        where = f"{err.filename}: " if err.filename else ""
        print(f"vrkit: error: {where}{err.strerror or err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("vrkit: interrupted", file=sys.stderr)
        return 130


def quiet_native_libraries() -> None:
    """Keep native libraries' own warnings off the terminal: OpenCV's ``[ WARN ] ... imread_``
    for a missing file landed in the middle of a progress bar, where vrkit's own one-line error
    says the same thing with the frame's name. Errors still show; ``OPENCV_LOG_LEVEL`` set by the
    user wins. The variable reaches worker processes too; a cv2 already imported is told directly."""
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    cv2 = sys.modules.get("cv2")
    if cv2 is not None and hasattr(cv2, "setLogLevel") and os.environ["OPENCV_LOG_LEVEL"] == "ERROR":
        cv2.setLogLevel(2)  # cv::utils::logging::LOG_LEVEL_ERROR


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vrkit")
    except PackageNotFoundError:
        return "unknown"


if __name__ == "__main__":
    sys.exit(main())
