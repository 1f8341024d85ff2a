"""``TrackingPlanner``: this package behind the controller's ``Planner`` protocol.

``cell.control.controller.Planner`` wants ``observe / next_job / finished / set_recipes / target_count``;
``cell.engine.wiring.build_planner`` builds ``TrackingPlanner(cfg, calibration)``.  Everything is
filled from the validated configuration and the calibration result — the robot's workspace is
the configured one (``cell.kin.fromconfig.workspace_from``, the driver's guard), behind the fast
front of :mod:`cell.track.reach`; pure like the rest of the package.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Any

from cell.config.loader import RobotSpec
from cell.core.image import Event, InputImage, PlanOffer
from cell.kin.fromconfig import workspace_from
from cell.track.movetime import TrapezoidMoveTime
from cell.track.params import (
                               BeltFrame, RecipeView, ToolGeometry, TrackParams, on_the_line, window_from_frame,
                               )
from cell.track.reach import FastWorkspace
from cell.track.frame import BeltMap
from cell.track.schedule import PickPlan, make_policy, pick_job_kwargs
from cell.track.targets import TargetState
from cell.track.tracking import Tracking

# results after which the object may still be on the belt, untouched: worth another try
_RETRYABLE = ("empty_grasp", "no_vacuum", "out_of_window", "timeout")


def params_from_config(cfg: Any, frame: BeltFrame, *, place: Any = None, **overrides: Any) -> TrackParams:
    """TrackParams from ``cell.config.loader.Config`` and the calibrated belt frame; ``place``:
    the robot along the line whose window and heights these are (default: the first)."""
    up, down = window_from_frame(frame)
    rb = cfg.robot if place is None else place.robot
    # approach from the travel height: safe_z above the belt plane, less the tool's height
    approach = max(20.0, rb.safe_z_mm - rb.belt_z_mm - 15.0)
    kw: dict[str, Any] = dict(
        upstream_mm=up, downstream_mm=down, duplicate_radius_mm=cfg.policy.duplicate_mm,
        max_targets=cfg.policy.max_targets, unknown_action=cfg.policy.unknown,
        reject_bin=cfg.policy.reject_bin or "",
        min_confidence=max(cfg.vision.min_confidence, cfg.policy.min_confidence),
        approach_height_mm=approach, travel_speed_pct=rb.travel_speed_pct,
        approach_speed_pct=rb.approach_speed_pct,
        stale_ns=int(cfg.devices["encoder"].stale_ms * 1e6) if "encoder" in cfg.devices
        else 500_000_000,
    )
    robot = cfg.device(RobotSpec) if place is None else cfg.devices.get(place.devices.get("robot", ""))
    if robot is not None:
        kw["command_latency_s"] = robot.command_latency_ms / 1e3
    kw.update(overrides)
    return TrackParams(**kw)


def _frames(calibration: Any) -> tuple[BeltFrame, ...]:
    """Every robot's belt frame from a BeltFrame, a CalibResult or a CalibFile (all robots)."""
    if isinstance(calibration, BeltFrame):
        return (calibration,)
    if isinstance(calibration, (tuple, list)):
        return tuple(f if isinstance(f, BeltFrame) else BeltFrame.from_calib(f) for f in calibration)
    results = getattr(calibration, "results", None)
    if callable(results):
        return tuple(BeltFrame.from_calib(r) for r in results())
    return (BeltFrame.from_calib(calibration),)


