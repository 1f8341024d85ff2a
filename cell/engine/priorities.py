"""The threads' priorities, as ``timing:`` asks and the host allows, and a log line of what each got.

The scan thread (the caller) at ``rt_priority`` (SCHED_FIFO), or at ``scan_nice`` without it; the
bus loops and the robot driver just below (``io_rt_priority``, else ``io_nice``), so a bus loop
that holds the interpreter lock when the scan wakes is not itself waiting behind the vision
worker or the simulator (nice ``vision.nice`` and ``sim render_nice``).  The interpreter's switch
interval is ``gil_switch_us``: how soon a thread holding the lock gives it up once the scan asks.
Everything else (API, statistics, event sink) stays at the process's own priority.
"""
from __future__ import annotations

import os
import sys
import threading
from typing import Any, Callable, Iterable

from cell.config.timing import Timing
from cell.cycle import apply_nice, apply_realtime, describe_priority


def saved_priorities() -> Callable[[], None]:
    """What the calling thread has now (and the switch interval): call the result to go back
    (a process that ran a cell in one of its threads, a test, keeps its own priorities)."""
    switch = sys.getswitchinterval()
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        nice = os.getpriority(os.PRIO_PROCESS, 0)
    except OSError:
        return lambda: sys.setswitchinterval(switch)

    def restore() -> None:
        sys.setswitchinterval(switch)
        try:
            os.sched_setscheduler(0, policy, param)
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except OSError:
            pass

    return restore


def spin_limit_ns(t: Timing, got: dict[str, Any]) -> int:
    """How far the engine's spin may grow: ``spin_max_us`` for a SCHED_FIFO scan only.  Under
    the fair scheduler a long spin uses up the scan thread's share (it is then queued behind the
    vision worker and the simulator at its next wake-up) and takes the CPU from the device peers
    of a co-located simulator; there the spin stays ``spin_us``."""
    return int(t.spin_max_us * 1e3) if str(got.get("scan", "")).startswith("fifo") else 0


def apply_priorities(t: Timing, io_threads: Iterable[threading.Thread], log: Any = None) -> dict[str, Any]:
    """Call from the scan thread before the scan starts; returns what was granted (and logs it,
    unless ``log`` is None: a benchmark prints it itself)."""
    sys.setswitchinterval(t.gil_switch_us / 1e6)
    refused = apply_realtime(t.rt_priority, t.cpu_affinity)
    unniced = apply_nice(t.scan_nice) if not t.rt_priority or refused else []
    io_threads = [th for th in io_threads if th.native_id]
    for th in io_threads:
        notes = apply_realtime(t.io_rt_priority, (), th.native_id) if t.io_rt_priority else []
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
           "gil_switch_us": t.gil_switch_us, "spin_us": t.spin_us, "cpus": sorted(os.sched_getaffinity(0))}
    if log is not None:
        log.info("scan.priorities", **got)
    got["refused"] = list(dict.fromkeys(refused + unniced))
    return got
