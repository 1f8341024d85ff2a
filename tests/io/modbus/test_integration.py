"""Real drivers against the simulated peers over a real TCP socket and a real pty."""
from __future__ import annotations

import pytest

from cell.config.devices import ConveyorSpec
from cell.core.image import ConveyorOut, GripperMode, GripperOut, Health
from cell.sim.modbus_server import serve_devices

from .conftest import reference_specs, rtu_bus, tcp_bus, wait_until


@pytest.fixture(params=["tcp", "rtu"])
def rig(request, peers, rig_factory):
    bus = tcp_bus(peers) if request.param == "tcp" else rtu_bus(peers)
    return rig_factory(reference_specs(), bus)


def all_ok(rig) -> bool:
    return all(d.snapshot().health == Health.OK for d in rig.devices.values())


@pytest.mark.parametrize("kind", ["tcp", "rtu"])
def test_encoder_counts_through_the_wrap(plant, peers, rig_factory, kind) -> None:
    plant.inject_encoder_jump(51200 - 400, reads=None)  # start just below the wrap (before
    bus = tcp_bus(peers) if kind == "tcp" else rtu_bus(peers)  # the driver's first sample)
    rig = rig_factory(reference_specs(), bus)
    assert wait_until(lambda: all_ok(rig))
    start = rig["encoder"].snapshot()
    belt0 = plant.belt_mm
    rig["conveyor"].apply(ConveyorOut(run=True, forward=True, speed_pct=100.0))  # 500 mm/s
    assert wait_until(lambda: rig["encoder"].snapshot().count > start.count + 800)
    rig["conveyor"].apply(ConveyorOut(run=False))
    assert wait_until(lambda: plant.belt_speed_mm_s == 0.0)
    true_counts = (plant.belt_mm - belt0) * plant.params.counts_per_mm
    assert wait_until(lambda: abs(rig["encoder"].snapshot().count - start.count - true_counts) <= 2)
    s = rig["encoder"].snapshot()
    assert s.count > 51200 and s.rejected_jumps == 0 and s.health == Health.OK
    assert plant.encoder_count(consume=False) < 51200  # the device itself wrapped


def test_samples_carry_request_midpoint_timestamps(plant, rig) -> None:
    import time
    assert wait_until(lambda: rig["encoder"].snapshot().health == Health.OK)
    a = rig["encoder"].snapshot()
    assert wait_until(lambda: rig["encoder"].snapshot().t_ns > a.t_ns)
    b = rig["encoder"].snapshot()
    assert a.t_ns < b.t_ns <= time.monotonic_ns()


def test_conveyor_run_reverse_stop(plant, rig) -> None:
    conv = rig["conveyor"]
    assert wait_until(lambda: conv.snapshot().health == Health.OK)
    conv.apply(ConveyorOut(run=True, forward=True, speed_pct=20.8))
    assert wait_until(lambda: conv.snapshot().running and abs(conv.snapshot().freq_pct - 20.8) < 0.05)
    assert plant.state().drive_cmd == "run_forward"
    assert abs(plant.belt_speed_mm_s - 104.0) < 1e-6  # 20.8 % of 500 mm/s: the paper's speed
    conv.apply(ConveyorOut(run=True, forward=False, speed_pct=20.8))
    assert wait_until(lambda: conv.snapshot().running and not conv.snapshot().forward)
    conv.apply(ConveyorOut(run=False))
    assert wait_until(lambda: not conv.snapshot().running and conv.snapshot().freq_pct == 0.0)
    assert plant.state().drive_cmd == "stop"


def test_drive_fault_code_is_reported(plant, rig) -> None:
    conv = rig["conveyor"]
    assert wait_until(lambda: conv.snapshot().health == Health.OK)
    plant.set_drive_fault(14)
    assert wait_until(lambda: conv.snapshot().fault_code == 14)
    s = conv.snapshot()
    assert s.health == Health.ERROR and "drive fault 14" in s.error
    plant.set_drive_fault(0)
    assert wait_until(lambda: conv.snapshot().health == Health.OK)


