"""The capture loop: robot stream + camera frames -> a session folder (`run_capture`).

Frames and units: `actual_TCP_pose` is T_base_tcp as a UR pose (metres, rotation vector in radians),
`actual_TCP_speed` the base-frame twist `[v; w]` (m/s, rad/s). `timestamp` is the controller clock
(s since controller start); `host_time` is host UNIX time (s) from the online controller->host clock
map; `recv_time` the raw host time the sample was first seen. Images carry `host_time` too.
A row's host_time uses the map as estimated when the row was written (it settles within the first
second: the minimum-latency envelope); clock.yaml holds the final fit, and recv_time allows a re-map.

`Recorder` is the loop's state: what each link message, camera frame and tick does to the session
(segments, gaps, stalls, safety stops, frames taken or skipped). `run_capture` checks the inputs,
opens the session (pipeline.capture.session), connects (pipeline.capture.link), runs the loop until
the duration, a stop event, Ctrl-C, SIGTERM, the end of a file camera source or a link down for
`link_timeout_s`, and closes everything with the lines written so far intact, clock.yaml (every
segment of the session, resumed runs included) and the `end` event. The summary (`CaptureSummary`)
counts the rows written against the controller ticks of the recorded window.

Every time is read from an injected `clock` (pipeline.capture.clock.SystemClock by default): tests
step a virtual clock in lock-step with the simulated controller (fixtures/rtde_sim.py), so what
they assert does not depend on the machine's load.

The guided capture (pipeline.capture.guided) writes the same session through the same steps:
`read_board_file`, `open_session`, `begin_session`, a `Recorder`, a `StopRequest` that
`stop_on_signals` / `restore_signals` hand Ctrl-C and SIGTERM to, and `close_session`.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml

from pipeline.capture.clock import CLOCK_MODEL, SYSTEM_CLOCK, ClockMapper, SampleFilter
from pipeline.capture.frames import Frame, open_frame_source
from pipeline.capture.link import PORT, RobotLink
from pipeline.capture.session import ROBOT_HEADER, DiskFullError, SessionWriter, remove_empty_session
from pipeline.capture.status import CaptureStatus, PoseDiversity, pose_diversity, safety_state
from pipeline.capture.triggers import StillDetector, Trigger
from pipeline.core.errors import InputError, RobotLinkError
from pipeline.core.fileio import read_yaml, write_bytes_atomic
from pipeline.core.se3 import T_from_ur_pose
from pipeline.core.setup import Setup


GAP_MIN_S = 0.05          # a stretch without samples longer than this is a gap (the client
                          # drops ~4 % of packages at 500 Hz, in bursts of a few ticks)
DRAIN_S = 0.5             # after a stop, samples up to the stop time still in the pipe are awaited
CLOCK_CHECKPOINT_S = 2.0  # clock.yaml is rewritten this often, so a killed capture leaves a map


@dataclass(frozen=True)
class Gap:
    """A stretch without robot rows, in host UNIX seconds, longer than GAP_MIN_S. `kind`: the link
    state then (stall, link, stall+link), or where it lies (start / end of the window, missing)."""

    start_host_time: float
    end_host_time: float
    gap_s: float
    kind: str


@dataclass(frozen=True)
class CaptureSummary:
    """What a capture wrote, counted from the rows themselves. The window is the recorded stretch
    of host time, from the first connection to the stop (`duration_s` long when the duration
    ended it); `expected_ticks` the controller ticks in that window at `rate_hz`, and
    `fraction_present` = samples / expected_ticks. `span_s`: controller seconds the rows cover
    (per segment, first to last timestamp plus one tick). `gaps`: every stretch of the window
    longer than GAP_MIN_S without a row, the start and the end of the window included (`Gap`)."""

    session: str
    samples: int          # robot.csv lines written by this run
    frames: int           # images (and images.csv lines) written by this run
    segments: int
    gaps: list[Gap]
    stalls: int
    safety_stops: int
    duration_s: float     # the window's length, host seconds
    rate_hz: float
    fraction_present: float
    clock: dict
    diversity: PoseDiversity
    ended_by: str         # duration | stop | ctrl-c | sigterm | camera-ended | link-lost
    expected_ticks: int = 0
    span_s: float = 0.0
    requested_s: float | None = None
    window_start: float | None = None     # host time the window opened


class StopRequest:
    """Set by a signal handler (Ctrl-C, SIGTERM) or a caller's event: why the capture should end."""

    def __init__(self, event: threading.Event | None = None):
        self.event = event
        self.reason: str | None = None

    def set(self, reason: str):
        if self.reason is None:
            self.reason = reason

    def __call__(self) -> str | None:
        if self.reason is None and self.event is not None and self.event.is_set():
            return "stop"
        return self.reason


