"""The driver-backed plant: cell.yaml devices → real drivers → input image, and back.

``DriverPlant`` is the :class:`cell.engine.runtime.PlantIO` of a real cell (or of ``cell run --sim``,
where the same drivers talk to ``cell sim`` on loopback).  Each driver runs its own bus loop;
``read`` only copies their latest snapshots, ``write`` only hands them the latest outputs.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cell.config.devices import CameraSpec, RobotSpec
from cell.config.loader import Config
from cell.core.image import (GripperMode, GripperOut, Health, InputImage, OutputImage, RobotCommand, RobotOp,
                             SafetyIn, StationIn, VisionIn)
from cell.core.log import get_logger
from cell.io.devices import ModbusIO
from cell.io.robot import RobotDriver
from cell.kin.fromconfig import limits_from, workspace_from
from cell.vision.detectors import make_detector


def vision_parts(cfg: Config, calibration: Any) -> tuple[Any, Any]:
    """The target filter's configuration and the pixel → board-plane map of a calibration."""
    import math

    import numpy as np

    from cell.vision.filter import FilterConfig
    from cell.vision.planemap import CameraPlane

    cam = calibration.camera
    R, t = np.asarray(cam.R, float), np.asarray(cam.t, float).ravel()
    centre = -R.T @ t  # camera centre in the board frame
    # the filter's own size gate (against noise and absurd outlines) never drops an object that a
    # recipe would take: a bag 210 mm across, within its recipe's 240, was lost here before
    widest = max((r.width_range_mm[1] for r in cfg.recipes if math.isfinite(r.width_range_mm[1])), default=0.0)
    longest = max((r.length_range_mm[1] for r in cfg.recipes if math.isfinite(r.length_range_mm[1])), default=0.0)
    gate = FilterConfig()
    fcfg = FilterConfig(belt_direction_deg=math.degrees(calibration.result.theta),
                        belt_speed_mm_s=cfg.belt.nominal_speed_mm_s,
                        camera_centre_mm=(float(centre[0]), float(centre[1]), abs(float(centre[2]))),
                        min_confidence=cfg.vision.min_confidence,
                        max_width_mm=max(gate.max_width_mm, widest),
                        max_length_mm=max(gate.max_length_mm, longest))
    return fcfg, CameraPlane.of(cam.K, cam.dist, R, centre)


def build_vision(cfg: Config, calibration: Any, source_spec: str) -> Any:
    """The vision worker (a separate process) and its supervisor, for a calibrated cell."""
    import functools

    from cell.vision.source import open_source
    from cell.vision.worker import SupervisorConfig, VisionSupervisor, WorkerConfig

    cam = cfg.device(CameraSpec)
    fcfg, plane = vision_parts(cfg, calibration)
    wcfg = WorkerConfig(source_factory=functools.partial(open_source, source_spec,
                                                         cam.latency_ms if cam is not None else 0.0),
                        detector_factory=functools.partial(make_detector, cfg.vision.detector,
                                                           cfg.vision.model, cfg.vision.labels,
                                                           cfg.vision.threads, classes=cfg.vision.classes,
                                                           # a model class no recipe claims is an error
                                                           known_labels=cfg.recipe_labels),
                        pixel_to_plane=plane, filter=fcfg, threads=cfg.vision.threads, nice=cfg.vision.nice,
                        # pictures for an open web page (made only while one asks for them)
                        preview_fps=cfg.web.preview_fps if cfg.web.enabled else 0.0)
    return VisionSupervisor(wcfg, SupervisorConfig())


class BeltSpeedMeter:
    """Belt speed from the encoder (calibrated Ke) for the vision filter's motion parallax.

    The data-sheet speed is off by the drive's error, which biases every height estimate;
    returns a new speed about every 100 ms when it has changed, else None.
    """

    def __init__(self, ke_mm_per_count: float, window_ns: int = 500_000_000):
        self.ke = ke_mm_per_count
        self.window_ns = window_ns
        self._samples: list[tuple[int, float]] = []
        self.speed_mm_s = float("nan")

    def update(self, count: float, t_ns: int) -> float | None:
        s = self._samples
        if not t_ns or (s and t_ns - s[-1][0] < 100_000_000):
            return None
        s.append((t_ns, count))
        while len(s) > 2 and t_ns - s[1][0] >= self.window_ns:
            s.pop(0)
        t0, c0 = s[0]
        if t_ns - t0 < self.window_ns // 2:
            return None
        v = (count - c0) * self.ke / ((t_ns - t0) * 1e-9)
        if v > 1.0 and not abs(v - self.speed_mm_s) < 0.05:
            self.speed_mm_s = v
            return v
        return None


