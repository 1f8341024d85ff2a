"""One robot along the line as the step sees it: its pick machine, its planning, its own fault.

The line (belt, camera, encoder, the cell machine) is the controller's; each robot has a
:class:`Station`.  A station's fault (its robot, gripper or vacuum lost or in error, its
zone's e-stop or guard) stops that robot alone when the configuration allows degraded
running (``robots.degraded``): the others sort on and take its targets.  Otherwise, and when
the last robot stops, the line faults as a one-robot cell does.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from cell.core.image import GripperMode, GripperOut, Health, InputImage, RobotIn, StationIn
from cell.fsm.cell_machine import FaultReason
from cell.fsm.pick_machine import PickMachine, PickOutcome

# the devices each robot has of its own, as the input image names them
STATION_DEVICES = ("gripper", "vacuum", "robot", "safety")


@dataclass(frozen=True)
class StationFault:
    reason: FaultReason
    detail: str
    t_ns: int


@dataclass
class Station:
    index: int
    name: str
    pick: PickMachine
    planner: Any  # next_job / propose / finished for this robot
    max_opening_mm: float
    seq: int = 0  # the last robot command's sequence number (each robot driver acks its own)
    fault: StationFault | None = None
    picks_ok: int = 0
    picks_failed: int = 0
    jog_gripper: GripperOut = GripperOut(GripperMode.IDLE, 130.0, 0.0)  # what jogging set (not the first's)
    jog_valve: bool = False
    last_outcomes: list[PickOutcome] = field(default_factory=list)

    def view(self, inp: InputImage) -> InputImage:
        """The input image as this robot's pick machine reads it (its robot and tool devices)."""
        if self.index == 0:
            return inp
        s = inp.stations[self.index - 1]
        return InputImage(inp.encoder, inp.conveyor, s.gripper, s.vacuum, s.robot, s.safety, inp.vision,
                          inp.detections, inp.commands, inp.watchdog_trips, inp.plan, inp.stations)

    def robot_in(self, inp: InputImage) -> RobotIn:
        return inp.robot if self.index == 0 else inp.stations[self.index - 1].robot

    def devices(self, inp: InputImage) -> StationIn | InputImage:
        """This robot's robot, gripper, vacuum and safety inputs (for the first: the image itself,
        which names them the same; no record is built in every scan)."""
        return inp if self.index == 0 else inp.stations[self.index - 1]

    def open_gripper(self) -> GripperOut:
        return GripperOut(GripperMode.OPEN, self.max_opening_mm, 0.0)


def estop(s: StationIn | InputImage) -> bool:
    """The e-stop reads pressed on a safety device that answers.  Before its first answer (or
    once it stops answering) the reading means nothing: the device's own health is the fault
    (device_lost while running; a start is refused)."""
    return s.safety.estop and s.safety.health is Health.OK


def guard_open(s: StationIn | InputImage) -> bool:
    return not s.safety.guard_closed and s.safety.health is Health.OK


def unhealthy(s: StationIn | InputImage, prefix: str = "", names: tuple[str, ...] = STATION_DEVICES
              ) -> tuple[FaultReason, str] | None:
    """The devices ``names`` of ``s`` (by default this robot's): the first that is not OK, as a
    fault reason and a text."""
    for name in names:
        dev = getattr(s, name)
        if dev.health is Health.OK:
            continue
        err = getattr(dev, "error", "") or getattr(dev, "last_error", "")
        if dev.health is Health.ERROR:
            reason = FaultReason.ROBOT_ERROR if name == "robot" else FaultReason.DEVICE_ERROR
            return reason, f"{prefix}{name}: {err or 'reports an error'}"
        return FaultReason.DEVICE_LOST, f"{prefix}{name} is {dev.health.name.lower()}" + (f" ({err})" if err else "")
    return None


def station_problem(s: StationIn | InputImage, prefix: str = "") -> tuple[FaultReason, str] | None:
    """Why this robot may not pick now (its zone's safety first), or None."""
    sf = s.safety
    ok = Health.OK
    if sf.health is ok and not sf.estop and sf.guard_closed and s.robot.health is ok and s.gripper.health is ok \
            and s.vacuum.health is ok:
        return None  # every scan of a running line: the quick answer first
    if estop(s):
        return FaultReason.ESTOP, f"{prefix}emergency stop pressed"
    if guard_open(s):
        return FaultReason.GUARD_OPEN, f"{prefix}the guard is open"
    return unhealthy(s, prefix)
