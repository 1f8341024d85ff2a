"""Target filter: plane mapping, ROI/size/confidence, merging across frames."""
from __future__ import annotations

import math

import pytest

from cell.vision.detector import from_box, from_min_area_rect
from cell.vision.filter import FilterConfig, TargetFilter

SHAPE = (600, 800, 3)
MM_PER_PX = 0.5
DT = 100_000_000  # 10 fps


def p2p(u: float, v: float) -> tuple[float, float]:
    return (u * MM_PER_PX, v * MM_PER_PX)


def box_at(x_mm, y_mm, w_mm=40.0, l_mm=80.0, label="metal_can", conf=0.9):
    """An object centred at (x, y) mm, long edge across the belt (image v)."""
    u, v = x_mm / MM_PER_PX, y_mm / MM_PER_PX
    hw, hl = w_mm / MM_PER_PX / 2, l_mm / MM_PER_PX / 2
    return from_box(u - hw, v - hl, u + hw, v + hl, label, conf, 0)


def run(f, frames):
    out = []
    for i, raws in enumerate(frames):
        out += f.update(raws, (i + 1) * DT, SHAPE)
    return out


def test_plane_geometry_of_a_rotated_rect():
    f = TargetFilter(FilterConfig(), p2p)
    d = from_min_area_rect(((400.0, 300.0), (60.0, 100.0), 30.0), "carton", 0.9, 3)
    assert d.width_px == 60 and d.length_px == 100 and d.angle_deg == pytest.approx(30.0)
    x, y, ang, w, ln = f.to_plane(d)
    assert (x, y) == pytest.approx((200.0, 150.0))
    assert (w, ln) == pytest.approx((30.0, 50.0))
    assert ang == pytest.approx(30.0)
    # A plane frame rotated by 90° about the optical axis rotates the grasp axis too.
    f2 = TargetFilter(FilterConfig(), lambda u, v: (-v * 0.5, u * 0.5))
    assert f2.to_plane(d)[2] == pytest.approx(-60.0)
    # Wider-than-long rect from OpenCV: the short edge is chosen.
    d2 = from_min_area_rect(((400.0, 300.0), (100.0, 60.0), 10.0), "carton", 0.9, 3)
    assert d2.width_px == 60 and d2.angle_deg == pytest.approx(100.0 - 180.0)


def test_duplicates_across_frames_merge_with_class_vote():
    f = TargetFilter(FilterConfig(belt_speed_mm_s=100.0, emit="exit"), p2p)
    labels = ["metal_can", "metal_can", "plastic_bottle", "metal_can", "metal_can"]
    frames = [[box_at(60 + 10 * i, 150, label=lab)] for i, lab in enumerate(labels)]
    out = run(f, frames + [[]] * 20)
    assert len(out) == 1
    d = out[0]
    assert d.label == "metal_can" and d.confidence == pytest.approx(0.9 * 4 / 5)
    # Best view: the most central one (u nearest 400 px = 200 mm).
    assert d.x_mm == pytest.approx(100.0) and d.t_exposure_ns == 5 * DT
    assert (d.width_mm, d.length_mm, d.angle_deg) == pytest.approx((40.0, 80.0, 0.0))


def test_confirm_mode_sends_once_at_min_hits():
    f = TargetFilter(FilterConfig(belt_speed_mm_s=100.0, min_hits=2, emit="confirm"), p2p)
    sent = [f.update([box_at(60 + 10 * i, 150)], (i + 1) * DT, SHAPE) for i in range(6)]
    assert [len(s) for s in sent] == [0, 1, 0, 0, 0, 0]
    assert sent[1][0].track_id == 1


def test_touching_objects_stay_apart():
    f = TargetFilter(FilterConfig(belt_speed_mm_s=100.0, emit="exit"), p2p)
    # Two objects side by side across the belt, edges touching (centres 40 mm apart),
    # and a third touching the first along the belt.
    frames = []
    for i in range(4):
        x = 80 + 10 * i
        frames.append([box_at(x, 100, label="metal_can"), box_at(x, 180, label="carton"),
                       box_at(x + 40, 100, w_mm=40, label="fruit")])
    out = run(f, frames + [[]] * 20)
    assert sorted((d.label, round(d.y_mm)) for d in out) == [
        ("carton", 180), ("fruit", 100), ("metal_can", 100)]
    assert len({d.track_id for d in out}) == 3


