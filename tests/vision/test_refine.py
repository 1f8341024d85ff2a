"""Box refinement: an axis-aligned detector box becomes the object's turned rectangle."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from cell.vision.detector import from_box, from_min_area_rect
from cell.vision.refine import BoxRefiner


def belt(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.full((600, 800, 3), (70, 72, 68), np.uint8)
    return np.clip(img + rng.normal(0, 3.0, (600, 800, 1)), 0, 255).astype(np.uint8)


def draw(img, rect, colour=(200, 170, 120)):
    cv2.fillConvexPoly(img, np.round(cv2.boxPoints(rect)).astype(np.int32), colour, cv2.LINE_AA)


def box_of(rect) -> tuple[float, float, float, float]:
    p = cv2.boxPoints(rect)
    return float(p[:, 0].min()), float(p[:, 1].min()), float(p[:, 0].max()), float(p[:, 1].max())


@pytest.mark.parametrize("angle", [0.0, 30.0, 45.0, -60.0])
def test_a_turned_bottle_gets_its_own_width_and_angle(angle):
    rect = ((400.0, 300.0), (200.0, 60.0), angle)
    img = belt()
    draw(img, rect)
    raw = from_box(*box_of(rect), "plastic_bottle", 0.7, 0)
    (d,) = BoxRefiner().refine(img, [raw])
    want = from_min_area_rect(rect, "plastic_bottle", 0.7, 0)
    assert d.width_px == pytest.approx(60, abs=4) and d.length_px == pytest.approx(200, abs=4)
    assert (d.angle_deg - want.angle_deg + 90) % 180 - 90 == pytest.approx(0, abs=2)
    assert (d.cx, d.cy) == pytest.approx((400, 300), abs=2)
    assert d.label == "plastic_bottle" and d.confidence == 0.7 and d.box == raw.box
    if abs(angle) >= 30:  # what the box alone said: far too wide for a gripper
        assert raw.width_px > 100


def test_a_box_without_one_clear_outline_stays_as_it_was():
    img = belt()
    draw(img, ((300.0, 300.0), (40.0, 40.0), 0.0))  # two small things in one big box
    draw(img, ((420.0, 300.0), (40.0, 40.0), 0.0))
    pile = from_box(260.0, 240.0, 460.0, 360.0, "carton", 0.6, 3)
    empty = from_box(600.0, 100.0, 700.0, 200.0, "bag", 0.6, 4)
    assert BoxRefiner().refine(img, [pile, empty]) == [pile, empty]


def test_an_object_touching_a_neighbour_keeps_its_box():
    img = belt()
    bottle = ((300.0, 300.0), (200.0, 60.0), 30.0)
    draw(img, bottle)
    draw(img, ((420.0, 330.0), (120.0, 80.0), 0.0), (60, 60, 170))  # a carton pressed against it
    raw = from_box(*box_of(bottle), "plastic_bottle", 0.8, 0)
    assert BoxRefiner().refine(img, [raw]) == [raw]  # one blob running out of the box: not its outline


def test_a_bag_is_placed_at_its_area_centroid_a_carton_at_its_box_centre():
    img = belt()
    tri = np.array([[300, 200], [500, 200], [300, 400]], np.int32)  # centroid a third in from the corner
    cv2.fillConvexPoly(img, tri, (200, 200, 200))
    box = (300.0, 200.0, 500.0, 400.0)
    bag, carton = BoxRefiner().refine(img, [from_box(*box, "bag", 0.9, 4), from_box(*box, "carton", 0.9, 3)])
    assert (bag.cx, bag.cy) == pytest.approx((366.7, 266.7), abs=3)
    assert abs(carton.cx - bag.cx) > 10  # the turned rectangle's centre is elsewhere