def test_gripper_open_close_hold_and_valve(plant, rig) -> None:
    g, vac = rig["gripper"], rig["vacuum"]
    assert wait_until(lambda: all_ok(rig))
    g.apply(GripperOut(mode=GripperMode.OPEN, width_mm=80.0))
    assert wait_until(lambda: abs(g.snapshot().position_mm - 80.0) < 0.05 and not g.snapshot().moving)
    plant.set_object_between_fingers(55.0)
    g.apply(GripperOut(mode=GripperMode.CLOSE, width_mm=80.0, force_n=10.0))
    assert wait_until(lambda: g.snapshot().holding)
    assert abs(g.snapshot().position_mm - 55.0) < 0.05
    assert abs(plant.state().gripper_force_n - 10.0) < 1e-6
    g.apply(GripperOut(mode=GripperMode.OPEN, width_mm=120.0))
    assert wait_until(lambda: abs(g.snapshot().position_mm - 120.0) < 0.05 and not g.snapshot().holding)
    plant.set_object_between_fingers(None)  # a miss: the fingers close past the object
    g.apply(GripperOut(mode=GripperMode.CLOSE, width_mm=120.0, force_n=13.0))
    assert wait_until(lambda: g.snapshot().position_mm < 0.05 and not g.snapshot().moving)
    assert not g.snapshot().holding
    # suction valve on the gripper's unit, pressure from the sensor's unit
    vac.apply(True)
    assert wait_until(lambda: vac.snapshot().valve_on and vac.snapshot().pressure_kpa < -7.0)
    plant.set_cup_sealed(True)
    assert wait_until(lambda: vac.snapshot().pressure_kpa < -70.0)
    vac.apply(False)
    assert wait_until(lambda: not vac.snapshot().valve_on and vac.snapshot().pressure_kpa > -1.0)


def test_spurious_encoder_jump_rejected_over_the_wire(plant, rig) -> None:
    enc = rig["encoder"]
    assert wait_until(lambda: enc.snapshot().health == Health.OK)
    before = enc.snapshot().count
    plant.inject_encoder_jump(20_000, reads=1)
    assert wait_until(lambda: enc.snapshot().rejected_jumps >= 1)
    assert wait_until(lambda: enc.snapshot().t_ns > 0 and abs(enc.snapshot().count - before) < 2)
    assert enc.snapshot().health == Health.OK


def test_peer_that_stops_answering_goes_stale_then_fresh(peers, rig) -> None:
    enc, conv = rig["encoder"], rig["conveyor"]
    assert wait_until(lambda: all_ok(rig))
    peers.freeze([10])
    assert wait_until(lambda: enc.snapshot().health == Health.STALE)
    s = enc.snapshot()
    assert "no fresh sample" in s.error
    assert conv.snapshot().health == Health.OK  # the rest of the bus keeps answering
    peers.freeze([10], on=False)
    assert wait_until(lambda: enc.snapshot().health == Health.OK)


def test_modbus_exception_is_a_named_error(peers, rig) -> None:
    conv = rig["conveyor"]
    assert wait_until(lambda: conv.snapshot().health == Health.OK)
    peers.inject_exception(6, 0x04)
    assert wait_until(lambda: conv.snapshot().health == Health.ERROR)
    assert "DEVICE_FAILURE (0x04)" in conv.snapshot().error
    peers.inject_exception(6, None)
    assert wait_until(lambda: conv.snapshot().health == Health.OK)


