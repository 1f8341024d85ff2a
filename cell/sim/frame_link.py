"""Frame link: the simulator's camera frames streamed to the vision worker over a socket.

Wire format (little endian), one message per frame, no handshake::

    header  32 bytes  struct "<4sQqHHHHI"
            magic b"CFR1", seq (uint64, 1-based, per server), t_exposure_ns (int64,
            time.monotonic_ns() of the middle of the exposure -- the host clock, shared by
            simulator and controller on one machine), height, width, channels (uint16),
            reserved (uint16, 0), payload length (uint32)
    payload height*width*channels bytes, raw BGR (uint8), row major

The server is TCP on loopback (``("127.0.0.1", port)``, port 0 = any free port) or a Unix
socket (a path).  Each client has a one-frame slot and its own sender thread: a client that
falls behind gets the newest frame and the frames it missed are counted as dropped, so a slow
vision worker never makes the simulator wait, and never sees old frames.  The matching client
is :class:`cell.vision.source_net.NetFrameSource`.
"""
from __future__ import annotations

import os
import socket
import struct
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAGIC = b"CFR1"
HEADER = struct.Struct("<4sQqHHHHI")
DEFAULT_FRAME_PORT = 43100
MAX_PAYLOAD = 64 * 1024 * 1024  # a client refuses bigger (a corrupt header, not a frame)

Address = tuple[str, int] | str  # (host, port) for TCP, a filesystem path for a Unix socket


def pack_header(seq: int, t_exposure_ns: int, height: int, width: int, channels: int, length: int) -> bytes:
    return HEADER.pack(MAGIC, seq, t_exposure_ns, height, width, channels, 0, length)


def unpack_header(data: bytes) -> tuple[int, int, int, int, int, int]:
    """(seq, t_exposure_ns, height, width, channels, length); ValueError if it is not a frame header."""
    magic, seq, t_exp, h, w, c, _res, n = HEADER.unpack(data)
    if magic != MAGIC:
        raise ValueError(f"bad frame magic {magic!r}")
    if n != h * w * c or n > MAX_PAYLOAD:
        raise ValueError(f"frame payload {n} bytes does not match {h}x{w}x{c}")
    return seq, t_exp, h, w, c, n


def format_address(addr: Address) -> str:
    """``host:port`` or ``unix:PATH`` (the spelling of the live simulator's JSON line)."""
    if isinstance(addr, str):
        return f"unix:{addr}"
    return f"{addr[0]}:{addr[1]}"


def parse_address(text: str) -> Address:
    """Inverse of :func:`format_address`; also accepts a bare path (contains ``/``)."""
    if text.startswith("unix:"):
        return text[5:]
    if "/" in text and ":" not in text:
        return text
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"frame address {text!r}: expected host:port or unix:PATH")
    return host, int(port)


@dataclass
class ClientStats:
    peer: str
    sent: int = 0
    dropped: int = 0  # frames replaced in the slot before they could be sent


class _Client:
    def __init__(self, sock: socket.socket, peer: str, server: "FrameServer"):
        self.sock = sock
        self.stats = ClientStats(peer)
        self._server = server
        self._cond = threading.Condition()
        self._slot: tuple[bytes, memoryview] | None = None
        self._closed = False
        self.thread = threading.Thread(target=self._run, name=f"frames->{peer}", daemon=True)

    def offer(self, msg: tuple[bytes, memoryview]) -> None:
        with self._cond:
            if self._slot is not None:
                self.stats.dropped += 1
            self._slot = msg
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def _run(self) -> None:
        try:
            while True:
                with self._cond:
                    while self._slot is None and not self._closed:
                        self._cond.wait()
                    if self._closed:
                        return
                    header, payload = self._slot  # type: ignore[misc]
                    self._slot = None
                self.sock.sendall(header)
                self.sock.sendall(payload)
                self.stats.sent += 1
        except OSError:
            pass  # the client went away
        finally:
            try:
                self.sock.close()
            except OSError:
                pass
            self._server._forget(self)


class FrameServer:
    """Accepts clients and fans out every :meth:`publish`-ed frame (newest wins per client)."""

    def __init__(self, address: Address = ("127.0.0.1", 0), sndbuf: int = 1024 * 1024):
        self.requested = address
        self.sndbuf = sndbuf
        self.address: Address | None = None
        self.published = 0
        self._lock = threading.Lock()
        self._clients: list[_Client] = []
        self._finished: list[ClientStats] = []
        self._lsock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._seq = 0

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> Address:
        """Bind and accept in a thread; returns the bound address."""
        if self._lsock is not None:
            return self.address  # type: ignore[return-value]
        addr = self.requested
        if isinstance(addr, str):
            p = Path(addr)
            if p.exists() and p.is_socket():
                p.unlink()  # a stale socket from a killed run
            ls = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            ls.bind(addr)
            self.address = addr
        else:
            ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            ls.bind(addr)
            h, port = ls.getsockname()[:2]
            self.address = (h, port)
        ls.listen(8)
        ls.settimeout(0.1)
        self._lsock = ls
        self._stop.clear()
        self._thread = threading.Thread(target=self._accept, name="frame server", daemon=True)
        self._thread.start()
        return self.address

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._lsock is not None:
            self._lsock.close()
            self._lsock = None
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            c.close()
        for c in clients:
            c.thread.join(1.0)
        if isinstance(self.address, str):
            try:
                os.unlink(self.address)
            except OSError:
                pass

    def __enter__(self) -> "FrameServer":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _accept(self) -> None:
        assert self._lsock is not None
        while not self._stop.is_set():
            try:
                s, peer = self._lsock.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            if s.family == socket.AF_INET:
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            # a small kernel buffer (Linux doubles it: ~1.5 frames of 800x600) keeps "newest frame"
            # honest: frames wait in our one-frame slot, where a newer one replaces them, not in the kernel
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.sndbuf)
            s.settimeout(None)
            c = _Client(s, format_address(peer) if peer else "unix", self)
            with self._lock:
                self._clients.append(c)
            c.thread.start()

    def _forget(self, c: _Client) -> None:
        with self._lock:
            if c in self._clients:
                self._clients.remove(c)
                self._finished.append(c.stats)

    # -- frames ---------------------------------------------------------------------------
    def publish(self, image: np.ndarray, t_exposure_ns: int, seq: int | None = None) -> int:
        """Hand one BGR frame to every connected client (never blocks); returns its seq."""
        img = np.ascontiguousarray(image, dtype=np.uint8)
        if img.ndim == 2:
            img = img[:, :, None]
        h, w, c = img.shape
        self._seq = self._seq + 1 if seq is None else int(seq)
        payload = memoryview(img.tobytes())  # one copy shared by all clients; the caller may reuse img
        msg = (pack_header(self._seq, int(t_exposure_ns), h, w, c, len(payload)), payload)
        with self._lock:
            clients = list(self._clients)
            self.published += 1
        for cl in clients:
            cl.offer(msg)
        return self._seq

    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def stats(self) -> dict[str, object]:
        with self._lock:
            live = [c.stats for c in self._clients]
            done = list(self._finished)
        return {"address": format_address(self.address) if self.address else None,
                "published": self.published, "clients": len(live),
                "sent": sum(s.sent for s in live + done), "dropped": sum(s.dropped for s in live + done),
                "per_client": [{"peer": s.peer, "sent": s.sent, "dropped": s.dropped} for s in live]}


__all__ = ["Address", "DEFAULT_FRAME_PORT", "FrameServer", "HEADER", "MAGIC", "format_address",
           "pack_header", "parse_address", "unpack_header"]
