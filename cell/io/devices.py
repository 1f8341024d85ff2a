"""Modbus devices: encoder, conveyor drive, gripper, vacuum — profile driven.

Each device registers its polls on a :class:`~cell.io.bus.Bus`; replies arrive in the bus
thread and update one immutable "latest" state.  The scan calls ``snapshot(now_ns)`` (cheap,
lock free: one attribute read) to get the matching dataclass of :mod:`cell.core.image`, and
``apply(out)`` with the latest output value; a write is queued only when the value changed
(and re-asserted after a reconnect, as a fieldbus re-sends its process image).

Health, evaluated at snapshot time so a dead bus thread cannot hide it:
ERROR while the last answer to any of the device's reads was a Modbus exception (or the
device reports a fault), OFFLINE until the first good answer, STALE when the newest good
sample is older than the stale limit, else OK.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Generic, Iterable, Mapping, TypeVar

from cell.config.buses import Bus as BusConfig
from cell.config.devices.common import BUS_TURN_S
from cell.config.devices import ConveyorSpec, DeviceSpec, EncoderSpec, ModbusDeviceSpec, SafetySpec, VacuumSpec
from cell.core.image import (ConveyorIn, ConveyorOut, EncoderIn, GripperIn, GripperMode, GripperOut,
                             Health, SafetyIn, VacuumIn)
from cell.io.bus import Bus, Poll, QuietFn
from cell.io.modbus import BusSpec, ModbusLink, Reply, ReplyKind
from cell.io.profile import Profile, Register, load_profile, plan_reads, resolve_profiles
from cell.io.rmaxis import PUSHES, AxisCommand, AxisMap, finger_state


@dataclass(frozen=True, slots=True)
class _Block:
    """Latest state of one read block."""

    ok_ns: int = 0  # midpoint time of the last good answer (0 = never)
    regs: tuple[int, ...] = ()
    error: str = ""  # named Modbus exception while the last answer was one
    last_problem: str = ""  # last timeout/connection message, for STALE reasons


class ModbusDevice:
    kind = ""

    def __init__(self, spec: ModbusDeviceSpec, bus: Bus, profile: Profile | None = None):
        self.spec = spec
        self.name = spec.name
        self.bus = bus
        self.profile = profile or load_profile(spec.profile)
        if self.profile.kind != self.kind:
            raise ValueError(f"device {spec.name}: profile {self.profile.name} is for a "
                             f"{self.profile.kind}, not a {self.kind}")
        self.unit = spec.unit
        self.stale_ns = int(spec.stale_s * 1e9)
        self._blocks: list[_Block] = []
        self._plans = plan_reads(self.profile, self.read_roles())
        for i, plan in enumerate(self._plans):
            self._blocks.append(_Block())
            bus.add_poll(Poll(self.unit, plan.table, plan.address, plan.count,
                              int(spec.poll_s * 1e9), self._make_handler(i)))
        # outputs: desired and confirmed register values, by (unit, role)
        self._desired: tuple[tuple[int, str, int], ...] = ()
        self._written: dict[tuple[int, str], int] = {}
        self._queued = False
        self._retry_at_ns = 0  # after a failed write, wait before trying again
        self.write_error = ""  # last write that got no answer (informational)
        self.write_refused = ""  # last write answered by an exception: ERROR until a write succeeds
        bus.add_on_connect(self._on_connect)

    # -- subclass hooks ------------------------------------------------------------------
    def read_roles(self) -> list[str]:
        return [r for r, reg in self.profile.registers.items() if reg.readable]

    def on_block(self, index: int, reply: Reply) -> None:
        """Called in the bus thread after a block's state was updated."""

    # -- reads ---------------------------------------------------------------------------
    def _make_handler(self, i: int):  # type: ignore[no-untyped-def]
        def handle(reply: Reply) -> None:
            old = self._blocks[i]
            if reply.kind == ReplyKind.OK:
                self._blocks[i] = _Block(reply.t_ns, reply.regs, "", "")
            elif reply.kind == ReplyKind.EXCEPTION:
                plan = self._plans[i]
                self._blocks[i] = replace(old, error=f"{reply.error} reading unit {self.unit} "
                                                     f"@0x{plan.address:04X}")
            else:
                self._blocks[i] = replace(old, last_problem=reply.error)
            self.on_block(i, reply)
        return handle

    def _value(self, role: str) -> float | None:
        """Engineering value of a readable role from the latest block, None if never read."""
        for plan, blk in zip(self._plans, self._blocks):
            if role in plan.roles and blk.regs:
                reg = self.profile.reg(role)
                off = reg.address - plan.address
                return reg.decode(blk.regs[off:off + reg.count])
        return None

    def _raw(self, role: str) -> int | None:
        for plan, blk in zip(self._plans, self._blocks):
            if role in plan.roles and blk.regs:
                reg = self.profile.reg(role)
                off = reg.address - plan.address
                return reg.decode_raw(blk.regs[off:off + reg.count])
        return None

    def health(self, now_ns: int | None = None) -> tuple[Health, str, int]:
        """(health, error text, time of the oldest block's newest good sample)."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        blocks = self._blocks
        for b in blocks:
            if b.error:
                return Health.ERROR, b.error, min(x.ok_ns for x in blocks)
        t = min((b.ok_ns for b in blocks), default=0)
        if t == 0:
            why = next((b.last_problem for b in blocks if b.last_problem), "") or self.bus.last_error
            return Health.OFFLINE, why or "no answer yet", 0
        age = now - t
        if age > self.stale_ns:
            why = next((b.last_problem for b in blocks if b.last_problem), "") or self.bus.last_error
            return Health.STALE, f"no fresh sample for {age / 1e6:.0f} ms" + (f": {why}" if why else ""), t
        if self.write_refused:
            return Health.ERROR, self.write_refused, t
        if self.write_error:
            return Health.OK, self.write_error, t
        return Health.OK, "", t

    # -- writes --------------------------------------------------------------------------
    def _set_desired(self, desired: Iterable[tuple[int, str, int]]) -> None:
        desired = tuple(desired)
        if desired == self._desired and (self._queued or self._all_written(desired)
                                         or time.monotonic_ns() < self._retry_at_ns):
            return
        self._desired = desired
        if not self._all_written(desired) and not self._queued:
            self._queued = True
            self.bus.submit(self._flush)

    def _all_written(self, desired: tuple[tuple[int, str, int], ...]) -> bool:
        return all(self._written.get((u, r)) == v for u, r, v in desired)

    def _flush(self, link: ModbusLink) -> None:
        """Bus thread: write what changed; the command (last item) goes if anything did."""
        self._queued = False
        desired = self._desired
        changed = not self._all_written(desired)
        for i, (unit, role, raw) in enumerate(desired):
            last = i == len(desired) - 1
            if self._written.get((unit, role)) == raw and not (last and changed and self._has_command()):
                continue
            reg = self._reg_for(unit, role)
            reply = write_role(link, unit, reg, raw)
            if reply.ok:
                self._written[(unit, role)] = raw
                self.write_error = self.write_refused = ""
            else:
                self.write_error = f"write {role} failed: {reply.error}"
                self._written.pop((unit, role), None)
                self._retry_at_ns = time.monotonic_ns() + max(self.stale_ns // 2, 20_000_000)
                if reply.kind == ReplyKind.EXCEPTION:
                    # a refused write is not retried every scan; the error stays visible
                    self._written[(unit, role)] = raw
                    self.write_refused = f"write {role}=0x{raw & 0xFFFF:04X} refused: {reply.error} by unit {unit}"
                return

    def _has_command(self) -> bool:
        return False

    def _reg_for(self, unit: int, role: str):  # type: ignore[no-untyped-def]
        return self.profile.reg(role)

    def _on_connect(self) -> None:
        # the peer may have restarted: forget what it had, re-send setup and outputs
        self._written.clear()
        if self.profile.setup:
            self.bus.submit(self._write_setup)
        if self._desired:
            self._queued = True
            self.bus.submit(self._flush)

    def _write_setup(self, link: ModbusLink) -> None:
        for role, raw in self.profile.setup:
            reply = write_role(link, self.unit, self.profile.reg(role), raw)
            if not reply.ok:
                self.write_error = f"setup {role} failed: {reply.error}"
                if reply.kind == ReplyKind.EXCEPTION:
                    self.write_refused = f"setup {role} refused: {reply.error} by unit {self.unit}"
                return


def write_role(link: ModbusLink, unit: int, reg: Register, raw: int) -> Reply:
    """Write one role's raw value: a coil (function 5) or its register(s) (6 / 16)."""
    if reg.table == "coil":
        return link.write_coil(unit, reg.address, bool(raw))
    return link.write(unit, reg.address, reg.encode_raw(raw))


