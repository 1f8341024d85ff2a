"""Lockstep mode: the simulated plant and the real controller in one process, on a virtual clock.

The world, robot model and Modbus plant of :mod:`cell.sim.lockstep_world` advance to each
scan's ``now``; the controller sees them only as a driver would: the plant's sensor values
(:meth:`Plant.sense`), the robot position sampled at the driver's poll rate with repeatability
noise, frames rendered through the *true* camera and run through the real detector and target
filter (with the *calibrated* camera model).  Robot moves pass the driver's workspace check
(refusals counted) and then the robot server's own rules.  Fixed seed, deterministic.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

from cell.config.loader import Config
from cell.control.controller import Controller
from cell.core.image import Command, CommandKind, Detection, Health, InputImage, OutputImage, PlanOffer, VisionIn
from cell.engine.live import BeltSpeedMeter, vision_parts
from cell.sim.lockstep_world import LockstepPlant
from cell.sim.plant_io import PlantImages
from cell.sim.scenario import Scenario
from cell.track.planner import TrackingPlanner
from cell.vision.detectors import make_detector

MS = 1_000_000


class InlineVision:
    """The vision worker's pipeline, run inline on the frames the world delivers."""

    def __init__(self, cfg: Config, calibration: Any, detector: str, processing_ms: float):
        from cell.vision.filter import TargetFilter

        self.detector = make_detector(detector, cfg.vision.model, cfg.vision.labels, cfg.vision.threads,
                                      classes=cfg.vision.classes, known_labels=cfg.recipe_labels)
        fcfg, plane = vision_parts(cfg, calibration)
        self.filter = TargetFilter(fcfg, plane)
        self.delay_ns = int(processing_ms * MS)
        self.pending: list[tuple[int, tuple[Detection, ...]]] = []
        self.frames = 0
        self.infer_s = 0.0
        # the belt speed the filter's motion parallax divides by: measured from the encoder
        # (calibrated Ke), as the cell does live through VisionSupervisor.set_belt_speed — the
        # data-sheet speed is off by the drive's error, which biases every height estimate
        self.belt_speed = BeltSpeedMeter(float(calibration.result.Ke))

    def note_encoder(self, count: float, t_ns: int) -> None:
        """Feed an encoder sample; the filter gets the measured belt speed when it changes."""
        v = self.belt_speed.update(count, t_ns)
        if v is not None:
            self.filter.set_speed(v)

    def feed(self, frames: list, now: int) -> None:
        for fr in frames:
            t0 = time.perf_counter()
            raws = self.detector.detect(fr.image)
            dets = self.filter.update(raws, fr.t_exposure_ns, fr.image.shape)
            self.infer_s += time.perf_counter() - t0
            self.frames += 1
            if dets:
                self.pending.append((now + self.delay_ns, tuple(dets)))

    def ready(self, now: int) -> tuple[Detection, ...]:
        out: list[Detection] = []
        while self.pending and self.pending[0][0] <= now:
            out.extend(self.pending.pop(0)[1])
        return tuple(out)


@dataclass(frozen=True)
class RobotFault:
    """Something that happens to one robot of the line during a run: ``estop`` (its zone's
    e-stop pressed) or ``cut`` (its robot's connection lost), at ``at_s`` simulated seconds."""

    robot: int
    at_s: float
    kind: str = "estop"

    @classmethod
    def parse(cls, text: str, names: tuple[str, ...]) -> "RobotFault":
        """``r2@120:estop`` (robot name or number, seconds, estop | cut)."""
        try:
            who, rest = text.split("@", 1)
            at, _, kind = rest.partition(":")
            k = names.index(who) if who in names else int(who) - 1
            f = cls(k, float(at), kind or "estop")
        except ValueError:
            raise ValueError(f"--fault {text!r}: write ROBOT@SECONDS[:estop|cut], e.g. r2@120:estop "
                             f"(robots: {', '.join(names)})") from None
        if not 0 <= f.robot < len(names) or f.kind not in ("estop", "cut") or f.at_s < 0:
            raise ValueError(f"--fault {text!r}: robot must be one of {', '.join(names)}, the kind estop or cut, "
                             "the time >= 0")
        return f

    def apply(self, images: PlantImages) -> None:
        if self.kind == "estop":
            images.press_estop(self.robot)
        else:
            images.cut_robot(self.robot)


