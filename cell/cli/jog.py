"""`cell jog`: move the robot, belt, gripper and valve by hand from a terminal.

Keys are read one at a time (cbreak mode: no echo, no line buffering, Ctrl-C still works),
each becomes a jog request through the control API, answered once the controller (and, for
a move, the robot driver) has taken or refused it; refusals are shown on the message line.  The position readout polls
``status``.  Jog is refused while the cell is running.
"""
from __future__ import annotations

import os
import select
import sys
import termios
import time
import tty
from dataclasses import dataclass, field
from typing import Any, Mapping, TextIO

from cell.service.client import ApiClient, ApiClientError, CellNotRunning, CellRefused

STEPS_MM = (1.0, 5.0, 10.0, 50.0)

# key → (axis, sign); escape sequences are arrows and PgUp/PgDn
MOVE_KEYS: dict[str, tuple[str, int]] = {
    "a": ("x", -1), "d": ("x", +1), "\x1b[D": ("x", -1), "\x1b[C": ("x", +1),
    "s": ("y", -1), "w": ("y", +1), "\x1b[B": ("y", -1), "\x1b[A": ("y", +1),
    "f": ("z", -1), "r": ("z", +1), "\x1b[6~": ("z", -1), "\x1b[5~": ("z", +1),
    ",": ("r", -1), ".": ("r", +1),
}
STEP_KEYS = {"1": 0, "2": 1, "3": 2, "4": 3}
OTHER_KEYS: dict[str, dict[str, Any]] = {
    "b": {"belt": "forward"}, "B": {"belt": "reverse"}, " ": {"belt": "stop"},
    "g": {"gripper": "open"}, "G": {"gripper": "close"},
    "h": {"home": True},
}
VALVE_KEY = "v"
QUIT_KEYS = ("q", "Q", "\x03", "\x04")

HELP = (
    "keys: a/d or ←/→ x−/+   s/w or ↓/↑ y−/+   f/r or PgDn/PgUp z−/+   ,/. rotation −/+",
    "      1 2 3 4 step 1/5/10/50 (mm or °)   b belt forward  B reverse  space stop",
    "      g gripper open  G close   v valve on/off   h home   q quit",
)


