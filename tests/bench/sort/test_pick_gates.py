"""Pick-machine behaviours the sorting benchmark depends on, driven scan by scan.

A tiny robot stand-in follows the last move at a fixed speed; the tool inputs are scripted."""
from __future__ import annotations

import math
from dataclasses import replace

from cell.fsm.pick_machine import PickJob, PickMachine, PickResult, PickState, PickTuning
from cell.core.image import GripperIn, Health, InputImage, RobotIn, RobotOp, VacuumIn

MS = 1_000_000
BELT_Z = -970.0


class FakeRobot:
    """Queues its moves as the reference robot does: each starts when the one before has ended,
    HALT drops them; each runs straight at its commanded speed (``speed_pct`` of 5 m/s, at
    most ``speed``), the yaw at 100 °/s."""

    def __init__(self, x=0.0, y=0.0, z=-880.0, r=0.0, speed=2000.0):
        self.p = [x, y, z, r]
        self.goal = list(self.p)
        self.v = speed
        self.speed = speed  # mm/s at most, straight line
        self.queue = []  # (goal, mm/s) behind the running move
        self.acked = 0
        self.inbox = []  # requests behind a w1 move: the one connection waits for its reply
        self.w1 = 0  # seq of the w1 move the reply waits for (0: none)

    def apply(self, cmds):
        self.inbox.extend(cmds)
        while self.inbox and not self.w1:
            c = self.inbox.pop(0)
            if c.op is RobotOp.MOVE:
                self.queue.append(([c.x, c.y, c.z, c.r], min(self.speed, 50.0 * c.speed_pct)))
                if c.wait:  # the server replies once the robot stands at its end
                    self.w1 = c.seq
                    continue
            elif c.op is RobotOp.HALT:
                self.goal = list(self.p)
                self.queue.clear()
            self.acked = c.seq

    def step(self, dt):
        if not self._running() and self.queue:
            self.goal, self.v = self.queue.pop(0)
        d = [g - p for g, p in zip(self.goal[:3], self.p[:3])]
        n = math.sqrt(sum(v * v for v in d))
        k = min(1.0, self.v * dt / n) if n > 0 else 1.0
        self.p[:3] = [p + k * v for p, v in zip(self.p[:3], d)]
        dr = self.goal[3] - self.p[3]  # yaw turns at 100 °/s: slower than the xyz move here
        self.p[3] += max(-100.0 * dt, min(100.0 * dt, dr))
        if self.w1 and not self.moving():
            self.acked, self.w1 = self.w1, 0
            self.apply(())

    def _running(self):
        return any(abs(g - p) > 1e-6 for g, p in zip(self.goal, self.p))

    def moving(self):
        return self._running() or bool(self.queue)

    def move_time(self, p0, p1, k):
        """What the machine plans with: this robot's straight-line time (yaw aside)."""
        return math.dist(p0[:3], p1[:3]) / min(self.speed, 5000.0 * k)


def job(tool="suction", **kw):
    base = dict(target_id=1, category="carton", tool=tool, track=lambda t: (100.0, 0.0), yaw_deg=0.0,
                grasp_z=BELT_Z + 3.0, travel_z=-880.0, bin_xyz=(-300.0, 0.0, -810.0),
                window_end_ns=10_000 * MS, opening_mm=70.0, bin_name="paper", move_time=FakeRobot().move_time)
    base.update(kw)
    return PickJob(**base)


def run(j, vacuum_at_z=None, finger_mm=lambda now: 70.0, until=None, scans=2000,
        fingers_moving=lambda now: False, sent=None):
    """Scan every 2 ms; the vacuum reads -75 kPa once the valve is on and the flange z is at or
    below ``vacuum_at_z`` (a surface there) and stays sealed until the valve closes, else -2 kPa.
    Returns (machine, trace); ``sent`` collects (now, state, robot pose, commands) of every scan."""
    m = PickMachine(PickTuning())
    rb = FakeRobot()
    now = 1000 * MS
    m.start(j, now, 0)
    trace = []
    sealed = False
    for _ in range(scans):
        now += 2 * MS
        rb.step(0.002)
        x, y, z, r = rb.p
        # a seal made on the surface holds (the object comes along) while the valve is on
        sealed = m.valve and (sealed or (vacuum_at_z is not None and z <= vacuum_at_z + 1e-6))
        kpa = -75.0 if sealed else (-2.0 if m.valve else 0.0)
        inp = InputImage(robot=RobotIn(x, y, z, r, now, rb.moving(), True, rb.acked, health=Health.OK),
                         gripper=GripperIn(position_mm=finger_mm(now), moving=fingers_moving(now), t_ns=now, health=Health.OK),
                         vacuum=VacuumIn(m.valve, kpa, now, Health.OK))
        cmds = m.update(inp, now)
        if sent is not None:
            sent.append((now, m.current, (x, y, z, r), cmds))
        rb.apply(cmds)
        trace.append((now, m.current, z, m.valve, r))
        if until is not None and until(m):
            break
        if m.outcome is not None:
            break
    return m, trace


