"""A round object's closing axis turns away from a touching neighbour; a blocked elongated object waits."""
from __future__ import annotations

import math

from cell.track.params import RecipeView, recipe_book
from cell.track.schedule import InterceptPolicy
from cell.track.targets import Target, TargetState
from cell.track.tools import choose_tool


def _t(tid, label, bx0, by, w, ln, angle=0.0):
    return Target(id=tid, label=label, confidence=0.9, bx0=bx0, by=by, angle_b=angle, width_mm=w,
                  length_mm=ln, t_first_ns=0, t_last_ns=0, s_exposure=0.0, board_x=0.0, board_y=0.0,
                  state=TargetState.QUEUED)


def test_fruit_axis_turns_away_from_a_touching_neighbour(params, bmap):
    book = recipe_book([RecipeView("fruit", frozenset({"fruit"}), tool="gripper", bin="residual"),
                        RecipeView("plastic", frozenset({"plastic_bottle"}), tool="gripper", bin="plastic")])
    pol = InterceptPolicy(params, book, bmap, in_workspace=lambda *a: True)
    fruit = _t(1, "fruit", 1000.0, 0.0, 70.0, 74.0, angle=0.0)  # closing along belt x
    # a bottle touching the fruit downstream, lying across the belt: the +x finger lands on it
    bottle = _t(2, "plastic_bottle", 1000.0 + 37.0 + 33.0, 0.0, 66.0, 200.0, angle=0.0)
    choice, _ = choose_tool(fruit, book, params, pol.tools, bmap)
    turned, clear = pol._clear_axis(fruit, choice, [fruit, bottle])
    assert clear
    assert turned.grasp_axis_deg != choice.grasp_axis_deg
    # the new axis is roughly across the belt (away from the bottle), the opening follows the
    # fruit's extent there and keeps the 10 % rule
    d = (turned.grasp_axis_deg - choice.grasp_axis_deg) % 180.0
    assert 45.0 <= d <= 135.0
    assert turned.opening_mm <= 1.1 * 74.0 + 1e-9
    # alone, it keeps the detected axis
    assert pol._clear_axis(fruit, choice, [fruit]) == (choice, True)


def test_elongated_objects_keep_their_axis(params, bmap):
    book = recipe_book([RecipeView("plastic", frozenset({"plastic_bottle"}), tool="gripper", bin="plastic")])
    pol = InterceptPolicy(params, book, bmap, in_workspace=lambda *a: True)
    a = _t(1, "plastic_bottle", 1000.0, 0.0, 65.0, 200.0)
    b = _t(2, "plastic_bottle", 1000.0 + 66.0, 0.0, 65.0, 200.0)
    choice, _ = choose_tool(a, book, params, pol.tools, bmap)
    # side by side along the closing axis: the fingers of either land on the other
    assert pol._clear_axis(a, choice, [a, b]) == (choice, False)
    assert math.isfinite(choice.opening_mm)
    assert pol._clear_axis(a, choice, [a]) == (choice, True)


def test_a_finger_blocked_target_is_picked_after_its_free_neighbour(params, bmap):
    from .conftest import run_belt

    book = recipe_book([RecipeView("plastic", frozenset({"plastic_bottle"}), tool="gripper", bin="plastic")])
    pol = InterceptPolicy(params, book, bmap, in_workspace=lambda *a: True)
    belt = run_belt(100.0)  # at 2 s, 100 mm travelled
    now = 2_000_000_000
    s_now = belt.position_at(now)
    # b is further downstream (first by deadline), closing along the belt; a bottle lying along
    # the belt just upstream of it is where b's upstream finger would land.  The blocker's own
    # fingers close across the belt, clear of b: it is taken first, then b.
    bx = params.upstream_mm + 300.0 - s_now
    b = _t(1, "plastic_bottle", bx, 0.0, 65.0, 200.0, angle=0.0)
    blocker = _t(2, "plastic_bottle", bx - 32.5 - 5.0 - 100.0, 0.0, 65.0, 200.0, angle=math.pi / 2)
    assert pol._clear_axis(b, choose_tool(b, book, params, pol.tools, bmap)[0], [b, blocker])[1] is False
    plan = pol.choose(now, (0.0, 0.0, -790.0, 0.0), [b, blocker], belt)
    assert plan is not None and plan.target_id == blocker.id
    plan = pol.choose(now, (0.0, 0.0, -790.0, 0.0), [b], belt)
    assert plan is not None and plan.target_id == b.id


