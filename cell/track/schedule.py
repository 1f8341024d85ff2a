"""Pick scheduling: which target next, where and when the robot meets it, and what to command.

Two policies behind one interface (the pick state machine drives either):

- ``choose(now_ns, robot, targets, belt) -> PickPlan | None``
- ``move_for(plan, stage, now_ns, belt, robot=None) -> MoveSpec | None``: the flange move for a
  stage (APPROACH, DESCEND, GRASP, LIFT).  The pick machine takes the baseline's from it (its
  script); an intercept plan (``plan.stream``) is followed by the machine itself, each move
  planned to its end from ``track_fn`` -- its ``move_for`` serves the benches and the tests.
- ``should_abandon(plan, now_ns, belt) -> str | None``
- ``tick_ok(now_ns) -> bool``: the baseline acts only on 30 ms ticks (the reference's polling).
- ``script(plan, belt) -> ReferenceScript | None``: the moves the pick machine sends for the
  approach, the descent and the grasp, one each, waited for (None: it tracks the object).

:class:`InterceptPolicy` (default) ranks targets in or approaching the pick window by recipe
priority, then earliest deadline, and solves the intercept with the move-time model.
:class:`BaselinePolicy` is the reference control policy of hardware.md, step by step.
Everything is pure: ``now_ns`` is the scan's measured time, the belt is the tracker.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace
from typing import Any, Callable, Iterable, Mapping, Sequence

from cell.kin.search import find_edge
from cell.track.belt import BeltTracker
from cell.track.frame import BeltMap
from cell.track.movetime import MoveTimeModel, default_move_time
from cell.track.params import RecipeView, ToolGeometry, TrackParams
from cell.track.targets import Target, TargetState
from cell.track.tools import (
                              GRIPPER, ToolChoice, choose_tool, gripper_yaw, suction_yaw, tool_offset,
                              )

_INF = float("inf")


class Stage(enum.StrEnum):
    APPROACH = "approach"
    DESCEND = "descend"
    GRASP = "grasp"
    LIFT = "lift"


@dataclass(frozen=True, slots=True)
class MoveSpec:
    """One flange move in the robot frame (mm, degrees) as the pick machine should send it."""

    x: float
    y: float
    z: float
    r: float
    speed_pct: float
    wait: bool = False  # the reference waits for a move to finish (w1)
    straight: bool = True  # the reference server's default (ace.cs), which its client never changes
    halt_after_s: float | None = None  # baseline trace: HALT this long after the move starts


@dataclass(frozen=True, slots=True)
class PickPlan:
    policy: str
    target_id: int
    label: str
    choice: ToolChoice
    t_plan_ns: int
    t_descend_ns: int  # start the descent (intercept: so the tool meets the object on time)
    t_intercept_ns: int  # tool point meets the object (estimate for the baseline)
    t_grasp_end_ns: int  # end of the close / suction dwell
    deadline_ns: int  # the object reaches the last point a grasp may end
    intercept: tuple[float, float, float]  # tool point, robot frame, at t_intercept
    flange: tuple[float, float, float, float]  # flange pose at t_intercept
    approach: tuple[float, float, float, float]  # flange pose above it
    wait_s: float  # idle time at the approach point (pre-positioned ahead of the object)
    t_window_ns: int  # the object crosses the upstream line (now, if it already has)
    # what track_point needs: the object is (bx0 + s(t), by) in belt coordinates
    bx0: float
    by: float
    pick_dz: float  # tool point above the belt plane (robot z)
    r_deg: float
    offset: tuple[float, float, float]  # tool point minus flange, robot frame
    s_ref: float  # belt position at t_plan (mm)
    v_mm_s: float  # belt speed at t_plan
    lead_ns: int  # robot lag: stream where the object will be this much later
    belt_map: BeltMap
    stream: bool  # True: the pick machine follows the object (track_fn); False: the reference's script
    halt_after_close: bool  # baseline: HALT the trace move after the close time
    reasons: tuple[str, ...] = ()
    # the tool must be on the object by this time for the whole grasp to stay reachable
    # (the workspace edge may come before the downstream line); 0 = no limit known
    t_last_start_ns: int = 0


def _xyzr(robot: Any) -> tuple[float, float, float, float]:
    if isinstance(robot, Sequence):
        return (float(robot[0]), float(robot[1]), float(robot[2]),
                float(robot[3]) if len(robot) > 3 else 0.0)
    return float(robot.x), float(robot.y), float(robot.z), float(getattr(robot, "r", 0.0))


def track_point(plan: PickPlan, now_ns: int, belt: BeltTracker | None = None,
                z: float | None = None, at_ns: int | None = None
                ) -> tuple[float, float, float, float]:
    """Flange pose that keeps the tool on the moving object.

    Uses the measured belt (``belt``) if given, else the plan's belt speed.  The pose is where
    the object will be ``plan.lead_ns`` after ``now_ns`` (or at ``at_ns``), so the robot's
    command lag does not leave the tool behind.  ``z`` overrides the flange z (default: pick z).
    """
    t = now_ns + plan.lead_ns if at_ns is None else at_ns
    if belt is not None:
        s = belt.position_at(t)
    else:
        s = plan.s_ref + plan.v_mm_s * (t - plan.t_plan_ns) * 1e-9
    x, y, zz = plan.belt_map.robot(plan.bx0 + s, plan.by)
    ox, oy, oz = plan.offset
    return x - ox, y - oy, (zz + plan.pick_dz - oz) if z is None else z, plan.r_deg


class _PolicyBase:
    name = "?"

    def __init__(
        self,
        params: TrackParams,
        recipes: Mapping[str, RecipeView],
        belt_map: BeltMap,
        tools: ToolGeometry = ToolGeometry(),
        move_time: MoveTimeModel | None = None,
        *,
        in_workspace: Callable[..., bool],
    ) -> None:
        self.params = params
        self.book = recipes  # label → recipe (see params.recipe_book)
        self.map = belt_map
        self.tools = tools
        self.move_time = default_move_time() if move_time is None else move_time
        # (x, y, z[, r]) -> allowed: the configured workspace (the driver's rules), never a default
        self.in_workspace = in_workspace
        self.rejects: dict[str, int] = {}  # why candidates were passed over (cumulative)
        # planning outside the scan collects what it finds here, for the step to apply
        # (target id or -1, why, a rejection); None: applied at once (planning inside the step)
        self.notes: list[tuple[int, str, bool]] | None = None
        lim = getattr(self.move_time, "limits", None)
        self.accel = float(getattr(self.move_time, "a_max", None)
                           or getattr(lim, "a_max", None) or 50000.0)

    def _reject(self, why: str, t: Target | None = None) -> None:
        if self.notes is not None:
            self.notes.append((t.id if t is not None else -1, why, True))
            return
        self.rejects[why] = self.rejects.get(why, 0) + 1
        if t is not None:
            t.reason = why  # the table's "passed" record says why it was last passed over

    def _note(self, t: Target, why: str) -> None:
        if self.notes is not None:
            self.notes.append((t.id, why, False))
        else:
            t.reason = why

    def apply_notes(self, notes: Iterable[tuple[int, str, bool]], table: Any) -> None:
        """What planning outside the scan found, applied in the step (the same effects)."""
        for tid, why, rejected in notes:
            if rejected:
                self.rejects[why] = self.rejects.get(why, 0) + 1
            t = table.get(tid) if tid >= 0 else None
            if t is not None:
                t.reason = why

    def tick_ok(self, now_ns: int) -> bool:
        return True

    def script(self, plan: PickPlan, belt: BeltTracker | None) -> ReferenceScript | None:
        """The moves the pick machine is to send for ``plan``; None: it tracks the object
        itself (``pick_job_kwargs``' ``track``), re-aiming every scan."""
        return None

    def _tool(self, t: Target) -> ToolChoice | None:
        choice, why = choose_tool(t, self.book, self.params, self.tools, self.map)
        self._note(t, why)  # "" when it may be picked: a stale reason must not outlive it
        if choice is None:
            self._reject(why)
        return choice

    def _lead_ns(self, v: float) -> int:
        # a robot re-planning to rest at each streamed target trails a moving one by about
        # its stopping distance, v²/2a, i.e. v/2a in time; plus the command latency
        return int((self.params.command_lead_s + abs(v) / (2.0 * self.accel)) * 1e9)

    def _flange_at(self, plan: PickPlan, at_ns: int, belt: BeltTracker | None,
                   dz: float = 0.0) -> tuple[float, float, float, float]:
        x, y, z, r = track_point(plan, 0, belt, at_ns=at_ns)
        return x, y, z + dz, r

    def _build(self, t: Target, choice: ToolChoice, now_ns: int, s_now: float, v: float,
               tau: float, desc_s: float, r: float, offset: tuple[float, float, float],
               stream: bool, halt: bool, wait_s: float, reasons: tuple[str, ...],
               approach: tuple[float, float, float, float] | None = None) -> PickPlan:
        p = self.params
        bx_i = t.bx0 + s_now + v * tau
        x, y, z = self.map.robot(bx_i, t.by)
        z += choice.pick_height_mm
        ox, oy, oz = offset
        flange = (x - ox, y - oy, z - oz, r)
        if approach is None:
            approach = (flange[0], flange[1], flange[2] + p.approach_height_mm, r)
        down = p.downstream_mm - p.downstream_margin_mm
        dl = now_ns + int((down - t.bx0 - s_now) / v * 1e9) if v > 1e-6 else now_ns + (1 << 62)
        t_i = now_ns + int(tau * 1e9)
        bxn = t.bx0 + s_now
        up = p.upstream_mm + p.upstream_margin_mm
        t_win = now_ns + int((up - bxn) / v * 1e9) if (bxn < up and v > 1e-6) else now_ns
        return PickPlan(
            policy=self.name, target_id=t.id, label=t.label, choice=choice, t_plan_ns=now_ns,
            t_descend_ns=t_i - int(desc_s * 1e9), t_intercept_ns=t_i,
            t_grasp_end_ns=t_i + int(choice.dwell_s * 1e9), deadline_ns=dl,
            intercept=(x, y, z), flange=flange, approach=approach, wait_s=wait_s,
            t_window_ns=min(t_win, t_i), bx0=t.bx0,
            by=t.by, pick_dz=choice.pick_height_mm, r_deg=r, offset=offset, s_ref=s_now,
            v_mm_s=v, lead_ns=self._lead_ns(v), belt_map=self.map, stream=stream,
            halt_after_close=halt, reasons=reasons,
        )


class InterceptPolicy(_PolicyBase):
    """Priority, then earliest deadline; solve where and when the robot meets each object."""

    name = "intercept"

    def __init__(self, *args: Any, horizon_s: float = 4.0, iterations: int = 4,
                 max_candidates: int = 16, max_wait_s: float = 0.15, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.max_wait_s = max_wait_s  # plans idling longer yield to any that do not
        self.search_s = 0.3  # the suction cup's vacuum-sensing search (pick machine, ~6 %)
        self.finger_mm = 8.0  # finger half-thickness plus what a neighbour must leave free
        self.clear_mm = 4.0  # a finger this far outside a neighbour's outline is clear
        self.blocked_budget = 4  # candidates still tried once one was found finger-blocked
        self.max_candidates = max_candidates  # intercepts solved per call at most
        self.horizon_s = horizon_s  # ignore targets that reach the window later than this
        self.iterations = iterations

    def choose(self, now_ns: int, robot: Any, targets: Iterable[Target], belt: BeltTracker,
               exclude: Iterable[int] = ()) -> PickPlan | None:
        p = self.params
        if not belt.ready or belt.stale(now_ns):
            self._reject("belt_stale")  # no encoder: nowhere to aim
            return None
        if not isinstance(targets, (list, tuple)):
            targets = list(targets)  # walked twice (candidates, then their neighbours)
        s_now = belt.position_at(now_ns)
        v = belt.velocity
        up = p.upstream_mm + p.upstream_margin_mm
        down = p.downstream_mm - p.downstream_margin_mm
        far = up - (v * self.horizon_s if v > 0.0 else 0.0)
        book = self.book
        ranked: list[tuple[int, float, int, Target]] = []
        queued = TargetState.QUEUED
        lo = far - s_now  # compare bx0 directly: bx = bx0 + s_now
        hi = down - s_now
        moving = v > 1e-6
        inv_v = 1.0 / v if moving else 0.0
        for t in targets:
            if t.state is not queued:
                continue
            bx0 = t.bx0
            if bx0 > hi or bx0 < lo or (exclude and t.id in exclude):
                continue
            rec = book.get(t.label)
            prio = rec.priority if rec is not None else -1000
            dl = (hi - bx0) * inv_v if moving else bx0 - hi  # stopped: farthest along first
            ranked.append((-prio, dl, t.id, t))
        if not ranked:
            return None
        ranked.sort()
        q = _xyzr(robot)
        budget = self.max_candidates
        waiting: PickPlan | None = None
        blocked: PickPlan | None = None

        seen = 0  # ranked targets looked at in this call

        def final(plan: PickPlan | None) -> PickPlan | None:
            # those not looked at: others came first (priority, deadline, the budget); a
            # target that passes unpicked for that reason says so in its statistics record
            for _, _, _, o in ranked[seen:]:
                if not o.reason:
                    self._note(o, "outranked")
            # the chosen plan only: how late its grasp may still start (a walk along the belt)
            return None if plan is None else self._with_last_start(plan, down)

        for _, _, _, t in ranked:
            budget -= 1
            if budget < 0:  # bounded time per call: the rest waits for the next call
                self._reject("budget")
                break
            seen += 1
            choice = self._tool(t)
            if choice is None:
                continue
            clear = True
            grip = choice.tool == GRIPPER
            round_ = grip and t.length_mm <= self.tools.round_ratio * t.width_mm
            if round_:  # its closing axis may turn, which changes the intercept's yaw
                choice, clear = self._clear_axis(t, choice, targets)  # type: ignore[arg-type]
            plan = self._intercept(t, choice, now_ns, s_now, v, q, up, down)
            if plan is None:
                continue
            if grip and not round_:  # only a feasible plan's fingers are worth checking
                clear = self._clear_axis(t, choice, targets)[1]  # type: ignore[arg-type]
            if not clear:
                # a finger would come down on a touching neighbour: pick something else first
                # (often that neighbour, which frees this one); this one only if nothing else
                self._reject("finger_blocked", t)
                if blocked is None:
                    blocked = plan
                    budget = min(budget, self.blocked_budget)  # bounded: the blocked one waits
                continue
            if plan.wait_s <= self.max_wait_s:
                return final(plan)
            # a target still upstream of the window would leave the robot idle: take it only
            # if nothing can be picked meanwhile (then it is the pre-positioned next one)
            if waiting is None:
                waiting = plan
        if blocked is not None and (waiting is None or blocked.wait_s <= self.max_wait_s):
            return final(blocked)
        return final(waiting)

    def _clear_axis(self, t: Target, choice: ToolChoice, targets: Iterable[Target]
                    ) -> tuple[ToolChoice, bool]:
        """Whether both fingers land clear of touching neighbours, and for a round object
        (fruit), which may be gripped along any axis, the closing axis where they do.  The
        opening follows the object's measured extent along the new axis (10 % margin)."""
        w, ln = t.width_mm, t.length_mm
        near = [o for o in targets if o is not t and abs(o.bx0 - t.bx0) < 250.0 and abs(o.by - t.by) < 250.0]
        if not near or w <= 0.0:
            return choice, True
        tools = self.tools
        rotatable = ln <= tools.round_ratio * w
        margin = min(max(self.book[t.label].opening_margin if t.label in self.book else tools.max_margin,
                         0.0), tools.max_margin)

        def extent(a: float) -> float:
            """Extent along direction ``a`` (rad, F_B): a round object's diameter, else the
            ellipse's."""
            if rotatable:
                return ln
            d = a - t.angle_b
            return math.hypot(w * math.cos(d), ln * math.sin(d))

        # per neighbour: its box axes, and a lower bound on how far outside its box a finger
        # can be: a point at distance ≥ D − half from the box centre (D: centre distance) is
        # at least (D − half)/√2 − max(w, l)/2 outside it.  Sorted by that bound, the scan
        # below stops at the first neighbour that cannot beat the nearest found.
        r_half = math.sqrt(0.5)
        hood = sorted(((math.hypot(o.bx0 - t.bx0, o.by - t.by) * r_half
                        - max(o.width_mm, o.length_mm) / 2.0, math.cos(o.angle_b),
                        math.sin(o.angle_b), o.bx0 - t.bx0, o.by - t.by,
                        o.width_mm / 2.0, o.length_mm / 2.0) for o in near))

        def clearance(a: float) -> float:
            half = min(extent(a) * (1.0 + margin), tools.max_opening_mm) / 2.0 + self.finger_mm
            fx, fy = half * math.cos(a), half * math.sin(a)
            best = _INF
            reach = half * r_half
            for bound, cu, su, dx, dy, hw, hl in hood:
                if bound - reach >= best:
                    break
                for px, py in ((-fx - dx, -fy - dy), (fx - dx, fy - dy)):
                    pu, pv = px * cu + py * su, -px * su + py * cu
                    c = max(abs(pu) - hw, abs(pv) - hl)
                    if c < best:
                        best = c
            return best

        a0 = t.angle_b
        c0 = clearance(a0)
        if c0 >= self.clear_mm:
            return choice, True
        if not rotatable:
            return choice, False
        best_a, best_c = a0, c0
        for k in range(1, 12):  # every 15°
            a = a0 + math.radians(15.0 * k)
            c = clearance(a)
            if c > best_c + 1.0:
                best_a, best_c = a, c
        if best_a == a0:
            return choice, False
        self._reject("axis_turned")
        opening = min(extent(best_a) * (1.0 + margin), tools.max_opening_mm)
        return (replace(choice, grasp_axis_deg=math.degrees(self.map.robot_yaw(best_a)), opening_mm=opening),
                best_c >= self.clear_mm)

    def pre_position(self, now_ns: int, from_pose: Any, targets: Iterable[Target],
                     belt: BeltTracker, exclude: Iterable[int] = ()
                     ) -> tuple[float, float, float, float] | None:
        """Where to wait next: the approach pose of the plan the robot would get from
        ``from_pose`` (e.g. the bin after the current pick), excluding ``exclude``."""
        plan = self.choose(now_ns, from_pose, targets, belt, exclude)
        return None if plan is None else plan.approach

    def _intercept(self, t: Target, choice: ToolChoice, now_ns: int, s_now: float, v: float,
                   q: tuple[float, float, float, float], up: float, down: float
                   ) -> PickPlan | None:
        p = self.params
        m = self.map
        mt = self.move_time
        ws = self.in_workspace
        h = choice.pick_height_mm
        app_h = p.approach_height_mm
        travel = p.travel_speed_pct / 100.0
        desc_s = mt((0.0, 0.0, app_h), (0.0, 0.0, 0.0), p.approach_speed_pct / 100.0)
        lead_s = p.settle_s + desc_s
        bxn = t.bx0 + s_now
        by = t.by
        # tool yaw and offset: fixed for the pick (the gripper axis rides with the belt)
        if choice.tool == GRIPPER:
            r = gripper_yaw(choice.grasp_axis_deg or 0.0, q[3], self.tools)
        else:
            x0, y0, z0 = m.robot(max(bxn, up), by)
            r = suction_yaw(x0, y0, z0 + h, q[3], self.tools, ws)
        ox, oy, oz = tool_offset(choice.tool, r, self.tools)

        def approach_at(tau: float) -> tuple[float, float, float, float]:
            x, y, z = m.robot(bxn + v * tau, by)
            return x - ox, y - oy, z + h - oz + app_h, r

        # fixed point: tau = T(robot → above P(tau)) + settle + descent
        tau = 0.0
        for _ in range(self.iterations):
            tau = mt(q, approach_at(tau), travel) + lead_s
        wait = 0.0
        if bxn + v * tau < up:  # not in the window yet: pre-position above the entry point
            if v <= 1e-6:
                self._reject("not_in_window", t)
                return None
            t_enter = (up - bxn) / v
            wait = t_enter - tau
            tau = t_enter
        dwell = self._dwell(choice)
        t0 = tau
        # the whole grasp must end inside the window; then it must be reachable throughout.
        # Not reachable yet (edge of the workspace): meet it further downstream, in at most
        # ~8 steps so an unreachable target costs a bounded time.
        step = max(0.05, (down - bxn - v * (tau + dwell)) / v / 8.0) if v > 1e-6 else 0.0
        while True:
            if bxn + v * (tau + dwell) > down:
                self._reject("unreachable" if tau > t0 else "out_of_window", t)
                return None
            # flange at the meeting point, above it, and where the dwell ends (the lift starts
            # there; it is checked by the approach height already being within reach)
            a = approach_at(tau)
            if ws(a[0], a[1], a[2] - app_h) and ws(a[0], a[1], a[2]):
                xe, ye, ze = m.robot(bxn + v * (tau + dwell), by)
                if ws(xe - ox, ye - oy, ze + h - oz):
                    break
            if v <= 1e-6:
                self._reject("unreachable", t)
                return None
            tau += step
            wait += step
        reasons = ("wait",) if wait > 0.0 else ()
        plan = self._build(t, choice, now_ns, s_now, v, tau, desc_s, r, (ox, oy, oz),
                           stream=True, halt=False, wait_s=max(wait, 0.0), reasons=reasons)
        return plan

    def _dwell(self, choice: ToolChoice) -> float:
        """How long the tool stays on the moving object: the gripper's close dwell; the cup's
        search down for the surface, then its wait for the vacuum up to the timeout."""
        if choice.tool == GRIPPER:
            return choice.dwell_s
        return self.search_s + max(choice.dwell_s, choice.suction_timeout_s)

    def _with_last_start(self, plan: PickPlan, down: float, coarse_s: float = 0.25,
                         fine_s: float = 0.05, span_s: float = 3.0) -> PickPlan:
        """``plan`` with how late its grasp may still start: the last time (to ``fine_s``)
        at which the flange at the end of the grasp is still inside the workspace and the
        window (a late robot must give up, not command the move).  The path along the belt
        crosses the workspace edge once, so a coarse walk then halving finds it."""
        v = plan.v_mm_s
        if v <= 1e-6:
            return plan
        m, ws = self.map, self.in_workspace
        bxn, by = plan.bx0 + plan.s_ref, plan.by
        ox, oy, oz = plan.offset
        h = plan.pick_dz
        dwell = self._dwell(plan.choice)
        tau = (plan.t_intercept_ns - plan.t_plan_ns) * 1e-9

        def inside(te: float) -> bool:
            bx = bxn + v * (te + dwell)
            if bx > down:
                return False
            xe, ye, ze = m.robot(bx, by)
            return ws(xe - ox, ye - oy, ze + h - oz)

        if not inside(tau):  # (the intercept checked it; never later than the meeting)
            last = tau
        else:
            edge = find_edge(inside, tau, tau + span_s, coarse_s, fine_s)
            last = tau + span_s if edge is None else edge[0]
        return replace(plan, t_last_start_ns=plan.t_plan_ns + int(last * 1e9))

    def move_for(self, plan: PickPlan, stage: Stage, now_ns: int, belt: BeltTracker | None,
                 robot: Any = None) -> MoveSpec | None:
        p = self.params
        if stage is Stage.APPROACH:
            return MoveSpec(*plan.approach, speed_pct=p.travel_speed_pct)
        if stage is Stage.DESCEND:
            # aim at where the object will be when the tool gets there
            at = max(now_ns + plan.lead_ns, plan.t_intercept_ns)
            return MoveSpec(*self._flange_at(plan, at, belt), speed_pct=p.approach_speed_pct)
        if stage is Stage.GRASP:
            return MoveSpec(*track_point(plan, now_ns, belt), speed_pct=p.approach_speed_pct)
        if stage is Stage.LIFT:
            x, y, z, r = track_point(plan, now_ns, belt)
            return MoveSpec(x, y, z + p.lift_height_mm, r,
                            speed_pct=p.travel_speed_pct * plan.choice.speed_scale)
        return None

    def should_abandon(self, plan: PickPlan, now_ns: int, belt: BeltTracker) -> str | None:
        """``out_of_window`` once the grasp can no longer end before the downstream line."""
        p = self.params
        s = belt.position_at(max(now_ns, plan.t_intercept_ns))
        end = plan.bx0 + s + belt.velocity * plan.choice.dwell_s
        if end > p.downstream_mm:
            return "out_of_window"
        return None


class BaselinePolicy(_PolicyBase):
    """The reference control policy (hardware.md), as a plan generator.

    One object at a time in queue order; wait until it passes the upstream line; move above it
    at travel speed and wait; move down to where it will be after the prepare latency
    (400 ms × belt speed) at approach speed and wait; trace along the belt by belt speed ×
    (close time + 0.5 s) while closing, HALT after the close time.  Objects past
    L1 + L2 − trace − latency are abandoned.  Always the gripper.  Acts on 30 ms ticks only.
    """

    name = "baseline"

    def __init__(self, *args: Any, v_max_mm_s: float = 5000.0, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.v_max_mm_s = v_max_mm_s  # rated speed: converts the trace speed to percent
        self._tick = -1
        self._tick_now = -1

    def tick_ok(self, now_ns: int) -> bool:
        """True in the first scan of each 30 ms tick (repeat calls in that scan agree)."""
        k = now_ns // self.params.baseline_tick_ns
        if k != self._tick:
            self._tick = k
            self._tick_now = now_ns
            return True
        return now_ns == self._tick_now

    def _speed_for(self, p0: Sequence[float], p1: Sequence[float], duration_s: float) -> float:
        """Speed percent (1..100) at which the move p0 → p1 lasts about ``duration_s``."""
        mt = self.move_time
        if mt(p0, p1, 1.0) >= duration_s:
            return 100.0
        lo, hi = 0.01, 1.0  # move time falls with the scale: bisect
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            if mt(p0, p1, mid) > duration_s:
                lo = mid
            else:
                hi = mid
        return max(1.0, 100.0 * hi)

    def _trace_mm(self, choice: ToolChoice, v: float) -> float:
        return abs(v) * (choice.dwell_s + self.params.baseline_trace_extra_s)

    def _abandon_bx(self, choice: ToolChoice, v: float) -> float:
        return (self.params.downstream_mm - self._trace_mm(choice, v)
                - abs(v) * self.params.baseline_prepare_latency_s)

    def _gripper_only(self, t: Target) -> ToolChoice | None:
        choice = self._tool(t)
        if choice is None:
            return None
        if choice.tool != GRIPPER:  # the reference always used the gripper
            width = t.width_mm
            if not 0.0 < width < self.tools.max_opening_mm:
                self._reject("too_wide")
                return None
            opening = min(width * (1.0 + self.tools.max_margin), self.tools.max_opening_mm)
            axis = math.degrees(self.map.robot_yaw(t.angle_b))
            rec = self.book.get(t.label)
            close = rec.close_dwell_s if rec is not None else 0.3
            choice = replace(choice, tool=GRIPPER, opening_mm=opening, grasp_axis_deg=axis,
                             dwell_s=close, grip_width_mm=width)
        return choice

    def choose(self, now_ns: int, robot: Any, targets: Iterable[Target], belt: BeltTracker,
               exclude: Iterable[int] = ()) -> PickPlan | None:
        if not self.tick_ok(now_ns):
            return None
        if not belt.ready or belt.stale(now_ns):
            self._reject("belt_stale")
            return None
        p = self.params
        s_now = belt.position_at(now_ns)
        v = belt.velocity
        queue = sorted((t for t in targets if t.state is TargetState.QUEUED
                        and t.id not in exclude), key=lambda t: t.id)[: p.baseline_queue]
        q = _xyzr(robot)
        for t in queue:  # FIFO: the head of the queue, unless it is out of reach
            choice = self._gripper_only(t)
            if choice is None:
                continue
            bx = t.bx0 + s_now
            if bx >= self._abandon_bx(choice, v):
                self._reject("abandoned")
                continue
            if bx < p.upstream_mm:
                return None  # wait for the head to pass the upstream line
            r = gripper_yaw(choice.grasp_axis_deg or 0.0, q[3], self.tools)
            offset = tool_offset(GRIPPER, r, self.tools)
            desc = self.move_time((0.0, 0.0, p.approach_height_mm), (0.0, 0.0, 0.0),
                                  p.approach_speed_pct / 100.0)
            plan = self._build(t, choice, now_ns, s_now, v, 0.0, 0.0, r, offset,
                               stream=False, halt=True, wait_s=0.0, reasons=("baseline",))
            # estimated meeting time: above (travel, wait) + latency, for statistics only
            t_above = self.move_time(q, plan.approach, p.travel_speed_pct / 100.0)
            tau = t_above + p.baseline_tick_ns * 1e-9 + desc
            return replace(plan, t_intercept_ns=now_ns + int(tau * 1e9),
                           t_descend_ns=now_ns + int((t_above + p.baseline_tick_ns * 1e-9) * 1e9),
                           t_grasp_end_ns=now_ns + int((tau + choice.dwell_s) * 1e9))
        return None

    def pre_position(self, now_ns: int, from_pose: Any, targets: Iterable[Target],
                     belt: BeltTracker, exclude: Iterable[int] = ()) -> None:
        return None  # the reference waits where it is

    def move_for(self, plan: PickPlan, stage: Stage, now_ns: int, belt: BeltTracker | None,
                 robot: Any = None) -> MoveSpec | None:
        p = self.params
        if stage is Stage.APPROACH:  # above where it is now, travel speed, wait
            x, y, z, r = self._flange_at(plan, now_ns, belt, p.approach_height_mm)
            return MoveSpec(x, y, z, r, speed_pct=p.travel_speed_pct, wait=True)
        if stage is Stage.DESCEND:  # to where it will be after the prepare latency, wait
            at = now_ns + int(p.baseline_prepare_latency_s * 1e9)
            target = self._flange_at(plan, at, belt)
            speed = p.baseline_approach_speed_pct
            if speed is None:
                start = _xyzr(robot) if robot is not None else plan.approach
                # from this command to the trace's start: the descent, and the latency of its
                # command and of the trace's (sent on the descent's w1 reply)
                speed = self._speed_for(start, target, p.baseline_prepare_latency_s
                                        - 2.0 * p.command_latency_s)
            return MoveSpec(*target, speed_pct=speed, wait=True)
        if stage is Stage.GRASP:  # slow trace along the belt, HALT after the close time
            # from where the object is now (the reference's encoder reading), by the trace
            # distance: a position sample may predate the descent's end (w1 holds the line)
            v = belt.velocity if belt is not None else plan.v_mm_s
            trace = self._trace_mm(plan.choice, v)
            x, y, z, r = self._flange_at(plan, now_ns, belt)
            dx, dy, dz = plan.belt_map.belt_dir()
            sgn = 1.0 if v >= 0 else -1.0
            speed = 100.0 * abs(v) / self.v_max_mm_s
            return MoveSpec(x + sgn * dx * trace, y + sgn * dy * trace, z + sgn * dz * trace, r,
                            speed_pct=max(speed, 0.1), wait=False, straight=True,
                            halt_after_s=plan.choice.dwell_s)
        if stage is Stage.LIFT:
            if robot is not None:
                x, y, z, r = _xyzr(robot)
            else:
                x, y, z, r = plan.flange
            return MoveSpec(x, y, z + p.lift_height_mm, r, speed_pct=p.travel_speed_pct,
                            wait=True)
        return None

    def should_abandon(self, plan: PickPlan, now_ns: int, belt: BeltTracker) -> str | None:
        """Before starting (APPROACH): the object is past the reference's reach line."""
        bx = plan.bx0 + belt.position_at(now_ns)
        if bx >= self._abandon_bx(plan.choice, belt.velocity):
            return "out_of_window"
        return None

    def script(self, plan: PickPlan, belt: BeltTracker | None) -> ReferenceScript:
        return ReferenceScript(self, plan, belt)


@dataclass(frozen=True, slots=True)
class ReferenceScript:
    """The reference policy's moves for one pick, as the pick machine's ``PickScript``: above
    the object, down to where it will be, the trace along the belt with its HALT (hardware.md,
    steps 2-3).  The machine sends each once, on a 30 ms tick, and waits for it."""

    policy: BaselinePolicy
    plan: PickPlan
    belt: BeltTracker | None

    def tick(self, now_ns: int) -> bool:
        return self.policy.tick_ok(now_ns)

    def move(self, state: str, now_ns: int, robot: Any) -> MoveSpec | None:
        return self.policy.move_for(self.plan, Stage(state), now_ns, self.belt, robot)


def track_fn(plan: PickPlan, belt: BeltTracker | None) -> Callable[[int], tuple[float, float]]:
    """``t_ns -> flange (x, y)`` over the object (tool offset applied), as the pick machine's
    ``PickJob.track`` wants it; uses the live belt tracker when given.

    Never earlier than the object's crossing of the upstream line: before it, the object may
    be outside the robot's reach (the frame rule), so the robot waits over the entry point."""
    t_from = plan.t_window_ns

    def track(t_ns: int) -> tuple[float, float]:
        x, y, _, _ = track_point(plan, 0, belt, at_ns=t_ns if t_ns > t_from else t_from)
        return x, y
    return track


def pick_job_kwargs(plan: PickPlan, belt: BeltTracker | None,
                    travel_z: float | None = None) -> dict[str, Any]:
    """The fields of ``cell.fsm.pick_machine.PickJob`` this plan determines (add ``bin_xyz``)."""
    c = plan.choice
    kw: dict[str, Any] = dict(
        target_id=plan.target_id, category=c.recipe, tool=c.tool, track=track_fn(plan, belt),
        yaw_deg=plan.r_deg, grasp_z=plan.flange[2],
        travel_z=plan.approach[2] if travel_z is None else travel_z,
        window_end_ns=plan.deadline_ns - int(c.dwell_s * 1e9), opening_mm=c.opening_mm,
        force_n=c.force_n, close_ms=c.dwell_s * 1e3, weakest_kpa=c.suction_weakest_kpa,
        suction_timeout_ms=c.suction_timeout_s * 1e3, suction_dwell_ms=c.dwell_s * 1e3,
        release_ms=c.release_s * 1e3, speed_scale=c.speed_scale,
        bin_name=c.bin,
        grip_axis_deg=c.grasp_axis_deg, grip_width_mm=c.grip_width_mm,
    )
    if plan.t_last_start_ns:
        kw["window_end_ns"] = min(kw["window_end_ns"], plan.t_last_start_ns)
    if plan.stream and plan.t_window_ns > plan.t_plan_ns:
        # pre-positioned ahead of the object: wait above the entry point, descend in time
        kw["track_from_ns"] = plan.t_window_ns
        kw["descend_at_ns"] = plan.t_window_ns - (plan.t_intercept_ns - plan.t_descend_ns)
    if c.tool != GRIPPER:
        # no depth sensing: the cup searches down from the travel height by vacuum
        kw["search_z"] = kw["travel_z"]
    return kw


def make_policy(name: str, params: TrackParams, recipes: Mapping[str, RecipeView],
                belt_map: BeltMap, **kwargs: Any) -> InterceptPolicy | BaselinePolicy:
    """``intercept`` (default) or ``baseline``; kwargs go to the policy (tools, move_time,
    in_workspace, ...)."""
    if name == "baseline":
        return BaselinePolicy(params, recipes, belt_map, **kwargs)
    if name == "intercept":
        return InterceptPolicy(params, recipes, belt_map, **kwargs)
    raise ValueError(f"unknown policy {name!r} (intercept | baseline)")
