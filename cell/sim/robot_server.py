"""TCP server speaking the reference robot protocol, backed by a :class:`RobotModel`.

Behaves like the reference ACE server program: one client at a time (a second connection
waits in the backlog until the first goes), requests split on ``<``, one reply per request,
``MA``/``MI`` with ``x y z r`` (missing = 0), ``f a d s l`` persisting, ``w`` reset to 1 on
every command (``w1`` replies when the move is done), ``R:p``, ``R:i``, ``HALT``, ``POWER``,
``CONTROLLER``.  A refused move answers ``<error|>`` like the reference; a request we cannot
parse answers ``<error|...>`` (the reference would fail in its own way).

Clock: with ``realtime=True`` (default) the server advances the model to
``time.monotonic_ns()`` before every request and while a ``w1`` move runs.  With
``realtime=False`` something else (a lockstep world simulator) advances the model and the
server only waits for it.

Fault injection for tests: ``mute`` (read requests, never answer), ``garbage`` (answer with
the given bytes instead of a reply), ``delay_s`` (answer late).  ``stop()`` closes the
listener and the client (a killed peer); ``start()`` again binds the same port.
"""
from __future__ import annotations

import socket
import threading
import time

from cell.sim.robot_model import RobotModel

_NS = 1_000_000_000


class RobotServer:
    def __init__(self, model: RobotModel, host: str = "127.0.0.1", port: int = 0,
                 realtime: bool = True, reply_delay_s: float = 0.0) -> None:
        self.model = model
        self.host = host
        self.port = port
        self.realtime = realtime
        self.delay_s = reply_delay_s
        self.mute = False
        self.garbage: bytes | None = None
        self.requests = 0
        self._lsock: socket.socket | None = None
        self._client: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # ---- lifecycle -------------------------------------------------------------------
    def start(self) -> int:
        """Bind and serve in a thread; returns the bound port (the same one on a restart)."""
        if self._thread is not None:
            return self.port
        ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind((self.host, self.port))
        ls.listen(4)
        ls.settimeout(0.1)
        self.port = ls.getsockname()[1]
        self._lsock = ls
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name=f"robot-sim:{self.port}", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        self._stop.set()
        for s in (self._client, self._lsock):
            if s is not None:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
        if self._thread is not None:
            self._thread.join(2.0)
        self._thread = None
        self._lsock = self._client = None

    def __enter__(self) -> "RobotServer":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- serving ---------------------------------------------------------------------
    def _tick(self) -> None:
        if self.realtime:
            self.model.advance(time.monotonic_ns())

    def _serve(self) -> None:
        assert self._lsock is not None
        while not self._stop.is_set():
            try:
                c, _ = self._lsock.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c.settimeout(0.2)
            self._client = c
            try:
                self._talk(c)
            except OSError:
                pass
            finally:
                c.close()
                self._client = None

    def _talk(self, c: socket.socket) -> None:
        buf = ""
        while not self._stop.is_set():
            try:
                data = c.recv(4096)
            except socket.timeout:
                self._tick()
                continue
            if not data:
                return
            buf += data.decode("ascii", "replace")
            # like the reference: each '<' starts a request that must end with '>'
            while "<" in buf:
                start = buf.index("<")
                end = buf.find(">", start)
                if end < 0:
                    buf = buf[start:]
                    if len(buf) > 4096:
                        buf = ""
                    break
                req, buf = buf[start + 1:end], buf[end + 1:]
                reply = self.handle(req)
                self.requests += 1
                if self.mute:
                    continue
                if self.delay_s > 0:
                    self._stop.wait(self.delay_s)
                c.sendall(self.garbage if self.garbage is not None else reply.encode("ascii"))
            else:
                buf = ""

    def handle(self, req: str) -> str:
        """One request body (between < and >) → the reply frame."""
        self._tick()
        cmd, sep, arg = req.partition(":")
        if not sep:
            return "<command error>"
        m = self.model
        try:
            if cmd == "R":
                if arg.startswith("p"):
                    x, y, z, r = m.reported_pose()
                    return f"<ok|Position: {x:.3f} {y:.3f} {z:.3f} {r:.3f} 0.000 0.000>"
                if arg.startswith("i"):
                    return "<ok|" + "".join(f",{k}: {v}" for k, v in m.info()) + ">"
                return "<error|unknown read>"
            if cmd == "HALT":
                m.halt()
                return "<ok|>"
            if cmd in ("POWER", "CONTROLLER"):
                on = int(arg) != 0
                (m.set_power if cmd == "POWER" else m.set_controller)(on)
                return "<ok|>"
            if cmd in ("MA", "MI"):
                return self._move(cmd == "MI", arg)
        except ValueError as e:
            return f"<error|bad parameter: {e}>"
        return "<error|unknown command>"

    def _move(self, incremental: bool, arg: str) -> str:
        m = self.model
        target = {"x": 0.0, "y": 0.0, "z": 0.0, "r": 0.0}
        need_move, wait = False, True
        cfg: dict[str, object] = {}
        for p in arg.split(","):
            if not p:
                raise ValueError("empty parameter")
            k, v = p[0], float(p[1:])
            if k in target:
                target[k] = v
                need_move = True
            elif k == "f":
                cfg["speed"] = int(v)
            elif k == "a":
                cfg["accel"] = int(v)
            elif k == "d":
                cfg["decel"] = int(v)
            elif k == "s":
                cfg["scurve"] = max(min(int(v), 8), -1)
            elif k == "l":
                cfg["straight"] = int(v) != 0
            elif k == "w":
                wait = int(v) != 0
            else:
                raise ValueError(f"unknown parameter {k!r}")
        m.configure(**cfg)  # type: ignore[arg-type]
        if not need_move:
            return "<ok|>"
        res = m.move(target["x"], target["y"], target["z"], target["r"], incremental)
        if not res.ok:
            return "<error|>"  # the reference answers an empty error
        if wait:
            self._wait_done()
        return "<ok|>"

    def _wait_done(self) -> None:
        m = self.model
        while not self._stop.is_set():
            if self.realtime:
                self._tick()
                done = m.done_at_ns()
                if done is None:
                    return
                left = (done - time.monotonic_ns()) / _NS
                self._stop.wait(min(max(left, 0.0), 0.01) + 1e-4)
            elif m.wait_idle(0.05):
                return


def main(argv: list[str] | None = None) -> int:
    """``python -m cell.sim.robot_server``: serve a simulated robot until interrupted."""
    import argparse
    import json
    import sys

    from cell.sim.robot_model import RobotModelParams

    ap = argparse.ArgumentParser(prog="robot-sim", description="simulated Delta robot (reference protocol)")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=43000, help="0 = any free port")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help='print {"robot": "host:port"} first')
    a = ap.parse_args(argv)
    srv = RobotServer(RobotModel(RobotModelParams(seed=a.seed), t0_ns=time.monotonic_ns()),
                      a.host, a.port)
    port = srv.start()
    if a.json:
        print(json.dumps({"robot": f"{a.host}:{port}"}), flush=True)
    else:
        print(f"simulated robot listening on {a.host}:{port}", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        srv.stop()
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
