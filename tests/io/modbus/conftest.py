"""Shared fixtures: a plant, its simulated peers on real sockets / a real pty, and drivers."""
from __future__ import annotations

from typing import Callable, Iterator

import pytest

from cell.config.devices import (
    ConveyorSpec,
    EncoderSpec,
    GripperSpec,
    ModbusDeviceSpec,
    VacuumSpec,
)
from cell.io.devices import ModbusDevice, build_modbus_devices
from cell.io.modbus import BusSpec
from cell.sim.modbus_server import DevicesHandle, serve_devices
from cell.sim.plant_devices import Plant
from tests.waiting import wait_until  # noqa: F401 - the tests here import it from this conftest


def reference_specs(stale_ms: float = 300.0, slow_every: int = 5) -> list[ModbusDeviceSpec]:
    """The reference cell's devices on the bus named "line" (the slow ones polled every 20 ms)."""
    line = dict(bus="line", stale_ms=stale_ms)
    return [
        EncoderSpec(name="encoder", unit=10, profile="encoder-ref", **line),
        ConveyorSpec(name="conveyor", unit=6, profile="vfd-ref", every=slow_every, **line),
        GripperSpec(name="gripper", unit=2, profile="rmaxis-ref", every=slow_every, **line),
        VacuumSpec(name="vacuum", unit=3, profile="vacuum-ref", every=slow_every, **line,
                   valve_unit=2, valve_profile="rmaxis-ref"),
    ]


def tcp_bus(handle: DevicesHandle, **kw) -> BusSpec:
    host, port = handle.tcp_address  # type: ignore[misc]
    kw.setdefault("timeout_s", 0.1)
    kw.setdefault("min_turn_s", 0.005)
    return BusSpec(driver="modbus_tcp", host=host, port=port, **kw)


def rtu_bus(handle: DevicesHandle, **kw) -> BusSpec:
    kw.setdefault("timeout_s", 0.1)
    kw.setdefault("min_turn_s", 0.005)
    return BusSpec(driver="modbus_rtu", serial_port=handle.rtu_path or "", baud=38400, **kw)


@pytest.fixture
def plant() -> Plant:
    return Plant()


@pytest.fixture
def peers(plant: Plant) -> Iterator[DevicesHandle]:
    h = serve_devices(plant, "127.0.0.1", 0, rtu=True)
    yield h
    h.stop()


class Rig:
    def __init__(self, specs: list[ModbusDeviceSpec], bus: BusSpec):
        self.buses, self.devices = build_modbus_devices(specs, {"line": bus})
        for b in self.buses:
            b.start()

    def __getitem__(self, name: str) -> ModbusDevice:
        return self.devices[name]

    def stop(self) -> None:
        for b in self.buses:
            b.stop()


@pytest.fixture
def rig_factory() -> Iterator[Callable[[list[ModbusDeviceSpec], BusSpec], Rig]]:
    """``rig_factory(specs, bus)``: the devices of ``specs`` on the bus named "line", started."""
    rigs: list[Rig] = []

    def make(specs: list[ModbusDeviceSpec], bus: BusSpec) -> Rig:
        r = Rig(specs, bus)
        rigs.append(r)
        return r
    yield make
    for r in rigs:
        r.stop()
