"""The guided capture (`handeye capture --plan`): plan a pose, drive the arm there, rest, take the
frame, re-solve, pick the next pose; stop when the verdict is good, at --poses, or when the plan
runs out, and say why.

Frames and units as in pipeline.capture.planner (T_base_tcp, T_cam_board, X, metres, radians).
The session folder is the one `handeye capture` writes (pipeline.capture.session: robot.csv with
every controller sample, images/, events.csv, clock.yaml, config.yaml), plus `plan.yaml`: the
start pose, the limits, each sample taken (image, pose, board pose) and why each move was made,
rewritten atomically after every sample, so `--resume` continues the plan where it stopped.

Safety, in the order the loop checks it on every robot message: Ctrl-C / SIGTERM, a protective or
emergency stop, a lost or stalled link each make the loop send the stop program
(pipeline.capture.motion.drive.Driver.stop: `stopl`) if a move was under way, then write the
session's end event (the recorder's close). A pose is sent only after the planner's and the
driver's checks (workspace box, tilt, reach, no joint flip), with the move time bounding speed and
acceleration; without `auto`, each move is shown and must be confirmed.

Every time comes from an injected `clock` and the RTDE link from an injected `transport`, and the
program text goes to an injected script port: tests run the whole loop in lock-step with the
simulated controller (fixtures/rtde_sim.py), which renders the board for each reached pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.capture.clock import SYSTEM_CLOCK
from pipeline.capture.link import RobotLink
from pipeline.capture.motion.drive import Driver, MoveRefused, ScriptPort, plan_move
from pipeline.capture.planner import Limits, Planner
from pipeline.capture.recorder import (Recorder, StopRequest, begin_session, close_session,
                                       open_session, read_board_file, restore_signals,
                                       stop_on_signals)
from pipeline.capture.triggers import Trigger
from pipeline.core import se3
from pipeline.core.errors import InputError, RobotLinkError
from pipeline.core.fileio import dump_yaml, read_yaml, write_text_atomic
from pipeline.core.setup import Setup

ARRIVE_M = 1e-3               # at the target: within 1 mm ...
ARRIVE_DEG = 0.1              # ... and 0.1 deg
FRAME_TIMEOUT_S = 6.0         # after the rest, the camera must deliver within this
MOVE_SLACK_S = 5.0            # a move not there by its time plus this has failed
PLAN_FILE = "plan.yaml"


@dataclass(frozen=True)
class GuidedSummary:
    session: str
    samples: int              # views used by the planner (board found), this run and before
    frames: int               # frames written by this run
    moves: int                # moves sent by this run
    ended_by: str             # verdict-good | poses | plan-exhausted | declined | ctrl-c | sigterm |
                              # protective_stop | emergency_stop | link-lost | error
    why: str
    verdict: dict | None


def _detect(image_path: Path, board_spec, camera):
    import cv2

    from pipeline.images.board_pose import estimate_board_pose
    from pipeline.images.detect import detect_image
    img = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    bp = estimate_board_pose(detect_image(img, board_spec, image_path.name), camera, board=board_spec)
    return np.asarray(bp.T_cam_board, float) if bp.ok else None


class _Loop:
    """The loop's state: link, recorder, driver, planner, the session's plan file."""

    def __init__(self, rec: Recorder, link: RobotLink, driver: Driver, source, stop: StopRequest,
                 still_s: float, board_spec, camera, say, clock):
        self.rec, self.link, self.driver, self.source, self.stop = rec, link, driver, source, stop
        self.still_s, self.board_spec, self.camera, self.say, self.clock = \
            still_s, board_spec, camera, say, clock
        self.planner: Planner | None = None
        self.plan_doc: dict = {}
        self.moves = 0
        self.verdict_doc: dict | None = None

    # --- the robot stream and the stops
    def pump(self, timeout_s: float = 0.005) -> str | None:
        """Read the link; the reason to end now (a stop request or a safety state), or None."""
        for msg in self.link.poll(timeout_s=timeout_s):
            self.rec.on_message(msg)
        self.rec.check_stall()
        why = self.stop()
        if why:
            return why
        if self.rec.safety != "normal":
            return self.rec.safety
        if self.rec.link_state in ("lost", "stalled"):
            return "link-lost"
        return None

    def T_now(self) -> np.ndarray:
        return se3.T_from_ur_pose(np.asarray(self.rec.last_pose, float))

    def wait_first_pose(self, timeout_s: float = 5.0) -> str | None:
        end = self.clock.monotonic() + timeout_s
        while self.rec.last_pose is None:
            why = self.pump()
            if why:
                return why
            if self.clock.monotonic() > end:
                return "link-lost"
        return None

    def arrive(self, T_target, t_move_s: float) -> str | None:
        """Until the arm rests at the target for still_s; the reason to end otherwise."""
        end = self.clock.monotonic() + t_move_s + MOVE_SLACK_S + self.still_s
        while True:
            why = self.pump()
            if why:
                return why
            T = self.T_now()
            there = np.linalg.norm(T[:3, 3] - T_target[:3, 3]) <= ARRIVE_M and \
                np.degrees(np.linalg.norm(se3.so3_log(T[:3, :3].T @ T_target[:3, :3]))) <= ARRIVE_DEG
            if there and self.rec.still_for >= self.still_s:
                self.driver.moving = False
                return None
            if self.clock.monotonic() > end:
                return "move-failed"

    def frame(self) -> tuple[str | None, object]:
        """(reason to end or None, the Frame taken at rest or None on a timeout)."""
        # The rest began still_for ago (the loop may have noticed late): any frame since is at rest.
        rest_host = self.clock.time() - self.rec.still_for
        end = self.clock.monotonic() + FRAME_TIMEOUT_S
        trig = Trigger("still", still_s=self.still_s)
        while self.clock.monotonic() < end:
            why = self.pump()
            if why:
                return why, None
            if getattr(self.source, "triggered_externally", False):
                for fr in self.source.new_files():
                    if fr.host_time >= rest_host:
                        return None, fr
            elif trig.decide(self.clock.time(), self.rec.still_for, False):
                fr = self.source.take()          # a live source's newest frame: grabbed at rest?
                if fr is not None and fr.host_time >= rest_host:
                    return None, fr
                trig.armed = True
        return None, None

    # --- the plan
    def start_plan(self, prior: dict | None, setup: Setup, limits: Limits, max_poses: int):
        """The planner from the start pose (the present one, or plan.yaml's on --resume, with the
        views taken so far); refuses a start outside the workspace box."""
        ws = limits.workspace
        if prior is None:
            T_start = self.T_now()
            self.plan_doc = {
                "setup": setup.value,
                "start_T_base_tcp_ur": [float(v) for v in se3.ur_pose_from_T(T_start)],
                "limits": {"max_speed_m_s": limits.max_speed_m_s,
                           "max_rot_speed_rad_s": limits.max_rot_speed_rad_s,
                           "max_accel_m_s2": limits.max_accel_m_s2,
                           "max_tilt_deg": limits.max_tilt_deg, "arm": limits.arm.name,
                           "workspace": {"min": list(ws.min_m), "max": list(ws.max_m)}},
                "samples": []}
        else:
            self.plan_doc = prior
            T_start = se3.T_from_ur_pose(np.asarray(prior["start_T_base_tcp_ur"], float))
        for name, T in (("start", T_start), ("present", self.T_now())):
            if not ws.contains(T[:3, 3]):
                raise InputError(f"the {name} pose {np.round(T[:3, 3], 4).tolist()} m is outside the "
                                 "workspace box: jog the arm into it first", field="--workspace")
        self.planner = Planner(setup, self.camera, self.board_spec.size_m, limits, T_start,
                               max_poses=max_poses)
        for smp in self.plan_doc.get("samples", []):
            T_smp = se3.T_from_ur_pose(np.asarray(smp["T_base_tcp_ur"]))
            if smp.get("T_cam_board") is not None:
                self.planner.add(T_smp, np.asarray(smp["T_cam_board"], float))
            else:
                self.planner.miss(T_smp)
        if prior is not None:
            done = len(self.planner.probes) - int(prior.get("probes_left", 0))
            self.planner.probes = self.planner.probes[done:]
            self.planner.at(self.T_now())

    def first_view(self, auto: bool, confirm):
        """The view at the start pose, after a move to where the arm is: the controller runs a
        program and nothing moves (a camera triggered by the robot program, as the simulator's,
        shoots after it)."""
        self.say("first view at the start pose")
        T_here = self.T_now()
        if not auto and not confirm("first view: a program that stays at the present pose "
                                    "(nothing moves)"):
            raise _End("declined", "the operator declined the first program")
        self._stop_if_asked()
        self.driver.move(T_here, T_here, self.planner.q)
        r = self.arrive(T_here, 0.2)
        if r is not None:
            raise _End(r, "")
        self.take_sample("start", "the start pose")

    def _stop_if_asked(self):
        """Ctrl-C or SIGTERM during the confirm prompt (the signal only flags it) ends the capture
        before the move is sent."""
        why = self.stop()
        if why:
            raise _End(why, "stopped at the prompt")

    def step(self, auto: bool, confirm, verdict):
        """The verdict when the model predicts good, else the next pose: shown, confirmed, driven
        to, and its view taken. Raises _End when the capture is over."""
        from pipeline.assess.verdict import Thresholds
        if verdict is not None and _predicted_good(self.planner, Thresholds()):
            self.verdict_doc = verdict(self.rec.w.dir)
            level = self.verdict_doc.get("level")
            n = len(self.planner.P)
            self.say(f"verdict after {n} views: {level}")
            if level == "good":
                raise _End("verdict-good", f"the verdict is good after {n} views")
        T_now = self.T_now()
        T_next, reason = self.planner.next_pose(T_now)
        if T_next is None:
            raise _End("poses" if "--poses" in reason else "plan-exhausted", reason)
        mv = plan_move(T_now, T_next, self.driver.limits)
        text = (f"move {self.moves + 1}: to {np.round(se3.ur_pose_from_T(T_next), 4).tolist()} "
                f"({mv.distance_m * 1000:.0f} mm, {mv.rotation_deg:.1f} deg, {mv.t_s:.1f} s); {reason}")
        self.say(text)
        if not auto and not confirm(text):
            raise _End("declined", "the operator declined the move")
        self._stop_if_asked()
        self.rec.w.event(self.clock.time(), "move", self.rec.filt.segment, text)
        self.driver.move(T_now, T_next, self.planner.q)
        self.moves += 1
        r = self.arrive(T_next, mv.t_s)
        if r is not None:
            raise _End(r, "")
        self.take_sample("probe" if reason.startswith("probe") else "planned", reason)

    # --- one sample
    def take_sample(self, kind: str, why: str) -> bool:
        """At rest: the frame, its board pose, the planner updated, plan.yaml rewritten."""
        reason, fr = self.frame()
        if reason:
            raise _End(reason, "")
        seg = self.rec.filt.segment
        if fr is None:
            self.rec.w.event(self.clock.time(), "frame_missing", seg, "no camera frame at rest")
            self.say("no camera frame at this pose; skipped")
            return False
        T = self.T_now()
        name = self.rec.w.images_dir / self.rec.w.save_frame(fr, fr.host_time)
        self.rec.frames += 1
        self.rec.frames_T.append(T)
        self.rec.w.event(fr.host_time, "frame", seg, name.name)
        C = _detect(name, self.board_spec, self.camera)
        entry = {"image": name.name, "kind": kind, "why": why,
                 "T_base_tcp_ur": [float(v) for v in se3.ur_pose_from_T(T)],
                 "T_cam_board": None if C is None else C.tolist()}
        self.plan_doc.setdefault("samples", []).append(entry)
        if C is None:
            self.say(f"{name.name}: board not found; not used by the planner")
            self.planner.miss(T)
        else:
            self.planner.add(T, C)
        self.planner.at(T)
        self.plan_doc["probes_left"] = len(self.planner.probes)
        write_text_atomic(self.rec.w.dir / PLAN_FILE, dump_yaml(self.plan_doc))
        return C is not None


class _End(Exception):
    def __init__(self, ended_by: str, why: str):
        super().__init__(ended_by)
        self.ended_by, self.why = ended_by, why


def _predicted_good(planner: Planner, thresholds) -> bool:
    if planner.X is None or len(planner.P) < thresholds.min_samples_good:
        return False
    p = planner.predict()
    return p.rotation_deg <= thresholds.good_rotation_deg and \
        p.at_distance_mm <= thresholds.good_at_distance_mm


def _planning_inputs(board, intrinsics):
    """(board file's mapping, BoardSpec, CameraModel) the planner projects with; InputError where
    one is missing or the intrinsics give no image size."""
    from pipeline.images.board import load_board
    from pipeline.images.camera import read_camera

    if board is None or intrinsics is None:
        raise InputError("--plan needs --board and --intrinsics (the planner projects the board "
                         "into the image)", field="--plan")
    cam = read_camera(intrinsics)
    if cam.width is None or cam.height is None:
        raise InputError("the intrinsics need the image size (width, height) for planning",
                         path=str(intrinsics))
    return read_board_file(board), load_board(board), cam


def run_guided(robot: str, camera_spec: str, out_dir, *, board, intrinsics, limits: Limits,
               setup: Setup | str = Setup.EYE_IN_HAND, max_poses: int = 20, auto: bool = False,
               confirm=None, verdict=None, resume: bool = False, still_s: float = 0.5,
               connect_timeout_s: float = 5.0, say=None, clock=SYSTEM_CLOCK, transport=None,
               script_port=None, method: str | None = None) -> GuidedSummary:
    """The guided capture. `confirm(text) -> bool` is asked before every move unless `auto`;
    `verdict(session_dir) -> dict` (the result's verdict block: pipeline.run.guided) is asked once
    the model predicts good; `say(text)` gets one line per step.
    Long because every way out (the plan done, Ctrl-C, SIGTERM, a safety stop, a lost link, a bug)
    passes through the one `finally` that sends the stop to a moving arm and closes the session;
    the steps themselves are `_Loop`'s."""
    setup = Setup.parse(setup, field="--setup")
    say = say or (lambda s: None)
    if not auto and confirm is None:
        raise InputError("without --auto a confirm callback is needed", field="--confirm")
    board_data, board_spec, cam = _planning_inputs(board, intrinsics)
    source, writer = open_session(camera_spec, out_dir, resume, open, clock)
    if source is None:
        raise InputError("--plan needs a --camera", field="--camera")
    plan_path = writer.dir / PLAN_FILE
    prior = read_yaml(plan_path) if resume and plan_path.is_file() else None
    if resume and prior is None:
        raise InputError("nothing to resume: no plan.yaml in the session", path=str(writer.dir))
    link = RobotLink(robot, -1.0, log_path=writer.dir / "link.log", clock=clock, transport=transport)
    port = script_port if script_port is not None else ScriptPort(robot)
    driver = Driver(port, limits)
    stop = StopRequest()
    old_handlers = stop_on_signals(stop)
    rec, ended_by, why, error, loop = None, "error", "", None, None
    prior_clock = []
    try:
        prior_clock = begin_session(writer, board_data, intrinsics, setup, method)
        rec = Recorder(writer, Trigger("still", still_s=still_s), None, 0.5, -1.0, clock)
        writer.event(clock.time(), "resume" if prior else "start", rec.filt.segment,
                     f"robot={robot} camera={camera_spec} plan: poses={max_poses} "
                     f"max_speed={limits.max_speed_m_s} m/s auto={auto}")
        if not link.connect(connect_timeout_s, stop=stop):
            raise _End(stop() or "stop", "stopped while connecting")
        rec.link_up(robot)
        loop = _Loop(rec, link, driver, source, stop, still_s, board_spec, cam, say, clock)
        why0 = loop.wait_first_pose()
        if why0:
            raise _End(why0, "no robot pose arrived")
        loop.start_plan(prior, setup, limits, max_poses)
        if prior is None:
            loop.first_view(auto, confirm)
        while True:
            loop.step(auto, confirm, verdict)
    except _End as e:
        ended_by, why = e.ended_by, e.why or e.ended_by
    except BaseException as exc:  # noqa: BLE001 - re-raised once the arm is stopped and the session closed
        ended_by = ("refused" if isinstance(exc, MoveRefused) else
                    "link-lost" if isinstance(exc, RobotLinkError) else "error")
        error = exc
        why = f"{type(exc).__name__}: {exc}"
    finally:
        if driver.moving:
            try:
                driver.stop()
                if rec is not None:
                    writer.event(clock.time(), "stop_sent", rec.filt.segment, ended_by)
            except Exception as exc:  # noqa: BLE001 - the link to the controller may be what failed
                if rec is not None:
                    writer.event(clock.time(), "stop_failed", rec.filt.segment, str(exc))
        link.close()
        source.close()
        try:
            port.close()
        except Exception:  # noqa: BLE001
            pass
        close_session(writer, rec, prior_clock, ended_by, error, clock.time())
        restore_signals(old_handlers)
    if error is not None:
        raise error
    n = len(loop.planner.P) if loop is not None and loop.planner is not None else 0
    return GuidedSummary(str(writer.dir), n, rec.frames if rec else 0, loop.moves if loop else 0,
                         ended_by, why, loop.verdict_doc if loop is not None else None)
