"""The parent's side of the RTDE link: spawning, watching and replacing the link worker.

The ur_rtde client lives in a child process (`python -m pipeline.capture.link_worker`, see that
module for why): `RobotLink` starts it, reads its messages on a thread, and is the watchdog: a worker
that has been silent for `hang_s` (a `reconnect()` stuck on a server that accepts but never answers)
or that died is killed and replaced by a fresh one that retries. RTDE talks on TCP port 30004 only.

Units: seconds; the samples' fields are described in pipeline.capture.link_worker.
"""

from __future__ import annotations

import os
import pickle
import queue
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

from pipeline.core.errors import RobotLinkError

PORT = 30004
ROBOT_VARIABLES = ("timestamp", "actual_TCP_pose", "actual_TCP_speed", "safety_status_bits")
WORKER_MODULE = "pipeline.capture.link_worker"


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
        cmd = [sys.executable, "-m", WORKER_MODULE, "--link-worker", self.host,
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