def _brute_clear_axis(pol, t, choice, others):
    """The finger check without pruning: every neighbour, every angle (the oracle)."""
    import math as m
    from dataclasses import replace

    w, ln, tools = t.width_mm, t.length_mm, pol.tools
    near = [o for o in others if abs(o.bx0 - t.bx0) < 250.0 and abs(o.by - t.by) < 250.0]
    if not near:
        return choice, True
    margin = min(max(pol.book[t.label].opening_margin, 0.0), tools.max_margin)

    def extent(a):
        if ln <= tools.round_ratio * w:  # round: its diameter along any axis
            return ln
        d = a - t.angle_b
        return m.hypot(w * m.cos(d), ln * m.sin(d))

    def clearance(a):
        half = min(extent(a) * (1.0 + margin), tools.max_opening_mm) / 2.0 + pol.finger_mm
        best = m.inf
        for o in near:
            cu, su = m.cos(o.angle_b), m.sin(o.angle_b)
            for sgn in (-1.0, 1.0):
                px = t.bx0 + sgn * half * m.cos(a) - o.bx0
                py = t.by + sgn * half * m.sin(a) - o.by
                pu, pv = px * cu + py * su, -px * su + py * cu
                best = min(best, max(abs(pu) - o.width_mm / 2.0, abs(pv) - o.length_mm / 2.0))
        return best

    a0 = t.angle_b
    c0 = clearance(a0)
    if c0 >= pol.clear_mm:
        return choice, True
    if ln > tools.round_ratio * w:
        return choice, False
    best_a, best_c = a0, c0
    for k in range(1, 12):
        a = a0 + m.radians(15.0 * k)
        c = clearance(a)
        if c > best_c + 1.0:
            best_a, best_c = a, c
    if best_a == a0:
        return choice, False
    opening = min(extent(best_a) * (1.0 + margin), tools.max_opening_mm)
    return (replace(choice, grasp_axis_deg=m.degrees(pol.map.robot_yaw(best_a)), opening_mm=opening),
            best_c >= pol.clear_mm)


def test_pruned_finger_check_agrees_with_every_neighbour_checked(params, bmap):
    """The check stops at the first neighbour whose lower bound cannot beat the nearest found;
    on 400 random crowded scenes it gives exactly what checking every neighbour gives."""
    import random

    book = recipe_book([RecipeView("fruit", frozenset({"fruit"}), tool="gripper", bin="residual"),
                        RecipeView("plastic", frozenset({"plastic_bottle"}), tool="gripper", bin="plastic")])
    pol = InterceptPolicy(params, book, bmap, in_workspace=lambda *a: True)
    rng = random.Random(7)
    turned = blocked = 0
    for k in range(400):
        label = "fruit" if k % 2 else "plastic_bottle"
        w = rng.uniform(55.0, 80.0)
        t = _t(1, label, 1000.0, 0.0, w, w * rng.uniform(1.0, 1.1) if label == "fruit" else 200.0,
               angle=rng.uniform(-math.pi, math.pi))
        others = [_t(2 + i, "plastic_bottle", 1000.0 + rng.uniform(-200.0, 200.0),
                     rng.uniform(-200.0, 200.0), rng.uniform(30.0, 90.0), rng.uniform(60.0, 220.0),
                     angle=rng.uniform(-math.pi, math.pi)) for i in range(rng.randint(1, 12))]
        choice, _ = choose_tool(t, book, params, pol.tools, bmap)
        got = pol._clear_axis(t, choice, [t] + others)
        assert got == _brute_clear_axis(pol, t, choice, others), k
        turned += got[0] != choice
        blocked += not got[1]
    assert turned > 10 and blocked > 10  # the scenes exercise both outcomes
