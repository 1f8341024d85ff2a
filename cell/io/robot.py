"""Robot driver: a TCP client for the reference robot protocol, on its own thread.

The scan never waits for the robot.  ``submit`` (write phase) only queues commands;
``snapshot`` (read phase) only copies the latest state.  The driver thread owns the one
connection (the reference server takes one client at a time, so polls and commands share
it): it sends queued commands one at a time (one request, one reply), polls the position
(``R:p``) at ``poll_hz`` and the power state (``R:i``) now and then, and reconnects with
exponential backoff when the connection breaks.

Timing on the wire: the server sleeps ``server_delay_s`` (10 ms) after every read before it
parses, so no reply comes sooner, and every poll holds the connection that long.  Polls and
commands alternate when both are due, so at the default 40 Hz polls take about 40 % of the
connection and moves the rest.  The server reads the location after its sleep, just before
it answers: the sample time is ``t_reply - (round trip - server_delay) / 2``, and the
snapshot says how old it is (``RobotIn.age_ns``).

The robot queues moves and runs them in order (a later move never replaces a running one;
only HALT cancels).  So the driver sends every move it accepted, in order, and never merges
them; HALT jumps the driver's queue and drops the moves still waiting there, as the robot
drops its own.  A full queue (``max_queue`` moves waiting) refuses the newest move.

Safety rules that hold whatever the caller asks:

* every move target is checked against the configured :class:`~cell.kin.workspace.Workspace`
  *in this thread, right before sending*; a refused target never reaches the socket, it is
  counted (``RobotIn.refused``) and named in ``last_error``.  Incremental moves (MI) are
  turned into absolute moves (MA) here, composed in the tool frame like the server does
  (:func:`cell.kin.pose.tool_step`) from the latest fresh position of a robot standing
  still, so the check sees the real target; an MI without such a position is refused;
* every request passes :func:`~cell.io.robot_protocol.check_request` before it is written:
  the malformed forms that stop the reference script cannot leave the driver.

Replies: ``<error|>`` is an ``error_reply``; ``command error`` (the server could not frame the
request, so did not run it) sends the request once more, then it is a ``command_error``; the
NUL reply (the server did not know the request) is a ``nul_reply``.  The stream is still in
step after all three, so the connection stays.  Malformed frames, timeouts and a closed peer
end the connection (a fresh one resynchronises the stream).

A HALT cannot interrupt a ``w1`` move already sent -- the server does not read while it
waits; use ``w0`` moves (and the ``moving`` flag) when a halt must be prompt, or construct
the driver with ``wait_on_wire=False``: w1 moves then go out as w0, later moves are held
back until the polls see the robot arrive (or stop), and only then is the move's ``seq``
acknowledged -- the w1 sequencing without a silent connection, so polls and HALT go on.

Health: OFFLINE (no connection), STALE (no position within ``stale_s``, except while a w1
move is legitimately in flight), ERROR (an error/malformed reply within ``error_hold_s``),
else OK.  Figures and times are integer ns from ``clock`` (default ``time.monotonic_ns``).
"""
from __future__ import annotations

import collections
import math
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from cell.core.image import Health, RobotCommand, RobotIn, RobotOp, add_refusal
from cell.core.robot_queue import MOVES as _MOVES
from cell.core.robot_queue import CommandQueue
from cell.io import robot_protocol as rp
from cell.kin.motion import DEFAULT_LIMITS, MotionLimits, move_time
from cell.kin.pose import tool_step
from cell.kin.workspace import Workspace

_NS = 1_000_000_000


def _what(reply: rp.Reply) -> str:
    return reply.message or ("error" if reply.kind == rp.KIND_REPLY else reply.kind.replace("_", " "))


class _Fault(Exception):
    """Internal: a named fault that ends the current connection."""

    def __init__(self, name: str, detail: str) -> None:
        super().__init__(f"{name}: {detail}")
        self.name = name


class UnsafeRequest(ValueError):
    """A request the reference server must never receive (see ``check_request``)."""


