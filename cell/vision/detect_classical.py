"""Classical detector: belt-background model + contours + colour/shape features.

Segmentation: a pixel is foreground when it differs (weighted L1 distance in Lab) from the
per-pixel belt background: a temporal median of low-resolution frames, which learns the
lens shading, the belt's streaks and anything static beside the belt, while objects,
riding the belt, never stay long enough on one pixel to enter it.
Blobs are cleaned by morphology; blobs much less solid than their hull (touching
objects) are cut between two deep convexity defects.  A blob unlike every learnt example
(objects lying on each other) is cut along the dark lines inside it — outlines and the
contact shadow of the object on top — by a watershed, and kept cut if the parts are
recognised objects of different classes; a round object on top of such a pile (fruit on a
carton) is first looked for as a circle and carved out whole.  The belt model compares each pixel with the
belt's local colour range, so sharp static edges beside the belt (rails) stay belt.

Classification: standardised features (saturation-weighted hue histogram, colour means,
lightness spread, aspect ratio, solidity, extent, circularity, area, lightness profiles)
learnt from labelled examples (``fit``; ``tools/train_detector.py classical`` learns them
from simulator frames) and stored as ``.npz``.  The class comes from the model's learnt
head (an ensemble of small two-layer networks, evaluated here in numpy) when it has one,
else from a k-nearest-neighbour vote; the distance to the nearest learnt example always
comes from the examples (it is what tells a pile from one object), and a blob unlike every
example is classified by the neighbour vote, whose split confidence says so.  Without a model every
blob is ``other``.
"""
from __future__ import annotations

import math
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, ClassVar

import cv2
import numpy as np

from cell.vision.detector import LABELS, RawDetection, StageTimes, from_min_area_rect

HUE_BINS = 12
N_FEATURES = 39  # bump when features() changes: old models are refused, not misread
DEFAULT_MODEL = Path(__file__).with_name("models") / "classical-sim.npz"


@dataclass(frozen=True, slots=True)
class ClassicalConfig:
    threshold: float = 16.0  # weighted Lab L1 distance from the belt that counts as object
    l_weight: float = 1.0  # lightness weight (grey objects differ from a grey belt in L only)
    min_area_px: int = 300
    max_area_frac: float = 0.5  # blobs larger than this fraction of the frame are lighting
    open_px: int = 3
    close_px: int = 5
    bg_scale: int = 8  # background model resolution divisor (shading is smooth)
    bg_window: int = 25  # samples in the temporal median
    bg_every: int = 8  # frames between samples (25 × 8 frames ≈ 13 s of belt at 15 fps)
    bg_min_samples: int = 5
    bg_envelope: int = 1  # low-res cells of neighbourhood whose colour range counts as belt
    # (a sharp static edge — rail against belt — is blurred in the low-res model; without
    # the range, its every pixel differs from the model and joins touching objects' blobs)
    split_touching: bool = True
    split_solidity: float = 0.94  # below this a blob is tried as several objects
    split_depth_px: float = 8.0  # concavity depth that may be a contact between objects
    split_max_ratio: float = 2.5  # cut length / (sum of the two depths), at most
    split_min_part_px: int = 2200  # every part of a cut must be object-sized …
    split_min_width_px: float = 36.0  # … and object-wide (a bottle's neck is not)
    split_part_solidity: float = 0.93  # parts this convex are separate objects …
    split_colour_min: float = 25.0  # … or parts this different in colour (Lab L1)
    edge_part_solidity: float = 0.87  # inner part of an edge cluster: a whole object (a bottle
    # with its neck is ~0.9; pieces of a half-visible cluster are less)
    # A blob unlike every learnt example (standardised feature distance to the nearest one
    # above this; learnt objects are ~1) may be a pile of objects lying on each other: it
    # is cut along the dark lines inside it (outlines, contact shadows) and the cut is kept
    # if every part looks more like a learnt object than the whole did.
    novel_dist: float = 2.5
    pile_split: bool = True
    pile_line: float = 8.0  # black-hat lightness that makes a dark line
    pile_part_solidity: float = 0.75
    # A round object lying on (or pressed into) others — fruit on a carton — is found in a
    # novel blob as a circle (Hough, on lightness) and carved out whole: it is on top, so
    # its outline is all visible, and dark lines cut it badly (its shading is dark at the rim).
    round_labels: tuple[str, ...] = ("fruit",)
    round_radius_px: tuple[int, int] = (28, 60)
    round_edge: float = 150.0  # Canny threshold of the circle's edge
    round_perfect: float = 0.7  # HOUGH_GRADIENT_ALT circle perfectness, 0 … 1
    round_inside: float = 0.9  # fraction of the circle that must lie in the blob
    k: int = 7
    model: str = ""  # learnt feature model (.npz); "" = the shipped one, "none" = no model
    centroid_labels: tuple[str, ...] = ("bag",)  # centre = area centroid, not box centre
    # Learnt classes that are not targets (leaves, scraps, belt stains): never reported.
    ignore: tuple[str, ...] = ("distractor",)


