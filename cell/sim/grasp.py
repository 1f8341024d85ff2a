"""Grasp physics: what the gripper fingers and the suction cup do to the objects under them.

The tool is simulated by rules a real cell obeys, decided from the *true* tool pose:

Gripper (two fingers closing along the tool's x axis, ``r + rotation_deg`` in the robot frame):

* when a close (push, or a move to a smaller opening) starts with the fingertips below the top of
  an object, the fingers must *straddle* it: half the opening must exceed the object's half extent
  along the closing axis plus the TCP's offset along that axis, else a finger lands on the object,
  nudges it and the grasp fails;
* the fingertips must be at least ``min(grip_depth, 0.4·height)`` below the object's top or they
  close on air / only pinch the rim, and not more than ``belt_press_mm`` into the belt (the true
  belt surface, which calibration must find, is not the robot server's -970 refusal plane);
* at contact (fingers reach the object's extent) the error *across* the closing axis, along the
  object, must be within an object-dependent limit (bottle body 35 % of its length, fruit 30 % of
  its diameter, boxes half their length less a pad) or the object squeezes out;
* the force must be inside the object's window: a fragile object (glass, fruit) pressed above its
  limit breaks, one held below its slip force comes out of the fingers when lifted;
* a wrong tool (gripping a film bag) holds with probability ``wrong_tool_success``.

Suction cup (offset from the flange, paper eq. 28): it seals only on a flat, non-porous region
around the cup (the cup inside the object's flat face), with the cup's bellows between
``-bellows_mm`` and ``+gap_mm`` of the top; vacuum follows a first-order lag (``tau_on_ms``) to a
level set by the seal — supply on a good seal, weak on a porous or curved surface, near zero on
air — and an object comes along when the cup leaves only if the vacuum is at least
``attach_kpa`` and its force holds the weight with margin.

Sensors follow: an empty gripper closes to ~0 mm, a holding gripper reads the object's width less
its squeeze, the vacuum sensor reads the cup's pressure (negative = vacuum) with a little noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from cell.sim.objects import G, LIFT_ACCEL, WasteObject

if TYPE_CHECKING:
    from cell.sim.world import World


@dataclass
class ToolCommand:
    """What the gripper/valve peers were last told (the Modbus peers' state)."""

    gripper_mode: str = "move"  # stop (hold still) | move (to target_mm) | push (close with force_n)
    gripper_target_mm: float = 130.0
    gripper_force_n: float = 10.0
    gripper_push_limit_mm: float = 0.0  # a push closes at most to this opening
    valve_on: bool = False


class ToolPose(Protocol):
    """The true flange pose in the robot frame (x, y, z mm, r degrees) at world time ``t_ns``
    (the robot model, advanced to that time)."""

    def tcp(self, t_ns: int) -> tuple[float, float, float, float]: ...


@dataclass(frozen=True)
class ToolSpec:
    gripper_rotation_deg: float = 30.0  # paper eq. 28: T_E^G = Rot(z, π/6)
    gripper_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    suction_rotation_deg: float = 30.0
    suction_offset: tuple[float, float, float] = (157.0, 0.0, -20.0)
    max_opening_mm: float = 130.0
    closed_mm: float = 0.3  # what an empty gripper reads fully closed
    finger_speed_mm_s: float = 200.0
    pad_mm: float = 20.0
    grip_depth_mm: float = 10.0
    belt_press_mm: float = 1.5  # fingertips may dent the belt this much, no more
    clearance_mm: float = 1.0
    stiffness_n_mm: float = 8.0  # squeeze of a held object per N of force
    cup_radius_mm: float = 15.0
    supply_kpa: float = -78.0  # what a good seal reaches
    free_kpa: float = -2.0  # valve on, cup in air
    porous_kpa: float = -12.0
    curved_kpa: float = -28.0
    edge_kpa: float = -22.0
    tau_on_ms: float = 60.0
    tau_off_ms: float = 25.0
    bellows_mm: float = 12.0
    gap_mm: float = 1.5
    attach_kpa: float = 30.0  # |vacuum| needed for the object to come along
    seal_lost_kpa: float = 8.0  # |vacuum| below which a held object falls off
    lift_off_mm: float = 5.0  # a held-but-slipping object falls after this much lift
    sensor_noise_kpa: float = 0.3
    finger_noise_mm: float = 0.1


@dataclass(frozen=True)
class ToolSensors:
    finger_mm: float
    gripper_moving: bool
    gripper_holding: bool  # the device's own flag: push stopped on something
    vacuum_kpa: float
    valve_on: bool


@dataclass
class Attempt:
    """One grasp attempt, with its true errors (for the truth log)."""

    oid: int
    tool: str
    t_start_ns: int
    err_along_mm: float = math.nan  # along the closing axis (gripper) / cup x in the object
    err_across_mm: float = math.nan  # across it, along the object / cup y in the object
    err_yaw_deg: float = math.nan
    depth_mm: float = math.nan  # how far below the top the fingertips / cup were
    force_n: float = math.nan
    vacuum_kpa: float = math.nan
    result: str = ""  # held | missed_air | collision | squeezed_out | broken | slipped | no_seal ...
    t_contact_ns: int = 0


def _rot2(deg: float) -> tuple[float, float]:
    a = math.radians(deg)
    return math.cos(a), math.sin(a)


class ToolPhysics:
    """The fingers, the cup and what they hold; stepped by the world with the true tool pose."""

    def __init__(self, spec: ToolSpec, rng: np.random.Generator, cup_leak: float = 0.0,
                 wrong_tool_success: float = 0.25):
        self.spec = spec
        self.rng = rng
        self.cup_leak = cup_leak
        self.wrong_tool_success = wrong_tool_success
        self.opening = spec.max_opening_mm
        self.moving = False
        self.push_stopped = False
        self.vacuum = 0.0
        self.valve = False
        self.held: WasteObject | None = None
        self.held_by = ""  # gripper | suction
        self.grip_width = 0.0
        self.slip_at_z: float | None = None  # a weakly held object falls above this tool z
        self._closing_from: float | None = None  # opening when the current close began
        self._close_above = False  # the current close began with the fingertips above everything
        self._last_key: tuple = ()
        self._close_target: WasteObject | None = None
        self._close_ok = False
        self._attempt: Attempt | None = None
        self._cup_obj: WasteObject | None = None
        self._cup_t0 = 0
        self._cup_local = (math.nan, math.nan)
        self._cup_luck: dict[int, bool] = {}
        self._seal = 0.0

    # -- geometry helpers ------------------------------------------------------------------
    def _point(self, tcp: tuple[float, float, float, float], rot: float,
               off: tuple[float, float, float]) -> tuple[float, float, float, float]:
        # paper eq. 28 as a homogeneous matrix [Rot(z, rot) | offset]: the offset is in the
        # flange frame (turned by the flange yaw r only); the tool's axes are turned by r + rot
        x, y, z, r = tcp
        ox, oy, oz = off
        c, s = _rot2(r)
        return x + c * ox - s * oy, y + s * ox + c * oy, z + oz, r + rot

    def gripper_point(self, tcp: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """Fingertip centre and closing-axis angle in the *robot* frame (mm, degrees)."""
        return self._point(tcp, self.spec.gripper_rotation_deg, self.spec.gripper_offset)

    def cup_point(self, tcp: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        return self._point(tcp, self.spec.suction_rotation_deg, self.spec.suction_offset)

    def sensors(self) -> ToolSensors:
        noise = self.rng.normal(0.0, self.spec.sensor_noise_kpa) if self.valve or self.vacuum < -0.5 else 0.0
        fnoise = self.rng.normal(0.0, self.spec.finger_noise_mm)
        return ToolSensors(finger_mm=max(0.0, self.opening + fnoise), gripper_moving=self.moving,
                           gripper_holding=self.push_stopped, vacuum_kpa=min(0.0, self.vacuum + noise),
                           valve_on=self.valve)

    # -- stepping --------------------------------------------------------------------------
    def active(self) -> bool:
        return self.moving or self.valve or self.vacuum < -0.05 or self.held is not None

    def step(self, world: "World", t_ns: int, dt: float, tcp: tuple[float, float, float, float] | None,
             cmd: ToolCommand) -> None:
        """Advance the tool by ``dt`` seconds ending at ``t_ns`` with the true flange pose."""
        sp = self.spec
        if tcp is None:
            return
        g = world.to_world_tool(self.gripper_point(tcp))  # fingertips in the world (belt) frame
        # --- fingers -------------------------------------------------------------------
        push = cmd.gripper_mode == "push"
        if push:
            target = max(sp.closed_mm, cmd.gripper_push_limit_mm)
        elif cmd.gripper_mode == "stop":
            target = self.opening
        else:
            target = min(max(cmd.gripper_target_mm, sp.closed_mm), sp.max_opening_mm)
        closing = push or target < self.opening - 1e-6
        key = (cmd.gripper_mode, cmd.gripper_target_mm, cmd.gripper_push_limit_mm)
        if key != self._last_key:  # a new command: a new close is judged from where it starts
            self._last_key = key
            self._closing_from = None
            self._close_target = None
            self._close_above = False
        if self.held is not None and self.held_by == "gripper":
            if not closing and target > self.grip_width + sp.clearance_mm:
                self._drop(world, t_ns, "released")  # fingers open past the object: it falls
        if self.held is not None and self.held_by == "gripper":
            self.opening = self.grip_width  # the object stops the fingers
            self.moving = False
            self.push_stopped = True
            if self.slip_at_z is not None and g[2] > self.slip_at_z:
                self._drop(world, t_ns, "slipped")  # came out of the fingers on the lift
                self._close_target = None
        else:
            if closing and self.opening > target + 1e-6 and (
                    self._closing_from is None or (self._close_above and self._close_target is None)):
                # a close judged while the fingertips were above everything is judged again
                # until they come down over an object (a narrowing started high up and still
                # running when the fingers reach the object must not pass through it)
                self._begin_close(world, t_ns, g, cmd, rejudge=self._closing_from is not None)
            if not closing:
                self._closing_from = None
                self._close_target = None
                self._close_above = False
                self.push_stopped = False
            step = sp.finger_speed_mm_s * dt
            if abs(target - self.opening) <= step:
                new = target
            else:
                new = self.opening + math.copysign(step, target - self.opening)
            if closing and self._close_target is not None:
                obj = self._close_target
                w = obj.width_at(g[3])
                if obj.state != "belt":
                    self._close_target = None
                elif new <= w <= self.opening + 1e-9:
                    self._contact(world, t_ns, g, cmd, obj, w)
                    if self.held is not None:
                        new = self.grip_width
                    self._close_target = None
            self.moving = abs(new - self.opening) > 1e-9
            self.opening = new
        # --- suction -------------------------------------------------------------------
        self._step_cup(world, t_ns, dt, world.to_world_tool(self.cup_point(tcp)), cmd)

    def _begin_close(self, world: "World", t_ns: int, g, cmd: ToolCommand, rejudge: bool = False) -> None:
        sp = self.spec
        self._closing_from = self.opening
        self._close_target = None
        self._close_above = True
        gx, gy, gz, ga = g
        obj, ex, ey = world.object_at(gx, gy, self.opening / 2 + 40.0)
        if obj is None:
            return
        depth = obj.top_z - gz
        if depth <= 0:
            return  # fingertips above everything: closing on air, no attempt on anything
        ca, sa = _rot2(ga)
        e_a = ex * ca + ey * sa  # object centre from the fingertip centre, along the closing axis
        e_c = -ex * sa + ey * ca  # and across it
        w = obj.width_at(ga)
        straddling = self.opening / 2 - sp.clearance_mm >= abs(e_a) + w / 2
        if rejudge and straddling and depth < min(sp.grip_depth_mm, 0.4 * obj.height):
            return  # the fingertips just passed the top, still straddling: judged further down
        self._close_above = False
        att = Attempt(oid=obj.oid, tool="gripper", t_start_ns=t_ns, err_along_mm=e_a, err_across_mm=e_c,
                      err_yaw_deg=_yaw_err(obj.yaw, ga + 90.0, obj), depth_mm=depth,
                      force_n=cmd.gripper_force_n)
        obj.attempts += 1
        if gz < -sp.belt_press_mm:
            att.result = "hit_belt"  # fingertips driven into the belt: they scrape, nothing is gripped
            world.nudge(obj, ca, sa, e_a, self.rng)
            world.log_attempt(att)
            return
        if abs(e_a) + w / 2 > self.opening / 2 - sp.clearance_mm:
            if abs(e_a) - w / 2 < self.opening / 2 + 8.0:
                att.result = "collision"  # a finger came down on the object and pushed it
                world.nudge(obj, ca, sa, e_a, self.rng)
            else:
                att.result = "missed_air"
            world.log_attempt(att)
            return
        # the fingers come down beside the object: something else there (a touching neighbour,
        # or the object lying on top of this one) stops a finger
        for side in (-1.0, 1.0):
            fx, fy = gx + side * (self.opening / 2 + 4.0) * ca, gy + side * (self.opening / 2 + 4.0) * sa
            other, _, _ = world.object_at(fx, fy, 0.0)
            if other is not None and other is not obj and other.top_z > gz and not other.distractor:
                att.result = "collision_neighbour"
                world.nudge(other, side * ca, side * sa, 1.0, self.rng)
                world.log_attempt(att)
                return
        if world.covered(obj):
            att.result = "covered"  # another object lies on it: the fingers close on both, neither holds
            world.log_attempt(att)
            return
        if depth < min(sp.grip_depth_mm, 0.4 * obj.height):
            att.result = "rim_only"  # fingers close above the body: they slide off the top
            world.log_attempt(att)
            return
        self._close_target = obj
        self._attempt = att

    def _contact(self, world: "World", t_ns: int, g, cmd: ToolCommand, obj: WasteObject, w: float) -> None:
        sp = self.spec
        att = self._attempt or Attempt(oid=obj.oid, tool="gripper", t_start_ns=t_ns)
        self._attempt = None
        gx, gy, gz, ga = g
        ox, oy = world.object_xy(obj)
        ex, ey = ox - gx, oy - gy
        ca, sa = _rot2(ga)
        e_c = -ex * sa + ey * ca
        att.err_across_mm = e_c
        att.err_along_mm = ex * ca + ey * sa
        att.t_contact_ns = t_ns
        force = cmd.gripper_force_n if cmd.gripper_mode == "push" else 20.0
        att.force_n = force
        yaw_err = abs(_yaw_err(obj.yaw, ga + 90.0, obj))
        if abs(e_c) > _across_limit(obj, sp.pad_mm):
            att.result = "squeezed_out"  # pads on the very end: it pops out sideways
            world.nudge(obj, -sa, ca, e_c, self.rng)
            world.log_attempt(att)
            return
        if not obj.gripper_ok and self.rng.random() >= self.wrong_tool_success:
            att.result = "wrong_tool"
            world.log_attempt(att)
            return
        if force > obj.max_force and obj.fragile:
            att.result = "broken"
            world.log_attempt(att)
            world.destroy(obj, t_ns, "broken")
            return
        squeeze = min(force / sp.stiffness_n_mm * (0.3 if obj.shape in ("can", "carton") else 1.0), 0.15 * w)
        if force > obj.max_force:
            squeeze = min(0.2 * w, squeeze + 3.0)  # deformed, but held
        # an off-axis grasp needs more force to hold (the pads bite on an edge)
        need = obj.min_force / max(math.cos(math.radians(min(yaw_err, 60.0))), 0.5)
        self.held = obj
        self.held_by = "gripper"
        self.grip_width = max(sp.closed_mm, w - squeeze)
        self.push_stopped = True
        self.slip_at_z = gz + sp.lift_off_mm if force < need else None
        att.result = "held" if self.slip_at_z is None else "slips"
        world.log_attempt(att)
        world.attach(obj, g, t_ns)

    def _drop(self, world: "World", t_ns: int, why: str) -> None:
        obj = self.held
        if obj is None:
            return
        self.held = None
        self.held_by = ""
        self.slip_at_z = None
        self.push_stopped = False
        world.land(obj, t_ns, why)

    # --- suction ---------------------------------------------------------------------------
    def _step_cup(self, world: "World", t_ns: int, dt: float, cup, cmd: ToolCommand) -> None:
        sp = self.spec
        self.valve = cmd.valve_on
        cx, cy, cz, _ = cup
        holding = self.held is not None and self.held_by == "suction"
        level = 0.0
        contact = None
        if self.valve:
            if holding:
                level = self._seal  # the seal made at pick-up stays while the vacuum holds
            else:
                level = sp.free_kpa
                obj, ex, ey = world.object_at(cx, cy, 0.0)
                if obj is not None and obj.top_z - sp.bellows_mm <= cz <= obj.top_z + sp.gap_mm:
                    contact = obj
                    level = self._seal_level(obj, -ex, -ey)
                    self._seal = level
            level *= (1.0 - self.cup_leak)  # a torn or worn lip leaks
        tau = (sp.tau_on_ms if self.valve else sp.tau_off_ms) / 1000.0
        self.vacuum += (level - self.vacuum) * (1.0 - math.exp(-dt / tau))
        if not holding:
            if contact is not None and self._cup_obj is not contact:
                contact.attempts += 1
                self._cup_obj = contact
                self._cup_t0 = t_ns
            elif self._cup_obj is not None and contact is None:
                obj, self._cup_obj = self._cup_obj, None
                if self.valve:
                    self._suction_lift(world, t_ns, cup, obj)  # the cup left the object
                else:
                    world.log_attempt(Attempt(oid=obj.oid, tool="suction", t_start_ns=self._cup_t0,
                                              vacuum_kpa=self.vacuum, result="valve_off"))
        else:
            force = _cup_force(self.vacuum, sp.cup_radius_mm)
            if abs(self.vacuum) < sp.seal_lost_kpa or force < self.held.mass_kg * (G + LIFT_ACCEL):
                self._drop(world, t_ns, "released" if not self.valve else "vacuum_lost")

    def _seal_level(self, obj: WasteObject, dx: float, dy: float) -> float:
        """Vacuum level of the cup at world offset (dx, dy) from the object's centre."""
        sp = self.spec
        c, s = _rot2(obj.yaw)
        lx, ly = dx * c + dy * s, -dx * s + dy * c
        self._cup_local = (lx, ly)
        m = 0.6 * sp.cup_radius_mm
        if obj.shape == "fruit":
            inside = math.hypot(lx / (obj.length / 2), ly / (obj.width / 2)) < 0.5
        else:
            inside = abs(lx) <= obj.length / 2 - m and abs(ly) <= obj.width / 2 - m
        if not inside:
            on = abs(lx) <= obj.length / 2 and abs(ly) <= obj.width / 2
            return sp.edge_kpa if on else sp.free_kpa
        if obj.porous:
            return sp.porous_kpa
        if not obj.flat:
            luck = self._cup_luck.get(obj.oid)
            if luck is None:  # a curved surface seals now and then (decided once per object)
                luck = bool(self.rng.random() < (self.wrong_tool_success if not obj.suction_ok else 0.6))
                self._cup_luck[obj.oid] = luck
            return sp.supply_kpa * 0.85 if luck else sp.curved_kpa
        return sp.supply_kpa

    def _suction_lift(self, world: "World", t_ns: int, cup, obj: WasteObject) -> None:
        sp = self.spec
        lx, ly = self._cup_local
        att = Attempt(oid=obj.oid, tool="suction", t_start_ns=self._cup_t0, err_along_mm=lx,
                      err_across_mm=ly, vacuum_kpa=self.vacuum, t_contact_ns=t_ns)
        if obj.state != "belt":
            return
        force = _cup_force(self.vacuum, sp.cup_radius_mm)
        if abs(self.vacuum) >= sp.attach_kpa and force >= 2.0 * obj.mass_kg * (G + LIFT_ACCEL):
            att.result = "held"
            self.held = obj
            self.held_by = "suction"
            world.log_attempt(att)
            world.attach(obj, cup, t_ns)
        else:
            att.result = "no_seal" if abs(self.vacuum) < sp.attach_kpa else "too_heavy"
            world.log_attempt(att)


def _cup_force(kpa: float, radius_mm: float) -> float:
    return abs(kpa) * 1000.0 * math.pi * (radius_mm / 1000.0) ** 2


def _across_limit(obj: WasteObject, pad: float) -> float:
    if obj.shape == "bottle":
        return 0.35 * obj.length
    if obj.shape == "fruit":
        return 0.30 * min(obj.length, obj.width)
    return max(3.0, obj.length / 2 - pad / 2)


def _yaw_err(obj_yaw: float, axis_deg: float, obj: WasteObject) -> float:
    """Angle between the object's long axis and the pads' line (perpendicular to closing)."""
    if obj.shape == "fruit":
        return 0.0
    d = (axis_deg - obj_yaw + 90.0) % 180.0 - 90.0
    return d