def test_register_the_device_lacks_answers_illegal_address(plant, peers, rig_factory, tmp_path) -> None:
    # a technician's profile pointing at a register the device does not have
    (tmp_path / "vfd-wrong.yaml").write_text(
        "name: vfd-wrong\nkind: conveyor\nregisters:\n"
        "  command: {address: 0x2000, access: w, values: {run_forward: 0x12, run_reverse: 0x22, stop: 1}}\n"
        "  setpoint: {address: 0x2001, access: rw, scale: 0.01}\n"
        "  fault: {address: 0x2102}\n")
    bus = tcp_bus(peers)
    r = rig_factory([ConveyorSpec(name="conveyor", bus="line", unit=6, profile=str(tmp_path / "vfd-wrong.yaml"),
                                  every=5)], bus)
    assert wait_until(lambda: r["conveyor"].snapshot().health == Health.ERROR)
    assert "ILLEGAL_ADDRESS (0x02)" in r["conveyor"].snapshot().error and "@0x2102" in r["conveyor"].snapshot().error


def test_peer_killed_and_restarted_reconnects_and_reasserts(plant, rig_factory) -> None:
    h = serve_devices(plant, "127.0.0.1", 0, rtu=False)
    port = h.tcp_address[1]
    rig = rig_factory(reference_specs(), tcp_bus(h, backoff_max_s=0.2))
    try:
        assert wait_until(lambda: all_ok(rig))
        rig["conveyor"].apply(ConveyorOut(run=True, forward=True, speed_pct=30.0))
        assert wait_until(lambda: plant.state().drive_cmd == "run_forward")
        h.stop()
        assert wait_until(lambda: rig["encoder"].snapshot().health == Health.STALE)
        assert rig["conveyor"].snapshot().health == Health.STALE
        plant.write("conveyor", "command", "stop")  # the restarted drive forgot its command
        for _ in range(3):
            rig["conveyor"].apply(ConveyorOut(run=True, forward=True, speed_pct=30.0))  # scan goes on
        h = serve_devices(plant, "127.0.0.1", port, rtu=False)
        assert wait_until(lambda: all_ok(rig))
        assert wait_until(lambda: plant.state().drive_cmd == "run_forward")  # output re-asserted
        assert rig.buses[0].stats.connects >= 2
    finally:
        h.stop()


def test_dead_drive_does_not_starve_the_encoder(peers, rig) -> None:
    enc, conv = rig["encoder"], rig["conveyor"]
    assert wait_until(lambda: all_ok(rig))
    peers.freeze([6])
    assert wait_until(lambda: conv.snapshot().health == Health.STALE)
    t = enc.snapshot().t_ns
    assert wait_until(lambda: enc.snapshot().t_ns > t)
    assert enc.snapshot().health == Health.OK
    peers.freeze([6], on=False)
    assert wait_until(lambda: conv.snapshot().health == Health.OK)


def test_whole_line_silent_then_back(peers, rig) -> None:
    assert wait_until(lambda: all_ok(rig))
    peers.freeze(None)
    assert wait_until(lambda: all(d.snapshot().health == Health.STALE for d in rig.devices.values()))
    peers.freeze(None, on=False)
    assert wait_until(lambda: all_ok(rig))
    assert rig.buses[0].stats.timeouts > 0


def test_refused_write_is_a_named_error(plant, peers, rig_factory, tmp_path) -> None:
    # a profile that allows 150 % where the drive accepts at most 100 %
    (tmp_path / "vfd-loose.yaml").write_text(
        "name: vfd-loose\nkind: conveyor\nregisters:\n"
        "  command: {address: 0x2000, access: w, values: {run_forward: 0x12, run_reverse: 0x22, stop: 1}}\n"
        "  setpoint: {address: 0x2001, access: rw, scale: 0.01, max: 150}\n"
        "  fault: {address: 0x2101}\n")
    r = rig_factory([ConveyorSpec(name="conveyor", bus="line", unit=6, profile=str(tmp_path / "vfd-loose.yaml"),
                                  every=5)], tcp_bus(peers))
    conv = r["conveyor"]
    assert wait_until(lambda: conv.snapshot().health == Health.OK)
    conv.apply(ConveyorOut(run=True, speed_pct=150.0))
    assert wait_until(lambda: conv.snapshot().health == Health.ERROR)
    assert "ILLEGAL_VALUE (0x03)" in conv.snapshot().error and "setpoint" in conv.snapshot().error
    assert plant.state().drive_cmd == "stop"  # the command did not go after a refused setpoint
    conv.apply(ConveyorOut(run=True, speed_pct=50.0))
    assert wait_until(lambda: conv.snapshot().health == Health.OK and plant.state().drive_cmd == "run_forward")