def _odd(n: int) -> int:
    return max(1, n | 1)


@dataclass(frozen=True)
class MlpHead:
    """An ensemble of two-hidden-layer ReLU networks on the standardised features; the class
    probabilities are the members' mean softmax (averaging steadies the confidence that the
    policy's pick threshold reads).  Weights are stacked over members: ``w0`` (E, F, H),
    ``b0`` (E, H), ``w1`` (E, H, H), ``b1`` (E, H), ``w2`` (E, H, C), ``b2`` (E, C)."""

    w0: np.ndarray
    b0: np.ndarray
    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray

    KEYS: ClassVar[tuple[str, ...]] = ("w0", "b0", "w1", "b1", "w2", "b2")

    def check(self) -> None:
        """ValueError unless the stacked weights fit one another (members, sizes)."""
        if self.w0.ndim != 3:
            raise ValueError(f"head layer w0 has shape {self.w0.shape}, not (members, features, hidden)")
        e, _, h = self.w0.shape
        c = self.w2.shape[-1] if self.w2.ndim == 3 else 0
        if e < 1 or h < 1 or c < 1:
            raise ValueError(f"head of {e} members, {h} hidden units and {c} classes is empty")
        want = {"b0": (e, h), "w1": (e, h, h), "b1": (e, h), "w2": (e, h, c), "b2": (e, c)}
        for k, shape in want.items():
            if getattr(self, k).shape != shape:
                raise ValueError(f"head layer {k} has shape {getattr(self, k).shape}, "
                                 f"expected {shape} (the head's layers do not fit together)")

    def proba(self, z: np.ndarray) -> np.ndarray:
        """Class probabilities (C,) for one standardised feature vector (F,)."""
        h = np.maximum(np.einsum("f,efh->eh", z, self.w0) + self.b0, 0.0)
        h = np.maximum(np.einsum("eh,ehk->ek", h, self.w1) + self.b1, 0.0)
        o = np.einsum("eh,ehc->ec", h, self.w2) + self.b2
        o = np.exp(o - o.max(axis=1, keepdims=True))
        return (o / o.sum(axis=1, keepdims=True)).mean(axis=0)

    def arrays(self) -> dict[str, np.ndarray]:
        return {f"head_{k}": getattr(self, k).astype(np.float32) for k in self.KEYS}

    @classmethod
    def from_npz(cls, z: "np.lib.npyio.NpzFile") -> "MlpHead | None":
        present = [k for k in cls.KEYS if f"head_{k}" in z.files]
        if not present:
            return None
        if len(present) < len(cls.KEYS):
            missing = [f"head_{k}" for k in cls.KEYS if k not in present]
            raise ValueError(f"an incomplete head (missing {', '.join(missing)})")
        return cls(**{k: z[f"head_{k}"].astype(np.float32) for k in cls.KEYS})


