"""Every transition and exit of the pick machine, on a deterministic stand-in plant (virtual time)."""
from __future__ import annotations

from dataclasses import replace

from cell.fsm.pick_machine import PickJob, PickResult, PickState
from cell.core.image import Command, CommandKind
from cell.core.image import CommandKind as K
from .stand_in_io import ScriptedIO

from .conftest import MS, cmd, make

BELT_MM_S = 100.0
ROBOT_MM_S = 3000.0


def job(tool: str = "gripper", t0: int = 0, window_s: float = 5.0, **kw) -> PickJob:  # noqa: ANN003
    def track(t: int) -> tuple[float, float]:
        return (-100.0 + BELT_MM_S * (t - t0) / 1e9, 50.0)

    base = dict(target_id=1, category="carton" if tool == "suction" else "plastic_bottle", tool=tool, track=track,
                yaw_deg=0.0, grasp_z=-950.0, travel_z=-880.0, bin_xyz=(-473.0, 96.0, -810.0),
                window_end_ns=t0 + int(window_s * 1e9), opening_mm=70.0, force_n=10.0, close_ms=300.0,
                weakest_kpa=-60.0, suction_timeout_ms=600.0, suction_dwell_ms=200.0, release_ms=150.0, bin_name="plastic",
                move_time=ScriptedIO(robot_mm_s=ROBOT_MM_S).move_time)  # the stand-in's own move times
    base.update(kw)
    return PickJob(**base)


def run(cfg, jobs, *, steps=2000, hook=None, width=60.0, vacuum_goal=-70.0, sent=None):  # noqa: ANN001
    """Run the controller in run state for `steps` scans of 2 ms; returns (controller, planner, visited states)."""
    ctl, planner = make(cfg)
    planner.jobs = list(jobs)
    io = ScriptedIO(robot_mm_s=ROBOT_MM_S, object_width_mm=width)
    visited: list[str] = []
    now = 0
    for i in range(steps):
        io.advance(now)
        if not io.valve:
            io.vacuum = 0.0
        inp = io.read()
        if vacuum_goal != -70.0 and io.valve:
            inp = replace(inp, vacuum=replace(inp.vacuum, pressure_kpa=vacuum_goal))
        if i == 0:
            inp = replace(inp, commands=(cmd(K.START),))
        if hook is not None:
            inp = hook(i, now, inp, ctl)
        out = ctl.step(inp, now)
        io.write(out)
        if sent is not None:
            sent.extend(out.robot)
        if not visited or visited[-1] != ctl.pick.state:
            visited.append(ctl.pick.state)
        now += 2 * MS
        if planner.outcomes and not planner.jobs and not ctl.pick.busy:
            break
    return ctl, planner, visited


def test_gripper_pick_ok_visits_every_state(cfg) -> None:
    ctl, planner, visited = run(cfg, [job()])
    assert [o.result for o in planner.outcomes] == [PickResult.OK]
    assert visited == ["approach", "descend", "grasp", "verify", "lift", "place", "release", "idle"]
    o = planner.outcomes[0]
    assert set(o.phases_ms) >= {"approach", "descend", "grasp", "lift", "place", "release"}
    assert o.phases_ms["grasp"] >= 300.0  # the recipe's close dwell
    assert ctl.picks_ok == 1


def test_suction_pick_ok(cfg) -> None:
    ctl, planner, visited = run(cfg, [job("suction")])
    assert [o.result for o in planner.outcomes] == [PickResult.OK], (planner.outcomes, visited)
    assert "grasp" in visited and "release" in visited


def test_empty_grasp(cfg) -> None:
    _, planner, visited = run(cfg, [job()], width=0.0)
    assert planner.outcomes[0].result is PickResult.EMPTY_GRASP
    assert "retreat" in visited and "lift" not in visited


def test_no_vacuum_within_timeout(cfg) -> None:
    _, planner, _ = run(cfg, [job("suction")], vacuum_goal=-30.0)
    o = planner.outcomes[0]
    assert o.result is PickResult.NO_VACUUM and "-30" in o.reason


