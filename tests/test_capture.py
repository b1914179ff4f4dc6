"""Capture: the pure parts against synthetic ground truth, and the recorder driving the real ur_rtde
client against the simulated controller (a child process on its own 127.0.0.N:30004)."""

from __future__ import annotations

import errno
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.core import se3
from pipeline.capture.clock import ClockMapper, SampleFilter
from pipeline.capture.recorder import run_capture
from pipeline.capture.session import ROBOT_HEADER, DiskFullError, SessionWriter, read_robot_csv
from pipeline.capture.status import fraction_present, pose_diversity, safety_state
from pipeline.capture.triggers import StillDetector, Trigger
from pipeline.core.errors import InputError
from fixtures.rtde_sim import Fault, Script, SimProcess

ROOT = Path(__file__).resolve().parents[1]
UPTIME = 1000.0      # the simulated controller's clock reads UPTIME at clock_start + UPTIME


# ----------------------------------------------------------------------------- pure parts

def test_sample_filter_drops_duplicates_and_opens_a_segment_on_clock_restart():
    f = SampleFilter()
    assert f.accept(10.0) == (True, None)
    assert f.accept(10.0) == (False, "duplicate")
    assert f.accept(10.002) == (True, None)
    assert f.accept(0.5) == (True, "clock_restart") and f.segment == 1
    assert f.accept(0.502) == (True, None) and f.segment == 1


def test_clock_mapper_recovers_offset_and_drift_from_the_latency_envelope():
    rng = np.random.default_rng(7)
    offset, drift = 1.7e9 + 0.123456, 40e-6
    ts = 500.0 + np.arange(0, 30.0, 0.002)
    lat = rng.exponential(0.0004, ts.size) + 0.00005
    lat[(ts > 510) & (ts < 511.5)] += 0.030          # a window where every package was delayed
    recv = ts + offset + drift * (ts - ts[0]) + lat
    m = ClockMapper()
    for t, r in zip(ts, recv):
        m.add(0, t, r)
    mapped = np.array([m.host_from_controller(0, t) for t in ts[::97]])
    truth = ts[::97] + offset + drift * (ts[::97] - ts[0])
    assert np.max(np.abs(mapped - truth)) < 0.1e-3          # 0.1 ms
    fit = m.fit(0)
    assert abs(fit.drift - drift) < 3e-6 and fit.n_samples == ts.size
    assert 0.2 < fit.latency_median_ms < 0.5


def test_clock_mapper_is_usable_from_the_first_sample():
    m = ClockMapper()
    m.add(3, 100.0, 1.5e9 + 0.010)
    assert abs(m.host_from_controller(3, 100.5) - (1.5e9 + 0.510)) < 1e-6


def _script_samples(script, t0, t1, rate=500.0):
    ts = np.arange(round(t0 * rate), round(t1 * rate)) / rate
    return ts, [script.state_at(t) for t in ts]


def test_still_trigger_fires_once_per_rest_and_never_while_moving_or_stopped():
    script = Script(dwell_s=1.0, move_s=0.8, faults=(Fault("protective_stop", 5.5, 1.0),))
    trig, still = Trigger("still", still_s=0.5), StillDetector()
    takes = []
    for t, st in zip(*_script_samples(script, 0.0, 9.0, rate=100.0)):
        s_for = still.update(t, st.pose)
        if trig.decide(t, s_for, paused=st.safety != "normal"):
            takes.append(t)
    takes = np.array(takes)
    assert len(takes) >= 4
    for t in takes:
        st = script.state_at(t)
        assert st.speed == (0.0,) * 6 and st.safety == "normal"
        assert not (5.5 <= t < 6.5)
    # One take per rest: consecutive takes are at least one move apart.
    assert np.all(np.diff(takes) > script.move_s)


def test_still_detector_sees_an_accelerating_arm_by_its_reported_speed():
    """At the start of a move the pose is still within the tolerance, but the controller's speed
    already shows the motion: with the speed given, the rest ends at once."""
    still = StillDetector()
    pose = [0.4, 0.1, 0.3, 0.0, 3.1, 0.0]
    for k in range(100):
        rest = still.update(k * 0.01, pose, [0.0] * 6)
    assert rest == pytest.approx(0.99)
    creeping = [0.4 + 1e-5, 0.1, 0.3, 0.0, 3.1, 0.0]   # 0.01 mm: inside the position tolerance
    assert still.update(1.0, creeping) == pytest.approx(1.0)                    # pose alone: rest
    assert still.update(1.01, creeping, [0.004, 0, 0, 0, 0, 0]) == 0.0          # speed: moving
    assert still.update(1.02, creeping, [0, 0, 0, 0, 0, 0.05]) == 0.0           # ~2.9 deg/s


