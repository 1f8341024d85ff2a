"""The belt world: objects arriving, riding the belt, being picked, landing in bins or on the floor.

Stepped on a virtual clock with :meth:`World.advance` (integer nanoseconds).  Everything random
comes from one ``numpy.random.Generator`` seeded by the scenario (or the caller), split into
independent streams for the feed, the tool and the camera, so a run with the same scenario and
seed is identical whether or not frames are rendered.

The world holds the truth: true geometry (:mod:`cell.sim.scenario` describes the frames), true
object poses, true belt travel.  What the controller may see leaves through sensor-like accessors
only: :meth:`encoder_count`, :meth:`tool_sensors`, rendered frames (:meth:`poll_frames`).

Objects on the belt store a belt coordinate ``bx``; world x = ``bx + travel``, so moving the belt
costs nothing per object.

Robots: ``robot_offsets`` stands one robot per entry along the belt (mm downstream of robot 0),
each a :class:`~cell.sim.site.RobotSite` in :attr:`World.sites` with its own tool, frame and bins.
The single-robot names (``tool``, ``tool_pose``, ``attach_tool``, ``land``, ...) are robot 0's.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cell.sim.grasp import Attempt, ToolCommand, ToolPhysics, ToolPose, ToolSensors, ToolSpec
from cell.sim.objects import WasteObject, sample_object
from cell.sim.scenario import Geometry, Scenario, belt_for_robots, robot_geometry, touch_noise
from cell.sim.site import RobotSite
from cell.sim.truth import Truth

NS = 1_000_000_000


class BeltDrive(Protocol):
    """The true belt surface speed the conveyor drive produces (mm/s, negative = reverse).

    A drive that integrates its own travel (``advance(t_ns)`` and ``belt_mm``, like the plant's
    belt in :mod:`cell.sim.plant_devices`) is followed exactly instead of integrated here."""

    @property
    def speed_mm_s(self) -> float: ...


@dataclass
class ConstantBelt:
    speed_mm_s: float = 104.0


@dataclass
class Board:
    """The calibration board lying on the belt (pose of its origin, first inner corner)."""

    bx: float  # belt coordinate of the origin
    y: float
    yaw: float  # degrees, board x axis from world +x
    on_belt: bool = True

    # 8 x 11 squares of 20 mm; inner corners (20 i, 20 j); markers in the corner squares
    MARKERS = ((-10.0, -10.0), (190.0, -10.0), (-10.0, 130.0), (190.0, 130.0))

    def to_world(self, pts: np.ndarray, travel: float) -> np.ndarray:
        """Board-frame points (n, 2) → world xy.  Board y is clockwise of x seen from above."""
        p = np.asarray(pts, dtype=float).reshape(-1, 2)
        c, s = math.cos(math.radians(self.yaw)), math.sin(math.radians(self.yaw))
        x = c * p[:, 0] + s * p[:, 1]
        y = s * p[:, 0] - c * p[:, 1]
        return np.stack([x + self.bx + travel, y + self.y], 1)

    def from_world(self, xw: np.ndarray, yw: np.ndarray, travel: float) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(math.radians(self.yaw)), math.sin(math.radians(self.yaw))
        dx, dy = xw - (self.bx + travel), yw - self.y
        return c * dx + s * dy, s * dx - c * dy


class World:
    """The simulated plant's physical state; see the module docstring."""

    def __init__(self, scenario: Scenario, seed: int | None = None, render: bool = False,
                 tool_spec: ToolSpec | None = None, t0_ns: int = 0, belt: BeltDrive | None = None,
                 spawn: bool = True, robot_offsets: tuple[float, ...] = (0.0,)):
        offsets = tuple(float(o) for o in robot_offsets)
        if not offsets or offsets[0] != 0.0 or any(b <= a for a, b in zip(offsets, offsets[1:])):
            raise ValueError(f"robot_offsets must start at 0 and increase, got {robot_offsets!r}")
        self.scenario = scenario
        self.geometry: Geometry = belt_for_robots(scenario.truth, offsets)  # robot 0's frame
        self.seed = scenario.seed if seed is None else seed
        root = np.random.SeedSequence(self.seed)
        feed_ss, tool_ss, cam_ss, touch_ss = root.spawn(4)
        extra_ss = root.spawn(len(offsets) - 1)  # robots k >= 1: later children, robot 0's unchanged
        self.rng_feed = np.random.default_rng(feed_ss)
        self.rng_tool = np.random.default_rng(tool_ss)
        self.rng_touch = np.random.default_rng(touch_ss)
        self.t_ns = t0_ns
        # standalone: the belt at the speed the drive really gives for the nominal setpoint
        self.belt: BeltDrive = belt or ConstantBelt(
            scenario.belt_speed_mm_s * (1.0 + scenario.perturbation.drive_speed_pct / 100.0))
        self.travel = 0.0  # true belt travel since start, mm
        # a drive model with its own travel (the plant's belt) is followed exactly
        self._belt_mm = getattr(self.belt, "belt_mm", None) if hasattr(self.belt, "advance") else None
        self._belt_mm0 = self._belt_mm or 0.0
        self.objects: list[WasteObject] = []  # on the belt or held
        self.truth = Truth()
        spec = tool_spec or ToolSpec()
        self.sites: list[RobotSite] = []
        for k, off in enumerate(offsets):
            if k == 0:
                rng_tool, rng_touch = self.rng_tool, self.rng_touch
            else:
                rng_tool, rng_touch = (np.random.default_rng(ss) for ss in extra_ss[k - 1].spawn(2))
            tool = ToolPhysics(spec, rng_tool, scenario.cup_leak, scenario.wrong_tool_success)
            self.sites.append(RobotSite(self, k, off, robot_geometry(self.geometry, k, off), tool, rng_touch))
        self.board: Board | None = None
        self._spawn_enabled = spawn
        self._pending: deque[WasteObject] = deque()  # generated, not yet on the belt (bx order)
        self._next_oid = 1
        self._feed_bx = self.geometry.belt_start_x  # belt coordinate where the next batch begins
        self._round = 0
        self.camera = None
        if render:
            from cell.sim.camera import Camera
            self.camera = Camera(self, np.random.default_rng(cam_ss))
        self.frames: deque = deque()
        self.max_substep_s = 0.001
        if spawn:
            self._refill()

    # -- robot 0 under its single-robot names -------------------------------------------------
    @property
    def tool(self) -> ToolPhysics:
        return self.sites[0].tool

    @property
    def tool_pose(self) -> ToolPose | None:
        return self.sites[0].tool_pose

    @tool_pose.setter
    def tool_pose(self, pose: ToolPose | None) -> None:
        self.sites[0].tool_pose = pose

    @property
    def tool_cmd(self) -> ToolCommand:
        return self.sites[0].tool_cmd

    @tool_cmd.setter
    def tool_cmd(self, cmd: ToolCommand) -> None:
        self.sites[0].tool_cmd = cmd

    @property
    def sensor_sink(self) -> Callable[[ToolPhysics], None] | None:
        """Called with the ToolPhysics after every tool step (plant feedback)."""
        return self.sites[0].sensor_sink

    @sensor_sink.setter
    def sensor_sink(self, sink: Callable[[ToolPhysics], None] | None) -> None:
        self.sites[0].sensor_sink = sink

    @property
    def _tcp(self) -> tuple[float, float, float, float] | None:
        return self.sites[0]._tcp

    @property
    def _held_pose(self) -> tuple:
        return self.sites[0]._held_pose

    @property
    def _yaw_r(self) -> float:
        return self.sites[0]._yaw_r

    @property
    def _T_rw(self) -> np.ndarray:
        return self.sites[0]._T_rw

    @property
    def belt_speed_mm_s(self) -> float:
        """True belt speed now (the plant's belt names it ``belt_speed_mm_s``)."""
        b = self.belt
        return b.speed_mm_s if hasattr(b, "speed_mm_s") else b.belt_speed_mm_s

    # -- time --------------------------------------------------------------------------------
    def advance(self, t_ns: int) -> None:
        """Step the world to ``t_ns`` (sub-stepping finely while any tool is busy).

        The tool commands are read once per call: they change between scans, not inside one."""
        tools = [(s, s.command()) for s in self.sites if s.tool_pose is not None]
        while self.t_ns < t_ns:
            busy = False
            for s, _ in tools:
                if s.busy():
                    busy = True
                    break
            limit = t_ns
            if busy:
                limit = min(limit, self.t_ns + int(self.max_substep_s * NS))
            else:
                limit = min(limit, self.t_ns + NS // 20)  # spawn/exit checks at 20 Hz at least
            dt = (limit - self.t_ns) / NS
            t_prev, travel_prev = self.t_ns, self.travel
            if self._belt_mm is not None:
                self.belt.advance(limit)  # the drive integrates its own ramps: take its travel
                self.travel = self.belt.belt_mm - self._belt_mm0
            else:
                self.travel += self.belt_speed_mm_s * dt
            self.t_ns = limit
            for s, cmd in tools:
                s.step(limit, dt, cmd)
            self._belt_events()
            # exposures inside this step see the belt where it was then (the step schedule does
            # not depend on the camera, so rendering never changes the truth)
            while self.camera is not None and self.camera.next_exposure_ns <= self.t_ns:
                te = self.camera.next_exposure_ns
                f = (te - t_prev) / max(self.t_ns - t_prev, 1)
                self.camera.expose(te, travel_prev + f * (self.travel - travel_prev))
        if self.camera is not None:
            self.camera.deliver(self.t_ns, self.frames)

    def _belt_events(self) -> None:
        g = self.geometry
        if self._spawn_enabled:
            while self._pending and self._pending[0].bx + self.travel >= g.belt_start_x:
                obj = self._pending.popleft()
                self.objects.append(obj)
                self.truth.spawn(obj, self.t_ns, self.travel)
            if len(self._pending) < 4:
                self._refill()
        gone = [o for o in self.objects if o.state == "belt" and o.bx + self.travel > g.belt_end_x]
        for o in gone:
            self._remove(o)
            self.truth.fate(o, self.t_ns, "missed")

    # -- feed --------------------------------------------------------------------------------
    def _refill(self) -> None:
        f = self.scenario.feed
        if f.kind == "rounds":
            if self._round >= f.rounds:
                return
            batch = self._make_round()
            self._round += 1
        else:
            if f.duration_s > 0 and (self.geometry.belt_start_x - self._feed_bx) > f.duration_s * self.scenario.belt_speed_mm_s:
                return
            batch = self._make_stream(20)
        # keep the queue in belt order (an object pushed upstream may pass a later batch's)
        self._pending = deque(sorted([*self._pending, *batch], key=lambda o: -o.bx))

    def _labels(self, n: int) -> list[str]:
        mix = self.scenario.mix
        labels = list(mix)
        p = np.array([mix[k] for k in labels], dtype=float)
        idx = self.rng_feed.choice(len(labels), size=n, p=p / p.sum())
        return [labels[i] for i in idx]

    def _new(self, label: str) -> WasteObject:
        obj = sample_object(self.rng_feed, self._next_oid, label)
        self._next_oid += 1
        return obj

    def _place(self, obj: WasteObject, placed: list[WasteObject], x_lo: float, x_hi: float) -> None:
        """Scatter ``obj`` in belt coordinates [x_lo, x_hi] x belt width; touch/overlap sometimes."""
        f = self.scenario.feed
        rng = self.rng_feed
        # the whole footprint lies on the belt (side guides keep objects off its edges)
        c, s = abs(math.cos(math.radians(obj.yaw))), abs(math.sin(math.radians(obj.yaw)))
        across = 0.5 * (obj.length * s + obj.width * c)
        half = max(0.0, self.scenario.belt_width_mm / 2 - f.lane_margin_mm - across)
        r_new = 0.25 * (obj.length + obj.width)
        u = rng.random()
        near = [o for o in placed[-6:] if not o.distractor]
        if near and u < f.overlapping + f.touching:
            other = near[int(rng.integers(len(near)))]
            r_o = 0.25 * (other.length + other.width)
            ang = rng.uniform(0, 2 * math.pi)
            on_top = u < f.overlapping
            d = (0.45 if on_top else 1.0) * (r_new + r_o)
            obj.bx = other.bx + d * math.cos(ang)
            obj.y = float(np.clip(other.y + d * math.sin(ang), -half, half))
            if on_top and other.under < 0:
                obj.base_z = other.height * 0.8
                obj.under = other.oid
            return
        def clear() -> bool:
            return all(math.hypot(o.bx - obj.bx, o.y - obj.y) >= r_new + 0.25 * (o.length + o.width)
                       for o in placed if not o.distractor)

        for _ in range(40):
            obj.bx = float(rng.uniform(x_lo, x_hi))
            obj.y = float(rng.uniform(-half, half))
            if clear():
                return
        for _ in range(100):  # no room across the belt: it arrives a little later (upstream)
            obj.bx -= 20.0
            if clear():
                return

    def _distractors(self, x_lo: float, x_hi: float) -> list[WasteObject]:
        n = self.rng_feed.poisson(self.scenario.distractors_per_m * (x_hi - x_lo) / 1000.0)
        out = []
        half = self.scenario.belt_width_mm / 2 - 10
        for _ in range(int(n)):
            d = self._new("leaf" if self.rng_feed.random() < 0.5 else "scrap")
            d.bx = float(self.rng_feed.uniform(x_lo, x_hi))
            d.y = float(self.rng_feed.uniform(-half, half))
            out.append(d)
        return out

    def _make_round(self) -> list[WasteObject]:
        f = self.scenario.feed
        x_hi = self._feed_bx - (f.round_gap_mm if self._round else 0.0)
        x_lo = x_hi - f.round_length_mm
        placed: list[WasteObject] = []
        for label in self._labels(f.per_round):
            obj = self._new(label)
            self._place(obj, placed, x_lo, x_hi)
            placed.append(obj)
        self._feed_bx = x_lo
        return self._distractors(x_lo, x_hi) + placed

    def _make_stream(self, n: int) -> list[WasteObject]:
        f = self.scenario.feed
        mean_gap = self.scenario.belt_speed_mm_s / f.rate_per_s
        placed: list[WasteObject] = [o for o in list(self._pending)[-6:]]
        out: list[WasteObject] = []
        x_hi = self._feed_bx
        x = x_hi
        for label in self._labels(n):
            x -= float(self.rng_feed.exponential(mean_gap))
            obj = self._new(label)
            self._place(obj, placed, x - 1.0, x + 1.0)
            placed.append(obj)
            out.append(obj)
        self._feed_bx = x
        return self._distractors(x, x_hi) + out

    def add_object(self, obj: WasteObject, x_w: float, y_w: float) -> WasteObject:
        """Put an object on the belt at a world position now (tests, scripted scenes)."""
        obj.bx, obj.y, obj.state = x_w - self.travel, y_w, "belt"
        if obj.oid <= 0:
            obj.oid = self._next_oid
            self._next_oid += 1
        self.objects.append(obj)
        self.truth.spawn(obj, self.t_ns, self.travel)
        return obj

    def place_board(self, x_w: float, y_w: float, yaw_deg: float) -> Board:
        """Lay the calibration board on the belt with its origin at world (x_w, y_w)."""
        self.board = Board(x_w - self.travel, y_w, yaw_deg)
        return self.board

    # -- geometry ----------------------------------------------------------------------------
    def to_world_tool(self, p: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """A robot-0-frame tool point (x, y, z, angle°) in the world frame (z = height above belt)."""
        return self.sites[0].to_world_tool(p)

    def object_xy(self, obj: WasteObject) -> tuple[float, float]:
        """World xy of an object: on the belt, or where the tool holding it carries it."""
        if obj.state == "held":
            for s in self.sites:
                if s.holding is obj and s._tcp is not None:
                    return s.held_world(obj)[:2]
        return obj.bx + self.travel, obj.y

    def object_at(self, x: float, y: float, search: float) -> tuple[WasteObject | None, float, float]:
        """The object a tool at world (x, y) acts on: the highest one whose outline contains the
        point, else the nearest within ``search`` mm of its outline.  Returns it with its centre
        offset (obj - point) in world mm."""
        best, best_key = None, None
        for o in self.objects:
            if o.state != "belt":
                continue
            ox = o.bx + self.travel
            dx, dy = ox - x, o.y - y
            if abs(dx) > o.radius() + search + 5 or abs(dy) > o.radius() + search + 5:
                continue
            c, s = math.cos(math.radians(o.yaw)), math.sin(math.radians(o.yaw))
            lx, ly = -(dx * c + dy * s), -(-dx * s + dy * c)
            out = max(abs(lx) - o.length / 2, abs(ly) - o.width / 2, 0.0)
            if out > search:
                continue
            key = (out > 0, out, -o.top_z)
            if best_key is None or key < best_key:
                best, best_key = o, key
        if best is None:
            return None, 0.0, 0.0
        return best, best.bx + self.travel - x, best.y - y

    def covered(self, obj: WasteObject) -> bool:
        return any(o.under == obj.oid and o.state == "belt" for o in self.objects)

    # -- what the tool does to objects -----------------------------------------------------------
    def log_attempt(self, att: Attempt) -> None:
        self.truth.attempt(att)

    def nudge(self, obj: WasteObject, ux: float, uy: float, sign_ref: float, rng: np.random.Generator) -> None:
        """A finger or pad pushed the object: it slides a few mm and turns a little."""
        d = float(rng.uniform(2.0, 12.0)) * (1.0 if sign_ref >= 0 else -1.0)
        obj.bx += ux * d
        obj.y += uy * d
        obj.yaw += float(rng.normal(0.0, 6.0))

    def attach(self, obj: WasteObject, tool_w: tuple[float, float, float, float], t_ns: int) -> None:
        """``obj`` now moves with robot 0's tool (see :meth:`RobotSite.attach`)."""
        self.sites[0].attach(obj, tool_w, t_ns)

    def land(self, obj: WasteObject, t_ns: int, why: str) -> None:
        """Robot 0's held object leaves the tool (see :meth:`RobotSite.land`)."""
        self.sites[0].land(obj, t_ns, why)

    def destroy(self, obj: WasteObject, t_ns: int, fate: str) -> None:
        self._remove(obj)
        self.truth.fate(obj, t_ns, fate)

    def _remove(self, obj: WasteObject) -> None:
        obj.state = "gone"
        for o in self.objects:
            if o.under == obj.oid:
                o.under, o.base_z = -1, 0.0
        self.objects.remove(obj)

    # -- the controller-visible side (sensor-like) ---------------------------------------------------
    def attach_tool(self, pose: ToolPose, cmd: ToolCommand | None = None, robot: int = 0) -> None:
        """Connect robot ``robot``'s model (true flange pose) and its tool peers' command state."""
        site = self.sites[robot]
        site.tool_pose = pose
        if cmd is not None:
            site.tool_cmd = cmd

    def tool_sensors(self, robot: int = 0) -> ToolSensors:
        return self.sites[robot].tool.sensors()

    def encoder_count(self) -> float:
        """True belt travel in encoder counts (unwrapped; the encoder peer wraps it)."""
        return self.travel * self.geometry.counts_per_mm

    def poll_frames(self) -> list:
        """Frames delivered by now (each with its exposure timestamp), oldest first."""
        out = list(self.frames)
        self.frames.clear()
        return out

    def jog_target(self, marker: int, level: str | tuple[float, float] | None = None,
                   robot: int = 0) -> tuple[float, float, float]:
        """Where a human jogging robot ``robot``'s tool onto board marker 1..4 actually leaves it
        (that robot's frame): the true marker position plus alignment noise (paper Table II).
        Simulator side only."""
        if self.board is None:
            raise RuntimeError("no board on the belt")
        site = self.sites[robot]
        p = self.board.to_world(np.array([Board.MARKERS[marker - 1]]), self.travel)[0]
        pr = site.geometry.to_robot(np.array([p[0], p[1], 0.0]))
        return tuple(pr + touch_noise(site.rng_touch, level or self.scenario.touch_noise))

    def marker_world(self, marker: int) -> tuple[float, float]:
        """True world (belt-plane) position of board marker 1..4 now (simulated operator side)."""
        if self.board is None:
            raise RuntimeError("no board on the belt")
        p = self.board.to_world(np.array([Board.MARKERS[marker - 1]]), self.travel)[0]
        return float(p[0]), float(p[1])

    def travel_to_line(self, marker: int = 1, line: str = "upstream", robot: int = 0) -> float:
        """Belt travel (mm) until board marker ``marker`` reaches the upstream/downstream line
        marked on robot ``robot``'s cell structure (simulated operator side; negative = already
        past it).  Robot k's structure, lines included, stands its offset further along the belt."""
        from cell.sim.scenario import DOWNSTREAM_LINE_X_S, UPSTREAM_LINE_X_S
        L = UPSTREAM_LINE_X_S if line == "upstream" else DOWNSTREAM_LINE_X_S
        x, y = self.marker_world(marker)
        d = math.radians(self.scenario.perturbation.belt_direction_deg)
        return (L + math.sin(d) * y) / math.cos(d) + self.sites[robot].offset_mm - x

    def visible_objects(self) -> list[WasteObject]:
        return [o for o in self.objects if o.state == "belt"]
