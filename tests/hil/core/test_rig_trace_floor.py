"""The rig picks the boxes learners' trace update by core: sparse under fast, dense under reference."""

from __future__ import annotations

import numpy as np
import pytest

from hil.config.learner import ASEACEConfig, SRVBoxesConfig
from hil.core import numerics
from hil.core.rig import SPARSE_TRACE_FLOOR, build_learner
from learners.base import UNDERFLOW


@pytest.mark.parametrize("cfg", [SRVBoxesConfig(), ASEACEConfig()], ids=lambda c: c.kind)
def test_fast_core_builds_sparse_traces_and_reference_dense(cfg: SRVBoxesConfig | ASEACEConfig) -> None:
    assert SPARSE_TRACE_FLOOR == UNDERFLOW  # the dense flush's threshold: bit-identical results
    with numerics.selected("fast"):
        fast = build_learner(cfg, np.random.default_rng(0))
    with numerics.selected("reference"):
        reference = build_learner(cfg, np.random.default_rng(0))
    assert fast.trace_floor == SPARSE_TRACE_FLOOR  # type: ignore[attr-defined]
    assert reference.trace_floor == 0.0  # type: ignore[attr-defined]
    assert fast.state_dict()["hyper"].keys() == reference.state_dict()["hyper"].keys()