def test_interval_and_key_triggers():
    trig = Trigger("interval", interval_s=0.5)
    times = [t for t in np.arange(0, 3, 0.01) if trig.decide(t, 0.0, paused=1.0 <= t < 1.6)]
    assert all(not (1.0 <= t < 1.6) for t in times)
    assert np.all(np.diff(times) >= 0.5 - 1e-9) and len(times) >= 4
    k = Trigger("key")
    assert not k.decide(0.0, 0.0, False)
    k.key()
    assert not k.decide(0.1, 0.0, True)          # paused keeps the press pending
    assert k.decide(0.2, 0.0, False) and not k.decide(0.3, 0.0, False)
    with pytest.raises(InputError):
        Trigger("sometimes")


def test_pose_diversity_points_at_the_missing_rotation_axis():
    T0 = se3.T_from_ur_pose(np.array([0.4, 0.0, 0.4, 3.0, 0.0, 0.0]))
    one_axis = np.array([T0 @ se3.make_T(se3.so3_exp([0, 0, a]), [0.01 * a, 0, 0])
                         for a in np.radians([0, 20, 40, 60])])
    d = pose_diversity(one_axis)
    assert d["n"] == 4 and abs(d["rot_span_deg"] - 60) < 1e-6
    assert "share one axis" in d["suggestion"] and "tool z" not in d["suggestion"]
    rng = np.random.default_rng(3)
    varied = np.array([T0 @ se3.make_T(se3.so3_exp(rng.normal(0, 0.4, 3)), rng.normal(0, 0.05, 3))
                       for _ in range(12)])
    d = pose_diversity(varied)
    assert d["suggestion"] == "enough poses for a calibration"
    assert min(d["axis_strength_deg"]) > 5
    assert "first" in pose_diversity(np.zeros((0, 4, 4)))["suggestion"]


def test_status_line_names_the_figures():
    from pipeline.capture.status import CaptureStatus, format_status
    d = {"rot_span_deg": 42.0, "trans_span_mm": 120.0, "suggestion": "tilt about the tool x axis"}
    line = format_status(CaptureStatus(3.0, 1500, 4, "ok", "normal", 500.0, 0.4, d, 0))
    for part in ("1500", "frames   4", "500 Hz", "42.0 deg", "120 mm", "tilt about the tool x axis"):
        assert part in line


def test_safety_state_and_fraction_present():
    assert safety_state(1) == "normal"
    assert safety_state((1 << 2) | (1 << 10)) == "protective_stop"
    assert safety_state((1 << 6) | (1 << 7)) == "emergency_stop"
    assert fraction_present([1.0, 1.002, 1.006, 1.008], 500.0) == pytest.approx(0.8)


def test_session_config_names_only_what_was_given():
    from pipeline.capture.session import session_config
    from pipeline.core.setup import Setup
    bare = session_config(None, "eye-to-hand")
    assert bare == {"setup": "eye-to-hand", "images": "images/",
                    "robot_poses": {"path": "robot.csv", "time_column": "host_time"},
                    "image_times": "images.csv", "pair_by": "time"}
    full = session_config("board.yaml", Setup.EYE_IN_HAND, "camera.yaml", "kronecker")
    assert full["setup"] == "eye-in-hand" and type(full["setup"]) is str
    assert (full["board"], full["camera"], full["method"]) == ("board.yaml", "camera.yaml", "kronecker")
    with pytest.raises(InputError, match="setup"):
        session_config(None, "eye-on-hand")


def test_session_config_file_is_a_calibration_config(tmp_path):
    """What capture writes loads as a calibration config, with the paths inside the session."""
    from pipeline.run.config import load_config
    w = SessionWriter(tmp_path / "s")
    w.write_yaml("board.yaml", {"type": "charuco", "dictionary": "DICT_5X5_100", "squares_x": 5,
                                "squares_y": 7, "square_length_m": 0.03, "marker_length_m": 0.022})
    w.write_config("board.yaml", "eye-in-hand")
    w.close()
    cfg = load_config(tmp_path / "s" / "config.yaml")
    assert cfg.setup == "eye-in-hand" and cfg.pair_by == "time" and cfg.method is None
    assert cfg.images == tmp_path / "s" / "images" and cfg.board == tmp_path / "s" / "board.yaml"
    assert cfg.robot_poses.path == tmp_path / "s" / "robot.csv"
    assert cfg.robot_poses.time_column == "host_time"
    assert cfg.image_times == tmp_path / "s" / "images.csv" and cfg.camera is None


