"""One background thread that runs jobs in the order they are submitted (hashing, cache writes
while detection goes on): `Worker(name).submit(fn, *args)` returns a `Pending` whose `result()`
waits for the job and returns its value or raises its exception; `shutdown(wait=True)` lets the
queued jobs finish and joins the thread.

What `concurrent.futures.ThreadPoolExecutor(1)` does for these uses, on `threading` alone: the
executor's import (logging, queue and the futures machinery) is ~5 ms CPU of a fresh
`handeye calibrate`.  The thread starts with the first job and is a daemon: a worker that is never
shut down (one per process) does not hold the interpreter at exit; every caller waits for the
results it needs.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any, Callable


class Pending:
    """A submitted job's outcome."""

    __slots__ = ("_done", "_value", "_error")

    def __init__(self):
        self._done = threading.Event()
        self._value: Any = None
        self._error: BaseException | None = None

    def done(self) -> bool:
        return self._done.is_set()

    def result(self):
        """Wait for the job; its return value, or its exception raised here."""
        self._done.wait()
        if self._error is not None:
            raise self._error
        return self._value


class Worker:
    """One thread running submitted jobs one after the other."""

    def __init__(self, name: str):
        self.name = name
        self._jobs: deque = deque()
        self._wake = threading.Condition()
        self._thread: threading.Thread | None = None
        self._closed = False

    def submit(self, fn: Callable, *args) -> Pending:
        pending = Pending()
        with self._wake:
            if self._closed:
                raise RuntimeError(f"{self.name}: job submitted after shutdown")
            self._jobs.append((pending, fn, args))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
                self._thread.start()
            self._wake.notify()
        return pending

    def _run(self) -> None:
        while True:
            with self._wake:
                while not self._jobs:
                    if self._closed:
                        return
                    self._wake.wait()
                pending, fn, args = self._jobs.popleft()
            try:
                pending._value = fn(*args)
            except BaseException as exc:     # surfaced by result(), as a future does
                pending._error = exc
            finally:
                pending._done.set()

    def shutdown(self, wait: bool = True) -> None:
        """No more jobs; the queued ones still run.  `wait`: until they have."""
        with self._wake:
            self._closed = True
            self._wake.notify()
        if wait and self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()
