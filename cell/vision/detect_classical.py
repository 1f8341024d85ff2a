"""Classical detector: belt-background model + contours + colour/shape features.

Segmentation: a pixel is foreground when it differs (L1 distance in Lab, lightness
weighted down so shading matters less) both from the belt's colour — a robust running
median over the frame, which the belt dominates — and from a per-pixel background
learnt where nothing was found (so static things beside the belt are ignored).
Blobs are cleaned by morphology; blobs much less solid than their hull (touching
objects) are split by a distance-transform watershed.

Classification: a k-nearest-neighbour vote over standardised features (saturation-weighted
hue histogram, colour means, lightness spread, aspect ratio, solidity, extent,
circularity, area) learnt from labelled examples (``fit``; ``tools/train_detector.py
--classical`` learns them from simulator frames) and stored as ``.npz``.  Without a model
every blob is ``other``.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cell.vision.detector import LABELS, RawDetection, StageTimes, from_min_area_rect

HUE_BINS = 12
DEFAULT_MODEL = Path(__file__).with_name("models") / "classical-sim.npz"


@dataclass(frozen=True, slots=True)
class ClassicalConfig:
    threshold: float = 28.0  # weighted Lab L1 distance that counts as "not belt"
    l_weight: float = 0.5  # lightness weight (shading changes L more than a, b)
    min_area_px: int = 300
    max_area_frac: float = 0.5  # blobs larger than this fraction of the frame are lighting
    open_px: int = 3
    close_px: int = 5
    bg_alpha: float = 0.05  # per-pixel background learning rate (where no object)
    belt_alpha: float = 0.2  # belt colour smoothing
    use_pixel_background: bool = True
    split_touching: bool = True
    split_solidity: float = 0.88  # below this a blob is tried as several objects
    k: int = 7
    model: str = ""  # path to a learnt feature model (.npz); "" = shipped default
    # Learnt classes that are not targets (leaves, scraps, belt stains): never reported.
    ignore: tuple[str, ...] = ("distractor",)


def _odd(n: int) -> int:
    return max(1, n | 1)


class ClassicalDetector:
    def __init__(self, cfg: ClassicalConfig = ClassicalConfig(),
                 names: tuple[str, ...] = LABELS) -> None:
        self.cfg = cfg
        self.names = names
        self.last_times = StageTimes()
        self._belt: np.ndarray | None = None  # Lab belt colour (3,)
        self._bg: np.ndarray | None = None  # per-pixel Lab background, float32
        self._k_open = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (_odd(cfg.open_px),) * 2)
        self._k_close = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (_odd(cfg.close_px),) * 2)
        self._w = np.array([cfg.l_weight, 1.0, 1.0], np.float32)
        self.X: np.ndarray | None = None
        self.y: np.ndarray | None = None
        self.mu = np.zeros(0, np.float32)
        self.sd = np.ones(0, np.float32)
        path = cfg.model or (str(DEFAULT_MODEL) if DEFAULT_MODEL.exists() else "")
        if path:
            self.load(path)

    # -- model -------------------------------------------------------------------
    def fit(self, feats: np.ndarray, labels: list[str] | np.ndarray) -> None:
        X = np.asarray(feats, np.float32)
        self.mu = X.mean(axis=0)
        self.sd = X.std(axis=0) + 1e-6
        self.X = (X - self.mu) / self.sd
        lab = list(labels)
        names = list(self.names)
        for n in lab:
            if n not in names:
                names.append(n)
        self.names = tuple(names)
        self.y = np.array([names.index(n) for n in lab], np.int64)

    def save(self, path: str | os.PathLike[str]) -> None:
        assert self.X is not None and self.y is not None
        np.savez_compressed(path, X=self.X.astype(np.float16), y=self.y, mu=self.mu,
                            sd=self.sd, names=np.array(self.names))

    def load(self, path: str | os.PathLike[str]) -> None:
        z = np.load(path)
        self.X = z["X"].astype(np.float32)
        self.y = z["y"]
        self.mu, self.sd = z["mu"], z["sd"]
        self.names = tuple(str(n) for n in z["names"])

    def classify(self, f: np.ndarray) -> tuple[int, float]:
        """(class id, confidence) for one feature vector."""
        if self.X is None or self.y is None or len(self.X) == 0:
            return (self.names.index("other") if "other" in self.names else 0), 0.5
        z = (f - self.mu) / self.sd
        d = np.einsum("ij,ij->i", self.X - z, self.X - z)
        k = min(self.cfg.k, len(d))
        nn = np.argpartition(d, k - 1)[:k]
        w = 1.0 / (np.sqrt(d[nn]) + 0.5)
        votes = np.bincount(self.y[nn], weights=w, minlength=len(self.names))
        c = int(np.argmax(votes))
        return c, float(votes[c] / votes.sum())

    # -- segmentation --------------------------------------------------------------
    def _lab(self, frame: np.ndarray) -> np.ndarray:
        return cv2.cvtColor(frame, cv2.COLOR_BGR2LAB)

    def foreground(self, frame_bgr: np.ndarray, lab: np.ndarray | None = None) -> np.ndarray:
        """The object mask (uint8 0/255); updates the background models."""
        cfg = self.cfg
        if lab is None:
            lab = self._lab(frame_bgr)
        sub = lab[::8, ::8].reshape(-1, 3)
        belt_now = np.median(sub, axis=0).astype(np.float32)
        self._belt = belt_now if self._belt is None else (
            (1 - cfg.belt_alpha) * self._belt + cfg.belt_alpha * belt_now)
        b = [float(round(c)) for c in self._belt]
        d_belt = cv2.transform(cv2.absdiff(lab, (b[0], b[1], b[2], 0.0)), self._w.reshape(1, 3))
        mask = cv2.threshold(d_belt, cfg.threshold, 255, cv2.THRESH_BINARY)[1]
        if cfg.use_pixel_background:
            if self._bg is None or self._bg.shape != lab.shape:
                self._bg = lab.astype(np.float32)
            bg8 = cv2.convertScaleAbs(self._bg)
            d_px = cv2.transform(cv2.absdiff(lab, bg8), self._w.reshape(1, 3))
            cv2.bitwise_and(mask, cv2.threshold(d_px, cfg.threshold, 255, cv2.THRESH_BINARY)[1],
                            dst=mask)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._k_open)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self._k_close)
        if cfg.use_pixel_background and self._bg is not None:
            # Learn the background only where no object is (dilated, to spare edges).
            learn = cv2.bitwise_not(cv2.dilate(mask, self._k_close, iterations=2))
            cv2.accumulateWeighted(lab, self._bg, cfg.bg_alpha, mask=learn)
        return mask

    def _split(self, blob: np.ndarray) -> list[np.ndarray]:
        """Touching objects → separate contours, by watershed on the distance transform."""
        dist = cv2.distanceTransform(blob, cv2.DIST_L2, 5)
        peak = float(dist.max())
        if peak <= 0:
            return []
        _, sure = cv2.threshold(dist, 0.5 * peak, 255, cv2.THRESH_BINARY)
        sure = sure.astype(np.uint8)
        n, markers = cv2.connectedComponents(sure)
        if n <= 2:
            return []
        markers = markers + 1
        markers[(blob > 0) & (sure == 0)] = 0
        ws = cv2.watershed(cv2.cvtColor(blob, cv2.COLOR_GRAY2BGR), markers.astype(np.int32))
        out = []
        for m in range(2, n + 1):
            part = (ws == m).astype(np.uint8) * 255
            cs, _ = cv2.findContours(part, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            if cs:
                out.append(max(cs, key=cv2.contourArea))
        return out

    def blobs(self, mask: np.ndarray) -> list[np.ndarray]:
        cfg = self.cfg
        cs, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        max_area = cfg.max_area_frac * mask.shape[0] * mask.shape[1]
        out = []
        for c in cs:
            a = cv2.contourArea(c)
            if a < cfg.min_area_px or a > max_area:
                continue
            if cfg.split_touching:
                hull = cv2.contourArea(cv2.convexHull(c))
                if hull > 0 and a / hull < cfg.split_solidity:
                    x, y, w, h = cv2.boundingRect(c)
                    blob = np.zeros((h + 2, w + 2), np.uint8)
                    cv2.drawContours(blob, [c], -1, 255, -1, offset=(1 - x, 1 - y))
                    parts = self._split(blob)
                    if len(parts) > 1:
                        out += [p + np.array([x - 1, y - 1], np.int32) for p in parts
                                if cv2.contourArea(p) >= cfg.min_area_px]
                        continue
            out.append(c)
        return out

    # -- features ----------------------------------------------------------------
    @staticmethod
    def features(frame_bgr: np.ndarray, lab: np.ndarray, contour: np.ndarray) -> np.ndarray:
        x, y, w, h = cv2.boundingRect(contour)
        m = np.zeros((h, w), np.uint8)
        cv2.drawContours(m, [contour], -1, 255, -1, offset=(-x, -y))
        m = cv2.erode(m, None, iterations=1)  # edge pixels mix belt and object colour
        sel = m > 0
        if not sel.any():
            sel = np.ones((h, w), bool)
        hsv = cv2.cvtColor(frame_bgr[y:y + h, x:x + w], cv2.COLOR_BGR2HSV)[sel]
        lb = lab[y:y + h, x:x + w][sel].astype(np.float32)
        hue = hsv[:, 0].astype(np.float32)
        sat = hsv[:, 1].astype(np.float32) / 255.0
        hist = np.bincount((hue * HUE_BINS / 180.0).astype(np.int64).clip(0, HUE_BINS - 1),
                           weights=sat, minlength=HUE_BINS)
        hist = hist / max(float(len(hue)), 1.0)
        area = float(cv2.contourArea(contour))
        hull = float(cv2.contourArea(cv2.convexHull(contour))) or 1.0
        (_, _), (rw, rh), _ = cv2.minAreaRect(contour)
        short, long_ = min(rw, rh), max(rw, rh)
        per = float(cv2.arcLength(contour, True)) or 1.0
        shape = [
            math.log(max(long_, 1.0) / max(short, 1.0)),
            area / hull,
            area / max(rw * rh, 1.0),
            4 * math.pi * area / per**2,
            math.log(max(area, 1.0)),
            math.log(max(short, 1.0)),
        ]
        colour = [
            float(sat.mean()), float(hsv[:, 2].mean()) / 255.0,
            float(lb[:, 0].std()) / 64.0,
            float(lb[:, 0].mean()) / 255.0, (float(lb[:, 1].mean()) - 128) / 64.0,
            (float(lb[:, 2].mean()) - 128) / 64.0,
        ]
        return np.array(list(hist * 4.0) + colour + shape, np.float32)

    # -- detector ------------------------------------------------------------------
    def extract(self, frame_bgr: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """(contour, features) for every blob: the training view of the detector."""
        lab = self._lab(frame_bgr)
        mask = self.foreground(frame_bgr, lab)
        return [(c, self.features(frame_bgr, lab, c)) for c in self.blobs(mask)]

    def detect(self, frame_bgr: np.ndarray) -> list[RawDetection]:
        t0 = time.perf_counter_ns()
        lab = self._lab(frame_bgr)
        mask = self.foreground(frame_bgr, lab)
        t1 = time.perf_counter_ns()
        contours = self.blobs(mask)
        t2 = time.perf_counter_ns()
        out = []
        for c in contours:
            cid, conf = self.classify(self.features(frame_bgr, lab, c))
            if self.names[cid] in self.cfg.ignore:
                continue
            x, y, w, h = cv2.boundingRect(c)
            out.append(from_min_area_rect(cv2.minAreaRect(c), self.names[cid], conf, cid,
                                          box=(float(x), float(y), float(x + w), float(y + h))))
        t3 = time.perf_counter_ns()
        self.last_times = StageTimes(pre_ns=t1 - t0, infer_ns=t2 - t1, post_ns=t3 - t2)
        return out
