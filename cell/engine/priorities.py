"""The threads' priorities, as ``timing:`` asks and the host allows, and a log line of what each got.

The scan thread (the caller) at ``rt_priority`` (SCHED_FIFO), or at ``scan_nice`` without it; the
bus loops and the robot driver just below (``io_rt_priority``, else ``io_nice``), so a bus loop
that holds the interpreter lock when the scan wakes is not itself waiting behind the vision
worker or the simulator (nice ``vision.nice`` and ``sim render_nice``).  The interpreter's switch
interval is ``gil_switch_us``: how soon a thread holding the lock gives it up once the scan asks.
Everything else (API, statistics, event sink) stays at the process's own priority.  Which CPUs
each runs on: ``cell.engine.cpus``.
"""
from __future__ import annotations

import os
import sys
import threading
from typing import Any, Callable, Iterable

from cell.config.timing import Timing
from cell.cycle import apply_nice, apply_realtime, describe_priority
from cell.engine.cpus import apply_placement, place_cpus, saved_cpus


def saved_priorities() -> Callable[[], None]:
    """What the calling thread has now (and the switch interval, and every thread's CPUs): call
    the result to go back (a process that ran a cell in one of its threads, a test, keeps its
    own priorities)."""
    switch = sys.getswitchinterval()
    cpus = saved_cpus()
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        nice = os.getpriority(os.PRIO_PROCESS, 0)
    except OSError:
        return lambda: (sys.setswitchinterval(switch), cpus())  # type: ignore[func-returns-value]

    def restore() -> None:
        sys.setswitchinterval(switch)
        cpus()
        try:
            os.sched_setscheduler(0, policy, param)
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except OSError:
            pass

    return restore


def spin_limit_ns(t: Timing, got: dict[str, Any]) -> int:
    """How far the engine's spin may grow: ``spin_max_us`` for a SCHED_FIFO scan, or one with a
    CPU of its own (``cell.engine.cpus``).  A scan sharing its CPU under the fair scheduler would
    use up its share spinning (and be queued behind the vision worker and the simulator at its
    next wake-up) and take the CPU from the device peers of a co-located simulator; there the
    spin stays ``spin_us``."""
    own = bool(got.get("own_cpu"))
    return int(t.spin_max_us * 1e3) if own or str(got.get("scan", "")).startswith("fifo") else 0


def apply_priorities(t: Timing, io_threads: Iterable[threading.Thread], log: Any = None,
                     neighbours: Iterable[int] = ()) -> dict[str, Any]:
    """Call from the scan thread before the scan starts; returns what was granted (and logs it,
    unless ``log`` is None: a benchmark prints it itself).  ``neighbours``: the processes placed
    with the cell's other threads (the vision worker, a co-located simulator)."""
    sys.setswitchinterval(t.gil_switch_us / 1e6)
    placement = place_cpus(t, os.sched_getaffinity(0))
    rt_refused = apply_realtime(t.rt_priority)
    refused = apply_placement(placement, neighbours) + rt_refused
    unniced = apply_nice(t.scan_nice) if not t.rt_priority or rt_refused else []
    io_threads = [th for th in io_threads if th.native_id]
    for th in io_threads:
        notes = apply_realtime(t.io_rt_priority, th.native_id) if t.io_rt_priority else []
        refused += notes
        if not t.io_rt_priority or notes:
            unniced += apply_nice(t.io_nice, th.native_id)
    for note in dict.fromkeys(refused):  # asked for in cell.yaml: worth a warning
        if log is not None:
            log.warning("scan.realtime_refused", detail=note)
    for note in dict.fromkeys(unniced):  # the defaults: an unprivileged run says so quietly
        if log is not None:
            log.info("scan.nice_refused", detail=note)
    got = {"scan": describe_priority(),
           "io": {th.name: describe_priority(th.native_id) for th in io_threads},
           "gil_switch_us": t.gil_switch_us, "spin_us": t.spin_us, "cpus": placement.describe(),
           "own_cpu": placement.own_cpu and not any("the scan" in n for n in refused)}
    if log is not None:
        log.info("scan.priorities", **got)
    got["refused"] = list(dict.fromkeys(refused + unniced))
    got["placement"] = placement
    return got
