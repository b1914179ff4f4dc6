"""Live recording from a Universal Robots arm (RTDE) and a camera into a session folder.

`handeye capture` (cli/cmd_capture.py) calls `recorder.run_capture`; the folder it writes then runs
with `handeye calibrate SESSION_DIR`. The modules, from the wire to the folder:

- `link_worker`: the child process holding the ur_rtde client (`python -m
  pipeline.capture.link_worker`); its `Streamer` polls the getters, keeps untorn samples,
  reconnects, and sends batches to the parent over a pipe.
- `link`: `RobotLink`, the parent's side: spawns the worker, reads its messages, and is the
  watchdog that replaces a hung or dead worker.
- `clock`: `SampleFilter` (new samples only, segments on clock restarts) and `ClockMapper` (the
  controller->host clock map per segment).
- `triggers`: `StillDetector` (how long the arm has rested) and `Trigger` (still, interval, key).
- `frames`: the camera sources (`VideoSource`, `FolderSource`, `open_frame_source`).
- `session`: the session folder's layout and `SessionWriter`, its only writer (robot.csv,
  images.csv, events.csv, clock.yaml, config.yaml).
- `status`: `safety_state`, `pose_diversity`, the status line, `fraction_present`.
- `recorder`: the loop's state (`Recorder`), `run_capture`, and the session's steps the guided
  capture shares (`open_session`, `begin_session`, `close_session`, `stop_on_signals`).

The guided capture (`handeye capture --plan`, docs/capture.md) adds:

- `kinematics`: UR DH models, the analytic inverse, the nearest joint solution.
- `planner`: the workspace box and limits, the pose checks (box, tilt, reach, no flip), the probes,
  the look-at candidates and `Planner` (the next pose that most lowers the predicted error;
  `blind_plan` for `--plan-only`).
- `motion.drive`: URScript moves with capped speed on the controller's port 30002, the stop, the
  pendant program.
- `guided`: `run_guided`, the loop: plan, confirm, drive, rest, frame, re-solve, stop when good.

Pure cores (clock, triggers, status) do no I/O; numpy is the only heavy import at module level
(cv2 and rtde_receive are imported where used).

Every module reads the time through an injected `clock` (`clock.SystemClock` by default) and
`RobotLink` runs its workers through an injected transport (child processes by default): the tests
run the recorder, the watchdog and the worker's loop in lock-step with a simulated controller on a
virtual clock (fixtures/rtde_sim.py), so their counts are exact on any machine; the real-time soak
is `handeye bench capture` (pipeline/bench/capture.py).
"""
