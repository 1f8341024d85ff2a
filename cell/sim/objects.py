"""Waste objects: category, shape, size, pose, mass and the material facts grasps depend on.

Sizes are the object's footprint on the belt: ``length`` along its long axis (at ``yaw``),
``width`` across it, ``height`` above its resting surface.  Category figures are typical of
household waste (a 0.5 l PET bottle is ~65 mm across and ~210 mm long and weighs ~25 g empty; a
330 ml can 66 × 115 mm, 15 g; a glass beer bottle 60 × 230 mm, 200–400 g).  Force windows follow
the paper's recipe forces (glass 20 N, plastic 10 N, other 13 N): the lower bound is what holds
the mass against the Delta's accelerations (two pads, μ ≈ 0.5, ~15 m/s² on top of g), the upper
bound is where glass cracks or fruit bruises.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

G = 9.81
LIFT_ACCEL = 15.0  # m/s² the Delta puts on a held object when it lifts and swings
PAD_MU = 0.5  # friction of the gripper pads on typical waste


@dataclass(frozen=True)
class CategorySpec:
    label: str
    shape: str  # bottle | can | carton | bag | fruit | generic | leaf | scrap
    length: tuple[float, float]  # mm range
    width: tuple[float, float]
    height: tuple[float, float]  # as a fraction of width when `height_of_width`, else mm
    mass_g: tuple[float, float]
    max_force: tuple[float, float] = (200.0, 200.0)  # N; above this a fragile object breaks
    fragile: bool = False
    porous_p: float = 0.0  # probability a sampled object is porous (cardboard, tissue)
    flat_p: float = 0.0  # probability it has a flat top a suction cup can seal on
    gripper_ok: bool = True  # the tool a cell integrator would choose
    suction_ok: bool = False
    height_of_width: bool = False
    colours: tuple[tuple[int, int, int], ...] = ((128, 128, 128),)  # BGR
    translucent: bool = False
    distractor: bool = False


CATEGORIES: dict[str, CategorySpec] = {c.label: c for c in (
    CategorySpec("plastic_bottle", "bottle", (170, 260), (55, 80), (0.95, 1.0), (18, 80),
                 max_force=(45, 60), flat_p=0.0, height_of_width=True, translucent=True,
                 colours=((200, 210, 205), (170, 200, 160), (200, 170, 120), (215, 215, 220))),
    CategorySpec("glass_bottle", "bottle", (200, 290), (58, 78), (0.97, 1.0), (220, 480),
                 max_force=(26, 34), fragile=True, height_of_width=True, translucent=True,
                 colours=((40, 110, 40), (20, 60, 110), (190, 200, 195))),
    CategorySpec("metal_can", "can", (100, 168), (52, 68), (0.97, 1.0), (12, 45),
                 max_force=(60, 80), height_of_width=True,
                 colours=((175, 175, 180), (150, 155, 160), (40, 40, 190), (190, 120, 30))),
    CategorySpec("carton", "carton", (90, 200), (60, 110), (25, 75), (20, 90),
                 max_force=(80, 100), porous_p=0.12, flat_p=1.0, suction_ok=True, gripper_ok=True,
                 colours=((235, 235, 235), (80, 150, 210), (60, 60, 170), (200, 200, 120))),
    CategorySpec("bag", "bag", (150, 300), (100, 220), (4, 25), (4, 25), flat_p=0.9,
                 suction_ok=True, gripper_ok=False,
                 colours=((240, 240, 240), (40, 40, 40), (60, 160, 60), (200, 120, 60)),
                 translucent=True),
    CategorySpec("fruit", "fruit", (60, 95), (0.92, 1.0), (0.9, 1.0), (90, 260),
                 max_force=(18, 28), fragile=True, height_of_width=True,
                 colours=((40, 40, 200), (40, 200, 230), (30, 130, 240), (60, 170, 90))),
    CategorySpec("other", "generic", (50, 150), (40, 100), (20, 70), (20, 200),
                 max_force=(60, 100), flat_p=0.4, porous_p=0.2,
                 colours=((120, 100, 90), (90, 90, 140), (160, 150, 140))),
    CategorySpec("leaf", "leaf", (60, 180), (30, 90), (1, 4), (1, 6), flat_p=0.5,
                 gripper_ok=False, colours=((40, 120, 60), (30, 90, 90), (50, 140, 110)),
                 distractor=True),
    CategorySpec("scrap", "scrap", (20, 90), (15, 60), (0.5, 3), (0.5, 4), porous_p=0.8,
                 flat_p=0.8, gripper_ok=False,
                 colours=((230, 230, 230), (200, 215, 225), (180, 190, 200)), distractor=True),
)}


@dataclass(slots=True)
class WasteObject:
    """One object in the world; mutable because the world moves it."""

    oid: int
    label: str
    shape: str
    length: float
    width: float
    height: float
    mass_kg: float
    min_force: float  # N: below this it slips out of the fingers
    max_force: float  # N: above this a fragile object breaks (a tough one deforms)
    fragile: bool
    porous: bool
    flat: bool
    colour: tuple[int, int, int]
    translucent: bool
    distractor: bool
    gripper_ok: bool
    suction_ok: bool
    # pose: on the belt, the belt coordinate bx (world x = bx + belt travel) stays fixed
    bx: float = 0.0
    y: float = 0.0
    yaw: float = 0.0  # degrees, long axis from world +x
    base_z: float = 0.0  # resting height above the belt (on top of another object)
    state: str = "belt"  # belt | held | gone
    under: int = -1  # the object this one lies on (-1 = the belt)
    seed: int = 0  # per-object texture seed
    attempts: int = 0

    @property
    def top_z(self) -> float:
        return self.base_z + self.height

    def world_xy(self, travel: float) -> tuple[float, float]:
        return self.bx + travel, self.y

    def width_at(self, axis_deg: float) -> float:
        """Extent of the object along a direction ``axis_deg`` (the fingers' closing axis)."""
        d = math.radians(axis_deg - self.yaw)
        c, s = abs(math.cos(d)), abs(math.sin(d))
        if self.shape in ("bottle", "can"):
            # a lying cylinder: elliptical section, capped by its length
            return min(self.width / max(s, 1e-6), self.length) if s > 1e-6 else self.length
        if self.shape == "fruit":
            return math.hypot(self.length * c, self.width * s)  # an ellipse's extent
        return self.length * c + self.width * s

    def radius(self) -> float:
        return 0.5 * math.hypot(self.length, self.width)


def sample_object(rng: np.random.Generator, oid: int, label: str) -> WasteObject:
    """A new object of a category with sizes, mass and material drawn from its ranges."""
    spec = CATEGORIES[label]
    length = float(rng.uniform(*spec.length))
    if spec.shape == "fruit":
        width = length * float(rng.uniform(*spec.width))
    else:
        width = float(rng.uniform(*spec.width))
        if width > length:
            length, width = width, length
    h = float(rng.uniform(*spec.height))
    height = h * width if spec.height_of_width else h
    mass = float(rng.uniform(*spec.mass_g)) / 1000.0
    min_force = mass * (G + LIFT_ACCEL) / (2 * PAD_MU)
    max_force = float(rng.uniform(*spec.max_force))
    colour = spec.colours[int(rng.integers(len(spec.colours)))]
    return WasteObject(
        oid=oid, label=label, shape=spec.shape, length=length, width=width, height=height,
        mass_kg=mass, min_force=min_force, max_force=max_force, fragile=spec.fragile,
        porous=bool(rng.random() < spec.porous_p), flat=bool(rng.random() < spec.flat_p),
        colour=colour, translucent=spec.translucent, distractor=spec.distractor,
        gripper_ok=spec.gripper_ok, suction_ok=spec.suction_ok,
        yaw=float(rng.uniform(-180.0, 180.0)), seed=int(rng.integers(1 << 30)))


IRREGULAR_SHAPES = ("bag", "leaf", "scrap")  # random outlines, not symmetric about their centre
IRREGULAR_VERTICES = 14  # outline vertices of a bag, leaf or scrap


def footprint(obj: WasteObject, x: float, y: float, n: int = 0) -> np.ndarray:
    """The object's outline on the belt plane as an (k, 2) polygon around (x, y) (world mm).

    ``n`` is the number of points for smooth outlines (fruit); polygons keep their own."""
    L, W = obj.length / 2, obj.width / 2
    if obj.shape in ("fruit",):
        t = np.linspace(0, 2 * np.pi, n or 32, endpoint=False)
        pts = np.stack([L * np.cos(t), W * np.sin(t)], 1)
    elif obj.shape == "bottle":
        # body, shoulder and neck (neck towards +x of the object)
        neck = 0.22 * obj.width
        pts = np.array([[-L, -W], [0.45 * L, -W], [0.7 * L, -neck], [L, -neck], [L, neck],
                        [0.7 * L, neck], [0.45 * L, W], [-L, W]])
    elif obj.shape in IRREGULAR_SHAPES:
        # The outline's vertices are the object's shape (random radii per vertex), so their
        # number is fixed: asking for more points must not give another bag.
        rs = np.random.default_rng(obj.seed)
        k = IRREGULAR_VERTICES
        t = np.linspace(0, 2 * np.pi, k, endpoint=False) + rs.uniform(-0.15, 0.15, k)
        rr = rs.uniform(0.75, 1.05, k) if obj.shape != "leaf" else np.ones(k)
        if obj.shape == "leaf":
            pts = np.stack([L * np.cos(t), W * np.sin(t) * np.abs(np.sin(t)) ** 0.3], 1)
        else:
            pts = np.stack([L * rr * np.cos(t), W * rr * np.sin(t)], 1)
    else:
        pts = np.array([[-L, -W], [L, -W], [L, W], [-L, W]])
    c, s = math.cos(math.radians(obj.yaw)), math.sin(math.radians(obj.yaw))
    R = np.array([[c, -s], [s, c]])
    return pts @ R.T + np.array([x, y])


def centre(obj: WasteObject, x: float, y: float) -> tuple[float, float]:
    """Where the object is on the belt plane when its reference point is at (x, y).

    Regular shapes are symmetric about their reference point (a bottle's is the centre of
    its box, neck included).  An irregular outline (a crumpled bag) is not: its reference
    point is only where its random radii were drawn from, so its position is the area
    centroid of its outline — the centre of its visible face, where a cup holds it best.
    """
    if obj.shape not in IRREGULAR_SHAPES:
        return x, y
    p = footprint(obj, x, y)
    q = np.roll(p, -1, axis=0)
    cross = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
    a = cross.sum() / 2.0
    if abs(a) < 1e-9:
        return x, y
    cx = float(((p[:, 0] + q[:, 0]) * cross).sum() / (6.0 * a))
    cy = float(((p[:, 1] + q[:, 1]) * cross).sum() / (6.0 * a))
    return cx, cy
