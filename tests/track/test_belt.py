import random

import pytest

from cell.track.belt import BeltTracker

KE = 200.0 / 1024.0


def test_empty_and_single_sample():
    b = BeltTracker(KE)
    assert not b.ready and b.position_at(123) == 0.0 and b.velocity == 0.0
    b.update(1000, 512)
    assert b.position_at(1000) == pytest.approx(100.0)
    assert b.position_at(5_000_000_000) == pytest.approx(100.0)  # no velocity yet


def test_interpolates_inside_and_extrapolates_beyond():
    b = BeltTracker(KE)
    v = 104.0  # mm/s
    for i in range(50):
        t = i * 30_000_000
        b.update(t, v * t * 1e-9 / KE)
    assert b.velocity == pytest.approx(v, rel=1e-9)
    assert b.position_at(15_000_000) == pytest.approx(v * 0.015)  # between samples
    last = 49 * 30_000_000
    assert b.position_at(last + 200_000_000) == pytest.approx(v * (last * 1e-9 + 0.2))
    assert b.position_at(-100_000_000) == pytest.approx(-v * 0.1)  # before the history


def test_duplicate_and_late_samples_are_ignored():
    b = BeltTracker(KE)
    assert b.update(0, 0.0)
    assert b.update(10_000_000, 100.0)
    assert not b.update(10_000_000, 100.0)  # the driver had nothing new
    assert not b.update(5_000_000, 999.0)  # late and out of order
    assert b.duplicates == 1 and b.late == 1 and b.samples == 2
    assert b.position_at(5_000_000) == pytest.approx(50.0 * KE)


def test_ring_wraps_and_keeps_newest():
    b = BeltTracker(KE, capacity=16)
    for i in range(100):
        b.update(i * 1_000_000, float(i))
    assert b.position_at(95_500_000) == pytest.approx(95.5 * KE)
    # older than the ring: extrapolated backwards from the oldest kept sample (84)
    assert b.position_at(80_000_000) == pytest.approx(80.0 * KE)


def test_velocity_with_timestamp_jitter_and_quantised_counts():
    rng = random.Random(3)
    b = BeltTracker(KE)
    v = 104.0
    errs = []
    t_true = 0
    for i in range(400):
        t_true += 30_000_000
        t_stamp = t_true + rng.randint(-2_000_000, 2_000_000)  # midpoint jitter ±2 ms
        count = round(v * t_true * 1e-9 / KE)  # integer encoder
        b.update(t_stamp, count)
        if i > 10:
            errs.append(abs(b.position_at(t_true + 100_000_000) - v * (t_true * 1e-9 + 0.1)))
    assert abs(b.velocity - v) < 10.0
    assert max(errs) < 3.0  # mm, 100 ms ahead of the last sample
    assert sum(errs) / len(errs) < 1.0


def test_speed_change_is_followed_within_the_window():
    b = BeltTracker(KE, velocity_window_ns=100_000_000)
    pos = 0.0
    t = 0
    for _ in range(100):  # 1 s at 104 mm/s, 10 ms samples
        t += 10_000_000
        pos += 104.0 * 0.01
        b.update(t, pos / KE)
    assert b.velocity == pytest.approx(104.0, rel=1e-6)
    for _ in range(20):  # 200 ms at 300 mm/s
        t += 10_000_000
        pos += 300.0 * 0.01
        b.update(t, pos / KE)
    assert b.velocity == pytest.approx(300.0, rel=1e-6)
    assert b.position_at(t + 50_000_000) == pytest.approx(pos + 15.0)


def test_belt_stops_and_reverses():
    b = BeltTracker(KE)
    for i in range(20):
        b.update(i * 10_000_000, 1000.0)
    assert b.velocity == pytest.approx(0.0)
    for i in range(20, 40):
        b.update(i * 10_000_000, 1000.0 - (i - 19) * 5)
    assert b.velocity < 0


def test_stale():
    b = BeltTracker(KE, stale_ns=500_000_000)
    assert b.stale(0)
    b.update(1_000_000_000, 0.0)
    assert not b.stale(1_400_000_000) and b.stale(1_600_000_000)


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 50_000_000), st.floats(-50.0, 50.0)),
                min_size=2, max_size=80),
       st.integers(4, 64))
def test_interpolation_hits_samples_and_stays_between(steps, cap):
    b = BeltTracker(KE, capacity=cap)
    t, c = 0, 0.0
    kept = []
    for dt, dc in steps:
        t += dt
        c += dc
        b.update(t, c)
        kept.append((t, c))
    kept = kept[-cap:]
    for (t0, c0), (t1, c1) in zip(kept, kept[1:]):
        assert b.position_at(t0) == pytest.approx(c0 * KE, abs=1e-9)
        mid = b.position_at((t0 + t1) // 2)
        assert min(c0, c1) * KE - 1e-9 <= mid <= max(c0, c1) * KE + 1e-9
    assert b.position_at(kept[-1][0]) == pytest.approx(kept[-1][1] * KE, abs=1e-9)