class _StdinKeys:
    def __init__(self, trigger: Trigger):
        self.trigger = trigger
        threading.Thread(target=self._loop, daemon=True).start()

    def _loop(self):
        for _ in sys.stdin:
            self.trigger.key()


class Recorder:
    """The capture loop's state: what each link message, camera frame and tick does to the session.
    Every time comes from `clock` (pipeline.capture.clock), the host clock or a virtual one."""

    def __init__(self, writer: SessionWriter, trig: Trigger, source, stall_s: float, frequency: float,
                 clock=SYSTEM_CLOCK):
        self.w, self.trig, self.source, self.clock = writer, trig, source, clock
        self.stall_s, self.frequency = stall_s, frequency
        self.filt = SampleFilter(segment=writer.last_segment + 1)
        self.clock_map = ClockMapper()
        self.still = StillDetector()
        self.frames_T: list[np.ndarray] = []
        self.samples = self.frames = self.stalls = self.safety_stops = 0
        self.link_gaps: list[Gap] = []          # stretches the link was stalled or lost (events)
        self.data_gaps: list[list] = []         # [start, end] host times of stretches without rows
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
        self.t_begin: float | None = None       # host time the window opened (first connection)
        self.cutoff: float | None = None        # rows mapped after this host time are not written
        self.past_cutoff = False                # a sample beyond the cutoff arrived: all is in
        self.down_since: float | None = None    # host time the link went stalled / lost
        self.clock_restarts = 0
        self.c_edges: tuple | None = None       # the window's edges in controller time, at the stop
        self.c_segment: int | None = None       # the segment whose map gave the end edge

    # --- robot
    def on_message(self, msg):
        kind, now = msg[0], self.clock.time()
        if kind == "samples":
            for sample in msg[1]:
                self._sample(*sample)
            if msg[1]:
                self.last_sample_mono = self.clock.monotonic()
                self.link_state, self.down_since = "ok", None
        elif kind in ("lost", "hung", "died"):
            if self.gap_start is None:
                self.gap_start, self.gap_kind = now, "link"
            elif self.gap_kind == "stall":
                self.gap_kind = "stall+link"
            self.link_state = "lost"
            self.down_since = now if self.down_since is None else self.down_since
            self.w.event(now, f"link_{kind}", self.filt.segment, str(msg[1]))
        elif kind in ("reconnected", "connected"):
            # Every connection is a segment: its clock map is estimated afresh.
            self.filt.new_segment()
            self.still.reset()
            note = "" if self.frequency <= 0 else "; reconnect() resets the rate to the default"
            self.w.event(now, "reconnected", self.filt.segment, f"{msg[1]}{note}")

    def _sample(self, ts, recv, pose, speed, bits):
        if self.past_cutoff:
            return
        ok, why = self.filt.accept(ts)
        if not ok:
            return
        seg = self.filt.segment
        if self.cutoff is not None:
            late = ts > self.c_edges[1] if seg == self.c_segment else recv > self.cutoff
            if late:
                self.past_cutoff = True       # after the stop: not part of the recording
                return
        self.clock_map.add(seg, ts, recv)
        host = self.clock_map.host_from_controller(seg, ts)
        if why == "clock_restart":
            self.clock_restarts += 1
            self.w.event(recv, "clock_restart", seg, f"timestamp {ts!r}")
        if self.gap_start is not None:
            gap = recv - self.gap_start
            self.link_gaps.append(Gap(self.gap_start, recv, gap, self.gap_kind))
            self.w.event(recv, "resumed", seg, f"{self.gap_kind} gap {gap:.3f} s; first timestamp {ts!r}")
            self.gap_start = self.gap_kind = None
        st = safety_state(bits)
        if st != self.safety:
            self.w.event(recv, "safety", seg, f"{self.safety} -> {st} at {ts!r}")
            self.safety_stops += st != "normal"
            self.safety = st
        self.w.robot_row(ts, host, pose, speed, bits, st != "normal", recv, seg)
        self.samples += 1
        self._count(seg, ts, host)
        self.still_for = self.still.update(ts, pose, speed)
        self.last_pose = pose

    def _count(self, seg: int, ts: float, host: float):
        """Per-segment tick statistics and the stretches without rows (from the rows written).
        A first row read before the connection was reported (the worker was already streaming)
        moves the window's start back to half a tick before it."""
        if self.samples == 1 and self.t_begin is not None and host < self.t_begin:
            self.t_begin = host - 0.5 * (self.dt_min if self.dt_min < math.inf else 0.002)
        prev = self.last_host if self.samples > 1 else self.t_begin
        if prev is not None and host - prev > GAP_MIN_S:
            self.data_gaps.append([prev, host])
        sst = self.seg_stats.get(seg)
        if sst is None:
            self.seg_stats[seg] = [ts, ts, 1]
        else:
            self.dt_min = min(self.dt_min, ts - sst[1])
            sst[1], sst[2] = ts, sst[2] + 1
        self.last_host = host

    def check_stall(self):
        """Link loss raises nothing and a stalled stream looks connected: watch the timestamps."""
        now_m = self.clock.monotonic()
        quiet = now_m - self.last_sample_mono if self.last_sample_mono is not None else 0.0
        if self.link_state == "ok" and quiet > self.stall_s:
            now = self.clock.time()
            self.link_state = "stalled"
            self.stalls += 1
            self.gap_start, self.gap_kind = now - quiet, "stall"
            self.down_since = now - quiet
            self.w.event(now, "stall", self.filt.segment, f"no new timestamp for {quiet:.2f} s")

    # --- camera
    @property
    def paused(self) -> bool:
        return self.link_state != "ok" or self.safety != "normal" or self.last_pose is None

    @property
    def lagging(self) -> bool:
        """The newest robot state is older than `max_lag_s` (a loaded host): a frame taken now
        would be judged on where the arm was, not where it is."""
        return self.clock.time() - self.last_host > self.max_lag_s

    def _keep_frame(self, fr: Frame):
        name = self.w.save_frame(fr, fr.host_time)
        self.frames += 1
        self.frames_T.append(T_from_ur_pose(np.asarray(self.last_pose)))
        self.w.event(fr.host_time, "frame", self.filt.segment, name)

    def camera_tick(self) -> bool:
        """Take what the trigger asks for; False once a file source has no frames left."""
        if self.source is None:
            return True
        if getattr(self.source, "triggered_externally", False):
            for fr in self.source.new_files():
                if self.paused:
                    self.w.event(self.clock.time(), "frame_skipped", self.filt.segment,
                                 f"{fr.path.name}: capture paused ({self.link_state}, {self.safety})")
                else:
                    self._keep_frame(fr)
        elif self.trig.decide(self.clock.time(), self.still_for, self.paused or self.lagging):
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
    def diversity(self) -> PoseDiversity:
        return pose_diversity(np.array(self.frames_T) if self.frames_T else np.zeros((0, 4, 4)))

    def status(self, elapsed_s: float) -> CaptureStatus:
        return CaptureStatus(elapsed_s, self.samples, self.frames, self.link_state, self.safety,
                             self.samples / elapsed_s if elapsed_s > 0 else 0.0, self.still_for,
                             self.diversity(), self.filt.segment)

    def rate_hz(self) -> float:
        """The controller rate: the smallest step between two timestamps of a segment."""
        if 0 < self.dt_min < math.inf:
            return 1.0 / self.dt_min
        return self.frequency if self.frequency > 0 else 0.0

    def gaps(self, t_end: float) -> list[Gap]:
        """Every stretch of the window [t_begin, t_end] without a row, longer than GAP_MIN_S,
        named by the link state then (or start / end / missing)."""
        spans = [list(g) for g in self.data_gaps]
        last = self.last_host if self.samples else self.t_begin
        if t_end - last > GAP_MIN_S:
            spans.append([last, t_end])
        out = []
        for a, b in spans:
            kinds = [g.kind for g in self.link_gaps if g.start_host_time < b and g.end_host_time > a]
            if self.gap_start is not None and self.gap_start < b:
                kinds.append(self.gap_kind)
            kind = "+".join(dict.fromkeys(kinds)) if kinds else (
                "start" if a == self.t_begin else "end" if b == t_end else "missing")
            out.append(Gap(a, b, b - a, kind))
        return out

    def close_window(self, cutoff: float):
        """The stop: rows mapped after `cutoff` (host time) are no longer written. The window's
        edges are fixed in controller time here, through the clock maps as they are now (the first
        segment's for the start, the current one's for the end), so that the rows written and the
        ticks expected are counted on the same grid."""
        self.cutoff = cutoff
        segs = sorted(self.clock_map.segments)
        if segs and self.t_begin is not None:
            c0 = float(self.clock_map.fit(segs[0]).controller_from_host(self.t_begin))
            c1 = float(self.clock_map.fit(segs[-1]).controller_from_host(cutoff))
            self.c_edges, self.c_segment = (c0, c1), segs[-1]

    def expected_ticks(self, t0: float, t1: float, rate: float) -> int:
        """Controller ticks in the window: the tick grid between its edges in controller time, or
        the window's length times the rate after a clock restart (the grid starts afresh) or
        before any sample."""
        if rate <= 0 or t1 <= t0:
            return 0
        if self.c_edges is None or self.clock_restarts:
            return int(round((t1 - t0) * rate))
        c0, c1 = self.c_edges
        return max(0, math.floor(c1 * rate + 1e-6) - math.floor(c0 * rate + 1e-6))

    def link_up(self, robot: str):
        """The first connection is made: the window opens; from now on a quiet stream is a stall."""
        self.link_state = "ok"
        self.last_sample_mono = self.clock.monotonic()
        self.t_begin = self.clock.time()
        self.w.event(self.t_begin, "connected", self.filt.segment, f"{robot}:{PORT}")

    def summary(self, t_end: float, ended_by: str, fits: list, requested_s) -> CaptureSummary:
        """The figures of what was written between the window's start and `t_end`."""
        rate = self.rate_hz()
        t0 = self.t_begin if self.t_begin is not None else t_end
        window = max(t_end - t0, 0.0)
        expected = self.expected_ticks(t0, t_end, rate)
        span = sum(b - a + (1.0 / rate if rate > 0 else 0.0) for a, b, _ in self.seg_stats.values())
        frac = self.samples / expected if expected > 0 else float("nan")
        return CaptureSummary(str(self.w.dir), self.samples, self.frames,
                              len(self.seg_stats), self.gaps(t_end) if self.t_begin is not None else [],
                              self.stalls, self.safety_stops, window, rate, frac, {"segments": fits},
                              self.diversity(), ended_by, expected, span, requested_s, self.t_begin)