@dataclass
class RobotDrivers:
    """One robot's drivers on a line: its robot server's and its tool devices' (a zone's
    safety device may be absent)."""

    robot: RobotDriver
    gripper: Any
    vacuum: Any
    safety: Any

    def snapshot(self, now: int) -> StationIn:
        return StationIn(self.robot.snapshot(), self.gripper.snapshot(now), self.vacuum.snapshot(now),
                         self.safety.snapshot(now) if self.safety is not None else
                         SafetyIn(False, True, now, Health.OK, monitored=False))


def _robot_driver(cfg: Config, place: Any, addr: tuple[str, int] | None) -> RobotDriver:
    rdev = cfg.devices.get(place.devices.get("robot", ""))
    if not isinstance(rdev, RobotSpec):
        raise ValueError(f"{cfg.file}: robot {place.name} has no device of kind robot")  # load_config requires one
    host, port = addr or (rdev.host, rdev.port)
    return RobotDriver(host, port, workspace_from(place.robot), poll_hz=rdev.poll_hz,
                       timeout_s=rdev.timeout_ms / 1e3, stale_s=rdev.stale_ms / 1e3,
                       server_delay_s=rdev.reply_delay_ms / 1e3, limits=limits_from(place.robot))


class DriverPlant:
    def __init__(self, cfg: Config, *, modbus_tcp: tuple[str, int] | None = None,
                 robot_addr: tuple[str, int] | None = None, vision: Any = None, ke_mm_per_count: float = 0.0,
                 more_robot_addrs: tuple[tuple[str, int], ...] = ()):
        """``robot_addr`` (and ``more_robot_addrs``, for a line's second robot on): where the
        robot servers are, in place of the configured ones (``cell run --sim``)."""
        self.cfg = cfg
        self.modbus = ModbusIO.from_config(cfg.devices.values(), cfg.buses, tcp_override=modbus_tcp)
        places = cfg.robots
        first = places[0].devices
        by_name = self.modbus.devices
        # the scan's images have the line's devices and each robot's, whatever cell.yaml calls them
        self.dev = {"encoder": self.modbus.of_kind("encoder"), "conveyor": self.modbus.of_kind("conveyor"),
                    "gripper": by_name[first["gripper"]], "vacuum": by_name[first["vacuum"]]}
        self.safety = by_name.get(first.get("safety", ""))
        if self.safety is None:  # a cell without one runs on its hard-wired safety chain alone
            get_logger().warning("safety.unmonitored", config=str(cfg.file),
                         message="no safety device configured: this controller does not see the e-stop or the "
                                 "guard (add a device of kind safety to cell.yaml)")
        self.robot = _robot_driver(cfg, places[0], robot_addr)
        self.more: list[RobotDrivers] = []
        for k, place in enumerate(places[1:]):
            d = place.devices
            addr = more_robot_addrs[k] if k < len(more_robot_addrs) else None
            self.more.append(RobotDrivers(_robot_driver(cfg, place, addr), by_name[d["gripper"]],
                                          by_name[d["vacuum"]], by_name.get(d.get("safety", ""))))
        self.vision = vision  # a VisionSupervisor (snapshot() / drain()), or None
        self.belt_speed = BeltSpeedMeter(ke_mm_per_count or 1.0 / cfg.belt.counts_per_mm)
        self._halt_seq = 10 ** 9  # HALTs sent from outside the scan use their own sequence numbers
        self.modbus.start()
        self.robot.start()
        for m in self.more:
            m.robot.start()
        if self.vision is not None:
            self.vision.start()

    def read(self) -> InputImage:
        now = time.monotonic_ns()
        d = self.dev
        vis = self.vision.snapshot() if self.vision is not None else VisionIn(True, 0, 0, 0, now, Health.OK)
        dets = self.vision.drain() if self.vision is not None else ()
        enc = d["encoder"].snapshot(now)
        if self.vision is not None and enc.health is Health.OK:
            v = self.belt_speed.update(enc.count, enc.t_ns)
            if v is not None:
                self.vision.set_belt_speed(v)
        return InputImage(encoder=enc, conveyor=d["conveyor"].snapshot(now),
                          gripper=d["gripper"].snapshot(now), vacuum=d["vacuum"].snapshot(now),
                          robot=self.robot.snapshot(),
                          safety=self.safety.snapshot(now) if self.safety is not None else
                          SafetyIn(False, True, now, Health.OK, monitored=False),
                          vision=vis, detections=dets,
                          stations=tuple(m.snapshot(now) for m in self.more) if self.more else ())

    def write(self, out: OutputImage) -> None:
        d = self.dev
        d["conveyor"].apply(out.conveyor)
        d["gripper"].apply(out.gripper)
        d["vacuum"].apply(out.valve_on)
        if out.robot:
            self.robot.submit(out.robot)
        for m, st in zip(self.more, out.stations):
            m.gripper.apply(st.gripper)
            m.vacuum.apply(st.valve_on)
            if st.robot:
                m.robot.submit(st.robot)

    def safe(self) -> None:
        """Robot halt, valve off, gripper open, belt per configuration — directly, from any thread."""
        self._halt_seq += 1
        self.robot.submit((RobotCommand(RobotOp.HALT, self._halt_seq),))
        d = self.dev
        d["vacuum"].apply(False)
        d["gripper"].apply(GripperOut(GripperMode.OPEN, self.cfg.tools.max_opening_mm, 0.0))
        for m, place in zip(self.more, self.cfg.robots[1:]):
            m.robot.submit((RobotCommand(RobotOp.HALT, self._halt_seq),))
            m.vacuum.apply(False)
            m.gripper.apply(GripperOut(GripperMode.OPEN, place.tools.max_opening_mm, 0.0))
        if self.cfg.belt.on_stop == "stop":
            from cell.core.image import ConveyorOut
            d["conveyor"].apply(ConveyorOut())

    def set_quiet(self, quiet: Any) -> None:
        """The scan's window, kept free of bus transactions (``cell.io.bus``)."""
        self.modbus.set_quiet(quiet)

    def io_threads(self) -> tuple[Any, ...]:
        """The bus loops and the robot driver's thread (for their priorities)."""
        return tuple(th for th in (*self.modbus.threads(), self.robot.thread, *(m.robot.thread for m in self.more))
                     if th is not None)

    def worker_pids(self) -> tuple[int, ...]:
        """The vision worker's process (placed with the cell's other work, ``timing.other_cpus``)."""
        pid = self.vision.pid if self.vision is not None else None
        return (pid,) if pid else ()

    def connected(self) -> bool:
        inp = self.read()
        return all(getattr(inp, n).health is Health.OK for n in ("encoder", "conveyor", "gripper", "vacuum", "robot")) \
            and all(st.robot.health is st.gripper.health is st.vacuum.health is Health.OK for st in inp.stations)

    def ready(self) -> bool:
        """Every device connected and the camera delivering: a start before the first frame
        would see the camera as quiet (its ``stale_ms``) and pause the cell again at once."""
        if not self.connected():
            return False
        return self.vision is None or self.vision.snapshot().frames > 0

    def wait_ready(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.ready():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.1)
        return True

    def close(self) -> None:
        deadline = time.monotonic() + 0.3  # let the safe writes reach the devices
        while time.monotonic() < deadline and (self.robot.pending() or self.modbus.busy()
                                                or any(m.robot.pending() for m in self.more)):
            time.sleep(0.01)
        time.sleep(0.05)
        if self.vision is not None:
            self.vision.stop()
        for m in self.more:
            m.robot.stop()
        self.robot.stop()
        self.modbus.stop()


