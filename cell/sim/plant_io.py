"""The lockstep plant seen through the controller's images, as its drivers would show it.

:class:`PlantImages` reads a :class:`~cell.sim.lockstep_world.LockstepPlant` into an
:class:`~cell.core.image.InputImage` and applies an :class:`~cell.core.image.OutputImage` to it
at a given time: the device peers' sensor values (:meth:`Plant.sense`), the robot through
:class:`RobotLink` (the driver's queue rules and workspace guard, one connection answering each
request after the server's reply delay, positions at its poll rate).  The lockstep
benchmark drives it on a virtual clock; :class:`RealTimePlant` drives it on the monotonic
clock as the runtime's plant (``cell run --simio``, ``cell bench scan``): the simulated
plant in process, no sockets, no vision.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from cell.config.devices import RobotSpec
from cell.config.loader import Config
from cell.core.image import (Detection, Health, InputImage, OutputImage, RobotCommand, RobotIn, RobotOp, SafetyIn,
                             StationIn, VisionIn, add_refusal)
from cell.core.robot_queue import CommandQueue
from cell.kin.fromconfig import workspace_from
from cell.kin.workspace import Workspace
from cell.sim.lockstep_world import LockstepPlant
from cell.sim.robot_model import RobotModel, RobotModelParams
from cell.sim.scenario import Scenario, load_scenario

MS = 1_000_000


@dataclass
class RobotLink:
    """The robot driver's behaviour on a virtual clock.

    As :class:`~cell.io.robot.RobotDriver` does: its queue rules (moves in order, none merged,
    HALT first and dropping the waiting moves, a full queue refusing the newest), the workspace
    guard, and one connection shared by polls and commands where every request holds the
    connection for the server's reply delay (polls and commands alternate when both are due).
    The server acts when its reply is due: a move is queued on the robot, a poll samples the
    pose (``t_ns`` = then).  Replies are handled at the first scan at or after they are due
    (a 10 ms delay is five 2 ms scans).  ``w1`` moves hold the connection until the robot is
    idle, as the server's wait does.
    """

    robot: RobotModel
    workspace: Workspace
    poll_ns: int
    reply_ns: int = 10 * MS
    max_queue: int = 64
    refused: int = 0
    errors: int = 0
    last_error: str = ""
    acked: int = 0
    refusals: tuple[tuple[int, str], ...] = ()  # RobotIn.refusals
    _sample: RobotIn = field(default_factory=RobotIn)
    _next_poll: int = 0
    _free_at: int = 0  # the connection is free from then on
    _inflight: tuple[int, str, RobotCommand | None] | None = None  # (reply due, "poll" | "cmd" | "w1", command)
    _read_last: bool = False
    _cq: CommandQueue = field(init=False)

    def __post_init__(self) -> None:
        self._cq = CommandQueue(self.max_queue)

    def apply(self, cmds: tuple, now: int) -> None:
        for c in self._cq.submit(cmds):
            self.refused += 1
            self.last_error = f"refused: seq {c.seq} {c.op.value}: queue full ({self.max_queue} moves waiting)"
            self.refusals = add_refusal(self.refusals, c.seq, self.last_error)
        self._pump(now)

    def _pump(self, now: int) -> None:
        while True:
            if self._inflight is not None:
                due, kind, cmd = self._inflight
                if kind == "w1" and self.robot.moving:
                    return
                if due > now:
                    return
                self._inflight = None
                self._free_at = max(due, self._free_at)
                if kind == "poll":
                    x, y, z, r = self.robot.reported_pose()
                    self._sample = RobotIn(x, y, z, r, now, self.robot.moving, True, self.acked, self.refused,
                                           self.errors, self.last_error, Health.OK, 0, self.refusals)
                elif kind == "cmd" and self._execute(cmd):
                    self._inflight = (now, "w1", cmd)  # the server answers once the robot is idle
                    continue
                elif kind in ("cmd", "w1"):
                    self.acked = cmd.seq
            start = max(now, self._free_at)
            q = self._cq.q
            head = q[0] if q else None
            may_read = head is None or (head.op is not RobotOp.HALT and not self._read_last)
            if may_read and start >= self._next_poll:
                self._next_poll = max(self._next_poll + self.poll_ns, start)
                self._inflight, self._read_last = (start + self.reply_ns, "poll", None), True
            elif head is not None:
                self._inflight, self._read_last = (start + self.reply_ns, "cmd", q.popleft()), False
            else:
                return

    def _execute(self, c: RobotCommand) -> bool:
        """The server handles command c; True if it is a w1 move still to wait for."""
        if c.op is RobotOp.HALT:
            self.robot.halt()
        elif c.op is RobotOp.MOVE:
            why = self.workspace.check(c.x, c.y, c.z, c.r)
            if why is not None:
                self.refused += 1
                self.last_error = f"refused: seq {c.seq} {c.op.value}: {why}"
                self.refusals = add_refusal(self.refusals, c.seq, self.last_error)
                return False
            self.robot.configure(speed=max(1, round(c.speed_pct)), accel=round(c.accel_pct),
                                 decel=round(c.decel_pct), scurve=c.scurve, straight=c.straight)
            res = self.robot.move(c.x, c.y, c.z, c.r)
            if not res.ok:
                self.errors += 1
                self.last_error = f"error_reply: seq {c.seq} {c.op.value}: {res.reason}"
                self.refusals = add_refusal(self.refusals, c.seq, self.last_error)
                return False
            return bool(c.wait)
        return False

    def read(self, now: int) -> RobotIn:
        if self._sample.health is Health.OFFLINE:  # the driver was connected before the run began
            x, y, z, r = self.robot.reported_pose()
            self._sample = RobotIn(x, y, z, r, now, self.robot.moving, True, health=Health.OK, age_ns=0)
            self._next_poll = now + self.poll_ns
        self._pump(now)
        s = self._sample
        if (s.acked_seq, s.refused, s.errors) != (self.acked, self.refused, self.errors) or s.age_ns != now - s.t_ns \
                or s.refusals is not self.refusals:
            self._sample = replace(s, acked_seq=self.acked, refused=self.refused, errors=self.errors,
                                   last_error=self.last_error, age_ns=now - s.t_ns, refusals=self.refusals)
        return self._sample


def _robot_spec(cfg: Config, device: str | None = None) -> RobotSpec:
    rdev = cfg.devices.get(device) if device else next((d for d in cfg.devices.values() if isinstance(d, RobotSpec)),
                                                       None)
    if not isinstance(rdev, RobotSpec):
        raise ValueError(f"{cfg.file}: no device of kind robot: the simulated plant needs one")
    return rdev


def robot_poll_ns(cfg: Config, device: str | None = None) -> int:
    """The configured robot driver's poll period (the first robot's, or ``device``'s)."""
    return int(1e9 / _robot_spec(cfg, device).poll_hz)


