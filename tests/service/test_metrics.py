"""cell.service.metrics: scan histograms folded from the engine's ring buffer, the status as
gauges and state sets, pick counters from the event stream — parsed back from the exposition."""
from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import replace
from typing import Any, Callable, ClassVar

import numpy as np
import pytest
from prometheus_client import REGISTRY
from prometheus_client.openmetrics.parser import text_string_to_metric_families as om_families
from prometheus_client.parser import text_string_to_metric_families
from prometheus_client.utils import floatToGoString

from cell.core.image import ConveyorIn, EncoderIn, Event, Health, InputImage, RobotIn, VisionIn
from cell.cycle import RollingStats
from cell.fsm.cell_machine import CellState, FaultReason
from cell.fsm.pick_machine import PickOutcome, PickResult, outcome_event
from cell.service.metrics import SCAN_BUCKETS_S, CellMetrics
from cell.service.status import CellStatus, Devices, FaultStatus

US = 1_000  # ns
MS = 1_000_000


def make_status(stats: RollingStats, inp: InputImage | None = None, **kw: Any) -> CellStatus:
    """A status as cell.service.status.cell_status builds it, from an input image."""
    base: dict[str, Any] = {"state": CellState.IDLE.value, "fault": None, "pick": "idle", "targets": 0,
                            "picks_ok": 0, "picks_failed": 0, "last_picks": (), "calibrated": True,
                            "scan": stats.snapshot(), "devices": Devices.of(inp or InputImage())}
    base.update(kw)
    return CellStatus(**base)


def scrape(m: CellMetrics) -> dict[str, Any]:
    """{family name: family} of one render, parsed as Prometheus parses it."""
    body, ctype = m.render()
    assert ctype.startswith("text/plain")
    return {f.name: f for f in text_string_to_metric_families(body.decode())}


def samples(fams: dict[str, Any], family: str, name: str | None = None) -> dict[tuple, float]:
    """{sorted label items: value} of one family's samples called ``name`` (default: the family's,
    with ``_total`` for a counter)."""
    name = name or (family + "_total" if fams[family].type == "counter" else family)
    return {tuple(sorted(s.labels.items())): s.value for s in fams[family].samples if s.name == name}


def value(fams: dict[str, Any], family: str, name: str | None = None, **labels: str) -> float:
    return samples(fams, family, name)[tuple(sorted(labels.items()))]


def buckets(fams: dict[str, Any], family: str) -> dict[str, float]:
    return {s.labels["le"]: s.value for s in fams[family].samples if s.name == family + "_bucket"}


@pytest.fixture
def stats() -> RollingStats:
    return RollingStats(window=100, period_ns=2 * MS)


def metrics_for(stats: RollingStats, status: Callable[[], CellStatus] | None = None, **kw: Any) -> CellMetrics:
    return CellMetrics(status or (lambda: make_status(stats)), stats, **kw)


# -- scan histograms ----------------------------------------------------------------------------

def test_buckets_are_cumulative_with_le_inclusive_bounds(stats: RollingStats) -> None:
    m = metrics_for(stats)
    # lateness: 5 µs, exactly 10 µs (in le=1e-05), 30 µs, exactly 3 ms, 100 ms (only +Inf)
    for late, dur in [(5 * US, 300 * US), (10 * US, 300 * US), (30 * US, 400 * US), (3 * MS, 1 * MS),
                      (100 * MS, 60 * MS)]:
        stats.add(late, dur, 0)
    fams = scrape(m)
    b = buckets(fams, "cell_scan_lateness_seconds")
    assert list(b) == [floatToGoString(x) for x in SCAN_BUCKETS_S] + ["+Inf"]
    assert b["1e-05"] == 2
    assert b["2.5e-05"] == 2
    assert b["5e-05"] == 3
    assert b["0.002"] == 3
    assert b["0.003"] == 4
    assert b["0.05"] == 4
    assert b["+Inf"] == 5
    assert value(fams, "cell_scan_lateness_seconds", "cell_scan_lateness_seconds_count") == 5
    assert value(fams, "cell_scan_lateness_seconds", "cell_scan_lateness_seconds_sum") == pytest.approx(
        (5 + 10 + 30 + 3000 + 100_000) * 1e-6)
    d = buckets(fams, "cell_scan_duration_seconds")
    assert d["0.0002"] == 0 and d["0.00035"] == 2 and d["0.0005"] == 3 and d["0.001"] == 4 and d["0.05"] == 4
    assert d["+Inf"] == 5
    # cumulative: never decreasing along the bounds
    assert all(a <= b_ for a, b_ in zip(list(b.values()), list(b.values())[1:]))


