"""Property tests of hil.core.safety: no learner output and no state gets a command past the supervisor.

Hypothesis drives both supervisors (beam and gripper) with arbitrary configs (anywhere in the
ranges ``hil.config`` allows), arbitrary requests (NaN, +-inf, huge, subnormal), arbitrary states
(non-finite or implausible fields, stale or NaN frame ages, any fault names) and arbitrary
sequences of ticks, e-stops, clears and out-of-band writes (``note_written``). A reference model
kept by the test tracks what the supervisor may rely on: the last written command (the slew
reference) and the count of consecutive implausible ticks. Every :class:`~hil.core.safety.Decision`
must be finite, within the voltage limits, within one slew step of the reference (except the safe
command and the envelope cut to 0 V, which are always allowed), never push further into a bumper
or past the force limit, and be the safe command whenever a rule says so.

Deterministic: ``derandomize=True`` (the same examples every run, no example database).
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
from hypothesis import HealthCheck, event, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from hil.config import GripperSafetyConfig, SafetyConfig
from hil.core.backend import Reading
from hil.core.filters import State
from hil.core.safety import HALTING_FAULTS, TRIP_KINDS, Decision, GripperSafetySupervisor, SafetySupervisor

SETTINGS = settings(
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=150,
    stateful_step_count=40,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)

# ---------------------------------------------------------------------- strategies

SPECIAL = [
    math.nan,
    math.inf,
    -math.inf,
    0.0,
    -0.0,
    5e-324,
    -5e-324,
    2.2250738585072014e-308,
    -2.2250738585072014e-308,
    1.7976931348623157e308,
    -1.7976931348623157e308,
    1e300,
    -1e300,
]
any_float = st.one_of(st.floats(), st.sampled_from(SPECIAL), st.floats(-50.0, 50.0))
"""Any float at all, with the awkward ones and the plausible range each drawn often."""

FAULT_NAMES = [*sorted(HALTING_FAULTS), "dropout", "bus_error", "offset", "", "STALE", "link-down"]
faults = st.frozensets(st.sampled_from(FAULT_NAMES), max_size=4)
benign_faults = st.frozensets(st.sampled_from(sorted(set(FAULT_NAMES) - HALTING_FAULTS)), max_size=2)
"""Fault names a backend may report that do not stop control (``dropout``, ``bus_error``, ...)."""


def frame_ages(stale_after_s: float) -> st.SearchStrategy[float]:
    """Frame ages around the stale threshold, plus anything at all (NaN, inf, negative)."""
    return st.one_of(
        st.just(0.0),
        st.floats(0.0, stale_after_s),
        st.sampled_from([stale_after_s, math.nextafter(stale_after_s, math.inf), stale_after_s * 2]),
        any_float,
    )


def near(values: list[float]) -> st.SearchStrategy[float]:
    """Exactly at, one ulp either side of, or a little either side of each of ``values``."""
    return st.sampled_from(values).flatmap(
        lambda v: st.sampled_from(
            [v, math.nextafter(v, math.inf), math.nextafter(v, -math.inf), v * 1.01, v * 0.99, -v]
        )
    )


beam_configs = st.builds(
    SafetyConfig,
    voltage_limit_V=st.one_of(st.floats(0.0, 1000.0), st.sampled_from([0.0, 10.0, 1000.0])),
    slew_V_per_s=st.one_of(st.floats(1e-6, 1e6), st.sampled_from([5e-324, 400.0, 1e6])),
    bumper_deg=st.floats(1.0, 60.0),
    bumper_margin_deg=st.floats(0.0, 10.0),
    stale_after_s=st.floats(1e-6, 60.0),
    angle_plausible_deg=st.floats(0.0, 180.0),
    position_plausible_m=st.floats(0.0, 10.0),
    implausible_trip_ticks=st.integers(1, 4),
)
gripper_configs = st.builds(
    GripperSafetyConfig,
    voltage_min_V=st.one_of(st.floats(-100.0, 0.0), st.sampled_from([-1.5, 0.0, -100.0])),
    voltage_max_V=st.one_of(st.floats(0.0, 100.0), st.sampled_from([5.0, 0.0, 100.0])),
    slew_V_per_s=st.one_of(st.floats(1e-6, 1e6), st.sampled_from([5e-324, 600.0, 1e6])),
    force_limit_mN=st.one_of(st.floats(0.0, 1e5), st.just(2400.0)),
    stale_after_s=st.floats(1e-6, 60.0),
    implausible_trip_ticks=st.integers(1, 4),
)
periods = st.one_of(st.floats(1e-4, 10.0), st.sampled_from([0.05, 0.017]))

# ---------------------------------------------------------------------- reference model


class SupervisorModel(RuleBasedStateMachine):
    """Shared rules; subclasses build the supervisor and know their rig's envelope."""

    sup: SafetySupervisor
    lo: float
    hi: float
    max_step: float
    stale_after_s: float
    trip_ticks: int

    def __init__(self) -> None:
        super().__init__()
        self.last = 0.0  # the slew reference: what was last written, as the supervisor must see it
        self.bad_ticks = 0  # consecutive implausible ticks (every check counts)
        self.estopped = False
        self.checks = 0
        self.trips_before: Counter[str] = Counter()

    # -- what a subclass knows about its rig --------------------------------------------------------
    def state_strategy(self) -> st.SearchStrategy[State]:
        raise NotImplementedError

    def implausible(self, state: State) -> bool:
        raise NotImplementedError

    def finite_state(self, state: State) -> bool:
        raise NotImplementedError

    def check_envelope(self, command_V: float, state: State, decision: Decision) -> None:
        raise NotImplementedError

    # -- rules ------------------------------------------------------------------------------------
    @rule(data=st.data())
    def tick(self, data: st.DataObject) -> None:
        request = data.draw(st.one_of(st.floats(self.lo - 5.0, self.hi + 5.0), any_float), label="request_V")
        state = data.draw(self.state_strategy(), label="state")
        before = Counter(self.sup.trips)
        decision = self.sup.check(request, state)
        self.checks += 1
        event("trips: " + ("+".join(decision.trips) or "none"))
        self.verify(request, state, decision)
        # Every trip that shaped the command is counted once, by kind; nothing else is counted.
        assert Counter(self.sup.trips) - before == Counter(decision.trips)
        assert sum(self.sup.trips.values()) - sum(before.values()) == len(decision.trips)

    @rule(value=any_float)
    def note_written(self, value: float) -> None:
        self.sup.note_written(value)
        # The reference of the next slew step: what was written, but never beyond the limits.
        self.last = min(max(value, self.lo), self.hi) if math.isfinite(value) else 0.0

    @rule(reason=st.sampled_from(["operator", "api", "zenoh", ""]))
    def estop(self, reason: str) -> None:
        was = self.sup.estop_reason
        self.sup.estop(reason)
        assert self.sup.estopped
        # The first reason is kept: a second e-stop does not rewrite why the rig stopped.
        assert self.sup.estop_reason == (reason if was is None else was)
        self.estopped = True

    @rule()
    def clear(self) -> None:
        assert self.sup.clear() == self.estopped
        assert not self.sup.estopped
        self.estopped = False

    @invariant()
    def estop_state_matches(self) -> None:
        if hasattr(self, "sup"):
            assert self.sup.estopped == self.estopped

    # -- the properties ---------------------------------------------------------------------------
    def verify(self, request: float, state: State, d: Decision) -> None:
        cmd = d.command_V
        assert isinstance(cmd, float)
        assert math.isfinite(cmd), d
        assert self.lo <= cmd <= self.hi, (d, self.lo, self.hi)
        assert set(d.trips) <= set(TRIP_KINDS), d
        assert d.enable == (not d.safe)

        must_be_safe = self.expected_safe_kind(request, state)
        if must_be_safe is not None:
            assert d == Decision(0.0, False, (must_be_safe,)), (must_be_safe, d)
            self.last = 0.0
            return
        if not d.enable:
            # The only other road to the safe command is a non-finite state estimate.
            assert d.trips == ("nonfinite_state",), d
            assert not self.finite_state(state)
            self.last = 0.0
            return
        assert self.finite_state(state), d
        envelope_cut = "bumper" in d.trips or "force_limit" in d.trips
        if envelope_cut:
            assert cmd == 0.0, d  # cutting power is always allowed at once
        else:
            # Within one slew step of the last written command (a ulp of slack on each side for
            # the addition that computed it).
            slack = math.ulp(self.last) + math.ulp(cmd) + math.ulp(self.max_step)
            assert abs(cmd - self.last) <= self.max_step + slack, (d, self.last, self.max_step)
        assert ("clamp" in d.trips) == (request > self.hi or request < self.lo), d
        self.check_envelope(cmd, state, d)
        self.last = cmd

    def expected_safe_kind(self, request: float, state: State) -> str | None:
        """The safe-command trip the rules demand for this tick, or None; updates the model."""
        # Missing or implausible readings are counted on every tick, whatever trips first: an
        # e-stop or NaN-action tick inside a dropout must not delay the implausible trip.
        implausible = self.implausible(state)
        self.bad_ticks = self.bad_ticks + 1 if implausible else 0
        if self.estopped:
            return "estop"
        if not math.isfinite(request):
            return "nonfinite_action"
        if state.reading.faults & HALTING_FAULTS:
            return "rig"
        if not state.reading.frame_age_s <= self.stale_after_s:
            return "stale"
        if implausible and self.bad_ticks >= self.trip_ticks:
            return "implausible"
        return None