class RobotConnection:
    """One blocking TCP connection with strict framing; used by the driver thread and the tools."""

    def __init__(self, host: str, port: int, connect_timeout_s: float = 1.0) -> None:
        self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._reader = rp.FrameReader()
        self._frames: collections.deque[str | rp.Malformed] = collections.deque()

    def close(self) -> None:
        try:
            self._sock.close()
        except OSError:
            pass

    def request(self, text: str, timeout_s: float, clock: Callable[[], int] = time.monotonic_ns
                ) -> tuple[rp.Reply | rp.Malformed, int, int]:
        """Send one request, wait for one reply frame.  Returns (reply, t_sent_ns, t_reply_ns).

        Raises :class:`UnsafeRequest` (nothing is sent) for a request outside the safe forms,
        _Fault for timeouts and a closed peer (the connection is then unusable).
        """
        why = rp.check_request(text)
        if why is not None:
            raise UnsafeRequest(why)
        if self._frames:  # a reply nobody asked for: the stream is out of step
            stray = self._frames.popleft()
            raise _Fault(rp.FAULT_MALFORMED, f"unsolicited reply {str(stray)[:60]!r}")
        t0 = clock()
        deadline = t0 + int(timeout_s * _NS)
        try:
            self._sock.sendall(text.encode("ascii"))
            while not self._frames:
                left = (deadline - clock()) / _NS
                if left <= 0:
                    raise _Fault(rp.FAULT_TIMEOUT, f"no reply to {text} within {timeout_s:.3f} s")
                self._sock.settimeout(left)
                data = self._sock.recv(65536)
                if not data:
                    raise _Fault(rp.FAULT_DISCONNECTED, "peer closed the connection")
                self._frames.extend(self._reader.feed(data))
        except socket.timeout:
            raise _Fault(rp.FAULT_TIMEOUT, f"no reply to {text} within {timeout_s:.3f} s") from None
        except OSError as e:
            raise _Fault(rp.FAULT_DISCONNECTED, str(e)) from None
        t1 = clock()
        frame = self._frames.popleft()
        if isinstance(frame, rp.Malformed):
            return frame, t0, t1
        return rp.parse_reply(frame), t0, t1


@dataclass(slots=True)
class _State:
    connected: bool = False
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    r: float = 0.0
    t_ns: int = 0  # estimated time of the position sample; 0 = none yet on this connection
    have_pos: bool = False
    moving: bool = False
    powered: bool = False
    acked_seq: int = 0
    refused: int = 0
    errors: int = 0
    last_error: str = ""
    last_error_ns: int = -(10**18)
    refusals: tuple[tuple[int, str], ...] = ()  # RobotIn.refusals: which moves will not run
    w1_deadline_ns: int = 0  # > 0 while a w1 move is in flight
    awaiting: tuple[int, int] | None = None  # (seq, deadline_ns) of an emulated w1 move
    target: tuple[float, float, float, float] | None = None  # last accepted w0 target
    target_ack_ns: int = 0
    queue_end_ns: int = 0  # estimate: when the robot's own queue will have run out
    moved_ns: int = 0  # a move ended (w1 reply) here: samples before it do not show the robot now
    sent: int = 0
    retries: int = 0
    reconnects: int = 0


