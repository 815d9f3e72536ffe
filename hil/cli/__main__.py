"""``python -m hil.cli``: the ``hil`` console script."""

from hil.cli import entry

if __name__ == "__main__":
    entry()
