"""state_dict / load_state_dict of every learner: round trip, copies, and refusals."""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np
import pytest

from learners.actor_critic import SRVBoxesActorCritic
from learners.ase_ace import ASEACE
from learners.base import Learner, LearnerStateError
from learners.boxes import Boxes
from learners.srv import SRVUnit


def _boxes() -> Boxes:
    return Boxes([(-1.0, 1.0), (-2.0, 2.0)], [3, 4])


def _srv(seed: int = 0) -> SRVUnit:
    return SRVUnit(3, np.random.default_rng(seed), alpha=0.2, beta=0.3, r_max=1.5)


def _srv_boxes(seed: int = 0) -> SRVBoxesActorCritic:
    return SRVBoxesActorCritic(
        _boxes(),
        np.random.default_rng(seed),
        alpha=0.11,
        beta=0.22,
        gamma=0.93,
        lambda_actor=0.61,
        lambda_critic=0.71,
        sigma_scale=1.5,
        sigma_min=0.05,
        sigma_max=3.0,
        mean_limit=2.0,
    )


def _ase(seed: int = 0) -> ASEACE:
    return ASEACE(
        _boxes(),
        np.random.default_rng(seed),
        alpha=900.0,
        beta=0.4,
        delta=0.85,
        gamma=0.92,
        lambda_=0.75,
        noise_sigma=0.02,
        action_magnitude=3.5,
    )


CASES: dict[str, tuple[Callable[..., Learner], str, set[str], dict[str, object]]] = {
    "srv": (_srv, "srv", {"theta", "phi"}, {"alpha": 0.2, "beta": 0.3, "r_max": 1.5}),
    "srv-boxes": (
        _srv_boxes,
        "srv-boxes",
        {"theta", "critic"},
        {
            "alpha": 0.11,
            "beta": 0.22,
            "gamma": 0.93,
            "lambda_actor": 0.61,
            "lambda_critic": 0.71,
            "sigma_scale": 1.5,
            "sigma_min": 0.05,
            "sigma_max": 3.0,
            "mean_limit": 2.0,
        },
    ),
    "ase-ace": (
        _ase,
        "ase-ace",
        {"w", "v"},
        {
            "alpha": 900.0,
            "beta": 0.4,
            "delta": 0.85,
            "gamma": 0.92,
            "lambda": 0.75,
            "noise_sigma": 0.02,
            "action_magnitude": 3.5,
        },
    ),
}
NAMES = list(CASES)


def _trained(name: str) -> Learner:
    """A learner whose arrays hold distinct non-zero values."""
    learner = CASES[name][0]()
    fill = np.random.default_rng(99)
    for arr in learner.parameters().values():
        arr[...] = fill.uniform(-0.9, -0.1, size=arr.shape)
    return learner


@pytest.mark.parametrize("name", NAMES)
def test_parameters_are_views_of_the_learned_arrays(name: str) -> None:
    learner = CASES[name][0]()
    for arr in learner.parameters().values():
        arr[...] = 0.5
    again = learner.parameters()
    for arr in again.values():
        assert np.all(arr == 0.5)


@pytest.mark.parametrize("name", NAMES)
def test_state_dict_layout(name: str) -> None:
    _, kind, arrays, hyper = CASES[name]
    learner = _trained(name)
    state = learner.state_dict()
    assert state["kind"] == kind
    assert state["version"] == 1
    assert set(state["arrays"]) == arrays
    for key, value in hyper.items():
        assert state["hyper"][key] == value, key
    for key, arr in learner.parameters().items():
        assert np.array_equal(state["arrays"][key], arr)
        assert not np.shares_memory(state["arrays"][key], arr)


def test_boxes_learners_record_their_boxes_in_hyper() -> None:
    for learner in (_srv_boxes(), _ase()):
        hyper = learner.state_dict()["hyper"]
        assert np.array_equal(hyper["ranges"], [[-1.0, 1.0], [-2.0, 2.0]])
        assert np.array_equal(hyper["segments"], [3, 4])


@pytest.mark.parametrize("name", NAMES)
def test_state_dict_is_a_copy(name: str) -> None:
    learner = _trained(name)
    state = learner.state_dict()
    saved = {k: v.copy() for k, v in state["arrays"].items()}
    for arr in learner.parameters().values():
        arr[...] = 7.0
    for key, value in state["arrays"].items():
        assert np.array_equal(value, saved[key])


@pytest.mark.parametrize("name", NAMES)
def test_round_trip_restores_arrays_as_copies(name: str) -> None:
    source = _trained(name)
    state = source.state_dict()
    target = CASES[name][0](seed=5)
    target.load_state_dict(state)
    for key, arr in target.parameters().items():
        assert np.array_equal(arr, source.parameters()[key])
        assert not np.shares_memory(arr, state["arrays"][key])
    # changing the state afterwards does not reach into the learner
    for value in state["arrays"].values():
        value[...] = 123.0
    for key, arr in target.parameters().items():
        assert np.array_equal(arr, source.parameters()[key])


