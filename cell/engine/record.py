"""Recording of every scan's input image, ``now`` and output image, and replay.

File format: an 8-byte magic, then length-prefixed frames ``[u32 length][u32 crc32][payload]``.
The first frame is the header (configuration and calibration the controller was built
with); every further frame is one scan ``(now_ns, input, output)``.  Frames are pickled
dataclasses, so values round-trip bit for bit.  A crash mid-write leaves a torn last frame,
which the reader detects (short read or bad CRC) and ignores: everything up to the last
complete record survives.  Writing happens on a background thread, never in the scan.
"""
from __future__ import annotations

import collections
import pickle
import struct
import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator

from cell.core.image import InputImage, OutputImage

MAGIC = b"CELLREC1"
_HEAD = struct.Struct("<II")


@dataclass(frozen=True)
class ScanRecord:
    index: int
    now_ns: int
    input: InputImage
    output: OutputImage


def _frame(obj: Any) -> bytes:
    payload = pickle.dumps(obj, protocol=5)
    return _HEAD.pack(len(payload), zlib.crc32(payload)) + payload


class Recorder:
    """Appends scans from the scan thread (cheap: a deque append) and writes them elsewhere."""

    def __init__(self, path: Path | str, header: dict[str, Any], flush_every: int = 250):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._f: BinaryIO = open(self.path, "ab")
        if new:
            self._f.write(MAGIC + _frame({"kind": "header", **header}))
            self._f.flush()
        self._queue: collections.deque[tuple[int, InputImage, OutputImage]] = collections.deque()
        self._flush_every = flush_every
        self._wake = threading.Event()
        self._stop = False
        self.written = 0
        self._thread = threading.Thread(target=self._loop, name="recorder", daemon=True)
        self._thread.start()

    def add(self, now_ns: int, inp: InputImage, out: OutputImage) -> None:
        self._queue.append((now_ns, inp, out))
        if len(self._queue) >= self._flush_every:
            self._wake.set()

    def _drain(self) -> None:
        chunks = []
        while self._queue:
            chunks.append(_frame(self._queue.popleft()))
        if chunks:
            self._f.write(b"".join(chunks))
            self._f.flush()
            self.written += len(chunks)

    def _loop(self) -> None:
        while not self._stop:
            self._wake.wait(0.2)
            self._wake.clear()
            self._drain()

    def close(self) -> None:
        self._stop = True
        self._wake.set()
        self._thread.join(timeout=5.0)
        self._drain()
        self._f.close()


@dataclass
class Recording:
    header: dict[str, Any]
    records: list[ScanRecord]
    torn_tail: bool  # the file ended in an incomplete or corrupt frame (crash mid-write)


def read_recording(path: Path | str) -> Recording:
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise ValueError(f"{path}: not a cell recording (bad magic); record with paths.record in cell.yaml")
        frames = list(_frames(f))
    torn = bool(frames and frames[-1] is None)
    objs = [fr for fr in frames if fr is not None]
    if not objs or not isinstance(objs[0], dict) or objs[0].get("kind") != "header":
        raise ValueError(f"{path}: the recording has no header frame")
    recs = [ScanRecord(i, now, inp, out) for i, (now, inp, out) in enumerate(objs[1:])]
    return Recording(objs[0], recs, torn)


def _frames(f: BinaryIO) -> Iterator[Any]:
    while True:
        head = f.read(_HEAD.size)
        if not head:
            return
        if len(head) < _HEAD.size:
            yield None
            return
        length, crc = _HEAD.unpack(head)
        payload = f.read(length)
        if len(payload) < length or zlib.crc32(payload) != crc:
            yield None
            return
        yield pickle.loads(payload)


@dataclass(frozen=True)
class ReplayResult:
    scans: int
    first_difference: int | None  # index of the first scan whose output differs
    expected: OutputImage | None = None
    got: OutputImage | None = None
    torn_tail: bool = False


def replay(rec: Recording, step: Callable[[InputImage, int], OutputImage]) -> ReplayResult:
    """Re-run ``step`` over the recorded inputs; compare outputs value for value, every float
    to the bit (NaN-safe, -0.0 is not 0.0).  By their repr, not their pickles: two equal images
    pickle differently when one shares an object the other holds twice (pickle's memo)."""
    for r in rec.records:
        out = step(r.input, r.now_ns)
        if out is not r.output and repr(out) != repr(r.output):
            return ReplayResult(len(rec.records), r.index, r.output, out, rec.torn_tail)
    return ReplayResult(len(rec.records), None, torn_tail=rec.torn_tail)
