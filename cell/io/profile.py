"""Modbus device profiles: register maps in YAML, validated like the rest of the configuration.

A profile names the registers of one device model by *role* (``count``, ``setpoint``,
``command`` …).  The device classes in :mod:`cell.io.devices` only know roles, so a
technician adds another drive model by writing a YAML file, not code.  Roles, their access
and the named values a role needs are checked per device kind, with file:line errors.

This module is pure configuration schema (no I/O beyond reading the YAML, no drivers), so
the plant simulator may import it to serve the same register maps.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from cell.config.devices import ModbusDeviceSpec
from cell.config.dsl import ConfigError, Mark, Problems, Section, open_file

PROFILE_DIR = Path(__file__).with_name("profiles")
KINDS = ("encoder", "conveyor", "gripper", "vacuum", "safety")


@dataclass(frozen=True)
class RoleRule:
    access: str  # "r" the role must be readable, "w" writable, "" either
    values: tuple[str, ...] = ()  # named values the role must define


@dataclass(frozen=True)
class KindSchema:
    required: Mapping[str, RoleRule]
    optional: Mapping[str, RoleRule]
    # param name -> (default or None if required, minval, maxval)
    params: Mapping[str, tuple[float | None, float, float]]


SCHEMAS: dict[str, KindSchema] = {
    "encoder": KindSchema(
        required={"count": RoleRule("r")},
        optional={"mode": RoleRule("w"), "direction": RoleRule("w"), "sample_ms": RoleRule("w"),
                  "zero": RoleRule("w"), "speed": RoleRule("r")},
        params={"counts_per_wrap": (None, 2, 2**32), "counts_per_turn": (1024, 1, 2**32),
                "perimeter_mm": (200.0, 1e-3, 1e5)},
    ),
    "conveyor": KindSchema(
        required={"command": RoleRule("w", ("run_forward", "run_reverse", "stop")),
                  "setpoint": RoleRule("w")},
        optional={"fault": RoleRule("r"), "output_freq": RoleRule("r"),
                  "status": RoleRule("r", ("running_forward", "running_reverse", "stopped"))},
        params={"rated_hz": (50.0, 1e-3, 1e4)},
    ),
    # a command-table gripper (RM-Axis): commands go to a table entry and run on a start edge
    # (see cell.io.rmaxis); the gap_* parameters map the finger gap to the axis position
    "gripper": KindSchema(
        required={"position": RoleRule("r"), "moving": RoleRule("r"), "reached": RoleRule("r"),
                  "start": RoleRule("w"), "select": RoleRule("w"), "command_table": RoleRule("w")},
        optional={"velocity": RoleRule("r"), "fault": RoleRule("r"), "force_sensor": RoleRule("r"),
                  "stop": RoleRule("w"), "servo": RoleRule("w"), "error_reset": RoleRule("w"),
                  "go_home": RoleRule("w"), "gone_home": RoleRule("r")},
        params={"max_opening_mm": (130.0, 1.0, 1000.0), "rated_force_n": (None, 0.1, 1e5),
                "gap_c0": (0.0, -1e6, 1e6), "gap_c1": (1.0, -1e6, 1e6), "gap_c2": (0.0, -1e6, 1e6),
                "gap_offset": (0.0, -1e6, 1e6), "gap_open_mm": (1e6, -1e6, 1e6),
                "gap_closed_mm": (-1e6, -1e6, 1e6), "axis_min": (0.0, -1e6, 1e6), "axis_max": (None, -1e6, 1e6),
                "command_stride": (20, 20, 1000), "command_entries": (16, 1, 1000),
                "execute_index": (15, 0, 999), "valve_on_command": (0, 0, 999),
                "valve_off_command": (0, 0, 999), "io_gap_ms": (10.0, 0.0, 1000.0),
                "move_velocity": (400.0, 1e-3, 1e6), "move_accel": (3000.0, 0.0, 1e7),
                "move_decel": (3000.0, 0.0, 1e7), "move_band": (0.1, 0.0, 1e3),
                "push_velocity": (400.0, 1e-3, 1e6)},
    ),
    "vacuum": KindSchema(
        required={"pressure": RoleRule("r")},
        optional={"valve": RoleRule("w", ("off", "on"))},
        params={},
    ),
    # safety contacts on a digital input word: each bit reads 1 while its circuit is closed
    # (e-stop released, guard shut), so a broken wire reads as pressed / open
    "safety": KindSchema(
        required={"inputs": RoleRule("r")},
        optional={},
        params={"estop_bit": (None, 0, 31), "guard_bit": (None, 0, 31)},
    ),
}


@dataclass(frozen=True)
class Register:
    """One value in the device's register space and how it converts to engineering units."""

    name: str
    address: int
    table: str = "holding"  # holding (fc 3/6/16) | input (fc 4, read only) | coil (fc 1/5, one bit)
    width: int = 16  # bits: 16 or 32
    word_order: str = "big"  # 32-bit only: big = high word at the lower address
    signed: bool = False
    type: str = "int"  # int | float (IEEE 754 single, 32-bit only)
    scale: float = 1.0  # engineering value = raw * scale
    access: str = "r"  # r | w | rw
    unit: str = ""
    values: tuple[tuple[str, int], ...] = ()  # named raw values (commands, states, faults)
    minval: float | None = None  # engineering limits checked before a write
    maxval: float | None = None

    @property
    def count(self) -> int:
        return 1 if self.table == "coil" else self.width // 16

    @property
    def readable(self) -> bool:
        return "r" in self.access

    @property
    def writable(self) -> bool:
        return "w" in self.access

    def value_of(self, name: str) -> int:
        for n, v in self.values:
            if n == name:
                return v
        raise KeyError(f"register {self.name} has no named value {name!r}")

    def name_of(self, raw: int) -> str:
        for n, v in self.values:
            if v == raw:
                return n
        return ""

    def decode_raw(self, regs: Sequence[int]) -> int:
        if self.width == 16:
            raw = regs[0] & 0xFFFF
        else:
            hi, lo = (regs[0], regs[1]) if self.word_order == "big" else (regs[1], regs[0])
            raw = ((hi & 0xFFFF) << 16) | (lo & 0xFFFF)
        if self.signed and raw >= 1 << (self.width - 1):
            raw -= 1 << self.width
        return raw

    def decode(self, regs: Sequence[int]) -> float:
        raw = self.decode_raw(regs)
        if self.type == "float":
            return struct.unpack(">f", (raw & 0xFFFFFFFF).to_bytes(4, "big"))[0] * self.scale
        return raw * self.scale

    def encode_raw(self, raw: int) -> list[int]:
        raw &= (1 << self.width) - 1  # two's complement for signed values
        if self.width == 16:
            return [raw]
        hi, lo = (raw >> 16) & 0xFFFF, raw & 0xFFFF
        return [hi, lo] if self.word_order == "big" else [lo, hi]

    def raw_of(self, value: float) -> int:
        """Engineering value -> raw integer, clamped to the register's range (a float's bits)."""
        if self.type == "float":
            return int.from_bytes(struct.pack(">f", value / self.scale), "big")
        raw = int(round(value / self.scale))
        lo = -(1 << (self.width - 1)) if self.signed else 0
        hi = (1 << (self.width - 1)) - 1 if self.signed else (1 << self.width) - 1
        return min(max(raw, lo), hi)

    def encode(self, value: float) -> list[int]:
        return self.encode_raw(self.raw_of(value))


