"""Control API of the running cell: newline-delimited JSON over a Unix socket.

One request per line, one reply per line, in order, per connection::

    {"id": 1, "cmd": "status", "args": {}}
    {"id": 1, "ok": true, "result": {...}}
    {"id": 1, "ok": false, "error": "a message that says what to do"}

The server runs an asyncio loop in its own thread and calls the handler in a small thread
pool, so neither a slow handler nor a slow client can block the scan or other clients.
Commands that change the cell (start, stop, reset, jog, home, calibrate) are turned into
:class:`cell.core.image.Command` values and handed to ``handler.submit``; the cell feeds them to
``step`` through the input image, so they are recorded and replayed like any other input.
Their reply waits (in the loop, not a thread) for step's answer, an event naming the command's
seq: ``ok`` with what it did, or an error saying why not.  A jog move is answered once the
robot driver has sent it or refused it (``RobotIn.refusals``).

Limits, each answered by an error reply that names it (the connection stays): a line of at
most MAX_LINE bytes, MAX_DEPTH levels of nesting, MAX_NUMBER_CHARS per number literal.  A
connection with no request for IDLE_TIMEOUT_S is closed, saying why.  Beyond MAX_CLIENTS, the
connection idle longest (EVICT_IDLE_S or more) makes room for a new one; failing that, one of
RESERVED_CLIENTS slots takes a local process that holds no other connection (the operator's
`cell stop`), with a short idle timeout so nobody can sit on it.

An optional TCP listener (127.0.0.1 only, for a local display) requires every request to
carry ``"token"`` equal to the contents of a token file.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import enum
import collections
import hmac
import itertools
import json
import math
import os
import re
import secrets
import socket
import stat
import struct
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Protocol, Sequence

from cell.core.log import get_logger
from cell.core.image import JOG_AXES, JOG_VALUES, Command, CommandKind, Health, JogAction, JogRequest
from cell.service.status import CellStatus, Refusal, cell_status

if TYPE_CHECKING:  # the clients import this module: keep it light
    from cell.config.loader import Config
    from cell.engine.runtime import CellRuntime

DEFAULT_SOCKET = "/run/cell/cell.sock"
MAX_LINE = 64 * 1024  # bytes; a status request is ~60 bytes, nothing legitimate comes close
MAX_CLIENTS = 32
RESERVED_CLIENTS = 2  # beyond MAX_CLIENTS, for a `cell stop` / `cell status` when the rest are busy
IDLE_TIMEOUT_S = 60.0  # a connection with no request for this long is closed
RESERVED_IDLE_S = 2.0  # ... in a reserved slot: the operator's commands ask at once
EVICT_IDLE_S = 5.0  # when all slots are taken, a connection idle this long makes room
OUTCOME_TIMEOUT_S = 5.0  # how long a command's reply waits for step to accept or refuse it
MAX_DEPTH = 8  # JSON nesting; a request is two deep (the request, its args)
MAX_NUMBER_CHARS = 40  # an int or float literal; any float's repr takes at most 24
MAX_ID_CHARS = 128
_UNIX_PATH_MAX = 107  # sun_path is 108 bytes including the terminating NUL

COMMANDS = ("status", "start", "stop", "reset", "jog", "calibrate", "recipes_reload",
            "recipes_check", "stats")
CALIBRATE_ACTIONS = ("begin", "next", "abort", "capture", "touch")
TOUCH_MARKERS = 4  # the board has four corner markers
_TOP_KEYS = frozenset({"id", "cmd", "args", "token"})


class ApiError(Exception):
    """Raised by a handler to refuse a request; the message goes to the client verbatim."""


class ApiStartError(Exception):
    """The server could not start (socket in use, bad path, missing token file)."""


class CellHandler(Protocol):
    """What the running cell provides to the API.  Every method returns a JSON-able dict.

    Methods are called from the API's worker threads, never from the scan thread; they must
    only read published snapshots or enqueue work for the scan.  Raise :class:`ApiError`
    with an operator-facing message to refuse (e.g. "jog refused: the cell is running").
    """

    def status(self) -> dict[str, Any]:
        """Snapshot of the cell: ``cell.service.status.CellStatus.as_dict()``."""
        ...

    def stats(self) -> dict[str, Any]:
        """Per-category sorting statistics."""
        ...

    def submit(self, cmd: Command) -> dict[str, Any]:
        """Queue a command for the next scan's input image (start/stop/reset/jog/home/calibrate);
        returns at once with its ``seq``."""
        ...

    # Optional: ``watch(seq, deliver) -> unwatch`` calls ``deliver(Answer)`` from any thread once
    # step has accepted or refused command ``seq``; the API then replies with that answer
    # (without it, a command's reply says "queued").

    def recipes_check(self) -> dict[str, Any]:
        """Validate the recipe files on disk without applying them."""
        ...

    def recipes_reload(self, seq: int) -> dict[str, Any]:
        """Validate the recipe files and, if valid, apply them at the next pick boundary."""
        ...


@dataclass(frozen=True)
class JogLimits:
    """Largest single jog step the API accepts; the workspace itself is the cell's check."""

    max_mm: float = 100.0
    max_deg: float = 180.0


@dataclass(frozen=True)
class Request:
    id: int | str | None
    cmd: str
    args: Mapping[str, Any]


class RequestError(Exception):
    def __init__(self, req_id: int | str | None, message: str):
        super().__init__(message)
        self.req_id = req_id


class RequestRejected(RequestError):
    """A line refused before it is parsed into a request (too deep, a number too long);
    ``name`` is the short name the log gets."""

    def __init__(self, name: str, message: str):
        super().__init__(None, message)
        self.name = name


# ---------------------------------------------------------------- decoding a line

_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"')  # a JSON string (brackets in it do not nest)
_NOT_BRACKET = re.compile(r"[^\[\]{}]+")
_NESTING = {"[": 1, "{": 1, "]": -1, "}": -1}


