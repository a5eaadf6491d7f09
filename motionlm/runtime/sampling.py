"""Sampling tokens from logits in numpy: temperature, top-k, nucleus top-p, greedy.

Every draw takes an explicit `np.random.Generator`: the same seed gives the same tokens. The
random stream differs from torch's, so only greedy decoding is token-identical to the eager
model. The sampler is ~1/5 of an onnxruntime replan, so it avoids every pass over the (N, V)
logits it can: inverse-CDF draws on unnormalised weights with a blocked search instead of a
full cumsum, and the top-p nucleus by rejection (no sort) for top_p >= 0.8.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

_SEARCH_BLOCK = 32


@functools.lru_cache(maxsize=64)
def _search_block(V: int) -> int:
    """Block size of the blocked search for V tokens: a divisor of V in 8..64 nearest sqrt(V)
    (no padding copy per call; 589 = 19 x 31), else _SEARCH_BLOCK with padding."""
    divisors = [b for b in range(8, 65) if V % b == 0 and V // b > 1]
    if not divisors:
        return _SEARCH_BLOCK
    return min(divisors, key=lambda b: abs(b * b - V))


@functools.lru_cache(maxsize=16)
def _ones(n: int, dtype: Any) -> np.ndarray:
    """A read-only vector of n ones (row sums as matrix-vector products)."""
    v = np.ones(n, dtype)
    v.flags.writeable = False
    return v


def _first_above(
    w: np.ndarray, target: np.ndarray, inclusive: bool = False, relative: bool = False
) -> np.ndarray:
    """(N, V) non-negative weights, (N, 1) targets -> (N, 1) int64: the first index i with
    sum(w[:, :i+1]) > target (>= target with `inclusive`), clamped to V - 1. `relative`:
    the targets are fractions of each row's total (no separate pass to sum the row).

    A blocked search instead of a full cumsum (numpy's cumsum is a slow scalar loop): sum
    blocks of ~sqrt(V), cumsum the block sums, then cumsum only inside the block that holds
    the crossing. Same result as the full cumsum up to float32 summation order.
    """
    N, V = w.shape
    bs = _search_block(V)
    nb = -(-V // bs)
    if nb * bs != V:
        w = np.concatenate([w, np.zeros((N, nb * bs - V), w.dtype)], axis=1)
    wb = w.reshape(N, nb, bs)
    bsum = wb @ _ones(bs, w.dtype)  # (N, nb); a matrix-vector product: 5x faster than .sum
    bcum = np.cumsum(bsum, axis=-1)
    if relative:
        target = target * bcum[:, -1:]
    below = np.less if inclusive else np.less_equal  # "not yet crossed"
    blk = np.minimum(below(bcum, target).sum(axis=-1), nb - 1)  # (N,)
    rows = np.arange(N)  # plain fancy indexing: take_along_axis costs 3x more at this size
    inner = np.cumsum(wb[rows, blk], axis=-1)  # (N, bs)
    inner += (bcum[rows, blk] - bsum[rows, blk])[:, None]  # + mass of the earlier blocks
    j = below(inner, target).sum(axis=-1)
    return np.minimum(blk * bs + np.minimum(j, bs - 1), V - 1).astype(np.int64)[:, None]


def _check_sampling(temperature: float, top_k: int, top_p: float) -> None:
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0 for sampling, got {temperature}")
    if not 0.0 < top_p <= 1.0:
        raise ValueError(f"top_p must be in (0, 1], got {top_p}")
    if top_k < 0:
        raise ValueError(f"top_k must be >= 0, got {top_k}")


def _weights(logits: np.ndarray, temperature: float, top_k: int) -> np.ndarray:
    """(N, V) logits -> (N, V) float32 unnormalised weights exp(z - max) after temperature
    and top-k (max weight 1; tokens outside the top k weigh 0)."""
    z = np.array(logits, np.float32)  # (N, V), a copy: worked on in place below
    if temperature != 1.0:
        z /= np.float32(temperature)
    V = z.shape[-1]
    if 0 < top_k < V:
        kth = np.partition(z, V - top_k, axis=-1)[:, V - top_k : V - top_k + 1]  # (N, 1)
        z[z < kth] = -np.inf
    z -= z.max(axis=-1, keepdims=True)
    return np.exp(z, out=z)


def _nucleus_weights(
    logits: np.ndarray, temperature: float, top_k: int, top_p: float
) -> np.ndarray:
    """(N, V) logits -> (N, V) float32 *unnormalised* weights after temperature, top-k, top-p.

    One exp and one ascending sort per call, no row divided: the dropped tokens are the
    least likely ones whose inclusive mass stays below (1 - top_p) * row total, so the cut
    (the least likely kept weight) is the first sorted weight at which that mass is reached.
    The same set as "the smallest most-likely-first prefix with mass > top_p", up to float32
    summation order, without reversing the sorted array.
    """
    _check_sampling(temperature, top_k, top_p)
    w = _weights(logits, temperature, top_k)
    return _top_p_filter(w, top_p) if top_p < 1.0 else w


def _top_p_filter(w: np.ndarray, top_p: float) -> np.ndarray:
    """Zero, in place, the weights outside each row's top-p nucleus (see _nucleus_weights)."""
    wa = np.sort(w, axis=-1)  # (N, V) ascending
    drop = np.full((len(wa), 1), 1.0 - top_p, np.float32)  # of each row's total
    first = _first_above(wa, drop, inclusive=True, relative=True)  # first kept position
    cut = wa[np.arange(len(wa)), first[:, 0]][:, None]  # least likely kept weight (N, 1)
    w *= w >= cut  # float32; 5x faster than np.where on a random mask
    return w


# top_p at or above this: sample the nucleus by rejection (no sort); below, filter by a sort.
# Each round accepts a row with probability >= top_p.
_REJECTION_MIN_TOP_P = 0.8
_REJECTION_ROUNDS = 32


def _draw_nucleus(w: np.ndarray, top_p: float, rng: np.random.Generator) -> np.ndarray:
    """(N, V) weights (temperature and top-k applied) -> (N,) int64 tokens of the top-p nucleus,
    without sorting: propose a token from all of w (inverse CDF), keep it iff it is in the
    nucleus, else propose again for that row. Token i is in the nucleus iff the mass of the
    tokens no heavier than it, sum(w[w <= w_i]), reaches (1 - top_p) * total: the same set
    (ties included) as `_nucleus_weights`, whose cut is the first ascending weight where that
    mass is reached. Accepted proposals are distributed as w restricted to the nucleus,
    exactly the filtered distribution; each round costs a search and one masked sum instead
    of a sort (~40 % of the sampler at 64 x 589). Rows still rejected after
    _REJECTION_ROUNDS rounds (probability <= (1 - top_p) ** 32) fall back to the sort."""
    N = w.shape[0]
    drop = np.float32(1.0 - top_p) * (w @ _ones(w.shape[1], w.dtype))  # (N,)
    tok = np.empty(N, np.int64)
    todo = np.arange(N)
    for _ in range(_REJECTION_ROUNDS):
        ww = w if len(todo) == N else w[todo]
        cand = _first_above(ww, rng.random((len(todo), 1), dtype=np.float32), relative=True)
        wc = ww[np.arange(len(todo)), cand[:, 0]][:, None]  # (n, 1) proposed weight
        # mass no heavier than the proposal; a row-wise dot with a float mask is 2x faster
        # than multiplying by the bool mask and summing
        ok = np.einsum("ij,ij->i", ww, (ww <= wc).astype(np.float32)) >= drop[todo]
        tok[todo[ok]] = cand[ok, 0]
        todo = todo[~ok]
        if not len(todo):
            return tok
    wr = _top_p_filter(w[todo], top_p)  # the sort-based filter for what is left
    tok[todo] = _draw(wr, rng.random((len(todo), 1), dtype=np.float32))
    return tok


def filter_logits(
    logits: np.ndarray, temperature: float = 1.0, top_k: int = 0, top_p: float = 1.0
) -> np.ndarray:
    """(N, V) logits -> (N, V) float32 probabilities after temperature, top-k and top-p.

    top_k keeps the k largest logits (0 = all); top_p keeps the smallest set of most likely
    tokens whose mass reaches top_p (the most likely token is always kept; tokens tied with
    the least likely kept one are kept too). A sort of the probabilities finds each row's cut;
    there is no argsort / scatter back.
    """
    w = _nucleus_weights(logits, temperature, top_k, top_p)
    return w / w.sum(axis=-1, keepdims=True)


def _draw(w: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N, V) unnormalised weights, (N, 1) uniforms in [0, 1) -> (N,) int64: one inverse-CDF
    draw per row, the first token whose cumulative weight exceeds u * row total: never a
    zero-weight token (its cumulative step is flat)."""
    return _first_above(w, u, relative=True)[:, 0]


def sample_tokens(
    logits: np.ndarray,
    rng: np.random.Generator,
    temperature: float = 1.0,
    top_k: int = 0,
    top_p: float = 1.0,
    greedy: bool = False,
    repeats: int = 1,
) -> np.ndarray:
    """(..., V) logits -> (...) int64 tokens; greedy (or temperature 0) takes the argmax.

    `repeats` = R > 1 draws R tokens per row from one filtering of it: logits (B, ..., V) ->
    tokens (B * R, ...), row b's draws at b*R .. b*R+R-1 (the first step of R rollouts, whose
    logits are all the same): the same tokens as sampling np.repeat(logits, R, axis=0).

    Inverse-CDF sampling on unnormalised weights (one uniform per row and try); top_p >= 0.8
    by rejection from the whole softmax (`_draw_nucleus`, no sort), smaller top_p from the
    sorted filter. The sampler is ~1/5 of an onnxruntime replan, so it avoids every pass over
    the (N, V) array it can (N = 64 rows, V = 589).
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    logits = np.asarray(logits)
    if repeats > 1 and logits.ndim < 2:
        raise ValueError(f"repeats > 1 needs logits (B, ..., V), got shape {logits.shape}")
    V = logits.shape[-1]
    flat = logits.reshape(-1, V)  # (N, V)
    shape = logits.shape[:-1] if repeats == 1 else (logits.shape[0] * repeats, *logits.shape[1:-1])
    if greedy or temperature == 0:
        tok = flat.argmax(axis=-1).astype(np.int64)  # (N,)
        if repeats > 1:
            tok = np.repeat(tok.reshape(logits.shape[0], -1), repeats, axis=0)
        return tok.reshape(shape)
    _check_sampling(temperature, top_k, top_p)
    rejection = _REJECTION_MIN_TOP_P <= top_p < 1.0
    # Filtered once per row; with repeats, the weights are repeated (not the work).
    w = _weights(flat, temperature, top_k)
    if top_p < 1.0 and not rejection:
        w = _top_p_filter(w, top_p)
    if repeats > 1:
        w = np.repeat(w.reshape(logits.shape[0], -1, V), repeats, axis=0).reshape(-1, V)
    if rejection:
        return _draw_nucleus(w, top_p, rng).reshape(shape)
    return _draw(w, rng.random((w.shape[0], 1), dtype=np.float32)).reshape(shape)


def as_generator(seed: int | np.random.Generator | None) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)