def test_folds_accumulate_and_never_count_a_sample_twice(stats: RollingStats) -> None:
    m = metrics_for(stats)
    for _ in range(60):
        stats.add(20 * US, 300 * US, 0)
    assert m.fold().folded == 60
    assert m.fold().folded == 0  # nothing new: nothing binned again
    for _ in range(70):  # 130 in all: the buffer (100) has wrapped, but no fold missed any
        stats.add(4 * MS, 300 * US, 0)
    fams = scrape(m)  # render folds the 70
    b = buckets(fams, "cell_scan_lateness_seconds")
    assert b["2.5e-05"] == 60
    assert b["0.003"] == 60
    assert b["0.005"] == 130
    assert b["+Inf"] == 130
    assert value(fams, "cell_scan_samples_missed") == 0
    assert value(fams, "cell_scan_lateness_seconds", "cell_scan_lateness_seconds_sum") == pytest.approx(
        60 * 20e-6 + 70 * 4e-3)
    fams = scrape(m)  # a second scrape with no scans in between: the same numbers
    assert buckets(fams, "cell_scan_lateness_seconds")["+Inf"] == 130


def test_samples_overwritten_between_folds_are_counted_as_missed(stats: RollingStats) -> None:
    m = metrics_for(stats)
    stats.add(20 * US, 300 * US, 0)
    m.fold()
    # 250 scans between two folds with a window of 100: the oldest are gone.  One slot is
    # always left out (the scan may be writing it), so the fold keeps the newest window - 1.
    for _ in range(150):
        stats.add(1 * MS, 300 * US, 0)  # these are all overwritten
    for _ in range(100):
        stats.add(40 * US, 300 * US, 0)
    r = m.fold()
    assert (r.folded, r.missed) == (99, 151)
    fams = scrape(m)
    b = buckets(fams, "cell_scan_lateness_seconds")
    assert b["2.5e-05"] == 1
    assert b["5e-05"] == 100  # the first sample and the 99 newest 40 µs ones
    assert b["+Inf"] == 100  # none of the overwritten 1 ms samples
    assert value(fams, "cell_scan_samples_missed") == 151
    # nothing lost without a trace: binned + missed = scans
    assert b["+Inf"] + value(fams, "cell_scan_samples_missed") == stats.n == value(fams, "cell_scans")


class _ScanDuringCopy(np.ndarray):
    """The ring buffer's lateness array: ``scans`` run (are added) just before a fold's copy."""

    scans: ClassVar[list[Callable[[], None]]] = []

    def __getitem__(self, idx: Any) -> Any:
        if isinstance(idx, np.ndarray):  # the fold's fancy index, not the snapshot's slices
            while type(self).scans:
                type(self).scans.pop(0)()
        return np.asarray(self)[idx]


