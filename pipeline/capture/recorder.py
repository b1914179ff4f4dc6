"""Live capture from a Universal Robots arm over RTDE: robot stream + camera frames -> session folder.

Frames and units: `actual_TCP_pose` is T_base_tcp as a UR pose (metres, rotation vector in radians),
`actual_TCP_speed` the base-frame twist `[v; w]` (m/s, rad/s). `timestamp` is the controller clock
(s since controller start); `host_time` is host UNIX time (s) from the online controller->host clock
map; `recv_time` the raw host time the sample was first seen. Images carry `host_time` too.
A row's host_time uses the map as estimated when the row was written (it settles within the first
second: the minimum-latency envelope); clock.yaml holds the final fit, and recv_time allows a re-map.

Session folder (see the brief): `robot.csv` (`timestamp,host_time,actual_TCP_pose_0..5,
actual_TCP_speed_0..5,safety_status_bits,stopped,recv_time,segment`), one line per controller sample,
written and flushed as it arrives; `images/` + `images.csv` (`image,host_time`); `events.csv` (link
and safety events: gaps are marked here, and `segment` in robot.csv counts connections);
`clock.yaml` (the controller->host map per segment); `config.yaml` (calibration config,
`pair_by: time`); `link.log` (what the RTDE client printed).

Pure core: `safety_state`, `SampleFilter`, `ClockMapper`, `StillDetector`, `Trigger`,
`pose_diversity`, `format_status`. Shell: `RobotLink` (the ur_rtde client lives in a child process
`python -m pipeline.capture --link-worker HOST`, because a controller that accepts but never answers
blocks the client's constructor forever while holding the GIL; the parent is the watchdog),
frame sources, `SessionWriter`, and `run_capture`. The worker asks for SCHED_FIFO (else nice -10)
where permitted: it sleeps between packages, but must read each within ~2 ms at 500 Hz.
"""

from __future__ import annotations

import errno
import math
import os
import pickle
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.errors import InputError, RobotLinkError
from pipeline.core.fileio import write_text_atomic

PORT = 30004
ROBOT_VARIABLES = ("timestamp", "actual_TCP_pose", "actual_TCP_speed", "safety_status_bits")
POSE_COLUMNS = [f"actual_TCP_pose_{i}" for i in range(6)]
SPEED_COLUMNS = [f"actual_TCP_speed_{i}" for i in range(6)]
ROBOT_HEADER = (["timestamp", "host_time"] + POSE_COLUMNS + SPEED_COLUMNS
                + ["safety_status_bits", "stopped", "recv_time", "segment"])
IMAGES_HEADER = ["image", "host_time"]
EVENTS_HEADER = ["host_time", "event", "segment", "detail"]
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

# safety_status_bits (UR RTDE guide): which bits pause the capture.
_SAFETY_BITS = [(5, "emergency_stop"), (6, "emergency_stop"), (7, "emergency_stop"),
                (2, "protective_stop"), (4, "safeguard_stop"), (8, "violation"), (9, "fault")]


# =========================================================================== pure core

def safety_state(bits: int) -> str:
    """safety_status_bits -> 'normal' or the reason the arm is stopped."""
    bits = int(bits)
    for bit, name in _SAFETY_BITS:
        if bits & (1 << bit):
            return name
    return "normal"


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
        return {"model": "host_time = timestamp + offset_s + drift * (timestamp - t_ref_s)",
                "segments": [self.fit(s).as_dict() for s in sorted(self.segments)]}


class StillDetector:
    """How long the TCP has stayed within `tol_m` / `tol_deg` of where it came to rest and, where the
    controller reports its speed, below `max_speed_m_s` / `max_speed_deg_s`: an arm that has just
    begun to accelerate has not yet left the position tolerance, but its speed already shows it."""

    def __init__(self, tol_m: float = 0.5e-3, tol_deg: float = 0.1, max_speed_m_s: float = 1e-3,
                 max_speed_deg_s: float = 0.5):
        self.tol_m, self.tol_rad = tol_m, math.radians(tol_deg)
        self.max_v, self.max_w = max_speed_m_s, math.radians(max_speed_deg_s)
        self.anchor = None
        self.t_anchor = None

    def reset(self):
        self.anchor = None

    def update(self, t: float, pose, speed=None) -> float:
        p = np.asarray(pose, dtype=float)
        if self.anchor is None or self._moved(p) or self._moving(speed):
            self.anchor, self.t_anchor = p, t
        return t - self.t_anchor

    def _moving(self, speed) -> bool:
        if speed is None:
            return False
        v = np.asarray(speed, dtype=float)
        return bool(np.linalg.norm(v[:3]) > self.max_v or np.linalg.norm(v[3:6]) > self.max_w)

    def _moved(self, p: np.ndarray) -> bool:
        if np.linalg.norm(p[:3] - self.anchor[:3]) > self.tol_m:
            return True
        from pipeline.core.se3 import so3_exp, so3_log
        R = so3_exp(self.anchor[3:]).T @ so3_exp(p[3:])
        return float(np.linalg.norm(so3_log(R))) > self.tol_rad


