"""Planning in the scan thread's slack: the planner's search runs after a scan, its offer is the
next scan's input.

The search for the next pick (intercepts of up to 16 candidates, neighbours' clearance, the bin
pose) costs ~100-400 µs with 50-200 targets; inside the step it made a scan's cost grow with the
target count.  Here it runs after ``write``, before the sleep, when the time left to the next
deadline is more than ``reserve`` (or 1.5 typical searches) and a margin; else it waits for the
next slack.
The scan thread, not another one: the interpreter lock lets only one run at a time anyway, and a
planner thread holding it when the scan wakes would make the scan late (``cell bench scan --why``
counts those as gil).  The offer goes into the next input image, so a recording replays it.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from cell.core.image import InputImage, PlanOffer


@dataclass
class SlackPlanner:
    """``hook(left_ns)`` is the engine's slack callback; ``take()`` the next read's offer."""

    propose: Callable[[Any, int], PlanOffer | None]  # Controller.propose
    robot: Callable[[], Any]  # the latest input image (the robots' states in it)
    deadline: Callable[[], int]  # the next scan's deadline
    reserve_ns: int = 300_000  # at least this much time must be left (more after costly searches)
    margin_ns: int = 100_000
    durations_ns: list[int] = field(default_factory=list)
    skipped: int = 0  # slacks too short for a search (one ran in a later slack)
    _offer: PlanOffer | None = None
    _typical_ns: float = 0.0  # a moving average of what a search costs here

    def hook(self, left_ns: int) -> None:
        if self._offer is not None:
            return  # the last one is still to be read
        # the search may run into the engine's spin (it keeps the CPU as busy as the spin would)
        # but must end before the deadline
        if left_ns < max(self.reserve_ns, 1.5 * self._typical_ns) + self.margin_ns:
            self.skipped += 1
            self._typical_ns *= 0.98  # one slow search must not keep the planner out for good
            return
        t0 = time.perf_counter_ns()
        offer = self.propose(self.robot(), self.deadline())
        dt = time.perf_counter_ns() - t0
        if dt > 20_000 or offer is not None:  # the gate's quick "nothing new" is not a search
            self._typical_ns += 0.1 * (dt - self._typical_ns) if self._typical_ns else dt
            if len(self.durations_ns) < 200_000:
                self.durations_ns.append(dt)
        self._offer = offer

    def take(self, inp: InputImage) -> InputImage:
        """``inp`` with the offer made since the last scan (if any)."""
        offer, self._offer = self._offer, None
        return inp if offer is None else replace(inp, plan=offer)

    def summary(self) -> dict[str, float]:
        d = np.asarray(self.durations_ns, dtype=np.float64) / 1e3
        if not len(d):
            return {"searches": 0, "skipped": self.skipped}
        p = np.percentile(d, [50, 99])
        return {"searches": int(len(d)), "p50_us": float(p[0]), "p99_us": float(p[1]), "max_us": float(d.max()),
                "skipped": self.skipped}
