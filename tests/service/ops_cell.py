"""The real cell for the ops tests: CellRuntime, the real controller and the in-process plant,
scanning in a thread, behind the real RuntimeHandler — what `cell run --simio` runs."""
from __future__ import annotations

import dataclasses
import shutil
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any

from cell.cli.run import _stage_recipes
from cell.config.loader import Config, load_config
from cell.core.image import Command, CommandKind, Health, InputImage, JogRequest, OutputImage, RobotOp, add_refusal
from cell.engine.runtime import CellRuntime
from cell.engine.wiring import build_controller
from cell.io.robot_protocol import FAULT_REFUSED
from cell.kin.fromconfig import workspace_from
from cell.service.api import RuntimeHandler, stats_from_db
from cell.sim.plant_io import RealTimePlant

from ops_helpers import REPO, wait_until


class OpsPlant(RealTimePlant):
    """The in-process plant, plus what the tests make happen: the robot driver's workspace
    check, a device that stops answering (``health``), the robot's power, the e-stop, a read
    that hangs as a dead bus call would."""

    def __init__(self, cfg: Config):
        super().__init__(cfg, robot_noise=False)  # the tests jog to exact positions
        self.workspace = workspace_from(cfg.robot)
        self.refused = 0
        self.last_error = ""
        self.refusals: tuple[tuple[int, str], ...] = ()
        self.health: dict[str, Health] = {}  # device name → the health it reports instead of OK
        self.powered = True
        self.estop = False
        self.swallow = False  # moves vanish: neither sent nor refused (a connection lost mid-request)
        self.stall = threading.Event()
        self.stalled = threading.Event()
        self.release = threading.Event()

    def read(self) -> InputImage:
        if self.stall.is_set():
            self.stalled.set()
            self.release.wait(30)
        inp = super().read()
        inp = replace(inp, robot=replace(inp.robot, refused=self.refused, last_error=self.last_error,
                                         powered=self.powered, refusals=inp.robot.refusals + self.refusals),
                      safety=replace(inp.safety, estop=self.estop))
        return replace(inp, **{name: replace(getattr(inp, name), health=h) for name, h in self.health.items()})

    def place_robot(self, x: float, y: float, z: float, r: float = 0.0) -> None:
        """The robot stands there (moved by its pendant, say), without a command from the cell."""
        self.sim.robot.place(x, y, z, r)

    def write(self, out: OutputImage) -> None:
        # as cell.io.robot.RobotDriver does: a target outside the workspace never reaches the robot
        sent = []
        for c in out.robot:
            if self.swallow and c.op is RobotOp.MOVE:
                continue
            why = self.workspace.check(c.x, c.y, c.z, c.r) if c.op is RobotOp.MOVE else None
            if why:
                self.refused += 1
                self.last_error = f"{FAULT_REFUSED}: seq {c.seq} {c.op.value}: {why}"
                self.refusals = add_refusal(self.refusals, c.seq, self.last_error)
            else:
                sent.append(c)
        super().write(replace(out, robot=tuple(sent)))


class RecordingRuntime(CellRuntime):
    """Remembers every command it queues for the scan."""

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.lock = threading.Lock()
        self.commands: list[Command] = []

    def submit(self, kind: CommandKind, arg: str = "", *, jog: JogRequest | None = None,
               recipes: tuple[Any, ...] | None = None) -> int:
        with self.lock:
            seq = super().submit(kind, arg, jog=jog, recipes=recipes)
            self.commands.append(Command(kind, arg, seq, jog, recipes))
        return seq


class ProbedHandler(RuntimeHandler):
    """The real handler; ``gate`` makes status() wait, ``explode`` makes it fail."""

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.gate: threading.Event | None = None
        self.entered = threading.Event()
        self.explode = False

    def status(self) -> dict[str, Any]:
        if self.gate is not None:
            self.entered.set()
            self.gate.wait(30)
        if self.explode:
            raise RuntimeError("boom")
        return super().status()


# a scan stalled by a loaded host must not fault the cell under a test of something else
# (the watchdog has its own tests)
WATCHDOG_MS = 5000.0


def ops_config(folder: Path) -> Config:
    """cell.yaml with its recipes and statistics in ``folder`` (tests edit the recipes); 5 ms
    scans, to leave the shared cores to the API and the other tests."""
    cfg = load_config(REPO / "cell.yaml")
    recipes = folder / "recipes"
    shutil.copytree(cfg.paths.recipes, recipes)
    return dataclasses.replace(cfg, paths=dataclasses.replace(cfg.paths, recipes=recipes,
                                                              stats_db=folder / "stats.db"),
                               timing=dataclasses.replace(cfg.timing, scan_period_ms=5.0, watchdog_ms=WATCHDOG_MS))


class OpsCell:
    """``start()`` runs the scan in a thread; ``close()`` stops it."""

    def __init__(self, folder: Path):
        self.cfg = cfg = ops_config(folder)
        self.plant = OpsPlant(cfg)
        self.runtime = RecordingRuntime(cfg, self.plant, build_controller(cfg, None, synthetic=True))
        self.handler = ProbedHandler(self.runtime, cfg, stats=stats_from_db(cfg.paths.stats_db),
                                     on_reload=lambda recipes: _stage_recipes(self.runtime, recipes))
        self._scan = threading.Thread(target=self.runtime.run, kwargs={"install_signals": False}, daemon=True)

    def start(self) -> "OpsCell":
        self._scan.start()
        wait_until(lambda: self.runtime.inputs.robot.health is Health.OK, what="the first scans")
        return self

    def close(self) -> None:
        self.plant.release.set()
        if self.handler.gate is not None:
            self.handler.gate.set()
        self.runtime.engine.request_stop()
        self._scan.join(20)

    @property
    def commands(self) -> list[Command]:
        with self.runtime.lock:
            return list(self.runtime.commands)

    def state(self) -> str:
        return self.runtime.ctl.cell.state

    def staged_recipes(self) -> tuple:
        """The newest recipe set: in a reload command still on its way to the scan, staged by
        step for the pick boundary, or applied."""
        ctl = self.runtime.ctl
        sent = [c.recipes for c in self.commands if c.kind is CommandKind.RELOAD and c.recipes is not None]
        pending, applied = ctl.pending_recipes, ctl.recipes
        if sent and pending is None and applied is not sent[-1]:
            return sent[-1]
        return pending or applied

    def robot(self) -> tuple[float, float, float, float]:
        r = self.runtime.inputs.robot
        return r.x, r.y, r.z, r.r
