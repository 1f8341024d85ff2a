"""``cell.yaml`` + ``recipes/*.yaml`` → validated, typed, immutable configuration.

One module per section (Klipper style: ``timing``, ``buses``, ``devices`` — one module per
device kind —, ``belt``, ``lines``, ``robot``, ``tools``, ``bins``, ``vision``, ``policy``,
``paths``, ``sim``, ``recipes``): each reads its options with types and bounds and nothing
else; unknown options are errors; cross-references (a device's bus, a recipe's bin, a label
claimed twice) are checked once what they refer to is read.  All problems of all files are
reported together and nothing is returned unless the whole set is valid.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TypeVar

from cell.config import belt as belt_section
from cell.config import bins as bins_section
from cell.config import buses as buses_section
from cell.config import devices as devices_section
from cell.config import lines as lines_section
from cell.config import paths as paths_section
from cell.config import policy as policy_section
from cell.config import robot as robot_section
from cell.config import robots as robots_section
from cell.config import sim as sim_section
from cell.config import timing as timing_section
from cell.config import web as web_section
from cell.config import tools as tools_section
from cell.config import vision as vision_section
from cell.config.belt import Belt
from cell.config.bins import Bin
from cell.config.buses import Bus
from cell.config.devices import (CameraSpec, ConveyorSpec, DeviceSpec, EncoderSpec, GripperSpec, ModbusDeviceSpec,
                                 RobotSpec, SafetySpec, VacuumSpec)
from cell.config.dsl import ConfigError, Problems, open_file
from cell.config.lines import Lines
from cell.config.paths import Paths
from cell.config.policy import Policy
from cell.config.recipes import CATEGORY_TOOLS, Recipe, load_recipes
from cell.config.robot import Kinematics, Robot, Workspace
from cell.config.robots import Line, RobotPlace
from cell.config.sim import Sim
from cell.config.timing import Timing
from cell.config.web import Web
from cell.config.tools import MAX_OPENING_MM, Tool, Tools
from cell.config.vision import Vision

__all__ = ["Belt", "Bin", "Bus", "CATEGORY_TOOLS", "CameraSpec", "Config", "ConfigError", "ConveyorSpec",
           "DEFAULT_CONFIG", "DeviceSpec", "EncoderSpec", "GripperSpec", "Kinematics", "Line", "Lines", "MAX_OPENING_MM",
           "ModbusDeviceSpec", "Paths", "Policy", "Recipe", "RobotPlace", "RobotSpec", "Robot", "SafetySpec", "Sim", "Timing",
           "Tool", "Tools", "VacuumSpec", "Vision", "Workspace", "load_config", "load_recipes", "summary"]

DEFAULT_CONFIG = Path("cell.yaml")
D = TypeVar("D", bound=DeviceSpec)


@dataclass(frozen=True)
class Config:
    file: str
    name: str
    timing: Timing
    buses: dict[str, Bus]
    devices: dict[str, DeviceSpec]  # by name; one device of each kind
    belt: Belt
    lines: Lines
    robot: Robot
    tools: Tools
    bins: dict[str, Bin]
    vision: Vision
    policy: Policy
    paths: Paths
    sim: Sim
    recipes: tuple[Recipe, ...] = field(default=())
    web: Web = field(default_factory=lambda: Web(False, "127.0.0.1", 8470, None, 4.0, 4.0, True))
    line: Line | None = None  # the robots along the belt (None: one, from robot/tools/bins; see ``robots``)

    @property
    def robots(self) -> tuple[RobotPlace, ...]:
        """Every robot along the belt, upstream first (the first is ``robot``/``tools``/``bins``)."""
        if self.line is not None:
            return self.line.robots
        return robots_section.single(self.robot, self.tools, self.bins, self.devices).robots

    @property
    def degraded(self) -> bool:
        """May the line sort on with a robot faulted?"""
        return self.line is not None and self.line.degraded and len(self.line.robots) > 1

    @property
    def period_ns(self) -> int:
        return int(round(self.timing.scan_period_ms * 1e6))

    def device(self, spec: type[D]) -> D | None:
        """The cell's device of a kind, e.g. ``cfg.device(RobotSpec)`` (there is at most one), or None."""
        return next((d for d in self.devices.values() if isinstance(d, spec)), None)

    def recipe_for(self, label: str) -> Recipe | None:
        for r in self.recipes:
            if label in r.labels:
                return r
        return None

    @property
    def recipe_labels(self) -> tuple[str, ...]:
        """Every label a recipe claims (what a detector's classes must map to)."""
        return tuple(lab for r in self.recipes for lab in r.labels)

    def with_recipes(self, recipes: tuple[Recipe, ...]) -> "Config":
        return replace(self, recipes=recipes)


