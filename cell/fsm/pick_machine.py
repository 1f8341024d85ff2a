"""The pick state machine: one robot, one object at a time.

idle → approach (above the intercept point) → descend (tracking the belt) → grasp (tool per
recipe) → verify (finger position / vacuum) → lift (still held?) → place (over the bin) →
release → idle.  A failure on the way goes to ``retreat`` (tool open, back to travel height)
and ends the pick with its reason.  Every state has a deadline compared with the scan's
``now``; every exit has a reason that reaches the statistics through a ``pick.done`` event.

The transitions are a table (``_TABLE``) run by ``transitions``; each state has one handler
that commands the robot for the scan and fires the state's trigger when its guard holds, so a
trigger runs on a state change only, never every scan.  The robot queues moves (a later move
starts when the earlier one ends, corners blended; only HALT cancels), so no move is ever
re-aimed: each is planned to its end point and sent once, and the machine waits for it (the
robot acknowledged it, then stood at its end) before the next, unless it queues a planned
sequence on purpose (the descent and the trace along the belt; the lift and the bin move).
A job either follows the object itself (its ``track``: each move aimed at where the object
will be when the robot gets there, with :attr:`PickJob.move_time` and the command latency)
or carries a :class:`PickScript`, the reference
policy's moves (``cell.track.schedule.BaselinePolicy``): the approach, the descent and the grasp
are then the script's moves, one per state, each sent once on the script's tick and waited
for.  From the verify on, every job runs the same.

The machine is driven by :meth:`PickMachine.update`, called once per scan with the input
image; it returns what the robot and the tool should do.  It is pure: no I/O, no clock.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Protocol

from transitions import Machine

from cell.core.image import Event, GripperMode, GripperOut, InputImage, RobotCommand, RobotIn, RobotOp


class PickState(str, enum.Enum):
    IDLE = "idle"
    APPROACH = "approach"
    DESCEND = "descend"
    GRASP = "grasp"
    VERIFY = "verify"
    LIFT = "lift"
    PLACE = "place"
    RELEASE = "release"
    RETREAT = "retreat"


class PickResult(str, enum.Enum):
    OK = "ok"
    EMPTY_GRASP = "empty_grasp"  # fingers closed on nothing
    NO_VACUUM = "no_vacuum"  # vacuum never reached the weakest acceptable level
    DROPPED = "dropped"  # held after the grasp, lost during lift or transfer
    OUT_OF_WINDOW = "out_of_window"  # the object left the pick window before the grasp
    UNREACHABLE = "unreachable"  # the robot refused the move (workspace)
    TIMEOUT = "timeout"  # a state overran its deadline
    ABORTED = "aborted"  # stop, fault or e-stop during the pick


#: Flange (x, y) of the object to follow at a given time (ns) — from the belt tracker.
TrackFn = Callable[[int], tuple[float, float]]
Pose = tuple[float, float, float, float]
#: Seconds for a move p0 -> p1 at a speed fraction (0..1].
MoveTime = Callable[[Pose, Pose, float], float]


class ScriptMove(Protocol):
    """One move of a :class:`PickScript` (``cell.track.schedule.MoveSpec``): flange pose (mm,
    degrees), speed, straight line, and a HALT this long after it starts (None: no halt)."""

    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...
    @property
    def z(self) -> float: ...
    @property
    def r(self) -> float: ...
    @property
    def speed_pct(self) -> float: ...
    @property
    def straight(self) -> bool: ...
    @property
    def halt_after_s(self) -> float | None: ...
    @property
    def wait(self) -> bool: ...  # w1: the robot replies once the move has ended


class PickScript(Protocol):
    """Moves chosen outside the machine, one for each of the approach, the descent and the
    grasp: the machine sends each once, on a tick, and goes on at a later tick once the robot
    has reached it and stopped (the reference polled every 30 ms)."""

    def tick(self, now_ns: int) -> bool:
        """May the machine act in this scan?  Asked once in every scan of a scripted state."""
        ...

    def move(self, state: str, now_ns: int, robot: RobotIn) -> ScriptMove | None:
        """The move for ``state`` (``PickState`` value), the robot where it is now."""
        ...


@dataclass(frozen=True)
class PickJob:
    """Everything one pick needs, resolved from the target, its recipe and the calibration."""

    target_id: int
    category: str
    tool: str  # gripper | suction
    track: TrackFn  # flange xy over the object at time t (tool offset already applied)
    yaw_deg: float  # flange rotation for the grasp
    grasp_z: float  # flange z at the grasp
    travel_z: float  # flange z for travel over the belt and for the approach
    bin_xyz: tuple[float, float, float]  # flange position over the bin
    window_end_ns: int  # the object leaves the reach of the robot here
    opening_mm: float = 130.0
    force_n: float = 13.0
    close_ms: float = 300.0
    weakest_kpa: float = -60.0
    suction_timeout_ms: float = 600.0
    suction_dwell_ms: float = 200.0
    release_ms: float = 150.0
    speed_scale: float = 1.0
    # gripper: the robot-frame direction the fingers close along, and the object's width
    # between them: the fingers straddle it with (opening - width) / 2 to spare on each side,
    # so a tool this far off along that axis still grips (None / 0: not known)
    grip_axis_deg: float | None = None
    grip_width_mm: float = 0.0
    bin_name: str = ""
    bin_yaw_deg: float | None = None  # flange yaw over the bin (None: keep the grasp yaw)
    # Suction without depth sensing: the cup's height over an object is not known (a carton is
    # 25-75 mm tall), so the cup searches for it: from ``search_z`` (flange z) down towards
    # ``grasp_z`` at ``search_speed_pct`` with the valve on, and stops where the vacuum sensor
    # first says the cup touched a surface (``contact_kpa``), ``press_mm`` further into the
    # bellows.  None: go straight to ``grasp_z`` (a known height).
    search_z: float | None = None
    # the object enters the pick window at this time (0: already in it): the robot may wait
    # above the entry point, but it must not descend before ``descend_at_ns`` nor close on the
    # object before it is there
    descend_at_ns: int = 0
    track_from_ns: int = 0
    search_speed_pct: float = 6.0
    contact_kpa: float = -10.0
    press_mm: float = 2.0
    # the reference policy's moves for the approach, the descent and the grasp (no belt
    # tracking); None: the machine follows ``track``
    script: PickScript | None = None
    # the driver's workspace rule (x, y, z, r) -> allowed: a tracked target that drifts out of
    # it ends the pick as ``unreachable`` instead of sending a move the driver would refuse
    reachable: Callable[[float, float, float, float], bool] | None = None
    # seconds the robot takes for a move p0 -> p1 (x, y, z, r) at a speed fraction (0..1]: the
    # planner's move-time model; None: a rest-to-rest trapezoid at the reference limits
    move_time: MoveTime | None = None


@dataclass(frozen=True)
class PickTuning:
    travel_speed_pct: float = 100.0
    approach_speed_pct: float = 60.0
    reach_tol_mm: float = 1.0  # position error that counts as "arrived" (finger margin is ~1-3 mm)
    grasp_tol_mm: float = 2.0
    # fingers over the object may close with this share of their spare opening used up along
    # the closing axis, and this far off across it (the pads are ~20 mm wide)
    slack_share: float = 0.5
    across_tol_mm: float = 3.0
    state_timeout_ms: float = 4000.0
    empty_below_mm: float = 8.0  # finger opening below this = nothing between the fingers
    # once held, fingers this much narrower than at the grasp = the object came out (a slipping
    # object leaves the fingers closing on through the empty range only slowly)
    slip_mm: float = 3.0
    lift_check_ms: float = 60.0  # the lift runs this long before "still held" is judged
    # the bin move starts (blending into the lift) once the tool is this close below travel
    # height: the object has cleared its neighbours, and the path to the bins only climbs
    lift_clear_mm: float = 25.0
    # … and once it has risen this far from where it was held: a tall object (a 75 mm carton
    # under the cup) held near travel height would otherwise be dragged sideways over the belt
    # before it is off it.  The lift goes at least this high above the grasp.
    lift_min_mm: float = 40.0
    open_tol_mm: float = 1.0  # fingers this close to the grasp opening count as open
    yaw_tol_deg: float = 0.3  # flange yaw this close to the job's counts as there
    # a move sent in a scan reaches the robot this much later: the server's reply delay, plus
    # the wait for the one connection a poll may hold
    command_latency_ms: float = 12.5
    # the trace along the belt lasts the tool's dwell plus this: the grasp starts only once a
    # position sample shows the tool on the object (a poll every 25 ms, each 10 ms late)
    trace_extra_ms: float = 250.0


@dataclass
class PickOutcome:
    target_id: int
    category: str
    tool: str
    result: PickResult
    reason: str
    t_start_ns: int
    t_end_ns: int
    phases_ms: dict[str, float] = field(default_factory=dict)
    grasp_xyz: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    bin_name: str = ""
    # the tool acted on the object — fingers closed, or the valve opened over it (a cup
    # searching for a porous carton's surface never seals, yet it was an attempt)
    actuated: bool = False


_NS_PER_MS = 1e6
_NS_PER_S = 1e9
_GRIPPER = "gripper"
_WIDE_OPEN_MM = 130.0  # the fingers' full opening: after a failure, and for a suction job
_WIDE_OPEN = GripperOut(GripperMode.OPEN, _WIDE_OPEN_MM, 0.0)
# over the object at travel height this close (or the reach tolerance, if wider) is near enough
# to start down: the descent, tracking, takes up the rest
_ABOVE_TOL_MM = 8.0
# the object this far past the robot standing over where it was is still descended onto (the
# descent is a diagonal planned to its end); further, the robot moves over it again first
_CHASE_MM = 30.0
_BIN_YAW_TOL_DEG = 1.0  # flange yaw this close to the bin's counts as there
_MIN_SPEED_PCT, _MAX_SPEED_PCT = 1.0, 100.0
_MIN_SCRIPT_SPEED_PCT = 0.1  # the reference's trace along the belt runs below 1 %

_PICK_STATES = MappingProxyType({s.value: s for s in PickState})
_IDLE = PickState.IDLE.value
_RETREAT = PickState.RETREAT.value
_BUSY = tuple(s for s in PickState if s not in (PickState.IDLE, PickState.RETREAT))

_TABLE: tuple[tuple[str, PickState | tuple[PickState, ...], PickState, str | None], ...] = (
    # trigger     from                to                  on the way    guard (in the handler of "from")
    ("begin",     PickState.IDLE,     PickState.APPROACH, None),        # start(): a job
    ("arrived",   PickState.APPROACH, PickState.DESCEND,  None),        # over the object, tool open, its time
    ("touched",   PickState.DESCEND,  PickState.GRASP,    "_grip"),     # the tool is on the object
    ("actuated",  PickState.GRASP,    PickState.VERIFY,   None),        # closed / sealed, dwell over
    ("held",      PickState.VERIFY,   PickState.LIFT,     None),        # something in the tool
    ("lifted",    PickState.LIFT,     PickState.PLACE,    None),        # clear of the belt, still held
    ("over_bin",  PickState.PLACE,    PickState.RELEASE,  "_let_go"),   # over the bin, still held
    ("released",  PickState.RELEASE,  PickState.IDLE,     None),        # release time over
    ("fail",      _BUSY,              PickState.RETREAT,  "_open_wide"),  # any failure
    ("retreated", PickState.RETREAT,  PickState.IDLE,     None),        # at travel height (or stuck)
)

# what a scripted approach or descent fires once the robot has reached the script's move
_STEP_DONE = MappingProxyType({PickState.APPROACH.value: "arrived", PickState.DESCEND.value: "touched"})

_Handler = Callable[["PickMachine", InputImage, int], tuple[RobotCommand, ...]]


class PickMachine:
    state: str  # set by transitions

    def __init__(self, tuning: PickTuning):
        self.tuning = tuning
        self._latency_ns = int(tuning.command_latency_ms * _NS_PER_MS)
        self._timeout_ns = tuning.state_timeout_ms * _NS_PER_MS
        self._above_tol_mm = max(tuning.reach_tol_mm, _ABOVE_TOL_MM)
        self.job: PickJob | None = None
        self.entered_ns = 0
        self.started_ns = 0
        self.phases: dict[str, float] = {}
        self.failure: tuple[PickResult, str] | None = None
        self.outcome: PickOutcome | None = None  # set when a pick ends, cleared by the caller
        self._seq = 0
        self._refused_before: int | None = None
        self._blocked = ""  # set by _move when a move was held back (outside the workspace)
        self._handlers: Mapping[str, _Handler] = _TRACKED
        self._reset_pick()
        self._machine = Machine(model=self, states=[s.value for s in PickState],
                                initial=_IDLE, auto_transitions=False)
        for trig, src, dst, before in _TABLE:
            srcs = [s.value for s in src] if isinstance(src, tuple) else src.value
            self._machine.add_transition(trig, srcs, dst.value, before=before)

    def _reset_pick(self, job: PickJob | None = None) -> None:
        """The per-pick state, as a pick starts."""
        self._last_move: tuple[float, float, float, float] | None = None
        self._sent = ""  # the state whose script move was sent last
        self._sent_wait = False  # … as a w1 move (its reply says it ended)
        self._descent_sent = False  # the tracked descent's sequence went out
        self._ack_seen_ns = 0  # the scan that first saw every request sent acknowledged (0: not yet)
        self._halted = False  # the retreat's HALT went out
        self._halt_at_ns = 0  # a scripted move's HALT is due then (0: none)
        self._search_ns = 0  # when the suction search started (0: not searching)
        self._hold_z: float | None = None  # flange z where the search found the surface
        self._lift_z = 0.0  # flange z the lift goes to (see _lift_height)
        self._held_mm = 0.0  # finger opening when the grasp was verified
        self._grasp_xyz = (math.nan, math.nan, math.nan)
        self._actuated = False  # see PickOutcome.actuated
        self._with_fingers = job is not None and job.tool == _GRIPPER
        self._open = _WIDE_OPEN if job is None or not self._with_fingers \
            else GripperOut(GripperMode.OPEN, job.opening_mm, 0.0)  # the tool's open command
        self._gripper = self._open
        self._valve = False
        scale = 1.0 if job is None else job.speed_scale
        self._travel_pct = self.tuning.travel_speed_pct * scale
        self._approach_pct = self.tuning.approach_speed_pct * scale

    # -- public --------------------------------------------------------------------------
    @property
    def current(self) -> PickState:
        return _PICK_STATES[self.state]  # a lookup: Enum(value) costs µs, asked ~7 times a scan

    @property
    def busy(self) -> bool:
        return self.state != _IDLE

    @property
    def gripper(self) -> GripperOut:
        return self._gripper

    @property
    def valve(self) -> bool:
        return self._valve

    @property
    def seq(self) -> int:
        return self._seq

    def note_refusals(self, refused: int) -> None:
        """The driver's cumulative refusal count when the pick starts (to see new ones)."""
        self._refused_before = refused

    def start(self, job: PickJob, now_ns: int, seq: int) -> None:
        self.job = job
        self._seq = seq
        self.started_ns = now_ns
        self.phases = {}
        self.failure = None
        self._reset_pick(job)
        self._handlers = _TRACKED if job.script is None else _SCRIPTED
        self._enter("begin", now_ns)

    def abort(self, now_ns: int, reason: str) -> None:
        """Stop, fault or e-stop: end the pick now, tool released (the scan halts the robot)."""
        if self.busy and self.job is not None:
            self._finish(now_ns, PickResult.ABORTED, reason)
        self._machine.set_state(_IDLE)
        self._open_wide()

    def update(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """Advance one scan; returns the robot requests for this scan."""
        st = self.state
        if self.job is None or st == _IDLE:
            return ()
        if st != _RETREAT:
            refused = inp.robot.refused
            if self._refused_before is not None and refused > self._refused_before:
                self._refused_before = refused
                return self._fail(now_ns, PickResult.UNREACHABLE,
                                  "the robot driver refused a move outside the workspace")
            if now_ns - self.entered_ns > self._timeout_ns:
                return self._fail(now_ns, PickResult.TIMEOUT,
                                  f"{st} took longer than {self.tuning.state_timeout_ms:g} ms")
        self._blocked = ""
        cmds = self._handlers[st](self, inp, now_ns)
        if self._blocked and self.state == st:  # (a transition this scan already sent the robot on)
            return self._fail(now_ns, PickResult.UNREACHABLE,
                              f"{st}: the next move {self._blocked} is outside the workspace")
        return cmds

    # -- the states of a job that follows its object ------------------------------------
    def _approach(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """Over the object at travel height; ``arrived`` once the robot stands there with the
        tool open for the grasp, and not before the descent may start.  One move at a time,
        aimed where the object will be when the robot arrives; a robot that stands behind the
        object (it waited, or the estimate was off) gets the next such move."""
        job = self.job
        assert job is not None
        if now_ns > job.window_end_ns:
            return self._fail(now_ns, PickResult.OUT_OF_WINDOW, "the object left the pick window during the approach")
        rb = inp.robot
        if self._last_move is not None and not self._settled(rb, now_ns):
            return ()
        # standing where the last move was aimed, the object (which it was aimed at) moved on
        # by what the position's sampling and the wait cost: the descent, planned to its end,
        # takes that up; a robot further behind it (it waited) moves over it again first
        m = self._last_move
        x, y = job.track(rb.t_ns)
        if m is not None and _dist(rb.x, rb.y, rb.z, *m[:3]) < self._above_tol_mm \
                and math.hypot(m[0] - x, m[1] - y) < _CHASE_MM:
            if self._open_for_grasp(inp) and now_ns >= job.descend_at_ns:
                self._enter("arrived", now_ns)
            return ()
        end, _ = self._plan_to(self._from(rb), job.travel_z, self._travel_pct, now_ns)
        return self._send(((end, self._travel_pct, True),))

    def _descend(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """Down onto the moving object; ``touched`` once a position sample shows the tool at
        the grasp height over it.  Sent once, as a sequence: down to where the object will be
        when the tool gets there, then along the belt with it for the dwell (a cup without
        depth sensing searches for the surface instead: :meth:`_search`)."""
        job = self.job
        assert job is not None
        if now_ns > job.window_end_ns:
            return self._fail(now_ns, PickResult.OUT_OF_WINDOW, "the object left the pick window during the descent")
        if not self._with_fingers and job.search_z is not None:
            return self._search(inp, now_ns)
        t = self.tuning
        rb = inp.robot
        if not self._descent_sent:
            self._descent_sent = True
            down, t_on = self._plan_to(self._from(rb), job.grasp_z, self._approach_pct, now_ns)
            return self._send(self._trace(down, t_on, job.grasp_z, job.close_ms))
        tx, ty = job.track(rb.t_ns)
        if abs(rb.z - job.grasp_z) < t.grasp_tol_mm and self._over_object(rb.x - tx, rb.y - ty) \
                and rb.t_ns >= job.track_from_ns:
            self._enter("touched", now_ns, rb)
        elif rb.t_ns >= job.track_from_ns and self._settled(rb, now_ns):  # (early: it waits for the object)
            return self._fail(now_ns, PickResult.TIMEOUT,
                              f"the descent ended {math.hypot(rb.x - tx, rb.y - ty):.1f} mm off the object")
        return ()

    def _search(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """Suction descent by vacuum sensing (see ``PickJob.search_z``): sent once, as a
        sequence: over the object at the search height, then down at the search speed to
        where the object will be when the cup reaches the grasp height, valve open.  Where
        the vacuum says the cup met a surface, HALT, and the cup follows the belt there."""
        job = self.job
        assert job is not None and job.search_z is not None
        t = self.tuning
        rb = inp.robot
        if not self._search_ns:
            self._search_ns = now_ns
            self._valve = self._actuated = True
            over, t_over = self._plan_to(self._from(rb), job.search_z, self._travel_pct, now_ns)
            # down at the search speed, along the belt as fast as the belt goes
            down_s = self._move_s(over, (*over[:2], job.grasp_z, over[3]), job.search_speed_pct)
            return self._send(((over, self._travel_pct, True), self._follow(over, t_over, job.grasp_z, down_s)))
        if inp.vacuum.pressure_kpa <= job.contact_kpa and inp.vacuum.t_ns > self._search_ns:
            # the cup met a surface: stop there (a little into the bellows) and let it seal
            self._hold_z = max(job.grasp_z, rb.z - job.press_mm)
            self._enter("touched", now_ns, rb)
            t_on = now_ns + self._latency_ns
            hold = max(job.suction_dwell_ms, job.suction_timeout_ms)
            return (self._halt(),) + self._send(self._trace((*job.track(t_on), self._hold_z, job.yaw_deg), t_on,
                                                            self._hold_z, hold)[1:])
        if self._settled(rb, now_ns) and abs(rb.z - job.grasp_z) < t.grasp_tol_mm:
            return self._fail(now_ns, PickResult.NO_VACUUM,
                              f"no surface found: the cup searched down to z {job.grasp_z:.1f} "
                              f"(vacuum {inp.vacuum.pressure_kpa:.1f} kPa)")
        return ()

    def _grasp(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """On the object while the tool acts (the trace sent with the descent carries the tool
        along the belt); ``actuated`` once the fingers have closed for the close time, or the
        vacuum has held for the dwell (not within the timeout: no vacuum)."""
        job = self.job
        assert job is not None
        dwell = now_ns - self.entered_ns
        if self._with_fingers:
            if dwell >= job.close_ms * _NS_PER_MS and inp.gripper.t_ns >= self.entered_ns + int(job.close_ms * _NS_PER_MS) \
                    and not inp.gripper.moving:
                self._enter("actuated", now_ns)
        else:
            strong = inp.vacuum.pressure_kpa <= job.weakest_kpa and inp.vacuum.t_ns > self.entered_ns
            if strong and dwell >= job.suction_dwell_ms * _NS_PER_MS:
                self._enter("actuated", now_ns)
            elif dwell >= job.suction_timeout_ms * _NS_PER_MS:
                return self._fail(now_ns, PickResult.NO_VACUUM,
                                  f"vacuum reached only {inp.vacuum.pressure_kpa:.1f} kPa "
                                  f"(needs {job.weakest_kpa:g}) within {job.suction_timeout_ms:g} ms")
        return ()

    def _over_object(self, dx: float, dy: float) -> bool:
        """The tool this far (mm, robot frame) from over the object may grasp it: within the
        reach tolerance, or, for fingers whose closing axis and spare opening are known,
        within a share of that spare along the axis and the across tolerance across it (a
        1 mm rule fails a trace that runs a few ms off the belt's timing: 300 mm/s × 4 ms)."""
        job = self.job
        assert job is not None
        t = self.tuning
        if math.hypot(dx, dy) < t.reach_tol_mm:
            return True
        if job.grip_axis_deg is None or job.grip_width_mm <= 0.0:
            return False
        a = math.radians(job.grip_axis_deg)
        along = abs(dx * math.cos(a) + dy * math.sin(a))
        across = abs(-dx * math.sin(a) + dy * math.cos(a))
        spare = 0.5 * (job.opening_mm - job.grip_width_mm)
        return along < max(t.reach_tol_mm, t.slack_share * spare) and across < max(t.reach_tol_mm, t.across_tol_mm)

    # -- planning moves to their end points (tracked jobs) ---------------------------------
    def _from(self, rb: RobotIn) -> Pose:
        """Where the next move starts: the end of the last one sent (the robot stands there
        or will), else where the robot was sampled."""
        m = self._last_move
        return m if m is not None else (rb.x, rb.y, rb.z, rb.r)

    def _move_s(self, p0: Pose, p1: Pose, speed_pct: float) -> float:
        job = self.job
        assert job is not None
        k = max(_MIN_SPEED_PCT, min(_MAX_SPEED_PCT, speed_pct)) / 100.0
        return job.move_time(p0, p1, k) if job.move_time is not None else _trapezoid_s(p0, p1, k)

    def _plan_to(self, start: Pose, z: float, speed_pct: float, now_ns: int) -> tuple[Pose, int]:
        """The pose over the object at height ``z`` for a move from ``start`` sent now, and
        when the robot gets there: the move's end is where the object will be then (a fixed
        point: a few rounds of move time -> end point converge at belt speeds)."""
        job = self.job
        assert job is not None
        t_end = now_ns + self._latency_ns
        end = (*job.track(t_end), z, job.yaw_deg)
        for _ in range(4):
            t_end = now_ns + self._latency_ns + int(self._move_s(start, end, speed_pct) * _NS_PER_S)
            end = (*job.track(t_end), z, job.yaw_deg)
        return end, t_end

    def _trace(self, down: Pose, t_on_ns: int, z: float, dwell_ms: float) -> tuple[tuple[Pose, float, bool], ...]:
        """The descent to ``down`` (the object there at ``t_on_ns``) and the straight move along
        the belt after it that keeps the tool on the object for the dwell and the trace margin
        (shorter where the full trace would leave the workspace), at the belt's speed.  The
        trace starts from rest while the descent ends (the blend): the tool runs ahead of a
        rest-to-rest start by half its ramp, so the descent aims that much behind."""
        job = self.job
        assert job is not None
        extra = self.tuning.trace_extra_ms
        while extra >= 1.0 and job.reachable is not None \
                and not job.reachable(*job.track(t_on_ns + int((dwell_ms + extra) * _NS_PER_MS)), z, job.yaw_deg):
            extra *= 0.5
        t_end = t_on_ns + int((dwell_ms + extra) * _NS_PER_MS)
        end = (*job.track(t_end), z, job.yaw_deg)
        pct = self._pct_for(math.dist(down[:3], end[:3]) / ((t_end - t_on_ns) / _NS_PER_S))
        ramp_s = 2.0 * self._move_s(down, end, pct) - self._move_s(down, _beyond(down, end), pct)
        back = (*job.track(t_on_ns - int(0.5 * ramp_s * _NS_PER_S)), z, job.yaw_deg)
        return (back, self._approach_pct, True), (end, pct, True)

    def _pct_for(self, mm_s: float) -> float:
        """The speed percent at which the robot cruises at ``mm_s`` (from the move-time model:
        a move twice as long takes L / v longer)."""
        job = self.job
        cruise = getattr(job.move_time, "cruise_mm_s", None) if job is not None and job.move_time is not None \
            else (lambda k: 5000.0 * k)  # _trapezoid_s: reaches cruise over 1 m at every speed
        slow, fast = (cruise(_MIN_SPEED_PCT / 100.0), cruise(1.0)) if cruise is not None else (None, None)
        if slow is not None and fast is not None:
            # a trapezoid cruises at v_max × speed: the bisection below has this closed form
            # (the speed clamped to [1, 100] %: below 1 % every speed is as fast, the lowest one)
            if mm_s < slow:
                return _MIN_SCRIPT_SPEED_PCT
            return min(100.0 * mm_s / fast, _MAX_SPEED_PCT)
        p0, p1, p2 = (0.0, 0.0, 0.0, 0.0), (1000.0, 0.0, 0.0, 0.0), (2000.0, 0.0, 0.0, 0.0)
        lo, hi = _MIN_SCRIPT_SPEED_PCT, _MAX_SPEED_PCT
        for _ in range(24):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if 1000.0 / (self._move_s(p0, p2, mid) - self._move_s(p0, p1, mid)) < mm_s else (lo, mid)
        return hi

    def _follow(self, start: Pose, t_start_ns: int, z: float, duration_s: float) -> tuple[Pose, float, bool]:
        """A straight move from ``start`` (reached at ``t_start_ns``) that ends over the object
        at height ``z`` ``duration_s`` later: its end, and the speed at which it lasts that
        long (the belt's motion built in), straight."""
        job = self.job
        assert job is not None
        end = (*job.track(t_start_ns + int(duration_s * _NS_PER_S)), z, job.yaw_deg)
        lo, hi = _MIN_SCRIPT_SPEED_PCT, _MAX_SPEED_PCT  # the move time falls with the speed: bisect
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self._move_s(start, end, mid) > duration_s else (lo, mid)
        return end, hi, True

    def _send(self, moves: tuple[tuple[Pose, float, bool], ...]) -> tuple[RobotCommand, ...]:
        """Moves sent once each, in order (a sequence queues on the robot by design)."""
        cmds = []
        for (x, y, z, r), speed, straight in moves:
            if self._outside(x, y, z, r):
                return ()
            self._seq += 1
            cmds.append(RobotCommand(RobotOp.MOVE, self._seq, x, y, z, r, straight=straight,
                                     speed_pct=max(_MIN_SCRIPT_SPEED_PCT, min(_MAX_SPEED_PCT, speed))))
        if cmds:
            self._last_move = moves[-1][0]
            self._ack_seen_ns = 0
        return tuple(cmds)

    def _halt(self) -> RobotCommand:
        self._seq += 1
        self._ack_seen_ns = 0
        return RobotCommand(RobotOp.HALT, self._seq)

    def _settled(self, rb: RobotIn, now_ns: int) -> bool:
        """Every request sent has been taken by the robot, and a position sampled after that
        was seen shows it standing (a move queued and not started yet reads as standing only
        in a sample from before it arrived)."""
        if rb.acked_seq < self._seq:
            return False
        if not self._ack_seen_ns:
            self._ack_seen_ns = now_ns
            return False
        return rb.t_ns > self._ack_seen_ns and not rb.moving

    # -- the states every job runs the same --------------------------------------------------
    def _verify(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """Something in the tool: ``held``, and the lift starts; else the grasp failed."""
        job = self.job
        assert job is not None
        if not self._holding(inp):
            if self._with_fingers:
                return self._fail(now_ns, PickResult.EMPTY_GRASP,
                                  f"fingers closed to {inp.gripper.position_mm:.1f} mm: nothing between them")
            return self._fail(now_ns, PickResult.NO_VACUUM, f"vacuum lost: {inp.vacuum.pressure_kpa:.1f} kPa")
        rb = inp.robot
        self._enter("held", now_ns)
        self._held_mm = inp.gripper.position_mm
        if job.script is not None:  # the script's HALT ended its trace: up from where it stopped
            self._lift_z = self._lift_height(rb.x, rb.y, rb.z)
            return self._move(rb.x, rb.y, self._lift_z, job.yaw_deg, self._travel_pct)
        # the trace still carries the tool along the belt: HALT it, then up from where the
        # tool is when the halt arrives (with the object, by then)
        x, y = job.track(now_ns + self._latency_ns)
        self._lift_z = self._lift_height(x, y, rb.z)
        return (self._halt(),) + self._move(x, y, self._lift_z, job.yaw_deg, self._travel_pct)

    def _lift(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """Straight up; ``lifted`` once clear of the belt and the lift check time is over,
        if the object is still held."""
        job = self.job
        assert job is not None
        t = self.tuning
        rb = inp.robot
        lz = self._lift_z
        m = self._last_move
        cmds = self._move(m[0] if m else rb.x, m[1] if m else rb.y, lz, job.yaw_deg, self._travel_pct)
        if rb.z >= lz - t.lift_clear_mm and now_ns - self.entered_ns >= t.lift_check_ms * _NS_PER_MS:
            if not self._holding(inp):
                return self._fail(now_ns, PickResult.DROPPED, "object lost during the lift")
            self._enter("lifted", now_ns)
        return cmds

    def _place(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """To the bin; ``over_bin`` once there (yaw too), if the object is still held."""
        job = self.job
        assert job is not None
        rb = inp.robot
        bx, by, bz = job.bin_xyz
        br = job.yaw_deg if job.bin_yaw_deg is None else job.bin_yaw_deg
        cmds = self._move(bx, by, bz, br, self._travel_pct)
        if _dist(rb.x, rb.y, rb.z, bx, by, bz) < self.tuning.reach_tol_mm \
                and abs(_wrap180(rb.r - br)) < _BIN_YAW_TOL_DEG:
            if not self._holding(inp):
                return self._fail(now_ns, PickResult.DROPPED, "object lost on the way to the bin")
            self._enter("over_bin", now_ns)
        return cmds

    def _release(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """The tool opened over the bin; ``released`` after the release time: the pick is done."""
        job = self.job
        assert job is not None
        if now_ns - self.entered_ns >= job.release_ms * _NS_PER_MS:
            self._enter("released", now_ns)
            self._finish(now_ns, PickResult.OK, "placed in bin")
        return ()

    def _retreat(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """Up to travel height, tool open; ``retreated`` there, after the state timeout, or at
        once if the move is outside the workspace (it stays; the next approach moves it)."""
        job = self.job
        assert job is not None and self.failure is not None
        rb = inp.robot
        cmds: tuple[RobotCommand, ...] = ()
        if not self._halted:  # whatever is queued (a trace, a search) stops: up from there
            self._halted = True
            self._last_move = None
            cmds = (self._halt(),)
        m = self._last_move
        cmds += self._move(rb.x if m is None else m[0], rb.y if m is None else m[1], job.travel_z, job.yaw_deg,
                           self._travel_pct)
        if self._blocked or abs(rb.z - job.travel_z) < self.tuning.reach_tol_mm \
                or now_ns - self.entered_ns > self._timeout_ns:
            self._enter("retreated", now_ns)
            self._finish(now_ns, *self.failure)
        return cmds

    # -- the states of a scripted job (PickJob.script) -------------------------------------
    def _scripted_move(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """Approach or descent: on a tick, send the script's move for the state; once the
        robot has reached it, go on and send the next state's.  A w1 move has ended when the
        robot's reply to it is in (the reference then sends the next move at once, in the same
        pass of its loop); a w0 move when, on a later tick, a position shows the robot there."""
        job = self.job
        assert job is not None and job.script is not None
        tick = job.script.tick(now_ns)  # every scan: the script counts its ticks in scans
        st = self.state
        rb = inp.robot
        if self._sent != st:
            return self._send_script_move(inp, now_ns) if tick else ()
        done = rb.acked_seq >= self._seq if self._sent_wait else tick and self._at_script_move(rb)
        if done:
            self._enter(_STEP_DONE[st], now_ns, rb)
            return self._send_script_move(inp, now_ns)
        return ()

    def _scripted_grasp(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """The script's grasp move runs while the tool acts, HALTed when the move says;
        ``actuated`` on a tick once the close time (or suction dwell) is over and it halted."""
        job = self.job
        assert job is not None and job.script is not None
        job.script.tick(now_ns)  # every scan: the script counts its ticks in scans
        cmds: tuple[RobotCommand, ...] = ()
        if self._halt_at_ns and now_ns >= self._halt_at_ns:
            self._halt_at_ns = 0
            cmds = (self._halt(),)
        dwell = job.close_ms if self._with_fingers else job.suction_dwell_ms
        # the HALT reaches the robot a reply delay later: the lift starts from where it stood
        # still, not from a position sampled while the trace still ran
        still = self._settled(inp.robot, now_ns)  # every scan: it notes when the ack was first seen
        # (no tick: the reference reads the position and lifts right after its HALT)
        if now_ns - self.entered_ns >= dwell * _NS_PER_MS and not self._halt_at_ns and still:
            self._last_move = None  # lift from wherever the halt left the robot
            self._enter("actuated", now_ns)
        return cmds

    def _send_script_move(self, inp: InputImage, now_ns: int) -> tuple[RobotCommand, ...]:
        """The script's move for the current state, sent as it is (no rounding, no repeat)."""
        job = self.job
        assert job is not None and job.script is not None
        st = self.state
        rb = inp.robot
        if self._sent_wait and self._last_move is not None:
            # a w1 move's reply says the robot stands at its end; polls wait behind a w1 move
            # on the one connection, so the last position sample may be from before it ended
            rb = replace(rb, x=self._last_move[0], y=self._last_move[1], z=self._last_move[2], r=self._last_move[3])
        spec = job.script.move(st, now_ns, rb)
        self._sent = st
        self._sent_wait = spec is not None and bool(spec.wait)
        if spec is None or self._outside(spec.x, spec.y, spec.z, spec.r):
            return ()
        self._last_move = (spec.x, spec.y, spec.z, spec.r)
        self._seq += 1
        halt = spec.halt_after_s
        self._halt_at_ns = now_ns + int(halt * _NS_PER_S) if halt else 0
        return (RobotCommand(RobotOp.MOVE, self._seq, spec.x, spec.y, spec.z, spec.r,
                             speed_pct=max(_MIN_SCRIPT_SPEED_PCT, min(_MAX_SPEED_PCT, spec.speed_pct)),
                             straight=bool(spec.straight), wait=self._sent_wait),)

    def _at_script_move(self, rb: RobotIn) -> bool:
        m = self._last_move
        return m is not None and not rb.moving \
            and _dist(rb.x, rb.y, rb.z, m[0], m[1], m[2]) < self.tuning.reach_tol_mm

    # -- guards and actions --------------------------------------------------------------
    def _open_for_grasp(self, inp: InputImage) -> bool:
        """The fingers are at the grasp opening and still: after a failed grasp they re-open
        from ~0 mm, after a wide object they narrow, and a finger still moving when it
        reaches the objects lands on one.  (A cup is always ready.)"""
        job = self.job
        assert job is not None
        return not self._with_fingers or (inp.gripper.position_mm >= job.opening_mm - self.tuning.open_tol_mm
                                          and not inp.gripper.moving)

    def _holding(self, inp: InputImage) -> bool:
        job = self.job
        assert job is not None
        if self._with_fingers:
            pos = inp.gripper.position_mm
            return pos > self.tuning.empty_below_mm and pos >= self._held_mm - self.tuning.slip_mm
        return inp.vacuum.pressure_kpa <= job.weakest_kpa

    def _lift_height(self, x: float, y: float, z_held: float) -> float:
        """Flange z the lift goes to: travel height, or ``lift_min_mm`` above where the
        object was held if that is higher (and reachable)."""
        job = self.job
        assert job is not None
        z = max(job.travel_z, z_held + self.tuning.lift_min_mm)
        if z > job.travel_z and job.reachable is not None and not job.reachable(x, y, z, job.yaw_deg):
            return job.travel_z
        return z

    def _grip(self, rb: RobotIn) -> None:
        """On ``touched``: the fingers close, or the valve opens, where the robot is now."""
        job = self.job
        assert job is not None
        self._grasp_xyz = (rb.x, rb.y, rb.z)
        if self._with_fingers:
            self._gripper = GripperOut(GripperMode.CLOSE, 0.0, job.force_n)
        else:
            self._valve = True
        self._actuated = True

    def _let_go(self) -> None:
        """On ``over_bin``: the tool opens (the fingers to the job's opening)."""
        self._gripper = self._open
        self._valve = False

    def _open_wide(self) -> None:
        self._gripper = _WIDE_OPEN
        self._valve = False

    # -- internals -----------------------------------------------------------------------
    def _enter(self, trigger: str, now_ns: int, *args: object) -> None:
        """Fire ``trigger`` (``args`` go to its callbacks), the time in the state left noted."""
        prev = self.state
        if prev != _IDLE:
            self.phases[prev] = self.phases.get(prev, 0.0) + (now_ns - self.entered_ns) / _NS_PER_MS
        getattr(self, trigger)(*args)
        self.entered_ns = now_ns

    def _move(self, x: float, y: float, z: float, r: float, speed: float) -> tuple[RobotCommand, ...]:
        target = (round(x, 2), round(y, 2), round(z, 2), round(r, 2))
        if target == self._last_move:
            return ()
        if self._outside(*target):
            return ()
        self._last_move = target
        self._seq += 1
        return (RobotCommand(RobotOp.MOVE, self._seq, *target,
                             speed_pct=max(_MIN_SPEED_PCT, min(_MAX_SPEED_PCT, speed))),)

    def _outside(self, x: float, y: float, z: float, r: float) -> bool:
        """True (and the move noted in ``_blocked``) if the job's workspace rule refuses it."""
        job = self.job
        if job is None or job.reachable is None or job.reachable(x, y, z, r):
            return False
        self._blocked = f"({x:.1f}, {y:.1f}, {z:.1f}, r {r:.1f})"
        return True

    def _fail(self, now_ns: int, result: PickResult, reason: str) -> tuple[RobotCommand, ...]:
        self.failure = (result, reason)
        self._enter("fail", now_ns)
        return ()

    def _finish(self, now_ns: int, result: PickResult, reason: str) -> None:
        job = self.job
        assert job is not None
        self.outcome = PickOutcome(job.target_id, job.category, job.tool, result, reason, self.started_ns,
                                   now_ns, dict(self.phases), self._grasp_xyz, job.bin_name,
                                   self._actuated)
        self.job = None if result is not PickResult.ABORTED else self.job


# one handler per state (idle has none: update returns before it)
_TRACKED: Mapping[str, _Handler] = MappingProxyType({
    PickState.APPROACH.value: PickMachine._approach,
    PickState.DESCEND.value: PickMachine._descend,
    PickState.GRASP.value: PickMachine._grasp,
    PickState.VERIFY.value: PickMachine._verify,
    PickState.LIFT.value: PickMachine._lift,
    PickState.PLACE.value: PickMachine._place,
    PickState.RELEASE.value: PickMachine._release,
    PickState.RETREAT.value: PickMachine._retreat,
})
_SCRIPTED: Mapping[str, _Handler] = MappingProxyType({
    **_TRACKED,
    PickState.APPROACH.value: PickMachine._scripted_move,
    PickState.DESCEND.value: PickMachine._scripted_move,
    PickState.GRASP.value: PickMachine._scripted_grasp,
})


def outcome_event(o: PickOutcome) -> Event:
    return Event("pick.done", (
        ("target", o.target_id), ("category", o.category), ("tool", o.tool), ("result", o.result.value),
        ("reason", o.reason), ("t_start_ns", o.t_start_ns), ("t_end_ns", o.t_end_ns),
        ("phases_ms", tuple(sorted(o.phases_ms.items()))), ("grasp_xyz", o.grasp_xyz), ("bin", o.bin_name),
        ("actuated", o.actuated)))


def _trapezoid_s(p0: Pose, p1: Pose, k: float, v_mm_s: float = 5000.0, a_mm_s2: float = 50000.0) -> float:
    """Rest-to-rest straight move time at the reference robot's rated limits (no model given)."""
    d = math.dist(p0[:3], p1[:3])
    v = v_mm_s * k
    return d / v + v / a_mm_s2 if d * a_mm_s2 >= v * v else 2.0 * math.sqrt(d / a_mm_s2)


def _beyond(p0: Pose, p1: Pose) -> Pose:
    """The point as far past ``p1`` as ``p1`` is from ``p0`` (a move twice as long)."""
    return (2 * p1[0] - p0[0], 2 * p1[1] - p0[1], 2 * p1[2] - p0[2], p1[3])


def _wrap180(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _dist(ax: float, ay: float, az: float, bx: float, by: float, bz: float) -> float:
    return math.sqrt((ax - bx) ** 2 + (ay - by) ** 2 + (az - bz) ** 2)
