"""Small frozen parameter types the tracker and scheduler need from configuration.

``cell.track.planner`` fills these from the configuration (cell.yaml + recipes); nothing here reads files.
Lengths in mm, times in seconds unless the name says ``_ns``/``_ms``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np


@dataclass(frozen=True, slots=True)
class TrackParams:
    """Belt tracking, target table and scheduling limits."""

    # Pick window as positions along the belt x axis of F_B (mm).  F_B's origin is the board
    # origin at the camera position (E0), so the paper's upstream line is at about L1 and the
    # downstream line at about L1 + L2 (see :func:`window_from_frame`).
    upstream_mm: float = 790.0
    downstream_mm: float = 1540.0
    duplicate_radius_mm: float = 55.0
    max_targets: int = 64
    min_hits: int = 1  # detections before a target is queued (pickable)
    min_confidence: float = 0.25  # below: the target is not picked (skip or reject bin)
    unknown_action: str = "skip"  # "skip" | "reject": unknown / low-confidence objects
    reject_bin: str = "reject"
    # margins inside the window: do not start a grasp closer than this to the downstream line
    downstream_margin_mm: float = 20.0
    upstream_margin_mm: float = 0.0
    # assigned targets are kept this far past the downstream line (the pick machine owns them)
    assigned_grace_mm: float = 300.0
    # belt tracker
    belt_history: int = 2048  # encoder samples kept
    velocity_window_ns: int = 100_000_000  # least-squares window for the velocity estimate
    stale_ns: int = 500_000_000  # no encoder sample for this long: belt position is stale
    # heights (robot frame z is derived from the belt plane, these are offsets above it)
    approach_height_mm: float = 60.0  # above the pick point for the approach move
    lift_height_mm: float = 80.0
    # robot timing the scheduler assumes
    # streamed targets lead the object by this plus v/2a (the trailing of a robot that plans
    # to rest at each new target): the command latency of the robot link
    command_lead_s: float = 0.002
    settle_s: float = 0.020  # allowance after the approach move before descent
    # a move written in a scan starts on the robot this much later (its server's reply delay
    # and the poll that may hold the one connection: ``RobotSpec.command_latency_ms``)
    command_latency_s: float = 0.0125
    travel_speed_pct: float = 100.0
    approach_speed_pct: float = 60.0
    # baseline (reference) policy
    baseline_prepare_latency_s: float = 0.4
    # the reference descends "at approach speed"; its fixed 400 ms prepare latency is the time
    # from that command to the trace start, i.e. it was tuned to its robot's descent time.
    # None: choose the descent speed so the descent takes that long on this robot (the
    # reference's operating point); a number: that speed in percent, as is.
    baseline_approach_speed_pct: float | None = None
    baseline_trace_extra_s: float = 0.5
    baseline_tick_ns: int = 30_000_000
    baseline_queue: int = 20


@dataclass(frozen=True, slots=True)
class RecipeView:
    """What the tracker/scheduler needs of one recipe (waste category)."""

    name: str
    labels: frozenset[str]
    tool: str = "gripper"  # "gripper" | "suction"
    bin: str = ""
    priority: int = 0  # higher first
    speed_scale: float = 1.0  # fragile categories < 1
    enabled: bool = True
    force_n: float = 13.0
    opening_margin: float = 0.10  # fraction of the object width, clamped to <= 0.10
    suction_target_kpa: float = -70.0
    suction_weakest_kpa: float = -60.0  # vacuum weaker than this (closer to 0) = not held
    suction_strongest_kpa: float = -80.0  # never pull harder than this
    suction_timeout_s: float = 0.5
    close_dwell_s: float = 0.30  # gripper close dwell
    suction_dwell_s: float = 0.20
    release_dwell_s: float = 0.15
    pick_height_mm: float = 15.0  # tool point above the belt plane
    width_range_mm: tuple[float, float] = (0.0, math.inf)  # plausible detected short edge
    length_range_mm: tuple[float, float] = (0.0, math.inf)  # and long edge

    @property
    def dwell_s(self) -> float:
        """Time the tool spends on the object (tracking the belt) before the lift."""
        return self.suction_dwell_s if self.tool == "suction" else self.close_dwell_s

    @classmethod
    def from_config(cls, r: Any, pick_height_mm: float | None = None,
                    gripper_height_mm: float = 10.0,
                    suction_height_mm: float = 3.0) -> "RecipeView":
        """From a ``cell.config.loader.Recipe`` (duck-typed: category, labels, tool, ... *_ms).

        The tool point's height above the belt is not in the recipe (no depth sensing): the
        fingertips must go well below an object's top, the cup must meet the top of a flat
        object within its bellows travel, hence different defaults per tool.  For suction the
        height is the bottom of the cup's vacuum-sensing search (the pick machine stops on the
        first surface), just above the belt so the flattest bag is found too."""
        if pick_height_mm is None:
            pick_height_mm = suction_height_mm if r.tool == "suction" else gripper_height_mm
        return cls(
            name=r.category, labels=frozenset(r.labels), tool=r.tool, bin=r.bin,
            priority=int(r.priority), speed_scale=float(r.speed_scale), enabled=bool(r.enabled),
            force_n=float(r.force_n), opening_margin=float(r.opening_margin),
            suction_target_kpa=float(r.target_kpa), suction_weakest_kpa=float(r.weakest_kpa),
            suction_strongest_kpa=float(r.strongest_kpa),
            suction_timeout_s=float(r.suction_timeout_ms) / 1e3,
            close_dwell_s=float(r.close_ms) / 1e3, suction_dwell_s=float(r.suction_dwell_ms) / 1e3,
            release_dwell_s=float(r.release_ms) / 1e3, pick_height_mm=pick_height_mm,
            width_range_mm=tuple(getattr(r, "width_range_mm", (0.0, math.inf))),
            length_range_mm=tuple(getattr(r, "length_range_mm", (0.0, math.inf))),
        )


def recipe_book(recipes: Iterable[RecipeView]) -> dict[str, RecipeView]:
    """label → recipe (the first recipe claiming a label wins; config rejects duplicates)."""
    book: dict[str, RecipeView] = {}
    for r in recipes:
        for lab in r.labels:
            book.setdefault(lab, r)
    return book


@dataclass(frozen=True, slots=True)
class BeltFrame:
    """Calibration result as the tracker uses it (paper eq. 3 and 22).

    ``T_BR`` maps belt-frame points to the robot frame; ``theta`` rotates the camera board frame
    F_C onto the belt frame F_B; ``Ke`` is mm per encoder count.
    """

    T_BR: np.ndarray = field(default_factory=lambda: np.eye(4))
    theta: float = 0.0
    Ke: float = 200.0 / 1024.0
    L1: float = 790.0
    L2: float = 750.0

    @classmethod
    def from_calib(cls, result: Any) -> "BeltFrame":
        """From a ``cell.calib.solve.CalibResult`` (duck-typed: T_BR, theta, Ke, L1, L2)."""
        return cls(T_BR=np.array(result.T_BR, dtype=float), theta=float(result.theta),
                   Ke=float(result.Ke), L1=float(result.L1), L2=float(result.L2))

    def T_CB(self, delta_e_mm: float) -> np.ndarray:
        """Paper eq. 22: camera board frame → belt frame after the belt moved ``delta_e_mm``."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        return np.array(
            [[c, s, 0.0, delta_e_mm], [-s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
        )


def on_the_line(own: BeltFrame, line: BeltFrame) -> BeltFrame:
    """A robot's frame that takes the line's belt coordinates (the first robot's θ and Ke).

    Each robot's touch solve has its own estimate of the belt direction θ and of Ke; the
    target table holds one set of belt coordinates, the first robot's.  A point at line
    coordinates (bx, by) — seen at the camera (bx ≈ 0 then) and carried u ≈ bx since — is at
    bx' = a·(bx − u) + b·by + ρ·u ≈ ρ·bx + b·by, by' ≈ a·by in the robot's own coordinates
    (δ = θ' − θ, a = cos δ, b = sin δ, ρ = Ke'/Ke); the robot's T_B^R takes those.  Left out:
    the object's place in the camera's view (±250 mm) times b and ρ − a, a few tenths of a mm."""
    if own is line:
        return own
    d = own.theta - line.theta
    rho = own.Ke / line.Ke
    A = np.eye(4)
    A[0, 0], A[0, 1], A[1, 1] = rho, math.sin(d), math.cos(d)
    return BeltFrame(T_BR=np.asarray(own.T_BR, dtype=float) @ A, theta=line.theta, Ke=line.Ke, L1=own.L1, L2=own.L2)


MARKER1_BOARD = (-10.0, -10.0)  # marker 1 centre in the board frame (hardware.md)


def window_from_frame(
    frame: BeltFrame, marker1: tuple[float, float] = MARKER1_BOARD
) -> tuple[float, float]:
    """Upstream/downstream line positions along F_B x.

    Marker 1 was aligned with the upstream line after the belt moved L1 and with the downstream
    line after L1 + L2, so the lines are at marker 1's belt x at E0 plus L1 (and plus L2).
    """
    c, s = math.cos(frame.theta), math.sin(frame.theta)
    x0 = c * marker1[0] + s * marker1[1]
    return x0 + frame.L1, x0 + frame.L1 + frame.L2


@dataclass(frozen=True, slots=True)
class ToolGeometry:
    """Tool transforms from the flange (paper eq. 28) and gripper limits."""

    gripper_rotation_deg: float = 30.0
    gripper_offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    suction_rotation_deg: float = 30.0
    suction_offset_mm: tuple[float, float, float] = (157.0, 0.0, -20.0)
    max_opening_mm: float = 130.0
    max_margin: float = 0.10  # opening at most width × (1 + 10 %)
    min_clearance_mm: float = 0.0  # opening at least width + this (0: the paper's 10 % rule only)
    close_axis_deg: float = 0.0  # finger closing direction in the gripper tool frame
    # Eq. 28 read as a homogeneous matrix puts the offset in the *flange* frame:
    # tool = flange + R(r)·offset.  True: the offset is in the rotated tool frame,
    # tool = flange + R(r + rotation)·offset (how cell/sim/grasp.py applies it today).
    offset_in_tool_frame: bool = False
    r_limit_deg: float = 180.0  # flange yaw range the scheduler may command
    # Fingertips over an object that lies on another stay this far above the one under it
    # (the vision's height for it is good to about ±8 mm).
    support_clearance_mm: float = 10.0
    # length / width at most this: round (fruit). Its width is its diameter, the larger
    # measured axis: a split between two touching fruits shaves the other one
    round_ratio: float = 1.15

    @classmethod
    def from_config(cls, tools: Any, r_limit_deg: float = 180.0) -> "ToolGeometry":
        """From a ``cell.config.loader.Tools`` (gripper/suction: rotation_deg, offset_mm)."""
        return cls(
            gripper_rotation_deg=float(tools.gripper.rotation_deg),
            gripper_offset_mm=tuple(float(v) for v in tools.gripper.offset_mm),
            suction_rotation_deg=float(tools.suction.rotation_deg),
            suction_offset_mm=tuple(float(v) for v in tools.suction.offset_mm),
            max_opening_mm=float(tools.max_opening_mm), r_limit_deg=r_limit_deg,
        )
