"""The camera preview: made only while requested, throttled, never torn, across restarts."""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import threading
import time

import cv2
import numpy as np
import pytest

from cell.core.image import Detection
from cell.vision.detector import LABELS, RawDetection, from_box, from_min_area_rect
from cell.vision.frame import Frame
from cell.vision.preview import (
    CRC,
    FAILED,
    JPEG_CAP,
    OVERLAY_CAP,
    PRODUCED,
    REQUEST,
    REQUEST_TTL_NS,
    SEQ,
    SKIPPED,
    Preview,
    PreviewShm,
    PreviewWriter,
    encode_jpeg,
)
from cell.vision.worker import SupervisorConfig, VisionSupervisor
from tests.vision.test_worker import make_config, wait_for, wait_snap

RAWS = [from_box(10, 20, 50, 100, "carton", 0.9, 3),
        from_min_area_rect(((300.0, 200.0), (40.0, 90.0), 30.0), "fruit", 0.65, 5)]
DETS = [Detection(t_exposure_ns=111, label="carton", confidence=0.88, u=30.0, v=60.0, x_mm=22.5,
                  y_mm=45.0, angle_deg=0.0, width_mm=30.0, length_mm=60.0, track_id=7)]


def _shm() -> PreviewShm:
    return PreviewShm(mp.get_context("spawn"))


def _frame(img: np.ndarray, t: int = 123_456) -> Frame:
    return Frame(img, t, t + 1, 1)


def _decoded_size(jpeg: bytes) -> tuple[int, int]:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None, "the preview JPEG does not decode"
    return int(img.shape[1]), int(img.shape[0])


def _check(p: Preview) -> None:
    """A preview is whole: JPEG decodes to the size the overlay gives, overlay of this frame."""
    ov = p.overlay
    assert json.loads(p.overlay_json) == ov
    assert _decoded_size(p.jpeg) == tuple(ov["jpeg_size"])
    assert ov["t_exposure_ns"] == p.t_exposure_ns > 0
    assert p.t_taken_ns >= p.t_exposure_ns


# -- in this process: the writer and reader on their own ----------------------------------
@pytest.mark.parametrize("shape", [(600, 1000, 3), (600, 1000), (600, 1000, 1)], ids=["bgr", "grey", "grey1"])
def test_a_requested_frame_is_published_downscaled_with_its_overlay(shape):
    shm = _shm()
    w = PreviewWriter(shm, fps=4.0, max_px=400, quality=75)
    img = np.full(shape, 90, np.uint8)
    w.offer(_frame(img), RAWS, DETS)
    assert shm.read() is None and shm.stats().produced == 0  # nobody asked
    shm.request()
    w.offer(_frame(img), RAWS, DETS, {id(RAWS[1]): 7})  # the filter merged the fruit into object 7
    p = shm.read()
    assert p is not None and shm.stats().produced == 1
    _check(p)
    assert _decoded_size(p.jpeg) == (400, 240)
    ov = p.overlay
    assert ov["v"] == 1 and ov["size"] == [1000, 600] and ov["scale"] == 0.4 and ov["quality"] == 75
    r0, r1 = ov["raw"]
    assert r0 == {"label": "carton", "confidence": 0.9, "u": 30.0, "v": 60.0, "w": 40.0, "h": 80.0,
                  "angle_deg": 0.0, "track_id": 0}
    assert r1["track_id"] == 7
    assert r1["label"] == "fruit" and r1["confidence"] == 0.65 and (r1["w"], r1["h"]) == (40.0, 90.0)
    assert r1["angle_deg"] == 30.0 and (r1["u"], r1["v"]) == (300.0, 200.0)
    assert ov["filtered"] == [{"label": "carton", "confidence": 0.88, "u": 30.0, "v": 60.0, "track_id": 7,
                           "t_exposure_ns": 111}]
    assert shm.read(p) is p  # unchanged: the same object, no copy


