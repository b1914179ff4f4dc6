"""Fresh child processes for the benchmarks: the command line as a user runs it, timed whole.

A benchmark that needs `handeye` runs it in a new interpreter (`handeye_command`), never by
importing the command line: the library does not depend on `cli`.  The children get this
checkout on PYTHONPATH, so the code timed is the code beside this module.
"""

from __future__ import annotations

import ctypes
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def handeye_command() -> list[str]:
    """What the `handeye` console script runs, for this checkout's code (an installed script may
    point at another checkout; a launcher shim would add its own start-up)."""
    return [sys.executable, "-m", "cli.main"]


def child_env() -> dict:
    """The environment of the timed children: the user's own (the command line's one-BLAS-thread
    default, which handeye sets for itself, is not handed to the bare script), with this checkout
    first on PYTHONPATH and byte-code caches allowed (a pip install compiles them when it installs,
    so a user never pays compilation after the first run)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    if env.pop("HANDEYE_OPENBLAS_DEFAULTED", None):
        env.pop("OPENBLAS_NUM_THREADS", None)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def become_subreaper() -> bool:
    """Make orphaned descendants (pool workers, forkservers) this process's children, so their
    CPU time is collected by `wait` and shows in RUSAGE_CHILDREN (Linux only)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(36, 1, 0, 0, 0) == 0          # PR_SET_CHILD_SUBREAPER
    except (OSError, AttributeError):
        return False


def reap_all() -> None:
    """Wait for every finished child (and orphan handed to this subreaper)."""
    while True:
        try:
            pid, _ = os.waitpid(-1, 0)
        except ChildProcessError:
            return
        if pid == 0:
            return


def timed(cmd: list[str], env: dict) -> dict:
    """CPU and wall seconds of one fresh process tree running `cmd`, and its exit code."""
    reap_all()
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, check=False)
    wall = time.perf_counter() - t0
    reap_all()
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return {"cpu_s": cpu, "wall_s": wall, "returncode": p.returncode}