def _drop_after(state: PickState):  # noqa: ANN202
    def hook(i, now, inp, ctl):  # noqa: ANN001
        if ctl.pick.current is state:
            return replace(inp, gripper=replace(inp.gripper, position_mm=0.0))
        return inp
    return hook


def test_dropped_during_lift(cfg) -> None:
    _, planner, _ = run(cfg, [job()], hook=_drop_after(PickState.LIFT))
    assert planner.outcomes[0].result is PickResult.DROPPED and "lift" in planner.outcomes[0].reason


def test_dropped_on_the_way_to_the_bin(cfg) -> None:
    _, planner, _ = run(cfg, [job()], hook=_drop_after(PickState.PLACE))
    assert planner.outcomes[0].result is PickResult.DROPPED and "bin" in planner.outcomes[0].reason


def test_out_of_window_during_approach(cfg) -> None:
    _, planner, _ = run(cfg, [job(window_s=0.01)])
    assert planner.outcomes[0].result is PickResult.OUT_OF_WINDOW


def test_out_of_window_during_descent(cfg) -> None:
    def hook(i, now, inp, ctl):  # noqa: ANN001
        if ctl.pick.current is PickState.DESCEND and ctl.pick.job is not None:
            ctl.pick.job = replace(ctl.pick.job, window_end_ns=now - 1)
        return inp
    _, planner, _ = run(cfg, [job()], hook=hook)
    assert planner.outcomes[0].result is PickResult.OUT_OF_WINDOW and "descent" in planner.outcomes[0].reason


def test_unreachable_when_the_driver_refuses(cfg) -> None:
    def hook(i, now, inp, ctl):  # noqa: ANN001
        if ctl.pick.busy:
            return replace(inp, robot=replace(inp.robot, refused=1))
        return inp
    _, planner, _ = run(cfg, [job()], hook=hook)
    assert planner.outcomes[0].result is PickResult.UNREACHABLE


def test_a_target_leaving_the_workspace_ends_the_pick_without_sending_the_move(cfg) -> None:
    from cell.core.image import RobotOp

    def inside(x: float, y: float, z: float, r: float) -> bool:
        return x < -40.0  # the object (x = -100 + 100 mm/s · t) leaves this "workspace" at 0.6 s

    sent: list = []
    _, planner, _ = run(cfg, [job(reachable=inside, close_ms=2000.0)], sent=sent)
    o = planner.outcomes[0]
    assert o.result is PickResult.UNREACHABLE and "outside the workspace" in o.reason
    moves = [c for c in sent if c.op is RobotOp.MOVE]
    assert moves and all(inside(c.x, c.y, c.z, c.r) for c in moves)


def test_state_deadline(cfg) -> None:
    def hook(i, now, inp, ctl):  # noqa: ANN001  (the robot never arrives)
        return replace(inp, robot=replace(inp.robot, x=400.0, y=400.0, z=-790.0))
    _, planner, _ = run(cfg, [job(window_s=60)], hook=hook, steps=6000)
    assert planner.outcomes[0].result is PickResult.TIMEOUT and "approach" in planner.outcomes[0].reason


def test_stop_during_a_pick_aborts_it_and_opens_the_tool(cfg) -> None:
    seen = {}

    def hook(i, now, inp, ctl):  # noqa: ANN001
        if ctl.pick.current is PickState.LIFT and "stopped" not in seen:
            seen["stopped"] = True
            return replace(inp, commands=(cmd(K.STOP),))
        return inp
    ctl, planner, _ = run(cfg, [job()], hook=hook)
    assert planner.outcomes[0].result is PickResult.ABORTED
    assert not ctl.pick.busy and ctl.cell.state == "idle"


def test_two_picks_in_a_row(cfg) -> None:
    _, planner, _ = run(cfg, [job(), replace(job(), target_id=2)], steps=4000)
    assert [o.result for o in planner.outcomes] == [PickResult.OK, PickResult.OK]
    assert [o.target_id for o in planner.outcomes] == [1, 2]


