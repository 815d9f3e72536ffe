"""The rig builds the boxes learners with sparse traces under both cores: one step, interpreted
by the reference core and compiled by the fast one."""

from __future__ import annotations

import numpy as np
import pytest

from hil.config.learner import ASEACEConfig, SRVBoxesConfig
from hil.core import numerics
from hil.core.rig import SPARSE_TRACE_FLOOR, build_learner
from learners import traces
from learners.base import UNDERFLOW


@pytest.mark.parametrize("cfg", [SRVBoxesConfig(), ASEACEConfig()], ids=lambda c: c.kind)
def test_both_cores_build_the_same_sparse_step(cfg: SRVBoxesConfig | ASEACEConfig) -> None:
    assert SPARSE_TRACE_FLOOR == UNDERFLOW  # the dense flush's threshold: bit-identical results
    with numerics.selected("fast"):
        fast = build_learner(cfg, np.random.default_rng(0))
    with numerics.selected("reference"):
        reference = build_learner(cfg, np.random.default_rng(0))
    for learner in (fast, reference):
        assert learner.trace_floor == SPARSE_TRACE_FLOOR  # type: ignore[attr-defined]
    assert reference._sparse._kernel is traces.sparse_step  # type: ignore[attr-defined]  # interpreted
    assert fast._sparse._kernel is not traces.sparse_step  # type: ignore[attr-defined]  # compiled
    assert fast.state_dict()["hyper"].keys() == reference.state_dict()["hyper"].keys()