def _too_deep(text: str, limit: int) -> bool:
    bare = _STRING.sub("", text)
    if bare.count("[") + bare.count("{") <= limit:  # the common case, at C speed
        return False
    brackets = _NOT_BRACKET.sub("", bare)
    return max(itertools.accumulate(map(_NESTING.__getitem__, brackets)), default=0) > limit


def _number(convert: Callable[[str], Any]) -> Callable[[str], Any]:
    def parse(literal: str) -> Any:
        if len(literal) > MAX_NUMBER_CHARS:
            raise RequestRejected("number_too_long", f"number too long: a literal of {len(literal)} "
                                  f"characters (at most {MAX_NUMBER_CHARS}); send ids and values "
                                  "as short numbers")
        return convert(literal)
    return parse


_DECODER = json.JSONDecoder(parse_int=_number(int), parse_float=_number(float))


def decode_line(line: bytes) -> Any:
    """One request line → its JSON value, within the limits: at most MAX_DEPTH levels of
    nesting and MAX_NUMBER_CHARS per number (json itself would recurse until RecursionError,
    and int() refuses 4300+ digits with a ValueError).  Raises RequestError."""
    try:
        text = line.decode("utf-8")  # explicit: json would guess UTF-16/32
    except UnicodeDecodeError:
        raise RequestError(None, "request is not UTF-8 text; send one JSON object per line") from None
    if _too_deep(text, MAX_DEPTH):
        raise RequestRejected("too_deep", f"request nested too deeply (more than {MAX_DEPTH} levels of "
                              "[ ] or { }); a request is one object with an args object")
    try:
        return _DECODER.decode(text)
    except json.JSONDecodeError as e:
        raise RequestError(None, f"malformed JSON (column {e.colno}: {e.msg}); send one JSON "
                                 'object per line, e.g. {"id": 1, "cmd": "status"}') from None
    except RecursionError:  # cannot happen within MAX_DEPTH; never let it reach the loop
        raise RequestRejected("too_deep", "request nested too deeply") from None


# ---------------------------------------------------------------- request validation

def _bad(req_id: Any, message: str) -> RequestError:
    return RequestError(req_id, message)


def _expect_keys(req_id: Any, cmd: str, args: Mapping[str, Any], allowed: Sequence[str]) -> None:
    extra = sorted(set(args) - set(allowed))
    if extra:
        hint = f"it takes {', '.join(allowed)}" if allowed else "it takes no arguments"
        raise _bad(req_id, f"'{cmd}' does not take argument(s) {', '.join(extra)}; {hint}")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def parse_request(obj: Any) -> Request:
    """Check the envelope of a decoded request; raises RequestError with a helpful message."""
    if not isinstance(obj, dict):
        raise _bad(None, 'a request must be a JSON object, e.g. {"id": 1, "cmd": "status"}')
    req_id = obj.get("id")
    if req_id is not None and (isinstance(req_id, bool) or not isinstance(req_id, (int, str))):
        raise _bad(None, '"id" must be an integer or a string')
    if isinstance(req_id, str) and len(req_id) > MAX_ID_CHARS:
        raise _bad(None, f'"id" is a string of {len(req_id)} characters; at most {MAX_ID_CHARS}')
    unknown = sorted(set(obj) - _TOP_KEYS)
    if unknown:
        raise _bad(req_id, f"unknown request field(s) {', '.join(unknown)}; "
                           "a request has id, cmd and args")
    cmd = obj.get("cmd")
    if not isinstance(cmd, str):
        raise _bad(req_id, f'missing "cmd"; one of: {", ".join(COMMANDS)}')
    if cmd not in COMMANDS:
        raise _bad(req_id, f"unknown command '{cmd[:40]}'; one of: {', '.join(COMMANDS)}")
    args = obj.get("args", {})
    if args is None:
        args = {}
    if not isinstance(args, dict):
        raise _bad(req_id, '"args" must be a JSON object')
    return Request(req_id, cmd, args)


def jog_command(args: Mapping[str, Any], seq: int = 0, limits: JogLimits = JogLimits(),
                req_id: Any = None) -> Command:
    """Validate jog arguments into the scan Command that carries them (a JogRequest; home is
    ``CommandKind.HOME``).  The controller executes the request as it is, so this is the one
    place a jog is checked field by field."""
    keys = set(args)
    usage = ("jog takes one of: {axis: x|y|z|r, delta: <mm or degrees>}, "
             "{belt: forward|reverse|stop}, {gripper: open|close}, {valve: on|off}, {home: true}; "
             "a robot's move, gripper or valve also takes {robot: N} (1 = the first along the line)")
    robot = 0
    if "robot" in keys and keys != {"robot"}:
        n = args["robot"]
        if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= 8:
            raise _bad(req_id, "jog robot must be the robot's number along the line, 1..8")
        robot = n - 1
        keys = keys - {"robot"}
        if keys & {"belt", "home"}:
            raise _bad(req_id, "jog robot goes with a move, the gripper or the valve (the belt is the line's; "
                               "home is the first robot's)")
    if keys == {"axis", "delta"}:
        axis, delta = args["axis"], args["delta"]
        if axis not in JOG_AXES:
            raise _bad(req_id, f"jog axis must be one of x, y, z, r (got {str(axis)[:20]!r})")
        if not _is_number(delta) or not math.isfinite(delta):
            raise _bad(req_id, "jog delta must be a finite number (mm for x/y/z, degrees for r)")
        limit, unit = (limits.max_deg, "°") if axis == "r" else (limits.max_mm, " mm")
        if delta == 0 or abs(delta) > limit:
            raise _bad(req_id, f"jog delta on {axis} must be non-zero and at most {limit:g}{unit} "
                               "per step; jog several times for longer moves")
        return Command(CommandKind.JOG, "", seq, JogRequest(JogAction.MOVE, axis=axis, delta=float(delta),
                                                            robot=robot))
    for action, choices in JOG_VALUES.items():
        key = action.value
        if keys == {key}:
            value = args[key]
            if isinstance(value, bool) and action is JogAction.VALVE:
                value = "on" if value else "off"
            if value not in choices:
                raise _bad(req_id, f"jog {key} must be one of {', '.join(choices)}")
            return Command(CommandKind.JOG, "", seq, JogRequest(action, value=value, robot=robot))
    if keys == {"home"}:
        if args["home"] is not True:
            raise _bad(req_id, "jog home takes {home: true}")
        return Command(CommandKind.HOME, "", seq)
    raise _bad(req_id, usage)


