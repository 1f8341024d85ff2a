"""Which CPUs the scan and everything else run on (``timing.cpu_affinity`` / ``timing.other_cpus``).

Measured on a 2-core host with the live simulator (``cell demo --why``): left to the kernel,
the scan thread was queued behind the simulator and the vision worker on its own core in
two thirds of its late scans, even at nice −10 (lateness p99 1.4 ms).  With the scan alone on
one core and every other thread of the cell, the vision worker and the simulator on the other,
p99 fell to 0.23–0.27 ms.  The bus loops go with the others, not with the scan: beside the scan
they lose their CPU to it while holding the interpreter lock, and the scan then waits for them
(3 160 lock-late scans a minute against 1 144).

``auto`` (the default) does this on a host that lets the cell use two CPUs or more: the scan on
the highest-numbered one, the rest on the others.  On one CPU nothing is pinned.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from typing import Callable, Iterable

from cell.config.timing import Timing


@dataclass(frozen=True)
class CpuPlacement:
    scan: tuple[int, ...]  # () : where the kernel puts it
    others: tuple[int, ...]
    refused: tuple[str, ...] = ()

    @property
    def own_cpu(self) -> bool:
        """The scan has its CPUs to itself (everything else of the cell is placed elsewhere)."""
        return bool(self.scan and self.others and not set(self.scan) & set(self.others))

    def describe(self) -> dict[str, list[int] | str]:
        return {"scan": list(self.scan) or "any", "others": list(self.others) or "any"}


def place_cpus(t: Timing, allowed: Iterable[int]) -> CpuPlacement:
    """The placement ``timing:`` asks for, within the CPUs this process may use (systemd's
    ``CPUAffinity=``, a cpuset); CPUs outside them are named in ``refused`` and left out."""
    allowed = sorted(set(allowed))
    notes: list[str] = []

    def within(cpus: tuple[int, ...], option: str) -> tuple[int, ...]:
        outside = [c for c in cpus if c not in allowed]
        if outside:
            notes.append(f"timing.{option}: CPU {', '.join(map(str, outside))} not available to the cell "
                         f"(it may use {', '.join(map(str, allowed))}); left out")
        return tuple(c for c in cpus if c in allowed)

    if t.cpu_affinity is None:  # the last CPU not given to the others
        free = [c for c in allowed if c not in (t.other_cpus or ())]
        scan = (free[-1],) if len(allowed) >= 2 and free else ()
    else:
        scan = within(t.cpu_affinity, "cpu_affinity")
    if t.other_cpus is None:
        rest = tuple(c for c in allowed if c not in scan)
        others = rest if scan and rest else ()
    else:
        others = within(t.other_cpus, "other_cpus")
    return CpuPlacement(scan, others, tuple(notes))


def _tasks(pid: int) -> list[int]:
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return []


def _set(tid: int, cpus: tuple[int, ...], notes: list[str], what: str) -> None:
    try:
        os.sched_setaffinity(tid, set(cpus))
    except (OSError, ValueError) as exc:
        if not isinstance(exc, ProcessLookupError):  # a thread that ended meanwhile
            notes.append(f"CPU affinity {list(cpus)} for {what} refused: {exc}")


def saved_cpus() -> Callable[[], None]:
    """Every thread's CPUs in this process now; call the result to put them back."""
    saved: dict[int, set[int]] = {}
    for tid in _tasks(os.getpid()):
        try:
            saved[tid] = os.sched_getaffinity(tid)
        except OSError:
            continue

    def restore() -> None:
        for tid, cpus in saved.items():
            try:
                os.sched_setaffinity(tid, cpus)
            except OSError:  # ended meanwhile
                pass

    return restore


def apply_placement(p: CpuPlacement, neighbours: Iterable[int] = ()) -> list[str]:
    """Call from the scan thread: it goes to ``p.scan``; every other thread of this process and
    every thread of the ``neighbours`` to ``p.others`` (threads started later inherit their
    creator's CPUs).  Returns log lines for what was refused."""
    notes: list[str] = list(p.refused)
    me = threading.get_native_id()
    if p.scan:
        _set(me, p.scan, notes, "the scan")
    if p.others:
        for tid in _tasks(os.getpid()):
            if tid != me:
                _set(tid, p.others, notes, f"thread {tid}")
        for pid in neighbours:
            for tid in _tasks(pid):
                _set(tid, p.others, notes, f"process {pid}")
    return list(dict.fromkeys(notes))


__all__ = ["CpuPlacement", "apply_placement", "place_cpus", "saved_cpus"]
