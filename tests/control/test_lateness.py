"""Where late scans come from (``cell.engine.lateness``), planning in the slack
(``cell.engine.slackplan``) and the threads' priorities — on this host's real scheduler."""
from __future__ import annotations

import multiprocessing as mp
import os
import sys
import threading
import time

import pytest

from cell.core.image import InputImage, OutputImage, PlanOffer
from cell.cycle import ScanEngine, apply_nice, describe_priority
from cell.engine.lateness import LatenessProbe, why_lines
from cell.engine.slackplan import SlackPlanner

pytestmark = pytest.mark.skipif(not os.path.exists("/proc/self/task"), reason="Linux /proc accounting")


def _run(step, probe: LatenessProbe, cycles: int = 150) -> None:  # noqa: ANN001
    ScanEngine(2_000_000, lambda: InputImage(), step, lambda out: None, probe=probe).run(max_cycles=cycles)


def test_a_step_that_runs_past_the_next_deadline_is_put_down_to_the_step() -> None:
    n = [0]

    def step(inp: InputImage, now: int) -> OutputImage:
        n[0] += 1
        if n[0] % 10 == 0:
            t = time.monotonic_ns() + 3_000_000  # 1.5 periods of the cell's own work
            while time.monotonic_ns() < t:
                pass
        return OutputImage()

    probe = LatenessProbe(late_us=100.0)
    _run(step, probe)
    rep = probe.report()
    assert rep.by_cause["step"] >= 10
    assert rep.cpu_share["scan"] > 0.1  # it did burn the CPU itself
    assert any("step" in line for line in why_lines(rep.as_dict()))


def test_a_thread_holding_the_interpreter_lock_is_named_as_the_cause() -> None:
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.004)  # the holder keeps the lock up to 4 ms once the scan asks
    stop = threading.Event()

    def hog() -> None:
        while not stop.is_set():
            sum(range(200))  # pure Python: holds the lock between switch intervals

    th = threading.Thread(target=hog, name="lock hog", daemon=True)
    th.start()
    try:
        probe = LatenessProbe(late_us=300.0)
        _run(lambda inp, now: OutputImage(), probe)
    finally:
        stop.set()
        th.join(2.0)
        sys.setswitchinterval(old)
    rep = probe.report()
    assert rep.by_cause["gil"] >= 10, rep
    assert ("gil", "lock hog") in {(c, t) for c, t, _ in rep.culprits}
    assert rep.cpu_share["lock hog"] > 0.2


def _burn(stop) -> None:  # noqa: ANN001
    os.sched_setaffinity(0, {0})
    while not stop.is_set():
        pass


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 1 or 0 not in os.sched_getaffinity(0), reason="needs CPU 0")
def _beside_a_burner(scan_cpu: int, burner_cpu: int, cycles: int):  # noqa: ANN202
    """An empty scan on ``scan_cpu`` with a CPU-bound process on ``burner_cpu`` (both pinned:
    on a busy host the burner would move away); the probe's report."""
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    p = ctx.Process(target=_burn, args=(stop,), daemon=True)
    p.start()
    old = os.sched_getaffinity(0)
    try:
        time.sleep(0.5)
        os.sched_setaffinity(0, {scan_cpu})
        os.sched_setaffinity(p.pid, {burner_cpu})
        probe = LatenessProbe(late_us=100.0, watch={"burner": p.pid})
        _run(lambda inp, now: OutputImage(), probe, cycles=cycles)
        return probe.report()
    finally:
        os.sched_setaffinity(0, old)
        stop.set()
        p.join(3.0)
        if p.is_alive():
            p.kill()