def split_keys(data: str) -> list[str]:
    """Split terminal input into keys, keeping escape sequences whole."""
    keys: list[str] = []
    i = 0
    while i < len(data):
        if data[i] == "\x1b" and data[i + 1:i + 2] in ("[", "O"):
            j = i + 2
            while j < len(data) and not (data[j].isalpha() or data[j] == "~"):
                j += 1
            seq = data[i:j + 1]
            keys.append("\x1b[" + seq[2:] if seq[1:2] == "O" else seq)  # SS3 arrows → CSI
            i = j + 1
        else:
            keys.append(data[i])
            i += 1
    return keys


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _dev(status: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    """A device's snapshot, devices.<name> of the status ({} when the reply lacks it)."""
    devices = status.get("devices")
    d = devices.get(name) if isinstance(devices, Mapping) else None
    return d if isinstance(d, Mapping) else {}


@dataclass
class JogTool:
    """The interactive loop; ``run()`` returns the exit code."""

    client: ApiClient
    fd_in: int = 0
    out: TextIO = field(default_factory=lambda: sys.stdout)
    poll_s: float = 0.25
    robot: int = 1  # which robot along the line the moves, the gripper and the valve are for (1 = the first)
    step_index: int = 2  # 10 mm
    status: dict[str, Any] = field(default_factory=dict)
    message: str = ""
    valve: bool = False
    _seen_valve: bool | None = None
    _seen_refused: int | None = None
    _seen_refusal_seq: Any = None
    _first_poll_done: bool = False
    _last_screen: str = ""

    # -- status -------------------------------------------------------------------
    def poll(self, quiet: bool = False) -> None:
        """Read the status; refusals new in it are shown unless ``quiet`` (already told)."""
        try:
            self.status = self.client.call("status")
        except ApiClientError as e:
            self.status = {}
            self.message = f"status: {e}"
            return
        vac = _dev(self.status, "vacuum")
        v = vac.get("valve_on")
        if isinstance(v, bool) and v != self._seen_valve:
            self._seen_valve = v
            self.valve = v  # adopt what the device reports when it changes
        last = self.status.get("last_refusal")  # {"seq": n, "reason": "..."} from step
        if isinstance(last, Mapping) and last.get("seq") != self._seen_refusal_seq:
            if (self._seen_refusal_seq is not None or self._first_poll_done) and not quiet:
                self.message = f"refused: {last.get('reason') or 'by the cell'}"
            self._seen_refusal_seq = last.get("seq")
        self._first_poll_done = True
        robot = _dev(self.status, "robot")
        refused = robot.get("refused")
        if isinstance(refused, int):
            if self._seen_refused is not None and refused > self._seen_refused and not quiet:
                why = robot.get("last_error") or "outside the workspace"
                self.message = f"robot refused the move: {why}"
            self._seen_refused = refused

    @property
    def running(self) -> bool:
        return self.status.get("state") == "run"

    # -- commands -------------------------------------------------------------------
    def send(self, label: str, **args: Any) -> bool:
        if self.running:
            self.message = "the cell is running: jog is disabled (stop it with `cell stop`)"
            return False
        if self.robot > 1 and not {"belt", "home"} & set(args):
            args = {**args, "robot": self.robot}
        try:
            self.client.call("jog", **args)
        except CellRefused as e:
            self.message = str(e) if "refused" in str(e) else f"refused: {e}"
            self.poll(quiet=True)  # the status shows this refusal too: do not tell it twice
            return False
        except ApiClientError as e:
            self.message = str(e)
            return False
        self.message = f"done: {label}"
        return True

    def key(self, k: str) -> bool:
        """Handle one key; returns False when the user quits."""
        if k in QUIT_KEYS:
            return False
        if k in STEP_KEYS:
            self.step_index = STEP_KEYS[k]
            self.message = f"step {STEPS_MM[self.step_index]:g}"
        elif k in MOVE_KEYS:
            axis, sign = MOVE_KEYS[k]
            delta = sign * STEPS_MM[self.step_index]
            self.send(f"{axis} {delta:+g}", axis=axis, delta=delta)
        elif k in OTHER_KEYS:
            args = OTHER_KEYS[k]
            (name, value), = args.items()
            self.send(f"{name} {value}" if name != "home" else "home", **args)
        elif k == VALVE_KEY:
            want = not self.valve
            if self.send(f"valve {'on' if want else 'off'}", valve="on" if want else "off"):
                self.valve = want
        else:
            self.message = f"key {k!r} does nothing here; q quits"
        return True

    # -- screen -------------------------------------------------------------------
    def screen(self) -> str:
        s = self.status
        robot, conv = _dev(s, "robot"), _dev(s, "conveyor")
        grip, vac = _dev(s, "gripper"), _dev(s, "vacuum")
        state = s.get("state", "?") if s else "not connected"
        line = s.get("robots") if isinstance(s.get("robots"), list) else []
        if self.robot > 1 and len(line) >= self.robot:  # another robot of the line: its position
            mine = line[self.robot - 1]
            robot = dict(zip("xyzr", mine.get("position") or ()))
            state = f"{state}, robot {mine.get('name')}"
        pos = "  ".join(f"{a} {_num(robot.get(a)):+9.2f}" if _num(robot.get(a)) is not None
                        else f"{a}         ?" for a in "xyzr")
        moving = " (moving)" if robot.get("moving") else ""
        if conv.get("running"):
            belt = f"{'forward' if conv.get('forward', True) else 'reverse'}"
            if _num(conv.get("freq_pct")) is not None:
                belt += f" {_num(conv.get('freq_pct')):.0f}%"
        else:
            belt = "stopped" if conv else "?"
        gpos = _num(grip.get("position_mm"))
        gtxt = f"{gpos:.1f} mm" if gpos is not None else "?"
        ptxt = _num(vac.get("pressure_kpa"))
        vtxt = ("on" if self.valve else "off") + (f" ({ptxt:.0f} kPa)" if ptxt is not None else "")
        fault = s.get("fault")
        ftxt = ""
        if isinstance(fault, Mapping):
            ftxt = f"   fault: {fault.get('reason') or '?'}"
        lines = [
            f"cell jog — {self.client.address}   state: {state}{ftxt}",
            f"position  {pos}{moving}",
            f"belt {belt}   gripper {gtxt}   valve {vtxt}",
            f"step {STEPS_MM[self.step_index]:g} mm / °",
            *HELP,
            f"> {self.message}",
        ]
        return "\x1b[H\x1b[2J" + "\n".join(lines) + "\n"

    def draw(self) -> None:
        text = self.screen()
        if text != self._last_screen:  # redraw only on change: no flicker, little output
            self._last_screen = text
            self.out.write(text)
            self.out.flush()

    # -- loop -------------------------------------------------------------------
    def run(self) -> int:
        try:
            self.status = self.client.call("status")
        except CellNotRunning as e:
            self.out.write(f"cell jog: {e}\n")
            return 3
        except ApiClientError as e:
            self.out.write(f"cell jog: {e}\n")
            return 1
        if self.running:
            self.out.write("cell jog: the cell is running; jogging is refused while it runs. "
                           "Stop it first: `cell stop`\n")
            return 1
        self.poll()  # also takes the valve state
        if not os.isatty(self.fd_in):
            self.out.write("cell jog: needs an interactive terminal\n")
            return 2
        saved = termios.tcgetattr(self.fd_in)
        try:
            tty.setcbreak(self.fd_in)
            self.out.write("\x1b[?25l")  # hide the cursor while the screen is live
            return self._loop()
        except KeyboardInterrupt:
            return 0
        finally:
            termios.tcsetattr(self.fd_in, termios.TCSADRAIN, saved)
            self.out.write("\x1b[?25h\n")
            self.out.flush()

    def _loop(self) -> int:
        next_poll = 0.0
        while True:
            now = time.monotonic()
            if now >= next_poll:
                self.poll()
                next_poll = now + self.poll_s
            self.draw()
            ready, _, _ = select.select([self.fd_in], [], [], max(0.0, next_poll - time.monotonic()))
            if not ready:
                continue
            data = os.read(self.fd_in, 256)
            if not data:
                return 0  # terminal closed
            for k in split_keys(data.decode("utf-8", "replace")):
                if not self.key(k):
                    return 0
            next_poll = 0.0  # show the effect of a command at once


def run_jog(client: ApiClient, fd_in: int = 0, out: TextIO | None = None,
            poll_s: float = 0.25, robot: int = 1) -> int:
    """Entry point for `cell jog` (``robot``: its number along a line of robots)."""
    return JogTool(client, fd_in=fd_in, out=out or sys.stdout, poll_s=poll_s, robot=robot).run()
