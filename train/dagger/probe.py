"""Why a DAgger round does (not) beat behaviour cloning: three measurements of a run.

    motionlm dagger-probe runs/dagger --data data/highway --out runs/dagger/probe
    report = probe_run("runs/dagger", "data/highway", models=("init", "round"))

Per round of RUN/rounds/NNN/ (and, for a condition-suite run, per condition of that round,
beside the "all" group):

1. Label content (`label_content`): what the expert continuations teach. Each labelled state
   is classed from the ego's state at t0 (the round's scene) and its expert future:
   braking = the speed drops by more than BRAKE_MPS below the t0 speed within
   KIND_WINDOW_S; speeding = it rises by more than SPEEDUP_MPS within KIND_WINDOW_S;
   lane change = the lateral displacement in the ego's t0 heading frame exceeds
   LANE_CHANGE_M anywhere in the horizon; cruise = none of these (a label can be both
   braking and a lane change). Also the mean |lateral displacement| at the horizon's last
   valid step, and the share of each label reason ("dagger": every state of the beta
   mixture; an HG-DAgger gate name: the states where that gate handed over to the expert).
2. Visited states (`state_samples`, `compare_states`): the ego of every rollout scene,
   every STATE_STRIDE steps (the replan interval), against the good agents
   (`motionlm.scene.good_agents`) of the good-driving dataset at the same stride: speed,
   lead gap (`motionlm.geometry.find_lead`: the nearest agent ahead within +-2 m of the
   heading line; states with a lead only), |lateral offset| from the nearest lane centre
   and |heading error| to it (`lane_offsets`, on the scene's RoadMap "centre" polylines).
   For each: mean, p5, p50, p95 and the share of visited states outside the data's
   [p1, p99]: how far the learner's states drift from what the data covers.
3. Fit (`window_nll`): for each model, the mean token NLL of the ego on the round's labelled
   windows (served by `LabelledWindows` through the training data pipeline, as
   `rounds.finetune_round` feeds them) and on an equally large seeded sample of good-data
   windows; the labelled NLL is split by label kind. The loss is the training loss
   (`motionlm.train.step.token_loss` on the centre agent, no label smoothing, uniform token
   weights) in eval mode without gradients.

4. Recovery (`recovery_fit`): at the labelled states where the ego holds a small heading
   error to its lane (cfg.recovery_heading_rad, a drift rather than a lane change), which way
   the expert label's first token turns (back towards the lane, straight on, further away)
   against each model's first-token probability mass on the same three, raw and inside the
   top-p nucleus the learner samples from. Replanning executes only a plan's first steps, so
   a model that puts its mass on "straight" here holds the drift however its later tokens
   turn (Verlet tokenizers only).
5. Edges (`edge_fit`): at the labelled states in an outer lane (a road edge within
   cfg.edge_near_m on one side, `edge_offsets`: the edges the model's lane features see),
   per side, the share of the expert label's first token and of each model's first-token
   mass that moves toward that edge, holds, or moves away from it; over all those states and
   over the centred ones (within EDGE_CENTRED_M of the lane centre, heading error below the
   recovery band: cruising, where no good move heads for the edge). A model whose mass moves
   toward the edge where the expert's never does has not tied its lane changes to the map.
   The first token is not the whole story (the controller tracks the plan ahead of the car),
   so each state's plans are also sampled (cfg.edge_rollouts, the sampler and nucleus of
   closed loop): the share of plans whose ego moves EDGE_PLAN_M toward the edge within
   EDGE_PLAN_S, against the expert label's.

Reading it: labels that are mostly cruise teach little the BC data did not; visited states
far outside the data's range mean the labels sit where BC has no support; a labelled NLL far
above the data NLL after the round's fine-tuning means the model did not fit the labels
(capacity, label share, steps), one that falls on labels while rising on data means the
labels pulled the model away from good driving.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.scene import GOOD_DRIVERS, MAP_KINDS, Scene, good_agents, wrap_angle
from motionlm.train.dagger.config import DaggerError
from motionlm.train.dagger.labels import LABELS_FILE, LabelledWindows, load_labels

PROBE_JSON = "probe.json"
PROBE_MD = "probe.md"
BRAKE_MPS = 2.0  # a label brakes when its speed drops by more than this ...
SPEEDUP_MPS = 2.0  # ... speeds up when it rises by more than this ...
KIND_WINDOW_S = 2.0  # ... within this many seconds of t0
LANE_CHANGE_M = 2.0  # lateral displacement (t0 heading frame) that makes a lane change
STATE_STRIDE = 5  # steps between sampled states (0.5 s at 10 Hz: the replan interval)
LABEL_KINDS: tuple[str, ...] = ("braking", "speeding", "lane_change", "cruise")
STATE_KEYS: tuple[str, ...] = ("speed", "lead_gap", "lane_offset", "heading_error")
STATE_UNITS = {"speed": "m/s", "lead_gap": "m", "lane_offset": "m", "heading_error": "rad"}
ALL = "all"
RECOVERY_HEADING_RAD = (0.008, 0.045)
DIRECTIONS: tuple[str, ...] = ("back", "straight", "away")  # first token, lateral, vs the lane
# An outer-lane state: a road edge this close sideways (highway-env's lane centres sit 2 m
# from its edge line, the next lane's 6 m).
EDGE_NEAR_M = 3.0
EDGE_SIDES: tuple[str, ...] = ("plus", "minus")  # the frame's +y / -y side of the agent
EDGE_CENTRED_M = 0.15  # an outer-lane state this close to its lane centre is "centred"
EDGE_PLAN_M = 1.0  # a plan heads for the edge when its ego moves this far toward it ...
EDGE_PLAN_S = 3.0  # ... within this many seconds


class ProbeError(DaggerError):
    """A run, dataset or checkpoint the probe cannot read; the message names it."""


@dataclass(frozen=True)
class ProbeConfig:
    """How much the probe reads (see the module docstring for what it measures)."""

    max_windows: int = 512  # labelled windows per round and model (a seeded sample beyond)
    batch_size: int = 32
    seed: int = 0
    max_data_scenes: int = 200  # good-data scenes read for the state distributions
    state_stride: int = STATE_STRIDE
    # Recovery (item 4): labelled states whose heading error to the nearest lane centre lies
    # in this band (rad; at 30 m/s 0.008-0.045 rad is a 0.24-1.35 m/s sideways drift, below
    # a lane change's), and the nucleus the learner samples its first token from.
    recovery_heading_rad: tuple[float, float] = RECOVERY_HEADING_RAD
    top_p: float = 0.5
    # Edges (item 5): a labelled state is in an outer lane when a road edge is this close.
    edge_near_m: float = EDGE_NEAR_M
    edge_rollouts: int = 16  # plans sampled per outer-lane state (0: first tokens only)

    def __post_init__(self) -> None:
        lo, hi = self.recovery_heading_rad
        if not 0.0 <= lo < hi:
            raise ProbeError(
                f"ProbeConfig.recovery_heading_rad={self.recovery_heading_rad}: need 0 <= lo < hi"
            )
        if not 0.0 < self.top_p <= 1.0:
            raise ProbeError(f"ProbeConfig.top_p={self.top_p}: need 0 < top_p <= 1")
        if not self.edge_near_m > 0.0:
            raise ProbeError(f"ProbeConfig.edge_near_m={self.edge_near_m}: need > 0")
        if self.edge_rollouts < 0:
            raise ProbeError(f"ProbeConfig.edge_rollouts={self.edge_rollouts}: need >= 0")


# ----------------------------------------------------------------------------- 1. labels


@dataclass(frozen=True)
class LabelKinds:
    """Per label (L,): what its expert future does from the ego's state at t0."""

    braking: np.ndarray  # (L,) bool
    speeding: np.ndarray  # (L,) bool
    lane_change: np.ndarray  # (L,) bool
    lateral_end: np.ndarray  # (L,) float: |lateral displacement| at the last valid step, m
    # (L,) float: the ego's signed heading error to its lane at t0 (`lane_offsets`), rad;
    # set by round_label_kinds, which reads the t0 states
    heading_error: np.ndarray | None = None
    # (L,) float each: the distance to the nearest road edge on the +y / -y side of the ego's
    # t0 frame (`edge_offsets`), m; set by round_label_kinds
    edge_plus: np.ndarray | None = None
    edge_minus: np.ndarray | None = None
    lane_offset: np.ndarray | None = None  # (L,) |offset from the nearest lane centre| at t0, m

    @property
    def cruise(self) -> np.ndarray:
        return ~(self.braking | self.speeding | self.lane_change)

    def mask(self, kind: str) -> np.ndarray:
        return getattr(self, kind)


