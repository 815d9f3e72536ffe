"""The boxes hidden layer (seed 000 "Boxes", Fig. 2, eqs. 17-18 use its one-hot output b)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from learners.boxes import Boxes


def test_seed_one_dimensional_example() -> None:
    # Seed 000: ball position range -5..5 in 10 segments of length 1; -3.5 lies in [-4, -3), segment 1.
    boxes = Boxes([(-5.0, 5.0)], [10])
    assert boxes.size == 10
    assert boxes.index([-3.5]) == 1
    b = boxes.one_hot([-3.5])
    assert b.shape == (10,)
    assert b.tolist() == [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    ("value", "segment"),
    [
        (-5.0, 0),  # lower end of the range
        (-4.5, 0),
        (-4.0, 1),  # a segment boundary belongs to the upper segment
        (-0.5, 4),
        (0.0, 5),
        (3.25, 8),
        (4.999, 9),
        (5.0, 9),  # upper end of the range: last segment
    ],
)
def test_equal_length_segments_inside_the_range(value: float, segment: int) -> None:
    boxes = Boxes([(-5.0, 5.0)], [10])
    assert boxes.index([value]) == segment
    assert boxes.segment_of(0, value) == segment


@pytest.mark.parametrize(
    ("value", "segment"), [(-5.001, 0), (-7.0, 0), (-1e300, 0), (5.001, 9), (12.0, 9), (1e300, 9)]
)
def test_values_outside_the_range_fall_in_the_end_segments(value: float, segment: int) -> None:
    boxes = Boxes([(-5.0, 5.0)], [10])
    assert boxes.index([value]) == segment
    assert boxes.segment_of(0, value) == segment


def test_minus_infinity_falls_in_the_first_segment() -> None:
    boxes = Boxes([(-5.0, 5.0)], [10])
    assert boxes.index([-math.inf]) == 0


def test_plus_infinity_falls_in_the_last_segment() -> None:
    boxes = Boxes([(-5.0, 5.0)], [10])
    assert boxes.index([math.inf]) == 9


def test_non_unit_segment_length() -> None:
    # range 0..2 in 4 segments of 0.5: 0.2 -> 0, 0.7 -> 1, 1.2 -> 2, 1.9 -> 3
    boxes = Boxes([(0.0, 2.0)], [4])
    assert [boxes.index([v]) for v in (0.2, 0.7, 1.2, 1.9)] == [0, 1, 2, 3]


def test_ball_balancer_has_180_boxes() -> None:
    # Seed 000: 5 ball-position x 6 ball-velocity x 3 beam-angle x 2 beam-rate segments = 180 boxes.
    boxes = Boxes([(-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0)], [5, 6, 3, 2])
    assert boxes.size == 180
    assert boxes.one_hot([0.0, 0.0, 0.0, 0.0]).shape == (180,)


def test_index_is_row_major_first_input_slowest() -> None:
    # unit-length segments: ranges 0..5, 0..6, 0..3, 0..2 with 5, 6, 3, 2 segments
    boxes = Boxes([(0.0, 5.0), (0.0, 6.0), (0.0, 3.0), (0.0, 2.0)], [5, 6, 3, 2])
    # segments (2, 3, 1, 0): ((2 * 6 + 3) * 3 + 1) * 2 + 0 = 92
    assert boxes.index([2.5, 3.5, 1.5, 0.5]) == 92
    # segments (0, 0, 0, 1): the last input is the fastest, stride 1
    assert boxes.index([0.5, 0.5, 0.5, 1.5]) == 1
    # segments (0, 0, 1, 0): stride of the third input is 2
    assert boxes.index([0.5, 0.5, 1.5, 0.5]) == 2
    # segments (0, 1, 0, 0): stride 3 * 2 = 6
    assert boxes.index([0.5, 1.5, 0.5, 0.5]) == 6
    # segments (1, 0, 0, 0): stride 6 * 3 * 2 = 36
    assert boxes.index([1.5, 0.5, 0.5, 0.5]) == 36
    # the last box: segments (4, 5, 2, 1): ((4 * 6 + 5) * 3 + 2) * 2 + 1 = 179
    assert boxes.index([4.5, 5.5, 2.5, 1.5]) == 179
    # outside every range: segments (0, 5, 0, 1): ((0 * 6 + 5) * 3 + 0) * 2 + 1 = 31
    assert boxes.index([-1.0, 100.0, -1.0, 100.0]) == 31


def test_every_box_is_reached_exactly_once_by_its_centre() -> None:
    boxes = Boxes([(0.0, 5.0), (0.0, 6.0), (0.0, 3.0), (0.0, 2.0)], [5, 6, 3, 2])
    seen = []
    for a in range(5):
        for b in range(6):
            for c in range(3):
                for d in range(2):
                    seen.append(boxes.index([a + 0.5, b + 0.5, c + 0.5, d + 0.5]))
    assert seen == list(range(180))


def test_one_hot_has_a_single_one_at_the_index() -> None:
    boxes = Boxes([(0.0, 5.0), (0.0, 6.0), (0.0, 3.0), (0.0, 2.0)], [5, 6, 3, 2])
    b = boxes.one_hot([2.5, 3.5, 1.5, 0.5])
    assert b.dtype == np.float64
    assert np.count_nonzero(b) == 1
    assert b[92] == 1.0
    assert b.sum() == 1.0


def test_nan_falls_in_segment_zero() -> None:
    boxes = Boxes([(-5.0, 5.0), (0.0, 2.0)], [10, 2])
    assert boxes.index([math.nan, 1.5]) == 1


def test_ranges_and_segments_are_stored_as_floats_and_ints() -> None:
    boxes = Boxes([(-1, 1), (0, 3)], [2, 3])
    assert boxes.ranges == ((-1.0, 1.0), (0.0, 3.0))
    assert boxes.segments == (2, 3)
    assert boxes.size == 6


@pytest.mark.parametrize(
    ("ranges", "segments"),
    [
        ([(0.0, 1.0)], [2, 3]),  # lengths differ
        ([(0.0, 1.0), (0.0, 1.0)], [2]),
        ([(1.0, 1.0)], [2]),  # empty range
        ([(2.0, 1.0)], [2]),  # reversed range
        ([(0.0, math.nan)], [2]),  # NaN bound
        ([(0.0, 1.0)], [0]),  # no segment
        ([(0.0, 1.0)], [-3]),
        ([(0.0, 1.0), (0.0, 1.0)], [2, 0]),
    ],
)
def test_bad_ranges_or_segments_raise_value_error(ranges: list, segments: list) -> None:
    with pytest.raises(ValueError):
        Boxes(ranges, segments)