def robot_reply_ns(cfg: Config, device: str | None = None) -> int:
    """The robot server's reply delay the configured driver expects."""
    return int(_robot_spec(cfg, device).reply_delay_ms * MS)


class PlantImages:
    """Images in and out of a lockstep plant at a given time (the plant is advanced by its owner).

    A plant with several robots along the belt gives each its own link, tool devices and
    zone safety (``InputImage.stations``, ``OutputImage.stations``).  :meth:`press_estop`
    and :meth:`cut_robot` stand for what happens to one robot on a real line: its zone's
    e-stop pressed, its robot's cable pulled (the driver's position goes stale)."""

    def __init__(self, sim: LockstepPlant, cfg: Config):
        self.sim = sim
        robots = list(getattr(sim, "robots", None) or [sim.robot])
        places = cfg.robots
        if len(places) != len(robots):
            raise ValueError(f"{cfg.file}: {len(places)} robots along the line, the simulated plant has {len(robots)}")
        self.links = [RobotLink(model, workspace_from(place.robot), robot_poll_ns(cfg, place.devices.get("robot")),
                                robot_reply_ns(cfg, place.devices.get("robot"))) for model, place in zip(robots, places)]
        self.link = self.links[0]
        self.plants = list(getattr(sim, "plants", None) or [sim.plant])
        self.estop = [False] * len(robots)
        self.cut = [False] * len(robots)
        self._lost: list[RobotIn | None] = [None] * len(robots)

    def press_estop(self, k: int, pressed: bool = True) -> None:
        """Robot ``k``'s zone e-stop (the hard-wired chain stops that robot at once)."""
        self.estop[k] = pressed
        if pressed:
            self.links[k].robot.halt()

    def cut_robot(self, k: int, cut: bool = True) -> None:
        """Robot ``k``'s connection lost: its driver's position stops updating."""
        self.cut[k] = cut
        if not cut:
            self._lost[k] = None

    def _robot(self, k: int, now: int) -> RobotIn:
        if not self.cut[k]:
            return self.links[k].read(now)
        last = self._lost[k] or self.links[k].read(now)
        self._lost[k] = last
        return replace(last, age_ns=now - last.t_ns, health=Health.STALE, last_error="no reply from the robot server")

    def read(self, now: int, vision: VisionIn = VisionIn(), detections: tuple[Detection, ...] = ()) -> InputImage:
        enc, conv, grip, vac = self.plants[0].sense(now)
        more = []
        for k in range(1, len(self.links)):
            _, _, g, v = self.plants[k].sense(now)
            more.append(StationIn(self._robot(k, now), g, v, SafetyIn(self.estop[k], True, now, Health.OK)))
        return InputImage(encoder=enc, conveyor=conv, gripper=grip, vacuum=vac, robot=self._robot(0, now),
                          safety=SafetyIn(self.estop[0], True, now, Health.OK), vision=vision, detections=detections,
                          stations=tuple(more))

    def write(self, out: OutputImage, now: int) -> None:
        self.plants[0].actuate(out.conveyor, out.gripper, out.valve_on)
        if out.robot and not self.cut[0]:
            self.link.apply(out.robot, now)
        for k, st in enumerate(out.stations, start=1):
            self.plants[k].actuate(None, st.gripper, st.valve_on)
            if st.robot and not self.cut[k]:
                self.links[k].apply(st.robot, now)

    @property
    def refused(self) -> int:
        return sum(link.refused for link in self.links)

    @property
    def errors(self) -> int:
        return sum(link.errors for link in self.links)