def load_config(path: Path | str = DEFAULT_CONFIG, *, with_recipes: bool = True,
                text: str | None = None) -> Config:
    """Load and validate a cell configuration; raises :class:`ConfigError` listing everything."""
    path = Path(path)
    problems = Problems()
    top = open_file(path, problems, text)
    if not top.valid:
        problems.raise_if_any()
    base = path.resolve().parent
    name = top.getstr("name", "cell")
    timing = timing_section.load(top)
    buses = buses_section.load(top)
    devices = devices_section.load(top, buses)
    belt = belt_section.load(top)
    lines = lines_section.load(top)
    robot = robot_section.load(top)
    tools = tools_section.load(top)
    bins = bins_section.load(top, (robot.workspace.z_min_mm, robot.workspace.z_max_mm))
    vision = vision_section.load(top)
    policy = policy_section.load(top, bins)
    paths = paths_section.load(top, base)
    sim = sim_section.load(top)
    web = web_section.load(top, base)
    devices = devices_section.with_belt(devices, belt)
    line, devices = robots_section.load(top, robot, tools, bins, devices, lines.downstream_mm)
    top.finish()
    recipes: tuple[Recipe, ...] = ()
    if with_recipes and not problems.items:
        recipes = load_recipes(paths.recipes, problems, bins)
    problems.raise_if_any()
    return Config(file=str(path), name=name, timing=timing, buses=buses, devices=devices, belt=belt,
                  lines=lines, robot=robot, tools=tools, bins=bins, vision=vision, policy=policy,
                  paths=paths, sim=sim, recipes=recipes, web=web, line=line)


def summary(cfg: Config) -> str:
    """A short human summary for ``cell check``."""
    lines = [f"cell {cfg.name!r} from {cfg.file}: OK",
             f"  scan period {cfg.timing.scan_period_ms:g} ms, watchdog {cfg.timing.watchdog_ms:g} ms",
             f"  buses: " + ", ".join(f"{b.name} ({b.driver})" for b in cfg.buses.values()),
             f"  devices: " + ", ".join(f"{d.name}:{d.kind}" for d in cfg.devices.values()),
             f"  belt {cfg.belt.nominal_speed_mm_s:g} mm/s, lines L1={cfg.lines.upstream_mm:g} L2={cfg.lines.downstream_mm:g} mm",
             f"  bins: " + ", ".join(cfg.bins),
             f"  robots along the belt: " + ", ".join(f"{p.name} (+{p.offset_mm:g} mm: "
                                                       + ", ".join(p.devices.values()) + ")" for p in cfg.robots)
             + (", degraded running allowed" if cfg.degraded else ""),
             f"  policy {cfg.policy.name}, detector {cfg.vision.detector}",
             f"  recipes ({len(cfg.recipes)}):"]
    for r in cfg.recipes:
        tool = (f"gripper {r.force_n:g} N, margin {r.opening_margin:.0%}" if r.tool == "gripper"
                else f"suction {r.target_kpa:g} kPa ({r.weakest_kpa:g}..{r.strongest_kpa:g})")
        lines.append(f"    {r.category:<16} {'on ' if r.enabled else 'off'} prio {r.priority:<3} → {r.bin:<12} {tool}"
                     f"  labels: {', '.join(r.labels)}")
    return "\n".join(lines)
