"""Several robots along one belt: each with its own frame, tool, bins, model and tool peers."""
from __future__ import annotations

import numpy as np
import pytest

from cell.sim.lockstep_world import LockstepPlant
from cell.sim.objects import sample_object
from cell.sim.scenario import by_name, homogeneous, robot_geometry
from cell.sim.world import ConstantBelt, World
from tests.sim.test_world import scripted_picks

NS = 1_000_000_000
MS = 1_000_000
OFF = 1200.0  # robot 1 stands this far downstream of robot 0


def _objects(w: World) -> list[tuple]:
    return [(o.oid, o.state, o.bx, o.y, o.yaw, o.base_z) for o in w.objects]


# -- (a) one robot, built as today or with robot_offsets=(0.0,), is the same world -------------------
def test_a_world_built_as_today_is_bit_identical_to_one_with_a_single_robot_offset():
    sc = by_name("dense")
    a, b = World(sc, seed=7), World(sc, seed=7, robot_offsets=(0.0,))
    for t in range(1, 6):
        a.advance(t * NS)
        b.advance(t * NS)
        assert _objects(a) == _objects(b)
    assert a.truth.records == b.truth.records and len(b.sites) == 1


def test_a_lockstep_picks_are_identical_and_an_idle_second_robot_changes_nothing():
    runs = []
    for offsets in (None, (0.0,), (0.0, OFF)):
        kw = {} if offsets is None else {"robot_offsets": offsets}
        lp = LockstepPlant.build(by_name("paper-clean"), seed=4, **kw)
        lp.robot.configure(speed=100)
        scripted_picks(lp, 20.0)  # before anything reaches the belt end (which robot 1 moves)
        runs.append((lp.world.truth.records, _objects(lp.world)))
    assert any(r["kind"] == "attempt" for r in runs[0][0])
    assert any(r["kind"] == "picked" and r["robot"] == 0 for r in runs[0][0])
    assert runs[0] == runs[1] == runs[2]


# -- geometry -----------------------------------------------------------------------------------
def test_robot_k_stands_offset_downstream_with_its_own_installation_error():
    g = by_name("paper-clean").truth
    assert robot_geometry(g, 0, 0.0) is g
    shift = homogeneous(np.eye(3), (-OFF, 0.0, 0.0))
    exact = robot_geometry(g, 1, OFF, installation_error=False)
    assert np.allclose(exact.T_wr, g.T_wr @ shift, atol=1e-12)
    g1 = robot_geometry(g, 1, OFF)
    p = np.array([1165.0 + OFF, 20.0, 0.0])
    d = g1.to_robot(p) - g.to_robot(p - [OFF, 0.0, 0.0])
    assert 1.0 < np.linalg.norm(d) < 10.0  # small, but its own calibration must find it
    assert g1.bins_r == g.bins_r and g1.camera is g.camera