class RealTimePlant:
    """:class:`cell.engine.runtime.PlantIO` over the lockstep plant advanced to the monotonic clock.

    :meth:`service` advances the plant to now, applies the last outputs written and senses
    what the next :meth:`read` returns.  The owner calls it in the scan's slack, so the
    simulator's work (physics, the robot's trajectory planning) stays out of the scan as a
    driver thread's bus work does, and the image is as old as a driver's snapshot; a read that
    finds no fresh image services the plant itself (then the work is in the scan).

    An empty belt by default (``spawn=False``): nothing in process looks at the camera, so the
    world's objects would only cost time.  ``robot_noise=False`` reports exact robot positions
    (the real robot's repeatability noise off)."""

    def __init__(self, cfg: Config, scenario: Scenario | str = "paper-clean", *, seed: int | None = None,
                 spawn: bool = False, robot_noise: bool = True, clock: Callable[[], int] = time.monotonic_ns):
        sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
        self.cfg = cfg
        self.clock = clock
        seed = sc.seed if seed is None else seed
        params = RobotModelParams(seed=seed) if robot_noise else RobotModelParams(seed=seed, noise_mm=0.0,
                                                                                  noise_deg=0.0)
        self.sim = LockstepPlant.build(sc, seed=seed, start_belt=False, spawn=spawn, t0_ns=clock(), robot=params,
                                       robot_offsets=tuple(p.offset_mm for p in cfg.robots))
        self.images = PlantImages(self.sim, cfg)
        self._out: OutputImage | None = None  # written, not applied yet
        self._image: InputImage | None = None  # sensed, not read yet

    def service(self) -> None:
        now = self.clock()
        self.sim.advance(now)
        out, self._out = self._out, None
        if out is not None:
            self.images.write(out, now)
        # no camera in process: the planner stands for the vision worker (synthetic targets)
        self._image = self.images.read(now, VisionIn(True, 0, 0, 0, now, Health.OK))

    def read(self) -> InputImage:
        if self._image is None:
            self.service()
        inp, self._image = self._image, None
        assert inp is not None
        return inp

    def write(self, out: OutputImage) -> None:
        prev = self._out
        if prev is not None:  # not serviced since: keep its robot requests (every robot's)
            if prev.robot:
                out = replace(out, robot=prev.robot + out.robot)
            if any(st.robot for st in prev.stations):
                out = replace(out, stations=tuple(replace(b, robot=a.robot + b.robot)
                                                  for a, b in zip(prev.stations, out.stations)))
        self._out = out

    def safe(self) -> None:
        # from any thread (the watchdog's): the robot model and the device peers hold their own locks
        self._out = None
        for robot in self.sim.robots or [self.sim.robot]:
            robot.halt()
        if self.cfg.belt.on_stop == "stop":
            self.sim.plant.write("conveyor", "command", "stop")
        for plant, place in zip(self.sim.plants or [self.sim.plant], self.cfg.robots):
            plant.write("gripper", "valve", "off")
            plant.write("gripper", "target", min(place.tools.max_opening_mm, plant.params.gripper_max_mm))
            plant.write("gripper", "command", "move")

    def close(self) -> None:
        pass