def _runtime(cfg: Config, plant: DriverPlant, record: Path | None, calib: Any):  # noqa: ANN202
    """``calib`` as the caller loaded it (once: an unusable file is logged once)."""
    from cell.engine.runtime import CellRuntime
    from cell.engine.wiring import build_controller

    ctl = build_controller(cfg, calib, synthetic=False)
    return CellRuntime(cfg, plant, ctl, record=record,
                       header={"config": cfg, "calibration": calib, "synthetic": False})


def build_hardware(cfg: Config, args: argparse.Namespace, record: Path | None):  # noqa: ANN201
    from cell.engine.calibration import load_calibration_or_none

    calib = load_calibration_or_none(cfg)
    cam = cfg.device(CameraSpec)
    vision = build_vision(cfg, calib, cam.source) if calib is not None and cam is not None else None
    ke = calib.result.Ke if calib is not None else 0.0
    return _runtime(cfg, DriverPlant(cfg, vision=vision, ke_mm_per_count=ke), record, calib)


def build_live(cfg: Config, args: argparse.Namespace, record: Path | None):  # noqa: ANN201
    """`cell run --sim`: the real drivers and vision worker against `cell sim` on loopback."""
    from cell.engine.calibration import load_calibration_or_none

    s = cfg.sim
    calib = load_calibration_or_none(cfg)
    vision = build_vision(cfg, calib, f"net:{s.host}:{s.frame_port}") if calib is not None else None
    # a line's next robots: the addresses the simulator reported (cell demo), else the next ports
    more = tuple(getattr(args, "more_robots", None) or
                 ((s.host, s.robot_port + k) for k in range(1, len(cfg.robots))))
    plant = DriverPlant(cfg, modbus_tcp=(s.host, s.modbus_port), robot_addr=(s.host, s.robot_port),
                        vision=vision, ke_mm_per_count=calib.result.Ke if calib is not None else 0.0,
                        more_robot_addrs=more)
    return _runtime(cfg, plant, record, calib)
