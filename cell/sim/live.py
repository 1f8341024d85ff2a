"""The live simulator: the simulated cell in real time, reachable only through real sockets.

Two levels:

* :class:`LiveDevices` -- the device peers alone (``cell sim devices``): the Modbus peers
  (encoder 10, drive 6, gripper 2, vacuum 3; TCP on loopback and RTU over a pty), the robot
  server, and a real-time loop on ``CLOCK_MONOTONIC`` advancing the plant and the robot model
  every ``period_ms`` so the belt and the robot move even while no one asks.
* :class:`LiveSim` -- the whole plant (``cell sim run --scenario NAME``): the lockstep wiring of
  :class:`~cell.sim.lockstep_world.LockstepPlant` (world belt = the plant's drive, robot model =
  the world's tool, gripper/valve peer state → grasp physics, sensed finger/vacuum → the peer
  registers) advanced by the real-time loop to ``time.monotonic_ns()``, plus a
  :class:`~cell.sim.frame_link.FrameServer` serving the rendered frames (scenario rate and
  size) with their exposure timestamps once the camera's latency has passed.

Clock: every timestamp is ``time.monotonic_ns()``, the controller's clock too (one host).  The
peers' servers also advance the plant / robot to "now" on each request, so a driver sample is
exact to its request time whatever the loop is doing.  Frames are drawn on their own thread
(:class:`ThreadedRenderer`, from a copy of the scene taken at the exposure), so rendering
(~10-30 ms at 800x600) does not hold up the world's 2 ms steps either.

Nothing of the truth leaves through the sockets; :meth:`LiveSim.write_truth` writes the truth
log for benchmarks at exit.
"""
from __future__ import annotations

import json
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from cell.sim.frame_link import Address, FrameServer, format_address
from cell.sim.modbus_server import DevicesHandle, more_robot_peers, serve_devices
from cell.sim.plant_devices import Plant, PlantParams
from cell.sim.robot_model import RobotModel, RobotModelParams
from cell.sim.robot_server import RobotServer

NS = 1_000_000_000


# --------------------------------------------------------------------------- addresses
@dataclass(frozen=True)
class LiveAddresses:
    robot: str  # host:port
    modbus: str  # host:port
    rtu: str | None = None  # client end of the pty, e.g. /dev/pts/7
    frames: str | None = None  # host:port or unix:PATH (LiveSim only)
    more_robots: tuple[str, ...] = ()  # host:port of the robot servers of a line's second robot on

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"robot": self.robot, "modbus": self.modbus, "rtu": self.rtu}
        if self.frames is not None:
            d["frames"] = self.frames
        if self.more_robots:
            d["more_robots"] = list(self.more_robots)
        return d

    def to_json(self) -> str:
        """One line; for ``cell sim devices --json`` exactly ``{"robot": ..., "modbus": ..., "rtu": ...}``."""
        return json.dumps(self.as_dict())


def _host_port(text: str, what: str) -> tuple[str, int]:
    host, sep, port = str(text).rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"live simulator address {what}={text!r}: expected host:port")
    return host, int(port)


def live_addresses_from_json(line: str) -> dict:
    """Parse the simulator's first stdout line (``cell sim devices/run --json``).

    Returns ``{"robot": (host, port), "modbus": (host, port), "rtu": path | None,
    "frames": (host, port) | path | None, "camera_source": "net:..." | None}`` -- ``robot`` and
    ``modbus`` go to :class:`cell.engine.live.DriverPlant` (``robot_addr=``, ``modbus_tcp=``),
    ``camera_source`` to the vision worker's ``open_source``.  ValueError on anything else.
    """
    try:
        d = json.loads(line)
    except json.JSONDecodeError as e:
        raise ValueError(f"live simulator line is not JSON: {line!r} ({e})") from None
    if not isinstance(d, dict) or "robot" not in d or "modbus" not in d:
        raise ValueError(f"live simulator line lacks robot/modbus addresses: {line!r}")
    out: dict = {"robot": _host_port(d["robot"], "robot"), "modbus": _host_port(d["modbus"], "modbus"),
                 "rtu": d.get("rtu") or None, "frames": None, "camera_source": None,
                 "more_robots": [_host_port(a, "more_robots") for a in d.get("more_robots") or ()]}
    fr = d.get("frames")
    if fr:
        if fr.startswith("unix:"):
            out["frames"] = fr[5:]
        else:
            out["frames"] = _host_port(fr, "frames")
        out["camera_source"] = f"net:{fr}"
    return out


