"""A closed-loop check of tracking + scheduling against a kinematic robot, in virtual time.

Not the plant simulator (that is ``cell/sim``, judged by its own truth): this is the smallest
world that exercises *this* package end to end — objects ride a belt at known positions, a
camera reports them with latency, an encoder is sampled, a robot follows ``cell.kin.motion``
trajectories (blending on every new target), and a minimal pick executor drives either policy
through ``choose`` / ``move_for`` / ``should_abandon`` / ``tick_ok``.  A grasp counts when the
tool point is within ``tol_mm`` of the object when the tool closes and when the dwell ends.
Used by ``cell bench track --loop`` and by the tests; deterministic for a seed.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Any

from cell.image import Detection
from cell.kin.motion import DEFAULT_LIMITS, plan as plan_move
from cell.track.belt import BeltTracker
from cell.track.bench import KE, default_book, nominal_frame
from cell.track.frame import BeltMap
from cell.track.params import TrackParams
from cell.track.schedule import PickPlan, Stage, make_policy, track_point
from cell.track.targets import TargetTable

BINS = {"plastic": (-473.0, 96.0, -810.0), "glass_metal": (-344.0, -107.0, -810.0),
        "paper": (-236.0, -310.0, -810.0), "reject": (-131.0, -485.0, -810.0)}


@dataclass
class LoopResult:
    policy: str
    seconds: float
    objects: int  # objects that passed the camera
    attempted: int
    succeeded: int
    failed: dict[str, int] = field(default_factory=dict)
    max_err_mm: float = 0.0  # worst tool-object error among successful grasps
    mean_err_mm: float = 0.0
    phase_s: dict[str, float] = field(default_factory=dict)  # total time per state

    @property
    def picks_per_hour(self) -> float:
        return self.succeeded * 3600.0 / self.seconds

    def as_dict(self) -> dict[str, Any]:
        return {"policy": self.policy, "seconds": self.seconds, "objects": self.objects,
                "attempted": self.attempted, "succeeded": self.succeeded,
                "picks_per_hour": round(self.picks_per_hour, 1),
                "success_rate": round(self.succeeded / self.attempted, 4) if self.attempted
                else None, "failed": self.failed, "max_err_mm": round(self.max_err_mm, 2),
                "mean_err_mm": round(self.mean_err_mm, 2),
                "mean_phase_ms": {k: round(1e3 * v / max(1, self.attempted), 1)
                                  for k, v in self.phase_s.items()}}


class _Robot:
    """Position along the current trajectory; a new target re-plans from the current state."""

    def __init__(self, pose: tuple[float, float, float, float]) -> None:
        self.traj = plan_move(pose, pose)
        self.t0 = 0

    def pose(self, now: int) -> tuple[float, float, float, float]:
        return self.traj.position_at((now - self.t0) * 1e-9)

    def done(self, now: int) -> bool:
        return (now - self.t0) * 1e-9 >= self.traj.duration

    def move(self, now: int, target: tuple[float, float, float, float], pct: float) -> None:
        tau = (now - self.t0) * 1e-9
        p, v = self.traj.position_at(tau), self.traj.velocity_at(tau)
        lim = DEFAULT_LIMITS.scaled(pct, 100.0, 100.0)  # RobotCommand: accel 100 % unless set
        self.traj = plan_move(p, target, lim, v)
        self.t0 = now

    def halt(self, now: int) -> None:
        p = self.pose(now)
        self.traj = plan_move(p, p)
        self.t0 = now


def run_loop(policy: str = "intercept", seconds: float = 120.0, rate_per_s: float = 2.0,
             belt_mm_s: float = 300.0, seed: int = 1, tol_mm: float = 10.0,
             scan_ns: int = 2_000_000, encoder_every: int = 1, fps: float = 15.0,
             latency_ms: float = 60.0, params: TrackParams | None = None) -> LoopResult:
    rng = random.Random(seed)
    frame = nominal_frame()
    bmap = BeltMap(frame)
    params = params or TrackParams()
    book = default_book()
    pol = make_policy(policy, params, book, bmap)
    belt = BeltTracker(KE, capacity=params.belt_history)
    table = TargetTable(params, bmap)
    labels = ("plastic_bottle", "glass_bottle", "metal_can", "carton")
    # objects: (spawn time s, by, label, angle_b, width) ride bx = belt travel since spawn − 300
    objs: list[list[Any]] = []
    t = 0.0
    while t < seconds:
        t += rng.expovariate(rate_per_s)
        objs.append([t, rng.uniform(-200.0, 200.0), rng.choice(labels), rng.uniform(0, 180),
                     rng.uniform(40.0, 90.0), False])  # last: picked
    home = (0.0, 0.0, -790.0, 0.0)
    robot = _Robot(home)
    state = "idle"
    plan: PickPlan | None = None
    entered = 0
    res = LoopResult(policy, seconds, 0, 0, 0)
    errs: list[float] = []
    err_close = 0.0
    frame_ns = int(1e9 / fps)
    next_frame = 0
    pending: list[tuple[int, Detection]] = []  # (arrival time, detection)
    v_ns = belt_mm_s * 1e-9
    obj_of: dict[int, int] = {}  # target id → object index (truth, for scoring only)
    t_end = int(seconds * 1e9)
    now = 0
    scan = 0
    seen: set[int] = set()

    def obj_bx(i: int, t_ns: int) -> float:
        return (t_ns - int(objs[i][0] * 1e9)) * v_ns - 300.0

    def obj_tool_err(i: int, t_ns: int) -> float:
        x, y, z = bmap.robot(obj_bx(i, t_ns), objs[i][1])
        fx, fy, fz, fr = robot.pose(t_ns)
        assert plan is not None
        ox, oy, oz = plan.offset
        return math.dist((fx + ox, fy + oy, fz + oz), (x, y, z + plan.pick_dz))

    while now < t_end:
        scan += 1
        now += scan_ns
        if scan % encoder_every == 0:
            belt.update(now, belt_mm_s * now * 1e-9 / KE)
        # camera: exposures at fps, objects within ±150 mm of the board origin
        if now >= next_frame:
            te = next_frame
            next_frame += frame_ns
            for i, o in enumerate(objs):
                if o[0] * 1e9 > te:
                    break
                bx = obj_bx(i, te)
                if -150.0 <= bx <= 150.0:
                    if i not in seen:
                        seen.add(i)
                        res.objects += 1
                    x, y = bmap.c * bx - bmap.s * o[1], bmap.s * bx + bmap.c * o[1]
                    d = Detection(te, o[2], 0.9, 0.0, 0.0, x, y, o[3] + math.degrees(bmap.frame.theta),
                                  o[4], 150.0, track_id=0)
                    pending.append((te + int(latency_ms * 1e6), d))
        if pending and pending[0][0] <= now:
            ready = [d for ta, d in pending if ta <= now]
            pending = [(ta, d) for ta, d in pending if ta > now]
            before = set(t.id for t in table)
            table.add_detections(ready, belt, now)
            for tgt in table:
                if tgt.id not in before and tgt.id not in obj_of:
                    # truth association for scoring: the nearest object at this moment
                    s_now = belt.position_at(now)
                    bx = tgt.bx0 + s_now
                    best = min(range(len(objs)), key=lambda k: (obj_bx(k, now) - bx) ** 2
                               + (objs[k][1] - tgt.by) ** 2 if objs[k][0] * 1e9 <= now else 1e18)
                    obj_of[tgt.id] = best
        table.update(now, belt)
        table.drain_gone()
        res.phase_s[state] = res.phase_s.get(state, 0.0) + scan_ns * 1e-9
        if not pol.tick_ok(now):
            continue
        pose = robot.pose(now)
        if state == "idle":
            plan = pol.choose(now, pose, table, belt)
            if plan is None:
                continue
            table.assign(plan.target_id)
            res.attempted += 1
            ms = pol.move_for(plan, Stage.APPROACH, now, belt)
            robot.move(now, (ms.x, ms.y, ms.z, ms.r), ms.speed_pct)
            state, entered = "approach", now
        elif state == "approach":
            assert plan is not None
            # the reference checks its reach line only when it takes an object (in choose)
            why = pol.should_abandon(plan, now, belt) if plan.stream else None
            if why:
                res.failed[why] = res.failed.get(why, 0) + 1
                table.mark_missed(plan.target_id, why, now)
                state = "idle"
                continue
            if plan.stream:  # intercept: descend on time
                if now + scan_ns >= plan.t_descend_ns:
                    ms = pol.move_for(plan, Stage.DESCEND, now, belt)
                    robot.move(now, (ms.x, ms.y, ms.z, ms.r), ms.speed_pct)
                    state, entered = "descend", now
            elif robot.done(now):  # baseline: the move finished (seen at a tick)
                ms = pol.move_for(plan, Stage.DESCEND, now, belt, robot=robot.pose(now))
                robot.move(now, (ms.x, ms.y, ms.z, ms.r), ms.speed_pct)
                state, entered = "descend", now
        elif state == "descend":
            assert plan is not None
            fz = robot.pose(now)[2]
            if plan.stream:
                ms = pol.move_for(plan, Stage.DESCEND, now, belt)
                robot.move(now, (ms.x, ms.y, ms.z, ms.r), ms.speed_pct)
                # close when the object is there, not when the tool is (it may be early)
                arrived = abs(fz - plan.flange[2]) < 1.0 and now >= plan.t_intercept_ns
            else:
                arrived = robot.done(now)
            if arrived:
                ms = pol.move_for(plan, Stage.GRASP, now, belt, robot=robot.pose(now))
                robot.move(now, (ms.x, ms.y, ms.z, ms.r), ms.speed_pct)
                err_close = obj_tool_err(obj_of.get(plan.target_id, 0), now)
                state, entered = "grasp", now
        elif state == "grasp":
            assert plan is not None
            if plan.stream:
                ms = pol.move_for(plan, Stage.GRASP, now, belt)
                robot.move(now, (ms.x, ms.y, ms.z, ms.r), ms.speed_pct)
            if now - entered >= int(plan.choice.dwell_s * 1e9):
                if plan.halt_after_close:
                    robot.halt(now)
                i = obj_of.get(plan.target_id, 0)
                err = max(err_close, obj_tool_err(i, now))
                ok = err <= tol_mm and not objs[i][5]
                if ok:
                    objs[i][5] = True
                    errs.append(err)
                    table.mark_picked(plan.target_id, now)
                else:
                    why = "missed_grasp" if not objs[i][5] else "double"
                    res.failed[why] = res.failed.get(why, 0) + 1
                    table.mark_missed(plan.target_id, why, now)
                p = robot.pose(now)
                robot.move(now, (p[0], p[1], p[2] + params.lift_height_mm, p[3]),
                           params.travel_speed_pct)
                state, entered = ("lift" if ok else "retreat"), now
                if ok:
                    res.succeeded += 1
        elif state in ("lift", "retreat"):
            assert plan is not None
            if robot.done(now) or (plan.stream and robot.pose(now)[2]
                                   > plan.flange[2] + params.lift_height_mm - 10.0):
                if state == "retreat":
                    state = "idle"
                    continue
                bx, by, bz = BINS.get(plan.choice.bin, BINS["reject"])
                robot.move(now, (bx, by, bz, robot.pose(now)[3]),
                           params.travel_speed_pct * plan.choice.speed_scale)
                state, entered = "place", now
        elif state == "place":
            if robot.done(now):
                state, entered = "release", now
        elif state == "release":
            assert plan is not None
            if now - entered >= int(plan.choice.release_s * 1e9):
                state = "idle"
    if errs:
        res.max_err_mm = max(errs)
        res.mean_err_mm = sum(errs) / len(errs)
    return res
