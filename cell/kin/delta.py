"""Inverse and forward kinematics of a 3-arm rotary Delta robot (Hornet 565 class).

Frames.  The *base frame* has its origin at the centre of the plane that holds the three
motor axes, z up (the platform hangs at negative z).  The *robot frame* is the frame the
robot's TCP server speaks in (``MA:x..,y..,z..``): same x/y axes, origin shifted along z
by ``z_offset`` so that ``z_robot = z_base + z_offset``.  Rotation r about z is a separate
fourth axis (a telescopic shaft on the Hornet) and does not enter the Delta kinematics.

Arm i has its motor axis at distance ``base_radius`` from the centre, in direction
``arm_angles_deg[i]``, axis tangent to the circle; its upper arm swings in the radial/vertical
plane.  Joint angle theta = 0 is a horizontal upper arm pointing outward, positive theta
turns it *down*.  Each lower arm (a parallelogram of two rods, so the platform only
translates) joins the platform at ``platform_radius`` from the platform centre.

Default figures (documented, not measured on a robot):

* base radius 225 mm, platform radius 75 mm, upper arm 315 mm, lower arm 825 mm, arms at
  90°/210°/330° -- the Hornet-565-class figures given in the project brief.  Omron publishes
  for the Hornet 565 a working diameter of 1130 mm, ±0.1 mm repeatability (cited by the
  paper) and 3 arms + theta; its link lengths are not published, so these lengths are a
  plausible class geometry, not the vendor's drawing.
* z_offset = -100 mm: chosen (not published) so the reference cell's figures land where a
  Hornet 565 has them -- home (0, 0, -790) is in the widest band of the workspace
  (reach radius ≈ 640 mm), the bins at z = -810 (radius ≤ 502 mm) are reachable, and the
  belt plane z = -970 still has ≈ 510 mm reach radius.  With these lengths the platform is
  at base z ≈ -681.5 mm when the upper arms are horizontal.
* joint limits -45° .. +100°: keeps the arms away from the folded (theta → -90°) and the
  stretched-out (lower arm in line with the upper arm) singular regions.

All functions use plain floats (no numpy) because the simulator calls them in its hot loop.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class DeltaGeometry:
    base_radius: float = 225.0  # mm, centre to motor axis
    platform_radius: float = 75.0  # mm, platform centre to lower-arm joint
    upper_arm: float = 315.0  # mm
    lower_arm: float = 825.0  # mm
    arm_angles_deg: tuple[float, float, float] = (90.0, 210.0, 330.0)
    z_offset: float = -100.0  # mm, z_robot = z_base + z_offset
    theta_min_deg: float = -45.0
    theta_max_deg: float = 100.0

    def __post_init__(self) -> None:
        if min(self.base_radius, self.upper_arm, self.lower_arm) <= 0 or self.platform_radius < 0:
            raise ValueError("Delta lengths must be positive")
        if self.lower_arm <= self.upper_arm:
            raise ValueError("lower arm must be longer than the upper arm")
        if not self.theta_min_deg < self.theta_max_deg:
            raise ValueError("theta_min_deg must be below theta_max_deg")


HORNET_565 = DeltaGeometry()


def _arm_frames(g: DeltaGeometry) -> tuple[tuple[float, float], ...]:
    return tuple((math.cos(math.radians(a)), math.sin(math.radians(a))) for a in g.arm_angles_deg)


def _ik_arm(g: DeltaGeometry, a: float, b: float, c: float) -> float | None:
    """Joint angle (rad) for one arm; (a, b, c) = target in the arm's radial/tangent/z axes."""
    lu = g.upper_arm
    big_a = (g.base_radius - g.platform_radius) - a
    k = g.lower_arm * g.lower_arm - lu * lu - big_a * big_a - b * b - c * c
    rho = math.hypot(big_a, c)
    if rho == 0.0:
        return None
    q = k / (2.0 * lu * rho)
    if not -1.0 <= q <= 1.0:
        return None  # sphere of the lower arm does not meet the elbow circle
    # big_a*cos(t) + c*sin(t) = k/(2 lu); the '+' root is the elbow-out branch
    return math.atan2(c, big_a) + math.acos(q)


