"""The camera preview: the latest frame with its detections, from the worker to a page.

Only while someone watches: the cell stamps a request time (``request``) and the worker
publishes a preview of a frame only while that stamp is younger than ``REQUEST_TTL_NS`` and
at most ``fps`` times a second, so nobody watching costs one shared read per frame.

Transport: one fixed block of shared memory (no queue: the detection queue carries only
detections) holding a JPEG and a compact JSON overlay, guarded by a seqlock — the worker
makes the sequence odd, writes, makes it even; the reader copies and retries while the
sequence was odd or changed.  ctypes stores carry no memory barriers, so on a weakly ordered
CPU the sequence alone could pass a torn copy: a CRC32 of both payloads is checked as well.

Overlay (``v`` 1), pixel coordinates of the full frame (multiply by ``scale`` for the JPEG)::

    {"v": 1, "t_exposure_ns": 123, "size": [800, 600], "scale": 0.5, "jpeg_size": [400, 300],
     "quality": 75,
     "raw": [{"label": "carton", "confidence": 0.91, "u": 412.5, "v": 230.0,
              "w": 80.2, "h": 120.4, "angle_deg": 12.5, "track_id": 7}],
     "filtered": [{"label": "carton", "confidence": 0.88, "u": 410.1, "v": 228.3,
                   "track_id": 7, "t_exposure_ns": 120}]}

``raw`` is every detector output of this frame, a rotated rectangle centred at (u, v): ``w``
along the direction ``angle_deg`` (from +u towards +v, the short edge), ``h`` across it;
``track_id`` the filter's object it was merged into (0: rejected), which the cell's tracked
targets carry too, so a display can mark on the picture what the cell tracks and picks.
``filtered`` is what the target filter sent to the cell with this frame — each object once,
when it is emitted, so most frames have none; its (u, v) is the object's best view, which
may be from an earlier frame (its own ``t_exposure_ns``).
Non-finite numbers are written as null.
"""
from __future__ import annotations

import ctypes
import json
import math
import sys
import time
import traceback
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from multiprocessing.context import SpawnContext

    import numpy as np

    from cell.core.image import Detection
    from cell.vision.detector import RawDetection
    from cell.vision.frame import Frame

JPEG_CAP = 512 * 1024
OVERLAY_CAP = 64 * 1024
REQUEST_TTL_NS = 2_000_000_000  # a request keeps previews coming this long
FALLBACK_QUALITY = (50, 30)  # re-encode at these when a JPEG does not fit JPEG_CAP
READ_TRIES = 5
OVERLAY_VERSION = 1

# Control words (int64).  The counters are never reset: they count over all worker lives.
SEQ, REQUEST, JPEG_LEN, OVERLAY_LEN, T_EXPOSURE, T_TAKEN, CRC, PRODUCED, SKIPPED, FAILED = range(10)
N_CTL = 10


@dataclass(frozen=True)
class Preview:
    """One published preview.  Shared between the callers that read the same one: read-only."""

    seq: int  # increases with every preview (and at each worker start); gaps are normal
    jpeg: bytes
    overlay: dict[str, Any]
    overlay_json: bytes  # the same overlay as sent by the worker, to pass on unparsed
    t_exposure_ns: int  # the frame's exposure, monotonic clock
    t_taken_ns: int  # when the worker published it, monotonic clock


@dataclass(frozen=True)
class PreviewStats:
    produced: int  # previews published
    skipped: int  # JPEG or overlay too large for the shared block even at low quality
    failed: int  # errors while making one (the detection loop went on)