def run_command(link: ModbusLink, unit: int, m: AxisMap, index: int, cmd: AxisCommand | None = None) -> Reply:
    """Start command ``index`` as the vendor SDK does (``trig_command``; with ``cmd``,
    ``execute_command``: the entry is written first).  Bus thread only: it sleeps the io gap
    twice, between start false and true and after it.  The answer's ``t_ns`` is when the start
    edge was written; the first failed write is returned as it came."""
    steps: list[Callable[[], Reply]] = []
    if cmd is not None:
        steps.append(lambda: link.write(unit, m.entry_address(index), m.entry_words(cmd)))
    steps += [lambda: link.write(unit, m.select.address, m.select_words(index)),
              lambda: write_role(link, unit, m.start, 0)]
    for step in steps:
        reply = step()
        if not reply.ok:
            return reply
    time.sleep(m.io_gap_s)
    reply = write_role(link, unit, m.start, 1)
    if reply.ok:
        reply = replace(reply, t_ns=time.monotonic_ns())
        time.sleep(m.io_gap_s)
    return reply


T = TypeVar("T")


class CommandOutput(Generic[T]):
    """One output that goes to the device as a command sequence (a bus job), not a register.

    The scan sets the latest wanted value; one job at a time sends it (the newest value when
    the job runs), failed sends are retried after a pause, a refused one is not retried (the
    device is in ERROR until a send succeeds), and a reconnect sends the value again.
    """

    def __init__(self, dev: "ModbusDevice", what: str, send: Callable[[ModbusLink, T], Reply]):
        self.dev, self.what, self.send = dev, what, send
        self.wanted: T | None = None
        self.sent: T | None = None  # the last value the device accepted
        self.started_ns = 0  # when it was started (the answer's time)
        self._queued = False

    def want(self, value: T) -> None:
        """Scan thread: cheap when nothing changed."""
        if value == self.wanted and (self._queued or value == self.sent
                                     or time.monotonic_ns() < self.dev._retry_at_ns):
            return
        self.wanted = value
        self._queue()

    def reassert(self) -> None:
        self.sent = None
        if self.wanted is not None:
            self._queue()

    @property
    def pending(self) -> bool:
        return self.wanted is not None and self.wanted != self.sent

    def _queue(self) -> None:
        if not self._queued:
            self._queued = True
            self.dev.bus.submit(self._run)

    def _run(self, link: ModbusLink) -> None:
        self._queued = False
        value = self.wanted
        if value is None or value == self.sent:
            return
        dev = self.dev
        reply = self.send(link, value)
        if reply.ok:
            self.started_ns = reply.t_ns  # before `sent`: a reader that sees the new value sees its time
            self.sent = value
            dev.write_error = dev.write_refused = ""
            return
        dev.write_error = f"{self.what} failed: {reply.error}"
        dev._retry_at_ns = time.monotonic_ns() + max(dev.stale_ns // 2, 20_000_000)
        if reply.kind == ReplyKind.EXCEPTION:
            self.sent = value  # not retried every scan; the error stays visible
            dev.write_refused = f"{self.what} refused: {reply.error} by unit {dev.unit}"


# -- encoder ---------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class _EncState:
    count: float = 0.0
    t_ns: int = 0
    raw: int = -1  # last accepted raw count (-1 = none yet)
    rejected: int = 0
    cand_raw: int = -1  # rejected sample that later samples may confirm as a new offset
    cand_t: int = 0
    cand_n: int = 0
    note: str = ""


class Encoder(ModbusDevice):
    """Multi-turn wrap unwrapped into a continuous count; impossible jumps are refused."""

    kind = "encoder"
    JUMP_SLACK_COUNTS = 16.0  # quantisation and timestamp jitter allowance
    REBASE_AFTER = 3  # consecutive samples agreeing on a new count -> accept as offset

    def __init__(self, spec: EncoderSpec, bus: Bus, profile: Profile | None = None):
        super().__init__(spec, bus, profile)
        p = self.profile
        self.wrap = int(p.param("counts_per_wrap"))
        self.counts_per_mm = p.param("counts_per_turn") / p.param("perimeter_mm")
        self.max_counts_per_ns = spec.max_speed_mm_s * self.counts_per_mm / 1e9
        self._enc = _EncState()

    def read_roles(self) -> list[str]:
        return ["count"]

    def _plausible(self, delta: float, dt_ns: int) -> bool:
        return abs(delta) <= self.max_counts_per_ns * max(dt_ns, 0) * 1.25 + self.JUMP_SLACK_COUNTS

    def _delta(self, raw: int, ref: int) -> int:
        d = (raw - ref) % self.wrap
        return d - self.wrap if d >= self.wrap // 2 else d

    def on_block(self, index: int, reply: Reply) -> None:
        if not reply.ok:
            return
        raw = self.profile.reg("count").decode_raw(reply.regs) % self.wrap
        s = self._enc
        t = reply.t_ns
        if s.raw < 0:
            self._enc = replace(s, count=float(raw), t_ns=t, raw=raw)
            return
        d = self._delta(raw, s.raw)
        if self._plausible(d, t - s.t_ns):
            self._enc = _EncState(s.count + d, t, raw, s.rejected)
            return
        # implausible: a glitch, or the count was re-based (zeroed, replaced encoder)
        if s.cand_raw >= 0 and self._plausible(self._delta(raw, s.cand_raw), t - s.cand_t):
            n = s.cand_n + 1
            if n >= self.REBASE_AFTER:
                # keep the continuous count continuous: the new raw value is an offset
                self._enc = _EncState(s.count, t, raw, s.rejected + 1,
                                      note=f"count re-based after {n} consistent jumped samples")
                return
            self._enc = replace(s, rejected=s.rejected + 1, cand_raw=raw, cand_t=t, cand_n=n,
                                note=f"jump of {d} counts rejected")
        else:
            self._enc = replace(s, rejected=s.rejected + 1, cand_raw=raw, cand_t=t, cand_n=1,
                                note=f"jump of {d} counts rejected")

    def snapshot(self, now_ns: int | None = None) -> EncoderIn:
        health, err, _t = self.health(now_ns)
        s = self._enc
        now = time.monotonic_ns() if now_ns is None else now_ns
        if health == Health.OK and s.t_ns and now - s.t_ns > self.stale_ns:
            health, err = Health.STALE, f"no accepted sample for {(now - s.t_ns) / 1e6:.0f} ms: {s.note}"
        elif health == Health.OK and s.note:
            err = s.note
        return EncoderIn(count=s.count, t_ns=s.t_ns, health=health, rejected_jumps=s.rejected, error=err)

    def zero(self) -> None:
        """Zero the device count (the continuous count stays continuous: re-based)."""
        if self.profile.has("zero"):
            reg = self.profile.reg("zero")
            value = reg.value_of("zero") if reg.values else 1
            self.bus.submit(lambda link: write_role(link, self.unit, reg, value))


# -- conveyor --------------------------------------------------------------------------

class Conveyor(ModbusDevice):
    kind = "conveyor"

    def __init__(self, spec: ConveyorSpec, bus: Bus, profile: Profile | None = None):
        super().__init__(spec, bus, profile)
        self.rated_hz = self.profile.param("rated_hz")
        self._cmd = self.profile.reg("command")

    def read_roles(self) -> list[str]:
        return [r for r in ("fault", "output_freq", "status") if self.profile.has(r)]

    def _has_command(self) -> bool:
        return True

    def apply(self, out: ConveyorOut) -> None:
        sp = self.profile.reg("setpoint")
        if not out.run:
            self._set_desired(((self.unit, "command", self._cmd.value_of("stop")),))
            return
        pct = min(max(out.speed_pct, sp.minval if sp.minval is not None else 0.0),
                  sp.maxval if sp.maxval is not None else 100.0)
        cmd = self._cmd.value_of("run_forward" if out.forward else "run_reverse")
        self._set_desired(((self.unit, "setpoint", sp.raw_of(pct)), (self.unit, "command", cmd)))

    def snapshot(self, now_ns: int | None = None) -> ConveyorIn:
        health, err, t = self.health(now_ns)
        fault = self._raw("fault") or 0
        freq = self._value("output_freq")
        status = self._raw("status")
        if status is not None:
            name = self.profile.reg("status").name_of(status)
            running = name in ("running_forward", "running_reverse")
            forward = name != "running_reverse"
        else:  # no status word: believe the last confirmed command and the output frequency
            cmd = self._written.get((self.unit, "command"))
            running = cmd is not None and cmd != self._cmd.value_of("stop") and (freq is None or freq > 0)
            forward = cmd != self._cmd.value_of("run_reverse")
        if fault and health in (Health.OK,):
            name = self.profile.reg("fault").name_of(fault) if self.profile.has("fault") else ""
            health, err = Health.ERROR, f"drive fault {fault}" + (f" ({name})" if name else "")
        pct = 0.0 if freq is None else 100.0 * freq / self.rated_hz
        return ConveyorIn(running=running, forward=forward, freq_pct=pct, fault_code=fault,
                          t_ns=t, health=health, error=err)


# -- gripper ---------------------------------------------------------------------------

class Gripper(ModbusDevice):
    """A command-table gripper (RM-Axis): the scan's gap / force / mode become one command.

    Open is a move absolute to the axis position of the wanted gap, close a push toward fully
    closed with the force in % of the rated one; the sequence (entry, index, start pulse) runs
    as a bus job.  The cell sees the finger gap, converted with the profile's gap map.  Until
    the device has been started on the latest command and read back after it, the fingers
    count as moving: a descent must not go by a position that is about to change.
    """

    kind = "gripper"

    def __init__(self, spec: DeviceSpec, bus: Bus, profile: Profile | None = None):
        super().__init__(spec, bus, profile)
        self.axis = AxisMap.of(self.profile)
        self._pushing = False  # the device's current command is a push
        self.command = CommandOutput[GripperOut](self, "gripper command", self._send)
        self._position_block = next(i for i, b in enumerate(self._plans) if "position" in b.roles)
        # (oldest of the samples, axis, moving, reached): taken when a position arrives, with
        # the coils read before it, so "holding" never comes with a position still on its way
        self._fingers: tuple[int, float, bool, bool] | None = None

    def read_roles(self) -> list[str]:
        # coils sort before the input registers: each position is read after the flags it goes with
        return [r for r in ("moving", "reached", "position", "fault") if self.profile.has(r)]

    def on_block(self, index: int, reply: Reply) -> None:
        axis = self._value("position")
        if index == self._position_block and reply.ok and axis is not None:
            self._fingers = (min(b.ok_ns for b in self._blocks), axis, bool(self._raw("moving")),
                             bool(self._raw("reached")))

    def apply(self, out: GripperOut) -> None:
        if out.mode != GripperMode.IDLE:  # idle: leave the gripper where it is
            self.command.want(self.axis.normalised(out))

    def _send(self, link: ModbusLink, out: GripperOut) -> Reply:
        cmd = self.axis.command_for(out, self._value("position"))
        assert cmd is not None
        reply = run_command(link, self.unit, self.axis, self.axis.execute_index, cmd)
        if reply.ok:
            self._pushing = cmd.type in PUSHES
        return reply

    def _on_connect(self) -> None:
        super()._on_connect()
        self.command.reassert()  # the device may have restarted without its command

    def snapshot(self, now_ns: int | None = None) -> GripperIn:
        health, err, t = self.health(now_ns)
        fault = self._raw("fault") or 0
        if fault and health == Health.OK:
            name = self.profile.reg("fault").name_of(fault)
            health, err = Health.ERROR, f"gripper error code {fault}" + (f" ({name})" if name else "")
        if self._fingers is None:
            return GripperIn(t_ns=t, health=health, error=err)
        sampled, axis, moving_on, reached = self._fingers
        gap, moving, holding = finger_state(self.axis, axis, moving_on, reached, self._pushing)
        c = self.command
        pending = c.pending or (c.wanted is not None and sampled <= c.started_ns)
        return GripperIn(position_mm=gap, moving=moving or pending, holding=holding and not pending,
                         t_ns=t, health=health, error=err)


# -- vacuum ----------------------------------------------------------------------------

class Vacuum(ModbusDevice):
    """Pressure from this unit; the valve possibly on another unit (the gripper's).

    The valve is a register (``valve`` role, read back) or, on a command-table gripper, its
    stored valve commands (started like any command; no read-back, so the valve counts as
    what the device last accepted).  The valve's unit must be on this device's bus: its
    commands share the gripper's start coil, and one bus thread keeps them from interleaving.
    """

    kind = "vacuum"

    def __init__(self, spec: VacuumSpec, bus: Bus, profile: Profile | None = None):
        self.valve_unit = spec.valve_unit or spec.unit
        if spec.valve_unit:
            self.valve_profile = load_profile(spec.valve_profile or "rmaxis-ref")
        else:
            self.valve_profile = None
        super().__init__(spec, bus, profile)
        vp = self.valve_profile or self.profile
        self._valve_cmds: AxisMap | None = None
        self._valve_out: CommandOutput[bool] | None = None
        self._valve_state = _Block()
        if vp.kind == "gripper":
            self._valve_cmds = AxisMap.of(vp)
            if not self._valve_cmds.has_valve:
                raise ValueError(f"device {spec.name}: gripper profile {vp.name} has no valve commands "
                                 f"(valve_on_command / valve_off_command)")
            self._valve_out = CommandOutput[bool](self, "valve", self._send_valve)
            return
        if not vp.has("valve"):
            raise ValueError(f"device {spec.name}: no valve register in profile {vp.name}")
        self._valve = vp.reg("valve")
        if self.valve_profile is not None:  # read the valve back from its own unit
            bus.add_poll(Poll(self.valve_unit, self._valve.table, self._valve.address, 1,
                              int(spec.poll_s * 1e9), self._on_valve))

    def read_roles(self) -> list[str]:
        return [r for r in ("pressure", "valve") if self.profile.has(r)]

    def _send_valve(self, link: ModbusLink, on: bool) -> Reply:
        m = self._valve_cmds
        assert m is not None
        return run_command(link, self.valve_unit, m, m.valve_index(on))

    def _on_connect(self) -> None:
        super()._on_connect()
        if self._valve_out is not None:
            self._valve_out.reassert()

    def _on_valve(self, reply: Reply) -> None:
        if reply.ok:
            self._valve_state = _Block(reply.t_ns, reply.regs)
        elif reply.kind == ReplyKind.EXCEPTION:
            self._valve_state = replace(self._valve_state, error=f"{reply.error} reading valve "
                                                                 f"unit {self.valve_unit}")

    def _reg_for(self, unit: int, role: str):  # type: ignore[no-untyped-def]
        return self._valve if role == "valve" else self.profile.reg(role)

    def apply(self, valve_on: bool) -> None:
        if self._valve_out is not None:
            self._valve_out.want(valve_on)
            return
        self._set_desired(((self.valve_unit, "valve", self._valve.value_of("on" if valve_on else "off")),))

    def snapshot(self, now_ns: int | None = None) -> VacuumIn:
        health, err, t = self.health(now_ns)
        if self._valve_out is not None:
            valve_on = self._valve_out.sent is True
        else:
            if self.valve_profile is not None:
                vs = self._valve_state
                raw = vs.regs[0] if vs.regs else None
                now = time.monotonic_ns() if now_ns is None else now_ns
                if vs.error and health == Health.OK:
                    health, err = Health.ERROR, vs.error
                elif health == Health.OK and now - vs.ok_ns > self.stale_ns:
                    health, err = Health.STALE, f"no fresh valve readback from unit {self.valve_unit}"
            else:
                raw = self._raw("valve")
            valve_on = raw is not None and self._valve.name_of(raw) == "on"
        return VacuumIn(valve_on=valve_on, pressure_kpa=self._value("pressure") or 0.0,
                        t_ns=t, health=health, error=err)


# -- safety ----------------------------------------------------------------------------

class Safety(ModbusDevice):
    """E-stop and guard contacts on a digital input word (the profile's bits): a bit reads 1
    while its circuit is closed.  Until the first good read the cell assumes the unsafe state
    (pressed, open), so a start before the device answers is refused; the device's own loss is
    its health (the controller faults on it)."""

    kind = "safety"

    def __init__(self, spec: SafetySpec, bus: Bus, profile: Profile | None = None):
        super().__init__(spec, bus, profile)
        self._estop_bit = int(self.profile.param("estop_bit"))
        self._guard_bit = int(self.profile.param("guard_bit"))

    def read_roles(self) -> list[str]:
        return ["inputs"]

    def snapshot(self, now_ns: int | None = None) -> SafetyIn:
        health, err, t = self.health(now_ns)
        word = self._raw("inputs")
        if word is None:
            return SafetyIn(estop=True, guard_closed=False, t_ns=t, health=health, error=err)
        return SafetyIn(estop=not word >> self._estop_bit & 1, guard_closed=bool(word >> self._guard_bit & 1),
                        t_ns=t, health=health, error=err)


# -- factory ---------------------------------------------------------------------------

DEVICE_CLASSES: Mapping[str, type[ModbusDevice]] = {
    "encoder": Encoder, "conveyor": Conveyor, "gripper": Gripper, "vacuum": Vacuum, "safety": Safety}


@dataclass
class ModbusIO:
    """All Modbus buses and devices of a cell: ``ModbusIO.from_config(cfg.devices.values(), cfg.buses).start()``."""

    buses: list[Bus] = field(default_factory=list)
    devices: dict[str, ModbusDevice] = field(default_factory=dict)  # by device name

    @classmethod
    def build(cls, specs: Iterable[ModbusDeviceSpec], buses: Mapping[str, BusSpec],
              profiles: Mapping[str, Profile] | None = None) -> "ModbusIO":
        return cls(*build_modbus_devices(specs, buses, profiles))

    @classmethod
    def from_config(cls, devices: Iterable[DeviceSpec], buses: Mapping[str, BusConfig], *,
                    tcp_override: tuple[str, int] | None = None) -> "ModbusIO":
        """The configuration's Modbus devices that have a driver, on its buses (or all on one TCP
        peer, e.g. ``cell sim``).  Their profiles are resolved first: a missing, invalid or
        wrong-kind profile is a :class:`~cell.config.dsl.ConfigError` at the device's ``profile``."""
        specs = driven(devices)
        return cls.build(specs, bus_specs(buses, tcp_override), resolve_profiles(specs))

    def of_kind(self, kind: str) -> ModbusDevice:
        """The device of ``kind`` (the configuration has one of each)."""
        return next(d for d in self.devices.values() if d.kind == kind)

    def start(self) -> "ModbusIO":
        for b in self.buses:
            b.start()
        return self

    def set_quiet(self, quiet: "QuietFn | None") -> None:
        """Keep every bus loop's transactions out of the scan's window (see :mod:`cell.io.bus`)."""
        for b in self.buses:
            b.quiet = quiet

    def threads(self) -> tuple[threading.Thread, ...]:
        """The running bus loops."""
        return tuple(b.thread for b in self.buses if b.thread is not None)

    def busy(self) -> bool:
        """Outputs still on their way to the devices."""
        return any(b.busy and b.connected for b in self.buses)

    def stop(self) -> None:
        for b in self.buses:
            b.stop()


def driven(devices: Iterable[DeviceSpec]) -> list[ModbusDeviceSpec]:
    """The configured devices that have a Modbus driver here (in configuration order)."""
    return [d for d in devices if isinstance(d, ModbusDeviceSpec) and d.kind in DEVICE_CLASSES]


def bus_specs(buses: Mapping[str, BusConfig], tcp_override: tuple[str, int] | None = None) -> dict[str, BusSpec]:
    """The link settings of each configured bus, by name; ``tcp_override`` sends every bus to one
    Modbus TCP peer (the simulator) with a short timeout, at the pace of the reference RS485
    line (a turn every 4 ms: polling the simulator faster only costs the cell CPU time and
    interpreter-lock hand-offs that the real line would not)."""
    out = {}
    for name, b in buses.items():
        if tcp_override is not None:
            out[name] = BusSpec(driver="modbus_tcp", host=tcp_override[0], port=tcp_override[1],
                                timeout_s=min(b.timeout_ms, 200.0) / 1e3, retries=b.retries,
                                min_turn_s=BUS_TURN_S)
        elif b.driver == "modbus_tcp":
            out[name] = BusSpec(driver="modbus_tcp", host=b.host, port=b.port, timeout_s=b.timeout_ms / 1e3,
                                retries=b.retries)
        else:
            out[name] = BusSpec(driver="modbus_rtu", serial_port=b.serial, baud=b.baud,
                                timeout_s=b.timeout_ms / 1e3, retries=b.retries)
    return out


def bus_key(b: BusSpec) -> tuple[str, str, int]:
    """Devices with the same connection (TCP host:port, or serial port) share one bus."""
    return (b.driver, b.host, b.port) if b.driver == "modbus_tcp" else (b.driver, b.serial_port, 0)


def build_modbus_devices(specs: Iterable[ModbusDeviceSpec], buses: Mapping[str, BusSpec],
                         profiles: Mapping[str, Profile] | None = None) -> tuple[list[Bus], dict[str, ModbusDevice]]:
    """Build devices on their buses (``buses``: link settings by the name a spec's ``bus`` gives);
    those on the same connection share one bus (one thread, one link).

    ``profiles`` (by device name) are already loaded profiles; the others are loaded by name.
    The bus takes its timing from the first device's BusSpec; devices on one serial port must
    agree on its line settings.  Poll order on a bus is the spec order with encoders first,
    so the encoder is read at the start of every turn.  Buses are returned not started.
    """
    ordered = sorted(specs, key=lambda s: 0 if s.kind == "encoder" else 1)
    links: dict[tuple[str, str, int], Bus] = {}
    devices: dict[str, ModbusDevice] = {}
    for s in ordered:
        if s.kind not in DEVICE_CLASSES:
            raise ValueError(f"device {s.name}: no driver for kind {s.kind!r}")
        if s.name in devices:
            raise ValueError(f"device name {s.name!r} used twice")
        if s.bus not in buses:
            raise ValueError(f"device {s.name}: no bus {s.bus!r} (buses: {', '.join(buses) or 'none'})")
        spec = buses[s.bus]
        key = bus_key(spec)
        bus = links.get(key)
        if bus is None:
            bus = links[key] = Bus(spec)
        elif spec.driver == "modbus_rtu" and (spec.baud, spec.parity, spec.stopbits, spec.bytesize) != \
                (bus.spec.baud, bus.spec.parity, bus.spec.stopbits, bus.spec.bytesize):
            raise ValueError(f"device {s.name}: {spec.serial_port} is already used with other line settings")
        devices[s.name] = DEVICE_CLASSES[s.kind](s, bus, (profiles or {}).get(s.name))
    return list(links.values()), devices


__all__ = ["CommandOutput", "Conveyor", "Encoder", "Gripper", "ModbusDevice", "ModbusIO", "Safety", "Vacuum",
           "build_modbus_devices", "bus_specs", "driven", "run_command", "write_role"]