def sim_config(cfg: Config, scenario: Scenario, policy: str | None) -> Config:
    """The controller's configuration for a scenario: belt setpoint for its speed, the policy."""
    max_speed = 500.0  # the reference drive: 30 m/min at 100 %
    belt = replace(cfg.belt, nominal_speed_mm_s=scenario.belt_speed_mm_s,
                   speed_pct=100.0 * scenario.belt_speed_mm_s / max_speed)
    out = replace(cfg, belt=belt)
    if policy:
        out = replace(out, policy=replace(cfg.policy, name=policy))
    return out


@dataclass
class LockstepRun:
    scans: int
    sim_s: float
    wall_s: float
    refused: int
    robot_errors: int
    frames: int
    vision_s: float
    controller: Controller
    plant: LockstepPlant
    events: list = field(default_factory=list)


class LockstepCell:
    def __init__(self, cfg: Config, scenario: Scenario, calibration: Any, *, seed: int | None = None,
                 policy: str | None = None, detector: str = "classical", processing_ms: float = 20.0,
                 keep_events: bool = False):
        self.cfg = sim_config(cfg, scenario, policy)
        self.scenario = scenario
        offsets = tuple(p.offset_mm for p in self.cfg.robots)
        self.sim = LockstepPlant.build(scenario, seed=seed, render=True, start_belt=False, robot_offsets=offsets)
        # planning as the live cell does it: the search after each scan, its offer the next input
        self.ctl = Controller(self.cfg, TrackingPlanner(self.cfg, calibration if len(offsets) > 1 else calibration.result,
                                                        deferred=True), calibrated=True)
        self.images = PlantImages(self.sim, self.cfg)
        self.link = self.images.link
        self.vision = InlineVision(self.cfg, calibration, detector, processing_ms)
        self.period = self.cfg.period_ns
        self.now = 0
        self.scans = 0
        self.keep_events = keep_events
        self.events: list = []
        self._offer: PlanOffer | None = None

    def read(self, now: int) -> InputImage:
        inp = self.images.read(now)
        self.vision.note_encoder(inp.encoder.count, inp.encoder.t_ns)
        self.vision.feed(self.sim.world.poll_frames(), now)
        return replace(inp, vision=VisionIn(True, self.vision.frames, 0, 0, now, Health.OK),
                       detections=self.vision.ready(now))

    def write(self, out: OutputImage, now: int) -> None:
        self.images.write(out, now)
        if self.keep_events and out.events:
            self.events.extend(out.events)

    def run(self, seconds: float, on_events: Any = None, faults: tuple["RobotFault", ...] = ()) -> LockstepRun:
        wall0 = time.perf_counter()
        end = self.now + int(seconds * 1e9)
        first = self.scans == 0
        due = sorted(faults, key=lambda f: f.at_s)
        while self.now < end:
            self.now += self.period
            while due and due[0].at_s * 1e9 <= self.now:
                due.pop(0).apply(self.images)
            self.sim.advance(self.now)
            inp = self.read(self.now)
            if first:
                inp = replace(inp, commands=(Command(CommandKind.START),))
                first = False
            if self._offer is not None:
                inp = replace(inp, plan=self._offer)
            out = self.ctl.step(inp, self.now)
            self.write(out, self.now)
            self._offer = self.ctl.propose(inp, self.now + self.period)
            if on_events is not None and out.events:
                on_events(out.events)
            self.scans += 1
        return LockstepRun(self.scans, self.now / 1e9, time.perf_counter() - wall0, self.images.refused,
                           self.images.errors, self.vision.frames, self.vision.infer_s, self.ctl, self.sim,
                           self.events)