class _FullAfter:
    """An opener whose robot.csv accepts `n` lines, then fails like a full disk (mid-line)."""

    def __init__(self, n: int):
        self.n = n

    def __call__(self, path, mode, **kw):
        fh = open(path, mode, **kw)
        if Path(path).name != "robot.csv":
            return fh
        budget = self

        class F:
            def write(self, text):
                if budget.n <= 0:
                    fh.write(text[: len(text) // 2])     # a short write, then the error
                    fh.flush()
                    raise OSError(errno.ENOSPC, "No space left on device")
                budget.n -= 1
                return fh.write(text)

            def __getattr__(self, name):
                return getattr(fh, name)
        return F()


def test_full_disk_keeps_earlier_lines_and_resume_repairs_the_cut_line(tmp_path):
    w = SessionWriter(tmp_path / "s", opener=_FullAfter(4))      # header + 3 lines
    for k in range(3):
        w.robot_row(1.0 + k * 0.002, 5.0 + k, [0.1] * 6, [0.0] * 6, 1, False, 5.0 + k, 0)
    with pytest.raises(DiskFullError):
        w.robot_row(1.006, 8.0, [0.1] * 6, [0.0] * 6, 1, False, 8.0, 0)
    w.close()
    text = (tmp_path / "s" / "robot.csv").read_text()
    lines = text.split("\n")
    assert lines[0].split(",") == ROBOT_HEADER and len(lines) == 5 and lines[4] != ""   # cut line
    with pytest.raises(InputError, match="--resume"):
        SessionWriter(tmp_path / "s")
    w2 = SessionWriter(tmp_path / "s", resume=True)
    assert w2.resume_info["lines_before"] == 3 and w2.last_segment == 0
    w2.robot_row(2.0, 9.0, [0.2] * 6, [0.0] * 6, 1, False, 9.0, 1)
    w2.close()
    d = read_robot_csv(tmp_path / "s" / "robot.csv")
    assert list(d["timestamp"]) == [1.0, 1.002, 1.004, 2.0] and list(d["segment"]) == [0, 0, 0, 1]
    assert (tmp_path / "s" / "robot.csv").read_text().startswith("\n".join(lines[:4]) + "\n")


# ----------------------------------------------------------------------------- against the simulator

def _images(folder: Path, n: int):
    import cv2
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        img = np.zeros((60, 80, 3), np.uint8)
        cv2.circle(img, (10 + 6 * i, 30), 8, (255, 255, 255), -1)
        cv2.imwrite(str(folder / f"img_{i:03d}.png"), img)
    return str(folder / "img_%03d.png")


def _script_file(tmp_path, **kw) -> Path:
    """A script whose motion (and faults) start relative to the controller time UPTIME."""
    faults = [dict(kind=k, at_s=UPTIME + a, duration_s=d) for k, a, d in kw.pop("faults", [])]
    data = {"dwell_s": kw.get("dwell_s", 0.6), "move_s": kw.get("move_s", 0.5),
            "start_s": UPTIME, "faults": faults}
    p = tmp_path / "script.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


class _Capture:
    """run_capture in a thread (the RTDE client lives in a child process, so the GIL is free)."""

    def __init__(self, **kw):
        self.kw, self.stop, self.result, self.error = kw, threading.Event(), None, None
        self.th = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        try:
            self.result = run_capture(stop_event=self.stop, **self.kw)
        except BaseException as exc:   # noqa: BLE001
            self.error = exc

    def __enter__(self):
        self.th.start()
        return self

    def wait_rows(self, path: Path, n: int, timeout_s: float = 10.0):
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            if path.exists() and path.read_text().count("\n") > n:
                return
            if self.error:
                raise self.error
            time.sleep(0.05)
        raise AssertionError(f"fewer than {n} rows in {path}")

    def __exit__(self, *exc):
        self.stop.set()
        self.th.join(timeout=15)
        assert not self.th.is_alive()


def _events(session: Path) -> list[list[str]]:
    return [line.split(",", 3) for line in (session / "events.csv").read_text().splitlines()[1:]]


def _check_rows_follow_script(d: dict, script: Script):
    ts = d["timestamp"]
    assert np.all(np.diff(ts) > 0), "timestamps strictly increasing, no duplicates"
    for i in range(0, len(ts), max(1, len(ts) // 300)):
        st = script.state_at(ts[i])
        pose = [d[f"actual_TCP_pose_{j}"][i] for j in range(6)]
        speed = [d[f"actual_TCP_speed_{j}"][i] for j in range(6)]
        assert np.allclose(pose, st.pose, atol=1e-12) and np.allclose(speed, st.speed, atol=1e-12)
        assert d["safety_status_bits"][i] == st.safety_status_bits


@pytest.mark.realtime
def test_recording_follows_the_script_and_still_frames_are_at_rest(tmp_path):
    clock_start = time.time() - UPTIME
    script_path = _script_file(tmp_path)
    script = Script.load(str(script_path))
    pattern = _images(tmp_path / "cam", 20)
    board = tmp_path / "board.yaml"
    board.write_text("type: charuco\ndictionary: DICT_5X5_100\nsquares_x: 5\nsquares_y: 7\n"
                     "square_length_m: 0.03\nmarker_length_m: 0.022\n")
    with SimProcess("127.0.0.31", script=str(script_path), clock_start=clock_start):
        s = run_capture("127.0.0.31", pattern, tmp_path / "sess", trigger="still", still_s=0.25,
                        duration_s=3.0, board=board)
    sess = tmp_path / "sess"
    d = read_robot_csv(sess / "robot.csv")
    _check_rows_follow_script(d, script)
    assert s.samples == len(d["timestamp"]) and s.rate_hz == pytest.approx(500.0)
    frac = fraction_present(d["timestamp"], 500.0)
    assert frac >= 0.90, frac             # 95 % is asserted over 10 s in the slow test
    # host_time: the controller clock mapped onto the receive times' lower envelope.
    lag = d["recv_time"] - d["host_time"]
    assert lag.min() >= -1e-6                      # never later than the first sight of a sample
    assert np.all(np.diff(d["host_time"]) > 0)
    # The map is the simulator's clock: host = clock_start + timestamp, up to the minimum latency.
    assert np.all(np.abs(d["host_time"] - d["timestamp"] - clock_start) < 0.05)
    # Frames were taken at rest: the robot pose at each frame's host time is a dwell pose.
    imgs = [line.split(",") for line in (sess / "images.csv").read_text().splitlines()[1:]]
    assert 2 <= len(imgs) == s.frames
    for name, ht in imgs:
        assert (sess / "images" / name).is_file()
        i = int(np.argmin(np.abs(d["host_time"] - float(ht))))
        # at rest as the still detector defines it: below 1 mm/s and 0.5 deg/s (a grab that
        # coincides with the first millisecond of a move is within that; one later is skipped)
        v = np.asarray(script.state_at(d["timestamp"][i]).speed)
        assert np.linalg.norm(v[:3]) <= 1e-3 and np.degrees(np.linalg.norm(v[3:])) <= 0.5
    cfg = yaml.safe_load((sess / "config.yaml").read_text())
    assert cfg["robot_poses"] == {"path": "robot.csv", "time_column": "host_time"}
    assert cfg["image_times"] == "images.csv" and cfg["pair_by"] == "time"
    assert cfg["board"] == "board.yaml" and (sess / "board.yaml").is_file()
    assert "method" not in cfg and "camera" not in cfg     # none named: calibrate's defaults
    clock = yaml.safe_load((sess / "clock.yaml").read_text())
    seg = clock["segments"][0]
    assert abs(seg["offset_s"] - clock_start) < 0.005


def test_watched_folder_frames_are_copied_with_their_times(tmp_path):
    import cv2
    drop = tmp_path / "drop"
    drop.mkdir()
    cv2.imwrite(str(drop / "old.png"), np.zeros((8, 8, 3), np.uint8))     # present before: not taken
    with SimProcess("127.0.0.32"):
        with _Capture(robot="127.0.0.32", camera=str(drop), out_dir=tmp_path / "sess") as cap:
            cap.wait_rows(tmp_path / "sess" / "robot.csv", 50)
            for i in range(3):
                cv2.imwrite(str(drop / f"shot_{i}.png"), np.full((8, 8, 3), 40 * i, np.uint8))
                time.sleep(0.3)
            time.sleep(0.6)
    names = [line.split(",")[0] for line in (tmp_path / "sess" / "images.csv").read_text().splitlines()[1:]]
    assert names == ["shot_0.png", "shot_1.png", "shot_2.png"]
    assert all((tmp_path / "sess" / "images" / n).is_file() for n in names)


def test_kill_and_restart_of_the_controller_is_survived(tmp_path):
    clock_start = time.time() - UPTIME
    sess = tmp_path / "sess"
    robot_csv = sess / "robot.csv"
    sim = SimProcess("127.0.0.33", clock_start=clock_start).start()
    try:
        with _Capture(robot="127.0.0.33", camera=None, out_dir=sess) as cap:
            cap.wait_rows(robot_csv, 300)
            sim.kill()
            time.sleep(0.8)
            before = robot_csv.read_bytes()
            sim = SimProcess("127.0.0.33", clock_start=clock_start).start()
            restarted = sim.started_at
            cap.wait_rows(robot_csv, before.count(b"\n") + 300)
    finally:
        sim.kill()
    after = robot_csv.read_bytes()
    assert after.startswith(before) and before.endswith(b"\n")     # nothing earlier lost or altered
    d = read_robot_csv(robot_csv)
    assert np.all(np.diff(d["timestamp"]) > 0)
    new = d["segment"] > d["segment"][0]
    assert new.any() and not new[: before.count(b"\n") - 1].any()
    delay = d["recv_time"][new][0] - restarted
    print(f"recording resumed {delay:.3f} s after the controller restart")
    assert delay < 2.0, delay
    kinds = [e[1] for e in _events(sess)]
    assert "link_lost" in kinds and "reconnected" in kinds and "resumed" in kinds
    _check_rows_follow_script(d, Script())
    assert len(cap.result.gaps) == 1 and cap.result.gaps[0]["kind"] == "link"


@pytest.mark.realtime
def test_stall_and_protective_stop_are_detected_and_pause_captures(tmp_path):
    clock_start = time.time() - UPTIME
    # Controller times relative to UPTIME: a 2.8 s stall (the client gives up after ~2.5 s, so the
    # link is lost and re-made inside the stall), then a 1 s protective stop.
    st0, st1, ps0, ps1 = 1.2, 4.0, 4.6, 5.6
    script_path = _script_file(tmp_path, faults=[("stall", st0, st1 - st0),
                                                 ("protective_stop", ps0, ps1 - ps0)])
    script = Script.load(str(script_path))
    pattern = _images(tmp_path / "cam", 200)
    with SimProcess("127.0.0.34", script=str(script_path), clock_start=clock_start):
        s = run_capture("127.0.0.34", pattern, tmp_path / "sess", trigger="interval", interval_s=0.1,
                        duration_s=6.2)
    sess = tmp_path / "sess"
    d = read_robot_csv(sess / "robot.csv")
    ts = d["timestamp"]
    _check_rows_follow_script(d, script)
    assert np.all(np.diff(ts) > 0)
    assert not np.any((ts > UPTIME + st0 + 0.002) & (ts < UPTIME + st1))       # nothing sent
    stopped = (ts >= UPTIME + ps0) & (ts < UPTIME + ps1)
    assert np.all(d["stopped"][stopped] == 1) and np.all(d["stopped"][~stopped] == 0)
    assert stopped.sum() > 300
    ev = _events(sess)
    kinds = [e[1] for e in ev]
    order = [kinds.index(k) for k in ("stall", "link_lost", "reconnected", "resumed")]
    assert order == sorted(order)
    assert any(e[1] == "safety" and "protective_stop" in e[3] for e in ev)
    assert s.stalls == 1 and s.safety_stops == 1 and s.segments == 2
    (gap,) = s.gaps
    assert gap["kind"] == "stall+link" and st1 - st0 - 0.3 < gap["gap_s"] < st1 - st0 + 0.6
    # No frame while stopped or stalled (host times of the stop, mapped from controller times).
    t_img = np.array([float(line.split(",")[1]) for line in
                      (sess / "images.csv").read_text().splitlines()[1:]])
    assert len(t_img) >= 10
    for a, b in ((st0 + 0.3, st1 - 0.05), (ps0 + 0.05, ps1 - 0.05)):
        assert not np.any((t_img > clock_start + UPTIME + a) & (t_img < clock_start + UPTIME + b))


def _handeye(*args, timeout=30, **kw):
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "cli.main", *args], capture_output=True, text=True,
                       timeout=timeout, cwd=ROOT, **kw)
    return p, time.monotonic() - t0


def test_unreachable_host_fails_fast_with_exit_2(tmp_path):
    p, dt = _handeye("capture", "--robot", "127.0.0.250", "-o", str(tmp_path / "s"))
    assert p.returncode == 2 and dt < 10, (p.stderr, dt)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "127.0.0.250" in lines[0] and "Traceback" not in p.stderr
    assert not (tmp_path / "s" / "robot.csv").exists()


def test_silent_listener_fails_within_the_connect_timeout(tmp_path, capsys):
    from cli.main import main
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.35", 30004))
    srv.listen(4)               # the kernel accepts; nobody ever answers
    try:
        t0 = time.monotonic()
        code = main(["capture", "--robot", "127.0.0.35", "-o", str(tmp_path / "s"),
                     "--connect-timeout-s", "2.5", "--quiet"])
        assert time.monotonic() - t0 < 8
    finally:
        srv.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "does not reply" in err[0], err
    assert not (tmp_path / "s").exists()


def test_ctrl_c_ends_cleanly_and_resume_appends(tmp_path):
    sess = tmp_path / "sess"
    with SimProcess("127.0.0.36"):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.Popen([sys.executable, "-m", "cli.main", "capture", "--robot", "127.0.0.36",
                                 "-o", str(sess), "--quiet"], cwd=ROOT, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 10
        while time.time() < deadline and not (sess / "robot.csv").exists():
            time.sleep(0.05)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert "ended by ctrl-c" in out
        first = (sess / "robot.csv").read_bytes()
        assert first.endswith(b"\n") and first.count(b"\n") > 200
        assert (sess / "clock.yaml").is_file() and _events(sess)[-1][1] == "end"
        p, _ = _handeye("capture", "--robot", "127.0.0.36", "-o", str(sess), "--duration-s", "0.5")
        assert p.returncode == 2 and "--resume" in p.stderr
        p, _ = _handeye("capture", "--robot", "127.0.0.36", "-o", str(sess), "--duration-s", "0.7",
                        "--resume", "--quiet")
        assert p.returncode == 0, p.stderr
    second = (sess / "robot.csv").read_bytes()
    assert second.startswith(first) and second.count(b"timestamp") == 1
    d = read_robot_csv(sess / "robot.csv")
    n1 = first.count(b"\n") - 1
    assert np.all(d["segment"][:n1] == 0) and np.all(d["segment"][n1:] == 1)
    assert len(yaml.safe_load((sess / "clock.yaml").read_text())["segments"]) == 2
    assert [e[1] for e in _events(sess)].count("resume") == 1


@pytest.mark.realtime
def test_cb3_controller_records_at_125_hz(tmp_path):
    with SimProcess("127.0.0.37", version="cb3"):
        # 2 s: a 1 s window at 125 Hz moves by 8 % with each missed burst of 2-5 packages
        s = run_capture("127.0.0.37", None, tmp_path / "s", duration_s=2.0)
    d = read_robot_csv(tmp_path / "s" / "robot.csv")
    assert np.median(np.diff(d["timestamp"])) == pytest.approx(0.008)
    assert s.rate_hz == pytest.approx(125.0) and s.fraction_present > 0.9


def test_full_disk_during_capture_is_one_clear_error(tmp_path):
    with SimProcess("127.0.0.38"):
        with pytest.raises(InputError, match="disk full") as ei:
            run_capture("127.0.0.38", None, tmp_path / "s", duration_s=5.0, opener=_FullAfter(101))
    assert "100 robot lines" in str(ei.value)
    text = (tmp_path / "s" / "robot.csv").read_text().split("\n")
    d = np.array([line.split(",") for line in text[1:101]], dtype=float)
    assert np.all(np.diff(d[:, 0]) > 0)


@pytest.mark.realtime
def test_ten_seconds_at_500_hz(tmp_path):
    clock_start = time.time() - UPTIME
    with SimProcess("127.0.0.39", clock_start=clock_start):
        s = run_capture("127.0.0.39", None, tmp_path / "s", duration_s=10.0)
    d = read_robot_csv(tmp_path / "s" / "robot.csv")
    ts = d["timestamp"]
    assert np.all(np.diff(ts) > 0) and len(np.unique(ts)) == len(ts)
    frac = fraction_present(ts, 500.0)
    print(f"fraction of controller timestamps present at 500 Hz over 10 s: {frac:.4f}")
    assert frac >= 0.95, frac
    assert ts[-1] - ts[0] > 9.5 and s.fraction_present == pytest.approx(frac)
    _check_rows_follow_script(d, Script())


def _tour(tmp_path, sp, dwell_s=0.6, move_s=0.3, lead_s=1.2) -> Path:
    """A script visiting the simulated data set's robot poses in order, after resting `lead_s` at
    the first one."""
    data = {"waypoints": [list(map(float, se3.ur_pose_from_T(T))) for T in sp.T_base_tcp],
            "dwell_s": dwell_s, "move_s": move_s, "start_s": UPTIME + lead_s, "loop": False}
    p = tmp_path / "tour.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def _nearest_waypoint(T_base_tcp: np.ndarray, waypoints: np.ndarray):
    """(index of the nearest stop, its distance) per pose, by the 4x4 entries."""
    diff = (waypoints[None] - T_base_tcp[:, None]).reshape(len(T_base_tcp), len(waypoints), -1)
    d = np.linalg.norm(diff, axis=2)
    return np.argmin(d, axis=1), np.min(d, axis=1)


@pytest.mark.realtime
def test_capture_then_solve_from_poses_recovers_T_tcp_cam(tmp_path):
    """Poses only: the robot poses recorded at the frames' host times, with the simulated camera
    poses of those stops, give back the simulated T_tcp_cam."""
    from pipeline.solve.motions import solve_poses
    from pipeline.associate.pairing import interpolate_poses
    from pipeline.poses.readers import read_poses
    from pipeline.sim.simulate import simulate_poses
    sp = simulate_poses(seed=4, n=6)
    clock_start = time.time() - UPTIME
    script = _tour(tmp_path, sp, dwell_s=0.5, lead_s=0.8)
    with SimProcess("127.0.0.40", script=str(script), clock_start=clock_start):
        s = run_capture("127.0.0.40", _images(tmp_path / "cam", 12), tmp_path / "sess",
                        trigger="still", still_s=0.2, duration_s=0.8 + 6 * 0.8)
    sess = tmp_path / "sess"
    robot = read_poses(sess / "robot.csv", kind="robot", time_column="host_time")
    t_img = np.array([float(line.split(",")[1]) for line in
                      (sess / "images.csv").read_text().splitlines()[1:]])
    T_base_tcp = interpolate_poses(robot, t_img).T
    # Every frame was taken at rest: the recorded pose there is one of the tour's stops, exactly.
    idx, dist = _nearest_waypoint(T_base_tcp, sp.T_base_tcp)
    assert np.all(dist < 1e-9) and len(set(idx)) == len(idx) >= 4 and s.frames == len(idx)
    # Kronecker: exact on exact data (the new mean carries its documented translation bias).
    sol = solve_poses(T_base_tcp, sp.T_cam_board[idx], "eye-in-hand", method="kronecker", others=False)
    assert se3.rotation_error_deg(sp.X, sol.X) < 1e-6
    assert se3.translation_error_mm(sp.X, sol.X) < 1e-5


class _CameraProgram(threading.Thread):
    """Another program's camera: while the simulated arm rests at stop i, it writes image i into
    the watched folder (atomically, by rename), as a trigger-by-robot-state program would."""

    def __init__(self, folder: Path, images: list, script: Script, clock_start: float):
        super().__init__(daemon=True)
        self.folder, self.images, self.script, self.clock_start = folder, images, script, clock_start
        self.stop, self.shot = threading.Event(), set()

    def run(self):
        import cv2
        while not self.stop.is_set():
            m, safety = self.script.motion_time(time.time() - self.clock_start)
            i, tau = int(max(m, 0.0) // self.script.period_s), max(m, 0.0) % self.script.period_s
            if m < 0:
                i, tau = 0, 0.2
            if i < len(self.images) and i not in self.shot and 0.1 <= tau <= self.script.dwell_s - 0.2:
                # Written under a hidden name, then renamed: no half-written file is ever taken.
                tmp = self.folder / f".shot_{i:03d}.tmp"
                cv2.imwrite(str(tmp) + ".png", self.images[i])
                os.replace(str(tmp) + ".png", self.folder / f"shot_{i:03d}.png")
                self.shot.add(i)
            time.sleep(0.02)


@pytest.mark.slow
def test_capture_then_calibrate_with_rendered_frames(tmp_path):
    """A full run: rendered frames from a watched folder as the camera, the simulated tour as the
    robot, then `handeye calibrate SESSION` recovers T_tcp_cam within 1 mm and 0.1 deg."""
    from pipeline.images.intrinsics import write_camera
    from pipeline.sim.simulate import DEFAULT_BOARD, default_camera, render_views, simulate_poses
    n = 10
    cam = default_camera()
    sp = simulate_poses(seed=11, n=n, camera=cam)
    images = list(render_views(sp.T_cam_board, DEFAULT_BOARD, cam, np.random.default_rng(11),
                               supersample=2))
    board = tmp_path / "board.yaml"
    board.write_text(yaml.safe_dump(DEFAULT_BOARD))
    write_camera(tmp_path / "camera.yaml", cam)
    drop = tmp_path / "drop"
    drop.mkdir()
    clock_start = time.time() - UPTIME
    script_path = _tour(tmp_path, sp, lead_s=1.5)
    sess = tmp_path / "sess"
    with SimProcess("127.0.0.43", script=str(script_path), clock_start=clock_start):
        with _Capture(robot="127.0.0.43", camera=str(drop), out_dir=sess, board=board,
                      intrinsics=tmp_path / "camera.yaml") as cap:
            cap.wait_rows(sess / "robot.csv", 20)
            prog = _CameraProgram(drop, images, Script.load(str(script_path)), clock_start)
            prog.start()
            deadline = time.time() + 1.5 + n * 0.9 + 5
            while time.time() < deadline and len(prog.shot) < n and not cap.error:
                time.sleep(0.1)
            time.sleep(0.5)     # the folder source takes a file once it has settled
            prog.stop.set()
    assert len(prog.shot) >= 8
    p, _ = _handeye("calibrate", str(sess), "-o", str(tmp_path / "out"), "--method", "kronecker",
                    "--bootstrap", "0", "--no-report", timeout=170)
    assert p.returncode == 0, p.stderr[-2000:]
    res = yaml.safe_load((tmp_path / "out" / "handeye.yaml").read_text())
    X = np.array(res["transform"]["matrix"])
    rot, trans = float(se3.rotation_error_deg(sp.X, X)), float(se3.translation_error_mm(sp.X, X))
    print(f"capture-then-calibrate ({len(prog.shot)} frames): {rot:.4f} deg, {trans:.3f} mm")
    assert rot < 0.1 and trans < 1.0


def test_a_reconnect_stuck_on_a_silent_server_is_replaced_by_a_fresh_worker(tmp_path):
    """After the controller dies, its address is taken by a server that accepts and never answers
    (reconnect() then blocks holding the GIL): the watchdog replaces the worker until a real
    controller is back."""
    clock_start = time.time() - UPTIME
    sess = tmp_path / "sess"
    sim = SimProcess("127.0.0.44", clock_start=clock_start).start()
    try:
        with _Capture(robot="127.0.0.44", camera=None, out_dir=sess, hang_s=1.0) as cap:
            cap.wait_rows(sess / "robot.csv", 200)
            sim.kill()
            srv = socket.socket()
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind(("127.0.0.44", 30004))
            srv.listen(8)
            deadline = time.time() + 10
            while time.time() < deadline and "link_hung" not in [e[1] for e in _events(sess)]:
                time.sleep(0.1)
            srv.close()
            n_before = (sess / "robot.csv").read_text().count("\n")
            sim = SimProcess("127.0.0.44", clock_start=clock_start).start()
            cap.wait_rows(sess / "robot.csv", n_before + 200)
    finally:
        sim.kill()
    kinds = [e[1] for e in _events(sess)]
    assert "link_hung" in kinds and kinds.index("link_lost") < kinds.index("link_hung")
    assert kinds[kinds.index("link_hung"):].count("reconnected") >= 1
    d = read_robot_csv(sess / "robot.csv")
    assert np.all(np.diff(d["timestamp"]) > 0)
    _check_rows_follow_script(d, Script())


def test_bad_inputs_fail_before_connecting(tmp_path):
    with pytest.raises(InputError, match="camera source"):
        run_capture("127.0.0.250", str(tmp_path / "none_%03d.png"), tmp_path / "s")
    with pytest.raises(InputError, match="board file"):
        run_capture("127.0.0.250", None, tmp_path / "s", board=tmp_path / "nope.yaml")
    with pytest.raises(InputError, match="trigger"):
        run_capture("127.0.0.250", None, tmp_path / "s", trigger="sometimes")
    assert not (tmp_path / "s").exists()
