"""motionlm.geometry: the car ahead in my lane, on hand-built situations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from motionlm import geometry
from motionlm.geometry import NO_LEAD, find_lead, time_to_collision

# ---------------------------------------------------------------- by hand


def test_relative_position_is_in_my_heading_frame():
    # Facing +y: a car 10 m further along y is 10 m ahead, one 3 m along -x is 3 m to my left.
    lon, lat = geometry.relative_position(
        np.array([1.0, 2.0]), math.pi / 2, np.array([[1.0, 12.0], [-2.0, 2.0]])
    )
    np.testing.assert_allclose(lon, [10.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(lat, [0.0, 3.0], atol=1e-12)
    closing = geometry.closing_speed(
        math.pi / 2, geometry.velocity(20.0, math.pi / 2), geometry.velocity([15.0, 9.0], 0.0)
    )
    np.testing.assert_allclose(closing, [20.0, 20.0], atol=1e-12)  # their speed is across mine


def test_lead_is_the_smallest_bumper_gap_ahead_in_my_lane():
    """Me at the origin along +x, 5 m long. Others: 0 a 5 m car 20 m ahead (gap 15); 1 a 15 m
    truck 19 m ahead, 1 m left (gap 9: nearer by bumper though its centre is farther than 0's
    would be had it been shorter); 2 next lane (4 m left); 3 behind; 4 invalid and closer."""
    xy = np.array([[20.0, 0.0], [19.0, 1.0], [10.0, 4.0], [-10.0, 0.0], [8.0, 0.0]])
    length = np.array([5.0, 15.0, 5.0, 5.0, 5.0])
    ok = np.array([True, True, True, True, False])
    vel = geometry.velocity(np.array([10.0, 12.0, 0.0, 30.0, 0.0]), 0.0)
    lead = find_lead(np.zeros(2), 0.0, 5.0, xy, length, ok, geometry.velocity(25.0, 0.0), vel)
    assert int(lead.index) == 1 and bool(lead.present)
    assert float(lead.gap) == pytest.approx(19.0 - 10.0)
    assert float(lead.closing) == pytest.approx(13.0) and float(lead.lat) == pytest.approx(1.0)
    assert float(lead.ttc) == pytest.approx(9.0 / 13.0)
    assert float(lead.inverse_ttc) == pytest.approx(13.0 / 9.0)
    alone = find_lead(np.zeros(2), 0.0, 5.0, xy[2:], length[2:], ok[2:])
    assert int(alone.index) == NO_LEAD and not alone.present
    assert math.isinf(float(alone.gap)) and math.isinf(float(alone.ttc))
    assert float(alone.inverse_ttc) == 0.0 and float(alone.closing) == 0.0
    nobody = find_lead(np.zeros(2), 0.0, 5.0, np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool))
    assert int(nobody.index) == NO_LEAD


def test_find_lead_is_vectorised_over_queries():
    """S = (T,) queries (one agent over time) against (T, N) others, the metrics' shape."""
    T = 4
    me = np.stack([np.arange(T) * 10.0, np.zeros(T)], -1)  # (T, 2) passing a parked car
    other = np.broadcast_to(np.array([[25.0, 0.0], [25.0, 4.0]]), (T, 2, 2))
    lead = find_lead(me, np.zeros(T), 5.0, other, np.full(2, 5.0), np.ones((T, 2), bool))
    assert lead.index.tolist() == [0, 0, 0, -1]  # at x = 30 it is behind
    np.testing.assert_allclose(lead.gap[:3], [20.0, 10.0, 0.0])


def test_ttc_of_hand_built_situations():
    # 30 m gap, closing at 10 m/s -> 3 s.
    assert time_to_collision(30.0, 10.0) == pytest.approx(3.0)
    # Lead faster or same speed: never collides.
    assert math.isinf(time_to_collision(30.0, -5.0)) and math.isinf(time_to_collision(30.0, 0.0))
    # Bumpers overlapping: 0 while closing; a car pulling away is no collision course.
    assert time_to_collision(-0.5, 5.0) == 0.0 and time_to_collision(0.0, 3.0) == 0.0
    assert math.isinf(time_to_collision(-0.5, -5.0))
    # Vectorised.
    np.testing.assert_allclose(time_to_collision(np.array([10.0, 20.0]), [5.0, 10.0]), [2.0, 2.0])
    np.testing.assert_allclose(
        geometry.inverse_ttc(np.array([10.0, 0.2, 0.2, 5.0]), [5.0, 0.5, 9.0, -3.0]),
        [0.5, 0.5, 3.0, 0.0],  # gap floored at 1 m, clipped at 3 / s, opening gaps 0
    )


def test_elementwise_relations_take_arrays_and_tensors():
    """bumper_gap / centre_distance / in_lane are operator-only: the model calls them on
    tensors inside its graph."""
    for xp in (np.asarray, torch.tensor):
        gap = geometry.bumper_gap(xp([12.0, 30.0]), 5.0, xp([5.0, 15.0]))
        assert [float(g) for g in gap] == [7.0, 20.0]
        assert [float(c) for c in geometry.centre_distance(gap, 5.0, xp([5.0, 15.0]))] == [12, 30]
        assert [bool(b) for b in geometry.in_lane(xp([-1.9, 2.0]))] == [True, False]
