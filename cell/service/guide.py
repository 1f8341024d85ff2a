"""The three calibration steps as the operator is led through them: the same words and checks
for `cell calibrate guide` (terminal) and the web page's guided calibration."""
from __future__ import annotations

from typing import Any, Mapping

# The steps' words, with what the operator does to capture, touch and go on: keys at the
# terminal, buttons on the page (the same commands either way).
_STEPS = {
    "calibrate_1": ("Step 1 of 3 — camera.  Lay the board flat on the belt under the camera. "
                    "{capture} to capture a photo (move the board between photos for the intrinsics), "
                    "{next} when done: the encoder count E0 is taken then, so leave the board where the "
                    "last photo saw it."),
    "calibrate_2": ("Step 2 of 3 — upstream line.  Run the belt (in `cell jog`: b, then space) until "
                    "the board reaches the robot's upstream line; do not touch the board.  Jog the "
                    "tool tip onto each corner marker and {touch}; then {next}."),
    "calibrate_3": ("Step 3 of 3 — downstream line.  Run the belt again until the board reaches the "
                    "downstream line.  Touch marker 1 (and, better, 2–4 too) and {touch_each}; "
                    "then {next} to finish."),
}
TERMINAL = {"capture": "Type c", "next": "n", "touch": "type its number 1–4", "touch_each": "type the numbers"}
PAGE = {"capture": "Press Capture photo", "next": "press Next step", "touch": "press its Touch 1–4 button",
        "touch_each": "press their Touch buttons"}
STEP_TEXT = {state: text.format(**TERMINAL) for state, text in _STEPS.items()}
PAGE_STEP_TEXT = {state: text.format(**PAGE) for state, text in _STEPS.items()}
GUIDE_KEYS = "keys: c capture · 1–4 touch marker · n next step · a abort · s status · q quit"


def touch_numbers(cal: Mapping[str, Any], key: str) -> list[int]:
    touches = cal.get(key)
    return sorted(int(k) for k in touches) if isinstance(touches, Mapping) else []


def progress(state: str, cal: Mapping[str, Any]) -> str:
    if state == "calibrate_1":
        return f"photos captured: {cal.get('captures', 0)}"
    if state in ("calibrate_2", "calibrate_3"):
        key = "upstream" if state == "calibrate_2" else "downstream"
        done = touch_numbers(cal, key)
        todo = [n for n in (1, 2, 3, 4) if n not in done]
        return f"{key} touches done: {done or 'none'}" + (f"; still to touch: {todo}" if todo else "")
    return ""


def upstream_check(cal: Mapping[str, Any]) -> list[str]:
    """The board-geometry check of the four upstream touches; [] if all is well.

    Run while the board is still at the upstream line, so a bad touch can be redone at once.
    """
    import numpy as np

    from cell.calib.board import BoardSpec
    from cell.calib.checks import check_touches
    from cell.calib.solve import Touches

    ups = cal.get("upstream") or {}
    up = np.array([ups[str(n)]["robot"] for n in (1, 2, 3, 4)], dtype=float)
    m = BoardSpec().marker_points()
    t = Touches(m, up, m[:0], np.zeros((0, 3)), 0.0, 0.0, 0.0,
                up_names=[f"touch {i}" for i in (1, 2, 3, 4)])
    return check_touches(t).messages()
