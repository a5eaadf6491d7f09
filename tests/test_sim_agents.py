"""Sim agents: closed-loop rollouts of every agent on the real fixtures, the rollout file."""

from __future__ import annotations

import numpy as np
import pytest

from motionlm.agent.sim_agents import (
    SimAgentsError,
    agent_groups,
    constant_velocity_rollouts,
    encode_scenario_rollouts,
    load_rollouts,
    logged_rollouts,
    save_rollouts,
    simulate_agents,
    simulated_agents,
)
from motionlm.realdata import list_records, read_record
from tests.realdata_paths import AV2_DIR, WOMD_FILE


@pytest.fixture(scope="module")
def scenes():
    return {
        "womd": read_record(list_records("womd", [str(WOMD_FILE)])[0]),
        "av2": read_record(list_records("av2", [str(AV2_DIR)])[0]),
    }


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    import torch

    from motionlm.checkpoint import load_pretrained
    from tests.test_export import _tiny_checkpoint

    torch.set_num_threads(1)
    return load_pretrained(_tiny_checkpoint(tmp_path_factory.mktemp("sim")))


@pytest.mark.parametrize("fmt,agents,steps", [("womd", 50, 80), ("av2", 25, 60)])
def test_simulate_agents_shapes_determinism_and_start(scenes, tiny, fmt, agents, steps):
    sc = scenes[fmt]
    a = simulate_agents(tiny, sc, num_rollouts=2, seed=0)
    b = simulate_agents(tiny, sc, num_rollouts=2, seed=0)
    c = simulate_agents(tiny, sc, num_rollouts=2, seed=1)
    assert a.x.shape == (2, agents, steps) and a.valid.all() and not a.z.any()
    sim = simulated_agents(sc)
    assert len(sim) == agents  # every agent valid at current_step, all types
    assert np.array_equal(a.object_id, sc.tracks.track_id[sim])
    for k in ("x", "y", "heading"):
        assert np.array_equal(getattr(a, k), getattr(b, k))
    assert not np.array_equal(a.x, c.x)
    # The first step starts from the log's pose at current_step: 0.1 s of driving away.
    cs = sc.current_step
    d0 = np.hypot(a.x[:, :, 0] - sc.tracks.xy[sim, cs, 0], a.y[:, :, 0] - sc.tracks.xy[sim, cs, 1])
    speed = np.abs(sc.tracks.speed[sim, cs])
    assert np.all(d0 <= 0.1 * speed + 1.0), d0.max()
    assert np.median(d0) < 0.5
    # Rollouts differ from each other (sampling), and two rollouts share nothing after t0.
    assert not np.array_equal(a.x[0], a.x[1])


def test_groups_cover_every_agent_once(scenes):
    sc = scenes["womd"]
    sim = simulated_agents(sc)
    groups = agent_groups(sc, sim, sc.current_step, 4, 120.0)
    flat = np.concatenate(groups)
    assert sorted(flat.tolist()) == sorted(sim.tolist()) and len(flat) == len(set(flat.tolist()))
    assert all(1 <= len(g) <= 4 for g in groups)
    assert sc.tracks.role[groups[0][0]] & 1  # the SDC centres the first window
    print("groups", len(groups), [len(g) for g in groups])


def test_baselines_and_horizon(scenes):
    sc = scenes["av2"]
    log = logged_rollouts(sc, 3)
    cv = constant_velocity_rollouts(sc, 3, horizon_steps=80, clip_to_log=False)
    assert log.x.shape == (3, 25, 60) and cv.x.shape == (3, 25, 80)
    sim = simulated_agents(sc)
    ok = sc.tracks.valid[sim, 50]
    assert np.allclose(log.x[0, ok, 0], sc.tracks.xy[sim[ok], 50, 0])
    assert np.array_equal(log.valid[0], sc.tracks.valid[sim, 50:110])
    with pytest.raises(SimAgentsError, match="current_step is -1"):
        logged_rollouts(sc.replace(current_step=-1))


def test_save_load_round_trip_and_errors(scenes, tmp_path):
    sim = constant_velocity_rollouts(scenes["womd"], 2)
    path = save_rollouts(sim, tmp_path)
    assert path.name == f"{sim.scenario_id}.npz"
    back = load_rollouts(path)
    for k in ("object_id", "x", "y", "z", "heading", "valid"):
        assert np.array_equal(getattr(back, k), getattr(sim, k)), k
    assert (back.scenario_id, back.current_step, back.dt) == (sim.scenario_id, 10, 0.1)

    data = dict(np.load(path))
    bad = tmp_path / "bad.npz"
    np.savez(bad, **{k: v for k, v in data.items() if k != "heading"})
    with pytest.raises(SimAgentsError, match=r"bad\.npz: missing key 'heading'"):
        load_rollouts(bad)
    np.savez(bad, **{**data, "center_y": data["center_y"][:, :3]})
    with pytest.raises(SimAgentsError, match=r"bad\.npz: key 'center_y' must be float of shape"):
        load_rollouts(bad)
    np.savez(bad, **{**data, "extra": np.zeros(1)})
    with pytest.raises(SimAgentsError, match="unknown key 'extra'"):
        load_rollouts(bad)


def _submission_classes():
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    fd = descriptor_pb2.FileDescriptorProto(name="sim_test.proto", package="t", syntax="proto2")
    m = fd.message_type.add(name="SimulatedTrajectory")
    for num, name in ((2, "center_x"), (3, "center_y"), (4, "center_z"), (5, "heading")):
        f = m.field.add(name=name, number=num, type=F.TYPE_FLOAT, label=F.LABEL_REPEATED)
        f.options.packed = True
    m.field.add(name="object_id", number=6, type=F.TYPE_INT32, label=F.LABEL_OPTIONAL)
    j = fd.message_type.add(name="JointScene")
    j.field.add(
        name="simulated_trajectories",
        number=1,
        type=F.TYPE_MESSAGE,
        label=F.LABEL_REPEATED,
        type_name=".t.SimulatedTrajectory",
    )
    s = fd.message_type.add(name="ScenarioRollouts")
    s.field.add(name="scenario_id", number=1, type=F.TYPE_STRING, label=F.LABEL_OPTIONAL)
    s.field.add(
        name="joint_scenes",
        number=2,
        type=F.TYPE_MESSAGE,
        label=F.LABEL_REPEATED,
        type_name=".t.JointScene",
    )
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("t.ScenarioRollouts"))


def test_protobuf_wire_bytes_decode(scenes):
    import dataclasses

    sim = constant_velocity_rollouts(scenes["av2"], 2, horizon_steps=5)
    oid = sim.object_id.copy()
    oid[0] = -7  # negative int32 ids take ten bytes
    sim = dataclasses.replace(sim, object_id=oid)
    msg = _submission_classes().FromString(encode_scenario_rollouts(sim))
    assert msg.scenario_id == sim.scenario_id and len(msg.joint_scenes) == 2
    for r, js in enumerate(msg.joint_scenes):
        assert len(js.simulated_trajectories) == sim.num_objects
        for n, t in enumerate(js.simulated_trajectories):
            assert t.object_id == int(oid[n])
            assert np.array_equal(np.array(t.center_x, np.float32), sim.x[r, n])
            assert np.array_equal(np.array(t.heading, np.float32), sim.heading[r, n])
            assert len(t.center_z) == 5
