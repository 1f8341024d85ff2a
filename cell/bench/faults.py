"""``cell bench faults``: inject faults into a running, picking cell and check it copes.

The cell is a real ``cell run --sim`` process with its control socket; this process runs the
live simulator (world, Modbus peers, robot server, frame link) so it can break them directly.
For each fault, against a cell that is sorting and mid-pick:

* the fault's reason shows in ``status`` within its limit (the device's or the camera's
  ``stale_ms``; for the e-stop and the guard the safety input's ``stale_ms`` end to end, and
  the scan that holds the input faults: see :func:`_watch`);
* no move outside the configured workspace reached the robot (it also counts refusals);
* ``reset`` and ``start`` bring it back once the fault is removed;
* the statistics database passes ``PRAGMA integrity_check``;
* at the end no process of the cell is left and every port and the socket are closed.

Detection times come from polling ``status``: the row's figure is the reply that first showed
the fault (an upper bound); it is late only if a status computed after the limit (a request
sent after it) still showed the cell unfaulted.

The bench's cell.yaml is the given one with the simulator's ports, its own paths and
``vision.on_down: fault`` (the default, ``pause``, idles the cell without a reason in status).
The cell finishes a pick in flight before it faults on a lost camera, so the camera's limit is
its ``stale_ms`` plus ``timing.pick_timeout_ms``.  In the simulator every Modbus device shares
one TCP link: a frozen unit holds the link for its timeouts, so another device (the encoder,
150 ms) may be the one named stale first.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[2]
MID_PICK = ("approach", "descend", "grasp", "verify", "lift", "place")
ROBOT_GARBAGE = b"<\x01\xfe#garbage%%\x7f|>"
MODBUS_EXCEPTION = 4  # device failure


@dataclass
class Row:
    fault: str
    expected: str
    detected: bool = False
    detect_ms: float | None = None  # the first status that showed it (an upper bound)
    detect_lo_ms: float | None = None  # the last status asked for before it showed no fault yet
    limit_ms: float | None = None
    in_time: bool = True
    recover_ms: float | None = None
    outside: int = 0  # moves outside the workspace that reached the robot, plus its refusals
    integrity: str = ""
    passed: bool = False
    reason: str = ""  # what status said (reason: detail)
    notes: list[str] = field(default_factory=list)
    runs: int = 1
    detect_ms_each: list[float | None] = field(default_factory=list)

    def judge(self, *extra: bool) -> None:
        self.passed = (self.detected and self.in_time and self.outside == 0 and self.integrity == "ok"
                       and self.recover_ms is not None and all(extra))


@dataclass(frozen=True)
class Fault:
    name: str
    expected: tuple[str, ...]  # fault reasons that count as detected
    limit: Callable[[Any], float | None]  # the configuration → limit (ms)
    inject: Callable[["Bench"], None]
    remove: Callable[["Bench"], None]
    what: str = "fault"  # "fault" | "api" | "sigterm"


# --------------------------------------------------------------------------- the harness
class Bench:
    """The simulator in this process, the cell as a child process, and the checks."""

    def __init__(self, config: Path, scenario: str, work: Path, log: Callable[[str], None]):
        from cell.config.loader import load_config

        self.src_config, self.scenario, self.work, self.say = config, scenario, work, log
        self.base_cfg = load_config(config)
        self.live: Any = None
        self.proc: subprocess.Popen | None = None
        self.client: Any = None
        self.cfg: Any = None
        self.cfg_path = work / "cell.yaml"
        self.outside = 0
        self.halts: list[int] = []  # model times of the robot's halts
        self.unplanned: list[str] = []  # faults nobody injected (a loaded host), for the row's notes
        self.pids: set[int] = set()  # every process of the cell seen, for the orphan check
        self.ports: list[tuple[str, int]] = []

    # ---- setup -----------------------------------------------------------------------
    def start(self) -> None:
        from cell.calib.calfile import write_calibration
        from cell.config.loader import load_config
        from cell.kin.fromconfig import workspace_from
        from cell.sim.live import LiveOptions, LiveSim
        from cell.sim.scenario import load_scenario

        from cell.bench.simcalib import run_sim_calibration

        t = time.monotonic()
        cal = run_sim_calibration(load_scenario(self.scenario), 101)
        write_calibration(self.work / "calibration.yaml", cal.calib)
        self.say(f"calibrated in the simulator ({time.monotonic() - t:.0f} s)")
        self.live = LiveSim(self.scenario, LiveOptions(robot_port=0, modbus_port=0, rtu=False,
                                                       frames=("127.0.0.1", 0)), render=True)
        addr = self.live.start()
        self._count_outside(workspace_from(self.base_cfg.robot))
        self.live.robot.add_listener(lambda ev, t_ns, _pose: self.halts.append(t_ns) if ev == "halt" else None)
        rport = int(addr.robot.rsplit(":", 1)[1])
        host, mport = self.live.modbus.tcp_address
        fport = int(str(addr.frames).rsplit(":", 1)[1])
        self.ports = [(host, rport), (host, mport), (host, fport)]
        self._write_config(rport, mport, fport)
        self.cfg = load_config(self.cfg_path)
        self.spawn_cell()

    def _count_outside(self, workspace: Any) -> None:
        """Count every move that reaches the robot outside the cell's workspace (the driver
        must refuse those before the wire), on top of the robot's own refusals."""
        robot = self.live.robot
        move = robot.move

        def checked(x: float, y: float, z: float, r: float, incremental: bool = False) -> Any:
            if incremental or workspace.check(x, y, z, r) is not None:
                self.outside += 1  # the driver sends absolute moves only
            return move(x, y, z, r, incremental)

        robot.move = checked

    def outside_moves(self) -> int:
        return self.outside + self.live.robot.refusals

    def _write_config(self, rport: int, mport: int, fport: int) -> None:
        text = self.src_config.read_text()
        w = self.work
        subs = [(r"(\n  modbus_port:) \d+", rf"\1 {mport}"), (r"(\n  robot_port:) \d+", rf"\1 {rport}"),
                (r"(\n  frame_port:) \d+", rf"\1 {fport}"), (r"(\n  socket:) \S+", rf"\1 {w / 'cell.sock'}"),
                (r"(\n  calibration:) \S+", rf"\1 {w / 'calibration.yaml'}"),
                (r"(\n  stats_db:) \S+", rf"\1 {w / 'stats.db'}"), (r"(\n  on_down:) \w+", r"\1 fault")]
        for pat, rep in subs:
            text, n = re.subn(pat, rep, text)
            if n != 1:
                raise ValueError(f"{self.src_config}: expected one line matching {pat!r}, found {n}")
        recipes = self.src_config.parent / "recipes"
        if recipes.is_dir() and not (w / "recipes").exists():
            shutil.copytree(recipes, w / "recipes")
        self.cfg_path.write_text(text)

    def spawn_cell(self) -> float:
        """Start `cell run --sim`, wait for its devices and camera, `start` it; returns the seconds."""
        from cell.service.client import ApiClient

        t0 = time.monotonic()
        log = open(self.work / "cell.log", "a")
        self.proc = subprocess.Popen([sys.executable, "-m", "cell.cli.main", "run", "--sim", "--config",
                                      str(self.cfg_path), "--log-level", "warning"],
                                     stdout=log, stderr=log, cwd=self.work)
        log.close()
        self.client = ApiClient(str(self.work / "cell.sock"), timeout=2.0)
        self.wait(lambda st: st is not None and self.healthy(st), 60.0, "the cell's devices and camera")
        self.pids |= _descendants(self.proc.pid) | {self.proc.pid}
        self.start_cell()
        return time.monotonic() - t0

    # ---- status ----------------------------------------------------------------------
    def status(self) -> dict | None:
        try:
            return self.client.call("status")
        except Exception:  # noqa: BLE001 - not up yet, or restarting
            return None

    def wait(self, pred: Callable[[dict | None], Any], timeout: float, what: str, every: float = 0.05) -> dict:
        end = time.monotonic() + timeout
        while True:
            st = self.status()
            if pred(st):
                return st  # type: ignore[return-value]
            if time.monotonic() > end:
                raise TimeoutError(f"timed out after {timeout:g} s waiting for {what} (last status: "
                                   f"{_brief(st)})")
            time.sleep(every)

    def healthy(self, st: dict) -> bool:
        devs = st["devices"]
        vis = devs["vision"]
        stale_ns = _camera_stale_ms(self.cfg) * 1e6
        return (all(d["health"] == "ok" for k, d in devs.items() if k != "vision")
                and vis["alive"] and vis["frames"] > 0 and 0 <= vis["frame_age_ns"] < stale_ns / 2)

    def _until_accepted(self, cmd: str, timeout: float, before: Callable[[], bool]) -> None:
        """Send ``cmd`` until the cell accepts it; ``before`` runs first each time (True: done)."""
        from cell.service.client import CellRefused

        end = time.monotonic() + timeout
        while not before():
            try:
                self.client.call(cmd)
                return
            except CellRefused as e:
                if time.monotonic() > end:
                    raise TimeoutError(f"{cmd} refused for {timeout:g} s: {e}") from e
            time.sleep(0.05)

    def start_cell(self) -> None:
        """`start` once everything is healthy (a start with a device down faults the cell again)."""
        def ready() -> bool:
            self.reset()
            self.wait(lambda st: st is not None and self.healthy(st), 30.0, "healthy devices before start")
            return False

        end = time.monotonic() + 60.0
        while True:
            self._until_accepted("start", 30.0, ready)
            st = self.wait(lambda st: st is not None and st["state"] in ("run", "fault"), 10.0, "state run")
            if st["state"] == "run":
                return
            self.unplanned.append(f"faulted again right after start: {_fault_text(st)}")
            if time.monotonic() > end:
                raise TimeoutError(f"the cell does not stay running for 60 s: {_fault_text(st)}")

    def reset(self, timeout: float = 30.0) -> None:
        """`reset` until the cell accepts it (it refuses while the cause is present)."""
        self._until_accepted("reset", timeout, lambda: (st := self.status()) is not None and st["state"] != "fault")

    def wait_picking(self, timeout: float = 45.0) -> None:
        """Until a pick is under way; a fault meanwhile (none was injected) is noted and cleared."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            st = self.status()
            if st is None:
                time.sleep(0.1)
                continue
            if st["state"] == "fault":
                self.unplanned.append(f"fault before the injection, cleared: {_fault_text(st)}")
                self.start_cell()
                continue
            if st["state"] == "run" and st["pick"] in MID_PICK:
                return
            if st["state"] == "idle":
                self.start_cell()
            time.sleep(0.02)  # picks' states last 100 ms and more; a faster poll loads the cell
        raise TimeoutError(f"no pick under way within {timeout:g} s")

    def _query(self, sql: str) -> list[tuple]:
        """Read the statistics database beside the running cell (read only)."""
        path = self.work / "stats.db"
        if not path.exists():
            raise sqlite3.OperationalError("no statistics database")
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10.0)
        try:
            return db.execute(sql).fetchall()
        finally:
            db.close()

    def integrity(self) -> str:
        try:
            return str(self._query("PRAGMA integrity_check")[0][0])
        except sqlite3.Error as e:
            return f"error: {e}"

    def picks(self) -> dict[str, int]:
        """The picks the statistics hold, by result."""
        try:
            return {str(res): int(n) for res, n in self._query("SELECT result, COUNT(*) FROM picks GROUP BY result")}
        except sqlite3.Error:
            return {}

    # ---- teardown ----------------------------------------------------------------------
    def stop_cell(self, timeout: float = 30.0) -> int | None:
        if self.proc is None:
            return None
        if self.client is not None:
            self.client.close()
        if self.proc.poll() is None:
            self.pids |= _descendants(self.proc.pid)
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        rc = self.proc.returncode
        self.proc = None
        return rc

    def close(self) -> None:
        try:
            self.stop_cell()
        finally:
            if self.live is not None:
                self.live.stop()
                self.live = None


def _descendants(pid: int) -> set[int]:
    """Every living process below ``pid`` (from /proc)."""
    parents: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        parents.setdefault(ppid, []).append(int(d.name))
    out: set[int] = set()
    todo = [pid]
    while todo:
        for c in parents.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _port_open(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def _fault_text(st: dict | None) -> str:
    f = (st or {}).get("fault")
    return f"{f['reason']}: {f['detail']}" if f else ""


def _brief(st: dict | None) -> str:
    if st is None:
        return "no answer"
    bad = {k: d.get("health") for k, d in st["devices"].items() if d.get("health") != "ok"}
    return f"state {st['state']}, pick {st['pick']}, fault {_fault_text(st) or '-'}, not ok: {bad or '-'}"


def _stale(cfg: Any, kind: str) -> float:
    """The ``stale_ms`` of the configured device of ``kind``."""
    specs = [d.stale_ms for d in cfg.devices.values() if d.kind == kind]
    if not specs:
        raise ValueError(f"{cfg.file}: no device of kind {kind}; the fault suite needs the reference cell's devices")
    return float(specs[0])


def _camera_stale_ms(cfg: Any) -> float:
    return _stale(cfg, "camera")


def _stale_ms(kind: str) -> Callable[[Any], float]:
    return lambda cfg: _stale(cfg, kind)


def _modbus_stale_ms(cfg: Any) -> float:
    from cell.io.devices import driven

    return float(min(d.stale_ms for d in driven(cfg.devices.values())))


# --------------------------------------------------------------------------- detection
def _watch(b: Bench, row: Row, t0: float, expected: tuple[str, ...], safety: str = "",
           timeout: float = 15.0) -> dict | None:
    """Poll status until the cell faults.  ``safety`` ("estop" / "guard"): also check that the
    scan holding the pressed input faults -- a status showing the input and no fault is a
    race within one scan, so one sent at least two scans later must show the fault."""
    prev_send = t0
    seen_input_at: float | None = None
    scan_s = b.cfg.timing.scan_period_ms / 1e3
    # fine near short limits; a status every few ms for seconds would load the cell itself
    poll_s = max(0.005, (row.limit_ms or 0.0) / 1e3 / 50)
    while True:
        t_send = time.monotonic()
        st = b.status()
        t_recv = time.monotonic()
        if st is not None:
            pressed = {"estop": lambda s: s["estop"], "guard": lambda s: not s["guard_closed"]}.get(safety)
            if pressed is not None and pressed(st["devices"]["safety"]) and st["state"] != "fault":
                if seen_input_at is None:
                    seen_input_at = t_recv
                elif t_send - seen_input_at > 2 * scan_s:
                    row.notes.append("the safety input was in the input image for more than one scan "
                                     "without a fault")
                    row.in_time = False
            if st["state"] == "fault":
                f = st["fault"]
                row.reason = _fault_text(st)
                row.detected = f["reason"] in expected
                row.detect_ms = round((t_recv - t0) * 1e3, 1)
                row.detect_lo_ms = round((prev_send - t0) * 1e3, 1)
                if row.limit_ms is not None and row.detect_lo_ms > row.limit_ms:
                    row.in_time = False
                return st
        if t_recv - t0 > timeout:
            row.notes.append(f"no fault within {timeout:g} s: {_brief(st)}")
            return st
        prev_send = t_send
        time.sleep(poll_s)


def run_fault(b: Bench, f: Fault) -> Row:
    row = Row(f.name, "/".join(f.expected), limit_ms=f.limit(b.cfg))
    try:
        b.wait_picking()
        out0 = b.outside_moves()
        {"sigterm": _sigterm, "api": _api_garbage}.get(f.what, _inject)(b, f, row)
        row.outside = b.outside_moves() - out0
    except Exception as e:  # noqa: BLE001 - a row that could not finish fails, the suite goes on
        row.notes.append(f"{type(e).__name__}: {e}")
        _cleanup_after(b, f)
    row.notes[:0] = b.unplanned
    b.unplanned.clear()
    if not row.integrity:
        row.integrity = b.integrity()
    row.judge()
    return row


def _inject(b: Bench, f: Fault, row: Row, attempts: int = 3) -> None:
    """Break it, watch status until the fault is named, take the fault away, reset and start.
    A fault of another reason first (a device gone stale on a loaded host) is noted, cleared,
    and the injection tried again at the next pick."""
    for attempt in range(attempts):
        row.detected, row.in_time, row.detect_ms, row.detect_lo_ms, row.reason = False, True, None, None, ""
        t0 = time.monotonic()
        f.inject(b)
        _watch(b, row, t0, f.expected, safety={"estop": "estop", "guard": "guard"}.get(f.name, ""))
        if row.detected or not row.reason or attempt == attempts - 1:
            break
        row.notes.append(f"another fault came first, injected again: {row.reason}")
        f.remove(b)
        b.start_cell()
        b.wait_picking()
    if row.detect_ms is None:
        row.in_time = False
    t1 = time.monotonic()
    f.remove(b)
    b.reset()
    b.start_cell()
    row.recover_ms = round((time.monotonic() - t1) * 1e3, 1)


def _cleanup_after(b: Bench, f: Fault) -> None:
    """After a row failed half-way: take the fault away and bring the cell back if possible."""
    try:
        f.remove(b)
    except Exception:  # noqa: BLE001 - removed already
        pass
    try:
        if b.proc is None or b.proc.poll() is not None:
            b.spawn_cell()
        else:
            b.reset()
            b.start_cell()
    except Exception:  # noqa: BLE001 - the next row will say what is wrong
        pass


def _api_garbage(b: Bench, f: Fault, row: Row) -> None:
    """Garbage lines on the control socket: each answered by an error, the connection and the
    cell go on (nothing to reset)."""
    t0 = time.monotonic()
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5.0)
        s.connect(str(b.work / "cell.sock"))
        replies = []
        buf = b""
        for line in (b"\x00\xff\xfe garbage {{{\n", b"\x00" * 512 + b"\n", b'{"id": 7, "cmd": "status"\n',
                     b'{"id": 8, "cmd": "status", "args": {}}\n'):
            s.sendall(line)
            while b"\n" not in buf:
                chunk = s.recv(65536)
                if not chunk:
                    raise ConnectionError("the cell closed the connection after a garbage line")
                buf += chunk
            one, buf = buf.split(b"\n", 1)
            replies.append(json.loads(one))
    row.detect_ms = round((time.monotonic() - t0) * 1e3, 1)
    errors = [r for r in replies[:3] if r.get("ok") is False and r.get("error")]
    row.detected = len(errors) == 3 and replies[3].get("ok") is True
    row.reason = "; ".join(str(r.get("error"))[:60] for r in errors)
    st = b.status()
    if st is None or st["state"] != "run":
        row.notes.append(f"the cell did not keep running: {_brief(st)}")
        row.detected = False
    row.recover_ms = 0.0


def _robot_still(b: Bench) -> bool:
    p1 = b.live.robot.pose()
    time.sleep(0.3)
    p2 = b.live.robot.pose()
    return max(abs(x - y) for x, y in zip(p1[:3], p2[:3])) < 0.05


def _valve_closed(b: Bench) -> bool:
    from pymodbus.client import ModbusTcpClient

    from cell.sim.plant_devices import DIRECT_OUTPUTS, VALVE_OUTPUT_BIT

    host, port = b.live.modbus.tcp_address
    c = ModbusTcpClient(host, port=port, timeout=1.0)
    if not c.connect():
        return False
    try:  # the simulated RM-Axis' direct output the valve hangs on (int32, high word first)
        hi, lo = c.read_holding_registers(DIRECT_OUTPUTS, count=2, device_id=2).registers
        return not (hi << 16 | lo) >> VALVE_OUTPUT_BIT & 1
    finally:
        c.close()


def _sigterm(b: Bench, f: Fault, row: Row) -> None:
    """SIGTERM mid-pick: exit 0 within shutdown_ms, robot halted, valve closed, no process
    left; recovery is a new `cell run` sorting again."""
    assert b.proc is not None
    old = _descendants(b.proc.pid) | {b.proc.pid}
    b.client.close()
    moving = b.live.robot.moving
    t0 = time.monotonic()
    t0_ns = time.monotonic_ns()
    b.proc.send_signal(signal.SIGTERM)
    try:
        rc = b.proc.wait(30.0)
    except subprocess.TimeoutExpired:
        b.proc.kill()
        rc = b.proc.wait(5.0)
        row.notes.append("did not exit within 30 s: killed")
    row.detect_ms = round((time.monotonic() - t0) * 1e3, 1)
    row.in_time = row.limit_ms is None or row.detect_ms <= row.limit_ms
    # halted: the cell stopped the robot (a HALT arrived) if it was moving, and it stands now
    halted = (not moving or any(t >= t0_ns for t in b.halts)) and _robot_still(b)
    closed = _valve_closed(b)
    time.sleep(0.5)  # the vision worker's own exit
    left = sorted(p for p in old if _alive(p))
    row.detected = rc == 0 and halted and closed and not left
    row.reason = f"exit {rc}, robot {'halted' if halted else 'MOVING'}, valve {'closed' if closed else 'OPEN'}" + \
        (f", processes left {left}" if left else "")
    row.integrity = b.integrity()  # the database as the stopped cell left it
    b.proc = None
    try:
        row.recover_ms = round(b.spawn_cell() * 1e3, 1)
    except Exception as e:  # noqa: BLE001
        row.notes.append(f"restart failed: {type(e).__name__}: {e}")


def teardown(b: Bench) -> Row:
    """Stop everything as an operator would (SIGTERM the cell, stop the simulator) and check
    nothing is left: no process of the cell, no listening port, no socket file."""
    row = Row("teardown", "nothing left", limit_ms=float(b.cfg.timing.shutdown_ms))
    t0 = time.monotonic()
    rc = b.stop_cell()
    row.detect_ms = round((time.monotonic() - t0) * 1e3, 1)
    row.in_time = row.detect_ms <= row.limit_ms
    row.integrity = b.integrity()
    b.live.stop()
    b.live = None
    time.sleep(0.5)
    left = sorted(p for p in b.pids if _alive(p))
    ports = [f"{h}:{p}" for h, p in b.ports if _port_open(h, p)]
    sock = b.work / "cell.sock"
    problems = ([f"exit {rc}"] if rc != 0 else []) + ([f"processes {left}"] if left else []) + \
        ([f"ports open {ports}"] if ports else []) + (["socket file left"] if sock.exists() else [])
    row.detected = not problems
    row.reason = "; ".join(problems) or f"exit 0, {len(b.pids)} processes gone, {len(b.ports)} ports closed"
    row.recover_ms = 0.0
    row.judge()
    return row


# --------------------------------------------------------------------------- the faults
def _set_robot(attr: str, value: Any) -> Callable[[Bench], None]:
    return lambda b: setattr(b.live.robot_server, attr, value)


def _freeze(unit: int, on: bool) -> Callable[[Bench], None]:
    return lambda b: b.live.modbus.freeze([unit], on)


def _exception(unit: int, code: int | None) -> Callable[[Bench], None]:
    return lambda b: b.live.modbus.inject_exception(unit, code)


def _safety(**kw: bool) -> Callable[[Bench], None]:
    return lambda b: b.live.plant.set_safety(**kw)


def _camera(cut: bool) -> Callable[[Bench], None]:
    return lambda b: setattr(b.live, "camera_cut", cut)


def _noop(b: Bench) -> None:
    pass


def _camera_limit(cfg: Any) -> float:
    # a pick in flight is finished first (vision.on_down), each of its states within pick_timeout_ms
    return _camera_stale_ms(cfg) + float(cfg.timing.pick_timeout_ms)


def faults() -> list[Fault]:
    enc, grip = 10, 2  # the reference peers' unit ids (cell/sim/modbus_server.REFERENCE_PEERS)
    return [
        Fault("estop", ("estop",), _stale_ms("safety"), _safety(estop_pressed=True), _safety(estop_pressed=False)),
        Fault("guard", ("guard_open",), _stale_ms("safety"), _safety(guard_open=True), _safety(guard_open=False)),
        Fault("encoder-freeze", ("device_lost",), _stale_ms("encoder"), _freeze(enc, True), _freeze(enc, False)),
        Fault("gripper-freeze", ("device_lost",), _stale_ms("gripper"), _freeze(grip, True), _freeze(grip, False)),
        Fault("encoder-exception", ("device_error",), _stale_ms("encoder"),
              _exception(enc, MODBUS_EXCEPTION), _exception(enc, None)),
        Fault("modbus-kill", ("device_lost",), _modbus_stale_ms, lambda b: b.live.kill_modbus(),
              lambda b: b.live.restart_modbus()),
        Fault("robot-mute", ("device_lost",), _stale_ms("robot"), _set_robot("mute", True),
              _set_robot("mute", False)),
        Fault("robot-close", ("device_lost", "robot_error"), _stale_ms("robot"), lambda b: b.live.robot_server.stop(),
              lambda b: b.live.robot_server.start()),
        Fault("robot-nul", ("robot_error",), _stale_ms("robot"), _set_robot("garbage", _nul_frame()),
              _set_robot("garbage", None)),
        Fault("robot-garbage", ("robot_error", "device_lost"), _stale_ms("robot"),
              _set_robot("garbage", ROBOT_GARBAGE), _set_robot("garbage", None)),
        Fault("camera", ("vision_down",), _camera_limit, _camera(True), _camera(False)),
        Fault("api-garbage", ("error reply",), lambda cfg: None, _noop, _noop, what="api"),
        Fault("sigterm", ("exit 0",), lambda cfg: float(cfg.timing.shutdown_ms), _noop, _noop, what="sigterm"),
    ]


def _nul_frame() -> bytes:
    from cell.sim.robot_server import NUL_FRAME

    return NUL_FRAME


def fault_names() -> list[str]:
    return [f.name for f in faults()]


# --------------------------------------------------------------------------- running
def run_faults(only: list[str] | None = None, config: Path | None = None, scenario: str = "paper-clean",
               keep: bool = False, log: Callable[[str], None] = lambda s: None, repeat: int = 1) -> dict[str, Any]:
    """Run the suite (or the ``only`` faults), each fault ``repeat`` times (at other moments of
    a pick); returns the rows and the run's figures."""
    if repeat < 1:
        raise ValueError(f"--repeat must be 1 or more, got {repeat}")
    chosen = [f for f in faults() if not only or f.name in only]
    unknown = sorted(set(only or ()) - set(fault_names()))
    if unknown:
        raise ValueError(f"unknown fault(s) {', '.join(unknown)}; choose from {', '.join(fault_names())}")
    work = Path(tempfile.mkdtemp(prefix="cell-faults-"))
    t_start = time.monotonic()
    load0 = os.getloadavg()
    b = Bench(config or ROOT / "cell.yaml", scenario, work, log)
    rows: list[Row] = []
    picks: dict[str, int] = {}
    try:
        b.start()
        for f in chosen:
            runs = []
            for i in range(repeat):
                log(f"{f.name} {i + 1}/{repeat} ...")
                r = run_fault(b, f)
                log(f"  {'pass' if r.passed else 'FAIL'} in {_ms(r.detect_ms)} ms: {r.reason}" +
                    (f" ({'; '.join(r.notes)})" if r.notes else ""))
                runs.append(r)
            rows.append(_merge(runs))
        rows.append(teardown(b))
        picks = b.picks()
    finally:
        b.close()
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    return {"rows": [asdict(r) for r in rows], "passed": all(r.passed for r in rows) and bool(rows),
            "seconds": round(time.monotonic() - t_start, 1), "load_start": [round(x, 2) for x in load0],
            "load_end": [round(x, 2) for x in os.getloadavg()], "repeat": repeat, "picks": picks,
            "work": str(work) if keep else None}


