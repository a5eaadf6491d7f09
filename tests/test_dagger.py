"""DAgger / HG-DAgger: gates, beta schedules, expert labels, append-only resumable rounds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from motionlm.eval.gates import (
    GateConfig,
    GateError,
    InterventionGate,
    parse_gate_kinds,
    plan_discrepancy,
    time_to_collision,
)

# ---------------------------------------------------------------- gates (hand-built situations)


def test_ttc_of_hand_built_situations():
    # 30 m gap, ego 30 m/s, lead 20 m/s: closing at 10 m/s -> 3 s.
    assert time_to_collision(30.0, 30.0, 20.0) == pytest.approx(3.0)
    # Lead faster or same speed: never collides.
    assert math.isinf(time_to_collision(30.0, 20.0, 25.0))
    assert math.isinf(time_to_collision(30.0, 20.0, 20.0))
    # Already touching.
    assert time_to_collision(-0.5, 20.0, 25.0) == 0.0
    # Vectorised.
    np.testing.assert_allclose(
        time_to_collision(np.array([10.0, 20.0]), np.array([25.0, 25.0]), np.array([20.0, 15.0])),
        [2.0, 2.0],
    )


def test_plan_discrepancy_mean_distance():
    a = np.zeros((8, 2))
    b = np.stack([np.zeros(8), np.full(8, 3.0)], -1)
    assert plan_discrepancy(a, b) == pytest.approx(3.0)
    valid = np.array([True] * 4 + [False] * 4)
    b[4:, 1] = 100.0
    assert plan_discrepancy(a, b, valid) == pytest.approx(3.0)
    assert plan_discrepancy(a, b[:4]) == pytest.approx(3.0)  # the shorter horizon


def _closing_ttc_series(dt=0.1):
    """Ego at 30 m/s closes on a 20 m/s lead from a 40 m gap: TTC 4.0, 3.9, ... s."""
    gap = 40.0 - 10.0 * dt * np.arange(30)
    return time_to_collision(gap, 30.0, 20.0).tolist()


def test_ttc_gate_fires_below_threshold_and_releases_with_hysteresis():
    gate = InterventionGate(
        GateConfig(kinds=("ttc",), ttc_threshold=2.0, ttc_margin=1.0, release_s=1.0), dt=0.1
    )
    ttcs = [5.0, 3.0, 2.5, 1.9, 1.5, 2.2, 2.9, 3.5, 4.0] + [4.0] * 12
    active, reasons = [], []
    for x in ttcs:
        a, r = gate.update(ttc=x)
        active.append(a)
        reasons.append(r)
    first = ttcs.index(1.9)
    assert active[:first] == [False] * first
    assert active[first] and reasons[first] == "ttc"
    assert reasons.count("ttc") == 1  # fired once, not re-fired while active
    # 2.2 and 2.9 are above the threshold but within the margin: still the expert.
    assert active[first + 2] and active[first + 3]
    # Clear from ttc=3.5 on (index first+4): released after 10 clear steps (1 s), not before.
    clear_from = first + 4
    assert all(active[clear_from : clear_from + 9])
    assert not active[clear_from + 9]


def test_gate_clear_counter_restarts_when_signal_comes_back():
    gate = InterventionGate(GateConfig(kinds=("ttc",), release_s=0.5), dt=0.1)
    seq = [1.0] + [4.0] * 3 + [2.5] + [4.0] * 5
    act = [gate.update(ttc=x)[0] for x in seq]
    assert act[:9] == [True] * 9 and act[9] is False


def test_discrepancy_gate_and_held_value():
    gate = InterventionGate(
        GateConfig(kinds=("discrepancy",), discrepancy_threshold=2.0, release_s=0.2), dt=0.1
    )
    assert gate.update(discrepancy=1.0) == (False, "")
    assert gate.update(discrepancy=2.5) == (True, "discrepancy")
    # None keeps the last known value (only measured at replans).
    assert gate.update(discrepancy=None)[0] is True
    assert gate.update(discrepancy=1.5)[0] is True  # 1.5 < 2.0 but not < 2.0 * 0.5
    assert gate.update(discrepancy=0.5)[0] is True
    assert gate.update(discrepancy=None)[0] is False  # two clear steps = 0.2 s


def test_no_gate_never_fires_and_closing_series_fires():
    off = InterventionGate(GateConfig(), dt=0.1)
    assert not any(off.update(ttc=0.1, discrepancy=50.0)[0] for _ in range(3))
    on = InterventionGate(GateConfig(kinds=("ttc",)), dt=0.1)
    series = _closing_ttc_series()
    fired = [on.update(ttc=x)[1] for x in series]
    assert fired.count("ttc") == 1
    k = fired.index("ttc")
    assert series[k] < 2.0 <= series[k - 1]  # the first step below the threshold


def test_gate_parsing_errors():
    assert parse_gate_kinds("ttc, discrepancy") == ("ttc", "discrepancy")
    assert parse_gate_kinds(None) == ()
    with pytest.raises(GateError, match="unknown gate 'tcc'"):
        parse_gate_kinds("tcc")
    with pytest.raises(GateError, match="ttc_threshold"):
        GateConfig(kinds=("ttc",), ttc_threshold=0.0)