def test_object_entering_and_leaving_view():
    f = TargetFilter(FilterConfig(belt_speed_mm_s=100.0, emit="exit", min_hits=2), p2p)
    # Enters at the left edge (partial views are rejected), crosses, leaves on the right.
    out = []
    for i in range(65):
        x_mm = -20 + 10 * i
        d = box_at(x_mm, 150)
        vis = d.box[2] > 0 and d.box[0] < 800
        raws = []
        if vis:  # clip like a detector would at the frame edge
            x1, y1, x2, y2 = max(d.box[0], 0), d.box[1], min(d.box[2], 799), d.box[3]
            raws = [from_box(x1, y1, x2, y2, "metal_can", 0.9, 0)]
        out += f.update(raws, (i + 1) * DT, SHAPE)
    assert len(out) == 1
    assert f.rejected["border"] >= 4
    assert out[0].width_mm == pytest.approx(40.0)  # a full view, not a clipped one
    assert f.open_tracks == 0


def test_unknown_speed_is_estimated():
    # 12 mm per frame with a 25 mm gate and no speed given: matching still works and
    # the estimate converges to the belt speed (120 mm/s).
    f = TargetFilter(FilterConfig(emit="exit"), p2p)
    out = run(f, [[box_at(40 + 12 * i, 150)] for i in range(25)] + [[]] * 20)
    assert len(out) == 1
    assert f.velocity_mm_s[0] == pytest.approx(120.0, rel=0.05)
    # Known speed lets a coarse frame rate (40 mm per frame) merge too; without it
    # every frame would be a new object.
    fk = TargetFilter(FilterConfig(belt_speed_mm_s=400.0, emit="exit"), p2p)
    assert len(run(fk, [[box_at(40 + 40 * i, 150)] for i in range(8)] + [[]] * 20)) == 1
    fu = TargetFilter(FilterConfig(emit="exit", min_hits=1), p2p)
    assert len(run(fu, [[box_at(40 + 40 * i, 150)] for i in range(8)] + [[]] * 20)) == 8


def test_roi_size_and_class_confidence():
    cfg = FilterConfig(min_hits=1, emit="confirm", roi_across_mm=(50.0, 250.0), min_width_mm=20.0,
                       max_length_mm=150.0, class_confidence=(("bag", 0.8),))
    f = TargetFilter(cfg, p2p)
    raws = [
        box_at(100, 20, l_mm=30),  # off the belt (across < 50)
        box_at(150, 150, w_mm=10, l_mm=30),  # too narrow
        box_at(200, 150, l_mm=200),  # too long
        box_at(250, 150, label="bag", conf=0.7),  # bag needs 0.8
        box_at(300, 150, label="metal_can", conf=0.7),  # default 0.3 is fine
    ]
    out = f.update(raws, DT, SHAPE)
    assert [d.label for d in out] == ["metal_can"]
    assert f.rejected == {"roi": 1, "size": 2, "confidence": 1}
    # Belt running along image v: ROI is measured across it, i.e. along x.
    f2 = TargetFilter(FilterConfig(min_hits=1, emit="confirm", belt_direction_deg=90.0,
                                   roi_across_mm=(-250.0, -50.0)), p2p)
    assert len(f2.update([box_at(100, 150), box_at(20, 150, l_mm=30)], DT, SHAPE)) == 1


def test_flush_sends_pending():
    f = TargetFilter(FilterConfig(belt_speed_mm_s=100.0, emit="exit"), p2p)
    run(f, [[box_at(60 + 10 * i, 150)] for i in range(3)])
    out = f.flush()
    assert len(out) == 1 and f.open_tracks == 0
    with pytest.raises(ValueError):
        TargetFilter(FilterConfig(emit="never"), p2p)
    assert math.isinf(FilterConfig().roi_along_mm[1])


def magnified_views(box, nadir, h_mm, x0, y, n=20):
    """``n`` views of a 60 x 120 mm object moving 10 mm per frame along x, its outline seen
    ``h_mm`` above the belt: magnified by k = H / (H - h) about the camera's nadir.  Returns
    the frames and the true centres (footprint) per frame."""
    k = nadir[2] / (nadir[2] - h_mm)
    frames, true_pos = [], []
    for i in range(n):
        x = x0 + 10 * i
        true_pos.append((x, y))
        qx, qy = nadir[0] + k * (x - nadir[0]), nadir[1] + k * (y - nadir[1])
        frames.append([box(qx, qy, 60 * k, 120 * k)])
    return frames, true_pos


