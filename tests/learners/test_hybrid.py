"""The hybrid of seed 001 section 7: OK spells become training data, the SLN retrains in another
process, and the 5 % rule copies its weights into the ASN."""

from __future__ import annotations

import os

import numpy as np
import pytest

from learners.fuzzy import NeurofuzzyNetwork
from learners.hybrid import Hybrid, retrain


def make(deterministic: bool = True, apply_after: int = 5) -> Hybrid:
    rng = np.random.default_rng(0)
    net = NeurofuzzyNetwork(rng=np.random.default_rng(1))
    inputs = np.column_stack([np.zeros(200), np.linspace(0, 2000, 200)])
    targets = np.linspace(3.0, 0.0, 200)
    return Hybrid(
        net, rng, dataset=(inputs, targets), keep_ok_s=0.1, max_epochs=3,
        deterministic=deterministic, apply_after_steps=apply_after,
    )  # fmt: skip


def test_ok_spell_of_keep_ok_s_joins_the_set_and_retraining_overwrites_within_5_percent() -> None:
    h = make()
    try:
        x = np.array([0.0, 1000.0])
        for k in range(6):  # the 6th tick of 17 ms in OK reaches keep_ok_s = 0.1 s
            h.act(x)
            h.learn(1.0, x, False)
            h.observe("ok", (k + 1) * 0.017)
        assert h.samples_added > 0 and h.background_busy()
        sln_before = h.sln_w.copy()
        for _ in range(4):
            h.act(x)
            h.learn(1.0, x, False)
        assert h.retrainings == 0  # deterministic: applied exactly apply_after_steps after the start
        h.act(x)
        h.learn(1.0, x, False)
        assert h.retrainings == 1
        assert not np.array_equal(h.sln_w, sln_before)  # the SLN was trained on the new set
        assert h.overwritten == h.events[0]["overwritten"]
        assert int(np.sum(h.asn.w == h.sln_w)) >= h.overwritten  # the overwritten ones are equal now
    finally:
        h.close()
    assert h._worker is None


def test_leaving_ok_before_keep_ok_s_adds_nothing() -> None:
    h = make()
    try:
        x = np.array([0.0, 1000.0])
        for k in range(3):
            h.act(x)
            h.learn(1.0, x, False)
            h.observe("ok", (k + 1) * 0.017)
        h.observe("slipping", 0.0)
        for k in range(3):
            h.act(x)
            h.learn(1.0, x, False)
            h.observe("ok", (k + 1) * 0.017)
        assert h.samples_added == 0 and not h.background_busy()
    finally:
        h.close()


def test_retrain_runs_in_another_process() -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    net = NeurofuzzyNetwork(rng=np.random.default_rng(2))
    structure = {
        "slip_centres": net.slip_centres, "force_centres": net.force_centres,
        "output_centres": net.output_centres, "output_width": net.output_width,
    }  # fmt: skip
    inputs = np.column_stack([np.zeros(50), np.linspace(0, 2000, 50)])
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        pid = pool.submit(os.getpid).result(timeout=60)
        w, epochs, criterion = pool.submit(
            retrain, net.w.copy(), structure, inputs, np.full(50, 1.5), 0.5, 0.5, 2, 0
        ).result(timeout=60)
    assert pid != os.getpid()
    assert 1 <= epochs <= 2 and np.isfinite(criterion) and w.shape == net.w.shape


def test_the_hybrid_and_its_background_sln_run_the_same_under_both_cores() -> None:
    from learners import jit

    if not jit.available():
        pytest.skip("numba cannot compile here")
    states = []
    for fast in (False, True):
        rng = np.random.default_rng(0)
        net = NeurofuzzyNetwork(rng=np.random.default_rng(1), fast=fast)
        inputs = np.column_stack([np.linspace(0, 60, 300), np.linspace(0, 2000, 300)])
        h = Hybrid(
            net, rng, dataset=(inputs, np.linspace(3.0, 0.0, 300)), keep_ok_s=0.1, max_epochs=3,
            deterministic=True, apply_after_steps=5, fast=fast,
        )  # fmt: skip
        try:
            x = np.array([5.0, 1000.0])
            for k in range(40):
                h.act(x)
                h.learn(0.5 if k % 9 else -1.0, x + k, k % 9 == 0)
                h.observe("ok", (k % 9 + 1) * 0.017)
            assert h.retrainings >= 1
            states.append(h.state_dict())
        finally:
            h.close()
    for name, value in states[0]["arrays"].items():
        assert np.array_equal(states[1]["arrays"][name], value), name