def test_recipe_reload_waits_for_the_pick_boundary(cfg) -> None:
    new = tuple(replace(r, force_n=11.0) for r in cfg.recipes)
    seen = {}

    def hook(i, now, inp, ctl):  # noqa: ANN001
        if ctl.pick.current is PickState.GRASP and "staged" not in seen:
            seen["staged"] = True  # the reload arrives in the input image, as from the API
            return replace(inp, commands=(Command(CommandKind.RELOAD, "1", 7, recipes=new),))
        if "staged" in seen and ctl.pick.busy:
            seen.setdefault("busy_old", ctl.recipes is not new)
        return inp
    ctl, planner, _ = run(cfg, [job()], hook=hook)
    assert seen["busy_old"]  # not applied in the middle of the pick
    assert ctl.recipes is new and ctl.pending_recipes is None and planner.recipes is new


def test_a_tall_object_is_lifted_clear_before_it_moves_sideways(cfg) -> None:
    # held 10 mm below travel height (a 75 mm carton under the cup): lifting "to travel height"
    # would drag it along the belt; the lift rises lift_min_mm above the grasp first
    at_place: list[float] = []

    def hook(i, now, inp, ctl):  # noqa: ANN001
        if ctl.pick.state == "place" and not at_place:
            at_place.append(inp.robot.z)
        return inp

    sent: list = []
    ctl, planner, _ = run(cfg, [job(grasp_z=-890.0)], hook=hook, sent=sent)
    assert [o.result for o in planner.outcomes] == [PickResult.OK]
    # the lift itself (over the grasp, not the bin move) goes 40 mm above the grasp …
    assert max(c.z for c in sent if c.op.name == "MOVE" and c.x > -200.0) == -850.0
    # … and the bin move starts once it is 25 mm below that: 15 mm above the grasp
    assert at_place and at_place[0] >= -876.0
    # an ordinary pick still lifts to travel height only
    sent = []
    run(cfg, [job()], sent=sent)
    assert max(c.z for c in sent if c.op.name == "MOVE" and c.x > -200.0) == -880.0


def test_an_object_slipping_out_is_noticed_while_the_fingers_still_close(cfg) -> None:
    # the object leaves the fingers as the lift starts; they close on at 200 mm/s and are
    # still far above "empty" when the lift is judged — narrower than at the grasp is enough
    start: list[int] = []

    def hook(i, now, inp, ctl):  # noqa: ANN001
        if ctl.pick.current is PickState.LIFT:
            if not start:
                start.append(now)
            closed = inp.gripper.position_mm - 200.0 * (now - start[0]) / 1e9
            return replace(inp, gripper=replace(inp.gripper, position_mm=max(closed, 0.3), moving=True))
        return inp

    _, planner, _ = run(cfg, [job()], hook=hook)
    o = planner.outcomes[0]
    assert o.result is PickResult.DROPPED and "lift" in o.reason


def _trace_off_along_x(mm: float):  # noqa: ANN202
    """The tool runs ``mm`` downstream of the object through the descent and the trace (a
    command that reached the robot a few ms off the planned time, at belt speed)."""
    def hook(i, now, inp, ctl):  # noqa: ANN001
        if ctl.pick.state == PickState.DESCEND.value:
            return replace(inp, robot=replace(inp.robot, x=inp.robot.x + mm))
        return inp
    return hook


def test_fingers_grasp_within_their_spare_opening_and_not_beyond_it(cfg) -> None:
    # 1.5 mm along the belt: beyond the 1 mm reach rule, within half the fingers' spare
    # (70 - 60) / 2 along a closing axis on the belt, and within the across tolerance off it
    cases = [(dict(), PickResult.TIMEOUT),
             (dict(grip_axis_deg=0.0, grip_width_mm=60.0), PickResult.OK),
             (dict(grip_axis_deg=180.0, grip_width_mm=60.0), PickResult.OK),
             (dict(grip_axis_deg=0.0, grip_width_mm=68.0), PickResult.TIMEOUT),  # 1 mm spare a side
             (dict(grip_axis_deg=90.0, grip_width_mm=68.0), PickResult.OK)]
    for kw, want in cases:
        _, planner, _ = run(cfg, [job(**kw)], hook=_trace_off_along_x(1.5), steps=4000)
        assert [o.result for o in planner.outcomes] == [want], kw
        if want is PickResult.TIMEOUT:
            assert "mm off the object" in planner.outcomes[0].reason


