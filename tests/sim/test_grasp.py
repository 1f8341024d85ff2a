"""Grasp rules: what succeeds, what fails, and what the sensors read then."""
from __future__ import annotations

import math

from tests.sim.helpers import cup_pose_over, gripper_pose_over, lift, put, run, still_world


def grip(w, obj, opening, force, **pose_kw):
    w.tool_cmd.gripper_mode, w.tool_cmd.gripper_target_mm = "move", opening
    w.tool_pose.pose = gripper_pose_over(w, obj, **pose_kw)
    w.tool_pose.pose = (*w.tool_pose.pose[:2], w.tool_pose.pose[2] + 100, w.tool_pose.pose[3])
    run(w, 500)  # open above the object
    lift(w, -100)  # descend
    run(w, 50)
    w.tool_cmd.gripper_mode, w.tool_cmd.gripper_force_n = "push", force
    run(w, 400)  # close dwell


def results(w):
    return [r["result"] for r in w.truth.records if r["kind"] == "attempt"]


def fates(w):
    return {r["oid"]: r for r in w.truth.records if r["kind"] == "fate"}


def test_centred_grip_right_opening_and_force_holds_and_bins():
    w = still_world()
    obj = put(w, "plastic_bottle", yaw=20.0, width=65.0, length=210.0, height=63.0, mass_kg=0.03)
    grip(w, obj, 1.08 * 65.0, 10.0)
    s = w.tool_sensors()
    assert results(w) == ["held"]
    assert 55.0 < s.finger_mm < 65.0  # the object's width, a little squeezed
    assert s.gripper_holding
    lift(w)
    run(w, 200)
    assert obj.state == "held"
    # carry over bin 1 and open
    bx, by, bz = w.geometry.bins_r[1]
    x, y, z, r = w.tool_pose.pose
    w.tool_pose.pose = (bx, by, bz + 30, r)
    run(w, 100)
    w.tool_cmd.gripper_mode, w.tool_cmd.gripper_target_mm = "move", 110.0
    run(w, 300)
    f = fates(w)[obj.oid]
    assert f["fate"] == "binned" and f["bin"] == 1
    assert w.tool_sensors().finger_mm > 100.0


def test_miss_beyond_the_across_limit_squeezes_out_and_fingers_close_empty():
    w = still_world()
    obj = put(w, "plastic_bottle", width=65.0, length=210.0, height=63.0)
    grip(w, obj, 72.0, 10.0, across=0.4 * 210.0)  # pads near the bottle's end
    assert results(w) == ["squeezed_out"]
    assert w.tool_sensors().finger_mm < 2.0  # nothing between the fingers
    assert not w.tool_sensors().gripper_holding
    lift(w)
    run(w, 200)
    assert obj.state == "belt"


def test_off_along_the_closing_axis_by_more_than_the_clearance_collides():
    w = still_world()
    obj = put(w, "metal_can", width=66.0, length=115.0, height=65.0)
    grip(w, obj, 72.0, 13.0, along=8.0)  # (72 - 66) / 2 = 3 mm of room, 8 mm off
    assert results(w) == ["collision"]
    assert w.tool_sensors().finger_mm < 2.0


def test_too_narrow_an_opening_lands_a_finger_on_the_object():
    w = still_world()
    obj = put(w, "plastic_bottle", width=70.0, length=220.0, height=68.0)
    x0, y0 = w.object_xy(obj)
    grip(w, obj, 60.0, 10.0)
    assert results(w) == ["collision"]
    assert w.tool_sensors().finger_mm < 2.0
    assert (x0, y0) != w.object_xy(obj)  # pushed aside


def test_glass_pressed_too_hard_breaks():
    w = still_world()
    obj = put(w, "glass_bottle", width=65.0, length=240.0, height=64.0, max_force=30.0, mass_kg=0.35)
    grip(w, obj, 70.0, 45.0)
    assert results(w) == ["broken"]
    assert fates(w)[obj.oid]["fate"] == "broken"
    assert w.tool_sensors().finger_mm < 2.0


def test_glass_with_its_recipe_force_holds_but_too_little_force_slips_on_lift():
    w = still_world()
    ok = put(w, "glass_bottle", width=65.0, length=240.0, height=64.0, max_force=30.0, mass_kg=0.40)
    grip(w, ok, 70.0, 20.0)
    assert results(w) == ["held"]
    w2 = still_world()
    weak = put(w2, "glass_bottle", width=65.0, length=240.0, height=64.0, max_force=30.0, mass_kg=0.40)
    grip(w2, weak, 70.0, 4.0)
    assert w2.tool_sensors().finger_mm > 50.0  # closed on it ...
    lift(w2)
    run(w2, 450)
    assert weak.state == "belt"  # ... but it came out of the fingers on the lift
    assert w2.tool_sensors().finger_mm < 2.0
    assert any(r["kind"] == "fell_on_belt" for r in w2.truth.records)


def test_fingers_above_the_object_close_on_air():
    w = still_world()
    obj = put(w, "metal_can", width=66.0, length=115.0, height=65.0)
    grip(w, obj, 75.0, 13.0, depth=-10.0)
    assert results(w) == []
    assert w.tool_sensors().finger_mm < 2.0


