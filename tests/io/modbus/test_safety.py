"""The safety contacts (e-stop, guard) on the gripper's direct inputs, read by the cell's own
driver from the simulated RM-Axis over real sockets and a real pty."""
from __future__ import annotations

import pytest

from cell.config.devices import SafetySpec
from cell.core.image import Health
from cell.sim.plant_devices import DIRECT_INPUTS

from .conftest import reference_specs, rtu_bus, tcp_bus, wait_until


def _specs() -> list:
    return reference_specs() + [SafetySpec(name="safety", unit=2, profile="safety-ref", bus="line", stale_ms=300.0)]


@pytest.mark.parametrize("kind", ["tcp", "rtu"])
def test_estop_and_guard_reach_the_snapshot_and_a_lost_device_is_its_health(plant, peers, rig_factory, kind) -> None:
    rig = rig_factory(_specs(), tcp_bus(peers) if kind == "tcp" else rtu_bus(peers))
    safety = rig["safety"]
    assert wait_until(lambda: safety.snapshot().health is Health.OK)
    s = safety.snapshot()
    assert not s.estop and s.guard_closed
    plant.set_safety(estop_pressed=True)
    assert wait_until(lambda: safety.snapshot().estop)
    assert safety.snapshot().guard_closed
    plant.set_safety(estop_pressed=False, guard_open=True)
    assert wait_until(lambda: not safety.snapshot().estop and not safety.snapshot().guard_closed)
    plant.set_safety(guard_open=False)
    assert wait_until(lambda: safety.snapshot().guard_closed)
    peers.freeze([2])  # the gripper (and its inputs) stops answering
    assert wait_until(lambda: safety.snapshot().health is not Health.OK, timeout=3.0)
    peers.freeze([2], on=False)
    assert wait_until(lambda: safety.snapshot().health is Health.OK, timeout=3.0)


def test_before_its_first_answer_the_safety_device_reads_unsafe(plant, peers, rig_factory) -> None:
    peers.freeze([2])
    rig = rig_factory(_specs(), tcp_bus(peers))
    s = rig["safety"].snapshot()
    assert s.health is not Health.OK and s.estop and not s.guard_closed


def test_the_input_word_is_the_sdks_int32_high_word_first(plant, peers) -> None:
    # what a plain Modbus client reads at the SDK's "hardware_direct_input": 1 = circuit closed
    from pymodbus.client import ModbusTcpClient

    host, port = peers.tcp_address
    c = ModbusTcpClient(host, port=port, timeout=1.0)
    assert c.connect()
    try:
        words = c.read_holding_registers(DIRECT_INPUTS, count=2, device_id=2).registers
        plant.set_safety(guard_open=True)
        open_words = c.read_holding_registers(DIRECT_INPUTS, count=2, device_id=2).registers
    finally:
        c.close()
    assert words == [0, 0b11] and open_words == [0, 0b01]
