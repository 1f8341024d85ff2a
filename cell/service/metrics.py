"""Prometheus metrics of the running cell, read at scrape time (``GET /metrics``).

Nothing here runs on the scan thread.  The scan histograms are folded from the scan engine's
ring buffer (:class:`cell.cycle.RollingStats`) by :meth:`CellMetrics.fold`, which the web
server calls about once a second (and :meth:`CellMetrics.render` calls first): each fold bins
the samples added since the previous one into cumulative bucket counts, so the histograms are
true Prometheus histograms since start even though the buffer keeps only the last ``window``
scans.  Samples that were overwritten before a fold got to them are counted in
``cell_scan_samples_missed_total``, so ``_count + missed`` is the scans folded so far.  A fold
keeps at most ``window - 1`` samples (the oldest slot may be the one the scan is writing):
with the default window of 5000 and a 2 ms scan, folding every second misses nothing.

Everything else comes from :class:`cell.service.status.CellStatus` when scraped, and the pick
counters from the cell's event stream (:meth:`CellMetrics.on_event`, an event-sink handler).
Each :class:`CellMetrics` has its own registry: nothing registers in the global default one.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Iterator, Mapping, Sequence

import numpy as np
from prometheus_client import CollectorRegistry
from prometheus_client.exposition import CONTENT_TYPE_LATEST, choose_encoder, generate_latest
from prometheus_client.metrics_core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.utils import floatToGoString

from cell.core.image import Health
from cell.core.log import get_logger
from cell.core.quiet import wait_out_of_scan
from cell.fsm.cell_machine import CellState, FaultReason
from cell.service.status import CellStatus

if TYPE_CHECKING:
    from cell.cycle import RollingStats

#: Upper bounds (s) for a 2 ms scan: a healthy host is in the tens of µs late and a few hundred
#: µs long; 2 ms is a whole period; beyond it are the stalls that cause overruns.
SCAN_BUCKETS_S: tuple[float, ...] = (10e-6, 25e-6, 50e-6, 100e-6, 200e-6, 350e-6, 500e-6, 750e-6,
                                     1e-3, 1.5e-3, 2e-3, 3e-3, 5e-3, 10e-3, 20e-3, 50e-3)
#: Upper bounds (s) of one pick, approach to retreat.
PICK_BUCKETS_S: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0, 5.0, 10.0)

_AXES = ("x", "y", "z")
_BELT_MIN_INTERVAL_NS = 500_000_000  # encoder samples closer than this give a noisy speed

StatusFn = Callable[[], CellStatus]
QuietFn = Callable[[], tuple[int, int, int]]  # ScanEngine.quiet_window: (start, end, period) ns


@dataclass
class Buckets:
    """Cumulative histogram state: per-bucket counts (not cumulative; the last is +Inf) and sum."""

    bounds: np.ndarray  # upper bounds, in the samples' unit, ascending
    counts: np.ndarray = field(init=False)
    total: float = 0.0  # sum of the samples, in their unit

    def __post_init__(self) -> None:
        self.counts = np.zeros(len(self.bounds) + 1, dtype=np.int64)

    def add(self, samples: np.ndarray) -> None:
        if samples.size == 0:
            return
        # side="left": the first bound >= the sample, i.e. Prometheus' "le" (less or equal)
        idx = np.searchsorted(self.bounds, samples, side="left")
        self.counts += np.bincount(idx, minlength=len(self.counts))
        self.total += float(samples.sum())

    def family(self, name: str, doc: str, bounds_s: Sequence[float], scale: float) -> HistogramMetricFamily:
        """The histogram in seconds (``scale``: seconds per unit of the samples)."""
        cum = np.cumsum(self.counts)
        les = [floatToGoString(b) for b in bounds_s] + ["+Inf"]
        return HistogramMetricFamily(name, doc, buckets=list(zip(les, (float(c) for c in cum))),
                                     sum_value=self.total * scale, unit="seconds")


@dataclass(frozen=True)
class FoldResult:
    """What one :meth:`CellMetrics.fold` took from the ring buffer."""

    folded: int  # samples binned
    missed: int  # samples overwritten before this fold could read them


@dataclass
class _BeltSpeed:
    """Belt speed from two encoder samples at least ``_BELT_MIN_INTERVAL_NS`` apart."""

    mm_per_count: float
    ref: tuple[int, float] | None = None  # (t_ns, count) of the reference sample
    speed_m_s: float | None = None

    def update(self, t_ns: int, count: float, ok: bool) -> float | None:
        if not ok or not t_ns:
            self.ref, self.speed_m_s = None, None  # a gap in the encoder: start over
            return None
        if self.ref is None or t_ns < self.ref[0]:
            self.ref = (t_ns, count)
            return self.speed_m_s
        t0, c0 = self.ref
        if t_ns - t0 >= _BELT_MIN_INTERVAL_NS:
            self.speed_m_s = (count - c0) * self.mm_per_count * 1e-3 / ((t_ns - t0) * 1e-9)
            self.ref = (t_ns, count)
        return self.speed_m_s


class CellMetrics:
    """The cell's metrics in their own registry; see the module docstring.

    ``status``: the status now (``RuntimeHandler.cell_status``); ``engine_stats``: the scan
    engine's ``RollingStats`` (``runtime.engine.stats``); ``mm_per_count``: the belt
    encoder's scale (calibrated Ke, or ``1 / belt.counts_per_mm``) — without it no belt speed;
    ``quiet``: ``runtime.engine.quiet_window``, so that a fold never runs into a scan;
    ``belt_speed_mm_s``: the belt tracker's own speed (None while it has none), used instead of
    two scrapes' encoder samples when given.
    """

    def __init__(self, status: StatusFn, engine_stats: RollingStats, *, mm_per_count: float = 0.0,
                 quiet: QuietFn | None = None, scan_buckets_s: Sequence[float] = SCAN_BUCKETS_S,
                 belt_speed_mm_s: Callable[[], float | None] | None = None) -> None:
        self._status = status
        self._stats = engine_stats
        self._quiet = quiet
        self._bounds_s = tuple(float(b) for b in scan_buckets_s)
        bounds_ns = np.array([round(b * 1e9) for b in self._bounds_s], dtype=np.int64)
        if np.any(np.diff(bounds_ns) <= 0):
            raise ValueError("scan buckets must be strictly ascending")
        self._fold_lock = threading.Lock()
        self._lateness = Buckets(bounds_ns)
        self._duration = Buckets(bounds_ns.copy())
        self._folded_to = 0  # scan number up to which the buffer has been folded (or missed)
        self._missed = 0
        self._event_lock = threading.Lock()
        self._picks: dict[tuple[str, str], int] = {}
        self._pick_time = Buckets(np.array(PICK_BUCKETS_S, dtype=np.float64))
        self._gone: dict[tuple[str, str], int] = {}
        self._status_errors = 0
        self._belt = _BeltSpeed(mm_per_count) if mm_per_count > 0 else None
        self._belt_lock = threading.Lock()
        self._belt_speed = belt_speed_mm_s
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(self)

    # -- the scan histograms -------------------------------------------------------------------
    def fold(self) -> FoldResult:
        """Bin the scans added to the ring buffer since the previous fold (any thread but the
        scan's; cheap: a few numpy calls on at most ``window`` samples)."""
        with self._fold_lock:
            self._keep_out_of_scan()
            st = self._stats
            w = st.window
            n = st.n  # first: the samples below n are complete (add() bumps n after writing them)
            lo = self._folded_to
            if n < lo:  # a new buffer under the same object: start over, keep what was counted
                lo = self._folded_to = 0
            if n == lo:
                return FoldResult(0, 0)
            first = max(lo, n - w + 1)
            idx = np.arange(first, n) % w
            late, dur = st.lateness[idx], st.duration[idx]  # fancy indexing copies
            # The scan kept going while we copied: sample s's slot is rewritten by scan s + w,
            # which may already be writing while n == s + w.  Only samples above n_now - w are
            # certainly the ones we meant to read (none, if a whole window passed meanwhile).
            n_now = st.n
            safe = min(max(first, n_now - w + 1), n)
            late, dur = late[safe - first:], dur[safe - first:]
            self._lateness.add(late)
            self._duration.add(dur)
            missed = safe - lo
            self._missed += missed
            self._folded_to = n
            return FoldResult(n - safe, missed)

    def _keep_out_of_scan(self) -> None:
        # the fold holds the interpreter lock; do not start it just before a scan's deadline
        wait_out_of_scan(self._quiet)

    # -- the event stream ------------------------------------------------------------------------
    def on_event(self, ev: Any) -> None:
        """Event-sink handler (``runtime.sink.handlers.append(metrics.on_event)``): counts
        ``pick.done`` and ``target.gone``; ignores everything else.  Any thread."""
        name, f = _fields(ev)
        if name == "pick.done":
            key = (_label(f.get("category")), _label(f.get("result")))
            t0, t1 = f.get("t_start_ns"), f.get("t_end_ns")
            with self._event_lock:
                self._picks[key] = self._picks.get(key, 0) + 1
                if isinstance(t0, int) and isinstance(t1, int) and t1 >= t0:
                    self._pick_time.add(np.array([(t1 - t0) * 1e-9]))
        elif name == "target.gone":
            key = (_label(f.get("category", f.get("label"))), _label(f.get("state")))
            with self._event_lock:
                self._gone[key] = self._gone.get(key, 0) + 1

    # -- exposition --------------------------------------------------------------------------
    def render(self, accept: str | None = None) -> tuple[bytes, str]:
        """(body, content type) of ``GET /metrics``; folds first.  ``accept``: the request's
        Accept header, to answer OpenMetrics to a scraper that asks for it (None: text format)."""
        self.fold()
        if accept is None:
            return generate_latest(self.registry), CONTENT_TYPE_LATEST
        encode, content_type = choose_encoder(accept)
        return encode(self.registry), content_type

    def collect(self) -> Iterator[Metric]:
        """The registry's collector interface: everything, as it is now."""
        yield from self._scan_families()
        yield from self._event_families()
        try:
            s: CellStatus | None = self._status()
        except Exception as exc:  # noqa: BLE001 - a status that fails must not take the scan metrics down
            get_logger().error("metrics.status_failed", error=str(exc))
            s = None
        with self._event_lock:
            self._status_errors += s is None
            errors = self._status_errors
        yield _counter("cell_metrics_status_errors", "Scrapes whose cell status could not be read", errors)
        if s is not None:
            yield from self._status_families(s)

    def _scan_families(self) -> list[Metric]:
        with self._fold_lock:  # built under the lock, yielded after: a fold cannot tear them
            return [
                self._lateness.family("cell_scan_lateness_seconds",
                                      "How late each scan started after its deadline", self._bounds_s, 1e-9),
                self._duration.family("cell_scan_duration_seconds",
                                      "How long each scan (read, step, write) ran", self._bounds_s, 1e-9),
                _counter("cell_scan_samples_missed",
                         "Scans left out of the scan histograms: overwritten in the ring buffer before a fold",
                         self._missed),
            ]

    def _event_families(self) -> Iterator[Metric]:
        with self._event_lock:
            picks = dict(self._picks)
            gone = dict(self._gone)
            pick_time = Buckets(self._pick_time.bounds)
            pick_time.counts, pick_time.total = self._pick_time.counts.copy(), self._pick_time.total
        c = CounterMetricFamily("cell_picks", "Finished picks (pick.done events) by category and result",
                                labels=["category", "result"])
        for (cat, res), v in sorted(picks.items()):
            c.add_metric([cat, res], v)
        yield c
        yield pick_time.family("cell_pick_duration_seconds", "Duration of each finished pick, start to end",
                               PICK_BUCKETS_S, 1.0)
        c = CounterMetricFamily("cell_targets_gone",
                                "Targets that left the tracker (target.gone events) by category and final state",
                                labels=["category", "state"])
        for (cat, state), v in sorted(gone.items()):
            c.add_metric([cat, state], v)
        yield c

    def _status_families(self, s: CellStatus) -> Iterator[Metric]:
        sc = s.scan
        yield _counter("cell_scans", "Scans run since start", sc.cycles)
        yield _counter("cell_scan_overruns", "Scan periods skipped because a deadline was missed by a whole period",
                       sc.overruns)
        yield _counter("cell_scan_overrun_events", "Stalls that skipped one or more scan periods",
                       sc.overrun_events)
        yield _counter("cell_watchdog_trips", "Scans that ran past the watchdog limit", sc.watchdog_trips)
        yield _gauge("cell_scan_period_seconds", "Configured scan period", sc.period_ms * 1e-3)
        yield _gauge("cell_scan_lateness_max_seconds", "Largest scan lateness since start", sc.lateness_us.max * 1e-6)
        yield _gauge("cell_scan_duration_max_seconds", "Longest scan since start", sc.scan_us.max * 1e-6)
        yield _gauge("cell_scan_longest_stall_seconds", "Longest stall that skipped scan periods",
                     sc.longest_stall_ms * 1e-3)
        yield _gauge("cell_scan_spin_seconds", "How long the engine spins before each deadline now",
                     sc.spin_us * 1e-6)

        yield _state_set("cell_state", "The cell machine's state (1 for the current one)", "state",
                         [st.value for st in CellState], _value(s.state))
        current = s.fault.reason if s.fault is not None else None
        yield _state_set("cell_fault", "The fault the cell is in, by reason (all 0 when not faulted)", "reason",
                         [r.value for r in FaultReason], current)
        yield _gauge("cell_pick_busy", "1 while the pick machine is not idle", float(_value(s.pick) != "idle"))
        yield _gauge("cell_calibrated", "1 when a calibration is loaded", float(s.calibrated))
        yield _gauge("cell_targets_tracked", "Targets the tracker holds now", s.targets)

        up = GaugeMetricFamily("cell_device_up", "1 when the device answers with fresh values (health ok)",
                               labels=["device"])
        health = GaugeMetricFamily("cell_device_health", "The device's health (1 for the current one)",
                                   labels=["device", "health"])
        for name, dev in s.devices.items():
            up.add_metric([name], float(dev.health is Health.OK))
            for h in Health:
                health.add_metric([name, h.name.lower()], float(dev.health is h))
        yield up
        yield health

        d = s.devices
        r = d.robot
        pos = GaugeMetricFamily("cell_robot_position_meters", "Robot tool position in the robot frame",
                                labels=["axis"], unit="meters")
        for axis in _AXES:
            pos.add_metric([axis], getattr(r, axis) * 1e-3)
        yield pos
        yield _gauge("cell_robot_rotation_radians", "Tool flange rotation about z", math.radians(r.r))
        yield _gauge("cell_robot_moving", "1 while the robot reports motion", float(r.moving))
        yield _gauge("cell_robot_powered", "1 while the robot's drives are powered", float(r.powered))
        yield _counter("cell_robot_moves_refused", "Moves the robot driver did not send (workspace, queue)",
                       r.refused)
        yield _counter("cell_robot_errors", "Error replies from the robot", r.errors)

        cv = d.conveyor
        yield _gauge("cell_conveyor_running", "1 while the belt drive runs", float(cv.running))
        yield _gauge("cell_conveyor_frequency_ratio", "Belt drive output frequency, fraction of its maximum",
                     cv.freq_pct / 100.0)
        yield _gauge("cell_conveyor_fault_code", "Belt drive error code (0: none)", cv.fault_code)
        if self._belt_speed is not None:
            mm_s = self._belt_speed()
            if mm_s is not None:
                yield _gauge("cell_belt_speed_meters_per_second", "Belt speed, as the belt tracker measures it",
                             mm_s * 1e-3)
        elif self._belt is not None:
            with self._belt_lock:  # two scrapes at once must not interleave the reference sample
                v = self._belt.update(d.encoder.t_ns, d.encoder.count, d.encoder.health is Health.OK)
            if v is not None:
                yield _gauge("cell_belt_speed_meters_per_second", "Belt speed from the encoder between scrapes", v)
        yield _counter("cell_encoder_rejected_jumps", "Implausible encoder jumps refused by the driver",
                       d.encoder.rejected_jumps)

        yield _gauge("cell_gripper_opening_meters", "Finger opening", d.gripper.position_mm * 1e-3)
        yield _gauge("cell_gripper_holding", "1 while the gripper reports an object", float(d.gripper.holding))
        yield _gauge("cell_vacuum_valve_open", "1 while the suction valve is open", float(d.vacuum.valve_on))
        yield _gauge("cell_vacuum_pressure_pascals", "Suction gauge pressure (negative: vacuum)",
                     d.vacuum.pressure_kpa * 1e3)
        sf = d.safety
        yield _gauge("cell_safety_estop_pressed", "1 while the emergency stop is pressed", float(sf.estop))
        yield _gauge("cell_safety_guard_closed", "1 while the guard is closed", float(sf.guard_closed))
        yield _gauge("cell_safety_monitored", "0 when no safety device is configured (values assumed)",
                     float(sf.monitored))

        vi = d.vision
        yield _gauge("cell_vision_frames_per_second", "Camera frames per second over the last second", vi.fps)
        yield _counter("cell_vision_frames", "Frames the vision worker processed", vi.frames)
        yield _counter("cell_vision_frames_dropped", "Frames the vision worker dropped", vi.drops)
        yield _counter("cell_vision_restarts", "Restarts of the vision worker", vi.restarts)
        if vi.frame_age_ns >= 0:
            yield _gauge("cell_vision_frame_age_seconds", "Age of the newest frame at the latest scan",
                         vi.frame_age_ns * 1e-9)


def _fields(ev: Any) -> tuple[str, Mapping[str, Any]]:
    # an Event (name, as_dict()) or a plain mapping with a "name", as the statistics accept
    if isinstance(ev, Mapping):
        return str(ev.get("name", ev.get("event", ""))), ev
    return str(getattr(ev, "name", "")), ev.as_dict() if hasattr(ev, "as_dict") else {}


def _value(v: Any) -> str:
    """An enum's value, else the string itself (str(StrEnum member) differs by Python version)."""
    return str(getattr(v, "value", v))


def _label(v: Any) -> str:
    return "unknown" if v is None or v == "" else _value(v)


def _counter(name: str, doc: str, value: float) -> CounterMetricFamily:
    return CounterMetricFamily(name, doc, value=value)


def _gauge(name: str, doc: str, value: float) -> GaugeMetricFamily:
    return GaugeMetricFamily(name, doc, value=value)


def _state_set(name: str, doc: str, label: str, states: Sequence[str], current: str | None) -> GaugeMetricFamily:
    """One series per state, 1 for ``current`` (a state not in ``states`` gets its own series)."""
    g = GaugeMetricFamily(name, doc, labels=[label])
    for st in states:
        g.add_metric([st], float(st == current))
    if current is not None and current not in states:
        g.add_metric([current], 1.0)
    return g