def calibrate_command(args: Mapping[str, Any], seq: int = 0, req_id: Any = None) -> Command:
    """Validate calibrate arguments: {action: begin|next|abort|capture} or {action: touch, n}."""
    action = args.get("action")
    if action not in CALIBRATE_ACTIONS:
        raise _bad(req_id, f"calibrate action must be one of {', '.join(CALIBRATE_ACTIONS)}")
    if action == "touch":
        _expect_keys(req_id, "calibrate", args, ("action", "n"))
        n = args.get("n")
        if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= TOUCH_MARKERS:
            raise _bad(req_id, f"calibrate touch needs n, the marker number 1..{TOUCH_MARKERS}")
        return Command(CommandKind.CALIBRATE, f"touch:{n}", seq)
    _expect_keys(req_id, "calibrate", args, ("action",))
    return Command(CommandKind.CALIBRATE, action, seq)


def build_call(req: Request, seq: int, limits: JogLimits = JogLimits()
               ) -> Callable[[CellHandler], Any]:
    """Validate a request's arguments and return the handler call that serves it."""
    cmd, args, rid = req.cmd, req.args, req.id
    simple = {"start": CommandKind.START, "stop": CommandKind.STOP, "reset": CommandKind.RESET}
    if cmd == "jog":
        command = jog_command(args, seq, limits, rid)
        return lambda h: h.submit(command)
    if cmd == "calibrate":
        command = calibrate_command(args, seq, rid)
        return lambda h: h.submit(command)
    _expect_keys(rid, cmd, args, ())
    if cmd in simple:
        command = Command(simple[cmd], "", seq)
        return lambda h: h.submit(command)
    if cmd == "status":
        return lambda h: h.status()
    if cmd == "stats":
        return lambda h: h.stats()
    if cmd == "recipes_check":
        return lambda h: h.recipes_check()
    if cmd == "recipes_reload":
        return lambda h: h.recipes_reload(seq)
    raise _bad(rid, f"unknown command '{cmd}'")  # unreachable: parse_request checked it


# ---------------------------------------------------------------- replies

def to_jsonable(value: Any) -> Any:
    """json.dumps default: dataclasses, enums (by name, lower case), tuples, sets, paths."""
    if isinstance(value, enum.Enum):
        return value.name.lower() if isinstance(value, enum.IntEnum) else value.value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


# ---------------------------------------------------------------- the server

def _bind_unix(path: Path) -> tuple[socket.socket, int]:
    """Bind a listening socket at ``path`` with mode 0660; returns (socket, inode).

    It is bound under a temporary name, chmod-ed, then renamed into place, so there is no
    moment in which the socket exists with looser permissions (os.umask is process-wide,
    so it cannot be used from a thread).
    """
    if len(os.fsencode(str(path))) > _UNIX_PATH_MAX - 12:
        raise ApiStartError(f"socket path {path} is too long for a Unix socket "
                            f"(limit about {_UNIX_PATH_MAX - 12} bytes); choose a shorter path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ApiStartError(f"cannot create the socket directory {path.parent}: {e.strerror}; "
                            "create it or set the api socket path in the configuration") from e
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    if st is not None:
        if not stat.S_ISSOCK(st.st_mode):
            raise ApiStartError(f"{path} exists and is not a socket; remove it or choose "
                                "another socket path")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(1.0)
        try:
            probe.connect(str(path))
        except OSError:
            os.unlink(path)  # nobody listening: a stale socket from a crashed run
        else:
            raise ApiStartError(f"another process is already listening on {path}; is the cell "
                                "already running? (`systemctl status cell`)")
        finally:
            probe.close()
    tmp = path.parent / f".{os.getpid()}.{secrets.token_hex(3)}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.bind(str(tmp))
        os.chmod(tmp, 0o660)
        os.rename(tmp, path)
        sock.listen(64)
        sock.setblocking(False)
    except OSError as e:
        sock.close()
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise ApiStartError(f"cannot listen on {path}: {e.strerror}") from e
    return sock, os.lstat(path).st_ino


def read_token(token_file: Path | str) -> str:
    """The shared secret for the TCP listener; refuses empty or unreadable files."""
    p = Path(token_file)
    try:
        token = p.read_text(encoding="utf-8").strip()
    except OSError as e:
        raise ApiStartError(f"cannot read the API token file {p}: {e.strerror}; create it with "
                            f"`head -c 24 /dev/urandom | base64 > {p}` (mode 0640)") from e
    if len(token) < 8:
        raise ApiStartError(f"the API token file {p} is empty or shorter than 8 characters; "
                            f"fill it with `head -c 24 /dev/urandom | base64 > {p}`")
    return token


@dataclass(frozen=True)
class Answer:
    """Step's answer to one command: a ``command.accepted`` or ``<what>.refused`` event."""

    seq: int
    ok: bool
    text: str  # what happened, or why not


ANSWERED = ("start", "stop", "reset", "jog", "calibrate")  # their replies wait for step's Answer
ANSWERS_KEPT = 256


@dataclass(eq=False)
class _Conn:
    """One API connection, as the slot keeper sees it."""

    task: asyncio.Task[None]
    tcp: bool
    pid: int | None  # the peer process (SO_PEERCRED); None over TCP
    reserved: bool = False
    last_request: float = 0.0  # loop time the latest request ended (or the connection began)
    busy: bool = False  # a request is being served
    farewell: str = ""  # why the server closes it: its last reply