class PreviewShm:
    """The shared block: created in the cell, handed to the worker when it is spawned.

    The worker writes (``PreviewWriter``); the cell requests, resets and reads.
    """

    def __init__(self, ctx: SpawnContext) -> None:
        self.ctl = ctx.Array("q", N_CTL, lock=False)
        self.buf = ctx.Array("B", JPEG_CAP + OVERLAY_CAP, lock=False)

    def request(self, now_ns: int | None = None) -> None:
        now = time.monotonic_ns()
        # never in the future: a stamp from another clock would keep the worker busy for good
        self.ctl[REQUEST] = now if now_ns is None else min(int(now_ns), now)

    def reset(self) -> int:
        """Forget the last preview (only while no worker runs); the floor of the next ``seq``.

        The sequence moves on instead of back to 0, so a preview of an earlier worker life
        can never be taken for a new one.
        """
        ctl = self.ctl
        s = int(ctl[SEQ])
        base = s + 2 - (s & 1)  # even, past anything a killed writer left
        ctl[SEQ] = base + 1
        ctl[JPEG_LEN] = 0
        ctl[OVERLAY_LEN] = 0
        ctl[SEQ] = base + 2
        return (base + 2) // 2

    def stats(self) -> PreviewStats:
        c = self.ctl
        return PreviewStats(int(c[PRODUCED]), int(c[SKIPPED]), int(c[FAILED]))

    def read(self, last: Preview | None = None) -> Preview | None:
        """The latest preview, or None; ``last`` is returned as is while it is still current.

        Never blocks: after ``READ_TRIES`` copies that raced the writer it gives ``last``.
        """
        ctl, addr = self.ctl, ctypes.addressof(self.buf)
        for i in range(READ_TRIES):
            if i:
                time.sleep(0.0002)  # a write takes well under a millisecond
            s1 = int(ctl[SEQ])
            if s1 & 1:
                continue
            if last is not None and s1 // 2 == last.seq:
                return last
            nj, no = int(ctl[JPEG_LEN]), int(ctl[OVERLAY_LEN])
            t_exp, t_taken, crc = int(ctl[T_EXPOSURE]), int(ctl[T_TAKEN]), int(ctl[CRC])
            if nj == 0:
                if int(ctl[SEQ]) == s1:
                    return None
                continue
            if not (0 < nj <= JPEG_CAP and 0 < no <= OVERLAY_CAP):
                continue
            jpeg = ctypes.string_at(addr, nj)
            ov = ctypes.string_at(addr + JPEG_CAP, no)
            if int(ctl[SEQ]) != s1 or zlib.crc32(ov, zlib.crc32(jpeg)) != crc:
                continue
            try:
                overlay = json.loads(ov)
            except ValueError:
                continue
            return Preview(s1 // 2, jpeg, overlay, ov, t_exp, t_taken)
        return last


def _num(x: float, nd: int) -> float | None:
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def overlay_bytes(frame: Frame, size: tuple[int, int], scale: float,
                  jpeg_size: tuple[int, int], quality: int,
                  raws: Sequence[RawDetection], dets: Sequence[Detection],
                  tracks: Mapping[int, int] | None = None) -> bytes:
    """The overlay JSON (schema in the module docstring), compact UTF-8; ``tracks`` maps a raw
    detection (``id()``) to the filter's object it joined (``TargetFilter.frame_tracks``)."""
    tracks = tracks or {}
    o = {
        "v": OVERLAY_VERSION,
        "t_exposure_ns": int(frame.t_exposure_ns),
        "size": [int(size[0]), int(size[1])],
        "scale": _num(scale, 6),
        "jpeg_size": [int(jpeg_size[0]), int(jpeg_size[1])],
        "quality": int(quality),
        "raw": [{"label": r.label, "confidence": _num(r.confidence, 3), "u": _num(r.cx, 1),
                 "v": _num(r.cy, 1), "w": _num(r.width_px, 1), "h": _num(r.length_px, 1),
                 "angle_deg": _num(r.angle_deg, 1), "track_id": int(tracks.get(id(r), 0))} for r in raws],
        "filtered": [{"label": d.label, "confidence": _num(d.confidence, 3), "u": _num(d.u, 1),
                      "v": _num(d.v, 1), "track_id": int(d.track_id),
                      "t_exposure_ns": int(d.t_exposure_ns)} for d in dets],
    }
    return json.dumps(o, separators=(",", ":"), allow_nan=False).encode("utf-8")


def encode_jpeg(image: np.ndarray, max_px: int, quality: int
                ) -> tuple[bytes | None, float, tuple[int, int], int]:
    """Downscale (longest side ≤ ``max_px``) and encode; grey (H, W) / (H, W, 1) or BGR.

    Returns ``(jpeg or None when it fits JPEG_CAP at no quality, scale, (w, h) encoded,
    quality used)``.
    """
    import cv2  # the worker has it loaded; the cell side never encodes

    h, w = int(image.shape[0]), int(image.shape[1])
    scale = min(1.0, max_px / max(h, w)) if max_px > 0 else 1.0
    if scale < 1.0:
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    else:
        size = (w, h)
    for q in (quality, *(f for f in FALLBACK_QUALITY if f < quality)):
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(q)])
        if not ok:
            raise ValueError(f"JPEG encoding failed for an image {image.shape} {image.dtype}")
        if buf.size <= JPEG_CAP:
            return buf.tobytes(), scale, size, int(q)
    return None, scale, size, int(q)