class LiveSimProcess:
    """``cell sim run``/``devices`` as a child process, for harnesses (``cell run --sim`` tests, a
    live sorting benchmark): starts it with ``--json``, parses the addresses, stops it with SIGTERM.

    ``addresses`` is :func:`live_addresses_from_json` of its first line.  Ports default to 0 (any
    free port) so parallel runs never collide; pass ``extra`` for anything else
    (``["--truth", "t.jsonl", "--seed", "3"]``).
    """

    def __init__(self, command: str = "run", scenario: str | None = "paper-clean", extra: list[str] | None = None,
                 ports: tuple[int, int, int] = (0, 0, 0), startup_timeout_s: float = 60.0):
        import os
        import select
        import subprocess
        import sys
        args = [sys.executable, "-m", "cell.cli.sim_live", command, "--json",
                "--robot-port", str(ports[0]), "--modbus-port", str(ports[1])]
        if command == "run":
            args += ["--frame-port", str(ports[2])]
            if scenario:
                args += ["--scenario", scenario]
        args += list(extra or [])
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=dict(os.environ))
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], startup_timeout_s)
        line = self.proc.stdout.readline() if ready else ""
        if not line:
            self.proc.kill()
            _, err = self.proc.communicate(timeout=10)
            raise RuntimeError(f"live simulator did not start: {err.strip()[-2000:]}")
        self.line = line.strip()
        self.addresses = live_addresses_from_json(self.line)

    def stop(self, timeout_s: float = 20.0) -> tuple[int, str]:
        """SIGTERM, wait; returns (exit code, stderr: the last line is the final status JSON)."""
        import signal
        import subprocess
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            _, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate(timeout=5)
        return self.proc.returncode, err

    def __enter__(self) -> "LiveSimProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# --------------------------------------------------------------------------- the real-time loop
@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0  # ticks that started a whole period (or more) late
    max_late_ns: int = 0
    busy_ns: int = 0  # time spent inside the step
    started_ns: int = 0
    errors: int = 0
    last_error: str = ""


class RealTimeLoop:
    """Calls ``step(now_ns)`` every ``period_ns`` on the monotonic clock, in its own thread.

    A late tick does not try to catch up with the missed ones (the step takes "now" and
    integrates across the gap); it only counts as an overrun.
    """

    def __init__(self, step: Callable[[int], None], period_ns: int = 2_000_000, name: str = "sim loop"):
        self.step = step
        self.period_ns = int(period_ns)
        self.stats = LoopStats()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)

    def busy_pct(self) -> float:
        """Share of wall time spent in the step since the start."""
        st = self.stats
        wall = time.monotonic_ns() - st.started_ns if st.started_ns else 0
        return round(100.0 * st.busy_ns / wall, 1) if wall > 0 else 0.0

    def _run(self) -> None:
        st = self.stats
        nxt = st.started_ns = time.monotonic_ns()
        while not self._stop.is_set():
            now = time.monotonic_ns()
            late = now - nxt
            if late > st.max_late_ns:
                st.max_late_ns = late
            if late >= self.period_ns:
                st.overruns += 1
                nxt = now
            try:
                self.step(now)
            except Exception as e:  # keep serving; the error is reported in the stats
                st.errors += 1
                st.last_error = f"{type(e).__name__}: {e}"
            st.ticks += 1
            st.busy_ns += time.monotonic_ns() - now
            nxt += self.period_ns
            wait = nxt - time.monotonic_ns()
            if wait > 0:
                time.sleep(wait / NS)  # clock_nanosleep on CLOCK_MONOTONIC


