"""Input and output images: the only data that crosses between drivers and logic.

Drivers fill an :class:`InputImage` snapshot each scan; ``step`` turns it into an
:class:`OutputImage` that the drivers then apply.  Everything here is plain, frozen and
cheap to copy, so a recorded stream of images replays bit for bit.  Times are integer
nanoseconds on ``time.monotonic_ns()``.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping


class Health(enum.IntEnum):
    """Device state as the scan sees it (ros2_control style return codes)."""

    OK = 0  # answering, values fresh
    STALE = 1  # no fresh sample within the configured stale limit
    ERROR = 2  # answering, but reports an error (exception response, drive fault …)
    OFFLINE = 3  # never connected / disconnected


@dataclass(frozen=True, slots=True)
class EncoderIn:
    count: float = 0.0  # unwrapped, continuous count at t_ns
    t_ns: int = 0  # monotonic time of the sample (request midpoint)
    health: Health = Health.OFFLINE
    rejected_jumps: int = 0  # implausible jumps seen and refused by the driver
    error: str = ""


@dataclass(frozen=True, slots=True)
class ConveyorIn:
    running: bool = False
    forward: bool = True
    freq_pct: float = 0.0  # output frequency, % of maximum
    fault_code: int = 0  # drive error code, 0 = none
    t_ns: int = 0
    health: Health = Health.OFFLINE
    error: str = ""


@dataclass(frozen=True, slots=True)
class GripperIn:
    position_mm: float = 0.0  # finger opening
    moving: bool = False
    holding: bool = False  # the device's own "object detected" flag
    t_ns: int = 0
    health: Health = Health.OFFLINE
    error: str = ""


@dataclass(frozen=True, slots=True)
class VacuumIn:
    valve_on: bool = False
    pressure_kpa: float = 0.0  # gauge pressure, negative = vacuum
    t_ns: int = 0
    health: Health = Health.OFFLINE
    error: str = ""


@dataclass(frozen=True, slots=True)
class RobotIn:
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    r: float = 0.0  # tool flange rotation about z, degrees
    t_ns: int = 0  # (estimated) time the robot sampled this position
    moving: bool = False
    powered: bool = False
    acked_seq: int = 0  # highest command sequence number the robot has answered
    refused: int = 0  # moves the driver did not send: outside the workspace, queue full (cumulative)
    errors: int = 0  # error replies from the robot (cumulative)
    last_error: str = ""
    health: Health = Health.OFFLINE
    age_ns: int = -1  # how old the position was when this snapshot was taken; -1: unknown
    # the latest moves that will not run, oldest first: (seq, why) for each move the driver
    # refused or the robot answered with an error; `refused` and `errors` only count them
    refusals: tuple[tuple[int, str], ...] = ()


REFUSALS_KEPT = 16  # RobotIn.refusals holds this many: more than a scan ever sees at once


def add_refusal(kept: tuple[tuple[int, str], ...], seq: int, why: str) -> tuple[tuple[int, str], ...]:
    """``kept`` with (seq, why) appended, the oldest dropped beyond REFUSALS_KEPT."""
    return (kept + ((seq, why),))[-REFUSALS_KEPT:]


@dataclass(frozen=True, slots=True)
class SafetyIn:
    estop: bool = False  # True = emergency stop pressed (safe default is "not pressed" only
    guard_closed: bool = True  # when the safety device reports it)
    t_ns: int = 0
    health: Health = Health.OK
    error: str = ""
    monitored: bool = True  # False: no safety device configured (these values are assumed)


@dataclass(frozen=True, slots=True)
class Detection:
    """One object from the vision worker, placed on the belt plane at its exposure time."""

    t_exposure_ns: int
    label: str
    confidence: float
    u: float  # pixel centre
    v: float
    x_mm: float  # centre on the belt plane (camera board frame, see calibration)
    y_mm: float
    angle_deg: float  # short-edge grasp axis in the board frame
    width_mm: float  # short edge
    length_mm: float  # long edge
    track_id: int = 0  # vision-side identity across frames (0 = none)
    # How far above the belt the object lies, on something else (a fruit on a carton): the
    # outline's measured height (parallax from motion) above what its class has on the
    # belt.  0 = on the belt, or not measured.
    raised_mm: float = 0.0


@dataclass(frozen=True, slots=True)
class VisionIn:
    alive: bool = False
    frames: int = 0
    drops: int = 0
    restarts: int = 0
    t_ns: int = 0  # time of the worker's last heartbeat
    health: Health = Health.OFFLINE
    error: str = ""
    # how old the newest frame is (since the worker started, before its first), at the read;
    # -1: not measured (no worker).  A live worker whose camera went quiet keeps beating.
    frame_age_ns: int = -1
    fps: float = 0.0  # frames per second over the last second or so


class CommandKind(enum.Enum):
    START = "start"
    STOP = "stop"
    RESET = "reset"
    CALIBRATE = "calibrate"  # arg: "begin" | "next" | "abort" | "touch:<n>" | "capture"
    JOG = "jog"  # Command.jog holds the request
    RELOAD = "reload"  # recipes validated outside step; arg is a reload generation number
    HOME = "home"


class JogAction(enum.Enum):
    MOVE = "move"  # JogRequest.axis by JogRequest.delta
    BELT = "belt"  # JogRequest.value: one of JOG_VALUES[BELT]
    GRIPPER = "gripper"
    VALVE = "valve"


JOG_AXES = ("x", "y", "z", "r")  # mm for x, y, z; degrees for r
JOG_VALUES: Mapping[JogAction, tuple[str, ...]] = MappingProxyType({
    JogAction.BELT: ("forward", "reverse", "stop"),
    JogAction.GRIPPER: ("open", "close"),
    JogAction.VALVE: ("on", "off"),
})


@dataclass(frozen=True, slots=True)
class JogRequest:
    """One jog, as the control API validated it; ``step`` executes it as it is."""

    action: JogAction
    axis: str = ""  # MOVE: one of JOG_AXES
    delta: float = 0.0  # MOVE: relative to the measured position
    value: str = ""  # BELT, GRIPPER, VALVE: one of JOG_VALUES[action]
    robot: int = 0  # MOVE, GRIPPER, VALVE: which robot along the line (0 = the first)


@dataclass(frozen=True, slots=True)
class Command:
    kind: CommandKind
    arg: str = ""
    seq: int = 0  # API request id, echoed in events
    jog: JogRequest | None = None  # JOG only
    # RELOAD only: the validated recipe set (``cell.config.recipes.Recipe``), carried in the
    # input image so that a recording holds it and its replay applies the same recipes
    recipes: tuple[Any, ...] | None = None


@dataclass(frozen=True, slots=True)
class PlanOffer:
    """A pick plan made outside the scan (in the scan thread's slack, after the scan before),
    for the scan that starts at ``at_ns``: the step takes it as an input, so a recorded run
    replays it and the step stays deterministic.  ``plan`` is the planner's own (None: nothing
    to start yet); ``notes`` are what the planning found about targets, applied by the step:
    (target id or -1, why, counted as a rejection); ``place``: the pose over the bin."""

    at_ns: int
    plan: Any = None
    notes: tuple[tuple[int, str, bool], ...] = ()
    place: Any = None
    robot: int = 0  # the robot (index along the line) the plan is for


@dataclass(frozen=True, slots=True)
class StationIn:
    """What one more robot along the line (the second, third, ...) reports: its robot, its
    tool devices and the safety inputs of its zone.  The first robot's are the input image's
    own ``robot``, ``gripper``, ``vacuum`` and ``safety``."""

    robot: RobotIn = RobotIn()
    gripper: GripperIn = GripperIn()
    vacuum: VacuumIn = VacuumIn()
    safety: SafetyIn = SafetyIn()


@dataclass(frozen=True, slots=True)
class InputImage:
    """One consistent snapshot of everything the cell knows at the start of a scan."""

    encoder: EncoderIn = EncoderIn()
    conveyor: ConveyorIn = ConveyorIn()
    gripper: GripperIn = GripperIn()
    vacuum: VacuumIn = VacuumIn()
    robot: RobotIn = RobotIn()
    safety: SafetyIn = SafetyIn()
    vision: VisionIn = VisionIn()
    detections: tuple[Detection, ...] = ()  # new since the last scan
    commands: tuple[Command, ...] = ()  # new since the last scan
    watchdog_trips: int = 0  # cumulative stalls seen by the scan engine's watchdog
    plan: PlanOffer | None = None  # made since the last scan (planning out of the scan)
    stations: tuple[StationIn, ...] = ()  # the second robot along the line and the ones after it


class RobotOp(enum.Enum):
    MOVE = "MA"  # absolute move
    MOVE_REL = "MI"  # incremental move
    HALT = "HALT"
    POWER = "POWER"
    CONTROLLER = "CONTROLLER"


@dataclass(frozen=True, slots=True)
class RobotCommand:
    """A robot request; targets are flange positions in the robot frame (mm, degrees)."""

    op: RobotOp
    seq: int
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    r: float = 0.0
    speed_pct: float = 100.0
    accel_pct: float = 100.0
    decel_pct: float = 100.0
    scurve: int = 0
    # a straight line (l1), as the reference server's default (ace.cs) and its client always
    # move; l0 (joint-interpolated) curves on a Delta, and near the belt that path is not planned
    straight: bool = True
    wait: bool = False
    on: bool = True  # POWER / CONTROLLER argument


class GripperMode(enum.Enum):
    IDLE = "idle"
    OPEN = "open"  # move to width_mm
    CLOSE = "close"  # push closed with force_n


@dataclass(frozen=True, slots=True)
class GripperOut:
    mode: GripperMode = GripperMode.IDLE
    width_mm: float = 130.0
    force_n: float = 0.0


@dataclass(frozen=True, slots=True)
class ConveyorOut:
    run: bool = False
    forward: bool = True
    speed_pct: float = 0.0


@dataclass(frozen=True, slots=True)
class Lamps:
    green: bool = False
    amber: bool = False
    red: bool = False


@dataclass(frozen=True, slots=True)
class Event:
    """Something step wants logged or stored; the writer outside step handles it."""

    name: str  # e.g. "fault.enter", "pick.done"
    fields: tuple[tuple[str, object], ...] = ()

    def as_dict(self) -> dict[str, object]:
        return dict(self.fields)


@dataclass(frozen=True, slots=True)
class StationOut:
    """What step writes to one more robot along the line (the first's: the output image's own)."""

    robot: tuple[RobotCommand, ...] = ()
    gripper: GripperOut = GripperOut()
    valve_on: bool = False


@dataclass(frozen=True, slots=True)
class OutputImage:
    robot: tuple[RobotCommand, ...] = ()  # new requests this scan, in order
    gripper: GripperOut = GripperOut()
    valve_on: bool = False
    conveyor: ConveyorOut = ConveyorOut()
    lamps: Lamps = Lamps()
    events: tuple[Event, ...] = field(default=())
    stations: tuple[StationOut, ...] = ()  # the second robot along the line and the ones after it


SAFE_OUTPUT = OutputImage()