def run_capture(robot: str, camera: str | None, out_dir: str | os.PathLike, *, trigger: str = "still",
                interval_s: float = 1.0, still_s: float = 1.0, duration_s: float | None = None,
                board: str | os.PathLike | None = None, intrinsics: str | os.PathLike | None = None,
                resume: bool = False, setup: Setup | str = Setup.EYE_IN_HAND, method: str | None = None,
                frequency: float = -1.0, connect_timeout_s: float = 5.0, stall_s: float = 0.5,
                on_status=None, status_every_s: float = 0.5, stop_event: threading.Event | None = None,
                keys_from_stdin: bool | None = None, rt_priority: int = 20, hang_s: float = 3.0,
                link_timeout_s: float | None = None, opener=open, clock=SYSTEM_CLOCK,
                transport=None) -> CaptureSummary:
    """Record a session until `duration_s`, `stop_event`, Ctrl-C, SIGTERM, the end of a file
    camera source or (with `link_timeout_s`) a link down that long; every one of these stops
    writes clock.yaml and the `end` event, and the summary counts the rows written.

    `method`: the solver named in the session's config.yaml; None (the default) leaves it out, so
    `handeye calibrate` takes its default solver path. `clock` (pipeline.capture.clock) and
    `transport` (pipeline.capture.link.ProcessTransport) are injected by lock-step tests.
    Raises RobotLinkError when the robot cannot be reached at the start (within about
    `connect_timeout_s`), KeyboardInterrupt on Ctrl-C or SIGTERM before a new session connected
    (the empty session is removed), InputError on a bad camera source or board, an existing
    session without `resume`, or a full disk (earlier lines stay intact). Later link faults are
    survived: the worker reconnects with backoff, a hung worker is replaced after `hang_s`, gaps
    go to events.csv.
    """
    trig = Trigger(trigger, interval_s, still_s)
    setup = Setup.parse(setup, field="--setup")
    board_data = read_board_file(board)
    if intrinsics is not None and not Path(intrinsics).is_file():
        raise InputError("camera intrinsics file not found", path=str(intrinsics))
    source, writer = open_session(camera, out_dir, resume, opener, clock)
    link = RobotLink(robot, frequency, log_path=writer.dir / "link.log", rt_priority=rt_priority,
                     hang_s=hang_s, clock=clock, transport=transport)
    stop = StopRequest(stop_event)
    old_handlers = stop_on_signals(stop)
    if keys_from_stdin if keys_from_stdin is not None else trigger == "key":
        _StdinKeys(trig)
    rec, ended_by, error, prior_clock = None, "stop", None, []
    try:
        prior_clock = begin_session(writer, board_data, intrinsics, setup, method)
        rec = Recorder(writer, trig, source, stall_s, frequency, clock)
        resumed = {"resumed": False} if writer.resumed is None else \
            {"resumed": True, **asdict(writer.resumed)}
        writer.event(clock.time(), "start" if writer.resumed is None else "resume",
                     rec.filt.segment, f"robot={robot} camera={camera} trigger={trigger} {resumed}")
        if link.connect(connect_timeout_s, stop=stop):
            rec.link_up(robot)
            ended_by = _record(link, rec, duration_s, stop, on_status, status_every_s,
                               link_timeout_s, prior_clock)
        else:
            ended_by = stop() or "stop"
            error = None if writer.resumed is not None else KeyboardInterrupt()
    except DiskFullError as exc:
        ended_by = "disk-full"
        error = InputError(f"disk full ({exc.strerror}); stopped after {writer.robot_lines} robot lines, "
                           "which are intact; free space and run again with --resume",
                           path=str(writer.dir))
    except BaseException as exc:  # noqa: BLE001 - re-raised once the session is closed
        ended_by, error = ("link-lost" if isinstance(exc, RobotLinkError) else "error"), exc
    finally:
        link.close()
        if source is not None:
            source.close()
        t_end = _window_end(rec, clock)
        fits = close_session(writer, rec, prior_clock, ended_by, error, t_end)
        restore_signals(old_handlers)     # after the close: a second Ctrl-C cannot cut it short
    if error is not None:
        if isinstance(error, (RobotLinkError, KeyboardInterrupt)) and writer.resumed is None \
                and (rec is None or rec.samples == 0):
            # Nothing was recorded: leave no half session behind that would block a retry.
            remove_empty_session(writer)
        raise error
    return rec.summary(t_end, ended_by, fits, duration_s)


