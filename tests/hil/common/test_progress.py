"""Progress lines: the rate over the last few seconds, redrawn on a terminal, plain lines elsewhere."""

from __future__ import annotations

import io

import pytest

from hil.common.progress import PLAIN_EVERY_S, TTY_EVERY_S, ProgressLine, TickRate, is_terminal


class FakeClock:
    """Seconds the test moves by hand."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_the_rate_is_over_the_last_window_not_since_start_up() -> None:
    clock = FakeClock()
    rate = TickRate(window_s=5.0, clock=clock)
    assert rate.rate() is None
    rate.mark(0)
    assert rate.rate() is None  # one mark: no span yet
    # A burst at start-up (a resumed learner, a lockstep warm-up): 1,000 ticks in 0.1 s ...
    clock.t += 0.1
    rate.mark(1000)
    assert rate.rate() == pytest.approx(10_000.0)
    # ... then 20 ticks/s for 10 s, marked twice a second.
    ticks = 1000
    for _ in range(20):
        clock.t += 0.5
        ticks += 10
        rate.mark(ticks)
    # Averaged since start-up this would be 1,200 / 10.1 s, about 119 ticks/s.
    assert rate.rate() == pytest.approx(20.0)
    # The rig slows to 5 ticks/s: one window later the rate says so.
    for _ in range(5):
        clock.t += 1.0
        ticks += 5
        rate.mark(ticks)
    assert rate.rate() == pytest.approx(5.0)


def test_the_window_keeps_its_start_and_refuses_a_bad_width() -> None:
    clock = FakeClock()
    rate = TickRate(window_s=2.0, clock=clock)
    rate.mark(0)
    clock.t += 10.0  # a long gap between marks: the old mark stays as the window's start
    rate.mark(100)
    assert rate.rate() == pytest.approx(10.0)
    rate.mark(100)  # the same instant twice: still the rate over the span
    assert rate.rate() == pytest.approx(10.0)
    with pytest.raises(ValueError, match="window_s"):
        TickRate(window_s=0.0)


def test_a_terminal_line_is_redrawn_in_place_and_notes_break_it() -> None:
    out = io.StringIO()
    clock = FakeClock()
    line = ProgressLine(out, tty=True, clock=clock)
    assert line.every_s == TTY_EVERY_S and not line.due()
    clock.t += TTY_EVERY_S
    assert line.due()
    line.show("ticks 10 long")
    assert not line.due()
    line.show("ticks 20")
    line.note("hil: warning: x")
    line.show("ticks 30")
    line.close()
    line.close()  # idempotent
    assert out.getvalue() == "\rticks 10 long\rticks 20     \nhil: warning: x\n\rticks 30\n"


def test_elsewhere_the_line_is_plain_lines_every_few_seconds() -> None:
    out = io.StringIO()
    clock = FakeClock()
    assert not is_terminal(out)
    line = ProgressLine(out, clock=clock)
    assert not line.tty and line.every_s == PLAIN_EVERY_S
    clock.t += TTY_EVERY_S
    assert not line.due()
    clock.t += PLAIN_EVERY_S
    assert line.due()
    line.show("a")
    line.note("b")
    line.show("c")
    line.close()
    assert out.getvalue() == "a\nb\nc\n"
    closed = io.StringIO()
    closed.close()
    assert not is_terminal(closed)