def classify_labels(
    v0: np.ndarray,  # (L,) ego speed at t0
    xy0: np.ndarray,  # (L, 2) ego position at t0, world
    h0: np.ndarray,  # (L,) ego heading at t0
    speed: np.ndarray,  # (L, S) expert speed, steps t0+1..t0+S
    xy: np.ndarray,  # (L, S, 2) expert positions, world
    valid: np.ndarray,  # (L, S) bool
    dt: float,
) -> LabelKinds:
    """The kinds of labels (module docstring, item 1) from their t0 state and future."""
    L, S = speed.shape
    n = min(S, round(KIND_WINDOW_S / dt))
    early = valid[:, :n]
    dv = speed[:, :n] - v0[:, None]
    braking = np.where(early, dv, np.inf).min(axis=1, initial=np.inf) < -BRAKE_MPS
    speeding = np.where(early, dv, -np.inf).max(axis=1, initial=-np.inf) > SPEEDUP_MPS
    d = xy - xy0[:, None, :]
    c, s = np.cos(h0)[:, None], np.sin(h0)[:, None]
    lat = -s * d[..., 0] + c * d[..., 1]  # (L, S)
    alat = np.where(valid, np.abs(lat), 0.0)
    lane_change = alat.max(axis=1, initial=0.0) > LANE_CHANGE_M
    last = np.where(valid.any(axis=1), S - 1 - np.argmax(valid[:, ::-1], axis=1), 0)
    lateral_end = np.where(valid.any(axis=1), alat[np.arange(L), last], 0.0)
    return LabelKinds(braking, speeding, lane_change, lateral_end)


def round_label_kinds(round_dir: Path) -> tuple[LabelKinds, dict[str, np.ndarray], dict]:
    """(kinds, label arrays, labels metadata) of a round: t0 states read from its scenes."""
    from motionlm.dataset import Dataset, DatasetError

    try:
        arrays, meta = load_labels(round_dir / LABELS_FILE)
        ds = Dataset(round_dir)
    except (DatasetError, OSError) as e:
        raise ProbeError(f"round {round_dir}: {e}") from None
    L = int(arrays["scene"].shape[0])
    v0, xy0, h0, herr = np.zeros(L), np.zeros((L, 2)), np.zeros(L), np.zeros(L)
    e_plus, e_minus, offset = np.zeros(L), np.zeros(L), np.zeros(L)
    dt = float(ds.info.get("dt", 0.1))
    cache: dict[int, Scene] = {}
    for j in range(L):
        si, t0 = int(arrays["scene"][j]), int(arrays["t0"][j])
        sc = cache.get(si)
        if sc is None:
            sc = cache[si] = ds[si]
        ego = sc.ego
        v0[j], xy0[j] = sc.tracks.speed[ego, t0], sc.tracks.xy[ego, t0]
        h0[j] = sc.tracks.heading[ego, t0]
        off, err = lane_offsets(sc, ego, np.array([t0]), signed=True)
        offset[j], herr[j] = off[0], err[0]
        plus, minus = edge_offsets(sc, ego, np.array([t0]))
        e_plus[j], e_minus[j] = plus[0], minus[0]
    kinds = classify_labels(
        v0, xy0, h0, arrays["speed"], arrays["xy"], arrays["valid"].astype(bool), dt
    )
    kinds = dataclasses.replace(
        kinds, heading_error=herr, edge_plus=e_plus, edge_minus=e_minus, lane_offset=offset
    )
    return kinds, arrays, meta


