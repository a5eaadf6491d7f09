"""Scene schema validation and window cutting on hand-built scenes."""

from __future__ import annotations

import numpy as np
import pytest

from motionlm.features import FeatureConfig, from_frame, make_window, stack_windows, to_frame
from motionlm.scene import RoadMap, SceneError, wrap_angle
from tests.fixtures import straight_scene


def test_valid_scene_passes():
    straight_scene().validate()


@pytest.mark.parametrize(
    "field,mutate,message",
    [
        ("xy", lambda a: a.__setitem__((0, 5, 0), np.nan), "tracks.xy has a non-finite value"),
        ("heading", lambda a: a.__setitem__((1, 3), 4.0), "tracks.heading is not wrapped"),
        ("speed", lambda a: a.__setitem__((0, 0), np.inf), "tracks.speed has a non-finite"),
    ],
)
def test_invalid_values_are_named(field, mutate, message):
    s = straight_scene()
    arr = getattr(s.tracks, field).copy()
    mutate(arr)
    bad = s.replace(tracks=s.tracks.__class__(**{**s.tracks.__dict__, field: arr}))
    with pytest.raises(SceneError, match=message) as e:
        bad.validate()
    assert "hand-0" in str(e.value)


def test_wrong_shape_and_mask_dtype_are_named():
    s = straight_scene()
    bad = s.replace(
        tracks=s.tracks.__class__(**{**s.tracks.__dict__, "speed": s.tracks.speed[:, :-1]})
    )
    with pytest.raises(SceneError, match=r"tracks.speed has shape"):
        bad.validate()
    bad = s.replace(
        tracks=s.tracks.__class__(**{**s.tracks.__dict__, "valid": s.tracks.valid.astype(np.int8)})
    )
    with pytest.raises(SceneError, match=r"tracks.valid has dtype"):
        bad.validate()
    mv = s.road.valid.copy()
    mv[0, 0] = False
    bad = s.replace(road=s.road.__class__(**{**s.road.__dict__, "valid": mv}))
    with pytest.raises(SceneError, match=r"road.valid must be a prefix"):
        bad.validate()


def test_wrap_angle_range():
    a = np.linspace(-20, 20, 1001)
    w = wrap_angle(a)
    assert w.max() <= np.pi and w.min() > -np.pi
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-9)
    assert wrap_angle(np.array([-np.pi]))[0] == np.pi


def test_frame_round_trip():
    rng = np.random.default_rng(0)
    xy = rng.normal(size=(5, 7, 2)) * 50
    origin = np.array([12.0, -3.0, 0.7])
    np.testing.assert_allclose(from_frame(to_frame(xy, origin), origin), xy, atol=1e-9)


def test_window_contents_on_straight_road():
    cfg = FeatureConfig(num_modeled=2, num_context=3, num_polylines=4, future_tokens=4)
    w = make_window(straight_scene(), t0=20, centre=1, cfg=cfg)
    # Centre agent at the origin, nearest other agent next (agent 0 and 2 are both 10.8 m away;
    # ties keep index order).
    assert w.agent_index.tolist() == [1, 0, 2]
    np.testing.assert_allclose(w.start_xy[0], [0, 0], atol=1e-6)
    np.testing.assert_allclose(w.start_xy[1], [-10, -4], atol=1e-5)
    # Future at 2 Hz: 10 m per token at 20 m/s.
    np.testing.assert_allclose(w.future_xy[0, :, 0], [10, 20, 30, 40], atol=1e-4)
    np.testing.assert_allclose(w.prev_xy[0], [-10, 0], atol=1e-5)
    assert w.agent_valid.shape == (3, 11) and w.agent_valid.all()
    np.testing.assert_allclose(w.agent_feat[0, -1, 4], 20.0, atol=1e-5)  # vx
    assert w.map_valid[:2].all() and not w.map_valid[2:].any()


def test_window_masks_future_past_the_end_and_early_history():
    cfg = FeatureConfig(num_modeled=2, num_context=3, future_tokens=16)
    s = straight_scene(T=60)
    w = make_window(s, t0=3, centre=0, cfg=cfg)
    assert not w.agent_valid[0, :7].any() and w.agent_valid[0, 7:].all()
    # t0=3: future steps 8, 13, ..., valid while < 60 -> 11 tokens.
    assert w.future_valid[0].sum() == 11
    b = stack_windows([w, w])
    assert b["future_xy"].shape == (2, 2, 16, 2)
    one = stack_windows([w])  # the single-window fast path: the same arrays, copied
    for name, arr in one.items():
        assert arr.dtype == b[name].dtype and np.array_equal(arr, b[name][:1]), name
    one["agent_feat"][:] = 7.0
    assert not (w.agent_feat == 7.0).all()


def test_window_rejects_wrong_dt():
    with pytest.raises(ValueError, match="dt"):
        make_window(straight_scene(dt=0.2), 20, 0, FeatureConfig())