class Trigger:
    """When to take a frame. `still`: once per rest of at least `still_s` (re-armed when the arm
    moves); `interval`: every `interval_s`; `key`: on each key press. Never while the arm is
    safety-stopped or the robot stream is stale (captures are paused then)."""

    MODES = ("still", "interval", "key")

    def __init__(self, mode: str = "still", interval_s: float = 1.0, still_s: float = 1.0):
        if mode not in self.MODES:
            raise InputError(f"trigger must be one of {', '.join(self.MODES)}, got {mode!r}",
                             field="--trigger")
        if interval_s < 0 or still_s <= 0:
            raise InputError("interval_s must be >= 0 and still_s > 0", field="--interval-s/--still-s")
        self.mode, self.interval_s, self.still_s = mode, interval_s, still_s
        self.armed = True
        self.last_take: float | None = None
        self.pending_keys = 0

    def key(self):
        self.pending_keys += 1

    def decide(self, now: float, still_for_s: float, paused: bool) -> bool:
        if self.mode == "still" and still_for_s < self.still_s:
            self.armed = True      # moving again (or not yet rested long enough): re-arm
        if paused:
            return False
        if self.mode == "still":
            take = self.armed and still_for_s >= self.still_s
            if take:
                self.armed = False
        elif self.mode == "interval":
            take = self.last_take is None or now - self.last_take >= self.interval_s
        else:
            take = self.pending_keys > 0
            if take:
                self.pending_keys -= 1
        if take:
            self.last_take = now
        return take


_TOOL_AXES = {"x": np.array([1.0, 0, 0]), "y": np.array([0, 1.0, 0]), "z": np.array([0, 0, 1.0])}


def pose_diversity(T_base_tcp: np.ndarray) -> dict:
    """Spread of the captured poses and what to add next so AX=XB becomes well determined.

    Rotation axes of all relative motions (tcp frame) build `M = sum angle^2 axis axis^T`; its
    eigenvalues say how well each rotation direction is excited. Two independent axes determine X;
    the weakest direction is what to rotate about next."""
    from pipeline.core.se3 import inv, so3_log
    T = np.asarray(T_base_tcp, dtype=float).reshape(-1, 4, 4)
    n = len(T)
    out = {"n": n, "rot_span_deg": 0.0, "trans_span_mm": 0.0, "axis_strength_deg": [0.0, 0.0, 0.0],
           "suggestion": "take a first frame" if n == 0 else "move to a new pose, rotated >= 20 deg"}
    if n < 2:
        return out
    i, j = np.triu_indices(n, 1)
    A = inv(T[j]) @ T[i]
    r = so3_log(A[:, :3, :3])
    ang = np.linalg.norm(r, axis=1)
    M = np.einsum("ki,kj->ij", r, r) / len(r)
    w, V = np.linalg.eigh(M)
    pos = T[:, :3, 3]
    out["rot_span_deg"] = float(np.degrees(ang.max()))
    out["trans_span_mm"] = float(np.ptp(pos, axis=0).max() * 1e3)
    out["axis_strength_deg"] = [float(np.degrees(np.sqrt(max(x, 0.0)))) for x in w[::-1]]
    strong = np.degrees(np.sqrt(np.maximum(w, 0.0)))
    if out["rot_span_deg"] < 10.0:
        out["suggestion"] = "rotate the tool more: all poses within 10 deg of each other"
    elif strong[1] < 0.2 * strong[2]:
        # Rotations so far share one axis: turn about the tool axis most perpendicular to it.
        name = min(_TOOL_AXES, key=lambda k: abs(float(V[:, 2] @ _TOOL_AXES[k])))
        out["suggestion"] = f"tilt about the tool {name} axis (rotations so far share one axis)"
    elif strong[0] < 0.2 * strong[2]:
        name = max(_TOOL_AXES, key=lambda k: abs(float(V[:, 0] @ _TOOL_AXES[k])))
        out["suggestion"] = f"add a rotation about the tool {name} axis"
    elif n < 10:
        out["suggestion"] = f"good spread; {10 - n} more poses recommended"
    else:
        out["suggestion"] = "enough poses for a calibration"
    return out


@dataclass(frozen=True)
class CaptureStatus:
    """One status line's content."""

    elapsed_s: float
    samples: int
    frames: int
    link: str           # connecting | ok | stalled | lost
    safety: str
    rate_hz: float
    still_for_s: float
    diversity: dict
    segment: int


def format_status(s: CaptureStatus) -> str:
    d = s.diversity
    return (f"[{s.elapsed_s:6.1f}s] link {s.link:<7} {s.rate_hz:5.0f} Hz  samples {s.samples:>7}  "
            f"frames {s.frames:>3}  safety {s.safety}  still {s.still_for_s:4.1f}s  "
            f"rot span {d.get('rot_span_deg', 0):5.1f} deg  trans span {d.get('trans_span_mm', 0):5.0f} mm"
            f"  next: {d.get('suggestion', '')}")


def fraction_present(timestamps, rate_hz: float) -> float:
    """Share of the controller ticks between the first and the last timestamp that are present."""
    ts = np.asarray(timestamps, dtype=float)
    if len(ts) < 2:
        return float(len(ts))
    k = np.unique(np.round(ts * rate_hz).astype(np.int64))
    return float(len(k) / (k[-1] - k[0] + 1))


# =========================================================================== link worker (child)

def _send(out, msg):
    data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
    out.write(struct.pack(">I", len(data)) + data)
    out.flush()


