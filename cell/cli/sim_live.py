"""``cell sim devices`` / ``cell sim run`` (also ``cell sim-devices`` / ``cell sim-live``): the live simulator.

The parsers are added by :mod:`cell.cli.sim`; ``python -m cell.cli.sim_live devices|run`` runs the
same two commands without the rest of ``cell`` (the live simulator's launcher starts it that way).

Both run until SIGINT/SIGTERM (or ``--seconds``).  With ``--json`` the first stdout line is the
addresses, e.g. ``{"robot": "127.0.0.1:43000", "modbus": "127.0.0.1:5020", "rtu": "/dev/pts/4"}``
(``run`` adds ``"frames"``); parse it with :func:`cell.sim.live.live_addresses_from_json`.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence

from cell.sim.frame_link import DEFAULT_FRAME_PORT

DEFAULT_ROBOT_PORT = 43000  # cell.yaml sim.robot_port
DEFAULT_MODBUS_PORT = 5020  # cell.yaml sim.modbus_port


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default loopback)")
    p.add_argument("--robot-port", type=int, default=DEFAULT_ROBOT_PORT, help="robot server port (0 = any free)")
    p.add_argument("--modbus-port", type=int, default=DEFAULT_MODBUS_PORT, help="Modbus TCP port (0 = any free)")
    p.add_argument("--no-rtu", action="store_true", help="do not serve Modbus RTU over a pty")
    p.add_argument("--baud", type=int, default=38400, help="RTU wire-time emulation on the pty (0 = none)")
    p.add_argument("--period-ms", type=float, default=2.0, help="real-time loop period")
    p.add_argument("--seconds", type=float, default=0.0, help="exit after this long (0 = until SIGINT/SIGTERM)")
    p.add_argument("--belt-pct", type=float, default=0.0,
                   help="start the belt at this drive setpoint (%%) without a controller")
    p.add_argument("--json", action="store_true", help="first stdout line: the addresses as JSON")


def _devices_parser(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--seed", type=int, default=0, help="robot repeatability-noise seed")
    p.set_defaults(func=cmd_devices)


def _run_parser(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--scenario", default="paper-clean", help="scenario name or .yaml file")
    p.add_argument("--seed", type=int, default=None, help="scenario seed (default: the scenario's)")
    p.add_argument("--frame-port", type=int, default=DEFAULT_FRAME_PORT, help="frame server TCP port (0 = any free)")
    p.add_argument("--robots", type=int, default=1, choices=range(1, 9), metavar="N",
                   help="N robots along the belt, each with its robot server (the next ports) and tool peers")
    p.add_argument("--spacing-mm", type=float, default=1200.0, help="distance between neighbouring robots (mm)")
    p.add_argument("--frame-socket", default="", help="serve frames on this Unix socket instead of TCP")
    p.add_argument("--no-render", action="store_true", help="no camera frames (devices and world only)")
    p.add_argument("--truth", default="", metavar="FILE",
                   help="the truth log (JSON lines), written as it happens and complete at exit")
    p.add_argument("--always-render", action="store_true",
                   help="render frames even while no frame client is connected")
    p.add_argument("--board-at", type=float, nargs=3, default=None, metavar=("X", "Y", "YAW"),
                   help="lay the calibration board on the belt, centred at world X Y mm, turned YAW deg")
    p.add_argument("--status-every", type=float, default=0.0, metavar="S",
                   help="print a status JSON line to stderr every S seconds")
    p.set_defaults(func=cmd_run)


def add_sim_commands(sim_sub: argparse._SubParsersAction) -> None:
    """``devices`` and ``run`` under ``cell sim``."""
    _devices_parser(sim_sub.add_parser("devices", help="the device peers on loopback, in real time"))
    _run_parser(sim_sub.add_parser("run", help="live mode: world + device peers + camera frames, in real time"))


def add_run_options(sim: argparse.ArgumentParser) -> None:
    """A bare ``cell sim --scenario NAME`` is the live mode: the run options on ``sim`` itself."""
    _run_parser(sim)


def add_top_level_aliases(sub: argparse._SubParsersAction) -> None:
    """``cell sim-devices`` and ``cell sim-live``: the same as ``cell sim devices`` / ``cell sim run``."""
    _devices_parser(sub.add_parser("sim-devices", help="simulated device peers on loopback (real time)"))
    _run_parser(sub.add_parser("sim-live", help="live simulator: world, peers and frames (real time)"))


# --------------------------------------------------------------------------- running
class _Signals:
    """SIGINT/SIGTERM set an event from the start (a stop during setup is not lost)."""

    def __init__(self) -> None:
        self.done = threading.Event()
        self._old = {sig: signal.signal(sig, lambda *_: self.done.set()) for sig in (signal.SIGINT, signal.SIGTERM)}

    def wait(self, seconds: float, every: float = 0.0, tick: object = None) -> None:
        import time
        end = time.monotonic() + seconds if seconds > 0 else None
        while not self.done.is_set():
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                break
            step = every if every > 0 else left
            if left is not None and step is not None:
                step = min(step, left)
            if not self.done.wait(step) and every > 0 and callable(tick):
                tick()

    def restore(self) -> None:
        for sig, h in self._old.items():
            signal.signal(sig, h)


def _options(args: argparse.Namespace, frames: object = None):  # noqa: ANN202
    from cell.sim.live import LiveOptions
    opt = LiveOptions(host=args.host, robot_port=args.robot_port, modbus_port=args.modbus_port,
                      rtu=not args.no_rtu, baud=args.baud, period_ms=args.period_ms,
                      seed=args.seed if args.seed is not None else 0, belt_pct=args.belt_pct)
    if frames is not None:
        opt.frames = frames  # type: ignore[assignment]
    return opt


def _say(line: str) -> None:
    try:
        print(line, flush=True)
    except BrokenPipeError:  # the reader went away; keep serving
        pass


def cmd_devices(args: argparse.Namespace) -> int:
    sigs = _Signals()
    try:
        return _devices(args, sigs)
    finally:
        sigs.restore()


def _devices(args: argparse.Namespace, sigs: _Signals) -> int:
    from cell.sim.live import LiveDevices
    live = LiveDevices(_options(args))
    try:
        addr = live.start()
    except OSError as e:
        print(f"cell sim devices: cannot listen: {e}", file=sys.stderr)
        return 1
    try:
        if args.json:
            _say(addr.to_json())
        else:
            _say(f"robot   {addr.robot}   (reference robot protocol)")
            _say(f"modbus  {addr.modbus}   (Modbus TCP)")
            if addr.rtu:
                _say(f"rtu     {addr.rtu}   (Modbus RTU, {args.baud} baud 8N1)")
            h = live.modbus
            if h is not None:
                _say("units   " + ", ".join(f"{u}={n}" for u, n in sorted(h.units.items())))
            _say("Ctrl-C to stop")
        sigs.wait(args.seconds)
    finally:
        live.stop()
    if not args.json:
        _say(f"stopped: {json.dumps(live.status())}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    sigs = _Signals()
    try:
        return _run(args, sigs)
    finally:
        sigs.restore()


def _run(args: argparse.Namespace, sigs: _Signals) -> int:
    from cell.config.dsl import ConfigError
    from cell.sim.live import LiveSim
    frames: object = (args.host, args.frame_port)
    if args.frame_socket:
        frames = args.frame_socket.removeprefix("unix:")
    opt = _options(args, frames)
    opt.render_on_demand = not args.always_render
    opt.truth_path = args.truth
    try:
        offsets = tuple(k * args.spacing_mm for k in range(args.robots))
        live = LiveSim(args.scenario, opt, render=not args.no_render, seed=args.seed, robot_offsets=offsets)
    except (ConfigError, OSError, KeyError, ValueError) as e:  # OSError: no such scenario, bad --truth path
        if isinstance(e, ConfigError):
            raise
        print(f"cell sim run: {e}", file=sys.stderr)
        return 1
    try:
        addr = live.start()
    except OSError as e:
        live.stop()
        print(f"cell sim run: cannot listen: {e}", file=sys.stderr)
        return 1
    if args.board_at is not None:
        live.place_board(*args.board_at)
    try:
        if args.json:
            _say(addr.to_json())
        else:
            sc = live.scenario
            cam = sc.camera
            _say(f"scenario {sc.name} (seed {live.world.seed}), belt {'at ' + format(args.belt_pct, 'g') + ' %' if args.belt_pct else 'waits for the controller'}")
            _say(f"robot   {addr.robot}")
            for k, more in enumerate(addr.more_robots, start=2):
                _say(f"robot {k} {more} (its gripper and vacuum on units {10 * (k - 1) + 2} and {10 * (k - 1) + 3})")
            _say(f"modbus  {addr.modbus}")
            if addr.rtu:
                _say(f"rtu     {addr.rtu}")
            if not args.no_render:
                _say(f"frames  {addr.frames}   ({cam.width}x{cam.height} @ {cam.fps:g} fps, "
                     f"latency {cam.latency_ms:g} ms; camera source net:{addr.frames})")
            _say("Ctrl-C to stop")
        sigs.wait(args.seconds, args.status_every,
                  lambda: print(f"cell sim run: {json.dumps(live.status())}", file=sys.stderr, flush=True))
    finally:
        live.stop()
        if args.truth:
            n = live.write_truth(args.truth)  # the same records the stream wrote, now complete
            if not args.json:
                _say(f"truth log: {args.truth} ({n} records)")
    st = live.status()
    print(f"cell sim run: {json.dumps(st)}", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m cell.cli.sim_live devices|run ...`` (the same commands without the rest of ``cell``)."""
    ap = argparse.ArgumentParser(prog="python -m cell.cli.sim_live", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND")
    sub.required = True
    add_sim_commands(sub)
    args = ap.parse_args(argv)
    from cell.config.dsl import ConfigError
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        for p in exc.problems:
            print(str(p), file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
