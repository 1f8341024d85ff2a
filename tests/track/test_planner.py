import math

import pytest

from cell.core.image import EncoderIn, Health, InputImage, RobotIn
from cell.bench.track_cell import nominal_frame
from cell.track.params import window_from_frame

from .conftest import KE, det

config = pytest.importorskip("cell.config.loader")
pm = pytest.importorskip("cell.fsm.pick_machine")


@pytest.fixture(scope="module")
def cfg():
    from dataclasses import replace

    c = config.load_config()
    return replace(c, policy=replace(c.policy, retries=1))  # the retry path is under test


def test_tracking_planner_end_to_end(cfg):
    from cell.track.planner import TrackingPlanner

    frame = nominal_frame()
    pl = TrackingPlanner(cfg, frame)
    up, down = window_from_frame(frame)
    assert (pl.params.upstream_mm, pl.params.downstream_mm) == pytest.approx((up, down))
    # a gripper recipe for which the test detection (60 x 200 mm) is a plausible size
    recipe = next(r for r in cfg.recipes if r.tool == "gripper" and r.width_range_mm[0] <= 60 <= r.width_range_mm[1]
                  and r.length_range_mm[0] <= 200 <= r.length_range_mm[1])
    label = sorted(recipe.labels)[0]
    t0 = 1_000_000_000
    v = 104.0
    robot = RobotIn(x=0.0, y=0.0, z=-790.0, health=Health.OK, powered=True)
    job = None
    c, s = math.cos(frame.theta), math.sin(frame.theta)
    for i in range(1200):  # 12 s, 10 ms scans
        now = t0 + i * 10_000_000
        enc = EncoderIn(count=v * i * 0.01 / KE, t_ns=now, health=Health.OK)
        dets = (det(t0 + 5_000_000, 0.0, 0.0, label=label),) if i == 10 else ()
        pl.observe(InputImage(encoder=enc, robot=robot, detections=dets), now)
        job = pl.next_job(InputImage(encoder=enc, robot=robot), now)
        if job is not None:
            break
    assert job is not None and isinstance(job, pm.PickJob)
    assert job.category == recipe.category and job.bin_xyz == tuple(cfg.bins[recipe.bin].at)
    assert job.travel_z == cfg.robot.safe_z_mm and job.force_n == recipe.force_n
    assert job.script is None  # intercept: the pick machine follows job.track
    assert pl.target_count() == 1
    # tracked at the belt's speed once in the window, held at the entry point before
    tw = pl.plan.t_window_ns
    # started before the object is in the window: it must not descend / close before it is
    if tw > pl.plan.t_plan_ns:
        assert job.track_from_ns == tw and job.descend_at_ns <= tw
        assert job.descend_at_ns >= pl.plan.t_plan_ns
    else:
        assert job.track_from_ns == 0 and job.descend_at_ns == 0
    x1, y1 = job.track(tw)
    x2, y2 = job.track(tw + 1_000_000_000)
    assert math.hypot(x2 - x1, y2 - y1) == pytest.approx(v, rel=0.01)
    assert job.track(tw - 500_000_000) == pytest.approx((x1, y1))
    # a failed grasp goes back to the queue once (retries: 1), then it is missed
    out = pm.PickOutcome(job.target_id, job.category, job.tool, pm.PickResult.EMPTY_GRASP,
                         "nothing", now, now)
    pl.finished(out, now)
    assert pl.tracking.table.get(job.target_id).state == "queued"
    pl.tracking.table.assign(job.target_id)
    pl.finished(out, now)
    assert pl.target_count() == 0
    (ev,) = pl.observe(InputImage(encoder=EncoderIn(count=0, t_ns=now, health=Health.OK)), now)
    assert ev.name == "target.gone" and ev.as_dict()["reason"] == "empty_grasp"
    assert ev.as_dict()["category"] == recipe.category


def test_a_baseline_job_carries_the_reference_policys_moves(cfg):
    from dataclasses import replace

    from cell.track.planner import TrackingPlanner
    from cell.track.schedule import Stage

    pl = TrackingPlanner(cfg, nominal_frame(), policy="baseline")
    label = min(next(r for r in cfg.recipes if r.tool == "gripper" and r.width_range_mm[0] <= 60 <= r.width_range_mm[1]
                     and r.length_range_mm[0] <= 200 <= r.length_range_mm[1]).labels)
    robot = RobotIn(x=0.0, y=0.0, z=-790.0, health=Health.OK, powered=True)
    t0, job = 1_000_000_000, None
    for i in range(3000):  # 30 s, 10 ms scans: the object rides past the upstream line
        now = t0 + i * 10_000_000
        inp = InputImage(encoder=EncoderIn(count=104.0 * i * 0.01 / KE, t_ns=now, health=Health.OK),
                         robot=robot)
        pl.observe(replace(inp, detections=(det(t0 + 5_000_000, 0.0, 0.0, label=label),) if i == 10 else ()), now)
        job = pl.next_job(inp, now)
        if job is not None:
            break
    assert job is not None and job.script is not None
    pol, belt = pl.tracking.policy, pl.tracking.belt
    for st in (Stage.APPROACH, Stage.DESCEND, Stage.GRASP):  # the policy's moves, as it gives them
        assert job.script.move(st.value, now, robot) == pol.move_for(pl.plan, st, now, belt, robot)
    tick = pl.params.baseline_tick_ns
    assert job.script.tick(10**6 * tick) and not job.script.tick(10**6 * tick + 2_000_000)