def _raise_priority(rt_priority: int) -> bool:
    """The worker is light (a few % CPU, it sleeps between packages) but must read each package
    within ~2 ms. Where permitted it runs SCHED_FIFO just below the client's receive thread
    (ur_rtde's `rt_priority`), else at nice -10; returns whether real-time scheduling was granted."""
    if rt_priority > 1:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority - 1))
            return True
        except (OSError, AttributeError):
            pass
    try:
        os.nice(-10)
    except OSError:
        pass
    return False


def _worker_main(host: str, frequency: float, poll_s: float, retry: bool, rt_priority: int = 0) -> int:
    """Runs in the child: connect, poll the getters, send batches of samples to the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)       # the parent ends the capture, not Ctrl-C
    try:
        # Die with the parent even while the client's constructor blocks holding the GIL.
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    out = sys.stdout.buffer
    sys.stdout = sys.stderr                             # nothing else may write to the pipe
    ppid = os.getppid()
    rt = _raise_priority(rt_priority)
    import rtde_receive

    backoff = 0.1
    rtde = None
    while rtde is None:
        try:
            rtde = rtde_receive.RTDEReceiveInterface(host, frequency, list(ROBOT_VARIABLES), False,
                                                      False, rt_priority if rt else 0)
        except Exception as exc:  # noqa: BLE001 - the client raises RuntimeError, boost errors vary
            if not retry:
                _send(out, ("error", str(exc)))
                return 3
            _send(out, ("retry", str(exc)))
            time.sleep(backoff)
            backoff = min(backoff * 1.5, 0.5)
            if os.getppid() != ppid:
                return 0
    _send(out, ("connected", {"host": host}))
    last_ts = None
    torn = 0
    batch: list = []
    t_sent = time.monotonic()
    get_ts, get_pose = rtde.getTimestamp, rtde.getActualTCPPose
    get_speed, get_bits, connected = rtde.getActualTCPSpeed, rtde.getSafetyStatusBits, rtde.isConnected
    while True:
        now_m = time.monotonic()
        if batch and now_m - t_sent >= 0.01 or now_m - t_sent >= 0.2:
            _send(out, ("samples", batch))
            batch, t_sent = [], now_m
            if os.getppid() != ppid:
                return 0
        if not connected():
            if batch:
                _send(out, ("samples", batch))
                batch = []
            _send(out, ("lost", "isConnected() is False"))
            backoff = 0.1
            attempts = 0
            while True:
                attempts += 1
                try:
                    if rtde.reconnect():
                        break
                except Exception as exc:  # noqa: BLE001
                    _send(out, ("retry", str(exc)))
                if os.getppid() != ppid:
                    return 0
                time.sleep(backoff)
                backoff = min(backoff * 1.5, 0.5)
            _send(out, ("reconnected", {"attempts": attempts}))
            t_sent = time.monotonic()
            continue
        ts = get_ts()
        if ts == last_ts or ts != ts:          # no new package (or not a number yet)
            time.sleep(poll_s)
            continue
        recv = time.time()
        pose = get_pose()
        speed = get_speed()
        bits = get_bits()
        # Only the newest buffered package is applied: a second read shows whether the values
        # above all belong to the same package.
        if get_ts() != ts:
            torn += 1
            if torn > 100:                      # never spin at real-time priority
                time.sleep(poll_s)
            continue
        torn = 0
        last_ts = ts
        batch.append((ts, recv, tuple(pose), tuple(speed), int(bits)))


# =========================================================================== link (parent side)

class RobotLink:
    """The parent's handle on the link worker: spawns it, watches it, replaces it when it hangs
    or dies. `poll()` returns the worker's messages (plus the link's own 'hung' / 'died')."""

    def __init__(self, host: str, frequency: float = -1.0, poll_s: float = 0.0002,
                 log_path: str | os.PathLike | None = None, hang_s: float = 3.0, rt_priority: int = 20):
        self.host, self.frequency, self.poll_s, self.hang_s = host, frequency, poll_s, hang_s
        self.rt_priority = rt_priority
        self.log_path = log_path
        self.proc = None
        self.q: queue.Queue = queue.Queue()
        self.last_msg = time.monotonic()

    def _spawn(self, retry: bool):
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        log = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL
        cmd = [sys.executable, "-m", "pipeline.capture.record", "--link-worker", self.host,
               "--frequency", repr(float(self.frequency)), "--poll-s", repr(self.poll_s),
               "--rt-priority", str(int(self.rt_priority))]
        if retry:
            cmd.append("--retry")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=log, env=env, start_new_session=True)
        if log is not subprocess.DEVNULL:
            log.close()
        self.last_msg = time.monotonic()
        threading.Thread(target=self._reader, args=(self.proc,), daemon=True).start()

    def _reader(self, proc):
        src = proc.stdout
        try:
            while True:
                head = src.read(4)
                if len(head) < 4:
                    break
                (n,) = struct.unpack(">I", head)
                data = src.read(n)
                if len(data) < n:
                    break
                self.q.put((proc, pickle.loads(data)))
        except (OSError, ValueError):
            pass
        self.q.put((proc, ("eof", None)))

    def connect(self, timeout_s: float = 5.0) -> None:
        """First connection: RobotLinkError within `timeout_s` when the host cannot be reached,
        refuses, or accepts without answering the RTDE handshake."""
        import socket
        try:
            with socket.create_connection((self.host, PORT), timeout=min(2.0, timeout_s)):
                pass
        except OSError as exc:
            reason = exc.strerror or str(exc) if not isinstance(exc, socket.timeout) else "timed out"
            raise RobotLinkError(f"cannot reach the robot at {self.host}:{PORT} ({reason}); "
                                 "check the address and that the controller is on") from None
        self._spawn(retry=False)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                proc, msg = self.q.get(timeout=0.05)
            except queue.Empty:
                continue
            if proc is not self.proc:
                continue
            if msg[0] == "connected":
                self.last_msg = time.monotonic()
                return
            if msg[0] == "error":
                self.close()
                raise RobotLinkError(f"RTDE connection to {self.host}:{PORT} failed: {msg[1]}")
            if msg[0] == "eof":
                self.close()
                raise RobotLinkError(f"RTDE link worker for {self.host} ended during the handshake "
                                     "(see link.log)")
        self.close()
        raise RobotLinkError(f"no RTDE answer from {self.host}:{PORT} within {timeout_s:g} s: the port "
                             "accepts connections but the controller does not reply")

    def poll(self, timeout_s: float = 0.0) -> list:
        """Messages since the last call. A worker silent for `hang_s` (a reconnect stuck on a
        server that never answers) or one that died is replaced by a fresh one that retries."""
        msgs = []
        try:
            proc, msg = self.q.get(timeout=timeout_s) if timeout_s > 0 else self.q.get_nowait()
            while True:
                if proc is self.proc:
                    self.last_msg = time.monotonic()
                    if msg[0] == "eof":
                        msgs.append(("died", self.proc.poll()))
                        self._replace()
                    else:
                        msgs.append(msg)
                proc, msg = self.q.get_nowait()
        except queue.Empty:
            pass
        if self.proc is not None and time.monotonic() - self.last_msg > self.hang_s:
            msgs.append(("hung", self.hang_s))
            self._replace()
        return msgs

    def _replace(self):
        self._kill(self.proc)
        self._spawn(retry=True)

    @staticmethod
    def _kill(proc):
        if proc is None:
            return
        if proc.poll() is None:
            proc.kill()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:  # pragma: no cover
            pass
        try:
            proc.stdout.close()
        except Exception:
            pass

    def close(self):
        # Killing is safe: the worker holds nothing of the session, and disconnect() would only
        # sleep 500 ms.
        self._kill(self.proc)
        self.proc = None


# =========================================================================== frame sources

@dataclass
class Frame:
    host_time: float
    image: np.ndarray | None = None      # pixels (VideoCapture sources)
    path: Path | None = None             # an image file (watched folder)


class VideoSource:
    """cv2.VideoCapture source. Live sources (device index, stream URL) are read continuously in a
    thread so a take returns the newest frame; files and image-sequence patterns are read one
    frame per take."""

    def __init__(self, spec: str):
        import cv2
        self.spec = spec
        self.live = spec.isdigit() or "://" in spec
        self.cap = cv2.VideoCapture(int(spec) if spec.isdigit() else spec)
        if not self.cap.isOpened():
            raise InputError("cannot open the camera source (device index, stream URL, video file, "
                             "image-sequence pattern like img_%03d.png, or a folder)", path=spec)
        self.ended = False
        self._latest: Frame | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        if self.live:
            threading.Thread(target=self._grab_loop, daemon=True).start()

    def _grab_loop(self):
        while not self._stop.is_set():
            ok, img = self.cap.read()
            t = time.time()
            if not ok:
                time.sleep(0.01)
                continue
            with self._lock:
                self._latest = Frame(t, img)

    def take(self) -> Frame | None:
        if self.live:
            with self._lock:
                f, self._latest = self._latest, None
            return f
        ok, img = self.cap.read()
        if not ok:
            self.ended = True
            return None
        return Frame(time.time(), img)

    def new_files(self) -> list[Frame]:
        return []

    def close(self):
        self._stop.set()
        self.cap.release()


class FolderSource:
    """A folder another program writes images into: every new, complete image file is a frame,
    timed by its modification time. Files present when the capture starts are not taken."""

    triggered_externally = True

    def __init__(self, folder: str | os.PathLike, settle_s: float = 0.2):
        self.folder = Path(folder)
        self.settle_s = settle_s
        self.seen = set(self._list())
        self.sizes: dict[str, int] = {}
        self.ended = False

    def _list(self):
        try:
            # Hidden files are another program's files in the making (write, then rename).
            return [p.name for p in self.folder.iterdir()
                    if p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")]
        except OSError:
            return []

    def new_files(self) -> list[Frame]:
        out = []
        now = time.time()
        for name in sorted(set(self._list()) - self.seen):
            p = self.folder / name
            try:
                st = p.stat()
            except OSError:
                continue
            # A file is complete when its size held still and it is older than settle_s.
            if self.sizes.get(name) == st.st_size and now - st.st_mtime >= self.settle_s:
                self.seen.add(name)
                self.sizes.pop(name, None)
                out.append(Frame(st.st_mtime, None, p))
            else:
                self.sizes[name] = st.st_size
        return out

    def take(self):
        return None

    def close(self):
        pass


def open_frame_source(spec: str | None):
    if spec is None or spec == "" or spec.lower() == "none":
        return None
    if Path(spec).is_dir():
        return FolderSource(spec)
    return VideoSource(spec)


# =========================================================================== session writer

class DiskFullError(OSError):
    pass




def _fmt(v: float) -> str:
    return repr(float(v))


def _truncate_partial_line(path: Path) -> int:
    """A line cut short (a crash or a full disk mid-write) is removed; returns bytes removed."""
    size = path.stat().st_size
    if size == 0:
        return 0
    with open(path, "rb+") as fh:
        fh.seek(max(0, size - 1))
        if fh.read(1) == b"\n":
            return 0
        pos = size
        chunk = 4096
        while pos > 0:
            start = max(0, pos - chunk)
            fh.seek(start)
            data = fh.read(pos - start)
            k = data.rfind(b"\n")
            if k >= 0:
                fh.truncate(start + k + 1)
                return size - (start + k + 1)
            pos = start
        fh.truncate(0)
        return size


class SessionWriter:
    """Owns the session folder: appends lines (flushed one by one) and writes the YAML files
    atomically. `opener` is injectable so tests can simulate a full disk."""

    def __init__(self, folder: str | os.PathLike, resume: bool = False, opener=open):
        self.dir = Path(folder)
        self.robot_path = self.dir / "robot.csv"
        self.images_path = self.dir / "images.csv"
        self.events_path = self.dir / "events.csv"
        self.images_dir = self.dir / "images"
        self.opener = opener
        self.resume_info: dict = {"resumed": False}
        if self.robot_path.exists() and not resume:
            raise InputError("a capture session is already here; pass --resume to append to it or "
                             "choose another -o folder", path=str(self.dir))
        self.dir.mkdir(parents=True, exist_ok=True)
        self.images_dir.mkdir(exist_ok=True)
        self.last_segment = -1
        self.last_ts = None
        self.robot_lines = 0
        if resume and self.robot_path.exists():
            self._check_resume()
        self.robot = self._open(self.robot_path, ROBOT_HEADER)
        self.images = self._open(self.images_path, IMAGES_HEADER)
        self.events = self._open(self.events_path, EVENTS_HEADER)
        self.next_image = 1 + max([int(p.stem.split("_")[-1]) for p in self.images_dir.glob("frame_*")
                                   if p.stem.split("_")[-1].isdigit()] or [0])
        self._last_sync = time.monotonic()

    def _check_resume(self):
        removed = {}
        for p in (self.robot_path, self.images_path, self.events_path):
            if p.exists():
                n = _truncate_partial_line(p)
                if n:
                    removed[p.name] = n
        with open(self.robot_path, encoding="utf-8") as fh:
            header = fh.readline().strip()
            if header and header.split(",") != ROBOT_HEADER:
                raise InputError(f"cannot resume: header is {header!r}, expected "
                                 f"{','.join(ROBOT_HEADER)!r}", path=str(self.robot_path), line=1)
            last = None
            for self.robot_lines, line in enumerate(fh, start=1):
                last = line
        if last:
            parts = last.strip().split(",")
            try:
                self.last_segment = int(parts[ROBOT_HEADER.index("segment")])
                self.last_ts = float(parts[0])
            except (ValueError, IndexError):
                raise InputError("cannot resume: last line is not a robot sample",
                                 path=str(self.robot_path), line=self.robot_lines + 1) from None
        self.resume_info = {"resumed": True, "lines_before": self.robot_lines,
                            "last_segment": self.last_segment, "partial_bytes_removed": removed}

    def _open(self, path: Path, header: list[str]):
        new = not path.exists() or path.stat().st_size == 0
        fh = self.opener(path, "a", encoding="utf-8", newline="")
        if new:
            self._write(fh, ",".join(header) + "\n", path)
        return fh

    def _write(self, fh, text: str, path: Path):
        try:
            fh.write(text)
            fh.flush()
        except OSError as exc:
            if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
                raise DiskFullError(exc.errno, f"disk full writing {path}") from exc
            raise

    def robot_row(self, ts, host_time, pose, speed, bits, stopped, recv, segment):
        line = ",".join([_fmt(ts), f"{host_time:.6f}", *map(_fmt, pose), *map(_fmt, speed),
                         str(int(bits)), "1" if stopped else "0", f"{recv:.6f}", str(segment)])
        self._write(self.robot, line + "\n", self.robot_path)
        self.robot_lines += 1
        now = time.monotonic()
        if now - self._last_sync > 1.0:
            self._last_sync = now
            try:
                os.fsync(self.robot.fileno())
            except (OSError, AttributeError, ValueError):
                pass

    def image_row(self, name: str, host_time: float):
        self._write(self.images, f"{name},{host_time:.6f}\n", self.images_path)

    def event(self, host_time: float, kind: str, segment: int, detail: str = ""):
        detail = detail.replace(",", ";").replace("\n", " ")
        self._write(self.events, f"{host_time:.6f},{kind},{segment},{detail}\n", self.events_path)

    def save_frame(self, frame: Frame) -> str:
        import shutil
        if frame.path is not None:
            name = frame.path.name
            if (self.images_dir / name).exists():
                name = f"frame_{self.next_image:06d}_{name}"
            tmp = self.images_dir / f".{name}.tmp"
            shutil.copyfile(frame.path, tmp)
        else:
            import cv2
            name = f"frame_{self.next_image:06d}.png"
            tmp = self.images_dir / f".{name}.tmp.png"
            if not cv2.imwrite(str(tmp), frame.image):
                raise DiskFullError(errno.ENOSPC, f"could not write {tmp}")
        os.replace(tmp, self.images_dir / name)
        self.next_image += 1
        return name

    def write_yaml(self, name: str, data: dict):
        import yaml
        write_text_atomic(self.dir / name, yaml.safe_dump(data, sort_keys=False))

    def write_config(self, board, setup: str, camera=None, method: str = "new-mean"):
        import yaml
        cfg = {"setup": setup, "images": "images/", "board": board}
        if camera is not None:
            cfg["camera"] = camera
        cfg.update({
               "robot_poses": {"path": "robot.csv", "time_column": "host_time"},
               "image_times": "images.csv", "pair_by": "time", "method": method})
        text = ("# Written by `handeye capture`; run `handeye calibrate " + str(self.dir) + "`.\n"
                "# robot.csv host_time is the controller timestamp mapped to host time (clock.yaml).\n"
                + yaml.safe_dump(cfg, sort_keys=False))
        write_text_atomic(self.dir / "config.yaml", text)

    def close(self):
        for fh in (self.robot, self.images, self.events):
            try:
                fh.flush()
                os.fsync(fh.fileno())
            except (OSError, AttributeError, ValueError):
                pass
            try:
                fh.close()
            except OSError:
                pass


# =========================================================================== the capture loop

@dataclass(frozen=True)
class CaptureSummary:
    session: str
    samples: int
    frames: int
    segments: int
    gaps: list            # [{start_host_time, end_host_time, gap_s, kind}]
    stalls: int
    safety_stops: int
    duration_s: float
    rate_hz: float
    fraction_present: float
    clock: dict
    diversity: dict
    ended_by: str         # duration | stop | ctrl-c | camera-ended


class _StdinKeys:
    def __init__(self, trigger: Trigger):
        self.trigger = trigger
        threading.Thread(target=self._loop, daemon=True).start()

    def _loop(self):
        for _ in sys.stdin:
            self.trigger.key()


class _Recorder:
    """The capture loop's state: what each link message, camera frame and tick does to the session."""

    def __init__(self, writer: SessionWriter, trig: Trigger, source, stall_s: float, frequency: float):
        self.w, self.trig, self.source = writer, trig, source
        self.stall_s, self.frequency = stall_s, frequency
        self.filt = SampleFilter(segment=writer.last_segment + 1)
        self.first_segment = self.filt.segment
        self.clock = ClockMapper()
        self.still = StillDetector()
        self.frames_T: list[np.ndarray] = []
        self.samples = self.frames = self.stalls = self.safety_stops = 0
        self.gaps: list[dict] = []
        self.seg_stats: dict[int, list] = {}    # segment -> [first ts, last ts, count]
        self.dt_min = math.inf
        self.link_state, self.safety = "connecting", "normal"
        self.last_sample_mono: float | None = None
        self.gap_start: float | None = None
        self.gap_kind: str | None = None
        self.still_for = 0.0
        self.last_pose = None
        self.last_host = -math.inf
        self.max_lag_s = 0.1

    # --- robot
    def on_message(self, msg):
        kind = msg[0]
        if kind == "samples":
            for sample in msg[1]:
                self._sample(*sample)
            if msg[1]:
                self.last_sample_mono = time.monotonic()
                self.link_state = "ok"
        elif kind in ("lost", "hung", "died"):
            if self.gap_start is None:
                self.gap_start, self.gap_kind = time.time(), "link"
            elif self.gap_kind == "stall":
                self.gap_kind = "stall+link"
            self.link_state = "lost"
            self.w.event(time.time(), f"link_{kind}", self.filt.segment, str(msg[1]))
        elif kind in ("reconnected", "connected"):
            # Every connection is a segment: its clock map is estimated afresh.
            self.filt.new_segment()
            self.still.reset()
            note = "" if self.frequency <= 0 else "; reconnect() resets the rate to the default"
            self.w.event(time.time(), "reconnected", self.filt.segment, f"{msg[1]}{note}")

    def _sample(self, ts, recv, pose, speed, bits):
        ok, why = self.filt.accept(ts)
        if not ok:
            return
        seg = self.filt.segment
        if why == "clock_restart":
            self.w.event(recv, "clock_restart", seg, f"timestamp {ts!r}")
        if self.gap_start is not None:
            gap = recv - self.gap_start
            self.gaps.append({"start_host_time": self.gap_start, "end_host_time": recv, "gap_s": gap,
                              "kind": self.gap_kind})
            self.w.event(recv, "resumed", seg, f"{self.gap_kind} gap {gap:.3f} s; first timestamp {ts!r}")
            self.gap_start = self.gap_kind = None
        self.clock.add(seg, ts, recv)
        host = self.clock.host_from_controller(seg, ts)
        st = safety_state(bits)
        if st != self.safety:
            self.w.event(recv, "safety", seg, f"{self.safety} -> {st} at {ts!r}")
            self.safety_stops += st != "normal"
            self.safety = st
        self.w.robot_row(ts, host, pose, speed, bits, st != "normal", recv, seg)
        self.samples += 1
        sst = self.seg_stats.get(seg)
        if sst is None:
            self.seg_stats[seg] = [ts, ts, 1]
        else:
            self.dt_min = min(self.dt_min, ts - sst[1])
            sst[1], sst[2] = ts, sst[2] + 1
        self.still_for = self.still.update(ts, pose, speed)
        self.last_pose = pose
        self.last_host = host

    def check_stall(self):
        """Link loss raises nothing and a stalled stream looks connected: watch the timestamps."""
        now_m = time.monotonic()
        quiet = now_m - self.last_sample_mono if self.last_sample_mono is not None else 0.0
        if self.link_state == "ok" and quiet > self.stall_s:
            self.link_state = "stalled"
            self.stalls += 1
            self.gap_start, self.gap_kind = time.time() - quiet, "stall"
            self.w.event(time.time(), "stall", self.filt.segment, f"no new timestamp for {quiet:.2f} s")

    # --- camera
    @property
    def paused(self) -> bool:
        return self.link_state != "ok" or self.safety != "normal" or self.last_pose is None

    @property
    def lagging(self) -> bool:
        """The newest robot state is older than `max_lag_s` (a loaded host): a frame taken now
        would be judged on where the arm was, not where it is."""
        return time.time() - self.last_host > self.max_lag_s

    def _keep_frame(self, fr: Frame):
        name = self.w.save_frame(fr)
        self.w.image_row(name, fr.host_time)
        self.frames += 1
        from pipeline.core.se3 import T_from_ur_pose
        self.frames_T.append(T_from_ur_pose(np.asarray(self.last_pose)))
        self.w.event(fr.host_time, "frame", self.filt.segment, name)

    def camera_tick(self) -> bool:
        """Take what the trigger asks for; False once a file source has no frames left."""
        if self.source is None:
            return True
        if getattr(self.source, "triggered_externally", False):
            for fr in self.source.new_files():
                if self.paused:
                    self.w.event(time.time(), "frame_skipped", self.filt.segment,
                                 f"{fr.path.name}: capture paused ({self.link_state}, {self.safety})")
                else:
                    self._keep_frame(fr)
        elif self.trig.decide(time.time(), self.still_for, self.paused or self.lagging):
            fr = self.source.take()
            if fr is not None and self.trig.mode == "still" and self.still_for < self.trig.still_s:
                # The arm started moving while the frame was being grabbed: not a frame at rest.
                self.w.event(fr.host_time, "frame_skipped", self.filt.segment,
                             "robot started moving during the grab")
                self.trig.armed = True
            elif fr is not None:
                self._keep_frame(fr)
            elif self.source.ended:
                return False
        return True

    # --- figures
    def diversity(self) -> dict:
        return pose_diversity(np.array(self.frames_T) if self.frames_T else np.zeros((0, 4, 4)))

    def status(self, elapsed_s: float) -> CaptureStatus:
        return CaptureStatus(elapsed_s, self.samples, self.frames, self.link_state, self.safety,
                             self.samples / elapsed_s if elapsed_s > 0 else 0.0, self.still_for,
                             self.diversity(), self.filt.segment)

    def rate_and_fraction(self) -> tuple[float, float]:
        rate = 1.0 / self.dt_min if 0 < self.dt_min < math.inf else 0.0
        if rate <= 0:
            return rate, float("nan")
        # Ticks present over ticks spanned, per segment (time between segments is a gap, not loss).
        spanned = sum(round((b - a) * rate) + 1 for a, b, _ in self.seg_stats.values())
        return rate, sum(c for *_, c in self.seg_stats.values()) / spanned