def the_object_where_it_is(out, true_pos):
    """The one object of ``magnified_views``, at its footprint centre and true size."""
    assert len(out) == 1
    d = out[0]
    i = d.t_exposure_ns // DT - 1
    assert (d.x_mm, d.y_mm) == pytest.approx(true_pos[i], abs=0.3)
    assert (d.width_mm, d.length_mm) == pytest.approx((60.0, 120.0), abs=0.3)
    return d


@pytest.mark.parametrize("mode", ["auto", "prior"])
def test_parallax_from_motion_and_prior(mode):
    # Camera 800 mm above (200, 150); a 60 mm wide can whose outline is seen 48 mm up
    # (the prior's 0.8 × width) appears magnified by k about the nadir.
    N = (200.0, 150.0, 800.0)
    cfg = FilterConfig(belt_speed_mm_s=100.0, emit="exit", camera_centre_mm=N, parallax=mode)
    f = TargetFilter(cfg, p2p)
    # true centre (footprint) 50 mm off the nadir across
    frames, true_pos = magnified_views(lambda x, y, w, ln: box_at(x, y, w_mm=w, l_mm=ln), N, 48.0, 60.0, 100.0)
    d = the_object_where_it_is(run(f, frames + [[]] * 20), true_pos)
    # Without the camera centre the outline's apparent position is off by several mm.
    f0 = TargetFilter(FilterConfig(belt_speed_mm_s=100.0, emit="exit"), p2p)
    d0 = run(f0, frames + [[]] * 20)[0]
    assert abs(d0.y_mm - 100.0) > 2.5


@pytest.mark.parametrize("h_mm, raised", [(48.0, 0.0), (52.0, 0.0), (90.0, 42.0)])
def test_an_object_lying_on_another_says_how_high(h_mm, raised):
    # The can's prior outline height is 48 mm (0.8 x 60): seen at 90 mm, it lies on
    # something 42 mm tall; a few mm above its prior is scatter, not a support.
    N = (200.0, 150.0, 800.0)
    cfg = FilterConfig(belt_speed_mm_s=100.0, emit="exit", camera_centre_mm=N)
    frames, _ = magnified_views(lambda x, y, w, ln: box_at(x, y, w_mm=w, l_mm=ln), N, h_mm, 60.0, 100.0)
    (d,) = run(TargetFilter(cfg, p2p), frames + [[]] * 20)
    assert d.raised_mm == pytest.approx(raised, abs=1.0)
    # a height from the prior alone says nothing about a support
    (d,) = run(TargetFilter(FilterConfig(belt_speed_mm_s=100.0, emit="exit", camera_centre_mm=N,
                                         parallax="prior"), p2p), frames + [[]] * 20)
    assert d.raised_mm == 0.0


def test_a_fragment_of_a_known_object_starts_no_new_one():
    """A cut through a cluster at the frame edge leaves a piece of an object whose centre is
    beyond the merge gate but inside the object's outline: not a second object."""
    f = TargetFilter(FilterConfig(belt_speed_mm_s=100.0, emit="exit"), p2p)
    frames = [[box_at(60 + 10 * i, 150, w_mm=60, l_mm=160)] for i in range(6)]
    # Next frames: only the piece 50 mm off-centre across the belt (half its length) is seen.
    frames += [[box_at(60 + 10 * i, 200, w_mm=60, l_mm=60)] for i in range(6, 10)]
    out = run(f, frames + [[]] * 20)
    assert len(out) == 1
    assert out[0].y_mm == pytest.approx(150.0) and out[0].length_mm == pytest.approx(160.0)
    assert f.rejected["fragment"] >= 1


def test_an_object_seen_off_centre_rejoins_its_track():
    """A whole view that jumped past the gate (the object was merged with a neighbour for a
    few frames) but lies inside the predicted outline continues the same object."""
    f = TargetFilter(FilterConfig(belt_speed_mm_s=100.0, emit="exit", max_missed=5), p2p)
    frames = [[box_at(60 + 10 * i, 150, w_mm=60, l_mm=160)] for i in range(5)]
    frames += [[]] * 2 + [[box_at(60 + 10 * i + 28, 150, w_mm=60, l_mm=160)]
                          for i in range(7, 12)]
    out = run(f, frames + [[]] * 20)
    assert len(out) == 1 and len({d.track_id for d in out}) == 1


