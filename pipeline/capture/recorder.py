"""The capture loop: robot stream + camera frames -> a session folder (`run_capture`).

Frames and units: `actual_TCP_pose` is T_base_tcp as a UR pose (metres, rotation vector in radians),
`actual_TCP_speed` the base-frame twist `[v; w]` (m/s, rad/s). `timestamp` is the controller clock
(s since controller start); `host_time` is host UNIX time (s) from the online controller->host clock
map; `recv_time` the raw host time the sample was first seen. Images carry `host_time` too.
A row's host_time uses the map as estimated when the row was written (it settles within the first
second: the minimum-latency envelope); clock.yaml holds the final fit, and recv_time allows a re-map.

`_Recorder` is the loop's state: what each link message, camera frame and tick does to the session
(segments, gaps, stalls, safety stops, frames taken or skipped). `run_capture` checks the inputs,
opens the session (pipeline.capture.session), connects (pipeline.capture.link), runs the loop until
the duration, a stop event, Ctrl-C or the end of a file camera source, and closes everything with
the lines written so far intact.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.capture.clock import CLOCK_MODEL, ClockMapper, SampleFilter
from pipeline.capture.frames import Frame, open_frame_source
from pipeline.capture.link import PORT, RobotLink
from pipeline.capture.session import DiskFullError, SessionWriter, remove_empty_session
from pipeline.capture.status import CaptureStatus, pose_diversity, safety_state
from pipeline.capture.triggers import StillDetector, Trigger
from pipeline.core.errors import InputError, RobotLinkError
from pipeline.core.setup import Setup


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


    def link_up(self, robot: str):
        """The first connection is made: from now on a quiet stream is a stall."""
        self.link_state = "ok"
        self.last_sample_mono = time.monotonic()
        self.w.event(time.time(), "connected", self.filt.segment, f"{robot}:{PORT}")


def run_capture(robot: str, camera: str | None, out_dir: str | os.PathLike, *, trigger: str = "still",
                interval_s: float = 1.0, still_s: float = 1.0, duration_s: float | None = None,
                board: str | os.PathLike | None = None, intrinsics: str | os.PathLike | None = None,
                resume: bool = False, setup: str = "eye-in-hand", method: str | None = None,
                frequency: float = -1.0, connect_timeout_s: float = 5.0, stall_s: float = 0.5,
                on_status=None, status_every_s: float = 0.5, stop_event: threading.Event | None = None,
                keys_from_stdin: bool | None = None, rt_priority: int = 20, hang_s: float = 3.0,
                opener=open) -> CaptureSummary:
    """Record a session until `duration_s`, `stop_event`, Ctrl-C or the end of a file camera source.

    `method`: the solver named in the session's config.yaml; None (the default) leaves it out, so
    `handeye calibrate` takes its default solver path.
    Raises RobotLinkError when the robot cannot be reached at the start (within about
    `connect_timeout_s`), InputError on a bad camera source or board, an existing session without
    `resume`, or a full disk (earlier lines stay intact). Later link faults are survived: the
    worker reconnects with backoff, a hung worker is replaced after `hang_s`, gaps go to events.csv.
    """
    trig = Trigger(trigger, interval_s, still_s)
    setup = Setup.parse(setup, field="--setup")
    board_data = _read_board(board)
    if intrinsics is not None and not Path(intrinsics).is_file():
        raise InputError("camera intrinsics file not found", path=str(intrinsics))
    source, writer = _open(camera, out_dir, resume, opener)
    link = RobotLink(robot, frequency, log_path=writer.dir / "link.log", rt_priority=rt_priority,
                     hang_s=hang_s)
    sess_board, sess_camera = _copy_inputs(writer, board_data, intrinsics)
    prior_clock = _prior_clock(writer) if resume else []
    rec = _Recorder(writer, trig, source, stall_s, frequency)
    t_start = time.time()
    ended_by = "stop"
    stop_flag = threading.Event()
    old_handler = _ctrl_c_sets(stop_flag)
    if keys_from_stdin if keys_from_stdin is not None else trigger == "key":
        _StdinKeys(trig)
    error: BaseException | None = None
    try:
        writer.write_config(sess_board, setup, sess_camera, method)
        writer.event(t_start, "resume" if writer.resume_info["resumed"] else "start", rec.filt.segment,
                     f"robot={robot} camera={camera} trigger={trigger} {writer.resume_info}")
        link.connect(connect_timeout_s)
        rec.link_up(robot)
        ended_by = _record(link, rec, duration_s, stop_flag, stop_event, on_status, status_every_s)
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
        fits = _close_session(writer, rec, prior_clock, ended_by, error)
    if error is not None:
        if isinstance(error, RobotLinkError) and rec.samples == 0 and not writer.resume_info["resumed"]:
            # Nothing was recorded: leave no half session behind that would block a retry.
            remove_empty_session(writer)
        raise error
    rate, frac = rec.rate_and_fraction()
    return CaptureSummary(str(writer.dir), rec.samples, rec.frames,
                          rec.filt.segment - rec.first_segment + 1, rec.gaps, rec.stalls,
                          rec.safety_stops, time.time() - t_start, rate, frac, {"segments": fits},
                          rec.diversity(), ended_by)


def _open(camera, out_dir, resume: bool, opener):
    """(frame source or None, SessionWriter); the source is closed again if the session cannot be
    opened."""
    source = open_frame_source(camera)
    try:
        return source, SessionWriter(out_dir, resume=resume, opener=opener)
    except BaseException:
        if source is not None:
            source.close()
        raise


def _ctrl_c_sets(stop_flag: threading.Event):
    """In the main thread, make Ctrl-C only set `stop_flag` (the loop then ends between two lines,
    with everything flushed); returns the handler to restore, None elsewhere."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGINT, lambda *_: stop_flag.set())


