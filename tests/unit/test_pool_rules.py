"""The pool's rules against hand-computed values (DESIGN.md §3)."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from curation.pool import rules


def fut_with_final_lateral(y):
    f = np.zeros((len(y), 6, 2))
    f[:, :, 0] = np.arange(1, 7) * 4.0
    f[:, -1, 1] = y
    return f


def test_commands_at_exactly_two_metres():
    y = np.array([2.0, -2.0, 1.9999, -1.9999, 0.0, 5.0, -5.0])
    cmd = rules.command_from_future(fut_with_final_lateral(y))
    names = [rules.COMMANDS[c] for c in cmd]
    assert names == ["left", "right", "straight", "straight", "straight", "left", "right"]


def test_command_uses_only_the_three_second_point():
    f = fut_with_final_lateral([0.0])
    f[0, :5, 1] = 10.0  # large lateral earlier, back to 0 at +3 s
    assert rules.COMMANDS[rules.command_from_future(f)[0]] == "straight"


@pytest.mark.parametrize("nl,nr,tau,expected", [
    (4, 4, 4, "O"), (4, 3, 4, "L"), (3, 4, 4, "R"), (3, 3, 4, "S"), (0, 0, 0, "O"),
    (10, 0, 10, "L"), (9, 0, 10, "S"), (2, 2, 2.5, "S"), (3, 3, 2.5, "O"),
])
def test_category_at_exactly_tau(nl, nr, tau, expected):
    assert rules.category(np.array([nl]), np.array([nr]), tau)[0] == expected


def test_category_rejects_negative_tau():
    with pytest.raises(ValueError, match="tau_c"):
        rules.category(np.array([1]), np.array([1]), -1)


@pytest.mark.parametrize("desc,weather,lighting,subset", [
    ("Night, rain, intersection", "rainy", "night", "NR"),
    ("Night, after rain, many peds", "rainy", "night", "NR"),  # substring rule: 'after rain' counts
    ("RAIN, parking lot", "rainy", "day", "DR"),
    ("nighttime drive, wet", "sunny", "night", "NS"),
    ("Parked truck, construction, intersection, turn left", "sunny", "day", "DS"),
    ("", "sunny", "day", "DS"),
    ("Drain cover, peds", "rainy", "day", "DR"),  # the maintainers' substring rule, as documented
])
def test_weather_keywords(desc, weather, lighting, subset):
    w, li = rules.weather_lighting([desc])
    assert (w[0], li[0]) == (weather, lighting)
    assert rules.subset_of(w, li)[0] == subset


def test_future_indices_pad_at_clip_end():
    # two clips: rows 0..3 (len 4) and 4..5 (len 2)
    start = np.array([0, 0, 0, 0, 4, 4])
    length = np.array([4, 4, 4, 4, 2, 2])
    idx, mask = rules.future_indices(start, length)
    assert idx[0].tolist() == [1, 2, 3, 3, 3, 3]
    assert mask[0].tolist() == [True, True, True, False, False, False]
    assert idx[3].tolist() == [3] * 6 and not mask[3].any()
    assert idx[4].tolist() == [5] * 6 and mask[4].tolist() == [True] + [False] * 5


def test_to_ego_frame_rotates_and_translates():
    pts = np.array([[[1.0, 1.0], [1.0, 2.0]]])
    out = rules.to_ego_frame(pts, np.array([[1.0, 0.0]]), np.array([math.pi / 2]))
    np.testing.assert_allclose(out[0], [[1.0, 0.0], [2.0, 0.0]], atol=1e-12)


def test_yaw_from_quaternion():
    for a in (-3.0, -1.0, 0.0, 0.5, 3.0):
        q = np.array([math.cos(a / 2), 0, 0, math.sin(a / 2)])
        assert rules.yaw_from_quaternion(q) == pytest.approx(a)


def test_finite_difference_speed_central_and_one_sided():
    xy = np.array([[0.0, 0], [1, 0], [3, 0], [6, 0]])
    t = np.array([0.0, 0.5, 1.0, 1.5])
    v = rules.finite_difference_speed(xy, t, np.zeros(4, int), np.full(4, 4))
    np.testing.assert_allclose(v, [2.0, 3.0, 5.0, 6.0])
    single = rules.finite_difference_speed(xy[:1], t[:1], np.zeros(1, int), np.ones(1, int))
    assert single.tolist() == [0.0]


@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_pi_lands_in_range_and_keeps_the_angle(a):
    w = float(rules.wrap_pi(np.float64(a)))
    assert -math.pi <= w < math.pi + 1e-12
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)
