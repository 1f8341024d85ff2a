"""Move-time models the scheduler can use (swappable behind one call signature).

``model(p0, p1, speed_scale, accel_scale) -> seconds`` with p = (x, y, z, r), mm and degrees,
rest to rest.  ``speed_scale`` scales the speed only (a ``RobotCommand`` keeps ``accel_pct``
at 100 unless set), ``accel_scale`` the acceleration and deceleration.
:class:`TrapezoidMoveTime` is a closed form of the same trapezoid that ``cell.kin.motion`` plans
(straight line, symmetric accel/decel, rotation axis in parallel) -- about ten times cheaper,
which matters when 50 targets are ranked.  :class:`KinMoveTime` calls ``cell.kin.motion`` itself
(joint-speed caps, S-curves) for when exactness matters more than time.
"""
from __future__ import annotations

import math
from typing import Any, Protocol, Sequence


class MoveTimeModel(Protocol):
    def __call__(self, p0: Sequence[float], p1: Sequence[float], speed_scale: float = 1.0,
                 accel_scale: float = 1.0) -> float: ...


def _trap(length: float, v: float, a: float) -> float:
    if length <= 0.0:
        return 0.0
    if length * a >= v * v:  # reaches cruise speed
        return length / v + v / a
    return 2.0 * math.sqrt(length / a)


class TrapezoidMoveTime:
    """Closed-form rest-to-rest trapezoid (default 5 m/s, 50 m/s²; r axis 1000 °/s, 10000 °/s²)."""

    __slots__ = ("v_max", "a_max", "r_speed", "r_accel", "scurve")

    def __init__(self, v_max: float = 5000.0, a_max: float = 50000.0,
                 r_speed: float = 1000.0, r_accel: float = 10000.0, scurve: bool = False) -> None:
        self.v_max, self.a_max = float(v_max), float(a_max)
        self.r_speed, self.r_accel = float(r_speed), float(r_accel)
        self.scurve = scurve

    @classmethod
    def from_limits(cls, limits: Any) -> "TrapezoidMoveTime":
        """From a ``cell.kin.motion.MotionLimits`` (duck-typed; decel taken equal to accel)."""
        return cls(limits.v_max, min(limits.a_max, limits.d_max), limits.r_speed,
                   limits.r_accel, bool(getattr(limits, "scurve", False)))

    def cruise_mm_s(self, speed_scale: float = 1.0) -> float | None:
        """The speed a straight move of 1 m or longer cruises at (the pick machine's speed for
        a trace along the belt), or None where such a move would not reach it."""
        v = self.v_max * min(max(speed_scale, 0.01), 1.0)
        return v if 1000.0 * self.a_max * (0.5 if self.scurve else 1.0) >= v * v else None

    def __call__(self, p0: Sequence[float], p1: Sequence[float], speed_scale: float = 1.0,
                 accel_scale: float = 1.0) -> float:
        k = min(max(speed_scale, 0.01), 1.0)
        # cycloidal ramps cover the same distance as a trapezoid at half the acceleration
        ka = min(max(accel_scale, 0.01), 1.0) * (0.5 if self.scurve else 1.0)
        dx = p1[0] - p0[0]
        dy = p1[1] - p0[1]
        dz = p1[2] - p0[2]
        t = _trap(math.sqrt(dx * dx + dy * dy + dz * dz), self.v_max * k, self.a_max * ka)
        if len(p0) > 3 and len(p1) > 3:
            tr = _trap(abs(p1[3] - p0[3]), self.r_speed * k, self.r_accel * ka)
            if tr > t:
                t = tr
        return t


class KinMoveTime:
    """Adapter to ``cell.kin.motion.move_time``."""

    __slots__ = ("limits", "_mt")

    def __init__(self, limits: Any = None) -> None:
        from cell.kin import motion

        self.limits = motion.DEFAULT_LIMITS if limits is None else limits
        self._mt = motion.move_time

    def __call__(self, p0: Sequence[float], p1: Sequence[float], speed_scale: float = 1.0,
                 accel_scale: float = 1.0) -> float:
        lim = self.limits
        if speed_scale != 1.0 or accel_scale != 1.0:
            a = 100.0 * accel_scale
            lim = lim.scaled(100.0 * speed_scale, a, a)
        return self._mt(tuple(p0), tuple(p1), lim)


def default_move_time() -> TrapezoidMoveTime:
    """The kinematics module's default limits in closed form (5 m/s, 50 m/s² if absent)."""
    try:
        from cell.kin.motion import DEFAULT_LIMITS
    except ImportError:  # kinematics not there: the brief's figures
        return TrapezoidMoveTime()
    return TrapezoidMoveTime.from_limits(DEFAULT_LIMITS)