def _state(x: list[float], values: list[float], age: float, fault_names: frozenset[str]) -> State:
    reading = Reading(0.0, np.array(values, dtype=float), age, fault_names)
    return State(0.0, np.array(x, dtype=float), np.full(len(x), math.nan), reading)


class BeamSupervisorMachine(SupervisorModel):
    """The beam supervisor: +-voltage_limit_V, slew, bumpers, plausibility of position and angle."""

    @initialize(config=beam_configs, period_s=periods)
    def setup(self, config: SafetyConfig, period_s: float) -> None:
        self.config = config
        self.sup = SafetySupervisor(config, period_s)
        self.lo, self.hi = -config.voltage_limit_V, config.voltage_limit_V
        self.max_step = config.slew_V_per_s * period_s
        self.stale_after_s = config.stale_after_s
        self.trip_ticks = config.implausible_trip_ticks
        self.bumper_rad = math.radians(config.bumper_deg - config.bumper_margin_deg)
        self.angle_ok = math.radians(config.angle_plausible_deg)
        b = self.bumper_rad
        self.angles = st.one_of(near([b, -b, self.angle_ok, 0.1]), any_float)
        self.positions = st.one_of(near([config.position_plausible_m, 0.1]), any_float)

    def state_strategy(self) -> st.SearchStrategy[State]:
        c = self.config
        # A good state (plausible, fresh, no halting fault) reaches the clamp, slew and bumper
        # rules; a wild one tests the rules before them. Both equally often.
        good = st.builds(
            lambda p, a, w, age, f: _state([p, 0.0, a, w], [p, a, 0.0, 0.0], age, f),
            st.floats(-c.position_plausible_m, c.position_plausible_m),
            st.one_of(near([self.bumper_rad, -self.bumper_rad]), st.floats(-self.angle_ok, self.angle_ok)),
            any_float,
            st.floats(0.0, self.stale_after_s),
            benign_faults,
        ).filter(lambda s: not self.implausible(s))
        wild = st.builds(
            lambda p, v, a, w, rp, ra, extra, age, f: _state([p, v, a, w], [rp, ra, *extra], age, f),
            self.positions,
            any_float,
            self.angles,
            any_float,
            st.one_of(self.positions, st.just(0.0)),
            st.one_of(self.angles, st.just(0.0)),
            st.lists(st.sampled_from([0.0, 1.0, math.nan]), max_size=2),
            frame_ages(self.stale_after_s),
            st.one_of(st.just(frozenset()), faults),
        )
        return st.one_of(good, wild)

    def implausible(self, state: State) -> bool:
        pos, ang = state.reading.values[0], state.reading.values[1]
        return not (abs(pos) <= self.config.position_plausible_m and abs(ang) <= self.angle_ok)

    def finite_state(self, state: State) -> bool:
        return math.isfinite(state.x[0]) and math.isfinite(state.x[2])

    def check_envelope(self, command_V: float, state: State, decision: Decision) -> None:
        angle = state.x[2]
        if angle >= self.bumper_rad:
            assert command_V <= 0.0, (decision, angle, self.bumper_rad)  # never further into +bumper
        if angle <= -self.bumper_rad:
            assert command_V >= 0.0, (decision, angle, self.bumper_rad)


