"""``devices:`` one typed spec per device kind, each read by its own module; the drivers are built from these.

A device's ``kind`` picks its module; the module reads the kind's options with bounds and
returns a frozen spec.  What a device takes from elsewhere in the file is filled in after:
the vacuum's valve from the gripper (``load``), the encoder's speed limit from ``belt``
(``with_belt``).  A register profile is named here and checked for its shape; the driver
layer resolves and validates it (:func:`cell.io.profile.resolve_profiles`), reporting at the
``profile`` option.
"""
from __future__ import annotations

from typing import Callable, Collection, Mapping

from cell.config.belt import Belt
from cell.config.devices import camera, conveyor, encoder, gripper, robot, safety, vacuum
from cell.config.devices.camera import CameraSpec
from cell.config.devices.common import BUS_TURN_S, DeviceSpec, ModbusDeviceSpec
from cell.config.devices.conveyor import ConveyorSpec
from cell.config.devices.encoder import EncoderSpec
from cell.config.devices.gripper import GripperSpec
from cell.config.devices.robot import RobotSpec
from cell.config.devices.safety import SafetySpec
from cell.config.devices.vacuum import VacuumSpec
from cell.config.dsl import Section

LOADERS: Mapping[str, Callable[[str, Section, Collection[str]], DeviceSpec]] = {
    "encoder": encoder.load, "conveyor": conveyor.load, "gripper": gripper.load, "vacuum": vacuum.load,
    "robot": robot.load, "camera": camera.load, "safety": safety.load}
KINDS = tuple(LOADERS)
REQUIRED_KINDS = ("encoder", "conveyor", "gripper", "vacuum", "robot")


# the kinds each robot along a line has of its own (see cell.config.robots)
PER_ROBOT_KINDS = ("robot", "gripper", "vacuum", "safety")


def load(top: Section, buses: Collection[str]) -> dict[str, DeviceSpec]:
    """Every device under ``devices``, by name; ``buses`` are the names a device may be on.

    One device of each kind, except with a ``robots:`` section: then each robot has its own
    robot, gripper, vacuum and safety devices (the robots section says whose is whose)."""
    several = top.has("robots")
    specs: dict[str, DeviceSpec] = {}
    sections: dict[str, Section] = {}
    first: dict[str, str] = {}  # kind -> name of its device
    kinds_ok = True
    for name, s in top.getsections("devices"):
        before = len(s.problems.items)
        kind = s.getchoice("kind", KINDS)
        if len(s.problems.items) > before:  # no (valid) kind: its other options mean nothing
            s.ignore_rest()
            kinds_ok = False
            continue
        if kind in first and not (several and kind in PER_ROBOT_KINDS):
            s.error("kind", f"a second device of kind {kind!r}: the cell has one (devices.{first[kind]})")
        first.setdefault(kind, name)
        specs[name] = LOADERS[kind](name, s, buses)
        sections[name] = s
        s.finish()
    if kinds_ok:
        for needed in REQUIRED_KINDS:
            if needed not in first:
                top.error("devices", f"a device of kind {needed!r} is required")
    grip = specs.get(first.get("gripper", ""))
    return {name: vacuum.link(spec, grip if isinstance(grip, GripperSpec) else None, sections[name])
            if isinstance(spec, VacuumSpec) else spec for name, spec in specs.items()}


def with_belt(devices: Mapping[str, DeviceSpec], belt: Belt) -> dict[str, DeviceSpec]:
    """The specs with what they take from the ``belt`` section (read after ``devices``)."""
    return {name: encoder.link(spec, belt) if isinstance(spec, EncoderSpec) else spec
            for name, spec in devices.items()}


__all__ = ["BUS_TURN_S", "KINDS", "PER_ROBOT_KINDS", "REQUIRED_KINDS", "CameraSpec", "ConveyorSpec", "DeviceSpec", "EncoderSpec",
           "GripperSpec", "ModbusDeviceSpec", "RobotSpec", "SafetySpec", "VacuumSpec", "load", "with_belt"]
