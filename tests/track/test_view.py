"""The tracker as a display sees it (cell.track.view), from a real planner."""
import math

import pytest

from cell.bench.track_cell import nominal_frame
from cell.core.image import EncoderIn, Health, InputImage, RobotIn
from cell.track.view import belt_view

from .conftest import KE, det

config = pytest.importorskip("cell.config.loader")


def test_the_view_places_targets_where_the_belt_has_carried_them() -> None:
    from cell.track.planner import TrackingPlanner

    cfg = config.load_config()
    pl = TrackingPlanner(cfg, nominal_frame())
    recipe = next(r for r in cfg.recipes if r.tool == "gripper" and r.width_range_mm[0] <= 60 <= r.width_range_mm[1]
                  and r.length_range_mm[0] <= 200 <= r.length_range_mm[1])
    label = sorted(recipe.labels)[0]
    t0, v = 1_000_000_000, 104.0
    robot = RobotIn(x=0.0, y=0.0, z=-790.0, health=Health.OK, powered=True)
    assert belt_view(pl, t0).targets == ()
    seen = []
    job = None
    for i in range(1200):
        now = t0 + i * 10_000_000
        enc = EncoderIn(count=v * i * 0.01 / KE, t_ns=now, health=Health.OK)
        dets = (det(t0 + 5_000_000, 0.0, 0.0, label=label),) if i == 10 else ()
        pl.observe(InputImage(encoder=enc, robot=robot, detections=dets), now)
        if i in (20, 120):
            (t,) = belt_view(pl, now).targets
            seen.append(t)
        job = job or pl.next_job(InputImage(encoder=enc, robot=robot), now)
        if job is not None:
            break
    a, b = seen
    assert a.label == label and a.state in ("new", "queued") and not a.picking
    assert b.bx_mm - a.bx_mm == pytest.approx(v * 1.0, rel=0.02)  # 100 scans of 10 ms at v mm/s
    view = belt_view(pl, now)
    assert view.speed_mm_s == pytest.approx(v, rel=0.02)
    assert view.upstream_mm == pl.params.upstream_mm and view.downstream_mm == pl.params.downstream_mm
    (t,) = view.targets
    assert t.picking and t.state == "assigned" and t.id == job.target_id
    d = view.as_dict()
    assert d["targets"][0]["picking"] is True and math.isfinite(d["targets"][0]["bx_mm"])


def test_a_planner_without_a_belt_has_no_view() -> None:
    class Synthetic:
        pass
    assert belt_view(Synthetic(), 0) is None