# --------------------------------------------------------------------------- devices only
@dataclass
class LiveOptions:
    host: str = "127.0.0.1"
    robot_port: int = 43000
    modbus_port: int = 5020
    rtu: bool = True
    baud: int = 38400
    period_ms: float = 2.0
    seed: int = 0
    belt_pct: float = 0.0  # start the belt at this drive setpoint (no controller needed)
    frames: Address = ("127.0.0.1", 43100)
    render_on_demand: bool = True  # render only while a frame client is connected (saves ~30 % CPU)
    truth_path: str = ""  # stream the truth log here as records arrive (survives a crash)
    threaded_render: bool = True  # draw frames on their own thread, off the real-time loop
    # the renderer's thread at this nice value (Linux sets it per thread): a cell on the same
    # host has the CPU first, while the device peers answer at normal priority
    render_nice: int = 10


class _Servers:
    """Modbus peers + robot server around a plant and a robot model; on a line of robots, one
    robot server per robot (the next ports, or any free ones) and each robot's tool peers."""

    def __init__(self, plant: Plant, robot: RobotModel, opt: LiveOptions,
                 more: Sequence[tuple[Plant, RobotModel]] = ()):
        self.plant, self.robot, self.opt = plant, robot, opt
        self.more = list(more)
        self.modbus: DevicesHandle | None = None
        self.robot_server: RobotServer | None = None
        self.more_servers: list[RobotServer] = []

    def _serve_modbus(self, port: int) -> DevicesHandle:
        o = self.opt
        return serve_devices(self.plant, o.host, port, rtu=o.rtu, baud=o.baud, realtime=True,
                             more=[(pl, more_robot_peers(k)) for k, (pl, _) in enumerate(self.more, start=1)])

    def start(self) -> tuple[str, str, str | None, tuple[str, ...]]:
        o = self.opt
        self.modbus = self._serve_modbus(o.modbus_port)
        try:
            self.robot_server = RobotServer(self.robot, o.host, o.robot_port, realtime=True)
            rport = self.robot_server.start()
            more = []
            for k, (_, model) in enumerate(self.more, start=1):
                srv = RobotServer(model, o.host, o.robot_port + k if o.robot_port else 0, realtime=True)
                self.more_servers.append(srv)
                more.append(f"{o.host}:{srv.start()}")
        except OSError:
            self.stop()
            raise
        m = self.modbus.tcp_address
        assert m is not None
        return f"{o.host}:{rport}", f"{m[0]}:{m[1]}", self.modbus.rtu_path, tuple(more)

    def stop(self) -> None:
        for srv in self.more_servers:
            srv.stop()
        if self.robot_server is not None:
            self.robot_server.stop()
        if self.modbus is not None:
            self.modbus.stop()

    def kill_modbus(self) -> None:
        """Every Modbus peer goes away at once (they share one listener): listener and
        connections closed, as a peer losing power."""
        if self.modbus is not None:
            self.modbus.stop()

    def restart_modbus(self) -> None:
        """Serve the Modbus peers again on the same port; like a power-cycled device, the
        gripper's command table is empty again (the drivers write it on reconnecting)."""
        assert self.modbus is not None and self.modbus.tcp_address is not None
        self.modbus = self._serve_modbus(self.modbus.tcp_address[1])