def test_map_kind_is_each_polylines_own_one_hot():
    """A lane centre and two kinds of lines: each polyline carries its own kind (the legacy
    "v1" encoding of older checkpoints set every present kind on every polyline)."""
    import dataclasses

    from motionlm.features import HIGHWAY_KINDS as MAP_KINDS

    sc = straight_scene()
    pts = np.concatenate([sc.road.points, sc.road.points[:1] + np.float32([0, 2])])  # 3 rows
    road = RoadMap(
        points=pts,
        valid=np.ones((3, 10), bool),
        kind=np.array([0, 1, 2], np.int8),  # centre, boundary_solid, boundary_striped
        speed_limit=np.full(3, 30.0, np.float32),
    )
    sc = dataclasses.replace(sc, road=road)
    cfg = FeatureConfig(num_modeled=2, num_context=3, num_polylines=4, future_tokens=4)
    w = make_window(sc, t0=20, centre=0, cfg=cfg)
    k = len(MAP_KINDS)
    onehot = w.map_feat[:3, :, 4 : 4 + k]  # rows in distance order: find each by its y
    y = w.map_feat[:3, 0, 1]
    got = {round(float(yy)): onehot[i] for i, yy in enumerate(y)}
    np.testing.assert_array_equal(got[0], np.tile([1, 0, 0], (10, 1)))  # centre, y = 0
    np.testing.assert_array_equal(got[4], np.tile([0, 1, 0], (10, 1)))
    np.testing.assert_array_equal(got[2], np.tile([0, 0, 1], (10, 1)))
    assert (w.map_feat[3] == 0).all()  # the padding row stays empty
    legacy = make_window(sc, 20, 0, dataclasses.replace(cfg, map_kinds="v1"))
    assert (legacy.map_feat[:3, :, 4 : 4 + k] == 1).all()
    np.testing.assert_array_equal(legacy.map_feat[..., :4], w.map_feat[..., :4])
    with pytest.raises(ValueError, match="map_kinds"):
        FeatureConfig(map_kinds="two_hot")


def test_velocity_start_equals_past_start_at_constant_velocity_and_leads_a_braking_agent():
    from motionlm.features import with_velocity_start

    cfg = FeatureConfig(num_modeled=2, num_context=3, num_polylines=4, future_tokens=4)
    sc = straight_scene()
    w = make_window(sc, t0=20, centre=1, cfg=cfg)
    wv = with_velocity_start(w, cfg.token_dt)
    np.testing.assert_allclose(wv.prev_xy, w.prev_xy, atol=1e-5)  # 20 m/s: both 10 m back
    # Agent 1 brakes at 4 m/s^2 from 20 m/s from t = 1 s on: at t0 = 2 s it moves at 16 m/s.
    # The position 0.5 s ago is 8.5 m back (its mean speed since was 17 m/s); the velocity
    # start puts prev 8 m back, so a zero-change Verlet token keeps 16 m/s, not 17.
    t = np.arange(sc.tracks.num_steps) * sc.dt
    tb = np.clip(t - 1.0, 0.0, None)
    sc.tracks.xy[1, :, 0] = 10.0 + 20.0 * t - 2.0 * tb**2
    sc.tracks.speed[1] = 20.0 - 4.0 * tb
    w = make_window(sc, t0=20, centre=1, cfg=cfg)
    wv = with_velocity_start(w, cfg.token_dt)
    np.testing.assert_allclose(w.prev_xy[0], [-8.5, 0], atol=1e-4)
    np.testing.assert_allclose(wv.prev_xy[0], [-8.0, 0], atol=1e-4)
    np.testing.assert_allclose(wv.start_xy, w.start_xy)  # only prev_xy changes
    np.testing.assert_allclose(wv.agent_feat, w.agent_feat)


def test_start_delta_velocity_windows_match_with_velocity_start():
    import dataclasses

    from motionlm.features import with_velocity_start

    cfg = FeatureConfig(num_modeled=2, num_context=3, num_polylines=4, future_tokens=4)
    sc = straight_scene()
    t = np.arange(sc.tracks.num_steps) * sc.dt
    tb = np.clip(t - 1.0, 0.0, None)
    sc.tracks.xy[1, :, 0] = 10.0 + 20.0 * t - 2.0 * tb**2  # brakes from 1 s on
    sc.tracks.speed[1] = 20.0 - 4.0 * tb
    vcfg = dataclasses.replace(cfg, start_delta="velocity")
    for t0 in (3, 20, 40):  # before the first full token of history, and after
        w, wv = make_window(sc, t0, 1, cfg), make_window(sc, t0, 1, vcfg)
        np.testing.assert_allclose(
            wv.prev_xy, with_velocity_start(w, cfg.token_dt).prev_xy, atol=1e-5
        )
        np.testing.assert_allclose(wv.agent_feat, w.agent_feat)
    with pytest.raises(ValueError, match="start_delta"):
        FeatureConfig(start_delta="future")