@pytest.mark.parametrize("during, first_fold, total_binned, total_missed", [
    # three scans overwrite slots 0..2 while the fold copies; slot 3 may be being written by
    # scan 13: the fold keeps samples 4..9 and misses 0..3, the next one takes 10..12
    (3, (6, 4), 9, 4),
    # fifteen scans, more than the window, while the fold copies: none of the copy is sure;
    # the next fold finds 10..15 overwritten too and keeps 16..24
    (15, (0, 10), 9, 16),
])
def test_a_fold_leaves_out_the_slots_the_scan_rewrote_while_it_copied(
        monkeypatch: pytest.MonkeyPatch, during: int, first_fold: tuple[int, int], total_binned: int,
        total_missed: int) -> None:
    stats = RollingStats(window=10, period_ns=2 * MS)
    m = metrics_for(stats)
    for k in range(10):  # sample k is (k + 1) µs late
        stats.add((k + 1) * US, 300 * US, 0)
    stats.lateness = stats.lateness.view(_ScanDuringCopy)
    # the scans that run between the fold's read of n (10) and its copy
    monkeypatch.setattr(_ScanDuringCopy, "scans", [lambda k=k: stats.add((k + 1) * US, 300 * US, 0)
                                                   for k in range(10, 10 + during)])
    r = m.fold()
    assert (r.folded, r.missed) == first_fold
    fams = scrape(m)  # folds the scans that ran during the first fold
    n = 10 + during
    assert value(fams, "cell_scan_lateness_seconds", "cell_scan_lateness_seconds_count") == total_binned
    assert value(fams, "cell_scan_samples_missed") == total_missed
    assert total_binned + total_missed == n
    # the newest samples, each once, none replaced by a newer one
    assert value(fams, "cell_scan_lateness_seconds", "cell_scan_lateness_seconds_sum") == pytest.approx(
        sum(range(n - total_binned + 1, n + 1)) * 1e-6)


def test_a_fold_while_the_scan_writes_bins_only_intact_samples() -> None:
    """The scan thread keeps adding while folds run; every sample a fold bins must be the one
    it meant to read (sample k holds lateness = duration = k + 1), not a newer one that lapped it."""
    stats = RollingStats(window=64, period_ns=2 * MS)  # small: the scan laps the fold often
    m = metrics_for(stats)
    binned: dict[str, list[np.ndarray]] = {"lateness": [], "duration": []}

    def recording(add: Callable[[np.ndarray], None], out: list[np.ndarray]) -> Callable[[np.ndarray], None]:
        return lambda a: (out.append(a.copy()), add(a))[-1]

    for which, out in binned.items():  # record what each fold bins, then bin it
        hist = getattr(m, "_" + which)
        hist.add = recording(hist.add, out)
    total = 100_000

    def scan() -> None:
        for k in range(total):
            stats.add(k + 1, k + 1, 0)
            if k % 32 == 0:
                time.sleep(0)  # let the folds run in between too, not only interrupt them

    folds = []  # (scan number folded up to before, its result)
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible: a fold gets interrupted
    try:
        t = threading.Thread(target=scan)
        t.start()
        while t.is_alive():
            folds.append((m._folded_to, m.fold()))
        t.join()
        folds.append((m._folded_to, m.fold()))
    finally:
        sys.setswitchinterval(old)
    binning = [(start, r) for start, r in folds if r.folded or r.missed]  # the folds that reached the bins
    assert len(binning) == len(binned["lateness"]) == len(binned["duration"]) > 10
    for (start, r), late, dur in zip(binning, binned["lateness"], binned["duration"]):
        want = np.arange(start + r.missed, start + r.missed + r.folded) + 1
        assert np.array_equal(late, want), f"fold from {start}: a sample was overwritten while it was read"
        assert np.array_equal(dur, want)
    fams = scrape(m)
    got = sum(r.folded for _, r in folds)
    assert got + value(fams, "cell_scan_samples_missed") == total
    assert value(fams, "cell_scan_lateness_seconds", "cell_scan_lateness_seconds_count") == got


def test_scan_counters_from_the_status(stats: RollingStats) -> None:
    stats.add(20 * US, 300 * US, 0)
    stats.add(2500 * US, 900 * US, 0)
    stats.overruns, stats.overrun_events, stats.watchdog_trips, stats.longest_stall_ns = 7, 2, 1, 15 * MS
    fams = scrape(metrics_for(stats))
    assert value(fams, "cell_scans", "cell_scans_total") == 2
    assert value(fams, "cell_scan_overruns", "cell_scan_overruns_total") == 7
    assert value(fams, "cell_scan_overrun_events", "cell_scan_overrun_events_total") == 2
    assert value(fams, "cell_watchdog_trips", "cell_watchdog_trips_total") == 1
    assert value(fams, "cell_scan_period_seconds") == pytest.approx(0.002)
    assert value(fams, "cell_scan_lateness_max_seconds") == pytest.approx(2.5e-3)
    assert value(fams, "cell_scan_duration_max_seconds") == pytest.approx(0.9e-3)
    assert value(fams, "cell_scan_longest_stall_seconds") == pytest.approx(0.015)
    assert fams["cell_scans"].type == "counter" and fams["cell_scan_lateness_seconds"].type == "histogram"