def test_estop_or_guard_mid_pick_halts_in_that_scan_valve_off_belt_stopped(cfg) -> None:
    from cell.core.image import RobotOp
    from cell.fsm.cell_machine import CellState, FaultReason

    for field, value, reason in (("estop", True, FaultReason.ESTOP), ("guard_closed", False, FaultReason.GUARD_OPEN)):
        ctl, planner = make(cfg)
        planner.jobs = [job("suction")]
        io = ScriptedIO(robot_mm_s=ROBOT_MM_S)
        now, pressed, out = 0, False, None
        for i in range(3000):
            io.advance(now)
            inp = io.read()
            if i == 0:
                inp = replace(inp, commands=(cmd(K.START),))
            pressed = pressed or ctl.pick.current is PickState.GRASP  # the valve is open now
            if pressed:
                inp = replace(inp, safety=replace(inp.safety, **{field: value}))
            out = ctl.step(inp, now)
            io.write(out)
            now += 2 * MS
            if pressed:
                break
        assert pressed and out is not None
        # the scan that first saw the input: HALT on the wire, valve off, belt stopped, fault
        assert any(c.op is RobotOp.HALT for c in out.robot)
        assert not out.valve_on and not out.conveyor.run
        assert ctl.cell.current is CellState.FAULT and ctl.cell.fault.reason is reason
        assert [o.result for o in planner.outcomes] == [PickResult.ABORTED]
        # reset refused while it lasts; released (shut) + reset -> idle
        inp = replace(io.read(), safety=replace(io.read().safety, **{field: value}), commands=(cmd(K.RESET),))
        ctl.step(inp, now)
        assert ctl.cell.current is CellState.FAULT
        ctl.step(replace(io.read(), commands=(cmd(K.RESET),)), now + 2 * MS)
        assert ctl.cell.current is CellState.IDLE


def test_an_open_guard_is_allowed_while_idle_and_refuses_the_start(cfg) -> None:
    from cell.fsm.cell_machine import CellState, FaultReason

    ctl, _ = make(cfg)
    io = ScriptedIO(robot_mm_s=ROBOT_MM_S)
    open_guard = replace(io.read().safety, guard_closed=False)
    ctl.step(replace(io.read(), safety=open_guard), 0)
    assert ctl.cell.current is CellState.IDLE  # jogging and maintenance with the guard open
    ctl.step(replace(io.read(), safety=open_guard, commands=(cmd(K.START),)), 2 * MS)
    assert ctl.cell.current is CellState.FAULT and ctl.cell.fault.reason is FaultReason.GUARD_OPEN


def test_the_trace_speed_of_a_trapezoid_is_its_closed_form_and_agrees_with_the_search() -> None:
    """The speed percent at which the robot cruises at the belt's speed: closed form for a
    trapezoid model, the bisection for any other; the two agree within its resolution (but
    at exactly 1 %, where the speed clamp makes every lower speed as fast and rounding decides)."""
    from types import SimpleNamespace

    from cell.fsm.pick_machine import PickMachine, PickTuning
    from cell.track.movetime import TrapezoidMoveTime

    m = PickMachine(PickTuning())
    for model in (TrapezoidMoveTime(5000.0, 50000.0), TrapezoidMoveTime(3000.0, 20000.0, scurve=True)):
        opaque = SimpleNamespace(move_time=lambda p0, p1, k, _m=model: _m(p0, p1, k))  # no closed form
        for mm_s in (1.0, 0.0099 * model.v_max, 0.0101 * model.v_max, 104.0, 0.37 * model.v_max, model.v_max, 2 * model.v_max):
            m.job = SimpleNamespace(move_time=model)  # type: ignore[assignment]
            fast = m._pct_for(mm_s)
            m.job = opaque  # type: ignore[assignment]
            assert abs(fast - m._pct_for(mm_s)) < 1e-5, (model.v_max, mm_s)
    m.job = SimpleNamespace(move_time=TrapezoidMoveTime(5000.0, 50000.0))  # type: ignore[assignment]
    assert m._pct_for(104.0) == 100.0 * 104.0 / 5000.0
