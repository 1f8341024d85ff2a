"""Target filter: pixel detections → belt-plane :class:`cell.core.image.Detection`.

Steps per frame: map each detection to the belt plane through the calibration's
``pixel_to_plane(u, v) -> (x_mm, y_mm)``; drop partial views at the frame border, objects
outside the belt's region of interest, sizes outside limits and low confidences (per
class); then merge views of the same object across consecutive frames by belt-plane
position, advanced by the belt travel between exposures.  A merged object carries a class
vote and its best view (highest confidence, nearest the image centre).

Emission (``emit``), each object once: ``"confirm"`` as soon as it has ``min_hits`` views
(lowest latency); ``"settled"`` once it has travelled ``settle_mm`` in view (enough views
for the class vote and the height estimate) or when it leaves the view; ``"exit"`` when
it leaves the view (every view voted).

Parallax: the camera sees an object's outline at some height above the belt, so mapped
onto the belt plane it appears pushed away from the camera's nadir by ``k = H / (H - h)``
(H camera height).  With the camera centre known (``camera_centre_mm``, from the
calibration) the filter estimates ``h`` from the object's apparent speed (``k`` times the
belt speed, motion parallax) once the object has moved ``parallax_span_mm`` in view, or
from a per-class height prior (``a × width + b``), and corrects centre and size.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from cell.core.image import Detection
from cell.vision.detector import RawDetection, wrap_angle_deg

PixelToPlane = Callable[[float, float], tuple[float, float]]

INF = math.inf


@dataclass(frozen=True, slots=True)
class FilterConfig:
    # Belt travel direction in the plane frame (the board frame: +x along the belt).
    belt_direction_deg: float = 0.0
    # Belt velocity along its direction, mm/s; None = estimate it from matched views.
    belt_speed_mm_s: float | None = None
    # Region of interest in belt-aligned coordinates (across: between the belt edges).
    roi_across_mm: tuple[float, float] = (-INF, INF)
    roi_along_mm: tuple[float, float] = (-INF, INF)
    min_width_mm: float = 5.0
    max_width_mm: float = 200.0
    min_length_mm: float = 5.0
    max_length_mm: float = 400.0
    min_confidence: float = 0.3
    class_confidence: tuple[tuple[str, float], ...] = ()  # per-label overrides
    labels: tuple[str, ...] = ()  # accepted labels; empty = all
    border_margin_px: float = 4.0  # boxes this close to the frame edge are partial views
    merge_gate_mm: float = 25.0
    min_hits: int = 2
    max_missed: int = 15  # frames without a view before an object is closed (1 s at 15 fps:
    # with the belt speed known, a briefly missed object is found again where it should be)
    emit: str = "settled"  # "confirm" | "settled" | "exit"
    settle_mm: float = 200.0
    # Camera centre in the plane frame (x, y, height above the belt); None = no parallax fix.
    camera_centre_mm: tuple[float, float, float] | None = None
    parallax: str = "auto"  # "auto" (motion, else prior) | "prior" | "off"
    parallax_span_mm: float = 120.0
    parallax_max_resid_mm: float = 2.0  # along-belt fit residual (std) for the motion estimate
    # Centre from a straight-line fit of all views (a belt moves objects on straight lines)
    # at the best view's time, once this many views exist: a noisy detector's centre
    # jitter averages out.  0 = the best view's own centre.
    fit_min_views: int = 4
    max_height_mm: float = 150.0  # taller outlines are not believed
    # An outline measured this much higher than its class's prior lies on something else
    # (reported as the detection's ``raised_mm``); below, prior scatter (a tall carton).
    raised_min_mm: float = 20.0
    # Outline height above the belt per label: a × width + b (mm); "*" for the rest.
    height_prior: tuple[tuple[str, float, float], ...] = (
        ("plastic_bottle", 0.8, 0.0), ("glass_bottle", 0.8, 0.0), ("metal_can", 0.8, 0.0),
        ("fruit", 0.8, 0.0), ("carton", 0.0, 40.0), ("bag", 0.0, 10.0), ("*", 0.0, 35.0))

    def threshold(self, label: str) -> float:
        for k, v in self.class_confidence:
            if k == label:
                return v
        return self.min_confidence


@dataclass(slots=True)
class _View:
    raw: RawDetection
    t_ns: int
    x: float
    y: float
    angle_deg: float
    width_mm: float
    length_mm: float
    score: float


@dataclass(slots=True)
class _Track:
    tid: int
    x: float  # position at t_ns
    y: float
    t_ns: int
    best: _View
    votes: dict[str, float] = field(default_factory=dict)
    hits: int = 0
    missed: int = 0
    emitted: bool = False
    ts: list[float] = field(default_factory=list)  # view times (s) and along-belt positions
    along: list[float] = field(default_factory=list)
    xs: list[float] = field(default_factory=list)  # plane positions of the views
    ys: list[float] = field(default_factory=list)


class TargetFilter:
    def __init__(self, cfg: FilterConfig, pixel_to_plane: PixelToPlane) -> None:
        if cfg.emit not in ("confirm", "settled", "exit"):
            raise ValueError(f"emit must be 'confirm', 'settled' or 'exit', not {cfg.emit!r}")
        if cfg.parallax not in ("auto", "prior", "off"):
            raise ValueError(f"parallax must be 'auto', 'prior' or 'off', not {cfg.parallax!r}")
        self.cfg = cfg
        self.p2p = pixel_to_plane
        a = math.radians(cfg.belt_direction_deg)
        self._dir = (math.cos(a), math.sin(a))
        self._v = (0.0, 0.0)
        self._v_known = cfg.belt_speed_mm_s is not None
        if self._v_known:
            self.set_speed(float(cfg.belt_speed_mm_s))  # type: ignore[arg-type]
        self._tracks: list[_Track] = []
        self._next_id = 1
        self.rejected: dict[str, int] = {}
        # the latest frame's raw detections (by id()) → the object they were merged into, for a
        # display that marks what the cell tracks; rejected ones are absent
        self.frame_tracks: dict[int, int] = {}

    # -- belt motion ---------------------------------------------------------------
    def set_speed(self, speed_mm_s: float) -> None:
        """Belt speed along its direction (from the encoder velocity, if the cell has it)."""
        self._v = (speed_mm_s * self._dir[0], speed_mm_s * self._dir[1])
        self._v_known = True

    @property
    def velocity_mm_s(self) -> tuple[float, float]:
        return self._v

    # -- per view --------------------------------------------------------------------
    def _reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1

    def to_plane(self, d: RawDetection) -> tuple[float, float, float, float, float]:
        """Centre (x, y), short-edge angle, width and length on the belt plane."""
        c = d.corners()
        many = getattr(self.p2p, "many", None)
        if many is not None:  # one call for the centre and the four corners
            q = many(np.vstack([[d.cx, d.cy], c]))
            x, y = float(q[0, 0]), float(q[0, 1])
            p = q[1:]
        else:
            x, y = self.p2p(d.cx, d.cy)
            p = np.array([self.p2p(float(u), float(v)) for u, v in c])
        short = ((p[0] - p[1]) + (p[3] - p[2])) / 2.0
        long_ = ((p[1] - p[2]) + (p[0] - p[3])) / 2.0
        w, ln = float(np.hypot(*short)), float(np.hypot(*long_))
        if w > ln:  # the map stretched the rectangle the other way
            w, ln, short = ln, w, long_
        ang = wrap_angle_deg(math.degrees(math.atan2(short[1], short[0])))
        return float(x), float(y), ang, w, ln

    def _accept(self, d: RawDetection, shape: tuple[int, int]) -> _View | None:
        cfg = self.cfg
        if cfg.labels and d.label not in cfg.labels:
            self._reject("label")
            return None
        if d.confidence < cfg.threshold(d.label):
            self._reject("confidence")
            return None
        h, w = shape
        m = cfg.border_margin_px
        x1, y1, x2, y2 = d.box
        if x1 <= m or y1 <= m or x2 >= w - 1 - m or y2 >= h - 1 - m:
            self._reject("border")
            return None
        x, y, ang, wmm, lmm = self.to_plane(d)
        along = x * self._dir[0] + y * self._dir[1]
        across = -x * self._dir[1] + y * self._dir[0]
        if not (cfg.roi_across_mm[0] <= across <= cfg.roi_across_mm[1]
                and cfg.roi_along_mm[0] <= along <= cfg.roi_along_mm[1]):
            self._reject("roi")
            return None
        if not (cfg.min_width_mm <= wmm <= cfg.max_width_mm
                and cfg.min_length_mm <= lmm <= cfg.max_length_mm):
            self._reject("size")
            return None
        # Best view: confident and central (less distortion, least occluded by the edge).
        r = math.hypot((d.cx - w / 2) / (w / 2), (d.cy - h / 2) / (h / 2))
        return _View(d, 0, x, y, ang, wmm, lmm, d.confidence - 0.1 * r)

    # -- per frame -----------------------------------------------------------------
    def update(self, raws: Sequence[RawDetection], t_exposure_ns: int,
               image_shape: tuple[int, ...]) -> list[Detection]:
        """Take one frame's detections; return the objects to send now."""
        shape = (int(image_shape[0]), int(image_shape[1]))
        self.frame_tracks = {}
        views = []
        for d in raws:
            v = self._accept(d, shape)
            if v is not None:
                v.t_ns = t_exposure_ns
                views.append(v)
        # Predict every open object to this exposure, then match nearest pairs first.
        pairs = []
        for ti, tr in enumerate(self._tracks):
            dt = (t_exposure_ns - tr.t_ns) * 1e-9
            px, py = tr.x + self._v[0] * dt, tr.y + self._v[1] * dt
            for vi, v in enumerate(views):
                dist = math.hypot(v.x - px, v.y - py)
                if dist <= self.cfg.merge_gate_mm:
                    pairs.append((dist, ti, vi))
        pairs.sort()
        used_t: set[int] = set()
        used_v: set[int] = set()
        moves = []
        for _, ti, vi in pairs:
            if ti in used_t or vi in used_v:
                continue
            used_t.add(ti)
            used_v.add(vi)
            tr, v = self._tracks[ti], views[vi]
            dt = (t_exposure_ns - tr.t_ns) * 1e-9
            if dt > 0:
                moves.append(((v.x - tr.x) / dt, (v.y - tr.y) / dt))
            self._add_view(tr, v)
            self.frame_tracks[id(v.raw)] = tr.tid
        if moves and not self._v_known:
            # Median of this frame's object motions, smoothed: robust to one bad match.
            mv = np.median(np.array(moves), axis=0)
            self._v = (0.7 * self._v[0] + 0.3 * float(mv[0]),
                       0.7 * self._v[1] + 0.3 * float(mv[1]))
        n_old = len(self._tracks)
        for vi, v in enumerate(views):
            if vi not in used_v:
                # Inside an unmatched object's predicted outline: that object, seen off-centre
                # (its view jumped past the gate), or a fragment of it (a cut through a
                # cluster at the frame edge) — never a new object.
                host = self._host(v, t_exposure_ns, used_t, n_old)
                if host is not None:
                    tr = self._tracks[host]
                    used_t.add(host)
                    if self._similar(tr.best, v):
                        self._add_view(tr, v)
                        self.frame_tracks[id(v.raw)] = tr.tid
                    else:
                        self._reject("fragment")
                    continue
                tr = _Track(self._next_id, v.x, v.y, v.t_ns, v)
                self._next_id += 1
                self._add_view(tr, v)
                self.frame_tracks[id(v.raw)] = tr.tid
                self._tracks.append(tr)
        out: list[Detection] = []
        keep: list[_Track] = []
        emit = self.cfg.emit
        for tr in self._tracks:
            if tr.t_ns != t_exposure_ns:  # not seen in this frame
                tr.missed += 1
            if tr.missed > self.cfg.max_missed:
                if emit != "confirm" and not tr.emitted and tr.hits >= self.cfg.min_hits:
                    out.append(self._detection(tr))
                continue
            if not tr.emitted and tr.hits >= self.cfg.min_hits and (
                    emit == "confirm"
                    or (emit == "settled" and self._span(tr) >= self.cfg.settle_mm)):
                tr.emitted = True
                out.append(self._detection(tr))
            keep.append(tr)
        self._tracks = keep
        return out

    def _host(self, v: _View, t_ns: int, used: set[int], n: int) -> int | None:
        """The unmatched open object whose predicted outline holds the view's centre."""
        for ti in range(n):
            if ti in used:
                continue
            tr = self._tracks[ti]
            dt = (t_ns - tr.t_ns) * 1e-9
            dx = v.x - (tr.x + self._v[0] * dt)
            dy = v.y - (tr.y + self._v[1] * dt)
            a = math.radians(tr.best.angle_deg)  # short edge direction on the plane
            across = dx * math.cos(a) + dy * math.sin(a)
            along = -dx * math.sin(a) + dy * math.cos(a)
            if abs(across) <= tr.best.width_mm / 2 and abs(along) <= tr.best.length_mm / 2:
                return ti
        return None

    @staticmethod
    def _similar(a: _View, b: _View, tol: float = 0.2) -> bool:
        return (abs(a.width_mm - b.width_mm) <= tol * a.width_mm
                and abs(a.length_mm - b.length_mm) <= tol * a.length_mm)

    def flush(self) -> list[Detection]:
        """End of stream: send every object not sent yet that has enough views."""
        out = [self._detection(t) for t in self._tracks
               if not t.emitted and t.hits >= self.cfg.min_hits]
        self._tracks = []
        return out

    @property
    def open_tracks(self) -> int:
        return len(self._tracks)

    @staticmethod
    def _span(tr: _Track) -> float:
        return max(tr.along) - min(tr.along) if tr.along else 0.0

    def _add_view(self, tr: _Track, v: _View) -> None:
        tr.x, tr.y, tr.t_ns = v.x, v.y, v.t_ns
        tr.ts.append(v.t_ns * 1e-9)
        tr.along.append(v.x * self._dir[0] + v.y * self._dir[1])
        tr.xs.append(v.x)
        tr.ys.append(v.y)
        tr.hits += 1
        tr.missed = 0
        tr.votes[v.raw.label] = tr.votes.get(v.raw.label, 0.0) + v.raw.confidence
        if v.score > tr.best.score or tr.best is v:
            tr.best = v

    @staticmethod
    def _fit_at(tr: _Track, t: float) -> tuple[float, float]:
        """Plane position at ``t`` from a line fit of the views, outliers dropped once."""
        ts = np.array(tr.ts) - t
        P = np.column_stack([tr.xs, tr.ys])
        A = np.column_stack([np.ones_like(ts), ts])
        keep = np.ones(len(ts), bool)
        for _ in range(2):
            coef, *_ = np.linalg.lstsq(A[keep], P[keep], rcond=None)
            r = np.hypot(*(P - A @ coef).T)
            lim = max(3.0, 3.0 * float(np.median(r[keep])))
            new = r <= lim
            if new.sum() < 3 or (new == keep).all():
                break
            keep = new
        return float(coef[0, 0]), float(coef[0, 1])

    def _prior(self, label: str) -> tuple[float, float]:
        """(a, b) of the label's outline height prior, a × true width + b."""
        a, b = 0.0, 0.0
        for lab, aa, bb in self.cfg.height_prior:
            if lab == label or lab == "*":
                a, b = aa, bb
                if lab == label:
                    break
        return a, b

    def prior_height(self, label: str, width_mm: float) -> float:
        """Outline height for a label from its apparent width (solved for the parallax)."""
        cam = self.cfg.camera_centre_mm
        H = cam[2] if cam else math.inf
        a, b = self._prior(label)
        # h = a·w_true + b with w_true = w·(H − h)/H  →  h = (a·w + b) / (1 + a·w/H)
        return (a * width_mm + b) / (1.0 + a * width_mm / H)

    def parallax_k(self, tr: _Track, label: str) -> tuple[float, str]:
        """The apparent magnification of an object's outline, and how it was found."""
        cam = self.cfg.camera_centre_mm
        if cam is None or self.cfg.parallax == "off":
            return 1.0, "off"
        H = cam[2]
        speed = math.hypot(*self._v)
        if (self.cfg.parallax == "auto" and self._v_known and speed > 1.0 and len(tr.ts) >= 6
                and self._span(tr) >= self.cfg.parallax_span_mm):
            t = np.array(tr.ts)
            a = np.array(tr.along)
            coef = np.polyfit(t - t.mean(), a, 1)
            resid = float(np.std(a - np.polyval(coef, t - t.mean())))
            k = float(coef[0]) / speed
            # Plausible (0 .. max_height tall) and a clean fit; noisy views use the prior.
            if (1.0 - 1e-3 <= k <= H / (H - self.cfg.max_height_mm)
                    and resid <= self.cfg.parallax_max_resid_mm):
                return max(k, 1.0), "motion"
        h = self.prior_height(label, tr.best.width_mm)
        return H / (H - min(h, 0.6 * H)), "prior"

    def _detection(self, tr: _Track) -> Detection:
        label = max(tr.votes.items(), key=lambda kv: kv[1])[0]
        b = tr.best
        x, y, w, ln = b.x, b.y, b.width_mm, b.length_mm
        if self.cfg.fit_min_views and len(tr.ts) >= self.cfg.fit_min_views:
            x, y = self._fit_at(tr, b.t_ns * 1e-9)
        k, how = self.parallax_k(tr, label)
        cam = self.cfg.camera_centre_mm
        raised = 0.0
        if how == "motion" and cam is not None:
            pa, pb = self._prior(label)  # at its measured (true) width: w / k
            raised = cam[2] * (1.0 - 1.0 / k) - (pa * w / k + pb)
            raised = raised if raised >= self.cfg.raised_min_mm else 0.0
        if cam is not None and k != 1.0:
            # The outline was seen magnified by k about the nadir: shrink it back.
            x = cam[0] + (x - cam[0]) / k
            y = cam[1] + (y - cam[1]) / k
            w, ln = w / k, ln / k
        return Detection(
            t_exposure_ns=b.t_ns,
            label=label,
            confidence=min(1.0, tr.votes[label] / tr.hits),
            u=b.raw.cx,
            v=b.raw.cy,
            x_mm=x,
            y_mm=y,
            angle_deg=b.angle_deg,
            width_mm=w,
            length_mm=ln,
            track_id=tr.tid,
            raised_mm=raised,
        )