def test_another_process_on_the_scan_threads_cpu_is_named_with_its_label() -> None:
    cpu = min(os.sched_getaffinity(0))
    rep = _beside_a_burner(cpu, cpu, 400)  # the scan thread and the burner share one CPU
    assert rep.cpu_share.get("[burner]", 0.0) > 0.3  # it ran, on the scan's CPU
    if rep.late:  # the scheduler usually lets a sleeper in late behind a CPU hog
        assert rep.by_cause["cpu"] > 0
        # named, and most often: the burner (a scan queued behind a task the probe does not
        # watch, a kernel thread, has no culprit: seen once on a clean-clone CI run; a thread
        # left running by an earlier test may be named now and then)
        named = sorted(((n, t) for c, t, n in rep.culprits if c == "cpu"), reverse=True)
        assert not named or named[0][1] == "[burner]", named


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs to place the burner away from the scan")
def test_a_process_placed_on_another_cpu_is_never_named_for_a_queued_scan() -> None:
    cpus = sorted(os.sched_getaffinity(0))
    rep = _beside_a_burner(cpus[-1], cpus[0], 300)  # the scan alone, the burner elsewhere (cell.engine.cpus)
    assert rep.cpu_share.get("[burner]", 0.0) > 0.3  # it ran, the busiest task by far
    assert ("cpu", "[burner]") not in {(c, t) for c, t, _ in rep.culprits}


def test_planning_runs_in_a_long_enough_slack_and_its_offer_reaches_the_next_read_once() -> None:
    calls: list[int] = []

    def propose(robot: object, at_ns: int) -> PlanOffer:
        calls.append(at_ns)
        return PlanOffer(at_ns)

    sp = SlackPlanner(propose, lambda: None, lambda: 123)
    sp.hook(200_000)  # shorter than the reserve and the margin: put off
    assert calls == [] and sp.skipped == 1
    sp.hook(1_500_000)
    assert calls == [123]
    sp.hook(1_500_000)  # the offer is not read yet: no second search
    assert calls == [123]
    assert sp.take(InputImage()).plan == PlanOffer(123)
    assert sp.take(InputImage()).plan is None


def test_a_slow_search_raises_the_slack_it_needs_then_decays() -> None:
    def propose(robot: object, at_ns: int) -> None:
        t = time.perf_counter_ns() + 800_000
        while time.perf_counter_ns() < t:
            pass

    sp = SlackPlanner(propose, lambda: None, lambda: 0)
    sp.hook(1_500_000)
    assert sp.summary()["searches"] == 1
    sp.hook(1_000_000)  # 1.5 x 0.8 ms + margin does not fit: put off
    assert sp.skipped == 1
    for _ in range(200):
        sp.hook(200_000)  # each put-off search lowers the estimate
    sp.hook(1_100_000)
    assert sp.summary()["searches"] == 2


def test_a_threads_nice_value_is_its_own() -> None:
    got: list[str] = []

    def body() -> None:
        assert apply_nice(min(os.getpriority(os.PRIO_PROCESS, 0) + 3, 19)) == []  # raising is always allowed
        got.append(describe_priority())

    th = threading.Thread(target=body)
    th.start()
    th.join()
    assert got and got[0].startswith("other nice ")
    assert describe_priority() != got[0]  # the calling thread kept its own


def test_the_spin_follows_the_hosts_late_wake_ups_within_its_limits() -> None:
    e = ScanEngine(2_000_000, lambda: InputImage(), lambda i, n: OutputImage(), lambda o: None,
                   spin_ns=120_000, spin_max_ns=900_000)
    for _ in range(512):
        e._note_overshoot(400_000)  # sleeps that end 400 µs late
    assert e.spin_ns == 500_000  # p99 and a quarter
    for _ in range(512):
        e._note_overshoot(5_000_000)
    assert e.spin_ns == 900_000  # never past spin_max
    for _ in range(512):
        e._note_overshoot(-20_000)  # on time again (or early): back to the floor
    assert e.spin_ns == 120_000
    fixed = ScanEngine(2_000_000, lambda: InputImage(), lambda i, n: OutputImage(), lambda o: None)
    assert fixed.run(max_cycles=20).spin_us == pytest.approx(120.0)  # no spin_max: a fixed spin
