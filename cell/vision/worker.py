"""The vision worker process and its supervisor in the cell.

Worker (a spawned process): source → detector → target filter → batches of
:class:`cell.core.image.Detection` into a bounded ``multiprocessing.Queue`` with
``put_nowait``; when the queue is full it takes out the oldest batch and counts its
detections as dropped.  Liveness and counters go through shared memory (heartbeat time,
frames, drops), never through the queue, so a full queue cannot hide a live worker.

Supervisor (in the cell, no heavy work): starts the worker, watches heartbeat age and
process liveness from a small thread, kills a stuck worker, restarts it with exponential
backoff, and moves batches from the process queue into a local deque so that ``drain()``
and ``snapshot()`` in the scan's read phase never block.

The worker places nothing on the belt: detections carry their exposure time and the scan
looks up the encoder at that time.  The belt speed (mm/s) is only used to merge views of
one object across frames; the cell may update it live (``set_belt_speed``).

Preview (``cell.vision.preview``): while a viewer asks (``request_preview``) the worker also
leaves a downscaled JPEG of some frames with their detections in shared memory, which
``preview()`` reads without blocking.
"""
from __future__ import annotations

import collections
import math
import multiprocessing as mp
import os
import queue
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

from cell.core.image import Detection, Health, VisionIn
from cell.vision.detector import Detector
from cell.vision.filter import FilterConfig, PixelToPlane, TargetFilter
from cell.vision.frame import FrameSource
from cell.vision.preview import Preview, PreviewShm, PreviewStats, PreviewWriter

# Shared counters (multiprocessing.Array of int64), indices:
HB, FRAMES, DROPS, SENT, LAST_EXPOSURE, STARTED, LAST_FRAME = range(7)
N_SHARED = 7
ERR_LEN = 512


@dataclass(frozen=True)
class WorkerConfig:
    """Everything the worker needs; must be picklable (spawn context).

    ``source_factory`` and ``detector_factory`` are called inside the worker (module-level
    functions or ``functools.partial`` of them), so cameras and ONNX sessions are opened
    in the process that uses them.
    """

    source_factory: Callable[[], FrameSource]
    detector_factory: Callable[[], Detector]
    pixel_to_plane: PixelToPlane
    filter: FilterConfig = field(default_factory=FilterConfig)
    queue_size: int = 32  # batches
    heartbeat_period_s: float = 0.1
    idle_sleep_s: float = 0.005  # when the source has no frame yet
    nice: int = 10  # the worker yields the CPU to the scan and the bus loops (vision.nice)
    threads: int = 1  # OpenCV threads in the worker
    preview_fps: float = 4.0  # most previews a second while one is requested; 0: never
    preview_max_px: int = 800  # the preview JPEG's longest side
    preview_quality: int = 75  # JPEG quality (lowered when a frame does not fit the block)


def _put_drop_oldest(q: mp.Queue, item: tuple[Detection, ...], shared) -> None:
    try:
        q.put_nowait(item)
        return
    except queue.Full:
        pass
    try:
        old = q.get_nowait()
        shared[DROPS] += len(old)
    except queue.Empty:
        pass
    try:
        q.put_nowait(item)
    except queue.Full:
        shared[DROPS] += len(item)


