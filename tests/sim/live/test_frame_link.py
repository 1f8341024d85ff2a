"""Frame link: server fan-out, newest-frame semantics, Unix socket, reconnect, corrupt streams."""
from __future__ import annotations

import socket
import threading

import numpy as np
import pytest

from cell.sim import frame_link
from cell.sim.frame_link import FrameServer, format_address, parse_address
from cell.sim.live import live_addresses_from_json
from cell.vision import source_net
from cell.vision.frame import FrameSource
from cell.vision.source_net import NetFrameSource, open_net_source, parse_net_spec

from .conftest import wait_until


def _img(k: int, h: int = 60, w: int = 80) -> np.ndarray:
    rng = np.random.default_rng(k)
    return rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def test_both_ends_agree_on_the_wire_format() -> None:
    assert source_net.HEADER.format == frame_link.HEADER.format
    assert source_net.MAGIC == frame_link.MAGIC
    hdr = frame_link.pack_header(7, -5, 600, 800, 3, 600 * 800 * 3)
    assert frame_link.unpack_header(hdr) == (7, -5, 600, 800, 3, 600 * 800 * 3)
    with pytest.raises(ValueError):
        frame_link.unpack_header(b"XXXX" + hdr[4:])
    with pytest.raises(ValueError):
        frame_link.unpack_header(frame_link.pack_header(1, 0, 2, 2, 3, 11))


def test_frames_reach_two_clients_with_their_exposure_times() -> None:
    with FrameServer() as srv:
        addr = srv.address
        a, b = NetFrameSource(addr, timeout_s=2.0), NetFrameSource(addr, timeout_s=2.0)
        try:
            assert isinstance(a, FrameSource)
            assert wait_until(lambda: srv.clients() == 2)
            imgs = {}
            for k in range(1, 4):
                imgs[k] = _img(k)
                srv.publish(imgs[k], t_exposure_ns=1_000 + k)
                # wait for both before the next one, so none is replaced (newest-wins)
                assert wait_until(lambda: a.stats.received >= k and b.stats.received >= k)
                for src in (a, b):
                    fr = src.read()
                    assert fr is not None and fr.index == k
                    assert fr.t_exposure_ns == 1_000 + k
                    assert fr.t_capture_ns > 0
                    assert fr.image.shape == (60, 80, 3) and fr.image.dtype == np.uint8
                    assert np.array_equal(fr.image, imgs[k])
            st = srv.stats()
            assert st["published"] == 3 and st["sent"] == 6 and st["dropped"] == 0
        finally:
            a.close()
            b.close()


def test_unix_socket_and_grey_frames(tmp_path) -> None:
    path = str(tmp_path / "frames.sock")
    with FrameServer(path) as srv:
        assert format_address(srv.address) == f"unix:{path}"
        src = open_net_source(f"net:unix:{path}", timeout_s=2.0)
        try:
            assert wait_until(lambda: srv.clients() == 1)
            g = np.arange(12, dtype=np.uint8).reshape(3, 4)
            srv.publish(g, 42)
            fr = src.read()
            assert fr is not None and fr.image.shape == (3, 4, 1) and fr.image[2, 3, 0] == 11
        finally:
            src.close()


def test_a_client_that_falls_behind_gets_the_newest_frame_and_drops_are_counted() -> None:
    big = np.zeros((500, 700, 3), np.uint8)  # 1 MB: a few of them fill the socket buffers
    with FrameServer(sndbuf=64 * 1024) as srv:
        host, port = srv.address
        s = socket.create_connection((host, port))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 64 * 1024)
        try:
            assert wait_until(lambda: srv.clients() == 1)
            for k in range(1, 41):
                big[0, 0, 0] = k
                srv.publish(big, k * 10)  # never blocks, whatever the client does
            st = srv.stats()["per_client"][0]
            assert st["dropped"] > 0  # the client read nothing: frames were replaced
            # now read what comes: whatever was in flight, then the newest one, never all 40
            seqs = []
            s.settimeout(5.0)
            while not seqs or seqs[-1] < 40:
                hdr = _recv(s, frame_link.HEADER.size)
                seq, t, h, w, c, n = frame_link.unpack_header(hdr)
                payload = _recv(s, n)
                assert payload[0] == seq and t == seq * 10
                seqs.append(seq)
            assert seqs[-1] == 40 and len(seqs) < 40 and seqs == sorted(seqs)
            st = srv.stats()["per_client"][0]
            assert st["sent"] + st["dropped"] == 40
        finally:
            s.close()