def _window_end(rec, clock) -> float:
    """The host time the recording window closed: the cutoff set at the stop, else now."""
    if rec is not None and rec.cutoff is not None:
        return rec.cutoff
    return clock.time()


def open_session(camera, out_dir, resume: bool, opener, clock):
    """(frame source or None, SessionWriter with its CSV files not yet created: `begin_session`
    creates them); the source is closed again if the session cannot be opened."""
    source = open_frame_source(camera, clock)
    try:
        return source, SessionWriter(out_dir, resume=resume, opener=opener, clock=clock,
                                     defer_open=True)
    except BaseException:
        if source is not None:
            source.close()
        raise


def stop_on_signals(stop: StopRequest):
    """In the main thread, make Ctrl-C and SIGTERM only set `stop` (the loop then ends between two
    lines, with everything flushed and the end written); returns the handlers to restore."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    old = {}
    for sig, reason in ((signal.SIGINT, "ctrl-c"), (signal.SIGTERM, "sigterm")):
        old[sig] = signal.signal(sig, lambda *_, r=reason: stop.set(r))
    return old


def restore_signals(old: dict):
    """Put back the handlers `stop_on_signals` replaced."""
    for sig, handler in old.items():
        signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


def read_board_file(board) -> dict | None:
    """The board YAML given with --board, read (None when none was given); InputError if it is
    missing or not YAML. Its content is checked where it is used (handeye calibrate)."""
    if board is None:
        return None
    bp = Path(board)
    if not bp.is_file():
        raise InputError("board file not found", path=str(bp))
    try:
        return read_yaml(bp)
    except yaml.YAMLError as exc:
        raise InputError(f"not a YAML board description: {exc}", path=str(bp)) from None


def begin_session(writer: SessionWriter, board_data, intrinsics, setup: Setup,
                  method: str | None) -> list:
    """Fill a session opened by `open_session`: the board and the intrinsics copied in, the CSV
    files created (or reopened on resume), config.yaml written last (what it names exists).
    Returns the clock segments of the session being resumed (none for a new one), which
    `close_session` writes back with this run's."""
    sess_board, sess_camera = _copy_inputs(writer, board_data, intrinsics)
    writer.open_files()
    writer.write_config(sess_board, setup, sess_camera, method)
    return _prior_clock(writer) if writer.resumed is not None else []


