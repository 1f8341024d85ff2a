"""The worker process under its supervisor: detections flow, a killed worker is restarted."""
from __future__ import annotations

import functools
import os
import signal
import time


from cell.core.image import Health
from cell.vision.detect_classical import ClassicalConfig, ClassicalDetector
from cell.vision.filter import FilterConfig
from cell.bench.vision_synth import synth_px_to_mm, synth_source
from cell.vision.worker import SupervisorConfig, VisionSupervisor, WorkerConfig


def wait_for(pred, timeout: float, step: float = 0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return None


def wait_snap(sup, pred, timeout: float, step: float = 0.05):
    def f():
        s = sup.snapshot()
        return s if pred(s) else None
    return wait_for(f, timeout, step)


def make_config(**kw) -> WorkerConfig:
    return WorkerConfig(
        source_factory=functools.partial(synth_source, fps=20.0, speed_mm_s=400.0),
        detector_factory=functools.partial(ClassicalDetector, ClassicalConfig(model="none")),
        pixel_to_plane=synth_px_to_mm,
        filter=FilterConfig(belt_speed_mm_s=400.0, min_hits=2),
        nice=0, **kw)


def test_worker_killed_is_reported_and_restarted():
    got = []
    sup = VisionSupervisor(make_config(),
                           SupervisorConfig(heartbeat_timeout_s=2.0, backoff_s=(0.3, 1.0)))
    with sup:
        assert wait_for(lambda: got.extend(sup.drain()) or len(got) >= 2, 60.0)
        snap = sup.snapshot()
        assert snap.alive and snap.health == Health.OK and snap.frames > 0
        d = got[0]
        assert d.t_exposure_ns > 0 and d.width_mm > 0 and d.track_id > 0
        pid = sup.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        down = wait_snap(sup, lambda s: not s.alive, 10.0, 0.005)
        assert down is not None, "supervisor never reported the worker down"
        assert down.health in (Health.OFFLINE, Health.ERROR) and "exit" in down.error
        up = wait_snap(sup, lambda s: s.alive and s.restarts == 1, 10.0)
        assert up is not None and sup.pid != pid
        sup.drain()
        more = []
        assert wait_for(lambda: more.extend(sup.drain()) or len(more) >= 1, 60.0)
        s = sup.snapshot()
        assert s.health == Health.OK and s.frames > snap.frames
    assert not sup.snapshot().alive


def test_crashing_worker_backs_off_and_says_why():
    cfg = WorkerConfig(source_factory=functools.partial(synth_source, fail="camera unplugged"),
                       detector_factory=functools.partial(ClassicalDetector, ClassicalConfig(model="none")),
                       pixel_to_plane=synth_px_to_mm, nice=0)
    sup = VisionSupervisor(cfg, SupervisorConfig(backoff_s=(0.2, 0.4, 60.0)))
    with sup:
        s = wait_snap(sup, lambda x: x.restarts >= 2 and not x.alive, 60.0)
        assert s is not None
        assert s.health == Health.ERROR and "camera unplugged" in s.error
        # Third failure waits 60 s: no restart storm.
        time.sleep(1.0)
        assert sup.snapshot().restarts == 2


def test_full_queue_drops_oldest_and_counts():
    import multiprocessing as mp

    from cell.core.image import Detection
    from cell.vision.worker import DROPS, N_SHARED, _put_drop_oldest

    ctx = mp.get_context("spawn")
    q = ctx.Queue(2)
    shared = [0] * N_SHARED
    mk = lambda i: (Detection(i, "x", 1.0, 0, 0, 0, 0, 0, 1, 1),)  # noqa: E731
    for i in range(5):
        _put_drop_oldest(q, mk(i), shared)
        time.sleep(0.05)  # let the feeder thread flush
    got = [q.get(timeout=2)[0].t_exposure_ns for _ in range(2)]
    assert got == [3, 4]
    assert shared[DROPS] == 3


def test_a_cut_camera_feed_shows_as_frame_age_while_the_worker_still_beats():
    cfg = WorkerConfig(source_factory=functools.partial(synth_source, fps=20.0, speed_mm_s=400.0, cut_after=40),
                       detector_factory=functools.partial(ClassicalDetector, ClassicalConfig(model="none")),
                       pixel_to_plane=synth_px_to_mm, filter=FilterConfig(belt_speed_mm_s=400.0), nice=0)
    with VisionSupervisor(cfg, SupervisorConfig(heartbeat_timeout_s=2.0)) as sup:
        live = wait_snap(sup, lambda s: s.frames >= 10 and s.fps > 5.0, 60.0)
        assert live is not None and 0 <= live.frame_age_ns < 500_000_000
        cut = wait_snap(sup, lambda s: s.frames >= 40 and s.frame_age_ns > 1_500_000_000, 30.0)
        assert cut is not None, "the frame age never grew after the feed was cut"
        assert cut.alive and cut.health == Health.OK  # the heartbeat alone says nothing of the camera
        assert wait_snap(sup, lambda s: s.fps == 0.0, 5.0) is not None


_PARENT = """
import functools, sys, time
from cell.bench.vision_synth import synth_px_to_mm, synth_source
from cell.vision.detect_classical import ClassicalConfig, ClassicalDetector
from cell.vision.filter import FilterConfig
from cell.vision.worker import VisionSupervisor, WorkerConfig
# the feed goes quiet after 5 frames: a worker that never writes its queue again would not
# notice a dead parent by a broken pipe
cfg = WorkerConfig(source_factory=functools.partial(synth_source, fps=20.0, speed_mm_s=400.0, cut_after=5),
                   detector_factory=functools.partial(ClassicalDetector, ClassicalConfig(model="none")),
                   pixel_to_plane=synth_px_to_mm, filter=FilterConfig(belt_speed_mm_s=400.0), nice=0)
sup = VisionSupervisor(cfg)
sup.start()
while sup.snapshot().frames < 3:
    time.sleep(0.05)
print(sup.pid, flush=True)
time.sleep(120)
"""


def test_the_worker_exits_when_the_cell_is_killed():
    import subprocess
    import sys

    parent = subprocess.Popen([sys.executable, "-c", _PARENT], stdout=subprocess.PIPE, text=True)
    worker = None
    try:
        assert parent.stdout is not None
        worker = int(parent.stdout.readline())
        os.kill(worker, 0)  # alive
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)

        def gone() -> bool:
            try:
                os.kill(worker, 0)
            except ProcessLookupError:
                return True
            # a zombie (exited, not yet reaped by init) counts as gone
            with open(f"/proc/{worker}/stat") as f:
                return f.read().split(")")[-1].split()[0] == "Z"
        assert wait_for(gone, 10.0), "the vision worker outlived the killed cell"
    finally:
        if parent.poll() is None:
            parent.kill()
        if worker is not None:
            try:
                os.kill(worker, signal.SIGKILL)
            except ProcessLookupError:
                pass