def _die_with_parent() -> None:
    """Linux: the kernel sends this process SIGTERM when the cell's process dies, so a
    worker blocked in a camera read does not outlive a killed cell either.  (It follows the
    thread that started the worker: the cell's main thread or the supervisor's watcher, which
    both live as long as the cell.)"""
    try:
        import ctypes
        import signal as _signal

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(_signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: the loop's parent check still ends the worker


def worker_main(cfg: WorkerConfig, q: mp.Queue, shared, err, speed, stop,
                preview: PreviewShm | None = None) -> None:
    """Process entry point: runs until ``stop`` is set or the source is exhausted."""
    parent = os.getppid()
    _die_with_parent()
    try:
        if cfg.nice and os.getpriority(os.PRIO_PROCESS, 0) < cfg.nice:
            try:  # absolute, not relative to the cell's own (raising it is always allowed)
                os.setpriority(os.PRIO_PROCESS, 0, cfg.nice)
            except OSError:
                pass
        import cv2

        cv2.setNumThreads(cfg.threads)
        source = cfg.source_factory()
        detector = cfg.detector_factory()
        filt = TargetFilter(cfg.filter, cfg.pixel_to_plane)
        pv = (PreviewWriter(preview, cfg.preview_fps, cfg.preview_max_px, cfg.preview_quality)
              if preview is not None else None)
        shared[STARTED] = time.monotonic_ns()
        last_speed = math.nan
        while not stop.is_set():
            if os.getppid() != parent:  # the cell died (SIGKILL): nobody reads us any more
                break
            shared[HB] = time.monotonic_ns()
            s = speed.value
            if not math.isnan(s) and s != last_speed:
                filt.set_speed(s)
                last_speed = s
            frame = source.read()
            if frame is None:
                time.sleep(cfg.idle_sleep_s)
                continue
            raws = detector.detect(frame.image)
            dets = filt.update(raws, frame.t_exposure_ns, frame.image.shape)
            shared[FRAMES] += 1
            shared[LAST_EXPOSURE] = frame.t_exposure_ns
            shared[LAST_FRAME] = time.monotonic_ns()
            if dets:
                _put_drop_oldest(q, tuple(dets), shared)
                shared[SENT] += len(dets)
            if pv is not None:  # after the detections went out: a preview never delays them
                pv.offer(frame, raws, dets, filt.frame_tracks)
        source.close()
    except BaseException as e:  # the supervisor reports it and restarts the worker
        msg = f"{type(e).__name__}: {e}"
        err.value = msg.encode("utf-8", "replace")[: ERR_LEN - 1]
        traceback.print_exc()
        raise SystemExit(1) from None


@dataclass(frozen=True)
class SupervisorConfig:
    heartbeat_timeout_s: float = 1.0  # older heartbeat = stuck worker (killed, restarted)
    start_timeout_s: float = 30.0  # first heartbeat may take long (model load)
    backoff_s: tuple[float, ...] = (0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
    healthy_reset_s: float = 10.0  # this long healthy resets the backoff
    poll_s: float = 0.02
    buffer: int = 1024  # detections held for the scan; oldest dropped beyond


class VisionSupervisor:
    """Starts, watches and restarts the worker; the scan's non-blocking view of it."""

    def __init__(self, cfg: WorkerConfig, sup: SupervisorConfig = SupervisorConfig()) -> None:
        self.cfg = cfg
        self.sup = sup
        self._ctx = mp.get_context("spawn")
        self._shared = self._ctx.Array("q", N_SHARED, lock=False)
        self._err = self._ctx.Array("c", ERR_LEN, lock=False)
        self._speed = self._ctx.Value("d", math.nan if cfg.filter.belt_speed_mm_s is None
                                      else float(cfg.filter.belt_speed_mm_s), lock=False)
        self._stop_evt = self._ctx.Event()
        self._pv = PreviewShm(self._ctx)
        self._pv_last: Preview | None = None  # what preview() gave last, reused while current
        self._pv_floor = 0  # every preview of the current worker life has a larger seq
        self._q: mp.Queue | None = None
        self._proc = None
        self._buf: collections.deque[Detection] = collections.deque()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._running = False
        # Counters over all worker lives.
        self._frames_base = 0
        self._drops_base = 0
        self._local_drops = 0
        self._restarts = 0
        self._attempt = 0
        self._next_start_ns = 0
        self._alive = False
        self._health = Health.OFFLINE
        self._error = ""
        self._started_ns = 0
        self._last_hb = 0
        self._fps = 0.0
        self._fps_mark = (0, 0)  # (monotonic ns, frames) where the current rate window began

    # -- lifecycle -----------------------------------------------------------------
    def start(self) -> None:
        self._running = True
        self._spawn()
        self._thread = threading.Thread(target=self._watch, name="vision-supervisor", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 3.0) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout)
        self._stop_evt.set()
        self._terminate(timeout)
        self._alive = False
        self._health = Health.OFFLINE

    def __enter__(self) -> VisionSupervisor:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def pid(self) -> int | None:
        p = self._proc
        return p.pid if p is not None else None

    def set_belt_speed(self, mm_s: float) -> None:
        """Belt speed for merging (mm/s, from the encoder); read by the worker per frame."""
        self._speed.value = float(mm_s)

    # -- preview (web page threads; never the scan) -------------------------------------
    def request_preview(self, now_ns: int | None = None) -> None:
        """Someone watches: the worker makes previews until this is ~2 s old (monotonic ns)."""
        self._pv.request(now_ns)

    def preview(self) -> Preview | None:
        """The latest preview, or None (none yet in this worker life, or the worker is down).

        Non-blocking (copies at most a few hundred KiB); safe from any thread but the scan's.
        """
        if not self._alive:
            return None
        last = self._pv_last
        if last is not None and last.seq <= self._pv_floor:
            last = None  # from before a restart
        got = self._pv.read(last)
        self._pv_last = got
        return got

    def preview_stats(self) -> PreviewStats:
        """Previews produced, skipped (too large) and failed, over all worker lives."""
        return self._pv.stats()

    # -- the scan's read phase (non-blocking) -------------------------------------------
    def drain(self) -> tuple[Detection, ...]:
        with self._lock:
            out = tuple(self._buf)
            self._buf.clear()
        return out

    def snapshot(self) -> VisionIn:
        sh = self._shared
        last = int(sh[LAST_FRAME]) if self._alive else 0
        since = last or self._started_ns
        return VisionIn(
            alive=self._alive,
            frames=self._frames_base + (int(sh[FRAMES]) if self._alive else 0),
            drops=self._drops_base + (int(sh[DROPS]) if self._alive else 0) + self._local_drops,
            restarts=self._restarts,
            t_ns=self._last_hb,
            health=self._health,
            error=self._error,
            frame_age_ns=time.monotonic_ns() - since if since else -1,
            fps=self._fps,
        )

    # -- watcher thread --------------------------------------------------------------
    def _spawn(self) -> None:
        sh = self._shared
        for i in range(N_SHARED):
            sh[i] = 0
        self._err.value = b""
        self._pv_floor = self._pv.reset()  # a killed worker may have left a write half done
        self._pv_last = None
        self._stop_evt.clear()
        self._q = self._ctx.Queue(self.cfg.queue_size)
        self._proc = self._ctx.Process(
            target=worker_main, name="cell-vision",
            args=(self.cfg, self._q, sh, self._err, self._speed, self._stop_evt, self._pv),
            daemon=True)
        self._proc.start()
        self._started_ns = time.monotonic_ns()
        self._alive = True
        self._health = Health.STALE  # until the first heartbeat

    def _terminate(self, timeout: float = 1.0) -> None:
        p = self._proc
        if p is None:
            return
        p.join(timeout if self._stop_evt.is_set() else 0.0)
        if p.is_alive():
            p.kill()
            p.join(timeout)
        self._pull()  # what the dead worker had already queued is still valid
        if self._q is not None:
            self._q.cancel_join_thread()
            self._q.close()
        self._frames_base += int(self._shared[FRAMES])
        self._drops_base += int(self._shared[DROPS])
        for i in range(N_SHARED):
            self._shared[i] = 0
        self._proc = None
        self._q = None

    def _pull(self) -> None:
        q = self._q
        if q is None:
            return
        got: list[Detection] = []
        for _ in range(1000):
            try:
                got.extend(q.get_nowait())
            except (queue.Empty, OSError, EOFError, ValueError):
                break
        if got:
            with self._lock:
                self._buf.extend(got)
                over = len(self._buf) - self.sup.buffer
                for _ in range(max(0, over)):
                    self._buf.popleft()
                    self._local_drops += 1

    def _watch(self) -> None:
        backoff = self.sup.backoff_s
        while self._running:
            now = time.monotonic_ns()
            p = self._proc
            if p is not None:
                self._pull()
                hb = int(self._shared[HB])
                if hb:
                    self._last_hb = hb
                dead = not p.is_alive()
                if hb:
                    stuck = now - hb > self.sup.heartbeat_timeout_s * 1e9
                else:
                    stuck = now - self._started_ns > self.sup.start_timeout_s * 1e9
                if dead or stuck:
                    raw = bytes(self._err.value).decode("utf-8", "replace")
                    why = raw or (f"worker exited with code {p.exitcode}" if dead
                                  else "worker heartbeat timed out")
                    self._error = why
                    self._alive = False
                    self._health = Health.ERROR if raw else Health.OFFLINE
                    self._terminate()
                    delay = backoff[min(self._attempt, len(backoff) - 1)]
                    self._attempt += 1
                    self._next_start_ns = now + int(delay * 1e9)
                else:
                    self._health = Health.OK if hb else Health.STALE
                    if hb and now - self._started_ns > self.sup.healthy_reset_s * 1e9:
                        self._attempt = 0
            elif self._running and now >= self._next_start_ns:
                self._restarts += 1
                self._spawn()
            self._count_rate(now)
            time.sleep(self.sup.poll_s)

    def _count_rate(self, now: int) -> None:
        """Frames per second, over windows of about a second (0 while the worker is down)."""
        frames = self._frames_base + (int(self._shared[FRAMES]) if self._alive else 0)
        t0, f0 = self._fps_mark
        if not t0:
            self._fps_mark = (now, frames)
        elif now - t0 >= 1_000_000_000:
            self._fps = (frames - f0) * 1e9 / (now - t0) if self._alive else 0.0
            self._fps_mark = (now, frames)
