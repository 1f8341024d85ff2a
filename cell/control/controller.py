"""The cell's logic: ``Controller.step(input image, now) -> output image``.

Pure and deterministic: no I/O, no clock, no randomness.  It owns the cell and pick state
machines and a :class:`Planner` (belt tracking + scheduling), handles operator commands,
turns unhealthy inputs into named faults, records calibration touches and composes the
output image.  Whatever it wants logged or stored leaves as events in the output image.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

from cell.config.loader import CameraSpec, Config, Recipe, RobotSpec
from cell.control.station import Station, StationFault, estop, guard_open, station_problem, unhealthy
from cell.fsm.cell_machine import CellMachine, CellState, FaultReason
from cell.fsm.pick_machine import PickJob, PickMachine, PickOutcome, PickTuning, outcome_event
from cell.core.image import (JOG_VALUES, Command, CommandKind, ConveyorOut, Event, GripperMode, GripperOut, Health,
                             InputImage, JogAction, Lamps, OutputImage, PlanOffer, RobotCommand, RobotIn,
                             RobotOp, StationOut)


class Planner(Protocol):
    """Belt tracking and pick scheduling, as the controller uses them (all pure)."""

    def observe(self, inp: InputImage, now_ns: int) -> tuple[Event, ...]: ...

    def next_job(self, inp: InputImage, now_ns: int) -> PickJob | None: ...

    def finished(self, outcome: PickOutcome, now_ns: int) -> None: ...

    def set_recipes(self, recipes: tuple[Recipe, ...]) -> None: ...

    def target_count(self) -> int: ...


@dataclass
class CalibrationSession:
    """Touches recorded during calibrate_1..3 (robot position + encoder count)."""

    e0: float = math.nan
    e1: list[float] = field(default_factory=list)
    e2: list[float] = field(default_factory=list)
    upstream: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    downstream: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    captures: int = 0
    robot: int = 0  # the robot along the line touching now (steps 2-3 are done by each in turn)
    done: list[tuple[tuple[str, object], ...]] = field(default_factory=list)  # the robots before it


_LINE_DEVICES = ("encoder", "conveyor")  # the line's own; each robot's are in cell.control.station
_JOG_AXES = {"x": 0, "y": 1, "z": 2, "r": 3}
_MAX_JOG_MM = 100.0
# a jog move is answered once the robot driver has sent it (acked_seq) or refused it; a move
# it never answers (connection lost mid-request) is refused after this long
JOG_ANSWER_NS = 2_000_000_000
# the name of the refusal event of each command kind (`<what>.refused`)
_REFUSAL = {CommandKind.START: "start", CommandKind.RESET: "reset",
            CommandKind.CALIBRATE: "calib", CommandKind.JOG: "jog", CommandKind.HOME: "jog"}


@dataclass(frozen=True, slots=True)
class PendingJog:
    """A jog move step has sent, waiting for the robot driver to take or refuse it."""

    robot_seq: int
    cmd_seq: int
    deadline_ns: int
    robot: int = 0  # which robot along the line


# What step answers a command: True accepted, False refused (the text says what happened or
# why not), None: a jog move waiting for the robot driver (answered later, see PendingJog).
Verdict = tuple[bool | None, str]


class Controller:
    def __init__(self, cfg: Config, planner: Planner, *, calibrated: bool):
        self.cfg = cfg
        self.planner = planner
        self.calibrated = calibrated
        self.cell = CellMachine()
        places = cfg.robots
        robot_of = getattr(planner, "robot", None)
        if len(places) > 1 and robot_of is None:
            raise ValueError(f"{cfg.file}: {len(places)} robots along the line, but the planner plans for one")
        self.stations: list[Station] = []
        for k, place in enumerate(places):
            t = place.robot
            machine = PickMachine(PickTuning(travel_speed_pct=t.travel_speed_pct,
                                             approach_speed_pct=t.approach_speed_pct,
                                             state_timeout_ms=cfg.timing.pick_timeout_ms,
                                             empty_below_mm=place.tools.empty_below_mm,
                                             command_latency_ms=_command_latency_ms(cfg, place.devices.get("robot"))))
            self.stations.append(Station(k, place.name, machine, planner if k == 0 else robot_of(k),
                                         place.tools.max_opening_mm))
        self.several = len(self.stations) > 1
        self._proposer = 0  # the robot the next slack's planning is for first (round robin)
        self._more_robot: list[list[RobotCommand]] = []  # this scan's commands to the second robot on
        cam = cfg.device(CameraSpec)
        self._frame_stale_ns = None if cam is None else int(cam.stale_ms * 1e6)
        self.belt = ConveyorOut()
        self._last_out = OutputImage()
        self.jog_gripper = GripperOut(GripperMode.IDLE, cfg.tools.max_opening_mm, 0.0)
        self.jog_valve = False
        self.calib = CalibrationSession()
        self.watchdog_trips = 0
        self.pending_recipes: tuple[Recipe, ...] | None = None
        self.recipes = cfg.recipes
        self.pause_requested = ""  # non-empty: finish the pick in flight, then go idle (reason)
        self.picks_ok = 0
        self.picks_failed = 0
        self.last_outcomes: list[PickOutcome] = []
        self.pending_jogs: list[PendingJog] = []
        planner.set_recipes(self.recipes)

    @property
    def pick(self) -> PickMachine:
        """The first robot's pick machine (the only one of a one-robot cell)."""
        return self.stations[0].pick

    @property
    def seq(self) -> int:
        return self.stations[0].seq

    @seq.setter
    def seq(self, value: int) -> None:
        self.stations[0].seq = value

    @property
    def busy(self) -> bool:
        """A pick is running on some robot."""
        return any(st.pick.busy for st in self.stations)

    # -- planning outside the scan ----------------------------------------------------------
    def propose(self, latest: RobotIn | InputImage, at_ns: int) -> PlanOffer | None:
        """The planner's search for the next pick, for the scan at ``at_ns`` (the runtime calls
        it in the scan thread's slack, after a scan): its offer is that scan's ``inp.plan``.
        ``latest``: the latest input image (or, for a one-robot cell, its robot).  Only while a
        pick may start; reads the controller, changes only the planners' gates.  With several
        robots the idle ones are asked in turn, one offer per scan."""
        if self.cell.current is not CellState.RUN or self.pause_requested:
            return None
        n = len(self.stations)
        for i in range(n):
            st = self.stations[(self._proposer + i) % n]
            if st.pick.busy or st.fault is not None:
                continue
            propose = getattr(st.planner, "propose", None)  # a planner that plans in the step has none
            if propose is None:
                continue
            robot = st.robot_in(latest) if isinstance(latest, InputImage) else latest
            offer = propose(robot, at_ns)
            if offer is not None:
                self._proposer = (st.index + 1) % n
                return offer
        return None

    # -- the scan's logic ---------------------------------------------------------------------
    def step(self, inp: InputImage, now_ns: int) -> OutputImage:
        events: list[Event] = []
        robot: list[RobotCommand] = []
        if self.several:
            self._more_robot = [[] for _ in self.stations[1:]]
        if self.pending_jogs:
            self._settle_jogs(inp, now_ns, events)
        for cmd in inp.commands:
            self._command(cmd, inp, now_ns, events, robot)
        self._check_faults(inp, now_ns, events, robot)
        state = self.cell.current
        events.extend(self.planner.observe(inp, now_ns))
        if state is CellState.RUN:
            self._run(inp, now_ns, events, robot)
        if self.pending_recipes is not None and not self.busy:
            self.recipes = self.pending_recipes
            self.pending_recipes = None
            self.planner.set_recipes(self.recipes)
            events.append(Event("recipes.applied", (("count", len(self.recipes)),)))
        return self._outputs(tuple(robot), tuple(events))

    # -- commands ----------------------------------------------------------------------------
    def _command(self, cmd: Command, inp: InputImage, now: int, events: list[Event],
                 robot: list[RobotCommand]) -> None:
        """Execute one operator command; every command but RELOAD gets one answer naming its
        seq: ``command.accepted`` or ``<what>.refused`` (a jog move: once the driver answers)."""
        k = cmd.kind
        if k is CommandKind.RELOAD:
            if cmd.recipes is not None:
                self.pending_recipes = tuple(cmd.recipes)
            events.append(Event("recipes.pending", (("generation", cmd.arg),)))
            return
        if k is CommandKind.START:
            ok, text = self._start(cmd, inp, now, events, robot)
        elif k is CommandKind.STOP:
            ok, text = self._stop(now, events, robot)
        elif k is CommandKind.RESET:
            ok, text = self._reset(inp, now, events)
        elif k is CommandKind.CALIBRATE:
            ok, text = self._calibrate(cmd.arg, inp, now, events)
        else:
            ok, text = self._jog(cmd, inp, now, events, robot)
        self._answer(cmd.kind, cmd.seq, ok, text, events)

    @staticmethod
    def _answer(kind: CommandKind, seq: int, ok: bool | None, text: str, events: list[Event]) -> None:
        if ok:
            events.append(Event("command.accepted", (("seq", seq), ("command", kind.value), ("detail", text))))
        elif ok is False:
            events.append(Event(f"{_REFUSAL[kind]}.refused", (("reason", text), ("seq", seq))))

    def _start(self, cmd: Command, inp: InputImage, now: int, events: list[Event],
               robot: list[RobotCommand]) -> Verdict:
        cell = self.cell
        state = cell.current
        if state is CellState.RUN:
            return False, "the cell is already running"
        if state is CellState.FAULT:
            return False, f"the cell is in fault ({self._fault_text()}); clear the cause, then `cell reset`"
        if state is not CellState.IDLE:
            return False, f"cannot start from {cell.state}: finish or abort the calibration first"
        problem = self._start_problem(inp)
        if problem is not None:
            reason, detail = problem
            self._fault(reason, detail, now, events, robot)
            return False, f"{detail}; the cell is in fault now"
        cell.fire("start")
        self.pause_requested = ""
        events.append(Event("cell.run", (("seq", cmd.seq),)))
        return True, "the cell is running"

    def _stop(self, now: int, events: list[Event], robot: list[RobotCommand]) -> Verdict:
        if self.cell.current is not CellState.RUN:
            return True, f"the cell is not running ({self.cell.state}); nothing to stop"
        self._stop_motion(now, "stop requested", events, robot)
        self.cell.fire("stop")
        events.append(Event("cell.idle", (("reason", "operator stop"),)))
        return True, "the cell is idle"

    def _reset(self, inp: InputImage, now: int, events: list[Event]) -> Verdict:
        cell = self.cell
        if cell.current is not CellState.FAULT and any(st.fault is not None for st in self.stations):
            back = self._clear_station_faults(inp, now, events)
            still = [f"{st.name} ({st.fault.reason.value}: {st.fault.detail})" for st in self.stations
                     if st.fault is not None]
            if not back:
                return False, "the cause is still present: " + ", ".join(still)
            return True, f"{', '.join(back)} sorting again" + (f"; still stopped: {', '.join(still)}" if still else "")
        if cell.current is not CellState.FAULT:
            return False, f"the cell is not in fault ({cell.state}); nothing to reset"
        if not cell.try_reset(self._fault_cause_gone(inp)):
            return False, f"the fault's cause is still present ({self._fault_text()})"
        for st in self.stations:  # from idle every robot starts afresh (a start checks them all)
            st.fault = None
        events.append(Event("fault.reset", ()))
        return True, "fault cleared: the cell is idle"

    def _fault_text(self) -> str:
        f = self.cell.fault
        return "no reason" if f is None else f.reason.value + (f": {f.detail}" if f.detail else "")

    def _start_problem(self, inp: InputImage) -> tuple[FaultReason, str] | None:
        for st in self._line_stations():
            dev = st.devices(inp)
            if estop(dev):
                return FaultReason.ESTOP, f"{self._who(st)}emergency stop pressed"
            if guard_open(dev):
                return FaultReason.GUARD_OPEN, f"{self._who(st)}the guard is open"
        if not self.calibrated:
            return FaultReason.CALIBRATION_MISSING, "no valid calibration file"
        bad = self._unhealthy(inp)
        if bad is not None:
            return bad
        if self.cfg.degraded:  # it may start with robots stopped, not with none able to sort
            problems = [station_problem(st.devices(inp), self._who(st)) for st in self.stations]
            if all(p is not None for p in problems):
                return problems[0][0], "no robot can sort: " + "; ".join(p[1] for p in problems if p)  # type: ignore[index]
        return None

    def _line_stations(self) -> list[Station]:
        """The robots whose faults are the line's: all of them, unless degraded running is
        allowed (then only a fault of every robot stops the line)."""
        return [] if self.cfg.degraded else self.stations

    def _who(self, st: Station) -> str:
        return f"{st.name}: " if self.several else ""

    def _unhealthy(self, inp: InputImage) -> tuple[FaultReason, str] | None:
        """The line's devices, then (without degraded running) every robot's."""
        bad = self._line_unhealthy(inp)
        if bad is not None:
            return bad
        for st in self._line_stations():
            bad = station_problem(st.devices(inp), self._who(st))
            if bad is not None and bad[0] not in (FaultReason.ESTOP, FaultReason.GUARD_OPEN):
                return bad
        if inp.conveyor.fault_code:
            return FaultReason.DEVICE_ERROR, f"conveyor drive fault code {inp.conveyor.fault_code}"
        return None

    @staticmethod
    def _line_unhealthy(inp: InputImage) -> tuple[FaultReason, str] | None:
        if inp.encoder.health is Health.OK and inp.conveyor.health is Health.OK:
            return None
        return unhealthy(inp, names=_LINE_DEVICES)

    def _fault_cause_gone(self, inp: InputImage) -> bool:
        f = self.cell.fault
        if f is None:
            return False
        if any(estop(st.devices(inp)) or (f.reason is FaultReason.GUARD_OPEN and guard_open(st.devices(inp)))
               for st in self._line_stations()):
            return False
        if f.reason in (FaultReason.DEVICE_LOST, FaultReason.DEVICE_ERROR, FaultReason.ROBOT_ERROR):
            return self._unhealthy(inp) is None
        if f.reason is FaultReason.VISION_DOWN:
            return self._vision_down(inp) is None
        return True

    def _fault(self, reason: FaultReason, detail: str, now: int, events: list[Event],
               robot: list[RobotCommand]) -> None:
        if self.cell.current is CellState.FAULT:
            return
        self._stop_motion(now, f"fault: {reason.value}", events, robot)
        self.cell.enter_fault(reason, detail, now)
        assert self.cell.fault is not None
        events.append(Event("fault.enter", (("reason", reason.value), ("detail", detail),
                                            ("advice", self.cell.fault.message()))))

    def _stop_motion(self, now: int, why: str, events: list[Event], robot: list[RobotCommand]) -> None:
        for st in self.stations:
            if st.pick.busy:
                st.pick.abort(now, why)
                self._collect_outcome(st, now, events)
            st.seq += 1
            self._robot_out(st, robot).append(RobotCommand(RobotOp.HALT, st.seq))
        for p in self.pending_jogs:  # the HALT drops the moves still waiting in the driver
            self._answer(CommandKind.JOG, p.cmd_seq, False, f"halted ({why}) before the robot driver answered", events)
        self.pending_jogs = []
        self.jog_gripper = GripperOut(GripperMode.OPEN, self.cfg.tools.max_opening_mm, 0.0)
        self.jog_valve = False
        for st in self.stations[1:]:
            st.jog_gripper, st.jog_valve = st.open_gripper(), False
        if self.cfg.belt.on_stop == "stop":
            self.belt = ConveyorOut()

    def _check_faults(self, inp: InputImage, now: int, events: list[Event], robot: list[RobotCommand]) -> None:
        state = self.cell.current
        if state is CellState.FAULT:
            return
        for st in self._line_stations():
            dev = st.devices(inp)
            if estop(dev):
                self._fault(FaultReason.ESTOP, f"{self._who(st)}emergency stop pressed", now, events, robot)
                return
            # the guard may stand open while only the operator moves the robot (idle: maintenance
            # and jogging; calibration: the touches are jogged); sorting halts in the scan that sees it
            if guard_open(dev) and state is CellState.RUN:
                self._fault(FaultReason.GUARD_OPEN, f"{self._who(st)}the guard opened", now, events, robot)
                return
        if inp.watchdog_trips > self.watchdog_trips:
            self.watchdog_trips = inp.watchdog_trips
            self._fault(FaultReason.WATCHDOG, "a scan overran the watchdog limit", now, events, robot)
            return
        if self.cfg.degraded and state is CellState.RUN:
            self._station_faults(inp, now, events, robot)
            if all(st.fault is not None for st in self.stations):
                detail = "; ".join(f"{st.name}: {st.fault.detail}" for st in self.stations if st.fault is not None)
                self._fault(self.stations[0].fault.reason, f"every robot has stopped ({detail})",  # type: ignore[union-attr]
                            now, events, robot)
                return
        if state is CellState.IDLE:
            return
        bad = self._unhealthy(inp)
        if bad is not None:
            self._fault(bad[0], bad[1], now, events, robot)
            return
        down = self._vision_down(inp) if state is CellState.RUN else None
        if down is not None:
            if self.cfg.vision.on_down == "fault" and not self.busy:
                self._fault(FaultReason.VISION_DOWN, down, now, events, robot)
            elif not self.pause_requested:
                self.pause_requested = f"vision down: {down}"

    def _vision_down(self, inp: InputImage) -> str | None:
        """Why the cell cannot see, or None: the worker is down, or it runs but its camera
        has delivered no frame for the camera's ``stale_ms`` (a cut feed keeps the worker's
        heartbeat going while every object passes unseen)."""
        v = inp.vision
        if not v.alive:
            return v.error or "the vision worker is down"
        if self._frame_stale_ns is not None and v.frame_age_ns > self._frame_stale_ns:
            return (f"camera: no frame for {v.frame_age_ns / 1e6:.0f} ms "
                    f"(devices.camera.stale_ms {self._frame_stale_ns / 1e6:g}): check the camera and its cable")
        return None

    # -- run ---------------------------------------------------------------------------------
    def _run(self, inp: InputImage, now: int, events: list[Event], robot: list[RobotCommand]) -> None:
        b = self.cfg.belt
        if not (self.belt.run and self.belt.forward == b.forward and self.belt.speed_pct == b.speed_pct):
            self.belt = ConveyorOut(True, b.forward, b.speed_pct)
        if self.pause_requested and not self.busy:
            self.cell.fire("stop")
            events.append(Event("cell.idle", (("reason", self.pause_requested),)))
            if self.cfg.belt.on_stop == "stop":
                self.belt = ConveyorOut()
            self.pause_requested = ""
            return
        for st in self.stations:
            if st.fault is not None:
                continue
            pick = st.pick
            # the first robot reads the image as it is; another builds its view only when it
            # may start a pick (an offer for it, or a planner that plans in the step) or runs one
            offer = inp.plan
            idle_deferred = not pick.busy and getattr(st.planner, "deferred", False) and \
                (offer is None or offer.robot != st.index)
            if st.index and idle_deferred:
                continue
            view = st.view(inp)
            if not pick.busy and not self.pause_requested:
                job = st.planner.next_job(view, now)
                if job is not None:
                    pick.note_refusals(view.robot.refused)
                    pick.start(job, now, st.seq)
                    fields = (("target", job.target_id), ("category", job.category), ("tool", job.tool))
                    events.append(Event("pick.start", fields + ((("robot", st.name),) if self.several else ())))
            if pick.busy:
                self._robot_out(st, robot).extend(pick.update(view, now))
                st.seq = max(st.seq, pick.seq)
                self._collect_outcome(st, now, events)

    def _collect_outcome(self, st: Station, now: int, events: list[Event]) -> None:
        o = st.pick.outcome
        if o is None:
            return
        st.pick.outcome = None
        ok = o.result.value == "ok"
        if ok:
            self.picks_ok += 1
            st.picks_ok += 1
        else:
            self.picks_failed += 1
            st.picks_failed += 1
        self.last_outcomes = (self.last_outcomes + [o])[-10:]
        st.planner.finished(o, now)
        e = outcome_event(o)
        events.append(Event(e.name, e.fields + (("robot", st.name),)) if self.several else e)

    # -- one robot's fault (degraded running) ------------------------------------------------
    def _station_faults(self, inp: InputImage, now: int, events: list[Event], robot: list[RobotCommand]) -> None:
        """Stop each robot whose zone or devices have a problem; the others sort on."""
        for st in self.stations:
            if st.fault is not None:
                continue
            bad = station_problem(st.devices(inp))
            if bad is None:
                continue
            reason, detail = bad
            if st.pick.busy:
                st.pick.abort(now, f"{st.name} stopped: {reason.value}")
                self._collect_outcome(st, now, events)
            give_up = getattr(st.planner, "give_up", None)
            if give_up is not None:
                give_up(now, f"{st.name} stopped")
            st.seq += 1
            self._robot_out(st, robot).append(RobotCommand(RobotOp.HALT, st.seq))
            st.fault = StationFault(reason, detail, now)
            running = [o.name for o in self.stations if o.fault is None]
            events.append(Event("robot.stopped", (("robot", st.name), ("reason", reason.value), ("detail", detail),
                                                  ("running", tuple(running)), ("t_ns", now))))

    def _clear_station_faults(self, inp: InputImage, now: int, events: list[Event]) -> list[str]:
        """``cell reset`` while the line runs degraded: the robots whose cause is gone sort again."""
        back = []
        for st in self.stations:
            if st.fault is not None and station_problem(st.devices(inp)) is None:
                st.fault = None
                back.append(st.name)
                events.append(Event("robot.back", (("robot", st.name), ("t_ns", now))))
        return back

    def _robot_out(self, st: Station, robot: list[RobotCommand]) -> list[RobotCommand]:
        """Where robot ``st``'s commands of this scan go: the first's into ``robot``."""
        if st.index == 0:
            return robot
        return self._more_robot[st.index - 1]

    # -- calibration ---------------------------------------------------------------------------
    def _calibrate(self, arg: str, inp: InputImage, now: int, events: list[Event]) -> Verdict:
        cell, cal = self.cell, self.calib
        state = cell.current
        if arg == "begin":
            if not cell.fire("calibrate"):
                return False, f"calibration starts from idle, not {state.value}"
            self.calib = CalibrationSession()
            events.append(Event("calib.step", (("step", 1),)))
            return True, "calibration step 1"
        if state not in (CellState.CALIBRATE_1, CellState.CALIBRATE_2, CellState.CALIBRATE_3):
            return False, "not calibrating: send 'begin' first"
        if arg == "abort":
            cell.fire("abort")
            events.append(Event("calib.aborted", ()))
            return True, "calibration aborted; the cell is idle"
        if arg == "capture" and state is CellState.CALIBRATE_1:
            cal.captures += 1
            events.append(Event("calib.capture", (("n", cal.captures), ("encoder", inp.encoder.count))))
            return True, f"photo {cal.captures} captured"
        if arg.startswith("touch:") and state in (CellState.CALIBRATE_2, CellState.CALIBRATE_3):
            try:
                n = int(arg.split(":", 1)[1])
            except ValueError:
                n = 0
            if not 1 <= n <= 4:
                return False, f"touch number must be 1..4, got {arg!r}"
            rb = self.stations[cal.robot].robot_in(inp)
            if rb.health is not Health.OK or inp.encoder.health is not Health.OK:
                return False, "robot or encoder not fresh; touch again"
            p = (rb.x, rb.y, rb.z)
            (cal.upstream if state is CellState.CALIBRATE_2 else cal.downstream)[n] = p
            (cal.e1 if state is CellState.CALIBRATE_2 else cal.e2).append(inp.encoder.count)
            events.append(Event("calib.touch", (("step", 2 if state is CellState.CALIBRATE_2 else 3), ("n", n),
                                                ("robot", p), ("encoder", inp.encoder.count))
                                + self._calib_who()))
            return True, f"marker {n} touched" + (f" by {self.stations[cal.robot].name}" if self.several else "")
        if arg != "next":
            return False, f"unknown calibration action {arg!r} in {state.value}"
        if state is CellState.CALIBRATE_1:
            cal.e0 = inp.encoder.count
        elif state is CellState.CALIBRATE_2 and len(cal.upstream) < 4:
            missing = sorted(set(range(1, 5)) - set(cal.upstream))
            return False, f"touch markers {missing} first"
        elif state is CellState.CALIBRATE_3 and 1 not in cal.downstream:
            return False, "touch marker 1 at the downstream line first"
        if state is CellState.CALIBRATE_3:
            touched = (("e1", sum(cal.e1) / len(cal.e1)), ("e2", sum(cal.e2) / len(cal.e2)),
                       ("upstream", tuple(cal.upstream[i] for i in range(1, 5))),
                       ("downstream", tuple(cal.downstream[i] for i in sorted(cal.downstream))))
            if cal.robot + 1 < len(self.stations):  # the next robot touches the board at its own lines
                cal.done.append(touched)
                cal.robot += 1
                cal.e1, cal.e2, cal.upstream, cal.downstream = [], [], {}, {}
                cell.fire("next_robot")
                events.append(Event("calib.step", (("step", 2),) + self._calib_who()))
                return True, f"calibration step 2 for {self.stations[cal.robot].name}: run the belt on to its " \
                             "upstream line"
            cell.fire("next_step")
            first = cal.done[0] if cal.done else touched
            more = ()
            if self.several:
                more = (("robots", tuple((("name", st.name),) + t for st, t in zip(self.stations, (*cal.done, touched)))),)
            events.append(Event("calib.touches", (("e0", cal.e0),) + first + more))
            return True, "touches complete; the cell is idle"
        cell.fire("next_step")
        step = 2 if state is CellState.CALIBRATE_1 else 3
        events.append(Event("calib.step", (("step", step),) + (self._calib_who() if step == 3 else ())))
        return True, f"calibration step {step}"

    def _calib_who(self) -> tuple[tuple[str, object], ...]:
        """Which robot a calibration event is about (a line of robots only)."""
        return (("who", self.stations[self.calib.robot].name),) if self.several else ()

    # -- jog -----------------------------------------------------------------------------------
    def _jog(self, cmd: Command, inp: InputImage, now: int, events: list[Event],
             robot: list[RobotCommand]) -> Verdict:
        if self.cell.current in (CellState.RUN, CellState.FAULT):
            return False, f"jog is not allowed in {self.cell.state}"
        cfg = self.cfg
        if cmd.kind is CommandKind.HOME:
            hx, hy, hz = cfg.robot.home
            return self._jog_move(cmd, RobotCommand(RobotOp.MOVE, self.seq + 1, hx, hy, hz, 0.0, speed_pct=20.0),
                                  now, robot)
        jog = cmd.jog
        if jog is None or (jog.action is not JogAction.MOVE and jog.value not in JOG_VALUES.get(jog.action, ())):
            return False, f"unknown jog action {jog!r}"
        if jog.action is JogAction.BELT:
            speed = cfg.belt.speed_pct
            self.belt = {"forward": ConveyorOut(True, True, speed), "reverse": ConveyorOut(True, False, speed),
                         "stop": ConveyorOut()}[jog.value]
            return True, f"belt {jog.value}"
        if not 0 <= jog.robot < len(self.stations):
            return False, f"there is no robot {jog.robot + 1} along the line (it has {len(self.stations)})"
        st = self.stations[jog.robot]
        who = f"{st.name}'s " if self.several else ""
        if jog.action is JogAction.GRIPPER:
            g = st.open_gripper() if jog.value == "open" else GripperOut(GripperMode.CLOSE, 0.0, 10.0)
            if st.index == 0:
                self.jog_gripper = g
            else:
                st.jog_gripper = g
            return True, f"{who}gripper {jog.value}"
        if jog.action is JogAction.VALVE:
            if st.index == 0:
                self.jog_valve = jog.value == "on"
            else:
                st.jog_valve = jog.value == "on"
            return True, f"{who}valve {jog.value}"
        if jog.axis not in _JOG_AXES:
            return False, f"unknown jog axis {jog.axis!r}"
        if not math.isfinite(jog.delta) or abs(jog.delta) > _MAX_JOG_MM:
            return False, f"jog step must be within ±{_MAX_JOG_MM:g}"
        rb = st.robot_in(inp)
        if rb.health is not Health.OK:
            return False, f"{who}robot position unknown (not connected)"
        target = [rb.x, rb.y, rb.z, rb.r]
        target[_JOG_AXES[jog.axis]] += jog.delta
        return self._jog_move(cmd, RobotCommand(RobotOp.MOVE, st.seq + 1, *target, speed_pct=10.0, straight=True),
                              now, robot, st)

    def _jog_move(self, cmd: Command, move: RobotCommand, now: int, robot: list[RobotCommand],
                  st: Station | None = None) -> Verdict:
        st = st or self.stations[0]
        st.seq = move.seq
        self._robot_out(st, robot).append(move)
        self.pending_jogs.append(PendingJog(move.seq, cmd.seq, now + JOG_ANSWER_NS, st.index))
        return None, ""

    def _settle_jogs(self, inp: InputImage, now: int, events: list[Event]) -> None:
        """Answer the jog moves the robot driver has sent (acked_seq) or will not run (refusals)."""
        left = []
        for p in self.pending_jogs:
            r = self.stations[p.robot].robot_in(inp) if p.robot < len(self.stations) else inp.robot
            why = dict(r.refusals).get(p.robot_seq)
            if why is not None:  # before acked_seq: a later move's ack says nothing about this one
                self._answer(CommandKind.JOG, p.cmd_seq, False, f"robot refused the move: {why}", events)
            elif r.acked_seq >= p.robot_seq:
                self._answer(CommandKind.JOG, p.cmd_seq, True, "the robot took the move", events)
            elif now > p.deadline_ns:
                self._answer(CommandKind.JOG, p.cmd_seq, False, "the robot driver did not answer the move "
                             f"within {JOG_ANSWER_NS / 1e9:g} s (robot {r.health.name.lower()})", events)
            else:
                left.append(p)
        self.pending_jogs = left

    # -- outputs -------------------------------------------------------------------------------
    def _outputs(self, robot: tuple[RobotCommand, ...], events: tuple[Event, ...]) -> OutputImage:
        state = self.cell.current
        if state is CellState.RUN:
            gripper, valve = self.pick.gripper, self.pick.valve
        elif state is CellState.FAULT:
            gripper, valve = GripperOut(GripperMode.OPEN, self.cfg.tools.max_opening_mm, 0.0), False
        else:
            gripper, valve = self.jog_gripper, self.jog_valve
        lamps = _LAMPS[state]
        if self.several:
            return self._outputs_line(robot, events, gripper, valve, lamps)
        last = self._last_out
        # most scans change nothing: the same image again (building one is a tenth of a scan)
        if not robot and not events and not last.robot and not last.events and last.valve_on == valve \
                and last.lamps is lamps and last.gripper == gripper and last.conveyor == self.belt:
            return last
        self._last_out = OutputImage(robot=robot, gripper=gripper, valve_on=valve, conveyor=self.belt, lamps=lamps,
                                     events=events)
        return self._last_out


    def _outputs_line(self, robot: tuple[RobotCommand, ...], events: tuple[Event, ...], gripper: GripperOut,
                      valve: bool, lamps: Lamps) -> OutputImage:
        """The output image of a line of robots: the first's in its own fields, the others' in
        ``stations``."""
        state = self.cell.current
        tools = []
        for st in self.stations[1:]:
            if state is CellState.RUN and st.fault is None:
                tools.append((st.pick.gripper, st.pick.valve))
            elif state is CellState.RUN or state is CellState.FAULT or st.fault is not None:
                tools.append((st.open_gripper(), False))
            else:
                tools.append((st.jog_gripper, st.jog_valve))
        if self.stations[0].fault is not None and state is CellState.RUN:
            gripper, valve = self.stations[0].open_gripper(), False
        last = self._last_out
        moves = any(self._more_robot)
        # most scans change nothing: the same image again
        if not robot and not events and not moves and not last.robot and not last.events \
                and not any(o.robot for o in last.stations) and last.valve_on == valve and last.lamps is lamps \
                and last.gripper == gripper and last.conveyor == self.belt and len(last.stations) == len(tools) \
                and all(o.gripper == g and o.valve_on == v for o, (g, v) in zip(last.stations, tools)):
            return last
        more = tuple(StationOut(tuple(cmds), g, v) for cmds, (g, v) in zip(self._more_robot, tools))
        self._last_out = OutputImage(robot=robot, gripper=gripper, valve_on=valve, conveyor=self.belt, lamps=lamps,
                                     events=events, stations=more)
        return self._last_out


_LAMPS = {s: Lamps(green=s is CellState.RUN, amber=s not in (CellState.RUN, CellState.FAULT), red=s is CellState.FAULT)
          for s in CellState}


def _command_latency_ms(cfg: Config, device: str | None = None) -> float:
    rdev = cfg.devices.get(device) if device else cfg.device(RobotSpec)
    return 12.5 if not isinstance(rdev, RobotSpec) else rdev.command_latency_ms