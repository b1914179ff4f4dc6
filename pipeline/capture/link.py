"""The parent's side of the RTDE link: spawning, watching and replacing the link worker.

The ur_rtde client lives in a child process (`python -m pipeline.capture.link_worker`, see that
module for why): `RobotLink` starts it, reads its messages on a thread, and is the watchdog: a worker
that has been silent for `hang_s` (a `reconnect()` stuck on a server that accepts but never answers)
or that died is killed and replaced by a fresh one that retries. RTDE talks on TCP port 30004 only.

Units: seconds; the samples' fields are described in pipeline.capture.link_worker.
"""

from __future__ import annotations

import errno
import os
import pickle
import queue
import select
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

from pipeline.capture.clock import SYSTEM_CLOCK
from pipeline.core.errors import RobotLinkError

PORT = 30004
ROBOT_VARIABLES = ("timestamp", "actual_TCP_pose", "actual_TCP_speed", "safety_status_bits")
WORKER_MODULE = "pipeline.capture.link_worker"


class ProcessTransport:
    """Link workers as child processes (`python -m pipeline.capture.link_worker`) and their pipes:
    `probe` (can TCP reach the controller), `start(retry)` (a new worker; returns its handle),
    `get(timeout_s)` (the next `(handle, message)` of any worker, or None), `exit_code(handle)` and
    `kill(handle)`. A lock-step test gives RobotLink a simulated transport with the same methods."""

    def __init__(self, host: str, frequency: float, poll_s: float, log_path, rt_priority: int):
        self.host, self.frequency, self.poll_s = host, frequency, poll_s
        self.log_path, self.rt_priority = log_path, rt_priority
        self.q: queue.Queue = queue.Queue()

    def probe(self, timeout_s: float, stop=None) -> None:
        """Raises OSError (socket.timeout after `timeout_s`) unless a TCP connection to the
        controller's RTDE port succeeds; returns early, quietly, once `stop()` is true."""
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.setblocking(False)
            err = sock.connect_ex((self.host, PORT))
            deadline = time.monotonic() + timeout_s
            while err in (errno.EINPROGRESS, errno.EALREADY, errno.EWOULDBLOCK):
                if stop is not None and stop():
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    raise socket.timeout("timed out")
                _, w, _ = select.select([], [sock], [], min(left, 0.1))
                if w:
                    err = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if err:
                raise OSError(err, os.strerror(err))

    def start(self, retry: bool):
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        log = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL
        cmd = [sys.executable, "-m", WORKER_MODULE, "--link-worker", self.host,
               "--frequency", repr(float(self.frequency)), "--poll-s", repr(self.poll_s),
               "--rt-priority", str(int(self.rt_priority))]
        if retry:
            cmd.append("--retry")
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=log, env=env, start_new_session=True)
        if log is not subprocess.DEVNULL:
            log.close()
        threading.Thread(target=self._reader, args=(proc,), daemon=True).start()
        return proc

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

    def get(self, timeout_s: float):
        try:
            return self.q.get(timeout=timeout_s) if timeout_s > 0 else self.q.get_nowait()
        except queue.Empty:
            return None

    @staticmethod
    def exit_code(proc):
        return proc.poll()

    @staticmethod
    def kill(proc):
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


class RobotLink:
    """The parent's handle on the link worker: spawns it, watches it, replaces it when it hangs
    or dies. `poll()` returns the worker's messages (plus the link's own 'hung' / 'died').
    `clock` (pipeline.capture.clock) times the watchdog; `transport` runs the workers (child
    processes by default, see ProcessTransport)."""

    def __init__(self, host: str, frequency: float = -1.0, poll_s: float = 0.0002,
                 log_path: str | os.PathLike | None = None, hang_s: float = 3.0, rt_priority: int = 20,
                 clock=SYSTEM_CLOCK, transport=None):
        self.host, self.frequency, self.poll_s, self.hang_s = host, frequency, poll_s, hang_s
        self.clock = clock
        self.transport = transport or ProcessTransport(host, frequency, poll_s, log_path, rt_priority)
        self.proc = None
        self.last_msg = clock.monotonic()

    def _spawn(self, retry: bool):
        self.proc = self.transport.start(retry)
        self.last_msg = self.clock.monotonic()

    def connect(self, timeout_s: float = 5.0, stop=None) -> bool:
        """First connection: True once the controller streams, False as soon as `stop()` turns true
        (Ctrl-C while connecting); RobotLinkError within `timeout_s` when the host cannot be
        reached, refuses, or accepts without answering the RTDE handshake."""
        stopped = stop or (lambda: False)
        try:
            self.transport.probe(min(2.0, timeout_s), stopped)
        except OSError as exc:
            reason = exc.strerror or str(exc) if not isinstance(exc, socket.timeout) else "timed out"
            raise RobotLinkError(f"cannot reach the robot at {self.host}:{PORT} ({reason}); "
                                 "check the address and that the controller is on") from None
        if stopped():
            return False
        self._spawn(retry=False)
        deadline = self.clock.monotonic() + timeout_s
        while self.clock.monotonic() < deadline:
            if stopped():
                self.close()
                return False
            got = self.transport.get(0.05)
            if got is None or got[0] is not self.proc:
                continue
            msg = got[1]
            if msg[0] == "connected":
                self.last_msg = self.clock.monotonic()
                return True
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
        got = self.transport.get(timeout_s)
        while got is not None:
            proc, msg = got
            if proc is self.proc:
                self.last_msg = self.clock.monotonic()
                if msg[0] == "eof":
                    msgs.append(("died", self.transport.exit_code(self.proc)))
                    self._replace()
                else:
                    msgs.append(msg)
            got = self.transport.get(0.0)
        if self.proc is not None and self.clock.monotonic() - self.last_msg > self.hang_s:
            msgs.append(("hung", self.hang_s))
            self._replace()
        return msgs

    def _replace(self):
        self.transport.kill(self.proc)
        self._spawn(retry=True)

    def close(self):
        # Killing is safe: the worker holds nothing of the session, and disconnect() would only
        # sleep 500 ms.
        if self.proc is not None:
            self.transport.kill(self.proc)
        self.proc = None