def run_capture(robot: str, camera: str | None, out_dir: str | os.PathLike, *, trigger: str = "still",
                interval_s: float = 1.0, still_s: float = 1.0, duration_s: float | None = None,
                board: str | os.PathLike | None = None, intrinsics: str | os.PathLike | None = None,
                resume: bool = False, setup: str = "eye-in-hand", method: str = "new-mean",
                frequency: float = -1.0, connect_timeout_s: float = 5.0, stall_s: float = 0.5,
                on_status=None, status_every_s: float = 0.5, stop_event: threading.Event | None = None,
                keys_from_stdin: bool | None = None, rt_priority: int = 20, hang_s: float = 3.0,
                opener=open) -> CaptureSummary:
    """Record a session until `duration_s`, `stop_event`, Ctrl-C or the end of a file camera source.

    Raises RobotLinkError when the robot cannot be reached at the start (within about
    `connect_timeout_s`), InputError on a bad camera source or board, an existing session without
    `resume`, or a full disk (earlier lines stay intact). Later link faults are survived: the
    worker reconnects with backoff, a hung worker is replaced after `hang_s`, gaps go to events.csv.
    """
    import shutil

    import yaml

    trig = Trigger(trigger, interval_s, still_s)
    if setup not in ("eye-in-hand", "eye-to-hand"):
        raise InputError(f"setup must be eye-in-hand or eye-to-hand, got {setup!r}", field="--setup")
    board_data = None
    if board is not None:
        bp = Path(board)
        if not bp.is_file():
            raise InputError("board file not found", path=str(bp))
        try:
            board_data = yaml.safe_load(bp.read_text(encoding="utf-8"))
        except yaml.YAMLError as exc:
            raise InputError(f"not a YAML board description: {exc}", path=str(bp)) from None
    if intrinsics is not None and not Path(intrinsics).is_file():
        raise InputError("camera intrinsics file not found", path=str(intrinsics))
    source = open_frame_source(camera)
    try:
        writer = SessionWriter(out_dir, resume=resume, opener=opener)
    except BaseException:
        if source is not None:
            source.close()
        raise
    link = RobotLink(robot, frequency, log_path=writer.dir / "link.log", rt_priority=rt_priority,
                     hang_s=hang_s)
    sess_board = sess_camera = None
    if board_data is not None:
        writer.write_yaml("board.yaml", board_data)
    if (writer.dir / "board.yaml").exists():
        sess_board = "board.yaml"
    if intrinsics is not None:
        shutil.copyfile(intrinsics, writer.dir / "camera.yaml")
    if (writer.dir / "camera.yaml").exists():
        sess_camera = "camera.yaml"
    prior_clock = []
    if resume and (writer.dir / "clock.yaml").exists():
        try:
            prior_clock = (yaml.safe_load((writer.dir / "clock.yaml").read_text()) or {}).get("segments", [])
        except yaml.YAMLError:
            prior_clock = []
    rec = _Recorder(writer, trig, source, stall_s, frequency)
    t_start = time.time()
    ended_by = "stop"
    stop_flag = threading.Event()
    old_handler = None
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C only sets a flag: the loop then ends between two lines, with everything flushed.
        old_handler = signal.signal(signal.SIGINT, lambda *_: stop_flag.set())
    if keys_from_stdin if keys_from_stdin is not None else trigger == "key":
        _StdinKeys(trig)
    error: BaseException | None = None
    try:
        writer.write_config(sess_board, setup, sess_camera, method)
        writer.event(t_start, "resume" if writer.resume_info["resumed"] else "start", rec.filt.segment,
                     f"robot={robot} camera={camera} trigger={trigger} {writer.resume_info}")
        link.connect(connect_timeout_s)
        rec.link_state = "ok"
        rec.last_sample_mono = time.monotonic()
        writer.event(time.time(), "connected", rec.filt.segment, f"{robot}:{PORT}")
        mono0 = next_status = time.monotonic()
        while True:
            if stop_flag.is_set():
                ended_by = "ctrl-c"
                break
            if stop_event is not None and stop_event.is_set():
                break
            if duration_s is not None and time.monotonic() - mono0 >= duration_s:
                ended_by = "duration"
                break
            for msg in link.poll(timeout_s=0.005):
                rec.on_message(msg)
            rec.check_stall()
            if not rec.camera_tick():
                ended_by = "camera-ended"
                break
            now_m = time.monotonic()
            if on_status is not None and now_m >= next_status:
                next_status = now_m + status_every_s
                on_status(rec.status(now_m - mono0))
    except DiskFullError as exc:
        error = InputError(f"disk full ({exc.strerror}); stopped after {writer.robot_lines} robot lines, "
                           "which are intact; free space and run again with --resume",
                           path=str(writer.dir))
    except BaseException as exc:  # noqa: BLE001 - re-raised once the session is closed
        error = exc
    finally:
        link.close()
        if source is not None:
            source.close()
        if old_handler is not None:
            signal.signal(signal.SIGINT, old_handler)
        fits = rec.clock.as_dict()["segments"] if rec.clock.segments else []
        try:
            writer.write_yaml("clock.yaml", {
                "model": "host_time = timestamp + offset_s + drift * (timestamp - t_ref_s)",
                "host_clock": "UNIX time (time.time()) of the recording host",
                "segments": list(prior_clock) + fits})
            if not isinstance(error, RobotLinkError):
                writer.event(time.time(), "end", rec.filt.segment,
                             f"{ended_by}; {rec.samples} samples; {rec.frames} frames")
        except OSError:
            pass       # a full disk: the lines written so far stay as they are
        writer.close()
    if error is not None:
        if isinstance(error, RobotLinkError) and rec.samples == 0 and not writer.resume_info["resumed"]:
            # Nothing was recorded: leave no half session behind that would block a retry.
            _remove_empty_session(writer)
        raise error
    rate, frac = rec.rate_and_fraction()
    return CaptureSummary(str(writer.dir), rec.samples, rec.frames,
                          rec.filt.segment - rec.first_segment + 1, rec.gaps, rec.stalls,
                          rec.safety_stops, time.time() - t_start, rate, frac, {"segments": fits},
                          rec.diversity(), ended_by)


