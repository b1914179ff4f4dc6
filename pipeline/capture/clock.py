"""The controller->host clock map of a capture, and the segments it is estimated per.

Units: seconds. `timestamp` is the controller clock (seconds since the controller started, read
from RTDE, never the host's); `recv` is the host UNIX time (`time.time()`) at which a sample was
first seen; `host_time` is the timestamp mapped onto the host clock. A segment is one stretch of a
continuous controller clock: every (re)connection and every clock restart opens a new one, and each
segment gets its own map.

Pure core, no I/O: `SampleFilter` (new samples only; a clock going backwards opens a segment),
`ClockMapper` (online fit of the zero-latency envelope), `ClockFit` (one segment's map), and
`SystemClock`, the host clocks every capture module reads through an injected `clock` (tests drive
a virtual one in lock-step with the simulated controller, fixtures/rtde_sim.py).
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import numpy as np

CLOCK_MODEL = "host_time = timestamp + offset_s + drift * (timestamp - t_ref_s)"


class SystemClock:
    """The host's clocks: `time()` (UNIX seconds, what files record), `monotonic()` (seconds, for
    deadlines and intervals) and `sleep(s)`. The capture modules take one as `clock`, so the same
    code runs against the real clock or a virtual one stepped by a test."""

    time = staticmethod(_time.time)
    monotonic = staticmethod(_time.monotonic)
    sleep = staticmethod(_time.sleep)


SYSTEM_CLOCK = SystemClock()


class SampleFilter:
    """Keeps a sample only when its timestamp is new and later than the last kept one of its
    segment. A timestamp that goes backwards means the controller restarted its clock: the sample
    opens a new segment instead of being dropped."""

    def __init__(self, segment: int = 0):
        self.segment = segment
        self.last_ts: float | None = None

    def new_segment(self):
        self.segment += 1
        self.last_ts = None

    def accept(self, ts: float) -> tuple[bool, str | None]:
        if self.last_ts is not None:
            if ts == self.last_ts:
                return False, "duplicate"
            if ts < self.last_ts:
                self.new_segment()
                self.last_ts = ts
                return True, "clock_restart"
        self.last_ts = ts
        return True, None


@dataclass(frozen=True)
class ClockFit:
    """`host_time = timestamp + offset_s + drift * (timestamp - t_ref_s)` for one segment."""

    segment: int
    offset_s: float
    drift: float
    t_ref_s: float
    n_samples: int
    n_windows: int
    envelope_spread_ms: float     # scatter of the window minima about the line
    latency_median_ms: float      # receive time minus the mapped time

    def host_from_controller(self, ts):
        return ts + self.offset_s + self.drift * (np.asarray(ts) - self.t_ref_s)

    def controller_from_host(self, host):
        return (np.asarray(host) - self.offset_s + self.drift * self.t_ref_s) / (1.0 + self.drift)

    def as_dict(self) -> dict:
        return {k: (float(v) if isinstance(v, (float, np.floating)) else v)
                for k, v in self.__dict__.items()}


class _SegmentClock:
    def __init__(self, t_first: float):
        self.t_first = t_first
        self.minima: dict[int, tuple[float, float]] = {}   # window -> (recv - ts, ts)
        self.n = 0
        self.lat: list[float] = []
        self.lat_t: list[float] = []
        self.line: tuple | None = None                      # (offset, drift, t_ref, spread_ms, n_win)


class ClockMapper:
    """Online controller->host clock map, per segment.

    The receive time is the controller time plus an unknown offset, a small drift and a latency
    that is never negative; the minimum of `recv - ts` over short windows follows the zero-latency
    envelope. A line through the window minima (least squares, refit without minima far above it:
    windows where every sample was delayed), lowered onto the lowest kept minimum, is the map.
    Refits happen only when a window minimum changes, so adding a sample is cheap."""

    def __init__(self, window_s: float = 1.0, max_drift: float = 1e-3):
        self.window_s, self.max_drift = window_s, max_drift
        self.segments: dict[int, _SegmentClock] = {}

    def add(self, segment: int, ts: float, recv: float):
        sc = self.segments.get(segment)
        if sc is None:
            sc = self.segments[segment] = _SegmentClock(ts)
        d = recv - ts
        w = int(math.floor((ts - sc.t_first) / self.window_s))
        cur = sc.minima.get(w)
        if cur is None or d < cur[0]:
            sc.minima[w] = (d, ts)
            sc.line = None
        sc.n += 1
        if len(sc.lat) < 100000:       # enough for a latency median; bounded memory
            sc.lat.append(d)
            sc.lat_t.append(ts)

    def _line(self, sc: _SegmentClock) -> tuple:
        if sc.line is not None:
            return sc.line
        pts = np.array(sorted((ts, d) for d, ts in sc.minima.values()))
        t, d = pts[:, 0], pts[:, 1]
        t_ref = float(t[0])
        offset, drift, spread = float(d.min()), 0.0, 0.0
        if len(t) >= 5 and t[-1] - t[0] >= 10.0 * self.window_s:   # drift needs a long baseline
            keep = np.ones(len(t), bool)
            for _ in range(4):
                A = np.stack([np.ones(keep.sum()), t[keep] - t_ref], axis=1)
                (c0, c1), *_ = np.linalg.lstsq(A, d[keep], rcond=None)
                r = d - (c0 + c1 * (t - t_ref))
                med = np.median(r[keep])
                mad = 1.4826 * np.median(np.abs(r[keep] - med)) + 1e-6
                new = r - med <= 3.0 * mad
                if new.sum() < 3 or (new == keep).all():
                    break
                keep = new
            if abs(c1) <= self.max_drift:
                r = d - (c0 + c1 * (t - t_ref))
                drift, offset = float(c1), float(c0 + r[keep].min())
                spread = float(np.std(r[keep]) * 1e3)
        sc.line = (offset, drift, t_ref, spread, len(t))
        return sc.line

    def host_from_controller(self, segment: int, ts: float) -> float:
        sc = self.segments.get(segment)
        if sc is None:
            raise KeyError(f"no clock samples for segment {segment}")
        offset, drift, t_ref, *_ = self._line(sc)
        return ts + offset + drift * (ts - t_ref)

    def fit(self, segment: int) -> ClockFit | None:
        sc = self.segments.get(segment)
        if sc is None:
            return None
        offset, drift, t_ref, spread, n_win = self._line(sc)
        lt, ld = np.asarray(sc.lat_t), np.asarray(sc.lat)
        lat_ms = float(np.median(ld - (offset + drift * (lt - t_ref))) * 1e3)
        return ClockFit(segment, offset, drift, t_ref, sc.n, n_win, spread, lat_ms)

    def as_dict(self) -> dict:
        return {"model": CLOCK_MODEL,
                "segments": [self.fit(s).as_dict() for s in sorted(self.segments)]}