def _peer_pid(writer: asyncio.StreamWriter) -> int | None:
    sock = writer.get_extra_info("socket")
    opt = getattr(socket, "SO_PEERCRED", None)
    if sock is None or opt is None:
        return None
    try:
        pid, _uid, _gid = struct.unpack("3i", sock.getsockopt(socket.SOL_SOCKET, opt, struct.calcsize("3i")))
    except (OSError, struct.error):
        return None
    return pid


class ApiServer:
    """The control API listener; ``start()`` returns once it accepts connections."""

    def __init__(self, socket_path: Path | str, handler: CellHandler, *,
                 tcp_port: int | None = None, token_file: Path | str | None = None,
                 max_line: int = MAX_LINE, max_clients: int = MAX_CLIENTS,
                 reserved: int = RESERVED_CLIENTS, idle_timeout: float = IDLE_TIMEOUT_S,
                 reserved_idle: float = RESERVED_IDLE_S, evict_idle: float = EVICT_IDLE_S,
                 call_timeout: float = 10.0, outcome_timeout: float = OUTCOME_TIMEOUT_S,
                 jog_limits: JogLimits = JogLimits(),
                 watch: Path | str | None = None, watch_interval: float = 2.0):
        if tcp_port is not None and token_file is None:
            raise ApiStartError("the TCP API listener needs a token file (api.token_file)")
        self.socket_path = Path(socket_path)
        self.handler = handler
        self.tcp_port = tcp_port  # the bound port after start() (useful with 0)
        self.token_file = Path(token_file) if token_file is not None else None
        self.max_line = max_line
        self.max_clients = max_clients
        self.reserved = reserved
        self.idle_timeout = idle_timeout
        self.reserved_idle = reserved_idle
        self.evict_idle = evict_idle
        self.call_timeout = call_timeout
        self.outcome_timeout = outcome_timeout
        self.jog_limits = jog_limits
        self._token = b""
        self._seq = 0
        self._clients: dict[asyncio.Task[None], _Conn] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop_event: asyncio.Event | None = None
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._inode = 0
        self._failure: BaseException | None = None
        self.watch = Path(watch) if watch is not None else None  # recipes folder to watch
        self.watch_interval = watch_interval
        self.log = get_logger()
        self.last_reload: dict[str, Any] | None = None  # outcome of the last automatic reload
        self._reloading = False
        self._watch_start: tuple[tuple[str, int, int], ...] = ()

    # -- lifecycle ------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("ApiServer already started")
        tcp_sock: socket.socket | None = None
        if self.tcp_port is not None:
            assert self.token_file is not None
            self._token = read_token(self.token_file).encode()
            tcp_sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            tcp_sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                tcp_sock.bind(("127.0.0.1", self.tcp_port))  # loopback only, by design
            except OSError as e:
                tcp_sock.close()
                raise ApiStartError(f"cannot listen on 127.0.0.1:{self.tcp_port}: "
                                    f"{e.strerror}; choose another api.tcp_port") from e
            tcp_sock.listen(16)
            tcp_sock.setblocking(False)
            self.tcp_port = tcp_sock.getsockname()[1]
        try:
            unix_sock, self._inode = _bind_unix(self.socket_path)
        except BaseException:
            if tcp_sock is not None:
                tcp_sock.close()
            raise
        self._watch_start = self._signature() if self.watch is not None else ()
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=4,
                                                           thread_name_prefix="cell-api-call")
        ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(unix_sock, tcp_sock, ready),
                                        name="cell-api", daemon=True)
        self._thread.start()
        ready.wait()
        if self._failure is not None:
            self._thread.join()
            self._thread = None
            self._remove_socket_file()
            raise ApiStartError(f"the API server failed to start: {self._failure}")

    def stop(self, timeout: float = 5.0) -> None:
        """Close the listeners and all connections; removes the socket file."""
        thread, loop = self._thread, self._loop
        if thread is None or loop is None:
            return
        if self._stop_event is not None:
            loop.call_soon_threadsafe(self._stop_event.set)
        thread.join(timeout)
        self._thread = None
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        self._remove_socket_file()

    def __enter__(self) -> "ApiServer":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _remove_socket_file(self) -> None:
        # only if it is still ours: a new cell may already have bound the path
        try:
            if os.lstat(self.socket_path).st_ino == self._inode:
                os.unlink(self.socket_path)
        except OSError:
            pass

    # -- loop thread ------------------------------------------------------------
    def _run(self, unix_sock: socket.socket, tcp_sock: socket.socket | None,
             ready: threading.Event) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main(unix_sock, tcp_sock, ready))
        except BaseException as e:  # never let the thread die silently
            self._failure = e
            self.log.exception("api.loop_failed", error=str(e))
        finally:
            ready.set()
            loop.close()

    async def _main(self, unix_sock: socket.socket, tcp_sock: socket.socket | None,
                    ready: threading.Event) -> None:
        self._stop_event = asyncio.Event()
        servers = [await asyncio.start_unix_server(
            lambda r, w: self._client(r, w, tcp=False), sock=unix_sock)]
        if tcp_sock is not None:
            servers.append(await asyncio.start_server(
                lambda r, w: self._client(r, w, tcp=True), sock=tcp_sock))
        watcher = asyncio.ensure_future(self._watch_loop()) if self.watch is not None else None
        ready.set()
        await self._stop_event.wait()
        if watcher is not None:
            watcher.cancel()
            await asyncio.gather(watcher, return_exceptions=True)
        for srv in servers:
            srv.close()
        for task in list(self._clients):
            task.cancel()
        if self._clients:
            await asyncio.gather(*self._clients, return_exceptions=True)
        for srv in servers:
            await srv.wait_closed()

    def serve(self, request: Mapping[str, Any]) -> concurrent.futures.Future[dict[str, Any]]:
        """Serve one request as a local client's (the web page's commands: the same requests
        the command line sends, the same answers); from any thread.  The caller has checked
        who may send it."""
        loop = self._loop
        if loop is None or loop.is_closed() or self._thread is None:
            raise ApiError("the control API is not running")
        line = json.dumps(dict(request), default=to_jsonable).encode()
        return asyncio.run_coroutine_threadsafe(self._serve_line(line, tcp=False), loop)

    # -- automatic recipe reloads (SIGHUP, file changes) ------------------------------
    def request_reload(self, source: str = "SIGHUP") -> None:
        """Ask for a recipe reload; safe from a signal handler and from any thread.

        The reload (validation included) runs in the API's worker pool, never in the
        caller: a SIGHUP lands in the main thread, which may be the scan.
        """
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._start_reload, source)
        except RuntimeError:
            pass  # loop shutting down

    def install_sighup(self) -> None:
        """Reload the recipes on SIGHUP (`systemctl reload cell`); call from the main thread."""
        import signal

        signal.signal(signal.SIGHUP, lambda *_: self.request_reload("SIGHUP"))

    def _start_reload(self, source: str) -> None:
        if self._reloading:
            return  # one at a time; the running one reads the files anew anyway
        self._reloading = True
        asyncio.ensure_future(self._reload(source))

    async def _reload(self, source: str) -> None:
        self._seq += 1
        seq = self._seq
        loop = asyncio.get_running_loop()
        assert self._pool is not None
        try:
            result = await loop.run_in_executor(self._pool, self.handler.recipes_reload, seq)
            self.last_reload = {"source": source, "ok": True, "seq": seq,
                                "generation": (result or {}).get("generation")}
            self.log.info("recipes.reloaded", source=source, seq=seq, generation=self.last_reload["generation"])
        except Exception as e:  # ApiError carries the validation problems
            self.last_reload = {"source": source, "ok": False, "seq": seq, "error": str(e)}
            self.log.error("recipes.reload_refused", source=source, seq=seq, error=str(e))
        finally:
            self._reloading = False

    def _signature(self) -> tuple[tuple[str, int, int], ...]:
        assert self.watch is not None
        try:
            files = sorted(self.watch.glob("*.yaml"))
            return tuple((f.name, st.st_mtime_ns, st.st_size) for f in files
                         for st in (f.stat(),))
        except OSError:
            return ()

    async def _watch_loop(self) -> None:
        loop = asyncio.get_running_loop()
        assert self._pool is not None
        current = self._watch_start  # taken in start(): edits right after start() count
        pending = None
        while True:
            await asyncio.sleep(self.watch_interval)
            sig = await loop.run_in_executor(self._pool, self._signature)
            if sig == current:
                pending = None
            elif sig == pending:  # unchanged for one interval: the editor is done writing
                current, pending = sig, None
                self._start_reload("file change")
            else:
                pending = sig

    # -- connections: slots, idle timeouts -----------------------------------------------------
    def _admit(self, conn: _Conn, now: float) -> str | None:
        """Find ``conn`` a slot; returns why not.  All ordinary slots taken: the connection
        idle longest makes room if it has been idle ``evict_idle``; else a reserved slot, for
        a local process that holds no other connection (an operator's `cell stop`), so idle
        or busy clients cannot lock the operator out."""
        live = [c for c in self._clients.values() if not c.farewell]
        ordinary = [c for c in live if not c.reserved]
        if len(ordinary) < self.max_clients:
            return None
        victim = max((c for c in ordinary if not c.busy), key=lambda c: now - c.last_request, default=None)
        if victim is not None and now - victim.last_request >= self.evict_idle:
            self._close(victim, f"closed to make room: the API is full and this connection was idle "
                                f"for {now - victim.last_request:.0f} s; reconnect when needed")
            self.log.info("api.evicted", pid=victim.pid, idle_s=round(now - victim.last_request, 1))
            return None
        in_reserve = len(live) - len(ordinary)
        if not conn.tcp and in_reserve < self.reserved and conn.pid not in {c.pid for c in ordinary}:
            conn.reserved = True
            return None
        return (f"too many API clients ({self.max_clients}, all busy); close an idle `cell jog` "
                "or display")

    def _close(self, conn: _Conn, why: str) -> None:
        """Close another task's connection; it says ``why`` as its last reply."""
        conn.farewell = why  # its slot counts as free from now on
        conn.task.cancel()

    async def _read(self, reader: asyncio.StreamReader, conn: _Conn) -> bytes | None:
        """The next chunk; None once the connection has been idle too long."""
        limit = self.reserved_idle if conn.reserved else self.idle_timeout
        left = limit - (asyncio.get_running_loop().time() - conn.last_request)
        try:
            return await asyncio.wait_for(reader.read(65536), max(left, 0.0))
        except asyncio.TimeoutError:
            conn.farewell = f"closed: no request for {limit:g} s (idle timeout); reconnect when needed"
            self.log.info("api.idle_closed", pid=conn.pid, idle_s=limit, reserved=conn.reserved)
            return None

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                      tcp: bool) -> None:
        task = asyncio.current_task()
        assert task is not None
        now = asyncio.get_running_loop().time()
        conn = _Conn(task, tcp, None if tcp else _peer_pid(writer), last_request=now)
        refusal = self._admit(conn, now)
        if refusal is not None:
            self.log.warning("api.refused_connection", pid=conn.pid, clients=len(self._clients))
            await self._send(writer, _error(None, refusal))
            writer.close()
            return
        self._clients[task] = conn
        buf = bytearray()
        discarding = False  # inside an oversize line: drop bytes up to its newline
        try:
            while True:
                chunk = await self._read(reader, conn)
                if not chunk:
                    break  # EOF or idle; an unterminated last line is dropped
                buf += chunk
                while True:
                    nl = buf.find(b"\n")
                    if nl < 0:
                        if len(buf) > self.max_line:
                            if not discarding:
                                await self._send(writer, self._oversize())
                            discarding = True
                            buf.clear()
                        break
                    line = bytes(buf[:nl])
                    del buf[:nl + 1]
                    if discarding:
                        discarding = False
                        continue
                    if len(line) > self.max_line:
                        await self._send(writer, self._oversize())
                        continue
                    if not line.strip():
                        continue
                    conn.busy = True
                    try:
                        await self._send(writer, await self._serve_line(line, tcp, conn))
                    finally:
                        conn.busy = False
                        conn.last_request = asyncio.get_running_loop().time()
        except (ConnectionError, OSError):
            pass  # the client went away; nothing to clean up but the transport
        except asyncio.CancelledError:
            pass  # server stopping, or the slot given to another; finishing normally keeps asyncio quiet
        except Exception:  # a bug here must cost one connection, not the API
            self.log.exception("api.connection_failed", pid=conn.pid)
        finally:
            self._clients.pop(task, None)
            if conn.farewell and not writer.is_closing():
                try:
                    writer.write(json.dumps(_error(None, conn.farewell)).encode() + b"\n")
                except Exception:  # noqa: BLE001 - best effort: the peer may be gone
                    pass
            writer.close()

    def _oversize(self) -> dict[str, Any]:
        return _error(None, f"request line longer than {self.max_line} bytes; "
                            "send one JSON object per line")

    async def _send(self, writer: asyncio.StreamWriter, reply: dict[str, Any]) -> None:
        try:
            data = json.dumps(reply, default=to_jsonable, separators=(",", ":")).encode()
        except (TypeError, ValueError) as e:
            self.log.error("api.reply_not_json", id=reply.get("id"), error=str(e))
            data = json.dumps(_error(reply.get("id"), "internal error: the cell produced a "
                                     f"reply that is not JSON ({e}); see the cell log")).encode()
        if writer.is_closing():
            return
        writer.write(data + b"\n")
        await writer.drain()

    async def _serve_line(self, line: bytes, tcp: bool, conn: _Conn | None = None) -> dict[str, Any]:
        try:
            obj = decode_line(line)
        except RequestRejected as e:
            self.log.warning("api.request_rejected", reason=e.name, bytes=len(line),
                             pid=conn.pid if conn is not None else None)
            return _error(None, str(e))
        except RequestError as e:
            return _error(None, str(e))
        if tcp:
            token = obj.get("token") if isinstance(obj, dict) else None
            if not isinstance(token, str) or not hmac.compare_digest(token.encode(), self._token):
                rid = obj.get("id") if isinstance(obj, dict) else None
                rid = rid if isinstance(rid, (int, str)) and not isinstance(rid, bool) else None
                return _error(rid, "missing or wrong \"token\"; the TCP API needs the contents of "
                                   f"the token file {self.token_file}")
        self._seq += 1  # one sequence across all clients: request ids may clash, this cannot
        seq = self._seq
        try:
            req = parse_request(obj)
            call = build_call(req, seq, self.jog_limits)
        except RequestError as e:
            return _error(e.req_id, str(e))
        loop = asyncio.get_running_loop()
        assert self._pool is not None
        try:
            fut = loop.run_in_executor(self._pool, call, self.handler)
            result = await asyncio.wait_for(fut, self.call_timeout)
        except ApiError as e:
            return _error(req.id, str(e))
        except asyncio.TimeoutError:
            return _error(req.id, f"the cell did not answer '{req.cmd}' within "
                                  f"{self.call_timeout:g} s; check `journalctl -u cell`")
        except Exception as e:  # a handler bug must not take the API down
            self.log.exception("api.handler_failed", cmd=req.cmd, id=req.id)
            return _error(req.id, f"internal error in the cell while handling '{req.cmd}': "
                                  f"{type(e).__name__}: {e}; see `journalctl -u cell`")
        result = {} if result is None else result
        if req.cmd in ANSWERED and isinstance(result, dict) and isinstance(result.get("seq"), int):
            return await self._answer(req, result)
        return {"id": req.id, "ok": True, "result": result}

    async def _answer(self, req: Request, result: dict[str, Any]) -> dict[str, Any]:
        """The reply to a command once step has accepted or refused it (the handler's
        ``watch``); a handler without one answers "queued"."""
        watch = getattr(self.handler, "watch", None)
        if watch is None:
            return {"id": req.id, "ok": True, "result": result}
        loop = asyncio.get_running_loop()
        got: asyncio.Future[Answer] = loop.create_future()

        def settle(answer: Answer) -> None:
            if not got.done():
                got.set_result(answer)

        def deliver(answer: Answer) -> None:  # from the event-sink thread
            try:
                loop.call_soon_threadsafe(settle, answer)
            except RuntimeError:
                pass  # the API is stopping

        seq = result["seq"]
        unwatch = watch(seq, deliver)
        try:
            answer = await asyncio.wait_for(got, self.outcome_timeout)
        except asyncio.TimeoutError:
            return _error(req.id, f"'{req.cmd}' is queued (seq {seq}) but the cell did not accept or "
                                  f"refuse it within {self.outcome_timeout:g} s; it may still act on it "
                                  "— see `cell status`")
        finally:
            unwatch()
        if not answer.ok:
            return _error(req.id, f"{req.cmd} refused: {answer.text}")
        return {"id": req.id, "ok": True,
                "result": {**result, "message": f"{req.cmd}: {answer.text}"}}