@dataclass(frozen=True)
class Profile:
    name: str
    kind: str
    description: str
    registers: Mapping[str, Register]
    params: Mapping[str, float]
    setup: tuple[tuple[str, int], ...] = ()  # (role, raw value) written on every (re)connect
    default_unit: int = 0  # the unit id the reference device ships with (0 = none)
    source: str = ""

    def reg(self, role: str) -> Register:
        return self.registers[role]

    def has(self, role: str) -> bool:
        return role in self.registers

    def param(self, name: str) -> float:
        return self.params[name]


@dataclass(frozen=True)
class ReadBlock:
    """Registers read in one transaction: same table, strictly contiguous addresses."""

    table: str
    address: int
    count: int
    roles: tuple[str, ...] = field(default=())


def plan_reads(profile: Profile, roles: Sequence[str]) -> list[ReadBlock]:
    """Group the readable roles into as few reads as possible without reading gaps.

    Gaps are never bridged: a real device may answer ILLEGAL_ADDRESS for an address it
    does not implement.
    """
    regs = sorted((profile.reg(r) for r in roles if profile.has(r)),
                  key=lambda r: (r.table, r.address))
    blocks: list[ReadBlock] = []
    for r in regs:
        last = blocks[-1] if blocks else None
        if last and last.table == r.table and last.address + last.count == r.address:
            blocks[-1] = ReadBlock(r.table, last.address, last.count + r.count, last.roles + (r.name,))
        else:
            blocks.append(ReadBlock(r.table, r.address, r.count, (r.name,)))
    return blocks