class PreviewWriter:
    """The worker's side: publishes a preview of a frame when one is wanted and due."""

    def __init__(self, shm: PreviewShm, fps: float, max_px: int, quality: int) -> None:
        self.shm = shm
        self.period_ns = int(1e9 / fps) if fps > 0 else 0  # 0: previews off
        self.max_px = int(max_px)
        self.quality = int(quality)
        self._last_ns = -(1 << 62)
        self._told = False

    def offer(self, frame: Frame, raws: Sequence[RawDetection], dets: Sequence[Detection],
              tracks: Mapping[int, int] | None = None) -> None:
        """Called once per detected frame; never raises into the detection loop."""
        if not self.period_ns:
            return
        try:
            now = time.monotonic_ns()
            req = int(self.shm.ctl[REQUEST])
            if not req or now - req >= REQUEST_TTL_NS or now - self._last_ns < self.period_ns:
                return
            self._last_ns = now
            self._publish(frame, raws, dets, tracks)
        except Exception:  # noqa: BLE001 - counted, never fatal; the first one printed for the log
            self.shm.ctl[FAILED] += 1
            if not self._told:
                self._told = True
                print("vision preview failed (further failures only counted):", file=sys.stderr)
                traceback.print_exc()

    def _publish(self, frame: Frame, raws: Sequence[RawDetection], dets: Sequence[Detection],
                 tracks: Mapping[int, int] | None = None) -> None:
        img = frame.image
        jpeg, scale, jsize, q = encode_jpeg(img, self.max_px, self.quality)
        ov = overlay_bytes(frame, (int(img.shape[1]), int(img.shape[0])), scale, jsize, q, raws, dets, tracks)
        ctl = self.shm.ctl
        if jpeg is None or len(ov) > OVERLAY_CAP:
            ctl[SKIPPED] += 1
            return
        crc = zlib.crc32(ov, zlib.crc32(jpeg))
        addr = ctypes.addressof(self.shm.buf)
        # Everything that can fail is done: the odd window holds copies and stores only.
        s = int(ctl[SEQ])
        base = s + (s & 1)
        ctl[SEQ] = base + 1
        try:
            ctypes.memmove(addr, jpeg, len(jpeg))
            ctypes.memmove(addr + JPEG_CAP, ov, len(ov))
            ctl[JPEG_LEN] = len(jpeg)
            ctl[OVERLAY_LEN] = len(ov)
            ctl[T_EXPOSURE] = int(frame.t_exposure_ns)
            ctl[T_TAKEN] = time.monotonic_ns()
            ctl[CRC] = crc
        finally:
            ctl[SEQ] = base + 2
        ctl[PRODUCED] += 1
