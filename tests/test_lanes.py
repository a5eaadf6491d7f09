"""`motionlm.lanes`: the car ahead in my lane on lane graphs (curves, successors, junctions),
the band fallback off lanes, road edges, and the same numbers in the model and in numpy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from motionlm import geometry, lanes
from motionlm.realdata.polylines import resample_pieces


def _map(polys: list[np.ndarray], P: int = 10) -> tuple[torch.Tensor, torch.Tensor]:
    xy = np.zeros((1, len(polys), P, 2), np.float32)
    mv = np.zeros((1, len(polys), P), bool)
    for i, p in enumerate(polys):
        xy[0, i, : len(p)] = p
        mv[0, i, : len(p)] = True
    return torch.from_numpy(xy), torch.from_numpy(mv)


def _arc(r: float, n: int = 400) -> np.ndarray:
    """A left-turning arc of radius r starting at (0, 0) heading +x (centre (0, r))."""
    th = np.linspace(-np.pi / 2, np.pi / 2, n)
    return np.stack([r * np.cos(th), r * np.sin(th) + r], 1)


def _on_arc(r: float, s: float) -> tuple[np.ndarray, float]:
    """Position and heading s metres along the arc of radius r."""
    th = -np.pi / 2 + s / r
    return np.array([r * np.cos(th), r * np.sin(th) + r]), th + np.pi / 2


def _lead(agents: list[tuple[np.ndarray, float]], polys: list[np.ndarray], speeds=None):
    pos = torch.tensor(np.stack([p for p, _ in agents])[None], dtype=torch.float32)
    hd = torch.tensor([[h for _, h in agents]], dtype=torch.float32)
    n = len(agents)
    v = np.zeros((1, n, 2), np.float32)
    if speeds is not None:
        for i, ((_, h), sp) in enumerate(zip(agents, speeds)):
            v[0, i] = [sp * np.cos(h), sp * np.sin(h)]
    xy, mv = _map(polys)
    lead, m = lanes.lane_lead(
        pos,
        hd,
        torch.full((1, n), 4.0),
        torch.from_numpy(v),
        torch.ones(1, n, dtype=torch.bool),
        xy,
        mv,
        torch.ones(1, xy.shape[1], dtype=torch.bool),
        1,
    )
    return lead, m


def _two_curved_lanes() -> list[np.ndarray]:
    # inner lane radius 50 m, outer 53.5 m: both cut into 10-point pieces of 45 m
    return [p for r in (50.0, 53.5) for p in resample_pieces(_arc(r))]


def test_curved_lane_lead_is_in_my_lane_not_the_one_the_heading_line_crosses():
    me = _on_arc(50.0, 10.0)
    lead_car = _on_arc(50.0, 40.0)  # 30 m further along my lane: 4.4 m off my heading line
    # a car on the outer lane just where my heading line crosses it, 25 m ahead
    ahead = me[0] + 25.0 * np.array([np.cos(me[1]), np.sin(me[1])])
    th = np.arctan2(ahead[1] - 53.5, ahead[0])
    outer = (np.array([53.5 * np.cos(th), 53.5 * np.sin(th) + 53.5]), th + np.pi / 2)
    lead, m = _lead([me, lead_car, outer], _two_curved_lanes(), speeds=[10.0, 6.0, 10.0])
    assert bool(lead.present[0, 0]) and int(lead.index[0, 0]) == 1
    assert bool(lead.along_lane[0, 0])
    # bumper gap along the lane: 30 m of arc (to 5 cm of the 5 m chord resampling) - 4 m
    assert abs(float(lead.gap[0, 0]) - 26.0) < 0.1
    assert abs(float(lead.closing[0, 0]) - (10.0 - 6.0 * np.cos(30.0 / 50.0))) < 1e-3
    # the heading band would have picked nothing (the lead is 8.6 m to my left) or the outer car
    _, lat = geometry.relative_position(me[0], me[1], np.stack([lead_car[0], outer[0]]))
    assert abs(lat[0]) > geometry.LANE_HALF_WIDTH
    assert m.on_lane.all() and int(m.poly[0, 2]) != int(m.poly[0, 0])


def test_lead_across_lane_pieces_is_found_through_successors():
    me = _on_arc(50.0, 5.0)
    far = _on_arc(50.0, 100.0)  # three pieces further
    lead, m = _lead([me, far], _two_curved_lanes())
    assert int(m.poly[0, 1]) - int(m.poly[0, 0]) == 2  # on the third piece
    assert bool(lead.present[0, 0]) and abs(float(lead.gap[0, 0]) - (95.0 - 4.0)) < 0.3


def test_car_behind_or_beside_is_no_lead_and_an_oncoming_lane_does_not_match():
    straight = [p for y in (0.0, 3.5) for p in resample_pieces(np.array([[0, y], [200, y]]))]
    me = (np.array([50.0, 0.0]), 0.0)
    behind = (np.array([30.0, 0.0]), 0.0)
    beside = (np.array([60.0, 3.5]), 0.0)
    oncoming = (np.array([70.0, 0.3]), np.pi)  # in my lane's band, driving against it
    lead, m = _lead([me, behind, beside, oncoming], straight)
    assert not bool(m.on_lane[0, 3])  # 180 degrees off every lane: not on a lane
    assert not bool(lead.present[0, 0])
    # the same car driving my way is my lead
    lead, _ = _lead([me, behind, beside, (oncoming[0], 0.0)], straight)
    assert int(lead.index[0, 0]) == 3 and abs(float(lead.gap[0, 0]) - 16.0) < 1e-3


def test_junction_crossing_lane_is_not_my_path():
    """A lane crossing mine at a right angle, with a car on it 15 m ahead of me on my heading
    line: it is on another lane, not on a successor of mine."""
    mine = resample_pieces(np.array([[0.0, 0.0], [100.0, 0.0]]))
    cross = resample_pieces(np.array([[30.0, -50.0], [30.0, 50.0]]))
    me = (np.array([15.0, 0.0]), 0.0)
    crossing = (np.array([30.0, 0.5]), np.pi / 2)
    lead, m = _lead([me, crossing], mine + cross)
    assert bool(m.on_lane[0, 1]) and int(m.poly[0, 1]) >= len(mine)
    assert not bool(lead.present[0, 0])
    # the band definition takes it for a lead
    band = geometry.find_lead(me[0], 0.0, 4.0, crossing[0][None], np.array([4.0]), np.array([True]))
    assert int(band.index) == 0


def test_off_lane_agent_falls_back_to_the_band():
    straight = resample_pieces(np.array([[0.0, 0.0], [100.0, 0.0]]))
    me = (np.array([20.0, 10.0]), 0.0)  # 10 m off the lane
    other = (np.array([32.0, 10.5]), 0.0)
    lead, m = _lead([me, other], straight)
    assert not bool(m.on_lane[0, 0])
    assert bool(lead.present[0, 0]) and not bool(lead.along_lane[0, 0])
    assert abs(float(lead.gap[0, 0]) - 8.0) < 1e-4


def test_edge_distances_use_road_edges_left_and_right():
    edges = [np.array([[0.0, y], [100.0, y]]) for y in (-2.0, 5.0)]
    xy, mv = _map([np.stack([np.linspace(0, 100, 10), np.full(10, y)], 1) for y in (-2.0, 5.0)])
    pos = torch.tensor([[[50.0, 0.5]]])
    left, right, hl, hr = lanes.edge_distances(
        pos, torch.zeros(1, 1), xy, mv, torch.ones(1, 2, dtype=torch.bool)
    )
    assert len(edges) == 2
    assert abs(float(left) - 4.5) < 1e-4 and abs(float(right) - 2.5) < 1e-4
    assert bool(hl) and bool(hr)


@pytest.fixture(scope="module")
def curved_window():
    """A Scene on the two curved lanes (as a dataset stores it) and its window."""
    from motionlm.features import FeatureConfig, make_window
    from motionlm.scene import MAP_KINDS, AgentTracks, RoadMap, Scene

    polys = _two_curved_lanes()
    P = 10
    pts = np.zeros((len(polys), P, 2), np.float32)
    val = np.zeros((len(polys), P), bool)
    for i, p in enumerate(polys):
        pts[i, : len(p)], val[i, : len(p)] = p, True
    road = RoadMap(
        points=pts,
        valid=val,
        kind=np.full(len(polys), MAP_KINDS.index("centre"), np.int8),
        speed_limit=np.zeros(len(polys), np.float32),
    )
    T = 12
    states = [(10.0, 50.0), (40.0, 50.0), (25.0, 53.5)]  # (arc position, radius)
    xy = np.zeros((3, T, 2), np.float32)
    hd = np.zeros((3, T), np.float32)
    for a, (s0, r) in enumerate(states):
        for t in range(T):
            p, h = _on_arc(r, s0 + 1.0 * t)  # 10 m/s
            xy[a, t], hd[a, t] = p, np.arctan2(np.sin(h), np.cos(h))
    tr = AgentTracks(
        xy=xy,
        heading=hd,
        speed=np.full((3, T), 10.0, np.float32),
        valid=np.ones((3, T), bool),
        crashed=np.zeros((3, T), bool),
        on_road=np.ones((3, T), bool),
        length=np.full(3, 4.0, np.float32),
        width=np.full(3, 2.0, np.float32),
        agent_type=np.zeros(3, np.int8),
        driver=np.zeros(3, np.int8),
        track_id=np.arange(3, dtype=np.int32),
    )
    sc = Scene("curve", "test", 0, 0.1, 0, tr, road).validate()
    cfg = FeatureConfig(num_modeled=2, num_context=3, future_tokens=1)
    return sc, make_window(sc, 10, 0, cfg)


def test_window_lanes_and_the_model_agree(curved_window):
    from motionlm.model import ModelConfig, ModelInputs, MotionLM

    sc, w = curved_window
    r = lanes.window_lanes(w, num_queries=2)
    slot = int(r["index"][0])
    assert slot >= 0 and int(w.agent_index[slot]) == 1  # the car ahead on my lane
    model = MotionLM(
        ModelConfig(d_model=16, num_heads=2, num_latents=4, num_modeled=2, future_tokens=1)
    )
    from motionlm.features import stack_windows

    with torch.no_grad():
        lead = model.encoder._lead(ModelInputs.from_batch(stack_windows([w])))[0].numpy()
    assert lead[0, 0] == 1.0
    assert abs(lead[0, 1] * 20.0 - float(r["gap"][0])) < 1e-4  # gap / 20 m
    assert abs(lead[0, 2] * 20.0 - float(r["closing"][0])) < 1e-4
    # numpy users of a Scene get the same lead
    got = lanes.scene_lead(sc, 0, np.array([10]))
    assert bool(got["present"][10]) and int(got["index"][10]) == 1
    assert abs(float(got["gap"][10]) - float(r["gap"][0])) < 1e-4


def test_real_map_curved_lane_lead_is_in_my_lane_not_the_next_one():
    """WOMD fixture 637f20cafde22ff8, step 42: car 1691 waits at the start of a right turn.
    Along its lane, which curves 90 degrees to the right, the car ahead is 1668 (through the
    turn, heading -86 degrees relative, ~26 m of lane ahead). 1677 crosses 13 m in front of
    1691, 1.9 m to its left, on the next lane of the road it turns into: the heading band
    takes it for the lead; the lane graph does not."""
    from motionlm.features import FeatureConfig, make_window
    from motionlm.realdata import list_records, read_record
    from tests.realdata_paths import WOMD_FILE

    sc = read_record(list_records("womd", [str(WOMD_FILE)])[0])
    ids = [int(i) for i in sc.tracks.track_id]
    me = ids.index(1691)
    cfg = FeatureConfig(num_modeled=1, num_context=16, num_polylines=32, future_tokens=1)
    w = make_window(sc, 42, me, cfg)
    slot = {ids[int(a)]: s for s, a in enumerate(w.agent_index) if a >= 0}
    r = lanes.window_lanes(w, num_queries=len(w.agent_index))
    lead = int(r["index"][0])
    assert ids[int(w.agent_index[lead])] == 1668
    assert bool(r["along_lane"][0]) and 20.0 < float(r["gap"][0]) < 35.0
    rel_heading = np.degrees(np.arctan2(w.agent_feat[lead, -1, 3], w.agent_feat[lead, -1, 2]))
    assert rel_heading < -80.0  # the lead is through the curve
    ok = w.start_valid.copy()
    ok[0] = False
    band = geometry.find_lead(
        w.start_xy[0],
        w.start_heading[0],
        w.agent_feat[0, -1, 6],
        w.start_xy,
        w.agent_feat[:, -1, 6],
        ok,
    )
    assert ids[int(w.agent_index[int(band.index)])] == 1677  # the band's pick: the next lane
    assert bool(r["on_lane"][slot[1677]])  # 1677 is on a lane, just not on 1691's path
    # the same numbers through a Scene (what metrics and gates call)
    got = lanes.scene_lead(sc, me, np.array([42]))
    assert ids[int(got["index"][42])] == 1668