def _copy_inputs(writer: SessionWriter, board_data, intrinsics) -> tuple[str | None, str | None]:
    """Copy the board and the intrinsics into the session; returns the names config.yaml uses
    (a resumed session keeps the copies it has)."""
    if board_data is not None:
        writer.write_yaml("board.yaml", board_data)
    if intrinsics is not None:
        write_bytes_atomic(writer.dir / "camera.yaml", Path(intrinsics).read_bytes())
    return ("board.yaml" if (writer.dir / "board.yaml").exists() else None,
            "camera.yaml" if (writer.dir / "camera.yaml").exists() else None)


def _prior_clock(writer: SessionWriter) -> list:
    """The clock segments of the session being resumed: those clock.yaml holds, and a fit from
    robot.csv's own timestamp / recv_time columns for every segment it lacks (a run killed before
    it wrote its map)."""
    path = writer.dir / "clock.yaml"
    known = []
    if path.exists():
        try:
            known = [s for s in (read_yaml(path) or {}).get("segments", []) or []
                     if isinstance(s, dict) and "segment" in s]
        except yaml.YAMLError:
            known = []
    have = {s["segment"] for s in known}
    refit = ClockMapper()
    i_ts, i_recv, i_seg = 0, ROBOT_HEADER.index("recv_time"), ROBOT_HEADER.index("segment")
    with open(writer.robot_path, encoding="utf-8") as fh:
        next(fh, None)
        for line in fh:
            parts = line.rstrip("\n").split(",")
            try:
                seg = int(parts[i_seg])
                if seg not in have:
                    refit.add(seg, float(parts[i_ts]), float(parts[i_recv]))
            except (ValueError, IndexError):
                continue
    fits = refit.as_dict()["segments"] if refit.segments else []
    return sorted(known + fits, key=lambda s: s["segment"])


