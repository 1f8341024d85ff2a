"""Every transition of the cell machine and every fault path, driven by input images."""
from __future__ import annotations

from dataclasses import replace

import pytest

from cell.fsm.cell_machine import CellState, FaultReason
from cell.core.image import CommandKind as K, Health, JogAction as J, RobotOp

from .conftest import MS, cmd, healthy, jog, make, move, names


def test_idle_run_idle(cfg) -> None:
    ctl, _ = make(cfg)
    out = ctl.step(healthy(0, commands=(cmd(K.START),)), 0)
    assert ctl.cell.current is CellState.RUN and "cell.run" in names(out)
    assert out.conveyor.run and out.lamps.green
    out = ctl.step(healthy(2 * MS, commands=(cmd(K.STOP),)), 2 * MS)
    assert ctl.cell.current is CellState.IDLE
    assert not out.conveyor.run and any(c.op is RobotOp.HALT for c in out.robot)


def test_calibration_steps_record_touches(cfg) -> None:
    ctl, _ = make(cfg)
    t = 0
    for action, state in [("begin", CellState.CALIBRATE_1), ("capture", CellState.CALIBRATE_1),
                          ("next", CellState.CALIBRATE_2)]:
        out = ctl.step(healthy(t, commands=(cmd(K.CALIBRATE, action),), encoder=replace(healthy().encoder, count=100.0)), t)
        assert ctl.cell.current is state
        t += MS
    assert ctl.calib.e0 == 100.0
    # next is refused until all four upstream markers are touched
    out = ctl.step(healthy(t, commands=(cmd(K.CALIBRATE, "next"),)), t)
    assert ctl.cell.current is CellState.CALIBRATE_2 and "calib.refused" in names(out)
    for n in range(1, 5):
        rob = replace(healthy().robot, x=10.0 * n, y=-5.0, z=-960.0)
        ctl.step(healthy(t, robot=rob, encoder=replace(healthy().encoder, count=900.0),
                         commands=(cmd(K.CALIBRATE, f"touch:{n}"),)), t)
        t += MS
    ctl.step(healthy(t, commands=(cmd(K.CALIBRATE, "next"),)), t)
    assert ctl.cell.current is CellState.CALIBRATE_3
    out = ctl.step(healthy(t, commands=(cmd(K.CALIBRATE, "next"),)), t)
    assert "calib.refused" in names(out)
    ctl.step(healthy(t, robot=replace(healthy().robot, x=700.0), encoder=replace(healthy().encoder, count=1700.0),
                     commands=(cmd(K.CALIBRATE, "touch:1"),)), t)
    out = ctl.step(healthy(t, commands=(cmd(K.CALIBRATE, "next"),)), t)
    assert ctl.cell.current is CellState.IDLE
    ev = next(e for e in out.events if e.name == "calib.touches").as_dict()
    assert ev["e0"] == 100.0 and ev["e1"] == 900.0 and ev["e2"] == 1700.0
    assert ev["upstream"][3] == (40.0, -5.0, -960.0) and ev["downstream"][0][0] == 700.0


@pytest.mark.parametrize("state_cmds", [["begin"], ["begin", "next"], ["begin", "next"]])
def test_calibration_abort_from_any_step(cfg, state_cmds) -> None:
    ctl, _ = make(cfg)
    for a in state_cmds:
        ctl.step(healthy(0, commands=(cmd(K.CALIBRATE, a),)), 0)
    assert ctl.cell.current.value.startswith("calibrate")
    ctl.step(healthy(0, commands=(cmd(K.CALIBRATE, "abort"),)), 0)
    assert ctl.cell.current is CellState.IDLE


def test_calibration_bad_touch_number_and_stale_robot_refused(cfg) -> None:
    ctl, _ = make(cfg)
    ctl.step(healthy(0, commands=(cmd(K.CALIBRATE, "begin"),)), 0)
    ctl.step(healthy(0, commands=(cmd(K.CALIBRATE, "next"),)), 0)
    out = ctl.step(healthy(0, commands=(cmd(K.CALIBRATE, "touch:7"),)), 0)
    assert "calib.refused" in names(out)
    out = ctl.step(healthy(0, robot=replace(healthy().robot, health=Health.STALE),
                           commands=(cmd(K.CALIBRATE, "touch:1"),)), 0)
    # a stale robot in a calibrate state is a fault (device lost), the touch is not recorded
    assert ctl.cell.current is CellState.FAULT and 1 not in ctl.calib.upstream


