"""Simulated Modbus peers: the plant's devices served by pymodbus over TCP and RTU (pty).

One asyncio loop in a thread serves every unit of the reference cell (encoder 10, drive 6,
gripper 2, vacuum 3) with the same profiles the drivers use (the gripper as the RM-Axis peer of
:mod:`cell.sim.plant_devices`: its coils, command table and start edge).  A single write
(function 5 or 6) is answered with the echo of the request, as Modbus requires, whatever the
register reads afterwards (the encoder's zero register reads 0 again):

* Modbus TCP on loopback (port 0 = any free port; the bound address is reported);
* Modbus RTU over a pseudo-terminal: two pty pairs joined by a "cable" thread that delays
  each chunk by its wire time at the configured baud rate (a pty itself has no baud rate),
  so the RTU client sees real serial framing and realistic timing.

Fault injection for tests: :meth:`DevicesHandle.freeze` (a unit, or all, stops answering)
and :meth:`DevicesHandle.inject_exception` (a unit answers with a Modbus exception code).
The plant's own faults (drive fault, encoder jump) are on :class:`~cell.sim.plant_devices.Plant`.
"""
from __future__ import annotations

import asyncio
import os
import select
import threading
import time
import tty
from dataclasses import dataclass, field
from typing import Sequence

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice
from pymodbus.simulator.simutils import SimUtils

from cell.io.profile import Profile, Register, load_profile  # pure config schema, no drivers
from cell.sim.plant_devices import Plant, RMAxisPeer

REFERENCE_PEERS: tuple[tuple[str, int], ...] = (
    ("encoder-ref", 10), ("vfd-ref", 6), ("rmaxis-ref", 2), ("vacuum-ref", 3))
SINGLE_WRITES = (5, 6)  # answered with the request's echo


@dataclass
class _Faults:
    frozen_all: bool = False
    frozen: set[int] = field(default_factory=set)
    exceptions: dict[int, int] = field(default_factory=dict)

    def is_frozen(self, unit: int) -> bool:
        return self.frozen_all or unit in self.frozen


def _before_request(unit: int, plant: Plant, faults: _Faults, realtime: bool) -> ExcCodes | None:
    """The exception injected for ``unit``, else None once a real-time plant is brought to now."""
    code = faults.exceptions.get(unit)
    if code:
        return ExcCodes(code)
    if realtime:
        plant.advance(time.monotonic_ns())
    return None


def _sim_device(unit: int, profile: Profile, plant: Plant, faults: _Faults, realtime: bool) -> SimDevice:
    regs = sorted(profile.registers.values(), key=lambda r: r.address)
    data = [SimData(r.address, count=r.count, values=0, datatype=DataType.REGISTERS,
                    readonly=not r.writable) for r in regs]
    kind = profile.kind

    async def action(fc: int, start: int, address: int, count: int,
                     registers: list[int], set_values: list[int] | list[bool] | None) -> ExcCodes | None:
        if (injected := _before_request(unit, plant, faults, realtime)) is not None:
            return injected
        end = address + count
        touched: list[Register] = [r for r in regs if r.address < end and r.address + r.count > address]
        if set_values is None:
            if fc in SINGLE_WRITES:
                return None  # the read-back of a single write: echo what was written
            for r in touched:
                value = plant.read(kind, r.name)
                words = r.encode_raw(r.value_of(value) if isinstance(value, str) else r.raw_of(float(value)))
                off = r.address - start
                registers[off:off + r.count] = words
            return None
        for r in touched:
            if r.address < address or r.address + r.count > end:
                return ExcCodes.ILLEGAL_ADDRESS  # half of a 32-bit value
            words = [int(v) for v in set_values[r.address - address:r.address - address + r.count]]
            raw = r.decode_raw(words)
            value: float | int | str = (r.name_of(raw) or raw) if r.values else r.decode(words)
            if not plant.write(kind, r.name, value):
                return ExcCodes.ILLEGAL_VALUE
        return None

    return SimDevice(unit, simdata=data, action=action)