class LiveDevices:
    """The reference cell's device peers on loopback, advancing in real time."""

    def __init__(self, opt: LiveOptions | None = None, plant_params: PlantParams | None = None):
        self.opt = opt or LiveOptions()
        t0 = time.monotonic_ns()
        self.plant = Plant(plant_params, t0_ns=t0)
        self.robot = RobotModel(RobotModelParams(seed=self.opt.seed), t0_ns=t0)
        if self.opt.belt_pct:
            self.plant.write("conveyor", "setpoint", self.opt.belt_pct)
            self.plant.write("conveyor", "command", "run_forward")
        self._servers = _Servers(self.plant, self.robot, self.opt)
        self.loop = RealTimeLoop(self._step, int(self.opt.period_ms * 1e6))
        self.addresses: LiveAddresses | None = None

    def _step(self, now: int) -> None:
        self.plant.advance(now)
        self.robot.advance(now)

    @property
    def modbus(self) -> DevicesHandle | None:
        return self._servers.modbus

    def start(self) -> LiveAddresses:
        robot, modbus, rtu, _ = self._servers.start()
        self.loop.start()
        self.addresses = LiveAddresses(robot, modbus, rtu)
        return self.addresses

    def stop(self) -> None:
        self.loop.stop()
        self._servers.stop()

    def status(self) -> dict[str, object]:
        s = self.loop.stats
        return {"ticks": s.ticks, "overruns": s.overruns, "max_late_ms": round(s.max_late_ns / 1e6, 3),
                "loop_errors": s.errors, "last_error": s.last_error,
                "robot_requests": self._servers.robot_server.requests if self._servers.robot_server else 0}

    def __enter__(self) -> "LiveDevices":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# --------------------------------------------------------------------------- the whole plant
@dataclass
class FrameStats:
    rendered: int = 0
    published: int = 0
    skipped: int = 0  # exposures not rendered because the render thread was behind
    last_exposure_ns: int = 0
    render_s: list[float] = field(default_factory=list)


class _WorldView:
    """What the renderer reads of the world, copied at the exposure (objects are small dataclasses)."""

    def __init__(self, world: object, travel: float | None):
        import copy
        self.travel = world.travel if travel is None else travel  # type: ignore[attr-defined]
        board = world.board  # type: ignore[attr-defined]
        self.board = copy.copy(board) if board is not None else None
        self.objects = [copy.copy(o) for o in world.objects]  # type: ignore[attr-defined]
        self.belt_speed_mm_s = world.belt_speed_mm_s  # type: ignore[attr-defined]


class _PendingImage:
    """Stands in for a frame's image until the render thread has drawn it."""

    __slots__ = ("done", "image", "error")

    def __init__(self) -> None:
        self.done = threading.Event()
        self.image = None
        self.error = ""


class ThreadedRenderer:
    """Takes the camera's renderer off the real-time loop: ``render`` snapshots the world at the
    exposure (microseconds) and returns a :class:`_PendingImage`; one thread draws them in order.
    The camera's own exposure, latency and jitter logic is untouched.  The renderer gets its own
    noise stream (it shared the camera's, whose jitter draws now happen on the loop thread), so
    frames equal inline ones up to the sensor noise.  When the thread is ``max_backlog`` frames
    behind (a starved CPU), new exposures are skipped rather than queued."""

    def __init__(self, renderer: object, stats: FrameStats, max_backlog: int = 2, seed: int = 0,
                 nice: int = 0):
        import queue

        import numpy as np
        self.inner = renderer
        if hasattr(renderer, "rng"):
            renderer.rng = np.random.default_rng([int(seed), 0x5E4D])  # type: ignore[attr-defined]
        self.stats = stats
        self.max_backlog = max_backlog
        self.nice = nice
        self._q: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="sim render", daemon=True)
        self._thread.start()

    def render(self, world: object, t_ns: int, travel: float | None = None) -> _PendingImage:
        p = _PendingImage()
        if self._q.qsize() >= self.max_backlog:
            p.error = "skipped"
            p.done.set()
            self.stats.skipped += 1
            return p
        self._q.put((_WorldView(world, travel), t_ns, p))
        return p

    def _run(self) -> None:
        if self.nice:
            try:
                os.setpriority(os.PRIO_PROCESS, 0, self.nice)  # 0: this thread, on Linux
            except OSError:
                pass
        while True:
            job = self._q.get()
            if job is None:
                return
            view, t_ns, p = job
            t = time.perf_counter()
            try:
                p.image = self.inner.render(view, t_ns, view.travel)  # type: ignore[attr-defined]
                self.stats.rendered += 1
            except Exception as e:  # reported with the frame; the loop goes on
                p.error = f"{type(e).__name__}: {e}"
            if len(self.stats.render_s) < 10000:
                self.stats.render_s.append(time.perf_counter() - t)
            p.done.set()

    def close(self) -> None:
        self._q.put(None)
        self._thread.join(5.0)

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)


