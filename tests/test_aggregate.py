"""Aggregation of rollouts into joint modes on hand-built rollouts."""

from __future__ import annotations

import numpy as np
import pytest

from motionlm.aggregate import (
    AggregateError,
    aggregate_batch,
    aggregate_marginal,
    aggregate_modes,
    joint_distance,
)

T = 8


def straight(end_x: float, end_y: float) -> np.ndarray:
    """(T, 2) line from the origin to (end_x, end_y)."""
    s = np.linspace(1.0 / T, 1.0, T)[:, None]
    return s * np.array([end_x, end_y])


def rollouts(groups, noise: float = 0.2, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """groups: [(count, (A, T, 2) centre)] -> xy (R, A, T, 2) shuffled, true label (R,)."""
    g = np.random.default_rng(seed)
    xy = np.concatenate([np.repeat(c[None], n, axis=0) for n, c in groups])
    label = np.concatenate([np.full(n, i) for i, (n, _) in enumerate(groups)])
    xy = xy + g.normal(scale=noise, size=xy.shape)
    perm = g.permutation(len(xy))
    return xy[perm], label[perm]


def test_three_clusters_recovered_with_their_shares():
    centres = [
        np.stack([straight(40, 0), straight(35, 0)]),
        np.stack([straight(40, 4), straight(35, 0)]),
        np.stack([straight(25, 0), straight(20, -4)]),
    ]
    xy, label = rollouts([(50, centres[0]), (30, centres[1]), (20, centres[2])])
    modes = aggregate_modes(xy, np.ones(2, bool), num_modes=6, threshold=2.0)
    assert modes.xy.shape == (6, 2, T, 2)
    np.testing.assert_allclose(modes.prob, [0.5, 0.3, 0.2, 0, 0, 0], atol=1e-6)
    assert modes.mode_valid.tolist() == [True] * 3 + [False] * 3 and modes.num_modes == 3
    for k in range(3):
        np.testing.assert_allclose(modes.xy[k], centres[k], atol=0.15)
        # Every rollout assigned to mode k comes from true cluster k.
        assert set(label[modes.assignment == k].tolist()) == {k}
    np.testing.assert_array_equal(modes.xy[3], modes.xy[0])  # padding copies the top mode
    assert modes.prob.sum() == pytest.approx(1.0)


def test_joint_modes_split_when_only_one_agent_differs():
    lead = straight(40, 0)
    left, right = straight(30, 3.5), straight(30, 0)
    xy, _ = rollouts([(40, np.stack([lead, left])), (24, np.stack([lead, right]))], noise=0.1)
    modes = aggregate_modes(xy, num_modes=6, threshold=2.0)
    np.testing.assert_allclose(modes.prob[:2], [40 / 64, 24 / 64], atol=1e-6)
    assert modes.num_modes == 2
    np.testing.assert_allclose(modes.xy[0, 1], left, atol=0.1)
    np.testing.assert_allclose(modes.xy[1, 1], right, atol=0.1)
    # The differing agent is masked: both groups become one mode.
    merged = aggregate_modes(xy, np.array([True, False]), num_modes=6, threshold=2.0)
    assert merged.num_modes == 1 and merged.prob[0] == pytest.approx(1.0)
    # Marginal clustering: agent 0 has one mode, agent 1 two.
    per_agent = aggregate_marginal(xy, num_modes=6, threshold=2.0)
    assert [m.num_modes for m in per_agent] == [1, 2]


def test_step_mask_ignores_late_steps():
    a = np.stack([straight(30, 0)])
    b = a.copy()
    b[0, -2:, 1] += 10.0  # differs only on the last two steps
    xy, _ = rollouts([(10, a), (10, b)], noise=0.05)
    assert aggregate_modes(xy, threshold=1.0).num_modes == 2
    step_valid = np.ones((1, T), bool)
    step_valid[:, -2:] = False
    assert aggregate_modes(xy, step_valid, threshold=1.0).num_modes == 1


def test_fewer_modes_than_requested_and_identical_rollouts():
    xy = np.repeat(np.stack([straight(10, 1)])[None], 5, axis=0)
    modes = aggregate_modes(xy, num_modes=4)
    np.testing.assert_allclose(modes.prob, [1, 0, 0, 0])
    assert modes.assignment.tolist() == [0] * 5
    # Many well separated clusters, K smaller: the K largest win.
    groups = [(n, np.stack([straight(10 * (i + 1), 0)])) for i, n in enumerate([9, 7, 5, 3, 1])]
    xy, _ = rollouts(groups, noise=0.1)
    modes = aggregate_modes(xy, num_modes=3, threshold=2.0)
    assert modes.num_modes == 3
    # Members of dropped clusters join their nearest mode: shares still sum to 1.
    assert modes.prob.sum() == pytest.approx(1.0)
    assert modes.prob[0] >= modes.prob[1] >= modes.prob[2]


def test_joint_distance_is_max_over_agents_and_steps():
    a = np.zeros((1, 2, T, 2))
    b = np.zeros((2, 2, T, 2))
    b[0, 1, 3] = [3.0, 4.0]
    b[1, 0, -1] = [0.0, 1.0]
    np.testing.assert_allclose(joint_distance(a, b, np.ones((2, T), bool)), [[5.0, 1.0]])
    # Chunked evaluation gives the same numbers.
    g = np.random.default_rng(1)
    x = g.normal(size=(37, 3, T, 2))
    full = joint_distance(x, x, np.ones((3, T), bool))
    chunked = joint_distance(x, x, np.ones((3, T), bool), max_elems=100)
    np.testing.assert_allclose(full, chunked)


def test_batch_stacks_and_errors_name_the_argument():
    xy, _ = rollouts([(6, np.stack([straight(10, 0)])), (4, np.stack([straight(20, 0)]))])
    out = aggregate_batch(np.stack([xy, xy[::-1]]), num_modes=3)
    assert out.xy.shape == (2, 3, 1, T, 2) and out.prob.shape == (2, 3)
    np.testing.assert_allclose(out.prob, [[0.6, 0.4, 0.0]] * 2)
    with pytest.raises(AggregateError, match="xy must be"):
        aggregate_modes(np.zeros((4, T, 2)))
    with pytest.raises(AggregateError, match="valid must be"):
        aggregate_modes(xy, np.ones(3, bool))
    with pytest.raises(AggregateError, match="threshold"):
        aggregate_modes(xy, threshold=0.0)
    with pytest.raises(AggregateError, match="num_modes"):
        aggregate_modes(xy, num_modes=0)