# -- the event stream ---------------------------------------------------------------------------

def pick_done(category: str, result: PickResult, seconds: float = 1.0) -> Event:
    return outcome_event(PickOutcome(1, category, "gripper", result, "", 10 * MS, 10 * MS + int(seconds * 1e9)))


def test_picks_by_category_and_result_from_pick_done_events(stats: RollingStats) -> None:
    m = metrics_for(stats)
    for ev in [pick_done("plastic", PickResult.OK, 0.6), pick_done("plastic", PickResult.OK, 0.9),
               pick_done("plastic", PickResult.EMPTY_GRASP, 1.4), pick_done("glass", PickResult.OK, 2.5),
               Event("fault.enter", (("reason", "estop"),)),  # not a pick
               {"name": "pick.done", "category": "glass", "result": "dropped"}]:  # a plain mapping, no times
        m.on_event(ev)
    m.on_event(Event("target.gone", (("label", "plastic_bottle"), ("state", "picked"), ("category", "plastic"))))
    m.on_event(Event("target.gone", (("label", "fruit"), ("state", "missed"), ("category", "fruit"))))
    fams = scrape(m)
    picks = samples(fams, "cell_picks", "cell_picks_total")
    assert picks == {
        (("category", "plastic"), ("result", "ok")): 2,
        (("category", "plastic"), ("result", "empty_grasp")): 1,
        (("category", "glass"), ("result", "ok")): 1,
        (("category", "glass"), ("result", "dropped")): 1,
    }
    b = buckets(fams, "cell_pick_duration_seconds")
    assert b["0.75"] == 1 and b["1.0"] == 2 and b["1.5"] == 3 and b["3.0"] == 4 and b["+Inf"] == 4
    gone = samples(fams, "cell_targets_gone", "cell_targets_gone_total")
    assert gone == {(("category", "plastic"), ("state", "picked")): 1, (("category", "fruit"), ("state", "missed")): 1}


def test_pick_counting_is_thread_safe_and_monotonic(stats: RollingStats) -> None:
    m = metrics_for(stats)
    ev = pick_done("plastic", PickResult.OK)
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=lambda: [m.on_event(ev) for _ in range(2000)]) for _ in range(4)]
        for t in threads:
            t.start()
        seen = []
        while any(t.is_alive() for t in threads):
            seen.append(value(scrape(m), "cell_picks", "cell_picks_total", category="plastic", result="ok"))
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(old)
    assert value(scrape(m), "cell_picks", "cell_picks_total", category="plastic", result="ok") == 8000
    assert seen == sorted(seen)


# -- the status -----------------------------------------------------------------------------------

def test_state_and_fault_are_state_sets_with_one_current_series(stats: RollingStats) -> None:
    cur = {"status": make_status(stats, state=CellState.RUN.value)}
    m = metrics_for(stats, lambda: cur["status"])
    fams = scrape(m)
    state = samples(fams, "cell_state")
    assert set(state) == {(("state", s.value),) for s in CellState}
    assert state[(("state", "run"),)] == 1 and sum(state.values()) == 1
    fault = samples(fams, "cell_fault")
    assert set(fault) == {(("reason", r.value),) for r in FaultReason} and sum(fault.values()) == 0

    cur["status"] = make_status(stats, state=CellState.FAULT, fault=FaultStatus("estop", "pressed", "release it"))
    fams = scrape(m)
    state, fault = samples(fams, "cell_state"), samples(fams, "cell_fault")
    assert state[(("state", "fault"),)] == 1 and state[(("state", "run"),)] == 0 and sum(state.values()) == 1
    assert fault[(("reason", "estop"),)] == 1 and sum(fault.values()) == 1