class LiveSim:
    """World + plant + robot + servers + frame server, in real time (see the module docstring)."""

    def __init__(self, scenario: str | object, opt: LiveOptions | None = None, render: bool = True,
                 seed: int | None = None, robot_offsets: tuple[float, ...] = (0.0,)):
        from cell.sim.lockstep_world import LockstepPlant
        from cell.sim.scenario import Scenario, by_name
        self.opt = opt or LiveOptions()
        self.scenario: Scenario = by_name(scenario) if isinstance(scenario, str) else scenario  # type: ignore[assignment]
        t0 = self.t0_ns = time.monotonic_ns()
        self.lp = LockstepPlant.build(self.scenario, seed=seed, render=render, start_belt=False, t0_ns=t0,
                                      robot_offsets=robot_offsets)
        self.world, self.plant, self.robot = self.lp.world, self.lp.plant, self.lp.robot
        if self.opt.belt_pct:
            self.plant.write("conveyor", "setpoint", self.opt.belt_pct)
            self.plant.write("conveyor", "command", "run_forward")
        self._servers = _Servers(self.plant, self.robot, self.opt,
                                 more=list(zip(self.lp.plants[1:], self.lp.robots[1:])))
        self.frame_server = FrameServer(self.opt.frames)
        self.frame_stats = FrameStats()
        self._renderer: ThreadedRenderer | None = None
        self._pending: deque = deque()  # delivered frames whose image is still being drawn
        if self.world.camera is not None and self.opt.threaded_render:
            self._renderer = ThreadedRenderer(self.world.camera.renderer, self.frame_stats, seed=self.world.seed,
                                              nice=self.opt.render_nice)
            self.world.camera.renderer = self._renderer
        self._world_lock = threading.Lock()  # the loop steps the world; write_truth reads it
        self._truth_file = None
        if self.opt.truth_path:
            self._truth_file = open(self.opt.truth_path, "w", encoding="utf-8", buffering=1)
            for rec in self.world.truth.records:  # anything the build already logged
                self._truth_file.write(json.dumps(rec, sort_keys=True) + "\n")
            self.world.truth.sink = self._truth_file
        self.loop = RealTimeLoop(self._step, int(self.opt.period_ms * 1e6))
        self.addresses: LiveAddresses | None = None
        # fault injection: the camera goes quiet (frames are drawn, never sent; the link stays up)
        self.camera_cut = False

    def _step(self, now: int) -> None:
        cam = self.world.camera
        if cam is not None and self.opt.render_on_demand:
            # rendering never changes the truth (the camera has its own random stream)
            cam.enabled = self.frame_server.clients() > 0
        with self._world_lock:
            n0 = cam.seq if cam is not None else 0
            t = time.perf_counter()
            self.lp.advance(now)
            if self._renderer is None and cam is not None and cam.seq != n0:  # inline rendering
                self.frame_stats.rendered += cam.seq - n0
                if len(self.frame_stats.render_s) < 10000:
                    self.frame_stats.render_s.append(time.perf_counter() - t)
            self._pending.extend(self.world.poll_frames())
        # delivered: their latency (and jitter) has passed on the world clock; in exposure order
        while self._pending:
            f = self._pending[0]
            img = f.image
            if isinstance(img, _PendingImage):
                if not img.done.is_set():
                    break  # still being drawn: later frames wait behind it
                self._pending.popleft()
                if img.image is None:
                    continue  # skipped or failed (counted)
                img = img.image
            else:
                self._pending.popleft()
            if self.camera_cut:
                continue
            self.frame_server.publish(img, f.t_exposure_ns, f.seq)
            self.frame_stats.published += 1
            self.frame_stats.last_exposure_ns = f.t_exposure_ns

    @property
    def modbus(self) -> DevicesHandle | None:
        return self._servers.modbus

    @property
    def robot_server(self) -> RobotServer | None:
        """The robot peer (fault injection: ``mute``, ``garbage``, ``stop``/``start``)."""
        return self._servers.robot_server

    def kill_modbus(self) -> None:
        self._servers.kill_modbus()

    def restart_modbus(self) -> None:
        self._servers.restart_modbus()

    def start(self) -> LiveAddresses:
        robot, modbus, rtu, more = self._servers.start()
        try:
            faddr = self.frame_server.start()
        except OSError:
            self._servers.stop()
            raise
        # skip the setup time (scenario, renderer) without rendering a burst of stale frames
        cam = self.world.camera
        if cam is not None:
            cam.enabled = False
        with self._world_lock:
            self.lp.advance(time.monotonic_ns())
        if cam is not None:
            cam.enabled = not self.opt.render_on_demand
        self.loop.start()
        self.addresses = LiveAddresses(robot, modbus, rtu, format_address(faddr), more)
        return self.addresses

    def stop(self) -> None:
        self.loop.stop()
        if self._renderer is not None:
            self._renderer.close()
        self.frame_server.stop()
        self._servers.stop()
        with self._world_lock:
            if self._truth_file is not None:
                self.world.truth.sink = None
                self._truth_file.close()
                self._truth_file = None

    def place_board(self, cx: float, cy: float, yaw_deg: float) -> None:
        """Lay the calibration board on the belt centred at world (cx, cy) mm, turned by yaw (deg)."""
        import math
        c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        # the board's centre is (90, 60) in board coordinates; board y is clockwise of x
        with self._world_lock:
            self.world.place_board(cx - (c * 90 + s * 60), cy - (s * 90 - c * 60), yaw_deg)

    def write_truth(self, path: str) -> int:
        """Write the truth log (JSON lines); returns the number of records."""
        with self._world_lock:
            self.world.truth.write(path)
            return len(self.world.truth.records)

    def status(self) -> dict[str, object]:
        s = self.loop.stats
        rs = sorted(self.frame_stats.render_s)
        with self._world_lock:
            t_s = round((self.world.t_ns - self.t0_ns) / NS, 3)
            on_belt = sum(1 for o in self.world.objects if o.state == "belt")
            spawned = sum(1 for r in self.world.truth.records if r.get("kind") == "spawn")
        return {"ticks": s.ticks, "overruns": s.overruns, "max_late_ms": round(s.max_late_ns / 1e6, 3),
                "loop_busy_pct": self.loop.busy_pct(),
                "loop_errors": s.errors, "last_error": s.last_error,
                "spawned": spawned, "frames_rendered": self.frame_stats.rendered, "frames_published": self.frame_stats.published,
                "render_ms_p50": round(1e3 * rs[len(rs) // 2], 2) if rs else None,
                "frames_skipped": self.frame_stats.skipped, "frame_link": self.frame_server.stats(), "objects_on_belt": on_belt, "sim_t_s": t_s}

    def __enter__(self) -> "LiveSim":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


__all__ = ["LiveAddresses", "LiveDevices", "LiveOptions", "LiveSim", "LiveSimProcess", "LoopStats", "RealTimeLoop",
           "live_addresses_from_json"]
