"""What the tracker holds, for a display: read from another thread, never from the scan.

The scan mutates the target table; a display copies it once (the dict's values are listed in
one step under the interpreter lock) and reads plain fields from the copies.  A value that
changes meanwhile is at most one scan old, which a picture at a few frames per second cannot
show anyway.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class TargetView:
    id: int
    label: str
    state: str  # a TargetState value
    confidence: float
    bx_mm: float  # along the belt now (belt frame F_B), downstream positive
    by_mm: float  # across the belt
    track_id: int  # the vision worker's track of it (0: none)
    picking: bool  # the pick running now is on it


@dataclass(frozen=True, slots=True)
class BeltView:
    upstream_mm: float  # the pick window along the belt (F_B)
    downstream_mm: float
    speed_mm_s: float
    targets: tuple[TargetView, ...]

    def as_dict(self) -> dict[str, Any]:
        return {"upstream_mm": self.upstream_mm, "downstream_mm": self.downstream_mm,
                "speed_mm_s": self.speed_mm_s,
                "targets": [{"id": t.id, "label": t.label, "state": t.state,
                             "confidence": round(t.confidence, 3), "bx_mm": round(t.bx_mm, 1),
                             "by_mm": round(t.by_mm, 1), "track_id": t.track_id, "picking": t.picking}
                            for t in self.targets]}


def belt_view(planner: Any, now_ns: int) -> BeltView | None:
    """The tracked targets of a :class:`cell.track.planner.TrackingPlanner` now; None for a
    planner without a belt (the synthetic one of ``--simio``)."""
    tracking = getattr(planner, "tracking", None)
    if tracking is None:
        return None
    plan = planner.plan
    picking = plan.target_id if plan is not None else -1
    belt = tracking.belt
    try:  # the scan may be writing the sample ring now: a torn read is one frame's glitch
        s_now = belt.position_at(now_ns) if belt.ready else 0.0
    except (ZeroDivisionError, IndexError):
        s_now = 0.0
    p = planner.params
    return BeltView(p.upstream_mm, p.downstream_mm, belt.velocity,
                    tuple(TargetView(t.id, t.label, str(t.state), t.confidence, t.bx0 + s_now, t.by,
                                     t.track_id, t.id == picking)
                          for t in tracking.table.values()))
