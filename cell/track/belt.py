"""Belt position at any time from the timestamped encoder history.

The encoder driver delivers unwrapped counts with the monotonic time they were sampled.  The
tracker keeps a fixed ring of samples; inside the history it interpolates linearly, outside it
extrapolates with a velocity estimated by least squares over the last ``velocity_window_ns``.
Pure: no clock, no I/O; the scan feeds it samples and asks with its own measured ``now``.
"""
from __future__ import annotations


class BeltTracker:
    """Ring of (t_ns, count) samples → position (mm) and velocity (mm/s)."""

    __slots__ = (
        "ke", "_cap", "_t", "_c", "_n", "_head", "_v_cps", "_window_ns", "_stale_ns",
        "duplicates", "late", "samples", "refit_ns", "_fit_t",
    )

    def __init__(
        self,
        ke: float,
        capacity: int = 2048,
        velocity_window_ns: int = 100_000_000,
        stale_ns: int = 500_000_000,
    ) -> None:
        if capacity < 4:
            raise ValueError("capacity must be >= 4")
        self.ke = float(ke)  # mm per count
        self._cap = capacity
        self._t = [0] * capacity
        self._c = [0.0] * capacity
        self._n = 0
        self._head = 0  # physical index of the next write
        self._v_cps = 0.0  # counts per second
        self._window_ns = int(velocity_window_ns)
        self._stale_ns = int(stale_ns)
        self.duplicates = 0  # same timestamp again (the driver had no new sample)
        self.late = 0  # older than the newest sample: refused
        self.samples = 0
        self.refit_ns = 8_000_000
        self._fit_t = 0

    # ---------------------------------------------------------------- input
    def update(self, t_ns: int, count: float) -> bool:
        """Add one sample; returns False for duplicate or late samples (ignored, counted)."""
        if self._n:
            last_t = self._t[(self._head - 1) % self._cap]
            if t_ns == last_t:
                self.duplicates += 1
                return False
            if t_ns < last_t:
                self.late += 1
                return False
        h = self._head
        self._t[h] = int(t_ns)
        self._c[h] = float(count)
        self._head = (h + 1) % self._cap
        if self._n < self._cap:
            self._n += 1
        self.samples += 1
        # the slope changes slowly (a belt's inertia): refit every few ms of samples, not at
        # every one (an encoder read each 2 ms scan made the fit a tenth of the scan)
        if t_ns - self._fit_t >= self.refit_ns or self._n <= 2:
            self._fit_t = t_ns
            self._fit_velocity()
        return True

    def reset(self) -> None:
        self._n = 0
        self._head = 0
        self._v_cps = 0.0
        self._fit_t = 0

    def _fit_velocity(self) -> None:
        # Least squares slope over the samples within the window of the newest one; at least
        # the two newest samples are used so a slow poll rate (33 Hz) still gives a slope.
        n = self._n
        if n < 2:
            self._v_cps = 0.0
            return
        cap, ts, cs = self._cap, self._t, self._c
        i_last = (self._head - 1) % cap
        t_last = ts[i_last]
        c_last = cs[i_last]
        t_min = t_last - self._window_ns
        # a fast encoder (2 ms) puts ~50 samples in the window: use every stride-th so the
        # fit costs ~16 points whatever the sample rate
        dt_last = t_last - ts[(i_last - 1) % cap]
        stride = int(self._window_ns / dt_last) // 16 if dt_last > 0 else 1
        if stride < 1:
            stride = 1
        sx = sy = sxx = sxy = 0.0
        k = 0
        j = 0  # samples walked back
        i = i_last
        while j < n:
            t = ts[i]
            if k >= 2 and t < t_min:
                break
            x = (t - t_last) * 1e-9
            y = cs[i] - c_last
            sx += x
            sy += y
            sxx += x * x
            sxy += x * y
            k += 1
            j += stride
            i = (i - stride) % cap
        den = k * sxx - sx * sx
        if den <= 0.0:
            return
        self._v_cps = (k * sxy - sx * sy) / den

    # ---------------------------------------------------------------- queries
    @property
    def ready(self) -> bool:
        return self._n >= 2

    @property
    def velocity(self) -> float:
        """Belt speed along its x axis, mm/s (signed)."""
        return self._v_cps * self.ke

    @property
    def last_t_ns(self) -> int:
        return self._t[(self._head - 1) % self._cap] if self._n else 0

    def age_ns(self, now_ns: int) -> int:
        return now_ns - self.last_t_ns if self._n else 1 << 62

    def stale(self, now_ns: int) -> bool:
        return self.age_ns(now_ns) > self._stale_ns

    def count_at(self, t_ns: int) -> float:
        """Encoder count at ``t_ns`` (interpolated or extrapolated)."""
        n = self._n
        if n == 0:
            return 0.0
        cap, ts, cs = self._cap, self._t, self._c
        first = (self._head - n) % cap
        last = (self._head - 1) % cap
        t_last = ts[last]
        if t_ns >= t_last:
            return cs[last] + self._v_cps * (t_ns - t_last) * 1e-9
        t_first = ts[first]
        if t_ns <= t_first:
            return cs[first] + self._v_cps * (t_ns - t_first) * 1e-9
        # binary search on logical indices: ts[lo] <= t_ns < ts[hi]
        lo, hi = 0, n - 1
        while hi - lo > 1:
            mid = (lo + hi) >> 1
            if ts[(first + mid) % cap] <= t_ns:
                lo = mid
            else:
                hi = mid
        i0 = (first + lo) % cap
        i1 = (first + hi) % cap
        t0 = ts[i0]
        c0 = cs[i0]
        return c0 + (cs[i1] - c0) * (t_ns - t0) / (ts[i1] - t0)

    def position_at(self, t_ns: int) -> float:
        """Belt position (mm along its x axis) at ``t_ns``."""
        return self.count_at(t_ns) * self.ke
