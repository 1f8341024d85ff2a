"""Object outlines: an irregular one keeps its shape, and its position is its area centroid."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from cell.sim.objects import centre, footprint, sample_object


def _obj(label: str, seed: int = 4):
    return sample_object(np.random.default_rng(seed), 1, label)


def test_a_bag_is_the_same_bag_however_many_points_are_asked_for():
    bag = _obj("bag")
    base = footprint(bag, 100.0, -20.0)
    for n in (0, 16, 24):
        assert np.array_equal(footprint(bag, 100.0, -20.0, n), base)
    # a smooth outline is sampled as finely as asked
    assert len(footprint(_obj("fruit"), 0.0, 0.0, 48)) == 48


def test_a_bag_is_where_its_outline_is_a_bottle_where_its_box_is():
    for seed in range(5):
        bag = _obj("bag", seed)
        p = footprint(bag, 100.0, -20.0).astype(np.float32)
        m = cv2.moments(p)
        cx, cy = centre(bag, 100.0, -20.0)
        assert (cx, cy) == pytest.approx((m["m10"] / m["m00"], m["m01"] / m["m00"]), abs=1e-3)
    # the random radii move a bag's centroid off the point they were drawn about
    assert max(abs(centre(_obj("bag", s), 0.0, 0.0)[0]) + abs(centre(_obj("bag", s), 0.0, 0.0)[1])
               for s in range(5)) > 1.0
    assert centre(_obj("plastic_bottle"), 100.0, -20.0) == (100.0, -20.0)
