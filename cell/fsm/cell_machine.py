"""The cell state machine: idle, calibrate_1..3, run, fault.

Built on ``transitions`` with no auto transitions and no timers: the scan calls a trigger
when a command or a condition asks for it, and guards decide.  Entering ``fault`` records an
enumerated reason and a detail; leaving it needs an operator reset once the cause is gone.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from types import MappingProxyType

from transitions import Machine, MachineError


class CellState(str, enum.Enum):
    IDLE = "idle"
    CALIBRATE_1 = "calibrate_1"
    CALIBRATE_2 = "calibrate_2"
    CALIBRATE_3 = "calibrate_3"
    RUN = "run"
    FAULT = "fault"


_CELL_STATES = MappingProxyType({s.value: s for s in CellState})


class FaultReason(str, enum.Enum):
    ESTOP = "estop"
    GUARD_OPEN = "guard_open"  # the guard door (or another interlocked cover) is open
    DEVICE_LOST = "device_lost"  # a device's inputs are stale or it went offline
    DEVICE_ERROR = "device_error"  # a device answers with an error (drive fault, exception)
    ROBOT_ERROR = "robot_error"  # the robot refused or reported an error
    CALIBRATION_MISSING = "calibration_missing"
    VISION_DOWN = "vision_down"
    WATCHDOG = "watchdog"  # a scan stalled longer than the watchdog limit


#: What an operator is told to do for each fault (shown by ``cell status``).
FAULT_ADVICE: dict[FaultReason, str] = {
    FaultReason.ESTOP: "release the emergency stop, then `cell reset`",
    FaultReason.GUARD_OPEN: "shut the guard (nobody inside the cell), then `cell reset`",
    FaultReason.DEVICE_LOST: "check the device's cable and power, then `cell reset`",
    FaultReason.DEVICE_ERROR: "read the device's error code, clear it at the device, then `cell reset`",
    FaultReason.ROBOT_ERROR: "check the robot controller (power, errors), then `cell reset`",
    FaultReason.CALIBRATION_MISSING: "run `cell calibrate` (or install a calibration file), then `cell reset`",
    FaultReason.VISION_DOWN: "check the camera and the vision worker log, then `cell reset`",
    FaultReason.WATCHDOG: "a scan stalled; check host load (`cell bench scan`), then `cell reset`",
}


@dataclass(frozen=True)
class Fault:
    reason: FaultReason
    detail: str
    since_ns: int

    def message(self) -> str:
        return f"{self.reason.value}: {self.detail} — {FAULT_ADVICE[self.reason]}"


_TRANSITIONS = [
    # trigger, source, dest
    ("start", CellState.IDLE, CellState.RUN),
    ("stop", CellState.RUN, CellState.IDLE),
    ("calibrate", CellState.IDLE, CellState.CALIBRATE_1),
    ("next_step", CellState.CALIBRATE_1, CellState.CALIBRATE_2),
    ("next_step", CellState.CALIBRATE_2, CellState.CALIBRATE_3),
    ("next_step", CellState.CALIBRATE_3, CellState.IDLE),
    ("next_robot", CellState.CALIBRATE_3, CellState.CALIBRATE_2),  # a line's next robot touches the board
    ("abort", [CellState.CALIBRATE_1, CellState.CALIBRATE_2, CellState.CALIBRATE_3], CellState.IDLE),
    ("reset", CellState.FAULT, CellState.IDLE),
]


class CellMachine:
    """Holds the cell's state; triggers return True when the transition happened."""

    state: str  # set by transitions

    def __init__(self) -> None:
        self.fault: Fault | None = None
        self._machine = Machine(
            model=self,
            states=[s.value for s in CellState],
            initial=CellState.IDLE.value,
            auto_transitions=False,
            ignore_invalid_triggers=False,
        )
        for trigger, source, dest in _TRANSITIONS:
            src = [s.value for s in source] if isinstance(source, list) else source.value
            self._machine.add_transition(trigger, src, dest.value)
        self._machine.add_transition("to_fault", "*", CellState.FAULT.value)

    @property
    def current(self) -> CellState:
        return _CELL_STATES[self.state]  # a lookup: Enum(value) costs µs, asked every scan

    def fire(self, trigger: str) -> bool:
        """Fire ``trigger`` if it is valid from the current state; False when it is not."""
        try:
            return bool(getattr(self, trigger)())
        except MachineError:
            return False

    def enter_fault(self, reason: FaultReason, detail: str, now_ns: int) -> bool:
        """Go to fault; the first reason is kept while already faulted. True on entry."""
        if self.current is CellState.FAULT:
            return False
        self.fault = Fault(reason, detail, now_ns)
        self.fire("to_fault")
        return True

    def try_reset(self, cause_gone: bool) -> bool:
        if self.current is not CellState.FAULT or not cause_gone:
            return False
        if self.fire("reset"):
            self.fault = None
            return True
        return False