def inverse(x: float, y: float, z: float, g: DeltaGeometry = HORNET_565,
            check_limits: bool = True) -> tuple[float, float, float] | None:
    """Joint angles (degrees) for a platform position in the robot frame, or None if unreachable.

    Unreachable = no real solution, non-finite input, or (with ``check_limits``) a joint
    outside ``[theta_min_deg, theta_max_deg]``.
    """
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return None
    zb = z - g.z_offset
    out: list[float] = []
    lo, hi = math.radians(g.theta_min_deg), math.radians(g.theta_max_deg)
    for ca, sa in _arm_frames(g):
        t = _ik_arm(g, x * ca + y * sa, -x * sa + y * ca, zb)
        if t is None:
            return None
        if t > math.pi:
            t -= 2.0 * math.pi
        if zb >= -g.upper_arm * math.sin(t):
            return None  # platform at or above the elbow: not the hanging assembly
        if check_limits and not lo <= t <= hi:
            return None
        out.append(math.degrees(t))
    return (out[0], out[1], out[2])


def forward(theta_deg: tuple[float, float, float] | list[float],
            g: DeltaGeometry = HORNET_565) -> tuple[float, float, float] | None:
    """Platform position (robot frame) for three joint angles in degrees, or None if none exists.

    Trilateration of the three spheres of radius lower_arm around the elbows shifted inward
    by the platform radius; of the two intersections the lower one is the real platform.
    """
    if len(theta_deg) != 3 or not all(math.isfinite(t) for t in theta_deg):
        return None
    d = g.base_radius - g.platform_radius
    pts = []
    for (ca, sa), t in zip(_arm_frames(g), theta_deg):
        tr = math.radians(t)
        rr = d + g.upper_arm * math.cos(tr)
        pts.append((rr * ca, rr * sa, -g.upper_arm * math.sin(tr)))
    p1, p2, p3 = pts
    ex = _sub(p2, p1)
    dd = _norm(ex)
    if dd == 0.0:
        return None
    ex = _scale(ex, 1.0 / dd)
    v13 = _sub(p3, p1)
    i = _dot(ex, v13)
    ey = _sub(v13, _scale(ex, i))
    ny = _norm(ey)
    if ny == 0.0:
        return None
    ey = _scale(ey, 1.0 / ny)
    ez = _cross(ex, ey)
    j = _dot(ey, v13)
    # equal radii: r1 = r2 = r3
    px = dd / 2.0
    py = (i * i + j * j) / (2.0 * j) - i * px / j
    h2 = g.lower_arm * g.lower_arm - px * px - py * py
    if h2 < 0.0:
        return None
    h = math.sqrt(h2)
    base = _add(p1, _add(_scale(ex, px), _scale(ey, py)))
    a = _add(base, _scale(ez, h))
    b = _sub(base, _scale(ez, h))
    low = a if a[2] < b[2] else b
    return (low[0], low[1], low[2] + g.z_offset)


def reachable(x: float, y: float, z: float, g: DeltaGeometry = HORNET_565) -> bool:
    return inverse(x, y, z, g) is not None


def joint_rates(x: float, y: float, z: float, vx: float, vy: float, vz: float,
                g: DeltaGeometry = HORNET_565, h: float = 1e-3) -> tuple[float, float, float] | None:
    """Joint speeds (deg/s) for a Cartesian velocity (mm/s) at a point, by central differences."""
    n = math.sqrt(vx * vx + vy * vy + vz * vz)
    if n == 0.0:
        return (0.0, 0.0, 0.0)
    ux, uy, uz = vx / n * h, vy / n * h, vz / n * h
    a = inverse(x + ux, y + uy, z + uz, g, check_limits=False)
    b = inverse(x - ux, y - uy, z - uz, g, check_limits=False)
    if a is None or b is None:
        return None
    return tuple((ai - bi) / (2.0 * h) * n for ai, bi in zip(a, b))  # type: ignore[return-value]


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _scale(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _norm(a):
    return math.sqrt(_dot(a, a))


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