def _clock_doc(prior_clock: list, rec) -> tuple[dict, list]:
    """clock.yaml's content (every segment of the session) and this run's fits."""
    fits = rec.clock_map.as_dict()["segments"] if rec is not None and rec.clock_map.segments else []
    mine = {f["segment"] for f in fits}
    segs = [s for s in prior_clock if s.get("segment") not in mine] + fits
    return ({"model": CLOCK_MODEL, "host_clock": "UNIX time (time.time()) of the recording host",
             "segments": sorted(segs, key=lambda s: s["segment"])}, fits)


def _stop_reason(rec: Recorder, stop: StopRequest, t0_mono: float, duration_s,
                 link_timeout_s) -> str | None:
    """Why the loop should stop now, or None."""
    why = stop()
    if why:
        return why
    if duration_s is not None and rec.clock.monotonic() - t0_mono >= duration_s:
        return "duration"
    if link_timeout_s is not None and rec.down_since is not None and \
            rec.clock.time() - rec.down_since >= link_timeout_s:
        return "link-lost"
    return None


def _record(link: RobotLink, rec: Recorder, duration_s, stop: StopRequest, on_status,
            status_every_s: float, link_timeout_s, prior_clock: list) -> str:
    """The loop: link messages, stall watch, camera, status line, clock checkpoints; then the
    drain (rows up to the stop time still in the pipe). Returns what ended it."""
    clock = rec.clock
    mono0 = next_status = next_checkpoint = clock.monotonic()
    while True:
        why = _stop_reason(rec, stop, mono0, duration_s, link_timeout_s)
        if why:
            break
        for msg in link.poll(timeout_s=0.005):
            rec.on_message(msg)
        rec.check_stall()
        if not rec.camera_tick():
            why = "camera-ended"
            break
        now_m = clock.monotonic()
        if on_status is not None and now_m >= next_status:
            next_status = now_m + status_every_s
            on_status(rec.status(now_m - mono0))
        if now_m >= next_checkpoint:
            next_checkpoint = now_m + CLOCK_CHECKPOINT_S
            try:
                rec.w.write_yaml("clock.yaml", _clock_doc(prior_clock, rec)[0])
            except OSError:
                pass     # best effort: the rows matter, and the close writes the map again
    rec.close_window(rec.t_begin + duration_s if why == "duration" else clock.time())
    _drain(link, rec)
    return why