def test_the_belt_ends_as_far_past_the_last_robot_as_it_did_past_robot_0():
    one = World(by_name("paper-clean"), spawn=False)
    w = World(by_name("paper-clean"), belt=ConstantBelt(500.0), spawn=False, robot_offsets=(0.0, OFF, 2 * OFF))
    assert one.geometry.belt_end_x == 2000.0
    assert w.geometry.belt_end_x == one.geometry.belt_end_x + 2 * OFF
    assert [s.offset_mm for s in w.sites] == [0.0, OFF, 2 * OFF]
    assert w.sites[0].geometry is w.geometry and np.array_equal(w.geometry.T_wr, one.geometry.T_wr)
    obj = w.add_object(sample_object(np.random.default_rng(2), 0, "metal_can"), 2000.0 + 2 * OFF - 300.0, 0.0)
    w.advance(NS // 2)
    assert obj.state == "belt"  # past robot 0's old belt end, still riding
    w.advance(NS)
    assert obj.state == "gone" and w.truth.records[-1]["fate"] == "missed"
    with pytest.raises(ValueError):
        World(by_name("paper-clean"), spawn=False, robot_offsets=(100.0, OFF))


# -- (b) calibration touches at robot 1 --------------------------------------------------------------
def test_b_robot_1_jog_target_is_the_marker_in_its_own_true_frame():
    w = World(by_name("paper-clean"), belt=ConstantBelt(0.0), spawn=False, robot_offsets=(0.0, OFF))
    w.place_board(790.0 + OFF, -60.0, 10.0)
    g0, g1 = w.geometry, w.sites[1].geometry
    for m in (1, 2, 3, 4):
        x, y = w.marker_world(m)
        p1 = np.array(w.jog_target(m, "none", robot=1))
        assert np.allclose(g1.to_world(p1), [x, y, 0.0], atol=1e-9)
        p0 = g0.to_robot(np.array([x - OFF, y, 0.0]))  # robot 0's coordinates, shifted upstream
        assert 1.0 < np.linalg.norm(p1 - p0) < 10.0  # equal up to the fixed installation error
        exact = robot_geometry(g0, 1, OFF, installation_error=False).to_robot(np.array([x, y, 0.0]))
        assert np.allclose(exact, p0, atol=1e-9)
        noisy = np.array(w.jog_target(m, robot=1))  # the scenario's level: middle, limit 0.4 mm
        assert 0 < np.abs(noisy - p1).max() <= 0.4 + 1e-9
        for line in ("upstream", "downstream"):
            assert w.travel_to_line(m, line, robot=1) == pytest.approx(w.travel_to_line(m, line) + OFF, abs=1e-9)


def test_b_robot_1_touches_do_not_change_robot_0_touch_noise():
    def touches(with_robot_1: bool) -> list:
        w = World(by_name("paper-clean"), belt=ConstantBelt(0.0), spawn=False, robot_offsets=(0.0, OFF))
        w.place_board(790.0, 0.0, 0.0)
        out = []
        for m in (1, 2, 3, 4):
            out.append(w.jog_target(m))
            if with_robot_1:
                w.jog_target(m, robot=1)
        return out

    assert touches(False) == touches(True)
    today = World(by_name("paper-clean"), belt=ConstantBelt(0.0), spawn=False)
    today.place_board(790.0, 0.0, 0.0)
    assert [today.jog_target(m) for m in (1, 2, 3, 4)] == touches(True)


# -- (c), (d) robot 1 picks ----------------------------------------------------------------------
def _run(lp: LockstepPlant, t: int, ms: float, watch=None) -> int:
    end = t + int(ms * MS)
    while t < end:
        t += 2 * MS
        lp.advance(t)
        if watch is not None:
            watch()
    return t


def _robot_1_grasps_a_can(render: bool = False):
    lp = LockstepPlant.build(by_name("paper-clean"), spawn=False, start_belt=False, render=render,
                             robot_offsets=(0.0, OFF))
    w, site = lp.world, lp.world.sites[1]
    robot, plant = lp.robots[1], lp.plants[1]
    obj = sample_object(np.random.default_rng(1), 0, "metal_can")
    obj.width, obj.length, obj.height, obj.yaw, obj.mass_kg = 66.0, 115.0, 65.0, 0.0, 0.02
    w.add_object(obj, 1165.0 + OFF, 0.0)  # the middle of robot 1's window
    p = site.geometry.to_robot(np.array([1165.0 + OFF, 0.0, 32.0]))
    r = 90.0 + site._yaw_r - site.tool.spec.gripper_rotation_deg
    robot.configure(speed=100)
    plant.write("gripper", "target", 74.0)
    plant.write("gripper", "command", "move")
    assert robot.move(p[0], p[1], p[2], r).ok
    touched_by_0 = []

    def watch() -> None:
        if w.sites[0].tool.held is not None or w.sites[0].holding is not None:
            touched_by_0.append(lp.t_ns)

    t = _run(lp, 0, 1200, watch)
    plant.write("gripper", "force", 13.0)
    plant.write("gripper", "push_limit", 0.0)
    plant.write("gripper", "command", "push")
    t = _run(lp, t, 400, watch)
    assert 60.0 < plant.read("gripper", "position") < 66.0 and plant.read("gripper", "holding") == 1
    robot.move(p[0], p[1], p[2] + 100.0, r)
    t = _run(lp, t, 400, watch)
    assert obj.state == "held" and site.holding is obj and site.tool.held is obj
    return lp, obj, r, t, watch, touched_by_0


def test_c_robot_1_picks_into_its_own_bin_0():
    lp, obj, r, t, watch, touched_by_0 = _robot_1_grasps_a_can()
    robot, plant, site = lp.robots[1], lp.plants[1], lp.world.sites[1]
    bx, by, bz = site.geometry.bins_r[0]
    assert robot.move(bx, by, bz, r).ok
    t = _run(lp, t, 1500, watch)
    assert not robot.moving and obj.state == "held"
    plant.write("gripper", "target", 130.0)
    plant.write("gripper", "command", "move")
    t = _run(lp, t, 400, watch)
    recs = [x for x in lp.world.truth.records if x.get("oid") == obj.oid]
    fate = [x for x in recs if x["kind"] == "fate"]
    assert len(fate) == 1 and fate[0]["fate"] == "binned" and fate[0]["bin"] == 0 and fate[0]["robot"] == 1
    assert [x["robot"] for x in recs if x["kind"] == "picked"] == [1]
    assert [(x["result"], x["robot"]) for x in recs if x["kind"] == "attempt"] == [("held", 1)]  # robot 1's
    # robot 0's tool never touched it: its robot never moved, its fingers never closed
    assert not touched_by_0 and lp.robot.pose() == lp.robot.params.home
    assert lp.plant.read("gripper", "position") > 125.0 and lp.world.tool.held is None
    assert lp.plants[0] is lp.plant and lp.robots[0] is lp.robot and len(lp.plants) == len(lp.robots) == 2
    assert lp.robots[1].params.seed != lp.robot.params.seed


def test_d_an_object_held_by_robot_1_moves_with_robot_1s_tool_and_renders():
    lp, obj, r, t, watch, _ = _robot_1_grasps_a_can(render=True)
    w, site, robot = lp.world, lp.world.sites[1], lp.robots[1]

    def fingertips() -> np.ndarray:
        return np.array(site.to_world_tool(site.tool.gripper_point(site._tcp))[:2])

    xy0, g0 = np.array(w.object_xy(obj)), fingertips()
    x, y, z, rr = robot.pose()
    assert robot.move(x + 60.0, y - 40.0, z, rr).ok
    t = _run(lp, t, 800)
    xy1, g1 = np.array(w.object_xy(obj)), fingertips()
    assert obj.state == "held" and np.linalg.norm(g1 - g0) > 50.0
    assert np.allclose(xy1 - xy0, g1 - g0, atol=1e-6)  # carried rigidly by robot 1's fingers
    assert np.allclose(xy1, site.held_world(obj)[:2])
    assert w.sites[0].holding is None
    assert len(w.poll_frames()) > 30  # the camera kept rendering while robot 1 held it


def test_the_truth_counts_what_each_robot_binned_and_how_much_of_it_rightly() -> None:
    from cell.sim.truth import binned_by_robot

    recs = [{"kind": "spawn", "oid": 1, "label": "can"}, {"kind": "spawn", "oid": 2, "label": "can"},
            {"kind": "spawn", "oid": 3, "label": "bag"},
            {"kind": "fate", "oid": 1, "fate": "binned", "bin": 1, "robot": 0},
            {"kind": "fate", "oid": 2, "fate": "binned", "bin": 0, "robot": 1},  # a can in the plastic bin
            {"kind": "fate", "oid": 3, "fate": "binned", "bin": 0, "robot": 1},
            {"kind": "fate", "oid": 4, "fate": "missed"}]
    assert binned_by_robot(recs, {"can": 1, "bag": 0}, 3) == [(1, 1), (2, 1), (0, 0)]