def label_content(kinds: LabelKinds, reasons: Sequence[str], mask: np.ndarray) -> dict[str, Any]:
    """Item 1 of the module docstring for the labels selected by `mask` (L,) bool; `reasons`
    is each label's reason name (L,)."""
    n = int(mask.sum())
    out: dict[str, Any] = {"labels": n}
    for k in LABEL_KINDS:
        out[f"{k}_share"] = float(kinds.mask(k)[mask].mean()) if n else None
    out["mean_abs_lateral_m"] = float(kinds.lateral_end[mask].mean()) if n else None
    sel = [r for r, m in zip(reasons, mask.tolist()) if m]
    out["reasons"] = {r: sel.count(r) / n for r in sorted(set(sel))} if n else {}
    return out


# ----------------------------------------------------------------------------- 2. states


def lane_offsets(
    scene: Scene, agent: int, steps: np.ndarray, chunk: int = 256, signed: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(|lateral offset| m, |heading error| rad), each (len(steps),): the agent's distance to
    the nearest lane-centre segment of the scene's map whose direction is within 90 degrees
    of its heading (any centre segment where none is), and the angle between its heading and
    that segment. `signed`: the heading error keeps its sign (agent heading minus segment
    direction, wrapped). NaN where the map has no lane centres."""
    road = scene.road
    lane = road.kind == MAP_KINDS.index("centre")
    steps = np.asarray(steps, np.int64)
    if not lane.any() or steps.size == 0:
        return np.full(steps.size, np.nan), np.full(steps.size, np.nan)
    pts = road.points[lane].astype(np.float64)
    ok = road.valid[lane][:, :-1] & road.valid[lane][:, 1:]
    a, b = pts[:, :-1][ok], pts[:, 1:][ok]  # (G, 2) segments
    d = b - a
    seg_len2 = np.maximum((d * d).sum(-1), 1e-12)
    u = d / np.sqrt(seg_len2)[:, None]
    pos = scene.tracks.xy[agent, steps].astype(np.float64)  # (S, 2)
    hd = scene.tracks.heading[agent, steps].astype(np.float64)
    off, err = np.zeros(steps.size), np.zeros(steps.size)
    for lo in range(0, steps.size, chunk):
        p, h = pos[lo : lo + chunk], hd[lo : lo + chunk]
        rel = p[:, None] - a[None]  # (s, G, 2)
        t = np.clip((rel * d[None]).sum(-1) / seg_len2[None], 0.0, 1.0)
        dist = np.linalg.norm(rel - t[..., None] * d[None], axis=-1)  # (s, G)
        seg_h = np.arctan2(u[:, 1], u[:, 0])  # (G,)
        es = wrap_angle(h[:, None] - seg_h[None])  # (s, G) signed
        e = np.abs(es)
        score = np.where(e < np.pi / 2, dist, np.inf)
        score = np.where(np.isfinite(score).any(1, keepdims=True), score, dist)
        best = np.argmin(score, axis=1)
        r = np.arange(len(p))
        off[lo : lo + chunk], err[lo : lo + chunk] = dist[r, best], (es if signed else e)[r, best]
    return off, err


def edge_offsets(scene: Scene, agent: int, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(plus, minus), each (len(steps),) m: the distance from the agent to the nearest road
    edge on the +y and on the -y side of its own frame at those steps, as the model's lane
    features measure it (`motionlm.lanes.edge_distances`: "road_edge" polylines, else the
    solid lines), `motionlm.lanes.LANE_EDGE_NONE` where none is within reach. In
    highway-env's y-down world the +y side is the driver's right."""
    import torch

    from motionlm import lanes

    steps = np.asarray(steps, np.int64)
    road = scene.road
    edge_kind = (
        "road_edge" if (road.kind == MAP_KINDS.index("road_edge")).any() else "boundary_solid"
    )
    is_edge = road.kind == MAP_KINDS.index(edge_kind)
    if not is_edge.any() or steps.size == 0:
        none = np.full(steps.size, lanes.LANE_EDGE_NONE)
        return none, none.copy()
    with torch.no_grad():
        plus, minus, _, _ = lanes.edge_distances(
            torch.from_numpy(scene.tracks.xy[agent, steps].astype(np.float32))[None],
            torch.from_numpy(scene.tracks.heading[agent, steps].astype(np.float32))[None],
            torch.from_numpy(road.points.astype(np.float32))[None],
            torch.from_numpy(road.valid.astype(bool))[None],
            torch.from_numpy(is_edge)[None],
        )
    return plus[0].numpy().astype(np.float64), minus[0].numpy().astype(np.float64)


def agent_states(scene: Scene, agent: int, stride: int) -> dict[str, np.ndarray]:
    """Speed, lead gap (inf without a lead), |lane offset|, |heading error| of one agent at
    its valid steps 0, stride, 2 * stride, ..."""
    from motionlm.geometry import find_lead, velocity

    tr = scene.tracks
    ts = np.arange(0, tr.num_steps, max(1, int(stride)))
    ts = ts[tr.valid[agent, ts]]
    vel = velocity(tr.speed, tr.heading)  # (A, T, 2)
    others = np.ones(tr.num_agents, bool)
    others[agent] = False
    lead = find_lead(
        tr.xy[agent, ts].astype(np.float64),
        tr.heading[agent, ts].astype(np.float64),
        float(tr.length[agent]),
        np.swapaxes(tr.xy[:, ts], 0, 1).astype(np.float64),  # (S, A, 2)
        np.broadcast_to(tr.length, (ts.size, tr.num_agents)),
        np.swapaxes(tr.valid[:, ts], 0, 1) & others[None],
        vel[agent, ts],
        np.swapaxes(vel[:, ts], 0, 1),
    )
    off, err = lane_offsets(scene, agent, ts)
    return {
        "speed": tr.speed[agent, ts].astype(np.float64),
        "lead_gap": np.asarray(lead.gap, np.float64),
        "lane_offset": off,
        "heading_error": err,
    }


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) if parts else np.zeros(0) for k in STATE_KEYS}