@pytest.mark.parametrize("name", NAMES)
def test_round_trip_gives_the_same_actions(name: str) -> None:
    source = _trained(name)
    target = CASES[name][0](seed=0)
    target.load_state_dict(source.state_dict())
    if name == "srv":
        xs = [np.array([0.1, -0.5, 0.3]), np.array([-0.7, 1.2, 0.0]), np.array([0.9, 1.9, 0.5])]
    else:
        xs = [np.array([0.1, -0.5]), np.array([-0.7, 1.2]), np.array([0.9, 1.9])]
    for x in xs:
        a, b = source.act(x), target.act(x)
        assert np.array_equal(a, b)
        source.learn(-0.5, x, False)
        target.learn(-0.5, x, False)
    for key, arr in target.parameters().items():
        assert np.array_equal(arr, source.parameters()[key])


def test_srv_boxes_round_trips_its_update_counter() -> None:
    source = _srv_boxes()
    x = np.array([0.0, 0.0])
    for _ in range(3):
        source.act(x)
        source.learn(0.0, x, False)
    state = source.state_dict()
    assert state["extra"] == {"updates": 3}
    target = _srv_boxes()
    target.load_state_dict(state)
    assert target.updates == 3


def test_load_ends_the_episode() -> None:
    learner = _srv_boxes()
    learner.critic[:] = -0.5
    state = learner.state_dict()
    x = np.array([0.0, 0.0])
    learner.act(x)
    assert np.any(learner.actor_trace != 0.0)
    learner.load_state_dict(state)
    assert np.all(learner.actor_trace == 0.0)
    assert np.all(learner.critic_trace == 0.0)
    learner.learn(-1.0, x, True)  # the act before the load is forgotten
    assert np.array_equal(learner.critic, state["arrays"]["critic"])


@pytest.mark.parametrize(("name", "other"), [(a, b) for a in NAMES for b in NAMES if a != b])
def test_state_of_another_kind_is_refused(name: str, other: str) -> None:
    learner = CASES[name][0]()
    before = {k: v.copy() for k, v in learner.parameters().items()}
    with pytest.raises(LearnerStateError):
        learner.load_state_dict(_trained(other).state_dict())
    for key, arr in learner.parameters().items():
        assert np.array_equal(arr, before[key])


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("version", [0, 2, None, "1"])
def test_state_of_another_version_is_refused(name: str, version: object) -> None:
    state = _trained(name).state_dict()
    state["version"] = version
    with pytest.raises(LearnerStateError):
        CASES[name][0]().load_state_dict(state)


@pytest.mark.parametrize("name", NAMES)
def test_state_with_a_wrong_array_shape_is_refused(name: str) -> None:
    state = _trained(name).state_dict()
    key = sorted(state["arrays"])[0]
    state["arrays"][key] = np.zeros(state["arrays"][key].size + 1)
    with pytest.raises(LearnerStateError):
        CASES[name][0]().load_state_dict(state)


@pytest.mark.parametrize("name", NAMES)
def test_state_with_missing_or_extra_arrays_is_refused(name: str) -> None:
    state = _trained(name).state_dict()
    missing = copy.deepcopy(state)
    del missing["arrays"][sorted(missing["arrays"])[0]]
    with pytest.raises(LearnerStateError):
        CASES[name][0]().load_state_dict(missing)
    extra = copy.deepcopy(state)
    extra["arrays"]["bogus"] = np.zeros(3)
    with pytest.raises(LearnerStateError):
        CASES[name][0]().load_state_dict(extra)


def test_learner_state_error_is_a_value_error() -> None:
    assert issubclass(LearnerStateError, ValueError)


def test_state_learned_on_other_boxes_is_refused_even_with_equal_size() -> None:
    ranges = [(-1.0, 1.0)] * 4
    a = SRVBoxesActorCritic(Boxes(ranges, [5, 6, 3, 2]), np.random.default_rng(0))
    b = SRVBoxesActorCritic(Boxes(ranges, [6, 5, 3, 2]), np.random.default_rng(0))
    a.theta[:] = 1.0
    with pytest.raises(LearnerStateError, match="segments"):
        b.load_state_dict(a.state_dict())
    assert not b.theta.any()


def test_failed_load_changes_nothing() -> None:
    learner = SRVBoxesActorCritic(Boxes([(-1.0, 1.0)] * 4, [5, 6, 3, 2]), np.random.default_rng(0))
    state = learner.state_dict()
    state["arrays"]["theta"] = np.ones(180)
    state["arrays"]["critic"] = np.ones(7)  # wrong shape: the whole load must be refused
    with pytest.raises(LearnerStateError):
        learner.load_state_dict(state)
    assert not learner.theta.any()
