"""Where the scan and the rest run (``cell.engine.cpus``), and the scan keeping the interpreter
lock through its own work (``timing.scan_holds_lock``) — on this host's real scheduler."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import pytest

from cell.config.timing import Timing
from cell.core.image import InputImage, OutputImage
from cell.cycle import ScanEngine
from cell.engine.cpus import CpuPlacement, apply_placement, place_cpus, saved_cpus
from cell.engine.priorities import apply_priorities, saved_priorities, spin_limit_ns

ALLOWED = sorted(os.sched_getaffinity(0))
two_cpus = pytest.mark.skipif(len(ALLOWED) < 2, reason=f"needs 2 CPUs, this host lets the tests use {ALLOWED}")


def test_auto_puts_the_scan_alone_on_the_last_cpu_and_the_rest_on_the_others() -> None:
    p = place_cpus(Timing(), [0, 1, 2, 3])
    assert (p.scan, p.others, p.own_cpu) == ((3,), (0, 1, 2), True)
    one = place_cpus(Timing(), [5])  # one CPU: nothing to separate, the kernel places them
    assert (one.scan, one.others, one.own_cpu) == ((), (), False)


def test_explicit_cpus_are_kept_within_what_the_cell_may_use_and_the_rest_is_named() -> None:
    p = place_cpus(Timing(cpu_affinity=(1, 7), other_cpus=(0,)), [0, 1, 2])
    assert (p.scan, p.others) == ((1,), (0,))
    assert p.refused == ("timing.cpu_affinity: CPU 7 not available to the cell (it may use 0, 1, 2); left out",)
    shared = place_cpus(Timing(cpu_affinity=(1,), other_cpus=()), [0, 1])  # the others left to the kernel
    assert (shared.scan, shared.others, shared.own_cpu) == ((1,), (), False)
    off = place_cpus(Timing(cpu_affinity=()), [0, 1])  # []: no pinning at all
    assert (off.scan, off.others) == ((), ())


@two_cpus
def test_the_placement_moves_the_other_threads_and_the_neighbours_and_is_put_back() -> None:
    scan_cpu, others = (ALLOWED[-1],), tuple(ALLOWED[:-1])
    parked = threading.Event()
    seen: dict[str, set[int]] = {}
    th = threading.Thread(target=parked.wait, daemon=True)
    th.start()
    neighbour = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        before = os.sched_getaffinity(0)
        restore = saved_cpus()
        notes = apply_placement(CpuPlacement(scan_cpu, others), neighbours=(neighbour.pid,))
        seen["scan"] = os.sched_getaffinity(0)
        seen["thread"] = os.sched_getaffinity(th.native_id)  # type: ignore[arg-type]
        seen["neighbour"] = os.sched_getaffinity(neighbour.pid)
        restore()
        assert notes == []
        assert seen == {"scan": set(scan_cpu), "thread": set(others), "neighbour": set(others)}
        assert os.sched_getaffinity(0) == before and os.sched_getaffinity(th.native_id) == before  # type: ignore[arg-type]
    finally:
        parked.set()
        neighbour.kill()
        neighbour.wait()


@two_cpus
def test_a_scan_with_a_cpu_of_its_own_may_spin_longer_one_sharing_it_may_not() -> None:
    restore = saved_priorities()
    try:
        own = apply_priorities(Timing(), ())
        shared = apply_priorities(Timing(cpu_affinity=()), ())
    finally:
        restore()
    assert own["own_cpu"] and own["cpus"] == {"scan": [ALLOWED[-1]], "others": ALLOWED[:-1]}
    assert spin_limit_ns(Timing(), own) == 1_200_000
    assert not shared["own_cpu"] and shared["cpus"] == {"scan": "any", "others": "any"}
    assert spin_limit_ns(Timing(), shared) == 0  # the fair scheduler, a shared CPU: the fixed spin


def test_the_scan_keeps_the_lock_from_its_wake_up_to_its_write_and_gives_it_back_for_the_slack() -> None:
    before = sys.getswitchinterval()
    during: list[float] = []
    after: list[float] = []

    def step(inp: InputImage, now: int) -> OutputImage:
        during.append(sys.getswitchinterval())
        return OutputImage()

    engine = ScanEngine(2_000_000, lambda: InputImage(), step, lambda out: None, hold_lock=True,
                        slack=lambda left: after.append(sys.getswitchinterval()))
    sys.setswitchinterval(25e-6)
    try:
        engine.run(max_cycles=20)
        assert during and all(v == pytest.approx(2e-3) for v in during)  # a whole period: no forced hand-over in the step
        assert after and all(v == pytest.approx(25e-6, abs=1.1e-6) for v in after)  # (whole µs)  # the others' turn in the slack
        assert sys.getswitchinterval() == pytest.approx(25e-6, abs=1.1e-6)
    finally:
        sys.setswitchinterval(before)
    plain: list[float] = []
    ScanEngine(2_000_000, lambda: InputImage(), lambda i, n: plain.append(sys.getswitchinterval()) or OutputImage(),
               lambda out: None).run(max_cycles=5)
    assert plain and all(v == pytest.approx(before) for v in plain)
