"""The simulated plant behind the Modbus peers: belt, drive, encoder, gripper, vacuum.

Steppable on a virtual clock: ``plant.advance(t_ns)`` integrates from the last time to
``t_ns`` (integer monotonic-style nanoseconds).  In live runs the Modbus server advances it to
``time.monotonic_ns()`` before each request; a lockstep world simulator advances it itself.

The world simulator drives it through :class:`Plant`'s methods: it reads the true belt
position, tells the gripper what is between its fingers, tells the suction cup whether it
seals, and injects faults (drive fault codes, encoder jumps).  Thread safe (one lock): the
server thread and the world thread may both call in.

The plant's gripper is the finger gap (what the grasp physics sees); :class:`RMAxisPeer` is the
RM-Axis gripper's register map over it (axis units, command table, start edge, coils) for the
Modbus server, and :class:`LockstepTool` runs the cell drivers' command sequences through that
peer on the virtual clock for the lockstep mode.
"""
from __future__ import annotations

import math
import threading
from dataclasses import asdict, dataclass

from cell.core.image import (ConveyorIn, ConveyorOut, EncoderIn, GripperIn, GripperMode, GripperOut,
                             Health, VacuumIn)
from cell.io.profile import Profile, load_profile  # pure config schema, no drivers
from cell.io.rmaxis import (DELAY, ENTRY_WORDS, GO_HOME, MOVE_ABSOLUTE, MOVE_RELATIVE, NONE, PUSHES, AxisCommand,
                            AxisMap, finger_state)


@dataclass(frozen=True)
class PlantParams:
    # belt / drive.  The reference belt runs 10-30 m/min; its sorting runs used 104 mm/s,
    # which with these defaults is a setpoint of 20.8 %.
    max_belt_speed_mm_s: float = 500.0  # at 100 % setpoint (30 m/min)
    belt_accel_mm_s2: float = 1000.0  # the drive's ramp
    rated_hz: float = 50.0
    # encoder: the TRUE counts per mm; the world may make it differ from the nominal 5.12
    counts_per_mm: float = 1024 / 200.0
    counts_per_wrap: int = 51200
    # gripper: the fingers' own limits; its register map (and the gap <-> axis map) is the profile's
    gripper_max_mm: float = 130.0
    gripper_speed_mm_s: float = 150.0
    gripper_profile: str = "rmaxis-ref"
    # vacuum
    vacuum_tau_s: float = 0.04
    vacuum_sealed_kpa: float = -75.0  # valve on, cup sealed on an object
    vacuum_open_kpa: float = -8.0  # valve on, cup in free air


# The cell's safety contacts on the gripper's direct inputs (holding 160; profile safety-ref):
# e-stop NC channel on input 0, guard switch on input 1, 1 = circuit closed.
DIRECT_INPUTS, ESTOP_INPUT_BIT, GUARD_INPUT_BIT = 160, 0, 1


@dataclass
class PlantState:
    """Everything the plant knows (the truth).  Copy it with :meth:`Plant.state`."""

    t_ns: int = 0
    belt_mm: float = 0.0  # true belt travel since start
    belt_speed_mm_s: float = 0.0
    drive_cmd: str = "stop"  # stop | run_forward | run_reverse
    setpoint_pct: float = 0.0
    drive_fault: int = 0
    encoder_offset: int = 0  # from zeroing
    encoder_jump: int = 0  # spurious offset applied to the next encoder_jump_reads reads
    encoder_jump_reads: int = 0
    encoder_setup: tuple[tuple[str, float], ...] = ()
    gripper_mm: float = 130.0
    gripper_target_mm: float = 130.0
    gripper_mode: str = "stop"  # stop | move | push
    gripper_force_n: float = 0.0
    gripper_push_limit_mm: float = 0.0
    gripper_moving: bool = False
    gripper_holding: bool = False
    gripper_fault: int = 0
    object_width_mm: float | None = None  # what is between the fingers (world sets it)
    valve_on: bool = False
    vacuum_kpa: float = 0.0
    cup_sealed: bool = False  # world sets it
    vacuum_override_kpa: float | None = None
    estop_pressed: bool = False  # the cell's safety contacts (the gripper's direct inputs)
    guard_open: bool = False


