"""The lockstep plant: the controller-facing peers report what the world's tool really senses."""
from __future__ import annotations

import numpy as np

from cell.sim.lockstep_world import LockstepPlant
from cell.sim.objects import sample_object
from cell.sim.scenario import by_name

MS = 1_000_000


def test_plant_registers_follow_the_world_tool():
    lp = LockstepPlant.build(by_name("paper-clean"), spawn=False, start_belt=False)
    w, plant, robot = lp.world, lp.plant, lp.robot
    obj = sample_object(np.random.default_rng(1), 0, "metal_can")
    obj.width, obj.length, obj.height, obj.yaw, obj.mass_kg = 66.0, 115.0, 65.0, 0.0, 0.02
    w.add_object(obj, 1165.0, 0.0)
    p = w.geometry.to_robot(np.array([1165.0, 0.0, 32.0]))
    r = 90.0 + w._yaw_r - 30.0
    robot.configure(speed=100)
    plant.write("gripper", "target", 74.0)
    plant.write("gripper", "command", "move")
    assert robot.move(p[0], p[1], p[2], r).ok
    t = 0
    for _ in range(600):
        t += 2 * MS
        lp.advance(t)
    assert not robot.moving
    plant.write("gripper", "force", 13.0)
    plant.write("gripper", "push_limit", 0.0)
    plant.write("gripper", "command", "push")
    for _ in range(200):
        t += 2 * MS
        lp.advance(t)
    pos = plant.read("gripper", "position")
    assert 60.0 < pos < 66.0 and plant.read("gripper", "holding") == 1
    robot.move(p[0], p[1], p[2] + 100.0, r)
    for _ in range(200):
        t += 2 * MS
        lp.advance(t)
    assert obj.state == "held"
    # the valve on in free air reads a whisper of vacuum through the plant's sensor
    plant.write("gripper", "valve", "on")
    for _ in range(200):
        t += 2 * MS
        lp.advance(t)
    assert -5.0 < plant.read("vacuum", "pressure") < -0.5
    # the encoder counts the true belt travel with the true coefficient
    assert plant.encoder_count() == 0  # belt never started


def test_empty_push_closes_the_plant_gripper_fully():
    lp = LockstepPlant.build(by_name("paper-clean"), spawn=False, start_belt=False)
    plant = lp.plant
    plant.write("gripper", "force", 10.0)
    plant.write("gripper", "push_limit", 0.0)
    plant.write("gripper", "command", "push")
    t = 0
    for _ in range(600):
        t += 2 * 1_000_000
        lp.advance(t)
    assert plant.read("gripper", "position") < 1.0 and plant.read("gripper", "holding") == 0


def test_belt_encoder_uses_the_true_coefficient():
    sc = by_name("dense")
    lp = LockstepPlant.build(sc, spawn=False)
    t = 0
    for _ in range(1000):
        t += 2 * 1_000_000
        lp.advance(t)
    travel = lp.world.travel
    assert travel > 500
    counts = lp.plant.encoder_count()
    assert abs(counts - travel * sc.truth.counts_per_mm) <= 1.0
    assert abs(counts - travel * sc.nominal.counts_per_mm) > 3.0  # the nominal Ke is off
