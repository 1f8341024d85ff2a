"""Target table: detections placed on the belt at their exposure time and carried along.

A detection at board point ``(x, y)`` exposed at ``t_e`` is stored as belt coordinates
``by`` (fixed) and ``bx0 = bx(board) − s(t_e)``, so its position along the belt at any time is
``bx0 + s(now)`` — one addition per target per scan.  Duplicates (the same object in later
frames) are merged by nearest neighbour within the duplicate radius; one detection per target
per exposure, so two objects in the same frame are never merged.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Iterable, Iterator

from cell.core.image import Detection, Event
from cell.track.belt import BeltTracker
from cell.track.frame import BeltMap
from cell.track.params import TrackParams


class TargetState(enum.StrEnum):
    NEW = "new"  # seen, not yet confirmed (fewer than min_hits)
    QUEUED = "queued"  # pickable, waiting
    ASSIGNED = "assigned"  # a pick is running on it
    PICKED = "picked"
    MISSED = "missed"


@dataclass(slots=True)
class Target:
    id: int
    label: str
    confidence: float  # best confidence seen
    bx0: float  # belt x minus belt position at exposure (mm): bx(now) = bx0 + s(now)
    by: float  # across the belt (mm)
    angle_b: float  # short-edge grasp axis in F_B (rad)
    width_mm: float
    length_mm: float
    t_first_ns: int
    t_last_ns: int  # latest exposure merged
    s_exposure: float  # belt position at the best detection's exposure (mm)
    board_x: float
    board_y: float
    track_id: int = 0
    hits: int = 1
    attempts: int = 0
    state: TargetState = TargetState.NEW
    reason: str = ""
    votes: dict[str, float] = field(default_factory=dict)
    raised_mm: float = 0.0  # lies this far above the belt, on another object (vision)

    def bx(self, s_now: float) -> float:
        return self.bx0 + s_now


@dataclass(frozen=True, slots=True)
class GoneRecord:
    """A target that left the table, for the statistics writer."""

    id: int
    label: str
    confidence: float
    state: str  # final state: picked | missed
    reason: str  # picked | passed | abandoned | table_full | <pick reason>
    t_first_ns: int
    t_gone_ns: int
    hits: int
    attempts: int
    width_mm: float
    length_mm: float

    def as_event_fields(self) -> tuple[tuple[str, object], ...]:
        return (
            ("target_id", self.id), ("label", self.label), ("confidence", self.confidence),
            ("state", self.state), ("reason", self.reason), ("t_first_ns", self.t_first_ns),
            ("t_gone_ns", self.t_gone_ns), ("hits", self.hits), ("attempts", self.attempts),
            ("width_mm", self.width_mm), ("length_mm", self.length_mm),
        )

    def event(self) -> Event:
        """``target.gone`` for the statistics writer (cell.service.stats)."""
        return Event("target.gone", self.as_event_fields())


class TargetTable:
    """Bounded table of targets on the belt."""

    __slots__ = (
        "params", "map", "_targets", "_next_id", "_gone", "seen", "merged", "dropped_full",
        "passed", "_r2", "version", "_adds", "_exit_key", "_max_bx0",
    )

    def __init__(self, params: TrackParams, belt_map: BeltMap) -> None:
        self.params = params
        self.map = belt_map
        self._targets: dict[int, Target] = {}
        self._next_id = 1
        self._gone: list[GoneRecord] = []
        self._r2 = params.duplicate_radius_mm ** 2
        self.seen = 0  # distinct targets created
        self.merged = 0  # detections merged into an existing target
        self.dropped_full = 0  # targets dropped because the table was full
        self.passed = 0  # targets that left past the downstream line unpicked
        # bumped by every change a schedule could depend on (a target added, removed,
        # confirmed, assigned or released; a merge that moved it or changed its label), not by
        # merges that only add a hit: the planner re-plans on a change, not every scan
        self.version = 0
        # the most downstream target's bx0, kept while the table is unchanged: a scan in which
        # nothing reaches the line costs one comparison, whatever the table holds
        self._adds = 0  # calls of add_detections (a merge may move a target without a version)
        self._exit_key: tuple[int, int] = (-1, -1)
        self._max_bx0 = 0.0

    # ---------------------------------------------------------------- access
    def __len__(self) -> int:
        return len(self._targets)

    def __iter__(self) -> Iterator[Target]:
        return iter(self._targets.values())

    def __contains__(self, tid: int) -> bool:
        return tid in self._targets

    def get(self, tid: int) -> Target | None:
        return self._targets.get(tid)

    def values(self) -> list[Target]:
        return list(self._targets.values())

    def drain_gone(self) -> list[GoneRecord]:
        """Records of targets that left since the last call (for the stats writer)."""
        out = self._gone
        self._gone = []
        return out

    # ---------------------------------------------------------------- input
    def add_detections(
        self, detections: Iterable[Detection], belt: BeltTracker, now_ns: int
    ) -> int:
        """Place new detections on the belt; returns how many new targets were created."""
        self._adds += 1
        created = 0
        m = self.map
        theta = m.frame.theta
        r2 = self._r2
        rad = self.params.duplicate_radius_mm
        targets = self._targets
        for d in detections:
            s_e = belt.position_at(d.t_exposure_ns)
            bxb, by = m.board_to_belt(d.x_mm, d.y_mm)
            bx0 = bxb - s_e
            te = d.t_exposure_ns
            tid = d.track_id
            best: Target | None = None
            best_d2 = r2
            # (picked / missed targets are removed at once, so every entry is live)
            for t in targets.values():
                if tid and t.track_id == tid:
                    best = t  # the vision worker already knows it is the same object
                    break
                dx = t.bx0 - bx0
                if dx > rad or dx < -rad or t.t_last_ns == te:
                    continue  # too far, or already seen in this frame: a different object
                dy = t.by - by
                d2 = dx * dx + dy * dy
                if d2 <= best_d2:
                    best_d2 = d2
                    best = t
            if best is not None:
                self._merge(best, d, bx0, by, s_e, theta)
                continue
            if len(self._targets) >= self.params.max_targets and not self._make_room(belt, now_ns):
                self.dropped_full += 1
                continue
            tid = self._next_id
            self._next_id += 1
            t = Target(
                id=tid, label=d.label, confidence=d.confidence, bx0=bx0, by=by,
                angle_b=math.radians(d.angle_deg) - theta, width_mm=d.width_mm,
                length_mm=d.length_mm, t_first_ns=d.t_exposure_ns, t_last_ns=d.t_exposure_ns,
                s_exposure=s_e, board_x=d.x_mm, board_y=d.y_mm, track_id=d.track_id,
                raised_mm=d.raised_mm,
            )
            t.votes[d.label] = d.confidence
            if self.params.min_hits <= 1:
                t.state = TargetState.QUEUED
            self._targets[tid] = t
            self.seen += 1
            self.version += 1
            created += 1
        return created

    def _merge(self, t: Target, d: Detection, bx0: float, by: float, s_e: float,
               theta: float) -> None:
        self.merged += 1
        t.hits += 1
        if d.t_exposure_ns > t.t_last_ns:
            t.t_last_ns = d.t_exposure_ns
        if d.track_id and not t.track_id:
            t.track_id = d.track_id
        v = t.votes
        v[d.label] = v.get(d.label, 0.0) + d.confidence
        label = max(v, key=v.__getitem__)
        if label != t.label:
            t.label = label
            self.version += 1
        if t.state is TargetState.NEW and t.hits >= self.params.min_hits:
            t.state = TargetState.QUEUED
            self.version += 1
        # geometry follows the best detection, but never under a pick that is running
        if d.confidence > t.confidence and t.state is not TargetState.ASSIGNED:
            self.version += 1
            t.confidence = d.confidence
            t.bx0, t.by = bx0, by
            t.angle_b = math.radians(d.angle_deg) - theta
            t.width_mm, t.length_mm = d.width_mm, d.length_mm
            t.s_exposure = s_e
            t.board_x, t.board_y = d.x_mm, d.y_mm
            t.raised_mm = d.raised_mm

    def _make_room(self, belt: BeltTracker, now_ns: int) -> bool:
        # drop the farthest-downstream target that no pick is working on
        victim: Target | None = None
        for t in self._targets.values():
            if t.state is TargetState.ASSIGNED:
                continue
            if victim is None or t.bx0 > victim.bx0:
                victim = t
        if victim is None:
            return False
        self.dropped_full += 1
        self._remove(victim, TargetState.MISSED, "table_full", now_ns)
        return True

    # ---------------------------------------------------------------- lifecycle
    def update(self, now_ns: int, belt: BeltTracker) -> None:
        """Expire targets past the downstream line (call once per scan)."""
        s_now = belt.position_at(now_ns)
        limit = self.params.downstream_mm - s_now
        key = (self.version, self._adds)
        if key != self._exit_key:
            self._exit_key = key
            self._max_bx0 = max((t.bx0 for t in self._targets.values()), default=-math.inf)
        if self._max_bx0 <= limit:
            return  # nothing has reached the downstream line (the grace only adds to it)
        grace = limit + self.params.assigned_grace_mm
        gone: list[Target] | None = None
        for t in self._targets.values():
            if t.bx0 > limit and (t.state is not TargetState.ASSIGNED or t.bx0 > grace):
                if gone is None:
                    gone = []
                gone.append(t)
        if gone:
            for t in gone:
                self.passed += 1
                # with why the scheduler last passed it over, if it did (low_confidence, …)
                self._remove(t, TargetState.MISSED,
                             f"passed:{t.reason}" if t.reason else "passed", now_ns)

    def assign(self, tid: int) -> bool:
        t = self._targets.get(tid)
        if t is None or t.state is not TargetState.QUEUED:
            return False
        t.state = TargetState.ASSIGNED
        t.attempts += 1
        self.version += 1
        return True

    def release(self, tid: int, reason: str = "") -> bool:
        """Give an assigned target back to the queue (a retry while it is still in the window)."""
        t = self._targets.get(tid)
        if t is None or t.state is not TargetState.ASSIGNED:
            return False
        t.state = TargetState.QUEUED
        t.reason = reason
        self.version += 1
        return True

    def mark_picked(self, tid: int, now_ns: int) -> bool:
        t = self._targets.get(tid)
        if t is None:
            return False
        self._remove(t, TargetState.PICKED, "picked", now_ns)
        return True

    def mark_missed(self, tid: int, reason: str, now_ns: int) -> bool:
        t = self._targets.get(tid)
        if t is None:
            return False
        self._remove(t, TargetState.MISSED, reason, now_ns)
        return True

    def clear(self, now_ns: int, reason: str = "cleared") -> None:
        for t in list(self._targets.values()):
            self._remove(t, TargetState.MISSED, reason, now_ns)

    def _remove(self, t: Target, state: TargetState, reason: str, now_ns: int) -> None:
        t.state = state
        t.reason = reason
        del self._targets[t.id]
        self.version += 1
        if len(self._gone) >= 4096:  # nobody drains: keep the newest, never grow unbounded
            del self._gone[:1024]
        self._gone.append(GoneRecord(
            id=t.id, label=t.label, confidence=t.confidence, state=str(state), reason=reason,
            t_first_ns=t.t_first_ns, t_gone_ns=now_ns, hits=t.hits, attempts=t.attempts,
            width_mm=t.width_mm, length_mm=t.length_mm,
        ))