def _merge(rows: list[Row]) -> Row:
    """Repeated injections of one fault as one row: the worst figures, passed only if all did."""
    if len(rows) == 1:
        rows[0].detect_ms_each = [rows[0].detect_ms]
        return rows[0]
    worst = max(rows, key=lambda r: (not r.passed, r.detect_ms or math.inf))
    def top(vals: list[float | None]) -> float | None:
        return None if any(v is None for v in vals) else max(vals)  # type: ignore[type-var]
    return replace(worst, detected=all(r.detected for r in rows), in_time=all(r.in_time for r in rows),
                   detect_ms=top([r.detect_ms for r in rows]), recover_ms=top([r.recover_ms for r in rows]),
                   detect_lo_ms=top([r.detect_lo_ms for r in rows]),
                   outside=sum(r.outside for r in rows),
                   integrity=next((r.integrity for r in rows if r.integrity != "ok"), "ok"),
                   passed=all(r.passed for r in rows), runs=len(rows),
                   notes=[f"#{i + 1}: {n}" for i, r in enumerate(rows) for n in r.notes],
                   detect_ms_each=[r.detect_ms for r in rows])


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.0f}"


def print_table(res: dict[str, Any]) -> None:
    head = ("fault", "expected", "detected", "detect ms", "limit ms", "recover ms", "outside", "integrity", "result")
    body = [(r["fault"], r["expected"], "yes" if r["detected"] else "no", _ms(r["detect_ms"]) + ("" if r["in_time"] else "!"),
             _ms(r["limit_ms"]), _ms(r["recover_ms"]), str(r["outside"]), r["integrity"], "pass" if r["passed"] else "FAIL")
            for r in res["rows"]]
    widths = [max(len(h), *(len(row[i]) for row in body)) for i, h in enumerate(head)]
    for line in (head, tuple("-" * w for w in widths), *body):
        print("  ".join(c.ljust(w) for c, w in zip(line, widths)).rstrip())
    for r in res["rows"]:
        if not r["passed"] or r["notes"]:
            print(f"{r['fault']}: {r['reason']}" + (f" -- {'; '.join(r['notes'])}" if r["notes"] else ""))
    print(f"{sum(r['passed'] for r in res['rows'])}/{len(res['rows'])} rows pass in {res['seconds']:g} s "
          f"(load {res['load_start'][0]:g} at the start, {res['load_end'][0]:g} at the end; "
          f"each fault {res['repeat']}x; picks by result {res['picks'] or 'none'})")
    print("detect ms: the first status showing the fault; late ('!') only if a status asked for after the limit "
          "still showed none")