class ClassicalDetector:
    def __init__(self, cfg: ClassicalConfig = ClassicalConfig(),
                 names: tuple[str, ...] = LABELS) -> None:
        self.cfg = cfg
        self.names = names
        self.last_times = StageTimes()
        self._ring: np.ndarray | None = None  # low-res Lab samples for the median
        self._ring_n = self._ring_i = self._frame_i = 0
        self._bg_small: np.ndarray | None = None
        self._bg_full: np.ndarray | None = None
        self._bg_lo: np.ndarray | None = None  # full-size colour range of the belt per pixel
        self._bg_hi: np.ndarray | None = None
        self._frame_up = -1
        self._k_open = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (_odd(cfg.open_px),) * 2)
        self._k_close = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (_odd(cfg.close_px),) * 2)
        self._k_line = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))
        self._w = np.array([cfg.l_weight, 1.0, 1.0], np.float32)
        self.X: np.ndarray | None = None
        self.y: np.ndarray | None = None
        self.mu = np.zeros(0, np.float32)
        self.sd = np.ones(0, np.float32)
        self.head: MlpHead | None = None
        path = cfg.model or (str(DEFAULT_MODEL) if DEFAULT_MODEL.exists() else "")
        if path and path != "none":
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
        self.head = None  # a head learnt on other examples would misread these

    def set_head(self, head: MlpHead) -> None:
        """Classify with ``head`` (learnt on this model's standardised examples)."""
        assert self.X is not None
        head.check()
        if head.w0.shape[1] != self.X.shape[1] or head.w2.shape[2] != len(self.names):
            raise ValueError(f"head for {head.w0.shape[1]} features and {head.w2.shape[2]} "
                             f"classes; the model has {self.X.shape[1]} and {len(self.names)}")
        self.head = head

    def save(self, path: str | os.PathLike[str] | BinaryIO) -> None:
        """The learnt model as ``.npz`` (a path, or an open binary file)."""
        assert self.X is not None and self.y is not None
        head = self.head.arrays() if self.head is not None else {}
        np.savez_compressed(path, X=self.X.astype(np.float16), y=self.y, mu=self.mu,
                            sd=self.sd, names=np.array(self.names), **head)

    def load(self, path: str | os.PathLike[str]) -> None:
        """Read a model written by :meth:`save`; a file that is not one is a ValueError that
        names it and says how to make a good one."""
        retrain = "retrain it (tools/train_detector.py classical)"
        try:
            z = np.load(path, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("a single array, not an .npz archive")
            missing = [k for k in ("X", "y", "mu", "sd", "names") if k not in z.files]
            if missing:
                raise ValueError(f"missing {', '.join(missing)}")
            X, y, mu, sd = z["X"], z["y"], z["mu"], z["sd"]
            names = tuple(str(n) for n in z["names"])
            head = MlpHead.from_npz(z)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise ValueError(f"{path}: not a classical feature model ({e}); {retrain}") from None
        if X.ndim != 2 or X.shape[1] != N_FEATURES:
            raise ValueError(f"{path}: feature model for {X.shape[1:] or 'no'} features, this "
                             f"detector computes {N_FEATURES}; {retrain}")
        if y.shape != (len(X),) or mu.shape != (N_FEATURES,) or sd.shape != (N_FEATURES,) \
                or (len(y) and (y.min() < 0 or y.max() >= len(names))):
            raise ValueError(f"{path}: examples, labels and scales do not fit together; {retrain}")
        self.X = X.astype(np.float32)
        self.y = y
        self.mu, self.sd = mu, sd
        self.names = names
        if head is not None:
            try:
                self.set_head(head)  # its shape must fit the examples it was learnt on
            except ValueError as e:
                raise ValueError(f"{path}: {e}; learn it again "
                                 "(tools/train_detector.py classical --head-only)") from None

    def classify(self, f: np.ndarray) -> tuple[int, float]:
        """(class id, confidence) for one feature vector."""
        cid, conf, _ = self.classify_d(f)
        return cid, conf

    def classify_d(self, f: np.ndarray) -> tuple[int, float, float]:
        """(class id, confidence, distance to the nearest learnt example)."""
        if self.X is None or self.y is None or len(self.X) == 0:
            return (self.names.index("other") if "other" in self.names else 0), 0.5, 0.0
        z = (f - self.mu) / self.sd
        d = np.einsum("ij,ij->i", self.X - z, self.X - z)
        dist = float(np.sqrt(d.min()))
        if self.head is not None and dist <= self.cfg.novel_dist:
            p = self.head.proba(z.astype(np.float32))
            cid = int(np.argmax(p))
            return cid, float(p[cid]), dist
        # Unlike every example (a pile, a half-covered object): the head never learnt such
        # blobs and would name them confidently; the neighbours' split vote says "unsure".
        cid, conf = self._vote(d)
        return cid, conf, dist

    def _vote(self, d: np.ndarray) -> tuple[int, float]:
        assert self.y is not None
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
        """The object mask (uint8 0/255); updates the background model."""
        cfg = self.cfg
        if lab is None:
            lab = self._lab(frame_bgr)
        bg = self._background(lab)
        if self._bg_lo is not None and self._bg_hi is not None:
            # distance to the belt's local colour range (saturating uint8 arithmetic)
            diff = cv2.add(cv2.subtract(lab, self._bg_hi), cv2.subtract(self._bg_lo, lab))
        else:
            diff = cv2.absdiff(lab, bg)
        d = cv2.transform(diff, self._w.reshape(1, 3))
        mask = cv2.threshold(d, cfg.threshold, 255, cv2.THRESH_BINARY)[1]
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._k_open)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self._k_close)
        return mask

    def _background(self, lab: np.ndarray) -> np.ndarray:
        """The belt as this camera sees it, per pixel (shading, streaks, rails), full size.

        A temporal median of low-resolution frames sampled every ``bg_every`` frames: the
        belt moves, so any object covers a pixel for a small part of the window and the
        median is belt.  The median is refreshed a band of rows per frame (no latency
        spikes).  Until enough samples exist, the frame's median colour stands in.
        """
        cfg = self.cfg
        h, w = lab.shape[:2]
        f = cfg.bg_scale
        small = cv2.resize(lab, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA)
        if self._ring is None or self._ring.shape[1:] != small.shape:
            self._ring = np.empty((cfg.bg_window,) + small.shape, np.uint8)
            self._ring_n = 0
            self._ring_i = 0
            self._frame_i = 0
            self._bg_small = None
        if self._frame_i % cfg.bg_every == 0:
            self._ring[self._ring_i] = small
            self._ring_i = (self._ring_i + 1) % cfg.bg_window
            self._ring_n = min(self._ring_n + 1, cfg.bg_window)
        self._frame_i += 1
        if self._ring_n < cfg.bg_min_samples:
            c = np.median(small.reshape(-1, 3), axis=0)
            out = np.empty_like(lab)
            out[:] = np.round(c).astype(np.uint8)
            self._bg_full = out
            self._bg_lo = self._bg_hi = None
            return out
        if self._bg_small is None:
            self._bg_small = np.median(self._ring[: self._ring_n], axis=0).astype(np.uint8)
        else:
            rows = small.shape[0]
            band = max(1, -(-rows // cfg.bg_every))
            r0 = (self._frame_i * band) % rows
            r1 = min(rows, r0 + band)
            self._bg_small[r0:r1] = np.median(self._ring[: self._ring_n, r0:r1], axis=0)
        if self._bg_full is None or self._bg_full.shape != lab.shape or self._ring_n == cfg.bg_min_samples:
            self._bg_full = np.empty_like(lab)
            self._bg_lo = self._bg_hi = None
            self._frame_up = -1
        # The background changes slowly: bring it to full size once per sampling period.
        if self._frame_i // cfg.bg_every != self._frame_up:
            self._frame_up = self._frame_i // cfg.bg_every
            cv2.resize(self._bg_small, (w, h), dst=self._bg_full, interpolation=cv2.INTER_LINEAR)
            if cfg.bg_envelope > 0:
                k = np.ones((2 * cfg.bg_envelope + 1,) * 2, np.uint8)
                if self._bg_lo is None or self._bg_hi is None:
                    self._bg_lo, self._bg_hi = np.empty_like(lab), np.empty_like(lab)
                cv2.resize(cv2.erode(self._bg_small, k), (w, h), dst=self._bg_lo,
                           interpolation=cv2.INTER_LINEAR)
                cv2.resize(cv2.dilate(self._bg_small, k), (w, h), dst=self._bg_hi,
                           interpolation=cv2.INTER_LINEAR)
        return self._bg_full

    @staticmethod
    def _solidity(c: np.ndarray) -> float:
        hull = cv2.contourArea(cv2.convexHull(c))
        return cv2.contourArea(c) / hull if hull > 0 else 0.0

    @staticmethod
    def _touches(c: np.ndarray, W: int, H: int) -> bool:
        x, y, w, h = cv2.boundingRect(c)
        return x <= 2 or y <= 2 or x + w >= W - 3 or y + h >= H - 3

    def _distinct(self, parts: list[np.ndarray], lab: np.ndarray | None) -> bool:
        """Parts of a cut look like separate objects: different colours, or each convex."""
        sol = []
        for p in parts:
            hull = cv2.contourArea(cv2.convexHull(p))
            sol.append(cv2.contourArea(p) / hull if hull > 0 else 0.0)
        if min(sol) >= self.cfg.split_part_solidity:
            return True
        if lab is None:
            return False
        means = []
        for p in parts:
            x, y, w, h = cv2.boundingRect(p)
            m = np.zeros((h, w), np.uint8)
            cv2.drawContours(m, [p - np.array([x, y], np.int32)], -1, 255, -1)
            means.append(np.array(cv2.mean(lab[y:y + h, x:x + w], m)[:3]) * self._w)
        return max(float(np.abs(a - b).sum()) for a in means for b in means) >= \
            self.cfg.split_colour_min

    def _split(self, c: np.ndarray, depth: int = 0, lab: np.ndarray | None = None
               ) -> list[np.ndarray]:
        """Touching objects → separate contours, cut between two deep concavities.

        Two convex objects pressed together leave two deep convexity defects facing each
        other; the shortest cut between deep defects (relative to their depth) separates
        them.  A cut is kept only if every part is object-sized (a bottle's neck is not).
        """
        cfg = self.cfg
        if depth >= 3 or len(c) < 8:
            return [c]
        hull = cv2.convexHull(c, returnPoints=False)
        if hull is None or len(hull) < 4:
            return [c]
        try:
            dfx = cv2.convexityDefects(c, np.sort(hull, axis=0))
        except cv2.error:
            return [c]
        if dfx is None:
            return [c]
        deep = [(int(f), d / 256.0) for _, _, f, d in dfx.reshape(-1, 4) if d / 256.0 >= cfg.split_depth_px]
        if len(deep) < 2:
            return [c]
        pts = c[:, 0, :].astype(np.float64)
        cands = []
        for i in range(len(deep)):
            for j in range(i + 1, len(deep)):
                (fi, di), (fj, dj) = deep[i], deep[j]
                L = float(np.hypot(*(pts[fi] - pts[fj])))
                cands.append((L / (di + dj), fi, fj))
        cands.sort()
        x, y, w, h = cv2.boundingRect(c)
        for ratio, fi, fj in cands[:4]:
            if ratio > cfg.split_max_ratio:
                break
            m = np.zeros((h + 2, w + 2), np.uint8)
            off = np.array([1 - x, 1 - y])
            cv2.drawContours(m, [c], -1, 255, -1, offset=tuple(int(o) for o in off))
            p0 = tuple(int(v) for v in pts[fi] + off)
            p1 = tuple(int(v) for v in pts[fj] + off)
            cv2.line(m, p0, p1, 0, 2)
            cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            parts = [p for p in cs if cv2.contourArea(p) >= cfg.min_area_px]
            if len(parts) < 2 or any(
                    cv2.contourArea(p) < cfg.split_min_part_px
                    or min(cv2.minAreaRect(p)[1]) < cfg.split_min_width_px for p in parts):
                continue
            parts = [p - off.astype(np.int32) for p in parts]
            if not self._distinct(parts, lab):
                continue  # one irregular object (a crumpled bag), not several
            out: list[np.ndarray] = []
            for p in parts:
                out += self._split(p, depth + 1, lab)
            return out
        return [c]

    def blobs(self, mask: np.ndarray, lab: np.ndarray | None = None) -> list[np.ndarray]:
        cfg = self.cfg
        cs, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        max_area = cfg.max_area_frac * mask.shape[0] * mask.shape[1]
        H, W = mask.shape[:2]
        out = []
        for c in cs:
            a = cv2.contourArea(c)
            if a < cfg.min_area_px or a > max_area:
                continue
            if cfg.split_touching:
                hull = cv2.contourArea(cv2.convexHull(c))
                if hull > 0 and a / hull < cfg.split_solidity:
                    parts = self._split(c, lab=lab)
                    bx, by, bw, bh = cv2.boundingRect(c)
                    if len(parts) > 1 and (bx <= 2 or by <= 2 or bx + bw >= W - 3
                                           or by + bh >= H - 3):
                        # A cluster cut by the frame edge: the part at the edge is a partial
                        # view (the filter drops it); an inner part counts only if it is a
                        # whole, convex object, not a piece of something half out of view.
                        parts = [p for p in parts if self._touches(p, W, H)
                                 or self._solidity(p) >= cfg.edge_part_solidity]
                    out += parts
                    continue
            out.append(c)
        return out

    # -- features ----------------------------------------------------------------
    @staticmethod
    def features(frame_bgr: np.ndarray, lab: np.ndarray, contour: np.ndarray,
                 bg: np.ndarray | None = None) -> np.ndarray:
        """Colour and shape of one blob; ``bg`` (the belt background, Lab) makes lightness
        relative to the belt under the object, so lens shading does not change it."""
        x, y, w, h = cv2.boundingRect(contour)
        m = np.zeros((h, w), np.uint8)
        cv2.drawContours(m, [contour], -1, 255, -1, offset=(-x, -y))
        m = cv2.erode(m, None, iterations=1)  # edge pixels mix belt and object colour
        if not cv2.countNonZero(m):
            m[:] = 255
        hsv = cv2.cvtColor(frame_bgr[y:y + h, x:x + w], cv2.COLOR_BGR2HSV)
        # Hue histogram weighted by saturation (grey pixels have no meaningful hue).
        h2 = cv2.calcHist([hsv], [0, 1], m, [HUE_BINS, 4], [0, 180, 0, 256])
        n_px = max(float(h2.sum()), 1.0)
        hist = (h2 @ np.array([0.125, 0.375, 0.625, 0.875], np.float32)) / n_px
        _, s_mean, v_mean, _ = cv2.mean(hsv, m)
        lm, ls = cv2.meanStdDev(lab[y:y + h, x:x + w], mask=m)
        lm, ls = lm.ravel(), ls.ravel()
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
        l_mean = float(lm[0])
        l_bg = float(cv2.mean(bg[y:y + h, x:x + w], m)[0]) if bg is not None else 128.0
        colour = [
            l_mean / max(l_bg, 1.0) / 4.0,
            s_mean / 255.0, v_mean / 255.0,
            float(ls[0]) / 64.0,
            l_mean / 255.0, (float(lm[1]) - 128) / 64.0,
            (float(lm[2]) - 128) / 64.0,
        ]
        prof = ClassicalDetector._profiles(lab, contour, l_bg)
        return np.array(list(hist * 4.0) + colour + shape + prof, np.float32)

    @staticmethod
    def _profiles(lab: np.ndarray, contour: np.ndarray, l_bg: float) -> list[float]:
        """Lightness across and along the object, and its width along it, in its own frame.

        A lying cylinder (bottle, can) is bright in a band and dark at its sides; a carton
        or bag is flat; a bottle narrows to a neck at one end.  Profiles are folded
        (object direction is ambiguous) and an asymmetry term keeps "one end differs".
        """
        x, y, w, h = cv2.boundingRect(contour)
        c = contour - np.array([x, y], np.int32)
        (cx, cy), (rw, rh), ang = cv2.minAreaRect(c)
        if rw < rh:  # make the long axis horizontal in the patch
            rw, rh, ang = rh, rw, ang + 90.0
        rw, rh = max(int(rw), 4), max(int(rh), 4)
        M = cv2.getRotationMatrix2D((cx, cy), ang, 1.0)
        M[:, 2] += (rw / 2.0 - cx, rh / 2.0 - cy)
        patch = cv2.warpAffine(lab[y:y + h, x:x + w, 0], M, (rw, rh), flags=cv2.INTER_LINEAR)
        m = np.zeros((h, w), np.uint8)
        cv2.drawContours(m, [c], -1, 255, -1)
        mp = cv2.warpAffine(m, M, (rw, rh), flags=cv2.INTER_NEAREST)
        p = cv2.resize(patch.astype(np.float32) * (mp > 0), (16, 8), interpolation=cv2.INTER_AREA)
        mk = cv2.resize((mp > 0).astype(np.float32), (16, 8), interpolation=cv2.INTER_AREA)
        lum = p / np.maximum(mk, 1e-3) / max(l_bg, 1.0)
        across = lum.mean(axis=1)  # 8, across the short axis
        along = lum.mean(axis=0)  # 16, along the long axis
        width = mk.mean(axis=0)  # 16: how full each slice is (a neck is not)
        def fold(v: np.ndarray) -> list[float]:
            f = (v + v[::-1]) / 2.0
            return list(f[: len(v) // 2])
        return (fold(across) + fold(along.reshape(8, 2).mean(axis=1))
                + fold(width.reshape(8, 2).mean(axis=1))
                + [float(np.abs(width - width[::-1]).mean()) * 4.0,
                   float(np.abs(along - along[::-1]).mean())])

    # -- detector ------------------------------------------------------------------
    def extract(self, frame_bgr: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """(contour, features) for every blob: the training view of the detector."""
        lab = self._lab(frame_bgr)
        mask = self.foreground(frame_bgr, lab)
        return [(c, self.features(frame_bgr, lab, c, self._bg_full))
                for c in self.blobs(mask, lab)]

    def _classified(self, frame_bgr: np.ndarray, lab: np.ndarray, contours: list[np.ndarray]
                    ) -> list[tuple[np.ndarray, int, float]]:
        """(contour, class, confidence) per object; novel blobs are tried as piles."""
        out = []
        novel = (self.cfg.novel_dist if self.cfg.pile_split and self.X is not None
                 and len(self.X) else math.inf)
        for c in contours:
            cid, conf, dist = self.classify_d(self.features(frame_bgr, lab, c, self._bg_full))
            # (At the frame edge every blob is unlike a whole object: partial, not a pile.)
            if dist > novel and not self._touches(c, lab.shape[1], lab.shape[0]):
                parts = self._carve_round(frame_bgr, lab, c) or self._pile_split(lab, c)
                if len(parts) > 1:
                    cls = [self.classify_d(self.features(frame_bgr, lab, p, self._bg_full))
                           for p in parts]
                    # Kept if some part is a clearly recognised object; the largest part
                    # still unlike anything learnt (half covered) takes the whole blob's
                    # class, unless a recognised part already has it.
                    # Parts all of one class are one object cut along its own lines (a
                    # carton's fold, its print): the blob stays whole.
                    known = {pid for pid, _, d in cls if d <= novel}
                    if known:
                        rest = [i for i, (_, _, d) in enumerate(cls) if d > novel]
                        big = max(rest, key=lambda i: cv2.contourArea(parts[i]), default=-1)
                        got = [(p, cid, conf) if i == big and cid not in known else (p, pid, pc)
                               for i, (p, (pid, pc, _)) in enumerate(zip(parts, cls))]
                        if len({g[1] for g in got
                                if self.names[g[1]] not in self.cfg.ignore}) >= 2:
                            out += got
                            continue
            out.append((c, cid, conf))
        return out

    def _carve_round(self, frame_bgr: np.ndarray, lab: np.ndarray, c: np.ndarray
                     ) -> list[np.ndarray]:
        """A recognised round object in a novel blob and what is left of the blob around
        it: ``[circle, *rest]``, or ``[]`` when there is none."""
        cfg = self.cfg
        if not cfg.round_labels:
            return []
        x, y, w, h = cv2.boundingRect(c)
        m = np.zeros((h, w), np.uint8)
        cv2.drawContours(m, [c], -1, 255, -1, offset=(-x, -y))
        L = cv2.GaussianBlur(lab[y:y + h, x:x + w, 0], (5, 5), 1.2)
        r0, r1 = cfg.round_radius_px
        found = cv2.HoughCircles(L, cv2.HOUGH_GRADIENT_ALT, 1.5, float(r0), param1=cfg.round_edge,
                                 param2=cfg.round_perfect, minRadius=r0, maxRadius=r1)
        if found is None:
            return []
        for cx, cy, r in found[0][:3]:
            disk = np.zeros((h, w), np.uint8)
            cv2.circle(disk, (int(round(cx)), int(round(cy))), int(round(r)), 255, -1)
            area = cv2.countNonZero(disk)
            if not area or cv2.countNonZero(cv2.bitwise_and(disk, m)) < cfg.round_inside * area:
                continue
            circle = cv2.findContours(disk, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)[0]
            if not circle:
                continue
            top = circle[0] + np.array([x, y], np.int32)
            cid, _, d = self.classify_d(self.features(frame_bgr, lab, top, self._bg_full))
            if self.names[cid] not in cfg.round_labels or d > cfg.novel_dist:
                continue
            # the rest of the blob, less a rim for the round object's soft edge and shadow
            rest = cv2.bitwise_and(m, cv2.bitwise_not(cv2.dilate(disk, self._k_close, iterations=2)))
            rest = cv2.morphologyEx(rest, cv2.MORPH_OPEN, self._k_close)
            cs, _ = cv2.findContours(rest, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            others = [p + np.array([x, y], np.int32) for p in cs
                      if cv2.contourArea(p) >= cfg.split_min_part_px
                      and min(cv2.minAreaRect(p)[1]) >= cfg.split_min_width_px]
            if others:
                # what lies under it may be a pile itself (fruit on a carton on a bag)
                out = [top]
                for p in others:
                    _, _, dp = self.classify_d(self.features(frame_bgr, lab, p, self._bg_full))
                    out += self._pile_split(lab, p) if dp > cfg.novel_dist else [p]
                return out
        return []

    def _pile_split(self, lab: np.ndarray, c: np.ndarray) -> list[np.ndarray]:
        """Objects lying on each other → one contour each, cut along the dark lines inside
        the blob (an outline's dark rim, the contact shadow of the object on top).

        Dark lines: black-hat of lightness.  What remains of the blob are markers (the
        sizeable pieces), and a watershed gives every blob pixel to one of them.  A part
        enclosed by another (print on a carton) is dropped; parts must be object-sized,
        object-wide and fairly convex, or the blob stays whole.
        """
        cfg = self.cfg
        x, y, w, h = cv2.boundingRect(c)
        m = np.zeros((h, w), np.uint8)
        cv2.drawContours(m, [c], -1, 255, -1, offset=(-x, -y))
        L = lab[y:y + h, x:x + w, 0]
        bh = cv2.morphologyEx(L, cv2.MORPH_BLACKHAT, self._k_line)
        inner = cv2.bitwise_and(m, cv2.compare(bh, cfg.pile_line, cv2.CMP_LT))
        inner = cv2.morphologyEx(inner, cv2.MORPH_OPEN, self._k_close)  # thin strips go
        n, cc, st, _ = cv2.connectedComponentsWithStats(inner, connectivity=4)
        markers = np.zeros((h, w), np.int32)
        k = 0
        for i in range(1, n):
            if st[i, cv2.CC_STAT_AREA] >= cfg.split_min_part_px / 3:
                k += 1
                markers[cc == i] = k
        if k < 2:
            return [c]
        markers[m == 0] = k + 1  # the belt around the blob
        img = cv2.cvtColor(L, cv2.COLOR_GRAY2BGR)
        cv2.watershed(img, markers)
        parts = []
        for r in range(1, k + 1):
            pm = cv2.morphologyEx(((markers == r) & (m > 0)).astype(np.uint8), cv2.MORPH_CLOSE,
                                  self._k_close)
            cs, _ = cv2.findContours(pm, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            if cs:
                parts.append(max(cs, key=cv2.contourArea))
        areas = [cv2.contourArea(p) for p in parts]
        cents = [cv2.minAreaRect(p)[0] for p in parts]
        parts = [p for i, p in enumerate(parts)
                 if not any(j != i and areas[j] > areas[i]
                            and cv2.pointPolygonTest(parts[j], cents[i], False) > 0
                            for j in range(len(parts)))]
        parts = [p for p in parts if cv2.contourArea(p) >= cfg.split_min_part_px
                 and min(cv2.minAreaRect(p)[1]) >= cfg.split_min_width_px
                 and self._solidity(p) >= cfg.pile_part_solidity]
        if len(parts) < 2:
            return [c]
        return [p + np.array([x, y], np.int32) for p in parts]

    def detect(self, frame_bgr: np.ndarray) -> list[RawDetection]:
        t0 = time.perf_counter_ns()
        lab = self._lab(frame_bgr)
        mask = self.foreground(frame_bgr, lab)
        t1 = time.perf_counter_ns()
        contours = self.blobs(mask, lab)
        t2 = time.perf_counter_ns()
        out = []
        for c, cid, conf in self._classified(frame_bgr, lab, contours):
            if self.names[cid] in self.cfg.ignore:
                continue
            x, y, w, h = cv2.boundingRect(c)
            rect = cv2.minAreaRect(c)
            if self.names[cid] in self.cfg.centroid_labels:
                # Irregular outline: the area centroid is steadier than the box centre
                # (which follows the extreme points) and is where a suction cup holds best.
                mo = cv2.moments(c)
                if mo["m00"] > 0:
                    rect = ((mo["m10"] / mo["m00"], mo["m01"] / mo["m00"]), rect[1], rect[2])
            out.append(from_min_area_rect(rect, self.names[cid], conf, cid,
                                          box=(float(x), float(y), float(x + w), float(y + h))))
        t3 = time.perf_counter_ns()
        self.last_times = StageTimes(pre_ns=t1 - t0, infer_ns=t2 - t1, post_ns=t3 - t2)
        return out
