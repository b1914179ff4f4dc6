"""The RTDE link worker: the child process that holds the ur_rtde client and streams samples.

Started by `pipeline.capture.link.RobotLink` as

    python -m pipeline.capture.link_worker --link-worker HOST [--frequency HZ] [--poll-s S]
        [--retry] [--rt-priority P]

Why a child process: a controller that accepts the TCP connection but never answers the RTDE
handshake makes `RTDEReceiveInterface`'s constructor (and `reconnect()`) block forever while holding
the GIL, so no watchdog thread in the same process would ever run; the parent is the watchdog. The
worker dies with its parent (PR_SET_PDEATHSIG) and ignores Ctrl-C (the parent ends the capture).

What it reads: `timestamp` (the controller clock, seconds since controller start), `actual_TCP_pose`
(T_base_tcp as a UR pose: metres, rotation vector in radians), `actual_TCP_speed` (base-frame twist,
m/s and rad/s) and `safety_status_bits`. The client applies only the newest of several buffered
data packages, so the getters can mix two packages: a sample is kept only when the timestamp read
before and after the other getters agree. A lost link raises nothing in the client: the getters
keep returning the last values and only `isConnected()` turns False, which is what is watched.

What it sends on stdout: length-prefixed pickles (`>I` size, then the message) of
`("connected", info)`, `("samples", [(ts, recv, pose, speed, bits), ...])` in batches of at most
~10 ms, `("lost", why)`, `("retry", why)`, `("reconnected", info)` and `("error", why)`; `recv` is
host UNIX time (s) at first sight of the sample. Nothing else may write to stdout.

The loop itself is `Streamer` (one `step()` at a time, on an injected clock), which the lock-step
tests run in-process against a simulated client (fixtures/rtde_sim.py).

Scheduling: the worker is light (it sleeps between packages) but must read each package within
~2 ms at 500 Hz, so it asks for SCHED_FIFO just below the client's receive thread where permitted,
else nice -10.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import pickle
import signal
import struct
import sys

from pipeline.capture.clock import SYSTEM_CLOCK
from pipeline.capture.link import ROBOT_VARIABLES

BATCH_S = 0.01           # a non-empty batch is sent after this long
HEARTBEAT_S = 0.2        # an empty batch after this long: the parent sees the worker is alive
TORN_SPIN_LIMIT = 100    # torn reads in a row before the worker sleeps (never spin at RT priority)


class _ParentGone(Exception):
    """The parent (the watchdog) has gone: the worker ends quietly."""


def _send(out, msg):
    data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
    out.write(struct.pack(">I", len(data)) + data)
    out.flush()


def _check_parent(ppid: int):
    if os.getppid() != ppid:
        raise _ParentGone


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


def _detach():
    """Ignore Ctrl-C, die with the parent, and keep stdout for messages only; returns the pipe."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)       # the parent ends the capture, not Ctrl-C
    try:
        # Die with the parent even while the client's constructor blocks holding the GIL.
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    out = sys.stdout.buffer
    sys.stdout = sys.stderr                             # nothing else may write to the pipe
    return out


def _connect(send, make, retry: bool, clock=SYSTEM_CLOCK, check_parent=lambda: None):
    """`make()` until it returns a client; None when it fails and `retry` is off (the error is
    sent). Retries back off from 0.1 s to 0.5 s."""
    backoff = 0.1
    while True:
        try:
            return make()
        except Exception as exc:  # noqa: BLE001 - the client raises RuntimeError, boost errors vary
            if not retry:
                send(("error", str(exc)))
                return None
            send(("retry", str(exc)))
            clock.sleep(backoff)
            backoff = min(backoff * 1.5, 0.5)
            check_parent()