def _error(req_id: Any, message: str) -> dict[str, Any]:
    return {"id": req_id, "ok": False, "error": message}


# ---------------------------------------------------------------- the handler of the running cell

class RuntimeHandler:
    """The :class:`CellHandler` of a :class:`cell.engine.runtime.CellRuntime`.

    ``on_reload(recipes) -> generation`` stages validated recipes for the next pick boundary;
    ``stats() -> dict`` serves the statistics.  Either may be None (the API then says so).
    ``statistics() -> dict`` is the statistics writer's state for the status (on, or off and why).
    """

    def __init__(self, runtime: CellRuntime, cfg: Config, *,
                 on_reload: Callable[[tuple[Any, ...]], int] | None = None,
                 stats: Callable[[], dict[str, Any]] | None = None, max_pending: int = 64,
                 statistics: Callable[[], Mapping[str, Any]] | None = None):
        self.runtime = runtime
        self.cfg = cfg
        self.on_reload = on_reload
        self._stats = stats
        self._statistics = statistics
        self.max_pending = max_pending
        self._reload_lock = threading.Lock()
        self.log = get_logger()
        self.last_reload: dict[str, Any] | None = None
        self.last_refusal: Refusal | None = None
        self.calibration: dict[str, Any] | None = None  # progress of `cell calibrate guide`
        self._refusals = 0
        self._answers: collections.OrderedDict[int, Answer] = collections.OrderedDict()
        self._watchers: dict[int, list[Callable[[Answer], None]]] = {}
        self._answers_lock = threading.Lock()
        if self.on_event not in runtime.sink.handlers:  # step's answers and refusals come as events
            runtime.sink.handlers.append(self.on_event)

    def on_event(self, ev: Any) -> None:
        """Event-sink handler: remembers the last ``*.refused`` event (a jog outside the
        workspace, a touch out of order ...) so `cell jog` and `cell status` can show it, and
        hands step's answer to a command (it names the command's seq) to whoever waits for it."""
        name = getattr(ev, "name", "")
        fields = ev.as_dict() if hasattr(ev, "as_dict") else {}
        seq = fields.get("seq")
        if name.endswith(".refused"):
            self._refusals += 1
            self.last_refusal = Refusal(self._refusals, name.rsplit(".", 1)[0], str(fields.get("reason", "")))
            if isinstance(seq, int):
                self._settle(Answer(seq, False, self.last_refusal.reason))
        elif name == "command.accepted" and isinstance(seq, int):
            self._settle(Answer(seq, True, str(fields.get("detail", ""))))
        elif name.startswith("calib."):
            self._calib_event(name, fields)

    def watch(self, seq: int, deliver: Callable[[Answer], None]) -> Callable[[], None]:
        """Call ``deliver(answer)`` once step has answered command ``seq`` (at once if it has);
        returns the function that stops waiting."""
        with self._answers_lock:
            answer = self._answers.get(seq)
            if answer is None:
                self._watchers.setdefault(seq, []).append(deliver)
        if answer is not None:
            deliver(answer)

        def unwatch() -> None:
            with self._answers_lock:
                waiting = self._watchers.get(seq, [])
                if deliver in waiting:
                    waiting.remove(deliver)
                if not waiting:
                    self._watchers.pop(seq, None)
        return unwatch

    def _settle(self, answer: Answer) -> None:
        with self._answers_lock:
            self._answers[answer.seq] = answer  # kept a while: the answer may come before the watcher
            while len(self._answers) > ANSWERS_KEPT:
                self._answers.popitem(last=False)
            waiting = self._watchers.pop(answer.seq, [])
        for deliver in waiting:
            deliver(answer)

    def _calib_event(self, name: str, f: Mapping[str, Any]) -> None:
        """Follow the operator's calibration steps for status["calibration"].

        A new dict per event (copy on write): the API threads serialise the old one
        meanwhile, so it must never change under them.
        """
        def pt(v: Any) -> list[float]:
            return [float(c) for c in v]

        cal = dict(self.calibration or {})
        if name == "calib.step":
            if f.get("step") == 1:
                cal = {"step": 1, "captures": 0, "upstream": {}, "downstream": {}, "result": None}
            else:
                if "who" in f and cal.get("robot") not in (None, f["who"]):  # a line's next robot begins
                    cal["robots_done"] = [*cal.get("robots_done", ()), {
                        "name": cal["robot"], "upstream": cal.get("upstream", {}),
                        "downstream": cal.get("downstream", {})}]
                    cal["upstream"], cal["downstream"] = {}, {}
                cal["step"] = f.get("step")
            if "who" in f:
                cal["robot"] = f["who"]
        elif name == "calib.capture":
            cal["captures"] = f.get("n", 0)
        elif name == "calib.touch":
            key = "upstream" if f.get("step") == 2 else "downstream"
            touches = dict(cal.get(key) or {})
            touches[str(f.get("n"))] = {"robot": pt(f.get("robot", ())), "encoder": f.get("encoder")}
            cal[key] = touches
            cal["touch_events"] = int(cal.get("touch_events", 0)) + 1  # a redo at the same spot too
        elif name == "calib.touches":
            cal["step"] = "done"
            cal["result"] = {"e0": f.get("e0"), "e1": f.get("e1"), "e2": f.get("e2"),
                             "upstream": [pt(p) for p in f.get("upstream", ())],
                             "downstream": [pt(p) for p in f.get("downstream", ())]}
            if f.get("robots"):  # a line of robots: each one's touches, upstream first
                cal["result"]["robots"] = [
                    {"name": r["name"], "e0": f.get("e0"), "e1": r["e1"], "e2": r["e2"],
                     "upstream": [pt(p) for p in r["upstream"]], "downstream": [pt(p) for p in r["downstream"]]}
                    for r in (dict(x) for x in f["robots"])]
        elif name == "calib.aborted":
            cal["step"] = "aborted"
        self.calibration = cal

    def cell_status(self) -> CellStatus:
        return cell_status(self.runtime, last_refusal=self.last_refusal, calibration=self.calibration,
                           recipes_reload=self.last_reload,
                           statistics=self._statistics() if self._statistics is not None else None)

    def status(self) -> dict[str, Any]:
        return self.cell_status().as_dict()

    def stats(self) -> dict[str, Any]:
        if self._stats is None:
            raise ApiError("statistics are not available in this cell")
        writer = self._statistics() if self._statistics is not None else {}
        if writer.get("on") is False:
            raise ApiError(f"statistics are off: {writer.get('error', 'the database is unusable')}")
        return self._stats()

    def submit(self, cmd: Command) -> dict[str, Any]:
        if cmd.kind in (CommandKind.JOG, CommandKind.HOME):
            state = self.cell_status().state
            if state == "run":
                raise ApiError("jog refused: the cell is running; stop it first with `cell stop`")
            if state == "fault":  # the controller refuses it too; say so at once
                raise ApiError("jog refused: the cell is in fault; fix the cause and `cell reset`")
        if len(self.runtime.inbox) >= self.max_pending:
            raise ApiError(f"the cell has {self.max_pending} commands waiting and takes no "
                           "more; the scan may be stalled — `journalctl -u cell`")
        seq = self.runtime.submit(cmd.kind, cmd.arg, jog=cmd.jog)
        return {"accepted": True, "seq": seq, "message": f"{cmd.kind.value}: queued"}

    def _load_recipes(self) -> tuple[tuple[Any, ...], list[str]]:
        from cell.config.dsl import Problems
        from cell.config.loader import load_recipes

        problems = Problems()
        recipes = load_recipes(self.cfg.paths.recipes, problems, self.cfg.bins)
        return recipes, [str(p) for p in problems.items]

    def recipes_check(self) -> dict[str, Any]:
        recipes, problems = self._load_recipes()
        return {"valid": not problems, "problems": problems, "folder": str(self.cfg.paths.recipes),
                "recipes": [r.category for r in recipes] if not problems else []}

    def recipes_reload(self, seq: int) -> dict[str, Any]:
        with self._reload_lock:  # two reloads at once would race for the generation number
            recipes, problems = self._load_recipes()
            if problems:
                self.log.error("recipes.reload_refused", seq=seq, problems=problems)
                self.last_reload = {"seq": seq, "ok": False, "problems": problems}
                raise ApiError("recipes not reloaded, the old recipes stay in use:\n  "
                               + "\n  ".join(problems))
            if self.on_reload is None:
                raise ApiError("recipe reload is not available in this cell yet")
            generation = self.on_reload(recipes)
            self.last_reload = {"seq": seq, "ok": True, "generation": generation,
                                "recipes": [r.category for r in recipes]}
        return {"valid": True, "problems": [], "recipes": [r.category for r in recipes],
                "generation": generation, "message": "recipes valid; applied at the next pick boundary"}


