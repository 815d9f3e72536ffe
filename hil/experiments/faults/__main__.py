"""``python -m hil.experiments.faults ...``: the same as ``hil experiment faults ...``."""

from hil.experiments.faults import main

raise SystemExit(main())