def _recv(s: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        assert chunk, "server closed"
        buf += chunk
    return buf


def test_source_returns_only_the_newest_unread_frame() -> None:
    with FrameServer() as srv:
        src = NetFrameSource(srv.address, timeout_s=0.05)
        try:
            assert wait_until(lambda: srv.clients() == 1)
            for k in range(1, 6):
                srv.publish(_img(k, 4, 4), k)
                assert wait_until(lambda: src.stats.received >= k)
            fr = src.read()
            assert fr is not None and fr.index == 5 and fr.t_exposure_ns == 5
            assert src.stats.dropped_local == 4
            assert src.read() is None  # nothing new: times out, no exception
        finally:
            src.close()


def test_source_reconnects_to_a_restarted_server() -> None:
    srv = FrameServer()
    host, port = srv.start()
    src = NetFrameSource((host, port), timeout_s=2.0, backoff_max_s=0.1)
    try:
        assert wait_until(lambda: srv.clients() == 1)
        srv.publish(_img(1, 4, 4), 1)
        assert src.read() is not None
        srv.stop()
        assert wait_until(lambda: not src.stats.connected)
        srv = FrameServer((host, port))
        srv.start()
        assert wait_until(lambda: srv.clients() == 1)
        srv.publish(_img(2, 4, 4), 2)
        fr = src.read()
        assert fr is not None and fr.t_exposure_ns == 2 and fr.index == 1  # a new server counts from 1
        assert src.stats.connects >= 2
    finally:
        src.close()
        srv.stop()


def test_corrupt_stream_is_dropped_and_the_source_reconnects() -> None:
    ls = socket.socket()
    ls.bind(("127.0.0.1", 0))
    ls.listen(4)
    port = ls.getsockname()[1]
    good = frame_link.pack_header(1, 99, 2, 2, 3, 12) + bytes(12)
    conns = []

    def serve() -> None:
        for payload in (b"GARBAGE!" * 8, good):
            c, _ = ls.accept()
            c.sendall(payload)
            conns.append(c)
    t = threading.Thread(target=serve, daemon=True)
    t.start()
    src = NetFrameSource(("127.0.0.1", port), timeout_s=5.0, backoff_min_s=0.01)
    try:
        fr = src.read()
        assert fr is not None and fr.t_exposure_ns == 99
        assert src.stats.bad_frames == 1 and src.stats.connects >= 2
    finally:
        src.close()
        for c in conns:
            c.close()
        ls.close()


def test_source_never_connected_reads_none() -> None:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there
    src = NetFrameSource(("127.0.0.1", port), timeout_s=0.05)
    try:
        assert src.read() is None
        assert wait_until(lambda: src.stats.last_error.startswith("connect_failed"))
    finally:
        src.close()


def test_address_spellings() -> None:
    assert parse_net_spec("net:127.0.0.1:43100") == ("127.0.0.1", 43100)
    assert parse_net_spec("net:unix:/run/cell/frames.sock") == "/run/cell/frames.sock"
    for bad in ("127.0.0.1:1", "net:nohost", "net::12", "net:h:port"):
        with pytest.raises(ValueError):
            parse_net_spec(bad)
    assert parse_address("unix:/tmp/x") == "/tmp/x" and parse_address("/tmp/x") == "/tmp/x"
    assert parse_address("localhost:5") == ("localhost", 5)
    with pytest.raises(ValueError):
        parse_address("localhost")


def test_live_addresses_from_json() -> None:
    d = live_addresses_from_json('{"robot": "127.0.0.1:43000", "modbus": "127.0.0.1:5020", "rtu": "/dev/pts/3",'
                                 ' "frames": "127.0.0.1:43100"}\n')
    assert d == {"robot": ("127.0.0.1", 43000), "modbus": ("127.0.0.1", 5020), "rtu": "/dev/pts/3",
                 "frames": ("127.0.0.1", 43100), "camera_source": "net:127.0.0.1:43100", "more_robots": []}
    d = live_addresses_from_json('{"robot": "h:1", "modbus": "h:2", "more_robots": ["h:3", "h:4"]}')
    assert d["more_robots"] == [("h", 3), ("h", 4)]  # a line's second robot and the ones after it
    d = live_addresses_from_json('{"robot": "h:1", "modbus": "h:2", "rtu": null, "frames": "unix:/tmp/f.sock"}')
    assert d["rtu"] is None and d["frames"] == "/tmp/f.sock" and d["camera_source"] == "net:unix:/tmp/f.sock"
    assert parse_net_spec(d["camera_source"]) == "/tmp/f.sock"
    d = live_addresses_from_json('{"robot": "h:1", "modbus": "h:2", "rtu": null}')
    assert d["frames"] is None and d["camera_source"] is None
    for bad in ("", "robot: h:1", '{"robot": "h:1"}', '{"robot": "h", "modbus": "h:2"}', "[1]"):
        with pytest.raises(ValueError):
            live_addresses_from_json(bad)
