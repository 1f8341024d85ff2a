"""``kind: safety`` — the e-stop and guard contacts, read over Modbus (``cell.io.devices.Safety``)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Collection

from cell.config.devices.common import ModbusDeviceSpec, read_modbus
from cell.config.dsl import Section


@dataclass(frozen=True, kw_only=True)
class SafetySpec(ModbusDeviceSpec):
    kind: ClassVar[str] = "safety"


def load(name: str, s: Section, buses: Collection[str]) -> SafetySpec:
    return SafetySpec(name=name, **read_modbus(s, buses))  # type: ignore[arg-type]
