"""The status of the running cell: one typed object, built here and nowhere else.

The control API's ``status`` reply is ``CellStatus.as_dict()``; `cell status` (text and
``--json``), `cell jog`, `cell calibrate guide` and systemd's STATUS= line read it, and so
will anything that publishes the cell's state (web view, metrics, OPC UA).  The devices part
is the latest input image itself: what the devices report, not what was commanded.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping

from cell.core.image import (ConveyorIn, EncoderIn, GripperIn, Health, InputImage, RobotIn, SafetyIn, VacuumIn,
                             VisionIn)
from cell.fsm.cell_machine import FAULT_ADVICE

if TYPE_CHECKING:  # `cell status` and `cell jog` import this module through the client: keep it light
    from cell.cycle import ScanStatistics
    from cell.engine.runtime import CellRuntime

DeviceIn = RobotIn | ConveyorIn | EncoderIn | GripperIn | VacuumIn | SafetyIn | VisionIn


@dataclass(frozen=True)
class Devices:
    """Each device's latest snapshot, as the scan read it: the devices of the input image
    (its detections and commands are not status), under the same names."""

    robot: RobotIn
    conveyor: ConveyorIn
    encoder: EncoderIn
    gripper: GripperIn
    vacuum: VacuumIn
    safety: SafetyIn
    vision: VisionIn

    @classmethod
    def of(cls, inp: InputImage) -> "Devices":
        return cls(**{f.name: getattr(inp, f.name) for f in dataclasses.fields(cls)})

    def items(self) -> list[tuple[str, DeviceIn]]:
        return [(f.name, getattr(self, f.name)) for f in dataclasses.fields(self)]


@dataclass(frozen=True)
class FaultStatus:
    reason: str  # a FaultReason value, e.g. "device_lost"
    detail: str
    advice: str  # what the operator does about it


@dataclass(frozen=True)
class PickSummary:
    category: str
    result: str  # a PickResult value
    reason: str


@dataclass(frozen=True)
class Refusal:
    """The latest command step refused (a ``*.refused`` event); ``seq`` counts them."""

    seq: int
    what: str  # "jog", "calib", "start" ...
    reason: str


@dataclass(frozen=True)
class RobotStatus:
    """One robot along the line: its pick, its own fault (degraded running), its counts and
    its position (from its driver)."""

    name: str
    pick: str
    fault: FaultStatus | None
    picks_ok: int
    picks_failed: int
    position: tuple[float, float, float, float]  # x, y, z mm and r degrees
    health: str


@dataclass(frozen=True)
class CellStatus:
    state: str  # a CellState value
    fault: FaultStatus | None
    pick: str  # the pick machine's state
    targets: int  # tracked targets
    picks_ok: int
    picks_failed: int
    last_picks: tuple[PickSummary, ...]  # the latest ten, oldest first
    calibrated: bool
    scan: ScanStatistics
    devices: Devices
    last_refusal: Refusal | None = None
    calibration: Mapping[str, Any] | None = None  # progress of `cell calibrate guide`
    recipes_reload: Mapping[str, Any] | None = None  # outcome of the latest reload request
    statistics: Mapping[str, Any] | None = None  # the statistics writer: on (counts) or off (why)
    robots: tuple[RobotStatus, ...] = ()  # every robot along the line, upstream first

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON values: enums by their lower-case name, tuples as lists."""
        return {
            "state": self.state,
            "fault": _plain(self.fault),
            "pick": self.pick,
            "targets": self.targets,
            "picks_ok": self.picks_ok,
            "picks_failed": self.picks_failed,
            "last_picks": [_plain(p) for p in self.last_picks],
            "calibrated": self.calibrated,
            "scan": self.scan.as_dict(),
            "devices": {name: _plain(dev) for name, dev in self.devices.items()},
            "last_refusal": _plain(self.last_refusal),
            "calibration": self.calibration,
            "recipes_reload": self.recipes_reload,
            "statistics": self.statistics,
            "robots": [_plain(r) for r in self.robots],
        }


def _plain(obj: Any) -> Any:
    if obj is None:
        return None
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = v.name.lower() if isinstance(v, Health) else v
    return out


def cell_status(rt: CellRuntime, *, last_refusal: Refusal | None = None,
                calibration: Mapping[str, Any] | None = None,
                recipes_reload: Mapping[str, Any] | None = None,
                statistics: Mapping[str, Any] | None = None) -> CellStatus:
    """The status of ``rt`` now; call from any thread (it only reads)."""
    ctl = rt.ctl
    f = ctl.cell.fault
    return CellStatus(
        state=ctl.cell.state,
        fault=None if f is None else FaultStatus(f.reason.value, f.detail, FAULT_ADVICE[f.reason]),
        pick=ctl.pick.state,
        targets=ctl.planner.target_count(),
        picks_ok=ctl.picks_ok,
        picks_failed=ctl.picks_failed,
        last_picks=tuple(PickSummary(o.category, o.result.value, o.reason) for o in ctl.last_outcomes),
        calibrated=ctl.calibrated,
        scan=rt.engine.snapshot(),
        devices=Devices.of(rt.inputs),
        last_refusal=last_refusal,
        calibration=calibration,
        recipes_reload=recipes_reload,
        statistics=statistics,
        robots=tuple(_robot_status(st, rt.inputs) for st in getattr(ctl, "stations", ())),
    )


def _robot_status(st: Any, inp: InputImage) -> RobotStatus:
    f = st.fault
    rb = st.devices(inp).robot
    return RobotStatus(st.name, st.pick.state,
                       None if f is None else FaultStatus(f.reason.value, f.detail, FAULT_ADVICE[f.reason]),
                       st.picks_ok, st.picks_failed, (rb.x, rb.y, rb.z, rb.r), rb.health.name.lower())