def test_devices_robot_conveyor_vision_and_targets(stats: RollingStats) -> None:
    inp = InputImage(robot=RobotIn(x=120.0, y=-45.5, z=-900.0, r=90.0, health=Health.OK, refused=3, errors=1),
                     conveyor=ConveyorIn(running=True, freq_pct=62.5, health=Health.STALE),
                     vision=VisionIn(alive=True, frames=1234, drops=5, fps=29.5, health=Health.OK,
                                     frame_age_ns=40 * MS))
    fams = scrape(metrics_for(stats, lambda: make_status(stats, inp, targets=4)))
    up = samples(fams, "cell_device_up")
    assert set(up) == {(("device", d),) for d in ("robot", "conveyor", "encoder", "gripper", "vacuum", "safety",
                                                   "vision")}
    assert up[(("device", "robot"),)] == 1 and up[(("device", "conveyor"),)] == 0
    assert up[(("device", "encoder"),)] == 0  # InputImage's default: offline
    health = samples(fams, "cell_device_health")
    conveyor = {dict(k)["health"]: v for k, v in health.items() if dict(k)["device"] == "conveyor"}
    assert conveyor == {"ok": 0, "stale": 1, "error": 0, "offline": 0}
    assert value(fams, "cell_robot_position_meters", axis="x") == pytest.approx(0.12)
    assert value(fams, "cell_robot_position_meters", axis="y") == pytest.approx(-0.0455)
    assert value(fams, "cell_robot_position_meters", axis="z") == pytest.approx(-0.9)
    assert value(fams, "cell_robot_rotation_radians") == pytest.approx(math.pi / 2)
    assert value(fams, "cell_robot_moves_refused", "cell_robot_moves_refused_total") == 3
    assert value(fams, "cell_conveyor_frequency_ratio") == pytest.approx(0.625)
    assert value(fams, "cell_conveyor_running") == 1
    assert value(fams, "cell_targets_tracked") == 4
    assert value(fams, "cell_vision_frames_per_second") == pytest.approx(29.5)
    assert value(fams, "cell_vision_frames", "cell_vision_frames_total") == 1234
    assert value(fams, "cell_vision_frames_dropped", "cell_vision_frames_dropped_total") == 5
    assert value(fams, "cell_vision_frame_age_seconds") == pytest.approx(0.04)
    assert "cell_belt_speed_meters_per_second" not in fams  # no encoder scale given


def test_belt_speed_from_the_encoder_between_scrapes(stats: RollingStats) -> None:
    enc = {"e": EncoderIn(count=1000.0, t_ns=1_000 * MS, health=Health.OK)}
    m = metrics_for(stats, lambda: make_status(stats, InputImage(encoder=enc["e"])), mm_per_count=0.05)
    assert "cell_belt_speed_meters_per_second" not in scrape(m)  # one sample: no speed yet
    enc["e"] = EncoderIn(count=1000.0 + 4000, t_ns=2_000 * MS, health=Health.OK)  # 200 mm in 1 s
    assert value(scrape(m), "cell_belt_speed_meters_per_second") == pytest.approx(0.2)
    enc["e"] = replace(enc["e"], count=enc["e"].count + 100, t_ns=enc["e"].t_ns + 100 * MS)  # too close
    assert value(scrape(m), "cell_belt_speed_meters_per_second") == pytest.approx(0.2)
    enc["e"] = replace(enc["e"], health=Health.STALE)
    assert "cell_belt_speed_meters_per_second" not in scrape(m)


def test_a_failing_status_leaves_the_scan_metrics(stats: RollingStats) -> None:
    def broken() -> CellStatus:
        raise RuntimeError("runtime not up")

    stats.add(20 * US, 300 * US, 0)
    fams = scrape(metrics_for(stats, broken))
    assert buckets(fams, "cell_scan_lateness_seconds")["+Inf"] == 1
    assert value(fams, "cell_metrics_status_errors", "cell_metrics_status_errors_total") == 1
    assert "cell_state" not in fams


# -- the registry and the exposition ---------------------------------------------------------------

def test_own_registry_never_the_global_one(stats: RollingStats) -> None:
    a, b = metrics_for(stats), metrics_for(stats)  # two side by side: no duplicate-name error
    assert a.registry is not b.registry and a.registry is not REGISTRY
    assert not [n for n in REGISTRY._names_to_collectors if n.startswith("cell_")]