def test_suction_search_stops_on_the_surface_it_finds():
    top = BELT_Z + 40.0 + 20.0  # flange z where the cup (20 mm below it) meets a 40 mm carton
    m, trace = run(job(search_z=-880.0), vacuum_at_z=top)
    assert m.outcome is not None and m.outcome.result is PickResult.OK
    grasp_z = [z for _, st, z, _, _ in trace if st is PickState.GRASP]
    # held near the surface (a little into the bellows), never driven down to the search end
    assert grasp_z and min(grasp_z) > BELT_Z + 3.0 + 10.0
    assert abs(min(grasp_z) - top) < 6.0


def test_suction_search_without_a_surface_ends_no_vacuum():
    m, trace = run(job(search_z=-880.0), vacuum_at_z=None)
    assert m.outcome is not None and m.outcome.result is PickResult.NO_VACUUM
    assert "no surface" in m.outcome.reason
    assert min(z for _, _, z, _, _ in trace) < BELT_Z + 3.0 + 2.0  # it did search to the end


def test_fingers_must_be_open_before_the_descent():
    opened = 1000 * MS + 400 * MS  # the fingers reach the opening only at this time

    def fingers(now):
        return 70.0 if now >= opened else 30.0

    m, trace = run(job("gripper", grasp_z=BELT_Z + 10.0), finger_mm=fingers,
                   until=lambda m: m.current is PickState.GRASP)
    first_descend = min(t for t, st, _, _, _ in trace if st is PickState.DESCEND)
    assert first_descend >= opened


def test_no_descent_or_close_before_the_object_enters_the_window():
    enter = 1000 * MS + 600 * MS
    j = job("gripper", grasp_z=BELT_Z + 10.0, track_from_ns=enter, descend_at_ns=enter - 100 * MS)
    m, trace = run(j, until=lambda m: m.current is PickState.GRASP)
    assert min(t for t, st, _, _, _ in trace if st is PickState.DESCEND) >= enter - 100 * MS
    assert min(t for t, st, _, _, _ in trace if st is PickState.GRASP) >= enter


def test_suction_search_waits_for_the_flange_yaw():
    # the stand-in turns 100 °/s, so 45° take longer than the move over the object; a tall
    # object is touched as soon as the valve opens, so the valve waits for the yaw
    m, trace = run(replace(job(search_z=-880.0), yaw_deg=45.0), vacuum_at_z=BELT_Z + 60.0)
    assert m.outcome is not None and m.outcome.result is PickResult.OK
    first_valve = next(r for _, _, _, v, r in trace if v)
    assert abs(first_valve - 45.0) < 0.5


def test_fingers_still_narrowing_hold_the_descent():
    # after a wider object the fingers narrow towards this job's opening: wider than it is
    # "open enough", but a finger still moving when it reaches the objects lands on one
    settled = 1000 * MS + 300 * MS
    m, trace = run(job("gripper", grasp_z=BELT_Z + 10.0), finger_mm=lambda now: 70.0 if now >= settled else 85.0,
                   fingers_moving=lambda now: now < settled, until=lambda m: m.current is PickState.GRASP)
    assert min(t for t, st, _, _, _ in trace if st is PickState.DESCEND) >= settled


def test_an_attempt_is_a_tool_acting_on_the_object():
    """``actuated``: the cup searching with its valve open is an attempt, even when the
    object (a porous carton) never seals before it leaves the window; a pick that gives up
    during the approach is not."""
    start = 1000 * MS
    m, _ = run(job(search_z=-880.0, window_end_ns=start + 70 * MS), vacuum_at_z=None)
    assert m.outcome.result is PickResult.OUT_OF_WINDOW and m.outcome.actuated
    assert "grasp" not in m.outcome.phases_ms  # (the old count missed it)
    m, _ = run(job(search_z=-880.0, window_end_ns=start + 20 * MS), vacuum_at_z=None)
    assert m.outcome.result is PickResult.OUT_OF_WINDOW and not m.outcome.actuated
    m, _ = run(job(tool="gripper"), finger_mm=lambda now: 70.0)  # closed on a 70 mm object
    assert m.outcome.result is PickResult.OK and m.outcome.actuated


# -- a scripted job (the reference policy's moves) ------------------------------------------
TICK_MS = 30


