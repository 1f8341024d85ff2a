"""The reference robot's ASCII protocol (TCP server in the vendor's ACE software, port 43000).

Requests are ``<COMMAND:p1,p2,...>``, replies ``<status|message>`` (status ``ok``/``error``).
Facts taken from the reference server program (XRobot ``ace_src/ace.cs``):

* MA/MI parameters are ``x y z r`` (target; a missing coordinate is **0**, not "unchanged"),
  ``f a d`` (speed/accel/decel %, integers, persist), ``s`` S-curve 0..8 (persists), ``l``
  straight line (persists) and ``w`` wait-until-done, which is reset to 1 on *every* command --
  so the driver always sends every parameter;
* ``R:p`` → ``<ok|Position: x y z yaw pitch roll>``; the tool points down, so it reads
  ``x y z 0 180 r``: r is the **last** field (:func:`cell.kin.pose.r_from_euler`);
* ``R:i`` → ``<ok|,Controller: True,Robot Number: 1,Enable Status: True,...,Power: True>``
  (note the comma right after ``ok|``);
* a refused or failed move answers ``<error|>``;
* a piece of a read that does not end in ``>`` is answered ``command error`` -- bare, no
  ``<>`` (``<command error>`` is accepted too); the request was not executed;
* an unknown command (or ``R:e``) is answered with the server's untouched reply buffer:
  ``<`` + 16 384 NUL bytes + ``>``, the *NUL reply*.  NUL bytes are dropped as they arrive,
  so the reply costs no buffer; a bare run of 16 384 NULs also counts as one NUL reply;
* some requests stop the reference script for good (``<HALT>`` or anything without ``:``,
  ``<MA:>`` or an empty parameter, a non-numeric value such as ``lTrue``, ``<R:>``):
  :func:`check_request` admits only the forms this module formats, and the connection
  refuses to write anything else.

Parsing is strict: anything else is a :class:`Malformed` value, never an exception.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

from cell.core.image import RobotCommand, RobotOp
from cell.kin.pose import r_from_euler

MAX_FRAME = 1024  # bytes of text (NULs dropped); a longer frame means the stream is garbage
NUL_BLOCK = 16384  # the reference server's reply buffer
NUL_FRAME = "<\0>"  # what FrameReader yields for a NUL reply (a real frame never holds a NUL)
COMMAND_ERROR = "command error"

# named faults, used in RobotIn.last_error as "<name>: <detail>"
FAULT_REFUSED = "refused"  # the driver did not send the move (workspace, queue full, bad command)
FAULT_ERROR_REPLY = "error_reply"  # robot answered error
FAULT_COMMAND_ERROR = "command_error"  # the server got a request it could not frame (twice)
FAULT_NUL_REPLY = "nul_reply"  # the server did not know the request: a buffer of NULs came back
FAULT_MALFORMED = "malformed_reply"
FAULT_TIMEOUT = "timeout"
FAULT_DISCONNECTED = "disconnected"
FAULT_CONNECT = "connect_failed"

KIND_REPLY, KIND_COMMAND_ERROR, KIND_NUL = "reply", "command_error", "nul"


@dataclass(frozen=True, slots=True)
class Reply:
    ok: bool
    message: str
    kind: str = KIND_REPLY  # reply | command_error | nul

    @property
    def fault(self) -> str:
        """The fault name of a reply that is not ok."""
        return {KIND_COMMAND_ERROR: FAULT_COMMAND_ERROR, KIND_NUL: FAULT_NUL_REPLY}.get(self.kind, FAULT_ERROR_REPLY)


@dataclass(frozen=True, slots=True)
class Malformed:
    reason: str
    raw: str = ""

    def __str__(self) -> str:
        return f"{self.reason}: {self.raw[:80]!r}"


@dataclass(frozen=True, slots=True)
class Position:
    x: float
    y: float
    z: float
    yaw: float
    pitch: float
    roll: float

    @property
    def r(self) -> float:
        """Flange rotation (the reply is checked to be tool-down when parsed)."""
        return self.roll - self.yaw


@dataclass(frozen=True, slots=True)
class RobotInfo:
    fields: tuple[tuple[str, str], ...]
    power: bool | None
    controller: bool | None
    enabled: bool | None


def _num(v: float) -> str:
    if not math.isfinite(v):
        raise ValueError(f"not a finite number: {v!r}")
    s = f"{v:.4f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def _pct(v: float) -> int:
    # the server casts to int and requires > 0
    if not math.isfinite(v):
        return 100
    return int(min(max(round(v), 1), 100))


def format_move(op: str, x: float, y: float, z: float, r: float, f: float = 100, a: float = 100,
                d: float = 100, s: int = 0, straight: bool = True, wait: bool = False) -> str:
    if op not in ("MA", "MI"):
        raise ValueError(f"not a move op: {op!r}")
    sc = int(min(max(s, 0), 8))
    return (f"<{op}:x{_num(x)},y{_num(y)},z{_num(z)},r{_num(r)},f{_pct(f)},a{_pct(a)},d{_pct(d)},"
            f"s{sc},l{1 if straight else 0},w{1 if wait else 0}>")


def format_request(cmd: RobotCommand) -> str:
    """The wire request for a command; ValueError for a non-finite target."""
    if cmd.op in (RobotOp.MOVE, RobotOp.MOVE_REL):
        return format_move(cmd.op.value, cmd.x, cmd.y, cmd.z, cmd.r, cmd.speed_pct, cmd.accel_pct,
                           cmd.decel_pct, cmd.scurve, cmd.straight, cmd.wait)
    if cmd.op is RobotOp.HALT:
        return "<HALT:0>"
    if cmd.op is RobotOp.POWER:
        return f"<POWER:{1 if cmd.on else 0}>"
    if cmd.op is RobotOp.CONTROLLER:
        return f"<CONTROLLER:{1 if cmd.on else 0}>"
    raise ValueError(f"unknown robot op {cmd.op!r}")


READ_POSITION = "<R:p>"
READ_INFO = "<R:i>"

_FIXED = frozenset({READ_POSITION, READ_INFO, "<HALT:0>", "<POWER:0>", "<POWER:1>",
                    "<CONTROLLER:0>", "<CONTROLLER:1>"})
_MOVE = re.compile(r"<M[AI]:([a-z]-?\d+(?:\.\d+)?(?:,[a-z]-?\d+(?:\.\d+)?)*)>\Z")
_RANGES = {"x": None, "y": None, "z": None, "r": None, "f": (1, 100), "a": (1, 100), "d": (1, 100),
           "s": (0, 8), "l": (0, 1), "w": (0, 1)}


def check_request(text: str) -> str | None:
    """None if ``text`` is a request the reference server handles, else why it must not be sent.

    Admitted: the fixed reads and switches this module formats, and MA/MI with letter+number
    parameters of the letters x y z r f a d s l w (numbers as ``-12.5``; f/a/d 1..100, s 0..8,
    l/w 0/1 integers).  Everything else -- in particular the inputs that stop the reference
    script -- is refused.
    """
    if text in _FIXED:
        return None
    m = _MOVE.match(text)
    if m is None:
        return f"not a request this driver may send: {text[:60]!r}"
    for p in m.group(1).split(","):
        k, v = p[0], p[1:]
        if k not in _RANGES:
            return f"unknown move parameter {k!r} in {text[:60]!r}"
        rng = _RANGES[k]
        if rng is not None and not ("." not in v and rng[0] <= int(v) <= rng[1]):
            return f"move parameter {p!r} outside {rng[0]}..{rng[1]} in {text[:60]!r}"
    return None


_NULS = re.compile(rb"\x00+")


class FrameReader:
    """Splits the reply byte stream into frames; whitespace between frames is allowed.

    Yields ``<...>`` frames as text, ``command error`` (bare), :data:`NUL_FRAME` for a NUL
    reply, or :class:`Malformed` for bytes that are none of these.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._frame_nuls = 0  # NULs seen since the current frame opened
        self._loose_nuls = 0  # NULs outside any frame

    def feed(self, data: bytes) -> list[str | Malformed]:
        out: list[str | Malformed] = []
        pos = 0
        for m in _NULS.finditer(data):
            self._text(data[pos:m.start()], out)
            n = m.end() - m.start()
            if self._buf:
                self._frame_nuls += n
            else:
                self._loose_nuls += n
                while self._loose_nuls >= NUL_BLOCK:
                    self._loose_nuls -= NUL_BLOCK
                    out.append(NUL_FRAME)
            pos = m.end()
        self._text(data[pos:], out)
        return out

    def _text(self, data: bytes, out: list[str | Malformed]) -> None:
        if not data:
            return
        self._buf += data
        self._loose_nuls = 0  # a short run of stray NULs before a frame is noise
        while self._buf:
            i = 0
            while i < len(self._buf) and self._buf[i] in b" \t\r\n":
                i += 1
            del self._buf[:i]
            if not self._buf:
                break
            if self._buf[0] != ord("<"):
                word = COMMAND_ERROR.encode()
                if self._buf.startswith(word):
                    del self._buf[:len(word)]
                    out.append(COMMAND_ERROR)
                    continue
                if word.startswith(bytes(self._buf)):
                    break  # the start of a bare "command error": wait for the rest
                raw = bytes(self._buf).decode("ascii", "replace")
                self._buf.clear()
                out.append(Malformed("bytes outside a frame", raw))
                break
            end = self._buf.find(b">")
            if end < 0:
                if len(self._buf) > MAX_FRAME:
                    raw = bytes(self._buf).decode("ascii", "replace")
                    self._buf.clear()
                    self._frame_nuls = 0
                    out.append(Malformed("frame too long", raw))
                break
            frame = bytes(self._buf[: end + 1])
            del self._buf[: end + 1]
            nuls, self._frame_nuls = self._frame_nuls, 0
            if frame == b"<>" and nuls:
                out.append(NUL_FRAME)
                continue
            try:
                text = frame.decode("ascii")
            except UnicodeDecodeError:
                out.append(Malformed("non-ASCII frame", frame.decode("ascii", "replace")))
                continue
            if "<" in text[1:]:
                out.append(Malformed("nested '<' in frame", text))
                continue
            out.append(text)

    def clear(self) -> None:
        self._buf.clear()
        self._frame_nuls = self._loose_nuls = 0