def test_openmetrics_when_the_scraper_asks_for_it(stats: RollingStats) -> None:
    stats.add(20 * US, 300 * US, 0)
    m = metrics_for(stats)
    m.on_event(pick_done("plastic", PickResult.OK))
    body, ctype = m.render("application/openmetrics-text; version=1.0.0,text/plain;version=0.0.4;q=0.5")
    assert ctype.startswith("application/openmetrics-text")
    text = body.decode()
    assert text.endswith("# EOF\n")
    fams = {f.name: f for f in om_families(text)}  # the strict OpenMetrics parser accepts it
    assert fams["cell_picks"].type == "counter"
    assert fams["cell_robot_position_meters"].unit == "meters"
    body, ctype = m.render("text/plain")
    assert ctype.startswith("text/plain") and b"# EOF" not in body


def test_names_follow_the_conventions(stats: RollingStats) -> None:
    fams = scrape(metrics_for(stats, lambda: make_status(stats, InputImage(vision=VisionIn(frame_age_ns=1)))))
    for name, fam in fams.items():
        assert name.startswith("cell_") and name == name.lower(), name
        assert not any(u in name for u in ("_ms", "_us", "_mm", "_kpa", "_percent", "_pct")), name
        if fam.type == "counter":
            assert all(s.name == name + "_total" for s in fam.samples), name
        if fam.type == "histogram":
            assert name.endswith("_seconds"), name


# -- the real cell ------------------------------------------------------------------------------------

def test_on_the_real_runtime(cell: Any) -> None:
    """CellRuntime scanning the in-process plant, behind the real RuntimeHandler."""
    from ops_helpers import wait_until

    rt = cell.runtime
    m = CellMetrics(cell.handler.cell_status, rt.engine.stats, quiet=rt.engine.quiet_window)
    rt.sink.handlers.append(m.on_event)
    n0 = rt.engine.stats.n
    wait_until(lambda: rt.engine.stats.n > n0 + 20, what="scans")
    fams = scrape(m)
    count = value(fams, "cell_scan_lateness_seconds", "cell_scan_lateness_seconds_count")
    missed = value(fams, "cell_scan_samples_missed")
    assert count > 0
    assert count + missed <= value(fams, "cell_scans", "cell_scans_total")  # the status is read after the fold
    assert value(fams, "cell_scan_period_seconds") == pytest.approx(cell.cfg.timing.scan_period_ms / 1e3)
    assert value(fams, "cell_state", state=cell.state()) == 1
    assert value(fams, "cell_device_up", device="robot") == 1
    rt.sink.push((pick_done("plastic", PickResult.OK),))  # as the scan pushes them
    key = (("category", "plastic"), ("result", "ok"))
    wait_until(lambda: samples(scrape(m), "cell_picks").get(key) == 1, what="the sink to hand the event over")


def test_the_belt_speed_is_the_trackers_when_given() -> None:
    from prometheus_client.parser import text_string_to_metric_families

    from cell.cycle import RollingStats
    from cell.service.metrics import CellMetrics

    speed: list[float | None] = [None]
    m = CellMetrics(_status_for_belt_test, RollingStats(100, 2_000_000), belt_speed_mm_s=lambda: speed[0])

    def belt() -> list[float]:
        fams = {f.name: f for f in text_string_to_metric_families(m.render()[0].decode())}
        f = fams.get("cell_belt_speed_meters_per_second")
        return [s.value for s in f.samples] if f else []
    assert belt() == []  # the tracker has no speed yet: no series, not a made-up 0
    speed[0] = 104.0
    assert belt() == pytest.approx([0.104])


def _status_for_belt_test():  # noqa: ANN202
    from cell.core.image import InputImage
    from cell.cycle import RollingStats
    from cell.service.status import CellStatus, Devices

    return CellStatus(state="run", fault=None, pick="idle", targets=0, picks_ok=0, picks_failed=0,
                      last_picks=(), calibrated=True, scan=RollingStats(10, 2_000_000).snapshot(),
                      devices=Devices.of(InputImage()))