def data_states(data: Any, cfg: ProbeConfig, good_labels=GOOD_DRIVERS) -> dict[str, np.ndarray]:
    """The good agents' states of the first `cfg.max_data_scenes` scenes of a dataset."""
    parts = []
    for i in range(min(len(data), cfg.max_data_scenes)):
        sc = data[i]
        for a in np.flatnonzero(good_agents(sc, good_labels)):
            parts.append(agent_states(sc, int(a), cfg.state_stride))
    return _concat(parts)


def _finite(x: np.ndarray) -> np.ndarray:
    return x[np.isfinite(x)]


def summarize(x: np.ndarray) -> dict[str, Any]:
    """n, mean, p5, p50, p95 of the finite values of x (None when there are none)."""
    x = _finite(np.asarray(x, np.float64))
    if x.size == 0:
        return {"n": 0, "mean": None, "p5": None, "p50": None, "p95": None}
    p5, p50, p95 = (float(v) for v in np.percentile(x, [5, 50, 95]))
    return {"n": int(x.size), "mean": float(x.mean()), "p5": p5, "p50": p50, "p95": p95}


def compare_states(
    visited: dict[str, np.ndarray], reference: dict[str, np.ndarray]
) -> dict[str, Any]:
    """Per quantity: the visited states' summary, the reference's [p1, p99] and the share of
    visited states outside it (finite values only: lead gap over states with a lead)."""
    out: dict[str, Any] = {}
    for k in STATE_KEYS:
        v, r = _finite(visited[k]), _finite(reference[k])
        row = summarize(v)
        if r.size and v.size:
            p1, p99 = np.percentile(r, [1, 99])
            row["data_p1"], row["data_p99"] = float(p1), float(p99)
            row["outside_share"] = float(((v < p1) | (v > p99)).mean())
        else:
            row["data_p1"] = row["data_p99"] = row["outside_share"] = None
        if k == "lead_gap":
            row["with_lead_share"] = float(v.size / visited[k].size) if visited[k].size else None
        out[k] = row
    return out


# ----------------------------------------------------------------------------- 3. fit


def window_nll(
    pre: Any, batch: dict[str, Any], device: Any = "cpu"
) -> tuple[np.ndarray, np.ndarray]:
    """(summed token NLL, target tokens), each (B,), of the centre agent (slot 0) of each
    window of a training batch (WindowData output with "tokens"), through the training
    forward pass and `token_loss` in eval mode without gradients. The batch's mean NLL is
    sum / sum, exactly TrainStep.loss with loss_agents="centre"."""
    import torch

    from motionlm.device import autocast
    from motionlm.train.data import encode_batch
    from motionlm.train.step import centre_weight, model_inputs, to_device, token_loss

    dev = torch.device(device)
    model = pre.model
    model.eval()
    A = pre.features.num_modeled
    with torch.no_grad():
        b = to_device(batch, dev)
        if "tokens" not in b:
            encode_batch(pre.tokenizer, b, A)
        inputs = model_inputs(b, dev)
        tok, valid = b["tokens"], b["token_valid"]
        with autocast(dev):
            logits, _ = model(inputs, tok, valid)
        B = tok.shape[0]
        w = centre_weight(B, tok.shape[1], dev)
        sums, counts = np.zeros(B), np.zeros(B)
        for i in range(B):
            wi = torch.zeros_like(w)
            wi[i] = w[i]
            s, c, _ = token_loss(logits, tok, valid, wi)
            sums[i], counts[i] = float(s), float(c)
    return sums, counts


def direction_shares(probs: np.ndarray, toward: np.ndarray) -> dict[str, float | None]:
    """Mean probability mass over windows of first tokens that turn back to the lane, hold the
    lateral delta, or turn further away, and the mean expected change toward the lane in
    grid bins. probs (n, V) rows summing to 1; toward (n, V) int: each token's lateral change
    in bins, signed so that > 0 turns back towards the lane centre."""
    if probs.shape[0] == 0:
        return {k: None for k in (*DIRECTIONS, "bins_toward")}
    return {
        "back": float((probs * (toward > 0)).sum(1).mean()),
        "straight": float((probs * (toward == 0)).sum(1).mean()),
        "away": float((probs * (toward < 0)).sum(1).mean()),
        "bins_toward": float((probs * toward).sum(1).mean()),
    }


