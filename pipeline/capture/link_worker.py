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

Scheduling: the worker is light (it sleeps between packages) but must read each package within
~2 ms at 500 Hz, so it asks for SCHED_FIFO just below the client's receive thread where permitted,
else nice -10.
"""

from __future__ import annotations

import os
import pickle
import signal
import struct
import sys
import time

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
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    out = sys.stdout.buffer
    sys.stdout = sys.stderr                             # nothing else may write to the pipe
    return out


def _connect(out, ppid: int, make, retry: bool):
    """`make()` until it returns a client; None when it fails and `retry` is off (the error is
    sent). Retries back off from 0.1 s to 0.5 s."""
    backoff = 0.1
    while True:
        try:
            return make()
        except Exception as exc:  # noqa: BLE001 - the client raises RuntimeError, boost errors vary
            if not retry:
                _send(out, ("error", str(exc)))
                return None
            _send(out, ("retry", str(exc)))
            time.sleep(backoff)
            backoff = min(backoff * 1.5, 0.5)
            _check_parent(ppid)


def _reconnect(rtde, out, ppid: int):
    """After `isConnected()` turned False: `reconnect()` with backoff until it succeeds."""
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
        _check_parent(ppid)
        time.sleep(backoff)
        backoff = min(backoff * 1.5, 0.5)
    _send(out, ("reconnected", {"attempts": attempts}))


def _stream(rtde, out, ppid: int, poll_s: float):
    """Poll the getters and send the samples in batches, forever (until the parent goes)."""
    last_ts = None
    torn = 0
    batch: list = []
    t_sent = time.monotonic()
    get_ts, get_pose = rtde.getTimestamp, rtde.getActualTCPPose
    get_speed, get_bits, connected = rtde.getActualTCPSpeed, rtde.getSafetyStatusBits, rtde.isConnected
    while True:
        now_m = time.monotonic()
        if batch and now_m - t_sent >= BATCH_S or now_m - t_sent >= HEARTBEAT_S:
            _send(out, ("samples", batch))
            batch, t_sent = [], now_m
            _check_parent(ppid)
        if not connected():
            if batch:
                _send(out, ("samples", batch))
                batch = []
            _reconnect(rtde, out, ppid)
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
            if torn > TORN_SPIN_LIMIT:
                time.sleep(poll_s)
            continue
        torn = 0
        last_ts = ts
        batch.append((ts, recv, tuple(pose), tuple(speed), int(bits)))


def worker_main(host: str, frequency: float, poll_s: float, retry: bool, rt_priority: int = 0) -> int:
    """Runs in the child: connect, poll the getters, send batches of samples to the parent.
    Returns the exit code: 3 when the first connection fails without `retry`, 0 when the parent
    has gone."""
    out = _detach()
    ppid = os.getppid()
    rt = _raise_priority(rt_priority)
    import rtde_receive

    def make():
        return rtde_receive.RTDEReceiveInterface(host, frequency, list(ROBOT_VARIABLES), False,
                                                 False, rt_priority if rt else 0)
    try:
        rtde = _connect(out, ppid, make, retry)
        if rtde is None:
            return 3
        _send(out, ("connected", {"host": host}))
        _stream(rtde, out, ppid, poll_s)
    except _ParentGone:
        return 0
    return 0       # pragma: no cover - _stream only ends by an exception


def main(argv=None) -> int:
    import argparse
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