def test_closed_loop_through_the_pick_machine(cfg):
    from cell.bench.track_loop import run_machine_loop

    r = run_machine_loop(cfg, "intercept", seconds=15.0, belt_mm_s=300.0, rate_per_s=2.0,
                         seed=4, reach_tol_mm=1.0)
    assert r["attempted"] >= 8
    assert r["ok_truth"] >= 0.9 * r["attempted"]
    assert abs(r["ok_self"] - r["ok_truth"]) <= 1
    assert r["refused"] == 0  # never a move outside the workspace


def test_feed_planner_keeps_about_n_targets(cfg):
    from cell.bench.track import FeedPlanner

    fp = FeedPlanner(cfg, 50)
    ke = 1.0 / cfg.belt.counts_per_mm
    seen = []
    for i in range(6000):  # 30 s of 5 ms scans at 104 mm/s: the belt turns over twice
        now = 10**9 + i * 5_000_000
        enc = EncoderIn(count=104.0 * now * 1e-9 / ke, t_ns=now, health=Health.OK)
        fp.observe(InputImage(encoder=enc, detections=fp.feed(now)), now)
        if i > 100 and i % 500 == 0:
            seen.append(fp.target_count())
    assert min(seen) >= 45 and max(seen) <= 52


def test_policy_min_confidence_gates_picking(cfg):
    from dataclasses import replace as _replace

    from cell.track.planner import TrackingPlanner

    strict = _replace(cfg, policy=_replace(cfg.policy, min_confidence=0.9),
                      vision=_replace(cfg.vision, min_confidence=0.3))
    assert TrackingPlanner(strict, nominal_frame()).params.min_confidence == 0.9
    loose = _replace(strict, policy=_replace(strict.policy, min_confidence=0.1))
    assert TrackingPlanner(loose, nominal_frame()).params.min_confidence == 0.3  # the vision floor


def test_an_idle_planner_replans_on_change_not_every_scan(cfg):
    """With nothing startable, next_job asks the scheduler again only when the table changes,
    when a waiting plan becomes startable, or after replan_s; the answer is the same job."""
    from cell.track.planner import TrackingPlanner

    frame = nominal_frame()
    recipe = next(r for r in cfg.recipes if r.tool == "gripper" and r.width_range_mm[0] <= 60 <= r.width_range_mm[1]
                  and r.length_range_mm[0] <= 200 <= r.length_range_mm[1])
    label = sorted(recipe.labels)[0]
    robot = RobotIn(x=0.0, y=0.0, z=-790.0, health=Health.OK, powered=True)
    v, t0 = 104.0, 1_000_000_000

    def run(replan_s):
        pl = TrackingPlanner(cfg, frame, replan_s=replan_s)
        calls = []
        choose = pl.tracking.policy.choose
        pl.tracking.policy.choose = lambda *a, **k: calls.append(a[0]) or choose(*a, **k)
        # the camera sees the object 300 mm upstream of the window; later views refine it
        up, _ = window_from_frame(frame)
        for i in range(2000):  # 2 ms scans
            now = t0 + i * 2_000_000
            enc = EncoderIn(count=v * i * 0.002 / KE, t_ns=now, health=Health.OK)
            dets = ()
            if 50 <= i < 400 and i % 33 == 17:  # a view every 66 ms, exposed 1 ms before
                te = now - 1_000_000
                # in belt x at scan 50 the object is 300 mm before the line; it rides along
                bx = up - 300.0 + v * (te - t0 - 100_000_000) * 1e-9
                c, s = math.cos(frame.theta), math.sin(frame.theta)
                dets = (det(te, c * bx, s * bx, label=label),)
            inp = InputImage(encoder=enc, robot=robot, detections=dets)
            pl.observe(inp, now)
            job = pl.next_job(InputImage(encoder=enc, robot=robot), now)
            if job is not None:
                return job, now, calls
        return None, None, calls

    job0, at0, every = run(0.0)  # re-plan every scan: the old behaviour
    job1, at1, gated = run(0.05)
    assert job0 is not None and job1 is not None
    assert job1.target_id == job0.target_id
    assert abs(at1 - at0) <= 2_000_000  # started in the same scan, or the next
    assert len(gated) < len(every) / 5
    # between two looks: at most replan_s, unless the table changed
    gaps = [b - a for a, b in zip(gated, gated[1:])]
    assert max(gaps) <= 50_000_000