class Streamer:
    """The worker's loop, one step at a time: poll the getters, keep untorn new samples, send
    them in batches (an empty one as a heartbeat), and after `isConnected()` turned False call
    `reconnect()` with backoff. `send(msg)` delivers a message; `clock` is the host clock
    (pipeline.capture.clock.SystemClock, or a virtual one in lock-step tests). The child process
    runs `step()` forever; a test steps it against a simulated client."""

    def __init__(self, rtde, send, poll_s: float, clock=SYSTEM_CLOCK, check_parent=lambda: None):
        self.rtde, self.send, self.poll_s, self.clock = rtde, send, poll_s, clock
        self.check_parent = check_parent
        self.last_ts = None
        self.torn = 0
        self.batch: list = []
        self.t_sent = clock.monotonic()
        self.lost = False
        self.backoff, self.attempts = 0.1, 0

    def step(self):
        if self.lost:
            self._try_reconnect()
            return
        rtde, clock = self.rtde, self.clock
        now_m = clock.monotonic()
        if self.batch and now_m - self.t_sent >= BATCH_S or now_m - self.t_sent >= HEARTBEAT_S:
            self.send(("samples", self.batch))
            self.batch, self.t_sent = [], now_m
        if not rtde.isConnected():
            if self.batch:
                self.send(("samples", self.batch))
                self.batch = []
            self.send(("lost", "isConnected() is False"))
            self.lost, self.backoff, self.attempts = True, 0.1, 0
            return
        ts = rtde.getTimestamp()
        if ts == self.last_ts or ts != ts:          # no new package (or not a number yet)
            clock.sleep(self.poll_s)
            return
        recv = clock.time()
        pose = rtde.getActualTCPPose()
        speed = rtde.getActualTCPSpeed()
        bits = rtde.getSafetyStatusBits()
        # Only the newest buffered package is applied: a second read shows whether the values
        # above all belong to the same package.
        if rtde.getTimestamp() != ts:
            self.torn += 1
            if self.torn > TORN_SPIN_LIMIT:
                clock.sleep(self.poll_s)
            return
        self.torn = 0
        self.last_ts = ts
        self.batch.append((ts, recv, tuple(pose), tuple(speed), int(bits)))

    def _try_reconnect(self):
        self.attempts += 1
        try:
            ok = self.rtde.reconnect()
        except Exception as exc:  # noqa: BLE001
            self.send(("retry", str(exc)))
            ok = False
        if ok:
            self.send(("reconnected", {"attempts": self.attempts}))
            self.lost, self.t_sent = False, self.clock.monotonic()
            return
        self.check_parent()
        self.clock.sleep(self.backoff)
        self.backoff = min(self.backoff * 1.5, 0.5)


def worker_main(host: str, frequency: float, poll_s: float, retry: bool, rt_priority: int = 0) -> int:
    """Runs in the child: connect, poll the getters, send batches of samples to the parent.
    Returns the exit code: 3 when the first connection fails without `retry`, 0 when the parent
    has gone."""
    out = _detach()
    ppid = os.getppid()
    rt = _raise_priority(rt_priority)
    import rtde_receive

    def send(msg):
        _send(out, msg)
        _check_parent(ppid)

    def make():
        return rtde_receive.RTDEReceiveInterface(host, frequency, list(ROBOT_VARIABLES), False,
                                                 False, rt_priority if rt else 0)
    try:
        rtde = _connect(send, make, retry, check_parent=lambda: _check_parent(ppid))
        if rtde is None:
            return 3
        send(("connected", {"host": host}))
        streamer = Streamer(rtde, send, poll_s, check_parent=lambda: _check_parent(ppid))
        while True:
            streamer.step()
    except _ParentGone:
        return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.capture.link_worker")
    ap.add_argument("--link-worker", required=True, metavar="HOST")
    ap.add_argument("--frequency", type=float, default=-1.0)
    ap.add_argument("--poll-s", type=float, default=0.0002)
    ap.add_argument("--retry", action="store_true")
    ap.add_argument("--rt-priority", type=int, default=0)
    a = ap.parse_args(argv)
    try:
        return worker_main(a.link_worker, a.frequency, a.poll_s, a.retry, a.rt_priority)
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