@pytest.mark.parametrize("fit", [4, 0])
def test_centre_from_the_line_through_all_views(fit):
    """A detector whose centres jitter: the line through every view (the belt moves objects
    on straight lines) places the object better than its best view alone."""
    f = TargetFilter(FilterConfig(belt_speed_mm_s=100.0, emit="exit", fit_min_views=fit), p2p)
    jitter = [6.0, -6.0, 5.0, -5.0, 6.0, -6.0, 5.0, -5.0, 6.0, -6.0]
    frames = [[box_at(100 + 10 * i + j / 2, 150 + j)] for i, j in enumerate(jitter)]
    out = run(f, frames + [[]] * 20)
    assert len(out) == 1
    t = out[0].t_exposure_ns / DT - 1  # frame index of the best view
    err = math.hypot(out[0].x_mm - (100 + 10 * t), out[0].y_mm - 150)
    assert (err < 2.5) if fit else (err > 5.0)


def test_belt_along_image_v_turned_camera():
    """The camera turned 90° on its mount: the belt runs along image v.  Merging, the
    parallax estimate from motion and the fragment rule hold in any orientation."""
    def p2p_v(u: float, v: float) -> tuple[float, float]:
        return (v * MM_PER_PX, -u * MM_PER_PX)  # plane x (along the belt) = image v

    def box_v(x_mm, y_mm, w_mm, l_mm):  # long edge across the belt (image u)
        u, v = -y_mm / MM_PER_PX, x_mm / MM_PER_PX
        hw, hl = w_mm / MM_PER_PX / 2, l_mm / MM_PER_PX / 2
        return from_box(u - hl, v - hw, u + hl, v + hw, "metal_can", 0.9, 0)

    N = (150.0, -200.0, 800.0)  # nadir at the image centre (u 400, v 300)
    cfg = FilterConfig(belt_speed_mm_s=100.0, emit="exit", camera_centre_mm=N)
    f = TargetFilter(cfg, p2p_v)
    frames, true_pos = magnified_views(box_v, N, 48.0, 50.0, -150.0)
    d = the_object_where_it_is(run(f, frames + [[]] * 20), true_pos)
    assert d.angle_deg == pytest.approx(0.0, abs=0.5)  # grasp axis along the belt


def test_each_frame_says_which_object_each_detection_joined():
    f = TargetFilter(FilterConfig(belt_speed_mm_s=100.0, min_hits=2, emit="confirm"), p2p)
    sent = []
    for i in range(4):
        a, b = box_at(60 + 10 * i, 100), box_at(60 + 10 * i, 250, label="carton")
        off = box_at(60 + 10 * i, 150, conf=0.01)  # below the confidence floor: joins nothing
        sent += f.update([a, b, off], (i + 1) * DT, SHAPE)
        ids = f.frame_tracks
        assert set(ids) == {id(a), id(b)} and ids[id(a)] != ids[id(b)]
        if i == 0:
            first = (ids[id(a)], ids[id(b)])
        assert (ids[id(a)], ids[id(b)]) == first  # the same objects, frame after frame
    # what the cell tracks carries the same number (Detection.track_id → Target.track_id)
    assert {d.track_id for d in sent} == set(first)
    f.update([], 5 * DT, SHAPE)
    assert f.frame_tracks == {}


def test_the_cells_size_gate_keeps_every_object_a_recipe_would_take():
    """The filter's size gate is against noise; the recipes say what is plausible. A bag 210 mm
    across (its recipe takes up to 240) was dropped by the gate's 200 mm before."""
    from dataclasses import replace

    from cell.bench.simcalib import run_sim_calibration
    from cell.config.loader import load_config
    from cell.engine.live import vision_parts
    from cell.sim.scenario import load_scenario

    cfg = load_config()
    fcfg, _ = vision_parts(cfg, run_sim_calibration(load_scenario("paper-clean"), 101).calib)
    for r in cfg.recipes:
        assert fcfg.max_width_mm >= r.width_range_mm[1] and fcfg.max_length_mm >= r.length_range_mm[1], r.category
    f = TargetFilter(replace(fcfg, min_hits=1, emit="confirm", belt_direction_deg=0.0, belt_speed_mm_s=None,
                             roi_across_mm=(-math.inf, math.inf), border_margin_px=0.0), p2p)
    out = f.update([box_at(200, 150, w_mm=210.0, l_mm=254.0, label="bag", conf=0.99)], DT, SHAPE)
    assert [d.label for d in out] == ["bag"] and out[0].width_mm > 200.0
