"""``robots:`` several robots along one belt, behind one camera and one encoder.

Optional: without it the cell has one robot, made of the top-level ``robot``, ``tools`` and
``bins`` sections and the first device of each kind (today's file, unchanged).  With it::

    robots:
      degraded: true          # a robot that faults stops alone and the others take its targets
      line:
        - {name: r1}          # the top-level sections and the first robot/gripper/vacuum/safety
        - name: r2
          offset_mm: 1200     # its lines lie this far downstream of r1's (nominal; calibration measures them)
          devices: {robot: robot2, gripper: gripper2, vacuum: vacuum2, safety: safety2}
          # robot:, tools:, bins: the robot's own sections when it differs (the same schema)

Robots are listed upstream first.  Each has its own window between its upstream and downstream
lines; the windows must not overlap (a robot never reaches into another's), which is what makes
a collision between a robot and an object another one holds impossible.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Mapping

from cell.config import bins as bins_section
from cell.config import robot as robot_section
from cell.config import tools as tools_section
from cell.config.bins import Bin
from cell.config.devices import GripperSpec, RobotSpec, SafetySpec, VacuumSpec
from cell.config.devices.common import DeviceSpec
from cell.config.devices.vacuum import link as link_vacuum
from cell.config.dsl import Section
from cell.config.robot import Robot
from cell.config.tools import Tools

if TYPE_CHECKING:
    from cell.config.loader import Config

# the devices each robot has of its own (the camera, encoder and conveyor belong to the line)
ROLES: Mapping[str, type[DeviceSpec]] = {"robot": RobotSpec, "gripper": GripperSpec, "vacuum": VacuumSpec,
                                         "safety": SafetySpec}
REQUIRED_ROLES = ("robot", "gripper", "vacuum")
MAX_ROBOTS = 8


@dataclass(frozen=True)
class RobotPlace:
    """One robot along the line: where it stands, its own sections and devices."""

    name: str
    offset_mm: float  # its lines lie this far downstream of the first robot's (nominal)
    robot: Robot
    tools: Tools
    bins: dict[str, Bin]
    devices: dict[str, str] = field(default_factory=dict)  # role -> device name (safety may be absent)


@dataclass(frozen=True)
class Line:
    robots: tuple[RobotPlace, ...]
    degraded: bool = False  # one robot faulted: the others sort on (False: the line stops)

    @property
    def several(self) -> bool:
        return len(self.robots) > 1

    def index(self, name: str) -> int | None:
        return next((i for i, r in enumerate(self.robots) if r.name == name), None)


def single(robot: Robot, tools: Tools, bins: dict[str, Bin], devices: Mapping[str, DeviceSpec]) -> Line:
    """The line of a cell without a ``robots:`` section: one robot, the first device of each kind."""
    return Line((RobotPlace("r1", 0.0, robot, tools, bins, _first_devices(devices)),))


def _first_devices(devices: Mapping[str, DeviceSpec]) -> dict[str, str]:
    out: dict[str, str] = {}
    for role, kind in ROLES.items():
        name = next((n for n, d in devices.items() if isinstance(d, kind)), None)
        if name is not None:
            out[role] = name
    return out


def load(top: Section, robot: Robot, tools: Tools, bins: dict[str, Bin], devices: dict[str, DeviceSpec],
         downstream_mm: float) -> tuple[Line, dict[str, DeviceSpec]]:
    """The line, and the devices with each vacuum linked to its own robot's gripper.

    ``downstream_mm`` is ``lines.downstream_mm`` (L2): each robot's window is that long, so
    the offsets of neighbours must differ by at least that much."""
    if not top.has("robots"):
        return single(robot, tools, bins, devices), devices
    s = top.getsection("robots")
    degraded = s.getbool("degraded", False)
    entries = s.getseq("line")
    if not entries:
        s.error("line", "must list at least one robot (the first is the top-level robot: section)")
    if len(entries) > MAX_ROBOTS:
        s.error("line", f"at most {MAX_ROBOTS} robots along one belt, got {len(entries)}")
    places: list[RobotPlace] = []
    owner: dict[str, str] = {}  # device name -> robot name
    for i, e in enumerate(entries):
        place = _place(e, i, robot, tools, bins, devices, owner, places, downstream_mm)
        if place is not None:
            places.append(place)
        e.finish()
    s.finish()
    per_robot = {n for n, d in devices.items() if isinstance(d, tuple(ROLES.values()))}
    for name in sorted(per_robot - set(owner)):
        top.error("devices", f"devices.{name} ({devices[name].kind}) belongs to no robot: name it under "
                             "robots.line[...].devices, or remove it")
    devices = dict(devices)
    for p in places:  # each suction valve is on its own robot's gripper
        vac, grip = p.devices.get("vacuum"), p.devices.get("gripper")
        if vac in devices and grip in devices and isinstance(devices[vac], VacuumSpec) \
                and isinstance(devices[grip], GripperSpec):
            devices[vac] = link_vacuum(devices[vac], devices[grip], s)  # type: ignore[arg-type]
    return Line(tuple(places), degraded), devices


def _place(e: Section, i: int, robot: Robot, tools: Tools, bins: dict[str, Bin],
           devices: Mapping[str, DeviceSpec], owner: dict[str, str], before: list[RobotPlace],
           window_mm: float) -> RobotPlace | None:
    name = e.getstr("name", f"r{i + 1}")
    if any(p.name == name for p in before):
        e.error("name", f"robot {name!r} is listed twice")
    offset = e.getfloat("offset_mm", 0.0, minval=0.0, maxval=100000.0, unit="mm")
    if i == 0 and offset != 0.0:
        e.error("offset_mm", "the first robot is where the offsets are measured from: leave it out or write 0")
    if before and math.isfinite(offset):
        prev = before[-1]
        gap = offset - prev.offset_mm
        if gap < window_mm:
            e.error("offset_mm", f"{name}'s window would overlap {prev.name}'s: robots are listed upstream "
                                 f"first, {gap:g} mm apart; they must be at least lines.downstream_mm "
                                 f"({window_mm:g} mm) apart")
    own_robot = robot_section.load(e) if e.has("robot") else robot
    own_tools = tools_section.load(e) if e.has("tools") else tools
    own_bins = bins_section.load(e, (own_robot.workspace.z_min_mm, own_robot.workspace.z_max_mm)) \
        if e.has("bins") else bins
    if set(own_bins) != set(bins):
        e.error("bins", f"must name the same bins as the top-level bins: ({', '.join(bins)}): the recipes "
                        "send each category to a bin by name, at whichever robot picks it")
    named = _devices(e, i, devices, owner, name)
    if named is None:
        return None
    return RobotPlace(name, offset, own_robot, own_tools, own_bins, named)


def _devices(e: Section, i: int, devices: Mapping[str, DeviceSpec], owner: dict[str, str],
             robot_name: str) -> dict[str, str] | None:
    if not e.has("devices"):
        if i > 0:
            e.error("devices", "the second robot and the ones after it name their own devices: "
                               "{robot: ..., gripper: ..., vacuum: ..., safety: ...}")
            return None
        named = {role: n for role, n in _first_devices(devices).items() if n not in owner}
    else:
        d = e.getsection("devices")
        named = {}
        for role in ROLES:
            if d.has(role):
                named[role] = d.getstr(role)
        d.finish()
        for role in REQUIRED_ROLES:
            if role not in named:
                d.error(role, f"robot {robot_name} needs its {role} device")
        for role, dev in named.items():
            spec = devices.get(dev)
            if spec is None:
                d.error(role, f"names device {dev!r}, which is not under devices:")
            elif not isinstance(spec, ROLES[role]):
                d.error(role, f"devices.{dev} is a {spec.kind}, not a {role}")
    for role, dev in named.items():
        if dev in owner and owner[dev] != robot_name:
            e.error("devices", f"devices.{dev} is already {owner[dev]}'s: each robot has its own {role}")
        owner[dev] = robot_name
    return named


def replicate(cfg: "Config", n: int, spacing_mm: float = 1200.0, *, degraded: bool = True) -> "Config":
    """``cfg`` with ``n`` robots along the belt: the first as configured, each next one
    ``spacing_mm`` further downstream, the same model, tools and bin layout in its own frame.

    For ``--robots N`` of the simulator, the benchmarks and the demo: robot k's devices are
    copies of the first's, its robot server on the next port, its tool devices on the units
    after (units + 10·k), which is how the simulator serves them."""
    from dataclasses import replace

    if n < 1 or n > MAX_ROBOTS:
        raise ValueError(f"--robots must be 1..{MAX_ROBOTS}, got {n}")
    first = cfg.robots[0]
    if spacing_mm < cfg.lines.downstream_mm:
        raise ValueError(f"robots {spacing_mm:g} mm apart would overlap: the windows are lines.downstream_mm "
                         f"({cfg.lines.downstream_mm:g} mm) long")
    devices = dict(cfg.devices)
    places = [first]
    for k in range(1, n):
        names: dict[str, str] = {}
        for role, dev in first.devices.items():
            spec = cfg.devices[dev]
            new = f"{dev}{k + 1}"
            if isinstance(spec, RobotSpec):
                spec = replace(spec, name=new, port=spec.port + k)
            elif hasattr(spec, "unit"):
                spec = replace(spec, name=new, unit=spec.unit + 10 * k)  # type: ignore[call-arg]
            else:
                spec = replace(spec, name=new)
            devices[new] = spec
            names[role] = new
        places.append(RobotPlace(f"r{k + 1}", k * spacing_mm, first.robot, first.tools, first.bins, names))
    for p in places[1:]:
        vac, grip = p.devices.get("vacuum"), p.devices.get("gripper")
        if vac and grip:
            devices[vac] = replace(devices[vac], valve_unit=devices[grip].unit)  # type: ignore[call-arg, attr-defined]
    return replace(cfg, devices=devices, line=Line(tuple(places), degraded and n > 1))