def test_start_without_calibration_faults_and_reset_returns_to_idle(cfg) -> None:
    ctl, _ = make(cfg, calibrated=False)
    out = ctl.step(healthy(0, commands=(cmd(K.START),)), 0)
    assert ctl.cell.current is CellState.FAULT
    assert ctl.cell.fault.reason is FaultReason.CALIBRATION_MISSING
    assert "cell calibrate" in next(e for e in out.events if e.name == "fault.enter").as_dict()["advice"]
    ctl.step(healthy(0, commands=(cmd(K.RESET),)), 0)
    assert ctl.cell.current is CellState.IDLE


@pytest.mark.parametrize("field,health,reason", [
    ("encoder", Health.STALE, FaultReason.DEVICE_LOST),
    ("conveyor", Health.OFFLINE, FaultReason.DEVICE_LOST),
    ("gripper", Health.ERROR, FaultReason.DEVICE_ERROR),
    ("vacuum", Health.STALE, FaultReason.DEVICE_LOST),
    ("robot", Health.ERROR, FaultReason.ROBOT_ERROR),
    ("robot", Health.OFFLINE, FaultReason.DEVICE_LOST),
])
def test_device_faults_in_run_and_reset_needs_cause_gone(cfg, field, health, reason) -> None:
    ctl, _ = make(cfg)
    ctl.step(healthy(0, commands=(cmd(K.START),)), 0)
    err = {"last_error" if field == "robot" else "error": "timeout"}
    bad = {field: replace(getattr(healthy(), field), health=health, **err)}
    out = ctl.step(healthy(2 * MS, **bad), 2 * MS)
    assert ctl.cell.current is CellState.FAULT and ctl.cell.fault.reason is reason
    assert field in ctl.cell.fault.detail
    assert out.lamps.red and not out.valve_on and any(c.op is RobotOp.HALT for c in out.robot)
    ctl.step(healthy(4 * MS, commands=(cmd(K.RESET),), **bad), 4 * MS)
    assert ctl.cell.current is CellState.FAULT  # cause still present
    ctl.step(healthy(6 * MS, commands=(cmd(K.RESET),)), 6 * MS)
    assert ctl.cell.current is CellState.IDLE


def test_start_refused_with_a_stale_device(cfg) -> None:
    ctl, _ = make(cfg)
    ctl.step(healthy(0, encoder=replace(healthy().encoder, health=Health.STALE), commands=(cmd(K.START),)), 0)
    assert ctl.cell.current is CellState.FAULT and ctl.cell.fault.reason is FaultReason.DEVICE_LOST


def test_conveyor_drive_fault_code(cfg) -> None:
    ctl, _ = make(cfg)
    ctl.step(healthy(0, commands=(cmd(K.START),)), 0)
    ctl.step(healthy(MS, conveyor=replace(healthy().conveyor, fault_code=7)), MS)
    assert ctl.cell.fault.reason is FaultReason.DEVICE_ERROR and "code 7" in ctl.cell.fault.detail


@pytest.mark.parametrize("prelude", [[], ["start"], ["begin"]])
def test_estop_from_any_state(cfg, prelude) -> None:
    ctl, _ = make(cfg)
    for p in prelude:
        ctl.step(healthy(0, commands=(cmd(K.START) if p == "start" else cmd(K.CALIBRATE, p),)), 0)
    ctl.step(healthy(MS, safety=replace(healthy().safety, estop=True)), MS)
    assert ctl.cell.fault.reason is FaultReason.ESTOP
    ctl.step(healthy(2 * MS, safety=replace(healthy().safety, estop=True), commands=(cmd(K.RESET),)), 2 * MS)
    assert ctl.cell.current is CellState.FAULT
    ctl.step(healthy(3 * MS, commands=(cmd(K.RESET),)), 3 * MS)
    assert ctl.cell.current is CellState.IDLE


def test_watchdog_trip_faults(cfg) -> None:
    ctl, _ = make(cfg)
    ctl.step(healthy(0, commands=(cmd(K.START),)), 0)
    ctl.step(healthy(MS, watchdog_trips=1), MS)
    assert ctl.cell.fault.reason is FaultReason.WATCHDOG
    ctl.step(healthy(2 * MS, watchdog_trips=1, commands=(cmd(K.RESET),)), 2 * MS)
    assert ctl.cell.current is CellState.IDLE


def test_vision_down_pauses_or_faults(cfg) -> None:
    ctl, _ = make(cfg)
    ctl.step(healthy(0, commands=(cmd(K.START),)), 0)
    out = ctl.step(healthy(MS, vision=replace(healthy().vision, alive=False)), MS)
    assert ctl.cell.current is CellState.IDLE and "cell.idle" in names(out)
    fcfg = replace(cfg, vision=replace(cfg.vision, on_down="fault"))
    ctl, _ = make(fcfg)
    ctl.step(healthy(0, commands=(cmd(K.START),)), 0)
    ctl.step(healthy(MS, vision=replace(healthy().vision, alive=False, error="worker died")), MS)
    assert ctl.cell.fault.reason is FaultReason.VISION_DOWN
    ctl.step(healthy(2 * MS, vision=replace(healthy().vision, alive=False), commands=(cmd(K.RESET),)), 2 * MS)
    assert ctl.cell.current is CellState.FAULT
    ctl.step(healthy(3 * MS, commands=(cmd(K.RESET),)), 3 * MS)
    assert ctl.cell.current is CellState.IDLE