class GripperSupervisorMachine(SupervisorModel):
    """The gripper supervisor: voltage_min_V..voltage_max_V, slew, no closing at the force limit."""

    @initialize(config=gripper_configs, period_s=periods)
    def setup(self, config: GripperSafetyConfig, period_s: float) -> None:
        self.config_g = config
        self.sup = GripperSafetySupervisor(config, period_s)
        self.lo, self.hi = config.voltage_min_V, config.voltage_max_V
        self.max_step = config.slew_V_per_s * period_s
        self.stale_after_s = config.stale_after_s
        self.trip_ticks = config.implausible_trip_ticks
        self.forces = st.one_of(near([config.force_limit_mN, 2505.0, 5.0]), any_float)
        self.slips = st.one_of(near([80.5, 0.5, 10.0]), any_float)

    def state_strategy(self) -> st.SearchStrategy[State]:
        limit = self.config_g.force_limit_mN
        good = st.builds(
            lambda s, f, age, names: _state([s, f], [s, f, 10.0], age, names),
            st.floats(-0.5, 80.5),
            st.one_of(near([limit]).filter(lambda f: -5.0 <= f <= 2505.0), st.floats(-5.0, 2505.0)),
            st.floats(0.0, self.stale_after_s),
            benign_faults,
        )
        wild = st.builds(
            lambda s, f, g, rs, rf, age, names: _state([s, f], [rs, rf, g], age, names),
            self.slips,
            self.forces,
            any_float,
            st.one_of(self.slips, st.just(1.0)),
            st.one_of(self.forces, st.just(100.0)),
            frame_ages(self.stale_after_s),
            st.one_of(st.just(frozenset()), faults),
        )
        return st.one_of(good, wild)

    def implausible(self, state: State) -> bool:
        slip, force = state.reading.values[0], state.reading.values[1]
        return not (-0.5 <= slip <= 80.5 and -5.0 <= force <= 2505.0)

    def finite_state(self, state: State) -> bool:
        return math.isfinite(state.x[0]) and math.isfinite(state.x[1])

    def check_envelope(self, command_V: float, state: State, decision: Decision) -> None:
        if state.x[1] >= self.config_g.force_limit_mN:
            assert command_V <= 0.0, decision  # never close further at the force limit


TestBeamSupervisor = BeamSupervisorMachine.TestCase
TestBeamSupervisor.settings = SETTINGS
TestGripperSupervisor = GripperSupervisorMachine.TestCase
TestGripperSupervisor.settings = SETTINGS


# ---------------------------------------------------------------------- focused properties


def _run_ramp(sup: SafetySupervisor, request: float, n: int, state: State) -> list[float]:
    return [sup.check(request, state).command_V for _ in range(n)]


def test_a_huge_request_ramps_by_exactly_one_slew_step_per_tick() -> None:
    """From rest, any request beyond the limit climbs in equal slew steps and stops at the limit."""
    config = SafetyConfig(voltage_limit_V=10.0, slew_V_per_s=40.0)
    sup = SafetySupervisor(config, 0.05)
    good = _state([0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], 0.0, frozenset())
    ramp = _run_ramp(sup, 1e308, 7, good)
    assert ramp == [2.0, 4.0, 6.0, 8.0, 10.0, 10.0, 10.0]
    # And an infinite request is refused outright, resetting the reference to 0 V.
    assert sup.check(math.inf, good).safe
    assert sup.check(1e308, good).command_V == 2.0