@dataclass(frozen=True, slots=True)
class Fingers:
    mm: float
    moving: bool
    holding: bool
    mode: str
    target_mm: float
    push_limit_mm: float
    force_n: float
    fault: int


class Plant:
    def __init__(self, params: PlantParams | None = None, t0_ns: int = 0):
        self.params = params or PlantParams()
        self._s = PlantState(t_ns=t0_ns, gripper_mm=self.params.gripper_max_mm,
                             gripper_target_mm=self.params.gripper_max_mm)
        self._lock = threading.Lock()
        self._tool: LockstepTool | None = None  # the drivers' command sequences (lockstep only)

    # -- clock -------------------------------------------------------------------------
    def advance(self, t_ns: int) -> None:
        """Integrate to ``t_ns``; earlier times are ignored (the clock never runs back).

        Lockstep start edges due on the way take effect at their own instant."""
        tool = self._tool
        while tool is not None and (due := tool.due(t_ns)) is not None:
            self._integrate(due)
            tool.fire(due)
        self._integrate(t_ns)

    def _integrate(self, t_ns: int) -> None:
        with self._lock:
            s, p = self._s, self.params
            dt = (t_ns - s.t_ns) / 1e9
            if dt <= 0:
                return
            s.t_ns = t_ns
            self._advance_belt(dt)
            self._advance_gripper(dt)
            target = 0.0
            if s.valve_on:
                target = p.vacuum_sealed_kpa if s.cup_sealed else p.vacuum_open_kpa
            s.vacuum_kpa += (target - s.vacuum_kpa) * (1.0 - math.exp(-dt / p.vacuum_tau_s))

    def _advance_belt(self, dt: float) -> None:
        s, p = self._s, self.params
        target = 0.0
        if s.drive_fault == 0 and s.drive_cmd != "stop":
            target = p.max_belt_speed_mm_s * s.setpoint_pct / 100.0
            if s.drive_cmd == "run_reverse":
                target = -target
        v, a = s.belt_speed_mm_s, p.belt_accel_mm_s2
        sign = 1.0 if target > v else -1.0
        t_ramp = abs(target - v) / a if a > 0 else 0.0
        if t_ramp >= dt:
            s.belt_mm += v * dt + 0.5 * sign * a * dt * dt
            s.belt_speed_mm_s = v + sign * a * dt
        else:
            s.belt_mm += v * t_ramp + 0.5 * sign * a * t_ramp * t_ramp + target * (dt - t_ramp)
            s.belt_speed_mm_s = target

    def _advance_gripper(self, dt: float) -> None:
        s, p = self._s, self.params
        if s.gripper_fault or s.gripper_mode == "stop":
            s.gripper_moving = False
            return
        if s.gripper_mode == "move":
            goal = min(max(s.gripper_target_mm, 0.0), p.gripper_max_mm)
            s.gripper_holding = False
        else:  # push: close until the object or the push limit stops the fingers
            obj = s.object_width_mm
            goal = max(obj, s.gripper_push_limit_mm) if obj is not None else s.gripper_push_limit_mm
        step = p.gripper_speed_mm_s * dt
        d = goal - s.gripper_mm
        if abs(d) <= step:
            s.gripper_mm = goal
            s.gripper_moving = False
            if s.gripper_mode == "push":
                obj = s.object_width_mm
                s.gripper_holding = obj is not None and obj >= s.gripper_push_limit_mm and s.gripper_force_n > 0
        else:
            s.gripper_mm += math.copysign(step, d)
            s.gripper_moving = True

    # -- truth for the world simulator ------------------------------------------------------
    def state(self) -> PlantState:
        with self._lock:
            return PlantState(**asdict(self._s))

    def fingers(self) -> "Fingers":
        """The gripper's state, cheaply (no copy of the whole plant)."""
        with self._lock:
            s = self._s
            return Fingers(s.gripper_mm, s.gripper_moving, s.gripper_holding, s.gripper_mode,
                           s.gripper_target_mm, s.gripper_push_limit_mm, s.gripper_force_n, s.gripper_fault)

    @property
    def belt_mm(self) -> float:
        with self._lock:
            return self._s.belt_mm

    @property
    def belt_speed_mm_s(self) -> float:
        with self._lock:
            return self._s.belt_speed_mm_s

    def set_object_between_fingers(self, width_mm: float | None) -> None:
        """What the fingers would close on (None = nothing).  A pushing gripper re-closes."""
        with self._lock:
            self._s.object_width_mm = width_mm
            if width_mm is None:
                self._s.gripper_holding = False

    def set_cup_sealed(self, sealed: bool) -> None:
        with self._lock:
            self._s.cup_sealed = sealed

    def set_vacuum_override(self, kpa: float | None) -> None:
        """Force the sensor reading (None = back to the model)."""
        with self._lock:
            self._s.vacuum_override_kpa = kpa

    def set_drive_fault(self, code: int) -> None:
        with self._lock:
            self._s.drive_fault = code

    def set_gripper_fault(self, code: int) -> None:
        with self._lock:
            self._s.gripper_fault = code

    def set_safety(self, *, estop_pressed: bool | None = None, guard_open: bool | None = None) -> None:
        """Press or release the e-stop, open or shut the guard (None: leave as it is)."""
        with self._lock:
            if estop_pressed is not None:
                self._s.estop_pressed = estop_pressed
            if guard_open is not None:
                self._s.guard_open = guard_open

    def safety_inputs(self) -> int:
        """The direct input word as wired (safety-ref): bit 0 the e-stop's NC channel, bit 1
        the guard switch, each 1 while its circuit is closed."""
        with self._lock:
            s = self._s
            return (0 if s.estop_pressed else 1 << ESTOP_INPUT_BIT) | (0 if s.guard_open else 1 << GUARD_INPUT_BIT)

    def inject_encoder_jump(self, counts: int, reads: int | None = 1) -> None:
        """The next ``reads`` encoder reads are off by ``counts`` (None = from now on)."""
        with self._lock:
            if reads is None:
                self._s.encoder_offset += counts
            else:
                self._s.encoder_jump, self._s.encoder_jump_reads = counts, reads

    # -- register-level access for the Modbus server (roles of the profiles) ------------------
    def encoder_count(self, consume: bool = True) -> int:
        with self._lock:
            s, p = self._s, self.params
            count = math.floor(s.belt_mm * p.counts_per_mm) + s.encoder_offset
            if s.encoder_jump_reads > 0:
                count += s.encoder_jump
                if consume:
                    s.encoder_jump_reads -= 1
            return count % p.counts_per_wrap

    def read(self, kind: str, role: str) -> float | int | str:
        """Engineering value (or a named value) of one register role."""
        if kind == "encoder" and role == "count":
            return self.encoder_count()
        with self._lock:
            s, p = self._s, self.params
            if kind == "encoder":
                return dict(s.encoder_setup).get(role, 0)
            if kind == "conveyor":
                if role == "fault":
                    return s.drive_fault
                if role == "output_freq":
                    return abs(s.belt_speed_mm_s) / p.max_belt_speed_mm_s * p.rated_hz
                if role == "setpoint":
                    return s.setpoint_pct
                if role == "status":
                    if s.drive_fault or s.drive_cmd == "stop":
                        return "stopped"
                    return s.drive_cmd.replace("run_", "running_")
                if role == "command":
                    return s.drive_cmd
            if kind == "gripper":
                values: dict[str, float | int | str] = {
                    "position": s.gripper_mm, "moving": int(s.gripper_moving),
                    "holding": int(s.gripper_holding), "fault": s.gripper_fault,
                    "target": s.gripper_target_mm, "force": s.gripper_force_n,
                    "push_limit": s.gripper_push_limit_mm, "valve": "on" if s.valve_on else "off",
                    "command": s.gripper_mode}
                return values.get(role, 0)
            if kind == "vacuum":
                if role == "pressure":
                    return s.vacuum_kpa if s.vacuum_override_kpa is None else s.vacuum_override_kpa
                if role == "valve":
                    return "on" if s.valve_on else "off"
        return 0

    def write(self, kind: str, role: str, value: float | int | str) -> bool:
        """Apply a register write; False = the device refuses the value (ILLEGAL_VALUE)."""
        with self._lock:
            s = self._s
            if kind == "encoder":
                if role == "zero":
                    s.encoder_offset = -math.floor(s.belt_mm * self.params.counts_per_mm)
                else:
                    v = value if isinstance(value, (int, float)) else {"query": 0, "ccw_up": 1}.get(value, 0)
                    s.encoder_setup = tuple({**dict(s.encoder_setup), role: float(v)}.items())
                return True
            if kind == "conveyor":
                if role == "command":
                    if value not in ("stop", "run_forward", "run_reverse"):
                        return False
                    s.drive_cmd = str(value)
                    return True
                if role == "setpoint":
                    if not 0.0 <= float(value) <= 100.0:
                        return False
                    s.setpoint_pct = float(value)
                    return True
            if kind in ("gripper", "vacuum") and role == "valve":
                if value not in ("on", "off"):
                    return False
                s.valve_on = value == "on"
                return True
            if kind == "gripper":
                if role == "command":
                    if value not in ("stop", "move", "push"):
                        return False
                    s.gripper_mode = str(value)
                    s.gripper_moving = value != "stop"
                    if value == "push":
                        s.gripper_holding = False
                    return True
                if role in ("target", "push_limit"):
                    v = float(value)
                    if not 0.0 <= v <= self.params.gripper_max_mm:
                        return False
                    if role == "target":
                        s.gripper_target_mm = v
                    else:
                        s.gripper_push_limit_mm = v
                    return True
                if role == "force":
                    s.gripper_force_n = float(value)
                    return True
        return False


    # -- lockstep shortcut (no bus) ----------------------------------------------------------
    def sense(self, t_ns: int) -> tuple[EncoderIn, ConveyorIn, GripperIn, VacuumIn]:
        """Advance to ``t_ns`` and return what the drivers would report, without Modbus.

        For the deterministic lockstep mode: the encoder count is the device's quantised count
        already unwrapped (the drivers' unwrap is exercised by the live mode and the tests).
        """
        self.advance(t_ns)
        tool = self.tool()
        grip = tool.sense(t_ns)
        with self._lock:
            s, p = self._s, self.params
            count = math.floor(s.belt_mm * p.counts_per_mm) + s.encoder_offset
            if s.encoder_jump_reads > 0:
                count += s.encoder_jump
                s.encoder_jump_reads -= 1
            running = s.drive_fault == 0 and s.drive_cmd != "stop"
            conv_h = Health.ERROR if s.drive_fault else Health.OK
            vac = s.vacuum_kpa if s.vacuum_override_kpa is None else s.vacuum_override_kpa
            valve_on = tool.valve_on if tool.map.has_valve else s.valve_on
            return (
                EncoderIn(count=float(count), t_ns=t_ns, health=Health.OK),
                ConveyorIn(running=running, forward=s.drive_cmd != "run_reverse",
                           freq_pct=round(abs(s.belt_speed_mm_s) / p.max_belt_speed_mm_s * 100.0, 2),
                           fault_code=s.drive_fault, t_ns=t_ns, health=conv_h,
                           error=f"drive fault {s.drive_fault}" if s.drive_fault else ""),
                grip,
                VacuumIn(valve_on=valve_on, pressure_kpa=round(vac, 1), t_ns=t_ns, health=Health.OK),
            )

    def tool(self) -> "LockstepTool":
        """The lockstep stand-in for the gripper and valve drivers (made on first use)."""
        if self._tool is None:
            self._tool = LockstepTool(RMAxisPeer(self, load_profile(self.params.gripper_profile)))
        return self._tool

    def actuate(self, conveyor: ConveyorOut | None, gripper: GripperOut, valve_on: bool) -> None:
        """Apply the scan's outputs (lockstep) as the drivers would: the drive's registers at
        once, the gripper and valve as the RM-Axis command sequences on the virtual clock.
        ``conveyor`` None: a plant that only holds one more robot's tool devices."""
        if conveyor is None:
            pass
        elif conveyor.run:
            self.write("conveyor", "setpoint", min(max(conveyor.speed_pct, 0.0), 100.0))
            self.write("conveyor", "command", "run_forward" if conveyor.forward else "run_reverse")
        else:
            self.write("conveyor", "command", "stop")
        tool = self.tool()
        tool.apply(gripper, valve_on, self._s.t_ns)
        if not tool.map.has_valve:  # the valve is not the gripper's: a plain output
            self.write("gripper", "valve", "on" if valve_on else "off")


