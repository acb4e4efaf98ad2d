"""``python -m vrkit.runner.ddp_job JOB``: one rank of a training stage (see :mod:`vrkit.runner.ddp`).

A module of its own, which ``vrkit.runner`` does not import, so that ``-m`` runs it fresh: Lightning
runs this same command line again for each of the stage's other local ranks.
"""

import sys

from vrkit.runner.ddp import main

if __name__ == "__main__":
    sys.exit(main())
