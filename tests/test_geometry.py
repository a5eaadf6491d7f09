"""motionlm.geometry: the car ahead in my lane, by hand and against the model's torch twin."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from motionlm import geometry
from motionlm.features import FeatureConfig, make_window, stack_windows
from motionlm.geometry import NO_LEAD, find_lead, time_to_collision
from motionlm.model import LEAD_NONE_GAP, ModelConfig, ModelInputs, MotionLM, lead_in_lane
from tests.fixtures import hand_scene, lane_lines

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


# ---------------------------------------------------------------- parity with the model


def _random_windows(seed: int, B: int = 48, N: int = 12) -> dict:
    """Model inputs of B random highway-like scenes (window frame): N agents on three lanes
    within +-60 m, headings within +-0.3 rad, 4-15 m long, some absent at t0. Only the
    current step and the fields the lead features read are meaningful."""
    rng = np.random.default_rng(seed)
    H = 11
    x = rng.uniform(-60, 60, (B, N))
    y = rng.choice([-4.0, 0.0, 4.0], (B, N)) + rng.uniform(-1.8, 1.8, (B, N))
    x[:, 0], y[:, 0] = 0.0, 0.0  # the centre agent at the frame origin
    h = rng.uniform(-0.3, 0.3, (B, N))
    h[:, 0] = 0.0
    speed = rng.uniform(0, 35, (B, N))
    f = np.zeros((B, N, H, 8), np.float32)
    f[..., 0], f[..., 1] = x[..., None], y[..., None]
    f[..., 2], f[..., 3] = np.cos(h)[..., None], np.sin(h)[..., None]
    f[..., 4], f[..., 5] = (speed * np.cos(h))[..., None], (speed * np.sin(h))[..., None]
    f[..., 6], f[..., 7] = rng.uniform(4, 15, (B, N))[..., None], 2.0
    valid = rng.random((B, N)) > 0.15
    return dict(
        agent_feat=f,
        agent_valid=np.repeat(valid[..., None], H, -1),
        map_feat=np.zeros((B, 1, 2, 8), np.float32),
        map_valid=np.zeros((B, 1, 2), bool),
        start_xy=np.stack([x, y], -1).astype(np.float32),
        start_heading=h.astype(np.float32),
        start_valid=valid,
    )


def _numpy_leads(batch: dict, A: int) -> geometry.Lead:
    """geometry.find_lead of each of the A modeled agents, S = (B, A), N = all agents."""
    cur = batch["agent_feat"][:, :, -1].astype(np.float64)  # (B, N, F)
    N = cur.shape[1]
    here = batch["start_valid"] & batch["agent_valid"][:, :, -1]  # (B, N)
    ok = here[:, None, :] & (np.arange(N)[None, :] != np.arange(A)[:, None])  # (B, A, N)
    heading = np.arctan2(cur[..., 3], cur[..., 2])
    return find_lead(
        cur[:, :A, 0:2],
        heading[:, :A],
        cur[:, :A, 6],
        cur[:, None, :, 0:2],
        cur[:, None, :, 6],
        ok,
        vel=cur[:, :A, 4:6],
        other_vel=cur[:, None, :, 4:6],
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_model_lead_features_match_geometry_on_random_scenes(seed):
    """The torch lead features inside the model and the numpy definition agree: the same lead
    slot, bumper gap, closing speed, inverse TTC and lateral offset for every modeled agent."""
    cfg = ModelConfig(vocab_size=16, num_modeled=4, d_model=16, num_heads=2, num_latents=4)
    torch.manual_seed(0)
    enc = MotionLM(cfg).encoder.eval()
    batch = _random_windows(seed)
    inputs = ModelInputs.from_batch(batch)
    with torch.no_grad():
        rel, ok = enc._relative(inputs)
        idx, present, _, _, _ = lead_in_lane(rel, ok, inputs.agent_feat[:, :4, -1, 6])
        feat = enc._lead(inputs).numpy()  # (B, A, 5)
    lead = _numpy_leads(batch, cfg.num_modeled)
    torch_index = np.where(present.numpy() > 0, idx[..., 0].numpy(), NO_LEAD)
    assert lead.present.sum() > 50 and (~lead.present).sum() > 10  # both cases are exercised
    np.testing.assert_array_equal(torch_index, lead.index)
    np.testing.assert_array_equal(feat[..., 0], lead.present)
    gap = np.where(lead.present, np.clip(lead.gap, 0.0, LEAD_NONE_GAP), LEAD_NONE_GAP)
    np.testing.assert_allclose(feat[..., 1] * 20.0, gap, atol=1e-4)
    np.testing.assert_allclose(feat[..., 2] * 20.0, lead.closing, atol=1e-4)
    np.testing.assert_allclose(feat[..., 3], lead.inverse_ttc, atol=1e-5)
    np.testing.assert_allclose(feat[..., 4] * geometry.LANE_HALF_WIDTH, lead.lat, atol=1e-4)


def test_model_lead_is_the_geometry_lead_of_the_logged_scene():
    """Through the feature pipeline: a world-frame scene with headings off the x axis, cut into
    the ego's window; the model's lead slot names the same track as find_lead on the scene's
    world-frame arrays at t0, in the ego's heading frame."""
    rng = np.random.default_rng(5)
    A, T, t0 = 9, 30, 20
    h = rng.uniform(0.4, 0.8, A)  # the whole road turned ~35 degrees, a little weaving
    s = rng.uniform(-40, 40, A)
    s[0] = 0.0
    d = rng.choice([-4.0, 0.0, 4.0], A) + rng.uniform(-1.5, 1.5, A)
    d[0] = 0.0
    v = rng.uniform(10, 30, A)
    t = np.arange(T) * 0.1
    u = np.array([np.cos(0.6), np.sin(0.6)])
    n = np.array([-u[1], u[0]])
    xy = (s[:, None, None] + v[:, None, None] * t[None, :, None]) * u + d[:, None, None] * n
    scene = hand_scene(
        xy,
        lane_lines((0.0,), -100, 100, 5),
        heading=np.repeat(h[:, None], T, 1),
        speed=v[:, None],
        scene_id="turned",
    )
    features = FeatureConfig(num_modeled=1, num_context=A, num_polylines=1)
    w = make_window(scene, t0, 0, features)
    cfg = ModelConfig.for_features(features, 16, d_model=16, num_heads=2, num_latents=4)
    with torch.no_grad():
        enc = MotionLM(cfg).encoder.eval()
        inputs = ModelInputs.from_batch(stack_windows([w]))
        rel, ok = enc._relative(inputs)
        idx, present, *_ = lead_in_lane(rel, ok, inputs.agent_feat[:, :1, -1, 6])
    tr = scene.tracks
    others = np.arange(A) != 0
    lead = find_lead(tr.xy[0, t0], tr.heading[0, t0], tr.length[0], tr.xy[:, t0], tr.length, others)
    assert bool(lead.present) and present.item() == 1.0
    assert w.agent_index[idx.item()] == int(lead.index)