def suck(w, obj, ms=400.0, **kw):
    w.tool_pose.pose = cup_pose_over(w, obj, **kw)
    w.tool_cmd.valve_on = True
    run(w, ms)


def test_suction_on_a_flat_non_porous_carton_seals_and_lifts():
    w = still_world()
    obj = put(w, "carton", width=90.0, length=160.0, height=60.0, porous=False, flat=True, mass_kg=0.05)
    suck(w, obj)
    v = w.tool_sensors().vacuum_kpa
    assert -82.0 < v < -70.0
    lift(w)
    run(w, 100)
    assert obj.state == "held" and results(w) == ["held"]
    w.tool_cmd.valve_on = False
    run(w, 300)
    assert obj.state != "held"
    assert w.tool_sensors().vacuum_kpa > -3.0


def test_suction_on_a_porous_carton_reads_weak_vacuum_and_does_not_lift():
    w = still_world()
    obj = put(w, "carton", width=90.0, length=160.0, height=60.0, porous=True, flat=True, mass_kg=0.05)
    suck(w, obj)
    v = w.tool_sensors().vacuum_kpa
    assert -20.0 < v < -5.0  # a leak: far from the -60 kPa a recipe wants
    lift(w)
    run(w, 100)
    assert obj.state == "belt" and results(w) == ["no_seal"]
    assert w.tool_sensors().vacuum_kpa > -5.0  # cup in free air


def test_suction_beside_the_object_reads_almost_nothing():
    w = still_world()
    obj = put(w, "carton", width=90.0, length=160.0, height=60.0, porous=False, flat=True)
    suck(w, obj, dy=120.0)
    assert w.tool_sensors().vacuum_kpa > -5.0


def test_a_leaking_cup_reads_weak_vacuum():
    w = still_world()
    w.tool.cup_leak = 0.7
    obj = put(w, "carton", width=90.0, length=160.0, height=60.0, porous=False, flat=True)
    suck(w, obj)
    assert -30.0 < w.tool_sensors().vacuum_kpa < -15.0
    lift(w)
    run(w, 100)
    assert obj.state == "belt"


def test_gripping_a_film_bag_is_the_wrong_tool_and_mostly_fails():
    held = 0
    for seed in range(20):
        w = still_world(seed=seed)
        obj = put(w, "bag", width=100.0, length=220.0, height=12.0, yaw=0.0)
        grip(w, obj, 115.0, 10.0, depth=8.0)
        held += results(w) == ["held"]
    assert 0 < held < 12  # wrong_tool_success 0.25


def test_release_over_no_bin_drops_on_the_floor():
    w = still_world()
    obj = put(w, "metal_can", width=66.0, length=115.0, height=65.0, mass_kg=0.02)
    grip(w, obj, 72.0, 13.0)
    lift(w)
    run(w, 100)
    w.tool_pose.pose = (-400.0, -300.0, -850.0, w.tool_pose.pose[3])  # beside the bins, off the belt
    run(w, 50)
    w.tool_cmd.gripper_mode, w.tool_cmd.gripper_target_mm = "move", 120.0
    run(w, 300)
    assert fates(w)[obj.oid]["fate"] == "dropped"


def test_moving_belt_carries_a_held_object_only_with_the_tool():
    w = still_world(speed=104.0)
    obj = put(w, "metal_can", x=1100.0, width=66.0, length=115.0, height=65.0, mass_kg=0.02)
    w.tool_cmd.gripper_mode, w.tool_cmd.gripper_target_mm = "move", 74.0
    run(w, 400)
    w.tool_pose.pose = gripper_pose_over(w, obj)
    w.tool_cmd.gripper_mode, w.tool_cmd.gripper_force_n = "push", 13.0
    run(w, 60)  # the fingers reach it within 40 ms: the belt moved ~4 mm along the can
    assert results(w) == ["held"]
    x0 = w.object_xy(obj)[0]
    run(w, 500)
    assert math.isclose(w.object_xy(obj)[0], x0, abs_tol=0.01)  # held: the belt no longer moves it


def test_a_touching_neighbour_under_a_finger_makes_the_grasp_fail():
    w = still_world()
    obj = put(w, "metal_can", width=66.0, length=115.0, height=65.0, yaw=0.0)
    put(w, "metal_can", y=70.0, width=66.0, length=115.0, height=65.0, yaw=0.0)  # touching, side by side
    grip(w, obj, 74.0, 13.0)
    assert results(w) == ["collision_neighbour"]
    assert w.tool_sensors().finger_mm < 2.0


def test_an_object_with_another_on_top_cannot_be_gripped():
    w = still_world()
    low = put(w, "carton", width=90.0, length=180.0, height=40.0, yaw=0.0)
    top = put(w, "bag", x=1165.0 + 70.0, width=80.0, length=100.0, height=8.0, base_z=32.0)
    top.under = low.oid
    grip(w, low, 100.0, 13.0, across=-50.0)
    assert results(w) == ["covered"]


def test_fingertips_driven_into_the_belt_grip_nothing():
    w = still_world()
    obj = put(w, "metal_can", width=66.0, length=115.0, height=65.0)
    grip(w, obj, 74.0, 13.0, depth=65.0 + 4.0)  # 4 mm below the belt surface
    assert results(w) == ["hit_belt"]
    assert w.tool_sensors().finger_mm < 2.0