def _first_tokens(
    pre: Any, index: Any, rows: np.ndarray, cfg: ProbeConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For the windows `rows` of `index`: (label (n,), raw (n, V), nucleus (n, V), kept (len(rows),)
    bool): the expert label's first ego token, the model's first-token distribution raw and
    inside the cfg.top_p nucleus (`motionlm.model.filter_logits`, the sampler's filter), for
    the rows whose first token is valid (`kept`)."""
    import torch

    from motionlm.device import autocast
    from motionlm.model import filter_logits
    from motionlm.train.data import WindowData, encode_batch
    from motionlm.train.step import model_inputs, to_device

    tok = pre.tokenizer
    data = WindowData(index, pre.features, tok)
    model = pre.model
    model.eval()
    dev = torch.device("cpu")
    first, raw, nucleus, keep = [], [], [], []
    with torch.no_grad():
        for b0 in range(0, rows.size, cfg.batch_size):
            b = to_device(data[rows[b0 : b0 + cfg.batch_size].tolist()], dev)
            if "tokens" not in b:
                encode_batch(tok, b, pre.features.num_modeled)
            with autocast(dev):
                logits, _ = model(model_inputs(b, dev), b["tokens"], b["token_valid"])
            lg = logits[:, 0, 0].float()  # (n, V): the centre agent's first step
            raw.append(torch.softmax(lg, -1).numpy())
            nucleus.append(torch.softmax(filter_logits(lg, 0, cfg.top_p), -1).numpy())
            first.append(b["tokens"][:, 0, 0].numpy())
            keep.append(b["token_valid"][:, 0, 0].numpy())
    V = int(tok.vocab_size)
    ok = np.concatenate(keep).astype(bool) if keep else np.zeros(0, bool)
    lab = np.concatenate(first)[ok] if first else np.zeros(0, np.int64)
    P = np.concatenate(raw)[ok] if raw else np.zeros((0, V))
    Q = np.concatenate(nucleus)[ok] if nucleus else np.zeros((0, V))
    return lab, P, Q, ok


def _one_hot(lab: np.ndarray, V: int) -> np.ndarray:
    out = np.zeros((lab.size, V))
    out[np.arange(lab.size), lab] = 1.0
    return out


def _skip_non_delta(tok: Any) -> dict[str, Any] | None:
    if hasattr(tok, "changes"):
        return None
    return {
        "skipped": f"tokenizer kind {getattr(tok, 'kind', '?')!r}: tokens are not delta changes"
    }


def recovery_fit(
    pre: Any, index: Any, heading_error: np.ndarray | None, cfg: ProbeConfig
) -> dict[str, Any]:
    """Item 4 of the module docstring for one model on a round's labelled windows (`index`
    from `labelled_index`; `heading_error` (L,) per label, `LabelKinds.heading_error`): at the
    states whose signed heading error e to the nearest lane centre has
    cfg.recovery_heading_rad[0] <= |e| <= [1], the direction of the expert label's first
    token (one-hot) against the model's first-token distribution, raw and inside the
    cfg.top_p nucleus the learner samples from. In the agent's t0 frame the lane runs at -e,
    so a lateral change of sign -sign(e) turns back. Needs a tokenizer whose tokens are
    lateral changes (Verlet); others are reported as skipped."""
    tok = pre.tokenizer
    skipped = _skip_non_delta(tok)
    if skipped:
        return skipped
    if heading_error is None:
        raise ProbeError("recovery_fit: needs the labels' heading errors (round_label_kinds)")
    lo, hi = cfg.recovery_heading_rad
    errs = np.asarray(heading_error, np.float64)[index.scene]  # item j of the index is label j
    sel = np.nonzero(np.isfinite(errs) & (np.abs(errs) >= lo) & (np.abs(errs) <= hi))[0]
    dy = tok.changes[:, 1].numpy()  # (V,) lateral change in bins
    lab, P, Q, ok = _first_tokens(pre, index, sel, cfg)
    toward = dy[None, :] * -np.sign(errs[sel][ok])[:, None]  # (n, V)
    return {
        "states": int(ok.sum()),
        "windows": len(index),
        "top_p": cfg.top_p,
        "expert": direction_shares(_one_hot(lab, dy.shape[0]), toward),
        "model": direction_shares(P, toward),
        "model_top_p": direction_shares(Q, toward),
        "p_expert_token": float(P[np.arange(len(lab)), lab].mean()) if len(lab) else None,
    }


def _edge_plan_hits(
    pre: Any, index: Any, rows: np.ndarray, sign: float, cfg: ProbeConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Per window of `rows`: (expert (n,) 0/1, model (n,) share of its plans), see edge_plans."""
    import torch

    from motionlm.rollout import predict
    from motionlm.train.data import WindowData
    from motionlm.train.step import to_device

    f = pre.features
    k = max(1, min(f.future_tokens, round(EDGE_PLAN_S / f.token_dt)))
    data = WindowData(index, f, pre.tokenizer)
    model = pre.model
    model.eval()
    dev = torch.device("cpu")
    lab, mod = [np.zeros(0)], [np.zeros(0)]
    for b0 in range(0, rows.size, cfg.batch_size):
        r = rows[b0 : b0 + cfg.batch_size]
        b = to_device(data[r.tolist()], dev)
        gens = [torch.Generator().manual_seed(cfg.seed + int(i)) for i in r]
        pred = predict(model, pre.tokenizer, b, cfg.edge_rollouts, gens, top_p=cfg.top_p)
        side = sign * pred.xy[:, :, 0, :k, 1]  # (n, R, k): the ego's plans, toward the edge
        mod.append((side.max(-1) >= EDGE_PLAN_M).mean(-1))
        fut = sign * b["future_xy"][:, 0, :k, 1].numpy()  # (n, k): the expert label
        ok = b["future_valid"][:, 0, :k].numpy().astype(bool)
        lab.append((np.where(ok, fut, -np.inf).max(-1) >= EDGE_PLAN_M).astype(np.float64))
    return np.concatenate(lab), np.concatenate(mod)


def _plan_shares(expert: np.ndarray, model: np.ndarray, cfg: ProbeConfig) -> dict[str, Any]:
    if expert.size == 0 or cfg.edge_rollouts == 0:
        return {"expert": None, "model": None, "rollouts": cfg.edge_rollouts}
    return {
        "expert": float(expert.mean()),
        "model": float(model.mean()),
        "rollouts": cfg.edge_rollouts,
    }


def edge_plans(
    pre: Any, index: Any, rows: np.ndarray, sign: float, cfg: ProbeConfig
) -> dict[str, float | None]:
    """At the windows `rows` of `index`: the share of the expert labels and of the model's
    sampled plans (cfg.edge_rollouts per window, temperature 1, nucleus cfg.top_p; window r
    drawn from a generator seeded cfg.seed + r) whose ego moves at least EDGE_PLAN_M toward
    the edge on side `sign` (+1: the frame's +y) within EDGE_PLAN_S."""
    if rows.size == 0 or cfg.edge_rollouts == 0:
        return _plan_shares(np.zeros(0), np.zeros(0), cfg)
    return _plan_shares(*_edge_plan_hits(pre, index, rows, sign, cfg), cfg)


def edge_fit(pre: Any, index: Any, kinds: LabelKinds, cfg: ProbeConfig) -> dict[str, Any]:
    """Item 5 of the module docstring for one model on a round's labelled windows: per side
    ("plus" / "minus": the +y / -y side of the ego's t0 frame; highway-env's right / left),
    at the states with that side's road edge within cfg.edge_near_m and nearer than the
    other side's ("all"), and at those of them that are centred ("centred": |lane offset| <=
    EDGE_CENTRED_M, |heading error| < cfg.recovery_heading_rad[0]), the direction of the
    expert label's first token against the model's first-token mass: "back" = away from the
    edge, "away" = toward it (`direction_shares` with the lateral change signed away from
    the edge). Verlet tokenizers only."""
    tok = pre.tokenizer
    skipped = _skip_non_delta(tok)
    if skipped:
        return skipped
    if kinds.edge_plus is None or kinds.edge_minus is None or kinds.lane_offset is None:
        raise ProbeError("edge_fit: needs the labels' edge distances (round_label_kinds)")
    plus = np.asarray(kinds.edge_plus, np.float64)[index.scene]
    minus = np.asarray(kinds.edge_minus, np.float64)[index.scene]
    herr = np.abs(np.asarray(kinds.heading_error, np.float64)[index.scene])
    centred = (np.asarray(kinds.lane_offset, np.float64)[index.scene] <= EDGE_CENTRED_M) & (
        herr < cfg.recovery_heading_rad[0]
    )
    dy = tok.changes[:, 1].numpy()
    out: dict[str, Any] = {"windows": len(index), "top_p": cfg.top_p, "near_m": cfg.edge_near_m}
    for side, near, other, sign in (("plus", plus, minus, 1.0), ("minus", minus, plus, -1.0)):
        # One pass over the outer-lane windows; the centred ones are a subset of them.
        rows = np.nonzero((near <= cfg.edge_near_m) & (near < other))[0]
        lab, P, Q, ok = _first_tokens(pre, index, rows, cfg)
        kept = rows[ok]
        hits = (
            _edge_plan_hits(pre, index, kept, sign, cfg)
            if kept.size and cfg.edge_rollouts
            else (np.zeros(kept.size), np.zeros(kept.size))
        )
        out[side] = {}
        for subset, m in (("all", np.ones(kept.size, bool)), ("centred", centred[kept])):
            from_edge = np.broadcast_to(-sign * dy[None, :], (int(m.sum()), dy.shape[0]))
            out[side][subset] = {
                "states": int(m.sum()),
                "expert": direction_shares(_one_hot(lab[m], dy.shape[0]), from_edge),
                "model": direction_shares(P[m], from_edge),
                "model_top_p": direction_shares(Q[m], from_edge),
                "plans_to_edge": _plan_shares(hits[0][m], hits[1][m], cfg),
            }
    return out


def index_nll(pre: Any, index: Any, cfg: ProbeConfig) -> tuple[np.ndarray, np.ndarray]:
    """`window_nll` over every row of a WindowIndex, in batches of cfg.batch_size."""
    from motionlm.train.data import WindowData

    data = WindowData(index, pre.features, pre.tokenizer)
    sums, counts = [], []
    for lo in range(0, len(index), cfg.batch_size):
        s, c = window_nll(pre, data[list(range(lo, min(lo + cfg.batch_size, len(index))))])
        sums.append(s)
        counts.append(c)
    if not sums:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(sums), np.concatenate(counts)


def labelled_index(round_dir: Path, pre: Any, horizon_steps: int, cfg: ProbeConfig) -> Any:
    """The WindowIndex of a round's labelled windows as fine-tuning builds it (one window per
    label at the labelled state), capped at cfg.max_windows by a seeded sample."""
    from motionlm.train.data import Source, WindowError, WindowIndex

    f = pre.features
    H = f.history_steps
    label_tokens = max(1, min(f.future_tokens, horizon_steps // f.steps_per_token))
    src = Source(LabelledWindows(round_dir, H), centre="ego", name=round_dir.name, window_t0=H)
    try:
        ix = WindowIndex.build([src], f, 1, label_tokens)
    except WindowError as e:
        raise ProbeError(f"round {round_dir}: {e}") from None
    return _sample(ix, cfg.max_windows, cfg.seed)


def _sample(ix: Any, n: int, seed: int) -> Any:
    if len(ix) <= n:
        return ix
    rows = np.sort(np.random.default_rng(seed).choice(len(ix), n, replace=False))
    return ix.subset(rows)


def data_index(data_dir: Path, pre: Any, n: int, cfg: ProbeConfig) -> Any:
    """A seeded sample of n good-driving windows of the dataset, enumerated as fine-tuning
    does (`TrainConfig.finetune_defaults`: stride, first step, min future tokens)."""
    from motionlm.train.data import WindowError, WindowIndex, open_sources
    from motionlm.train.loop import TrainConfig

    t = TrainConfig.finetune_defaults()
    try:
        src = open_sources([data_dir], "good", tuple(t.good_labels), None)
        ix = WindowIndex.build(
            src, pre.features, t.window_stride, t.min_future_tokens, t.window_start_step
        )
    except WindowError as e:
        raise ProbeError(f"--data {data_dir}: {e}") from None
    return _sample(ix, n, cfg.seed)


def _nll_row(sums: np.ndarray, counts: np.ndarray, mask: np.ndarray | None = None) -> dict:
    m = np.ones(len(sums), bool) if mask is None else mask
    tok = float(counts[m].sum())
    return {
        "nll": float(sums[m].sum() / tok) if tok > 0 else None,
        "windows": int(m.sum()),
        "tokens": tok,
    }


# ----------------------------------------------------------------------------- the run


def round_dirs(run: Path) -> list[Path]:
    """RUN/rounds/NNN directories that hold a labels file, in round order."""
    root = run / "rounds"
    if not root.is_dir():
        raise ProbeError(f"{run} is not a DAgger run: no rounds/ directory")
    dirs = sorted(p for p in root.iterdir() if p.is_dir() and (p / LABELS_FILE).is_file())
    if not dirs:
        raise ProbeError(f"{root}: no round with a {LABELS_FILE}")
    return dirs


def resolve_model(spec: str, run: Path, round_dir: Path) -> str | None:
    """A --model entry: "init" (the run's config.json init), "round" (the round's DONE
    checkpoint; None when the round is unfinished) or a checkpoint path."""
    if spec == "init":
        try:
            init = json.loads((run / "config.json").read_text())["init"]
        except (OSError, json.JSONDecodeError, KeyError) as e:
            raise ProbeError(f"{run / 'config.json'}: no readable 'init' ({e})") from None
        return _existing(str(init), run)
    if spec == "round":
        done = round_dir / "DONE"
        if not done.is_file():
            return None
        try:
            return _existing(str(json.loads(done.read_text())["checkpoint"]), run)
        except (json.JSONDecodeError, KeyError) as e:
            raise ProbeError(f"{done}: no readable 'checkpoint' ({e})") from None
    return spec


def _existing(path: str, run: Path) -> str:
    """A checkpoint path as written (absolute, or relative to where the run was started):
    tried as given, then relative to the run's parent."""
    if Path(path).exists() or Path(path).is_absolute():
        return path
    alt = run.parent / path
    return str(alt) if alt.exists() else path


def probe_run(
    run: str | Path,
    data: str | Path | None = None,
    models: Sequence[str] = ("init", "round"),
    cfg: ProbeConfig = ProbeConfig(),
) -> dict[str, Any]:
    """The three measurements of the module docstring for every round of a run (JSON-ready).
    `models`: checkpoint paths or "init" / "round" (`resolve_model`); `data`: the good-driving
    dataset (None: items 2 and 3b are left out)."""
    from motionlm.checkpoint import CheckpointError, load_pretrained
    from motionlm.dataset import Dataset, DatasetError

    run = Path(run)
    dirs = round_dirs(run)
    ref = None
    data_ds = None
    if data is not None:
        try:
            data_ds = Dataset(Path(data))
        except (DatasetError, OSError) as e:
            raise ProbeError(f"--data {data}: {e}") from None
        ref = data_states(data_ds, cfg)
    loaded: dict[str, Any] = {}

    def load(path: str) -> Any:
        if path not in loaded:
            try:
                loaded[path] = load_pretrained(path)
            except (CheckpointError, OSError) as e:
                raise ProbeError(f"--model {path}: {e}") from None
        return loaded[path]

    report: dict[str, Any] = {
        "run": str(run),
        "data": None if data is None else str(data),
        "config": dataclasses.asdict(cfg),
        "thresholds": {
            "brake_mps": BRAKE_MPS,
            "speedup_mps": SPEEDUP_MPS,
            "kind_window_s": KIND_WINDOW_S,
            "lane_change_m": LANE_CHANGE_M,
        },
        "data_states": None if ref is None else {k: summarize(ref[k]) for k in STATE_KEYS},
        "rounds": [],
    }
    for rdir in dirs:
        kinds, arrays, meta = round_label_kinds(rdir)
        L = int(arrays["scene"].shape[0])
        names = list(meta.get("reasons", []))
        reasons = [names[int(i)] if 0 <= int(i) < len(names) else "?" for i in arrays["reason"]]
        cond_names = list(meta.get("condition_names", []))
        label_cond = (
            np.asarray(arrays["condition"], np.int64)
            if "condition" in arrays
            else np.full(L, -1, np.int64)
        )
        groups = [ALL, *cond_names]

        def label_mask(g: str, cond=label_cond, names=cond_names, n=L) -> np.ndarray:
            return np.ones(n, bool) if g == ALL else cond == names.index(g)

        entry: dict[str, Any] = {"round": int(rdir.name), "dir": str(rdir), "groups": {}}
        for g in groups:
            entry["groups"][g] = {"labels": label_content(kinds, reasons, label_mask(g))}
        if ref is not None:
            scenes = Dataset(rdir)
            scene_cond = list(meta.get("conditions", []))
            per: dict[str, list[dict[str, np.ndarray]]] = {g: [] for g in groups}
            for i in range(len(scenes)):
                sc = scenes[i]
                st = agent_states(sc, sc.ego, cfg.state_stride)
                per[ALL].append(st)
                if i < len(scene_cond) and scene_cond[i] in per:
                    per[scene_cond[i]].append(st)
            for g in groups:
                entry["groups"][g]["states"] = compare_states(_concat(per[g]), ref)
        entry["models"] = {}
        for spec in models:
            path = resolve_model(spec, run, rdir)
            if path is None:
                entry["models"][spec] = {"path": None, "skipped": "round not finished"}
                continue
            pre = load(path)
            lix = labelled_index(rdir, pre, int(meta.get("horizon_steps", 0)), cfg)
            sums, counts = index_nll(pre, lix, cfg)
            lab_rows = lix.scene  # item j of LabelledWindows is label j
            m_entry: dict[str, Any] = {"path": path, "groups": {}}
            for g in groups:
                gm = label_mask(g)[lab_rows]
                row = {"labelled": _nll_row(sums, counts, gm), "by_kind": {}}
                for k in LABEL_KINDS:
                    row["by_kind"][k] = _nll_row(sums, counts, gm & kinds.mask(k)[lab_rows])
                m_entry["groups"][g] = row
            m_entry["recovery"] = recovery_fit(pre, lix, kinds.heading_error, cfg)
            m_entry["edges"] = edge_fit(pre, lix, kinds, cfg)
            if data is not None:
                dix = data_index(Path(data), pre, max(1, len(lix)), cfg)
                ds_sums, ds_counts = index_nll(pre, dix, cfg)
                m_entry["data"] = _nll_row(ds_sums, ds_counts)
            entry["models"][spec] = m_entry
        report["rounds"].append(entry)
    return report


# ----------------------------------------------------------------------------- output


def _f(x: Any, nd: int = 2) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def _table_head(title: str, notes: Sequence[str], header: str) -> list[str]:
    """A section title, its notes (a paragraph each) and a markdown table header."""
    lines = [title, ""]
    for n in notes:
        lines += [n, ""]
    return [*lines, header, "|" + "---|" * (header.count("|") - 1)]


def _trio(d: dict) -> str:
    return " / ".join(_f(d[k]) for k in DIRECTIONS)


def render_markdown(report: dict[str, Any]) -> str:
    """probe.md: one section per round, a table per measurement (rows: groups)."""
    lines = [
        f"# DAgger probe: {report['run']}",
        "",
        f"good-driving data: {report['data'] or '(none: states and data NLL left out)'}",
        "",
        "Label kinds: braking / speeding = expert speed "
        f"{report['thresholds']['brake_mps']:g} m/s below / above the t0 speed within "
        f"{report['thresholds']['kind_window_s']:g} s; lane change = lateral displacement "
        f"> {report['thresholds']['lane_change_m']:g} m (t0 heading frame); cruise = none.",
        "",
    ]
    if report["data_states"]:
        lines += ["## Good-driving data states", "", "| quantity | n | mean | p5 | p50 | p95 |"]
        lines += ["|---|---|---|---|---|---|"]
        for k, s in report["data_states"].items():
            lines.append(
                f"| {k} ({STATE_UNITS[k]}) | {s['n']} | {_f(s['mean'])} | {_f(s['p5'])} | "
                f"{_f(s['p50'])} | {_f(s['p95'])} |"
            )
        lines.append("")
    for r in report["rounds"]:
        lines += [f"## Round {r['round']:03d}", "", "### Label content", ""]
        lines += [
            "| group | labels | braking | speeding | lane change | cruise | mean abs lateral m "
            "| reasons |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for g, gr in r["groups"].items():
            lc = gr["labels"]
            reasons = ", ".join(f"{k} {v:.2f}" for k, v in lc["reasons"].items()) or "-"
            lines.append(
                f"| {g} | {lc['labels']} | {_f(lc['braking_share'])} | "
                f"{_f(lc['speeding_share'])} | {_f(lc['lane_change_share'])} | "
                f"{_f(lc['cruise_share'])} | {_f(lc['mean_abs_lateral_m'])} | {reasons} |"
            )
        lines.append("")
        if any("states" in gr for gr in r["groups"].values()):
            lines += [
                "### Visited states vs the data",
                "",
                "| group | quantity | n | mean | p5 | p50 | p95 | data [p1, p99] | outside |",
                "|---|---|---|---|---|---|---|---|---|",
            ]
            for g, gr in r["groups"].items():
                for k, s in gr["states"].items():
                    rng = (
                        "-"
                        if s["data_p1"] is None
                        else f"[{_f(s['data_p1'])}, {_f(s['data_p99'])}]"
                    )
                    extra = f" (lead in {_f(s['with_lead_share'])})" if k == "lead_gap" else ""
                    lines.append(
                        f"| {g} | {k} ({STATE_UNITS[k]}){extra} | {s['n']} | {_f(s['mean'])} | "
                        f"{_f(s['p5'])} | {_f(s['p50'])} | {_f(s['p95'])} | {rng} | "
                        f"{_f(s['outside_share'])} |"
                    )
            lines.append("")
        if r["models"]:
            lines += [
                "### Fit: mean ego token NLL",
                "",
                "| model | group | labelled (windows) | braking | speeding | lane change | "
                "cruise | good data (windows) |",
                "|---|---|---|---|---|---|---|---|",
            ]
            for name, me in r["models"].items():
                if me.get("path") is None:
                    lines.append(f"| {name} | - | {me.get('skipped', '-')} | | | | | |")
                    continue
                for g, row in me["groups"].items():
                    kinds = " | ".join(
                        f"{_f(row['by_kind'][k]['nll'], 3)} ({row['by_kind'][k]['windows']})"
                        for k in LABEL_KINDS
                    )
                    d = me.get("data") if g == ALL else None
                    dtxt = "-" if d is None else f"{_f(d['nll'], 3)} ({d['windows']})"
                    lab = row["labelled"]
                    lines.append(
                        f"| {name} | {g} | {_f(lab['nll'], 3)} ({lab['windows']}) | {kinds} | "
                        f"{dtxt} |"
                    )
            lines.append("")
            rec = [(n, me["recovery"]) for n, me in r["models"].items() if "recovery" in me]
            if rec:
                lo, hi = report["config"]["recovery_heading_rad"]
                lines += _table_head(
                    f"### Recovery: first token at heading errors of {lo:g}-{hi:g} rad",
                    ["Share turning back / straight / away; bins toward the lane (expected)."],
                    "| model | states | expert | model | model, top-p | bins: expert / model / top-p "
                    "| p(expert token) |",
                )
                for name, rc in rec:
                    if "skipped" in rc:
                        lines.append(f"| {name} | - | {rc['skipped']} | | | | |")
                        continue

                    e, m, q = rc["expert"], rc["model"], rc["model_top_p"]
                    lines.append(
                        f"| {name} | {rc['states']} of {rc['windows']} | {_trio(e)} | {_trio(m)} | "
                        f"{_trio(q)} (p={rc['top_p']:g}) | {_f(e['bins_toward'])} / "
                        f"{_f(m['bins_toward'])} / {_f(q['bins_toward'])} | "
                        f"{_f(rc['p_expert_token'], 3)} |"
                    )
                lines.append("")
            edges = [(n, me["edges"]) for n, me in r["models"].items() if "edges" in me]
            if edges:
                near = report["config"]["edge_near_m"]
                lines += _table_head(
                    f"### Edges: first token in an outer lane (a road edge within {near:g} m)",
                    [
                        "Share moving away from the edge / holding / toward it; side plus = the "
                        "frame's +y (highway-env: the driver's right), minus = -y.",
                        f"Plans to the edge: the share moving {EDGE_PLAN_M:g} m toward it within "
                        f"{EDGE_PLAN_S:g} s (expert label / the model's sampled plans).",
                    ],
                    "| model | side | states | expert | model | model, top-p | plans to the edge |",
                )
                for name, ed in edges:
                    if "skipped" in ed:
                        lines.append(f"| {name} | - | - | {ed['skipped']} | | | |")
                        continue
                    for side, subset in ((a, b) for a in EDGE_SIDES for b in ("all", "centred")):
                        d = ed[side][subset]
                        lines.append(
                            f"| {name} | {side}, {subset} | {d['states']} | {_trio(d['expert'])} | "
                            f"{_trio(d['model'])} | {_trio(d['model_top_p'])} (p={ed['top_p']:g}) | "
                            f"{_f(d['plans_to_edge']['expert'])} / {_f(d['plans_to_edge']['model'])} |"
                        )
                lines.append("")
            paths = {n: me.get("path") for n, me in r["models"].items()}
            lines += [", ".join(f"{n}: {p}" for n, p in paths.items()), ""]
    return "\n".join(lines)


def write_probe(report: dict[str, Any], out: str | Path) -> Path:
    """Write OUT/probe.json and OUT/probe.md; returns OUT."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / PROBE_JSON).write_text(json.dumps(report, indent=2, sort_keys=False) + "\n")
    (out / PROBE_MD).write_text(render_markdown(report))
    return out