def _read_board(board) -> dict | None:
    """The board YAML given with --board, read (None when none was given); InputError if it is
    missing or not YAML. Its content is checked where it is used (handeye calibrate)."""
    if board is None:
        return None
    import yaml

    from pipeline.core.fileio import read_yaml
    bp = Path(board)
    if not bp.is_file():
        raise InputError("board file not found", path=str(bp))
    try:
        return read_yaml(bp)
    except yaml.YAMLError as exc:
        raise InputError(f"not a YAML board description: {exc}", path=str(bp)) from None


def _copy_inputs(writer: SessionWriter, board_data, intrinsics) -> tuple[str | None, str | None]:
    """Copy the board and the intrinsics into the session; returns the names config.yaml uses
    (a resumed session keeps the copies it has)."""
    import shutil

    if board_data is not None:
        writer.write_yaml("board.yaml", board_data)
    if intrinsics is not None:
        shutil.copyfile(intrinsics, writer.dir / "camera.yaml")
    return ("board.yaml" if (writer.dir / "board.yaml").exists() else None,
            "camera.yaml" if (writer.dir / "camera.yaml").exists() else None)


def _prior_clock(writer: SessionWriter) -> list:
    """The clock segments of the session being resumed (none when clock.yaml is absent or bad)."""
    import yaml

    from pipeline.core.fileio import read_yaml
    path = writer.dir / "clock.yaml"
    if not path.exists():
        return []
    try:
        return (read_yaml(path) or {}).get("segments", [])
    except yaml.YAMLError:
        return []


def _record(link: RobotLink, rec: _Recorder, duration_s, stop_flag: threading.Event,
            stop_event, on_status, status_every_s: float) -> str:
    """The loop: link messages, stall watch, camera, status line; returns what ended it."""
    mono0 = next_status = time.monotonic()
    while True:
        if stop_flag.is_set():
            return "ctrl-c"
        if stop_event is not None and stop_event.is_set():
            return "stop"
        if duration_s is not None and time.monotonic() - mono0 >= duration_s:
            return "duration"
        for msg in link.poll(timeout_s=0.005):
            rec.on_message(msg)
        rec.check_stall()
        if not rec.camera_tick():
            return "camera-ended"
        now_m = time.monotonic()
        if on_status is not None and now_m >= next_status:
            next_status = now_m + status_every_s
            on_status(rec.status(now_m - mono0))


def _close_session(writer: SessionWriter, rec: _Recorder, prior_clock: list, ended_by: str,
                   error: BaseException | None) -> list:
    """Write clock.yaml and the end event, close the files; returns this run's clock fits."""
    fits = rec.clock.as_dict()["segments"] if rec.clock.segments else []
    try:
        writer.write_yaml("clock.yaml", {
            "model": CLOCK_MODEL, "host_clock": "UNIX time (time.time()) of the recording host",
            "segments": list(prior_clock) + fits})
        if not isinstance(error, RobotLinkError):
            writer.event(time.time(), "end", rec.filt.segment,
                         f"{ended_by}; {rec.samples} samples; {rec.frames} frames")
    except OSError:
        pass       # a full disk: the lines written so far stay as they are
    writer.close()
    return fits
