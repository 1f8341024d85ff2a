"""Camera sources: exposure timestamps, recording and replay."""
from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from cell.vision.source import CallableSource, FolderSource, Recorder, VideoCaptureSource


def sim_camera(n: int):
    state = {"i": 0}

    def grab():
        if state["i"] >= n:
            return None
        state["i"] += 1
        img = np.full((60, 80, 3), state["i"] * 10, np.uint8)
        return img, 1_000_000_000 + state["i"] * 33_000_000

    return grab


def test_callable_source_keeps_exposure_or_subtracts_latency():
    s = CallableSource(sim_camera(2))
    f1 = s.read()
    assert f1 is not None and f1.t_exposure_ns == 1_033_000_000 and f1.index == 1
    s2 = CallableSource(lambda: (np.zeros((4, 4, 3), np.uint8), None), latency_ns=180_000_000)
    t0 = time.monotonic_ns()
    f = s2.read()
    assert f is not None and f.t_capture_ns - f.t_exposure_ns == 180_000_000
    assert f.t_capture_ns >= t0


def test_record_and_replay(tmp_path):
    rec = Recorder(CallableSource(sim_camera(5)), tmp_path / "rec")
    frames = []
    while (f := rec.read()) is not None:
        frames.append(f)
    rec.close()
    assert rec.written == 5
    # Replay with the recorded times kept as they were.
    rp = FolderSource(tmp_path / "rec", rebase=False)
    got = []
    while (f := rp.read()) is not None:
        got.append(f)
    assert [g.t_exposure_ns for g in got] == [f.t_exposure_ns for f in frames]
    assert all(np.array_equal(a.image, b.image) for a, b in zip(got, frames))
    # Rebased: first frame is "now", intervals preserved; looping keeps time moving on.
    rp2 = FolderSource(tmp_path / "rec", loop=True)
    ts = [rp2.read().t_exposure_ns for _ in range(7)]  # type: ignore[union-attr]
    assert ts[1] - ts[0] == 33_000_000
    assert all(b > a for a, b in zip(ts, ts[1:]))
    assert ts[0] >= frames[-1].t_capture_ns


def test_folder_without_timestamps(tmp_path):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"img{i}.png"), np.full((8, 8, 3), i, np.uint8))
    s = FolderSource(tmp_path, latency_ns=5_000_000)
    f = s.read()
    assert f is not None and f.t_capture_ns - f.t_exposure_ns == 5_000_000
    with pytest.raises(OSError):
        FolderSource(tmp_path / "missing")


def test_videocapture_file(tmp_path):
    path = str(tmp_path / "v.avi")
    w = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    if not w.isOpened():
        pytest.skip("no video writer backend")
    for i in range(4):
        w.write(np.full((48, 64, 3), 40 * i, np.uint8))
    w.release()
    s = VideoCaptureSource(path, latency_ns=1_000_000)
    n = 0
    while (f := s.read()) is not None:
        assert f.image.shape == (48, 64, 3)
        assert f.t_capture_ns - f.t_exposure_ns == 1_000_000
        n += 1
    s.close()
    assert n == 4
    with pytest.raises(OSError):
        VideoCaptureSource(str(tmp_path / "nope.avi"))


def test_open_source_spellings(tmp_path):
    from cell.vision.source import open_source

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((8, 8, 3), np.uint8))
    s = open_source(f"folder:{tmp_path}")
    assert isinstance(s, FolderSource) and s.read() is not None
    assert isinstance(open_source(str(tmp_path)), FolderSource)
    s = open_source("sim", latency_ms=60, sim=lambda: (np.zeros((4, 4, 3), np.uint8), None),
                    record=str(tmp_path / "rec"))
    f = s.read()
    assert f is not None and f.t_capture_ns - f.t_exposure_ns == 60_000_000
    assert isinstance(s, Recorder) and s.written == 1
    with pytest.raises(ValueError):
        open_source("sim")
