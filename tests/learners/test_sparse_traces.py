"""Sparse eligibility traces (learners/traces.py) against the dense reference update.

The SRV actor-critic and the ASE/ACE run the same long state sequence (an Ornstein-Uhlenbeck
wander over the seed-000 boxes, failures when the position leaves its range) with
``trace_floor=0`` (dense) and ``trace_floor>0`` (sparse); actions and learned arrays are compared.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from learners.actor_critic import SRVBoxesActorCritic
from learners.ase_ace import ASEACE
from learners.base import UNDERFLOW, Learner
from learners.boxes import Boxes
from learners.traces import SparseTraces, sparse_step

RANGES = ((-0.19, 0.19), (-0.3, 0.3), (-0.105, 0.105), (-1.0, 1.0))
SEGMENTS = (5, 6, 3, 2)
Make = Callable[[Boxes, float], Learner]


def _srv(boxes: Boxes, floor: float) -> Learner:
    return SRVBoxesActorCritic(boxes, np.random.default_rng(7), trace_floor=floor)


def _srv_limited(boxes: Boxes, floor: float) -> Learner:
    # sigma_min > 0 searches everywhere, so theta moves far enough for mean_limit to clip it.
    return SRVBoxesActorCritic(
        boxes, np.random.default_rng(7), sigma_min=0.3, mean_limit=0.05, trace_floor=floor
    )


def _ase(boxes: Boxes, floor: float) -> Learner:
    return ASEACE(boxes, np.random.default_rng(7), trace_floor=floor)


MAKERS = {"srv": _srv, "srv-limited": _srv_limited, "ase-ace": _ase}


def stream(n: int, seed: int, bound: float = np.inf) -> list[tuple[np.ndarray, bool]]:
    """n (state, failure) pairs; ``bound`` keeps every input within that fraction of its range."""
    rng = np.random.default_rng(seed)
    half = np.array([hi for _, hi in RANGES])
    step = np.array([0.1, 0.1, 0.1, 0.1])
    x = np.zeros(4)
    out = []
    for _ in range(n):
        x = np.clip(0.98 * x + step * rng.standard_normal(4), -bound, bound)
        failure = bool(abs(x[0]) > 1.0)
        out.append((x * half, failure))
        if failure:
            x = rng.uniform(-0.5, 0.5, 4)
    return out


def run(learner: Learner, data: list[tuple[np.ndarray, bool]]) -> np.ndarray:
    """The learner's actions over ``data`` (reinforcement -1 on a failure, else 0)."""
    actions = []
    x = data[0][0]
    for x_next, failure in data[1:]:
        actions.append(float(learner.act(x)[0]))
        learner.learn(-1.0 if failure else 0.0, x_next, failure)
        x = x_next
    return np.array(actions)


def _max_diff(a: Learner, b: Learner) -> float:
    sa, sb = a.state_dict()["arrays"], b.state_dict()["arrays"]
    assert set(sa) == set(sb)
    return max(float(np.max(np.abs(sa[k] - sb[k]))) for k in sa)


@pytest.mark.parametrize("name", sorted(MAKERS))
def test_sparse_at_the_underflow_floor_is_bit_identical_to_dense(name: str) -> None:
    data = stream(20_000, seed=1)
    assert sum(f for _, f in data) >= 3  # failures happen: episodes end and traces are cleared
    make = MAKERS[name]
    dense, sparse = make(Boxes(RANGES, SEGMENTS), 0.0), make(Boxes(RANGES, SEGMENTS), UNDERFLOW)
    np.testing.assert_array_equal(run(dense, data), run(sparse, data))
    assert _max_diff(dense, sparse) == 0.0
    # and the traces themselves, which the state_dict does not hold
    np.testing.assert_array_equal(dense._traces, sparse._traces)  # type: ignore[attr-defined]
    if name == "srv-limited":
        theta = dense.parameters()["theta"]
        assert np.max(np.abs(theta)) == 0.05  # the clip was exercised


def test_a_larger_floor_stays_within_1e_9_for_ase_ace() -> None:
    # The ASE's weights are large (alpha = 1000), so a dropped tail below 1e-16 is lost in rounding.
    data = stream(20_000, seed=2)
    dense, sparse = _ase(Boxes(RANGES, SEGMENTS), 0.0), _ase(Boxes(RANGES, SEGMENTS), 1e-16)
    np.testing.assert_array_equal(run(dense, data), run(sparse, data))
    assert _max_diff(dense, sparse) < 1e-9