def test_a_camera_without_frames_is_vision_down_though_the_worker_beats(cfg) -> None:
    stale = cfg.devices["camera"].stale_ms  # 1000 ms in cell.yaml

    def frames_aged(t: int, age_ms: float, **kw):  # noqa: ANN202
        return healthy(t, vision=replace(healthy().vision, frame_age_ns=int(age_ms * MS), fps=0.0), **kw)

    ctl, _ = make(cfg)
    ctl.step(healthy(0, commands=(cmd(K.START),)), 0)
    ctl.step(frames_aged(MS, stale - 1.0), MS)
    assert ctl.cell.current is CellState.RUN  # within its limit
    out = ctl.step(frames_aged(2 * MS, stale + 5.0), 2 * MS)
    assert ctl.cell.current is CellState.IDLE and "cell.idle" in names(out)
    idle = [e for e in out.events if e.name == "cell.idle"][0]
    assert "camera: no frame for" in dict(idle.fields)["reason"]
    fcfg = replace(cfg, vision=replace(cfg.vision, on_down="fault"))
    ctl, _ = make(fcfg)
    ctl.step(healthy(0, commands=(cmd(K.START),)), 0)
    ctl.step(frames_aged(MS, stale + 5.0), MS)
    assert ctl.cell.fault.reason is FaultReason.VISION_DOWN and "devices.camera.stale_ms" in ctl.cell.fault.detail
    ctl.step(frames_aged(2 * MS, stale + 7.0, commands=(cmd(K.RESET),)), 2 * MS)
    assert ctl.cell.current is CellState.FAULT  # no reset while the camera is still quiet
    ctl.step(frames_aged(3 * MS, 20.0, commands=(cmd(K.RESET),)), 3 * MS)
    assert ctl.cell.current is CellState.IDLE


def test_invalid_commands_are_refused_not_raised(cfg) -> None:
    ctl, _ = make(cfg)
    out = ctl.step(healthy(0, commands=(cmd(K.RESET), cmd(K.STOP), cmd(K.CALIBRATE, "next"))), 0)
    assert ctl.cell.current is CellState.IDLE
    assert {"reset.refused", "calib.refused"} <= set(names(out))
    ctl.step(healthy(0, commands=(cmd(K.START),)), 0)
    out = ctl.step(healthy(0, commands=(cmd(K.START), cmd(K.CALIBRATE, "begin"), move("x", 5.0))), 0)
    assert ctl.cell.current is CellState.RUN
    assert {"start.refused", "calib.refused", "jog.refused"} <= set(names(out))


def test_jog_in_idle(cfg) -> None:
    ctl, _ = make(cfg)
    out = ctl.step(healthy(0, commands=(move("x", 10.0), jog(J.BELT, "forward"), jog(J.VALVE, "on"))), 0)
    mv = [c for c in out.robot if c.op is RobotOp.MOVE]
    assert mv and mv[0].x == 10.0 and mv[0].z == -790.0
    assert out.conveyor.run and out.conveyor.forward and out.valve_on
    out = ctl.step(healthy(0, commands=(jog(J.BELT, "stop"), jog(J.VALVE, "off"), cmd(K.HOME),
                                        move("z", 1000.0), move("q", 1.0))), 0)
    assert not out.conveyor.run and not out.valve_on
    assert [c.z for c in out.robot if c.op is RobotOp.MOVE] == [-790.0]
    assert names(out).count("jog.refused") == 2


def test_a_safety_device_not_answering_yet_is_its_health_not_an_estop(cfg) -> None:
    # before its first answer the safety device reads unsafe (pressed, open) with health offline:
    # an idle cell does not fault on that reading, and a start is refused by the device's health
    ctl, _ = make(cfg)
    silent = replace(healthy().safety, estop=True, guard_closed=False, health=Health.OFFLINE)
    ctl.step(healthy(0, safety=silent), 0)
    assert ctl.cell.current is CellState.IDLE
    ctl.step(healthy(MS, safety=silent, commands=(cmd(K.START),)), MS)
    assert ctl.cell.fault is not None and ctl.cell.fault.reason is FaultReason.DEVICE_LOST
    assert "safety" in ctl.cell.fault.detail
    ctl.step(healthy(2 * MS, commands=(cmd(K.RESET),)), 2 * MS)
    assert ctl.cell.current is CellState.IDLE