@dataclass(frozen=True)
class GapMap:
    """Finger gap (mm) <-> axis position, for a gripper whose axis is not the gap.

    The fingers' geometry is ``axis = c2·g² + c1·g + c0 + offset`` on one monotonic branch of
    the parabola (the one that holds gap 0), limited to [axis_min, axis_max].  A *wanted* gap
    at or above ``open_mm`` commands the widest end and one at or below ``closed_mm`` the
    narrowest (the reference software's clamps); read-back positions are never clamped that way.
    """

    c0: float = 0.0
    c1: float = 1.0
    c2: float = 0.0
    offset: float = 0.0
    open_mm: float = 1e6
    closed_mm: float = -1e6
    axis_min: float = 0.0
    axis_max: float = 130.0

    @classmethod
    def of(cls, params: Mapping[str, float]) -> "GapMap":
        return cls(params["gap_c0"], params["gap_c1"], params["gap_c2"], params["gap_offset"],
                   params["gap_open_mm"], params["gap_closed_mm"], params["axis_min"], params["axis_max"])

    @property
    def _branch(self) -> float:
        """+1: the branch right of the parabola's vertex, -1: left of it (the one holding gap 0)."""
        return 1.0 if self.c2 == 0 or -self.c1 / (2 * self.c2) <= 0 else -1.0

    @property
    def decreasing(self) -> bool:
        """The axis position falls as the gap widens (the reference gripper: axis 0 = open)."""
        slope = self.c1 if self.c2 == 0 else self._branch * self.c2
        return slope < 0

    @property
    def axis_wide(self) -> float:
        return self.axis_min if self.decreasing else self.axis_max

    @property
    def axis_narrow(self) -> float:
        return self.axis_max if self.decreasing else self.axis_min

    def axis_at(self, gap_mm: float) -> float:
        """Axis position at which the fingers stand ``gap_mm`` apart."""
        p = (self.c2 * gap_mm + self.c1) * gap_mm + self.c0 + self.offset
        return min(max(p, self.axis_min), self.axis_max)

    def command_axis(self, gap_mm: float) -> float:
        """Axis position to command for a wanted gap (with the open/closed clamps)."""
        if gap_mm >= self.open_mm:
            return self.axis_wide
        if gap_mm <= self.closed_mm:
            return self.axis_narrow
        return self.axis_at(gap_mm)

    def gap_of(self, axis: float) -> float:
        """Finger gap (mm, >= 0) at an axis position: the inverse of :meth:`axis_at`."""
        k = self.c0 + self.offset - axis
        if self.c2 == 0:
            g = -k / self.c1
        else:
            disc = max(self.c1 * self.c1 - 4.0 * self.c2 * k, 0.0)
            g = (-self.c1 + self._branch * math.copysign(1.0, self.c2) * math.sqrt(disc)) / (2.0 * self.c2)
        return g if g > 0.0 else 0.0

    def problems(self) -> list[str]:
        out: list[str] = []
        if self.c1 == 0 and self.c2 == 0:
            out.append("gap_c1 and gap_c2 are both 0: the axis position would not depend on the gap")
        if self.axis_max <= self.axis_min:
            out.append(f"axis_max ({self.axis_max:g}) must be above axis_min ({self.axis_min:g})")
        if self.c2 != 0 and not out:
            for axis in (self.axis_min, self.axis_max):
                k = self.c0 + self.offset - axis
                if self.c1 * self.c1 - 4.0 * self.c2 * k < 0:
                    out.append(f"axis position {axis:g} has no finger gap on the gap_c* parabola")
        return out


