"""Rollouts -> K joint modes: NMS initialisation, then k-means refinement (numpy only).

    modes = aggregate_modes(xy, valid, num_modes=6, threshold=2.0)  # xy (R, A, T, 2)
    modes.xy        # (K, A, T, 2) mode trajectories, most likely first
    modes.prob      # (K,) share of rollouts per mode (sums to 1 over the real modes)
    modes.assignment  # (R,) mode index of every rollout

Distance between two joint rollouts i, j: the largest displacement between them over all
valid agents and valid steps, max_{a, t} |xy_i[a, t] - xy_j[a, t]|. Two rollouts are
"neighbours" when that distance is <= threshold, i.e. EVERY valid agent stays within the
threshold at every step (MotionLM's joint criterion: a difference in a single agent makes a
separate mode). The max over time is dominated by the final step for diverging futures, so the
threshold reads as a final-displacement threshold.

1. NMS: rank rollouts by their number of neighbours; greedily take the best-ranked rollout
   that is not yet suppressed as a centre and suppress its neighbours; stop at K centres.
2. k-means: assign each rollout to its nearest centre (same joint distance), set each centre
   to the mean of its members, repeat `iters` times or until assignments stop changing.
3. prob = members / R; modes sorted by prob (ties keep NMS order).

Fewer distinct clusters than K (e.g. all rollouts agree) is allowed: the result is padded to
exactly K modes so batches stack; padding modes copy the most likely mode, have prob 0 and
`mode_valid` False. With `marginal=True` each agent is clustered on its own (`aggregate_marginal`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


class AggregateError(ValueError):
    """Bad rollout arrays given to aggregation. The message names the argument."""


@dataclass(frozen=True)
class Modes:
    """K joint modes of R rollouts."""

    xy: np.ndarray  # (K, A, T, 2) float32 mode trajectories, most likely first
    prob: np.ndarray  # (K,) float32 share of rollouts, sorted descending
    assignment: np.ndarray  # (R,) int64 mode index of each rollout
    mode_valid: np.ndarray  # (K,) bool, False for padding modes (prob 0)

    @property
    def num_modes(self) -> int:
        return int(self.mode_valid.sum())


def _step_valid(valid: np.ndarray | None, A: int, T: int) -> np.ndarray:
    if valid is None:
        return np.ones((A, T), bool)
    v = np.asarray(valid, bool)
    if v.shape == (A,):
        return np.repeat(v[:, None], T, axis=1)
    if v.shape == (A, T):
        return v
    raise AggregateError(
        f"aggregate_modes: valid must be (A,)=({A},) or (A, T)=({A}, {T}), got {v.shape}"
    )


def joint_distance(
    a: np.ndarray, b: np.ndarray, step_valid: np.ndarray, max_elems: int = 1 << 22
) -> np.ndarray:
    """max over valid (agent, step) of |a - b|: a (I, A, T, 2), b (J, A, T, 2) -> (I, J).

    Computed in row chunks of at most `max_elems` (I, J, A, T) entries (512 rollouts x 8
    agents x 16 steps would otherwise need 270 MB)."""
    n_a, J = a.shape[0], b.shape[0]
    sel = step_valid.reshape(-1)  # (A*T,)
    a2 = a.reshape(n_a, -1, 2)[:, sel]  # (I, S, 2) valid entries only
    b2 = b.reshape(J, -1, 2)[:, sel]  # (J, S, 2)
    out = np.zeros((n_a, J), np.float64)
    if a2.shape[1] == 0:
        return out
    rows = max(1, max_elems // max(1, J * a2.shape[1]))
    for i0 in range(0, n_a, rows):  # chunks, not rollouts: a handful of iterations
        d = np.linalg.norm(a2[i0 : i0 + rows, None] - b2[None], axis=-1)  # (i, J, S)
        out[i0 : i0 + rows] = d.max(axis=-1)
    return out


def _nms(dist: np.ndarray, threshold: float, k: int) -> np.ndarray:
    """Indices of at most k centres, greedily by neighbour count (stable on ties)."""
    near = dist <= threshold  # (R, R)
    order = np.argsort(-near.sum(axis=1), kind="stable")
    suppressed = np.zeros(len(dist), bool)
    centres: list[int] = []
    for i in order:  # loop over candidates; stops after k centres (k is small)
        if suppressed[i]:
            continue
        centres.append(int(i))
        suppressed |= near[i]
        if len(centres) == k:
            break
    return np.asarray(centres, np.int64)


def aggregate_modes(
    xy: np.ndarray,
    valid: np.ndarray | None = None,
    num_modes: int = 6,
    threshold: float = 2.0,
    iters: int = 10,
) -> Modes:
    """Cluster R joint rollouts xy (R, A, T, 2) into `num_modes` joint modes (see module doc).

    valid: (A,) agent mask or (A, T) step mask; invalid entries are ignored by the distance.
    threshold: metres (every valid agent within it at every step = the same mode).
    """
    xy = np.asarray(xy, np.float64)
    if xy.ndim != 4 or xy.shape[-1] != 2 or xy.shape[0] < 1:
        raise AggregateError(f"aggregate_modes: xy must be (R>=1, A, T, 2), got {xy.shape}")
    if num_modes < 1:
        raise AggregateError(f"aggregate_modes: num_modes must be >= 1, got {num_modes}")
    if not threshold > 0:
        raise AggregateError(f"aggregate_modes: threshold must be > 0 metres, got {threshold}")
    R, A, T, _ = xy.shape
    sv = _step_valid(valid, A, T)
    dist = joint_distance(xy, xy, sv)  # (R, R)
    centre_idx = _nms(dist, threshold, num_modes)
    centres = xy[centre_idx]  # (K', A, T, 2)
    assign = np.argmin(dist[:, centre_idx], axis=1)
    for _ in range(iters):
        K = len(centres)
        onehot = np.eye(K)[assign]  # (R, K)
        counts = onehot.sum(axis=0)  # (K,)
        sums = np.einsum("rk,ratc->katc", onehot, xy)
        keep = counts > 0
        centres = np.where(
            keep[:, None, None, None], sums / np.maximum(counts, 1)[:, None, None, None], centres
        )
        new_assign = np.argmin(joint_distance(xy, centres, sv), axis=1)
        if np.array_equal(new_assign, assign):
            break
        assign = new_assign
    counts = np.bincount(assign, minlength=len(centres))
    order = np.argsort(-counts, kind="stable")
    order = order[counts[order] > 0]  # drop clusters that lost every member
    remap = np.full(len(centres), -1, np.int64)
    remap[order] = np.arange(len(order))
    K_real = len(order)
    out_xy = np.repeat(centres[order[:1]], num_modes, axis=0)
    out_xy[:K_real] = centres[order]
    prob = np.zeros(num_modes, np.float32)
    prob[:K_real] = counts[order] / R
    mode_valid = np.arange(num_modes) < K_real
    return Modes(
        xy=out_xy.astype(np.float32),
        prob=prob,
        assignment=remap[assign],
        mode_valid=mode_valid,
    )


def aggregate_marginal(
    xy: np.ndarray,
    valid: np.ndarray | None = None,
    num_modes: int = 6,
    threshold: float = 2.0,
    iters: int = 10,
) -> list[Modes]:
    """Per-agent (marginal) modes: one `Modes` with A = 1 for each agent of xy (R, A, T, 2)."""
    xy = np.asarray(xy)
    if xy.ndim != 4:
        raise AggregateError(f"aggregate_marginal: xy must be (R, A, T, 2), got {xy.shape}")
    sv = _step_valid(valid, xy.shape[1], xy.shape[2])
    return [
        aggregate_modes(xy[:, a : a + 1], sv[a : a + 1], num_modes, threshold, iters)
        for a in range(xy.shape[1])
    ]


def aggregate_batch(
    xy: np.ndarray,
    valid: np.ndarray | None = None,
    num_modes: int = 6,
    threshold: float = 2.0,
    iters: int = 10,
) -> Modes:
    """Modes of B scenes stacked: xy (B, R, A, T, 2), valid (B, A) or (B, A, T) ->
    Modes(xy (B, K, A, T, 2), prob (B, K), assignment (B, R), mode_valid (B, K))."""
    xy = np.asarray(xy)
    if xy.ndim != 5:
        raise AggregateError(f"aggregate_batch: xy must be (B, R, A, T, 2), got {xy.shape}")
    per = [
        aggregate_modes(xy[b], None if valid is None else valid[b], num_modes, threshold, iters)
        for b in range(xy.shape[0])
    ]
    return Modes(
        xy=np.stack([m.xy for m in per]),
        prob=np.stack([m.prob for m in per]),
        assignment=np.stack([m.assignment for m in per]),
        mode_valid=np.stack([m.mode_valid for m in per]),
    )
