"""``python -m hil``: the same command line as the ``hil`` console script."""

from hil.cli import entry

entry()