@pytest.mark.parametrize("name", sorted(MAKERS))
def test_checkpoints_move_between_dense_and_sparse(name: str) -> None:
    make = MAKERS[name]
    first, rest = stream(6_000, seed=3), stream(6_000, seed=4)
    for src_floor, dst_floor in ((0.0, UNDERFLOW), (UNDERFLOW, 0.0)):
        src = make(Boxes(RANGES, SEGMENTS), src_floor)
        run(src, first)
        state = src.state_dict()
        twin = make(Boxes(RANGES, SEGMENTS), src_floor)
        dst = make(Boxes(RANGES, SEGMENTS), dst_floor)
        twin.load_state_dict(state)
        dst.load_state_dict(state)
        assert {k: v.shape for k, v in dst.state_dict()["arrays"].items()} == {
            k: v.shape for k, v in state["arrays"].items()
        }
        # Same generator state for the noise: both continue from a fresh Generator of seed 7.
        np.testing.assert_array_equal(run(twin, rest), run(dst, rest))
        assert _max_diff(twin, dst) == 0.0


def test_a_loaded_theta_outside_mean_limit_is_clipped_as_the_dense_update_clips_it() -> None:
    big = _srv(Boxes(RANGES, SEGMENTS), 0.0)
    big.parameters()["theta"][:] = np.linspace(-1.0, 1.0, 180)
    big.parameters()["critic"][:] = -0.5
    state = big.state_dict()
    pair = []
    for floor in (0.0, UNDERFLOW):
        learner = SRVBoxesActorCritic(
            Boxes(RANGES, SEGMENTS), np.random.default_rng(7), mean_limit=0.2, trace_floor=floor
        )
        learner.load_state_dict(state)
        pair.append((learner, run(learner, stream(500, seed=5))))
    np.testing.assert_array_equal(pair[0][1], pair[1][1])
    assert _max_diff(pair[0][0], pair[1][0]) == 0.0
    assert np.max(np.abs(pair[1][0].parameters()["theta"])) <= 0.2


@pytest.mark.parametrize("name", ["srv", "ase-ace"])
def test_cost_is_the_visited_boxes_not_the_grid(name: str) -> None:
    # Three times each range with three times the segments: the same segment edges, 81 times the
    # boxes. States kept inside the original ranges visit the same boxes in both grids, so the
    # sparse update touches exactly as many boxes per learn in both.
    data = stream(8_000, seed=6, bound=0.99)
    small = MAKERS[name](Boxes(RANGES, SEGMENTS), UNDERFLOW)
    wide = tuple((3 * lo, 3 * hi) for lo, hi in RANGES)
    large = MAKERS[name](Boxes(wide, tuple(3 * s for s in SEGMENTS)), UNDERFLOW)
    assert large.boxes.size == 81 * small.boxes.size  # type: ignore[attr-defined]
    run(small, data)
    run(large, data)
    t_small = small._sparse.touched  # type: ignore[attr-defined]
    t_large = large._sparse.touched  # type: ignore[attr-defined]
    assert t_small == t_large
    assert 0 < t_small / len(data) < small.boxes.size  # type: ignore[attr-defined]


def test_active_set_is_exactly_the_boxes_with_a_trace() -> None:
    learner = SRVBoxesActorCritic(
        Boxes(RANGES, SEGMENTS), np.random.default_rng(7), sigma_min=0.1, trace_floor=UNDERFLOW
    )
    sparse = learner._sparse
    assert sparse is not None
    x = stream(3_000, seed=8)
    prev = x[0][0]
    for x_next, failure in x[1:]:
        learner.act(prev)
        learner.learn(-1.0 if failure else 0.0, x_next, failure)
        live = set(np.flatnonzero(np.any(learner._traces != 0.0, axis=0)).tolist())
        assert set(sparse._active[: sparse.n_active].tolist()) == live
        prev = x_next


def test_interpreted_kernel_matches_the_compiled_one() -> None:
    rng = np.random.default_rng(9)
    n = 50
    out = []
    for kernel in (sparse_step, SparseTraces(n, UNDERFLOW, fast=True)._kernel):
        weights = np.zeros((2, n))
        traces = np.abs(rng.standard_normal((2, n))) * 1e-151
        traces[:, :5] = 0.3
        member = np.ones(n, dtype=np.uint8)
        active = np.arange(n, dtype=np.int64)
        kept = kernel(
            weights, traces, np.array([[0.5], [0.5]]), np.array([[0.9], [0.8]]), active, n, member,
            -1.0, True, True, True, UNDERFLOW, 0.1,
        )  # fmt: skip
        out.append((kept, weights.copy(), traces.copy(), member.copy()))
        rng = np.random.default_rng(9)
    assert SparseTraces(n, UNDERFLOW)._kernel is sparse_step  # the reference core: interpreted
    assert out[0][0] == out[1][0] == 5
    for a, b in zip(out[0][1:], out[1][1:], strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("bad", [-1e-9, float("nan")])
def test_negative_or_nan_floor_is_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="trace_floor"):
        _srv(Boxes(RANGES, SEGMENTS), bad)
    with pytest.raises(ValueError, match="trace_floor"):
        _ase(Boxes(RANGES, SEGMENTS), bad)
