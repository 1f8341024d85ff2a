#!/usr/bin/env python3
"""Train the shipped detectors on frames rendered by the simulator (offline tool).

    python tools/train_detector.py classical [--scenario paper-clean --scenario paper-complex]
        learns the classical detector's feature model → cell/vision/models/classical-sim.npz
    nice -n 19 python tools/train_detector.py yolo [--minutes 20]
        trains a tiny YOLOv8-layout detector with PyTorch (CPU) and exports
        cell/vision/models/sim-yolo.onnx with its class names in the metadata

Training uses other seeds than the benchmark's (the scenario's own seed), so the
benchmark scores frames the models never saw.  The truth is read from the feed here,
offline; the cell at run time needs only the model files (and onnxruntime).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cell.vision.bench import DISTRACTORS  # noqa: E402
from cell.vision.cli import make_feed  # noqa: E402

MODELS = ROOT / "cell" / "vision" / "models"
BACKGROUND = "distractor"  # the classical detector's learnt "not a target" class


# -- classical ---------------------------------------------------------------------------------
def collect_classical(source: str, scenario: str, seed: int, seconds: float, step: int,
                      gate_mm: float = 25.0) -> tuple[list[np.ndarray], list[str]]:
    """Blob features labelled by the nearest truth object (or as background)."""
    import cv2

    from cell.vision.detect_classical import ClassicalConfig, ClassicalDetector

    feed = make_feed(source, scenario, seed)
    det = ClassicalDetector(ClassicalConfig(model=""))
    X: list[np.ndarray] = []
    Y: list[str] = []
    n = int(seconds * feed.fps)
    for i in range(n):
        fr = feed.frame(i / feed.fps)
        blobs = det.extract(fr.image)  # every frame: the background model must see them all
        if i % step or i < 5:
            continue
        h, w = fr.image.shape[:2]
        for c, f in blobs:
            x0, y0, bw, bh = cv2.boundingRect(c)
            if x0 <= 2 or y0 <= 2 or x0 + bw >= w - 3 or y0 + bh >= h - 3:
                continue  # partial views: the detector's filter never sees them either
            (cx, cy), _, _ = cv2.minAreaRect(c)
            px, py = feed.pixel_to_plane(cx, cy)
            best = min(((math.hypot(px - t.x_mm, py - t.y_mm), t) for t in fr.truth),
                       default=(math.inf, None), key=lambda p: p[0])
            if best[1] is None or best[0] > gate_mm:
                lab = BACKGROUND  # a stain or a blob that is no object
            elif best[1].label in DISTRACTORS:
                lab = BACKGROUND
            else:
                lab = best[1].label
            X.append(f)
            Y.append(lab)
    return X, Y


def train_classical(args: argparse.Namespace) -> int:
    from collections import Counter

    from cell.vision.detect_classical import ClassicalConfig, ClassicalDetector

    X: list[np.ndarray] = []
    Y: list[str] = []
    for k, sc in enumerate(args.scenario):
        for s in range(args.seeds):
            x, y = collect_classical(args.source, sc, 1000 + 17 * s + k, args.seconds, args.step)
            X += x
            Y += y
            print(f"{sc} seed {1000 + 17 * s + k}: {len(x)} samples", flush=True)
    print("classes:", dict(Counter(Y)))
    det = ClassicalDetector(ClassicalConfig(model=""))
    det.fit(np.array(X), Y)
    out = Path(args.out or MODELS / "classical-sim.npz")
    out.parent.mkdir(parents=True, exist_ok=True)
    det.save(out)
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB, {len(Y)} samples)")
    return 0


# -- command line ------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    c = sub.add_parser("classical", help="learn the classical detector's feature model")
    c.add_argument("--source", choices=("sim", "synth"), default="sim")
    c.add_argument("--scenario", action="append", default=None)
    c.add_argument("--seeds", type=int, default=2)
    c.add_argument("--seconds", type=float, default=60.0)
    c.add_argument("--step", type=int, default=3, help="use every Nth frame")
    c.add_argument("--out", default="")
    c.set_defaults(func=train_classical)
    y = sub.add_parser("yolo", help="train the tiny YOLOv8-layout model and export ONNX")
    y.add_argument("--scenario", action="append", default=None)
    y.add_argument("--minutes", type=float, default=20.0, help="training time budget (CPU)")
    y.add_argument("--frames", type=int, default=1500, help="rendered training frames")
    y.add_argument("--size", type=int, default=320, help="network input (square)")
    y.add_argument("--threads", type=int, default=2)
    y.add_argument("--out", default="")
    y.set_defaults(func=train_yolo)
    args = p.parse_args(argv)
    if getattr(args, "scenario", None) is None:
        args.scenario = ["paper-clean", "paper-complex"]
    return int(args.func(args))


def train_yolo(args: argparse.Namespace) -> int:
    from tools_yolo import train  # type: ignore[import-not-found]  # noqa: F401

    raise SystemExit("yolo training not built yet")


if __name__ == "__main__":
    t0 = time.monotonic()
    rc = main()
    print(f"done in {time.monotonic() - t0:.0f} s")
    sys.exit(rc)
