"""A 1-D search shared by the kinematics and the scheduler: where a predicate changes.

Used for "when can the robot first meet the object" (:func:`cell.kin.motion.intercept_time`),
"how far out is the Delta still reachable" (:mod:`cell.track.reach`) and "how late may a
grasp still start" (:mod:`cell.track.schedule`).
"""
from __future__ import annotations

from collections.abc import Callable


def find_edge(pred: Callable[[float], bool], t0: float, t_max: float, step: float,
              tol: float) -> tuple[float, float] | None:
    """Where ``pred`` first differs from ``pred(t0)`` in ``(t0, t_max]``.

    Walks from ``t0`` in steps of ``step`` (the last one at most ``t_max``), then halves the
    interval that holds the change to ``tol``.  Returns ``(same, changed)``: ``pred(same)`` is
    ``pred(t0)``, ``pred(changed)`` is not, and they lie at most ``tol`` apart; None if every
    step agreed with ``t0``.  A change that turns back within one step can be missed.
    """
    start = pred(t0)
    same, t = t0, t0 + step
    while t <= t_max + 1e-12:
        if pred(t) != start:
            changed = t
            while changed - same > tol:
                mid = 0.5 * (same + changed)
                if pred(mid) == start:
                    same = mid
                else:
                    changed = mid
            return same, changed
        same, t = t, t + step
    return None
