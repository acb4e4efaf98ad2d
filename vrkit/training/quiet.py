"""Lightning's banners and known-harmless warnings, kept out of vrkit's output.

Every ``lightning.Trainer`` prints "GPU available: ...", "TPU available: ...", a cloud-logging
tip and "`Trainer.fit` stopped", and ``fit`` warns that the task's ``validation_step`` has no
validation loader (the runner evaluates in its own stages, on purpose). Five trainings of a
recipe were 35 such lines between the runner's own. Real warnings still show.

Lightning also catches Ctrl-C inside ``fit``: it logs a notice (silenced here), ignores SIGINT
from then on and calls ``sys.exit(1)``. Inside :func:`quiet_lightning` that exit is turned back
into the ``KeyboardInterrupt`` it was, so the CLI says ``vrkit: interrupted`` and exits 130.
"""

from __future__ import annotations

import logging
import signal
import warnings
from contextlib import contextmanager
from typing import Iterator

_LOGGERS = ("lightning", "lightning.pytorch", "lightning.fabric", "pytorch_lightning")
#: Warnings that say nothing about the user's recipe (regular expressions on the message start).
HARMLESS = (
    r"You defined a `validation_step` but have no `val_dataloader`",  # the runner evaluates in its own stages
    r"`isinstance\(treespec, LeafSpec\)` is deprecated",  # Lightning's own use of a torch API
)


@contextmanager
def quiet_lightning(all_warnings: bool = False) -> Iterator[None]:
    """Lightning's info lines off; the :data:`HARMLESS` warnings (or, with ``all_warnings``, every warning) ignored."""
    try:  # Lightning sets its loggers' levels when first imported: import it before quieting them
        import lightning.pytorch  # noqa: F401
    except ImportError:
        pass
    levels = {name: logging.getLogger(name).level for name in _LOGGERS}
    sigint = signal.getsignal(signal.SIGINT)
    with warnings.catch_warnings():
        if all_warnings:
            warnings.simplefilter("ignore")
        for message in HARMLESS:
            warnings.filterwarnings("ignore", message=message)
        for name in _LOGGERS:
            logging.getLogger(name).setLevel(logging.WARNING if not all_warnings else logging.ERROR)
        try:
            yield
        except SystemExit as err:
            # Lightning's exit from inside its ``except KeyboardInterrupt`` carries it as context.
            if not isinstance(err.__context__, KeyboardInterrupt):
                raise
            _restore_sigint(sigint)  # Lightning left it ignored: a second Ctrl-C must still stop the run
            raise KeyboardInterrupt from None
        finally:
            for name, level in levels.items():
                logging.getLogger(name).setLevel(level)


def _restore_sigint(handler) -> None:
    try:
        signal.signal(signal.SIGINT, handler if handler is not None else signal.default_int_handler)
    except ValueError:  # not the main thread, where Lightning could not have changed it either
        pass