def parse_reply(frame: str) -> Reply | Malformed:
    """``<ok|msg>`` / ``<error|msg>`` / ``command error`` / NUL reply; anything else is Malformed."""
    if frame == NUL_FRAME:
        return Reply(False, "", KIND_NUL)
    if frame in (COMMAND_ERROR, f"<{COMMAND_ERROR}>"):
        return Reply(False, COMMAND_ERROR, KIND_COMMAND_ERROR)
    if not (frame.startswith("<") and frame.endswith(">")) or len(frame) < 3:
        return Malformed("not a <...> frame", frame)
    body = frame[1:-1]
    status, sep, msg = body.partition("|")
    if not sep:
        return Malformed("no status separator '|'", frame)
    if status == "ok":
        return Reply(True, msg)
    if status == "error":
        return Reply(False, msg)
    return Malformed(f"unknown status {status[:20]!r}", frame)


def parse_position(reply: Reply) -> Position | Malformed:
    if not reply.ok:
        return Malformed("position read answered error", reply.message)
    head, sep, rest = reply.message.partition(":")
    if head.strip() != "Position" or not sep:
        return Malformed("position reply without 'Position:'", reply.message)
    parts = rest.split()
    if len(parts) != 6:
        return Malformed(f"position reply has {len(parts)} values, expected 6", reply.message)
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        return Malformed("position value is not a number", reply.message)
    if not all(math.isfinite(v) for v in vals):
        return Malformed("position value is not finite", reply.message)
    if r_from_euler(vals[3], vals[4], vals[5]) is None:
        return Malformed(f"position is not tool-down (pitch {vals[4]:g}, expected 180)", reply.message)
    return Position(*vals)


def _bool(v: str | None) -> bool | None:
    if v is None:
        return None
    return {"true": True, "false": False}.get(v.strip().lower())


def parse_info(reply: Reply) -> RobotInfo | Malformed:
    if not reply.ok:
        return Malformed("info read answered error", reply.message)
    fields: list[tuple[str, str]] = []
    for item in reply.message.split(","):
        if not item.strip():
            continue
        k, sep, v = item.partition(":")
        if not sep or not k.strip():
            return Malformed("info item is not 'Key: value'", reply.message)
        fields.append((k.strip(), v.strip()))
    d = dict(fields)
    return RobotInfo(tuple(fields), _bool(d.get("Power")), _bool(d.get("Controller")),
                     _bool(d.get("Enable Status")))