class Script:
    """Above the object, down onto it, a long trace along x with a HALT after the close time;
    ticks on every 30 ms of the clock.  Records what the machine asked."""

    def __init__(self, approach_z=-880.0, trace_mm=1000.0):
        from cell.track.schedule import MoveSpec

        self.spec = MoveSpec
        self.approach_z = approach_z
        self.trace_mm = trace_mm
        self.asked = []  # (state, now, robot xyz)

    def tick(self, now):
        return (now // MS) % TICK_MS == 0

    def move(self, state, now, robot):
        self.asked.append((state, now, (robot.x, robot.y, robot.z)))
        if state == "approach":
            return self.spec(100.123456, 0.5, self.approach_z, 0.0, speed_pct=100.0, wait=True)
        if state == "descend":
            return self.spec(100.123456, 0.5, BELT_Z + 3.0, 0.0, speed_pct=60.0, wait=True)
        if state == "grasp":  # slower than the machine's 1 % floor: only 0.1 % is kept
            return self.spec(robot.x + self.trace_mm, robot.y, robot.z, robot.r, speed_pct=0.05,
                             straight=True, halt_after_s=0.3)
        raise AssertionError(f"the script was asked for {state}")


def test_a_scripted_job_sends_each_move_once_and_goes_on_when_its_w1_reply_is_in():
    script = Script()
    sent = []
    m, _ = run(job("gripper", script=script), sent=sent)
    assert m.outcome is not None and m.outcome.result is PickResult.OK
    assert [a[0] for a in script.asked] == ["approach", "descend", "grasp"]  # asked once each
    moves = [(now, st, pose, c) for now, st, pose, cmds in sent for c in cmds if c.op is RobotOp.MOVE]
    ap, de, gr = moves[:3]
    # sent as the script gave them (no rounding), w1 where the script says; the first on a tick
    assert (ap[3].x, ap[3].y, ap[3].z) == (100.123456, 0.5, -880.0) and ap[3].straight and ap[3].wait
    assert (de[3].x, de[3].z) == (100.123456, BELT_Z + 3.0) and de[3].wait
    assert gr[3].straight and gr[3].speed_pct == 0.1 and not gr[3].wait
    assert (ap[0] // MS) % TICK_MS == 0
    # each next move in the scan that reads the w1 reply to the last (the robot stood at its
    # end then), as the reference sends it in the same pass of its loop: not on a later tick
    acks = [(now, pose) for now, _, pose, _ in sent]
    for prev, nxt, at in ((ap, de, (100.123456, 0.5, -880.0)), (de, gr, (100.123456, 0.5, BELT_Z + 3.0))):
        arrived = next(now for now, pose in acks if now > prev[0] and math.dist(pose[:3], at) < 1e-6)
        assert arrived <= nxt[0] <= arrived + 2 * MS
    assert (gr[0] // MS) % TICK_MS != 0 or (de[0] // MS) % TICK_MS != 0
    # the fingers close as the grasp starts; HALT after the move's 0.3 s
    grasp_at = gr[0]
    halts = [now for now, _, _, cmds in sent for c in cmds if c.op is RobotOp.HALT]
    assert halts == [grasp_at + 300 * MS]
    # verify as soon as the robot stands after the halt (acknowledged, then a later sample),
    # no tick (the reference reads the position and lifts right after its HALT); the lift goes
    # up from where the halt left the robot, not from the end of the trace
    verify_at = next(now for now, st, _, _ in sent if st is PickState.VERIFY)
    assert halts[0] < verify_at <= halts[0] + 6 * MS
    lift = moves[3]
    halted_x = next(pose[0] for now, _, pose, _ in sent if now == verify_at)
    assert lift[3].x == round(halted_x, 2) and lift[3].x < gr[3].x - 100.0 and lift[3].z == -880.0
    assert m.outcome.phases_ms["grasp"] >= 300.0


def test_a_scripted_move_outside_the_workspace_is_not_sent():
    script = Script()
    sent = []
    j = job("gripper", script=script, reachable=lambda x, y, z, r: z > -870.0)  # -880: outside
    m, _ = run(j, sent=sent)
    assert m.outcome is not None and m.outcome.result is PickResult.UNREACHABLE
    assert "approach" in m.outcome.reason and "outside the workspace" in m.outcome.reason
    assert not [c for _, _, _, cmds in sent for c in cmds if c.op is RobotOp.MOVE]


def test_a_retreat_refused_at_travel_height_ends_the_pick_once():
    # the retreat's move (up from the descent's last target) is refused in the very scan the
    # robot reads travel height: the pick ends there, once (it used to fire "retreated" twice)
    refuse = []
    m = PickMachine(PickTuning())
    m.start(job("gripper", track=lambda t: (100.0, 0.0), window_end_ns=1010 * MS,
                reachable=lambda x, y, z, r: not refuse), 1000 * MS, 0)
    results = []
    for now in range(1002 * MS, 1020 * MS, 2 * MS):
        if m.current is PickState.RETREAT:
            refuse.append(now)
        cmds = m.update(InputImage(robot=RobotIn(100.0, 0.0, -880.0, 0.0, now, False, True, health=Health.OK),
                                   gripper=GripperIn(position_mm=70.0, moving=False, t_ns=now, health=Health.OK),
                                   vacuum=VacuumIn(False, 0.0, now, Health.OK)), now)
        if m.outcome is not None:
            results.append(m.outcome.result)
            m.outcome = None
        # nothing refused is sent (the HALT of whatever the failed pick had queued is no move)
        assert not (refuse and [c for c in cmds if c.op is not RobotOp.HALT])
    assert refuse and results == [PickResult.OUT_OF_WINDOW] and not m.busy