# -- the RM-Axis gripper's registers -------------------------------------------------------

# Registers of the vendor SDK's map (Config.h) that the model only stores: served so the SDK's
# connect (get_version) and parameter calls answer as the device does.
SDK_INPUT_INT32 = {8: 4, 10: 0, 12: 0, 14: 0}  # firmware version major / minor / build / type
SDK_HOLDING_INT32 = (4, 72, 74, 158, 160, 4902, 4904, 4906, 4908)  # torque, soft limits, direct io, motion
SDK_COILS = (1401, 1402, 1403, 1404, 1405, 1424, 1440, 1441, 1442, 1443, 1501, 1505, 1521)
BAD_COMMAND = 1  # the model's error code for a command it cannot run (the SDK lists no codes)
# The model's wiring: the valve hangs on direct output 0 (holding 158, "hardware_direct_output"),
# which the stored valve commands switch; reading 158 shows it, writing bit 0 switches it too.
DIRECT_OUTPUTS, VALVE_OUTPUT_BIT = 158, 0


class RMAxisPeer:
    """An RM-Axis (V4) gripper's register map over the plant's fingers and valve.

    Holding registers are memory (the command table, ``select``, the SDK's parameters); a rising
    ``start`` edge runs the selected entry: move absolute / relative, go home, push (from where
    the fingers are by the push distance, force in % of the profile's rated force), delay.  The
    profile's stored valve commands switch the valve and leave the motion alone.  Positions are
    axis units through the profile's gap map; the plant keeps the gap.  ``moving`` stays on while
    a push presses on an object (and ``reached`` is on), an empty push ends with both off.  One
    thread at a time (the server's loop, or the lockstep): no lock of its own.
    """

    def __init__(self, plant: Plant, profile: Profile):
        self.plant, self.profile = plant, profile
        self.map = AxisMap.of(profile)
        self.int32 = self.map.table  # the device's int32 format (word order), for the SDK's parameters
        self.holding: dict[int, int] = {}
        self.coils: dict[int, bool] = {a: False for a in SDK_COILS}
        self.executing = -1  # index and type of the last command started (-1: go home by its coil)
        self.type = NONE
        m = self.map
        for role in ("go_home", "error_reset", "start", "servo", "stop", "gone_home", "moving", "reached"):
            if profile.has(role):
                self.coils[profile.reg(role).address] = False
        if profile.has("servo"):
            self.coils[profile.reg("servo").address] = True  # the reference software never switches it on
        if m.has_valve:  # the stored valve commands: no motion of their own
            for i in (m.valve_on, m.valve_off):
                self._store(m.entry_address(i), m.entry_words(AxisCommand(DELAY)))

    # -- register memory -----------------------------------------------------------------
    def input_blocks(self) -> list[tuple[int, int]]:
        regs = [self.profile.reg(r) for r in ("position", "velocity", "fault", "force_sensor") if self.profile.has(r)]
        return sorted({(r.address, r.count) for r in regs} | {(a, 2) for a in SDK_INPUT_INT32})

    def holding_blocks(self) -> list[tuple[int, int]]:
        m = self.map
        blocks = {(a, 2) for a in SDK_HOLDING_INT32} | {(m.select.address, m.select.count)}
        blocks |= {(m.entry_address(i), ENTRY_WORDS) for i in range(m.entries)}
        return sorted(blocks)

    def coil_addresses(self) -> list[int]:
        return sorted(self.coils)

    def _store(self, address: int, words: list[int]) -> None:
        for i, w in enumerate(words):
            self.holding[address + i] = int(w) & 0xFFFF

    def read_holding(self, address: int, count: int) -> list[int]:
        if address < DIRECT_OUTPUTS + 2 and DIRECT_OUTPUTS < address + count:
            outputs = int(self.plant.read("gripper", "valve") == "on") << VALVE_OUTPUT_BIT
            self._store(DIRECT_OUTPUTS, self.int32.encode_raw(outputs))
        if address < DIRECT_INPUTS + 2 and DIRECT_INPUTS < address + count:
            self._store(DIRECT_INPUTS, self.int32.encode_raw(self.plant.safety_inputs()))
        return [self.holding.get(a, 0) for a in range(address, address + count)]

    def write_holding(self, address: int, words: list[int]) -> None:
        self._store(address, words)
        if address < DIRECT_OUTPUTS + 2 and DIRECT_OUTPUTS < address + len(words):
            outputs = self.int32.decode_raw([self.holding.get(a, 0) for a in (DIRECT_OUTPUTS, DIRECT_OUTPUTS + 1)])
            self.plant.write("gripper", "valve", "on" if outputs >> VALVE_OUTPUT_BIT & 1 else "off")

    def read_input(self, address: int, count: int) -> list[int]:
        values = self.inputs()
        return [values.get(a, 0) for a in range(address, address + count)]

    def inputs(self) -> dict[int, int]:
        """Every input register, by address."""
        f, g = self.plant.fingers(), self.map.gap
        axis = g.axis_at(f.mm)
        out: dict[int, int] = {}
        for a, v in SDK_INPUT_INT32.items():
            out.update(zip((a, a + 1), self.int32.encode_raw(v)))
        speed = 0.0
        if f.moving:  # the fingers' speed, in axis units
            goal = f.target_mm if f.mode == "move" else f.push_limit_mm
            slope = 2.0 * g.c2 * f.mm + g.c1
            speed = math.copysign(self.plant.params.gripper_speed_mm_s, goal - f.mm) * slope
        pressing = f.mode == "push" and f.holding
        values = {"position": axis, "velocity": speed, "fault": f.fault,
                  "force_sensor": 100.0 * f.force_n / self.map.rated_force_n if pressing else 0.0}
        for role, v in values.items():
            if self.profile.has(role):
                reg = self.profile.reg(role)
                out.update(zip(range(reg.address, reg.address + reg.count), reg.encode(float(v))))
        return out

    # -- coils ---------------------------------------------------------------------------
    def coil(self, address: int) -> bool:
        p = self.profile
        f = self.plant.fingers()
        if p.has("moving") and address == p.reg("moving").address:
            return f.moving or (f.mode == "push" and f.holding)
        if p.has("reached") and address == p.reg("reached").address:
            return self._reached(f)
        if p.has("gone_home") and address == p.reg("gone_home").address:
            return not (self.type == GO_HOME and f.moving)  # it homes itself at power-up
        return self.coils.get(address, False)

    def _reached(self, f: Fingers) -> bool:
        if self.executing != self.map.execute_index:
            return False
        if self.type in PUSHES:
            return f.mode == "push" and f.holding
        if self.type in (MOVE_ABSOLUTE, MOVE_RELATIVE, GO_HOME):
            return f.mode == "move" and not f.moving
        return True  # delay 0, none

    def write_coil(self, address: int, on: bool) -> None:
        p = self.profile
        was = self.coils.get(address, False)
        if any(p.has(r) and address == p.reg(r).address for r in ("moving", "reached", "gone_home")):
            return  # the device's outputs: writing them changes nothing
        self.coils[address] = on
        rising = on and not was
        if p.has("servo") and address == p.reg("servo").address and not on:
            self.plant.write("gripper", "command", "stop")
        if not rising:
            return
        if address == self.map.start.address:
            self._start()
        elif p.has("stop") and address == p.reg("stop").address:
            self.plant.write("gripper", "command", "stop")
        elif p.has("error_reset") and address == p.reg("error_reset").address:
            self.plant.set_gripper_fault(0)
        elif p.has("go_home") and address == p.reg("go_home").address:
            self._run(-1, AxisCommand(GO_HOME, velocity=self.map.move[0]))

    def _servo_on(self) -> bool:
        p = self.profile
        return not p.has("servo") or self.coils.get(p.reg("servo").address, True)

    def _start(self) -> None:
        m = self.map
        if not self._servo_on() or self.plant.fingers().fault:
            return
        index = m.select.decode_raw(self.read_holding(m.select.address, m.select.count))
        if m.has_valve and index in (m.valve_on, m.valve_off):
            self.plant.write("gripper", "valve", "on" if index == m.valve_on else "off")
            return
        if not 0 <= index < m.entries:
            self.executing, self.type = index, NONE
            self.plant.set_gripper_fault(BAD_COMMAND)
            return
        self._run(index, m.command_of(self.read_holding(m.entry_address(index), ENTRY_WORDS)))

    def _run(self, index: int, cmd: AxisCommand) -> None:
        m, plant = self.map, self.plant
        g, max_mm = m.gap, plant.params.gripper_max_mm
        axis_now = g.axis_at(plant.fingers().mm)
        self.executing, self.type = index, cmd.type
        if cmd.type in (NONE, DELAY):
            return
        moves = {MOVE_ABSOLUTE: cmd.position, MOVE_RELATIVE: axis_now + cmd.position, GO_HOME: g.axis_min}
        ok = cmd.velocity > 0
        if cmd.type in PUSHES:
            ok = ok and 0.0 <= cmd.push_force <= 100.0
        elif cmd.type not in moves:
            ok = False
        if not ok:
            plant.set_gripper_fault(BAD_COMMAND)
            return
        # the simulated fingers stop at their mechanical limits, whatever the axis is told
        if cmd.type in PUSHES:
            goal = min(max(axis_now + cmd.push_distance, g.axis_min), g.axis_max)
            plant.write("gripper", "force", cmd.push_force / 100.0 * m.rated_force_n)
            plant.write("gripper", "push_limit", min(g.gap_of(goal), max_mm))
            plant.write("gripper", "command", "push")
            return
        plant.write("gripper", "target", min(g.gap_of(moves[cmd.type]), max_mm))
        plant.write("gripper", "command", "move")