def _spawn_peer(port: int):  # type: ignore[no-untyped-def]
    import json
    import subprocess
    import sys
    proc = subprocess.Popen([sys.executable, "-m", "cell.sim.modbus_server", "--no-rtu", "--json",
                             "--port", str(port)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()  # type: ignore[union-attr]
    host, _, p = json.loads(line)["modbus"].rpartition(":")
    return proc, host, int(p)


def test_peer_process_killed_and_restarted(rig_factory) -> None:
    from cell.io.modbus import BusSpec
    proc, host, port = _spawn_peer(0)
    try:
        bus = BusSpec(host=host, port=port, timeout_s=0.1, min_turn_s=0.005, backoff_max_s=0.2)
        rig = rig_factory(reference_specs(), bus)
        assert wait_until(lambda: all_ok(rig), timeout=10)
        proc.kill()  # SIGKILL: no goodbye
        proc.wait(5)
        assert wait_until(lambda: rig["encoder"].snapshot().health == Health.STALE)
        assert wait_until(lambda: rig.buses[0].stats.connect_failures > 0)
        proc, _, _ = _spawn_peer(port)
        assert wait_until(lambda: all_ok(rig), timeout=10)
        assert rig.buses[0].stats.connects >= 2 and rig.buses[0].stats.handler_errors == 0
    finally:
        proc.kill()
        proc.wait(5)


def test_buses_are_busy_until_their_writes_have_gone(peers, rig_factory) -> None:
    import threading

    from cell.io.devices import ModbusIO
    rig = rig_factory(reference_specs(), tcp_bus(peers))
    io = ModbusIO(rig.buses, rig.devices)
    assert wait_until(lambda: all_ok(rig))
    release = threading.Event()
    rig.buses[0].submit(lambda link: release.wait(5.0))  # a command sequence still running
    assert wait_until(io.busy)
    rig["vacuum"].apply(True)  # and one queued behind it
    release.set()
    assert wait_until(lambda: not io.busy())
    assert rig["vacuum"].snapshot().valve_on


def test_transactions_keep_out_of_the_scans_window_and_the_encoder_stays_fresh(plant, peers, rig_factory) -> None:
    """``Bus.quiet``: no transaction starts in the scan's window (its framing and handlers would
    hold the interpreter lock when the scan wakes); between windows the bus still polls."""
    import time

    period, before, after = 2_000_000, 400_000, 200_000

    def window() -> tuple[int, int, int]:
        now = time.monotonic_ns()
        d = -(-(now - after) // period) * period  # the next deadline not yet passed by `after`
        return d - before, d + after, period

    rig = rig_factory(reference_specs(), tcp_bus(peers))
    (bus,) = rig.buses
    assert wait_until(lambda: all_ok(rig))
    starts: list[int] = []
    read = bus.link.read

    def timed_read(*a, **k):  # noqa: ANN002, ANN003, ANN202
        starts.append(time.monotonic_ns())
        return read(*a, **k)

    bus.link.read = timed_read
    bus.quiet = window
    time.sleep(1.0)
    bus.quiet = None
    inside = [t for t in starts if (t % period) > period - before + 50_000 or (t % period) < after - 50_000]
    assert len(starts) > 150  # still ~4 reads per 4 ms turn
    assert len(inside) <= 0.05 * len(starts), (len(inside), len(starts))  # ungated: ~30 %
    assert bus.stats.quiet_waits > 0 and rig["encoder"].snapshot().health == Health.OK