# ---------------------------------------------------------------- one call to wire it all

REQUIRED_DEVICES = ("robot", "conveyor", "encoder", "gripper", "vacuum")


def devices_connected(status: CellStatus, required: Sequence[str] = REQUIRED_DEVICES) -> bool:
    """True when every required device reports health ok."""
    return all(getattr(status.devices, n).health is Health.OK for n in required)


def stats_from_db(path: Path | str) -> Callable[[], dict[str, Any]]:
    """A ``stats`` callable over the statistics database (a short-lived connection per call,
    so it never shares one with the writer thread)."""
    def stats() -> dict[str, Any]:
        from cell.service.stats import StatsDBError, read, summarize

        try:
            return read(path, lambda conn: summarize(conn).as_dict())
        except StatsDBError as exc:
            raise ApiError(f"statistics are off: {exc}") from None
    return stats


class Ops:
    """The service side of a running cell: control API, recipe reload triggers and systemd.

    ``attach_ops(runtime, cfg)`` before ``runtime.run()``, ``ops.close()`` after it returns.
    A slack hook sends WATCHDOG=1 (every WATCHDOG_USEC/2) while ``runtime.healthy()``; a
    stuck scan runs no slack hook, so the pings stop by themselves.  A small thread, off
    the scan, reads the status every ``check_s`` (it costs ~0.3 ms) to send READY=1 once
    the devices are connected and STATUS=<state> when it changes.
    """

    def __init__(self, runtime: CellRuntime, cfg: Config, *,
                 socket_path: Path | str | None = None, watch_recipes: bool = True,
                 sighup: bool = True, check_s: float = 0.25,
                 tcp_port: int | None = None, token_file: Path | str | None = None,
                 on_reload: Callable[[tuple[Any, ...]], int] | None = None,
                 stats: Callable[[], dict[str, Any]] | None = None,
                 statistics: Callable[[], Mapping[str, Any]] | None = None):
        from cell.service.sdnotify import Notifier, WatchdogPinger

        self.runtime = runtime
        if stats is None and cfg.paths.stats_db is not None:
            stats = stats_from_db(cfg.paths.stats_db)
        self.handler = RuntimeHandler(runtime, cfg, on_reload=on_reload, stats=stats, statistics=statistics)
        if socket_path is None:  # same rule as the clients: $CELL_SOCKET over the configuration
            socket_path = os.environ.get("CELL_SOCKET") or cfg.paths.socket
        self.server = ApiServer(socket_path,
                                self.handler, tcp_port=tcp_port, token_file=token_file,
                                watch=cfg.paths.recipes if watch_recipes else None)
        self.notifier = Notifier()
        self.pinger = WatchdogPinger(self.notifier)
        self.ready = threading.Event()
        self.log = get_logger()
        self._check_s = check_s
        self._sighup = sighup
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._watch_status, name="cell-ops", daemon=True)

    def start(self) -> "Ops":
        self.server.start()
        if self._sighup and threading.current_thread() is threading.main_thread():
            self.server.install_sighup()
        self.runtime.add_slack_hook(self._slack)
        self._thread.start()
        return self

    def _slack(self, _left_ns: int) -> None:
        if self.ready.is_set():
            self.pinger.poll(self.runtime.healthy())

    def _watch_status(self) -> None:
        while not self._halt.wait(self._check_s):
            try:
                st = self.handler.cell_status()
            except Exception:  # keep trying; the log has the runtime's own errors
                self.log.exception("ops.status_failed")
                continue
            text = st.state + (f": {st.fault.reason}" if st.fault is not None else "")
            if not self.ready.is_set():
                if devices_connected(st):
                    self.notifier.ready(text)
                    self.ready.set()
            else:
                self.notifier.status(text)

    def close(self, status: str = "stopped") -> None:
        self._halt.set()
        if self._thread.is_alive():
            self._thread.join(5)
        self.notifier.stopping(status)
        self.server.stop()
        self.notifier.close()


def attach_ops(runtime: Any, cfg: Any, **kwargs: Any) -> Ops:
    """Start the control API, reload triggers and systemd notifications for ``runtime``."""
    return Ops(runtime, cfg, **kwargs).start()