def _gripper_param_problems(params: Mapping[str, float]) -> list[str]:
    out = GapMap.of(params).problems()
    n = params["command_entries"]
    for name in ("execute_index", "valve_on_command", "valve_off_command"):
        v = params[name]
        if v != int(v) or v >= n:
            out.append(f"{name} must be a whole command index below command_entries ({n:g}), got {v:g}")
    on, off = params["valve_on_command"], params["valve_off_command"]
    if bool(on) != bool(off) or (on and on == off):
        out.append("valve_on_command and valve_off_command go together and differ (0 and 0 = no valve)")
    if params["execute_index"] in (on, off) and on:
        out.append("execute_index must not be one of the valve's stored commands")
    return out


# -- loading ---------------------------------------------------------------------------

def profile_path(name_or_path: str | Path, search: Sequence[Path] = ()) -> Path:
    """A profile name (``vfd-ref``) is looked up in ``search`` then the packaged profiles."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or len(p.parts) > 1:
        return p
    for d in (*search, PROFILE_DIR):
        cand = Path(d) / f"{p.name}.yaml"
        if cand.exists():
            return cand
    return PROFILE_DIR / f"{p.name}.yaml"


def list_profiles(search: Sequence[Path] = ()) -> list[str]:
    names = {f.stem for d in (*search, PROFILE_DIR) for f in Path(d).glob("*.yaml")}
    return sorted(names)


def load_profile(name_or_path: str | Path, search: Sequence[Path] = ()) -> Profile:
    """Load and validate one profile; raises :class:`ConfigError` listing every problem."""
    problems = Problems()
    prof = read_profile(profile_path(name_or_path, search), problems)
    problems.raise_if_any()
    assert prof is not None
    return prof


def resolve_profiles(specs: Iterable[ModbusDeviceSpec], search: Sequence[Path] = ()) -> dict[str, Profile]:
    """The profile of each configured device, by device name, validated for the device's kind.

    A profile that is missing, invalid or for another kind is reported at the device's
    ``profile`` option in cell.yaml (a profile's own problems at its own lines); raises
    :class:`ConfigError` listing everything, and returns nothing unless all are good.
    """
    problems = Problems()
    out: dict[str, Profile] = {}
    read: dict[Path, Profile | None] = {}
    for spec in specs:
        at = spec.profile_at or Mark("(configuration)", 1, 1, f"devices.{spec.name}.profile")
        path = profile_path(spec.profile, search)
        if not path.is_file():
            problems.items.append(at.problem(f"cannot read profile {spec.profile!r}: no file {path}; the "
                                             f"packaged profiles are {', '.join(list_profiles(search))}"))
            continue
        if path not in read:
            read[path] = read_profile(path, problems)
        prof = read[path]
        if prof is None:
            problems.items.append(at.problem(f"profile {spec.profile!r} is not valid ({path}: see its problems)"))
        elif prof.kind != spec.kind:
            problems.items.append(at.problem(f"profile {prof.name} is for a {prof.kind}, not a {spec.kind}"))
        else:
            out[spec.name] = prof
    problems.raise_if_any()
    return out


def read_profile(path: Path | str, problems: Problems, text: str | None = None) -> Profile | None:
    """Validate a profile into ``problems`` (for loading it alongside cell.yaml)."""
    before = len(problems.items)
    top = open_file(path, problems, text)
    if not top.valid:
        return None
    name = top.getstr("name")
    kind = top.getchoice("kind", KINDS)
    description = top.getstr("description", "", nonempty=False)
    default_unit = top.getint("default_unit", 0, minval=0, maxval=247)
    schema = SCHEMAS[kind]
    registers: dict[str, Register] = {}
    for role, sec in top.getsections("registers"):
        reg = _read_register(role, sec)
        if reg is None:
            continue
        rule = schema.required.get(role) or schema.optional.get(role)
        if rule is None:
            known = ", ".join([*schema.required, *schema.optional])
            sec.problems.add(sec.file, sec.node, sec.path,
                             f"unknown register role for kind {kind}; known roles: {known}")
            continue
        _check_role(sec, reg, rule)
        registers[role] = reg
    if top.has("registers"):
        for role in schema.required:
            if role not in registers and not any(p.option == f"registers.{role}" for p in problems.items[before:]):
                top.error("registers", f"kind {kind} needs register role {role!r}")
    params: dict[str, float] = {}
    psec = top.getsection("params", required=False)
    for pname, (default, lo, hi) in schema.params.items():
        if default is None:
            params[pname] = psec.getfloat(pname, minval=lo, maxval=hi)
        else:
            params[pname] = psec.getfloat(pname, default, minval=lo, maxval=hi)
    if psec.node is not None:
        psec.finish()
    setup: list[tuple[str, int]] = []
    for item in top.getseq("setup", required=False):
        role = item.getstr("register")
        value = item.getint("value", minval=-(1 << 31), maxval=(1 << 32) - 1)
        if item.has("register") and role not in registers:
            item.error("register", f"no register role {role!r} in this profile")
        elif role in registers and not registers[role].writable:
            item.error("register", f"register {role!r} is not writable")
        else:
            setup.append((role, value))
        item.finish()
    if kind == "encoder" and "count" in registers and "counts_per_wrap" in params:
        if params["counts_per_wrap"] > 2 ** registers["count"].width:
            top.error("params", f"counts_per_wrap exceeds the {registers['count'].width}-bit count register")
    if kind == "gripper" and len(problems.items) == before:
        for why in _gripper_param_problems(params):
            top.error("params", why)
    top.finish()
    if len(problems.items) > before:
        return None
    return Profile(name=name, kind=kind, description=description, registers=registers,
                   params=params, setup=tuple(setup), default_unit=default_unit, source=str(path))


def _read_register(role: str, sec: Section) -> Register | None:
    if not sec.valid:
        return None
    address = sec.getint("address", minval=0, maxval=65535)
    table = sec.getchoice("table", ("holding", "input", "coil"), "holding")
    width = sec.getint("width", 16)
    if width not in (16, 32):
        sec.error("width", f"must be 16 or 32, got {width}")
    elif table == "coil" and sec.has("width"):
        sec.error("width", "a coil is one bit; it has no width")
    word_order = sec.getchoice("word_order", ("big", "little"), "big")
    signed = sec.getbool("signed", False)
    rtype = sec.getchoice("type", ("int", "float"), "int")
    if rtype == "float" and width != 32:
        sec.error("type", "a float (IEEE 754 single) needs width: 32")
    scale = sec.getfloat("scale", 1.0)
    if scale == 0:
        sec.error("scale", "must not be 0")
    access = sec.getchoice("access", ("r", "w", "rw"), "r")
    if table == "input" and "w" in access:
        sec.error("access", "input registers are read only; use table: holding")
    unit = sec.getstr("unit", "", nonempty=False)
    sec.getstr("description", "", nonempty=False)
    minval = sec.getfloat("min", math.nan)
    maxval = sec.getfloat("max", math.nan)
    values: list[tuple[str, int]] = []
    vsec = sec.getsection("values", required=False)
    if vsec.node is not None:
        lo = -(1 << (width - 1)) if signed else 0
        hi = (1 << (width - 1)) - 1 if signed else (1 << width) - 1
        for vname in vsec.keys():
            values.append((vname, vsec.getint(vname, minval=lo, maxval=hi)))
    sec.finish()
    return Register(name=role, address=address, table=table, width=width if width in (16, 32) else 16,
                    word_order=word_order, signed=signed, type=rtype, scale=scale or 1.0, access=access,
                    unit=unit, values=tuple(values),
                    minval=None if math.isnan(minval) else minval,
                    maxval=None if math.isnan(maxval) else maxval)


def _check_role(sec: Section, reg: Register, rule: RoleRule) -> None:
    if rule.access == "r" and not reg.readable:
        sec.error("access", f"role {reg.name} must be readable (r or rw)")
    if rule.access == "w" and not reg.writable:
        sec.error("access", f"role {reg.name} must be writable (w or rw)")
    have = {n for n, _ in reg.values}
    missing = [v for v in rule.values if v not in have]
    if missing:
        sec.error("values" if sec.has("values") else "", f"role {reg.name} needs named values: {', '.join(missing)}")


__all__ = ["ConfigError", "GapMap", "Profile", "ReadBlock", "Register", "SCHEMAS", "KINDS", "PROFILE_DIR",
           "list_profiles", "load_profile", "plan_reads", "profile_path", "read_profile", "resolve_profiles"]