def test_throttled_to_fps_and_only_while_the_request_is_fresh():
    shm = _shm()
    w = PreviewWriter(shm, fps=4.0, max_px=200, quality=75)
    img = np.zeros((100, 200, 3), np.uint8)
    shm.request()
    for _ in range(50):  # much faster than 4 Hz
        w.offer(_frame(img), [], [])
    assert shm.stats().produced == 1
    shm.request(time.monotonic_ns() - REQUEST_TTL_NS - 1)  # the last viewer left > 2 s ago
    w._last_ns = -(1 << 62)  # due again: only the stale request holds it back
    w.offer(_frame(img), [], [])
    assert shm.stats().produced == 1
    shm.request(time.monotonic_ns() + 10**12)  # a stamp from the future is clamped to now
    assert shm.ctl[REQUEST] <= time.monotonic_ns()
    off = PreviewWriter(shm, fps=0.0, max_px=200, quality=75)
    off.offer(_frame(img), [], [])
    assert shm.stats().produced == 1


def test_a_jpeg_too_large_is_re_encoded_lower_or_skipped_and_counted():
    shm = _shm()
    shm.request()
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (1000, 1000, 3), dtype=np.uint8)  # ~590 KiB at quality 75
    PreviewWriter(shm, fps=4.0, max_px=1000, quality=75).offer(_frame(noise), [], [])
    p = shm.read()
    assert p is not None and len(p.jpeg) <= JPEG_CAP and p.overlay["quality"] < 75
    huge = rng.integers(0, 256, (1800, 1800, 3), dtype=np.uint8)  # over the block at any quality
    jpeg, scale, size, _q = encode_jpeg(huge, 2000, 75)
    assert jpeg is None and scale == 1.0 and size == (1800, 1800)
    PreviewWriter(shm, fps=4.0, max_px=2000, quality=75).offer(_frame(huge), [], [])
    assert shm.stats().skipped == 1 and shm.stats().produced == 1
    assert shm.read(p) is p  # the previous preview stays


def test_a_failure_is_counted_and_never_raised():
    shm = _shm()
    shm.request()
    w = PreviewWriter(shm, fps=100.0, max_px=200, quality=75)
    w.offer(Frame("not an image", 1, 1, 1), [], [])  # type: ignore[arg-type]
    assert shm.ctl[FAILED] == 1 and shm.ctl[SEQ] % 2 == 0 and shm.read() is None
    bad = RawDetection("x", float("nan"), 0, (0, 0, 1, 1), 1.0, 1.0, 1.0, 1.0, float("inf"))
    time.sleep(0.02)
    w.offer(_frame(np.zeros((50, 50), np.uint8)), [bad], [])
    p = shm.read()
    assert p is not None and p.overlay["raw"][0]["confidence"] is None  # valid JSON for a browser


def test_the_reader_refuses_a_write_in_progress_or_a_torn_copy():
    shm = _shm()
    shm.request()
    PreviewWriter(shm, fps=4.0, max_px=200, quality=75).offer(_frame(np.zeros((80, 80), np.uint8)), RAWS, [])
    good = shm.read()
    assert good is not None
    s = shm.ctl[SEQ]
    shm.ctl[SEQ] = s + 1  # the writer is in the middle
    assert shm.read() is None
    assert shm.read(good) is good  # the last whole one, not a half-written one
    shm.ctl[SEQ] = s + 2
    shm.ctl[CRC] ^= 1  # a copy whose bytes do not belong together (weak memory order)
    assert shm.read() is None
    shm.ctl[CRC] ^= 1
    assert shm.read() is not None
    floor = shm.reset()  # a new worker life: nothing yet, and never an old seq again
    assert shm.read() is None and floor > good.seq and shm.ctl[SEQ] % 2 == 0
    assert shm.ctl[PRODUCED] == 1 and shm.ctl[SKIPPED] == 0  # counters live on
    assert OVERLAY_CAP >= 64 * 1024


# -- a real spawned worker -------------------------------------------------------------------
def _cfg(**kw):
    return make_config(preview_max_px=400, **kw)


def _seq(sup: VisionSupervisor) -> int:
    p = sup.preview()
    return p.seq if p is not None else 0