class TrackingPlanner:
    """The line's tracking (one belt, one target table) and the first robot's planning; the
    robots after it plan through :meth:`robot` (``RobotPlanner``), on the same table.

    Sharing the work along the line: each robot plans over the targets in its own window
    (priority, then the earliest deadline in *its* window) and assigns one only while it is
    queued, so a target is never assigned to two robots.  What a robot cannot reach in time,
    has no time for, or failed to pick while it is still on the belt stays queued and reaches
    the next robot's window: the upstream robot takes what it can, the downstream ones what
    it left (the load then balances by itself: a busy upstream robot leaves more)."""

    def __init__(self, cfg: Any, calibration: Any, *, policy: str | None = None,
                 tools: ToolGeometry | None = None, start_wait_s: float = 1.5,
                 early_s: float = 0.08, replan_s: float = 0.05, deferred: bool = False,
                 **param_overrides: Any) -> None:
        self.cfg = cfg
        places = tuple(cfg.robots)
        frames = _frames(calibration)
        # a line needs every robot's frame; a one-robot cell uses the first (a line's first robot alone)
        if len(frames) < len(places):
            raise ValueError(f"the calibration has {len(frames)} robot(s), the configuration {len(places)}: "
                             "calibrate every robot along the line")
        frames = frames[:len(places)]
        own = [params_from_config(cfg, f, place=p, **param_overrides) for f, p in zip(frames, places)]
        # the table keeps a target until it has passed the last robot's downstream line
        line = replace(own[0], downstream_mm=max(p.downstream_mm for p in own))
        policy = policy or cfg.policy.name
        self.tracking = Tracking(
            frames[0], line, [RecipeView.from_config(r) for r in cfg.recipes], policy=policy,
            tools=tools or ToolGeometry.from_config(cfg.tools),
            move_time=TrapezoidMoveTime(cfg.robot.max_speed_mm_s, cfg.robot.max_accel_mm_s2),
            in_workspace=FastWorkspace(workspace_from(cfg.robot)), policy_params=own[0])
        self.robots: list[RobotPlanner] = []
        for k, (frame, params, place) in enumerate(zip(frames, own, places)):
            if k == 0:
                pol = self.tracking.policy
            else:
                rcfg = place.robot
                pol = make_policy(policy, params, self.tracking.book, BeltMap(on_the_line(frame, frames[0])),
                                  tools=tools or ToolGeometry.from_config(place.tools),
                                  move_time=TrapezoidMoveTime(rcfg.max_speed_mm_s, rcfg.max_accel_mm_s2),
                                  in_workspace=FastWorkspace(workspace_from(rcfg)))
            self.robots.append(RobotPlanner(self, k, pol, params, place.bins,
                                            place.robot, start_wait_s=start_wait_s,
                                            early_s=early_s, replan_s=replan_s, deferred=deferred))
        first = self.robots[0]
        self.params = first.params
        self.retries = int(cfg.policy.retries)
        self.deferred = first.deferred

    def robot(self, k: int) -> "RobotPlanner":
        """Robot ``k``'s planning (0 = the first: this planner's own next_job/propose/finished)."""
        return self.robots[k]

    @property
    def robot_count(self) -> int:
        return len(self.robots)

    @property
    def plan(self) -> PickPlan | None:
        return self.robots[0].plan

    @plan.setter
    def plan(self, plan: PickPlan | None) -> None:
        self.robots[0].plan = plan

    # -- Planner protocol ----------------------------------------------------------------
    def observe(self, inp: InputImage, now_ns: int) -> tuple[Event, ...]:
        trk = self.tracking
        trk.step(now_ns, inp.encoder, inp.detections)
        gone = trk.table.drain_gone()
        if not gone:
            return ()
        book = trk.book
        # the statistics count detected objects per category (ω_i's N_i): name it here
        return tuple(Event("target.gone", g.as_event_fields() + (
            ("category", book[g.label].name if g.label in book else g.label),)) for g in gone)

    def next_job(self, inp: InputImage, now_ns: int) -> Any:
        return self.robots[0].next_job(inp, now_ns)

    def propose(self, robot: Any, at_ns: int) -> PlanOffer | None:
        return self.robots[0].propose(robot, at_ns)

    def finished(self, outcome: Any, now_ns: int) -> None:
        self.robots[0].finished(outcome, now_ns)

    def set_recipes(self, recipes: tuple[Any, ...]) -> None:
        self.tracking.set_recipes([RecipeView.from_config(r) for r in recipes])
        for r in self.robots:
            r.policy.book = self.tracking.book
            r._replan_at_ns = 0  # new tools, priorities, bins: look again now

    def target_count(self) -> int:
        return len(self.tracking.table)