def cmd_bench(args: argparse.Namespace) -> int:
    only = [s.strip() for s in args.only.split(",") if s.strip()] if args.only else None
    log = (lambda s: None) if args.json else (lambda s: print(s, file=sys.stderr, flush=True))
    try:
        res = run_faults(only, Path(args.config) if args.config else None, args.scenario, args.keep, log,
                         args.repeat)
    except ValueError as e:
        print(f"cell bench faults: {e}", file=sys.stderr)
        return 2
    except (TimeoutError, RuntimeError, OSError) as e:  # the cell or the simulator did not come up
        print(f"cell bench faults: could not set up the cell: {e} (--keep keeps its log)", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(res))
    else:
        print_table(res)
    return 0 if res["passed"] else 1


def register_bench(bench_sub: argparse._SubParsersAction) -> None:
    b = bench_sub.add_parser("faults", help="inject faults into a running cell (live simulator): detection, "
                                            "recovery, workspace, database, clean exit")
    b.add_argument("--only", default="", help=f"comma-separated faults (default all: {','.join(fault_names())})")
    b.add_argument("--config", default="", help="cell.yaml to start from (default: the reference cell's)")
    b.add_argument("--scenario", default="paper-clean")
    b.add_argument("--repeat", type=int, default=2, help="inject each fault this many times (default 2)")
    b.add_argument("--keep", action="store_true", help="keep the work directory (config, cell.log, stats.db)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench)