def _remove_empty_session(writer: SessionWriter):
    for p in (writer.robot_path, writer.images_path, writer.events_path, writer.dir / "clock.yaml",
              writer.dir / "config.yaml", writer.dir / "board.yaml", writer.dir / "camera.yaml",
              writer.dir / "link.log"):
        try:
            p.unlink()
        except OSError:
            pass
    for p in (writer.images_dir, writer.dir):
        try:
            p.rmdir()
        except OSError:
            pass


def read_robot_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The session's robot.csv as columns (for tests and tools; the pipeline uses poses_io)."""
    import csv
    with open(path, encoding="utf-8", newline="") as fh:
        rows = list(csv.reader(fh))
    head, body = rows[0], rows[1:]
    arr = np.array(body, dtype=float).reshape(-1, len(head))
    return {h: arr[:, i] for i, h in enumerate(head)}


def _cli(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m pipeline.capture")
    ap.add_argument("--link-worker", required=True, metavar="HOST")
    ap.add_argument("--frequency", type=float, default=-1.0)
    ap.add_argument("--poll-s", type=float, default=0.0002)
    ap.add_argument("--retry", action="store_true")
    ap.add_argument("--rt-priority", type=int, default=0)
    a = ap.parse_args(argv)
    try:
        return _worker_main(a.link_worker, a.frequency, a.poll_s, a.retry, a.rt_priority)
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(_cli())