def _drain(link: RobotLink, rec: Recorder):
    """After the stop: read what the worker already has, until a sample from after the cutoff
    arrives (all before it is in) or DRAIN_S passes; only a live link is waited for."""
    deadline = rec.clock.monotonic() + DRAIN_S
    while rec.link_state == "ok" and not rec.past_cutoff and rec.clock.monotonic() < deadline:
        for msg in link.poll(timeout_s=0.005):
            rec.on_message(msg)
            if msg[0] != "samples":
                return


def close_session(writer: SessionWriter, rec, prior_clock: list, ended_by: str,
                   error: BaseException | None, t_end: float) -> list:
    """Write clock.yaml (every segment of the session) and the end event, close the files;
    returns this run's clock fits."""
    doc, fits = _clock_doc(prior_clock, rec)
    try:
        if writer.robot is not None:
            writer.write_yaml("clock.yaml", doc)
            if rec is not None:
                detail = f"{ended_by}; {rec.samples} samples; {rec.frames} frames"
                if error is not None and not isinstance(error, KeyboardInterrupt):
                    detail += f"; {type(error).__name__}: {error}"
                writer.event(t_end, "end", rec.filt.segment, detail)
    except OSError:
        pass       # a full disk: the lines written so far stay as they are
    writer.close()
    return fits