class RobotPlanner:
    """One robot's planning over the line's target table: its policy (its window, its frame,
    its workspace), the pick it runs, when it looks again."""

    def __init__(self, line: TrackingPlanner, index: int, policy: Any, params: TrackParams, bins: Any,
                 robot_cfg: Any, *, start_wait_s: float, early_s: float, replan_s: float, deferred: bool) -> None:
        self.line = line
        self.index = index
        self.policy = policy
        self.params = params
        self.bins = bins
        self.robot_cfg = robot_cfg
        self.plan: PickPlan | None = None  # the pick running now
        # targets this robot tried and handed on to the robots after it: not tried here again
        self.handed_on: tuple[int, ...] = ()
        # a plan that would wait longer than this for its object to enter the window is not
        # started yet (the robot stays where it is; something better may come)
        self.start_wait_s = start_wait_s
        self.early_ns = int(early_s * 1e9)  # how much faster than planned the robot may be
        # an idle robot re-plans when the table changes (a target added, confirmed, moved,
        # relabelled, released or gone), when a waiting plan becomes startable, and at least
        # every ``replan_s``; not every scan (a plan over 50 targets costs ~200 µs, a scan 2 ms).
        # The baseline polls on its own 30 ms ticks, as the reference does.
        self.replan_ns = int(replan_s * 1e9) if policy.name == "intercept" else 0
        self._replan_at_ns = 0
        self._replan_version = -1
        # deferred: the plan is made by :meth:`propose` outside the scan and handed in as the
        # input image's ``plan``; the step only checks and starts it (its cost no longer grows
        # with the target count).  The reference policy plans on its own 30 ms ticks and stays
        # inline (its ticks are read in the step).  An offer older than two scans is dropped.
        self.deferred = deferred and policy.name == "intercept"
        self.offer_ttl_ns = int(2 * line.cfg.timing.scan_period_ms * 1e6)

    def next_job(self, inp: InputImage, now_ns: int) -> Any:
        trk = self.line.tracking
        table = trk.table
        if self.deferred:
            offer = inp.plan
            if offer is None or offer.robot != self.index:
                return None
            self.policy.apply_notes(offer.notes, table)
            plan = offer.plan
            if plan is None:
                return None
            t = table.get(plan.target_id)
            if t is None or t.state is not TargetState.QUEUED or now_ns - offer.at_ns > self.offer_ttl_ns:
                return None  # gone, taken or made too long ago: the next offer is made afresh
            return self._start(plan, offer.place, now_ns)
        if table.version == self._replan_version and now_ns < self._replan_at_ns:
            return None  # nothing changed since the last look found nothing to start
        plan = self.policy.choose(now_ns, inp.robot, table, trk.belt,  # the controller's view: this robot's
                                  self.handed_on)
        if plan is None or plan.wait_s > self.start_wait_s:
            self._wait_for(plan, now_ns)
            return None
        return self._start(plan, None, now_ns)

    def propose(self, robot: Any, at_ns: int) -> PlanOffer | None:
        """The heavy half of :meth:`next_job` (the search over the targets), run outside the
        scan for the scan that starts at ``at_ns``; None when there is nothing new to offer."""
        trk = self.line.tracking
        table = trk.table
        if not self.deferred or self.plan is not None:
            return None
        if table.version == self._replan_version and at_ns < self._replan_at_ns:
            return None
        pol = self.policy
        pol.notes = []
        try:
            plan = pol.choose(at_ns, robot, table, trk.belt, self.handed_on)
        finally:
            notes, pol.notes = tuple(pol.notes), None
        if plan is None or plan.wait_s > self.start_wait_s:
            self._wait_for(plan, at_ns)
            return PlanOffer(at_ns, None, notes, robot=self.index) if notes else None
        bin_ = self.bins.get(plan.choice.bin)
        return PlanOffer(at_ns, plan, notes, self._over_bin(plan, tuple(bin_.at)) if bin_ is not None else None,
                         robot=self.index)

    def _wait_for(self, plan: PickPlan | None, now_ns: int) -> None:
        """Nothing to start now: look again when the table changes, when the waiting plan may
        start, or after ``replan_s``."""
        self._replan_version = self.line.tracking.table.version
        self._replan_at_ns = now_ns + self.replan_ns
        if plan is not None:  # look again when it may start, if that is sooner
            self._replan_at_ns = min(self._replan_at_ns, now_ns + max(
                0, int((plan.wait_s - self.start_wait_s) * 1e9)))

    def _start(self, plan: PickPlan, place: Any, now_ns: int) -> Any:
        from cell.fsm.pick_machine import PickJob

        trk = self.line.tracking
        # a plan that meets the object at the window entry pre-positions the robot there: the
        # job (descend_at_ns / track_from_ns) keeps it from descending or closing too early
        bin_ = self.bins.get(plan.choice.bin)
        if bin_ is None:  # a recipe or reject bin the cell does not have: do not pick it
            trk.table.mark_missed(plan.target_id, f"no bin {plan.choice.bin!r}", now_ns)
            return None
        trk.table.assign(plan.target_id)
        self.plan = plan
        kw = pick_job_kwargs(plan, trk.belt, travel_z=self.robot_cfg.safe_z_mm)
        script = self.policy.script(plan, trk.belt)  # the reference policy: its moves, waited for
        if script is not None:
            kw["script"] = script
        bin_xyz, bin_yaw = place if place is not None else self._over_bin(plan, tuple(bin_.at))
        return PickJob(bin_xyz=bin_xyz, bin_yaw_deg=bin_yaw, reachable=self.policy.in_workspace,
                       move_time=self.policy.move_time, **kw)

    def _over_bin(self, plan: Any, at: tuple[float, float, float]
                  ) -> tuple[tuple[float, float, float], float | None]:
        """Flange pose that puts the *tool point* (where the object hangs) over the bin: the
        cup is 157 mm off the flange, so the flange yaw is chosen (nearest the grasp yaw) for
        a flange pose inside the workspace.  The gripper's tool point is the flange axis."""
        from cell.track.tools import SUCTION, flange_for

        if plan.choice.tool != SUCTION:
            return at, None
        pol = self.policy
        best = None
        for k in range(72):  # 5° steps, nearest the grasp yaw first
            r = plan.r_deg + (5.0 * ((k + 1) // 2) * (1 if k % 2 else -1))
            r = (r + 180.0) % 360.0 - 180.0
            fx, fy, fz, _ = flange_for(SUCTION, *at, r, pol.tools)
            if pol.in_workspace(fx, fy, fz):
                best = ((fx, fy, fz), r)
                break
        return best if best is not None else (at, None)

    def finished(self, outcome: Any, now_ns: int) -> None:
        table = self.line.tracking.table
        tid = outcome.target_id
        result = getattr(outcome.result, "value", outcome.result)
        t = table.get(tid)
        if result == "ok":
            table.mark_picked(tid, now_ns)
        elif t is not None and result in _RETRYABLE and t.attempts <= self.line.retries:
            table.release(tid, str(result))  # back in the queue while it is in the window
        elif t is not None and result in _RETRYABLE and self.index + 1 < len(self.line.robots):
            table.release(tid, str(result))  # the next robot along the line may still take it
            self.handed_on = (*self.handed_on[-15:], tid)
        else:
            table.mark_missed(tid, str(result), now_ns)
        if self.plan is not None and self.plan.target_id == tid:
            self.plan = None

    def give_up(self, now_ns: int, why: str) -> None:
        """The robot stopped (its fault): the target it was on goes back to the others."""
        if self.plan is not None:
            self.line.tracking.table.release(self.plan.target_id, why)
            self.plan = None
