"""Tests for hil.core.safety: the supervisor's envelope as properties over arbitrary inputs, the latched
e-stop, staleness, plausibility and the trip accounting."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.config import SafetyConfig
from hil.core.backend import Reading
from hil.core.filters import State
from hil.core.safety import SAFE, TRIP_KINDS, Decision, SafetySupervisor

PERIOD_S = 0.05
BUMPER_DEG = SafetyConfig().bumper_deg
SAFE_KINDS = {"estop", "nonfinite_action", "stale", "implausible", "nonfinite_state"}


def make_state(
    *,
    angle: float = 0.0,
    position: float = 0.0,
    pos_reading: float | None = None,
    ang_reading: float | None = None,
    frame_age_s: float = 0.0,
    t: float = 0.0,
) -> State:
    reading = Reading(
        t,
        np.array(
            [
                position if pos_reading is None else pos_reading,
                angle if ang_reading is None else ang_reading,
                0.0,
                0.0,
            ]
        ),
        frame_age_s,
    )
    return State(t, x=np.array([position, 0.0, angle, 0.0]), variance=np.zeros(4), reading=reading)


GOOD = make_state()


def supervisor(**overrides: Any) -> SafetySupervisor:
    return SafetySupervisor(dataclasses.replace(SafetyConfig(), **overrides), PERIOD_S)


# ---------------------------------------------------------------------- strategies

any_float = st.floats(allow_nan=True, allow_infinity=True)
near_bumper = st.sampled_from(
    [math.radians(d) for d in (19.5, 19.49, 19.51, 20.0, 21.0, -19.5, -19.49, -19.51, -20.0, -21.0)]
)
angles = st.one_of(st.floats(-0.5, 0.5), near_bumper, any_float)
positions = st.one_of(st.floats(-0.3, 0.3), any_float)
frame_ages = st.one_of(st.sampled_from([0.0, 0.15, 0.1500001, 1.0, math.inf, math.nan]), st.floats(0.0, 0.3))
requests = st.one_of(st.floats(-30.0, 30.0), any_float, st.sampled_from([1e308, -1e308, 10.0, -10.0]))


@st.composite
def states(draw: st.DrawFn) -> State:
    angle = draw(angles)
    position = draw(positions)
    readings_like_estimate = draw(st.booleans())
    return make_state(
        angle=angle,
        position=position,
        pos_reading=None if readings_like_estimate else draw(positions),
        ang_reading=None if readings_like_estimate else draw(angles),
        frame_age_s=draw(frame_ages),
    )


def ops(voltage_limit_V: float) -> st.SearchStrategy[list[tuple[Any, ...]]]:
    check = st.tuples(st.just("check"), requests, states())
    # What the recovery writes stays inside the supervisor's voltage limit (see the xfail below).
    noted = st.tuples(st.just("note"), st.floats(-voltage_limit_V, voltage_limit_V))
    other = st.sampled_from([("estop",), ("clear",)])
    return st.lists(st.one_of(check, check, check, noted, other), min_size=1, max_size=40)


configs = st.builds(
    lambda limit, slew, margin, ticks: dataclasses.replace(
        SafetyConfig(),
        voltage_limit_V=limit,
        slew_V_per_s=slew,
        bumper_margin_deg=margin,
        implausible_trip_ticks=ticks,
    ),
    st.sampled_from([10.0, 4.0, 0.5, 0.0]),
    st.sampled_from([400.0, 40.0, 1.0]),
    st.sampled_from([0.5, 0.0, 2.0]),
    st.integers(1, 4),
)


def run_ops(
    sup: SafetySupervisor, sequence: list[tuple[Any, ...]]
) -> list[tuple[float, State, Decision, float]]:
    """Apply ``sequence``; returns (request, state, decision, last written before it) per check."""
    out = []
    last = 0.0
    for op in sequence:
        if op[0] == "check":
            d = sup.check(op[1], op[2])
            out.append((op[1], op[2], d, last))
            last = d.command_V
        elif op[0] == "note":
            sup.note_written(op[1])
            last = op[1]
        elif op[0] == "estop":
            sup.estop("test")
        else:
            sup.clear()
    return out


# ---------------------------------------------------------------------- properties


@settings(max_examples=400, deadline=None)
@given(data=st.data(), config=configs)
def test_decisions_stay_inside_the_envelope(data: st.DataObject, config: SafetyConfig) -> None:
    sequence = data.draw(ops(config.voltage_limit_V))
    sup = SafetySupervisor(config, PERIOD_S)
    max_step = config.slew_V_per_s * PERIOD_S
    expected_trips: Counter[str] = Counter()
    estopped = False
    last = 0.0
    for op in sequence:
        if op[0] == "estop":
            estopped = True
            sup.estop("test")
            continue
        if op[0] == "clear":
            estopped = False
            sup.clear()
            continue
        if op[0] == "note":
            sup.note_written(op[1])
            last = op[1]
            continue
        _, request, state = op
        d = sup.check(request, state)
        assert math.isfinite(d.command_V)
        assert abs(d.command_V) <= config.voltage_limit_V
        assert set(d.trips) <= set(TRIP_KINDS)
        expected_trips.update(d.trips)
        if d.safe:
            assert d.command_V == 0.0
            assert not d.enable
            assert len(d.trips) == 1
            assert d.trips[0] in SAFE_KINDS
        else:
            # The slew limit holds against what was last written (0 after a safe command), except
            # for the bumper cut-off: dropping the push to 0 V is always allowed, like the safe command.
            if "bumper" in d.trips:
                assert d.command_V == 0.0
            else:
                assert abs(d.command_V - last) <= max_step * (1 + 1e-12) + 1e-12
            assert not set(d.trips) & SAFE_KINDS
        if estopped:
            assert d.trips == ("estop",)
        elif not math.isfinite(request):
            assert d.trips == ("nonfinite_action",)
        elif state.reading.frame_age_s > config.stale_after_s:
            assert d.trips == ("stale",)
        if not d.safe and abs(request) <= config.voltage_limit_V and "bumper" not in d.trips:
            # Inside the limit and off the bumpers, only the slew limit may change a request.
            assert d.command_V == request or "slew" in d.trips
        last = d.command_V
    assert sup.trips == expected_trips


@settings(max_examples=300, deadline=None)
@given(data=st.data(), margin=st.sampled_from([0.5, 0.0, 2.0]), limit=st.sampled_from([10.0, 3.0]))
def test_no_command_pushes_into_a_bumper_the_beam_rests_on(
    data: st.DataObject, margin: float, limit: float
) -> None:
    # The default slew (20 V per tick) exceeds 2 x the limit, so slewing can never re-introduce a push
    # that the bumper rule removed (for tighter slew limits see the xfail below).
    config = dataclasses.replace(SafetyConfig(), bumper_margin_deg=margin, voltage_limit_V=limit)
    sup = SafetySupervisor(config, PERIOD_S)
    edge = math.radians(BUMPER_DEG - margin)
    for request, state, d, _ in run_ops(sup, data.draw(ops(limit))):
        angle = state.x[2]
        if angle >= edge:
            assert d.command_V <= 0.0
        if angle <= -edge:
            assert d.command_V >= 0.0
        if not d.safe and math.isfinite(request) and request > 0 and angle >= edge:
            assert "bumper" in d.trips


def test_tight_slew_never_pushes_into_a_bumper() -> None:
    sup = supervisor(slew_V_per_s=40.0)  # 2 V per tick
    for _ in range(5):
        d = sup.check(10.0, GOOD)
    assert d.command_V == 10.0
    at_bumper = make_state(angle=math.radians(20.0))
    d = sup.check(10.0, at_bumper)
    assert "bumper" in d.trips
    assert d.command_V <= 0.0


def test_noted_command_beyond_limit_never_leaks_through() -> None:
    sup = supervisor(voltage_limit_V=3.0, slew_V_per_s=40.0)
    sup.note_written(12.0)
    d = sup.check(0.0, GOOD)
    assert abs(d.command_V) <= 3.0


def test_nan_frame_age_is_stale() -> None:
    d = supervisor().check(1.0, make_state(frame_age_s=math.nan))
    assert d == Decision(0.0, False, ("stale",))


# ---------------------------------------------------------------------- e-stop


def test_estop_latches_until_clear() -> None:
    sup = supervisor()
    assert not sup.estopped
    assert sup.check(2.0, GOOD) == Decision(2.0, True)
    sup.estop("operator")
    assert sup.estopped
    assert sup.estop_reason == "operator"
    sup.estop("second")  # the first reason is kept
    assert sup.estop_reason == "operator"
    for _ in range(5):
        assert sup.check(2.0, GOOD) == Decision(0.0, False, ("estop",))
    assert sup.clear() is True
    assert sup.clear() is False
    assert not sup.estopped
    assert sup.estop_reason is None
    d = sup.check(2.0, GOOD)
    assert d.enable
    assert d.command_V == 2.0
    assert sup.trips["estop"] == 5


def test_estop_takes_precedence_over_everything() -> None:
    sup = supervisor()
    sup.estop()
    bad = make_state(angle=math.nan, pos_reading=math.nan, frame_age_s=5.0)
    assert sup.check(math.nan, bad).trips == ("estop",)
    assert sup.trips == Counter({"estop": 1})


def test_safe_constant() -> None:
    assert SAFE.safe
    assert SAFE.command_V == 0.0
    assert not SAFE.enable


# ---------------------------------------------------------------------- staleness, plausibility, NaN


def test_stale_frame_gives_safe() -> None:
    sup = supervisor()
    assert sup.check(1.0, make_state(frame_age_s=0.15)).enable  # exactly the limit is still fresh
    d = sup.check(1.0, make_state(frame_age_s=0.151))
    assert d == Decision(0.0, False, ("stale",))
    assert sup.check(1.0, make_state(frame_age_s=math.inf)).trips == ("stale",)
    assert sup.trips["stale"] == 2


@pytest.mark.parametrize(
    "bad",
    [
        {"pos_reading": math.nan},
        {"ang_reading": math.nan},
        {"pos_reading": 0.26},
        {"pos_reading": -0.26},
        {"ang_reading": math.radians(26.0)},
        {"ang_reading": -math.radians(26.0)},
        {"pos_reading": math.inf},
    ],
)
def test_implausible_readings_trip_after_consecutive_ticks(bad: dict[str, float]) -> None:
    sup = supervisor(implausible_trip_ticks=3)
    implausible = make_state(**bad)
    for _ in range(2):  # a single bad sample is bridged by the filter
        d = sup.check(1.0, implausible)
        assert d.enable
        assert d.command_V == 1.0
    d = sup.check(1.0, implausible)
    assert d == Decision(0.0, False, ("implausible",))
    d = sup.check(1.0, implausible)
    assert d.trips == ("implausible",)
    # A plausible tick resets the count.
    assert sup.check(1.0, GOOD).enable
    assert sup.check(1.0, implausible).enable
    assert sup.check(1.0, implausible).enable
    assert not sup.check(1.0, implausible).enable
    assert sup.trips["implausible"] == 3


def test_plausible_edges_do_not_trip() -> None:
    sup = supervisor(implausible_trip_ticks=1)
    edge = make_state(pos_reading=0.25, ang_reading=math.radians(25.0) - 1e-9)
    assert sup.check(0.5, edge).enable


def test_nonfinite_request_gives_safe() -> None:
    sup = supervisor()
    for request in (math.nan, math.inf, -math.inf):
        assert sup.check(request, GOOD) == Decision(0.0, False, ("nonfinite_action",))
    assert sup.trips["nonfinite_action"] == 3


@pytest.mark.parametrize("which", ["angle", "position"])
def test_nonfinite_state_gives_safe(which: str) -> None:
    sup = supervisor()
    kwargs = {which: math.nan, "pos_reading": 0.0, "ang_reading": 0.0}
    assert sup.check(1.0, make_state(**kwargs)) == Decision(0.0, False, ("nonfinite_state",))


# ---------------------------------------------------------------------- limits


def test_clamp_and_slew() -> None:
    sup = supervisor(voltage_limit_V=5.0, slew_V_per_s=40.0)  # 2 V per tick
    d = sup.check(100.0, GOOD)
    assert d == Decision(2.0, True, ("clamp", "slew"))
    assert sup.check(3.0, GOOD) == Decision(3.0, True)
    assert sup.check(-5.0, GOOD) == Decision(1.0, True, ("slew",))
    # A safe command drops to 0 at once, and the ramp restarts from 0.
    assert sup.check(math.nan, GOOD).safe
    assert sup.check(5.0, GOOD) == Decision(2.0, True, ("slew",))
    assert sup.trips == Counter({"clamp": 1, "slew": 3, "nonfinite_action": 1})


def test_bumper_blocks_only_the_push_into_it() -> None:
    sup = supervisor()
    edge = math.radians(BUMPER_DEG - SafetyConfig().bumper_margin_deg)
    assert sup.check(3.0, make_state(angle=edge)) == Decision(0.0, True, ("bumper",))
    assert sup.check(-3.0, make_state(angle=edge)) == Decision(-3.0, True)  # pulling away is fine
    assert sup.check(-3.0, make_state(angle=-edge)) == Decision(0.0, True, ("bumper",))
    assert sup.check(3.0, make_state(angle=-edge)) == Decision(3.0, True)
    assert sup.check(3.0, make_state(angle=edge - 1e-6)) == Decision(3.0, True)
    assert sup.trips["bumper"] == 2


def test_note_written_is_the_slew_reference() -> None:
    sup = supervisor(slew_V_per_s=40.0)
    sup.note_written(4.0)
    assert sup.check(-4.0, GOOD) == Decision(2.0, True, ("slew",))