def _rmaxis_device(unit: int, peer: RMAxisPeer, plant: Plant, faults: _Faults, realtime: bool) -> SimDevice:
    """The RM-Axis peer with its own tables: coils by bit, holding, input registers."""
    coils = [SimData(a, values=False, datatype=DataType.BITS) for a in peer.coil_addresses()]
    holding = [SimData(a, count=n, values=0, datatype=DataType.REGISTERS) for a, n in peer.holding_blocks()]
    inputs = [SimData(a, count=n, values=0, datatype=DataType.REGISTERS, readonly=True)
              for a, n in peer.input_blocks()]
    # the SDK reads no discrete inputs, but pymodbus wants a block for each table
    discrete = [SimData(0, values=False, datatype=DataType.BITS)]

    async def action(fc: int, start: int, address: int, count: int,
                     registers: list[int], set_values: list[int] | list[bool] | None) -> ExcCodes | None:
        if (injected := _before_request(unit, plant, faults, realtime)) is not None:
            return injected
        if fc == 2:
            return None
        if set_values is not None:
            for i, v in enumerate(set_values):
                if fc in (5, 15):
                    peer.write_coil(address + i, bool(v))
            if fc not in (5, 15):
                peer.write_holding(address, [int(v) for v in set_values])
            return None
        if fc in SINGLE_WRITES:
            return None  # the read-back of a single write: echo what was written
        if fc == 1:  # ``registers`` is the coil block packed 16 to a word, from coil 16·start
            bits = SimUtils.registersToBits(registers)
            for a in peer.coil_addresses():
                bits[a - 16 * start] = peer.coil(a)
            registers[:] = SimUtils.bitsToRegisters(bits)
            return None
        off = address - start
        read = peer.read_input if fc == 4 else peer.read_holding
        registers[off:off + count] = read(address, count)
        return None

    return SimDevice(unit, simdata=(coils, discrete, holding, inputs), action=action)