class RobotDriver:
    def __init__(self, host: str, port: int, workspace: Workspace, poll_hz: float = 40.0,
                 timeout_s: float = 0.5, clock: Callable[[], int] = time.monotonic_ns,
                 connect_timeout_s: float = 1.0, stale_s: float = 0.25, error_hold_s: float = 1.0,
                 backoff_min_s: float = 0.05, backoff_max_s: float = 2.0, info_period_s: float = 1.0,
                 limits: MotionLimits = DEFAULT_LIMITS, max_queue: int = 64,
                 wait_on_wire: bool = True, server_delay_s: float = 0.010) -> None:
        if not (poll_hz > 0 and timeout_s > 0 and stale_s > 0):
            raise ValueError("poll_hz, timeout_s and stale_s must be positive")
        if not 0 <= server_delay_s < timeout_s:
            raise ValueError("server_delay_s must be >= 0 and below timeout_s")
        self.host, self.port = host, port
        self.workspace = workspace
        self.poll_period_ns = int(_NS / poll_hz)
        self.timeout_s = timeout_s
        self.clock = clock
        self.connect_timeout_s = connect_timeout_s
        self.stale_ns = int(stale_s * _NS)
        self.error_hold_ns = int(error_hold_s * _NS)
        self.backoff_min_s, self.backoff_max_s = backoff_min_s, backoff_max_s
        self.info_period_ns = int(info_period_s * _NS)
        self.limits = limits
        self.server_delay_ns = int(server_delay_s * _NS)
        self.wait_on_wire = wait_on_wire
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._cq = CommandQueue(max_queue)
        self._queue = self._cq.q
        self._busy = False  # a queued command is being sent
        self._st = _State()
        self._thread: threading.Thread | None = None
        self._conn: RobotConnection | None = None

    # ---- scan side -------------------------------------------------------------------
    @property
    def thread(self) -> threading.Thread | None:
        return self._thread

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"robot@{self.host}:{self.port}",
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        conn = self._conn
        if conn is not None:
            conn.close()  # unblocks a thread waiting for a w1 reply
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def submit(self, cmds: Iterable[RobotCommand]) -> None:
        """Queue commands from the scan's output image; never blocks on the robot."""
        with self._lock:
            for c in self._cq.submit(cmds):
                self._st.refused += 1
                self._st.last_error = (f"{rp.FAULT_REFUSED}: seq {c.seq} {c.op.value}: queue full "
                                       f"({self._cq.max_moves} moves waiting)")
                self._st.refusals = add_refusal(self._st.refusals, c.seq, self._st.last_error)
        self._wake.set()

    def snapshot(self) -> RobotIn:
        now = self.clock()
        with self._lock:
            s = self._st
            in_w1 = s.w1_deadline_ns > 0 and now <= s.w1_deadline_ns
            if not s.connected:
                health = Health.OFFLINE
            elif now - s.last_error_ns < self.error_hold_ns:
                health = Health.ERROR
            elif not s.have_pos or (now - s.t_ns > self.stale_ns and not in_w1):
                health = Health.STALE
            else:
                health = Health.OK
            return RobotIn(x=s.x, y=s.y, z=s.z, r=s.r, t_ns=s.t_ns, moving=s.moving,
                           powered=s.powered, acked_seq=s.acked_seq, refused=s.refused,
                           errors=s.errors, last_error=s.last_error, health=health,
                           age_ns=now - s.t_ns if s.have_pos else -1, refusals=s.refusals)

    def pending(self) -> int:
        """Commands queued or being sent (for tests and tools)."""
        with self._lock:
            return len(self._queue) + (1 if self._busy else 0)

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {"sent": self._st.sent, "dropped": self._cq.dropped, "retries": self._st.retries,
                    "connects": self._st.reconnects, "refused": self._st.refused,
                    "errors": self._st.errors}

    # ---- driver thread ---------------------------------------------------------------
    def _fault(self, name: str, detail: str, count: bool = True, seq: int | None = None) -> None:
        """Name a fault in last_error; ``seq``: it means that move will not run."""
        with self._lock:
            if count:
                self._st.errors += 1
            self._st.last_error = f"{name}: {detail}"
            if seq is not None:
                self._st.refusals = add_refusal(self._st.refusals, seq, self._st.last_error)
            if name != rp.FAULT_REFUSED:
                self._st.last_error_ns = self.clock()

    def _run(self) -> None:
        backoff = self.backoff_min_s
        while not self._stop.is_set():
            try:
                self._conn = RobotConnection(self.host, self.port, self.connect_timeout_s)
            except OSError as e:
                with self._lock:
                    self._st.last_error = f"{rp.FAULT_CONNECT}: {e}"
                self._stop.wait(backoff)
                backoff = min(backoff * 2.0, self.backoff_max_s)
                continue
            backoff = self.backoff_min_s
            with self._lock:
                self._st.connected = True
                self._st.have_pos = False
                self._st.reconnects += 1
            try:
                self._serve(self._conn)
            except _Fault as f:
                if not self._stop.is_set():
                    self._fault(f.name, str(f).split(": ", 1)[1],
                                count=f.name != rp.FAULT_DISCONNECTED)
            finally:
                self._conn.close()
                self._conn = None
                with self._lock:
                    self._st.connected = False
                    self._st.w1_deadline_ns = 0
                    self._st.awaiting = None
                    self._st.moving = False
                    self._busy = False

    def _serve(self, conn: RobotConnection) -> None:
        self._read_info(conn)  # the power state first: a position alone does not make it OK
        next_poll = self.clock()
        next_info = next_poll + self.info_period_ns
        read_last = True
        while not self._stop.is_set():
            now = self.clock()
            with self._lock:
                head = self._queue[0] if self._queue else None
                if head is not None and self._st.awaiting is not None and head.op in _MOVES:
                    head = None  # an emulated w1 move runs: later moves wait, HALT/POWER do not
            # polls interleave with commands so a stream of moves cannot starve the position
            # (only a HALT goes before a due poll) ...
            # and a slow robot cannot starve the commands: after a read, one command goes
            may_read = head is None or (head.op is not RobotOp.HALT and not read_last)
            if head is not None and head.op is RobotOp.MOVE_REL and self._needs_sample():
                next_poll = min(next_poll, now)  # an MI is composed from a position taken after the last move
                may_read = True
            if may_read and now >= next_info:  # first: at 1 Hz it cannot starve the polls, they could starve it
                self._read_info(conn)
                next_info = now + self.info_period_ns
                read_last = True
                continue
            if may_read and now >= next_poll:
                self._poll(conn)
                next_poll = max(next_poll + self.poll_period_ns, now)
                read_last = True
                continue
            read_last = False
            if head is not None:
                with self._lock:
                    cmd = self._queue.popleft() if self._queue and self._queue[0] is head else None
                    self._busy = cmd is not None
                if cmd is not None:
                    try:
                        self._send_command(conn, cmd)
                    except _Fault:
                        raise
                    except Exception as e:  # a nonsense command must not kill the driver
                        with self._lock:
                            self._st.refused += 1
                        self._fault(rp.FAULT_REFUSED, f"bad command {str(cmd)[:80]}: {e!r}", count=False,
                                    seq=cmd.seq if cmd.op in _MOVES else None)
                    finally:
                        with self._lock:
                            self._busy = False
                continue
            self._wake.wait(max(0.0, (min(next_poll, next_info) - now) / _NS))
            self._wake.clear()

    def _request(self, conn: RobotConnection, text: str, timeout_s: float) -> tuple[rp.Reply, int, int]:
        for attempt in (0, 1):
            reply, t0, t1 = conn.request(text, timeout_s, self.clock)
            if isinstance(reply, rp.Malformed):
                # out of step with the server: a fresh connection resynchronises the stream
                raise _Fault(rp.FAULT_MALFORMED, f"{text} -> {reply}")
            if reply.kind != rp.KIND_COMMAND_ERROR or attempt:
                return reply, t0, t1
            with self._lock:  # the server did not run it: once more
                self._st.retries += 1
        raise AssertionError("unreachable")

    def _poll(self, conn: RobotConnection) -> None:
        reply, t0, t1 = self._request(conn, rp.READ_POSITION, self.timeout_s)
        if not reply.ok:  # answered, in step: a named fault, and the next poll tries again
            self._fault(reply.fault, f"R:p -> {_what(reply)}")
            return
        pos = rp.parse_position(reply)
        if isinstance(pos, rp.Malformed):
            self._fault(rp.FAULT_MALFORMED, f"R:p -> {pos}")
            return
        # the server samples after its sleep, just before it answers
        sample = t1 - max(0, t1 - t0 - self.server_delay_ns) // 2
        with self._lock:
            s = self._st
            prev = (s.x, s.y, s.z) if s.have_pos and s.t_ns >= s.moved_ns else None
            s.x, s.y, s.z, s.r = pos.x, pos.y, pos.z, pos.r
            s.t_ns, s.have_pos = sample, True
            # 0.5 mm between polls is above the ±0.1 mm/axis noise of a standing robot
            changed = prev is not None and math.dist(prev, (pos.x, pos.y, pos.z)) > 0.5
            pending = False
            if s.target is not None:
                tx, ty, tz, _ = s.target
                far = math.dist((pos.x, pos.y, pos.z), (tx, ty, tz)) > 1.0
                young = sample - s.target_ack_ns < 100_000_000  # the move may not have started yet
                pending = far and (changed or young)
                if not pending:
                    s.target = None
            s.moving = s.w1_deadline_ns > 0 or changed or pending
            if not s.moving:
                s.queue_end_ns = 0
            late = None
            if s.awaiting is not None:
                seq, deadline = s.awaiting
                if s.target is None and not s.moving:  # arrived, or stopped (halt / power off)
                    s.awaiting = None
                    s.acked_seq = max(s.acked_seq, seq)
                elif sample > deadline:
                    s.awaiting, s.target, late = None, None, seq
        if late is not None:
            self._fault(rp.FAULT_TIMEOUT, f"seq {late}: move not finished in time")

    def _read_info(self, conn: RobotConnection) -> None:
        reply, _, _ = self._request(conn, rp.READ_INFO, self.timeout_s)
        if not reply.ok:
            self._fault(reply.fault, f"R:i -> {_what(reply)}")
            return
        info = rp.parse_info(reply)
        if isinstance(info, rp.Malformed):
            self._fault(rp.FAULT_MALFORMED, f"R:i -> {info}")
            return
        if info.power is not None:
            with self._lock:
                self._st.powered = bool(info.power)

    def _needs_sample(self) -> bool:
        with self._lock:
            s = self._st
            return s.connected and (not s.have_pos or s.t_ns < s.moved_ns)

    def _absolute(self, cmd: RobotCommand) -> tuple[tuple[float, float, float, float] | None, str]:
        """The absolute target a move command asks for, or (None, reason)."""
        if cmd.op is RobotOp.MOVE:
            return (cmd.x, cmd.y, cmd.z, cmd.r), ""
        with self._lock:
            s = self._st
            fresh = s.have_pos and self.clock() - s.t_ns <= self.stale_ns and s.t_ns >= s.moved_ns
            still = not s.moving and s.w1_deadline_ns == 0 and s.awaiting is None
            base = (s.x, s.y, s.z, s.r)
        if not (fresh and still):
            return None, "MI needs a fresh position of a robot standing still"
        for v in (cmd.x, cmd.y, cmd.z, cmd.r):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
                return None, f"MI step is not a finite number ({str(v)[:40]!r})"
        return tool_step(base, (cmd.x, cmd.y, cmd.z, cmd.r)), ""

    def _send_command(self, conn: RobotConnection, cmd: RobotCommand) -> None:
        timeout = self.timeout_s
        target = None
        est = 0.0
        if cmd.op in _MOVES:
            target, why = self._absolute(cmd)
            if target is not None:
                # check exactly what goes on the wire (the format keeps 4 decimals)
                why = self.workspace.check(*target) or ""
                if not why:
                    target = tuple(round(float(v), 4) for v in target)  # type: ignore[assignment]
                    why = self.workspace.check(*target) or ""
            if target is None or why:
                with self._lock:
                    self._st.refused += 1
                self._fault(rp.FAULT_REFUSED, f"seq {cmd.seq} {cmd.op.value}: {why}", count=False, seq=cmd.seq)
                return
            emulate = cmd.wait and not self.wait_on_wire
            text = rp.format_move("MA", *target, f=cmd.speed_pct, a=cmd.accel_pct,
                                  d=cmd.decel_pct, s=cmd.scurve, straight=cmd.straight,
                                  wait=cmd.wait and not emulate)
            now = self.clock()
            with self._lock:
                s = self._st
                # the move starts where the robot's queue ends: the last target still ahead
                start = s.target or ((s.x, s.y, s.z, s.r) if s.have_pos else None)
                ahead = max(0, s.queue_end_ns - now) / _NS
            lim = self.limits.scaled(cmd.speed_pct, cmd.accel_pct, cmd.decel_pct, cmd.scurve > 0)
            est = move_time(start, target, lim) if start is not None else 5.0
            if cmd.wait:
                timeout = self.timeout_s + 2.0 * (ahead + est) + 0.5
                if emulate:
                    w1_deadline = now + int(timeout * _NS)
                    timeout = self.timeout_s
                else:
                    with self._lock:
                        self._st.w1_deadline_ns = now + int(timeout * _NS)
                        self._st.moving = True
        else:
            text = rp.format_request(cmd)
        try:
            reply, _, t1 = self._request(conn, text, timeout)
        finally:
            with self._lock:
                self._st.w1_deadline_ns = 0
        with self._lock:
            s = self._st
            s.sent += 1
            emulated = target is not None and cmd.wait and not self.wait_on_wire and reply.ok
            if not emulated:  # an emulated w1 move is acknowledged when the polls see it done
                s.acked_seq = max(s.acked_seq, cmd.seq)
            if cmd.op is RobotOp.HALT:
                s.target, s.queue_end_ns = None, 0  # still 'moving' while it brakes: the polls show it
            elif target is not None and cmd.wait and not emulated:
                s.target, s.moving, s.queue_end_ns, s.moved_ns = None, False, 0, t1
            elif target is not None and reply.ok:
                s.target, s.target_ack_ns, s.moving = target, t1, True
                s.queue_end_ns = max(s.queue_end_ns, t1) + int(est * _NS)
                if emulated:
                    s.awaiting = (cmd.seq, w1_deadline)
            if cmd.op is RobotOp.POWER and reply.ok:
                s.powered = cmd.on
        if not reply.ok:
            self._fault(reply.fault, f"seq {cmd.seq} {text} -> {_what(reply)}",
                        seq=cmd.seq if target is not None else None)
