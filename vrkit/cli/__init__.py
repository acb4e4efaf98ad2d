"""The ``vrkit`` command line (see :func:`vrkit.cli.main.main`)."""