class PtyCable:
    """Two pty pairs joined back to back: ``server_path`` <-> ``client_path``.

    Each chunk is delivered after its wire time (10 bits per byte at ``baud``), one
    direction at a time per line, like a half-duplex RS485 pair.  ``baud`` 0 = no delay.
    """

    def __init__(self, baud: int = 38400):
        self.baud = baud
        self._ma, self._sa = os.openpty()
        self._mb, self._sb = os.openpty()
        for fd in (self._sa, self._sb):
            tty.setraw(fd)  # no echo / line editing before pyserial opens it
        self.server_path = os.ttyname(self._sa)
        self.client_path = os.ttyname(self._sb)
        self._stop = threading.Event()
        self._free_at = [0.0, 0.0]
        self._thread = threading.Thread(target=self._run, name="pty cable", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        pair = {self._ma: self._mb, self._mb: self._ma}
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(list(pair), [], [], 0.05)
            except (OSError, ValueError):
                return
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                if not data:
                    continue
                if self.baud:
                    i = 0 if fd == self._ma else 1
                    start = max(time.monotonic(), self._free_at[i])
                    done = start + len(data) * 10.0 / self.baud
                    self._free_at[i] = done
                    delay = done - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                try:
                    os.write(pair[fd], data)
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        for fd in (self._ma, self._sa, self._mb, self._sb):
            try:
                os.close(fd)
            except OSError:
                pass


@dataclass
class DevicesHandle:
    tcp_address: tuple[str, int] | None
    rtu_path: str | None  # the client end of the pty cable
    units: dict[int, str]  # unit id -> profile name
    _loop: asyncio.AbstractEventLoop
    _thread: threading.Thread
    _servers: list
    _cable: PtyCable | None
    _faults: _Faults

    def freeze(self, units: Sequence[int] | None = None, on: bool = True) -> None:
        """Stop answering (requests are swallowed) for ``units``, or every unit if None."""
        if units is None:
            self._faults.frozen_all = on
            if not on:
                self._faults.frozen.clear()
        elif on:
            self._faults.frozen.update(units)
        else:
            self._faults.frozen.difference_update(units)

    def inject_exception(self, unit: int, code: int | None) -> None:
        """Answer every request to ``unit`` with Modbus exception ``code`` (None = stop)."""
        if code:
            self._faults.exceptions[unit] = int(code)
        else:
            self._faults.exceptions.pop(unit, None)

    def describe(self) -> dict[str, str]:
        out: dict[str, str] = {}
        if self.tcp_address:
            out["modbus"] = f"{self.tcp_address[0]}:{self.tcp_address[1]}"
        if self.rtu_path:
            out["rtu"] = self.rtu_path
        return out

    def stop(self) -> None:
        async def _shutdown() -> None:
            for srv in self._servers:
                try:
                    await srv.shutdown()
                except Exception:
                    pass
        if self._thread.is_alive():
            fut = asyncio.run_coroutine_threadsafe(_shutdown(), self._loop)
            try:
                fut.result(2.0)
            except Exception:
                pass
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(2.0)
        if self._cable is not None:
            self._cable.close()


def _unit_of(framer: FramerType):  # type: ignore[no-untyped-def]
    if framer == FramerType.SOCKET:
        return lambda data: data[6] if len(data) > 6 else -1
    return lambda data: data[0] if data else -1


def more_robot_peers(k: int) -> tuple[tuple[str, int], ...]:
    """Robot ``k``'s tool peers (k >= 1) on a line of robots: the reference gripper and vacuum
    on the units ten further per robot (``cell.config.robots.replicate`` names the same)."""
    return (("rmaxis-ref", 2 + 10 * k), ("vacuum-ref", 3 + 10 * k))


def serve_devices(plant: Plant, host: str = "127.0.0.1", port: int = 0, rtu: bool = True, *,
                  baud: int = 38400, realtime: bool = True,
                  peers: Sequence[tuple[str, int]] = REFERENCE_PEERS,
                  more: Sequence[tuple[Plant, Sequence[tuple[str, int]]]] = ()) -> DevicesHandle:
    """Start the simulated peers in a background thread; returns once they listen.

    ``peers`` are (profile name or path, unit id).  ``realtime`` advances the plant to
    ``time.monotonic_ns()`` before each request (live runs); a lockstep world passes False
    and calls ``plant.advance`` itself.  ``more``: further plants (the tool devices of more
    robots along a line) with their own peers, on the same bus.
    """
    faults = _Faults()
    profiles = [(load_profile(name), unit, plant) for name, unit in peers]
    profiles += [(load_profile(name), unit, other) for other, its in more for name, unit in its]
    # one RM-Axis per unit, shared by the TCP and RTU servers (its command table is memory)
    rmaxis = {u: RMAxisPeer(pl, p) for p, u, pl in profiles if p.kind == "gripper"}
    cable = PtyCable(baud) if rtu else None
    loop = asyncio.new_event_loop()
    started = threading.Event()
    servers: list = []
    result: dict[str, object] = {}

    def trace(framer: FramerType):  # type: ignore[no-untyped-def]
        unit_of = _unit_of(framer)

        def trace_packet(sending: bool, data: bytes) -> bytes:
            if sending and faults.is_frozen(unit_of(data)):
                return b""  # swallow the answer: the peer "stopped answering"
            return data
        return trace_packet

    async def _start() -> None:
        def devs() -> list[SimDevice]:
            return [_rmaxis_device(u, rmaxis[u], pl, faults, realtime) if u in rmaxis
                    else _sim_device(u, p, pl, faults, realtime) for p, u, pl in profiles]
        tcp = ModbusTcpServer(devs(), address=(host, port), trace_packet=trace(FramerType.SOCKET))
        await tcp.serve_forever(background=True)
        servers.append(tcp)
        sock = tcp.transport.sockets[0]  # type: ignore[union-attr]
        result["tcp"] = sock.getsockname()[:2]
        if cable is not None:
            ser = ModbusSerialServer(devs(), port=cable.server_path, baudrate=baud,
                                     trace_packet=trace(FramerType.RTU))
            await ser.serve_forever(background=True)
            servers.append(ser)

    def _run() -> None:
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(_start())
        except Exception as exc:  # report to the caller instead of dying silently
            result["error"] = exc
            started.set()
            return
        started.set()
        loop.run_forever()
        loop.close()

    thread = threading.Thread(target=_run, name="sim modbus peers", daemon=True)
    thread.start()
    started.wait(10.0)
    if "error" in result or "tcp" not in result:
        if cable is not None:
            cable.close()
        raise RuntimeError(f"simulated Modbus peers failed to start: {result.get('error', 'timeout')}")
    addr = result["tcp"]
    return DevicesHandle(tcp_address=(str(addr[0]), int(addr[1])),  # type: ignore[index]
                         rtu_path=cable.client_path if cable else None,
                         units={u: p.name for p, u, _ in profiles}, _loop=loop, _thread=thread,
                         _servers=servers, _cable=cable, _faults=faults)


__all__ = ["DevicesHandle", "PtyCable", "REFERENCE_PEERS", "more_robot_peers", "serve_devices"]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m cell.sim.modbus_server``: serve the reference peers until stdin closes or SIGTERM."""
    import argparse
    import json
    import signal
    import sys

    ap = argparse.ArgumentParser(prog="python -m cell.sim.modbus_server", description=__doc__.split("\n")[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0, help="Modbus TCP port (0 = any free port)")
    ap.add_argument("--no-rtu", action="store_true", help="do not serve RTU over a pty")
    ap.add_argument("--baud", type=int, default=38400, help="wire-time emulation on the pty (0 = none)")
    ap.add_argument("--json", action="store_true", help='first line: {"modbus": "host:port", "rtu": path}')
    ap.add_argument("--speed-pct", type=float, default=0.0, help="start with the belt running at this setpoint")
    args = ap.parse_args(argv)
    plant = Plant()
    if args.speed_pct:
        plant.write("conveyor", "setpoint", args.speed_pct)
        plant.write("conveyor", "command", "run_forward")
    h = serve_devices(plant, args.host, args.port, rtu=not args.no_rtu, baud=args.baud)
    if args.json:
        print(json.dumps(h.describe()), flush=True)
    else:
        for k, v in h.describe().items():
            print(f"{k}: {v}", flush=True)
        print("units: " + ", ".join(f"{u}={n}" for u, n in sorted(h.units.items())), flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    try:
        done.wait()
    except KeyboardInterrupt:
        pass
    h.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