def test_previews_from_the_worker_only_while_requested_and_throttled():
    with VisionSupervisor(_cfg(preview_fps=4.0), SupervisorConfig(heartbeat_timeout_s=2.0)) as sup:
        assert wait_snap(sup, lambda s: s.frames >= 10, 60.0) is not None
        assert sup.preview() is None and sup.preview_stats().produced == 0  # nobody watches

        def with_raws():
            sup.request_preview()
            p = sup.preview()
            return p if p is not None and p.overlay["raw"] else None
        p = wait_for(with_raws, 20.0)
        assert p is not None, "no preview with detections arrived"
        _check(p)
        assert _decoded_size(p.jpeg) == (400, 300)  # the synthetic camera is 800 × 600
        assert p.overlay["size"] == [800, 600] and p.overlay["scale"] == 0.5
        for r in p.overlay["raw"]:
            assert r["label"] in LABELS and 0.0 <= r["confidence"] <= 1.0
            assert 0 <= r["u"] <= 800 and 0 <= r["v"] <= 600 and r["w"] > 0 and r["h"] > 0
        for d in p.overlay["filtered"]:
            assert d["label"] in LABELS and d["track_id"] > 0

        # Rate: a viewer polling at 5 Hz for ~2 s sees at most preview_fps a second.
        s0, t0 = _seq(sup), time.monotonic()
        while time.monotonic() - t0 < 2.0:
            sup.request_preview()
            time.sleep(0.2)
        s1, dt = _seq(sup), time.monotonic() - t0
        assert 0 < s1 - s0 <= 4.0 * dt + 1, (s1 - s0, dt)

        # The viewer leaves: previews stop about REQUEST_TTL after its last request.
        t_req = time.monotonic_ns()
        sup.request_preview(t_req)
        time.sleep(3.0)
        last = sup.preview()
        assert last is not None
        assert last.t_taken_ns - t_req < REQUEST_TTL_NS + 500_000_000
        time.sleep(1.0)
        assert _seq(sup) == last.seq, "previews went on without a viewer"
        assert sup.snapshot().frames > 0 and sup.preview_stats().failed == 0


def test_a_reader_hammering_a_fast_writer_never_gets_a_torn_preview():
    with VisionSupervisor(_cfg(preview_fps=50.0), SupervisorConfig(heartbeat_timeout_s=2.0)) as sup:
        sup.request_preview()
        assert wait_for(lambda: sup.request_preview() or sup.preview(), 60.0) is not None
        stop = threading.Event()
        seen: list[set[int]] = []
        errors: list[BaseException] = []

        def keep_requesting() -> None:
            while not stop.is_set():
                sup.request_preview()
                time.sleep(0.1)

        def hammer() -> None:  # every read a fresh copy: the raw reader, no reuse
            mine: set[int] = set()
            seen.append(mine)
            try:
                while not stop.is_set():
                    p = sup._pv.read()
                    if p is not None:
                        _check(p)
                        mine.add(p.seq)
                    q = sup.preview()
                    if q is not None:
                        _check(q)
            except BaseException as e:  # noqa: BLE001 - reported below
                errors.append(e)
        threads = [threading.Thread(target=keep_requesting)] + [threading.Thread(target=hammer) for _ in range(2)]
        for t in threads:
            t.start()
        time.sleep(3.0)
        stop.set()
        for t in threads:
            t.join(5.0)
        assert not errors, errors[0]
        assert all(len(s) >= 10 for s in seen), [len(s) for s in seen]  # it really raced a writer


def test_a_restarted_worker_starts_without_a_preview_and_publishes_again():
    with VisionSupervisor(_cfg(preview_fps=10.0),
                          SupervisorConfig(heartbeat_timeout_s=2.0, backoff_s=(0.3,))) as sup:
        first = wait_for(lambda: sup.request_preview() or sup.preview(), 60.0)
        assert first is not None
        pid = sup.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        assert wait_snap(sup, lambda s: not s.alive, 10.0, 0.005) is not None
        assert sup.preview() is None  # the worker is down
        assert wait_snap(sup, lambda s: s.alive and s.restarts == 1, 10.0) is not None
        again = wait_for(lambda: sup.request_preview() or sup.preview(), 60.0)
        assert again is not None and again.seq > first.seq
        _check(again)
        assert again.t_exposure_ns > first.t_exposure_ns