@dataclass
class _Sequence:
    start_ns: int  # when its start edge is written
    what: str  # gripper | valve
    value: GripperOut | bool  # the newest value asked for before it started


class LockstepTool:
    """The cell's gripper and valve drivers on the virtual clock: the same command sequences
    through the same peer, the start edge one io gap after the request, a second sequence one
    more gap after the first (the bus job sleeps), and what the driver would report."""

    def __init__(self, peer: RMAxisPeer):
        self.peer, self.map = peer, peer.map
        self._out: GripperOut | None = None
        self._valve: bool | None = None
        self._queue: list[_Sequence] = []
        self._free_ns = 0  # the emulated bus is busy with a sequence until then
        self._pushing = False
        self.valve_on = False  # what the device last accepted

    def apply(self, out: GripperOut, valve_on: bool, now_ns: int) -> None:
        if out.mode is not GripperMode.IDLE:
            want = self.map.normalised(out)
            if want != self._out:
                self._out = want
                self._enqueue("gripper", want, now_ns)
        if self.map.has_valve and valve_on != self._valve:
            self._valve = valve_on
            self._enqueue("valve", valve_on, now_ns)

    def _enqueue(self, what: str, value: GripperOut | bool, now_ns: int) -> None:
        for seq in self._queue:
            if seq.what == what:  # not started yet: the job will send the newest value
                seq.value = value
                return
        gap = int(self.map.io_gap_s * 1e9)
        t = max(now_ns, self._free_ns) + gap
        self._free_ns = t + gap
        self._queue.append(_Sequence(t, what, value))

    def due(self, t_ns: int) -> int | None:
        return self._queue[0].start_ns if self._queue and self._queue[0].start_ns <= t_ns else None

    def fire(self, t_ns: int) -> None:
        seq = self._queue.pop(0)
        m, peer = self.map, self.peer
        if isinstance(seq.value, GripperOut):
            cmd = m.command_for(seq.value, self._read("position", peer.inputs()))
            assert cmd is not None
            index = m.execute_index
            peer.write_holding(m.entry_address(index), m.entry_words(cmd))
            self._pushing = cmd.type in PUSHES
        else:
            index = m.valve_index(seq.value)
        peer.write_holding(m.select.address, m.select_words(index))
        peer.write_coil(m.start.address, False)
        peer.write_coil(m.start.address, True)
        if not isinstance(seq.value, GripperOut):
            self.valve_on = seq.value

    def _read(self, role: str, inputs: dict[int, int]) -> float:
        reg = self.peer.profile.reg(role)
        return reg.decode([inputs.get(a, 0) for a in range(reg.address, reg.address + reg.count)])

    def sense(self, t_ns: int) -> GripperIn:
        p, peer = self.peer.profile, self.peer
        inputs = peer.inputs()
        fault = int(self._read("fault", inputs)) if p.has("fault") else 0
        gap, moving, holding = finger_state(self.map, self._read("position", inputs),
                                            peer.coil(p.reg("moving").address), peer.coil(p.reg("reached").address),
                                            self._pushing)
        pending = any(seq.what == "gripper" for seq in self._queue)
        return GripperIn(position_mm=gap, moving=moving or pending, holding=holding and not pending, t_ns=t_ns,
                         health=Health.ERROR if fault else Health.OK,
                         error=f"gripper error code {fault}" if fault else "")


__all__ = ["Fingers", "LockstepTool", "Plant", "PlantParams", "PlantState", "RMAxisPeer"]