def _run_to_job(pl, cfg, frame, deferred: bool, label: str, scans: int = 1200):
    """Scans of 10 ms with one detection at scan 10; with ``deferred`` the search runs between
    scans (``propose``) and its offer is the next scan's ``inp.plan``, as the runtime does it.
    Returns (job, the scan it started in, offers seen)."""
    t0 = 1_000_000_000
    robot = RobotIn(x=0.0, y=0.0, z=-790.0, health=Health.OK, powered=True)
    offer, offers = None, 0
    for i in range(scans):
        now = t0 + i * 10_000_000
        enc = EncoderIn(count=104.0 * i * 0.01 / KE, t_ns=now, health=Health.OK)
        dets = (det(t0 + 5_000_000, 0.0, 0.0, label=label),) if i == 10 else ()
        pl.observe(InputImage(encoder=enc, robot=robot, detections=dets), now)
        job = pl.next_job(InputImage(encoder=enc, robot=robot, plan=offer), now)
        if job is not None:
            return job, i, offers
        offer = pl.propose(robot, now + 10_000_000) if deferred else None
        offers += offer is not None
    return None, scans, offers


def _gripper_label(cfg) -> str:
    recipe = next(r for r in cfg.recipes if r.tool == "gripper" and r.width_range_mm[0] <= 60 <= r.width_range_mm[1]
                  and r.length_range_mm[0] <= 200 <= r.length_range_mm[1])
    return sorted(recipe.labels)[0]


def test_a_deferred_planner_starts_only_what_an_offer_brings(cfg):
    """The search runs outside the step: the step starts the offered plan (the same pick the
    inline planner starts, one scan later) and never searches itself."""
    from cell.track.planner import TrackingPlanner

    frame = nominal_frame()
    label = _gripper_label(cfg)
    inline, i_inline, _ = _run_to_job(TrackingPlanner(cfg, frame), cfg, frame, False, label)
    pl = TrackingPlanner(cfg, frame, deferred=True)
    calls = []
    choose = pl.tracking.policy.choose
    pl.tracking.policy.choose = lambda *a, **k: calls.append(1) or choose(*a, **k)
    job, i_def, offers = _run_to_job(pl, cfg, frame, True, label)
    assert inline is not None and job is not None
    # made after a scan for the next one's time: the same scan as inline, or one later when
    # what opened the way (a detection) arrived in the scan itself
    assert offers >= 1 and i_def in (i_inline, i_inline + 1)
    assert (job.target_id, job.category, job.tool, job.bin_xyz) == \
        (inline.target_id, inline.category, inline.tool, inline.bin_xyz)
    assert pl.tracking.table.get(job.target_id).state == "assigned"
    n = len(calls)
    # with a pick running nothing more is searched, and a step without an offer starts nothing
    assert pl.propose(RobotIn(health=Health.OK, powered=True), 99 * 10 ** 9) is None and len(calls) == n
    assert pl.next_job(InputImage(), 99 * 10 ** 9) is None and len(calls) == n


def test_an_offer_for_a_target_that_left_or_an_old_offer_starts_nothing(cfg):
    from dataclasses import replace

    from cell.core.image import PlanOffer
    from cell.track.planner import TrackingPlanner

    frame = nominal_frame()
    label = _gripper_label(cfg)
    pl = TrackingPlanner(cfg, frame, deferred=True)
    job, i, _ = _run_to_job(pl, cfg, frame, True, label)
    assert job is not None
    plan = pl.plan
    table = pl.tracking.table
    table.release(job.target_id)
    pl.plan = None
    now = plan.t_plan_ns
    # too old: made more than two scan periods before the scan that reads it
    old = PlanOffer(now - int(2.5 * cfg.timing.scan_period_ms * 1e6), plan)
    assert pl.next_job(InputImage(plan=old), now) is None
    assert table.get(job.target_id).state == "queued"
    # the reasons found by the search are applied by the step, even with no plan
    notes = PlanOffer(now, None, ((job.target_id, "outranked", False), (-1, "budget", True)))
    assert pl.next_job(InputImage(plan=notes), now) is None
    assert table.get(job.target_id).reason == "outranked" and pl.tracking.policy.rejects.get("budget") == 1
    table.mark_missed(job.target_id, "gone", now)
    assert pl.next_job(InputImage(plan=replace(old, at_ns=now)), now) is None  # its target has left
